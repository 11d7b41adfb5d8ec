"""Nearest-neighbour image retrieval: the localisation baseline beside an APR (``pm-render``'s
``retrieval``), and a starting pose for refinement.

Each query image takes the pose of the training image with the most similar global
descriptor. Example::

    index = pmrs.retrieval.RetrievalIndex(train_images, train_c2w)   # [N, H, W, 3], [N, 4, 4]
    c2w, index_, score = index.localize(query_images)                # [Q, 4, 4] float64, [Q], [Q]

Descriptor (:func:`thumbnail_descriptors`): each image is area-downsampled to ``size x size``
(adaptive average pooling, as :func:`torch.nn.functional.adaptive_avg_pool2d`; the aspect
ratio is not kept), the colour kept, flattened channel-major (``D = 3 * size * size``), then
made zero-mean and unit-norm, so that the dot product of two descriptors is their normalised
cross-correlation. A (nearly) constant image, whose thumbnail's RMS deviation from its mean is
below ``1e-6``, gets the zero descriptor (no NaN) and scores 0 against everything.

Images are ``[B, H, W, 3]``, channels last as everywhere in pmrs: floating point in ``[0, 1]``
or ``uint8`` in ``[0, 255]`` (divided by 255). Descriptors are float64 for float64 images and
float32 otherwise. Search (:func:`nearest`) is by cosine similarity, blocked over queries to
bound memory; :class:`RetrievalIndex` returns the top-1 match's pose (no averaging).
Poses are camera-to-world (``c2w``), returned as given to the index.
"""

from __future__ import annotations

from typing import Any, Sequence

import torch

from . import metrics as _metrics
from ._core import RetrievalIndex as _RetrievalIndex
from ._core import retrieval_nearest as _nearest
from ._core import retrieval_thumbnail_descriptors as _descriptors
from .errors import ArgumentTypeError, InvalidValueError

__all__ = ["DEFAULT_SIZE", "thumbnail_descriptors", "nearest", "RetrievalIndex",
           "retrieval_errors"]

DEFAULT_SIZE = 32
"""Default thumbnail side: descriptors of ``3 * 32 * 32 = 3072`` numbers."""


def _int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ArgumentTypeError(f"{name}: expected an int, got {type(value).__name__}")
    return value


def thumbnail_descriptors(images: torch.Tensor, size: int = DEFAULT_SIZE) -> torch.Tensor:
    """Zero-mean, unit-norm thumbnail descriptors (see the module docs).

    Args:
        images: ``[B, H, W, 3]`` floating point in ``[0, 1]`` or ``uint8``.
        size: thumbnail side (``>= 1``).

    Returns:
        ``[B, 3 * size * size]`` on the images' device (float64 for float64 images, else
        float32), laid out channel-major (``(c * size + y) * size + x``). Differentiable for
        floating inputs.

    Raises:
        pmrs.ShapeError, pmrs.DTypeError, pmrs.InvalidValueError, pmrs.ArgumentTypeError: the
        message starts with the argument name (``images``, ``size``).
    """
    return _descriptors(images, _int("size", size))


