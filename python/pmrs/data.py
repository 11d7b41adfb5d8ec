"""Datasets and scenes (the ``pm-data`` crate: one loader, ``pm_data::load_scene``).

One internal convention: camera-to-world poses with **OpenGL camera axes** (x right, y up,
looking along -z), in the dataset's own units (metres for 7-Scenes and Cambridge). Loaders
convert datasets stored with OpenCV axes. Images are decoded in Rust, on demand (optionally
cached), RGBA composited on white, downsampled with an area filter and undistorted where the
dataset gives OpenCV distortion.

The automatic **world set-up** (``world=True``) re-centres on the average training pose and
scales the scene into the NeRF's sampling bounds (``c2w`` items are then in the NeRF world;
``c2w_dataset`` keeps dataset units, and metrics are always computed in dataset units). It is
stored next to the dataset as ``pmrs_world.json`` when the folder is writable; ``world_file``
overrides it.

Example::

    scene = pmrs.data.load_scene("transforms", "../shared/data/lego", downsample=8)
    item = scene.train[0]            # {'image': [100, 100, 3], 'c2w': [4, 4], ...}
    unlabelled, test = pmrs.data.split_unlabelled(scene.test, fraction=0.5, seed=0)
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from . import _core
from ._core import PosedImages, UnlabelledImages
from .errors import ConfigError, DatasetError, check_int

__all__ = ["KINDS", "Scene", "PosedImages", "UnlabelledImages", "load_scene", "split_unlabelled"]

KINDS: tuple[str, ...] = tuple(_core.data_kinds())
"""The dataset kinds of :func:`load_scene` (defined once, in Rust: ``pm_data::KINDS``)."""


@dataclass(frozen=True)
class Scene:
    """A loaded scene: posed training and test images and the world set-up."""

    kind: str
    root: str
    train: PosedImages
    test: PosedImages
    world: dict[str, Any] | None
    """``average_c2w``, ``scale``, ``near``, ``far`` (NeRF units), or None without a set-up."""
    world_file: str | None
    """The set-up file that was read or written, if any."""

    def to_dataset(self, c2w_nerf):
        """Map NeRF-world poses ``[B, 3|4, 4]`` back to dataset units (float64 ``[B, 4, 4]``),
        e.g. an APR's predictions before computing metrics."""
        return self._map(c2w_nerf, True)

    def to_nerf(self, c2w_dataset):
        """Map dataset poses ``[B, 3|4, 4]`` into the NeRF world (float64 ``[B, 4, 4]``)."""
        return self._map(c2w_dataset, False)

    def _map(self, c2w, to_dataset: bool):
        if self.world is None:
            raise ConfigError("world: this scene was loaded with world=False")
        return _core.data_world_map(c2w, self.world["average_c2w"], self.world["scale"],
                                    to_dataset=to_dataset)


def load_scene(
    kind: str,
    root: str | os.PathLike[str],
    *,
    downsample: int = 1,
    white_background: bool = True,
    world: bool = True,
    world_file: str | os.PathLike[str] | None = None,
    world_dir: str | os.PathLike[str] | None = None,
    eval_split: str = "test_or_val",
    cache: int = 0,
    train_every: int | None = None,
    test_every: int | None = None,
    images_dir: str | os.PathLike[str] | None = None,
    holdout_every: int | None = None,
) -> Scene:
    """Load a scene folder.

    Args:
        kind: one of :data:`KINDS` (``"nerf"`` and ``"instant-ngp"`` are aliases of
            ``"transforms"``): ``"transforms"`` (NeRF-synthetic / instant-ngp
            ``transforms_*.json``), ``"7scenes"`` (Microsoft 7-Scenes; also any folder in that
            layout with a ``scene.json`` of intrinsics), ``"synthetic"`` (the built-in
            synthetic scene: the 7-Scenes layout, every frame),
            ``"cambridge"`` (Cambridge Landmarks, original or DSAC*/ACE layout, auto-detected),
            ``"colmap"`` (a COLMAP sparse model, text or binary, in ``root/sparse`` or ``root``;
            images in ``root/images`` or ``images_dir``).
        root: the scene folder.
        downsample: integer image downsampling factor (area filter); intrinsics follow.
        white_background: composite RGBA images on white (else black).
        world: attach the automatic world set-up (see the module docs).
        world_file: an explicit world set-up JSON file, overriding the automatic one.
        world_dir: where the automatic set-up is stored and looked up (default: ``root``; use
            another folder for read-only datasets); created when missing.
        eval_split: for ``transforms``: ``"test_or_val"``, ``"val"`` or ``"test"``.
        cache: keep up to this many decoded images in memory per split (0: decode every time).
        train_every, test_every: subsampling of 7-Scenes / Cambridge / synthetic splits
            (defaults: the paper's: 7-Scenes every 5th training frame, 10th above 2000 frames;
            Cambridge every 2nd; test every frame; synthetic every frame).
        images_dir: COLMAP's image folder.
        holdout_every: COLMAP has no split: every k-th image (default 8) is held out as test.

    Raises:
        pmrs.PmFileNotFoundError: a file is missing (the message names it).
        pmrs.DatasetError: a file is malformed (the message names the file and line).
    """
    if world and world_dir is not None and world_file is None:
        # An explicit folder for the set-up is created (it used to be silently not written).
        try:
            Path(world_dir).mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise DatasetError(f"world_dir: cannot create {world_dir}: {e}") from e
    check_int("downsample", downsample, 1)
    check_int("cache", cache, 0)
    for name, v in (("train_every", train_every), ("test_every", test_every),
                    ("holdout_every", holdout_every)):
        check_int(name, v, 1, optional=True)
    train, test, wfile = _core.data_load_scene(
        kind, os.fspath(root), downsample=downsample, white_background=white_background,
        world=world, world_file=None if world_file is None else os.fspath(world_file),
        world_dir=None if world_dir is None else os.fspath(world_dir),
        eval_split=eval_split, cache=cache, train_every=train_every, test_every=test_every,
        images_dir=None if images_dir is None else os.fspath(images_dir),
        holdout_every=holdout_every,
    )
    return Scene(kind, os.fspath(root), train, test, train.world, wfile)


def split_unlabelled(
    test: PosedImages, fraction: float, seed: int = 0
) -> tuple[UnlabelledImages, PosedImages]:
    """Split a validation/test set into an unlabelled part (about ``fraction`` of it; the paper
    uses 0.1 indoors and 0.5 outdoors) whose poses are dropped in Rust, and the remaining
    labelled part. Both keep dataset order; the draw is seeded."""
    check_int("seed", seed, 0)
    return _core.data_split_unlabelled(test, fraction, seed)
