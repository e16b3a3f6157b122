"""Benchmark collect_expert.py's hot loops: SAC environment steps and gradient updates per second,
and demonstration recording throughput against the bare render rate.

    python benchmarks/bench_collect.py [--hidden 128] [--batch-size 256] [--workers 2]

Prints one JSON line:
- sac_env_steps_per_s: state-only NavEnv steps with the actor choosing actions (num_envs envs);
- sac_updates_per_s: full SAC updates (both critics, actor, temperature, target update) at the
  cpu preset's sizes;
- record_tuples_per_s: recorded (state, 4 RGB + 4 depth, action) tuples per second through the
  real worker pool (planner expert, cpu preset image size), against
  workers x bare four-camera render rate measured in the same run (the ratio is the figure: what
  the pipeline keeps of the render rate once it steps, plans, converts and writes to disk).
"""
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from collect_expert import Args, ReplayBuffer, SoftQNetwork, soft_update  # noqa: E402
from common.cli import OneLineParser, positive  # noqa: E402
from common.dataset import complete_episodes  # noqa: E402
from common.env import STATE_DIM, NavEnv  # noqa: E402
from common.expert import SACActor  # noqa: E402
from common.geometry import make_layout  # noqa: E402
from common.world import NUM_CAMERAS, CameraModel, World, p  # noqa: E402  (p: pybullet, imported without its banner)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def sac_rates(hidden: int, batch_size: int, threads: int, seconds: float, num_envs: int = 8):
    torch.set_num_threads(threads)
    actor = SACActor(STATE_DIM, 3, hidden)
    qf1, qf2, qf1_t, qf2_t = (SoftQNetwork(STATE_DIM, 3, hidden) for _ in range(4))
    q_opt = torch.optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=1e-3)
    a_opt = torch.optim.Adam(actor.parameters(), lr=3e-4)
    rb = ReplayBuffer(20_000, STATE_DIM, 3, np.random.default_rng(0))
    envs = [NavEnv() for _ in range(num_envs)]
    obs = np.stack([e.reset(seed=i)[0] for i, e in enumerate(envs)])
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        with torch.no_grad():
            actions = actor.get_action(torch.from_numpy(obs))[0].numpy()
        nxt = np.empty_like(obs)
        for i, env in enumerate(envs):
            o, r, term, trunc, _ = env.step(actions[i])
            nxt[i] = env.reset()[0] if term or trunc else o
        rb.add(obs, nxt, actions, np.zeros(num_envs), np.zeros(num_envs))
        obs = nxt
        steps += num_envs
    env_rate = steps / (time.perf_counter() - t0)
    updates, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        o, a, o2, r, d = rb.sample(batch_size)
        with torch.no_grad():
            a2, logp2, _ = actor.get_action(o2)
            target = r + (1 - d) * 0.98 * (torch.min(qf1_t(o2, a2), qf2_t(o2, a2)) - 0.1 * logp2)
        loss = F.mse_loss(qf1(o, a), target) + F.mse_loss(qf2(o, a), target)
        q_opt.zero_grad()
        loss.backward()
        q_opt.step()
        pi, logp, _ = actor.get_action(o)
        a_loss = (0.1 * logp - torch.min(qf1(o, pi), qf2(o, pi))).mean()
        a_opt.zero_grad()
        a_loss.backward()
        a_opt.step()
        soft_update(qf1_t, qf1, 0.005)
        soft_update(qf2_t, qf2, 0.005)
        updates += 1
    return env_rate, updates / (time.perf_counter() - t0)


def bare_render_rate(width: int, height: int, seconds: float) -> float:
    world = World(CameraModel(width, height))
    layout = make_layout(0, 0.15)
    world.load(layout, "lab")
    view = [world.view_matrix(layout.start, k) for k in range(NUM_CAMERAS)]
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for v in view:
            p.getCameraImage(width, height, v, world._projection, renderer=p.ER_TINY_RENDERER,
                             flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=world.client)
        n += 1
    world.close()
    return n / (time.perf_counter() - t0)


def record_rate(workers: int, tuples: int, width: int, height: int) -> float:
    run_dir = tempfile.mkdtemp(prefix="bench_collect_")
    try:
        cmd = [sys.executable, os.path.join(ROOT, "collect_expert.py"), "--run-dir", run_dir, "--expert", "planner",
               "--phases", "record", "--workers", str(workers), "--train-tuples", str(tuples), "--test-tuples", "1",
               "--image-width", str(width), "--image-height", str(height)]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        elapsed = time.perf_counter() - t0
        recorded = sum(json.load(open(d / "episode.json"))["length"]
                       for d in complete_episodes(os.path.join(run_dir, "data", "train")).values())
        return recorded / elapsed
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)


def main():
    defaults = Args()
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--hidden", type=positive(int), default=defaults.hidden, help="SAC network width")
    parser.add_argument("--batch-size", type=positive(int), default=defaults.batch_size, help="SAC update batch")
    parser.add_argument("--threads", type=positive(int), default=defaults.torch_threads, help="torch threads")
    parser.add_argument("--workers", type=positive(int), default=defaults.workers, help="recording worker processes")
    parser.add_argument("--record-tuples", type=positive(int), default=4000, help="tuples the recording benchmark writes")
    parser.add_argument("--seconds", type=positive(float), default=10.0, help="seconds each timed loop runs")
    args = parser.parse_args()
    env_rate, update_rate = sac_rates(args.hidden, args.batch_size, args.threads, args.seconds)
    render = bare_render_rate(defaults.image_width, defaults.image_height, args.seconds / 2)
    recorded = record_rate(args.workers, args.record_tuples, defaults.image_width, defaults.image_height)
    print(json.dumps({
        "benchmark": "collect", "hidden": args.hidden, "batch_size": args.batch_size, "torch_threads": args.threads,
        "sac_env_steps_per_s": round(env_rate, 1), "sac_updates_per_s": round(update_rate, 1),
        "view_size": f"{defaults.image_width}x{defaults.image_height}", "workers": args.workers,
        "bare_four_camera_renders_per_s": round(render, 1),
        "record_tuples_per_s": round(recorded, 1),
        "record_over_workers_x_bare_render": round(recorded / (args.workers * render), 3),
    }))


if __name__ == "__main__":
    main()
