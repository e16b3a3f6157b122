"""The demonstration dataset: format, atomic episode writer, and a memory-mapped reader.

On disk (schema SCHEMA_VERSION), one folder per split, `runs/NAME/data/{train,test}/`:

    meta.json                    schema version, image size, camera model, depth units and max
                                 range, action scaling, state layout, scenes, expert, counts
    episode_000042/              one episode, written whole or not at all
        episode.json             index, scene, layout seed, goal mode, density, length, outcome,
                                 and the CRC-32 of every .npy file below (`checksums`)
        pose.npy                 (T, 3) float32   x, y, yaw in the world frame (m, rad)
        goal_local.npy           (T, 2) float32   goal in the robot frame (m)
        goal_world.npy           (T, 2) float32   goal in the world frame (m)
        state.npy                (T, STATE_DIM) float32   the expert's state vector
        action.npy               (T, 3) float32   the expert's clean normalized action (the label)
        executed_action.npy      (T, 3) float32   what was executed (the label plus DART noise)
        rgb.npy                  (T, 4, H, W, 3) uint8    cameras 0..3 (0 = front), in the episode's `scene`
        rgb_paired.npy           (T, K-1, 4, H, W, 3) uint8   only when meta's appearances_per_episode
                                 K > 1: the same poses under the episode's other appearances, in the
                                 order of episode.json's `scenes` (scenes[0] = scene is rgb.npy);
                                 depth does not change with appearance, so it is stored once
        depth_mm.npy             (T, 4, H, W) uint16      metric depth in millimetres
        step.npy                 (T,) int32
        success.npy, collision.npy   (T,) bool   whether step t ended the episode so

Step t holds the observation at pose t and the expert's action there; `success`/`collision`
say how executing step t's action ended. Plain .npy arrays only (no pickle). An episode is
written into a hidden temporary folder and renamed into place, so a crash leaves only whole
episodes; readers skip hidden folders.

`EpisodeDataset` opens the images memory-mapped, so a dataset far larger than RAM can be read:
`front_rgb_window(i, T)` for the student's (T, H, W, 3) window ending at tuple i (padded at
the episode start by repeating its first frame), `omni_depth(i)` for the teacher's (H, 4W)
panorama in metres.
"""
from __future__ import annotations

import json
import os
import shutil
import zlib
from pathlib import Path

import numpy as np

from common.io import atomic_write_json
from common.world import to_omni

SCHEMA_VERSION = 1
DEPTH_SCALE = 1000.0  # depth_mm.npy stores round(metres * DEPTH_SCALE) as uint16
EPISODE_ARRAYS = {  # name: (dtype, per-step shape given image size H, W)
    "pose": ("float32", lambda h, w: (3,)),
    "goal_local": ("float32", lambda h, w: (2,)),
    "goal_world": ("float32", lambda h, w: (2,)),
    "state": ("float32", None),  # (STATE_DIM,), checked against meta
    "action": ("float32", lambda h, w: (3,)),
    "executed_action": ("float32", lambda h, w: (3,)),
    "rgb": ("uint8", lambda h, w: (4, h, w, 3)),
    "depth_mm": ("uint16", lambda h, w: (4, h, w)),
    "step": ("int32", lambda h, w: ()),
    "success": ("bool", lambda h, w: ()),
    "collision": ("bool", lambda h, w: ()),
}
OPTIONAL_ARRAYS = {"rgb_paired": "uint8"}  # written only when meta's appearances_per_episode K > 1
# Fields of meta.json that must match for episodes to belong to one dataset.
COMPATIBLE_FIELDS = ("schema_version", "split", "image_width", "image_height", "num_cameras", "camera",
                     "depth_units", "action", "state_layout", "expert", "scenes", "appearances_per_episode")
FIELD_DEFAULTS = {"appearances_per_episode": 1}  # what a dataset recorded before the field existed holds


def appearances_per_episode(meta: dict) -> int:
    """K: how many appearances each episode of a split is rendered in (1 for datasets before pairing)."""
    return int(meta.get("appearances_per_episode", FIELD_DEFAULTS["appearances_per_episode"]))


def episode_dir(split_dir, index: int) -> Path:
    return Path(split_dir) / f"episode_{index:06d}"


def window_indices(episode_start: np.ndarray, index, window: int) -> np.ndarray:
    """(B,) tuple indices -> (B, window) indices of the window ending at each, oldest first.

    `episode_start` (N,) is the first tuple of each tuple's episode; steps before it repeat the
    episode's first tuple, so a window never crosses an episode boundary."""
    index = np.atleast_1d(np.asarray(index, dtype=np.int64))
    offsets = np.arange(-window + 1, 1)  # (window,)
    return np.maximum(index[:, None] + offsets, np.asarray(episode_start)[index][:, None])


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(depth_m) * DEPTH_SCALE).astype(np.uint16)


def file_checksum(path) -> str:
    """'crc32:<8 hex digits>' of a file's bytes (zlib's CRC-32, read in 1 MiB chunks)."""
    value = 0
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            value = zlib.crc32(chunk, value)
    return f"crc32:{value:08x}"


