"""Results generated from runs, never typed: the summary of a finished `make reproduce` and what is
rendered from it.

    python summarize.py --run-dir runs/cpu     # writes results/cpu.json, then renders README.md's block and docs/results.md
    python summarize.py                        # renders both again from the committed results/cpu.json
    python summarize.py --check                # exit 1 where README.md or docs/*.md differ from that rendering
    python summarize.py --study-dir runs/study # the same for a finished `make study`: results/study.json, its blocks

Reads (with --run-dir): the run's reproduce.json (what each stage cost and at which commit),
eval/results.json of the first seed (every policy; the distillation effect pooled over seeds) and of
the other seeds (their key pair), each seed's teacher_metrics.json (validation), export/latency.json,
and every stage's recorded config (config_<stage>.json; the evaluation's in results.json).
Writes: results/<preset>.json (committed: the numbers the README reports), the block of README.md
between its `results:<preset>` markers, and docs/results.md (the full tables).

Staleness: the rendering compares each stage's recorded config with the config that stage would
record if `make reproduce` ran it now (reproduce.training_stages and the evaluation's flags, through
the stages' own presets), and names every field that differs: a changed default shows in the
README until a new reproduction replaces the summary. tests/test_reproduce.py checks the README's
block against the rendering of results/cpu.json.

The appearance study (`--study-dir`, a finished `make study`): its study.json and study_cost.json and
every stage's recorded config into results/study.json (committed), rendered into README.md's
`results:study` block (one table) and docs/experiments/appearance_study.md's (every table), with the
same staleness line: the study's recorded command is read back by study.py's own parser and planned
again (study.planned_stages), and each recorded config is compared with what that plan would record.
"""
from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

import evaluate
import reproduce
import study
from common.cli import OneLineParser, comparable, user_error
from common.eval_report import PAPER_TABLE4, effect_text
from common.io import atomic_write_bytes, atomic_write_json
from common.videos import gif_from_mp4

ROOT = Path(__file__).resolve().parent
KEY_PAIR = tuple(reproduce.KEY_STUDENTS)  # (ours, its imitation-only twin)
EFFECT_FIELDS = ("effect_pts", "ci95", "p_value", "min_detectable_effect_pts", "standard_error_pts", "episodes",
                 "seeds", "per_seed_pts", "sr_ours", "sr_baseline")


def read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        user_error(f"summarize: {path}: {exc.__class__.__name__} ({exc}); expected the files of a finished make reproduce run")


def sr(s: dict) -> dict:
    """A closed-loop group's success rate (%) with its Wilson interval over layouts (and over looks where measured)."""
    out = {"sr": 100 * s["success_rate"], "ci95": [100 * x for x in s["success_ci95"]], "episodes": s["episodes"],
           "collision_rate": 100 * s["collision_rate"], "moving_distance_m": s["moving_distance_mean"]}
    if "success_ci95_looks" in s:
        out["ci95_looks"] = [100 * x for x in s["success_ci95_looks"]]
    return out


