"""``[apr]`` and ``[finetune]``: APRNet / PMNet training (Exp. 1-4) and PMNet_ud
self-supervised fine-tuning (Exp. 5, 6)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from ..errors import ConfigError
from ._base import NON_EMPTY, Rule, Section, fmt, ge, gt, one_of, within


@dataclass(frozen=True)
class AprConfig(Section):
    """``[apr]``: APRNet / PMNet training (``pmrs apr train``) against the frozen NeRF-P of the
    same run directory.

    The paper's ablation is chosen with ``experiment`` (our reading of it; the weights below
    still scale each term): 1 = L_pose + L_image + L_rvs without PoseMap (a DFNet-style
    baseline), 2 = + L_posemap on the predictions, 3 = + PoseMap term in L_rvs only,
    4 = PMNet (every term)."""

    _name: ClassVar[str] = "apr"
    _rules: ClassVar[dict[str, Rule]] = {
        "experiment": within(1, 4, "an integer"),
        "seed": ge(0),
        "steps": ge(0),
        "batch_size": ge(2),
        "lr": gt(0),
        "lr_final": gt(0),
        "feature_dim": ge(1),
        "feature_stride": ge(1),
        "backbone_weights": NON_EMPTY,
        "w_pose": ge(0, "a number"),
        "w_image": ge(0, "a number"),
        "w_posemap": ge(0, "a number"),
        "w_rvs": ge(0, "a number"),
        "w_rvs_posemap": ge(0, "a number"),
        "triplet_margin": gt(0),
        "backbone": one_of(("compact", "vgg16_bn", "vgg16")),
        "max_grad_ratio": ge(0, "a number"),
        "balance_on": one_of(("parameters", "head")),
        "balance_blocks": one_of(("none", "projection", "all")),
        "render_downsample": ge(1),
        "downsample": ge(1),
        "image_pairs": ((lambda v: v == 0 or v >= 2), "0 (the whole batch) or an integer >= 2"),
        "posemap_start": ((lambda v: 0 <= v < 1), "a number in [0, 1)"),
        "grad_clip": ge(0, "a number"),
        "ema_decay": ((lambda v: 0 <= v < 1), "a number in [0, 1)"),
        "rvs_pool": ge(1),
        "rvs_refresh_every": ge(1),
        "rvs_batch": ge(0),
        "rvs_trans_m": ge(0, "a number"),
        "rvs_rot_deg": within(0, 180),
        "train_fraction": ((lambda v: 0 < v <= 1), "a number in (0, 1]"),
        "val_stride": ge(2),
        "unlabelled_fraction": within(0, 0.9),
        "log_every": ge(1),
        "eval_every": ge(1),
        "checkpoint_every": ge(1),
        "run_name": NON_EMPTY,
    }

    experiment: int = 4
    """Ablation: 1 (no PoseMap), 2 (L_posemap), 3 (PoseMap in RVS), 4 (PMNet, all terms)."""
    seed: int = 0
    """Added to the run's ``seed`` for the APR's initialisation, batches and RVS draws (and
    PMNet_ud's batches), but not for the splits or the NeRF: several APR seeds on the same
    data and NeRF-P (>= 0)."""
    steps: int = 20000
    """Optimiser steps (>= 0)."""
    batch_size: int = 8
    """Real training images per step (>= 2: L_image draws its negatives from the batch)."""
    lr: float = 1e-4
    """Initial Adam learning rate (> 0)."""
    lr_final: float = 1e-5
    """Learning rate at the last step (> 0, exponential decay)."""
    feature_dim: int = 128
    """Channels of each DFNet feature level (>= 1)."""
    feature_stride: int = 2
    """The feature maps are upsampled to the conv1_2 resolution divided by this (>= 1)."""
    backbone: str = "compact"
    """APR backbone: ``"compact"`` (10 conv + batch-norm layers, 32 -> 256 channels; trains
    from scratch on a CPU budget), ``"vgg16_bn"`` (torchvision's VGG-16 with batch norm; its
    ImageNet weights import) or ``"vgg16"`` (plain VGG-16, the paper's). The VGGs also train
    from scratch, at about 7.5x the time per step of ``compact`` on 50x50 images (BENCHMARKS.md,
    *backbones*)."""
    backbone_weights: str | None = None
    """A VGG-16 backbone written by ``pmrs weights import-vgg16``; None: train from scratch."""
    w_pose: float = 1.0
    """Weight of L_pose (L2 on the 12 numbers of the 3x4 ``c2w``, NeRF world), >= 0."""
    w_image: float = 0.1
    """Weight of L_image (DFNet triplet loss, real vs rendered features), >= 0."""
    w_posemap: float = 1.0
    """Weight of L_posemap (1 - cosine of the PoseMaps at predicted and true pose), >= 0."""
    w_rvs: float = 1.0
    """Weight of L_rvs's pose term (L2 on rendered RVS views), >= 0."""
    w_rvs_posemap: float = 1.0
    """Weight of L_rvs's PoseMap term (L2 of the PoseMaps at predicted and RVS pose), >= 0."""
    triplet_margin: float = 0.5
    """Margin of the triplet loss (> 0), on the cosine distance of :func:`pmrs.apr.
    triplet_loss` (in [0, 2]). Measured on lego after 1200 Exp. 1 steps: positive pairs (real
    and rendered view of one pose) at 0.06, the hardest other view of a batch at 0.47, so a
    margin of 0.5 keeps most triplets active (0.1 left all of them at zero)."""
    max_grad_ratio: float = 0.5
    """Loss balancing: the gradient (in parameter space) of L_image, L_posemap and L_rvs's
    PoseMap term is scaled down, where needed, so that its norm is at most this times the norm
    of L_pose's gradient in the same step (L_rvs's pose term, an L2 of the same kind as L_pose,
    is not bounded); 0: no balancing (the plain weighted sum). The PoseMap terms then refine
    L_pose's direction, never drown it."""
    project_conflicts: bool = False
    """Loss balancing, second rule: where a bounded term's gradient opposes L_pose's (negative
    dot product in parameter space), its component along L_pose's gradient is removed first
    (a projection, as in PCGrad), so that to first order no bounded term raises L_pose; then
    the ``max_grad_ratio`` bound applies. Logged as ``projected_k`` (1 in a step where term
    ``k`` was projected). Measured on lego (BENCHMARKS.md, *issue 14*)."""
    balance_on: str = "parameters"
    """Where the loss-balancing rules (``max_grad_ratio``, ``project_conflicts``) measure each
    term's gradient: ``"parameters"`` (every parameter: one backward pass through the network
    per term) or ``"head"`` (the pose head's parameters, the last layer; every term reaches the
    network through the predicted poses, so the step then needs one backward pass through the
    backbone instead of one per term, and the rest of the network follows the coefficients the
    head's gradients gave; needs ``w_image = 0``, whose gradient reads the features instead).
    The logged ``gnorm_k`` / ``cos_k`` are then the head's. APR training only; PMNet_ud keeps
    ``"parameters"``. Measured in BENCHMARKS.md (*issue 14*)."""
    balance_blocks: str = "none"
    """Loss balancing per pose block (with ``balance_on = "head"``): ``"none"``, the rules
    (``max_grad_ratio``, ``project_conflicts``) on the whole pose; ``"projection"``, the
    projection per block (a term's rotation or translation block that opposes L_pose's same
    block loses its component along it; the bound stays on the whole pose; needs
    ``project_conflicts``); ``"all"``, both
    rules per block, each block bounded against L_pose's gradient in that block. Measured on
    the pose head's gradients (BENCHMARKS.md, *issue 14*): L_pose's is mostly rotation on lego
    (about 0.09 against 0.015), L_posemap's mostly translation on both scenes (about 3x its
    rotation block), and on fox L_posemap's rotation block opposes L_pose's (cosine -0.4 to
    -0.9) while the whole agrees, which a projection on the whole leaves in. Logged per
    block as ``share_<term>_rot`` / ``_trans`` and ``cos_<term>_rot`` / ``_trans``."""
    posemap_decouple: bool = False
    """The PoseMap terms per block: each image's PoseMap is rendered at the predicted rotation
    with the target's translation or at the predicted translation with the target's rotation
    (one of the two at random per image and step), so that each block's gradient is not
    confounded by the other block's error (measured: at an APR's errors the coupled gradient's
    rotation block raised the rotation error on lego at 62 % of the training images, the
    decoupled one lowered it at 96 %; BENCHMARKS.md, *issue 14*). Labelled images and RVS
    views only (their target poses are known); one render per image, as without it."""
    downsample: int = 1
    """The APR reads the dataset's images (``data.downsample``) downsampled by this further
    integer factor (area filter; its PoseMap, RVS and L_image renders follow), while the NeRF-P
    trains, and test-time refinement (:mod:`pmrs.refine`, ``Localizer(refine=)``,
    ``pm-eval --refine``) works, at the dataset's finer resolution (>= 1). On lego a NeRF and
    photos at 100x100 refine further than at the APR's 50x50 (BENCHMARKS.md, *refinement*)."""
    render_downsample: int = 1
    """NeRF renders for L_image and RVS are made at the APR resolution divided by this (>= 1)
    and upsampled; 1 renders at full resolution (DFNet)."""
    image_pairs: int = 0
    """Real/rendered pairs of each batch that L_image uses (0: the whole batch; else the
    first ``k >= 2``: cheaper on CPU)."""
    posemap_start: float = 0.25
    """Share of the steps (in [0, 1)) before the PoseMap terms (L_posemap, L_rvs's PoseMap
    term) switch on. PoseMaps at poses far from every view of the scene carry no signal, and
    the SO(3) projection of an early, near-singular predicted rotation makes their gradients
    explode; 0 uses them from the first step (sensible with a pretrained backbone)."""
    grad_clip: float = 10.0
    """Clip the global gradient norm of each step to this (> 0), or 0 for no clipping."""
    ema_decay: float = 0.0
    """Validate, keep and test an exponential moving average of the weights (and batch norm's
    running statistics) instead of the last step's: the average's decay per step, in [0, 1)
    (0: off; 0.99 averages over about the last 100 steps; a ramp ``(1 + n) / (10 + n)`` caps
    it early on). Training itself is unchanged. PMNet_ud of such a model keeps one too unless
    ``finetune.ema_decay`` says otherwise; measured in BENCHMARKS.md (*issue 14*)."""
    rvs_pool: int = 32
    """Rendered RVS views kept (>= 1), re-rendered every ``rvs_refresh_every`` steps."""
    rvs_refresh_every: int = 200
    """Steps between RVS pool refreshes (>= 1)."""
    rvs_batch: int = 4
    """RVS views per step (>= 0; 0 disables L_rvs)."""
    rvs_trans_m: float | None = None
    """RVS translation bound (dataset units); None: ``stage2.perturb_trans_m``."""
    rvs_rot_deg: float | None = None
    """RVS rotation bound (degrees); None: ``stage2.perturb_rot_deg``."""
    train_fraction: float = 1.0
    """Share of the (non-validation) training images used, in (0, 1] (the paper's 100/50/25%
    study: evenly spaced frames)."""
    val_stride: int = 10
    """Every k-th training frame is held out as the validation split (model selection; the
    test split is never used for it), >= 2."""
    unlabelled_fraction: float = 0.1
    """Share of the test split given to PMNet_ud without poses (the paper: 0.1 indoors, 0.5
    outdoors); every experiment is evaluated on the remaining labelled part. In [0, 0.9]."""
    log_every: int = 25
    """Steps between logged scalars (>= 1)."""
    eval_every: int = 500
    """Steps between validation evaluations (>= 1)."""
    checkpoint_every: int = 500
    """Steps between checkpoints (>= 1)."""
    run_name: str = "apr"
    """Sub-folder of ``run_dir`` for this APR run."""

    def _cross_check(self) -> None:
        if self.balance_blocks == "projection" and not self.project_conflicts:
            raise ConfigError(
                "apr.balance_blocks: \"projection\" projects per block the conflicts that "
                "apr.project_conflicts removes, so it needs apr.project_conflicts = true, got "
                "false (without it the rule is \"none\")")
        if self.balance_blocks != "none" and self.balance_on != "head":
            raise ConfigError(
                f"apr.balance_blocks: \"{self.balance_blocks}\" splits the pose head's "
                f"gradient, so it needs apr.balance_on = \"head\", got apr.balance_on = "
                f"\"{self.balance_on}\"")
        if self.balance_on == "head" and self.w_image > 0:
            raise ConfigError(
                f"apr.balance_on: \"head\" measures each term on the pose head, which "
                f"L_image's gradient does not pass through: it needs apr.w_image = 0, got "
                f"apr.w_image = {fmt(self.w_image)} (or use \"parameters\")")


@dataclass(frozen=True)
class FinetuneConfig(Section):
    """``[finetune]``: PMNet_ud, self-supervised fine-tuning on the unlabelled split
    (``pmrs apr finetune``): 5 = L_image only, 6 = L_image + L_posemap."""

    _name: ClassVar[str] = "finetune"
    _rules: ClassVar[dict[str, Rule]] = {
        "experiment": within(5, 6, "an integer"),
        "steps": ge(0),
        "batch_size": ge(1),
        "lr": gt(0),
        "w_image": ge(0, "a number"),
        "w_posemap": ge(0, "a number"),
        "w_pose": ge(0, "a number"),
        "pose_batch": ge(1),
        "pseudo_iterations": ge(0),
        "w_pseudo": ge(0, "a number"),
        "init": NON_EMPTY,
        "select": one_of(("last", "val")),
        "ema_decay": ((lambda v: 0 <= v < 1), "a number in [0, 1) or none"),
        "log_every": ge(1),
        "eval_every": ge(1),
        "checkpoint_every": ge(1),
        "run_name": NON_EMPTY,
    }

    experiment: int = 6
    """5 (L_image) or 6 (L_image + L_posemap)."""
    steps: int = 2000
    """Optimiser steps (>= 0)."""
    batch_size: int = 1
    """Unlabelled images per step (the paper: 1)."""
    lr: float = 1e-5
    """Adam learning rate (the paper: 1e-5), constant."""
    w_image: float = 1.0
    """Weight of the self-supervised L_image (real features vs features of the NeRF render
    at the predicted pose), >= 0."""
    w_posemap: float = 1.0
    """Weight of the self-supervised L_posemap (PoseMap at the predicted pose vs at the pose
    re-predicted from the render), >= 0."""
    w_pose: float = 1.0
    """Weight of an L_pose anchor on labelled training images during fine-tuning (>= 0; 0:
    unlabelled images only). With it, the self-supervised terms are bounded against L_pose's
    gradient by ``apr.max_grad_ratio``, as in APR training: measured on lego, 40 Adam steps
    at lr 1e-4 on the self-supervised terms alone took PMNet from 0.3 to 2-2.6 units."""
    pose_batch: int = 8
    """Labelled training images per step for the L_pose anchor (>= 1)."""
    pseudo_iterations: int = 0
    """Refined pseudo-labels (0: off, the paper's objective): before the first step, the
    starting model's pose of every unlabelled image is refined against the NeRF-P by
    :func:`pmrs.refine.refine` with this many iterations (its defaults otherwise), and
    fine-tuning adds ``w_pseudo * L_pose`` of the unlabelled batch against those poses: the
    photometric alignment the self-supervised terms take one gradient step at a time, run to
    convergence per image and distilled into the APR. Our extension, not the paper's; on lego
    (3 seeds, BENCHMARKS.md, *issue 14* follow-ups) it did not pay: 0.304 / 3.82 deg against
    Exp. 6's 0.272 / 3.38."""
    w_pseudo: float = 1.0
    """Weight of the pseudo-label term (with ``pseudo_iterations > 0``), >= 0; like L_rvs it is
    not bounded against the anchor (it is L_pose on other images) unless ``bound_pseudo``."""
    bound_pseudo: bool = False
    """Bound the pseudo-label term's gradient against the anchor's by ``apr.max_grad_ratio``,
    like the self-supervised terms (else it is added as is). Measured on lego (3 seeds,
    validation frames): less harmful than unbounded, still no better than Exp. 6."""
    init: str = "apr"
    """The APR run (sub-folder of ``run_dir``) to start from (its best validation model)."""
    select: str = "last"
    """Which model the run keeps as ``best.safetensors`` and reports: ``"last"`` (the model
    fine-tuning produced, as the paper reports; the unlabelled images have no poses to select
    by) or ``"val"`` (the training-split validation error, the starting model included)."""
    ema_decay: float | None = None
    """A moving average of the weights during fine-tuning, as ``apr.ema_decay`` (validation,
    the kept model and the test evaluation use it) but started at the starting model and
    without the ramp, so that it moves away from it gradually; None: ``apr.ema_decay`` (a
    model trained with an average is fine-tuned with one), 0: off. Measured on lego (the
    *issue 14* follow-up of 2026-12-24 05:40): fine-tuning the average of a 2000-step Exp. 4
    run with raw weights jumped from its validation error (0.156 -> 0.269 units after 10
    steps, seed 0), and the anchor control with it."""
    log_every: int = 25
    """Steps between logged scalars (>= 1)."""
    eval_every: int = 250
    """Steps between validation evaluations (>= 1)."""
    checkpoint_every: int = 250
    """Steps between checkpoints (>= 1)."""
    run_name: str = "apr_ud"
    """Sub-folder of ``run_dir`` for this run."""
