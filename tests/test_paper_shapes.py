"""The paper preset's shapes, proven on the CPU before anyone spends GPU hours on them: every stage
at 360x180 views, ResNet-18 encoders started from a torchvision-layout weights file, z = 1024 and
T = 5, on a handful of tuples and steps (collection, teacher with DAgger and the GPU path's flags,
student with DAgger, evaluation, export with parity); and a ResNet-50 forward/backward at the
paper's shape.

Minutes of CPU: `make test-paper` (= pytest -m paper_shape); `make test` leaves it out, `.ci/run` runs it."""
import json
from pathlib import Path

import pytest
import torch

from common.encoders import resnet18
from common.student import StudentPolicy
from stages import stage_ok

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.paper_shape
TINY = {  # the paper preset's networks and images; only the counts are cut
    "collect_expert.py": ["--expert", "planner", "--phases", "record", "--train-tuples", "16", "--test-tuples", "8",
                          "--eval-max-steps", "8", "--workers", "2"],
    "train_teacher.py": ["--epochs", "1", "--max-train-samples", "8", "--batch-size", "4", "--dagger-rounds", "1",
                         "--dagger-episodes", "1", "--dagger-steps", "2", "--dagger-max-steps", "4",
                         "--validation-episodes", "1", "--probe-tuples", "8", "--workers", "1", "--loader-workers", "2",
                         "--torch-threads", "2"],
    "train_student.py": ["--epochs", "1", "--max-train-samples", "8", "--batch-size", "4", "--dagger-rounds", "1",
                         "--dagger-episodes", "1", "--dagger-steps", "2", "--dagger-max-steps", "4", "--workers", "1",
                         "--loader-workers", "2", "--torch-threads", "2"],
    "evaluate.py": ["--episodes-per-scene", "2", "--held-out-looks", "2", "--layouts-per-look", "1", "--max-steps", "4",
                    "--similarity-trajectories", "2", "--similarity-steps", "4", "--attention-samples", "1",
                    "--alignment-episodes", "2", "--alignment-groups", "1", "--probe-tuples", "8",
                    "--bootstrap-draws", "100", "--workers", "2"],
    "export_onnx.py": ["--policies", "rgb_single_infonce", "teacher", "--parity-samples", "2", "--latency-runs", "3",
                       "--warmup-runs", "1"],
}


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("paper_shapes")
    weights = tmp / "resnet18.pth"  # what torchvision's resnet18().state_dict() holds: the same keys, fc included
    torch.manual_seed(0)
    torch.save(resnet18(3, 1000).state_dict(), weights)
    run = tmp / "run"
    for script, extra in TINY.items():
        pretrained = ["--pretrained", str(weights)] if script in ("train_teacher.py", "train_student.py") else []
        stage_ok(script, "--run-dir", run, *extra, *pretrained, preset="paper", timeout=1200)
    return run


def test_every_stage_runs_at_the_paper_shapes(paper_run):
    meta = json.loads((paper_run / "data" / "train" / "meta.json").read_text())
    assert (meta["image_width"], meta["image_height"], meta["num_cameras"]) == (360, 180, 4)
    teacher = torch.load(paper_run / "teacher.pt", weights_only=True)
    assert teacher["model_args"]["encoder"] == "resnet18" and teacher["model_args"]["z_dim"] == 1024
    assert teacher["args"]["precision"] == "bf16" and teacher["args"]["channels_last"]
    student = torch.load(paper_run / "rgb_single_infonce.pt", weights_only=True)
    assert student["model_args"]["window"] == 5 and student["model_args"]["z_dim"] == 1024
    assert student["metrics"]["dagger"], "the student's DAgger round ran"
    results = json.loads((paper_run / "eval" / "results.json").read_text())
    assert {"teacher", "rgb_single_infonce"} <= set(results["policies"])
    parity = json.loads((paper_run / "export" / "latency.json").read_text())
    assert {r["policy"] for r in parity["latency"]} == {"rgb_single_infonce", "teacher"}


def test_resnet50_forward_backward_at_the_paper_shape():
    torch.manual_seed(0)
    student = StudentPolicy("rgb", "single", "resnet50", 1024, 64, 256, window=5)
    frames, goals = torch.rand(2, 5, 3, 180, 360), torch.randn(2, 5, 2)  # (B, T, C, H, W): two windows of 5 frames
    action, z = student(frames, goals)
    assert action.shape == (2, 3) and z.shape == (2, 1024)
    action.sum().backward()
    grad = student.encoder.conv1.weight.grad
    assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0
