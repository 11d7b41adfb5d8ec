"""pmrs.se3 against hand-written PyTorch/NumPy references, gradcheck, and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import pmrs
import pmrs.se3 as se3

F64 = torch.float64


# ----------------------------------------------------------------------------- references


def ref_quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Textbook unit-quaternion (wxyz) rotation matrix."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def ref_hat(v: torch.Tensor) -> torch.Tensor:
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack(
        [torch.stack([o, -z, y], -1), torch.stack([z, o, -x], -1), torch.stack([-y, x, o], -1)],
        -2,
    )


def ref_so3_exp(v: torch.Tensor) -> torch.Tensor:
    """Matrix exponential of the skew matrix: independent of any closed form."""
    return torch.linalg.matrix_exp(ref_hat(v))


def ref_se3_exp(twist: torch.Tensor) -> torch.Tensor:
    xi = torch.zeros(twist.shape[0], 4, 4, dtype=twist.dtype)
    xi[:, :3, :3] = ref_hat(twist[:, 3:])
    xi[:, :3, 3] = twist[:, :3]
    return torch.linalg.matrix_exp(xi)


def ref_project(m: torch.Tensor) -> torch.Tensor:
    """Nearest rotation with NumPy's SVD and the determinant fix."""
    out = []
    for a in m.detach().cpu().numpy():
        u, _, vt = np.linalg.svd(a)
        if np.linalg.det(u @ vt) < 0:
            u[:, -1] *= -1
        out.append(u @ vt)
    return torch.from_numpy(np.stack(out)).to(m.dtype)


