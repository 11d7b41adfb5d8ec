"""Data-parallel training (``pmrs.distributed``): 2 processes against 1 on this machine, for
the NeRF steps (stage 1 colour, stage 2 pose branch) and the APR steps (PMNet, Exp. 4), with
the communication volume per step, and what N devices would give.

Each configuration is launched as a user would (``torchrun --standalone --nproc_per_node=N
-m pmrs ...``) on a generated scene (64x48, 60 training frames), the same steps for every
world size: one process with all the machine's threads, and N processes sharing them
(``OMP_NUM_THREADS`` = cores / N). Times are the training steps' own (evaluation and
checkpoints excluded: ``train_s`` of the NeRF checkpoint; the APR's ``train_s`` with one
validation at the end); bytes are what each rank's gradient all-reduces carried
(``reduced_bytes`` of the summary) per step.

**Memory per rank** (``memory``): N processes (gloo) each read every training frame of a
larger generated scene (160x120, 600 frames, 34.6 MB of uint8 pixels), as NeRF training's
random rays soon do, either through :func:`pmrs.store.image_rows` (decoded on first read,
one shared file per machine) or decoded eagerly into each rank's own tensor (what every
rank held before). Per rank: private memory (``Private_*`` of ``/proc/self/smaps_rollup``)
and proportional set size (``Pss``: shared pages divided among the processes mapping them)
added by the frames, and the time to have them all.

    python benchmarks/bench_distributed.py [--quick] [--procs 1,2] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

import pmrs
from pmrs import config as cfgmod
from pmrs.nerf import checkpoint as ckpt


def make_config(base: Path, quick: bool) -> Path:
    root = base / "dataset"
    pmrs.synthetic.write_dataset(root, seed=0, width=64, height=48, train_sequences=2,
                                 test_sequences=1, frames_per_sequence=30)
    s1, s2, apr = (20, 6, 6) if quick else (120, 40, 40)
    cfg = cfgmod.load_config(preset="quick", overrides=[
        f"data.root={root}", f"run_dir={base / 'unused'}", "data.downsample=1",
        "data.max_eval_images=2", "model.field=hash", "model.pose_feature_dim=64",
        f"stage1.steps={s1}", "stage1.batch_rays=2048", f"stage1.eval_every={s1}",
        f"stage1.checkpoint_every={s1}", f"stage2.steps={s2}", "stage2.batch_poses=4",
        f"stage2.eval_every={s2}", f"stage2.checkpoint_every={s2}",
        "apr.experiment=4", f"apr.steps={apr}", "apr.batch_size=8", "apr.posemap_start=0",
        "apr.w_image=0.1", "apr.image_pairs=4", "apr.rvs_batch=2", "apr.rvs_pool=8",
        f"apr.eval_every={apr}", f"apr.checkpoint_every={apr}", "device=cpu"])
    path = base / "config.toml"
    cfgmod.save_config(cfg, path)
    return path


def launch(n: int, args: list[str], cwd: Path) -> float:
    cores = os.cpu_count() or 1
    env = {**os.environ, "OMP_NUM_THREADS": str(max(1, cores // n)), "PYTHONUNBUFFERED": "1"}
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(k, None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone",
           f"--nproc_per_node={n}", "-m", "pmrs", *args, "--no-progress"]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}")
    return time.perf_counter() - t0


def run(procs: list[int], quick: bool) -> dict:
    base = Path(tempfile.mkdtemp(prefix="pmrs-dist-"))
    config = make_config(base, quick)
    cfg = cfgmod.load_config(config)
    res: dict = {"cores": os.cpu_count(), "runs": {}, "steps": {
        "stage1": cfg.stage1.steps, "stage2": cfg.stage2.steps, "apr": cfg.apr.steps},
        "batch": {"stage1_rays": cfg.stage1.batch_rays, "stage2_poses": cfg.stage2.batch_poses,
                  "apr_images": cfg.apr.batch_size}}
    for n in procs:
        run_dir = base / f"run{n}"
        wall_n = launch(n, ["nerf", "train", "--config", str(config), "--run-dir",
                            str(run_dir)], base)
        state = ckpt.read_state(ckpt.latest_checkpoint(run_dir))
        sn = json.loads((run_dir / "summary.json").read_text())
        wall_a = launch(n, ["apr", "train", "--config", str(config), "--run-dir",
                            str(run_dir)], base)
        sa = json.loads((run_dir / "apr" / "summary.json").read_text())
        res["runs"][n] = collect(run_dir, cfg, state, sn, sa)
        res["runs"][n].update(wall_nerf_s=wall_n, wall_apr_s=wall_a)
        r = res["runs"][n]
        print(f"  {n} process(es): stage 1 {r['stage1_s_per_step'] * 1e3:.0f} ms/step, stage 2 "
              f"{r['stage2_s_per_step'] * 1e3:.0f}, APR {r['apr_s_per_step'] * 1e3:.0f}; "
              f"all-reduce {r['stage1_bytes_per_step'] / 1e6:.2f} / "
              f"{r['stage2_bytes_per_step'] / 1e6:.2f} MB (NeRF stages), "
              f"{r['apr_bytes_per_step'] / 1e6:.2f} MB (APR) per step", flush=True)
    return res


def collect(run_dir: Path, cfg, state: dict, sn: dict, sa: dict) -> dict:
    """One world size's figures from its NeRF checkpoint state and the two summaries. A
    stage's gradient all-reduce carries its trainable parameters in float32 (and one flag per
    tensor): the NeRF's measured total is split into the stages by their parameter counts."""
    s1, s2 = cfg.stage1.steps, cfg.stage2.steps
    c, p = sn["parameters"]["color"], sn["parameters"]["pose"]
    total = sn.get("reduced_bytes", 0)
    share1 = c * s1 / (c * s1 + p * s2)
    return {
        "stage1_s_per_step": state["train_s"]["1"] / s1,
        "stage2_s_per_step": state["train_s"]["2"] / s2,
        "apr_s_per_step": sa["train_s"] / cfg.apr.steps,
        "stage1_bytes_per_step": total * share1 / s1,
        "stage2_bytes_per_step": total * (1 - share1) / s2,
        "nerf_bytes_measured_over_params": total / (4 * (c * s1 + p * s2)) if total else 0.0,
        "apr_bytes_per_step": sa.get("reduced_bytes", 0) / cfg.apr.steps,
        "parameters": sn["parameters"], "psnr": sn["final"]["psnr"],
        "apr_test_t": sa["test"]["median_t_err_m"],
    }


