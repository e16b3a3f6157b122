"""The whole pipeline in one command (`make reproduce`): collect -> teacher -> students (ours, the
baselines and the controls) -> evaluate -> export, in one run directory, skipping the stages that
are already done.

    python reproduce.py --preset cpu                        # runs/cpu, seeds 1 2 3 (make reproduce)
    python reproduce.py --preset smoke --seeds 1 2          # runs/smoke: the same chain in a few minutes (make smoke)
    python reproduce.py --preset cpu --until train          # train everything now, evaluate later

Seeds: the data and the expert are shared by all seeds. Every seed trains the teacher and the key
pair (ours and the RGB single-view student trained alike without distillation); the first seed
also trains the other rows and the controls (KEY_STUDENTS, OTHER_STUDENTS below; --extra-rows adds
the two omni rows, the colour-jitter pair and the ImageNet rows; --compare the published rows on
every seed and the frozen ImageNet single-view row on the first). The first seed trains in the run
directory itself, seed s in run_dir/seed_s/ (which links to the shared data). Evaluation runs the other seeds' key
pair first (their episodes only: the embedding analyses are the first seed's), then every policy of the first
seed, pooling the key pair's episodes over all seeds into the distillation effect (evaluate.py --pool-seed-dirs);
with several seeds, run_dir/SEEDS.md holds each policy's mean +- std across the seeds that trained it.

The stages run as a graph (common/runner.py): each starts once the stages writing its inputs are done,
--jobs at once (the cores halved: every training stage keeps its 2 torch threads on any machine, so no weight
depends on --jobs), or as SLURM jobs through submitit (--launcher slurm; docs/stages.md). One runner a run
directory: a second one there, or a stage started by hand in it, is refused in one line.

A stage is skipped when its outputs exist and the config it recorded equals the one it would run
with now (same preset, same flags); otherwise it runs again (and later stages with it). Stages
remove their config when they start and write it after they succeed, so a killed or failed run
never leaves a config that vouches for its outputs. Each
stage's wall time, peak memory (GNU time's maximum resident set size of the largest process) and
git commit are written to run_dir/reproduce.json (a skipped stage keeps what it cost when it ran,
so `pipeline_wall_s` is the whole pipeline's cost) and appended to the first seed's eval/REPORT.md.

The expert: the reproduction uses the grid planner (`--expert planner`, 98-100% success on held-out
layouts), the expert of every result in the README; SAC, the paper's expert (recipe S5: 99.7 / 100%
on the held-out layouts over 3 seeds, after 15 minutes of training), is the paper-faithful variant,
one flag away (`--expert sac`, or `make reproduce EXPERT=sac`).
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

import collect_expert
import train_student
import train_teacher
from common.cli import OneLineParser, positive
from common.encoders import resolve_pretrained
from common.io import atomic_write_bytes, atomic_write_json, provenance
from common.runner import (StageRunner, add_launcher_flags, check_launcher, default_jobs, expected_config,  # noqa: F401
                           make_executor, recorded, run_stage)

ROOT = Path(__file__).resolve().parent
# The key comparison (README: Results): ours against the RGB single-view student trained alike
# without distillation. Both are trained on every seed; evaluate.py pools them over seeds.
KEY_STUDENTS = {
    "rgb_single_infonce": [],  # ours
    "rgb_single_none": ["--kd", "none"],
}
# The paper's other rows and the controls, one flag apart each; trained on the first seed only
# (the 60-minute budget), which the tables say.
OTHER_STUDENTS = {
    "depth_single_none": ["--kd", "none", "--modality", "depth"],
    "blind_none": ["--kd", "none", "--encoder", "none"],  # control: the goal history only, no image
    "rgb_single_frozen_none": ["--kd", "none", "--freeze-encoder"],  # control: the encoder frozen at its initialization
}
# Opt-in (--extra-rows), outside the 60-minute budget: the two omni rows (four encoder passes per
# frame: the depth omni student takes 10 minutes, the RGB omni one 12) and both RGB single-view
# students with colour jitter; and the paper's "Finetuned: no" RGB rows, the ImageNet encoder
# (EfficientNet-Lite0 where the paper has ResNet-18) frozen with its BatchNorm statistics, single and
# omni, beside the same encoder fine-tuned without distillation (issue 29's rate, 1e-4).
LITE0 = ["--encoder", "efficientnet-lite0"]
# With --compare (make compare), also on the first seed: the paper's "Finetuned: no" RGB single-view row, the
# ImageNet encoder frozen, features cached (issue 45: every teacher-student figure beside the comparison).
IMAGENET_STUDENTS = {
    "rgb_single_lite0_frozen_none": ["--kd", "none", *LITE0, "--freeze-encoder"],
}
EXTRA_STUDENTS = {
    "depth_omni_none": ["--kd", "none", "--modality", "depth", "--view", "omni"],  # the paper's depth omni row (LSTM)
    "rgb_omni_none": ["--kd", "none", "--view", "omni"],
    "rgb_single_infonce_aug": ["--augment", "color"],
    "rgb_single_none_aug": ["--kd", "none", "--augment", "color"],
    **IMAGENET_STUDENTS,
    "rgb_omni_lite0_frozen_none": ["--kd", "none", "--view", "omni", *LITE0, "--freeze-encoder"],
    "rgb_single_lite0_none": ["--kd", "none", *LITE0, "--lr-encoder", "1e-4"],
}
# The paper's Table IV (--compare, make compare): the published alternatives to distillation, each an RGB
# single-view student with the same data, LSTM, heads, DAgger and budget, trained on every seed like the key pair.
PUBLISHED_STUDENTS = {  # each the preset's student with the variant its tuning on validation looks chose at the
    # stateful default (docs/experiments/published_comparisons.md, "At the stateful default")
    "rgb_single_robosaga": ["--kd", "none", "--method", "robosaga"],
    "rgb_single_visarl": ["--kd", "none", "--method", "visarl"],
    "rgb_single_cl4nav": ["--kd", "none", "--method", "cl4nav", "--cl4nav-tau", "0.2"],
}
STUDENTS = {**KEY_STUDENTS, **OTHER_STUDENTS}  # what a default run trains on its first seed
STAGES = ("collect", "train", "evaluate", "export")
# The first seed's evaluation films a few held-out episodes (eval/videos/, linked from REPORT.md): ours beside its
# twin in the first two, and the first two that ours fails beside the twin and the teacher (evaluate.py --videos).
FIRST_SEED_VIDEOS = ["--paired-videos", "2", "--video-groups", "test", "--videos-failures", "2"]
# The other seeds' evaluations (and the study's) drive the episodes only: the embedding analyses (similarity, t-SNE,
# retrieval, alignment, probe, attention) are the first seed's, and summarize.py reads only those seeds' SR and AE.
CLOSED_LOOP_ONLY = ["--similarity-trajectories", "0", "--probe-tuples", "0", "--attention-samples", "0",
                    "--alignment-groups", "0"]


def recorded_enough(metas: list[Path], train_tuples: int, test_tuples: int) -> bool:
    """Whether the train and test splits (their meta.json files) reached their budgets: meta.json is
    written when recording starts, its counts (images = poses x appearances per pose) when it ends."""
    counts = [(recorded(m) or {}).get("counts", {}) for m in metas]
    counts = [c.get("images", c.get("tuples", 0)) for c in counts]
    return counts[0] >= train_tuples and counts[1] >= test_tuples


def ensure_seed_dir(run_dir: Path, seed: int, sac_expert: bool = False) -> Path:
    """run_dir/seed_s with links to the shared recording, and to expert.pt where it exists or the collect stage
    will write it (sac_expert): the links are made before the recording is, for what it will write."""
    seed_dir = seed_dir_of(run_dir, seed)
    if seed_dir == run_dir:
        return run_dir
    seed_dir.mkdir(parents=True, exist_ok=True)
    for shared in ("data", "expert.pt"):
        link = seed_dir / shared
        wanted = shared == "data" or sac_expert or (run_dir / shared).exists()
        if wanted and not link.is_symlink() and not link.exists():
            link.symlink_to(Path("..") / shared)
    return seed_dir


def seed_dir_of(run_dir: Path, seed: int) -> Path:
    """Seed 1 trains in the run directory itself, seed s in run_dir/seed_s."""
    return run_dir if seed == 1 else run_dir / f"seed_{seed}"


def training_stages(run_dir: Path, preset: str, seeds: list[int], expert: str, extra_rows: bool = False,
                    pretrained: str = "", compare: bool = False) -> list[dict]:
    """Every stage before the evaluation, in the order reproduce.py runs them, as StageRunner.stage's
    arguments: collect_expert (shared by all seeds), then on every seed the teacher and the key pair
    (and with `compare` the published rows), on the first seed the other rows. summarize.py asks it what
    each stage would record now."""
    common, weights = ["--preset", preset], (["--pretrained", pretrained] if pretrained else [])
    collect_flags = ["--expert", expert] + (["--phases", "eval", "record"] if expert == "planner" else [])
    metas = [run_dir / "data" / split / "meta.json" for split in ("train", "test")]
    collect_args = collect_expert.parse_args(collect_expert.Args, collect_expert.PRESETS, common + collect_flags)
    stages = [dict(label="collect_expert", script="collect_expert.py", module=collect_expert, flags=collect_flags,
                   outputs=[run_dir / "expert_eval.json", *metas], config_path=run_dir / "config_collect_expert.json",
                   stage_dir=run_dir,
                   complete=lambda: recorded_enough(metas, collect_args.train_tuples, collect_args.test_tuples))]
    for seed in seeds:
        seed_dir, seed_flags = seed_dir_of(run_dir, seed), ["--seed", str(seed)]
        stages.append(dict(label=f"train_teacher_seed{seed}", script="train_teacher.py", module=train_teacher,
                           flags=seed_flags + weights, outputs=[seed_dir / "teacher.pt"],
                           config_path=seed_dir / "config_train_teacher.json", stage_dir=seed_dir, inputs=metas))
        students = {**KEY_STUDENTS, **(PUBLISHED_STUDENTS if compare else {}), **(OTHER_STUDENTS if seed == seeds[0] else {}),
                    **(IMAGENET_STUDENTS if seed == seeds[0] and compare else {}),
                    **(EXTRA_STUDENTS if seed == seeds[0] and extra_rows else {})}
        for name, flags in students.items():
            row_weights = weights if "--encoder" not in flags else []  # the blind control has no encoder
            stages.append(dict(label=f"{name}_seed{seed}", script="train_student.py", module=train_student,
                               flags=seed_flags + ["--name", name] + flags + row_weights,
                               outputs=[seed_dir / f"{name}.pt", seed_dir / f"{name}_metrics.json"],
                               config_path=seed_dir / f"config_{name}.json", stage_dir=seed_dir,
                               inputs=metas + ([seed_dir / "teacher.pt"] if "--kd" not in flags else [])))
    return stages


def parse_args(argv=None):
    """reproduce.py's options (summarize.py reads a recorded command back with it)."""
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--preset", default="cpu", choices=["smoke", "cpu", "paper"], help="every stage's preset")
    parser.add_argument("--run-dir", default=None, help="the run directory; None means runs/<preset>")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3],
                        help="training seeds: the key pair (ours, RGB single imitation-only) and the teacher are "
                             "trained on each; the other rows on the first")
    parser.add_argument("--expert", default="planner", choices=["planner", "sac"], help="the demonstrations' expert")
    parser.add_argument("--until", default="export", choices=STAGES, help="stop after this stage")
    parser.add_argument("--extra-rows", action="store_true",
                        help="also train and evaluate, on the first seed, the two omni rows, the colour-jitter pair and the "
                             "ImageNet rows (EXTRA_STUDENTS; the fine-tuned Lite0 alone about 50 minutes on 2 cores)")
    parser.add_argument("--compare", action="store_true",
                        help="also train the published rows of the paper's Table IV (RoboSaGA, ViSaRL, CL4Nav) on every "
                             "seed, and on the first the frozen ImageNet (EfficientNet-Lite0) row, and evaluate them "
                             "beside ours (make compare; README: The published comparisons)")
    parser.add_argument("--jobs", type=positive(int), default=default_jobs(),
                        help="stages at once, each as soon as the stages it reads from are done (default: the cores this "
                             "process may use, halved: each training stage runs 2 torch threads, fixed on every "
                             "machine so that no weight depends on it)")
    add_launcher_flags(parser)
    parser.add_argument("--pretrained", default="",
                        help="a torchvision ResNet .pth (ImageNet weights) for the teacher's and every student's "
                             "ResNet, or 'none' (from scratch); the paper preset needs one of the two")
    opts = parser.parse_args(argv)
    # Refused here, before the hours of collection, as the training stages would refuse it.
    resolve_pretrained(opts.pretrained, train_teacher.PRESETS[opts.preset].get("encoder", train_teacher.Args.encoder),
                       opts.preset)
    if len(set(opts.seeds)) != len(opts.seeds) or min(opts.seeds) < 1:
        parser.error(f"--seeds {opts.seeds}: distinct positive integers")
    check_launcher(parser, opts)
    return opts


