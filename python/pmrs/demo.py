"""``make demo``: the whole PoseMap pipeline on the built-in synthetic scene, on CPU in minutes.

1. the built-in room (``pmrs.synthetic``) written as a 7-Scenes-layout dataset (300 training
   frames on loops, 100 test frames on a separate path, 80x60 after downsampling);
2. NeRF-H (stage 1, colour) and NeRF-P (stage 2, pose branch + PoseMap decoder), the
   ``quick_hash`` preset of :mod:`pmrs.config` (the ``quick`` preset with the hash field);
3. the APR trained as Exp. 1 (L_pose + L_image + L_rvs, no PoseMap) and Exp. 4 (PMNet: every
   term, L_posemap through the frozen NeRF-P), then Exp. 6 (PMNet_ud: Exp. 4 fine-tuned on the
   unlabelled 10 % of the test path with L_image + L_posemap);
4. ``pm-eval`` (the Rust binary) on each best-validation checkpoint over the labelled test
   frames: errors, recalls, throughput, the outlier table; then ``pm-eval --refine`` on
   PMNet's poses of every fifth test frame (test-time refinement against the NeRF-P);
5. reports: trajectory plots (ground truth green, predictions red, rotation-error colour bar)
   and a PoseMap panel (input, render at the predicted pose, PoseMap PCA, APR features);
6. the table of the three models against the mean-pose baseline and nearest-neighbour image
   retrieval (the pose of the most similar training image), and the refined poses beside
   Exp. 4's on the same frames.

Everything goes under ``$PMRS_OUT`` (default ``out/demo``). A second run reuses finished
stages (checkpoints are resumed); delete the folder to start over. No GPU needed; a visible
GPU is used.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch

from . import report
from .apr import train as apr_train
from .nerf import checkpoint as ckpt
from . import config as cfgmod
from .nerf import train as nerf_train

OUT = Path(os.environ.get("PMRS_OUT", "out/demo"))
REPO = Path(__file__).resolve().parents[2]
# The quick preset with the hash field: on the built-in scene it reaches a higher held-out PSNR
# than the MLP field in a fraction of the time (BENCHMARKS.md, NeRF training block).
PRESET = "quick_hash"
# Refinement (step 4b): every REFINE_EVERY-th labelled test frame, REFINE_ITERATIONS each.
REFINE_EVERY = 5
REFINE_ITERATIONS = 10


def _pm_eval_binary() -> Path | None:
    env = os.environ.get("PMRS_EVAL")
    for p in ([Path(env)] if env else []) + [REPO / "target" / "release" / "pm-eval"]:
        if p.is_file():
            return p
    return None


def _step(text: str) -> None:
    print(f"\n== {text}", flush=True)


def _resume(run_dir: Path) -> bool:
    return ckpt.latest_checkpoint(run_dir) is not None


def _names_file(names: list[str], path: Path) -> Path:
    path.write_text("".join(n + "\n" for n in names), encoding="utf-8")
    return path


ERROR_KEYS = ("median_t_err_m", "median_r_err_deg", "mean_t_err_m", "mean_r_err_deg")


def _errors(summary: dict) -> dict:
    """The table's error columns of a summary (missing ones as None)."""
    return {k: summary.get(k) for k in ERROR_KEYS}


def _pm_eval(binary: Path, checkpoint: Path, frames: Path, out_json: Path, poses: Path,
             *extra: str) -> tuple[int, dict | None]:
    """Runs pm-eval on ``frames``: its exit code and JSON report (None, the error printed,
    when it failed)."""
    cmd = [str(binary), "--checkpoint", str(checkpoint), "--frames", str(frames),
           "--json", str(out_json), "--poses", str(poses), *extra]
    print("$ " + " ".join(cmd), flush=True)
    rc = subprocess.run(cmd).returncode
    if rc != 0:
        print(f"pm-eval failed ({rc})", file=sys.stderr)
        return rc, None
    return rc, json.loads(out_json.read_text())


