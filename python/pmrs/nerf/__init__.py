"""NeRF-H and NeRF-P: fields, rendering and two-stage training (``pm-apr``'s ``model``).

A :class:`NerfModel` holds DFNet's NeRF-H as a coarse and a fine field (the **colour**
variables) plus NeRF-P's pose branch and PoseMap pose decoder (the **pose** variables). The
networks run in Rust (tch); their variables are ordinary ``torch.Tensor`` objects that alias
the Rust ones, so any ``torch.optim`` optimizer trains them and ``loss.backward()`` reaches
them through the graph the Rust renderer recorded.

Conventions: poses are camera-to-world ``c2w`` in the **NeRF world** of the scene's world
set-up (:mod:`pmrs.data`), **OpenGL** camera axes; ray directions are unit vectors; ``near`` /
``far`` are distances along them in NeRF units. Appearance is keyed by the 10-bin luminance
histogram of the image (:func:`luminance_histogram`).

Example::

    model = pmrs.nerf.NerfModel(width=64, depth=4, skip=2, transient=False)
    settings = pmrs.nerf.RenderSettings(near=0.05, far=2.5, n_coarse=32, n_fine=32)
    out = model.render_rays(origins, dirs, hist, settings)          # out.rgb [R, 3]
    rgb, depth, opacity = model.render_image(c2w, K, hist, settings)  # [H, W, 3], [H, W], ...
    posemap = model.render_posemap(c2w_batch, K, hist, settings)      # [B, H/16, W/16, C]
    pose12 = model.decode_pose(posemap)                               # [B, 12] = 3x4 [R | t]

Training: :mod:`pmrs.nerf.train` (``pmrs nerf train --config FILE``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Mapping, NamedTuple

import torch

from .. import _core
from ..camera import Intrinsics

__all__ = [
    "BETA_MIN",
    "NerfModel",
    "RenderSettings",
    "RayRender",
    "ImageRender",
    "luminance_histogram",
    "nerfw_loss",
    "psnr",
]

BETA_MIN: float = _core.NERF_BETA_MIN
"""NeRF-W's lower bound on the uncertainty ``beta``."""


@dataclasses.dataclass(frozen=True)
class RenderSettings:
    """Sampling and compositing settings of a render.

    Attributes:
        near, far: sampling bounds along unit rays (NeRF units, ``0 <= near < far``).
        n_coarse: stratified coarse samples per ray (``>= 3``).
        n_fine: importance samples added for the fine field (``>= 0``).
        seed: seed of the stratified jitter and importance draws; ``None`` gives deterministic
            midpoints and quantiles (evaluation).
        background: grey level in ``[0, 1]`` blended in with the leftover transmittance
            (``1.0`` for white-background datasets); ``None``: black.
        last_delta: length of the last interval of each ray (NeRF-W: 1e10, capped; see
            :data:`pmrs.sampling.NERFW_LAST_DELTA`).
        detach_weights: composite PoseMap features with detached weights (NeRF-P stage 2);
            ``False`` lets the PoseMap's gradient reach the pose through the density (L_posemap).
        transient: also return NeRF-W's training composite with the transient branch.
        march_steps: hash field only: uniform ray-marching steps between near and far
            (``0``: ``n_coarse + n_fine``); only steps in occupied cells are evaluated.
        min_transmittance: hash field only: early ray termination once a ray's transmittance
            falls below this (``0``: never).
        first_ray: index of the first ray in ``seed``'s stream: rays ``first_ray..`` of a
            batch get the jitter they get when the whole batch is rendered at once (a rank's
            share in distributed training; :mod:`pmrs.distributed`). For
            :meth:`NerfModel.render_posemap` the rays are pose-major, one per grid cell.
    """

    near: float
    far: float
    n_coarse: int = 64
    n_fine: int = 64
    seed: int | None = None
    background: float | None = None
    last_delta: float = _core.NERFW_LAST_DELTA
    detach_weights: bool = True
    transient: bool = False
    march_steps: int = 0
    min_transmittance: float = 1e-4
    first_ray: int = 0

    def replace(self, **changes) -> "RenderSettings":
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)


