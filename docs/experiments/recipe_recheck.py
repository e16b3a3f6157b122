"""Re-check the student recipe (README Stage 3: P, L, N, Q) on the validation looks as the unit
(docs/experiments/unit_of_appearance.md, "Re-checking the defaults chosen on validation").

    python docs/experiments/recipe_recheck.py --reproduction runs/cpu --run-dir runs/recipe_recheck

Uses the reproduction's recording (K = 2: variant Q's data) and seed 1's teacher for every variant,
records the K = 1 data P, L and N were chosen on, trains each variant's distilled and imitation-only
students on seeds 1 and 2 with closed-loop validation on 96 validation layouts in the training
appearances and the same 96 in 24 validation looks (4 layouts each), and writes summary.json and
SUMMARY.md: per variant, SR and the effect (distilled minus imitation only) in both groups, the
validation looks' interval with the look as the unit (common.stats.look_effect), and the variant the
Stage 3 rule picks. Finished students are not retrained (their metrics file is the record).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from validation_points import ROOT, link, run, summarise, table, train_student  # noqa: E402

from common.io import atomic_write_bytes, atomic_write_json, provenance  # noqa: E402

# The Stage 3 variants, on the cpu preset (whose defaults are Q's flags: l2, same-appearance, pose).
VARIANTS = {
    "P": ("K1", ["--action-loss", "mse", "--positives", "diagonal", "--negatives", "all"]),
    "L": ("K1", ["--action-loss", "l2", "--positives", "diagonal", "--negatives", "all"]),
    "N": ("K1", ["--action-loss", "l2", "--positives", "diagonal", "--negatives", "same-appearance"]),
    "Q": ("K2", []),
}

def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--reproduction", default="runs/cpu", help="a finished make reproduce run directory")
    parser.add_argument("--run-dir", default="runs/recipe_recheck")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--draws", type=int, default=4000, help="bootstrap draws")
    opts = parser.parse_args()
    reproduction, run_dir = (ROOT / opts.reproduction).resolve(), ROOT / opts.run_dir
    for needed in (reproduction / "teacher.pt", reproduction / "data" / "train" / "meta.json"):
        if not needed.is_file():
            parser.error(f"{needed} missing: run make reproduce first")
    logs = run_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    for k in ("K1", "K2"):
        (run_dir / k).mkdir(exist_ok=True)
        link(run_dir / k / "teacher.pt", reproduction / "teacher.pt")
        link(run_dir / k / "expert.pt", reproduction / "expert.pt")
    link(run_dir / "K2" / "data", reproduction / "data")
    # Always called: the recording resumes where an interrupted one stopped (a meta.json alone does
    # not say a split is complete) and checks the episodes it keeps.
    run([sys.executable, "collect_expert.py", "--preset", "cpu", "--run-dir", str(run_dir / "K1"), "--expert", "planner",
         "--phases", "record", "--appearances-per-episode", "1"], logs / "collect_K1.log", "recheck")
    summary = {"command": "python " + " ".join(sys.argv), "provenance": provenance(), "seeds": opts.seeds, "variants": {}}
    for variant, (data, flags) in VARIANTS.items():
        students = {kd: [train_student(run_dir / data, f"{variant}_{kd}_s{seed}", seed, kd, flags, logs, "recheck")
                         for seed in opts.seeds] for kd in ("infonce", "none")}
        ours, base = ({g: np.stack([o[g] for o in students[kd]]) for g in students[kd][0]} for kd in ("infonce", "none"))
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
