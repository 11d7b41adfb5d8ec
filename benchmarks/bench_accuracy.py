"""Localisation accuracy on real data: the paper's ablation (Exp. 1-6) on
``../shared/data/lego`` and ``../shared/data/fox`` (train on train, evaluate on val), beside
the mean training pose and nearest-neighbour image retrieval, under one stated compute budget
per scene.

Per scene: a NeRF-P with the hash field (stage 1 + stage 2) and the error of its pose decoder
on PoseMaps rendered at the *true* held-out poses (what bounds L_posemap); retrieval (the
nearest labelled training image by a 32x32 thumbnail descriptor, its pose); then, with the
same APR schedule, Exp. 1 (no PoseMap), Exp. 4 (PMNet) and Exp. 6 (PMNet_ud fine-tuning Exp. 4
on the unlabelled 10 % of the val split) for ``--seeds`` APR seeds (``apr.seed``: the splits
and the NeRF stay the same), and one seed of Exp. 2, 3 and 5. Reported: median translation
error (dataset units; lego: Blender units, fox: instant-ngp units, neither is metres) and
rotation error on the labelled val frames (the test part; never used for selection, which is
on every 10th training frame), the mean over seeds of the per-seed medians, the loss-balancing
statistics of the PMNet runs (per-term gradient norms and shares, active triplets, from
``metrics.jsonl``), whether Exp. 6 moved away from its starting weights, every stage's wall
time, and how far the ratios against the targets can be trusted given the test frames (a paired
bootstrap over them: each ratio's 5-95 % interval and the share of resamplings that meet the
target). The budget is common to both scenes except ``SCENE_BUDGET`` (lego's APR schedule,
fox's stage-2 length) and the ray-marching steps of ``SCENES``.

    python benchmarks/bench_accuracy.py [--quick] [--scenes lego,fox] [--seeds 3] [--jobs 2]
                                        [--out out/bench_accuracy] [--json FILE]
                                        [--finetune-only | --intervals-only]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import shutil
import statistics
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path

import torch

from pmrs import metrics as pm_metrics
from pmrs import retrieval as pm_retrieval
from pmrs.apr import train as T
from pmrs.apr.train import finetune_apr, train_apr
from pmrs.nerf import checkpoint as ckpt, luminance_histogram
from pmrs.config import load_config, posemap_stride_for, replace
from pmrs.nerf.train import train

HERE = Path(__file__).resolve().parent
DATA = HERE.parent.parent / "shared" / "data"

SCENES = {
    # 800x800 at downsample 16 = 50x50; white background.
    "lego": ["data.kind=transforms", "data.downsample=16", "data.eval_split=val",
             "data.white_background=true", "render.background=1.0", "render.march_steps=128"],
    # 1080x1920 portrait at downsample 24 = 45x80; a real capture, dark surroundings.
    # 64 ray-marching steps instead of 128: fox's NeRF fills its whole volume with haze (97 % of
    # the occupancy cells stay occupied, 60 samples a ray against lego's 12.5), so every render
    # costs in proportion to the step count. Chosen on fox's training-split validation frames
    # held out of the NeRF (BENCHMARKS.md, issue 14, 2026-12-23): colour PSNR 21.25 / 21.67 /
    # 21.71 / 21.45 dB at 128 / 96 / 64 / 32 steps (60 / 49 / 33 / 17 samples a ray); after
    # 1000 stage-2 steps the pose decoder there errs 0.149 / 2.62 deg at 64 against 0.332 /
    # 2.29 at 32.
    "fox": ["data.kind=transforms", "data.downsample=24", "data.eval_split=val",
            "render.background=0.0", "render.march_steps=64"],
}
COMMON = [
    "model.field=hash", "model.hash_log2_table_size=17", "model.hash_max_resolution=1024",
    "model.width=64", "model.dir_freqs=2", "model.appearance_dim=8", "model.transient=false",
    "model.pose_feature_dim=256", "render.chunk=4096",
    "render.posemap_stride=0", "data.max_eval_images=4",
    "apr.backbone=compact", "apr.batch_size=8", "apr.lr=1e-3", "apr.lr_final=1e-4",
    "apr.image_pairs=4", "apr.rvs_batch=2", "apr.rvs_pool=32", "apr.render_downsample=1",
    # Chosen on lego's training-split validation frames (BENCHMARKS.md): at this budget L_rvs's
    # pose term and L_image made Exp. 1 worse (best val 0.279 / 3.76 deg with L_pose alone,
    # 0.309 / 4.09 with L_image, 0.428 / 5.65 with L_rvs, 0.356 / 8.62 with both). The RVS
    # views still feed L_rvs's PoseMap term (Exp. 3, 4).
    "apr.w_image=0", "apr.w_rvs=0",
    # RVS views within 3 deg / 0.05 units of the training poses instead of [stage2]'s 10 deg /
    # 0.2: chosen on lego's training-split validation frames (2 seeds, BENCHMARKS.md): Exp. 3
    # 0.443 -> 0.219 units at seed 0, Exp. 4 0.378 / 4.95 -> 0.293 / 4.30 (mean of 2 seeds).
    # A 10 deg turn moves these object-centric scenes far off-centre, unlike any test view.
    "apr.rvs_rot_deg=3", "apr.rvs_trans_m=0.05",
    # A bounded term that opposes L_pose loses its component along L_pose's gradient: chosen on
    # lego's training-split validation frames (3 seeds, BENCHMARKS.md): Exp. 4 0.345 / 4.01 deg
    # -> 0.258 / 4.05 (mean of the per-seed best validation medians).
    "apr.project_conflicts=true",
    # The balancing rules measured on the pose head's gradient: one backward pass per step
    # (1.21x faster Exp. 4 runs on lego); on lego's training-split validation frames (3 seeds,
    # BENCHMARKS.md) 0.307 / 4.07 deg against 0.321 / 3.96 with the rules on every parameter,
    # whose ratios and signs the head's follow (median ratio 0.997-1.003, same sign every step).
    "apr.balance_on=head",
    # apr.balance_blocks stays "none": "projection" (the projection per pose block) was better
    # on lego's validation frames over seeds 0-2 (Exp. 4 0.174 / 2.52 -> 0.157 / 2.36) and worse
    # over seeds 0-5 (0.182 / 2.70 -> 0.200 / 2.82; BENCHMARKS.md, issue 14, 2026-12-24).
    "finetune.select=last", "finetune.lr=1e-4",
]


# Per scene, after the common budget (full runs only). lego: 2000 APR steps and the weights'
# moving average, chosen on lego's training-split validation frames (3 seeds, BENCHMARKS.md,
# issue 14, 2026-12-23): at 800 steps both Exp. 1 and Exp. 4 were still falling; at 2000 Exp. 1
# stops improving after about 1000 steps while Exp. 4 goes on (mean of the per-seed best
# validation medians: Exp. 1 0.279 / 3.67 deg -> 0.239 / 3.14, Exp. 4 0.274 / 3.98 -> 0.204 / 2.64).
# fox keeps 800 APR steps without the average: 2000 Exp. 4 steps there would take about 21 min
# a seed (at 128 march steps), and its 5 validation frames cannot resolve the choice. fox: a
# 2000-step stage 2, chosen on fox's training-split validation frames held out of the
# NeRF (BENCHMARKS.md, 2026-12-23): the pose decoder there is flat from 2000 of 4000 steps on
# (0.275 / 2.30 deg at 1000, 0.128 / 1.31 at 2000, 0.170 / 1.49 at 3000, 0.119 / 1.66 at 4000).
SCENE_BUDGET = {
    # The fine-tuning's average is written out (it is also finetune.ema_decay's default, the
    # APR's) so that a change of that default leaves the section's runs as they are.
    "lego": ["apr.steps=2000", "apr.checkpoint_every=1000", "apr.ema_decay=0.99",
             "finetune.ema_decay=0.99"],
    "fox": ["stage2.steps=2000"],
}


def budget(quick: bool, scene: str | None = None) -> list[str]:
    """The compute budget: the common one and, for a full run of ``scene``, its own (a key the
    scene sets replaces the common value in place, so each key is listed once)."""
    if quick:
        return ["stage1.steps=200", "stage2.steps=60", "apr.steps=40", "finetune.steps=10",
                "stage1.eval_every=200", "stage2.eval_every=60", "apr.eval_every=20",
                "finetune.eval_every=5", "apr.checkpoint_every=40",
                "finetune.checkpoint_every=10", "apr.rvs_refresh_every=20"]
    items = ["stage1.steps=1000", "stage2.steps=4000", "apr.steps=800", "finetune.steps=40",
             "stage1.eval_every=500", "stage2.eval_every=1000", "apr.eval_every=50",
             "finetune.eval_every=10", "apr.checkpoint_every=400",
             "finetune.checkpoint_every=20", "apr.rvs_refresh_every=100",
             *SCENE_BUDGET.get(scene or "", [])]
    return list({kv.split("=", 1)[0]: kv for kv in items}.values())


def _errors(e: dict) -> dict:
    return {"t": float(e["median_t_err_m"]), "r": float(e["median_r_err_deg"]),
            "n": int(e.get("n", 0))}


@torch.no_grad()
def decoder_errors(cfg, nerf, data: T.AprData, images_u8: torch.Tensor,
                   c2w: torch.Tensor) -> dict:
    """NeRF-P's pose decoder on PoseMaps rendered at the true poses ``c2w`` (NeRF world; the
    appearance histogram of each frame's own image, as the APR's PoseMaps are rendered):
    median errors in dataset units / degrees."""
    hist = luminance_histogram(T._f32(images_u8), cfg.model.histogram_bins)
    pm = T._posemap(nerf, cfg, data, c2w, hist, grad=False)
    pred = nerf.decode_pose(pm).double()
    t_err, r_err = pm_metrics.pose_errors(pred, c2w.double())
    sm = pm_metrics.summarize(t_err / data.scale, r_err)
    return {"t": float(sm.median_t_err_m), "r": float(sm.median_r_err_deg),
            "grid": list(pm.shape[1:3]), "channels": int(pm.shape[3])}


def _retrieval_database(data: T.AprData) -> tuple[torch.Tensor, torch.Tensor]:
    """What retrieval searches: the labelled training images (training and validation
    frames) and their poses."""
    return (torch.cat([data.train_images.all(), data.val_images.all()], 0),
            torch.cat([data.train_c2w, data.val_c2w], 0))


def retrieval_errors(data: T.AprData) -> dict:
    """The nearest labelled training image (training and validation frames) by a 32x32
    thumbnail descriptor, its pose, against the labelled test frames."""
    e = pm_retrieval.retrieval_errors(*_retrieval_database(data), data.test_images.all(),
                                      data.test_c2w, scale=data.scale)
    return _errors(e)


def frame_errors(cfg, data: T.AprData, seeds: int) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Per test frame errors (dataset units, degrees) of each seed's kept Exp. 1 and Exp. 4
    model and of retrieval."""
    out = {}
    for exp in (1, 4):
        for seed in range(seeds):
            name = f"exp{exp}_s{seed}"
            apr = T.build_apr(cfg, "cpu", announce=False)
            apr.load_state_dict(ckpt.read_tensors(Path(cfg.run_dir) / name / "best.safetensors"))
            t, r = pm_metrics.pose_errors(T.predict(apr, data.test_images),
                                          data.test_c2w.double())
            out[name] = (t / data.scale, r)
    pred, _, _ = pm_retrieval.RetrievalIndex(*_retrieval_database(data)).localize(
        data.test_images.all())
    t, r = pm_metrics.pose_errors(pred, data.test_c2w.double())
    out["retrieval"] = (t / data.scale, r)
    return out


