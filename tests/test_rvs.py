"""pmrs.rvs.perturb_poses: the documented convention checked with plain PyTorch, bounds,
determinism, clamping, dtypes and bad input."""

from __future__ import annotations

import math

import pytest
import torch

import pmrs
from pmrs import rvs

F64 = torch.float64


def skew(v: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack(
        [torch.stack([z, -w, y], -1), torch.stack([w, z, -x], -1), torch.stack([-y, x, z], -1)],
        -2,
    )


def random_poses(b: int, seed: int = 0, four_by_four: bool = False) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    r = torch.linalg.matrix_exp(skew(torch.randn(b, 3, dtype=F64, generator=gen)))
    t = torch.randn(b, 3, 1, dtype=F64, generator=gen) * 4.0
    pose = torch.cat([r, t], dim=2)
    if four_by_four:
        bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64).expand(b, 1, 4)
        pose = torch.cat([pose, bottom], dim=1)
    return pose


def rot_x(a):
    c, s, o, z = torch.cos(a), torch.sin(a), torch.ones_like(a), torch.zeros_like(a)
    return torch.stack([o, z, z, z, c, -s, z, s, c], -1).reshape(*a.shape, 3, 3)


def rot_y(a):
    c, s, o, z = torch.cos(a), torch.sin(a), torch.ones_like(a), torch.zeros_like(a)
    return torch.stack([c, z, s, z, o, z, -s, z, c], -1).reshape(*a.shape, 3, 3)


def rot_z(a):
    c, s, o, z = torch.cos(a), torch.sin(a), torch.ones_like(a), torch.zeros_like(a)
    return torch.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(*a.shape, 3, 3)


def decompose(before: torch.Tensor, after: torch.Tensor):
    """Recover (alpha, beta, gamma) of R_delta = R^T R' = Rz(gamma) Ry(beta) Rx(alpha) and the
    world translation delta, independently of pmrs."""
    rd = before[:, :3, :3].transpose(1, 2) @ after[:, :3, :3]
    beta = -torch.asin(rd[:, 2, 0].clamp(-1.0, 1.0))
    alpha = torch.atan2(rd[:, 2, 1], rd[:, 2, 2])
    gamma = torch.atan2(rd[:, 1, 0], rd[:, 0, 0])
    delta = after[:, :3, 3] - before[:, :3, 3]
    return rd, torch.stack([alpha, beta, gamma], -1), delta


def test_convention_matches_a_plain_torch_reconstruction():
    c2w = random_poses(500, seed=1)
    trans = (0.2, 0.0, 3.0)
    rot = (10.0, 2.5, 30.0)
    out = rvs.perturb_poses(c2w, trans, rot, seed=7)
    rd, angles, delta = decompose(c2w, out)
    # R_delta is exactly Rz(gamma) Ry(beta) Rx(alpha) of the recovered angles.
    rebuilt = rot_z(angles[:, 2]) @ rot_y(angles[:, 1]) @ rot_x(angles[:, 0])
    torch.testing.assert_close(rd, rebuilt, rtol=0, atol=1e-12)
    # Every sample lies within its per-axis bound, and the bounds are used (not all tiny).
    bound_rad = torch.deg2rad(torch.tensor(rot, dtype=F64))
    assert torch.all(angles.abs() <= bound_rad + 1e-12)
    assert torch.all(angles.abs().amax(0) > 0.9 * bound_rad)
    bound_t = torch.tensor(trans, dtype=F64)
    assert torch.all(delta.abs() <= bound_t + 1e-12)
    assert torch.all(delta[:, 1] == 0.0)
    assert delta[:, 2].abs().max() > 2.7
    # Roughly uniform: the mean of U(-b, b) is ~0, its variance b^2 / 3.
    assert abs(delta[:, 2].mean().item()) < 0.3
    assert delta[:, 2].var().item() == pytest.approx(9.0 / 3.0, rel=0.2)