def summarize_run(run_dir: Path) -> dict:
    """Every number the README reports, from the files of one finished `make reproduce` run."""
    cost = read_json(run_dir / "reproduce.json")
    seeds = cost["seeds"]
    seed_dirs = {s: reproduce.seed_dir_of(run_dir, s) for s in seeds}
    first = seed_dirs[seeds[0]]
    results = read_json(first / "eval" / "results.json")
    effect = results["distillation_effect"]
    named = results["scenes"]["named"]
    policies = {}
    order = [*KEY_PAIR, "teacher", "expert"]  # then the other rows as evaluated
    for name, p in sorted(results["policies"].items(), key=lambda kv: order.index(kv[0]) if kv[0] in order else len(order)):
        loop = p["closed_loop"]
        policies[name] = {"method": p["method"], "modality": p["modality"], "view": p["view"], "kd": p["kd"],
                          "encoder": p["encoder"], "parameters": p["parameters"], "ae_train": p["ae_train"],
                          "ae_test": p["ae_test"], "training_scenes": sr(loop["train_scenes"]),
                          "held_out_looks": sr(loop["test_scenes"]),
                          **{scene: sr(loop["by_scene"][scene]) for scene in named},
                          "probe_r2_mean": (results["probe"].get("teacher z1" if name == "teacher" else f"{name} z2")
                                            or {}).get("r2_mean"),
                          "retrieval_top1": (results["retrieval"].get(name) or {}).get("top1"),
                          "alignment_top1_held_out": ((results["alignment_with_teacher"].get(name) or {})
                                                      .get("held_out_appearances") or {}).get("top1")}
    per_seed = {}
    for seed, seed_dir in seed_dirs.items():
        r = results if seed_dir == first else read_json(seed_dir / "eval" / "results.json")
        teacher = read_json(seed_dir / "teacher_metrics.json")
        per_seed[str(seed)] = {
            **{n: {"ae_train": r["policies"][n]["ae_train"], "ae_test": r["policies"][n]["ae_test"],
                   "sr_training_scenes": 100 * r["policies"][n]["closed_loop"]["train_scenes"]["success_rate"],
                   "sr_held_out_looks": 100 * r["policies"][n]["closed_loop"]["test_scenes"]["success_rate"]}
               for n in KEY_PAIR},
            "teacher": {"ae_train": teacher["ae_train"], "ae_test": teacher["ae_test"],
                        "validation_sr": 100 * teacher["validation"]["success_rate"] if teacher.get("validation") else None}}
    configs = {}
    for stage in planned_training(cost["command"], run_dir):
        if stage["config_path"].is_file():
            configs[stage["label"]] = read_json(stage["config_path"])
    configs[f"evaluate_seed{seeds[0]}"] = results["config"]
    latency = read_json(first / "export" / "latency.json") if (first / "export" / "latency.json").is_file() else {}
    by_look = results["by_look"]
    return {
        "what": "the summary of one `make reproduce` run, written by summarize.py from its files; README.md's results "
                "block and docs/results.md are rendered from it",
        "run_dir": str(run_dir), "command": cost["command"], "preset": cost["preset"], "seeds": seeds,
        "expert": cost["expert"], "commit": results["provenance"]["commit"],
        "stage_commits": sorted({s["commit"] for s in cost["stages"] if s.get("commit")}),
        "protocol": {"held_out_looks": results["looks"], "named_test_scenes": named,
                     "training_scenes": results["scenes"]["train"], "layouts_per_training_scene": results["episodes_per_scene"]},
        "distillation_effect": {"held_out_looks": {k: effect["held_out"][k] for k in EFFECT_FIELDS + ("looks", "look_sd_pts")},
                                **{scene: {k: effect["named_test_scenes"][scene][k] for k in EFFECT_FIELDS} for scene in named},
                                "training_scenes": {k: effect["training_scenes"][k] for k in EFFECT_FIELDS}},
        "per_look_effect_pts": sorted(round(x["effect_pts"], 2) for x in effect["held_out"]["per_look"]),
        "hardest_looks": {method: [x["scene"] for x in looks] for method, looks in by_look["hardest"].items()},
        "look_correlations": {"chance_rho_5pct": by_look["chance_rho_5pct"], "rho": by_look["correlations"]},
        "policies": policies, "per_seed": per_seed,
        "published_comparison": {name: {"method": row["method"], "seeds": row["seeds"],
                                        "against_imitation_only": {k: row["against_imitation_only"]["held_out"][k]
                                                                   for k in EFFECT_FIELDS},
                                        "ours_minus_it": {k: row["ours_minus_it"]["held_out"][k] for k in EFFECT_FIELDS}}
                                 for name, row in (results.get("published_comparison") or {}).items()},
        "latency_ms": [{k: x[k] for k in ("policy", "form", "backend", "precision", "p50_ms")} for x in latency.get("latency", [])],
        "stages": [{k: s.get(k) for k in ("stage", "wall_s", "peak_rss_mb", "commit", "skipped")} for s in cost["stages"]],
        "pipeline_wall_s": cost["pipeline_wall_s"],
        "peak_rss_mb": max((s.get("peak_rss_mb") or 0) for s in cost["stages"]),
        "configs": configs,
        "collisions": {name: c["test_scenes"] for name, c in (results.get("collisions") or {}).items()},
        "videos": results.get("videos") or [],
        "paired_held_out": {k: results["paired"][KEY_PAIR[1]][k] for k in ("episodes", "only_ours", "only_baseline")}
        if KEY_PAIR[1] in results.get("paired", {}) else None,
    }


def pick_picture(summary: dict) -> dict | None:
    """The README's picture: of the first seed's filmed held-out episodes with ours beside its twin (paired, then
    the failures), the first where their outcomes differ; where none differs, the first paired one."""
    filmed = [v for v in summary["videos"] if v["group"] == "test" and set(KEY_PAIR) <= set(v["events"])]
    differ = [v for v in filmed if v["events"][KEY_PAIR[0]] != v["events"][KEY_PAIR[1]]]
    return (differ or [v for v in filmed if v["kind"] == "paired"] or [None])[0]


