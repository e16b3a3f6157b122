"""The validation-only comparison scripts of docs/experiments/ read their students' metrics files and
apply their rules as written: checked on metrics files built so that the answer is known (the
students themselves are the stages', tested elsewhere). The stage graph they train their students
through (validation_points.train_students) is checked on real smoke students (slow)."""
import csv
import json
import runpy
import sys
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from stages import ROOT, stage_ok

EPISODES, LOOKS = 96, 24  # validation_points.py: episode i in validation look i mod 24


def outcomes(successes: int, rng) -> list[int]:
    """96 outcomes with exactly `successes` ones, in a random order."""
    out = np.zeros(EPISODES, dtype=int)
    out[rng.choice(EPISODES, successes, replace=False)] = 1
    return out.tolist()


def write_metrics(path, training: int, validation: int, rng) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"validation": {"training_appearances": {"outcomes": outcomes(training, rng)},
                                               "validation_appearances": {"outcomes": outcomes(validation, rng)}}}))


def reproduction(tmp_path):
    repro = tmp_path / "repro"
    (repro / "data" / "train").mkdir(parents=True)
    (repro / "teacher.pt").write_bytes(b"")
    (repro / "data" / "train" / "meta.json").write_text("{}")
    return repro


def run_script(name, monkeypatch, *argv):
    monkeypatch.setattr(sys, "argv", [name, *map(str, argv)])
    runpy.run_path(str(ROOT / "docs" / "experiments" / name), run_name="__main__")


def test_published_tuning_picks_the_best_variant_unless_the_default_is_within_two_points(tmp_path, monkeypatch):
    sys.path.insert(0, str(ROOT / "docs" / "experiments"))
    from published_tuning import VARIANTS
    rng, run_dir = np.random.default_rng(0), tmp_path / "tuning"
    # validation-look successes of 96 per seed: robosaga's best variant is 1 success (~1 point) above its
    # default (a tie: the default stands); cl4nav's is 10 above (it wins); visarl's default is the best.
    validation = {"robosaga": {"default": 48, "share-0.25": 40, "share-0.75": 49, "cap-1.0": 30},
                  "visarl": {"default": 50, "frames-100": 45, "steps-2000": 44, "frames-100-steps-2000": 20},
                  "cl4nav": {"default": 40, "steps-6000": 50, "tau-0.2": 41, "lr-head-3e-3": 42}}
    for seed in (1, 2):
        write_metrics(run_dir / f"imitation_none_s{seed}_metrics.json", 60, 45, rng)
        for method, variants in VARIANTS.items():
            for variant in variants:
                write_metrics(run_dir / f"{method}_{variant}_s{seed}_metrics.json", 50, validation[method][variant], rng)
    run_script("published_tuning.py", monkeypatch, "--reproduction", reproduction(tmp_path), "--run-dir", run_dir,
               "--draws", "200")
    summary = json.loads((run_dir / "summary.json").read_text())
    assert {m: s["chosen"] for m, s in summary["methods"].items()} == {"robosaga": "default", "visarl": "default",
                                                                       "cl4nav": "steps-6000"}
    assert summary["methods"]["cl4nav"]["chosen_flags"] == ["--method", "cl4nav", "--cl4nav-steps", "6000"]
    cl4nav = summary["methods"]["cl4nav"]["variants"]["steps-6000"]["validation_appearances"]
    assert cl4nav["sr_per_seed"] == pytest.approx([100 * 50 / 96] * 2)
    assert cl4nav["effect_vs_imitation"]["effect_pts"] == pytest.approx(100 * (50 - 45) / 96)
    assert summary["twin"]["training_appearances"] == pytest.approx(100 * 60 / 96)
    assert "**steps-6000**" in (run_dir / "SUMMARY.md").read_text()


