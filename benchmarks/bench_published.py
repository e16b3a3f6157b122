"""Benchmark what the published rows (train_student.py --method) add to the encoder's training step.

    python benchmarks/bench_published.py [--batch 32] [--window 5] [--rounds 7] [--threads 1]

Prints one JSON line. On one batch of B*T preprocessed front frames at the cpu preset's size, timed
alternately in the same run: the bare small CNN's forward and backward (the baseline, what the
imitation-only twin's encoder does each step); ViSaRL's encoder (common.saliency.WithSaliency: the
frozen predictor's forward, then the four-channel CNN's forward and backward) and its predictor's
forward alone; RoboSaGA's step (common.saliency.saliency_augment on the batch: FullGrad of the encoder
on the augmented share, the mixing, then the CNN's forward and backward) at its default share and,
where reproduce.PUBLISHED_STUDENTS holds another, at that one. Seconds per batch (median over rounds: this machine
is shared and noisy) and each against the baseline. Synthetic frames, so no run directory is needed.
"""
import json
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from collect_expert import Args as CollectArgs  # noqa: E402
from common.cli import OneLineParser, positive  # noqa: E402
from common.encoders import SmallCNN  # noqa: E402
from common.saliency import WithSaliency, saliency_augment  # noqa: E402
from reproduce import PUBLISHED_STUDENTS  # noqa: E402
from train_student import Args as StudentArgs  # noqa: E402


def main() -> None:
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--batch", type=positive(int), default=StudentArgs.batch_size,
                        help="windows per batch (train_student.py's --batch-size)")
    parser.add_argument("--window", type=positive(int), default=StudentArgs.window, help="frames per window (T)")
    parser.add_argument("--rounds", type=positive(int), default=7, help="timed rounds of each variant (the median)")
    parser.add_argument("--threads", type=positive(int), default=1, help="torch threads")
    opts = parser.parse_args()
    torch.set_num_threads(opts.threads)
    torch.manual_seed(0)
    height, width = CollectArgs.image_height, CollectArgs.image_width
    frames = torch.randn(opts.batch, opts.window, 3, height, width)  # (B, T, 3, H, W), normalized as preprocessed
    flat = frames.reshape(-1, 3, height, width)  # (B*T, 3, H, W)
    plain, visarl, saga = SmallCNN(3).train(), WithSaliency(SmallCNN(4)).train(), SmallCNN(3).train()
    pool = torch.rand(8, 3, height, width)  # backgrounds in [0, 1], as train_student.py's pool
    generator = torch.Generator().manual_seed(0)
    flags = PUBLISHED_STUDENTS["rgb_single_robosaga"]
    default_share = StudentArgs.saga_share
    tuned_share = float(flags[flags.index("--saga-share") + 1]) if "--saga-share" in flags else default_share

    def forward_backward(encoder, x):
        encoder.zero_grad(set_to_none=True)
        encoder(x).sum().backward()

    def robosaga(share):
        mixed = saliency_augment(saga, frames, pool, share, StudentArgs.saga_cap, generator)  # eval inside, as trained
        saga.train()
        forward_backward(saga, mixed.reshape(-1, 3, height, width))

    def predictor_only():
        with torch.no_grad():
            visarl.predictor(flat)

    variants = {"plain_cnn_forward_backward": lambda: forward_backward(plain, flat),
                "visarl_encoder_forward_backward": lambda: forward_backward(visarl, flat),
                "visarl_predictor_forward": predictor_only,
                f"robosaga_share_{default_share:g}_default": lambda: robosaga(default_share)}
    if tuned_share != default_share:
        variants[f"robosaga_share_{tuned_share:g}_tuned"] = lambda: robosaga(tuned_share)
    for fn in variants.values():  # warm-up
        fn()
    times = {name: [] for name in variants}
    for _ in range(opts.rounds):  # alternate, so that the machine's noise falls on every variant alike
        for name, fn in variants.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    median = {name: float(np.median(t)) for name, t in times.items()}
    base = median["plain_cnn_forward_backward"]
    print(json.dumps({"frames_per_batch": int(len(flat)), "image": [height, width], "threads": opts.threads,
                      "rounds": opts.rounds, "seconds_per_batch_median": median,
                      "ratio_to_plain_cnn": {name: m / base for name, m in median.items()}}))


if __name__ == "__main__":
    main()
