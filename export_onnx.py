"""Stage 5: export the student (and, with flags, the teacher and baselines) to ONNX in FP32 and FP16,
check parity against torch on real samples, and time them as the paper does (mean and p99; Table III).

    python export_onnx.py --run-dir runs/cpu                    # ours (rgb_single_infonce)
    python export_onnx.py --run-dir runs/cpu --all              # every student and the teacher

Reads:  runs/NAME/<name>.pt, teacher.pt, data/test/ (real samples for the parity check).
Writes: runs/NAME/export/<name>_window[_fp16].onnx   the whole policy: frames (1, T, C, H, V*W),
                                                     goals (1, T, 2) -> action (1, 3), z (1, z_dim)
        export/<name>_encoder[_fp16].onnx  the streaming form's per-step part: frame (1, C, H, V*W) -> (1, V*D)
        export/<name>_head[_fp16].onnx     its LSTM + MLPs: frame_embeddings (1, T, V*D), goals (1, T, 2)
        export/<name>_step[_fp16].onnx     both as one graph, what a robot runs per control step (one session):
                                           frame, cached_embeddings (1, T-1, V*D), goals (1, T, 2) -> action,
                                           z, embedding (the frame's, cached by the caller)
        export/<name>_policy.json          what a robot-side runner needs besides the files: input sizes and
                                           preprocessing, window, action scale (m/s, rad/s), control rate
        export/teacher[_fp16].onnx         omni_depth (1, 1, H, 4W), goals (1, K, 2) -> action, z1
        export/latency.json, export/REPORT.md (parity and latency tables)
Next:   python evaluate.py --run-dir runs/NAME --backend onnx   (the closed loop through ONNX Runtime)
        python deploy/policy_node.py --ros-args -p export_dir:=runs/NAME/export   (on a robot, over ROS 2)

FP16 in the TensorRT manner: the weights and all compute in half precision (a half copy of the
model, exported), with Cast nodes at the edges so inputs and outputs stay float32 and the robot-side
code is unchanged. Inputs are preprocessed (common.student.preprocess_frames, preprocess_goal).
On this project's CPUs FP16 is slower than FP32 (no half-precision arithmetic units): the FP16
files are for GPUs, where the TensorRT execution provider builds an FP16 engine from them if
onnxruntime-gpu with TensorRT is installed. Every file is written to a temporary name, checked
by onnx.checker and against torch, and only then renamed into place: a failed export leaves no
.onnx behind.
"""
from __future__ import annotations

import contextlib
import copy
import dataclasses
import gc
import importlib.util
import json
import logging
import os
import platform
import shutil
import subprocess
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from common.checkpoint import check_trained_on, load_checkpoint
from common.cli import args_summary, check_at_least, check_run_dir, parse_args, user_error, user_errors
from common.dataset import EpisodeDataset
from common.io import atomic_write_bytes, atomic_write_json, provenance
from common.onnx_policy import BoundRun, ort_session
from common.student import dataset_windows, load_student
from common.encoders import IMAGENET_MEAN, IMAGENET_STD
from common.env import CONTROL_HZ, MAX_ANGULAR_SPEED, MAX_LINEAR_SPEED
from common.policy_parts import GOAL_SCALE
from common.teacher import load_teacher, preprocess_omni_depth, teacher_goals

CHECKED_FIELDS = ("schema_version", "image_width", "image_height", "num_cameras", "camera")  # checkpoint vs data
MIN_OPSET = 17  # LSTM, LayerNorm-free graphs and the dynamo exporter's translations need >= 17


