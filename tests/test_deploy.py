"""The student on a robot over ROS 2 (deploy/): the closed loop over a real ROS 2 graph (Fast DDS on
localhost) against the in-process ONNX evaluation on the same layouts, the watchdog, image encodings
and sizes, bad goals, a camera publishing best effort or reliable, SIGINT and SIGTERM sent to the node
running as its own process (its last command a zero Twist), and bad parameters. Needs
deploy/requirements-ros.txt (make test-ros)."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from stages import stage_ok

pytestmark = pytest.mark.ros
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "deploy"))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


@pytest.fixture(scope="module")
def export_dir(recorded_run):
    run = recorded_run
    for argv in (["train_student.py", "--kd", "none", "--name", "rgb_single_none"],
                 ["export_onnx.py", "--policies", "rgb_single_none", "--latency-runs", "3", "--paced-runs", "2"]):
        stage_ok(argv[0], "--run-dir", run, *argv[1:], timeout=900)
    return run / "export"


@pytest.fixture
def ros():
    import rclpy
    rclpy.init()
    yield rclpy
    rclpy.try_shutdown()


def in_process_episode(export_dir: Path, options: dict, max_steps: int):
    """evaluate.py --backend onnx's episode, in this process: OnnxStudentPolicy through NavEnv."""
    from common.dataset import camera_from_meta
    from common.env import NavEnv
    from common.onnx_policy import OnnxStudentPolicy
    from common.world import CameraModel
    meta = json.loads((export_dir / "rgb_single_none_policy.json").read_text())
    camera = CameraModel(**camera_from_meta(meta["trained_on"]))
    policy = OnnxStudentPolicy(export_dir, "rgb_single_none", "rgb", "single", meta["window"], camera.max_depth)
    env = NavEnv(obs_mode="images", camera=camera, max_steps=max_steps, cameras=(0,))
    obs, info = env.reset(seed=0, options=options)
    actions, frames, goals = [], [], []
    while True:
        action = policy.act(obs["rgb"], obs["depth"], obs["goal"])
        actions.append(action)
        frames.append(obs["rgb"][0].copy())
        goals.append(obs["goal"].copy())
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    env.close()
    return {"event": info["event"], "steps": info["step"], "actions": np.array(actions), "frames": np.array(frames),
            "goals": np.array(goals)}


def test_closed_loop_over_ros_equals_the_in_process_onnx_evaluation(export_dir, ros):
    import evaluate
    import sim_robot
    from common.dataset import camera_from_meta
    from common.env import NavEnv
    from common.world import CameraModel
    from policy_node import make_node
    from rclpy.executors import SingleThreadedExecutor
    meta = json.loads((export_dir / "rgb_single_none_policy.json").read_text())
    env = NavEnv(obs_mode="images", camera=CameraModel(**camera_from_meta(meta["trained_on"])), max_steps=25, cameras=(0,))
    policy = make_node()(export_dir=str(export_dir), policy="rgb_single_none")
    sim = sim_robot.make_sim(env, meta)()
    executor = SingleThreadedExecutor()
    executor.add_node(policy)
    executor.add_node(sim)
    try:
        for block, scene, i in ((evaluate.LOOK_BLOCK, "proc-600000", 0), (5, "desert", 1)):
            options = evaluate.episode_options(block, scene, i)
            over_ros = sim_robot.drive(executor, sim, options)
            reference = in_process_episode(export_dir, options, 25)
            assert (over_ros["event"], over_ros["steps"]) == (reference["event"], reference["steps"])
            np.testing.assert_allclose(over_ros["actions"], reference["actions"], atol=1e-4, rtol=0)
            end = time.monotonic() + policy.params["stale_s"] + 0.2  # a stall between episodes: a fresh window
            while time.monotonic() < end:
                executor.spin_once(timeout_sec=0.05)
    finally:
        env.close()
        executor.shutdown()
        policy.destroy_node()
        sim.destroy_node()


def spin_for(executor, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.01)


