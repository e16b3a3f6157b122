"""The default the main job ships, chosen on validation looks (docs/experiments/default_choice.md, whose
design this runs unchanged)

    python docs/experiments/default_choice.py --reproduction runs/cpu                    # phase 1: the recording
    python docs/experiments/default_choice.py --reproduction runs/cpu --phase encoder    # phase 2: the encoder

Phase 1: nine recordings at the default's 24,000 images, A in {4, 64, 256} training looks x K in {1, 2, 4}
looks per pose (A4-K1 is the reproduction's own); phase 2: three encoders on phase 1's pick. At every
point ours (`--kd infonce`) and its imitation-only twin (`--kd none`), the cpu preset's recipe P, seeds
1 and 2, each distilled from the reproduction's seed-1 teacher, with closed-loop validation only
(validation_points.py: 96 validation layouts in the training looks, the same 96 in 24 validation looks).

Every trained student's validation outcomes, training minutes and commit go into the record
(--record, committed: results/default_choice.json) as soon as it finishes, and a student in the record
is never trained again, so a later session resumes where one stopped (a machine's run directories may
not survive it). The students the record lacks (and the recordings they need) train as one stage graph
(validation_points.train_students: --jobs at once, or one submitit job each), then go into the record.
Writes summary.json and SUMMARY.md in --run-dir: per point SR and effect in both groups (the look the unit
in the validation looks), each student's minutes, and the design's rule once every point of the phase has
run.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from validation_points import (ROOT, PlannedStudent, Prerequisite, in_record, link, pick, point_students,  # noqa: E402
                               record_of, student_name, study_dirs, study_parser, summarise, table, train_students)

from train_student import WINDOWED_CPU_RECIPE  # noqa: E402

from common.cli import user_error  # noqa: E402
from common.io import atomic_write_bytes, atomic_write_json, provenance  # noqa: E402

RECORD = ["collect_expert.py", "--preset", "cpu", "--expert", "planner", "--phases", "record"]
POOLS = {4: "named", 64: "named+proc:60", 256: "named+proc:252"}  # A -> --train-appearances
# phase 1's cells in the design's running order: cell -> (A, K)
CELLS = {"A4-K1": (4, 1), "A4-K2": (4, 2), "A64-K2": (64, 2), "A64-K1": (64, 1), "A256-K2": (256, 2),
         "A64-K4": (64, 4), "A256-K4": (256, 4), "A256-K1": (256, 1), "A4-K4": (4, 4)}
DEFAULT = "A4-K1"  # today's cpu default: the reproduction's own recording, the small CNN
# phase 2's encoders: name -> the students' flags (small_cnn: the cell's own students)
FINETUNE_STAGES = 1  # lite0-tuned's N, fixed by benchmarks/bench_finetune.py (timing only) before it trained:
# N = 1 1.53x a small-CNN student, N = 2 and 3 past 3x (default_choice.md, the amendment)
ENCODERS = {"small_cnn": [], "lite0-frozen": ["--encoder", "efficientnet-lite0", "--freeze-encoder"],
            "lite0-tuned": ["--encoder", "efficientnet-lite0", "--finetune-stages", str(FINETUNE_STAGES),
                            "--lr-encoder", "1e-4"]}
# Every student of the comparison in the memory layout its first students trained in (NCHW): the cpu preset's
# NHWC (issue 46, after the design) sums in another order, so it would mix two arithmetics in one comparison; and
# in the windowed recipe they trained (the cpu preset's student carries its state over the episode since issue 56).
LAYOUT = ["--no-channels-last", *WINDOWED_CPU_RECIPE]
MARGIN = 5.0  # points of ours' validation-look SR the final pick must gain over today's default
TIE = 0.5  # points within which two points tie (the cheaper wins)
BUDGET_MINUTES = 100.0  # make reproduce alone with the pick
# make reproduce's cost model (results/cpu.json at cff31db, alone): 3 teachers, the evaluations, the export,
# the collect stage, and its students: the key pair on 3 seeds plus seed 1's other rows (about 1.6 key
# students' time: depth single, blind, frozen ImageNet)
REPRODUCE_FIXED_MINUTES = 3 * 15.0 + 20.0 + 2.0 + 2.5
REPRODUCE_STUDENTS = 6 + 1.6
# A student's minutes alone, by encoder (benchmarks/bench_finetune.py on the pick's recording, the machine otherwise
# idle): the budget check's figure where measured; the record's minutes were taken beside tests and benchmarks
ALONE_STUDENT_MINUTES: dict[str, float] = {"small_cnn": 2.952, "lite0-tuned": 4.527}  # bench_finetune, A64-K2, 2026-12-22


def prepare_cell(cell: str, reproduction: Path, cell_dir: Path) -> list[Prerequisite]:
    """The cell's run directory, linked to the teacher (and the data, for the reproduction's own cell); -> the stage
    that records its data otherwise (run whenever a student of the cell trains: a recording resumes itself)."""
    cell_dir.mkdir(parents=True, exist_ok=True)
    link(cell_dir / "expert.pt", reproduction / "expert.pt")
    link(cell_dir / "teacher.pt", reproduction / "teacher.pt")
    if cell == DEFAULT:
        link(cell_dir / "data", reproduction / "data")
        return []
    a, k = CELLS[cell]
    return [Prerequisite(cell_dir, f"collect_{cell}", [*RECORD, "--run-dir", str(cell_dir), "--train-appearances",
                         POOLS[a], "--appearances-per-episode", str(k)], [], [cell_dir / "data" / "train" / "meta.json"])]


def reproduce_minutes(row: dict, encoder: str, alone: dict[str, float]) -> float:
    """make reproduce's estimated minutes alone with a point's students (the cost model above): a student's
    minutes alone where the benchmark measured its encoder (`alone`), else the mean of the point's recorded ones."""
    minutes = list(row["student_minutes"].values())
    student = alone.get(encoder, sum(minutes) / len(minutes))
    return REPRODUCE_FIXED_MINUTES + REPRODUCE_STUDENTS * student


