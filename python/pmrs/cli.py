"""The ``pmrs`` command line (``pmrs ...`` or ``python -m pmrs ...``).

Commands::

    pmrs nerf train --config FILE [--preset NAME] [--set KEY=VALUE ...] [--run-dir DIR]
                    [--device DEV] [--resume] [--no-progress]
    pmrs nerf presets

``--set`` overrides any configuration value with a dotted key (``--set stage1.steps=100``);
``--resume`` continues the newest checkpoint of the run directory (its saved ``config.toml``
is used when no ``--config``/``--preset`` is given). Ctrl-C writes a checkpoint first.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .errors import PmError


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pmrs", description="pmrs: PoseMap camera localization")
    sub = p.add_subparsers(dest="command", required=True)
    nerf = sub.add_parser("nerf", help="NeRF-H / NeRF-P training")
    nsub = nerf.add_subparsers(dest="nerf_command", required=True)
    t = nsub.add_parser("train", help="train stage 1 (colour) and stage 2 (pose branch)")
    t.add_argument("--config", type=Path, help="a TOML configuration file")
    t.add_argument("--preset", help="start from a preset (see `pmrs nerf presets`)")
    t.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a value, e.g. stage1.steps=100 (repeatable)")
    t.add_argument("--run-dir", help="run directory (overrides run_dir)")
    t.add_argument("--device", help='"auto", "cpu", "cuda" or "cuda:N" (overrides device)')
    t.add_argument("--resume", action="store_true",
                   help="continue from the newest checkpoint in the run directory")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    nsub.add_parser("presets", help="list the configuration presets")
    return p


def _nerf_train(args: argparse.Namespace) -> int:
    from .nerf import config as cfgmod
    from .nerf.train import train

    overrides = list(args.overrides)
    if args.run_dir:
        overrides.append(f"run_dir={args.run_dir}")
    if args.device:
        overrides.append(f"device={args.device}")
    path = args.config
    if path is None and args.preset is None and args.resume:
        # Resume with the run's own configuration.
        run_dir = args.run_dir or cfgmod.default_config().run_dir
        path = Path(run_dir) / "config.toml"
    cfg = cfgmod.load_config(path, preset=args.preset, overrides=overrides)
    summary = train(cfg, resume=args.resume, progress=not args.no_progress)
    summary.pop("model", None)
    final = summary.get("final") or {}
    print(f"run: {summary['run_dir']}  device: {summary['device']}  "
          f"resolution: {summary['resolution'][0]}x{summary['resolution'][1]}")
    t = summary["times"]
    print(f"time: stage 1 {t['stage1_s']:.1f} s, stage 2 {t['stage2_s']:.1f} s")
    if summary["interrupted"]:
        print(f"interrupted at step {summary['global_step']}; resume with --resume")
        return 130
    if "psnr" in final:
        print(f"held-out PSNR: {final['psnr']:.2f} dB over {summary['eval_images']} views")
    if "median_t_err_m" in final:
        print(f"pose decoder on held-out PoseMaps: median {final['median_t_err_m']:.3f} m, "
              f"{final['median_r_err_deg']:.2f} deg")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "nerf" and args.nerf_command == "train":
            return _nerf_train(args)
        if args.command == "nerf" and args.nerf_command == "presets":
            from .nerf import config as cfgmod

            for name in cfgmod.preset_names():
                print(f"{name}: {json.dumps(cfgmod.PRESETS[name], sort_keys=True)}")
            return 0
    except PmError as e:
        print(f"pmrs: error: {e}", file=sys.stderr)
        return 2
    return 2
