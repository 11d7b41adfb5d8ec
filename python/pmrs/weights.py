"""Pretrained backbone weights for the APR network (APRNet): import and load.

The APR's VGG-16 backbone carries torchvision-compatible parameter names
(``features.0.weight`` ... ``features.28.bias``, see :data:`VGG16_FEATURES`), so the
ImageNet weights published with torchvision can be used as they are. **pmrs never downloads
weights**: fetch the file yourself (torchvision's ``vgg16-397923af.pth``, from its model zoo
or ``torch.hub``'s cache, ``~/.cache/torch/hub/checkpoints/``) and convert it once:

.. code-block:: console

    $ pmrs weights import-vgg16 vgg16-397923af.pth vgg16.safetensors

(or, from Python, ``pmrs.weights.import_vgg16("vgg16-397923af.pth", "vgg16.safetensors")``).
This keeps the 13 convolution layers (26 tensors, 14,714,688 parameters, float32) and drops
the classifier. Then point the APR configuration at the result:

.. code-block:: toml

    backbone_weights = "vgg16.safetensors"

and the backbone is initialised from it (:func:`load_backbone_into`) before training.

Accepted sources:

* ``.pth`` / ``.pt`` -- read with ``torch.load(..., weights_only=True)``: a plain state dict
  (``torchvision.models.vgg16().state_dict()``), or a dict wrapping one under
  ``"state_dict"`` or ``"model"``. Names may carry a ``module.`` (``DataParallel``),
  ``backbone.`` or ``vgg.`` prefix. Pickled whole models are refused (save their
  ``state_dict()`` instead).
* ``.safetensors`` -- the same names, any floating dtype (converted to float32).

``vgg16_bn`` (VGG-16 with batch normalisation) is *not* supported: its layers are laid out
differently (``features.1`` is a batch-norm layer, the convolutions sit at other indices)
and the APR expects plain VGG-16.

The output is a pmrs checkpoint (:mod:`pmrs.nerf.checkpoint`) holding the tensors under
``model/features.*`` and the state ``{"kind": "vgg16-backbone", "source": ...,
"format": "torchvision"}``.
"""

from __future__ import annotations

import errno
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from .errors import ArgumentTypeError, CheckpointError, ConfigError, PmFileNotFoundError
from .nerf.checkpoint import read_tensors, save_checkpoint

__all__ = ["VGG16_FEATURES", "VGG16_PARAMETERS", "import_vgg16", "load_backbone_into"]


def _vgg16_features() -> dict[str, tuple[int, ...]]:
    # (features index, in channels, out channels) of torchvision's VGG-16 ("D") convolutions.
    layers = [
        (0, 3, 64), (2, 64, 64),
        (5, 64, 128), (7, 128, 128),
        (10, 128, 256), (12, 256, 256), (14, 256, 256),
        (17, 256, 512), (19, 512, 512), (21, 512, 512),
        (24, 512, 512), (26, 512, 512), (28, 512, 512),
    ]  # fmt: skip
    out: dict[str, tuple[int, ...]] = {}
    for index, cin, cout in layers:
        out[f"features.{index}.weight"] = (cout, cin, 3, 3)
        out[f"features.{index}.bias"] = (cout,)
    return out


VGG16_FEATURES: dict[str, tuple[int, ...]] = _vgg16_features()
"""The 26 backbone tensors of the APR (torchvision VGG-16 names) and their shapes."""

VGG16_PARAMETERS: int = sum(
    int(torch.Size(shape).numel()) for shape in VGG16_FEATURES.values()
)
"""Number of parameters of the backbone (14,714,688)."""

_TORCH_SUFFIXES = (".pth", ".pt")
_SAFETENSORS_SUFFIXES = (".safetensors",)
_ACCEPTED = _TORCH_SUFFIXES + _SAFETENSORS_SUFFIXES
_PREFIXES = ("module.", "backbone.", "vgg.")
_WRAPPERS = ("state_dict", "model")
_BN_RE = re.compile(r"^features\.\d+\.(running_mean|running_var|num_batches_tracked)$")
_FEATURES_RE = re.compile(r"^features\.\d+\.")


def _as_path(what: str, path: object) -> Path:
    if not isinstance(path, (str, os.PathLike)):
        raise ArgumentTypeError(f"{what}: expected a str or os.PathLike, got {type(path).__name__}")
    return Path(os.fspath(path))


def _shape(t: object) -> str:
    return str(list(t.shape)) if isinstance(t, torch.Tensor) else f"a {type(t).__name__}, not a tensor"


