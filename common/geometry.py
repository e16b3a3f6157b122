"""The arena's 2-D geometry: layouts, exact collision tests, range scans, and a grid planner.

Everything here is plain numpy (and one OpenCV flood fill) and needs no simulator, so state-only work
(the SAC expert, the planner, the environment's collision test) runs at thousands of steps per second.
The PyBullet world (`common/world.py`) builds its 3-D bodies from the same `Layout`, and the tests check
the analytic collision and ray-cast answers here against PyBullet's own on thousands of poses.

Conventions (also in the README):
- World frame: the arena is the square [-2, 2] x [-2, 2] m centred on the origin, z up; yaw is
  counter-clockwise from +x, in radians, wrapped to [-pi, pi).
- Robot frame: x forward, y left. A pose is (x, y, yaw).
- A layout is a pure function of (seed, density, goal_mode); density = obstacle footprint area /
  arena area, in [0.05, 0.20] as in the paper (Section IV-A).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

ARENA_HALF = 2.0  # m; the arena interior is [-ARENA_HALF, ARENA_HALF]^2 (4 m x 4 m, paper IV-A)
ARENA_AREA = (2 * ARENA_HALF) ** 2
DENSITY_RANGE = (0.05, 0.20)  # obstacle footprint area / arena area (paper IV-A)


def spread_density(index: int) -> float:
    """Episode `index`'s density: the golden-ratio sequence over DENSITY_RANGE, so that any run of
    consecutive indices covers the range evenly (every stage's fixed episode lists use it)."""
    golden = (index * 0.6180339887498949) % 1.0
    return DENSITY_RANGE[0] + (DENSITY_RANGE[1] - DENSITY_RANGE[0]) * golden
GOAL_MODES = ("static", "circle")
GOAL_RADIUS = 0.3  # m; success when the robot centre is this close to the goal (paper IV-C)

# Obstacle sizes (m). Cylinders: radius; boxes: half extents; all: height (only the 3-D world uses it).
CYLINDER_RADIUS_RANGE = (0.10, 0.30)
BOX_HALF_EXTENT_RANGE = (0.10, 0.35)
OBSTACLE_HEIGHT_RANGE = (0.5, 1.0)
# Disjoint ranges of layout seeds, one per use, so that no stage evaluates on layouts another trained on.
LAYOUT_SEED_SPLITS = {
    "expert_train": (0, 1_000_000),  # SAC training episodes
    "expert_eval": (1_000_000, 1_100_000),  # the expert's held-out evaluation
    "data_train": (2_000_000, 2_100_000),  # demonstrations, training split (training scenes)
    "data_test": (3_000_000, 3_100_000),  # demonstrations, test split (held-out test scenes)
    "eval_closed_loop": (4_000_000, 4_100_000),  # closed-loop evaluation of the policies
    "validation_closed_loop": (5_000_000, 5_100_000),  # closed-loop validation, for choosing recipes
}
DENSITY_TOLERANCE = 0.0025  # a layout's footprint density is within this of its target, or below


@dataclass(frozen=True)
class GoalMotion:
    """The goal point: static, or moving counter-clockwise (or clockwise) along a circle.

    position(t) = center + radius * [cos(phase + angular_speed * t), sin(...)]; a static goal has
    radius 0. Times are in seconds since the episode started.
    """
    center: tuple[float, float]
    radius: float = 0.0
    angular_speed: float = 0.0  # rad/s, signed
    phase: float = 0.0  # rad

    @property
    def mode(self) -> str:
        return "circle" if self.radius > 0 else "static"

    def position(self, t: float) -> np.ndarray:
        angle = self.phase + self.angular_speed * t
        return np.array(self.center) + self.radius * np.array([np.cos(angle), np.sin(angle)])

    def velocity(self, t: float) -> np.ndarray:
        angle = self.phase + self.angular_speed * t
        return self.radius * self.angular_speed * np.array([-np.sin(angle), np.cos(angle)])


@dataclass(frozen=True)
class Layout:
    """Obstacles, start pose and goal of one episode; geometry only, no appearance."""
    seed: int
    density: float  # the target density it was drawn for
    cylinders: np.ndarray  # (Nc, 4): cx, cy, radius, height
    boxes: np.ndarray  # (Nb, 6): cx, cy, half_x, half_y, yaw, height
    start: np.ndarray  # (3,): x, y, yaw
    goal: GoalMotion

    @property
    def footprint_density(self) -> float:
        """The density actually placed: sum of footprint areas (obstacles never overlap) / arena."""
        area = np.pi * np.sum(self.cylinders[:, 2] ** 2) + 4 * np.sum(self.boxes[:, 2] * self.boxes[:, 3])
        return float(area / ARENA_AREA)

    @property
    def num_obstacles(self) -> int:
        return len(self.cylinders) + len(self.boxes)


def wrap_angle(angle):
    """Wrap radians to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def check_in_arena(xy, what: str = "pose") -> None:
    """Raise ValueError naming the value if a point lies outside the arena square."""
    x, y = float(xy[0]), float(xy[1])
    if not (np.isfinite(x) and np.isfinite(y)) or abs(x) > ARENA_HALF or abs(y) > ARENA_HALF:
        raise ValueError(f"{what} ({x:.3f}, {y:.3f}) lies outside the arena; "
                         f"allowed: |x|, |y| <= {ARENA_HALF} m")


# ----------------------------------------------------------------------------------------------
# Exact 2-D distances and ray casts
# ----------------------------------------------------------------------------------------------
def _to_box_frames(points: np.ndarray, boxes: np.ndarray, cos=None, sin=None) -> np.ndarray:
    """(N, 2) world points -> (N, Nb, 2) coordinates in each box's own frame (cos, sin: of the boxes' yaws, (Nb,),
    when the caller has them: computed once for all the boxes, so a subset of them gives the same numbers)."""
    delta = points[:, None, :] - boxes[None, :, :2]  # (N, Nb, 2)
    if cos is None:
        cos, sin = np.cos(boxes[:, 4]), np.sin(boxes[:, 4])  # (Nb,)
    local_x = delta[..., 0] * cos + delta[..., 1] * sin
    local_y = -delta[..., 0] * sin + delta[..., 1] * cos
    return np.stack([local_x, local_y], axis=-1)


def _footprint_distances(points: np.ndarray, cylinders: np.ndarray, boxes: np.ndarray, box_cos, box_sin) -> np.ndarray:
    """(N, 2) -> (N, Nc + Nb): signed distance to each given cylinder, then each given box (negative inside)."""
    d_cyl = np.linalg.norm(points[:, None, :] - cylinders[None, :, :2], axis=-1) - cylinders[None, :, 2]
    if len(boxes) == 0:
        return d_cyl
    q = np.abs(_to_box_frames(points, boxes, box_cos, box_sin)) - boxes[None, :, 2:4]  # (N, Nb, 2)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(np.max(q, axis=-1), 0.0)
    return np.concatenate([d_cyl, outside + inside], axis=1)


def obstacle_distances(points, layout: Layout) -> np.ndarray:
    """Signed distance from each point to each obstacle's footprint (negative inside).

    points: (N, 2) -> (N, Nc + Nb), cylinders first, then boxes.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    boxes = layout.boxes
    return _footprint_distances(points, layout.cylinders, boxes, np.cos(boxes[:, 4]), np.sin(boxes[:, 4]))


