"""What the validation-only comparisons in docs/experiments/ share: train a point's distilled and
imitation-only students with closed-loop validation, read their outcomes, and summarise them with the
look as the unit. Used by recipe_recheck.py (issue 28), student_limits.py (issue 29), published_tuning.py
(issue 30) and default_choice.py (issue 45).

Every student runs `train_student.py --validation-episodes 96 --validation-appearances 24`: 96
validation layouts in the training appearances, and the same 96 layouts in 24 validation looks
(episode i in look i mod 24, so 4 layouts per look). A student whose metrics file exists is not
retrained (the file is the record); an interrupted one starts again.

Every comparison trains the students it needs as one stage graph (train_students: common/runner.py's, as
reproduce.py's and study.py's stages), after the recordings and teachers they read (Prerequisite), --jobs at once
or one submitit job each (--launcher); train_student and train_pair then read what trained (and would train one
that is still missing, alone).
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
from common.cli import OneLineParser, positive, user_error  # noqa: E402
from common.io import atomic_write_json, provenance  # noqa: E402
from common.runner import StageRunner, add_launcher_flags, check_launcher, default_jobs, make_executor  # noqa: E402
from common.stats import look_effect, paired_effect  # noqa: E402

VALIDATION = ["--validation-episodes", "96", "--validation-appearances", "24"]
VALIDATION_LOOKS = 24
GROUPS = ("training_appearances", "validation_appearances")
EFFECT_KEYS = ("effect_pts", "ci95", "p_value", "min_detectable_effect_pts", "episodes", "seeds")


def study_parser(doc: str, run_dir: str, graph: bool = False) -> argparse.ArgumentParser:
    """The flags every validation-only comparison takes (a bad value: one line, exit 2); a script adds its own before
    study_dirs. graph: its students train as one stage graph (train_students), with --jobs and --launcher."""
    parser = OneLineParser(description=doc.split("\n\n")[0])
    parser.add_argument("--reproduction", default="runs/cpu", help="a finished make reproduce run directory")
    parser.add_argument("--run-dir", default=run_dir, help="where the comparison's recordings, students and summary go")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2], help="training seeds (the replicates)")
    parser.add_argument("--draws", type=int, default=4000, help="bootstrap draws")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda", "auto"],
                        help="where every student trains (train_student.py --device; the cpu preset's is cpu)")
    if graph:
        parser.add_argument("--jobs", type=positive(int), default=default_jobs(),
                            help="students trained at once (default: the cores this process may use, halved: each "
                                 "trains on 2 torch threads, so no result depends on it; as reproduce.py)")
        add_launcher_flags(parser)
    return parser


def study_dirs(parser: argparse.ArgumentParser):
    """(opts, the reproduction, the run directory, its logs/): the reproduction must hold a teacher and data."""
    opts = parser.parse_args()
    if hasattr(opts, "launcher"):
        check_launcher(parser, opts)
    reproduction, run_dir = (ROOT / opts.reproduction).resolve(), ROOT / opts.run_dir
    for needed in (reproduction / "teacher.pt", reproduction / "data" / "train" / "meta.json"):
        if not needed.is_file():
            user_error(f"--reproduction {opts.reproduction}: {needed} missing (run make reproduce first, or name a "
                       "finished reproduction's run directory)")
    logs = run_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    return opts, reproduction, run_dir, logs


def run(cmd: list[str], log: Path, tag: str) -> None:
    """One stage command, its output appended to `log`; a failure stops the study, naming the log."""
    print(f"[{tag}]", " ".join(cmd), flush=True)
    with open(log, "a") as f:
        if subprocess.run(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT).returncode:
            raise SystemExit(f"[{tag}] failed: {' '.join(cmd)} (log: {log})")


def link(path: Path, target: Path) -> None:
    """path -> target (relative), once; nothing where the target does not exist (the planner has no expert.pt)."""
    if target.exists() and not os.path.lexists(path):
        path.symlink_to(os.path.relpath(target, path.parent))


def student_argv(run_dir: Path, name: str, seed: int, kd: str, flags: list[str], device: str = "cpu",
                 preset: str = "cpu") -> list[str]:
    """train_student.py's command line for one student of a comparison, with closed-loop validation."""
    return ["train_student.py", "--preset", preset, "--run-dir", str(run_dir), "--seed", str(seed), "--kd", kd,
            "--name", name, "--device", device, *VALIDATION, *flags]


