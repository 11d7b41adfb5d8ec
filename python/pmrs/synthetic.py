"""The built-in synthetic scene (``pm-data``'s ``synthetic`` module).

A textured room rendered **exactly** by analytic ray tracing (no NeRF, no sampling), with seeded
camera trajectories through it that can be written to disk in the 7-Scenes format. It is the
default scene of ``make demo`` and a ground truth for tests: colour and depth of every pixel
are known in closed form.

The scene (metres, world y up, floor at ``y = 0``) is the inside of the box
``[-2, 2] x [0, 2.5] x [-1.5, 1.5]`` (:data:`ROOM_MIN`, :data:`ROOM_MAX`); each face has its own
procedural texture (checkerboards, stripes, rings; no two alike), and it holds three boxes and
two spheres (:data:`SURFACES` lists the surface names by id). Colour is the texture colour times
a fixed half-Lambert shading factor in ``[0.6, 1]``; there are no shadows.

Conventions, as in :mod:`pmrs.camera`:

* ``c2w`` is camera-to-world, ``[B, 3, 4]`` or ``[B, 4, 4]``, **OpenGL** camera axes (x right,
  y up, looking along -z); rays go through pixel centres ``(j + 0.5, i + 0.5)``.
* ``depth`` is the Euclidean distance along each pixel's unit ray to the first hit; ``z`` depth
  is the distance along the optical axis (what 7-Scenes' depth images hold). A ray that hits
  nothing (only possible from outside the room) has colour 0 and depth 0.
* Datasets are written as 7-Scenes stores them: ``seq-XX/frame-XXXXXX.{color.png, depth.png,
  pose.txt}`` (8-bit RGB; 16-bit z-depth in millimetres with 65535 for no hit; the 4x4
  ``c2w`` with **OpenCV** camera axes), ``TrainSplit.txt``/``TestSplit.txt`` (``sequenceN``
  lines), plus ``scene.json`` with ``fx, fy, cx, cy, width, height``. Training sequences are
  loops round the room's vertical axis at different radii and heights; the test sequences
  follow a different (three-lobed) path, like 7-Scenes' separate test sequences.

Example::

    from pmrs import synthetic
    K = synthetic.default_intrinsics()                      # 160 x 120, 60 deg horizontal FOV
    ds = synthetic.write_dataset("data/synthetic", seed=0)  # 3 x 100 training, 100 test frames
    rgb, depth = synthetic.render(ds.test_c2w[:4], ds.intrinsics)  # [4,120,160,3], [4,120,160]
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Union

import torch

from . import _core
from ._core import Intrinsics
from .errors import InvalidValueError

__all__ = [
    "ROOM_MIN",
    "ROOM_MAX",
    "SURFACES",
    "SyntheticDataset",
    "default_intrinsics",
    "render",
    "generate",
    "write_dataset",
]

_ROOM = _core.synthetic_room()

ROOM_MIN: tuple[float, float, float] = tuple(_ROOM["room_min"])  # type: ignore[assignment]
"""Lower corner of the room, metres: ``(-2.0, 0.0, -1.5)``."""

ROOM_MAX: tuple[float, float, float] = tuple(_ROOM["room_max"])  # type: ignore[assignment]
"""Upper corner of the room, metres: ``(2.0, 2.5, 1.5)``."""

SURFACES: tuple[str, ...] = tuple(_ROOM["surfaces"])
"""Surface names by id: the six room faces (``floor``, ``ceiling``, ``wall_west`` (x = -2),
``wall_east`` (x = 2), ``wall_north`` (z = -1.5), ``wall_south`` (z = 1.5)), then the objects
(``crate``, ``bench``, ``cabinet``, ``ball``, ``globe``)."""

PathLike = Union[str, "os.PathLike[str]"]


@dataclass(frozen=True)
class SyntheticDataset:
    """Summary of a generated (and possibly written) synthetic dataset."""

    root: Path | None
    """Folder it was written to (``None`` for :func:`generate`)."""
    intrinsics: Intrinsics
    """Intrinsics of every frame."""
    seed: int
    """Seed it was generated with."""
    frames_per_sequence: int
    """Frames in each sequence."""
    train_sequences: list[str]
    """Training sequence folders, ``seq-01``, ... (7-Scenes ``sequence1``, ...)."""
    test_sequences: list[str]
    """Test sequence folders, numbered after the training ones."""
    train_names: list[str]
    """Training frame names, ``seq-01/frame-000000``, ..., in order."""
    test_names: list[str]
    """Test frame names, in order."""
    train_image_paths: list[Path]
    """Colour images of the training frames (relative to the root for :func:`generate`)."""
    test_image_paths: list[Path]
    """Colour images of the test frames."""
    train_c2w: torch.Tensor
    """Training poses ``[N_train, 4, 4]`` float64, camera-to-world, OpenGL camera axes."""
    test_c2w: torch.Tensor
    """Test poses ``[N_test, 4, 4]`` float64, camera-to-world, OpenGL camera axes."""


def _dataset(d: dict) -> SyntheticDataset:
    return SyntheticDataset(
        root=None if d["root"] is None else Path(d["root"]),
        intrinsics=d["intrinsics"],
        seed=d["seed"],
        frames_per_sequence=d["frames_per_sequence"],
        train_sequences=list(d["train_sequences"]),
        test_sequences=list(d["test_sequences"]),
        train_names=list(d["train_names"]),
        test_names=list(d["test_names"]),
        train_image_paths=[Path(p) for p in d["train_image_paths"]],
        test_image_paths=[Path(p) for p in d["test_image_paths"]],
        train_c2w=d["train_c2w"],
        test_c2w=d["test_c2w"],
    )


def default_intrinsics(width: int = 160, height: int = 120, fov_x_deg: float = 60.0) -> Intrinsics:
    """Square-pixel intrinsics with a centred principal point and the given horizontal field of
    view (degrees): ``f = 0.5 W / tan(0.5 fov_x)``. The default, 160 x 120 at 60 degrees, has
    ``fx = fy = 138.56``, ``cx = 80``, ``cy = 60``."""
    return _core.synthetic_intrinsics(width, height, fov_x_deg)


def render(
    c2w: torch.Tensor,
    intrinsics: Intrinsics | None = None,
    *,
    depth: Literal["euclidean", "z"] = "euclidean",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Render the synthetic room exactly from each pose.

    Args:
        c2w: camera-to-world poses ``[B, 3, 4]`` or ``[B, 4, 4]`` (any float dtype, cpu or
            cuda), OpenGL camera axes. Their rotation is used as given.
        intrinsics: camera intrinsics (default :func:`default_intrinsics`).
        depth: ``"euclidean"`` (distance along the unit ray, the default) or ``"z"`` (distance
            along the optical axis).

    Returns:
        ``(rgb, depth)``: ``rgb`` ``[B, H, W, 3]`` float32 in ``[0, 1]`` and ``depth``
        ``[B, H, W]`` float32 metres (0 where a ray hits nothing), on ``c2w``'s device. Row 0 is
        the top of the image.

    Raises:
        pmrs.ShapeError: ``c2w`` is not ``[B, 3, 4]``/``[B, 4, 4]`` (the message starts with
            ``c2w:``); pmrs.DTypeError / pmrs.InvalidValueError for a non-float or non-finite
            ``c2w``; pmrs.InvalidValueError for an unknown ``depth``.
    """
    if depth not in ("euclidean", "z"):
        raise InvalidValueError(f"depth: expected 'euclidean' or 'z', got {depth!r}")
    if intrinsics is None:
        intrinsics = default_intrinsics()
    rgb, euclid, z = _core.synthetic_render(c2w, intrinsics)
    return rgb, (euclid if depth == "euclidean" else z)