def nearest(query: torch.Tensor, database: torch.Tensor, k: int = 1
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` database rows most similar to each query row, by cosine similarity.

    Rows are divided by ``max(norm, 1e-12)`` (a no-op on descriptors), scored by one matrix
    product per block of queries and ranked with ``topk``.

    Args:
        query: ``[Q, D]`` floating point.
        database: ``[N, D]``, the dtype and device of ``query``, ``N >= 1``.
        k: ``1 <= k <= N``.

    Returns:
        ``(scores [Q, k], indices [Q, k] int64)``, best first, on the inputs' device.

    Raises:
        pmrs.ShapeError, pmrs.DTypeError, pmrs.DeviceError, pmrs.InvalidValueError,
        pmrs.ArgumentTypeError: the message starts with the argument name.
    """
    return _nearest(query, database, _int("k", k))


class RetrievalIndex:
    """Descriptors and poses of a database of images (the training split); localisation by
    top-1 retrieval.

    Args:
        train_images: ``[N, H, W, 3]``, floating point in ``[0, 1]`` or ``uint8``.
        train_c2w: their poses, ``[N, 4, 4]``, ``[N, 3, 4]`` or ``[N, 12]`` (any floating dtype;
            kept on the host in float64, last row ``[0, 0, 0, 1]``).
        size: thumbnail side.

    Raises:
        pmrs.ShapeError, pmrs.DTypeError, pmrs.InvalidValueError: naming ``train_images``,
        ``train_c2w`` (e.g. not one pose per image) or ``size``.
    """

    def __init__(self, train_images: torch.Tensor, train_c2w: torch.Tensor,
                 size: int = DEFAULT_SIZE) -> None:
        self._index = _RetrievalIndex(train_images, train_c2w, _int("size", size))

    def __len__(self) -> int:
        return len(self._index)

    def __repr__(self) -> str:
        return f"RetrievalIndex(n={len(self)}, size={self.size})"

    @property
    def size(self) -> int:
        """Thumbnail side of the descriptors."""
        return self._index.size

    @property
    def descriptors(self) -> torch.Tensor:
        """The database descriptors ``[N, 3 * size * size]``."""
        return self._index.descriptors()

    def localize(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Localise ``images`` ``[Q, H, W, 3]`` (any size; on the index's device).

        Returns:
            ``(c2w [Q, 4, 4] float64, index [Q] int64, score [Q] float64)`` on the CPU: the
            pose of each query's best database image, that image's index and its cosine
            similarity in ``[-1, 1]``.

        Raises:
            pmrs.ShapeError, pmrs.DTypeError, pmrs.DeviceError, pmrs.InvalidValueError: naming
            ``query_images``.
        """
        return self._index.localize(images)


def retrieval_errors(train_images: torch.Tensor, train_c2w: torch.Tensor,
                     query_images: torch.Tensor, query_c2w: torch.Tensor, scale: float = 1.0,
                     *, size: int = DEFAULT_SIZE,
                     thresholds: Sequence[tuple[float, float]] = ()) -> dict[str, Any]:
    """Errors of the retrieval baseline, with the keys of :func:`pmrs.apr.train.evaluate`.

    Each query gets the pose of its nearest training image (:class:`RetrievalIndex`); errors
    are :func:`pmrs.metrics.pose_errors` against ``query_c2w``, translation errors divided by
    ``scale`` (poses in a scaled world, e.g. the NeRF world, ``scale`` world units per dataset
    unit, give errors in dataset units).

    Returns:
        ``{"median_t_err_m", "median_r_err_deg", "mean_t_err_m", "mean_r_err_deg", "recalls"
        (key -> fraction, e.g. "5cm_5deg"), "n"}``.

    Raises:
        pmrs.InvalidValueError: ``scale`` not positive and finite; the errors of
        :class:`RetrievalIndex` and :func:`pmrs.metrics.pose_errors` otherwise.
    """
    if isinstance(scale, bool) or not isinstance(scale, (int, float)):
        raise ArgumentTypeError(f"scale: expected a number, got {type(scale).__name__}")
    if not (0.0 < float(scale) < float("inf")):
        raise InvalidValueError(f"scale: expected a positive finite number, got {scale}")
    pred, _, _ = RetrievalIndex(train_images, train_c2w, size).localize(query_images)
    t_err, r_err = _metrics.pose_errors(pred, query_c2w)
    s = _metrics.summarize(t_err / float(scale), r_err, thresholds)
    return {"median_t_err_m": s.median_t_err_m, "median_r_err_deg": s.median_r_err_deg,
            "mean_t_err_m": s.mean_t_err_m, "mean_r_err_deg": s.mean_r_err_deg,
            "recalls": dict(s.recalls), "n": s.n}
