"""The Gymnasium environment: API conformance, kinematics, episode ends and the expert state."""
import math

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from common.env import (CONTROL_HZ, MAX_ANGULAR_SPEED, MAX_LINEAR_SPEED, SCAN_BEAMS, SCAN_RANGE,
                        STATE_DIM, STATE_FIELDS, NavEnv, expert_state, step_pose, to_robot_frame)
from common.geometry import GoalMotion, Layout, make_layout, ray_cast
from common.world import CameraModel

SMALL_CAMERA = CameraModel(width=32, height=16)


def _open_layout(start=(0.0, 0.0, 0.0), goal=(1.0, 0.0), cylinders=()):
    return Layout(seed=0, density=0.0, cylinders=np.array(cylinders, float).reshape(-1, 4),
                  boxes=np.zeros((0, 6)), start=np.array(start, float), goal=GoalMotion(center=goal))


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("obs_mode", ["state", "images"])
def test_passes_gymnasium_env_checker(obs_mode):
    env = NavEnv(obs_mode=obs_mode, camera=SMALL_CAMERA, render_mode="rgb_array")
    check_env(env)
    obs, _ = env.reset(seed=3)
    if obs_mode == "images":
        assert obs["rgb"].shape == (4, 16, 32, 3) and obs["depth"].shape == (4, 16, 32)
        assert obs["state"].shape == (STATE_DIM,)
    frame = env.render()
    assert frame.ndim == 3 and frame.dtype == np.uint8
    env.close()


def test_action_scaling_and_kinematics():
    dt = 1.0 / CONTROL_HZ
    forward = step_pose(np.array([0.0, 0.0, math.pi / 2]), np.array([1.0, 0.0, 0.0]), dt)
    np.testing.assert_allclose(forward, [0.0, MAX_LINEAR_SPEED * dt, math.pi / 2], atol=1e-12)
    left = step_pose(np.array([0.0, 0.0, math.pi / 2]), np.array([0.0, 1.0, 0.0]), dt)  # left of +y is -x
    np.testing.assert_allclose(left, [-MAX_LINEAR_SPEED * dt, 0.0, math.pi / 2], atol=1e-12)
    turn = step_pose(np.zeros(3), np.array([0.0, 0.0, -1.0]), dt)
    np.testing.assert_allclose(turn, [0.0, 0.0, -MAX_ANGULAR_SPEED * dt], atol=1e-12)


def test_reaching_the_goal_is_success_and_distance_is_counted():
    env = NavEnv()
    env.reset(seed=0, options={"layout": _open_layout(goal=(1.02, 0.0)), "scene": "lab"})
    for step in range(100):
        _, reward, terminated, truncated, info = env.step([1.0, 0.0, 0.0])  # 5 cm per step
        if terminated:
            break
    assert info["event"] == "success" and info["collision"] is None and not truncated
    assert info["goal_distance"] <= 0.3 and step + 1 == 15  # 0.75 m driven, 0.27 m left
    assert info["distance_moved"] == pytest.approx(0.75)
    assert reward == pytest.approx(-0.1 * info["goal_distance"])


def test_collisions_end_the_episode_and_say_which():
    env = NavEnv()
    env.reset(options={"layout": _open_layout(start=(1.5, -1.5, 0.0), goal=(-1.0, 1.0))})
    for _ in range(30):
        _, reward, terminated, _, info = env.step([1.0, 0.0, 0.0])
        if terminated:
            break
    assert info["event"] == "collision" and info["collision"] == "boundary"
    assert 2.0 - info["pose"][0] == pytest.approx(0.15, abs=0.011)  # stopped within one substep
    assert reward < -10
    env.reset(options={"layout": _open_layout(goal=(-1.0, 1.0), cylinders=[[1.0, 0.0, 0.2, 0.6]])})
    for _ in range(30):
        _, _, terminated, _, info = env.step([1.0, 0.0, 0.0])
        if terminated:
            break
    assert info["collision"] == "obstacle" and info["pose"][0] == pytest.approx(0.65, abs=0.011)


def test_time_limit_truncates():
    env = NavEnv(max_steps=5)
    env.reset(seed=1)
    for _ in range(5):
        _, _, terminated, truncated, info = env.step([0.0, 0.0, 0.0])
    assert truncated and not terminated and info["event"] == "timeout" and info["distance_moved"] == 0


def test_moving_goal_follows_its_circle_every_step():
    env = NavEnv(goal_modes=("circle",))
    _, info = env.reset(seed=4)
    goal = env.layout.goal
    assert goal.mode == "circle"
    for step in range(1, 20):
        _, _, terminated, _, info = env.step([0.0, 0.0, 0.2])
        np.testing.assert_allclose(info["goal"], goal.position(step / CONTROL_HZ))
        np.testing.assert_allclose(info["goal_local"], to_robot_frame(info["pose"], info["goal"] - info["pose"][:2]))
        if terminated:
            break


def test_expert_state_layout():
    layout = make_layout(6, 0.15, "circle")
    pose = layout.start
    goal_xy, goal_v = layout.goal.position(2.0), layout.goal.velocity(2.0)
    state = expert_state(pose, goal_xy, goal_v, layout)
    assert state.shape == (STATE_DIM,) == (sum(n for _, n in STATE_FIELDS),) and state.dtype == np.float32
    fields, i = {}, 0
    for name, size in STATE_FIELDS:
        fields[name] = state[i:i + size]
        i += size
    c, s = math.cos(pose[2]), math.sin(pose[2])
    rel = goal_xy - pose[:2]
    local = np.array([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1]])
    np.testing.assert_allclose(fields["goal_local"] * 4.0, local, rtol=1e-5)
    np.testing.assert_allclose(fields["goal_distance"] * 4.0, np.linalg.norm(rel), rtol=1e-5)
    np.testing.assert_allclose(fields["goal_bearing"], local / np.linalg.norm(local), rtol=1e-5)
    assert np.linalg.norm(fields["goal_velocity_local"]) * MAX_LINEAR_SPEED == pytest.approx(np.linalg.norm(goal_v), rel=1e-5)
    beams = pose[2] + 2 * math.pi * np.arange(SCAN_BEAMS) / SCAN_BEAMS
    np.testing.assert_allclose(fields["range_scan"], ray_cast(pose[:2], beams, layout, SCAN_RANGE) / SCAN_RANGE, rtol=1e-6)
    nearest = fields["nearest_obstacles"].reshape(-1, 3)
    present = nearest[:, 2] == 1
    assert np.all(np.linalg.norm(nearest[present, :2], axis=1) <= 1.0 + 1e-6)
    assert np.all(np.diff(np.linalg.norm(nearest[present, :2], axis=1)) >= -1e-6)  # nearest first
    assert np.all(nearest[~present] == 0)


def test_bad_inputs_name_the_value():
    with pytest.raises(ValueError, match="'pixels'"):
        NavEnv(obs_mode="pixels")
    with pytest.raises(ValueError, match="'moon'"):
        NavEnv(scenes=("lab", "moon"))
    with pytest.raises(ValueError, match="'spiral'"):
        NavEnv(goal_modes=("spiral",))
    env = NavEnv()
    with pytest.raises(ValueError, match="layout_sed"):
        env.reset(options={"layout_sed": 3})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="nan"):
        env.step([float("nan"), 0.0, 0.0])
    with pytest.raises(ValueError, match=r"0\.3"):
        env.reset(options={"density": 0.3})
