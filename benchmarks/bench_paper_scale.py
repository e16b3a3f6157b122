"""Estimate the time of each stage at the paper preset's sizes from per-sample costs measured here,
for a user planning a GPU run. An estimate, not a measurement of a GPU run: no GPU has run it.

    python benchmarks/bench_paper_scale.py [--gpu-tflops 30 100] [--workers 16] [--episode-steps 45]

What is measured on this machine (one process, medians of --repeats):
  - the world's CPU work: one control step with the four cameras at 360 x 180 (TinyRenderer RGB and
    depth, the recording's and every closed-loop rollout's cost), and one SAC training step on the
    state (NavEnv step, the shaped reward's geodesic distance, the planner's label);
  - one SAC update at the paper's width (256) and batch (256), on the CPU (collect_expert.py has no GPU path);
  - the arithmetic of every network step, counted (torch.utils.flop_counter, forward + backward where
    it trains): the teacher on the quad-split omni depth (4 x 180 x 360, ResNet-18, z = 1024), the
    student on a window of T = 5 front RGB frames (ResNet-18, LSTM z = 1024), each at batch 2 per sample;
  - the bare baseline in the same run: a 2048 x 2048 fp32 matmul's FLOP/s on this CPU, against which each
    network step's achieved FLOP/s here is reported (its efficiency relative to a plain GEMM).
The GPU-bound steps are then counted FLOPs / an assumed sustained rate (--gpu-tflops, a low and a high
value; 30-100 TFLOP/s is about 3-10% of an H100's dense bf16 peak, the order that convolutional training
at batch 32-64 with small images sustains: an assumption, to be replaced by a measured step). The
training stages' reads are reported in bytes (the tuples they stream from disk) beside an assumed
--read-gbps. The CPU-bound steps (rendering, SAC) are measured here and divided by --workers processes
where the stage runs that many (assumed linear). Counts come from the paper presets of the stages and
reproduce.py (which students, how many seeds, how many episodes).

Prints one JSON line: the measured unit costs, and per stage the work, the CPU hours and the GPU hours
(low, high) of the estimate.
"""
import dataclasses
import json
import os
import statistics
import sys
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import collect_expert  # noqa: E402
import evaluate  # noqa: E402
import reproduce  # noqa: E402
import train_student  # noqa: E402
import train_teacher  # noqa: E402
from common.sac import SACLearner, TrainingEnv  # noqa: E402
from common.cli import OneLineParser, positive  # noqa: E402
from common.env import NavEnv  # noqa: E402
from common.scenes import TEST_SCENES, TRAIN_SCENES  # noqa: E402
from common.student import StudentPolicy  # noqa: E402
from common.teacher import TeacherPolicy  # noqa: E402
from common.world import CameraModel, NUM_CAMERAS  # noqa: E402


def paper(module):
    """A stage's Args with its paper preset applied."""
    return dataclasses.replace(module.Args(), **module.PRESETS["paper"])


def median_ms(fn, repeats: int, inner: int = 1) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        times.append((time.perf_counter() - t0) / inner)
    return 1000 * statistics.median(times)


def step_flops(fn) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def training_step(model, inputs):
    """fn() = one forward and backward of `model` on `inputs` (the action's sum as the loss)."""
    def run():
        model.zero_grad(set_to_none=True)
        action, _ = model(*inputs)
        action.sum().backward()
    return run


