"""Checkpoint files: written atomically, read as weights only (no code runs from a checkpoint)."""
from __future__ import annotations

import io
from pathlib import Path

import torch

from common.io import atomic_write_bytes


def save_checkpoint(path, ckpt: dict) -> None:
    """torch.save into memory, then an atomic replace: a crash never leaves half a file."""
    buffer = io.BytesIO()
    torch.save(ckpt, buffer)
    atomic_write_bytes(path, buffer.getvalue())


def check_trained_on(recorded: dict, wanted: dict, keys, checkpoint_label: str, data_label: str) -> None:
    """Refuse a checkpoint whose recorded dataset fields differ from the data at hand, naming both values."""
    for key in keys:
        if recorded.get(key) != wanted[key]:
            raise ValueError(f"{checkpoint_label} was trained on {key} = {recorded.get(key)!r}, but {data_label} "
                             f"has {key} = {wanted[key]!r}")


def load_checkpoint(path, what: str, producer: str) -> dict:
    """torch.load(weights_only=True) with errors that name the file: `what` is e.g. 'teacher',
    `producer` the stage script that writes it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} checkpoint {path} does not exist (run {producer} first)")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"{what} checkpoint {path} is not a readable torch checkpoint: {exc}") from exc
