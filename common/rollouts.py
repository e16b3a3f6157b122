"""The policies as drivers, and closed-loop episodes in rollout workers: what evaluate.py drives (and the
benchmarks time). A driver is reset(layout) and act(obs, info) -> action (3,) in [-1, 1]; load_driver
makes one from a checkpoint (torch) or from its export (ONNX Runtime); run_episode drives one episode and
returns what the evaluation and the episode store keep; run_episode_batch drives several episodes of a torch
student in lock step with one forward pass per step for all of them (batched inference, issue 46).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from common.env import CONTROL_HZ, NavEnv
from common.expert import make_expert
from common.onnx_policy import OnnxStudentPolicy, OnnxTeacherPolicy
from common.student import WindowBatch, WindowPolicy, load_student
from common.teacher import TorchTeacherStream, load_teacher
from common.workers import worker_state
from common.world import NUM_CAMERAS, CameraModel


class ExpertDriver:
    obs_mode, cameras = "state", ()

    def __init__(self, expert):
        self.expert = expert

    def reset(self, layout):
        self.expert.reset(layout)

    def act(self, obs, info):
        return self.expert.act(obs, info["pose"], info["goal"])


class TeacherDriver:
    obs_mode, cameras = "images", tuple(range(NUM_CAMERAS))

    def __init__(self, stream):  # a TorchTeacherStream or an OnnxTeacherPolicy: it keeps the goal history
        self.stream = stream

    def reset(self, layout):
        self.stream.reset()

    def act(self, obs, info):
        return self.stream.act(obs["rgb"], obs["depth"], obs["goal"])


class StudentDriver:
    obs_mode = "images"

    def __init__(self, policy, cameras: tuple[int, ...]):  # a WindowPolicy (torch) or an OnnxStudentPolicy
        self.policy, self.cameras = policy, cameras  # only these cameras are rendered for it

    def reset(self, layout):
        self.policy.reset()

    def act(self, obs, info):
        return self.policy.act(obs["rgb"], obs["depth"], obs["goal"])


def load_driver(name: str, path: Path, expert_kind: str, max_depth: float, backend: str = "torch",
                precision: str = "fp32"):
    if name == "expert":
        return ExpertDriver(make_expert(expert_kind, path))
    export_dir = path.parent / "export"
    if name == "teacher":
        teacher = load_teacher(path)
        return TeacherDriver(TorchTeacherStream(teacher, max_depth) if backend == "torch" else
                             OnnxTeacherPolicy(export_dir, max_depth, teacher.goal_history, precision))
    model = load_student(path)[0]
    if backend == "torch":
        return StudentDriver(WindowPolicy(model, max_depth), model.cameras())
    return StudentDriver(OnnxStudentPolicy(export_dir, name, model.modality, model.view, model.window, max_depth, precision),
                         model.cameras())


def time_to_goal(event: str, steps: int) -> float | None:
    """Seconds to the goal of a successful episode of `steps` control steps; None otherwise."""
    return steps / CONTROL_HZ if event == "success" else None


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
    return episode_result(info, policy_ms, poses, start, goal_start)


def episode_result(info: dict, policy_ms: list, poses: list, start, goal_start) -> dict:
    """What the evaluation and the episode store keep of a finished episode (its last info, its per-step policy
    times and positions, the start pose and goal it was given)."""
    return {"event": info["event"], "collision": info["collision"], "steps": info["step"],
            "time_to_goal": time_to_goal(info["event"], info["step"]),
            "distance_moved": info["distance_moved"], "policy_ms": policy_ms, "path": np.array(poses),
            "start": start, "goal_start": goal_start}


def batchable(driver) -> bool:
    """Whether run_episode_batch can drive this driver's episodes together: a torch student's WindowPolicy."""
    return isinstance(driver, StudentDriver) and type(driver.policy) is WindowPolicy


def run_episode_batch(envs: list[NavEnv], driver: StudentDriver, options: list[dict]) -> list[dict]:
    """run_episode for len(options) episodes of one torch student at once, episode i in envs[i], in lock step:
    each control step one WindowBatch forward for every episode still running (its share of that forward's
    time is its policy_ms). The same episodes as run_episode drives, to the float rounding of a batched
    forward (tests/test_evaluate.py)."""
    batch = WindowBatch(driver.policy, len(options))
    observations, infos, results = [], [], [None] * len(options)
    for i, (env, o) in enumerate(zip(envs, options)):
        obs, info = env.reset(seed=0, options=o)
        observations.append(obs)
        infos.append(info)
    starts = [(info["pose"].copy(), info["goal"].copy()) for info in infos]  # what this policy was given (pairing)
    poses, policy_ms = [[info["pose"][:2].copy()] for info in infos], [[] for _ in options]
    live = list(range(len(options)))
    while live:
        t0 = time.perf_counter()
        actions = batch.act(live, [observations[i]["rgb"] for i in live], [observations[i]["depth"] for i in live],
                            [observations[i]["goal"] for i in live])  # (N, 3)
        share_ms = 1000 * (time.perf_counter() - t0) / len(live)
        for i, action in zip(live, actions):
            policy_ms[i].append(share_ms)
            observations[i], _, terminated, truncated, infos[i] = envs[i].step(action)
            poses[i].append(infos[i]["pose"][:2].copy())
            if terminated or truncated:
                results[i] = episode_result(infos[i], policy_ms[i], poses[i], *starts[i])
        live = [i for i in live if results[i] is None]
    return results


def setup_episode_worker(files: dict, expert_kind: str, camera: dict, max_steps: int, backend: str,
                         precision: str) -> dict:
    """A rollout worker's settings (common/workers.py); drivers and environments are made on first use."""
    return dict(files=files, expert_kind=expert_kind, camera=camera, max_steps=max_steps, drivers={}, envs={},
                backend=backend, precision=precision)


