"""DistributedDataParallel under ``torchrun``: process-group setup from the environment, the sampler,
and the few collectives the trainer needs. One process without ``torchrun`` is the same code with a
world of size 1 (no process group), so single- and multi-process runs draw identical batches.

Devices come from ``LOCAL_RANK`` (never hard-coded ids, never ``CUDA_VISIBLE_DEVICES`` set by us);
backend NCCL on CUDA, gloo on CPU.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch.utils.data.distributed import DistributedSampler

from mocha_core.batchnorm import convert_sync_batchnorm
from mocha_mvs.device import resolve_device

__all__ = ["DistContext", "setup_distributed", "teardown_distributed", "wrap_model", "unwrap",
           "ResumableDistributedSampler", "all_reduce_mean", "barrier"]


@dataclass(frozen=True)
class DistContext:
    """Rank, world size and the device of this process."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def setup_distributed(device: str = "auto") -> DistContext:
    """Read ``RANK``/``WORLD_SIZE``/``LOCAL_RANK`` (set by torchrun) and join the process group."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device, local_rank=local_rank)
    if world > 1 and not dist.is_initialized():
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
    return DistContext(rank=rank, world_size=world, local_rank=local_rank, device=dev)


def teardown_distributed(ctx: DistContext) -> None:
    if ctx.distributed and dist.is_initialized():
        dist.destroy_process_group()


def wrap_model(model: torch.nn.Module, ctx: DistContext, sync_bn: bool) -> torch.nn.Module:
    """DDP-wrap on a multi-process run (SyncBatchNorm first where asked and on CUDA)."""
    if not ctx.distributed:
        return model
    if sync_bn and ctx.device.type == "cuda":
        # mocha_core's conversion records what each layer was, so freeze_bn "bn2d" still finds the 2-D ones.
        model = convert_sync_batchnorm(model)
    ids = [ctx.device.index] if ctx.device.type == "cuda" else None
    return torch.nn.parallel.DistributedDataParallel(model, device_ids=ids)


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    return model.module if isinstance(model, torch.nn.parallel.DistributedDataParallel) else model


class ResumableDistributedSampler(DistributedSampler):
    """:class:`DistributedSampler` (drop_last, shuffled per ``seed + epoch``) that can start mid-epoch.

    Rank r takes every ``world``-th index of the epoch's permutation, so batch k of all ranks together
    is batch k of one process with the ``world``-times larger batch. ``set_start(n)`` skips this rank's
    first ``n`` indices (the batches a resumed run has already trained on).
    """

    def __init__(self, dataset, ctx: DistContext, shuffle: bool = True, seed: int = 0):
        super().__init__(dataset, num_replicas=ctx.world_size, rank=ctx.rank, shuffle=shuffle, seed=seed,
                         drop_last=True)
        self.start = 0

    def set_start(self, n: int) -> None:
        self.start = int(n)

    def __iter__(self):
        return iter(list(super().__iter__())[self.start:])

    def __len__(self) -> int:
        return max(0, self.num_samples - self.start)


def all_reduce_mean(value: torch.Tensor, ctx: DistContext) -> torch.Tensor:
    """Mean of a tensor over the ranks (identity on one process)."""
    if not ctx.distributed:
        return value
    v = value.detach().clone().to(ctx.device if ctx.device.type == "cuda" else "cpu")
    dist.all_reduce(v, op=dist.ReduceOp.SUM)
    return v / ctx.world_size


def barrier(ctx: DistContext) -> None:
    if ctx.distributed:
        dist.barrier()
