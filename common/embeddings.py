"""The evaluation's embedding analyses (paper IV-B), used by evaluate.py: the same poses rendered
under several appearances and embedded by each policy (z1 of the teacher, z2 of a student, and the
image encoder's features), the cross-scene similarity (the paper's mu), cross-appearance retrieval,
the z2-vs-z1 alignment in groups of equal composition across splits, and Grad-CAM attention.

Shapes: embeddings of the same P poses under S scenes are (S, P, z); a trajectory's embeddings are
(P_t, z); groups are index arrays into trajectories laid end to end.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from common.cli import user_error
from common.dataset import EpisodeDataset, window_indices
from common.env import NavEnv, to_robot_frame
from common.expert import make_expert
from common.geometry import make_layout
from common.io import atomic_write_bytes
from common.policy_parts import preprocess_goal, split_quads
from common.scenes import TRAIN_SCENES
from common.saliency import fullgrad_map, normalize_maps
from common.student import StudentPolicy, dataset_z2, preprocess_frames, select_views, student_inputs
from common.teacher import preprocess_omni_depth, teacher_goals
from common.world import CameraModel, World, to_omni


def expert_trajectories(expert_kind, expert_path, options: list[dict], steps: int, max_steps: int) -> list[dict]:
    """The expert's poses and goals along the first `steps` steps of each episode in `options`."""
    env, expert, out = NavEnv(obs_mode="state", max_steps=max_steps), make_expert(expert_kind, expert_path), []
    for opts in options:
        obs, info = env.reset(seed=0, options=opts)
        expert.reset(env.layout)
        poses, goals = [], []
        while len(poses) < steps:
            poses.append(info["pose"]), goals.append(info["goal"])
            obs, _, terminated, truncated, info = env.step(expert.act(obs, info["pose"], info["goal"]))
            if terminated or truncated:
                break
        out.append({"options": opts, "pose": np.array(poses), "goal_world": np.array(goals)})
    return out


@torch.no_grad()
def trajectory_embeddings(policies: dict, trajectories: list[dict], scenes: list[str], world: World) -> dict:
    """Render trajectory t under scenes[t] and embed every pose: {policy: [(P_t, z), ...]} for z (z1
    of the teacher, z2 of a student over the trajectory's own window) and {policy + '/image':
    [(P_t, D), ...]} for the image encoder's features of the pose's own frame (views concatenated)."""
    max_depth = world.camera.max_depth
    out = {}
    for traj, scene in zip(trajectories, scenes):
        world.load(make_layout(traj["options"]["layout_seed"], traj["options"]["density"],
                               traj["options"]["goal_mode"]), scene)
        rgb, depth = zip(*(world.render(p) for p in traj["pose"]))
        rgb, depth = np.stack(rgb), np.stack(depth)  # (P, 4, H, W, 3), (P, 4, H, W)
        goal = np.stack([to_robot_frame(p, g - p[:2]) for p, g in zip(traj["pose"], traj["goal_world"])])
        for name, model in policies.items():
            if name == "teacher":
                omni = preprocess_omni_depth(np.stack([to_omni(d) for d in depth]), max_depth)  # (P, 1, H, 4W)
                windows = window_indices(np.zeros(len(goal), np.int64), np.arange(len(goal)), model.goal_history)
                z = model.embed(omni, preprocess_goal(goal[windows].reshape(-1, 2)).reshape(len(goal), -1, 2))
                image = model.encoder(split_quads(omni)).reshape(len(goal), -1)  # (P, 4D)
            elif model.memory == "episode":  # the state carried along the trajectory, as it drives
                views = select_views(rgb if model.modality == "rgb" else depth, model.modality, model.view)
                frames = preprocess_frames(views[None], model.modality, max_depth)  # (1, P, C, H, V*W)
                z = model(frames, preprocess_goal(goal)[None])[1][0]
                image = model.encode_frames(frames[0])  # (P, V*D)
            else:
                windows = window_indices(np.zeros(len(goal), np.int64), np.arange(len(goal)), model.window)  # (P, T)
                views = select_views(rgb if model.modality == "rgb" else depth, model.modality, model.view)
                frames = preprocess_frames(views[windows], model.modality, max_depth)  # (P, T, C, H, V*W)
                goals = preprocess_goal(goal[windows].reshape(-1, 2)).reshape(len(goal), model.window, 2)
                z = model(frames, goals)[1]
                image = model.encode_frames(frames[:, -1])  # (P, V*D); (P, 0) for the blind control
            out.setdefault(name, []).append(z.numpy())
            out.setdefault(name + "/image", []).append(image.numpy())
    return out


