"""Data-parallel training on PyTorch's own distributed engine (``torch.distributed``).

Started by ``torchrun`` (``torchrun --nproc_per_node=N -m pmrs nerf train ...``, likewise
``apr train`` and ``apr finetune``), each process is one *rank* of a process group: ``gloo`` on
CPU, ``nccl`` on CUDA (each rank on ``cuda:LOCAL_RANK``), chosen from the run's device.
Without torchrun (no ``WORLD_SIZE`` in the environment, or 1) every function here is a
no-op and pmrs runs as one process.

How a step is shared (the rule every trainer follows):

- Every rank draws the step's *whole* batch (rays, poses, images, RVS views) from the same
  keyed random stream (:func:`pmrs.run.step_seed`) and keeps its contiguous share,
  :meth:`Context.share`: the union of the shares is the single-process batch.
- Each rank's loss is the mean over its share; its gradients are weighted by the share's
  size over the batch's and summed over the ranks with one all-reduce
  (:meth:`Context.reduce_grads`), which gives exactly the gradient of the mean over the whole
  batch. Every rank then takes the same optimiser step, so the parameters stay equal without
  being broadcast. (The parameters live in Rust-owned tensors, which is why this is an
  explicit all-reduce and not ``DistributedDataParallel``'s module wrapper.)
- Terms that look across the batch see only the rank's share: L_image's triplet negatives
  are drawn from the share, and batch norm normalises with the share's statistics (as
  ``DistributedDataParallel`` does without ``SyncBatchNorm``); batch norm's running
  statistics are averaged over the ranks after each step, so every rank evaluates the same
  model. With a batch-norm backbone or L_image a multi-process run is therefore a close
  relative of the single-process one, not its float-for-float twin; without them it is.
- Rank 0 alone writes checkpoints, ``metrics.jsonl``, TensorBoard and summaries; every rank
  can resume from them, at any world size (the draws depend on the step, not on the ranks).
- Evaluation is sharded: each rank renders or predicts its share of the frames and the
  results are gathered in order.
- The stop request (Ctrl-C) is agreed on by all ranks at the end of each step.

:attr:`Context.reduced_bytes` counts what the all-reduces of gradients carried (the
communication volume per step in BENCHMARKS.md, *distributed*).
"""

from __future__ import annotations

import atexit
import os
from dataclasses import dataclass, field
from typing import Any, Sequence

import torch

__all__ = ["Context", "context", "world_size_from_env", "is_main_process"]


def world_size_from_env() -> int:
    """``WORLD_SIZE`` of the environment (torchrun sets it), 1 without it."""
    try:
        return max(1, int(os.environ.get("WORLD_SIZE", "1")))
    except ValueError:
        return 1


def is_main_process() -> bool:
    """Whether this process is rank 0 by the environment torchrun sets (``RANK``), or was not
    started by a launcher: the one that reports."""
    return os.environ.get("RANK", "0") == "0"


