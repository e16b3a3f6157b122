"""Benchmark our SAC expert against a peer: Stable-Baselines3's SAC with its default settings, on the
same NavEnv, the same shaped reward and curriculum (common.sac.TrainingEnv), the same wall-clock
budget, each keeping the actor that scored best on the same 60 validation layouts, then both
evaluated on the same 200 held-out layouts (collect_expert.py's evaluation). SB3 sees the state of
collect_expert.py's defaults (with path_features where --path-state is the default).

    pip install -r benchmarks/requirements-peer.txt     # SB3: a benchmark dependency only
    python benchmarks/bench_sac_peer.py [--minutes 15] [--ours "--demo-fraction 0.5 ..."]

Ours runs as `collect_expert.py --expert sac --phases sac eval` in a temporary run directory with
the given flags; SB3 in this process (one environment, its defaults: 256x256 networks, gamma 0.99,
one update per step from step 100), validated every --validation-steps environment steps inside
its budget, as ours is. Prints one JSON line: for each, the held-out success (static, circling),
collision rate, env steps, updates, and the learning curve (validation success against minutes);
and ours minus SB3 in held-out success points.
"""
import csv
import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from collect_expert import Args, eval_episode_options, rollout  # noqa: E402
from common.expert import expert_summary  # noqa: E402
from common.sac import TrainingEnv  # noqa: E402
from common.cli import OneLineParser, positive  # noqa: E402
from common.env import NavEnv  # noqa: E402
from common.expert import PlannerExpert, path_features  # noqa: E402
from common.geometry import LAYOUT_SEED_SPLITS  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VALIDATION_BASE = LAYOUT_SEED_SPLITS["expert_eval"][0] + 50_000  # collect_expert.py's validation layouts
HELD_OUT_BASE = LAYOUT_SEED_SPLITS["expert_eval"][0]


class ModelExpert:
    """An SB3 model as collect_expert's rollout drives an expert: deterministic actions, on the state
    extended by path_features where the model was trained with path_state (as SACExpert does)."""

    def __init__(self, model, path_state: bool = False):
        self.model = model
        self.planner = PlannerExpert() if path_state else None

    def reset(self, layout):
        if self.planner is not None:
            self.planner.reset(layout)

    def act(self, state, pose=None, goal_xy=None):
        if self.planner is not None:
            state = np.concatenate([state, path_features(self.planner, pose, goal_xy)])
        return self.model.predict(state, deterministic=True)[0]


def success(env, expert, n: int, base: int, seed: int = 0) -> dict:
    """collect_expert.py's evaluation in this process: episode i on eval_episode_options(i, n, base)."""
    return expert_summary([rollout(env, expert, eval_episode_options(i, n, base), noise_seed=seed * 100_003 + i)[0]
                      for i in range(n)])


def run_sb3(args: Args, minutes: float, validation_episodes: int, validation_steps: int, seed: int) -> dict:
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback
    torch.set_num_threads(args.torch_threads)
    rng = np.random.default_rng(seed)
    steps = [0]
    env = TrainingEnv(args, rng, lambda: steps[0] / args.total_env_steps)
    model = SAC("MlpPolicy", env, seed=seed, verbose=0)
    eval_env = NavEnv(obs_mode="state", max_steps=args.eval_max_steps)
    started, curve, best = time.time(), [], [-1.0, None]

    class Budget(BaseCallback):
        def _on_step(self) -> bool:
            steps[0] = self.num_timesteps
            if self.num_timesteps % validation_steps == 0:
                v = success(eval_env, ModelExpert(model, args.path_state), validation_episodes, VALIDATION_BASE)
                row = {"minutes": round((time.time() - started) / 60, 2), "env_steps": self.num_timesteps,
                       "updates": int(model._n_updates), "val_success_static": v["goal_static"]["success_rate"],
                       "val_success_circle": v["goal_circle"]["success_rate"]}
                curve.append(row)
                print(f"[sb3] {row}", file=sys.stderr, flush=True)
                if v["all"]["success_rate"] >= best[0]:
                    best[:] = [v["all"]["success_rate"], {k: t.clone() for k, t in model.policy.state_dict().items()}]
            return time.time() - started < 60 * minutes

    model.learn(total_timesteps=10 ** 9, callback=Budget())
    trained_s = time.time() - started
    if best[1] is not None:
        model.policy.load_state_dict(best[1])
    held_out = success(eval_env, ModelExpert(model, args.path_state), args.eval_episodes, HELD_OUT_BASE, args.seed)
    return {"held_out": held_out, "env_steps": steps[0], "updates": int(model._n_updates),
            "train_minutes": round(trained_s / 60, 2), "curve": curve}


