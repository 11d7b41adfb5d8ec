"""Localisation accuracy on real data: the baseline APR (Exp. 1, no PoseMap), PMNet (Exp. 4) and
PMNet_ud (Exp. 6) on ``../shared/data/lego`` and ``../shared/data/fox`` (train on train,
evaluate on val), under one stated compute budget per scene.

Per scene: a NeRF-P with the hash field (stage 1 + stage 2), then Exp. 1 and Exp. 4 with the
same APR schedule from the same seed, then Exp. 6 fine-tuning Exp. 4 on the unlabelled 10 % of
the val split. Reported: median translation error (dataset units; lego: Blender units, fox:
instant-ngp units, neither is metres) and rotation error on the labelled val frames, with the
mean training pose as a floor, and the wall time of every stage.

    python benchmarks/bench_accuracy.py [--quick] [--scenes lego,fox] [--out out/bench_accuracy]
                                        [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

from pmrs.apr.train import finetune_apr, train_apr
from pmrs.nerf.config import load_config, replace
from pmrs.nerf.train import train

HERE = Path(__file__).resolve().parent
DATA = HERE.parent.parent / "shared" / "data"

SCENES = {
    # 800x800 at downsample 16 = 50x50; white background.
    "lego": ["data.kind=transforms", "data.downsample=16", "data.eval_split=val",
             "data.white_background=true", "render.background=1.0"],
    # 1080x1920 portrait at downsample 24 = 45x80; a real capture, dark surroundings.
    "fox": ["data.kind=transforms", "data.downsample=24", "data.eval_split=val",
            "render.background=0.0"],
}
COMMON = [
    "model.field=hash", "model.hash_log2_table_size=17", "model.hash_max_resolution=1024",
    "model.width=64", "model.dir_freqs=2", "model.appearance_dim=8", "model.transient=false",
    "model.pose_feature_dim=64", "render.march_steps=128", "render.chunk=4096",
    "data.max_eval_images=4",
]


def budget(quick: bool) -> list[str]:
    if quick:
        return ["stage1.steps=200", "stage2.steps=40", "apr.steps=30", "finetune.steps=10",
                "stage1.eval_every=200", "stage2.eval_every=40", "apr.eval_every=15",
                "finetune.eval_every=5", "apr.checkpoint_every=30",
                "finetune.checkpoint_every=10"]
    return ["stage1.steps=1000", "stage2.steps=300", "apr.steps=300", "finetune.steps=60",
            "stage1.eval_every=500", "stage2.eval_every=150", "apr.eval_every=50",
            "finetune.eval_every=20", "apr.checkpoint_every=100",
            "finetune.checkpoint_every=30"]


def run_scene(scene: str, quick: bool, out: Path) -> dict:
    run_dir = out / scene
    if run_dir.exists():
        shutil.rmtree(run_dir)
    over = [f"data.root={DATA / scene}", f"data.world_dir={out / (scene + '_world')}",
            f"run_dir={run_dir}", *SCENES[scene], *COMMON, *budget(quick)]
    cfg = load_config(None, preset="quick", overrides=over)
    res: dict = {"scene": scene, "budget": budget(quick)}
    t0 = time.perf_counter()
    s = train(cfg, progress=False)
    res["nerf"] = {"s": time.perf_counter() - t0, "psnr": s["final"]["psnr"],
                   "resolution": s["resolution"], "train_images": s["train_images"]}
    print(f"  {scene}: NeRF-P {res['nerf']['s']:.0f} s, val PSNR {res['nerf']['psnr']:.2f} dB",
          flush=True)
    for exp in (1, 4):
        c = replace(cfg, **{"apr.experiment": exp, "apr.run_name": f"exp{exp}"})
        t0 = time.perf_counter()
        s = train_apr(c, progress=False)
        res[f"exp{exp}"] = {"s": time.perf_counter() - t0, **_errors(s["test"])}
        res["mean_pose"] = _errors(s["mean_pose_baseline"])
        print(f"  {scene}: Exp. {exp} {res[f'exp{exp}']['t']:.3f} / "
              f"{res[f'exp{exp}']['r']:.2f} deg", flush=True)
    c = replace(cfg, **{"finetune.experiment": 6, "finetune.init": "exp4",
                        "finetune.run_name": "exp6"})
    t0 = time.perf_counter()
    s = finetune_apr(c, progress=False)
    res["exp6"] = {"s": time.perf_counter() - t0, **_errors(s["test"])}
    print(f"  {scene}: Exp. 6 {res['exp6']['t']:.3f} / {res['exp6']['r']:.2f} deg", flush=True)
    return res


def _errors(e: dict) -> dict:
    return {"t": float(e["median_t_err_m"]), "r": float(e["median_r_err_deg"]),
            "n": int(e.get("n", 0))}


def markdown(results: list[dict]) -> str:
    lines = []
    for r in results:
        n = r["nerf"]
        lines += [f"**{r['scene']}** ({n['resolution'][0]}x{n['resolution'][1]}, "
                  f"{n['train_images']} training images; NeRF-P hash field {n['s']:.0f} s, val "
                  f"PSNR {n['psnr']:.2f} dB; budget `{' '.join(r['budget'])}`)", "",
                  "| model | median t (dataset units) | median r (deg) | wall s |",
                  "|---|---:|---:|---:|"]
        if r.get("mean_pose"):
            lines.append(f"| mean training pose | {r['mean_pose']['t']:.3f} | "
                         f"{r['mean_pose']['r']:.2f} | |")
        for key, name in (("exp1", "Exp. 1 (APR, no PoseMap)"), ("exp4", "Exp. 4 (PMNet)"),
                          ("exp6", "Exp. 6 (PMNet_ud)")):
            v = r[key]
            lines.append(f"| {name} | {v['t']:.3f} | {v['r']:.2f} | {v['s']:.0f} |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--scenes", default="lego,fox")
    ap.add_argument("--out", default="out/bench_accuracy")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for scene in args.scenes.split(","):
        if not (DATA / scene / "transforms_train.json").exists():
            print(f"{scene}: skipped ({DATA / scene} not found)")
            continue
        print(f"{scene}:", flush=True)
        results.append(run_scene(scene, args.quick, out))
    print(markdown(results))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