def test_student_limits_compares_each_point_with_d_and_applies_the_rule_only_when_complete(tmp_path, monkeypatch):
    sys.path.insert(0, str(ROOT / "docs" / "experiments"))
    from student_limits import NOT_CANDIDATES, POINTS
    rng, run_dir = np.random.default_rng(1), tmp_path / "limits"
    ours = {"D": 40, "init-imagenet": 60, "init-scratch": 30, "size": 44, "looks-64": 50, "poses-2x": 43,
            "augment": 44, "depth-single": 66}  # validation-look successes of ours, of 96 per seed

    def write_point(point, successes):
        for kd, n in (("infonce", successes), ("none", 38)):
            for seed in (1, 2):
                write_metrics(run_dir / point / f"{point}_{kd}_s{seed}_metrics.json", 70, n, rng)

    def rule_after(*points):
        run_script("student_limits.py", monkeypatch, "--reproduction", repro, "--run-dir", run_dir, "--points", *points,
                   "--draws", "200")
        return json.loads((run_dir / "summary.json").read_text())

    repro = reproduction(tmp_path)
    for point in ("D", "size"):
        write_point(point, ours[point])
    summary = rule_after("size")
    assert not summary["rule"]["complete"] and summary["rule"]["best"] == "size"
    gain = summary["points"]["size"]["ours_minus_D_validation_looks"]
    assert gain["effect_pts"] == pytest.approx(100 * (44 - 40) / 96)  # paired on the same episodes
    assert "Partial (2 of the 5 candidate points)" in (run_dir / "SUMMARY.md").read_text()
    eligible = [p for p in POINTS if p not in NOT_CANDIDATES]
    for point in eligible:
        if point not in ("D", "size"):
            write_point(point, ours[point])
    # Every candidate point: the rule applies (10 successes of 96 = 10.4 points > 5).
    rule = rule_after(*eligible)["rule"]
    assert (rule["complete"], rule["best"], rule["candidate"]) == (True, "looks-64", "looks-64")
    assert rule["best_minus_D_pts"] == pytest.approx(100 * 10 / 96)
    # The points that are not candidates (a Lite0 point, the depth student), far above the rest: reported, never chosen.
    for point in ("init-imagenet", "depth-single"):
        write_point(point, ours[point])
    summary = rule_after(*eligible, "init-imagenet", "depth-single")
    assert summary["rule"]["candidate"] == "looks-64" and {"init-imagenet", "depth-single"} <= set(summary["points"])
    assert "Not a candidate: init-imagenet (by cost" in (run_dir / "SUMMARY.md").read_text()
    # The best point only 4 successes of 96 (4.2 points) above D: D stays the default.
    write_point("looks-64", 42)
    rule = rule_after(*eligible)["rule"]
    assert (rule["best"], rule["candidate"]) == ("size", "D") and rule["best_minus_D_pts"] == pytest.approx(100 * 4 / 96)


def test_default_choice_picks_by_its_rule_from_the_record_and_only_when_a_phase_is_complete(tmp_path, monkeypatch,
                                                                                             capsys):
    sys.path.insert(0, str(ROOT / "docs" / "experiments"))
    from default_choice import ALONE_STUDENT_MINUTES, CELLS, ENCODERS
    record_path, run_dir, repro = tmp_path / "record.json", tmp_path / "choice", reproduction(tmp_path)
    students = {}

    def write_point(point, twin, extra, minutes=3.5):
        """Both groups, both seeds: the twin succeeds in episodes [0, twin), ours in [0, twin + extra); 24
        consecutive episodes hold each validation look once, so extra = 24 is +25 points in every look."""
        for kd, n in (("infonce", twin + extra), ("none", twin)):
            for seed in (1, 2):
                hits = [int(i < n) for i in range(EPISODES)]
                students[f"{point}_{kd}_s{seed}"] = {"outcomes": {"training_appearances": hits,
                                                                  "validation_appearances": hits},
                                                     "minutes": minutes, "commit": "x", "flags": []}
        record_path.write_text(json.dumps({"students": students}))

    def summary_after(*argv, alone=False):  # the budget from the record's minutes unless alone (the bench's figures)
        run_script("default_choice.py", monkeypatch, "--reproduction", repro, "--run-dir", run_dir, "--record",
                   record_path, "--draws", "200", *argv, *([] if alone else ["--record-minutes-only"]))
        phase = "encoder" if "encoder" in argv else "recording"
        return json.loads((run_dir / f"summary_{phase}.json").read_text())

    write_point("A4-K1", 48, 0)   # today's default: no effect, ours 50.0%
    write_point("A4-K2", 30, 24)  # +25 points, ours 56.2%
    summary = summary_after("--points", "A4-K1", "A4-K2")  # both in the record: nothing trains
    assert set(summary["points"]) == {"A4-K1", "A4-K2"} and not summary["rule"]["complete"]
    e = summary["points"]["A4-K2"]["validation_appearances"]["effect"]
    assert e["effect_pts"] == pytest.approx(25.0) and e["ci95"] == pytest.approx([25.0, 25.0])
    assert "Partial (2 of the 9 points)" in (run_dir / "SUMMARY_recording.md").read_text()
    with pytest.raises(SystemExit) as exit_:  # phase 2 before phase 1 is complete: one line, exit 2
        summary_after("--phase", "encoder")
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and len(err.strip().splitlines()) == 1 and "A64-K2" in err
    for cell in CELLS:
        if cell not in ("A4-K1", "A4-K2"):
            write_point(cell, 40, 0)  # no effect: not eligible, whatever the SR
    write_point("A64-K2", 36, 24)   # +25, ours 62.5%: the pick
    write_point("A256-K2", 66, 0)   # ours 68.8% but no effect: not eligible
    write_point("A64-K4", 36, 24, minutes=3.0)  # ties A64-K2's SR and costs less: the pick by the tie rule
    rule = summary_after()["rule"]  # every cell from the record
    assert rule["complete"] and rule["phase_pick"] == "A64-K4" and rule["adopted"]
    assert rule["gain_over_default_pts"] == pytest.approx(100 * 12 / 96)
    write_point("A64-K4", 36, 23, minutes=3.0)  # 1 episode (1.0 point) under A64-K2: no longer a tie
    rule = summary_after()["rule"]
    assert rule["phase_pick"] == "A64-K2" and rule["reproduce_minutes_estimate"] == pytest.approx(69.5 + 7.6 * 3.5)
    assert "**A64-K2**" in (run_dir / "SUMMARY_recording.md").read_text()
    write_point("A64-K2", 36, 24, minutes=5.0)  # the same SR at 5 minutes a student: make reproduce over 100
    write_point("A64-K4", 36, 23, minutes=3.0)
    rule = summary_after()["rule"]  # the phase's pick stays A64-K2; the final pick is the best within the budget
    assert rule["phase_pick"] == "A64-K2" and rule["over_budget"] == ["A64-K2"]
    assert rule["pick"] == "A64-K4" and rule["adopted"] and rule["reproduce_minutes_estimate"] <= 100
    rule = summary_after(alone=True)["rule"]  # a small-CNN student's minutes alone, the bench's: A64-K2 within it
    assert rule["pick"] == "A64-K2" and rule["over_budget"] == [] and rule["reproduce_minutes_estimate"] == \
        pytest.approx(69.5 + 7.6 * ALONE_STUDENT_MINUTES["small_cnn"])
    write_point("A64-K4", 36, 0)
    write_point("A4-K2", 40, 0)  # nothing within the budget has an effect: the default stays
    rule = summary_after()["rule"]
    assert rule["phase_pick"] == "A64-K2" and rule["pick"] is None and not rule["adopted"]
    write_point("A4-K2", 30, 24)
    write_point("A64-K2", 36, 24)
    write_point("A64-K4", 36, 0)
    write_point("A4-K2", 50, 2)  # ours 54.2%, 4.2 points over the default: picked in phase 1, not adopted
    write_point("A64-K2", 40, 0)
    rule = summary_after()["rule"]
    assert rule["phase_pick"] == "A4-K2" and not rule["adopted"] and rule["gain_over_default_pts"] == pytest.approx(
        100 * 4 / 96)
    # Phase 2 on phase 1's pick (A4-K2): lite0-tuned +25 and ours 75.0%: picked and adopted.
    write_point("A4-K2-lite0-frozen", 60, 0)
    write_point("A4-K2-lite0-tuned", 48, 24, minutes=4.0)
    summary = summary_after("--phase", "encoder")
    assert summary["recording"] == "A4-K2" and set(summary["points"]) == set(ENCODERS)
    assert summary["rule"]["phase_pick"] == "lite0-tuned" and summary["rule"]["adopted"]
    for cell in CELLS:  # no cell with an effect above zero: phase 1 picks none, nothing adopted
        write_point(cell, 40, 0)
    rule = summary_after()["rule"]
    assert rule["phase_pick"] is None and not rule["adopted"]


