"""The evaluation's REPORT.md, written from results.json's dict: the distillation effect first, the
tables laid out as the paper's Tables II and III (its rows beside ours where one corresponds), the
paired comparisons, by appearance and by goal motion, embeddings, alignment, the figures.
"""
from __future__ import annotations

from pathlib import Path

from common.io import atomic_write_bytes


def fmt(x, digits=3):
    return "-" if x is None else f"{x:.{digits}f}"


def sr_text(s: dict) -> str:
    """'SR [lo, hi]' in %; '-' for a group without episodes (a goal mode no layout drew, say)."""
    if s["success_rate"] is None:
        return "-"
    lo, hi = s["success_ci95"]
    return f"{100 * s['success_rate']:.0f} [{100 * lo:.0f}, {100 * hi:.0f}]"


def effect_text(e: dict) -> str:
    return f"{e['effect_pts']:+.1f} [{e['ci95'][0]:+.1f}, {e['ci95'][1]:+.1f}]"


MAX_SCENE_COLUMNS = 12  # beyond it (the appearance study's 64 + 4 scenes) the table has a row per scene


def appearance_table(policies: dict, scenes: list[str]) -> list[str]:
    """Markdown rows of the SR by scene: a column per scene, or a row per scene when there are many."""
    cell = lambda p, s: sr_text(p["closed_loop"]["by_scene"][s])  # noqa: E731
    if len(scenes) <= MAX_SCENE_COLUMNS:
        return ["| method | " + " | ".join(scenes) + " |", "|-|" + "-|" * len(scenes)] + [
            f"| {p['method']} | " + " | ".join(cell(p, s) for s in scenes) + " |" for p in policies.values()]
    return ["| scene | " + " | ".join(p["method"] for p in policies.values()) + " |", "|-|" + "-|" * len(policies)] + [
        f"| {s} | " + " | ".join(cell(p, s) for p in policies.values()) + " |" for s in scenes]


# The paper's Table IV, SR % (its arena): RoboSaGA, VISARL, Zhang et al. (CL4Nav) and Ours-Rnet50.
PAPER_TABLE4 = {"robosaga": 47.0, "visarl": 40.0, "cl4nav": 62.0, "ours": 72.0}

PAPER_CORRESPONDENCE = {
    "ours": "Ours-Rnet18 (Table III), the same recipe with a small CNN from scratch",
    "teacher": "no row: the paper's teacher (omni depth, no LSTM) is not in its tables",
    "depth omni, imitation only": "Resnet18 depth omni (finetuned, LSTM T = 5)",
    "depth single, imitation only": "Resnet18 depth single (finetuned, LSTM T = 5)",
    "RGB single, imitation only": "no row: the paper's RGB baselines are frozen ImageNet encoders; ours is trained "
                                  "end to end (the stricter baseline)",
    "RGB omni, imitation only": "no row: as for RGB single (the paper's RGB omni is frozen)",
    "RGB single, imitation only, encoder frozen at random init": "closest to Resnet18 RGB single (frozen), but frozen "
                                                                 "at random weights, not ImageNet's",
    "RGB single, imitation only, encoder frozen at ImageNet weights": "Resnet18 RGB single (frozen)",
    "RGB omni, imitation only, encoder frozen at ImageNet weights": "Resnet18 RGB omni (frozen)",
    "RGB single, imitation only, encoder frozen at ImageNet weights (EfficientNet-Lite0)":
        "Resnet18 RGB single (frozen): the paper's frozen ImageNet row, EfficientNet-Lite0 in place of ResNet-18",
    "RGB omni, imitation only, encoder frozen at ImageNet weights (EfficientNet-Lite0)":
        "Resnet18 RGB omni (frozen): the paper's frozen ImageNet row, EfficientNet-Lite0 in place of ResNet-18",
    "ours (EfficientNet-Lite0, from ImageNet)": "Ours-Rnet18 (Table III): ImageNet-initialized and fine-tuned with "
                                                "distillation, as the paper's; EfficientNet-Lite0, not ResNet-18",
    "RGB single, imitation only (EfficientNet-Lite0, from ImageNet)": "no row: the fine-tuned imitation-only twin of "
                                                                      "ours (the paper's RGB baselines are all frozen)",
    "blind (goal history only)": "no row: a control (how far the goal alone gets)",
    "RoboSaGA (RGB single, saliency-guided augmentation)": "RoboSaGA (Table IV): its augmentation on our student",
    "ViSaRL (RGB single, predicted saliency as a fourth channel)": "VISARL (Table IV): its saliency input on our student",
    "CL4Nav (RGB single, RGB-depth contrastive encoder, frozen)": "Zhang et al. (Table IV): its frozen contrastive encoder "
                                                                  "under our LSTM, trained by BC and DAgger, not PPO",
}


