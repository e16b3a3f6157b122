"""The omni-view depth teacher (paper Fig. 2, Section III-C) and its input preprocessing.

    omni depth (B, 1, H, 4W) --split--> four quads (B*4, 1, H, W) --shared encoder--> (B*4, D)
    --> (B, 4D) ++ goal MLP (B, G) --linear projection--> z1 (B, z_dim) --action MLP--> (B, 3)

Preprocessing, one function used at training and in closed loop (evaluation, DAgger, export):
depth in metres is divided by the camera's max depth (6 m), so inputs lie in [0, 1] with 1 for
the far plane and the sky; no augmentation (depth does not change with appearance). The goal in
the robot frame is divided by 4 m (the arena size). Actions are the normalized ones in
[-1, 1]^3; the action head ends in tanh.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn

from common.checkpoint import load_checkpoint
from common.encoders import make_encoder
from common.world import NUM_CAMERAS

GOAL_SCALE = 4.0  # m


def preprocess_omni_depth(omni_depth_m, max_depth: float) -> torch.Tensor:
    """(H, 4W) or (B, H, 4W) metres -> (B, 1, H, 4W) float32 in [0, 1]."""
    x = torch.as_tensor(np.asarray(omni_depth_m), dtype=torch.float32)
    x = x[None] if x.dim() == 2 else x
    return (x.clamp(0, max_depth) / max_depth)[:, None]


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


def goal_mlp(goal_dim: int) -> nn.Module:
    return nn.Sequential(nn.Linear(2, goal_dim), nn.ReLU(), nn.Linear(goal_dim, goal_dim), nn.ReLU())


def action_mlp(z_dim: int, hidden: int) -> nn.Module:
    return nn.Sequential(nn.Linear(z_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, 3), nn.Tanh())


class TeacherPolicy(nn.Module):
    def __init__(self, encoder: str = "small_cnn", z_dim: int = 1024, goal_dim: int = 64, hidden: int = 256,
                 pretrained: str | None = None):
        super().__init__()
        self.encoder = make_encoder(encoder, in_channels=1, pretrained=pretrained)
        self.goal_mlp = goal_mlp(goal_dim)
        self.projection = nn.Linear(NUM_CAMERAS * self.encoder.out_dim + goal_dim, z_dim)  # "LP" in Fig. 2
        self.action_mlp = action_mlp(z_dim, hidden)

    def embed(self, omni_depth: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, 4W), (B, 2) -> z1 (B, z_dim)."""
        b = omni_depth.shape[0]
        features = self.encoder(split_quads(omni_depth))  # (B*4, D)
        features = features.reshape(b, -1)  # (B, 4D), quads in camera order
        return self.projection(torch.cat([features, self.goal_mlp(goal)], dim=1))

    def forward(self, omni_depth, goal):
        """-> action (B, 3) in [-1, 1], z1 (B, z_dim)."""
        z = self.embed(omni_depth, goal)
        return self.action_mlp(z), z


def load_teacher(path) -> TeacherPolicy:
    """Rebuild the teacher from a self-describing teacher.pt (weights only, no code), in eval mode."""
    ckpt = load_checkpoint(path, "teacher", "train_teacher.py")
    model = TeacherPolicy(**ckpt["model_args"])
    model.load_state_dict(ckpt["model"])
    return model.eval()
