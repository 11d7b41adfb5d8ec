"""APRNet / PMNet losses and training (pmrs.apr): gradients of every loss, L_posemap against
finite differences, an end-to-end run on the built-in scene, resume, the CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import pmrs
from pmrs import apr as A
from pmrs import nerf
from pmrs.apr import train as T
from pmrs.nerf import checkpoint as ckpt
from pmrs import config as cfgmod

_f32 = T._f32

SMALL_NERF = dict(width=16, depth=2, skip=1, pos_freqs=3, dir_freqs=2, appearance_dim=4,
                  transient=False, pose_feature_dim=8)


def tiny_apr(dtype="float32") -> A.AprNet:
    torch.manual_seed(0)
    return A.AprNet(feature_dim=8, adapt_hidden=4, feature_stride=4, dtype=dtype)


def grads(net: A.AprNet) -> dict[str, torch.Tensor | None]:
    return {k: v.grad for k, v in net.named_parameters().items() if v.requires_grad}


def nonzero(g) -> bool:
    return g is not None and bool(g.abs().sum() > 0)


@pytest.fixture
def setup():
    torch.manual_seed(1)
    field = nerf.NerfModel(**SMALL_NERF)
    field.set_trainable("color", False)
    field.set_trainable("pose", False)
    net = tiny_apr()
    k = pmrs.camera.Intrinsics(40.0, 40.0, 32.0, 24.0, 64, 48)
    s = nerf.RenderSettings(near=0.3, far=2.5, n_coarse=8, n_fine=4)
    images = torch.rand(2, 48, 64, 3)
    c2w = torch.eye(4)[:3].repeat(2, 1, 1)
    c2w[1, :, 3] = torch.tensor([0.1, 0.0, 0.2])
    hist = torch.full((2, 10), 0.1)
    return field, net, k, s, images, c2w, hist


def test_each_loss_reaches_the_apr(setup):
    field, net, k, s, images, c2w, hist = setup
    backbone, head, adapt = "features.0.weight", "pose_head.weight", "adapt1.conv2.weight"

    out = net(images, train=True)
    A.pose_loss(out.pose, c2w).backward()
    g = grads(net)
    assert nonzero(g[head]) and nonzero(g[backbone]) and g[adapt] is None

    for p in net.parameters():
        p.grad = None
    real = net(images, train=True, features=True).features
    rendered = net(images.flip(2), train=True, features=True).features
    A.triplet_loss(real, rendered, margin=1.0).backward()
    g = grads(net)
    assert nonzero(g[adapt]) and nonzero(g[backbone]) and g[head] is None

    # L_posemap: through the frozen NeRF-P into the predicted pose and the APR.
    for p in net.parameters():
        p.grad = None
    pred = net(images, train=True).pose
    target = field.render_posemap(c2w, k, hist, s, stride=16)
    pm = field.render_posemap(A.pose12_to_c2w(pred + c2w[:, :3, :4].reshape(2, 12)), k, hist,
                              s.replace(detach_weights=False), stride=16)
    A.posemap_loss(pm, target).backward()
    g = grads(net)
    assert nonzero(g[head]) and nonzero(g[backbone])
    assert all(p.grad is None for p in field.parameters())

    # L_rvs: pose and PoseMap terms on rendered views.
    for p in net.parameters():
        p.grad = None
    with torch.no_grad():
        views = torch.stack([field.render_image(c, k.scaled(2), hist[:1], s).rgb for c in c2w])
    views = torch.nn.functional.interpolate(views.permute(0, 3, 1, 2), size=(48, 64)).permute(
        0, 2, 3, 1).contiguous()
    r = net(views, train=True).pose
    pm_r = field.render_posemap(A.pose12_to_c2w(r + c2w[:, :3, :4].reshape(2, 12)), k, hist,
                                s.replace(detach_weights=False), stride=16)
    (A.pose_loss(r, c2w) + A.posemap_l2_loss(pm_r, target)).backward()
    g = grads(net)
    assert nonzero(g[head]) and nonzero(g[backbone])


def test_self_supervised_image_loss_reaches_the_pose_head(setup):
    """PMNet_ud's L_image: the render at the predicted pose is differentiable, so the pose head
    learns from unlabelled images."""
    field, net, k, s, images, c2w, hist = setup

    class D:  # the fields of AprData that the renderer reads
        intrinsics, near, far = k, s.near, s.far

    cfg = cfgmod.load_config(overrides=["render.n_coarse=8", "render.n_fine=4"])
    out = net(images[:1], features=True)
    c = A.pose12_to_c2w(out.pose + c2w[:1, :3, :4].reshape(1, 12))
    rendered = T._render_grad(field, cfg, D, c, hist[:1])
    A.feature_loss(out.features, net(rendered, features=True).features).backward()
    assert nonzero(grads(net)["pose_head.weight"])


def test_posemap_loss_gradient_matches_finite_differences():
    torch.manual_seed(2)
    field = nerf.NerfModel(**SMALL_NERF, dtype="float64")
    field.set_trainable("color", False)
    field.set_trainable("pose", False)
    k = pmrs.camera.Intrinsics(20.0, 20.0, 12.0, 8.0, 24, 16)
    hist = torch.full((1, 10), 0.1, dtype=torch.float64)
    s = nerf.RenderSettings(near=0.5, far=2.0, n_coarse=6, n_fine=0, detach_weights=False)
    true = torch.eye(4, dtype=torch.float64)[:3][None]
    target = field.render_posemap(true, k, hist, s, stride=8)
    pose12 = (true.reshape(1, 12) + 0.05 * torch.randn(1, 12, dtype=torch.float64))
    pose12.requires_grad_(True)
    f = lambda p: A.posemap_loss(field.render_posemap(A.pose12_to_c2w(p), k, hist, s, stride=8),
                                 target)
    assert torch.autograd.gradcheck(f, (pose12,), eps=1e-6, atol=1e-7, rtol=1e-4)


def _cos_dist(x: torch.Tensor, y: torch.Tensor) -> float:
    """1 - cos over the channels (dim 1 of [L, C, h, w]) of every cell, averaged: loops."""
    total, n = 0.0, 0
    for lvl in range(x.shape[0]):
        for i in range(x.shape[2]):
            for j in range(x.shape[3]):
                u, v = x[lvl, :, i, j].double(), y[lvl, :, i, j].double()
                total += 1.0 - float(u @ v / (u.norm() * v.norm()))
                n += 1
    return total / n


def test_triplet_loss_matches_definition():
    torch.manual_seed(3)
    a = torch.randn(4, 2, 5, 2, 3)
    b = a + 0.8 * torch.randn(4, 2, 5, 2, 3)
    m, B = 0.2, a.shape[0]
    d = [[_cos_dist(a[i], b[j]) for j in range(B)] for i in range(B)]
    per = []
    for i in range(B):
        neg_r = min(d[i][j] for j in range(B) if j != i)   # anchor real i
        neg_s = min(d[j][i] for j in range(B) if j != i)   # anchor rendered i
        per.append(max(max(0.0, m + d[i][i] - neg_r), max(0.0, m + d[i][i] - neg_s)))
    loss, stats = A.triplet_loss(a, b, m, return_stats=True)
    assert float(loss) == pytest.approx(sum(per) / B, rel=1e-5, abs=1e-6)
    assert stats["triplet_active"] == pytest.approx(sum(p > 0 for p in per) / B)
    assert stats["triplet_d_pos"] == pytest.approx(sum(d[i][i] for i in range(B)) / B, rel=1e-5)
    # Scale-free: the distance is a cosine, so scaling the features changes nothing.
    torch.testing.assert_close(A.triplet_loss(3.0 * a, 0.1 * b, m), loss)
    # Identical pairs and distant negatives: inactive.
    far = torch.stack([torch.eye(5)[i][None, :, None, None].expand(2, 5, 2, 3)
                       for i in range(4)])
    loss, stats = A.triplet_loss(far, far, 0.5, return_stats=True)
    assert float(loss) == 0.0 and stats["triplet_active"] == 0.0
    with pytest.raises(ValueError, match="batch"):
        A.triplet_loss(a[:1], b[:1])


def test_loss_balancing_caps_each_share():
    """_optimise: each auxiliary term's gradient is scaled to at most max_ratio times L_pose's;
    the step's gradient is g_pose + sum s_k g_k (checked against autograd on the sum)."""
    torch.manual_seed(4)
    w = torch.randn(6, requires_grad=True)
    x = torch.randn(6)

    def terms():
        return {"pose": (w * x).sum() ** 2 * 0.01, "posemap": ((w - 1.0) ** 2).sum() * 50.0,
                "image": (w.sin()).sum() * 1e-4}

    weights = {"pose": 1.0, "posemap": 2.0, "image": 1.0}
    g = {k: torch.autograd.grad(weights[k] * v, w)[0] for k, v in terms().items()}
    n = {k: float(v.norm()) for k, v in g.items()}
    opt = torch.optim.SGD([w], lr=0.0)  # lr 0: the step leaves w as it is
    stats = T._optimise(opt, terms(), weights, 0.0, 0.5)
    s_pm = 0.5 * n["pose"] / n["posemap"]
    assert s_pm < 1 and stats["scale_posemap"] == pytest.approx(s_pm)
    assert stats["share_posemap"] == pytest.approx(0.5)
    assert stats["scale_image"] == 1.0 and stats["share_image"] < 0.5  # small: untouched
    assert set(T.BALANCED_TERMS) >= {"posemap", "image"} and "rvs" not in T.BALANCED_TERMS
    assert stats["gnorm_posemap"] == pytest.approx(n["posemap"], rel=1e-6)
    torch.testing.assert_close(w.grad, g["pose"] + s_pm * g["posemap"] + g["image"])
    # max_ratio 0: the plain weighted sum.
    T._optimise(opt, terms(), weights, 0.0, 0.0)
    torch.testing.assert_close(w.grad, g["pose"] + g["posemap"] + g["image"])
    # Without an L_pose term (PMNet_ud) nothing is scaled.
    stats = T._optimise(opt, {"image": terms()["image"]}, weights, 0.0, 0.5)
    assert stats["scale_image"] == 1.0 and "share_image" not in stats


