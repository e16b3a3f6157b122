"""evaluate.py's episode files. The episode store (--reuse-episodes): a policy's closed-loop episodes in
eval/episodes/<name>.npz (numpy arrays, no pickle), kept under a fingerprint of everything an episode's
outcome depends on besides its options (the checkpoint's bytes, the workers' settings, the code:
evaluate.py and common/), and read back by a later run instead of driven again where it matches. And
eval/episodes.csv, one row per episode, which --pool-seed-dirs reads back from the other seeds' runs.
"""
from __future__ import annotations

import csv
import hashlib
import io
import json
import zipfile
from pathlib import Path

import numpy as np

from common.cli import user_error
from common.io import atomic_write_bytes
from common.rollouts import time_to_goal

ROOT = Path(__file__).resolve().parents[1]
EPISODE_CODE = [ROOT / "evaluate.py"] + sorted((ROOT / "common").glob("*.py"))  # what an episode runs
RAGGED = ("pose", "goal", "action", "policy_ms")  # per step: (steps + 1, 3), (steps + 1, 2), (steps, 3), (steps,)


def episode_fingerprint(name: str, path: Path, setup: dict) -> str:
    """sha256 of everything an episode's outcome depends on besides its options: the policy's name and
    checkpoint bytes, the settings the workers get (setup) and the code. Any change: the episodes run again."""
    digest = hashlib.sha256(json.dumps({"name": name, **setup}, sort_keys=True).encode())
    for f in ([path] if path.is_file() else []) + EPISODE_CODE:
        digest.update(f.read_bytes())
    return digest.hexdigest()


def save_episodes(path: Path, fingerprint: str, stored: dict) -> None:
    """stored: {(scene_index, scene, index): run_episode's dict} -> one .npz (no pickle), written atomically
    (what was hit, run_episode's "collision": a name or None, as a string, "" for None)."""
    if not stored:
        return
    keys, results = list(stored), list(stored.values())
    arrays = {"fingerprint": np.array(fingerprint), "scene_index": np.array([k[0] for k in keys], np.int64),
              "scene": np.array([k[1] for k in keys]), "index": np.array([k[2] for k in keys], np.int64),
              "event": np.array([r["event"] for r in results]), "collision": np.array([r["collision"] or "" for r in results]),
              "steps": np.array([r["steps"] for r in results], np.int64),
              "distance_moved": np.array([r["distance_moved"] for r in results], np.float64),
              "start": np.array([r["start"] for r in results], np.float64).reshape(len(keys), -1),
              "goal_start": np.array([r["goal_start"] for r in results], np.float64).reshape(len(keys), -1)}
    for field in RAGGED:  # ragged: concatenated, with each episode's length (poses, goals, actions: rows)
        parts = [np.asarray(r[field], np.float64) for r in results]
        arrays[field] = np.concatenate(parts) if parts else np.zeros(0)
        arrays[f"{field}_len"] = np.array([len(x) for x in parts], np.int64)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue())


def load_episodes(path: Path, fingerprint: str) -> dict:
    """The episodes save_episodes wrote, as run_episode's dicts; none where the file is missing, unreadable
    or was written for another fingerprint."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["fingerprint"]) != fingerprint:
                return {}
            a = {k: z[k] for k in z.files}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        return {}
    ragged = {f: np.split(a[f], np.cumsum(a[f"{f}_len"])[:-1]) if len(a[f"{f}_len"]) else [] for f in RAGGED}
    stored = {}
    for j, (scene_index, scene, index) in enumerate(zip(a["scene_index"], a["scene"], a["index"])):
        event, steps = str(a["event"][j]), int(a["steps"][j])
        stored[(int(scene_index), str(scene), int(index))] = {
            "event": event, "collision": str(a["collision"][j]) or None, "steps": steps,
            "time_to_goal": time_to_goal(event, steps), "distance_moved": float(a["distance_moved"][j]),
            "policy_ms": list(ragged["policy_ms"][j]), "path": ragged["pose"][j][:, :2], "pose": ragged["pose"][j],
            "goal": ragged["goal"][j], "action": ragged["action"][j].reshape(-1, 3),
            "start": a["start"][j], "goal_start": a["goal_start"][j]}
    return stored


def write_episodes_csv(path: Path, episodes: dict, options_of) -> None:
    """eval/episodes.csv: one row per (policy, scene_index, scene, index) episode, its layout (options_of: evaluate's
    episode_options), start, goal and outcome, in sorted order; written atomically."""
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(["policy", "scene", "episode", "layout_seed", "goal_mode", "start_x", "start_y", "start_yaw",
                     "goal_x", "goal_y", "event", "steps", "distance_moved", "time_to_goal"])
    for (name, scene_index, scene, i), r in sorted(episodes.items()):
        o = options_of(scene_index, scene, i)
        writer.writerow([name, scene, i, o["layout_seed"], o["goal_mode"], *(f"{v:.6f}" for v in r["start"]),
                         *(f"{v:.6f}" for v in r["goal_start"]), r["event"], r["steps"], f"{r['distance_moved']:.3f}",
                         r["time_to_goal"]])
    atomic_write_bytes(path, buffer.getvalue().encode())


def pooled_seed_episodes(seed_dirs, names: tuple[str, str], keys: list[tuple], options_of) -> list[np.ndarray]:
    """For each other seed's run directory: (2, L) success of policies `names` on the episodes `keys`
    (block, scene, i), read from its eval/episodes.csv (write_episodes_csv's); the episodes must be the same
    layouts (options_of: evaluate's episode_options)."""
    out = []
    for seed_dir in seed_dirs:
        path = Path(seed_dir) / "eval" / "episodes.csv"
        if not path.is_file():
            user_error(f"--pool-seed-dirs {seed_dir}: {path} missing (run evaluate.py --run-dir {seed_dir} "
                       f"--policies {' '.join(names)} first)")
        rows = {}
        with open(path, newline="") as f:
            for r in csv.DictReader(f):
                rows[(r["policy"], int(r["layout_seed"]))] = r  # every episode has a layout of its own
        found = sorted({p for p, _ in rows})
        for name in names:
            if not any(p == name for p, _ in rows):
                user_error(f"--pool-seed-dirs {seed_dir}: policy {name!r} missing from {path} (it has "
                           f"{found}); every seed must evaluate the same key pair")
        matrix = []
        for name in names:
            row = []
            for scene_index, scene, i in keys:
                layout = options_of(scene_index, scene, i)["layout_seed"]
                r = rows.get((name, layout))
                if r is None or r["scene"] != scene or int(r["episode"]) != i:
                    user_error(f"--pool-seed-dirs {seed_dir}: {path} has no episode {i} of {name} in "
                               f"{scene} on layout {layout}; evaluate every seed with the same protocol and flags")
                row.append(r["event"] == "success")
            matrix.append(row)
        out.append(np.array(matrix, dtype=np.float64))
    return out


def policies_in(seed_dir) -> set:
    """The policies a pooled seed directory's eval/episodes.csv holds (none when it has no episodes.csv)."""
    path = Path(seed_dir) / "eval" / "episodes.csv"
    if not path.is_file():
        return set()
    with open(path, newline="") as f:
        return {r["policy"] for r in csv.DictReader(f)}
