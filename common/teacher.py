"""The omni-view depth teacher (paper Fig. 2, Section III-C) and its input preprocessing.

    omni depth (B, 1, H, 4W) --split--> four quads (B*4, 1, H, W) --shared encoder--> (B*4, D)
    --> (B, 4D) ++ goal MLP on the last K goals (B, K*2) -> (B, G)
    --linear projection--> z1 (B, z_dim) --action MLP--> (B, 3)

The goal input is the last K goal positions in the robot frame, oldest first, padded at an
episode's start by repeating its first goal, exactly as the student's windows are
(`goal_history`; K = 1 is the paper's teacher, one goal position). A circling goal's motion is
visible only in such a history. `TeacherStream` drives a teacher step by step as on a robot,
keeping that history.

Preprocessing, one function used at training and in closed loop (evaluation, DAgger, export):
depth in metres is divided by the camera's max depth (6 m), so inputs lie in [0, 1] with 1 for
the far plane and the sky; no augmentation (depth does not change with appearance). The goal in
the robot frame is divided by 4 m (the arena size). Actions are the normalized ones in
[-1, 1]^3; the action head ends in tanh.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from common.checkpoint import check_trained_on, load_checkpoint
from common.dataset import window_indices
from common.encoders import make_encoder
from common.policy_parts import action_mlp, goal_mlp, preprocess_goal, split_quads
from common.world import NUM_CAMERAS, to_omni

def preprocess_omni_depth(omni_depth_m, max_depth: float) -> torch.Tensor:
    """(H, 4W) or (B, H, 4W) metres -> (B, 1, H, 4W) float32 in [0, 1]."""
    x = torch.as_tensor(np.asarray(omni_depth_m), dtype=torch.float32)
    x = x[None] if x.dim() == 2 else x
    return (x.clamp(0, max_depth) / max_depth)[:, None]


def teacher_goals(goal_local: np.ndarray, episode_start: np.ndarray, idx, history: int) -> torch.Tensor:
    """The teacher's goal input at tuples `idx`: goal_local (N, 2) m and episode_start (N,) of a split
    -> (B, K, 2) preprocessed, the last K goals oldest first, never across an episode's start."""
    windows = window_indices(episode_start, idx, history)  # (B, K)
    return preprocess_goal(np.asarray(goal_local)[windows].reshape(-1, 2)).reshape(len(windows), history, 2)


