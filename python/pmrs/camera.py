"""Pinhole cameras and rays (``pm-render``'s ``camera`` module).

Conventions (see the crate docs for details):

* Pixel ``(row i, column j)`` has its centre at continuous coordinates ``(u, v) = (j + 0.5,
  i + 0.5)``; the principal point ``(cx, cy)`` is in the same coordinates.
* Camera frames are **OpenGL** (x right, y up, looking along -z); the ray through ``(u, v)``
  is ``d_cam = ((u - cx) / fx, -(v - cy) / fy, -1)``. OpenCV/COLMAP frames (y down, looking
  along +z) differ by flipping the camera's y and z axes: :func:`opengl_to_opencv`.
* Poses are camera-to-world ``c2w`` ``[B, 3, 4]`` or ``[B, 4, 4]``. Ray generation is
  differentiable with respect to ``c2w``.
* The PoseMap grid has ``floor(H/16) x floor(W/16)`` rays through the centres of the 16x16
  pixel blocks, i.e. the image rays of ``intrinsics.scaled(16)``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from . import _core
from ._core import Intrinsics
from .errors import check_int

__all__ = ["Intrinsics", "Rays", "image_rays", "posemap_rays", "random_rays", "opengl_to_opencv"]


class Rays(NamedTuple):
    """World-space rays."""

    origins: torch.Tensor
    """Camera centres, ``[..., 3]``."""
    directions: torch.Tensor
    """Unit directions, ``[..., 3]`` (``t`` along them is Euclidean distance)."""
    directions_raw: torch.Tensor
    """``R d_cam``, unit depth along the optical axis, ``[..., 3]``."""


def image_rays(c2w: torch.Tensor, intrinsics: Intrinsics) -> Rays:
    """Rays through every pixel centre: ``[B, H, W, 3]`` each."""
    return Rays(*_core.rays_image(c2w, intrinsics))


def posemap_rays(c2w: torch.Tensor, intrinsics: Intrinsics, stride: int = 16) -> Rays:
    """Rays of the PoseMap grid: ``[B, floor(H/stride), floor(W/stride), 3]`` each."""
    return Rays(*_core.rays_posemap(c2w, intrinsics, stride))


def random_rays(
    c2w: torch.Tensor, intrinsics: Intrinsics, n: int, seed: int
) -> tuple[Rays, torch.Tensor]:
    """``n`` rays through pixels drawn uniformly over all ``B`` images (seeded).

    Returns the rays (``[n, 3]`` each) and int64 indices ``[n, 3]`` = (image, row, column).
    """
    check_int("n", n, 1)
    check_int("seed", seed, 0)
    o, d, raw, idx = _core.rays_random(c2w, intrinsics, n, seed)
    return Rays(o, d, raw), idx


def opengl_to_opencv(c2w: torch.Tensor) -> torch.Tensor:
    """Convert ``c2w`` between OpenGL and OpenCV camera axes (its own inverse)."""
    return _core.opengl_to_opencv(c2w)
