"""The student, its loss (InfoNCE with pose-masked negatives), the lambda1 schedule, DAgger, and
train_student.py through its CLI on the smoke preset."""
import copy
import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from common.dataset import EpisodeDataset, window_indices
from common.env import NavEnv, expert_state, step_pose
from common.expert import PlannerExpert
from common.student import StudentPolicy, WindowPolicy, load_student, preprocess_frames
from common.world import CameraModel
from common.dagger import STUDENT_SEED_BASE, dagger_episode_options, dagger_rollout
from common.student import augment_color, frozen_features, stored_to_input
from common.student_data import make_batch
from train_student import info_nce, lambda_con_at, lr_factor_at, near_pairs
from stages import run_stage, stage_ok

ROOT = Path(__file__).resolve().parents[1]


def test_info_nce_equals_cross_entropy_over_cosine_logits():
    torch.manual_seed(0)
    z1, z2 = torch.randn(6, 16), torch.randn(6, 16)
    logits = torch.stack([torch.stack([F.cosine_similarity(z1[i], z2[j], dim=0) for j in range(6)])
                          for i in range(6)]) / 0.1  # (6, 6), written out pair by pair
    expected = F.cross_entropy(logits, torch.arange(6))
    torch.testing.assert_close(info_nce(z1, z2, 0.1), expected)
    # With a mask: each row's cross entropy over the kept columns only, one row at a time.
    exclude = torch.zeros(6, 6, dtype=torch.bool)
    exclude[0, 1] = exclude[0, 2] = exclude[3, 5] = exclude[5, 3] = True
    rows = []
    for i in range(6):
        keep = [j for j in range(6) if not exclude[i, j]]
        rows.append(F.cross_entropy(logits[i, keep][None], torch.tensor([keep.index(i)])))
    torch.testing.assert_close(info_nce(z1, z2, 0.1, exclude), torch.stack(rows).mean())
    # Aligned embeddings with distinct directions give a lower loss than shuffled ones.
    assert info_nce(z1, z1 * 3.0, 0.1) < info_nce(z1, z1.roll(1, 0), 0.1)


def test_near_pairs_excludes_exactly_the_near_same_layout_pairs():
    rng = np.random.default_rng(0)
    pose = rng.uniform(-2, 2, (40, 3))
    pose[1, :2] = pose[0, :2] + [0.2, 0.0]  # certainly near sample 0
    layout = rng.integers(0, 3, 40)
    layout[1] = layout[0]
    mask = near_pairs(torch.from_numpy(pose), torch.from_numpy(layout), 0.5).numpy()
    for i in range(40):
        for j in range(40):
            near = i != j and layout[i] == layout[j] and math.hypot(*(pose[i, :2] - pose[j, :2])) < 0.5
            assert mask[i, j] == near, (i, j)
    assert mask[0, 1] and mask[1, 0] and not mask.diagonal().any()


def test_lambda1_is_linear_from_0_9_to_0_1():
    values = [lambda_con_at(s, 11, 0.9, 0.1) for s in range(11)]
    np.testing.assert_allclose(values, np.linspace(0.9, 0.1, 11))
    assert lambda_con_at(0, 1, 0.9, 0.1) == 0.9


def cosine_reference(base_lr: float, total_steps: int) -> list[float]:
    """torch's CosineAnnealingLR (T_max = total_steps, eta_min 0): the learning rate at each of total_steps steps."""
    optimizer = torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=base_lr)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=total_steps, eta_min=0.0)
    rates = []
    for _ in range(total_steps):
        rates.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    return rates


def test_lr_schedule_is_torchs_cosine_annealing_or_constant():
    for total in (1, 7, 752):
        np.testing.assert_allclose([lr_factor_at(s, total, "cosine") for s in range(total)], cosine_reference(1.0, total),
                                   rtol=1e-9, atol=1e-12)
        assert [lr_factor_at(s, total, "constant") for s in range(total)] == [1.0] * total
    assert lr_factor_at(10, 7, "cosine") == pytest.approx(0.0, abs=1e-15)  # past the span it stays at zero


def test_windows_never_cross_episode_boundaries():
    starts = np.repeat([0, 3, 10], [3, 7, 2])  # episodes of 3, 7 and 2 tuples
    w = window_indices(starts, np.arange(12), 5)
    assert w.shape == (12, 5)
    for i in range(12):
        expected = [max(k, starts[i]) for k in range(i - 4, i + 1)]
        assert list(w[i]) == expected and all(starts[k] == starts[i] for k in w[i])