def _smaps() -> dict[str, float]:
    """This process's ``Pss`` and private memory in MB (Linux ``/proc/self/smaps_rollup``),
    after handing freed heap back to the system (``malloc_trim``: decoding's transient float
    images would otherwise count)."""
    import ctypes

    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    kb: dict[str, int] = {}
    for line in Path("/proc/self/smaps_rollup").read_text().splitlines()[1:]:
        name, value = line.split(":", 1)
        kb[name] = int(value.split()[0])
    return {"pss_mb": kb["Pss"] / 1024,
            "private_mb": (kb["Private_Clean"] + kb["Private_Dirty"]) / 1024}


def _memory_worker(rank: int, world: int, init: str, root: str, mode: str, out: str) -> None:
    import torch.distributed as dist

    from pmrs.distributed import Context
    from pmrs.store import image_rows, to_u8

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    try:
        ctx = Context(rank=rank, world=world, local_rank=rank, backend="gloo")
        scene = pmrs.data.load_scene("synthetic", root, world_dir=Path(out))
        n = len(scene.train)
        # Warm-up (code and kernels loaded, first allocations), not counted.
        warm = scene.train.images(list(range(64)))
        pmrs.nerf.luminance_histogram(warm, 10)
        torch.cat([to_u8(warm)] * 2)
        del warm
        dist.barrier()
        before = _smaps()
        t0 = time.perf_counter()
        if mode == "eager":
            held = torch.cat([to_u8(scene.train.images(list(range(i, min(n, i + 64)))))
                              for i in range(0, n, 64)])
        else:
            rows = image_rows(scene.train, range(n), 10, ctx=ctx, name="bench")
            mine = list(range(n))[ctx.share(n)]  # the first reads spread over the ranks
            rows["image"][mine]
            dist.barrier()
            held = rows["image"].all()
            del held  # a read is a copy: what stays is the store
        dist.barrier()
        wall = time.perf_counter() - t0
        after = _smaps()
        torch.save({k: after[k] - before[k] for k in after} | {"s": wall},
                   Path(out) / f"mem-{mode}-{world}-{rank}.pt")
        dist.destroy_process_group()
    except BaseException:
        dist.destroy_process_group()
        raise


def memory(procs: list[int]) -> dict:
    import torch.multiprocessing as mp

    base = Path(tempfile.mkdtemp(prefix="pmrs-mem-"))
    root = base / "dataset"
    pmrs.synthetic.write_dataset(root, seed=0, width=160, height=120, train_sequences=4,
                                 test_sequences=1, frames_per_sequence=150)
    out: dict = {"frames": 600, "mb": 600 * 160 * 120 * 3 / 1e6, "runs": {}}
    for mode in ("eager", "store"):
        for n in procs:
            init = f"file://{base / f'rdzv-{mode}-{n}'}"
            mp.start_processes(_memory_worker, args=(n, init, str(root), mode, str(base)),
                               nprocs=n, join=True, start_method="spawn")
            ranks = [torch.load(base / f"mem-{mode}-{n}-{r}.pt") for r in range(n)]
            out["runs"][f"{mode}-{n}"] = {
                k: max(r[k] for r in ranks) for k in ("pss_mb", "private_mb", "s")}
            r = out["runs"][f"{mode}-{n}"]
            print(f"  memory, {mode}, {n} process(es): private {r['private_mb']:.1f} MB, "
                  f"Pss {r['pss_mb']:.1f} MB per rank, {r['s']:.2f} s", flush=True)
    return out


