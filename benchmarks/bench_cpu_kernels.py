"""What holding torch's CPU kernels at AVX2 costs (common/__init__.py): the training steps under each kernel setting.

    python benchmarks/bench_cpu_kernels.py [--steps 10] [--rounds 3]

Each setting runs in its own process (the libraries read the variables once, at their first kernel), the settings
alternated round by round: `native` (OMNIVIEW_CPU_KERNELS=native: the CPU's newest kernels, the bare baseline),
`onednn_avx2` (native, with ONEDNN_MAX_CPU_ISA=AVX2 alone) and `avx2` (the default pin: oneDNN and ATen at AVX2). In
each process, the teacher's training step (bench_channels_last.py's: the cpu preset's shapes, channels_last, batch
64, Adam, 2 torch threads) and the single-view student's (batch 32 x T 5), and a 1024 x 1024 float32 matmul (MKL:
no setting moves it, so it shows the machine's own drift between processes). Prints one JSON line: per setting the
median ms a step and against native's in the same run. On an AVX2-only CPU the three settings run the same kernels.
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from common import PINNED_CPU_KERNELS  # noqa: E402
from common.cli import OneLineParser, positive  # noqa: E402

SETTINGS = {"native": {"OMNIVIEW_CPU_KERNELS": "native"},
            "onednn_avx2": {"OMNIVIEW_CPU_KERNELS": "native", "ONEDNN_MAX_CPU_ISA": "AVX2"},
            "avx2": {}}

ONE_PROCESS = """
import json, sys, time
sys.path.insert(0, {benchmarks!r})
import torch
import common
from bench_channels_last import networks, prepared, step
torch.set_num_threads(2)
steps, out = {steps}, {{}}
for name, (make, batch) in networks(64, 32).items():
    model, optimizer, inputs = prepared(make, batch, channels_last=True)
    for _ in range(2):
        step(model, optimizer, inputs)  # warm-up: oneDNN builds its primitives
    t0 = time.perf_counter()
    for _ in range(steps):
        step(model, optimizer, inputs)
    out[name] = 1e3 * (time.perf_counter() - t0) / steps
a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
a @ b
t0 = time.perf_counter()
for _ in range(steps):
    a @ b
out["matmul_1024"] = 1e3 * (time.perf_counter() - t0) / steps
out["aten"] = torch.backends.cpu.get_cpu_capability()
print(json.dumps(out))
"""


def main() -> None:
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--steps", type=positive(int), default=10, help="timed steps of each network a process")
    parser.add_argument("--rounds", type=positive(int), default=3, help="processes per setting, alternated")
    opts = parser.parse_args()
    code = ONE_PROCESS.format(benchmarks=str(ROOT / "benchmarks"), steps=opts.steps)
    plain = {k: v for k, v in os.environ.items() if k not in PINNED_CPU_KERNELS and k != "OMNIVIEW_CPU_KERNELS"}
    runs = {name: [] for name in SETTINGS}
    for _ in range(opts.rounds):
        for name, extra in SETTINGS.items():
            done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env={**plain, **extra},
                                  capture_output=True, text=True, check=True)
            runs[name].append(json.loads(done.stdout.strip().splitlines()[-1]))
    keys = ("teacher", "student_rgb_single", "matmul_1024")
    medians = {name: {k: statistics.median(r[k] for r in rs) for k in keys} for name, rs in runs.items()}
    print(json.dumps({"benchmark": "cpu_kernels", "steps": opts.steps, "rounds": opts.rounds,
                      "cpu_flags_avx512f": " avx512f" in Path("/proc/cpuinfo").read_text()
                      if Path("/proc/cpuinfo").is_file() else None,
                      "aten_capability": {name: rs[0]["aten"] for name, rs in runs.items()},
                      "ms_per_step": {name: {k: round(v, 2) for k, v in m.items()} for name, m in medians.items()},
                      "against_native": {name: {k: round(m[k] / medians["native"][k], 3) for k in keys}
                                         for name, m in medians.items()}}))


if __name__ == "__main__":
    main()
