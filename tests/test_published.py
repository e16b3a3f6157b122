"""The published comparisons of the paper's Table IV (train_student.py --method): FullGrad against its
definition written out, RoboSaGA's mixing and backgrounds, CL4Nav's NT-Xent against a loop pair by
pair and its paired augmentation, and each row end to end on the smoke preset through the CLI."""
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from common.saliency import (WithSaliency, background_image, background_pool, full_gradients,
                             fullgrad_map, normalize_maps, random_backgrounds, saliency_augment, saliency_mix,
                             visarl_loss)
from common.scenes import procedural_scene
from common.student import StudentPolicy, load_student
from common.published import annotation_clicks, nt_xent, paired_views, saliency_annotation, saliency_maps
from common.student_data import make_batch, planned_sequences
from stages import run_stage, stage_ok

ROOT = Path(__file__).resolve().parents[1]


class Tiny(nn.Module):
    """conv (bias) -> BatchNorm -> in-place ReLU -> conv (no bias) -> BatchNorm -> ReLU -> pool -> linear."""

    def __init__(self):
        super().__init__()
        self.conv1, self.bn1 = nn.Conv2d(3, 4, 3, padding=1), nn.BatchNorm2d(4)
        self.conv2, self.bn2 = nn.Conv2d(4, 5, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(5)
        self.fc = nn.Linear(5, 2)

    def forward(self, x):
        x = torch.relu_(self.bn1(self.conv1(x)))
        x = torch.relu(self.bn2(self.conv2(x)))
        return self.fc(x.mean(dim=(2, 3)))


def tiny_with_statistics() -> Tiny:
    torch.manual_seed(0)
    net = Tiny()
    with torch.no_grad():
        for _ in range(3):  # BatchNorm running statistics away from (0, 1), so the effective biases matter
            net(torch.randn(8, 3, 10, 12) * 2 + 1)
    return net


def test_fullgrad_is_its_definition_written_out_and_complete():
    net = tiny_with_statistics()
    x = torch.randn(3, 3, 10, 12)
    cam = fullgrad_map(net, x)
    assert net.training  # the mode it was in comes back
    # The same network written out by hand in eval mode, every bias layer's output kept.
    net.eval()
    xg = x.clone().requires_grad_(True)
    y1 = net.conv1(xg)
    y2 = F.batch_norm(y1, net.bn1.running_mean, net.bn1.running_var, net.bn1.weight, net.bn1.bias, False, 0.0, net.bn1.eps)
    y3 = net.conv2(torch.relu(y2))
    y4 = F.batch_norm(y3, net.bn2.running_mean, net.bn2.running_var, net.bn2.weight, net.bn2.bias, False, 0.0, net.bn2.eps)
    out = net.fc(torch.relu(y4).mean(dim=(2, 3)))
    gx, g1, g2, g4, gout = torch.autograd.grad(out.sum(), [xg, y1, y2, y4, out])

    def bn_bias(bn):
        return bn.bias - bn.running_mean * bn.weight / torch.sqrt(bn.running_var + bn.eps)

    terms = [g1 * net.conv1.bias.view(1, -1, 1, 1), g2 * bn_bias(net.bn1).view(1, -1, 1, 1),
             g4 * bn_bias(net.bn2).view(1, -1, 1, 1), gout * net.fc.bias]
    # Completeness: the output's sum is the input term plus every bias term (the network is piecewise linear).
    total, input_term, bias_terms = full_gradients(net, x)
    torch.testing.assert_close(total, out.sum().detach())
    torch.testing.assert_close((xg * gx).sum() + sum(t.sum() for t in terms), out.sum().detach(), rtol=1e-5, atol=1e-5)
    assert len(bias_terms) == 4  # conv1, bn1, bn2, fc: the bias-free conv2 has none
    for mine, theirs in zip(bias_terms, terms):
        torch.testing.assert_close(mine, theirs.detach())

    def post(t):  # RoboSaGA's _postProcess: |t| min-max rescaled over each sample
        t = t.abs()
        lo = t.reshape(len(t), -1).min(1).values.view(-1, 1, 1, 1)
        t = t - lo
        return t / (t.reshape(len(t), -1).max(1).values.view(-1, 1, 1, 1) + 1e-6)

    expected = post(gx * xg).sum(1, keepdim=True)
    for t in terms[:3]:  # the 4-D (convolutional) terms only
        expected = expected + F.interpolate(post(t).sum(1, keepdim=True), size=(10, 12), mode="bilinear",
                                            align_corners=True)
    torch.testing.assert_close(cam, expected.detach())
    # An in-place activation right after a layer does not change its term (the hook passes a copy on).
    assert (cam >= 0).all() and cam.shape == (3, 1, 10, 12)


def test_fullgrad_follows_what_the_network_looks_at():
    """A network that reads only the left half of the image: its map is larger there."""
    torch.manual_seed(1)
    net = nn.Sequential(nn.Conv2d(3, 4, 3, padding=1), nn.ReLU(), nn.Conv2d(4, 4, 3, padding=1), nn.ReLU())

    class LeftColumns(nn.Module):
        def forward(self, x):
            return net(x)[..., :12]  # features of the first 12 columns only

    cam = fullgrad_map(LeftColumns(), torch.rand(2, 3, 16, 32))
    assert cam[..., :10].mean() > 0 and cam[..., 16:].abs().max() == 0  # nothing beyond the receptive field


def test_saliency_mix_keeps_the_salient_pixels_and_replaces_the_rest():
    frames, backgrounds = torch.rand(2, 3, 8, 16), torch.rand(2, 3, 8, 16)
    raw = torch.zeros(2, 1, 8, 16)
    raw[:, :, :, :4] = 5.0  # salient on the left
    raw[:, :, :, 4:8] = 2.5
    maps = normalize_maps(raw, cap=1.0)
    mixed = saliency_mix(frames, maps, backgrounds)
    torch.testing.assert_close(mixed[..., :4], frames[..., :4])  # salient: the frame
    torch.testing.assert_close(mixed[..., 8:], backgrounds[..., 8:])  # not salient: the background
    torch.testing.assert_close(mixed[..., 4:8], 0.5 * frames[..., 4:8] + 0.5 * backgrounds[..., 4:8], atol=1e-5, rtol=0)
    capped = normalize_maps(raw, cap=0.8)
    assert capped.max().item() == pytest.approx(0.8) and capped.min().item() == 0.0
    torch.testing.assert_close(saliency_mix(frames, capped, backgrounds)[..., :4],
                               0.8 * frames[..., :4] + 0.2 * backgrounds[..., :4])


def test_backgrounds_are_fixed_per_index_distinct_and_never_a_scene_texture():
    a, b = background_image(0), background_image(1)
    assert np.array_equal(a, background_image(0)) and not np.array_equal(a, b)
    for seed in (0, 1, 600000):  # the same integers as procedural scenes: other images
        scene = procedural_scene(seed)
        assert not any(np.array_equal(a, t.image(128)) for t in (scene.floor, scene.wall, *scene.obstacles))
    pool = background_pool(4, 32, 64)
    assert pool.shape == (4, 3, 32, 64) and 0 <= pool.min() and pool.max() <= 1
    drawn = random_backgrounds(pool, 16, torch.Generator().manual_seed(0))
    assert drawn.shape == (16, 3, 32, 64) and 0 <= drawn.min() and drawn.max() <= 1
    # A plain grey background stays plain under any rotation (border pixels repeated), shifted by at most 0.1.
    grey = torch.full((1, 3, 32, 64), 0.5)
    shifted = random_backgrounds(grey, 32, torch.Generator().manual_seed(0))
    spread = shifted.amax(dim=(1, 2, 3)) - shifted.amin(dim=(1, 2, 3))
    assert spread.max() < 1e-5 and (shifted[:, 0, 0, 0] - 0.5).abs().max() <= 0.1 + 1e-6
    assert (shifted[:, 0, 0, 0] - 0.5).abs().max() > 0.02  # and they do shift
    # A rotation by a random angle moves a pattern: an image with a bright left half is not left alone.
    half = torch.zeros(1, 3, 32, 64)
    half[..., :32] = 1.0
    turned = random_backgrounds(half, 8, torch.Generator().manual_seed(3))
    assert (turned[..., :32].mean(dim=(1, 2, 3)) < 0.9).any()


def test_saliency_augment_changes_only_the_first_share_of_frames():
    torch.manual_seed(0)
    encoder = StudentPolicy("rgb", "single", "small_cnn", 32, 8, 16, 5).encoder
    frames = torch.randn(4, 5, 3, 32, 64)  # (B, T, 3, H, W)
    out = saliency_augment(encoder, frames, background_pool(3, 32, 64), 0.5, 0.8, torch.Generator().manual_seed(1))
    flat, flat_in = out.reshape(20, 3, 32, 64), frames.reshape(20, 3, 32, 64)
    assert torch.equal(flat[10:], flat_in[10:]) and not torch.allclose(flat[:10], flat_in[:10])


def test_nt_xent_equals_a_loop_written_out_pair_by_pair():
    torch.manual_seed(0)
    a, b = torch.randn(5, 8), torch.randn(5, 8)
    z = [a[i // 2] if i % 2 == 0 else b[i // 2] for i in range(10)]  # a0, b0, a1, b1, ...
    losses = []
    for i in range(10):
        partner = i + 1 if i % 2 == 0 else i - 1
        others = [j for j in range(10) if j != i]
        logits = torch.stack([F.cosine_similarity(z[i], z[j], dim=0) / 0.07 for j in others])
        losses.append(-torch.log_softmax(logits, 0)[others.index(partner)])
    torch.testing.assert_close(nt_xent(a, b, 0.07), torch.stack(losses).mean())
    assert nt_xent(a, a * 2, 0.07) < nt_xent(a, b, 0.07)  # aligned pairs: a lower loss


def test_paired_views_crop_flip_and_blur_both_images_alike():
    rgb = torch.rand(6, 3, 32, 64)
    depth = rgb[:, :1].repeat(1, 3, 1, 1)  # depth as its three-channel copy of rgb's first channel
    out_rgb, out_depth = paired_views(rgb, depth, torch.Generator().manual_seed(0))
    torch.testing.assert_close(out_rgb[:, 0], out_depth[:, 0])  # the same transform on both
    assert out_rgb.shape == rgb.shape and not torch.allclose(out_rgb, rgb)
    again, _ = paired_views(rgb, depth, torch.Generator().manual_seed(0))
    torch.testing.assert_close(again, out_rgb)


def test_visarl_loss_is_the_formula_and_the_predictor_input_is_a_fourth_channel():
    p, t = torch.rand(2, 1, 4, 5), torch.rand(2, 1, 4, 5)
    expected = sum((1 / (1.05 - t.flatten()[k])) * (p.flatten()[k] - t.flatten()[k]) ** 2 for k in range(40)) / 40
    torch.testing.assert_close(visarl_loss(p, t), expected)
    torch.manual_seed(0)
    student = StudentPolicy("rgb", "single", "small_cnn", 32, 8, 16, 5, saliency_input=True)
    assert isinstance(student.encoder, WithSaliency) and student.encoder.encoder.features[0].in_channels == 4
    x = torch.randn(3, 3, 32, 64)
    saliency = student.encoder.predictor(x)
    assert saliency.shape == (3, 1, 32, 64) and 0 < saliency.min() and saliency.max() < 1
    student.eval()
    torch.testing.assert_close(student.encoder(x), student.encoder.encoder(torch.cat([x, saliency], 1)))
    student.train()
    assert not student.encoder.predictor.training  # the predictor stays in eval mode while the policy trains


def test_visarl_maps_computed_once_give_the_training_step_the_same_numbers():
    """train_student.py computes every stored frame's saliency map once (the predictor is frozen): a batch
    with the maps as a fourth channel gives the student what the predictor run on the batch's frames gives."""
    torch.manual_seed(0)
    student = StudentPolicy("rgb", "single", "small_cnn", 32, 8, 16, 5, saliency_input=True).train()
    rng = np.random.default_rng(0)
    n = 40
    tuples = {"frames": rng.integers(0, 256, (n, 2, 1, 32, 64, 3), dtype=np.uint8),  # 2 appearance slots
              "goal": rng.normal(size=(n, 2)).astype(np.float32), "action": rng.uniform(-1, 1, (n, 3)).astype(np.float32),
              "episode_start": (np.arange(n) // 20 * 20).astype(np.int64), "z_teacher": None, "features": None}
    idx, slot = np.array([3, 19, 25, 39]), np.array([0, 1, 1, 0])
    plain, goals, _, _ = make_batch(tuples, idx, 5, "rgb", 6.0, slot=slot)  # (B, T, 3, H, W)
    maps = saliency_maps(student.encoder.predictor, tuples, 6.0, batch_size=16)
    assert maps.shape == (n, 2, 1, 32, 64)
    cached, cached_goals, _, _ = make_batch({**tuples, "saliency": maps}, idx, 5, "rgb", 6.0, slot=slot)
    assert cached.shape == (4, 5, 4, 32, 64)
    torch.testing.assert_close(cached[:, :, :3], plain)
    with torch.no_grad():
        torch.testing.assert_close(cached[:, :, 3:], student.encoder.predictor(plain.flatten(0, 1)).unflatten(0, (4, 5)))
    action_plain, z_plain = student(plain, goals)
    action_cached, z_cached = student(cached, cached_goals)
    torch.testing.assert_close(action_cached, action_plain)
    torch.testing.assert_close(z_cached, z_plain)


def test_visarl_annotation_clicks_land_on_obstacles_by_pybullet_segmentation(smoke_recording):
    """Each obstacle click's pixel shows an obstacle in PyBullet's own segmentation buffer, rendered afresh at
    the tuple's pose in its layout; each map peaks at 1 on a click."""
    import pybullet as p
    from common.dataset import EpisodeDataset, camera_from_meta
    from common.geometry import make_layout
    from common.world import CameraModel, World
    data = EpisodeDataset(smoke_recording / "data" / "train")
    camera = CameraModel(**camera_from_meta(data.meta))
    obstacle_clicks = 0
    with World(camera) as world:
        for i in range(0, len(data), 3):
            info = data.episodes[data.episode_of[i]]["info"]
            world.load(make_layout(info["layout_seed"], info["density"], info["goal_mode"]), "lab")
            seg = p.getCameraImage(camera.width, camera.height, world.view_matrix(data.pose[i], 0), world._projection,
                                   renderer=p.ER_TINY_RENDERER, physicsClientId=world.client)[4]
            seg = np.asarray(seg).reshape(camera.height, camera.width)
            clicks = annotation_clicks(data, i, camera)
            for u, v, what in clicks:
                if what == "obstacle":
                    assert seg[int(v), int(u)] in world.obstacle_ids, (i, u, v)
                    obstacle_clicks += 1
            heat = saliency_annotation(data, i, camera)
            if clicks:
                u, v, _ = clicks[0]
                assert heat.max() == pytest.approx(1.0) and heat[int(round(v)), int(round(u))] > 0.5
            else:
                assert heat.max() == 0
    assert obstacle_clicks >= 5


@pytest.fixture(scope="module")
def run_dir(recorded_run):
    return recorded_run  # conftest's shared planner recording, copied; --kd none needs no teacher


def train(run, *extra):
    return run_stage("train_student.py", "--run-dir", run, "--kd", "none", "--dagger-rounds", "1", *extra, timeout=600)


def test_visarl_maps_reach_a_stateful_students_sequences_as_they_reach_windows():
    """--memory episode: planned_sequences appends each frame's cached map as the fourth channel, the map the
    frozen predictor gives the sequence's frames, so the cached sequence forward is the plain one."""
    torch.manual_seed(0)
    student = StudentPolicy("rgb", "single", "small_cnn", 32, 8, 16, 1, saliency_input=True, memory="episode").train()
    rng = np.random.default_rng(0)
    n = 40
    tuples = {"frames": rng.integers(0, 256, (n, 2, 1, 32, 64, 3), dtype=np.uint8),
              "goal": rng.normal(size=(n, 2)).astype(np.float32), "action": rng.uniform(-1, 1, (n, 3)).astype(np.float32),
              "episode_start": (np.arange(n) // 20 * 20).astype(np.int64), "z_teacher": None, "features": None}
    plan = (np.array([[0, 1, 2, 3], [18, 19, -1, -1]]), np.array([1, 0]), np.array([True, False]), [0])
    plain, goals, *_ = planned_sequences(tuples, plan, "rgb", 6.0, False)  # (S, L, 3, H, W)
    cached, cached_goals, *_ = planned_sequences({**tuples, "saliency": saliency_maps(student.encoder.predictor, tuples, 6.0)},
                                                 plan, "rgb", 6.0, False)
    assert cached.shape == (2, 4, 4, 32, 64)
    torch.testing.assert_close(cached[:, :, :3], plain)
    with torch.no_grad():
        torch.testing.assert_close(cached[:, :, 3:], student.encoder.predictor(plain.flatten(0, 1)).unflatten(0, (2, 4)))
        action_plain, z_plain, _ = student(plain, goals)
        action_cached, z_cached, _ = student(cached, cached_goals)
    torch.testing.assert_close(action_cached, action_plain)
    torch.testing.assert_close(z_cached, z_plain)


@pytest.mark.slow
def test_the_three_rows_train_with_the_lstm_state_carried_over_the_episode(run_dir):
    """--memory episode --method (issue 56: the published rows at the stateful cpu default): each row trains and
    checkpoints a stateful student. RoboSaGA's mixing is all that separates it from the imitation-only twin: with a
    warm-up past every step it is the twin tensor by tensor, with none it is not."""
    stateful = ("--memory", "episode", "--sequence-length", "4")
    for name, extra in (("twin_stateful", ()), ("robosaga_stateful_unmixed", ("--method", "robosaga", "--saga-warmup", "0.999")),
                        ("robosaga_stateful", ("--method", "robosaga", "--saga-warmup", "0")),
                        ("visarl_stateful", ("--method", "visarl")), ("cl4nav_stateful", ("--method", "cl4nav"))):
        out = train(run_dir, *stateful, *extra, "--name", name)
        assert out.returncode == 0, out.stderr[-2000:]
    twin, _ = load_student(run_dir / "twin_stateful.pt")
    unmixed, _ = load_student(run_dir / "robosaga_stateful_unmixed.pt")
    mixed, _ = load_student(run_dir / "robosaga_stateful.pt")
    for k, v in twin.state_dict().items():
        assert torch.equal(unmixed.state_dict()[k], v), k
    assert any(not torch.equal(mixed.state_dict()[k], v) for k, v in twin.state_dict().items())
    for name in ("visarl_stateful", "cl4nav_stateful"):
        model, ckpt = load_student(run_dir / f"{name}.pt")
        assert model.memory == "episode" and ckpt["args"]["method"] == name.split("_")[0]
    assert load_student(run_dir / "visarl_stateful.pt")[1]["model_args"]["saliency_input"]


@pytest.mark.slow
def test_robosaga_visarl_and_cl4nav_rows_end_to_end(run_dir):
    """The three rows train through the CLI; CL4Nav's encoder is exactly its pretrained one after the policy
    stage (frozen, BatchNorm statistics too) while the LSTM trains; the report labels each as its method."""
    out = train(run_dir, "--method", "robosaga", "--saga-warmup", "0", "--name", "rgb_single_robosaga")
    assert out.returncode == 0, out.stderr[-2000:]
    out = train(run_dir, "--method", "cl4nav", "--name", "rgb_single_cl4nav", "--dagger-rounds", "0")
    assert out.returncode == 0, out.stderr[-2000:]
    assert "cl4nav pretraining" in out.stdout
    cl4nav, ckpt = load_student(run_dir / "rgb_single_cl4nav.pt")
    assert ckpt["metrics"]["cl4nav_pretraining"]["steps"] == 4
    torch.manual_seed(ckpt["args"]["seed"])
    initial = StudentPolicy(**ckpt["model_args"]).state_dict()  # the stage's initialization, rebuilt
    encoder = {k: v for k, v in cl4nav.state_dict().items() if k.startswith("encoder.")}
    assert any(not torch.equal(v, initial[k]) for k, v in encoder.items())  # pretrained: moved from the init
    # Frozen during the policy stage: the policy-stage run again from the same pretraining gives the same encoder,
    # and a second run with DAgger trains the LSTM further on top of the bit-identical encoder.
    out = train(run_dir, "--method", "cl4nav", "--name", "rgb_single_cl4nav_dagger")
    assert out.returncode == 0, out.stderr[-2000:]
    again, _ = load_student(run_dir / "rgb_single_cl4nav_dagger.pt")
    for k, v in encoder.items():
        assert torch.equal(again.state_dict()[k], v), k
    assert any(not torch.equal(again.state_dict()[k], v) for k, v in cl4nav.state_dict().items() if k.startswith("lstm."))
    # ViSaRL: the predictor trains first, then stays frozen: with and without DAgger it is the same network.
    for name, rounds in (("rgb_single_visarl", "1"), ("rgb_single_visarl_offline", "0")):
        out = train(run_dir, "--method", "visarl", "--name", name, "--dagger-rounds", rounds)
        assert out.returncode == 0, out.stderr[-2000:]
    visarl, ckpt = load_student(run_dir / "rgb_single_visarl.pt")
    offline, _ = load_student(run_dir / "rgb_single_visarl_offline.pt")
    assert ckpt["model_args"]["saliency_input"] and "loss_held_out_frames" in ckpt["metrics"]["visarl_predictor"]
    for k, v in visarl.encoder.predictor.state_dict().items():
        assert torch.equal(v, offline.encoder.predictor.state_dict()[k]), k
    assert not torch.equal(visarl.lstm.weight_ih_l0, offline.lstm.weight_ih_l0)
    # It exports (the predictor inside the encoder pass) and ONNX Runtime matches torch (export_onnx.py's parity check).
    stage_ok("export_onnx.py", "--run-dir", run_dir, "--policies", "rgb_single_visarl", "--latency-runs", "5", timeout=600)
    from common.dataset import load_meta
    from common.policy_labels import describe_policy
    meta = load_meta(run_dir / "data" / "train")
    for name, method in (("rgb_single_robosaga", "RoboSaGA (RGB single, saliency-guided augmentation)"),
                         ("rgb_single_visarl", "ViSaRL (RGB single, predicted saliency as a fourth channel)"),
                         ("rgb_single_cl4nav", "CL4Nav (RGB single, RGB-depth contrastive encoder, frozen)")):
        described = describe_policy(name, run_dir / f"{name}.pt", "planner", meta, run_dir / "data" / "train" / "meta.json")
        assert described["method"] == method and described["paper_row"] is None


@pytest.mark.parametrize("extra, named", [
    (["--method", "visarl2"], "--method 'visarl2'"),
    (["--method", "robosaga", "--saga-backgrounds", "0"], "--saga-backgrounds"),
    (["--method", "robosaga", "--saga-cap", "1.5"], "--saga-cap"),
    (["--method", "robosaga", "--saga-cap", "0"], "--saga-cap"),
    (["--method", "cl4nav", "--kd", "infonce"], "--kd none"),
    (["--method", "cl4nav", "--cl4nav-steps", "0"], "--cl4nav-steps"),
    (["--method", "visarl", "--visarl-frames", "0"], "--visarl-frames"),
    (["--method", "visarl", "--encoder", "resnet18"], "--encoder small_cnn"),
])
def test_bad_method_flags_are_one_line_exit_2(run_dir, extra, named):
    out = run_stage("train_student.py", "--run-dir", run_dir, *(["--kd", "none"] if "--kd" not in extra else []), *extra,
                    timeout=120)
    assert out.returncode == 2 and named in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr


def test_table4_rows_are_pooled_over_the_seeds_that_trained_them(tmp_path):
    """evaluate.published_comparison on hand-made episodes: a published row against the imitation-only
    twin and ours against it, pooled over this run and a second seed directory, equal the differences of
    success rates counted directly; a seed directory without the row is left out of its pooling."""
    import csv
    from evaluate import episode_options, evaluation_keys, published_comparison
    rng = np.random.default_rng(0)
    keys = evaluation_keys(["lab", "warehouse", "office", "garden"], [f"proc-{600000 + j}" for j in range(6)], 4, 4)
    keys.pop("extra")
    names = ("rgb_single_infonce", "rgb_single_none", "rgb_single_robosaga")
    rate = {"rgb_single_infonce": 0.7, "rgb_single_none": 0.5, "rgb_single_robosaga": 0.3}
    runs = []
    for _ in range(3):  # this run, a second seed with the row, a third without it
        runs.append({(n, *k): {"event": "success" if rng.random() < rate[n] else "collision"}
                     for n in names for g in keys for k in keys[g]})
    seed_dirs = []
    for s, run in enumerate(runs[1:], start=2):
        d = tmp_path / f"seed_{s}"
        (d / "eval").mkdir(parents=True)
        with open(d / "eval" / "episodes.csv", "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["policy", "scene", "episode", "layout_seed", "event"])
            for (n, block, scene, i), r in run.items():
                if s == 3 and n == "rgb_single_robosaga":
                    continue
                writer.writerow([n, scene, i, episode_options(block, scene, i)["layout_seed"], r["event"]])
        seed_dirs.append(d)
    described = {"rgb_single_robosaga": {"published_method": "robosaga"}, "rgb_single_infonce": {}, "rgb_single_none": {}}
    effect = {"ours": "rgb_single_infonce", "baseline": "rgb_single_none"}
    table = published_comparison(described, effect, runs[0], keys, seed_dirs, 500, tmp_path, 4)
    row = table["rgb_single_robosaga"]
    assert row["seeds"] == 2 and row["method"] == "robosaga"

    def sr(n, group, pooled):
        return 100 * np.mean([run[(n, *k)]["event"] == "success" for run in pooled for k in keys[group]])

    pooled = runs[:2]  # the third seed has no robosaga row
    for group, field in (("test", "held_out"), ("train", "training_scenes")):
        assert row["against_imitation_only"][field]["effect_pts"] == pytest.approx(
            sr("rgb_single_robosaga", group, pooled) - sr("rgb_single_none", group, pooled))
        assert row["ours_minus_it"][field]["effect_pts"] == pytest.approx(
            sr("rgb_single_infonce", group, pooled) - sr("rgb_single_robosaga", group, pooled))
        assert row["against_imitation_only"][field]["seeds"] == 2
    assert row["ours_minus_it"]["held_out"]["unit"] == "look"
    assert published_comparison(described, None, runs[0], keys, seed_dirs, 500, tmp_path, 4) == {}


def test_readme_table4_applies_the_rule_fixed_before_the_comparison_and_the_plan_reads_compare_back(tmp_path):
    """summarize.render_table4: each row's verdict is the rule written before the comparison ran (an
    interval above zero, below it, or across it), beside the paper's SR; summarize.planned_training reads
    --compare back from the recorded command, so the published rows' configs are read and checked."""
    from common.eval_report import PAPER_TABLE4
    from summarize import planned_training, render_table4

    def effect(pts, lo, hi, ours, base):
        return {"effect_pts": pts, "ci95": [lo, hi], "min_detectable_effect_pts": 14.0, "per_seed_pts": [pts] * 3,
                "sr_ours": ours, "sr_baseline": base}

    methods = {"rgb_single_robosaga": "robosaga", "rgb_single_visarl": "visarl", "rgb_single_cl4nav": "cl4nav"}
    minus = {"robosaga": effect(12, 3, 21, 50, 38), "visarl": effect(-9, -17, -1, 50, 59), "cl4nav": effect(2, -6, 10, 50, 48)}
    summary = {"command": "python reproduce.py --compare", "commit": "abcdef0123",
               "protocol": {"held_out_looks": {"count": 60, "layouts_per_look": 4}},
               "distillation_effect": {"held_out_looks": effect(5, -4, 14, 50, 45)},
               "policies": {**{n: {"method": m.upper()} for n, m in methods.items()},
                            "rgb_single_infonce": {"method": "OURS"}, "rgb_single_none": {"method": "TWIN"}},
               "published_comparison": {n: {"method": m, "seeds": 3, "ours_minus_it": minus[m],  # the row's SR, twin 45
                                            "against_imitation_only": effect(minus[m]["sr_baseline"] - 45, -1, 30,
                                                                             minus[m]["sr_baseline"], 45)}
                                        for n, m in methods.items()}}
    rows = {line.split(" | ")[0][2:]: line for line in render_table4(summary).splitlines() if line.startswith("| ")}
    assert rows["ROBOSAGA"].endswith("| ours better |") and rows["VISARL"].endswith("| ours worse |")
    assert rows["CL4NAV"].endswith("| no detectable difference (MDE 14 pts) |")
    for m in methods.values():
        assert f"| {PAPER_TABLE4[m]} | 3 | {minus[m]['sr_baseline']:.1f}% | " in rows[m.upper()]
    assert f"| {PAPER_TABLE4['ours']} | 3 | 50.0% | +5.0 [-4.0, +14.0]: no detectable difference" in rows["OURS"]
    assert "| 45.0% |" in rows["TWIN"]
    # The commit: one where every stage ran at it, each stage's commit where a run spans several.
    assert render_table4(summary).startswith("Measured by `python reproduce.py --compare` at commit `abcdef0`:")
    spanning = {**summary, "stage_commits": ["1234567890", "abcdef0123"]}
    assert "completed at commit `abcdef0` (its stages ran at `1234567`, `abcdef0`)" in render_table4(spanning)
    # The plan of the recorded command: the published rows on every seed with --compare, on none without.
    base = f"python reproduce.py --preset smoke --run-dir {tmp_path} --seeds 1 2"
    labels = {s["label"] for s in planned_training(base + " --compare", tmp_path)}
    assert {f"{n}_seed{s}" for n in methods for s in (1, 2)} <= labels
    assert not any(n in s["label"] for s in planned_training(base, tmp_path) for n in methods)
    # and the frozen ImageNet row on the first seed only, with --compare.
    assert "rgb_single_lite0_frozen_none_seed1" in labels and "rgb_single_lite0_frozen_none_seed2" not in labels
    assert not any("lite0" in s["label"] for s in planned_training(base, tmp_path))