def memory_markdown(mem: dict) -> str:
    lines = [f"Memory per rank ({mem['frames']} generated frames at 160x120, "
             f"{mem['mb']:.1f} MB of uint8 pixels, every frame read by every rank; the largest "
             "rank's figure):", "",
             "| frames held as | processes | private MB per rank | Pss MB per rank | s to "
             "have them all |", "|---|---:|---:|---:|---:|"]
    for key, r in mem["runs"].items():
        mode, n = key.rsplit("-", 1)
        what = "each rank's own tensor (eager)" if mode == "eager" else \
            "`pmrs.store` (first read; shared file)"
        lines.append(f"| {what} | {n} | {r['private_mb']:.1f} | {r['pss_mb']:.1f} | "
                     f"{r['s']:.2f} |")
    return "\n".join(lines) + "\n"


def markdown(res: dict) -> str:
    runs = {int(k): v for k, v in res["runs"].items()}
    one = runs.get(1)
    lines = [f"Generated scene 64x48, 60 training frames; batches: {res['batch']['stage1_rays']} "
             f"rays (stage 1), {res['batch']['stage2_poses']} PoseMap poses (stage 2), "
             f"{res['batch']['apr_images']} images (APR, Exp. 4 with every term from step 0); "
             f"steps {res['steps']['stage1']} / {res['steps']['stage2']} / "
             f"{res['steps']['apr']}; {res['cores']} cores shared by the processes "
             "(`OMP_NUM_THREADS` = cores / processes).", "",
             "| processes | stage 1 ms/step | stage 2 ms/step | APR ms/step | speed-up "
             "(stage 1 / 2 / APR) | all-reduce per step (stage 1 / 2 / APR) |",
             "|---:|---:|---:|---:|---|---|"]
    for n, r in sorted(runs.items()):
        sp = (f"{one['stage1_s_per_step'] / r['stage1_s_per_step']:.2f}x / "
              f"{one['stage2_s_per_step'] / r['stage2_s_per_step']:.2f}x / "
              f"{one['apr_s_per_step'] / r['apr_s_per_step']:.2f}x") if one else ""
        lines.append(f"| {n} | {r['stage1_s_per_step'] * 1e3:.0f} | "
                     f"{r['stage2_s_per_step'] * 1e3:.0f} | {r['apr_s_per_step'] * 1e3:.0f} | "
                     f"{sp} | {r['stage1_bytes_per_step'] / 1e6:.2f} / "
                     f"{r['stage2_bytes_per_step'] / 1e6:.2f} / "
                     f"{r['apr_bytes_per_step'] / 1e6:.2f} MB |")
    multi = [r for n, r in runs.items() if n > 1]
    if multi:
        b_nerf = max(r["stage1_bytes_per_step"] for r in multi)
        b_apr = max(r["apr_bytes_per_step"] for r in multi)
        lines += ["", "What N devices would give (an estimate from these figures, not a "
                  "measurement): a ring all-reduce moves 2 (N - 1) / N times the buffer per "
                  "rank, so at a link bandwidth `bw` a step's communication takes about",
                  "", "| N | stage-1 step, 10 GB/s (PCIe) | stage 1, 100 GB/s (NVLink) | APR, 10 GB/s "
                  "| APR, 100 GB/s |", "|---:|---:|---:|---:|---:|"]
        for n in (2, 4, 8):
            f = 2 * (n - 1) / n
            lines.append(f"| {n} | {f * b_nerf / 10e9 * 1e3:.2f} ms | "
                         f"{f * b_nerf / 100e9 * 1e3:.3f} ms | {f * b_apr / 10e9 * 1e3:.2f} ms | "
                         f"{f * b_apr / 100e9 * 1e3:.3f} ms |")
        p = multi[0]["parameters"]
        lines += ["", "so N devices divide the per-device step time by about N while a step "
                  "takes well above these times. Every rank repeats, instead of sharing, the "
                  "optimiser step and the hash field's occupancy-grid update (every "
                  "`stage1.occupancy_every` steps). Stage 1's all-reduce is the whole colour "
                  f"field's gradient ({p['color'] / 1e6:.1f} M numbers, most of them the hash "
                  "table's, dense although a step touches few entries); stage 2's is the pose "
                  f"branch and decoder ({p['pose'] / 1e6:.2f} M)."]
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--procs", default="1,2")
    p.add_argument("--json", type=Path)
    p.add_argument("--memory-only", action="store_true",
                   help="only the memory per rank (no training runs)")
    args = p.parse_args()
    procs = [int(x) for x in args.procs.split(",")]
    res = {} if args.memory_only else run(procs, args.quick)
    res["memory"] = memory(procs)
    print((markdown(res) + "\n" if "runs" in res else "") + memory_markdown(res["memory"]))
    if args.json:
        args.json.write_text(json.dumps(res, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