def test_watchdog_bad_goals_and_encodings(export_dir, ros):
    """Images stop: a zero Twist within stale_s plus one period, and the node lives on. A NaN goal: a zero
    Twist. A bgr8 image gives the action of its rgb8 twin; an image twice the size is resized."""
    from geometry_msgs.msg import PointStamped, Twist
    from policy_node import StreamingStudent, image_to_rgb, make_node
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import Image
    node = make_node()(export_dir=str(export_dir), policy="rgb_single_none", stale_s=0.5)
    driver = Node("test_driver")
    image_pub = driver.create_publisher(Image, "camera/front/image_raw", 1)
    goal_pub = driver.create_publisher(PointStamped, "goal", 10)
    received = []
    driver.create_subscription(Twist, "cmd_vel", lambda m: received.append((time.monotonic(), m.linear.x, m.linear.y,
                                                                            m.angular.z)), 10)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    executor.add_node(driver)
    rng = np.random.default_rng(0)
    h, w = node.student.height, node.student.width

    def send(k, goal=(1.5, 0.3), encoding="rgb8", image=None):
        image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8) if image is None else image
        data = image[..., ::-1] if encoding == "bgr8" else image
        msg = Image(height=image.shape[0], width=image.shape[1], encoding=encoding, step=3 * image.shape[1],
                    data=np.ascontiguousarray(data).tobytes())
        msg.header.stamp.sec, msg.header.stamp.nanosec = k // 10, (k % 10) * 100_000_000
        g = PointStamped()
        g.header.frame_id, g.point.x, g.point.y = "base_link", float(goal[0]), float(goal[1])
        goal_pub.publish(g)
        image_pub.publish(msg)

    try:
        for k in range(15):  # 1.5 s of a live stream
            send(k)
            spin_for(executor, 0.1)
        assert any(abs(x) + abs(y) + abs(z) > 0 for _, x, y, z in received[-5:])  # driving
        stopped_at = time.monotonic()
        spin_for(executor, 1.0)  # the camera stalls
        zero = [t for t, x, y, z in received if t > stopped_at and (x, y, z) == (0.0, 0.0, 0.0)]
        assert zero and zero[0] - stopped_at <= 0.5 + 1 / node.student.meta["control_hz"] + 0.15
        for k in range(15, 20):  # the stream resumes; then a NaN goal
            send(k)
            spin_for(executor, 0.1)
        send(20, goal=(float("nan"), 0.0))
        spin_for(executor, 0.3)
        assert received[-1][1:] == (0.0, 0.0, 0.0) and node.goal is None
    finally:
        executor.shutdown()
        node.destroy_node()
        driver.destroy_node()
    # Encodings and sizes, through the node's own conversion and the exported step.
    student = StreamingStudent(export_dir, "rgb_single_none")
    image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    as_msg = {enc: Image(height=h, width=w, encoding=enc, step=3 * w,
                         data=np.ascontiguousarray(image[..., ::-1] if enc == "bgr8" else image).tobytes())
              for enc in ("rgb8", "bgr8")}
    actions = []
    for enc in ("rgb8", "bgr8"):
        student.reset()
        actions.append(student.act(student.preprocess(image_to_rgb(as_msg[enc])), (1.0, 0.5)))
    np.testing.assert_array_equal(actions[0], actions[1])
    large = np.repeat(np.repeat(image, 2, 0), 2, 1)  # twice the size: INTER_AREA back to the trained size
    np.testing.assert_array_equal(student.preprocess(large), student.preprocess(image))
    with pytest.raises(ValueError, match="mono8"):
        image_to_rgb(Image(height=h, width=w, encoding="mono8", step=w, data=bytes(h * w)))