def test_pure_rotation_keeps_the_camera_centre_and_stays_a_rotation():
    c2w = random_poses(64, seed=2)
    out = rvs.perturb_poses(c2w, 0.0, 10.0, seed=3)
    assert torch.equal(out[:, :, 3], c2w[:, :, 3])
    r = out[:, :, :3]
    eye = torch.eye(3, dtype=F64).expand(64, 3, 3)
    torch.testing.assert_close(r.transpose(1, 2) @ r, eye, rtol=0, atol=1e-12)
    assert torch.all(torch.det(r) > 0)
    # Angle of each perturbation: at most the sum of the per-axis angles (3 x 10 deg).
    rd, angles, _ = decompose(c2w, out)
    cos = ((rd.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)
    angle = torch.acos(cos)
    assert torch.all(angle <= angles.abs().sum(-1) + 1e-9)
    assert torch.all(angle > 0)


def test_rotation_about_camera_x_keeps_the_camera_x_axis():
    c2w = random_poses(16, seed=4)
    out = rvs.perturb_poses(c2w, 0.0, [45.0, 0.0, 0.0], seed=5)
    torch.testing.assert_close(out[:, :, 0], c2w[:, :, 0], rtol=0, atol=1e-12)
    assert (out[:, :, 1] - c2w[:, :, 1]).abs().max() > 1e-3


def test_same_seed_same_output_and_prefix_property():
    c2w = random_poses(32, seed=6)
    a = rvs.perturb_poses(c2w, *rvs.INDOOR, seed=11)
    b = rvs.perturb_poses(c2w, *rvs.INDOOR, seed=11)
    assert torch.equal(a, b)
    c = rvs.perturb_poses(c2w, *rvs.INDOOR, seed=12)
    assert not torch.equal(a, c)
    short = rvs.perturb_poses(c2w[:5], *rvs.INDOOR, seed=11)
    assert torch.equal(a[:5], short)
    # The global torch RNG is neither used nor disturbed.
    state = torch.get_rng_state()
    rvs.perturb_poses(c2w, *rvs.OUTDOOR, seed=2**64 - 1)
    assert torch.equal(state, torch.get_rng_state())


def test_shape_dtype_device_are_kept():
    c2w44 = random_poses(8, seed=7, four_by_four=True)
    out = rvs.perturb_poses(c2w44, 0.5, 5.0, seed=1)
    assert out.shape == (8, 4, 4) and out.dtype == F64
    assert torch.equal(out[:, 3], c2w44[:, 3])
    torch.testing.assert_close(out[:, :3], rvs.perturb_poses(c2w44[:, :3], 0.5, 5.0, seed=1))
    for dtype, atol in [(torch.float32, 1e-5), (torch.bfloat16, 0.1), (torch.float16, 1e-2)]:
        low = rvs.perturb_poses(c2w44[:, :3].to(dtype), 0.5, 5.0, seed=1)
        assert low.dtype == dtype and low.shape == (8, 3, 4)
        torch.testing.assert_close(low.to(F64), out[:, :3], rtol=0, atol=atol)


def test_differentiable_with_respect_to_c2w():
    c2w = random_poses(4, seed=8).requires_grad_()
    out = rvs.perturb_poses(c2w, 0.1, 5.0, seed=0)
    assert out.grad_fn is not None
    out.sum().backward()
    assert c2w.grad is not None and torch.isfinite(c2w.grad).all()
    # The translation column passes through with gradient 1.
    torch.testing.assert_close(c2w.grad[:, :, 3], torch.ones(4, 3, dtype=F64))


def test_clamp_keeps_positions_in_the_box():
    train = random_poses(50, seed=9)
    c2w = train[:20]
    margin = 0.5
    out = rvs.perturb_poses(c2w, 20.0, 5.0, seed=4, clamp_positions=train, margin_m=margin)
    lo = train[:, :, 3].amin(0) - margin
    hi = train[:, :, 3].amax(0) + margin
    pos = out[:, :, 3]
    assert torch.all(pos >= lo) and torch.all(pos <= hi)
    free = rvs.perturb_poses(c2w, 20.0, 5.0, seed=4)
    torch.testing.assert_close(pos, free[:, :, 3].clamp(lo, hi), rtol=0, atol=1e-12)
    assert not torch.equal(pos, free[:, :, 3])  # some were clamped
    # Rotations are unaffected by the clamp; positions [N, 3] work as well as poses.
    assert torch.equal(out[:, :, :3], free[:, :, :3])
    out2 = rvs.perturb_poses(c2w, 20.0, 5.0, seed=4, clamp_positions=train[:, :, 3],
                             margin_m=margin)
    assert torch.equal(out, out2)


@pytest.mark.parametrize(
    "kwargs, exc, arg",
    [
        ({"trans_m": -0.1}, pmrs.InvalidValueError, "trans_m"),
        ({"trans_m": float("nan")}, pmrs.InvalidValueError, "trans_m"),
        ({"trans_m": (0.1, 0.2)}, pmrs.InvalidValueError, "trans_m"),
        ({"trans_m": "far"}, pmrs.ArgumentTypeError, "trans_m"),
        ({"rot_deg": [1.0, -1.0, 1.0]}, pmrs.InvalidValueError, "rot_deg"),
        ({"rot_deg": 200.0}, pmrs.InvalidValueError, "rot_deg"),
        ({"rot_deg": float("inf")}, pmrs.InvalidValueError, "rot_deg"),
        ({"seed": -1}, pmrs.InvalidValueError, "seed"),
        ({"seed": 2**64}, pmrs.InvalidValueError, "seed"),
        ({"seed": 1.5}, pmrs.ArgumentTypeError, "seed"),
        ({"c2w": torch.ones(2, 3, 3, dtype=F64)}, pmrs.ShapeError, "c2w"),
        ({"c2w": torch.ones(2, 12, dtype=F64)}, pmrs.ShapeError, "c2w"),
        ({"c2w": torch.ones(0, 3, 4, dtype=F64)}, pmrs.ShapeError, "c2w"),
        ({"c2w": torch.ones(2, 3, 4, dtype=torch.int64)}, pmrs.DTypeError, "c2w"),
        ({"c2w": torch.full((2, 3, 4), float("nan"), dtype=F64)}, pmrs.InvalidValueError, "c2w"),
        ({"c2w": [[1.0]]}, pmrs.ArgumentTypeError, "c2w"),
        ({"clamp_positions": torch.ones(4, 2, dtype=F64)}, pmrs.ShapeError, "clamp_positions"),
        ({"clamp_positions": torch.ones(0, 3, dtype=F64)}, pmrs.ShapeError, "clamp_positions"),
        ({"clamp_positions": torch.ones(4, 3, dtype=F64), "margin_m": -1.0},
         pmrs.InvalidValueError, "margin_m"),
        ({"clamp_positions": torch.ones(4, 3, dtype=F64), "margin_m": "1"},
         pmrs.ArgumentTypeError, "margin_m"),
    ],
)
def test_bad_input_names_the_argument(kwargs, exc, arg):
    args = {"c2w": random_poses(2), "trans_m": 0.2, "rot_deg": 10.0, "seed": 0}
    args.update(kwargs)
    with pytest.raises(exc) as info:
        rvs.perturb_poses(**args)
    msg = str(info.value)
    assert msg.startswith(f"{arg}:"), msg
    assert isinstance(info.value, pmrs.PmError)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu():
    c2w = random_poses(64, seed=10)
    cpu = rvs.perturb_poses(c2w, 0.2, 10.0, seed=3)
    gpu = rvs.perturb_poses(c2w.cuda(), 0.2, 10.0, seed=3)
    assert gpu.device.type == "cuda"
    torch.testing.assert_close(gpu.cpu(), cpu, rtol=0, atol=1e-12)
    assert math.isfinite(gpu.abs().max().item())
