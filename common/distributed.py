"""Devices and data-parallel training for the two training stages (train_teacher.py, train_student.py).

    python train_student.py --device auto ...                               # one process: CUDA if present
    torchrun --nproc_per_node 4 train_student.py --preset paper --device auto   # DistributedDataParallel

Under torchrun (WORLD_SIZE > 1) each process takes every world-th sample of the epoch's shuffled
order (the order is cut to a multiple of the world size, so every process runs the same number of
steps), `--batch-size` is per process, gradients are averaged by DistributedDataParallel, and only
rank 0 evaluates and writes files; the others wait at barriers. The backend is NCCL on GPUs and
gloo on CPUs (the tests run two gloo processes).
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as torch_dist
from torch.nn.parallel import DistributedDataParallel

from common.cli import user_error


@dataclass
class Dist:
    rank: int
    world_size: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        user_error(f"--device {name}: CUDA is not available on this machine; allowed here: cpu, auto")
    try:
        device = torch.device(name)
    except RuntimeError:  # e.g. cuda:abc
        device = None
    if device is None or device.type not in ("cpu", "cuda"):
        user_error(f"--device {name!r} is not a device; allowed: auto, cpu, cuda, cuda:N")
    if device.type == "cuda" and (device.index or 0) >= torch.cuda.device_count():
        user_error(f"--device {name}: this machine has {torch.cuda.device_count()} CUDA device(s); "
                   f"allowed: cuda:0 ... cuda:{torch.cuda.device_count() - 1}, cpu, auto")
    return device


def init(device_name: str) -> Dist:
    """One process per device under torchrun, else a single process on --device."""
    device = resolve_device(device_name)
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size == 1:
        return Dist(0, 1, device)
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
    torch_dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Dist(torch_dist.get_rank(), world_size, device)


def wrap(model: torch.nn.Module, dist: Dist) -> torch.nn.Module:
    model = model.to(dist.device)
    if dist.world_size == 1:
        return model
    return DistributedDataParallel(model, device_ids=[dist.device.index] if dist.device.type == "cuda" else None)


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    return model.module if isinstance(model, DistributedDataParallel) else model


def shard(order: np.ndarray, dist: Dist) -> np.ndarray:
    """This process's share of an epoch's order: every world-th sample, equal lengths on all ranks."""
    usable = len(order) // dist.world_size * dist.world_size
    return order[:usable][dist.rank::dist.world_size]


def barrier(dist: Dist) -> None:
    if dist.world_size > 1:
        torch_dist.barrier()


def finish(dist: Dist) -> None:
    if dist.world_size > 1:
        torch_dist.barrier()
        torch_dist.destroy_process_group()
