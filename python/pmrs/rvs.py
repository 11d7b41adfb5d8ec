"""Random view synthesis (RVS): seeded random perturbation of camera poses (``pm-render``'s ``rvs``).

DFNet and PoseMap render extra training views at poses drawn around the training cameras.
For a camera-to-world pose ``[R | t]`` (camera centre ``t``) and per-axis bounds, each pose gets

.. code-block:: text

    alpha ~ U(-rot_x, rot_x), beta ~ U(-rot_y, rot_y), gamma ~ U(-rot_z, rot_z)   (degrees)
    delta_i ~ U(-trans_i, trans_i)                                              (metres)
    R_delta = Rz(gamma) @ Ry(beta) @ Rx(alpha)
    R' = R @ R_delta        rotation about the camera's own centre and x, y, z axes
    t' = t + delta          translation along the WORLD axes
    t' = clamp(t', box_min - margin_m, box_max + margin_m)   (only with clamp_positions)

A pure rotation perturbation leaves the camera centre unchanged. The paper uses 0.2 m / 10 deg
indoors (7-Scenes) and 3 m / 7.5 deg outdoors (Cambridge Landmarks).

Randomness: one ChaCha8 generator seeded with ``seed``; per pose, in order, six uniform draws
(alpha, beta, gamma, delta_x, delta_y, delta_z). The same seed gives the same output on every
platform and device, and the first ``n`` poses are perturbed the same whatever the batch size.
"""

from __future__ import annotations

from typing import Sequence, Union

import torch

from ._core import rvs_perturb_poses as _perturb_poses

__all__ = ["INDOOR", "OUTDOOR", "Bound", "perturb_poses"]

Bound = Union[float, Sequence[float]]
"""One bound for all three axes, or three per-axis bounds ``(x, y, z)``."""

INDOOR: tuple[float, float] = (0.2, 10.0)
"""The paper's indoor ``(trans_m, rot_deg)`` bounds."""
OUTDOOR: tuple[float, float] = (3.0, 7.5)
"""The paper's outdoor ``(trans_m, rot_deg)`` bounds."""


def perturb_poses(
    c2w: torch.Tensor,
    trans_m: Bound,
    rot_deg: Bound,
    seed: int,
    clamp_positions: torch.Tensor | None = None,
    margin_m: float = 0.0,
) -> torch.Tensor:
    """Randomly perturb camera poses (see the module documentation for the exact convention).

    Args:
        c2w: camera-to-world poses ``[B, 3, 4]`` or ``[B, 4, 4]``, any floating dtype, cpu or
            cuda. A 4x4 last row is copied through.
        trans_m: translation bound(s) in metres along the world axes (``>= 0``).
        rot_deg: rotation bound(s) in degrees about the camera's x, y, z axes (in ``[0, 180]``).
        seed: seed in ``[0, 2**64)``.
        clamp_positions: optional training positions ``[N, 3]`` or poses (any layout of
            :func:`pmrs.metrics.pose_errors`); the perturbed camera centres are clamped into
            their axis-aligned bounding box grown by ``margin_m``.
        margin_m: margin of the clamp box in metres (``>= 0``).

    Returns:
        The perturbed poses, same shape, dtype and device as ``c2w`` (float64 input is computed
        in float64, other dtypes in float32). Differentiable with respect to ``c2w``.

    Raises:
        pmrs.ShapeError, pmrs.DTypeError, pmrs.InvalidValueError, pmrs.ArgumentTypeError: the
        message starts with the argument name (e.g. ``rot_deg: expected bounds in [0, 180],
        got -1 for axis x``).
    """
    return _perturb_poses(c2w, trans_m, rot_deg, seed, clamp_positions, margin_m)
