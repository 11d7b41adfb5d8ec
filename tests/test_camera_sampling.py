"""Rays and sampling against plain PyTorch references, gradcheck w.r.t. the pose."""

from __future__ import annotations

import math

import pytest
import torch

import pmrs
from pmrs import camera, sampling


def ref_rays(c2w, fx, fy, cx, cy, w, h):
    """Plain PyTorch rays through pixel centres, OpenGL camera axes."""
    v, u = torch.meshgrid(torch.arange(h, dtype=c2w.dtype) + 0.5,
                          torch.arange(w, dtype=c2w.dtype) + 0.5, indexing="ij")
    d = torch.stack([(u - cx) / fx, -(v - cy) / fy, -torch.ones_like(u)], -1)
    raw = torch.einsum("bij,hwj->bhwi", c2w[:, :3, :3], d)
    o = c2w[:, None, None, :3, 3].expand_as(raw)
    return o, raw / raw.norm(dim=-1, keepdim=True), raw


def random_pose(b, dtype=torch.float64):
    q = torch.nn.functional.normalize(torch.randn(b, 4, dtype=dtype), dim=-1)
    w, x, y, z = q.unbind(-1)
    r = torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).view(b, 3, 3)
    return torch.cat([r, torch.randn(b, 3, 1, dtype=dtype)], -1)


def test_intrinsics():
    k = camera.Intrinsics.from_fov_x(800, 800, 0.6911112070083618)
    assert math.isclose(k.fx, 1111.111, rel_tol=1e-6) and k.cx == 400.0
    s = k.scaled(16)
    assert (s.width, s.height) == (50, 50) and math.isclose(s.fx, k.fx / 16)
    assert k.matrix()[0][2] == 400.0
    with pytest.raises(pmrs.InvalidValueError, match="^fx: "):
        camera.Intrinsics(-1.0, 1.0, 0.0, 0.0, 4, 4)
    with pytest.raises(pmrs.InvalidValueError, match="^factor: "):
        k.scaled(1000)


def test_image_rays_match_reference():
    c2w = random_pose(3)
    k = camera.Intrinsics(30.0, 32.0, 9.5, 6.0, 20, 13)
    got = camera.image_rays(c2w, k)
    want = ref_rays(c2w, 30.0, 32.0, 9.5, 6.0, 20, 13)
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, rtol=0, atol=1e-12)
    # [B, 4, 4] input gives the same rays.
    c2w44 = torch.cat([c2w, torch.tensor([[[0, 0, 0, 1.0]]], dtype=torch.float64).expand(3, 1, 4)], 1)
    torch.testing.assert_close(camera.image_rays(c2w44, k).directions, got.directions)


def test_posemap_grid_shape_and_values():
    k = camera.Intrinsics.from_fov_x(427, 240, 1.0)
    c2w = random_pose(2)
    grid = camera.posemap_rays(c2w, k)
    assert grid.directions.shape == (2, 15, 26, 3)
    s = 16.0
    want = ref_rays(c2w, k.fx / s, k.fy / s, k.cx / s, k.cy / s, 26, 15)
    torch.testing.assert_close(grid.directions_raw, want[2], rtol=0, atol=1e-12)
    assert camera.posemap_rays(c2w, camera.Intrinsics.from_fov_x(854, 480, 1.0)).origins.shape == (2, 30, 53, 3)


def test_rays_gradcheck_wrt_pose():
    k = camera.Intrinsics(8.0, 8.0, 4.0, 3.0, 8, 6)
    c2w = random_pose(2).requires_grad_()
    assert torch.autograd.gradcheck(lambda p: tuple(camera.posemap_rays(p, k, stride=2)), (c2w,))
    assert torch.autograd.gradcheck(lambda p: tuple(camera.random_rays(p, k, 10, seed=3)[0]), (c2w,))


def test_random_rays_seeded_and_consistent():
    k = camera.Intrinsics(8.0, 8.0, 4.0, 3.0, 8, 6)
    c2w = random_pose(4)
    (r1, i1), (r2, i2) = camera.random_rays(c2w, k, 50, 1), camera.random_rays(c2w, k, 50, 1)
    assert torch.equal(i1, i2) and torch.equal(r1.directions, r2.directions)
    assert not torch.equal(i1, camera.random_rays(c2w, k, 50, 2)[1])
    full = camera.image_rays(c2w, k)
    torch.testing.assert_close(r1.directions, full.directions[i1[:, 0], i1[:, 1], i1[:, 2]])
    assert i1[:, 1].max() < 6 and i1[:, 2].max() < 8


