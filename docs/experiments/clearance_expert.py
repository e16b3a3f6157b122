"""How much room a planner expert can keep beside obstacles (issue 56, the student_gap comparison's `clearance`
point: its expert's check, whose rule docs/experiments/student_gap.md fixes)

    python docs/experiments/clearance_expert.py

The planner with its controller's clearance term at c in {0 (today's planner), 0.10, 0.20} m drives the 96
validation layouts of train_student.py's closed-loop validation (common.dagger.validation_episode_options: the
validation layout range, goal modes alternating, densities spread), state only. Per c: success, collision and
timeout rates, and the smallest gap between the robot's edge and a footprint along each episode (its median and
quartiles over episodes). Writes results/clearance_expert.json (committed) and prints the table and the rule's pick.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
from common.cli import available_cores, user_error  # noqa: E402
from common.dagger import validation_episode_options  # noqa: E402
from common.env import NavEnv  # noqa: E402
from common.expert import PlannerExpert  # noqa: E402
from common.geometry import obstacle_clearance  # noqa: E402
from common.io import atomic_write_json, provenance  # noqa: E402
from common.workers import worker_pool, worker_state  # noqa: E402

CLEARANCES = (0.0, 0.10, 0.20)  # m; 0 is today's planner
SR_TOLERANCE = 2.0  # points of success rate the pick may lose against c = 0
GAP_GAIN = 0.05  # m of median smallest gap the pick must add over c = 0
MAX_STEPS = 300  # the validation's episode limit (train_student.py --dagger-max-steps)


def _setup() -> dict:
    return {"env": NavEnv(obs_mode="state", max_steps=MAX_STEPS)}


def episode(job: tuple[float, int]) -> dict:
    """One validation episode of the planner with clearance c: its event, steps and smallest gap (m) between the
    robot's edge and a footprint over every pose it passed (inf in a layout without obstacles)."""
    clearance, index = job
    env, expert = worker_state()["env"], PlannerExpert(clearance=clearance)
    obs, info = env.reset(seed=index, options=validation_episode_options(index))
    expert.reset(env.layout)
    poses = [info["pose"][:2]]
    while True:
        obs, _, terminated, truncated, info = env.step(expert.act(obs, info["pose"], info["goal"]))
        poses.append(info["pose"][:2])
        if terminated or truncated:
            break
    gap = float(obstacle_clearance(np.array(poses), env.layout).min()) - env.robot_radius
    return {"clearance": clearance, "index": index, "event": info["event"], "steps": info["step"], "smallest_gap": gap}


def summary(results: list[dict]) -> dict:
    events = [r["event"] for r in results]
    gaps = np.array([r["smallest_gap"] for r in results if np.isfinite(r["smallest_gap"])])
    return {"episodes": len(results), **{f"{e}_rate": 100 * events.count(e) / len(events)
                                         for e in ("success", "collision", "timeout")},
            "smallest_gap_m": dict(zip(("q25", "median", "q75"), map(float, np.percentile(gaps, [25, 50, 75])))),
            "mean_steps_success": float(np.mean([r["steps"] for r in results if r["event"] == "success"]))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--episodes", type=int, default=96, help="validation layouts per clearance")
    parser.add_argument("--out", default="results/clearance_expert.json", help="the summary (committed)")
    opts = parser.parse_args()
    if opts.episodes < 1:
        user_error(f"--episodes {opts.episodes}: at least 1")
    jobs = [(c, i) for c in CLEARANCES for i in range(opts.episodes)]
    with worker_pool(available_cores(), _setup, jobs=len(jobs)) as pool:
        results = list(pool.imap(episode, jobs))
    rows = {f"{c:.2f}": summary([r for r in results if r["clearance"] == c]) for c in CLEARANCES}
    base = rows[f"{CLEARANCES[0]:.2f}"]
    qualified = [c for c in CLEARANCES[1:]
                 if rows[f"{c:.2f}"]["success_rate"] >= base["success_rate"] - SR_TOLERANCE
                 and rows[f"{c:.2f}"]["smallest_gap_m"]["median"] >= base["smallest_gap_m"]["median"] + GAP_GAIN]
    pick = max(qualified) if qualified else None
    atomic_write_json(ROOT / opts.out, {"command": "python " + " ".join(sys.argv), "provenance": provenance(),
                                        "rule": {"sr_tolerance_pts": SR_TOLERANCE, "gap_gain_m": GAP_GAIN,
                                                 "pick": pick}, "clearances": rows, "episodes": results})
    print("| c (m) | success % | collision % | timeout % | smallest gap, median [q25, q75] (m) | steps (successes) |")
    print("|-|-|-|-|-|-|")
    for c, r in rows.items():
        g = r["smallest_gap_m"]
        print(f"| {c} | {r['success_rate']:.1f} | {r['collision_rate']:.1f} | {r['timeout_rate']:.1f} | "
              f"{g['median']:.3f} [{g['q25']:.3f}, {g['q75']:.3f}] | {r['mean_steps_success']:.0f} |")
    print(f"\nThe rule: {'c = %.2f m' % pick if pick is not None else 'no c qualifies: the clearance point is not run'}")


if __name__ == "__main__":
    main()
