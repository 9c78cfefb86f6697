"""Distributed data parallel set-up of a training run (torchrun): rank and device, the process group, the
wrapped model and the collective operations the loop needs. With one process every function is a no-op.
"""
from __future__ import annotations

import os

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from hwysim.errors import ConfigError


def distributed_env() -> tuple[int, int, int]:
    """(rank, world size, local rank) from torchrun's environment; (0, 1, 0) without it."""
    try:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", "0"))
    except ValueError:
        raise ConfigError("RANK / WORLD_SIZE / LOCAL_RANK must be integers (set by torchrun)") from None
    return rank, max(world, 1), local


def resolve_device(name: str, local_rank: int) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda, but torch sees no CUDA device; use --device cpu or auto")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        return torch.device("cuda", local_rank % torch.cuda.device_count())
    return torch.device("cpu")


def start_process_group(world: int, device: torch.device) -> bool:
    """Join the process group (nccl on a GPU, gloo on the CPU) when torchrun started several processes and
    nobody joined it yet; True when this call started it (and so must end it)."""
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
        return True
    return False


def end_process_group(started: bool) -> None:
    if started:
        dist.destroy_process_group()


def wrap_model(model, world: int, device: torch.device, find_unused_parameters: bool):
    """The module the loop steps: the model itself, or under DDP the model wrapped (gradients all-reduced)."""
    if world == 1:
        return model
    return DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None,
                                   find_unused_parameters=find_unused_parameters)


def barrier(world: int) -> None:
    if world > 1:
        dist.barrier()


def all_reduce_sum(tensor: torch.Tensor, world: int, device: torch.device) -> torch.Tensor:
    """The sum of `tensor` over all ranks (a CPU tensor back; nccl reduces device tensors only)."""
    if world == 1:
        return tensor
    totals = tensor.to(device)
    dist.all_reduce(totals)
    return totals.cpu()