def test_color_augmentation_is_one_draw_per_window():
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (1, 1, 1, 8, 16, 3), dtype=np.uint8)
    windows = np.tile(frame, (6, 5, 1, 1, 1, 1))  # (B=6, T=5, V, H, W, 3), all frames alike
    out = augment_color(windows, np.random.default_rng(1))
    assert out.shape == windows.shape and out.dtype == np.uint8
    for b in range(6):  # the T frames of a window get the same jitter, so they stay alike
        assert all(np.array_equal(out[b, 0], out[b, t]) for t in range(5))
    assert len({out[b].tobytes() for b in range(6)}) == 6 and not np.array_equal(out[0], windows[0])
    grey = np.full((2, 1, 1, 4, 4, 3), 128, np.uint8)  # a grey image stays a uniform image
    g = augment_color(grey, np.random.default_rng(2))
    assert all(len(np.unique(g[b, ..., c])) == 1 for b in range(2) for c in range(3))


def test_preprocessing_lays_views_side_by_side_in_camera_order():
    rgb = np.random.default_rng(0).integers(0, 256, (2, 3, 4, 5, 7, 3), dtype=np.uint8)  # (B, T, V, H, W, 3)
    x = preprocess_frames(rgb, "rgb", 6.0)
    assert x.shape == (2, 3, 3, 5, 28)
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    for view in range(4):
        expected = (rgb[1, 2, view].astype(np.float64) / 255 - mean) / std  # (H, W, 3)
        np.testing.assert_allclose(x[1, 2, :, :, 7 * view:7 * (view + 1)].numpy(), expected.transpose(2, 0, 1), atol=1e-5)
    depth = np.array([[[[[0.0, 3.0, 9.0]]]]], np.float32)  # (1, 1, 1, 1, 3) metres
    np.testing.assert_allclose(preprocess_frames(depth, "depth", 6.0).numpy().ravel(), [0, 0.5, 1])


@pytest.mark.parametrize("modality,view", [("rgb", "single"), ("depth", "omni")])
def test_window_policy_equals_the_window_forward(modality, view):
    """The closed-loop runner (one encoder pass per step, cached embeddings) gives the actions of
    the whole-window forward on the same frames, including the padded start."""
    torch.manual_seed(0)
    model = StudentPolicy(modality, view, z_dim=32, goal_dim=8, hidden=16, window=3).eval()
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (6, 4, 16, 32, 3), dtype=np.uint8)
    depth = rng.uniform(0.1, 6, (6, 4, 16, 32)).astype(np.float32)
    goals = rng.normal(size=(6, 2)).astype(np.float32)
    policy = WindowPolicy(model, 6.0)
    frames = rgb if modality == "rgb" else depth
    if view == "single":
        frames = frames[:, :1]
    for t in range(6):
        action = policy.act(rgb[t], depth[t], goals[t])
        w = window_indices(np.zeros(6, np.int64), [t], 3)[0]
        with torch.no_grad():
            expected, _ = model(preprocess_frames(frames[w][None], modality, 6.0), torch.from_numpy(goals[w] / 4.0)[None])
        np.testing.assert_allclose(action, expected[0].numpy(), atol=1e-5)


@pytest.mark.parametrize("modality,view,memory", [("rgb", "single", "window"), ("depth", "omni", "window"),
                                                   ("rgb", "single", "episode"), ("depth", "omni", "episode")])
def test_batched_windows_give_each_episodes_window_policy_actions(modality, view, memory):
    """WindowBatch (issue 46: one forward for many episodes) against a WindowPolicy per episode on the same
    frames: episodes of different lengths starting at different steps (the padded start in the middle of
    others' windows; with memory "episode", others' states in the middle of their episodes), one reset and
    restarted; the same actions to 1e-6."""
    from common.student import WindowBatch
    torch.manual_seed(0)
    model = StudentPolicy(modality, view, z_dim=32, goal_dim=8, hidden=16, window=3 if memory == "window" else 1,
                          memory=memory).eval()
    rng = np.random.default_rng(2)
    steps, episodes = 7, 4
    rgb = rng.integers(0, 256, (episodes, steps, 4, 16, 32, 3), dtype=np.uint8)
    depth = rng.uniform(0.1, 6, (episodes, steps, 4, 16, 32)).astype(np.float32)
    goals = rng.normal(size=(episodes, steps, 2)).astype(np.float32)
    live_steps = {0: range(0, 7), 1: range(0, 3), 2: range(2, 7), 3: range(1, 5)}  # episode -> its steps
    single = {i: WindowPolicy(model, 6.0) for i in range(episodes)}
    batch = WindowBatch(WindowPolicy(model, 6.0), episodes)
    for t in range(steps):
        if t == 4:  # episode 0 restarts: a new window
            single[0].reset()
            batch.reset(0)
        slots = [i for i in range(episodes) if t in live_steps[i]]
        batched = batch.act(slots, [rgb[i, t] for i in slots], [depth[i, t] for i in slots], [goals[i, t] for i in slots])
        assert batched.shape == (len(slots), 3)
        for k, i in enumerate(slots):
            np.testing.assert_allclose(batched[k], single[i].act(rgb[i, t], depth[i, t], goals[i, t]), atol=1e-6, rtol=0)


