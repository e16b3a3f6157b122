"""The stages' shared code. Importing any of it first pins the CPU kernels torch picks, so that no weight and no
episode depends on the machine's vector instructions.

oneDNN (torch's convolutions on the CPU) and ATen's vectorised kernels each choose their code path by the newest
instruction set the CPU has. An AVX-512 machine then sums in another order than an AVX2 one, and the weights differ
within three training steps: the cpu preset's seed-1 teacher trained on an AVX-512 EPYC gave AE test 0.0511, and
0.0587 with oneDNN held to AVX2, the reference run's figure to the last bit (docs/benchmarks.md), so the reference
machine ran AVX2 kernels. Every x86-64 CPU of the last decade has AVX2, so both libraries are held there (ATen's
choice moved no weight in that probe; it is held to be the reference machine's too). On an AVX-512 machine it costs
1.29x on the teacher's training step (benchmarks/bench_cpu_kernels.py). The variables take effect at torch's first
convolution and first vectorised kernel, which no stage runs before it imports from common. Elsewhere (aarch64) the
kernels are another family and nothing is set.
"""
import os
import platform
import sys

PINNED_CPU_KERNELS = {"ONEDNN_MAX_CPU_ISA": "AVX2", "ATEN_CPU_CAPABILITY": "avx2"}
# OMNIVIEW_CPU_KERNELS=native leaves the choice to the libraries (and to any of the two variables a user set): faster
# on an AVX-512 machine, and its weights are then that machine's (benchmarks/bench_cpu_kernels.py compares the two).
CPU_KERNELS = os.environ.get("OMNIVIEW_CPU_KERNELS", "avx2")
if CPU_KERNELS not in ("avx2", "native"):
    print(f"OMNIVIEW_CPU_KERNELS={CPU_KERNELS!r}: 'avx2' (the default: the reference run's kernels) or "
          "'native' (the CPU's newest kernels, its own weights)", file=sys.stderr)
    raise SystemExit(2)
if CPU_KERNELS == "avx2" and platform.machine().lower() in ("x86_64", "amd64"):
    os.environ.update(PINNED_CPU_KERNELS)
