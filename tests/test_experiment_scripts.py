"""The validation-only comparison scripts of docs/experiments/ read their students' metrics files and
apply their rules as written: checked on metrics files built so that the answer is known (the
students themselves are the stages', tested elsewhere)."""
import json
import runpy
import sys

import numpy as np
import pytest

from stages import ROOT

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


def test_paired_recording_contrasts_the_variants_and_applies_the_rule_only_when_complete(tmp_path, monkeypatch):
    sys.path.insert(0, str(ROOT / "docs" / "experiments"))
    from paired_recording import VARIANTS
    run_dir = tmp_path / "paired"

    def write_variant(variant, twin, extra):
        """Both groups: the twin succeeds in episodes [0, twin), ours in [0, twin + extra); 24 consecutive
        episodes hold each validation look once, so extra = 24 is +25 points in every look (a zero-width interval)."""
        for kd, n in (("infonce", twin + extra), ("none", twin)):
            for seed in (1, 2, 3):
                path = run_dir / variant / f"{variant}_{kd}_s{seed}_metrics.json"
                path.parent.mkdir(parents=True, exist_ok=True)
                hits = [int(i < n) for i in range(EPISODES)]
                path.write_text(json.dumps({"validation": {"training_appearances": {"outcomes": hits},
                                                           "validation_appearances": {"outcomes": hits}}}))

    def summary_after(*variants):
        run_script("paired_recording.py", monkeypatch, "--reproduction", repro, "--run-dir", run_dir, "--variants",
                   *variants, "--draws", "200")
        return json.loads((run_dir / "summary.json").read_text())

    repro = reproduction(tmp_path)
    write_variant("P1-24k", 48, 0)   # no effect; ours 50.0%
    write_variant("P2-24k", 30, 24)  # +25 points; ours 56.2%
    summary = summary_after("P1-24k", "P2-24k")
    assert summary["seeds"] == [1, 2, 3] and not summary["rule"]["complete"]
    k24 = summary["contrasts"]["K at 24,000 images"]
    assert k24["of"] == ["P2-24k", "P1-24k"] and set(summary["contrasts"]) == {"K at 24,000 images"}
    assert k24["validation_appearances"]["effect_pts"] == pytest.approx(25.0)
    assert k24["validation_appearances"]["ci95"] == pytest.approx([25.0, 25.0])
    assert summary["variants"]["P2-24k"]["validation_appearances"]["sr_distilled"] == pytest.approx(100 * 54 / 96)
    assert "Partial (2 of the 4 variants)" in (run_dir / "SUMMARY.md").read_text()
    write_variant("P1-12k", 40, 24)  # +25 at 12,000 images and K = 1: the image count's contrast at K = 1 is -25
    write_variant("P2-12k", 40, 24)
    summary = summary_after(*VARIANTS)
    assert summary["contrasts"]["images at K = 1"]["validation_appearances"]["effect_pts"] == pytest.approx(-25.0)
    assert summary["contrasts"]["K at 12,000 images"]["training_appearances"]["effect_pts"] == pytest.approx(0.0)
    assert summary["rule"]["complete"] and summary["rule"]["recording"] == "K = 2"
    assert "**P2-24k**" in (run_dir / "SUMMARY.md").read_text()
    # The K contrast above 0 but ours 6.2 points below P1-24k (42 against 48 of 96): K = 1 stays; 4.2 below: K = 2.
    for twin, recording in ((18, "K = 1"), (20, "K = 2")):
        write_variant("P2-24k", twin, 24)
        rule = summary_after(*VARIANTS)["rule"]
        assert rule["recording"] == recording and rule["ours_sr_loss_pts"] == pytest.approx(100 * (24 - twin) / 96)
    # No effect of K at 24,000 images (the interval at 0): K = 1 whatever ours' SR.
    write_variant("P2-24k", 72, 0)
    rule = summary_after(*VARIANTS)["rule"]
    assert (rule["k_contrast_above_zero"], rule["recording"]) == (False, "K = 1")


@pytest.mark.parametrize("name", ["student_limits.py", "published_tuning.py", "recipe_recheck.py", "paired_recording.py"])
def test_a_missing_reproduction_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys, name):
    with pytest.raises(SystemExit) as exit_:
        run_script(name, monkeypatch, "--reproduction", tmp_path / "nowhere", "--run-dir", tmp_path / "run")
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and len(err.strip().splitlines()) == 1
    assert err.startswith("error: --reproduction ") and "teacher.pt missing" in err
