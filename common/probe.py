"""How much omni-view context an embedding carries: a linear (ridge) probe from z to what only a
view all around the robot knows.

Targets per tuple, from the layout's exact geometry (`ray_cast`, `closest_obstacle_points`), in the
robot frame:
    free_front, free_left, free_back, free_right   free distance along each camera's axis (m,
                                                   clipped at 4 m); three of the four are outside
                                                   the front camera's field of view
    nearest_cos, nearest_sin                       bearing of the nearest obstacle surface
    nearest_distance                               its distance (m, clipped at 2 m)

The probe is fitted on training tuples and scored (R^2 per target, and their mean) on held-out
tuples of other layouts; the ridge strength is chosen on a validation fifth of the training
tuples, by episode. An embedding that encodes the surroundings scores near 1; one that knows only
the goal (the blind reference) shows what the goal alone predicts.
"""
from __future__ import annotations

import numpy as np
import torch

from common.env import to_robot_frame
from common.geometry import closest_obstacle_points, make_layout, ray_cast, wall_clearance
from common.world import CAMERA_YAW_OFFSETS_DEG

TARGETS = ("free_front", "free_left", "free_back", "free_right", "nearest_cos", "nearest_sin", "nearest_distance")
FREE_CLIP, NEAREST_CLIP = 4.0, 2.0  # m
ALPHAS = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0)


def probe_targets(layout, poses: np.ndarray) -> np.ndarray:
    """(P, 3) poses x, y, yaw in one layout -> (P, len(TARGETS)) float64."""
    out = []
    offsets = np.deg2rad(CAMERA_YAW_OFFSETS_DEG)
    for x, y, yaw in np.asarray(poses, dtype=np.float64):
        free = np.minimum(ray_cast([x, y], yaw + offsets, layout, FREE_CLIP), FREE_CLIP)  # (4,)
        points, distances = closest_obstacle_points([x, y], layout)
        if len(distances) and distances.min() <= wall_clearance([[x, y]])[0]:
            delta = points[int(np.argmin(distances))] - [x, y]
            distance = float(distances.min())
        else:  # the nearest surface is a wall: the foot of the perpendicular to the nearest one
            axis = int(np.argmax(np.abs([x, y])))
            delta = np.zeros(2)
            delta[axis] = np.sign([x, y][axis]) * wall_clearance([[x, y]])[0]
            distance = float(wall_clearance([[x, y]])[0])
        bearing = to_robot_frame([x, y, yaw], delta)
        bearing = bearing / max(np.linalg.norm(bearing), 1e-9)
        out.append([*free, bearing[0], bearing[1], min(distance, NEAREST_CLIP)])
    return np.array(out)


def dataset_targets(data, idx: np.ndarray) -> np.ndarray:
    """Probe targets (len(idx), len(TARGETS)) at tuples `idx` of an EpisodeDataset."""
    out = np.zeros((len(idx), len(TARGETS)))
    episode_of = data.episode_of[idx]
    for e in np.unique(episode_of):
        info = data.episodes[e]["info"]
        layout = make_layout(info["layout_seed"], info["density"], info["goal_mode"])
        rows = np.nonzero(episode_of == e)[0]
        out[rows] = probe_targets(layout, data.pose[idx[rows]])
    return out


def ridge_fit(x: np.ndarray, y: np.ndarray, alpha: float):
    """Ridge regression with an unpenalized intercept on standardized features: returns a function
    x (N, D) -> (N, K). The solve is (Xs^T Xs + alpha I) W = Xs^T (y - mean y)."""
    mean, std = x.mean(0), x.std(0) + 1e-8
    xs = (x - mean) / std
    y_mean = y.mean(0)
    w = np.linalg.solve(xs.T @ xs + alpha * np.eye(x.shape[1]), xs.T @ (y - y_mean))
    return lambda q: ((q - mean) / std) @ w + y_mean


def r2_scores(y_true: np.ndarray, y_pred: np.ndarray) -> np.ndarray:
    """(K,) coefficient of determination per target: 1 - SS_res / SS_tot."""
    ss_res = ((y_true - y_pred) ** 2).sum(0)
    ss_tot = ((y_true - y_true.mean(0)) ** 2).sum(0)
    return 1 - ss_res / np.maximum(ss_tot, 1e-12)


