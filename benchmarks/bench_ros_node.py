"""Benchmark the ROS 2 node (deploy/policy_node.py) against the bare exported step, in one run.

    python benchmarks/bench_ros_node.py --export-dir runs/cpu/export [--policy rgb_single_infonce] [--seconds 20]

A camera node publishes random front images (the trained size) and a goal at 10 Hz; the policy node runs
as on a robot; the camera node timestamps each image and the matching stamped command when it comes back.
Prints one JSON line: the node's compute per step (image conversion, preprocessing, the ONNX step: what
the node adds to the bare step), the image-to-Twist time through the graph (which also holds the wait
for the node's next 10 Hz tick: up to one period by design, since the window takes one frame per
period), and the bare step's time on the same inputs (ONNX Runtime, 1 thread), all in ms, median,
mean and p99. Needs deploy/requirements-ros.txt (make ros).
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "deploy"))
sys.path.insert(0, str(ROOT))
from common.cli import OneLineParser, positive, user_errors  # noqa: E402
from policy_node import StreamingStudent  # noqa: E402  (numpy, OpenCV and ONNX Runtime only)


def stats(ms) -> dict:
    ms = np.asarray(ms, np.float64)
    return {"median_ms": float(np.median(ms)), "mean_ms": float(ms.mean()), "p99_ms": float(np.percentile(ms, 99)),
            "n": int(len(ms))}


def main() -> None:
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--export-dir", required=True, help="export_onnx.py's output directory; required")
    parser.add_argument("--policy", default="rgb_single_infonce", help="which exported policy the node runs")
    parser.add_argument("--seconds", type=positive(float), default=20.0, help="how long the camera streams")
    opts = parser.parse_args()
    with user_errors():  # a missing export or policy: one line, exit 2, before ROS is imported
        student = StreamingStudent(opts.export_dir, opts.policy)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy
    from geometry_msgs.msg import PointStamped, TwistStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import Image

    from policy_node import image_to_rgb, make_node

    # The bare step on the same kind of inputs, before any ROS.
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (50, student.height, student.width, 3), dtype=np.uint8)
    frames = [student.preprocess(im) for im in images]
    student.act(frames[0], (1.0, 0.0))
    bare = []
    for k in range(300):
        t0 = time.perf_counter()
        student.act(frames[k % len(frames)], (1.0, 0.0))
        bare.append(1000 * (time.perf_counter() - t0))
    node_side = []
    for k in range(300):  # what the node does per step beyond the bare step: conversion and preprocessing
        msg = Image(height=student.height, width=student.width, encoding="rgb8", step=3 * student.width,
                    data=images[k % len(images)].tobytes())
        t0 = time.perf_counter()
        frame = student.preprocess(image_to_rgb(msg))
        student.act(frame, (1.0, 0.0))
        node_side.append(1000 * (time.perf_counter() - t0))

    rclpy.init()
    policy = make_node()(export_dir=opts.export_dir, policy=opts.policy)
    camera = Node("bench_camera")
    image_pub = camera.create_publisher(Image, "camera/front/image_raw", 1)
    goal_pub = camera.create_publisher(PointStamped, "goal", 10)
    sent, round_trip = {}, []

    def on_command(msg):
        key = (msg.header.stamp.sec, msg.header.stamp.nanosec)
        if key in sent:
            round_trip.append(1000 * (time.perf_counter() - sent.pop(key)))

    camera.create_subscription(TwistStamped, "cmd_vel_stamped", on_command, 10)
    executor = SingleThreadedExecutor()
    executor.add_node(policy)
    executor.add_node(camera)
    start, k, next_frame = time.monotonic(), 0, time.monotonic()
    while time.monotonic() - start < opts.seconds:
        if time.monotonic() >= next_frame:
            msg = Image(height=student.height, width=student.width, encoding="rgb8", step=3 * student.width,
                        data=images[k % len(images)].tobytes())
            msg.header.stamp.sec, msg.header.stamp.nanosec = k // 10, (k % 10) * 100_000_000
            goal = PointStamped()
            goal.header.frame_id, goal.point.x, goal.point.y = "base_link", 1.5, 0.2
            goal_pub.publish(goal)
            sent[(msg.header.stamp.sec, msg.header.stamp.nanosec)] = time.perf_counter()
            image_pub.publish(msg)
            k, next_frame = k + 1, next_frame + 0.1
        executor.spin_once(timeout_sec=0.002)
    executor.shutdown()
    policy.destroy_node()
    camera.destroy_node()
    rclpy.try_shutdown()
    print(json.dumps({"benchmark": "ros_node", "policy": opts.policy, "export_dir": opts.export_dir,
                      "bare_step": stats(bare), "node_compute_per_step": stats(node_side),
                      "image_to_twist_through_the_graph": stats(round_trip),
                      "images_sent": k, "commands_matched": len(round_trip),
                      "node_over_bare_median": float(np.median(node_side) / np.median(bare))}))


if __name__ == "__main__":
    main()
