"""Pose metrics of camera localization (``pm-render``'s ``metrics``, computed on the host in float64).

Conventions: poses are camera-to-world (``c2w``) ``[R | t]``, so the camera centre is ``t``.
Pose tensors may be ``[B, 3, 4]``, ``[B, 4, 4]`` (the last row is ignored) or ``[B, 12]`` (each
row the row-major flattening of ``[R | t]``, as PoseNet-style APRs regress it), in any floating
dtype on any device; they are copied to the host.

- ``t_err_m``: distance between the predicted and the true camera centres, in metres.
- ``r_err_deg``: angle of ``R_pred R_gt^T`` in degrees, in ``[0, 180]``, computed as
  ``atan2(|vee(R - R^T)| / 2, (trace(R) - 1) / 2)`` (accurate near 0 and 180 degrees). Both
  rotations are first projected onto SO(3) by SVD (regressed rotations are not exactly
  orthonormal); a ground-truth rotation with ``det(R) <= 0`` is rejected.
- Recall at a threshold ``(t_m, r_deg)``: the fraction of poses with ``t_err_m <= t_m`` **and**
  ``r_err_deg <= r_deg``; always reported at :data:`DEFAULT_THRESHOLDS`, keyed like
  ``"5cm_5deg"``.
"""

from __future__ import annotations

import math

from dataclasses import dataclass, field
from typing import Sequence

import torch

from ._core import metrics_kmeans as _kmeans
from ._core import metrics_outlier_analysis as _outlier_analysis
from ._core import metrics_pose_errors as _pose_errors
from ._core import metrics_summarize as _summarize

__all__ = [
    "DEFAULT_THRESHOLDS",
    "PoseSummary",
    "OutlierAnalysis",
    "pose_errors",
    "summarize",
    "median_errors",
    "kmeans",
    "outlier_analysis",
]

DEFAULT_THRESHOLDS: tuple[tuple[float, float], ...] = ((0.05, 5.0), (0.02, 2.0), (0.10, 5.0))
"""``(t_m, r_deg)`` thresholds every :func:`summarize` reports: 5 cm / 5 deg, 2 cm / 2 deg,
10 cm / 5 deg."""


@dataclass(frozen=True)
class PoseSummary:
    """Result of :func:`summarize`."""

    n: int
    """Number of poses."""
    median_t_err_m: float
    """Median translation error in metres (the mean of the two middle values for even ``n``)."""
    mean_t_err_m: float
    """Mean translation error in metres."""
    median_r_err_deg: float
    """Median rotation error in degrees."""
    mean_r_err_deg: float
    """Mean rotation error in degrees."""
    recalls: dict[str, float] = field(default_factory=dict)
    """Fraction in ``[0, 1]`` of poses within both thresholds, keyed like ``"5cm_5deg"``: the
    defaults first, then each further threshold given (in order, duplicates left out)."""
    recall_counts: dict[str, int] = field(default_factory=dict)
    """Number of poses within both thresholds, same keys as :attr:`recalls`."""


@dataclass(frozen=True)
class OutlierAnalysis:
    """Result of :func:`outlier_analysis`."""

    centres: torch.Tensor
    """k-means centres of the training camera positions, ``[k, 3]`` float64 (``k`` is
    ``min(k, n_train)``)."""
    distance_m: torch.Tensor
    """For each test pose, distance of its true camera centre to the nearest centre, ``[N]``."""
    indices: torch.Tensor
    """Indices of the ``min(top_k, N)`` test poses farthest from the clusters, farthest first,
    ``[K]`` int64."""
    mean_t_err_m: float
    """Mean translation error (metres) over :attr:`indices`."""
    mean_r_err_deg: float
    """Mean rotation error (degrees) over :attr:`indices`."""


