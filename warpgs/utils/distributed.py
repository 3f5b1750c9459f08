"""Data-parallel training context: torchrun's environment -> process group, device, shard.

``python -m warpgs.train`` reads the variables torchrun sets (WORLD_SIZE, RANK,
LOCAL_RANK, MASTER_ADDR, MASTER_PORT). With none of them (or WORLD_SIZE=1) it is
one process. Otherwise every rank joins one process group (NCCL on CUDA, gloo on
CPU), runs on ``cuda:LOCAL_RANK`` (torch and Warp alike) or the CPU, trains on
its share of every global batch, and only rank 0 writes files.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

__all__ = ["World", "init_world", "resolve_device"]

_TORCHRUN_VARIABLES = ("RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")


def resolve_device(name: str) -> torch.device:
    """"auto" -> CUDA when torch and Warp both see a GPU, else the CPU; any other name as given."""
    if name == "auto":
        import warp as wp

        from . import bridge  # noqa: F401  (quiets Warp before it initialises)

        return torch.device("cuda" if torch.cuda.is_available() and wp.is_cuda_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"device: expected 'auto', 'cpu' or 'cuda[:N]', got {name!r}") from e
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device: {name!r} asked for, but torch sees no CUDA device")
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"device: expected 'auto', 'cpu' or 'cuda[:N]', got {name!r}")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        raise ValueError(f"device: {name!r} asked for, but torch sees {torch.cuda.device_count()} CUDA device(s)")
    return device


@dataclass(frozen=True)
class World:
    """This process's place in the job: ``rank`` of ``size`` processes, on ``device``."""

    rank: int = 0
    size: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.size > 1

    def shard(self, items: list) -> list:
        """This rank's items of a global batch (rank r takes items r, r + size, ...)."""
        return items[self.rank::self.size]

    def all_reduce_sum(self, tensor: torch.Tensor) -> torch.Tensor:
        """Element-wise sum over ranks (in place on a device copy; returned on the tensor's device)."""
        if not self.distributed:
            return tensor
        buf = tensor.detach().to(self.device).clone()
        dist.all_reduce(buf, op=dist.ReduceOp.SUM)
        return buf.to(tensor.device)

    def barrier(self) -> None:
        if self.distributed:
            dist.barrier()

    def gather(self, value) -> list:
        """Every rank's ``value`` (any picklable object), on every rank."""
        if not self.distributed:
            return [value]
        out = [None] * self.size
        dist.all_gather_object(out, value)
        return out


def init_world(device: str = "auto") -> World:
    """The World from torchrun's environment; joins (or reuses) the process group."""
    env = os.environ
    size = int(env.get("WORLD_SIZE", "1") or 1)
    if size < 1:
        raise ValueError(f"WORLD_SIZE: expected an int >= 1, got {env['WORLD_SIZE']!r}")
    if size == 1:
        return World(device=resolve_device(device))
    missing = [v for v in _TORCHRUN_VARIABLES if not env.get(v)]
    if missing:
        raise ValueError(f"WORLD_SIZE={size} but {', '.join(missing)} not set: launch with "
                         f"torchrun --nproc_per_node=N -m warpgs.train ...")
    rank, local_rank = int(env["RANK"]), int(env["LOCAL_RANK"])
    if not 0 <= rank < size:
        raise ValueError(f"RANK: expected an int in [0, {size}), got {rank}")
    base = resolve_device(device)
    if base.type == "cuda":
        count = torch.cuda.device_count()
        if not 0 <= local_rank < count:
            raise ValueError(f"LOCAL_RANK={local_rank}, but this node has {count} CUDA device(s): "
                             f"use --nproc_per_node <= {count}")
        import warp as wp

        torch.cuda.set_device(local_rank)
        wp.set_device(f"cuda:{local_rank}")
        base = torch.device("cuda", local_rank)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if base.type == "cuda" else "gloo", rank=rank, world_size=size)
    elif dist.get_world_size() != size or dist.get_rank() != rank:
        raise ValueError(f"a process group of size {dist.get_world_size()} (rank {dist.get_rank()}) already exists, "
                         f"but WORLD_SIZE={size}, RANK={rank}")
    return World(rank, size, base)
