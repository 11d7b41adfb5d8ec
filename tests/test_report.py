"""pmrs.report: trajectory and panel PNGs, PCA colouring of PoseMaps / features, result tables,
and shape errors that name the argument."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

import pmrs
from pmrs import report

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` from the IHDR chunk, after checking the PNG signature."""
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def check_png(path: Path) -> tuple[int, int]:
    import matplotlib.image as mpimg

    assert path.is_file() and path.stat().st_size > 1000
    w, h = png_size(path)
    img = mpimg.imread(path)
    assert img.shape[:2] == (h, w)
    assert img.shape[2] in (3, 4)
    return w, h


def trajectory(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """GT poses on a loop in the x-z plane, predictions perturbed; [N, 4, 4] / [N, 3, 4]."""
    g = torch.Generator().manual_seed(seed)
    s = torch.linspace(0, 2 * math.pi, n, dtype=torch.float64)
    gt = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    gt[:, 0, 3] = 3.0 * torch.cos(s)
    gt[:, 1, 3] = 0.05 * torch.sin(3 * s)
    gt[:, 2, 3] = 1.5 * torch.sin(s)
    pred = gt[:, :3, :].clone()
    pred[:, :, 3] += 0.2 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    r_err = 10.0 * torch.rand(n, generator=g, dtype=torch.float64)
    return gt, pred, r_err


# ------------------------------------------------------------------------------ trajectory


def test_trajectory_png(tmp_path: Path) -> None:
    gt, pred, r_err = trajectory(40)
    train = gt.clone()
    train[:, :3, 3] += 0.3
    out = report.plot_trajectory(
        gt, pred.numpy(), r_err, tmp_path / "a" / "b" / "traj.png", title="loop", train_c2w=train
    )
    assert out == tmp_path / "a" / "b" / "traj.png"
    w, h = check_png(out)
    assert (w, h) == (12 * report.DPI, round(5.5 * report.DPI))


def test_trajectory_2d_only_float32_pose12(tmp_path: Path) -> None:
    gt, pred, r_err = trajectory(7)
    out = report.plot_trajectory(
        gt.float(), pred.reshape(7, 12).float(), r_err.numpy(), tmp_path / "t.png", with_3d=False
    )
    check_png(out)


@pytest.mark.parametrize(
    "args, name",
    [
        ((torch.zeros(5, 3, 3), torch.zeros(5, 3, 4), torch.zeros(5)), "gt_c2w"),
        ((torch.zeros(5, 4, 4), torch.zeros(4, 3, 4), torch.zeros(5)), "pred_c2w"),
        ((torch.zeros(5, 4, 4), torch.zeros(5, 3, 4), torch.zeros(5, 1)), "r_err_deg"),
        ((torch.zeros(0, 4, 4), torch.zeros(0, 3, 4), torch.zeros(0)), "gt_c2w"),
    ],
)
def test_trajectory_bad_shapes(tmp_path: Path, args, name: str) -> None:
    with pytest.raises(pmrs.ShapeError, match=f"^{name}:"):
        report.plot_trajectory(*args, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_trajectory_bad_train_and_type(tmp_path: Path) -> None:
    gt, pred, r_err = trajectory(5)
    with pytest.raises(pmrs.ShapeError, match="^train_c2w:"):
        report.plot_trajectory(gt, pred, r_err, tmp_path / "x.png", train_c2w=torch.zeros(3, 4))
    with pytest.raises(pmrs.ArgumentTypeError, match="^gt_c2w:"):
        report.plot_trajectory(gt.tolist(), pred, r_err, tmp_path / "x.png")


# ------------------------------------------------------------------------------ PCA


def rank3_posemap(h: int = 12, w: int = 10, c: int = 16, seed: int = 0):
    """Features = mean + z @ A: centred, mutually orthogonal latents z of variances 9, 4, 1 mixed
    by orthonormal directions A [3, C], so the principal components are exactly A's rows."""
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(h * w, 3, generator=g, dtype=torch.float64)
    z = torch.linalg.qr(z - z.mean(0))[0] * math.sqrt(h * w)  # centred, orthogonal columns
    z = z * torch.tensor([3.0, 2.0, 1.0], dtype=torch.float64)
    a = torch.linalg.qr(torch.randn(c, 3, generator=g, dtype=torch.float64))[0].T  # [3, C]
    mean = torch.randn(c, generator=g, dtype=torch.float64)
    return (mean + z @ a).reshape(h, w, c).float(), z, a


def test_posemap_pca_rank3() -> None:
    pm, z, a = rank3_posemap()
    rgb, basis = report.posemap_to_rgb(pm)
    assert isinstance(rgb, np.ndarray) and rgb.shape == (12, 10, 3) and rgb.dtype == np.float32
    assert rgb.min() >= 0.0 and rgb.max() <= 1.0
    # each channel spans [0, 1] exactly (min-max normalisation)
    np.testing.assert_allclose(rgb.reshape(-1, 3).min(0), 0.0, atol=1e-6)
    np.testing.assert_allclose(rgb.reshape(-1, 3).max(0), 1.0, atol=1e-6)
    # components recover the mixing directions (up to sign), in order of variance
    assert basis.components.shape == (3, 16) and basis.mean.shape == (16,)
    cos = np.abs(basis.components @ a.numpy().T)
    np.testing.assert_allclose(np.diag(cos), 1.0, atol=1e-3)
    # sign convention: the largest-|value| entry of each component is positive
    for comp in basis.components:
        assert comp[np.argmax(np.abs(comp))] > 0
    # each channel is an affine, increasing-or-decreasing map of a latent: |corr| == 1
    for k in range(3):
        r = np.corrcoef(rgb.reshape(-1, 3)[:, k], z[:, k].numpy())[0, 1]
        assert abs(r) > 0.999


def test_posemap_pca_deterministic_and_sign_invariant() -> None:
    pm, _, _ = rank3_posemap()
    rgb1, b1 = report.posemap_to_rgb(pm)
    rgb2, b2 = report.posemap_to_rgb(pm.clone())
    np.testing.assert_array_equal(rgb1, rgb2)
    np.testing.assert_array_equal(b1.components, b2.components)
    # numpy input gives the same colours; negating the features flips the projections, and the
    # sign convention makes that flip 1 - rgb (not an arbitrary per-run sign)
    rgb_np, _ = report.posemap_to_rgb(pm.numpy())
    np.testing.assert_allclose(rgb_np, rgb1, atol=1e-6)
    rgb_neg, _ = report.posemap_to_rgb(-pm)
    np.testing.assert_allclose(rgb_neg, 1.0 - rgb1, atol=1e-5)


def test_shared_basis_same_colours() -> None:
    pm1, _, _ = rank3_posemap(seed=1)
    pm2 = torch.randn(8, 9, 16)
    pm2[2:5, 3:7] = pm1[0:3, 0:4]  # identical features at other pixels
    rgb1, basis = report.posemap_to_rgb(pm1)
    rgb2, basis2 = report.posemap_to_rgb(pm2, basis=basis)
    assert basis2 is basis
    np.testing.assert_array_equal(rgb2[2:5, 3:7], rgb1[0:3, 0:4])
    assert rgb2.min() >= 0.0 and rgb2.max() <= 1.0  # clipped outside the fitted range


def test_batch_shares_one_basis() -> None:
    pm, _, _ = rank3_posemap()
    batch = torch.stack([pm, pm.flip(0)])
    rgb, basis = report.posemap_to_rgb(batch)
    assert rgb.shape == (2, 12, 10, 3)
    np.testing.assert_array_equal(rgb[1], rgb[0][::-1])
    again, _ = report.posemap_to_rgb(batch[0], basis=basis)
    np.testing.assert_allclose(again, rgb[0], atol=1e-6)


def test_pca_few_channels_and_constant() -> None:
    rgb, basis = report.posemap_to_rgb(torch.randn(4, 5, 2))
    assert rgb.shape == (4, 5, 3) and np.all(rgb[..., 2] == 0.0)
    rgb, _ = report.posemap_to_rgb(torch.ones(4, 5, 8))
    assert np.all(rgb == 0.0)


@pytest.mark.parametrize("shape", [(4, 5), (1, 2, 3, 4, 5), (0, 5, 3)])
def test_posemap_bad_shape(shape) -> None:
    with pytest.raises(pmrs.ShapeError, match=r"^posemap: expected \[h, w, C\] or \[B, h, w, C\]"):
        report.posemap_to_rgb(torch.zeros(shape))


def test_posemap_bad_basis_and_values() -> None:
    _, basis = report.posemap_to_rgb(torch.randn(3, 3, 8))
    with pytest.raises(pmrs.ShapeError, match="^basis:"):
        report.posemap_to_rgb(torch.randn(3, 3, 4), basis=basis)
    bad = torch.randn(3, 3, 8)
    bad[0, 0, 0] = float("nan")
    with pytest.raises(pmrs.InvalidValueError, match="^posemap:"):
        report.posemap_to_rgb(bad)


def test_features_to_rgb() -> None:
    f = torch.randn(32, 6, 7)
    rgb, basis = report.features_to_rgb(f)
    assert rgb.shape == (6, 7, 3) and basis.channels == 32
    assert 0.0 <= rgb.min() and rgb.max() <= 1.0
    # [L, C, h, w]: levels concatenated on channels by default, or one level
    fl = torch.randn(3, 8, 6, 7)
    rgb, basis = report.features_to_rgb(fl)
    assert rgb.shape == (6, 7, 3) and basis.channels == 24
    rgb0, basis0 = report.features_to_rgb(fl, level=0)
    assert basis0.channels == 8
    np.testing.assert_array_equal(rgb0, report.features_to_rgb(fl[0])[0])
    # same PCA as the PoseMap view of the channels-last map
    np.testing.assert_allclose(rgb0, report.posemap_to_rgb(fl[0].permute(1, 2, 0))[0], atol=1e-6)
    with pytest.raises(pmrs.ShapeError, match=r"^features: expected \[C, h, w\] or \[L, C, h, w\]"):
        report.features_to_rgb(torch.zeros(6, 7))
    with pytest.raises(pmrs.ShapeError, match="^level:"):
        report.features_to_rgb(fl, level=3)


# ------------------------------------------------------------------------------ panel


def test_panel_png(tmp_path: Path) -> None:
    image = torch.rand(60, 80, 3)
    rendered = np.random.default_rng(0).random((30, 40, 3))
    pm, _, _ = rank3_posemap(h=15, w=20)
    out = report.plot_posemap_panel(
        image, rendered, pm, torch.randn(2, 16, 8, 10), tmp_path / "p" / "panel.png",
        posemap_gt=pm + 0.1,
    )
    check_png(out)
    # minimal: no render, no features, custom titles, CHW image
    out2 = report.plot_posemap_panel(
        image.permute(2, 0, 1), None, pm, None, tmp_path / "p2.png", titles=["a", "b"]
    )
    check_png(out2)


def test_panel_bad_inputs(tmp_path: Path) -> None:
    pm = torch.randn(6, 8, 4)
    img = torch.rand(12, 16, 3)
    with pytest.raises(pmrs.ShapeError, match="^image:"):
        report.plot_posemap_panel(torch.rand(12, 16), None, pm, None, tmp_path / "x.png")
    with pytest.raises(pmrs.ShapeError, match="^rendered:"):
        report.plot_posemap_panel(img, torch.rand(12, 16, 4), pm, None, tmp_path / "x.png")
    with pytest.raises(pmrs.ShapeError, match="^posemap:"):
        report.plot_posemap_panel(img, None, torch.randn(6, 8), None, tmp_path / "x.png")
    with pytest.raises(pmrs.ShapeError, match="^posemap_gt:"):
        report.plot_posemap_panel(
            img, None, pm, None, tmp_path / "x.png", posemap_gt=torch.randn(6, 8, 5)
        )
    with pytest.raises(pmrs.ShapeError, match="^features:"):
        report.plot_posemap_panel(img, None, pm, torch.randn(4, 6), tmp_path / "x.png")
    with pytest.raises(pmrs.ShapeError, match="^titles:"):
        report.plot_posemap_panel(img, None, pm, None, tmp_path / "x.png", titles=["one"])
    assert not (tmp_path / "x.png").exists()


# ------------------------------------------------------------------------------ tables


ROWS = [
    {
        "name": "DFNet",
        "median_t_err_m": 0.123456,
        "median_r_err_deg": 2.3456,
        "mean_t_err_m": 0.2,
        "mean_r_err_deg": 3.14159,
        "recalls": {"5cm_5deg": 0.4125, "2cm_2deg": 0.1},
        "note": "paper setting",
    },
    {"name": "PoseMap", "median_t_err_m": 0.05, "median_r_err_deg": 1.0},
]


def test_write_table_text(tmp_path: Path) -> None:
    text = report.write_table(ROWS, tmp_path / "t" / "results.txt")
    assert (tmp_path / "t" / "results.txt").read_text() == text + "\n"
    lines = text.splitlines()
    assert len(lines) == 4
    assert lines[0].split()[0] == "name" and "median t (m)" in lines[0] and "note" in lines[0]
    assert set(lines[1].replace(" ", "")) == {"-"}
    for s in ("0.123", "2.35", "0.200", "3.14", "41.2", "10.0", "paper setting"):
        assert s in lines[2]
    assert "0.1235" not in text and "2.346" not in text
    assert "0.050" in lines[3] and "1.00" in lines[3] and "-" in lines[3]
    # fixed width: the numeric columns end at the same offset on every line
    end = lines[0].index("median r (deg)") + len("median r (deg)")
    assert lines[2][end - 4 : end] == "2.35" and lines[3][end - 4 : end] == "1.00"
    assert report.write_table(ROWS) == text


def test_write_table_markdown(tmp_path: Path) -> None:
    md = report.write_table(ROWS, tmp_path / "results.md")
    assert (tmp_path / "results.md").read_text() == md + "\n"
    lines = md.splitlines()
    assert lines[0].startswith("| name | median t (m) | median r (deg) |")
    assert lines[1].startswith("|:---|---:|---:|")
    assert lines[2].startswith("| DFNet | 0.123 | 2.35 | 0.200 | 3.14 | 41.2 | 10.0 |")
    assert len(lines) == 4 and all(ln.startswith("|") and ln.endswith("|") for ln in lines)


def test_write_table_minimal_and_summary() -> None:
    text = report.write_table([{"name": "a", "median_t_err_m": 1, "median_r_err_deg": 2}])
    assert text.splitlines()[2].split() == ["a", "1.000", "2.00"]
    assert "mean" not in text and "note" not in text
    summary = pmrs.metrics.PoseSummary(
        n=3, median_t_err_m=0.5, mean_t_err_m=0.6, median_r_err_deg=5.0, mean_r_err_deg=6.0,
        recalls={"5cm_5deg": 1 / 3},
    )
    row = report.row_from_summary("x", summary, note="n=3")
    assert "33.3" in report.write_table([row])


def test_write_table_bad_rows() -> None:
    with pytest.raises(pmrs.InvalidValueError, match="^rows:"):
        report.write_table([])
    with pytest.raises(pmrs.InvalidValueError, match=r"^rows\[0\]: missing key"):
        report.write_table([{"name": "a", "median_t_err_m": 1.0}])
    with pytest.raises(pmrs.InvalidValueError, match=r"^rows\[0\]: unknown key"):
        report.write_table([{"name": "a", "median_t_err_m": 1, "median_r_err_deg": 2, "x": 1}])
    with pytest.raises(pmrs.ArgumentTypeError, match=r"^rows\[0\].median_t_err_m"):
        report.write_table([{"name": "a", "median_t_err_m": "big", "median_r_err_deg": 2}])
