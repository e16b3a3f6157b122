"""The encoders and the quad-split teacher, and train_teacher.py through its CLI."""
import json
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from common.dagger import TEACHER_SEED_BASE, dagger_episode_options, dagger_rollout
from common.dataset import EpisodeDataset
from common.encoders import (ENCODERS, IMAGENET_MEAN, IMAGENET_STD, EfficientNetLite0, efficientnet_lite0_weights,
                             load_efficientnet_lite0, make_encoder, resnet18, resnet50)
from common.env import NavEnv, step_pose
from common.expert import PlannerExpert
from common.geometry import GoalMotion, Layout
from common.probe import TARGETS, probe_targets, r2_scores, ridge_fit
from common.student import preprocess_frames
from common.policy_parts import join_quads, preprocess_goal, split_quads
from common.teacher import (TeacherPolicy, TeacherStream, TorchTeacherStream, load_teacher, preprocess_omni_depth,
                            teacher_goals)
from common.world import CameraModel, split_omni
from stages import run_stage

ROOT = Path(__file__).resolve().parents[1]


def torchvision_resnet_keys(blocks, bottleneck):
    """torchvision's ResNet state_dict keys, written out from its published layout."""
    bn = ["weight", "bias", "running_mean", "running_var", "num_batches_tracked"]
    keys = ["conv1.weight"] + [f"bn1.{s}" for s in bn]
    convs = 3 if bottleneck else 2
    for layer, n in enumerate(blocks, start=1):
        for b in range(n):
            prefix = f"layer{layer}.{b}"
            for c in range(1, convs + 1):
                keys += [f"{prefix}.conv{c}.weight"] + [f"{prefix}.bn{c}.{s}" for s in bn]
            if b == 0 and (layer > 1 or bottleneck):
                keys += [f"{prefix}.downsample.0.weight"] + [f"{prefix}.downsample.1.{s}" for s in bn]
    return keys + ["fc.weight", "fc.bias"]


def test_resnets_match_torchvision_keys_and_parameter_counts():
    r18, r50 = resnet18(3, 1000), resnet50(3, 1000)
    assert list(r18.state_dict()) == torchvision_resnet_keys([2, 2, 2, 2], bottleneck=False)
    assert list(r50.state_dict()) == torchvision_resnet_keys([3, 4, 6, 3], bottleneck=True)
    assert sum(p.numel() for p in r18.parameters()) == 11_689_512  # torchvision's published 11.7M
    assert sum(p.numel() for p in r50.parameters()) == 25_557_032  # and 25.6M


@pytest.mark.parametrize("name", ENCODERS)
@pytest.mark.parametrize("channels", [1, 3])
def test_encoder_output_shapes(name, channels):
    encoder = make_encoder(name, channels).eval()
    out = encoder(torch.randn(3, channels, 48, 96))
    assert out.shape == (3, encoder.out_dim) and torch.isfinite(out).all()


def test_pretrained_rgb_weights_load_into_a_depth_encoder(tmp_path):
    torch.manual_seed(0)
    rgb = resnet18(3, 1000)
    torch.save(rgb.state_dict(), tmp_path / "resnet18.pth")
    depth = make_encoder("resnet18", 1, pretrained=tmp_path / "resnet18.pth")
    torch.testing.assert_close(depth.conv1.weight, rgb.conv1.weight.sum(1, keepdim=True))
    torch.testing.assert_close(depth.layer4[1].conv2.weight, rgb.layer4[1].conv2.weight)
    grey = torch.rand(2, 1, 64, 64)  # a grey image: the depth net answers as the RGB net does
    rgb.fc = torch.nn.Identity()
    torch.testing.assert_close(depth.eval()(grey), rgb.eval()(grey.expand(-1, 3, -1, -1)), atol=1e-4, rtol=1e-4)
    with pytest.raises(FileNotFoundError, match="nothing.pth"):
        make_encoder("resnet18", 1, pretrained=tmp_path / "nothing.pth")
    with pytest.raises(ValueError, match="'vit'"):
        make_encoder("vit", 1)


def photograph(name: str) -> np.ndarray:
    """A CC0 photograph from scikit-image's sample data (tests/data), 224x224 RGB uint8."""
    import cv2
    return np.ascontiguousarray(cv2.imread(str(ROOT / "tests" / "data" / f"{name}.jpg"))[:, :, ::-1])