def run_ours(flags: list[str], minutes: float, seed: int) -> dict:
    run_dir = tempfile.mkdtemp(prefix="bench_sac_peer_")
    try:
        t0 = time.time()
        subprocess.run([sys.executable, os.path.join(ROOT, "collect_expert.py"), "--run-dir", run_dir, "--expert", "sac",
                        "--phases", "sac", "eval", "--no-eval-planner", "--seed", str(seed),
                        "--time-budget-minutes", str(minutes), *flags], check=True, cwd=ROOT,
                       stdout=sys.stderr)  # its progress to stderr: stdout is the one JSON line
        report = json.load(open(os.path.join(run_dir, "expert_eval.json")))
        training = report["sac_training"]
        return {"held_out": report["sac"], "env_steps": training["env_steps"], "updates": training["updates"],
                "train_minutes": round(training["train_minutes"], 2), "selected": training["selected"],
                "wall_minutes_with_evaluation": round((time.time() - t0) / 60, 2), "flags": flags,
                "curve": _curve(os.path.join(run_dir, "expert_learning_curve.csv"))}
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)


def _curve(path: str) -> list[dict]:
    if not os.path.isfile(path):
        return []
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def headline(r: dict) -> dict:
    h = r["held_out"]
    return {"static": h["goal_static"]["success_rate"], "circle": h["goal_circle"]["success_rate"],
            "all": h["all"]["success_rate"], "collision": h["all"]["collision_rate"],
            "by_density": {k: v["success_rate"] for k, v in h.items() if k.startswith("density_")}}


def main():
    defaults = Args()
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--minutes", type=positive(float), default=15.0, help="each learner's wall-clock training budget")
    parser.add_argument("--ours", default="", help="extra collect_expert.py flags for ours, one quoted string")
    parser.add_argument("--seed", type=positive(int), default=1, help="both learners' seed")
    parser.add_argument("--validation-episodes", type=positive(int), default=defaults.validation_episodes,
                        help="validation layouts (the same for both)")
    parser.add_argument("--validation-steps", type=positive(int), default=10_000,
                        help="SB3's environment steps between validations (ours: its --validation-interval)")
    parser.add_argument("--skip", default="", choices=["", "ours", "sb3"], help="run only the other learner")
    args = parser.parse_args()
    flags = shlex.split(args.ours)
    if args.skip != "sb3":
        try:
            import stable_baselines3  # noqa: F401
        except ImportError:
            parser.error("stable_baselines3 is not installed: pip install -r benchmarks/requirements-peer.txt")
    out = {"benchmark": "sac_peer", "minutes": args.minutes, "seed": args.seed}
    if args.skip != "ours":
        ours = run_ours(flags, args.minutes, args.seed)
        out["ours"] = {**headline(ours), **{k: v for k, v in ours.items() if k != "held_out"}}
    if args.skip != "sb3":
        sb3 = run_sb3(Args(seed=args.seed), args.minutes, args.validation_episodes, args.validation_steps, args.seed)
        out["sb3"] = {**headline(sb3), **{k: v for k, v in sb3.items() if k != "held_out"}}
    if "ours" in out and "sb3" in out:
        out["ours_minus_sb3_pts"] = round(100 * (out["ours"]["all"] - out["sb3"]["all"]), 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