@pytest.mark.parametrize("name", ["student_limits.py", "published_tuning.py", "recipe_recheck.py", "default_choice.py"])
def test_a_missing_reproduction_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys, name):
    with pytest.raises(SystemExit) as exit_:
        run_script(name, monkeypatch, "--reproduction", tmp_path / "nowhere", "--run-dir", tmp_path / "run")
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and len(err.strip().splitlines()) == 1
    assert err.startswith("error: --reproduction ") and "teacher.pt missing" in err


def test_student_gap_picks_within_the_budget_among_points_that_distil_and_only_when_complete(tmp_path, monkeypatch):
    """student_gap.py on a record built so that the answer is known: the twin succeeds in episodes [0, 30) of 96
    in both groups, ours in [0, 30 + extra); a point's students take `minutes` each (D: 4)."""
    sys.path.insert(0, str(ROOT / "docs" / "experiments"))
    from student_gap import LATER, PHASE1, POINTS
    record_path, run_dir, repro = tmp_path / "record.json", tmp_path / "gap", reproduction(tmp_path)
    students = {}

    def write_point(point, extra, minutes=4.0, twin=30):
        for kd, n in (("infonce", twin + extra), ("none", twin)):
            for seed in (1, 2):
                hits = [int(i < n) for i in range(EPISODES)]
                students[f"{point}_{kd}_s{seed}"] = {"outcomes": {"training_appearances": hits,
                                                                  "validation_appearances": hits},
                                                     "minutes": minutes, "commit": "x",
                                                     "flags": {**POINTS, **LATER}[point]}
        record_path.write_text(json.dumps({"students": students}))

    def summary_after(*points):
        run_script("student_gap.py", monkeypatch, "--reproduction", repro, "--run-dir", run_dir, "--record", record_path,
                   "--draws", "200", "--points", *points)
        return json.loads((run_dir / "summary.json").read_text())

    write_point("D", 24)   # ours 56.2%, +25 points over the twin
    write_point("T10", 36, minutes=5.2)  # ours 68.8%: +12.5 points over D; make reproduce 30.5 + 14.3 x 1.3 = 49.1 min
    summary = summary_after("D", "T10")  # both in the record: nothing trains
    assert not summary["rule"]["complete"] and summary["reproduce_minutes_estimate"]["T10"] == pytest.approx(49.09)
    assert summary["points"]["T10"]["validation_appearances"]["sr_distilled"] == pytest.approx(100 * 66 / 96)
    assert "Partial (2 of the 7 phase-1 points)" in (run_dir / "SUMMARY.md").read_text()
    write_point("dagger-8x32", 48, minutes=12.0)  # the best SR, but make reproduce 30.5 + 14.3 x 3 = 73.4 min
    write_point("epochs-4", 0, twin=90)  # ours 93.8%, but its twin as well: no effect, not eligible
    for point in ("dagger-4x32", "epochs-2", "T20"):
        write_point(point, 24)
    rule = summary_after(*PHASE1)["rule"]
    assert (rule["complete"], rule["pick"], rule["adopted"]) == (True, "T10", True)
    assert rule["over_budget"] == ["dagger-8x32"] and rule["gain_over_default_pts"] == pytest.approx(100 * 12 / 96)
    write_point("stateful", 40)  # phase 2 in the record, higher than T10: reported, outside phase 1's rule
    summary = summary_after(*PHASE1)
    assert "stateful" in summary["points"] and summary["rule"]["pick"] == "T10"
    write_point("T10", 28, minutes=5.2)  # ours 60.4%: 4.2 points over D, under the 5-point margin
    rule = summary_after(*PHASE1)["rule"]
    assert (rule["pick"], rule["adopted"]) == ("T10", False)
    assert "not adopted: +4.2 points" in (run_dir / "SUMMARY.md").read_text()
    # Phase 3: every point of phases 1 and 2 in: the best two within the budget (stateful 72.9%, then T10, which has
    # a window: the next, dagger-4x32, 56.2% and the first of the tied in the design's order), combined
    summary = summary_after(*PHASE1)
    assert summary["phase3_pair"] == ["stateful", "dagger-4x32"] and summary["final_rule"] is None
    assert "Phase 3 combines stateful and dagger-4x32: --memory episode --sequence-length 20 --batch-size 8 " \
           "--epochs 5 --dagger-rounds 4 --dagger-episodes 32." in (run_dir / "SUMMARY.md").read_text()
    for kd, n in (("infonce", 80), ("none", 30)):  # the combination in the record: the best of all
        for seed in (1, 2):
            students[f"phase3_{kd}_s{seed}"] = {"outcomes": {g: [int(i < n) for i in range(EPISODES)]
                                                             for g in ("training_appearances", "validation_appearances")},
                                                "minutes": 4.0, "commit": "x", "flags": []}
    record_path.write_text(json.dumps({"students": students}))
    final = summary_after(*PHASE1)["final_rule"]
    assert (final["pick"], final["adopted"]) == ("phase3", True)
    # phase 3 run on a pair named before all had run (--pair, kept in the record): no final rule until all have run;
    # once they have, the pair must be the rule's
    partial = {k: v for k, v in students.items() if not k.startswith("dagger-8x32")}
    record_path.write_text(json.dumps({"students": partial, "phase3_pair": ["stateful", "dagger-4x32"]}))
    summary = summary_after("D")
    assert "phase3" in summary["points"] and summary["final_rule"] is None and not summary["rule"]["complete"]
    record_path.write_text(json.dumps({"students": students, "phase3_pair": ["stateful", "epochs-2"]}))
    with pytest.raises(SystemExit) as exit_:
        summary_after(*PHASE1)
    assert exit_.value.code == 2
    # Phase 4: every point in the record, D-cosine's ours 85.4% the best of all: phase 4's rule picks and adopts it,
    # the final rule of phases 1-3 stays on phase 3
    write_point("D-cosine", 52)
    write_point("stateful-cosine", 10)
    summary = summary_after("D")
    assert (summary["phase4_rule"]["pick"], summary["phase4_rule"]["adopted"]) == ("D-cosine", True)
    assert summary["final_rule"]["pick"] == "phase3"
    # before dagger-8x32 has run: phase 4's rule over the 10 points run so far, and no final rule
    partial = {k: v for k, v in students.items() if not k.startswith("dagger-8x32")}
    record_path.write_text(json.dumps({"students": partial, "phase3_pair": ["stateful", "dagger-4x32"]}))
    summary = summary_after("D")
    assert summary["final_rule"] is None and summary["rule"]["complete"] is False
    assert (summary["phase4_rule"]["pick"], summary["phase4_rule"]["adopted"]) == ("D-cosine", True)
    assert "Phase 4's rule (the 10 points run so far): pick D-cosine, adopted (+29.2 points over D)." in \
        (run_dir / "SUMMARY.md").read_text()
    # Phase 5: the preset (stateful-cosine, ours 41.7%) the bar. D-cosine, the best of all within the budget (85.4%), is
    # the pick and is adopted over the preset; phase 4's rule leaves phase 5 out
    assert summary["phase5_rule"] is None  # not both phase-5 points yet
    write_point("sc-epochs-10", 14)
    write_point("sc-dagger-4x32", 60, minutes=12.0)  # the best of all (93.8%), but over the budget
    summary = summary_after("D")
    assert summary["phase4_rule"]["pick"] == "D-cosine" and "sc-dagger-4x32" not in summary["phase4_rule"]["over_budget"]
    p5 = summary["phase5_rule"]
    assert (p5["pick"], p5["adopted"], p5["bar"]) == ("D-cosine", True, "stateful-cosine")
    assert p5["gain_over_default_pts"] == pytest.approx(100 * 42 / 96) and "sc-dagger-4x32" in p5["over_budget"]
    write_point("D-cosine", 0, twin=90)  # no effect now
    write_point("sc-epochs-10", 52)  # ours 85.4%, over phase 3's 83.3%: the pick, 43.8 points over the preset
    p5 = summary_after("D")["phase5_rule"]
    assert (p5["pick"], p5["adopted"]) == ("sc-epochs-10", True)
    assert p5["gain_over_default_pts"] == pytest.approx(100 * 42 / 96)
    write_point("stateful-cosine", 50)  # the preset at 83.3%: sc-epochs-10 still the pick, 2.1 points over it
    p5 = summary_after("D")["phase5_rule"]
    assert (p5["pick"], p5["adopted"]) == ("sc-epochs-10", False)
    assert "Phase 5's rule (the 13 points run so far): pick sc-epochs-10, not adopted (+2.1 points over " \
           "stateful-cosine)." in (run_dir / "SUMMARY.md").read_text()
    # Phase 6: the calibrated estimate (22.4 + r x a point's mean student minutes + 10.5, r the mean of 19.6 / 4 and
    # 31.3 / 12 at the reproduced points, stateful-cosine and sc-dagger-4x32). sc-dagger-2x32 (93.8%) takes 8 minutes:
    # within the budget by the design's estimate (30.5 + 14.3 x 2 = 59.1), over it by the calibrated one (62.9)
    assert summary_after("D")["phase6_rule"] is None  # not both phase-6 points yet
    write_point("sc-dagger-4x16", 58)  # ours 91.7%: 8.3 points over the preset's 83.3%
    write_point("sc-dagger-2x32", 60, minutes=8.0)
    summary = summary_after("D")
    ratio = (19.6 / 4.0 + 31.3 / 12.0) / 2
    assert summary["reproduce_minutes_calibrated"]["sc-dagger-2x32"] == pytest.approx(22.4 + ratio * 8.0 + 10.5)
    assert summary["reproduce_minutes_estimate"]["sc-dagger-2x32"] == pytest.approx(59.1)
    p6 = summary["phase6_rule"]
    assert (p6["pick"], p6["adopted"], p6["bar"]) == ("sc-dagger-4x16", True, "stateful-cosine")
    assert p6["over_budget"] == ["dagger-8x32", "sc-dagger-2x32", "sc-dagger-4x32"]  # the three points of 8+ minutes
    assert p6["gain_over_default_pts"] == pytest.approx(100 * 8 / 96)
    assert summary["phase5_rule"]["pick"] == "sc-epochs-10"  # phase 5's rule leaves phase 6 out
    write_point("sc-dagger-4x16", 53)  # ours 86.5%: the best within the budget, 3.1 points over the preset
    p6 = summary_after("D")["phase6_rule"]
    assert (p6["pick"], p6["adopted"]) == ("sc-dagger-4x16", False)
    assert "Phase 6's rule (the 15 points run so far, the calibrated estimate): pick sc-dagger-4x16, not adopted " \
           "(+3.1 points over stateful-cosine)." in (run_dir / "SUMMARY.md").read_text()