@dataclass
class Context:
    """This process's place in the process group (rank 0 of 1 without torchrun)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    backend: str | None = None
    reduced_bytes: int = field(default=0, compare=False)
    """Bytes of gradient buffers all-reduced so far by this process."""

    @property
    def main(self) -> bool:
        """Whether this is rank 0 (the one that writes files)."""
        return self.rank == 0

    @property
    def active(self) -> bool:
        """Whether more than one process trains."""
        return self.world > 1

    @property
    def _small(self) -> torch.device:
        """Where the small control tensors go: NCCL reduces CUDA tensors only."""
        return torch.device("cuda", self.local_rank) if self.backend == "nccl" else \
            torch.device("cpu")

    def share(self, n: int) -> slice:
        """This rank's contiguous share of ``n`` items (sizes differ by at most one; a rank
        may get none when ``n`` < world size)."""
        lo = self.rank * n // self.world
        hi = (self.rank + 1) * n // self.world
        return slice(lo, hi)

    def count(self, n: int) -> int:
        """How many of ``n`` items are this rank's."""
        s = self.share(n)
        return s.stop - s.start

    def weight(self, n: int) -> float:
        """This rank's share of ``n`` items as a fraction (the weight of its mean loss)."""
        return self.count(n) / n if n else 0.0

    def summary(self) -> dict[str, int]:
        """What a run's summary records of the process group (nothing for one process)."""
        return {"world_size": self.world, "reduced_bytes": self.reduced_bytes} \
            if self.active else {}

    def reduce_grads(self, grads: Sequence[torch.Tensor | None], weight: float,
                     like: Sequence[torch.Tensor]) -> list[torch.Tensor | None]:
        """``sum over ranks of weight_r * grads_r``, one all-reduce for the whole list.

        ``grads[i]`` is this rank's gradient of parameter ``like[i]`` (None: no gradient on
        this rank, e.g. an empty share); the result is None only where no rank had one."""
        if not self.active:
            return [None if g is None else g * weight if weight != 1.0 else g for g in grads]
        import torch.distributed as dist

        dev = like[0].device if like else torch.device("cpu")
        parts, present = [], []
        for g, p in zip(grads, like):
            present.append(0.0 if g is None else 1.0)
            parts.append((torch.zeros(p.numel(), dtype=torch.float32, device=dev)
                          if g is None else g.detach().reshape(-1).to(torch.float32) * weight))
        parts.append(torch.tensor(present, dtype=torch.float32, device=dev))
        flat = torch.cat(parts)
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        self.reduced_bytes += flat.numel() * flat.element_size()
        out: list[torch.Tensor | None] = []
        off = 0
        flags = flat[-len(like):]
        for i, p in enumerate(like):
            n = p.numel()
            out.append(flat[off:off + n].view_as(p).to(p.dtype) if float(flags[i]) > 0
                       else None)
            off += n
        return out

    def reduce_param_grads(self, params: Sequence[torch.Tensor], weight: float) -> None:
        """:meth:`reduce_grads` on ``p.grad`` of each parameter, in place."""
        if not self.active and weight == 1.0:
            return
        new = self.reduce_grads([p.grad for p in params], weight, params)
        for p, g in zip(params, new):
            p.grad = g

    def average_(self, tensors: Sequence[torch.Tensor]) -> None:
        """Average floating-point tensors over the ranks, in place (batch norm's running
        statistics)."""
        if not self.active:
            return
        import torch.distributed as dist

        ts = [t for t in tensors if t.is_floating_point()]
        if not ts:
            return
        flat = torch.cat([t.detach().reshape(-1).to(torch.float32) for t in ts])
        dev = flat.device
        flat = flat.to(self._small) if self.backend == "nccl" else flat
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        flat = flat.to(dev) / self.world
        off = 0
        with torch.no_grad():
            for t in ts:
                t.copy_(flat[off:off + t.numel()].view_as(t))
                off += t.numel()

    def mean(self, values: dict[str, float], weight: float) -> dict[str, float]:
        """The ranks' ``weight``-weighted sum of scalar statistics (a batch mean from the
        shares' means)."""
        if not self.active:
            return values
        import torch.distributed as dist

        keys = sorted(k for k, v in values.items() if isinstance(v, (int, float)))
        t = torch.tensor([float(values[k]) * weight for k in keys], dtype=torch.float64,
                         device=self._small)
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return {**values, **{k: float(v) for k, v in zip(keys, t.tolist())}}

    def any(self, flag: bool) -> bool:
        """Whether any rank has ``flag`` set (every rank gets the same answer)."""
        if not self.active:
            return flag
        import torch.distributed as dist

        t = torch.tensor([1 if flag else 0], dtype=torch.int64, device=self._small)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item())

    def gather(self, obj: Any) -> list[Any]:
        """Every rank's ``obj``, in rank order (picklable objects, e.g. CPU tensors)."""
        if not self.active:
            return [obj]
        import torch.distributed as dist

        out: list[Any] = [None] * self.world
        dist.all_gather_object(out, obj)
        return out

    def gather_cat(self, t: torch.Tensor) -> torch.Tensor:
        """The ranks' shares of a tensor (first dimension), concatenated in rank order, on the
        CPU."""
        if not self.active:
            return t
        return torch.cat(self.gather(t.cpu()), 0)

    def main_first(self, fn: Any) -> Any:
        """``fn()`` on rank 0 first (it may write files: a generated scene, the world
        set-up), then on the other ranks, which may then read what it wrote."""
        if not self.active:
            return fn()
        if self.main:
            try:
                return fn()
            finally:
                self.barrier()  # on failure too: the others then meet the same error
        self.barrier()
        return fn()

    def barrier(self) -> None:
        if self.active:
            import torch.distributed as dist

            dist.barrier()

    def device(self, device: str) -> str:
        """The rank's device: ``cuda`` becomes ``cuda:LOCAL_RANK`` under torchrun."""
        if self.active and device == "cuda":
            return f"cuda:{self.local_rank}"
        return device


def _destroy_group() -> None:
    import torch.distributed as dist

    if dist.is_initialized():
        dist.destroy_process_group()


def context(device: str = "cpu") -> Context:
    """Join the process group torchrun set up (once per process; ``nccl`` for a CUDA device,
    else ``gloo``) and return this rank's :class:`Context`; rank 0 of 1 without torchrun."""
    world = world_size_from_env()
    if world <= 1:
        return Context()
    import torch.distributed as dist

    local = int(os.environ.get("LOCAL_RANK", "0"))
    if not dist.is_initialized():
        cuda = device.startswith("cuda") and torch.cuda.is_available()
        if cuda:
            torch.cuda.set_device(local)
        dist.init_process_group("nccl" if cuda else "gloo")
        # Left to interpreter shutdown, the backend's threads can be torn down while running
        # ("terminate called without an active exception", SIGABRT, seen at `--stop-after` on a
        # loaded machine): destroy the group first. Local, no collective: a rank that failed
        # does not leave the others waiting.
        atexit.register(_destroy_group)
    return Context(rank=dist.get_rank(), world=dist.get_world_size(), local_rank=local,
                   backend=str(dist.get_backend()))
