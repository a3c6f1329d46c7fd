"""Distributed runs under ``torchrun``: the process group, this process's place in it, and the
collective steps a training loop needs (means of metrics, gathered states, an agreed stop).

Outside ``torchrun`` (``WORLD_SIZE`` unset or 1) every helper is the single-process identity,
so a loop calls them unconditionally.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist

from drp_models.runtime.device import default_device
from drp_models.runtime.stop_signals import stop_requested


@dataclass
class Distributed:
    """Where this process stands in a (possibly single-process) distributed run."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    owns_group: bool = False  # this call initialised the process group (and tears it down)

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_distributed() -> Distributed:
    """Join the process group when this process runs under ``torchrun`` (gloo on CPU, nccl on
    CUDA); the single-process context otherwise."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return Distributed()
    owns = False
    if not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend=backend)
        owns = True
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if torch.cuda.is_available():
        torch.cuda.set_device(local_rank)
    return Distributed(dist.get_rank(), dist.get_world_size(), local_rank, owns)


def pick_device(requested: str | None, ctx: Distributed) -> torch.device:
    """``requested`` (default: CUDA when present), on this process's GPU under DDP."""
    if requested is not None:
        device = torch.device(requested)
    else:
        device = default_device()
    if device.type == "cuda" and ctx.enabled:
        device = torch.device("cuda", ctx.local_rank)
    return device


def mean_over_ranks(values: dict[str, float], ctx: Distributed, device: torch.device) -> dict:
    """Each value averaged over the ranks."""
    if not ctx.enabled or not values:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return dict(zip(keys, (t / ctx.world_size).tolist(), strict=True))


def gather(obj: Any, ctx: Distributed) -> list[Any]:
    """``obj`` of every rank, in rank order."""
    if not ctx.enabled:
        return [obj]
    out: list[Any] = [None] * ctx.world_size
    dist.all_gather_object(out, obj)
    return out


def param_checksum(model: torch.nn.Module) -> float:
    """Sum of all parameters (float64): equal on every DDP rank while they stay in sync."""
    with torch.no_grad():
        return float(sum(p.double().sum() for p in model.parameters()))


def stop_agreed(ctx: Distributed, device: torch.device) -> bool:
    """Whether a SIGINT / SIGTERM came (to any rank: all of them stop at the same step)."""
    asked = stop_requested() is not None
    if not ctx.enabled:
        return asked
    flag = torch.tensor([float(asked)], device=device)
    dist.all_reduce(flag, op=dist.ReduceOp.MAX)
    return bool(flag.item() > 0)


def barrier(ctx: Distributed) -> None:
    """Wait for every rank (nothing to wait for alone)."""
    if ctx.enabled:
        dist.barrier()


def leave(ctx: Distributed) -> None:
    """Tear the process group down if :func:`init_distributed` made it."""
    if ctx.owns_group:
        dist.destroy_process_group()
