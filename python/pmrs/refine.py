"""Test-time pose refinement against a trained NeRF-P (``pm-apr``'s ``refine``): from an
initial guess (the APR's prediction, retrieval, a pose file from another tool) to the pose
whose render matches the query image.

Each pose is updated by a **right** increment in the frame of the initial camera::

    c2w = c2w_0 @ exp([rho, omega]^)       rho: NeRF-world units, omega: axis-angle (rad),
                                           both in the initial camera's (OpenGL) axes

chosen to minimise a robust photometric loss (Huber by default) between the NeRF's render and
the image. The default optimiser is Levenberg-Marquardt on the robustly weighted residuals.
Its 6-column Jacobian comes by default from the images (``jacobian="image"``, as direct image
alignment takes it: each pixel's flow under the increment, from the render's depth, times the
image gradient; one render per image and iteration) or from forward differences of renders
without gradients (``jacobian="differences"``: the NeRF's own derivative, 8 renders per
iteration); ``method="adam"`` uses Adam with autograd gradients through the renderer
instead. Coarse to fine: ``levels`` pyramid levels at 2^k times lower
resolution (whole level images, area-downsampled and Gaussian-blurred on both sides, for a
basin as wide as an APR's errors; ``coarse_fraction`` of the iterations), then ``pixels``
random pixels per image at full resolution (every pixel of a small image; one fixed set, or
fresh each iteration with ``resample``) for precision, where most iterations go. Images of
a batch are refined together; each stops once its updates stay below ``tol_t`` /
``tol_r_deg`` (or its steps are rejected) for ``patience`` iterations (``converged``) or
at the budget. Deterministic for a seed. The optional feature term (``feature_weight`` with
an ``apr``) adds ``1 - cos`` of the APR's DFNet features of image and render at the coarse
levels.

What bounds the result is the NeRF: refinement finds the NeRF's photometric optimum, which on
a small or imperfect NeRF need not be the true pose (BENCHMARKS.md, *refinement*, measures
how often the refined pose scores better than the truth).

Example::

    out = pmrs.refine.refine(nerf, images, intrinsics, c2w_init, settings, iterations=30)
    out.c2w, out.converged, out.losses    # [B, 3|4, 4], [B] bool, [B, iterations]

Poses and images are in the NeRF's world (as the APR predicts them); use
:func:`pmrs.localize.Localizer` to refine poses in a dataset's own frame.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import torch

from ._core import refine_defaults as _refine_defaults
from ._core import refine_poses as _refine_poses
from .camera import Intrinsics
from .run import write_atomic
from .errors import ArgumentTypeError, CheckpointError, PmError, PmFileNotFoundError

__all__ = ["RefineOptions", "RefineResult", "refine", "load_nerf_beside"]

_DEFAULTS = _refine_defaults()


@dataclass(frozen=True)
class RefineOptions:
    """Settings of :func:`refine` (defaults: BENCHMARKS.md, *refinement*).

    Attributes:
        method: ``"lm"`` (Levenberg-Marquardt; the default) or ``"adam"`` (Adam, autograd
            gradients).
        jacobian: Levenberg-Marquardt's Jacobian: ``"image"`` (image gradient times each
            pixel's flow at the render's depth; one render per iteration; the default) or
            ``"differences"`` (forward differences of renders; 8 per iteration).
        iterations: iterations per image in all: ``coarse_fraction`` of them split evenly
            over the coarse levels, the rest at full resolution.
        levels: pyramid levels (1: full resolution only; at most 6).
        coarse_fraction: share of the iterations at the coarse levels, in ``[0, 1)``.
        lr: Adam's learning rate on ``[rho, omega]`` at the start of each level.
        lr_final: at the end of each level (exponential decay; ``0 < lr_final <= lr``).
        pixels: random pixels per image at full resolution (every pixel when the image has
            fewer).
        blur_sigma: Gaussian blur of the coarse levels, in level pixels (0: none).
        robust: ``"huber"``, ``"cauchy"`` or ``"l2"`` on the colour residuals.
        robust_scale: Huber's delta / Cauchy's scale (colour units).
        seed: seed of the pixel draws.
        resample: new random pixels every iteration (default: one fixed set per image, a
            deterministic objective for Levenberg-Marquardt's step test).
        tol_t: stopping rule: translation update per iteration below this (NeRF-world units)
        tol_r_deg: ... and rotation update below this (degrees) ...
        patience: ... for this many consecutive full-resolution iterations.
        chunk: most rays rendered at once (memory bound; at least one image at a time).
        feature_weight: weight of the APR feature term (needs ``apr``); 0: off.
        supersample: render the coarse levels at full resolution and downsample the render
            as the image is (else one ray per level pixel, which biases the coarse optimum).
    """

    # The defaults are pm_apr::RefineConfig's (the one owner), read from the extension.
    method: str = _DEFAULTS["method"]
    jacobian: str = _DEFAULTS["jacobian"]
    iterations: int = _DEFAULTS["iterations"]
    levels: int = _DEFAULTS["levels"]
    coarse_fraction: float = _DEFAULTS["coarse_fraction"]
    lr: float = _DEFAULTS["lr"]
    lr_final: float = _DEFAULTS["lr_final"]
    pixels: int = _DEFAULTS["pixels"]
    blur_sigma: float = _DEFAULTS["blur_sigma"]
    robust: str = _DEFAULTS["robust"]
    robust_scale: float = _DEFAULTS["robust_scale"]
    seed: int = _DEFAULTS["seed"]
    resample: bool = _DEFAULTS["resample"]
    tol_t: float = _DEFAULTS["tol_t"]
    tol_r_deg: float = _DEFAULTS["tol_r_deg"]
    patience: int = _DEFAULTS["patience"]
    chunk: int = _DEFAULTS["chunk"]
    feature_weight: float = _DEFAULTS["feature_weight"]
    supersample: bool = _DEFAULTS["supersample"]

    def asdict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class RefineResult:
    """What :func:`refine` returns."""

    c2w: torch.Tensor
    """Refined poses, the layout, dtype and device of the initial ones."""
    twist: torch.Tensor
    """The increments ``[B, 6]`` = ``[rho, omega]`` (float64): ``c2w = c2w_0 @ exp(twist^)``."""
    losses: torch.Tensor
    """Loss of each image at each iteration ``[B, iterations]`` (float64; NaN once stopped)."""
    iterations: list[int]
    """Iterations each image ran."""
    converged: list[bool]
    """Whether each image met the stopping rule."""


def refine(model, images: torch.Tensor, intrinsics: Intrinsics, c2w: torch.Tensor, settings,
           *, histograms: torch.Tensor | None = None, apr=None,
           options: RefineOptions | None = None, **changes: Any) -> RefineResult:
    """Refine the poses ``c2w`` of query ``images`` against a NeRF-P ``model``.

    Args:
        model: a :class:`pmrs.nerf.NerfModel` (its variables are not changed).
        images: ``[B, H, W, 3]``, float in ``[0, 1]`` or ``uint8``; ``H x W`` as
            ``intrinsics``.
        intrinsics: the query camera (:class:`pmrs.camera.Intrinsics`).
        c2w: initial poses ``[B, 3, 4]`` or ``[B, 4, 4]`` (NeRF world, OpenGL axes; rotation
            blocks must be rotations: project an APR's output first).
        settings: :class:`pmrs.nerf.RenderSettings` of the renders (``seed`` is ignored:
            refinement renders deterministically).
        histograms: appearance ``[B, bins]`` or ``[1, bins]``; ``None``: each image's own
            luminance histogram.
        apr: a :class:`pmrs.apr.AprNet`, for the feature term only.
        options: :class:`RefineOptions`; keyword arguments override its fields.

    Raises:
        pmrs.ShapeError, pmrs.InvalidValueError, pmrs.ConfigError: bad inputs or settings,
        naming the argument.
    """
    opts = options if options is not None else RefineOptions()
    if not isinstance(opts, RefineOptions):
        raise ArgumentTypeError(f"options: expected a RefineOptions, got {type(opts).__name__}")
    known = {f.name for f in fields(RefineOptions)}
    bad = sorted(set(changes) - known)
    if bad:
        raise ArgumentTypeError(f"refine: unknown option(s) {bad}; expected some of "
                                f"{sorted(known)}")
    kw = {**opts.asdict(), **changes}
    m = getattr(model, "_m", None)
    if m is None:
        raise ArgumentTypeError(f"model: expected a pmrs.nerf.NerfModel, got "
                                f"{type(model).__name__}")
    a = None
    if apr is not None:
        a = getattr(apr, "_m", None)
        if a is None:
            raise ArgumentTypeError(f"apr: expected a pmrs.apr.AprNet, got {type(apr).__name__}")
    d = _refine_poses(m, images, intrinsics, c2w, settings, histograms=histograms, apr=a, **kw)
    return RefineResult(c2w=d["c2w"], twist=d["twist"], losses=d["losses"],
                        iterations=list(d["iterations"]), converged=list(d["converged"]))


def load_nerf_beside(apr_checkpoint: str | os.PathLike, state: dict | None = None, *,
                     nerf: str | os.PathLike | None = None, device: str = "cpu"):
    """The NeRF-P of the run an APR checkpoint belongs to, and its render settings.

    ``nerf`` names the NeRF checkpoint; by default the one recorded in the APR checkpoint's
    state (``nerf.checkpoint``, relative to its folder), else the newest checkpoint of
    ``<folder>/../checkpoints`` (the layout ``pmrs apr train`` writes). Render settings
    (near, far, samples, background) come from the APR state's ``nerf.render``, else from the
    NeRF's configuration and its world set-up file.

    Returns:
        ``(NerfModel, RenderSettings)``.

    Raises:
        pmrs.PmFileNotFoundError: no NeRF checkpoint there.
        pmrs.CheckpointError: not a NeRF checkpoint, or its near / far cannot be found.
    """
    from .nerf import NerfModel, RenderSettings
    from .nerf import checkpoint as ckpt

    apr_checkpoint = Path(apr_checkpoint)
    if state is None:
        state = ckpt.read_state(apr_checkpoint)
    info = state.get("nerf") or {}
    if nerf is None and info.get("checkpoint"):
        nerf = apr_checkpoint.parent / info["checkpoint"]
    if nerf is None:
        nerf = ckpt.latest_checkpoint(apr_checkpoint.parent.parent)
        if nerf is None:
            raise PmFileNotFoundError(2, f"{apr_checkpoint}: no NeRF-P checkpoint in "
                                      f"{apr_checkpoint.parent.parent / 'checkpoints'}; pass "
                                      "nerf=", str(apr_checkpoint.parent.parent))
    nerf = Path(nerf)
    if not nerf.is_file():
        raise PmFileNotFoundError(2, f"NeRF-P checkpoint not found: {nerf}", str(nerf))
    nstate = ckpt.read_state(nerf)
    cfg = nstate.get("config")
    if not isinstance(cfg, dict) or "model" not in cfg:
        raise CheckpointError(f"{nerf}: not a NeRF-P checkpoint (no model configuration in "
                              "its state)")
    try:
        model = NerfModel(**cfg["model"], device=device)
        model.load_state_dict(ckpt.read_tensors(nerf))
    except (TypeError, PmError) as e:
        raise CheckpointError(f"{nerf}: cannot build its NeRF-P: {e}") from e
    r = dict(info.get("render") or {})
    if not r:
        rc = cfg.get("render", {})
        r = {k: rc.get(k) for k in ("n_coarse", "n_fine", "background", "march_steps",
                                     "min_transmittance")}
        near, far = rc.get("near"), rc.get("far")
        if near is None or far is None:
            data = cfg.get("data", {})
            world_dir = Path(data.get("world_dir") or nerf.parent.parent)
            wf = world_dir / "pmrs_world.json"
            if not wf.is_file():
                raise CheckpointError(f"{nerf}: near / far not in its configuration and no "
                                      f"world set-up file {wf}")
            w = json.loads(wf.read_text(encoding="utf-8"))
            near = w["near"] if near is None else near
            far = w["far"] if far is None else far
        r["near"], r["far"] = near, far
    r = {k: v for k, v in r.items() if v is not None}
    return model, RenderSettings(**r)


POSES_HEADER = ("# pmrs refine: one line per frame: name qw qx qy qz tx ty tz converged iterations "
                "(camera-to-world, dataset frame and units, quaternion wxyz, OpenGL axes)")


def read_pose_file(path: str | os.PathLike) -> list[tuple[str, torch.Tensor]]:
    """``name qw qx qy qz tx ty tz [anything else]`` lines (``#`` comments and blank lines
    skipped; the format of ``pm-eval --poses``): ``(name, c2w [4, 4] float64)`` pairs.

    Raises:
        pmrs.PmFileNotFoundError: no such file.
        pmrs.DatasetError: a malformed line (file and line named) or a zero quaternion.
    """
    from . import se3
    from .errors import DatasetError

    p = Path(path)
    if not p.is_file():
        raise PmFileNotFoundError(2, f"pose file not found: {p}", str(p))
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        # Found by the fuzzer (tests/fuzz.py, target pose_file): a bare UnicodeDecodeError.
        raise DatasetError(f"{p}: not UTF-8 text ({e.reason} at byte {e.start})") from e
    except OSError as e:
        raise DatasetError(f"{p}: cannot be read: {e}") from e
    out = []
    for n, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        try:
            vals = [float(x) for x in parts[1:8]]
        except ValueError:
            vals = []
        if len(vals) != 7 or not all(torch.isfinite(torch.tensor(vals))):
            raise DatasetError(f"{p}:{n}: expected `name qw qx qy qz tx ty tz` with finite "
                               f"numbers, got {s[:80]!r}")
        q = torch.tensor(vals[:4], dtype=torch.float64)
        if float(q.norm()) < 1e-9:
            raise DatasetError(f"{p}:{n}: the quaternion is zero")
        c2w = torch.eye(4, dtype=torch.float64)
        c2w[:3, :3] = se3.quat_to_matrix((q / q.norm())[None])[0]
        c2w[:3, 3] = torch.tensor(vals[4:7], dtype=torch.float64)
        out.append((parts[0], c2w))
    return out


def refine_pose_file(checkpoint: str | os.PathLike, poses_in: str | os.PathLike,
                     poses_out: str | os.PathLike, *, nerf: str | os.PathLike | None = None,
                     options: RefineOptions | None = None, batch: int = 8,
                     device: str = "cpu") -> dict[str, Any]:
    """``pmrs refine``: refine the poses of a pose file (from ``pm-eval``, retrieval or any other
    tool; dataset frame and units) of frames of the dataset an APR run was trained on, against
    that run's NeRF-P, and write them in the same format with a converged flag.

    The frames are looked up by name in the run's test, then training split (its
    ``config.toml``: dataset kind, root, downsampling, world set-up), quantised to 8 bits and
    refined ``batch`` at a time (as ``pm-eval --refine``, so both give the same poses).

    Returns:
        ``{"frames", "converged", "s"}``.
    """
    import time

    from . import se3
    from .errors import DatasetError
    from .config import load_config
    from .nerf.train import load_scene

    t0 = time.perf_counter()
    opts = options if options is not None else RefineOptions()
    checkpoint = Path(checkpoint)
    out_path = Path(poses_out)
    if not out_path.parent.is_dir():
        raise PmFileNotFoundError(2, f"poses_out: folder {out_path.parent} does not exist",
                                  str(out_path.parent))
    entries = read_pose_file(poses_in)
    from .nerf import checkpoint as ckpt

    state = ckpt.read_state(checkpoint)
    model, settings = load_nerf_beside(checkpoint, state, nerf=nerf, device=device)
    run_dir = checkpoint.parent.parent
    cfg_file = run_dir / "config.toml"
    if not cfg_file.is_file():
        raise PmFileNotFoundError(2, f"{checkpoint}: no run configuration {cfg_file}",
                                  str(cfg_file))
    cfg = load_config(cfg_file)
    world_dir = Path(cfg.data.world_dir) if cfg.data.world_dir else run_dir
    scene = load_scene(cfg, world_dir)
    where = {}
    for split in (scene.train, scene.test):  # test names win
        for i, name in enumerate(split.names):
            where[name] = (split, i)
    missing = [n for n, _ in entries if n not in where]
    if missing:
        raise DatasetError(f"{poses_in}: {len(missing)} frame(s) not in {cfg.data.root}, e.g. "
                           f"{missing[0]!r}")
    lines = [POSES_HEADER]
    n_conv = 0
    for start in range(0, len(entries), batch):
        part = entries[start:start + batch]
        # 8-bit, as the trainer and pm-eval keep images.
        images = torch.stack([where[n][0][where[n][1]]["image"] for n, _ in part])
        images = (images * 255.0).round().clamp(0, 255).to(torch.uint8)
        split, i = where[part[0][0]]
        k = split.intrinsics(i)
        c2w = scene.to_nerf(torch.stack([c for _, c in part])).float()
        out = refine(model, images, k, c2w, settings, options=opts)
        ds = scene.to_dataset(out.c2w.double())
        q = se3.matrix_to_quat(ds[:, :3, :3])
        for j, (name, _) in enumerate(part):
            qq = q[j] if q[j, 0] >= 0 else -q[j]
            nums = " ".join(repr(float(v)) for v in [*qq.tolist(), *ds[j, :3, 3].tolist()])
            lines.append(f"{name} {nums} {int(out.converged[j])} {out.iterations[j]}")
            n_conv += int(out.converged[j])
    write_atomic(out_path, "\n".join(lines) + "\n")
    return {"frames": len(entries), "converged": n_conv, "s": time.perf_counter() - t0}