def test_loss_balancing_projects_out_conflicts_with_l_pose():
    """_optimise(project=True): a bounded term whose gradient opposes L_pose's loses its
    component along L_pose's gradient (then the bound applies); an aligned one is untouched;
    checked against the projection written out with autograd gradients."""
    w = torch.tensor([0.3, -1.2, 0.8, 2.0], requires_grad=True)
    target = torch.tensor([1.0, 0.0, -1.0, 0.5])

    def terms(sign: float):
        # L_pose pulls w towards target; the other term, weighted per coordinate, pulls it
        # there too (sign +1: aligned) or pushes it away (sign -1: a conflict, not parallel).
        return {"pose": ((w - target) ** 2).sum(),
                "posemap": sign * ((w - target) ** 2 * torch.tensor([1.0, 0.2, 0.0, 3.0])).sum()}

    weights = {"pose": 1.0, "posemap": 1.0}
    opt = torch.optim.SGD([w], lr=0.0)
    for sign, conflict in ((-1.0, True), (1.0, False)):
        g = {k: torch.autograd.grad(v, w)[0] for k, v in terms(sign).items()}
        dot = float(g["posemap"] @ g["pose"])
        assert (dot < 0) == conflict
        want_pm = g["posemap"] - (dot / float(g["pose"] @ g["pose"])) * g["pose"] \
            if conflict else g["posemap"]
        for ratio in (0.0, 0.5):
            stats = T._optimise(opt, terms(sign), weights, 0.0, ratio, project=True)
            s_pm = min(1.0, ratio * float(g["pose"].norm()) / float(want_pm.norm())) \
                if ratio > 0 else 1.0
            torch.testing.assert_close(w.grad, g["pose"] + s_pm * want_pm)
            assert stats["projected_posemap"] == (1.0 if conflict else 0.0)
            # The cosine is the raw gradient's; the logged norm the projected one's.
            assert stats["cos_posemap"] == pytest.approx(
                dot / float(g["posemap"].norm() * g["pose"].norm()), rel=1e-6)
            assert stats["gnorm_posemap"] == pytest.approx(float(want_pm.norm()), rel=1e-6)
        if conflict:
            # What is left is orthogonal to L_pose's gradient.
            assert abs(float(want_pm @ g["pose"])) < 1e-5
        # Without the rule the raw gradient is used.
        T._optimise(opt, terms(sign), weights, 0.0, 0.0)
        torch.testing.assert_close(w.grad, g["pose"] + g["posemap"])