@pytest.mark.slow
def test_a_comparisons_students_train_as_one_graph_the_same_at_any_jobs_and_through_submitit(recorded_run, tmp_path):
    """validation_points.train_students (student_gap.py's): a point's ours and twin, real smoke students with
    closed-loop validation, as one stage graph with --jobs 1, --jobs 2 (side by side) and through submitit's local
    executor: the same weights tensor by tensor and the same validation outcomes; each student's minutes beside its
    metrics, with the student that ran beside it; planned again, a student whose metrics exist does not train."""
    stage_ok("train_teacher.py", "--run-dir", recorded_run, "--probe-tuples", "0", timeout=600)
    sys.path.insert(0, str(ROOT / "docs" / "experiments"))
    from validation_points import PlannedStudent, train_students
    small = ["--validation-episodes", "2", "--validation-appearances", "2", "--dagger-rounds", "0"]
    points, planned = {}, {}
    for label, launch in (("jobs1", dict(jobs=1, launcher="subprocess")), ("jobs2", dict(jobs=2, launcher="subprocess")),
                          ("submitit", dict(jobs=2, launcher="submitit-local"))):
        run_dir = tmp_path / label
        point = run_dir / "P"
        point.mkdir(parents=True)
        for name in ("data", "teacher.pt"):
            (point / name).symlink_to(recorded_run / name)
        opts = SimpleNamespace(device="cpu", slurm_time_min=None, slurm_cpus=None, slurm_partition=None, **launch)
        planned[label] = ([PlannedStudent(point, f"P_{kd}_s1", 1, kd, small) for kd in ("infonce", "none")], run_dir, opts)
        train_students(*planned[label], "test", preset="smoke")
        points[label] = point
    for name in ("P_infonce_s1", "P_none_s1"):
        reference = torch.load(points["jobs1"] / f"{name}.pt", weights_only=True)["model"]
        validation = json.loads((points["jobs1"] / f"{name}_metrics.json").read_text())["validation"]
        for label in ("jobs2", "submitit"):
            other = torch.load(points[label] / f"{name}.pt", weights_only=True)["model"]
            assert reference.keys() == other.keys() and all(torch.equal(reference[k], other[k]) for k in reference), label
            assert json.loads((points[label] / f"{name}_metrics.json").read_text())["validation"] == validation, label
    side_by_side = json.loads((points["jobs2"] / "P_none_s1_minutes.json").read_text())
    assert side_by_side["minutes"] > 0 and side_by_side["beside"] == ["P_infonce_s1"]
    assert json.loads((points["jobs1"] / "P_none_s1_minutes.json").read_text())["beside"] == []
    cost = json.loads((tmp_path / "jobs2" / "students_cost.json").read_text())["stages"]
    assert sorted(c["stage"] for c in cost) == ["P_infonce_s1", "P_none_s1"] and all(c["threads"] == 2 for c in cost)
    before = {p: p.stat().st_mtime_ns for p in points["jobs1"].glob("*.pt")}
    students, run_dir, opts = planned["jobs1"]
    train_students([*students, PlannedStudent(points["jobs1"], "P_none_s2", 2, "none", small)], run_dir, opts, "test",
                   preset="smoke")  # the two trained already are not planned again; the new one trains
    assert {p: p.stat().st_mtime_ns for p in points["jobs1"].glob("*.pt") if p in before} == before
    cost = json.loads((run_dir / "students_cost.json").read_text())["stages"]
    assert sorted(c["stage"] for c in cost) == ["P_infonce_s1", "P_none_s1", "P_none_s2"]