def ref_slerp(qa: torch.Tensor, qb: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Classic quaternion slerp along the short arc."""
    qa = qa / qa.norm(dim=-1, keepdim=True)
    qb = qb / qb.norm(dim=-1, keepdim=True)
    dot = (qa * qb).sum(-1, keepdim=True)
    qb = torch.where(dot < 0, -qb, qb)
    dot = dot.abs().clamp(max=1.0)
    theta = torch.acos(dot)
    s = s.reshape(-1, 1)
    return (torch.sin((1 - s) * theta) * qa + torch.sin(s * theta) * qb) / torch.sin(theta)


def to44(p: torch.Tensor) -> torch.Tensor:
    if p.shape[-2] == 4:
        return p
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=p.dtype).expand(p.shape[0], 1, 4)
    return torch.cat([p, bottom], dim=1)


def random_quats(n: int, dtype=F64) -> torch.Tensor:
    return torch.randn(n, 4, dtype=dtype)


def random_rotvecs(n: int, max_angle: float = math.pi - 1e-3, dtype=F64) -> torch.Tensor:
    axis = torch.nn.functional.normalize(torch.randn(n, 3, dtype=dtype), dim=-1)
    angle = torch.rand(n, 1, dtype=dtype) * max_angle
    angle[: n // 4] *= 1e-7  # a quarter of tiny angles
    return axis * angle


def random_poses(n: int, layout: int = 4, dtype=F64) -> torch.Tensor:
    r = ref_quat_to_matrix(random_quats(n, dtype))
    t = torch.randn(n, 3, 1, dtype=dtype) * 3.0
    return to44(torch.cat([r, t], dim=2))[:, :layout]


def close(got, want, atol=1e-10):
    torch.testing.assert_close(got, want, rtol=0.0, atol=atol)


# ----------------------------------------------------------------------------- values


def test_quat_to_matrix_matches_reference_and_normalises():
    q = random_quats(64)
    got = se3.quat_to_matrix(q)
    assert got.shape == (64, 3, 3) and got.dtype == F64
    close(got, ref_quat_to_matrix(q), 1e-12)
    close(se3.quat_to_matrix(-3.0 * q), got, 1e-12)
    # 90 degrees about z maps x onto y.
    h = math.pi / 4
    r = se3.quat_to_matrix(torch.tensor([[math.cos(h), 0.0, 0.0, math.sin(h)]], dtype=F64))
    close(r[0], torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=F64),
          1e-15)


def test_matrix_to_quat_round_trip_and_sign():
    q = random_quats(64)
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[:, :1] < 0, -q, q)
    # Edge cases: identity, half turns about the axes and a diagonal, near half turns.
    edges = torch.tensor(
        [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0.6, 0, 0.8],
         [1e-9, 0.6, 0.8, 0], [1 - 1e-12, 1e-6, 0, 0]],
        dtype=F64,
    )
    edges = edges / edges.norm(dim=-1, keepdim=True)
    q = torch.cat([q, edges])
    rot = ref_quat_to_matrix(q)
    got = se3.matrix_to_quat(rot)
    assert got.shape == q.shape
    assert (got[:, 0] >= 0).all()
    close(got.norm(dim=-1), torch.ones(len(q), dtype=F64), 1e-14)
    # Equal to the source quaternion up to the sign (only ambiguous where w = 0).
    err = torch.minimum((got - q).abs().amax(-1), (got + q).abs().amax(-1))
    assert err.max() < 1e-12
    close(ref_quat_to_matrix(got), rot, 1e-12)


def test_axis_angle_to_matrix_matches_matrix_exp():
    v = random_rotvecs(64, max_angle=3.0 * math.pi)
    v = torch.cat([v, torch.zeros(1, 3, dtype=F64)])
    got = se3.axis_angle_to_matrix(v)
    close(got, ref_so3_exp(v), 1e-12)
    eye = torch.eye(3, dtype=F64).expand_as(got)
    close(got.transpose(1, 2) @ got, eye, 1e-12)


def test_matrix_to_axis_angle_inverts_exp_including_near_pi():
    v = random_rotvecs(64)
    axis = torch.nn.functional.normalize(torch.randn(8, 3, dtype=F64), dim=-1)
    near_pi = axis * (math.pi - 1e-7)
    v = torch.cat([v, near_pi, torch.zeros(1, 3, dtype=F64)])
    got = se3.matrix_to_axis_angle(ref_so3_exp(v))
    close(got, v, 1e-9)
    # Exactly pi: either sign, the same rotation.
    pi_v = axis * math.pi
    got = se3.matrix_to_axis_angle(ref_so3_exp(pi_v))
    close(got.norm(dim=-1), torch.full((8,), math.pi, dtype=F64), 1e-9)
    close(ref_so3_exp(got), ref_so3_exp(pi_v), 1e-12)


def test_inverse_and_compose_match_matrix_algebra():
    a, b = random_poses(32), random_poses(32)
    close(se3.se3_inverse(a), torch.linalg.inv(a), 1e-12)
    close(se3.se3_inverse(a[:, :3]), torch.linalg.inv(a)[:, :3], 1e-12)
    close(se3.se3_compose(a, b), a @ b, 1e-12)
    close(se3.se3_compose(a[:, :3], b[:, :3]), (a @ b)[:, :3], 1e-12)
    close(se3.se3_compose(a, se3.se3_inverse(a)), torch.eye(4, dtype=F64).expand(32, 4, 4), 1e-12)
    # A batch of one broadcasts on either side.
    close(se3.se3_compose(a[:1], b), a[:1] @ b, 1e-12)
    close(se3.se3_compose(a, b[:1]), a @ b[:1], 1e-12)


def test_project_to_so3():
    r = ref_quat_to_matrix(random_quats(32))
    close(se3.project_to_so3(r), r, 1e-12)
    noisy = r + 0.2 * torch.randn(32, 3, 3, dtype=F64)
    got = se3.project_to_so3(noisy)
    close(got, ref_project(noisy), 1e-10)
    close(torch.linalg.det(got), torch.ones(32, dtype=F64), 1e-12)
    # Reflections become proper rotations too.
    got = se3.project_to_so3(-noisy)
    close(got, ref_project(-noisy), 1e-10)
    close(torch.linalg.det(got), torch.ones(32, dtype=F64), 1e-12)


def test_pose12_to_matrix_is_row_major():
    flat = torch.arange(24, dtype=F64).reshape(2, 12)
    got = se3.pose12_to_matrix(flat)
    close(got, flat.reshape(2, 3, 4), 0.0)
    assert got[0, 0, 3] == 3.0 and got[0, 1, 0] == 4.0


def test_se3_exp_matches_matrix_exp_and_log_inverts_it():
    omega = random_rotvecs(48)
    twist = torch.cat([torch.randn(48, 3, dtype=F64) * 2.0, omega], dim=1)
    twist = torch.cat([twist, torch.tensor([[1.0, 2.0, 3.0, 0.0, 0.0, 0.0]], dtype=F64)])
    got = se3.se3_exp(twist)
    assert got.shape == (49, 4, 4)
    close(got, ref_se3_exp(twist), 1e-11)
    close(se3.se3_log(got), twist, 1e-8)
    close(se3.se3_log(got[:, :3]), twist, 1e-8)
    # Closed form: pi/2 about z with rho = x gives t = (2/pi, 2/pi, 0).
    t = se3.se3_exp(torch.tensor([[1.0, 0, 0, 0, 0, math.pi / 2]], dtype=F64))[0, :3, 3]
    close(t, torch.tensor([2 / math.pi, 2 / math.pi, 0.0], dtype=F64), 1e-15)


def test_se3_exp_of_log_is_identity():
    p = random_poses(64)
    close(se3.se3_exp(se3.se3_log(p)), p, 1e-10)


def test_interpolate_matches_quaternion_slerp():
    qa, qb = random_quats(32), random_quats(32)
    ta, tb = torch.randn(32, 3, 1, dtype=F64), torch.randn(32, 3, 1, dtype=F64)
    a = torch.cat([ref_quat_to_matrix(qa), ta], dim=2)
    b = torch.cat([ref_quat_to_matrix(qb), tb], dim=2)
    s = torch.rand(32, dtype=F64)
    got = se3.interpolate(a, b, s)
    close(got[:, :, :3], ref_quat_to_matrix(ref_slerp(qa, qb, s)), 1e-10)
    close(got[:, :, 3:], (1 - s)[:, None, None] * ta + s[:, None, None] * tb, 1e-12)
    close(se3.interpolate(a, b, 0.0), a, 1e-12)
    close(se3.interpolate(a, b, 1.0), b, 1e-10)
    half = se3.interpolate(to44(a), to44(b), torch.tensor(0.5, dtype=F64))
    assert half.shape == (32, 4, 4)
    close(half[:, :3], se3.interpolate(a, b, 0.5), 1e-14)


def test_float32_and_autograd_graph():
    v = random_rotvecs(16, dtype=torch.float32).requires_grad_()
    r = se3.axis_angle_to_matrix(v)
    assert r.dtype == torch.float32 and r.grad_fn is not None
    close(r, ref_so3_exp(v.detach()), 1e-6)
    r.sum().backward()
    assert torch.isfinite(v.grad).all()
    p = random_poses(16, dtype=torch.float32)
    close(se3.se3_exp(se3.se3_log(p)), p, 1e-4)
    q = se3.matrix_to_quat(r.detach())
    close(se3.quat_to_matrix(q), r.detach(), 1e-6)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    p = random_poses(64)
    m = p[:, :3, :3] + 0.1 * torch.randn(64, 3, 3, dtype=F64)
    for fn, x in [(se3.se3_log, p), (se3.se3_inverse, p), (se3.project_to_so3, m),
                  (se3.matrix_to_quat, p[:, :3, :3])]:
        got = fn(x.cuda())
        assert got.is_cuda
        close(got.cpu(), fn(x), 1e-9)
    close(se3.se3_compose(p.cuda(), p.cuda()).cpu(), p @ p, 1e-12)


# ----------------------------------------------------------------------------- gradients


def gradcheck(fn, *inputs):
    return torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-7, rtol=1e-5)


def test_gradcheck_quat_to_matrix():
    assert gradcheck(se3.quat_to_matrix, random_quats(4).requires_grad_())


@pytest.mark.parametrize("scale", [0.0, 1e-8, 1e-3, 0.0316, 0.5, 3.0])
def test_gradcheck_axis_angle_to_matrix(scale):
    axis = torch.nn.functional.normalize(torch.randn(3, 3, dtype=F64), dim=-1)
    v = (axis * scale).requires_grad_()
    assert gradcheck(se3.axis_angle_to_matrix, v)


def test_gradient_of_axis_angle_at_zero_is_the_generator():
    v = torch.zeros(1, 3, dtype=F64, requires_grad=True)
    (jac,) = torch.autograd.functional.jacobian(se3.axis_angle_to_matrix, (v,))
    # d exp(hat(v)) / dv_i at 0 is hat(e_i).
    want = ref_hat(torch.eye(3, dtype=F64)).permute(1, 2, 0)
    close(jac[0, :, :, 0, :], want, 1e-14)


def test_gradcheck_matrix_to_quat_and_axis_angle():
    rot = ref_so3_exp(random_rotvecs(4, max_angle=3.0)).requires_grad_()
    assert gradcheck(se3.matrix_to_quat, rot)
    assert gradcheck(se3.matrix_to_axis_angle, rot)
    near_identity = ref_so3_exp(1e-8 * torch.randn(2, 3, dtype=F64)).requires_grad_()
    assert gradcheck(se3.matrix_to_axis_angle, near_identity)


@pytest.mark.parametrize("layout", [3, 4])
def test_gradcheck_compose_and_inverse(layout):
    a = random_poses(3, layout).requires_grad_()
    b = random_poses(3, layout).requires_grad_()
    assert gradcheck(se3.se3_compose, a, b)
    assert gradcheck(se3.se3_inverse, a)


def test_gradcheck_project_to_so3():
    # Well conditioned: singular values 3, 2, 1 between random rotations.
    u = ref_quat_to_matrix(random_quats(3))
    v = ref_quat_to_matrix(random_quats(3))
    m = (u @ torch.diag(torch.tensor([3.0, 2.0, 1.0], dtype=F64)) @ v).requires_grad_()
    assert gradcheck(se3.project_to_so3, m)


def test_gradcheck_exp_log_interpolate():
    twist = torch.cat([torch.randn(3, 3, dtype=F64), random_rotvecs(3, 2.5)], 1)
    twist = torch.cat([twist, torch.zeros(1, 6, dtype=F64)]).requires_grad_()
    assert gradcheck(se3.se3_exp, twist)
    pose = random_poses(3, 3).requires_grad_()
    assert gradcheck(se3.se3_log, pose)
    a = random_poses(2, 3).requires_grad_()
    b = random_poses(2, 3).requires_grad_()
    s = torch.tensor([0.3, 0.7], dtype=F64, requires_grad=True)
    assert gradcheck(se3.interpolate, a, b, s)


# ----------------------------------------------------------------------------- bad input

R1 = torch.eye(3, dtype=F64)[None]
P34 = torch.eye(4, dtype=F64)[None, :3]
P44 = torch.eye(4, dtype=F64)[None]


@pytest.mark.parametrize(
    "fn, args, exc, arg, words",
    [
        (se3.quat_to_matrix, (torch.ones(2, 3, dtype=F64),), pmrs.ShapeError, "quat", "[B, 4]"),
        (se3.quat_to_matrix, (torch.ones(4, dtype=F64),), pmrs.ShapeError, "quat", "2-d"),
        (se3.quat_to_matrix, (torch.ones(0, 4, dtype=F64),), pmrs.ShapeError, "quat",
         "non-empty"),
        (se3.quat_to_matrix, (torch.zeros(2, 4, dtype=F64),), pmrs.InvalidValueError, "quat",
         "norm"),
        (se3.quat_to_matrix, (torch.full((1, 4), float("nan"), dtype=F64),),
         pmrs.InvalidValueError, "quat", "NaN"),
        (se3.quat_to_matrix, (torch.ones(1, 4, dtype=torch.int64),), pmrs.DTypeError, "quat",
         "torch.float32 or torch.float64"),
        (se3.quat_to_matrix, (torch.ones(1, 4, dtype=torch.float16),), pmrs.DTypeError, "quat",
         "torch.float16"),
        (se3.quat_to_matrix, ([1.0, 0.0, 0.0, 0.0],), pmrs.ArgumentTypeError, "quat",
         "torch.Tensor"),
        (se3.matrix_to_quat, (torch.ones(2, 3, 4, dtype=F64),), pmrs.ShapeError, "rot",
         "[B, 3, 3]"),
        (se3.matrix_to_axis_angle, (torch.ones(9, dtype=F64),), pmrs.ShapeError, "rot", "3-d"),
        (se3.axis_angle_to_matrix, (torch.ones(2, 4, dtype=F64),), pmrs.ShapeError,
         "axis_angle", "[B, 3]"),
        (se3.se3_inverse, (R1,), pmrs.ShapeError, "pose", "[B, 3, 4] or [B, 4, 4]"),
        (se3.se3_log, (torch.ones(2, 12, dtype=F64),), pmrs.ShapeError, "pose", "3-d"),
        (se3.se3_exp, (torch.ones(2, 3, dtype=F64),), pmrs.ShapeError, "twist", "[B, 6]"),
        (se3.se3_compose, (R1, P34), pmrs.ShapeError, "a", "[B, 3, 4]"),
        (se3.se3_compose, (P34, P44), pmrs.ShapeError, "b", "layout of a"),
        (se3.se3_compose, (P34.repeat(2, 1, 1), P34.repeat(3, 1, 1)), pmrs.ShapeError, "b",
         "B = 2"),
        (se3.se3_compose, (P34, P34.float()), pmrs.DTypeError, "b", "torch.float64"),
        (se3.se3_compose, (P34, P34.to("meta")), pmrs.DeviceError, "b", "cpu or cuda"),
        (se3.project_to_so3, (P34,), pmrs.ShapeError, "m", "[B, 3, 3]"),
        (se3.project_to_so3, (torch.full((1, 3, 3), float("inf"), dtype=F64),),
         pmrs.InvalidValueError, "m", "NaN or inf"),
        (se3.pose12_to_matrix, (torch.ones(2, 3, 4, dtype=F64),), pmrs.ShapeError, "pose12",
         "[B, 12]"),
        (se3.interpolate, (P34, P34, 1.5), pmrs.InvalidValueError, "s", "<= 1"),
        (se3.interpolate, (P34, P34, -0.5), pmrs.InvalidValueError, "s", ">= 0"),
        (se3.interpolate, (P34, P34, float("nan")), pmrs.InvalidValueError, "s", "NaN"),
        (se3.interpolate, (P34, P34, torch.tensor(0.5)), pmrs.DTypeError, "s", "torch.float64"),
        (se3.interpolate, (P34, P34, torch.ones(3, dtype=F64)), pmrs.ShapeError, "s", "scalar"),
        (se3.interpolate, (P34, P34, "half"), pmrs.ArgumentTypeError, "s", "torch.Tensor"),
    ],
)
def test_bad_input_names_the_argument(fn, args, exc, arg, words):
    with pytest.raises(exc) as info:
        fn(*args)
    msg = str(info.value)
    assert msg.startswith(f"{arg}: "), msg
    assert words in msg, msg
    assert isinstance(info.value, pmrs.PmError)


def test_public_names():
    assert set(se3.__all__) <= set(dir(se3))
    for name in se3.__all__:
        assert getattr(se3, name).__doc__, name
