"""The ``pmrs`` exception hierarchy.

Every error raised by pmrs derives from :class:`PmError`. Each class also derives from the
built-in exception that fits, so ``except ValueError`` keeps working for callers who do not
know pmrs: a wrong shape is a ``ShapeError``, which is a ``PmError`` and a ``ValueError``.
Messages name the argument and what was expected, e.g.
``sigma: expected a 2-d tensor of shape [R, N], got shape [6]``.
"""

from __future__ import annotations

__all__ = [
    "PmError",
    "ArgumentTypeError",
    "ShapeError",
    "DTypeError",
    "DeviceError",
    "InvalidValueError",
    "ConfigError",
    "CheckpointError",
    "DatasetError",
    "PmFileNotFoundError",
    "TorchError",
    "InternalError",
]


class PmError(Exception):
    """Base class of every pmrs error."""


class ArgumentTypeError(PmError, TypeError):
    """An argument is of the wrong Python type (e.g. a list where a torch.Tensor is needed)."""


class ShapeError(PmError, ValueError):
    """A tensor has the wrong number of dimensions or mismatched sizes, or is empty."""


class DTypeError(PmError, TypeError):
    """A tensor has an unsupported dtype, or one that differs from its companions."""


class DeviceError(PmError, ValueError):
    """Tensors live on different devices, or on a device pmrs does not support."""


class InvalidValueError(PmError, ValueError):
    """A value is outside its domain: NaN or inf, a negative density, a non-rotation, ..."""


class ConfigError(PmError, ValueError):
    """A configuration value is invalid."""


class CheckpointError(PmError):
    """A checkpoint cannot be read or written, or does not match the model."""


class DatasetError(PmError):
    """A dataset is malformed (the message names the file and line)."""


class PmFileNotFoundError(PmError, FileNotFoundError):
    """A file pmrs needs does not exist (also a built-in ``FileNotFoundError``)."""


class TorchError(PmError, RuntimeError):
    """libtorch reported an error."""


class InternalError(PmError, RuntimeError):
    """A bug in pmrs (a Rust panic caught at the boundary). Please report it."""
