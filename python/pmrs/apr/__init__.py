"""APRNet / PMNet: the absolute pose regressor (``pm-apr``'s ``apr`` module) and its losses.

:class:`AprNet` is a convolutional backbone (ImageNet normalisation inside) with a pose head
(global average pool, linear C -> 12: a row-major 3x4 ``c2w`` ``[R | t]`` in the NeRF world)
and DFNet's multi-scale feature extractor (hypercolumns at three depths through adaptation
blocks). Backbones: ``"vgg16"`` (DFNet's; torchvision ``vgg16().features`` names, C = 512,
taps conv1_2, conv3_3, conv5_3), ``"vgg16_bn"`` (torchvision ``vgg16_bn().features`` names,
batch norm after each conv, same taps) and ``"compact"`` (10 conv + batch-norm layers in 5
stride-2 stages of 32, 64, 128, 256, 256 channels, C = 256, taps after stages 1, 3, 5; sized
for small images and for training from scratch). Images are ``[B, H, W, 3]`` floats in
``[0, 1]``, channels last, as everywhere in pmrs.

Losses (:func:`pose_loss`, :func:`triplet_loss`, :func:`posemap_loss`) are plain PyTorch on
the tensors the Rust networks return; training is in :mod:`pmrs.apr.train`.
"""

from __future__ import annotations

from typing import Mapping, NamedTuple

import torch
import torch.nn.functional as F

from .. import _core
from .. import se3 as _se3
from ..errors import ShapeError

__all__ = ["AprNet", "AprOutput", "pose_loss", "triplet_loss", "feature_distance", "posemap_loss",
           "posemap_l2_loss", "feature_loss", "pose12_to_c2w"]


class AprOutput(NamedTuple):
    pose: torch.Tensor
    """``[B, 12]``: row-major 3x4 ``c2w`` ``[R | t]`` (rotation not orthonormalised)."""
    features: torch.Tensor | None
    """DFNet features ``[B, 3, C, h, w]`` (the three taps, shallow to deep: conv1_2, conv3_3,
    conv5_3 for VGG), when asked."""


class AprNet:
    """The APR network (see the module docs). Keyword arguments: ``feature_dim`` (channels of
    each feature level, 128), ``adapt_hidden`` (64), ``feature_stride`` (features at the
    input resolution divided by this, 2), ``backbone`` (``"vgg16"``, the default,
    ``"vgg16_bn"`` or ``"compact"``; another name raises :class:`pmrs.ConfigError`),
    ``dtype``, ``device``. Weights are drawn from torch's global generator (seed it for
    reproducible initialisation). Batch norms (adaptation blocks; backbone too for
    ``vgg16_bn`` / ``compact``) need more than one value per channel in train mode: compact's
    last stage is 1x1 for 32-pixel images, so train there with a batch of at least 2."""

    def __init__(self, **config) -> None:
        self._m = _core.AprNet(**config)

    @property
    def config(self) -> dict:
        return self._m.config

    @property
    def device(self) -> torch.device:
        return torch.device(self._m.device)

    def named_parameters(self) -> dict[str, torch.Tensor]:
        """Every variable (batch-norm running statistics included), aliasing the model's."""
        return self._m.variables()

    def parameters(self) -> list[torch.Tensor]:
        """The trainable variables (for an optimizer)."""
        return list(self._m.trainable_variables().values())

    def parameter_count(self) -> int:
        return self._m.parameter_count()

    def set_trainable(self, trainable: bool) -> None:
        self._m.set_trainable(trainable)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {k: v.detach().clone() for k, v in self.named_parameters().items()}

    def load_state_dict(self, tensors: Mapping[str, torch.Tensor]) -> None:
        self._m.load_variables(dict(tensors))

    def __call__(self, images: torch.Tensor, *, train: bool = False,
                 features: bool = False, train_rows: int | None = None) -> AprOutput:
        """Poses (and DFNet features) of images ``[B, H, W, 3]`` in ``[0, 1]``. ``train``
        selects batch-norm's training mode (batch statistics, running averages updated).
        ``train_rows`` (instead of ``train``): the first ``train_rows`` images in training mode
        (their statistics alone update the running ones), the rest in evaluation mode with the
        running statistics after that update, as a training pass followed by an evaluation
        pass would give, in one pass through the convolutions."""
        pose, feats = self._m.forward(images, train=train, features=features,
                                      train_rows=train_rows)
        return AprOutput(pose, feats)

    def __repr__(self) -> str:
        return repr(self._m)


