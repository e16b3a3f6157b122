"""evaluate.py: metrics on hand-made episodes, the Wilson interval, the paired sign test, episode
pairing, the embedding similarity, and a smoke run through the CLI that writes the whole report."""
import csv
import json
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from common.env import NavEnv
from common.geometry import GoalMotion, Layout, make_layout
from common.embeddings import cross_appearance_retrieval, similarity_summary
from common.geometry import LAYOUT_SEED_SPLITS
from common.scenes import (APPEARANCE_SEED_RANGES, HELD_OUT_LOOK_START, TRAIN_SCENES, appearance_pool, appearance_seed,
                           check_training_scene, held_out_appearances, held_out_looks, validation_appearances)
from common.stats import spearman, wilson_interval
from common.episode_store import episode_fingerprint, load_episodes, save_episodes
from common.rollouts import run_episode
from evaluate import (SHARED_LAYOUT_BASE, episode_options, evaluation_keys, paired_comparison, shared_layout_options,
                      summarize)
from stages import run_stage, stage_ok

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


def test_batched_episodes_are_the_episodes_driven_one_at_a_time():
    """run_episode_batch (one forward per step for every live episode) against run_episode with the same
    student on the same layouts and looks: the same event and length, the paths equal to 1e-6 m (the only
    difference is the float rounding of a batched forward). And the chunks follow the job list alone."""
    from common.rollouts import StudentDriver, episode_chunks, run_episode_batch
    from common.student import StudentPolicy, WindowPolicy
    from common.world import CameraModel
    torch.manual_seed(0)
    model = StudentPolicy("rgb", "single", z_dim=32, goal_dim=8, hidden=16, window=3).eval()
    camera = CameraModel(width=32, height=16)
    options = [episode_options(0, "lab", i) for i in range(3)] + [episode_options(1, "night", 0)]
    envs = [NavEnv(obs_mode="images", camera=camera, max_steps=40, cameras=(0,)) for _ in options]
    alone = [run_episode(envs[0], StudentDriver(WindowPolicy(model, camera.max_depth), (0,)), o) for o in options]
    together = run_episode_batch(envs, StudentDriver(WindowPolicy(model, camera.max_depth), (0,)), options)
    assert len({r["steps"] for r in alone}) > 1  # episodes of different lengths share the batch
    for a, b in zip(alone, together):
        assert (a["event"], a["steps"], a["collision"]) == (b["event"], b["steps"], b["collision"])
        np.testing.assert_allclose(b["path"], a["path"], atol=1e-6, rtol=0)
        np.testing.assert_array_equal(b["start"], a["start"])
        assert len(b["policy_ms"]) == b["steps"]
    without_state = [NavEnv(obs_mode="images", camera=camera, max_steps=40, cameras=(0,), observe_state=False)
                     for _ in options]  # as evaluate.py's workers make them: the student never reads the state
    for a, b in zip(together, run_episode_batch(without_state, StudentDriver(WindowPolicy(model, camera.max_depth), (0,)),
                                                options)):
        assert (a["event"], a["steps"]) == (b["event"], b["steps"])
        np.testing.assert_array_equal(a["path"], b["path"])
    obs, _ = without_state[0].reset(seed=0, options=options[0])
    assert not obs["state"].any() and obs["rgb"][0].any()
    jobs = [("a", 0), ("a", 1), ("a", 2), ("b", 0), ("a", 3)]
    assert episode_chunks(jobs, 2) == [[("a", 0), ("a", 1)], [("a", 2)], [("b", 0)], [("a", 3)]]


