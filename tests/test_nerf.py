"""NeRF-H / NeRF-P models (pmrs.nerf): against a plain PyTorch reference, gradients, freezing,
training, checkpoints and resume."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

import pmrs
from pmrs import nerf
from pmrs.nerf import checkpoint as ckpt
from pmrs import config as cfgmod
from pmrs.apr import train as T
from pmrs.nerf.train import evaluate_psnr, load_scene_tensors, train

SMALL = dict(width=16, depth=3, skip=1, pos_freqs=3, dir_freqs=2, appearance_dim=4,
             histogram_bins=10, transient=True, transient_dim=3, pose_feature_dim=8)


def small_model(dtype: str = "float64") -> nerf.NerfModel:
    torch.manual_seed(0)
    return nerf.NerfModel(**SMALL, dtype=dtype)


# -- a plain PyTorch NeRF-H field and renderer, from the model's named variables -----------


def encode(x: torch.Tensor, freqs: int) -> torch.Tensor:
    out = [x]
    for k in range(freqs):
        out += [torch.sin(2.0**k * x), torch.cos(2.0**k * x)]
    return torch.cat(out, -1)


def ref_field(p: dict, prefix: str, pts, dirs, hist, cfg: dict):
    lin = lambda name, x: F.linear(x, p[f"{prefix}.{name}.weight"], p[f"{prefix}.{name}.bias"])
    x = encode(pts, cfg["pos_freqs"])
    h = x
    for i in range(cfg["depth"]):
        if cfg["skip"] and i == cfg["skip"]:
            h = torch.cat([x, h], -1)
        h = torch.relu(lin(f"xyz_encoding_{i + 1}", h))
    sigma = F.softplus(lin("static_sigma", h)).squeeze(-1)
    feat = lin("xyz_encoding_final", h)
    r, n = pts.shape[:2]
    d = encode(dirs[:, None, :].expand(r, n, 3), cfg["dir_freqs"])
    a = lin("appearance_embedding", hist).expand(r, -1)[:, None, :].expand(r, n, -1)
    rgb = torch.sigmoid(lin("static_rgb", torch.relu(lin("dir_encoding",
                                                         torch.cat([feat, d, a], -1)))))
    return sigma, rgb, h


def ref_render(model: nerf.NerfModel, o, d, hist, near, far, n, bg):
    """Deterministic samples (linspace, no importance samples), static colour."""
    p = model.named_parameters()
    cfg = model.config
    t = torch.linspace(near, far, n, dtype=o.dtype)[None].expand(o.shape[0], n)
    pts = o[:, None] + d[:, None] * t[..., None]
    sigma, rgb, h = ref_field(p, "fine", pts, d, hist, cfg)
    delta = torch.cat([t[:, 1:] - t[:, :-1], torch.full_like(t[:, :1], pmrs.sampling.NERFW_LAST_DELTA)], 1)
    tau = sigma * delta
    trans = torch.exp(-(torch.cumsum(tau, 1) - tau))
    w = trans * (1 - torch.exp(-tau))
    colour = (w[..., None] * rgb).sum(1) + (1 - w.sum(1, keepdim=True)) * bg
    hidden = torch.relu(F.linear(h, p["pose.pose_1.weight"], p["pose.pose_1.bias"]))
    per_sample = F.linear(hidden, p["pose.pose_2.weight"], p["pose.pose_2.bias"])
    feats = (w.detach()[..., None] * per_sample).sum(1)
    return colour, (w * t).sum(1), feats


def rays(r: int, dtype=torch.float64):
    g = torch.Generator().manual_seed(3)
    o = (torch.rand(r, 3, generator=g, dtype=dtype) - 0.5) * 0.2
    d = torch.randn(r, 3, generator=g, dtype=dtype) * 0.3 + torch.tensor([0.0, 0.0, -1.0], dtype=dtype)
    return o, d / d.norm(dim=-1, keepdim=True)


def test_render_matches_plain_pytorch_reference():
    m = small_model()
    o, d = rays(7)
    hist = nerf.luminance_histogram(torch.rand(4, 5, 3, dtype=torch.float64))
    s = nerf.RenderSettings(near=0.3, far=2.0, n_coarse=12, n_fine=0, background=0.7)
    out = m.render_rays(o, d, hist, s, pose=True)
    want_rgb, want_depth, want_feats = ref_render(m, o, d, hist, 0.3, 2.0, 12, 0.7)
    torch.testing.assert_close(out.rgb, want_rgb, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(out.depth, want_depth, rtol=1e-10, atol=1e-12)
    # PoseMap features: the linear head composited after the weights equals compositing the
    # per-sample features (exact).
    torch.testing.assert_close(out.pose_features, want_feats, rtol=1e-10, atol=1e-12)
    assert out.rgb.shape == (7, 3) and out.opacity.shape == (7,)
    assert out.rgb_transient is None


def test_luminance_histogram_matches_reference():
    img = torch.rand(2, 6, 5, 3, dtype=torch.float64)
    y = (img * torch.tensor([0.2126, 0.7152, 0.0722], dtype=torch.float64)).sum(-1)
    idx = (y * 10).floor().clamp(0, 9).long().reshape(2, -1)
    want = torch.stack([torch.bincount(i, minlength=10) for i in idx]).double() / 30
    torch.testing.assert_close(nerf.luminance_histogram(img), want)


def test_gradients_reach_both_groups_and_the_pose():
    m = small_model()
    o, d = rays(5)
    hist = torch.full((1, 10), 0.1, dtype=torch.float64)
    s = nerf.RenderSettings(near=0.3, far=2.0, n_coarse=8, n_fine=8, seed=1, transient=True)
    out = m.render_rays(o, d, hist, s, pose=True)
    loss = nerf.nerfw_loss(out.rgb_transient, torch.rand(5, 3, dtype=torch.float64),
                           beta=out.beta, transient_sigma=out.transient_sigma)
    loss = loss + out.pose_features.square().mean()
    loss.backward()
    params = m.named_parameters()
    assert all(params[k].grad is not None for k in params if k.startswith(("fine.", "pose.")))
    # Colour and pose group are trained by different losses; the decoder is not used here.
    assert params["decoder.decoder_1.weight"].grad is None
    assert out.beta.min() >= nerf.BETA_MIN - 1e-12


def test_posemap_gradcheck_wrt_pose():
    m = small_model()
    m.set_trainable("color", False)
    m.set_trainable("pose", False)
    k = pmrs.camera.Intrinsics(20.0, 20.0, 12.0, 8.0, 24, 16)
    hist = torch.full((1, 10), 0.1, dtype=torch.float64)
    s = nerf.RenderSettings(near=0.5, far=2.0, n_coarse=6, n_fine=0, detach_weights=False)
    c2w = torch.eye(4, dtype=torch.float64)[:3][None].clone()
    c2w[0, :, 3] = torch.tensor([0.05, -0.1, 0.2], dtype=torch.float64)
    c2w.requires_grad_(True)
    f = lambda c: m.render_posemap(c, k, hist, s, stride=8)  # 2 x 3 grid
    assert f(c2w).shape == (1, 2, 3, 8)
    assert torch.autograd.gradcheck(f, (c2w,), eps=1e-6, atol=1e-6, rtol=1e-4)
    assert torch.autograd.gradcheck(lambda c: m.decode_pose(f(c)), (c2w,), eps=1e-6,
                                    atol=1e-6, rtol=1e-4)


def test_pose_branch_leaves_colour_unchanged():
    m = small_model()
    o, d = rays(6)
    hist = torch.full((1, 10), 0.1, dtype=torch.float64)
    s = nerf.RenderSettings(near=0.3, far=2.0, n_coarse=8, n_fine=8)
    before = m.render_rays(o, d, hist, s).rgb
    with torch.no_grad():
        for name, p in m.named_parameters("pose").items():
            p.add_(torch.randn_like(p))
    after = m.render_rays(o, d, hist, s, pose=True)
    assert torch.equal(after.rgb, before)


def test_image_render_chunking_and_any_resolution():
    m = small_model("float32")
    hist = torch.full((1, 10), 0.1)
    s = nerf.RenderSettings(near=0.3, far=2.0, n_coarse=8, n_fine=4)
    c2w = torch.eye(4)
    for w, h in [(7, 5), (13, 11)]:
        k = pmrs.camera.Intrinsics(10.0, 10.0, w / 2, h / 2, w, h)
        a = m.render_image(c2w, k, hist, s, chunk=9)
        b = m.render_image(c2w, k, hist, s, chunk=100000)
        assert a.rgb.shape == (h, w, 3) and a.depth.shape == (h, w)
        torch.testing.assert_close(a.rgb, b.rgb)
        assert not a.rgb.requires_grad
    with pytest.raises(pmrs.ConfigError, match="chunk"):
        m.render_image(c2w, k, hist, s, chunk=0)


def test_errors_name_the_argument():
    m = small_model("float32")
    o, d = rays(3, torch.float32)
    hist = torch.full((1, 10), 0.1)
    s = nerf.RenderSettings(near=0.3, far=2.0)
    with pytest.raises(pmrs.DTypeError, match="origins"):
        m.render_rays(o.double(), d, hist, s)
    with pytest.raises(pmrs.ShapeError, match="histogram"):
        m.render_rays(o, d, torch.full((1, 7), 0.1), s)
    with pytest.raises(pmrs.ConfigError, match="far"):
        m.render_rays(o, d, hist, s.replace(far=0.1))
    with pytest.raises(pmrs.ConfigError, match="width"):
        nerf.NerfModel(width=15)
    with pytest.raises(pmrs.DeviceError, match="device"):
        nerf.NerfModel(device="tpu")
    with pytest.raises(pmrs.ArgumentTypeError, match="settings"):
        m.render_rays(o, d, hist, object())
    sd = m.state_dict()
    sd.pop("fine.static_rgb.bias")
    with pytest.raises(pmrs.ConfigError, match="fine.static_rgb.bias"):
        m.load_state_dict(sd)


def test_state_dict_round_trip():
    a = small_model("float32")
    torch.manual_seed(9)
    b = nerf.NerfModel(**SMALL)
    b.load_state_dict(a.state_dict())
    for k, v in a.named_parameters().items():
        assert torch.equal(v, b.named_parameters()[k]), k


# -- training ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("builtin") / "dataset"
    pmrs.synthetic.write_dataset(root, seed=0, width=80, height=60, train_sequences=2,
                                 test_sequences=1, frames_per_sequence=12)
    return root


def tiny_config(root: Path, run_dir: Path, **over) -> cfgmod.TrainConfig:
    overrides = [
        f"data.root={root}", f"run_dir={run_dir}", "data.downsample=2", "data.max_eval_images=2",
        "model.width=32", "model.depth=2", "model.skip=1", "model.pos_freqs=4",
        "model.dir_freqs=2", "model.appearance_dim=4", "model.transient=true",
        "model.transient_dim=3", "model.pose_feature_dim=16", "render.n_coarse=16",
        "render.n_fine=8", "render.posemap_stride=8", "stage1.steps=40",
        "stage1.batch_rays=256", "stage1.lr=5e-3", "stage1.lr_final=1e-3",
        "stage1.eval_every=20", "stage1.checkpoint_every=20", "stage1.log_every=10",
        "stage2.steps=8", "stage2.batch_poses=4", "stage2.eval_every=4",
        "stage2.checkpoint_every=4", "stage2.log_every=2", "device=cpu",
    ] + [f"{k}={v}" for k, v in over.items()]
    return cfgmod.load_config(preset="quick", overrides=overrides)


def test_short_training_lowers_loss_and_raises_psnr(tiny_dataset, tmp_path):
    # No transient branch: NeRF-W's transient part absorbs much of the colour early on, and
    # the static render (what is evaluated) improves only later.
    cfg = tiny_config(tiny_dataset, tmp_path / "run", **{
        "model.transient": "false", "stage1.steps": 100, "stage1.lr": "1e-2",
        "stage1.eval_every": 50, "stage1.checkpoint_every": 50})
    scene = load_scene_tensors(cfg, tmp_path / "run")
    from pmrs.nerf.train import build_model

    before = evaluate_psnr(build_model(cfg, "cpu"), cfg, scene)["psnr"]
    summary = train(cfg, progress=False)
    assert not summary["interrupted"]
    after = summary["final"]["psnr"]
    assert after > before + 0.5, (before, after)
    loss = summary["losses"]["stage1"]
    assert loss["last"] < 0.7 * loss["first"], loss
    assert summary["losses"]["stage2"]["last"] < summary["losses"]["stage2"]["first"]
    assert math.isfinite(summary["final"]["median_t_err_m"])
    run = tmp_path / "run"
    assert (run / "config.toml").is_file() and (run / "summary.json").is_file()
    assert cfgmod.load_config(run / "config.toml") == cfg
    assert list((run / "tb").glob("events.out.tfevents.*"))
    lines = (run / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["global_step"] for x in lines] == [50, 100, 104, 108]


def test_hold_out_val_trains_the_nerf_without_the_apr_validation_frames(tiny_dataset,
                                                                        tmp_path):
    from pmrs.nerf.train import validation_frames

    full = load_scene_tensors(tiny_config(tiny_dataset, tmp_path / "a"), tmp_path / "a")
    cfg = tiny_config(tiny_dataset, tmp_path / "b", **{"data.hold_out_val": "true",
                                                        "apr.val_stride": 5})
    held = load_scene_tensors(cfg, tmp_path / "b")
    n = full.c2w.shape[0]
    val = validation_frames(n, 5)
    assert val == [4, 9, 14, 19] and n == 24
    keep = [i for i in range(n) if i not in val]
    assert held.c2w.shape[0] == len(keep)
    assert torch.equal(held.c2w, full.c2w[keep])
    assert torch.equal(held.focal, full.focal[keep])
    for j, i in enumerate(keep):
        assert torch.equal(held.images[j], full.images[i])
        assert torch.equal(held.histograms[j], full.histograms[i])
    # The APR's validation split is the frames the NeRF did not see.
    data = T.load_apr_data(cfg)
    assert torch.equal(data.val_c2w, full.c2w[val])


def test_a_colour_only_nerf_is_finished_after_stage_one(tiny_dataset, tmp_path):
    cfg = tiny_config(tiny_dataset, tmp_path / "run", **{"stage1.steps": 4, "stage2.steps": 0,
                                                          "stage1.checkpoint_every": 2})
    with pytest.raises(pmrs.CheckpointError, match="no NeRF checkpoint"):
        T.load_nerf(cfg, "cpu")
    train(cfg, progress=False)
    model = T.load_nerf(cfg, "cpu")
    assert not any(p.requires_grad for p in model.parameters())
    # The same checkpoints do not make a finished run of a configuration with a stage 2.
    with pytest.raises(pmrs.CheckpointError, match="not finished"):
        T.load_nerf(cfgmod.replace(cfg, **{"stage2.steps": 3}), "cpu")


def test_stage_two_leaves_colour_bit_identical_and_resume_equals_uninterrupted(tiny_dataset,
                                                                              tmp_path):
    full = tiny_config(tiny_dataset, tmp_path / "full", **{"stage1.steps": 12,
                                                            "stage2.steps": 6})
    s_full = train(full, progress=False)
    m_full = s_full["model"]

    part = tiny_config(tiny_dataset, tmp_path / "part", **{"stage1.steps": 12,
                                                            "stage2.steps": 6})
    # Interrupt in stage 1 (between checkpoints), resume, interrupt in stage 2, resume.
    s = train(part, progress=False, stop_after=7)
    assert s["interrupted"] and s["global_step"] == 7
    colour_after_stage1 = None
    train_s_7 = ckpt.read_state(ckpt.latest_checkpoint(tmp_path / "part"))["train_s"]["1"]
    assert train_s_7 > 0
    s = train(part, progress=False, resume=True, stop_after=12)
    assert s["interrupted"] and s["global_step"] == 12
    # The training-time axis goes on counting across a resume (it does not restart at 0).
    train_s_12 = ckpt.read_state(ckpt.latest_checkpoint(tmp_path / "part"))["train_s"]["1"]
    assert train_s_12 > train_s_7
    colour_after_stage1 = {k: v.clone() for k, v in s["model"].named_parameters("color").items()}
    s = train(part, progress=False, resume=True, stop_after=15)
    assert s["global_step"] == 15
    # Issue 16: a newest checkpoint cut short, and a temporary left by an interrupted save.
    # Resume warns, sets the bad one aside, goes on from the one before it (step 12, so the
    # run replays 13-15 and still ends bit-identical) and removes the temporary.
    ck_dir = tmp_path / "part" / "checkpoints"
    newest = ckpt.latest_checkpoint(tmp_path / "part")
    assert newest.name.endswith("15.safetensors") or "last" in newest.name
    data = newest.read_bytes()
    newest.write_bytes(data[: len(data) // 3])
    (ck_dir / ".step-00000016.safetensors.abc.tmp").write_bytes(b"partial")
    with pytest.warns(RuntimeWarning, match="cannot be read"):
        s = train(part, progress=False, resume=True)
    assert not list(ck_dir.glob(".*.tmp"))
    assert (ck_dir / (newest.name + ".corrupt")).is_file()
    assert not s["interrupted"] and s["global_step"] == 18
    m_part = s["model"]

    for k, v in m_full.named_parameters().items():
        assert torch.equal(v, m_part.named_parameters()[k]), k
    # Stage 2 did not move a single colour bit, and did move the pose group.
    for k, v in m_part.named_parameters("color").items():
        assert torch.equal(v, colour_after_stage1[k]), k
    a = ckpt.read_tensors(ckpt.latest_checkpoint(tmp_path / "full"))
    b = ckpt.read_tensors(ckpt.latest_checkpoint(tmp_path / "part"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert s_full["final"]["psnr"] == s["final"]["psnr"]
    stage1_evals = [h["train_s"] for h in s["history"] if h["stage"] == 1]
    assert stage1_evals == sorted(stage1_evals) and stage1_evals[-1] >= train_s_12
    # Resuming a run that never completed a checkpoint (killed early) starts from step 0.
    with pytest.warns(RuntimeWarning, match="starting from step 0"):
        s = train(tiny_config(tiny_dataset, tmp_path / "empty"), resume=True, progress=False,
                  stop_after=1)
    assert s["global_step"] == 1


def test_cli_train_and_errors(tiny_dataset, tmp_path):
    cfg_file = tmp_path / "c.toml"
    cfgmod.save_config(tiny_config(tiny_dataset, tmp_path / "cli",
                                   **{"stage1.steps": 4, "stage2.steps": 2}), cfg_file)
    r = subprocess.run([sys.executable, "-m", "pmrs", "nerf", "train", "--config", str(cfg_file),
                        "--no-progress"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "held-out PSNR" in r.stdout and "pose decoder" in r.stdout
    assert ckpt.latest_checkpoint(tmp_path / "cli") is not None
    r = subprocess.run([sys.executable, "-m", "pmrs", "nerf", "train", "--config", str(cfg_file),
                        "--set", "stage1.stepz=3"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "stage1.stepz" in r.stderr and "did you mean" in r.stderr
    r = subprocess.run([sys.executable, "-m", "pmrs", "nerf", "train", "--config",
                        str(tmp_path / "missing.toml")], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "missing.toml" in r.stderr
