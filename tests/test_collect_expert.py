"""collect_expert.py: SAC pieces against plain references, the CLI end to end, resume and determinism."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from collect_expert import Args
from common.sac import CriticEnsemble, ReplayBuffer, SACLearner, SoftQNetwork, sample_mixed, shaped_reward, soft_update
from common.dataset import EPISODE_ARRAYS, EpisodeDataset, complete_episodes
from common.expert import PlannerExpert, SACActor, load_expert
from common.env import STATE_DIM, NavEnv
from common.world import to_omni
import stages

ROOT = Path(__file__).resolve().parents[1]


def run_stage(*argv, timeout=300):
    return stages.run_stage("collect_expert.py", *argv, preset=None, timeout=timeout)


def test_squashed_gaussian_log_prob_matches_torch_transformed_distribution():
    torch.manual_seed(0)
    actor = SACActor(state_dim=7, action_dim=3, hidden=16)
    state = torch.randn(64, 7)
    torch.manual_seed(1)
    action, log_prob, deterministic = actor.get_action(state)
    mean, log_std = actor(state)
    reference = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()), [torch.distributions.TanhTransform(cache_size=1)])
    torch.manual_seed(1)
    ref_action = reference.rsample()
    np.testing.assert_allclose(action.detach(), ref_action.detach(), atol=1e-6)
    expected = reference.log_prob(ref_action).sum(-1, keepdim=True)
    # Ours adds 1e-6 inside log(1 - tanh^2) for stability; away from |a| = 1 that is negligible.
    keep = (action.abs() < 0.999).all(1)
    np.testing.assert_allclose(log_prob[keep].detach(), expected[keep].detach(), atol=2e-3)
    np.testing.assert_allclose(deterministic.detach(), torch.tanh(mean).detach())
    assert action.abs().max() < 1


def test_soft_update_is_the_polyak_average():
    torch.manual_seed(0)
    source, target = SoftQNetwork(5, 3, 8), SoftQNetwork(5, 3, 8)
    before = [p.clone() for p in target.parameters()]
    soft_update(target, source, 0.1)
    for b, s, t in zip(before, source.parameters(), target.parameters()):
        torch.testing.assert_close(t, 0.1 * s + 0.9 * b)


def test_the_batched_twin_critic_equals_two_separate_critics():
    torch.manual_seed(0)
    separate = [SoftQNetwork(7, 3, 16), SoftQNetwork(7, 3, 16)]
    batched = CriticEnsemble(2, 7, 3, 16).load_networks(separate)
    state, action = torch.randn(9, 7), torch.rand(9, 3) * 2 - 1
    q = batched(state, action)  # (2, 9, 1)
    for m, net in enumerate(separate):
        torch.testing.assert_close(q[m], net(state, action))
    # Gradients of the same loss (the two MSEs summed) against the same targets, member by member.
    target = torch.randn(9, 1)
    (F.mse_loss(separate[0](state, action), target) + F.mse_loss(separate[1](state, action), target)).backward()
    (F.mse_loss(q, target.expand_as(q), reduction="sum") / 9).backward()
    for m, net in enumerate(separate):
        layers = [net.encoder.net[0], net.encoder.net[2], net.head[0], net.head[2]]
        for k, linear in enumerate(layers):
            torch.testing.assert_close(batched.weights[k].grad[m], linear.weight.grad.T)
            torch.testing.assert_close(batched.biases[k].grad[m, 0], linear.bias.grad)


def test_the_critic_layer_norm_is_torchs_layer_norm_per_member():
    torch.manual_seed(1)
    critic = CriticEnsemble(3, 7, 3, 16, layer_norm=True)
    with torch.no_grad():
        critic.norms[0].uniform_(0.5, 1.5), critic.norms[1].uniform_(-0.2, 0.2)
    state, action = torch.randn(5, 7), torch.rand(5, 3)
    for m in range(3):
        x = state
        for k in range(4):
            if k == 2:
                x = torch.cat([x, action], 1)
            x = x @ critic.weights[k][m] + critic.biases[k][m]
            if k < 3:
                norm = torch.nn.LayerNorm(16)
                norm.weight.data, norm.bias.data = critic.norms[0][k, m, 0], critic.norms[1][k, m, 0]
                x = torch.relu(norm(x))
        torch.testing.assert_close(critic(state, action)[m], x)


def test_demonstrations_fill_their_fraction_of_every_batch():
    rng = np.random.default_rng(0)
    online, demos = ReplayBuffer(100, 2, 3, rng), ReplayBuffer(100, 2, 3, rng)
    demos.add(np.zeros((5, 2)), np.zeros((5, 2)), np.zeros((5, 3)), np.ones(5), np.zeros(5))
    assert (sample_mixed(online, demos, 16, 0.5)[3] == 1).all()  # nothing online yet: all demonstrations
    demos = ReplayBuffer(100, 2, 3, rng)
    online.add(np.zeros((50, 2)), np.zeros((50, 2)), np.zeros((50, 3)), np.zeros(50), np.zeros(50))
    assert (sample_mixed(online, demos, 256, 0.5)[3] == 0).all()  # no demonstrations yet: all online
    demos.add(np.zeros((20, 2)), np.zeros((20, 2)), np.zeros((20, 3)), np.ones(20), np.zeros(20))
    for fraction, batch in ((0.5, 256), (0.25, 256), (0.3, 33), (0.0, 64)):
        rewards = sample_mixed(online, demos, batch, fraction)[3]
        assert len(rewards) == batch and int(rewards.sum()) == round(fraction * batch)


def test_sac_learner_fits_terminal_rewards_and_polyak_averages_its_target():
    torch.manual_seed(0)
    args = Args(hidden=32, critics=4, critic_layer_norm=True, policy_frequency=2)
    sac = SACLearner(args, state_dim=7)
    # Terminal transitions: the TD target is the reward itself, so the critic loss is (Q - r)^2.
    batch = [torch.randn(64, 7), torch.rand(64, 3) * 2 - 1, torch.randn(64, 7), torch.randn(64, 1), torch.ones(64, 1)]

    def loss():
        with torch.no_grad():
            return float(((sac.critic(batch[0], batch[1]) - batch[3]) ** 2).mean())
    before = loss()
    for _ in range(150):
        sac.update(*batch)
    assert sac.updates == 150 and loss() < 0.5 * before
    # The target network follows the critic by Polyak averaging (not a copy).
    assert not torch.equal(sac.critic_target.weights[0], sac.critic.weights[0])


def test_behaviour_cloning_counts_only_the_labelled_rows():
    torch.manual_seed(0)
    sac = SACLearner(Args(hidden=16), state_dim=5)
    deterministic, labels = torch.rand(8, 3) * 2 - 1, torch.rand(8, 3) * 2 - 1
    labels[::2] = float("nan")  # rows without a planner action
    expected = F.mse_loss(deterministic[1::2], labels[1::2])
    torch.testing.assert_close(sac.behaviour_cloning(torch.zeros(8, 5), labels, deterministic), expected)
    assert sac.behaviour_cloning(torch.zeros(8, 5), torch.full((8, 3), float("nan")), deterministic) == 0


@pytest.mark.slow
def test_cloning_pretraining_and_the_bc_term_pull_the_actor_to_the_planners_actions():
    torch.manual_seed(0)
    obs = torch.randn(128, 7)
    labels = torch.tanh(obs[:, :3])  # a planner the actor can represent
    def mse(sac):
        with torch.no_grad():
            return float(F.mse_loss(sac.actor.get_action(obs)[2], labels))
    cloned = SACLearner(Args(hidden=32), state_dim=7)
    before = mse(cloned)
    cloned.pretrain_actor(lambda: (obs, None, None, None, None, labels), 300)
    assert mse(cloned) < 0.2 * before
    # In SAC's update: the same batch, with and without the term (terminal transitions, random rewards).
    batch = [obs, torch.rand(128, 3) * 2 - 1, obs, torch.randn(128, 1), torch.ones(128, 1), labels]
    final = {}
    for weight in (0.0, 10.0):
        torch.manual_seed(1)
        sac = SACLearner(Args(hidden=32, bc_weight=weight), state_dim=7)
        for _ in range(200):
            sac.update(*batch)
        final[weight] = mse(sac)
    assert final[10.0] < 0.5 * final[0.0], final


def test_detour_ratio_is_one_in_the_open_and_bounded_below_by_geometry_behind_a_wall():
    from common.expert import detour_ratio
    from common.geometry import GoalMotion, Layout
    open_arena = Layout(seed=0, density=0.0, cylinders=np.zeros((0, 4)), boxes=np.zeros((0, 6)),
                        start=np.array([-1.0, -1.0, 0.0]), goal=GoalMotion(center=(1.2, 0.8)))
    assert 0.9 < detour_ratio(open_arena, PlannerExpert()) < 1.1  # the grid's metric is within ~8% of Euclidean
    # A wall x in [-0.1, 0.1], y in [-1.5, 1.5] between start (-1, 0) and goal (1, 0): any path passes
    # y >= 1.5 or <= -1.5, so it is at least 2 * hypot(1, 1.5) = 3.6 m long against 2 m straight.
    wall = Layout(seed=0, density=0.0, cylinders=np.zeros((0, 4)), boxes=np.array([[0.0, 0.0, 0.1, 1.5, 0.0, 0.5]]),
                  start=np.array([-1.0, 0.0, 0.0]), goal=GoalMotion(center=(1.0, 0.0)))
    assert detour_ratio(wall, PlannerExpert()) > 0.92 * 3.6 / 2  # less the grid's slack


def test_path_features_point_at_the_goal_in_the_open_and_round_a_wall_behind_it():
    from common.env import ARENA_SCALE, to_robot_frame
    from common.expert import path_features
    from common.geometry import GoalMotion, Layout
    open_arena = Layout(seed=0, density=0.0, cylinders=np.zeros((0, 4)), boxes=np.zeros((0, 6)),
                        start=np.array([-1.0, -1.0, 0.0]), goal=GoalMotion(center=(1.2, 0.8)))
    planner = PlannerExpert()
    planner.reset(open_arena)
    for yaw in (0.0, 1.0, -2.5):  # the robot frame turns with the robot
        pose, goal = np.array([-1.0, -1.0, yaw]), np.array([1.2, 0.8])
        f = path_features(planner, pose, goal)
        bearing = to_robot_frame(pose, goal - pose[:2])
        bearing /= np.linalg.norm(bearing)
        np.testing.assert_allclose(f[:2], bearing, atol=1e-5)  # the goal in sight: the target is the goal
        assert abs(f[2]) < 0.09 * np.hypot(2.2, 1.8) / ARENA_SCALE  # the grid's metric is within ~8% of Euclidean
    # A wall x in [-0.1, 0.1], y in [-2, 1.2] from the arena's lower edge between start (-1, 0.6) and goal
    # (1, 0.6): the only way is above y = 1.2, to the robot's left, and at least 2 hypot(1, 0.6) long.
    wall = Layout(seed=0, density=0.0, cylinders=np.zeros((0, 4)), boxes=np.array([[0.0, -0.4, 0.1, 1.6, 0.0, 0.5]]),
                  start=np.array([-1.0, 0.6, 0.0]), goal=GoalMotion(center=(1.0, 0.6)))
    planner.reset(wall)
    pose, goal = np.array([-1.0, 0.6, 0.0]), np.array([1.0, 0.6])  # facing the goal: x forward, y left (+y world)
    f = path_features(planner, pose, goal)
    assert f[1] > 0.5  # the way round is to the left (up), where the straight line points dead ahead (y = 0)
    assert f[2] > (0.92 * 2 * np.hypot(1.0, 0.6) - 2.0) / ARENA_SCALE  # less the grid's slack


def test_planner_target_equals_the_segment_by_segment_search_it_replaces():
    """PlannerExpert.target checks the lines of sight of the path's cells in one pass (issue 46); the loop before
    checked them one segment at a time and stopped at the first out of sight: the same target on driven poses."""
    from common.geometry import GRID_RESOLUTION

    def reference(planner, pose, goal_xy):  # the search as it was, segment by segment
        free, field, robot_cell = planner._plan(pose[:2], goal_xy)
        if planner._line_of_sight(free, pose[:2], goal_xy):
            return goal_xy
        cell = robot_cell
        target = planner._cell_xy(cell)
        for step in range(int(2 * planner.lookahead / GRID_RESOLUTION)):
            best = planner._downhill(field, cell)
            if field[best] >= field[cell]:
                break
            cell = best
            point = planner._cell_xy(cell)
            if step > 0 and (np.linalg.norm(point - pose[:2]) > planner.lookahead
                             or not planner._line_of_sight(free, pose[:2], point)):
                break
            target = point
        return target

    env, planner, rng = NavEnv(), PlannerExpert(), np.random.default_rng(0)
    hidden = 0
    for i in range(6):
        obs, info = env.reset(seed=i, options={"layout_seed": 2_000_000 + i, "density": 0.2,
                                               "goal_mode": ("static", "circle")[i % 2]})
        planner.reset(env.layout)
        for _ in range(60):
            pose, goal = info["pose"], info["goal"]
            expected = reference(planner, pose, goal)
            assert np.array_equal(planner.target(pose, goal), expected)
            hidden += not np.array_equal(expected, goal)
            segments = rng.uniform(-2, 2, (8, 2))  # and the batched lines of sight one by one
            free = planner.grids[i % 3]
            assert list(planner._lines_of_sight(free, pose[:2], segments)) == [
                planner._line_of_sight(free, pose[:2], b) for b in segments]
            obs, _, terminated, truncated, info = env.step(planner.act(obs, pose, goal) + rng.normal(0, 0.3, 3))
            if terminated or truncated:
                break
    assert hidden > 20  # the goal out of sight often: the path search decided those targets


def test_planner_wavefront_equals_the_shifted_copies_it_replaces():
    """The distance field by OpenCV's dilation against the wavefront as it was (numpy's shifted copies, layer by
    layer: 4 neighbours on odd steps, 8 on even ones), on random grids with goals at the edges and corners too."""
    def reference(free, goal_cell):
        field, frontier, distance = np.full(free.shape, np.inf), np.zeros(free.shape, bool), 0
        frontier[goal_cell], field[goal_cell] = True, 0
        while frontier.any():
            distance += 1
            grown = frontier.copy()
            grown[1:] |= frontier[:-1]
            grown[:-1] |= frontier[1:]
            grown[:, 1:] |= frontier[:, :-1]
            grown[:, :-1] |= frontier[:, 1:]
            if distance % 2 == 0:
                grown[1:, 1:] |= frontier[:-1, :-1]
                grown[:-1, :-1] |= frontier[1:, 1:]
                grown[1:, :-1] |= frontier[:-1, 1:]
                grown[:-1, 1:] |= frontier[1:, :-1]
            frontier = grown & free & np.isinf(field)
            field[frontier] = distance
        return field

    rng, planner = np.random.default_rng(0), PlannerExpert()
    for trial in range(30):
        free = rng.random((80, 80)) < rng.uniform(0.55, 0.95)
        goal = [(0, 0), (79, 40), (0, 79), tuple(rng.integers(0, 80, 2))][trial % 4]
        free[goal] = True
        planner.grids, planner._fields = [free], {}
        field = planner._distance_field(0, goal)
        assert np.array_equal(field, reference(free, goal)), trial
        assert np.isfinite(field).sum() > 1


def test_replay_buffer_keeps_the_newest_transitions():
    rb = ReplayBuffer(5, 2, 3, np.random.default_rng(0))
    for k in range(7):
        rb.add(np.full((1, 2), k), np.full((1, 2), k + 1), np.zeros((1, 3)), np.array([k]), np.array([0]))
    assert rb.full and sorted(rb.obs[:, 0]) == [2, 3, 4, 5, 6]
    obs, _, next_obs, rewards, _, labels = rb.sample(50)
    assert torch.isnan(labels).all()  # added without labels
    torch.testing.assert_close(next_obs[:, 0], obs[:, 0] + 1)
    torch.testing.assert_close(rewards[:, 0], obs[:, 0])
    rb.add(np.full((5, 2), 9), np.full((5, 2), 10), np.zeros((5, 3)), np.zeros(5), np.zeros(5), labels=np.full((5, 3), 0.5))
    assert (rb.sample(20)[5] == 0.5).all()  # every row replaced, each with its label


def test_reward_never_makes_crashing_attractive():
    """Standing still forever (facing the goal) must be worth more than crashing at once: the
    per-step terms are bounded so that their discounted sum stays above the -10 penalty."""
    from collect_expert import Args
    args = Args()
    worst_standing_still = -args.distance_reward_scale * 4 * np.sqrt(2) - args.proximity_penalty
    assert worst_standing_still / (1 - args.gamma) > -args.collision_penalty
    info = {"goal_local": np.array([1.0, 0.0]), "goal_distance": 1.0, "event": None}
    assert shaped_reward(-0.01, 0.0, info, 1.0, args) == pytest.approx(-0.01)  # facing, no progress, clear
    info_back = {"goal_local": np.array([-1.0, 0.0]), "goal_distance": 0.95, "event": None}
    assert shaped_reward(0.0, 0.05, info_back, 1.0, args) == pytest.approx(args.progress_reward * 0.05 - args.heading_reward)
    near = shaped_reward(0.0, 0.0, info, 0.15, args)  # half the proximity margin
    assert near == pytest.approx(-0.5 * args.proximity_penalty)


def test_the_clearance_term_pushes_away_from_what_is_near_as_the_geometry_says():
    """planner-clearance's push (PlannerExpert.repulsion): a cylinder of radius 0.2 at the origin and a robot
    (radius 0.15) whose edge is g from it: (1 - g / c) along the line from the cylinder's centre, nothing beyond c;
    next to a wall as well, the two pushes add. The action keeps the planner's heading term and its speed cap."""
    from common.expert import CLEARANCE_M, make_expert
    from common.geometry import ARENA_HALF, GoalMotion, Layout
    layout = Layout(seed=0, density=0.0, cylinders=np.array([[0.0, 0.0, 0.2, 0.5]]), boxes=np.zeros((0, 6)),
                    start=np.array([-1.0, 0.0, 0.0]), goal=GoalMotion(center=(1.5, 1.5)))
    planner = PlannerExpert(clearance=0.2)
    planner.reset(layout)
    for gap, bearing in ((0.05, 0.3), (0.15, 2.0), (0.25, -1.0)):
        direction = np.array([np.cos(bearing), np.sin(bearing)])
        push = planner.repulsion(direction * (0.2 + 0.15 + gap))
        np.testing.assert_allclose(push, max(1 - gap / 0.2, 0) * direction, atol=1e-9)
    beside_wall = np.array([0.0, ARENA_HALF - 0.15 - 0.1])  # 0.1 from the top wall, far from the cylinder
    np.testing.assert_allclose(planner.repulsion(beside_wall), [0, -0.5], atol=1e-9)
    corner = np.array([ARENA_HALF - 0.2, ARENA_HALF - 0.2])  # 0.05 from two walls
    np.testing.assert_allclose(planner.repulsion(corner), [-0.75, -0.75], atol=1e-9)
    plain, wide = PlannerExpert(), make_expert("planner-clearance")
    plain.reset(layout)
    wide.reset(layout)
    assert wide.clearance == CLEARANCE_M
    pose, goal = np.array([0.0, -0.4, 0.0]), np.array([1.5, 1.5])  # 0.05 below the cylinder's edge, goal far away
    a, b = plain.act(None, pose, goal), wide.act(None, pose, goal)
    assert a[2] == b[2] and np.linalg.norm(b[:2]) <= 1 + 1e-6 and b[1] < a[1]  # pushed down, away from it


