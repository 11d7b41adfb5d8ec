"""Test-time pose refinement (``pmrs.refine``) on real data: from the APR's predictions and
from retrieval to refined poses, the accuracy bought against time, the basin of convergence
and the NeRF's own photometric floor.

Uses a NeRF-P and Exp. 4 model (seed 0) of the *accuracy* section's settings
(``benchmarks/bench_accuracy.py``, ``out/bench_accuracy/<scene>``), trained here first when
missing; for lego the NeRF-P is trained, and refinement runs, at 100x100 with the APR at the
section's 50x50 (``apr.downsample = 2``, :data:`FINER`, in ``out/bench_accuracy/lego_ds8``).
Scenes: lego and fox (45x80), shared data.

Measured, on ``--images`` evenly spaced labelled test frames (``--split val``: the training
split's validation frames instead, to choose settings without looking at a test frame),
2 threads:
- initial (Exp. 4, retrieval) and refined median errors (dataset units / degrees; the
  median of ``pmrs.metrics.summarize``, the mean of the two middle values) at ``--budgets``
  iterations (default method and settings of :class:`pmrs.refine.RefineOptions`; the second
  budget also from retrieval, with the Jacobian by differences, for Adam and for the basin;
  the last budget on half the images, to keep the section's time in bounds),
  the share of images under 0.05 units / 1 deg, converged flags, iterations, ms per image;
- the other optimiser (Adam with autograd gradients) at one budget, on fewer images (first
  scene only);
- the basin: true poses perturbed with the RVS sampler at growing magnitudes, the share refined
  under the threshold, as a plot (``pmrs.report.plot_basin``; first scene only);
- the photometric floor: for how many images the refined pose's loss (full resolution, every
  pixel) is *lower* than the loss at the true pose, i.e. the NeRF, not the optimiser, puts its
  optimum there.

    python benchmarks/bench_refine.py [--quick] [--scenes lego,fox] [--images 24]
                                      [--out out/bench_accuracy] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

import bench_accuracy as B
from pmrs import metrics as pm_metrics
from pmrs.errors import CheckpointError
from pmrs import report as pm_report
from pmrs import retrieval as pm_retrieval
from pmrs import rvs as pm_rvs
from pmrs.apr import train as T
from pmrs.apr.train import train_apr
from pmrs.nerf import checkpoint as ckpt
from pmrs.config import replace
from pmrs.nerf.train import settings_of, train
from pmrs.refine import RefineOptions, refine

SUCCESS = (0.05, 1.0)  # units, degrees
BASIN = [(0.02, 0.5), (0.05, 1.0), (0.1, 2.0), (0.2, 4.0), (0.4, 8.0), (0.8, 16.0)]


# lego: the NeRF-P trained, and refinement run, at 100x100 (data.downsample 8) with the APR at
# the accuracy section's 50x50 (apr.downsample 2), in <run_dir>_ds8: chosen on validation
# frames held out of the NeRF (BENCHMARKS.md, refinement's seventh round: rotation 0.64 against
# 0.87 deg after 30 iterations). Not with --quick.
FINER = {"lego": ({"data.downsample": 8, "apr.downsample": 2}, "_ds8")}


def ensure_nerf(scene: str, quick: bool, out: Path, overrides: dict | None = None):
    """The accuracy section's config (at :data:`FINER`'s resolution where it names the scene,
    with ``overrides``, dotted keys) and its NeRF-P (trained if missing)."""
    cfg = B.scene_config(scene, quick, out)
    if scene in FINER and not quick:
        changes, suffix = FINER[scene]
        cfg = replace(cfg, **{**changes, "run_dir": f"{cfg.run_dir}{suffix}"})
    if overrides:
        cfg = replace(cfg, **overrides)
    try:
        T.load_nerf(cfg, "cpu")
    except CheckpointError:  # not trained yet (or not finished): train it; anything else
        # (a bug, a bad config) must not send us retraining over the accuracy section's runs
        print(f"  {scene}: training the NeRF-P of the accuracy section", flush=True)
        train(cfg, progress=False)
    return cfg


def parse_overrides(items: list[str], scenes: list[str]) -> dict[str, dict]:
    """``--set [SCENE:]KEY=VALUE`` items as dotted overrides per scene (numbers converted)."""
    overrides: dict[str, dict] = {}
    for item in items:
        where, _, kv = item.rpartition(":") if ":" in item.split("=")[0] else ("", "", item)
        key, _, value = kv.partition("=")
        v: object = value
        for conv in (int, float):
            try:
                v = conv(value)
                break
            except ValueError:
                pass
        for sc in ([where] if where else scenes):
            overrides.setdefault(sc, {})[key] = v
    return overrides


def ensure_runs(scene: str, quick: bool, out: Path, overrides: dict | None = None):
    """The accuracy section's config (with ``overrides``, dotted keys), NeRF-P and Exp. 4
    seed-0 model (trained if missing)."""
    cfg = ensure_nerf(scene, quick, out, overrides)
    run = Path(cfg.run_dir)
    if not (run / "exp4_s0" / "best.safetensors").is_file():
        print(f"  {scene}: training Exp. 4 seed 0", flush=True)
        train_apr(replace(cfg, **{"apr.experiment": 4, "apr.run_name": "exp4_s0",
                                  "apr.seed": 0}), progress=False)
    return cfg


def heldout_nerf(cfg):
    """The config of a colour-only NeRF (stage 1 of ``cfg``, no stage 2) trained without the
    APR's validation frames (``data.hold_out_val``) in ``<run_dir>_heldout``, trained if
    missing: the validation frames are then novel views to it, as the test frames are to the
    NeRF-P, and refinement settings chosen on them meet the bias a test frame meets."""
    hcfg = replace(cfg, **{"run_dir": f"{cfg.run_dir}_heldout", "data.hold_out_val": True,
                           "stage2.steps": 0})
    try:
        T.load_nerf(hcfg, "cpu")
    except CheckpointError:
        print(f"  training a colour-only NeRF without the validation frames in "
              f"{hcfg.run_dir}", flush=True)
        train(hcfg, progress=False)
    return hcfg


def medians(c2w: torch.Tensor, gt: torch.Tensor, scale: float) -> dict:
    t, r = pm_metrics.pose_errors(c2w.double(), gt.double())
    t = t / scale
    ok = ((t < SUCCESS[0]) & (r < SUCCESS[1])).double().mean()
    summary = pm_metrics.summarize(t, r)
    return {"t": summary.median_t_err_m, "r": summary.median_r_err_deg, "under": float(ok),
            "t_all": t.tolist(), "r_all": r.tolist()}


def run_refine(nerf, images, k, init, settings, gt, scale, **kw) -> dict:
    t0 = time.perf_counter()
    out = refine(nerf, images, k, init.float(), settings, **kw)
    s = time.perf_counter() - t0
    e = medians(out.c2w, gt, scale)
    return {**e, "ms_per_image": 1e3 * s / images.shape[0],
            "iterations": statistics.fmean(out.iterations),
            "converged": sum(out.converged) / len(out.converged), "c2w": out.c2w,
            "options": kw}


def full_loss(nerf, images, k, c2w, settings) -> torch.Tensor:
    """Per-image robust loss at full resolution over every pixel (one iteration's trace)."""
    out = refine(nerf, images, k, c2w.float(), settings, iterations=1, levels=1,
                 pixels=k.width * k.height)
    return out.losses[:, 0]


PARTS = ("budgets", "retrieval", "floor", "differences", "adam", "basin")


def run_scene(scene: str, quick: bool, n_images: int, budgets: list[int], runs: Path,
              extras: bool = True, overrides: dict | None = None,
              parts: tuple[str, ...] = PARTS, split: str = "test") -> dict:
    """One scene; ``extras``: also the Adam comparison and the basin; ``parts``: which of
    :data:`PARTS` to run (the floor needs the second budget's run); ``split``: ``"test"``
    (the labelled test frames, what is reported), ``"val"`` (the training split's
    validation frames, for choosing settings: the Exp. 4 model was selected on them and the
    NeRF-P saw them in training, so their figures are optimistic, but no test frame is
    looked at) or ``"heldout"`` (the validation frames against a colour-only NeRF trained
    without them, :func:`heldout_nerf`: novel views, as the test frames are)."""
    cfg = ensure_runs(scene, quick, runs, overrides)
    data = T.load_apr_data(cfg)
    # With apr.downsample > 1 the APR reads smaller images than the NeRF-P's: the starts come
    # from those, refinement works on the same frames at the NeRF-P's resolution.
    rdata = T.load_apr_data(replace(cfg, **{"apr.downsample": 1})) \
        if cfg.apr.downsample > 1 else data
    nerf = T.load_nerf(heldout_nerf(cfg) if split == "heldout" else cfg, "cpu")
    apr = T.build_apr(cfg, "cpu", announce=False)
    apr.load_state_dict(ckpt.read_tensors(Path(cfg.run_dir) / "exp4_s0" / "best.safetensors"))
    frames, frames_c2w = (data.test_images, data.test_c2w) if split == "test" else \
        (data.val_images, data.val_c2w)  # "val", "heldout"
    n_all = frames.shape[0]
    idx = torch.linspace(0, n_all - 1, min(n_images, n_all)).round().long().unique()
    apr_images, gt = frames[idx], frames_c2w[idx].double()
    images = (rdata.test_images if split == "test" else rdata.val_images)[idx]
    k, s, scale = rdata.intrinsics, settings_of(cfg, data), data.scale
    res: dict = {"scene": scene, "split": split, "images": int(idx.numel()),
                 "resolution": [k.width, k.height],
                 "apr_resolution": [data.intrinsics.width, data.intrinsics.height],
                 "budgets": budgets,
                 "defaults": RefineOptions().asdict(), "runs": {}}
    init_apr = T.predict(apr, apr_images)
    # Retrieval's database: the labelled training frames, and the validation frames too when
    # the queries are test frames (a validation query must not find itself).
    db_images = torch.cat([data.train_images.all()]
                          + ([data.val_images.all()] if split == "test" else []))
    db_c2w = torch.cat([data.train_c2w] + ([data.val_c2w] if split == "test" else []))
    init_ret = pm_retrieval.RetrievalIndex(db_images, db_c2w).localize(apr_images)[0]
    res["init"] = {"apr": medians(init_apr, gt, scale), "retrieval": medians(init_ret, gt, scale)}
    print(f"  {scene}: {idx.numel()} images; Exp. 4 {res['init']['apr']['t']:.3f} / "
          f"{res['init']['apr']['r']:.2f} deg, retrieval {res['init']['retrieval']['t']:.3f} / "
          f"{res['init']['retrieval']['r']:.2f} deg", flush=True)

    def record(name, r):
        r = dict(r)
        r.pop("c2w", None)
        res["runs"][name] = r
        print(f"  {scene}: {name}: {r['t']:.3f} / {r['r']:.2f} deg, under "
              f"{SUCCESS[0]}/{SUCCESS[1]}: {100 * r['under']:.0f} %, "
              f"{r['ms_per_image']:.0f} ms/image", flush=True)

    best = None
    mid = budgets[min(1, len(budgets) - 1)]
    for j, n in enumerate(budgets if "budgets" in parts else []):
        if j == len(budgets) - 1 and len(budgets) > 2:
            # The longest of three or more budgets on every other image (half the time).
            half = torch.arange(0, idx.numel(), 2)
            r = run_refine(nerf, images[half], k, init_apr[half], s, gt[half], scale,
                           iterations=n)
            r["images"] = int(half.numel())
            r["init"] = medians(init_apr[half], gt[half], scale)
        else:
            r = run_refine(nerf, images, k, init_apr, s, gt, scale, iterations=n)
        record(f"apr_lm_{n}", r)
        best = r if j == min(1, len(budgets) - 1) else best
    if "retrieval" in parts:
        record(f"retrieval_lm_{mid}",
               run_refine(nerf, images, k, init_ret, s, gt, scale, iterations=mid))
    if "floor" in parts and best is not None:
        sub = torch.arange(0, idx.numel(), 2) if "images" in best else torch.arange(idx.numel())
        _floor(res, nerf, images[sub], k, gt[sub], best, s, scene)
    if "differences" in parts:
        # The Jacobian by forward differences of renders (the default until 2026-12-17) at
        # the second budget on the same frames: the image Jacobian's reference.
        record(f"apr_lm_{mid}_differences",
               run_refine(nerf, images, k, init_apr, s, gt, scale, iterations=mid,
                          jacobian="differences"))
    few = max(2, idx.numel() // 3)
    if extras and "adam" in parts:
        r = run_refine(nerf, images[:few], k, init_apr[:few], s, gt[:few], scale,
                       iterations=mid, method="adam", lr=0.005, lr_final=0.0005)
        r["images"] = few
        record(f"apr_adam_{mid}", r)
        lm_few = run_refine(nerf, images[:few], k, init_apr[:few], s, gt[:few], scale,
                            iterations=mid)
        lm_few["images"] = few
        record(f"apr_lm_{mid}_same_images_as_adam", lm_few)
    if extras and "basin" in parts:
        _basin(res, nerf, images, k, gt, s, scale, mid, runs, scene)
    return res


def _basin(res, nerf, images, k, gt, s, scale, iterations, runs, scene) -> None:
    """Refinement from true poses perturbed by the RVS sampler at growing magnitudes."""
    nb = max(2, images.shape[0] // 3)
    groups, final_t, final_r = [], [], []
    t0 = time.perf_counter()
    for gi, (tm, rd) in enumerate(BASIN):
        init = pm_rvs.perturb_poses(gt[:nb].float(), tm * scale, rd, seed=100 + gi)
        ref = refine(nerf, images[:nb], k, init, s, iterations=iterations)
        t, r = pm_metrics.pose_errors(ref.c2w.double(), gt[:nb])
        groups += [gi] * nb
        final_t += (t / scale).tolist()
        final_r += r.tolist()
    g, rates, counts = pm_report.basin_rates(torch.tensor(groups), torch.tensor(final_t),
                                             torch.tensor(final_r), t_threshold=SUCCESS[0],
                                             r_threshold_deg=SUCCESS[1])
    res["basin"] = {"magnitudes": BASIN, "rates": rates.tolist(), "counts": counts.tolist(),
                    "iterations": iterations, "images": nb,
                    "ms_per_image": 1e3 * (time.perf_counter() - t0) / (nb * len(BASIN))}
    plot = runs / f"refine_basin_{scene}.png"
    pm_report.plot_basin(BASIN, rates, plot, counts=counts.tolist(), threshold=SUCCESS,
                         apr_error=(res["init"]["apr"]["t"], res["init"]["apr"]["r"]),
                         title=f"{scene}: refinement from perturbed true poses "
                               f"({iterations} iterations)", t_unit="units")
    res["basin"]["plot"] = str(plot)
    print(f"  {scene}: basin {[round(x, 2) for x in rates.tolist()]} -> {plot}", flush=True)


def merge(earlier: dict, later: dict) -> dict:
    """One scene's results from two runs on the same frames: ``later``'s parts win."""
    if earlier.get("images") != later.get("images") or earlier.get("init") != later.get("init"):
        raise SystemExit(f"--merge: {later['scene']}: the runs start from different frames "
                         "or poses (a retrained model?); not merged")
    out = {**earlier, **{k: v for k, v in later.items() if k != "runs"}}
    out["runs"] = {**earlier.get("runs", {}), **later.get("runs", {})}
    for key in ("floor", "basin"):
        if key not in later and key in earlier:
            out[key] = earlier[key]
    out["s"] = earlier.get("s", 0.0) + later.get("s", 0.0)
    return out


def _floor(res, nerf, images, k, gt, best, s, scene) -> None:
    """The photometric floor: is the refined pose's loss (at the second budget) below the
    true pose's?"""
    l_true = full_loss(nerf, images, k, gt, s)
    l_ref = full_loss(nerf, images, k, best["c2w"], s)
    res["floor"] = {"refined_below_truth": float((l_ref < l_true).double().mean()),
                    "loss_true_median": float(l_true.median()),
                    "loss_refined_median": float(l_ref.median())}
    print(f"  {scene}: refined loss below the true pose's for "
          f"{100 * res['floor']['refined_below_truth']:.0f} % of images", flush=True)


def markdown(results: list[dict], budgets: list[int] | None = None) -> str:
    lines = []
    for res in results:
        budgets = res.get("budgets") or budgets or sorted(
            int(k.split("_")[2]) for k in res["runs"] if k.startswith("apr_lm_")
            and k.count("_") == 2)
        sc = res["scene"]
        a, rt = res["init"]["apr"], res["init"]["retrieval"]
        frames = {"val": "training-split validation frames",
                  "heldout": "training-split validation frames, against a colour-only NeRF "
                             "trained without them"}.get(res.get("split", "test"),
                                                         "labelled test frames")
        apr_res = res.get("apr_resolution", res["resolution"])
        size = f"{res['resolution'][0]}x{res['resolution'][1]}" + (
            f", the APR at {apr_res[0]}x{apr_res[1]}" if apr_res != res["resolution"] else "")
        lines += [f"**{sc}** ({res['images']} {frames}, {size}; medians in dataset units / "
                  "deg; 'under' = share under 0.05 units and 1 deg)", "",
                  "| start | refinement | median t | median r (deg) | under | iterations | "
                  "converged | ms / image |", "|---|---|---|---|---|---|---|---|",
                  f"| Exp. 4 (PMNet) | none | {a['t']:.3f} | {a['r']:.2f} | "
                  f"{100 * a['under']:.0f} % | | | |",
                  f"| retrieval | none | {rt['t']:.3f} | {rt['r']:.2f} | "
                  f"{100 * rt['under']:.0f} % | | | |"]
        for name, r in res["runs"].items():
            start = "retrieval" if name.startswith("retrieval") else "Exp. 4 (PMNet)"
            how = name.split("_", 1)[1].replace("_", " ")
            n = f" ({r['images']} images)" if "images" in r else ""
            lines.append(f"| {start} | {how}{n} | {r['t']:.3f} | {r['r']:.2f} | "
                         f"{100 * r['under']:.0f} % | {r['iterations']:.1f} | "
                         f"{100 * r['converged']:.0f} % | {r['ms_per_image']:.0f} |")
        ratios = []
        for n in budgets:
            r = res["runs"].get(f"apr_lm_{n}")
            if r is None:
                continue
            start = r.get("init", a)  # the longest budget runs on half the images
            ratios.append(f"{n} iterations {r['t'] / start['t']:.2f}x / "
                          f"{r['r'] / start['r']:.2f}x")
        lines += ["", "Refined / initial median, translation / rotation (Exp. 4 start; the "
                  "target is <= 0.2x each): " + (", ".join(ratios) or "not run") + "."]
        if "floor" in res:
            fl = res["floor"]
            lines.append(f"Photometric floor: the refined pose's loss (full resolution) is "
                         f"below the true pose's for {100 * fl['refined_below_truth']:.0f} % "
                         f"of the images (median loss {fl['loss_refined_median']:.2e} "
                         f"refined, {fl['loss_true_median']:.2e} at the truth).")
        if "basin" in res:
            lines.append(
                "Basin (true poses perturbed by the RVS sampler; share under 0.05 / 1 deg "
                f"after {res['basin']['iterations']} iterations, {res['basin']['images']} "
                "images): " + ", ".join(f"{t} / {r} deg: {100 * x:.0f} %" for (t, r), x in
                                       zip(res["basin"]["magnitudes"], res["basin"]["rates"]))
                + f" (plot: `{res['basin']['plot']}`"
                + (f"; {res['basin']['ms_per_image']:.0f} ms per image"
                   if "ms_per_image" in res["basin"] else "") + ").")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--scenes", default=None, help="default: lego,fox (--quick: lego)")
    p.add_argument("--set", action="append", default=[], metavar="[SCENE:]KEY=VALUE",
                   help="override a setting of the accuracy section's config, for one scene "
                        "or all (e.g. fox:stage2.steps=1500 for a NeRF-P trained so)")
    p.add_argument("--images", type=int, default=24)
    p.add_argument("--budgets", default="10,30,100",
                   help="iteration budgets from the APR (the second also for retrieval, Adam "
                        "and the basin)")
    p.add_argument("--out", type=Path, default=None,
                   help="runs folder [default: out/bench_accuracy, the accuracy section's; "
                        "--quick: out/bench_refine_quick, its own small runs]")
    p.add_argument("--extras", default=None, metavar="SCENE",
                   help="the scene of the Adam comparison and the basin [default: the first "
                        "of --scenes; 'none': no scene] (to measure the scenes in separate runs)")
    p.add_argument("--parts", default=",".join(PARTS),
                   help=f"which measurements to run, some of {','.join(PARTS)} (adam and "
                        "basin only on the --extras scene; floor needs budgets)")
    p.add_argument("--merge", type=Path, action="append", default=[], metavar="JSON",
                   help="results of an earlier run (its --json) to merge this run's into, "
                        "scene by scene; this run's parts win")
    p.add_argument("--split", choices=("test", "val", "heldout"), default="test",
                   help="frames to refine: the labelled test frames (reported), the "
                        "training split's validation frames (for choosing settings), or "
                        "those frames against a colour-only NeRF trained without them "
                        "(novel views; trained in <run_dir>_heldout if missing)")
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    parts = tuple(x for x in args.parts.split(",") if x)
    for x in parts:
        if x not in PARTS:
            raise SystemExit(f"--parts: unknown part {x!r}; expected some of {', '.join(PARTS)}")
    torch.set_num_threads(2)
    budgets = [int(x) for x in args.budgets.split(",")]
    if args.quick:
        args.images, budgets = min(args.images, 4), [3]
    if args.scenes is None:
        args.scenes = "lego" if args.quick else "lego,fox"
    overrides = parse_overrides(args.set, args.scenes.split(","))
    if args.out is None:
        args.out = Path("out/bench_refine_quick" if args.quick else "out/bench_accuracy")
    results = []
    extras = args.extras or args.scenes.split(",")[0]
    for scene in args.scenes.split(","):
        if not (B.DATA / scene).is_dir():
            print(f"  {scene}: skipped: {B.DATA / scene} not found")
            continue
        t0 = time.perf_counter()
        r = run_scene(scene, args.quick, args.images, budgets, args.out, extras=scene == extras,
                      overrides=overrides.get(scene), parts=parts, split=args.split)
        r["overrides"] = overrides.get(scene, {})
        r["s"] = time.perf_counter() - t0
        results.append(r)
    for path in args.merge:
        earlier = {r["scene"]: r for r in json.loads(path.read_text(encoding="utf-8"))}
        ran = {r["scene"] for r in results}
        results = [merge(earlier[r["scene"]], r) if r["scene"] in earlier else r
                   for r in results] + [r for sc, r in earlier.items() if sc not in ran]
    print(markdown(results, budgets))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
