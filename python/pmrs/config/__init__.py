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
    hold_out_val = false          # the NeRF does not train on the APR's validation frames
    cache_images = true           # keep training images once decoded (on first read)
    # cache_dir = "/dev/shm"      # distributed: the machine's shared image file (default: tmp)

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
    project_conflicts = false     # remove a bounded term's component opposing L_pose's
    balance_on = "parameters"     # where the rules measure gradients: "parameters" | "head"
    balance_blocks = "none"       # rules per pose block: "none" | "projection" | "all"; head only
    posemap_decouple = false      # PoseMap terms per block: predicted R with true t, or vice versa
    downsample = 1                # the APR reads the images at 1/k of the NeRF-P's
    render_downsample = 1         # renders for L_image / RVS at 1/k resolution
    image_pairs = 0               # real/rendered pairs of L_image; 0: the whole batch
    posemap_start = 0.25          # share of the steps before the PoseMap terms switch on
    grad_clip = 10.0
    ema_decay = 0.0               # validate / keep a moving average of the weights; 0: off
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
    pseudo_iterations = 0         # > 0: refined pseudo-labels of the unlabelled images
    w_pseudo = 1.0
    bound_pseudo = false          # bound it against the anchor like the self-supervised terms
    init = "apr"                  # the APR run to start from
    select = "last"               # last | val
    # ema_decay = 0.99            # default (unset): apr.ema_decay; 0: off
    log_every = 25
    eval_every = 250
    checkpoint_every = 250
    run_name = "apr_ud"

Example::

    from pmrs import config
    cfg = config.load_config("my.toml", preset="quick", overrides=["stage1.steps=100"])
    cfg = config.replace(cfg, **{"render.near": 0.5})
    config.save_config(cfg, "runs/quick/config.toml")   # load_config() of it == cfg
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import errno
import os
import tomllib
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

from ..errors import ArgumentTypeError, ConfigError, PmFileNotFoundError
from ..run import write_atomic
from ._base import DEVICE_RE, SEED_MAX, Section, coerce, field_types, got, unwrap_optional
from .apr import AprConfig, FinetuneConfig
from .data import DATA_KINDS, EVAL_SPLITS, DataConfig
from .model import ModelConfig
from .nerf import Stage1Config, Stage2Config
from .render import RenderConfig, posemap_stride_for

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
        types = field_types(TrainConfig)
        out = {name: coerce(name, getattr(self, name), types[name]) for name in _SCALARS}
        if out["preset"] is not None:
            _check_preset(out["preset"])
        if not out["run_dir"].strip():
            raise ConfigError(f"run_dir: expected a non-empty string, got {out['run_dir']!r}")
        if not 0 <= out["seed"] <= SEED_MAX:
            raise ConfigError(f"seed: expected an integer in [0, 2**63 - 1], got {out['seed']}")
        if not DEVICE_RE.fullmatch(out["device"]):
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
                    f"{name}: expected a {cls.__name__} or a table, got {got(value)}"
                )
            typing.cast(Section, value).validate()


_SECTIONS: dict[str, type] = {
    "data": DataConfig,
    "model": ModelConfig,
    "render": RenderConfig,
    "stage1": Stage1Config,
    "stage2": Stage2Config,
    "apr": AprConfig,
    "finetune": FinetuneConfig,
}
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
            # RVS views within 3 deg / 0.05 units of the training poses: wider views (the
            # stage-2 bounds, 10 deg) look like no test frame and cost PMNet accuracy on lego's
            # training-split validation frames (BENCHMARKS.md, issue 14).
            "rvs_rot_deg": 3.0,
            "rvs_trans_m": 0.05,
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
    # PMNet with both balancing rules' companions: conflicts with L_pose projected out and the
    # PoseMap terms taken per block (rotation or translation at the true value of the other).
    # Chosen on the built-in scene's training-split validation frames (BENCHMARKS.md, issue
    # 14, 2026-12-18): over 3 seeds 0.91x / 0.92x of Exp. 1 where the coupled terms gave
    # 1.02x / 1.07x. On lego the per-block terms measured worse; the accuracy section keeps
    # them off. The rules stay on every parameter here: measured with them on the pose head
    # (BENCHMARKS.md, issue 14, 2026-12-23), this scene's Exp. 4 validated worse (seed 0:
    # 0.236 / 5.84 against 0.214 / 5.42).
    "apr": {"project_conflicts": True, "posemap_decouple": True},
})
"""Named partial overrides of the defaults, as nested tables (see the comments in the source)."""


def preset_names() -> tuple[str, ...]:
    """The names of :data:`PRESETS`, in definition order."""
    return tuple(PRESETS)


def _check_preset(name: Any) -> str:
    if not isinstance(name, str):
        raise ConfigError(f"preset: expected a string, got {got(name)}")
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
        elsewhere = [f"{s}.{key}" for s, cls in _SECTIONS.items() if key in field_types(cls)]
        hint = f"did you mean {' or '.join(repr(e) for e in elsewhere)}? " if elsewhere else ""
    raise ConfigError(f"{source}{dotted}: unknown key; {hint}valid keys of {table}: "
                      + ", ".join(valid))


def _check_table(name: str, table: Any, cls: type, source: str) -> None:
    """Check that ``table`` is a mapping with known keys of the right types for section ``cls``."""
    if not isinstance(table, Mapping):
        raise ConfigError(f"{source}{name}: expected a table, got {got(table)}")
    types = field_types(cls)
    for key, value in table.items():
        if key not in types:
            _unknown_key(f"{name}.{key}", str(key), list(types), f"[{name}]", source)
        try:
            coerce(f"{name}.{key}", value, types[key])
        except ConfigError as e:
            raise ConfigError(f"{source}{e}") from None


def _check_layer(layer: Any, source: str) -> None:
    """Check one layer (a preset, the file, the overrides): known keys and right types."""
    if not isinstance(layer, Mapping):
        raise ConfigError(f"{source}expected a table of settings, got {got(layer)}")
    types = field_types(TrainConfig)
    for key, value in layer.items():
        if key in _SECTIONS:
            _check_table(key, value, _SECTIONS[key], source)
        elif key in _SCALARS:
            if isinstance(value, Mapping):
                raise ConfigError(f"{source}{key}: expected a value, got a table")
            try:
                coerce(key, value, types[key])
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
        return coerce("preset", value, str | None)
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
        raise ConfigError(f"expected a table of settings, got {got(d)}")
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
    top = field_types(TrainConfig)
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
    types = field_types(_SECTIONS[head])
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
    base, _ = unwrap_optional(tp)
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