def render_picture(summary: dict | None) -> str:
    """README.md's picture block: the GIF and a caption that says how its episode was chosen."""
    shown = (summary or {}).get("picture")
    if not shown:
        return "No picture yet: `make reproduce`, then `make results` (docs/figures/cpu/drive.gif).\n"
    ours, twin = (shown["events"][n] for n in KEY_PAIR)
    rule = ("the first filmed held-out episode where their outcomes differ" if ours != twin else
            "the first filmed held-out episode: no filmed one has different outcomes")
    paired = summary["paired_held_out"]
    counts = (f" Over this seed's {paired['episodes']} held-out episodes ours alone succeeds in {paired['only_ours']}, "
              f"the twin alone in {paired['only_baseline']}." if paired else "")
    return (f"![ours beside its imitation-only twin in a held-out look](docs/figures/cpu/{PICTURE})\n\n"
            f"*Seed {summary['seeds'][0]}, held-out look `{shown['scene']}`, layout {shown['layout']} ({rule}): ours "
            f"(left) {ours}, the imitation-only twin {twin}"
            + (f", the teacher (right) {shown['events']['teacher']}" if "teacher" in shown["events"] else "")
            + f".{counts} Each column: the front camera as the policy saw "
            f"it, the map (path, commanded velocity, contact point); `make reproduce`, `make results`.*\n")


def verdict(e: dict, better: str, worse: str) -> str:
    """The rule fixed before the comparison ran: an interval above zero, below zero, or across it."""
    lo, hi = e["ci95"]
    return better if lo > 0 else worse if hi < 0 else f"no detectable difference (MDE {e['min_detectable_effect_pts']:.0f} pts)"


def commit_text(summary: dict) -> str:
    """'at commit X' where every stage ran at one commit; else the last invocation's and each stage's commits."""
    last, stages = summary["commit"][:7], [c[:7] for c in summary.get("stage_commits", [])]
    if set(stages) <= {last}:
        return f"at commit `{last}`"
    return f"completed at commit `{last}` (its stages ran at " + ", ".join(f"`{c}`" for c in stages) + ")"


def render_table4(summary: dict) -> str:
    """README.md's results:table4 block: the paper's Table IV on this protocol, each rule's verdict beside it."""
    rows = summary.get("published_comparison") or {}
    if not rows:
        return TABLE4_NOT_YET
    key, (ours, base) = summary["distillation_effect"]["held_out_looks"], KEY_PAIR
    looks = summary["protocol"]["held_out_looks"]
    lines = [f"Measured by `{summary['command']}` {commit_text(summary)}: {looks['count']} held-out looks x "
             f"{looks['layouts_per_look']} layouts per seed, SR pooled over the seeds that trained the row, effects in "
             "points [95% interval, the look the unit]. The paper's SR is its own arena's: compare directions, not "
             "values.", "",
             "| method | paper SR | seeds | SR held-out looks | against imitation only | ours minus it | verdict (ours against it) |",
             "|-|-|-|-|-|-|-|"]
    for name, r in rows.items():
        versus, minus = r["against_imitation_only"], r["ours_minus_it"]
        lines.append(f"| {summary['policies'][name]['method']} | {PAPER_TABLE4.get(r['method'], '-')} | {r['seeds']} | "
                     f"{versus['sr_ours']:.1f}% | {effect_text(versus)}: {verdict(versus, 'helps', 'hurts')} | "
                     f"{effect_text(minus)} | {verdict(minus, 'ours better', 'ours worse')} |")
    lines += [f"| {summary['policies'][ours]['method']} | {PAPER_TABLE4['ours']} | {len(key['per_seed_pts'])} | "
              f"{key['sr_ours']:.1f}% | {effect_text(key)}: {verdict(key, 'helps', 'hurts')} | - | - |",
              f"| {summary['policies'][base]['method']} | - | {len(key['per_seed_pts'])} | {key['sr_baseline']:.1f}% | - | - | - |"]
    return "\n".join(lines) + "\n"


def planned_training(command: str, run_dir: Path) -> list[dict]:
    """The training stages the recorded `python reproduce.py <flags>` would run now in run_dir (its
    --compare, --extra-rows and --pretrained read back by reproduce.py's own parser)."""
    opts = reproduce.parse_args(shlex.split(command)[2:])
    return reproduce.training_stages(run_dir, opts.preset, opts.seeds, opts.expert, opts.extra_rows, opts.pretrained,
                                     opts.compare)