def final_rule(rows: dict, chosen: str | None, default_row: dict, estimates: dict[str, float]) -> dict:
    """Whether the phase's pick replaces today's default: >= MARGIN points of ours' validation-look SR over
    it and make reproduce estimated (`estimates`, by point) within BUDGET_MINUTES."""
    if chosen is None:
        return {"pick": None, "adopted": False,
                "why": "no point within the budget has a validation-look effect above zero"}
    gain = rows[chosen]["validation_appearances"]["sr_distilled"] - default_row["validation_appearances"]["sr_distilled"]
    minutes = estimates[chosen]
    adopted = gain >= MARGIN and minutes <= BUDGET_MINUTES
    return {"pick": chosen, "gain_over_default_pts": gain, "reproduce_minutes_estimate": minutes, "adopted": adopted,
            "why": f"{gain:+.1f} points of ours' validation-look SR over {DEFAULT} (needs >= {MARGIN:g}); make "
                   f"reproduce about {minutes:.0f} minutes (needs <= {BUDGET_MINUTES:g})"}


def main() -> None:
    parser = study_parser(__doc__, "runs/default_choice", graph=True)
    parser.add_argument("--phase", default="recording", choices=["recording", "encoder"],
                        help="phase 1 (the nine recordings) or phase 2 (the encoders on phase 1's pick)")
    parser.add_argument("--points", nargs="+", default=None,
                        help="which points of the phase to run now, in the design's order (default: all); the rule "
                             "is applied only once every point has run")
    parser.add_argument("--record", default="results/default_choice.json",
                        help="the committed record of every trained student's validation outcomes")
    parser.add_argument("--record-minutes-only", action="store_true",
                        help="the budget check from the record's minutes alone, not ALONE_STUDENT_MINUTES (the bench's)")
    opts, reproduction, run_dir, logs = study_dirs(parser)
    alone = {} if opts.record_minutes_only else ALONE_STUDENT_MINUTES
    record_path = ROOT / opts.record
    record = record_of(record_path)
    every = list(CELLS) if opts.phase == "recording" else list(ENCODERS)
    unknown = [p for p in opts.points or [] if p not in every]
    if unknown:
        user_error(f"--points {' '.join(unknown)}: phase {opts.phase} has {', '.join(every)}")
    summary = {"command": "python " + " ".join(sys.argv), "provenance": provenance(), "seeds": opts.seeds,
               "phase": opts.phase, "points": {}}

    def train(points: dict[str, tuple[str, list[str]]]) -> None:  # point -> (its cell, flags): what the record lacks
        planned, recordings = [], []
        for point, (cell, flags) in points.items():
            if not in_record(record, point, opts.seeds):
                recordings += prepare_cell(cell, reproduction, run_dir / cell)
                planned += [PlannedStudent(run_dir / cell, student_name(point, kd, seed), seed, kd, flags)
                            for kd in ("infonce", "none") for seed in opts.seeds
                            if student_name(point, kd, seed) not in record["students"]]
        train_students(planned, run_dir, opts, "default_choice", prerequisites=recordings)

    if opts.phase == "recording":  # the students of the cells asked for, as one stage graph; recorded below
        train({cell: (cell, LAYOUT) for cell in CELLS if cell in (opts.points or CELLS)})
    cells = {}
    for cell in CELLS:  # phase 1's rows: those asked for now, and every one the record already holds
        asked = opts.phase == "recording" and cell in (opts.points or CELLS)
        if asked or in_record(record, cell, opts.seeds):
            cell_dir = run_dir / cell
            ours, base, minutes = point_students(
                record, record_path, cell, LAYOUT, opts.seeds, lambda c=cell, d=cell_dir: prepare_cell(c, reproduction, d),
                cell_dir, logs, opts.device, "default_choice")
            cells[cell] = {**summarise(ours, base, opts.draws), "student_minutes": minutes}
    recording_done = set(cells) == set(CELLS)
    recording_pick = pick(cells, TIE) if recording_done else None
    if opts.phase == "recording":
        rows, done = cells, recording_done
    else:
        if not recording_done:
            user_error(f"--phase encoder: phase 1 has run {len(cells)} of its {len(CELLS)} cells "
                       f"({', '.join(c for c in CELLS if c not in cells)} missing): run phase 1 first")
        base_cell = recording_pick or DEFAULT
        rows = {"small_cnn": cells[base_cell]}
        train({f"{base_cell}-{e}": (base_cell, [*LAYOUT, *ENCODERS[e]]) for e in list(ENCODERS)[1:]
               if e in (opts.points or ENCODERS)})  # the encoders asked for, as one stage graph; recorded below
        for encoder in list(ENCODERS)[1:]:
            point, cell_dir = f"{base_cell}-{encoder}", run_dir / base_cell
            if not (encoder in (opts.points or ENCODERS) or in_record(record, point, opts.seeds)):
                continue
            if encoder == "lite0-tuned" and FINETUNE_STAGES is None and not in_record(record, point, opts.seeds):
                user_error("--phase encoder: lite0-tuned's number of fine-tuned stages is not fixed yet "
                           "(default_choice.md: benchmarks/bench_finetune.py first); run --points lite0-frozen")
            ours, base, minutes = point_students(
                record, record_path, point, [*LAYOUT, *ENCODERS[encoder]], opts.seeds,
                lambda c=base_cell, d=cell_dir: prepare_cell(c, reproduction, d), cell_dir, logs, opts.device,
                "default_choice")
            rows[encoder] = {**summarise(ours, base, opts.draws), "student_minutes": minutes}
        summary["recording"] = base_cell
        done = set(rows) == set(ENCODERS)
    summary["points"] = rows
    # Which teachers distilled the students read here (a session on another machine retrains the reproduction's
    # teacher by the same recipe and seed, not to the same bits): each fingerprint with its students.
    summary["teachers"] = {}
    for name, entry in record["students"].items():
        if "_infonce_" in name:
            summary["teachers"].setdefault(entry.get("teacher_sha256", "unrecorded"), []).append(name)
    chosen = pick(rows, TIE) if done else None
    # make reproduce's estimated minutes with each point's students (a phase-1 point's encoder is the small CNN)
    estimates = {k: reproduce_minutes(r, k if opts.phase == "encoder" else "small_cnn", alone) for k, r in rows.items()}
    rule = {"complete": done}
    if done:  # the final pick among the points within the budget (default_choice.md: the amendment before phase 2)
        within = {k: r for k, r in rows.items() if estimates[k] <= BUDGET_MINUTES}
        rule.update(phase_pick=chosen, over_budget=sorted(set(rows) - set(within)),
                    **final_rule(rows, pick(within, TIE) if within else None, cells[DEFAULT], estimates))  # A4-K1 has run
    summary["rule"] = rule
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(run_dir / f"summary_{opts.phase}.json", summary)
    lines = table(rows, chosen or "")
    lines += ["", "| point | student minutes (each) | make reproduce, estimated minutes |", "|-|-|-|"]
    lines += [f"| {k} | " + " / ".join(f"{m:.1f}" for m in r["student_minutes"].values())
              + f" | {estimates[k]:.0f} |" for k, r in rows.items()]
    if done:
        verdict = (f"The rule (phase {opts.phase}): pick {chosen or 'none'}; within the budget "
                   f"{rule['pick'] or 'none'} ({', '.join(rule['over_budget']) or 'no point'} over it), "
                   f"{'adopted' if rule['adopted'] else 'not adopted'}: {rule['why']}.")
    else:
        verdict = f"Partial ({len(rows)} of the {len(every)} points): the rule is not applied yet."
    text = "\n".join(lines) + f"\n\n{verdict}\n"
    atomic_write_bytes(run_dir / f"SUMMARY_{opts.phase}.md", text.encode())
    print(text)


if __name__ == "__main__":
    main()