def test_opengl_opencv():
    c2w = random_pose(2)
    cv = camera.opengl_to_opencv(c2w)
    torch.testing.assert_close(cv[:, :, 1], -c2w[:, :, 1])
    torch.testing.assert_close(cv[:, :, 2], -c2w[:, :, 2])
    torch.testing.assert_close(camera.opengl_to_opencv(cv), c2w)


def test_bad_rays_input():
    k = camera.Intrinsics(8.0, 8.0, 4.0, 3.0, 8, 6)
    with pytest.raises(pmrs.ShapeError, match=r"^c2w: .*\[B, 3, 4\]"):
        camera.image_rays(torch.zeros(2, 3, 3), k)
    with pytest.raises(pmrs.InvalidValueError, match="^c2w: .*NaN"):
        camera.image_rays(torch.full((1, 3, 4), float("nan")), k)
    with pytest.raises(pmrs.ShapeError, match="^c2w: .*non-empty"):
        camera.image_rays(torch.zeros(0, 3, 4), k)
    with pytest.raises(pmrs.ArgumentTypeError, match="^c2w: "):
        camera.image_rays([[1, 0, 0, 0]], k)
    with pytest.raises(TypeError):
        camera.image_rays(torch.zeros(1, 3, 4), "not intrinsics")


def ref_sample_pdf(bins, weights, u):
    """nerf_pl's sample_pdf in plain PyTorch, with given quantiles u."""
    weights = weights + 1e-5
    pdf = weights / weights.sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, -1)], -1)
    inds = torch.searchsorted(cdf, u, right=True)
    below = (inds - 1).clamp_min(0)
    above = inds.clamp_max(weights.shape[1])
    cdf_g = torch.stack([cdf.gather(1, below), cdf.gather(1, above)], -1)
    bins_g = torch.stack([bins.gather(1, below), bins.gather(1, above)], -1)
    denom = cdf_g[..., 1] - cdf_g[..., 0]
    denom[denom < 1e-5] = 1
    return bins_g[..., 0] + (u - cdf_g[..., 0]) / denom * (bins_g[..., 1] - bins_g[..., 0])


def test_sample_pdf_matches_reference():
    bins = torch.sort(torch.rand(6, 9, dtype=torch.float64) * 4, dim=1).values
    w = torch.rand(6, 8, dtype=torch.float64)
    got = sampling.sample_pdf(bins, w, 17)
    u = torch.linspace(0, 1, 17, dtype=torch.float64).expand(6, 17).contiguous()
    torch.testing.assert_close(got, ref_sample_pdf(bins, w, u), rtol=0, atol=1e-12)
    seeded = sampling.sample_pdf(bins, w, 17, seed=5)
    assert torch.equal(seeded, sampling.sample_pdf(bins, w, 17, seed=5))
    assert ((seeded >= bins[:, :1]) & (seeded <= bins[:, -1:])).all()


def test_stratified_deltas_points_importance():
    near, far = torch.full((4,), 2.0), torch.full((4,), 6.0)
    t = sampling.stratified(near, far, 64, seed=0)
    assert t.shape == (4, 64) and (t >= 2).all() and (t <= 6).all()
    assert (t[:, 1:] >= t[:, :-1]).all()
    det = sampling.stratified(near, far, 5)
    torch.testing.assert_close(det[0], torch.tensor([2.0, 3.0, 4.0, 5.0, 6.0]))
    d = sampling.deltas(det)
    torch.testing.assert_close(d[0], torch.tensor([1.0, 1.0, 1.0, 1.0, sampling.NERFW_LAST_DELTA]))
    o, dirs = torch.zeros(4, 3), torch.nn.functional.normalize(torch.randn(4, 3), dim=-1)
    p = sampling.points(o, dirs, det)
    torch.testing.assert_close(p[:, 2], dirs * 4.0)
    fine = sampling.importance(t, torch.rand(4, 64), 64, seed=1)
    assert fine.shape == (4, 128) and (fine[:, 1:] >= fine[:, :-1]).all()
    n, f = sampling.near_far_aabb(torch.tensor([[0.0, 0.0, 5.0]]), torch.tensor([[0.0, 0.0, -1.0]]),
                                  [-1, -1, -1], [1, 1, 1])
    assert (n.item(), f.item()) == (4.0, 6.0)
    with pytest.raises(pmrs.ShapeError, match="^far: "):
        sampling.stratified(near, torch.ones(3), 8)
    with pytest.raises(pmrs.InvalidValueError, match="^n: "):
        sampling.stratified(near, far, 0)
    with pytest.raises(pmrs.ShapeError, match="^bins: "):
        sampling.sample_pdf(torch.rand(2, 4), torch.rand(2, 4), 3)


