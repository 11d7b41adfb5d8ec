"""pmrs.retrieval: thumbnail descriptors against plain PyTorch, nearest against brute force,
exact localisation of a database image, errors naming the argument, uint8 input."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

import pmrs
from pmrs import retrieval as R


def reference_descriptors(images: torch.Tensor, size: int) -> torch.Tensor:
    """F.adaptive_avg_pool2d, flatten channel-major, zero mean, unit norm (zero when flat)."""
    x = images.double()
    if images.dtype == torch.uint8:
        x = x / 255.0
    d = F.adaptive_avg_pool2d(x.permute(0, 3, 1, 2), size).flatten(1)
    d = d - d.mean(1, keepdim=True)
    n = d.norm(dim=1, keepdim=True)
    flat = n < 1e-6 * math.sqrt(d.shape[1])
    return torch.where(flat, torch.zeros_like(d), d / n.clamp_min(1e-300))


def random_poses(n: int, gen: torch.Generator) -> torch.Tensor:
    aa = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    c2w = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    c2w[:, :3, :3] = pmrs.se3.axis_angle_to_matrix(aa)
    c2w[:, :3, 3] = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    return c2w


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(0)


@pytest.mark.parametrize("shape,size", [((3, 17, 23), 8), ((2, 40, 30), 32), ((1, 5, 6), 7)])
def test_descriptors_match_torch(gen, shape, size):
    b, h, w = shape
    images = torch.rand(b, h, w, 3, generator=gen, dtype=torch.float64)
    d = R.thumbnail_descriptors(images, size)
    assert d.shape == (b, 3 * size * size) and d.dtype == torch.float64
    torch.testing.assert_close(d, reference_descriptors(images, size), atol=1e-12, rtol=0)
    d32 = R.thumbnail_descriptors(images.float(), size)
    assert d32.dtype == torch.float32
    torch.testing.assert_close(d32.double(), reference_descriptors(images, size), atol=1e-5,
                               rtol=0)
    assert torch.allclose(d.norm(dim=1), torch.ones(b, dtype=torch.float64))


def test_uint8_and_default_size(gen):
    images = (torch.rand(2, 48, 64, 3, generator=gen) * 255).round().to(torch.uint8)
    d = R.thumbnail_descriptors(images)
    assert d.shape == (2, 3 * 32 * 32) and d.dtype == torch.float32
    torch.testing.assert_close(d.double(), reference_descriptors(images, 32), atol=1e-5, rtol=0)
    torch.testing.assert_close(d, R.thumbnail_descriptors(images.float() / 255.0))


def test_constant_images_are_finite():
    images = torch.full((2, 12, 10, 3), 0.7)
    images[1] = 0.0
    d = R.thumbnail_descriptors(images, 4)
    assert torch.isfinite(d).all() and (d == 0).all()


def test_nearest_matches_brute_force(gen):
    q, n, dim, k = 7, 11, 5, 4
    query = torch.randn(q, dim, generator=gen, dtype=torch.float64)
    db = torch.randn(n, dim, generator=gen, dtype=torch.float64)
    scores, idx = R.nearest(query, db, k)
    assert scores.shape == idx.shape == (q, k) and idx.dtype == torch.int64
    for i in range(q):
        sims = []
        for j in range(n):
            a, b = query[i].tolist(), db[j].tolist()
            dot = sum(x * y for x, y in zip(a, b))
            sims.append((dot / (math.hypot(*a) * math.hypot(*b)), j))
        sims.sort(reverse=True)
        assert idx[i].tolist() == [j for _, j in sims[:k]]
        assert scores[i].tolist() == pytest.approx([s for s, _ in sims[:k]], abs=1e-12)
    s1, i1 = R.nearest(query.float(), db.float())
    assert s1.shape == (q, 1) and s1.dtype == torch.float32
    assert i1[:, 0].tolist() == idx[:, 0].tolist()


def test_localize_recovers_a_database_image_exactly(gen):
    train = torch.rand(8, 24, 32, 3, generator=gen)
    c2w = random_poses(8, gen)
    index = R.RetrievalIndex(train, c2w, size=16)
    assert len(index) == 8 and index.size == 16
    assert index.descriptors.shape == (8, 3 * 16 * 16)
    query = train[[5, 0, 5]]
    pred, idx, score = index.localize(query)
    assert pred.shape == (3, 4, 4) and pred.dtype == torch.float64
    assert idx.tolist() == [5, 0, 5]
    assert torch.equal(pred, c2w[[5, 0, 5]])
    assert score.dtype == torch.float64 and score.tolist() == pytest.approx([1.0] * 3, abs=1e-6)
    # 3x4 poses, uint8 images and queries of another resolution.
    u8 = (train * 255).round().to(torch.uint8)
    index = R.RetrievalIndex(u8, c2w[:, :3, :4].float(), size=8)
    big = F.interpolate(u8[[2, 7]].permute(0, 3, 1, 2).float(), scale_factor=2.0,
                        mode="nearest").permute(0, 2, 3, 1).round().to(torch.uint8)
    pred, idx, _ = index.localize(big)
    assert idx.tolist() == [2, 7]
    torch.testing.assert_close(pred, c2w[[2, 7]].float().double())
    e = R.retrieval_errors(train, c2w, train[[1, 3]], c2w[[1, 3]], size=16)
    assert set(e) == {"median_t_err_m", "median_r_err_deg", "mean_t_err_m", "mean_r_err_deg",
                      "recalls", "n"}
    assert e["n"] == 2 and e["median_t_err_m"] == 0.0 and e["recalls"]["5cm_5deg"] == 1.0
    assert e["median_r_err_deg"] == pytest.approx(0.0, abs=1e-6)


def test_retrieval_errors_scale(gen):
    train = torch.rand(4, 16, 16, 3, generator=gen)
    c2w = random_poses(4, gen)
    gt = c2w[[0]].clone()
    gt[:, 0, 3] += 0.5
    e1 = R.retrieval_errors(train, c2w, train[[0]], gt)
    e2 = R.retrieval_errors(train, c2w, train[[0]], gt, scale=2.0)
    assert e1["median_t_err_m"] == pytest.approx(0.5) and e2["median_t_err_m"] == pytest.approx(
        0.25)
    with pytest.raises(pmrs.InvalidValueError, match="^scale"):
        R.retrieval_errors(train, c2w, train, c2w, scale=0.0)


def test_errors_name_the_argument(gen):
    x = torch.rand(2, 8, 8, 3, generator=gen)
    with pytest.raises(pmrs.ShapeError, match="^images"):
        R.thumbnail_descriptors(x[..., :2])
    with pytest.raises(pmrs.ShapeError, match="^images"):
        R.thumbnail_descriptors(x[0])
    with pytest.raises(pmrs.ShapeError, match="^images"):
        R.thumbnail_descriptors(x[:0])
    with pytest.raises(pmrs.DTypeError, match="^images"):
        R.thumbnail_descriptors(x.long())
    with pytest.raises(pmrs.InvalidValueError, match="^images"):
        R.thumbnail_descriptors(torch.full_like(x, float("nan")))
    with pytest.raises(pmrs.InvalidValueError, match="^size"):
        R.thumbnail_descriptors(x, 0)
    with pytest.raises(pmrs.ArgumentTypeError, match="^size"):
        R.thumbnail_descriptors(x, 4.0)
    with pytest.raises(pmrs.ArgumentTypeError, match="^images"):
        R.thumbnail_descriptors(x.numpy())
    q = torch.randn(3, 6)
    with pytest.raises(pmrs.ShapeError, match="^database"):
        R.nearest(q, torch.randn(0, 6))
    with pytest.raises(pmrs.ShapeError, match="^database"):
        R.nearest(q, torch.randn(4, 5))
    with pytest.raises(pmrs.DTypeError, match="^database"):
        R.nearest(q, torch.randn(4, 6, dtype=torch.float64))
    with pytest.raises(pmrs.ShapeError, match="^query"):
        R.nearest(q[0], q)
    with pytest.raises(pmrs.InvalidValueError, match="^k"):
        R.nearest(q, q, 4)
    with pytest.raises(pmrs.InvalidValueError, match="^k"):
        R.nearest(q, q, 0)
    c2w = random_poses(2, gen)
    with pytest.raises(pmrs.ShapeError, match="^train_c2w"):
        R.RetrievalIndex(x, c2w[:1])
    with pytest.raises(pmrs.ShapeError, match="^train_c2w"):
        R.RetrievalIndex(x, c2w[:, :2])
    with pytest.raises(pmrs.ShapeError, match="^train_images"):
        R.RetrievalIndex(x[..., 0], c2w)
    index = R.RetrievalIndex(x, c2w, size=4)
    with pytest.raises(pmrs.ShapeError, match="^query_images"):
        index.localize(x[0])
    with pytest.raises(pmrs.DTypeError, match="^query_images"):
        index.localize(x.int())
    # Every one is also the matching built-in exception.
    with pytest.raises(ValueError):
        R.nearest(q, q, 4)
