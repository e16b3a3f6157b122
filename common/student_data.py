"""The student's data in memory: each split's tuples as arrays (the student's views only, in every
appearance slot the recording pairs), the teacher's z1 of every tuple, the batches an epoch draws (paired
or from one appearance), windows as index arrays (never across an episode's start) turned into the
student's input, and the action error of a student over them. train_student.py trains on them and reports its
AE with them (deploy/bag_to_dataset.py too, on a robot's bag); the tests and benchmarks build batches with them.
"""
from __future__ import annotations

import zlib

import numpy as np
import torch

from common.dataset import EpisodeDataset, window_indices
from common.policy_parts import preprocess_goal
from common.student import augment_color, select_views, stored_to_input
from common.teacher import preprocess_omni_depth, teacher_goals


def appearance_code(name: str) -> int:
    """A stable integer for an appearance name (equal names, equal codes, in every split and round)."""
    return zlib.crc32(name.encode())


def load_tuples(data: EpisodeDataset, modality: str, view: str) -> dict:
    """The tuples of a split as arrays: frames (N, K, V, H, W, 3) uint8 or (N, K, V, H, W) uint16 mm in
    each of the K appearances the split pairs, appearance (N, K) codes, goal (N, 2), action (N, 3),
    pose (N, 3), layout (N,) layout seed, episode_start (N,)."""
    if modality == "rgb":
        frames = np.concatenate([select_views(data.episode_rgb(e), modality, view) for e in data.episodes])
    else:  # depth does not change with appearance: one slot serves all K (make_batch reads slot 0)
        frames = np.concatenate([select_views(np.asarray(e["depth_mm"]), modality, view)[:, None] for e in data.episodes])
    appearance = np.concatenate([np.tile([appearance_code(s) for s in data.episode_scenes(e)], (e["info"]["length"], 1))
                                 for e in data.episodes])
    layout = np.concatenate([np.full(e["info"]["length"], e["info"]["layout_seed"]) for e in data.episodes])
    return {"frames": frames, "appearance": appearance, "goal": data.goal_local, "action": data.action,
            "pose": data.pose, "layout": layout, "episode_start": data.tuple_episode_start.astype(np.int64),
            "z_teacher": None, "features": None, "saliency": None}


def concat_tuples(parts: list[dict]) -> dict:
    offsets = np.cumsum([0] + [len(p["action"]) for p in parts[:-1]])
    out = {k: np.concatenate([p[k] for p in parts]) for k in ("frames", "appearance", "goal", "action", "pose", "layout")}
    out["episode_start"] = np.concatenate([p["episode_start"] + o for p, o in zip(parts, offsets)])
    for key in ("z_teacher", "features", "saliency"):
        out[key] = None if any(p.get(key) is None for p in parts) else np.concatenate([p[key] for p in parts])
    return out


def load_dagger_rounds(round_dirs: list, modality: str, view: str, max_tuples: int, teacher, max_depth: float) -> dict | None:
    """The newest DAgger rounds' tuples (train_student.py), at most max_tuples: the oldest episodes are dropped
    (the disk keeps all); z1 of the frozen teacher for each, if any."""
    parts, count = [], 0
    for round_dir in reversed(round_dirs):
        if count >= max_tuples:
            break
        data = EpisodeDataset(round_dir)
        part = load_tuples(data, modality, view)
        part["z_teacher"] = teacher_embeddings(teacher, data, max_depth) if teacher is not None else None
        parts.insert(0, part)
        count += len(data)
    if not parts:
        return None
    tuples = concat_tuples(parts)
    excess = len(tuples["action"]) - max_tuples
    if excess > 0:  # cut at the first episode start at or after `excess`
        starts = np.unique(tuples["episode_start"])
        cut = int(starts[starts >= excess][0]) if (starts >= excess).any() else len(tuples["action"])
        tuples = {k: (None if v is None else v[cut:]) for k, v in tuples.items()}
        tuples["episode_start"] = tuples["episode_start"] - cut
    return tuples