def collision_section(results: dict) -> list[str]:
    """Where each policy's collisions were (common/collisions.py), training looks and held-out looks."""
    if not results.get("collisions"):
        return []
    pol = results["policies"]
    lines = ["", "## Where the collisions were (common/collisions.py)", "",
             "Every collision's contact point (the nearest point of what was hit) relative to the heading: inside the "
             "front camera's field of view at contact, or beside it; whether that point was in view in any frame of "
             "the student's last window (T frames) or of the last 2 s; whether the last command drove forward. "
             "Geometry only (occlusion not checked).", "",
             "| method | group | collisions / episodes | in view at contact | beside | seen in last T | seen in last 2 s "
             "| driving forward | abs. bearing quartiles (deg) |", "|-|-|-|-|-|-|-|-|-|"]
    for name, groups in results["collisions"].items():
        for g in ("train_scenes", "test_scenes"):
            c = groups.get(g)
            if not c or not c["collisions"]:
                continue
            q = c["abs_bearing_quartiles_deg"]
            lines.append(f"| {pol[name]['method']} | {g.split('_')[0]} | {c['collisions']} / {c['episodes']} | "
                         f"{c['in_view_at_contact']} | {c['beside_at_contact']} | {c['in_view_in_window']} | "
                         f"{c['in_view_in_recent']} | {c['moving_forward']} | {q[0]:.0f} / {q[1]:.0f} / {q[2]:.0f} |")
    return lines


def look_section(results: dict) -> list[str]:
    """What varies by look: the per-look effect's spread, the hardest looks, the property correlations."""
    by_look, effect = results.get("by_look"), results.get("distillation_effect")
    if not by_look:
        return []
    lines = ["", "## What varies by look (the held-out looks)", ""]
    if effect:
        e = effect["held_out"]
        effects = sorted(r["effect_pts"] for r in e["per_look"])
        lines += [f"Each look's effect (ours minus imitation only, {e['seeds']} seeds x {e['layouts_per_look']} layouts "
                  f"each): from {effects[0]:+.0f} to {effects[-1]:+.0f} points, SD {e['look_sd_pts']:.1f} across looks "
                  f"(part of it layout noise: {e['seeds'] * e['layouts_per_look']} episode pairs per look); "
                  f"{sum(x > 0 for x in effects)} looks favour ours, {sum(x < 0 for x in effects)} the imitation-only "
                  "student. Figure: effect_by_look.png.", ""]
    lines += ["The five looks where each policy fails most (SR % over the look's episodes; the key pair over every "
              "seed, the others this seed):", "", "| policy | looks (SR %) |", "|-|-|"]
    for method, worst in by_look["hardest"].items():
        lines.append(f"| {method} | " + ", ".join(f"{w['scene']} ({w['sr']:.0f})" for w in worst) + " |")
    outcomes = list(next(iter(by_look["correlations"].values())))
    lines += ["", f"Spearman's rho over the {len(by_look['looks'])} looks between each property of a look "
              f"(common.scenes.appearance_properties) and each outcome; |rho| > {by_look['chance_rho_5pct']:.2f} "
              f"happens by chance at 5% for any one cell, so among this many cells some will; the teacher sees depth "
              "only (a negative control).", "",
              "| property | " + " | ".join(outcomes) + " |", "|-|" + "-|" * len(outcomes)]
    for prop, row in by_look["correlations"].items():
        lines.append(f"| {prop} | " + " | ".join(fmt(row[o], 2) for o in outcomes) + " |")
    return lines