def scene_embeddings(policies: dict, trajectories: list[dict], scenes: list[str], camera: CameraModel):
    """The same P poses (all trajectories) rendered under each of S scenes: ({policy: (S, P, z)},
    {policy: (S, P, D)} image features)."""
    per_scene = []
    with World(camera) as world:
        for scene in scenes:
            per_scene.append(trajectory_embeddings(policies, trajectories, [scene] * len(trajectories), world))
    z = {n: np.stack([np.concatenate(e[n]) for e in per_scene]) for n in policies}
    image = {n: np.stack([np.concatenate(e[n + "/image"]) for e in per_scene]) for n in policies}
    return z, image


def similarity_summary(emb: np.ndarray, scenes: list[str], training=tuple(TRAIN_SCENES)) -> dict:
    """Mean cosine similarity of embeddings at the same pose across scenes (the paper's mu), the
    per-pair matrix, the mean between `training` scenes and the others, and for reference the
    similarity of different poses within one scene."""
    unit = emb / np.maximum(np.linalg.norm(emb, axis=-1, keepdims=True), 1e-12)  # (S, P, z)
    s, p = unit.shape[:2]
    matrix = np.einsum("apz,bpz->ab", unit, unit) / p  # (S, S)
    off = ~np.eye(s, dtype=bool)
    train = [i for i, n in enumerate(scenes) if n in training]
    other = [i for i in range(s) if i not in train]
    within = np.einsum("apz,aqz->apq", unit, unit)  # (S, P, P)
    different_pose = (within.sum((1, 2)) - np.trace(within, axis1=1, axis2=2)) / max(p * (p - 1), 1)
    return {"scenes": scenes, "matrix": matrix.round(4).tolist(), "mean_across_scenes": float(matrix[off].mean()),
            "mean_train_vs_test": float(matrix[np.ix_(train, other)].mean()) if train and other else None,
            "different_pose_same_scene": float(different_pose.mean())}


def cross_appearance_retrieval(features: np.ndarray, trajectory: np.ndarray, step: np.ndarray, scenes: list[str],
                               training=tuple(TRAIN_SCENES), tolerance: int = 2) -> dict | None:
    """Is a pose's nearest neighbour (cosine) in another scene the same pose? features (S, P, D) of
    the same P poses under S scenes; a hit is the same trajectory within `tolerance` steps (adjacent
    poses look alike). Top-1 over ordered scene pairs, training-vs-held-out pairs apart, and chance
    (the mean fraction of candidates that count as hits). None for features of size 0 (blind)."""
    if features.shape[-1] == 0:
        return None
    unit = features / np.maximum(np.linalg.norm(features, axis=-1, keepdims=True), 1e-12)
    hit_set = (trajectory[:, None] == trajectory[None, :]) & (np.abs(step[:, None] - step[None, :]) <= tolerance)  # (P, P)
    train = [i for i, n in enumerate(scenes) if n in training]
    top1 = np.full((len(scenes), len(scenes)), np.nan)
    for a in range(len(scenes)):
        for b in range(len(scenes)):
            if a != b:
                nearest = (unit[a] @ unit[b].T).argmax(axis=1)  # (P,)
                top1[a, b] = hit_set[np.arange(len(nearest)), nearest].mean()
    cross = [(a, b) for a in train for b in range(len(scenes)) if b not in train]
    return {"top1": float(np.nanmean(top1)), "top1_train_vs_held_out": float(np.mean([top1[a, b] for a, b in cross]))
            if cross else None, "chance": float(hit_set.mean()), "tolerance_steps": tolerance}


def encoder_feature_layer(encoder):
    """The encoder's last spatial feature map: layer4 of a ResNet, the last ReLU of the small CNN."""
    encoder = getattr(encoder, "encoder", encoder)  # ViSaRL's: the encoder behind its saliency predictor
    return encoder.layer4 if hasattr(encoder, "layer4") else encoder.features[-2]