def main():
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--gpu-tflops", type=positive(float), nargs=2, default=[30.0, 100.0],
                        help="assumed sustained GPU training rate, low and high (TFLOP/s)")
    parser.add_argument("--workers", type=positive(int), default=16,
                        help="rendering / rollout processes on the GPU machine (the paper preset uses os.cpu_count())")
    parser.add_argument("--episode-steps", type=positive(float), default=45.0,
                        help="mean control steps of a closed-loop episode (the cpu reproduction's mean over 2,520)")
    parser.add_argument("--read-gbps", type=positive(float), default=2.0,
                        help="assumed sequential read rate of the dataset's disk (GB/s)")
    parser.add_argument("--seeds", type=positive(int), default=3, help="training seeds of the reproduction")
    parser.add_argument("--repeats", type=positive(int), default=5, help="timed repetitions per unit (medians)")
    parser.add_argument("--threads", type=positive(int), default=2, help="torch threads here")
    opts = parser.parse_args()
    torch.set_num_threads(opts.threads)
    torch.manual_seed(0)
    collect, teacher_args, student_args, eval_args = paper(collect_expert), paper(train_teacher), paper(train_student), \
        paper(evaluate)
    w, h = collect.image_width, collect.image_height

    # --- the world's CPU work, measured ---
    env = NavEnv(obs_mode="images", camera=CameraModel(w, h))
    env.reset(options={"layout_seed": 3, "goal_mode": "static", "density": 0.15})
    render_ms = median_ms(lambda: env.step(np.zeros(3, np.float32)), opts.repeats, inner=5)
    training_env = TrainingEnv(collect, np.random.default_rng(0))
    training_env.reset()

    def sac_env_step():
        _, _, terminated, truncated, _ = training_env.step(np.random.uniform(-1, 1, 3).astype(np.float32))
        training_env.planner_action()
        if terminated or truncated:
            training_env.reset()
    sac_env_ms = median_ms(sac_env_step, opts.repeats, inner=50)
    sac = SACLearner(collect, training_env.observation_space.shape[0])
    dim, b = training_env.observation_space.shape[0], collect.batch_size
    batch = (torch.randn(b, dim), torch.rand(b, 3) * 2 - 1, torch.randn(b, dim), torch.randn(b, 1), torch.zeros(b, 1),
             torch.full((b, 3), float("nan")))
    sac_update_ms = median_ms(lambda: sac.update(*batch), opts.repeats, inner=10)

    # --- the networks' arithmetic, counted, and their speed here against a bare GEMM ---
    teacher = TeacherPolicy(teacher_args.encoder, teacher_args.z_dim, teacher_args.goal_dim, teacher_args.hidden,
                            goal_history=teacher_args.goal_history)
    omni, goals1 = torch.rand(2, 1, h, NUM_CAMERAS * w), torch.randn(2, teacher_args.goal_history, 2)
    student = StudentPolicy("rgb", "single", student_args.encoder, student_args.z_dim, student_args.goal_dim,
                            student_args.hidden, student_args.window)
    frames, goals = torch.rand(2, student_args.window, 3, h, w), torch.randn(2, student_args.window, 2)
    units = {}
    for name, model, inputs, train in (("teacher_train", teacher, (omni, goals1), True),
                                       ("teacher_forward", teacher, (omni, goals1), False),
                                       ("student_train", student, (frames, goals), True),
                                       ("student_step", student, (frames[:, -1:], goals[:, -1:]), False)):
        model.train(train)
        fn = training_step(model, inputs) if train else torch.no_grad()(lambda m=model, i=inputs: m(*i))
        flops = step_flops(fn) / 2  # per sample (batch 2)
        ms = median_ms(fn, max(opts.repeats // 2, 2)) / 2
        units[name] = {"gflop_per_sample": round(flops / 1e9, 2), "cpu_ms_per_sample": round(ms, 1),
                       "cpu_gflops": round(flops / ms / 1e6, 1)}
    a = torch.randn(2048, 2048)
    gemm_gflops = 2 * 2048 ** 3 / median_ms(lambda: a @ a, opts.repeats) / 1e6
    for u in units.values():
        u["efficiency_vs_gemm"] = round(u["cpu_gflops"] / gemm_gflops, 3)

    # --- the counts of the paper presets, and the estimate ---
    def gpu_hours(gflop_total):
        return [round(gflop_total / (t * 1e3) / 3600, 2) for t in opts.gpu_tflops]  # GFLOP / (TFLOP/s * 1e3)

    def cpu_hours(ms_total, parallel=1):
        return round(ms_total / parallel / 3.6e6, 2)

    tuple_bytes = NUM_CAMERAS * w * h * (3 + 2)  # four RGB views (uint8) and four depth maps (uint16 mm)

    def read_hours(total_bytes):
        return round(total_bytes / (opts.read_gbps * 1e9) / 3600, 2)

    stages = {}
    sac_steps_in_budget = min(collect.total_env_steps, collect.time_budget_minutes * 60e3 /
                              (sac_env_ms + collect.updates_per_step * sac_update_ms))
    stages["collect: SAC (expert sac)"] = {
        "work": f"{collect.total_env_steps:,} env steps, {collect.updates_per_step} update each, capped at "
                f"{collect.time_budget_minutes:.0f} min", "env_steps_in_budget": int(sac_steps_in_budget),
        "cpu_hours": cpu_hours(sac_steps_in_budget * (sac_env_ms + collect.updates_per_step * sac_update_ms))}
    tuples = collect.train_tuples + collect.test_tuples
    stages["collect: recording"] = {"work": f"{tuples:,} tuples rendered, {opts.workers} workers",
                                    "cpu_hours": cpu_hours(tuples * render_ms, opts.workers)}
    n_train = collect.train_tuples
    teacher_samples = teacher_args.epochs * n_train
    stages["teacher"] = {"work": f"{teacher_args.epochs} epochs x {n_train:,} samples",
                         "gpu_hours": gpu_hours(teacher_samples * units["teacher_train"]["gflop_per_sample"]),
                         "read_tb": round(teacher_samples * tuple_bytes / 1e12, 2),
                         "read_hours": read_hours(teacher_samples * tuple_bytes)}
    rounds, dagger_steps = student_args.dagger_rounds, student_args.dagger_steps
    student_samples = student_args.epochs * n_train + rounds * dagger_steps * student_args.batch_size
    rollout_steps = rounds * student_args.dagger_episodes * opts.episode_steps
    per_student = (student_samples * units["student_train"]["gflop_per_sample"]
                   + n_train * units["teacher_forward"]["gflop_per_sample"]  # the teacher's embeddings, once
                   + rollout_steps * (units["student_step"]["gflop_per_sample"] + units["teacher_forward"]["gflop_per_sample"]))
    first_seed, other_seeds = len(reproduce.STUDENTS), len(reproduce.KEY_STUDENTS)
    stages["students (each)"] = {
        "work": f"{student_args.epochs} epochs x {n_train:,} + {rounds} DAgger rounds x {dagger_steps} steps x "
                f"batch {student_args.batch_size}; {rollout_steps:,.0f} rollout steps rendered",
        "gpu_hours": gpu_hours(per_student), "cpu_hours": cpu_hours(rollout_steps * render_ms, student_args.workers),
        "front_frames_in_memory_gb": round(n_train * w * h * 3 / 1e9, 1),
        "students": f"{first_seed} on the first seed, {other_seeds} on each further seed (reproduce.py)"}
    episodes = (len(TRAIN_SCENES) + len(TEST_SCENES)) * eval_args.episodes_per_scene + \
        eval_args.held_out_looks * eval_args.layouts_per_look
    eval_steps = episodes * opts.episode_steps
    stages["evaluate (each policy)"] = {
        "work": f"{episodes} episodes x {opts.episode_steps:.0f} steps",
        "cpu_hours": cpu_hours(eval_steps * render_ms, opts.workers),
        "gpu_hours": gpu_hours(eval_steps * units["student_step"]["gflop_per_sample"])}
    students = first_seed + (opts.seeds - 1) * other_seeds
    policies_evaluated = first_seed + 1 + (opts.seeds - 1) * other_seeds  # and the teacher on the first seed
    total = {"gpu_hours": [round(opts.seeds * stages["teacher"]["gpu_hours"][i] + students * stages["students (each)"]
                                 ["gpu_hours"][i] + policies_evaluated * stages["evaluate (each policy)"]["gpu_hours"][i], 2)
                           for i in range(2)],
             "cpu_hours_with_sac": round(sum(stages[k]["cpu_hours"] for k in ("collect: SAC (expert sac)", "collect: recording"))
                                         + students * stages["students (each)"]["cpu_hours"]
                                         + policies_evaluated * stages["evaluate (each policy)"]["cpu_hours"], 2),
             "work": f"{opts.seeds} seeds: {opts.seeds} teachers, {students} students, {policies_evaluated} policies evaluated"}
    stages["reproduce (total, serial)"] = total
    print(json.dumps({"benchmark": "paper_scale_estimate", "image": [w, h], "threads": opts.threads,
                      "cpu_count": os.cpu_count(), "gpu_tflops_assumed": opts.gpu_tflops, "workers": opts.workers,
                      "read_gbps_assumed": opts.read_gbps, "tuple_mb": round(tuple_bytes / 1e6, 3),
                      "measured": {"render_4_views_ms": round(render_ms, 2), "sac_env_step_ms": round(sac_env_ms, 3),
                                   "sac_update_ms": round(sac_update_ms, 2), "gemm_gflops": round(gemm_gflops, 1),
                                   **units},
                      "stages": stages}))


if __name__ == "__main__":
    main()
