"""Training checkpoints of NeRF / APR runs: one safetensors file per checkpoint.

Format (``pmrs_format = "pmrs-checkpoint-1"``)
------------------------------------------------
A checkpoint is a single `safetensors <https://huggingface.co/docs/safetensors>`_ file.

Tensors (all stored detached, contiguous, on the CPU, with their dtype preserved):

* ``model/<name>`` -- the model tensors (parameters, buffers, ...), by the caller's names.
* ``optim/<optimizer name>/<param index>/<state key>`` -- the tensor entries of an
  optimizer's per-parameter state, e.g. ``optim/nerf/3/exp_avg``, ``optim/nerf/3/exp_avg_sq``
  and ``optim/nerf/3/step`` for Adam (``step`` is a 0-d float32 tensor in torch 2.x and is
  kept bit-exact). ``<param index>`` is the index used by ``Optimizer.state_dict()``: the
  position of the parameter in the concatenation of the param groups' ``params`` lists.
* ``optim/<optimizer name>/groups/<group index>/<key>`` -- tensor-valued hyper-parameters of
  a param group (e.g. a tensor ``lr``), rare.

Metadata (the safetensors header's ``str -> str`` map):

* ``pmrs_format`` -- the literal string ``pmrs-checkpoint-1``.
* ``state`` -- JSON of the caller's training state (step counters, configuration, RNG seeds,
  ...). It must be JSON-serialisable; it comes back as :func:`json.loads` gives it (tuples
  become lists, non-string dict keys become strings).
* ``optim/<optimizer name>`` -- JSON object ``{"param_groups": [...], "state": {...}}``: the
  optimizer's param groups without their tensor-valued entries (``params`` are index lists,
  as in ``Optimizer.state_dict()``) and the non-tensor per-parameter state entries, keyed by
  the parameter index as a string. Optimizer names must not contain ``/``.

Files are written atomically: to a temporary file in the target directory, flushed and
``fsync``-ed, then moved over the target with :func:`os.replace`. A failed save leaves no
temporary file behind and an existing checkpoint untouched.

Run layout: numbered checkpoints live in ``<run_dir>/checkpoints/step-<step>.safetensors``
(``step`` zero-padded to 8 digits, see :func:`checkpoint_path`), optionally next to a
``last.safetensors``; :func:`latest_checkpoint` picks the newest and
:func:`prune_checkpoints` removes old numbered ones.

Example::

    tensors = dict(model.named_parameters()) | dict(model.named_buffers())
    save_checkpoint(checkpoint_path(run_dir, step), tensors, {"adam": adam}, {"global_step": step})
    ...
    path = latest_checkpoint(run_dir)
    if path is not None:
        state = load_checkpoint(path, tensors, {"adam": adam})
        step = state["global_step"]
"""

from __future__ import annotations

import contextlib
import copy
import errno
import json
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save as _st_save

from ..errors import (ArgumentTypeError, CheckpointError, CheckpointMismatchError, ConfigError,
                      InvalidValueError,
                      PmFileNotFoundError)
from ..run import write_atomic

__all__ = [
    "FORMAT",
    "CHECKPOINT_DIR",
    "LAST_NAME",
    "save_checkpoint",
    "load_checkpoint",
    "read_tensors",
    "read_names",
    "read_state",
    "checkpoint_path",
    "latest_checkpoint",
    "prune_checkpoints",
]

FORMAT = "pmrs-checkpoint-1"
"""Value of the ``pmrs_format`` metadata entry written by this module."""

CHECKPOINT_DIR = "checkpoints"
"""Sub-directory of a run directory that holds its checkpoints."""

LAST_NAME = "last.safetensors"
"""File name of the optional un-numbered "most recent" checkpoint of a run."""

_MODEL = "model/"
_OPTIM = "optim/"
_GROUPS = "groups"
_STEP_RE = re.compile(r"^step-(\d{8,})\.safetensors$")
_LIST_MAX = 5


# ----------------------------------------------------------------------------- helpers


def _as_path(path: str | os.PathLike[str]) -> Path:
    if not isinstance(path, (str, os.PathLike)):
        raise ArgumentTypeError(f"path: expected a str or os.PathLike, got {type(path).__name__}")
    return Path(os.fspath(path))