def train_student(run_dir: Path, name: str, seed: int, kd: str, flags: list[str], logs: Path, tag: str,
                  device: str = "cpu") -> dict:
    """Trains one student (unless its metrics file exists) on `device` and returns its validation
    outcomes: {group: (episodes,) float array of 0/1}."""
    metrics = run_dir / f"{name}_metrics.json"
    if not metrics.is_file():
        run([sys.executable, *student_argv(run_dir, name, seed, kd, flags, device)], logs / f"{name}.log", tag)
    return outcomes_of(metrics)


def outcomes_of(metrics: Path) -> dict:
    """A trained student's validation outcomes from its metrics file: {group: (episodes,) float array of 0/1}."""
    v = json.loads(metrics.read_text())["validation"]
    return {g: np.array(v[g]["outcomes"], dtype=np.float64) for g in GROUPS}


@dataclasses.dataclass
class PlannedStudent:
    point_dir: Path  # holds (links to) its recording and teacher
    name: str
    seed: int
    kd: str
    flags: list[str]


@dataclasses.dataclass
class Prerequisite:
    """A stage a point's students need first (its own recording, its own teacher): planned only where one of the
    point's students is to train; `done` says why it need not run (None: run it; a recording resumes itself)."""
    point_dir: Path
    label: str
    argv: list[str]
    inputs: list[Path]
    outputs: list[Path]
    done: object = lambda: None
    threads: int | None = None


def train_students(students: list[PlannedStudent], run_dir: Path, opts, tag: str, preset: str = "cpu",
                   prerequisites: list[Prerequisite] = ()) -> None:
    """The students whose metrics files are missing, as one stage graph (common/runner.py): each a stage that reads
    its point's recording and teacher and writes its metrics, --jobs at once (none reads another's outputs) or one
    submitit job each (--launcher), after the prerequisites that write them (a point's recording or teacher); the
    output of each in run_dir/logs/<name>.log. Each student's minutes go into <name>_minutes.json beside its
    metrics as it finishes, and once the graph is done, with the students that ran beside it (its minutes are then
    not its own alone); its cost (start, end, threads) into run_dir/students_cost.json. The graph holds run_dir
    while it runs (a second runner there is refused); a failed stage stops what reads its outputs, and the study
    once the others are done."""
    todo = [s for s in students if not (s.point_dir / f"{s.name}_metrics.json").is_file()]
    if not todo:
        return
    cost_path = run_dir / "students_cost.json"
    runner = StageRunner(run_dir, [], cost_file=cost_path.name, tag=tag, jobs=opts.jobs,
                         executor=make_executor(opts, run_dir))
    needed = {s.point_dir.resolve() for s in todo}
    for p in prerequisites:
        if p.point_dir.resolve() in needed:
            runner.command(p.label, p.argv, inputs=p.inputs, outputs=p.outputs, done=p.done, threads=p.threads)
    for s in todo:
        runner.command(s.name, student_argv(s.point_dir, s.name, s.seed, s.kd, s.flags, opts.device, preset),
                       inputs=[s.point_dir / "data" / "train" / "meta.json"]
                       + ([s.point_dir / "teacher.pt"] if s.kd == "infonce" else []),
                       outputs=[s.point_dir / f"{s.name}_metrics.json"], done=lambda: None, threads=2)
    point_dirs = {s.name: s.point_dir for s in todo}

    def finished(cost: dict) -> None:  # as each student ends, so that a killed study keeps what finished
        if cost["stage"] in point_dirs:
            atomic_write_json(point_dirs[cost["stage"]] / f"{cost['stage']}_minutes.json",
                              {"minutes": cost["wall_s"] / 60})
    try:
        runner.run(finished)
    finally:
        ran = [c for c in runner.stages if "start_s" in c]  # "beside": whose time overlapped each one's
        for cost in (c for c in ran if c["stage"] in point_dirs):
            atomic_write_json(point_dirs[cost["stage"]] / f"{cost['stage']}_minutes.json",
                              {"minutes": cost["wall_s"] / 60, **({"beside": cost["beside"]} if "beside" in cost else {})})
        earlier = {c["stage"]: c for c in (json.loads(cost_path.read_text()) if cost_path.is_file() else {}).get("stages", [])}
        atomic_write_json(cost_path, {"stages": list({**earlier, **{c["stage"]: c for c in ran}}.values())})
        runner.lock.close()  # the run directory is free again


