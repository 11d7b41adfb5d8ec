"""SO(3) and SE(3) on batches of tensors (``pm-render``'s ``se3`` module).

Every function takes and returns ``torch.Tensor`` batches, runs on any device (cpu or cuda) in
``torch.float32`` or ``torch.float64``, keeps the autograd graph (the work is done by libtorch
ops in Rust, with the GIL released) and raises :class:`pmrs.PmError` subclasses whose message
starts with the argument name, e.g. ``quat: expected shape [B, 4], got shape [8, 3]``.

Conventions:

- poses are camera-to-world (``c2w``) unless named ``w2c``; a batch of poses is ``[B, 3, 4]``
  (``[R | t]``) or ``[B, 4, 4]`` (homogeneous, bottom row ``[0, 0, 0, 1]``);
- quaternions are **wxyz** (scalar first); unit quaternions come back with ``w >= 0``;
- angles are in radians; a rotation vector (axis-angle) is ``angle * axis``;
- a twist is ``[rho, omega]`` (translational part first, then the rotation vector), and
  ``se3_exp(twist) = [exp(omega) | V rho]`` with ``V`` the left Jacobian of SO(3).

Small angles are handled with Taylor branches, so values and gradients are finite and exact
at the identity; the logarithms go through the quaternion and stay accurate near ``pi``.
"""

from __future__ import annotations

from typing import Union, cast

import torch

from . import _core

__all__ = [
    "quat_to_matrix",
    "matrix_to_quat",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "se3_inverse",
    "se3_compose",
    "project_to_so3",
    "pose12_to_matrix",
    "se3_exp",
    "se3_log",
    "interpolate",
]


def quat_to_matrix(quat: torch.Tensor) -> torch.Tensor:
    """Rotation matrices of quaternions.

    Args:
        quat: ``[B, 4]`` quaternions in **wxyz** order. They are normalised first, so any
            non-zero scale is accepted (``q`` and ``-q`` give the same rotation).

    Returns:
        ``[B, 3, 3]`` rotation matrices (same dtype and device).

    Raises:
        pmrs.ShapeError, pmrs.DTypeError: ``quat`` is not a non-empty ``[B, 4]`` float32/64
            tensor.
        pmrs.InvalidValueError: ``quat`` holds NaN/inf or a quaternion of norm below 1e-12.
    """
    return _core.se3_quat_to_matrix(quat)


def matrix_to_quat(rot: torch.Tensor) -> torch.Tensor:
    """Unit quaternions of rotation matrices.

    Args:
        rot: ``[B, 3, 3]`` rotation matrices. They are assumed to be rotations; make arbitrary
            matrices (e.g. regressed ones) rotations with :func:`project_to_so3` first.

    Returns:
        ``[B, 4]`` unit quaternions, **wxyz**, with ``w >= 0`` (for half turns, where ``w = 0``,
        either of the two opposite quaternions may come back). Robust everywhere (per element
        the branch of Shepperd's method with the largest denominator) and differentiable.

    Raises:
        pmrs.ShapeError, pmrs.DTypeError: ``rot`` is not a non-empty ``[B, 3, 3]`` float32/64
            tensor.
    """
    return _core.se3_matrix_to_quat(rot)


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """SO(3) exponential: rotation matrices of rotation vectors (Rodrigues' formula).

    Args:
        axis_angle: ``[B, 3]`` rotation vectors ``angle * axis``, angle in radians.

    Returns:
        ``[B, 3, 3]`` rotation matrices. Values and gradients are exact and finite at (and
        near) the zero vector.

    Raises:
        pmrs.ShapeError, pmrs.DTypeError: ``axis_angle`` is not a non-empty ``[B, 3]``
            float32/64 tensor.
    """
    return _core.se3_axis_angle_to_matrix(axis_angle)


def matrix_to_axis_angle(rot: torch.Tensor) -> torch.Tensor:
    """SO(3) logarithm: rotation vectors of rotation matrices.

    Args:
        rot: ``[B, 3, 3]`` rotation matrices (assumed to be rotations, see
            :func:`project_to_so3`).

    Returns:
        ``[B, 3]`` rotation vectors with angle ``|v|`` in ``[0, pi]`` (at exactly ``pi`` either
        of the two opposite vectors may come back). Accurate near 0 and near ``pi``;
        differentiable except at ``pi``.

    Raises:
        pmrs.ShapeError, pmrs.DTypeError: ``rot`` is not a non-empty ``[B, 3, 3]`` float32/64
            tensor.
    """
    return _core.se3_matrix_to_axis_angle(rot)


def se3_inverse(pose: torch.Tensor) -> torch.Tensor:
    """Inverse poses: ``[R | t] -> [R^T | -R^T t]`` (``c2w`` to ``w2c`` and back).

    Args:
        pose: ``[B, 3, 4]`` or ``[B, 4, 4]`` poses (rotation block assumed to be a rotation;
            the bottom row of a 4x4 pose is taken to be ``[0, 0, 0, 1]``).

    Returns:
        The inverse poses, in the layout of ``pose``.

    Raises:
        pmrs.ShapeError, pmrs.DTypeError: ``pose`` is not a non-empty ``[B, 3, 4]`` or
            ``[B, 4, 4]`` float32/64 tensor.
    """
    return _core.se3_inverse(pose)