def _names(names: list[str]) -> str:
    """``a, b, c, d, e and 3 more``."""
    shown = ", ".join(repr(n) for n in names[:_LIST_MAX])
    if len(names) > _LIST_MAX:
        shown += f" and {len(names) - _LIST_MAX} more"
    return shown


def _to_cpu(t: torch.Tensor) -> torch.Tensor:
    # Always a fresh, contiguous CPU copy: safetensors refuses tensors that share storage
    # (tied weights, views of one another), and the copy cannot alias the live tensor.
    return t.detach().to(device="cpu", copy=True, memory_format=torch.contiguous_format)


def _check_tensor(what: str, t: object) -> torch.Tensor:
    if not isinstance(t, torch.Tensor):
        raise ArgumentTypeError(f"{what}: expected a torch.Tensor, got {type(t).__name__}")
    if t.layout != torch.strided:
        raise ArgumentTypeError(f"{what}: only dense (strided) tensors can be saved, got {t.layout}")
    return t


def _json_dumps(what: str, path: Path, value: Any) -> str:
    try:
        return json.dumps(value, ensure_ascii=False)
    except (TypeError, ValueError) as err:
        raise CheckpointError(
            f"cannot write checkpoint {path}: {what} is not JSON-serialisable: {err}"
        ) from err


def _json_loads(what: str, path: Path, text: str) -> Any:
    try:
        return json.loads(text)
    except ValueError as err:
        raise CheckpointError(f"checkpoint {path}: metadata entry {what!r} is not valid JSON: {err}") from err


def _serialise_optimizer(
    name: str, optimizer: torch.optim.Optimizer, path: Path
) -> tuple[dict[str, torch.Tensor], str]:
    if not isinstance(name, str) or not name or "/" in name:
        raise ArgumentTypeError(f"optimizers: names must be non-empty strings without '/', got {name!r}")
    if not isinstance(optimizer, torch.optim.Optimizer):
        raise ArgumentTypeError(
            f"optimizers[{name!r}]: expected a torch.optim.Optimizer, got {type(optimizer).__name__}"
        )
    sd = optimizer.state_dict()
    prefix = f"{_OPTIM}{name}/"
    tensors: dict[str, torch.Tensor] = {}
    groups: list[dict[str, Any]] = []
    for gi, group in enumerate(sd["param_groups"]):
        plain: dict[str, Any] = {}
        for key, value in group.items():
            if isinstance(value, torch.Tensor):
                tensors[f"{prefix}{_GROUPS}/{gi}/{key}"] = _to_cpu(_check_tensor(f"{name}.{key}", value))
            else:
                plain[key] = value
        groups.append(plain)
    state: dict[str, dict[str, Any]] = {}
    for index, entries in sd["state"].items():
        plain = {}
        for key, value in entries.items():
            if isinstance(value, torch.Tensor):
                what = f"optimizer {name!r} state {index}/{key}"
                tensors[f"{prefix}{index}/{key}"] = _to_cpu(_check_tensor(what, value))
            else:
                plain[key] = value
        if plain:
            state[str(index)] = plain
    meta = _json_dumps(f"optimizer {name!r}", path, {"param_groups": groups, "state": state})
    return tensors, meta