def student_name(point: str, kd: str, seed: int) -> str:
    return f"{point}_{kd}_s{seed}"


def train_pair(point_dir: Path, point: str, seeds: list[int], flags: list[str], logs: Path, tag: str,
               device: str = "cpu") -> tuple[dict, dict, dict]:
    """A point's distilled and imitation-only students, `{point}_{infonce,none}_s{seed}`, trained where
    their metrics files are missing. Returns (ours, the twin: {group: (seeds, episodes)}, each student's
    training minutes: measured once, when it was trained, and kept beside it; None where it never was)."""
    students, minutes = {}, {}
    for kd in ("infonce", "none"):
        students[kd] = []
        for seed in seeds:
            name = student_name(point, kd, seed)
            started, fresh = time.time(), not (point_dir / f"{name}_metrics.json").is_file()
            students[kd].append(train_student(point_dir, name, seed, kd, flags, logs, tag, device))
            timing = point_dir / f"{name}_minutes.json"
            if fresh:
                atomic_write_json(timing, {"minutes": (time.time() - started) / 60})
            minutes[name] = json.loads(timing.read_text())["minutes"] if timing.is_file() else None
    return stack_seeds(students["infonce"]), stack_seeds(students["none"]), minutes


def stack_seeds(per_seed: list[dict]) -> dict:
    """[{group: (episodes,)} per seed] -> {group: (seeds, episodes)}."""
    return {g: np.stack([o[g] for o in per_seed]) for g in GROUPS}


def effect(a: np.ndarray, b: np.ndarray, group: str, draws: int, looks: int = VALIDATION_LOOKS) -> dict:
    """a - b for outcomes (seeds, episodes) on the same episodes: in the validation looks with the look
    as the unit (seeds x looks x layouts; episode i in look i mod `looks`), in the training appearances with the
    layout as the unit."""
    diff = a - b
    if group == "validation_appearances":
        by_look = diff.reshape(len(diff), -1, looks).transpose(0, 2, 1)  # (S, looks, layouts)
        e = look_effect(by_look, draws)
    else:
        e = paired_effect(diff, draws)
    return {k: e[k] for k in EFFECT_KEYS}


def summarise(ours: dict, base: dict, draws: int) -> dict:
    """One point's row. ours, base: {group: (seeds, episodes)} of the distilled and imitation-only students."""
    row = {}
    for group in GROUPS:
        row[group] = {"sr_distilled_per_seed": [100 * float(x) for x in ours[group].mean(axis=1)],
                      "sr_imitation_per_seed": [100 * float(x) for x in base[group].mean(axis=1)],
                      "sr_distilled": 100 * float(ours[group].mean()), "sr_imitation": 100 * float(base[group].mean()),
                      "effect": effect(ours[group], base[group], group, draws)}
    return row


def interval(e: dict) -> str:
    return f"{e['effect_pts']:+.1f} [{e['ci95'][0]:+.1f}, {e['ci95'][1]:+.1f}]"


def table(rows: dict, chosen: str) -> list[str]:
    """Markdown: per point, SR per seed of both students and the effect, in both groups; `chosen` in bold."""
    lines = ["| point | training appearances: distilled | imitation only | effect | validation looks: distilled | "
             "imitation only | effect (look the unit) |", "|-|-|-|-|-|-|-|"]
    for k, row in rows.items():
        cells = []
        for group in GROUPS:
            g = row[group]
            cells += [" / ".join(f"{x:.0f}" for x in g["sr_distilled_per_seed"]),
                      " / ".join(f"{x:.0f}" for x in g["sr_imitation_per_seed"]), interval(g["effect"])]
        lines.append(f"| {'**' + k + '**' if k == chosen else k} | " + " | ".join(cells) + " |")
    return lines