def grad_cam(model: StudentPolicy, frames: torch.Tensor, goals: torch.Tensor) -> np.ndarray:
    """Grad-CAM of the action's norm w.r.t. the last frame's final feature map: (H, V*W) in [0, 1]."""
    store = {}

    def keep(module, inputs, output):  # returns None: the output is left unchanged
        store["features"] = output
        output.register_hook(lambda grad: store.__setitem__("grad", grad))

    handle = encoder_feature_layer(model.encoder).register_forward_hook(keep)
    try:
        model.zero_grad()
        action = model(frames, goals)[0]  # (1, 3); memory "episode": (1, P, 3), every step's
        (action[:, -1] if action.dim() == 3 else action).norm().backward()
    finally:
        handle.remove()
    features, grad = store["features"][-model.views:], store["grad"][-model.views:]  # the last frame's views
    cam = torch.relu((grad.mean((2, 3), keepdim=True) * features).sum(1)).detach().numpy()  # (V, h, w)
    h, w = frames.shape[-2], frames.shape[-1] // model.views
    cam = np.concatenate([cv2.resize(c, (w, h), interpolation=cv2.INTER_LINEAR) for c in cam], axis=1)
    return cam / cam.max() if cam.max() > 0 else cam


# ----------------------------------------------------------------------------------------------
# z2 against z1: does the student's embedding land on the teacher's, and does it where it never trained?
# ----------------------------------------------------------------------------------------------
def dataset_groups(data: EpisodeDataset, episodes_per_group: int, groups: int, seed: int) -> list[np.ndarray]:
    """Random groups of tuple indices of a recorded split: each holds one random tuple of each of
    `episodes_per_group` distinct episodes drawn at random (fixed seed)."""
    starts = data.starts
    ends = np.append(starts[1:], len(data))
    if len(starts) < episodes_per_group:
        user_error(f"--alignment-episodes {episodes_per_group}: the split {data.split_dir} has only "
                   f"{len(starts)} episodes")
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(groups):
        chosen = rng.choice(len(starts), episodes_per_group, replace=False)
        out.append(np.array([rng.integers(starts[e], ends[e]) for e in chosen]))
    return out


def trajectory_groups(lengths: list[int], groups: int, seed: int) -> list[np.ndarray]:
    """Random groups over trajectories laid end to end: one random pose of every trajectory each."""
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    rng = np.random.default_rng(seed)
    return [np.array([o + rng.integers(n) for o, n in zip(offsets, lengths)]) for _ in range(groups)]


def alignment_scores(z_teacher: torch.Tensor, z_student: torch.Tensor, groups: list[np.ndarray]) -> dict:
    """Mean cos(z1_i, z2_i) over the grouped tuples, and InfoNCE's top-1: how often z2 of a tuple is
    nearest to its own z1 among its group's (chance: 1 / group size)."""
    idx = np.concatenate(groups)
    cos = torch.nn.functional.cosine_similarity(z_teacher[idx], z_student[idx]).mean().item()
    hits = []
    for g in groups:
        logits = torch.nn.functional.normalize(z_teacher[g], dim=1) @ torch.nn.functional.normalize(z_student[g], dim=1).T
        hits.append(logits.argmax(1).eq(torch.arange(len(g))).float().mean().item())
    return {"cosine": cos, "top1": float(np.mean(hits)), "chance": 1.0 / len(groups[0]), "groups": len(groups),
            "episodes_per_group": len(groups[0])}


@torch.no_grad()
def alignment_with_teacher(students: dict, teacher, train_data: EpisodeDataset, trajectory_splits: dict,
                           episodes_per_group: int, groups: int, seed: int, max_depth: float) -> dict:
    """{student: {split: alignment_scores}} on three splits with equal group composition: recorded
    training tuples ('train'), and expert trajectories on new layouts rendered in the training
    appearances and in held-out ones (trajectory_splits: {split: trajectory_embeddings output})."""
    students = {n: m for n, m in students.items() if m.lstm.hidden_size == teacher.projection.out_features}
    out = {n: {} for n in students}
    groups_train = dataset_groups(train_data, episodes_per_group, groups, seed)
    idx = np.concatenate(groups_train)
    z1 = teacher.embed(preprocess_omni_depth(np.stack([train_data.omni_depth(int(i)) for i in idx]), max_depth),
                       teacher_goals(train_data.goal_local, train_data.tuple_episode_start, idx, teacher.goal_history))
    local = [np.arange(k * episodes_per_group, (k + 1) * episodes_per_group) for k in range(groups)]
    for name, model in students.items():
        z2 = dataset_z2(model, train_data, idx, max_depth)
        out[name]["train"] = alignment_scores(z1, z2, local)
    for split, emb in trajectory_splits.items():
        lengths = [len(e) for e in emb["teacher"]]
        split_groups = trajectory_groups(lengths, groups, seed)
        z1 = torch.from_numpy(np.concatenate(emb["teacher"]))
        for name in students:
            out[name][split] = alignment_scores(z1, torch.from_numpy(np.concatenate(emb[name])), split_groups)
    return out


