"""pmrs.metrics against plain PyTorch / numpy references, accuracy near 0 and 180 degrees,
recalls, the outlier analysis, and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import pmrs
from pmrs import metrics

F64 = torch.float64


def skew(v: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack(
        [torch.stack([z, -w, y], -1), torch.stack([w, z, -x], -1), torch.stack([-y, x, z], -1)],
        -2,
    )


def rotations(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rotation matrices exp([w]_x) of rotation vectors ``[B, 3]``."""
    return torch.linalg.matrix_exp(skew(axis_angle))


def random_poses(b: int, gen: torch.Generator | None = None) -> torch.Tensor:
    w = torch.randn(b, 3, dtype=F64, generator=gen)
    t = torch.randn(b, 3, 1, dtype=F64, generator=gen) * 3.0
    return torch.cat([rotations(w), t], dim=2)


def reference_errors(pred: torch.Tensor, gt: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Plain PyTorch: centre distance; SVD projection of both rotations; acos of the trace."""
    pred, gt = pred.reshape(-1, 3, 4).to(F64), gt.reshape(-1, 3, 4).to(F64)
    t_err = torch.linalg.norm(pred[:, :, 3] - gt[:, :, 3], dim=1)

    def project(r):
        u, _, vh = torch.linalg.svd(r)
        d = torch.det(u @ vh)
        fix = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
        return u @ fix @ vh

    rel = project(pred[:, :, :3]) @ project(gt[:, :, :3]).transpose(1, 2)
    cos = ((rel.diagonal(dim1=1, dim2=2).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    return t_err.numpy(), torch.rad2deg(torch.acos(cos)).numpy()


def test_pose_errors_match_reference_in_every_layout():
    gen = torch.Generator().manual_seed(1)
    gt = random_poses(64, gen)
    # Relative rotations between 5 and 170 degrees (acos is well conditioned there), plus
    # non-orthonormal noise as an APR would regress.
    axis = torch.nn.functional.normalize(torch.randn(64, 3, dtype=F64, generator=gen), dim=1)
    angle = torch.deg2rad(5.0 + 165.0 * torch.rand(64, 1, dtype=F64, generator=gen))
    r_pred = rotations(axis * angle) @ gt[:, :, :3]
    r_pred = r_pred + 0.01 * torch.randn(64, 3, 3, dtype=F64, generator=gen)
    t_pred = gt[:, :, 3:] + 0.1 * torch.randn(64, 3, 1, dtype=F64, generator=gen)
    pred = torch.cat([r_pred, t_pred], dim=2)
    want_t, want_r = reference_errors(pred, gt)

    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64).expand(64, 1, 4)
    for p, g in [
        (pred, gt),
        (torch.cat([pred, bottom], 1), gt.reshape(64, 12)),
        (pred.reshape(64, 12), torch.cat([gt, bottom], 1)),
    ]:
        t_err, r_err = metrics.pose_errors(p, g)
        assert t_err.dtype == r_err.dtype == F64 and t_err.shape == r_err.shape == (64,)
        np.testing.assert_allclose(t_err.numpy(), want_t, rtol=0, atol=1e-12)
        np.testing.assert_allclose(r_err.numpy(), want_r, rtol=0, atol=1e-7)

    # float32 input and autograd tensors are accepted (copied to the host, float64 out).
    t32, r32 = metrics.pose_errors(pred.float().requires_grad_(), gt.float())
    np.testing.assert_allclose(t32.numpy(), want_t, atol=1e-5)
    np.testing.assert_allclose(r32.numpy(), want_r, atol=1e-3)


def test_identical_and_known_rotations():
    gt = random_poses(3)
    t_err, r_err = metrics.pose_errors(gt, gt)
    assert torch.all(t_err == 0)
    assert torch.all(r_err.abs() < 1e-6)
    z = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)
    for angle_deg in (90.0, 180.0, 179.999, 1e-7):
        r = rotations(z * math.radians(angle_deg))
        g = gt[:1].clone()
        p = g.clone()
        p[:, :, :3] = r @ g[:, :, :3]
        _, r_err = metrics.pose_errors(p, g)
        want = angle_deg
        if angle_deg < 1e-3:
            assert abs(r_err.item() - want) / want < 1e-5, r_err.item()
        else:
            assert abs(r_err.item() - want) < 1e-9, r_err.item()


def test_summarize_matches_numpy():
    gen = torch.Generator().manual_seed(2)
    t_err = torch.rand(101, dtype=F64, generator=gen) * 0.2
    r_err = torch.rand(101, dtype=F64, generator=gen) * 10.0
    s = metrics.summarize(t_err, r_err, thresholds=[(0.25, 2.0), (0.05, 5.0)])
    assert isinstance(s, metrics.PoseSummary)
    t, r = t_err.numpy(), r_err.numpy()
    assert s.n == 101
    assert s.median_t_err_m == pytest.approx(np.median(t), abs=1e-15)
    assert s.median_r_err_deg == pytest.approx(np.median(r), abs=1e-15)
    assert s.mean_t_err_m == pytest.approx(t.mean(), rel=1e-14)
    assert s.mean_r_err_deg == pytest.approx(r.mean(), rel=1e-14)
    assert list(s.recalls) == ["5cm_5deg", "2cm_2deg", "10cm_5deg", "25cm_2deg"]
    for key, (tm, rd) in zip(s.recalls, [(0.05, 5.0), (0.02, 2.0), (0.10, 5.0), (0.25, 2.0)]):
        count = int(np.sum((t <= tm) & (r <= rd)))
        assert s.recall_counts[key] == count
        assert s.recalls[key] == pytest.approx(count / 101)

    # Even count: the median is the mean of the two middle values; lists work too.
    s = metrics.summarize([0.4, 0.1, 0.3, 0.2], [4.0, 1.0, 3.0, 2.0])
    assert s.median_t_err_m == pytest.approx(0.25)
    assert s.median_r_err_deg == pytest.approx(2.5)
    # Bounds are inclusive: 0.1 m / 1 deg counts for 10 cm / 5 deg.
    assert s.recalls == {"5cm_5deg": 0.0, "2cm_2deg": 0.0, "10cm_5deg": 0.25}


def blobs(per: int = 15):
    gen = torch.Generator().manual_seed(3)
    centres = torch.tensor([[0.0, 0.0, 0.0], [8.0, 0.0, 0.0], [0.0, 8.0, 4.0]], dtype=F64)
    pts = centres.repeat_interleave(per, 0) + 0.1 * torch.randn(3 * per, 3, dtype=F64,
                                                                generator=gen)
    return pts, centres


def test_kmeans_finds_clusters_deterministically():
    pts, truth = blobs()
    centres, labels = metrics.kmeans(pts, 3, seed=5)
    assert centres.shape == (3, 3) and labels.shape == (45,) and labels.dtype == torch.int64
    assert torch.cdist(truth, centres).min(dim=1).values.max() < 0.1
    for b in range(3):
        assert torch.unique(labels[b * 15:(b + 1) * 15]).numel() == 1
    assert torch.unique(labels).numel() == 3
    again, labels2 = metrics.kmeans(pts, 3, seed=5)
    assert torch.equal(centres, again) and torch.equal(labels, labels2)
    # Reference property: each label is the nearest centre.
    assert torch.equal(torch.cdist(pts, centres).argmin(dim=1), labels)
    # k above the number of points: min(k, n) clusters.
    c, _ = metrics.kmeans(pts[:4], 10)
    assert c.shape == (4, 3)


def test_outlier_analysis_matches_a_torch_reference():
    train, _ = blobs()
    gen = torch.Generator().manual_seed(4)
    test_pos = torch.randn(40, 3, dtype=F64, generator=gen) * 6.0
    test_c2w = torch.cat([torch.eye(3, dtype=F64).expand(40, 3, 3), test_pos[:, :, None]], 2)
    t_err = torch.rand(40, dtype=F64, generator=gen)
    r_err = torch.rand(40, dtype=F64, generator=gen) * 10.0
    train_c2w = torch.cat([torch.eye(3, dtype=F64).expand(45, 3, 3), train[:, :, None]], 2)

    out = metrics.outlier_analysis(train_c2w, test_c2w, t_err, r_err, k=3, top_k=7, seed=1)
    assert isinstance(out, metrics.OutlierAnalysis)
    dist = torch.cdist(test_pos, out.centres).min(dim=1).values
    torch.testing.assert_close(out.distance_m, dist, rtol=0, atol=1e-12)
    want_idx = torch.argsort(dist, descending=True, stable=True)[:7]
    assert torch.equal(out.indices, want_idx)
    assert out.mean_t_err_m == pytest.approx(t_err[want_idx].mean().item(), rel=1e-12)
    assert out.mean_r_err_deg == pytest.approx(r_err[want_idx].mean().item(), rel=1e-12)
    # Positions [N, 3] work as well as poses; top_k above N takes every test pose.
    out2 = metrics.outlier_analysis(train, test_pos, t_err.tolist(), r_err, k=3, top_k=100,
                                    seed=1)
    assert out2.indices.numel() == 40
    assert out2.mean_t_err_m == pytest.approx(t_err.mean().item(), rel=1e-12)
    # Deterministic for a seed.
    out3 = metrics.outlier_analysis(train_c2w, test_c2w, t_err, r_err, k=3, top_k=7, seed=1)
    assert torch.equal(out3.centres, out.centres) and torch.equal(out3.indices, out.indices)


def _pose_error_cases():
    ok = random_poses(2)
    return [
        (("pred", ok[:, :3, :3], ok), pmrs.ShapeError, "[B, 3, 4]"),
        (("pred", ok[:0], ok[:0]), pmrs.ShapeError, "non-empty"),
        (("gt", ok, ok[:1]), pmrs.ShapeError, "2 poses"),
        (("pred", ok.to(torch.int64), ok), pmrs.DTypeError, "floating-point"),
        (("pred", torch.full_like(ok, float("nan")), ok), pmrs.InvalidValueError, "NaN"),
        (("gt", ok, torch.cat([ok[:, :, :3] * torch.tensor([1.0, 1.0, -1.0], dtype=F64),
                               ok[:, :, 3:]], 2)), pmrs.InvalidValueError, "det"),
        (("pred", [[1.0]], ok), pmrs.ArgumentTypeError, "torch.Tensor"),
    ]


@pytest.mark.parametrize("case, exc, words", _pose_error_cases())
def test_pose_errors_bad_input_names_the_argument(case, exc, words):
    arg, pred, gt = case
    with pytest.raises(exc) as info:
        metrics.pose_errors(pred, gt)
    msg = str(info.value)
    assert msg.startswith(f"{arg}:"), msg
    assert words in msg, msg


@pytest.mark.parametrize(
    "kwargs, exc, arg",
    [
        ({"t_err_m": torch.zeros(0, dtype=F64), "r_err_deg": torch.zeros(0, dtype=F64)},
         pmrs.ShapeError, "t_err_m"),
        ({"r_err_deg": torch.ones(3, dtype=F64)}, pmrs.ShapeError, "r_err_deg"),
        ({"t_err_m": torch.tensor([0.1, float("inf")], dtype=F64)}, pmrs.InvalidValueError,
         "t_err_m"),
        ({"r_err_deg": torch.tensor([-1.0, 1.0], dtype=F64)}, pmrs.InvalidValueError,
         "r_err_deg"),
        ({"thresholds": [(0.0, 5.0)]}, pmrs.InvalidValueError, "thresholds"),
        ({"thresholds": [(0.1, float("nan"))]}, pmrs.InvalidValueError, "thresholds"),
        ({"thresholds": ["5cm"]}, pmrs.ArgumentTypeError, "thresholds"),
        ({"t_err_m": torch.ones(2, 1, dtype=F64)}, pmrs.ShapeError, "t_err_m"),
    ],
)
def test_summarize_bad_input_names_the_argument(kwargs, exc, arg):
    args = {"t_err_m": torch.ones(2, dtype=F64), "r_err_deg": torch.ones(2, dtype=F64)}
    args.update(kwargs)
    with pytest.raises(exc, match=rf"^{arg}: "):
        metrics.summarize(**args)


@pytest.mark.parametrize(
    "kwargs, exc, arg",
    [
        ({"k": 0}, pmrs.InvalidValueError, "k"),
        ({"k": -2}, pmrs.InvalidValueError, "k"),
        ({"k": 2.5}, pmrs.ArgumentTypeError, "k"),
        ({"top_k": 0}, pmrs.InvalidValueError, "top_k"),
        ({"seed": -1}, pmrs.InvalidValueError, "seed"),
        ({"max_iter": 0}, pmrs.InvalidValueError, "max_iter"),
        ({"train_c2w": torch.zeros(0, 3, dtype=F64)}, pmrs.ShapeError, "train_c2w"),
        ({"train_c2w": torch.zeros(5, 2, dtype=F64)}, pmrs.ShapeError, "train_c2w"),
        ({"test_c2w": torch.full((4, 3), float("nan"), dtype=F64)}, pmrs.InvalidValueError,
         "test_c2w"),
        ({"t_err_m": torch.ones(3, dtype=F64), "r_err_deg": torch.ones(3, dtype=F64)},
         pmrs.ShapeError, "t_err_m"),
    ],
)
def test_outlier_analysis_bad_input_names_the_argument(kwargs, exc, arg):
    args = {
        "train_c2w": torch.randn(10, 3, dtype=F64),
        "test_c2w": torch.randn(4, 3, dtype=F64),
        "t_err_m": torch.ones(4, dtype=F64),
        "r_err_deg": torch.ones(4, dtype=F64),
    }
    args.update(kwargs)
    with pytest.raises(exc, match=rf"^{arg}: "):
        metrics.outlier_analysis(**args)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_poses_are_copied_to_the_host():
    gt = random_poses(8)
    pred = gt + 0.01
    t_cpu, r_cpu = metrics.pose_errors(pred, gt)
    t_gpu, r_gpu = metrics.pose_errors(pred.cuda().float(), gt.cuda())
    assert t_gpu.device.type == "cpu"
    np.testing.assert_allclose(t_gpu.numpy(), t_cpu.numpy(), atol=1e-5)
    np.testing.assert_allclose(r_gpu.numpy(), r_cpu.numpy(), atol=1e-3)


def test_one_set_of_error_names_from_summary_to_every_report():
    """The summary's fields carry the names that every report writes (pm-eval's JSON
    summary, the trainers' and the retrieval baseline's error dicts): one set of names."""
    import dataclasses

    from pmrs import retrieval

    names = {f.name for f in dataclasses.fields(metrics.PoseSummary)} - {"recalls",
                                                                          "recall_counts", "n"}
    assert names == {"median_t_err_m", "mean_t_err_m", "median_r_err_deg", "mean_r_err_deg"}
    gen = torch.Generator().manual_seed(0)
    imgs = torch.rand(4, 8, 8, 3, generator=gen)
    c2w = torch.eye(4, dtype=torch.float64)[:3].expand(4, 3, 4).clone()
    c2w[:, :, 3] = torch.rand(4, 3, generator=gen, dtype=torch.float64)
    out = retrieval.retrieval_errors(imgs[:2], c2w[:2], imgs[2:], c2w[2:])
    assert names <= set(out), sorted(out)
