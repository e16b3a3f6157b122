"""Stage 4: evaluate every policy of a run in closed loop, paired, in the training and the held-out
scenes; analyse the embeddings across appearances; write results.json and REPORT.md (paper IV-B, IV-C).

    python evaluate.py --run-dir runs/cpu --preset cpu [--policies expert teacher rgb_single_infonce]

Reads:  runs/NAME/data/train/meta.json (the camera and the expert), expert.pt, teacher.pt and every
        student checkpoint <name>.pt written by train_student.py (or those named by --policies).
Writes: runs/NAME/eval/results.json (every number), eval/REPORT.md (tables laid out as the paper's
        Tables II and III, the paper's numbers beside ours, the figures), eval/episodes.csv (one
        row per episode and policy), eval/*.png (trajectories, embedding similarity, t-SNE, attention).
Next:   python export_onnx.py --run-dir runs/NAME

Closed loop, paired: episode i has the same layout, start, goal and goal motion for every policy
and in every scene (only the appearance changes between scenes), alternating static and circling
goals, with densities spread over the training range; the layouts come from the evaluation seed
range, disjoint from every layout used in training. Each policy drives as it would on a robot: the
expert from its state, the teacher from the omni depth, a student from its own window of the last
T frames (one encoder pass per step, `common.student.WindowPolicy`), actions clipped to [-1, 1]
and scaled by the world's limits in the environment. Success: within 0.3 m of the goal without a
collision. Moving distance (MD): the path length driven until the episode ended (at the first
collision, at success, or at the time limit). Intervals are Wilson 95% score intervals.
"""
from __future__ import annotations

import csv
import dataclasses
import io
import math
import multiprocessing as mp
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from common.checkpoint import check_trained_on, load_checkpoint
from common.cli import args_table, parse_args
from common.dataset import EpisodeDataset, camera_from_meta, window_indices
from common.env import NavEnv, to_robot_frame
from common.expert import make_expert
from common.geometry import ARENA_HALF, DENSITY_RANGE, LAYOUT_SEED_SPLITS, make_layout
from common.io import atomic_write_bytes, atomic_write_json
from common.onnx_policy import OnnxStudentPolicy, OnnxTeacherPolicy
from common.scenes import TEST_SCENES, TRAIN_SCENES
from common.student import StudentPolicy, WindowPolicy, dataset_windows, load_student, preprocess_frames, select_views
from common.teacher import load_teacher, preprocess_goal, preprocess_omni_depth
from common.world import CameraModel, World, to_omni


@dataclass
class Args:
    run_dir: str = "runs/cpu"
    """the run directory: reads the checkpoints, writes eval/"""
    preset: str = "cpu"
    seed: int = 1
    policies: tuple[str, ...] = ()
    """policies to evaluate: 'expert', 'teacher' and student names (<name>.pt); empty: all in the run"""
    episodes_per_scene: int = 20
    """closed-loop episodes per scene (the paper: 20), the same layouts in every scene"""
    test_appearance_seeds: tuple[int, ...] = ()
    """also evaluate in procedural scenes 'proc-<seed>' (held-out appearances)"""
    max_steps: int = 300
    """time limit of an episode (control steps, 30 s)"""
    similarity_trajectories: int = 4
    """expert trajectories rendered under every scene for the embedding similarity and t-SNE"""
    similarity_steps: int = 60
    """poses per trajectory used there"""
    attention_samples: int = 4
    """held-out test frames shown with Grad-CAM maps"""
    alignment_samples: int = 256
    """tuples of each split on which the students' z2 is compared with the teacher's z1"""
    workers: int = 2
    """rollout processes"""
    torch_threads: int = 2
    backend: str = "torch"
    """torch, or onnx: the students and the teacher run through ONNX Runtime from export/ (written by
    export_onnx.py; results go to eval_onnx/ instead of eval/)"""
    onnx_precision: str = "fp32"
    """with --backend onnx: fp32 or fp16 files"""


PRESETS = {
    "smoke": dict(episodes_per_scene=1, max_steps=30, similarity_trajectories=1, similarity_steps=12,
                  attention_samples=2, alignment_samples=16, workers=2),
    "cpu": dict(),
    "paper": dict(episodes_per_scene=20, test_appearance_seeds=(1, 2, 3, 4), similarity_trajectories=8),
}
EVAL_SEED_BASE = LAYOUT_SEED_SPLITS["eval_closed_loop"][0]
CHECKED_FIELDS = ("image_width", "image_height", "num_cameras", "camera")
# The paper's ResNet-18 rows (Tables II and III) that correspond to ours by modality, view and KD.
PAPER_ROWS = {
    ("rgb", "single", "none"): {"method": "Resnet18 RGB single", "ae_train": 0.0051, "ae_test": 0.0734, "nav_ae": 0.0739,
                                "sr": 31.0, "md": "4.08 ± 0.34", "time": "16.51 (26.64)"},
    ("rgb", "omni", "none"): {"method": "Resnet18 RGB omni", "ae_train": 0.0038, "ae_test": 0.0226, "nav_ae": 0.0479,
                              "sr": 40.0, "md": "5.19 ± 0.42", "time": "21.36 (29.54)"},
    ("depth", "single", "none"): {"method": "Resnet18 depth single", "ae_train": 0.0020, "ae_test": 0.0050,
                                  "nav_ae": 0.0050, "sr": 69.0, "md": "8.28 ± 0.33", "time": "10.15 (17.62)"},
    ("depth", "omni", "none"): {"method": "Resnet18 depth omni", "ae_train": 0.0012, "ae_test": 0.0037,
                                "nav_ae": 0.0037, "sr": 74.0, "md": "8.94 ± 0.31", "time": "12.20 (19.90)"},
    ("rgb", "single", "infonce"): {"method": "Ours-Rnet18", "ae_train": 0.0030, "ae_test": 0.0070, "nav_ae": 0.0070,
                                   "sr": 67.0, "md": "8.08 ± 0.21", "time": "16.85 (26.61)"},
}