def se3_compose(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Composition ``a ∘ b`` (``b`` applied first): ``[R_a R_b | R_a t_b + t_a]``.

    For example ``se3_compose(c2w, cam_offset)`` moves a camera in its own frame, and
    ``se3_compose(se3_inverse(c2w_ref), c2w)`` is the pose relative to a reference camera.

    Args:
        a: ``[B, 3, 4]`` or ``[B, 4, 4]`` poses.
        b: poses in the same layout, dtype and device as ``a``; batch size equal to that of
            ``a``, or either batch size 1 (broadcast).

    Returns:
        The composed poses, in the layout of ``a``, with the larger batch size.

    Raises:
        pmrs.ShapeError, pmrs.DTypeError, pmrs.DeviceError: the message names ``a`` or ``b``.
    """
    return _core.se3_compose(a, b)


def project_to_so3(m: torch.Tensor) -> torch.Tensor:
    """Nearest rotations (Frobenius norm) of arbitrary 3x3 matrices, by SVD.

    With ``m = U S V^T`` the result is ``U diag(1, 1, det(U V^T)) V^T``: the determinant
    correction makes it a proper rotation (``det = +1``) even for reflections. This is how the
    ``[B, 3, 4]`` poses regressed by the APR are made rigid for evaluation.

    Args:
        m: ``[B, 3, 3]`` matrices (finite).

    Returns:
        ``[B, 3, 3]`` rotation matrices. Differentiable where the singular values of ``m`` are
        distinct (libtorch's SVD backward is undefined for repeated ones, e.g. at an exact
        rotation).

    Raises:
        pmrs.ShapeError, pmrs.DTypeError: ``m`` is not a non-empty ``[B, 3, 3]`` float32/64
            tensor.
        pmrs.InvalidValueError: ``m`` holds NaN or inf.
    """
    return _core.se3_project_to_so3(m)


def pose12_to_matrix(pose12: torch.Tensor) -> torch.Tensor:
    """Flat poses (as regressed by the APR) to ``[B, 3, 4]``.

    Args:
        pose12: ``[B, 12]``, row-major ``[R | t]``:
            ``[r00, r01, r02, t0, r10, r11, r12, t1, r20, r21, r22, t2]``.

    Returns:
        ``[B, 3, 4]`` (a view where possible). No projection onto rotations is made; see
        :func:`project_to_so3`.

    Raises:
        pmrs.ShapeError, pmrs.DTypeError: ``pose12`` is not a non-empty ``[B, 12]`` float32/64
            tensor.
    """
    return _core.se3_pose12_to_matrix(pose12)


def se3_exp(twist: torch.Tensor) -> torch.Tensor:
    """SE(3) exponential of twists.

    Args:
        twist: ``[B, 6]`` twists ``[rho, omega]`` (translational part first).

    Returns:
        ``[B, 4, 4]`` homogeneous poses ``[[exp(omega), V rho], [0, 0, 0, 1]]`` with
        ``V = I + (1 - cos t)/t^2 K + (t - sin t)/t^3 K^2`` (``K = hat(omega)``,
        ``t = |omega|``), the left Jacobian of SO(3). Exact and differentiable at
        ``omega = 0``.

    Raises:
        pmrs.ShapeError, pmrs.DTypeError: ``twist`` is not a non-empty ``[B, 6]`` float32/64
            tensor.
    """
    return _core.se3_exp(twist)


def se3_log(pose: torch.Tensor) -> torch.Tensor:
    """SE(3) logarithm of poses; the inverse of :func:`se3_exp`.

    Args:
        pose: ``[B, 3, 4]`` or ``[B, 4, 4]`` poses (rotation block assumed to be a rotation).

    Returns:
        ``[B, 6]`` twists ``[rho, omega]`` with ``|omega|`` in ``[0, pi]`` and
        ``rho = V^-1 t``.

    Raises:
        pmrs.ShapeError, pmrs.DTypeError: ``pose`` is not a non-empty ``[B, 3, 4]`` or
            ``[B, 4, 4]`` float32/64 tensor.
    """
    return _core.se3_log(pose)


_Fraction = Union[torch.Tensor, float]


def interpolate(a: torch.Tensor, b: torch.Tensor, s: _Fraction) -> torch.Tensor:
    """Interpolate between poses ``a`` (``s = 0``) and ``b`` (``s = 1``).

    The rotation follows the shortest geodesic, ``R_a exp(s log(R_a^T R_b))`` (slerp); the
    translation is linear, ``(1 - s) t_a + s t_b``.

    Args:
        a: ``[B, 3, 4]`` or ``[B, 4, 4]`` poses.
        b: poses in the layout, dtype and device of ``a`` (a batch of 1 broadcasts).
        s: a number, or a tensor of shape ``[]``, ``[1]`` or ``[B]`` (dtype and device of
            ``a``), each entry in ``[0, 1]``.

    Returns:
        The interpolated poses, in the layout of ``a``. Differentiable in ``a``, ``b`` and
        ``s`` (except where the relative rotation is a half turn).

    Raises:
        pmrs.ShapeError, pmrs.DTypeError, pmrs.DeviceError: the message names ``a``, ``b`` or
            ``s``.
        pmrs.InvalidValueError: ``s`` is outside ``[0, 1]`` or not finite.
    """
    if not isinstance(s, torch.Tensor) and isinstance(a, torch.Tensor):
        if isinstance(s, (int, float)) and not isinstance(s, bool):
            s = torch.tensor(float(s), dtype=a.dtype, device=a.device)
    # Anything else (e.g. a bool) goes to Rust as it is, which names it in its error.
    return _core.se3_interpolate(a, b, cast(torch.Tensor, s))
