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
    "CheckpointMismatchError",
    "DatasetError",
    "PmFileNotFoundError",
    "TorchError",
    "InternalError",
    "UnsupportedError",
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


class CheckpointMismatchError(CheckpointError):
    """A readable checkpoint that does not match what it is loaded into: missing, unexpected,
    mis-shaped or mis-typed tensors, optimizers whose parameter groups differ, or a valid
    safetensors file that is not a pmrs checkpoint of this format. The file itself is intact
    (``--resume`` leaves it in place, unlike an unreadable one)."""


class DatasetError(PmError):
    """A dataset is malformed (the message names the file and line)."""


class PmFileNotFoundError(PmError, FileNotFoundError):
    """A file pmrs needs does not exist (also a built-in ``FileNotFoundError``)."""


class TorchError(PmError, RuntimeError):
    """libtorch reported an error."""


class InternalError(PmError, RuntimeError):
    """A bug in pmrs (a Rust panic caught at the boundary). Please report it."""


class UnsupportedError(PmError, NotImplementedError):
    """An operation the chosen backend does not provide (e.g. a double backward through
    ``composite(..., backend="fused")``); the message names the alternative."""


def check_int(name: str, value, minimum: int | None = None, *, optional: bool = False):
    """An integer argument, checked before it reaches Rust (where a negative or huge value
    would raise a bare OverflowError): ``ArgumentTypeError`` for a non-int (bools included),
    ``InvalidValueError`` below ``minimum`` or beyond 64 bits; ``None`` passes when
    ``optional``."""
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, int):
        raise ArgumentTypeError(f"{name}: expected an int, got {type(value).__name__}")
    if minimum is not None and value < minimum:
        raise InvalidValueError(f"{name}: expected an int >= {minimum}, got {value}")
    if value >= 2**63:
        raise InvalidValueError(f"{name}: expected an int below 2^63, got {value}")
    return value
