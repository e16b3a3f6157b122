"""Benchmark the world: four-camera render throughput against bare p.getCameraImage, and the
state-only step rate (which bounds how fast the expert trains).

    python benchmarks/bench_world.py [--size 96x48] [--repeats 7]

Prints one JSON line. The baseline is the same four p.getCameraImage calls (same size, matrices,
flags and light) with nothing else, timed in the same process and interleaved with the world's
render so that load on this shared machine hits both alike; the figure is the median ratio
world / bare (the world's overhead for view matrices, depth linearization and array copies).
"""
import json
import argparse
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from common.cli import OneLineParser, positive  # noqa: E402
from common.env import NavEnv  # noqa: E402
from common.geometry import make_layout  # noqa: E402
from common.world import NUM_CAMERAS, CameraModel, World, p  # noqa: E402  (p: pybullet, imported without its banner)


def image_size(text: str) -> tuple[int, int]:
    """'WIDTHxHEIGHT' -> (width, height), both positive, or argparse's one-line error."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(part.isdigit() and int(part) > 0 for part in parts):
        raise argparse.ArgumentTypeError(f"{text!r} is not WIDTHxHEIGHT with positive integers (e.g. 96x48)")
    return int(parts[0]), int(parts[1])


def main():
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--size", type=image_size, default="96x48", help="WIDTHxHEIGHT per view")
    parser.add_argument("--repeats", type=positive(int), default=7, help="interleaved timing rounds")
    parser.add_argument("--renders", type=positive(int), default=100, help="four-camera renders per round")
    parser.add_argument("--env-seconds", type=positive(float), default=5.0, help="seconds of env.step per variant")
    args = parser.parse_args()
    width, height = args.size
    camera = CameraModel(width=width, height=height)
    layout = make_layout(0, 0.15)
    rng = np.random.default_rng(0)
    poses = [np.array([*rng.uniform(-1.5, 1.5, 2), rng.uniform(-math.pi, math.pi)]) for _ in range(args.renders)]

    world = World(camera)
    world.load(layout, "lab")
    scene = world.scene
    views = [[world.view_matrix(pose, k) for k in range(NUM_CAMERAS)] for pose in poses]
    light = dict(lightDirection=scene.light_direction, lightColor=scene.light_color,
                 lightAmbientCoeff=scene.ambient, lightDiffuseCoeff=scene.diffuse,
                 lightSpecularCoeff=scene.specular)

    def bare_round():
        for pose_views in views:
            for view in pose_views:
                p.getCameraImage(width, height, view, world._projection, renderer=p.ER_TINY_RENDERER,
                                 flags=p.ER_NO_SEGMENTATION_MASK, shadow=0, physicsClientId=world.client, **light)

    def world_round():
        for pose in poses:
            world.render(pose)

    bare_s, world_s = [], []
    world_round()  # warm-up
    for _ in range(args.repeats):
        for fn, out in ((bare_round, bare_s), (world_round, world_s)):
            t0 = time.perf_counter()
            fn()
            out.append((time.perf_counter() - t0) / args.renders)
    world.close()

    env = NavEnv(obs_mode="state")
    env.reset(seed=0)
    steps, episodes, t0 = 0, 0, time.perf_counter()
    while time.perf_counter() - t0 < args.env_seconds:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        steps += 1
        if terminated or truncated:
            env.reset()
            episodes += 1
    env_rate = steps / (time.perf_counter() - t0)

    ratios = [w / b for w, b in zip(world_s, bare_s)]
    print(json.dumps({
        "benchmark": "world", "view_size": f"{width}x{height}", "cameras": NUM_CAMERAS,
        "bare_render_ms_median": round(1e3 * float(np.median(bare_s)), 3),
        "world_render_ms_median": round(1e3 * float(np.median(world_s)), 3),
        "world_over_bare_ratio_median": round(float(np.median(ratios)), 4),
        "world_renders_per_s": round(1.0 / float(np.median(world_s)), 1),
        "state_env_steps_per_s": round(env_rate, 1), "state_env_episodes": episodes,
    }))


if __name__ == "__main__":
    main()
