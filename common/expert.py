"""The experts every later stage asks for actions: the SAC actor on states, and a grid planner.

Both map the world's state to a normalized action a = [vx, vy, omega] in [-1, 1]^3:
- `SACActor` (paper III-F): the raw state is encoded by a two-layer MLP, then a tanh-squashed
  Gaussian head; the expert's action is the deterministic tanh(mean). It is trained by
  `collect_expert.py` and saved as a self-describing `expert.pt` (`load_expert`). An actor trained
  with `--path-state` also reads `path_features` (the way around obstacles, from the map), which
  `SACExpert` computes from the layout, the pose and the goal.
- `PlannerExpert`: a geodesic distance field on the inflated obstacle grid (recomputed when the
  goal moves) and a controller that drives towards the farthest path point in line of sight,
  facing it, within the same action limits. A classical reference for what the task allows.
  `planner-clearance` is the same planner whose controller also steers away from every footprint
  or wall closer than CLEARANCE_M to the robot's edge (a demonstrator that leaves room beside what
  it passes; docs/experiments/student_gap.md).
Stages that label data (collection, DAgger, evaluation) get one through `make_expert`.
"""
from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn as nn

from common.checkpoint import load_checkpoint
from common.env import ARENA_SCALE, MAX_ANGULAR_SPEED, STATE_DIM, STATE_FIELDS, to_robot_frame
from common.geometry import (ARENA_HALF, GRID_RESOLUTION, Layout, closest_obstacle_points, free_grid, grid_centers,
                             point_to_cell, points_to_cells)

_CROSS = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)  # the wavefront's 4- and 8-neighbour steps
_SQUARE = np.ones((3, 3), np.uint8)

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class StateEncoder(nn.Module):
    """The paper's two-layer MLP over the raw state: (B, STATE_DIM) -> (B, hidden)."""

    def __init__(self, state_dim: int, hidden: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(state_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())

    def forward(self, state):
        return self.net(state)


class SACActor(nn.Module):
    """Tanh-squashed Gaussian policy: (B, STATE_DIM) -> action, log-prob, deterministic action."""

    def __init__(self, state_dim: int = STATE_DIM, action_dim: int = 3, hidden: int = 256):
        super().__init__()
        self.encoder = StateEncoder(state_dim, hidden)
        self.trunk = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU())
        self.mean = nn.Linear(hidden, action_dim)
        self.log_std = nn.Linear(hidden, action_dim)

    def forward(self, state):
        h = self.trunk(self.encoder(state))
        log_std = torch.tanh(self.log_std(h))  # squash into [LOG_STD_MIN, LOG_STD_MAX], as CleanRL does
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)
        return self.mean(h), log_std

    def get_action(self, state):
        """Sample with the reparameterization trick: (action (B, 3), log_prob (B, 1), tanh(mean) (B, 3))."""
        mean, log_std = self(state)
        std = log_std.exp()
        normal = torch.distributions.Normal(mean, std)
        pre_tanh = normal.rsample()
        action = torch.tanh(pre_tanh)
        # Change of variables for tanh: log pi(a) = log N(u) - sum log(1 - tanh(u)^2).
        log_prob = normal.log_prob(pre_tanh) - torch.log(1 - action.pow(2) + 1e-6)
        return action, log_prob.sum(1, keepdim=True), torch.tanh(mean)


PATH_STATE_FIELDS = (
    ("path_direction", 2),  # unit vector, robot frame, towards the planner's target: the way round the obstacles
    ("path_excess", 1),  # (geodesic - straight-line goal distance) / ARENA_SCALE: how far around obstacles the goal is
)
PATH_STATE_DIM = sum(size for _, size in PATH_STATE_FIELDS)


def state_layout_signature(path_state: bool = False) -> list:
    """What an expert checkpoint records of the state it was trained on, to refuse a mismatch."""
    return [[name, size] for name, size in STATE_FIELDS + (PATH_STATE_FIELDS if path_state else ())]