def test_the_episode_store_gives_back_what_was_driven(tmp_path):
    """Real episodes (a crash, an arrival, a timeout) through save_episodes and load_episodes: every field
    as run_episode returned it; another fingerprint, or a damaged file, gives nothing back."""
    env = NavEnv(obs_mode="state", max_steps=50)
    driven = {(0, "lab", i): run_episode(env, Scripted(a), {"layout": corridor((-1.525, 0.0))})
              for i, a in enumerate([[1, 0, 0], [-1, 0, 0], [0, 0, 1]])}
    path = tmp_path / "episodes" / "policy.npz"
    path.parent.mkdir()
    save_episodes(path, "f" * 64, driven)
    back = load_episodes(path, "f" * 64)
    assert list(back) == list(driven)
    for key, r in driven.items():
        for field in ("event", "collision", "steps", "time_to_goal", "distance_moved"):
            assert back[key][field] == r[field], (key, field)
        for field in ("policy_ms", "path", "pose", "goal", "action", "start", "goal_start"):
            np.testing.assert_array_equal(np.asarray(back[key][field]), np.asarray(r[field]))
        assert r["pose"].shape == (r["steps"] + 1, 3) and r["action"].shape == (r["steps"], 3)
    assert summarize(list(back.values())) == summarize(list(driven.values()))
    assert load_episodes(path, "e" * 64) == {} and load_episodes(tmp_path / "none.npz", "f" * 64) == {}
    path.write_bytes(path.read_bytes()[:100])
    assert load_episodes(path, "f" * 64) == {}


def test_the_episode_fingerprint_changes_with_the_checkpoint_and_the_settings(tmp_path):
    checkpoint = tmp_path / "student.pt"
    checkpoint.write_bytes(b"weights")
    setup = {"camera": {"width": 64}, "max_steps": 300}
    first = episode_fingerprint("student", checkpoint, setup)
    assert episode_fingerprint("student", checkpoint, dict(setup)) == first
    assert episode_fingerprint("student", checkpoint, {**setup, "max_steps": 299}) != first
    assert episode_fingerprint("other", checkpoint, setup) != first
    checkpoint.write_bytes(b"weightz")
    assert episode_fingerprint("student", checkpoint, setup) != first


def test_paired_sign_test():
    ok, bad = {"event": "success"}, {"event": "collision"}
    c = paired_comparison([ok] * 7 + [bad] * 3, [ok] * 2 + [bad] * 8)
    assert (c["both"], c["only_ours"], c["only_baseline"], c["neither"]) == (2, 5, 0, 3)
    assert c["sign_test_p"] == pytest.approx(2 / 2 ** 5)  # 5 discordant pairs, all one way
    assert paired_comparison([ok, bad], [ok, bad])["sign_test_p"] == 1.0


def test_every_scene_has_layouts_of_its_own():
    seen = {}
    for k, scene in enumerate(["lab", "office", "night", "proc-500000"]):
        for i in range(6):
            o = episode_options(k, scene, i)
            assert o == episode_options(k, scene, i) and o["scene"] == scene  # a pure function: every policy, every seed
            assert o["layout_seed"] not in seen, (o, seen.get(o["layout_seed"]))
            seen[o["layout_seed"]] = o
            assert o["goal_mode"] == ("static", "circle")[i % 2]
    layouts = [make_layout(o["layout_seed"], o["density"], o["goal_mode"]) for o in list(seen.values())[:8]]
    assert len({tuple(l.start.round(6)) for l in layouts}) == len(layouts)  # different starts: different places
    shared = [shared_layout_options(i)["layout_seed"] for i in range(4)]
    assert not set(shared) & set(seen)  # the embedding analyses' shared layouts are not closed-loop ones
    with pytest.raises(ValueError, match="episode index"):
        episode_options(0, "lab", 1000)


def test_the_training_group_follows_the_data_pool_on_the_same_layouts():
    held_out = held_out_looks(3)
    named = evaluation_keys(list(TRAIN_SCENES), held_out, 2, 5)
    # The named pool is the original protocol: block k is training scene k.
    assert named["train"] == [(k, s, i) for k, s in enumerate(TRAIN_SCENES) for i in range(5)]
    layouts = lambda keys: [episode_options(*k)["layout_seed"] for k in keys]
    for pool in (["lab"], appearance_pool("named+proc:12"), appearance_pool("named+proc:60")):
        keys = evaluation_keys(pool, held_out, 2, 5)
        assert keys["test"] == named["test"] and keys["named"] == named["named"]  # held-out episodes: pool-free
        assert layouts(keys["train"]) == layouts(named["train"])  # nor the training group's layouts
        shown = [s for _, s, _ in keys["train"]]
        assert set(shown) <= set(pool) and len(set(shown)) == min(len(pool), len(shown))  # cycles through the pool
    assert len(set(layouts(named["train"] + named["test"] + named["named"]))) == 4 * 5 + 3 * 2 + 2 * 5  # one each


