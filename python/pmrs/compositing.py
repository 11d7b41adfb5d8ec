"""Volumetric compositing of colour and features along rays (the `pm-render` crate's kernels):
weights, transmittance, opacity, depth. Rendering rays through a NeRF field is
:meth:`pmrs.nerf.NerfModel.render_rays`."""

from __future__ import annotations

from typing import Literal, NamedTuple, Sequence, Union

import torch

from . import _core
from .errors import UnsupportedError

__all__ = ["Composited", "composite", "Backend", "FUSED_MAX_AUTO_CHANNELS"]

Backend = Literal["auto", "torch", "fused"]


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
    backend: Backend = "auto",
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
        backend: ``"torch"``: libtorch ops, any device, autograd through libtorch.
            ``"fused"``: the fused Rust CPU kernel (rayon across rays) for float32/float64, with
            a hand-written backward wired in as a ``torch.autograd.Function`` (first-order
            gradients only). ``"auto"`` (default): ``"fused"`` for CPU float32 inputs that need
            no gradient (any width: its forward is the fastest measured), and for those with
            at most :data:`FUSED_MAX_AUTO_CHANNELS` channels that need one (colour and the
            PoseMap's 256 channels: faster there, see BENCHMARKS.md); ``"torch"`` otherwise
            (wider features were not measured). Both agree to float rounding.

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
    inputs = (sigma, deltas, values, t, background)
    if backend == "auto":
        backend = "fused" if _fused_eligible(sigma, values, inputs) else "torch"
    if backend == "fused":
        if _needs_grad(inputs):
            return Composited(*_FusedComposite.apply(sigma, deltas, values, t, background))
        # No graph to record (renders, inference): the kernel's outputs as they are, without
        # the autograd function's bookkeeping.
        return Composited(*_core.composite(sigma, deltas, values, t=t, background=background,
                                           backend="fused"))
    return Composited(*_core.composite(sigma, deltas, values, t=t, background=background,
                                       backend=backend))


FUSED_MAX_AUTO_CHANNELS: int = _core.FUSED_MAX_AUTO_CHANNELS
"""Widest ``values`` for which ``backend="auto"`` picks the fused kernel when a gradient is
needed (measured crossover of forward + backward; without gradients it picks it at any
width)."""


def _fused_eligible(sigma: object, values: object, inputs: tuple) -> bool:
    if not (isinstance(sigma, torch.Tensor) and isinstance(values, torch.Tensor)
            and sigma.device.type == "cpu" and sigma.dtype == torch.float32
            and values.dim() == 3):
        return False
    return not _needs_grad(inputs) or values.shape[2] <= FUSED_MAX_AUTO_CHANNELS


def _needs_grad(inputs: tuple) -> bool:
    return torch.is_grad_enabled() and any(
        isinstance(x, torch.Tensor) and x.requires_grad for x in inputs)


class _FusedComposite(torch.autograd.Function):
    """The fused Rust kernel as an autograd function (forward and backward in Rust)."""

    @staticmethod
    def forward(ctx, sigma, deltas, values, t, background):  # type: ignore[override]
        out = _core.composite(sigma, deltas, values, t=t, background=background,
                              backend="fused")
        ctx.save_for_backward(sigma, deltas, values, t, background, out[1], out[2])
        ctx.set_materialize_grads(False)
        return out

    @staticmethod
    def backward(ctx, g_values, g_weights, g_trans, g_opacity, g_depth):  # type: ignore[override]
        if torch.is_grad_enabled():
            # backward(create_graph=True) / autograd.grad(..., create_graph=True): the Rust
            # backward has no graph of its own, so a second derivative would silently be cut.
            raise UnsupportedError(
                'composite: backend="fused" has no double backward (create_graph=True); '
                'use backend="torch" for higher-order gradients')
        return _FusedComposite._backward(ctx, g_values, g_weights, g_trans, g_opacity, g_depth)

    @staticmethod
    def _backward(ctx, g_values, g_weights, g_trans, g_opacity, g_depth):
        sigma, deltas, values, t, background, weights, trans = ctx.saved_tensors
        need = ctx.needs_input_grad
        g_sigma, g_deltas, g_vals, g_t, g_bg = _core.composite_fused_backward(
            sigma, deltas, values, weights, trans, t=t, background=background,
            grad_values=g_values, grad_weights=g_weights, grad_transmittance=g_trans,
            grad_opacity=g_opacity, grad_depth=g_depth, need_values=need[2],
        )
        return (
            g_sigma if need[0] else None,
            g_deltas if need[1] else None,
            g_vals if need[2] else None,
            g_t if need[3] else None,
            g_bg if need[4] else None,
        )