def load_expert(path) -> SACActor:
    """Rebuild the SAC actor from a self-describing expert.pt (weights only, no code); its `path_state`
    attribute says whether it reads path_features after the world's state."""
    ckpt = load_checkpoint(path, "expert", "collect_expert.py")
    layout = ckpt.get("state_layout")
    if layout not in (state_layout_signature(False), state_layout_signature(True)):
        raise ValueError(f"expert checkpoint {path} was trained on state layout {layout}, "
                         f"but this world's expert state is {state_layout_signature()}"
                         f" (optionally followed by {[list(f) for f in PATH_STATE_FIELDS]})")
    actor = SACActor(**ckpt["model_args"])
    actor.load_state_dict(ckpt["actor"])
    actor.path_state = layout == state_layout_signature(True)
    return actor.eval()


class SACExpert:
    """The SAC actor as a deterministic expert: state (STATE_DIM,) -> action (3,). With path_state
    (an actor trained with --path-state) the state is extended by path_features on the layout."""
    name = "sac"

    def __init__(self, actor: SACActor, path_state: bool | None = None):
        self.actor = actor
        self.path_state = getattr(actor, "path_state", False) if path_state is None else path_state
        self.planner = PlannerExpert() if self.path_state else None

    def reset(self, layout: Layout) -> None:
        if self.planner is not None:
            self.planner.reset(layout)

    @torch.no_grad()
    def act(self, state, pose=None, goal_xy=None) -> np.ndarray:
        if self.planner is not None:
            state = np.concatenate([state, path_features(self.planner, pose, goal_xy)])
        _, _, action = self.actor.get_action(torch.as_tensor(state, dtype=torch.float32)[None])
        return action[0].numpy().astype(np.float32)


