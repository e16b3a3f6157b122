"""Stage 1: train the state-based SAC expert, evaluate it, and record the demonstration dataset.

    python collect_expert.py --run-dir runs/cpu --preset cpu

Three phases, each with its own progress bar and log prefix (paper III-B, III-F, IV-A):
  [sac]     Soft Actor-Critic on the world's state vector, no rendering       -> expert.pt
  [eval]    the expert (and the grid-planner reference) on held-out layouts   -> expert_eval.json
  [record]  expert rollouts with the four cameras on: the training split in
            the training scenes, the test split in the held-out test scenes   -> data/{train,test}/
Reads:  runs/NAME/expert.pt if it exists (SAC training is then skipped unless --retrain).
Writes: runs/NAME/config_collect_expert.json, expert.pt, expert_learning_curve.csv,
        expert_eval.json, data/{train,test}/ (format: common/dataset.py and the README).
Next:   python train_teacher.py --run-dir runs/NAME
"""
from __future__ import annotations

import csv
import dataclasses
import io
import itertools
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from common.checkpoint import load_checkpoint, save_checkpoint
from common.cli import args_summary, available_cores, check_at_least, check_run_dir, parse_args, user_error, user_errors
from common.dataset import (SCHEMA_VERSION, check_meta_compatible, complete_episodes, depth_to_mm, load_meta,
                            read_episode_info, remove_stale_temporaries, verify_episode, write_episode)
from common.env import CONTROL_HZ, MAX_ANGULAR_SPEED, MAX_LINEAR_SPEED, STATE_DIM, NavEnv
from common.expert import (EXPERT_KINDS, PATH_STATE_DIM, PlannerExpert, SACExpert, detour_ratio, expert_summary,
                           load_expert, make_expert, state_layout_signature)
from common.geometry import DENSITY_RANGE, LAYOUT_SEED_SPLITS, spread_density
from common.io import atomic_write_bytes, atomic_write_json, provenance
from common.sac import ReplayBuffer, SACLearner, TrainingEnv, sample_mixed  # the learner's pieces (benchmarks time them)
from common.scenes import TEST_SCENES, TRAIN_SCENES, appearance_pool, check_training_scene
from common.workers import worker_pool, worker_state
from common.world import CAMERA_YAW_OFFSETS_DEG, NUM_CAMERAS, CameraModel


