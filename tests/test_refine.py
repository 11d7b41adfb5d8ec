"""Test-time pose refinement (pmrs.refine, pm_apr::refine): a view the NeRF rendered itself at a
known pose is recovered from a perturbation; the stopping rule, determinism and layouts; bad
inputs raise the project's errors. (Rust's own tests check the gradient against central
differences; tests/test_pm_eval.py the Localizer, pm-eval and `pmrs refine` paths.)"""

from __future__ import annotations

import math

import pytest
import torch

import pmrs
from pmrs import refine as R
from pmrs.camera import Intrinsics
from pmrs.nerf import NerfModel, RenderSettings

K = Intrinsics(12.0, 12.0, 12.0, 9.0, 24, 18)  # a wide (90 deg) view: parallax
S = RenderSettings(near=0.5, far=3.0, n_coarse=16, n_fine=16, background=1.0)
HIST = torch.full((1, 10), 0.1)


def _model() -> NerfModel:
    """A random MLP field with its weights doubled: dense, sharp structures (the plain
    initialisation is a faint fog that hardly changes with translation)."""
    torch.manual_seed(7)
    m = NerfModel(width=32, depth=3, skip=1, pos_freqs=4, dir_freqs=2, appearance_dim=4,
                  transient=False, pose_feature_dim=8)
    v = m.state_dict()
    m.load_state_dict({k: (t * 2.0 if k.endswith("weight") and not k.startswith(("pose",
                       "decoder")) else t) for k, t in v.items()})
    return m


def _pose() -> torch.Tensor:
    p = torch.eye(4)[:3][None].clone()
    p[0, 2, 3] = 1.5
    return p


def _perturbed(c2w: torch.Tensor, xi) -> torch.Tensor:
    return c2w @ pmrs.se3.se3_exp(torch.tensor([xi], dtype=c2w.dtype))


def _errors(a: torch.Tensor, b: torch.Tensor) -> tuple[float, float]:
    t, r = pmrs.metrics.pose_errors(a.double(), b.double())
    return float(t[0]), float(r[0])


@pytest.fixture(scope="module")
def scene():
    m = _model()
    p = _pose()
    img = m.render_image(p, K, HIST, S).rgb[None]
    assert float(img.std()) > 0.01
    return m, p, img


# This random field is a fog with sharp structures, not the surfaces the image Jacobian's flow
# assumes (on lego it beats the differences: BENCHMARKS.md, *refinement*): with it the test
# asks for less, at full resolution only.
@pytest.mark.parametrize("jacobian,levels,bound", [("differences", 2, 0.1), ("image", 1, 0.2)])
def test_recovers_its_own_render(scene, jacobian, levels, bound):
    m, p, img = scene
    init = _perturbed(p, [0.02, -0.015, 0.015, 0.01, -0.015, 0.01])
    t0, r0 = _errors(init, p)
    out = R.refine(m, img, K, init, S, iterations=30, levels=levels, seed=3,  # every pixel
                   jacobian=jacobian)
    t1, r1 = _errors(out.c2w, p)
    assert t1 < bound * t0 and r1 < bound * r0, (t0, r0, t1, r1)
    assert out.c2w.shape == (1, 3, 4) and out.c2w.dtype == torch.float32
    assert out.losses.shape == (1, 30) and out.twist.shape == (1, 6)
    # The increment is a right one: c2w = c2w_0 @ exp(twist).
    again = init.double() @ pmrs.se3.se3_exp(out.twist)
    assert torch.allclose(again[:, :3], out.c2w.double(), atol=1e-5)


# (With the image Jacobian on this fog the coarse level's steps are all rejected, so that case
# runs at full resolution only, where its steps move the pose.)
@pytest.mark.parametrize("method,jacobian,levels,pixels", [
    ("lm", "image", 1, 200), ("lm", "differences", 2, 64), ("adam", "image", 2, 64)])
def test_deterministic_for_a_seed(scene, method, jacobian, levels, pixels):
    m, p, img = scene
    init = _perturbed(p, [0.01, 0.0, 0.01, 0.0, 0.01, 0.0])
    kw = dict(iterations=6, levels=levels, pixels=pixels, method=method, jacobian=jacobian,
              seed=5)
    a = R.refine(m, img, K, init, S, **kw)
    b = R.refine(m, img, K, init, S, **kw)
    assert torch.equal(a.c2w, b.c2w)
    assert torch.equal(a.losses.nan_to_num(-1), b.losses.nan_to_num(-1))
    c = R.refine(m, img, K, init, S, **{**kw, "seed": 6})
    assert not torch.equal(a.c2w, c.c2w)