class _Reader:
    """An open, validated checkpoint: keys, metadata, lazy tensor access (on the CPU)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = _as_path(path)
        if not self.path.exists():
            raise PmFileNotFoundError(
                errno.ENOENT, f"checkpoint not found: {self.path}", str(self.path)
            )
        if not self.path.is_file():
            raise CheckpointError(f"checkpoint {self.path} is not a regular file")
        try:
            # safe_open only reads the header now; tensors are read on get_tensor.
            self._file = safe_open(str(self.path), framework="pt", device="cpu")
            metadata = self._file.metadata()
            self.keys: list[str] = list(self._file.keys())
        except FileNotFoundError as err:  # removed between the check and the open
            raise PmFileNotFoundError(
                errno.ENOENT, f"checkpoint not found: {self.path}", str(self.path)
            ) from err
        except Exception as err:  # SafetensorError, OSError, ...
            raise CheckpointError(
                f"checkpoint {self.path} is not a valid safetensors file: {err}"
            ) from err
        self.metadata: dict[str, str] = dict(metadata or {})
        fmt = self.metadata.get("pmrs_format")
        problem = None
        if fmt is None:
            problem = f"checkpoint {self.path} is not a pmrs checkpoint: no 'pmrs_format' in its metadata"
        elif fmt != FORMAT:
            problem = f"checkpoint {self.path} has an unsupported format {fmt!r} (expected {FORMAT!r})"
        if problem is not None:
            self.close()
            # A valid safetensors file, only not one this version reads: intact, not corrupt.
            raise CheckpointMismatchError(problem)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._file.__exit__(None, None, None)

    def __enter__(self) -> _Reader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def tensor(self, key: str) -> torch.Tensor:
        try:
            return self._file.get_tensor(key)
        except Exception as err:
            raise CheckpointError(f"checkpoint {self.path}: cannot read tensor {key!r}: {err}") from err

    def model_names(self) -> list[str]:
        return [k[len(_MODEL):] for k in self.keys if k.startswith(_MODEL)]

    def state(self) -> dict[str, Any]:
        text = self.metadata.get("state")
        if text is None:
            raise CheckpointError(f"checkpoint {self.path}: no 'state' in its metadata")
        state = _json_loads("state", self.path, text)
        if not isinstance(state, dict):
            raise CheckpointError(
                f"checkpoint {self.path}: metadata 'state' is a JSON {type(state).__name__}, expected an object"
            )
        return state

    def optimizer_names(self) -> list[str]:
        return [k[len(_OPTIM):] for k in self.metadata if k.startswith(_OPTIM)]


def _optimizer_state_dict(
    reader: _Reader, name: str, optimizer: torch.optim.Optimizer
) -> dict[str, Any]:
    """Rebuild ``optimizer``'s state_dict from the checkpoint, checking the group layout."""
    path = reader.path
    if not isinstance(optimizer, torch.optim.Optimizer):
        raise ArgumentTypeError(
            f"optimizers[{name!r}]: expected a torch.optim.Optimizer, got {type(optimizer).__name__}"
        )
    text = reader.metadata.get(f"{_OPTIM}{name}")
    if text is None:
        have = reader.optimizer_names()
        raise CheckpointMismatchError(
            f"checkpoint {path} has no optimizer {name!r} "
            f"(it has: {_names(have) if have else 'none'})"
        )
    meta = _json_loads(f"{_OPTIM}{name}", path, text)
    try:
        groups: list[dict[str, Any]] = [dict(g) for g in meta["param_groups"]]
        plain_state: dict[str, dict[str, Any]] = dict(meta.get("state", {}))
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"checkpoint {path}: optimizer {name!r} metadata is malformed: {err}") from err

    current = optimizer.param_groups
    saved_sizes = [len(g.get("params", [])) for g in groups]
    current_sizes = [len(g["params"]) for g in current]
    if saved_sizes != current_sizes:
        raise CheckpointMismatchError(
            f"checkpoint {path}: optimizer {name!r} param groups do not match: "
            f"expected group sizes {current_sizes}, found {saved_sizes}"
        )

    state: dict[int, dict[str, Any]] = {}
    prefix = f"{_OPTIM}{name}/"
    try:
        for index, entries in plain_state.items():
            state.setdefault(int(index), {}).update(entries)
        for key in reader.keys:
            if not key.startswith(prefix):
                continue
            head, _, entry = key[len(prefix):].partition("/")
            if head == _GROUPS:
                gi_text, _, group_key = entry.partition("/")
                groups[int(gi_text)][group_key] = reader.tensor(key)
            else:
                state.setdefault(int(head), {})[entry] = reader.tensor(key)
    except (ValueError, IndexError, TypeError, AttributeError) as err:
        raise CheckpointError(f"checkpoint {path}: optimizer {name!r} entries are malformed: {err}") from err

    # JSON turns tuples (Adam's betas, ...) into lists; give back the current container type.
    for saved, live in zip(groups, current):
        for key, value in saved.items():
            if isinstance(value, list) and isinstance(live.get(key), tuple):
                saved[key] = tuple(value)
    return {"state": state, "param_groups": groups}


# ----------------------------------------------------------------------------- public API