def generate(
    seed: int = 0,
    width: int = 160,
    height: int = 120,
    *,
    fov_x_deg: float = 60.0,
    intrinsics: Intrinsics | None = None,
    train_sequences: int = 3,
    test_sequences: int = 1,
    frames_per_sequence: int = 100,
    jitter_m: float = 0.05,
    jitter_deg: float = 3.0,
) -> SyntheticDataset:
    """The dataset's trajectories and frame names without rendering or writing anything.

    Same arguments and the same (deterministic) poses as :func:`write_dataset`; image paths are
    relative to the dataset root and ``root`` is ``None``.
    """
    return _dataset(
        _core.synthetic_generate(
            seed=seed,
            intrinsics=intrinsics,
            width=width,
            height=height,
            fov_x_deg=fov_x_deg,
            train_sequences=train_sequences,
            test_sequences=test_sequences,
            frames_per_sequence=frames_per_sequence,
            jitter_m=jitter_m,
            jitter_deg=jitter_deg,
        )
    )


def write_dataset(
    dir: PathLike,
    seed: int = 0,
    width: int = 160,
    height: int = 120,
    *,
    fov_x_deg: float = 60.0,
    intrinsics: Intrinsics | None = None,
    train_sequences: int = 3,
    test_sequences: int = 1,
    frames_per_sequence: int = 100,
    jitter_m: float = 0.05,
    jitter_deg: float = 3.0,
) -> SyntheticDataset:
    """Render the synthetic dataset and write it to ``dir`` in the 7-Scenes format.

    ``dir`` is created if needed; files of the same names are overwritten. Frames are rendered
    and encoded in parallel (GIL released). Everything is deterministic in ``seed``.

    Args:
        dir: output folder.
        seed: seed of the trajectories' start angles and jitter.
        width, height: image size in pixels (principal point centred, square pixels).
        fov_x_deg: horizontal field of view in degrees.
        intrinsics: full intrinsics; when given they take precedence over ``width``,
            ``height`` and ``fov_x_deg``.
        train_sequences: number of training sequences (``seq-01`` ...; at least 1).
        test_sequences: number of test sequences, numbered after them (at least 1; at most 99
            sequences in all).
        frames_per_sequence: frames per sequence (one loop each).
        jitter_m: bound of the smooth positional jitter per axis, metres, in ``[0, 0.1]``.
        jitter_deg: bound of the smooth roll/pitch/yaw jitter, degrees, in ``[0, 10]``.

    Returns:
        A :class:`SyntheticDataset` with ``root = Path(dir)``, the frame names, colour image
        paths under ``dir`` and the OpenGL ``c2w`` of every frame (the pose files hold the same
        poses with OpenCV camera axes).

    Raises:
        pmrs.InvalidValueError: an argument is out of range (the message names it).
        pmrs.DatasetError: a file could not be written.
    """
    return _dataset(
        _core.synthetic_write_dataset(
            os.fspath(dir),
            seed=seed,
            intrinsics=intrinsics,
            width=width,
            height=height,
            fov_x_deg=fov_x_deg,
            train_sequences=train_sequences,
            test_sequences=test_sequences,
            frames_per_sequence=frames_per_sequence,
            jitter_m=jitter_m,
            jitter_deg=jitter_deg,
        )
    )