def test_batch_layout_stopping_rule_and_uint8(scene):
    m, p, img = scene
    two = torch.cat([p, _perturbed(p, [0.01, 0, 0, 0, 0.01, 0])])
    h = torch.cat([two, torch.tensor([[[0, 0, 0, 1.0]]]).expand(2, 1, 4)], 1)
    u8 = (img * 255).round().to(torch.uint8).expand(2, -1, -1, -1)
    out = R.refine(m, u8, K, h, S, iterations=12, levels=1, tol_t=10.0, tol_r_deg=1e3,
                   patience=2)
    assert out.c2w.shape == (2, 4, 4) and torch.equal(out.c2w[:, 3], h[:, 3])
    assert out.converged == [True, True] and out.iterations == [2, 2]
    assert math.isnan(float(out.losses[0, 2]))


def test_bad_inputs(scene):
    m, p, img = scene
    with pytest.raises(pmrs.InvalidValueError, match="not a rotation"):
        R.refine(m, img, K, p * 2, S, iterations=1)
    with pytest.raises(pmrs.ShapeError, match="images"):
        R.refine(m, img[:, :6], K, p, S, iterations=1)
    nan = img.clone()
    nan[0, 0, 0, 0] = float("nan")
    with pytest.raises(pmrs.InvalidValueError, match="images"):
        R.refine(m, nan, K, p, S, iterations=1)
    with pytest.raises(pmrs.InvalidValueError, match="divide by 255"):
        R.refine(m, img * 255, K, p, S, iterations=1)
    bad = p.clone()
    bad[0, 0, 3] = float("nan")
    with pytest.raises(pmrs.InvalidValueError, match="c2w"):
        R.refine(m, img, K, bad, S, iterations=1)
    with pytest.raises(pmrs.ConfigError, match="method"):
        R.refine(m, img, K, p, S, method="newton")
    with pytest.raises(pmrs.ConfigError, match="lr_final"):
        R.refine(m, img, K, p, S, lr_final=1.0)
    with pytest.raises(pmrs.ConfigError, match="feature_weight"):
        R.refine(m, img, K, p, S, feature_weight=1.0)
    with pytest.raises(pmrs.ArgumentTypeError, match="unknown option"):
        R.refine(m, img, K, p, S, iterationz=3)
    with pytest.raises(pmrs.ArgumentTypeError, match="model"):
        R.refine(object(), img, K, p, S)


def test_feature_term_runs_with_an_apr(scene):
    m, p, _ = scene
    k = Intrinsics(20.0, 20.0, 20.0, 16.0, 40, 32)  # the compact APR needs >= 32 pixels
    img = m.render_image(p, k, HIST, S).rgb[None]
    apr = pmrs.apr.AprNet(backbone="compact", feature_dim=8, feature_stride=2)
    init = _perturbed(p, [0.01, 0.0, 0.0, 0.0, 0.01, 0.0])
    for method in ("lm", "adam"):
        out = R.refine(m, img, k, init, S, apr=apr, feature_weight=0.1, iterations=4, levels=2,
                       method=method)
        assert torch.isfinite(out.c2w).all()


def test_pose_file_round_trip(tmp_path):
    q = torch.tensor([0.9, 0.1, -0.3, 0.2], dtype=torch.float64)
    q = q / q.norm()
    f = tmp_path / "p.txt"
    f.write_text("# header\nframe/a %s 1 2 3 extra\n\n" % " ".join(map(repr, q.tolist())))
    (name, c2w), = R.read_pose_file(f)
    assert name == "frame/a" and torch.allclose(c2w[:3, 3], torch.tensor([1.0, 2, 3],
                                                                         dtype=torch.float64))
    assert torch.allclose(pmrs.se3.matrix_to_quat(c2w[None, :3, :3])[0], q)
    f.write_text("frame/a 1 0 0\n")
    with pytest.raises(pmrs.DatasetError, match="p.txt:1"):
        R.read_pose_file(f)
    with pytest.raises(FileNotFoundError):
        R.read_pose_file(tmp_path / "missing.txt")


def test_basin_rates_and_plot(tmp_path):
    from pmrs import report

    g, rates, counts = report.basin_rates(torch.tensor([0, 0, 1, 1]),
                                          torch.tensor([0.01, 0.2, 0.01, 0.01]),
                                          torch.tensor([0.5, 0.5, 2.0, 0.1]),
                                          t_threshold=0.05, r_threshold_deg=1.0)
    assert g.tolist() == [0, 1] and rates.tolist() == [0.5, 0.5] and counts.tolist() == [2, 2]
    out = report.plot_basin([(0.05, 1.0), (0.1, 2.0)], rates, tmp_path / "b.png",
                            counts=counts.tolist(), threshold=(0.05, 1.0), apr_error=(0.3, 4.0))
    assert out.is_file() and out.stat().st_size > 1000
    with pytest.raises(pmrs.ShapeError):
        report.plot_basin([(0.05, 1.0)], rates, tmp_path / "c.png")
    with pytest.raises(pmrs.InvalidValueError):
        report.plot_basin([(0.05, 1.0), (0.1, 2.0)], [0.5, 1.5], tmp_path / "d.png")


