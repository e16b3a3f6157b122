"""The navigation task as a Gymnasium environment (paper Section IV-A).

An omnidirectional disc robot drives kinematically at CONTROL_HZ towards a static or circling goal
in a 4 m x 4 m arena; an episode ends on success (goal within GOAL_RADIUS = 0.3 m, no collision),
on collision with an obstacle or the boundary, or at the time limit (truncation).

Action: a = [vx, vy, omega] in [-1, 1]^3, robot frame (x forward, y left). The executed body
velocity is (vx, vy) * max_linear_speed (m/s, per axis) and omega * max_angular_speed (rad/s).

Observation, by `obs_mode`:
- 'state': the expert's state vector, float32 (STATE_DIM,), laid out as STATE_FIELDS.
- 'images': a dict with 'state' as above (zeros with observe_state=False, for policies that never read
  it), 'goal' (2,) float32 (the goal in the robot frame, m), 'rgb' (4, H, W, 3) uint8 and 'depth'
  (4, H, W) float32 m from the world's four cameras (only those in `cameras` are rendered, the others
  are zero: a front-camera policy needs camera 0 alone).

`info` every step: 'event' (None while running, then 'success', 'collision' or 'timeout'),
'collision' (None, 'obstacle' or 'boundary'), 'distance_moved' (m, path length so far),
'goal_distance' (m), 'pose' (x, y, yaw), 'goal' (world xy), 'goal_local' (robot-frame xy),
'layout_seed', 'goal_mode', 'scene', 'step'.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from common.geometry import (ARENA_HALF, GOAL_MODES, GOAL_RADIUS, Layout, closest_obstacle_points,
                             first_collision, make_layout, ray_cast, wrap_angle)
from common.scenes import TRAIN_SCENES, episode_appearances, get_scene
from common.world import CameraModel, World, preview_image, top_down_map

CONTROL_HZ = 10.0  # actions per second
MAX_LINEAR_SPEED = 0.5  # m/s along each robot axis at |a| = 1
MAX_ANGULAR_SPEED = 1.5  # rad/s at |a| = 1
SUBSTEPS = 5  # collision is checked after each fifth of a control step (<= 1.5 cm of travel)

# The expert's state (paper III-F: relative positions of obstacles and of the goal, robot frame).
ARENA_SCALE = 4.0  # m; positions are divided by it
SCAN_BEAMS = 32  # range readings at yaw + k * 360/32 degrees, k = 0 is straight ahead, CCW
SCAN_RANGE = 2.0  # m; readings and obstacle points are clipped/scaled by it
NEAREST_OBSTACLES = 4
STATE_FIELDS = (
    ("goal_local", 2),  # goal xy in the robot frame / ARENA_SCALE
    ("goal_distance", 1),  # / ARENA_SCALE
    ("goal_bearing", 2),  # cos, sin of the goal's bearing in the robot frame
    ("goal_velocity_local", 2),  # goal velocity in the robot frame / MAX_LINEAR_SPEED (0 if static)
    ("range_scan", SCAN_BEAMS),  # distance from the robot centre to the first obstacle or wall / SCAN_RANGE, <= 1
    ("nearest_obstacles", 3 * NEAREST_OBSTACLES),  # per obstacle, nearest first: closest footprint point
    #   in the robot frame / SCAN_RANGE, then 1; obstacles farther than SCAN_RANGE (or missing): 0, 0, 0
)
STATE_DIM = sum(size for _, size in STATE_FIELDS)
STATE_BOUND = 10.0


def to_robot_frame(pose, xy) -> np.ndarray:
    """World-frame vector(s) xy (..., 2) relative to the robot -> robot frame (x forward, y left)."""
    cos, sin = np.cos(pose[2]), np.sin(pose[2])
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack([cos * xy[..., 0] + sin * xy[..., 1], -sin * xy[..., 0] + cos * xy[..., 1]], axis=-1)


def step_pose(pose, action, dt: float, max_linear_speed: float = MAX_LINEAR_SPEED,
              max_angular_speed: float = MAX_ANGULAR_SPEED) -> np.ndarray:
    """Integrate a body-frame velocity command for dt seconds (midpoint heading): (3,) -> (3,)."""
    vx, vy = action[0] * max_linear_speed, action[1] * max_linear_speed
    omega = action[2] * max_angular_speed
    yaw_mid = pose[2] + 0.5 * omega * dt
    c, s = np.cos(yaw_mid), np.sin(yaw_mid)
    return np.array([pose[0] + (c * vx - s * vy) * dt, pose[1] + (s * vx + c * vy) * dt,
                     wrap_angle(pose[2] + omega * dt)])


def expert_state(pose, goal_xy, goal_velocity, layout: Layout) -> np.ndarray:
    """The expert's fixed-size state vector (STATE_DIM,) float32, laid out as STATE_FIELDS."""
    goal_local = to_robot_frame(pose, np.asarray(goal_xy) - pose[:2])
    distance = float(np.linalg.norm(goal_local))
    bearing = np.arctan2(goal_local[1], goal_local[0])
    velocity_local = to_robot_frame(pose, goal_velocity) / MAX_LINEAR_SPEED
    angles = pose[2] + 2 * np.pi * np.arange(SCAN_BEAMS) / SCAN_BEAMS
    scan = ray_cast(pose[:2], angles, layout, SCAN_RANGE) / SCAN_RANGE
    nearest = np.zeros((NEAREST_OBSTACLES, 3))
    if layout.num_obstacles:
        points, distances = closest_obstacle_points(pose[:2], layout)
        order = np.argsort(distances)[:NEAREST_OBSTACLES]
        order = order[distances[order] <= SCAN_RANGE]
        nearest[:len(order), :2] = to_robot_frame(pose, points[order] - pose[:2]) / SCAN_RANGE
        nearest[:len(order), 2] = 1.0
    return np.concatenate([goal_local / ARENA_SCALE, [distance / ARENA_SCALE],
                           [np.cos(bearing), np.sin(bearing)], velocity_local, scan,
                           nearest.ravel()]).astype(np.float32)