def _as_errors(x: torch.Tensor | Sequence[float]) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x
    try:
        return torch.as_tensor(x, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        return x  # type: ignore[return-value]  # the native check names the argument


def pose_errors(pred: torch.Tensor, gt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pose translation and rotation errors of ``pred`` against ``gt`` (both ``c2w``).

    Args:
        pred: predicted poses ``[B, 3, 4]``, ``[B, 4, 4]`` or ``[B, 12]``; rotations need not be
            orthonormal (they are projected onto SO(3)).
        gt: true poses, ``B`` of them, in any of the same layouts.

    Returns:
        ``(t_err_m, r_err_deg)``, float64 CPU tensors ``[B]`` (not differentiable).

    Raises:
        pmrs.ShapeError, pmrs.DTypeError, pmrs.InvalidValueError, pmrs.ArgumentTypeError: the
        message starts with the argument name (e.g. an empty batch, NaN, a reflection in ``gt``).
    """
    return _pose_errors(pred, gt)


def summarize(
    t_err_m: torch.Tensor | Sequence[float],
    r_err_deg: torch.Tensor | Sequence[float],
    thresholds: Sequence[tuple[float, float]] = (),
) -> PoseSummary:
    """Median, mean and recalls of per-pose errors (e.g. from :func:`pose_errors`).

    Args:
        t_err_m: translation errors in metres ``[N]`` (finite, non-negative).
        r_err_deg: rotation errors in degrees ``[N]``.
        thresholds: further ``(t_m, r_deg)`` recall thresholds (positive, finite), reported
            after :data:`DEFAULT_THRESHOLDS`; e.g. ``[(0.25, 2.0)]`` adds ``"25cm_2deg"``.

    Raises:
        pmrs.ShapeError, pmrs.InvalidValueError, pmrs.ArgumentTypeError: the message starts with
        the argument name.
    """
    d = _summarize(_as_errors(t_err_m), _as_errors(r_err_deg), list(thresholds))
    return PoseSummary(**d)


def median_errors(
    t_err_m: torch.Tensor | Sequence[float], r_err_deg: torch.Tensor | Sequence[float]
) -> tuple[float, float]:
    """The medians of :func:`summarize` (the mean of the two middle values), for training
    loops: ``(nan, nan)`` when an error is not finite (a diverged model is logged and never
    selected, rather than ending the run with an error)."""
    t = torch.as_tensor(t_err_m, dtype=torch.float64)
    r = torch.as_tensor(r_err_deg, dtype=torch.float64)
    if not (bool(torch.isfinite(t).all()) and bool(torch.isfinite(r).all())):
        return math.nan, math.nan
    s = summarize(t, r)
    return s.median_t_err_m, s.median_r_err_deg


def kmeans(
    points: torch.Tensor, k: int = 10, *, seed: int = 0, max_iter: int = 100
) -> tuple[torch.Tensor, torch.Tensor]:
    """k-means of 3-d positions: k-means++ initialisation (seeded ChaCha8, deterministic on
    every platform), then Lloyd iterations until the assignment stops changing.

    Args:
        points: positions ``[N, 3]`` or ``c2w`` poses (their camera centres are clustered).
        k: number of clusters (``>= 1``; ``min(k, N)`` are used).
        seed: seed in ``[0, 2**64)``.
        max_iter: maximum number of Lloyd iterations (``>= 1``).

    Returns:
        ``(centres [min(k, N), 3] float64, labels [N] int64)``.
    """
    centres, labels, _iterations, _converged = _kmeans(points, k, seed, max_iter)
    return centres, labels


def outlier_analysis(
    train_c2w: torch.Tensor,
    test_c2w: torch.Tensor,
    t_err_m: torch.Tensor | Sequence[float],
    r_err_deg: torch.Tensor | Sequence[float],
    *,
    k: int = 10,
    top_k: int = 30,
    seed: int = 0,
    max_iter: int = 100,
) -> OutlierAnalysis:
    """The PoseMap paper's outlier analysis: errors on the test poses farthest from training.

    The training camera positions are clustered with :func:`kmeans`; each test pose's distance
    is that of its true camera centre to the nearest cluster centre; the errors of the
    ``top_k`` farthest test poses (all of them when there are fewer) are averaged.

    Args:
        train_c2w: training poses (any pose layout) or positions ``[M, 3]``.
        test_c2w: true test poses (any pose layout) or positions ``[N, 3]``.
        t_err_m: translation errors of the test poses ``[N]``, metres.
        r_err_deg: rotation errors of the test poses ``[N]``, degrees.
        k: number of clusters (``>= 1``; ``min(k, M)`` are used).
        top_k: number of farthest test poses to average (``>= 1``).
        seed: k-means++ seed in ``[0, 2**64)``.
        max_iter: maximum number of Lloyd iterations.

    Raises:
        pmrs.ShapeError, pmrs.InvalidValueError, pmrs.ArgumentTypeError: the message starts with
        the argument name (e.g. ``k: expected at least 1 cluster, got 0``).
    """
    d = _outlier_analysis(
        train_c2w, test_c2w, _as_errors(t_err_m), _as_errors(r_err_deg), k, top_k, seed,
        max_iter,
    )
    return OutlierAnalysis(**d)