class RayRender(NamedTuple):
    """Per-ray outputs of :meth:`NerfModel.render_rays`."""

    rgb: torch.Tensor
    """Fine static colour ``[R, 3]``."""
    rgb_coarse: torch.Tensor
    """Coarse static colour ``[R, 3]``."""
    depth: torch.Tensor
    """Expected depth along the unit ray ``[R]``."""
    opacity: torch.Tensor
    """Accumulated opacity ``[R]``."""
    pose_features: torch.Tensor | None
    """PoseMap features ``[R, C]`` (``pose=True``)."""
    rgb_transient: torch.Tensor | None
    """NeRF-W composite of static + transient colour ``[R, 3]`` (``settings.transient``)."""
    beta: torch.Tensor | None
    """Composited uncertainty ``[R]`` (``settings.transient``)."""
    transient_sigma: torch.Tensor | None
    """Per-sample transient densities ``[R, N]`` (``settings.transient``)."""
    samples: int = 0
    """Field evaluations made for these rays (MLP: coarse + fine passes; hash field: only the
    samples in occupied cells before early termination)."""


class ImageRender(NamedTuple):
    """A rendered image (no gradients)."""

    rgb: torch.Tensor
    """``[H, W, 3]``."""
    depth: torch.Tensor
    """``[H, W]``, along each pixel's unit ray."""
    opacity: torch.Tensor
    """``[H, W]``."""


