"""The whole chain on the smoke preset over two seeds (`make smoke SEEDS="1 2"`), its skipping of
finished stages, seed directories, the effect pooled over them, and the DistributedDataParallel
path: two gloo processes under torchrun write the same kind of checkpoint as one process."""
import csv
import dataclasses
import json
import re
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
import torch

import numpy as np

import evaluate
import reproduce as reproduce_module
from reproduce import (KEY_STUDENTS, STUDENTS, StageRunner, ensure_seed_dir, run_stage as reproduce_stage, seeds_summary,
                       stage_kind)
from stages import run_stage

ROOT = Path(__file__).resolve().parents[1]


def reproduce(run_dir, *extra):
    return run_stage("reproduce.py", "--run-dir", run_dir, *extra)


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("reproduce") / "run"
    out = reproduce(run_dir, "--seeds", "1", "2")
    assert out.returncode == 0, (out.stdout[-3000:], out.stderr[-3000:])
    return run_dir, out.stdout


@pytest.mark.slow
def test_smoke_chain_writes_every_artifact(smoke_run):
    run_dir, stdout = smoke_run
    for path in ["expert_eval.json", "data/train/meta.json", "data/test/meta.json", "teacher.pt", "teacher_metrics.json",
                 "eval/results.json", "eval/REPORT.md", "eval/episodes.csv", "export/latency.json", "export/REPORT.md",
                 "export/rgb_single_infonce_window.onnx", "export/rgb_single_infonce_encoder_fp16.onnx",
                 "export/teacher.onnx", "reproduce.json"] + [f"{n}.pt" for n in STUDENTS]:
        assert (run_dir / path).is_file(), path
    results = json.loads((run_dir / "eval" / "results.json").read_text())
    every = {"expert", "teacher", *STUDENTS}
    assert set(results["policies"]) == every
    for table in ("table2", "table3"):
        assert {row["name"] for row in results["tables"][table]} == every
    assert set(results["paired"]) == every - {"rgb_single_infonce"}
    # The second seed trains the teacher and the key pair; its evaluation is pooled into the first's.
    assert {p.stem for p in (run_dir / "seed_2").glob("*.pt") if not p.stem.endswith("_last")} == {"teacher", *KEY_STUDENTS}
    second = json.loads((run_dir / "seed_2" / "eval" / "results.json").read_text())
    assert set(second["policies"]) == set(KEY_STUDENTS)
    effect = results["distillation_effect"]
    assert effect["held_out"]["seeds"] == effect["training_scenes"]["seeds"] == 2
    assert effect["held_out"]["per_seed_pts"][1] == pytest.approx(second["distillation_effect"]["held_out"]["effect_pts"])
    assert effect["held_out"]["effect_pts"] == pytest.approx(np.mean(effect["held_out"]["per_seed_pts"]))
    cost = json.loads((run_dir / "reproduce.json").read_text())
    ran = [s for s in cost["stages"] if not s["skipped"]]
    assert len(ran) == 1 + (1 + len(STUDENTS)) + (1 + len(KEY_STUDENTS)) + 2 + 1
    assert all(s["wall_s"] > 0 and s["peak_rss_mb"] > 0 and s["commit"] for s in ran)
    assert cost["pipeline_wall_s"] == pytest.approx(sum(s["wall_s"] for s in ran), abs=0.2)
    assert (run_dir / "SEEDS.md").is_file()
    # Every results file names the commit it came from (against git itself).
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    assert cost["commit"] == head
    for path in ["expert_eval.json", "teacher_metrics.json", "eval/results.json", "export/latency.json",
                 "seed_2/eval/results.json"] + [f"{n}_metrics.json" for n in STUDENTS]:
        assert json.loads((run_dir / path).read_text())["provenance"]["commit"] == head, path
    assert "## What the reproduction took" in (run_dir / "eval" / "REPORT.md").read_text()
    assert "## Table III" in stdout and "REPORT.md" in stdout
    # The first seed's videos (reproduce.FIRST_SEED_VIDEOS): two paired held-out episodes, then ours' first failures.
    videos = results["videos"]
    assert [v["kind"] for v in videos[:2]] == ["paired", "paired"] and all(v["same_as_scored"] for v in videos)
    failed = [v for v in videos if v["kind"] == "failure"]
    assert len(failed) == min(2, sum(r["event"] != "success" for r in csv.DictReader(open(run_dir / "eval" / "episodes.csv"))
                                     if r["policy"] == "rgb_single_infonce" and r["scene"] in results["scenes"]["test"]))
    assert all((run_dir / "eval" / v["file"]).is_file() for v in videos)
    # Each kind of stage's share of the stage time, at the end and in reproduce.json, against the stages' own times.
    by_kind = Counter()
    for s in ran:
        by_kind[stage_kind(s["stage"])] += s["wall_s"]
    assert {k: v[0] for k, v in cost["shares"].items()} == pytest.approx(
        {k: t / sum(by_kind.values()) for k, t in by_kind.items()}, abs=1e-6)
    assert cost["shares"]["teachers"][1] == 2 and cost["shares"]["evaluations"][1] == 2
    assert "[reproduce] where the stage time went: " in stdout


