"""Two finished reproductions compared episode by episode in the held-out looks: a policy of one against a policy of
the other, on the same layouts in the same looks on each seed (issue 56: the new default's students against the
windowed default's)

    python docs/experiments/paired_runs.py --new /work/runs_new/cpu --old /work/repro/runs/cpu
    python docs/experiments/paired_runs.py --new R1 --old R2 --pairs rgb_single_infonce:rgb_single_none
    python docs/experiments/paired_runs.py --new R --old R --pairs rgb_single_infonce:depth_single_none --seeds 1

Reads each run's eval/episodes.csv and seed_K/eval/episodes.csv (evaluate.py's). The held-out looks are the
verdict's sample (common.scenes.held_out_looks: proc-600000 on, 60 looks x 4 layouts at the cpu preset). Each pair
NEW:OLD gives the mean of new minus old in points, with its 95% interval resampling looks (common.stats.look_effect,
seeds x looks x layouts), as the README's verdict does. Prints one
JSON line; an episode one run has and the other lacks is an error naming it. --seeds keeps those seeds only (a
row trained on the first seed alone, against ours on it).
"""
from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
from common.cli import OneLineParser, user_error  # noqa: E402
from common.scenes import APPEARANCE_SEED_RANGES, HELD_OUT_LOOK_START, appearance_seed  # noqa: E402
from common.stats import look_effect  # noqa: E402

DEFAULT_PAIRS = ["rgb_single_infonce:rgb_single_infonce", "rgb_single_none:rgb_single_none",
                 "rgb_single_infonce:rgb_single_none"]


def held_out_outcomes(run: Path) -> dict:
    """{(seed, policy, look, layout_seed, goal_mode): 1.0 success / 0.0} over the held-out looks of every seed's
    evaluation in `run` (the first seed's in run/eval, seed K's in run/seed_K/eval)."""
    files = sorted([(1, run / "eval" / "episodes.csv")]
                   + [(int(p.parent.parent.name.split("_")[1]), p) for p in run.glob("seed_*/eval/episodes.csv")])
    if not files[0][1].is_file():
        user_error(f"--run {run}: {files[0][1]} missing (a finished make reproduce run directory, evaluated)")
    def held_out(scene: str) -> bool:  # a look of the verdict's sample (held_out_looks')
        seed = appearance_seed(scene)
        return seed is not None and HELD_OUT_LOOK_START <= seed < APPEARANCE_SEED_RANGES["eval"][1]
    outcomes = {}
    for seed, path in files:
        with open(path) as f:
            outcomes |= {(seed, r["policy"], r["scene"], r["layout_seed"], r["goal_mode"]): float(r["event"] == "success")
                         for r in csv.DictReader(f) if held_out(r["scene"])}
    return outcomes


def paired(new: dict, old: dict, new_policy: str, old_policy: str, draws: int, only_seeds=None) -> dict:
    """new_policy's held-out outcomes minus old_policy's on the same episodes (of only_seeds, where given):
    look_effect over (seeds, looks, layouts)."""
    keys = sorted(k for k in new if k[1] == new_policy and (not only_seeds or k[0] in only_seeds))
    if not keys:
        user_error(f"--pairs {new_policy}:{old_policy}: no held-out episodes of {new_policy} in --new"
                   + (f" of --seeds {' '.join(map(str, only_seeds))}" if only_seeds else ""))
    missing = [k for k in keys if (k[0], old_policy, *k[2:]) not in old]
    if missing:
        user_error(f"--pairs {new_policy}:{old_policy}: --old has no episode seed {missing[0][0]}, look "
                   f"{missing[0][2]}, layout {missing[0][3]} of {old_policy} (the runs must share their evaluation)")
    seeds, looks = sorted({k[0] for k in keys}), sorted({k[2] for k in keys})
    by_cell: dict = {}
    for k in keys:
        by_cell.setdefault((k[0], k[2]), []).append(new[k] - old[(k[0], old_policy, *k[2:])])
    layouts = max(len(v) for v in by_cell.values())
    diff = np.zeros((len(seeds), len(looks), layouts))  # (S, G, L)
    for (seed, look), values in by_cell.items():
        diff[seeds.index(seed), looks.index(look)] = values
    effect = look_effect(diff, draws)
    return {"new": new_policy, "old": old_policy, "episodes": len(keys), "seeds": seeds, "looks": len(looks),
            "sr_new": 100 * float(np.mean([new[k] for k in keys])),
            "sr_old": 100 * float(np.mean([old[(k[0], old_policy, *k[2:])] for k in keys])),
            "difference_pts": effect["effect_pts"], "ci95": effect["ci95"]}


def main(argv=None) -> None:
    parser = OneLineParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--new", required=True, help="a finished reproduction's run directory")
    parser.add_argument("--old", required=True, help="another, evaluated on the same held-out episodes")
    parser.add_argument("--pairs", nargs="+", default=DEFAULT_PAIRS, metavar="NEW:OLD",
                        help="policy names (evaluate.py's) of --new and of --old, compared")
    parser.add_argument("--draws", type=int, default=4000, help="bootstrap draws")
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help="only these training seeds' episodes (default: every seed --new has)")
    opts = parser.parse_args(argv)
    bad = [p for p in opts.pairs if p.count(":") != 1]
    if bad:
        user_error(f"--pairs {bad[0]}: expected NEW:OLD, two policy names")
    new, old = held_out_outcomes(Path(opts.new)), held_out_outcomes(Path(opts.old))
    results = [paired(new, old, *p.split(":"), opts.draws, opts.seeds) for p in opts.pairs]
    print(json.dumps({"new": str(opts.new), "old": str(opts.old), "pairs": results}))


if __name__ == "__main__":
    main()