@dataclass
class Args:
    run_dir: str = "runs/cpu"
    """the run directory: reads <name>.pt, writes export/"""
    preset: str = "cpu"
    policies: tuple[str, ...] = ("rgb_single_infonce",)
    """students to export by name (<name>.pt) and/or 'teacher'"""
    all: bool = False
    """export every student in the run directory and the teacher"""
    opset: int = 18
    """ONNX opset (>= 17)"""
    parity_samples: int = 64
    """real test-split samples compared between ONNX Runtime and torch"""
    fp32_tolerance: float = 1e-4
    """max |action_onnx - action_torch| for FP32 (normalized actions in [-1, 1])"""
    fp16_tolerance: float = 1e-2
    """the same for FP16: half precision has a 2^-11 ~ 5e-4 relative step, and errors add up over the
    encoder, LSTM and MLP; 1e-2 is 0.5% of the action range"""
    latency_runs: int = 1000
    """timed runs per model and backend, batch 1, after the warm-up"""
    warmup_runs: int = 50
    """untimed runs before the latency measurement"""
    threads: int = 2
    """intra-op threads for torch and ONNX Runtime (recorded)"""
    paced_period_ms: float = 100.0
    """the ONNX streaming step is also timed as a control loop calls it: each call, then a sleep to the end
    of this period (the robot's 10 Hz; after an idle gap the step pays cold caches and wake-ups, README,
    'a fifth look'), on the caller's thread with inputs and outputs bound once, as the robot-side
    OnnxStudentPolicy runs it; 0: no paced rows"""
    paced_runs: int = 300
    """timed calls of the paced row (300 x 100 ms = 30 s a row), after 5 paced warm-up calls"""


PRESETS = {"smoke": dict(parity_samples=8, latency_runs=30, warmup_runs=5, paced_period_ms=10.0, paced_runs=10),
           "cpu": dict(), "paper": dict()}


class FrameEncoder(nn.Module):
    """The streaming form's per-step part: one preprocessed frame -> its embedding."""

    def __init__(self, student):
        super().__init__()
        self.student = student

    def forward(self, frame):  # (1, C, H, V*W) -> (1, V*D)
        return self.student.encode_frames(frame)


class WindowHead(nn.Module):
    """The streaming form's head: the LSTM and MLPs over the cached embeddings of the last T frames."""

    def __init__(self, student):
        super().__init__()
        self.student = student

    def forward(self, frame_embeddings, goals):  # (1, T, V*D), (1, T, 2) -> (1, 3), (1, z)
        return self.student.head(frame_embeddings, goals)


class StreamingStep(nn.Module):
    """The streaming form's control step as one graph (one ONNX Runtime session per step: two sessions one
    after the other cost a longer tail, benchmarks/bench_export.py): the newest frame, the cached embeddings
    of the T - 1 steps before and the last T goals -> action, z and the newest frame's embedding."""

    def __init__(self, student):
        super().__init__()
        self.student = student

    def forward(self, frame, cached_embeddings, goals):  # (1, C, H, V*W), (1, T-1, V*D), (1, T, 2)
        embedding = self.student.encode_frames(frame)  # (1, V*D)
        action, z = self.student.head(torch.cat([cached_embeddings, embedding[:, None]], 1), goals)
        return action, z, embedding  # (1, 3), (1, z), (1, V*D)


class HalfPrecision(nn.Module):
    """A half-precision copy of `module` with float32 inputs and outputs (Casts at the edges)."""

    def __init__(self, module):
        super().__init__()
        self.inner = copy.deepcopy(module).half()

    def forward(self, *inputs):
        outputs = self.inner(*(x.half() for x in inputs))
        return outputs.float() if torch.is_tensor(outputs) else tuple(out.float() for out in outputs)


@contextlib.contextmanager
def known_exporter_notices_silenced():
    """The dynamo exporter's notices that say nothing about our models, about 12 lines per export:
    'torchvision is not installed' (its operators are not used here), the LSTM's `_flat_weights` being
    treated as constants (they are: weights are frozen in an export; parity checks the result), and a
    pytree deprecation inside torch. Any other warning still shows."""
    registration = logging.getLogger("torch.onnx._internal.exporter._registration")
    level = registration.level
    registration.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r"The tensor attributes .*_flat_weights", category=UserWarning)
            warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\)", category=FutureWarning)
            yield
    finally:
        registration.setLevel(level)