def test_localizer_composites_rgba_files_on_the_training_background(tmp_path):
    """Transparent pixels of an RGBA file become the training background (white for the
    NeRF-synthetic scenes), as the dataset loaders composite them, not the colour PIL's RGB
    conversion would keep."""
    from PIL import Image

    from pmrs.localize import _read_image

    a = torch.zeros(4, 6, 4, dtype=torch.uint8)
    a[..., 0] = 200  # red everywhere, opaque only in the left half
    a[:, :3, 3] = 255
    Image.fromarray(a.numpy(), "RGBA").save(tmp_path / "x.png")
    w = _read_image(tmp_path / "x.png", True)
    b = _read_image(tmp_path / "x.png", False)
    assert w.shape == (4, 6, 3)
    torch.testing.assert_close(w[:, :3], torch.tensor([200 / 255, 0, 0]).expand(4, 3, 3))
    torch.testing.assert_close(w[:, 3:], torch.ones(4, 3, 3))
    torch.testing.assert_close(b[:, 3:], torch.zeros(4, 3, 3))


def test_localizer_rejects_nonsense_images_with_named_errors(tmp_path):
    """Issue 16: int64 images, floats in 0..255, empty images and batches, and incomplete
    checkpoints are errors of the project's hierarchy naming the culprit."""
    from pmrs.localize import Localizer, _as_float, _read_image
    from pmrs.nerf import checkpoint as ckpt

    with pytest.raises(pmrs.ArgumentTypeError, match="int64"):
        _read_image(torch.zeros(4, 4, 3, dtype=torch.int64))
    with pytest.raises(pmrs.InvalidValueError, match="divide by 255"):
        _read_image(torch.full((4, 4, 3), 200.0))
    with pytest.raises(pmrs.ShapeError, match="H, W >= 1"):
        _read_image(torch.zeros(0, 4, 3))
    with pytest.raises(pmrs.ArgumentTypeError, match="path or a torch.Tensor"):
        _read_image(3)
    assert _as_float(torch.full((2, 2, 3), 255, dtype=torch.uint8), "x").max() == 1.0
    loc = Localizer(None, {"image_size": [4, 4]}, "cpu")
    with pytest.raises(pmrs.ShapeError, match="at least one image"):
        loc.localize_batch([])
    with pytest.raises(pmrs.ShapeError, match="at least one image"):
        loc.localize_batch(torch.zeros(0, 4, 4, 3))
    path = tmp_path / "bad.safetensors"
    ckpt.save_checkpoint(path, {"w": torch.zeros(1)}, None, {"format": "pmrs-apr-1"})
    # The schema's own message (pm_apr::checkpoint, as pm-eval's).
    with pytest.raises(pmrs.CheckpointError,
                       match="bad.safetensors: invalid APR state: missing field `apr`"):
        Localizer.load(path)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_recovers_its_own_render_like_the_cpu(scene):
    m, p, img = scene
    gpu = NerfModel(width=32, depth=3, skip=1, pos_freqs=4, dir_freqs=2, appearance_dim=4,
                    transient=False, pose_feature_dim=8, device="cuda")
    gpu.load_state_dict(m.state_dict())
    init = _perturbed(p, [0.02, -0.015, 0.015, 0.01, -0.015, 0.01])
    kw = dict(iterations=30, levels=2, seed=3, jacobian="differences")
    cpu = R.refine(m, img, K, init, S, **kw)
    out = R.refine(gpu, img.cuda(), K, init.cuda(), S, **kw)
    assert out.c2w.is_cuda
    t0, r0 = _errors(init, p)
    t1, r1 = _errors(out.c2w.cpu(), p)
    assert t1 < 0.1 * t0 and r1 < 0.1 * r0, (t0, r0, t1, r1)
    # Same algorithm, other kernels: the two end at the same pose up to float32 rounding.
    diff = (out.c2w.cpu() - cpu.c2w).abs().max()
    assert diff < 1e-4, diff
    again = R.refine(gpu, img.cuda(), K, init.cuda(), S, **kw)
    assert torch.equal(again.c2w, out.c2w)