def linear_probe(train_x, train_y, train_groups, test_x, test_y) -> dict:
    """Fit on the training tuples (ridge strength chosen on a validation fifth of them, split by
    `train_groups`, e.g. episodes), refit on all of them, score R^2 on the test tuples."""
    train_x, test_x = np.asarray(train_x, np.float64), np.asarray(test_x, np.float64)
    groups = np.unique(train_groups)
    held = np.isin(train_groups, groups[np.random.default_rng(0).permutation(len(groups))[:max(1, len(groups) // 5)]])
    if held.all() or not held.any():
        held = np.arange(len(train_x)) % 5 == 0
    scores = {a: r2_scores(train_y[held], ridge_fit(train_x[~held], train_y[~held], a)(train_x[held])).mean()
              for a in ALPHAS}
    alpha = max(scores, key=scores.get)
    r2 = r2_scores(test_y, ridge_fit(train_x, train_y, alpha)(test_x))
    return {"r2_mean": float(r2.mean()), "r2": dict(zip(TARGETS, map(float, r2))), "alpha": alpha,
            "train_tuples": len(train_x), "test_tuples": len(test_x), "dim": int(train_x.shape[1])}


def probe_picks(data, n: int) -> np.ndarray:
    """n tuples spread evenly over a split (every episode represented)."""
    return np.unique(np.linspace(0, len(data) - 1, min(n, len(data))).round().astype(np.int64))


@torch.no_grad()
def teacher_features(teacher, data, idx: np.ndarray, max_depth: float, batch_size: int = 256) -> dict:
    """{'z1': (N, z), 'goal only': (N, G)} at tuples idx: the teacher's embedding and its goal MLP's
    output alone (the blind reference: what the goal history alone gives)."""
    from common.teacher import preprocess_omni_depth, teacher_goals
    z, g = [], []
    for start in range(0, len(idx), batch_size):
        i = idx[start:start + batch_size]
        depth = preprocess_omni_depth(np.stack([data.omni_depth(int(k)) for k in i]), max_depth)
        goals = teacher_goals(data.goal_local, data.tuple_episode_start, i, teacher.goal_history)
        z.append(teacher.embed(depth, goals).numpy())
        g.append(teacher.goal_mlp(goals.reshape(len(i), -1)).numpy())
    return {"z1": np.concatenate(z), "goal only": np.concatenate(g)}


@torch.no_grad()
def student_features(student, data, idx: np.ndarray, max_depth: float, batch_size: int = 128) -> np.ndarray:
    """z2 (N, z) of a student at tuples idx, as it drives (common.student.dataset_z2: over its own windows)."""
    from common.student import dataset_z2
    out = []
    for start in range(0, len(idx), batch_size):
        out.append(dataset_z2(student, data, idx[start:start + batch_size], max_depth).numpy())
    return np.concatenate(out)


def probe_embeddings(features_train: dict, features_test: dict, train_data, test_data, train_idx, test_idx) -> dict:
    """{name: linear_probe result} for each embedding, on the same tuples and targets."""
    y_train, y_test = dataset_targets(train_data, train_idx), dataset_targets(test_data, test_idx)
    groups = train_data.episode_of[train_idx]
    return {name: linear_probe(features_train[name], y_train, groups, features_test[name], y_test)
            for name in features_train}


def probe_policies(models: dict, train_data, test_data, tuples: int, max_depth: float) -> dict:
    """evaluate.py's probe: every policy's embedding (the teacher's z1 and its goal-only reference, each
    student's z2) at `tuples` training tuples and half as many test tuples -> probe_embeddings' scores."""
    picks = {"train": probe_picks(train_data, tuples), "test": probe_picks(test_data, tuples // 2)}
    features = {"train": {}, "test": {}}
    for split, data in (("train", train_data), ("test", test_data)):
        for name, model in models.items():
            if name == "teacher":
                f = teacher_features(model, data, picks[split], max_depth)
                features[split]["teacher z1"], features[split]["goal only"] = f["z1"], f["goal only"]
            else:
                features[split][f"{name} z2"] = student_features(model, data, picks[split], max_depth)
    return probe_embeddings(features["train"], features["test"], train_data, test_data, picks["train"], picks["test"])
