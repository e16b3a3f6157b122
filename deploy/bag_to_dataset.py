"""A ROS 2 bag of driving (a robot's, or deploy/sim_robot.py --record's) as the project's dataset, and the
exported student's commands replayed on it frame by frame.

    python deploy/bag_to_dataset.py BAG OUT --export-dir runs/cpu/export            # ours, FP32
    python deploy/bag_to_dataset.py BAG OUT --export-dir runs/cpu/export --image-topic /camera/color/image_raw \
        --goal-topic /goal_in_base_link --cmd-topic /cmd_vel --policy rgb_single_none

Reads the bag with the `rosbags` package (MCAP and sqlite3, no ROS installation; deploy/requirements-ros.txt):
an image topic (sensor_msgs/Image in any encoding deploy/policy_node.py reads, or CompressedImage), a goal
topic (geometry_msgs/PointStamped in the robot frame) and a command topic (geometry_msgs/Twist or TwistStamped).
Frames are taken by the node's own rule, from a camera of any rate: at each control tick (the policy's rate,
10 Hz, on the camera's stamps, half a period after the frame a stream starts with) the newest frame, where it
is newer than the last one taken; a 30 Hz camera gives every third frame, a 15 Hz one two frames of three, a
10 Hz one every frame. Each frame gets the newest goal the bag received at or before it, and its command, by
--match: `stamp`, the TwistStamped that carries the frame's stamp (the node's cmd_vel_stamped); `time`, the
first command the bag received at or after the frame, within --command-within-s (Twist or TwistStamped, whose
stamps are then the sender's own clock: teleop_twist_keyboard, nav2, a robot's base); `auto` (the default)
takes `stamp` where most frames have a command with their stamp, `time` otherwise, and says which. The
command is normalised by the robot's speed limits (common.env, as the dataset's action). An episode ends where
the node restarts its window: a gap longer than --stale-s between two frames, or the goal jumping by more than
--goal-jump-m. A frame with no command (or before the first goal) is left out and an episode shorter than
the student's window is dropped, each said on stderr; where nothing is left, one line and exit 2.

Writes OUT in the dataset format (docs/dataset.md) at the size the exported policy was trained on (INTER_AREA,
as the node resizes): rgb.npy's camera 0 is the frame (cameras 1-3 zero), action.npy and executed_action.npy
the recorded command, goal_local.npy the goal; a bag holds no depth, no pose and no expert state, so
depth_mm.npy, pose.npy, goal_world.npy and state.npy are zeros, and meta.json says so (`absent`). Then runs
the export's streaming step (the node's arithmetic, deploy/policy_node.StreamingStudent) over each episode
and writes OUT/action_error.json: per episode the mean squared error of its normalised actions against the
recorded commands, and overall. With --checkpoint, the same for a torch student (train_student.py's .pt, an RGB
front-camera one: the bag has no other view), by the offline path the project's AE takes (its windows over the
dataset, common.student_data.squared_action_errors): the sim-trained student's error on real driving
before and after fine-tuning on it (train_student.py --init, docs/deploy.md). OUT must not exist; it is written
beside it and renamed into place.
"""
from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "deploy"))

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
GOAL_TYPES = ("geometry_msgs/msg/PointStamped",)
COMMAND_TYPES = ("geometry_msgs/msg/TwistStamped", "geometry_msgs/msg/Twist")


class BagError(ValueError):
    """A bag this script cannot use: one line naming the topic or the file."""


def warn(text: str) -> None:
    print(f"warning: {text}", file=sys.stderr, flush=True)


