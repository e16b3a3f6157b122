"""Stage 4: evaluate every policy of a run in closed loop, paired, in the training scenes (new
layouts) and in held-out appearances; the distillation effect pooled over seeds with layouts as
the unit; the embeddings across appearances; results.json and REPORT.md (paper IV-B, IV-C).

    python evaluate.py --run-dir runs/cpu --preset cpu [--policies expert teacher rgb_single_infonce]
    python evaluate.py --run-dir runs/cpu --pool-seed-dirs runs/cpu/seed_2 runs/cpu/seed_3   # what make reproduce runs

Reads:  runs/NAME/data/train/meta.json (the camera and the expert), expert.pt, teacher.pt and every
        student checkpoint <name>.pt written by train_student.py (or those named by --policies);
        with --pool-seed-dirs, those directories' eval/episodes.csv (the same episodes, other seeds).
Writes: runs/NAME/eval/results.json (every number, `distillation_effect` among them, and the git
        commit), eval/REPORT.md (tables laid out as the paper's Tables II and III, the paper's rows
        beside ours where one corresponds), eval/episodes.csv (one row per episode and policy),
        eval/*.png (trajectories, the effect, embedding similarity, t-SNE, attention), eval/episodes/<name>.npz
        (each policy's episodes, which a later run with the same checkpoint, settings and code reads
        instead of driving them again: --reuse-episodes, on by default), eval/videos/*.mp4 (if asked).
Next:   python export_onnx.py --run-dir runs/NAME

The protocol (docs/experiments/unit_of_appearance.md). The held-out claim is about a new look drawn from the
procedural generator, a new layout, a new training seed, so the look is the unit: the verdict's group ('test') is
`--held-out-looks` (60) procedural looks proc-600000 ... from the reserved evaluation appearance range
(common/scenes.py; no training stage may draw from it), `--layouts-per-look` (4) layouts each. Beside it, never
pooled into it: the named test scenes `night` and `desert` (hand-designed, not a sample: a row each), the user's own
`--test-appearance-seeds` (a group of their own), and the training appearances on new layouts (the data's pool,
meta.json "scenes"; a larger pool is cycled through four blocks of layouts, the same layouts whatever the pool:
evaluation_keys). Layouts: every (scene, episode) has a layout of its own, from the evaluation layout-seed range
(disjoint from every layout used in training), so N episodes are N layouts; every policy, and every seed's policies,
drive exactly the same episodes (pairing). Static and circling goals alternate, densities spread over the training
range. Each policy drives as on a robot: the expert from its state, the teacher from the omni depth, a student from
its own window of the last T frames (one encoder pass per step); the world renders only the cameras the policy uses.
Success: within 0.3 m of the goal without a collision. MD: the path length driven until the episode ended. SR
intervals are Wilson 95% intervals over layouts, and for the held-out looks also with the look as the unit.

The distillation effect (`distillation_effect` in results.json): ours (RGB single view + InfoNCE) minus the RGB
single-view student trained alike without distillation, in success-rate points, over every (seed, look, layout); for
the held-out looks the 95% interval resamples seeds and looks (each drawn look with its layouts) and the permutation
test flips looks; for each named test scene, the user's looks and the training scenes, seeds and layouts
(common/stats.py); and the smallest effect the design could detect. `by_look`: each look's SR and effect, the looks
where each policy fails most, rank correlations with the looks' properties.

Embeddings (common/embeddings.py): similarity, t-SNE and cross-appearance retrieval of expert trajectories on
shared layouts rendered under the training scenes, the named test scenes and six held-out looks (paper IV-B); the
z2-vs-z1 alignment in three splits. Collisions (common/collisions.py, results.json "collisions"): each one's contact
bearing and whether the front camera saw it. Videos (--videos, --paired-videos, --videos-failures: eval/videos/,
common/videos.py): the scored episodes driven again. Figures: common/figures.py; REPORT.md: common/eval_report.py.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from common.cli import args_summary, available_cores, check_run_dir, parse_args, user_error, user_errors
from common.dataset import EpisodeDataset, camera_from_meta
from common.embeddings import (alignment_with_teacher, attention_figure, cross_appearance_retrieval, expert_trajectories,
                               scene_embeddings, similarity_summary, trajectory_embeddings)
from common.eval_report import effect_text, write_report
from common.figures import plot_effect, plot_look_effects, plot_similarity, plot_trajectories, plot_tsne
from common.geometry import LAYOUT_SEED_SPLITS, spread_density
from common.episode_store import (episode_fingerprint, load_episodes, policies_in, pooled_seed_episodes, save_episodes,
                                  write_episodes_csv)
from common.io import atomic_write_json, provenance
from common.policy_labels import CHECKED_FIELDS, describe_policy
from common.probe import probe_policies
from common.scenes import (APPEARANCE_SEED_RANGES, HELD_OUT_LOOK_START, TEST_SCENES, TRAIN_SCENES, appearance_properties,
                            get_scene, held_out_appearances, held_out_looks)
from common.stats import Z95, look_bootstrap, look_effect, paired_effect, sign_test, spearman, wilson_interval
from common.collisions import collisions_by_group
from common.rollouts import episode_chunk_job, episode_chunks, setup_episode_worker
from common.videos import check_video_flags, film, video_plan
from common.student import load_student
from common.teacher import load_teacher
from common.workers import worker_pool
from common.world import CameraModel, World


@dataclass
class Args:
    run_dir: str = "runs/cpu"
    """the run directory: reads the checkpoints, writes eval/"""
    preset: str = "cpu"
    seed: int = 1
    """the training seed of this run directory's policies (recorded; seeds the t-SNE)"""
    policies: tuple[str, ...] = ()
    """policies to evaluate: 'expert', 'teacher' and student names (<name>.pt); empty: all in the run"""
    episodes_per_scene: int = 30
    """closed-loop episodes per training scene, named test scene and look of your own, each on a layout
    of its own (the paper: 20 per scene)"""
    held_out_looks: int = 60
    """the held-out verdict's sample: procedural looks proc-600000 ... from the reserved evaluation range
    (the look is the unit of 'unseen appearance')"""
    layouts_per_look: int = 4
    """layouts of each of those looks"""
    test_appearance_seeds: tuple[int, ...] = ()
    """looks 'proc-<seed>' of your own (not in the reserved training range), a group of their own beside
    the verdict (500000 ... 500005: the six looks of the protocol before the look became the unit)"""
    pool_seed_dirs: tuple[str, ...] = ()
    """other seeds' run directories (evaluated with this protocol) whose episodes of ours and the
    imitation-only RGB single student are pooled with this run's for the distillation effect"""
    max_steps: int = 300
    """time limit of an episode (control steps, 30 s)"""
    similarity_trajectories: int = 4
    """expert trajectories on shared layouts rendered under every scene (similarity, t-SNE, retrieval)"""
    similarity_steps: int = 60
    """poses per trajectory used there"""
    attention_samples: int = 4
    """held-out test frames shown with attention maps (--attention)"""
    attention: str = "fullgrad"
    """the attention figure's maps: fullgrad (the paper's FullGrad, common/saliency.py) or grad-cam"""
    alignment_episodes: int = 32
    """distinct episodes per alignment group (z2 vs z1): each group holds one tuple of each"""
    alignment_groups: int = 8
    """random groups per alignment split"""
    probe_tuples: int = 2000
    """training tuples the linear probe of every embedding is fitted on (scored on half as many test tuples; 0: none)"""
    bootstrap_draws: int = 4000
    """pigeonhole-bootstrap draws for the effect's interval"""
    workers: int = 2
    """rollout processes (the cpu preset: the cores this process may use; no episode depends on the count)"""
    batch_episodes: int = 16
    """a torch student's episodes driven together, one forward per step for all (1: one at a time; ~30 MB each)"""
    torch_threads: int = 2
    """torch threads of the main process (the embedding analyses)"""
    backend: str = "torch"
    """torch, or onnx: the students and the teacher run through ONNX Runtime from export/ (written by
    export_onnx.py; results go to eval_onnx/ instead of eval/)"""
    onnx_precision: str = "fp32"
    """with --backend onnx: fp32 or fp16 files"""
    videos: int = 0
    """MP4s of each filmed policy's first N episodes in each filmed group, in eval/videos/ (common/videos.py)"""
    video_policies: tuple[str, ...] = ()
    """the policies --videos films (empty: every evaluated one)"""
    video_groups: tuple[str, ...] = ()
    """the groups filmed: train, test (held-out looks), named, extra (your looks); empty: every group of the run"""
    paired_videos: int = 0
    """the first N episodes of each filmed group with ours and its imitation-only twin side by side, one MP4 each"""
    videos_failures: int = 0
    """the first N held-out episodes ours fails, each beside what the twin and the teacher did there"""
    reuse_episodes: bool = True
    """read a policy's episodes from eval/episodes/<name>.npz, written by an earlier run, where its checkpoint,
    the episode settings and the code (evaluate.py, common/) are byte for byte the same, instead of driving them
    again (torch backend; make compare after make reproduce drives only the new rows)"""