# ----------------------------------------------------------------------------------------------
# The policies as drivers: reset(layout), act(obs, info) -> action (3,) in [-1, 1]
# ----------------------------------------------------------------------------------------------
class ExpertDriver:
    obs_mode = "state"

    def __init__(self, expert):
        self.expert = expert

    def reset(self, layout):
        self.expert.reset(layout)

    def act(self, obs, info):
        return self.expert.act(obs, info["pose"], info["goal"])


class TeacherDriver:
    obs_mode = "images"

    def __init__(self, teacher, max_depth: float):
        self.teacher, self.max_depth = teacher, max_depth

    def reset(self, layout):
        pass

    @torch.no_grad()
    def act(self, obs, info):
        if isinstance(self.teacher, OnnxTeacherPolicy):
            return self.teacher.act(obs["depth"], obs["goal"])
        omni = preprocess_omni_depth(to_omni(obs["depth"]), self.max_depth)  # (1, 1, H, 4W)
        return self.teacher(omni, preprocess_goal(obs["goal"]))[0][0].numpy()


class StudentDriver:
    obs_mode = "images"

    def __init__(self, policy):  # a WindowPolicy (torch) or an OnnxStudentPolicy
        self.policy = policy

    def reset(self, layout):
        self.policy.reset()

    def act(self, obs, info):
        return self.policy.act(obs["rgb"], obs["depth"], obs["goal"])


def policy_files(run_dir: Path, names) -> dict[str, Path]:
    """{name: checkpoint} for 'expert', 'teacher' and the students (every <name>.pt but *_last.pt)."""
    found = {"expert": run_dir / "expert.pt", "teacher": run_dir / "teacher.pt"}
    for path in sorted(run_dir.glob("*.pt")):
        if path.stem not in ("expert", "teacher", "expert_training") and not path.stem.endswith("_last"):
            found[path.stem] = path
    if not names:
        return {n: p for n, p in found.items() if p.is_file() or n == "expert"}
    missing = [n for n in names if n not in found or not (found[n].is_file() or n == "expert")]
    if missing:
        raise SystemExit(f"error: no checkpoint for {missing} in {run_dir} (found: "
                         f"{sorted(n for n, p in found.items() if p.is_file())})")
    return {n: found[n] for n in names}


def load_driver(name: str, path: Path, expert_kind: str, max_depth: float, backend: str = "torch",
                precision: str = "fp32"):
    if name == "expert":
        return ExpertDriver(make_expert(expert_kind, path))
    export_dir = path.parent / "export"
    if name == "teacher":
        teacher = load_teacher(path) if backend == "torch" else OnnxTeacherPolicy(export_dir, max_depth, precision)
        return TeacherDriver(teacher, max_depth)
    model = load_student(path)[0]
    if backend == "torch":
        return StudentDriver(WindowPolicy(model, max_depth))
    return StudentDriver(OnnxStudentPolicy(export_dir, name, model.modality, model.view, model.window, max_depth, precision))


def describe_policy(name: str, path: Path, expert_kind: str, dataset_fields: dict, meta_path: Path) -> dict:
    """What a policy is (for the tables), after checking it was trained on this world's images."""
    if name == "expert":
        return {"kind": "expert", "method": f"expert ({expert_kind})", "modality": "state", "view": "-", "kd": "-",
                "encoder": "-", "ae_train": 0.0, "ae_test": 0.0, "parameters": None}
    ckpt = load_checkpoint(path, name, "train_teacher.py" if name == "teacher" else "train_student.py")
    check_trained_on(ckpt["dataset"], dataset_fields, CHECKED_FIELDS, str(path), f"the world evaluated here ({meta_path})")
    margs, metrics = ckpt["model_args"], ckpt["metrics"]
    params = sum(v.numel() for k, v in ckpt["model"].items() if not k.endswith(("running_mean", "running_var", "num_batches_tracked")))
    enc_params = sum(v.numel() for k, v in ckpt["model"].items()
                     if k.startswith("encoder.") and not k.endswith(("running_mean", "running_var", "num_batches_tracked")))
    if name == "teacher":
        return {"kind": "teacher", "method": f"teacher ({margs['encoder']}, no LSTM)", "modality": "depth", "view": "omni",
                "kd": "-", "encoder": margs["encoder"], "ae_train": metrics["ae_train"], "ae_test": metrics["ae_test"],
                "parameters": params, "encoder_parameters": enc_params}
    kd, augment = ckpt["args"]["kd"], ckpt["args"].get("augment", "none")
    method = name
    if (margs["modality"], margs["view"], kd) == ("rgb", "single", "infonce"):
        method = "ours" if augment == "none" else f"ours + {augment} augmentation"
    return {"kind": "student", "method": method, "modality": margs["modality"], "view": margs["view"], "kd": kd,
            "augment": augment,
            "encoder": margs["encoder"], "ae_train": metrics["ae_train"], "ae_test": metrics["ae_test"],
            "parameters": params, "encoder_parameters": enc_params}


