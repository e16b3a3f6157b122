"""Benchmark closed-loop evaluation: episodes/s of an RGB single-view student driven as evaluate.py
drives it (only camera 0 rendered, the episodes batched: one forward per step for all of them, and no
expert state computed), against the same episodes one at a time with the expert state (before issue 46),
rendering all four cameras too (before rendering per policy), and against bare rendering of camera 0 alone.

    python benchmarks/bench_evaluate.py [--episodes 16] [--repeats 3]

Prints one JSON line. The student is the cpu preset's shape (small CNN, z = 256, T = 5) with random
weights: speed does not depend on the weights, and a fixed step count per episode (--steps, every
episode truncated there) makes the work identical across variants. The bare baseline renders the
same poses with p.getCameraImage for camera 0 only, nothing else, in the same process, interleaved
with the variants so that load on this shared machine hits all alike; figures are medians over
rounds and their ratios. The batched step is also taken apart: the student's batched forward alone (the
same calls on stored frames, no environment) against the bare render, so that 1 + that ratio is the
floor no change to the environment can go below without a cheaper student; and of it the two network passes
alone, on tensors made once (the rest of the forward: preprocessing the frames, keeping the windows); and of the
rest of the step, the episodes' resets (each spread over its episode's steps).
"""
import json
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from collect_expert import Args as CollectArgs, PRESETS as COLLECT_PRESETS  # noqa: E402
from common.cli import OneLineParser, positive  # noqa: E402
from common.env import NavEnv  # noqa: E402
from common.student import StudentPolicy, WindowBatch, WindowPolicy, preprocess_frames  # noqa: E402
from common.world import CameraModel, p  # noqa: E402  (p: pybullet, imported without its banner)
from common.rollouts import StudentDriver, run_episode_batch  # noqa: E402
from evaluate import episode_options  # noqa: E402


