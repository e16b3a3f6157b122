"""Benchmark collect_expert.py's hot loops: SAC environment steps and gradient updates per second,
and demonstration recording throughput against the bare render rate.

    python benchmarks/bench_collect.py [--hidden 128] [--batch-size 256] [--workers N] [--critics 2]
    python benchmarks/bench_collect.py --record-only [--record-poses 4000] [--appearances-per-episode 2]

Prints one JSON line:
- sac_env_steps_per_s: state-only NavEnv steps with the actor choosing actions (num_envs envs);
- sac_updates_per_s: full SAC updates (common.sac.SACLearner: the critics as one batched
  network, the delayed actor, temperature, target update) at the cpu preset's sizes, against the
  same update with two separate critic networks (CleanRL's form) and the bare arithmetic (one
  forward+backward of the critics and of the actor through them) in the same run: ms per update
  of each, and the batched/separate speed-up;
- record_images_per_s: recorded four-camera images per second through the real worker pool (planner
  expert, cpu preset image size and looks per pose: a pose in K looks is K images, one (state, 4 RGB +
  4 depth, action) tuple and K - 1 paired RGB renders; the test split, one look a pose, in the cpu
  preset's proportion, is counted too), against workers x bare four-camera render rate
  measured in the same run, before and after (the ratio is the figure: what the pipeline keeps of the
  render rate once it steps, plans, converts and writes to disk); record_poses_per_s counts poses.
  --record-only skips the SAC figures.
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
from collect_expert import PRESETS, Args  # noqa: E402
from common.sac import ReplayBuffer, SACLearner, SoftQNetwork, soft_update  # noqa: E402
from common.cli import OneLineParser, positive, user_error  # noqa: E402
from common.dataset import complete_episodes  # noqa: E402
from common.env import STATE_DIM, NavEnv  # noqa: E402
from common.expert import SACActor  # noqa: E402
from common.geometry import make_layout  # noqa: E402
from common.world import NUM_CAMERAS, CameraModel, World, p  # noqa: E402  (p: pybullet, imported without its banner)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def env_rate(actor, seconds: float, num_envs: int = 8) -> tuple[float, ReplayBuffer]:
    """State-only NavEnv steps per second with the actor choosing actions; the buffer they filled."""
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
    return steps / (time.perf_counter() - t0), rb


def timed(step, seconds: float) -> float:
    """Calls of step() per second over `seconds` (after 20 warm-up calls)."""
    for _ in range(20):
        step()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step()
        n += 1
    return n / (time.perf_counter() - t0)


def update_rates(args: Args, rb: ReplayBuffer, seconds: float) -> dict:
    """Updates per second: collect_expert's SACLearner (batched critics), the same update with two
    separate critic networks (CleanRL's form, kept here as the comparison), and the bare arithmetic:
    one forward and backward of the critics on a batch and one of the actor through them."""
    sac = SACLearner(args)
    batched = timed(lambda: sac.update(*rb.sample(args.batch_size)), seconds)

    actor = SACActor(STATE_DIM, 3, args.hidden)
    qf1, qf2, qf1_t, qf2_t = (SoftQNetwork(STATE_DIM, 3, args.hidden) for _ in range(4))
    q_opt = torch.optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=args.q_lr)
    a_opt = torch.optim.Adam(actor.parameters(), lr=args.policy_lr)
    log_alpha = torch.zeros((), requires_grad=True)
    alpha_opt = torch.optim.Adam([log_alpha], lr=args.q_lr)
    counter = [0]

    def separate_update():
        o, a, o2, r, d, _ = rb.sample(args.batch_size)
        counter[0] += 1
        with torch.no_grad():
            a2, logp2, _ = actor.get_action(o2)
            target = r + (1 - d) * args.gamma * (torch.min(qf1_t(o2, a2), qf2_t(o2, a2)) - args.alpha * logp2)
        loss = F.mse_loss(qf1(o, a), target) + F.mse_loss(qf2(o, a), target)
        q_opt.zero_grad()
        loss.backward()
        q_opt.step()
        if counter[0] % args.policy_frequency == 0:
            for _ in range(args.policy_frequency):
                pi, logp, _ = actor.get_action(o)
                a_loss = (args.alpha * logp - torch.min(qf1(o, pi), qf2(o, pi))).mean()
                a_opt.zero_grad()
                a_loss.backward()
                a_opt.step()
                alpha_loss = (-log_alpha.exp() * (logp.detach() - 3.0)).mean()  # the temperature, as SACLearner
                alpha_opt.zero_grad()
                alpha_loss.backward()
                alpha_opt.step()
        soft_update(qf1_t, qf1, args.tau)
        soft_update(qf2_t, qf2, args.tau)
    separate = timed(separate_update, seconds)

    o, a = rb.sample(args.batch_size)[:2]

    def bare():  # the arithmetic of one update with one actor step: no optimizer, no sampling, no targets
        sac.critic.zero_grad(set_to_none=True), sac.actor.zero_grad(set_to_none=True)
        sac.critic(o, a).sum().backward()
        sac.critic(o, sac.actor.get_action(o)[0]).sum().backward()
    floor = timed(bare, seconds)
    return {"sac_updates_per_s": round(batched, 1), "separate_critics_updates_per_s": round(separate, 1),
            "bare_forward_backward_per_s": round(floor, 1), "ms_per_update": round(1000 / batched, 2),
            "ms_per_update_separate_critics": round(1000 / separate, 2), "ms_bare_forward_backward": round(1000 / floor, 2),
            "batched_over_separate_speedup": round(batched / separate, 2)}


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


def record_rate(workers: int, poses: int, width: int, height: int, per_episode: int) -> tuple[float, float]:
    """collect_expert.py --phases record of about `poses` training poses in per_episode looks each and a test split
    in the cpu preset's proportion (a sixth of the training images, one look a pose), through its worker pool,
    process start included -> (poses per s, images per s: the four-camera renders kept), both splits counted."""
    run_dir = tempfile.mkdtemp(prefix="bench_collect_")
    try:
        train_images = poses * per_episode
        test_images = max(round(train_images * Args.test_tuples / Args.train_tuples), 1)
        cmd = [sys.executable, os.path.join(ROOT, "collect_expert.py"), "--run-dir", run_dir, "--expert", "planner",
               "--phases", "record", "--workers", str(workers), "--train-tuples", str(train_images),
               "--test-tuples", str(test_images), "--image-width", str(width), "--image-height", str(height),
               "--appearances-per-episode", str(per_episode)]
        t0 = time.perf_counter()
        done = subprocess.run(cmd, capture_output=True, text=True)
        elapsed = time.perf_counter() - t0
        if done.returncode != 0:  # a bad value reaches collect_expert.py's own check: its one line, exit 2
            last = (done.stderr.strip().splitlines() or ["(no message)"])[-1]
            user_error(f"the recording failed: {last.removeprefix('error: ')}")
        counts = [json.load(open(os.path.join(run_dir, "data", split, "meta.json")))["counts"]
                  for split in ("train", "test")]
        return sum(c["tuples"] for c in counts) / elapsed, sum(c["images"] for c in counts) / elapsed
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)


def main():
    defaults = Args()
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--hidden", type=positive(int), default=defaults.hidden, help="SAC network width")
    parser.add_argument("--batch-size", type=positive(int), default=defaults.batch_size, help="SAC update batch")
    parser.add_argument("--threads", type=positive(int), default=defaults.torch_threads, help="torch threads")
    parser.add_argument("--workers", type=positive(int), default=defaults.workers, help="recording worker processes")
    parser.add_argument("--record-poses", type=positive(int), default=4000,
                        help="training poses the recording benchmark drives (each in --appearances-per-episode looks)")
    parser.add_argument("--appearances-per-episode", type=positive(int),
                        default=PRESETS["cpu"]["appearances_per_episode"],
                        help="looks each recorded pose is rendered in (the cpu preset's default; 1: one image a pose)")
    parser.add_argument("--record-only", action="store_true", help="time only the recording against the bare render")
    parser.add_argument("--seconds", type=positive(float), default=10.0, help="seconds each timed loop runs")
    parser.add_argument("--critics", type=positive(int), default=defaults.critics, help="critic ensemble size")
    parser.add_argument("--critic-layer-norm", action="store_true", help="LayerNorm in the critics")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    sac_args = Args(hidden=args.hidden, batch_size=args.batch_size, critics=args.critics,
                    critic_layer_norm=args.critic_layer_norm)
    sac = {}
    if not args.record_only:
        steps_per_s, rb = env_rate(SACActor(STATE_DIM, 3, args.hidden), args.seconds)
        sac = {"hidden": args.hidden, "batch_size": args.batch_size, "torch_threads": args.threads,
               "critics": args.critics, "critic_layer_norm": args.critic_layer_norm,
               "sac_env_steps_per_s": round(steps_per_s, 1), **update_rates(sac_args, rb, args.seconds)}
    render = bare_render_rate(defaults.image_width, defaults.image_height, args.seconds / 2)
    poses, images = record_rate(args.workers, args.record_poses, defaults.image_width, defaults.image_height,
                                args.appearances_per_episode)
    render_after = bare_render_rate(defaults.image_width, defaults.image_height, args.seconds / 2)  # load drift
    render = (render + render_after) / 2
    print(json.dumps({
        "benchmark": "collect", **sac,
        "view_size": f"{defaults.image_width}x{defaults.image_height}", "workers": args.workers,
        "appearances_per_episode": args.appearances_per_episode,
        "bare_four_camera_renders_per_s": round(render, 1),
        "record_poses_per_s": round(poses, 1), "record_images_per_s": round(images, 1),
        "record_images_over_workers_x_bare_render": round(images / (args.workers * render), 3),
        "record_poses_over_workers_x_bare_render": round(poses / (args.workers * render), 3),
    }))


if __name__ == "__main__":
    main()