# ----------------------------------------------------------------------------------------------
# Closed-loop rollouts in worker processes
# ----------------------------------------------------------------------------------------------
def episode_options(scene: str, index: int) -> dict:
    """Episode `index`: the same layout, start and goal in every scene; only `scene` varies."""
    golden = (index * 0.6180339887498949) % 1.0
    return {"layout_seed": EVAL_SEED_BASE + index, "scene": scene, "goal_mode": ("static", "circle")[index % 2],
            "density": DENSITY_RANGE[0] + (DENSITY_RANGE[1] - DENSITY_RANGE[0]) * golden}


def run_episode(env: NavEnv, driver, options: dict) -> dict:
    obs, info = env.reset(seed=0, options=options)
    driver.reset(env.layout)
    start, goal_start = info["pose"].copy(), info["goal"].copy()  # what this policy was given (pairing)
    poses, policy_ms = [info["pose"][:2].copy()], []
    while True:
        t0 = time.perf_counter()
        action = driver.act(obs, info)
        policy_ms.append(1000 * (time.perf_counter() - t0))
        obs, _, terminated, truncated, info = env.step(action)
        poses.append(info["pose"][:2].copy())
        if terminated or truncated:
            break
    return {"event": info["event"], "collision": info["collision"], "steps": info["step"],
            "time_to_goal": info["step"] / 10.0 if info["event"] == "success" else None,
            "distance_moved": info["distance_moved"], "policy_ms": policy_ms, "path": np.array(poses),
            "start": start, "goal_start": goal_start}


_WORKER = {}


def _worker_init(files: dict, expert_kind: str, camera: dict, max_steps: int, backend: str, precision: str):
    torch.set_num_threads(1)
    _WORKER.update(files=files, expert_kind=expert_kind, max_depth=camera["max_depth"], drivers={},
                   backend=backend, precision=precision,
                   envs={mode: NavEnv(obs_mode=mode, camera=CameraModel(**camera), max_steps=max_steps,
                                      scenes=tuple(TRAIN_SCENES) + tuple(TEST_SCENES))
                         for mode in ("state", "images")})


def _episode_job(job):
    name, scene, index = job
    if name not in _WORKER["drivers"]:
        _WORKER["drivers"][name] = load_driver(name, Path(_WORKER["files"][name]), _WORKER["expert_kind"],
                                               _WORKER["max_depth"], _WORKER["backend"], _WORKER["precision"])
    driver = _WORKER["drivers"][name]
    return job, run_episode(_WORKER["envs"][driver.obs_mode], driver, episode_options(scene, index))


# ----------------------------------------------------------------------------------------------
# Metrics
# ----------------------------------------------------------------------------------------------
def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval for a binomial proportion (95% for the default z)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def summarize(results: list[dict]) -> dict:
    n = len(results)
    events = [r["event"] for r in results]
    successes = events.count("success")
    distance = np.array([r["distance_moved"] for r in results]) if n else np.zeros(0)
    times = [r["time_to_goal"] for r in results if r["time_to_goal"] is not None]
    policy_ms = np.concatenate([r["policy_ms"] for r in results]) if n else np.zeros(0)
    return {"episodes": n, "success_rate": successes / n if n else None, "success_ci95": wilson_interval(successes, n),
            "collision_rate": events.count("collision") / n if n else None,
            "timeout_rate": events.count("timeout") / n if n else None,
            "moving_distance_mean": float(distance.mean()) if n else None,
            "moving_distance_std": float(distance.std()) if n else None,
            "time_to_goal_mean": float(np.mean(times)) if times else None,
            "policy_ms_mean": float(policy_ms.mean()) if len(policy_ms) else None,
            "policy_ms_p99": float(np.percentile(policy_ms, 99)) if len(policy_ms) else None}


def paired_comparison(ours: list[dict], baseline: list[dict]) -> dict:
    """Success on the same episodes: discordant pairs and the exact two-sided sign test."""
    a = np.array([r["event"] == "success" for r in ours])
    b = np.array([r["event"] == "success" for r in baseline])
    only_ours, only_base = int((a & ~b).sum()), int((~a & b).sum())
    k, m = min(only_ours, only_base), only_ours + only_base
    p = min(1.0, 2 * sum(math.comb(m, i) for i in range(k + 1)) / 2 ** m) if m else 1.0
    return {"episodes": len(a), "both": int((a & b).sum()), "only_ours": only_ours, "only_baseline": only_base,
            "neither": int((~a & ~b).sum()), "success_difference": float(a.mean() - b.mean()), "sign_test_p": p}


