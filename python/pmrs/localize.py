"""One-call localization with a trained APR: ``pmrs.Localizer``.

Example::

    loc = pmrs.Localizer.load("runs/quick/exp4/best.safetensors")
    pose = loc.localize("photo.png")          # a path, or an image tensor [H, W, 3]
    pose.c2w                                  # [4, 4] float64, camera-to-world
    pose.quaternion_wxyz, pose.translation    # [4], [3]
    poses = loc.localize_batch(images)        # [B, H, W, 3] -> list of Pose
    pose = loc.localize("photo.png", refine=True)   # then refined against the run's NeRF-P

``refine=True`` (or a number of iterations) refines the APR's poses with
:func:`pmrs.refine.refine` against the NeRF-P of the run the checkpoint belongs to (found by
:func:`pmrs.refine.load_nerf_beside`, or given as ``Localizer.load(..., nerf=PATH)``);
``Pose.converged`` then says whether each met the stopping rule.

Poses are camera-to-world in the **dataset's frame and units** (metres for 7-Scenes and
Cambridge), with pmrs's **OpenGL** camera axes (x right, y up, looking along -z); use
:func:`pmrs.camera.opengl_to_opencv` for OpenCV axes. The APR's 3x4 output is projected onto
SO(3) (SVD) and mapped out of the NeRF world with the set-up stored in the checkpoint.
Images of another size than the checkpoint's are resized (bilinear, antialiased) first, which
is only right if the field of view matches. Refinement resizes them to the NeRF-P's size
instead (``refine_size``: larger than ``image_size`` when the APR was trained with
``apr.downsample > 1``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import torch
import torch.nn.functional as F

from . import _core
from . import se3 as _se3
from .errors import (ArgumentTypeError, CheckpointError, ConfigError, InvalidValueError,
                     PmFileNotFoundError, ShapeError)

__all__ = ["Pose", "Localizer"]


@dataclass(frozen=True)
class Pose:
    """A camera pose: ``c2w`` ``[4, 4]`` float64 (dataset frame, OpenGL camera axes)."""

    c2w: torch.Tensor
    converged: bool | None = None
    """Refined poses: whether the refinement met its stopping rule (``None``: not refined)."""

    @property
    def rotation(self) -> torch.Tensor:
        """``[3, 3]`` camera-to-world rotation."""
        return self.c2w[:3, :3]

    @property
    def translation(self) -> torch.Tensor:
        """``[3]`` camera centre in the world (dataset units)."""
        return self.c2w[:3, 3]

    @property
    def quaternion_wxyz(self) -> torch.Tensor:
        """``[4]`` unit quaternion ``(w, x, y, z)`` of the rotation, ``w >= 0``."""
        return _se3.matrix_to_quat(self.rotation[None])[0]

    def __repr__(self) -> str:
        q = ", ".join(f"{v:.4f}" for v in self.quaternion_wxyz.tolist())
        t = ", ".join(f"{v:.4f}" for v in self.translation.tolist())
        return f"Pose(quaternion_wxyz=[{q}], translation=[{t}])"


def _read_image(x, white_background: bool = True) -> torch.Tensor:
    """An image as ``[H, W, 3]`` floats in [0, 1]. Files with an alpha channel are composited
    on white (``white_background``) or black, as the dataset loaders do for training."""
    if isinstance(x, (str, os.PathLike)):
        from PIL import Image

        p = Path(x)
        if not p.is_file():
            raise PmFileNotFoundError(2, f"image not found: {p}", str(p))
        with Image.open(p) as im:
            if im.mode in ("RGBA", "LA", "PA") or (im.mode == "P" and
                                                    "transparency" in im.info):
                rgba = im.convert("RGBA")
                t = torch.frombuffer(bytearray(rgba.tobytes()), dtype=torch.uint8)
                t = t.reshape(rgba.height, rgba.width, 4).float() / 255.0
                bg = 1.0 if white_background else 0.0
                return t[..., :3] * t[..., 3:] + bg * (1.0 - t[..., 3:])
            rgb = im.convert("RGB")
            t = torch.frombuffer(bytearray(rgb.tobytes()), dtype=torch.uint8)
            return t.reshape(rgb.height, rgb.width, 3).float() / 255.0
    if not isinstance(x, torch.Tensor):
        raise ArgumentTypeError(f"image: expected a path or a torch.Tensor, got "
                                f"{type(x).__name__}")
    if x.dim() != 3 or x.shape[-1] != 3 or x.shape[0] == 0 or x.shape[1] == 0:
        raise ShapeError(f"image: expected shape [H, W, 3] with H, W >= 1, got "
                         f"{list(x.shape)}")
    return _as_float(x, "image")


def _as_float(x: torch.Tensor, name: str) -> torch.Tensor:
    """uint8 colours divided by 255, floating ones checked to lie in [0, 1]; other dtypes (e.g.
    int64, which would otherwise pass as values up to 255) are errors."""
    if x.dtype == torch.uint8:
        return x.float() / 255.0
    if not x.is_floating_point():
        raise ArgumentTypeError(f"{name}: expected uint8 or floating-point colours, got "
                                f"{x.dtype}")
    x = x.float()
    if x.numel():
        if not bool(torch.isfinite(x).all()):
            raise InvalidValueError(f"{name}: contains NaN or inf")
        lo, hi = float(x.min()), float(x.max())
        if lo < -1e-3 or hi > 1 + 1e-3:
            hint = "; divide by 255" if hi > 1.5 else ""
            raise InvalidValueError(f"{name}: expected float colours in [0, 1] (or uint8), "
                                    f"got values in [{lo}, {hi}]{hint}")
    return x


class Localizer:
    """A trained APR with its world set-up; build it with :meth:`load`."""

    def __init__(self, apr, state: dict, device: str, checkpoint: str | os.PathLike | None = None,
                 nerf: str | os.PathLike | None = None) -> None:
        from .apr import pose12_to_c2w

        self.apr = apr
        self.state = state
        self.device = device
        self.checkpoint = None if checkpoint is None else Path(checkpoint)
        self._nerf_path = nerf
        self._nerf = None
        self._pose12_to_c2w = pose12_to_c2w
        w, h = state["image_size"]
        self.image_size = (int(w), int(h))
        """``(width, height)`` the APR was trained at."""
        nerf_state = state.get("nerf") or {}
        rw, rh = nerf_state.get("image_size") or (w, h)
        self.refine_size = (int(rw), int(rh))
        """``(width, height)`` of refinement: the NeRF-P's camera (the dataset's resolution;
        checkpoints written before ``apr.downsample`` existed: ``image_size``)."""
        self._refine_k = nerf_state.get("intrinsics") or state.get("intrinsics")

    @classmethod
    def load(cls, checkpoint: str | os.PathLike, *, device: str = "cpu",
             nerf: str | os.PathLike | None = None) -> "Localizer":
        """Load an APR checkpoint (``best.safetensors`` of ``pmrs apr train|finetune``).
        ``nerf``: the NeRF-P checkpoint used by ``refine=`` (default: the run's own, loaded on
        first use).

        Raises:
            pmrs.PmFileNotFoundError: no such file.
            pmrs.CheckpointError: not an APR checkpoint, or it does not match the network.
        """
        from .apr import AprNet
        from .nerf import checkpoint as ckpt

        state = ckpt.read_state(checkpoint)
        tensors = ckpt.read_tensors(checkpoint)
        adapt = tensors.get("adapt1.conv1.weight")
        # The schema's one reader (pm_apr::checkpoint, as pm-eval): format, required fields,
        # defaults (backbone vgg16 for old checkpoints; adapt_hidden from the state, else the
        # tensors, else the default).
        net = _core.apr_checkpoint_state(json.dumps(state), f"checkpoint {checkpoint}",
                                         None if adapt is None else int(adapt.shape[0]))
        try:
            apr = AprNet(device=device, **net)
        except ConfigError as e:  # e.g. an unknown backbone
            raise CheckpointError(f"{checkpoint}: invalid APR configuration: {e}") from e
        try:
            apr.load_state_dict(tensors)
        except Exception as e:  # a ConfigError naming the tensor
            raise CheckpointError(f"{checkpoint}: {e}") from e
        return cls(apr, state, device, checkpoint, nerf)

    def _prepare(self, images: torch.Tensor, size: tuple[int, int] | None = None) -> torch.Tensor:
        w, h = size or self.image_size
        if images.shape[1:3] != (h, w):
            x = images.permute(0, 3, 1, 2)
            x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False,
                              antialias=True)
            images = x.permute(0, 2, 3, 1).clamp(0, 1).contiguous()
        return images.to(self.device)

    def _refiner(self):
        if self._nerf is None:
            from .refine import load_nerf_beside

            if self.checkpoint is None:
                raise ConfigError("refine: this Localizer was not loaded from a checkpoint; "
                                  "use Localizer.load(..., nerf=PATH)")
            self._nerf = load_nerf_beside(self.checkpoint, self.state, nerf=self._nerf_path,
                                          device=self.device)
        return self._nerf

    def localize_batch(self, images: torch.Tensor | Sequence, *, refine: bool | int = False,
                       refine_options=None) -> list[Pose]:
        """Poses of a batch: a tensor ``[B, H, W, 3]`` (float in [0, 1] or uint8) or a sequence
        of paths / ``[H, W, 3]`` tensors (any sizes). ``refine``: ``True`` (default budget) or
        a number of iterations of :func:`pmrs.refine.refine` against the run's NeRF-P;
        ``refine_options``: a :class:`pmrs.refine.RefineOptions`."""
        if isinstance(refine, bool):
            iters = 0 if not refine else None
        elif isinstance(refine, int) and refine >= 0:
            iters = refine
        else:
            raise ConfigError(f"refine: expected a bool or an int >= 0 iterations, got "
                              f"{refine!r}")
        if isinstance(images, torch.Tensor):
            if images.dim() != 4 or images.shape[-1] != 3:
                raise ShapeError(f"images: expected shape [B, H, W, 3], got "
                                 f"{list(images.shape)}")
            batch = _as_float(images, "images")
            if images.shape[0] == 0:
                raise ShapeError("images: expected at least one image, got shape "
                                 f"{list(images.shape)}")
            raw = [batch]
            batch = self._prepare(batch)
        else:
            images = list(images)
            if not images:
                raise ShapeError("images: expected at least one image, got an empty sequence")
            white = bool((self.state.get("data") or {}).get("white_background", True))
            raw = [_read_image(x, white)[None] for x in images]
            batch = torch.cat([self._prepare(x) for x in raw], 0)
        with torch.no_grad():
            pose12 = self.apr(batch).pose.double().cpu()
        c2w = self._pose12_to_c2w(pose12)
        converged: list[bool | None] = [None] * c2w.shape[0]
        if iters != 0:
            from .camera import Intrinsics
            from .refine import RefineOptions
            from .refine import refine as _refine

            if self._refine_k is None:
                raise CheckpointError(f"{self.checkpoint}: refine: the checkpoint's state has "
                                      "no intrinsics (the camera to render)")
            model, settings = self._refiner()
            fx, fy, cx, cy = self._refine_k
            w, h = self.refine_size
            photos = batch if self.refine_size == self.image_size else \
                torch.cat([self._prepare(x, self.refine_size) for x in raw], 0)
            opts = refine_options if refine_options is not None else RefineOptions()
            kw: dict[str, Any] = {} if iters is None else {"iterations": iters}
            out = _refine(model, photos, Intrinsics(fx, fy, cx, cy, w, h), c2w.float(),
                          settings, options=opts, **kw)
            c2w, converged = out.c2w.double().cpu(), list[bool | None](out.converged)
        world = self.state["world"]
        dataset = _core.data_world_map(c2w, world["average_c2w"], world["scale"],
                                       to_dataset=True)
        return [Pose(p, converged=c) for p, c in zip(dataset, converged)]

    def localize(self, image, *, refine: bool | int = False, refine_options=None) -> Pose:
        """The pose of one image: a path or a tensor ``[H, W, 3]`` (``refine``: as
        :meth:`localize_batch`)."""
        return self.localize_batch([image], refine=refine, refine_options=refine_options)[0]