PRESETS = {
    "smoke": dict(episodes_per_scene=2, held_out_looks=2, layouts_per_look=2, max_steps=30, similarity_trajectories=2,
                  similarity_steps=12, attention_samples=2, alignment_episodes=2, alignment_groups=2, probe_tuples=40,
                  bootstrap_draws=500, workers=2),
    "cpu": dict(workers=available_cores()),
    "paper": dict(similarity_trajectories=8),
}
EVAL_SEED_BASE = LAYOUT_SEED_SPLITS["eval_closed_loop"][0]
EPISODES_PER_SCENE_MAX = 1000  # block k's layouts are EVAL_SEED_BASE + 1000 k + i (blocks 0-19)
LOOK_BLOCK = 100  # look j of the verdict's sample is block LOOK_BLOCK + j ...
LOOK_LAYOUT_OFFSET, LAYOUTS_PER_LOOK_MAX = 20_000, 50  # ... and its layouts EVAL_SEED_BASE + 20000 + 50 j + i
SHARED_LAYOUT_BASE = EVAL_SEED_BASE + 90_000  # the embedding analyses' shared layouts (scene-independent)
LOOKS_MAX = (SHARED_LAYOUT_BASE - EVAL_SEED_BASE - LOOK_LAYOUT_OFFSET) // LAYOUTS_PER_LOOK_MAX  # up to those
OWN_LOOKS_MAX = LOOK_LAYOUT_OFFSET // EPISODES_PER_SCENE_MAX - len(TRAIN_SCENES) - len(TEST_SCENES)  # blocks 6-19
EMBEDDING_LOOKS = 6  # the embedding analyses render the training scenes, the named test scenes and this many looks
ALIGNMENT_LAYOUT_BASE = SHARED_LAYOUT_BASE + 5_000  # the alignment splits' new layouts
KEY_PAIR = ("ours", "RGB single, imitation only")  # the methods of the distillation effect