# ----------------------------------------------------------------------------------------------
# Embeddings across appearances (paper IV-B), t-SNE, Grad-CAM
# ----------------------------------------------------------------------------------------------
def expert_trajectories(expert_kind, expert_path, count: int, steps: int, max_steps: int) -> list[dict]:
    env, driver, out = NavEnv(obs_mode="state", max_steps=max_steps), ExpertDriver(make_expert(expert_kind, expert_path)), []
    for index in range(count):
        options = episode_options("lab", index)
        obs, info = env.reset(seed=0, options=options)
        driver.reset(env.layout)
        poses, goals = [], []
        while len(poses) < steps:
            poses.append(info["pose"]), goals.append(info["goal"])
            obs, _, terminated, truncated, info = env.step(driver.act(obs, info))
            if terminated or truncated:
                break
        out.append({"options": options, "pose": np.array(poses), "goal_world": np.array(goals)})
    return out


@torch.no_grad()
def scene_embeddings(policies: dict, trajectories: list[dict], scenes: list[str], camera: CameraModel) -> dict:
    """{policy: (S, P, z) embeddings} at the same P poses rendered under each of S scenes: z1 for
    the teacher, z2 (the LSTM output over the trajectory's own window) for a student."""
    out = {name: [] for name in policies}
    with World(camera) as world:
        for scene in scenes:
            per_policy = {name: [] for name in policies}
            for traj in trajectories:
                world.load(make_layout(traj["options"]["layout_seed"], traj["options"]["density"],
                                       traj["options"]["goal_mode"]), scene)
                rgb, depth = zip(*(world.render(p) for p in traj["pose"]))
                rgb, depth = np.stack(rgb), np.stack(depth)  # (P, 4, H, W, 3), (P, 4, H, W)
                goal = np.stack([to_robot_frame(p, g - p[:2]) for p, g in zip(traj["pose"], traj["goal_world"])])
                for name, model in policies.items():
                    if name == "teacher":
                        omni = np.stack([to_omni(d) for d in depth])  # (P, H, 4W)
                        z = model.embed(preprocess_omni_depth(omni, camera.max_depth), preprocess_goal(goal))
                    else:
                        windows = window_indices(np.zeros(len(goal), np.int64), np.arange(len(goal)), model.window)
                        views = select_views(rgb if model.modality == "rgb" else depth, model.modality, model.view)
                        frames = preprocess_frames(views[windows], model.modality, camera.max_depth)
                        goals = preprocess_goal(goal[windows].reshape(-1, 2)).reshape(len(goal), model.window, 2)
                        z = model(frames, goals)[1]
                    per_policy[name].append(z.numpy())
            for name in policies:
                out[name].append(np.concatenate(per_policy[name]))
    return {name: np.stack(v) for name, v in out.items()}  # (S, P, z)


def similarity_summary(emb: np.ndarray, scenes: list[str]) -> dict:
    """Mean cosine similarity of embeddings at the same pose across scenes (the paper's mu), the
    per-pair matrix, and for reference the similarity of different poses within one scene."""
    unit = emb / np.maximum(np.linalg.norm(emb, axis=-1, keepdims=True), 1e-12)  # (S, P, z)
    s, p = unit.shape[:2]
    matrix = np.einsum("apz,bpz->ab", unit, unit) / p  # (S, S)
    off = ~np.eye(s, dtype=bool)
    train = [i for i, n in enumerate(scenes) if n in TRAIN_SCENES]
    other = [i for i in range(s) if i not in train]
    within = np.einsum("apz,aqz->apq", unit, unit)  # (S, P, P)
    different_pose = (within.sum((1, 2)) - np.trace(within, axis1=1, axis2=2)) / max(p * (p - 1), 1)
    return {"scenes": scenes, "matrix": matrix.round(4).tolist(), "mean_across_scenes": float(matrix[off].mean()),
            "mean_train_vs_test": float(matrix[np.ix_(train, other)].mean()) if train and other else None,
            "different_pose_same_scene": float(different_pose.mean())}


def encoder_feature_layer(encoder):
    """The encoder's last spatial feature map: layer4 of a ResNet, the last ReLU of the small CNN."""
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
        action, _ = model(frames, goals)
        action.norm().backward()
    finally:
        handle.remove()
    features, grad = store["features"][-model.views:], store["grad"][-model.views:]  # the last frame's views
    cam = torch.relu((grad.mean((2, 3), keepdim=True) * features).sum(1)).detach().numpy()  # (V, h, w)
    h, w = frames.shape[-2], frames.shape[-1] // model.views
    cam = np.concatenate([cv2.resize(c, (w, h), interpolation=cv2.INTER_LINEAR) for c in cam], axis=1)
    return cam / cam.max() if cam.max() > 0 else cam


# ----------------------------------------------------------------------------------------------
# Figures (written atomically as PNG)
# ----------------------------------------------------------------------------------------------
def save_figure(fig, path: Path) -> None:
    import matplotlib.pyplot as plt
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buffer.getvalue())


def plot_trajectories(episodes: list[tuple[str, dict, dict]], path: Path) -> None:
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Polygon
    fig, axes = plt.subplots(1, len(episodes), figsize=(5 * len(episodes), 5), squeeze=False)
    for ax, (title, options, paths) in zip(axes[0], episodes):
        layout = make_layout(options["layout_seed"], options["density"], options["goal_mode"])
        for cx, cy, r, _ in layout.cylinders:
            ax.add_patch(Circle((cx, cy), r, color="0.45"))
        for cx, cy, hx, hy, yaw, _ in layout.boxes:
            c, s = math.cos(yaw), math.sin(yaw)
            corners = [(cx + c * x - s * y, cy + s * x + c * y) for x, y in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))]
            ax.add_patch(Polygon(corners, color="0.45"))
        goal = layout.goal
        if goal.mode == "circle":
            ax.add_patch(Circle(goal.center, goal.radius, fill=False, ls="--", color="orange"))
        ax.plot(*goal.position(0.0), "*", color="orange", ms=16, label="goal (t = 0)")
        ax.plot(*layout.start[:2], "ko", ms=8, label="start")
        for name, (xy, event) in paths.items():
            ax.plot(xy[:, 0], xy[:, 1], lw=2, label=f"{name} ({event})")
        ax.set(xlim=(-ARENA_HALF, ARENA_HALF), ylim=(-ARENA_HALF, ARENA_HALF), aspect="equal", title=title)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(0.0, -0.08), ncol=2)
    save_figure(fig, path)


