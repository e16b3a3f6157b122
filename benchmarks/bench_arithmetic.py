"""Benchmark how close the networks' own arithmetic runs to this machine's matrix-multiply rate: the floor under
issue 46's teacher and evaluation targets.

    python benchmarks/bench_arithmetic.py [--rounds 5]

Prints one JSON line. Two workloads of the cpu preset's shapes, with random weights and inputs (speed does not
depend on them): the teacher's training step as train_teacher.py runs it (channels_last, batch 64 of omni depth
1 x 32 x 256, 5 goals, z1 = 256: forward, MSE loss, backward, Adam; 2 torch threads, the stage's), and the
evaluation's batched student forward as WindowBatch makes it each control step (the small CNN on 16 newest RGB
frames 3 x 32 x 64, then the goal MLP, the LSTM and the action MLP over 16 windows of T = 5; 1 thread, an
evaluation worker's). Each workload's floating-point operations are counted by torch's FlopCounterMode (its
convolutions and matrix multiplies, forward and backward), plus the LSTM's gate matmuls by their formula, which the
counter misses on the CPU; element-wise work is not counted. Its GFLOP/s is set against the bare baseline: a square
float32 matrix multiply (1024 x 1024) at the same thread count, timed alternately with it in the same run. Medians
over rounds.
"""
import json
import os
import sys
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from bench_channels_last import networks, prepared, step  # noqa: E402  (this script's folder is on the path)
from collect_expert import Args as CollectArgs  # noqa: E402
from common.cli import OneLineParser, positive  # noqa: E402
from common.student import StudentPolicy  # noqa: E402
from train_teacher import Args as TeacherArgs, PRESETS as TEACHER_PRESETS  # noqa: E402


def flops_of(fn, model: torch.nn.Module) -> int:
    """fn's FLOPs: FlopCounterMode's, plus model's LSTMs' gate matmuls, which it does not count on the CPU (aten.lstm
    is one fused op there): 2 x 4H x (I + H) a time step and sequence, each layer (forward passes only)."""
    lstm = [0]

    def count(module, inputs, _):
        batch, steps = inputs[0].shape[:2] if module.batch_first else inputs[0].shape[1::-1]
        sizes = [module.input_size] + [module.hidden_size * (2 if module.bidirectional else 1)] * (module.num_layers - 1)
        directions = 2 if module.bidirectional else 1
        lstm[0] += sum(2 * 4 * module.hidden_size * (i + module.hidden_size) for i in sizes) * directions * batch * steps

    hooks = [m.register_forward_hook(count) for m in model.modules() if isinstance(m, torch.nn.LSTM)]
    with FlopCounterMode(display=False) as counter:
        fn()
    for h in hooks:
        h.remove()
    return counter.get_total_flops() + lstm[0]


def seconds_per_call(fn, calls: int) -> float:
    t0 = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - t0) / calls


def main():
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--rounds", type=positive(int), default=5, help="interleaved timing rounds (median reported)")
    parser.add_argument("--calls", type=positive(int), default=10, help="calls of each workload per round")
    parser.add_argument("--episodes", type=positive(int), default=16, help="the evaluation's episodes a batch")
    args = parser.parse_args()
    camera, teacher_args = CollectArgs(), TeacherArgs(**TEACHER_PRESETS["cpu"])
    h, w = camera.image_height, camera.image_width
    torch.manual_seed(0)

    make_teacher, batch = networks(w, h)["teacher"]  # bench_channels_last.py's teacher and batch, its layout now
    teacher, optimizer, inputs = prepared(make_teacher, batch, channels_last=True)
    b = len(batch[0])

    def teacher_step():  # train_teacher.py's step (fp32)
        step(teacher, optimizer, inputs)

    student = StudentPolicy("rgb", "single", "small_cnn", z_dim=256).eval()  # the cpu preset's key pair's shape
    n = args.episodes
    frames, window_goals = torch.randn(n, 3, h, w), torch.randn(n, student.window, 2)
    with torch.no_grad():
        windows = torch.randn(n, student.window, student.encode_frames(frames).shape[1])  # (N, T, V*D)

    @torch.no_grad()
    def student_forward():  # WindowBatch.act's two passes: the newest frames' embeddings, the head over the windows
        student.encode_frames(frames)
        student.head(windows, window_goals)

    square = torch.randn(1024, 1024)
    matmul_flops = 2 * 1024 ** 3
    workloads = {"teacher_training_step": (teacher_step, teacher, teacher_args.torch_threads),
                 "student_batched_forward": (student_forward, student, 1)}
    out = {"benchmark": "arithmetic", "view_size": f"{w}x{h}", "teacher_batch": b, "student_episodes": n,
           "rounds": args.rounds}
    for name, (fn, model, threads) in workloads.items():
        torch.set_num_threads(threads)
        flops = flops_of(fn, model)
        fn(), square @ square  # warm-up
        rates, peaks = [], []
        for _ in range(args.rounds):
            rates.append(flops / seconds_per_call(fn, args.calls))
            peaks.append(matmul_flops / seconds_per_call(lambda: square @ square, args.calls))
        rate, peak = float(np.median(rates)), float(np.median(peaks))
        out[name] = {"torch_threads": threads, "gflop_per_call": round(flops / 1e9, 3),
                     "ms_per_call": round(1000 * flops / rate, 2), "gflop_per_s": round(rate / 1e9, 1),
                     "matmul_1024_gflop_per_s": round(peak / 1e9, 1), "fraction_of_matmul_rate": round(rate / peak, 3)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