def read_bag(path: Path, topics: dict, keep_images: set | None = None) -> dict:
    """topics {'image', 'goal', 'cmd': topic} -> {role: [(stamp ns, bag time ns, message, msgtype, index)]}, each
    role's messages in bag order (index: the position among them). An image's message is kept only where its
    index is in keep_images (None for the others: a full-size camera's frames would not fit in memory)."""
    from policy_node import nanoseconds
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    allowed = {"image": IMAGE_TYPES, "goal": GOAL_TYPES, "cmd": COMMAND_TYPES}
    try:
        with AnyReader([path], default_typestore=get_typestore(Stores.LATEST)) as reader:
            connections, found = [], {c.topic: c.msgtype for c in reader.connections}
            for role, topic in topics.items():
                if topic not in found:
                    raise BagError(f"bag {path}: no topic {topic!r} (--{role}-topic); it has "
                                   f"{', '.join(sorted(found)) or 'no topics'}")
                if found[topic] not in allowed[role]:
                    raise BagError(f"bag {path}: topic {topic!r} is {found[topic]}; --{role}-topic needs "
                                   f"{' or '.join(allowed[role])}")
                connections += [c for c in reader.connections if c.topic == topic]
            role_of = {topic: role for role, topic in topics.items()}
            messages = {role: [] for role in topics}
            for connection, bag_time, raw in reader.messages(connections=connections):
                role = role_of[connection.topic]
                msg, index = reader.deserialize(raw, connection.msgtype), len(messages[role])
                stamp = nanoseconds(msg.header.stamp) if hasattr(msg, "header") else bag_time
                if role == "image" and (keep_images is None or index not in keep_images):
                    msg = None
                messages[role].append((stamp, bag_time, msg, connection.msgtype, index))
    except BagError:
        raise
    except Exception as exc:  # rosbags' own errors for a truncated or damaged bag, or one of another format
        raise BagError(f"bag {path} could not be read: {type(exc).__name__}: {' '.join(str(exc).split())}") from exc
    return messages


def decode_frames(path: Path, topic: str, episodes: list[list[dict]], size: tuple[int, int]) -> None:
    """Fill each frame's 'image': its message read again from the bag (only the frames taken), decoded as the node
    decodes it and resized (INTER_AREA, as the node resizes) to size (w, h) at once."""
    from policy_node import compressed_to_rgb, image_to_rgb
    frames = {f["image_index"]: f for episode in episodes for f in episode}
    for _, _, msg, msgtype, index in read_bag(path, {"image": topic}, set(frames))["image"]:
        if index in frames:
            image = (compressed_to_rgb if msgtype.endswith("CompressedImage") else image_to_rgb)(msg)
            frames[index]["image"] = (image if image.shape[1::-1] == size else
                                      cv2.resize(image, size, interpolation=cv2.INTER_AREA))


def control_ticks(stamps: np.ndarray, control_hz: float, stale_s: float) -> list[list[int]]:
    """Image stamps (ns, sorted) -> the frames the node takes, as streams (a gap longer than stale_s starts
    another): at each tick, every 1 / control_hz from half a period after a stream's first frame, the newest
    frame at or before the tick, where it is newer than the last one taken. Half a period keeps a camera at the
    control rate, stamps jittering by less than that, at one frame a tick."""
    period = 1e9 / control_hz
    starts = [0] + [i for i in range(1, len(stamps)) if stamps[i] - stamps[i - 1] > stale_s * 1e9]
    streams = []
    for start, end in zip(starts, starts[1:] + [len(stamps)]):
        taken, k = [], 0
        while True:
            tick = stamps[start] + int(round((k + 0.5) * period))
            newest = int(np.searchsorted(stamps[start:end], tick, side="right")) - 1 + start
            if not taken or newest > taken[-1]:
                taken.append(newest)
            if tick >= stamps[end - 1]:
                break
            k += 1
        streams.append(taken)
    return streams


MATCHES = ("auto", "stamp", "time")  # --match


