"""evaluate.py: metrics on hand-made episodes, the Wilson interval, the paired sign test, episode
pairing, the embedding similarity, and a smoke run through the CLI that writes the whole report."""
import csv
import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import torch

from common.env import NavEnv
from common.geometry import GoalMotion, Layout, make_layout
from evaluate import (episode_options, paired_comparison, run_episode, similarity_summary, summarize,
                      wilson_interval)

ROOT = Path(__file__).resolve().parents[1]


def test_wilson_interval_against_known_values():
    lo, hi = wilson_interval(8, 10)  # the textbook example: 0.8 of 10 -> (0.4902, 0.9433)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    lo, hi = wilson_interval(0, 10)  # no successes: the upper end is z^2 / (n + z^2)
    assert lo == 0.0 and hi == pytest.approx(1.959963984540054 ** 2 / (10 + 1.959963984540054 ** 2))
    assert wilson_interval(20, 20)[1] == 1.0


class Scripted:
    """A driver with a fixed action, for episodes whose outcome follows from geometry."""
    obs_mode = "state"

    def __init__(self, action):
        self.action = np.asarray(action, np.float32)

    def reset(self, layout):
        pass

    def act(self, obs, info):
        return self.action


def corridor(goal_xy):
    """One cylinder of radius 0.2 at (1.025, 0), the robot at the origin facing +x."""
    return Layout(seed=0, density=0.0, cylinders=np.array([[1.025, 0.0, 0.2, 0.5]]), boxes=np.zeros((0, 6)),
                  start=np.array([0.0, 0.0, 0.0]), goal=GoalMotion(center=goal_xy))


def test_metrics_on_hand_made_episodes():
    env = NavEnv(obs_mode="state", max_steps=50)
    # Full speed ahead (0.5 m/s = 5 cm per step, 1 cm per substep) into the cylinder: the disc
    # (r = 0.15) touches it at x = 0.675, so the 14th step stops at its substep x = 0.68.
    crash = run_episode(env, Scripted([1, 0, 0]), {"layout": corridor((-1.525, 0.0))})
    assert crash["event"] == "collision" and crash["time_to_goal"] is None
    assert crash["steps"] == 14 and crash["distance_moved"] == pytest.approx(0.68, abs=1e-6)
    # Straight back to a goal 1.525 m behind: within 0.3 m once x <= -1.225, after 25 steps (1.25 m).
    home = run_episode(env, Scripted([-1, 0, 0]), {"layout": corridor((-1.525, 0.0))})
    assert home["event"] == "success" and home["steps"] == 25 and home["time_to_goal"] == pytest.approx(2.5)
    assert home["distance_moved"] == pytest.approx(1.25, abs=1e-6)
    # Turning on the spot never arrives: a timeout after max_steps, no distance.
    spin = run_episode(env, Scripted([0, 0, 1]), {"layout": corridor((-1.525, 0.0))})
    assert spin["event"] == "timeout" and spin["steps"] == 50 and spin["distance_moved"] == pytest.approx(0.0, abs=1e-9)
    s = summarize([crash, home, spin])
    assert s["episodes"] == 3 and s["success_rate"] == pytest.approx(1 / 3)
    assert s["collision_rate"] == pytest.approx(1 / 3) and s["timeout_rate"] == pytest.approx(1 / 3)
    distances = [0.68, 1.25, 0.0]
    assert s["moving_distance_mean"] == pytest.approx(np.mean(distances))
    assert s["moving_distance_std"] == pytest.approx(np.std(distances))
    assert s["time_to_goal_mean"] == pytest.approx(2.5) and s["success_ci95"] == pytest.approx(wilson_interval(1, 3))


def test_paired_sign_test():
    ok, bad = {"event": "success"}, {"event": "collision"}
    c = paired_comparison([ok] * 7 + [bad] * 3, [ok] * 2 + [bad] * 8)
    assert (c["both"], c["only_ours"], c["only_baseline"], c["neither"]) == (2, 5, 0, 3)
    assert c["sign_test_p"] == pytest.approx(2 / 2 ** 5)  # 5 discordant pairs, all one way
    assert paired_comparison([ok, bad], [ok, bad])["sign_test_p"] == 1.0


def test_episodes_are_the_same_layout_in_every_scene():
    for i in range(4):
        a, b = episode_options("lab", i), episode_options("night", i)
        assert {k: v for k, v in a.items() if k != "scene"} == {k: v for k, v in b.items() if k != "scene"}
        la, lb = (make_layout(o["layout_seed"], o["density"], o["goal_mode"]) for o in (a, b))
        np.testing.assert_array_equal(la.start, lb.start)
        np.testing.assert_array_equal(la.cylinders, lb.cylinders)
    assert episode_options("lab", 0)["goal_mode"] == "static" and episode_options("lab", 1)["goal_mode"] == "circle"


