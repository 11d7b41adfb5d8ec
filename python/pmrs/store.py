"""Rows made on first read: decoded training images and NeRF renders, kept once per machine.

A :class:`LazyRows` holds ``n`` rows of one or more *fields* (e.g. an image ``[H, W, 3]``
uint8 and its histogram ``[bins]`` float32). A row is made (decoded, rendered) by the
``fill`` callable the first time a read asks for it, and kept; nothing is made before it is
read, so a 10k-frame dataset costs no decoding before training starts and a process decodes
only the frames its shares read.

Where the rows live:

- **One process** (no ``ctx``, or one rank): in the process's memory.
- **A distributed run** (:mod:`pmrs.distributed`): in one memory-mapped file per machine,
  shared by the machine's ranks. A row made by one rank is read by the others, so a machine
  decodes each frame once and keeps one copy, however many ranks it runs: memory per rank does
  not grow with the number of ranks. The file lies in ``cache_dir`` (``data.cache_dir``,
  default the system's temporary folder; use a local disk or ``/dev/shm``, not a network
  file system), is named by a token of the run (agreed by the ranks), the machine's host name
  and the field set, and is unlinked as soon as every rank has mapped it, so nothing is left
  behind when the run ends or is killed. Reads and fills take an exclusive ``flock`` on it, so
  a rank never reads a row another rank is writing (fills are deterministic, so a row made
  twice holds the same values).
- ``keep=False`` (``data.cache_images = false``): rows are made on every read and not kept
  (bounded memory, repeated decoding).

:meth:`LazyRows.reset` starts a new *generation* (the RVS pool's views after a refresh): rows
of an older generation count as missing. In a shared file the first rank to reset clears
the rows; the others see the generation already current and keep what has been made since.
"""

from __future__ import annotations

import fcntl
import math
import mmap
import os
import socket
import tempfile
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import torch

__all__ = ["LazyRows", "Field", "image_rows", "to_u8"]

_ALIGN = 64
_HEADER = 64  # int64 generation, then padding


def _aligned(n: int) -> int:
    return (n + _ALIGN - 1) // _ALIGN * _ALIGN


def _dtype_size(dtype: torch.dtype) -> int:
    return torch.empty((), dtype=dtype).element_size()


def to_u8(x: torch.Tensor) -> torch.Tensor:
    """Images in ``[0, 1]`` as uint8, rounded to the nearest of the 256 levels."""
    return (x * 255.0).round_().clamp_(0, 255).to(torch.uint8)