class PlannerExpert:
    """Grid planner + path follower. act(state, pose, goal_xy) -> action (3,).

    Plans on occupancy grids inflated by the robot radius plus a safety margin (0.12, 0.05 or
    0.01 m: the widest margin under which robot and goal are connected). The distance field
    from the goal is a breadth-first wavefront alternating 4- and 8-neighbour steps (the
    octagonal metric, within ~8% of Euclidean), cached per goal cell (a moving goal recomputes
    it when it enters a new cell). The robot drives at full speed towards
    the farthest downhill point within `lookahead` that is in line of sight, turning to face it
    and slowing while the heading error is large, and slows down only at the goal itself."""
    name = "planner"
    MARGINS = (0.12, 0.05, 0.01)  # m beyond the robot radius, widest first

    def __init__(self, robot_radius: float = 0.15, lookahead: float = 0.8, clearance: float = 0.0):
        self.robot_radius, self.lookahead, self.clearance = robot_radius, lookahead, clearance

    def reset(self, layout: Layout) -> None:
        self.layout = layout
        self.grids = [free_grid(layout, self.robot_radius + m) for m in self.MARGINS]
        self.centers = grid_centers()
        self._fields = {}
        self._last_target = (None, None)

    def _distance_field(self, grid_index: int, goal_cell):
        """Cells-to-goal over free cells (inf where unreachable), by a vectorized wavefront."""
        key = (grid_index, goal_cell)
        if key not in self._fields:
            free = self.grids[grid_index]
            field = np.full(free.shape, np.inf)
            field[goal_cell] = 0
            unvisited = free.copy()
            unvisited[goal_cell] = False
            frontier = np.zeros(free.shape, np.uint8)
            frontier[goal_cell] = 1
            distance = 0
            while True:
                distance += 1
                # a 4-neighbour (cross) step, alternating with 8-neighbour (square) steps: the octagonal
                # metric, within ~8% of Euclidean (OpenCV's dilation: the four or eight shifted copies at once)
                grown = cv2.dilate(frontier, _SQUARE if distance % 2 == 0 else _CROSS).view(bool)
                new = grown & unvisited
                if not new.any():
                    break
                unvisited &= ~new
                field[new] = distance
                frontier = new.view(np.uint8)
            if len(self._fields) > 64:
                self._fields.clear()
            self._fields[key] = field
        return self._fields[key]

    def geodesic_distance(self, xy, goal_xy, grid_index: int = 1) -> float:
        """Metres from xy to the goal around obstacles, on grid MARGINS[grid_index] (inf where
        the robot's or the goal's cell is blocked or they are not connected)."""
        goal_cell = point_to_cell(goal_xy)
        if not self.grids[grid_index][goal_cell]:
            return float("inf")
        field = self._distance_field(grid_index, goal_cell)
        # Continuous in xy: min over the 5x5 nearby cells c of field(c) + |xy - centre(c)|, so a
        # move inside a cell changes the distance smoothly instead of in 5 cm jumps.
        ix, iy = point_to_cell(xy)
        lo_x, lo_y = max(ix - 2, 0), max(iy - 2, 0)
        window = field[lo_x:ix + 3, lo_y:iy + 3] * GRID_RESOLUTION
        cx, cy = self.centers[lo_x:ix + 3], self.centers[lo_y:iy + 3]
        offsets = np.hypot(cx[:, None] - xy[0], cy[None, :] - xy[1])
        return float(np.min(window + offsets))

    def _line_of_sight(self, free, a, b) -> bool:
        """The segment a -> b crosses only free cells (ignoring the cell the robot stands in)."""
        n = max(int(np.linalg.norm(b - a) / (GRID_RESOLUTION / 2)), 1)
        points = a + np.linspace(0, 1, n + 1)[:, None] * (b - a)
        ix, iy = points_to_cells(points)
        start = point_to_cell(a)
        away = (ix != start[0]) | (iy != start[1])
        return bool(free[ix[away], iy[away]].all())

    def _lines_of_sight(self, free, a, ends) -> np.ndarray:
        """_line_of_sight(free, a, b) for each b of ends (K, 2), the K segments' points in one pass -> (K,) bool."""
        counts = [max(int(np.linalg.norm(b - a) / (GRID_RESOLUTION / 2)), 1) + 1 for b in ends]  # points a segment
        steps = np.concatenate([np.linspace(0, 1, n) for n in counts])
        points = a + steps[:, None] * (ends[np.repeat(np.arange(len(ends)), counts)] - a)
        ix, iy = points_to_cells(points)
        start = point_to_cell(a)
        blocked = ((ix != start[0]) | (iy != start[1])) & ~free[ix, iy]
        return np.add.reduceat(blocked.astype(np.int64), np.cumsum([0] + counts[:-1])) == 0

    def _cell_xy(self, cell) -> np.ndarray:
        return np.array([self.centers[cell[0]], self.centers[cell[1]]])

    def _plan(self, xy, goal_xy):
        """(free grid, distance field, robot cell) on the widest-margin grid that connects robot and goal;
        if none does, the narrowest grid and its reachable cell nearest the robot."""
        robot_cell, goal_cell = point_to_cell(xy), point_to_cell(goal_xy)
        for i, free in enumerate(self.grids):
            if not free[goal_cell]:
                continue
            field = self._distance_field(i, goal_cell)
            if np.isfinite(field[robot_cell]):
                break
        else:  # the robot is squeezed off every grid: head for the nearest reachable cell
            reachable = np.argwhere(np.isfinite(field))
            robot_cell = tuple(reachable[np.argmin(np.abs(reachable - robot_cell).sum(1))])
        return free, field, robot_cell

    @staticmethod
    def _downhill(field, cell):
        """The neighbour of cell (or cell itself) with the lowest field value, the first in scan order on ties."""
        return min(((cell[0] + dx, cell[1] + dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)
                    if 0 <= cell[0] + dx < field.shape[0] and 0 <= cell[1] + dy < field.shape[1]),
                   key=lambda c: field[c])

    def target(self, pose, goal_xy) -> np.ndarray:
        """Where the controller heads (world xy): the goal when in line of sight, else the farthest point of the
        shortest path within `lookahead` that is in line of sight (at least the first downhill cell). The last
        answer is kept, so that asking again at the same pose and goal costs nothing."""
        key = (pose[0], pose[1], goal_xy[0], goal_xy[1])
        if self._last_target[0] == key:
            return self._last_target[1]
        free, field, robot_cell = self._plan(pose[:2], goal_xy)
        target = goal_xy
        if not self._line_of_sight(free, pose[:2], goal_xy):
            path, cell = [], robot_cell  # the shortest path's cells downhill from the robot, within the lookahead
            for _ in range(int(2 * self.lookahead / GRID_RESOLUTION)):
                best = self._downhill(field, cell)
                if field[best] >= field[cell]:
                    break
                cell = best
                point = self._cell_xy(cell)
                if path and np.linalg.norm(point - pose[:2]) > self.lookahead:
                    break
                path.append(point)
            target = path[0] if path else self._cell_xy(robot_cell)  # the first downhill cell, so the robot moves on
            if len(path) > 1:  # then each next one while in line of sight
                in_sight = self._lines_of_sight(free, pose[:2], np.array(path[1:]))
                target = path[int(np.argmin(in_sight)) if not in_sight.all() else len(path) - 1]
        self._last_target = (key, target)
        return target

    def act(self, state=None, pose=None, goal_xy=None) -> np.ndarray:
        pose, goal_xy = np.asarray(pose, float), np.asarray(goal_xy, float)
        target = self.target(pose, goal_xy)
        local = to_robot_frame(pose, target - pose[:2])
        heading_error = float(np.arctan2(local[1], local[0]))
        near_goal = np.linalg.norm(goal_xy - pose[:2])
        speed = min(near_goal / 0.4, 1.0) * max(np.cos(heading_error), 0.0) ** 2  # slow while turning
        direction = local / max(float(np.linalg.norm(local)), 1e-9)
        velocity = direction * speed  # (2,) robot frame, normalized
        if self.clearance > 0:  # away from what is near, fading out within 0.4 m of the goal
            velocity = velocity + to_robot_frame(pose, self.repulsion(pose[:2])) * min(near_goal / 0.4, 1.0)
            velocity = velocity / max(float(np.linalg.norm(velocity)), 1.0)
        action = np.array([velocity[0], velocity[1], np.clip(heading_error * 2.5 / MAX_ANGULAR_SPEED, -1, 1)])
        return np.clip(action, -1, 1).astype(np.float32)

    def repulsion(self, xy) -> np.ndarray:
        """(2,) world frame: the sum over footprints and walls whose gap to the robot's edge g is under
        `clearance` of the unit vector away from their closest point, weighted 1 - g / clearance (1 at contact,
        0 at `clearance`): a push that grows linearly as the robot closes in."""
        points, distances = closest_obstacle_points(xy, self.layout)  # (K, 2), (K,) centre to footprint
        walls = np.array([[ARENA_HALF, xy[1]], [-ARENA_HALF, xy[1]], [xy[0], ARENA_HALF], [xy[0], -ARENA_HALF]])
        points = np.concatenate([points, walls])
        distances = np.concatenate([distances, np.linalg.norm(walls - xy, axis=1)])
        weight = np.clip(1 - (distances - self.robot_radius) / self.clearance, 0, 1)  # (K + 4,)
        away = (xy - points) / np.maximum(distances, 1e-9)[:, None]
        return (weight[:, None] * away).sum(0)


