"""Latency, measured as the paper reports it (mean and p99, batch 1), for export_onnx.py and its benchmark
(benchmarks/bench_export.py): a callable timed with the garbage collector off (back to back, or paced as a control
loop), an FP16 TensorRT engine built and timed by trtexec where it is installed, and which GPU execution providers
onnxruntime has.
"""
from __future__ import annotations

import gc
import importlib.util
import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import torch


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