def plot_similarity(similarity: dict, path: Path) -> None:
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(similarity), figsize=(3.6 * len(similarity), 3.4), squeeze=False)
    for ax, (name, s) in zip(axes[0], similarity.items()):
        im = ax.imshow(np.array(s["matrix"]), vmin=0, vmax=1, cmap="viridis")
        ax.set_xticks(range(len(s["scenes"])), s["scenes"], rotation=60, fontsize=7)
        ax.set_yticks(range(len(s["scenes"])), s["scenes"], fontsize=7)
        ax.set_title(f"{name}\nmu = {s['mean_across_scenes']:.3f}", fontsize=9)
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8)
    save_figure(fig, path)


def plot_tsne(embeddings: dict, scenes: list[str], seed: int, path: Path) -> None:
    import matplotlib.pyplot as plt
    from sklearn.manifold import TSNE
    fig, axes = plt.subplots(1, len(embeddings), figsize=(3.6 * len(embeddings), 3.6), squeeze=False)
    for ax, (name, emb) in zip(axes[0], embeddings.items()):
        s, p, z = emb.shape
        points = TSNE(2, perplexity=min(30.0, (s * p - 1) / 3), init="pca", random_state=seed).fit_transform(emb.reshape(-1, z))
        for k, scene in enumerate(scenes):
            ax.scatter(*points[k * p:(k + 1) * p].T, s=6, label=scene)
        ax.set_title(name, fontsize=9)
        ax.set_xticks([]), ax.set_yticks([])
    axes[0][0].legend(fontsize=6, markerscale=2)
    save_figure(fig, path)


@torch.no_grad()
def alignment_with_teacher(students: dict, teacher, data: EpisodeDataset, count: int, max_depth: float) -> dict:
    """{student: mean cos(z1, z2) and InfoNCE top-1 within groups of 32} on `count` tuples of a split:
    does the student's embedding land on the teacher's, and does it still where it never trained?"""
    picks = np.linspace(0, len(data) - 1, count).round().astype(int)
    depth = np.stack([data.omni_depth(int(i)) for i in picks])
    z1 = teacher.embed(preprocess_omni_depth(depth, max_depth), preprocess_goal(data.goal_local[picks]))  # (N, z)
    out = {}
    for name, model in students.items():
        if model.lstm.hidden_size != z1.shape[1]:
            continue
        z2 = model(*dataset_windows(data, picks, model.modality, model.view, model.window, max_depth))[1]
        cos = torch.nn.functional.cosine_similarity(z1, z2).mean().item()
        hits = [(torch.nn.functional.normalize(z1[g:g + 32], dim=1) @ torch.nn.functional.normalize(z2[g:g + 32], dim=1).T)
                .argmax(1).eq(torch.arange(len(z1[g:g + 32]))).float().mean().item() for g in range(0, len(picks), 32)]
        out[name] = {"cosine": cos, "top1_in_32": float(np.mean(hits))}
    return out