def episode_chunk_job(chunk):
    """[(job (name, scene_index, scene, index), the episode's options)], every job of one policy -> [(job,
    result)], in a worker set up by setup_episode_worker: each policy's driver and each rendering need's
    environments made once. A torch student's chunk runs batched (run_episode_batch), any other one episode
    after another (run_episode). The chunks are cut from the evaluation's job list, never by the worker count,
    so which episodes share a batch, and so every result, does not depend on the workers."""
    worker = worker_state()
    name = chunk[0][0][0]
    if name not in worker["drivers"]:
        worker["drivers"][name] = load_driver(name, Path(worker["files"][name]), worker["expert_kind"],
                                              worker["camera"]["max_depth"], worker["backend"], worker["precision"])
    driver = worker["drivers"][name]
    key = (driver.obs_mode, driver.cameras)  # environments per rendering need, reused across chunks
    envs = worker["envs"].setdefault(key, [])
    while len(envs) < (len(chunk) if batchable(driver) else 1):  # no expert state: only the expert reads it
        envs.append(NavEnv(obs_mode=driver.obs_mode, camera=CameraModel(**worker["camera"]),  # ('state' mode: always)
                           max_steps=worker["max_steps"], cameras=driver.cameras, observe_state=False))
    jobs, options = [job for job, _ in chunk], [o for _, o in chunk]
    if batchable(driver):
        return list(zip(jobs, run_episode_batch(envs[:len(chunk)], driver, options)))
    return [(job, run_episode(envs[0], driver, o)) for job, o in zip(jobs, options)]


def episode_chunks(jobs: list, size: int) -> list[list]:
    """The evaluation's jobs (name, ...) cut into chunks of up to `size` consecutive jobs of one policy."""
    chunks = []
    for job in jobs:
        if chunks and chunks[-1][-1][0] == job[0] and len(chunks[-1]) < size:
            chunks[-1].append(job)
        else:
            chunks.append([job])
    return chunks