def frames_of(messages: dict, control_hz: float, stale_s: float, goal_jump_m: float, max_linear: float,
              max_angular: float, match: str = "auto", command_within_s: float = 0.1) -> tuple[list[list[dict]], dict]:
    """The bag's messages (read_bag's) -> (episodes, each a list of frames {'image_index' (read_bag's index), 'goal'
    (2,), 'action' (3,), 'stamp'}, what was matched how: {'command_match', 'frames_taken', 'frames_without_goal',
    'frames_without_command'})."""
    images = sorted(messages["image"], key=lambda m: m[0])
    goals = sorted((b, i, np.array([m.point.x, m.point.y], np.float64)) for _, b, m, _, i in messages["goal"])
    goal_times = np.array([g[0] for g in goals], np.int64)
    commands = sorted((b, i, m.twist if t.endswith("TwistStamped") else m) for _, b, m, t, i in messages["cmd"])
    command_times = np.array([c[0] for c in commands], np.int64)
    by_stamp = {s: m.twist for s, _, m, t, _ in messages["cmd"] if t.endswith("TwistStamped")}
    streams = control_ticks(np.array([s for s, *_ in images], np.int64), control_hz, stale_s)
    taken = [i for stream in streams for i in stream]
    if match == "auto":
        match = "stamp" if 2 * sum(images[i][0] in by_stamp for i in taken) > len(taken) else "time"

    def command_of(stamp: int, bag_time: int):
        if match == "stamp":
            return by_stamp.get(stamp)
        c = int(np.searchsorted(command_times, bag_time, side="left"))  # the first received at or after the frame
        return commands[c][2] if c < len(commands) and commands[c][0] - bag_time <= command_within_s * 1e9 else None

    episodes, counts = [], {"command_match": match, "frames_taken": len(taken), "frames_without_goal": 0,
                            "frames_without_command": 0}
    for stream in streams:
        last, last_goal = None, None
        for i in stream:
            stamp, bag_time, _, _, index = images[i]
            g = int(np.searchsorted(goal_times, bag_time, side="right")) - 1  # the newest goal received by then
            twist = command_of(stamp, bag_time)
            if g < 0 or twist is None:
                counts["frames_without_goal" if g < 0 else "frames_without_command"] += 1
                continue
            goal = goals[g][2]
            if (last is None or stamp - last > stale_s * 1e9
                    or (last_goal is not None and np.hypot(*(goal - last_goal)) > goal_jump_m)):
                episodes.append([])
            episodes[-1].append({"image_index": index, "goal": goal, "stamp": stamp,
                                 "action": np.array([twist.linear.x / max_linear, twist.linear.y / max_linear,
                                                     twist.angular.z / max_angular])})
            last, last_goal = stamp, goal
    return episodes, counts


def write_dataset(tmp: Path, episodes: list[list[dict]], trained_on: dict, source: dict) -> None:
    """The episodes (their frames decoded at trained_on's image size) in the dataset format (docs/dataset.md), into
    the new directory tmp."""
    from common.dataset import write_episode
    from common.env import CONTROL_HZ, MAX_ANGULAR_SPEED, MAX_LINEAR_SPEED, STATE_DIM
    from common.expert import state_layout_signature
    from common.io import atomic_write_json
    w, h = trained_on["image_width"], trained_on["image_height"]
    tmp.mkdir(parents=True)
    atomic_write_json(tmp / "meta.json", {
        **trained_on, "split": "bag", "source": source,
        "action": {"normalized": True, "order": ["vx", "vy", "omega"], "max_linear_speed_mps": MAX_LINEAR_SPEED,
                   "max_angular_speed_radps": MAX_ANGULAR_SPEED, "control_hz": CONTROL_HZ,
                   "label": "the recorded command (teleoperator or policy node), not an expert's"},
        "state_layout": state_layout_signature(), "expert": "none: the bag's commands",
        "scenes": ["bag"], "appearances_per_episode": 1, "dart_noise": 0.0,
        "absent": {"depth_mm.npy": "zeros: a camera bag has no depth (the teacher cannot run on it)",
                   "pose.npy": "zeros", "goal_world.npy": "zeros", "state.npy": "zeros",
                   "rgb.npy": "cameras 1-3 zeros: the front camera only"}})
    for index, frames in enumerate(episodes):
        n = len(frames)
        rgb = np.zeros((n, 4, h, w, 3), np.uint8)
        for t, f in enumerate(frames):
            rgb[t, 0] = f["image"]
        action = np.stack([f["action"] for f in frames]).astype(np.float32)
        arrays = {"pose": np.zeros((n, 3)), "goal_local": np.stack([f["goal"] for f in frames]),
                  "goal_world": np.zeros((n, 2)), "state": np.zeros((n, STATE_DIM)), "action": action,
                  "executed_action": action, "rgb": rgb, "depth_mm": np.zeros((n, 4, h, w)),
                  "step": np.arange(n), "success": np.zeros(n, bool), "collision": np.zeros(n, bool)}
        write_episode(tmp, index, arrays, {"index": index, "split": "bag", "length": n, "scene": "bag",
                                           "layout_seed": -1 - index,  # no simulated layout: each drive its own
                                           "first_stamp_ns": frames[0]["stamp"], "last_stamp_ns": frames[-1]["stamp"]})