def attention_figure(students: dict, data: EpisodeDataset, count: int, max_depth: float, path: Path) -> list[str]:
    """Rows: RGB, depth, then one Grad-CAM row per RGB single-view student; columns: test frames."""
    picks = np.linspace(0, len(data) - 1, count).round().astype(int)
    rows = {"RGB (front)": [], "depth (front)": []}
    for i in picks:
        rgb, depth = data.views(int(i))
        rows["RGB (front)"].append(cv2.cvtColor(rgb[0], cv2.COLOR_RGB2BGR))
        rows["depth (front)"].append(cv2.applyColorMap((255 * (1 - np.clip(depth[0] / max_depth, 0, 1))).astype(np.uint8),
                                                       cv2.COLORMAP_VIRIDIS))
    for name, model in students.items():
        rows[f"Grad-CAM {name}"] = []
        for i in picks:
            cam = grad_cam(model, *dataset_windows(data, [int(i)], "rgb", "single", model.window, max_depth))
            heat = cv2.applyColorMap((255 * cam).astype(np.uint8), cv2.COLORMAP_JET)
            base = cv2.cvtColor(data.views(int(i))[0][0], cv2.COLOR_RGB2BGR)
            rows[f"Grad-CAM {name}"].append(cv2.addWeighted(base, 0.5, heat, 0.5, 0))
    scale = max(1, 192 // rows["RGB (front)"][0].shape[1])
    strips = []
    for label, images in rows.items():
        strip = np.concatenate([cv2.resize(im, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST) for im in images], 1)
        band = np.full((18, strip.shape[1], 3), 255, np.uint8)
        cv2.putText(band, label, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        strips += [band, strip]
    atomic_write_bytes(path, cv2.imencode(".png", np.concatenate(strips, 0))[1].tobytes())
    return list(rows)


# ----------------------------------------------------------------------------------------------
# The report
# ----------------------------------------------------------------------------------------------
def paper_row(p: dict) -> dict:
    """The paper's corresponding row, for policies trained with the paper's recipe (no augmentation)."""
    return PAPER_ROWS.get((p["modality"], p["view"], p["kd"]), {}) if p.get("augment", "none") == "none" else {}


def fmt(x, digits=3):
    return "-" if x is None else f"{x:.{digits}f}"


def sr_text(s: dict) -> str:
    lo, hi = s["success_ci95"]
    return f"{100 * s['success_rate']:.0f} [{100 * lo:.0f}, {100 * hi:.0f}]"


def write_report(results: dict, path: Path) -> str:
    pol = results["policies"]
    lines = [f"# Evaluation of `{results['run_dir']}`", "",
             f"Command: `{results['command']}`. {results['episodes_per_scene']} paired episodes per scene "
             f"(static and circling goals alternate); training scenes {results['scenes']['train']}, held-out test "
             f"scenes {results['scenes']['test']}" + (f", procedural appearances {results['scenes']['appearance']}"
                                                      if results['scenes']['appearance'] else "") + ".",
             "SR: success rate in % with its Wilson 95% interval; MD: moving distance (m) until the episode "
             "ended, mean ± std; AE: the project's action error (MSE of normalized actions). The paper's numbers "
             "are its ResNet-18 rows (its AE uses its own action scale, its episodes its own arena); compare trends, "
             "not values.", "",
             "## Table II: action error", "",
             "| method | modality | view | KD | AE train | AE test | paper AE train | paper AE test |", "|-|-|-|-|-|-|-|-|"]
    for name, p in pol.items():
        paper = paper_row(p)
        lines.append(f"| {p['method']} | {p['modality']} | {p['view']} | {p['kd']} | {fmt(p['ae_train'], 4)} | "
                     f"{fmt(p['ae_test'], 4)} | {paper.get('ae_train', '-')} | {paper.get('ae_test', '-')} |")
    lines += ["", "## Table III: navigation", "",
              "| method | modality | view | SR train scenes | SR test scenes | MD test (m) | collisions test | "
              "#params | policy time ms mean (p99) | paper SR | paper MD | paper encoder time ms |",
              "|-|-|-|-|-|-|-|-|-|-|-|-|"]
    for name, p in pol.items():
        tr, te = p["closed_loop"]["train_scenes"], p["closed_loop"]["test_scenes"]
        paper = paper_row(p)
        params = "-" if p["parameters"] is None else f"{p['parameters'] / 1e6:.2f}M"
        lines.append(f"| {p['method']} | {p['modality']} | {p['view']} | {sr_text(tr)} | {sr_text(te)} | "
                     f"{te['moving_distance_mean']:.2f} ± {te['moving_distance_std']:.2f} | {100 * te['collision_rate']:.0f}% | "
                     f"{params} | {fmt(te['policy_ms_mean'], 2)} ({fmt(te['policy_ms_p99'], 2)}) | {paper.get('sr', '-')} | "
                     f"{paper.get('md', '-')} | {paper.get('time', '-')} |")
    if results["paired"]:
        lines += ["", "## Ours against each baseline on the same held-out episodes", "",
                  "| baseline | episodes | both succeed | only ours | only baseline | SR difference | sign test p |",
                  "|-|-|-|-|-|-|-|"]
        for name, c in results["paired"].items():
            lines.append(f"| {name} | {c['episodes']} | {c['both']} | {c['only_ours']} | {c['only_baseline']} | "
                         f"{100 * c['success_difference']:+.0f} pts | {c['sign_test_p']:.3f} |")
    if results["paired_with_without_kd"]:
        lines += ["", "## With and without distillation, trained alike, on the same episodes", "",
                  "| comparison | scenes | episodes | only with KD | only without | SR difference | sign test p |",
                  "|-|-|-|-|-|-|-|"]
        for label, groups in results["paired_with_without_kd"].items():
            for g, c in groups.items():
                lines.append(f"| {label} | {g} | {c['episodes']} | {c['only_ours']} | {c['only_baseline']} | "
                             f"{100 * c['success_difference']:+.1f} pts | {c['sign_test_p']:.4f} |")
    lines += ["", "## By scene (SR %)", "", "| method | " + " | ".join(results["scenes"]["all"]) + " |",
              "|-|" + "-|" * len(results["scenes"]["all"])]
    for name, p in pol.items():
        lines.append(f"| {p['method']} | " + " | ".join(f"{100 * p['closed_loop']['by_scene'][s]['success_rate']:.0f}"
                                                        for s in results["scenes"]["all"]) + " |")
    if results["embedding_similarity"]:
        lines += ["", "## Embedding similarity across scenes (paper IV-B)", "",
                  "Mean cosine similarity of embeddings at the same pose rendered in every scene (mu), between "
                  "training and test scenes, and for reference between different poses of one scene.", "",
                  "| policy | mu (all scene pairs) | training vs test scenes | different poses, same scene |", "|-|-|-|-|"]
        for name, s in results["embedding_similarity"].items():
            lines.append(f"| {name} | {s['mean_across_scenes']:.3f} | {fmt(s['mean_train_vs_test'])} | "
                         f"{s['different_pose_same_scene']:.3f} |")
    if results["alignment_with_teacher"]:
        lines += ["", "## Student embedding z2 against the teacher's z1 (same tuples)", "",
                  "Mean cosine similarity, and how often z2 picks its own z1 among 32 (InfoNCE's top-1; chance 3%), on "
                  "the training split and the held-out test split (new layouts and scenes). Only students with "
                  "z = the teacher's; imitation-only students are shown for reference (nothing aligns them).", "",
                  "| student | cos train | cos test | top-1 train | top-1 test |", "|-|-|-|-|-|"]
        for name, a in results["alignment_with_teacher"].items():
            lines.append(f"| {name} | {a['train']['cosine']:.3f} | {a['test']['cosine']:.3f} | "
                         f"{100 * a['train']['top1_in_32']:.0f}% | {100 * a['test']['top1_in_32']:.0f}% |")
    lines += ["", "## Figures", ""]
    for title, file in results["figures"].items():
        lines += [f"### {title}", "", f"![{title}]({file})", ""]
    text = "\n".join(lines) + "\n"
    atomic_write_bytes(path, text.encode())
    return text


if __name__ == "__main__":
    import sys
    args = parse_args(Args, PRESETS, description=__doc__.split("\n")[0])
    if args.backend not in ("torch", "onnx") or args.onnx_precision not in ("fp32", "fp16"):
        raise SystemExit(f"error: --backend {args.backend!r} / --onnx-precision {args.onnx_precision!r}: "
                         f"expected torch|onnx and fp32|fp16")
    run_dir = Path(args.run_dir)
    eval_dir = run_dir / ("eval" if args.backend == "torch" else "eval_onnx")
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.torch_threads)
    meta_path = run_dir / "data" / "train" / "meta.json"
    train_data, test_data = EpisodeDataset(run_dir / "data" / "train"), EpisodeDataset(run_dir / "data" / "test")
    meta = train_data.meta
    dataset_fields = {k: meta[k] for k in CHECKED_FIELDS}
    camera = camera_from_meta(meta)
    files = policy_files(run_dir, args.policies)
    described = {n: describe_policy(n, p, meta["expert"], dataset_fields, meta_path) for n, p in files.items()}
    if args.backend == "onnx":
        sfx = "" if args.onnx_precision == "fp32" else "_fp16"
        for name in files:
            needed = [f"teacher{sfx}.onnx"] if name == "teacher" else [] if name == "expert" else \
                [f"{name}_encoder{sfx}.onnx", f"{name}_head{sfx}.onnx"]
            missing = [f for f in needed if not (run_dir / "export" / f).is_file()]
            if missing:
                raise SystemExit(f"error: --backend onnx: {[str(run_dir / 'export' / f) for f in missing]} missing; "
                                 f"run python export_onnx.py --run-dir {run_dir} --policies {name}")
    print(args_table(args))
    scenes = {"train": list(TRAIN_SCENES), "test": list(TEST_SCENES),
              "appearance": [f"proc-{s}" for s in args.test_appearance_seeds]}
    all_scenes = scenes["train"] + scenes["test"] + scenes["appearance"]

    # Closed loop: every policy on every (scene, episode), in parallel workers.
    t0 = time.time()
    jobs = [(name, scene, i) for name in files for scene in all_scenes for i in range(args.episodes_per_scene)]
    episodes = {}
    ctx = mp.get_context("spawn")
    with ctx.Pool(args.workers, _worker_init, ({n: str(p) for n, p in files.items()}, meta["expert"], camera,
                                               args.max_steps, args.backend, args.onnx_precision)) as pool:
        for job, result in tqdm(pool.imap_unordered(_episode_job, jobs), total=len(jobs), desc="[eval] episodes"):
            episodes[job] = result
    print(f"[eval] {len(jobs)} episodes in {time.time() - t0:.0f} s")

    for name, p in described.items():
        mine = {scene: [episodes[(name, scene, i)] for i in range(args.episodes_per_scene)] for scene in all_scenes}
        groups = {g: [r for s in scenes[g] for r in mine[s]] for g in scenes}
        p["closed_loop"] = {f"{g}_scenes" if g != "appearance" else g: summarize(rs) for g, rs in groups.items()}
        p["closed_loop"]["by_scene"] = {s: summarize(rs) for s, rs in mine.items()}
        p["closed_loop"]["by_goal_mode"] = {f"{g}_{mode}": summarize([r for s in scenes[g] for i, r in enumerate(mine[s])
                                                                      if episode_options(s, i)["goal_mode"] == mode])
                                            for g in ("train", "test") for mode in ("static", "circle")}
    ours = [n for n, p in described.items() if p["method"] == "ours"]
    paired = {}
    if ours:
        test_eps = [(s, i) for s in scenes["test"] for i in range(args.episodes_per_scene)]
        for name in described:
            if name != ours[0]:
                paired[name] = paired_comparison([episodes[(ours[0], s, i)] for s, i in test_eps],
                                                 [episodes[(name, s, i)] for s, i in test_eps])
    # Each distilled RGB single-view student against the imitation-only one trained the same way
    # (same augmentation), in the training scenes and in the held-out ones.
    matched = {}
    for name, p in described.items():
        if (p["kind"], p["modality"], p["view"], p["kd"]) != ("student", "rgb", "single", "infonce"):
            continue
        for base, q in described.items():
            if (q["kind"], q["modality"], q["view"], q["kd"], q.get("augment")) == ("student", "rgb", "single", "none", p["augment"]):
                matched[f"{name} vs {base}"] = {
                    g: paired_comparison([episodes[(name, s, i)] for s in scenes[g] for i in range(args.episodes_per_scene)],
                                         [episodes[(base, s, i)] for s in scenes[g] for i in range(args.episodes_per_scene)])
                    for g in ("train", "test")}
    eval_dir.mkdir(parents=True, exist_ok=True)
    figures = {}

    # Trajectories of every policy on one static and one circling episode of the first test scene.
    shown = []
    for i in range(min(2, args.episodes_per_scene)):
        scene = scenes["test"][0]
        shown.append((f"{scene}, episode {i} ({episode_options(scene, i)['goal_mode']} goal)", episode_options(scene, i),
                      {n: (episodes[(n, scene, i)]["path"], episodes[(n, scene, i)]["event"]) for n in files}))
    plot_trajectories(shown, eval_dir / "trajectories.png")
    figures["Trajectories (held-out scene)"] = "trajectories.png"

    # Embeddings at the same poses under every scene.
    t0 = time.time()
    models = {n: (load_teacher(p) if n == "teacher" else load_student(p)[0]) for n, p in files.items() if n != "expert"}
    similarity = {}
    if models and args.similarity_trajectories > 0 and args.backend == "torch":  # analyses of the torch models
        trajectories = expert_trajectories(meta["expert"], files.get("expert", run_dir / "expert.pt"),
                                           args.similarity_trajectories, args.similarity_steps, args.max_steps)
        embeddings = scene_embeddings(models, trajectories, all_scenes, CameraModel(**camera))
        similarity = {n: similarity_summary(e, all_scenes) for n, e in embeddings.items()}
        print(f"[eval] embeddings of {len(models)} policies at the same poses in {len(all_scenes)} scenes: "
              f"{time.time() - t0:.0f} s")
        plot_similarity(similarity, eval_dir / "embedding_similarity.png")
        plot_tsne(embeddings, all_scenes, args.seed, eval_dir / "tsne.png")
        print(f"[eval] similarity and t-SNE figures: {time.time() - t0:.0f} s")
        figures["Embedding similarity across scenes"] = "embedding_similarity.png"
        figures["t-SNE of embeddings, coloured by scene"] = "tsne.png"
    alignment = {}
    if "teacher" in models and args.backend == "torch":  # z2 against z1 on the train and held-out test splits
        students = {n: m for n, m in models.items() if n != "teacher"}
        for split, data in (("train", train_data), ("test", test_data)):
            for n, a in alignment_with_teacher(students, models["teacher"], data, args.alignment_samples,
                                               camera["max_depth"]).items():
                alignment.setdefault(n, {})[split] = a
    rgb_students = {n: m for n, m in models.items() if n != "teacher" and m.modality == "rgb" and m.view == "single"}
    if rgb_students and args.attention_samples > 0 and args.backend == "torch":
        attention_figure(rgb_students, test_data, args.attention_samples, camera["max_depth"], eval_dir / "attention.png")
        figures["Grad-CAM attention on held-out test frames (RGB single-view students)"] = "attention.png"

    results = {"run_dir": str(run_dir), "command": "python " + " ".join(sys.argv), "config": dataclasses.asdict(args),
               "camera": camera, "expert": meta["expert"], "episodes_per_scene": args.episodes_per_scene,
               "scenes": {**scenes, "all": all_scenes}, "policies": described, "paired": paired,
               "paired_with_without_kd": matched,
               "embedding_similarity": similarity, "alignment_with_teacher": alignment, "figures": figures,
               "tables": {"table2": [{"name": n, **{k: p[k] for k in ("method", "modality", "view", "kd", "ae_train", "ae_test")},
                                      "paper": paper_row(p) or None} for n, p in described.items()],
                          "table3": [{"name": n, "method": p["method"], "modality": p["modality"], "view": p["view"],
                                      "train_scenes": p["closed_loop"]["train_scenes"], "test_scenes": p["closed_loop"]["test_scenes"],
                                      "parameters": p["parameters"],
                                      "paper": paper_row(p) or None} for n, p in described.items()]}}
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(["policy", "scene", "episode", "layout_seed", "goal_mode", "start_x", "start_y", "start_yaw",
                     "goal_x", "goal_y", "event", "steps", "distance_moved", "time_to_goal"])
    for (name, scene, i), r in sorted(episodes.items()):
        o = episode_options(scene, i)
        writer.writerow([name, scene, i, o["layout_seed"], o["goal_mode"], *(f"{v:.6f}" for v in r["start"]),
                         *(f"{v:.6f}" for v in r["goal_start"]), r["event"], r["steps"], f"{r['distance_moved']:.3f}",
                         r["time_to_goal"]])
    atomic_write_bytes(eval_dir / "episodes.csv", buffer.getvalue().encode())
    atomic_write_json(eval_dir / "results.json", results)
    report = write_report(results, eval_dir / "REPORT.md")
    print(report[report.index("## Table III"):report.index("\n\n", report.index("| method | modality | view | SR"))])
    print(f"[eval] {eval_dir / 'REPORT.md'}")