def changed_defaults(summary: dict) -> tuple[list[str], list[str]]:
    """What make reproduce would run differently now: ('stage: field recorded -> now' for every recorded
    field whose value would differ, and 'field (stages)' for every field the stages record now that they
    did not record then: a new setting, whose default may or may not be the old behaviour)."""
    run_dir, preset, seeds = Path(summary["run_dir"]), summary["preset"], summary["seeds"]
    planned = {s["label"]: (s["module"], ["--preset", preset, "--run-dir", str(s["stage_dir"])] + s["flags"])
               for s in planned_training(summary["command"], run_dir)}
    others = [str(reproduce.seed_dir_of(run_dir, s)) for s in seeds[1:]]
    planned[f"evaluate_seed{seeds[0]}"] = (evaluate, ["--preset", preset, "--run-dir", str(reproduce.seed_dir_of(
        run_dir, seeds[0])), "--seed", str(seeds[0])] + (["--pool-seed-dirs", *others] if others else [])
        + reproduce.FIRST_SEED_VIDEOS)
    return compare_configs(summary["configs"], planned)


def compare_configs(configs: dict, planned: dict) -> tuple[list[str], list[str]]:
    """configs: {stage: the config it recorded}; planned: {stage: (its module, the argv it would run with now)}."""
    changes, added = [], {}
    for label, recorded in configs.items():
        recorded = comparable(recorded)
        if label not in planned:
            changes.append(f"{label}: no longer run")
            continue
        now = reproduce.expected_config(*planned[label])
        for field in sorted(set(recorded) | set(now)):
            if field not in recorded:
                added.setdefault(field, []).append(label)
            elif recorded.get(field) != now.get(field):
                changes.append(f"{label}: {field} {json.dumps(recorded.get(field))} -> {json.dumps(now.get(field))}")
    return changes, [f"{field} ({len(labels)} stage{'s' if len(labels) != 1 else ''})" for field, labels in added.items()]


def staleness_text(changes: tuple[list[str], list[str]], tool: str, listed_in: str) -> str:
    """The line that says whether the recorded settings are what `tool` would run now."""
    stale, added = changes
    return ((f"Every recorded setting is what `{tool}` would run now" if not stale else
             f"**Since then {len(stale)} recorded setting(s) differ from what `{tool}` would run now** "
             f"({listed_in} lists them; first: `{stale[0]}`)")
            + (f"; settings added since, absent from that run's configs: {', '.join(added)}." if added else "."))


def staleness_list(changes: tuple[list[str], list[str]]) -> list[str]:
    stale, added = changes
    lines = [f"- `{c}`" for c in stale] or ["None: every setting the run recorded is what its stage would record now."]
    if added:
        lines += ["", "Settings added since (absent from the run's configs): " + ", ".join(f"`{a}`" for a in added) + "."]
    return lines


def pct(x: float) -> str:
    return f"{x:.1f}%"


def interval(ci: list[float]) -> str:
    return f"[{ci[0]:.0f}, {ci[1]:.0f}]"


def effect_row(label: str, e: dict, layouts: str) -> str:
    return (f"| {label} | **{effect_text(e)}** | {pct(e['sr_ours'])} | {pct(e['sr_baseline'])} | "
            f"{' / '.join(f'{x:+.1f}' for x in e['per_seed_pts'])} | {e['episodes']} ({layouts}) | "
            f"{e['min_detectable_effect_pts']:.1f} |")