def plan_reproduction(runner: StageRunner, opts, run_dir: Path) -> tuple[dict, int]:
    """Every stage of the reproduction into runner's plan, with the files each reads and writes (the stage
    graph: common/runner.py). -> ({seed: its directory}, the first seed)."""
    common = runner.common
    # Stages 1-3: the expert and the recording (shared by all seeds), then on every seed the teacher
    # and the key pair, on the first seed the other rows (training_stages, below).
    collect, *training = training_stages(run_dir, opts.preset, opts.seeds, opts.expert, opts.extra_rows, opts.pretrained,
                                         opts.compare)
    runner.stage(**collect)
    seed_dirs = {seed: ensure_seed_dir(run_dir, seed, opts.expert == "sac") for seed in opts.seeds}  # the shared data
    first = opts.seeds[0]
    for planned in training if opts.until != "collect" else ():
        runner.stage(**planned)
    checkpoints = {seed: [p for t in training if t["stage_dir"] == seed_dirs[seed] for p in t["outputs"]
                          if p.suffix == ".pt"] for seed in opts.seeds}

    # Stage 4: the other seeds' key pair, then the first seed's every policy, pooling the key pair's
    # episodes over all seeds (evaluate.py --pool-seed-dirs). Reruns whenever a checkpoint (or a
    # pooled seed's episodes) is newer than the results, or the config differs.
    if opts.until in ("evaluate", "export"):
        others = [s for s in opts.seeds if s != first]
        pooled_rows = [*KEY_STUDENTS, *(PUBLISHED_STUDENTS if opts.compare else {})]
        for seed in others:
            runner.evaluation(f"evaluate_seed{seed}", seed_dirs[seed],
                              ["--seed", str(seed), "--policies", *pooled_rows, *CLOSED_LOOP_ONLY],
                              [seed_dirs[seed] / f"{n}.pt" for n in pooled_rows])
        pooled = [str(seed_dirs[s]) for s in others]
        runner.evaluation(f"evaluate_seed{first}", seed_dirs[first],
                          ["--seed", str(first)] + (["--pool-seed-dirs", *pooled] if pooled else []) + FIRST_SEED_VIDEOS,
                          sorted(set(checkpoints[first]) | set(seed_dirs[first].glob("*.pt")))  # and any earlier row's
                          + [seed_dirs[s] / "eval" / "episodes.csv" for s in others])
    # Stage 5: export ours and the teacher of the first seed (only these checkpoints decide whether it is stale).
    if opts.until == "export":
        seed_dir = seed_dirs[first]
        latency, exported = seed_dir / "export" / "latency.json", ["rgb_single_infonce", "teacher"]
        inputs = [seed_dir / f"{n}.pt" for n in exported]
        runner.command(f"export_onnx_seed{first}", ["export_onnx.py"] + common + [
            "--run-dir", str(seed_dir), "--policies", *exported], inputs, [latency],
            lambda: "latency.json is newer than the exported checkpoints" if latency.is_file() and
            latency.stat().st_mtime > max(p.stat().st_mtime for p in inputs) else None)
    return seed_dirs, first


