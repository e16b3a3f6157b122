"""A simulated robot over ROS 2: the PyBullet world (common.env.NavEnv) publishes the front camera and
the goal, takes the velocity commands, and steps; with the policy node beside it, one command drives
an episode and prints its outcome.

    python deploy/sim_robot.py --export-dir runs/cpu/export                              # one held-out look
    python deploy/sim_robot.py --export-dir runs/cpu/export --scene night --episode 3 --policy rgb_single_none

The episode is evaluate.py's (`evaluate.episode_options`: the same layout, start, goal and look for the
same --block, --scene and --episode), so its outcome can be set beside `evaluate.py --backend onnx`'s.
The simulator runs in lock step: it publishes frame k (sensor_msgs/Image rgb8 on camera/front/image_raw,
stamped k / 10 s) and the goal in the robot frame (geometry_msgs/PointStamped on goal, frame base_link),
waits for the command the policy node stamped with frame k (geometry_msgs/TwistStamped on
cmd_vel_stamped; the node publishes the same command as a Twist on cmd_vel), turns it back into the
normalized action and steps the world by one control period. Between episodes it stops publishing for
longer than the node's stale_s, so the node restarts its window (its rule). Both nodes run in this
process on one executor, talking through the middleware (Fast DDS; set ROS_AUTOMATIC_DISCOVERY_RANGE=
LOCALHOST to keep the graph on this machine), with deploy/fastdds_large_images.xml as the node loads it
(unless FASTDDS_DEFAULT_PROFILES_FILE is set). Prints one JSON line per episode.

--record BAG writes what the simulator sends (the images and goals) and receives (each frame's command, the
TwistStamped it stepped with) into a ROS 2 bag (MCAP, or --record-storage sqlite3; the `rosbags` package,
no ROS installation needed to read it), each message at its header stamp: frames are stamped on one
timeline across episodes, k / 10 s, with 1 s between episodes, so a reader sees the stall the node sees.
deploy/bag_to_dataset.py turns such a bag (or one recorded on a robot) into the project's dataset.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "deploy"))


def stamp_of(step: int):
    from builtin_interfaces.msg import Time
    return Time(sec=step // 10, nanosec=(step % 10) * 100_000_000)


EPISODE_GAP_FRAMES = 10  # between two episodes' stamps (1 s: longer than the node's stale_s, as the wall-clock stall)
RECORDED = {"camera/front/image_raw": "sensor_msgs/msg/Image", "goal": "geometry_msgs/msg/PointStamped",
            "cmd_vel_stamped": "geometry_msgs/msg/TwistStamped"}  # topic -> type, what --record writes


class BagRecorder:
    """A ROS 2 bag (rosbags' writer) in a temporary directory beside `path`, renamed to `path` by close():
    an interrupted run leaves no bag that looks whole. write(topic, msg) at the message's header stamp."""

    def __init__(self, path: Path, storage: str):
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore
        self.path, self.tmp = path, path.with_name(f".tmp_{path.name}_{os.getpid()}")
        self.writer = Writer(self.tmp, version=9, storage_plugin={"mcap": StoragePlugin.MCAP,
                                                                  "sqlite3": StoragePlugin.SQLITE3}[storage])
        self.writer.open()
        typestore = get_typestore(Stores.LATEST)
        self.connections = {topic: self.writer.add_connection(topic, msgtype, typestore=typestore)
                            for topic, msgtype in RECORDED.items()}

    def write(self, topic: str, msg) -> None:
        from rclpy.serialization import serialize_message
        stamp = msg.header.stamp
        self.writer.write(self.connections[topic], stamp.sec * 1_000_000_000 + stamp.nanosec, serialize_message(msg))

    def close(self, complete: bool) -> None:
        import shutil
        self.writer.close()
        if complete:
            os.rename(self.tmp, self.path)
        else:
            shutil.rmtree(self.tmp, ignore_errors=True)


def make_sim(env, export_meta: dict, recorder: BagRecorder | None = None):
    from geometry_msgs.msg import PointStamped, TwistStamped
    from rclpy.node import Node
    from sensor_msgs.msg import Image

    class SimRobot(Node):
        def __init__(self):
            super().__init__("omni_distill_sim_robot")
            self.env, self.meta = env, export_meta
            self.image_pub = self.create_publisher(Image, "camera/front/image_raw", 1)
            self.goal_pub = self.create_publisher(PointStamped, "goal", 10)
            self.create_subscription(TwistStamped, "cmd_vel_stamped", self.on_command, 10)
            self.commands = {}  # (sec, nanosec) -> (vx, vy, omega)
            self.recorder, self.frame_offset = recorder, 0  # frames are stamped frame_offset + step
            self.used = set()  # the frames whose command was taken (stamps are unique across episodes)

        def on_command(self, msg) -> None:
            t, key = msg.twist, (msg.header.stamp.sec, msg.header.stamp.nanosec)
            if self.recorder is not None and key not in self.commands and key not in self.used:
                self.recorder.write("cmd_vel_stamped", msg)  # the frame's command (the node repeats it each tick)
            self.commands[key] = (t.linear.x, t.linear.y, t.angular.z)

        def publish(self, obs: dict, step: int) -> None:
            rgb = np.ascontiguousarray(obs["rgb"][0])  # the front camera (H, W, 3) uint8
            image = Image(height=rgb.shape[0], width=rgb.shape[1], encoding="rgb8", is_bigendian=0,
                          step=3 * rgb.shape[1], data=rgb.tobytes())
            image.header.stamp, image.header.frame_id = stamp_of(step), "front_camera"
            goal = PointStamped()
            goal.header.stamp, goal.header.frame_id = stamp_of(step), "base_link"
            goal.point.x, goal.point.y = float(obs["goal"][0]), float(obs["goal"][1])
            self.goal_pub.publish(goal)
            self.image_pub.publish(image)
            if self.recorder is not None:
                self.recorder.write("goal", goal)
                self.recorder.write("camera/front/image_raw", image)

        def action_of(self, velocity) -> np.ndarray:
            a = self.meta["action"]
            return np.array([velocity[0] / a["linear_m_s"], velocity[1] / a["linear_m_s"],
                             velocity[2] / a["angular_rad_s"]], np.float32)

    return SimRobot


def drive(executor, sim, options: dict, timeout_s: float = 5.0) -> dict:
    """One episode in lock step: publish frame k, wait for the command stamped k, step. -> its outcome and actions."""
    obs, info = sim.env.reset(seed=0, options=options)
    # The node republishes its last command (stamped with its frame) at every tick until it stalls, so the
    # previous episode's last stamps are here too; frames restart at 0, so they would be taken for this one's.
    sim.commands.clear()
    actions, step = [], 0
    while True:
        frame = sim.frame_offset + step
        sim.publish(obs, frame)
        key, deadline = (stamp_of(frame).sec, stamp_of(frame).nanosec), time.monotonic() + timeout_s
        while key not in sim.commands:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no command for frame {step} within {timeout_s} s: is the policy node running?")
            executor.spin_once(timeout_sec=0.01)
        action = sim.action_of(sim.commands.pop(key))
        sim.used.add(key)
        actions.append(action)
        obs, _, terminated, truncated, info = sim.env.step(action)
        step += 1
        if terminated or truncated:
            break
    sim.frame_offset += step + EPISODE_GAP_FRAMES
    return {"event": info["event"], "steps": info["step"], "distance_moved": round(float(info["distance_moved"]), 4),
            "actions": np.array(actions)}


def main(argv=None) -> int:
    from common.cli import OneLineParser
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--export-dir", required=True, help="export_onnx.py's directory (runs/NAME/export)")
    parser.add_argument("--policy", default="rgb_single_infonce", help="the exported student")
    parser.add_argument("--precision", default="fp32", choices=["fp32", "fp16"])
    parser.add_argument("--scene", default="proc-600000", help="the look: a held-out look, a named scene, ...")
    parser.add_argument("--block", type=int, default=None,
                        help="evaluate.py's block of the episode (default: the scene's own: the first held-out look's "
                             "block for proc-600000, 4 / 5 for night / desert, 0 for the training scenes)")
    parser.add_argument("--episode", type=int, default=0, help="the layout's index within the block")
    parser.add_argument("--episodes", type=int, default=1, help="how many consecutive layouts to drive")
    parser.add_argument("--max-steps", type=int, default=0, help="episode time limit in control steps (0: evaluate.py's)")
    parser.add_argument("--record", default="", help="write the images, goals and commands into this ROS 2 bag (a new path)")
    parser.add_argument("--record-storage", default="mcap", choices=["mcap", "sqlite3"], help="the bag's storage format")
    opts = parser.parse_args(argv)
    if opts.record and os.path.exists(opts.record):
        parser.error(f"--record {opts.record} exists: name a new bag (nothing is overwritten)")
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    from policy_node import import_rclpy, make_node, use_large_image_transport
    rclpy = import_rclpy()  # the one-line error without ROS 2
    use_large_image_transport()  # before rclpy.init: the node's Fast DDS profile, unless the user set one
    from rclpy.executors import SingleThreadedExecutor

    import evaluate
    from common.dataset import camera_from_meta
    from common.env import NavEnv
    from common.scenes import HELD_OUT_LOOK_START, TEST_SCENES, TRAIN_SCENES, appearance_seed
    from common.world import CameraModel

    export_dir = Path(opts.export_dir)
    meta_path = export_dir / f"{opts.policy}_policy.json"
    if not meta_path.is_file():
        parser.error(f"{meta_path} does not exist: export the policy first (python export_onnx.py --run-dir "
                     f"{export_dir.parent} --policies {opts.policy})")
    meta = json.loads(meta_path.read_text())
    camera = CameraModel(**camera_from_meta(meta["trained_on"]))  # the camera the policy was trained with
    block = opts.block
    if block is None:
        seed = appearance_seed(opts.scene)
        block = (evaluate.LOOK_BLOCK + seed - HELD_OUT_LOOK_START if seed is not None and seed >= HELD_OUT_LOOK_START
                 else len(TRAIN_SCENES) + list(TEST_SCENES).index(opts.scene) if opts.scene in TEST_SCENES else 0)
    max_steps = opts.max_steps or evaluate.Args.max_steps
    env = NavEnv(obs_mode="images", camera=camera, max_steps=max_steps, cameras=(0,))
    rclpy.init()
    policy = make_node()(export_dir=str(export_dir), policy=opts.policy, precision=opts.precision)
    recorder = BagRecorder(Path(opts.record), opts.record_storage) if opts.record else None  # closed in finally
    sim = make_sim(env, meta, recorder)()
    complete = False
    executor = SingleThreadedExecutor()
    executor.add_node(policy)
    executor.add_node(sim)
    try:
        for episode in range(opts.episode, opts.episode + opts.episodes):
            result = drive(executor, sim, evaluate.episode_options(block, opts.scene, episode))
            print(json.dumps({"scene": opts.scene, "block": block, "episode": episode, "event": result["event"],
                              "steps": result["steps"], "distance_moved": result["distance_moved"],
                              "node_step_ms_p50": float(np.median(policy.step_ms)) if policy.step_ms else None}),
                  flush=True)
            end = time.monotonic() + policy.params["stale_s"] + 0.2  # a stall: the node restarts its window
            while time.monotonic() < end:
                executor.spin_once(timeout_sec=0.05)
        complete = True
    finally:
        if recorder is not None:
            recorder.close(complete)
        policy.stop()
        env.close()
        executor.shutdown()
        policy.destroy_node()
        sim.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