def policy_files(run_dir: Path, names) -> dict[str, Path]:
    """{name: checkpoint} for 'expert', 'teacher' and the students (every <name>.pt but *_last.pt)."""
    found = {"expert": run_dir / "expert.pt", "teacher": run_dir / "teacher.pt"}
    for path in sorted(run_dir.glob("*.pt")):
        if path.stem not in ("expert", "teacher", "expert_training") and not path.stem.endswith("_last"):
            found[path.stem] = path
    if not names:
        return {n: p for n, p in found.items() if p.is_file() or n == "expert"}
    missing = [n for n in names if n not in found or not (found[n].is_file() or n == "expert")]
    if missing:
        user_error(f"no checkpoint for {missing} in {run_dir} (found: "
                         f"{sorted(n for n, p in found.items() if p.is_file())})")
    return {n: found[n] for n in names}


# ----------------------------------------------------------------------------------------------
# The episodes each group drives (driven in rollout workers: common/rollouts.py)
# ----------------------------------------------------------------------------------------------
def evaluation_keys(pool: list[str], looks: list[str], layouts_per_look: int, episodes_per_scene: int,
                    own_looks: list[str] = ()) -> dict:
    """The episodes (block, scene, i) of each group: 'train', len(TRAIN_SCENES) blocks of layouts
    in the data's training appearance pool, block k's episode i rendered in pool[(k + 4 i) % len(pool)]
    (for the named pool: block k is scene k, the original protocol); 'test', the verdict's sample,
    look j's layouts in block LOOK_BLOCK + j, look by look; 'named', one block per named test scene
    (blocks 4, 5: the episodes of every earlier protocol); 'extra', one block per look of the user's
    own. Layouts follow the block, never the pool: runs trained on any pool drive the same layouts,
    and the same held-out episodes exactly."""
    blocks = len(TRAIN_SCENES)
    return {"train": [(k, pool[(k + blocks * i) % len(pool)], i) for k in range(blocks) for i in range(episodes_per_scene)],
            "test": [(LOOK_BLOCK + j, s, i) for j, s in enumerate(looks) for i in range(layouts_per_look)],
            "named": [(blocks + j, s, i) for j, s in enumerate(TEST_SCENES) for i in range(episodes_per_scene)],
            "extra": [(blocks + len(TEST_SCENES) + j, s, i) for j, s in enumerate(own_looks)
                      for i in range(episodes_per_scene)]}


def episode_options(scene_index: int, scene: str, index: int) -> dict:
    """Episode `index` of block `scene_index` (evaluation_keys), rendered in `scene`: a layout of its
    own (no two episodes share a layout), the same for every policy and every seed."""
    if scene_index >= LOOK_BLOCK:  # a look of the verdict's sample: few layouts each, packed
        if not 0 <= index < LAYOUTS_PER_LOOK_MAX or scene_index - LOOK_BLOCK >= LOOKS_MAX:
            raise ValueError(f"look {scene_index - LOOK_BLOCK}, layout {index}: at most {LOOKS_MAX} looks of "
                             f"{LAYOUTS_PER_LOOK_MAX} layouts")
        k = LOOK_LAYOUT_OFFSET + LAYOUTS_PER_LOOK_MAX * (scene_index - LOOK_BLOCK) + index
    elif not 0 <= index < EPISODES_PER_SCENE_MAX or EPISODES_PER_SCENE_MAX * scene_index >= LOOK_LAYOUT_OFFSET:
        raise ValueError(f"episode index {index} outside [0, {EPISODES_PER_SCENE_MAX}) or block {scene_index} "
                         f"past the looks' layouts")
    else:
        k = EPISODES_PER_SCENE_MAX * scene_index + index
    return {"layout_seed": EVAL_SEED_BASE + k, "scene": scene, "goal_mode": ("static", "circle")[index % 2],
            "density": spread_density(k)}


def shared_layout_options(index: int) -> dict:
    """The embedding analyses' layout `index`: one layout rendered under every scene."""
    return {"layout_seed": SHARED_LAYOUT_BASE + index, "scene": "lab", "goal_mode": ("static", "circle")[index % 2],
            "density": spread_density(index)}


# ----------------------------------------------------------------------------------------------
# Metrics (the statistics themselves are in common/stats.py)
# ----------------------------------------------------------------------------------------------
def summarize(results: list[dict]) -> dict:
    n = len(results)
    events = [r["event"] for r in results]
    successes = events.count("success")
    distance = np.array([r["distance_moved"] for r in results]) if n else np.zeros(0)
    times = [r["time_to_goal"] for r in results if r["time_to_goal"] is not None]
    policy_ms = np.concatenate([r["policy_ms"] for r in results]) if n else np.zeros(0)
    return {"episodes": n, "success_rate": successes / n if n else None, "success_ci95": wilson_interval(successes, n),
            "collision_rate": events.count("collision") / n if n else None,
            "timeout_rate": events.count("timeout") / n if n else None,
            "moving_distance_mean": float(distance.mean()) if n else None,
            "moving_distance_std": float(distance.std()) if n else None,
            "time_to_goal_mean": float(np.mean(times)) if times else None,
            "policy_ms_mean": float(policy_ms.mean()) if len(policy_ms) else None,
            "policy_ms_p99": float(np.percentile(policy_ms, 99)) if len(policy_ms) else None}