def main(argv=None):
    opts = parse_args(argv)
    run_dir = Path(opts.run_dir or f"runs/{opts.preset}")
    executor = make_executor(opts, run_dir)  # refused before anything is written where submitit or SLURM is missing
    run_dir.mkdir(parents=True, exist_ok=True)
    common = ["--preset", opts.preset]
    started = time.time()
    runner = StageRunner(run_dir, common, jobs=opts.jobs, executor=executor)  # holds run_dir: one runner there
    stages = runner.stages

    seed_dirs, first = plan_reproduction(runner, opts, run_dir)
    runner.run()  # every stage once its inputs are ready, --jobs at once

    total = time.time() - started
    cost = {"preset": opts.preset, "seeds": opts.seeds, "expert": opts.expert, "until": opts.until,
            "wall_s_this_invocation": round(total, 1),
            "pipeline_wall_s": round(sum(s.get("wall_s", 0.0) for s in stages), 1),
            "stages_without_measurement": [s["stage"] for s in stages if "wall_s" not in s],
            "stages": stages, **provenance(),
            "command": "python reproduce.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    cost["shares"] = stage_shares(stages)
    atomic_write_json(run_dir / "reproduce.json", cost)
    print("[reproduce] where the stage time went: " + ", ".join(
        f"{kind} {100 * share:.0f}% ({n} stage{'s' if n != 1 else ''})" for kind, (share, n) in cost["shares"].items())
          + f" of {cost['pipeline_wall_s'] / 60:.1f} min")
    report_path = seed_dirs[first] / "eval" / "REPORT.md"
    if opts.until not in ("evaluate", "export") or not report_path.is_file():
        print(f"\n[reproduce] done in {total / 60:.1f} min (until {opts.until}); {run_dir / 'reproduce.json'}")
        return
    report = report_path.read_text()
    report = report.split("\n## What the reproduction took")[0].rstrip("\n")
    whole = max(cost["pipeline_wall_s"], 1e-9)

    def share(stage: dict) -> str:
        return f"{100 * stage['wall_s'] / whole:.1f}%" if "wall_s" in stage else "-"
    rows = "\n".join(f"| {s['stage']} | {s.get('wall_s', '-')}{' (earlier run)' if s['skipped'] else ''} | {share(s)} | "
                     f"{s.get('peak_rss_mb') or '-'} |" for s in stages)
    report += (f"\n\n## What the reproduction took\n\n`{cost['command']}`: {total / 60:.1f} min in this invocation; "
               f"{cost['pipeline_wall_s'] / 60:.1f} min for the whole pipeline (every stage's own measurement).\n\n"
               f"| stage | wall s | share | peak RSS MB |\n|-|-|-|-|\n{rows}\n")
    atomic_write_bytes(report_path, report.encode())
    if len(seed_dirs) > 1:
        seeds_summary(list(seed_dirs.values()), run_dir / "SEEDS.md")
    table = report[report.index("## Table III"):]
    print("\n" + table[:table.index("\n\n", table.index("|-|"))])
    print(f"\n[reproduce] done in {total / 60:.1f} min; the report: {report_path}")


def stage_kind(label: str) -> str:
    """A stage's kind for the time shares: collect, teachers, students, evaluations, export."""
    return ("collect" if label.startswith("collect") else "teachers" if label.startswith("train_teacher") else
            "evaluations" if label.startswith("evaluate") else "export" if label.startswith("export") else "students")


def stage_shares(stages: list[dict]) -> dict:
    """{kind: (its share of the stages' measured wall time, its stage count)}, the largest first."""
    whole = sum(s.get("wall_s", 0.0) for s in stages) or 1e-9
    kinds = {}
    for s in stages:
        t, n = kinds.get(stage_kind(s["stage"]), (0.0, 0))
        kinds[stage_kind(s["stage"])] = (t + s.get("wall_s", 0.0), n + 1)
    return {k: (t / whole, n) for k, (t, n) in sorted(kinds.items(), key=lambda kv: -kv[1][0])}


def seeds_summary(seed_dirs: list[Path], path: Path) -> None:
    """Mean +- std across the seeds that trained each policy: AE, SR in both scene groups, MD. (The
    key pair is on every seed; the pooled, layout-aware effect is in the first seed's REPORT.md.)"""
    results = [json.loads((d / "eval" / "results.json").read_text()) for d in seed_dirs]
    lines = [f"# Across {len(results)} seeds ({', '.join(d.name for d in seed_dirs)})", "",
             "| policy | seeds | AE test | SR train scenes % | SR test scenes % | MD test (m) |", "|-|-|-|-|-|-|"]
    for name in results[0]["policies"]:
        have = [r["policies"][name] for r in results if name in r["policies"]]

        def stat(get):
            values = np.array([get(p) for p in have], dtype=float)
            return f"{values.mean():.3f} ± {values.std(ddof=1):.3f}" if len(values) > 1 else f"{values[0]:.3f}"
        lines.append(f"| {name} | {len(have)} | {stat(lambda p: p['ae_test'])} | "
                     f"{stat(lambda p: 100 * p['closed_loop']['train_scenes']['success_rate'])} | "
                     f"{stat(lambda p: 100 * p['closed_loop']['test_scenes']['success_rate'])} | "
                     f"{stat(lambda p: p['closed_loop']['test_scenes']['moving_distance_mean'])} |")
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())
    print("\n".join(lines))


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    main()