class LazyRows:
    """``n`` rows of ``fields`` (``name -> (row shape, dtype)``), each made by
    ``fill(indices) -> {name: tensor [len(indices), *shape]}`` when first read.

    ``fill`` receives the missing rows of a read in the order the read first names them (a
    read of ``[3, 1, 3]`` with none made fills ``[3, 1]``) and must return them in that
    order. ``ctx``: a :class:`pmrs.distributed.Context`; with several ranks the rows live in a
    file shared by the ranks of a machine (see the module docs), and the constructor is a
    collective call (every rank constructs the same rows in the same order)."""

    def __init__(self, n: int, fields: Mapping[str, tuple[Sequence[int], torch.dtype]],
                 fill: Callable[[list[int]], Mapping[str, torch.Tensor]], *,
                 name: str = "rows", ctx: Any = None, cache_dir: str | os.PathLike[str] | None
                 = None, keep: bool = True) -> None:
        self.n = int(n)
        self.fields = {k: (tuple(int(s) for s in shape), dtype)
                       for k, (shape, dtype) in fields.items()}
        self._fill = fill
        self.keep = keep
        self._fd: int | None = None
        self._mm: mmap.mmap | None = None
        self.path: Path | None = None
        shared = keep and ctx is not None and getattr(ctx, "active", False) and self.n > 0
        if shared:
            self._map_shared(name, ctx, cache_dir)
        else:
            self._gen = torch.zeros(1, dtype=torch.int64)
            self._ready = torch.zeros(self.n if keep else 0, dtype=torch.uint8)
            self._data = {k: torch.empty((self.n if keep else 0, *shape), dtype=dtype)
                          for k, (shape, dtype) in self.fields.items()}

    # -- layout ----------------------------------------------------------------------------
    def _layout(self) -> tuple[int, dict[str, int]]:
        off = _HEADER + _aligned(self.n)
        offsets = {}
        for k, (shape, dtype) in self.fields.items():
            offsets[k] = off
            off += _aligned(self.n * math.prod(shape) * _dtype_size(dtype))
        return off, offsets

    def _map_shared(self, name: str, ctx: Any, cache_dir) -> None:
        size, offsets = self._layout()
        token = ctx.gather(uuid.uuid4().hex[:16])[0]  # rank 0's token, the same on every rank
        folder = Path(cache_dir) if cache_dir else Path(tempfile.gettempdir())
        self.path = folder / f"pmrs-{token}-{socket.gethostname()}-{name}.rows"
        if ctx.local_rank == 0:
            folder.mkdir(parents=True, exist_ok=True)
            with open(self.path, "wb") as f:  # sparse: every ready flag starts at 0
                f.truncate(size)
        ctx.barrier()
        self._fd = os.open(self.path, os.O_RDWR)
        self._mm = mmap.mmap(self._fd, size, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
        ctx.barrier()
        if ctx.local_rank == 0:
            self.path.unlink()  # the mappings stay; nothing is left behind
        mm = self._mm
        self._gen = torch.frombuffer(mm, dtype=torch.int64, count=1, offset=0)
        self._ready = torch.frombuffer(mm, dtype=torch.uint8, count=self.n, offset=_HEADER)
        self._data = {}
        for k, (shape, dtype) in self.fields.items():
            self._data[k] = torch.frombuffer(mm, dtype=dtype, count=self.n * math.prod(shape),
                                             offset=offsets[k]).view(self.n, *shape)

    @property
    def shared(self) -> bool:
        """Whether the rows live in a file shared by the machine's ranks."""
        return self._mm is not None

    @contextmanager
    def _locked(self) -> Iterator[None]:
        if self._fd is None:
            yield
            return
        fcntl.flock(self._fd, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(self._fd, fcntl.LOCK_UN)

    def close(self) -> None:
        """Unmap a shared file (the rows then read as a fresh, empty store would)."""
        if self._mm is not None:
            self._data = {}
            self._gen = torch.zeros(1, dtype=torch.int64)
            self._ready = torch.zeros(0, dtype=torch.uint8)
            try:
                self._mm.close()
            except BufferError:  # a tensor still views it: the mapping goes with that tensor
                pass
            self._mm = None
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    # -- reads -----------------------------------------------------------------------------
    def _indices(self, key: Any) -> list[int]:
        """The rows a read names (lists: in first-named order; tensors: ascending), without
        repeats."""
        first = key[0] if isinstance(key, tuple) else key
        if isinstance(first, slice):
            return list(range(*first.indices(self.n)))
        if isinstance(first, int):
            i = first + self.n if first < 0 else first
            if not 0 <= i < self.n:
                raise IndexError(f"row {first} out of range for {self.n} rows")
            return [i]
        t = torch.as_tensor(first)
        if t.dtype == torch.bool:
            raise TypeError("LazyRows: boolean masks are not supported; pass row indices")
        flat = t.reshape(-1).to(torch.int64)
        if flat.numel() and (int(flat.min()) < -self.n or int(flat.max()) >= self.n):
            raise IndexError(f"row index out of range for {self.n} rows")
        flat = torch.where(flat < 0, flat + self.n, flat)
        if isinstance(first, (list, tuple)):  # first-named order (renders batch by it)
            order = list(dict.fromkeys(flat.tolist()))
        else:
            order = torch.unique(flat).tolist()
        return order

    def _make(self, rows: list[int]) -> dict[str, torch.Tensor]:
        out = self._fill(rows)
        for k, (shape, dtype) in self.fields.items():
            v = out[k]
            if tuple(v.shape) != (len(rows), *shape):
                raise ValueError(f"LazyRows fill: field {k!r} has shape {tuple(v.shape)}, "
                                 f"expected {(len(rows), *shape)}")
        return {k: out[k].to(self.fields[k][1]) for k in self.fields}

    def read(self, field: str, key: Any) -> torch.Tensor:
        """``field``'s rows at ``key`` (an int, slice, list or index tensor of rows, or a tuple
        whose first item is one: the usual tensor indexing), made first where missing. Always
        a new tensor."""
        rows = self._indices(key)
        rest = key[1:] if isinstance(key, tuple) else ()
        first = key[0] if isinstance(key, tuple) else key
        if not self.keep:  # make the rows named, then index into them
            made = self._make(rows)[field] if rows else \
                torch.empty((0, *self.fields[field][0]), dtype=self.fields[field][1])
            if isinstance(first, slice):
                return made[(slice(None), *rest)]
            if isinstance(first, int):
                return made[(0, *rest)]
            pos = torch.zeros(self.n, dtype=torch.int64)
            pos[torch.tensor(rows, dtype=torch.int64)] = torch.arange(len(rows))
            return made[(pos[torch.as_tensor(first).to(torch.int64) % self.n], *rest)]
        with self._locked():
            if rows:
                idx = torch.tensor(rows, dtype=torch.int64)
                missing = [i for i, r in zip(rows, self._ready[idx].tolist()) if not r]
                if missing:
                    fresh = self._make(missing)
                    m = torch.tensor(missing, dtype=torch.int64)
                    for k, v in fresh.items():
                        self._data[k][m] = v
                    self._ready[m] = 1
            data = self._data[field]
            out = data[key]
            # Basic indexing returns a view of the store: copy it (inside the lock).
            if out.untyped_storage().data_ptr() == data.untyped_storage().data_ptr():
                out = out.clone()
            return out

    def ensure_all(self) -> None:
        """Make every missing row."""
        if self.n:
            self.read(next(iter(self.fields)), slice(None))

    def reset(self, generation: int) -> None:
        """Start ``generation`` (> the current one): every row counts as missing again."""
        if not self.keep:
            return
        with self._locked():
            if int(self._gen[0]) < generation:
                self._ready.zero_()
                self._gen[0] = generation

    def made(self) -> int:
        """How many rows are made (kept) now."""
        if not self.keep:
            return 0
        with self._locked():
            return int(self._ready.sum())

    def __del__(self) -> None:
        self.close()

    def __getitem__(self, field: str) -> "Field":
        if field not in self.fields:
            raise KeyError(f"LazyRows: no field {field!r}; fields: {', '.join(self.fields)}")
        return Field(self, field)


class Field:
    """One field of a :class:`LazyRows`, indexed like a tensor ``[n, *shape]`` (reads make
    missing rows)."""

    def __init__(self, rows: LazyRows, name: str) -> None:
        self.rows, self.name = rows, name

    @property
    def shape(self) -> torch.Size:
        return torch.Size((self.rows.n, *self.rows.fields[self.name][0]))

    @property
    def dtype(self) -> torch.dtype:
        return self.rows.fields[self.name][1]

    def __len__(self) -> int:
        return self.rows.n

    def __getitem__(self, key: Any) -> torch.Tensor:
        return self.rows.read(self.name, key)

    def all(self) -> torch.Tensor:
        """Every row (made where missing), a new tensor ``[n, *shape]``."""
        return self.rows.read(self.name, slice(None))


def image_rows(split: Any, indices: Sequence[int], bins: int, *, hist_of_u8: bool = False,
               name: str = "images", ctx: Any = None,
               cache_dir: str | os.PathLike[str] | None = None, keep: bool = True,
               batch: int = 64, size: tuple[int, int] | None = None) -> LazyRows:
    """Frames ``indices`` of a dataset split as :class:`LazyRows` with fields ``"image"``
    (``[H, W, 3]`` uint8) and ``"hist"`` (``[bins]`` float32: the frame's luminance
    histogram, from the decoded float image, or from its uint8 rounding with ``hist_of_u8``),
    decoded ``batch`` frames at a time when first read.

    ``split``: a :class:`pmrs.data.PosedImages` (decoded in Rust by its ``images``), or any
    split whose items are ``{"image": [H, W, 3] float}`` (e.g. ``UnlabelledImages``);
    ``size``: ``(H, W)``, by default the split's first frame's."""
    from .nerf import luminance_histogram

    idx = [int(i) for i in indices]
    if size is None:
        k = split.intrinsics(idx[0] if idx else 0)
        size = (k.height, k.width)
    decode = split.images if hasattr(split, "images") else \
        (lambda ids: torch.stack([split[i]["image"] for i in ids]))

    def fill(rows: list[int]) -> dict[str, torch.Tensor]:
        images, hists = [], []
        for i in range(0, len(rows), batch):
            f = decode([idx[r] for r in rows[i:i + batch]])
            u8 = to_u8(f)
            hists.append(luminance_histogram(u8.to(torch.float32) / 255.0 if hist_of_u8 else f,
                                             bins))
            images.append(u8)
        return {"image": torch.cat(images), "hist": torch.cat(hists)}

    return LazyRows(len(idx), {"image": ((size[0], size[1], 3), torch.uint8),
                               "hist": ((bins,), torch.float32)},
                    fill, name=name, ctx=ctx, cache_dir=cache_dir, keep=keep)
