"""Do the imitation-only students copy their last action? (docs/experiments/copycat.md, whose design this runs)

    python docs/experiments/copycat.py --runs stateful=/work/runs_new/cpu windowed=/work/repro/runs/cpu

For every reproduction named in --runs (LABEL=RUN_DIR), ours and the imitation-only twin on each seed and the first
seed's depth single-view student are fed the recording's test split (common.student_data.student_actions: the
recorded frames, a stateful student each episode from its start). At the change points (the tuples, other than an
episode's first, whose expert action moved most from the step before: the split's top tenth), the copy fraction is
the share where the student's action is nearer the expert's previous action than its current one. Paired
differences between students resample seeds and episodes (95% interval). Writes results/copycat.json (--out) and
prints the table and, where the runs are labelled stateful and windowed, the design's rule.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
from common.cli import OneLineParser, user_error  # noqa: E402
from common.dataset import EpisodeDataset, camera_from_meta  # noqa: E402
from common.io import atomic_write_json, provenance  # noqa: E402
from common.student import load_student  # noqa: E402
from common.student_data import load_tuples, student_actions  # noqa: E402

CHANGE_SHARE = 0.1  # the change points: this share of the split's steps, those whose expert action moved most
KEY = ("rgb_single_infonce", "rgb_single_none")  # ours and the twin, on every seed
FIRST_SEED_ONLY = ("depth_single_none",)


def change_points(action: np.ndarray, episode_start: np.ndarray, share: float = CHANGE_SHARE) -> np.ndarray:
    """(N,) bool: the tuples, other than an episode's first, whose ||a_t - a_(t-1)|| is in the top `share` of those."""
    step = np.zeros(len(action))
    follows = np.arange(len(action)) != episode_start  # a tuple with a step before it in its episode
    step[1:] = np.linalg.norm(action[1:] - action[:-1], axis=1)
    step[~follows] = -np.inf
    count = int(round(share * follows.sum()))
    chosen = np.zeros(len(action), bool)
    chosen[np.argsort(-step, kind="stable")[:count]] = True
    return chosen


