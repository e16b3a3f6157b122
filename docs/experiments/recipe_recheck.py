"""Re-check the student recipe (README Stage 3: P, L, N, Q) on the validation looks as the unit
(docs/experiments/unit_of_appearance.md, "Re-checking the defaults chosen on validation").

    python docs/experiments/recipe_recheck.py --reproduction runs/cpu --run-dir runs/recipe_recheck [--jobs N | --launcher ...]

Uses seed 1's teacher for every variant and the reproduction's recording for the variants of its K
(looks per pose: K = 1 for P, L and N, K = 2 for Q), records the other K's data with the same image
budget, trains each variant's distilled and imitation-only
students on seeds 1 and 2 with closed-loop validation on 96 validation layouts in the training
appearances and the same 96 in 24 validation looks (4 layouts each), and writes summary.json and
SUMMARY.md: per variant, SR and the effect (distilled minus imitation only) in both groups, the
validation looks' interval with the look as the unit (common.stats.look_effect), and the variant the
Stage 3 rule picks. Finished students are not retrained (their metrics file is the record). The other K's
recording and the students train as one stage graph (validation_points.train_students: --jobs at once, or one
submitit job each). Every student trains the windowed recipe it trained when this ran (WINDOWED_CPU_RECIPE: the
cpu preset's student carries its state over the episode since issue 56).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from validation_points import (PlannedStudent, Prerequisite, link, outcomes_of, stack_seeds, study_dirs,  # noqa: E402
                               study_parser, summarise, table, train_students)

from train_student import WINDOWED_CPU_RECIPE  # noqa: E402

from common.io import atomic_write_bytes, atomic_write_json, provenance  # noqa: E402

# The Stage 3 variants, every flag written out (the cpu preset's defaults have been P's since this re-check
# picked it; they were Q's when it ran, at 6cd62fa): (the recording's looks per pose, student flags).
VARIANTS = {
    "P": (1, ["--action-loss", "mse", "--positives", "diagonal", "--negatives", "all"]),
    "L": (1, ["--action-loss", "l2", "--positives", "diagonal", "--negatives", "all"]),
    "N": (1, ["--action-loss", "l2", "--positives", "diagonal", "--negatives", "same-appearance"]),
    "Q": (2, ["--action-loss", "l2", "--positives", "pose", "--negatives", "same-appearance"]),
}

def main() -> None:
    opts, reproduction, run_dir, logs = study_dirs(study_parser(__doc__, "runs/recipe_recheck", graph=True))
    reproduced_k = json.loads((reproduction / "data" / "train" / "meta.json").read_text()).get("appearances_per_episode", 1)
    recordings = []
    for k in (1, 2):  # the reproduction's recording for its own K, a recording of the same budget for the other
        k_dir = run_dir / f"K{k}"
        k_dir.mkdir(exist_ok=True)
        link(k_dir / "teacher.pt", reproduction / "teacher.pt")
        link(k_dir / "expert.pt", reproduction / "expert.pt")
        if k == reproduced_k:
            link(k_dir / "data", reproduction / "data")
        else:  # run whenever a student of its K trains: the recording resumes where an interrupted one stopped
            recordings.append(Prerequisite(k_dir, f"collect_K{k}", [
                "collect_expert.py", "--preset", "cpu", "--run-dir", str(k_dir), "--expert", "planner", "--phases",
                "record", "--appearances-per-episode", str(k)], [], [k_dir / "data" / "train" / "meta.json"]))
    name = lambda variant, kd, seed: f"{variant}_{kd}_s{seed}"  # noqa: E731
    train_students([PlannedStudent(run_dir / f"K{k}", name(variant, kd, seed), seed, kd, [*WINDOWED_CPU_RECIPE, *flags])
                    for variant, (k, flags) in VARIANTS.items() for kd in ("infonce", "none") for seed in opts.seeds],
                   run_dir, opts, "recheck", prerequisites=recordings)
    summary = {"command": "python " + " ".join(sys.argv), "provenance": provenance(), "seeds": opts.seeds, "variants": {}}
    for variant, (k, flags) in VARIANTS.items():
        students = {kd: [outcomes_of(run_dir / f"K{k}" / f"{name(variant, kd, seed)}_metrics.json") for seed in opts.seeds]
                    for kd in ("infonce", "none")}
        ours, base = stack_seeds(students["infonce"]), stack_seeds(students["none"])
        row = summarise(ours, base, opts.draws)  # (seeds, episodes) per group
        summary["variants"][variant] = row
    # The Stage 3 rule: the largest validation-look effect, unless its distilled SR in the training
    # appearances is more than 5 points below P's; of two within 5 points, the one higher in the table.
    v = summary["variants"]
    eligible = [k for k in VARIANTS if v[k]["training_appearances"]["sr_distilled"] >= v["P"]["training_appearances"]["sr_distilled"] - 5]
    best = max(v[k]["validation_appearances"]["effect"]["effect_pts"] for k in eligible)
    summary["chosen"] = next(k for k in VARIANTS if k in eligible and
                             v[k]["validation_appearances"]["effect"]["effect_pts"] >= best - 5)
    atomic_write_json(run_dir / "summary.json", summary)
    lines = table(v, summary["chosen"])
    text = "\n".join(lines) + f"\n\nChosen by the Stage 3 rule: {summary['chosen']}.\n"
    atomic_write_bytes(run_dir / "SUMMARY.md", text.encode())
    print(text)


if __name__ == "__main__":
    main()