def paired_intervals(errors: dict[str, tuple[torch.Tensor, torch.Tensor]], seeds: int,
                     draws: int = 4000, seed: int = 0) -> dict:
    """How far the block's ratios can be trusted, given its test frames: a paired bootstrap
    over the frames (each draw resamples the frames once, with replacement, for every model) of
    Exp. 4 / Exp. 1 and Exp. 4 / retrieval, each Exp.'s figure the mean over seeds of the
    per-seed medians as in the table. Returns the ratios on all frames, their 5th-95th
    percentile interval and the share of draws in which the ratio is <= 0.8 (Exp. 1) or < 1
    (retrieval), for translation (``t``) and rotation (``r``)."""
    n = errors["retrieval"][0].shape[0]
    idx = torch.randint(n, (draws, n), generator=torch.Generator().manual_seed(seed))

    def fig(name_or_exp, k: int, rows: torch.Tensor | None) -> torch.Tensor:
        names = ([name_or_exp] if name_or_exp == "retrieval" else
                 [f"exp{name_or_exp}_s{s}" for s in range(seeds)])
        vals = [errors[m][k] if rows is None else errors[m][k][rows] for m in names]
        # The mean of the two middle values for an even count, as pmrs.metrics reports.
        return torch.stack([torch.quantile(v, 0.5, dim=-1) for v in vals]).mean(0)

    res: dict = {"frames": n, "draws": draws}
    for k, what in ((0, "t"), (1, "r")):
        for ref, bound in ((1, 0.8), ("retrieval", 1.0)):
            key = f"{what}_vs_{'exp1' if ref == 1 else 'retrieval'}"
            ratio = fig(4, k, None) / fig(ref, k, None)
            boot = fig(4, k, idx) / fig(ref, k, idx)
            lo, hi = torch.quantile(boot, torch.tensor([0.05, 0.95], dtype=boot.dtype))
            res[key] = {"ratio": float(ratio), "lo": float(lo), "hi": float(hi),
                        "p_met": float((boot <= bound).double().mean() if ref == 1
                                       else (boot < bound).double().mean())}
    return res


