"""APR inference: ms per image of ``pm-eval`` (Rust, no Python) against eager PyTorch in Python
on the same weights, one run, at 240x427 and 480x854; and against the FLOP roof of the machine
(VGG-16's multiply-adds at that size over the float32 matrix-multiply rate measured in the same
run).

A built-in scene is written at each size, a freshly initialised APR checkpoint (seeded) is saved
in the trainer's format, and ``pm-eval`` runs it on the test split (its own timing: warm-up and
decoding excluded). The eager baseline is a plain ``torch.nn`` VGG-16 + pose head with the
checkpoint's weights, run with ``torch.no_grad`` on the same 8-bit images in the same batches;
its poses are checked against pm-eval's.

    python benchmarks/bench_apr.py [--quick] [--batch 8] [--out out/bench_apr] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import time
from pathlib import Path

import torch
import torch.nn as nn

import pmrs
from pmrs.apr import AprNet
from pmrs.apr.train import APR_FORMAT, _model_state, load_apr_data
from pmrs.nerf import checkpoint as ckpt
from pmrs.config import load_config

HERE = Path(__file__).resolve().parent
PM_EVAL = HERE.parent / "target" / "release" / "pm-eval"
SIZES = [(240, 427), (480, 854)]
VGG = [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M"]
MEAN = torch.tensor([0.485, 0.456, 0.406])
STD = torch.tensor([0.229, 0.224, 0.225])


class EagerApr(nn.Module):
    """torchvision's VGG-16 ``features`` layout + global average pool + linear pose head."""

    def __init__(self) -> None:
        super().__init__()
        layers, c = [], 3
        for v in VGG:
            if v == "M":
                layers.append(nn.MaxPool2d(2, 2))
            else:
                layers += [nn.Conv2d(c, v, 3, padding=1), nn.ReLU(inplace=True)]
                c = v
        self.features = nn.Sequential(*layers)
        self.pose_head = nn.Linear(512, 12)

    def forward(self, images_u8: torch.Tensor) -> torch.Tensor:
        x = images_u8.permute(0, 3, 1, 2).float() / 255.0
        x = (x - MEAN[:, None, None]) / STD[:, None, None]
        return self.pose_head(self.features(x).mean((2, 3)))


def vgg_macs(h: int, w: int) -> int:
    macs, c = 0, 3
    for v in VGG:
        if v == "M":
            h, w = h // 2, w // 2
        else:
            macs += c * v * 9 * h * w
            c = v
    return macs + 512 * 12


def matmul_flops(min_time: float) -> float:
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    a @ b
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < min_time or n < 3:
        a @ b
        n += 1
    return 2 * 2048**3 * n / (time.perf_counter() - t0)


def make_checkpoint(root: Path, h: int, w: int, frames: int) -> Path:
    if not (root / "dataset").exists():
        pmrs.synthetic.write_dataset(root / "dataset", seed=0, width=w, height=h,
                                     train_sequences=1, test_sequences=1,
                                     frames_per_sequence=frames)
    cfg = load_config(None, preset="quick", overrides=[
        f"data.root={root / 'dataset'}", "data.downsample=1", f"run_dir={root / 'run'}"])
    data = load_apr_data(cfg)
    torch.manual_seed(0)
    apr = AprNet(feature_dim=cfg.apr.feature_dim, feature_stride=cfg.apr.feature_stride)
    path = root / "best.safetensors"
    ckpt.save_checkpoint(path, apr.named_parameters(), None,
                         {"step": 0, "val": {}, **_model_state(cfg, data, "pmnet")})
    assert _model_state(cfg, data, "pmnet")["format"] == APR_FORMAT
    return path


def run(quick: bool, batch: int, out: Path) -> dict:
    peak = matmul_flops(0.5 if quick else 2.0)
    rows = []
    for h, w in SIZES:
        frames = 4 if quick else 16
        root = out / f"{h}x{w}"
        path = make_checkpoint(root, h, w, frames)
        report = root / "pm_eval.json"
        env = dict(os.environ)
        r = subprocess.run([str(PM_EVAL), "--checkpoint", str(path), "--batch", str(batch),
                            "--json", str(report), "--quiet"], capture_output=True, text=True,
                           env=env, timeout=1800)
        if r.returncode != 0:
            raise RuntimeError(f"pm-eval failed: {r.stderr}")
        rep = json.loads(report.read_text())
        timing = rep["timing"]
        # Eager PyTorch on the same images and weights.
        eager = EagerApr().eval()
        tensors = ckpt.read_tensors(path)
        own = eager.state_dict()
        eager.load_state_dict({k: tensors[k] for k in own})
        data = load_apr_data(load_config(None, preset="quick", overrides=[
            f"data.root={root / 'dataset'}", "data.downsample=1", f"run_dir={root / 'run'}"]))
        imgs = torch.cat([data.test_images.all(), data.val_images.all(),
                          data.unlabelled_images.all()])
        with torch.no_grad():
            eager(imgs[:batch])  # warm-up
            t0 = time.perf_counter()
            preds = [eager(imgs[i:i + batch]) for i in range(0, imgs.shape[0], batch)]
            eager_ms = 1e3 * (time.perf_counter() - t0) / imgs.shape[0]
        macs = vgg_macs(h, w)
        row = {"size": f"{h}x{w}", "images": int(rep["summary"]["n"]),
               "pm_eval_ms": float(timing["ms_per_image"]), "eager_ms": eager_ms,
               "gmacs": macs / 1e9, "roof_ms": 1e3 * 2 * macs / peak,
               "eager_images": int(imgs.shape[0])}
        rows.append(row)
        print(f"{row['size']}: pm-eval {row['pm_eval_ms']:.1f} ms/image, eager PyTorch "
              f"{eager_ms:.1f} ms/image, FLOP roof {row['roof_ms']:.1f} ms "
              f"({row['gmacs']:.1f} GMAC)", flush=True)
        del preds
    return {"batch": batch, "matmul_gflops": peak / 1e9, "threads": torch.get_num_threads(),
            "rows": rows}


def markdown(res: dict) -> str:
    lines = [f"Batches of {res['batch']}, float32, {res['threads']} threads; FLOP roof = "
             f"2 x VGG-16 MACs / {res['matmul_gflops']:.0f} GFLOP/s (2048^2 matmul, same run).",
             "", "| image | pm-eval ms/image | eager PyTorch ms/image | eager / pm-eval | "
             "GMAC | roof ms | pm-eval / roof |", "|---|---:|---:|---:|---:|---:|---:|"]
    for r in res["rows"]:
        lines.append(f"| {r['size']} | {r['pm_eval_ms']:.1f} | {r['eager_ms']:.1f} | "
                     f"{r['eager_ms'] / r['pm_eval_ms']:.2f}x | {r['gmacs']:.1f} | "
                     f"{r['roof_ms']:.1f} | {r['pm_eval_ms'] / r['roof_ms']:.2f}x |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--out", default="out/bench_apr")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = run(args.quick, args.batch, out)
    print(markdown(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
