"""Benchmark the teacher's training step against the bare encoder on the same batches.

    python benchmarks/bench_teacher.py [--encoders small_cnn resnet18] [--steps 20]

Prints one JSON line. For each encoder: samples/s of the full training step of train_teacher.py
(reading omni depth windows from a memory-mapped dataset on disk, preprocessing, teacher forward,
loss, backward, Adam step) and of the bare encoder forward + backward on the same preprocessed
batch (four quads per sample), timed alternately in the same run. Two figures: the input pipeline's time (reading and
preprocessing) over the bare encoder's, and the whole step's overhead over the bare encoder
(the pipeline plus the goal MLP, projection, action MLP and the Adam step).
The dataset is synthetic (random depth, cpu-preset image size) so the benchmark needs no run.
"""
import json
import os
import sys
import tempfile
import time

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from collect_expert import Args as CollectArgs, dataset_meta  # noqa: E402
from common.cli import OneLineParser, positive  # noqa: E402
from common.dataset import EpisodeDataset, depth_to_mm, write_episode  # noqa: E402
from common.encoders import ENCODERS  # noqa: E402
from common.env import STATE_DIM  # noqa: E402
from common.io import atomic_write_json  # noqa: E402
from common.policy_parts import split_quads  # noqa: E402
from common.teacher import TeacherPolicy  # noqa: E402
from train_teacher import PRESETS as TEACHER_PRESETS, batches  # noqa: E402


def synthetic_dataset(root, width, height, episodes=8, length=100):
    rng = np.random.default_rng(0)
    split = os.path.join(root, "train")
    os.makedirs(split)
    for index in range(episodes):
        write_episode(split, index, {
            "pose": np.zeros((length, 3)), "goal_local": rng.normal(size=(length, 2)), "goal_world": np.zeros((length, 2)),
            "state": np.zeros((length, STATE_DIM)), "action": rng.uniform(-1, 1, (length, 3)),
            "executed_action": np.zeros((length, 3)), "rgb": np.zeros((length, 4, height, width, 3)),
            "depth_mm": depth_to_mm(rng.uniform(0.2, 6, (length, 4, height, width))), "step": np.arange(length),
            "success": np.zeros(length, bool), "collision": np.zeros(length, bool)}, {"index": index, "length": length})
    atomic_write_json(os.path.join(split, "meta.json"),
                      dataset_meta(CollectArgs(image_width=width, image_height=height), "train", "sac"))
    return EpisodeDataset(split)


def main():
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--encoders", nargs="+", default=["small_cnn", "resnet18"],
                        choices=[e for e in ENCODERS if e != "none"], help="encoders to time")
    parser.add_argument("--batch-size", type=positive(int), default=64, help="samples per training step")
    parser.add_argument("--steps", type=positive(int), default=20, help="batches per timing round")
    parser.add_argument("--rounds", type=positive(int), default=3, help="interleaved timing rounds (median reported)")
    parser.add_argument("--threads", type=positive(int), default=2, help="torch threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    defaults = CollectArgs()
    out = {"benchmark": "teacher", "view_size": f"{defaults.image_width}x{defaults.image_height}",
           "batch_size": args.batch_size, "torch_threads": args.threads}
    with tempfile.TemporaryDirectory() as root:
        data = synthetic_dataset(root, defaults.image_width, defaults.image_height)
        max_depth = data.meta["camera"]["max_depth_m"]
        rng = np.random.default_rng(0)
        for name in args.encoders:
            torch.manual_seed(0)
            model = TeacherPolicy(name, goal_history=TEACHER_PRESETS["cpu"]["goal_history"])
            optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
            full, bare, loading = [], [], []
            for _ in range(args.rounds + 1):  # the first round warms up
                order = rng.permutation(len(data))[:args.steps * args.batch_size]
                t0, load_s = time.perf_counter(), 0.0
                kept = []
                pipeline = batches(data, order, args.batch_size, max_depth, model.goal_history)
                while True:
                    t_load = time.perf_counter()
                    batch = next(pipeline, None)
                    load_s += time.perf_counter() - t_load
                    if batch is None:
                        break
                    depth, goal, action = batch
                    loss = F.mse_loss(model(depth, goal)[0], action)
                    optimizer.zero_grad()
                    loss.backward()
                    optimizer.step()
                    kept.append(depth)
                full.append(len(order) / (time.perf_counter() - t0))
                loading.append(load_s)
                t0 = time.perf_counter()
                for depth in kept:
                    model.encoder(split_quads(depth)).sum().backward()
                bare.append(time.perf_counter() - t0)
            samples = args.steps * args.batch_size
            full, bare_s, load_s = np.median(full[1:]), np.median(bare[1:]), np.median(loading[1:])
            out[name] = {"full_step_samples_per_s": round(float(full), 1),
                         "bare_encoder_samples_per_s": round(float(samples / bare_s), 1),
                         "full_over_bare_overhead": round(float(samples / bare_s / full - 1), 3),
                         "input_pipeline_overhead": round(float(load_s / bare_s), 3)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