class TeacherPolicy(nn.Module):
    def __init__(self, encoder: str = "small_cnn", z_dim: int = 1024, goal_dim: int = 64, hidden: int = 256,
                 pretrained: str | None = None, goal_history: int = 1):
        super().__init__()
        if goal_history < 1:
            raise ValueError(f"goal_history {goal_history} must be >= 1 (1: the paper's single goal position)")
        self.goal_history = int(goal_history)
        self.encoder = make_encoder(encoder, in_channels=1, pretrained=pretrained)
        self.goal_mlp = goal_mlp(goal_dim, 2 * self.goal_history)
        self.projection = nn.Linear(NUM_CAMERAS * self.encoder.out_dim + goal_dim, z_dim)  # "LP" in Fig. 2
        self.action_mlp = action_mlp(z_dim, hidden)

    def embed(self, omni_depth: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, 4W), (B, K, 2) preprocessed goals, oldest first -> z1 (B, z_dim)."""
        b = omni_depth.shape[0]
        if goals.dim() != 3 or tuple(goals.shape[1:]) != (self.goal_history, 2):
            raise ValueError(f"this teacher takes goals (B, {self.goal_history}, 2) (the last goal_history = "
                             f"{self.goal_history} goal positions), got {list(goals.shape)}")
        features = self.encoder(split_quads(omni_depth))  # (B*4, D)
        features = features.reshape(b, -1)  # (B, 4D), quads in camera order
        return self.projection(torch.cat([features, self.goal_mlp(goals.reshape(b, -1))], dim=1))

    def forward(self, omni_depth, goals):
        """-> action (B, 3) in [-1, 1], z1 (B, z_dim)."""
        z = self.embed(omni_depth, goals)
        return self.action_mlp(z), z


class TeacherStream:
    """Drives a teacher as on a robot: per step the omni depth and the last K goals (padded at the
    episode start by repeating its first goal, as `teacher_goals` does for a dataset). Subclasses or
    callers supply `run(omni (1, 1, H, 4W), goals (1, K, 2)) -> action (3,)` as float32 numpy.

        policy.reset(); action = policy.act(rgb (4, H, W, 3), depth (4, H, W) m, goal_local (2,) m)
    """

    def __init__(self, goal_history: int, max_depth: float):
        self.goal_history, self.max_depth = goal_history, max_depth
        self.reset()

    def reset(self) -> None:
        self.goals = []

    def act(self, rgb, depth: np.ndarray, goal_local) -> np.ndarray:
        omni = preprocess_omni_depth(to_omni(depth), self.max_depth).numpy()  # (1, 1, H, 4W)
        goal = preprocess_goal(goal_local).numpy()  # (1, 2)
        if not self.goals:
            self.goals = [goal] * self.goal_history
        self.goals = self.goals[1:] + [goal]
        return np.asarray(self.run(omni, np.stack(self.goals, 1)), dtype=np.float32).reshape(3)  # goals (1, K, 2)


class TorchTeacherStream(TeacherStream):
    def __init__(self, model: TeacherPolicy, max_depth: float):
        self.model = model.eval()
        super().__init__(model.goal_history, max_depth)

    @torch.no_grad()
    def run(self, omni: np.ndarray, goals: np.ndarray) -> np.ndarray:
        return self.model(torch.from_numpy(omni), torch.from_numpy(goals))[0][0].numpy()


def teacher_goal_history(ckpt: dict, path) -> int:
    """K of a teacher checkpoint's goal input; a teacher.pt from before the goal history (one goal
    (B, 2), no goal_history recorded) is refused by name rather than failing on a shape."""
    if "goal_history" not in ckpt.get("model_args", {}):
        raise ValueError(f"teacher checkpoint {path} takes the old goal input (one goal position, (B, 2), written "
                         f"before goal_history existed); this code's teachers take the last K goals (B, K, 2) with K "
                         f"recorded in the checkpoint: retrain it (python train_teacher.py --run-dir {Path(path).parent}; "
                         f"--goal-history 1 for the paper's single goal)")
    return int(ckpt["model_args"]["goal_history"])


def load_teacher(path) -> TeacherPolicy:
    """Rebuild the teacher from a self-describing teacher.pt (weights only, no code), in eval mode."""
    return teacher_from_checkpoint(load_checkpoint(path, "teacher", "train_teacher.py"), path)


def teacher_from_checkpoint(ckpt: dict, path) -> TeacherPolicy:
    """The teacher a checkpoint already read describes (its goal input checked), in eval mode."""
    teacher_goal_history(ckpt, path)
    model = TeacherPolicy(**ckpt["model_args"])
    model.load_state_dict(ckpt["model"])
    return model.eval()


TEACHER_FIELDS = ("image_width", "image_height", "num_cameras", "camera")  # a teacher must match the data in these


def load_frozen_teacher(path: Path, z_dim: int, dataset_fields: dict, meta_path: Path) -> tuple[TeacherPolicy, dict]:
    """The teacher a student distils from (train_student.py --kd infonce), frozen, after checking that it was trained
    on images like the student's data (meta_path) and that its z1 has the student's z_dim. -> (teacher, what the
    student's checkpoint records of it). FileNotFoundError or ValueError naming the file otherwise."""
    if not path.is_file():
        raise FileNotFoundError(f"teacher checkpoint {path} does not exist: --kd infonce distils from it (run "
                                f"train_teacher.py --run-dir {path.parent} first), or pass --kd none")
    ckpt = load_checkpoint(path, "teacher", "train_teacher.py")
    teacher_goal_history(ckpt, path)  # an old goal input is named, not a shape mismatch
    check_trained_on(ckpt["dataset"], dataset_fields, TEACHER_FIELDS, f"teacher {path}", f"the student's data {meta_path}")
    if ckpt["model_args"]["z_dim"] != z_dim:
        raise ValueError(f"teacher {path} has z1 of dimension {ckpt['model_args']['z_dim']}, but the student's "
                         f"--z-dim is {z_dim}; InfoNCE needs them equal")
    teacher = teacher_from_checkpoint(ckpt, path)
    for p in teacher.parameters():
        p.requires_grad_(False)  # frozen while the student trains
    return teacher, {"path": str(path), "model_args": ckpt["model_args"], "metrics": {
        k: ckpt["metrics"].get(k) for k in ("ae_train", "ae_test")}}
