"""Rendering primitives (``pm-render``): volumetric compositing of colour and features."""

from __future__ import annotations

from typing import NamedTuple, Sequence, Union

import torch

from ._core import composite as _composite

__all__ = ["Composited", "composite"]


class Composited(NamedTuple):
    """Result of :func:`composite`. ``result[0]`` is ``result.values``."""

    values: torch.Tensor
    """Composited values (colour or features), ``[R, C]``."""
    weights: torch.Tensor
    """Per-sample weights ``w_i = T_i * (1 - exp(-sigma_i * delta_i))``, ``[R, N]``."""
    transmittance: torch.Tensor
    """Transmittance before each sample ``T_i = exp(-sum_{j<i} sigma_j delta_j)``, ``[R, N]``."""
    opacity: torch.Tensor
    """Accumulated opacity ``sum_i w_i``, ``[R]``."""
    depth: torch.Tensor
    """Expected depth ``sum_i w_i t_i`` (not divided by the opacity), ``[R]``."""


Background = Union[torch.Tensor, float, Sequence[float], None]


def composite(
    sigma: torch.Tensor,
    deltas: torch.Tensor,
    values: torch.Tensor,
    *,
    t: torch.Tensor | None = None,
    background: Background = None,
) -> Composited:
    """Composite per-sample ``values`` along rays (the volume rendering quadrature).

    Args:
        sigma: densities ``[R, N]`` (non-negative, finite; apply the activation first).
        deltas: interval lengths ``[R, N]`` (NeRF-W convention: ``t_{i+1} - t_i``, the last one
            large, e.g. ``1e10``).
        values: per-sample colour or features ``[R, N, C]`` (``C = 3`` for RGB, 256 for the
            PoseMap).
        t: sample distances ``[R, N]`` for the expected depth; without it depth is measured
            from the first sample (``t_i = sum_{j<i} delta_j``).
        background: value blended in with the leftover transmittance: a tensor ``[C]`` or
            ``[R, C]``, or a number / sequence of ``C`` numbers.

    All tensors share one floating dtype and one device. Differentiable with respect to every
    tensor input. The GIL is released while it runs.

    Raises:
        pmrs.ArgumentTypeError, pmrs.ShapeError, pmrs.DTypeError, pmrs.DeviceError,
        pmrs.InvalidValueError: the message names the argument and what was expected.
    """
    if background is not None and not isinstance(background, torch.Tensor):
        if isinstance(values, torch.Tensor):
            bg = torch.as_tensor(background, dtype=values.dtype, device=values.device)
            if bg.dim() == 0 and values.dim() == 3:
                bg = bg.expand(values.shape[2]).contiguous()
            background = bg
    return Composited(*_composite(sigma, deltas, values, t=t, background=background))
