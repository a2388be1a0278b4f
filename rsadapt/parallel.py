"""The torchrun process group, for every verb that runs over several processes (``train``, ``predict``).

Read from the torchrun environment (RANK, WORLD_SIZE, LOCAL_RANK): gloo on CPU, nccl on GPU, one GPU per
local rank. Without those variables everything is a no-op with world size 1, so callers have one code path.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Callable

import torch
import torch.distributed as dist

from .errors import RsadaptError


@dataclass
class DistContext:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    initialized_here: bool = False

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def all_sum(self, values: list[float]) -> list[float]:
        """Element-wise sum over ranks (float64)."""
        if not self.enabled:
            return list(values)
        t = torch.tensor(values, dtype=torch.float64)
        if dist.get_backend() == "nccl":
            t = t.cuda()
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return t.cpu().tolist()

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def close(self) -> None:
        if self.initialized_here and dist.is_initialized():
            dist.destroy_process_group()

    def share(self, make: Callable[[], Any]) -> Any:
        """``make()`` on rank 0, its value on every rank; an error there is raised on every rank (the
        others as an :class:`RsadaptError` with its one-line message)."""
        if not self.enabled:
            return make()
        payload: list[Any] = [None]
        error = None
        if self.is_main:
            try:
                payload[0] = ("ok", make())
            except Exception as exc:  # noqa: BLE001 - re-raised below, after the others have heard of it
                error = exc
                payload[0] = ("error", str(exc) if isinstance(exc, RsadaptError) else f"{type(exc).__name__}: {exc}")
        dist.broadcast_object_list(payload, src=0)
        if error is not None:
            raise error
        kind, value = payload[0]
        if kind == "error":
            raise RsadaptError(value)
        return value

    def gather(self, value: Any) -> list[Any]:
        """Every rank's ``value``, in rank order, on every rank."""
        if not self.enabled:
            return [value]
        gathered: list[Any] = [None] * self.world_size
        dist.all_gather_object(gathered, value)
        return gathered


def setup_distributed(device: torch.device) -> DistContext:
    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    if world <= 1:
        return DistContext()
    try:
        rank = int(os.environ["RANK"])
        local_rank = int(os.environ.get("LOCAL_RANK", rank))
    except (KeyError, ValueError):
        raise RsadaptError(f"WORLD_SIZE={world} but RANK is missing or invalid: launch with torchrun") from None
    if dist.is_initialized():
        return DistContext(rank, world, local_rank, False)
    backend = "nccl" if device.type == "cuda" else "gloo"
    if device.type == "cuda":
        torch.cuda.set_device(local_rank)
    dist.init_process_group(backend=backend, rank=rank, world_size=world)
    return DistContext(rank, world, local_rank, True)


def process_group(device=None) -> tuple[DistContext, torch.device]:
    """The torchrun context (:func:`setup_distributed`) and the device of this rank: ``device`` (a name or a
    ``torch.device``; None: the CPU), on GPUs the one of this rank's local rank."""
    dev = torch.device(device) if device is not None else torch.device("cpu")
    ctx = setup_distributed(dev)
    if ctx.enabled and dev.type == "cuda":
        dev = torch.device("cuda", ctx.local_rank)
    return ctx, dev
