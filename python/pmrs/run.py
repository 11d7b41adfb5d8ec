"""Run infrastructure shared by every stage (NeRF training, APR training, fine-tuning,
refinement): atomic file writes and progress reporting.

- :func:`write_atomic`: the one way pmrs writes a file a reader may see half-written
  (checkpoints, configs, summaries, pose files): a temporary file in the same folder,
  ``fsync``-ed, then moved over the target with :func:`os.replace`. A failed write leaves the
  earlier file (if any) and no temporary behind.
- :func:`step_seed`, :func:`lr_schedule`: the seed of every batch and the exponential
  learning-rate decay, so that a resumed run draws what an uninterrupted one draws.
- :class:`StopRequest`: Ctrl-C ends a run cleanly at the end of a step.
- :class:`RunLog`: TensorBoard scalars and ``metrics.jsonl``.
- :func:`progress`: a tqdm bar on a terminal; on a pipe or a log file one plain line every
  ``interval_s`` seconds (and at the end) instead of tqdm's carriage-return refreshes, so a
  log holds a readable history, not megabytes of bar redraws.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import IO, Any

__all__ = ["write_atomic", "progress", "LineProgress", "step_seed", "lr_schedule",
           "mean_or_nan", "StopRequest", "RunLog", "NullLog"]


def step_seed(cfg: Any, stage: int, step: int) -> int:
    """A fixed mixing of (seed, stage, step) into 63 bits: every batch has its own stream.
    ``cfg`` is a seed or anything with a ``seed`` attribute (a config)."""
    seed = cfg if isinstance(cfg, int) else cfg.seed
    x = (seed * 0x9E3779B97F4A7C15 + stage * 0xBF58476D1CE4E5B9 + step * 0x94D049BB133111EB)
    return x % (1 << 63)


def lr_schedule(base: float, final: float, step: int, steps: int) -> float:
    """Exponential decay from ``base`` at step 0 to ``final`` at step ``steps - 1``."""
    if steps <= 1:
        return base
    return base * (final / base) ** (step / (steps - 1))


def mean_or_nan(v: list[float]) -> float:
    return sum(v) / len(v) if v else math.nan


class StopRequest:
    """The first Ctrl-C (SIGINT) asks the loop to stop at the end of the current step (a
    checkpoint is then written); a second one interrupts at once."""

    def __init__(self) -> None:
        self.requested = False
        self._old: Any = None
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handle)

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def restore(self) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
            self._old = None


class RunLog:
    """TensorBoard scalars and the ``metrics.jsonl`` file of a run folder."""

    def __init__(self, run_dir: Path, purge_step: int | None) -> None:
        from tensorboardX import SummaryWriter

        self.tb = SummaryWriter(logdir=str(run_dir / "tb"), purge_step=purge_step)
        self.metrics = run_dir / "metrics.jsonl"

    def scalars(self, step: int, values: dict[str, float]) -> None:
        for k, v in values.items():
            if isinstance(v, (int, float)) and math.isfinite(v):
                self.tb.add_scalar(k, v, step)

    def record(self, entry: dict[str, Any]) -> None:
        with open(self.metrics, "a", encoding="utf-8") as f:
            f.write(json.dumps(entry) + "\n")

    def close(self) -> None:
        self.tb.flush()
        self.tb.close()


class NullLog:
    """A :class:`RunLog` that writes nothing (the ranks other than 0 of a distributed run)."""

    def scalars(self, step: int, values: dict[str, float]) -> None:
        pass

    def record(self, entry: dict[str, Any]) -> None:
        pass

    def close(self) -> None:
        pass


def write_atomic(path: str | os.PathLike[str], data: bytes | str) -> None:
    """Write ``data`` (``str``: UTF-8, ``\\n`` line ends) to ``path`` atomically; missing
    parent folders are created. An existing file keeps its permission bits; a new one gets
    0644 (not the 0600 of a temporary file)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    raw = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    try:
        mode = p.stat().st_mode & 0o777
    except FileNotFoundError:
        mode = 0o644
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(raw)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    # Best effort: make the rename itself durable.
    with contextlib.suppress(OSError, AttributeError):
        dir_fd = os.open(p.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


class LineProgress:
    """tqdm's ``update`` / ``set_postfix`` / ``close`` for a stream that is not a terminal:
    one line ``desc: n/total (pct) rate, postfix`` every ``interval_s`` seconds and at
    :meth:`close`."""

    def __init__(self, total: int, initial: int = 0, desc: str = "", *,
                 interval_s: float = 10.0, file: IO[str] | None = None,
                 clock: Any = time.monotonic) -> None:
        self.total, self.n, self.desc = int(total), int(initial), desc
        self.interval_s = float(interval_s)
        self.file = file if file is not None else sys.stderr
        self._clock = clock
        self._t0 = self._last = clock()
        self._n0 = self.n
        self._postfix = ""
        self._closed = False

    def set_postfix(self, ordered_dict: dict[str, Any] | None = None, refresh: bool = True,
                    **kwargs: Any) -> None:
        items = {**(ordered_dict or {}), **kwargs}
        self._postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def update(self, n: int = 1) -> None:
        self.n += int(n)
        now = self._clock()
        if now - self._last >= self.interval_s:
            self._last = now
            self._emit(now)

    def _emit(self, now: float) -> None:
        pct = f" ({100.0 * self.n / self.total:.0f} %)" if self.total > 0 else ""
        dt = now - self._t0
        rate = f", {(self.n - self._n0) / dt:.2f} it/s" if dt > 0 else ""
        post = f", {self._postfix}" if self._postfix else ""
        head = f"{self.desc}: " if self.desc else ""
        print(f"{head}{self.n}/{self.total}{pct}{rate}{post}", file=self.file, flush=True)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._emit(self._clock())

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _NoProgress:
    n = 0

    def set_postfix(self, *args: Any, **kwargs: Any) -> None:
        pass

    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def progress(total: int, initial: int = 0, desc: str = "", enabled: bool = True, *,
             file: IO[str] | None = None, interval_s: float = 10.0) -> Any:
    """A progress reporter: nothing when ``enabled`` is false, a tqdm bar when ``file``
    (default ``sys.stderr``) is a terminal, else a :class:`LineProgress`."""
    if not enabled:
        return _NoProgress()
    stream = file if file is not None else sys.stderr
    isatty = getattr(stream, "isatty", None)
    if callable(isatty) and isatty():
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, desc=desc, dynamic_ncols=True, file=stream)
    return LineProgress(total, initial, desc, interval_s=interval_s, file=stream)