def test_a_stateful_node_restarts_its_state_where_it_would_restart_the_window(export_dir, ros):
    """A --memory episode student on the node (its callbacks called as the executor calls them): each command is the
    exported step's with the state carried, and the state starts from zeros again on the node's restart rules: a
    goal that jumps by more than goal_jump_m, and a stream that resumes after a stall."""
    from geometry_msgs.msg import PointStamped
    from policy_node import StreamingStudent, make_node
    from sensor_msgs.msg import Image
    run = export_dir.parent
    for argv in (["train_student.py", "--kd", "none", "--memory", "episode", "--sequence-length", "4", "--name",
                  "stateful", "--dagger-rounds", "0"],
                 ["export_onnx.py", "--policies", "stateful", "--latency-runs", "3", "--paced-runs", "2"]):
        stage_ok(argv[0], "--run-dir", run, *argv[1:], timeout=900)
    node = make_node()(export_dir=str(export_dir), policy="stateful", stale_s=0.3)
    carried, fresh = StreamingStudent(export_dir, "stateful"), StreamingStudent(export_dir, "stateful")
    rng, h, w = np.random.default_rng(4), node.student.height, node.student.width
    stamp = iter(range(1000))

    def step(goal, restarted: bool):
        """One frame and goal through the node's callbacks and tick: its command against a student that carried its
        state and one that started from zeros at this frame (the expected one is `restarted`'s)."""
        image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        g = PointStamped()
        g.header.frame_id, g.point.x, g.point.y = "base_link", float(goal[0]), float(goal[1])
        msg = Image(height=h, width=w, encoding="rgb8", step=3 * w, data=image.tobytes())
        msg.header.stamp.sec = next(stamp)
        node.on_goal(g)
        node.on_image(msg)
        node.tick()
        if restarted:
            carried.reset()
        fresh.reset()
        expected = carried.velocity(carried.act(carried.preprocess(image), goal))
        from_zeros = fresh.velocity(fresh.act(fresh.preprocess(image), goal))
        np.testing.assert_allclose(node.last_velocity, expected, atol=1e-6)
        return np.abs(np.subtract(node.last_velocity, from_zeros)).max()

    try:
        carried_on = [step((1.5, 0.3 + 0.01 * k), restarted=k == 0) for k in range(5)]
        assert carried_on[0] < 1e-6 and max(carried_on[1:]) > 1e-4  # the state carries: not the fresh start's
        assert step((-1.0, -1.2), restarted=True) < 1e-6  # a goal jump of 2.1 m > goal_jump_m: from zeros
        assert step((-1.0, -1.19), restarted=False) > 1e-4
        time.sleep(0.4)  # the camera stalls past stale_s: the node stops and restarts when the stream resumes
        node.tick()
        assert node.last_velocity == (0.0, 0.0, 0.0)
        assert step((-1.0, -1.18), restarted=True) < 1e-6
    finally:
        node.destroy_node()


def rendered_frames(export_dir: Path, count: int) -> list[np.ndarray]:
    """`count` front-camera frames (h, w, 3) uint8 of a real episode at the policy's size, the robot turning in
    place (a camera's frames, not noise: what JPEG is made for)."""
    from common.dataset import camera_from_meta
    from common.env import NavEnv
    from common.world import CameraModel
    meta = json.loads((export_dir / "rgb_single_none_policy.json").read_text())
    env = NavEnv(obs_mode="images", camera=CameraModel(**camera_from_meta(meta["trained_on"])), max_steps=count + 1,
                 cameras=(0,))
    obs, _ = env.reset(seed=0, options={"layout_seed": 5, "scene": "lab"})
    frames = []
    for _ in range(count):
        frames.append(np.ascontiguousarray(obs["rgb"][0]))
        obs, *_ = env.step(np.array([0.0, 0.0, 0.5]))
    env.close()
    return frames


JPEG_QUALITY = 95  # what compressed_image_transport publishes by default
JPEG_ACTION_ERROR = 0.01  # the largest |action| difference JPEG may cause here (measured on the smoke student: 0.0005, with
# a mean pixel error of 0.91 grey levels on these frames; 1% of the action range leaves room for other students)


