"""DistributedDataParallel under ``torchrun``: process-group setup from the environment, the sampler,
and the few collectives the trainer needs. One process without ``torchrun`` is the same code with a
world of size 1 (no process group), so single- and multi-process runs draw identical batches.

Placement (:func:`context_from_env`): rank ``r`` of a node runs on GPU ``LOCAL_RANK`` for ``--device``
``cuda`` or ``auto``, on the CPU for ``cpu``; an explicit ``cuda:N`` is refused under several processes
(it would put every rank on the same GPU; restrict the GPUs with ``CUDA_VISIBLE_DEVICES`` instead).
Backend NCCL on CUDA, gloo on CPU, with an explicit timeout for every collective (``dist_timeout_min``
of the training config).
"""

from __future__ import annotations

import datetime
import os
from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch.utils.data.distributed import DistributedSampler

from mocha_core.batchnorm import convert_sync_batchnorm
from mocha_mvs.device import resolve_device
from mocha_mvs.errors import MochaInputError

__all__ = ["DistContext", "context_from_env", "setup_distributed", "teardown_distributed", "wrap_model", "unwrap",
           "ResumableDistributedSampler", "all_reduce_mean", "barrier", "gather_to_main", "broadcast_from_main"]


@dataclass(frozen=True, kw_only=True)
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


def _env_int(env: Mapping[str, str], key: str, default: int) -> int:
    text = env.get(key, "")
    if text == "":
        return default
    try:
        return int(text)
    except ValueError:
        raise MochaInputError(f"environment {key}={text!r}: expected an integer (torchrun sets it)") from None


def context_from_env(device: str = "auto", env: Mapping[str, str] | None = None) -> DistContext:
    """Rank, world and device of this process from ``RANK``/``WORLD_SIZE``/``LOCAL_RANK`` (torchrun's
    variables; ``os.environ`` by default). Joins no process group, so it is testable on its own.

    Raises:
        MochaInputError: ``cuda:N`` under several processes, CUDA under several processes without
            ``LOCAL_RANK``, or more processes on this node than GPUs.
    """
    env = os.environ if env is None else env
    world = _env_int(env, "WORLD_SIZE", 1)
    rank = _env_int(env, "RANK", 0)
    local_rank = _env_int(env, "LOCAL_RANK", 0)
    if world < 1 or not 0 <= rank < world or local_rank < 0:
        raise MochaInputError(f"environment RANK={rank} WORLD_SIZE={world} LOCAL_RANK={local_rank}: expected "
                              "0 <= RANK < WORLD_SIZE and LOCAL_RANK >= 0")
    text = str(device)
    if world > 1:
        if text.startswith("cuda:"):
            raise MochaInputError(f"--device {text} under {world} processes would put every rank on that GPU; use "
                                  "--device cuda (rank LOCAL_RANK on GPU LOCAL_RANK) and choose the GPUs with "
                                  "CUDA_VISIBLE_DEVICES")
        wants_cuda = text == "cuda" or (text == "auto" and torch.cuda.is_available())
        if wants_cuda and "LOCAL_RANK" not in env:
            raise MochaInputError(f"WORLD_SIZE={world} without LOCAL_RANK: start multi-GPU runs with torchrun, "
                                  "which tells each process its GPU")
        if wants_cuda and torch.cuda.is_available() and local_rank >= torch.cuda.device_count():
            raise MochaInputError(f"LOCAL_RANK={local_rank} but torch sees {torch.cuda.device_count()} GPUs: start "
                                  "at most one process per GPU (torchrun --nproc_per_node)")
    dev = resolve_device(text, local_rank=local_rank)
    return DistContext(rank=rank, world_size=world, local_rank=local_rank, device=dev)


def setup_distributed(device: str = "auto", timeout_min: float = 30.0) -> DistContext:
    """:func:`context_from_env`, then join the process group of a multi-process run.

    ``timeout_min``: how long any collective (barrier, gradient all-reduce, gather) may wait for the
    slowest rank before the run fails instead of hanging.
    """
    ctx = context_from_env(device)
    if ctx.distributed and not dist.is_initialized():
        if ctx.device.type == "cuda":
            torch.cuda.set_device(ctx.device)
        dist.init_process_group(backend="nccl" if ctx.device.type == "cuda" else "gloo",
                                timeout=datetime.timedelta(minutes=timeout_min))
    return ctx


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
    # find_unused_parameters stays off (it walks the autograd graph every step): every trainable
    # parameter of both heads gets a gradient in a training forward, in every shipped configuration
    # (tests/test_train_engine.py::test_every_trainable_mvs_parameter_gets_a_gradient; the stereo
    # head by its DDP test).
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


def gather_to_main(obj, ctx: DistContext) -> list | None:
    """Every rank's (picklable) ``obj``, in rank order, on rank 0; ``None`` on the other ranks."""
    if not ctx.distributed:
        return [obj]
    out = [None] * ctx.world_size if ctx.is_main else None
    dist.gather_object(obj, out, dst=0)
    return out


def broadcast_from_main(obj, ctx: DistContext):
    """Rank 0's (picklable) ``obj`` on every rank."""
    if not ctx.distributed:
        return obj
    box = [obj if ctx.is_main else None]
    dist.broadcast_object_list(box, src=0)
    return box[0]
