"""export_onnx.py: the files pass onnx.checker, FP32/FP16 parity against torch (recomputed here),
the streaming form equals the window model, the ONNX closed loop takes torch's actions, and a failed
export leaves no .onnx behind."""
import json
import os
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from common.dataset import EpisodeDataset
from common.env import NavEnv
from common.onnx_policy import OnnxStudentPolicy, OnnxTeacherPolicy, ort_session
from common.student import WindowPolicy, load_student
from common.teacher import load_teacher, preprocess_omni_depth, teacher_goals
from common.world import CameraModel, to_omni
from export_onnx import student_samples
from stages import run_stage

ROOT = Path(__file__).resolve().parents[1]
NAME = "rgb_single_infonce"


def run(script, run_dir, *extra):
    return run_stage(script, "--run-dir", run_dir, *extra)


@pytest.fixture(scope="module")
def run_dir(recorded_run):
    run_dir = recorded_run  # conftest's shared planner recording, copied
    for script, extra in (("train_teacher.py", ["--goal-history", "3"]), ("train_student.py", ["--dagger-rounds", "0"]),
                          ("export_onnx.py", ["--policies", NAME, "teacher"])):
        out = run(script, run_dir, *extra)
        assert out.returncode == 0, out.stderr[-3000:]
    # the exporter's known notices are silenced; nothing else is (see known_exporter_notices_silenced)
    assert not [line for line in out.stderr.splitlines() if "torchvision is not installed" in line or "_flat_weights" in line
                or "LeafSpec" in line], out.stderr[-2000:]
    return run_dir


@pytest.mark.slow
def test_files_pass_the_checker_with_named_inputs(run_dir):
    expected = {f"{NAME}_{form}{p}.onnx": names for form, names in
                (("window", ["frames", "goals"]), ("encoder", ["frame"]), ("head", ["frame_embeddings", "goals"]),
                 ("step", ["frame", "cached_embeddings", "goals"]))
                for p in ("", "_fp16")}
    expected.update({f"teacher{p}.onnx": ["omni_depth", "goals"] for p in ("", "_fp16")})
    for file, inputs in expected.items():
        model = onnx.load(run_dir / "export" / file)
        onnx.checker.check_model(model, full_check=True)
        assert [i.name for i in model.graph.input] == inputs
        assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
        float_io = {i.type.tensor_type.elem_type for i in list(model.graph.input) + list(model.graph.output)}
        assert float_io == {onnx.TensorProto.FLOAT}  # FP16 files keep float32 inputs and outputs
    assert not list((run_dir / "export").glob(".*tmp"))


@pytest.mark.slow
def test_parity_against_torch_on_real_samples(run_dir):
    model, _ = load_student(run_dir / f"{NAME}.pt")
    test = EpisodeDataset(run_dir / "data" / "test")
    frames, goals = student_samples(test, model, 12, 6.0)
    with torch.no_grad():
        reference = model(frames, goals)[0].numpy()
    checks = [(file, bound, {}) for file, bound in ((f"{NAME}_window.onnx", 1e-4), (f"{NAME}_window_fp16.onnx", 1e-2))]
    allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []  # Linux only
    if len(allowed) >= 2:  # a pool thread pinned to a CPU of its own (bench_export's `fused pinned`) computes the same
        checks.append((f"{NAME}_window.onnx", 1e-4, {"threads": 2, "pool_cpus": str(allowed[1] + 1)}))
    for file, bound, options in checks:
        session = ort_session(run_dir / "export" / file, **options)
        actions = np.concatenate([session.run(["action"], {"frames": frames[i:i + 1].numpy(),
                                                           "goals": goals[i:i + 1].numpy()})[0] for i in range(12)])
        assert np.abs(actions - reference).max() <= bound, (file, options)
    teacher = load_teacher(run_dir / "teacher.pt")
    for precision, bound in (("fp32", 1e-4), ("fp16", 1e-2)):
        onnx_teacher = OnnxTeacherPolicy(run_dir / "export", 6.0, teacher.goal_history, precision)
        onnx_teacher.reset()  # driven along the first episode: its goal history fills as on a robot
        for i in range(min(8, test.episodes[0]["info"]["length"])):
            rgb, depth = test.views(i)
            goals = teacher_goals(test.goal_local, test.tuple_episode_start, [i], teacher.goal_history)
            with torch.no_grad():
                expected = teacher(preprocess_omni_depth(to_omni(depth), 6.0), goals)[0][0]
            assert np.abs(onnx_teacher.act(rgb, depth, test.goal_local[i]) - expected.numpy()).max() <= bound
    with pytest.raises(ValueError, match="re-export"):
        OnnxTeacherPolicy(run_dir / "export", 6.0, teacher.goal_history + 1)
    report = json.loads((run_dir / "export" / "latency.json").read_text())
    parity = report["policies"][NAME]["parity"]
    assert parity["window_fp32"]["max_abs_diff"] <= 1e-4 and parity["window_fp16"]["max_abs_diff"] <= 1e-2
    assert parity["streaming_vs_window_fp32"] <= 1e-5  # the streaming form equals the window model
    assert parity["step_fp32"]["max_abs_diff"] <= 1e-4 and parity["step_vs_window_fp32"] <= 1e-5  # so does the step file
    rows = {(r["policy"], r["form"], r["backend"], r["precision"]) for r in report["latency"]}
    for form in ("window", "streaming step", "encoder"):
        for backend, precision in (("torch eager", "fp32"), ("onnxruntime CPUExecutionProvider", "fp32"),
                                   ("onnxruntime CPUExecutionProvider", "fp16")):
            assert (NAME, form, backend, precision) in rows
    for precision in ("fp32", "fp16"):  # the step as a control loop calls it, once per period (smoke: 10 ms)
        paced = (NAME, "streaming step, paced 10 ms, 1 thread, bound", "onnxruntime CPUExecutionProvider", precision)
        assert paced in rows
    assert all(r["runs"] == (10 if "paced" in r["form"] else 30) and r["p99_ms"] >= r["p50_ms"] > 0
               for r in report["latency"])
    assert "## Latency" in (run_dir / "export" / "REPORT.md").read_text()


