"""pmrs: camera localization with neural volumetric pose features (PoseMap, DFNet).

The heavy lifting is in Rust (crates ``pm-render`` and ``pm-apr``) through libtorch; this
package is the Python face of it. Tensors cross the boundary without copies and keep their
autograd graph.
"""

from __future__ import annotations

# libtorch must be loaded (by torch itself) before the extension module that links it.
import torch

from . import errors
from ._core import __version__
from ._core import positional_encoding as _positional_encoding
from .errors import (
    ArgumentTypeError,
    CheckpointError,
    CheckpointMismatchError,
    ConfigError,
    DatasetError,
    DeviceError,
    DTypeError,
    InternalError,
    InvalidValueError,
    PmError,
    PmFileNotFoundError,
    ShapeError,
    TorchError,
    UnsupportedError,
)
from . import camera, data, metrics, retrieval, rvs, sampling, se3, synthetic
from . import apr, nerf, refine
from .localize import Localizer, Pose
from .compositing import Composited, composite

__all__ = [
    "__version__",
    "errors",
    "camera",
    "data",
    "sampling",
    "se3",
    "metrics",
    "rvs",
    "retrieval",
    "synthetic",
    "nerf",
    "apr",
    "refine",
    "Localizer",
    "Pose",
    "composite",
    "Composited",
    "positional_encoding",
    "PmError",
    "ArgumentTypeError",
    "ShapeError",
    "DTypeError",
    "DeviceError",
    "InvalidValueError",
    "ConfigError",
    "CheckpointError",
    "CheckpointMismatchError",
    "DatasetError",
    "PmFileNotFoundError",
    "TorchError",
    "InternalError",
    "UnsupportedError",
]


def positional_encoding(x: torch.Tensor, n_freqs: int, include_input: bool = True) -> torch.Tensor:
    """NeRF positional encoding of ``x`` ``[..., D]``.

    Returns ``[..., D * (2 * n_freqs + include_input)]`` laid out as
    ``[x, sin(2^0 x), cos(2^0 x), ..., sin(2^(L-1) x), cos(2^(L-1) x)]``.
    """
    return _positional_encoding(x, n_freqs, include_input)