@dataclass
class Args:
    run_dir: str = "runs/cpu"
    """the run directory every stage reads and writes"""
    preset: str = "cpu"
    seed: int = 1
    """seeds torch, the replay sampling and the noise; layouts come from fixed seed ranges"""
    expert: str = "sac"
    """'sac' (the paper's) or 'planner' (grid search + path following) for evaluation and recording"""
    retrain: bool = False
    """train SAC even if expert.pt exists (the old one is replaced only when training finishes)"""
    phases: tuple[str, ...] = ("sac", "eval", "record")
    """which phases to run"""
    workers: int = 2
    """parallel worker processes for evaluation and recording (the cpu preset: the cores this process may use; the
    recorded data are the same for any count)"""
    torch_threads: int = 2
    """torch intra-op threads for SAC updates (measured here: 2 threads take about 25% less time
    per update than 1 at width 128, batch 256)"""
    # --- SAC (CleanRL's sac_continuous_action, adapted); the defaults are the measured recipe S5 (README: Stage 1):
    # the planner's prefill cloned, then SAC with its demonstrations in every batch and its actions as a BC term,
    # on the state extended by the map's way round the obstacles ---
    total_env_steps: int = 160_000
    """environment transitions to collect"""
    time_budget_minutes: float = 15.0
    """stop SAC training early when this much wall time has passed"""
    num_envs: int = 8
    """environments stepped together; each step adds num_envs transitions"""
    learning_starts: int = 50_000
    """transitions collected by the prefill policy before learning starts (the planner's demonstrations)"""
    prefill: str = "planner"
    """who acts before learning starts: 'planner' (the grid planner, with prefill_noise added:
    seeds the buffer with transitions that reach goals) or 'random' (uniform actions, CleanRL's)"""
    prefill_noise: float = 0.3
    """std of Gaussian noise on the planner's prefill actions, for diverse transitions"""
    buffer_size: int = 300_000
    """replay buffer capacity (transitions)"""
    batch_size: int = 256
    """transitions per SAC update"""
    hidden: int = 128
    """width of the state encoder (two layers, paper III-F) and of the heads"""
    gamma: float = 0.98
    """discount factor"""
    tau: float = 0.005
    """target network soft-update rate"""
    q_lr: float = 3e-4
    """learning rate of the twin Q networks"""
    policy_lr: float = 3e-4
    """learning rate of the actor and the entropy temperature"""
    updates_per_step: float = 1.0
    """gradient updates per collected transition"""
    policy_frequency: int = 2
    """delayed actor updates, as CleanRL (twice every second critic update)"""
    critics: int = 2
    """Q networks in the critic ensemble (batched as one network): 2 is SAC's clipped double Q; more is
    REDQ's rule (the target is the minimum of a random pair, the actor maximizes the ensemble mean)"""
    critic_layer_norm: bool = True
    """LayerNorm after each hidden layer of the critics, before the ReLU (as RLPD's critics)"""
    demo_fraction: float = 0.5
    """fraction of every batch drawn from the prefill planner's transitions, kept in a buffer of their own
    (RLPD's symmetric sampling: 0.5); 0: the prefill transitions are mixed into the one replay buffer"""
    bc_weight: float = 0.4
    """behaviour cloning in the actor's loss: + bc_weight * mean|Q| * MSE(tanh(mean), the planner's clean action)
    on the batch's transitions that carry one (the planner prefill's; every one with --planner-labels). Scaled by
    the critic's magnitude as TD3+BC does, so the weight is unit-free (TD3+BC's alpha = 2.5 is 0.4 here); 0: off"""
    bc_pretrain_steps: int = 5_000
    """actor steps of behaviour cloning alone on the prefill's planner actions when learning starts (0: none)"""
    planner_labels: bool = True
    """also label every online transition with the planner's action at its state (free here: the planner
    already runs for the geodesic reward), so the behaviour-cloning term covers the states the policy
    visits, DAgger's relabelling"""
    path_state: bool = True
    """extend the actor's and critics' state by the map's way round the obstacles (common.expert.path_features: the
    robot-frame direction to the planner's target, the goal when in sight, else the farthest point of its shortest
    path within 0.8 m in sight; and the geodesic's excess over the straight distance): privileged map knowledge, as
    the planner has; the checkpoint records it and SACExpert computes it wherever the expert acts"""
    alpha: float = 0.2
    """initial entropy coefficient"""
    autotune: bool = True
    """automatic entropy tuning towards target entropy -action_dim"""
    max_episode_steps: int = 200
    """time limit of training episodes (truncation, bootstrapped)"""
    curriculum_start_density: float = 0.10
    """training densities are drawn from [0.05, d]; d grows linearly to 0.20 over the curriculum"""
    curriculum_fraction: float = 0.3
    """fraction of training over which the density ceiling grows"""
    moving_goal_fraction: float = 0.5
    """fraction of training episodes with a circling goal"""
    validation_episodes: int = 60
    """held-out layouts (disjoint from the final evaluation) scored during training"""
    validation_interval: int = 20_000
    """environment steps between validations; the best-scoring actor is kept"""
    # --- reward: the paper's terms plus the shaping the task needs ---
    distance_reward_scale: float = 0.01
    """alpha in the paper's -alpha*|d| (small: see README, crashing must never pay)"""
    collision_penalty: float = 10.0
    """the paper's -10 for an obstacle or boundary hit (the episode ends)"""
    progress_reward: float = 10.0
    """per metre of goal distance closed this step (potential-based shaping, Phi = -distance)"""
    progress_distance: str = "geodesic"
    """'geodesic' (around obstacles on the inflated grid, as Habitat's PointNav reward; no local
    minima behind obstacles; Euclidean where the grid has no answer) or 'euclidean'"""
    heading_reward: float = 0.1
    """scale of -(1 - cos(goal bearing)) / 2: face the goal, the student sees only camera 0"""
    proximity_penalty: float = 0.1
    """scale of -max(0, 1 - clearance / proximity_margin): a dense warning before contact"""
    proximity_margin: float = 0.3
    """m between the robot's edge and the nearest obstacle or wall below which the penalty applies"""
    success_bonus: float = 10.0
    """on reaching the goal (the episode ends)"""
    # --- evaluation ---
    eval_episodes: int = 200
    """held-out layouts, half static and half circling goals, densities spread over [0.05, 0.20]"""
    eval_max_steps: int = 300
    """time limit in evaluation and recording (30 s at 10 Hz)"""
    eval_planner: bool = True
    """also evaluate the planner reference, to show what the task allows"""
    # --- recording ---
    image_width: int = 64
    """pixels per view; 64 x 32 keeps the cpu pipeline within minutes (the paper: 360 x 180)"""
    image_height: int = 32
    """pixel rows per view (the paper: 180)"""
    train_tuples: int = 24_000
    """at least this many (state, images, action) tuples in the training split"""
    test_tuples: int = 4_000
    """at least this many in the test split (held-out scenes and layouts)"""
    train_appearances: str = "named"
    """the training split's appearance pool: 'named' (the four training scenes), 'named:N' (the first N),
    'named+proc:N' (them and procedural proc-0 ... proc-<N-1>), or a comma-separated list of scenes"""
    appearances_per_episode: int = 1
    """K: each training episode is rendered under K distinct appearances of the pool at the same poses,
    with the same labels (depth stored once); --train-tuples counts images, so K > 1 records 1/K as many
    poses and layouts (README: Stage 1)"""
    dart_noise: float = 0.2
    """std of Gaussian noise added to executed actions in the training split (DART); labels stay clean"""
    verify: bool = False
    """check every recorded episode (files readable, lengths, checksums) and exit: 0 if all are whole, 2
    naming the damaged ones (a re-run with the same flags records those again)"""
    shard: str = "0/1"
    """'i/N': record only episodes i, i+N, i+2N, ... (and 1/N of the tuples), for N parallel jobs"""


