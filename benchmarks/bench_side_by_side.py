"""Two training stages side by side against one alone: what the runner's --jobs may do on this machine.

    python benchmarks/bench_side_by_side.py [--steps 20] [--rounds 3]

Runs benchmarks/bench_student.py's training step (the small-CNN single-view student, train_student.py's
step on synthetic tuples) as separate processes: one alone at 2 torch threads (the baseline: what every
training stage runs with), one alone at 1 thread, two at once at 1 thread each, two at once at 2 threads
each, and two at once at 2 threads each with OMP_WAIT_POLICY=PASSIVE (OpenMP's idle threads sleep instead of
spinning). Prints one JSON line: each case's samples/s summed over its processes and against the baseline.
A thread count other than 2 changes every weight (floating-point sums in another order); two stages on 2
threads each do not.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from common.cli import OneLineParser, positive  # noqa: E402

CASES = {  # name -> (processes, torch threads, extra environment)
    "alone_2_threads": (1, 2, {}),
    "alone_1_thread": (1, 1, {}),
    "two_at_1_thread": (2, 1, {}),
    "two_at_2_threads": (2, 2, {}),
    "two_at_2_threads_passive": (2, 2, {"OMP_WAIT_POLICY": "PASSIVE"}),
}


def main() -> None:
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--steps", type=positive(int), default=20, help="batches per timing round")
    parser.add_argument("--rounds", type=positive(int), default=3, help="timing rounds (each process's median)")
    opts = parser.parse_args()
    results = {}
    for name, (processes, threads, extra) in CASES.items():
        argv = [sys.executable, str(ROOT / "benchmarks" / "bench_student.py"), "--encoders", "small_cnn", "--views",
                "single", "--steps", str(opts.steps), "--rounds", str(opts.rounds), "--threads", str(threads)]
        running = [subprocess.Popen(argv, stdout=subprocess.PIPE, text=True, env={**os.environ, **extra})
                   for _ in range(processes)]
        rates = []
        for process in running:
            out, _ = process.communicate()
            if process.returncode != 0:
                raise SystemExit(f"error: bench_student.py failed in case {name} (exit {process.returncode})")
            rates.append(json.loads(out.strip().splitlines()[-1])["small_cnn"]["single"]["train_step_samples_per_s"])
        results[name] = {"processes": processes, "torch_threads": threads, **({"env": extra} if extra else {}),
                         "samples_per_s_each": rates, "samples_per_s": round(sum(rates), 1)}
    baseline = results["alone_2_threads"]["samples_per_s"]
    for r in results.values():
        r["against_alone_2_threads"] = round(r["samples_per_s"] / baseline, 3)
    print(json.dumps({"benchmark": "side_by_side", "cores": len(os.sched_getaffinity(0)), "cases": results}))


if __name__ == "__main__":
    main()
