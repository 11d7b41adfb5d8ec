"""APRNet / PMNet: the absolute pose regressor (``pm-apr``'s ``apr`` module) and its losses.

:class:`AprNet` is a VGG-16 backbone (torchvision parameter names, ImageNet normalisation
inside) with a pose head (global average pool, linear 512 -> 12: a row-major 3x4 ``c2w``
``[R | t]`` in the NeRF world) and DFNet's multi-scale feature extractor (hypercolumns at
conv1_2, conv3_3 and conv5_3 through adaptation blocks). Images are ``[B, H, W, 3]`` floats in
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

__all__ = ["AprNet", "AprOutput", "pose_loss", "triplet_loss", "posemap_loss",
           "posemap_l2_loss", "feature_loss", "pose12_to_c2w"]


class AprOutput(NamedTuple):
    pose: torch.Tensor
    """``[B, 12]``: row-major 3x4 ``c2w`` ``[R | t]`` (rotation not orthonormalised)."""
    features: torch.Tensor | None
    """DFNet features ``[B, 3, C, h, w]`` (levels conv1_2, conv3_3, conv5_3), when asked."""


class AprNet:
    """The APR network (see the module docs). Keyword arguments: ``feature_dim`` (channels of
    each feature level, 128), ``adapt_hidden`` (64), ``feature_stride`` (features at the
    conv1_2 resolution divided by this), ``dtype``, ``device``. Weights are drawn from torch's
    global generator (seed it for reproducible initialisation)."""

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
                 features: bool = False) -> AprOutput:
        """Poses (and DFNet features) of images ``[B, H, W, 3]`` in ``[0, 1]``. ``train``
        selects batch-norm's training mode (batch statistics, running averages updated)."""
        pose, feats = self._m.forward(images, train=train, features=features)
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


def _dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a - b).pow(2).flatten(1).mean(1)


def triplet_loss(real: torch.Tensor, rendered: torch.Tensor, margin: float = 1.0) -> torch.Tensor:
    """L_image, DFNet's triplet loss on features ``[B, L, C, h, w]`` of real images and of
    NeRF renders at the same poses: the positive pair is (real i, rendered i), the negative is
    the other domain's features of image ``i + 1`` (another image of the batch). Of the two
    arrangements (anchor real / anchor rendered) the hardest is taken per sample:
    ``max(relu(m + d(r_i, s_i) - d(r_i, s_{i+1})), relu(m + d(s_i, r_i) - d(s_i, r_{i+1})))``
    with ``d`` the mean squared difference. Needs ``B >= 2``."""
    if real.shape[0] < 2:
        raise ValueError("triplet_loss: needs a batch of at least 2 (negatives come from it)")
    neg_s = rendered.roll(-1, 0)
    neg_r = real.roll(-1, 0)
    pos = _dist(real, rendered)
    a = F.relu(margin + pos - _dist(real, neg_s))
    b = F.relu(margin + pos - _dist(rendered, neg_r))
    return torch.maximum(a, b).mean()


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