def path_features(planner: PlannerExpert, pose, goal_xy) -> np.ndarray:
    """The map summarised for the SAC expert's state (PATH_STATE_FIELDS, (3,) float32): the unit vector in the
    robot frame towards planner.target (the goal when in line of sight, else the farthest point of the shortest
    way round the obstacles within 0.8 m that is in sight) and the geodesic distance's excess over the straight
    one / ARENA_SCALE (0 where the margin-0.05 grid has no path; the grid's octagonal metric runs up to ~8% short
    on diagonals, so it can be slightly negative). `planner` must be reset on the episode's layout."""
    pose, goal_xy = np.asarray(pose, float), np.asarray(goal_xy, float)
    local = to_robot_frame(pose, planner.target(pose, goal_xy) - pose[:2])
    direction = local / max(float(np.linalg.norm(local)), 1e-9)
    straight = float(np.linalg.norm(goal_xy - pose[:2]))
    geodesic = planner.geodesic_distance(pose[:2], goal_xy)
    excess = (geodesic - straight) / ARENA_SCALE if np.isfinite(geodesic) else 0.0
    return np.array([direction[0], direction[1], excess], dtype=np.float32)


EXPERT_KINDS = ("sac", "planner", "planner-clearance")
CLEARANCE_M = 0.20  # planner-clearance's: m of room kept beside the robot's edge (student_gap.md's expert check)