def test_packaged_efficientnet_lite0_weights_are_imagenets():
    """The wheel's weights, through the pipeline's own RGB preprocessing, classify two photographs as
    their ImageNet classes (285 Egyptian cat, 967 espresso)."""
    torch.set_num_threads(2)
    model = EfficientNetLite0(num_classes=1000)
    load_efficientnet_lite0(model, efficientnet_lite0_weights())
    frames = np.stack([photograph("chelsea"), photograph("coffee")])[:, None, None]  # (B, T=1, V=1, 224, 224, 3)
    with torch.no_grad():
        probabilities = model.eval()(preprocess_frames(frames, "rgb", 6.0)[:, 0]).softmax(dim=1)  # (B, 1000)
    assert probabilities.argmax(dim=1).tolist() == [285, 967]
    assert (probabilities.max(dim=1).values > 0.5).all(), probabilities.max(dim=1).values


@pytest.mark.parametrize("height, width", [(224, 224), (32, 64), (17, 30)])
def test_efficientnet_lite0_equals_the_reference_implementation(height, width):
    """Against efficientnet_lite_pytorch (the package whose parameter names ours keeps) on the same
    weights: the same keys and logits, at ImageNet's size and at the small views (its SAME padding
    computed for that size, ours from the input), odd sizes included."""
    from efficientnet_lite_pytorch import EfficientNet
    torch.set_num_threads(2)
    reference = EfficientNet.from_pretrained("efficientnet-lite0", weights_path=str(efficientnet_lite0_weights()),
                                             image_size=(height, width)).eval()
    ours = EfficientNetLite0(num_classes=1000)
    load_efficientnet_lite0(ours, efficientnet_lite0_weights())
    assert list(ours.state_dict()) == list(reference.state_dict())
    pixels = torch.rand(2, 3, height, width)  # [0, 1]
    imagenet = (pixels - IMAGENET_MEAN[:, None, None]) / IMAGENET_STD[:, None, None]  # what the pipeline feeds ours
    with torch.no_grad():
        torch.testing.assert_close(ours.eval()(imagenet), reference((255 * pixels - 127) / 128), atol=1e-4, rtol=1e-4)


def test_efficientnet_lite0_depth_stem_sees_a_depth_image_as_a_grey_photograph():
    """The 1-channel stem (RGB filters summed): a depth image d in [0, 1] gives the features the RGB
    network gives the grey image of brightness d; every other weight is the packaged one."""
    torch.set_num_threads(2)
    depth = make_encoder("efficientnet-lite0", 1, pretrained=efficientnet_lite0_weights()).eval()
    rgb = make_encoder("efficientnet-lite0", 3, pretrained=efficientnet_lite0_weights()).eval()
    packaged = torch.load(efficientnet_lite0_weights(), weights_only=True)
    torch.testing.assert_close(depth._conv_stem.weight, packaged["_conv_stem.weight"].sum(1, keepdim=True))
    assert torch.equal(depth._blocks[9]._depthwise_conv.weight, packaged["_blocks.9._depthwise_conv.weight"])
    d = torch.rand(2, 1, 32, 64)
    grey = (d.expand(-1, 3, -1, -1) - IMAGENET_MEAN[:, None, None]) / IMAGENET_STD[:, None, None]
    with torch.no_grad():
        torch.testing.assert_close(depth(d), rgb(grey), atol=1e-4, rtol=1e-4)


def test_quad_split_and_join_are_exact_and_follow_camera_order():
    omni = torch.randn(2, 1, 6, 40)
    quads = split_quads(omni)
    assert quads.shape == (8, 1, 6, 10)
    torch.testing.assert_close(join_quads(quads), omni, rtol=0, atol=0)
    views = split_omni(omni[1, 0].numpy())  # the world's numpy split, (4, 6, 10)
    for k in range(4):
        np.testing.assert_array_equal(quads[4 + k, 0].numpy(), views[k])


def test_preprocessing_scales_depth_and_goal():
    depth = np.array([[0.0, 3.0, 6.0, 9.0]], np.float32)
    np.testing.assert_allclose(preprocess_omni_depth(depth, 6.0).numpy(), [[[[0.0, 0.5, 1.0, 1.0]]]])
    np.testing.assert_allclose(preprocess_goal([2.0, -4.0]).numpy(), [[0.5, -1.0]])