PRESETS = {
    "smoke": dict(total_env_steps=1_200, num_envs=2, learning_starts=400, buffer_size=5_000, batch_size=32,
                  hidden=32, validation_episodes=2, validation_interval=600, eval_episodes=4,
                  eval_max_steps=40, max_episode_steps=40, image_width=32, image_height=16,
                  train_tuples=60, test_tuples=30, workers=2, eval_planner=True, bc_pretrain_steps=50),
    # 64 training looks (the 4 named and 60 procedural), each pose in 2 of them: the recording chosen on validation
    # looks (docs/experiments/default_choice.md, phase 1: ours 67.7% there against 41.7% at the 4 named looks with
    # one look per pose, the default before); workers: every core the process may use
    "cpu": dict(train_appearances="named+proc:60", appearances_per_episode=2, workers=available_cores()),
    "paper": dict(total_env_steps=5_000_000, hidden=256, time_budget_minutes=600.0, num_envs=16, buffer_size=1_000_000,
                  updates_per_step=1.0, eval_episodes=400, image_width=360, image_height=180,
                  train_tuples=50_000, test_tuples=10_000, workers=os.cpu_count() or 2, torch_threads=4),
}


# ----------------------------------------------------------------------------------------------
# Episodes: evaluation and recording share one rollout
# ----------------------------------------------------------------------------------------------
def eval_episode_options(i: int, n: int, seed_base: int) -> dict:
    """Episode i of n held-out evaluation episodes: alternate goal modes, densities spread evenly."""
    density = DENSITY_RANGE[0] + (DENSITY_RANGE[1] - DENSITY_RANGE[0]) * ((i // 2) + 0.5) / math.ceil(n / 2)
    return {"layout_seed": seed_base + i, "goal_mode": ("static", "circle")[i % 2], "density": density}


def record_episode_options(split: str, index: int, pool: tuple[str, ...] = tuple(TRAIN_SCENES)) -> dict:
    """Which layout, scene and goal a recorded episode uses: a pure function of (split, index, pool)."""
    # The train split is rendered only in appearances a training stage may use (its pool); the test
    # split (AE on held-out scenes, never trained on) in the named held-out scenes.
    # Goal modes alternate every 4 episodes whatever the pool, so that the trajectories (and depth)
    # of episode i are the same for every pool: pools differ in their images only.
    scenes = tuple(check_training_scene(s) for s in pool) if split == "train" else tuple(TEST_SCENES)
    every = 4 if split == "train" else len(scenes)
    return {"layout_seed": LAYOUT_SEED_SPLITS[f"data_{split}"][0] + index,
            "scene": scenes[index % len(scenes)], "goal_mode": ("static", "circle")[(index // every) % 2],
            "density": spread_density(index)}


def rollout(env: NavEnv, expert, options: dict, noise_std: float = 0.0, noise_seed: int = 0, record=False):
    """Run one episode with the expert; returns (result dict, recorded arrays or None)."""
    rng = np.random.default_rng(noise_seed)
    obs, info = env.reset(seed=noise_seed, options=options)
    expert.reset(env.layout)
    frames = {k: [] for k in ("pose", "goal_local", "goal_world", "state", "action", "executed_action",
                              "rgb", "depth_mm", "step", "success", "collision")} if record else None
    while True:
        state = obs["state"] if isinstance(obs, dict) else obs
        action = expert.act(state, info["pose"], info["goal"])
        executed = np.clip(action + noise_std * rng.standard_normal(3), -1, 1) if noise_std > 0 else action
        if record:
            frames["pose"].append(info["pose"]), frames["goal_local"].append(info["goal_local"])
            frames["goal_world"].append(info["goal"]), frames["state"].append(state)
            frames["action"].append(action), frames["executed_action"].append(executed)
            frames["rgb"].append(obs["rgb"]), frames["depth_mm"].append(depth_to_mm(obs["depth"]))
            frames["step"].append(info["step"])
        obs, _, terminated, truncated, info = env.step(executed)
        if record:
            frames["success"].append(info["event"] == "success")
            frames["collision"].append(info["event"] == "collision")
        if terminated or truncated:
            break
    result = {"event": info["event"], "collision": info["collision"], "steps": info["step"],
              "time_to_goal": info["step"] / CONTROL_HZ if info["event"] == "success" else None,
              "distance_moved": info["distance_moved"], "goal_mode": env.layout.goal.mode,
              "density": env.layout.density, "layout_seed": env.layout.seed, "scene": env.scene}
    return result, ({k: np.array(v) for k, v in frames.items()} if record else None)


def _setup_worker(expert_kind: str, expert_path: str, env_kwargs: dict) -> dict:
    """A rollout worker's expert and environment (common/workers.py)."""
    env_kwargs = dict(env_kwargs)
    camera = env_kwargs.pop("camera", None)  # passed as a dict: plain data crosses the process boundary
    return {"expert": make_expert(expert_kind, expert_path),
            "env": NavEnv(camera=CameraModel(**camera) if camera else None, **env_kwargs)}


def _eval_job(job):
    worker = worker_state()
    options, noise_seed = job
    result = rollout(worker["env"], worker["expert"], options, noise_seed=noise_seed)[0]
    return {**result, "detour": detour_ratio(worker["env"].layout, worker.setdefault("planner", PlannerExpert()))}


def _record_job(job):
    worker = worker_state()
    split_dir, split, index, noise_std, noise_seed, pool, per_episode = job
    env = worker["env"]
    result, arrays = rollout(env, worker["expert"], record_episode_options(split, index, pool),
                             noise_std, noise_seed, record=True)
    scenes = env.record_appearances(arrays, pool, index, per_episode)  # the test split: its one scene
    info = {"index": index, "split": split, "length": result["steps"], "noise_std": noise_std,
            "noise_seed": noise_seed, **result, "scenes": scenes}
    write_episode(split_dir, index, arrays, info)
    return index, result["steps"]


def evaluate_expert(kind: str, expert_path, args: Args, n: int, seed_base: int, progress=True) -> list[dict]:
    jobs = [(eval_episode_options(i, n, seed_base), args.seed * 100_003 + i) for i in range(n)]
    env_kwargs = dict(obs_mode="state", max_steps=args.eval_max_steps)
    with worker_pool(args.workers, _setup_worker, kind, str(expert_path), env_kwargs, jobs=n) as pool:
        return list(tqdm(pool.imap(_eval_job, jobs), total=n, desc=f"[eval] {kind}", disable=None if progress else True))


# ----------------------------------------------------------------------------------------------
def train_sac(args: Args, run_dir: Path) -> None:
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    torch.set_num_threads(args.torch_threads)
    global_step = 0
    envs = [TrainingEnv(args, rng, lambda: global_step / args.total_env_steps) for _ in range(args.num_envs)]
    state_dim = STATE_DIM + (PATH_STATE_DIM if args.path_state else 0)
    sac = SACLearner(args, state_dim)
    actor = sac.actor
    rb = ReplayBuffer(args.buffer_size, state_dim, 3, rng)
    demos = ReplayBuffer(max(args.learning_starts, 1), state_dim, 3, rng) if args.demo_fraction > 0 else None
    val_env = NavEnv(obs_mode="state", max_steps=args.eval_max_steps)

    def save(best, status):
        ckpt = {"actor": best[1], "model_args": {"state_dim": state_dim, "action_dim": 3, "hidden": args.hidden},
                "state_layout": state_layout_signature(args.path_state), "args": dataclasses.asdict(args),
                "action_limits": {"max_linear_speed": MAX_LINEAR_SPEED, "max_angular_speed": MAX_ANGULAR_SPEED,
                                  "control_hz": CONTROL_HZ}, "status": status,
                "env_steps": global_step, "updates": sac.updates, "train_minutes": (time.time() - started) / 60,
                "selected": best[2], "learning_curve": curve}
        save_checkpoint(run_dir / ("expert.pt" if status == "finished" else "expert_training.pt"), ckpt)

    def validate_actor():
        """Score the actor on the validation layouts (a row of the learning curve); keep it if it is the best."""
        nonlocal best
        results = [rollout(val_env, SACExpert(actor, args.path_state), eval_episode_options(i, args.validation_episodes, val_seed_base))[0]
                   for i in range(args.validation_episodes)]
        val = expert_summary(results)
        recent = outcomes[-200:]
        row = {"minutes": round((time.time() - started) / 60, 2), "env_steps": global_step, "updates": sac.updates,
               "train_success_recent": round(recent.count("success") / max(len(recent), 1), 3),
               "val_success_static": val["goal_static"]["success_rate"],
               "val_success_circle": val["goal_circle"]["success_rate"],
               "val_collision": val["all"]["collision_rate"], "alpha": round(sac.alpha, 4)}
        curve.append(row)
        bar.write(f"[sac] {row}")
        score = val["all"]["success_rate"]
        if score >= best[0]:
            best = (score, {k: v.clone() for k, v in actor.state_dict().items()}, row)
            save(best, "training")  # atomically, so an interrupted run keeps its best actor

    started = time.time()
    obs = np.stack([env.reset()[0] for env in envs])
    outcomes, curve, best = [], [], (-1.0, None)
    update_credit, cloned = 0.0, False
    val_seed_base = LAYOUT_SEED_SPLITS["expert_eval"][0] + 50_000  # disjoint from the final evaluation
    bar = tqdm(total=args.total_env_steps, desc="[sac] env steps", disable=None)
    while global_step < args.total_env_steps:
        minutes = (time.time() - started) / 60
        if minutes > args.time_budget_minutes:
            print(f"[sac] time budget of {args.time_budget_minutes} min reached at {global_step} steps")
            break
        # ALGO LOGIC: put action logic here
        prefilling = global_step < args.learning_starts
        labels = None  # the planner's clean actions at obs, where this step records them
        if prefilling and args.prefill == "planner":
            labels = np.stack([env.planner_action() for env in envs])
            actions = np.clip(labels + args.prefill_noise * rng.standard_normal(labels.shape), -1, 1).astype(np.float32)
        elif prefilling:
            actions = rng.uniform(-1, 1, (args.num_envs, 3)).astype(np.float32)
        else:
            if args.planner_labels:
                labels = np.stack([env.planner_action() for env in envs])
            with torch.no_grad():
                actions = actor.get_action(torch.from_numpy(obs))[0].numpy()
        next_obs, real_next_obs = np.empty_like(obs), np.empty_like(obs)
        rewards, dones = np.zeros(args.num_envs), np.zeros(args.num_envs)
        for i, env in enumerate(envs):
            o, rewards[i], terminated, truncated, info = env.step(actions[i])
            dones[i], real_next_obs[i], next_obs[i] = terminated, o, o
            if terminated or truncated:  # auto-reset; the buffer keeps the true final observation
                outcomes.append(info["event"])
                next_obs[i] = env.reset()[0]
        (demos if prefilling and demos is not None else rb).add(obs, real_next_obs, actions, rewards, dones, labels)
        obs = next_obs
        global_step += args.num_envs
        bar.update(args.num_envs)

        # ALGO LOGIC: training.
        validate = global_step % args.validation_interval < args.num_envs and global_step >= args.learning_starts
        if global_step >= args.learning_starts and args.bc_pretrain_steps and not cloned:
            # Once, on the prefill's planner actions, then validated before any SAC update (the curve's first
            # row is the cloned actor: what SAC's fine-tuning starts from)
            cloned, validate, prefill_buffer = True, True, demos if demos is not None else rb
            loss = sac.pretrain_actor(lambda: prefill_buffer.sample(args.batch_size), args.bc_pretrain_steps)
            bar.write(f"[sac] behaviour cloning: {args.bc_pretrain_steps} actor steps on the prefill, MSE {loss:.4f}")
        elif global_step >= args.learning_starts:
            update_credit += args.updates_per_step * args.num_envs
            while update_credit >= 1:
                update_credit -= 1
                sac.update(*sample_mixed(rb, demos, args.batch_size, args.demo_fraction))

        if validate:
            validate_actor()
    if global_step >= args.learning_starts and (not curve or curve[-1]["env_steps"] != global_step):
        validate_actor()  # the actor at the end of the budget is a candidate too
    bar.close()
    if best[1] is None:  # never validated (a tiny run): keep the last actor
        best = (None, actor.state_dict(), "last")
    save(best, "finished")
    if curve:
        text = io.StringIO()
        writer = csv.DictWriter(text, fieldnames=list(curve[0]))
        writer.writeheader()
        writer.writerows(curve)
        atomic_write_bytes(run_dir / "expert_learning_curve.csv", text.getvalue().encode())
    (run_dir / "expert_training.pt").unlink(missing_ok=True)
    print(f"[sac] wrote {run_dir / 'expert.pt'} after {global_step} env steps, {sac.updates} updates, "
          f"{(time.time() - started) / 60:.1f} min; selected {best[2]}")


# ----------------------------------------------------------------------------------------------
def dataset_meta(args: Args, split: str, expert_kind: str) -> dict:
    camera = CameraModel(args.image_width, args.image_height)
    return {"schema_version": SCHEMA_VERSION, "split": split,
            "image_width": args.image_width, "image_height": args.image_height, "num_cameras": NUM_CAMERAS,
            "camera": {"hfov_deg": camera.hfov_deg, "mount_height_m": camera.mount_height, "near_m": camera.near,
                       "max_depth_m": camera.max_depth, "yaw_offsets_deg": list(CAMERA_YAW_OFFSETS_DEG)},
            "depth_units": "depth_mm.npy: uint16 millimetres along the optical axis, clipped to max_depth_m",
            "action": {"normalized": True, "order": ["vx", "vy", "omega"], "max_linear_speed_mps": MAX_LINEAR_SPEED,
                       "max_angular_speed_radps": MAX_ANGULAR_SPEED, "control_hz": CONTROL_HZ},
            "state_layout": state_layout_signature(), "expert": expert_kind,
            "scenes": appearance_pool(args.train_appearances) if split == "train" else list(TEST_SCENES),
            "appearances_per_episode": args.appearances_per_episode if split == "train" else 1,
            "layout_seed_base": LAYOUT_SEED_SPLITS[f"data_{split}"][0],
            "dart_noise": args.dart_noise if split == "train" else 0.0}


def check_existing_datasets(args: Args, run_dir: Path) -> None:
    """A dataset already in the run directory must be one this run would write (image size, pool, K, ...):
    else one line naming both values, before anything is written or removed."""
    for split in ("train", "test"):
        meta_path = run_dir / "data" / split / "meta.json"
        if meta_path.is_file():
            with user_errors():  # unreadable, another schema, or another image size, pool or K
                check_meta_compatible(load_meta(meta_path.parent), dataset_meta(args, split, args.expert), meta_path)


def record(args: Args, run_dir: Path, expert_path: Path) -> None:
    shard_index, shard_count = (int(v) for v in args.shard.split("/"))  # checked by check_args
    env_kwargs = dict(obs_mode="images", max_steps=args.eval_max_steps,
                      camera={"width": args.image_width, "height": args.image_height})
    for split, target in (("train", args.train_tuples), ("test", args.test_tuples)):
        split_dir = run_dir / "data" / split
        meta = dataset_meta(args, split, args.expert)  # an existing one is compatible: check_existing_datasets
        meta_path = split_dir / "meta.json"
        split_dir.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(split_dir, shard_index, shard_count)  # this shard's only: others may be writing
        damaged = []
        existing = complete_episodes(split_dir, damaged)
        for i, folder in list(existing.items()):  # resume: every kept episode of this shard is checked whole
            if i % shard_count == shard_index and verify_episode(folder, meta) is not None:
                damaged.append(folder)
                del existing[i]
        for folder in damaged:  # unreadable, truncated or not matching its checksums: recorded again
            if int(folder.name.split("_")[1]) % shard_count == shard_index:
                print(f"[record] {folder} is damaged ({verify_episode(folder, meta)}): recording it again")
                shutil.rmtree(folder)
        per_episode = meta["appearances_per_episode"]  # the budget counts images: 1/K as many poses
        atomic_write_json(meta_path, {**meta, "counts": _counts(split_dir, per_episode)})
        shard_target = math.ceil(target / per_episode / shard_count)
        noise = args.dart_noise if split == "train" else 0.0
        indices = itertools.count(shard_index, shard_count)
        jobs = ((str(split_dir), split, i, noise, args.seed * 1_000_003 + i, tuple(meta["scenes"]), per_episode)
                for i in indices if i not in existing)
        have, done_indices = 0, []
        bar = tqdm(total=shard_target, desc=f"[record] {split} tuples", disable=None)
        # Walk the shard's episodes in index order: existing ones count, missing ones are recorded
        # (imap returns them in the order of `jobs`, which is the missing ones in index order).
        with worker_pool(args.workers, _setup_worker, args.expert, str(expert_path), env_kwargs) as pool:
            results = pool.imap(_record_job, jobs)
            for i in itertools.count(shard_index, shard_count):
                if have >= shard_target:
                    break
                if i in existing:
                    length = read_episode_info(existing[i])["length"]
                else:
                    index, length = next(results)
                    assert index == i, (index, i)
                have += length
                done_indices.append(i)
                bar.update(length)
            pool.terminate()
        bar.close()
        # Episodes that finished after the target was reached are not part of this dataset: remove
        # them so that the dataset is the same whether or not a run was interrupted.
        last = done_indices[-1] if done_indices else -1
        for i, folder in complete_episodes(split_dir).items():
            if i % shard_count == shard_index and i > last:
                shutil.rmtree(folder)
        remove_stale_temporaries(split_dir, shard_index, shard_count)
        atomic_write_json(meta_path, {**meta, "counts": _counts(split_dir, per_episode)})
        print(f"[record] {split}: {have} poses x {per_episode} appearance(s) in {len(done_indices)} episodes "
              f"(shard {args.shard}) -> {split_dir}")


def _counts(split_dir, per_episode: int) -> dict:
    """Episodes, tuples (poses) and images (poses x appearances: what --train-tuples counts)."""
    episodes = complete_episodes(split_dir)
    tuples = sum(read_episode_info(d)["length"] for d in episodes.values())
    return {"episodes": len(episodes), "tuples": tuples, "images": tuples * per_episode}


def check_args(args: Args) -> None:
    """User errors before anything is written: one line naming the value and what is allowed, exit 2."""
    for flag, value, allowed in (("--expert", args.expert, EXPERT_KINDS), ("--prefill", args.prefill, ("planner", "random"))):
        if value not in allowed:
            user_error(f"{flag} {value!r} is not one of {allowed}")
    unknown = [p for p in args.phases if p not in ("sac", "eval", "record")]
    if unknown or not args.phases:
        user_error(f"--phases {' '.join(args.phases)!r}: each must be one of ('sac', 'eval', 'record')")
    if args.critics < 2:
        user_error(f"--critics {args.critics}: at least 2 (the target is a minimum over two)")
    if not 0.0 <= args.demo_fraction < 1.0:
        user_error(f"--demo-fraction {args.demo_fraction}: must be in [0, 1) (a batch keeps online transitions)")
    if args.bc_weight < 0 or args.bc_pretrain_steps < 0:
        user_error(f"--bc-weight {args.bc_weight} / --bc-pretrain-steps {args.bc_pretrain_steps}: must be >= 0")
    if args.bc_pretrain_steps > 0 and (args.prefill != "planner" or args.learning_starts < 1):
        user_error(f"--bc-pretrain-steps {args.bc_pretrain_steps} clones the planner prefill: it needs --prefill planner "
                   f"(not {args.prefill!r}) and --learning-starts >= 1 (not {args.learning_starts}); or --bc-pretrain-steps 0")
    if args.bc_weight > 0 and args.prefill != "planner" and not args.planner_labels:
        user_error(f"--bc-weight {args.bc_weight} needs the planner's actions: --prefill planner (not {args.prefill!r}) "
                   f"or --planner-labels; or --bc-weight 0")
    parts = args.shard.split("/")
    if len(parts) != 2 or not all(p.isdigit() for p in parts) or not int(parts[0]) < int(parts[1]):
        user_error(f"--shard {args.shard!r} must be 'i/N' with integers 0 <= i < N")
    check_at_least([(flag, value, 1) for flag, value in (
        ("--image-width", args.image_width), ("--image-height", args.image_height), ("--train-tuples", args.train_tuples),
        ("--test-tuples", args.test_tuples), ("--workers", args.workers))])
    try:
        pool = appearance_pool(args.train_appearances)
    except ValueError as exc:
        user_error(f"--train-appearances: {exc}")
    if not 1 <= args.appearances_per_episode <= len(pool):
        user_error(f"--appearances-per-episode {args.appearances_per_episode}: must be in [1, {len(pool)}], the size of "
                   f"the pool --train-appearances {args.train_appearances!r} ({len(pool)} appearances)")


if __name__ == "__main__":
    args = parse_args(Args, PRESETS, description=__doc__.split("\n")[0])
    check_args(args)
    run_dir = Path(args.run_dir)
    check_run_dir(run_dir)
    if args.verify:  # read-only: nothing is written
        problems = []
        for split in ("train", "test"):
            split_dir = run_dir / "data" / split
            try:
                meta = load_meta(split_dir)
            except (FileNotFoundError, ValueError) as exc:
                user_error(str(exc))
            damaged = []
            found = complete_episodes(split_dir, damaged)
            problems += [verify_episode(f, meta) for f in damaged + list(found.values())]
            print(f"[verify] {split}: {len(found) + len(damaged)} episodes checked")
        problems = [p for p in problems if p is not None]
        for problem in problems:
            print(f"[verify] damaged: {problem}", file=sys.stderr)
        if problems:
            user_error(f"{len(problems)} damaged episode(s) in {run_dir / 'data'} (listed above); re-run "
                       f"collect_expert.py with the same flags to record them again")
        raise SystemExit(0)
    if "record" in args.phases:
        check_existing_datasets(args, run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config_collect_expert.json").unlink(missing_ok=True)  # describes finished outputs only: rewritten on success
    print(args_summary(args, PRESETS, "collect_expert"))
    expert_path = run_dir / "expert.pt"
    if "sac" in args.phases and args.expert == "sac":
        if expert_path.is_file() and not args.retrain:
            load_expert(expert_path)  # fails loudly on a checkpoint from another state layout
            print(f"[sac] {expert_path} exists: skipping training (--retrain to train again)")
        else:
            train_sac(args, run_dir)
    if "eval" in args.phases:
        n, base = args.eval_episodes, LAYOUT_SEED_SPLITS["expert_eval"][0]
        report = {"expert": args.expert, "episodes": n, "layout_seeds": [base, base + n],
                  "max_steps": args.eval_max_steps}
        kinds = [args.expert] + (["planner"] if args.eval_planner and args.expert != "planner" else [])
        for kind in kinds:
            report[kind] = expert_summary(evaluate_expert(kind, expert_path, args, n, base))
            s = report[kind]
            print(f"[eval] {kind}: success static {s['goal_static']['success_rate']:.3f}, "
                  f"circle {s['goal_circle']['success_rate']:.3f}, collision {s['all']['collision_rate']:.3f}")
        if expert_path.is_file() and args.expert == "sac":
            ckpt = load_checkpoint(expert_path, "expert", "collect_expert.py")
            report["sac_training"] = {k: ckpt[k] for k in ("env_steps", "updates", "train_minutes", "selected")}
        atomic_write_json(run_dir / "expert_eval.json", {**report, "provenance": provenance()})
    if "record" in args.phases:
        record(args, run_dir, expert_path)
    atomic_write_json(run_dir / "config_collect_expert.json", dataclasses.asdict(args))  # last: the run succeeded
