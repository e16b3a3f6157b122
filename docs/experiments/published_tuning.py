"""Tune the published rows of Table IV (issue 30) on validation only, with the budget ours got
(docs/experiments/published_comparisons.md, "Fixed before anything below is measured"), at the cpu preset's
stateful student since issue 56 (that file's "At the stateful default")

    python docs/experiments/published_tuning.py --reproduction runs/cpu [--run-dir runs/published_tuning_stateful] \
        [--methods robosaga visarl cl4nav] [--jobs N | --launcher submitit-local | --launcher slurm ...]

Each method's default and three variants of its own knobs, seeds 1 and 2, every student
`train_student.py --kd none --method <m>` on the reproduction's data with closed-loop validation
(validation_points.py: 96 validation layouts in the training appearances, the same 96 in 24 validation
looks), beside the imitation-only twin (`--kd none`, trained here once). The students whose metrics files are
missing train as one stage graph (validation_points.train_students: --jobs at once, or one submitit job each;
the twin last), so a killed tuning resumes with what finished. Writes summary.json and SUMMARY.md: per variant, SR
per seed in both groups and its effect against the twin (the look the unit in the validation looks), and per method
the variant the rule picks: the highest SR in the validation looks pooled over the seeds; the default where it is
within 2 points of that. The chosen flags then go into reproduce.py's PUBLISHED_STUDENTS for `make compare`.
The windowed tuning (the rows before issue 56) is this script at commit 5317dcb.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from validation_points import (GROUPS, PlannedStudent, effect, interval, link, outcomes_of, stack_seeds,  # noqa: E402
                               study_dirs, study_parser, train_students)

from common.io import atomic_write_bytes, atomic_write_json, provenance  # noqa: E402

VARIANTS = {  # method: {variant: flags beyond --method}; the first is the method's default
    "robosaga": {"default": [], "share-0.25": ["--saga-share", "0.25"], "share-0.75": ["--saga-share", "0.75"],
                 "cap-1.0": ["--saga-cap", "1.0"]},
    "visarl": {"default": [], "frames-100": ["--visarl-frames", "100"], "steps-2000": ["--visarl-steps", "2000"],
               "frames-100-steps-2000": ["--visarl-frames", "100", "--visarl-steps", "2000"]},
    "cl4nav": {"default": [], "steps-6000": ["--cl4nav-steps", "6000"], "tau-0.2": ["--cl4nav-tau", "0.2"],
               "lr-head-3e-3": ["--lr-head", "3e-3"]},
}
TIE_PTS = 2.0  # the default stands where it is within this many points of the best variant


def main() -> None:
    parser = study_parser(__doc__, "runs/published_tuning_stateful", graph=True)
    parser.add_argument("--methods", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    opts, reproduction, run_dir, logs = study_dirs(parser)
    for name in ("data", "teacher.pt", "expert.pt"):
        link(run_dir / name, reproduction / name)
    students = {(method, variant): ["--method", method, *flags] for method in opts.methods
                for variant, flags in VARIANTS[method].items()}
    students[None, "imitation"] = []  # the twin, last: the variants first where a session ends mid-way
    name_of = lambda key: "imitation_none" if key[0] is None else f"{key[0]}_{key[1]}"  # noqa: E731
    train_students([PlannedStudent(run_dir, f"{name_of(key)}_s{seed}", seed, "none", flags)
                    for key, flags in students.items() for seed in opts.seeds], run_dir, opts, "tuning")

    def outcomes(name: str) -> dict:  # {group: (seeds, episodes)}
        return stack_seeds([outcomes_of(run_dir / f"{name}_s{seed}_metrics.json") for seed in opts.seeds])

    twin = outcomes("imitation_none")
    summary = {"command": "python " + " ".join(sys.argv), "provenance": provenance(), "seeds": opts.seeds,
               "twin": {g: 100 * float(twin[g].mean()) for g in GROUPS}, "methods": {}}
    lines = ["| method | variant | training appearances: SR per seed | effect vs imitation only | validation looks: "
             "SR per seed | pooled | effect vs imitation only (look the unit) |", "|-|-|-|-|-|-|-|"]
    for method in opts.methods:
        rows = {}
        for variant in VARIANTS[method]:
            got = outcomes(f"{method}_{variant}")
            rows[variant] = {"flags": students[method, variant]}
            for g in GROUPS:
                rows[variant][g] = {"sr_per_seed": [100 * float(x) for x in got[g].mean(axis=1)], "sr": 100 * float(got[g].mean()),
                                    "effect_vs_imitation": effect(got[g], twin[g], g, opts.draws)}
        sr = {k: r["validation_appearances"]["sr"] for k, r in rows.items()}
        best = max(sr, key=sr.get)
        chosen = "default" if sr["default"] >= sr[best] - TIE_PTS else best
        summary["methods"][method] = {"variants": rows, "chosen": chosen, "chosen_flags": rows[chosen]["flags"]}
        for k, r in rows.items():
            t, v = r["training_appearances"], r["validation_appearances"]
            lines.append(f"| {method} | {'**' + k + '**' if k == chosen else k} | {' / '.join(f'{x:.0f}' for x in t['sr_per_seed'])} | "
                         f"{interval(t['effect_vs_imitation'])} | {' / '.join(f'{x:.0f}' for x in v['sr_per_seed'])} | "
                         f"{v['sr']:.1f} | {interval(v['effect_vs_imitation'])} |")
    atomic_write_json(run_dir / "summary.json", summary)
    twin_line = (f"Imitation only (the twin): {summary['twin']['training_appearances']:.1f}% in the training appearances, "
                 f"{summary['twin']['validation_appearances']:.1f}% in the validation looks.")
    chosen = "; ".join(f"{m}: {s['chosen']} ({' '.join(s['chosen_flags'])})" for m, s in summary["methods"].items())
    text = "\n".join(lines) + f"\n\n{twin_line}\n\nChosen (bold): {chosen}.\n"
    atomic_write_bytes(run_dir / "SUMMARY.md", text.encode())
    print(text)


if __name__ == "__main__":
    main()