def test_planner_reaches_goals():
    env, planner = NavEnv(), PlannerExpert()
    successes = 0
    for i in range(8):
        obs, info = env.reset(seed=i, options={"layout_seed": 1_000_000 + i, "goal_mode": ("static", "circle")[i % 2]})
        planner.reset(env.layout)
        while True:
            obs, _, terminated, truncated, info = env.step(planner.act(obs, info["pose"], info["goal"]))
            if terminated or truncated:
                break
        successes += info["event"] == "success"
    assert successes >= 7


@pytest.mark.slow
def test_smoke_run_end_to_end(tmp_path):
    run = tmp_path / "run"
    out = run_stage("--preset", "smoke", "--run-dir", str(run))
    assert out.returncode == 0, out.stderr[-3000:]
    actor = load_expert(run / "expert.pt")
    assert isinstance(actor, SACActor)
    report = json.loads((run / "expert_eval.json").read_text())
    for kind in ("sac", "planner"):
        s = report[kind]
        assert s["all"]["episodes"] == 4
        assert s["all"]["success_rate"] + s["all"]["collision_rate"] + s["all"]["timeout_rate"] == pytest.approx(1)
        assert {"goal_static", "goal_circle", "density_0.05-0.10"} <= set(s)
        for mode in ("static", "circle"):  # goals behind obstacles apart: the two groups partition the mode
            parts = [s[f"goal_{mode}_detour_{side}_1.2"]["episodes"] for side in ("at_most", "over")]
            assert sum(parts) == s[f"goal_{mode}"]["episodes"]
    for split, minimum in (("train", 60), ("test", 30)):
        data = EpisodeDataset(run / "data" / split)
        assert len(data) >= minimum and data.meta["counts"]["tuples"] == len(data)
        assert data.meta["image_width"] == 32 and data.meta["expert"] == "sac"
        rgb, depth = data.views(len(data) - 1)
        assert rgb.shape == (4, 16, 32, 3) and depth.shape == (4, 16, 32)
        np.testing.assert_array_equal(data.omni_depth(len(data) - 1), to_omni(depth))
    # Training is skipped the second time; a mismatched image size is refused, nothing touched.
    before = (run / "expert.pt").stat().st_mtime_ns
    out = run_stage("--preset", "smoke", "--run-dir", str(run), "--phases", "sac", "record", "--image-width", "40")
    assert out.returncode != 0 and "image_width" in out.stderr and "meta.json" in out.stderr
    assert (run / "expert.pt").stat().st_mtime_ns == before