def write_episode(split_dir, index: int, arrays: dict, info: dict) -> Path:
    """Write one episode atomically (temp folder, then rename); returns its folder. episode.json
    records every array file's checksum (`checksums`), which `verify_episode` checks."""
    final = episode_dir(split_dir, index)
    tmp = Path(split_dir) / f".tmp_{final.name}_{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        checksums = {}
        dtypes = {**{name: dtype for name, (dtype, _) in EPISODE_ARRAYS.items()},
                  **{name: dtype for name, dtype in OPTIONAL_ARRAYS.items() if name in arrays}}
        for name, dtype in dtypes.items():
            np.save(tmp / f"{name}.npy", np.ascontiguousarray(arrays[name], dtype=dtype), allow_pickle=False)
            checksums[f"{name}.npy"] = file_checksum(tmp / f"{name}.npy")
        atomic_write_json(tmp / "episode.json", {**info, "checksums": checksums})
        for f in tmp.iterdir():  # flush file data before the rename makes the episode visible
            with open(f, "rb") as fh:
                os.fsync(fh.fileno())
        os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def read_episode_info(folder) -> dict:
    """An episode's episode.json, or a ValueError naming the file (truncated, not JSON, no length)."""
    path = Path(folder) / "episode.json"
    try:
        info = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"episode metadata {path} is unreadable or truncated ({exc}); re-run collect_expert.py "
                         f"with the same flags to record that episode again") from exc
    if not isinstance(info, dict) or not isinstance(info.get("length"), int):
        raise ValueError(f"episode metadata {path} holds no integer 'length'")
    return info


def complete_episodes(split_dir, damaged: list | None = None) -> dict[int, Path]:
    """{index: folder} of every whole episode (hidden temporary folders are ignored). An episode whose
    episode.json cannot be read is not whole: it is left out, and appended to `damaged` if given
    (collection records it again)."""
    split_dir = Path(split_dir)
    if not split_dir.is_dir():
        return {}
    found = {}
    for d in split_dir.iterdir():
        if d.is_dir() and d.name.startswith("episode_") and (d / "episode.json").is_file():
            try:
                read_episode_info(d)
            except ValueError:
                if damaged is not None:
                    damaged.append(d)
                continue
            found[int(d.name.split("_")[1])] = d
    return dict(sorted(found.items()))


def remove_stale_temporaries(split_dir, shard_index: int = 0, shard_count: int = 1) -> None:
    """Remove the temporary folders an interrupted writer left, of this shard's episodes only
    (index % shard_count == shard_index): shards recording at the same time keep theirs."""
    for d in Path(split_dir).glob(".tmp_episode_*"):  # .tmp_episode_<index>_<pid> (write_episode)
        index = d.name[len(".tmp_episode_"):].split("_")[0]
        if not index.isdigit() or int(index) % shard_count == shard_index:
            shutil.rmtree(d, ignore_errors=True)


def array_shapes(meta: dict, length: int) -> dict:
    """{name: (dtype, shape)} every array file of an episode of `length` steps must have."""
    h, w = meta["image_height"], meta["image_width"]
    state_dim = sum(n for _, n in meta["state_layout"])
    shapes = {name: (dtype, (length, *(shape_fn(h, w) if shape_fn else (state_dim,))))
              for name, (dtype, shape_fn) in EPISODE_ARRAYS.items()}
    if appearances_per_episode(meta) > 1:
        shapes["rgb_paired"] = (OPTIONAL_ARRAYS["rgb_paired"], (length, appearances_per_episode(meta) - 1, meta["num_cameras"], h, w, 3))
    return shapes


def load_episode_array(folder, name: str, dtype: str, shape: tuple, mmap: bool = True) -> np.ndarray:
    """One array file of an episode, checked against the dtype and shape it must have; a ValueError
    naming the file otherwise (truncated, a garbage header, another shape)."""
    path = Path(folder) / f"{name}.npy"
    try:
        array = np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:  # numpy's own message may mention allow_pickle: not the cause here
        raise ValueError(f"episode file {path} is missing, truncated or not a .npy array "
                         f"({type(exc).__name__})") from exc
    if array.shape != shape or array.dtype != np.dtype(dtype):
        raise ValueError(f"episode file {path} holds {array.dtype}{list(array.shape)}, "
                         f"expected {dtype}{list(shape)} (from {Path(folder) / 'episode.json'} and meta.json)")
    return array


def verify_episode(folder, meta: dict) -> str | None:
    """None if an episode is whole (episode.json readable, every array file readable with the shape its
    length implies, and, where recorded, the checksum episode.json holds), else what is wrong."""
    try:
        info = read_episode_info(folder)
        for name, (dtype, shape) in array_shapes(meta, info["length"]).items():
            load_episode_array(folder, name, dtype, shape)
            recorded = info.get("checksums", {}).get(f"{name}.npy")
            if recorded is not None and file_checksum(Path(folder) / f"{name}.npy") != recorded:
                return f"{Path(folder) / (name + '.npy')} does not match the checksum in episode.json"
    except ValueError as exc:
        return str(exc)
    return None