class NavEnv(gym.Env):
    """Goal reaching with obstacle avoidance in the PyBullet arena (see the module docstring).

    Layouts come from `make_layout(seed, density, goal_mode)`: the seed is drawn from
    `layout_seed_range` with the env's RNG unless reset(options=...) names one (or passes a
    Layout). Disjoint seed ranges give disjoint train and held-out layouts.

    Reward (the paper's Eq. 7): r = -distance_reward_scale * d - collision_penalty on an
    obstacle hit - collision_penalty on a boundary hit, with d the robot-goal distance in metres.
    """
    metadata = {"render_modes": ["rgb_array"], "render_fps": int(CONTROL_HZ)}
    RESET_OPTIONS = ("layout", "layout_seed", "density", "goal_mode", "scene")

    def __init__(self, obs_mode: str = "state", camera: CameraModel | None = None,
                 scenes=tuple(TRAIN_SCENES), goal_modes=GOAL_MODES, density=None,
                 layout_seed_range=(0, 2 ** 31 - 1), max_steps: int = 300, robot_radius: float = 0.15,
                 distance_reward_scale: float = 0.1, collision_penalty: float = 10.0,
                 max_linear_speed: float = MAX_LINEAR_SPEED, max_angular_speed: float = MAX_ANGULAR_SPEED,
                 render_mode: str | None = None, cameras=(0, 1, 2, 3), observe_state: bool = True):
        if obs_mode not in ("state", "images"):
            raise ValueError(f"obs_mode {obs_mode!r} is not one of ('state', 'images')")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r} is not one of (None, 'rgb_array')")
        for name in scenes:
            get_scene(name)  # raises a ValueError naming an unknown scene
        for mode in goal_modes:
            if mode not in GOAL_MODES:
                raise ValueError(f"goal mode {mode!r} is not one of {GOAL_MODES}")
        if max_steps <= 0:
            raise ValueError(f"max_steps must be positive, got {max_steps}")
        self.obs_mode, self.render_mode = obs_mode, render_mode
        self.cameras = tuple(cameras)  # rendered in 'images' mode; the others' rgb and depth stay zero
        # 'images' mode without the expert's state (its range scan is a tenth of a step): zeros, for drivers that
        # never read it (the students and the teacher in evaluation); 'state' mode always computes it
        self.observe_state = bool(observe_state) or obs_mode == "state"
        self.camera = camera or CameraModel()
        self.scenes, self.goal_modes = tuple(scenes), tuple(goal_modes)
        self.density, self.layout_seed_range = density, tuple(layout_seed_range)
        self.max_steps, self.robot_radius = int(max_steps), float(robot_radius)
        self.distance_reward_scale, self.collision_penalty = distance_reward_scale, collision_penalty
        self.max_linear_speed, self.max_angular_speed = max_linear_speed, max_angular_speed
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        # Every field is scaled to lie well inside [-STATE_BOUND, STATE_BOUND] (goal positions within
        # +-1.42, unit vectors, scan and obstacle points within [-1, 1], goal speeds within +-0.4
        # for the default circles); the bound only tells Gymnasium the values are finite.
        state_space = gym.spaces.Box(-STATE_BOUND, STATE_BOUND, shape=(STATE_DIM,), dtype=np.float32)
        if obs_mode == "state":
            self.observation_space = state_space
        else:
            cam = self.camera
            self.observation_space = gym.spaces.Dict({
                "state": state_space,
                "goal": gym.spaces.Box(-2 * ARENA_HALF, 2 * ARENA_HALF, shape=(2,), dtype=np.float32),
                "rgb": gym.spaces.Box(0, 255, shape=(4, cam.height, cam.width, 3), dtype=np.uint8),
                "depth": gym.spaces.Box(0.0, cam.max_depth, shape=(4, cam.height, cam.width), dtype=np.float32),
            })
        self._world: World | None = None
        self.layout: Layout | None = None

    # --- helpers -------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return self.steps / CONTROL_HZ

    def goal_position(self) -> np.ndarray:
        return self.layout.goal.position(self.time)

    def _observation(self, goal_xy):
        state = (expert_state(self.pose, goal_xy, self.layout.goal.velocity(self.time), self.layout)
                 if self.observe_state else np.zeros(STATE_DIM, np.float32))
        if self.obs_mode == "state":
            return state
        rgb, depth = self._world.render(self.pose, self.cameras)
        goal_local = to_robot_frame(self.pose, goal_xy - self.pose[:2]).astype(np.float32)
        return {"state": state, "goal": goal_local, "rgb": rgb, "depth": depth}

    def _info(self, goal_xy, event=None, hit=None) -> dict:
        return {"event": event, "collision": hit, "distance_moved": self.distance_moved,
                "goal_distance": float(np.linalg.norm(goal_xy - self.pose[:2])),
                "pose": self.pose.copy(), "goal": goal_xy,
                "goal_local": to_robot_frame(self.pose, goal_xy - self.pose[:2]),
                "layout_seed": self.layout.seed, "goal_mode": self.layout.goal.mode,
                "scene": self.scene, "step": self.steps}

    # --- Gymnasium API -------------------------------------------------------------------------
    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - set(self.RESET_OPTIONS)
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; allowed: {self.RESET_OPTIONS}")
        rng = self.np_random
        layout_seed = int(options.get("layout_seed", rng.integers(*self.layout_seed_range)))
        goal_mode = options.get("goal_mode", self.goal_modes[rng.integers(len(self.goal_modes))])
        density = options.get("density", self.density)
        if isinstance(density, (tuple, list)):
            density = float(rng.uniform(*density))
        self.scene = options.get("scene", self.scenes[rng.integers(len(self.scenes))])
        self.layout = options.get("layout") or make_layout(layout_seed, density, goal_mode, self.robot_radius)
        self.pose = self.layout.start.astype(np.float64).copy()
        self.steps, self.distance_moved = 0, 0.0
        if self.obs_mode == "images" or self.render_mode == "rgb_array":
            self._world = self._world or World(self.camera)
            self._world.load(self.layout, self.scene)
        goal_xy = self.goal_position()
        return self._observation(goal_xy), self._info(goal_xy)

    def step(self, action):
        if self.layout is None:
            raise RuntimeError("NavEnv.step called before reset")
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (3,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be 3 finite numbers [vx, vy, omega], got {action}")
        action = np.clip(action, -1.0, 1.0)
        poses = [self.pose]  # the motion's substeps; the robot stops at the first that collides
        for _ in range(SUBSTEPS):
            poses.append(step_pose(poses[-1], action, 1.0 / (CONTROL_HZ * SUBSTEPS),
                                   self.max_linear_speed, self.max_angular_speed))
        poses = np.array(poses[1:])  # (SUBSTEPS, 3)
        first, hit = first_collision(poses[:, :2], self.layout, self.robot_radius)
        poses = poses[:first + 1]
        path = np.concatenate([self.pose[None, :2], poses[:, :2]])
        self.distance_moved += float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
        self.pose = poses[-1]
        self.steps += 1
        goal_xy = self.goal_position()
        goal_distance = float(np.linalg.norm(goal_xy - self.pose[:2]))
        success = hit is None and goal_distance <= GOAL_RADIUS
        reward = -self.distance_reward_scale * goal_distance - self.collision_penalty * (hit is not None)
        terminated = success or hit is not None
        truncated = not terminated and self.steps >= self.max_steps
        event = "success" if success else "collision" if hit else "timeout" if truncated else None
        return self._observation(goal_xy), float(reward), terminated, truncated, self._info(goal_xy, event, hit)

    def render_appearances(self, poses, scenes) -> np.ndarray:
        """The four RGB views at each of `poses` (T, 3) under other appearances of the current layout:
        (T, len(scenes), 4, H, W, 3) uint8 (paired recordings). Geometry is untouched, so depth would be
        the same; the episode's own appearance is restored afterwards."""
        if self._world is None or self.layout is None:
            raise RuntimeError("NavEnv.render_appearances needs an images-mode env after reset")
        own, looks = self.scene, []
        try:
            for scene in scenes:
                self._world.set_scene(scene)
                looks.append(np.stack([self._world.render(pose)[0] for pose in np.asarray(poses)]))
        finally:
            self._world.set_scene(own)
        return np.stack(looks, axis=1)

    def record_appearances(self, arrays: dict, pool, index: int, count: int) -> list[str]:
        """The `count` appearances episode `index` is recorded in (`episode_appearances`: the pool's
        index-th first, as the episode was driven); with more than one, the other looks of the
        episode's poses are added to `arrays` as "rgb_paired" (T, count-1, 4, H, W, 3)."""
        scenes = episode_appearances(list(pool), index, count)
        if count > 1:
            arrays["rgb_paired"] = self.render_appearances(arrays["pose"], scenes[1:])
        return scenes

    def render(self):
        """rgb_array: the preview picture (four views, depth, top-down map) as (H, W, 3) uint8 RGB."""
        if self.render_mode != "rgb_array" or self.layout is None:
            return None
        rgb, depth = self._world.render(self.pose)
        image = preview_image(rgb, depth, top_down_map(self.layout, self.pose, self.goal_position(), self.camera),
                              self.camera.max_depth, f"scene {self.scene} | step {self.steps}")
        return image[..., ::-1].copy()

    def close(self):
        if self._world is not None:
            self._world.close()
            self._world = None