def copies(predicted: np.ndarray, action: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(M,) bool at the M change points: the student's action is nearer the expert's previous one than its current."""
    at = np.flatnonzero(points)
    return (np.linalg.norm(predicted[at] - action[at - 1], axis=1) < np.linalg.norm(predicted[at] - action[at], axis=1))


def student_stats(predicted: np.ndarray, action: np.ndarray, points: np.ndarray) -> dict:
    squared = ((predicted - action) ** 2).mean(axis=1)
    return {"copy_fraction": float(copies(predicted, action, points).mean()),
            "ae_change_points": float(squared[points].mean()), "ae_elsewhere": float(squared[~points].mean())}


def paired_difference(a: np.ndarray, b: np.ndarray, episode: np.ndarray, draws: int, seed: int = 0) -> dict:
    """Copy fraction of a minus b in points, a and b (S, M) bools at the same M change points on S seeds, `episode`
    (M,) each point's episode: the pooled mean and a 95% interval resampling seeds and episodes (crossed)."""
    episodes = np.unique(episode)
    diff = a.astype(float) - b.astype(float)  # (S, M)
    by_episode = np.stack([diff[:, episode == e].sum(1) for e in episodes], 1)  # (S, E) sums
    counts = np.array([(episode == e).sum() for e in episodes])  # (E,)
    rng = np.random.default_rng(seed)
    boot = np.empty(draws)
    for k in range(draws):
        s, e = rng.integers(len(diff), size=len(diff)), rng.integers(len(episodes), size=len(episodes))
        boot[k] = by_episode[np.ix_(s, e)].sum() / (len(s) * counts[e].sum())
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return {"difference_pts": 100 * float(diff.mean()), "ci95": [100 * float(lo), 100 * float(hi)]}


def verdict(per_seed: dict, pooled: dict) -> str:
    """The design's rule. per_seed: {student: [copy fraction per seed]} for 'stateful twin', 'windowed twin',
    'stateful ours'; pooled: {'twin: stateful - windowed', 'stateful: twin - ours'} paired differences."""
    twin, windowed, ours = per_seed["stateful twin"], per_seed["windowed twin"], per_seed["stateful ours"]
    above = all(t > w and t > o for t, w, o in zip(twin, windowed, ours))
    if above and all(d["ci95"][0] > 0 for d in pooled.values()):
        return "supported"
    if any(d["ci95"][1] < 0 for d in pooled.values()) or all(t < w for t, w in zip(twin, windowed)):
        return "contradicted"
    return "undecided"


def main(argv=None) -> None:
    parser = OneLineParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", nargs="+", required=True, metavar="LABEL=RUN_DIR",
                        help="finished reproductions on the same recording, each with a label")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3], help="the training seeds to read")
    parser.add_argument("--draws", type=int, default=4000, help="bootstrap draws")
    parser.add_argument("--out", default="results/copycat.json", help="where the numbers go")
    opts = parser.parse_args(argv)
    runs = dict(r.split("=", 1) for r in opts.runs if "=" in r)
    if len(runs) != len(opts.runs):
        user_error(f"--runs {' '.join(opts.runs)}: expected LABEL=RUN_DIR for each, distinct labels")
    torch.set_num_threads(2)
    results, copied, action = {}, {}, None
    for label, run in runs.items():
        run = Path(run)
        data = EpisodeDataset(run / "data" / "test")
        max_depth = camera_from_meta(data.meta)["max_depth"]
        if action is None:
            action, starts = data.action, data.tuple_episode_start
            points = change_points(action, starts)
            episode = np.searchsorted(np.unique(starts), starts[points], side="right")  # (M,) each point's episode
        elif not np.array_equal(data.action, action):
            user_error(f"--runs {label}={run}: its test split is not the first run's (the runs must share a recording)")
        tuples = {m: load_tuples(data, m, "single") for m in ("rgb", "depth")}
        for name in (*KEY, *FIRST_SEED_ONLY):
            for seed in opts.seeds if name in KEY else opts.seeds[:1]:
                path = (run if seed == 1 else run / f"seed_{seed}") / f"{name}.pt"
                if not path.is_file():
                    user_error(f"--runs {label}={run}: {path} missing (a finished make reproduce run, seeds "
                               f"{' '.join(map(str, opts.seeds))})")
                model, _ = load_student(path)
                predicted = student_actions(model, tuples[model.modality], model.window, max_depth)
                results.setdefault(label, {}).setdefault(name, {})[f"seed_{seed}"] = student_stats(predicted, action, points)
                copied[label, name, seed] = copies(predicted, action, points)
                print(f"[copycat] {label} {name} seed {seed}: {results[label][name][f'seed_{seed}']}", flush=True)
    summary = {"command": "python " + " ".join(sys.argv), "provenance": provenance(), "runs": runs,
               "change_points": int(points.sum()), "tuples": len(action), "students": results,
               "repeat_previous_action_ae": float(((action - np.roll(action, 1, axis=0)) ** 2).mean(axis=1)[
                   np.arange(len(action)) != starts].mean())}  # over the tuples with a step before them
    lines = ["| run | student | copy fraction per seed | AE at change points | AE elsewhere |", "|-|-|-|-|-|"]
    for label, students in results.items():
        for name, seeds in students.items():
            cells = [" / ".join(f"{s[k]:.3f}" if k != "copy_fraction" else f"{100 * s[k]:.1f}%" for s in seeds.values())
                     for k in ("copy_fraction", "ae_change_points", "ae_elsewhere")]
            lines.append(f"| {label} | {name} | " + " | ".join(cells) + " |")
    if {"stateful", "windowed"} <= set(runs):
        stack = lambda label, name: np.stack([copied[label, name, s] for s in opts.seeds])  # noqa: E731
        pooled = {"twin: stateful - windowed": paired_difference(stack("stateful", KEY[1]), stack("windowed", KEY[1]),
                                                                 episode, opts.draws),
                  "stateful: twin - ours": paired_difference(stack("stateful", KEY[1]), stack("stateful", KEY[0]),
                                                             episode, opts.draws)}
        frac = lambda label, name: [results[label][name][f"seed_{s}"]["copy_fraction"] for s in opts.seeds]  # noqa: E731
        summary["pooled"] = pooled
        summary["verdict"] = verdict({"stateful twin": frac("stateful", KEY[1]), "windowed twin": frac("windowed", KEY[1]),
                                      "stateful ours": frac("stateful", KEY[0])}, pooled)
        lines += [""] + [f"- copy fraction, {k}: {d['difference_pts']:+.1f} [{d['ci95'][0]:+.1f}, {d['ci95'][1]:+.1f}] "
                         f"points" for k, d in pooled.items()] + ["", f"The rule: the copycat explanation is "
                                                                      f"**{summary['verdict']}**."]
    atomic_write_json(ROOT / opts.out, summary)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
