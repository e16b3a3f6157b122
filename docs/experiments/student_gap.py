"""What the front-camera student lacks: memory, on-policy data or steps, chosen on validation looks
(docs/experiments/student_gap.md, whose design this runs unchanged)

    python docs/experiments/student_gap.py --reproduction runs/cpu                  # every point, phase 3's last
    python docs/experiments/student_gap.py --reproduction runs/cpu --points D T10   # some of them now

At every point ours (`--kd infonce`) and its imitation-only twin (`--kd none`), the cpu preset with the point's
flags, seeds 1 and 2, each distilled from the reproduction's seed-1 teacher on the reproduction's recording,
with closed-loop validation only (validation_points.py: 96 validation layouts in the training looks, the same
96 in 24 validation looks). The students the record lacks train as one stage graph
(validation_points.train_students: --jobs at once, or as submitit jobs). Each one's validation outcomes, minutes
and commit then go into the record (--record, committed: results/student_gap.json); one that finished in a killed
run goes in on the next. A student in the record is never trained again. Writes summary.json and SUMMARY.md in
--run-dir, and the design's rule once every phase-1 point has run. Once phases 1 and 2 have run, phase 3's point (`phase3`) is the best two of them combined (best_pair,
combine), and the final rule is applied to every point of phases 1-3 once they have all run. Phase 4's two points
(PHASE4) add a cosine learning-rate schedule; once both have run, its rule is applied to every point run so far.
Phase 5's two points (PHASE5) change one lever of the preset (`stateful-cosine`): once both have run, its rule is
applied to every point, with the preset the point to beat. Phase 6's two (PHASE6) halve phase 5's pick, whose
reference run was over the budget; its rule is phase 5's with the calibrated estimate (calibrated_minutes).
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from validation_points import (ROOT, PlannedStudent, in_record, link, pick, point_students, record_of,  # noqa: E402
                               student_name, study_dirs, study_parser, summarise, table, train_students)

from common.cli import user_error  # noqa: E402
from train_student import WINDOWED_CPU_RECIPE  # noqa: E402
from common.io import atomic_write_bytes, atomic_write_json, provenance  # noqa: E402

# phase 1's points in the design's running order: point -> train_student.py flags
PHASE1 = {"D": [], "T10": ["--window", "10"], "dagger-4x32": ["--dagger-rounds", "4", "--dagger-episodes", "32"],
          "epochs-2": ["--epochs", "2"], "T20": ["--window", "20"], "epochs-4": ["--epochs", "4"],
          "dagger-8x32": ["--dagger-rounds", "8", "--dagger-episodes", "32"]}
# phase 2's built points (student_gap.md fixes their flags): the LSTM state over the episode, trained on 8 streams
# of 20-frame chunks (160 frames a step, as D's 32 windows of 5) for 5 passes (about D's 752 offline steps)
PHASE2 = {"stateful": ["--memory", "episode", "--sequence-length", "20", "--batch-size", "8", "--epochs", "5"]}
POINTS = {**PHASE1, **PHASE2}
PHASE3 = "phase3"  # the best two points of phases 1 and 2, combined (combine): known once both phases have run
# phase 4 (student_gap.md fixes it): both learning rates along a half cosine to zero over every step, at D and stateful
PHASE4 = {"D-cosine": ["--lr-schedule", "cosine"], "stateful-cosine": [*PHASE2["stateful"], "--lr-schedule", "cosine"]}
# phase 5 (student_gap.md fixes it): the preset (stateful-cosine) with more on-policy data, or twice its passes
PHASE5 = {"sc-dagger-4x32": [*PHASE4["stateful-cosine"], "--dagger-rounds", "4", "--dagger-episodes", "32"],
          "sc-epochs-10": [*PHASE4["stateful-cosine"], "--epochs", "10"]}  # the last --epochs wins
# phase 6 (student_gap.md fixes it): sc-dagger-4x32's 128 DAgger episodes halved, by rounds or by episodes a round
PHASE6 = {"sc-dagger-4x16": [*PHASE4["stateful-cosine"], "--dagger-rounds", "4", "--dagger-episodes", "16"],
          "sc-dagger-2x32": [*PHASE4["stateful-cosine"], "--dagger-rounds", "2", "--dagger-episodes", "32"]}
LATER = {**PHASE4, **PHASE5, **PHASE6}  # the points after phase 3, in their order
PRESET = "stateful-cosine"  # phase 4's adopted point, the cpu preset since 2929eb3: the point phase 5 must beat
D_VALUES = {"--epochs": 1, "--dagger-rounds": 2, "--dagger-episodes": 16, "--window": 5}  # the flags' values at D
DEFAULT = "D"
# The cpu preset's student when this design was fixed (D); phase 4's pick has since become the preset, so every
# point's flags apply on top of these, and each point trains what it trained then
D_PRESET = WINDOWED_CPU_RECIPE
MARGIN = 5.0  # points of ours' validation-look SR the pick must gain over D
TIE = 0.5  # points within which two points tie (the fewer student minutes wins)
BUDGET_MINUTES = 60.0  # make reproduce alone with the pick
# make reproduce's cost at d46bd55 (docs/benchmarks.md, alone): 44.8 minutes, its student stages 32% of it, its
# evaluations 8.1 minutes
REPRODUCE_OTHER_MINUTES, REPRODUCE_STUDENT_MINUTES, REPRODUCE_EVALUATION_MINUTES = 30.5, 14.3, 8.1
# Phase 6's calibration: two reproductions' student-stage minutes, measured (2929eb3 at the preset, 594f2c0 at
# sc-dagger-4x32), the other stages d46bd55's without its evaluations, and the evaluations 594f2c0's (the longest)
MEASURED_STUDENT_MINUTES = {PRESET: 19.6, "sc-dagger-4x32": 31.3}
OTHER_MINUTES_WITHOUT_EVALUATIONS = REPRODUCE_OTHER_MINUTES - REPRODUCE_EVALUATION_MINUTES
EVALUATION_MINUTES = 10.5


def mean_minutes(row: dict) -> float:
    return sum(row["student_minutes"].values()) / len(row["student_minutes"])


def reproduce_minutes(row: dict, default_row: dict) -> float:
    """make reproduce's estimated minutes alone with a point's students: the other stages as measured, the
    student stages scaled by the point's mean student minutes over D's (both from the record)."""
    return REPRODUCE_OTHER_MINUTES + REPRODUCE_STUDENT_MINUTES * mean_minutes(row) / mean_minutes(default_row)


def calibrated_minutes(rows: dict) -> dict:
    """Phase 6's estimate for every row: its student stages are the point's mean validation-student minutes times
    the mean ratio, at the reproduced points, of their reproduction's student minutes to their validation students'
    mean (needs those points' rows)."""
    ratio = sum(m / mean_minutes(rows[k]) for k, m in MEASURED_STUDENT_MINUTES.items()) / len(MEASURED_STUDENT_MINUTES)
    return {k: OTHER_MINUTES_WITHOUT_EVALUATIONS + ratio * mean_minutes(r) + EVALUATION_MINUTES for k, r in rows.items()}


def combine(a: list[str], b: list[str]) -> list[str]:
    """Phase 3's flags: the union of two points' flags; a flag both change takes the product of their factors over
    D's value (`--epochs 5` with `--epochs 2`: 10)."""
    first, second = dict(zip(a[::2], a[1::2])), dict(zip(b[::2], b[1::2]))
    merged = {**first, **second}
    for flag in set(first) & set(second):
        if flag not in D_VALUES and first[flag] != second[flag]:
            raise ValueError(f"{flag}: {first[flag]} and {second[flag]} do not combine")
        if flag in D_VALUES:
            d = D_VALUES[flag]
            merged[flag] = str(round(d * (float(first[flag]) / d) * (float(second[flag]) / d)))
    return [x for flag, value in merged.items() for x in (flag, value)]


def combines(a: list[str], b: list[str]) -> bool:
    """A window point does not combine with the stateful one, which has no window."""
    return not ({"--window", "--memory"} <= set(a[::2]) | set(b[::2]))


def best_pair(rows: dict, estimates: dict) -> tuple[str, str] | None:
    """Phase 3's two points: the rule's pick applied twice among the phase-1 and phase-2 points other than D whose
    effect is above zero and whose estimate is within the budget (the second one combining with the first)."""
    within = {k: r for k, r in rows.items() if k in POINTS and k != DEFAULT and estimates[k] <= BUDGET_MINUTES}
    first = pick(within, TIE)
    second = pick({k: r for k, r in within.items() if k != first and combines(POINTS[first], POINTS[k])}, TIE) \
        if first else None
    return (first, second) if second else None


def prepare(reproduction: Path, point_dir: Path) -> None:
    """A point's run directory: the reproduction's recording, expert and seed-1 teacher, linked."""
    point_dir.mkdir(parents=True, exist_ok=True)
    for name in ("data", "expert.pt", "teacher.pt"):
        link(point_dir / name, reproduction / name)


def main() -> None:
    parser = study_parser(__doc__, "runs/student_gap", graph=True)
    parser.add_argument("--points", nargs="+", default=None,
                        help="which points to run now, in the design's order (default: all, phase 1's first); the "
                             "phase-1 rule is applied once every phase-1 point has run")
    parser.add_argument("--pair", nargs=2, default=None, metavar="POINT",
                        help="phase 3's two points, named before phases 1 and 2 have all run (where the points still "
                             "to run cannot be picked: over the budget); once all have run, the rule's pair must be it")
    parser.add_argument("--record", default="results/student_gap.json",
                        help="the committed record of every trained student's validation outcomes")
    opts, reproduction, run_dir, logs = study_dirs(parser)
    unknown = [p for p in [*(opts.points or []), *(opts.pair or [])]
               if p not in [*POINTS, PHASE3, *LATER]]
    if unknown:
        user_error(f"--points {' '.join(unknown)}: phase 1 has {', '.join(PHASE1)}; phase 2 {', '.join(PHASE2)}; "
                   f"phase 3 {PHASE3}; phase 4 {', '.join(PHASE4)}; phase 5 {', '.join(PHASE5)}; "
                   f"phase 6 {', '.join(PHASE6)}")
    record_path = ROOT / opts.record
    record = record_of(record_path)
    rows, asked = {}, opts.points or [*POINTS, PHASE3, *LATER]

    def train(points: dict) -> None:
        """Every student of these points that the record lacks, as one stage graph (--jobs at once)."""
        planned = []
        for point, flags in points.items():
            if not in_record(record, point, opts.seeds):
                prepare(reproduction, run_dir / point)
                planned += [PlannedStudent(run_dir / point, student_name(point, kd, seed), seed, kd, [*D_PRESET, *flags])
                            for kd in ("infonce", "none") for seed in opts.seeds
                            if student_name(point, kd, seed) not in record["students"]]
        train_students(planned, run_dir, opts, "student_gap")

    def run_point(point: str, flags: list[str]) -> dict:
        point_dir = run_dir / point
        ours, base, minutes = point_students(record, record_path, point, [*D_PRESET, *flags], opts.seeds,
                                             lambda d=point_dir: prepare(reproduction, d), point_dir, logs,
                                             opts.device, "student_gap")
        return {**summarise(ours, base, opts.draws), "student_minutes": minutes, "flags": flags}

    # phase 3's students wait for phases 1 and 2
    train({p: f for p, f in {**POINTS, **LATER}.items() if p in asked})
    for point, flags in POINTS.items():  # the rows asked for now, and every one the record already holds
        if point in asked or in_record(record, point, opts.seeds):
            rows[point] = run_point(point, flags)
    def estimate() -> dict:  # make reproduce's minutes with each point's students (needs D's row)
        return {k: reproduce_minutes(r, rows[DEFAULT]) for k, r in rows.items()} if DEFAULT in rows else {}

    pair = best_pair(rows, estimate()) if set(POINTS) <= set(rows) else None  # phase 3 follows from phases 1 and 2
    named = tuple(opts.pair or record.get("phase3_pair") or ())  # a pair named before all had run, kept in the record
    if named and pair and tuple(pair) != named:
        user_error(f"phase 3 was run on {' + '.join(named)}, but the rule's pair is {' + '.join(pair)}: run phase 3 "
                   f"again on it (remove the phase3 students from {record_path})")
    if named and not pair:
        pair = named
        if record.get("phase3_pair") != list(named):
            record["phase3_pair"] = list(named)
            atomic_write_json(record_path, record)
    if pair and (PHASE3 in asked or in_record(record, PHASE3, opts.seeds)):
        train({PHASE3: combine(POINTS[pair[0]], POINTS[pair[1]])})
        rows[PHASE3] = {**run_point(PHASE3, combine(POINTS[pair[0]], POINTS[pair[1]])), "combines": list(pair)}
    for point, flags in LATER.items():
        if point in asked or in_record(record, point, opts.seeds):
            rows[point] = run_point(point, flags)
    done, estimates = set(PHASE1) <= set(rows), estimate()
    def apply_rule(points, bar: str = DEFAULT, cost: dict | None = None) -> dict:
        """The design's rule over `points`: the pick within the budget (by `cost`, default the design's estimate),
        and whether it is adopted (MARGIN over bar)."""
        within = {k: rows[k] for k in points if (cost or estimates)[k] <= BUDGET_MINUTES}
        chosen = pick(within, TIE) if within else None
        gain = (rows[chosen]["validation_appearances"]["sr_distilled"]
                - rows[bar]["validation_appearances"]["sr_distilled"]) if chosen else None
        return {"pick": chosen, "over_budget": sorted(set(points) - set(within)), "bar": bar,
                "gain_over_default_pts": gain, "adopted": bool(chosen and chosen != bar and gain >= MARGIN)}

    rule = {"complete": done, **(apply_rule(PHASE1) if done else {})}  # phase 1's rule, over its points only
    final = apply_rule([k for k in rows if k not in LATER]) if {*POINTS, PHASE3} <= set(rows) else None
    before5 = [k for k in rows if k not in {**PHASE5, **PHASE6}]  # the points of phases 1-4
    phase4 = apply_rule(before5) if set(PHASE4) <= set(rows) else None  # every point run by then
    before6 = [k for k in rows if k not in PHASE6]
    phase5 = apply_rule(before6, PRESET) if {*PHASE5, PRESET} <= set(rows) else None  # the preset's bar
    calibrated = calibrated_minutes(rows) if set(MEASURED_STUDENT_MINUTES) <= set(rows) else {}
    phase6 = apply_rule(list(rows), PRESET, calibrated) if {*PHASE6, *MEASURED_STUDENT_MINUTES} <= set(rows) else None
    summary = {"command": "python " + " ".join(sys.argv), "provenance": provenance(), "seeds": opts.seeds,
               "points": rows, "reproduce_minutes_estimate": estimates, "rule": rule,
               "phase3_pair": list(pair) if pair else None, "phase4_rule": phase4, "phase5_rule": phase5,
               "reproduce_minutes_calibrated": calibrated, "phase6_rule": phase6, "final_rule": final}
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(run_dir / "summary.json", summary)
    lines = table(rows, (phase6 or phase5 or phase4 or final or rule).get("pick") or "")
    lines += ["", "| point | student minutes (each) | make reproduce, estimated minutes | calibrated (phase 6) |",
              "|-|-|-|-|"]
    lines += [f"| {k} | " + " / ".join(f"{m:.1f}" for m in r["student_minutes"].values())
              + (f" | {estimates[k]:.0f}" if k in estimates else " | -")
              + (f" | {calibrated[k]:.1f} |" if k in calibrated else " | - |") for k, r in rows.items()]
    if done:
        verdict = (f"The rule (phase 1): pick {rule['pick'] or 'none'} ({', '.join(rule['over_budget']) or 'no point'} "
                   f"over the {BUDGET_MINUTES:g}-minute budget), {'adopted' if rule['adopted'] else 'not adopted'}"
                   + (f": {rule['gain_over_default_pts']:+.1f} points of ours' validation-look SR over {DEFAULT} "
                      f"(needs >= {MARGIN:g})." if rule["pick"] else "."))
    else:
        verdict = (f"Partial ({len(set(rows) & set(PHASE1))} of the {len(PHASE1)} phase-1 points): the rule is not "
                   f"applied yet.")
    if pair:
        verdict += f" Phase 3 combines {pair[0]} and {pair[1]}: {' '.join(combine(POINTS[pair[0]], POINTS[pair[1]]))}."
    for label, r in (("The final rule (every point of phases 1-3)", final),
                     (f"Phase 4's rule (the {len(before5)} points run so far)", phase4),
                     (f"Phase 5's rule (the {len(before6)} points run so far)", phase5),
                     (f"Phase 6's rule (the {len(rows)} points run so far, the calibrated estimate)", phase6)):
        if r:
            verdict += (f" {label}: pick {r['pick'] or 'none'}, {'adopted' if r['adopted'] else 'not adopted'}"
                        + (f" ({r['gain_over_default_pts']:+.1f} points over {r['bar']})." if r["pick"] else "."))
    text = "\n".join(lines) + f"\n\n{verdict}\n"
    atomic_write_bytes(run_dir / "SUMMARY.md", text.encode())
    print(text)


if __name__ == "__main__":
    main()
