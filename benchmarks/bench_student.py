"""Benchmark the student's training step against the bare encoder forward + backward over T frames.

    python benchmarks/bench_student.py [--views single omni] [--steps 10] [--rounds 3]

Prints one JSON line. For each view: samples/s of the full training step of train_student.py
(windows gathered from in-memory tuples, preprocessing, encoder over B*T frames, goal MLP, LSTM,
action MLP, InfoNCE with the pose mask, backward, Adam step) and of the bare encoder forward +
backward on the same preprocessed B*T frames, timed alternately in the same run; the ratio is the
whole step's overhead over the encoder. Synthetic tuples at the cpu preset's image size, so no run
directory is needed. Medians over rounds (this machine is shared and noisy).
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
from common.student import VIEWS, StudentPolicy  # noqa: E402
from train_student import Args as StudentArgs, info_nce, make_batch, near_pairs  # noqa: E402


def synthetic_tuples(n, views, height, width, z_dim, episode_length=100):
    rng = np.random.default_rng(0)
    return {"frames": rng.integers(0, 256, (n, views, height, width, 3), dtype=np.uint8),
            "goal": rng.normal(size=(n, 2)).astype(np.float32), "action": rng.uniform(-1, 1, (n, 3)).astype(np.float32),
            "pose": rng.uniform(-2, 2, (n, 3)).astype(np.float32), "layout": np.arange(n) // episode_length,
            "episode_start": (np.arange(n) // episode_length * episode_length).astype(np.int64),
            "z_teacher": rng.normal(size=(n, z_dim)).astype(np.float32)}


def main():
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--views", nargs="+", default=list(VIEWS), choices=VIEWS, help="student views to time")
    parser.add_argument("--steps", type=positive(int), default=10, help="batches per timing round")
    parser.add_argument("--rounds", type=positive(int), default=3, help="interleaved timing rounds (median reported)")
    parser.add_argument("--threads", type=positive(int), default=2, help="torch threads")
    parser.add_argument("--z-dim", type=positive(int), default=256, help="LSTM size (the cpu preset: 256; the paper: 1024)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    collect, student = CollectArgs(), StudentArgs()
    h, w, batch, window = collect.image_height, collect.image_width, student.batch_size, student.window
    out = {"benchmark": "student", "view_size": f"{w}x{h}", "batch_size": batch, "window": window,
           "encoder": student.encoder, "z_dim": args.z_dim, "torch_threads": args.threads}
    for view in args.views:
        torch.manual_seed(0)
        tuples = synthetic_tuples(2_000, 1 if view == "single" else 4, h, w, args.z_dim)
        model = StudentPolicy("rgb", view, student.encoder, args.z_dim, student.goal_dim, student.hidden, window)
        optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
        bare = StudentPolicy("rgb", view, student.encoder, args.z_dim, student.goal_dim, student.hidden, window)
        bare_optimizer = torch.optim.Adam(bare.encoder.parameters(), lr=1e-4)
        rng = np.random.default_rng(1)

        def full_step():
            idx = rng.integers(0, len(tuples["action"]), batch)
            frames, goals, action, z_teacher = make_batch(tuples, idx, window, "rgb", 6.0)
            action_pred, z_student = model(frames, goals)
            exclude = near_pairs(torch.from_numpy(tuples["pose"][idx]), torch.from_numpy(tuples["layout"][idx]), 0.3)
            loss = F.mse_loss(action_pred, action) + 0.5 * info_nce(z_teacher, z_student, 0.1, exclude)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()

        fixed_frames = make_batch(tuples, rng.integers(0, len(tuples["action"]), batch), window, "rgb", 6.0)[0]

        def bare_step():  # the encoder alone, forward + backward over the B*T frames of one batch
            frames = fixed_frames.reshape(batch * window, *fixed_frames.shape[2:])  # (B*T, C, H, V*W)
            bare.encode_frames(frames).sum().backward()
            bare_optimizer.step()
            bare_optimizer.zero_grad()

        timings = {"full": [], "bare": []}
        for step in (full_step, bare_step):  # warm-up
            step()
        for _ in range(args.rounds):
            for label, step in (("full", full_step), ("bare", bare_step)):
                t0 = time.perf_counter()
                for _ in range(args.steps):
                    step()
                timings[label].append(args.steps * batch / (time.perf_counter() - t0))
        full, bare_rate = float(np.median(timings["full"])), float(np.median(timings["bare"]))
        out[view] = {"train_step_samples_per_s": round(full, 1), "bare_encoder_samples_per_s": round(bare_rate, 1),
                     "step_time_over_bare": round(bare_rate / full, 3)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