def sample_batches(appearance: np.ndarray, batch_size: int, samples: int, same_appearance: bool,
                   rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    """About `samples` samples as batches of (tuple index (B,), appearance slot (B,)).

    appearance (N, K) codes. Each batch's first part are "primary" samples, random (tuple, slot)
    pairs, each once before any repeats. K = 1: B primaries. K >= 2: B/2 primaries, then the same
    tuples under another of their appearances (paired batches: the same pose in two looks).
    same_appearance: all primaries of a batch share one appearance code (the batches of each
    appearance, then shuffled)."""
    n, k = appearance.shape
    per_batch = batch_size // 2 if k > 1 else batch_size
    need = max(samples // batch_size, 1) * per_batch
    flat = np.concatenate([rng.permutation(n * k) for _ in range(-(-need // (n * k)))])[:need]  # tuple * k + slot
    groups = [flat]
    if same_appearance:
        codes = appearance.reshape(-1)[flat]
        groups = [flat[codes == c] for c in np.unique(codes)]
    batches = []
    for group in groups:
        for start in range(0, len(group), per_batch):
            chunk = group[start:start + per_batch]
            if len(chunk) * (2 if k > 1 else 1) < 2:
                continue  # a contrastive batch needs a negative
            idx, slot = chunk // k, chunk % k
            if k > 1:  # the partner: the same tuple under another of its K appearances
                idx, slot = np.concatenate([idx, idx]), np.concatenate([slot, (slot + rng.integers(1, k, len(slot))) % k])
            batches.append((idx, slot))
    return [batches[i] for i in rng.permutation(len(batches))]


@torch.no_grad()
def teacher_embeddings(teacher, data: EpisodeDataset, max_depth: float, batch_size: int = 256) -> np.ndarray:
    """z1 for every tuple of a split: the frozen teacher on the omni depth at that tuple and its last
    K goals (the teacher's goal history) -> (N, z_dim)."""
    out, device = [], next(teacher.parameters()).device
    for start in range(0, len(data), batch_size):
        idx = np.arange(start, min(start + batch_size, len(data)))
        depth = preprocess_omni_depth(np.stack([data.omni_depth(i) for i in idx]), max_depth)  # (B, 1, H, 4W)
        goals = teacher_goals(data.goal_local, data.tuple_episode_start, idx, teacher.goal_history)  # (B, K, 2)
        out.append(teacher.embed(depth.to(device), goals.to(device)).cpu().numpy())
    return np.concatenate(out)


def episode_spans(episode_start: np.ndarray, limit: int | None = None) -> np.ndarray:
    """(E, 2) [start, end) of each episode of tuples whose episode_start is given, cut at tuple `limit`."""
    n = len(episode_start) if limit is None else min(limit, len(episode_start))
    starts = np.unique(episode_start[:n])
    return np.stack([starts, np.append(starts[1:], n)], 1)


def sequence_plans(episode_start: np.ndarray, k: int, streams: int, length: int, steps: int, rng: np.random.Generator,
                   limit: int | None = None) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Truncated backpropagation through time's batches for a student whose LSTM state carries over the episode:
    `steps` batches of (tuple indices (S, L), -1 after an episode's end; appearance slots (S,); fresh (S,) bool).

    Each of the S streams walks whole episodes in L-frame chunks, batch after batch: stream s of batch b + 1
    continues where it was in batch b (its state carried over), or, where its episode ended (fresh), starts the
    next episode of a shuffled queue at its first frame (its state zeros). A chunk never crosses an episode's end:
    the last chunk of an episode is padded. K >= 2: the streams come in pairs that walk the same episode in two of
    its K appearances (paired batches, as sample_batches'); an epoch's worth is about N * K / (S * L) batches."""
    spans = episode_spans(episode_start, limit)
    lanes = streams // 2 if k > 1 else streams
    queue, position, end, slot = iter(()), np.zeros(lanes, np.int64), np.zeros(lanes, np.int64), np.zeros((lanes, 2), np.int64)
    plans = []
    for _ in range(steps):
        fresh = position >= end
        for lane in np.flatnonzero(fresh):
            episode = next(queue, None)
            if episode is None:
                queue = iter(rng.permutation(len(spans)))
                episode = next(queue)
            position[lane], end[lane] = spans[episode]
            first = rng.integers(k)
            slot[lane] = first, (first + rng.integers(1, k)) % k if k > 1 else 0
        idx = position[:, None] + np.arange(length)  # (lanes, L)
        idx[idx >= end[:, None]] = -1
        position += length
        if k > 1:
            plans.append((np.concatenate([idx, idx]), np.concatenate([slot[:, 0], slot[:, 1]]), np.concatenate([fresh, fresh])))
        else:
            plans.append((idx, slot[:, 0].copy(), fresh))
    return plans


def planned_sequences(tuples: dict, plan: tuple, modality: str, max_depth: float, augment: bool):
    """A sequence_plans batch on the CPU (idx (S, L), slots (S,), fresh (S,), seed) -> frames (S, L, C, H, V*W)
    (or a frozen encoder's features (S, L, V*D); ViSaRL's maps a fourth channel, as make_batch's), goals (S, L, 2),
    expert actions (S, L, 3), z1 (S, L, z) or None, valid (S, L) bool (False: padding after an episode's end, whose
    steps repeat its last frame), fresh (S,) bool."""
    idx, slot, fresh, seed = plan
    valid = idx >= 0
    last = np.where(valid, idx, -1).max(1, keepdims=True)  # each chunk's last real tuple
    filled = np.where(valid, idx, last)  # (S, L): padding repeats it
    slot = np.zeros(len(idx), np.int64) if tuples["frames"].shape[1] == 1 else np.asarray(slot)
    goals = preprocess_goal(tuples["goal"][filled].reshape(-1, 2)).reshape(*idx.shape, 2)
    z = None if tuples["z_teacher"] is None else torch.from_numpy(tuples["z_teacher"][filled])
    action = torch.from_numpy(tuples["action"][filled])
    if tuples.get("features") is not None:
        x = torch.from_numpy(tuples["features"][filled, slot[:, None]])
    else:
        frames = tuples["frames"][filled, slot[:, None]]  # (S, L, V, H, W[, 3]): one appearance per chunk
        if augment and modality == "rgb":
            frames = augment_color(frames, np.random.default_rng(seed))
        x = stored_to_input(frames, modality, max_depth)
        if tuples.get("saliency") is not None:  # ViSaRL's maps, computed once: (S, L, 4, H, W)
            x = torch.cat([x, torch.from_numpy(tuples["saliency"][filled, slot[:, None]])], dim=2)
    return x, goals, action, z, torch.from_numpy(valid), torch.from_numpy(np.asarray(fresh))


def planned_batch(tuples: dict, plan: tuple, window: int, modality: str, max_depth: float, augment: bool):
    """make_batch on the CPU for one plan (tuple indices (B,), appearance slots (B,), seed): the form a
    loader worker prepares (common/loader.py); the colour jitter, if any, is drawn from the plan's seed."""
    idx, slot, seed = plan
    return make_batch(tuples, idx, window, modality, max_depth, "cpu",
                      np.random.default_rng(seed) if augment else None, slot)


def make_batch(tuples: dict, idx: np.ndarray, window: int, modality: str, max_depth: float, device="cpu",
               augment_rng: np.random.Generator | None = None, slot: np.ndarray | None = None):
    """-> frames (B, T, C, H, V*W), goals (B, T, 2), expert action (B, 3), z1 (B, z) or None; the
    frames of tuple idx[b] in its appearance slot[b] (slot 0, the episode's own, if None). Where the
    tuples carry a frozen encoder's features (frozen_features), those instead of frames: (B, T, V*D); where
    they carry ViSaRL's saliency maps (saliency_maps), each frame's map as a fourth channel (B, T, 4, H, W)."""
    windows = window_indices(tuples["episode_start"], idx, window)  # (B, T), never across episodes
    slot = np.zeros(len(windows), np.int64) if slot is None or tuples["frames"].shape[1] == 1 else np.asarray(slot)
    goals = preprocess_goal(tuples["goal"][windows].reshape(-1, 2)).reshape(len(idx), window, 2)
    z = None if tuples["z_teacher"] is None else torch.from_numpy(tuples["z_teacher"][idx]).to(device)
    action = torch.from_numpy(tuples["action"][idx]).to(device)
    if tuples.get("features") is not None:
        return torch.from_numpy(tuples["features"][windows, slot[:, None]]).to(device), goals.to(device), action, z
    frames = tuples["frames"][windows, slot[:, None]]  # (B, T, V, H, W[, 3]): one appearance per window
    if augment_rng is not None and modality == "rgb":
        frames = augment_color(frames, augment_rng)
    x = stored_to_input(frames, modality, max_depth)  # (B, T, C, H, V*W)
    if tuples.get("saliency") is not None:  # ViSaRL's maps, computed once (saliency_maps): (B, T, 4, H, W)
        x = torch.cat([x, torch.from_numpy(tuples["saliency"][windows, slot[:, None]])], dim=2)
    return x.to(device), goals.to(device), action, z


@torch.no_grad()
def student_actions(model, tuples: dict, window: int, max_depth: float, batch_size: int = 256) -> np.ndarray:
    """(N, 3) a student's normalized actions on the tuples, each tuple's window in its episode's own appearance.
    Every stored frame is embedded once (in eval mode a frame's embedding does not depend on the window it is in),
    then the head runs over each tuple's window of them: the windowed forward's numbers to float rounding
    (tests/test_metrics.py) with T times fewer encoder passes. A student with memory "episode" runs each episode
    whole from its start instead (`window` unused), as it drives."""
    was_training, device, n = model.training, next(model.parameters()).device, len(tuples["action"])
    model.eval()
    chunks = [np.arange(start, min(start + batch_size, n)) for start in range(0, n, batch_size)]
    embeddings = torch.cat([model.embed(make_batch(tuples, idx, 1, model.modality, max_depth, device)[0])[:, 0]
                            for idx in chunks])  # (N, V*D)
    if model.memory == "episode":  # each episode from its start, the state carried: as it drives
        chunks = [np.arange(start, end) for start, end in episode_spans(tuples["episode_start"])]

    def predict(idx: np.ndarray) -> torch.Tensor:  # (B,) tuples -> (B, 3) actions
        if model.memory == "episode":  # idx: one whole episode
            return model.sequence(embeddings[idx][None], preprocess_goal(tuples["goal"][idx])[None].to(device))[0][0]
        windows = window_indices(tuples["episode_start"], idx, window)  # (B, T), never across episodes
        goals = preprocess_goal(tuples["goal"][windows].reshape(-1, 2)).reshape(len(idx), window, 2).to(device)
        return model.head(embeddings[torch.from_numpy(windows).to(device)], goals)[0]

    actions = np.concatenate([predict(idx).cpu().numpy() for idx in chunks])
    model.train(was_training)
    return actions


def squared_action_errors(model, tuples: dict, window: int, max_depth: float, batch_size: int = 256) -> np.ndarray:
    """(N, 3) squared errors of a student's normalized actions (student_actions) against the tuples' labels."""
    return (student_actions(model, tuples, window, max_depth, batch_size) - tuples["action"]) ** 2


def action_error(model, tuples: dict, window: int, max_depth: float, batch_size: int = 256) -> float:
    """The project's AE: the mean squared error of normalized actions over a whole split (squared_action_errors)."""
    return float(squared_action_errors(model, tuples, window, max_depth, batch_size).mean(dtype=np.float64))
