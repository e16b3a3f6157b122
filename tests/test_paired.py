"""Paired appearances and scene-aware distillation: the recording against fresh renders, the losses
against loops written out pair by pair, the batch sampler's structure, every new flag on the CLI."""
import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from collect_expert import record_episode_options
from common.dataset import EpisodeDataset, complete_episodes, depth_to_mm
from common.geometry import make_layout
from common.losses import action_loss
from common.scenes import TEST_SCENES, TRAIN_SCENES, appearance_pool, episode_appearances, validation_appearances
from common.world import CameraModel, World
from common.student_data import appearance_code, sample_batches
from train_student import contrastive_masks, info_nce, near_pairs
from stages import run_stage

ROOT = Path(__file__).resolve().parents[1]


def stage(script, *argv):
    return run_stage(script, *argv, timeout=600)


# ------------------------------------------------------------------------------------------------
# Pools and which appearances an episode gets.
# ------------------------------------------------------------------------------------------------
def test_the_cpu_presets_recording_draws_its_looks_from_the_training_range_only():
    """The cpu default (docs/experiments/default_choice.md): 64 training looks, the four named first, each pose in
    two; none a validation look (the comparisons' choice was made on those) or a held-out one."""
    import collect_expert
    from common.cli import parse_args
    args = parse_args(collect_expert.Args, collect_expert.PRESETS, ["--preset", "cpu"])
    pool = appearance_pool(args.train_appearances)
    assert (len(pool), args.appearances_per_episode, pool[:4]) == (64, 2, list(TRAIN_SCENES))
    assert not set(pool) & (set(validation_appearances(400)) | set(TEST_SCENES))
    assert all(int(s.split("-")[1]) < 400_000 for s in pool[4:])  # the training range of procedural looks


def test_pools_and_episode_appearances():
    assert appearance_pool("named") == list(TRAIN_SCENES)
    assert appearance_pool("named:1") == ["lab"]
    assert appearance_pool("named+proc:3")[4:] == ["proc-0", "proc-1", "proc-2"]
    assert appearance_pool("lab,proc-7") == ["lab", "proc-7"]
    pool = appearance_pool("named+proc:12")
    for index in range(50):
        chosen = episode_appearances(pool, index, 3)
        assert chosen == episode_appearances(pool, index, 3)  # a pure function
        assert len(set(chosen)) == 3 and set(chosen) <= set(pool) and chosen[0] == pool[index % len(pool)]
    # K = 1 over the named scenes is the one-scene-per-layout recording of schema 1
    assert [episode_appearances(list(TRAIN_SCENES), i, 1)[0] for i in range(8)] == [list(TRAIN_SCENES)[i % 4] for i in range(8)]
    assert not set(validation_appearances(8)) & set(appearance_pool("named+proc:400000")[-3:])
    for bad, match in (("proc-600000", "held out"), ("proc-450000", "outside the training pool range"),
                       ("night", "held out"), ("lab,lab", "twice"), ("named:9", "not understood"), ("nonsense", "not understood")):
        with pytest.raises(ValueError, match=match):
            appearance_pool(bad)
    with pytest.raises(ValueError, match=r"\[1, 4\]"):
        episode_appearances(list(TRAIN_SCENES), 0, 5)
    for index in range(40):  # pools of any size give episode i the same layout, goal and density: only looks differ
        options = [record_episode_options("train", index, tuple(appearance_pool(spec))) for spec in ("named:1", "named", "named+proc:12")]
        assert all({k: v for k, v in o.items() if k != "scene"} == {k: v for k, v in options[0].items() if k != "scene"}
                   for o in options)


# ------------------------------------------------------------------------------------------------
# The losses and the batches.
# ------------------------------------------------------------------------------------------------
def test_action_losses_against_torch_norms():
    torch.manual_seed(0)
    predicted, expert = torch.randn(9, 3), torch.randn(9, 3)
    l2 = torch.stack([torch.linalg.norm(predicted[i] - expert[i]) for i in range(9)])
    torch.testing.assert_close(action_loss(predicted, expert, "l2"), l2.mean())
    torch.testing.assert_close(action_loss(predicted, expert, "l2", reduction="sum"), l2.sum())
    torch.testing.assert_close(action_loss(predicted, expert, "mse"), torch.nn.functional.mse_loss(predicted, expert))
    with pytest.raises(ValueError, match="huber"):
        action_loss(predicted, expert, "huber")


