"""The runners' stage graph (common/runner.py) on graphs whose answer is known: a stage never starts before
the files it reads exist, independent stages overlap with --jobs 2 and not with 1, a failed stage stops the
stages reading its outputs and no other, and a second runner (or a stage by hand) on a run directory a runner
holds is refused in one line naming it, until the holder ends, however it ends."""
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from common.runner import StageRunner

ROOT = Path(__file__).resolve().parents[1]

STAGE = textwrap.dedent("""\
    import json, sys, time
    from pathlib import Path
    out, seconds, fail, reads = Path(sys.argv[1]), float(sys.argv[2]), sys.argv[3] == "fail", sys.argv[4:]
    start = time.time()
    missing = [r for r in reads if not Path(r).is_file()]
    time.sleep(seconds)
    if fail:
        sys.exit(3)
    out.write_text(json.dumps({"start": start, "end": time.time(), "missing_inputs": missing}))
    """)


def plan(runner: StageRunner, folder: Path, label: str, seconds: float, reads=(), fail=False):
    """A stage that checks its inputs exist when it starts, sleeps, and writes folder/label.json (its start, end)."""
    script = folder / "stage.py"
    script.write_text(STAGE)
    out = folder / f"{label}.json"
    inputs = [folder / f"{r}.json" for r in reads]
    runner.command(label, [str(script), str(out), str(seconds), "fail" if fail else "ok", *map(str, inputs)], inputs,
                   [out], lambda: None)


def times(folder: Path, label: str) -> dict:
    return json.loads((folder / f"{label}.json").read_text())


def diamond(runner: StageRunner, folder: Path, fail_b=False):
    """a -> (b, c) -> d, and e alone: b and c (and e) are independent of each other."""
    plan(runner, folder, "a", 0.3)
    plan(runner, folder, "b", 1.0, reads=["a"], fail=fail_b)
    plan(runner, folder, "c", 1.0, reads=["a"])
    plan(runner, folder, "d", 0.1, reads=["b", "c"])
    plan(runner, folder, "e", 1.0)


@pytest.mark.parametrize("jobs", [1, 2])
def test_stages_start_when_their_inputs_exist_and_overlap_only_with_jobs(tmp_path, jobs):
    runner = StageRunner(tmp_path, [], jobs=jobs)
    diamond(runner, tmp_path)
    runner.run()
    t = {label: times(tmp_path, label) for label in "abcde"}
    assert all(not t[k]["missing_inputs"] for k in t)
    assert t["b"]["start"] >= t["a"]["end"] and t["c"]["start"] >= t["a"]["end"]
    assert t["d"]["start"] >= max(t["b"]["end"], t["c"]["end"])
    intervals = sorted((t[k]["start"], t[k]["end"]) for k in t)
    overlaps = sum(s2 < e1 for (_, e1), (s2, _) in zip(intervals, intervals[1:]))
    assert (overlaps == 0) if jobs == 1 else (overlaps >= 2), intervals
    costs = {s["stage"]: s for s in runner.stages}
    assert set(costs) == set("abcde") and all(not s["skipped"] for s in costs.values())
    if jobs == 2:
        assert "c" in costs["b"]["beside"] or "e" in costs["b"]["beside"], costs["b"]
        assert all(s["end_s"] >= s["start_s"] for s in costs.values())


def test_the_same_graph_through_submitits_local_executor(tmp_path):
    """--launcher submitit-local: each stage one submitit job (the code path SLURM takes, without SLURM), submitted
    once the stages writing its inputs are done; a failed job stops its dependants and no other."""
    from types import SimpleNamespace
    from common.runner import make_executor
    opts = SimpleNamespace(launcher="submitit-local", slurm_time_min=5, slurm_cpus=None, slurm_partition=None)
    runner = StageRunner(tmp_path, [], jobs=2, executor=make_executor(opts, tmp_path))
    diamond(runner, tmp_path, fail_b=True)
    with pytest.raises(SystemExit) as failure:
        runner.run()
    assert "b failed" in str(failure.value) and "not run for it: d" in str(failure.value)
    t = {label: times(tmp_path, label) for label in "ace"}
    assert t["c"]["start"] >= t["a"]["end"] and not any(v["missing_inputs"] for v in t.values())
    costs = {s["stage"]: s for s in runner.stages}
    assert set(costs) == set("ace") and all(s["job_id"] for s in costs.values())
    assert all((tmp_path / "logs" / "submitit" / costs[k]["job_id"]).is_dir() for k in costs)


