"""Full PoseMap rendering: pmrs against plain eager PyTorch on the same weights, one run.

For images of 240x427 and 480x854 (PoseMap grids of 15x26 and 30x53 rays at stride 16) it
times, without gradients and with a gradient with respect to the camera pose (L_posemap's path):

  * torch : the plain PyTorch NeRF-P of benchmarks/plain_nerf.py (per-sample pose head),
  * pmrs  : ``NerfModel.render_posemap`` with the MLP field (same samples: 2 passes x N),
  * hash  : ``NerfModel.render_posemap`` with the hash field (``render.march_steps`` steps,
            occupancy grid freshly initialised, i.e. every cell occupied: its slowest case),

at DFNet's NeRF-H size (width 128, depth 8, 256 PoseMap channels), and prints ms per PoseMap and
the ratios torch / pmrs.

    python benchmarks/bench_render.py [--quick] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import torch

import pmrs
from pmrs.nerf import NerfModel, RenderSettings

import plain_nerf
from timing import timeit

SIZES = [(240, 427), (480, 854)]


def run(quick: bool) -> dict:
    torch.manual_seed(0)
    n = 32 if quick else 64
    cfg = dict(width=128, depth=8, skip=4, pos_freqs=10, dir_freqs=4, appearance_dim=48,
               transient=False, pose_feature_dim=256)
    mlp = NerfModel(**cfg)
    hsh = NerfModel(**cfg, field="hash", hash_log2_table_size=17, hash_max_resolution=1024)
    for m in (mlp, hsh):
        m.set_trainable("color", False)
        m.set_trainable("pose", False)
    p = {k: v.detach() for k, v in mlp.named_parameters().items()}
    s_mlp = RenderSettings(near=0.05, far=2.5, n_coarse=n, n_fine=0)
    s_hash = RenderSettings(near=0.05, far=2.5, march_steps=2 * n)
    s_grad = lambda s: s.replace(detach_weights=False)
    hist = torch.full((1, 10), 0.1)
    c2w = torch.eye(4)[:3][None].clone()
    c2w[0, 2, 3] = 0.5
    min_time = 0.5 if quick else 2.0
    rows = []
    for h, w in SIZES:
        k = pmrs.camera.Intrinsics(0.9 * w, 0.9 * w, w / 2, h / 2, w, h)
        rays = pmrs.camera.posemap_rays(c2w, k, 16)
        o, d = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
        row = {"size": f"{h}x{w}", "rays": int(o.shape[0]), "samples": 2 * n}

        def plain():
            with torch.no_grad():
                plain_nerf.render_posemap(p, mlp.config, o, d, hist, 0.05, 2.5, n)

        def ours(m, s):
            with torch.no_grad():
                m.render_posemap(c2w, k, hist, s, stride=16)

        def plain_grad():
            x = c2w.clone().requires_grad_(True)
            r = pmrs.camera.posemap_rays(x, k, 16)
            f = plain_nerf.render_posemap(
                {**p}, mlp.config, r.origins.reshape(-1, 3), r.directions.reshape(-1, 3), hist,
                0.05, 2.5, n)
            f.sum().backward()

        def ours_grad(m, s):
            x = c2w.clone().requires_grad_(True)
            m.render_posemap(x, k, hist, s_grad(s), stride=16).sum().backward()

        # Same numbers first (the reference computes what pmrs computes).
        with torch.no_grad():
            a = plain_nerf.render_posemap(p, mlp.config, o, d, hist, 0.05, 2.5, n)
            b = mlp.render_posemap(c2w, k, hist, s_mlp, stride=16).reshape(a.shape)
        row["max_abs_diff"] = float((a - b).abs().max())
        row["torch_ms"] = 1e3 * timeit(plain, min_time, min_runs=2)
        row["pmrs_ms"] = 1e3 * timeit(lambda: ours(mlp, s_mlp), min_time, min_runs=2)
        row["hash_ms"] = 1e3 * timeit(lambda: ours(hsh, s_hash), min_time, min_runs=2)
        row["torch_grad_ms"] = 1e3 * timeit(plain_grad, min_time, min_runs=2)
        row["pmrs_grad_ms"] = 1e3 * timeit(lambda: ours_grad(mlp, s_mlp), min_time, min_runs=2)
        row["hash_grad_ms"] = 1e3 * timeit(lambda: ours_grad(hsh, s_hash), min_time, min_runs=2)
        rows.append(row)
        print(f"{row['size']}: torch {row['torch_ms']:.1f} ms, pmrs {row['pmrs_ms']:.1f} ms "
              f"({row['torch_ms'] / row['pmrs_ms']:.2f}x), hash {row['hash_ms']:.1f} ms; with "
              f"grad: torch {row['torch_grad_ms']:.1f}, pmrs {row['pmrs_grad_ms']:.1f}, hash "
              f"{row['hash_grad_ms']:.1f} ms; max |diff| {row['max_abs_diff']:.1e}", flush=True)
    return {"samples_per_ray": 2 * n, "threads": torch.get_num_threads(), "rows": rows}


def markdown(res: dict) -> str:
    lines = [f"Rays through the centres of 16x16 pixel blocks, {res['samples_per_ray']} field "
             "evaluations per ray (MLP: 2 passes; hash: march steps, all cells occupied), DFNet's "
             "NeRF-H size, 256 channels; ms per PoseMap (one camera).", "",
             "| image | rays | plain PyTorch | pmrs MLP | ratio | pmrs hash | plain PyTorch "
             "+ grad | pmrs MLP + grad | ratio | pmrs hash + grad | max abs diff |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in res["rows"]:
        lines.append(
            f"| {r['size']} | {r['rays']} | {r['torch_ms']:.1f} | {r['pmrs_ms']:.1f} | "
            f"{r['torch_ms'] / r['pmrs_ms']:.2f}x | {r['hash_ms']:.1f} | "
            f"{r['torch_grad_ms']:.1f} | {r['pmrs_grad_ms']:.1f} | "
            f"{r['torch_grad_ms'] / r['pmrs_grad_ms']:.2f}x | {r['hash_grad_ms']:.1f} | "
            f"{r['max_abs_diff']:.1e} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(os.cpu_count() or 1)
    res = run(args.quick)
    print(markdown(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