def test_checkpoint_round_trip_reproduces_outputs_exactly(tmp_path):
    from train_teacher import Args, save_teacher
    torch.manual_seed(0)
    args = Args(z_dim=48, goal_dim=8, hidden=16)
    model = TeacherPolicy(args.encoder, args.z_dim, args.goal_dim, args.hidden)
    optimizer = torch.optim.Adam(model.parameters())
    model(torch.rand(4, 1, 16, 64), torch.randn(4, 1, 2))  # a training-mode pass moves the BN statistics
    model.eval()
    save_teacher(tmp_path / "teacher.pt", model, optimizer, args, {"image_width": 16}, {"epochs_done": 1}, {})
    loaded = load_teacher(tmp_path / "teacher.pt")
    depth, goal = torch.rand(3, 1, 16, 64), torch.randn(3, 1, 2)
    with torch.no_grad():
        (a1, z1), (a2, z2) = model(depth, goal), loaded(depth, goal)
    torch.testing.assert_close(a1, a2, rtol=0, atol=0)
    torch.testing.assert_close(z1, z2, rtol=0, atol=0)


def test_teacher_overfits_a_tiny_batch():
    torch.manual_seed(0)
    model = TeacherPolicy("small_cnn", z_dim=32, goal_dim=8, hidden=32)
    depth, goal, action = torch.rand(8, 1, 16, 64), torch.randn(8, 1, 2), torch.rand(8, 3) * 1.6 - 0.8
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(150):
        loss = torch.nn.functional.mse_loss(model(depth, goal)[0], action)
        first = first if first is not None else loss.item()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert loss.item() < first / 10


@pytest.fixture(scope="module")
def run_dir(recorded_run):
    return recorded_run  # conftest's shared planner recording, copied: the teacher tests train here


def train(run, *extra):
    return run_stage("train_teacher.py", "--run-dir", run, *extra)


def test_cli_trains_resumes_and_round_trips(run_dir):
    out = train(run_dir, "--dagger-rounds", "0")  # offline epochs only: --resume adds one more
    assert out.returncode == 0, out.stderr[-2000:]
    metrics = json.loads((run_dir / "teacher_metrics.json").read_text())
    assert metrics["ae_train"] >= 0 and metrics["ae_test"] >= 0 and len(metrics["history"]) == 2
    teacher = load_teacher(run_dir / "teacher.pt")
    action, z = teacher(torch.rand(3, 1, 16, 128), torch.randn(3, teacher.goal_history, 2))
    assert action.shape == (3, 3) and z.shape == (3, 64)
    out = train(run_dir, "--resume", "--epochs", "3", "--dagger-rounds", "0")  # one more epoch after the two done
    assert out.returncode == 0, out.stderr[-2000:]
    metrics = json.loads((run_dir / "teacher_metrics.json").read_text())
    assert [row["phase"] for row in metrics["history"]] == ["epoch 0", "epoch 1", "epoch 2"]
    phases = metrics["seconds_by_phase"]  # this run's: the resumed epoch's steps, not the two before
    assert phases["training_steps"] == metrics["history"][2]["train_seconds"] and phases["other"] >= 0