def paired_comparison(ours: list[dict], baseline: list[dict], draws: int = 4000, layouts_per_look: int = 0) -> dict:
    """Success on the same episodes (one seed, one layout each): the discordant pairs, the exact sign
    test, and the effect with its layout-bootstrap interval and permutation p (common/stats.py); with
    layouts_per_look, the episodes are looks of that many layouts each, look by look, and the look is
    the unit of the interval and the test."""
    a = np.array([r["event"] == "success" for r in ours])
    b = np.array([r["event"] == "success" for r in baseline])
    only_ours, only_base = int((a & ~b).sum()), int((~a & b).sum())
    out = {"episodes": len(a), "both": int((a & b).sum()), "only_ours": only_ours, "only_baseline": only_base,
           "neither": int((~a & ~b).sum()), "success_difference": float(a.mean() - b.mean()),
           "sign_test_p": sign_test(only_ours, only_base)}
    diff = a.astype(float) - b.astype(float)
    if layouts_per_look and len(a) >= 2 * layouts_per_look:
        out["effect"] = look_effect(diff.reshape(1, -1, layouts_per_look), draws)
    elif len(a) >= 2:
        out["effect"] = paired_effect(diff[None], draws)
    return out


def look_sr_interval(results: list[dict], layouts_per_look: int, draws: int) -> list[float]:
    """A success rate's 95% interval with the look as the unit (looks resampled, each with its layouts)."""
    success = np.array([r["event"] == "success" for r in results], dtype=np.float64).reshape(1, -1, layouts_per_look)
    boot = look_bootstrap(success, draws)
    return [float(np.quantile(boot, 0.025)), float(np.quantile(boot, 0.975))]


def success_matrix(episodes: dict, name: str, keys: list[tuple]) -> np.ndarray:
    """(L,) 1.0 where policy `name` succeeded on episode (scene_index, scene, i) of `keys`."""
    return np.array([episodes[(name, *k)]["event"] == "success" for k in keys], dtype=np.float64)


def pooled_pair(names: tuple[str, str], episodes: dict, keys: dict, pool_seed_dirs, draws: int, run_dir: Path,
                layouts_per_look: int) -> dict:
    """Policy names[0] minus names[1] in success-rate points over this run's episodes and those of every
    pooled seed directory, for each group of scenes: the held-out looks with the look as the unit
    (common.stats.look_effect), each named test scene on its own, the user's looks and the training
    scenes with the layout as the unit (common.stats.paired_effect)."""
    out = {"ours": names[0], "baseline": names[1], "seed_dirs": [str(run_dir)] + [str(d) for d in pool_seed_dirs]}

    def pooled(group_keys):  # (S, 2, L) successes of (names[0], names[1]) over this run and every pooled seed
        mine = np.stack([success_matrix(episodes, n, group_keys) for n in names])  # (2, L)
        return np.stack([mine] + pooled_seed_episodes(pool_seed_dirs, names, group_keys, episode_options))

    def summary(success, effect):
        return {**effect, "per_seed_pts": [100 * float(d.mean()) for d in success[:, 0] - success[:, 1]],
                "sr_ours": 100 * float(success[:, 0].mean()), "sr_baseline": 100 * float(success[:, 1].mean())}

    success = pooled(keys["test"])  # (S, 2, G * Lg), look by look
    by_look = success.reshape(len(success), 2, -1, layouts_per_look)  # (S, 2, G, Lg)
    out["held_out"] = summary(success, look_effect(by_look[:, 0] - by_look[:, 1], draws))
    out["held_out"]["per_look"] = [{"scene": s, "sr_ours": 100 * float(by_look[:, 0, j].mean()),
                                    "sr_baseline": 100 * float(by_look[:, 1, j].mean()),
                                    "effect_pts": 100 * float((by_look[:, 0, j] - by_look[:, 1, j]).mean())}
                                   for j, s in enumerate(dict.fromkeys(s for _, s, _ in keys["test"]))]
    def by_layout(group_keys):  # a group whose looks are fixed: the layout is the unit
        success = pooled(group_keys)
        return summary(success, paired_effect(success[:, 0] - success[:, 1], draws))

    out["training_scenes"] = by_layout(keys["train"])
    out["named_test_scenes"] = {scene: by_layout([k for k in keys["named"] if k[1] == scene]) for scene in TEST_SCENES}
    if keys.get("extra"):
        out["own_looks"] = by_layout(keys["extra"])
    return out