def check_meta_compatible(existing: dict, wanted: dict, path) -> None:
    for key in COMPATIBLE_FIELDS:
        held, asked = existing.get(key, FIELD_DEFAULTS.get(key)), wanted.get(key, FIELD_DEFAULTS.get(key))
        if held != asked:
            raise ValueError(f"dataset {path} holds {key} = {held!r}, but this run would write "
                             f"{key} = {asked!r}; use another --run-dir, or delete the dataset")


def camera_from_meta(meta: dict) -> dict:
    """The CameraModel keyword arguments a split was recorded with (plain data, for worker processes)."""
    cam = meta["camera"]
    return {"width": meta["image_width"], "height": meta["image_height"], "hfov_deg": cam["hfov_deg"],
            "mount_height": cam["mount_height_m"], "near": cam["near_m"], "max_depth": cam["max_depth_m"]}


def load_meta(split_dir) -> dict:
    path = Path(split_dir) / "meta.json"
    if not path.is_file():
        raise FileNotFoundError(f"no dataset at {split_dir}: {path} is missing (run collect_expert.py first)")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"dataset metadata {path} is not valid JSON: {exc}") from exc
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(f"dataset {path} has schema_version {meta.get('schema_version')!r}; "
                         f"this code reads schema_version {SCHEMA_VERSION}")
    return meta


class EpisodeDataset:
    """Random access to the tuples of one split; images memory-mapped, labels in memory."""

    def __init__(self, split_dir):
        self.split_dir = Path(split_dir)
        self.meta = load_meta(split_dir)
        self.episodes, labels = [], {k: [] for k in ("pose", "goal_local", "action", "state")}
        damaged = []
        episodes = complete_episodes(split_dir, damaged)
        if damaged:
            read_episode_info(damaged[0])  # raises, naming the file
        for index, folder in episodes.items():
            info = read_episode_info(folder)
            arrays = {name: load_episode_array(folder, name, dtype, shape)
                      for name, (dtype, shape) in array_shapes(self.meta, info["length"]).items()}
            self.episodes.append({"index": index, "info": info, **arrays})
            for k in labels:
                labels[k].append(np.asarray(arrays[k]))
        if not self.episodes:
            raise ValueError(f"dataset {self.split_dir} has no complete episodes")
        lengths = np.array([e["info"]["length"] for e in self.episodes])
        self.starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])  # first tuple of each episode
        self.episode_of = np.repeat(np.arange(len(lengths)), lengths)  # (N,) episode number per tuple
        self.step_of = np.arange(lengths.sum()) - self.starts[self.episode_of]  # (N,) step in episode
        self.tuple_episode_start = self.starts[self.episode_of]  # (N,) first tuple of each tuple's episode
        for k, v in labels.items():
            setattr(self, k, np.concatenate(v))  # (N, ...) float32, all tuples

    def __len__(self) -> int:
        return len(self.episode_of)

    @property
    def appearances_per_episode(self) -> int:
        return appearances_per_episode(self.meta)

    @staticmethod
    def episode_rgb(episode: dict) -> np.ndarray:
        """(T, K, 4, H, W, 3) uint8: an episode's frames in each of its K appearances (memory-mapped
        files read whole), in the order of `episode_scenes`."""
        rgb = np.asarray(episode["rgb"])[:, None]
        return np.concatenate([rgb, np.asarray(episode["rgb_paired"])], axis=1) if "rgb_paired" in episode else rgb

    @staticmethod
    def episode_scenes(episode: dict) -> list[str]:
        """The appearances an episode was rendered in, rgb.npy's first."""
        return list(episode["info"].get("scenes", [episode["info"]["scene"]]))

    def _locate(self, i: int):
        if not 0 <= i < len(self):
            raise IndexError(f"tuple {i} out of range for {len(self)} tuples in {self.split_dir}")
        return self.episodes[self.episode_of[i]], int(self.step_of[i])

    def front_rgb_window(self, i: int, window: int) -> np.ndarray:
        """(window, H, W, 3) uint8 front-camera frames ending at tuple i, oldest first."""
        episode, step = self._locate(i)
        steps = window_indices(self.tuple_episode_start, i, window)[0] - (i - step)  # (window,) steps
        return np.asarray(episode["rgb"][steps, 0])

    def views(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """All four views at tuple i: rgb (4, H, W, 3) uint8, depth (4, H, W) float32 metres."""
        episode, step = self._locate(i)
        return np.asarray(episode["rgb"][step]), episode["depth_mm"][step].astype(np.float32) / DEPTH_SCALE

    def omni_depth(self, i: int) -> np.ndarray:
        """(H, 4W) float32 metres: the four depth views side by side in camera order."""
        episode, step = self._locate(i)
        return to_omni(episode["depth_mm"][step]).astype(np.float32) / DEPTH_SCALE