def test_held_out_looks_are_disjoint_from_training_and_validation_and_the_same_for_everyone():
    # At the cpu preset's sizes: 60 looks x 4 layouts, 30 per training and named scene, six looks of one's own.
    looks = held_out_looks(60)
    own = held_out_appearances(0, (500_000, 500_001, 500_002, 500_003, 500_004, 500_005))
    keys = evaluation_keys(appearance_pool("named+proc:60"), looks, 4, 30, own)
    assert [s for _, s, _ in keys["test"]] == [s for s in looks for _ in range(4)]  # look by look, 4 layouts each
    low, high = APPEARANCE_SEED_RANGES["eval"]
    training_looks = set(appearance_pool("named+proc:400000"))  # every look any pool may hold
    for look in looks:
        assert low <= appearance_seed(look) < high and look not in training_looks
        with pytest.raises(ValueError, match="held out"):
            check_training_scene(look)  # no training stage may render it
    assert not set(looks) & set(validation_appearances(400)) and not set(looks) & set(own)
    assert not set(looks) & set(held_out_appearances(6))  # none of the looks every earlier comparison saw
    # A layout per episode across every group, none shared with the embedding analyses or any training range.
    seeds = [episode_options(*k)["layout_seed"] for g in keys for k in keys[g]]
    assert len(set(seeds)) == len(seeds) == 4 * 30 + 60 * 4 + 2 * 30 + 6 * 30
    eval_lo, eval_hi = LAYOUT_SEED_SPLITS["eval_closed_loop"]
    assert all(eval_lo <= x < SHARED_LAYOUT_BASE for x in seeds)
    # The named test scenes keep the episodes of every earlier protocol (blocks 4 and 5).
    assert [episode_options(*k)["layout_seed"] for k in keys["named"][:2]] == [eval_lo + 4000, eval_lo + 4001]
    # The looks' layouts lie where no earlier evaluation drew (blocks 0-19 hold every earlier episode).
    assert min(episode_options(*k)["layout_seed"] for k in keys["test"]) >= eval_lo + 20_000
    # Two static and two circling goals in every look.
    modes = [episode_options(*k)["goal_mode"] for k in keys["test"]]
    assert all(sorted(modes[4 * j:4 * j + 4]) == ["circle", "circle", "static", "static"] for j in range(60))


def test_cross_appearance_retrieval_against_a_direct_computation():
    rng = np.random.default_rng(1)
    base = rng.normal(size=(10, 6))  # (P, D): ten poses
    trajectory, step = np.repeat([0, 1], 5), np.tile(np.arange(5), 2)
    invariant = np.stack([base, base + 1e-3 * rng.normal(size=base.shape)])  # (S=2, P, D)
    r = cross_appearance_retrieval(invariant, trajectory, step, ["lab", "night"], tolerance=0)
    assert r["top1"] == 1.0 and r["top1_train_vs_held_out"] == 1.0 and r["chance"] == pytest.approx(0.1)
    shuffled = np.stack([base, base[::-1]])  # the held-out scene's features belong to other poses
    r = cross_appearance_retrieval(shuffled, trajectory, step, ["lab", "night"], tolerance=0)
    direct = np.mean([(np.argmax([np.dot(u, v) / np.linalg.norm(u) / np.linalg.norm(v) for v in shuffled[b]]) == p)
                      for a, b in ((0, 1), (1, 0)) for p, u in enumerate(shuffled[a])])
    assert r["top1"] == pytest.approx(direct)
    assert cross_appearance_retrieval(np.zeros((2, 10, 0)), trajectory, step, ["lab", "night"]) is None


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
def run_dir(recorded_run):
    run = recorded_run  # conftest's shared planner recording, copied
    stages = [("train_teacher.py", ["--validation-episodes", "2"]),
              ("train_student.py", ["--dagger-rounds", "0"]),
              ("train_student.py", ["--dagger-rounds", "0", "--kd", "none"]),
              ("train_student.py", ["--dagger-rounds", "0", "--kd", "none", "--encoder", "none", "--name", "blind"])]
    for script, extra in stages:
        stage_ok(script, "--run-dir", run, *extra)
    return run