def balance_stats(run_dir: Path, start: int) -> dict:
    """Means over the logged steps from ``start`` on of each term's gradient norm and share
    (against L_pose) and of the share of active triplets."""
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    rows = [r for r in rows if r.get("split") == "train" and r["step"] > start]
    out: dict = {}
    for key in ("gnorm_pose", "gnorm_image", "gnorm_posemap", "gnorm_rvs", "gnorm_rvs_posemap",
                "share_image", "share_posemap", "share_rvs", "share_rvs_posemap",
                "triplet_active"):
        v = [r[key] for r in rows if key in r]
        if v:
            out[key] = statistics.fmean(v)
    return out


def moved(run: Path, init: Path) -> float:
    """Largest absolute difference between the kept weights of a fine-tuning run and those it
    started from."""
    a, b = ckpt.read_tensors(run / "best.safetensors"), ckpt.read_tensors(init / "best.safetensors")
    return max(float((a[k].double() - b[k].double()).abs().max()) for k in a)


def scene_config(scene: str, quick: bool, out: Path):
    over = [f"data.root={DATA / scene}", f"data.world_dir={out / (scene + '_world')}",
            f"run_dir={out / scene}", *SCENES[scene], *COMMON, *budget(quick, scene)]
    return load_config(None, preset="quick", overrides=over)


