"""Videos of evaluation episodes (evaluate.py --videos, --paired-videos, --videos-failures; the README's
picture: summarize.py --readme-figure). A frame is one policy's column, or several side by side:

    caption      policy, look, layout, step k / N (at the end: the event, and where it hit)
    camera panel what the policy saw at that step: the front camera (RGB, or depth for a depth student)
                 at its own resolution, enlarged by a whole factor without smoothing; the teacher's four
                 depth views, 2 x 2 (bright = near)
    map          the layout from above (common/world.py top_down_map): obstacles, walls, the goal and its
                 path so far, the robot and its heading, the field-of-view wedges of the cameras the
                 policy uses, its path so far, the commanded velocity as an arrow (robot frame, full speed
                 = 0.5 m on the map), and the contact point of a collision

One frame per observation: the first and one after each control step (steps + 1), at the control rate.
The episodes are driven again (evaluate.py), from the options the scored episode had, in the chunk it was
scored in: a video is the episode that was scored.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np

from common.env import CONTROL_HZ
from common.world import CameraModel, map_pixel, top_down_map

CAPTION_H = 56  # px: three lines of text above each column
MAP_SIZE = 256  # px: the map's side (4 m of arena: 64 px per metre)
PANEL_WIDTH = 256  # px: the camera panel is enlarged by the largest whole factor that fits (at least 1)
ROBOT_BGR = (200, 60, 200)  # the robot's disc on the map (a colour nothing else on the map has)
PATH_BGR, GOAL_PATH_BGR, ARROW_BGR, CONTACT_BGR = (200, 90, 0), (0, 140, 255), (0, 0, 200), (0, 0, 255)
EVENT_BGR = {"success": (0, 140, 0), "collision": (0, 0, 210), "timeout": (0, 120, 200)}
ARROW_M = 0.5  # the arrow of a full-speed command, in metres on the map
FOURCC = "mp4v"  # MPEG-4 Part 2: OpenCV's pip wheels write it without a separate encoder (VLC, ffmpeg play it)


def enlarge(image: np.ndarray, factor: int) -> np.ndarray:
    """Nearest-neighbour enlargement by a whole factor: every pixel becomes a factor x factor block."""
    return np.repeat(np.repeat(image, factor, axis=0), factor, axis=1)


def depth_colors(depth: np.ndarray, max_depth: float) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) BGR, bright = near (the preview's colour map)."""
    return cv2.applyColorMap((255 * (1 - np.clip(depth / max_depth, 0, 1))).astype(np.uint8), cv2.COLORMAP_VIRIDIS)