def save_checkpoint(
    path: str | os.PathLike[str],
    tensors: Mapping[str, torch.Tensor],
    optimizers: Mapping[str, torch.optim.Optimizer] | None = None,
    state: Mapping[str, Any] | None = None,
) -> None:
    """Write a checkpoint to ``path`` atomically (parent directories are created).

    Args:
        path: the checkpoint file (conventionally ``*.safetensors``).
        tensors: model tensors by name (e.g. ``dict(model.named_parameters())``); saved
            detached, contiguous, on the CPU, dtype preserved.
        optimizers: optimizers by name (no ``/`` in names); their full state is saved.
        state: JSON-serialisable training state (step counters, configuration, seeds, ...).

    Raises:
        pmrs.ArgumentTypeError: a value is not a tensor / optimizer, or a name is invalid.
        pmrs.CheckpointError: ``state`` is not JSON-serialisable, or writing failed; an
            existing file at ``path`` is then left untouched.
    """
    path = _as_path(path)
    if not isinstance(tensors, Mapping):
        raise ArgumentTypeError(f"tensors: expected a mapping of name -> tensor, got {type(tensors).__name__}")
    flat: dict[str, torch.Tensor] = {}
    for name, t in tensors.items():
        if not isinstance(name, str):
            raise ArgumentTypeError(f"tensors: names must be strings, got {name!r}")
        flat[_MODEL + name] = _to_cpu(_check_tensor(f"tensors[{name!r}]", t))
    metadata = {
        "pmrs_format": FORMAT,
        "state": _json_dumps("state", path, dict(state or {})),
    }
    for name, optimizer in (optimizers or {}).items():
        optim_tensors, optim_meta = _serialise_optimizer(name, optimizer, path)
        flat.update(optim_tensors)
        metadata[f"{_OPTIM}{name}"] = optim_meta
    try:
        data = _st_save(flat, metadata=metadata)
    except Exception as err:
        raise CheckpointError(f"cannot serialise checkpoint {path}: {err}") from err
    try:
        write_atomic(path, data)
    except OSError as err:
        raise CheckpointError(f"cannot write checkpoint {path}: {err}") from err


def load_checkpoint(
    path: str | os.PathLike[str],
    tensors: Mapping[str, torch.Tensor] | None = None,
    optimizers: Mapping[str, torch.optim.Optimizer] | None = None,
    *,
    strict: bool = True,
) -> dict[str, Any]:
    """Restore a checkpoint in place and return its training ``state``.

    Model tensors are copied into the given ``tensors`` (under ``torch.no_grad()``, onto each
    target's device), so parameters held by an optimizer stay the same objects. Optimizers get
    ``load_state_dict`` with the saved state, matched to their current params by index.
    Everything is validated before anything is modified.

    Args:
        path: the checkpoint file.
        tensors: the live model tensors by name, or None to restore no model tensors.
        optimizers: live optimizers by name, each must be present in the checkpoint.
        strict: if True, missing or unexpected names and shape or dtype mismatches are
            errors; if False, only the names present on both sides are loaded (dtype
            mismatches are cast by ``copy_``; shape mismatches are still errors).

    Returns:
        The training state saved with the checkpoint.

    Raises:
        pmrs.PmFileNotFoundError: ``path`` does not exist.
        pmrs.CheckpointError: the file cannot be read; its subclass
            pmrs.CheckpointMismatchError: it reads but is not a pmrs checkpoint of this format
            or does not match the model / optimizers (the message names the file and the
            offending tensors).
    """
    with _Reader(path) as reader:
        state = reader.state()

        copies: list[tuple[torch.Tensor, torch.Tensor]] = []
        if tensors is not None:
            saved = reader.model_names()
            saved_set = set(saved)
            missing = [n for n in tensors if n not in saved_set]
            unexpected = [n for n in saved if n not in tensors]
            problems: list[str] = []
            if strict and missing:
                problems.append(f"missing tensors {_names(missing)}")
            if strict and unexpected:
                problems.append(f"unexpected tensors {_names(unexpected)}")
            shape_bad: list[str] = []
            dtype_bad: list[str] = []
            for name, target in tensors.items():
                if name not in saved_set:
                    continue
                target = _check_tensor(f"tensors[{name!r}]", target)
                source = reader.tensor(_MODEL + name)
                if source.shape != target.shape:
                    shape_bad.append(f"{name!r} (expected {list(target.shape)}, found {list(source.shape)})")
                elif strict and source.dtype != target.dtype:
                    dtype_bad.append(f"{name!r} (expected {target.dtype}, found {source.dtype})")
                else:
                    copies.append((target, source))
            for kind, items in (("shape mismatch", shape_bad), ("dtype mismatch", dtype_bad)):
                if items:
                    more = f" and {len(items) - _LIST_MAX} more" if len(items) > _LIST_MAX else ""
                    problems.append(f"{kind} for {', '.join(items[:_LIST_MAX])}{more}")
            if problems:
                raise CheckpointMismatchError(
                    f"checkpoint {reader.path} does not match the model: " + "; ".join(problems)
                )

        optim_dicts = [
            (name, optimizer, _optimizer_state_dict(reader, name, optimizer))
            for name, optimizer in (optimizers or {}).items()
        ]

        # The optimizers first, each with its state kept to put back should a later one fail
        # (torch validates a state dict only as it loads it, e.g. another optimizer type's):
        # nothing is modified unless everything loads.
        kept: list[tuple[torch.optim.Optimizer, dict[str, Any]]] = []
        for name, optimizer, sd in optim_dicts:
            kept.append((optimizer, copy.deepcopy(optimizer.state_dict())))
            try:
                optimizer.load_state_dict(sd)
            except (ValueError, KeyError, TypeError, RuntimeError) as err:
                for loaded, before in reversed(kept):
                    loaded.load_state_dict(before)
                raise CheckpointMismatchError(
                    f"checkpoint {reader.path}: cannot restore optimizer {name!r}: {err}"
                ) from err
        with torch.no_grad():
            for target, source in copies:
                target.copy_(source)
        return state