def lstm_by_hand(lstm: torch.nn.LSTM, inputs: torch.Tensor) -> torch.Tensor:
    """The LSTM's equations written out, one step at a time from zeros: (P, in) -> (P, hidden) outputs h_t."""
    w_ih, w_hh, b = lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0 + lstm.bias_hh_l0
    h = c = torch.zeros(lstm.hidden_size)
    out = []
    for x in inputs:
        i, f, g, o = (w_ih @ x + w_hh @ h + b).chunk(4)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        out.append(h)
    return torch.stack(out)


@pytest.mark.parametrize("modality,view", [("rgb", "single"), ("depth", "omni")])
def test_a_stateful_student_carries_its_state_over_the_episode(modality, view):
    """memory "episode": WindowPolicy's one LSTM step a control step, the sequence forward over a whole episode and
    the action error over a split of two episodes all give the LSTM's equations written out by hand over each
    episode from zeros (the state carried from its first frame, restarted at the second episode's start)."""
    from common.student_data import squared_action_errors
    torch.manual_seed(0)
    model = StudentPolicy(modality, view, z_dim=16, goal_dim=8, hidden=16, window=1, memory="episode").eval()
    rng, v = np.random.default_rng(3), 1 if view == "single" else 4
    lengths = (6, 4)
    rgb = rng.integers(0, 256, (10, 4, 16, 32, 3), dtype=np.uint8)
    depth_mm = rng.integers(100, 6000, (10, 4, 16, 32)).astype(np.uint16)
    goals = rng.normal(size=(10, 2)).astype(np.float32)
    frames = rgb[:, :v] if modality == "rgb" else depth_mm[:, :v]
    policy, expected, streamed = WindowPolicy(model, 6.0), [], []
    with torch.no_grad():
        for start, length in zip((0, 6), lengths):
            x = stored_to_input(frames[None, start:start + length], modality, 6.0)  # (1, P, C, H, V*W)
            fused = torch.cat([model.encode_frames(x[0]), model.goal_mlp(torch.from_numpy(goals[start:start + length] / 4))], 1)
            expected.append(model.action_mlp(lstm_by_hand(model.lstm, fused)))  # (P, 3)
            torch.testing.assert_close(model(x, torch.from_numpy(goals[None, start:start + length] / 4))[0][0],
                                       expected[-1], atol=1e-5, rtol=0)
            policy.reset()
            streamed += [policy.act(rgb[t], depth_mm[t] / 1000.0, goals[t]) for t in range(start, start + length)]
    expected = torch.cat(expected).numpy()
    np.testing.assert_allclose(np.stack(streamed), expected, atol=1e-5)
    labels = rng.uniform(-1, 1, (10, 3)).astype(np.float32)
    tuples = {"frames": frames[:, None], "goal": goals, "action": labels, "z_teacher": None,
              "episode_start": np.repeat([0, 6], lengths).astype(np.int64)}
    np.testing.assert_allclose(squared_action_errors(model, tuples, 1, 6.0, batch_size=3), (expected - labels) ** 2,
                               atol=1e-5)


def test_sequence_plans_walk_whole_episodes_in_paired_chunks():
    """Truncated backpropagation's batches: every chunk lies in one episode, in order, padded only after its end;
    a stream that is not fresh continues where it stopped in the batch before; a fresh one starts an episode at
    its first frame; the two streams of a pair walk the same tuples in two different appearances; over many
    batches every tuple is visited about equally often, and none beyond `limit`."""
    from common.student_data import sequence_plans
    starts = np.repeat([0, 7, 10, 22, 30], [7, 3, 12, 8, 5])  # five episodes, one shorter than a chunk
    plans = sequence_plans(starts, 2, 4, 4, 400, np.random.default_rng(0), limit=30)
    visits, previous = np.zeros(35, int), None
    for idx, slot, fresh in plans:
        assert idx.shape == (4, 4) and slot.shape == fresh.shape == (4,)
        np.testing.assert_array_equal(idx[:2], idx[2:])  # pairs: the same tuples ...
        assert (slot[:2] != slot[2:]).all() and set(slot) <= {0, 1}  # ... in two appearances
        for s in range(4):
            real = idx[s][idx[s] >= 0]
            assert len(real) and (np.diff(real) == 1).all() and (idx[s][len(real):] == -1).all()
            assert len(set(starts[real])) == 1 and real[-1] < 30
            if fresh[s]:
                assert real[0] == starts[real[0]]
            else:
                assert real[0] == previous[s][previous[s] >= 0][-1] + 1
        visits[idx[:2][idx[:2] >= 0]] += 1
        previous = idx
    assert visits[30:].sum() == 0 and visits[:30].min() > 0.5 * visits[:30].mean()
    single = sequence_plans(starts, 1, 3, 5, 3, np.random.default_rng(0))
    assert all(p[0].shape == (3, 5) and (p[1] == 0).all() for p in single)