def obstacle_clearance(points, layout: Layout) -> np.ndarray:
    """(N, 2) -> (N,): distance from each point to the nearest obstacle footprint (inf if none)."""
    d = obstacle_distances(points, layout)
    return d.min(axis=1) if d.shape[1] else np.full(len(d), np.inf)


def closest_obstacle_points(xy, layout: Layout) -> tuple[np.ndarray, np.ndarray]:
    """The point of each obstacle footprint closest to xy (2,): ((Nc + Nb, 2), distances (Nc + Nb,)).
    For a point inside a footprint the 'closest point' is the point itself (distance <= 0)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(2)
    cyl, boxes = layout.cylinders, layout.boxes
    delta = xy[None] - cyl[:, :2]
    norm = np.linalg.norm(delta, axis=1, keepdims=True)
    on_cyl = cyl[:, :2] + cyl[:, 2:3] * delta / np.maximum(norm, 1e-12)
    on_cyl = np.where(norm > cyl[:, 2:3], on_cyl, xy[None])
    local = _to_box_frames(xy[None], boxes)[0]  # (Nb, 2)
    clamped = np.clip(local, -boxes[:, 2:4], boxes[:, 2:4])
    cos, sin = np.cos(boxes[:, 4]), np.sin(boxes[:, 4])
    on_box = boxes[:, :2] + np.stack([clamped[:, 0] * cos - clamped[:, 1] * sin,
                                      clamped[:, 0] * sin + clamped[:, 1] * cos], axis=-1)
    return np.concatenate([on_cyl, on_box]), obstacle_distances(xy[None], layout)[0]


def wall_clearance(points) -> np.ndarray:
    """(N, 2) -> (N,): distance from each point to the nearest boundary wall (negative outside)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return ARENA_HALF - np.abs(points).max(axis=1)


