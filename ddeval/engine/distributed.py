"""torch.distributed for ddeval: init from torchrun's environment (gloo on CPU, NCCL on CUDA), the
DistributedDataParallel wrapper, loss reduction, rank agreement, object gathering, the global-batch split and the
lr scaling rule.

One process (no ``WORLD_SIZE`` or ``WORLD_SIZE=1``) needs no process group: every helper then is a no-op (and
:func:`wrap_model` returns the module itself), so the same code runs under ``ddeval train`` and
``torchrun --nproc_per_node N -m ddeval train``.

Batch convention: ``data.batch_size`` is the **global** batch (all processes together, SparseDrive's
``samples_per_gpu * GPUs``); each of the W processes runs ``batch_size / W`` of the batch slots of the sequence
sampler, so a config trains the same way on any number of processes. Gradients are averaged over processes by
DDP during backward (each process's loss is the mean over its own slots). A parameter that no process used on a
step keeps ``grad = None`` (AdamW then leaves it alone, as on one process); one that some processes used gets the
average with zeros from the others, which is its gradient over the whole batch.
"""
from __future__ import annotations

import datetime
import inspect
import logging
import os
from dataclasses import dataclass
from typing import Any, List

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from ddeval.errors import InputError

log = logging.getLogger("ddeval")

@dataclass(frozen=True)
class DistContext:
    """This process's place in the run.

    Attributes:
        rank, world_size, local_rank: torchrun's RANK, WORLD_SIZE, LOCAL_RANK (0, 1, 0 without torchrun).
        device: where the model runs.
        backend: "gloo", "nccl" or None (single process).
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    backend: str | None = None

    @property
    def is_main(self) -> bool:
        """Rank 0: the process that logs, writes checkpoints and files."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def resolve_device(name: str = "auto", local_rank: int = 0) -> torch.device:
    """"auto" -> cuda:<local_rank> when CUDA is available, else cpu; "cpu" / "cuda" as asked."""
    if name not in ("auto", "cpu", "cuda"):
        raise InputError("--device", "'auto', 'cpu' or 'cuda'", repr(name))
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("--device", "a CUDA device", "torch.cuda.is_available() == False", "use --device cpu")
    if name == "cpu" or (name == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    return torch.device("cuda", local_rank % max(torch.cuda.device_count(), 1))


def init_distributed(device: str = "auto", timeout_s: float = 1800.0) -> DistContext:
    """Join the process group that torchrun describes in the environment (or none for a single process).

    Backend: NCCL when the processes use CUDA, gloo on CPU. Sets the CUDA device of this process. Logging of ranks
    other than 0 is lowered to warnings.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device, local_rank)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if world <= 1:
        return DistContext(device=dev)
    backend = "nccl" if dev.type == "cuda" else "gloo"
    if not dist.is_initialized():
        kwargs: dict = {"backend": backend, "timeout": datetime.timedelta(seconds=timeout_s)}
        if backend == "nccl":
            kwargs["device_id"] = dev
        dist.init_process_group(**kwargs)
    if rank != 0:
        logging.getLogger("ddeval").setLevel(logging.WARNING)
    return DistContext(rank, world, local_rank, dev, backend)


def shutdown(ctx: DistContext) -> None:
    """Leave the process group (if this process joined one)."""
    if ctx.distributed and dist.is_initialized():
        dist.destroy_process_group()


def barrier(ctx: DistContext) -> None:
    """Wait for every process (no-op on one)."""
    if ctx.distributed:
        dist.barrier()


def local_batch_size(global_batch: int, world_size: int) -> int:
    """Slots per process: ``global_batch / world_size`` (must divide exactly)."""
    if global_batch < 1 or global_batch % world_size:
        raise InputError("data.batch_size (the global batch)", f"a positive multiple of the {world_size} processes",
                         str(global_batch),
                         f"use --set data.batch_size={max(1, global_batch // world_size) * world_size} or another "
                         "--nproc_per_node")
    return global_batch // world_size


def scaled_lr(lr: float, global_batch: int, base_batch: int, enabled: bool) -> float:
    """Linear scaling rule: ``lr * global_batch / base_batch`` when enabled (the config's lr is for
    ``base_batch`` samples per step), else ``lr``."""
    if not enabled:
        return float(lr)
    if base_batch < 1:
        raise InputError("train.base_batch_size", "a positive integer", str(base_batch))
    return float(lr) * global_batch / base_batch


def mean_over_ranks(values: torch.Tensor, ctx: DistContext) -> torch.Tensor:
    """Element-wise mean over processes of a float tensor (returned as a new tensor; identity on 1 process).
    A nan / inf on any process makes the result non-finite on every process, so all ranks take the same branch."""
    out = values.detach().clone()
    if ctx.distributed:
        dist.all_reduce(out, op=dist.ReduceOp.SUM)
        out /= ctx.world_size
    return out


def all_true(flag: bool, ctx: DistContext) -> bool:
    """True only when ``flag`` is true on every process (the same answer on all ranks; ``flag`` on one)."""
    if not ctx.distributed:
        return bool(flag)
    t = torch.tensor([1 if flag else 0], dtype=torch.int32, device=ctx.device if ctx.backend == "nccl" else "cpu")
    dist.all_reduce(t, op=dist.ReduceOp.MIN)
    return bool(t.item())


def wrap_model(module: torch.nn.Module, ctx: DistContext, find_unused_parameters: bool = False) -> torch.nn.Module:
    """``module`` inside :class:`~torch.nn.parallel.DistributedDataParallel` on several processes (itself on one).

    Rank 0's parameters and buffers are the start on every rank (:func:`broadcast_module`, then DDP's own check of
    the shapes). Buffers are not re-broadcast before every forward (``broadcast_buffers=False``, as mmdet's
    trainers set it): BatchNorm statistics stay per process. ``find_unused_parameters``: look for parameters that
    get no gradient on a step (``train.find_unused_parameters``). The module must be on ``ctx.device``.
    """
    if not ctx.distributed:
        return module
    broadcast_module(module, ctx)
    kwargs: dict = {"find_unused_parameters": bool(find_unused_parameters)}
    if "forward_sync_buffers" in inspect.signature(DistributedDataParallel.__init__).parameters:
        kwargs["forward_sync_buffers"] = False  # torch >= 2.13 (broadcast_buffers is deprecated there)
    else:
        kwargs["broadcast_buffers"] = False
    if ctx.device.type == "cuda":
        kwargs.update(device_ids=[ctx.device.index], output_device=ctx.device.index)
    return DistributedDataParallel(module, **kwargs)


def unwrap_model(model: torch.nn.Module) -> torch.nn.Module:
    """The module inside a DDP wrapper (the model itself otherwise): its state_dict keys are the checkpoint's."""
    return model.module if isinstance(model, DistributedDataParallel) else model


def broadcast_module(module: torch.nn.Module, ctx: DistContext) -> None:
    """Copy rank 0's parameters and buffers to every rank (identical start on all processes)."""
    if not ctx.distributed:
        return
    with torch.no_grad():
        for t in list(module.parameters()) + list(module.buffers()):
            dist.broadcast(t.data, src=0)


def all_gather_objects(obj: Any, ctx: DistContext) -> List[Any]:
    """Every rank's ``obj`` (picklable), in rank order, on every rank; ``[obj]`` on one process."""
    if not ctx.distributed:
        return [obj]
    out: List[Any] = [None] * ctx.world_size
    dist.all_gather_object(out, obj)
    return out


def broadcast_object(obj: Any, ctx: DistContext) -> Any:
    """Rank 0's ``obj`` on every rank."""
    if not ctx.distributed:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]
