"""Where training runs: the device named on the command line, and the DDP process group under torchrun.

The device is a run-time choice, not part of a run's configuration (a checkpoint resumes on any device).
"""
from __future__ import annotations

import os

import torch

from dcmm.errors import InputError


def resolve_device(device: str = "cpu") -> torch.device:
    """``cpu``, ``cuda`` (``cuda:N``) or ``auto`` (CUDA when available) as a torch.device."""
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise InputError(f"device {device!r}: give cpu, cuda, cuda:N or auto") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {device!r}: this machine has no CUDA device (or this torch build has no CUDA); "
                         "use --device cpu or auto")
    return dev


def init_distributed(device: str = "cpu") -> bool:
    """Join the process group when launched by torchrun: NCCL for CUDA (one GPU per rank, by
    LOCAL_RANK), gloo for the CPU."""
    import torch.distributed as dist

    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or dist.is_initialized():
        return dist.is_available() and dist.is_initialized()
    if resolve_device(device).type == "cuda":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group(backend="nccl")
    else:
        dist.init_process_group(backend="gloo")
    return True


def rank_device(device: str = "cpu") -> torch.device:
    """This process's device: under torchrun with CUDA, the GPU of its LOCAL_RANK."""
    dev = resolve_device(device)
    if dev.type == "cuda" and dev.index is None and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return dev


def rank_and_world() -> tuple[int, int]:
    """(rank, world size) of this process; (0, 1) outside a process group."""
    import torch.distributed as dist

    return (dist.get_rank(), dist.get_world_size()) if dist.is_available() and dist.is_initialized() else (0, 1)
