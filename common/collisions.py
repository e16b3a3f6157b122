"""Where a policy's collisions are, relative to the robot and to what its front camera saw: the diagnosis of
issue 56 (docs/experiments/collision_diagnosis.md), computed by evaluate.py for every policy's collisions
(results.json "collisions") and by docs/experiments/collision_diagnosis.py on validation looks.

For an episode that ended in a collision, from its poses (steps + 1, 3) and commanded actions (steps, 3):
- the contact point: the point of the obstacle footprint (or wall) nearest the robot's centre at the contact
  pose (the robot is a disc, so that is where the disc touched);
- its bearing from the robot's heading (degrees, + to the left; |bearing| <= 55 is inside the front camera's
  110 degrees, whose optical centre is the robot's centre: common/world.py);
- whether that point was inside the front camera's field of view at the contact pose, in any of the frames of
  the student's last window (the last T observations before the contact) and in any of the last 2 s of
  observations. Geometry only: an obstacle that hid the point is not looked for, and the range is never the
  limit (the camera's far plane, 6 m, is beyond the arena's diagonal);
- the commanded direction of motion at the end (the last action's vx, vy in the robot's frame: 0 degrees is
  straight ahead), and whether it was moving forward (within 45 degrees of ahead).
"""
from __future__ import annotations

import math

import numpy as np

from common.env import CONTROL_HZ
from common.geometry import ARENA_HALF, Layout, closest_obstacle_points, make_layout, wrap_angle

RECENT_S = 2.0  # "moments ago": the last 2 s of observations
PAPER_T = 5  # the paper's window (0.5 s at 10 Hz): "the last T frames" where a policy has no window of its own
FORWARD_DEG = 45.0  # a command within this of straight ahead is driving forward


def contact_point(xy, layout: Layout, hit: str) -> np.ndarray:
    """(2,) the point of the obstacle footprint ('obstacle') or of the boundary wall ('boundary') nearest xy."""
    xy = np.asarray(xy, np.float64).reshape(2)
    if hit == "obstacle":
        points, distances = closest_obstacle_points(xy, layout)
        return points[int(np.argmin(distances))]
    if hit != "boundary":
        raise ValueError(f"collision {hit!r}: expected 'obstacle' or 'boundary'")
    axis = int(np.argmax(np.abs(xy)))  # the wall the centre is nearest to
    point = xy.copy()
    point[axis] = math.copysign(ARENA_HALF, xy[axis])
    return point


def bearing_deg(pose, point) -> float:
    """The bearing of `point` (2,) from a robot at pose (x, y, yaw), from its heading, in degrees (+ left)."""
    x, y, yaw = (float(v) for v in pose)
    return math.degrees(float(wrap_angle(math.atan2(point[1] - y, point[0] - x) - yaw)))


def collision_geometry(pose: np.ndarray, action: np.ndarray, layout: Layout, hit: str, hfov_deg: float,
                       window: int) -> dict:
    """One collision's geometry (the module docstring): pose (steps + 1, 3), action (steps, 3), the camera's
    horizontal field of view and the student's window T (frames)."""
    pose, action = np.asarray(pose, np.float64).reshape(-1, 3), np.asarray(action, np.float64).reshape(-1, 3)
    if len(action) != len(pose) - 1 or not len(action):
        raise ValueError(f"{len(pose)} poses and {len(action)} actions: expected one action per pose but the last")
    if window < 1:
        raise ValueError(f"window {window}: at least one frame")
    contact = contact_point(pose[-1, :2], layout, hit)
    observed = [abs(bearing_deg(q, contact)) <= hfov_deg / 2 for q in pose[:-1]]  # the frames the policy acted on
    recent = max(int(round(RECENT_S * CONTROL_HZ)), 1)
    vx, vy = action[-1, 0], action[-1, 1]
    motion = math.degrees(math.atan2(vy, vx)) if math.hypot(vx, vy) > 1e-9 else None
    bearing = bearing_deg(pose[-1], contact)
    return {"hit": hit, "contact_xy": [float(v) for v in contact], "bearing_deg": bearing,
            "in_view_at_contact": abs(bearing) <= hfov_deg / 2, "in_view_in_window": any(observed[-window:]),
            "in_view_in_recent": any(observed[-recent:]), "motion_deg": motion,
            "moving_forward": motion is not None and abs(motion) <= FORWARD_DEG,
            "linear_command": float(math.hypot(vx, vy))}


def collision_summary(geometries: list[dict], episodes: int) -> dict:
    """A policy's collisions in `episodes` episodes: how many, with the contact in the front view at contact
    and beside it, seen in the last window and the last 2 s, driving forward; |bearing| median and quartiles."""
    n = len(geometries)
    bearings = np.abs([g["bearing_deg"] for g in geometries])
    quartiles = [float(q) for q in np.percentile(bearings, [25, 50, 75])] if n else None
    return {"episodes": episodes, "collisions": n, "obstacle": sum(g["hit"] == "obstacle" for g in geometries),
            "in_view_at_contact": sum(g["in_view_at_contact"] for g in geometries),
            "beside_at_contact": sum(not g["in_view_at_contact"] for g in geometries),
            "in_view_in_window": sum(g["in_view_in_window"] for g in geometries),
            "in_view_in_recent": sum(g["in_view_in_recent"] for g in geometries),
            "moving_forward": sum(g["moving_forward"] for g in geometries),
            "abs_bearing_quartiles_deg": quartiles}


def collisions_of(episodes: dict, options_of, hfov_deg: float, window: int, layouts: dict | None = None) -> list[dict]:
    """collision_geometry of every collision among `episodes` ({key (block, scene, index): run_episode's dict};
    options_of(*key): the episode's layout options), each with its scene, index and steps; `layouts` caches the
    layouts by seed across calls."""
    layouts = {} if layouts is None else layouts
    out = []
    for k, r in episodes.items():
        if r["event"] != "collision":
            continue
        o = options_of(*k)
        if o["layout_seed"] not in layouts:
            layouts[o["layout_seed"]] = make_layout(o["layout_seed"], o["density"], o["goal_mode"])
        out.append({**collision_geometry(r["pose"], r["action"], layouts[o["layout_seed"]], r["collision"], hfov_deg,
                                         window), "scene": k[1], "episode": k[2], "steps": r["steps"]})
    return out


def frames_in_sight(window: int, memory: str = "window") -> int:
    """T of "seen in the last T frames" for a student: its window, or the paper's T where its LSTM state carries
    over the episode (it keeps no window: every frame since the start is behind its state)."""
    return window if memory == "window" else PAPER_T


def collisions_by_group(described: dict, episodes: dict, keys: dict, options_of, hfov_deg: float) -> dict:
    """evaluate.py's {policy: {'<group>_scenes': collision_summary}}: every collision of every policy in every
    group (episodes {(policy, *key)}: run_episode's dicts; options_of(*key): the episode's layout options), T
    a student's frames_in_sight, ours' for the others (the teacher, the expert; PAPER_T without ours)."""
    layouts, sight = {}, {n: frames_in_sight(p["window"], p.get("memory", "window")) for n, p in described.items()
                          if "window" in p}
    default = next((sight[n] for n, p in described.items() if p["method"] == "ours"), PAPER_T)
    return {name: {f"{g}_scenes": collision_summary(collisions_of({k: episodes[(name, *k)] for k in group_keys}, options_of,
                                                                  hfov_deg, sight.get(name, default), layouts),
                                                    len(group_keys))
                   for g, group_keys in keys.items()} for name in described}
