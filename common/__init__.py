"""The stages' shared code. Importing any of it first pins the CPU kernels torch picks, so that no weight and no
episode depends on the machine's vector instructions.

oneDNN (torch's convolutions on the CPU) and ATen's vectorised kernels each choose their code path by the newest
instruction set the CPU has. An AVX-512 machine then sums in another order than an AVX2 one, and the weights differ
within three training steps: the cpu preset's seed-1 teacher trained on an AVX-512 EPYC gave AE test 0.0511, and
0.0587 with oneDNN held to AVX2, the reference run's figure to the last bit (docs/benchmarks.md), so the reference
machine ran AVX2 kernels. Every x86-64 CPU of the last decade has AVX2, so both libraries are held there (ATen's
choice moved no weight in that probe; it is held to be the reference machine's too); it costs an AVX-512 machine
about 1.2x on the teacher. The
variables take effect at torch's first convolution and first vectorised kernel, which no stage runs before it imports
from common. Elsewhere (aarch64) the kernels are another family and nothing is set.
"""
import os
import platform

PINNED_CPU_KERNELS = {"ONEDNN_MAX_CPU_ISA": "AVX2", "ATEN_CPU_CAPABILITY": "avx2"}
if platform.machine().lower() in ("x86_64", "amd64"):
    os.environ.update(PINNED_CPU_KERNELS)
