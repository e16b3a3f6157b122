"""A camera driver's process, written apart from the node: what tests/test_deploy.py and
benchmarks/bench_ros_transport.py publish full-size frames from, in a process of its own (the middleware's
transport settings are a process's: FASTDDS_DEFAULT_PROFILES_FILE is read once, when the first participant
is made).

    python tests/ros_camera.py --width 1280 --height 720 --rate 30 --frames 90
    python tests/ros_camera.py --width 640 --height 480 --gap-s 2 --frames 4      # single frames seconds apart

Publishes sensor_msgs/Image on camera/front/image_raw with the sensor-data QoS camera drivers use (best effort,
keep last 5; --qos default: ROS's default profile, reliable, keep last 10), each frame stamped with the clock
when it is sent, as drivers stamp them; and a goal (geometry_msgs/PointStamped, base_link, reliable) at
20 Hz from before the first frame to after the last, as a motion-capture system would. Waits for a subscriber
on the image and goal topics first. Prints one JSON line at the end: the stamps (ns) of the frames it sent.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

TOPIC = "camera/front/image_raw"
GOAL_HZ = 20.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--encoding", default="bgr8", choices=["bgr8", "rgb8"])
    parser.add_argument("--rate", type=float, default=30.0, help="frames a second (a stream)")
    parser.add_argument("--gap-s", type=float, default=0.0, help="seconds between frames instead of --rate")
    parser.add_argument("--frames", type=int, default=90)
    parser.add_argument("--qos", default="sensor_data", choices=["sensor_data", "default"])
    parser.add_argument("--wait-s", type=float, default=20.0, help="how long to wait for a subscriber")
    parser.add_argument("--settle-s", type=float, default=1.0, help="goals only, after the subscriber matched")
    parser.add_argument("--linger-s", type=float, default=1.0, help="goals only, after the last frame")
    opts = parser.parse_args()
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy
    from geometry_msgs.msg import PointStamped
    from rclpy.qos import QoSProfile, qos_profile_sensor_data
    from sensor_msgs.msg import Image

    rclpy.init()
    node = rclpy.create_node("test_camera_driver")
    qos = qos_profile_sensor_data if opts.qos == "sensor_data" else QoSProfile(depth=10)
    image_pub = node.create_publisher(Image, TOPIC, qos)
    goal_pub = node.create_publisher(PointStamped, "goal", 10)
    rng = np.random.default_rng(0)  # four frames made once (a message's uint8[] from bytes costs 26 ms at 1280x720)
    frames = [Image(height=opts.height, width=opts.width, encoding=opts.encoding, step=3 * opts.width,
                    data=rng.integers(0, 256, (opts.height, opts.width, 3), dtype=np.uint8).tobytes()) for _ in range(4)]

    def send_goal() -> None:
        goal = PointStamped()
        goal.header.stamp, goal.header.frame_id = node.get_clock().now().to_msg(), "base_link"
        goal.point.x, goal.point.y = 1.5, 0.3
        goal_pub.publish(goal)

    node.create_timer(1.0 / GOAL_HZ, send_goal)

    def spin_until(deadline: float) -> None:
        while (left := deadline - time.monotonic()) > 0:
            rclpy.spin_once(node, timeout_sec=min(left, 0.01))

    deadline = time.monotonic() + opts.wait_s
    while image_pub.get_subscription_count() == 0 or goal_pub.get_subscription_count() == 0:
        if time.monotonic() > deadline:
            print(f"error: no subscriber on {TOPIC} and goal within {opts.wait_s} s", file=sys.stderr)
            return 2
        rclpy.spin_once(node, timeout_sec=0.05)
    spin_until(time.monotonic() + opts.settle_s)
    period = opts.gap_s or 1.0 / opts.rate
    sent, start = [], time.monotonic()
    for k in range(opts.frames):
        msg = frames[k % len(frames)]
        msg.header.stamp, msg.header.frame_id = node.get_clock().now().to_msg(), "front_camera"
        image_pub.publish(msg)
        sent.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
        spin_until(start + (k + 1) * period)
    spin_until(time.monotonic() + opts.linger_s)
    print(json.dumps({"sent": sent}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
