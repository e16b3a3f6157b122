"""No weight depends on the CPU's vector instructions (common/__init__.py): a stage process started in a plain
environment trains the teacher's network to the same bytes as one started with oneDNN and ATen held to AVX2 before
Python ran. On an AVX-512 machine, without the pin, the two differ within three steps (and torch reports AVX512);
on an AVX2 machine they agree either way."""
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from common import PINNED_CPU_KERNELS

ROOT = Path(__file__).resolve().parents[1]

# What a stage does: its imports (train_teacher imports common, as every stage does), then the teacher's network
# at the cpu preset's shapes in its channels_last layout, three Adam steps on fixed inputs, 2 torch threads.
THREE_TEACHER_STEPS = """
import hashlib, json, os
import torch
import train_teacher
from common.teacher import TeacherPolicy
torch.set_num_threads(2)
torch.manual_seed(0)
model = TeacherPolicy("small_cnn", z_dim=64, goal_dim=16, hidden=32, goal_history=3).train()
model = model.to(memory_format=torch.channels_last)
optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
g = torch.Generator().manual_seed(0)
depth = torch.rand(8, 1, 32, 256, generator=g).contiguous(memory_format=torch.channels_last)
goals, target = torch.randn(8, 3, 2, generator=g), torch.rand(8, 3, generator=g) * 2 - 1
for _ in range(3):
    loss = torch.nn.functional.mse_loss(model(depth, goals)[0], target)
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
digest = hashlib.sha256(b"".join(p.detach().contiguous().numpy().tobytes() for p in model.state_dict().values()))
print(json.dumps({"weights": digest.hexdigest(), "aten": torch.backends.cpu.get_cpu_capability(),
                  "onednn": os.environ.get("ONEDNN_MAX_CPU_ISA")}))
"""


def plain_environment() -> dict:
    """This process's environment without the kernel variables or a user's OMNIVIEW_CPU_KERNELS."""
    return {k: v for k, v in os.environ.items() if k not in PINNED_CPU_KERNELS and k != "OMNIVIEW_CPU_KERNELS"}


def trained(env: dict) -> dict:
    done = subprocess.run([sys.executable, "-c", THREE_TEACHER_STEPS], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64"), reason="the pin is for x86-64 CPUs")
def test_a_stage_trains_as_with_avx2_kernels_set_before_python_started():
    plain = plain_environment()
    held_from_the_start = {**plain, **PINNED_CPU_KERNELS}
    stage, reference = trained(plain), trained(held_from_the_start)
    assert stage["weights"] == reference["weights"], (stage, reference)
    assert stage["onednn"] == "AVX2"
    flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").is_file() else ""
    if " avx2" in flags:
        assert stage["aten"] == reference["aten"] == "AVX2", (stage, reference)


def test_native_kernels_leave_the_choice_to_the_libraries_and_a_bad_value_is_one_line():
    plain = plain_environment()
    probe = "import os, common; print(os.environ.get('ONEDNN_MAX_CPU_ISA'), os.environ.get('ATEN_CPU_CAPABILITY'))"
    native = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=60,
                            env={**plain, "OMNIVIEW_CPU_KERNELS": "native"})
    assert native.returncode == 0 and native.stdout.split() == ["None", "None"], native
    bad = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=60,
                         env={**plain, "OMNIVIEW_CPU_KERNELS": "avx512"})
    assert bad.returncode == 2 and bad.stdout == "", bad
    assert bad.stderr.count("\n") == 1 and "'avx512'" in bad.stderr and "'native'" in bad.stderr, bad.stderr