def test_cli_trains_an_imagenet_initialized_depth_teacher(run_dir, tmp_path):
    """--encoder efficientnet-lite0 for the teacher: the packaged weights, the stem summed to one channel."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "data").symlink_to(run_dir / "data")
    out = train(run, "--encoder", "efficientnet-lite0", "--epochs", "1", "--dagger-rounds", "0", "--probe-tuples", "0")
    assert out.returncode == 0, out.stderr[-2000:]
    teacher = load_teacher(run / "teacher.pt")
    packaged = torch.load(efficientnet_lite0_weights(), weights_only=True)
    assert teacher.encoder._conv_stem.weight.shape == (32, 1, 3, 3)
    # one epoch at lr 1e-3 moves the filters, but they stay the packaged ones' neighbours, not a random start's
    trained, start = teacher.encoder._conv_stem.weight.detach(), packaged["_conv_stem.weight"].sum(1, keepdim=True)
    assert torch.nn.functional.cosine_similarity(trained.flatten(), start.flatten(), dim=0) > 0.9


def test_cli_goal_history_dagger_validation_and_probe(run_dir, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "data").symlink_to(run_dir / "data")
    wall_started = time.monotonic()
    out = train(run, "--goal-history", "3", "--dagger-rounds", "2", "--dagger-episodes", "2", "--validation-episodes", "4",
                "--probe-tuples", "40")
    wall_seconds = time.monotonic() - wall_started  # the process's whole life: the stage's phases fit within it
    assert out.returncode == 0, out.stderr[-2000:]
    metrics = json.loads((run / "teacher_metrics.json").read_text())
    assert load_teacher(run / "teacher.pt").goal_history == 3 and metrics["goal_history"] == 3
    assert [d["round"] for d in metrics["dagger"]] == [0, 1] and [d["beta"] for d in metrics["dagger"]] == [0.5, 0.25]
    rounds = [EpisodeDataset(run / "dagger" / "teacher" / f"round_{k}") for k in range(2)]
    assert [sum(d["tuples_added"] for d in metrics["dagger"][:k + 1]) for k in range(2)] == \
        [sum(len(r) for r in rounds[:k + 1]) for k in range(2)]
    assert metrics["dagger"][1]["aggregate_tuples"] == len(EpisodeDataset(run / "data" / "train")) + sum(map(len, rounds))
    phases = metrics["seconds_by_phase"]  # disjoint phases within the stage, each of them timed
    assert all(phases[k] > 0 for k in ("training_steps", "dagger_rollouts", "validation", "probe")) and phases["other"] >= 0
    assert phases["dagger_rollouts"] == sum(d["rollout_seconds"] for d in metrics["dagger"])
    assert phases["training_steps"] == pytest.approx(sum(h["train_seconds"] for h in metrics["history"]))
    assert sum(phases.values()) == pytest.approx(metrics["stage_seconds"]) and metrics["stage_seconds"] < wall_seconds
    v = metrics["validation"]
    assert v["episodes"] == 4 and v["by_goal_mode"]["static"]["n"] == v["by_goal_mode"]["circle"]["n"] == 2
    assert sum(b["n"] for b in v["by_density"].values()) == 4
    assert abs(v["success_rate"] + v["collision_rate"] + v["timeout_rate"] - 1) < 1e-9
    assert set(metrics["probe"]) == {"z1", "goal only"} and set(metrics["probe"]["z1"]["r2"]) == set(TARGETS)
    assert json.loads((run / "config_train_teacher.json").read_text())["goal_history"] == 3
    out = train(run, "--resume", "--goal-history", "2")
    assert out.returncode == 2 and "goal_history = 3 there, 2 asked" in out.stderr and "Traceback" not in out.stderr
    out = train(run, "--goal-history", "0")
    assert out.returncode == 2 and "--goal-history 0" in out.stderr and "Traceback" not in out.stderr


def test_a_teacher_with_the_old_goal_input_is_refused_by_name(run_dir, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "data").symlink_to(run_dir / "data")
    assert train(run, "--validation-episodes", "0", "--probe-tuples", "0").returncode == 0
    ckpt = torch.load(run / "teacher.pt", weights_only=True)
    del ckpt["model_args"]["goal_history"]  # as written before the goal history existed
    torch.save(ckpt, run / "teacher.pt")
    with pytest.raises(ValueError, match=r"old goal input \(one goal position, \(B, 2\).*\(B, K, 2\)"):
        load_teacher(run / "teacher.pt")
    for script, extra in (("train_student.py", []), ("evaluate.py", ["--policies", "teacher"])):
        out = run_stage(script, "--run-dir", run, *extra)
        assert out.returncode == 2 and "old goal input" in out.stderr and "Traceback" not in out.stderr, script


def test_goal_history_input_matches_a_hand_built_sequence():
    goal_local = np.arange(20, dtype=np.float32).reshape(10, 2)  # two episodes: tuples 0-3 and 4-9
    episode_start = np.array([0] * 4 + [4] * 6)
    g = goal_local / 4.0  # preprocess_goal's scale
    expected = np.stack([[g[0], g[0], g[0]], [g[0], g[1], g[2]], [g[4], g[4], g[5]], [g[7], g[8], g[9]]])
    np.testing.assert_allclose(teacher_goals(goal_local, episode_start, [0, 2, 5, 9], 3).numpy(), expected)

    class Recorder(TeacherStream):  # the closed-loop history, step by step, as a robot would build it
        def run(self, omni, goals):
            self.seen.append(goals[0].copy())
            return np.zeros(3)
    stream = Recorder(3, 6.0)
    stream.seen = []
    depth = np.ones((4, 4, 8), np.float32)
    for episode in (range(0, 4), range(4, 10)):
        stream.reset()
        for t in episode:
            stream.act(None, depth, goal_local[t])
    np.testing.assert_allclose(np.stack(stream.seen), teacher_goals(goal_local, episode_start, np.arange(10), 3).numpy())
    with pytest.raises(ValueError, match=r"goals \(B, 3, 2\)"):
        TeacherPolicy("small_cnn", 16, 8, 16, goal_history=3)(torch.rand(2, 1, 16, 64), torch.rand(2, 2))


def test_teacher_dagger_labels_are_the_experts_actions_at_the_visited_states():
    torch.manual_seed(0)
    camera = CameraModel(32, 16)
    env = NavEnv(obs_mode="images", camera=camera, max_steps=25)
    policy = TorchTeacherStream(TeacherPolicy("small_cnn", 16, 8, 16, goal_history=3), camera.max_depth)
    arrays, result = dagger_rollout(env, PlannerExpert(), policy, dagger_episode_options(TEACHER_SEED_BASE, 0, 1),
                                    beta=0.3, seed=7)
    env.close()
    assert result["steps"] == len(arrays["action"]) and 0 < result["policy_steps"] < result["steps"]
    reference = PlannerExpert()  # a fresh expert, asked again at every recorded pose
    reference.reset(env.layout)
    for t in range(result["steps"]):
        pose, goal = arrays["pose"][t], arrays["goal_world"][t]
        np.testing.assert_allclose(arrays["action"][t], reference.act(arrays["state"][t], pose, goal), atol=1e-6)
        if t + 1 < result["steps"]:  # the visited states follow the executed (mixed) actions
            np.testing.assert_allclose(arrays["pose"][t + 1], step_pose(pose, arrays["executed_action"][t], 0.1), atol=1e-4)
    driven = np.any(np.abs(arrays["executed_action"] - arrays["action"]) > 1e-6, axis=1)
    assert driven.sum() == result["policy_steps"]


def test_ridge_probe_against_least_squares_and_sklearn():
    from sklearn.linear_model import Ridge
    from sklearn.metrics import r2_score
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 4)) * [1, 2, 3, 4] + 5
    y = x @ rng.normal(size=(4, 2)) + rng.normal(size=(50, 2)) * 0.1 + [1, -2]
    design = np.c_[x, np.ones(50)]  # the unpenalized limit: ordinary least squares with an intercept
    np.testing.assert_allclose(ridge_fit(x, y, 1e-10)(x), design @ np.linalg.lstsq(design, y, rcond=None)[0], atol=1e-8)
    xs = (x - x.mean(0)) / (x.std(0) + 1e-8)
    np.testing.assert_allclose(ridge_fit(x, y, 10.0)(x), Ridge(alpha=10.0).fit(xs, y).predict(xs), atol=1e-8)
    pred = ridge_fit(x, y, 10.0)(x)
    np.testing.assert_allclose(r2_scores(y, pred), r2_score(y, pred, multioutput="raw_values"), atol=1e-12)


def test_probe_targets_on_a_hand_built_layout():
    layout = Layout(seed=0, density=0.05, cylinders=np.array([[1.0, 0.0, 0.2, 0.5]]), boxes=np.zeros((0, 6)),
                    start=np.zeros(3), goal=GoalMotion((-1.0, -1.0)))
    facing_it, facing_left = probe_targets(layout, [[0.0, 0.0, 0.0], [0.0, 0.0, np.pi / 2]])
    # free distances front, left, back, right: the cylinder's near side at 0.8 m, the walls at 2 m
    np.testing.assert_allclose(facing_it[:4], [0.8, 2.0, 2.0, 2.0], atol=1e-9)
    np.testing.assert_allclose(facing_it[4:], [1.0, 0.0, 0.8], atol=1e-9)  # nearest: straight ahead, 0.8 m
    np.testing.assert_allclose(facing_left[:4], [2.0, 2.0, 2.0, 0.8], atol=1e-9)  # now on the right
    np.testing.assert_allclose(facing_left[4:], [0.0, -1.0, 0.8], atol=1e-9)
    near_wall = probe_targets(layout, [[-1.7, 1.0, 0.0]])[0]  # the west wall (0.3 m) is nearer than the cylinder
    np.testing.assert_allclose(near_wall[4:], [-1.0, 0.0, 0.3], atol=1e-9)


def test_bad_inputs_are_named(run_dir, tmp_path):
    out = train(tmp_path / "empty")
    assert out.returncode != 0 and "meta.json" in out.stderr
    assert train(run_dir).returncode == 0
    last = run_dir / "teacher_last.pt"
    ckpt = torch.load(last, weights_only=True)
    ckpt["dataset"]["image_width"] = 999
    torch.save(ckpt, last)
    before = (run_dir / "teacher.pt").read_bytes()
    out = train(run_dir, "--resume", "--epochs", "3")
    assert out.returncode != 0 and "image_width" in out.stderr and "999" in out.stderr
    assert (run_dir / "teacher.pt").read_bytes() == before  # nothing overwritten
    (tmp_path / "broken.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="broken.pt"):
        load_teacher(tmp_path / "broken.pt")