def test_similarity_summary_against_a_direct_computation():
    rng = np.random.default_rng(0)
    emb = rng.normal(size=(3, 5, 8))  # (S, P, z)
    s = similarity_summary(emb, ["lab", "office", "night"])
    cos = lambda u, v: float(u @ v / np.linalg.norm(u) / np.linalg.norm(v))  # noqa: E731
    pairs = [(a, b) for a in range(3) for b in range(3) if a != b]
    mu = np.mean([np.mean([cos(emb[a, p], emb[b, p]) for p in range(5)]) for a, b in pairs])
    assert s["mean_across_scenes"] == pytest.approx(mu)
    assert s["mean_train_vs_test"] == pytest.approx(np.mean([cos(emb[a, p], emb[2, p]) for a in (0, 1) for p in range(5)]))
    other = np.mean([cos(emb[a, p], emb[a, q]) for a in range(3) for p in range(5) for q in range(5) if p != q])
    assert s["different_pose_same_scene"] == pytest.approx(other)
    same = similarity_summary(np.repeat(emb[:1], 3, axis=0), ["lab", "office", "night"])  # appearance-invariant
    assert same["mean_across_scenes"] == pytest.approx(1.0)


# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    run = tmp_path_factory.mktemp("evaluate") / "run"
    stages = [("collect_expert.py", ["--expert", "planner", "--phases", "record"]), ("train_teacher.py", []),
              ("train_student.py", ["--dagger-rounds", "0"]),
              ("train_student.py", ["--dagger-rounds", "0", "--kd", "none"])]
    for script, extra in stages:
        out = subprocess.run([sys.executable, str(ROOT / script), "--preset", "smoke", "--run-dir", str(run), *extra],
                             cwd=ROOT, capture_output=True, text=True)
        assert out.returncode == 0, out.stderr[-2000:]
    return run


def evaluate(run, *extra):
    return subprocess.run([sys.executable, str(ROOT / "evaluate.py"), "--preset", "smoke", "--run-dir", str(run), *extra],
                          cwd=ROOT, capture_output=True, text=True)


def test_cli_writes_the_report_with_every_table_and_figure(run_dir):
    out = evaluate(run_dir)
    assert out.returncode == 0, out.stderr[-3000:]
    eval_dir = run_dir / "eval"
    results = json.loads((eval_dir / "results.json").read_text())
    names = {"expert", "teacher", "rgb_single_infonce", "rgb_single_none"}
    assert set(results["policies"]) == names
    assert {r["name"] for r in results["tables"]["table2"]} == names == {r["name"] for r in results["tables"]["table3"]}
    assert results["policies"]["rgb_single_infonce"]["method"] == "ours"
    assert set(results["paired"]) == names - {"rgb_single_infonce"}
    matched = results["paired_with_without_kd"]["rgb_single_infonce vs rgb_single_none"]
    assert set(matched) == {"train", "test"} and matched["train"]["episodes"] == 4 and matched["test"]["episodes"] == 2
    assert set(results["embedding_similarity"]) == names - {"expert"}
    report = (eval_dir / "REPORT.md").read_text()
    for heading in ("## Table II", "## Table III", "## Ours against each baseline", "## With and without distillation",
                    "## By scene",
                    "## Embedding similarity"):
        assert heading in report
    for figure in ("trajectories.png", "embedding_similarity.png", "tsne.png", "attention.png"):
        assert f"]({figure})" in report and (eval_dir / figure).stat().st_size > 1000
    # Pairing: every policy got every (scene, episode), with the same start and goal as reported by
    # the environment, and every scene of an episode index had the same layout.
    with open(eval_dir / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    by_episode = defaultdict(set)
    for r in rows:
        by_episode[r["episode"]].add((r["layout_seed"], r["goal_mode"], r["start_x"], r["start_y"], r["start_yaw"],
                                      r["goal_x"], r["goal_y"]))
    assert all(len(v) == 1 for v in by_episode.values())
    assert len(rows) == len(names) * len(results["scenes"]["all"]) * results["episodes_per_scene"]
    # The state-based expert does not see appearance: its episodes are identical in every scene.
    expert = [(r["episode"], r["event"], r["steps"], r["distance_moved"]) for r in rows if r["policy"] == "expert"]
    assert len(set(expert)) == results["episodes_per_scene"]


def test_bad_inputs_are_named(run_dir, tmp_path):
    out = evaluate(run_dir, "--policies", "nobody")
    assert out.returncode != 0 and "nobody" in out.stderr and "rgb_single_none" in out.stderr
    ckpt = torch.load(run_dir / "rgb_single_none.pt", weights_only=True)
    ckpt["dataset"]["image_width"] = 999
    torch.save(ckpt, run_dir / "wrong_size.pt")
    out = evaluate(run_dir, "--policies", "wrong_size")
    assert out.returncode != 0 and "wrong_size.pt" in out.stderr and "999" in out.stderr
    (run_dir / "wrong_size.pt").write_bytes(b"garbage")
    out = evaluate(run_dir, "--policies", "wrong_size")
    assert out.returncode != 0 and "wrong_size.pt is not a readable torch checkpoint" in out.stderr
    (run_dir / "wrong_size.pt").unlink()