def read_tensors(path: str | os.PathLike[str]) -> dict[str, torch.Tensor]:
    """The model tensors of a checkpoint, by name (without the ``model/`` prefix), on the CPU.

    Raises:
        pmrs.PmFileNotFoundError: ``path`` does not exist.
        pmrs.CheckpointError: the file is not a pmrs checkpoint.
    """
    with _Reader(path) as reader:
        return {name: reader.tensor(_MODEL + name) for name in reader.model_names()}


def read_names(path: str | os.PathLike[str]) -> list[str]:
    """The names of a checkpoint's model tensors (without the ``model/`` prefix), read from
    the file's header only, as :func:`read_tensors` would key them.

    Raises:
        pmrs.PmFileNotFoundError: ``path`` does not exist.
        pmrs.CheckpointError: the file is not a pmrs checkpoint.
    """
    with _Reader(path) as reader:
        return reader.model_names()


def read_state(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The training state of a checkpoint (reads only the file's header).

    Raises:
        pmrs.PmFileNotFoundError: ``path`` does not exist.
        pmrs.CheckpointError: the file is not a pmrs checkpoint.
    """
    with _Reader(path) as reader:
        return reader.state()


def checkpoint_path(run_dir: str | os.PathLike[str], step: int) -> Path:
    """``<run_dir>/checkpoints/step-<step, zero-padded to 8 digits>.safetensors``."""
    if isinstance(step, bool) or not isinstance(step, int):
        raise ArgumentTypeError(f"step: expected an int, got {type(step).__name__}")
    if step < 0:
        raise InvalidValueError(f"step: expected a non-negative int, got {step}")
    return _as_path(run_dir) / CHECKPOINT_DIR / f"step-{step:08d}.safetensors"


def _numbered(run_dir: str | os.PathLike[str]) -> list[tuple[int, Path]]:
    """The numbered checkpoints of a run, oldest first."""
    directory = _as_path(run_dir) / CHECKPOINT_DIR
    if not directory.is_dir():
        return []
    found = []
    for entry in directory.iterdir():
        match = _STEP_RE.match(entry.name)
        if match and entry.is_file():
            found.append((int(match.group(1)), entry))
    found.sort()
    return found


def _last_step(path: Path) -> int | None:
    """``state["global_step"]`` (else ``state["step"]``) of ``last.safetensors``, if readable."""
    try:
        state = read_state(path)
    except (CheckpointError, OSError):
        return None
    for key in ("global_step", "step"):
        value = state.get(key)
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    return None


def latest_checkpoint(run_dir: str | os.PathLike[str]) -> Path | None:
    """The newest checkpoint of a run, or None if it has none.

    Numbered checkpoints (``step-XXXXXXXX.safetensors``) are ranked by the step in their
    name. ``last.safetensors``, if present, is ranked by its state's ``"global_step"`` (or,
    failing that, ``"step"``) entry and wins ties; if it has neither entry (or cannot be
    read) it ranks below every numbered checkpoint, so it is returned only when there is no
    numbered one. Temporary files of interrupted saves are ignored.
    """
    numbered = _numbered(run_dir)
    best: Path | None = numbered[-1][1] if numbered else None
    last = _as_path(run_dir) / CHECKPOINT_DIR / LAST_NAME
    if last.is_file():
        step = _last_step(last)
        if best is None or (step is not None and step >= numbered[-1][0]):
            best = last
    return best


def prune_checkpoints(run_dir: str | os.PathLike[str], keep: int) -> list[Path]:
    """Remove all but the newest ``keep`` numbered checkpoints of a run.

    ``last.safetensors`` and any other file are left alone. Returns the removed paths,
    oldest first.
    """
    if isinstance(keep, bool) or not isinstance(keep, int):
        raise ArgumentTypeError(f"keep: expected an int, got {type(keep).__name__}")
    if keep < 0:
        raise InvalidValueError(f"keep: expected a non-negative int, got {keep}")
    numbered = _numbered(run_dir)
    doomed = [p for _, p in numbered[: max(len(numbered) - keep, 0)]]
    for p in doomed:
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
    return doomed


def remove_temporaries(run_dir: str | os.PathLike[str]) -> list[Path]:
    """Remove the temporary files that interrupted saves left in a run's checkpoint folder
    (``.<name>.*.tmp``; a save writes one, then renames it). Call it only when no save of
    this run is in progress (e.g. when resuming). Returns the removed paths."""
    directory = _as_path(run_dir) / CHECKPOINT_DIR
    if not directory.is_dir():
        return []
    gone = []
    for entry in directory.iterdir():
        if entry.name.startswith(".") and entry.name.endswith(".tmp") and entry.is_file():
            with contextlib.suppress(FileNotFoundError):
                entry.unlink()
                gone.append(entry)
    return sorted(gone)


def resume_checkpoint(run_dir: str | os.PathLike[str], tensors: Mapping[str, Any],
                      optimizers: Mapping[str, Any] | None = None, *,
                      missing_ok: bool = False) -> tuple[Path | None, dict]:
    """Load the newest *readable* checkpoint of a run, for ``--resume``: the temporaries of
    interrupted saves are removed first; a checkpoint that cannot be read (truncated or
    corrupt) is renamed to ``<name>.corrupt`` with a warning and the one before it is tried.
    A readable checkpoint that does not match ``tensors`` / ``optimizers`` (another model or
    configuration wrote it) is an error, and every file is left as it is: the older
    checkpoints of the same run would not match either.

    Returns:
        ``(path, state)`` of the checkpoint loaded into ``tensors`` / ``optimizers``;
        ``(None, {})`` with ``missing_ok`` when there is none to read (a run stopped before
        its first checkpoint was complete), after a ``RuntimeWarning``.

    Raises:
        pmrs.ConfigError: the run has no readable checkpoint (and not ``missing_ok``), or its
            newest readable one does not match the model (the message names the file and the
            tensors).
    """
    import warnings

    remove_temporaries(run_dir)
    first = latest_checkpoint(run_dir)
    order = [] if first is None else [first]
    order += [p for _, p in reversed(_numbered(run_dir)) if p != first]
    skipped = []
    for path in order:
        try:
            return path, load_checkpoint(path, tensors, optimizers)
        except CheckpointMismatchError as e:
            raise ConfigError(
                f"resume: {e}; the run directory's checkpoints were written by another model "
                f"or configuration (left as they are): resume with the configuration that "
                f"wrote them, or start a fresh run directory") from e
        except CheckpointError as e:
            bad = path.with_name(path.name + ".corrupt")
            with contextlib.suppress(OSError):
                os.replace(path, bad)
            warnings.warn(f"resume: {path} cannot be read ({e}); moved to {bad.name}, trying "
                          "the checkpoint before it", RuntimeWarning, stacklevel=2)
            skipped.append(path.name)
    where = _as_path(run_dir) / CHECKPOINT_DIR
    extra = f" (unreadable: {', '.join(skipped)})" if skipped else ""
    if missing_ok:
        warnings.warn(f"resume: no readable checkpoint in {where}{extra}; starting from step 0",
                      RuntimeWarning, stacklevel=2)
        return None, {}
    raise ConfigError(f"resume: no readable checkpoint in {where}{extra}")