def evaluate(run, *extra):
    return run_stage("evaluate.py", "--run-dir", run, *extra)


def read_episodes(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def recomputed_effect(rows_per_seed, ours, base, scenes):
    """The effect in points from episodes.csv rows, written out independently of evaluate.py."""
    diffs = []
    for rows in rows_per_seed:
        won = {(r["policy"], r["scene"], r["episode"]): r["event"] == "success" for r in rows}
        diffs += [won[(ours, s, e)] - won[(base, s, e)] for (p, s, e) in won if p == ours and s in scenes]
    return 100 * np.mean(diffs), len(diffs)


@pytest.fixture(scope="module")
def evaluated(run_dir):
    out = evaluate(run_dir)
    assert out.returncode == 0, out.stderr[-3000:]
    return run_dir / "eval", json.loads((run_dir / "eval" / "results.json").read_text())


@pytest.mark.slow
def test_cli_writes_the_report_with_every_table_and_figure(evaluated):
    eval_dir, results = evaluated
    names = {"expert", "teacher", "rgb_single_infonce", "rgb_single_none", "blind"}
    assert set(results["policies"]) == names
    assert {r["name"] for r in results["tables"]["table2"]} == names == {r["name"] for r in results["tables"]["table3"]}
    assert results["policies"]["rgb_single_infonce"]["method"] == "ours"
    assert results["policies"]["blind"]["method"] == "blind (goal history only)"
    assert set(results["paired"]) == names - {"rgb_single_infonce"}
    matched = results["paired_with_without_kd"]["rgb_single_infonce vs rgb_single_none"]
    per_scene = results["episodes_per_scene"]
    looks = results["looks"]
    assert matched["train"]["episodes"] == 4 * per_scene and matched["test"]["episodes"] == looks["count"] * looks["layouts_per_look"]
    assert set(results["embedding_similarity"]) == names - {"expert"}
    assert results["retrieval"]["blind"] is None and results["retrieval"]["teacher"]["top1"] == 1.0  # depth: invariant
    assert results["provenance"]["commit"] and isinstance(results["provenance"]["uncommitted_changes"], bool)
    # The held-out verdict: the smoke preset's 2 looks from the sample's start; the named test scenes apart.
    assert results["scenes"]["test"] == [f"proc-{HELD_OUT_LOOK_START + j}" for j in range(2)] == held_out_looks(2)
    assert results["scenes"]["named"] == ["night", "desert"] and "extra" not in results["scenes"]
    report = (eval_dir / "REPORT.md").read_text()
    for heading in ("## The distillation effect", "## Table II", "## Table III", "## Ours against each policy",
                    "## Each distilled RGB student", "## By appearance", "## By goal motion",
                    "## Embeddings across appearances", "## Student embedding z2", "## The teacher on validation layouts",
                    "## What each embedding knows", "## What varies by look", results["provenance"]["commit"]):
        assert heading in report
    probed = {f"{n} z2" for n in names - {"expert", "teacher"}} | {"teacher z1", "goal only"}
    assert set(results["probe"]) == probed and all(len(p["r2"]) == 7 for p in results["probe"].values())
    for figure in ("trajectories.png", "embedding_similarity.png", "tsne.png", "attention.png", "distillation_effect.png",
                   "effect_by_look.png"):
        assert f"]({figure})" in report and (eval_dir / figure).stat().st_size > 1000


@pytest.mark.slow
def test_layouts_are_distinct_across_scenes_and_identical_across_policies(evaluated):
    eval_dir, results = evaluated
    rows = read_episodes(eval_dir / "episodes.csv")
    looks = results["looks"]
    per_policy = (len(results["scenes"]["train"]) + len(results["scenes"]["named"])) * results["episodes_per_scene"] + \
        looks["count"] * looks["layouts_per_look"]
    assert len(rows) == len(results["policies"]) * per_policy
    by_episode = defaultdict(set)
    for r in rows:  # every policy got the same layout, start and goal as the environment reported them
        by_episode[(r["scene"], r["episode"])].add((r["layout_seed"], r["goal_mode"], r["start_x"], r["start_y"],
                                                    r["start_yaw"], r["goal_x"], r["goal_y"]))
    assert all(len(v) == 1 for v in by_episode.values())
    layouts = [next(iter(v))[0] for v in by_episode.values()]
    assert len(set(layouts)) == len(layouts)  # N episodes are N layouts


@pytest.mark.slow
def test_distillation_effect_matches_episodes_csv(evaluated):
    eval_dir, results = evaluated
    effect = results["distillation_effect"]
    assert (effect["ours"], effect["baseline"]) == ("rgb_single_infonce", "rgb_single_none")
    rows = read_episodes(eval_dir / "episodes.csv")
    groups = [(effect["held_out"], results["scenes"]["test"]), (effect["training_scenes"], results["scenes"]["train"])] + \
        [(e, [s]) for s, e in effect["named_test_scenes"].items()]
    assert set(effect["named_test_scenes"]) == {"night", "desert"}  # results.json sorts keys
    for e, scenes in groups:
        for field in ("effect_pts", "ci95", "p_value", "episodes", "layouts", "seeds", "min_detectable_effect_pts"):
            assert field in e
        value, n = recomputed_effect([rows], "rgb_single_infonce", "rgb_single_none", scenes)
        assert e["effect_pts"] == pytest.approx(value) and e["episodes"] == e["layouts"] == n and e["seeds"] == 1
        assert e["ci95"][0] <= e["effect_pts"] <= e["ci95"][1] and 0 < e["p_value"] <= 1
    held_out = effect["held_out"]
    assert (held_out["unit"], held_out["looks"], held_out["layouts_per_look"]) == ("look", 2, 2)
    for r, scene in zip(held_out["per_look"], results["scenes"]["test"]):  # each look's numbers from the csv
        assert r["scene"] == scene
        assert r["effect_pts"] == pytest.approx(recomputed_effect([rows], "rgb_single_infonce", "rgb_single_none", [scene])[0])
        won = [x["event"] == "success" for x in rows if x["policy"] == "rgb_single_infonce" and x["scene"] == scene]
        assert r["sr_ours"] == pytest.approx(100 * np.mean(won))
    # What varies by look: the teacher's per-look SR from the csv, and each correlation Spearman's on them.
    by_look = results["by_look"]
    teacher = results["policies"]["teacher"]["method"]
    sr = [100 * np.mean([x["event"] == "success" for x in rows if x["policy"] == "teacher" and x["scene"] == s])
          for s in by_look["looks"]]
    assert by_look["sr_per_look"][teacher] == pytest.approx(sr)
    brightness = [by_look["properties"][s]["floor_brightness"] for s in by_look["looks"]]
    assert by_look["correlations"]["floor_brightness"]["SR teacher (depth: a control)"] == spearman(brightness, sr)
    assert set(by_look["correlations"]["light_on_floor"]) == {"SR ours", "SR RGB single, imitation only", "effect",
                                                              "SR teacher (depth: a control)"}
    assert [w["sr"] for w in by_look["hardest"][teacher]] == sorted(sr)[:5]


@pytest.mark.slow
def test_alignment_groups_hold_as_many_episodes_in_every_split(evaluated):
    _, results = evaluated
    for student, splits in results["alignment_with_teacher"].items():
        assert set(splits) == {"train", "new_layouts_training_appearances", "held_out_appearances"}
        assert len({(a["episodes_per_group"], a["groups"]) for a in splits.values()}) == 1, student


@pytest.mark.slow
def test_pooling_over_seed_directories(run_dir, evaluated, tmp_path):
    eval_dir, results = evaluated
    rows = read_episodes(eval_dir / "episodes.csv")
    other = [dict(r, event="success") if r["policy"] == "rgb_single_infonce" else r for r in rows]  # a second seed
    seed_dir = tmp_path / "seed_2"
    (seed_dir / "eval").mkdir(parents=True)
    with open(seed_dir / "eval" / "episodes.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(other)
    out = evaluate(run_dir, "--pool-seed-dirs", str(seed_dir), "--similarity-trajectories", "0", "--alignment-groups", "0",
                   "--attention-samples", "0")
    assert out.returncode == 0, out.stderr[-3000:]
    pooled = json.loads((run_dir / "eval" / "results.json").read_text())["distillation_effect"]
    for e, scenes in ((pooled["held_out"], results["scenes"]["test"]), (pooled["training_scenes"], results["scenes"]["train"]),
                      (pooled["named_test_scenes"]["desert"], ["desert"])):
        value, n = recomputed_effect([rows, other], "rgb_single_infonce", "rgb_single_none", scenes)
        assert e["effect_pts"] == pytest.approx(value) and e["seeds"] == 2
        assert e["episodes"] == n == 2 * e["layouts"]
    # A seed directory without one of the pair is refused in one line, exit 2.
    with open(seed_dir / "eval" / "episodes.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows([r for r in rows if r["policy"] != "rgb_single_none"])
    out = evaluate(run_dir, "--pool-seed-dirs", str(seed_dir), "--similarity-trajectories", "0")
    assert out.returncode == 2 and "'rgb_single_none' missing" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.slow
def test_a_second_run_reads_every_episode_from_the_store(run_dir, evaluated):
    """The fixture's run drove every episode and stored them; run again with the same checkpoints, settings and
    code, evaluate.py drives none, rewrites no stored file, and every closed-loop number equals the fresh run's."""
    eval_dir, fresh = evaluated
    stored = {f: f.stat().st_mtime_ns for f in (eval_dir / "episodes").glob("*.npz")}
    out = evaluate(run_dir, "--similarity-trajectories", "0", "--alignment-groups", "0", "--attention-samples", "0",
                   "--probe-tuples", "0")
    assert out.returncode == 0, out.stderr[-3000:]
    assert "[eval] 0 episodes in" in out.stdout
    assert stored and {f: f.stat().st_mtime_ns for f in stored} == stored  # nothing driven: no file rewritten
    again = json.loads((eval_dir / "results.json").read_text())
    assert set(again["policies"]) == set(fresh["policies"])
    for name, p in fresh["policies"].items():
        assert again["policies"][name]["closed_loop"] == p["closed_loop"], name
    assert again["distillation_effect"] == fresh["distillation_effect"]


@pytest.mark.slow
def test_videos_are_the_scored_episodes(run_dir, evaluated):
    """--videos, --paired-videos and --videos-failures after the fixture's run: each video's episodes are driven
    again in the chunks they were scored in, and are the stored ones (same event, steps and path); the MP4 has
    one frame per control step of its longest episode plus the first; REPORT.md links every video."""
    eval_dir, fresh = evaluated
    out = evaluate(run_dir, "--videos", "1", "--video-policies", "teacher", "expert", "--video-groups", "test",
                   "--paired-videos", "2", "--videos-failures", "1", "--similarity-trajectories", "0",
                   "--alignment-groups", "0", "--attention-samples", "0", "--probe-tuples", "0")
    assert out.returncode == 0, out.stderr[-3000:]
    assert "[eval] 0 episodes in" in out.stdout  # the scores are the stored episodes
    results = json.loads((eval_dir / "results.json").read_text())
    videos = results["videos"]
    rows = {(r["policy"], r["scene"], int(r["episode"])): r for r in read_episodes(eval_dir / "episodes.csv")}
    look = results["scenes"]["test"][0]
    ours_failed = [(r["scene"], int(r["episode"])) for k, r in rows.items()
                   if k[0] == "rgb_single_infonce" and r["scene"] in results["scenes"]["test"] and r["event"] != "success"]
    assert [(v["kind"], v["scene"], v["layout"]) for v in videos] == \
        [("single", look, 0), ("single", look, 0), ("paired", look, 0), ("paired", look, 1)] + \
        [("failure", s, i) for s, i in sorted(ours_failed, key=lambda k: (results["scenes"]["test"].index(k[0]), k[1]))[:1]]
    report = (eval_dir / "REPORT.md").read_text()
    for v in videos:
        assert v["same_as_scored"], v
        assert all(rows[(n, v["scene"], v["layout"])]["event"] == e for n, e in v["events"].items())
        steps = max(int(rows[(n, v["scene"], v["layout"])]["steps"]) for n in v["events"])
        capture = cv2.VideoCapture(str(eval_dir / v["file"]))
        count = 0
        while capture.read()[0]:
            count += 1
        capture.release()
        assert count == v["frames"] == steps + 1, v
        assert v["file"] in report
    assert set(videos[2]["events"]) == {"rgb_single_infonce", "rgb_single_none"}
    assert set(results["collisions"]) == set(fresh["policies"])
    for name, groups in results["collisions"].items():
        collided = sum(r["event"] == "collision" for k, r in rows.items() if k[0] == name and r["scene"] in
                       results["scenes"]["test"])
        assert groups["test_scenes"]["collisions"] == collided, name


@pytest.mark.slow
def test_bad_inputs_are_named(run_dir, tmp_path):
    out = evaluate(run_dir, "--policies", "nobody")
    assert out.returncode != 0 and "nobody" in out.stderr and "rgb_single_none" in out.stderr
    for flags, needle in ((["--test-appearance-seeds", "17"], "17 lies in the reserved training range"),
                          (["--test-appearance-seeds", "600001"], "none of the verdict's sample"),
                          (["--held-out-looks", "1"], "--held-out-looks 1"),
                          (["--layouts-per-look", "0"], "--layouts-per-look 0"),
                          (["--episodes-per-scene", "1"], "--episodes-per-scene 1")):
        out = evaluate(run_dir, *flags)
        assert out.returncode == 2 and needle in out.stderr and "Traceback" not in out.stderr, out.stderr[-500:]
    ckpt = torch.load(run_dir / "rgb_single_none.pt", weights_only=True)
    ckpt["dataset"]["image_width"] = 999
    torch.save(ckpt, run_dir / "wrong_size.pt")
    out = evaluate(run_dir, "--policies", "wrong_size")
    assert out.returncode == 2 and "wrong_size.pt" in out.stderr and "999" in out.stderr and "Traceback" not in out.stderr
    (run_dir / "wrong_size.pt").write_bytes((run_dir / "rgb_single_none.pt").read_bytes()[:5000])  # truncated
    out = evaluate(run_dir, "--policies", "wrong_size")
    assert out.returncode == 2 and "wrong_size.pt is not a readable torch checkpoint" in out.stderr
    assert "Traceback" not in out.stderr
    (run_dir / "wrong_size.pt").unlink()


def test_a_group_without_episodes_is_a_dash_in_the_report():
    """The paper-shape run's two episodes per scene can leave a goal mode empty (success_rate None)."""
    from common.eval_report import sr_text
    from evaluate import summarize
    assert sr_text(summarize([])) == "-"
    episode = {"event": "success", "distance_moved": 1.0, "time_to_goal": 2.0, "policy_ms": np.array([1.0])}
    assert sr_text(summarize([episode, dict(episode, event="collision")])) == "50 [9, 91]"  # Wilson for 1 of 2


def test_the_appearance_table_turns_a_row_per_scene_when_scenes_are_many():
    from common.eval_report import MAX_SCENE_COLUMNS, appearance_table, sr_text

    def table(n_scenes):
        scenes = [f"s{i}" for i in range(n_scenes)]
        policies = {m: {"method": m, "closed_loop": {"by_scene": {s: {"success_rate": (i + k) / 100, "success_ci95": [0, 1]}
                                                                  for i, s in enumerate(scenes)}}}
                    for k, m in enumerate(("ours", "imitation", "teacher"))}
        rows = [[c.strip() for c in row.strip("|").split("|")] for row in appearance_table(policies, scenes)]
        return rows, policies, scenes
    wide, policies, scenes = table(MAX_SCENE_COLUMNS)  # a column per scene
    assert wide[0] == ["method", *scenes] and len(wide) == 2 + 3
    assert wide[2] == ["ours"] + [sr_text(policies["ours"]["closed_loop"]["by_scene"][s]) for s in scenes]
    tall, policies, scenes = table(MAX_SCENE_COLUMNS + 1)  # a row per scene, the same cells
    assert tall[0] == ["scene", "ours", "imitation", "teacher"] and len(tall) == 2 + len(scenes)
    for row, s in zip(tall[2:], scenes):
        assert row == [s] + [sr_text(p["closed_loop"]["by_scene"][s]) for p in policies.values()]
