"""What the teacher and the student share, in one place both read: the goal's preprocessing (metres in
the robot frame divided by GOAL_SCALE, the arena size), the split of an omni image into its four camera
quads and back, and the goal and action MLPs (the action head ends in tanh: normalized actions in
[-1, 1]^3).
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn

from common.world import NUM_CAMERAS

GOAL_SCALE = 4.0  # m


def preprocess_goal(goal_local) -> torch.Tensor:
    """(2,) or (B, 2) metres in the robot frame -> (B, 2) float32."""
    g = torch.as_tensor(np.asarray(goal_local), dtype=torch.float32)
    return (g[None] if g.dim() == 1 else g) / GOAL_SCALE


def split_quads(omni: torch.Tensor) -> torch.Tensor:
    """(B, C, H, 4W) -> (B*4, C, H, W), camera order kept: quad k of sample b is row b*4 + k."""
    b, c, h, w4 = omni.shape
    if w4 % NUM_CAMERAS:
        raise ValueError(f"omni width {w4} is not divisible by {NUM_CAMERAS}")
    w = w4 // NUM_CAMERAS
    return omni.reshape(b, c, h, NUM_CAMERAS, w).permute(0, 3, 1, 2, 4).reshape(b * NUM_CAMERAS, c, h, w)


def join_quads(quads: torch.Tensor) -> torch.Tensor:
    """(B*4, C, H, W) -> (B, C, H, 4W); the exact inverse of split_quads."""
    bk, c, h, w = quads.shape
    b = bk // NUM_CAMERAS
    return quads.reshape(b, NUM_CAMERAS, c, h, w).permute(0, 2, 3, 1, 4).reshape(b, c, h, NUM_CAMERAS * w)


def goal_mlp(goal_dim: int, inputs: int = 2) -> nn.Module:
    return nn.Sequential(nn.Linear(inputs, goal_dim), nn.ReLU(), nn.Linear(goal_dim, goal_dim), nn.ReLU())


def action_mlp(z_dim: int, hidden: int) -> nn.Module:
    return nn.Sequential(nn.Linear(z_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, 3), nn.Tanh())
