"""The appearance study (`make study`): when does distillation pay? The distilled student and the
imitation-only student, trained on the same data in A training appearances, for A in 1, 4, 16, 64,
over seeds, evaluated with the evaluation protocol (README: The appearance study).

    python study.py                                                   # runs/study (make study)
    python study.py --preset smoke --appearances 1 2 --seeds 1 --run-dir runs/study_smoke

The design. For each A, a recording (collect_expert.py, the planner expert) in the pool of the
first A named training scenes, then procedural proc-0 ... proc-<A-5> from the reserved training
range, with the same image budget (--train-tuples) at every A: more appearances, fewer images per
appearance. Each pose is rendered in K = min(--pairs, A) appearances (2, the paired recording of the
recipe the study was designed with; the cpu preset now records K = 1), so at equal images A = 1
(K = 1) holds twice the poses of the others; the trajectories of episode i are the same in every
pool (collect_expert.record_episode_options), so the points with equal K hold exactly the same poses
and depth, and differ in their images only.
One teacher (seed 1) trains on the depth of the first recording with K = --pairs (the same depth in
every such pool) and distils every student; its evaluation is the figure's reference line. For each
A and seed, ours (`rgb_single_infonce`) and the imitation-only student (`rgb_single_none`, --kd
none) are trained with the preset's recipe and evaluated by evaluate.py: the held-out appearances
(exactly the same episodes at every A) and new layouts in the A training appearances (the same
layouts at every A).

Layout of the run directory: A<a>/data (the recording), teacher/ (data -> ../A<ref>/data),
A<a>/s<seed>/ (data -> ../data, teacher.pt -> ../../teacher/teacher.pt; the two students, eval/).
Writes STUDY.md, study.png and study.json in the run directory (recomputed from every run's
eval/results.json and eval/episodes.csv) and study_cost.json (each stage's wall time and peak
memory). A stage whose outputs exist with the config it would run with is skipped, as in
reproduce.py, so an interrupted study resumes where it stopped.
"""
from __future__ import annotations

import csv
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

import collect_expert
import train_student
import train_teacher
from common.cli import OneLineParser, positive, user_error
from common.encoders import resolve_pretrained
from common.figures import save_figure
from common.io import atomic_write_bytes, atomic_write_json, provenance
from common.scenes import TRAIN_SCENES, VALIDATION_APPEARANCE_START
from common.stats import look_effect, paired_effect
from common.runner import StageRunner, add_launcher_flags, check_launcher, default_jobs, make_executor, recorded
from reproduce import CLOSED_LOOP_ONLY, recorded_enough  # closed loop only: the analyses are the reproduction's

STUDENTS = {"rgb_single_infonce": [], "rgb_single_none": ["--kd", "none"]}  # ours, imitation only (same data, recipe)
OURS, BASELINE = STUDENTS
# Per preset: images in each recording, held-out test tuples (for AE only), evaluation episodes per scene.
SIZES = {"smoke": dict(train_tuples=60, test_tuples=30, episodes_per_scene=2),
         "cpu": dict(train_tuples=12_000, test_tuples=1_000, episodes_per_scene=20),
         "paper": dict(train_tuples=50_000, test_tuples=10_000, episodes_per_scene=20)}
GROUPS = {"held_out": ("test", "held-out appearances"), "training": ("train", "training appearances, new layouts")}


def pool_spec(appearances: int) -> str:
    """collect_expert.py --train-appearances for A appearances: the named scenes first, then procedural."""
    named = len(TRAIN_SCENES)
    return f"named:{appearances}" if appearances <= named else f"named+proc:{appearances - named}"


def link(path: Path, target: str) -> None:
    """path -> target (relative), replacing a link of ours that points elsewhere."""
    if path.is_symlink() and os.readlink(path) != target:
        path.unlink()
    if not path.is_symlink():
        path.symlink_to(target)