def _strip(name: str) -> str:
    """``module.backbone.features.0.weight`` -> ``features.0.weight`` (prefixes in any order)."""
    changed = True
    while changed:
        changed = False
        for prefix in _PREFIXES:
            if name.startswith(prefix):
                name = name[len(prefix):]
                changed = True
    return name


def _read_source(src: Path) -> Mapping[str, Any]:
    suffix = src.suffix.lower()
    if suffix not in _ACCEPTED:
        raise ConfigError(
            f"import_vgg16: unsupported weights file suffix {src.suffix or '(none)'!r} of {src} "
            f"(accepted: {', '.join(_ACCEPTED)})"
        )
    if not src.exists():
        raise PmFileNotFoundError(errno.ENOENT, f"weights file not found: {src}", str(src))
    if not src.is_file():
        raise CheckpointError(f"weights file {src} is not a regular file")
    if suffix in _SAFETENSORS_SUFFIXES:
        from safetensors.torch import load_file

        try:
            return load_file(str(src), device="cpu")
        except Exception as err:  # SafetensorError, OSError, ...
            raise CheckpointError(f"weights file {src} is not a valid safetensors file: {err}") from err
    try:
        obj = torch.load(src, map_location="cpu", weights_only=True)
    except Exception as err:  # UnpicklingError (e.g. a pickled nn.Module), EOFError, ...
        raise CheckpointError(
            f"cannot read weights file {src} with torch.load(weights_only=True): {err} "
            "(expected a state dict, e.g. torchvision.models.vgg16().state_dict())"
        ) from err
    if isinstance(obj, Mapping):
        for key in _WRAPPERS:
            inner = obj.get(key)
            if isinstance(inner, Mapping):
                return inner
        return obj
    raise CheckpointError(
        f"weights file {src} holds a {type(obj).__name__}, expected a state dict "
        "(a mapping of parameter names to tensors)"
    )


def _backbone_tensors(src: Path, raw: Mapping[str, Any]) -> tuple[dict[str, torch.Tensor], int]:
    """The 26 VGG-16 conv tensors of a state dict (float32, contiguous) and the dropped count."""
    found: dict[str, Any] = {}
    origin: dict[str, str] = {}
    dropped = 0
    unexpected: list[str] = []
    bn: list[str] = []
    for key, value in raw.items():
        if not isinstance(key, str):
            dropped += 1
            continue
        name = _strip(key)
        if _BN_RE.match(name):
            bn.append(key)
        if name in VGG16_FEATURES:
            if name in found:
                raise CheckpointError(
                    f"weights file {src}: {origin[name]!r} and {key!r} both give {name!r}"
                )
            found[name] = value
            origin[name] = key
        else:
            dropped += 1
            if _FEATURES_RE.match(name):
                unexpected.append(key)
    # In vgg16_bn, features.1 is the first batch-norm layer; in VGG-16 it is a ReLU.
    bn += [k for k in unexpected if _strip(k) == "features.1.weight"]
    if bn:
        example = bn[0]
        raise CheckpointError(
            f"weights file {src} looks like a vgg16_bn state dict (batch-norm layers, e.g. "
            f"{example!r}); vgg16_bn differs from VGG-16 (its convolutions sit at other "
            "'features' indices, followed by batch norm) and is not supported: the APR "
            "expects torchvision's plain VGG-16 (torchvision.models.vgg16, e.g. vgg16-397923af.pth)"
        )

    missing = [n for n in VGG16_FEATURES if n not in found]
    bad = [
        f"{origin[n]!r} (expected {list(shape)}, found {_shape(found[n])})"
        for n, shape in VGG16_FEATURES.items()
        if n in found and (not isinstance(found[n], torch.Tensor) or tuple(found[n].shape) != shape)
    ]
    not_float = [
        f"{origin[n]!r} ({found[n].dtype})"
        for n in VGG16_FEATURES
        if n in found and isinstance(found[n], torch.Tensor) and not found[n].is_floating_point()
    ]
    problems = []
    if missing:
        problems.append(f"missing {len(missing)} tensor(s): {', '.join(missing)}")
    if bad:
        problems.append(f"mis-shaped tensor(s): {', '.join(bad)}")
    if not_float:
        problems.append(f"non-floating tensor(s): {', '.join(not_float)}")
    if problems:
        if unexpected:
            shown = ", ".join(repr(k) for k in unexpected[:5])
            more = f" and {len(unexpected) - 5} more" if len(unexpected) > 5 else ""
            problems.append(f"unexpected 'features' tensors: {shown}{more} (not a VGG-16?)")
        raise CheckpointError(
            f"weights file {src} is not a torchvision VGG-16 state dict: " + "; ".join(problems)
        )

    tensors = {
        n: found[n].detach().to(device="cpu", dtype=torch.float32).contiguous()
        for n in VGG16_FEATURES
    }
    return tensors, dropped