@pytest.mark.parametrize("project", [False, True])
def test_loss_balancing_on_the_head_follows_the_rule(project):
    """_optimise_on_head (apr.balance_on = "head"): the rule of _optimise measured on the pose
    head's gradient, one backward pass: checked against the rule written out on autograd's
    head gradients, and the step's gradient of every parameter against autograd on the sum
    of the terms with the coefficients the rule gave."""
    torch.manual_seed(7)
    v = torch.randn(5, 3, requires_grad=True)      # the "backbone"
    w = torch.randn(12, 5, requires_grad=True)     # the pose head
    b = torch.randn(12, requires_grad=True)
    x, xr = torch.randn(4, 3), torch.randn(2, 3)   # a labelled batch, an RVS batch
    target = torch.randn(4, 12)
    t3 = torch.randn(2, 12)
    mask = torch.rand(12)

    def outputs():
        return (torch.tanh(x @ v.T) @ w.T + b, torch.tanh(xr @ v.T) @ w.T + b)

    def terms(pose, r_pose):
        # posemap pushes the labelled poses away from L_pose's targets, weighted per entry (a
        # conflict, not parallel), rvs_posemap reads the other batch.
        return {"pose": ((pose - target) ** 2).mean(),
                "posemap": -30.0 * (((pose - target) ** 2) * mask).mean(),
                "rvs_posemap": 5.0 * ((r_pose - t3) ** 2).mean()}

    weights = {"pose": 1.0, "posemap": 2.0, "rvs_posemap": 0.5}
    head = [w, b]
    ratio = 0.5
    # The rule written out on the head's gradients.
    hg = {k: torch.cat([g.reshape(-1) for g in torch.autograd.grad(weights[k] * t, head,
                                                                    retain_graph=True)])
          for k, t in terms(*outputs()).items()}
    gp = hg["pose"]
    mult = {"pose": 1.0}
    want_norm = {"pose": float(gp.norm())}
    for k in ("posemap", "rvs_posemap"):
        g, c = hg[k], 0.0
        dot = float(g @ gp)
        if project and dot < 0:
            c = dot / float(gp @ gp)
            g = g - c * gp
        want_norm[k] = float(g.norm())
        s_k = min(1.0, ratio * float(gp.norm()) / float(g.norm()))
        mult[k] = s_k
        mult["pose"] -= s_k * c
    assert float(hg["posemap"] @ gp) < 0  # a conflict to project
    tot = sum(mult[k] * weights[k] * t for k, t in terms(*outputs()).items())
    want = torch.autograd.grad(tot, [v, w, b])
    opt = torch.optim.SGD([v, w, b], lr=0.0)
    pose, r_pose = outputs()
    stats = T._optimise_on_head(opt, terms(pose, r_pose), weights,
                                {"pose": pose, "posemap": pose, "rvs_posemap": r_pose}, head,
                                0.0, ratio, project=project)
    for p, g in zip([v, w, b], want):
        torch.testing.assert_close(p.grad, g)
    for k in weights:
        assert stats[f"gnorm_{k}"] == pytest.approx(want_norm[k], rel=1e-5)
        if k != "pose":
            assert stats[f"share_{k}"] <= ratio * (1 + 1e-9)
            assert ("projected_" + k in stats) == project
    # The head's part of the step is the rule's combination of the head gradients.
    combined = sum(mult[k] * hg[k] for k in weights)
    torch.testing.assert_close(torch.cat([w.grad.reshape(-1), b.grad]), combined)


def test_balance_on_head_needs_no_image_term():
    with pytest.raises(pmrs.ConfigError, match=r"apr\.balance_on.*apr\.w_image"):
        cfgmod.load_config(overrides=["apr.balance_on=head", "apr.w_image=0.1"])
    with pytest.raises(pmrs.ConfigError, match="apr.balance_on"):
        cfgmod.load_config(overrides=["apr.balance_on=tail"])
    assert cfgmod.load_config(overrides=["apr.balance_on=head",
                                         "apr.w_image=0"]).apr.balance_on == "head"


def test_decoupled_poses_keep_one_predicted_block():
    """apr.posemap_decouple: a row marked for rotation has the predicted rotation and the
    target's translation, the other rows the predicted translation and the target's rotation;
    the gradient reaches exactly the kept predicted entries."""
    torch.manual_seed(3)
    pred = torch.randn(3, 12, requires_grad=True)
    target = torch.randn(3, 3, 4)
    rows = torch.tensor([True, False, True])
    out = T._decoupled(pred, target, rows)
    want = target.reshape(3, 12).clone()
    rot = list(T.POSE12_ROTATION)
    trans = [3, 7, 11]
    assert sorted(rot + trans) == list(range(12))
    for i, r in enumerate(rows.tolist()):
        kept = rot if r else trans
        want[i, kept] = pred[i, kept].detach()
        # Row-major [R | t]: the kept entries are the rotation's 3x3 or the last column.
        block = out[i].detach().reshape(3, 4)
        src = pred[i].detach().reshape(3, 4) if r else target[i]
        torch.testing.assert_close(block[:, :3], src[:, :3])
    torch.testing.assert_close(out.detach(), want)
    (out * torch.arange(36.0).reshape(3, 12)).sum().backward()
    mask = torch.zeros(3, 12)
    for i, r in enumerate(rows.tolist()):
        mask[i, rot if r else trans] = 1.0
    torch.testing.assert_close(pred.grad, mask * torch.arange(36.0).reshape(3, 12))
    # A target given as 4x4 reads its 3x4 top.
    full = torch.cat([target, torch.tensor([0.0, 0, 0, 1]).expand(3, 1, 4)], 1)
    torch.testing.assert_close(T._decoupled(pred, full, rows), out)


