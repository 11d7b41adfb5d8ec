"""Do the PoseMap terms' gradients point the right way, block by block? (issue 14)

At an APR's predicted poses, the gradient of a PoseMap term with respect to the 12 pose
numbers is split into its rotation block (the 3x3) and its translation block (the last
column). A small step against each block alone (10 % of that block's error norm, the other
block left as predicted) should lower that block's error if the term carries the pose's
information. Two ways of taking the term:

- **coupled** (the paper's): the PoseMap rendered at the predicted pose, both blocks at once;
- **decoupled** (``apr.posemap_decouple``): the rotation block's gradient from a PoseMap at the
  predicted rotation with the true translation, the translation block's from one at the
  predicted translation with the true rotation.

For L_posemap on labelled training images (cosine against the PoseMap at the true pose) and
for L_rvs's PoseMap term on RVS renders (L2 against the PoseMap at the RVS pose), this prints
the share of images where the step lowers the block's error, the median change, and the
median cosine between the block's gradient and the block's error (pred - true). No training;
an APR checkpoint and the NeRF-P of its run directory are read.

    python benchmarks/posemap_directions.py CONFIG.toml APR.safetensors [--images 48]
"""

from __future__ import annotations

import argparse
import statistics

import torch
import torch.nn.functional as F

from pmrs import config as C
from pmrs import metrics as M
from pmrs.apr import pose12_to_c2w, posemap_l2_loss, posemap_loss
from pmrs.apr import train as T

BLOCKS = {"rotation": list(T.POSE12_ROTATION), "translation": list(T.POSE12_TRANSLATION)}


def _errors(pose12: torch.Tensor, gt: torch.Tensor) -> tuple[float, float]:
    t, r = M.pose_errors(pose12_to_c2w(pose12.double()), gt.double())
    return float(t[0]), float(r[0])


def study(apr, nerf, cfg, data, images, gt, hist, target_pm, loss_fn) -> dict:
    with torch.no_grad():
        pred = apr(images, train=False).pose
    out: dict = {}
    for mode in ("coupled", "decoupled"):
        rows: dict[str, list[tuple[float, float]]] = {b: [] for b in BLOCKS}
        for i in range(pred.shape[0]):
            e = pred[i] - gt[i, :3, :4].reshape(12).to(pred)

            def grad_at(mix) -> torch.Tensor:
                """The term's gradient w.r.t. the pose, its PoseMap rendered at mix(pose)."""
                p = pred[i:i + 1].clone().requires_grad_(True)
                pm = T._posemap(nerf, cfg, data, pose12_to_c2w(mix(p)), hist[i:i + 1],
                                grad=True)
                loss_fn(pm, target_pm[i:i + 1]).backward()
                return p.grad[0]

            if mode == "coupled":
                v = grad_at(lambda p: p)  # one render gives both blocks
            else:
                v = torch.zeros(12)
                for name, blk in BLOCKS.items():
                    rows_ = torch.tensor([name == "rotation"])
                    v[blk] = grad_at(lambda p: T._decoupled(p, gt[i:i + 1], rows_))[blk]
            t0, r0 = _errors(pred[i:i + 1], gt[i:i + 1])
            for name, blk in BLOCKS.items():
                d = torch.zeros(12)
                d[blk] = v[blk]
                if float(d.norm()) == 0.0:
                    continue
                q = (pred[i] - 0.1 * e[blk].norm() / d.norm() * d).unsqueeze(0)
                t1, r1 = _errors(q, gt[i:i + 1])
                change = (r1 - r0) if name == "rotation" else (t1 - t0)
                cos = float(F.cosine_similarity(v[blk], e[blk], dim=0))
                rows[name].append((change, cos))
        out[mode] = {name: {"lowers": sum(c < 0 for c, _ in r) / len(r),
                            "median_change": statistics.median(c for c, _ in r),
                            "median_cos": statistics.median(x for _, x in r), "n": len(r)}
                     for name, r in rows.items() if r}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("config", help="the run's configuration (its run_dir holds the NeRF-P)")
    ap.add_argument("apr", help="an APR checkpoint of that run (e.g. exp1/best.safetensors)")
    ap.add_argument("--images", type=int, default=48)
    args = ap.parse_args()
    torch.set_num_threads(2)
    cfg = C.load_config(path=args.config)
    nerf = T.load_nerf(cfg, "cpu")
    data = T.load_apr_data(cfg)
    apr = T.build_apr(cfg, "cpu", announce=False)
    apr.load_state_dict(T.ckpt.read_tensors(args.apr))
    n = min(args.images, data.train_c2w.shape[0])
    idx = list(range(n))
    cache = T._Views(data.train_c2w, data.train_hist, cfg, data)
    res = {"L_posemap, training images": study(
        apr, nerf, cfg, data, T._f32(data.train_images[idx]), data.train_c2w[idx],
        data.train_hist[idx], cache.posemaps(nerf, cfg, data, idx, "cpu"), posemap_loss)}
    rcfg = C.replace(cfg, **{"apr.rvs_pool": n})
    pool = T._RvsPool().get(nerf, rcfg, data, 0, "cpu")
    res["L_rvs PoseMap term, RVS renders"] = study(
        apr, nerf, rcfg, data, pool.renders(nerf, rcfg, data, idx, "cpu"), pool.c2w[idx],
        pool.hist[idx], pool.posemaps(nerf, rcfg, data, idx, "cpu"), posemap_l2_loss)
    print(f"{args.apr}, {n} images; a step of 10 % of the block's error against the block's "
          "gradient alone:\n")
    print("| term | mode | rotation: lowers r_err | median change deg | median cos | "
          "translation: lowers t_err | median change | median cos |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for term, r in res.items():
        for mode, b in r.items():
            ro, tr = b["rotation"], b["translation"]
            print(f"| {term} | {mode} | {ro['lowers']:.0%} | {ro['median_change']:+.3f} | "
                  f"{ro['median_cos']:+.2f} | {tr['lowers']:.0%} | "
                  f"{tr['median_change']:+.4f} | {tr['median_cos']:+.2f} |")


if __name__ == "__main__":
    main()