def export(module: nn.Module, inputs: tuple, input_names, output_names, path: Path, opset: int) -> Path:
    """torch.onnx.export (the dynamo exporter) into a temporary file next to `path`, then
    onnx.checker; returns the temporary file (renamed into place once parity holds)."""
    import onnx
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with known_exporter_notices_silenced():
            program = torch.onnx.export(module.eval(), inputs, dynamo=True, opset_version=opset, input_names=input_names,
                                        output_names=output_names, verbose=False)
        program.save(str(tmp), external_data=False)
        onnx.checker.check_model(str(tmp), full_check=True)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return tmp


@contextlib.contextmanager
def staged(files: dict):
    """{final path: temporary file}, filled inside the block: on success every temporary file is
    renamed into place, on any failure all of them are removed (no half-written .onnx is left)."""
    try:
        yield files
    except BaseException:
        for tmp in files.values():
            tmp.unlink(missing_ok=True)
        raise
    for final, tmp in files.items():
        os.replace(tmp, final)


def timing(fn, runs: int, warmup: int, gc_off: bool = True, period_s: float = 0.0) -> dict:
    """fn()'s latency over `runs` calls after `warmup`; Python's garbage collector is off while timing (as
    timeit does), so that a collection of the caller's garbage is not charged to the model. period_s > 0
    paces the calls as a control loop does: after each call, sleep to the end of its period (0: back to back)."""
    def pace(t0: float) -> None:
        if period_s > 0:
            time.sleep(max(0.0, t0 + period_s - time.perf_counter()))
    for _ in range(warmup):
        t0 = time.perf_counter()
        fn()
        pace(t0)
    times = np.empty(runs)
    was_on = gc.isenabled()
    if gc_off:
        gc.disable()
    try:
        for i in range(runs):
            t0 = time.perf_counter()
            fn()
            times[i] = time.perf_counter() - t0
            pace(t0)
    finally:
        if was_on:
            gc.enable()
    return latency_stats(1000 * times)