@pytest.mark.parametrize("hw, stride, grid", [((50, 50), 6, (8, 8)), ((45, 80), 5, (9, 16)),
                                              ((240, 427), 16, (15, 26)), ((60, 80), 7, (8, 11)),
                                              ((16, 20), 2, (8, 10)), ((7, 9), 1, (7, 9))])
def test_posemap_grid_from_the_image_size(hw, stride, grid):
    h, w = hw
    assert cfgmod.posemap_stride_for(0, h, w) == stride
    assert (h // stride, w // stride) == grid
    assert cfgmod.posemap_stride_for(4, h, w) == 4  # an explicit stride is kept
    with pytest.raises(pmrs.ConfigError, match="posemap_stride"):
        cfgmod.posemap_stride_for(0, 0, w)


# -- end to end on the built-in scene --------------------------------------------------------


@pytest.fixture(scope="module")
def trained_nerf(tmp_path_factory) -> cfgmod.TrainConfig:
    """A tiny NeRF-P on a small built-in scene (64x48), trained in seconds."""
    from pmrs.nerf.train import train

    base = tmp_path_factory.mktemp("apr")
    root = base / "dataset"
    pmrs.synthetic.write_dataset(root, seed=0, width=64, height=48, train_sequences=2,
                                 test_sequences=1, frames_per_sequence=30)
    cfg = cfgmod.load_config(preset="quick", overrides=[
        f"data.root={root}", f"run_dir={base / 'run'}", "data.downsample=1",
        "data.max_eval_images=2", "model.width=32", "model.depth=2", "model.skip=1",
        "model.pos_freqs=4", "model.pose_feature_dim=16", "render.n_coarse=16",
        "render.n_fine=8", "stage1.steps=60", "stage1.batch_rays=256", "stage1.lr=1e-2",
        "stage1.eval_every=60", "stage2.steps=10", "stage2.eval_every=10",
        "apr.steps=150", "apr.batch_size=8", "apr.lr=1e-3", "apr.lr_final=1e-4",
        "apr.image_pairs=2", "apr.rvs_batch=1", "apr.w_image=0.1", "apr.w_rvs=1.0",
        "apr.feature_dim=16", "apr.feature_stride=4", "apr.rvs_pool=4", "apr.rvs_batch=2",
        "apr.rvs_refresh_every=50", "apr.eval_every=50", "apr.checkpoint_every=50",
        "apr.val_stride=8", "apr.unlabelled_fraction=0.2", "finetune.steps=4",
        "finetune.eval_every=2", "finetune.checkpoint_every=2", "device=cpu"])
    train(cfg, progress=False)
    return cfg


def test_end_to_end_beats_the_mean_pose(trained_nerf):
    s = T.train_apr(trained_nerf, progress=False)
    base, test = s["mean_pose_baseline"], s["test"]
    assert test["n"] == s["test_images"] > 0
    assert test["median_r_err_deg"] < base["median_r_err_deg"], (test, base)
    assert test["median_t_err_m"] < base["median_t_err_m"], (test, base)
    assert s["losses"]["last"] < s["losses"]["first"]
    run = Path(trained_nerf.run_dir) / "apr"
    # Every logged step: each auxiliary term's share of L_pose's gradient norm within the
    # bound, per-term losses and gradient norms and the active triplets logged.
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    train_rows = [r for r in rows if r.get("split") == "train"]
    bound = trained_nerf.apr.max_grad_ratio
    assert train_rows and bound > 0
    shares = [v for r in train_rows for k, v in r.items()
              if k.startswith("share_") and k[len("share_"):] in T.BALANCED_TERMS]
    assert shares and max(shares) <= bound * (1 + 1e-9)
    late = train_rows[-1]
    for k in ("L_pose", "L_posemap", "L_image", "L_rvs", "gnorm_pose", "gnorm_posemap",
              "triplet_active"):
        assert k in late, (k, late)
    state = ckpt.read_state(run / "best.safetensors")
    assert state["format"] == T.APR_FORMAT and state["image_size"] == [64, 48]
    # The Localizer gives the same poses as the trainer's evaluation, in dataset units.
    data = T.load_apr_data(trained_nerf)
    loc = pmrs.Localizer.load(run / "best.safetensors")
    poses = loc.localize_batch(data.test_images[:3])
    want = T.predict(s["model"], data.test_images[:3])
    scene_world = state["world"]
    want_ds = pmrs._core.data_world_map(want, scene_world["average_c2w"], scene_world["scale"],
                                        to_dataset=True)
    for p, w in zip(poses, want_ds):
        torch.testing.assert_close(p.c2w, w, rtol=1e-5, atol=1e-5)
        assert p.quaternion_wxyz.shape == (4,) and p.translation.shape == (3,)
    t_err, r_err = pmrs.metrics.pose_errors(torch.stack([p.c2w for p in poses]),
                                            pmrs._core.data_world_map(
                                                data.test_c2w[:3].double(),
                                                scene_world["average_c2w"],
                                                scene_world["scale"], to_dataset=True))
    assert t_err.shape == (3,)
    img = pmrs.Localizer.load(run / "best.safetensors").localize(_f32(data.test_images[0]))
    torch.testing.assert_close(img.c2w, poses[0].c2w, rtol=1e-5, atol=1e-5)
    with pytest.raises(FileNotFoundError):
        pmrs.Localizer.load(run / "nope.safetensors")
    with pytest.raises(pmrs.CheckpointError, match="not an APR"):
        pmrs.Localizer.load(ckpt.latest_checkpoint(trained_nerf.run_dir))
    # PMNet_ud starts from it and (select = "last") keeps what fine-tuning produced.
    u = T.finetune_apr(trained_nerf, progress=False)
    assert u["unlabelled_images"] > 0 and u["steps"] == 4
    assert u["best_val"]["step"] == 4 and "median_t_err_m" in u["test"]
    start = ckpt.read_tensors(run / "best.safetensors")
    tuned = ckpt.read_tensors(Path(trained_nerf.run_dir) / "apr_ud" / "best.safetensors")
    assert any(not torch.equal(start[k], tuned[k]) for k in start)
    # select = "val": the better of the start and the fine-tuned models on validation.
    v = T.finetune_apr(cfgmod.replace(trained_nerf, **{"finetune.select": "val",
                                                       "finetune.run_name": "ud_val"}),
                       progress=False)
    assert v["best_val"]["score"] <= s["best_val"]["score"] + 1e-9
    # Refined pseudo-labels: the starting model's poses of the unlabelled images refined
    # against the NeRF-P (deterministic), and L_pose against them as a logged term.
    pc = cfgmod.replace(trained_nerf, **{"finetune.pseudo_iterations": 3,
                                         "finetune.run_name": "ud_pseudo",
                                         "finetune.log_every": 1})
    w = T.finetune_apr(pc, progress=False)
    assert w["pseudo_labels"]["iterations"] == 3 and w["best_val"]["step"] == 4
    rows = [json.loads(x) for x in
            (Path(pc.run_dir) / "ud_pseudo" / "metrics.jsonl").read_text().splitlines()]
    logged = [r for r in rows if r.get("split") == "train"]
    assert logged and all("L_pseudo" in r and "gnorm_pseudo" in r for r in logged), logged[-1]
    # finetune.bound_pseudo: the term's share of the anchor's gradient stays within
    # apr.max_grad_ratio (with a weight that takes it far beyond unbounded).
    bound = pc.apr.max_grad_ratio
    share = {}
    for bounded in (False, True):
        name = f"ud_pseudo_{bounded}"
        T.finetune_apr(cfgmod.replace(pc, **{"finetune.w_pseudo": 1e4,
                                             "finetune.bound_pseudo": bounded,
                                             "finetune.run_name": name}), progress=False)
        share[bounded] = [json.loads(x).get("share_pseudo") for x in
                          (Path(pc.run_dir) / name / "metrics.jsonl").read_text().splitlines()
                          if json.loads(x).get("split") == "train"]
    assert share[True] and all(x is not None and x <= bound * (1 + 1e-9) for x in share[True])
    assert max(share[False]) > bound, share[False]
    teacher = T.build_apr(pc, "cpu", announce=False)
    teacher.load_state_dict(start)
    nerf = T.load_nerf(pc, "cpu")
    labels = T._pseudo_labels(teacher, nerf, pc, data)
    assert labels.shape == (data.unlabelled_images.shape[0], 3, 4)
    assert torch.equal(labels, T._pseudo_labels(teacher, nerf, pc, data))
    direct = pmrs.refine.refine(nerf, data.unlabelled_images.all(), data.intrinsics,
                                T.predict(teacher, data.unlabelled_images).float(),
                                T.settings_of(pc, data), iterations=3).c2w
    torch.testing.assert_close(labels, direct[:, :3].float(), rtol=0, atol=0)


def test_weight_average_follows_its_recursion(trained_nerf):
    """apr.ema_decay: every checkpoint holds the raw weights and their average; the average
    of step k + 1 is d * avg_k + (1 - d) * w_{k+1} with d = min(decay, (2 + k) / (11 + k));
    validation keeps, and the test evaluates, the average."""
    decay = 0.6
    c = cfgmod.replace(trained_nerf, **{"apr.steps": 4, "apr.eval_every": 4,
                                        "apr.checkpoint_every": 1, "apr.ema_decay": decay,
                                        "apr.run_name": "ema"})
    s = T.train_apr(c, progress=False)
    run = Path(c.run_dir) / "ema"
    states = {k: ckpt.read_tensors(ckpt.checkpoint_path(run, k)) for k in range(1, 5)}
    names = [k for k in states[1] if not k.startswith("ema.")]
    assert names and all("ema." + k in states[1] for k in names)
    for k in range(1, 4):
        d = min(decay, (2.0 + k) / (11.0 + k))
        for name in names:
            want = d * states[k]["ema." + name] + (1 - d) * states[k + 1][name]
            torch.testing.assert_close(states[k + 1]["ema." + name], want, rtol=1e-6,
                                       atol=1e-7)
    best = ckpt.read_tensors(run / "best.safetensors")
    assert set(best) == set(names)
    assert all(torch.equal(best[k], states[4]["ema." + k]) for k in names)
    assert any(not torch.equal(best[k], states[4][k]) for k in names)
    data = T.load_apr_data(c)
    net = T.build_apr(c, "cpu", announce=False)
    net.load_state_dict(best)
    e = T.evaluate(net, data.test_images, data.test_c2w, data.scale)
    assert e["median_t_err_m"] == s["test"]["median_t_err_m"]
    with pytest.raises(pmrs.ConfigError, match="apr.ema_decay"):
        cfgmod.replace(trained_nerf, **{"apr.ema_decay": 1.0})


def test_finetuning_an_averaged_model_keeps_an_average_from_its_start(trained_nerf):
    """finetune.ema_decay (None: apr.ema_decay): PMNet_ud of a model trained with a moving
    average keeps one, started at the starting model and without the ramp: the average of step
    k + 1 is d * avg_k + (1 - d) * w_{k+1}, that of step 1 from the starting weights; the kept
    model is the last average. finetune.ema_decay = 0 fine-tunes the raw weights."""
    decay = 0.6
    c = cfgmod.replace(trained_nerf, **{"apr.steps": 3, "apr.eval_every": 3,
                                        "apr.checkpoint_every": 3, "apr.ema_decay": decay,
                                        "apr.run_name": "ema_src", "finetune.init": "ema_src",
                                        "finetune.steps": 3, "finetune.eval_every": 3,
                                        "finetune.checkpoint_every": 1,
                                        "finetune.run_name": "ema_ud"})
    T.train_apr(c, progress=False)
    start = ckpt.read_tensors(Path(c.run_dir) / "ema_src" / "best.safetensors")
    T.finetune_apr(c, progress=False)
    run = Path(c.run_dir) / "ema_ud"
    states = {k: ckpt.read_tensors(ckpt.checkpoint_path(run, k)) for k in range(1, 4)}
    names = [k for k in states[1] if not k.startswith("ema.")]
    assert names and all("ema." + k in states[1] for k in names)
    floats = [k for k in names if states[1][k].is_floating_point()]
    prev = {k: start[k] for k in floats}
    moved = False
    for k in range(1, 4):
        for name in floats:
            want = decay * prev[name] + (1 - decay) * states[k][name]
            torch.testing.assert_close(states[k]["ema." + name], want, rtol=1e-6, atol=1e-7)
            moved = moved or not torch.equal(states[k][name], start[name])
        prev = {n: states[k]["ema." + n] for n in floats}
    assert moved
    best = ckpt.read_tensors(run / "best.safetensors")
    assert all(torch.equal(best[k], states[3]["ema." + k]) for k in floats)
    raw = cfgmod.replace(c, **{"finetune.ema_decay": 0.0, "finetune.run_name": "raw_ud"})
    T.finetune_apr(raw, progress=False)
    last = ckpt.read_tensors(ckpt.checkpoint_path(Path(c.run_dir) / "raw_ud", 3))
    assert not any(k.startswith("ema.") for k in last)
    with pytest.raises(pmrs.ConfigError, match=r"finetune\.ema_decay: 0\.6: this run keeps a "
                                               r"moving average.* written without one; resume "
                                               r"with finetune\.ema_decay = 0,"):
        T.finetune_apr(cfgmod.replace(raw, **{"finetune.ema_decay": None}), progress=False,
                       resume=True)
    with pytest.raises(pmrs.ConfigError, match="finetune.ema_decay"):
        cfgmod.replace(c, **{"finetune.ema_decay": 1.0})


def test_finetune_average_setting_and_resume_of_a_run_started_otherwise(trained_nerf):
    """finetune.ema_decay > 0 averages the fine-tuning of a model trained without an average;
    resuming a run with an averaging setting other than the one it was started with is a
    ConfigError naming the key, and its checkpoints stay where they are."""
    c = cfgmod.replace(trained_nerf, **{"apr.steps": 2, "apr.eval_every": 2,
                                        "apr.checkpoint_every": 2, "apr.ema_decay": 0.0,
                                        "apr.run_name": "raw_src", "finetune.init": "raw_src",
                                        "finetune.steps": 2, "finetune.eval_every": 2,
                                        "finetune.checkpoint_every": 1,
                                        "finetune.ema_decay": 0.5, "finetune.run_name": "avg_ud"})
    T.train_apr(c, progress=False)
    T.finetune_apr(c, progress=False)
    run = Path(c.run_dir) / "avg_ud"
    assert any(k.startswith("ema.") for k in ckpt.read_tensors(ckpt.checkpoint_path(run, 2)))
    before = sorted(p.name for p in (run / ckpt.CHECKPOINT_DIR).iterdir())
    for decay, has in ((0.0, "with"), (None, "with")):
        # None: apr.ema_decay, here 0 (off).
        other = cfgmod.replace(c, **{"finetune.ema_decay": decay, "finetune.steps": 3})
        with pytest.raises(pmrs.ConfigError,
                           match=rf"finetune\.ema_decay: 0\.0: .* written {has} one; resume "
                                 r"with finetune\.ema_decay = a decay in \(0, 1\)"):
            T.finetune_apr(other, progress=False, resume=True)
    assert sorted(p.name for p in (run / ckpt.CHECKPOINT_DIR).iterdir()) == before
    # The same setting resumes.
    s = T.finetune_apr(cfgmod.replace(c, **{"finetune.steps": 3}), progress=False, resume=True)
    assert s["step"] == 3


@pytest.mark.parametrize("decouple", [False, True])
def test_head_rule_step_in_one_pass_and_one_render(trained_nerf, monkeypatch, decouple):
    """apr.balance_on = "head": the real batch and the RVS views go through the APR in one
    pass (batch norm in train mode for the real rows only) and L_posemap's and L_rvs's
    PoseMaps come from one render call; the step's gradients, statistics and running
    statistics equal those of two passes and two renders (the path without the merge)."""
    c = cfgmod.replace(trained_nerf, **{"apr.experiment": 4, "apr.balance_on": "head",
                                        "apr.w_image": 0.0, "apr.posemap_decouple": decouple})
    nerf_p = T.load_nerf(c, "cpu")
    data = T.load_apr_data(c)
    start = int(c.apr.posemap_start * c.apr.steps)
    renders: list[int] = []
    passes: list[int] = []
    real_posemap, real_call = T._posemap, A.AprNet.__call__

    def counting_posemap(nerf_, cfg, data_, c2w, hist, *, grad):
        if grad:
            renders.append(c2w.shape[0])
        return real_posemap(nerf_, cfg, data_, c2w, hist, grad=grad)

    def counting_call(self, images, **kw):
        passes.append(images.shape[0])
        return real_call(self, images, **kw)

    monkeypatch.setattr(T, "_posemap", counting_posemap)
    monkeypatch.setattr(A.AprNet, "__call__", counting_call)
    runs = {}
    for merge in (False, True):
        torch.manual_seed(0)
        net = T.build_apr(c, "cpu", announce=False)
        opt = torch.optim.SGD(net.parameters(), lr=0.0)  # the gradients stay comparable
        cache, pool = T._Views(data.train_c2w, data.train_hist, c, data), T._RvsPool()
        cache.posemaps(nerf_p, c, data, list(range(data.train_c2w.shape[0])), "cpu")
        pool.get(nerf_p, c, data, start, "cpu")
        renders.clear()
        passes.clear()
        stats = T._apr_step(net, nerf_p, c, data, opt, start, "cpu", cache, pool, merge=merge)
        runs[merge] = ({k: (v.detach().clone(), None if v.grad is None else v.grad.clone())
                        for k, v in net.named_parameters().items()}, stats, list(renders),
                       list(passes))
    (p_sep, s_sep, r_sep, a_sep), (p_one, s_one, r_one, a_one) = runs[False], runs[True]
    batch, rvs = c.apr.batch_size, c.apr.rvs_batch
    assert r_sep == [batch, rvs] and r_one == [batch + rvs]
    assert a_sep == [batch, rvs] and a_one == [batch + rvs]
    for k, (v, g) in p_sep.items():
        v1, g1 = p_one[k]
        torch.testing.assert_close(v1, v, rtol=1e-6, atol=1e-7, msg=k)  # running statistics
        assert (g is None) == (g1 is None), k
        if g is not None:
            # One pass sums the convolutions' weight gradients in another order: measured up
            # to 3.4e-6 of the largest entry on one thread (1e-6 held on two).
            torch.testing.assert_close(g1, g, rtol=1e-4, atol=1e-5 * float(g.abs().max()),
                                       msg=k)
    assert set(s_sep) == set(s_one) and s_sep["share_posemap"] > 0
    assert s_sep["share_rvs_posemap"] > 0
    for k in s_sep:
        # A cosine near 0 (nearly orthogonal gradients) moves by the rounding of its dot
        # product: measured 1.4e-6 on one thread.
        tol = 1e-5 if k.startswith("cos_") else 1e-7
        assert s_one[k] == pytest.approx(s_sep[k], rel=1e-4, abs=tol), k


@pytest.mark.parametrize("option", ["none", "decouple", "head", "ema"])
def test_apr_resume_equals_uninterrupted(trained_nerf, tmp_path, option):
    over = {"apr.steps": 6, "apr.eval_every": 3, "apr.checkpoint_every": 3,
            "apr.rvs_refresh_every": 2}
    # Each option against the same run without it (L_image off for the head rule, which
    # needs that).
    base = {"decouple": {}, "none": {}, "head": {"apr.w_image": 0.0}, "ema": {}}[option]
    changed = {"decouple": {"apr.posemap_decouple": True}, "none": {},
               "head": {"apr.balance_on": "head"}, "ema": {"apr.ema_decay": 0.5}}[option]
    a = cfgmod.replace(trained_nerf, **over, **base, **changed,
                       **{"apr.run_name": f"full_{option}"})
    b = cfgmod.replace(trained_nerf, **over, **base, **changed,
                       **{"apr.run_name": f"part_{option}"})
    full = T.train_apr(a, progress=False)["model"]
    s = T.train_apr(b, progress=False, stop_after=4)
    assert s["interrupted"]
    part = T.train_apr(b, progress=False, resume=True)["model"]
    for k, v in full.named_parameters().items():
        assert torch.equal(v, part.named_parameters()[k]), k
    if changed:
        # The option acts: the same run without it ends elsewhere.
        c = cfgmod.replace(trained_nerf, **over, **base,
                           **{"apr.run_name": f"without_{option}"})
        other = T.train_apr(c, progress=False)["model"]
        assert any(not torch.equal(v, other.named_parameters()[k])
                   for k, v in full.named_parameters().items())


def test_cli_errors(tmp_path):
    r = subprocess.run([sys.executable, "-m", "pmrs", "weights", "import-vgg16",
                        str(tmp_path / "nope.pth"), str(tmp_path / "out.safetensors")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "nope.pth" in r.stderr
    r = subprocess.run([sys.executable, "-m", "pmrs", "apr", "train", "--run-dir",
                        str(tmp_path / "none"), "--no-progress"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "no NeRF checkpoint" in r.stderr


@pytest.mark.parametrize("mode,project", [("all", False), ("all", True),
                                          ("projection", True)])
def test_loss_balancing_per_pose_block(mode, project):
    """_optimise_on_head(blocks=...) (apr.balance_blocks): the projection per block (a block
    of a term opposing L_pose's same block), and the bound per block (``"all"``, each against
    L_pose's gradient in its block) or on the whole (``"projection"``); checked against the
    rule written out on autograd's head gradients of the terms taken through one block at a
    time (the other block's entries detached), and the step's gradient of every parameter
    against autograd on the sum of those terms with each block's coefficients."""
    torch.manual_seed(11)
    v = torch.randn(5, 3, requires_grad=True)
    w = torch.randn(12, 5, requires_grad=True)
    b = torch.randn(12, requires_grad=True)
    x, xr = torch.randn(4, 3), torch.randn(2, 3)
    target, t3 = torch.randn(4, 12), torch.randn(2, 12)
    rot = torch.zeros(12, dtype=torch.bool)
    rot[list(T.POSE12_ROTATION)] = True
    # L_pose mostly rotation, the PoseMap term mostly translation, and opposing L_pose in the
    # rotation block (a conflict to project there) while agreeing on the whole, as measured
    # on fox's head gradients.
    scale = torch.where(rot, 1.0, 0.3)
    pm_scale = torch.where(rot, -0.5, 40.0) * torch.rand(12)  # per entry: not parallel

    def outputs():
        return (torch.tanh(x @ v.T) @ w.T + b, torch.tanh(xr @ v.T) @ w.T + b)

    def terms(pose, r_pose):
        return {"pose": (((pose - target) * scale) ** 2).mean(),
                "posemap": (((pose - target) ** 2) * pm_scale).mean(),
                "rvs_posemap": 5.0 * ((r_pose - t3) ** 2).mean()}

    def through_block(p, m):
        return torch.where(m, p, p.detach())

    weights = {"pose": 1.0, "posemap": 2.0, "rvs_posemap": 0.5}
    head, ratio = [w, b], 0.5
    blocks = {"rot": rot, "trans": ~rot}
    hg: dict[str, dict[str, torch.Tensor]] = {}
    for name, m in blocks.items():
        pose, r_pose = outputs()
        tb = terms(through_block(pose, m), through_block(r_pose, m))
        hg[name] = {k: torch.cat([g.reshape(-1) for g in torch.autograd.grad(
            weights[k] * t, head, retain_graph=True)]) for k, t in tb.items()}
    pose, r_pose = outputs()
    whole = {k: torch.cat([g.reshape(-1) for g in torch.autograd.grad(
        weights[k] * t, head, retain_graph=True)]) for k, t in terms(pose, r_pose).items()}
    # The blocks' head gradients sum to the whole (disjoint rows); the conflict is the
    # rotation block's alone.
    torch.testing.assert_close(hg["rot"]["posemap"] + hg["trans"]["posemap"], whole["posemap"])
    assert float(hg["rot"]["posemap"] @ hg["rot"]["pose"]) < 0
    assert float(whole["posemap"] @ whole["pose"]) > 0
    # The rule written out: projection per block, then the bound.
    proj: dict[str, dict[str, torch.Tensor]] = {n: {} for n in blocks}
    coef: dict[str, dict[str, float]] = {n: {} for n in blocks}
    for name in blocks:
        gp = hg[name]["pose"]
        for k in ("posemap", "rvs_posemap"):
            g, c = hg[name][k], 0.0
            dot = float(g @ gp)
            if project and dot < 0:
                c = dot / float(gp @ gp)
                g = g - c * gp
            proj[name][k], coef[name][k] = g, c
    mult: dict[str, dict[str, float]] = {}
    for name in blocks:
        mu = {}
        for k in ("posemap", "rvs_posemap"):
            if mode == "all":
                mu[k] = min(1.0, ratio * float(hg[name]["pose"].norm())
                            / float(proj[name][k].norm()))
            else:
                n = sum(float(proj[o][k].norm()) ** 2 for o in blocks) ** 0.5
                mu[k] = min(1.0, ratio * float(whole["pose"].norm()) / n)
        mu["pose"] = 1.0 - sum(mu[k] * coef[name][k] for k in ("posemap", "rvs_posemap"))
        mult[name] = mu
    if mode == "all":  # the blocks' bounds differ: one bound on the whole would not give them
        assert mult["rot"]["posemap"] != pytest.approx(mult["trans"]["posemap"])
    pose, r_pose = outputs()
    tot = sum(mult[name][k] * weights[k] * t for name, m in blocks.items()
              for k, t in terms(through_block(pose, m), through_block(r_pose, m)).items())
    want = torch.autograd.grad(tot, [v, w, b])
    opt = torch.optim.SGD([v, w, b], lr=0.0)
    pose, r_pose = outputs()
    stats = T._optimise_on_head(opt, terms(pose, r_pose), weights,
                                {"pose": pose, "posemap": pose, "rvs_posemap": r_pose}, head,
                                0.0, ratio, project=project, blocks=mode)
    for p, g in zip([v, w, b], want):
        torch.testing.assert_close(p.grad, g)
    assert tuple(blocks) == T.BLOCK_NAMES
    for k in weights:
        norms = [stats[f"gnorm_{k}_{name}"] for name in blocks]
        assert stats[f"gnorm_{k}"] == pytest.approx(sum(n * n for n in norms) ** 0.5, rel=1e-6)
        if k == "pose":
            continue
        assert stats[f"share_{k}"] <= ratio * (1 + 1e-9)
        for name in blocks:
            assert stats[f"scale_{k}_{name}"] == pytest.approx(mult[name][k], rel=1e-6)
            if mode == "all":
                assert stats[f"share_{k}_{name}"] <= ratio * (1 + 1e-9)
        assert ("projected_" + k in stats) == project
    if project:
        assert stats["projected_posemap"] == 1.0 and stats["cos_posemap_rot"] < 0
    # The totals' cosine is that of the whole (unprojected) gradients.
    assert stats["cos_posemap"] == pytest.approx(float(
        whole["posemap"] @ whole["pose"] / (whole["posemap"].norm() * whole["pose"].norm())),
        rel=1e-5)


def test_balance_blocks_needs_the_head_rule():
    with pytest.raises(pmrs.ConfigError, match=r"apr\.balance_blocks.*apr\.balance_on"):
        cfgmod.load_config(overrides=["apr.balance_blocks=all"])
    with pytest.raises(pmrs.ConfigError, match="apr.balance_blocks"):
        cfgmod.load_config(overrides=["apr.balance_blocks=rotation", "apr.balance_on=head",
                                      "apr.w_image=0"])
    with pytest.raises(pmrs.ConfigError, match=r"apr\.balance_blocks.*apr\.project_conflicts"):
        cfgmod.load_config(overrides=["apr.balance_blocks=projection", "apr.balance_on=head",
                                      "apr.w_image=0"])
    c = cfgmod.load_config(overrides=["apr.balance_blocks=projection", "apr.balance_on=head",
                                      "apr.w_image=0", "apr.project_conflicts=true"])
    assert c.apr.balance_blocks == "projection"
    assert cfgmod.load_config(overrides=["apr.balance_blocks=all", "apr.balance_on=head",
                                         "apr.w_image=0"]).apr.balance_blocks == "all"