def test_oversized_requests_are_errors_before_any_allocation():
    """Sizes from a user are checked before anything is allocated (issue 16: these aborted the
    process or raised InternalError)."""
    import pmrs
    from pmrs import camera, sampling

    k = camera.Intrinsics(100, 100, 50, 50, 64, 48)
    with pytest.raises(pmrs.InvalidValueError, match="n: .*more than"):
        camera.random_rays(torch.eye(4)[None], k, n=2**40, seed=0)
    with pytest.raises(pmrs.InvalidValueError, match="width x height"):
        camera.Intrinsics(100, 100, 50, 50, 2**62, 4)
    with pytest.raises(pmrs.InvalidValueError, match="n: .*samples"):
        sampling.stratified(torch.zeros(4), torch.ones(4), 2**40, seed=1)
    with pytest.raises(pmrs.InvalidValueError, match="far >= near"):
        sampling.stratified(torch.ones(4), torch.zeros(4), 8)
    # Ordinary sizes still work.
    rays, idx = camera.random_rays(torch.eye(4)[None], k, n=1000, seed=0)
    assert idx.shape == (1000, 3)


def test_negative_sizes_and_seeds_are_named_errors(tmp_path):
    """Issue 16: negative downsample / seed used to raise a bare OverflowError from the
    bindings."""
    import pmrs
    from pmrs import camera, data, sampling

    k = camera.Intrinsics(100, 100, 50, 50, 64, 48)
    with pytest.raises(pmrs.InvalidValueError, match="seed: expected an int >= 0"):
        camera.random_rays(torch.eye(4)[None], k, n=10, seed=-1)
    with pytest.raises(pmrs.InvalidValueError, match="seed"):
        sampling.stratified(torch.zeros(4), torch.ones(4), 8, seed=-3)
    with pytest.raises(pmrs.InvalidValueError, match="downsample: expected an int >= 1"):
        data.load_scene("transforms", tmp_path, downsample=-2)
    with pytest.raises(pmrs.ArgumentTypeError, match="downsample: expected an int"):
        data.load_scene("transforms", tmp_path, downsample=2.5)
    with pytest.raises(pmrs.InvalidValueError, match="cache"):
        data.load_scene("transforms", tmp_path, cache=-1)


def test_nan_and_singular_inputs_are_named_errors():
    """Issue 16: NaN weights to importance, NaN rotations to matrix_to_quat and an all-zero c2w
    to image_rays used to pass silently (NaN outputs)."""
    import pmrs
    from pmrs import camera, sampling, se3

    k = camera.Intrinsics(10, 10, 5, 5, 8, 6)
    with pytest.raises(pmrs.InvalidValueError, match="c2w.*singular"):
        camera.image_rays(torch.zeros(1, 3, 4), k)
    rot = torch.eye(3)[None].clone()
    rot[0, 0, 0] = float("nan")
    with pytest.raises(pmrs.InvalidValueError, match="rot"):
        se3.matrix_to_quat(rot)
    t = torch.linspace(0, 1, 8).expand(2, 8).contiguous()
    w = torch.ones(2, 8)
    w[1, 3] = float("nan")
    with pytest.raises(pmrs.InvalidValueError, match="weights"):
        sampling.importance(t, w, 4)
    assert sampling.importance(t, torch.ones(2, 8), 4).shape == (2, 12)  # merged, sorted
