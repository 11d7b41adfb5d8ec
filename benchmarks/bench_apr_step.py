"""APR training step time (issue 19): one Exp. 4 (PMNet) step with the hash field's fused
encoding Jacobian against the same step through libtorch's autograd graph of the encoding (the
code path before it), and with the balancing rules on the pose head (``apr.balance_on =
"head"``: one backward pass per step, one APR pass for the real batch and the RVS views, one
render for both PoseMap terms) against the rules on every parameter (one per term), side
by side in one run, with Exp. 1 (L_pose alone) for scale, and the step before all four levers
(the convolution weights also contiguous, as before they were held channels-last, and the pose
branch composited in one piece, as before it ran in blocks of samples).

Uses the NeRF-P of the *accuracy* section (``benchmarks/bench_accuracy.py``,
``out/bench_accuracy/<scene>``; trained here first with the same settings when missing) and a
fresh APR of the section's settings. Steps are taken after the PoseMap terms switch on
(``apr.posemap_start``), once the render caches are filled; the two paths alternate in rounds
(``--rounds`` x ``--steps``) so that drift of the machine's speed hits both alike. Reported:
the median seconds per step of each variant and the ratio, and the same for one PoseMap render
with its backward at the predicted poses (the L_posemap term alone).

    python benchmarks/bench_apr_step.py [--scenes lego,fox] [--rounds 3] [--steps 4]
                                        [--set [SCENE:]KEY=VALUE] [--out out/bench_accuracy]
                                        [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from bench_refine import ensure_nerf, parse_overrides
from pmrs.apr import pose12_to_c2w
from pmrs.apr import train as T
from pmrs.config import replace


def time_steps(scene: str, out: Path, rounds: int, steps: int,
               overrides: dict | None = None) -> dict:
    cfg = ensure_nerf(scene, False, out, overrides)
    nerf = T.load_nerf(cfg, "cpu")
    data = T.load_apr_data(cfg)
    start = int(cfg.apr.posemap_start * cfg.apr.steps)
    res: dict = {"scene": scene, "resolution": [data.intrinsics.width, data.intrinsics.height],
                 "rounds": rounds, "steps": steps}
    runs = {}
    # Exp. 4 with the balancing rules on every parameter (one backward pass per term) and on
    # the pose head (one backward pass per step, apr.balance_on = "head"); "exp4_before" as
    # "exp4_params" with its convolution weights contiguous (the layout before 7875fb9, which
    # holds them channels-last like the activations; set here in Python, same values).
    setups = {"exp1": (1, "parameters", False), "exp4_before": (4, "parameters", True),
              "exp4_params": (4, "parameters", False), "exp4_head": (4, "head", False)}
    for key, (exp, on, contiguous) in setups.items():
        c = replace(cfg, **{"apr.experiment": exp, "apr.balance_on": on})
        apr = T.build_apr(c, "cpu", announce=False)
        if contiguous:
            for v in apr.named_parameters().values():
                if v.dim() == 4:
                    v.data = v.data.contiguous()
        opt = torch.optim.Adam(apr.parameters(), lr=c.apr.lr)
        cache, pool = T._Views(data.train_c2w, data.train_hist, cfg, data), T._RvsPool()
        # Fill the caches of every training frame and the RVS pool first (done once per run).
        t0 = time.perf_counter()
        cache.posemaps(nerf, c, data, list(range(data.train_c2w.shape[0])), "cpu")
        T._apr_step(apr, nerf, c, data, opt, start, "cpu", cache, pool)
        res[f"{key}_fill_s"] = time.perf_counter() - t0
        runs[key] = (c, apr, opt, cache, pool)
    # (setup, fused encoding Jacobian): "exp4_before" is the step before all four levers (the
    # fused Jacobian, the head rule, channels-last weights, the pose branch in blocks: it runs
    # with one piece), "exp4_tch" before the first two.
    # "exp4_head_two" is "exp4_fused_head" with two APR passes and two PoseMap renders a step
    # (_apr_step(merge=False): the head rule's step before 78a829d), stepping the same model.
    variants = {"exp1": ("exp1", True, True), "exp4_before": ("exp4_before", False, True),
                "exp4_tch": ("exp4_params", False, True),
                "exp4_fused": ("exp4_params", True, True),
                "exp4_fused_head": ("exp4_head", True, True),
                "exp4_head_two": ("exp4_head", True, False)}
    per: dict[str, list[float]] = {k: [] for k in variants}
    block = nerf.pose_composite_block
    step = start + 1
    for _ in range(rounds):
        for name, (key, fused, merge) in variants.items():
            c, apr, opt, cache, pool = runs[key]
            nerf.set_fused_position_grad(fused)
            nerf.set_pose_composite_block(0 if name == "exp4_before" else block)
            for _ in range(steps):
                t0 = time.perf_counter()
                T._apr_step(apr, nerf, c, data, opt, step, "cpu", cache, pool, merge=merge)
                per[name].append(time.perf_counter() - t0)
                step += 1
    nerf.set_fused_position_grad(True)
    nerf.set_pose_composite_block(block)
    res["step_s"] = {k: statistics.median(v) for k, v in per.items()}
    # L_posemap's render alone: PoseMaps at 8 predicted poses and their backward to the poses.
    c, apr, *_ = runs["exp4_params"]
    idx = list(range(min(8, data.train_c2w.shape[0])))
    with torch.no_grad():
        pred = apr(T._f32(data.train_images[idx]), train=False).pose
    hist = data.train_hist[idx]
    render: dict[str, list[float]] = {"tch": [], "fused": []}
    grads = {}
    for _ in range(rounds):
        for name, fused in (("tch", False), ("fused", True)):
            nerf.set_fused_position_grad(fused)
            p = pred.detach().requires_grad_(True)
            t0 = time.perf_counter()
            pm = T._posemap(nerf, c, data, pose12_to_c2w(p), hist, grad=True)
            pm.square().sum().backward()
            render[name].append(time.perf_counter() - t0)
            grads[name] = p.grad.clone()
    nerf.set_fused_position_grad(True)
    res["posemap_grad_s"] = {k: statistics.median(v) for k, v in render.items()}
    res["posemap_grad_rel_diff"] = float((grads["tch"] - grads["fused"]).norm()
                                         / grads["tch"].norm())
    s = res["step_s"]
    print(f"  {scene}: Exp. 4 step {s['exp4_tch']:.3f} s (tch) -> {s['exp4_fused']:.3f} s "
          f"(fused), {s['exp4_tch'] / s['exp4_fused']:.2f}x -> {s['exp4_fused_head']:.3f} s "
          f"(fused, head rule), {s['exp4_tch'] / s['exp4_fused_head']:.2f}x; "
          f"{s['exp4_before'] / s['exp4_fused_head']:.2f}x against the step before all four "
          f"levers ({s['exp4_before']:.3f} s); "
          f"Exp. 1 {s['exp1']:.3f} s; "
          f"PoseMap render + backward {res['posemap_grad_s']['tch']:.3f} -> "
          f"{res['posemap_grad_s']['fused']:.3f} s", flush=True)
    return res


def markdown(results: list[dict]) -> str:
    lines = ["Median seconds per APR step (compact backbone, batch 8, the *accuracy* section's "
             "settings: L_posemap on the batch, the PoseMap term of L_rvs on 2 RVS views) after "
             "the PoseMap terms switch on, caches filled. `tch`: the encoding differentiated by "
             "libtorch's autograd (the path before the fused Jacobian) and the balancing rules "
             "on every parameter (one backward pass per term); `fused`: the fused Jacobian; "
             "`fused, head`: and the rules on the pose head (`apr.balance_on = \"head\"`, one "
             "backward pass per step; since 78a829d also the real batch and the RVS views "
             "through the APR in one pass and both PoseMap terms in one render); `head, two "
             "passes`: `fused, head` with two APR passes and two renders a step (the head "
             "rule's step before 78a829d); `before`: `tch` with the convolution weights "
             "contiguous "
             "(the layout before they were held channels-last, 7875fb9) and the pose branch "
             "composited in one piece (`NerfModel.set_pose_composite_block(0)`, the layout "
             "before blocks of samples), i.e. the step before all four levers; all "
             "alternated in the same run.", "",
             "| scene | size | Exp. 1 step s | Exp. 4 step s, before | tch | fused | "
             "head, two passes | fused, head | speed-up fused / head / both / all four / one "
             "pass | L_posemap render + backward s, tch / fused | gradient rel. diff |",
             "|---|---|---:|---:|---:|---:|---:|---:|---|---|---:|"]
    for r in results:
        s, g = r["step_s"], r["posemap_grad_s"]
        lines.append(f"| {r['scene']} | {r['resolution'][0]}x{r['resolution'][1]} | "
                     f"{s['exp1']:.3f} | {s['exp4_before']:.3f} | {s['exp4_tch']:.3f} | "
                     f"{s['exp4_fused']:.3f} | {s['exp4_head_two']:.3f} | "
                     f"{s['exp4_fused_head']:.3f} | "
                     f"{s['exp4_tch'] / s['exp4_fused']:.2f}x / "
                     f"{s['exp4_fused'] / s['exp4_fused_head']:.2f}x / "
                     f"{s['exp4_tch'] / s['exp4_fused_head']:.2f}x / "
                     f"{s['exp4_before'] / s['exp4_fused_head']:.2f}x / "
                     f"{s['exp4_head_two'] / s['exp4_fused_head']:.2f}x | {g['tch']:.3f} / "
                     f"{g['fused']:.3f} | {r['posemap_grad_rel_diff']:.1e} |")
    lines.append("")
    lines.append(f"{results[0]['rounds']} rounds of {results[0]['steps']} steps per variant.")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="lego only, 2 rounds of 2 steps")
    ap.add_argument("--scenes", default="lego,fox")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--set", action="append", default=[], metavar="[SCENE:]KEY=VALUE",
                    help="override a setting of the accuracy section's config, as in "
                         "bench_refine.py (e.g. fox:stage2.steps=1500 for a NeRF-P trained so)")
    ap.add_argument("--out", default="out/bench_accuracy")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(2)
    scenes = ["lego"] if args.quick else [s for s in args.scenes.split(",") if s]
    rounds, steps = (2, 2) if args.quick else (args.rounds, args.steps)
    overrides = parse_overrides(args.set, scenes)
    results = [time_steps(s, Path(args.out), rounds, steps, overrides.get(s)) for s in scenes]
    print(markdown(results))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
