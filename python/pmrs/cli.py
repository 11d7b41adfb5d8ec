"""The ``pmrs`` command line (``pmrs ...`` or ``python -m pmrs ...``).

Commands::

    pmrs nerf train --config FILE [--preset NAME] [--set KEY=VALUE ...] [--run-dir DIR]
                    [--device DEV] [--resume] [--no-progress]
    pmrs nerf presets
    pmrs apr train --config FILE [same options as nerf train]    APRNet / PMNet (Exp. 1-4)
    pmrs apr finetune --config FILE [same options]               PMNet_ud (Exp. 5-6)
    pmrs weights import-vgg16 SRC DST     torchvision VGG-16 / VGG-16-BN (.pth, .safetensors)

``--set`` overrides any configuration value with a dotted key (``--set stage1.steps=100``);
``--resume`` continues the newest checkpoint of the run directory (its saved ``config.toml``
is used when no ``--config``/``--preset`` is given). Ctrl-C writes a checkpoint first.

The three training commands train data-parallel when started by ``torchrun`` (``torchrun
--nproc_per_node=N -m pmrs nerf train ...``; :mod:`pmrs.distributed`); rank 0 reports.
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
    _run_options(nsub.add_parser("train", help="train stage 1 (colour) and stage 2 (pose branch)"))
    nsub.add_parser("presets", help="list the configuration presets")
    apr = sub.add_parser("apr", help="APRNet / PMNet training against the trained NeRF-P")
    asub = apr.add_subparsers(dest="apr_command", required=True)
    for name, text in [("train", "train the APR (apr.experiment 1-4)"),
                       ("finetune", "PMNet_ud: fine-tune on the unlabelled split")]:
        a = asub.add_parser(name, help=text)
        _run_options(a)
        a.add_argument("--experiment", type=int,
                       help="apr.experiment (train: 1-4) or finetune.experiment (5-6)")
        if name == "train":
            a.add_argument("--train-fraction", type=float, metavar="F",
                           help="train on this share of the training images (the paper's "
                                "100/50/25 %% study: 1, 0.5, 0.25); sets apr.train_fraction")
    r = sub.add_parser("refine", help="refine the poses of a pose file against a run's NeRF-P")
    r.add_argument("checkpoint", type=Path,
                   help="an APR checkpoint of the run (<run_dir>/<run_name>/best.safetensors)")
    r.add_argument("poses", type=Path,
                   help="input: `name qw qx qy qz tx ty tz ...` lines (e.g. pm-eval --poses)")
    r.add_argument("out", type=Path, help="output pose file (adds converged and iterations)")
    r.add_argument("--nerf", type=Path, help="the NeRF-P checkpoint [default: the run's]")
    r.add_argument("--iterations", type=int, default=None, help="refinement iterations")
    r.add_argument("--method", choices=["lm", "adam"], default=None)
    r.add_argument("--jacobian", choices=["image", "differences"], default=None,
                   help="Levenberg-Marquardt's Jacobian [default: image]")
    r.add_argument("--device", default="cpu")
    w = sub.add_parser("weights", help="pretrained weights")
    wsub = w.add_subparsers(dest="weights_command", required=True)
    imp = wsub.add_parser("import-vgg16",
                          help="convert a torchvision VGG-16 or VGG-16-BN state dict")
    imp.add_argument("src", type=Path,
                     help="vgg16-*.pth / vgg16_bn-*.pth or .safetensors (torchvision names)")
    imp.add_argument("dst", type=Path, help="output .safetensors (pmrs checkpoint format)")
    return p


def _run_options(t: argparse.ArgumentParser) -> None:
    t.add_argument("--config", type=Path, help="a TOML configuration file")
    t.add_argument("--preset", help="start from a preset (see `pmrs nerf presets`)")
    t.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a value, e.g. apr.steps=100 (repeatable)")
    t.add_argument("--run-dir", help="run directory (overrides run_dir)")
    t.add_argument("--device", help='"auto", "cpu", "cuda" or "cuda:N" (overrides device)')
    t.add_argument("--resume", action="store_true",
                   help="continue from the newest checkpoint of the run")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.add_argument("--stop-after", type=int, metavar="N",
                   help="stop after N steps in all as if interrupted (a checkpoint is written; "
                        "continue with --resume)")


def _load_cfg(args: argparse.Namespace):
    from . import config as cfgmod

    overrides = list(args.overrides)
    if args.run_dir:
        overrides.append(f"run_dir={args.run_dir}")
    if args.device:
        overrides.append(f"device={args.device}")
    path = args.config
    if path is None and args.preset is None:
        run_dir = args.run_dir or cfgmod.default_config().run_dir
        saved = Path(run_dir) / "config.toml"
        if saved.is_file():
            path = saved  # the run's own configuration
    return cfgmod.load_config(path, preset=args.preset, overrides=overrides)


def _print(*args: object) -> None:
    """``print`` on the process that reports (rank 0 of a torchrun launch)."""
    from .distributed import is_main_process

    if is_main_process():
        print(*args)


def _stopped(step: int, stop_after: int | None) -> int:
    """Report a stop: 0 for the one ``--stop-after`` asked for, 130 for Ctrl-C."""
    if stop_after is not None and step >= stop_after:
        _print(f"stopped after step {step} (--stop-after); continue with --resume")
        return 0
    _print(f"interrupted at step {step}; resume with --resume")
    return 130


def _print_apr(summary: dict, stop_after: int | None = None) -> int:
    summary.pop("model", None)
    _print(f"run: {summary['run_dir']}  device: {summary['device']}  "
           f"train {summary['train_images']} / val {summary['val_images']} / test "
           f"{summary['test_images']} / unlabelled {summary['unlabelled_images']} images")
    _print(f"time: {summary['train_s']:.1f} s training ({summary['steps']} steps)")
    if summary["interrupted"]:
        return _stopped(summary["step"], stop_after)
    t = summary.get("test") or {}
    b = summary["mean_pose_baseline"]
    _print(f"test (best validation model): median {t.get('median_t_err_m', float('nan')):.3f} m, "
           f"{t.get('median_r_err_deg', float('nan')):.2f} deg  |  mean training pose: "
           f"{b['median_t_err_m']:.3f} m, {b['median_r_err_deg']:.2f} deg")
    return 0


def _nerf_train(args: argparse.Namespace) -> int:
    from .nerf.train import train

    cfg = _load_cfg(args)
    summary = train(cfg, resume=args.resume, progress=not args.no_progress,
                    stop_after=args.stop_after)
    summary.pop("model", None)
    final = summary.get("final") or {}
    _print(f"run: {summary['run_dir']}  device: {summary['device']}  "
           f"resolution: {summary['resolution'][0]}x{summary['resolution'][1]}")
    t = summary["times"]
    _print(f"time: stage 1 {t['stage1_s']:.1f} s, stage 2 {t['stage2_s']:.1f} s")
    if summary["interrupted"]:
        return _stopped(summary["global_step"], args.stop_after)
    if "psnr" in final:
        _print(f"held-out PSNR: {final['psnr']:.2f} dB over {summary['eval_images']} views")
    if "median_t_err_m" in final:
        _print(f"pose decoder on held-out PoseMaps: median {final['median_t_err_m']:.3f} m, "
              f"{final['median_r_err_deg']:.2f} deg")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "nerf" and args.nerf_command == "train":
            return _nerf_train(args)
        if args.command == "apr":
            from .apr.train import finetune_apr, train_apr

            fn = train_apr if args.apr_command == "train" else finetune_apr
            section = "apr" if args.apr_command == "train" else "finetune"
            if args.experiment is not None:
                args.overrides.append(f"{section}.experiment={args.experiment}")
            if getattr(args, "train_fraction", None) is not None:
                args.overrides.append(f"apr.train_fraction={args.train_fraction}")
            return _print_apr(fn(_load_cfg(args), resume=args.resume,
                                 progress=not args.no_progress, stop_after=args.stop_after),
                              args.stop_after)
        if args.command == "refine":
            from .refine import RefineOptions, refine_pose_file

            changes = {k: v for k, v in (("iterations", args.iterations),
                                         ("method", args.method),
                                         ("jacobian", args.jacobian)) if v is not None}
            r = refine_pose_file(args.checkpoint, args.poses, args.out, nerf=args.nerf,
                                 options=RefineOptions(**changes), device=args.device)
            print(f"refined {r['frames']} poses ({r['converged']} converged) in {r['s']:.1f} s "
                  f"-> {args.out}")
            return 0
        if args.command == "weights":
            from .pretrained import import_vgg16

            report = import_vgg16(args.src, args.dst)
            print(f"wrote {report['tensors']} tensors ({report['parameters']} parameters) to "
                  f"{args.dst}; dropped {report['dropped']} classifier tensors")
            return 0
        if args.command == "nerf" and args.nerf_command == "presets":
            from . import config as cfgmod

            for name in cfgmod.preset_names():
                print(f"{name}: {json.dumps(cfgmod.PRESETS[name], sort_keys=True)}")
            return 0
    except PmError as e:
        print(f"pmrs: error: {e}", file=sys.stderr)
        return 2
    return 2