@pytest.mark.parametrize("modality,view", [("rgb", "single"), ("depth", "omni")])
def test_frozen_features_give_the_forward_on_frames(modality, view):
    """A frozen encoder's features computed once per frame (train_student.py's cached path) give the
    same actions and z2 as the forward on the frames themselves, window by window, each window in its
    own appearance slot (K = 2 looks for RGB; depth has one slot), the padded episode starts included."""
    torch.manual_seed(0)
    model = StudentPolicy(modality, view, z_dim=32, goal_dim=8, hidden=16, window=3)
    model.freeze_encoder()
    rng, v = np.random.default_rng(2), 1 if view == "single" else 4
    n, k = 12, 2 if modality == "rgb" else 1
    frames = (rng.integers(0, 256, (n, k, v, 16, 32, 3), dtype=np.uint8) if modality == "rgb"
              else rng.integers(100, 6000, (n, k, v, 16, 32)).astype(np.uint16))  # depth in mm
    tuples = {"frames": frames, "goal": rng.normal(size=(n, 2)).astype(np.float32),
              "action": rng.uniform(-1, 1, (n, 3)).astype(np.float32), "z_teacher": None,
              "episode_start": np.repeat([0, 5], [5, 7]).astype(np.int64)}
    cached = {**tuples, "features": frozen_features(model, tuples, 6.0)}
    idx, slot = np.arange(n), rng.integers(0, 2, n)
    with torch.no_grad():
        on_frames = model(*make_batch(tuples, idx, 3, modality, 6.0, slot=slot)[:2])
        features, goals = make_batch(cached, idx, 3, modality, 6.0, slot=slot)[:2]
        assert features.shape == (n, 3, v * model.encoder.out_dim)
        on_features = model(features, goals)
    for a, b in zip(on_frames, on_features):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_student_overfits_a_tiny_batch():
    torch.manual_seed(0)
    model = StudentPolicy("rgb", "single", z_dim=32, goal_dim=8, hidden=32, window=3)
    frames = preprocess_frames(np.random.default_rng(0).integers(0, 256, (8, 3, 1, 16, 32, 3), dtype=np.uint8), "rgb", 6.0)
    goals, action = torch.randn(8, 3, 2), torch.rand(8, 3) * 1.6 - 0.8
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(150):
        loss = F.mse_loss(model(frames, goals)[0], action)
        first = first if first is not None else loss.item()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert loss.item() < first / 10


def test_dagger_labels_are_the_experts_actions_at_the_visited_states():
    torch.manual_seed(0)
    camera = CameraModel(32, 16)
    env = NavEnv(obs_mode="images", camera=camera, max_steps=25)
    policy = WindowPolicy(StudentPolicy("rgb", "single", z_dim=16, goal_dim=8, hidden=16, window=3), camera.max_depth)
    arrays, result = dagger_rollout(env, PlannerExpert(), policy, dagger_episode_options(STUDENT_SEED_BASE, 0, 1), beta=0.3, seed=7)
    env.close()
    assert result["steps"] == len(arrays["action"]) and 0 < result["policy_steps"] < result["steps"]
    reference = PlannerExpert()  # a fresh expert, asked again at every recorded pose
    layout = env.layout
    reference.reset(layout)
    for t in range(result["steps"]):
        pose, goal = arrays["pose"][t], arrays["goal_world"][t]
        state = expert_state(pose, goal, layout.goal.velocity(t / 10.0), layout)
        np.testing.assert_allclose(arrays["state"][t], state, atol=1e-6)
        np.testing.assert_allclose(arrays["action"][t], reference.act(state, pose, goal), atol=1e-6)
        if t + 1 < result["steps"]:  # the visited states follow the executed (mixed) actions (stored as float32)
            np.testing.assert_allclose(arrays["pose"][t + 1], step_pose(pose, arrays["executed_action"][t], 0.1), atol=1e-4)
    student_driven = np.any(np.abs(arrays["executed_action"] - arrays["action"]) > 1e-6, axis=1)
    assert student_driven.sum() == result["policy_steps"]


# ------------------------------------------------------------------------------------------------
# The CLI on the smoke preset.
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def run_dir(recorded_run):
    run = recorded_run  # conftest's shared planner recording, copied
    stage_ok("train_teacher.py", "--run-dir", run)
    return run


def train(run, *extra):
    return run_stage("train_student.py", "--run-dir", run, *extra)


# The paper's rows: ours, and every modality and view without distillation (a depth or omni student
# with --kd infonce runs the same code as ours on other frames; tests/test_paired.py distils on paired data).
@pytest.mark.parametrize("modality, view, kd", [("rgb", "single", "infonce"), ("rgb", "single", "none"),
                                                ("rgb", "omni", "none"), ("depth", "single", "none"),
                                                ("depth", "omni", "none")])