def panel_factor(views_across: int, width: int) -> int:
    """The whole enlargement factor of a camera panel `views_across` views of `width` px wide."""
    return max(PANEL_WIDTH // (views_across * width), 1)


def camera_panel(frame: dict, sees: str, max_depth: float) -> np.ndarray:
    """What the policy saw, as BGR: frame (run_episode's observation: the views of the cameras it uses, in
    order), `sees` 'rgb' or 'depth' (a student's modality; the teacher: depth). One view: the view alone; four:
    2 x 2 in camera order (front, left; back, right); else in a row."""
    views = [cv2.cvtColor(v, cv2.COLOR_RGB2BGR) for v in frame["rgb"]] if sees == "rgb" else \
        [depth_colors(v, max_depth) for v in frame["depth"]]
    if len(views) == 4:
        grid = np.concatenate([np.concatenate(views[:2], axis=1), np.concatenate(views[2:], axis=1)], axis=0)
        return enlarge(grid, panel_factor(2, views[0].shape[1]))
    row = np.concatenate(views, axis=1)
    return enlarge(row, panel_factor(len(views), views[0].shape[1]))


def video_map(episode: dict, step: int, layout, camera: CameraModel, cameras: tuple[int, ...],
              contact_xy=None) -> np.ndarray:
    """The map of `episode` (run_episode's dict: pose, goal, action) at observation `step` (0 ... steps)."""
    pose, goals = episode["pose"], episode["goal"]
    img = top_down_map(layout, pose[step], goals[step], camera, MAP_SIZE, cameras=cameras)
    cv2.polylines(img, [np.array([map_pixel(g, MAP_SIZE) for g in goals[:step + 1]], np.int32)], False, GOAL_PATH_BGR, 1,
                  cv2.LINE_AA)
    cv2.polylines(img, [np.array([map_pixel(q, MAP_SIZE) for q in pose[:step + 1, :2]], np.int32)], False, PATH_BGR, 2,
                  cv2.LINE_AA)
    x, y, yaw = pose[step]
    radius = max(int(round(0.15 * MAP_SIZE / 4.0)) - 2, 2)
    cv2.circle(img, map_pixel((x, y), MAP_SIZE), radius, ROBOT_BGR, -1)  # the robot: a disc of its own colour
    if step < len(episode["action"]):  # the command given at this observation, in the world frame
        vx, vy = episode["action"][step, :2]
        c, s = math.cos(yaw), math.sin(yaw)
        tip = (x + ARROW_M * (c * vx - s * vy), y + ARROW_M * (s * vx + c * vy))
        if math.hypot(vx, vy) > 1e-3:
            cv2.arrowedLine(img, map_pixel((x, y), MAP_SIZE), map_pixel(tip, MAP_SIZE), ARROW_BGR, 2, cv2.LINE_AA,
                            tipLength=0.3)
    if contact_xy is not None and step == len(pose) - 1:
        cv2.drawMarker(img, map_pixel(contact_xy, MAP_SIZE), CONTACT_BGR, cv2.MARKER_TILTED_CROSS, 14, 2)
    return img


def caption(width: int, lines: tuple[str, ...], color=(0, 0, 0)) -> np.ndarray:
    """A white bar of up to three lines; the last in `color` (the event's, at the end)."""
    bar = np.full((CAPTION_H, width, 3), 255, np.uint8)
    for i, text in enumerate(lines):
        cv2.putText(bar, text, (4, 15 + 17 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.42,
                    color if i == len(lines) - 1 else (0, 0, 0), 1, cv2.LINE_AA)
    return bar


def policy_column(episode: dict, frames: list[dict], label: str, where: str, layout, camera: CameraModel,
                  sees: str | None, cameras: tuple[int, ...], contact_xy=None) -> list[np.ndarray]:
    """One policy's frames (steps + 1) of one episode: caption, camera panel (none for the expert: it drives
    from its state) and map, stacked. `frames`: run_episode's observations; `where`: look and layout."""
    steps = episode["steps"]
    if len(frames) != steps + 1 or len(episode["pose"]) != steps + 1:
        raise ValueError(f"{label}: {len(frames)} observations and {len(episode['pose'])} poses for {steps} steps "
                         f"(expected {steps + 1} each)")
    out = []
    for k in range(steps + 1):
        view = camera_panel(frames[k], sees, camera.max_depth) if sees else None
        map_img = video_map(episode, k, layout, camera, cameras, contact_xy)
        width = max(MAP_SIZE, view.shape[1] if view is not None else 0)
        end = k == steps
        status = (f"{episode['event']}" + (f" ({episode['collision']})" if episode["collision"] else "") +
                  f" at {steps / CONTROL_HZ:.1f} s") if end else f"step {k} / {steps}"
        parts = [caption(width, (label, where, status), EVENT_BGR.get(episode["event"], (0, 0, 0)) if end else (60, 60, 60))]
        if view is not None:
            parts.append(pad_to(view, width))
        parts.append(pad_to(map_img, width))
        out.append(np.concatenate(parts, axis=0))
    return out


def pad_to(image: np.ndarray, width: int, height: int | None = None) -> np.ndarray:
    """Centre an image on a white canvas `width` (and `height`) px."""
    h, w = image.shape[:2]
    height = height or h
    canvas = np.full((height, width, 3), 255, np.uint8)
    top, left = (height - h) // 2, (width - w) // 2
    canvas[top:top + h, left:left + w] = image
    return canvas


def side_by_side(columns: list[list[np.ndarray]]) -> list[np.ndarray]:
    """Columns of frames (each policy's own length) as one video as long as the longest: a column that has
    ended holds its last frame (its event in the caption)."""
    length = max(len(c) for c in columns)
    height = max(c[0].shape[0] for c in columns)
    out = []
    for k in range(length):
        frames = [pad_to(c[min(k, len(c) - 1)], c[0].shape[1], height) for c in columns]
        separated = [part for f in frames for part in (f, np.full((height, 4, 3), 200, np.uint8))][:-1]
        out.append(np.concatenate(separated, axis=1))
    return out


def write_mp4(path: Path, frames: list[np.ndarray], fps: float = CONTROL_HZ) -> None:
    """BGR frames -> an MP4 at `fps` (the control rate: real time), written to a temporary file and renamed.
    The frame is padded to even sides (what MPEG-4 encoders need)."""
    if not frames:
        raise ValueError(f"{path}: no frames")
    h, w = frames[0].shape[:2]
    h2, w2 = h + h % 2, w + w % 2
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.stem}.partial.mp4")
    writer = cv2.VideoWriter(str(partial), cv2.VideoWriter_fourcc(*FOURCC), fps, (w2, h2))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV could not open a {FOURCC} video writer for {partial}")
    try:
        for frame in frames:
            if frame.shape[:2] != (h, w):
                raise ValueError(f"{path}: frame of {frame.shape[:2]}, the first was {(h, w)}")
            writer.write(pad_to(frame, w2, h2) if (h2, w2) != (h, w) else frame)
    finally:
        writer.release()
    os.replace(partial, path)