def write_report(results: dict, path: Path) -> str:
    pol, sc, lk = results["policies"], results["scenes"], results["looks"]
    prov = results["provenance"]
    lines = [f"# Evaluation of `{results['run_dir']}`", "",
             f"Command: `{results['command']}`; code: commit `{prov['commit']}`"
             + (" with uncommitted changes" if prov["uncommitted_changes"] else "") + ".", "",
             f"Protocol: every episode on a layout of its own (evaluation layout range), the same for every policy "
             f"and every seed; static and circling goals alternate. **Held-out looks** (the verdict; the look is the "
             f"unit): {lk['count']} procedural looks `{lk['first']}` ... `{lk['last']}` from the reserved evaluation "
             f"range [{results['appearance_seed_ranges']['eval'][0]}, {results['appearance_seed_ranges']['eval'][1]}), "
             f"{lk['layouts_per_look']} layouts each: the estimand is a new look drawn from the procedural generator, "
             f"a new layout, a new training seed. **Named test scenes** ({results['episodes_per_scene']} layouts "
             f"each, a row each, not part of the verdict): {', '.join(sc['named'])}. "
             + (f"**Your own looks** ({results['episodes_per_scene']} layouts each): {', '.join(sc['extra'])}. "
                if sc.get("extra") else "") +
             f"**Training scenes** ({len(sc['train'])}, {results['episodes_per_scene']} new layouts each): "
             f"{', '.join(sc['train'])}. SR: success rate in % [Wilson 95% interval over layouts]; "
             "MD: moving distance (m) until the episode ended, mean ± std; AE: the project's action error (MSE of "
             "normalized actions) on the recorded train / test splits. The paper's numbers are its own (its robot, "
             "arena, action scale): compare directions, not values.", ""]
    effect = results.get("distillation_effect")
    if effect:
        lines += ["## The distillation effect", "",
                  f"`{effect['ours']}` (ours) minus `{effect['baseline']}` (RGB single view, imitation only, trained "
                  "alike), success rate in points over every (seed, look, layout). Held-out looks (the verdict): 95% "
                  "interval from the bootstrap over seeds and looks (each drawn look with all its layouts), p from "
                  "flipping the sign of each look's mean difference. The other rows: the pigeonhole bootstrap over "
                  "seeds and layouts and the layout-level permutation test (their looks are fixed, not a sample). "
                  "The interval decides; MDE is the smallest effect this design detects with 80% power at 5% (2.80 x "
                  "the bootstrap SE).", "",
                  "| scenes | effect (pts) [95% CI] | p | SR ours | SR imitation only | episodes | unit | seeds | "
                  "discordant pairs | MDE (pts) |", "|-|-|-|-|-|-|-|-|-|-|"]
        rows = [("**held-out looks** (the verdict)", effect["held_out"])] + \
            [(f"{s} (named test scene)", e) for s, e in effect["named_test_scenes"].items()] + \
            ([("your own looks", effect["own_looks"])] if "own_looks" in effect else []) + \
            [("training scenes, new layouts", effect["training_scenes"])]
        for label, e in rows:
            unit = f"{e['looks']} looks x {e['layouts_per_look']}" if e.get("unit") == "look" else f"{e['layouts']} layouts"
            lines.append(f"| {label} | {effect_text(e)} | {e['p_value']:.3f} | {e['sr_ours']:.1f} | "
                         f"{e['sr_baseline']:.1f} | {e['episodes']} | {unit} | {e['seeds']} | "
                         f"{100 * e['discordant_fraction']:.0f}% | {e['min_detectable_effect_pts']:.1f} |")
        lines += ["", "Per seed (held-out looks / training scenes, points): " + "; ".join(
            f"seed dir `{d}`: {h:+.1f} / {t:+.1f}" for d, h, t in zip(effect["seed_dirs"], effect["held_out"]["per_seed_pts"],
                                                                    effect["training_scenes"]["per_seed_pts"])) + ".", ""]
    if results["paired_with_without_kd"]:
        lines += ["## Each distilled RGB student against its imitation-only twin (this seed)", "",
                  "| comparison | scenes | episodes | only with KD | only without | effect (pts) [95% CI] | permutation p | "
                  "sign test p |", "|-|-|-|-|-|-|-|-|"]
        for label, groups in results["paired_with_without_kd"].items():
            for g, c in groups.items():
                lines.append(f"| {label} | {g} | {c['episodes']} | {c['only_ours']} | {c['only_baseline']} | "
                             f"{effect_text(c['effect'])} | {c['effect']['p_value']:.3f} | {c['sign_test_p']:.3f} |")
        lines.append("")
    lines += ["## Table II: action error", "",
              "| method | modality | view | KD | AE train | AE test | paper AE train | paper AE test |", "|-|-|-|-|-|-|-|-|"]
    for name, p in pol.items():
        paper = p.get("paper_row") or {}
        lines.append(f"| {p['method']} | {p['modality']} | {p['view']} | {p['kd']} | {fmt(p['ae_train'], 4)} | "
                     f"{fmt(p['ae_test'], 4)} | {paper.get('ae_train', '-')} | {paper.get('ae_test', '-')} |")
    lines += ["", f"## Table III: navigation (seed {results['config']['seed']}, this run directory)", "",
              "SR held-out looks: [the interval with the look as the unit]; MD, collisions and policy time on the "
              "held-out looks (a torch student's episodes run batched: its time is its share of the batch's forward "
              "per step, not a latency; export_onnx.py times the deployed step).", "",
              "| method | modality | view | SR training scenes | SR held-out looks | " + " | ".join(
                  f"SR {s}" for s in sc["named"]) + " | MD held-out (m) | collisions held-out | "
              "#params | policy time ms mean (p99) | paper row | paper SR | paper MD |",
              "|-|-|-|-|-|" + "-|" * len(sc["named"]) + "-|-|-|-|-|-|-|"]
    for name, p in pol.items():
        tr, te = p["closed_loop"]["train_scenes"], p["closed_loop"]["test_scenes"]
        paper = p.get("paper_row") or {}
        params = "-" if p["parameters"] is None else f"{p['parameters'] / 1e6:.2f}M"
        lo, hi = te["success_ci95_looks"]
        named = " | ".join(sr_text(p["closed_loop"]["by_scene"][s]) for s in sc["named"])
        lines.append(f"| {p['method']} | {p['modality']} | {p['view']} | {sr_text(tr)} | "
                     f"{100 * te['success_rate']:.0f} [{100 * lo:.0f}, {100 * hi:.0f}] | {named} | "
                     f"{te['moving_distance_mean']:.2f} ± {te['moving_distance_std']:.2f} | {100 * te['collision_rate']:.0f}% | "
                     f"{params} | {fmt(te['policy_ms_mean'], 2)} ({fmt(te['policy_ms_p99'], 2)}) | "
                     f"{paper.get('method', '-')} | {paper.get('sr', '-')} | {paper.get('md', '-')} |")
    table4 = results.get("published_comparison") or {}
    if table4:
        key = results["distillation_effect"]
        lines += ["", "## Table IV: the published methods on this protocol", "",
                  "Each row is an RGB single-view student with the same data, LSTM, heads, DAgger and budget as ours, "
                  "trained with its method instead of distillation (train_student.py --method; README: The published "
                  "comparisons). SR: held-out looks pooled over the seeds that trained the row; effects in points "
                  "[95% interval, the look the unit]. The paper's SR is its own arena's (compare directions).", "",
                  "| method | seeds | AE train | AE test | SR held-out looks | against imitation only | ours minus it | "
                  "SR training scenes | paper SR |", "|-|-|-|-|-|-|-|-|-|"]
        for name, row in table4.items():
            versus, ours_minus = row["against_imitation_only"], row["ours_minus_it"]
            lines.append(f"| {pol[name]['method']} | {row['seeds']} | {fmt(pol[name]['ae_train'], 4)} | "
                         f"{fmt(pol[name]['ae_test'], 4)} | {versus['held_out']['sr_ours']:.1f} | "
                         f"{effect_text(versus['held_out'])} | {effect_text(ours_minus['held_out'])} | "
                         f"{versus['training_scenes']['sr_ours']:.1f} | {PAPER_TABLE4.get(row['method'], '-')} |")
        ours = pol[key["ours"]]
        lines.append(f"| {ours['method']} | {key['held_out']['seeds']} | {fmt(ours['ae_train'], 4)} | "
                     f"{fmt(ours['ae_test'], 4)} | {key['held_out']['sr_ours']:.1f} | {effect_text(key['held_out'])} | - | "
                     f"{key['training_scenes']['sr_ours']:.1f} | {PAPER_TABLE4['ours']} |")
    lines += ["", "Which paper row each of ours corresponds to:", ""]
    for name, p in pol.items():
        if p["kind"] != "expert":
            key = "teacher" if p["kind"] == "teacher" else p["method"]
            lines.append(f"- {p['method']}: {PAPER_CORRESPONDENCE.get(key, 'no row (not in the paper)')}")
    if results["paired"]:
        lines += ["", "## Ours against each policy on the same held-out episodes (this seed)", "",
                  "| policy | episodes | both succeed | only ours | only the other | effect (pts) [95% CI] | permutation p |",
                  "|-|-|-|-|-|-|-|"]
        for name, c in results["paired"].items():
            lines.append(f"| {pol[name]['method']} | {c['episodes']} | {c['both']} | {c['only_ours']} | "
                         f"{c['only_baseline']} | {effect_text(c['effect'])} | {c['effect']['p_value']:.3f} |")
    lines += look_section(results)
    lines += collision_section(results)
    lines += ["", "## By appearance (SR %, Wilson 95% interval)", ""] + appearance_table(pol, sc["all"])
    lines += ["", "## By goal motion (SR %)", "", "| method | training, static | training, circling | held-out, static | "
              "held-out, circling |", "|-|-|-|-|-|"]
    for name, p in pol.items():
        g = p["closed_loop"]["by_goal_mode"]
        lines.append(f"| {p['method']} | " + " | ".join(sr_text(g[k]) for k in ("train_static", "train_circle",
                                                                                 "test_static", "test_circle")) + " |")
    if results["embedding_similarity"]:
        lines += ["", "## Embeddings across appearances (paper IV-B)", "",
                  "The same poses (expert trajectories on shared layouts) rendered under every scene. Similarity: mean "
                  "cosine of the embeddings (z1 / z2) at the same pose across scenes (mu, the paper's measure), between "
                  "training and held-out scenes, and between different poses of one scene for reference. High similarity "
                  "alone cannot tell invariance from ignoring the image; retrieval can: for a pose's image features in "
                  "one scene, is the nearest among the same trajectories' features in another scene the same pose "
                  "(within 2 steps)? Chance is the fraction of candidates that count as hits.", "",
                  "| policy | mu (all scene pairs) | training vs held-out | different poses, same scene | retrieval top-1 "
                  "(all pairs) | retrieval training vs held-out | chance |", "|-|-|-|-|-|-|-|"]
        for name, s in results["embedding_similarity"].items():
            r = results["retrieval"].get(name)
            lines.append(f"| {pol[name]['method']} | {s['mean_across_scenes']:.3f} | {fmt(s['mean_train_vs_test'])} | "
                         f"{s['different_pose_same_scene']:.3f} | " + (
                             f"{100 * r['top1']:.0f}% | {fmt(None if r['top1_train_vs_held_out'] is None else 100 * r['top1_train_vs_held_out'], 0)}% | "
                             f"{100 * r['chance']:.1f}% |" if r else "- (no image) | - | - |"))
    if results["alignment_with_teacher"]:
        splits = ("train", "new_layouts_training_appearances", "held_out_appearances")
        first = next(iter(results["alignment_with_teacher"].values()))["train"]
        lines += ["", "## Student embedding z2 against the teacher's z1", "",
                  f"Mean cosine similarity, and how often z2 picks its own z1 within a group (InfoNCE's top-1; chance "
                  f"{100 * first['chance']:.0f}%), in {first['groups']} random groups per split, each of "
                  f"{first['episodes_per_group']} tuples from {first['episodes_per_group']} distinct episodes: recorded "
                  "training tuples, new layouts in the training appearances, new layouts in held-out appearances. "
                  "Imitation-only students are shown for reference (nothing aligns them).", "",
                  "| student | cos train | cos new layouts | cos held-out | top-1 train | top-1 new layouts | "
                  "top-1 held-out |", "|-|-|-|-|-|-|-|"]
        for name, a in results["alignment_with_teacher"].items():
            lines.append(f"| {pol[name]['method']} | " + " | ".join(f"{a[k]['cosine']:.3f}" for k in splits) + " | "
                         + " | ".join(f"{100 * a[k]['top1']:.0f}%" for k in splits) + " |")
    teacher = next((p for p in pol.values() if p["kind"] == "teacher" and p.get("validation")), None)
    if teacher:
        v = teacher["validation"]
        lines += ["", "## The teacher on validation layouts (train_teacher.py)", "",
                  f"{teacher['method']}: {v['episodes']} closed-loop episodes on validation layouts (seeds "
                  f"{v['layout_seeds'][0]}+, the range recipes are chosen on), SR by goal mode and density band.", "",
                  "| group | episodes | SR | collisions | timeouts | action error on its own path |", "|-|-|-|-|-|-|"]
        groups = {"all": v, **{f"goal {k}": g for k, g in v["by_goal_mode"].items()},
                  **{f"density {k}": g for k, g in v["by_density"].items()}}
        for label, g in groups.items():
            if g["n"]:
                lines.append(f"| {label} | {g['n']} | {100 * g['success_rate']:.0f}% | {100 * g['collision_rate']:.0f}% | "
                             f"{100 * g['timeout_rate']:.0f}% | {fmt(g['action_error'], 4)} |")
    if results.get("probe"):
        first = next(iter(results["probe"].values()))
        lines += ["", "## What each embedding knows about the surroundings: a linear probe (common/probe.py)", "",
                  f"Ridge regression from the embedding to what a view all around the robot shows (the free distance "
                  f"along each camera's axis, the nearest obstacle's or wall's bearing and distance), fitted on "
                  f"{first['train_tuples']} recorded training tuples, R^2 on {first['test_tuples']} test-split tuples "
                  f"(other layouts, held-out appearances). 'goal only' is the teacher's goal MLP alone (a blind "
                  f"reference).", "",
                  "| embedding | dim | R^2 mean | " + " | ".join(first["r2"]) + " |", "|-|-|-|" + "-|" * len(first["r2"])]
        for name, r in results["probe"].items():
            lines.append(f"| {name} | {r['dim']} | {r['r2_mean']:.2f} | " + " | ".join(f"{v:.2f}" for v in r["r2"].values()) + " |")
    if results.get("videos"):
        lines += ["", "## Videos (evaluate.py --videos, --paired-videos, --videos-failures)", "",
                  "Each the scored episode driven again from its options (checked: same event, steps and path). A "
                  "column per policy: what it saw, the map (its path, the commanded velocity, the contact point).", "",
                  "| video | kind | group | look, layout | outcomes | frames |", "|-|-|-|-|-|-|"]
        for v in results["videos"]:
            outcomes = ", ".join(f"{pol[n]['method']}: {e}" for n, e in v["events"].items())
            lines.append(f"| [{v['file'].split('/')[-1]}]({v['file']}) | {v['kind']} | {v['group']} | {v['scene']}, "
                         f"{v['layout']} | {outcomes}{'' if v['same_as_scored'] else ' (NOT the scored episode)'} | "
                         f"{v['frames']} |")
    lines += ["", "## Figures", ""]
    for title, file in results["figures"].items():
        lines += [f"### {title}", "", f"![{title}]({file})", ""]
    text = "\n".join(lines) + "\n"
    atomic_write_bytes(path, text.encode())
    return text