def replay(out: Path, export_dir: Path, policy: str, precision: str) -> dict:
    """The export's streaming step over each episode of the dataset in `out` (the node's arithmetic): per episode
    the MSE of its normalised actions against the recorded commands."""
    from common.dataset import EpisodeDataset
    from policy_node import StreamingStudent
    student = StreamingStudent(export_dir, policy, precision)
    data = EpisodeDataset(out)
    per_episode, errors = [], []
    for episode in data.episodes:
        student.reset()
        actions = np.array([student.act(student.preprocess(np.asarray(episode["rgb"][t, 0])), episode["goal_local"][t])
                            for t in range(episode["info"]["length"])])
        squared = (actions - np.asarray(episode["action"])) ** 2
        errors.append(squared)
        per_episode.append({"episode": episode["index"], "frames": len(actions), "action_error": float(squared.mean())})
    return {"policy": policy, "precision": precision, "export_dir": str(export_dir), "episodes": per_episode,
            "action_error": float(np.concatenate(errors).mean())}


def checked_student(path: Path, trained_on: dict):
    """A torch student that can be replayed on a bag's dataset (RGB, front camera, the export's image size)."""
    from common.student import load_student
    try:
        model, ckpt = load_student(path)  # a missing or unreadable file: FileNotFoundError or ValueError, one line
    except (TypeError, KeyError, RuntimeError) as exc:
        raise BagError(f"--checkpoint {path}: not a student checkpoint (train_student.py's .pt): {exc}") from exc
    if (model.modality, model.view) != ("rgb", "single"):
        raise BagError(f"--checkpoint {path}: a {model.modality} {model.view} student; a bag holds the front camera's "
                       f"RGB only (an rgb single student)")
    size = (ckpt["dataset"]["image_width"], ckpt["dataset"]["image_height"])
    if size != (trained_on["image_width"], trained_on["image_height"]):
        raise BagError(f"--checkpoint {path}: trained on {size[0]}x{size[1]} images, the export's dataset is "
                       f"{trained_on['image_width']}x{trained_on['image_height']}")
    return model


def checkpoint_error(out: Path, model, checkpoint: Path) -> dict:
    """A torch student's actions on the dataset in `out` by the project's AE path (common.student_data: its windows
    over the episodes): per episode the MSE of its normalised actions against the recorded commands."""
    from common.dataset import EpisodeDataset, camera_from_meta
    from common.student_data import load_tuples, squared_action_errors
    data = EpisodeDataset(out)
    squared = squared_action_errors(model, load_tuples(data, "rgb", "single"), model.window,
                                    camera_from_meta(data.meta)["max_depth"])  # (N, 3), the episodes in order
    bounds = np.cumsum([0] + [e["info"]["length"] for e in data.episodes])
    return {"checkpoint": str(checkpoint), "action_error": float(squared.mean(dtype=np.float64)),
            "episodes": [{"episode": e["index"], "frames": int(b - a), "action_error": float(squared[a:b].mean())}
                         for e, a, b in zip(data.episodes, bounds[:-1], bounds[1:])]}