@pytest.mark.slow
def test_smoke_sac_runs_with_every_new_flag(tmp_path):
    out = run_stage("--preset", "smoke", "--run-dir", str(tmp_path / "run"), "--phases", "sac", "--critics", "3",
                    "--critic-layer-norm", "--demo-fraction", "0.5", "--updates-per-step", "1.0",
                    "--bc-weight", "0.4", "--bc-pretrain-steps", "20", "--planner-labels",
                    "--total-env-steps", "600", "--validation-interval", "600")  # half the smoke run: one validation
    assert out.returncode == 0, out.stderr[-3000:]
    assert "behaviour cloning: 20 actor steps" in out.stdout + out.stderr
    ckpt = torch.load(tmp_path / "run" / "expert.pt", weights_only=True)
    assert ckpt["args"]["critics"] == 3 and ckpt["args"]["demo_fraction"] == 0.5 and ckpt["updates"] > 0
    assert ckpt["args"]["bc_weight"] == 0.4 and ckpt["args"]["planner_labels"]
    curve = ckpt["learning_curve"]  # the cloned actor is validated before SAC's first update, then again at 600
    assert [row["updates"] == 0 for row in curve] == [True, False] and curve[0]["env_steps"] == 400
    assert isinstance(load_expert(tmp_path / "run" / "expert.pt"), SACActor)
    out = run_stage("--preset", "smoke", "--run-dir", str(tmp_path / "plain"), "--phases", "sac", "--no-path-state",
                    "--total-env-steps", "500", "--validation-interval", "500")  # the world's state alone, as S1-S4
    assert out.returncode == 0, out.stderr[-3000:]
    plain = load_expert(tmp_path / "plain" / "expert.pt")
    assert not plain.path_state and plain.encoder.net[0].in_features == STATE_DIM


