"""Benchmark the student's action error (the AE train_student.py reports after each epoch and DAgger round and
on both splits at the end) as common.student_data computes it, every stored frame embedded once and the head
over each window of embeddings, against the windowed forward it replaces (every window's T frames through
the encoder, as a training step feeds them: T times the encoder passes), on the same tuples.

    python benchmarks/bench_action_error.py [--tuples 4000] [--rounds 3] [--encoder small_cnn] [--view single]

Prints one JSON line: seconds per AE pass of each path (medians over interleaved rounds; this machine is shared
and noisy), the speed-up, and how far apart the two AEs are. Synthetic tuples at the cpu preset's image size in
episodes of 100 (the recording's are about that long), the cpu preset's student shapes; no run directory needed.
"""
import json
import os
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # bench_student's synthetic tuples
from bench_student import synthetic_tuples  # noqa: E402
from collect_expert import Args as CollectArgs  # noqa: E402
from common.cli import OneLineParser, positive  # noqa: E402
from common.encoders import ENCODERS  # noqa: E402
from common.student import VIEWS, StudentPolicy  # noqa: E402
from common.student_data import action_error, make_batch  # noqa: E402
from train_student import PRESETS, Args as StudentArgs  # noqa: E402


@torch.no_grad()
def windowed_action_error(model, tuples: dict, window: int, max_depth: float, batch_size: int = 128) -> float:
    """The baseline: the AE as train_student.py computed it before, the student's forward over every window."""
    model.eval()
    total = 0.0
    for start in range(0, len(tuples["action"]), batch_size):
        idx = np.arange(start, min(start + batch_size, len(tuples["action"])))
        frames, goals, action, _ = make_batch(tuples, idx, window, model.modality, max_depth)
        total += F.mse_loss(model(frames, goals)[0], action, reduction="sum").item()
    return total / tuples["action"].size


def main() -> None:
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--tuples", type=positive(int), default=4000, help="tuples in the split (the cpu test split: ~4000)")
    parser.add_argument("--rounds", type=positive(int), default=3, help="interleaved timing rounds (median reported)")
    parser.add_argument("--encoder", default="small_cnn", choices=[e for e in ENCODERS if e != "none"],
                        help="the student's encoder (random weights: the cost does not depend on them)")
    parser.add_argument("--view", default="single", choices=VIEWS, help="the student's view")
    parser.add_argument("--threads", type=positive(int), default=2, help="torch threads")
    opts = parser.parse_args()
    torch.set_num_threads(opts.threads)
    collect, student = CollectArgs(), StudentArgs(**PRESETS["cpu"])
    tuples = synthetic_tuples(opts.tuples, 1 if opts.view == "single" else 4, collect.image_height, collect.image_width,
                              student.z_dim)
    torch.manual_seed(0)
    model = StudentPolicy("rgb", opts.view, opts.encoder, student.z_dim, student.goal_dim, student.hidden, student.window)
    seconds, values = {"windowed": [], "once_per_frame": []}, {}
    for _ in range(opts.rounds):
        for label, fn in (("windowed", windowed_action_error), ("once_per_frame", action_error)):
            t0 = time.perf_counter()
            values[label] = fn(model, tuples, student.window, 6.0)
            seconds[label].append(time.perf_counter() - t0)
    median = {k: float(np.median(v)) for k, v in seconds.items()}
    print(json.dumps({"benchmark": "action_error", "tuples": opts.tuples, "encoder": opts.encoder, "view": opts.view,
                      "window": student.window, "z_dim": student.z_dim, "torch_threads": opts.threads,
                      "seconds": {k: round(v, 3) for k, v in median.items()},
                      "speedup": round(median["windowed"] / median["once_per_frame"], 2),
                      "ae": values, "ae_relative_difference": abs(values["windowed"] - values["once_per_frame"])
                      / max(abs(values["windowed"]), 1e-12)}))


if __name__ == "__main__":
    main()
