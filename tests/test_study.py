"""The appearance study (study.py) on the smoke preset, A in {1, 2}, one seed, through the real
stages: the equal image budget, the same poses where K is equal, the same held-out episodes at every
A, the table recomputed from every run's results.json, and a re-run that skips every stage."""
import csv
import json
from pathlib import Path

import numpy as np
import pytest

from common.dataset import EpisodeDataset
from stages import stage_ok
from study import GROUPS, STUDENTS, SIZES, pool_spec, study_table

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def study_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("study") / "study"
    stage_ok("study.py", "--appearances", "2", "1", "--seeds", "1", "--run-dir", run, timeout=600)
    return run


def test_pools_are_named_first_then_procedural():
    assert [pool_spec(a) for a in (1, 4, 16, 64)] == ["named:1", "named:4", "named+proc:12", "named+proc:60"]


@pytest.mark.slow
def test_every_point_has_the_same_image_budget_and_equal_k_means_the_same_poses(study_run):
    budget = SIZES["smoke"]["train_tuples"]
    metas = {a: json.loads((study_run / f"A{a}" / "data" / "train" / "meta.json").read_text()) for a in (1, 2)}
    assert [metas[a]["appearances_per_episode"] for a in (1, 2)] == [1, 2]  # K = min(2, A)
    assert metas[1]["scenes"] == ["lab"] and metas[2]["scenes"] == ["lab", "warehouse"]
    max_steps = 40  # the smoke preset's episode limit: the budget overshoots by less than one episode
    for a, meta in metas.items():
        images = meta["counts"]["images"]
        assert budget <= images < budget + max_steps * meta["appearances_per_episode"]
        assert images == meta["counts"]["tuples"] * meta["appearances_per_episode"]
    # The trajectory of episode i does not depend on the pool or K: A = 2's episodes are A = 1's first ones.
    one, two = EpisodeDataset(study_run / "A1" / "data" / "train"), EpisodeDataset(study_run / "A2" / "data" / "train")
    assert len(two.episodes) <= len(one.episodes)
    for e in two.episodes:
        f = next(x for x in one.episodes if x["index"] == e["index"])
        np.testing.assert_array_equal(np.asarray(e["pose"]), np.asarray(f["pose"]))
        np.testing.assert_array_equal(np.asarray(e["action"]), np.asarray(f["action"]))
        np.testing.assert_array_equal(np.asarray(e["depth_mm"]), np.asarray(f["depth_mm"]))
    # One teacher distils every student.
    assert (study_run / "A1" / "s1" / "teacher.pt").resolve() == (study_run / "teacher" / "teacher.pt").resolve()


