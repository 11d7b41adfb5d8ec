"""``make bench``: every benchmark in one run, written into BENCHMARKS.md.

Sections, in this order (each run as its own script, in this process's environment):

  fields     NeRF training: MLP vs hash field, time to PSNR  (bench_fields.py, with PMNet)
  accuracy   Exp. 1-6, retrieval, on lego and fox           (bench_accuracy.py)
  refine     test-time refinement from Exp. 4 and retrieval  (bench_refine.py; after accuracy)
  backbones  APR backbones from scratch: val error vs time  (bench_backbones.py)
  aprstep    APR step time, fused encoding Jacobian vs tch   (bench_apr_step.py; after accuracy)
  distributed  2 processes against 1 (torchrun, gloo)      (bench_distributed.py)
  render     full PoseMap rendering, 240x427 and 480x854     (bench_render.py)
  apr        APR inference: pm-eval vs eager PyTorch vs roof (bench_apr.py)
  composite  compositing throughput against plain PyTorch   (bench_composite.py)
  criterion  the criterion benches of pm-render    (cargo bench -p pm-render --bench composite)

Each section's results replace the block between ``<!-- bench:NAME -->`` and
``<!-- /bench:NAME -->`` in BENCHMARKS.md (appended when missing), headed by the machine, the
command, the date and the section's wall time; the rest of the file is left alone.

    python benchmarks/run_all.py [--quick] [--only composite,render,...] [--file BENCHMARKS.md]

Budgets: the full run took 59 minutes on 2 cores (2026-12-12 09:02, a fast stretch of the
machine); on a slow stretch its *fields* section alone took 77 minutes (11:45 the same day).
Since issue 14 the *accuracy* section runs the whole ablation with 3 seeds (on a Zen 3
machine, 2026-12-24: 35-41 minutes for both scenes, two runs at a time) and *backbones* was
added: about 2.5 hours in all, not yet timed whole.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
TITLES = {
    "fields": "NeRF training: MLP field against hash field (time to PSNR), PMNet from each",
    "accuracy": "Localisation accuracy on real data (lego, fox): Exp. 1-6 against retrieval",
    "refine": "Test-time pose refinement against NeRF-P (lego, fox): from the APR and retrieval",
    "backbones": "APR backbones trained from scratch: validation error against training time",
    "aprstep": "APR training step: fused encoding Jacobian against libtorch's autograd",
    "distributed": "Data-parallel training on torch.distributed: 2 processes against 1",
    "render": "Full PoseMap rendering against plain PyTorch",
    "apr": "APR inference: pm-eval against eager PyTorch and the FLOP roof",
    "composite": "Compositing throughput (pm-render) against plain PyTorch",
    "criterion": "Compositing and rays in Rust (criterion, pm-render)",
}


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import torch

    return (f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__} "
            f"({torch.get_num_threads()} threads), Python {platform.python_version()}")


def run_section(name: str, quick: bool, tmp: Path) -> tuple[str, str]:
    """(command, markdown body) of one section."""
    q = ["--quick"] if quick else []
    js = tmp / f"{name}.json"
    if name == "composite":
        cmd = ["benchmarks/bench_composite.py", *q, "--json", str(js)]
    elif name == "render":
        cmd = ["benchmarks/bench_render.py", *q, "--json", str(js)]
    elif name == "apr":
        cmd = ["benchmarks/bench_apr.py", *q, "--json", str(js)]
    elif name == "fields":
        cmd = ["benchmarks/bench_fields.py", *q, "--scenes", "builtin,lego", "--pmnet",
               "--json", str(js)]
    elif name == "criterion":
        times = ["--warm-up-time", "0.5", "--measurement-time", "1"] if quick else \
            ["--warm-up-time", "1", "--measurement-time", "3"]
        # --bench: only the criterion target (the library's libtest harness would reject
        # criterion's options).
        cmd = ["cargo", "bench", "--locked", "-p", "pm-render", "--bench", "composite", "--",
               *times]
        r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{r.stderr[-3000:]}")
        return " ".join(cmd), criterion_table(r.stdout)
    elif name == "backbones":
        cmd = ["benchmarks/bench_backbones.py", *q, "--json", str(js)]
    elif name == "refine":
        cmd = ["benchmarks/bench_refine.py", *q, "--json", str(js)]
    elif name == "aprstep":
        cmd = ["benchmarks/bench_apr_step.py", *q, "--json", str(js)]
    elif name == "distributed":
        cmd = ["benchmarks/bench_distributed.py", *q, "--json", str(js)]
    else:
        cmd = ["benchmarks/bench_accuracy.py", *q, "--json", str(js)]
    r = subprocess.run([sys.executable, *cmd], cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
    sys.path.insert(0, str(HERE))
    if name == "composite":
        body = "```text\n" + r.stdout.strip() + "\n```\n"
    elif name == "render":
        import bench_render

        body = bench_render.markdown(json.loads(js.read_text()))
    elif name == "apr":
        import bench_apr

        body = bench_apr.markdown(json.loads(js.read_text()))
    elif name == "fields":
        import bench_fields

        body = bench_fields.markdown(json.loads(js.read_text()))
    elif name == "backbones":
        import bench_backbones

        body = bench_backbones.markdown(json.loads(js.read_text()))
    elif name == "refine":
        import bench_refine

        body = bench_refine.markdown(json.loads(js.read_text()))
    elif name == "aprstep":
        import bench_apr_step

        body = bench_apr_step.markdown(json.loads(js.read_text()))
    elif name == "distributed":
        import bench_distributed

        res = json.loads(js.read_text())
        body = bench_distributed.markdown(res) + (
            "\n" + bench_distributed.memory_markdown(res["memory"]) if "memory" in res else "")
    else:
        import bench_accuracy

        body = bench_accuracy.markdown(json.loads(js.read_text()))
    return "python " + " ".join(c for c in cmd if not c.endswith(".json") and c != "--json"), body


def criterion_table(stdout: str) -> str:
    """Median time and throughput of each benchmark in criterion's text output."""
    rows, name = [], None
    for line in stdout.splitlines():
        m = re.match(r"^(\S+/\S+)\s+time:\s+\[\S+ \S+ (\S+ \S+) \S+ \S+\]", line)
        if m:
            name = m.group(1)
            rows.append([name, m.group(2), ""])
            continue
        m = re.match(r"^(\S+/\S+)\s*$", line)
        if m:
            name = m.group(1)
            continue
        m = re.match(r"^\s+time:\s+\[\S+ \S+ (\S+ \S+) \S+ \S+\]", line)
        if m and name:
            rows.append([name, m.group(1), ""])
            continue
        m = re.match(r"^\s+thrpt:\s+\[\S+ \S+ (\S+ \S+) \S+ \S+\]", line)
        if m and rows:
            rows[-1][2] = m.group(1)
    lines = ["Median time and throughput (samples = rays x samples per ray) of "
             "`crates/pm-render/benches/composite.rs`: `naive_reduce` / `einsum_reduce` are the "
             "PyTorch reductions through tch with the weights given, `tch` the libtorch backend, "
             "`fused` the Rust kernel.", "", "| benchmark | median time | median throughput |",
             "|---|---:|---:|"]
    lines += [f"| `{n}` | {t} | {th} |" for n, t, th in rows]
    return "\n".join(lines) + "\n"


