"""Figures and tables of localization results: trajectories, PoseMap / feature PCA, result tables.

Everything here is host-side plotting with matplotlib's Agg canvas: figures are built as
:class:`matplotlib.figure.Figure` objects attached to a
:class:`~matplotlib.backends.backend_agg.FigureCanvasAgg`, so the global ``pyplot`` state
(current figure, backend) is never touched and nothing needs a display.

Inputs may be ``torch.Tensor`` (any device / floating dtype; detached and copied to the host)
or ``numpy`` arrays. Shapes are checked and a wrong one raises :class:`pmrs.ShapeError` whose
message starts with the argument name, e.g.
``posemap: expected [h, w, C] or [B, h, w, C], got shape [4, 5]``.

- :func:`plot_trajectory`: ground-truth camera positions (green line + points), predictions
  (points coloured by their rotation error, with a colour bar), each prediction joined to its
  ground truth by a thin grey line, optional training positions in light grey, as in the
  DFNet / PoseMap papers. The left panel is a top-down view on the **two axes of largest
  variance of the ground-truth camera centres** (kept in ``x, y, z`` order, so for a scene
  spread over ``x`` and ``z`` it is the ``x``-``z`` plane); the right one, optional, is 3D.
- :func:`posemap_to_rgb` / :func:`features_to_rgb`: a PCA view of a PoseMap ``[h, w, C]`` /
  an APR feature map ``[C, h, w]``: the features are centred, projected on their top three
  principal components (SVD; each component's sign is fixed so that its largest-``|value|``
  entry is positive, hence the output is deterministic) and each of the three channels is
  min-max normalised to ``[0, 1]``. The returned :class:`PcaBasis` (mean, components,
  per-channel min / max) can be passed back to colour other maps with the same mapping.
- :func:`plot_posemap_panel`: query image | NeRF render at the predicted pose | PoseMap PCA
  | PoseMap at the true pose (same colours) | APR feature PCA, side by side.
- :func:`basin_rates` / :func:`plot_basin`: test-time refinement's basin of convergence: the
  share of refinements ending under an error threshold against the initial error (true poses
  perturbed at growing magnitudes), with the APR's own median error marked.
- :func:`write_table`: a fixed-width text (or Markdown) table of result rows;
  :func:`row_from_summary` builds a row from a :class:`pmrs.metrics.PoseSummary`.

Example::

    import torch
    from pmrs import metrics, report

    gt = ...    # [N, 4, 4] c2w test poses
    pred = ...  # [N, 3, 4] predicted c2w poses
    t_err, r_err = metrics.pose_errors(pred, gt)
    report.plot_trajectory(gt, pred, r_err, "out/shop/trajectory.png", title="ShopFacade")

    rgb, basis = report.posemap_to_rgb(posemap_pred)          # [h, w, C] -> [h, w, 3]
    rgb_gt, _ = report.posemap_to_rgb(posemap_gt, basis=basis)  # same colour mapping
    report.plot_posemap_panel(image, rendered, posemap_pred, features, "out/panel.png",
                              posemap_gt=posemap_gt)

    s = metrics.summarize(pred, gt)
    print(report.write_table([report.row_from_summary("DFNet", s)], "out/results.md"))
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence, Union

import numpy as np
import torch

from .errors import ArgumentTypeError, InvalidValueError, ShapeError

__all__ = [
    "PcaBasis",
    "plot_trajectory",
    "posemap_to_rgb",
    "features_to_rgb",
    "plot_posemap_panel",
    "write_table",
    "basin_rates",
    "plot_basin",
    "row_from_summary",
]

ArrayLike = Union[torch.Tensor, np.ndarray]
PathLike = Union[str, "os.PathLike[str]"]

DPI = 120
"""Resolution of the saved PNG figures (dots per inch)."""

_AXIS_NAMES = ("x", "y", "z")


# --------------------------------------------------------------------------------------------
# input handling
# --------------------------------------------------------------------------------------------


def _shape_str(shape: Sequence[int]) -> str:
    return "[" + ", ".join(str(int(s)) for s in shape) + "]"


def _to_numpy(x: Any, name: str) -> np.ndarray:
    """A float64 host copy of a tensor or array (ArgumentTypeError for anything else)."""
    if isinstance(x, torch.Tensor):
        if x.is_complex():
            raise ArgumentTypeError(f"{name}: expected a real tensor, got dtype {x.dtype}")
        return x.detach().to("cpu", torch.float64).numpy()
    if isinstance(x, np.ndarray):
        if not (np.issubdtype(x.dtype, np.floating) or np.issubdtype(x.dtype, np.integer)
                or x.dtype == np.bool_):
            raise ArgumentTypeError(f"{name}: expected a real numeric array, got dtype {x.dtype}")
        return x.astype(np.float64, copy=False)
    raise ArgumentTypeError(
        f"{name}: expected a torch.Tensor or numpy.ndarray, got {type(x).__name__}"
    )


def _check_finite(a: np.ndarray, name: str) -> None:
    if not np.isfinite(a).all():
        raise InvalidValueError(f"{name}: holds NaN or inf")


def _positions(poses: Any, name: str) -> np.ndarray:
    """Camera centres ``[N, 3]`` of c2w poses ``[N, 3, 4]``, ``[N, 4, 4]`` or ``[N, 12]``."""
    p = _to_numpy(poses, name)
    if p.ndim == 3 and p.shape[1] in (3, 4) and p.shape[2] == 4:
        t = p[:, :3, 3]
    elif p.ndim == 2 and p.shape[1] == 12:
        t = p.reshape(-1, 3, 4)[:, :, 3]
    else:
        raise ShapeError(
            f"{name}: expected c2w poses [N, 3, 4], [N, 4, 4] or [N, 12], "
            f"got shape {_shape_str(p.shape)}"
        )
    if t.shape[0] == 0:
        raise ShapeError(f"{name}: expected at least one pose, got shape {_shape_str(p.shape)}")
    _check_finite(t, name)
    return np.ascontiguousarray(t)


def _image(x: Any, name: str) -> np.ndarray:
    """An RGB image ``[H, W, 3]`` (``[3, H, W]`` is transposed), clipped to ``[0, 1]``."""
    a = _to_numpy(x, name)
    if a.ndim == 3 and a.shape[-1] != 3 and a.shape[0] == 3:
        a = np.moveaxis(a, 0, -1)
    if a.ndim != 3 or a.shape[-1] != 3 or a.shape[0] == 0 or a.shape[1] == 0:
        raise ShapeError(f"{name}: expected an image [H, W, 3], got shape {_shape_str(a.shape)}")
    return np.clip(np.nan_to_num(a, nan=0.0), 0.0, 1.0)


def _new_figure(figsize: tuple[float, float]):
    """A Figure on an Agg canvas (no pyplot)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: PathLike) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=DPI, format="png")
    return out


