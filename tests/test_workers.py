"""The rollout workers' count changes no output (common.cli.RESULT_NEUTRAL, so the cpu preset may follow
the cores a user has): on the smoke preset, the recorded files, the teacher's weights (its DAgger rounds
roll out in the workers), a student's weights and validation outcomes (DAgger and validation in the
workers) and the evaluation's episodes.csv are the same with 1, 2 and 3 workers. Through the CLIs, as a
user runs them; minutes (pytest -m slow)."""
import json
from pathlib import Path

import pytest
import torch

from stages import stage_ok

pytestmark = pytest.mark.slow


def files_of(root: Path) -> dict:
    """{relative path: bytes} of every file under root."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def weights(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)["model"]


def test_one_two_and_three_workers_give_the_same_data_weights_and_episodes(tmp_path):
    runs = {}
    for workers in (1, 2, 3):
        run = runs[workers] = tmp_path / f"workers_{workers}"
        w = ["--workers", str(workers)]
        stage_ok("collect_expert.py", "--run-dir", run, "--expert", "planner", "--phases", "eval", "record", *w)
        stage_ok("train_teacher.py", "--run-dir", run, *w)
        stage_ok("train_student.py", "--run-dir", run, "--validation-episodes", "4", *w)
        stage_ok("evaluate.py", "--run-dir", run, "--policies", "expert", "teacher", "rgb_single_infonce", *w)
    one = runs[1]
    for workers in (2, 3):
        other = runs[workers]
        assert files_of(one / "data") == files_of(other / "data"), f"the recording differs with {workers} workers"
        assert (one / "expert_eval.json").read_text() == (other / "expert_eval.json").read_text()
        assert files_of(one / "dagger") == files_of(other / "dagger"), f"the DAgger rounds differ with {workers} workers"
        for checkpoint in ("teacher.pt", "rgb_single_infonce.pt"):
            a, b = weights(one / checkpoint), weights(other / checkpoint)
            assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), f"{checkpoint}, {workers} workers"
        validation = [json.loads((run / "rgb_single_infonce_metrics.json").read_text())["validation"] for run in (one, other)]
        assert validation[0] == validation[1]
        assert (one / "eval" / "episodes.csv").read_bytes() == (other / "eval" / "episodes.csv").read_bytes()