def render_block(summary: dict, changes: tuple | None = None) -> str:
    """README.md's results block: the verdict, the rows, what it cost, what changed since (changes:
    changed_defaults(summary), when the caller has it already)."""
    looks = summary["protocol"]["held_out_looks"]
    effects, seeds = summary["distillation_effect"], len(summary["seeds"])
    minutes = summary["pipeline_wall_s"] / 60
    lines = [f"Measured by `{summary['command']}` {commit_text(summary)}, {seeds} seeds, on this "
             f"project's 2-core machine: {minutes:.1f} minutes of stage time (each stage's own, `reproduce.json`), "
             f"peak memory {summary['peak_rss_mb'] / 1024:.1f} GB. "
             + staleness_text(changes or changed_defaults(summary), "make reproduce", "docs/results.md"), "",
             "| scenes | effect (points) [95% CI] | SR ours | SR imitation only | per seed | episodes | smallest "
             "detectable effect |", "|-|-|-|-|-|-|-|",
             effect_row(f"held-out looks ({looks['count']} x {looks['layouts_per_look']} layouts; the look the unit)",
                        effects["held_out_looks"], f"{looks['count'] * looks['layouts_per_look']} x {seeds}")]
    for scene in summary["protocol"]["named_test_scenes"]:
        e = effects[scene]
        lines.append(effect_row(f"{scene} (hand-designed)", e, f"{e['episodes'] // seeds} x {seeds}"))
    e = effects["training_scenes"]
    lines += [effect_row("training scenes, new layouts", e, f"{e['episodes'] // seeds} x {seeds}"), "",
              f"Look by look (held-out, ours minus imitation only, pooled over seeds): from "
              f"{summary['per_look_effect_pts'][0]:+.0f} to {summary['per_look_effect_pts'][-1]:+.0f} points, SD "
              f"{effects['held_out_looks']['look_sd_pts']:.1f} across looks.", "",
              f"| policy (seed {summary['seeds'][0]}) | SR training scenes [95%] | SR held-out looks [95%, looks] | "
              + " | ".join(f"SR {s}" for s in summary["protocol"]["named_test_scenes"]) + " | AE test | parameters |",
              "|-|-|-|" + "-|" * len(summary["protocol"]["named_test_scenes"]) + "-|-|"]
    for p in summary["policies"].values():
        h = p["held_out_looks"]
        lines.append(f"| {p['method']} | {p['training_scenes']['sr']:.1f} {interval(p['training_scenes']['ci95'])} | "
                     f"{h['sr']:.1f} {interval(h['ci95_looks'])} | "
                     + " | ".join(f"{p[s]['sr']:.0f}" for s in summary["protocol"]["named_test_scenes"])
                     + f" | {p['ae_test']:.3f} | {p['parameters'] or '-'} |")
    per_seed = summary["per_seed"]
    ours, base = KEY_PAIR
    lines += ["", "Per seed (" + " / ".join(per_seed) + "): ours held-out "
              + " / ".join(f"{v[ours]['sr_held_out_looks']:.1f}" for v in per_seed.values()) + "%, imitation only "
              + " / ".join(f"{v[base]['sr_held_out_looks']:.1f}" for v in per_seed.values()) + "%; AE test ours "
              + " / ".join(f"{v[ours]['ae_test']:.3f}" for v in per_seed.values()) + ", imitation only "
              + " / ".join(f"{v[base]['ae_test']:.3f}" for v in per_seed.values()) + "; teacher validation SR "
              + " / ".join("-" if v["teacher"]["validation_sr"] is None else f"{v['teacher']['validation_sr']:.1f}"
                           for v in per_seed.values()) + "%."]
    return "\n".join(lines) + "\n"


def render_doc(summary: dict) -> str:
    """docs/results.md: the block, then every stage's cost, the hardest looks, the look correlations, latency, staleness."""
    changes = changed_defaults(summary)
    lines = ["# Results of the last full reproduction", "",
             f"Generated by `python summarize.py` from `results/{summary['preset']}.json` (written from "
             f"`{summary['run_dir']}`); do not edit by hand. Stage commits: "
             + ", ".join(f"`{c[:7]}`" for c in summary["stage_commits"]) + ".", "", render_block(summary, changes),
             "## What each stage cost", "", "| stage | wall s | peak RSS MB | commit |", "|-|-|-|-|"]
    lines += [f"| {s['stage']} | {s['wall_s'] if s['wall_s'] is not None else '-'} | {s['peak_rss_mb'] or '-'} | "
              f"`{(s['commit'] or '-')[:7]}` |" for s in summary["stages"]]
    if summary.get("published_comparison"):
        lines += ["", "## Table IV: the published methods (held-out looks, pooled over the seeds that trained each)", "",
                  render_table4(summary)]
    for name, title in summary.get("figures", {}).items():
        lines += ["", f"**{title}**", "", f"![{title}](figures/{summary['preset']}/{name})"]
    lines += ["", "## The looks where each policy fails most (held-out, seed 1)", ""]
    lines += [f"- {method}: " + ", ".join(f"`{s}`" for s in looks) for method, looks in summary["hardest_looks"].items()]
    corr = summary["look_correlations"]
    lines += ["", f"## Spearman's rho between the looks' properties and SR / effect (|rho| > "
              f"{corr['chance_rho_5pct']:.2f} is unlikely by chance at 5%, one test at a time)", "",
              "| property | " + " | ".join(next(iter(corr["rho"].values()))) + " |",
              "|-|" + "-|" * len(next(iter(corr["rho"].values())))]
    lines += [f"| {prop} | " + " | ".join("-" if v is None else f"{v:+.2f}" for v in row.values()) + " |"
              for prop, row in corr["rho"].items()]
    if summary.get("collisions"):
        lines += ["", f"## Where the collisions were (held-out looks, seed {summary['seeds'][0]}; common/collisions.py)", "",
                  "The contact point relative to the heading: inside the front camera's 110 degrees at contact or "
                  "beside it, and whether it was in view in the student's last window or the last 2 s.", "",
                  "| policy | collisions / episodes | in view at contact | beside | seen in last T | seen in last 2 s | "
                  "driving forward | abs. bearing quartiles (deg) |", "|-|-|-|-|-|-|-|-|"]
        for name, c in summary["collisions"].items():
            q = c["abs_bearing_quartiles_deg"]
            lines.append(f"| {summary['policies'][name]['method']} | {c['collisions']} / {c['episodes']} | "
                         f"{c['in_view_at_contact']} | {c['beside_at_contact']} | {c['in_view_in_window']} | "
                         f"{c['in_view_in_recent']} | {c['moving_forward']} | "
                         + (" / ".join(f"{x:.0f}" for x in q) if q else "-") + " |")
    if summary.get("videos"):
        lines += ["", "## Videos (seed 1, in the run directory's eval/videos/)", ""]
        lines += [f"- `{v['file']}`: {v['kind']}, `{v['scene']}` layout {v['layout']}: "
                  + ", ".join(f"{n} {e}" for n, e in v["events"].items()) for v in summary["videos"]]
    lines += ["", "## Latency of the export (median ms, this machine)", "", "| policy | form | backend | precision | p50 ms |",
              "|-|-|-|-|-|"]
    lines += [f"| {x['policy']} | {x['form']} | {x['backend']} | {x['precision']} | {x['p50_ms']:.2f} |"
              for x in summary["latency_ms"]]
    lines += ["", "## Settings that differ from what `make reproduce` would run now", "",
              *staleness_list(changes)]
    return "\n".join(lines) + "\n"


