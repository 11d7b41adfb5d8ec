"""APRNet / PMNet training (``pmrs apr train``) and PMNet_ud fine-tuning (``pmrs apr
finetune``) against the frozen NeRF-P trained by :mod:`pmrs.nerf.train` in the same run
directory.

Splits: every ``apr.val_stride``-th training frame is the **validation** split (model
selection: the best validation model is kept as ``best.safetensors``); the dataset's test split
is divided by :func:`pmrs.data.split_unlabelled` into the **unlabelled** part (poses dropped;
PMNet_ud trains on it) and the labelled **test** part, on which every experiment is evaluated
once, at the end, with the best validation model. ``apr.train_fraction`` keeps evenly spaced
frames of the remaining training split.

One APR step (PMNet, ``apr.experiment = 4``), batch ``B`` of real training images ``I`` with
poses ``P``::

    pred = APR(I)
    L  = w_pose        * |pred - P|^2                                    (L_pose)
       + w_image       * triplet(F(I), F(NeRF(P)))                        (L_image)
       + w_posemap     * (1 - cos(PoseMap(pred), PoseMap(P)))            (L_posemap; the
                          gradient flows through the frozen NeRF-P into pred and the APR)
       + w_rvs         * |APR(NeRF(P')) - P'|^2                          (L_rvs, P' = RVS(P))
       + w_rvs_posemap * |PoseMap(APR(NeRF(P'))) - PoseMap(P')|^2

``triplet`` is the cosine-distance triplet loss with hard negatives of
:func:`pmrs.apr.triplet_loss`. The PoseMap terms switch on after ``apr.posemap_start`` of the
steps (25 %): from scratch, early predicted rotations are near-singular 3x3 matrices whose
SO(3) projection (SVD) makes the PoseMap gradients explode, and PoseMaps far from every view
carry no signal.

**Loss balancing** (``apr.max_grad_ratio``, default 0.5): each term's gradient in parameter
space is computed on its own; L_image and the PoseMap terms (:data:`BALANCED_TERMS`) are
scaled down where needed so that each gradient norm is at most ``max_grad_ratio`` times
L_pose's in the same step (see :func:`_optimise`). Measured before this rule: L_posemap's
gradient was 10-50x L_pose's and, after clipping of the sum, switched L_pose off. L_posemap
points the right way only near the true pose, so it may refine L_pose's direction but never
replace it. With ``apr.project_conflicts`` a bounded term whose gradient opposes L_pose's
first loses its component along L_pose's gradient (see :func:`_optimise`). With
``apr.posemap_decouple`` each image's PoseMap term is taken per block: its PoseMap is
rendered at the predicted rotation with the true translation, or at the predicted
translation with the true rotation (one at random per image and step), so that neither
block's gradient compensates the other block's error. Every step then clips the global
gradient norm to ``apr.grad_clip``. Each term's loss ``L_k``, gradient norm ``gnorm_k``,
scale and share, and the share of active triplets go to ``metrics.jsonl``
(``"split": "train"`` lines) and TensorBoard (``train/...``) every ``apr.log_every`` steps.

Batch norm runs in training mode (batch statistics) on the real images only; the rendered
views of L_image and L_rvs go through it in evaluation mode, normalised by the real images'
running statistics, so that the running statistics (used at test time) are those of real
images.

With ``apr.ema_decay > 0`` validation, the kept best model and the test evaluation use an
exponential moving average of the weights (and running statistics) instead of the last step's
raw weights (:class:`_Ema`); training itself is unchanged. Measured on lego (BENCHMARKS.md,
*issue 14*): the raw weights' validation error jumps by up to 1.5x from one evaluation to the
next at this budget, the average's falls smoothly.

Renders at the true training poses are cached (the NeRF is frozen); the RVS views are a pool of
``apr.rvs_pool`` renders refreshed every ``apr.rvs_refresh_every`` steps. NeRF renders are made
at the APR resolution divided by ``apr.render_downsample`` (default 1: full resolution).

PMNet_ud (``finetune``), batch of unlabelled images ``U``: ``pred = APR(U)``, ``R = NeRF(pred)``
rendered *with* gradients with respect to the pose,
``L = w_image |F0(U) - F0(R)|^2 + w_posemap (1 - cos(PoseMap(pred), PoseMap(APR(R))))``
(experiment 6; experiment 5 drops the PoseMap term), plus ``finetune.w_pose * L_pose`` on
``finetune.pose_batch`` labelled training images, against whose gradient the other two are
bounded as in APR training (without that anchor, 40 Adam steps at lr 1e-4 took PMNet from 0.3
to 2-2.6 units on lego); ``F0`` are the DFNet features of a frozen copy of the starting model
(DFNet keeps its feature extractor fixed in this stage: with the APR's own features the loss
could fall by making the two feature maps alike instead of by moving the pose). Batch norm
stays in evaluation mode (batch 1). ``finetune.select`` keeps the last model (default; what
fine-tuning produced) or the best training-split validation one. This is our reading of the
paper's self-supervised objective. With ``finetune.pseudo_iterations > 0`` (our extension, off
by default), the starting model's poses of the unlabelled images are first refined against
the NeRF-P (:mod:`pmrs.refine`) and each step adds ``finetune.w_pseudo * L_pose`` of the
unlabelled batch against those refined poses. A model trained with ``apr.ema_decay`` is
fine-tuned with an average too (``finetune.ema_decay``, by default the APR's), started at the
model itself and without the ramp: fine-tuning the raw weights of an average made lego's Exp. 6
worse than its start (BENCHMARKS.md).

Predicted 3x4 poses are projected onto SO(3) (SVD) before rendering and before metrics;
translation errors are reported in dataset units (metres).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from .. import _core
from .. import data as pm_data
from .. import metrics as pm_metrics
from .. import rvs as pm_rvs
from ..camera import Intrinsics, image_rays
from ..errors import CheckpointError, ConfigError
from ..nerf import NerfModel
from ..nerf import checkpoint as ckpt
from ..config import TrainConfig, config_to_dict, posemap_stride_for, replace, save_config
from ..nerf.train import (build_model, load_run_scene, resolve_device, settings_of,
                          validation_frames)
from ..refine import refine
from .. import distributed
from ..distributed import Context
from ..store import Field, LazyRows, image_rows, to_u8
from ..run import NullLog, RunLog, StopRequest, lr_schedule, mean_or_nan, step_seed, write_atomic
from ..run import progress as run_progress
from . import (AprNet, AprOutput, feature_loss, pose12_to_c2w, pose_loss, posemap_l2_loss,
               posemap_loss, triplet_loss)

__all__ = ["AprData", "load_apr_data", "load_nerf", "build_apr", "train_apr", "finetune_apr",
           "evaluate", "predict", "mean_pose_baseline"]

APR_FORMAT: str = _core.apr_checkpoint_format()
"""``state.format`` of APR checkpoints (the schema is owned by ``pm_apr::checkpoint``)."""


@dataclass
class AprData:
    train_images: Field         # [N, H, W, 3] uint8, decoded when first read (pmrs.store)
    train_c2w: torch.Tensor     # [N, 4, 4] float32 NeRF world
    train_hist: Field           # [N, bins], made with the image
    val_images: Field           # like train_images (their histograms are not used)
    val_c2w: torch.Tensor
    test_images: Field
    test_c2w: torch.Tensor
    test_names: list[str]
    unlabelled_images: Field    # [U, H, W, 3] uint8
    unlabelled_hist: Field
    intrinsics: Intrinsics
    near: float
    far: float
    scale: float
    world: dict[str, Any]
    nerf_intrinsics: Intrinsics | None = None
    """The NeRF-P's camera (the dataset's resolution) where the APR's images are smaller
    (``apr.downsample``); None: ``intrinsics``."""


_u8 = to_u8  # images in [0, 1] as uint8 (pmrs.store)


def _f32(x: torch.Tensor) -> torch.Tensor:
    return x.to(torch.float32) / 255.0


def _evenly_fraction(idx: list[int], fraction: float) -> list[int]:
    if fraction >= 1.0:
        return idx
    k = max(2, int(round(len(idx) * fraction)))
    step = len(idx) / k
    return [idx[int(i * step)] for i in range(k)]


def load_apr_data(cfg: TrainConfig, ctx: Context | None = None) -> AprData:
    """The splits of the APR run (see the module docs), world set-up of ``cfg.run_dir``. The
    images of every split are decoded when first read (:mod:`pmrs.store`; a distributed run
    keeps them once per machine, and each rank decodes only what it reads). A collective call
    under ``ctx`` (rank 0 generates the scene and writes the world set-up first)."""
    d, a = cfg.data, cfg.apr
    scene = load_run_scene(cfg, Path(cfg.run_dir), ctx)
    nerf_k = scene.train.intrinsics(0)
    if a.downsample > 1:
        # The same frames and world (its key does not depend on the resolution), decoded
        # apr.downsample times smaller than the NeRF-P's.
        scene = load_run_scene(replace(cfg, **{"data.downsample": d.downsample * a.downsample}),
                               Path(cfg.run_dir), ctx)
    n = len(scene.train)
    val_idx = validation_frames(n, a.val_stride)
    rest = [i for i in range(n) if i not in set(val_idx)]
    train_idx = _evenly_fraction(rest, a.train_fraction)
    poses = scene.train.poses(world=True).to(torch.float32)
    unl, test = pm_data.split_unlabelled(scene.test, a.unlabelled_fraction, seed=cfg.seed)
    bins = cfg.model.histogram_bins
    k = scene.train.intrinsics(0)

    def rows(split, idx: list[int], name: str) -> LazyRows:
        return image_rows(split, idx, bins, hist_of_u8=True, name=name, ctx=ctx,
                          cache_dir=d.cache_dir, keep=d.cache_images, size=(k.height, k.width))

    train_rows = rows(scene.train, train_idx, "apr-train")
    unl_rows = rows(unl, list(range(len(unl))), "apr-unlabelled")
    world = scene.world or {}
    near = cfg.render.near if cfg.render.near is not None else float(world["near"])
    far = cfg.render.far if cfg.render.far is not None else float(world["far"])
    return AprData(
        train_images=train_rows["image"], train_c2w=poses[train_idx],
        train_hist=train_rows["hist"],
        val_images=rows(scene.train, val_idx, "apr-val")["image"], val_c2w=poses[val_idx],
        test_images=rows(test, list(range(len(test))), "apr-test")["image"],
        test_c2w=test.poses(world=True).to(torch.float32), test_names=list(test.names),
        unlabelled_images=unl_rows["image"], unlabelled_hist=unl_rows["hist"],
        intrinsics=scene.train.intrinsics(0), near=near, far=far,
        scale=float(world.get("scale", 1.0)),
        world={"average_c2w": world.get("average_c2w"), "scale": world.get("scale", 1.0)},
        nerf_intrinsics=nerf_k if a.downsample > 1 else None,
    )


def load_nerf(cfg: TrainConfig, device: str) -> NerfModel:
    """The frozen NeRF-P of ``cfg.run_dir`` (its newest checkpoint)."""
    path = ckpt.latest_checkpoint(cfg.run_dir)
    if path is None:
        raise CheckpointError(f"{Path(cfg.run_dir) / 'checkpoints'}: no NeRF checkpoint; run "
                              "`pmrs nerf train` with this configuration first")
    state = ckpt.read_state(path)
    # Finished: stage 2's last step, or stage 1's when stage 2 has no steps (a colour-only
    # NeRF-H, e.g. for refinement without the feature term).
    last = (2, cfg.stage2.steps) if cfg.stage2.steps > 0 else (1, cfg.stage1.steps)
    if (state.get("stage"), state.get("step")) != last:
        raise CheckpointError(f"{path}: the NeRF run is not finished (stage {state.get('stage')}"
                              f", step {state.get('step')}); finish `pmrs nerf train` first")
    model = build_model(cfg, device)
    model.load_state_dict(ckpt.read_tensors(path))
    model.set_trainable("color", False)
    model.set_trainable("pose", False)
    return model


def build_apr(cfg: TrainConfig, device: str, *, announce: bool = True) -> AprNet:
    """A fresh APR (seeded), with the imported VGG-16 backbone when ``apr.backbone_weights``
    is set; without it, training starts from scratch (said once)."""
    from ..pretrained import load_backbone_into

    torch.manual_seed(cfg.seed + cfg.apr.seed + 17)
    apr = AprNet(feature_dim=cfg.apr.feature_dim, feature_stride=cfg.apr.feature_stride,
                 backbone=cfg.apr.backbone, device=device)
    if cfg.apr.backbone_weights:
        load_backbone_into(apr.named_parameters(), cfg.apr.backbone_weights)
    elif announce and cfg.apr.backbone != "compact":
        print(f"pmrs apr: no backbone_weights given: the {cfg.apr.backbone} backbone trains "
              "from scratch")
    return apr


def _apr_seed(cfg: TrainConfig, stage: int, step: int) -> int:
    """The random stream of an APR run: the run's ``seed`` (which also fixes the splits) plus
    ``apr.seed``, so that repeated APR trainings on the same splits and NeRF differ in it
    alone."""
    return step_seed(cfg.seed + cfg.apr.seed, stage, step)


def _upsampled(x: torch.Tensor, k: Intrinsics) -> torch.Tensor:
    """``[B, h, w, 3]`` renders resized bilinearly to the APR input size (a no-op at full
    resolution), clamped to ``[0, 1]``."""
    if x.shape[1:3] != (k.height, k.width):
        x = F.interpolate(x.permute(0, 3, 1, 2), size=(k.height, k.width), mode="bilinear",
                          align_corners=False).permute(0, 2, 3, 1)
    return x.clamp(0, 1).contiguous()


def _render_intrinsics(cfg: TrainConfig, data: AprData) -> Intrinsics:
    """The camera of the NeRF renders: the APR's divided by ``apr.render_downsample``."""
    k = data.intrinsics
    return k.scaled(cfg.apr.render_downsample) if cfg.apr.render_downsample > 1 else k


