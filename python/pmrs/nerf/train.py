"""Two-stage NeRF-P training: stage 1 trains the colour fields (NeRF-H, NeRF-W loss), stage 2
freezes them and trains the pose branch and the PoseMap pose decoder (L2 on the 12 numbers of
the 3x4 ``c2w``, on training poses and on RVS-perturbed training poses).

Everything random is drawn from generators keyed by ``(seed, stage, step)``: the rays of a
batch, the stratified jitter, the importance draws and the pose perturbations. A run that is
interrupted (Ctrl-C, or ``stop_after``) writes a checkpoint and can be resumed
(``resume=True``); the resumed run ends bit-identical to an uninterrupted one.

Run directory layout::

    <run_dir>/config.toml            the resolved configuration
    <run_dir>/pmrs_world.json        the world set-up (dataset -> NeRF world)
    <run_dir>/checkpoints/step-XXXXXXXX.safetensors   weights + optimizer + training state
    <run_dir>/tb/                    TensorBoard scalars (stage1/*, stage2/*, eval/*)
    <run_dir>/metrics.jsonl          one JSON line per evaluation
    <run_dir>/summary.json           the final evaluation and wall times
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import torch

from .. import data as pm_data
from .. import metrics as pm_metrics
from .. import rvs as pm_rvs
from .. import synthetic as pm_synthetic
from ..camera import Intrinsics
from ..errors import ConfigError, DatasetError
from . import NerfModel, RenderSettings, luminance_histogram, nerfw_loss, psnr
from . import checkpoint as ckpt
from .. import distributed
from ..distributed import Context
from ..store import Field, image_rows
from ..run import NullLog, RunLog, StopRequest, lr_schedule, mean_or_nan, step_seed, write_atomic
from ..run import progress as run_progress
from ..config import TrainConfig, config_to_dict, posemap_stride_for, save_config

__all__ = ["SceneTensors", "load_scene_tensors", "build_model", "train", "evaluate_psnr",
           "evaluate_pose"]



@dataclass
class SceneTensors:
    """A scene prepared for training: images as uint8, poses in the NeRF world."""

    images: Field
    """Training images ``[N, H, W, 3]`` uint8, decoded when first read
    (:class:`pmrs.store.LazyRows`; in a distributed run kept once per machine)."""
    c2w: torch.Tensor
    """Training poses ``[N, 4, 4]`` float32, NeRF world, OpenGL axes."""
    focal: torch.Tensor
    """Per-image ``[N, 4]`` float32: ``fx, fy, cx, cy`` (pixels)."""
    histograms: Field
    """Per-image luminance histograms ``[N, bins]`` float32 (made with the image)."""
    intrinsics: Intrinsics
    """Intrinsics of the first training image (the PoseMap grid's)."""
    test_images: torch.Tensor
    """Held-out images ``[M, H, W, 3]`` float32 in ``[0, 1]`` (at most ``max_eval_images``)."""
    test_c2w: torch.Tensor
    """Their poses ``[M, 4, 4]`` float32, NeRF world."""
    test_histograms: torch.Tensor
    """``[M, bins]``."""
    test_intrinsics: list[Intrinsics]
    near: float
    far: float
    scale: float
    """NeRF units per dataset unit (metres for 7-Scenes / Cambridge)."""
    world_file: str | None


def ensure_builtin_scene(root: Path, seed: int) -> None:
    if not (root / "scene.json").is_file():
        pm_synthetic.write_dataset(root, seed=seed)


def _decode_all(split, indices: list[int], batch: int = 64) -> torch.Tensor:
    out = []
    for i in range(0, len(indices), batch):
        out.append(split.images(indices[i:i + batch]))
    return torch.cat(out, 0)


def _evenly(n: int, k: int) -> list[int]:
    if n <= k:
        return list(range(n))
    return sorted({round(i * (n - 1) / (k - 1)) for i in range(k)}) if k > 1 else [0]


def validation_frames(n: int, stride: int) -> list[int]:
    """The APR's validation frames among ``n`` training frames: every ``stride``-th
    (``apr.val_stride``), the first at ``stride - 1``."""
    return list(range(stride - 1, n, stride))


def load_scene(cfg: TrainConfig, world_dir: Path) -> "pm_data.Scene":
    """The scene of ``cfg.data`` with its world set-up in ``world_dir`` (the kinds' rules, e.g.
    that the built-in scene uses every frame, are those of :func:`pmrs.data.load_scene`)."""
    d = cfg.data
    return pm_data.load_scene(d.kind, Path(d.root), downsample=d.downsample,
                              white_background=d.white_background, world=True,
                              world_dir=world_dir, eval_split=d.eval_split)


def load_run_scene(cfg: TrainConfig, run_dir: Path, ctx: Context | None = None
                   ) -> "pm_data.Scene":
    """The scene of ``cfg.data`` for a run in ``run_dir`` (the built-in scene generated first
    if missing; the world set-up kept in ``data.world_dir`` or ``run_dir``). A collective call
    under ``ctx``: rank 0 generates and writes first, the other ranks then read."""
    d = cfg.data
    world_dir = Path(d.world_dir) if d.world_dir else run_dir

    def first() -> "pm_data.Scene":
        if d.kind == "synthetic":
            ensure_builtin_scene(Path(d.root), 0)
        world_dir.mkdir(parents=True, exist_ok=True)
        return load_scene(cfg, world_dir)

    return (ctx or Context()).main_first(first)


def load_scene_tensors(cfg: TrainConfig, run_dir: Path,
                       ctx: Context | None = None) -> SceneTensors:
    """Load (and for ``kind = "synthetic"`` first generate) the scene of ``cfg.data``; the world
    set-up is kept in ``data.world_dir`` or the run directory. Training images are decoded
    when a step first reads them (``data.cache_images``: kept; ``data.cache_dir``: where the
    ranks of a distributed run keep them, see :mod:`pmrs.store`). A collective call under
    ``ctx`` (rank 0 generates the scene and writes the world set-up first)."""
    d = cfg.data
    root = Path(d.root)
    scene = load_run_scene(cfg, run_dir, ctx)
    if len(scene.train) == 0 or len(scene.test) == 0:
        raise DatasetError(f"{root}: needs training and held-out images, got "
                           f"{len(scene.train)} and {len(scene.test)}")
    sizes = {(k.width, k.height) for k in (scene.train.intrinsics(i)
                                           for i in range(len(scene.train)))}
    if len(sizes) != 1:
        raise DatasetError(f"{root}: training images of different sizes {sorted(sizes)}; "
                           "pmrs trains on one image size")
    n = len(scene.train)
    held = set(validation_frames(n, cfg.apr.val_stride)) if d.hold_out_val else set()
    idx = [i for i in range(n) if i not in held]  # never empty: apr.val_stride >= 2
    bins = cfg.model.histogram_bins
    rows = image_rows(scene.train, idx, bins, name="nerf-train", ctx=ctx,
                      cache_dir=d.cache_dir, keep=d.cache_images)
    ks = [scene.train.intrinsics(i) for i in idx]
    focal = torch.tensor([[k.fx, k.fy, k.cx, k.cy] for k in ks], dtype=torch.float32)
    c2w = scene.train.poses(world=True).to(torch.float32)[idx]
    test_idx = _evenly(len(scene.test), d.max_eval_images)
    test_images = _decode_all(scene.test, test_idx)
    world = scene.world or {}
    near = cfg.render.near if cfg.render.near is not None else float(world["near"])
    far = cfg.render.far if cfg.render.far is not None else float(world["far"])
    if not far > near:
        raise ConfigError(f"render.far: expected > near ({near}), got {far}")
    return SceneTensors(
        images=rows["image"], c2w=c2w, focal=focal, histograms=rows["hist"],
        intrinsics=ks[0],
        test_images=test_images,
        test_c2w=scene.test.poses(world=True)[test_idx].to(torch.float32),
        test_histograms=luminance_histogram(test_images, bins),
        test_intrinsics=[scene.test.intrinsics(i) for i in test_idx],
        near=near, far=far, scale=float(world.get("scale", 1.0)), world_file=scene.world_file,
    )


def build_model(cfg: TrainConfig, device: str) -> NerfModel:
    """A freshly initialised model of ``cfg.model`` (seeded by ``cfg.seed``): every field of
    the ``[model]`` section is a constructor argument of :class:`NerfModel`, passed as is."""
    torch.manual_seed(cfg.seed)
    return NerfModel(**dataclasses.asdict(cfg.model), device=device)


def resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


class _Bounds(Protocol):
    near: float
    far: float


def settings_of(cfg: TrainConfig, scene: _Bounds, **changes: Any) -> RenderSettings:
    """The render settings of ``cfg.render`` for a scene's ``near`` / ``far`` bounds (a
    :class:`SceneTensors`, the APR trainer's data, anything with the two), with ``changes``
    (keyword arguments of :meth:`RenderSettings.replace`). The one place that builds them
    from the ``[render]`` section."""
    r = cfg.render
    s = RenderSettings(near=scene.near, far=scene.far, n_coarse=r.n_coarse, n_fine=r.n_fine,
                       background=r.background, march_steps=r.march_steps,
                       min_transmittance=r.min_transmittance)
    return s.replace(**changes) if changes else s


def march_step(settings: RenderSettings) -> float:
    """The hash field's ray-marching step ``(far - near) / steps`` of ``settings``."""
    steps = settings.march_steps or settings.n_coarse + settings.n_fine
    return (settings.far - settings.near) / steps


def _ray_batch(scene: SceneTensors, n: int, gen: torch.Generator, device: torch.device):
    num, h, w, _ = scene.images.shape
    img = torch.randint(num, (n,), generator=gen)
    row = torch.randint(h, (n,), generator=gen)
    col = torch.randint(w, (n,), generator=gen)
    target = scene.images[img, row, col].to(torch.float32) / 255.0
    f = scene.focal[img]
    x = (col.to(torch.float32) + 0.5 - f[:, 2]) / f[:, 0]
    y = -(row.to(torch.float32) + 0.5 - f[:, 3]) / f[:, 1]
    d_cam = torch.stack([x, y, -torch.ones_like(x)], -1)
    pose = scene.c2w[img]
    dirs = torch.einsum("nij,nj->ni", pose[:, :3, :3], d_cam)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    origins = pose[:, :3, 3]
    hist = scene.histograms[img]
    return (origins.to(device), dirs.to(device), hist.to(device), target.to(device))


def _pose_batch(cfg: TrainConfig, scene: SceneTensors, step: int, device: torch.device):
    s2 = cfg.stage2
    gen = torch.Generator().manual_seed(step_seed(cfg, 2, step))
    idx = torch.randint(scene.c2w.shape[0], (s2.batch_poses,), generator=gen)
    c2w = scene.c2w[idx].clone()
    n_pert = int(round(s2.batch_poses * s2.perturbed_fraction))
    if n_pert > 0 and (s2.perturb_trans_m > 0 or s2.perturb_rot_deg > 0):
        c2w[:n_pert] = pm_rvs.perturb_poses(
            c2w[:n_pert], s2.perturb_trans_m * scene.scale, s2.perturb_rot_deg,
            seed=step_seed(cfg, 3, step), clamp_positions=scene.c2w, margin_m=0.0)
    return c2w.to(device), scene.histograms[idx].to(device)


@torch.no_grad()
def evaluate_psnr(model: NerfModel, cfg: TrainConfig, scene: SceneTensors,
                  ctx: Context | None = None) -> dict[str, Any]:
    """PSNR (dB) of the static fine render of each held-out view; returns the mean and the
    per-view values (``ctx``: each rank renders its share of the views)."""
    ctx = ctx or Context()
    dev = model.device
    settings = settings_of(cfg, scene)
    values = []
    for i in range(scene.test_images.shape[0])[ctx.share(scene.test_images.shape[0])]:
        out = model.render_image(scene.test_c2w[i].to(dev), scene.test_intrinsics[i],
                                 scene.test_histograms[i:i + 1].to(dev), settings,
                                 chunk=cfg.render.chunk)
        values.append(psnr(out.rgb.cpu().clamp(0, 1), scene.test_images[i]))
    values = [v for part in ctx.gather(values) for v in part]
    return {"psnr": sum(values) / len(values), "psnr_per_view": values}


@torch.no_grad()
def evaluate_pose(model: NerfModel, cfg: TrainConfig, scene: SceneTensors,
                  ctx: Context | None = None) -> dict[str, Any]:
    """The pose decoder on PoseMaps rendered at the held-out poses: median translation error in
    dataset units (``t_err_m``) and rotation error in degrees (``r_err_deg``) (``ctx``: each
    rank renders its share of the poses)."""
    ctx = ctx or Context()
    dev = model.device
    settings = settings_of(cfg, scene)
    share = ctx.share(scene.test_c2w.shape[0])
    pm = model.render_posemap(scene.test_c2w[share].to(dev), scene.intrinsics,
                              scene.test_histograms[share].to(dev), settings,
                              stride=posemap_stride_for(
                                  cfg.render.posemap_stride, scene.intrinsics.height,
                                  scene.intrinsics.width))
    pred = ctx.gather_cat(model.decode_pose(pm).cpu().double())
    t_err, r_err = pm_metrics.pose_errors(pred, scene.test_c2w.double())
    t_err_m = t_err / scene.scale  # the world set-up is a similarity: scale back to metres
    t_med, r_med = pm_metrics.median_errors(t_err_m, r_err)
    return {"median_t_err_m": t_med, "median_r_err_deg": r_med,
            "posemap_shape": list(pm.shape)}


def _params(opt) -> list[torch.Tensor]:
    return [p for g in opt.param_groups for p in g["params"]]


def _stage1_step(model, cfg, scene, opt, step, device, ctx: Context | None = None):
    ctx = ctx or Context()
    s1 = cfg.stage1
    for g in opt.param_groups:
        g["lr"] = lr_schedule(s1.lr, s1.lr_final, step, s1.steps)
    gen = torch.Generator().manual_seed(step_seed(cfg, 1, step))
    # Every rank draws the whole batch and keeps its share (pmrs.distributed).
    share = ctx.share(s1.batch_rays)
    o, d, hist, target = (x[share] for x in _ray_batch(scene, s1.batch_rays, gen, device))
    settings = settings_of(cfg, scene, seed=step_seed(cfg, 4, step), transient=cfg.model.transient,
                           first_ray=share.start)
    hashed = cfg.model.field == "hash"
    if hashed and step % s1.occupancy_every == 0:
        model.update_occupancy(step=march_step(settings), decay=s1.occupancy_decay,
                               alpha_threshold=s1.occupancy_threshold,
                               seed=step_seed(cfg, 6, step))
    out = model.render_rays(o, d, hist, settings)
    # The hash field has no coarse pass (rgb_coarse is rgb): no coarse term.
    coarse = torch.zeros(()) if hashed else torch.mean((out.rgb_coarse - target) ** 2)
    if cfg.model.transient:
        fine = nerfw_loss(out.rgb_transient, target, beta=out.beta,
                          transient_sigma=out.transient_sigma, lambda_u=s1.lambda_u)
        shown = out.rgb_transient
    else:
        fine = torch.mean((out.rgb - target) ** 2)
        shown = out.rgb
    loss = 0.5 * coarse + fine
    opt.zero_grad(set_to_none=True)
    loss.backward()
    w = ctx.weight(s1.batch_rays)
    ctx.reduce_param_grads(_params(opt), w)
    opt.step()
    stats = ctx.mean({"loss": float(loss.detach()), "psnr": psnr(shown, target)}, w)
    return {**stats, "lr": opt.param_groups[0]["lr"]}


def _stage2_step(model, cfg, scene, opt, step, device, ctx: Context | None = None):
    ctx = ctx or Context()
    s2 = cfg.stage2
    for g in opt.param_groups:
        g["lr"] = lr_schedule(s2.lr, s2.lr_final, step, s2.steps)
    share = ctx.share(s2.batch_poses)
    c2w, hist = (x[share] for x in _pose_batch(cfg, scene, step, device))
    k = scene.intrinsics
    stride = posemap_stride_for(cfg.render.posemap_stride, k.height, k.width)
    cells = (k.height // stride) * (k.width // stride)  # rays per PoseMap
    settings = settings_of(cfg, scene, seed=step_seed(cfg, 5, step),
                           first_ray=share.start * cells)
    pm = model.render_posemap(c2w, k, hist, settings, stride=stride)
    pred = model.decode_pose(pm)
    loss = torch.mean((pred - c2w[:, :3, :4].reshape(-1, 12)) ** 2)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    w = ctx.weight(s2.batch_poses)
    ctx.reduce_param_grads(_params(opt), w)
    opt.step()
    return {**ctx.mean({"loss": float(loss.detach())}, w), "lr": opt.param_groups[0]["lr"]}


def train(cfg: TrainConfig, *, resume: bool = False, progress: bool = True,
          stop_after: int | None = None) -> dict[str, Any]:
    """Run (or resume) both stages of ``cfg``; returns the summary (also written to
    ``<run_dir>/summary.json``).

    Args:
        resume: continue from the newest readable checkpoint in ``cfg.run_dir`` (from step 0,
            with a warning, if there is none: a run stopped before its first checkpoint).
        progress: report progress (:func:`pmrs.run.progress`: a tqdm bar on a terminal, a
            line every few seconds on a pipe or log file).
        stop_after: stop after this many steps in all (stage 1 then stage 2) as if
            interrupted: a checkpoint is written and the summary has ``interrupted = True``.

    Ctrl-C stops at the end of the current step, writes a checkpoint and returns with
    ``interrupted = True`` (a second Ctrl-C interrupts at once). ``summary["losses"]`` has
    the mean training loss of the first and last 5 steps run by this call, per stage.
    """
    run_dir = Path(cfg.run_dir)
    dev = resolve_device(cfg.device)
    ctx = distributed.context(dev)
    ctx.main_first(lambda: run_dir.mkdir(parents=True, exist_ok=True))
    device_name = ctx.device(dev)
    device = torch.device(device_name)
    t_start = time.perf_counter()
    scene = load_scene_tensors(cfg, run_dir, ctx)
    model = build_model(cfg, device_name)
    opt1 = torch.optim.Adam(model.parameters("color"), lr=cfg.stage1.lr)
    opt2 = torch.optim.Adam(model.parameters("pose"), lr=cfg.stage2.lr)
    optimizers = {"stage1": opt1, "stage2": opt2}
    tensors = model.named_parameters()

    stage, done, history, saved_train_s = 1, 0, [], {}
    if resume:
        # A run killed before its first complete checkpoint starts again from step 0.
        # (Rank 0 first: it removes temporaries and sets unreadable checkpoints aside.)
        path, state = ctx.main_first(lambda: ckpt.resume_checkpoint(
            run_dir, tensors, optimizers, missing_ok=True))
    if resume and path is not None:
        if state.get("config", {}).get("model") != config_to_dict(cfg)["model"]:
            raise ConfigError(f"resume: the model configuration differs from the one of {path}")
        stage, done, history = int(state["stage"]), int(state["step"]), list(state["history"])
        saved_train_s = dict(state.get("train_s", {}))
    if ctx.main:
        save_config(cfg, run_dir / "config.toml")
    steps = {1: cfg.stage1.steps, 2: cfg.stage2.steps}
    global_done = (done if stage == 1 else steps[1] + done)
    log = RunLog(run_dir, purge_step=global_done if resume else None) if ctx.main else NullLog()
    times = {"load_s": time.perf_counter() - t_start, "stage1_s": 0.0, "stage2_s": 0.0}

    def save(stage_: int, step_: int) -> Path:
        state = {"stage": stage_, "step": step_, "global_step": global_done,
                 "config": config_to_dict(cfg), "history": history,
                 "train_s": {str(k): v for k, v in train_s.items()}}
        path = ckpt.checkpoint_path(run_dir, global_done)
        if ctx.main:  # every rank holds the same state; rank 0 writes it
            ckpt.save_checkpoint(path, tensors, optimizers, state)
        return path

    def evaluate(stage_: int, step_: int) -> dict[str, Any]:
        entry: dict[str, Any] = {"stage": stage_, "step": step_, "global_step": global_done,
                                 "train_s": train_s[stage_]}
        entry.update(evaluate_psnr(model, cfg, scene, ctx))
        if stage_ == 2:
            entry.update(evaluate_pose(model, cfg, scene, ctx))
        history.append({k: v for k, v in entry.items() if k != "psnr_per_view"})
        log.record(entry)
        log.scalars(global_done, {"eval/psnr": entry["psnr"],
                                  "eval/median_t_err_m": entry.get("median_t_err_m", math.nan),
                                  "eval/median_r_err_deg": entry.get("median_r_err_deg",
                                                                     math.nan)})
        return entry

    interrupted = False
    # Seconds spent in training steps (occupancy updates included; evaluation, checkpoints and
    # the time between a stop and its resume excluded) since the start of the run, per stage:
    # the time axis of time-to-PSNR figures. Kept in checkpoints, so a resumed run goes on
    # counting.
    train_s = {k: float(saved_train_s.get(str(k), 0.0)) for k in (1, 2)}
    losses: dict[int, list[float]] = {1: [], 2: []}
    stop = StopRequest()
    bar = run_progress(steps[1] + steps[2], global_done, "nerf", progress and ctx.main)
    try:
        for st in (1, 2):
            if st < stage:
                continue
            first = done if st == stage else 0
            s_cfg = cfg.stage1 if st == 1 else cfg.stage2
            model.set_trainable("color", st == 1)
            model.set_trainable("pose", st == 2)
            step_fn = _stage1_step if st == 1 else _stage2_step
            opt = opt1 if st == 1 else opt2
            t0 = time.perf_counter()
            for step in range(first, steps[st]):
                t_step = time.perf_counter()
                stats = step_fn(model, cfg, scene, opt, step, device, ctx)
                train_s[st] += time.perf_counter() - t_step
                losses[st].append(stats["loss"])
                global_done += 1
                n = step + 1
                bar.update(1)
                if n % s_cfg.log_every == 0 or n == steps[st]:
                    bar.set_postfix(stage=st, **{k: f"{v:.4g}" for k, v in stats.items()})
                    log.scalars(global_done, {f"stage{st}/{k}": v for k, v in stats.items()})
                if n % s_cfg.eval_every == 0 or n == steps[st]:
                    evaluate(st, n)
                if n % s_cfg.checkpoint_every == 0 or n == steps[st]:
                    save(st, n)
                if ctx.any(stop.requested) or (stop_after is not None and
                                               global_done >= stop_after):
                    save(st, n)
                    interrupted = True
                    break
            times[f"stage{st}_s"] += time.perf_counter() - t0
            if interrupted:
                break
    finally:
        stop.restore()
        bar.close()
        log.close()

    summary: dict[str, Any] = {
        "run_dir": str(run_dir), "device": device_name, "interrupted": interrupted,
        "global_step": global_done, "steps": steps, "times": times,
        "train_images": int(scene.images.shape[0]),
        "resolution": [int(scene.images.shape[2]), int(scene.images.shape[1])],
        "eval_images": int(scene.test_images.shape[0]),
        "parameters": {"color": model.parameter_count("color"),
                       "pose": model.parameter_count("pose")},
        "near": scene.near, "far": scene.far, "scale": scene.scale,
    }
    summary["losses"] = {f"stage{k}": {"first": mean_or_nan(v[:5]), "last": mean_or_nan(v[-5:]),
                                        "steps": len(v)} for k, v in losses.items() if v}
    if not interrupted:
        final = [h for h in history if h["global_step"] == global_done]
        summary["final"] = final[-1] if final else history[-1] if history else None
        summary["history"] = history
    summary.update(ctx.summary())
    if ctx.main:
        write_atomic(run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    ctx.barrier()  # the other ranks may go on to read what rank 0 wrote
    summary["model"] = model
    return summary
