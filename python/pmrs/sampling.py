"""Sampling along rays (``pm-render``'s ``sampling`` module).

Distances ``t`` are measured along unit ray directions. Intervals follow NeRF-W: ``delta_i =
t_{i+1} - t_i`` and the last one is :data:`NERFW_LAST_DELTA` (100). Random draws are seeded on
the host (ChaCha8), so a seed gives the same samples on every machine and device.
"""

from __future__ import annotations

from typing import Sequence

import torch

from . import _core
from .errors import check_int

__all__ = [
    "NERFW_LAST_DELTA",
    "stratified",
    "deltas",
    "points",
    "sample_pdf",
    "importance",
    "near_far_aabb",
]

NERFW_LAST_DELTA: float = _core.NERFW_LAST_DELTA


def stratified(
    near: torch.Tensor, far: torch.Tensor, n: int, *, lindisp: bool = False, seed: int | None = None
) -> torch.Tensor:
    """``n`` samples per ray between ``near`` and ``far`` (``[R]`` each): ``t`` ``[R, n]``.

    Evenly spaced with both ends included (in inverse depth when ``lindisp``); with a ``seed``
    each sample is drawn uniformly within its stratum (between the neighbouring midpoints).
    """
    check_int("seed", seed, 0, optional=True)
    return _core.sample_stratified(near, far, n, lindisp=lindisp, seed=seed)


def deltas(t: torch.Tensor, last: float = NERFW_LAST_DELTA) -> torch.Tensor:
    """NeRF-W intervals of sorted distances ``t`` ``[R, N]``: ``t_{i+1} - t_i``, then ``last``."""
    return _core.sample_deltas(t, last)


def points(origins: torch.Tensor, directions: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Sample positions ``o + t d``: ``[R, N, 3]`` from rays ``[R, 3]`` and ``t`` ``[R, N]``."""
    return _core.sample_points(origins, directions, t)


def sample_pdf(
    bins: torch.Tensor, weights: torch.Tensor, n: int, *, seed: int | None = None
) -> torch.Tensor:
    """Inverse-CDF sampling from piecewise-constant ``weights`` ``[R, M]`` over bin edges
    ``bins`` ``[R, M + 1]``: ``[R, n]`` (unsorted, no gradient; evenly spaced quantiles when
    no seed is given)."""
    return _core.sample_pdf(bins, weights, n, seed=seed)


def importance(
    t_coarse: torch.Tensor, weights: torch.Tensor, n_fine: int, *, seed: int | None = None
) -> torch.Tensor:
    """NeRF's hierarchical step: ``n_fine`` samples from the coarse weights over the midpoints
    of ``t_coarse``, merged with it and sorted: ``[R, N + n_fine]`` (detached)."""
    return _core.sample_importance(t_coarse, weights, n_fine, seed=seed)


def near_far_aabb(
    origins: torch.Tensor,
    directions: torch.Tensor,
    lo: Sequence[float],
    hi: Sequence[float],
    *,
    min_near: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-ray ``(near, far)`` ``[R]`` where rays cross the box ``[lo, hi]``; rays that miss
    get an empty interval ``near == far``."""
    return _core.near_far_aabb(origins, directions, list(lo), list(hi), min_near=min_near)
