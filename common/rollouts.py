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


def run_episode(env: NavEnv, driver, options: dict, frames: list | None = None) -> dict:
    """One episode of `driver` on `options`; with `frames` (a list), each observation the driver was given, the
    first and one after each step (videos: common/videos.py), is appended to it."""
    obs, info = env.reset(seed=0, options=options)
    driver.reset(env.layout)
    start, goal_start = info["pose"].copy(), info["goal"].copy()  # what this policy was given (pairing)
    poses, goals, actions, policy_ms = [info["pose"].copy()], [info["goal"].copy()], [], []
    while True:
        if frames is not None:
            frames.append(observed(obs, driver.cameras))
        t0 = time.perf_counter()
        action = driver.act(obs, info)
        policy_ms.append(1000 * (time.perf_counter() - t0))
        actions.append(np.asarray(action, np.float64).reshape(3))
        obs, _, terminated, truncated, info = env.step(action)
        poses.append(info["pose"].copy())
        goals.append(np.asarray(info["goal"], np.float64).copy())
        if terminated or truncated:
            break
    if frames is not None:
        frames.append(observed(obs, driver.cameras))
    return episode_result(info, policy_ms, poses, goals, actions, start, goal_start)


def observed(obs, cameras: tuple[int, ...]) -> dict:
    """What a video keeps of an observation: the views of the cameras the driver uses, in its order (rgb
    (V, H, W, 3) uint8, depth (V, H, W) m; none for the expert, which drives from its state)."""
    if not isinstance(obs, dict):  # the expert's state
        return {}
    return {"rgb": obs["rgb"][list(cameras)], "depth": obs["depth"][list(cameras)]}


def episode_result(info: dict, policy_ms: list, poses: list, goals: list, actions: list, start, goal_start) -> dict:
    """What the evaluation and the episode store keep of a finished episode (its last info, its per-step policy
    times, its poses (steps + 1, 3: x, y, yaw), the goal's position at each of them (steps + 1, 2), the actions
    commanded (steps, 3: vx, vy, omega in [-1, 1], the robot's frame), the start pose and goal it was given)."""
    pose = np.array(poses, np.float64).reshape(-1, 3)
    return {"event": info["event"], "collision": info["collision"], "steps": info["step"],
            "time_to_goal": time_to_goal(info["event"], info["step"]),
            "distance_moved": info["distance_moved"], "policy_ms": policy_ms, "path": pose[:, :2], "pose": pose,
            "goal": np.array(goals, np.float64).reshape(-1, 2), "action": np.array(actions, np.float64).reshape(-1, 3),
            "start": start, "goal_start": goal_start}


def batchable(driver) -> bool:
    """Whether run_episode_batch can drive this driver's episodes together: a torch student's WindowPolicy."""
    return isinstance(driver, StudentDriver) and type(driver.policy) is WindowPolicy


def run_episode_batch(envs: list[NavEnv], driver: StudentDriver, options: list[dict],
                      frames: dict | None = None) -> list[dict]:
    """run_episode for len(options) episodes of one torch student at once, episode i in envs[i], in lock step:
    each control step one WindowBatch forward for every episode still running (its share of that forward's
    time is its policy_ms). The same episodes as run_episode drives, to the float rounding of a batched
    forward (tests/test_evaluate.py). `frames`: {i: list} collects episode i's observations (run_episode's)."""
    batch = WindowBatch(driver.policy, len(options))
    observations, infos, results = [], [], [None] * len(options)
    for i, (env, o) in enumerate(zip(envs, options)):
        obs, info = env.reset(seed=0, options=o)
        observations.append(obs)
        infos.append(info)
    starts = [(info["pose"].copy(), info["goal"].copy()) for info in infos]  # what this policy was given (pairing)
    poses, goals = [[info["pose"].copy()] for info in infos], [[info["goal"].copy()] for info in infos]
    actions, policy_ms = [[] for _ in options], [[] for _ in options]
    frames = frames or {}
    live = list(range(len(options)))
    while live:
        for i in live:
            if i in frames:
                frames[i].append(observed(observations[i], driver.cameras))
        t0 = time.perf_counter()
        commanded = batch.act(live, [observations[i]["rgb"] for i in live], [observations[i]["depth"] for i in live],
                              [observations[i]["goal"] for i in live])  # (N, 3)
        share_ms = 1000 * (time.perf_counter() - t0) / len(live)
        for i, action in zip(live, commanded):
            policy_ms[i].append(share_ms)
            actions[i].append(np.asarray(action, np.float64).reshape(3))
            observations[i], _, terminated, truncated, infos[i] = envs[i].step(action)
            poses[i].append(infos[i]["pose"].copy())
            goals[i].append(np.asarray(infos[i]["goal"], np.float64).copy())
            if terminated or truncated:
                if i in frames:
                    frames[i].append(observed(observations[i], driver.cameras))
                results[i] = episode_result(infos[i], policy_ms[i], poses[i], goals[i], actions[i], *starts[i])
        live = [i for i in live if results[i] is None]
    return results


