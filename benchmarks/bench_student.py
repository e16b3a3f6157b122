"""Benchmark the student's training step against the bare encoder forward + backward over T frames.

    python benchmarks/bench_student.py [--encoders small_cnn efficientnet-lite0] [--views single omni]
                                       [--steps 10] [--rounds 3]

Prints one JSON line. For each encoder and view: samples/s of the full training step of
train_student.py (windows gathered from in-memory tuples, preprocessing, encoder over B*T frames,
goal MLP, LSTM, action MLP, InfoNCE with the pose mask, backward, Adam step), of the same step with
the encoder frozen (--freeze-encoder: no encoder gradients), of that step as train_student.py runs it
(the frozen encoder's features computed once per frame beforehand, the step on them; the one-off
pass's cost per frame reported beside it), and of the bare encoder forward +
backward on the same preprocessed B*T frames, timed alternately in the same run; the ratio is the
whole step's overhead over the encoder. Then the closed-loop step as a robot runs it (WindowPolicy:
one encoder pass on the newest frame, the LSTM over the cached window), median ms. Synthetic tuples
at the cpu preset's image size, so no run directory is needed. Medians over rounds (this machine is
shared and noisy); compare encoders within one line, not across runs.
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
from common.encoders import ENCODERS  # noqa: E402
from common.student import VIEWS, StudentPolicy, WindowPolicy  # noqa: E402
from common.student import frozen_features  # noqa: E402
from common.student_data import make_batch  # noqa: E402
from train_student import Args as StudentArgs, info_nce, near_pairs  # noqa: E402


def synthetic_tuples(n, views, height, width, z_dim, episode_length=100):
    rng = np.random.default_rng(0)
    return {"frames": rng.integers(0, 256, (n, 1, views, height, width, 3), dtype=np.uint8),  # one appearance slot
            "goal": rng.normal(size=(n, 2)).astype(np.float32), "action": rng.uniform(-1, 1, (n, 3)).astype(np.float32),
            "pose": rng.uniform(-2, 2, (n, 3)).astype(np.float32), "layout": np.arange(n) // episode_length,
            "episode_start": (np.arange(n) // episode_length * episode_length).astype(np.int64),
            "z_teacher": rng.normal(size=(n, z_dim)).astype(np.float32)}


def time_student(encoder, view, args, h, w, batch, window, student) -> dict:
    torch.manual_seed(0)
    tuples = synthetic_tuples(2_000, 1 if view == "single" else 4, h, w, args.z_dim)
    models = {label: StudentPolicy("rgb", view, encoder, args.z_dim, student.goal_dim, student.hidden, window)
              for label in ("full", "frozen", "bare")}
    models["frozen"].freeze_encoder()
    optimizers = {label: torch.optim.Adam([p for p in (m.encoder if label == "bare" else m).parameters()
                                           if p.requires_grad], lr=1e-4) for label, m in models.items()}
    rng = np.random.default_rng(1)

    t0 = time.perf_counter()
    cached = {**tuples, "features": frozen_features(models["frozen"], tuples, 6.0)}  # what train_student.py does once
    feature_ms_per_frame = 1000 * (time.perf_counter() - t0) / len(tuples["action"])

    def train_step(label):  # train_student.py's step: the whole student, or all but a frozen encoder
        trained = "frozen" if label == "cached" else label  # the cached step trains the frozen-encoder student
        model, optimizer = models[trained], optimizers[trained]
        idx = rng.integers(0, len(tuples["action"]), batch)
        frames, goals, action, z_teacher = make_batch(cached if label == "cached" else tuples, idx, window, "rgb", 6.0)
        action_pred, z_student = model(frames, goals)
        exclude = near_pairs(torch.from_numpy(tuples["pose"][idx]), torch.from_numpy(tuples["layout"][idx]), 0.3)
        loss = F.mse_loss(action_pred, action) + 0.5 * info_nce(z_teacher, z_student, 0.1, exclude)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    fixed_frames = make_batch(tuples, rng.integers(0, len(tuples["action"]), batch), window, "rgb", 6.0)[0]

    def bare_step():  # the encoder alone, forward + backward over the B*T frames of one batch
        frames = fixed_frames.reshape(batch * window, *fixed_frames.shape[2:])  # (B*T, C, H, V*W)
        models["bare"].encode_frames(frames).sum().backward()
        optimizers["bare"].step()
        optimizers["bare"].zero_grad()

    steps = {"full": lambda: train_step("full"), "frozen": lambda: train_step("frozen"),
             "cached": lambda: train_step("cached"), "bare": bare_step}
    timings = {label: [] for label in steps}
    for step in steps.values():  # warm-up
        step()
    for _ in range(args.rounds):
        for label, step in steps.items():
            t0 = time.perf_counter()
            for _ in range(args.steps):
                step()
            timings[label].append(args.steps * batch / (time.perf_counter() - t0))
    rate = {label: float(np.median(t)) for label, t in timings.items()}
    policy = WindowPolicy(models["full"], 6.0)  # eval mode from here on
    rgb = np.repeat(tuples["frames"][0, 0, :1], 4, axis=0)  # (4, H, W, 3): the front camera's image, four times
    depth, goal = np.ones((4, h, w), np.float32), np.array([1.0, 0.5], np.float32)
    act_ms = []
    for i in range(window + 20 * args.rounds):
        t0 = time.perf_counter()
        policy.act(rgb, depth, goal)
        if i >= window:  # once the window holds real frames
            act_ms.append(1000 * (time.perf_counter() - t0))
    return {"train_step_samples_per_s": round(rate["full"], 1),
            "frozen_encoder_train_step_samples_per_s": round(rate["frozen"], 1),
            "frozen_cached_features_train_step_samples_per_s": round(rate["cached"], 1),
            "frozen_features_once_ms_per_frame": round(feature_ms_per_frame, 3),
            "bare_encoder_samples_per_s": round(rate["bare"], 1),
            "step_time_over_bare": round(rate["bare"] / rate["full"], 3),
            "closed_loop_step_ms": round(float(np.median(act_ms)), 2),
            "encoder_parameters": sum(p.numel() for p in models["full"].encoder.parameters())}


def main():
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--encoders", nargs="+", default=["small_cnn", "efficientnet-lite0"],
                        choices=[e for e in ENCODERS if e != "none"],
                        help="student encoders to time (initialized at random: the cost does not depend on the weights)")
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
           "z_dim": args.z_dim, "torch_threads": args.threads}
    for encoder in args.encoders:
        out[encoder] = {view: time_student(encoder, view, args, h, w, batch, window, student) for view in args.views}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