def distillation_effect(described: dict, episodes: dict, keys: dict, pool_seed_dirs, draws: int, run_dir: Path,
                        layouts_per_look: int) -> dict | None:
    """The key comparison (ours vs RGB single imitation-only, both with the paper's recipe), pooled over seeds
    (pooled_pair); None when either is not among the evaluated policies."""
    by_method = {p["method"]: n for n, p in described.items()}
    if not all(m in by_method for m in KEY_PAIR):
        if pool_seed_dirs:
            user_error(f"--pool-seed-dirs needs both {list(KEY_PAIR)} among the evaluated policies "
                       f"(found {sorted(by_method)})")
        return None
    return pooled_pair(tuple(by_method[m] for m in KEY_PAIR), episodes, keys, pool_seed_dirs, draws, run_dir,
                       layouts_per_look)


def published_comparison(described: dict, effect: dict | None, episodes: dict, keys: dict, pool_seed_dirs,
                         draws: int, run_dir: Path, layouts_per_look: int) -> dict:
    """The paper's Table IV on our protocol: each published method's row (train_student.py --method) against
    the imitation-only twin, and ours against it, pooled over the seeds that trained it (all of them under
    make compare); the key pair's own effect beside them."""
    if not effect:
        return {}
    ours, baseline = effect["ours"], effect["baseline"]
    held = {d: policies_in(d) for d in pool_seed_dirs}  # each episodes.csv read once
    rows = {}
    for name, p in described.items():
        if p.get("published_method", "none") == "none":
            continue
        seeds = [d for d in pool_seed_dirs if {name, ours, baseline} <= held[d]]
        rows[name] = {"method": p["published_method"],
                      "against_imitation_only": pooled_pair((name, baseline), episodes, keys, seeds, draws, run_dir,
                                                            layouts_per_look),
                      "ours_minus_it": pooled_pair((ours, name), episodes, keys, seeds, draws, run_dir, layouts_per_look),
                      "seeds": 1 + len(seeds)}
    return rows


def looks_analysis(described: dict, episodes: dict, keys: dict, effect: dict | None) -> dict:
    """What varies by look (the verdict's sample): each policy's SR per look (this seed), the five looks
    where each fails most, and Spearman's rho over looks between each appearance property and each
    policy's per-look SR (the key pair pooled over the seeds) and the per-look effect. The teacher sees
    depth only: its correlations are a negative control (layout noise)."""
    looks = list(dict.fromkeys(s for _, s, _ in keys["test"]))
    properties = {s: appearance_properties(get_scene(s)) for s in looks}
    per_look = {p["method"]: list(100 * success_matrix(episodes, n, keys["test"]).reshape(len(looks), -1).mean(axis=1))
                for n, p in described.items()}  # keys["test"] holds the looks one after another
    if effect:  # the key pair over every seed
        per_look["ours"] = [r["sr_ours"] for r in effect["held_out"]["per_look"]]
        per_look["RGB single, imitation only"] = [r["sr_baseline"] for r in effect["held_out"]["per_look"]]
    # The outcomes correlated with the properties: the key pair (over every seed), its effect, and the
    # teacher, which sees depth only: whatever it shows is layout noise (a negative control).
    outcomes = {f"SR {m}": per_look[m] for m in ("ours", "RGB single, imitation only") if m in per_look}
    if effect:
        outcomes["effect"] = [r["effect_pts"] for r in effect["held_out"]["per_look"]]
    outcomes.update({"SR teacher (depth: a control)": per_look[p["method"]] for p in described.values()
                     if p["kind"] == "teacher"})
    correlations = {prop: {o: spearman([properties[s][prop] for s in looks], v) for o, v in outcomes.items()}
                    for prop in next(iter(properties.values()))}
    hardest = {m: [{"scene": looks[i], "sr": v[i]} for i in np.argsort(v, kind="stable")[:5]] for m, v in per_look.items()}
    return {"looks": looks, "properties": properties, "sr_per_look": per_look, "hardest": hardest,
            "correlations": correlations, "chance_rho_5pct": Z95 / math.sqrt(max(len(looks) - 1, 1))}