def main():
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--episodes", type=positive(int), default=16,
                        help="episodes per round and variant (the batched variant drives them as one batch)")
    parser.add_argument("--steps", type=positive(int), default=100, help="control steps per episode (time limit)")
    parser.add_argument("--repeats", type=positive(int), default=3, help="interleaved timing rounds")
    args = parser.parse_args()
    if min(args.episodes, args.steps, args.repeats) < 1:
        parser.error(f"--episodes, --steps and --repeats must be >= 1, got {args.episodes}, {args.steps}, {args.repeats}")
    torch.set_num_threads(1)  # as in evaluate.py's workers
    cpu = {**CollectArgs().__dict__, **COLLECT_PRESETS["cpu"]}
    camera = CameraModel(width=cpu["image_width"], height=cpu["image_height"])
    torch.manual_seed(0)
    model = StudentPolicy("rgb", "single", "small_cnn", z_dim=256).eval()
    options = [episode_options(0, "lab", i) for i in range(args.episodes)]

    def drive(cameras):
        env = NavEnv(obs_mode="images", camera=camera, max_steps=args.steps, cameras=cameras)
        driver = StudentDriver(WindowPolicy(model, camera.max_depth), cameras)
        poses, t0 = [], time.perf_counter()
        for o in options:
            obs, info = env.reset(seed=0, options=o)
            driver.reset(env.layout)
            while True:
                poses.append(info["pose"])
                obs, _, terminated, truncated, info = env.step(driver.act(obs, info))
                if terminated or truncated:
                    break
        elapsed = time.perf_counter() - t0
        world = env._world
        return elapsed, poses, world

    envs = [NavEnv(obs_mode="images", camera=camera, max_steps=args.steps, cameras=(0,), observe_state=False)
            for _ in options]

    def drive_batched():  # evaluate.py's path: the episodes in lock step, one forward per step for all, no expert state
        driver = StudentDriver(WindowPolicy(model, camera.max_depth), (0,))
        t0 = time.perf_counter()
        results = run_episode_batch(envs, driver, options)
        return time.perf_counter() - t0, sum(r["steps"] for r in results)

    def resets_only():  # the batched path's episode resets alone: one each, as run_episode_batch starts them
        t0 = time.perf_counter()
        for env, o in zip(envs, options):
            env.reset(seed=0, options=o)
        return time.perf_counter() - t0

    rng = np.random.default_rng(0)  # the student's inputs for its forward alone (its speed does not depend on them)
    frames = rng.integers(0, 256, (args.steps, len(options), 4, camera.height, camera.width, 3), dtype=np.uint8)
    goals = rng.uniform(-2, 2, (args.steps, len(options), 2)).astype(np.float32)
    depth = np.zeros((4, camera.height, camera.width), np.float32)

    def forward_only():  # the batched student alone: drive_batched's calls of one episode-length, no environment
        batch, slots = WindowBatch(WindowPolicy(model, camera.max_depth), len(options)), list(range(len(options)))
        t0 = time.perf_counter()
        for step in range(args.steps):
            batch.act(slots, list(frames[step]), [depth] * len(slots), list(goals[step]))
        return time.perf_counter() - t0

    inputs = preprocess_frames(frames[0, :, None, :1], "rgb", camera.max_depth)[:, 0]  # (N, 3, H, W): one step's
    with torch.no_grad():
        width = model.encode_frames(inputs).shape[1]  # V*D
    windows, window_goals = torch.zeros(len(options), model.window, width), torch.zeros(len(options), model.window, 2)

    @torch.no_grad()
    def networks_only():  # the forward's two network passes alone, on tensors made once: no preprocessing or windows
        t0 = time.perf_counter()
        for _ in range(args.steps):
            model.encode_frames(inputs)
            model.head(windows, window_goals)
        return time.perf_counter() - t0

    def bare(poses, world):  # camera 0 only, nothing else
        cam, scene = world.camera, world.scene
        t0 = time.perf_counter()
        for pose in poses:
            p.getCameraImage(cam.width, cam.height, world.view_matrix(pose, 0), world._projection,
                             renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK, shadow=0,
                             lightDirection=scene.light_direction, lightColor=scene.light_color,
                             lightAmbientCoeff=scene.ambient, lightDiffuseCoeff=scene.diffuse,
                             lightSpecularCoeff=scene.specular, physicsClientId=world.client)
        return time.perf_counter() - t0

    drive((0,))  # warm-up
    drive_batched()
    forward_only()
    networks_only()
    front, batched, every, bare_s, forward, networks, resets, steps = [], [], [], [], [], [], [], 0
    for _ in range(args.repeats):
        elapsed, poses, world = drive((0,))
        front.append(elapsed)
        bare_s.append(bare(poses, world))
        elapsed, batched_steps = drive_batched()
        batched.append(elapsed)
        every.append(drive((0, 1, 2, 3))[0])
        forward.append(forward_only())
        networks.append(networks_only())
        resets.append(resets_only())
        steps = len(poses)
    # the same episodes, so the same steps (to a batched forward's rounding, which could end one a step apart)
    front_s, batched_s, every_s, bare_med, forward_s, networks_s, resets_s = (
        float(np.median(v)) for v in (front, batched, every, bare_s, forward, networks, resets))
    bare_step, batched_step = bare_med / steps, batched_s / batched_steps
    forward_step = forward_s / (args.steps * len(options))  # per episode-step
    networks_step = networks_s / (args.steps * len(options))
    print(json.dumps({
        "benchmark": "evaluate", "episodes": args.episodes, "steps_per_round": steps,
        "image": f"{camera.width}x{camera.height}", "student": "rgb single small_cnn z256 T5",
        "episodes_per_s_batched": round(args.episodes / batched_s, 2),
        "episodes_per_s_front_camera_only": round(args.episodes / front_s, 2),
        "episodes_per_s_four_cameras": round(args.episodes / every_s, 2),
        "bare_render_camera0_steps_per_s": round(steps / bare_med, 1),
        "evaluation_steps_per_s": round(steps / front_s, 1),
        "speedup_front_only_vs_four_cameras": round(every_s / front_s, 2),
        "evaluation_vs_bare_render_time": round(front_s / bare_med, 2),
        "batched_steps_per_round": batched_steps,
        "speedup_batched_vs_one_at_a_time": round(front_s / steps / (batched_s / batched_steps), 2),
        "evaluation_batched_vs_bare_render_time": round(batched_step / bare_step, 2),
        # the batched step taken apart: the render (1 by definition), the student's forward alone, the rest
        # (the environment's Python, the resets, the renderer's own conversions): 1 + forward is the floor
        "student_forward_batched_vs_bare_render_time": round(forward_step / bare_step, 2),
        # of it the two network passes alone; the rest of the forward: preprocessing the frames, keeping the windows
        "of_which_networks_alone_vs_bare_render_time": round(networks_step / bare_step, 2),
        "rest_of_batched_step_vs_bare_render_time": round((batched_step - forward_step) / bare_step - 1, 2),
        # of the rest, the episodes' resets, spread over their steps
        "of_which_resets_vs_bare_render_time": round(resets_s / batched_steps / bare_step, 2),
        "rounds": args.repeats}))


if __name__ == "__main__":
    main()