def study_plan(summary: dict, run_dir: Path | None = None) -> tuple[list[dict], object]:
    """(the stages study.py would run now for the study's recorded command, its parsed options): in
    run_dir, or where the command ran them (the directory its recorded configs name)."""
    argv = shlex.split(summary["command"])[2:]  # "python study.py <flags>"
    opts = study.parse_args([a for a in argv if a != "--summary-only"])
    return study.planned_stages(opts, run_dir or opts.run_dir), opts


def summarize_study(study_dir: Path) -> dict:
    """Every number the appearance study reports, with what it cost and every stage's recorded config,
    from the files of one finished `make study` run."""
    table, cost = read_json(study_dir / "study.json"), read_json(study_dir / "study_cost.json")
    configs = {}
    for stage in study_plan(cost, study_dir)[0]:
        path = stage["stage_dir"] / "eval" / "results.json" if stage["script"] == "evaluate.py" else stage["config_path"]
        if path.is_file():
            configs[stage["label"]] = read_json(path)["config"] if stage["script"] == "evaluate.py" else read_json(path)
    return {"what": "the summary of one `make study` run, written by summarize.py from its files; README.md's study "
                    "block and docs/experiments/appearance_study.md's are rendered from it",
            "run_dir": str(study_dir), "command": cost["command"], "preset": cost["preset"], "commit": cost["commit"],
            "uncommitted_changes": cost["uncommitted_changes"], "sizes": cost["sizes"],
            "stage_commits": sorted({s["commit"] for s in cost["stages"] if s.get("commit")}),
            "pipeline_wall_s": cost["pipeline_wall_s"],
            "peak_rss_mb": max((s.get("peak_rss_mb") or 0) for s in cost["stages"]),
            "stages": [{k: s.get(k) for k in ("stage", "wall_s", "peak_rss_mb", "commit", "skipped")} for s in cost["stages"]],
            "table": {k: table[k] for k in ("appearances", "seeds", "points", "teacher", "contrasts")}, "configs": configs}


def study_changes(summary: dict) -> tuple[list[str], list[str]]:
    """What study.py, given the recorded command, would run differently now (as changed_defaults)."""
    plan, opts = study_plan(summary)
    planned = {s["label"]: (evaluate if s["script"] == "evaluate.py" else s["module"],
                            ["--preset", opts.preset, "--run-dir", str(s["stage_dir"])] + s["flags"]) for s in plan}
    return compare_configs(summary["configs"], planned)