def replace_block(text: str, name: str, block: str) -> str:
    start, end = f"<!-- bench:{name} -->", f"<!-- /bench:{name} -->"
    new = f"{start}\n{block.rstrip()}\n{end}"
    pat = re.compile(re.escape(start) + r".*?" + re.escape(end), re.S)
    if pat.search(text):
        return pat.sub(lambda _: new, text)
    return text.rstrip() + "\n\n" + new + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="short budgets (under 15 minutes)")
    ap.add_argument("--only", default=",".join(TITLES))
    ap.add_argument("--file", default=str(ROOT / "BENCHMARKS.md"))
    args = ap.parse_args()
    names = [n for n in args.only.split(",") if n]
    for n in names:
        if n not in TITLES:
            raise SystemExit(f"run_all: unknown section {n!r}; expected some of {', '.join(TITLES)}")
    path = Path(args.file)
    where = machine()
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for n in names:
            print(f"== {n} ==", flush=True)
            t0 = time.perf_counter()
            cmd, body = run_section(n, args.quick, Path(tmp))
            wall = time.perf_counter() - t0
            block = (f"## {TITLES[n]}{' (quick)' if args.quick else ''}\n\n"
                     f"- **Machine**: {where}\n- **Command**: `{cmd}` (via `make bench"
                     f"{' BENCH_ARGS=--quick' if args.quick else ''}`)\n"
                     f"- **Date**: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; "
                     f"section wall time {wall / 60:.1f} min\n\n{body}")
            text = path.read_text(encoding="utf-8") if path.exists() else "# Benchmarks\n"
            path.write_text(replace_block(text, n, block), encoding="utf-8")
            print(body, flush=True)
    print(f"run_all: {len(names)} section(s) in {(time.perf_counter() - t_all) / 60:.1f} min, "
          f"written to {path}")


if __name__ == "__main__":
    main()
