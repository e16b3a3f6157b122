"""Benchmark the exported student's streaming control step through ONNX Runtime, by how its two
sessions use threads, against the window model (the bare baseline) in the same run.

    python benchmarks/bench_export.py [--runs 2000] [--rounds 3] [--threads 2] [--paced-runs 1000] [--period-ms 10]
    python benchmarks/bench_export.py --runs 2000 --rounds 3 --paced-runs 500 --period-ms 100   # the robot's period

The streaming step is two session runs: the frame encoder on the newest frame, then the LSTM head
on the cached embeddings. Each ONNX Runtime session owns an intra-op thread pool whose threads
spin for a while after a run; with two sessions on two cores the encoder's spinning threads and
the head's compete with the caller's thread, and the OS preempts one of them now and then: the
tail. Variants (each a pair of session configurations, timed interleaved in rounds):
  spinning      every session --threads intra-op threads, spinning on (ONNX Runtime's default)
  no-spin       the same threads, spinning off (session.intra_op.allow_spinning = 0)
  head-1        the encoder as `spinning`, the head on the caller's thread alone (1 thread)
  head-1 no-spin  the encoder as `no-spin`, the head on the caller's thread alone
  single        both sessions on the caller's thread (1 intra-op thread, no pool)
  head-1 gc-on  `head-1` with Python's garbage collector left on while timing (timing() turns it off, as
                timeit does: a collection inside a timed run is the benchmark's own allocation, not the model's)
  fused         one session for the whole step: a graph of encoder + head (export_onnx.StreamingStep, the
                export's step file: the newest frame, the T - 1 cached embeddings and the goals -> action,
                z and the new embedding), --threads threads
  fused-1       the same graph on the caller's thread alone
  fused iobind  `fused-1` with its inputs and outputs bound once (common.onnx_policy.BoundRun, IOBinding: no
                allocation per run; each run copies the feeds in and the outputs out, as a robot's loop must)
  fused pinned  `fused` with each thread on a core of its own: the caller's thread on the first CPU this
                process may use (os.sched_setaffinity, while it is timed), the pool's thread on the second
                (ONNX Runtime's session.intra_op_thread_affinities), so the scheduler never moves either
  fused no-spin `fused` with its pool thread sleeping as soon as a run ends
  ... paced     the same, called as a control loop calls it: each call followed by a sleep to the end of a
                --period-ms period (back to back, a pool thread is always spinning when the next call comes; at a
                control rate it has gone to sleep, and the step may pay its wake-up): fused, fused-1, fused iobind,
                fused no-spin, the window model and the fixed python work, --paced-runs calls each
The window model runs with the `spinning` configuration, as export_onnx.py timed it before. The
bare baseline of the machine's own jitter: `fixed python work`, a pure-Python loop of fixed work
(no threads, no ONNX) sized to the streaming step's mean: its p99 / mean is what this machine does
to any half-millisecond of work; `fixed python work @ fused` the same sized to the fused step's mean.

Prints one JSON line: per variant mean, p50, p99 (ms, medians over rounds) and p99 / mean; the
window model's the same. A student at the cpu preset's shapes (small CNN, z = 256, T = 5, 64 x 32),
random weights, exported by export_onnx.export into a temporary directory.
"""
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from collect_expert import Args as CollectArgs  # noqa: E402
from common.cli import OneLineParser, positive  # noqa: E402
from common.onnx_policy import BoundRun, ort_session  # noqa: E402
from common.student import StudentPolicy  # noqa: E402
from common.latency import timing  # noqa: E402
from export_onnx import FrameEncoder, StreamingStep, WindowHead, export  # noqa: E402
from train_student import PRESETS as STUDENT_PRESETS, Args as StudentArgs  # noqa: E402


def fixed_work(n: int) -> int:
    """The bare baseline: a fixed amount of pure-Python arithmetic (one thread, no allocation to speak of)."""
    total = 0
    for i in range(n):
        total += i * i
    return total


def streaming_variants(n: int) -> dict:
    """{variant: (encoder session kwargs, head session kwargs)} for ort_session, n = --threads."""
    pooled, quiet = {"threads": n}, {"threads": n, "spinning": False}
    return {"spinning": (pooled, pooled), "no-spin": (quiet, quiet), "head-1": (pooled, {"threads": 1}),
            "head-1 no-spin": (quiet, {"threads": 1}), "single": ({"threads": 1}, {"threads": 1})}