def _loop_info_nce(z1, z2, tau, positive, denominator):
    """The multi-positive InfoNCE written out pair by pair: row i averages -log p(p | i) over its positives p,
    p(j | i) = exp(cos(z1_i, z2_j) / tau) / sum over i's denominator."""
    rows = []
    for i in range(len(z1)):
        sims = [torch.nn.functional.cosine_similarity(z1[i], z2[j], dim=0) / tau for j in range(len(z2))]
        log_denominator = torch.logsumexp(torch.stack([sims[j] for j in range(len(z2)) if denominator[i][j]]), 0)
        rows.append(torch.stack([-(sims[p] - log_denominator) for p in range(len(z2)) if positive[i][p]]).mean())
    return torch.stack(rows).mean()


@pytest.mark.parametrize("positives", ["diagonal", "pose"])
@pytest.mark.parametrize("negatives", ["all", "same-appearance"])
def test_scene_aware_info_nce_against_a_loop(positives, negatives):
    torch.manual_seed(0)
    b = 12
    z1, z2 = torch.randn(b, 16, dtype=torch.float64), torch.randn(b, 16, dtype=torch.float64)
    pose = torch.tensor([[0.1 * (i % 6), 0.0, 0.0] for i in range(b)], dtype=torch.float64)  # 0.1 m apart in pairs
    layout = torch.tensor([i // 6 for i in range(b)])  # two layouts
    appearance = torch.tensor([i % 3 for i in range(b)])  # three looks
    exclude, positive = contrastive_masks(pose, layout, appearance, 0.15, positives, negatives)
    near = near_pairs(pose, layout, 0.15).numpy()
    same_look = (appearance[:, None] == appearance[None, :]).numpy()
    eye = np.eye(b, dtype=bool)
    pos = eye | (near if positives == "pose" else False)
    # the denominator, from the definitions: the positives, plus every other sample allowed as a negative
    allowed = ~near if positives == "diagonal" else np.ones((b, b), bool)
    if negatives == "same-appearance":
        allowed = allowed & same_look
    denominator = pos | allowed
    expected = _loop_info_nce(z1, z2, 0.1, pos, denominator)
    torch.testing.assert_close(info_nce(z1, z2, 0.1, exclude, positive), expected)
    if (positives, negatives) == ("diagonal", "all"):  # the paper's form is unchanged: masked cross-entropy
        logits = torch.nn.functional.normalize(z1, dim=1) @ torch.nn.functional.normalize(z2, dim=1).T / 0.1
        torch.testing.assert_close(info_nce(z1, z2, 0.1, exclude),
                                   torch.nn.functional.cross_entropy(logits.masked_fill(exclude, float("-inf")),
                                                                     torch.arange(b)))


def test_batches_pair_appearances_and_keep_one_look_per_batch():
    rng = np.random.default_rng(0)
    codes = np.array([appearance_code(s) for s in appearance_pool("named+proc:4")])
    appearance = np.stack([rng.choice(codes, 2, replace=False) for _ in range(300)])  # (300, 2): K = 2
    batches = sample_batches(appearance, 16, 600, same_appearance=False, rng=np.random.default_rng(1))
    assert len(batches) == 600 // 16
    for idx, slot in batches:
        half = len(idx) // 2
        np.testing.assert_array_equal(idx[:half], idx[half:])  # the same tuples ...
        assert (slot[:half] != slot[half:]).all()  # ... under their other appearance
    primaries = np.concatenate([idx[:len(idx) // 2] * 2 + slot[:len(idx) // 2] for idx, slot in batches])
    assert len(np.unique(primaries)) == len(primaries)  # each (tuple, slot) once before any repeats
    for idx, slot in sample_batches(appearance, 16, 600, same_appearance=True, rng=np.random.default_rng(1)):
        half = len(idx) // 2
        assert len(np.unique(appearance[idx[:half], slot[:half]])) == 1  # one look among the primaries
    single = sample_batches(appearance[:, :1], 16, 300, same_appearance=False, rng=np.random.default_rng(2))
    assert all(len(idx) == 16 and (slot == 0).all() for idx, slot in single)  # K = 1: plain random batches
    assert len(np.unique(np.concatenate([idx for idx, _ in single]))) == 16 * len(single)


# ------------------------------------------------------------------------------------------------
# The recording and the stages on the smoke preset.
# ------------------------------------------------------------------------------------------------
PAIRED = ["--expert", "planner", "--phases", "record", "--train-appearances", "named+proc:2",
          "--appearances-per-episode", "3", "--train-tuples", "360", "--test-tuples", "20"]


@pytest.fixture(scope="module")
def paired_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("paired") / "run"
    out = stage("collect_expert.py", "--run-dir", str(run), *PAIRED)
    assert out.returncode == 0, out.stderr[-3000:]
    return run


def test_paired_recording_matches_fresh_renders(paired_run):
    data = EpisodeDataset(paired_run / "data" / "train")
    assert data.appearances_per_episode == 3 and data.meta["scenes"] == appearance_pool("named+proc:2")
    assert sum(e["info"]["length"] for e in data.episodes) * 3 >= 360  # the budget counts images
    camera = CameraModel(data.meta["image_width"], data.meta["image_height"])
    with World(camera) as world:
        for episode in data.episodes[:3]:
            info, scenes = episode["info"], data.episode_scenes(episode)
            assert scenes == episode_appearances(data.meta["scenes"], info["index"], 3) and scenes[0] == info["scene"]
            rgb = data.episode_rgb(episode)  # (T, 3, 4, H, W, 3)
            assert rgb.shape[:2] == (info["length"], 3)
            layout = make_layout(info["layout_seed"], info["density"], info["goal_mode"])
            for k, scene in enumerate(scenes):
                world.load(layout, scene)
                for t in (0, info["length"] - 1):
                    fresh_rgb, fresh_depth = world.render(episode["pose"][t])
                    np.testing.assert_array_equal(rgb[t, k], fresh_rgb, err_msg=f"{scene} step {t}")
                    np.testing.assert_array_equal(episode["depth_mm"][t], depth_to_mm(fresh_depth))  # one depth for all
            assert all(not np.array_equal(rgb[:, 0], rgb[:, k]) for k in (1, 2))  # the looks differ
    test = EpisodeDataset(paired_run / "data" / "test")
    assert test.appearances_per_episode == 1 and "rgb_paired" not in test.episodes[0]


def test_paired_recording_is_deterministic_and_resumes(paired_run, tmp_path):
    again = tmp_path / "again"
    shutil.copytree(paired_run / "data", again / "data")
    episodes = complete_episodes(again / "data" / "train")
    shutil.rmtree(episodes[1])  # lost: recorded again on the re-run
    (episodes[2] / "rgb_paired.npy").write_bytes(b"\x93NUMPY garbage")  # damaged: recorded again
    out = stage("collect_expert.py", "--run-dir", str(again), *PAIRED)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "damaged" in out.stdout
    a, b = complete_episodes(paired_run / "data" / "train"), complete_episodes(again / "data" / "train")
    assert sorted(a) == sorted(b)
    for i in a:
        for name in ("rgb", "rgb_paired", "depth_mm", "pose", "action"):
            np.testing.assert_array_equal(np.load(a[i] / f"{name}.npy"), np.load(b[i] / f"{name}.npy"), err_msg=f"{i} {name}")


def test_paired_bad_inputs(paired_run):
    meta = paired_run / "data" / "train" / "meta.json"
    before = meta.read_bytes()
    other_k = [a if a != "3" else "2" for a in PAIRED]
    out = stage("collect_expert.py", "--run-dir", str(paired_run), *other_k)
    assert out.returncode == 2 and "appearances_per_episode = 3" in out.stderr and "appearances_per_episode = 2" in out.stderr
    assert meta.read_bytes() == before
    out = stage("collect_expert.py", "--run-dir", str(paired_run / "new"), "--expert", "planner", "--phases", "record",
                "--appearances-per-episode", "5")
    assert out.returncode == 2 and "[1, 4]" in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert not (paired_run / "new").exists()  # refused before anything is written


@pytest.mark.parametrize("module, flags, match", [
    ("collect_expert", ["--train-appearances", "lab,proc-600000"], "held out"),
    ("collect_expert", ["--train-appearances", "proc-450000"], "training pool range"),
    ("collect_expert", ["--train-appearances", "named:2", "--appearances-per-episode", "3"], "[1, 2]"),
    ("train_student", ["--positives", "pose", "--negative-radius", "0"], "--negative-radius > 0"),
    ("train_student", ["--negatives", "other"], "same-appearance"),
    ("train_student", ["--action-loss", "huber"], "'l2', 'mse'"),
    ("train_teacher", ["--action-loss", "huber"], "'l2', 'mse'"),
])
def test_new_flags_refuse_bad_values_in_one_line(module, flags, match, capsys):
    stage_module = __import__(module)
    args = stage_module.parse_args(stage_module.Args, stage_module.PRESETS, ["--preset", "smoke", *flags])
    with pytest.raises(SystemExit) as exit_info:
        stage_module.check_args(args)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and match in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.slow
def test_stages_train_on_paired_data_with_every_new_flag(paired_run):
    gpu_path = ["--loader-workers", "2", "--precision", "bf16", "--channels-last"]  # as the paper preset, on the CPU
    out = stage("train_teacher.py", "--run-dir", str(paired_run), "--action-loss", "l2", *gpu_path)
    assert out.returncode == 0, out.stderr[-3000:]
    out = stage("train_student.py", "--run-dir", str(paired_run), "--positives", "pose", "--negatives", "same-appearance",
                "--action-loss", "l2", "--validation-episodes", "2", "--validation-appearances", "2", *gpu_path)
    assert out.returncode == 0, out.stderr[-3000:]
    metrics = json.loads((paired_run / "rgb_single_infonce_metrics.json").read_text())
    assert set(metrics["validation"]) == {"training_appearances", "validation_appearances"}
    assert metrics["validation"]["validation_appearances"]["scenes"] == validation_appearances(2)
    assert all(v["episodes"] == 2 and len(v["outcomes"]) == 2 for v in metrics["validation"].values())
    with open(paired_run / "rgb_single_infonce_log.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == list(range(metrics["total_steps"]))
    config = json.loads((paired_run / "config_rgb_single_infonce.json").read_text())
    start, end, last = config["lambda_con_start"], config["lambda_con_end"], metrics["total_steps"] - 1
    assert (start, end) == (0.9, 0.1)  # the paper's schedule
    for r in rows:  # the balance of Eq. 3, as logged, against lambda1's linear decay written out here
        lam = start + (end - start) * int(r["step"]) / last
        assert float(r["lambda_con"]) == pytest.approx(lam, abs=2e-6)
        assert float(r["weighted_con"]) == pytest.approx(lam * float(r["loss_con"]), abs=5e-6)
        assert float(r["loss"]) == pytest.approx(float(r["loss_act"]) + lam * float(r["loss_con"]), abs=2e-5)
    round_0 = EpisodeDataset(paired_run / "dagger" / "rgb_single_infonce" / "round_0")
    assert round_0.appearances_per_episode == 3 and round_0.episode_rgb(round_0.episodes[0]).shape[1] == 3
    out = stage("train_student.py", "--run-dir", str(paired_run), "--kd", "none", "--dagger-rounds", "0",
                "--negatives", "same-appearance", "--action-loss", "mse")
    assert out.returncode == 0, out.stderr[-3000:]