def ud(cfg, res: dict, exp: int, seed: int, name: str | None = None, **changes) -> None:
    """PMNet_ud (Exp. 5 / 6) from ``exp4_s{seed}``; ``changes``: other finetune settings."""
    run_dir = Path(cfg.run_dir)
    name, init = name or f"exp{exp}_s{seed}", f"exp4_s{seed}"
    c = replace(cfg, **{"finetune.experiment": exp, "finetune.init": init,
                        "finetune.run_name": name, "apr.seed": seed, **changes})
    t = time.perf_counter()
    r = finetune_apr(c, progress=False)
    res["runs"][name] = {"s": time.perf_counter() - t, **_errors(r["test"]),
                         "moved": moved(run_dir / name, run_dir / init),
                         "best_step": r["best_val"]["step"]}
    print(f"  {res['scene']}: {name} {res['runs'][name]['t']:.3f} / "
          f"{res['runs'][name]['r']:.2f} deg (weights moved {res['runs'][name]['moved']:.2e}; "
          f"{res['runs'][name]['s']:.0f} s)", flush=True)


def nerf_part(scene: str, quick: bool, out: Path) -> dict:
    """Train the scene's NeRF-P (stage 1 + stage 2) into a fresh ``out/<scene>`` and measure what
    needs no APR: its pose decoder at the true poses, retrieval, the mean training pose."""
    run_dir = out / scene
    if run_dir.exists():
        shutil.rmtree(run_dir)
    cfg = scene_config(scene, quick, out)
    res: dict = {}
    t0 = time.perf_counter()
    s = train(cfg, progress=False)
    res["nerf"] = {"s": time.perf_counter() - t0, "psnr": s["final"]["psnr"],
                   "resolution": s["resolution"], "train_images": s["train_images"]}
    data = T.load_apr_data(cfg)
    k = data.intrinsics
    res["posemap_stride"] = posemap_stride_for(cfg.render.posemap_stride, k.height, k.width)
    nerf = T.load_nerf(cfg, "cpu")
    res["decoder_test"] = decoder_errors(cfg, nerf, data, data.test_images.all(), data.test_c2w)
    res["decoder_val"] = decoder_errors(cfg, nerf, data, data.val_images.all(), data.val_c2w)
    t0 = time.perf_counter()
    res["retrieval"] = {**retrieval_errors(data), "s": time.perf_counter() - t0}
    res["mean_pose"] = _errors(T.mean_pose_baseline(data) | {"n": data.test_images.shape[0]})
    print(f"  {scene}: NeRF-P {res['nerf']['s']:.0f} s, val PSNR {res['nerf']['psnr']:.2f} dB; "
          f"decoder at true test poses {res['decoder_test']['t']:.3f} / "
          f"{res['decoder_test']['r']:.2f} deg; retrieval {res['retrieval']['t']:.3f} / "
          f"{res['retrieval']['r']:.2f} deg", flush=True)
    return res