def main(argv=None) -> int:
    from common.cli import OneLineParser
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("bag", help="a ROS 2 bag directory (MCAP or sqlite3) or its .mcap / .db3 file")
    parser.add_argument("out", help="the dataset directory to write (must not exist)")
    parser.add_argument("--export-dir", required=True, help="export_onnx.py's directory: the image size and the replay")
    parser.add_argument("--policy", default="rgb_single_infonce", help="the exported student replayed on the frames")
    parser.add_argument("--precision", default="fp32", choices=["fp32", "fp16"])
    parser.add_argument("--checkpoint", default=None,
                        help="also a torch student's action error (train_student.py's .pt, RGB front camera)")
    parser.add_argument("--image-topic", default="camera/front/image_raw")
    parser.add_argument("--goal-topic", default="goal")
    parser.add_argument("--cmd-topic", default="cmd_vel_stamped", help="Twist or TwistStamped")
    parser.add_argument("--match", default="auto", choices=MATCHES,
                        help="a frame's command: the TwistStamped with its stamp (stamp), the first received at or "
                             "after it (time), or stamp where most frames have one, else time (auto)")
    parser.add_argument("--command-within-s", type=float, default=0.1,
                        help="--match time: the longest a frame waits for its command (one control period)")
    parser.add_argument("--stale-s", type=float, default=0.5, help="a gap longer than this between frames ends an episode")
    parser.add_argument("--goal-jump-m", type=float, default=1.0, help="a goal jump longer than this ends an episode")
    opts = parser.parse_args(argv)
    bag, out, export_dir = Path(opts.bag), Path(opts.out), Path(opts.export_dir)
    meta_path = export_dir / f"{opts.policy}_policy.json"
    if out.exists():
        parser.error(f"{out} exists: name a new dataset directory (nothing is overwritten)")
    if not bag.exists():
        parser.error(f"bag {bag} does not exist")
    if not meta_path.is_file():
        parser.error(f"{meta_path} does not exist: export the policy first (export_onnx.py --policies {opts.policy})")
    for flag in ("stale_s", "goal_jump_m", "command_within_s"):
        if not getattr(opts, flag) > 0:
            parser.error(f"--{flag.replace('_', '-')} {getattr(opts, flag)}: must be > 0")
    from common.env import MAX_ANGULAR_SPEED, MAX_LINEAR_SPEED
    meta = json.loads(meta_path.read_text())
    topics = {"image": opts.image_topic, "goal": opts.goal_topic, "cmd": opts.cmd_topic}
    try:
        student = checked_student(Path(opts.checkpoint), meta["trained_on"]) if opts.checkpoint else None
        messages = read_bag(bag, topics)
        episodes, counts = frames_of(messages, meta["control_hz"], opts.stale_s, opts.goal_jump_m, MAX_LINEAR_SPEED,
                                     MAX_ANGULAR_SPEED, opts.match, opts.command_within_s)
        if counts["frames_without_goal"] == counts["frames_taken"]:
            raise BagError(f"bag {bag}: none of the {counts['frames_taken']} images taken on {opts.image_topic!r} comes "
                           f"after a goal on {opts.goal_topic!r} ({len(messages['goal'])} goals in the bag)")
        if not episodes:
            how = ("carries the stamp of an image taken (--match stamp; a sender stamping with its own clock needs "
                   "--match time)" if counts["command_match"] == "stamp" else
                   f"was received within {opts.command_within_s:g} s of an image taken (--match time, "
                   f"--command-within-s)")
            raise BagError(f"bag {bag}: no command on {opts.cmd_topic!r} {how}: of the {counts['frames_taken']} images "
                           f"taken on {opts.image_topic!r} at {meta['control_hz']:g} Hz, "
                           f"{counts['frames_without_goal']} came before any goal on {opts.goal_topic!r} (the bag "
                           f"has {len(messages['image'])} images, {len(messages['goal'])} goals, "
                           f"{len(messages['cmd'])} commands)")
        if counts["frames_without_command"] or counts["frames_without_goal"]:
            warn(f"of {counts['frames_taken']} frames taken, {counts['frames_without_goal']} came before any goal and "
                 f"{counts['frames_without_command']} have no command (--match {counts['command_match']}): left out")
        short = [len(e) for e in episodes if len(e) < meta["window"]]
        if len(short) == len(episodes):
            raise BagError(f"bag {bag}: every episode is shorter than the student's window of {meta['window']} "
                           f"frames ({', '.join(map(str, short))} frames; a gap over --stale-s {opts.stale_s:g} s or a "
                           f"goal jump over --goal-jump-m {opts.goal_jump_m:g} m ends one)")
        if short:
            warn(f"{len(short)} of {len(episodes)} episodes are shorter than the student's window of "
                 f"{meta['window']} frames ({', '.join(map(str, short))} frames): dropped")
            episodes = [e for e in episodes if len(e) >= meta["window"]]
        decode_frames(bag, opts.image_topic, episodes, (meta["trained_on"]["image_width"],
                                                        meta["trained_on"]["image_height"]))
    except (ValueError, FileNotFoundError) as exc:  # a BagError, a frame the node could not read either, a checkpoint
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    tmp = out.with_name(f".tmp_{out.name}_{os.getpid()}")  # renamed into place once whole: no half dataset
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        write_dataset(tmp, episodes, meta["trained_on"], {
            "bag": str(bag), "topics": topics, "stale_s": opts.stale_s, "goal_jump_m": opts.goal_jump_m,
            "control_hz": meta["control_hz"], "command_within_s": opts.command_within_s, **counts,
            "short_episodes_dropped": len(short)})
        result = replay(tmp, export_dir, opts.policy, opts.precision)
        if student is not None:
            result["torch_checkpoint"] = checkpoint_error(tmp, student, Path(opts.checkpoint))
        (tmp / "action_error.json").write_text(json.dumps(result, indent=1))
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    print(json.dumps({"dataset": str(out), "episodes": len(episodes), "frames": sum(map(len, episodes)),
                      "command_match": counts["command_match"], "policy": opts.policy,
                      "action_error": result["action_error"],
                      **({"checkpoint_action_error": result["torch_checkpoint"]["action_error"]} if student else {})}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
