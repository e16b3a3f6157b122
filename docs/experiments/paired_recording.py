"""Does a paired recording make distillation carry over to new looks? (docs/experiments/paired_recording.md,
whose design this runs unchanged)

    python docs/experiments/paired_recording.py --reproduction runs/cpu --run-dir runs/paired_recording

A 2 x 2 of the recording: each pose in one look or two (K = 1, 2) at 24,000 or 12,000 images. P1-24k is
the reproduction's own recording; the other three are recorded here (collect_expert.py's record phase).
On each, the cpu preset's recipe P unchanged trains ours (`--kd infonce`) and its imitation-only twin
(`--kd none`) on seeds 1-3, every one distilled from the reproduction's seed-1 teacher, with closed-loop
validation only (validation_points.py: 96 validation layouts in the training appearances, the same 96
in 24 validation looks). Writes summary.json and SUMMARY.md: per variant SR and the effect in both
groups (the look the unit in the validation looks); the contrasts of the effect between variants
(K at each image count, the image count at each K; the same seeds and episodes, so paired); each
student's training time; and the design's rule once all four variants have run. Finished students and
recordings are kept and not redone.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from validation_points import (GROUPS, effect, interval, link, pair_trained, run, study_dirs,  # noqa: E402
                               study_parser, summarise, table, train_pair)

from common.io import atomic_write_bytes, atomic_write_json, provenance  # noqa: E402

RECORD = ["collect_expert.py", "--preset", "cpu", "--expert", "planner", "--phases", "record"]
# variant: the recording's flags (None: the reproduction's own recording, the cpu default's)
VARIANTS = {
    "P1-24k": None,
    "P2-24k": ["--appearances-per-episode", "2"],
    "P1-12k": ["--train-tuples", "12000"],
    "P2-12k": ["--appearances-per-episode", "2", "--train-tuples", "12000"],
}
# contrast: (variant a, variant b), read as effect(a) - effect(b)
CONTRASTS = {
    "K at 24,000 images": ("P2-24k", "P1-24k"),
    "K at 12,000 images": ("P2-12k", "P1-12k"),
    "images at K = 1": ("P1-24k", "P1-12k"),
    "images at K = 2": ("P2-24k", "P2-12k"),
}
MARGIN = 5.0  # points of validation-look SR that ours at P2-24k may lose against P1-24k (the design's rule)


def prepare(variant: str, reproduction: Path, variant_dir: Path, logs: Path) -> None:
    """The variant's run directory: its recording (recorded here unless it is the reproduction's) and the teacher."""
    variant_dir.mkdir(parents=True, exist_ok=True)
    link(variant_dir / "expert.pt", reproduction / "expert.pt")
    link(variant_dir / "teacher.pt", reproduction / "teacher.pt")
    if VARIANTS[variant] is None:
        link(variant_dir / "data", reproduction / "data")
    else:  # always called: the recording resumes where an interrupted one stopped
        run([sys.executable, *RECORD, "--run-dir", str(variant_dir), *VARIANTS[variant]],
            logs / f"collect_{variant}.log", "paired")


def main() -> None:
    parser = study_parser(__doc__, "runs/paired_recording")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS),
                        help="which variants to run now (the rule is applied once all four have run)")
    parser.set_defaults(seeds=[1, 2, 3])
    opts, reproduction, run_dir, logs = study_dirs(parser)
    summary = {"command": "python " + " ".join(sys.argv), "provenance": provenance(), "seeds": opts.seeds,
               "variants": {}, "contrasts": {}}
    diffs = {}  # variant -> {group: (seeds, episodes) of ours minus the twin}
    for variant in [v for v in VARIANTS if v in opts.variants]:
        variant_dir = run_dir / variant
        if not pair_trained(variant_dir, variant, opts.seeds):
            prepare(variant, reproduction, variant_dir, logs)
        # ours, base: {group: (seeds, episodes)} of the distilled student and its twin, recipe P unchanged
        ours, base, minutes = train_pair(variant_dir, variant, opts.seeds, [], logs, "paired", opts.device)
        summary["variants"][variant] = {**summarise(ours, base, opts.draws), "student_minutes": minutes}
        diffs[variant] = {g: ours[g] - base[g] for g in GROUPS}
    for label, (a, b) in CONTRASTS.items():
        if a in diffs and b in diffs:
            summary["contrasts"][label] = {"of": [a, b],
                                           **{g: effect(diffs[a][g], diffs[b][g], g, opts.draws) for g in GROUPS}}
    rows = summary["variants"]
    complete = set(rows) == set(VARIANTS)
    rule = {"complete": complete}
    if complete:  # the design's rule: K = 2 iff the K contrast at 24,000 images is above 0 and ours loses <= MARGIN
        k24 = summary["contrasts"]["K at 24,000 images"]["validation_appearances"]
        sr_loss = (rows["P1-24k"]["validation_appearances"]["sr_distilled"]
                   - rows["P2-24k"]["validation_appearances"]["sr_distilled"])
        rule.update(k_contrast_above_zero=k24["ci95"][0] > 0, ours_sr_loss_pts=sr_loss,
                    recording="K = 2" if k24["ci95"][0] > 0 and sr_loss <= MARGIN else "K = 1")
    summary["rule"] = rule
    atomic_write_json(run_dir / "summary.json", summary)
    lines = table(rows, "P2-24k" if rule.get("recording") == "K = 2" else "P1-24k" if complete else "")
    lines += ["", "| contrast of the effect | training appearances | validation looks (look the unit) |", "|-|-|-|"]
    lines += [f"| {label}: {c['of'][0]} minus {c['of'][1]} | {interval(c['training_appearances'])} | "
              f"{interval(c['validation_appearances'])} |" for label, c in summary["contrasts"].items()]
    lines += ["", "| variant | student minutes (each) |", "|-|-|"]
    lines += [f"| {k} | " + " / ".join(f"{m:.1f}" if m is not None else "?" for m in r["student_minutes"].values()) + " |"
              for k, r in rows.items()]
    verdict = (f"The rule: the cpu default's recording is {rule['recording']} (the K contrast at 24,000 images "
               f"{'above' if rule['k_contrast_above_zero'] else 'not above'} 0; ours at P2-24k "
               f"{-rule['ours_sr_loss_pts']:+.1f} points of validation-look SR against P1-24k)." if complete else
               f"Partial ({len(rows)} of the {len(VARIANTS)} variants): the rule is not applied yet.")
    text = "\n".join(lines) + f"\n\n{verdict}\n"
    atomic_write_bytes(run_dir / "SUMMARY.md", text.encode())
    print(text)


if __name__ == "__main__":
    main()