def first_collision(points, layout: Layout, robot_radius: float) -> tuple[int, str | None]:
    """The first of a sequence of disc centres (N, 2) that collides: (index, 'obstacle' or
    'boundary'), or (N, None) if none does. One vectorized pass, for checking a motion's substeps.

    Exact for the disc against cylinders and rotated boxes (the footprints are the true shapes);
    touching (distance == radius) is not a collision. An obstacle hit wins over a boundary hit.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    hit_obstacle = obstacle_clearance(points, layout) < robot_radius
    hit_boundary = wall_clearance(points) < robot_radius
    hits = np.nonzero(hit_obstacle | hit_boundary)[0]
    if len(hits) == 0:
        return len(points), None
    i = int(hits[0])
    return i, "obstacle" if hit_obstacle[i] else "boundary"


def collision(xy, layout: Layout, robot_radius: float) -> str | None:
    """'obstacle', 'boundary' or None for a disc robot of `robot_radius` centred at xy."""
    return first_collision(xy, layout, robot_radius)[1]


def ray_cast(origin, angles, layout: Layout, max_range: float) -> np.ndarray:
    """Distance from origin (2,) along each world-frame angle (K,) to the first obstacle or wall.

    Exact ray/circle and ray/box (slab) intersections; returns (K,) clipped to max_range.
    """
    origin = np.asarray(origin, dtype=np.float64)
    angles = np.asarray(angles, dtype=np.float64)
    dirs = np.stack([np.cos(angles), np.sin(angles)], axis=-1)  # (K, 2)
    hits = [np.full(len(angles), max_range)]
    # Walls: the ray leaves the square [-h, h]^2 at the nearest slab exit.
    with np.errstate(divide="ignore", invalid="ignore"):
        exit_t = np.where(dirs != 0, (np.sign(dirs) * ARENA_HALF - origin) / dirs, np.inf)  # (K, 2)
    hits.append(np.clip(exit_t.min(axis=1), 0.0, None))
    cyl = layout.cylinders
    if len(cyl):
        f = origin[None, :] - cyl[:, :2]  # (Nc, 2)
        b = dirs @ f.T  # (K, Nc)
        c = np.sum(f * f, axis=1) - cyl[:, 2] ** 2  # (Nc,)
        disc = b ** 2 - c[None, :]
        root = np.sqrt(np.maximum(disc, 0.0))
        t_near = -b - root
        t = np.where(c[None, :] <= 0, 0.0, t_near)  # origin inside a cylinder: distance 0
        t = np.where((disc >= 0) & (t >= 0), t, np.inf)
        hits.append(t.min(axis=1))
    boxes = layout.boxes
    if len(boxes):
        local_o = _to_box_frames(origin[None, :], boxes)[0]  # (Nb, 2)
        cos, sin = np.cos(boxes[:, 4]), np.sin(boxes[:, 4])
        local_d = np.stack([dirs[:, None, 0] * cos + dirs[:, None, 1] * sin,
                            -dirs[:, None, 0] * sin + dirs[:, None, 1] * cos], axis=-1)  # (K, Nb, 2)
        half = boxes[:, 2:4][None]  # (1, Nb, 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-half - local_o[None]) / local_d
            t2 = (half - local_o[None]) / local_d
        parallel = local_d == 0
        inside_slab = np.abs(local_o[None]) <= half
        t_lo = np.where(parallel, np.where(inside_slab, -np.inf, np.inf), np.minimum(t1, t2))
        t_hi = np.where(parallel, np.where(inside_slab, np.inf, -np.inf), np.maximum(t1, t2))
        enter, leave = t_lo.max(axis=-1), t_hi.min(axis=-1)  # (K, Nb)
        t = np.where((enter <= leave) & (leave >= 0), np.maximum(enter, 0.0), np.inf)
        hits.append(t.min(axis=1))
    return np.minimum.reduce(hits)


# ----------------------------------------------------------------------------------------------
# Occupancy grid and grid search (solvability here; the planner expert uses it too)
# ----------------------------------------------------------------------------------------------
GRID_RESOLUTION = 0.05  # m per cell


def grid_centers(resolution: float = GRID_RESOLUTION) -> np.ndarray:
    """Cell-centre coordinates along one axis, (n,)."""
    n = int(round(2 * ARENA_HALF / resolution))
    return -ARENA_HALF + resolution * (np.arange(n) + 0.5)


def free_grid(layout: Layout, clearance: float, resolution: float = GRID_RESOLUTION) -> np.ndarray:
    """(n, n) bool, indexed [ix, iy]: True where the cell centre is at least `clearance` from
    every obstacle and wall (the obstacle map inflated by `clearance`).

    Each obstacle is measured only on the cells within its bounding circle's radius + clearance of its
    centre (along each axis): farther cells are farther than clearance from it. The same grid as
    obstacle_clearance on every cell gives (tests/test_geometry.py), with a fraction of the arithmetic."""
    c = grid_centers(resolution)
    xx, yy = np.meshgrid(c, c, indexing="ij")
    ok = (wall_clearance(np.stack([xx.ravel(), yy.ravel()], axis=-1)) >= clearance).reshape(len(c), len(c))
    cyl, boxes = layout.cylinders, layout.boxes
    cos, sin = np.cos(boxes[:, 4]), np.sin(boxes[:, 4])  # for all boxes at once, as obstacle_distances
    reach = np.concatenate([cyl[:, 2], np.hypot(boxes[:, 2], boxes[:, 3])]) + clearance  # (Nc + Nb,)
    centres = np.concatenate([cyl[:, :2], boxes[:, :2]])
    for k, ((x, y), r) in enumerate(zip(centres, reach)):
        x0, x1 = np.searchsorted(c, [x - r, x + r])  # the cells whose centre lies within r along x
        y0, y1 = np.searchsorted(c, [y - r, y + r])
        if x0 >= x1 or y0 >= y1:
            continue
        points = np.stack([xx[x0:x1, y0:y1].ravel(), yy[x0:x1, y0:y1].ravel()], axis=-1)
        j = k - len(cyl)  # this obstacle's box index, if it is a box
        d = (_footprint_distances(points, cyl[k:k + 1], boxes[:0], None, None) if j < 0 else
             _footprint_distances(points, cyl[:0], boxes[j:j + 1], cos[j:j + 1], sin[j:j + 1]))
        ok[x0:x1, y0:y1] &= (d[:, 0] >= clearance).reshape(x1 - x0, y1 - y0)
    return ok


def points_to_cells(xy: np.ndarray, resolution: float = GRID_RESOLUTION) -> tuple[np.ndarray, np.ndarray]:
    """The grid cells (ix (N,), iy (N,)) holding points xy (N, 2), clipped to the arena's grid."""
    n = int(round(2 * ARENA_HALF / resolution))
    cells = np.clip(np.floor((np.asarray(xy, dtype=np.float64)[:, :2] + ARENA_HALF) / resolution).astype(int), 0, n - 1)
    return cells[:, 0], cells[:, 1]