def write_episodes(run, seed: int, outcomes: dict) -> None:
    """evaluate.py's episodes.csv for one seed: outcomes {(policy, scene, layout_seed): success bool}."""
    path = run / ("eval" if seed == 1 else f"seed_{seed}/eval") / "episodes.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["policy", "scene", "episode", "layout_seed", "goal_mode", "event"])
        for i, ((policy, scene, layout), success) in enumerate(outcomes.items()):
            writer.writerow([policy, scene, i, layout, "static", "success" if success else "collision"])


def test_paired_runs_compares_two_reproductions_episode_by_episode_in_the_held_out_looks(tmp_path, capsys):
    """paired_runs.py on two runs built so that the answer is known: 3 held-out looks x 2 layouts, 2 seeds, and a
    training look with one layout (not held out, left out). New ours succeeds everywhere, old ours in layout 0 only:
    +50 points, its interval look_effect's on the same (seeds, looks, layouts) array; an episode --old lacks is one
    line, exit 2."""
    sys.path.insert(0, str(ROOT / "docs" / "experiments"))
    from paired_runs import main
    from common.stats import look_effect
    looks = ["proc-600000", "proc-600001", "proc-600002"]
    for seed in (1, 2):
        new = {("ours", look, 10 * k + j): True for k, look in enumerate(looks) for j in range(2)}
        old = {("ours", look, 10 * k + j): j == 0 for k, look in enumerate(looks) for j in range(2)}
        write_episodes(tmp_path / "new", seed, {**new, ("ours", "proc-100", 99): False})
        write_episodes(tmp_path / "old", seed, {**old, ("ours", "proc-100", 99): True})
    main(["--new", str(tmp_path / "new"), "--old", str(tmp_path / "old"), "--pairs", "ours:ours", "--draws", "300"])
    result = json.loads(capsys.readouterr().out)["pairs"][0]
    expected = look_effect(np.tile([1.0, 0.0], (2, 3, 1)), 300)
    assert (result["episodes"], result["looks"], result["seeds"]) == (12, 3, [1, 2])
    assert (result["sr_new"], result["sr_old"]) == (100.0, 50.0) and result["difference_pts"] == pytest.approx(50.0)
    assert result["ci95"] == pytest.approx(expected["ci95"])
    write_episodes(tmp_path / "old", 2, {("ours", looks[0], 0): True})  # seed 2 of --old lacks most episodes
    main(["--new", str(tmp_path / "new"), "--old", str(tmp_path / "old"), "--pairs", "ours:ours", "--draws", "300",
          "--seeds", "1"])  # seed 1 alone: paired, seed 2's missing episodes not asked for
    result = json.loads(capsys.readouterr().out)["pairs"][0]
    assert (result["episodes"], result["seeds"], result["difference_pts"]) == (6, [1], pytest.approx(50.0))
    assert result["ci95"] == pytest.approx(look_effect(np.tile([1.0, 0.0], (1, 3, 1)), 300)["ci95"])
    with pytest.raises(SystemExit) as exit_:  # a seed --new does not have: one line naming it
        main(["--new", str(tmp_path / "new"), "--old", str(tmp_path / "old"), "--pairs", "ours:ours", "--seeds", "7"])
    assert exit_.value.code == 2 and "no held-out episodes of ours in --new of --seeds 7" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        main(["--new", str(tmp_path / "new"), "--old", str(tmp_path / "old"), "--pairs", "ours:ours"])
    assert exit_.value.code == 2 and "--old has no episode seed 2" in capsys.readouterr().err


