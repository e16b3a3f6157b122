"""Benchmark a student's closed-loop validation (train_student.py --validation-episodes: what every comparison in
the lab notebook trains with) as common.dagger now drives it, 16 episodes in lock step with one forward a step
and only the student's camera rendered (validation_batch), against the same episodes one at a time as before
(dagger_rollout with beta 0: all four cameras rendered and recorded, one forward an episode step).

    python benchmarks/bench_validation.py [--episodes 16] [--steps 100] [--rounds 3]

Prints one JSON line: control steps/s of each path (medians over interleaved rounds; this machine is shared and
noisy) and the speed-up per step (a random student collides, so the two paths' episodes may end a step apart
at a batched forward's rounding: steps are counted, not assumed). The student is the cpu preset's shape with
random weights (speed does not depend on them), the expert the planner the cpu preset records with, in one
process and one torch thread, as in a validation worker.
"""
import json
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from collect_expert import Args as CollectArgs  # noqa: E402
from common.cli import OneLineParser, positive  # noqa: E402
from common.dagger import dagger_rollout, validation_batch, validation_episode_options  # noqa: E402
from common.env import NavEnv  # noqa: E402
from common.expert import PlannerExpert  # noqa: E402
from common.scenes import TRAIN_SCENES  # noqa: E402
from common.student import StudentPolicy, WindowPolicy  # noqa: E402
from common.world import CameraModel  # noqa: E402
from train_student import PRESETS, Args as StudentArgs  # noqa: E402


def main() -> None:
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--episodes", type=positive(int), default=16, help="validation episodes per round and path")
    parser.add_argument("--steps", type=positive(int), default=100, help="control steps per episode (time limit)")
    parser.add_argument("--rounds", type=positive(int), default=3, help="interleaved timing rounds (median reported)")
    opts = parser.parse_args()
    torch.set_num_threads(1)  # as in a validation worker
    collect, student = CollectArgs(), StudentArgs(**PRESETS["cpu"])
    camera = CameraModel(width=collect.image_width, height=collect.image_height)
    torch.manual_seed(0)
    model = StudentPolicy("rgb", "single", "small_cnn", student.z_dim, student.goal_dim, student.hidden,
                          student.window).eval()
    scenes, indices = tuple(TRAIN_SCENES), list(range(opts.episodes))
    env = NavEnv(obs_mode="images", camera=camera, max_steps=opts.steps)  # the path before: all four cameras
    envs = [NavEnv(obs_mode="images", camera=camera, max_steps=opts.steps, cameras=model.cameras()) for _ in indices]
    experts = [PlannerExpert() for _ in indices]

    def one_at_a_time() -> int:
        return sum(dagger_rollout(env, PlannerExpert(), WindowPolicy(model, camera.max_depth),
                                  validation_episode_options(i, scenes), 0.0, i)[1]["steps"] for i in indices)

    def batched() -> int:
        return sum(r["steps"] for r in validation_batch(envs, experts, WindowPolicy(model, camera.max_depth), indices,
                                                        scenes))

    rates = {"one_at_a_time": [], "batched": []}
    batched()  # warm-up: every environment's first reset
    for _ in range(opts.rounds):
        for label, drive in (("one_at_a_time", one_at_a_time), ("batched", batched)):
            t0 = time.perf_counter()
            steps = drive()
            rates[label].append(steps / (time.perf_counter() - t0))
    median = {k: float(np.median(v)) for k, v in rates.items()}
    print(json.dumps({"benchmark": "validation", "episodes": opts.episodes, "step_limit": opts.steps,
                      "image": f"{camera.width}x{camera.height}", "student": f"rgb single small_cnn z{student.z_dim} "
                      f"T{student.window}", "steps_per_s": {k: round(v, 1) for k, v in median.items()},
                      "speedup_per_step": round(median["batched"] / median["one_at_a_time"], 2),
                      "rounds": opts.rounds}))


if __name__ == "__main__":
    main()
