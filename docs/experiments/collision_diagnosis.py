"""Where the students collide (issue 56, its diagnosis): a reproduction's seed-1 policies on validation looks
and layouts only, every collision's geometry (common/collisions.py), a figure, and a few failure videos.

    python docs/experiments/collision_diagnosis.py --reproduction runs/cpu

Drives ours, its imitation-only twin, the depth single-view student and the omni-depth teacher of the
reproduction's first seed on train_student.py's validation episodes (`--validation-episodes 96
--validation-appearances 24`: 96 validation layouts, episode i in validation look i mod 24), in evaluate.py's
rollout workers, 16 a batch in the validation's order (so each student's outcomes are its metrics file's, where
it was validated with those flags). For every collision: the contact's bearing from the heading, whether the
point was inside the front camera's 110 degrees at contact, in the last T frames (the student's window; the
paper's 5 for a student whose LSTM state carries over the episode) and in the last 2 s, and the last command's
direction. Writes results/collision_diagnosis.json (committed), docs/figures/collision_diagnosis.png and, under the
reproduction's collision_diagnosis/videos/, the first --videos collisions of ours beside the view (contact outside
the front view), each beside the twin and the teacher on the same episode (common/videos.py). With --baseline (an earlier run's summary, on the same validation
episodes), every policy in both is paired with its earlier self episode by episode: success, a collision beside
the view, one inside it; this run minus the baseline, the look the unit (validation_points.effect).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from validation_points import effect  # noqa: E402
from common.cli import available_cores, user_error  # noqa: E402
from common.collisions import collision_summary, collisions_of, frames_in_sight  # noqa: E402
from common.dagger import VALIDATION_BATCH, validation_episode_options  # noqa: E402
from common.dataset import EpisodeDataset, camera_from_meta  # noqa: E402
from common.figures import save_figure  # noqa: E402
from common.io import atomic_write_json, provenance  # noqa: E402
from common.rollouts import episode_chunk_job, setup_episode_worker  # noqa: E402
from common.scenes import validation_appearances  # noqa: E402
from common.student import load_student  # noqa: E402
from common.videos import film  # noqa: E402
from common.workers import worker_pool  # noqa: E402

POLICIES = {"rgb_single_infonce": "ours", "rgb_single_none": "RGB single, imitation only",
            "depth_single_none": "depth single, imitation only", "teacher": "omni-depth teacher"}
MAX_STEPS = 300  # the cpu preset's episode limit (evaluate.py --max-steps)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--reproduction", default="runs/cpu", help="a finished make reproduce run directory (seed 1)")
    parser.add_argument("--episodes", type=int, default=96, help="validation episodes per policy")
    parser.add_argument("--looks", type=int, default=24, help="validation looks they cycle through")
    parser.add_argument("--videos", type=int, default=3, help="ours' first collisions beside the view, filmed")
    parser.add_argument("--out", default="results/collision_diagnosis.json", help="the summary (committed)")
    parser.add_argument("--figure", default="docs/figures/collision_diagnosis.png", help="the figure (committed)")
    parser.add_argument("--baseline", default=None, help="an earlier run's summary (its --out) on the same episodes, "
                                                         "to pair every policy in both with, episode by episode")
    parser.add_argument("--video-dir", default=None, help="where the videos go (default: the reproduction's "
                                                          "collision_diagnosis/videos/)")
    opts = parser.parse_args()
    if opts.episodes < 1 or opts.looks < 1 or opts.videos < 0:
        user_error(f"--episodes {opts.episodes} / --looks {opts.looks} / --videos {opts.videos}: expected >= 1, >= 1, >= 0")
    run = (ROOT / opts.reproduction).resolve()
    baseline = None
    if opts.baseline:
        try:
            baseline = json.loads((ROOT / opts.baseline).read_text())
            if (baseline["episodes"], baseline["looks"]) != (opts.episodes, list(validation_appearances(opts.looks))):
                user_error(f"--baseline {opts.baseline}: {baseline['episodes']} episodes in looks {baseline['looks']}, "
                           f"expected this run's {opts.episodes} in {opts.looks} validation looks")
        except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
            user_error(f"--baseline {opts.baseline}: not a collision_diagnosis.py summary ({e})")
    if opts.episodes % opts.looks:
        user_error(f"--episodes {opts.episodes}: expected a multiple of --looks {opts.looks} (each look its layouts)")
    files = {n: run / f"{n}.pt" for n in POLICIES}
    missing = [str(p) for p in files.values() if not p.is_file()]
    if missing:
        user_error(f"--reproduction {opts.reproduction}: {missing} missing (run make reproduce first)")
    meta = EpisodeDataset(run / "data" / "train").meta
    camera = camera_from_meta(meta)
    looks = tuple(validation_appearances(opts.looks))
    options = [validation_episode_options(i, looks) for i in range(opts.episodes)]
    students = {n: load_student(p)[0] for n, p in files.items() if n != "teacher"}
    windows = {n: frames_in_sight(m.window, m.memory) for n, m in students.items()}
    window = windows["rgb_single_infonce"]  # T for the teacher's rows: ours' (the paper's T where ours has no window)
    jobs = {n: [(n, 0, o["scene"], i) for i, o in enumerate(options)] for n in files}
    chunks = [jobs[n][s:s + VALIDATION_BATCH] for n in files for s in range(0, opts.episodes, VALIDATION_BATCH)]
    pool_args = (available_cores(), setup_episode_worker, {n: str(p) for n, p in files.items()}, meta["expert"], camera,
                 MAX_STEPS, "torch", "fp32")
    with worker_pool(*pool_args, jobs=len(chunks)) as pool:
        episodes = {job: r for done in pool.imap_unordered(episode_chunk_job, [[(j, options[j[3]]) for j in c]
                                                                               for c in chunks]) for job, r in done}

    def options_of(block, scene, i):  # a job's key is (0, scene, validation episode i)
        return options[i]

    rows, summary, layouts = {}, {}, {}
    for name in files:
        rows[name] = geometries = collisions_of({job[1:]: episodes[job] for job in jobs[name]}, options_of,
                                                camera["hfov_deg"], windows.get(name, window), layouts)
        outcomes = [episodes[job]["event"] for job in jobs[name]]
        summary[name] = {"method": POLICIES[name], "success_rate": outcomes.count("success") / len(outcomes),
                         "timeouts": outcomes.count("timeout"), "window": windows.get(name, window),
                         "outcomes": [e == "success" for e in outcomes], **collision_summary(geometries, len(outcomes))}
    # Both directions of the key pair's difference, episode by episode: which collisions distillation removed.
    ours, twin = (np.array(summary[n]["outcomes"]) for n in ("rgb_single_infonce", "rgb_single_none"))
    result = {"what": "issue 56's diagnosis: seed-1 policies of a reproduction on validation looks and layouts",
              "reproduction": str(opts.reproduction), "episodes": opts.episodes, "looks": list(looks),
              "provenance": provenance(), "policies": summary, "collisions": rows,
              "key_pair": {"only_ours": int((ours & ~twin).sum()), "only_twin": int((~ours & twin).sum())}}
    if baseline is not None:
        result["against_baseline"] = {"baseline": opts.baseline, **against_baseline(result, baseline),
                                      "baseline_commit": baseline.get("provenance", {}).get("commit")}
    atomic_write_json(ROOT / opts.out, result)
    print("| policy | SR | collisions | in view at contact | beside | seen in last T | seen in last 2 s | forward | "
          "abs. bearing quartiles |\n|-|-|-|-|-|-|-|-|-|")
    for name, s in summary.items():
        q = s["abs_bearing_quartiles_deg"]
        print(f"| {s['method']} | {100 * s['success_rate']:.1f}% | {s['collisions']} | {s['in_view_at_contact']} | "
              f"{s['beside_at_contact']} | {s['in_view_in_window']} | {s['in_view_in_recent']} | {s['moving_forward']} | "
              + (" / ".join(f"{x:.0f}" for x in q) if q else "-") + " |")
    if baseline is not None:
        print(f"\nthis run minus {opts.baseline}, paired by episode, the look the unit (points [95%]):\n"
              "| policy | success | beside the view | in the view | episodes that differ |\n|-|-|-|-|-|")
        for name, p in result["against_baseline"]["policies"].items():
            cells = " | ".join(f"{p[k]['effect_pts']:+.1f} [{p[k]['ci95'][0]:+.1f}, {p[k]['ci95'][1]:+.1f}]"
                               for k in ("success", "beside", "in_view"))
            print(f"| {POLICIES[name]} | {cells} | {p['episodes_differing']} |")
    figure(rows, summary, camera["hfov_deg"], ROOT / opts.figure)
    # Videos: ours' first collisions beside the view, each beside the twin and the teacher on that episode.
    beside = [g["episode"] for g in rows["rgb_single_infonce"] if not g["in_view_at_contact"]][:opts.videos]
    plan = [{"kind": "beside", "group": "validation", "key": (0, options[i]["scene"], i), "file": f"beside_episode{i}.mp4",
             "policies": ["rgb_single_infonce", "rgb_single_none", "teacher"]} for i in beside]
    if plan:  # each episode driven again in its chunk and checked against the one scored above (common/videos.py)
        film(plan, {n: {"method": m} for n, m in POLICIES.items()}, episodes, chunks, options_of,
             Path(opts.video_dir or run / "collision_diagnosis" / "videos"), camera, pool_args)
    print(f"[diagnosis] {ROOT / opts.out}; {ROOT / opts.figure}")


def episode_indicators(result: dict, name: str) -> dict[str, np.ndarray]:
    """One policy's (episodes,) booleans in a summary: success, a collision beside the front view, one inside it
    (an episode ends at its first collision, so it has at most one)."""
    n = result["episodes"]
    beside, in_view = np.zeros(n, bool), np.zeros(n, bool)
    for g in result["collisions"][name]:
        (in_view if g["in_view_at_contact"] else beside)[g["episode"]] = True
    return {"success": np.array(result["policies"][name]["outcomes"], bool), "beside": beside, "in_view": in_view}


def against_baseline(result: dict, baseline: dict) -> dict:
    """Every policy in both summaries, this run minus the baseline episode by episode (validation episode i in
    look i mod G, as a student's validation: validation_points.effect, one seed)."""
    out = {}
    for name in [n for n in result["policies"] if n in baseline["policies"]]:
        new, old = episode_indicators(result, name), episode_indicators(baseline, name)
        out[name] = {**{k: effect(new[k][None].astype(float), old[k][None].astype(float), "validation_appearances",
                                  4000, len(result["looks"])) for k in new},
                     "episodes_differing": int((new["success"] != old["success"]).sum())}
    return {"policies": out}


def figure(rows: dict, summary: dict, hfov: float, path: Path) -> None:
    """One panel per policy: its collisions' contact bearings (degrees from the heading, + left), stacked by
    whether the point had been in the front view in the last 2 s; the front camera's edges marked."""
    fig, axes = plt.subplots(1, len(rows), figsize=(3.2 * len(rows), 2.8), sharey=True)
    bins = np.arange(-180, 181, 20)
    for ax, (name, geometries) in zip(axes, rows.items()):
        seen = [g["bearing_deg"] for g in geometries if g["in_view_in_recent"]]
        unseen = [g["bearing_deg"] for g in geometries if not g["in_view_in_recent"]]
        ax.hist([seen, unseen], bins=bins, stacked=True, color=["tab:orange", "tab:gray"],
                label=["in view within the last 2 s", "never in view in the last 2 s"])
        for edge in (-hfov / 2, hfov / 2):
            ax.axvline(edge, color="k", lw=0.8, ls="--")
        s = summary[name]
        ax.set_title(f"{s['method']}\nSR {100 * s['success_rate']:.0f}%, {s['collisions']} collisions", fontsize=8)
        ax.set_xlabel("contact bearing (deg, + left)", fontsize=8)
        ax.set_xticks([-180, -90, -55, 0, 55, 90, 180])
        ax.tick_params(labelsize=7)
    axes[0].set_ylabel("collisions", fontsize=8)
    axes[0].legend(fontsize=6, loc="upper left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path)

if __name__ == "__main__":
    main()