@pytest.mark.slow
def test_path_state_expert_records_its_layout_and_acts_on_the_extended_state(tmp_path):
    from common.expert import PATH_STATE_DIM, SACExpert, make_expert, path_features
    out = run_stage("--preset", "smoke", "--run-dir", str(tmp_path / "run"), "--phases", "sac", "eval",  # the default
                    "--total-env-steps", "600", "--validation-interval", "600", "--eval-episodes", "2")
    assert out.returncode == 0, out.stderr[-3000:]
    ckpt = torch.load(tmp_path / "run" / "expert.pt", weights_only=True)
    assert ckpt["model_args"]["state_dim"] == STATE_DIM + PATH_STATE_DIM and ckpt["args"]["path_state"]
    assert ckpt["state_layout"][-2:] == [["path_direction", 2], ["path_excess", 1]]
    assert json.loads((tmp_path / "run" / "expert_eval.json").read_text())["sac"]["all"]["episodes"] == 2
    expert = make_expert("sac", tmp_path / "run" / "expert.pt")
    assert isinstance(expert, SACExpert) and expert.path_state
    env, reference = NavEnv(obs_mode="state"), PlannerExpert()  # a planner of its own computes the features
    obs, info = env.reset(options={"layout_seed": 7, "goal_mode": "circle", "density": 0.15})
    expert.reset(env.layout), reference.reset(env.layout)
    for _ in range(5):
        state = np.concatenate([obs, path_features(reference, info["pose"], info["goal"])])
        with torch.no_grad():
            expected = expert.actor.get_action(torch.as_tensor(state)[None])[2][0].numpy()
        action = expert.act(obs, info["pose"], info["goal"])
        np.testing.assert_allclose(action, expected, atol=1e-6)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break