# ----------------------------------------------------------------------------------------------
# A comparison's record of trained students (default_choice.py, student_gap.py)
# ----------------------------------------------------------------------------------------------
def record_of(path: Path) -> dict:
    """A comparison's committed record (default_choice.py, student_gap.py): {'students': {name: {'outcomes':
    {group: [0/1]}, 'minutes', 'commit', 'flags', 'teacher_sha256'}}}; a student in it is never trained again."""
    if not path.is_file():
        return {"students": {}}
    try:
        record = json.loads(path.read_text())
        assert isinstance(record["students"], dict)
    except (ValueError, KeyError, AssertionError, TypeError):
        user_error(f"--record {path}: not a comparison's record (expected JSON with a 'students' object)")
    return record


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def point_names(point: str, seeds: list[int]) -> list[str]:
    """The students of a point: ours and its twin on every seed."""
    return [student_name(point, kd, seed) for kd in ("infonce", "none") for seed in seeds]


def in_record(record: dict, point: str, seeds: list[int]) -> bool:
    """Whether every student of the point is in the record (nothing left to train)."""
    return all(name in record["students"] for name in point_names(point, seeds))


def point_students(record: dict, record_path: Path, point: str, flags: list[str], seeds: list[int],
                   prepare, point_dir: Path, logs: Path, device: str, tag: str) -> tuple[dict, dict, dict]:
    """The point's ours and twin on every seed (train_student.py `flags`), from the record or trained (then
    recorded at once); prepare() makes the point's run directory first where any is missing.
    -> (ours, the twin: {group: (seeds, episodes)}, {student: minutes})."""
    names = {(kd, seed): student_name(point, kd, seed) for kd in ("infonce", "none") for seed in seeds}
    if not in_record(record, point, seeds):
        prepare()
    for (kd, seed), name in names.items():
        if name in record["students"]:
            continue
        metrics_path = point_dir / f"{name}_metrics.json"  # a student benchmarks/bench_finetune.py --keep trained
        kept = json.loads(metrics_path.read_text()).get("bench_wall_minutes") if metrics_path.is_file() else None
        graph = point_dir / f"{name}_minutes.json"  # a student train_students trained: its stage's minutes
        timed = json.loads(graph.read_text()) if kept is None and graph.is_file() else {}
        started = time.time()
        outcomes = train_student(point_dir, name, seed, kd, flags, logs, tag, device)
        minutes = kept if kept is not None else timed.get("minutes", (time.time() - started) / 60)
        record["students"][name] = {"outcomes": {g: outcomes[g].astype(int).tolist() for g in GROUPS},
                                    "minutes": minutes, **({"beside": timed["beside"]} if timed.get("beside") else {}),
                                    "commit": provenance()["commit"], "flags": flags,
                                    "teacher_sha256": file_sha256(point_dir / "teacher.pt"),
                                    **({"trained_by": "benchmarks/bench_finetune.py --keep"} if kept is not None else {})}
        atomic_write_json(record_path, record)
    per = {kd: stack_seeds([{g: np.array(record["students"][names[kd, s]]["outcomes"][g], np.float64) for g in GROUPS}
                            for s in seeds]) for kd in ("infonce", "none")}
    return per["infonce"], per["none"], {n: record["students"][n]["minutes"] for n in names.values()}


def pick(rows: dict, tie: float = 0.5) -> str | None:
    """The comparisons' rule within a phase: the highest validation-look SR of ours among the points whose
    validation-look effect is above zero; within `tie` points, the fewer student minutes. None: no such point."""
    eligible = [k for k, r in rows.items() if r["validation_appearances"]["effect"]["effect_pts"] > 0]
    if not eligible:
        return None
    best = max(rows[k]["validation_appearances"]["sr_distilled"] for k in eligible)
    tied = [k for k in eligible if rows[k]["validation_appearances"]["sr_distilled"] >= best - tie]
    return min(tied, key=lambda k: (sum(rows[k]["student_minutes"].values()), list(rows).index(k)))