def outcomes(run_dir: Path, policy: str, scenes: set) -> tuple[list[int], np.ndarray]:
    """From run_dir/eval/episodes.csv: the layout seeds of `policy`'s episodes in one group (the group's
    `scenes`; training and held-out names never overlap) in order, and (L,) 1.0 where it succeeded."""
    with open(run_dir / "eval" / "episodes.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["policy"] == policy and r["scene"] in scenes]
    rows.sort(key=lambda r: int(r["layout_seed"]))
    return [int(r["layout_seed"]) for r in rows], np.array([r["event"] == "success" for r in rows], dtype=np.float64)


def clustered(matrix: np.ndarray, draws: int, layouts_per_look: int = 0) -> dict:
    """A success rate (or a difference of two) over (seeds, layouts) with its 95% interval, in points:
    the pigeonhole bootstrap (layouts the unit, seeds replicates: common/stats.py), or, with
    layouts_per_look (the held-out looks, ordered look by look), the look as the unit."""
    e = paired_effect(matrix, draws) if not layouts_per_look else \
        look_effect(matrix.reshape(len(matrix), -1, layouts_per_look), draws)
    return {"pts": e["effect_pts"], "ci95": e["ci95"], "p_value": e["p_value"],
            "min_detectable_effect_pts": e["min_detectable_effect_pts"], "layouts": e["layouts"], "seeds": e["seeds"],
            "per_seed_pts": [100 * float(row.mean()) for row in matrix]}


def point_matrices(run_dirs: list[Path], group: str) -> dict:
    """{policy: (S, L) successes} of one A's runs in one group; the layouts must be the same for every
    seed and policy (the protocol pairs them), and the rates equal those in each results.json."""
    out, layouts = {}, None
    for policy in STUDENTS:
        rows = []
        for run_dir in run_dirs:
            results = json.loads((run_dir / "eval" / "results.json").read_text())
            run_layouts, success = outcomes(run_dir, policy, set(results["scenes"][group]))
            layouts = run_layouts if layouts is None else layouts
            if run_layouts != layouts or not layouts:
                raise ValueError(f"{run_dir}/eval/episodes.csv: {policy}'s {group} episodes are not the layouts of "
                                 f"{run_dirs[0]}; evaluate every run with the same protocol")
            rate = results["policies"][policy]["closed_loop"][f"{group}_scenes"]["success_rate"]
            if abs(rate - success.mean()) > 1e-9:
                raise ValueError(f"{run_dir}/eval: episodes.csv and results.json disagree on {policy}'s {group} SR")
            rows.append(success)
        out[policy] = np.stack(rows)
    return out


def study_table(run_dir: Path, appearances: list[int], seeds: list[int], draws: int = 4000) -> dict:
    """Every number of the study, from the runs' eval/ files: per A and group, each student's SR and the
    effect (ours minus imitation only) with 95% intervals; the teacher's SR; the two contrasts fixed
    in the README before the study ran."""
    table = {"appearances": appearances, "seeds": seeds, "points": {}, "teacher": {}, "contrasts": {}}
    matrices = {}
    teacher_run = run_dir / "teacher"
    results = json.loads((teacher_run / "eval" / "results.json").read_text())  # the protocol every run shares
    unit = {"held_out": results["looks"]["layouts_per_look"], "training": 0}  # held out: the look is the unit
    for a in appearances:
        meta = json.loads((run_dir / f"A{a}" / "data" / "train" / "meta.json").read_text())
        runs = [run_dir / f"A{a}" / f"s{s}" for s in seeds]
        point = {"pool": pool_spec(a), "appearances_per_pose": meta["appearances_per_episode"],
                 "poses": meta["counts"]["tuples"], "images": meta["counts"]["images"],
                 "episodes": meta["counts"]["episodes"]}
        for label, (group, _) in GROUPS.items():
            m = matrices[(a, label)] = point_matrices(runs, group)
            point[label] = {"sr_ours": clustered(m[OURS], draws, unit[label]),
                            "sr_imitation": clustered(m[BASELINE], draws, unit[label]),
                            "effect": clustered(m[OURS] - m[BASELINE], draws, unit[label])}
        table["points"][str(a)] = point
    for label, (group, _) in GROUPS.items():
        _, success = outcomes(teacher_run, "teacher", set(results["scenes"][group]))
        table["teacher"][label] = clustered(success[None], draws, unit[label])
    # Fixed before the study ran (README): the effect's change from the paper's four appearances to
    # the most, and "just randomize the textures": imitation only at the most appearances minus ours at four.
    ref, top = (4 if 4 in appearances else appearances[0]), max(appearances)
    for label in GROUPS:
        lo, hi = matrices[(ref, label)], matrices[(top, label)]
        table["contrasts"][label] = {
            f"effect_change_A{ref}_to_A{top}": clustered((hi[OURS] - hi[BASELINE]) - (lo[OURS] - lo[BASELINE]), draws,
                                                         unit[label]),
            f"imitation_A{top}_minus_ours_A{ref}": clustered(hi[BASELINE] - lo[OURS], draws, unit[label])}
    return table


def interval(c: dict) -> str:
    return f"{c['pts']:.1f} [{c['ci95'][0]:.1f}, {c['ci95'][1]:.1f}]"


def signed(c: dict) -> str:
    return f"{c['pts']:+.1f} [{c['ci95'][0]:+.1f}, {c['ci95'][1]:+.1f}]"


def by_appearances(table: dict) -> list[tuple[int, dict]]:
    """The table's points as (A, point), A ascending (study.json's keys are strings, which sort 1, 16, 4, 64)."""
    return [(a, table["points"][str(a)]) for a in sorted(table["appearances"])]


def study_report(table: dict, cost: dict, command: str, heading: str = "#", figure: str = "study.png") -> str:
    """STUDY.md (and, with a deeper heading and the figure's own path, the block summarize.py renders
    into docs/experiments/appearance_study.md)."""
    sizes = cost["sizes"]
    lines = [f"{heading} The appearance study", "",
             f"Command: `{command}`; code: commit `{cost['commit']}`"
             + (" with uncommitted changes" if cost["uncommitted_changes"] else "") +
             f". Wall time: {cost['pipeline_wall_s'] / 60:.1f} min for the whole study (every stage's own "
             f"measurement, study_cost.json). Preset {cost['preset']}: {sizes['train_tuples']} images per recording at "
             f"every A, {sizes['episodes_per_scene']} evaluation episodes per scene. Seeds "
             f"{', '.join(map(str, table['seeds']))}; one teacher (seed 1, omni depth: the same depth in every pool) "
             "distils every student. SR and effects in points with 95% bootstrap intervals: over seeds and looks "
             "(each with its layouts) in the held-out looks, the look being the unit, and over seeds and layouts in "
             "the training appearances; every A drives the same held-out episodes; p: the paired permutation test "
             "flipping looks (held-out) or layouts (training); MDE: the smallest effect detectable with 80% power "
             "at 5%.", ""]
    for label, (_, title) in GROUPS.items():
        t = table["teacher"][label]
        lines += [f"{heading}# {title[0].upper() + title[1:]}", "",
                  f"Teacher (omni depth, seed 1): {interval(t)}% over {t['layouts']} layouts.", "",
                  "| A | pool | K | poses | images | SR ours % | SR imitation only % | effect (pts) | p | MDE | per seed |",
                  "|-|-|-|-|-|-|-|-|-|-|-|"]
        for a, point in by_appearances(table):
            g = point[label]
            lines.append(f"| {a} | `{point['pool']}` | {point['appearances_per_pose']} | {point['poses']} | "
                         f"{point['images']} | {interval(g['sr_ours'])} | {interval(g['sr_imitation'])} | "
                         f"**{signed(g['effect'])}** | {g['effect']['p_value']:.3f} | "
                         f"{g['effect']['min_detectable_effect_pts']:.1f} | "
                         + " / ".join(f"{v:+.1f}" for v in g["effect"]["per_seed_pts"]) + " |")
        lines += ["", "Contrasts fixed before the study ran:", ""]
        for name, c in table["contrasts"][label].items():
            lines.append(f"- `{name}`: {signed(c)} pts (p = {c['p_value']:.3f})")
        lines.append("")
    lines += [f"![the study]({figure})", ""]
    return "\n".join(lines)


def plot_study(table: dict, path: Path) -> None:
    """Two rows (held-out, training appearances): SR of both students and the teacher against A (log
    scale), and the effect with its interval against A."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    a = np.array(table["appearances"], dtype=float)
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), squeeze=False)
    for row, (label, (_, title)) in enumerate(GROUPS.items()):
        ax = axes[row, 0]
        for key, name, colour, shift in (("sr_ours", "ours (distilled)", "C0", 0.97), ("sr_imitation", "imitation only",
                                                                                      "C1", 1.03)):
            c = [table["points"][str(int(x))][label][key] for x in a]
            y = np.array([v["pts"] for v in c])
            err = np.array([[v["pts"] - v["ci95"][0], v["ci95"][1] - v["pts"]] for v in c]).T
            ax.errorbar(a * shift, y, yerr=err, marker="o", capsize=4, color=colour, label=name)
        t = table["teacher"][label]
        ax.axhline(t["pts"], color="0.3", ls="--", label=f"teacher {t['pts']:.0f}%")
        ax.axhspan(*t["ci95"], color="0.3", alpha=0.12)
        ax.set(xscale="log", xlabel="training appearances A", ylabel="success rate (%)", title=f"SR, {title}",
               ylim=(0, 100))
        ax.set_xticks(a, [str(int(x)) for x in a])
        ax.minorticks_off()
        ax.legend(loc="lower right", fontsize=8)
        ax = axes[row, 1]
        c = [table["points"][str(int(x))][label]["effect"] for x in a]
        y = np.array([v["pts"] for v in c])
        err = np.array([[v["pts"] - v["ci95"][0], v["ci95"][1] - v["pts"]] for v in c]).T
        ax.errorbar(a, y, yerr=err, marker="s", capsize=4, color="C2")
        ax.axhline(0, color="k", lw=0.8)
        ax.set(xscale="log", xlabel="training appearances A", ylabel="ours minus imitation only (SR points)",
               title=f"distillation effect, {title}")
        ax.set_xticks(a, [str(int(x)) for x in a])
        ax.minorticks_off()
    fig.suptitle(f"The appearance study: {len(table['seeds'])} seed(s), 95% intervals over seeds and looks (held out), "
                 "seeds and layouts (training appearances)")
    fig.tight_layout()
    save_figure(fig, path)


def parse_args(argv=None):
    """The study's options, refused (one line, exit 2) before anything runs; also how summarize.py
    reads a finished study's recorded command back."""
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--preset", default="cpu", choices=list(SIZES), help="every stage's preset")
    parser.add_argument("--run-dir", default=None, help="None means runs/study (cpu) or runs/study_<preset>")
    parser.add_argument("--appearances", type=positive(int), nargs="+", default=[1, 4, 16, 64],
                        help="the numbers of training appearances A")
    parser.add_argument("--seeds", type=positive(int), nargs="+", default=[1, 2, 3], help="training seeds of the students")
    parser.add_argument("--pairs", type=positive(int), default=2,
                        help="appearances per recorded pose, K = min(pairs, A) (2: the study's design; the cpu "
                             "preset records 1)")
    parser.add_argument("--train-tuples", type=positive(int), default=None,
                        help="images in each recording, the same at every A; None: the preset's (cpu 12000, smoke 60)")
    parser.add_argument("--test-tuples", type=positive(int), default=None,
                        help="held-out test tuples (action error only); None: the preset's (cpu 1000, smoke 30)")
    parser.add_argument("--episodes-per-scene", type=positive(int), default=None,
                        help="evaluation episodes per scene; None: the preset's (cpu 20, smoke 2)")
    parser.add_argument("--pretrained", default="",
                        help="a torchvision ResNet .pth for the teacher's and the students' ResNets, or 'none' (the "
                             "paper preset needs one of the two; as reproduce.py)")
    parser.add_argument("--jobs", type=positive(int), default=default_jobs(),
                        help="stages at once, each as soon as the stages it reads from are done (default: the cores "
                             "this process may use, halved, as reproduce.py)")
    add_launcher_flags(parser)
    parser.add_argument("--summary-only", action="store_true",
                        help="run no stage: recompute STUDY.md, study.png and study.json from the finished runs")
    parser.add_argument("--bootstrap-draws", type=positive(int), default=4000, help="for every interval")
    opts = parser.parse_args(argv)
    for flag, values in (("--appearances", opts.appearances), ("--seeds", opts.seeds)):
        if len(set(values)) != len(values):
            parser.error(f"{flag} {values}: each value once")
    top = len(TRAIN_SCENES) + VALIDATION_APPEARANCE_START
    if max(opts.appearances) > top:
        parser.error(f"--appearances {max(opts.appearances)}: at most {top} (the named scenes and the training "
                     f"range's procedural pool)")
    resolve_pretrained(opts.pretrained, train_teacher.PRESETS[opts.preset].get("encoder", train_teacher.Args.encoder),
                       opts.preset)  # refused before anything runs
    opts.appearances = sorted(opts.appearances)
    opts.sizes = {k: getattr(opts, k) or v for k, v in SIZES[opts.preset].items()}
    if opts.sizes["episodes_per_scene"] < 2:
        parser.error(f"--episodes-per-scene {opts.sizes['episodes_per_scene']}: at least 2 (the intervals resample layouts)")
    opts.run_dir = Path(opts.run_dir or ("runs/study" if opts.preset == "cpu" else f"runs/study_{opts.preset}"))
    check_launcher(parser, opts)
    return opts


def reference_point(opts) -> int:
    """The A whose recording the teacher trains on: the first with K = --pairs (the same depth in each)."""
    return next((a for a in opts.appearances if a >= opts.pairs), opts.appearances[0])


def planned_stages(opts, run_dir: Path) -> list[dict]:
    """Every stage of the study in the order it runs: StageRunner.stage's arguments, or, for
    evaluate.py (script "evaluate.py"), StageRunner.evaluation's. Creates nothing (summarize.py
    reads it to say which recorded settings the study would run differently now)."""
    sizes, pretrained = opts.sizes, (["--pretrained", opts.pretrained] if opts.pretrained else [])
    plan, metas = [], {}
    # 1. One recording per A, the same image budget.
    for a in opts.appearances:
        point = run_dir / f"A{a}"
        metas[a] = [point / "data" / split / "meta.json" for split in ("train", "test")]
        flags = ["--expert", "planner", "--phases", "record", "--train-appearances", pool_spec(a),
                 "--appearances-per-episode", str(min(opts.pairs, a)), "--train-tuples", str(sizes["train_tuples"]),
                 "--test-tuples", str(sizes["test_tuples"])]
        plan.append(dict(label=f"collect_A{a}", script="collect_expert.py", module=collect_expert, flags=flags,
                         outputs=metas[a], config_path=point / "config_collect_expert.json", stage_dir=point,
                         complete=lambda m=metas[a]: recorded_enough(m, sizes["train_tuples"], sizes["test_tuples"])))
    # 2. One teacher, on the depth of the reference recording, and its evaluation (the figure's reference line).
    teacher_dir = run_dir / "teacher"
    plan.append(dict(label="train_teacher", script="train_teacher.py", module=train_teacher, flags=["--seed", "1", *pretrained],
                     outputs=[teacher_dir / "teacher.pt"], config_path=teacher_dir / "config_train_teacher.json",
                     stage_dir=teacher_dir, inputs=metas[reference_point(opts)]))
    evaluation = ["--episodes-per-scene", str(sizes["episodes_per_scene"]), *CLOSED_LOOP_ONLY]
    plan.append(dict(label="evaluate_teacher", script="evaluate.py", stage_dir=teacher_dir,
                     flags=["--seed", "1", "--policies", "teacher", *evaluation], inputs=[teacher_dir / "teacher.pt"]))
    # 3-4. Per A and seed: both students, then their evaluation.
    for a in opts.appearances:
        for seed in opts.seeds:
            seed_dir = run_dir / f"A{a}" / f"s{seed}"
            for name, flags in STUDENTS.items():
                plan.append(dict(label=f"{name}_A{a}_s{seed}", script="train_student.py", module=train_student,
                                 flags=["--seed", str(seed), "--name", name, *flags, *pretrained],
                                 outputs=[seed_dir / f"{name}.pt", seed_dir / f"{name}_metrics.json"],
                                 config_path=seed_dir / f"config_{name}.json", stage_dir=seed_dir,
                                 inputs=metas[a] + ([teacher_dir / "teacher.pt"] if "--kd" not in flags else [])))
            plan.append(dict(label=f"evaluate_A{a}_s{seed}", script="evaluate.py", stage_dir=seed_dir,
                             flags=["--seed", str(seed), "--policies", *STUDENTS, *evaluation],
                             inputs=[seed_dir / f"{name}.pt" for name in STUDENTS]))
    return plan


def main(argv=None):
    opts = parse_args(argv)
    run_dir, appearances, seeds = opts.run_dir, opts.appearances, opts.seeds
    command = "python study.py " + " ".join(argv if argv is not None else sys.argv[1:])
    if opts.summary_only:
        cost = recorded(run_dir / "study_cost.json")
        if cost is None:
            user_error(f"study.py --summary-only: {run_dir / 'study_cost.json'} missing or unreadable (run the study first)")
        return summarize(run_dir, appearances, seeds, opts.bootstrap_draws, cost, cost["command"])
    executor = make_executor(opts, run_dir)  # refused before anything is written where submitit or SLURM is missing
    run_dir.mkdir(parents=True, exist_ok=True)
    runner = StageRunner(run_dir, ["--preset", opts.preset], cost_file="study_cost.json", tag="study", jobs=opts.jobs,
                         executor=executor)
    started = time.time()
    # The teacher reads the reference recording, each A's seed directories their A's recording and the teacher.
    (run_dir / "teacher").mkdir(exist_ok=True)
    link(run_dir / "teacher" / "data", f"../A{reference_point(opts)}/data")
    for a in appearances:
        for seed in seeds:
            seed_dir = run_dir / f"A{a}" / f"s{seed}"
            seed_dir.mkdir(parents=True, exist_ok=True)
            link(seed_dir / "data", "../data")
            link(seed_dir / "teacher.pt", "../../teacher/teacher.pt")

    # 1-4. The recordings, the teacher and its evaluation, then per A and seed both students and their evaluation.
    for stage in planned_stages(opts, run_dir):
        if stage["script"] == "evaluate.py":
            runner.evaluation(stage["label"], stage["stage_dir"], stage["flags"], stage["inputs"])
        else:
            runner.stage(**stage)
    runner.run()  # every stage once its inputs are ready, --jobs at once

    # 5. The table, the figure, the report: recomputed from every run's eval/ files.
    cost = {"preset": opts.preset, "appearances": appearances, "seeds": seeds, "sizes": opts.sizes,
            "wall_s_this_invocation": round(time.time() - started, 1),
            "pipeline_wall_s": round(sum(s.get("wall_s", 0.0) for s in runner.stages), 1),
            "stages": runner.stages, **provenance(), "command": command}
    atomic_write_json(run_dir / "study_cost.json", cost)
    summarize(run_dir, appearances, seeds, opts.bootstrap_draws, cost, command)
    print(f"[study] done in {(time.time() - started) / 60:.1f} min")


def summarize(run_dir: Path, appearances: list[int], seeds: list[int], draws: int, cost: dict, command: str) -> None:
    """study.json, study.png and STUDY.md from the finished runs (and the study's cost)."""
    try:
        table = study_table(run_dir, appearances, seeds, draws)
    except (OSError, KeyError, ValueError) as exc:  # a run not finished, or evaluated with another protocol
        user_error(f"the study in {run_dir} cannot be summarized: {exc}")
    atomic_write_json(run_dir / "study.json", {**table, "sizes": cost["sizes"], "command": command,
                                               "provenance": provenance()})
    plot_study(table, run_dir / "study.png")
    report = study_report(table, cost, command)
    atomic_write_bytes(run_dir / "STUDY.md", report.encode())
    print("\n" + report.split("![")[0].rstrip())
    print(f"\n[study] {run_dir / 'STUDY.md'}")


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    main()
