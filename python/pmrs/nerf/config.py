"""Configuration of ``pmrs nerf train --config FILE``: a TOML file, read into frozen dataclasses.

Training runs in two stages:

* **stage 1** trains NeRF-H, the colour NeRF (DFNet's histogram-conditioned NeRF-W variant:
  per-image appearance embedding, optional transient head);
* **stage 2** trains NeRF-P, the pose-feature branch, and the pose decoder, on training poses
  and RVS-perturbed training poses (random view synthesis, :mod:`pmrs.rvs`).

A configuration is built in layers, each overriding the one before::

    defaults  <-  preset  <-  the file's values  <-  command-line overrides

The preset comes from ``load_config(..., preset=...)`` (``--preset``) or else from a top-level
``preset = "..."`` key in the file; see :data:`PRESETS`. Overrides are ``"dotted.key=value"``
strings (``--set stage1.steps=100``); values are read as TOML values where they parse
(``100``, ``0.5``, ``false``, ``"text"``), else as bare strings (``data.root=data/chess``); for
string fields the text is always taken as the string. TOML has no null: for an optional field
the strings ``"none"`` / ``"null"`` (any case) mean None, in the file and in overrides alike
(``render.background = "none"``, ``--set data.world_dir=none``).

Checking is strict: an unknown key, a value of the wrong type (an integer field does not accept
``1.0`` or ``true``; a float field accepts an integer) or a value out of range raises
:class:`pmrs.errors.ConfigError` naming the dotted key, e.g.
``stage1.lr: expected a number > 0, got -1`` or
``stage1.stepz: unknown key; did you mean 'steps'? valid keys of [stage1]: steps, ...``.

Units: lengths in ``render`` are NeRF-world units (after the dataset's world set-up, see
:mod:`pmrs.data`); RVS translations are dataset units (metres for 7-Scenes and Cambridge);
angles are degrees; ``steps`` count optimiser steps.

A complete file (these are the defaults, i.e. DFNet's numbers; every key is written out):

.. code-block:: toml

    # preset = "quick"            # start from a preset (see PRESETS); omit for the defaults
    run_dir = "runs/nerf"         # checkpoints, logs, renders; relative to the current dir
    seed = 0
    device = "auto"               # "auto" (cuda if available), "cpu", "cuda", "cuda:N"

    [data]
    kind = "synthetic"            # synthetic | transforms | 7scenes | cambridge | colmap
    root = "out/builtin/dataset"  # "synthetic": the built-in scene is generated here if missing
    downsample = 1                # integer image downsampling factor
    white_background = true       # composite RGBA images on white (else black)
    eval_split = "test_or_val"    # transforms datasets: test_or_val | val | test
    # world_dir = "out/world"     # where the world set-up is stored (default: root)
    max_eval_images = 8           # held-out views rendered for PSNR / pose error
    cache_images = true           # keep decoded images in memory

    [model]                       # NeRF-H
    width = 128                   # hidden units of the MLP (even)
    depth = 8                     # hidden layers
    skip = 4                      # layer that re-reads the encoded position (0: none)
    pos_freqs = 10                # positional-encoding frequencies of x
    dir_freqs = 4                 # positional-encoding frequencies of the view direction
    appearance_dim = 48           # appearance embedding size
    histogram_bins = 10           # colour-histogram bins per channel (appearance input)
    transient = true              # NeRF-W transient head
    transient_dim = 16            # transient embedding size
    pose_feature_dim = 256        # NeRF-P feature channels
    field = "mlp"                 # "mlp" (NeRF-H MLPs) | "hash" (instant-NGP field)
    hash_levels = 16              # hash field: encoding levels
    hash_log2_table_size = 19     # hash field: log2 of the table size per level
    hash_features_per_level = 2
    hash_base_resolution = 16
    hash_max_resolution = 2048
    hash_bound = 1.0              # hash field: half-size of the encoded cube, NeRF units
    occupancy_resolution = 64     # hash field: occupancy-grid cells per side
    hash_pose_freqs = 3           # hash field: pose-branch positional frequencies

    [render]
    # near = 0.5                  # NeRF units; default: from the dataset's world set-up
    # far = 6.0
    n_coarse = 64                 # stratified samples per ray
    n_fine = 64                   # importance samples per ray (0: coarse only)
    background = 1.0              # grey level behind the scene; "none": no background
    chunk = 8192                  # rays per forward pass
    posemap_stride = 0            # pixel stride of the PoseMap; 0: from the image size
    march_steps = 0               # hash field: ray-marching steps; 0: n_coarse + n_fine
    min_transmittance = 1e-4      # hash field: stop a ray below this transmittance

    [stage1]                      # NeRF-H colour training
    steps = 50000
    batch_rays = 1024
    lr = 5e-4                     # decays exponentially to lr_final over the steps
    lr_final = 5e-5
    lambda_u = 0.01               # transient sparsity weight (NeRF-W)
    log_every = 50
    eval_every = 5000
    checkpoint_every = 2500
    occupancy_every = 16          # hash field: steps between occupancy-grid updates
    occupancy_decay = 0.95
    occupancy_threshold = 0.01

    [stage2]                      # NeRF-P pose branch + pose decoder
    steps = 10000
    batch_poses = 8
    perturbed_fraction = 0.5      # share of each batch drawn as RVS-perturbed poses
    perturb_trans_m = 0.2         # RVS translation bound, dataset units (metres)
    perturb_rot_deg = 10.0        # RVS rotation bound, degrees
    lr = 1e-4
    lr_final = 1e-5
    log_every = 50
    eval_every = 1000
    checkpoint_every = 1000

    [apr]                         # APRNet / PMNet (pmrs apr train)
    experiment = 4                # 1 no PoseMap | 2 + L_posemap | 3 + PoseMap in RVS | 4 PMNet
    seed = 0                      # added to the run's seed (APR init, batches, RVS draws)
    steps = 20000
    batch_size = 8
    lr = 1e-4
    lr_final = 1e-5
    feature_dim = 128             # channels of each DFNet feature level
    feature_stride = 2
    backbone = "compact"          # compact | vgg16_bn | vgg16
    # backbone_weights = "vgg16.safetensors"  # from pmrs weights import-vgg16
    w_pose = 1.0
    w_image = 0.1
    w_posemap = 1.0
    w_rvs = 1.0
    w_rvs_posemap = 1.0
    triplet_margin = 0.5          # on the cosine distance, in [0, 2]
    max_grad_ratio = 0.5          # each auxiliary term's gradient <= this x L_pose's; 0: off
    render_downsample = 1         # renders for L_image / RVS at 1/k resolution
    image_pairs = 0               # real/rendered pairs of L_image; 0: the whole batch
    posemap_start = 0.25          # share of the steps before the PoseMap terms switch on
    grad_clip = 10.0
    rvs_pool = 32
    rvs_refresh_every = 200
    rvs_batch = 4
    # rvs_trans_m = 0.2           # default: stage2.perturb_trans_m
    # rvs_rot_deg = 10.0          # default: stage2.perturb_rot_deg
    train_fraction = 1.0
    val_stride = 10               # every k-th training frame validates (model selection)
    unlabelled_fraction = 0.1     # share of the test split PMNet_ud sees without poses
    log_every = 25
    eval_every = 500
    checkpoint_every = 500
    run_name = "apr"

    [finetune]                    # PMNet_ud (pmrs apr finetune)
    experiment = 6                # 5 L_image | 6 L_image + L_posemap
    steps = 2000
    batch_size = 1
    lr = 1e-5
    w_image = 1.0
    w_posemap = 1.0
    w_pose = 1.0                  # L_pose anchor on labelled training images
    pose_batch = 8
    init = "apr"                  # the APR run to start from
    select = "last"               # last | val
    log_every = 25
    eval_every = 250
    checkpoint_every = 250
    run_name = "apr_ud"

Example::

    from pmrs.nerf import config
    cfg = config.load_config("my.toml", preset="quick", overrides=["stage1.steps=100"])
    cfg = config.replace(cfg, **{"render.near": 0.5})
    config.save_config(cfg, "runs/quick/config.toml")   # load_config() of it == cfg
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import errno
import math
import os
import re
import tomllib
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import tomli_w

from ..data import KINDS as _DATA_KINDS
from ..errors import ArgumentTypeError, ConfigError, PmFileNotFoundError
from ..run import write_atomic

__all__ = [
    "DATA_KINDS",
    "EVAL_SPLITS",
    "PRESETS",
    "DataConfig",
    "ModelConfig",
    "RenderConfig",
    "Stage1Config",
    "Stage2Config",
    "AprConfig",
    "FinetuneConfig",
    "TrainConfig",
    "config_from_dict",
    "config_to_dict",
    "default_config",
    "load_config",
    "posemap_stride_for",
    "preset_names",
    "replace",
    "save_config",
]

DATA_KINDS: tuple[str, ...] = _DATA_KINDS
"""Valid values of ``data.kind`` (the loaders of :func:`pmrs.data.load_scene`)."""

EVAL_SPLITS: tuple[str, ...] = ("test_or_val", "val", "test")
"""Valid values of ``data.eval_split``."""

_NONE_WORDS = ("none", "null")
_DEVICE_RE = re.compile(r"auto|cpu|cuda(:[0-9]+)?")
_SEED_MAX = 2**63 - 1  # TOML integers are signed 64-bit


# --------------------------------------------------------------------------------------------
# Checking helpers
# --------------------------------------------------------------------------------------------


def _fmt(value: Any) -> str:
    """A value as written in messages: integer-valued floats without ``.0`` (``-1``)."""
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e16:
        return str(int(value))
    return repr(value)


def _got(value: Any) -> str:
    return f"{_fmt(value)} ({type(value).__name__})"


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    """``X | None`` -> ``(X, True)``; ``X`` -> ``(X, False)``."""
    args = typing.get_args(tp)
    if args and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1:
            return rest[0], True
    return tp, False


_TYPE_WORDS = {int: "an integer", float: "a number", str: "a string", bool: "a boolean"}


def _coerce(key: str, value: Any, tp: Any) -> Any:
    """Type-check ``value`` for a field of annotation ``tp``; return it normalised.

    Ints are accepted for floats (and become floats); ``"none"``/``"null"`` become None for
    optional fields; bool is never an int.
    """
    base, optional = _unwrap_optional(tp)
    if optional:
        if value is None:
            return None
        if isinstance(value, str) and value.strip().lower() in _NONE_WORDS:
            return None
    what = _TYPE_WORDS[base] + (" or none" if optional else "")
    if base is bool:
        if isinstance(value, bool):
            return value
    elif base is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return int(value)
    elif base is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            value = float(value)
            if not math.isfinite(value):
                raise ConfigError(f"{key}: expected a finite number, got {_fmt(value)}")
            return value
    elif base is str:
        if isinstance(value, str):
            return value
    else:  # pragma: no cover - a schema bug
        raise TypeError(f"{key}: unsupported field type {tp!r}")
    if value is None:
        raise ConfigError(f"{key}: expected {what}, got none (this field is not optional)")
    raise ConfigError(f"{key}: expected {what}, got {_got(value)}")


# A rule is (predicate, description of what is expected); it sees the normalised, non-None value.
_Rule = tuple[Callable[[Any], bool], str]


def _ge(lo: float, what: str = "an integer") -> _Rule:
    return (lambda v: v >= lo), f"{what} >= {_fmt(lo)}"


def _gt(lo: float, what: str = "a number") -> _Rule:
    return (lambda v: v > lo), f"{what} > {_fmt(lo)}"


def _within(lo: float, hi: float, what: str = "a number") -> _Rule:
    return (lambda v: lo <= v <= hi), f"{what} in [{_fmt(lo)}, {_fmt(hi)}]"


def _one_of(choices: Sequence[str]) -> _Rule:
    return (lambda v: v in choices), "one of " + ", ".join(repr(c) for c in choices)


_NON_EMPTY: _Rule = ((lambda v: v.strip() != ""), "a non-empty string")


def _field_types(cls: type) -> dict[str, Any]:
    cached = _TYPES_CACHE.get(cls)
    if cached is None:
        hints = typing.get_type_hints(cls)
        cached = {f.name: hints[f.name] for f in dataclasses.fields(cls)}
        _TYPES_CACHE[cls] = cached
    return cached


_TYPES_CACHE: dict[type, dict[str, Any]] = {}


class _Section:
    """Shared checking of the five section dataclasses (``[data]``, ``[model]``, ...)."""

    def _normalised(self) -> dict[str, Any]:
        prefix = _SECTION_NAME[type(self)] + "."
        out = {}
        for name, tp in _field_types(type(self)).items():
            value = _coerce(prefix + name, getattr(self, name), tp)
            rule = _RULES[type(self)].get(name)
            if rule is not None and value is not None:
                ok, what = rule
                if not ok(value):
                    raise ConfigError(f"{prefix}{name}: expected {what}, got {_fmt(value)}")
            out[name] = value
        return out

    def __post_init__(self) -> None:
        for name, value in self._normalised().items():
            object.__setattr__(self, name, value)
        self._cross_check()

    def _cross_check(self) -> None:
        """Checks that involve several fields (run after the per-field ones)."""

    def validate(self) -> None:
        """Re-check every field; raise :class:`ConfigError` naming the dotted key if one is bad."""
        self._normalised()
        self._cross_check()


# --------------------------------------------------------------------------------------------
# The configuration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DataConfig(_Section):
    """``[data]``: which scene to train on and how to load it (see :func:`pmrs.data.load_scene`)."""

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
    cache_images: bool = True
    """Keep decoded images in memory (else decode them on every use)."""


@dataclass(frozen=True)
class ModelConfig(_Section):
    """``[model]``: the NeRF-H / NeRF-P architecture (DFNet's defaults)."""

    width: int = 128
    """Hidden units per MLP layer (even, >= 2)."""
    depth: int = 8
    """Number of hidden layers of the density MLP (>= 1)."""
    skip: int = 4
    """Layer after which the encoded position is concatenated again: 0 for none, else in
    ``[1, depth - 1]``."""
    pos_freqs: int = 10
    """Positional-encoding frequencies of the 3-d position (0..30)."""
    dir_freqs: int = 4
    """Positional-encoding frequencies of the view direction (0..30)."""
    appearance_dim: int = 48
    """Size of the per-image appearance embedding (>= 1)."""
    histogram_bins: int = 10
    """Colour-histogram bins per channel fed to the appearance encoder (>= 1)."""
    transient: bool = True
    """Add the NeRF-W transient head (uncertainty + transient colour) for cluttered scenes."""
    transient_dim: int = 16
    """Size of the transient embedding (>= 1; unused without ``transient``)."""
    pose_feature_dim: int = 256
    """Channels of NeRF-P's pose features, i.e. of the rendered pose-feature map (>= 1)."""
    field: str = "mlp"
    """``"mlp"``: DFNet's NeRF-H MLPs (coarse + fine); ``"hash"``: one instant-NGP field
    (multiresolution hash encoding, small MLPs of ``width`` units, occupancy grid). The hash
    field ignores ``depth``, ``skip`` and ``pos_freqs``."""
    hash_levels: int = 16
    """Hash field: levels of the encoding (1..32)."""
    hash_log2_table_size: int = 19
    """Hash field: at most 2^this entries per level (10..24)."""
    hash_features_per_level: int = 2
    """Hash field: features per entry (1..8)."""
    hash_base_resolution: int = 16
    """Hash field: resolution of the coarsest level (>= 2)."""
    hash_max_resolution: int = 2048
    """Hash field: resolution of the finest level (>= hash_base_resolution)."""
    hash_bound: float = 1.0
    """Hash field: the grids cover the box [-hash_bound, hash_bound]^3 of the NeRF world
    (the field is empty outside)."""
    occupancy_resolution: int = 64
    """Hash field: cells per side of the occupancy grid (4..256)."""
    hash_pose_freqs: int = 3
    """Hash field: frequencies of a positional encoding of the position appended to the pose
    branch's input (0..16; 0: the density MLP's hidden layer alone). Low frequencies give the
    PoseMap smooth, position-aware features; on the built-in room 3 decoded rotations best."""

    def _cross_check(self) -> None:
        if self.skip != 0 and not 1 <= self.skip <= self.depth - 1:
            allowed = "0 (no skip)" if self.depth < 2 else (
                f"0 (no skip) or an integer in [1, depth - 1] = [1, {self.depth - 1}]"
            )
            raise ConfigError(f"model.skip: expected {allowed}, got {self.skip}")
        if self.hash_max_resolution < self.hash_base_resolution:
            raise ConfigError(
                f"model.hash_max_resolution: expected >= model.hash_base_resolution "
                f"({self.hash_base_resolution}), got {self.hash_max_resolution}")


@dataclass(frozen=True)
class RenderConfig(_Section):
    """``[render]``: volume rendering along rays."""

    near: float | None = None
    """Near bound of the rays, NeRF-world units (>= 0; None: from the dataset's world set-up)."""
    far: float | None = None
    """Far bound of the rays, NeRF-world units (> near; None: from the world set-up)."""
    n_coarse: int = 64
    """Stratified samples per ray (>= 3)."""
    n_fine: int = 64
    """Importance (hierarchical) samples per ray (>= 0; 0 renders the coarse samples only)."""
    background: float | None = 1.0
    """Grey level in [0, 1] blended with the transmittance left at the far bound (1.0: white);
    None: no background (the leftover transmittance contributes nothing, as on black)."""
    chunk: int = 8192
    """Rays per forward pass when rendering images (>= 1; bounds memory, not results)."""
    posemap_stride: int = 0
    """Pixel stride at which NeRF-P's pose-feature map (the PoseMap) is rendered: >= 1, or 0
    for a stride chosen from the image size, ``clamp(min(H, W) // 8, 1, 16)`` (see
    :func:`posemap_stride_for`): the paper's 16 for 240x427 images (a 15x26 PoseMap), 6 for
    50x50 (8x8 instead of a 3x3 grid at stride 16)."""
    march_steps: int = 0
    """Hash field: uniform ray-marching steps between near and far (0: n_coarse + n_fine);
    only steps in occupied cells are evaluated."""
    min_transmittance: float = 1e-4
    """Hash field: early ray termination below this transmittance (in [0, 1); 0: never)."""

    def _cross_check(self) -> None:
        if self.near is not None and self.far is not None and not self.far > self.near:
            raise ConfigError(
                f"render.far: expected a number > render.near ({_fmt(self.near)}), "
                f"got {_fmt(self.far)}"
            )


@dataclass(frozen=True)
class Stage1Config(_Section):
    """``[stage1]``: NeRF-H colour training on random batches of training rays."""

    steps: int = 50000
    """Optimiser steps (>= 0; 0 skips the stage)."""
    batch_rays: int = 1024
    """Rays per step (>= 1)."""
    lr: float = 5e-4
    """Initial Adam learning rate (> 0)."""
    lr_final: float = 5e-5
    """Learning rate at the last step (> 0); it decays exponentially from ``lr``."""
    lambda_u: float = 0.01
    """Weight of NeRF-W's transient-density sparsity loss (>= 0)."""
    log_every: int = 50
    """Steps between log lines / scalars (>= 1)."""
    eval_every: int = 5000
    """Steps between evaluations on held-out views (>= 1)."""
    checkpoint_every: int = 2500
    """Steps between checkpoints (>= 1)."""
    occupancy_every: int = 16
    """Hash field: steps between occupancy-grid updates (>= 1; the first is at step 0)."""
    occupancy_decay: float = 0.95
    """Hash field: decay of the stored cell densities at each update (in (0, 1])."""
    occupancy_threshold: float = 0.01
    """Hash field: a cell stays occupied while one march step through it can be this opaque
    (in (0, 1))."""


@dataclass(frozen=True)
class Stage2Config(_Section):
    """``[stage2]``: NeRF-P pose branch and pose decoder training (NeRF-H frozen)."""

    steps: int = 10000
    """Optimiser steps (>= 0; 0 skips the stage)."""
    batch_poses: int = 8
    """Camera poses per step (>= 1)."""
    perturbed_fraction: float = 0.5
    """Share (in [0, 1]) of each batch drawn as RVS-perturbed training poses; the rest are
    training poses."""
    perturb_trans_m: float = 0.2
    """RVS translation bound per axis (>= 0), dataset units (metres)."""
    perturb_rot_deg: float = 10.0
    """RVS rotation bound per axis, degrees (in [0, 180])."""
    lr: float = 1e-4
    """Initial Adam learning rate (> 0)."""
    lr_final: float = 1e-5
    """Learning rate at the last step (> 0); it decays exponentially from ``lr``."""
    log_every: int = 50
    """Steps between log lines / scalars (>= 1)."""
    eval_every: int = 1000
    """Steps between evaluations (pose error on held-out views, >= 1)."""
    checkpoint_every: int = 1000
    """Steps between checkpoints (>= 1)."""



@dataclass(frozen=True)
class AprConfig(_Section):
    """``[apr]``: APRNet / PMNet training (``pmrs apr train``) against the frozen NeRF-P of the
    same run directory.

    The paper's ablation is chosen with ``experiment`` (our reading of it; the weights below
    still scale each term): 1 = L_pose + L_image + L_rvs without PoseMap (a DFNet-style
    baseline), 2 = + L_posemap on the predictions, 3 = + PoseMap term in L_rvs only,
    4 = PMNet (every term)."""

    experiment: int = 4
    """Ablation: 1 (no PoseMap), 2 (L_posemap), 3 (PoseMap in RVS), 4 (PMNet, all terms)."""
    seed: int = 0
    """Added to the run's ``seed`` for the APR's initialisation, batches and RVS draws (and
    PMNet_ud's batches), but not for the splits or the NeRF: several APR seeds on the same
    data and NeRF-P (>= 0)."""
    steps: int = 20000
    """Optimiser steps (>= 0)."""
    batch_size: int = 8
    """Real training images per step (>= 2: L_image draws its negatives from the batch)."""
    lr: float = 1e-4
    """Initial Adam learning rate (> 0)."""
    lr_final: float = 1e-5
    """Learning rate at the last step (> 0, exponential decay)."""
    feature_dim: int = 128
    """Channels of each DFNet feature level (>= 1)."""
    feature_stride: int = 2
    """The feature maps are upsampled to the conv1_2 resolution divided by this (>= 1)."""
    backbone: str = "compact"
    """APR backbone: ``"compact"`` (10 conv + batch-norm layers, 32 -> 256 channels; trains
    from scratch on a CPU budget), ``"vgg16_bn"`` (torchvision's VGG-16 with batch norm; its
    ImageNet weights import) or ``"vgg16"`` (plain VGG-16, the paper's). The VGGs also train
    from scratch, at about 7.5x the time per step of ``compact`` on 50x50 images (BENCHMARKS.md,
    *backbones*)."""
    backbone_weights: str | None = None
    """A VGG-16 backbone written by ``pmrs weights import-vgg16``; None: train from scratch."""
    w_pose: float = 1.0
    """Weight of L_pose (L2 on the 12 numbers of the 3x4 ``c2w``, NeRF world), >= 0."""
    w_image: float = 0.1
    """Weight of L_image (DFNet triplet loss, real vs rendered features), >= 0."""
    w_posemap: float = 1.0
    """Weight of L_posemap (1 - cosine of the PoseMaps at predicted and true pose), >= 0."""
    w_rvs: float = 1.0
    """Weight of L_rvs's pose term (L2 on rendered RVS views), >= 0."""
    w_rvs_posemap: float = 1.0
    """Weight of L_rvs's PoseMap term (L2 of the PoseMaps at predicted and RVS pose), >= 0."""
    triplet_margin: float = 0.5
    """Margin of the triplet loss (> 0), on the cosine distance of :func:`pmrs.apr.
    triplet_loss` (in [0, 2]). Measured on lego after 1200 Exp. 1 steps: positive pairs (real
    and rendered view of one pose) at 0.06, the hardest other view of a batch at 0.47, so a
    margin of 0.5 keeps most triplets active (0.1 left all of them at zero)."""
    max_grad_ratio: float = 0.5
    """Loss balancing: the gradient (in parameter space) of L_image, L_posemap and L_rvs's
    PoseMap term is scaled down, where needed, so that its norm is at most this times the norm
    of L_pose's gradient in the same step (L_rvs's pose term, an L2 of the same kind as L_pose,
    is not bounded); 0: no balancing (the plain weighted sum). The PoseMap terms then refine
    L_pose's direction, never drown it."""
    render_downsample: int = 1
    """NeRF renders for L_image and RVS are made at the APR resolution divided by this (>= 1)
    and upsampled; 1 renders at full resolution (DFNet)."""
    image_pairs: int = 0
    """Real/rendered pairs of each batch that L_image uses (0: the whole batch; else the
    first ``k >= 2``: cheaper on CPU)."""
    posemap_start: float = 0.25
    """Share of the steps (in [0, 1)) before the PoseMap terms (L_posemap, L_rvs's PoseMap
    term) switch on. PoseMaps at poses far from every view of the scene carry no signal, and
    the SO(3) projection of an early, near-singular predicted rotation makes their gradients
    explode; 0 uses them from the first step (sensible with a pretrained backbone)."""
    grad_clip: float = 10.0
    """Clip the global gradient norm of each step to this (> 0), or 0 for no clipping."""
    rvs_pool: int = 32
    """Rendered RVS views kept (>= 1), re-rendered every ``rvs_refresh_every`` steps."""
    rvs_refresh_every: int = 200
    """Steps between RVS pool refreshes (>= 1)."""
    rvs_batch: int = 4
    """RVS views per step (>= 0; 0 disables L_rvs)."""
    rvs_trans_m: float | None = None
    """RVS translation bound (dataset units); None: ``stage2.perturb_trans_m``."""
    rvs_rot_deg: float | None = None
    """RVS rotation bound (degrees); None: ``stage2.perturb_rot_deg``."""
    train_fraction: float = 1.0
    """Share of the (non-validation) training images used, in (0, 1] (the paper's 100/50/25%
    study: evenly spaced frames)."""
    val_stride: int = 10
    """Every k-th training frame is held out as the validation split (model selection; the
    test split is never used for it), >= 2."""
    unlabelled_fraction: float = 0.1
    """Share of the test split given to PMNet_ud without poses (the paper: 0.1 indoors, 0.5
    outdoors); every experiment is evaluated on the remaining labelled part. In [0, 0.9]."""
    log_every: int = 25
    """Steps between logged scalars (>= 1)."""
    eval_every: int = 500
    """Steps between validation evaluations (>= 1)."""
    checkpoint_every: int = 500
    """Steps between checkpoints (>= 1)."""
    run_name: str = "apr"
    """Sub-folder of ``run_dir`` for this APR run."""


@dataclass(frozen=True)
class FinetuneConfig(_Section):
    """``[finetune]``: PMNet_ud, self-supervised fine-tuning on the unlabelled split
    (``pmrs apr finetune``): 5 = L_image only, 6 = L_image + L_posemap."""

    experiment: int = 6
    """5 (L_image) or 6 (L_image + L_posemap)."""
    steps: int = 2000
    """Optimiser steps (>= 0)."""
    batch_size: int = 1
    """Unlabelled images per step (the paper: 1)."""
    lr: float = 1e-5
    """Adam learning rate (the paper: 1e-5), constant."""
    w_image: float = 1.0
    """Weight of the self-supervised L_image (real features vs features of the NeRF render
    at the predicted pose), >= 0."""
    w_posemap: float = 1.0
    """Weight of the self-supervised L_posemap (PoseMap at the predicted pose vs at the pose
    re-predicted from the render), >= 0."""
    w_pose: float = 1.0
    """Weight of an L_pose anchor on labelled training images during fine-tuning (>= 0; 0:
    unlabelled images only). With it, the self-supervised terms are bounded against L_pose's
    gradient by ``apr.max_grad_ratio``, as in APR training: measured on lego, 40 Adam steps
    at lr 1e-4 on the self-supervised terms alone took PMNet from 0.3 to 2-2.6 units."""
    pose_batch: int = 8
    """Labelled training images per step for the L_pose anchor (>= 1)."""
    init: str = "apr"
    """The APR run (sub-folder of ``run_dir``) to start from (its best validation model)."""
    select: str = "last"
    """Which model the run keeps as ``best.safetensors`` and reports: ``"last"`` (the model
    fine-tuning produced, as the paper reports; the unlabelled images have no poses to select
    by) or ``"val"`` (the training-split validation error, the starting model included)."""
    log_every: int = 25
    """Steps between logged scalars (>= 1)."""
    eval_every: int = 250
    """Steps between validation evaluations (>= 1)."""
    checkpoint_every: int = 250
    """Steps between checkpoints (>= 1)."""
    run_name: str = "apr_ud"
    """Sub-folder of ``run_dir`` for this run."""


_RULES: dict[type, dict[str, _Rule]] = {
    DataConfig: {
        "kind": _one_of(DATA_KINDS),
        "root": _NON_EMPTY,
        "downsample": _ge(1),
        "eval_split": _one_of(EVAL_SPLITS),
        "world_dir": _NON_EMPTY,
        "max_eval_images": _ge(1),
    },
    ModelConfig: {
        "width": ((lambda v: v >= 2 and v % 2 == 0), "an even integer >= 2"),
        "depth": _ge(1),
        "skip": _ge(0),
        "pos_freqs": _within(0, 30, "an integer"),
        "dir_freqs": _within(0, 30, "an integer"),
        "appearance_dim": _ge(1),
        "histogram_bins": _ge(1),
        "transient_dim": _ge(1),
        "pose_feature_dim": _ge(1),
        "field": _one_of(("mlp", "hash")),
        "hash_levels": _within(1, 32, "an integer"),
        "hash_log2_table_size": _within(10, 24, "an integer"),
        "hash_features_per_level": _within(1, 8, "an integer"),
        "hash_base_resolution": _ge(2),
        "hash_max_resolution": _ge(2),
        "hash_bound": _gt(0),
        "occupancy_resolution": _within(4, 256, "an integer"),
        "hash_pose_freqs": _within(0, 16, "an integer"),
    },
    RenderConfig: {
        "near": _ge(0, "a number"),
        "far": _gt(0),
        "n_coarse": _ge(3),
        "n_fine": _ge(0),
        "background": _within(0, 1),
        "chunk": _ge(1),
        "posemap_stride": _ge(0),
        "march_steps": _ge(0),
        "min_transmittance": ((lambda v: 0 <= v < 1), "a number in [0, 1)"),
    },
    Stage1Config: {
        "steps": _ge(0),
        "batch_rays": _ge(1),
        "lr": _gt(0),
        "lr_final": _gt(0),
        "lambda_u": _ge(0, "a number"),
        "log_every": _ge(1),
        "eval_every": _ge(1),
        "checkpoint_every": _ge(1),
        "occupancy_every": _ge(1),
        "occupancy_decay": ((lambda v: 0 < v <= 1), "a number in (0, 1]"),
        "occupancy_threshold": ((lambda v: 0 < v < 1), "a number in (0, 1)"),
    },
    AprConfig: {
        "experiment": _within(1, 4, "an integer"),
        "seed": _ge(0),
        "steps": _ge(0),
        "batch_size": _ge(2),
        "lr": _gt(0),
        "lr_final": _gt(0),
        "feature_dim": _ge(1),
        "feature_stride": _ge(1),
        "backbone_weights": _NON_EMPTY,
        "w_pose": _ge(0, "a number"),
        "w_image": _ge(0, "a number"),
        "w_posemap": _ge(0, "a number"),
        "w_rvs": _ge(0, "a number"),
        "w_rvs_posemap": _ge(0, "a number"),
        "triplet_margin": _gt(0),
        "backbone": _one_of(("compact", "vgg16_bn", "vgg16")),
        "max_grad_ratio": _ge(0, "a number"),
        "render_downsample": _ge(1),
        "image_pairs": ((lambda v: v == 0 or v >= 2), "0 (the whole batch) or an integer >= 2"),
        "posemap_start": ((lambda v: 0 <= v < 1), "a number in [0, 1)"),
        "grad_clip": _ge(0, "a number"),
        "rvs_pool": _ge(1),
        "rvs_refresh_every": _ge(1),
        "rvs_batch": _ge(0),
        "rvs_trans_m": _ge(0, "a number"),
        "rvs_rot_deg": _within(0, 180),
        "train_fraction": ((lambda v: 0 < v <= 1), "a number in (0, 1]"),
        "val_stride": _ge(2),
        "unlabelled_fraction": _within(0, 0.9),
        "log_every": _ge(1),
        "eval_every": _ge(1),
        "checkpoint_every": _ge(1),
        "run_name": _NON_EMPTY,
    },
    FinetuneConfig: {
        "experiment": _within(5, 6, "an integer"),
        "steps": _ge(0),
        "batch_size": _ge(1),
        "lr": _gt(0),
        "w_image": _ge(0, "a number"),
        "w_posemap": _ge(0, "a number"),
        "w_pose": _ge(0, "a number"),
        "pose_batch": _ge(1),
        "init": _NON_EMPTY,
        "select": _one_of(("last", "val")),
        "log_every": _ge(1),
        "eval_every": _ge(1),
        "checkpoint_every": _ge(1),
        "run_name": _NON_EMPTY,
    },
    Stage2Config: {
        "steps": _ge(0),
        "batch_poses": _ge(1),
        "perturbed_fraction": _within(0, 1),
        "perturb_trans_m": _ge(0, "a number"),
        "perturb_rot_deg": _within(0, 180),
        "lr": _gt(0),
        "lr_final": _gt(0),
        "log_every": _ge(1),
        "eval_every": _ge(1),
        "checkpoint_every": _ge(1),
    },
}


@dataclass(frozen=True)
class TrainConfig:
    """The whole configuration of ``pmrs nerf train``. Build it with :func:`load_config`,
    :func:`config_from_dict`, :func:`default_config` or directly; every path validates."""

    preset: str | None = None
    """Name of the preset (:data:`PRESETS`) this configuration started from, or None. Only a
    record: changing it (e.g. with :func:`replace`) does not re-apply a preset."""
    run_dir: str = "runs/nerf"
    """Output folder: checkpoints, logs, renders (relative paths: relative to the current
    directory)."""
    seed: int = 0
    """Seed of every random generator (ray batches, RVS poses, initialisation), >= 0."""
    device: str = "auto"
    """``"auto"`` (cuda if available, else cpu), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``."""
    data: DataConfig = field(default_factory=DataConfig)
    """``[data]``: the scene."""
    model: ModelConfig = field(default_factory=ModelConfig)
    """``[model]``: the network architecture."""
    render: RenderConfig = field(default_factory=RenderConfig)
    """``[render]``: volume rendering."""
    stage1: Stage1Config = field(default_factory=Stage1Config)
    """``[stage1]``: NeRF-H colour training."""
    stage2: Stage2Config = field(default_factory=Stage2Config)
    """``[stage2]``: NeRF-P pose branch + pose decoder training."""
    apr: AprConfig = field(default_factory=AprConfig)
    """``[apr]``: APRNet / PMNet training."""
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    """``[finetune]``: PMNet_ud self-supervised fine-tuning."""

    def __post_init__(self) -> None:
        for name, cls in _SECTIONS.items():
            value = getattr(self, name)
            if isinstance(value, Mapping):  # friendly: a partial table becomes its section
                _check_table(name, value, cls, "")
                object.__setattr__(self, name, cls(**value))
        for name, value in self._normalised_scalars().items():
            object.__setattr__(self, name, value)
        self.validate()

    def _normalised_scalars(self) -> dict[str, Any]:
        types = _field_types(TrainConfig)
        out = {name: _coerce(name, getattr(self, name), types[name]) for name in _SCALARS}
        if out["preset"] is not None:
            _check_preset(out["preset"])
        if not out["run_dir"].strip():
            raise ConfigError(f"run_dir: expected a non-empty string, got {out['run_dir']!r}")
        if not 0 <= out["seed"] <= _SEED_MAX:
            raise ConfigError(f"seed: expected an integer in [0, 2**63 - 1], got {out['seed']}")
        if not _DEVICE_RE.fullmatch(out["device"]):
            raise ConfigError(
                f"device: expected 'auto', 'cpu', 'cuda' or 'cuda:N', got {out['device']!r}"
            )
        return out

    def validate(self) -> None:
        """Check every value; raise :class:`ConfigError` naming the first bad dotted key, e.g.
        ``stage1.lr: expected a number > 0, got -1``. Every constructor path runs it."""
        self._normalised_scalars()
        for name, cls in _SECTIONS.items():
            value = getattr(self, name)
            if not isinstance(value, cls):
                raise ConfigError(
                    f"{name}: expected a {cls.__name__} or a table, got {_got(value)}"
                )
            typing.cast(_Section, value).validate()


_SECTIONS: dict[str, type] = {
    "data": DataConfig,
    "model": ModelConfig,
    "render": RenderConfig,
    "stage1": Stage1Config,
    "stage2": Stage2Config,
    "apr": AprConfig,
    "finetune": FinetuneConfig,
}
_SECTION_NAME: dict[type, str] = {cls: name for name, cls in _SECTIONS.items()}
_SCALARS: tuple[str, ...] = tuple(
    f.name for f in dataclasses.fields(TrainConfig) if f.name not in _SECTIONS
)


# --------------------------------------------------------------------------------------------
# Presets
# --------------------------------------------------------------------------------------------

PRESETS: dict[str, dict[str, Any]] = {
    # The built-in synthetic room (pmrs.synthetic), 160x120 at downsample 1, generated into
    # out/builtin/dataset if missing. No clutter or lighting change in a synthetic scene, so no
    # transient head. Shorter schedules than DFNet's real-scene ones suffice.
    "builtin": {
        "data": {"kind": "synthetic", "root": "out/builtin/dataset", "downsample": 1},
        "model": {"transient": False},
        "stage1": {"steps": 20000},
        "stage2": {"steps": 4000},
    },
    # The built-in scene at downsample 2 (80x60) with a small network and short schedules:
    # trains both stages in a few minutes on 2 CPU cores (a smoke test of the whole pipeline,
    # not a good model).
    "quick": {
        "run_dir": "runs/quick",
        "data": {
            "kind": "synthetic",
            "root": "out/builtin/dataset",
            "downsample": 2,
            "max_eval_images": 4,
        },
        "model": {
            "width": 64,
            "depth": 4,
            "skip": 2,
            "pos_freqs": 6,
            "dir_freqs": 2,
            "appearance_dim": 8,
            "transient": False,
            "pose_feature_dim": 64,
        },
        "render": {"n_coarse": 32, "n_fine": 32, "chunk": 4096},
        "stage1": {
            "steps": 1000,
            "batch_rays": 1024,
            "lr": 5e-3,
            "lr_final": 5e-4,
            "log_every": 25,
            "eval_every": 500,
            "checkpoint_every": 500,
        },
        "stage2": {
            "steps": 1000,
            "batch_poses": 8,
            "lr": 1e-3,
            "lr_final": 1e-4,
            "log_every": 25,
            "eval_every": 500,
            "checkpoint_every": 500,
        },
        # The compact backbone, L_pose alone in Exp. 1: on lego's training-split validation
        # frames L_image and L_rvs's pose term made the APR worse at CPU budgets
        # (BENCHMARKS.md); the RVS views still feed L_rvs's PoseMap term (Exp. 3, 4).
        "apr": {
            "steps": 600,
            "batch_size": 8,
            "lr": 1e-3,
            "lr_final": 1e-4,
            "image_pairs": 2,
            "feature_dim": 64,
            "w_image": 0.0,
            "w_rvs": 0.0,
            "rvs_pool": 16,
            "rvs_refresh_every": 100,
            "rvs_batch": 2,
            "log_every": 10,
            "eval_every": 50,
            "checkpoint_every": 200,
        },
        "finetune": {
            "steps": 60,
            "lr": 1e-4,
            "log_every": 10,
            "eval_every": 20,
            "checkpoint_every": 30,
        },
    },
    # Microsoft 7-Scenes (indoor, real RGB-D captures), 320x240 at downsample 2. The root is a
    # placeholder: point data.root at the scene folder (chess, fire, heads, ...). Real captures
    # have exposure changes and clutter: transient head on. The paper's indoor RVS bounds
    # (0.2 m, 10 deg); no background (the rays end inside the room).
    "7scenes": {
        "data": {"kind": "7scenes", "root": "data/7scenes/chess", "downsample": 2},
        "model": {"transient": True},
        "render": {"background": None},
        "stage1": {"steps": 200000},
        "stage2": {"steps": 20000, "perturb_trans_m": 0.2, "perturb_rot_deg": 10.0},
    },
    # Cambridge Landmarks (outdoor, city scale), downsample 4. The root is a placeholder (e.g.
    # ShopFacade, KingsCollege, OldHospital, StMarysChurch). Pedestrians and cars: transient
    # head on. The paper's outdoor RVS bounds (3 m, 7.5 deg); no background.
    "cambridge": {
        "data": {"kind": "cambridge", "root": "data/cambridge/ShopFacade", "downsample": 4},
        "model": {"transient": True},
        "render": {"background": None},
        "stage1": {"steps": 200000},
        "stage2": {"perturb_trans_m": 3.0, "perturb_rot_deg": 7.5},
    },
    # NeRF-synthetic scenes (Blender transforms_*.json, RGBA on white), downsample 2 (400x400
    # for 800x800 images). Clean renders: no transient head; white background to match the
    # composited images; RVS bounds suited to the object-centric scale.
    "nerf_synthetic": {
        "data": {
            "kind": "transforms",
            "root": "../shared/data/lego",
            "downsample": 2,
            "white_background": True,
        },
        "model": {"transient": False},
        "render": {"background": 1.0},
        "stage1": {"steps": 50000},
        "stage2": {"perturb_trans_m": 0.3, "perturb_rot_deg": 10.0},
    },
}


POSEMAP_MIN_CELLS = 8
"""Cells along the short side of an automatically strided PoseMap (``render.posemap_stride =
0``)."""
POSEMAP_MAX_STRIDE = 16
"""The paper's PoseMap stride (240x427 images give 15x26 cells), the automatic stride's
upper bound."""


def posemap_stride_for(stride: int, height: int, width: int) -> int:
    """The PoseMap pixel stride used for ``height x width`` images: ``stride`` itself when it
    is >= 1, else (0, automatic) ``clamp(min(H, W) // 8, 1, 16)``, so that small images still
    get at least 8 cells on their short side while images of 128+ pixels keep the paper's
    stride of 16 (e.g. 50x50 -> 6, an 8x8 PoseMap; 45x80 -> 5, 9x16; 240x427 -> 16,
    15x26)."""
    if stride >= 1:
        return int(stride)
    if height < 1 or width < 1:
        raise ConfigError(f"render.posemap_stride: image size {height}x{width} must be "
                          "positive to choose a stride")
    return max(1, min(POSEMAP_MAX_STRIDE, min(height, width) // POSEMAP_MIN_CELLS))


def _merged(base: Mapping[str, Any], layer: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``layer`` laid over it, table by table (a new dict; neither input is
    changed and nothing of ``layer`` is shared with the result)."""
    out = dict(base)
    for key, value in layer.items():
        if isinstance(value, Mapping):
            below = out.get(key)
            out[key] = _merged(below if isinstance(below, Mapping) else {}, value)
        else:
            out[key] = copy.deepcopy(value)
    return out


# The quick preset with the hash-grid field (model.field = "hash"): the instant-NGP encoding
# with a smaller table (2^17 entries per level, finest resolution 1024) for 2 CPU cores, 128
# march steps, a 64^3 occupancy grid and a higher learning rate (hash tables train fast). See
# BENCHMARKS.md for its speed and quality against the MLP field.
PRESETS["quick_hash"] = _merged(PRESETS["quick"], {
    "run_dir": "runs/quick_hash",
    "model": {"field": "hash", "hash_log2_table_size": 17, "hash_max_resolution": 1024},
    "render": {"march_steps": 128},
    "stage1": {"lr": 1e-2, "lr_final": 1e-3},
})
"""Named partial overrides of the defaults, as nested tables (see the comments in the source)."""


def preset_names() -> tuple[str, ...]:
    """The names of :data:`PRESETS`, in definition order."""
    return tuple(PRESETS)


def _check_preset(name: Any) -> str:
    if not isinstance(name, str):
        raise ConfigError(f"preset: expected a string, got {_got(name)}")
    if name not in PRESETS:
        close = difflib.get_close_matches(name, list(PRESETS), n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise ConfigError(
            f"preset: unknown preset {name!r}; {hint}valid presets: {', '.join(PRESETS)}"
        )
    return name


# --------------------------------------------------------------------------------------------
# Building from nested tables
# --------------------------------------------------------------------------------------------


def _unknown_key(dotted: str, key: str, valid: Sequence[str], table: str, source: str) -> None:
    close = difflib.get_close_matches(key, list(valid), n=1)
    if close:
        hint = f"did you mean {close[0]!r}? "
    else:  # the key may belong to another table: "stage1.width" -> "model.width"
        elsewhere = [f"{s}.{key}" for s, cls in _SECTIONS.items() if key in _field_types(cls)]
        hint = f"did you mean {' or '.join(repr(e) for e in elsewhere)}? " if elsewhere else ""
    raise ConfigError(f"{source}{dotted}: unknown key; {hint}valid keys of {table}: "
                      + ", ".join(valid))


def _check_table(name: str, table: Any, cls: type, source: str) -> None:
    """Check that ``table`` is a mapping with known keys of the right types for section ``cls``."""
    if not isinstance(table, Mapping):
        raise ConfigError(f"{source}{name}: expected a table, got {_got(table)}")
    types = _field_types(cls)
    for key, value in table.items():
        if key not in types:
            _unknown_key(f"{name}.{key}", str(key), list(types), f"[{name}]", source)
        try:
            _coerce(f"{name}.{key}", value, types[key])
        except ConfigError as e:
            raise ConfigError(f"{source}{e}") from None


def _check_layer(layer: Any, source: str) -> None:
    """Check one layer (a preset, the file, the overrides): known keys and right types."""
    if not isinstance(layer, Mapping):
        raise ConfigError(f"{source}expected a table of settings, got {_got(layer)}")
    types = _field_types(TrainConfig)
    for key, value in layer.items():
        if key in _SECTIONS:
            _check_table(key, value, _SECTIONS[key], source)
        elif key in _SCALARS:
            if isinstance(value, Mapping):
                raise ConfigError(f"{source}{key}: expected a value, got a table")
            try:
                _coerce(key, value, types[key])
            except ConfigError as e:
                raise ConfigError(f"{source}{e}") from None
        else:
            _unknown_key(str(key), str(key), list(types), "the top-level table", source)


def _build(preset: str | None, layers: Sequence[tuple[str, Mapping[str, Any]]]) -> TrainConfig:
    """defaults <- PRESETS[preset] <- each layer, then construct (and validate)."""
    if preset is not None:
        _check_preset(preset)
        layers = [(f"preset {preset!r}: ", PRESETS[preset]), *layers]
    merged: dict[str, Any] = {}
    for source, layer in layers:
        _check_layer(layer, source)
        merged = _merged(merged, layer)
    merged["preset"] = preset
    sections = {name: cls(**merged.pop(name, {})) for name, cls in _SECTIONS.items()}
    return TrainConfig(**merged, **sections)


def _preset_of(d: Mapping[str, Any], source: str) -> str | None:
    value = d.get("preset")
    try:
        return _coerce("preset", value, str | None)
    except ConfigError as e:
        raise ConfigError(f"{source}{e}") from None


def default_config() -> TrainConfig:
    """The defaults (DFNet's numbers) on the built-in synthetic scene."""
    return TrainConfig()


def config_from_dict(d: Mapping[str, Any]) -> TrainConfig:
    """Build a configuration from nested tables (the shape of the TOML file).

    Keys left out take their defaults; if ``d`` has a top-level ``preset``, that preset's
    values stand in for the keys left out. Strict: an unknown key raises :class:`ConfigError`
    naming the dotted key, suggesting a close match and listing the valid keys of its table.
    """
    if not isinstance(d, Mapping):
        raise ConfigError(f"expected a table of settings, got {_got(d)}")
    return _build(_preset_of(d, ""), [("", {k: v for k, v in d.items() if k != "preset"})])


def config_to_dict(cfg: TrainConfig) -> dict[str, Any]:
    """The configuration as nested plain dicts (the shape of the TOML file); None values are
    omitted, since TOML has no null."""
    _check_cfg(cfg)
    out: dict[str, Any] = {}
    for name in _SCALARS:
        value = getattr(cfg, name)
        if value is not None:
            out[name] = value
    for name in _SECTIONS:
        section = getattr(cfg, name)
        out[name] = {
            f.name: getattr(section, f.name)
            for f in dataclasses.fields(section)
            if getattr(section, f.name) is not None
        }
    return out


def _check_cfg(cfg: Any) -> None:
    if not isinstance(cfg, TrainConfig):
        raise ArgumentTypeError(f"cfg: expected a TrainConfig, got {type(cfg).__name__}")


# --------------------------------------------------------------------------------------------
# Files and overrides
# --------------------------------------------------------------------------------------------


def _read_toml(path: str | os.PathLike[str]) -> dict[str, Any]:
    p = Path(path)
    if not p.exists():
        raise PmFileNotFoundError(errno.ENOENT, f"config file not found: {p}", str(p))
    if p.is_dir():
        raise ConfigError(f"{p}: expected a TOML file, got a directory")
    try:
        text = p.read_bytes().decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{p}: not a UTF-8 text file ({e})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: invalid TOML: {e}") from None


def _field_type_at(parts: Sequence[str], source: str) -> Any:
    """The annotation of the field named by dotted ``parts``; ConfigError if there is none."""
    top = _field_types(TrainConfig)
    dotted = ".".join(parts)
    head = parts[0]
    if head not in top:
        _unknown_key(dotted, head, list(top), "the top-level table", source)
    if head in _SCALARS:
        if len(parts) > 1:
            raise ConfigError(f"{source}{dotted}: unknown key; {head!r} is a value, not a table")
        return top[head]
    if len(parts) == 1:
        return Mapping  # a whole section
    types = _field_types(_SECTIONS[head])
    if parts[1] not in types:
        _unknown_key(dotted, parts[1], list(types), f"[{head}]", source)
    if len(parts) > 2:
        raise ConfigError(
            f"{source}{dotted}: unknown key; '{head}.{parts[1]}' is a value, not a table"
        )
    return types[parts[1]]


def _parse_override(text: Any) -> tuple[list[str], Any]:
    """``"stage1.steps=100"`` -> ``(["stage1", "steps"], 100)``."""
    if not isinstance(text, str):
        raise ConfigError(f"override {text!r}: expected a 'dotted.key=value' string")
    source = f"override {text!r}: "
    key, sep, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    if not sep or not key:
        raise ConfigError(f"{source}expected 'dotted.key=value', e.g. 'stage1.steps=100'")
    parts = [p.strip() for p in key.split(".")]
    if any(not p for p in parts):
        raise ConfigError(f"{source}malformed key {key!r}")
    if parts == ["preset"]:
        raise ConfigError(
            f"{source}the preset cannot be set by an override; pass it as the preset "
            "(--preset) instead"
        )
    tp = _field_type_at(parts, source)
    base, _ = _unwrap_optional(tp)
    try:
        value: Any = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    if base is str and not isinstance(value, str):
        value = raw  # "data.root=2024" is the folder "2024"
    elif base is bool and isinstance(value, str) and value.lower() in ("true", "false"):
        value = value.lower() == "true"
    return parts, value


def _overrides_layer(overrides: Sequence[str]) -> list[tuple[str, dict[str, Any]]]:
    if isinstance(overrides, str):
        overrides = [overrides]
    layers = []
    for text in overrides:
        parts, value = _parse_override(text)
        layer: dict[str, Any] = {}
        node = layer
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
        layers.append((f"override {text!r}: ", layer))
    return layers


def load_config(
    path: str | os.PathLike[str] | None = None,
    *,
    preset: str | None = None,
    overrides: Sequence[str] = (),
) -> TrainConfig:
    """Read a configuration: defaults <- preset <- the file's values <- ``overrides``.

    Args:
        path: a TOML file (see the module docs), or None for no file.
        preset: a name of :data:`PRESETS`; it wins over the file's top-level ``preset`` key.
        overrides: ``"dotted.key=value"`` strings, applied in order (``"stage1.steps=100"``,
            ``"render.near=0.5"``, ``"data.world_dir=none"``, ``"model.transient=false"``).

    Raises:
        PmFileNotFoundError: ``path`` does not exist.
        ConfigError: invalid TOML (with tomllib's line and column), an unknown key or preset,
            a wrong type or a value out of range; the message names the dotted key.
    """
    file_layer: dict[str, Any] = {}
    source = ""
    if path is not None:
        file_layer = _read_toml(path)
        source = f"{os.fspath(path)}: "
        file_preset = _preset_of(file_layer, source)
        file_layer.pop("preset", None)
        if preset is None:
            preset = file_preset
    if preset is not None:
        _check_preset(preset)
    return _build(preset, [(source, file_layer), *_overrides_layer(overrides)])


def _toml_dict(cfg: TrainConfig) -> dict[str, Any]:
    """:func:`config_to_dict`, plus ``"none"`` for None values whose preset/default is not
    None (so that :func:`load_config` of the file gives ``cfg`` back)."""
    out = config_to_dict(cfg)
    base = _build(cfg.preset, [])
    for name in _SECTIONS:
        section, base_section = getattr(cfg, name), getattr(base, name)
        for f in dataclasses.fields(section):
            if getattr(section, f.name) is None and getattr(base_section, f.name) is not None:
                out[name][f.name] = "none"
    return out


def save_config(cfg: TrainConfig, path: str | os.PathLike[str]) -> None:
    """Write ``cfg`` as TOML, atomically (a temporary file in the same folder, then
    ``os.replace``); missing parent folders are created. ``load_config(path) == cfg``."""
    _check_cfg(cfg)
    cfg.validate()
    text = (
        "# pmrs nerf train configuration (pmrs.nerf.config); load with --config FILE\n"
        + tomli_w.dumps(_toml_dict(cfg))
    )
    write_atomic(path, text)


def replace(cfg: TrainConfig, /, **changes: Any) -> TrainConfig:
    """A copy of ``cfg`` with dotted keys changed, validated:
    ``replace(cfg, **{"stage1.steps": 10, "render.near": None, "seed": 3})``.

    A section name takes a section instance (replacing it) or a mapping (a partial update):
    ``replace(cfg, stage2={"steps": 5})``. Values are Python values (not override strings).
    Changing ``preset`` only changes the recorded name.
    """
    _check_cfg(cfg)
    top: dict[str, Any] = {}
    per_section: dict[str, dict[str, Any]] = {}
    for key, value in changes.items():
        parts = key.split(".")
        _field_type_at(parts, "")
        if len(parts) == 1 and parts[0] in _SECTIONS:
            cls = _SECTIONS[key]
            if isinstance(value, cls):
                top[key] = value
            else:
                _check_table(key, value, cls, "")
                per_section.setdefault(key, {}).update(value)
        elif len(parts) == 1:
            top[key] = value
        else:
            per_section.setdefault(parts[0], {})[parts[1]] = value
    for name, updates in per_section.items():
        section = top.get(name, getattr(cfg, name))
        top[name] = dataclasses.replace(section, **updates)
    return dataclasses.replace(cfg, **top)
