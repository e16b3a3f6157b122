"""The imitation loss both policies train with (paper Eq. 2 for the teacher, Eq. 4 for the student)."""
from __future__ import annotations

import torch

ACTION_LOSSES = ("l2", "mse")


def action_loss(predicted: torch.Tensor, expert: torch.Tensor, kind: str, reduction: str = "mean") -> torch.Tensor:
    """Normalized actions (B, 3) -> a scalar. l2: the per-sample Euclidean norm ||a_S - a_E||_2, as the paper
    writes it; mse: the per-sample mean of squares. Averaged over the batch (reduction='sum': summed).

    At action errors of about 0.2 per component, l2 is about 0.35 per sample and mse 0.04: l2 weighs
    the actions several times more against the contrastive term of Eq. 3."""
    if kind not in ACTION_LOSSES:
        raise ValueError(f"action loss {kind!r} is not one of {ACTION_LOSSES}")
    difference = predicted - expert
    per_sample = torch.linalg.vector_norm(difference, dim=1) if kind == "l2" else (difference ** 2).mean(1)
    return per_sample.sum() if reduction == "sum" else per_sample.mean()