def _episode_arrays(split_dir):
    return {i: {n: np.load(d / f"{n}.npy") for n in EPISODE_ARRAYS} for i, d in complete_episodes(split_dir).items()}


@pytest.mark.slow
def test_interrupted_collection_resumes_to_the_same_dataset(tmp_path):
    """Kill a recording mid-way (SIGKILL), run it again: every episode once, none lost, and the
    result is identical, array for array, to an uninterrupted run with the same seed."""
    common = ["--preset", "smoke", "--expert", "planner", "--phases", "record", "--train-tuples", "400",
              "--test-tuples", "20", "--workers", "2", "--eval-max-steps", "60"]
    interrupted = tmp_path / "interrupted"
    proc = subprocess.Popen([sys.executable, str(ROOT / "collect_expert.py"), *common, "--run-dir", str(interrupted)],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    while len(complete_episodes(interrupted / "data" / "train")) < 3 and time.time() < deadline:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the stage and its workers, mid-episode
    proc.wait()
    partial = complete_episodes(interrupted / "data" / "train")
    assert 3 <= len(partial)
    out = run_stage(*common, "--run-dir", str(interrupted))
    assert out.returncode == 0, out.stderr[-3000:]
    fresh = tmp_path / "fresh"
    assert run_stage(*common, "--run-dir", str(fresh)).returncode == 0
    for split in ("train", "test"):
        a, b = _episode_arrays(interrupted / "data" / split), _episode_arrays(fresh / "data" / split)
        assert sorted(a) == sorted(b) == list(range(len(a)))  # contiguous, each index once
        for i in a:
            for name in EPISODE_ARRAYS:
                np.testing.assert_array_equal(a[i][name], b[i][name], err_msg=f"{split} episode {i} {name}")
        assert not list((interrupted / "data" / split).glob(".tmp_*"))
    assert sum(len(v["action"]) for v in _episode_arrays(fresh / "data" / "train").values()) >= 400


def test_bad_inputs_are_named(recorded_run, tmp_path):
    run = recorded_run  # a private copy of conftest's smoke planner recording: this test damages it
    episode = sorted(complete_episodes(run / "data" / "train").values())[0]
    rgb = episode / "rgb.npy"
    rgb.write_bytes(rgb.read_bytes()[:200])  # truncate
    with pytest.raises(ValueError, match="rgb.npy"):
        EpisodeDataset(run / "data" / "train")
    with pytest.raises(FileNotFoundError, match="meta.json"):
        EpisodeDataset(run / "data" / "nothing")
    ckpt = {"actor": SACActor(10, 3, 8).state_dict(), "model_args": {"state_dim": 10, "action_dim": 3, "hidden": 8},
            "state_layout": [["goal_local", 2], ["range_scan", 8]]}
    torch.save(ckpt, tmp_path / "old_expert.pt")
    with pytest.raises(ValueError, match="state layout"):
        load_expert(tmp_path / "old_expert.pt")
    out = run_stage("--preset", "smoke", "--run-dir", str(run), "--shard", "3/2", "--phases", "record", "--expert", "planner")
    assert out.returncode != 0 and "3/2" in out.stderr


@pytest.mark.slow
def test_two_shards_at_once_then_damaged_episodes_found_by_verify_and_recorded_again(tmp_path):
    """Two shards record into one dataset at the same time: both finish, nothing lost. Then a truncated
    episode.json and an array whose bytes changed (same length, so only the checksum can tell) are
    named by --verify (exit 2) and re-recorded, identical to the originals, by a re-run."""
    run = tmp_path / "run"
    common = ["--preset", "smoke", "--expert", "planner", "--phases", "record", "--run-dir", str(run), "--workers", "1"]
    procs = [subprocess.Popen([sys.executable, str(ROOT / "collect_expert.py"), *common, "--shard", f"{k}/2"], cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for k in range(2)]
    for proc in procs:
        assert proc.wait(timeout=300) == 0, proc.stderr.read()[-2000:]
    for split in ("train", "test"):
        found = sorted(complete_episodes(run / "data" / split))
        for k in range(2):  # each shard's episodes k, k + 2, k + 4, ...: all there, each once, none lost
            mine = [i for i in found if i % 2 == k]
            assert mine and mine == list(range(k, k + 2 * len(mine), 2))
        assert not list((run / "data" / split).glob(".tmp_*"))
    assert run_stage(*common, "--verify").returncode == 0
    original = _episode_arrays(run / "data" / "train")
    episodes = sorted(complete_episodes(run / "data" / "train").values())
    (episodes[0] / "episode.json").write_text('{"index": 0, "len')  # cut mid-write
    depth = bytearray((episodes[1] / "depth_mm.npy").read_bytes())
    depth[-1] ^= 0xFF  # one flipped byte: a readable array of the right shape, with other values
    (episodes[1] / "depth_mm.npy").write_bytes(bytes(depth))
    out = run_stage(*common, "--verify")
    assert out.returncode == 2 and "episode_000000/episode.json" in out.stderr and "checksum" in out.stderr
    assert "episode_000001/depth_mm.npy" in out.stderr and "Traceback" not in out.stderr
    for k in range(2):  # each shard re-records its own damaged episode
        out = run_stage(*common, "--shard", f"{k}/2")
        assert out.returncode == 0, out.stderr[-3000:]
    assert run_stage(*common, "--verify").returncode == 0
    again = _episode_arrays(run / "data" / "train")
    assert sorted(again) == sorted(original)
    for i in original:
        for name in EPISODE_ARRAYS:
            np.testing.assert_array_equal(again[i][name], original[i][name], err_msg=f"episode {i} {name}")
