"""The distillation's wiring: the z1 row a student sample is aligned with is the frozen teacher's
embedding of that same tuple, in the offline data and after concat_tuples joins the DAgger rounds
(a row shifted by one fails the check, shown), and training with InfoNCE leaves the student's z2
closer to z1 than its --kd none twin's."""
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from common.dataset import EpisodeDataset, camera_from_meta
from common.student import load_student
from common.teacher import load_teacher, preprocess_omni_depth, teacher_goals
from common.student_data import concat_tuples, load_tuples, make_batch, sample_batches, teacher_embeddings
from stages import stage_ok

ROOT = Path(__file__).resolve().parents[1]


def train(script, run, *extra):
    return stage_ok(script, "--run-dir", run, *extra, timeout=600)


@pytest.fixture(scope="module")
def run_dir(recorded_run):
    train("train_teacher.py", recorded_run)
    # One DAgger round of a distilled student: its round directory is what the join below reads.
    train("train_student.py", recorded_run, "--name", "wired", "--dagger-rounds", "1")
    return recorded_run


@torch.no_grad()
def fresh_z1(teacher, data: EpisodeDataset, i: int, max_depth: float) -> torch.Tensor:
    """The teacher run afresh on tuple i alone: its omni depth and its last K goals -> (z,)."""
    depth = preprocess_omni_depth(data.omni_depth(i)[None], max_depth)  # (1, 1, H, 4W)
    goals = teacher_goals(data.goal_local, data.tuple_episode_start, np.array([i]), teacher.goal_history)  # (1, K, 2)
    return teacher.embed(depth, goals)[0]


def test_z1_rows_are_the_teachers_embedding_of_the_same_tuple_offline_and_after_the_dagger_join(run_dir):
    teacher = load_teacher(run_dir / "teacher.pt")
    train_data = EpisodeDataset(run_dir / "data" / "train")
    rounds = EpisodeDataset(run_dir / "dagger" / "wired" / "round_0")
    max_depth = camera_from_meta(train_data.meta)["max_depth"]
    offline = load_tuples(train_data, "rgb", "single")
    offline["z_teacher"] = teacher_embeddings(teacher, train_data, max_depth)
    dagger = load_tuples(rounds, "rgb", "single")
    dagger["z_teacher"] = teacher_embeddings(teacher, rounds, max_depth)
    joined = concat_tuples([offline, dagger])
    n_offline = len(offline["action"])
    assert len(joined["action"]) == n_offline + len(rounds) and len(rounds) > 0
    rng = np.random.default_rng(0)
    batches = sample_batches(joined["appearance"], 8, 64, False, rng)
    checked = {"offline": 0, "dagger": 0}
    shifted_mismatch = 0
    for idx, slot in batches:
        _, goals, action, z = make_batch(joined, idx, 5, "rgb", max_depth, "cpu", None, slot)
        for row, i in enumerate(idx):
            data, local = (train_data, i) if i < n_offline else (rounds, i - n_offline)
            expected = fresh_z1(teacher, data, int(local), max_depth)
            torch.testing.assert_close(z[row], expected, rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(action[row], torch.from_numpy(data.action[int(local)]))
            checked["offline" if i < n_offline else "dagger"] += 1
            # The same check on the next tuple's row (what a shifted index would hand the loss) fails.
            if local + 1 < len(data):
                wrong = torch.from_numpy(joined["z_teacher"][i + 1])
                shifted_mismatch += not torch.allclose(wrong, expected, rtol=1e-4, atol=1e-5)
    assert checked["offline"] > 10 and checked["dagger"] > 5, checked
    assert shifted_mismatch >= 0.9 * (checked["offline"] + checked["dagger"] - len(batches))  # shifted rows differ
    # The goals a window sees end at the tuple's own goal, in the joined episode offsets too.
    i = int(n_offline + rounds.starts[-1])  # the first tuple of the last DAgger episode
    _, goals, _, _ = make_batch(joined, np.array([i]), 5, "rgb", max_depth)
    own = torch.from_numpy(rounds.goal_local[int(rounds.starts[-1])]) / 4.0
    torch.testing.assert_close(goals[0], own.expand(5, 2))  # padded with its own first step, never the round before


def test_infonce_leaves_z2_closer_to_z1_than_imitation_only(run_dir):
    """Trained alike on the same smoke data (all its tuples, a few epochs, no DAgger), the distilled
    student's z2 is aligned with the teacher's z1 (mean cosine over the training tuples) and its twin's is not.
    (Smoke training is too short for tuple-specific retrieval: the cosine to a neighbouring tuple's z1 is the
    same; the alignment top-1 of evaluate.py measures that on the cpu preset.)"""
    common = ["--max-train-samples", "0", "--epochs", "4", "--dagger-rounds", "0"]
    train("train_student.py", run_dir, "--name", "aligned", *common)
    train("train_student.py", run_dir, "--name", "unaligned", "--kd", "none", *common)
    teacher = load_teacher(run_dir / "teacher.pt")
    data = EpisodeDataset(run_dir / "data" / "train")
    max_depth = camera_from_meta(data.meta)["max_depth"]
    tuples = load_tuples(data, "rgb", "single")
    z1 = torch.from_numpy(teacher_embeddings(teacher, data, max_depth))
    cosines = {}
    for name in ("aligned", "unaligned"):
        student, _ = load_student(run_dir / f"{name}.pt")
        with torch.no_grad():
            frames, goals, _, _ = make_batch(tuples, np.arange(len(data)), student.window, "rgb", max_depth)
            _, z2 = student(frames, goals)
        matched = F.cosine_similarity(z1, z2, dim=1)  # each tuple's own pair
        cosines[name] = (matched.mean().item(),)
    aligned, unaligned = cosines["aligned"], cosines["unaligned"]
    assert aligned[0] > unaligned[0] + 0.1, cosines  # measured: 0.14 against -0.06