def apr_run(cfg, res: dict, exp: int, seed: int) -> None:
    """Exp. ``exp`` (1-4) of APR seed ``seed`` into ``res["runs"]["exp<exp>_s<seed>"]``."""
    name = f"exp{exp}_s{seed}"
    c = replace(cfg, **{"apr.experiment": exp, "apr.run_name": name, "apr.seed": seed})
    t = time.perf_counter()
    r = train_apr(c, progress=False)
    res["runs"][name] = {"s": time.perf_counter() - t, **_errors(r["test"]),
                         "best_step": r["best_val"]["step"]}
    if exp != 1:
        start = int(c.apr.posemap_start * c.apr.steps)
        res["runs"][name]["balance"] = balance_stats(Path(cfg.run_dir) / name, start)
    print(f"  {res['scene']}: {name} {res['runs'][name]['t']:.3f} / "
          f"{res['runs'][name]['r']:.2f} deg ({res['runs'][name]['s']:.0f} s)", flush=True)


# What a scene's section runs, as (kind, exp, seed, name, finetune changes), in the order the
# results list them (runs start longest first, see _PRIORITY); every run after the NeRF-P reads
# it, and every fine-tuning run starts from ``exp4_s<seed>``.
def scene_runs(seeds: int) -> list[tuple]:
    runs: list[tuple] = []
    for seed in range(seeds):
        runs += [("apr", 1, seed, f"exp1_s{seed}", {}), ("apr", 4, seed, f"exp4_s{seed}", {})]
    runs += [("apr", 2, 0, "exp2_s0", {}), ("apr", 3, 0, "exp3_s0", {})]
    runs += [("ud", 6, seed, f"exp6_s{seed}", {}) for seed in range(seeds)]
    runs += [("ud", 5, 0, "exp5_s0", {}),
             # Control: the L_pose anchor alone (no self-supervised term), to tell what
             # fine-tuning's extra supervised steps give from what the unlabelled images give.
             ("ud", 5, 0, "anchor_s0", {"finetune.w_image": 0.0}),
             # Our extension: Exp. 6 with refined pseudo-labels of the unlabelled images (the
             # starting model's poses refined against the NeRF-P, 30 iterations).
             ("ud", 6, 0, "exp6p_s0", {"finetune.pseudo_iterations": 30})]
    return runs


def finetune_runs(cfg, res: dict, seeds: int) -> None:
    """Exp. 6 for every seed, Exp. 5 and the anchor-only control for seed 0 (in-process)."""
    for kind, exp, seed, name, changes in scene_runs(seeds):
        if kind == "ud":
            ud(cfg, res, exp, seed, name, **changes)


# Relative length of each kind of run, for the order in which ready runs start (longest
# first; the NeRF-P part first, since it gates its scene's runs), and between scenes for runs
# of one kind: fox's first, the longer (its NeRF-P took 462 s against lego's 283 side by side,
# its renders march 33 samples a ray against lego's 12.5).
_PRIORITY = {"nerf": 100, 4: 10, 3: 8, 2: 7, 1: 3, "ud": 1}
_SCENE_ORDER = {"fox": 0}


def _task(scene: str, quick: bool, out: str, run: tuple | None) -> tuple[str, dict]:
    """One unit of the section (the NeRF-P part when ``run`` is None, else one APR or
    fine-tuning run); returns what it adds to the scene's results."""
    out_p = Path(out)
    if run is None:
        return "nerf", nerf_part(scene, quick, out_p)
    kind, exp, seed, name, changes = run
    cfg = scene_config(scene, quick, out_p)
    res: dict = {"scene": scene, "runs": {}}
    if kind == "apr":
        apr_run(cfg, res, exp, seed)
    else:
        ud(cfg, res, exp, seed, name, **changes)
    return name, res["runs"][name]


