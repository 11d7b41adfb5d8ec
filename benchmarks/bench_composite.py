"""Compositing throughput: pmrs backends against plain PyTorch, measured in one run.

Prints, for each (rays, samples, channels), the time per call and samples/s of
  * naive   : PyTorch reduction `(weights[..., None] * values).sum(1)` (weights given)
  * einsum  : PyTorch reduction `torch.einsum('rn,rnc->rc', weights, values)` (weights given)
  * torch-full: the whole composite in plain PyTorch (alpha, cumprod, weights, einsum)
  * pmrs-torch: pmrs.composite(backend="torch") (tch ops)
  * pmrs-fused: pmrs.composite(backend="fused") (Rust kernel)
  * pmrs-auto : pmrs.composite() (the default backend="auto"; the forward rows run under
                torch.no_grad(), as renders do, the fwd+bwd rows with gradients)
forward and forward+backward (the variants of a row take turns, ROUNDS each in a random order
per turn, and the median turn counts: the machine's speed drifts), plus ratios against einsum
and against torch-full, auto against the faster of the two pmrs backends, and the machine's
copy bandwidth (the DRAM roof) measured in the same run.

    python benchmarks/bench_composite.py [--quick] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform

import torch

import pmrs

from timing import timeit, timeit_interleaved

# The PoseMap's 256 channels at two ray counts, the narrower widths between colour and it
# (where the fused kernel's forward + backward stops leading: ``FUSED_MAX_AUTO_CHANNELS``),
# and colour at two ray counts.
CASES = [(390, 128, 256), (1590, 128, 256), (390, 128, 64), (390, 128, 128), (4096, 64, 3),
         (65536, 64, 3)]
# Turns per variant (the median counts; a fresh random order each turn).
ROUNDS = 9


def copy_bandwidth(min_time: float) -> float:
    """Bytes/s of a large tensor copy (read + write), the practical DRAM roof."""
    x = torch.empty(64 * 2**20)  # 256 MiB
    y = torch.empty_like(x)
    secs = timeit(lambda: y.copy_(x), min_time)
    return 2 * x.numel() * 4 / secs


def full_torch(sigma, deltas, values):
    alpha = 1.0 - torch.exp(-sigma * deltas)
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha[:, :-1]], 1), 1)
    w = trans * alpha
    return torch.einsum("rn,rnc->rc", w, values), w


def _no_grad(fn, *args):
    with torch.no_grad():
        return fn(*args)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    min_time = 0.3 if args.quick else 1.0
    torch.manual_seed(0)
    bw = copy_bandwidth(min_time)
    print(f"pmrs {pmrs.__version__}, torch {torch.__version__}, threads {torch.get_num_threads()}, "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus")
    print(f"copy bandwidth (DRAM roof): {bw / 1e9:.1f} GB/s")
    rows = []
    for r, n, c in CASES:
        sigma = torch.rand(r, n) * 2
        deltas = torch.full((r, n), 0.05)
        values = torch.randn(r, n, c)
        w = full_torch(sigma, deltas, values)[1]
        samples = r * n
        bytes_fwd = samples * (4 * c + 16)  # sigma, deltas, values read; weights, T written
        fwd = {
            "naive": lambda: (w[..., None] * values).sum(1),
            "einsum": lambda: torch.einsum("rn,rnc->rc", w, values),
            "torch-full": lambda: full_torch(sigma, deltas, values),
            "pmrs-torch": lambda: pmrs.composite(sigma, deltas, values, backend="torch"),
            "pmrs-fused": lambda: pmrs.composite(sigma, deltas, values, backend="fused"),
            "pmrs-auto": lambda: _no_grad(pmrs.composite, sigma, deltas, values),
        }
        t_fwd = timeit_interleaved(fwd, 2 * min_time, ROUNDS)

        s_g, v_g = sigma.clone().requires_grad_(), values.clone().requires_grad_()
        gout = torch.randn(r, c)

        def fb(kind):
            def run():
                s_g.grad = None
                v_g.grad = None
                if kind == "torch-full":
                    out = full_torch(s_g, deltas, v_g)[0]
                else:
                    out = pmrs.composite(s_g, deltas, v_g, backend=kind.split("-")[1]).values
                out.backward(gout)
            return run

        t_fb = timeit_interleaved({k: fb(k) for k in ("torch-full", "pmrs-torch", "pmrs-fused",
                                                      "pmrs-auto")}, 2 * min_time, ROUNDS)
        # Backward alone of the fused kernel: forward+backward minus forward.
        t_bwd_fused = t_fb["pmrs-fused"] - t_fwd["pmrs-fused"]
        row = {
            "rays": r, "samples": n, "channels": c,
            "fwd_s": t_fwd, "fwd_bwd_s": t_fb,
            "fused_fwd_Msps": samples / t_fwd["pmrs-fused"] / 1e6,
            "fused_fwd_GBps": bytes_fwd / t_fwd["pmrs-fused"] / 1e9,
            "roof_fraction": bytes_fwd / t_fwd["pmrs-fused"] / bw,
            "fused_vs_einsum_fwd": t_fwd["einsum"] / t_fwd["pmrs-fused"],
            "fused_vs_full_fwd": t_fwd["torch-full"] / t_fwd["pmrs-fused"],
            "fused_vs_full_fwd_bwd": t_fb["torch-full"] / t_fb["pmrs-fused"],
            "fused_bwd_over_fwd": t_bwd_fused / t_fwd["pmrs-fused"],
            "auto_vs_best_fwd": min(t_fwd["pmrs-torch"], t_fwd["pmrs-fused"]) / t_fwd["pmrs-auto"],
            "auto_vs_best_fwd_bwd": min(t_fb["pmrs-torch"], t_fb["pmrs-fused"])
            / t_fb["pmrs-auto"],
        }
        rows.append(row)
        print(f"\n(R, N, C) = ({r}, {n}, {c}): {samples / 1e6:.2f} M samples, "
              f"{bytes_fwd / 1e6:.1f} MB moved by a forward")
        print(f"  {'forward':12} " + "  ".join(
            f"{k} {t * 1e3:7.2f} ms ({samples / t / 1e6:6.1f} M/s)" for k, t in t_fwd.items()))
        print(f"  {'fwd+bwd':12} " + "  ".join(f"{k} {t * 1e3:7.2f} ms" for k, t in t_fb.items()))
        print(f"  fused forward: {row['fused_fwd_GBps']:.1f} GB/s = {row['roof_fraction'] * 100:.0f}% of"
              f" the copy roof; x{row['fused_vs_einsum_fwd']:.2f} vs einsum reduction,"
              f" x{row['fused_vs_full_fwd']:.2f} vs full PyTorch composite")
        print(f"  fused fwd+bwd: x{row['fused_vs_full_fwd_bwd']:.2f} vs PyTorch autograd (einsum form);"
              f" backward/forward = {row['fused_bwd_over_fwd']:.2f}")
        print(f"  auto: x{row['auto_vs_best_fwd']:.2f} (forward) / x{row['auto_vs_best_fwd_bwd']:.2f}"
              " (fwd+bwd) vs the faster pmrs backend")

    k = pmrs.camera.Intrinsics.from_fov_x(854, 480, 1.0)
    c2w = torch.eye(4)[:3].expand(8, 3, 4).contiguous()
    t_rays = timeit(lambda: pmrs.camera.image_rays(c2w, k), min_time)
    ray_rate = 8 * 480 * 854 / t_rays
    print(f"\nray generation (8 images 480x854): {ray_rate / 1e6:.1f} M rays/s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"copy_GBps": bw / 1e9, "rows": rows, "rays_per_s": ray_rate,
                       "threads": torch.get_num_threads()}, f, indent=1)


if __name__ == "__main__":
    main()