def main() -> int:
    t_start = time.perf_counter()
    OUT.mkdir(parents=True, exist_ok=True)
    cfg = cfgmod.load_config(preset=PRESET, overrides=[
        f"run_dir={OUT / 'run'}", f"data.root={OUT / 'dataset'}"])
    run = Path(cfg.run_dir)
    cfgmod.save_config(cfg, OUT / "demo.toml")
    device = nerf_train.resolve_device(cfg.device)
    print(f"pmrs demo: built-in scene, preset {PRESET!r}, device {device}, output {OUT}")

    _step("1-2. NeRF-H (stage 1) and NeRF-P (stage 2)")
    t = time.perf_counter()
    s = nerf_train.train(cfg, resume=_resume(run))
    s.pop("model", None)
    final = s.get("final") or {}
    nerf_s = time.perf_counter() - t
    print(f"NeRF: held-out PSNR {final.get('psnr', float('nan')):.2f} dB at "
          f"{s['resolution'][0]}x{s['resolution'][1]}; pose decoder on held-out PoseMaps: "
          f"{final.get('median_t_err_m', float('nan')):.3f} m, "
          f"{final.get('median_r_err_deg', float('nan')):.2f} deg ({nerf_s:.0f} s)")

    runs = {}
    exps = [("Exp. 1 (APR, no PoseMap)", "exp1", cfgmod.replace(
                cfg, **{"apr.experiment": 1, "apr.run_name": "exp1"}), apr_train.train_apr),
            ("Exp. 4 (PMNet)", "exp4", cfgmod.replace(
                cfg, **{"apr.experiment": 4, "apr.run_name": "exp4"}), apr_train.train_apr),
            ("Exp. 6 (PMNet_ud)", "exp6", cfgmod.replace(
                cfg, **{"finetune.experiment": 6, "finetune.init": "exp4",
                        "finetune.run_name": "exp6"}), apr_train.finetune_apr)]
    for i, (label, name, c, fn) in enumerate(exps):
        _step(f"3.{i + 1} {label}")
        t = time.perf_counter()
        r = fn(c, resume=_resume(run / name))
        r.pop("model", None)
        r["wall_s"] = time.perf_counter() - t
        r["reused"] = r["losses"]["steps"] == 0  # resumed a finished run: no step taken
        runs[name] = (label, r)
        test = r.get("test") or {}
        print(f"{label}: test median {test.get('median_t_err_m', float('nan')):.3f} m, "
              f"{test.get('median_r_err_deg', float('nan')):.2f} deg ({r['wall_s']:.0f} s)")

    data = apr_train.load_apr_data(cfg)
    names = _names_file(data.test_names, OUT / "test_frames.txt")
    _step("4. pm-eval (Rust) on the labelled test frames")
    binary = _pm_eval_binary()
    evals = {}
    refined = None
    if binary is None:
        print("pm-eval was not built (make build builds it); skipping")
    else:
        for name, (label, _) in runs.items():
            rc, report_ = _pm_eval(binary, run / name / "best.safetensors", names,
                                   OUT / f"pm-eval-{name}.json", OUT / f"poses-{name}.txt",
                                   *(() if name == "exp6" else ("--quiet",)))
            if report_ is None:
                return rc
            evals[name] = report_
        # Test-time refinement of PMNet's poses against the NeRF-P (pmrs.refine through
        # pm-eval --refine), on every REFINE_EVERY-th labelled test frame to keep the demo short.
        _step(f"4b. refinement: Exp. 4's poses, {REFINE_ITERATIONS} iterations against NeRF-P")
        rc, refined = _pm_eval(binary, run / "exp4" / "best.safetensors",
                           _names_file(data.test_names[::REFINE_EVERY],
                                       OUT / "refine_frames.txt"),
                           OUT / "pm-eval-exp4-refined.json", OUT / "poses-exp4-refined.txt",
                           "--quiet", "--refine", str(REFINE_ITERATIONS))
        if refined is None:
            return rc

    _step("5. reports")
    from .apr import AprNet  # noqa: F401  (the networks are loaded by the Localizer)
    from . import Localizer

    plots = []
    world = data.world
    import pmrs

    gt = pmrs._core.data_world_map(data.test_c2w.double(), world["average_c2w"],
                                   world["scale"], to_dataset=True)
    train_ds = pmrs._core.data_world_map(data.train_c2w.double(), world["average_c2w"],
                                         world["scale"], to_dataset=True)
    for name, (label, _) in runs.items():
        loc = Localizer.load(run / name / "best.safetensors", device=device)
        poses = loc.localize_batch(data.test_images.all())
        pred = torch.stack([p.c2w for p in poses])
        _, r_err = pmrs.metrics.pose_errors(pred, gt)
        plots.append(report.plot_trajectory(gt, pred, r_err, OUT / f"trajectory-{name}.png",
                                            title=label, train_c2w=train_ds))
    # PoseMap panel of one test frame with PMNet.
    nerf = apr_train.load_nerf(cfg, device)
    loc = Localizer.load(run / "exp4" / "best.safetensors", device=device)
    i = 0
    img = data.test_images[i:i + 1]
    with torch.no_grad():
        out = loc.apr(apr_train._f32(img).to(device), features=True)
        c2w_pred = apr_train.pose12_to_c2w(out.pose)
        hist = pmrs.nerf.luminance_histogram(apr_train._f32(img))
        settings = nerf_train.settings_of(cfg, data)
        stride = cfgmod.posemap_stride_for(cfg.render.posemap_stride, data.intrinsics.height,
                                           data.intrinsics.width)
        rendered = nerf.render_image(c2w_pred[0], data.intrinsics, hist, settings,
                                     chunk=cfg.render.chunk).rgb
        pm_pred = nerf.render_posemap(c2w_pred, data.intrinsics, hist, settings,
                                      stride=stride)[0]
        pm_gt = nerf.render_posemap(data.test_c2w[i:i + 1].to(device), data.intrinsics, hist,
                                    settings, stride=stride)[0]
    plots.append(report.plot_posemap_panel(
        apr_train._f32(img[0]), rendered.cpu(), pm_pred.cpu(), out.features[0].cpu(),
        OUT / "posemap-panel.png", posemap_gt=pm_gt.cpu()))

    _step("6. results on the labelled test frames of the built-in scene")
    rows = []
    base = runs["exp1"][1]["mean_pose_baseline"]
    rows.append({"name": "mean training pose", **base, "note": "the floor to beat"})
    # The peer a user would pick instead: the pose of the nearest labelled training image.
    from . import retrieval

    ret = retrieval.retrieval_errors(torch.cat([data.train_images.all(), data.val_images.all()]),
                                     torch.cat([data.train_c2w, data.val_c2w]),
                                     data.test_images.all(), data.test_c2w, scale=data.scale)
    rows.append({"name": "retrieval (32x32 thumbnails)",
                 **_errors(ret),
                 "note": "the pose of the nearest training image"})
    for name, (label, r) in runs.items():
        e = evals.get(name, {}).get("summary") or r.get("test") or {}
        row = {"name": label, **_errors(e),
               "note": f"{r['steps']} steps, " + ("reused from an earlier run" if r["reused"]
                                                   else f"{r['wall_s']:.0f} s")}
        timing = evals.get(name, {}).get("timing")
        if timing:
            row["note"] = (f"{row['note']}, pm-eval "
                           f"{timing.get('ms_per_image', float('nan')):.1f} ms/image")
        rows.append(row)
    if refined is not None:
        n = refined["summary"]["n"]
        x = refined["refined"]
        rows.append({"name": f"Exp. 4 on the refinement's {n} frames",
                     **_errors(refined["summary"]),
                     "note": f"every {REFINE_EVERY}th test frame"})
        rows.append({"name": f"Exp. 4 + refinement ({x['iterations']} iterations)",
                     **_errors(x["summary"]),
                     "note": f"same {n} frames, {x['ms_per_image'] / 1000:.1f} s/image, "
                             f"{100 * x['converged_fraction']:.0f}% converged"})
    text = report.write_table(rows, OUT / "results.md")
    print(text)
    total = time.perf_counter() - t_start
    print("plots:\n" + "\n".join(f"  {p}" for p in plots))
    print(f"table: {OUT / 'results.md'}\ntotal wall time: {total:.0f} s")
    (OUT / "demo-summary.json").write_text(json.dumps({
        "total_s": total, "nerf": {"s": nerf_s, "final": final},
        "runs": {k: v[1] for k, v in runs.items()}, "pm_eval": evals,
        "pm_eval_refined": refined,
        "plots": [str(p) for p in plots]}, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