def test_every_camera_encoding_gives_the_rgb8_command(export_dir):
    """The same frames in each encoding a camera driver sends give the rgb8 commands: exactly for rgba8, bgra8
    (row padding included) and PNG; for yuv422 / yuv422_yuy2, exactly those of the frame the 4:2:2 samples
    hold (OpenCV's conversion; within a few grey levels of the original, so the byte order is right); for JPEG
    at quality 95, within JPEG_ACTION_ERROR of the rgb8 action. Another encoding or format: a ValueError naming it."""
    import cv2
    from policy_node import StreamingStudent, compressed_to_rgb, image_to_rgb
    from sensor_msgs.msg import CompressedImage, Image
    frames = rendered_frames(export_dir, 6)
    h, w = frames[0].shape[:2]
    student = StreamingStudent(export_dir, "rgb_single_none")

    def actions(images) -> np.ndarray:
        student.reset()
        return np.array([student.act(student.preprocess(im), (1.2, -0.4)) for im in images])

    def raw(array: np.ndarray, encoding: str, pad: int = 0) -> Image:
        rows = array.reshape(h, -1)
        rows = np.concatenate([rows, np.full((h, pad), 7, np.uint8)], 1) if pad else rows
        return Image(height=h, width=w, encoding=encoding, step=rows.shape[1], data=rows.tobytes())

    def compressed(image: np.ndarray, ext: str, fmt: str, params=()) -> CompressedImage:
        ok, buffer = cv2.imencode(ext, cv2.cvtColor(image, cv2.COLOR_RGB2BGR), list(params))
        assert ok
        return CompressedImage(format=fmt, data=buffer.tobytes())

    reference = actions(frames)
    alpha = np.random.default_rng(3).integers(0, 256, (h, w, 1), dtype=np.uint8)
    lossless = {"rgba8": lambda f: raw(np.concatenate([f, alpha], 2), "rgba8", pad=8),
                "bgra8": lambda f: raw(np.concatenate([f[..., ::-1], alpha], 2), "bgra8"),
                "bgr8": lambda f: raw(np.ascontiguousarray(f[..., ::-1]), "bgr8", pad=5)}
    for encoding, make in lossless.items():
        decoded = [image_to_rgb(make(f)) for f in frames]
        assert all(np.array_equal(d, f) for d, f in zip(decoded, frames)), encoding
        np.testing.assert_array_equal(actions(decoded), reference, err_msg=encoding)
    png = [compressed_to_rgb(compressed(f, ".png", "rgb8; png compressed bgr8")) for f in frames]
    assert all(np.array_equal(d, f) for d, f in zip(png, frames))
    np.testing.assert_array_equal(actions(png), reference)
    for encoding, to_yuv, from_yuv in (("yuv422", cv2.COLOR_RGB2YUV_UYVY, cv2.COLOR_YUV2RGB_UYVY),
                                       ("yuv422_yuy2", cv2.COLOR_RGB2YUV_YUY2, cv2.COLOR_YUV2RGB_YUY2)):
        samples = [cv2.cvtColor(f, to_yuv) for f in frames]  # (h, w, 2): what the camera driver sends
        decoded = [image_to_rgb(raw(y, encoding)) for y in samples]
        for d, y, f in zip(decoded, samples, frames):
            np.testing.assert_array_equal(d, cv2.cvtColor(y, from_yuv))
            assert np.abs(d.astype(int) - f).mean() < 4, (encoding, np.abs(d.astype(int) - f).mean())
        np.testing.assert_array_equal(actions(decoded), actions([cv2.cvtColor(y, from_yuv) for y in samples]))
    jpeg = [compressed_to_rgb(compressed(f, ".jpg", "rgb8; jpeg compressed bgr8", (cv2.IMWRITE_JPEG_QUALITY,
                                                                                     JPEG_QUALITY))) for f in frames]
    error = np.abs(actions(jpeg) - reference).max()
    pixel_error = np.mean([np.abs(j.astype(int) - f).mean() for j, f in zip(jpeg, frames)])
    print(f"JPEG q{JPEG_QUALITY}: mean pixel error {pixel_error:.2f}, largest action difference {error:.4f}")
    assert 0 < pixel_error < 3 and 0 < error <= JPEG_ACTION_ERROR, (pixel_error, error)
    with pytest.raises(ValueError, match="mono8"):
        image_to_rgb(Image(height=h, width=w, encoding="mono8", step=w, data=bytes(h * w)))
    with pytest.raises(ValueError, match="yuv422 image 5x2"):  # 4:2:2 needs an even width
        image_to_rgb(Image(height=2, width=5, encoding="yuv422", step=10, data=bytes(20)))
    with pytest.raises(ValueError, match="'16UC1; compressedDepth'"):
        compressed_to_rgb(CompressedImage(format="16UC1; compressedDepth", data=b"x"))
    with pytest.raises(ValueError, match="could not be decoded"):
        compressed_to_rgb(CompressedImage(format="jpeg", data=b"not a jpeg"))