def render_study_block(summary: dict, changes: tuple | None = None) -> str:
    """README.md's study block: per A, both students' SR and the effect in the held-out looks (the look
    the unit) and in new layouts of the training appearances; the teacher; the contrasts fixed before."""
    table = summary["table"]
    lines = [f"Measured by `{summary['command']}` at commit `{summary['commit'][:7]}`, seeds "
             f"{', '.join(map(str, table['seeds']))}, preset {summary['preset']} ({summary['sizes']['train_tuples']} images "
             f"per recording at every A): {summary['pipeline_wall_s'] / 60:.1f} minutes of stage time. "
             + staleness_text(changes or study_changes(summary), "make study", "docs/experiments/appearance_study.md"), "",
             "| A | K | poses | held-out looks: SR ours / imitation only | effect [95%, the look the unit] | "
             "training appearances, new layouts: SR ours / imitation only | effect [95%] |", "|-|-|-|-|-|-|-|"]
    for a, point in study.by_appearances(table):
        h, t = point["held_out"], point["training"]
        lines.append(f"| {a} | {point['appearances_per_pose']} | {point['poses']} | {h['sr_ours']['pts']:.1f} / "
                     f"{h['sr_imitation']['pts']:.1f} | **{study.signed(h['effect'])}** | {t['sr_ours']['pts']:.1f} / "
                     f"{t['sr_imitation']['pts']:.1f} | {study.signed(t['effect'])} |")
    teacher = table["teacher"]
    lines += ["", f"Teacher (omni depth, seed 1, one for every A): {teacher['held_out']['pts']:.1f}% held out, "
              f"{teacher['training']['pts']:.1f}% in the training appearances. Contrasts fixed before the study ran "
              "(held-out looks): " + "; ".join(f"`{name}` {study.signed(c)}" for name, c in table["contrasts"]["held_out"].items())
              + "."]
    return "\n".join(lines) + "\n"


def render_study_doc_block(summary: dict, changes: tuple | None = None) -> str:
    """docs/experiments/appearance_study.md's block: study.py's own report of every table, what each
    stage cost, and every setting that differs from what `make study` would run now."""
    changes = changes or study_changes(summary)
    cost = {"sizes": summary["sizes"], "commit": summary["commit"], "uncommitted_changes": summary["uncommitted_changes"],
            "pipeline_wall_s": summary["pipeline_wall_s"], "preset": summary["preset"]}
    lines = [f"Generated by `python summarize.py` from `results/study.json` (written from `{summary['run_dir']}`); "
             "do not edit by hand. Stage commits: " + ", ".join(f"`{c[:7]}`" for c in summary["stage_commits"]) + ". "
             + staleness_text(changes, "make study", "the list below"), "",
             study.study_report(summary["table"], cost, summary["command"], heading="###",
                                figure="../figures/study/study.png").rstrip(), "",
             "#### What each stage cost", "", "| stage | wall s | peak RSS MB | commit |", "|-|-|-|-|"]
    lines += [f"| {s['stage']} | {s['wall_s'] if s['wall_s'] is not None else '-'} | {s['peak_rss_mb'] or '-'} | "
              f"`{(s['commit'] or '-')[:7]}` |" for s in summary["stages"]]
    lines += ["", "#### Settings that differ from what `make study` would run now", "", *staleness_list(changes)]
    return "\n".join(lines) + "\n"


PICTURE = "drive.gif"  # the README's picture (docs/figures/cpu/), from the first seed's filmed episodes
FIGURES = {"distillation_effect.png": "The distillation effect in every group, pooled over seeds",
           "effect_by_look.png": "The effect look by look (held-out looks, sorted; the named test scenes beside them)",
           "attention.png": "Attention on held-out test frames (RGB single-view students)"}
NOT_YET = ("No reproduction on the current protocol has been summarized yet: run `make reproduce`, then `make results`"
           " (results/{preset}.json).\n")
TABLE4_NOT_YET = ("No reproduction with the published rows has been summarized yet: run `make compare`, then `make results`"
                  " (results/cpu.json).\n")
STUDY_NOT_YET = "No appearance study has been summarized yet: run `make study`, then `make results-study` (results/study.json).\n"


def markers(name: str) -> tuple[str, str]:
    return f"<!-- results:{name} begin (summarize.py renders this block; do not edit) -->", f"<!-- results:{name} end -->"


def replace_block(text: str, preset: str, block: str, path: Path) -> str:
    begin, end = markers(preset)
    if begin not in text or end not in text:
        user_error(f"summarize: {path} has no block between the markers '{begin}' and '{end}'")
    head, rest = text.split(begin, 1)
    return head + begin + "\n" + block + rest[rest.index(end):]