def import_vgg16(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> dict[str, Any]:
    """Convert torchvision VGG-16 weights ``src`` into a pmrs backbone checkpoint ``dst``.

    Args:
        src: a ``.pth`` / ``.pt`` (``torch.load``-able state dict) or ``.safetensors`` file
            with torchvision's VGG-16 names (``module.`` / ``backbone.`` / ``vgg.`` prefixes
            accepted, the classifier is dropped).
        dst: the checkpoint to write (conventionally ``*.safetensors``), atomically.

    Returns:
        ``{"tensors": 26, "dropped": <number of other entries dropped>, "parameters":
        14714688, "source": str(src), "destination": str(dst)}``.

    Raises:
        pmrs.PmFileNotFoundError: ``src`` does not exist.
        pmrs.ConfigError: ``src`` has an unsupported suffix.
        pmrs.CheckpointError: ``src`` cannot be read, is a ``vgg16_bn`` state dict, or lacks
            a backbone tensor or has one of the wrong shape (the message names them), or
            ``dst`` cannot be written.
    """
    src_path = _as_path("src", src)
    dst_path = _as_path("dst", dst)
    raw = _read_source(src_path)
    tensors, dropped = _backbone_tensors(src_path, raw)
    save_checkpoint(
        dst_path,
        tensors,
        state={"kind": "vgg16-backbone", "source": str(src), "format": "torchvision"},
    )
    return {
        "tensors": len(tensors),
        "dropped": dropped,
        "parameters": sum(t.numel() for t in tensors.values()),
        "source": str(src),
        "destination": str(dst),
    }


def load_backbone_into(
    params: Mapping[str, torch.Tensor], path: str | os.PathLike[str]
) -> int:
    """Copy the 26 VGG-16 backbone tensors of checkpoint ``path`` into ``params`` in place.

    ``path`` is a checkpoint written by :func:`import_vgg16` (or any pmrs checkpoint whose
    model tensors include the :data:`VGG16_FEATURES` names); ``params`` maps the APR's
    parameter names (e.g. ``dict(apr.named_parameters())``) to its live tensors, which must
    include those names. Everything is checked before anything is copied; the copies run
    under ``torch.no_grad()`` onto each target's device and dtype, so the parameters stay
    the same objects (optimizers holding them are unaffected). Other entries of ``params``
    are left alone.

    Returns:
        The number of tensors copied (26).

    Raises:
        pmrs.PmFileNotFoundError: ``path`` does not exist.
        pmrs.CheckpointError: ``path`` is not a pmrs checkpoint, lacks backbone tensors,
            ``params`` lacks them, or a shape differs (the message names them).
    """
    if not isinstance(params, Mapping):
        raise ArgumentTypeError(
            f"params: expected a mapping of name -> tensor, got {type(params).__name__}"
        )
    path = _as_path("path", path)
    saved = read_tensors(path)
    not_saved = [n for n in VGG16_FEATURES if n not in saved]
    not_in_model = [n for n in VGG16_FEATURES if n not in params]
    problems = []
    if not_saved:
        problems.append(f"missing from the checkpoint: {', '.join(not_saved)}")
    if not_in_model:
        problems.append(f"missing from the model: {', '.join(not_in_model)}")
    bad = []
    copies: list[tuple[torch.Tensor, torch.Tensor]] = []
    for name, shape in VGG16_FEATURES.items():
        if name in not_saved or name in not_in_model:
            continue
        target = params[name]
        if not isinstance(target, torch.Tensor):
            raise ArgumentTypeError(
                f"params[{name!r}]: expected a torch.Tensor, got {type(target).__name__}"
            )
        source = saved[name]
        if source.shape != target.shape:
            bad.append(
                f"{name!r} (model {list(target.shape)}, checkpoint {list(source.shape)})"
            )
        else:
            copies.append((target, source))
    if bad:
        problems.append(f"shape mismatch for {', '.join(bad)}")
    if problems:
        raise CheckpointError(
            f"cannot load the VGG-16 backbone from {path}: " + "; ".join(problems)
        )
    with torch.no_grad():
        for target, source in copies:
            target.copy_(source)
    return len(copies)