def main():
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--runs", type=positive(int), default=2000, help="timed calls per variant and round")
    parser.add_argument("--rounds", type=positive(int), default=3, help="interleaved timing rounds (medians reported)")
    parser.add_argument("--threads", type=positive(int), default=2, help="intra-op threads of a pooled session")
    parser.add_argument("--paced-runs", type=positive(int), default=1000, help="timed calls per paced variant and round")
    parser.add_argument("--period-ms", type=positive(float), default=10.0,
                        help="a paced variant's control period (each call, then a sleep to its end)")
    args = parser.parse_args()
    cpu = {**{f: getattr(StudentArgs, f) for f in ("encoder", "goal_dim", "hidden", "window")},
           **{k: v for k, v in STUDENT_PRESETS["cpu"].items() if k == "z_dim"}}
    torch.manual_seed(0)
    model = StudentPolicy("rgb", "single", cpu["encoder"], cpu["z_dim"], cpu["goal_dim"], cpu["hidden"],
                          cpu["window"]).eval()
    h, w, t = CollectArgs.image_height, CollectArgs.image_width, cpu["window"]
    frames, goals = torch.rand(1, t, 3, h, w), torch.randn(1, t, 2)  # (1, T, C, H, W), (1, T, 2)
    with torch.no_grad():
        embeddings = model.encode_frames(frames[0])[None]  # (1, T, D)
    with tempfile.TemporaryDirectory() as tmp:
        paths = {}
        for form, module, inputs, names, outputs in (
                ("window", model, (frames, goals), ["frames", "goals"], ["action", "z"]),
                ("encoder", FrameEncoder(model), (frames[:, 0],), ["frame"], ["embedding"]),
                ("head", WindowHead(model), (embeddings, goals), ["frame_embeddings", "goals"], ["action", "z"]),
                ("fused", StreamingStep(model), (frames[:, -1], embeddings[:, :-1], goals),
                 ["frame", "cached_embeddings", "goals"], ["action", "z", "embedding"])):
            final = Path(tmp) / f"{form}.onnx"
            os.replace(export(module, inputs, names, outputs, final, 18), final)
            paths[form] = final
        f_window = {"frames": frames.numpy(), "goals": goals.numpy()}
        f_frame, f_head = {"frame": frames[:, -1].numpy()}, {"frame_embeddings": embeddings.numpy(), "goals": goals.numpy()}
        calls = {}
        variants = streaming_variants(args.threads)
        for variant, (encoder_kwargs, head_kwargs) in variants.items():
            encoder = ort_session(paths["encoder"], **encoder_kwargs)
            head = ort_session(paths["head"], **head_kwargs)
            calls[variant] = (lambda e=encoder, hd=head: (e.run(None, f_frame), hd.run(None, f_head)))
        gc_on = {"head-1 gc-on"}
        calls["head-1 gc-on"] = calls["head-1"]
        f_fused = {"frame": frames[:, -1].numpy(), "cached_embeddings": embeddings[:, :-1].numpy(), "goals": goals.numpy()}
        fused, fused_1 = ort_session(paths["fused"], args.threads), ort_session(paths["fused"], 1)
        np.testing.assert_allclose(fused.run(["action"], f_fused)[0], calls["head-1"]()[1][0], atol=1e-5)  # one step, two forms
        calls["fused"] = lambda: fused.run(None, f_fused)
        calls["fused-1"] = lambda: fused_1.run(None, f_fused)
        bound = BoundRun(ort_session(paths["fused"], 1), f_fused)
        calls["fused iobind"] = lambda: bound.run(f_fused)
        fused_quiet = ort_session(paths["fused"], args.threads, spinning=False)
        calls["fused no-spin"] = lambda: fused_quiet.run(None, f_fused)
        allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []  # Linux only
        pinned = {}  # variant -> the CPU the caller's thread is pinned to while it is timed
        if args.threads == 2 and len(allowed) >= 2:
            fused_pinned = ort_session(paths["fused"], 2, pool_cpus=str(allowed[1] + 1))  # 1-based
            calls["fused pinned"], pinned["fused pinned"] = (lambda: fused_pinned.run(None, f_fused)), allowed[0]
        window = ort_session(paths["window"], **variants["spinning"][0])
        calls["window model"] = lambda: window.run(None, f_window)
        per_unit = timing(lambda: fixed_work(10_000), 200, warmup=20)["mean_ms"] / 10_000
        for baseline, sized_to in (("fixed python work", "head-1"), ("fixed python work @ fused", "fused")):
            work = max(int(timing(calls[sized_to], args.runs, warmup=200)["mean_ms"] / per_unit), 1)
            calls[baseline] = lambda n=work: fixed_work(n)
        paced = [f"{name} paced" for name in ("fused", "fused-1", "fused iobind", "fused no-spin", "window model",
                                              "fixed python work")]
        calls.update({name: calls[name.removesuffix(" paced")] for name in paced})
        rounds = {name: [] for name in calls}
        for _ in range(args.rounds):  # interleaved, so that a noisy moment touches every variant
            for name, fn in calls.items():
                if name in pinned:
                    os.sched_setaffinity(0, {pinned[name]})  # this thread only (Linux: 0 = the caller)
                try:
                    if name in paced:
                        rounds[name].append(timing(fn, args.paced_runs, warmup=20, period_s=args.period_ms / 1000))
                    else:
                        rounds[name].append(timing(fn, args.runs, warmup=200, gc_off=name not in gc_on))
                finally:
                    if name in pinned:
                        os.sched_setaffinity(0, allowed)
    result = {}
    for name, rs in rounds.items():
        med = {k: float(np.median([r[k] for r in rs])) for k in ("mean_ms", "p50_ms", "p99_ms")}
        result[name] = {**{k: round(v, 4) for k, v in med.items()}, "p99_over_mean": round(med["p99_ms"] / med["mean_ms"], 2)}
    window_mean = result["window model"]["mean_ms"]
    for name in result:
        if not name.startswith(("window model", "fixed python work")):
            result[name]["below_window_mean"] = result[name]["p99_ms"] < window_mean
    print(json.dumps({"benchmark": "export_streaming_step", "threads": args.threads, "runs": args.runs,
                      "pinned_cpus": {name: [cpu, allowed[1]] for name, cpu in pinned.items()},
                      "rounds": args.rounds, "paced_runs": args.paced_runs, "period_ms": args.period_ms,
                      "cpu_count": os.cpu_count(), "variants": result}))


if __name__ == "__main__":
    main()