def main(argv=None) -> int:
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--run-dir", default=None, help="a finished make reproduce run: summarize it into results/<preset>.json first")
    parser.add_argument("--preset", default="cpu", choices=["smoke", "cpu", "paper"], help="which results/<preset>.json")
    parser.add_argument("--study-dir", default=None,
                        help="a finished make study run: summarize it into results/study.json first")
    parser.add_argument("--check", action="store_true", help="render and compare, writing nothing: exit 1 where they differ")
    parser.add_argument("--root", default=str(ROOT), help="the checkout whose results/, README.md and docs/ are used")
    opts = parser.parse_args(argv)
    root = Path(opts.root)
    results_path = root / "results" / f"{opts.preset}.json"
    if opts.run_dir:
        summary = summarize_run(Path(opts.run_dir))
        if summary["preset"] != opts.preset:
            parser.error(f"--run-dir {opts.run_dir} ran the {summary['preset']} preset, not --preset {opts.preset}")
        figures = root / "docs" / "figures" / opts.preset  # the run's figures beside the tables that cite them
        figures.mkdir(parents=True, exist_ok=True)
        summary["figures"] = {}
        for name, title in FIGURES.items():
            source = reproduce.seed_dir_of(Path(opts.run_dir), summary["seeds"][0]) / "eval" / name
            if source.is_file():
                atomic_write_bytes(figures / name, source.read_bytes())
                summary["figures"][name] = title
        shown = pick_picture(summary)
        if shown and opts.preset == "cpu":  # the README's picture, from the video of that episode
            seed_dir = reproduce.seed_dir_of(Path(opts.run_dir), summary["seeds"][0])
            made = gif_from_mp4(seed_dir / "eval" / shown["file"], figures / PICTURE)
            summary["picture"] = {**shown, "gif": made}
            print(f"[summarize] {figures / PICTURE}: {made['bytes'] / 1e6:.2f} MB, {made['frames']} frames")
        results_path.parent.mkdir(exist_ok=True)
        atomic_write_json(results_path, summary)
        print(f"[summarize] {results_path}")
    summary = read_json(results_path) if results_path.is_file() else None  # None: no run summarized yet
    readme, doc = root / "README.md", root / "docs" / f"results{'' if opts.preset == 'cpu' else '_' + opts.preset}.md"
    block = render_block(summary) if summary else NOT_YET.format(preset=opts.preset)
    text = render_doc(summary) if summary else "# Results of the last full reproduction\n\n" + NOT_YET.format(preset=opts.preset)
    wanted = {readme: replace_block(readme.read_text(), opts.preset, block, readme), doc: text}
    if opts.preset == "cpu":  # the published comparison's block, beside the README's description of the rows
        wanted[readme] = replace_block(wanted[readme], "table4", render_table4(summary) if summary else TABLE4_NOT_YET,
                                       readme)
        wanted[readme] = replace_block(wanted[readme], "picture", render_picture(summary), readme)
    sources = {readme: [results_path.name], doc: [results_path.name]}  # what each rendering is made from
    study_path = root / "results" / "study.json"
    if opts.study_dir:
        study_summary = summarize_study(Path(opts.study_dir))
        figure = Path(opts.study_dir) / "study.png"
        if figure.is_file():
            (root / "docs" / "figures" / "study").mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(root / "docs" / "figures" / "study" / "study.png", figure.read_bytes())
        study_path.parent.mkdir(exist_ok=True)
        atomic_write_json(study_path, study_summary)
        print(f"[summarize] {study_path}")
    if study_path.is_file() or markers("study")[0] in wanted[readme]:  # the study's blocks, where this checkout has them
        study_summary = read_json(study_path) if study_path.is_file() else None
        notebook = root / "docs" / "experiments" / "appearance_study.md"
        changes = study_changes(study_summary) if study_summary else None
        wanted[readme] = replace_block(wanted[readme], "study", render_study_block(study_summary, changes)
                                       if study_summary else STUDY_NOT_YET, readme)
        wanted[notebook] = replace_block(notebook.read_text() if notebook.is_file() else "", "study",
                                         render_study_doc_block(study_summary, changes) if study_summary else STUDY_NOT_YET,
                                         notebook)
        sources[readme].append(study_path.name)
        sources[notebook] = [study_path.name]
    differ = [p for p, text in wanted.items() if not p.is_file() or p.read_text() != text]
    if opts.check:
        for p in differ:
            print(f"[summarize] {p} differs from what results/{' and results/'.join(sources[p])} render(s): "
                  "run python summarize.py")
        return 1 if differ else 0
    for p in differ:
        atomic_write_bytes(p, wanted[p].encode())
        print(f"[summarize] {p} rendered")
    return 0


if __name__ == "__main__":
    sys.exit(main())