def test_a_points_own_recording_runs_before_its_students_and_only_where_one_is_to_train(tmp_path, monkeypatch):
    """validation_points.train_students with prerequisites (student_limits.py's, recipe_recheck.py's and
    default_choice.py's recordings and teachers): the stage writing a point's data runs first and its students read
    it; a point whose students have all trained does not run its recording again. The students here are a stand-in
    command (the graph's order is under test; real students: the slow test above)."""
    sys.path.insert(0, str(ROOT / "docs" / "experiments"))
    import validation_points as vp
    write = "import pathlib, sys, time; time.sleep(0.2); p = pathlib.Path(sys.argv[1]); p.parent.mkdir(parents=True); p.write_text('{}')"
    student = ("import json, pathlib, sys; d = pathlib.Path(sys.argv[1]); assert (d / 'data/train/meta.json').is_file(); "
               "(d / (sys.argv[2] + '_metrics.json')).write_text(json.dumps({'validation': {}}))")
    monkeypatch.setattr(vp, "student_argv", lambda point_dir, name, *rest: ["-c", student, str(point_dir), name])
    run_dir = tmp_path / "study"
    fresh, done = run_dir / "fresh", run_dir / "done"
    done.mkdir(parents=True)
    (done / "done_none_s1_metrics.json").write_text("{}")
    recordings = [vp.Prerequisite(d, f"collect_{d.name}", ["-c", write, str(d / "data" / "train" / "meta.json")], [],
                                  [d / "data" / "train" / "meta.json"]) for d in (fresh, done)]
    opts = SimpleNamespace(device="cpu", jobs=2, launcher="subprocess", slurm_time_min=None, slurm_cpus=None,
                           slurm_partition=None)
    students = [vp.PlannedStudent(fresh, "fresh_none_s1", 1, "none", []), vp.PlannedStudent(fresh, "fresh_infonce_s1", 1, "none", []),
                vp.PlannedStudent(done, "done_none_s1", 1, "none", [])]
    vp.train_students(students, run_dir, opts, "test", prerequisites=recordings)
    assert (fresh / "fresh_none_s1_metrics.json").is_file() and (fresh / "fresh_infonce_s1_metrics.json").is_file()
    assert not (done / "data").exists()  # its students had trained: its recording was not run
    cost = {c["stage"]: c for c in json.loads((run_dir / "students_cost.json").read_text())["stages"]}
    assert set(cost) == {"collect_fresh", "fresh_none_s1", "fresh_infonce_s1"}
    assert all(cost[s]["start_s"] >= cost["collect_fresh"]["end_s"] for s in ("fresh_none_s1", "fresh_infonce_s1"))
    assert (fresh / "fresh_none_s1_minutes.json").is_file() and not (fresh / "collect_fresh_minutes.json").exists()