def pose12_to_c2w(pose12: torch.Tensor) -> torch.Tensor:
    """``[B, 12]`` -> ``[B, 3, 4]`` with the rotation projected onto SO(3) (SVD,
    differentiable): what rendering at a predicted pose and the metrics use."""
    m = pose12.reshape(-1, 3, 4)
    rot = _se3.project_to_so3(m[:, :, :3])
    return torch.cat([rot, m[:, :, 3:]], dim=2)


def pose_loss(pred12: torch.Tensor, target_c2w: torch.Tensor) -> torch.Tensor:
    """L_pose: mean squared error of the 12 numbers against ``target_c2w`` ``[B, 3|4, 4]``."""
    return F.mse_loss(pred12, target_c2w[:, :3, :4].reshape(-1, 12))


def feature_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cosine distance ``[...]`` between feature maps ``[..., L, C, h, w]``: ``1 - cos`` over the
    channels of each cell, averaged over levels and cells; in ``[0, 2]`` whatever the
    features' scale (0: same direction everywhere)."""
    cos = F.cosine_similarity(a, b, dim=-3, eps=1e-8)
    return (1.0 - cos).flatten(-3).mean(-1)


def triplet_loss(real: torch.Tensor, rendered: torch.Tensor, margin: float = 0.1, *,
                 return_stats: bool = False):
    """L_image, DFNet's triplet loss on features ``[B, L, C, h, w]`` of real images and of
    NeRF renders at the same poses, with hard-negative mining over the whole batch: the
    positive pair is (real i, rendered i); the negative is the other domain's features of the
    closest *other* image of the batch. Both arrangements (anchor real, anchor rendered) are
    used and the larger taken per sample::

        max(relu(m + d(r_i, s_i) - min_{j != i} d(r_i, s_j)),
            relu(m + d(s_i, r_i) - min_{j != i} d(s_i, r_j)))

    with ``d`` the cosine distance of :func:`feature_distance` (in ``[0, 2]``, so the margin
    ``m`` has the same meaning at any feature scale). Needs ``B >= 2``. With
    ``return_stats`` returns ``(loss, stats)``, ``stats`` holding ``triplet_active`` (the share
    of samples whose triplet is active, loss > 0), ``triplet_d_pos`` and ``triplet_d_neg``
    (mean positive and hardest-negative distances)."""
    b = real.shape[0]
    if b < 2:
        raise ShapeError(f"real: triplet_loss needs a batch of at least 2 (negatives come from "
                         f"it), got shape {tuple(real.shape)}")
    # d[i, j] = d(real_i, rendered_j), every pair of the batch.
    d = feature_distance(real[:, None], rendered[None, :])
    pos = d.diagonal()
    off = d + torch.eye(b, dtype=d.dtype, device=d.device) * 1e9
    neg_r = off.min(1).values   # anchor real i: closest rendered j != i
    neg_s = off.min(0).values   # anchor rendered i: closest real j != i
    per = torch.maximum(F.relu(margin + pos - neg_r), F.relu(margin + pos - neg_s))
    loss = per.mean()
    if return_stats:
        return loss, {"triplet_active": float((per.detach() > 0).double().mean()),
                      "triplet_d_pos": float(pos.detach().mean()),
                      "triplet_d_neg": float(torch.minimum(neg_r, neg_s).detach().mean())}
    return loss


def feature_loss(real: torch.Tensor, rendered: torch.Tensor) -> torch.Tensor:
    """Feature-metric distance (mean squared difference), PMNet_ud's L_image at batch 1."""
    return (real - rendered).pow(2).mean()


def posemap_loss(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """L_posemap: ``1 - cos`` between PoseMaps ``[B, h, w, C]`` along the channels, averaged
    over the cells."""
    return (1.0 - F.cosine_similarity(a, b, dim=-1, eps=1e-8)).mean()


def posemap_l2_loss(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """L2 between PoseMaps (L_rvs's PoseMap term): mean squared difference."""
    return F.mse_loss(a, b)