# --------------------------------------------------------------------------------------------
# trajectory
# --------------------------------------------------------------------------------------------


def plot_trajectory(
    gt_c2w: ArrayLike,
    pred_c2w: ArrayLike,
    r_err_deg: ArrayLike,
    path: PathLike,
    *,
    title: str | None = None,
    train_c2w: ArrayLike | None = None,
    with_3d: bool = True,
    cmap: str = "jet",
    vmax: float | None = None,
) -> Path:
    """Plot ground-truth and predicted camera positions and save a PNG.

    Ground-truth positions are a green line (in test order) with green points; predictions are
    points coloured by ``r_err_deg`` (colour bar in degrees, from 0 to ``vmax``), each joined
    to its ground truth by a thin grey line; ``train_c2w`` positions, if given, are light grey
    points underneath.

    The left panel is a top-down view: the two coordinate axes (of the dataset frame) along
    which the ground-truth camera centres have the largest variance, in ``x, y, z`` order,
    with equal scales. With ``with_3d`` a second, 3D panel shows all three axes.

    Args:
        gt_c2w: ``[N, 3, 4]``, ``[N, 4, 4]`` or ``[N, 12]`` true c2w poses (tensor or array).
        pred_c2w: predicted c2w poses, same forms, same ``N``.
        r_err_deg: ``[N]`` rotation errors in degrees (e.g. from :func:`pmrs.metrics.pose_errors`).
        path: PNG file to write; parent folders are created.
        title: figure title.
        train_c2w: optional ``[M, 3|4, 4]`` training poses.
        with_3d: add the 3D panel.
        cmap: matplotlib colour map of the rotation error.
        vmax: top of the colour scale (default: the largest error, at least 1e-6).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        pmrs.ShapeError: a pose array or ``r_err_deg`` has the wrong shape or size.
        pmrs.InvalidValueError: NaN / inf positions or errors.
        pmrs.ArgumentTypeError: an input is not a tensor or array.
    """
    from matplotlib.collections import LineCollection

    gt = _positions(gt_c2w, "gt_c2w")
    pred = _positions(pred_c2w, "pred_c2w")
    if pred.shape[0] != gt.shape[0]:
        raise ShapeError(
            f"pred_c2w: expected {gt.shape[0]} poses (as gt_c2w), got {pred.shape[0]}"
        )
    err = _to_numpy(r_err_deg, "r_err_deg")
    if err.ndim != 1 or err.shape[0] != gt.shape[0]:
        raise ShapeError(
            f"r_err_deg: expected shape [{gt.shape[0]}] (one per pose), "
            f"got shape {_shape_str(err.shape)}"
        )
    _check_finite(err, "r_err_deg")
    train = _positions(train_c2w, "train_c2w") if train_c2w is not None else None

    spread = gt.var(axis=0)
    # stable sort: ties keep the lower axis index; then back to x, y, z order
    a, b = sorted(np.argsort(-spread, kind="stable")[:2].tolist())
    vmax = max(float(err.max()), 1.0e-6) if vmax is None else float(vmax)
    sc_kw = dict(c=err, cmap=cmap, vmin=0.0, vmax=vmax, s=14, zorder=4, label="prediction")

    fig = _new_figure((12.0, 5.5) if with_3d else (7.0, 5.5))
    ax = fig.add_subplot(1, 2 if with_3d else 1, 1)
    if train is not None:
        ax.scatter(train[:, a], train[:, b], s=4, c="0.82", zorder=1, label="train")
    segs = np.stack([gt[:, [a, b]], pred[:, [a, b]]], axis=1)
    ax.add_collection(LineCollection(list(segs), colors="0.55", linewidths=0.5, zorder=2))
    ax.plot(gt[:, a], gt[:, b], "-", color="green", linewidth=1.0, zorder=3)
    ax.scatter(gt[:, a], gt[:, b], s=8, c="green", zorder=3, label="ground truth")
    sc = ax.scatter(pred[:, a], pred[:, b], **sc_kw)
    ax.set_xlabel(f"{_AXIS_NAMES[a]} (m)")
    ax.set_ylabel(f"{_AXIS_NAMES[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_title(f"top-down ({_AXIS_NAMES[a]}-{_AXIS_NAMES[b]})")
    ax.legend(loc="best", fontsize="small", markerscale=1.5)
    axes = [ax]

    if with_3d:
        from mpl_toolkits.mplot3d.art3d import Line3DCollection

        ax3 = fig.add_subplot(1, 2, 2, projection="3d")
        if train is not None:
            ax3.scatter(train[:, 0], train[:, 1], train[:, 2], s=3, c="0.82")
        ax3.add_collection3d(
            Line3DCollection(np.stack([gt, pred], axis=1), colors="0.55", linewidths=0.5)
        )
        ax3.plot(gt[:, 0], gt[:, 1], gt[:, 2], "-", color="green", linewidth=1.0)
        ax3.scatter(gt[:, 0], gt[:, 1], gt[:, 2], s=6, c="green")
        ax3.scatter(pred[:, 0], pred[:, 1], pred[:, 2], **{**sc_kw, "s": 10})
        pts = np.concatenate([gt, pred] + ([train] if train is not None else []), axis=0)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        centre, half = (lo + hi) / 2.0, max(float((hi - lo).max()) / 2.0, 1.0e-3)
        ax3.set_xlim(centre[0] - half, centre[0] + half)
        ax3.set_ylim(centre[1] - half, centre[1] + half)
        ax3.set_zlim(centre[2] - half, centre[2] + half)
        ax3.set_box_aspect((1.0, 1.0, 1.0))
        ax3.set_xlabel("x (m)")
        ax3.set_ylabel("y (m)")
        ax3.set_zlabel("z (m)")
        ax3.set_title("3D")
        axes.append(ax3)

    fig.colorbar(sc, ax=axes, label="rotation error (deg)", shrink=0.85)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


# --------------------------------------------------------------------------------------------
# PCA colouring
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PcaBasis:
    """A PCA colour mapping of ``C``-channel features to RGB (float64 numpy arrays).

    ``rgb = clip(((x - mean) @ components.T - lo) / (hi - lo), 0, 1)``, channel by channel; a
    channel with ``hi == lo`` (fewer than three non-degenerate components) maps to 0.
    """

    mean: np.ndarray
    """``[C]`` mean feature."""
    components: np.ndarray
    """``[3, C]`` principal directions (rows of unit norm, or zero rows when ``C < 3``)."""
    lo: np.ndarray
    """``[3]`` per-channel minimum of the projections the basis was fitted on."""
    hi: np.ndarray
    """``[3]`` per-channel maximum of those projections."""

    @property
    def channels(self) -> int:
        """Number of feature channels ``C``."""
        return int(self.mean.shape[0])


def _fit_basis(x: np.ndarray) -> PcaBasis:
    """PCA basis of ``[n, C]`` features (float64)."""
    n, c = x.shape
    mean = x.mean(axis=0)
    xc = torch.from_numpy(x - mean)
    # rows of vh: principal directions, by decreasing singular value
    _, _, vh = torch.linalg.svd(xc, full_matrices=False)
    k = min(3, vh.shape[0])
    comps = np.zeros((3, c), dtype=np.float64)
    comps[:k] = vh[:k].numpy()
    for i in range(k):  # sign convention: the largest-|value| entry is positive
        j = int(np.argmax(np.abs(comps[i])))
        if comps[i, j] < 0:
            comps[i] = -comps[i]
    proj = (x - mean) @ comps.T
    return PcaBasis(mean=mean, components=comps, lo=proj.min(axis=0), hi=proj.max(axis=0))


def _apply_basis(x: np.ndarray, basis: PcaBasis) -> np.ndarray:
    proj = (x - basis.mean) @ basis.components.T
    rng = basis.hi - basis.lo
    # relative threshold: a channel of numerically zero spread maps to 0
    scale = max(float(np.abs(proj).max(initial=0.0)), float(np.abs(rng).max(initial=0.0)), 1.0)
    ok = rng > 1.0e-12 * scale
    out = np.zeros_like(proj)
    out[:, ok] = (proj[:, ok] - basis.lo[ok]) / rng[ok]
    return np.clip(out, 0.0, 1.0)


def _check_basis(basis: Any, c: int, name: str) -> PcaBasis:
    if not isinstance(basis, PcaBasis):
        raise ArgumentTypeError(f"basis: expected a pmrs.report.PcaBasis, got {type(basis).__name__}")
    if basis.channels != c:
        raise ShapeError(
            f"basis: fitted on {basis.channels}-channel features, but {name} has {c} channels"
        )
    return basis


def _pca_rgb(flat: np.ndarray, basis: PcaBasis | None, name: str) -> tuple[np.ndarray, PcaBasis]:
    _check_finite(flat, name)
    basis = _fit_basis(flat) if basis is None else _check_basis(basis, flat.shape[1], name)
    return _apply_basis(flat, basis).astype(np.float32), basis


def posemap_to_rgb(
    posemap: ArrayLike, *, basis: PcaBasis | None = None
) -> tuple[np.ndarray, PcaBasis]:
    """PCA view of a PoseMap: its top three principal components as RGB in ``[0, 1]``.

    Args:
        posemap: ``[h, w, C]``, or a batch ``[B, h, w, C]`` coloured with one shared basis
            (fitted on all ``B * h * w`` feature vectors together).
        basis: a basis returned by an earlier call, to colour this PoseMap with the same
            mapping (values outside that basis's range are clipped to ``[0, 1]``); by default a
            basis is fitted on ``posemap``.

    Returns:
        ``(rgb, basis)``: ``rgb`` is a float32 numpy array ``[h, w, 3]`` (``[B, h, w, 3]`` for a
        batch) in ``[0, 1]``; ``basis`` the :class:`PcaBasis` used.

    Raises:
        pmrs.ShapeError: wrong shape, an empty dimension, or a ``basis`` of another ``C``.
        pmrs.InvalidValueError: NaN / inf features.
    """
    a = _to_numpy(posemap, "posemap")
    if a.ndim not in (3, 4) or 0 in a.shape:
        raise ShapeError(
            f"posemap: expected [h, w, C] or [B, h, w, C], got shape {_shape_str(a.shape)}"
        )
    rgb, basis = _pca_rgb(a.reshape(-1, a.shape[-1]), basis, "posemap")
    return rgb.reshape(*a.shape[:-1], 3), basis


def features_to_rgb(
    features: ArrayLike, *, basis: PcaBasis | None = None, level: int | None = None
) -> tuple[np.ndarray, PcaBasis]:
    """PCA view of an APR feature map, as :func:`posemap_to_rgb` does for a PoseMap.

    Args:
        features: ``[C, h, w]``, or ``[L, C, h, w]`` (``L`` levels of the same size). By
            default the levels are **concatenated on channels** (``L * C`` channels per pixel),
            so the view reflects all of them; ``level`` selects a single one instead.
        basis: a basis from an earlier call (same channel count) to share the colours.
        level: with ``[L, C, h, w]``, use only this level (``0`` is the first).

    Returns:
        ``(rgb, basis)``: float32 ``[h, w, 3]`` in ``[0, 1]`` and the :class:`PcaBasis` used.

    Raises:
        pmrs.ShapeError: wrong shape, an empty dimension, ``level`` out of range or a
            ``basis`` of another channel count.
        pmrs.InvalidValueError: NaN / inf features.
    """
    a = _to_numpy(features, "features")
    if a.ndim not in (3, 4) or 0 in a.shape:
        raise ShapeError(
            f"features: expected [C, h, w] or [L, C, h, w], got shape {_shape_str(a.shape)}"
        )
    if a.ndim == 4:
        if level is not None:
            if not -a.shape[0] <= level < a.shape[0]:
                raise ShapeError(
                    f"level: {level} is out of range for features of shape {_shape_str(a.shape)}"
                )
            a = a[level]
        else:
            a = a.reshape(-1, *a.shape[2:])  # [L * C, h, w], level-major
    hwc = np.moveaxis(a, 0, -1)
    rgb, basis = _pca_rgb(hwc.reshape(-1, hwc.shape[-1]), basis, "features")
    return rgb.reshape(*hwc.shape[:-1], 3), basis


def _upsample_nearest(img: np.ndarray, height: int, width: int) -> np.ndarray:
    """Nearest-neighbour resize of ``[h, w, 3]`` to ``[height, width, 3]``."""
    h, w = img.shape[:2]
    rows = np.minimum((np.arange(height) * h) // height, h - 1)
    cols = np.minimum((np.arange(width) * w) // width, w - 1)
    return img[rows][:, cols]


# --------------------------------------------------------------------------------------------
# panel
# --------------------------------------------------------------------------------------------


def plot_posemap_panel(
    image: ArrayLike,
    rendered: ArrayLike | None,
    posemap: ArrayLike,
    features: ArrayLike | None,
    path: PathLike,
    *,
    titles: Sequence[str] | None = None,
    posemap_gt: ArrayLike | None = None,
    suptitle: str | None = None,
) -> Path:
    """One row of panels: query image, NeRF render, PoseMap PCA(s), APR feature PCA.

    The panels, left to right: ``image``; ``rendered`` (the NeRF image at the predicted pose;
    skipped if ``None``); the PCA of ``posemap``; with ``posemap_gt``, the PCA of the PoseMap
    at the true pose **in the same colours** (one basis fitted on both maps together); the PCA
    of ``features`` (skipped if ``None``). PCA maps are nearest-neighbour upsampled to the size
    of ``image``. Axes are off.

    Args:
        image: ``[H, W, 3]`` in ``[0, 1]`` (``[3, H, W]`` is accepted; values are clipped).
        rendered: ``[H', W', 3]`` render, or ``None``.
        posemap: ``[h, w, C]`` (or ``[1, h, w, C]``) PoseMap at the predicted pose.
        features: ``[C, h, w]`` or ``[L, C, h, w]`` APR features (see :func:`features_to_rgb`),
            or ``None``.
        path: PNG file to write; parent folders are created.
        titles: one title per panel shown (default: ``"query"``, ``"rendered (pred)"``,
            ``"PoseMap (pred)"``, ``"PoseMap (gt)"``, ``"APR features"``, as present).
        posemap_gt: PoseMap at the true pose, same shape as ``posemap``.
        suptitle: figure title.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        pmrs.ShapeError: an input has the wrong shape, or ``titles`` the wrong length.
    """
    img = _image(image, "image")
    height, width = img.shape[:2]
    panels: list[tuple[str, np.ndarray]] = [("query", img)]
    if rendered is not None:
        panels.append(("rendered (pred)", _image(rendered, "rendered")))

    pm = _to_numpy(posemap, "posemap")
    if pm.ndim == 4 and pm.shape[0] == 1:
        pm = pm[0]
    if pm.ndim != 3 or 0 in pm.shape:
        raise ShapeError(
            f"posemap: expected [h, w, C] or [1, h, w, C], got shape {_shape_str(pm.shape)}"
        )
    if posemap_gt is not None:
        pg = _to_numpy(posemap_gt, "posemap_gt")
        if pg.ndim == 4 and pg.shape[0] == 1:
            pg = pg[0]
        if pg.shape != pm.shape:
            raise ShapeError(
                f"posemap_gt: expected the shape of posemap {_shape_str(pm.shape)}, "
                f"got shape {_shape_str(pg.shape)}"
            )
        both, _ = posemap_to_rgb(np.stack([pm, pg]))
        panels.append(("PoseMap (pred)", _upsample_nearest(both[0], height, width)))
        panels.append(("PoseMap (gt)", _upsample_nearest(both[1], height, width)))
    else:
        rgb, _ = posemap_to_rgb(pm)
        panels.append(("PoseMap (pred)", _upsample_nearest(rgb, height, width)))
    if features is not None:
        frgb, _ = features_to_rgb(features)
        panels.append(("APR features", _upsample_nearest(frgb, height, width)))

    if titles is not None:
        titles = list(titles)
        if len(titles) != len(panels):
            raise ShapeError(
                f"titles: expected {len(panels)} titles (one per panel: "
                f"{', '.join(t for t, _ in panels)}), got {len(titles)}"
            )
    else:
        titles = [t for t, _ in panels]

    n = len(panels)
    aspect = width / height
    fig = _new_figure((max(2.8 * aspect, 1.5) * n, 3.2))
    for i, ((_, im), t) in enumerate(zip(panels, titles)):
        ax = fig.add_subplot(1, n, i + 1)
        ax.imshow(im, interpolation="nearest")
        ax.set_title(str(t), fontsize="medium")
        ax.axis("off")
    if suptitle:
        fig.suptitle(suptitle)
    return _save(fig, path)


# --------------------------------------------------------------------------------------------
# tables
# --------------------------------------------------------------------------------------------

_ROW_KEYS = (
    "name",
    "median_t_err_m",
    "median_r_err_deg",
    "mean_t_err_m",
    "mean_r_err_deg",
    "recalls",
    "note",
)
_REQUIRED = ("name", "median_t_err_m", "median_r_err_deg")


def _fmt(v: Any, decimals: int, name: str) -> str:
    if v is None:
        return "-"
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ArgumentTypeError(f"{name}: expected a number, got {type(v).__name__}") from None
    if math.isnan(f):
        return "nan"
    return f"{f:.{decimals}f}"


def row_from_summary(name: str, summary: Any, note: str | None = None) -> dict[str, Any]:
    """A :func:`write_table` row from a :class:`pmrs.metrics.PoseSummary`."""
    row: dict[str, Any] = {
        "name": name,
        "median_t_err_m": summary.median_t_err_m,
        "median_r_err_deg": summary.median_r_err_deg,
        "mean_t_err_m": summary.mean_t_err_m,
        "mean_r_err_deg": summary.mean_r_err_deg,
        "recalls": dict(summary.recalls),
    }
    if note is not None:
        row["note"] = note
    return row


def basin_rates(
    group: ArrayLike,
    final_t_err: ArrayLike,
    final_r_err_deg: ArrayLike,
    *,
    t_threshold: float,
    r_threshold_deg: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per magnitude group (integers ``0..G-1``, one per trial): the groups, the share of trials
    whose final errors are both under the thresholds, and the trial counts."""
    g = _to_numpy(group, "group").astype(np.int64).reshape(-1)
    t = _to_numpy(final_t_err, "final_t_err").reshape(-1)
    r = _to_numpy(final_r_err_deg, "final_r_err_deg").reshape(-1)
    if not (g.shape == t.shape == r.shape) or g.size == 0:
        raise ShapeError(f"group, final_t_err, final_r_err_deg: expected the same non-zero "
                         f"length, got {g.size}, {t.size}, {r.size}")
    if (g < 0).any():
        raise InvalidValueError("group: expected integers >= 0")
    ok = (t < t_threshold) & (r < r_threshold_deg)
    groups = np.unique(g)
    rates = np.array([ok[g == k].mean() for k in groups])
    counts = np.array([(g == k).sum() for k in groups])
    return groups, rates, counts


def plot_basin(
    magnitudes: Sequence[tuple[float, float]],
    success_rate: Sequence[float],
    path: PathLike,
    *,
    counts: Sequence[int] | None = None,
    threshold: tuple[float, float] | None = None,
    apr_error: tuple[float, float] | None = None,
    title: str | None = None,
    t_unit: str = "m",
) -> Path:
    """Plot refinement's basin of convergence and save a PNG: the success rate (share of
    refinements ending under ``threshold`` = (translation, degrees)) against the initial
    perturbation ``magnitudes`` [(translation, degrees), ...] (increasing). ``apr_error``
    (translation, degrees) marks the APR's median error on the axis, so a user sees at a glance
    whether refinement recovers from the errors it will meet.

    Raises:
        pmrs.ShapeError: ``magnitudes`` and ``success_rate`` (or ``counts``) differ in length.
        pmrs.InvalidValueError: a rate outside ``[0, 1]`` or a non-finite magnitude.
    """
    m = np.asarray(magnitudes, dtype=np.float64)
    rates: torch.Tensor | np.ndarray = (
        success_rate if isinstance(success_rate, (torch.Tensor, np.ndarray))
        else np.asarray(success_rate, dtype=np.float64))
    rate = _to_numpy(rates, "success_rate").reshape(-1)
    if m.ndim != 2 or m.shape[1] != 2 or m.shape[0] != rate.size or rate.size == 0:
        raise ShapeError(f"magnitudes: expected [(t, r_deg), ...] matching success_rate "
                         f"({rate.size}), got shape {_shape_str(m.shape)}")
    _check_finite(m, "magnitudes")
    if ((rate < 0) | (rate > 1) | ~np.isfinite(rate)).any():
        raise InvalidValueError("success_rate: expected values in [0, 1]")
    if counts is not None and len(counts) != rate.size:
        raise ShapeError(f"counts: expected {rate.size} entries, got {len(counts)}")
    fig = _new_figure((6.0, 3.6))
    ax = fig.add_subplot(1, 1, 1)
    x = m[:, 1]
    ax.plot(x, rate * 100.0, "o-", color="tab:blue", label="refined under threshold")
    if counts is not None:
        for xi, yi, c in zip(x, rate * 100.0, counts):
            ax.annotate(f"n={c}", (xi, yi), textcoords="offset points", xytext=(0, 6),
                        ha="center", fontsize=7)
    if apr_error is not None:
        ax.axvline(apr_error[1], color="tab:red", ls="--",
                   label=f"APR median {apr_error[0]:.3g} {t_unit} / {apr_error[1]:.3g} deg")
    ax.set_xscale("log")
    ax.set_xticks(x)
    ax.set_xticklabels([f"{t:.3g} {t_unit}\n{r:.3g} deg" for t, r in m], fontsize=7)
    ax.minorticks_off()
    ax.set_ylim(-3, 103)
    ax.set_xlabel("initial perturbation (translation, rotation)")
    ax.set_ylabel("success rate (%)")
    if threshold is not None:
        ax.set_title((title + "\n" if title else "") +
                     f"success: under {threshold[0]:.3g} {t_unit} and {threshold[1]:.3g} deg",
                     fontsize=9)
    elif title:
        ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    return _save(fig, path)


def write_table(
    rows: Sequence[Mapping[str, Any]], path: PathLike | None = None, *, markdown: bool | None = None
) -> str:
    """Format result rows as a table; optionally write it to ``path``.

    Each row is a mapping with ``name``, ``median_t_err_m``, ``median_r_err_deg`` and
    optionally ``mean_t_err_m``, ``mean_r_err_deg``, ``recalls`` (a dict such as
    ``{"5cm_5deg": 0.41}``, fractions in ``[0, 1]``) and ``note``. Metres are printed with 3
    decimals, degrees with 2, recalls as percentages with 1 (``41.0``). The mean columns appear
    when any row has them, one column per recall key (in first-seen order); a missing value is
    ``-``.

    Args:
        rows: the result rows (at least one).
        path: file to write (parent folders are created). A name ending in ``.md`` gets a
            Markdown (pipe) table; anything else the fixed-width text table.
        markdown: force Markdown (``True``) or fixed-width (``False``) whatever ``path``.

    Returns:
        The table text, exactly as written to ``path`` (without the final newline).

    Raises:
        pmrs.InvalidValueError: no rows, a row missing a required key or with an unknown key.
        pmrs.ArgumentTypeError: a row is not a mapping, or a value not a number.
    """
    if isinstance(rows, Mapping):
        raise ArgumentTypeError("rows: expected a sequence of row dicts, got a single mapping")
    rows = list(rows)
    if not rows:
        raise InvalidValueError("rows: expected at least one row, got none")
    for i, r in enumerate(rows):
        if not isinstance(r, Mapping):
            raise ArgumentTypeError(f"rows[{i}]: expected a dict, got {type(r).__name__}")
        missing = [k for k in _REQUIRED if k not in r]
        if missing:
            raise InvalidValueError(f"rows[{i}]: missing key(s) {', '.join(missing)}")
        unknown = [k for k in r if k not in _ROW_KEYS]
        if unknown:
            raise InvalidValueError(
                f"rows[{i}]: unknown key(s) {', '.join(map(str, unknown))} "
                f"(allowed: {', '.join(_ROW_KEYS)})"
            )
        if r.get("recalls") is not None and not isinstance(r["recalls"], Mapping):
            raise ArgumentTypeError(
                f"rows[{i}].recalls: expected a dict, got {type(r['recalls']).__name__}"
            )

    has_mean = any(r.get("mean_t_err_m") is not None or r.get("mean_r_err_deg") is not None
                   for r in rows)
    recall_keys: list[str] = []
    for r in rows:
        for k in (r.get("recalls") or {}):
            if str(k) not in recall_keys:
                recall_keys.append(str(k))
    has_note = any(r.get("note") for r in rows)

    header = ["name", "median t (m)", "median r (deg)"]
    if has_mean:
        header += ["mean t (m)", "mean r (deg)"]
    header += [f"{k} (%)" for k in recall_keys]
    if has_note:
        header.append("note")
    numeric = [False] + [True] * (len(header) - 1 - int(has_note)) + [False] * int(has_note)

    body: list[list[str]] = []
    for i, r in enumerate(rows):
        cells = [
            str(r["name"]),
            _fmt(r["median_t_err_m"], 3, f"rows[{i}].median_t_err_m"),
            _fmt(r["median_r_err_deg"], 2, f"rows[{i}].median_r_err_deg"),
        ]
        if has_mean:
            cells += [
                _fmt(r.get("mean_t_err_m"), 3, f"rows[{i}].mean_t_err_m"),
                _fmt(r.get("mean_r_err_deg"), 2, f"rows[{i}].mean_r_err_deg"),
            ]
        rec = {str(k): v for k, v in (r.get("recalls") or {}).items()}
        for k in recall_keys:
            v = rec.get(k)
            cells.append(_fmt(None if v is None else 100.0 * float(v), 1, f"rows[{i}].recalls.{k}"))
        if has_note:
            cells.append(str(r.get("note") or ""))
        body.append(cells)

    if markdown is None:
        markdown = path is not None and str(path).lower().endswith(".md")
    if markdown:
        esc = lambda s: s.replace("|", "\\|")  # noqa: E731
        lines = ["| " + " | ".join(esc(h) for h in header) + " |"]
        lines.append("|" + "|".join("---:" if num else ":---" for num in numeric) + "|")
        lines += ["| " + " | ".join(esc(c) for c in cells) + " |" for cells in body]
    else:
        widths = [max(len(row[j]) for row in [header] + body) for j in range(len(header))]

        def line(cells: list[str]) -> str:
            return "  ".join(
                c.rjust(w) if num else c.ljust(w) for c, w, num in zip(cells, widths, numeric)
            ).rstrip()

        lines = [line(header), "  ".join("-" * w for w in widths)]
        lines += [line(cells) for cells in body]
    text = "\n".join(lines)
    if path is not None:
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n", encoding="utf-8")
    return text
