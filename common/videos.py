"""Videos of evaluation episodes (evaluate.py --videos, --paired-videos, --videos-failures; the README's
picture: gif_from_mp4, which `make results` runs). A frame is one policy's column, or several side by side:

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
import time
from pathlib import Path

import cv2
import numpy as np

from common.cli import user_error
from common.collisions import contact_point
from common.env import CONTROL_HZ
from common.rollouts import recorded_chunk_job
from common.workers import worker_pool
from common.geometry import ARENA_HALF
from common.world import CameraModel, map_pixel, top_down_map

CAPTION_H = 56  # px: three lines of text above each column
MAP_SIZE = 256  # px: the map's side (the 4 m arena: 64 px per metre)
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
    radius = max(int(round(0.15 * MAP_SIZE / (2 * ARENA_HALF))) - 2, 2)  # inside the robot's 0.15 m outline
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


def read_mp4(path: Path) -> list[np.ndarray]:
    """Every frame of a video file, BGR."""
    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    capture.release()
    return frames


def gif_from_mp4(mp4: Path, gif: Path, max_bytes: int = 2_000_000) -> dict:
    """An animated GIF of a video for a README, at most `max_bytes`: every k-th frame (shown for k control
    periods, so it plays in real time), scaled down, the smallest k and the largest scale that fit. Written to
    a temporary file and renamed; returns what was chosen."""
    frames = read_mp4(mp4)
    if not frames:
        raise ValueError(f"{mp4}: no frames could be read")
    partial = gif.with_name(f".{gif.stem}.partial.gif")
    gif.parent.mkdir(parents=True, exist_ok=True)
    for every, scale in ((1, 1.0), (2, 1.0), (2, 0.8), (3, 0.8), (3, 0.65), (4, 0.5)):
        picked = frames[::every] + ([frames[-1]] if (len(frames) - 1) % every else [])  # the end (its event) kept
        size = (int(frames[0].shape[1] * scale) // 2 * 2, int(frames[0].shape[0] * scale) // 2 * 2)
        animation = cv2.Animation()
        animation.frames = [cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in picked]
        animation.durations = [int(1000 * every / CONTROL_HZ)] * len(picked)
        animation.durations[-1] = 2000  # hold the end
        animation.loop_count = 0  # for ever
        if not cv2.imwriteanimation(str(partial), animation):
            raise RuntimeError(f"OpenCV could not write {partial}")
        if partial.stat().st_size <= max_bytes:
            break
    else:
        partial.unlink()
        raise ValueError(f"{mp4}: no GIF of it fits {max_bytes} bytes")
    nbytes = partial.stat().st_size
    os.replace(partial, gif)
    return {"every_kth_frame": every, "scale": scale, "frames": len(picked), "bytes": nbytes, "size": list(size)}


# ----------------------------------------------------------------------------------------------
# evaluate.py's videos: its flags, and the scored episodes driven again
# ----------------------------------------------------------------------------------------------
def check_video_flags(args, files: dict, described: dict, keys: dict, key_pair: tuple[str, str]) -> None:
    """evaluate.py's --videos, --video-policies, --video-groups, --paired-videos, --videos-failures against the run
    (its policies `files`, their labels, its groups `keys`): one line and exit 2 before anything is written."""
    for flag in ("videos", "paired_videos", "videos_failures"):
        if getattr(args, flag) < 0:
            user_error(f"--{flag.replace('_', '-')} {getattr(args, flag)}: expected 0 (none) or more episodes")
    unknown = [n for n in args.video_policies if n not in files]
    if unknown:
        user_error(f"--video-policies {unknown}: not among this run's evaluated policies {sorted(files)}")
    missing_groups = [g for g in args.video_groups if g not in keys]
    if missing_groups:
        user_error(f"--video-groups {missing_groups}: this run has episodes in {sorted(keys)} (extra: with "
                   f"--test-appearance-seeds)")
    methods = {p["method"] for p in described.values()}
    if (args.paired_videos or args.videos_failures) and not all(m in methods for m in key_pair):
        user_error(f"--paired-videos / --videos-failures need {list(key_pair)} among the evaluated policies (found "
                   f"{sorted(methods)})")
    if (args.videos or args.paired_videos or args.videos_failures) and args.backend != "torch":
        user_error("--videos, --paired-videos and --videos-failures film the torch policies: drop --backend onnx")


def video_plan(args, described: dict, episodes: dict, keys: dict, key_pair: tuple[str, str]) -> list[dict]:
    """evaluate.py's videos, in order: [{file, kind (single, paired, failure), group, key, policies}]; named by
    policy (or paired, failure), group, look and layout (the episode's index in its look). key_pair: the methods
    of ours and its imitation-only twin; a failure is ours' in the held-out looks ('test'), the teacher beside."""
    by_method = {p["method"]: n for n, p in described.items()}
    plan = []
    for g in args.video_groups or tuple(keys):
        for name in (args.video_policies or tuple(described)) if args.videos else ():
            plan += [{"kind": "single", "group": g, "key": k, "policies": [name]} for k in keys[g][:args.videos]]
        plan += [{"kind": "paired", "group": g, "key": k, "policies": [by_method[m] for m in key_pair]}
                 for k in keys[g][:args.paired_videos]]
    if args.videos_failures:
        ours, twin = (by_method[m] for m in key_pair)
        failed = [k for k in keys["test"] if episodes[(ours, *k)]["event"] != "success"][:args.videos_failures]
        plan += [{"kind": "failure", "group": "test", "key": k, "policies": [ours, twin] + (["teacher"] if "teacher"
                  in described else [])} for k in failed]
    for v in plan:
        _, scene, i = v["key"]
        v["file"] = f"{v['policies'][0] if v['kind'] == 'single' else v['kind']}_{v['group']}_{scene}_layout{i}.mp4"
    return plan


def film(plan: list[dict], described: dict, episodes: dict, chunks: list, options_of, video_dir: Path, camera: dict,
         pool_args: tuple) -> list[dict]:
    """Drive the planned videos' episodes (video_plan) again from their options (options_of(*key)), each
    in the chunk it was scored in (chunks: the evaluation's; a batched student's chunk whole: the same batch, the
    same rounding), in rollout workers (pool_args: common/workers.worker_pool's); check each against the scored
    episode; write the MP4s. Returns the videos' index (results.json "videos")."""
    t0 = time.time()
    needed = {(name, *v["key"]) for v in plan for name in v["policies"]}
    work = [([(job, options_of(*job[1:])) for job in c], [job for job in c if job in needed])
            for c in chunks if any(job in needed for job in c)]
    recorded = {}
    with worker_pool(*pool_args, jobs=len(work)) as pool:
        for done in pool.imap_unordered(recorded_chunk_job, work):
            recorded |= {job: rest for job, *rest in done}
    index = []
    for v in plan:
        columns, same = [], True
        _, scene, i = v["key"]
        for name in v["policies"]:
            result, frames, layout, (sees, cameras) = recorded[(name, *v["key"])]
            scored = episodes[(name, *v["key"])]
            if (result["event"], result["steps"]) != (scored["event"], scored["steps"]) or \
                    not np.array_equal(result["path"], scored["path"]):
                same = False
                print(f"[eval] warning: {v['file']}: {name}'s episode driven again ({result['event']} at step "
                      f"{result['steps']}) is not the one scored ({scored['event']} at step {scored['steps']})")
            contact = contact_point(result["pose"][-1, :2], layout, result["collision"]) if result["collision"] else None
            columns.append(policy_column(result, frames, f"{name}: {described[name]['method']}",
                                         f"{scene}, layout {i} ({v['group']})", layout, CameraModel(**camera), sees,
                                         cameras, contact))
        frames = side_by_side(columns)
        write_mp4(video_dir / v["file"], frames)
        index.append({"file": f"videos/{v['file']}", "kind": v["kind"], "group": v["group"], "scene": scene,
                      "layout": i, "layout_seed": options_of(*v["key"])["layout_seed"],
                      "events": {n: episodes[(n, *v["key"])]["event"] for n in v["policies"]}, "frames": len(frames),
                      "same_as_scored": same})
    print(f"[eval] {len(index)} videos ({sum(len(w[0]) for w in work)} episodes driven again) in "
          f"{time.time() - t0:.0f} s: {video_dir}")
    return index