def test_copycat_finds_the_change_points_and_tells_a_copier_from_a_follower():
    """docs/experiments/copycat.py on actions scripted so that the answer is known: two episodes whose expert action
    jumps at known steps; a student that repeats the previous label copies at every change point, one that follows
    the label at none, and one that does each half the time copies at half; the paired interval of copier minus
    follower is 100 points wide of nothing; the rule reads the three outcomes as the design says."""
    sys.path.insert(0, str(ROOT / "docs" / "experiments"))
    from copycat import change_points, copies, paired_difference, student_stats, verdict
    rng = np.random.default_rng(0)
    action = np.repeat(rng.uniform(-1, 1, (8, 3)), 10, axis=0).astype(np.float32)  # 8 segments of 10 steps
    action += rng.normal(0, 1e-3, action.shape).astype(np.float32)  # small moves between the jumps
    episode_start = np.repeat([0, 40], 40)  # two episodes of 40: the jump at 40 starts an episode, not a change
    points = change_points(action, episode_start, share=6 / 78)  # 78 tuples follow a step of their episode
    assert sorted(np.flatnonzero(points)) == [10, 20, 30, 50, 60, 70]
    copier = np.roll(action, 1, axis=0)  # a_(t-1)
    assert copies(copier, action, points).all() and not copies(action, action, points).any()
    half = action.copy()
    half[[10, 30, 60]] = copier[[10, 30, 60]]
    assert copies(half, action, points).mean() == 0.5
    stats = student_stats(copier, action, points)
    assert stats["copy_fraction"] == 1.0 and stats["ae_change_points"] > 10 * stats["ae_elsewhere"]  # elsewhere: wrong only at episode starts
    episode = np.searchsorted(np.unique(episode_start), episode_start[points], side="right")
    a, b = np.ones((3, 6), bool), np.zeros((3, 6), bool)
    assert paired_difference(a, b, episode, 200) == {"difference_pts": 100.0, "ci95": [100.0, 100.0]}
    mixed = paired_difference(np.stack([copies(half, action, points)] * 3), b, episode, 2000)
    assert mixed["difference_pts"] == 50.0 and mixed["ci95"][0] < 50 < mixed["ci95"][1]
    above = {"twin: stateful - windowed": {"ci95": [5, 20]}, "stateful: twin - ours": {"ci95": [2, 30]}}
    fractions = {"stateful twin": [0.5, 0.6, 0.55], "windowed twin": [0.3, 0.4, 0.3], "stateful ours": [0.2, 0.3, 0.2]}
    assert verdict(fractions, above) == "supported"
    assert verdict({**fractions, "stateful ours": [0.2, 0.7, 0.2]}, above) == "undecided"
    below = {**above, "stateful: twin - ours": {"ci95": [-30, -2]}}
    assert verdict(fractions, below) == "contradicted"