def make_expert(kind: str, expert_path=None):
    """'sac' (needs expert_path), 'planner' or 'planner-clearance'."""
    if kind == "sac":
        return SACExpert(load_expert(expert_path))
    if kind in ("planner", "planner-clearance"):
        return PlannerExpert(clearance=CLEARANCE_M if kind == "planner-clearance" else 0.0)
    raise ValueError(f"expert kind {kind!r} is not one of {EXPERT_KINDS}")


# ----------------------------------------------------------------------------------------------
# How an expert is judged (collect_expert.py's evaluation)
# ----------------------------------------------------------------------------------------------
DETOUR_THRESHOLD = 1.2  # geodesic / straight-line start distance above which the goal is "behind obstacles"


def detour_ratio(layout: Layout, planner: PlannerExpert) -> float:
    """How far around obstacles the goal is from the start: the geodesic distance on the planner's grid over
    the straight-line distance, both at t = 0 (inf where the grid has no path)."""
    planner.reset(layout)
    start, goal = layout.start[:2], layout.goal.position(0.0)
    return planner.geodesic_distance(start, goal) / max(float(np.linalg.norm(goal - start)), 1e-6)


def expert_summary(results: list[dict]) -> dict:
    """collect_expert.py's rates of an expert's evaluation episodes (success, collision, timeout, time to goal,
    distance moved): over all, by goal mode, by density band, and by goal mode with the goal behind
    obstacles (detour_ratio over DETOUR_THRESHOLD) or not."""
    def rates(rs):
        n = len(rs)
        if n == 0:
            return {"episodes": 0}
        times = [r["time_to_goal"] for r in rs if r["time_to_goal"] is not None]
        return {"episodes": n,
                "success_rate": sum(r["event"] == "success" for r in rs) / n,
                "collision_rate": sum(r["event"] == "collision" for r in rs) / n,
                "timeout_rate": sum(r["event"] == "timeout" for r in rs) / n,
                "mean_time_to_goal_s": float(np.mean(times)) if times else None,
                "mean_distance_moved_m": float(np.mean([r["distance_moved"] for r in rs]))}
    bands = [(0.05, 0.10), (0.10, 0.15), (0.15, 0.2001)]
    out = {"all": rates(results)}
    for mode in ("static", "circle"):
        out[f"goal_{mode}"] = rates([r for r in results if r["goal_mode"] == mode])
    for lo, hi in bands:
        out[f"density_{lo:.2f}-{min(hi, 0.2):.2f}"] = rates([r for r in results if lo <= r["density"] < hi])
    if all("detour" in r for r in results):  # evaluation episodes: goals behind obstacles apart
        for mode in ("static", "circle"):
            for label, behind in ((f"detour_at_most_{DETOUR_THRESHOLD}", False), (f"detour_over_{DETOUR_THRESHOLD}", True)):
                out[f"goal_{mode}_{label}"] = rates([r for r in results if r["goal_mode"] == mode
                                                     and (r["detour"] > DETOUR_THRESHOLD) == behind])
    return out
