"""Batches prepared by worker processes, so that a GPU is not starved by the disk and the
preprocessing; and the training step's precision and memory format (the GPU path of both
training stages, `--loader-workers`, `--precision`, `--channels-last`).

`batch_loader(make, plans, workers)`: item k is `make(plans[k])`, a tuple of CPU tensors (a plan is
whatever picks one batch: tuple indices, appearance slots, a seed). workers = 0 reads in this
process; workers > 0 uses a torch DataLoader with that many worker processes (forked on Linux:
the memory-mapped dataset is inherited, not copied), in the same order, with pinned memory on
CUDA: a fixed seed gives the same batches either way (tests/test_gpu_path.py).
"""
from __future__ import annotations

import contextlib

import torch
from torch.utils.data import DataLoader, Dataset

from common.cli import user_error

PRECISIONS = ("fp32", "bf16", "fp16")


class _Planned(Dataset):
    def __init__(self, make, plans):
        self.make, self.plans = make, plans

    def __len__(self) -> int:
        return len(self.plans)

    def __getitem__(self, k):
        return self.make(self.plans[k])


def batch_loader(make, plans: list, workers: int = 0, pin_memory: bool = False):
    """An iterable of make(plan) for every plan, in order; `make` must be a module-level function
    (or a functools.partial of one) when workers > 0."""
    if workers == 0:
        return (make(plan) for plan in plans)
    return DataLoader(_Planned(make, plans), batch_size=None, shuffle=False, num_workers=workers,
                      pin_memory=pin_memory, prefetch_factor=4)


def to_device(tensors, device: torch.device, channels_last: bool = False):
    """Each tensor to the device (asynchronously from pinned memory); with channels_last, 4-D image
    batches in the NHWC memory layout the convolutions prefer on GPUs. None passes through."""
    out = []
    for t in tensors:
        if t is not None:
            t = t.to(device, non_blocking=True)
            if channels_last and t.dim() == 4:
                t = t.contiguous(memory_format=torch.channels_last)
        out.append(t)
    return out


def autocast(precision: str, device: torch.device):
    """The forward pass's precision: fp32 (no autocast), bf16 (CPU or CUDA) or fp16 (CUDA, with the
    GradScaler of `grad_scaler`). Losses are computed in float32 from the outputs."""
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16 if precision == "bf16" else torch.float16)


def grad_scaler(precision: str, device: torch.device) -> torch.amp.GradScaler:
    """Loss scaling for fp16 (its small exponent range underflows gradients); a no-op otherwise."""
    return torch.amp.GradScaler(device.type, enabled=precision == "fp16")


def check_precision(precision: str, device: torch.device) -> None:
    if precision not in PRECISIONS:
        user_error(f"--precision {precision!r} is not one of {PRECISIONS}")
    if precision == "fp16" and device.type != "cuda":
        user_error(f"--precision fp16 needs a CUDA device (here: {device}); on a CPU use bf16 or fp32")
