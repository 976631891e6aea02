"""Distributed data parallel on CPU (gloo) or GPU (nccl), started by ``torchrun``.

``torchrun`` sets ``RANK``/``WORLD_SIZE``/``LOCAL_RANK``/``MASTER_ADDR``/``MASTER_PORT``; the
trainer calls :func:`init_distributed` once and gets a :class:`DistContext`.  Without those
variables it is a single process and nothing is initialised.  Only rank 0 writes checkpoints,
logs and progress bars; every rank holds the same parameters because DDP all-reduces the
gradients before each (identical) optimiser step.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Callable, Iterator, TypeVar

import torch
import torch.distributed as dist
from torch.utils.data import DistributedSampler

T = TypeVar("T")


@dataclass(frozen=True)
class DistContext:
    rank: int = 0
    world_size: int = 1
    initialised_here: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def init_distributed(device: str = "cpu") -> DistContext:
    """Join the process group described by torchrun's environment variables (if any):
    gloo for CPU training, nccl for CUDA (each rank on ``cuda:LOCAL_RANK``)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext()
    if dist.is_initialized():
        return DistContext(dist.get_rank(), dist.get_world_size(), False)
    backend = "nccl" if device == "cuda" else "gloo"
    if device == "cuda":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    dist.init_process_group(backend=backend)
    return DistContext(dist.get_rank(), dist.get_world_size(), True)


def shutdown(ctx: DistContext) -> None:
    if ctx.initialised_here and dist.is_initialized():
        dist.destroy_process_group()


def barrier(ctx: DistContext) -> None:
    if ctx.distributed:
        dist.barrier()


def all_gather_objects(ctx: DistContext, obj: Any) -> list[Any]:
    """Every rank's ``obj`` (e.g. RNG states for the checkpoint), in rank order."""
    if not ctx.distributed:
        return [obj]
    out: list[Any] = [None] * ctx.world_size
    dist.all_gather_object(out, obj)
    return out


def from_rank0(ctx: DistContext, decide: Callable[[], T]) -> T:
    """``decide()`` as rank 0 answers it, the same on every rank (the other ranks do not call it):
    for decisions that read rank 0's clock (the training budget), so that every rank runs the same steps."""
    return all_gather_objects(ctx, decide() if ctx.is_main else None)[0]


def broadcast_buffers(ctx: DistContext, module: torch.nn.Module) -> None:
    """Give every rank rank 0's buffers (batch-norm statistics).

    DDP syncs buffers from rank 0 at the start of each forward, so after the last forward
    each rank holds its own local statistics; this makes the final model on every rank
    equal to the checkpoint rank 0 writes.
    """
    if not ctx.distributed:
        return
    for b in module.buffers():
        dist.broadcast(b.data, src=0)  # buffers live on the rank's device, as nccl needs


def mean_across_ranks(ctx: DistContext, values: dict[str, float]) -> dict[str, float]:
    """Average logged scalars over ranks so rank 0 logs the global batch's loss."""
    if not ctx.distributed or not values:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64)
    if dist.get_backend() == "nccl":
        t = t.cuda()
    dist.all_reduce(t)
    t /= ctx.world_size
    return {k: float(v) for k, v in zip(keys, t)}


class ResumableDistributedSampler(DistributedSampler):
    """``DistributedSampler`` that can start part-way through an epoch (exact mid-epoch resume).

    The permutation depends only on (seed, epoch), as in the parent; ``set_start(n)`` skips
    the first ``n`` indices of this rank's share for the next iteration only.
    """

    def __init__(self, dataset, num_replicas: int, rank: int, shuffle: bool, seed: int):
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed, drop_last=False)
        self._start = 0

    def set_start(self, start: int) -> None:
        self._start = int(start)

    def __iter__(self) -> Iterator[int]:
        indices = list(super().__iter__())[self._start :]
        self._start = 0
        return iter(indices)

    def __len__(self) -> int:
        return max(self.num_samples - self._start, 0)