def setup_episode_worker(files: dict, expert_kind: str, camera: dict, max_steps: int, backend: str,
                         precision: str) -> dict:
    """A rollout worker's settings (common/workers.py); drivers and environments are made on first use."""
    return dict(files=files, expert_kind=expert_kind, camera=camera, max_steps=max_steps, drivers={}, envs={},
                backend=backend, precision=precision)


def chunk_driver(name: str):
    """The worker's driver of policy `name` and its environments (one per episode of a batch), made on first use."""
    worker = worker_state()
    if name not in worker["drivers"]:
        worker["drivers"][name] = load_driver(name, Path(worker["files"][name]), worker["expert_kind"],
                                              worker["camera"]["max_depth"], worker["backend"], worker["precision"])
    driver = worker["drivers"][name]
    return driver, worker["envs"].setdefault((driver.obs_mode, driver.cameras), [])  # per rendering need, reused


def episode_chunk_job(chunk, record=()):
    """[(job (name, scene_index, scene, index), the episode's options)], every job of one policy -> [(job,
    result)], in a worker set up by setup_episode_worker: each policy's driver and each rendering need's
    environments made once. A torch student's chunk runs batched (run_episode_batch), any other one episode
    after another (run_episode). The chunks are cut from the evaluation's job list, never by the worker count,
    so which episodes share a batch, and so every result, does not depend on the workers.
    With `record` (jobs of the chunk): the videos' drive, [(job, result, observations, layout, what the driver
    sees)] for those jobs alone; a batched chunk is driven whole, as it was scored."""
    worker = worker_state()
    driver, envs = chunk_driver(chunk[0][0][0])
    batched = batchable(driver)
    while len(envs) < (len(chunk) if batched else 1):  # no expert state: only the expert reads it ('state' mode: always)
        envs.append(NavEnv(obs_mode=driver.obs_mode, camera=CameraModel(**worker["camera"]),
                           max_steps=worker["max_steps"], cameras=driver.cameras, observe_state=False))
    jobs, options = [job for job, _ in chunk], [o for _, o in chunk]
    if not record:
        if batched:
            return list(zip(jobs, run_episode_batch(envs[:len(chunk)], driver, options)))
        return [(job, run_episode(envs[0], driver, o)) for job, o in zip(jobs, options)]
    sees = ("depth" if isinstance(driver, TeacherDriver) else driver.policy.modality) if driver.cameras else None
    if batched:
        frames = {i: [] for i, job in enumerate(jobs) if job in record}
        results = run_episode_batch(envs[:len(chunk)], driver, options, frames)
        return [(jobs[i], results[i], f, envs[i].layout, (sees, driver.cameras)) for i, f in frames.items()]
    out = []
    for job, o in zip(jobs, options):
        if job in record:
            frames = []
            out.append((job, run_episode(envs[0], driver, o, frames), frames, envs[0].layout, (sees, driver.cameras)))
    return out


def recorded_chunk_job(work):
    """episode_chunk_job(chunk, record) for a pool's map: work = (chunk, record)."""
    return episode_chunk_job(*work)


def episode_chunks(jobs: list, size: int) -> list[list]:
    """The evaluation's jobs (name, ...) cut into chunks of up to `size` consecutive jobs of one policy."""
    chunks = []
    for job in jobs:
        if chunks and chunks[-1][-1][0] == job[0] and len(chunks[-1]) < size:
            chunks[-1].append(job)
        else:
            chunks.append([job])
    return chunks