@pytest.mark.slow
def test_onnx_closed_loop_takes_the_torch_actions(run_dir):
    """The step file driven as on a robot (one session run per step, the embeddings cached, the episode's
    first step padding the window) against the torch student's streaming form."""
    model, _ = load_student(run_dir / f"{NAME}.pt")
    torch_policy = WindowPolicy(model, 6.0)
    onnx_policy = OnnxStudentPolicy(run_dir / "export", NAME, "rgb", "single", model.window, 6.0)
    env = NavEnv(obs_mode="images", camera=CameraModel(32, 16), max_steps=20)
    obs, info = env.reset(seed=0, options={"layout_seed": 4_000_123, "scene": "night", "goal_mode": "circle"})
    for _ in range(20):
        action = torch_policy.act(obs["rgb"], obs["depth"], obs["goal"])
        assert np.abs(onnx_policy.act(obs["rgb"], obs["depth"], obs["goal"]) - action).max() <= 1e-4
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    env.close()


@pytest.mark.slow
def test_a_stateful_students_step_carries_its_state_as_the_torch_forward_over_the_episode(run_dir):
    """--memory episode: the exported step takes the LSTM state in and gives it out. Run frame by frame over a test
    episode from zeros it gives the torch forward over the whole episode at once (FP32 1e-5, FP16 1e-2);
    OnnxStudentPolicy and the robot's node (deploy/policy_node.py's StreamingStudent) keep the state as the torch
    student does, and their reset restarts it, as at an episode's start."""
    import sys
    sys.path.insert(0, str(ROOT / "deploy"))
    from policy_node import StreamingStudent
    from common.student import student_inputs
    out = run("train_student.py", run_dir, "--memory", "episode", "--sequence-length", "4", "--name", "stateful",
              "--dagger-rounds", "0")
    assert out.returncode == 0, out.stderr[-2000:]
    out = run("export_onnx.py", run_dir, "--policies", "stateful")
    assert out.returncode == 0, out.stderr[-2000:]
    export = run_dir / "export"
    for p in ("", "_fp16"):
        assert [i.name for i in onnx.load(export / f"stateful_step{p}.onnx").graph.input] == ["frame", "goal", "h", "c"]
    assert not list(export.glob("stateful_window*")) and not list(export.glob("stateful_head*"))
    meta = json.loads((export / "stateful_policy.json").read_text())
    assert (meta["memory"], meta["window"]) == ("episode", 1)
    model, _ = load_student(run_dir / "stateful.pt")
    test = EpisodeDataset(run_dir / "data" / "test")
    last = int(test.starts[1]) - 1 if len(test.starts) > 1 else len(test) - 1  # the first episode, whole
    frames, goals = student_inputs(model, test, last, 6.0)  # (1, P, C, H, W), (1, P, 2)
    with torch.no_grad():
        reference = model(frames, goals)[0][0].numpy()  # (P, 3): the LSTM over the episode at once
    for precision, bound in (("fp32", 1e-5), ("fp16", 1e-2)):
        session = ort_session(export / f"stateful_step{'' if precision == 'fp32' else '_fp16'}.onnx")
        h = c = np.zeros((1, 1, model.lstm.hidden_size), np.float32)
        for k in range(frames.shape[1]):
            action, _, h, c = session.run(None, {"frame": frames[:, k].numpy(), "goal": goals[:, k].numpy(), "h": h, "c": c})
            assert np.abs(action[0] - reference[k]).max() <= bound, (precision, k)
    torch_policy, onnx_policy = WindowPolicy(model, 6.0), OnnxStudentPolicy(export, "stateful", "rgb", "single", 1, 6.0)
    node = StreamingStudent(export, "stateful")
    for episode in range(2):  # the second after a reset: from zeros again
        for policy in (torch_policy, onnx_policy, node):
            policy.reset()
        for i in range(int(test.starts[0]), last + 1):
            rgb, depth = test.views(i)
            expected = torch_policy.act(rgb, depth, test.goal_local[i])
            np.testing.assert_allclose(expected, reference[i - int(test.starts[0])], atol=1e-5)
            assert np.abs(onnx_policy.act(rgb, depth, test.goal_local[i]) - expected).max() <= 1e-5
            assert np.abs(node.act(node.preprocess(rgb[0]), test.goal_local[i]) - expected).max() <= 1e-5
    from bag_to_dataset import checkpoint_error, replay  # a bag's replay: the node's step against the torch AE path
    replayed, torch_error = replay(run_dir / "data" / "test", export, "stateful", "fp32"), \
        checkpoint_error(run_dir / "data" / "test", model, run_dir / "stateful.pt")
    for a, b in zip(replayed["episodes"], torch_error["episodes"]):
        assert a["frames"] == b["frames"] and a["action_error"] == pytest.approx(b["action_error"], rel=1e-4, abs=1e-8)


