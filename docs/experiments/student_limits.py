"""What limits the student (issue 29): one factor at a time from the cpu default D, on validation only
(docs/experiments/what_limits_the_student.md, whose design this runs unchanged).

    python docs/experiments/student_limits.py --reproduction runs/cpu --run-dir runs/student_limits \
        [--points D init-imagenet ...] [--jobs N | --launcher ...]

Each point trains its distilled (`--kd infonce`) and imitation-only (`--kd none`) students on seeds 1
and 2 with closed-loop validation (validation_points.py: 96 validation layouts in the training
appearances, the same 96 in 24 validation looks) and writes summary.json and SUMMARY.md: per point,
SR and the effect in both groups (the look the unit in the validation looks), ours at the point
minus ours at D in the validation looks (the same episodes, so paired), each student's training
time, and the design's rule applied once every point has run. Points with D's data use the
reproduction's recording and seed 1's teacher; the others record their own data (and `size` trains
its own teacher on it). Finished students and recordings are kept and not redone. The recordings, the teacher
and the students train as one stage graph (validation_points.train_students: --jobs at once, or one submitit job
each). Every student trains the windowed recipe it trained when this ran (WINDOWED_CPU_RECIPE: the cpu preset's
student carries its state over the episode since issue 56).
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from validation_points import (PlannedStudent, Prerequisite, effect, interval, link, student_name,  # noqa: E402
                               study_dirs, study_parser, summarise, table, train_pair, train_students)

from train_student import WINDOWED_CPU_RECIPE  # noqa: E402

from common.io import atomic_write_bytes, atomic_write_json, provenance  # noqa: E402

RECORD = ["collect_expert.py", "--preset", "cpu", "--expert", "planner", "--phases", "record"]
# point: (data: 'D' for the reproduction's or the recording flags of its own, student flags, teacher: 'D' or 'own')
POINTS = {
    "D": ("D", [], "D"),
    "init-imagenet": ("D", ["--encoder", "efficientnet-lite0", "--lr-encoder", "1e-4"], "D"),
    "init-scratch": ("D", ["--encoder", "efficientnet-lite0", "--pretrained", "none"], "D"),
    "size": (["--image-width", "128", "--image-height", "64"], [], "own"),
    "looks-64": (["--train-appearances", "named+proc:60"], [], "D"),
    "poses-2x": (["--train-tuples", "48000"], [], "D"),
    "augment": ("D", ["--augment", "color"], "D"),
    "depth-single": ("D", ["--modality", "depth"], "D"),
}
MARGIN = 5.0  # points of validation-look SR of ours a point must gain over D (the design's rule)
# Points that cannot become the cpu default whatever their SR (what_limits_the_student.md says when each was
# written down): the rule is applied once every other point has run; these are reported wherever measured.
NOT_CANDIDATES = {  # the rule's cost clause, measured before these points' SR:
    "init-imagenet": "by cost: EfficientNet-Lite0, 2.56 s a training step against about 0.2 s (about 50 minutes a student)",
    "init-scratch": "by cost: EfficientNet-Lite0, the same network and cost as init-imagenet",
    # written after its result: the question is the RGB student's, and a depth student is another product
    "depth-single": "a depth student: the diagnostic of the single view's limit, not the RGB student the rule chooses",
}


def prepare(point: str, reproduction: Path, run_dir: Path) -> list[Prerequisite]:
    """The point's run directory, linked to the reproduction's data and teacher where it uses them; -> the stages
    that record its own data and train its own teacher where it has them."""
    data, _, teacher = POINTS[point]
    point_dir = run_dir / point
    point_dir.mkdir(parents=True, exist_ok=True)
    link(point_dir / "expert.pt", reproduction / "expert.pt")
    meta, stages = point_dir / "data" / "train" / "meta.json", []
    if data == "D":
        link(point_dir / "data", reproduction / "data")
    else:  # run whenever a student of the point trains: the recording resumes where an interrupted one stopped
        stages.append(Prerequisite(point_dir, f"collect_{point}", [*RECORD, "--run-dir", str(point_dir), *data], [], [meta]))
    if teacher == "D":
        link(point_dir / "teacher.pt", reproduction / "teacher.pt")
    else:
        config = point_dir / "config_train_teacher.json"  # written when the stage succeeds
        stages.append(Prerequisite(point_dir, f"teacher_{point}", ["train_teacher.py", "--preset", "cpu", "--run-dir",
                                                                   str(point_dir), "--seed", "1"], [meta],
                                   [point_dir / "teacher.pt"], lambda: "trained" if config.is_file() else None, 2))
    return stages


def main() -> None:
    parser = study_parser(__doc__, "runs/student_limits", graph=True)
    parser.add_argument("--points", nargs="+", default=list(POINTS), choices=list(POINTS),
                        help="which points to run now (D is always run: every comparison is against it)")
    opts, reproduction, run_dir, logs = study_dirs(parser)
    points = ["D"] + [p for p in POINTS if p in opts.points and p != "D"]
    summary = {"command": "python " + " ".join(sys.argv), "provenance": provenance(), "seeds": opts.seeds,
               "points": {}}
    flags_of = {point: [*WINDOWED_CPU_RECIPE, *POINTS[point][1]] for point in points}
    train_students([PlannedStudent(run_dir / point, student_name(point, kd, seed), seed, kd, flags_of[point])
                    for point in points for kd in ("infonce", "none") for seed in opts.seeds], run_dir, opts, "limits",
                   prerequisites=[stage for point in points for stage in prepare(point, reproduction, run_dir)])
    ours_at = {}
    for point in points:
        # ours, base: {group: (seeds, episodes)} of the distilled student and its twin (trained above: read here)
        ours, base, minutes = train_pair(run_dir / point, point, opts.seeds, flags_of[point], logs, "limits", opts.device)
        row = summarise(ours, base, opts.draws)
        row["student_minutes"] = minutes
        ours_at[point] = ours
        row["ours_minus_D_validation_looks"] = effect(ours["validation_appearances"], ours_at["D"]["validation_appearances"],
                                                      "validation_appearances", opts.draws) if point != "D" else None
        summary["points"][point] = row
    rows = summary["points"]
    complete = set(rows) >= set(POINTS) - set(NOT_CANDIDATES)
    sr = {k: r["validation_appearances"]["sr_distilled"] for k, r in rows.items() if k not in NOT_CANDIDATES}
    best = max(sr, key=sr.get)
    # The design's rule: of the candidate points, the best by validation-look SR of ours if it
    # beats D by more than MARGIN (a point that records its own data: its recording's cost judged by hand); else D.
    summary["rule"] = {"complete": complete, "best": best, "best_minus_D_pts": sr[best] - sr["D"],
                       "candidate": best if sr[best] - sr["D"] > MARGIN else "D",
                       "not_candidates": NOT_CANDIDATES}
    atomic_write_json(run_dir / "summary.json", summary)
    lines = table(rows, summary["rule"]["candidate"] if complete else "")
    lines += ["", "| point | validation looks: ours minus ours at D (look the unit) | student minutes (each) |", "|-|-|-|"]
    for k, r in rows.items():
        d = r["ours_minus_D_validation_looks"]
        each = " / ".join(f"{m:.1f}" if m is not None else "?" for m in r["student_minutes"].values())
        lines.append(f"| {k} | {interval(d) if d else '(the reference)'} | {each} |")
    eligible = len(POINTS) - len(NOT_CANDIDATES)
    verdict = (f"The rule picks {summary['rule']['candidate']} (best {best}, {sr[best] - sr['D']:+.1f} points over D)."
               if complete else f"Partial ({len(set(rows) - set(NOT_CANDIDATES))} of the {eligible} candidate "
               f"points): the rule is not applied yet; best so far {best}, {sr[best] - sr['D']:+.1f} points over D.")
    verdict += "".join(f"\nNot a candidate: {k} ({why})." for k, why in NOT_CANDIDATES.items())
    text = "\n".join(lines) + f"\n\n{verdict}\n"
    atomic_write_bytes(run_dir / "SUMMARY.md", text.encode())
    print(text)


if __name__ == "__main__":
    main()