if __name__ == "__main__":
    import sys
    args = parse_args(Args, PRESETS, description=" ".join(__doc__.split("\n\n")[0].split()))
    if args.backend not in ("torch", "onnx") or args.onnx_precision not in ("fp32", "fp16"):
        user_error(f"--backend {args.backend!r} / --onnx-precision {args.onnx_precision!r}: "
                   f"expected torch|onnx and fp32|fp16")
    if args.attention not in ("fullgrad", "grad-cam"):
        user_error(f"--attention {args.attention!r}: expected fullgrad or grad-cam")
    if args.batch_episodes < 1:
        user_error(f"--batch-episodes {args.batch_episodes}: at least 1 (1: one episode at a time)")
    if not 2 <= args.episodes_per_scene <= EPISODES_PER_SCENE_MAX:
        user_error(f"--episodes-per-scene {args.episodes_per_scene}: at least 2 layouts per scene (the "
                   f"paired statistics resample layouts) and at most {EPISODES_PER_SCENE_MAX}")
    if not 2 <= args.held_out_looks <= LOOKS_MAX or not 1 <= args.layouts_per_look <= LAYOUTS_PER_LOOK_MAX:
        user_error(f"--held-out-looks {args.held_out_looks} / --layouts-per-look {args.layouts_per_look}: at least 2 "
                   f"looks (the interval resamples them) and at most {LOOKS_MAX}, 1 to {LAYOUTS_PER_LOOK_MAX} layouts each")
    looks = held_out_looks(args.held_out_looks)
    try:
        own_looks = held_out_appearances(0, args.test_appearance_seeds)
    except ValueError as exc:
        user_error(f"--test-appearance-seeds: {exc}")
    if set(own_looks) & set(looks) or len(own_looks) > OWN_LOOKS_MAX:
        user_error(f"--test-appearance-seeds {list(args.test_appearance_seeds)}: at most {OWN_LOOKS_MAX} looks, none "
                   f"of the verdict's sample [{HELD_OUT_LOOK_START}, {HELD_OUT_LOOK_START + args.held_out_looks})")
    run_dir = Path(args.run_dir)
    check_run_dir(run_dir)
    eval_dir = run_dir / ("eval" if args.backend == "torch" else "eval_onnx")
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.torch_threads)
    meta_path = run_dir / "data" / "train" / "meta.json"
    with user_errors():  # a missing or damaged dataset: one line naming the file
        train_data, test_data = EpisodeDataset(run_dir / "data" / "train"), EpisodeDataset(run_dir / "data" / "test")
    meta = train_data.meta
    dataset_fields = {k: meta[k] for k in CHECKED_FIELDS}
    camera = camera_from_meta(meta)
    files = policy_files(run_dir, args.policies)
    described = {n: describe_policy(n, p, meta["expert"], dataset_fields, meta_path) for n, p in files.items()}
    if args.backend == "onnx":
        sfx = "" if args.onnx_precision == "fp32" else "_fp16"
        for name in files:
            needed = [f"teacher{sfx}.onnx"] if name == "teacher" else [] if name == "expert" else \
                [f"{name}_encoder{sfx}.onnx", f"{name}_head{sfx}.onnx"]
            missing = [f for f in needed if not (run_dir / "export" / f).is_file()]
            if missing:
                user_error(f"--backend onnx: {[str(run_dir / 'export' / f) for f in missing]} missing; "
                           f"run python export_onnx.py --run-dir {run_dir} --policies {name}")
    # The training group: new layouts in the appearances the data was recorded in (meta "scenes").
    keys = evaluation_keys(list(meta.get("scenes", TRAIN_SCENES)), looks, args.layouts_per_look, args.episodes_per_scene,
                           own_looks)
    keys = {g: k for g, k in keys.items() if k}  # 'extra' only with looks of your own
    check_video_flags(args, files, described, keys, KEY_PAIR)  # before anything is written
    print(args_summary(args, PRESETS, "evaluate", "eval/results.json, key 'config'"))
    scenes = {g: list(dict.fromkeys(s for _, s, _ in keys[g])) for g in keys}  # the distinct scenes each group shows
    all_scenes = [s for g in keys for s in scenes[g]]
    # The embedding analyses render every pose under each of these (their cost grows with the count): the training
    # pool's first four looks (the named training scenes, for the 'named...' pools), the named test scenes
    # and EMBEDDING_LOOKS held-out looks, whatever the pool's size.
    embedding_train = [s for s in meta.get("scenes", TRAIN_SCENES) if s in scenes["train"]][:len(TRAIN_SCENES)]
    embedding_scenes = embedding_train + scenes["named"] + scenes["test"][:EMBEDDING_LOOKS]

    # Closed loop: every policy on every (scene, episode), each episode its own layout, in parallel workers;
    # those an earlier run drove with the same checkpoint, settings and code are read from the episode store.
    t0 = time.time()
    store = eval_dir / "episodes"
    setup = dict(expert_kind=meta["expert"], camera=camera, max_steps=args.max_steps, backend=args.backend,
                 precision=args.onnx_precision, batch_episodes=args.batch_episodes)  # a batch's size: its rounding
    fingerprints = {n: episode_fingerprint(n, p, setup) for n, p in files.items()}
    episodes = {}
    if args.reuse_episodes and args.backend == "torch":
        for name in files:
            episodes |= {(name, *k): r for k, r in load_episodes(store / f"{name}.npz", fingerprints[name]).items()}
    wanted = [(name, *key) for name in files for g in keys for key in keys[g]]
    # The batches are cut from every wanted episode, so that a batch is the same whichever of its episodes the
    # store holds: a chunk with one episode missing is driven whole.
    all_chunks = episode_chunks(wanted, args.batch_episodes)
    chunks = [c for c in all_chunks if any(job not in episodes for job in c)]
    jobs = [job for c in chunks for job in c]
    pool_args = (args.workers, setup_episode_worker, {n: str(p) for n, p in files.items()}, meta["expert"], camera,
                 args.max_steps, args.backend, args.onnx_precision)  # the rollout workers (common/workers.py)
    if jobs:
        with worker_pool(*pool_args, jobs=len(chunks)) as pool:
            work = [[(job, episode_options(*job[1:])) for job in c] for c in chunks]
            for done in tqdm(pool.imap_unordered(episode_chunk_job, work), total=len(work), desc="[eval] batches",
                             disable=None):
                episodes |= dict(done)
    episodes = {job: episodes[job] for job in wanted}  # the store may hold episodes this run does not ask for
    print(f"[eval] {len(jobs)} episodes in {time.time() - t0:.0f} s ({len(jobs) / max(time.time() - t0, 1e-9):.1f} "
          f"episodes/s); {len(episodes) - len(jobs)} read from {store} (same checkpoint, settings and code)")
    if args.backend == "torch":  # a policy none of whose episodes was driven keeps its file as it is
        store.mkdir(parents=True, exist_ok=True)
        for name in {job[0] for job in jobs}:
            save_episodes(store / f"{name}.npz", fingerprints[name], {k[1:]: r for k, r in episodes.items() if k[0] == name})

    plan = video_plan(args, described, episodes, keys, KEY_PAIR)  # the videos asked for (common/videos.py)
    videos = film(plan, described, episodes, all_chunks, episode_options, eval_dir / "videos", camera, pool_args) \
        if plan else []

    for name, p in described.items():
        mine = {g: [episodes[(name, *k)] for k in keys[g]] for g in scenes}
        p["closed_loop"] = {f"{g}_scenes": summarize(rs) for g, rs in mine.items()}
        p["closed_loop"]["test_scenes"]["success_ci95_looks"] = look_sr_interval(mine["test"], args.layouts_per_look,
                                                                                  args.bootstrap_draws)
        p["closed_loop"]["by_scene"] = {s: summarize([episodes[(name, *k)] for g in keys for k in keys[g] if k[1] == s])
                                        for s in all_scenes}
        p["closed_loop"]["by_goal_mode"] = {f"{g}_{mode}": summarize([episodes[(name, *k)] for k in keys[g]
                                                                      if episode_options(*k)["goal_mode"] == mode])
                                            for g in scenes for mode in ("static", "circle")}
    collisions = collisions_by_group(described, episodes, keys, episode_options, camera["hfov_deg"])  # T: the window
    effect = distillation_effect(described, episodes, keys, args.pool_seed_dirs, args.bootstrap_draws, run_dir,
                                 args.layouts_per_look)
    by_look = looks_analysis(described, episodes, keys, effect)
    table4 = published_comparison(described, effect, episodes, keys, args.pool_seed_dirs, args.bootstrap_draws, run_dir,
                                  args.layouts_per_look)
    ours = next((n for n, p in described.items() if p["method"] == "ours"), None)
    paired = {name: paired_comparison([episodes[(ours, *k)] for k in keys["test"]],
                                      [episodes[(name, *k)] for k in keys["test"]], args.bootstrap_draws,
                                      args.layouts_per_look)
              for name in described if ours and name != ours}
    # Each distilled RGB single-view student against the imitation-only one trained the same way.
    matched = {}
    for name, p in described.items():
        if (p["kind"], p["modality"], p["view"], p["kd"]) != ("student", "rgb", "single", "infonce"):
            continue
        for base, q in described.items():
            if (q["kind"], q["modality"], q["view"], q["kd"], q.get("augment"), q.get("encoder_training"),
                    q.get("published_method", "none")) == ("student", "rgb", "single", "none", p["augment"],
                                                           p["encoder_training"], "none"):
                matched[f"{name} vs {base}"] = {
                    g: paired_comparison([episodes[(name, *k)] for k in keys[g]], [episodes[(base, *k)] for k in keys[g]],
                                         args.bootstrap_draws, args.layouts_per_look if g == "test" else 0)
                    for g in ("train", "test")}
    eval_dir.mkdir(parents=True, exist_ok=True)
    figures = {}
    if effect:
        plot_effect({f"held-out looks ({effect['held_out']['looks']})": effect["held_out"],
                     **{s: e for s, e in effect["named_test_scenes"].items()},
                     **({"your own looks": effect["own_looks"]} if "own_looks" in effect else {}),
                     "training scenes, new layouts": effect["training_scenes"]}, eval_dir / "distillation_effect.png")
        figures["The distillation effect (ours minus imitation only), pooled over seeds"] = "distillation_effect.png"
        plot_look_effects(effect["held_out"], effect["named_test_scenes"], eval_dir / "effect_by_look.png")
        figures["The effect look by look (held-out looks, sorted; the named test scenes beside them)"] = "effect_by_look.png"

    # Trajectories of every policy on one static and one circling episode of the first held-out scene.
    shown = [(f"{k[1]}, episode {k[2]} ({episode_options(*k)['goal_mode']} goal)", episode_options(*k),
              {n: (episodes[(n, *k)]["path"], episodes[(n, *k)]["event"]) for n in files}) for k in keys["test"][:2]]
    plot_trajectories(shown, eval_dir / "trajectories.png")
    figures["Trajectories (held-out appearance)"] = "trajectories.png"

    # Embeddings at the same poses under every scene; retrieval across appearances.
    models = {n: (load_teacher(p) if n == "teacher" else load_student(p)[0]) for n, p in files.items() if n != "expert"}
    similarity, retrieval, alignment = {}, {}, {}
    expert_path = files.get("expert", run_dir / "expert.pt")
    if models and args.similarity_trajectories > 0 and args.backend == "torch":  # analyses of the torch models
        t0 = time.time()
        trajectories = expert_trajectories(meta["expert"], expert_path, [shared_layout_options(i) for i in
                                                                         range(args.similarity_trajectories)],
                                           args.similarity_steps, args.max_steps)
        print(f"[eval] embedding {len(models)} policies at {sum(len(t['pose']) for t in trajectories)} poses under "
              f"{len(embedding_scenes)} scenes ...", flush=True)
        embeddings, image_features = scene_embeddings(models, trajectories, embedding_scenes, CameraModel(**camera))
        trajectory_of = np.concatenate([np.full(len(t["pose"]), k) for k, t in enumerate(trajectories)])
        step_of = np.concatenate([np.arange(len(t["pose"])) for t in trajectories])
        similarity = {n: similarity_summary(e, embedding_scenes, embedding_train) for n, e in embeddings.items()}
        retrieval = {n: cross_appearance_retrieval(f, trajectory_of, step_of, embedding_scenes, embedding_train)
                     for n, f in image_features.items()}
        print(f"[eval] embeddings in {time.time() - t0:.0f} s; t-SNE ...", flush=True)
        plot_similarity(similarity, eval_dir / "embedding_similarity.png")
        plot_tsne(embeddings, embedding_scenes, args.seed, eval_dir / "tsne.png")
        print(f"[eval] similarity and t-SNE figures: {time.time() - t0:.0f} s")
        figures["Embedding similarity across scenes"] = "embedding_similarity.png"
        figures["t-SNE of embeddings, coloured by scene"] = "tsne.png"
    if "teacher" in models and args.backend == "torch" and args.alignment_groups > 0:
        t0 = time.time()
        options = [{**shared_layout_options(i), "layout_seed": ALIGNMENT_LAYOUT_BASE + i}
                   for i in range(args.alignment_episodes)]  # new layouts, disjoint from every other use
        trajectories = expert_trajectories(meta["expert"], expert_path, options, args.similarity_steps, args.max_steps)
        with World(CameraModel(**camera)) as world:
            splits = {"new_layouts_training_appearances": trajectory_embeddings(
                          models, trajectories, [scenes["train"][t % len(scenes["train"])] for t in range(len(options))], world),
                      "held_out_appearances": trajectory_embeddings(
                          models, trajectories, [scenes["test"][t % len(scenes["test"])] for t in range(len(options))], world)}
        alignment = alignment_with_teacher({n: m for n, m in models.items() if n != "teacher"}, models["teacher"],
                                           train_data, splits, args.alignment_episodes, args.alignment_groups, args.seed,
                                           camera["max_depth"])
        print(f"[eval] z2-vs-z1 alignment on three splits: {time.time() - t0:.0f} s")
    probe = {}
    if models and args.probe_tuples > 0 and args.backend == "torch":  # what each embedding knows (common/probe.py)
        t0 = time.time()
        probe = probe_policies(models, train_data, test_data, args.probe_tuples, camera["max_depth"])
        print(f"[eval] linear probe of {len(probe)} embeddings: {time.time() - t0:.0f} s")
    rgb_students = {n: m for n, m in models.items() if n != "teacher" and m.modality == "rgb" and m.view == "single"
                    and m.encoder.out_dim > 0}
    if rgb_students and args.attention_samples > 0 and args.backend == "torch":
        attention_figure(rgb_students, test_data, args.attention_samples, camera["max_depth"], eval_dir / "attention.png",
                         args.attention)
        figures[f"{'FullGrad' if args.attention == 'fullgrad' else 'Grad-CAM'} attention on held-out test frames "
                f"(RGB single-view students)"] = "attention.png"

    results = {"run_dir": str(run_dir), "command": "python " + " ".join(sys.argv), "config": dataclasses.asdict(args),
               "provenance": provenance(), "camera": camera, "expert": meta["expert"],
               "episodes_per_scene": args.episodes_per_scene, "appearance_seed_ranges": APPEARANCE_SEED_RANGES,
               "looks": {"count": len(looks), "layouts_per_look": args.layouts_per_look, "first": looks[0],
                         "last": looks[-1]},
               "scenes": {**scenes, "all": all_scenes, "embedding": embedding_scenes}, "policies": described,
               "distillation_effect": effect, "by_look": by_look, "published_comparison": table4,
               "paired": paired, "paired_with_without_kd": matched, "embedding_similarity": similarity,
               "retrieval": retrieval, "alignment_with_teacher": alignment, "probe": probe, "figures": figures,
               "collisions": collisions, "videos": videos,
               "tables": {"table2": [{"name": n, **{k: p[k] for k in ("method", "modality", "view", "kd", "ae_train", "ae_test")},
                                      "paper": p["paper_row"]} for n, p in described.items()],
                          "table3": [{"name": n, "method": p["method"], "modality": p["modality"], "view": p["view"],
                                      "train_scenes": p["closed_loop"]["train_scenes"], "test_scenes": p["closed_loop"]["test_scenes"],
                                      "parameters": p["parameters"], "paper": p["paper_row"]} for n, p in described.items()]}}
    write_episodes_csv(eval_dir / "episodes.csv", episodes, episode_options)
    atomic_write_json(eval_dir / "results.json", results)
    report = write_report(results, eval_dir / "REPORT.md")
    table = report[report.index("## Table III"):]
    print(table[:table.index("\n\n", table.index("|-|"))])
    if effect:
        e = effect["held_out"]
        print(f"[eval] distillation effect, held-out looks: {effect_text(e)} pts (p = {e['p_value']:.3f}, {e['looks']} "
              f"looks x {e['layouts_per_look']} layouts x {e['seeds']} seeds)")
    print(f"[eval] {eval_dir / 'REPORT.md'}")
