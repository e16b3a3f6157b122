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
        export/<name>_step[_fp16].onnx     a student with --memory episode: its step with the LSTM state in and out,
                                           frame, goal (1, 2), h, c (1, 1, z) -> action, z, h_next, c_next (zeros at
                                           an episode's start); with its encoder, and no window or head file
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
import logging
import os
import platform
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
from common.latency import gpu_providers, tensorrt_note, timing, trtexec_fp16
from common.onnx_policy import BoundRun, ort_session
from common.student import dataset_windows, load_student, student_inputs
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


class StatefulStep(nn.Module):
    """A student with --memory episode, one control step as one graph: the newest frame, its goal and the LSTM
    state before it (zeros at an episode's start) -> action, z and the state after it, which the caller keeps."""

    def __init__(self, student):
        super().__init__()
        self.student = student

    def forward(self, frame, goal, h, c):  # (1, C, H, V*W), (1, 2), (1, 1, z), (1, 1, z)
        action, z, (h, c) = self.student.sequence(self.student.encode_frames(frame)[:, None], goal[:, None], (h, c))
        return action[:, 0], z[:, 0], h, c  # (1, 3), (1, z), (1, 1, z), (1, 1, z)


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


def student_samples(data: EpisodeDataset, model, count: int, max_depth: float):
    """`count` real windows spread over a split: frames (N, T, C, H, V*W), goals (N, T, 2)."""
    picks = np.linspace(0, len(data) - 1, count).round().astype(int)
    return dataset_windows(data, picks, model.modality, model.view, model.window, max_depth)


def provider_options(provider: str, precision: str) -> list:
    """onnxruntime's providers for one timed session: TensorRT builds its engine, in FP16 for the FP16 file."""
    if provider == "TensorrtExecutionProvider":
        return [(provider, {"trt_fp16_enable": precision == "fp16"})]
    return [provider]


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
    check_matches_data(path, ckpt["dataset"], test)
    if model.memory == "episode":
        return export_stateful(name, path, model, ckpt, args, test, out_dir, max_depth, latency_rows)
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
            options = provider_options(provider, precision)
            mk = lambda f, n: ort_session(out_dir / f"{name}_{f}{sfx}.onnx", n, options)  # noqa: E731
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


def export_stateful(name: str, path: Path, model, ckpt: dict, args: Args, test: EpisodeDataset, out_dir: Path,
                    max_depth: float, latency_rows: list) -> dict:
    """A student with --memory episode: its step (StatefulStep, state in and out) and its encoder, FP32 and FP16. Parity:
    the step file run frame by frame over the first 24 frames of up to 4 test episodes, from zeros, every step's
    action against the torch forward over each whole sequence at once."""
    spans = np.stack([test.starts, np.append(test.starts[1:], len(test))], 1)[:4]
    sequences = [student_inputs(model, test, int(min(start + 23, end - 1)), max_depth) for start, end in spans]
    with torch.no_grad():
        torch_action = torch.cat([model(frames, goals)[0][0] for frames, goals in sequences]).numpy()  # (sum P, 3)
    zeros = torch.zeros(1, 1, model.lstm.hidden_size)
    frames, goals = sequences[0]
    # h and c as two tensors: given one tensor twice, the exporter feeds the LSTM's initial c from the input h
    step_in, frame_in = (frames[:, 0], goals[:, 0], zeros.clone(), zeros.clone()), (frames[:, 0],)
    forms = {"step": (StatefulStep(model), step_in, ["frame", "goal", "h", "c"], ["action", "z", "h_next", "c_next"]),
             "encoder": (FrameEncoder(model), frame_in, ["frame"], ["embedding"])}
    parity = {}
    with staged({}) as tmp:
        for form, (module, inputs, names, outputs) in forms.items():
            for precision in ("fp32", "fp16"):
                final = out_dir / f"{name}_{form}{'' if precision == 'fp32' else '_fp16'}.onnx"
                tmp[final] = export(module if precision == "fp32" else HalfPrecision(module), inputs, names, outputs,
                                    final, args.opset)
        for precision, sfx, bound in (("fp32", "", args.fp32_tolerance), ("fp16", "_fp16", args.fp16_tolerance)):
            step, stepped = ort_session(tmp[out_dir / f"{name}_step{sfx}.onnx"], args.threads), []
            for frames, goals in sequences:  # the robot's loop: one run per frame, the state carried
                h = c = zeros.numpy()
                for k in range(frames.shape[1]):
                    action, _, h, c = step.run(None, {"frame": frames[:, k].numpy(), "goal": goals[:, k].numpy(),
                                                      "h": h, "c": c})
                    stepped.append(action)
            parity[f"step_{precision}"] = check_parity(f"{name} step {precision}", np.concatenate(stepped), torch_action,
                                                       bound)
    f_step = {"frame": frames[:, 0].numpy(), "goal": goals[:, 0].numpy(), "h": zeros.numpy(), "c": zeros.numpy()}
    torch.set_num_threads(args.threads)
    with torch.no_grad():
        for form, fn in (("streaming step", lambda: forms["step"][0](*step_in)), ("encoder", lambda: model.encode_frames(frame_in[0]))):
            latency_rows.append({"policy": name, "form": form, "backend": "torch eager", "precision": "fp32",
                                 **timing(fn, args.latency_runs, args.warmup_runs)})
    for provider in ["CPUExecutionProvider"] + gpu_providers():
        for precision, sfx in (("fp32", ""), ("fp16", "_fp16")):
            options = provider_options(provider, precision)
            step = ort_session(out_dir / f"{name}_step{sfx}.onnx", args.threads, options)
            encoder = ort_session(out_dir / f"{name}_encoder{sfx}.onnx", args.threads, options)
            for form, fn in (("streaming step", lambda: step.run(None, f_step)),
                             ("encoder", lambda: encoder.run(None, {"frame": f_step["frame"]}))):
                latency_rows.append({"policy": name, "form": form, "backend": f"onnxruntime {provider}",
                                     "precision": precision, "threads": args.threads,
                                     **timing(fn, args.latency_runs, args.warmup_runs)})
    trt_rows(latency_rows, name, "encoder", out_dir / f"{name}_encoder_fp16.onnx", args.latency_runs)
    atomic_write_json(out_dir / f"{name}_policy.json",
                      policy_description(name, model, ckpt, test, model.encoder.out_dim * model.views))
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
            "memory": model.memory, "state_dim": model.lstm.hidden_size,
            "step_io": {"inputs": ["frame (1, C, H, V*W)", "cached_embeddings (1, T-1, V*D)", "goals (1, T, 2)"],
                        "outputs": ["action (1, 3)", "z (1, z)", "embedding (1, V*D)"]} if model.memory == "window" else
                       {"inputs": ["frame (1, C, H, V*W)", "goal (1, 2)", "h (1, 1, z)", "c (1, 1, z)"],
                        "outputs": ["action (1, 3)", "z (1, z)", "h_next (1, 1, z)", "c_next (1, 1, z)"]},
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