def _render_small(nerf: NerfModel, cfg: TrainConfig, data: AprData, c2w: torch.Tensor,
                  hist: torch.Tensor) -> torch.Tensor:
    """NeRF renders ``[B, H, W, 3]`` (no gradient) at the APR resolution divided by
    ``apr.render_downsample`` (1: full resolution), upsampled bilinearly to the APR input
    size."""
    k, small = data.intrinsics, _render_intrinsics(cfg, data)
    s = settings_of(cfg, data)
    out = []
    for i in range(c2w.shape[0]):
        out.append(nerf.render_image(c2w[i], small, hist[i:i + 1], s,
                                     chunk=cfg.render.chunk).rgb)
    return _upsampled(torch.stack(out), k)


def _render_grad(nerf: NerfModel, cfg: TrainConfig, data: AprData, c2w: torch.Tensor,
                 hist: torch.Tensor) -> torch.Tensor:
    """One render ``[1, H, W, 3]`` differentiable with respect to ``c2w`` ``[1, 3, 4]`` (at the
    resolution of :func:`_render_small`)."""
    k, small = data.intrinsics, _render_intrinsics(cfg, data)
    rays = image_rays(c2w, small)
    out = nerf.render_rays(rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3), hist,
                           settings_of(cfg, data))
    return _upsampled(out.rgb.reshape(1, small.height, small.width, 3), k)


def _posemap(nerf, cfg, data, c2w, hist, *, grad: bool) -> torch.Tensor:
    s = settings_of(cfg, data, detach_weights=not grad)
    k = data.intrinsics
    return nerf.render_posemap(c2w, k, hist, s, stride=posemap_stride_for(
        cfg.render.posemap_stride, k.height, k.width))


@torch.no_grad()
def predict(apr: AprNet, images_u8: torch.Tensor | Field, batch: int = 16) -> torch.Tensor:
    """Predicted ``c2w`` ``[B, 3, 4]`` (rotation projected onto SO(3)) of uint8 images."""
    out = []
    for i in range(0, images_u8.shape[0], batch):
        x = _f32(images_u8[i:i + batch]).to(apr.device)
        out.append(pose12_to_c2w(apr(x).pose.double()).cpu())
    return torch.cat(out, 0) if out else torch.zeros(0, 3, 4, dtype=torch.float64)


def evaluate(apr: AprNet, images_u8: torch.Tensor | Field, c2w: torch.Tensor, scale: float,
             ctx: Context | None = None) -> dict[str, Any]:
    """Median / mean errors (``t_err_m`` in dataset units, ``r_err_deg``) and recalls
    (``ctx``: each rank predicts its share of the images)."""
    ctx = ctx or Context()
    pred = ctx.gather_cat(predict(apr, images_u8[ctx.share(images_u8.shape[0])]))
    t_err, r_err = pm_metrics.pose_errors(pred, c2w.double())
    s = pm_metrics.summarize(t_err / scale, r_err)
    return {"median_t_err_m": s.median_t_err_m, "median_r_err_deg": s.median_r_err_deg,
            "mean_t_err_m": s.mean_t_err_m, "mean_r_err_deg": s.mean_r_err_deg,
            "recalls": dict(s.recalls), "n": s.n}


def _mean_pose12(data: AprData) -> torch.Tensor:
    """The mean of the training poses' 12 numbers ``[12]`` float64 (not a rotation)."""
    return data.train_c2w.double()[:, :3, :4].reshape(-1, 12).mean(0)


def _mean_pose_errors(data: AprData, c2w: torch.Tensor) -> dict[str, Any]:
    """Median errors of always predicting the mean training pose (mean position, rotation =
    the SO(3) projection of the mean rotation matrix) against poses ``c2w``."""
    pred = pose12_to_c2w(_mean_pose12(data)[None]).expand(c2w.shape[0], 3, 4)
    t_err, r_err = pm_metrics.pose_errors(pred, c2w.double())
    t_med, r_med = pm_metrics.median_errors(t_err / data.scale, r_err)
    return {"median_t_err_m": t_med, "median_r_err_deg": r_med}