def test_a_compressed_camera_drives_the_node(export_dir, ros):
    """image_transport:=compressed: the node reads sensor_msgs/CompressedImage (PNG here) on image_topic, and its
    first command is the exported step's on that frame."""
    from geometry_msgs.msg import PointStamped, Twist
    from policy_node import StreamingStudent, make_node
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import CompressedImage
    import cv2
    frame = rendered_frames(export_dir, 1)[0]
    node = make_node()(export_dir=str(export_dir), policy="rgb_single_none", image_transport="compressed",
                       image_topic="camera/front/image_raw/compressed")
    driver = Node("compressed_camera")
    image_pub = driver.create_publisher(CompressedImage, "camera/front/image_raw/compressed", qos_profile_sensor_data)
    goal_pub = driver.create_publisher(PointStamped, "goal", 10)
    received = []
    driver.create_subscription(Twist, "cmd_vel", lambda m: received.append((0.0, m.linear.x, m.linear.y, m.angular.z)), 10)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    executor.add_node(driver)
    data = cv2.imencode(".png", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))[1].tobytes()
    try:
        spin_for(executor, 0.5)  # discovery
        for k in range(15):
            msg = CompressedImage(format="rgb8; png compressed bgr8", data=data)
            msg.header.stamp.sec, msg.header.stamp.nanosec = k // 10, (k % 10) * 100_000_000
            goal = PointStamped()
            goal.header.frame_id, goal.point.x, goal.point.y = "base_link", 1.5, 0.3
            goal_pub.publish(goal)
            image_pub.publish(msg)
            spin_for(executor, 0.1)
    finally:
        executor.shutdown()
        node.destroy_node()
        driver.destroy_node()
    first = next(c for c in received if moving(c))
    student = StreamingStudent(export_dir, "rgb_single_none")
    expected = student.velocity(student.act(student.preprocess(frame), (1.5, 0.3)))
    np.testing.assert_allclose(first[1:], expected, atol=1e-6)


def driver_node(name: str, image_qos, received: list):
    """A camera and goal publisher written apart from the node (its QoS the caller's), and a reliable
    subscriber on cmd_vel appending (time, vx, vy, omega). -> (node, send(k, image))."""
    from geometry_msgs.msg import PointStamped, Twist
    from rclpy.node import Node
    from sensor_msgs.msg import Image
    driver = Node(name)
    image_pub = driver.create_publisher(Image, "camera/front/image_raw", image_qos)
    goal_pub = driver.create_publisher(PointStamped, "goal", 10)
    driver.create_subscription(Twist, "cmd_vel", lambda m: received.append((time.monotonic(), m.linear.x, m.linear.y,
                                                                            m.angular.z)), 10)

    def send(k: int, image: np.ndarray) -> None:
        msg = Image(height=image.shape[0], width=image.shape[1], encoding="rgb8", step=3 * image.shape[1],
                    data=np.ascontiguousarray(image).tobytes())
        msg.header.stamp.sec, msg.header.stamp.nanosec = k // 10, (k % 10) * 100_000_000
        goal = PointStamped()
        goal.header.frame_id, goal.point.x, goal.point.y = "base_link", 1.5, 0.3
        goal_pub.publish(goal)
        image_pub.publish(msg)
    return driver, send


def moving(command) -> bool:
    return abs(command[1]) + abs(command[2]) + abs(command[3]) > 0


