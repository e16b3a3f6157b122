"""The robot's real data (issue 54), over a real ROS 2 graph on localhost: full-size camera frames (640x480,
1280x720) over best effort from a camera driver's process of its own (tests/ros_camera.py), set up as
docs/deploy.md tells a robot, reach the node in its own process, and without the transport profile on the
camera's side the node says so; and bags as real cameras and stacks write them (rosbags' own writer, 30 and
15 Hz cameras, commands on the sender's clock) become episodes at the control rate. Needs
deploy/requirements-ros.txt (make test-ros)."""
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from test_deploy import bag_to_dataset, export_dir, ros, spin_for  # noqa: F401 (the fixtures, made again here)

pytestmark = pytest.mark.ros
ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


CAMERA = ROOT / "tests" / "ros_camera.py"
PROFILE = ROOT / "deploy" / "fastdds_large_images.xml"


def start_node(export_dir: Path) -> subprocess.Popen:
    """deploy/policy_node.py in its own process, as the README starts it (it loads deploy/'s transport profile)."""
    env = {k: v for k, v in os.environ.items() if k != "FASTDDS_DEFAULT_PROFILES_FILE"}
    return subprocess.Popen([sys.executable, str(ROOT / "deploy" / "policy_node.py"), "--ros-args", "-p",
                             f"export_dir:={export_dir}", "-p", "policy:=rgb_single_none"], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def stop_node(node: subprocess.Popen) -> str:
    node.send_signal(signal.SIGINT)
    log, _ = node.communicate(timeout=30)
    assert node.returncode == 0, log
    return log


def camera(executor, *, profile: bool, **flags) -> list[int]:
    """tests/ros_camera.py in its own process, its environment set as docs/deploy.md tells a robot's launch (the
    profile, or nothing: Fast DDS's defaults), spinning `executor` while it runs. -> the stamps it sent (ns)."""
    env = {k: v for k, v in os.environ.items() if k != "FASTDDS_DEFAULT_PROFILES_FILE"}
    if profile:
        env["FASTDDS_DEFAULT_PROFILES_FILE"] = str(PROFILE)
    argv = [sys.executable, str(CAMERA)] + [f"--{k.replace('_', '-')}={v}" for k, v in flags.items()]
    process = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while process.poll() is None:
        assert time.monotonic() < deadline, f"{argv} did not end within 120 s"
        executor.spin_once(timeout_sec=0.01)
    out, err = process.communicate()
    assert process.returncode == 0, err
    spin_for(executor, 0.7)  # the node's last ticks, then its stall (longer than stale_s): a new window
    return json.loads(out.strip().splitlines()[-1])["sent"]


def command_listener(name: str):
    """A node in this process keeping the stamps of the stamped commands (what the node echoes). -> (node, stamps)."""
    from geometry_msgs.msg import TwistStamped
    from rclpy.node import Node
    listener, stamps = Node(name), []
    listener.create_subscription(TwistStamped, "cmd_vel_stamped", lambda m: stamps.append(
        m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec), 100)
    return listener, stamps


def test_full_size_frames_over_best_effort_reach_the_node(export_dir, ros):
    """640x480 and 1280x720 bgr8 frames from a best-effort camera process (and one with ROS's default, reliable
    profile) given deploy/'s transport profile as docs/deploy.md says, to the node in its own process: as streams at
    15 and 30 Hz, every frame arrives (the node's count at exit) and the node drives on them, newest first (their
    stamps echoed on cmd_vel_stamped); as single frames seconds apart, every frame is used. No loss warning."""
    from rclpy.executors import SingleThreadedExecutor
    listener, echoed = command_listener("stream_listener")
    executor = SingleThreadedExecutor()
    executor.add_node(listener)
    node, sent_total = start_node(export_dir), 0
    try:
        for width, height in ((640, 480), (1280, 720)):
            for rate, qos in ((15, "sensor_data"), (30, "sensor_data"), (30, "default")):
                before = len(echoed)
                sent = camera(executor, profile=True, width=width, height=height, rate=rate, frames=3 * rate, qos=qos)
                sent_now = set(sent)
                used = [t for t in dict.fromkeys(echoed[before:]) if t in sent_now]  # in the order used
                sent_total += len(sent)
                # The node acts on frames of this stream, each newer than the last (how many depends on how often
                # its 10 Hz tick got a core, so it is not counted here: that every frame arrived is, at exit).
                assert used and used == sorted(used), (width, height, rate, qos, len(used))
            before = len(echoed)
            sent = camera(executor, profile=True, width=width, height=height, gap_s=1.5, frames=3)
            sent_total += len(sent)
            assert set(sent) <= set(echoed[before:]), (width, height, "single frames", sent, set(echoed[before:]))
    finally:
        log = stop_node(node)
        executor.shutdown()
        listener.destroy_node()
    assert "transport: Fast DDS profile" in log and str(PROFILE) in log, log
    assert f"camera: {sent_total} frames received, 0 lost in transport" in log, log
    assert "frames are being lost" not in log, log


def test_without_the_profile_on_the_camera_side_the_node_warns_once(export_dir, ros):
    """The camera process with Fast DDS's defaults (a 512 KB segment) streaming 640x480 frames at 30 Hz: the node,
    its own profile loaded, gets few or none; it says so once, in one line naming the profile to give the camera's
    process, and counts the loss at exit."""
    from rclpy.executors import SingleThreadedExecutor
    listener, _ = command_listener("lossy_listener")
    executor = SingleThreadedExecutor()
    executor.add_node(listener)
    node = start_node(export_dir)
    try:
        sent = camera(executor, profile=False, width=640, height=480, rate=30, frames=90)
        camera(executor, profile=False, width=640, height=480, rate=30, frames=60)  # more loss: still one line
    finally:
        log = stop_node(node)
        executor.shutdown()
        listener.destroy_node()
    warnings = [line for line in log.splitlines() if "camera frames are being lost" in line]
    assert len(warnings) == 1, log
    assert f"FASTDDS_DEFAULT_PROFILES_FILE={PROFILE}" in warnings[0] and "image_transport:=compressed" in warnings[0]
    received = int(re.search(r"camera: (\d+) frames received, (\d+) lost in transport", log)[1])
    assert received < 0.5 * (len(sent) + 60), log


SENDER_CLOCK_S = 1000.25  # how far ahead of the camera's clock the command sender's own clock is


def robot_bag(path: Path, storage: str, camera_hz: float, cmd_type: str, drives=(8.0, 8.0), size=(160, 120)) -> dict:
    """A robot's bag, written with rosbags' own writer and serializer (no ROS, no project code): drives of the
    given seconds, 2 s apart, each a bgr8 camera at camera_hz (stamped on the camera's clock, 3 ms of jitter,
    received 5 ms later), a goal at 20 Hz and commands at 20 Hz (geometry_msgs/Twist, or TwistStamped stamped
    with the sender's own clock, SENDER_CLOCK_S ahead), received 2 ms after they are sent. Frame k of the bag
    is uniform, red k % 256 and green k // 256, so that a dataset's frame says which it was; command c's vx is
    c * 1e-3 m/s. -> the bag's receive times (ns): {'frames': [...], 'commands': [...]}."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.LATEST)
    T = store.types
    types = {"camera/color/image_raw": "sensor_msgs/msg/Image", "goal": "geometry_msgs/msg/PointStamped",
             "cmd_vel": f"geometry_msgs/msg/{cmd_type}"}
    writer = Writer(path, version=9, storage_plugin={"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage])
    writer.open()
    connections = {topic: writer.add_connection(topic, msgtype, typestore=store) for topic, msgtype in types.items()}
    rng, w, h = np.random.default_rng(7), *size
    queue, times = [], {"frames": [], "commands": []}

    def header(ns: int):
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                        frame_id="base_link")

    start, frame, command = 50 * 10**9, 0, 0
    for drive, length in enumerate(drives):
        for k in range(int(round(length * camera_hz))):
            stamp = start + int(1e9 * k / camera_hz + rng.uniform(-3e6, 3e6))
            bgr = np.zeros((h, w, 3), np.uint8)
            bgr[..., 2], bgr[..., 1] = frame % 256, frame // 256
            msg = T["sensor_msgs/msg/Image"](header=header(stamp), height=h, width=w, encoding="bgr8", is_bigendian=0,
                                              step=3 * w, data=bgr.reshape(-1))
            queue.append((stamp + 5_000_000, "camera/color/image_raw", msg))
            times["frames"].append(stamp + 5_000_000)
            frame += 1
        for c in range(int(length * 20) + 1):
            sent = start + c * 50_000_000
            twist = T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=command * 1e-3, y=0.0, z=0.0),
                                                 angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.1))
            msg = twist if cmd_type == "Twist" else T["geometry_msgs/msg/TwistStamped"](
                header=header(sent + int(SENDER_CLOCK_S * 1e9)), twist=twist)
            queue.append((sent + 2_000_000, "cmd_vel", msg))
            times["commands"].append(sent + 2_000_000)
            command += 1
            goal = T["geometry_msgs/msg/PointStamped"](header=header(sent), point=T["geometry_msgs/msg/Point"](
                x=3.0 + 2 * drive, y=0.2, z=0.0))  # a new goal each drive (more than --goal-jump-m away)
            queue.append((sent - 10_000_000, "goal", goal))
        start += int(length * 1e9) + 2 * 10**9
    for received, topic, msg in sorted(queue, key=lambda m: m[0]):
        writer.write(connections[topic], received, store.serialize_cdr(msg, types[topic]))
    writer.close()
    return times


@pytest.mark.parametrize("storage,camera_hz,cmd_type", [("mcap", 30, "TwistStamped"), ("sqlite3", 30, "Twist"),
                                                        ("mcap", 15, "Twist"), ("sqlite3", 15, "TwistStamped")])
def test_a_real_cameras_bag_converts_at_the_control_rate(export_dir, tmp_path, storage, camera_hz, cmd_type):
    """Two 8 s drives from a 30 or 15 Hz camera, commands at 20 Hz on their sender's clock: one episode a drive, its
    frames taken at 10 Hz (80 +- 1 each, a frame of the camera's at every tick: 3 apart at 30 Hz, 1 or 2 at 15 Hz),
    each frame's command the first the bag received after it (matched by time: the command stamps are no image's).
    With --match stamp the stamped commands match no image: one line, exit 2."""
    from common.dataset import EpisodeDataset
    from common.env import MAX_LINEAR_SPEED
    bag, out = tmp_path / "robot", tmp_path / "data"
    times = robot_bag(bag, storage, camera_hz, cmd_type)
    run = bag_to_dataset(bag, out, "--export-dir", export_dir, "--policy", "rgb_single_none",
                         "--image-topic", "camera/color/image_raw", "--cmd-topic", "cmd_vel")
    assert run.returncode == 0 and not run.stderr, run.stderr
    summary = json.loads(run.stdout)
    assert summary["command_match"] == "time" and summary["episodes"] == 2, summary
    data = EpisodeDataset(out)
    frame_times, command_times = np.array(times["frames"]), np.array(times["commands"])
    for episode in data.episodes:
        rgb = np.asarray(episode["rgb"][:, 0])  # (T, h, w, 3): uniform frames
        source = rgb[:, 0, 0, 0].astype(int) + 256 * rgb[:, 0, 0, 1].astype(int)
        assert (rgb == rgb[:, :1, :1]).all()
        assert abs(len(source) - 8 * 10) <= 1, len(source)
        steps = np.diff(source)
        assert set(steps[:-1]) <= ({3} if camera_hz == 30 else {1, 2}), steps
        first_after = np.searchsorted(command_times, frame_times[source], side="left")  # the command to expect
        np.testing.assert_allclose(np.asarray(episode["action"])[:, 0] * MAX_LINEAR_SPEED, first_after * 1e-3, atol=1e-9)
    if cmd_type == "TwistStamped":
        refused = bag_to_dataset(bag, tmp_path / "by_stamp", "--export-dir", export_dir, "--policy", "rgb_single_none",
                                 "--image-topic", "camera/color/image_raw", "--cmd-topic", "cmd_vel", "--match", "stamp")
        lines = refused.stderr.strip().splitlines()
        assert refused.returncode == 2 and len(lines) == 1 and "carries the stamp of an image taken" in lines[0], lines
        assert not (tmp_path / "by_stamp").exists()


def test_a_bag_with_short_drives_says_so_or_refuses(export_dir, tmp_path):
    """A drive shorter than the student's window (5 frames) beside a long one: dropped, said on stderr; only short
    drives: one line, exit 2, nothing written."""
    from common.dataset import EpisodeDataset
    flags = ("--export-dir", export_dir, "--policy", "rgb_single_none", "--image-topic", "camera/color/image_raw",
             "--cmd-topic", "cmd_vel")
    robot_bag(tmp_path / "mixed", "mcap", 30, "Twist", drives=(3.0, 0.3))
    run = bag_to_dataset(tmp_path / "mixed", tmp_path / "mixed_data", *flags)
    assert run.returncode == 0 and "1 of 2 episodes are shorter than the student's window of 5 frames" in run.stderr
    assert len(EpisodeDataset(tmp_path / "mixed_data").episodes) == 1
    robot_bag(tmp_path / "short", "mcap", 30, "Twist", drives=(0.3, 0.3))
    refused = bag_to_dataset(tmp_path / "short", tmp_path / "short_data", *flags)
    lines = refused.stderr.strip().splitlines()
    assert refused.returncode == 2 and len(lines) == 1 and "every episode is shorter than the student's window of 5" \
        in lines[0], lines
    assert not (tmp_path / "short_data").exists()