def latency_stats(ms: np.ndarray) -> dict:
    """Milliseconds per run (runs,) -> the statistics every latency row carries."""
    return {"mean_ms": float(ms.mean()), "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "runs": len(ms)}


def trtexec_trace_stats(trace: list[dict]) -> dict:
    """A trtexec --exportTimes trace (one entry per inference; 'latencyMs' is its host latency: input copy,
    compute and output copy) -> the same statistics as `timing`'s."""
    if not trace or any("latencyMs" not in entry for entry in trace):
        raise ValueError("a trtexec --exportTimes trace is a non-empty list of entries with 'latencyMs'")
    return latency_stats(np.array([entry["latencyMs"] for entry in trace], dtype=np.float64))


TRTEXEC_WARMUP_MS = 500  # trtexec counts its warm-up in milliseconds, not runs


def trtexec_fp16(onnx_path: Path, runs: int) -> dict | None:
    """With NVIDIA's trtexec on PATH: build an FP16 engine from `onnx_path` (saved beside it as .engine,
    written to a temporary name first) and time `runs` batch-1 inferences after TRTEXEC_WARMUP_MS of
    warm-up; None where trtexec is absent or fails (said in one line)."""
    exe = shutil.which("trtexec")
    if exe is None:
        return None
    engine = onnx_path.with_suffix(".engine")
    tmp_engine, trace = engine.with_name(f".{engine.name}.{os.getpid()}.tmp"), onnx_path.with_suffix(".trtexec.json")
    try:
        out = subprocess.run([exe, f"--onnx={onnx_path}", "--fp16", f"--saveEngine={tmp_engine}", f"--iterations={runs}",
                              "--duration=0", f"--warmUp={TRTEXEC_WARMUP_MS}", f"--exportTimes={trace}"],
                             capture_output=True, text=True, timeout=1800)
        if out.returncode != 0:  # the other rows stand; this one is reported missing, with trtexec's last word
            last = (out.stderr or out.stdout).strip().splitlines()[-1:] or ["no output"]
            print(f"[export] trtexec failed on {onnx_path} (exit {out.returncode}: {last[0]}): no TensorRT row for it")
            return None
        stats = trtexec_trace_stats(json.loads(trace.read_text()))
        os.replace(tmp_engine, engine)
        return stats
    finally:
        tmp_engine.unlink(missing_ok=True)
        trace.unlink(missing_ok=True)


def gpu_providers() -> list[str]:
    import onnxruntime as ort
    return [p for p in ("TensorrtExecutionProvider", "CUDAExecutionProvider") if p in ort.get_available_providers()]


def student_samples(data: EpisodeDataset, model, count: int, max_depth: float):
    """`count` real windows spread over a split: frames (N, T, C, H, V*W), goals (N, T, 2)."""
    picks = np.linspace(0, len(data) - 1, count).round().astype(int)
    return dataset_windows(data, picks, model.modality, model.view, model.window, max_depth)


def check_parity(label: str, onnx_out: np.ndarray, torch_out: np.ndarray, bound: float) -> dict:
    diff = np.abs(onnx_out - torch_out)  # (N, 3)
    worst = np.unravel_index(int(diff.argmax()), diff.shape)
    row = {"max_abs_diff": float(diff.max()), "mean_abs_diff": float(diff.mean()), "bound": bound,
           "worst_sample": int(worst[0]), "worst_component": ["vx", "vy", "omega"][worst[1]]}
    print(f"[export] parity {label}: max |onnx - torch| = {row['max_abs_diff']:.2e} (sample {row['worst_sample']}, "
          f"{row['worst_component']}; bound {bound:g})")
    if not row["max_abs_diff"] <= bound:
        raise RuntimeError(f"[export] parity failure for {label}: max |action_onnx - action_torch| = "
                           f"{row['max_abs_diff']:.3e} > {bound:g} at sample {row['worst_sample']}; nothing was written")
    return row


def run_all(session, feeds: list[dict]) -> np.ndarray:
    return np.concatenate([session.run(["action"], f)[0] for f in feeds])


def check_matches_data(path: Path, recorded: dict, test: EpisodeDataset) -> None:
    """A checkpoint trained on other images (size, cameras, schema) than the parity samples: one line."""
    with user_errors():
        check_trained_on(recorded, test.meta, CHECKED_FIELDS, str(path), f"the test split {test.split_dir / 'meta.json'}")


def export_student(name: str, path: Path, args: Args, test: EpisodeDataset, out_dir: Path, max_depth: float,
                   latency_rows: list) -> dict:
    with user_errors():  # missing or truncated: one line naming the file
        model, ckpt = load_student(path)
    if model.memory != "window":  # the streaming step's state in and out is not built (issue 56: only if it is adopted)
        user_error(f"{path}: a student with --memory {model.memory} (its LSTM state carried over the episode) has no "
                   f"windowed export; export_onnx.py exports --memory window students")
    check_matches_data(path, ckpt["dataset"], test)
    frames, goals = student_samples(test, model, args.parity_samples, max_depth)  # (N, T, C, H, VW), (N, T, 2)
    n, t = frames.shape[:2]
    with torch.no_grad():
        torch_action = model(frames, goals)[0].numpy()
        embeddings = model.encode_frames(frames.reshape(n * t, *frames.shape[2:])).reshape(n, t, -1)  # (N, T, V*D)
    window_in, frame_in = (frames[:1], goals[:1]), (frames[:1, 0],)
    head_in = (embeddings[:1], goals[:1])
    step_in = (frames[:1, -1], embeddings[:1, :-1], goals[:1])
    forms = {  # form: (module, example inputs, input names)
        "window": (model, window_in, ["frames", "goals"]),
        "encoder": (FrameEncoder(model), frame_in, ["frame"]),
        "head": (WindowHead(model), head_in, ["frame_embeddings", "goals"]),
        "step": (StreamingStep(model), step_in, ["frame", "cached_embeddings", "goals"]),
    }
    outputs_of = {"encoder": ["embedding"], "step": ["action", "z", "embedding"]}
    parity = {}
    with staged({}) as tmp:
        for form, (module, inputs, names) in forms.items():
            outputs = outputs_of.get(form, ["action", "z"])
            for precision in ("fp32", "fp16"):
                final = out_dir / f"{name}_{form}{'' if precision == 'fp32' else '_fp16'}.onnx"
                tmp[final] = export(module if precision == "fp32" else HalfPrecision(module), inputs, names, outputs,
                                    final, args.opset)
        sessions = {f.name: ort_session(p, args.threads) for f, p in tmp.items()}
        for precision, sfx, bound in (("fp32", "", args.fp32_tolerance), ("fp16", "_fp16", args.fp16_tolerance)):
            window = sessions[f"{name}_window{sfx}.onnx"]
            encoder, head = sessions[f"{name}_encoder{sfx}.onnx"], sessions[f"{name}_head{sfx}.onnx"]
            window_action = run_all(window, [{"frames": frames[i:i + 1].numpy(), "goals": goals[i:i + 1].numpy()}
                                             for i in range(n)])
            parity[f"window_{precision}"] = check_parity(f"{name} window {precision}", window_action, torch_action, bound)
            streamed = []  # the streaming form: T encoder passes, then the head on the cached embeddings
            for i in range(n):
                cached = np.stack([encoder.run(None, {"frame": frames[i, k:k + 1].numpy()})[0][0] for k in range(t)])[None]
                streamed.append(head.run(["action"], {"frame_embeddings": cached, "goals": goals[i:i + 1].numpy()})[0])
            streamed = np.concatenate(streamed)
            parity[f"streaming_{precision}"] = check_parity(f"{name} streaming {precision}", streamed, torch_action, bound)
            parity[f"streaming_vs_window_{precision}"] = float(np.abs(streamed - window_action).max())
            step, stepped = sessions[f"{name}_step{sfx}.onnx"], []  # the robot's loop: one step run per frame
            for i in range(n):
                cached = np.zeros((1, t - 1, embeddings.shape[2]), np.float32)  # only the embeddings matter until T
                for k in range(t):
                    action, embedding = step.run(["action", "embedding"], {
                        "frame": frames[i, k:k + 1].numpy(), "cached_embeddings": cached, "goals": goals[i:i + 1].numpy()})
                    cached = np.concatenate([cached, embedding[:, None]], 1)[:, 1:]
                stepped.append(action)
            stepped = np.concatenate(stepped)
            parity[f"step_{precision}"] = check_parity(f"{name} step {precision}", stepped, torch_action, bound)
            parity[f"step_vs_window_{precision}"] = float(np.abs(stepped - window_action).max())

    # Latency, batch 1: the window model, one streaming control step, and the encoder alone.
    f_window = {"frames": frames[:1].numpy(), "goals": goals[:1].numpy()}
    f_frame = {"frame": frames[:1, -1].numpy()}
    f_step = {"frame": frames[:1, -1].numpy(), "cached_embeddings": embeddings[:1, :-1].numpy(), "goals": goals[:1].numpy()}
    torch.set_num_threads(args.threads)
    with torch.no_grad():
        torch_forms = {"window": lambda: model(*window_in),
                       "streaming step": lambda: model.head(torch.cat([embeddings[:1, 1:], model.encode_frames(frame_in[0])[:, None]], 1), goals[:1]),
                       "encoder": lambda: model.encode_frames(frame_in[0])}
        for form, fn in torch_forms.items():
            latency_rows.append({"policy": name, "form": form, "backend": "torch eager", "precision": "fp32",
                                 **timing(fn, args.latency_runs, args.warmup_runs)})
    for provider in ["CPUExecutionProvider"] + gpu_providers():
        for precision, sfx in (("fp32", ""), ("fp16", "_fp16")):
            options = None
            if provider == "TensorrtExecutionProvider":  # TensorRT builds its engine, in FP16 for the FP16 file
                options = [(provider, {"trt_fp16_enable": precision == "fp16"})]
            mk = lambda f, n: ort_session(out_dir / f"{name}_{f}{sfx}.onnx", n, options or [provider])  # noqa: E731
            # The streaming step is the one-session step file: two sessions one after the other (encoder, then
            # head) left one's spinning pool threads competing with the other's, a longer tail
            # (benchmarks/bench_export.py measures each arrangement).
            window, encoder, step = mk("window", args.threads), mk("encoder", args.threads), mk("step", args.threads)
            forms_ort = {"window": lambda: window.run(None, f_window), "streaming step": lambda: step.run(None, f_step),
                         "encoder": lambda: encoder.run(None, f_frame)}
            for form, fn in forms_ort.items():
                latency_rows.append({"policy": name, "form": form, "backend": f"onnxruntime {provider}",
                                     "precision": precision, "threads": args.threads,
                                     **timing(fn, args.latency_runs, args.warmup_runs)})
            if args.paced_period_ms > 0:
                # Back to back, a pool thread is always spinning when the next call comes; at a control period
                # the step pays cold caches and wake-ups, least on the caller's thread with bound buffers
                # (benchmarks/bench_export.py): what a robot pays per step.
                bound = BoundRun(mk("step", 1), f_step)
                latency_rows.append({"policy": name, "form": f"streaming step, paced {args.paced_period_ms:g} ms, "
                                     "1 thread, bound", "backend": f"onnxruntime {provider}", "precision": precision,
                                     "threads": 1, "period_ms": args.paced_period_ms,
                                     **timing(lambda: bound.run(f_step), args.paced_runs, 5,
                                              period_s=args.paced_period_ms / 1000)})
    for form in ("window", "encoder"):
        trt_rows(latency_rows, name, form, out_dir / f"{name}_{form}_fp16.onnx", args.latency_runs)
    atomic_write_json(out_dir / f"{name}_policy.json", policy_description(name, model, ckpt, test, embeddings.shape[-1]))
    return {"checkpoint": str(path), "model_args": ckpt["model_args"], "parity": parity,
            "files": sorted(p.name for p in tmp) + [f"{name}_policy.json"]}


def policy_description(name: str, model, ckpt: dict, test: EpisodeDataset, embedding_dim: int) -> dict:
    """<name>_policy.json: what a robot-side runner needs besides the ONNX files, with no torch and no code
    of this project (deploy/policy_node.py reads it): the inputs' sizes and preprocessing, the window, the
    action's scale in SI units, the control rate, the files."""
    camera = test.meta["camera"]
    return {"name": name, "modality": model.modality, "view": model.view, "window": model.window,
            "embedding_dim": int(embedding_dim),
            "image": {"width": int(test.meta["image_width"]), "height": int(test.meta["image_height"]),
                      "channels": "RGB", "scale": 1 / 255.0, "mean": IMAGENET_MEAN.tolist(), "std": IMAGENET_STD.tolist()},
            "max_depth_m": camera["max_depth_m"], "goal": {"frame": "robot (x forward, y left), metres",
                                                          "scale_m": GOAL_SCALE},
            "action": {"order": ["vx", "vy", "omega"], "range": [-1.0, 1.0], "linear_m_s": MAX_LINEAR_SPEED,
                       "angular_rad_s": MAX_ANGULAR_SPEED},
            "control_hz": CONTROL_HZ,
            "files": {"step": f"{name}_step.onnx", "step_fp16": f"{name}_step_fp16.onnx"},
            "step_io": {"inputs": ["frame (1, C, H, V*W)", "cached_embeddings (1, T-1, V*D)", "goals (1, T, 2)"],
                        "outputs": ["action (1, 3)", "z (1, z)", "embedding (1, V*D)"]},
            "trained_on": ckpt["dataset"], "provenance": provenance()}


def trt_rows(latency_rows: list, policy: str, form: str, fp16_file: Path, runs: int) -> None:
    """A latency row for the FP16 file's TensorRT engine built by trtexec, where trtexec is installed."""
    stats = trtexec_fp16(fp16_file, runs)
    if stats is not None:
        latency_rows.append({"policy": policy, "form": form, "backend": "TensorRT (trtexec)", "precision": "fp16",
                             **stats})


def export_teacher(path: Path, args: Args, test: EpisodeDataset, out_dir: Path, max_depth: float, latency_rows: list) -> dict:
    with user_errors():  # missing, truncated, or the old goal input: one line naming the file
        check_matches_data(path, load_checkpoint(path, "teacher", "train_teacher.py")["dataset"], test)
        teacher = load_teacher(path)
    picks = np.linspace(0, len(test) - 1, args.parity_samples).round().astype(int)
    depth = preprocess_omni_depth(np.stack([test.omni_depth(int(i)) for i in picks]), max_depth)  # (N, 1, H, 4W)
    goal = teacher_goals(test.goal_local, test.tuple_episode_start, picks, teacher.goal_history)  # (N, K, 2)
    with torch.no_grad():
        torch_action = teacher(depth, goal)[0].numpy()
    parity = {}
    with staged({}) as tmp:
        for precision, bound in (("fp32", args.fp32_tolerance), ("fp16", args.fp16_tolerance)):
            final = out_dir / f"teacher{'' if precision == 'fp32' else '_fp16'}.onnx"
            tmp[final] = export(teacher if precision == "fp32" else HalfPrecision(teacher), (depth[:1], goal[:1]),
                                ["omni_depth", "goals"], ["action", "z"], final, args.opset)
            session = ort_session(tmp[final], args.threads)
            onnx_action = run_all(session, [{"omni_depth": depth[i:i + 1].numpy(), "goals": goal[i:i + 1].numpy()}
                                            for i in range(len(picks))])
            parity[precision] = check_parity(f"teacher {precision}", onnx_action, torch_action, bound)
    feeds = {"omni_depth": depth[:1].numpy(), "goals": goal[:1].numpy()}
    with torch.no_grad():
        latency_rows.append({"policy": "teacher", "form": "window", "backend": "torch eager", "precision": "fp32",
                             **timing(lambda: teacher(depth[:1], goal[:1]), args.latency_runs, args.warmup_runs)})
    for provider in ["CPUExecutionProvider"] + gpu_providers():
        for precision, sfx in (("fp32", ""), ("fp16", "_fp16")):
            session = ort_session(out_dir / f"teacher{sfx}.onnx", args.threads, [provider])
            latency_rows.append({"policy": "teacher", "form": "window", "backend": f"onnxruntime {provider}",
                                 "precision": precision, **timing(lambda: session.run(None, feeds), args.latency_runs,
                                                                  args.warmup_runs)})
    trt_rows(latency_rows, "teacher", "window", out_dir / "teacher_fp16.onnx", args.latency_runs)
    return {"checkpoint": str(path), "parity": parity, "files": sorted(p.name for p in tmp)}


def tensorrt_note() -> str:
    """One line: which TensorRT paths built and timed engines here (trtexec, onnxruntime's provider), or none."""
    trtexec = shutil.which("trtexec")
    by_trtexec = f"FP16 engines built and timed by trtexec ({trtexec})" if trtexec else ""
    if importlib.util.find_spec("tensorrt") is None or not torch.cuda.is_available():
        return (f"TensorRT: {by_trtexec}; no execution provider (no tensorrt package or no CUDA GPU)." if trtexec else
                "TensorRT: not available here (no trtexec on PATH, no tensorrt package or no CUDA GPU): no engine built, "
                "CPU timings only.")
    if "TensorrtExecutionProvider" not in gpu_providers():
        return (f"TensorRT: {by_trtexec or 'no trtexec on PATH'}; the tensorrt package and a GPU are present, but "
                "onnxruntime has no TensorRT execution provider (install onnxruntime-gpu).")
    return (f"TensorRT: {by_trtexec or 'no trtexec on PATH'}; FP16 engines built and timed through onnxruntime's "
            "TensorRT execution provider.")


def write_report(results: dict, path: Path) -> str:
    lines = ["# ONNX export", "", f"Command: `{results['command']}`; {results['threads']} threads on {results['cpu']}; "
             f"onnxruntime {results['onnxruntime']}; opset {results['opset']}.", "", results["tensorrt"], "",
             "## Parity against torch on real test-split samples (max |action difference|, normalized actions)", "",
             "| policy | check | max abs diff | bound | worst sample |", "|-|-|-|-|-|"]
    for name, r in results["policies"].items():
        for check, p in r["parity"].items():
            if isinstance(p, dict):
                lines.append(f"| {name} | {check} | {p['max_abs_diff']:.2e} | {p['bound']:g} | {p['worst_sample']} |")
            else:
                lines.append(f"| {name} | {check} (ONNX streaming vs ONNX window) | {p:.2e} | - | - |")
    lines += ["", f"## Latency, batch 1, {results['latency_runs']} runs after {results['warmup_runs']} warm-up: "
              "mean (p99) and p50, ms", "",
              "| policy | form | backend | precision | mean (p99) | p50 |", "|-|-|-|-|-|-|"]
    for r in results["latency"]:
        lines.append(f"| {r['policy']} | {r['form']} | {r['backend']} | {r['precision']} | "
                     f"{r['mean_ms']:.2f} ({r['p99_ms']:.2f}) | {r['p50_ms']:.2f} |")
    lines += ["", "The paper's encoder times (Jetson, TensorRT FP16) are 16.85 (26.61) ms for Ours-Rnet18 and "
              "16.51 (26.64) ms for the RGB ResNet-18; 'streaming step' is one control step timed back to back, "
              "'streaming step, paced' the same called once per control period on the caller's thread with bound "
              "buffers, as a robot's loop calls it (each call after an idle gap): what a robot pays per step here."]
    text = "\n".join(lines) + "\n"
    atomic_write_bytes(path, text.encode())
    return text


if __name__ == "__main__":
    import sys

    import onnx
    import onnxruntime as ort
    args = parse_args(Args, PRESETS, description=__doc__.split("\n")[0])
    if not MIN_OPSET <= args.opset <= onnx.defs.onnx_opset_version():
        user_error(f"--opset {args.opset} is unsupported: this export needs {MIN_OPSET} <= opset <= "
                         f"{onnx.defs.onnx_opset_version()} (the newest this onnx {onnx.__version__} knows)")
    check_at_least((("--latency-runs", args.latency_runs, 1), ("--warmup-runs", args.warmup_runs, 0),
                    ("--paced-period-ms", args.paced_period_ms, 0), ("--paced-runs", args.paced_runs, 1)))
    run_dir = Path(args.run_dir)
    check_run_dir(run_dir)
    with user_errors():  # a missing or damaged dataset: one line naming the file
        test = EpisodeDataset(run_dir / "data" / "test")
    out_dir = run_dir / "export"
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(args.threads)
    max_depth = test.meta["camera"]["max_depth_m"]
    names = list(args.policies)
    if args.all:
        names = [p.stem for p in sorted(run_dir.glob("*.pt")) if p.stem not in ("expert", "teacher", "expert_training")
                 and not p.stem.endswith("_last")] + ["teacher"]
    print(args_summary(args, PRESETS, "export_onnx", "export/latency.json, key 'config'"))
    latency_rows, exported = [], {}
    for name in names:
        path = run_dir / f"{name}.pt"
        if not path.is_file():
            user_error(f"{path} does not exist (train it with train_student.py, or pick --policies "
                             f"from {sorted(p.stem for p in run_dir.glob('*.pt') if not p.stem.endswith('_last'))})")
        print(f"[export] {name}")
        exported[name] = (export_teacher(path, args, test, out_dir, max_depth, latency_rows) if name == "teacher" else
                          export_student(name, path, args, test, out_dir, max_depth, latency_rows))
    cpu = platform.processor() or platform.machine()
    if Path("/proc/cpuinfo").is_file():
        models = [line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("model name")]
        cpu = models[0] if models else cpu
    results = {"command": "python " + " ".join(sys.argv), "config": dataclasses.asdict(args), "threads": args.threads,
               "cpu": cpu, "onnxruntime": ort.__version__, "onnx": onnx.__version__, "torch": torch.__version__,
               "opset": args.opset, "providers": ["CPUExecutionProvider"] + gpu_providers(), "tensorrt": tensorrt_note(),
               "latency_runs": args.latency_runs, "warmup_runs": args.warmup_runs, "policies": exported,
               "latency": latency_rows, "provenance": provenance()}
    atomic_write_json(out_dir / "latency.json", results)
    report = write_report(results, out_dir / "REPORT.md")
    print(report)
    print(f"[export] {out_dir / 'REPORT.md'}")