class NerfModel:
    """Coarse + fine NeRF-H fields (or one hash-grid field), NeRF-P's pose branch and the
    PoseMap pose decoder.

    Keyword arguments (defaults: DFNet's NeRF-H): ``width`` (even), ``depth``, ``skip`` (the
    encoded position re-enters after this many layers; 0: none), ``pos_freqs``, ``dir_freqs``,
    ``appearance_dim``, ``histogram_bins``, ``transient`` (NeRF-W transient branch on the fine
    field), ``transient_dim``, ``pose_feature_dim`` (PoseMap channels, 256), ``dtype``
    (``"float32"`` or ``"float64"``), ``device`` (``"cpu"``, ``"cuda"``, ``"cuda:N"``).

    ``field="hash"`` replaces the two MLP fields by one instant-NGP field: a multiresolution
    hash encoding (``hash_levels``, ``2**hash_log2_table_size`` entries per level,
    ``hash_features_per_level``, resolutions ``hash_base_resolution`` to
    ``hash_max_resolution``) over the box ``[-hash_bound, hash_bound]^3`` with small MLPs of
    ``width`` units (``depth``, ``skip`` and ``pos_freqs`` are unused), and an occupancy grid
    of ``occupancy_resolution^3`` cells (the ``"state"`` group) that :meth:`update_occupancy`
    refreshes during training. The pose branch sees the density MLP's hidden layer and, when
    ``hash_pose_freqs > 0``, a positional encoding of the position with that many
    frequencies. Rays are then marched with ``RenderSettings.march_steps``
    uniform steps, only in occupied cells, with early termination; ``rgb_coarse`` equals
    ``rgb``.
    Weights are drawn from torch's global generator: call ``torch.manual_seed`` first for
    reproducible initialisation.

    Raises:
        pmrs.ConfigError: an invalid setting (the message names it).
        pmrs.DeviceError: an unknown or absent device.
    """

    def __init__(self, **config) -> None:
        self._m = _core.NerfModel(**config)
        self._table = None
        if self._m.config["field"] == "hash" and self._m.device == "cpu" \
                and self._m.dtype == "float32":
            # The table gradient comes from the fused Rust scatter (much faster than
            # libtorch's index_add on CPU): renders that train the table hand back leaves
            # whose gradient hooks scatter into ``table.grad`` during ``backward()``.
            self._m.set_deferred_table_grad(True)
            self._table = self._m.variables("color")["field.hash.table"]

    def _attach_pending(self) -> None:
        if self._table is None:
            return
        for x01, leaf in self._m.take_pending():
            leaf.register_hook(functools.partial(self._scatter_table_grad, x01))

    def _scatter_table_grad(self, x01: torch.Tensor, grad: torch.Tensor) -> None:
        g = self._m.table_gradient(x01, grad.contiguous())
        table = self._table
        assert table is not None  # hooks exist only once the table does
        if table.grad is None:
            table.grad = g
        else:
            table.grad.add_(g)

    # -- variables ----------------------------------------------------------------------

    @property
    def config(self) -> dict:
        """The network configuration (constructor arguments but ``dtype``, ``device``)."""
        return self._m.config

    @property
    def dtype(self) -> torch.dtype:
        return torch.float64 if self._m.dtype == "float64" else torch.float32

    @property
    def device(self) -> torch.device:
        return torch.device(self._m.device)

    def named_parameters(self, group: str | None = None) -> dict[str, torch.Tensor]:
        """Variables by name: ``group`` ``"color"`` (coarse and fine fields, or the hash
        field), ``"pose"`` (pose branch and decoder), ``"state"`` (the hash field's occupancy
        grid, never trained; empty for the MLP field) or ``None`` (all). The tensors alias the
        model's."""
        if group is None:
            return {**self._m.variables("color"), **self._m.variables("pose"),
                    **self._m.variables("state")}
        return self._m.variables(group)

    def parameters(self, group: str | None = None) -> list[torch.Tensor]:
        """The trainable variables of ``group`` (``None``: colour and pose) as a list, for a
        ``torch.optim`` optimizer."""
        if group is None:
            return self.parameters("color") + self.parameters("pose")
        return list(self.named_parameters(group).values())

    @property
    def field(self) -> str:
        """``"mlp"`` or ``"hash"``."""
        return self._m.config["field"]

    def update_occupancy(self, *, step: float, decay: float = 0.95,
                         alpha_threshold: float = 0.01, fraction: float = 1.0,
                         seed: int = 0) -> float:
        """Hash field: measure the density at one random point of each chosen cell (a seeded
        ``fraction`` of them), keep ``max(decay * old, new)`` and mark a cell occupied when
        that exceeds ``min(mean, -ln(1 - alpha_threshold) / step)``, ``step`` being the
        ray-marching step ``(far - near) / march_steps``. Returns the occupied fraction.
        Raises :class:`pmrs.ConfigError` for the MLP field."""
        return self._m.update_occupancy(step=step, decay=decay,
                                        alpha_threshold=alpha_threshold, fraction=fraction,
                                        seed=seed)

    def parameter_count(self, group: str | None = None) -> int:
        if group is None:
            return self._m.parameter_count("color") + self._m.parameter_count("pose")
        return self._m.parameter_count(group)

    def set_trainable(self, group: str, trainable: bool) -> None:
        """Freeze (``False``: ``requires_grad = False``) or unfreeze a variable group."""
        self._m.set_trainable(group, trainable)

    def set_fused_position_grad(self, on: bool) -> None:
        """Hash field on the CPU in float32: renders differentiated with respect to the camera
        (L_posemap's PoseMap at the predicted pose) encode with the fused kernel and its
        Jacobian (``True``, the default) or through libtorch's autograd graph of the encoding
        (``False``: the earlier path, for side-by-side benchmarks). Same values, gradients
        equal up to float rounding. Raises :class:`pmrs.ConfigError` for the MLP field."""
        self._m.set_fused_position_grad(on)

    def set_pose_composite_block(self, samples: int) -> None:
        """Samples per block in which the pose branch's hidden layer is composited into
        PoseMaps (default ``2048``; ``0``: all samples in one piece, the layout before blocks,
        kept for side-by-side benchmarks). Blocks keep each ``[samples, 256]`` intermediate
        small enough for the allocator to reuse (BENCHMARKS.md, issue 19); CPU renders only
        (other devices composite in one piece). Same values and
        gradients with respect to the poses; a weight gradient summed block by block may
        differ by float rounding. Raises :class:`pmrs.ConfigError` for a negative count."""
        self._m.set_pose_composite_block(samples)

    @property
    def pose_composite_block(self) -> int:
        """The block size of :meth:`set_pose_composite_block` in use (``0``: one piece)."""
        return self._m.pose_composite_block()

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Detached copies of every variable (all groups)."""
        return {k: v.detach().clone() for k, v in self.named_parameters().items()}

    def load_state_dict(self, tensors: Mapping[str, torch.Tensor]) -> None:
        """Copy every variable in place from ``tensors`` (names and shapes must match
        exactly; dtype and device are converted). Raises :class:`pmrs.ConfigError` naming
        the first missing, unexpected or mis-shaped tensor."""
        self._m.load_variables(dict(tensors))

    # -- rendering ----------------------------------------------------------------------

    def render_rays(
        self,
        origins: torch.Tensor,
        directions: torch.Tensor,
        histogram: torch.Tensor,
        settings: RenderSettings,
        *,
        pose: bool = False,
    ) -> RayRender:
        """Render rays ``origins``, unit ``directions`` ``[R, 3]`` with appearance histograms
        ``[1, bins]`` or ``[R, bins]``. Differentiable with respect to the variables and the
        rays. ``pose=True`` adds the PoseMap features."""
        d: dict[str, Any] = self._m.render_rays(origins, directions, histogram, settings,
                                                pose=pose)
        self._attach_pending()
        return RayRender(**d)

    def render_image(
        self,
        c2w: torch.Tensor,
        intrinsics: Intrinsics,
        histogram: torch.Tensor,
        settings: RenderSettings,
        *,
        chunk: int = 8192,
    ) -> ImageRender:
        """Render the image of ``intrinsics`` (any resolution) seen from one pose ``c2w``
        (``[3, 4]``, ``[4, 4]`` or ``[1, 3|4, 4]``), ``chunk`` rays at a time (bounded memory),
        without gradients. Static scene only (no transient branch)."""
        return ImageRender(*self._m.render_image(c2w, intrinsics, histogram, settings,
                                                 chunk=chunk))

    def render_posemap(
        self,
        c2w: torch.Tensor,
        intrinsics: Intrinsics,
        histogram: torch.Tensor,
        settings: RenderSettings,
        *,
        stride: int = 16,
    ) -> torch.Tensor:
        """PoseMaps ``[B, floor(H/stride), floor(W/stride), C]`` at poses ``c2w``
        ``[B, 3|4, 4]`` (rays through the centres of ``stride x stride`` pixel blocks of the
        image of ``intrinsics``), with histograms ``[1, bins]`` or ``[B, bins]``.
        Differentiable with respect to ``c2w`` and the pose variables (with
        ``settings.detach_weights=False`` also through the density)."""
        out = self._m.render_posemap(c2w, intrinsics, histogram, settings, stride=stride)
        self._attach_pending()
        return out

    def decode_pose(self, posemap: torch.Tensor) -> torch.Tensor:
        """The 12 numbers ``[B, 12]`` (row-major 3x4 ``c2w`` ``[R | t]``, NeRF world, not
        orthonormalised) of PoseMaps ``[B, h, w, C]``."""
        return self._m.decode_pose(posemap)

    def __repr__(self) -> str:
        return repr(self._m)


def luminance_histogram(image: torch.Tensor, bins: int = 10) -> torch.Tensor:
    """Rec. 709 luminance histograms ``[B, bins]`` (rows sum to 1) of images ``[H, W, 3]`` or
    ``[B, H, W, 3]`` in ``[0, 1]``: the key of the appearance embedding."""
    return _core.nerf_luminance_histogram(image, bins)


def nerfw_loss(
    rgb_pred: torch.Tensor,
    rgb_target: torch.Tensor,
    *,
    beta: torch.Tensor | None = None,
    transient_sigma: torch.Tensor | None = None,
    lambda_u: float = 0.01,
) -> torch.Tensor:
    """NeRF-W's colour loss ``mean (C - C*)^2 / (2 beta^2) + mean log beta + lambda_u mean
    sigma_tau`` (with the transient outputs), else ``mean (C - C*)^2``."""
    return _core.nerf_nerfw_loss(rgb_pred, rgb_target, beta=beta,
                                 transient_sigma=transient_sigma, lambda_u=lambda_u)


def psnr(pred: torch.Tensor, target: torch.Tensor) -> float:
    """Peak signal-to-noise ratio in dB of images in ``[0, 1]`` (``-10 log10 MSE``)."""
    mse = float(torch.mean((pred.detach().double() - target.detach().double()) ** 2))
    return math.inf if mse == 0.0 else -10.0 * math.log10(mse)