def _cores() -> int:
    """The cores this process may run on (its affinity, not the machine's count)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
        os.cpu_count() or 1)


def _threads_for(jobs: int) -> int:
    """Threads of each run's process when ``jobs`` run at a time."""
    return max(1, _cores() // jobs)


def _worker_init(threads: int) -> None:
    # Before the first Rust kernel builds rayon's pool (it reads the variable once).
    os.environ["RAYON_NUM_THREADS"] = str(threads)
    torch.set_num_threads(threads)


def scene_intervals(scene: str, quick: bool, out: Path, seeds: int) -> dict:
    """The paired bootstrap intervals of a finished scene's kept Exp. 1 / 4 models."""
    cfg = scene_config(scene, quick, out)
    return paired_intervals(frame_errors(cfg, T.load_apr_data(cfg), seeds), seeds)


def run_scenes(scenes: list[str], quick: bool, seeds: int, out: Path, jobs: int,
               done: Callable[[list[dict]], None], task: Callable = _task,
               intervals: Callable[[str, bool, Path, int], dict] = scene_intervals
               ) -> list[dict]:
    """Every scene's section: the NeRF-P part, then its runs. With ``jobs`` > 1 they run as
    that many concurrent processes of ``cores // jobs`` threads each (a fresh process per
    run, so a run computes the same whatever ran before or beside it), ready runs longest
    first, the scenes interleaved; with 1, in this process, one after another. ``done`` gets
    the finished scenes' results (in ``scenes`` order) whenever a scene finishes. ``task``
    and ``intervals`` (what runs a unit, what a finished scene adds) are for tests."""
    t_start = time.perf_counter()
    threads = _threads_for(jobs) if jobs > 1 else torch.get_num_threads()
    # The intervals evaluate the kept models here: with the runs' thread count, so that their
    # predictions round as the runs' own test evaluation did (restored at the end).
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return _schedule(scenes, quick, seeds, out, jobs, threads, done, task, intervals,
                         t_start)
    finally:
        torch.set_num_threads(before)


def _schedule(scenes: list[str], quick: bool, seeds: int, out: Path, jobs: int, threads: int,
              done: Callable[[list[dict]], None], task: Callable,
              intervals: Callable[[str, bool, Path, int], dict], t_start: float) -> list[dict]:
    res: dict[str, dict] = {
        sc: {"scene": sc, "budget": budget(quick, sc), "common": [*SCENES[sc], *COMMON],
             "runs": {}, "jobs": jobs, "threads": threads} for sc in scenes}
    # Not yet started, per scene: None for the NeRF-P part, then its runs.
    pending: dict[str, list] = {sc: [None, *scene_runs(seeds)] for sc in scenes}
    left = {sc: len(pending[sc]) for sc in scenes}
    finished: list[str] = []

    def scene_done(sc: str) -> None:
        # The runs in scene_runs' order (they finish in any order).
        res[sc]["runs"] = {r[3]: res[sc]["runs"][r[3]] for r in scene_runs(seeds)}
        res[sc]["intervals"] = intervals(sc, quick, out, seeds)
        finished.append(sc)
        for sc2 in finished:
            res[sc2]["section_s"] = time.perf_counter() - t_start
        done([res[s] for s in scenes if s in finished])

    def record(sc: str, key: str, value: dict) -> None:
        if key == "nerf":
            res[sc].update(value)
        else:
            res[sc]["runs"][key] = value
        left[sc] -= 1
        if left[sc] == 0:
            scene_done(sc)

    def ready() -> list[tuple]:
        """Runs whose inputs exist, longest first: (scene, run or None for the NeRF-P)."""
        out_: list[tuple] = []
        for sc in scenes:
            for run in pending[sc]:
                if run is None:
                    out_.append((sc, run))
                elif "nerf" in res[sc] and (run[0] == "apr"
                                            or f"exp4_s{run[2]}" in res[sc]["runs"]):
                    out_.append((sc, run))
        def key(x: tuple) -> tuple:
            sc, run = x
            kind = "nerf" if run is None else run[1] if run[0] == "apr" else "ud"
            return -_PRIORITY[kind], _SCENE_ORDER.get(sc, 1)
        return sorted(out_, key=key)

    def stuck() -> RuntimeError:
        return RuntimeError("bench_accuracy: runs are left whose inputs no run makes: "
                            + ", ".join(f"{sc}: {r[3]}" for sc in scenes for r in pending[sc]
                                        if r is not None))

    try:
        _loop(jobs, threads, left, pending, ready, record, stuck, task, quick, out)
    except BaseException:
        # Keep what finished: the scenes' results so far, complete or not.
        done([res[s] for s in scenes if "nerf" in res[s]])
        raise
    return [res[s] for s in scenes]


def _loop(jobs: int, threads: int, left: dict, pending: dict, ready: Callable,
          record: Callable, stuck: Callable, task: Callable, quick: bool, out: Path) -> None:
    """Start ready runs (``jobs`` at a time) until every scene's are recorded."""
    if jobs <= 1:
        while any(left.values()):
            now = ready()
            if not now:
                raise stuck()
            sc, run = now[0]
            pending[sc].remove(run)
            record(sc, *task(sc, quick, str(out), run))
    else:
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_worker_init,
                                 initargs=(threads,), max_tasks_per_child=1) as pool:
            running: dict = {}
            while any(left.values()):
                for sc, run in ready()[: jobs - len(running)]:
                    pending[sc].remove(run)
                    running[pool.submit(task, sc, quick, str(out), run)] = (sc, run)
                if not running:
                    raise stuck()
                finished_now, _ = wait(running, return_when=FIRST_COMPLETED)
                for fut in finished_now:
                    sc, run = running.pop(fut)
                    try:
                        got = fut.result()
                    except Exception as e:  # name the run; the pool waits for the others
                        what = "the NeRF-P part" if run is None else run[3]
                        raise RuntimeError(f"{sc}: {what} failed: {e}") from e
                    record(sc, *got)