def mean_pose_baseline(data: AprData) -> dict[str, Any]:
    """Errors on the test part of always predicting the mean training pose."""
    return _mean_pose_errors(data, data.test_c2w)


def _score(e: dict[str, Any], ref: dict[str, Any]) -> float:
    """Model selection: medians normalised by the mean-pose baseline's on the same split."""
    return (e["median_t_err_m"] / max(ref["median_t_err_m"], 1e-9)
            + e["median_r_err_deg"] / max(ref["median_r_err_deg"], 1e-9))


class _Views:
    """NeRF renders (kept as uint8) and PoseMaps at fixed poses ``c2w`` with histograms
    ``hist``, each made when a step first reads it (the NeRF is frozen), in the order the
    reads ask for them. They are :class:`pmrs.store.LazyRows`: in a distributed run one
    shared file per machine holds them, so a view rendered by one rank is read by the others
    (constructing them is then a collective call)."""

    def __init__(self, c2w: torch.Tensor, hist, cfg: TrainConfig, data: AprData, *,
                 ctx: Context | None = None, name: str = "views") -> None:
        self.c2w, self.hist = c2w, hist
        self._args: tuple = ()
        k = data.intrinsics
        s = posemap_stride_for(cfg.render.posemap_stride, k.height, k.width)
        n = c2w.shape[0]
        cache_dir = cfg.data.cache_dir
        self._images = LazyRows(n, {"v": ((k.height, k.width, 3), torch.uint8)},
                                lambda rows: {"v": self._make(rows, False)},
                                name=f"{name}-renders", ctx=ctx, cache_dir=cache_dir)
        self._posemaps = LazyRows(
            n, {"v": ((k.height // s, k.width // s, cfg.model.pose_feature_dim),
                      torch.float32)},
            lambda rows: {"v": self._make(rows, True)}, name=f"{name}-posemaps", ctx=ctx,
            cache_dir=cache_dir)

    def _make(self, rows: list[int], posemap: bool) -> torch.Tensor:
        nerf, cfg, data, device = self._args
        c, h = self.c2w[rows].to(device), self.hist[rows].to(device)
        with torch.no_grad():
            if posemap:
                return _posemap(nerf, cfg, data, c, h, grad=False).cpu()
            return _u8(_render_small(nerf, cfg, data, c, h).cpu())

    def repose(self, c2w: torch.Tensor, hist, generation: int) -> None:
        """New poses (the RVS pool's next refresh, ``generation`` > the last): every view
        counts as missing again."""
        self.c2w, self.hist = c2w, hist
        self._images.reset(generation)
        self._posemaps.reset(generation)

    def renders(self, nerf, cfg, data, idx: list[int], device) -> torch.Tensor:
        """Renders ``[len(idx), H, W, 3]`` float32 in ``[0, 1]`` of views ``idx``."""
        self._args = (nerf, cfg, data, device)
        return _f32(self._images["v"][list(idx)]).to(device)

    def posemaps(self, nerf, cfg, data, idx: list[int], device) -> torch.Tensor:
        """PoseMaps of views ``idx``."""
        self._args = (nerf, cfg, data, device)
        return self._posemaps["v"][list(idx)].to(device)


class _RvsPool:
    """``apr.rvs_pool`` RVS views (perturbed training poses, their :class:`_Views`), drawn
    afresh (seeded by the refresh index) every ``apr.rvs_refresh_every`` steps. One process
    renders the whole pool at each refresh (its PoseMaps in one batch); in a distributed run
    each rank renders a view when one of its shares first reads it, into the machine's shared
    :class:`_Views`, so the pool is sharded, not copied. (The two give the same views up to
    float rounding: a batched render's matrix products may round differently.)"""

    def __init__(self) -> None:
        self.index = -1
        self.views: _Views | None = None
        self.teacher: AprNet | None = None  # PMNet_ud: the frozen starting model's features
        self.pseudo_c2w: torch.Tensor | None = None  # PMNet_ud: refined pseudo-labels [U, 3, 4]

    def get(self, nerf, cfg, data, step, device, ctx: Context | None = None) -> _Views:
        """The pool's views at ``step`` (a collective call in a distributed run)."""
        a = cfg.apr
        index = step // a.rvs_refresh_every
        if self.views is None or index != self.index:
            gen = torch.Generator().manual_seed(_apr_seed(cfg, 11, index))
            idx = torch.randint(data.train_c2w.shape[0], (a.rvs_pool,), generator=gen)
            trans = a.rvs_trans_m if a.rvs_trans_m is not None else cfg.stage2.perturb_trans_m
            rot = a.rvs_rot_deg if a.rvs_rot_deg is not None else cfg.stage2.perturb_rot_deg
            c2w = pm_rvs.perturb_poses(data.train_c2w[idx], trans * data.scale, rot,
                                       seed=_apr_seed(cfg, 12, index),
                                       clamp_positions=data.train_c2w)
            if self.views is None:
                self.views = _Views(c2w, data.train_hist[idx], cfg, data, ctx=ctx, name="rvs")
            else:
                # Generations count from 1: a fresh store is generation 0 with nothing made.
                self.views.repose(c2w, data.train_hist[idx], index + 1)
            self.index = index
            if ctx is None or not ctx.active:
                every = list(range(a.rvs_pool))
                self.views.renders(nerf, cfg, data, every, device)
                self.views.posemaps(nerf, cfg, data, every, device)
        return self.views


_SHARED_VIEWS: dict[str, _Views] = {}


def _training_views(cfg: TrainConfig, data: AprData, ctx: Context | None = None) -> _Views:
    """The :class:`_Views` at the true training poses. One per NeRF checkpoint and data
    configuration is shared by the runs of a process (e.g. the demo's experiments); in a
    distributed run one per machine is shared by its ranks (a collective call)."""
    d = config_to_dict(cfg)
    key = json.dumps([str(ckpt.latest_checkpoint(cfg.run_dir)), d["data"], d["render"],
                      d["model"], d["apr"]["train_fraction"], d["apr"]["val_stride"],
                      d["apr"]["render_downsample"], d["apr"]["downsample"],
                      ctx.world if ctx else 1],
                     sort_keys=True)
    if key not in _SHARED_VIEWS:
        _SHARED_VIEWS[key] = _Views(data.train_c2w, data.train_hist, cfg, data, ctx=ctx,
                                    name="train-views")
    return _SHARED_VIEWS[key]


def _weights(cfg: TrainConfig, step: int) -> dict[str, float]:
    a = cfg.apr
    e = a.experiment
    on = step >= int(a.posemap_start * a.steps)
    return {"pose": a.w_pose, "image": a.w_image,
            "posemap": a.w_posemap if (e in (2, 4) and on) else 0.0,
            "rvs": a.w_rvs if a.rvs_batch > 0 else 0.0,
            "rvs_posemap": a.w_rvs_posemap if (e in (3, 4) and a.rvs_batch > 0 and on)
            else 0.0}


POSE_HEAD = ("pose_head.weight", "pose_head.bias")
"""The pose head's parameters (the last layer, linear C -> 12): where ``apr.balance_on =
"head"`` measures each term's gradient."""

POSE12_ROTATION = (0, 1, 2, 4, 5, 6, 8, 9, 10)
"""Indices of the rotation entries in the 12 numbers of a pose (row-major 3x4 ``[R | t]``)."""
POSE12_TRANSLATION = tuple(i for i in range(12) if i not in POSE12_ROTATION)
"""Indices of the translation entries (3, 7, 11): the others."""


def _decoupled(pred12: torch.Tensor, target_c2w: torch.Tensor,
               rotation_rows: torch.Tensor) -> torch.Tensor:
    """``apr.posemap_decouple``: ``[B, 12]`` poses whose rows ``rotation_rows`` (bool ``[B]``)
    keep the predicted rotation with the target's translation and whose other rows keep the
    predicted translation with the target's rotation; the gradient reaches only the kept
    predicted entries."""
    target = target_c2w[:, :3, :4].reshape(-1, 12).to(pred12)
    rot = torch.zeros(12, dtype=torch.bool, device=pred12.device)
    rot[list(POSE12_ROTATION)] = True
    rows = rotation_rows.to(pred12.device).unsqueeze(1)
    keep = torch.where(rows, rot.unsqueeze(0), ~rot.unsqueeze(0))
    return torch.where(keep, pred12, target)


def _apr_step(apr, nerf, cfg, data, opt, step, device, cache: _Views, pool: _RvsPool,
              ctx: Context | None = None, *, merge: bool = True):
    """One APR / PMNet step. ``merge`` (with ``apr.balance_on = "head"``, which needs each
    term's gradient at the pose outputs only): the real batch and the RVS views through the
    APR in one pass (batch norm in train mode for the real images, in eval mode for the
    renders, as two passes would: ``AprNet(train_rows=)``), and the PoseMaps of L_posemap and
    of L_rvs's PoseMap term in one render (:func:`_posemap_terms`). False: two passes and
    two renders, the path before, kept for the test that compares the two."""
    ctx = ctx or Context()
    a = cfg.apr
    w = _weights(cfg, step)
    for g in opt.param_groups:
        g["lr"] = lr_schedule(a.lr, a.lr_final, step, a.steps)
    gen = torch.Generator().manual_seed(_apr_seed(cfg, 10, step))
    n = data.train_images.shape[0]
    # Every rank draws the whole batch and keeps its share (pmrs.distributed); ``frac`` is
    # each term's share of the batch it averages over.
    batch = torch.randperm(n, generator=gen)[:a.batch_size].tolist()
    idx = batch[ctx.share(len(batch))]
    frac = {"pose": ctx.weight(len(batch)), "posemap": ctx.weight(len(batch))}
    images = _f32(data.train_images[idx]).to(device)
    gt = data.train_c2w[idx].to(device)
    j: list[int] = []
    if w["rvs"] > 0 or w["rvs_posemap"] > 0:
        p = pool.get(nerf, cfg, data, step, device, ctx)
        j_all = torch.randint(p.c2w.shape[0], (a.rvs_batch,), generator=gen).tolist()
        j = j_all[ctx.share(len(j_all))]
        frac["rvs"] = frac["rvs_posemap"] = ctx.weight(len(j_all))
    r_out = None
    if merge and a.balance_on == "head" and idx and j:
        # One pass through the backbone for both batches (its convolutions on 10 images cost
        # less than on 8 and then 2); the head rule takes every term's gradient at the pose
        # outputs, so one backward pass serves both.
        both = apr(torch.cat([images, p.renders(nerf, cfg, data, j, device)]),
                   train_rows=len(idx)).pose
        out, r_out = AprOutput(both[:len(idx)], None), AprOutput(both[len(idx):], None)
    else:
        out = apr(images, train=True, features=w["image"] > 0)
    terms: dict[str, torch.Tensor] = {"pose": pose_loss(out.pose, gt)}
    extra: dict[str, float] = {}
    if w["image"] > 0:
        # The first image_pairs of the batch (in a distributed run: of the rank's share,
        # their number its share of image_pairs; the negatives come from the share).
        k_all = a.image_pairs if a.image_pairs else len(batch)
        k = min(len(idx), ctx.count(k_all))
        frac["image"] = k / k_all
    if w["image"] > 0 and k >= 2:
        rendered = cache.renders(nerf, cfg, data, idx[:k], device)
        # Rendered and RVS views are normalised with the running statistics of the real
        # images (batch norm in evaluation mode): a batch of 2-4 renders has statistics of its
        # own that would pull every running mean towards the rendered domain and make the
        # gradient of L_rvs fight L_pose's (measured: cosine -0.7 to +0.7 from step to step).
        f_r = apr(rendered, train=False, features=True).features
        assert out.features is not None  # asked for above, with w["image"] > 0
        terms["image"], extra = triplet_loss(out.features[:k], f_r, a.triplet_margin,
                                             return_stats=True)
    if a.posemap_decouple:
        # Which rows of the batch (and of the RVS batch) render the predicted rotation (else
        # the predicted translation); a stream of its own, so the draws above and below are
        # those of a run without it.
        blocks = torch.Generator().manual_seed(_apr_seed(cfg, 13, step))
        rot_rows = torch.rand(len(batch), generator=blocks) < 0.5
        rvs_rot_rows = torch.rand(a.rvs_batch, generator=blocks) < 0.5
    # The PoseMap terms' renders (term, the pose rendered, its histograms, the term's loss
    # and its target PoseMap), rendered below.
    renders: list[_Render] = []
    if w["posemap"] > 0:
        pose = (_decoupled(out.pose, gt, rot_rows[ctx.share(len(batch))])
                if a.posemap_decouple else out.pose)
        target = cache.posemaps(nerf, cfg, data, idx, device)
        renders.append(("posemap", pose, data.train_hist[idx].to(device), posemap_loss,
                        target))
    if j:  # RVS views this step (and on this rank)
        if r_out is None:
            r_out = apr(p.renders(nerf, cfg, data, j, device), train=False)
        rvs_c2w = p.c2w[j].to(device)
        terms["rvs"] = pose_loss(r_out.pose, rvs_c2w)
        if w["rvs_posemap"] > 0:
            pose = (_decoupled(r_out.pose, rvs_c2w, rvs_rot_rows[ctx.share(len(j_all))])
                    if a.posemap_decouple else r_out.pose)
            target = p.posemaps(nerf, cfg, data, j, device)
            renders.append(("rvs_posemap", pose, p.hist[j].to(device), posemap_l2_loss,
                            target))
    if a.balance_on == "head":
        # Every term reaches the network through a pose output (L_image, which reads the
        # features, is ruled out by the config's check).
        through = {"pose": out.pose, "posemap": out.pose}
        if r_out is not None:
            through.update(rvs=r_out.pose, rvs_posemap=r_out.pose)
        given = _posemap_terms(nerf, cfg, data, renders, terms, w, through, merge=merge)
        named = apr.named_parameters()
        stats = _optimise_on_head(opt, terms, w, through, [named[n] for n in POSE_HEAD],
                                  a.grad_clip, a.max_grad_ratio, ctx=ctx, frac=frac,
                                  project=a.project_conflicts, given=given,
                                  blocks=a.balance_blocks)
    else:
        _posemap_terms(nerf, cfg, data, renders, terms, w, {}, merge=False)
        stats = _optimise(opt, terms, w, a.grad_clip, a.max_grad_ratio, ctx=ctx, frac=frac,
                          project=a.project_conflicts)
    _sync_buffers(apr, ctx)
    if w["image"] > 0 and ctx.active:  # the same keys on every rank, for the reduction
        extra = ctx.mean(extra or {k: 0.0 for k in TRIPLET_STATS}, frac["image"])
    return {**stats, **extra}


_Render = tuple[str, torch.Tensor, torch.Tensor,
                Callable[[torch.Tensor, torch.Tensor], torch.Tensor], torch.Tensor]
"""One PoseMap term's render in :func:`_apr_step`: (term, the pose ``[B, 12]`` rendered, its
histograms, the term's loss of a rendered and a target PoseMap, the target)."""


def _posemap_terms(nerf, cfg, data, renders: list[_Render], terms: dict[str, torch.Tensor],
                   weights: dict[str, float], through: dict[str, torch.Tensor], *,
                   merge: bool) -> dict[str, torch.Tensor]:
    """Render the PoseMap terms of one step, ``renders``: (term, the pose ``[B, 12]`` rendered,
    its histograms, the term's loss of a rendered and a target PoseMap, the target); each loss
    goes into ``terms``.

    Without ``merge`` (or with fewer than two terms; a term is only given for a non-empty
    batch) each term has a render
    of its own, attached to the network's graph, and nothing is returned. With ``merge`` (the
    head rule, which needs each term's gradient at the pose outputs ``through`` only) all poses
    are rendered in one call from a detached copy, and one backward pass of the weighted sum of
    the terms there gives each term's gradient at its own rows (each PoseMap depends on its own
    pose alone), carried on to ``through[k]`` where the rendered pose is not that output itself
    (``apr.posemap_decouple``); returned as term -> gradient of ``weights[k] * L_k`` at
    ``through[k]``. One call instead of two saves the per-call work of a render (measured on
    lego's Exp. 4 step: 8 + 2 images 48.5 + 19.6 ms forward and backward, together 54.5 ms);
    the PoseMaps and gradients are those of separate renders (measured bit-identical there;
    tested against them)."""
    if not merge or len(renders) < 2:
        for k, pose, hist, loss, target in renders:
            terms[k] = loss(_posemap(nerf, cfg, data, pose12_to_c2w(pose), hist, grad=True),
                            target)
        return {}
    leaf = torch.cat([r[1].detach() for r in renders]).requires_grad_()
    pm = _posemap(nerf, cfg, data, pose12_to_c2w(leaf), torch.cat([r[2] for r in renders]),
                  grad=True)
    rows: dict[str, tuple[int, int]] = {}
    start = 0
    for k, pose, _, loss, target in renders:
        rows[k] = (start, pose.shape[0])
        terms[k] = loss(pm[start:start + pose.shape[0]], target)
        start += pose.shape[0]
    total = sum(weights[k] * terms[k] for k in rows)
    if not isinstance(total, torch.Tensor) or not total.requires_grad:
        return {}  # no ray met an occupied cell: no gradient, as with separate renders
    (g,) = torch.autograd.grad(total, leaf)
    given: dict[str, torch.Tensor] = {}
    for k, pose, *_ in renders:
        s, n = rows[k]
        g_k = g[s:s + n]
        given[k] = g_k if pose is through[k] else torch.autograd.grad(
            pose, through[k], grad_outputs=g_k, retain_graph=True)[0]
    return given


def _ud_step(apr, nerf, cfg, data, opt, step, device, cache: _Views, pool: _RvsPool,
             ctx: Context | None = None):
    ctx = ctx or Context()
    f = cfg.finetune
    gen = torch.Generator().manual_seed(_apr_seed(cfg, 20, step))
    u = data.unlabelled_images.shape[0]
    batch = torch.randint(u, (f.batch_size,), generator=gen).tolist()
    idx = batch[ctx.share(len(batch))]
    frac = {"image": ctx.weight(len(batch))}
    if f.experiment == 6 and f.w_posemap > 0:
        frac["posemap"] = ctx.weight(len(batch))
    # An empty share (batch_size < world size) has the anchor's term alone.
    if pool.pseudo_c2w is not None and f.w_pseudo > 0:
        frac["pseudo"] = ctx.weight(len(batch))
    terms = _ud_terms(apr, nerf, cfg, data, idx, device, pool.teacher,
                      pool.pseudo_c2w) if idx else {}
    if f.w_pose > 0:
        # The L_pose anchor: labelled training images (batch norm in evaluation mode, as for
        # the unlabelled ones) keep the model where its labels are while the self-supervised
        # terms, bounded against it, adapt it to the unlabelled views.
        n = data.train_images.shape[0]
        anchor = torch.randperm(n, generator=gen)[:f.pose_batch].tolist()
        j = anchor[ctx.share(len(anchor))]
        frac["pose"] = ctx.weight(len(anchor))
        if j:
            lab = apr(_f32(data.train_images[j]).to(device), train=False)
            terms["pose"] = pose_loss(lab.pose, data.train_c2w[j].to(device))
    return _optimise(opt, terms, {"image": f.w_image, "posemap": f.w_posemap,
                                  "pose": f.w_pose, "pseudo": f.w_pseudo}, cfg.apr.grad_clip,
                     cfg.apr.max_grad_ratio, ctx=ctx, frac=frac,
                     balanced=BALANCED_TERMS + (("pseudo",) if f.bound_pseudo else ()),
                     project=cfg.apr.project_conflicts)


def _pseudo_labels(teacher: AprNet, nerf, cfg: TrainConfig, data) -> torch.Tensor:
    """``finetune.pseudo_iterations``: the starting model's poses of the unlabelled images
    refined against the NeRF-P (:func:`pmrs.refine.refine`, its defaults otherwise, each
    image's own luminance histogram) ``[U, 3, 4]`` float32. Deterministic, from the starting
    model, so every rank and a resumed run compute the same labels."""
    images = data.unlabelled_images.all()
    init = predict(teacher, images).float()
    out = refine(nerf, images, data.intrinsics, init.to(nerf.device), settings_of(cfg, data),
                 iterations=cfg.finetune.pseudo_iterations)
    return out.c2w[:, :3].float().cpu()


def _ud_terms(apr, nerf, cfg, data, idx: list[int], device, teacher,
              pseudo_c2w: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """PMNet_ud's self-supervised terms on unlabelled images ``idx`` (and, with
    ``pseudo_c2w``, L_pose against their refined pseudo-labels)."""
    f = cfg.finetune
    images = _f32(data.unlabelled_images[idx]).to(device)
    hist = data.unlabelled_hist[idx].to(device)
    out = apr(images, train=False)
    c2w = pose12_to_c2w(out.pose)
    renders = torch.cat([_render_grad(nerf, cfg, data, c2w[i:i + 1], hist[i:i + 1])
                         for i in range(len(idx))], 0)
    # The feature-metric term compares features of a frozen copy of the starting model
    # (``teacher``, DFNet's fixed feature extractor): its gradient reaches the APR only
    # through the render at the predicted pose. With the APR's own, changing features the
    # loss could fall by making real and rendered features alike instead of moving the pose.
    with torch.no_grad():
        f_real = teacher(images, features=True).features
    terms = {"image": feature_loss(f_real, teacher(renders, features=True).features)}
    if f.experiment == 6 and f.w_posemap > 0:
        r_out = apr(renders, train=False)
        pm_a = _posemap(nerf, cfg, data, c2w, hist, grad=True)
        pm_b = _posemap(nerf, cfg, data, pose12_to_c2w(r_out.pose), hist, grad=True)
        terms["posemap"] = posemap_loss(pm_a, pm_b)
    if pseudo_c2w is not None and f.w_pseudo > 0:
        terms["pseudo"] = pose_loss(out.pose, pseudo_c2w[idx].to(device))
    return terms


def _sync_buffers(apr: AprNet, ctx) -> None:
    """Batch norm's running statistics averaged over the ranks (each rank normalised its own
    share), so that every rank evaluates the same model."""
    if ctx.active:
        ctx.average_([v for k, v in apr.named_parameters().items()
                      if k.endswith(("running_mean", "running_var"))])


def _norm(grads) -> torch.Tensor:
    """The global L2 norm of a list of gradients (None entries skipped)."""
    gs = [g.detach() for g in grads if g is not None]
    if not gs:
        return torch.zeros(())
    return torch.linalg.vector_norm(torch.stack(torch._foreach_norm(gs)))


BALANCED_TERMS = ("image", "posemap", "rvs_posemap")
"""The terms whose gradient :func:`_optimise` bounds against L_pose's: L_image and the PoseMap
terms. L_rvs is not bounded: it is L_pose's own L2 on rendered views (measured on lego, its
gradient is 1.5-3x L_pose's throughout, as a second batch of the same loss would be)."""


TRIPLET_STATS = ("triplet_active", "triplet_d_pos", "triplet_d_neg")


class _Rule:
    """The balancing rule of :func:`_optimise` on per-term gradients ``per`` (term -> a tuple of
    gradients, None where a tensor has none; those of projected terms are replaced by their
    projection): ``norms`` (after any projection), ``cos`` (of each unprojected gradient to
    L_pose's), ``projected`` (1 / 0 per bounded term, with ``project``), ``coef`` (the
    projection's ``c_k``: the term's gradient became ``g_k - c_k g_pose``) and ``scale``."""

    def __init__(self, per: dict[str, Any], active: list[str], balanced: tuple[str, ...],
                 max_ratio: float, project: bool) -> None:
        self.norms = norms = {k: _norm(g) for k, g in per.items()}
        self.ref = ref = norms.get("pose")
        # Cosine of each term's gradient to L_pose's (before any projection): > 0 helps
        # L_pose, < 0 fights it.
        self.cos: dict[str, float] = {}
        self.dot: dict[str, float] = {}
        self.raw = dict(norms)  # before any projection
        self.projected: dict[str, float] = {}
        self.coef: dict[str, float] = {}
        if ref is not None and float(ref) > 0:
            gp = per["pose"]
            for k in active:
                if k == "pose" or float(norms[k]) <= 0:
                    continue
                dot = sum(float((a.detach() * b.detach()).sum()) for a, b in zip(per[k], gp)
                          if a is not None and b is not None)
                self.dot[k] = dot
                self.cos[k] = dot / (float(norms[k]) * float(ref))
                if project and k in balanced:
                    self.projected[k] = 1.0 if dot < 0 else 0.0
                    if dot < 0:
                        c = self.coef[k] = dot / float(ref) ** 2
                        per[k] = tuple(
                            (a if b is None else (-c * b if a is None else a - c * b))
                            for a, b in zip(per[k], gp))
                        norms[k] = _norm(per[k])
        self.scale = {k: 1.0 for k in active}
        if max_ratio > 0 and ref is not None:
            for k in active:
                if k in balanced and float(norms[k]) > 0:
                    self.scale[k] = min(1.0, max_ratio * float(ref) / float(norms[k]))


def _begin(opt, terms: dict[str, torch.Tensor], weights: dict[str, float],
           frac: dict[str, float] | None) -> tuple[list[str], list[torch.Tensor]]:
    """The step's active terms (weighted, and present on some rank: the keys of ``frac``
    where given) and trainable parameters; the gradients cleared."""
    keys = frac if frac is not None else terms
    # The order of ``weights`` (the same on every rank) fixes the order of the sums.
    active = [k for k in weights if k in keys and weights[k] > 0]
    params = [p for g in opt.param_groups for p in g["params"] if p.requires_grad]
    opt.zero_grad(set_to_none=True)
    return active, params


def _step(opt, params: list[torch.Tensor], terms: dict[str, torch.Tensor],
          weights: dict[str, float], active: list[str], rule: _Rule | _Blocks, clip: float,
          ctx: Context, frac: dict[str, float] | None) -> dict[str, float]:
    """Clip the gradients in ``p.grad``, step, and the statistics of :func:`_optimise`."""
    with_grad = [p for p in params if p.grad is not None]
    norm = torch.nn.utils.clip_grad_norm_(with_grad, clip if clip > 0 else float("inf")) \
        if with_grad else torch.zeros(())
    opt.step()
    values = {k: float(v.detach()) for k, v in terms.items()}
    if ctx.active and frac:
        values = ctx.mean({k: values.get(k, 0.0) * frac[k] for k in frac}, 1.0)
    loss = sum(rule.scale[k] * weights[k] * values[k] for k in active)
    stats = {"loss": float(loss), "grad_norm": float(norm)}
    stats.update({f"L_{k}": v for k, v in values.items()})
    stats.update(_rule_stats(rule, active))
    return stats


def _rule_stats(rule: _Rule | _Blocks, active: list[str], suffix: str = "") -> dict[str, float]:
    """A rule's statistics per active term ``k``: ``gnorm_k``, ``scale_k``, ``share_k``
    (against L_pose), ``cos_k`` and ``projected_k`` where the rule has them, each name ending
    in ``suffix`` (a block's, ``apr.balance_blocks``)."""
    stats: dict[str, float] = {}
    ref = rule.ref
    for k in active:
        stats[f"gnorm_{k}{suffix}"] = float(rule.norms[k])
        stats[f"scale_{k}{suffix}"] = rule.scale[k]
        if ref is not None and float(ref) > 0:
            stats[f"share_{k}{suffix}"] = rule.scale[k] * float(rule.norms[k]) / float(ref)
        if k in rule.cos:
            stats[f"cos_{k}{suffix}"] = rule.cos[k]
        if k in rule.projected:
            stats[f"projected_{k}{suffix}"] = rule.projected[k]
    return stats


def _block_masks(like: torch.Tensor) -> list[torch.Tensor]:
    """``apr.balance_blocks``: 0/1 masks ``[12]`` (dtype and device of ``like``) of the
    rotation entries and of the translation entries of a pose's 12 numbers."""
    rot = torch.zeros(12, dtype=like.dtype, device=like.device)
    rot[list(POSE12_ROTATION)] = 1.0
    return [rot, 1.0 - rot]


def _root_sum_squares(values: list[float]) -> float:
    """The norm of a gradient from the norms of its orthogonal blocks."""
    return sum(v * v for v in values) ** 0.5


BLOCK_NAMES = ("rot", "trans")
"""Suffixes of the per-block statistics of ``apr.balance_blocks`` (:func:`_optimise_on_head`)."""


class _Blocks:
    """The statistics of :func:`_step` for the rules of several blocks (``apr.balance_blocks``):
    each term's gradient is the sum of its blocks' (orthogonal: disjoint rows of the pose head),
    so its norm is the root of the blocks' squared norms, its cosine to L_pose's the blocks'
    summed dot products over the two norms, and its effective scale the norm of its scaled
    blocks over its norm."""

    def __init__(self, rules: list[_Rule], active: list[str]) -> None:
        total = _root_sum_squares
        f64 = torch.float64  # the totals as computed (float32 would round a share past its bound)
        self.norms = {k: torch.tensor(total([float(r.norms[k]) for r in rules]), dtype=f64)
                      for k in active}
        refs = [float(r.ref) for r in rules if r.ref is not None]
        self.ref = torch.tensor(total(refs), dtype=f64) if len(refs) == len(rules) else None
        self.scale: dict[str, float] = {}
        for k in active:
            n = float(self.norms[k])
            self.scale[k] = (total([r.scale[k] * float(r.norms[k]) for r in rules]) / n
                             if n > 0 else 1.0)
        self.cos: dict[str, float] = {}
        if self.ref is not None and float(self.ref) > 0:
            for k in active:
                raw = total([float(r.raw[k]) for r in rules])
                if k != "pose" and any(k in r.dot for r in rules) and raw > 0:
                    self.cos[k] = sum(r.dot.get(k, 0.0) for r in rules) / (raw * float(self.ref))
        self.projected = {k: max(r.projected.get(k, 0.0) for r in rules)
                          for k in active if any(k in r.projected for r in rules)}


def _optimise_on_head(opt, terms: dict[str, torch.Tensor], weights: dict[str, float],
                      through: dict[str, torch.Tensor], head: list[torch.Tensor], clip: float,
                      max_ratio: float, *, ctx: Context | None = None,
                      frac: dict[str, float] | None = None,
                      balanced: tuple[str, ...] = BALANCED_TERMS,
                      project: bool = False,
                      given: dict[str, torch.Tensor] | None = None,
                      blocks: str = "none") -> dict[str, float]:
    """:func:`_optimise`'s rule (bound, projection, the same statistics) measured on the
    gradient of the pose head's parameters ``head`` instead of all parameters, with one
    backward pass through the network for the whole step (``apr.balance_on = "head"``).

    Every term ``k`` must reach the network only through the pose output ``through[k]``
    (``[B, 12]``; terms on one batch share its tensor): its gradient there, ``o_k``, is taken
    first (through the renders of the PoseMap terms, not the backbone); its head gradient
    ``J_head^T o_k`` (a linear layer's backward) feeds the rule; the rule's result
    ``g_pose + sum_k s_k (g_k - c_k g_pose)`` is linear in the ``o_k``, so one backward of
    ``(1 - sum_k s_k c_k) o_pose + sum_k s_k o_k`` from the outputs gives it exactly. The head's
    part of that gradient is what the rule saw; the rest of the network follows the same
    coefficients. Distributed: the head gradients are reduced per term, the whole gradient once
    after the backward pass. ``given``: terms whose gradient at ``through[k]`` (of
    ``weights[k] * L_k``) was already taken (:func:`_posemap_terms`' one render).

    ``blocks`` (``apr.balance_blocks``): ``"none"``, the rule on the whole pose; ``"all"``, the
    rule applied to the rotation entries and to the translation entries of the poses separately
    (the head's rows of each block: ``o_k`` masked to the block), each block with its own bound
    against L_pose's gradient in that block, its own projection and coefficients;
    ``"projection"``, the projection per block (a block of a term that opposes L_pose's same
    block loses its component along it) and one bound per term on the whole, from the norm of
    its projected blocks against L_pose's whole gradient. The backward pass takes ``o_k`` times
    each block's coefficient on its entries. Besides the totals (:class:`_Blocks`), the
    statistics then hold each block's ``gnorm_k_<b>``, ``scale_k_<b>``, ``share_k_<b>``,
    ``cos_k_<b>`` and ``projected_k_<b>`` (``b`` in :data:`BLOCK_NAMES`)."""
    if blocks not in ("none", "projection", "all"):
        raise ConfigError(f"apr.balance_blocks: expected \"none\", \"projection\" or \"all\", "
                          f"got {blocks!r}")
    ctx = ctx or Context()
    given = given or {}
    active, params = _begin(opt, terms, weights, frac)
    at_output: dict[str, torch.Tensor] = {}
    per: dict[str, Any] = {}
    for k in active:
        o = given.get(k)
        if o is None and k in terms and terms[k].requires_grad:
            (o,) = torch.autograd.grad(weights[k] * terms[k], through[k], retain_graph=True,
                                       allow_unused=True)
        h: tuple[torch.Tensor | None, ...] = (None,) * len(head)
        if o is not None:
            at_output[k] = o
            h = torch.autograd.grad(through[k], head, grad_outputs=o, retain_graph=True,
                                    allow_unused=True)
        per[k] = ctx.reduce_grads(h, frac[k], head) if ctx.active and frac else h
    split = blocks != "none"
    masks: list[torch.Tensor | None] = list(_block_masks(head[0])) if split else [None]
    # A block's head gradient is the head gradient's rows of the block's outputs (the head's
    # parameters have the 12 pose outputs as their first dimension), as if ``o_k`` were masked.
    pers = [per] if not split else [
        {k: tuple(None if g is None else g * m.view(-1, *([1] * (g.dim() - 1))) for g in h)
         for k, h in per.items()} for m in masks if m is not None]
    rules = [_Rule(p, active, balanced, max_ratio if blocks != "projection" else 0.0,
                   project) for p in pers]
    refs = [float(r.ref) for r in rules if r.ref is not None]
    if blocks == "projection" and max_ratio > 0 and len(refs) == len(rules):
        # Projected per block, bounded on the whole pose: one scale per term from the norms
        # of its projected blocks against L_pose's whole gradient.
        ref = _root_sum_squares(refs)
        for k in active:
            n = _root_sum_squares([float(r.norms[k]) for r in rules])
            if k in balanced and n > 0:
                for r in rules:
                    r.scale[k] = min(1.0, max_ratio * ref / n)
    mults = []
    for rule in rules:
        mult = {k: rule.scale[k] for k in active}
        if "pose" in mult:
            mult["pose"] = 1.0 - sum(rule.scale[k] * c for k, c in rule.coef.items())
        mults.append(mult)
    outs: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
    for k, o in at_output.items():
        f = frac[k] if ctx.active and frac else 1.0
        if len(masks) == 1:
            g = o * (mults[0][k] * f)
        else:
            g = o * sum(m * (mult[k] * f) for m, mult in zip(masks, mults) if m is not None)
        t = through[k]
        prev = outs.get(id(t))
        outs[id(t)] = (t, g if prev is None else prev[1] + g)
    if outs:
        torch.autograd.backward([t for t, _ in outs.values()], [g for _, g in outs.values()])
    if ctx.active:
        ctx.reduce_param_grads(params, 1.0)
    if not split:
        return _step(opt, params, terms, weights, active, rules[0], clip, ctx, frac)
    stats = _step(opt, params, terms, weights, active, _Blocks(rules, active), clip, ctx, frac)
    for name, rule in zip(BLOCK_NAMES, rules):
        stats.update(_rule_stats(rule, active, f"_{name}"))
    return stats


def _optimise(opt, terms: dict[str, torch.Tensor], weights: dict[str, float],
              clip: float, max_ratio: float, *, ctx: Context | None = None,
              frac: dict[str, float] | None = None,
              balanced: tuple[str, ...] = BALANCED_TERMS,
              project: bool = False) -> dict[str, float]:
    """One optimiser step on the weighted terms, with loss balancing.

    Each term's gradient ``g_k = d(w_k L_k) / d(params)`` is taken on its own. With
    ``max_ratio > 0`` and an L_pose term, every term of ``balanced`` (by default
    :data:`BALANCED_TERMS`) is scaled by
    ``s_k = min(1, max_ratio * |g_pose| / |g_k|)``, so that its gradient norm is at most
    ``max_ratio`` times L_pose's (its *share*, ``s_k |g_k| / |g_pose|``, stays within
    ``max_ratio``); the step uses ``g_pose + sum_k s_k g_k``, then the global norm is clipped to
    ``clip`` (unless 0). With ``project`` (``apr.project_conflicts``) and an L_pose term, a
    term of ``balanced`` whose gradient has a negative dot product with L_pose's first loses
    its component along it, ``g_k - (g_k . g_pose / |g_pose|^2) g_pose`` (PCGrad's projection
    against L_pose alone), before the bound is applied. Returns the loss, each term ``L_k``,
    its gradient norm before scaling (after any projection) ``gnorm_k``, its scale
    ``scale_k`` and share ``share_k`` (against L_pose), the cosine ``cos_k`` of its unprojected
    gradient to L_pose's, ``projected_k`` (1 where projected, with ``project``) and the
    global gradient norm before clipping.

    Distributed (``ctx``, :mod:`pmrs.distributed`): ``terms`` are this rank's means over its
    share, ``frac[k]`` that share's fraction of term ``k``'s batch, and the keys of ``frac``
    the terms of the step on every rank (a rank whose share is empty lacks them in
    ``terms``). Each term's gradient is summed over the ranks with these weights before
    anything else, so balancing, clipping and the step see the whole batch's gradient."""
    ctx = ctx or Context()
    active, params = _begin(opt, terms, weights, frac)
    per: dict[str, Any] = {}
    local = [k for k in active if k in terms and terms[k].requires_grad]
    for k in active:
        g: tuple[torch.Tensor | None, ...]
        if k in terms and terms[k].requires_grad:
            last = k == local[-1]
            g = torch.autograd.grad(weights[k] * terms[k], params, retain_graph=not last,
                                    allow_unused=True)
        else:
            # Absent on this rank (an empty share), or constant: e.g. a PoseMap at a predicted
            # pose whose rays all miss the occupied cells has no path to the parameters.
            g = (None,) * len(params)
        per[k] = ctx.reduce_grads(g, frac[k], params) if ctx.active and frac else g
    rule = _Rule(per, active, balanced, max_ratio, project)
    for j, p in enumerate(params):
        acc = None
        for k in active:
            gk = per[k][j]
            if gk is not None:
                gk = gk * rule.scale[k] if rule.scale[k] != 1.0 else gk
                acc = gk if acc is None else acc + gk
        p.grad = acc
    return _step(opt, params, terms, weights, active, rule, clip, ctx, frac)


class _Ema:
    """``apr.ema_decay`` / ``finetune.ema_decay``: an exponential moving average of the APR's
    floating-point variables (the parameters and batch norm's running statistics), updated
    after every optimiser step ``n = 1, 2, ...`` as ``avg <- d avg + (1 - d) x`` with
    ``d = min(decay, (1 + n) / (10 + n))`` with ``ramp`` (APR training: the ramp lets the
    average forget the initial weights early on, as in timm's ``ModelEmaV2`` warm-up), else
    ``d = decay`` (fine-tuning: the average starts at the model being fine-tuned, which it
    keeps). Validation, the kept best model and the test evaluation use the average; the
    optimiser keeps training the raw weights. Saved in every checkpoint as ``ema.<name>``."""

    PREFIX = "ema."

    def __init__(self, tensors: dict[str, torch.Tensor], decay: float,
                 ramp: bool = True) -> None:
        self.decay, self.ramp = decay, ramp
        self.avg = {k: v.detach().clone() for k, v in tensors.items() if v.is_floating_point()}

    def update(self, tensors: dict[str, torch.Tensor], n: int) -> None:
        # Without ``ramp`` (fine-tuning: the start is a trained model to keep) d = decay.
        d = min(self.decay, (1.0 + n) / (10.0 + n)) if self.ramp else self.decay
        with torch.no_grad():
            for k, a in self.avg.items():
                a.lerp_(tensors[k].detach(), 1.0 - d)

    def named(self) -> dict[str, torch.Tensor]:
        """The averages under their checkpoint names (aliasing them: loading fills them)."""
        return {self.PREFIX + k: v for k, v in self.avg.items()}


def _check_resumed_average(run_dir: Path, averaged: bool, key: str, decay: float) -> None:
    """Before ``--resume``: the newest checkpoint must hold a weight average (``ema.*``) exactly
    when this run keeps one (e.g. a fine-tuning run started before ``finetune.ema_decay``
    existed, resumed with its default): the error names the key and the value that fixes it,
    where :func:`ckpt.resume_checkpoint` would only name the mismatched tensors. An unreadable
    newest checkpoint is left to ``resume_checkpoint``."""
    latest = ckpt.latest_checkpoint(run_dir)
    if latest is None:
        return
    try:
        names = ckpt.read_names(latest)
    except (CheckpointError, OSError):
        return
    has = any(k.startswith(_Ema.PREFIX) for k in names)
    if has != averaged:
        how = "with" if has else "without"
        fix = "a decay in (0, 1)" if has else "0"
        what = "keeps a moving average" if averaged else "keeps no moving average"
        raise ConfigError(
            f"{key}: {decay}: this run {what} of the weights, but {latest} was written {how} "
            f"one; resume with {key} = {fix}, as the run was started")


class _Averaged:
    """``with _Averaged(apr, tensors, ema):`` the model holds the averaged weights inside the
    block and its own again after it (a no-op without ``ema``)."""

    def __init__(self, apr: AprNet, tensors: dict[str, torch.Tensor], ema: _Ema | None) -> None:
        self.apr, self.tensors, self.ema = apr, tensors, ema
        self.kept: dict[str, torch.Tensor] | None = None

    def __enter__(self) -> None:
        if self.ema is not None:
            self.kept = {k: v.detach().clone() for k, v in self.tensors.items()}
            self.apr.load_state_dict({**self.kept, **self.ema.avg})

    def __exit__(self, *exc: object) -> None:
        if self.kept is not None:
            self.apr.load_state_dict(self.kept)
            self.kept = None


def _model_state(cfg: TrainConfig, data: AprData, kind: str) -> dict[str, Any]:
    """What a checkpoint needs to be used on its own (e.g. by ``pm-eval``), checked against the
    schema its readers use (``pm_apr::checkpoint``) before anything is written."""
    k = data.intrinsics
    kn = data.nerf_intrinsics or k
    state = {"format": APR_FORMAT, "kind": kind,
             "apr": {"feature_dim": cfg.apr.feature_dim, "feature_stride": cfg.apr.feature_stride,
                     "backbone": cfg.apr.backbone, "downsample": cfg.apr.downsample},
             "world": data.world, "image_size": [k.width, k.height],
             "intrinsics": [k.fx, k.fy, k.cx, k.cy],
             "data": config_to_dict(cfg)["data"],
             # The test frames PMNet_ud may see without poses (pmrs.data.split_unlabelled of the
             # test split), so that pm-eval leaves them out of its scores.
             "unlabelled": {"fraction": cfg.apr.unlabelled_fraction, "seed": cfg.seed},
             "pose_format": "c2w 3x4 row-major, NeRF world, "
             "OpenGL axes; dataset = world.scale^-1 * average_c2w * pose",
             # The NeRF-P of the run (for test-time refinement): its checkpoint relative to the
             # folder of this one, its camera (refinement's resolution: apr.downsample times
             # the APR's) and the render settings the APR was trained with.
             "nerf": {"checkpoint": _relative_nerf(cfg),
                      "image_size": [kn.width, kn.height],
                      "intrinsics": [kn.fx, kn.fy, kn.cx, kn.cy],
                      "render": {"near": data.near, "far": data.far,
                                 "n_coarse": cfg.render.n_coarse, "n_fine": cfg.render.n_fine,
                                 "background": cfg.render.background,
                                 "march_steps": cfg.render.march_steps,
                                 "min_transmittance": cfg.render.min_transmittance}}}
    _core.apr_checkpoint_state(json.dumps(state), "the APR state to be written")
    return state


def _relative_nerf(cfg: TrainConfig) -> str | None:
    """The run's newest NeRF checkpoint as seen from ``<run_dir>/<run_name>/``."""
    path = ckpt.latest_checkpoint(cfg.run_dir)
    return None if path is None else f"../{path.parent.name}/{path.name}"


def _run(cfg: TrainConfig, kind: str, *, resume: bool, progress: bool,
         stop_after: int | None) -> dict[str, Any]:
    is_ud = kind == "pmnet_ud"
    sect = cfg.finetune if is_ud else cfg.apr
    run_dir = Path(cfg.run_dir) / sect.run_name
    dev = resolve_device(cfg.device)
    ctx = distributed.context(dev)
    ctx.main_first(lambda: run_dir.mkdir(parents=True, exist_ok=True))
    device_name = ctx.device(dev)
    device = torch.device(device_name)
    t0 = time.perf_counter()
    nerf = load_nerf(cfg, device_name)
    data = load_apr_data(cfg, ctx)
    if is_ud and data.unlabelled_images.shape[0] == 0:
        raise ConfigError("apr.unlabelled_fraction: PMNet_ud needs unlabelled images, got none")
    apr = build_apr(cfg, device_name, announce=not is_ud)
    if is_ud:
        init = Path(cfg.run_dir) / cfg.finetune.init / "best.safetensors"
        if not init.is_file():
            raise CheckpointError(f"{init}: no APR model to fine-tune; run `pmrs apr train` "
                                  "first")
        apr.load_state_dict(ckpt.read_tensors(init))
        teacher = build_apr(cfg, device_name, announce=False)
        teacher.load_state_dict(ckpt.read_tensors(init))
        teacher.set_trainable(False)
    else:
        # The pose head starts at the mean training pose (its weights start near zero): the
        # regressor begins where the mean-pose baseline is and learns the deviations.
        with torch.no_grad():
            mean12 = data.train_c2w[:, :3, :4].reshape(-1, 12).mean(0)  # float32, as trained
            apr.named_parameters()["pose_head.bias"].copy_(mean12)
    opt = torch.optim.Adam(apr.parameters(), lr=sect.lr)
    tensors = apr.named_parameters()
    decay = cfg.apr.ema_decay
    if is_ud and cfg.finetune.ema_decay is not None:
        decay = cfg.finetune.ema_decay
    ema = _Ema(tensors, decay, ramp=not is_ud) if decay > 0 else None
    saved = {**tensors, **(ema.named() if ema is not None else {})}
    val_ref = {"median_t_err_m": 1.0, "median_r_err_deg": 1.0}
    if data.val_images.shape[0]:
        val_ref = _mean_pose_errors(data, data.val_c2w)
    done, history, best = 0, [], None
    if resume:
        _check_resumed_average(run_dir, ema is not None,
                               "finetune.ema_decay" if is_ud else "apr.ema_decay", decay)
        # A run killed before its first complete checkpoint starts again from step 0.
        # (Rank 0 first: it removes temporaries and sets unreadable checkpoints aside.)
        path, state = ctx.main_first(lambda: ckpt.resume_checkpoint(
            run_dir, saved, {"apr": opt}, missing_ok=True))
        if path is not None:
            done, history, best = int(state["step"]), list(state["history"]), state["best"]
    if ctx.main:
        save_config(cfg, run_dir / "config.toml")
    log = RunLog(run_dir, purge_step=done if resume else None) if ctx.main else NullLog()
    cache, pool = _training_views(cfg, data, ctx), _RvsPool()
    pseudo_s = 0.0
    if is_ud:
        pool.teacher = teacher
        if cfg.finetune.pseudo_iterations > 0:
            t_ps = time.perf_counter()
            pool.pseudo_c2w = _pseudo_labels(teacher, nerf, cfg, data)
            pseudo_s = time.perf_counter() - t_ps
    keep_last = is_ud and cfg.finetune.select == "last"
    losses: list[float] = []
    steps = sect.steps
    step_fn = _ud_step if is_ud else _apr_step
    state_extra = _model_state(cfg, data, kind)

    best_tensors: dict[str, torch.Tensor] | None = None

    def save(n: int) -> None:
        if ctx.main:  # every rank holds the same state; rank 0 writes it
            ckpt.save_checkpoint(ckpt.checkpoint_path(run_dir, n), saved, {"apr": opt},
                                 {"step": n, "history": history, "best": best,
                                  "config": config_to_dict(cfg), **state_extra})

    def validate(n: int) -> None:
        with _Averaged(apr, tensors, ema):
            _validate(n)

    def _validate(n: int) -> None:
        nonlocal best
        e = evaluate(apr, data.val_images, data.val_c2w, data.scale, ctx) \
            if data.val_images.shape[0] else evaluate(apr, data.train_images, data.train_c2w,
                                                     data.scale, ctx)
        e["step"], e["score"] = n, _score(e, val_ref)
        history.append(e)
        log.record({"split": "val", **e})
        log.scalars(n, {f"val/{k}": v for k, v in e.items() if k.startswith("median")})
        # PMNet_ud with select = "last" keeps the model fine-tuning produced (the latest
        # validation), else the best validation score is kept.
        nonlocal best_tensors
        if best is None or e["score"] < best["score"] or keep_last:
            best = e
            # Every rank keeps the best model in memory for the final test evaluation (the
            # other ranks need not see rank 0's files, e.g. on another machine).
            best_tensors = {k: v.detach().clone() for k, v in tensors.items()}
            if ctx.main:
                ckpt.save_checkpoint(run_dir / "best.safetensors", tensors, None,
                                     {"step": n, "val": e, **state_extra})

    if is_ud and done == 0:
        # The starting model's validation (select = "val": kept unless a later one validates
        # better; "last": replaced by the last step's).
        validate(0)
    stop = StopRequest()
    interrupted = False
    bar = run_progress(steps, done, kind, progress and ctx.main)
    t_train = time.perf_counter()
    n = done
    try:
        for step in range(done, steps):
            stats = step_fn(apr, nerf, cfg, data, opt, step, device, cache, pool, ctx)
            losses.append(stats["loss"])
            n = step + 1
            if ema is not None:
                ema.update(tensors, n)
            bar.update(1)
            if n % sect.log_every == 0 or n == steps:
                bar.set_postfix(**{k: f"{v:.4g}" for k, v in stats.items()
                                   if k == "loss" or k.startswith("L_")})
                log.scalars(n, {f"train/{k}": v for k, v in stats.items()})
                log.record({"split": "train", "step": n, **stats})
            if n % sect.eval_every == 0 or n == steps:
                validate(n)
            if n % sect.checkpoint_every == 0 or n == steps:
                save(n)
            if ctx.any(stop.requested) or (stop_after is not None and n >= stop_after):
                save(n)
                interrupted = n < steps
                break
    finally:
        stop.restore()
        bar.close()
        log.close()
    train_s = time.perf_counter() - t_train
    summary: dict[str, Any] = {"kind": kind, "experiment": sect.experiment,
                               "run_dir": str(run_dir), "device": device_name,
                               "interrupted": interrupted, "steps": steps, "step": n,
                               "train_s": train_s, "load_s": t_train - t0,
                               "train_images": int(data.train_images.shape[0]),
                               "val_images": int(data.val_images.shape[0]),
                               "test_images": int(data.test_images.shape[0]),
                               "unlabelled_images": int(data.unlabelled_images.shape[0]),
                               "losses": {"first": mean_or_nan(losses[:5]),
                                          "last": mean_or_nan(losses[-5:]),
                                          "steps": len(losses)},
                               "best_val": best, "mean_pose_baseline": mean_pose_baseline(data)}
    if pool.pseudo_c2w is not None:
        summary["pseudo_labels"] = {"iterations": cfg.finetune.pseudo_iterations,
                                    "s": pseudo_s}
    summary.update(ctx.summary())
    if not interrupted and (best_tensors is not None or
                            (run_dir / "best.safetensors").is_file()):
        # (A resumed run whose best model predates the resume reads it from the file.)
        apr.load_state_dict(best_tensors if best_tensors is not None else
                            ckpt.read_tensors(run_dir / "best.safetensors"))
        summary["test"] = evaluate(apr, data.test_images, data.test_c2w, data.scale, ctx)
        if ctx.main:
            write_atomic(run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    ctx.barrier()
    summary["model"] = apr
    return summary


def train_apr(cfg: TrainConfig, *, resume: bool = False, progress: bool = True,
              stop_after: int | None = None) -> dict[str, Any]:
    """Train the APR of ``cfg.apr`` (experiment 1-4) into ``<run_dir>/<apr.run_name>``; returns
    the summary (best validation errors, test errors of the best model, the mean-pose
    baseline, wall times)."""
    return _run(cfg, "pmnet", resume=resume, progress=progress, stop_after=stop_after)


def finetune_apr(cfg: TrainConfig, *, resume: bool = False, progress: bool = True,
                 stop_after: int | None = None) -> dict[str, Any]:
    """PMNet_ud: fine-tune the best model of ``<run_dir>/<finetune.init>`` on the unlabelled
    split (experiment 5 or 6) into ``<run_dir>/<finetune.run_name>``."""
    return _run(cfg, "pmnet_ud", resume=resume, progress=progress, stop_after=stop_after)