def test_a_best_effort_camera_and_a_reliable_one_both_drive_the_node(export_dir, ros):
    """The node's default image QoS (sensor_data, best effort) matches a camera driver's sensor-data publisher
    and a reliable one alike; with image_qos reliable, a reliable camera drives it too."""
    from policy_node import make_node
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    reliable = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
    rng = np.random.default_rng(1)
    for case, (node_qos, camera_qos) in enumerate((("sensor_data", qos_profile_sensor_data),
                                                   ("sensor_data", reliable), ("reliable", reliable))):
        node = make_node()(export_dir=str(export_dir), policy="rgb_single_none", image_qos=node_qos)
        received = []
        driver, send = driver_node(f"camera_{case}", camera_qos, received)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.add_node(driver)
        try:
            h, w = node.student.height, node.student.width
            spin_for(executor, 0.5)  # discovery
            for k in range(15):
                send(k, rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
                spin_for(executor, 0.1)
            assert node.step_ms, f"node image_qos {node_qos}, camera {camera_qos.reliability.name}: no frame used"
            assert any(moving(c) for c in received[-5:]), (node_qos, camera_qos.reliability.name, received[-5:])
        finally:
            executor.shutdown()
            node.destroy_node()
            driver.destroy_node()


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_stops_the_robot(export_dir, ros, signum):
    """The node in its own process, driven by a camera in this one until it moves; then a real SIGINT or SIGTERM:
    the last Twist on cmd_vel is zero, sent before the node's context went down, and the process exits 0."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    meta = json.loads((export_dir / "rgb_single_none_policy.json").read_text())
    h, w = meta["image"]["height"], meta["image"]["width"]
    received = []  # a reliable camera: the signal is the only thing this test changes from the node's last release
    driver, send = driver_node(f"driver_{signum.name.lower()}", QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE),
                               received)
    executor = SingleThreadedExecutor()
    executor.add_node(driver)
    node = subprocess.Popen([sys.executable, str(ROOT / "deploy" / "policy_node.py"), "--ros-args",
                             "-p", f"export_dir:={export_dir}", "-p", "policy:=rgb_single_none"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rng = np.random.default_rng(2)
    try:
        k, deadline = 0, time.monotonic() + 90
        while not (received and moving(received[-1])):  # drive until the robot moves
            assert time.monotonic() < deadline and node.poll() is None, "the node never drove"
            send(k, rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
            spin_for(executor, 0.1)
            k += 1
        node.send_signal(signum)
        deadline = time.monotonic() + 20
        while node.poll() is None:  # the camera keeps streaming while the node stops
            assert time.monotonic() < deadline, f"the node did not exit within 20 s of {signum.name}"
            send(k, rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
            spin_for(executor, 0.1)
            k += 1
        spin_for(executor, 1.0)  # whatever is still in flight
        log = node.stdout.read()
        assert node.returncode == 0, log
        assert received[-1][1:] == (0.0, 0.0, 0.0), (received[-3:], log)
        assert f"{signum.name}: zero Twist sent on cmd_vel, acknowledged" in log, log
    finally:
        if node.poll() is None:
            node.kill()
        executor.shutdown()
        driver.destroy_node()


def test_the_node_refuses_a_bad_export_directory_image_qos_or_transport_in_one_line(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "deploy" / "policy_node.py"), "--ros-args", "-p",
                          f"export_dir:={tmp_path}", "-p", "image_qos:=fastest"], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert "image_qos 'fastest'" in out.stderr and "sensor_data, reliable" in out.stderr, out.stderr
    out = subprocess.run([sys.executable, str(ROOT / "deploy" / "policy_node.py"), "--ros-args", "-p",
                          f"export_dir:={tmp_path}", "-p", "image_transport:=theora"], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert "image_transport 'theora'" in out.stderr and "raw, compressed" in out.stderr, out.stderr
    for argv in (["--ros-args", "-p", f"export_dir:={tmp_path}"], []):
        out = subprocess.run([sys.executable, str(ROOT / "deploy" / "policy_node.py"), *argv], cwd=ROOT,
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
        assert "export" in out.stderr and "Traceback" not in out.stderr


def bag_to_dataset(*argv, cwd=ROOT):
    return subprocess.run([sys.executable, str(ROOT / "deploy" / "bag_to_dataset.py"), *map(str, argv)], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("storage,episodes", [("mcap", 2), ("sqlite3", 1)])
def test_a_recorded_bag_becomes_the_dataset_the_in_process_evaluation_drives(export_dir, tmp_path, storage, episodes):
    """sim_robot.py --record over the localhost graph (its own process, the node beside it), then bag_to_dataset.py
    on the bag: one dataset episode per driven episode, whose frames equal the in-process ONNX evaluation's frames
    of the same layouts exactly, its goals and commands to 1e-6; the export replayed frame by frame on the dataset
    gives the commands it sent (action error below 1e-10)."""
    import evaluate
    from common.dataset import EpisodeDataset
    bag, out = tmp_path / f"drive_{storage}", tmp_path / f"data_{storage}"
    run = subprocess.run([sys.executable, str(ROOT / "deploy" / "sim_robot.py"), "--export-dir", str(export_dir),
                          "--policy", "rgb_single_none", "--scene", "proc-600000", "--episodes", str(episodes),
                          "--max-steps", "25", "--record", str(bag), "--record-storage", storage],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    assert bag.is_dir() and not list(tmp_path.glob(".tmp_*"))
    checkpoint = export_dir.parent / "rgb_single_none.pt"
    out_run = bag_to_dataset(bag, out, "--export-dir", export_dir, "--policy", "rgb_single_none", "--checkpoint", checkpoint)
    assert out_run.returncode == 0, out_run.stderr
    data = EpisodeDataset(out)
    assert len(data.episodes) == episodes
    for i, episode in enumerate(data.episodes):
        reference = in_process_episode(export_dir, evaluate.episode_options(evaluate.LOOK_BLOCK, "proc-600000", i), 25)
        assert episode["info"]["length"] == reference["steps"]
        np.testing.assert_array_equal(np.asarray(episode["rgb"][:, 0]), reference["frames"])
        assert not np.asarray(episode["depth_mm"]).any() and not np.asarray(episode["rgb"][:, 1:]).any()
        np.testing.assert_allclose(episode["goal_local"], reference["goals"], atol=1e-6, rtol=0)
        np.testing.assert_allclose(episode["action"], reference["actions"], atol=1e-6, rtol=0)
    replayed = json.loads((out / "action_error.json").read_text())
    assert len(replayed["episodes"]) == episodes and replayed["action_error"] < 1e-10, replayed
    meta = json.loads((out / "meta.json").read_text())
    assert "depth_mm.npy" in meta["absent"] and meta["source"]["topics"]["cmd"] == "cmd_vel_stamped"
    # The torch checkpoint the export came from, by the offline path (its windows over the dataset): against a
    # streaming torch replay in this process, episode by episode; and near zero, the commands being the export's.
    from common.student import WindowPolicy, load_student
    from common.dataset import camera_from_meta
    policy = WindowPolicy(load_student(checkpoint)[0], camera_from_meta(meta)["max_depth"])
    torch_replay = replayed["torch_checkpoint"]
    assert [e["frames"] for e in torch_replay["episodes"]] == [e["info"]["length"] for e in data.episodes]
    for episode, entry in zip(data.episodes, torch_replay["episodes"]):
        policy.reset()
        actions = np.array([policy.act(np.asarray(episode["rgb"][t]), np.zeros((4,) + episode["rgb"].shape[2:4]),
                                       episode["goal_local"][t]) for t in range(episode["info"]["length"])])
        reference = float(np.mean((actions - np.asarray(episode["action"])) ** 2))
        assert abs(entry["action_error"] - reference) <= 1e-9 + 1e-4 * reference, (entry, reference)
    assert torch_replay["action_error"] < 1e-8, torch_replay


def test_a_student_fine_tunes_on_a_bag_from_its_checkpoint(export_dir, tmp_path):
    """train_student.py --init on a bag's dataset (a driven sim_robot.py bag for data/train, another for data/test):
    with no optimizer step the student is its --init checkpoint, bit for bit; with steps the weights move, the checkpoint
    records where they started, and its test AE (train_student.py's) equals bag_to_dataset.py --checkpoint's action
    error of it on the test bag. The teacher's loss, DAgger and the simulated validation are refused."""
    import torch
    run, checkpoint = tmp_path / "robot", export_dir.parent / "rgb_single_none.pt"
    for split, scene in (("train", "proc-600000"), ("test", "proc-600001")):
        bag = tmp_path / f"bag_{split}"
        drive = subprocess.run([sys.executable, str(ROOT / "deploy" / "sim_robot.py"), "--export-dir", str(export_dir),
                                "--policy", "rgb_single_none", "--scene", scene, "--episodes", "2", "--max-steps", "20",
                                "--record", str(bag)], cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert drive.returncode == 0, drive.stdout + drive.stderr
        made = bag_to_dataset(bag, run / "data" / split, "--export-dir", export_dir, "--policy", "rgb_single_none")
        assert made.returncode == 0, made.stderr
    tune = [sys.executable, "train_student.py", "--preset", "smoke", "--run-dir", str(run), "--kd", "none",
            "--dagger-rounds", "0", "--init", str(checkpoint)]
    same = subprocess.run([*tune, "--epochs", "0", "--name", "untouched"], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert same.returncode == 0, same.stderr
    start = torch.load(checkpoint, weights_only=True)["model"]
    untouched = torch.load(run / "untouched.pt", weights_only=True)
    assert all(torch.equal(untouched["model"][k], v) for k, v in start.items())
    moved = subprocess.run([*tune, "--name", "tuned"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert moved.returncode == 0, moved.stderr
    tuned = torch.load(run / "tuned.pt", weights_only=True)
    assert tuned["args"]["init"] == str(checkpoint) and tuned["progress"]["step"] > 0
    assert any(not torch.equal(tuned["model"][k], v) for k, v in start.items())
    ae_test = json.loads((run / "tuned_metrics.json").read_text())["ae_test"]
    check = bag_to_dataset(tmp_path / "bag_test", tmp_path / "check", "--export-dir", export_dir, "--policy",
                           "rgb_single_none", "--checkpoint", run / "tuned.pt")
    assert check.returncode == 0, check.stderr
    offline = json.loads((tmp_path / "check" / "action_error.json").read_text())["torch_checkpoint"]["action_error"]
    assert ae_test > 1e-9 and ae_test == pytest.approx(offline, rel=1e-4), (ae_test, offline)  # NHWC there, NCHW here
    for extra in (["--kd", "infonce"], ["--dagger-rounds", "1"], ["--validation-episodes", "2"]):
        refused = subprocess.run([*tune, *extra, "--name", "refused"], cwd=ROOT, capture_output=True, text=True,
                                 timeout=300)
        lines = refused.stderr.strip().splitlines()
        assert refused.returncode == 2 and len(lines) == 1 and "a bag's dataset" in lines[0], (extra, refused.stderr)
    assert not (run / "refused.pt").exists()


def test_a_bag_it_cannot_use_is_one_line_and_writes_nothing(export_dir, tmp_path):
    """A missing topic, a topic of another type, a truncated file, commands whose stamps match no image (--match
    stamp) and commands received later than --command-within-s after every image: one line naming the topic or the
    file, exit 2, no dataset written. A bag or an output that exists: refused."""
    import torch
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    from geometry_msgs.msg import PointStamped, TwistStamped
    from sensor_msgs.msg import Image
    bag = tmp_path / "offset"
    writer = Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    store = get_typestore(Stores.LATEST)
    topics = {"camera/front/image_raw": "sensor_msgs/msg/Image", "goal": "geometry_msgs/msg/PointStamped",
              "cmd_vel_stamped": "geometry_msgs/msg/TwistStamped"}
    conn = {t: writer.add_connection(t, m, typestore=store) for t, m in topics.items()}
    for k in range(5):  # the commands are stamped 50 ms after each image: no image has its command
        msgs = {"camera/front/image_raw": Image(height=2, width=2, encoding="rgb8", step=6, data=bytes(12)),
                "goal": PointStamped(), "cmd_vel_stamped": TwistStamped()}
        for topic, msg in msgs.items():
            ns = k * 100_000_000 + (50_000_000 if topic == "cmd_vel_stamped" else 0)
            msg.header.stamp.sec, msg.header.stamp.nanosec = ns // 1_000_000_000, ns % 1_000_000_000
            writer.write(conn[topic], ns, serialize_message(msg))
    writer.close()
    truncated, other = tmp_path / "truncated", tmp_path / "teacher_like.pt"
    torch.save({"model_args": {"goal_history": 5}, "model": {}, "dataset": {}}, other)
    truncated.mkdir()
    for f in bag.iterdir():
        data = f.read_bytes()
        (truncated / f.name).write_bytes(data[:len(data) // 2] if f.suffix == ".mcap" else data)
    cases = [((bag, "--image-topic", "front"), "no topic 'front' (--image-topic)"),
             ((bag, "--goal-topic", "camera/front/image_raw"), "is sensor_msgs/msg/Image; --goal-topic needs"),
             ((truncated,), "could not be read"),
             ((bag, "--match", "stamp"), "no command on 'cmd_vel_stamped' carries the stamp of an image taken"),
             ((bag, "--command-within-s", "0.01"), "no command on 'cmd_vel_stamped' was received within 0.01 s"),
             ((bag, "--command-within-s", "0"), "--command-within-s 0.0: must be > 0"),
             ((bag, "--match", "nearest"), "invalid choice: 'nearest'"),
             ((tmp_path / "nothing",), "does not exist"),
             ((bag, "--checkpoint", tmp_path / "none.pt"), "none.pt does not exist"),
             ((bag, "--checkpoint", other), "not a student checkpoint")]
    for args, needle in cases:
        out = tmp_path / "out"
        result = bag_to_dataset(args[0], out, "--export-dir", export_dir, "--policy", "rgb_single_none", *args[1:])
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 2 and len(lines) == 1 and needle in lines[0], (needle, result.stderr)
        assert not out.exists() and not list(tmp_path.glob(".tmp_*"))
    (tmp_path / "taken").mkdir()
    result = bag_to_dataset(bag, tmp_path / "taken", "--export-dir", export_dir, "--policy", "rgb_single_none")
    assert result.returncode == 2 and "exists" in result.stderr and not any((tmp_path / "taken").iterdir())
