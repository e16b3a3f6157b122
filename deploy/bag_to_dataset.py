"""A ROS 2 bag of driving (a robot's, or deploy/sim_robot.py --record's) as the project's dataset, and the
exported student's commands replayed on it frame by frame.

    python deploy/bag_to_dataset.py BAG OUT --export-dir runs/cpu/export            # ours, FP32
    python deploy/bag_to_dataset.py BAG OUT --export-dir runs/cpu/export --image-topic /camera/color/image_raw \
        --goal-topic /goal_in_base_link --cmd-topic /cmd_vel --policy rgb_single_none

Reads the bag with the `rosbags` package (MCAP and sqlite3, no ROS installation; deploy/requirements-ros.txt):
an image topic (sensor_msgs/Image in any encoding deploy/policy_node.py reads, or CompressedImage), a goal
topic (geometry_msgs/PointStamped in the robot frame) and a command topic (geometry_msgs/TwistStamped, matched
to the image it carries the stamp of, as the node stamps its commands; or Twist, matched to the first command
recorded after the image). The frames are taken at the policy's control rate (an image at least 0.5 / rate
after the last one taken), each with the newest goal stamped at or before it and its command, normalised by
the robot's speed limits (common.env, as the dataset's action). An episode ends where the node restarts its
window: a gap longer than --stale-s between two frames, or the goal jumping by more than --goal-jump-m.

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


def nanoseconds(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def read_bag(path: Path, topics: dict) -> dict:
    """topics {'image', 'goal', 'cmd': topic} -> {role: [(stamp ns, bag time ns, message)]} in bag order."""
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
                msg = reader.deserialize(raw, connection.msgtype)
                stamp = nanoseconds(msg.header.stamp) if hasattr(msg, "header") else bag_time
                messages[role_of[connection.topic]].append((stamp, bag_time, msg, connection.msgtype))
    except BagError:
        raise
    except Exception as exc:  # rosbags' own errors for a truncated or damaged bag, or one of another format
        raise BagError(f"bag {path} could not be read: {type(exc).__name__}: {' '.join(str(exc).split())}") from exc
    return messages


def frames_of(messages: dict, control_hz: float, stale_s: float, goal_jump_m: float, max_linear: float,
              max_angular: float) -> list[list[dict]]:
    """The bag's messages -> episodes, each a list of frames {'image', 'goal' (2,), 'action' (3,), 'stamp'}."""
    from policy_node import compressed_to_rgb, image_to_rgb
    goals = sorted((s, np.array([m.point.x, m.point.y], np.float64)) for s, _, m, _ in messages["goal"])
    goal_stamps = np.array([s for s, _ in goals], np.int64)
    stamped = {s: m for s, _, m, t in messages["cmd"] if t.endswith("TwistStamped")}
    unstamped = sorted((b, m) for _, b, m, t in messages["cmd"] if not t.endswith("TwistStamped"))
    unstamped_times = np.array([b for b, _ in unstamped], np.int64)
    episodes, last, last_goal, min_gap = [], None, None, int(0.5e9 / control_hz)
    for stamp, bag_time, msg, msgtype in sorted(messages["image"], key=lambda m: m[0]):
        if last is not None and stamp - last < min_gap:
            continue  # faster than the control rate
        g = int(np.searchsorted(goal_stamps, stamp, side="right")) - 1
        if g < 0:
            continue  # no goal yet
        if stamped:
            twist = stamped.get(stamp)
            twist = twist.twist if twist is not None else None
        else:
            c = int(np.searchsorted(unstamped_times, bag_time, side="left"))
            twist = unstamped[c][1] if c < len(unstamped) else None
        if twist is None:
            continue  # no command for this frame
        goal = goals[g][1]
        if (last is None or stamp - last > stale_s * 1e9
                or (last_goal is not None and np.hypot(*(goal - last_goal)) > goal_jump_m)):
            episodes.append([])
        decode = compressed_to_rgb if msgtype.endswith("CompressedImage") else image_to_rgb
        episodes[-1].append({"image": decode(msg), "goal": goal, "stamp": stamp,
                             "action": np.array([twist.linear.x / max_linear, twist.linear.y / max_linear,
                                                 twist.angular.z / max_angular])})
        last, last_goal = stamp, goal
    return episodes


def write_dataset(tmp: Path, episodes: list[list[dict]], trained_on: dict, source: dict) -> None:
    """The episodes in the dataset format (docs/dataset.md), at trained_on's image size, into the new directory tmp."""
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
            image = f["image"]
            rgb[t, 0] = image if image.shape[:2] == (h, w) else cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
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
    parser.add_argument("--cmd-topic", default="cmd_vel_stamped", help="TwistStamped (matched by stamp) or Twist")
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
    if opts.stale_s <= 0 or opts.goal_jump_m <= 0:
        parser.error(f"--stale-s {opts.stale_s} / --goal-jump-m {opts.goal_jump_m}: each must be > 0")
    from common.env import MAX_ANGULAR_SPEED, MAX_LINEAR_SPEED
    meta = json.loads(meta_path.read_text())
    topics = {"image": opts.image_topic, "goal": opts.goal_topic, "cmd": opts.cmd_topic}
    try:
        student = checked_student(Path(opts.checkpoint), meta["trained_on"]) if opts.checkpoint else None
        messages = read_bag(bag, topics)
        episodes = frames_of(messages, meta["control_hz"], opts.stale_s, opts.goal_jump_m, MAX_LINEAR_SPEED,
                             MAX_ANGULAR_SPEED)
        if not episodes:
            raise BagError(f"bag {bag}: no image on {opts.image_topic!r} has both a goal on {opts.goal_topic!r} at or "
                           f"before its stamp and a command on {opts.cmd_topic!r} ({len(messages['image'])} images, "
                           f"{len(messages['goal'])} goals, {len(messages['cmd'])} commands)")
    except (ValueError, FileNotFoundError) as exc:  # a BagError, a frame the node could not read either, a checkpoint
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    tmp = out.with_name(f".tmp_{out.name}_{os.getpid()}")  # renamed into place once whole: no half dataset
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        write_dataset(tmp, episodes, meta["trained_on"], {"bag": str(bag), "topics": topics, "stale_s": opts.stale_s,
                                                          "goal_jump_m": opts.goal_jump_m, "control_hz": meta["control_hz"]})
        result = replay(tmp, export_dir, opts.policy, opts.precision)
        if student is not None:
            result["torch_checkpoint"] = checkpoint_error(tmp, student, Path(opts.checkpoint))
        (tmp / "action_error.json").write_text(json.dumps(result, indent=1))
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    print(json.dumps({"dataset": str(out), "episodes": len(episodes), "frames": sum(map(len, episodes)),
                      "policy": opts.policy, "action_error": result["action_error"],
                      **({"checkpoint_action_error": result["torch_checkpoint"]["action_error"]} if student else {})}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
