"""``make demo``: the main job on the built-in default scene.

The full pipeline (built-in scene -> NeRF-H -> NeRF-P -> PMNet -> PMNet_ud -> pm-eval) does
not exist yet. Until it does, this demo runs the largest real piece that exists: volumetric
compositing of colour and PoseMap features through the Rust core (``pmrs.composite``), checked
against a plain PyTorch implementation, with gradients, and timed.
"""

from __future__ import annotations

import time

import torch

import pmrs


def _reference(sigma: torch.Tensor, deltas: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    alpha = 1.0 - torch.exp(-sigma * deltas)
    trans = torch.cumprod(
        torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha[:, :-1]], dim=1), dim=1
    )
    return torch.einsum("rn,rnc->rc", trans * alpha, values)


def _time(fn, repeats: int = 5) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats


def main() -> None:
    print(f"pmrs {pmrs.__version__} (torch {torch.__version__}, {torch.get_num_threads()} threads)")
    print("The full PoseMap pipeline is not built yet; this demo runs the largest real piece")
    print("that exists: volumetric compositing in the Rust core (pm-render via pmrs.composite).")
    print()
    gen = torch.Generator().manual_seed(0)
    cases = [
        ("PoseMap 240x427 (15x26 grid)", 390, 128, 256),
        ("PoseMap 480x854 (30x53 grid)", 1590, 128, 256),
        ("RGB batch", 4096, 64, 3),
    ]
    header = f"{'case':32} {'rays':>6} {'N':>4} {'C':>4} {'max |diff|':>11} {'ms/call':>8} {'Msamples/s':>11}"
    print(header)
    print("-" * len(header))
    for name, r, n, c in cases:
        sigma = torch.rand(r, n, generator=gen) * 4.0
        deltas = torch.full((r, n), 6.0 / n)
        values = torch.randn(r, n, c, generator=gen)
        out = pmrs.composite(sigma, deltas, values)
        diff = (out.values - _reference(sigma, deltas, values)).abs().max().item()
        secs = _time(lambda: pmrs.composite(sigma, deltas, values))
        print(f"{name:32} {r:6d} {n:4d} {c:4d} {diff:11.2e} {secs * 1e3:8.2f} {r * n / secs / 1e6:11.1f}")

    # Gradients flow from the composited PoseMap back through the Rust code.
    feats = torch.randn(390, 128, 256, requires_grad=True)
    sigma = torch.rand(390, 128, requires_grad=True)
    deltas = torch.full((390, 128), 0.05)
    pmrs.composite(sigma, deltas, feats).values.square().mean().backward()
    print()
    print(
        "autograd through pmrs.composite: |d/d sigma| = "
        f"{sigma.grad.norm():.4f}, |d/d features| = {feats.grad.norm():.4f}"
    )
    print("demo finished: compositing only (pipeline pending).")


if __name__ == "__main__":
    main()