def episodes(run: Path) -> list[dict]:
    with open(run / "eval" / "episodes.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_every_point_drives_the_same_held_out_episodes_and_its_own_pool(study_run):
    runs = {a: study_run / f"A{a}" / "s1" for a in (1, 2)}
    results = {a: json.loads((r / "eval" / "results.json").read_text()) for a, r in runs.items()}
    assert results[1]["scenes"]["train"] == ["lab"] and results[2]["scenes"]["train"] == ["lab", "warehouse"]
    assert results[1]["scenes"]["test"] == results[2]["scenes"]["test"]
    held_out = {a: sorted((r["policy"], r["scene"], r["layout_seed"]) for r in episodes(run)
                          if r["scene"] in results[a]["scenes"]["test"]) for a, run in runs.items()}
    assert held_out[1] == held_out[2] and held_out[1]
    training = {a: sorted((r["policy"], r["layout_seed"]) for r in episodes(run) if r["scene"] in results[a]["scenes"]["train"])
                for a, run in runs.items()}
    assert training[1] == training[2]  # the same layouts, each in its point's appearances


@pytest.mark.slow
def test_the_table_is_recomputed_from_every_runs_results(study_run):
    table = json.loads((study_run / "study.json").read_text())
    assert table["appearances"] == [1, 2] and table["seeds"] == [1]
    srs = {}
    for a in (1, 2):
        results = json.loads((study_run / f"A{a}" / "s1" / "eval" / "results.json").read_text())
        for label, (group, _) in GROUPS.items():
            point = table["points"][str(a)][label]
            sr = {name: 100 * results["policies"][name]["closed_loop"][f"{group}_scenes"]["success_rate"] for name in STUDENTS}
            ours, imitation = srs[(a, label)] = tuple(sr.values())
            assert point["sr_ours"]["pts"] == pytest.approx(ours)
            assert point["sr_imitation"]["pts"] == pytest.approx(imitation)
            assert point["effect"]["pts"] == pytest.approx(ours - imitation)
            n = results["policies"]["rgb_single_infonce"]["closed_loop"][f"{group}_scenes"]["episodes"]
            assert point["effect"]["layouts"] == n
    for label, (group, _) in GROUPS.items():  # the two contrasts fixed before the study ran, counted from episodes.csv
        counted = {}
        for a in (1, 2):
            scenes = json.loads((study_run / f"A{a}" / "s1" / "eval" / "results.json").read_text())["scenes"][group]
            for name in STUDENTS:
                wins = total = 0
                for row in episodes(study_run / f"A{a}" / "s1"):
                    if row["policy"] == name and row["scene"] in scenes:
                        total += 1
                        wins += row["event"] == "success"
                counted[(a, name)] = 100 * wins / total
        (ours_1, imitation_1), (ours_2, imitation_2) = ([counted[(a, name)] for name in STUDENTS] for a in (1, 2))
        assert (ours_1, imitation_1) == pytest.approx(srs[(1, label)]) and (ours_2, imitation_2) == pytest.approx(srs[(2, label)])
        contrasts = table["contrasts"][label]
        assert contrasts["effect_change_A1_to_A2"]["pts"] == pytest.approx((ours_2 - imitation_2) - (ours_1 - imitation_1))
        assert contrasts["imitation_A2_minus_ours_A1"]["pts"] == pytest.approx(imitation_2 - ours_1)
    teacher = json.loads((study_run / "teacher" / "eval" / "results.json").read_text())["policies"]["teacher"]
    assert table["teacher"]["held_out"]["pts"] == pytest.approx(100 * teacher["closed_loop"]["test_scenes"]["success_rate"])
    assert study_table(study_run, [1, 2], [1], draws=200)["points"]["2"]["held_out"]["effect"]["pts"] == \
        pytest.approx(table["points"]["2"]["held_out"]["effect"]["pts"])
    report = (study_run / "STUDY.md").read_text()
    assert "effect_change_A1_to_A2" in report and "imitation_A2_minus_ours_A1" in report
    assert (study_run / "study.png").stat().st_size > 10_000


@pytest.mark.slow
def test_summary_only_redraws_the_same_table_without_running_a_stage(study_run):
    before = json.loads((study_run / "study.json").read_text())
    (study_run / "STUDY.md").unlink()
    out = stage_ok("study.py", "--appearances", "1", "2", "--seeds", "1", "--run-dir", study_run, "--summary-only",
                   timeout=300)
    assert "[study] collect" not in out.stdout and (study_run / "STUDY.md").is_file()
    assert json.loads((study_run / "study.json").read_text())["points"] == before["points"]


@pytest.mark.slow
def test_a_rerun_skips_every_finished_stage(study_run):
    stage_ok("study.py", "--appearances", "1", "2", "--seeds", "1", "--run-dir", study_run, timeout=300)
    cost = json.loads((study_run / "study_cost.json").read_text())
    assert cost["stages"] and all(s["skipped"] for s in cost["stages"]), [s["stage"] for s in cost["stages"]]
    assert all("wall_s" in s for s in cost["stages"])  # each keeps what it cost when it ran


@pytest.mark.slow
def test_results_study_json_is_the_runs_summary_and_the_blocks_are_its_rendering(study_run, tmp_path):
    """summarize.py --study-dir: results/study.json holds the study's own table and every stage's
    recorded config; README.md's and the notebook's blocks are what it renders (a changed number fails
    --check); the plan read back from the study's recorded command is what ran (no setting named as
    changed), and a recorded config that differs from it is named."""
    import subprocess
    import sys
    from summarize import markers
    smoke_begin, smoke_end = markers("smoke")
    study_begin, study_end = markers("study")
    (tmp_path / "README.md").write_text(f"# t\n\n{smoke_begin}\n{smoke_end}\n\n{study_begin}\nold\n{study_end}\n\nafter\n")
    notebook = tmp_path / "docs" / "experiments" / "appearance_study.md"
    notebook.parent.mkdir(parents=True)
    notebook.write_text(f"# The appearance study\n\nmeasured before\n\n{study_begin}\n{study_end}\n")

    def summarize(*extra):
        return subprocess.run([sys.executable, str(ROOT / "summarize.py"), "--preset", "smoke", "--root", str(tmp_path),
                               *extra], cwd=ROOT, capture_output=True, text=True, timeout=300)

    out = summarize("--study-dir", str(study_run))
    assert out.returncode == 0, out.stderr
    summary = json.loads((tmp_path / "results" / "study.json").read_text())
    table = json.loads((study_run / "study.json").read_text())
    assert summary["table"]["points"] == table["points"] and summary["table"]["contrasts"] == table["contrasts"]
    cost = json.loads((study_run / "study_cost.json").read_text())
    assert summary["pipeline_wall_s"] == cost["pipeline_wall_s"] and summary["commit"] == cost["commit"]
    assert summary["configs"]["rgb_single_infonce_A2_s1"] == json.loads(
        (study_run / "A2" / "s1" / "config_rgb_single_infonce.json").read_text())
    assert summary["configs"]["evaluate_A1_s1"] == json.loads(
        (study_run / "A1" / "s1" / "eval" / "results.json").read_text())["config"]
    assert {f"collect_A{a}" for a in (1, 2)} | {"train_teacher", "evaluate_teacher"} <= set(summary["configs"])
    assert (tmp_path / "docs" / "figures" / "study" / "study.png").read_bytes() == (study_run / "study.png").read_bytes()
    readme, doc = (tmp_path / "README.md").read_text(), notebook.read_text()
    assert "old" not in readme and readme.endswith("after\n") and doc.startswith("# The appearance study\n\nmeasured before")
    assert "Every recorded setting is what `make study` would run now." in readme  # the plan is what ran
    effect = table["points"]["2"]["held_out"]["effect"]
    assert f"**{effect['pts']:+.1f} [{effect['ci95'][0]:+.1f}, {effect['ci95'][1]:+.1f}]**" in readme
    assert "effect_change_A1_to_A2" in doc and "### The appearance study" in doc
    assert summarize("--check").returncode == 0
    # A changed number: both blocks differ from their rendering.
    summary["table"]["points"]["2"]["held_out"]["effect"]["pts"] += 1.0
    (tmp_path / "results" / "study.json").write_text(json.dumps(summary))
    out = summarize("--check")
    assert out.returncode == 1 and "README.md differs" in out.stdout and "appearance_study.md differs" in out.stdout
    # A recorded config that differs from what the study would record now is named, in both.
    summary["configs"]["train_teacher"]["epochs"] += 1
    (tmp_path / "results" / "study.json").write_text(json.dumps(summary))
    assert summarize().returncode == 0
    epochs = summary["configs"]["train_teacher"]["epochs"]
    named = f"train_teacher: epochs {epochs} -> {epochs - 1}"
    assert named in (tmp_path / "README.md").read_text() and f"- `{named}`" in notebook.read_text()
    assert summarize("--check").returncode == 0