@pytest.mark.slow
def test_summary_is_read_from_the_run_and_the_readme_block_is_its_rendering(smoke_run, tmp_path):
    """summarize.py: results/<preset>.json holds the run's own numbers (checked against the episodes
    and the metrics files), the README block is what it renders (a changed number fails --check),
    and a recorded config that differs from what make reproduce would run now is named."""
    run_dir, _ = smoke_run
    (tmp_path / "docs").mkdir()
    marker = "<!-- results:smoke begin (summarize.py renders this block; do not edit) -->"
    (tmp_path / "README.md").write_text(f"# title\n\n{marker}\nstale text\n<!-- results:smoke end -->\n\nafter\n")

    def summarize(*extra):
        return subprocess.run([sys.executable, str(ROOT / "summarize.py"), "--preset", "smoke", "--root", str(tmp_path),
                               *extra], cwd=ROOT, capture_output=True, text=True, timeout=120)

    out = summarize("--run-dir", str(run_dir))
    assert out.returncode == 0, out.stderr
    summary = json.loads((tmp_path / "results" / "smoke.json").read_text())
    results = json.loads((run_dir / "eval" / "results.json").read_text())
    with open(run_dir / "eval" / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    for name, p in summary["policies"].items():
        for group, scenes in (("training_scenes", results["scenes"]["train"]), ("held_out_looks", results["scenes"]["test"])):
            events = [r["event"] for r in rows if r["policy"] == name and r["scene"] in scenes]
            assert p[group]["episodes"] == len(events) > 0
            assert p[group]["sr"] == pytest.approx(100 * events.count("success") / len(events)), (name, group)
        if name != "expert":
            metrics = run_dir / ("teacher_metrics.json" if name == "teacher" else f"{name}_metrics.json")
            assert p["ae_test"] == json.loads(metrics.read_text())["ae_test"]
    for seed, d in (("1", run_dir), ("2", run_dir / "seed_2")):
        for name in KEY_STUDENTS:
            assert summary["per_seed"][seed][name]["ae_test"] == json.loads((d / f"{name}_metrics.json").read_text())["ae_test"]
    cost = json.loads((run_dir / "reproduce.json").read_text())
    assert summary["pipeline_wall_s"] == cost["pipeline_wall_s"] and len(summary["stages"]) == len(cost["stages"])
    assert summary["configs"]["train_teacher_seed1"] == json.loads((run_dir / "config_train_teacher.json").read_text())
    readme = (tmp_path / "README.md").read_text()
    assert "stale text" not in readme and readme.endswith("after\n") and "would run now." in readme
    assert summarize("--check").returncode == 0
    # A changed number in the summary: the README no longer matches its rendering.
    changed = json.loads((tmp_path / "results" / "smoke.json").read_text())
    changed["policies"]["rgb_single_infonce"]["ae_test"] += 0.001
    (tmp_path / "results" / "smoke.json").write_text(json.dumps(changed))
    out = summarize("--check")
    assert out.returncode == 1 and "README.md differs" in out.stdout
    # A recorded config differing from what the stage would record now is named in the block.
    changed["configs"]["train_teacher_seed1"]["epochs"] += 1
    (tmp_path / "results" / "smoke.json").write_text(json.dumps(changed))
    assert summarize().returncode == 0
    epochs = changed["configs"]["train_teacher_seed1"]["epochs"]
    assert f"train_teacher_seed1: epochs {epochs} -> {epochs - 1}" in (tmp_path / "README.md").read_text()
    # A setting a stage records now but did not record then is named as added, not as changed.
    del changed["configs"]["train_teacher_seed1"]["epochs"], changed["configs"]["train_teacher_seed1"]["lr_head"]
    (tmp_path / "results" / "smoke.json").write_text(json.dumps(changed))
    assert summarize().returncode == 0
    readme = (tmp_path / "README.md").read_text()
    assert "settings added since, absent from that run's configs: epochs (1 stage), lr_head (1 stage)." in readme
    assert summarize("--check").returncode == 0


@pytest.mark.slow
def test_the_collision_diagnosis_counts_every_collision_of_the_reproductions_policies(smoke_run, tmp_path):
    """docs/experiments/collision_diagnosis.py on the smoke reproduction: its four policies on validation episodes,
    every collision in the summary (the count against the outcomes it records), the figure and the videos."""
    run_dir, _ = smoke_run
    out = subprocess.run([sys.executable, "docs/experiments/collision_diagnosis.py", "--reproduction", str(run_dir),
                          "--episodes", "6", "--looks", "2", "--videos", "1", "--out", str(tmp_path / "d.json"),
                          "--figure", str(tmp_path / "d.png"), "--video-dir", str(tmp_path / "videos")], cwd=ROOT,
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    summary = json.loads((tmp_path / "d.json").read_text())
    assert set(summary["policies"]) == {"rgb_single_infonce", "rgb_single_none", "depth_single_none", "teacher"}
    for name, p in summary["policies"].items():
        assert p["episodes"] == len(p["outcomes"]) == 6
        assert p["collisions"] == len(summary["collisions"][name]) == p["in_view_at_contact"] + p["beside_at_contact"]
        assert p["collisions"] + p["timeouts"] == 6 - sum(p["outcomes"])
        assert all(abs(g["bearing_deg"]) <= 180 and (abs(g["bearing_deg"]) <= 55) == g["in_view_at_contact"]
                   for g in summary["collisions"][name])
    assert (tmp_path / "d.png").stat().st_size > 0
    beside = [g for g in summary["collisions"]["rgb_single_infonce"] if not g["in_view_at_contact"]]
    assert len(list((tmp_path / "videos").glob("*.mp4"))) == min(1, len(beside))
    # Against itself as the baseline (--baseline, the same checkpoints and episodes): every policy pairs, none differs.
    again = subprocess.run([sys.executable, "docs/experiments/collision_diagnosis.py", "--reproduction", str(run_dir),
                            "--episodes", "6", "--looks", "2", "--videos", "0", "--out", str(tmp_path / "again.json"),
                            "--figure", str(tmp_path / "again.png"), "--baseline", str(tmp_path / "d.json")], cwd=ROOT,
                           capture_output=True, text=True)
    assert again.returncode == 0, again.stderr[-3000:]
    paired = json.loads((tmp_path / "again.json").read_text())["against_baseline"]["policies"]
    assert set(paired) == set(summary["policies"])
    assert all(p["episodes_differing"] == 0 and p[k]["effect_pts"] == 0 for p in paired.values()
               for k in ("success", "beside", "in_view"))


@pytest.mark.slow
def test_rerun_skips_finished_stages_and_redoes_changed_and_failed_ones(smoke_run):
    """A re-run skips everything; a refused run (--resume with another --z-dim) changes nothing, its
    config included; then one student's recorded config differs from what would run now (blind_none)
    and another's run is killed once it has started (rgb_single_none: killed as soon as its config
    is gone, i.e. after its inputs were checked): both are re-run, and what follows them, instead of
    trusting their old outputs."""
    run_dir, _ = smoke_run
    before = json.loads((run_dir / "reproduce.json").read_text())
    out = reproduce(run_dir, "--seeds", "1", "2")
    assert out.returncode == 0, out.stderr[-3000:]
    cost = json.loads((run_dir / "reproduce.json").read_text())
    assert all(s["skipped"] for s in cost["stages"]), cost["stages"]
    assert cost["pipeline_wall_s"] == pytest.approx(before["pipeline_wall_s"])  # skipped stages keep their cost
    config = run_dir / "config_blind_none.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "epochs": 99}))
    student = [sys.executable, str(ROOT / "train_student.py"), "--preset", "smoke", "--run-dir", str(run_dir),
               "--name", "rgb_single_none", "--kd", "none"]
    killed_config = run_dir / "config_rgb_single_none.json"
    recorded = killed_config.read_text()
    out = subprocess.run(student + ["--resume", "--z-dim", "32"], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 2 and "z_dim = 64 there, 32 asked" in out.stderr and "Traceback" not in out.stderr
    assert killed_config.read_text() == recorded  # refused before anything changed
    process = subprocess.Popen(student, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while killed_config.exists() and process.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    process.kill()
    process.wait()
    assert not killed_config.exists()  # killed mid-run: no config vouches for its outputs
    out = reproduce(run_dir, "--seeds", "1", "2")
    assert out.returncode == 0, out.stderr[-3000:]
    ran = [s["stage"] for s in json.loads((run_dir / "reproduce.json").read_text())["stages"] if not s["skipped"]]
    # Neither retrained student is exported: the export (ours and the teacher) is not redone.
    assert ran == ["rgb_single_none_seed1", "blind_none_seed1", "evaluate_seed1"]
    # The evaluation drove at most the two retrained students' episodes (none, where retraining gave the same
    # bytes); every other policy's came from its episode store.
    log = (run_dir / "logs" / "evaluate_seed1.log").read_text()
    driven, stored = map(int, re.search(r"\[eval\] (\d+) episodes in .*; (\d+) read from", log).groups())
    with open(run_dir / "eval" / "episodes.csv") as f:
        per_policy = Counter(row["policy"] for row in csv.DictReader(f))
    assert driven + stored == sum(per_policy.values())
    assert stored >= sum(per_policy.values()) - per_policy["rgb_single_none"] - per_policy["blind_none"] > 0
    assert json.loads((run_dir / "config_rgb_single_none.json").read_text())["kd"] == "none"
    assert json.loads((run_dir / "config_blind_none.json").read_text())["epochs"] == 1


@pytest.mark.slow
@pytest.mark.parametrize("launch", [["--jobs", "3"], ["--jobs", "2", "--launcher", "submitit-local"]],
                         ids=["jobs-3", "submitit-local"])
def test_the_chain_side_by_side_gives_the_same_weights_and_episodes(smoke_run, tmp_path, launch):
    """The smoke chain again with --jobs 3 (stages side by side, in another order), and as submitit jobs (the SLURM
    code path, on submitit's local executor): every checkpoint equal tensor by tensor and episodes.csv equal line by
    line to the one-job chain's; reproduce.json says what ran beside what."""
    run_dir, _ = smoke_run
    parallel = tmp_path / "parallel"
    out = reproduce(parallel, "--seeds", "1", "2", *launch)
    assert out.returncode == 0, (out.stdout[-3000:], out.stderr[-3000:])
    checkpoints = sorted(p.relative_to(run_dir) for p in run_dir.rglob("*.pt") if not p.is_symlink())
    assert len(checkpoints) >= len(STUDENTS) + len(KEY_STUDENTS) + 2
    for name in checkpoints:
        one, three = (torch.load(d / name, weights_only=True)["model"] for d in (run_dir, parallel))
        assert one.keys() == three.keys() and all(torch.equal(one[k], three[k]) for k in one), name
    for episodes in ("eval/episodes.csv", "seed_2/eval/episodes.csv"):
        assert (run_dir / episodes).read_text() == (parallel / episodes).read_text(), episodes
    cost = json.loads((parallel / "reproduce.json").read_text())
    ran = [s for s in cost["stages"] if not s["skipped"]]
    assert any(s["beside"] for s in ran) and all(s["threads"] == 2 for s in ran if s["stage"] != "export_onnx_seed1")
    assert "starting beside" in out.stdout


@pytest.mark.slow
def test_a_killed_runner_leaves_its_run_directory_free_and_resumes_with_finished_stages_skipped(tmp_path):
    """reproduce.py killed (SIGKILL to its process group, stages and all) once the recording and a teacher have
    finished: the lock went with it, and the next invocation skips both (their cost from GNU time's records) and
    runs the rest."""
    import os
    import signal
    run_dir = tmp_path / "run"
    runner = subprocess.Popen([sys.executable, "reproduce.py", "--preset", "smoke", "--run-dir", str(run_dir), "--seeds",
                               "1"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline, timed = time.time() + 600, run_dir / "logs" / "train_teacher_seed1.time"
    while not (timed.is_file() and "Elapsed" in timed.read_text()):  # GNU time's record, once the teacher ended
        assert runner.poll() is None and time.time() < deadline, "the teacher never finished"
        time.sleep(0.2)
    os.killpg(runner.pid, signal.SIGKILL)
    runner.wait()
    assert not (run_dir / "reproduce.json").exists()
    out = reproduce(run_dir, "--seeds", "1")
    assert out.returncode == 0, (out.stdout[-3000:], out.stderr[-3000:])
    stages = {s["stage"]: s for s in json.loads((run_dir / "reproduce.json").read_text())["stages"]}
    assert stages["collect_expert"]["skipped"] and stages["train_teacher_seed1"]["skipped"]
    assert stages["train_teacher_seed1"]["wall_s"] > 0  # kept from logs/train_teacher_seed1.time
    assert not stages["evaluate_seed1"]["skipped"] and not stages["export_onnx_seed1"]["skipped"]


@pytest.mark.skipif(not Path("/usr/bin/time").is_file(), reason="GNU time is not installed")
def test_a_stage_whose_invocation_was_killed_keeps_its_cost_from_gnu_times_record(tmp_path):
    """An invocation killed before it wrote reproduce.json loses nothing: the next one skips the stage
    and takes its wall time and peak memory from logs/<stage>.time, what GNU time wrote when it ran
    (here a real stage that sleeps 1.5 s holding 200 MB, measured by the runner's own clock)."""
    script = tmp_path / "stage.py"
    script.write_text("import time\nblock = bytearray(200 * 2**20)\nblock[::4096] = b'x' * len(block[::4096])\n"
                      "time.sleep(1.5)\n")
    ran = reproduce_stage("sleeper", [str(script)], tmp_path / "run" / "logs", tag="test")
    assert not (tmp_path / "run" / "reproduce.json").exists()  # as after a kill: no cost file
    runner = StageRunner(tmp_path / "run", [])
    runner.skip("sleeper", "done already")
    kept = runner.stages[0]
    assert kept["skipped"] and kept["wall_s"] == pytest.approx(ran["wall_s"], abs=0.3) and kept["wall_s"] >= 1.5
    assert kept["peak_rss_mb"] == ran["peak_rss_mb"] and 200 <= kept["peak_rss_mb"] < 400
    runner.skip("never_ran", "done already")
    assert runner.stages[1] == {"stage": "never_ran", "skipped": True}  # nothing invented


@pytest.mark.parametrize("compare", [False, True])
def test_the_other_seeds_evaluations_drive_episodes_only_and_the_first_seeds_keeps_every_analysis(tmp_path, compare):
    """make reproduce's plan at the cpu preset: seeds 2 and 3 evaluate their pooled rows closed loop only (the
    embedding analyses, which nothing reads there, left out), seed 1 every analysis at the preset's sizes, after both."""
    opts = reproduce_module.parse_args(["--preset", "cpu", "--run-dir", str(tmp_path)] + (["--compare"] if compare else []))
    runner = StageRunner(tmp_path, ["--preset", "cpu"], jobs=1)
    reproduce_module.plan_reproduction(runner, opts, tmp_path)
    evaluations = {s.label: s for s in runner.plan if s.argv[0] == "evaluate.py"}
    assert list(evaluations) == ["evaluate_seed2", "evaluate_seed3", "evaluate_seed1"]
    analyses = ("similarity_trajectories", "probe_tuples", "attention_samples", "alignment_groups")
    defaults = evaluate.parse_args(evaluate.Args, evaluate.PRESETS, ["--preset", "cpu"])
    assert all(getattr(defaults, field) > 0 for field in analyses)
    # The closed loop is the same protocol on every seed: only the analyses, the rows and the videos differ.
    per_stage = {*analyses, "run_dir", "seed", "policies", "pool_seed_dirs", "paired_videos", "video_groups",
                 "videos_failures"}
    protocol = {f.name for f in dataclasses.fields(evaluate.Args)} - per_stage
    pooled_rows = {*KEY_STUDENTS, *(reproduce_module.PUBLISHED_STUDENTS if compare else {})}
    for label, stage in evaluations.items():
        args = evaluate.parse_args(evaluate.Args, evaluate.PRESETS, stage.argv[1:])
        first = label == "evaluate_seed1"
        assert [getattr(args, f) for f in analyses] == [getattr(defaults, f) if first else 0 for f in analyses], label
        assert {f: getattr(args, f) for f in protocol} == {f: getattr(defaults, f) for f in protocol}, label
        assert first or set(args.policies) == pooled_rows
    assert runner.dependencies()["evaluate_seed1"] >= {"evaluate_seed2", "evaluate_seed3"}


def test_seed_directories_share_the_data_and_the_summary_is_mean_and_std(tmp_path):
    (tmp_path / "data").mkdir()
    (tmp_path / "expert.pt").write_bytes(b"x")
    assert ensure_seed_dir(tmp_path, 1) == tmp_path
    seed_dir = ensure_seed_dir(tmp_path, 3)
    assert seed_dir == tmp_path / "seed_3" and (seed_dir / "data").resolve() == (tmp_path / "data").resolve()
    dirs = []
    for k, (ae, sr) in enumerate([(0.1, 0.5), (0.3, 0.7)]):
        d = tmp_path / f"s{k}"
        (d / "eval").mkdir(parents=True)
        summary = {"success_rate": sr, "moving_distance_mean": 2.0 + k}
        (d / "eval" / "results.json").write_text(json.dumps({"policies": {"ours": {
            "ae_test": ae, "closed_loop": {"train_scenes": summary, "test_scenes": summary}}}}))
        dirs.append(d)
    seeds_summary(dirs, tmp_path / "SEEDS.md")
    row = [line for line in (tmp_path / "SEEDS.md").read_text().splitlines() if line.startswith("| ours |")][0]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "2" and cells[2] == f"{np.mean([0.1, 0.3]):.3f} ± {np.std([0.1, 0.3], ddof=1):.3f}"
    assert cells[4] == f"{np.mean([50, 70]):.3f} ± {np.std([50, 70], ddof=1):.3f}"


@pytest.mark.slow
@pytest.mark.parametrize("script,extra,name", [("train_teacher.py", [], "teacher"),
                                               ("train_student.py", ["--name", "ddp_student"], "ddp_student")])
def test_torchrun_two_gloo_processes_give_the_same_kind_of_checkpoint(smoke_run, script, extra, name, tmp_path):
    import shutil
    run_dir = tmp_path / "run"  # a copy: the shared run's teacher.pt stays the one-process teacher for every other test
    shutil.copytree(smoke_run[0], run_dir, symlinks=True)
    single = torch.load(run_dir / ("teacher.pt" if name == "teacher" else "rgb_single_infonce.pt"), weights_only=True)
    out = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                          str(ROOT / script), "--preset", "smoke", "--run-dir", str(run_dir), "--torch-threads", "1",
                          *extra], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    ddp = torch.load(run_dir / f"{name}.pt", weights_only=True)
    assert ddp["metrics"]["world_size"] == 2 and single["metrics"]["world_size"] == 1
    assert ddp["model_args"] == single["model_args"] and set(ddp) == set(single)
    assert {k: v.shape for k, v in ddp["model"].items()} == {k: v.shape for k, v in single["model"].items()}
    assert not any(k.startswith("module.") for k in ddp["model"])  # saved unwrapped, loadable by one process


def test_distributed_data_parallel_averages_the_gradients_across_processes(tmp_path):
    """Two gloo processes (torchrun) wrap a model with common.distributed and take one SGD step, each on its
    own batch: both end with the weights of one process's step on the mean of the two batches' gradients,
    which neither rank's own batch alone gives (a run that never averaged would leave them apart)."""
    import os
    out = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                          str(ROOT / "tests" / "ddp_worker.py"), str(tmp_path)], cwd=ROOT, capture_output=True,
                         text=True, timeout=300, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert out.returncode == 0, out.stderr[-3000:]
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1)]

    def one_process_step(batches):
        torch.manual_seed(0)
        model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2))
        optimizer = torch.optim.SGD(model.parameters(), lr=0.5)
        loss = sum(torch.nn.functional.mse_loss(model(x), y) for x, y in batches) / len(batches)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        return model.state_dict()

    batches = []
    for rank in (0, 1):
        g = torch.Generator().manual_seed(100 + rank)
        batches.append((torch.randn(6, 4, generator=g), torch.randn(6, 2, generator=g)))
    averaged, alone = one_process_step(batches), one_process_step(batches[:1])
    for key, value in averaged.items():
        torch.testing.assert_close(ranks[0][key], value, rtol=1e-6, atol=1e-7)
        torch.testing.assert_close(ranks[1][key], value, rtol=1e-6, atol=1e-7)
    assert any(not torch.allclose(ranks[0][k], alone[k]) for k in alone)