@pytest.mark.slow
def test_failed_exports_leave_nothing_behind(run_dir):
    shutil.copy(run_dir / f"{NAME}.pt", run_dir / "other.pt")
    out = run("export_onnx.py", run_dir, "--policies", "other", "--fp32-tolerance", "-1")  # a bound nothing meets
    assert out.returncode != 0 and "parity failure for other window fp32" in out.stderr
    assert not list((run_dir / "export").glob("other*")) and not list((run_dir / "export").glob(".*tmp"))
    out = run("export_onnx.py", run_dir, "--policies", "other", "--opset", "11")
    assert out.returncode != 0 and "--opset 11 is unsupported" in out.stderr
    out = run("export_onnx.py", run_dir, "--policies", "nobody")
    assert out.returncode != 0 and "nobody.pt does not exist" in out.stderr
    (run_dir / "other.pt").unlink()


def test_trtexec_traces_give_the_same_statistics_as_our_timing(tmp_path, monkeypatch):
    from common.latency import tensorrt_note, trtexec_fp16, trtexec_trace_stats
    latencies = np.random.default_rng(0).gamma(4.0, 0.2, size=500)  # ms, a right tail like a real trace
    trace = [{"startComputeMs": 0.3 * i, "computeMs": 0.9 * x, "latencyMs": float(x)} for i, x in enumerate(latencies)]
    stats = trtexec_trace_stats(trace)
    assert stats["runs"] == 500
    np.testing.assert_allclose([stats["mean_ms"], stats["p50_ms"], stats["p99_ms"]],
                               [latencies.mean(), np.median(latencies), np.percentile(latencies, 99)])
    for bad in ([], [{"computeMs": 1.0}]):
        with pytest.raises(ValueError, match="latencyMs"):
            trtexec_trace_stats(bad)
    monkeypatch.setenv("PATH", str(tmp_path))  # no trtexec: nothing is built or written, and the note says so
    onnx_file = tmp_path / "model.onnx"
    assert trtexec_fp16(onnx_file, 10) is None and not list(tmp_path.iterdir())
    assert "no trtexec on PATH" in tensorrt_note()


def test_paced_timing_spaces_the_calls_and_times_only_the_call():
    import time
    from common.latency import timing
    starts = []

    def call():  # 2 ms of work, its start time recorded
        starts.append(time.perf_counter())
        time.sleep(0.002)
    stats = timing(call, runs=8, warmup=2, period_s=0.02)
    gaps = np.diff(starts)  # a control loop's period between the starts of consecutive calls
    assert len(starts) == 10 and gaps.min() >= 0.02 - 1e-4, gaps
    assert 2.0 <= stats["mean_ms"] < 10.0, stats  # the call's time, not the period's sleep
    starts.clear()
    timing(call, runs=8, warmup=2)  # back to back: the next call starts as soon as one ends
    assert np.diff(starts).min() < 0.02
