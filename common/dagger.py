"""DAgger rounds, shared by the teacher and the student (paper IV-A): the policy being trained
drives, mixed with the expert, and the expert labels every state it visits.

Round k executes the expert's action with probability beta_k at each step, else the policy's own;
every visited state is recorded, in the dataset format of common/dataset.py, with `action` = the
expert's label there and `executed_action` = what was driven. The episodes are fresh layouts from
the training layout range, in the training scenes only (`check_training_scene`), static and
circling goals alternating, densities spread over the training range. Rollouts run in worker
processes, each loading the round's policy from its checkpoint (weights only). The closed-loop
validation below drives a torch student's episodes 16 at a time in lock step (validation_batch: one
forward a step for all, only the student's camera rendered); the rounds, which record all four
cameras for the dataset, and the teacher's validation drive one episode at a time.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common.dataset import appearances_per_episode, depth_to_mm, write_episode
from common.env import NavEnv
from common.expert import make_expert
from common.geometry import LAYOUT_SEED_SPLITS, spread_density
from common.io import atomic_write_json
from common.scenes import TRAIN_SCENES, check_training_scene
from common.workers import worker_pool, worker_state
from common.world import CameraModel

# Training layouts the recording never uses (it takes the first ~1000 of data_train): the students'
# rounds from STUDENT_SEED_BASE, the teacher's from TEACHER_SEED_BASE, 1000 per round.
STUDENT_SEED_BASE = LAYOUT_SEED_SPLITS["data_train"][0] + 50_000
TEACHER_SEED_BASE = LAYOUT_SEED_SPLITS["data_train"][0] + 70_000
EPISODES_PER_ROUND_MAX = 1_000


def dagger_episode_options(seed_base: int, round_index: int, index: int, pool=tuple(TRAIN_SCENES)) -> dict:
    """Episode `index` of a round: a fresh training layout, the pool's appearances in turn."""
    if not 0 <= index < EPISODES_PER_ROUND_MAX:
        raise ValueError(f"DAgger episode index {index} outside [0, {EPISODES_PER_ROUND_MAX})")
    return {"layout_seed": seed_base + EPISODES_PER_ROUND_MAX * round_index + index,
            "scene": check_training_scene(tuple(pool)[index % len(pool)]),
            "goal_mode": ("static", "circle")[(index // 4) % 2], "density": spread_density(index)}


def dagger_rollout(env: NavEnv, expert, policy, options: dict, beta: float, seed: int):
    """One mixed-policy episode: each step executes the expert's action with probability beta, else
    the policy's (`policy.reset()`, `policy.act(rgb, depth, goal_local) -> (3,)`). Returns (arrays in
    the dataset's format, with `action` = the expert's label at every visited state and
    `executed_action` = what was driven, result dict)."""
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed, options=options)
    expert.reset(env.layout)
    policy.reset()
    frames = {k: [] for k in ("pose", "goal_local", "goal_world", "state", "action", "executed_action", "rgb",
                              "depth_mm", "step", "success", "collision")}
    policy_steps = 0
    while True:
        label = expert.act(obs["state"], info["pose"], info["goal"])
        own_action = policy.act(obs["rgb"], obs["depth"], obs["goal"])
        from_expert = rng.random() < beta
        executed = label if from_expert else own_action
        policy_steps += not from_expert
        for key, value in (("pose", info["pose"]), ("goal_local", obs["goal"]), ("goal_world", info["goal"]),
                           ("state", obs["state"]), ("action", label), ("executed_action", executed),
                           ("rgb", obs["rgb"]), ("depth_mm", depth_to_mm(obs["depth"])), ("step", info["step"])):
            frames[key].append(value)
        obs, _, terminated, truncated, info = env.step(executed)
        frames["success"].append(info["event"] == "success")
        frames["collision"].append(info["event"] == "collision")
        if terminated or truncated:
            break
    return {k: np.array(v) for k, v in frames.items()}, rollout_result(env, info, policy_steps)


def rollout_result(env: NavEnv, info: dict, policy_steps: int) -> dict:
    """What a finished mixed-policy episode reports: its outcome, its length, the steps the policy drove, and its
    layout, goal mode and look."""
    return {"event": info["event"], "steps": info["step"], "policy_steps": policy_steps,
            "layout_seed": env.layout.seed, "goal_mode": env.layout.goal.mode, "scene": env.scene}


def load_driving_policy(kind: str, checkpoint: str, max_depth: float):
    """The round's policy in its streaming form: a student's WindowPolicy or the teacher's stream."""
    if kind == "student":
        from common.student import WindowPolicy, load_student
        return WindowPolicy(load_student(checkpoint)[0], max_depth)
    if kind == "teacher":
        from common.teacher import TorchTeacherStream, load_teacher
        return TorchTeacherStream(load_teacher(checkpoint), max_depth)
    raise ValueError(f"policy kind {kind!r} is not one of ('student', 'teacher')")


def _setup_worker(kind: str, checkpoint: str, expert_kind: str, expert_path: str, camera: dict, max_steps: int) -> dict:
    """A rollout worker's policy, expert and environment (common/workers.py)."""
    return {"policy": load_driving_policy(kind, checkpoint, camera["max_depth"]),
            "expert": make_expert(expert_kind, expert_path),
            "env": NavEnv(obs_mode="images", camera=CameraModel(**camera), max_steps=max_steps),
            "camera": camera, "max_steps": max_steps, "expert_from": (expert_kind, expert_path)}


def _job(job):
    worker = worker_state()
    round_dir, seed_base, round_index, index, beta, seed, looks, per_episode = job
    env = worker["env"]
    arrays, result = dagger_rollout(env, worker["expert"], worker["policy"],
                                    dagger_episode_options(seed_base, round_index, index, looks), beta, seed)
    scenes = env.record_appearances(arrays, looks, index, per_episode)  # as the recording pairs them
    write_episode(round_dir, index, arrays, {"index": index, "split": "dagger", "length": result["steps"],
                                             "beta": beta, "noise_seed": seed, **result, "scenes": scenes})
    return result


def collect_round(kind: str, checkpoint: Path, round_dir: Path, round_index: int, episodes: int, beta: float,
                  seed: int, seed_base: int, train_meta: dict, camera: dict, expert_path: Path, max_steps: int,
                  workers: int, tag: str = "dagger") -> list[dict]:
    """Drive `episodes` mixed episodes with the policy in `checkpoint` and write them to round_dir
    (redone whole if a previous attempt was interrupted); returns one result dict per episode. The
    episodes use the training split's appearance pool; a student's rounds are rendered in as many
    appearances per episode as its data (the teacher sees depth only: one)."""
    shutil.rmtree(round_dir, ignore_errors=True)
    round_dir.mkdir(parents=True)
    looks = tuple(train_meta.get("scenes", TRAIN_SCENES))  # the training split's appearance pool
    per_episode = appearances_per_episode(train_meta) if kind == "student" else 1
    atomic_write_json(round_dir / "meta.json", {**train_meta, "split": "dagger", "dagger_round": round_index,
                                                "beta": beta, "dart_noise": 0.0, "appearances_per_episode": per_episode})
    jobs = [(str(round_dir), seed_base, round_index, i, beta, seed * 1_000_003 + 1_000 * round_index + i, looks,
             per_episode) for i in range(episodes)]
    with worker_pool(workers, _setup_worker, kind, str(checkpoint), train_meta["expert"], str(expert_path), camera,
                     max_steps, jobs=len(jobs)) as pool:
        return list(tqdm(pool.imap(_job, jobs), total=len(jobs), desc=f"[{tag}] round {round_index} (beta {beta:.2f})", disable=None))


def round_statistics(round_index: int, beta: float, results: list[dict]) -> dict:
    events = [r["event"] for r in results]
    steps = sum(r["steps"] for r in results)
    return {"round": round_index, "beta": beta, "episodes": len(results), "tuples_added": int(steps),
            "policy_step_fraction": sum(r["policy_steps"] for r in results) / max(steps, 1),
            "success_rate": events.count("success") / len(events), "collision_rate": events.count("collision") / len(events)}


# ----------------------------------------------------------------------------------------------
# Closed-loop validation: the policy alone (beta = 0) on validation layouts, for choosing recipes.
# ----------------------------------------------------------------------------------------------
VALIDATION_SEED_BASE = LAYOUT_SEED_SPLITS["validation_closed_loop"][0]
DENSITY_BANDS = {"low": (0.05, 0.10), "mid": (0.10, 0.15), "high": (0.15, 0.20 + 1e-9)}  # thirds of DENSITY_RANGE


def validation_episode_options(index: int, scenes=tuple(TRAIN_SCENES)) -> dict:
    """Validation episode `index`: a layout from the validation range (disjoint from every training and
    evaluation layout), the given scenes in turn (the training scenes, or validation appearances of
    the training range: never the held-out ones), goal modes alternating, densities spread."""
    return {"layout_seed": VALIDATION_SEED_BASE + index, "scene": check_training_scene(scenes[index % len(scenes)]),
            "goal_mode": ("static", "circle")[index % 2], "density": spread_density(index)}


def _validation_job(job) -> dict:
    worker = worker_state()
    index, scenes = job
    options = validation_episode_options(index, scenes)
    arrays, result = dagger_rollout(worker["env"], worker["expert"], worker["policy"], options, 0.0, index)
    own = arrays["executed_action"]  # beta = 0: the policy's own actions
    return {**result, "index": index, "density": options["density"],
            "action_error": float(np.mean((own - arrays["action"]) ** 2))}  # against the expert's labels on the way


def validation_batch(envs: list[NavEnv], experts: list, policy, indices: list[int], scenes: tuple) -> list[dict]:
    """_validation_job's episodes `indices` of a torch student at once, episode k in envs[k] (rendering only the
    student's cameras), in lock step: one WindowBatch forward a step for every live episode, the expert labelling
    each visited state. The same results as one at a time, to the float rounding of a batched forward
    (tests/test_student.py)."""
    from common.student import WindowBatch
    batch, options = WindowBatch(policy, len(indices)), [validation_episode_options(i, scenes) for i in indices]
    observations, infos, squared, results = [], [], [[] for _ in indices], [None] * len(indices)
    for env, expert, index, o in zip(envs, experts, indices, options):
        obs, info = env.reset(seed=index, options=o)
        expert.reset(env.layout)
        observations.append(obs)
        infos.append(info)
    live = list(range(len(indices)))
    while live:
        labels = [experts[k].act(observations[k]["state"], infos[k]["pose"], infos[k]["goal"]) for k in live]
        actions = batch.act(live, [observations[k]["rgb"] for k in live], [observations[k]["depth"] for k in live],
                            [observations[k]["goal"] for k in live])  # (N, 3)
        for k, action, label in zip(live, actions, labels):
            squared[k].append((action - label) ** 2)
            observations[k], _, terminated, truncated, infos[k] = envs[k].step(action)
            if terminated or truncated:  # beta = 0: the policy drove every step
                results[k] = {**rollout_result(envs[k], infos[k], infos[k]["step"]), "index": indices[k],
                              "density": options[k]["density"], "action_error": float(np.mean(squared[k]))}
        live = [k for k in live if results[k] is None]
    return results


VALIDATION_BATCH = 16  # a torch student's validation episodes driven together (cut from the job list, not by workers)


def _validation_chunk(chunk) -> list[dict]:
    """Validation episodes [(index, scenes)] in a worker: a torch student's batched (validation_batch, its own
    environments and experts made on first use), any other policy's one at a time."""
    from common.student import WindowPolicy
    worker = worker_state()
    if type(worker["policy"]) is not WindowPolicy:
        return [_validation_job(job) for job in chunk]
    while len(worker.setdefault("batch_envs", [])) < len(chunk):
        worker["batch_envs"].append(NavEnv(obs_mode="images", camera=CameraModel(**worker["camera"]),
                                           max_steps=worker["max_steps"], cameras=worker["policy"].model.cameras()))
        worker.setdefault("batch_experts", []).append(make_expert(*worker["expert_from"]))
    n = len(chunk)
    return validation_batch(worker["batch_envs"][:n], worker["batch_experts"][:n], worker["policy"],
                            [index for index, _ in chunk], chunk[0][1])


def closed_loop_validation(kind: str, checkpoint: Path, episodes: int, train_meta: dict, camera: dict,
                           expert_path: Path, max_steps: int, workers: int, tag: str = "validation",
                           scenes=tuple(TRAIN_SCENES)) -> dict:
    """SR, collision and timeout rates of the policy alone on `episodes` validation layouts, overall,
    by goal mode and by density band, plus the mean action error to the expert along its own path."""
    scenes, jobs = tuple(scenes), [(i, tuple(scenes)) for i in range(episodes)]
    size = VALIDATION_BATCH if kind == "student" else 1  # a student's WindowPolicy batches; the teacher's stream not
    chunks = [jobs[start:start + size] for start in range(0, episodes, size)]
    with worker_pool(workers, _setup_worker, kind, str(checkpoint), train_meta["expert"], str(expert_path), camera,
                     max_steps, jobs=len(chunks)) as pool:
        results = [r for done in tqdm(pool.imap(_validation_chunk, chunks), total=len(chunks),
                                      desc=f"[{tag}] closed loop, {size} a batch", disable=None) for r in done]
    return {"episodes": episodes, "layout_seeds": [VALIDATION_SEED_BASE, VALIDATION_SEED_BASE + episodes],
            "scenes": list(scenes), "outcomes": [r["event"] == "success" for r in results],
            **rates(results),
            "by_goal_mode": {m: rates([r for r in results if r["goal_mode"] == m]) for m in ("static", "circle")},
            "by_density": {b: rates([r for r in results if lo <= r["density"] < hi]) for b, (lo, hi) in DENSITY_BANDS.items()}}


def rates(results: list[dict]) -> dict:
    events = [r["event"] for r in results]
    n = len(events)
    return {"n": n, **({f"{e}_rate": events.count(e) / n for e in ("success", "collision", "timeout")} if n else {}),
            "action_error": float(np.mean([r["action_error"] for r in results])) if n and "action_error" in results[0] else None}