def fullgrad_attention(model: StudentPolicy, frames: torch.Tensor, goals: torch.Tensor) -> np.ndarray:
    """FullGrad (common/saliency.py, RoboSaGA's form: the encoder's features summed, eval mode) of the
    window's last frame, rescaled to [0, 1]: (H, V*W)."""
    frame = frames[:, -1]  # (1, C, H, V*W)
    views = split_quads(frame) if model.views > 1 else frame
    maps = normalize_maps(fullgrad_map(model.encoder, views))[:, 0]  # (V, H, W)
    return torch.cat(list(maps), dim=1).numpy()


def colour_bar(height: int, width: int = 14) -> np.ndarray:
    """A vertical JET bar, 1 at the top and 0 at the bottom, (height, width, 3) BGR uint8."""
    ramp = np.linspace(255, 0, height).astype(np.uint8)[:, None].repeat(width, 1)
    return cv2.applyColorMap(ramp, cv2.COLORMAP_JET)


def attention_figure(students: dict, data: EpisodeDataset, count: int, max_depth: float, path: Path,
                     method: str = "fullgrad") -> list[str]:
    """Rows: RGB, depth, then one attention row per RGB single-view student (FullGrad, the paper's, or
    Grad-CAM), each with its colour bar (0 blue .. 1 red); columns: test frames."""
    picks = np.linspace(0, len(data) - 1, count).round().astype(int)
    rows = {"RGB (front)": [], "depth (front)": []}
    for i in picks:
        rgb, depth = data.views(int(i))
        rows["RGB (front)"].append(cv2.cvtColor(rgb[0], cv2.COLOR_RGB2BGR))
        rows["depth (front)"].append(cv2.applyColorMap((255 * (1 - np.clip(depth[0] / max_depth, 0, 1))).astype(np.uint8),
                                                       cv2.COLORMAP_VIRIDIS))
    attention = fullgrad_attention if method == "fullgrad" else grad_cam
    for name, model in students.items():
        images, empty = [], 0
        for i in picks:
            cam = attention(model, *student_inputs(model, data, int(i), max_depth))
            empty += cam.max() == 0
            heat = cv2.applyColorMap((255 * cam).astype(np.uint8), cv2.COLORMAP_JET)
            base = cv2.cvtColor(data.views(int(i))[0][0], cv2.COLOR_RGB2BGR)
            images.append(cv2.addWeighted(base, 0.5, heat, 0.5, 0))
        # An all-zero map (uniform blue) means no positive evidence survived Grad-CAM's ReLU: say so.
        note = f"; {empty}/{len(picks)} all zero" if empty else ""
        rows[f"{'FullGrad' if method == 'fullgrad' else 'Grad-CAM'} {name}: 0 blue..1 red{note}"] = \
            images + [colour_bar(images[0].shape[0])]
    scale = max(1, 192 // rows["RGB (front)"][0].shape[1])
    strips = []
    bar_width = colour_bar(1).shape[1]
    for label, images in rows.items():
        if not label.startswith(("FullGrad", "Grad-CAM")):  # the image rows: a blank where the maps have their bar
            images = images + [np.full((images[0].shape[0], bar_width, 3), 255, np.uint8)]
        strip = np.concatenate([cv2.resize(im, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST) for im in images], 1)
        band = np.full((18, strip.shape[1], 3), 255, np.uint8)
        cv2.putText(band, label, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        strips += [band, strip]
    atomic_write_bytes(path, cv2.imencode(".png", np.concatenate(strips, 0))[1].tobytes())
    return list(rows)
