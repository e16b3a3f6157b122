"""Benchmark the training step in the two memory layouts: NCHW (PyTorch's default: the cpu preset before
issue 46) against channels_last (NHWC, `--channels-last`: the cpu preset now), for the teacher and for the
RGB front student, with the same weights and batches, timed alternately in one run.

    python benchmarks/bench_channels_last.py [--steps 8] [--rounds 5]

Prints one JSON line: per network, the step's median time in each layout, NCHW over channels_last (the
speed-up), and how far the two layouts' outputs and first-step gradients lie apart (the layout changes
the order of the convolutions' sums, so the trained weights are not bit-identical; the difference is
float rounding). The shapes are the cpu preset's (64x32 views, the teacher's batch of 64 with 4 quads
and 5 goals, the student's 32 windows of 5 frames, z = 256); the batches are random: the step's cost
does not depend on the values. Each layout converts the model and its input as train_teacher.py and
train_student.py do with --channels-last.
"""
import json
import os
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from collect_expert import Args as CollectArgs  # noqa: E402
from common.cli import OneLineParser, positive  # noqa: E402
from common.loader import to_device  # noqa: E402
from common.student import StudentPolicy  # noqa: E402
from common.teacher import TeacherPolicy  # noqa: E402
from train_student import Args as StudentArgs, PRESETS as STUDENT_PRESETS  # noqa: E402
from train_teacher import Args as TeacherArgs, PRESETS as TEACHER_PRESETS  # noqa: E402


def networks(width: int, height: int):
    """name -> (make(channels_last) -> model, the batch (inputs..., target)) at the cpu preset's shapes."""
    teacher = {**TeacherArgs().__dict__, **TEACHER_PRESETS["cpu"]}
    student = {**StudentArgs().__dict__, **STUDENT_PRESETS["cpu"]}
    g = torch.Generator().manual_seed(0)
    b, k = teacher["batch_size"], teacher["goal_history"]
    teacher_batch = (torch.rand(b, 1, height, 4 * width, generator=g), torch.randn(b, k, 2, generator=g),
                     torch.rand(b, 3, generator=g) * 2 - 1)
    b, t = student["batch_size"], student["window"]
    student_batch = (torch.rand(b, t, 3, height, width, generator=g), torch.randn(b, t, 2, generator=g),
                     torch.rand(b, 3, generator=g) * 2 - 1)

    def make_teacher():
        return TeacherPolicy(teacher["encoder"], z_dim=teacher["z_dim"], goal_dim=teacher["goal_dim"],
                             hidden=teacher["hidden"], goal_history=k)

    def make_student():
        return StudentPolicy("rgb", "single", student["encoder"], z_dim=student["z_dim"], goal_dim=student["goal_dim"],
                             hidden=student["hidden"], window=t)
    return {"teacher": (make_teacher, teacher_batch), "student_rgb_single": (make_student, student_batch)}


def prepared(make, batch, channels_last: bool):
    torch.manual_seed(0)
    model = make().train()
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    inputs = to_device(batch, torch.device("cpu"), channels_last)  # 4-D images only, as the stages' loaders do
    return model, torch.optim.Adam(model.parameters(), lr=1e-4), inputs


def step(model, optimizer, inputs) -> None:
    *x, target = inputs
    loss = F.mse_loss(model(*x)[0], target)
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()


def main():
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--steps", type=positive(int), default=8, help="training steps per timing round")
    parser.add_argument("--rounds", type=positive(int), default=5, help="interleaved timing rounds (median reported)")
    parser.add_argument("--threads", type=positive(int), default=2, help="torch threads (the stages use the cores)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    camera = CollectArgs()
    out = {"benchmark": "channels_last", "view_size": f"{camera.image_width}x{camera.image_height}",
           "torch_threads": args.threads, "steps": args.steps, "rounds": args.rounds}
    for name, (make, batch) in networks(camera.image_width, camera.image_height).items():
        # numerics: the same weights and batch in both layouts, forward and the first step's gradients
        runs = {}
        for channels_last in (False, True):
            model, _, inputs = prepared(make, batch, channels_last)
            *x, target = inputs
            action = model(*x)[0]
            F.mse_loss(action, target).backward()
            runs[channels_last] = (action.detach(), [p.grad.clone() for p in model.parameters() if p.grad is not None])
        output_diff = float((runs[False][0] - runs[True][0]).abs().max())
        grad_diff = (max(float((a - b).abs().max()) for a, b in zip(runs[False][1], runs[True][1]))
                     / max(float(a.abs().max()) for a in runs[False][1]))  # against the largest gradient
        variants = {layout: prepared(make, batch, layout == "channels_last") for layout in ("nchw", "channels_last")}
        times = {layout: [] for layout in variants}
        for _ in range(args.rounds + 1):  # the first round warms up
            for layout, (model, optimizer, inputs) in variants.items():
                t0 = time.perf_counter()
                for _ in range(args.steps):
                    step(model, optimizer, inputs)
                times[layout].append((time.perf_counter() - t0) / args.steps)
        nchw, nhwc = (float(np.median(times[layout][1:])) for layout in ("nchw", "channels_last"))
        out[name] = {"batch": list(batch[0].shape), "nchw_step_ms": round(1000 * nchw, 1),
                     "channels_last_step_ms": round(1000 * nhwc, 1), "speedup": round(nchw / nhwc, 2),
                     "max_output_difference": output_diff, "max_gradient_difference_over_largest": grad_diff}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
