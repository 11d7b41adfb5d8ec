"""The hash-grid field (model.field = "hash"): against a plain PyTorch reference written from
the documented formulas, gradients to the pose, occupancy state in checkpoints, training and
resume, and the presets."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

import pmrs
from pmrs import nerf
from pmrs.nerf import checkpoint as ckpt
from pmrs import config as cfgmod
from pmrs.nerf.train import build_model, evaluate_psnr, load_scene_tensors, train
from test_nerf import encode, tiny_config, tiny_dataset  # noqa: F401  (fixture)

HASH = dict(width=16, dir_freqs=2, appearance_dim=4, histogram_bins=10, transient=True,
            transient_dim=3, pose_feature_dim=8, field="hash", hash_levels=4,
            hash_log2_table_size=10, hash_features_per_level=2, hash_base_resolution=4,
            hash_max_resolution=32, hash_bound=1.0, occupancy_resolution=8)
PRIMES = (1, 2654435761, 805459861)


def hash_model(dtype: str = "float64", **over) -> nerf.NerfModel:
    torch.manual_seed(0)
    m = nerf.NerfModel(**{**HASH, **over}, dtype=dtype)
    # A table far from its tiny initialisation, so that the encoding matters.
    with torch.no_grad():
        m.named_parameters("color")["field.hash.table"].normal_(0, 1)
    return m


# -- a plain PyTorch hash field ------------------------------------------------------------


def ref_encode(table: torch.Tensor, x01: torch.Tensor, cfg: dict) -> torch.Tensor:
    n_l, t_size = cfg["hash_levels"], 2 ** cfg["hash_log2_table_size"]
    base, top = cfg["hash_base_resolution"], cfg["hash_max_resolution"]
    growth = (math.log(top) - math.log(base)) / (n_l - 1)
    x01 = x01.clamp(0, 1)
    out, offset = [], 0
    for level in range(n_l):
        res = max(1, math.floor(base * math.exp(growth * level)))
        dense = (res + 1) ** 3 <= t_size
        size = (res + 1) ** 3 if dense else t_size
        pos = x01 * res
        p0 = torch.minimum(pos.detach().floor(), torch.tensor(res - 1.0, dtype=pos.dtype))
        frac = pos - p0
        p0 = p0.long()
        acc = 0
        for c in range(8):
            o = [(c >> k) & 1 for k in range(3)]
            cx, cy, cz = (p0[:, k] + o[k] for k in range(3))
            if dense:
                idx = cx + cy * (res + 1) + cz * (res + 1) ** 2
            else:
                idx = (cx * PRIMES[0]) ^ (cy * PRIMES[1]) ^ (cz * PRIMES[2])
                idx = idx & (t_size - 1)
            w = 1
            for k in range(3):
                w = w * (frac[:, k] if o[k] else 1 - frac[:, k])
            acc = acc + w[:, None] * table[offset + idx]
        out.append(acc)
        offset += size
    return torch.cat(out, -1)


def ref_field(model: nerf.NerfModel, pts, dirs, hist):
    p = model.named_parameters()
    cfg = model.config
    lin = lambda name, x: F.linear(x, p[f"field.{name}.weight"], p[f"field.{name}.bias"])
    b = cfg["hash_bound"]
    enc = ref_encode(p["field.hash.table"], (pts + b) / (2 * b), cfg)
    h = torch.relu(lin("density_1", enc))
    out = lin("density_2", h)
    sigma = torch.exp(out[:, 0].clamp(max=11.0))
    geo = out[:, 1:16]
    a = lin("appearance_embedding", hist).expand(pts.shape[0], -1)
    c = torch.relu(lin("color_1", torch.cat([geo, encode(dirs, cfg["dir_freqs"]), a], -1)))
    rgb = torch.sigmoid(lin("color_3", torch.relu(lin("color_2", c))))
    # The pose branch's input: the hidden layer, and the position's encoding when asked.
    feats = torch.cat([h, encode(pts, cfg["hash_pose_freqs"])], -1) \
        if cfg["hash_pose_freqs"] > 0 else h
    return sigma, rgb, feats


def ref_render(model, o, d, hist, near, far, steps, bg):
    """Every march step evaluated (a fresh grid is all occupied), no early termination."""
    r = o.shape[0]
    t = pmrs.sampling.stratified(torch.full((r,), near, dtype=o.dtype),
                                 torch.full((r,), far, dtype=o.dtype), steps)
    pts = o[:, None] + d[:, None] * t[..., None]
    sigma, rgb, h = ref_field(model, pts.reshape(-1, 3), d[:, None].expand(r, steps, 3)
                              .reshape(-1, 3), hist)
    inside = (pts.abs() <= model.config["hash_bound"]).all(-1)
    sigma = sigma.view(r, steps) * inside
    tau = sigma * pmrs.sampling.deltas(t, (far - near) / steps)
    trans = torch.exp(-(torch.cumsum(tau, 1) - tau))
    w = trans * (1 - torch.exp(-tau))
    colour = (w[..., None] * rgb.view(r, steps, 3)).sum(1) + torch.exp(-tau.sum(1))[:, None] * bg
    p = model.named_parameters()
    hidden = torch.relu(F.linear(h.view(r, steps, -1), p["pose.pose_1.weight"],
                                 p["pose.pose_1.bias"]))
    feats = (w[..., None] * F.linear(hidden, p["pose.pose_2.weight"], p["pose.pose_2.bias"])).sum(1)
    return colour, (w * t).sum(1), feats


def rays(r: int, dtype=torch.float64):
    g = torch.Generator().manual_seed(3)
    o = (torch.rand(r, 3, generator=g, dtype=dtype) - 0.5) * 0.6
    d = F.normalize(torch.randn(r, 3, generator=g, dtype=dtype), dim=-1)
    return o, d


@pytest.mark.parametrize("pose_freqs", [0, 3])
def test_render_matches_plain_pytorch_reference(pose_freqs):
    m = hash_model(hash_pose_freqs=pose_freqs)
    width = HASH["width"] + (3 + 6 * pose_freqs if pose_freqs else 0)
    assert m.named_parameters("pose")["pose.pose_1.weight"].shape[1] == width
    o, d = rays(24)
    hist = torch.full((1, 10), 0.1, dtype=torch.float64)
    s = nerf.RenderSettings(near=0.05, far=1.6, march_steps=40, background=1.0,
                            min_transmittance=0.0)
    out = m.render_rays(o, d, hist, s, pose=True)
    colour, depth, feats = ref_render(m, o, d, hist, 0.05, 1.6, 40, 1.0)
    assert torch.allclose(out.rgb, colour, atol=1e-10, rtol=0)
    assert torch.allclose(out.depth, depth, atol=1e-10, rtol=0)
    assert torch.allclose(out.pose_features, feats, atol=1e-10, rtol=0)
    assert torch.equal(out.rgb_coarse, out.rgb)  # no coarse pass


def test_float32_fused_path_matches_float64_reference():
    # float32 without gradients takes the fused Rust kernels (indices, gather).
    m64 = hash_model()
    m32 = hash_model("float32")
    m32.load_state_dict(m64.state_dict())
    o, d = rays(64)
    hist = torch.full((1, 10), 0.1, dtype=torch.float64)
    s = nerf.RenderSettings(near=0.05, far=1.6, march_steps=40, background=1.0,
                            min_transmittance=0.0)
    want = m64.render_rays(o, d, hist, s).rgb
    with torch.no_grad():
        got = m32.render_rays(o.float(), d.float(), hist.float(), s).rgb
    assert (got.double() - want).abs().max() < 1e-4


def test_posemap_gradcheck_wrt_pose():
    m = hash_model()
    m.set_trainable("color", False)
    m.set_trainable("pose", False)
    k = pmrs.camera.Intrinsics(20.0, 20.0, 16.0, 12.0, 32, 24)
    hist = torch.full((1, 10), 0.1, dtype=torch.float64)
    # Rays stay inside the box (its boundary is a discontinuity of the density).
    s = nerf.RenderSettings(near=0.2, far=0.6, march_steps=16, detach_weights=False,
                            min_transmittance=0.0)
    c2w = torch.eye(4, dtype=torch.float64)[:3][None].clone()
    c2w[0, :, 3] = torch.tensor([0.1, -0.2, 0.3])
    c2w.requires_grad_(True)
    fn = lambda x: m.render_posemap(x, k, hist, s, stride=8)
    # Trilinear interpolation has kinks on cell faces; one sample lies within 1e-6 of a face
    # here, so the finite differences use a step that does not cross it.
    assert torch.autograd.gradcheck(fn, (c2w,), eps=1e-8, atol=1e-5, rtol=1e-4)


def pose_grad_setup(seed: int):
    """48 rays, a flat histogram, settings that keep the weights' gradient and every sample
    (no early termination) on the reference render's 40 steps, and a random projection of the
    pose features (seeded) to differentiate."""
    o, d = rays(48)
    hist = torch.full((1, 10), 0.1, dtype=torch.float64)
    s = nerf.RenderSettings(near=0.05, far=1.6, march_steps=40, background=1.0,
                            detach_weights=False, min_transmittance=0.0)
    proj = torch.randn(48, HASH["pose_feature_dim"], dtype=torch.float64,
                       generator=torch.Generator().manual_seed(seed))
    return o, d, hist, s, proj


def test_float32_posemap_gradient_wrt_rays_matches_float64_reference():
    # float32 on the CPU in a frozen field: the encoding's gradient with respect to the
    # positions comes from the fused Jacobian (and, switched off, from libtorch's autograd of
    # the tch encoding); both against the plain PyTorch reference in float64.
    m64 = hash_model()
    m32 = hash_model("float32")
    m32.load_state_dict(m64.state_dict())
    for m in (m64, m32):
        m.set_trainable("color", False)
        m.set_trainable("pose", False)
    o, d, hist, s, proj = pose_grad_setup(1)

    def grads(model, dtype, ref=False):
        og = o.detach().to(dtype).requires_grad_(True)
        dg = d.detach().to(dtype).requires_grad_(True)
        if ref:
            colour, _, feats = ref_render(model, og, dg, hist, 0.05, 1.6, 40, 1.0)
        else:
            out = model.render_rays(og, dg, hist.to(dtype), s, pose=True)
            colour, feats = out.rgb, out.pose_features
        ((feats * proj.to(dtype)).sum() + colour.sum()).backward()
        return og.grad.double(), dg.grad.double()

    want = grads(m64, torch.float64, ref=True)
    for fused in (True, False):
        m32.set_fused_position_grad(fused)
        got = grads(m32, torch.float32)
        for w, g in zip(want, got):
            assert w.abs().max() > 0
            assert (g - w).abs().max() <= 2e-3 * w.abs().max(), fused
    m32.set_fused_position_grad(True)
    with pytest.raises(pmrs.ConfigError, match="MLP field"):
        nerf.NerfModel(width=16, depth=2, skip=1, pos_freqs=2, dir_freqs=1, appearance_dim=4,
                       transient=False, pose_feature_dim=8).set_fused_position_grad(False)


def test_pose_composite_blocks_give_the_same_posemaps_and_gradients():
    # The pose branch composited in blocks of samples (the default, and 50 samples: many
    # blocks here) against one piece (0): the same PoseMaps and pose gradients in float64,
    # each against the plain PyTorch reference render as well.
    m = hash_model()
    m.set_trainable("color", False)
    m.set_trainable("pose", False)
    assert m.pose_composite_block == 2048
    o, d, hist, s, proj = pose_grad_setup(2)

    def run(block):
        if block is not None:
            m.set_pose_composite_block(block)
        og = o.detach().clone().requires_grad_(True)
        if block is None:
            feats = ref_render(m, og, d, hist, 0.05, 1.6, 40, 1.0)[2]
        else:
            feats = m.render_rays(og, d, hist, s, pose=True).pose_features
        (feats * proj).sum().backward()
        return feats.detach(), og.grad

    ref = run(None)
    outs = {b: run(b) for b in (0, 50, 2048)}
    assert m.pose_composite_block == 2048
    for b, (f, g) in outs.items():
        assert torch.allclose(f, ref[0], atol=1e-9, rtol=1e-7), b
        assert torch.allclose(g, ref[1], atol=1e-9, rtol=1e-6), b
        assert torch.allclose(f, outs[0][0], atol=1e-12, rtol=1e-10), b
    with pytest.raises(pmrs.ConfigError, match="samples"):
        m.set_pose_composite_block(-1)


def test_groups_state_and_round_trip():
    m = hash_model()
    assert m.field == "hash" and m.config["field"] == "hash"
    names = set(m.named_parameters())
    assert {"field.hash.table", "field.density_1.weight", "field.color_3.bias",
            "field.transient_beta.weight", "pose.pose_2.weight",
            "occupancy.density", "occupancy.occupied"} <= names
    assert not any(n.startswith(("coarse.", "fine.")) for n in names)
    state = m.named_parameters("state")
    assert set(state) == {"occupancy.density", "occupancy.occupied"}
    assert all(not t.requires_grad for t in state.values())
    # The optimiser's parameters leave the state out; set_trainable never makes it trainable.
    m.set_trainable("color", True)
    assert not any(t is state["occupancy.density"] for t in m.parameters())
    assert not state["occupancy.density"].requires_grad
    assert m.update_occupancy(step=0.02) == pytest.approx(
        float(state["occupancy.occupied"].mean()))
    other = hash_model()
    other.load_state_dict(m.state_dict())
    for k, v in m.named_parameters().items():
        assert torch.equal(v, other.named_parameters()[k]), k
    missing = {k: v for k, v in m.state_dict().items() if not k.startswith("occupancy.")}
    with pytest.raises(pmrs.ConfigError, match="occupancy"):
        other.load_state_dict(missing)


def test_occupancy_update_prunes_empty_space_and_rendering_skips_it():
    m = hash_model()
    with torch.no_grad():  # an empty field: density exp(-10) everywhere
        m.named_parameters("color")["field.density_2.bias"][0] = -10.0
        m.named_parameters("color")["field.density_2.weight"][0] = 0.0
    assert m.update_occupancy(step=0.02, alpha_threshold=0.01) == 0.0
    o, d = rays(16)
    hist = torch.full((1, 10), 0.1, dtype=torch.float64)
    out = m.render_rays(o, d, hist, nerf.RenderSettings(near=0.05, far=1.6, background=0.25))
    # No sample evaluated: pure background, zero opacity.
    assert torch.equal(out.opacity, torch.zeros(16, dtype=torch.float64))
    assert torch.allclose(out.rgb, torch.full((16, 3), 0.25, dtype=torch.float64))


def test_errors_name_the_argument():
    with pytest.raises(pmrs.ConfigError, match="field"):
        nerf.NerfModel(field="grid")
    with pytest.raises(pmrs.ConfigError, match="hash.levels"):
        nerf.NerfModel(field="hash", hash_levels=0)
    with pytest.raises(pmrs.ConfigError, match="hash.bound"):
        nerf.NerfModel(field="hash", hash_bound=-1.0)
    with pytest.raises(pmrs.ConfigError, match="hash.pose_freqs"):
        nerf.NerfModel(field="hash", hash_pose_freqs=17)
    with pytest.raises(pmrs.ConfigError, match="model.hash_pose_freqs"):
        cfgmod.load_config(overrides=["model.hash_pose_freqs=-1"])
    with pytest.raises(pmrs.ConfigError, match="occupancy grid"):
        nerf.NerfModel(width=16, depth=2, skip=1).update_occupancy(step=0.1)
    m = hash_model()
    with pytest.raises(pmrs.ConfigError, match="decay"):
        m.update_occupancy(step=0.1, decay=0.0)
    with pytest.raises(pmrs.ConfigError, match="march_steps"):
        o, d = rays(2)
        m.render_rays(o, d, torch.full((1, 10), 0.1, dtype=torch.float64),
                      nerf.RenderSettings(near=0.1, far=1.0, march_steps=-1))
    with pytest.raises(pmrs.ConfigError, match="model.field"):
        cfgmod.load_config(overrides=["model.field=grid"])


# -- training --------------------------------------------------------------------------------


def hash_config(root, run_dir, **over):
    base = {"model.field": "hash", "model.hash_levels": 8, "model.hash_log2_table_size": 14,
            "model.hash_max_resolution": 256, "render.march_steps": 48,
            "stage1.occupancy_every": 8}
    return tiny_config(root, run_dir, **{**base, **over})


def test_short_training_raises_psnr_and_updates_the_grid(tiny_dataset, tmp_path):
    cfg = hash_config(tiny_dataset, tmp_path / "run", **{
        "model.transient": "false", "stage1.steps": 60, "stage1.lr": "1e-2",
        "stage1.eval_every": 60, "stage1.checkpoint_every": 60, "stage2.steps": 4})
    scene = load_scene_tensors(cfg, tmp_path / "run")
    before = evaluate_psnr(build_model(cfg, "cpu"), cfg, scene)["psnr"]
    summary = train(cfg, progress=False)
    after = summary["history"][0]["psnr"]
    assert after > before + 2.0, (before, after)
    state = summary["model"].named_parameters("state")
    # Every cell was measured (-1: never measured) and the occupancy follows the densities.
    assert float(state["occupancy.density"].min()) >= 0.0
    assert set(state["occupancy.occupied"].unique().tolist()) <= {0.0, 1.0}
    assert math.isfinite(summary["final"]["median_t_err_m"])


def test_resume_restores_the_occupancy_grid_bit_exactly(tiny_dataset, tmp_path):
    over = {"stage1.steps": 12, "stage2.steps": 4, "stage1.occupancy_every": 4}
    full = train(hash_config(tiny_dataset, tmp_path / "full", **over), progress=False)
    part_cfg = hash_config(tiny_dataset, tmp_path / "part", **over)
    s = train(part_cfg, progress=False, stop_after=6)
    assert s["interrupted"]
    s = train(part_cfg, progress=False, resume=True)
    for k, v in full["model"].named_parameters().items():
        assert torch.equal(v, s["model"].named_parameters()[k]), k
    a = ckpt.read_tensors(ckpt.latest_checkpoint(tmp_path / "full"))
    assert "model/occupancy.density" in a or "occupancy.density" in a


def test_quick_hash_preset():
    cfg = cfgmod.load_config(preset="quick_hash")
    assert cfg.model.field == "hash" and cfg.render.march_steps == 128
    quick = cfgmod.load_config(preset="quick")
    # PMNet's two optional balancing companions, chosen on the built-in scene (BENCHMARKS.md).
    assert cfg.apr.project_conflicts and cfg.apr.posemap_decouple
    assert not (quick.apr.project_conflicts or quick.apr.posemap_decouple)
    # Everything else is the quick preset's.
    same = cfgmod.replace(cfg, **{"apr.project_conflicts": False, "apr.posemap_decouple": False})
    assert cfg.data == quick.data and same.apr == quick.apr and cfg.stage2 == quick.stage2


def test_fused_table_gradient_equals_autograd():
    # float32 on CPU: the table's gradient comes from the fused scatter through tensor hooks;
    # it must equal libtorch's own autograd gradient (deferral switched off).
    m = hash_model("float32")
    o, d = rays(128, torch.float32)
    hist = torch.full((1, 10), 0.1)
    s = nerf.RenderSettings(near=0.05, far=1.6, march_steps=48, background=1.0, seed=2)
    target = torch.rand(128, 3, generator=torch.Generator().manual_seed(1))

    def grads():
        for p in m.parameters("color"):
            p.grad = None
        out = m.render_rays(o, d, hist, s)
        ((out.rgb - target) ** 2).mean().backward()
        # (The transient heads take no part in a static render: no gradient.)
        return {k: v.grad.clone() for k, v in m.named_parameters("color").items()
                if v.grad is not None}

    fused = grads()
    m._m.set_deferred_table_grad(False)
    plain = grads()
    assert fused.keys() == plain.keys() and "field.hash.table" in plain
    for k in plain:
        scale = float(plain[k].abs().max()) + 1e-12
        assert float((fused[k] - plain[k]).abs().max()) <= 1e-4 * scale, k
    assert float(plain["field.hash.table"].abs().max()) > 0