def test_collision_diagnosis_pairs_a_run_with_its_baseline_episode_by_episode_with_the_look_the_unit():
    """docs/experiments/collision_diagnosis.py --baseline on two summaries built so that the answer is known: 8
    episodes in 4 looks (episode i in look i mod 4); the new run turns two beside-the-view collisions of the
    baseline (episodes 1 and 6) into successes and one success (episode 3) into an in-view collision. Each
    indicator's paired difference is look_effect's on the (1, looks, layouts) array built by hand; a policy in one
    summary only is left out."""
    sys.path.insert(0, str(ROOT / "docs" / "experiments"))
    from collision_diagnosis import against_baseline
    from common.stats import look_effect

    def summary(beside: list[int], in_view: list[int], extra: bool = False) -> dict:
        collisions = [{"episode": i, "in_view_at_contact": False} for i in beside] + \
                     [{"episode": i, "in_view_at_contact": True} for i in in_view]
        outcomes = [i not in beside + in_view for i in range(8)]
        policies = {"ours": {"outcomes": outcomes}, **({"only_here": {"outcomes": outcomes}} if extra else {})}
        return {"episodes": 8, "looks": ["a", "b", "c", "d"], "policies": policies,
                "collisions": {"ours": collisions, **({"only_here": collisions} if extra else {})}}

    old, new = summary(beside=[1, 6, 7], in_view=[0]), summary(beside=[7], in_view=[0, 3], extra=True)
    paired = against_baseline(new, old)["policies"]
    assert list(paired) == ["ours"] and paired["ours"]["episodes_differing"] == 3
    # By hand: episode i -> look i % 4, layout i // 4.
    by_look = {"success": np.zeros((1, 4, 2)), "beside": np.zeros((1, 4, 2)), "in_view": np.zeros((1, 4, 2))}
    for episode, (kind, change) in {1: ("beside", -1), 6: ("beside", -1), 3: ("in_view", +1)}.items():
        by_look[kind][0, episode % 4, episode // 4] = change
        by_look["success"][0, episode % 4, episode // 4] = -change
    for kind, diff in by_look.items():
        want = look_effect(diff)
        assert paired["ours"][kind]["effect_pts"] == pytest.approx(want["effect_pts"])
        assert paired["ours"][kind]["ci95"] == pytest.approx(want["ci95"])
    assert paired["ours"]["beside"]["effect_pts"] == pytest.approx(-25.0)  # 2 of 8 episodes fewer
    assert paired["ours"]["in_view"]["effect_pts"] == pytest.approx(12.5)