def point_to_cell(xy, resolution: float = GRID_RESOLUTION) -> tuple[int, int]:
    """The grid cell (ix, iy) holding point xy, clipped to the arena's grid (points_to_cells for one point)."""
    ix, iy = points_to_cells(np.asarray(xy, dtype=np.float64)[None, :2], resolution)
    return int(ix[0]), int(iy[0])


def grid_path(free: np.ndarray, start_xy, goal_xy, resolution: float = GRID_RESOLUTION):
    """Shortest 8-connected path of free cells from start to goal, as (M, 2) cell centres in
    metres, or None if the goal cell is not reachable. Breadth-first search counts steps, not
    metres (diagonals cost 1), which is all solvability needs; a planner may smooth the path.
    free is indexed [ix, iy] as built by free_grid."""
    start, goal = point_to_cell(start_xy, resolution), point_to_cell(goal_xy, resolution)
    if not (free[start] and free[goal]):
        return None
    n = free.shape[0]
    parent = -np.ones(free.shape, dtype=np.int64)
    parent[start] = start[0] * n + start[1]
    queue = deque([start])
    steps = [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)]
    while queue:
        cell = queue.popleft()
        if cell == goal:
            break
        for dx, dy in steps:
            nx, ny = cell[0] + dx, cell[1] + dy
            if 0 <= nx < n and 0 <= ny < n and free[nx, ny] and parent[nx, ny] < 0:
                # A diagonal step must not cut the corner between two blocked cells.
                if dx and dy and not (free[cell[0] + dx, cell[1]] and free[cell[0], cell[1] + dy]):
                    continue
                parent[nx, ny] = cell[0] * n + cell[1]
                queue.append((nx, ny))
    if parent[goal] < 0:
        return None
    cells = [goal]
    while cells[-1] != start:
        flat = parent[cells[-1]]
        cells.append((int(flat // n), int(flat % n)))
    centers = grid_centers(resolution)
    return np.array([[centers[i], centers[j]] for i, j in reversed(cells)])


def connected(free: np.ndarray, start_xy, goal_xy, resolution: float = GRID_RESOLUTION) -> bool:
    """Whether grid_path(free, start_xy, goal_xy) finds a path, without searching for one: an OpenCV flood fill
    of the free cells 4-connected to the start (a diagonal step of grid_path needs both cells beside it free,
    so it can always be made as two side steps: the cells 8-connected that way are the 4-connected ones).
    tests/test_geometry.py checks it against grid_path on random grids; make_layout's solvability test."""
    start, goal = point_to_cell(start_xy, resolution), point_to_cell(goal_xy, resolution)
    if not (free[start] and free[goal]):
        return False
    image = free.astype(np.uint8)  # rows ix, columns iy; OpenCV's seed point is (column, row)
    cv2.floodFill(image, None, (start[1], start[0]), 2, flags=4)
    return bool(image[goal] == 2)


def solvability_clearance(robot_radius: float, resolution: float = GRID_RESOLUTION) -> float:
    """Inflation that makes a grid path a real path: any point on a segment between two
    8-neighbour cell centres is within resolution * sqrt(2) / 2 of one of them, so centres this far
    from everything keep the whole polyline at least robot_radius (+1 mm) clear."""
    return robot_radius + resolution * np.sqrt(2) / 2 + 1e-3


# ----------------------------------------------------------------------------------------------
# Layout generation
# ----------------------------------------------------------------------------------------------
def make_layout(seed: int, density: float | None = None, goal_mode: str = "static",
                robot_radius: float = 0.15, min_start_goal_distance: float = 1.5,
                circle_radius_range: tuple[float, float] = (0.5, 1.0),
                circle_speed_range: tuple[float, float] = (0.10, 0.20),
                max_redraws: int = 200) -> Layout:
    """Draw a solvable layout; a pure function of its arguments.

    density: footprint density in DENSITY_RANGE, or None to draw it uniformly from that range.
    goal_mode: 'static', or 'circle' (the paper's pursuit task: the goal moves along a circle of
        radius drawn from circle_radius_range, at an angular speed drawn from circle_speed_range
        in rad/s, direction random). For a circle the whole goal path is kept clear of obstacles
        by robot_radius + 0.05 m (a static goal by robot_radius + 0.2 m).
    The start is at least min_start_goal_distance from the goal's position at t = 0.
    A draw whose start cannot reach the goal on the grid inflated by solvability_clearance is
    redrawn (from the same random stream, so the result stays a function of the seed).
    """
    if density is not None and not (DENSITY_RANGE[0] <= density <= DENSITY_RANGE[1]):
        raise ValueError(f"obstacle density {density} is outside the allowed range "
                         f"[{DENSITY_RANGE[0]}, {DENSITY_RANGE[1]}]")
    if goal_mode not in GOAL_MODES:
        raise ValueError(f"goal_mode {goal_mode!r} is not one of {GOAL_MODES}")
    if not 0.05 <= robot_radius <= 0.4:
        raise ValueError(f"robot_radius {robot_radius} m is outside [0.05, 0.4] m")
    rng = np.random.default_rng(seed)
    start_clearance = robot_radius + 0.25  # room to turn and leave at the start
    goal_clearance = robot_radius + 0.20  # the robot centre can reach a static goal point itself
    path_clearance = robot_radius + 0.05  # a circling goal's whole path stays reachable
    margin = robot_radius + 0.15  # start and goal keep off the walls by this much
    for _ in range(max_redraws):
        target = float(rng.uniform(*DENSITY_RANGE)) if density is None else float(density)
        # --- goal ---
        if goal_mode == "static":
            goal = GoalMotion(center=tuple(rng.uniform(-ARENA_HALF + margin, ARENA_HALF - margin, 2)))
        else:
            radius = float(rng.uniform(*circle_radius_range))
            lim = ARENA_HALF - margin - radius
            goal = GoalMotion(center=tuple(rng.uniform(-lim, lim, 2)), radius=radius,
                              angular_speed=float(rng.uniform(*circle_speed_range) * rng.choice([-1, 1])),
                              phase=float(rng.uniform(-np.pi, np.pi)))
        # --- start ---
        start_xy = rng.uniform(-ARENA_HALF + margin, ARENA_HALF - margin, 2)
        start = np.array([*start_xy, rng.uniform(-np.pi, np.pi)])
        goal_path = np.array([goal.position(t) for t in np.linspace(0, 2 * np.pi / max(abs(goal.angular_speed), 1e-6), 64)]) \
            if goal.mode == "circle" else goal.position(0.0)[None]
        if np.linalg.norm(goal.position(0.0) - start_xy) < min_start_goal_distance:
            continue
        # --- obstacles: non-overlapping (by bounding circles), fully inside the arena ---
        cylinders, boxes, placed = [], [], []  # placed: (x, y, bounding radius)
        area_left = target * ARENA_AREA
        for _attempt in range(5000):
            if area_left <= 0:
                break
            is_cylinder = rng.random() < 0.5
            if is_cylinder:
                radius = rng.uniform(*CYLINDER_RADIUS_RANGE)
                area = np.pi * radius ** 2
                if area > area_left:  # shrink the last obstacle to hit the target density
                    radius = np.sqrt(area_left / np.pi)
                    if radius < CYLINDER_RADIUS_RANGE[0]:
                        break
                    area = area_left
                size, bound = (radius,), radius
            else:
                half = rng.uniform(*BOX_HALF_EXTENT_RANGE, 2)
                area = 4 * half[0] * half[1]
                if area > area_left:
                    half = half * np.sqrt(area_left / area)
                    if half.min() < BOX_HALF_EXTENT_RANGE[0] / 2:
                        break
                    area = area_left
                size, bound = tuple(half), float(np.linalg.norm(half))
            xy = rng.uniform(-ARENA_HALF + bound, ARENA_HALF - bound, 2)
            yaw = rng.uniform(-np.pi / 2, np.pi / 2)
            height = rng.uniform(*OBSTACLE_HEIGHT_RANGE)
            if np.linalg.norm(xy - start_xy) < bound + start_clearance:
                continue
            clearance = goal_clearance if goal.mode == "static" else path_clearance
            if np.linalg.norm(goal_path - xy, axis=1).min() < bound + clearance:
                continue
            if any(np.hypot(*(xy - p[:2])) < bound + p[2] for p in placed):
                continue
            placed.append((xy[0], xy[1], bound))
            if is_cylinder:
                cylinders.append([xy[0], xy[1], size[0], height])
            else:
                boxes.append([xy[0], xy[1], size[0], size[1], yaw, height])
            area_left -= area
        if area_left > DENSITY_TOLERANCE * ARENA_AREA:  # could not place enough: redraw
            continue
        layout = Layout(seed=int(seed), density=target,
                        cylinders=np.array(cylinders, dtype=np.float64).reshape(-1, 4),
                        boxes=np.array(boxes, dtype=np.float64).reshape(-1, 6),
                        start=start, goal=goal)
        free = free_grid(layout, solvability_clearance(robot_radius))
        if connected(free, start_xy, goal.position(0.0)):
            return layout
    raise RuntimeError(f"no solvable layout for seed {seed} and density {density} "
                       f"after {max_redraws} draws")
