"""``[data]``: which scene to train on and how to load it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from ..data import KINDS as _KINDS
from ._base import NON_EMPTY, Rule, Section, ge, one_of

DATA_KINDS: tuple[str, ...] = _KINDS
"""Valid values of ``data.kind`` (the loaders of :func:`pmrs.data.load_scene`)."""

EVAL_SPLITS: tuple[str, ...] = ("test_or_val", "val", "test")
"""Valid values of ``data.eval_split``."""


@dataclass(frozen=True)
class DataConfig(Section):
    """``[data]``: which scene to train on and how to load it (see :func:`pmrs.data.load_scene`)."""

    _name: ClassVar[str] = "data"
    _rules: ClassVar[dict[str, Rule]] = {
        "kind": one_of(DATA_KINDS),
        "root": NON_EMPTY,
        "downsample": ge(1),
        "eval_split": one_of(EVAL_SPLITS),
        "world_dir": NON_EMPTY,
        "cache_dir": NON_EMPTY,
        "max_eval_images": ge(1),
    }

    kind: str = "synthetic"
    """Dataset loader: one of :data:`DATA_KINDS`. ``"synthetic"`` is the built-in synthetic
    room, generated into ``root`` if that folder has no scene yet."""
    root: str = "out/builtin/dataset"
    """The scene folder (relative paths are relative to the current directory)."""
    downsample: int = 1
    """Integer image downsampling factor (>= 1, area filter); intrinsics follow."""
    white_background: bool = True
    """Composite RGBA images on white (else black)."""
    eval_split: str = "test_or_val"
    """Held-out split of ``transforms`` datasets: ``"test_or_val"``, ``"val"`` or ``"test"``."""
    world_dir: str | None = None
    """Folder where the automatic world set-up is stored and looked up (None: ``root``; use
    another folder for read-only datasets)."""
    max_eval_images: int = 8
    """Number of held-out views (>= 1) rendered at each evaluation, for PSNR and pose error."""
    hold_out_val: bool = False
    """Train the NeRF without the APR's validation frames (every ``apr.val_stride``-th training
    frame), so that they are novel views to the NeRF-P as the test frames are: validation then
    measures refinement and the PoseMap terms on views the NeRF has not seen (it renders its
    training views better than novel ones, which flatters both), at the cost of those
    frames' supervision."""
    cache_images: bool = True
    """Keep the training images once decoded (each is decoded when a step first reads it);
    false: decode them on every read (memory bounded, decoding repeated)."""
    cache_dir: str | None = None
    """Where the ranks of a distributed run on one machine keep the decoded training images
    and cached renders, in one shared memory-mapped file per machine (:mod:`pmrs.store`;
    None: the system's temporary folder). A local disk or ``/dev/shm``, not a network file
    system. One process keeps them in its memory."""