def _mean_of(res: dict, exp: int) -> dict | None:
    runs = [v for k, v in res["runs"].items() if k.startswith(f"exp{exp}_s")]
    if not runs:
        return None
    return {"t": statistics.fmean(r["t"] for r in runs), "r": statistics.fmean(r["r"] for r in runs),
            "n_seeds": len(runs), "s": statistics.fmean(r["s"] for r in runs),
            "per_seed": [(r["t"], r["r"]) for r in runs]}


NAMES = {1: "Exp. 1 (APR, no PoseMap)", 2: "Exp. 2 (+ L_posemap)", 3: "Exp. 3 (+ PoseMap in RVS)",
         4: "Exp. 4 (PMNet)", 5: "Exp. 5 (PMNet_ud, L_image)", 6: "Exp. 6 (PMNet_ud)"}


def markdown(results: list[dict]) -> str:
    lines = []
    for r in results:
        n = r["nerf"]
        dt, dv = r["decoder_test"], r["decoder_val"]
        lines += [f"**{r['scene']}** ({n['resolution'][0]}x{n['resolution'][1]}, "
                  f"{n['train_images']} training images; NeRF-P hash field {n['s']:.0f} s, val "
                  f"PSNR {n['psnr']:.2f} dB; PoseMap stride {r['posemap_stride']} "
                  f"({dt['grid'][0]}x{dt['grid'][1]} cells, {dt['channels']} channels); "
                  f"pose decoder on PoseMaps at the true poses: test {dt['t']:.3f} / "
                  f"{dt['r']:.2f} deg, training-split validation {dv['t']:.3f} / "
                  f"{dv['r']:.2f} deg)", "",
                  f"Budget: `{' '.join(r['budget'])}`; settings `{' '.join(r['common'])}`.", "",
                  "| model | seeds | median t (dataset units) | median r (deg) | per seed | "
                  "wall s per run |",
                  "|---|---:|---:|---:|---|---:|",
                  f"| mean training pose | | {r['mean_pose']['t']:.3f} | "
                  f"{r['mean_pose']['r']:.2f} | | |",
                  f"| retrieval (32x32 thumbnails) | | {r['retrieval']['t']:.3f} | "
                  f"{r['retrieval']['r']:.2f} | | {r['retrieval']['s']:.1f} |"]
        for exp in (1, 4, 6, 2, 3, 5):
            m = _mean_of(r, exp)
            if m is None:
                continue
            per = ", ".join(f"{t:.3f} / {rr:.2f}" for t, rr in m["per_seed"]) \
                if m["n_seeds"] > 1 else ""
            lines.append(f"| {NAMES[exp]} | {m['n_seeds']} | {m['t']:.3f} | {m['r']:.2f} | "
                         f"{per} | {m['s']:.0f} |")
        a = r["runs"].get("anchor_s0")
        if a:
            lines.append(f"| control: Exp. 4 fine-tuned with the L_pose anchor alone | 1 | "
                         f"{a['t']:.3f} | {a['r']:.2f} | | {a['s']:.0f} |")
        p6 = r["runs"].get("exp6p_s0")
        if p6:
            lines.append(f"| Exp. 6 + refined pseudo-labels (our extension) | 1 | "
                         f"{p6['t']:.3f} | {p6['r']:.2f} | | {p6['s']:.0f} |")
        e1, e4, e6 = _mean_of(r, 1), _mean_of(r, 4), _mean_of(r, 6)
        if e1 and e4:
            lines += ["", f"Exp. 4 / Exp. 1: translation {e4['t'] / e1['t']:.2f}x, rotation "
                      f"{e4['r'] / e1['r']:.2f}x (target <= 0.8x each). Exp. 4 / retrieval: "
                      f"{e4['t'] / r['retrieval']['t']:.2f}x, "
                      f"{e4['r'] / r['retrieval']['r']:.2f}x."]
        iv = r.get("intervals")
        if iv:
            def band(key: str) -> str:
                x = iv[key]
                return f"{x['ratio']:.2f}x [{x['lo']:.2f}, {x['hi']:.2f}]"
            lines.append(
                f"Over the {iv['frames']} test frames (paired bootstrap, {iv['draws']} draws, "
                f"5-95 %): Exp. 4 / Exp. 1 translation {band('t_vs_exp1')}, rotation "
                f"{band('r_vs_exp1')} (<= 0.8x in {100 * iv['t_vs_exp1']['p_met']:.0f} % / "
                f"{100 * iv['r_vs_exp1']['p_met']:.0f} % of draws); Exp. 4 / retrieval "
                f"{band('t_vs_retrieval')}, {band('r_vs_retrieval')}.")
        if e4 and e6:
            mv = [v["moved"] for k, v in r["runs"].items() if k.startswith("exp6_")]
            lines.append(f"Exp. 6 / Exp. 4: translation {e6['t'] / e4['t']:.2f}x, rotation "
                         f"{e6['r'] / e4['r']:.2f}x; Exp. 6 weights (the kept model's: the "
                         f"average where fine-tuning keeps one) differ from their start by up "
                         f"to {min(mv):.1e}-{max(mv):.1e} (max abs).")
        bal = r["runs"].get("exp4_s0", {}).get("balance")
        if bal:
            parts = [f"{k} {v:.3g}" for k, v in bal.items()]
            lines.append("Loss balancing in Exp. 4 seed 0 (means over the logged steps after "
                         "the PoseMap terms switch on): " + ", ".join(parts) + ".")
        lines.append("")
    last = results[-1] if results else {}
    if "section_s" in last:
        scenes = ", ".join(r["scene"] for r in results)
        how = (f"{last['jobs']} runs at a time, each in its own process with {last['threads']} "
               f"thread(s) (the wall times per run above are each run's own, with the others "
               f"beside it)" if last["jobs"] > 1 else "one run at a time, in one process")
        lines += [f"Section ({scenes}): {how}; {last['section_s'] / 60:.1f} min in all.", ""]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--scenes", default="lego,fox")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--out", default="out/bench_accuracy")
    ap.add_argument("--json", default=None)
    ap.add_argument("--jobs", type=int, default=2,
                    help="runs at a time, each in its own process with cores / jobs threads "
                         "(1: one after another in this process, with all threads)")
    ap.add_argument("--finetune-only", action="store_true",
                    help="re-run only the PMNet_ud runs of an earlier run's --out and --json "
                         "(its NeRF-P and Exp. 1-4 models are kept)")
    ap.add_argument("--intervals-only", action="store_true",
                    help="add the paired bootstrap intervals of an earlier run's --out and "
                         "--json (its models are read, nothing is trained)")
    args = ap.parse_args()
    if args.jobs < 1:
        ap.error(f"--jobs: expected a count of at least 1, got {args.jobs}")
    if args.seeds < 1:
        ap.error(f"--seeds: expected a count of at least 1, got {args.seeds}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.jobs > 1 and (args.intervals_only or args.finetune_only):
        # One run after another here, with the threads of a --jobs run's processes, so that
        # they compute as the runs of that block did.
        # An earlier block's own thread count where its JSON records one.
        earlier = json.loads(Path(args.json).read_text()) if args.json else []
        _worker_init(next((r["threads"] for r in earlier if "threads" in r),
                          _threads_for(args.jobs)))
    if args.intervals_only:
        results = json.loads(Path(args.json).read_text())
        for res in results:
            cfg = scene_config(res["scene"], args.quick, out)
            n = len([k for k in res["runs"] if k.startswith("exp1_s")])
            res["intervals"] = paired_intervals(frame_errors(cfg, T.load_apr_data(cfg), n), n)
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
        print(markdown(results))
        return
    if args.finetune_only:
        results = json.loads(Path(args.json).read_text())
        for res in results:
            t0 = time.perf_counter()
            res["runs"] = {k: v for k, v in res["runs"].items()
                           if not k.startswith(("exp5_", "exp6_", "exp6p_", "anchor_"))}
            finetune_runs(scene_config(res["scene"], args.quick, out), res,
                          1 if args.quick else args.seeds)
            res["finetune_rerun_s"] = time.perf_counter() - t0
            Path(args.json).write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
        print(markdown(results))
        return
    scenes = []
    for scene in args.scenes.split(","):
        if not (DATA / scene / "transforms_train.json").exists():
            print(f"{scene}: skipped ({DATA / scene} not found)")
            continue
        if scene not in scenes:
            scenes.append(scene)
    print(f"{', '.join(scenes)}: {args.jobs} job(s)", flush=True)

    def done(partial: list[dict]) -> None:
        if args.json:  # written after each scene, so a long run leaves partial results
            Path(args.json).write_text(json.dumps(partial, indent=2) + "\n", encoding="utf-8")

    results = run_scenes(scenes, args.quick, 1 if args.quick else args.seeds, out, args.jobs,
                         done)
    print(markdown(results))


if __name__ == "__main__":
    main()