def test_a_failed_stage_stops_its_dependants_and_no_other(tmp_path, capsys):
    runner = StageRunner(tmp_path, [], jobs=2)
    diamond(runner, tmp_path, fail_b=True)
    with pytest.raises(SystemExit) as failure:
        runner.run()
    assert "b failed" in str(failure.value) and "not run for it: d" in str(failure.value)
    assert {p.stem for p in tmp_path.glob("*.json")} == {"a", "c", "e"}  # d never started, c and e finished
    assert "[reproduce] d: not run, it reads the outputs of b" in capsys.readouterr().out


def test_a_stage_done_already_is_skipped_when_it_becomes_ready(tmp_path):
    """done() is asked once the stage's inputs are ready (here after a has rewritten a.json), not at planning."""
    runner = StageRunner(tmp_path, [], jobs=1)
    plan(runner, tmp_path, "a", 0.1)
    asked = []
    runner.command("b", ["-c", "raise SystemExit(1)"], [tmp_path / "a.json"], [tmp_path / "b.json"],
                   lambda: asked.append((tmp_path / "a.json").is_file()) or "done already")
    runner.run()
    assert asked == [True] and [s["stage"] for s in runner.stages if s["skipped"]] == ["b"]


def test_a_cycle_in_the_plan_is_one_line_not_a_hang(tmp_path):
    runner = StageRunner(tmp_path, [], jobs=2)
    plan(runner, tmp_path, "x", 0.1, reads=["y"])
    plan(runner, tmp_path, "y", 0.1, reads=["x"])
    with pytest.raises(SystemExit, match="no stage can start: x, y wait on each other's outputs"):
        runner.run()


RUNNER = textwrap.dedent("""\
    import sys, time
    sys.path.insert(0, {root!r})
    from common.runner import StageRunner
    runner = StageRunner(__import__("pathlib").Path(sys.argv[1]), [])
    print("holding", flush=True)
    time.sleep(60)
    """)


def test_one_runner_a_run_directory_and_no_stage_by_hand_in_it(tmp_path):
    """A runner holds its run directory: a second runner there, and a stage started by hand in it or in a seed
    directory under it, get one line naming the holder's pid, exit 2, and nothing written; once the holder is
    killed (SIGKILL: no cleanup of its own) the directory is free."""
    run = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", RUNNER.format(root=str(ROOT)), str(run)], stdout=subprocess.PIPE,
                              text=True)
    try:
        assert holder.stdout.readline().strip() == "holding"
        second = subprocess.run([sys.executable, "reproduce.py", "--preset", "smoke", "--run-dir", str(run)], cwd=ROOT,
                                capture_output=True, text=True, timeout=120)
        lines = second.stderr.strip().splitlines()
        assert second.returncode == 2 and len(lines) == 1 and f"pid {holder.pid}:" in lines[0], second.stderr
        for run_dir in (run, run / "seed_2"):
            by_hand = subprocess.run([sys.executable, "train_student.py", "--preset", "smoke", "--run-dir", str(run_dir)],
                                     cwd=ROOT, capture_output=True, text=True, timeout=120)
            lines = by_hand.stderr.strip().splitlines()
            assert by_hand.returncode == 2 and len(lines) == 1 and f"a runner is writing {run} (pid {holder.pid}:" in \
                lines[0], by_hand.stderr
        assert sorted(p.name for p in run.iterdir()) == [".runner.lock"]
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    free = subprocess.run([sys.executable, "-c", RUNNER.format(root=str(ROOT)).replace("time.sleep(60)", ""), str(run)],
                          capture_output=True, text=True, timeout=120)
    assert free.returncode == 0 and free.stdout.strip() == "holding", free.stderr