def test_cli_trains_every_row(run_dir, modality, view, kd):
    name = f"{modality}_{view}_{kd}"
    dagger = [] if (modality, view) == ("rgb", "single") else ["--dagger-rounds", "0"]  # DAgger once per kd
    out = train(run_dir, "--modality", modality, "--view", view, "--kd", kd, *dagger)
    assert out.returncode == 0, out.stderr[-2000:]
    metrics = json.loads((run_dir / f"{name}_metrics.json").read_text())
    assert metrics["ae_train"] >= 0 and metrics["ae_test"] >= 0
    model, ckpt = load_student(run_dir / f"{name}.pt")
    assert (model.modality, model.view, model.window) == (modality, view, 5)
    assert ckpt["dataset"]["image_width"] == 32 and (ckpt["teacher"] is None) == (kd == "none")
    with open(run_dir / f"{name}_log.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == list(range(metrics["total_steps"]))
    if kd == "infonce":
        assert float(rows[0]["lambda_con"]) == pytest.approx(0.9) and float(rows[-1]["lambda_con"]) == pytest.approx(0.1)
        assert metrics["final_lambda_con"] == pytest.approx(0.1)
    if not dagger:
        assert metrics["dagger"][0]["episodes"] == 2 and metrics["dagger"][0]["tuples_added"] > 0
        data = EpisodeDataset(run_dir / "dagger" / name / "round_0")  # the rollouts, in the dataset format
        assert len(data) == metrics["dagger"][0]["tuples_added"]


def test_cli_trains_the_controls(run_dir):
    """The blind control (--encoder none) and the frozen-encoder control (--freeze-encoder)."""
    out = train(run_dir, "--kd", "none", "--encoder", "none", "--name", "blind", "--dagger-rounds", "0")
    assert out.returncode == 0, out.stderr[-2000:]
    blind, _ = load_student(run_dir / "blind.pt")
    assert blind.cameras() == () and not any(k.startswith("encoder.") for k in blind.state_dict())
    frames = torch.randn(2, 5, 3, 32, 32)
    goals = torch.randn(2, 5, 2)
    np.testing.assert_array_equal(blind(frames, goals)[0].detach(), blind(torch.randn_like(frames), goals)[0].detach())
    out = train(run_dir, "--kd", "none", "--freeze-encoder", "--name", "frozen", "--dagger-rounds", "0")
    assert out.returncode == 0, out.stderr[-2000:]
    assert "frozen encoder: features of" in out.stdout  # the cached path (its numbers: the test above)
    frozen, ckpt = load_student(run_dir / "frozen.pt")
    torch.manual_seed(ckpt["args"]["seed"])  # the stage's initialization, rebuilt independently
    initial = StudentPolicy(**ckpt["model_args"]).state_dict()
    trained = frozen.state_dict()
    for key, value in trained.items():
        if key.startswith("encoder."):  # weights and BatchNorm statistics untouched
            assert torch.equal(value, initial[key]), key
    assert any(not torch.equal(v, initial[k]) for k, v in trained.items() if k.startswith("lstm."))
    out = train(run_dir, "--kd", "none", "--encoder", "none", "--freeze-encoder", "--dagger-rounds", "0")
    assert out.returncode != 0 and "--encoder none" in out.stderr


@pytest.mark.parametrize("view,stages", [("single", 2), ("single", 7), ("omni", 1)])
def test_the_cached_trunk_gives_the_full_networks_forward_and_gradients(view, stages):
    """--finetune-stages: EfficientNet-Lite0's frozen trunk computed once per frame (train_student.py's cached
    path) and the tuned stages run on its maps give the same actions, z2 and gradients of every trained
    parameter as the full network on the frames (trunk in eval mode, the tuned stages in training mode,
    BatchNorm batch statistics and all), and the trunk gets no gradient."""
    torch.manual_seed(0)
    model = StudentPolicy("rgb", view, encoder="efficientnet-lite0", z_dim=32, goal_dim=8, hidden=16, window=3)
    model.freeze_trunk(stages)
    twin = copy.deepcopy(model)
    model.train(), twin.train()
    rng, v = np.random.default_rng(3), 1 if view == "single" else 4
    n = 12
    tuples = {"frames": rng.integers(0, 256, (n, 2, v, 32, 64, 3), dtype=np.uint8),
              "goal": rng.normal(size=(n, 2)).astype(np.float32),
              "action": rng.uniform(-1, 1, (n, 3)).astype(np.float32), "z_teacher": None,
              "episode_start": np.repeat([0, 5], [5, 7]).astype(np.int64)}
    cached = {**tuples, "features": frozen_features(model, tuples, 6.0, trunk=True)}
    idx, slot = np.arange(n), rng.integers(0, 2, n)
    frames, goals = make_batch(tuples, idx, 3, "rgb", 6.0, slot=slot)[:2]
    maps = make_batch(cached, idx, 3, "rgb", 6.0, slot=slot)[0]
    end = model.encoder.stage_start(stages)
    channels = model.encoder._blocks[end - 1]._project_conv.out_channels if end else model.encoder._bn0.num_features
    assert maps.shape[:4] == (n, 3, v, channels)  # (B, T, V, C', H', W'): the map that enters block `end`
    on_frames, on_maps = twin(frames, goals), model(maps, goals)
    for a, b in zip(on_frames, on_maps):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    (on_frames[0].square().sum() + on_frames[1].sum()).backward()
    (on_maps[0].square().sum() + on_maps[1].sum()).backward()
    trained = {k: p.grad for k, p in model.named_parameters() if p.requires_grad}
    assert any(k.startswith(f"encoder._blocks.{end}.") for k in trained) and "encoder._conv_head.weight" in trained
    for k, p in twin.named_parameters():
        if k in trained:
            torch.testing.assert_close(trained[k], p.grad, atol=1e-5, rtol=1e-4)
        else:  # the trunk: frozen in both
            assert k.startswith(("encoder._conv_stem", "encoder._bn0", "encoder._blocks.")) and p.grad is None, k
    assert not any(k.startswith(f"encoder._blocks.{end - 1}.") for k in trained)


@pytest.mark.slow
def test_cli_efficientnet_lite0_frozen_fine_tuned_and_from_scratch(run_dir):
    """--encoder efficientnet-lite0 starts from the packaged ImageNet weights. --freeze-encoder keeps them
    bit-identical (BatchNorm statistics too) while the LSTM trains; distilled and fine-tuned, the
    encoder moves; --pretrained none starts from the seeded random initialization. The fine-tuned student exports to ONNX and
    matches torch there (export_onnx.py's own parity check)."""
    from common.encoders import EfficientNetLite0, efficientnet_lite0_weights, load_efficientnet_lite0
    packaged = EfficientNetLite0()
    load_efficientnet_lite0(packaged, efficientnet_lite0_weights())
    packaged = packaged.state_dict()
    lite = ["--encoder", "efficientnet-lite0", "--dagger-rounds", "0", "--validation-episodes", "0"]
    out = train(run_dir, *lite, "--kd", "none", "--freeze-encoder", "--name", "lite_frozen")
    assert out.returncode == 0, out.stderr[-2000:]
    frozen, ckpt = load_student(run_dir / "lite_frozen.pt")
    torch.manual_seed(ckpt["args"]["seed"])  # the stage's initialization, rebuilt independently
    initial = StudentPolicy(**ckpt["model_args"]).state_dict()
    encoder = {k.removeprefix("encoder."): v for k, v in frozen.state_dict().items() if k.startswith("encoder.")}
    assert encoder.keys() == packaged.keys()
    for key, value in encoder.items():
        assert torch.equal(value, packaged[key]), key
    assert any(not torch.equal(v, initial[k]) for k, v in frozen.state_dict().items() if k.startswith("lstm."))
    out = train(run_dir, *lite, "--kd", "infonce", "--name", "lite_tuned")
    assert out.returncode == 0, out.stderr[-2000:]
    tuned, _ = load_student(run_dir / "lite_tuned.pt")
    changed = [k for k, v in tuned.encoder.state_dict().items() if not torch.equal(v, packaged[k])]
    assert "_conv_stem.weight" in changed and "_blocks.15._project_conv.weight" in changed
    out = train(run_dir, *lite, "--kd", "infonce", "--finetune-stages", "2", "--name", "lite_last2")
    assert out.returncode == 0 and "frozen trunk: trunk maps of" in out.stdout, out.stderr[-2000:]
    last2, _ = load_student(run_dir / "lite_last2.pt")  # blocks 11-15 (stages 6 and 7) and the head moved, no other
    moved = {k for k, v in last2.encoder.state_dict().items() if not torch.equal(v, packaged[k])}
    assert {"_blocks.11._depthwise_conv.weight", "_blocks.15._project_conv.weight", "_conv_head.weight"} <= moved
    assert all(k.startswith(("_blocks.11.", "_blocks.12.", "_blocks.13.", "_blocks.14.", "_blocks.15.", "_conv_head",
                             "_bn1")) for k in moved), sorted(moved)
    out = train(run_dir, *lite, "--kd", "none", "--pretrained", "none", "--freeze-encoder", "--name", "lite_scratch")
    assert out.returncode == 0, out.stderr[-2000:]
    scratch, _ = load_student(run_dir / "lite_scratch.pt")  # frozen at the seeded random initialization
    assert torch.equal(scratch.encoder._conv_stem.weight, initial["encoder._conv_stem.weight"])
    assert not torch.allclose(scratch.encoder._conv_stem.weight, packaged["_conv_stem.weight"])
    # The report's labels and the paper rows they stand beside (evaluate.py reads the checkpoints' own flags).
    from common.dataset import load_meta
    from common.policy_labels import describe_policy
    meta = load_meta(run_dir / "data" / "train")
    for name, method, paper_row in (
            ("lite_frozen", "RGB single, imitation only, encoder frozen at ImageNet weights (EfficientNet-Lite0)",
             "Resnet18 RGB single (frozen)"),
            ("lite_tuned", "ours (EfficientNet-Lite0, from ImageNet)", "Ours-Rnet18"),
            ("lite_scratch", "RGB single, imitation only, encoder frozen at random init (EfficientNet-Lite0)", None)):
        described = describe_policy(name, run_dir / f"{name}.pt", "planner", meta, run_dir / "data" / "train" / "meta.json")
        assert described["method"] == method and (described["paper_row"] or {}).get("method") == paper_row, described
    stage_ok("export_onnx.py", "--run-dir", run_dir, "--policies", "lite_tuned", "--latency-runs", "5", timeout=600)


def test_cli_resume_continues_the_schedule(run_dir):
    out = train(run_dir, "--name", "resumed", "--dagger-rounds", "0", "--epochs", "1")
    assert out.returncode == 0, out.stderr[-2000:]
    out = train(run_dir, "--name", "resumed", "--dagger-rounds", "1", "--epochs", "1", "--resume")
    assert out.returncode == 0, out.stderr[-2000:]
    metrics = json.loads((run_dir / "resumed_metrics.json").read_text())
    assert [h["phase"] for h in metrics["history"]] == ["epoch 0", "dagger round 0"]
    with open(run_dir / "resumed_log.csv") as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == list(range(metrics["total_steps"]))


def test_cli_cosine_schedule_spans_the_offline_phase_and_dagger(run_dir):
    """--lr-schedule cosine: the learning rate every logged step trained at is torch's CosineAnnealingLR over the
    whole run (the epoch and the DAgger round), in both parameter groups (the checkpoint's optimizer); the default,
    constant, keeps --lr-head throughout."""
    out = train(run_dir, "--lr-schedule", "cosine", "--name", "cosine", "--lr-encoder", "2e-3")
    assert out.returncode == 0, out.stderr[-2000:]
    metrics = json.loads((run_dir / "cosine_metrics.json").read_text())
    with open(run_dir / "cosine_log.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["phase"] for r in rows][-1] == "dagger round 0" and len(rows) == metrics["total_steps"]
    np.testing.assert_allclose([float(r["lr_head"]) for r in rows], cosine_reference(1e-3, len(rows)), rtol=1e-6)
    ckpt = torch.load(run_dir / "cosine.pt", weights_only=True)
    encoder_lr, head_lr = [g["lr"] for g in ckpt["optimizer"]["param_groups"]]  # the last step's
    assert (encoder_lr, head_lr) == pytest.approx((2e-3 * cosine_reference(1.0, len(rows))[-1],
                                                   1e-3 * cosine_reference(1.0, len(rows))[-1]), rel=1e-9)
    out = train(run_dir, "--name", "constant", "--dagger-rounds", "0")  # the default
    assert out.returncode == 0, out.stderr[-2000:]
    with open(run_dir / "constant_log.csv") as f:
        assert {float(r["lr_head"]) for r in csv.DictReader(f)} == {1e-3}


def test_cli_trains_a_stateful_student(run_dir):
    """--memory episode: the student whose LSTM state carries over the episode trains by truncated backpropagation
    (--batch-size streams of --sequence-length frames a step, every real frame labelled), drives its DAgger round and
    checkpoints itself as such: the step count is the offline tuples' frames in all their appearances over S x L,
    plus --dagger-steps, with lambda1 from 0.9 to 0.1 over them; --resume refuses a windowed network on it."""
    out = train(run_dir, "--memory", "episode", "--sequence-length", "4", "--name", "stateful")
    assert out.returncode == 0, out.stderr[-2000:]
    model, ckpt = load_student(run_dir / "stateful.pt")
    assert (model.memory, model.window, ckpt["args"]["sequence_length"]) == ("episode", 1, 4)
    metrics = json.loads((run_dir / "stateful_metrics.json").read_text())
    k = EpisodeDataset(run_dir / "data" / "train").meta.get("appearances_per_episode", 1)
    smoke = ckpt["args"]  # the smoke preset: 48 offline tuples, batches of 8, 1 round of 4 steps
    expected = math.ceil(smoke["max_train_samples"] * k / (smoke["batch_size"] * 4)) + smoke["dagger_steps"]
    assert metrics["total_steps"] == expected and metrics["dagger"][0]["episodes"] == 2
    assert math.isfinite(metrics["ae_train"]) and math.isfinite(metrics["ae_test"])
    with open(run_dir / "stateful_log.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == list(range(expected))
    assert float(rows[0]["lambda_con"]) == pytest.approx(0.9) and float(rows[-1]["lambda_con"]) == pytest.approx(0.1)
    out = train(run_dir, "--name", "stateful", "--resume")
    assert out.returncode == 2 and "memory = 'episode' there, 'window' asked" in out.stderr


def test_a_stateful_students_z2_on_recorded_tuples_is_its_state_along_the_episode(run_dir):
    """evaluate.py's alignment and probe read z2 at recorded tuples (common.student.dataset_z2): for a student with
    memory "episode", the LSTM's output after its episode's frames up to the tuple, written out by hand."""
    from common.student import dataset_z2, student_inputs
    torch.manual_seed(0)
    model = StudentPolicy("rgb", "single", z_dim=16, goal_dim=8, hidden=16, window=1, memory="episode").eval()
    data = EpisodeDataset(run_dir / "data" / "train")
    picks = np.array([3, int(data.starts[1]) + 2, 1, int(data.starts[1]) + 5])  # two episodes, out of order
    z = dataset_z2(model, data, picks, 6.0)
    for k, pick in enumerate(picks):
        frames, goals = student_inputs(model, data, int(pick), 6.0)  # (1, P, C, H, W): the episode up to the pick
        assert frames.shape[1] == pick - data.tuple_episode_start[pick] + 1
        with torch.no_grad():
            fused = torch.cat([model.encode_frames(frames[0]), model.goal_mlp(goals[0])], 1)
            torch.testing.assert_close(z[k], lstm_by_hand(model.lstm, fused)[-1], atol=1e-5, rtol=0)
    from common.embeddings import grad_cam  # the attention figure: the last step's action, back to its frame
    cam = grad_cam(model, *student_inputs(model, data, int(picks[1]), 6.0))
    assert cam.shape == (data.meta["image_height"], data.meta["image_width"]) and 0 <= cam.min() <= cam.max() <= 1


def test_bad_teachers_are_named(run_dir, tmp_path):
    out = train(run_dir, "--z-dim", "32", "--dagger-rounds", "0")
    assert out.returncode != 0 and "z1 of dimension 64" in out.stderr and "--z-dim is 32" in out.stderr
    empty = tmp_path / "no_teacher"
    (empty / "data").mkdir(parents=True)
    for split in ("train", "test"):
        (empty / "data" / split).symlink_to(run_dir / "data" / split)
    out = train(empty, "--dagger-rounds", "0")
    assert out.returncode != 0 and "teacher.pt does not exist" in out.stderr and "--kd none" in out.stderr
    ckpt = torch.load(run_dir / "teacher.pt", weights_only=True)
    ckpt["dataset"]["image_width"] = 999
    torch.save(ckpt, empty / "teacher.pt")
    out = train(empty, "--dagger-rounds", "0")
    assert out.returncode != 0 and "image_width = 999" in out.stderr and "image_width = 32" in out.stderr
    assert train(empty, "--kd", "none", "--dagger-rounds", "0").returncode == 0  # no teacher needed without KD


@pytest.mark.parametrize("memory", ["window", "episode"])
def test_batched_validation_is_the_validation_one_episode_at_a_time(memory):
    """common.dagger.validation_batch (a torch student's validation episodes in lock step, one forward a step, only
    its camera rendered) against the episodes one at a time as _validation_job drives them (dagger_rollout with
    beta 0, all four cameras): the same events, lengths, layouts and looks, the action error along the way to float
    rounding; for a student with memory "episode" too, each episode's state carried in the batch."""
    from common.dagger import validation_batch, validation_episode_options
    from common.scenes import TRAIN_SCENES
    torch.manual_seed(0)
    model = StudentPolicy("rgb", "single", z_dim=32, goal_dim=8, hidden=16, window=3 if memory == "window" else 1,
                          memory=memory).eval()
    camera, scenes, indices = CameraModel(width=32, height=16), tuple(TRAIN_SCENES)[:2], [0, 1, 2, 3, 4]
    env, alone = NavEnv(obs_mode="images", camera=camera, max_steps=150), []
    for i in indices:
        arrays, result = dagger_rollout(env, PlannerExpert(), WindowPolicy(model, camera.max_depth),
                                        validation_episode_options(i, scenes), 0.0, i)
        alone.append({**result, "action_error": float(np.mean((arrays["executed_action"] - arrays["action"]) ** 2))})
    envs = [NavEnv(obs_mode="images", camera=camera, max_steps=150, cameras=(0,)) for _ in indices]
    together = validation_batch(envs, [PlannerExpert() for _ in indices], WindowPolicy(model, camera.max_depth),
                                indices, scenes)
    assert len({r["steps"] for r in alone}) > 1  # episodes of different lengths share the batch
    for i, a, b in zip(indices, alone, together):
        assert b["index"] == i and b["density"] == validation_episode_options(i, scenes)["density"]
        for key in ("event", "steps", "policy_steps", "layout_seed", "goal_mode", "scene"):
            assert a[key] == b[key], (i, key)
        assert b["action_error"] == pytest.approx(a["action_error"], rel=1e-5, abs=1e-9)
