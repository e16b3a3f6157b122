"""The exported student on a robot, over ROS 2: camera and goal in, velocity commands out.

    python deploy/policy_node.py --ros-args -p export_dir:=runs/cpu/export              # ours, FP32
    python deploy/policy_node.py --ros-args -p export_dir:=runs/cpu/export -p precision:=fp16 \
        -p image_topic:=/camera/color/image_raw -p goal_topic:=/target_in_base_link

Runs `export_onnx.py`'s streaming step (`<policy>_step[_fp16].onnx`, described by `<policy>_policy.json`)
through ONNX Runtime with numpy and OpenCV only: no torch, no code of this project at run time.

Topics (ROS parameters, defaults in brackets):
  image_topic ['camera/front/image_raw']  sensor_msgs/Image in rgb8, bgr8, rgba8, bgra8, yuv422 (UYVY) or
                                          yuv422_yuy2 (YUYV), or with image_transport:=compressed
                                          sensor_msgs/CompressedImage, JPEG or PNG (image_transport's
                                          "compressed" topic, e.g. .../image_raw/compressed); any size (resized,
                                          INTER_AREA, to the size the policy was trained on; any other encoding:
                                          a zero Twist and one log line naming it): the front camera, subscribed
                                          with image_qos ['sensor_data']: best effort, keep last 5, which
                                          receives from best-effort and reliable publishers alike (most camera
                                          drivers publish best effort); 'reliable' where a user needs it
  goal_topic  ['goal']                    geometry_msgs/PointStamped in the robot frame (header.frame_id =
                                          robot_frame ['base_link']; x forward, y left, metres)
  cmd_topic   ['cmd_vel']                 geometry_msgs/Twist: linear.x, linear.y (m/s), angular.z (rad/s)
  cmd_topic + '_stamped'                  geometry_msgs/TwistStamped, the same command stamped with the image
                                          it was computed from (what a lock-step simulator waits for)
Parameters: export_dir (required), policy ['rgb_single_infonce'], precision ['fp32'], rate_hz [the
policy's control rate, 10], stale_s [0.5], goal_jump_m [1.0], threads [1], image_qos ['sensor_data'],
image_transport ['raw'; or 'compressed'].
The goal and command topics are reliable (keep last 10).

Full-size frames: Fast DDS's default shared-memory segment (512 KB) is smaller than a 640x480 frame, and a
best-effort frame that does not fit is lost whole, never resent. The node loads deploy/fastdds_large_images.xml
(a larger segment) unless FASTDDS_DEFAULT_PROFILES_FILE is set or a DEFAULT_FASTDDS_PROFILES.xml lies in the
working directory; the camera driver's process needs the same profile, for it is the sender's segment that
holds a frame (docs/deploy.md). The node counts the frames it gets against the rate their stamps show and
the samples the middleware reports lost in transport (the loss, where the middleware keeps a count: Fast DDS
does; the stamps cannot tell a lost frame from one the camera never sent), says once, in one line, when frames
are being lost and what to do, and at exit logs how many frames came and how many were lost.

Each tick (rate_hz): if the newest image is newer than the last one used, run the step on it and the
newest goal, and publish; otherwise publish the last command again (the window only advances on a new
frame, as in training, one step per frame). Safety: no image or no goal for longer than stale_s, an
image it cannot read, or a goal that is not finite or not in robot_frame: publish a zero Twist, log
once per stall, never crash. The window (a --memory episode student's LSTM state) restarts, as at an
episode's start, when the stream resumes after a stall, and when the goal jumps by more than goal_jump_m
between two goal messages (a new goal, not the motion of the one being tracked). SIGINT or SIGTERM
(Ctrl-C, a launch system, a process manager): the node stops spinning, publishes a zero Twist on cmd_topic
(and cmd_topic_stamped) while the ROS context is still valid, waits up to STOP_ACK_S (4 s; Fast DDS asks
for acknowledgements every 3 s) for reliable subscribers to acknowledge it, so that a lost packet is still
repaired, then exits 0: a base controller that holds its last command is left holding a stop.
"""
from __future__ import annotations

import json
import os
import signal
import sys
import time
from collections import deque
from pathlib import Path

import cv2
import numpy as np


class StreamingStudent:
    """The exported streaming step with its window, in numpy: reset(); act(frame, goal) -> action (3,)
    in [-1, 1]. frame: preprocess()'s (1, 3, H, W); goal (2,) metres in the robot frame. The same
    arithmetic as common.student.StreamingWindow and common.onnx_policy.OnnxStudentPolicy. A student
    exported with --memory episode carries its LSTM state instead of a window; reset() zeroes it, on the
    same rules as the window's restart."""

    def __init__(self, export_dir, policy: str = "rgb_single_infonce", precision: str = "fp32", threads: int = 1):
        import onnxruntime as ort
        export_dir = Path(export_dir)
        meta_path = export_dir / f"{policy}_policy.json"
        if not meta_path.is_file():
            raise ValueError(f"{meta_path} does not exist: export the policy first (python export_onnx.py --run-dir "
                             f"{export_dir.parent} --policies {policy})")
        self.meta = json.loads(meta_path.read_text())
        if (self.meta["modality"], self.meta["view"]) != ("rgb", "single"):
            raise ValueError(f"{meta_path}: a {self.meta['modality']} {self.meta['view']}-view policy; this node runs "
                             f"the RGB front-camera student (modality rgb, view single)")
        if precision not in ("fp32", "fp16"):
            raise ValueError(f"precision {precision!r}: expected fp32 or fp16")
        step = export_dir / self.meta["files"]["step" if precision == "fp32" else "step_fp16"]
        if not step.is_file():
            raise ValueError(f"{step} does not exist (export_onnx.py writes it beside {meta_path.name})")
        options = ort.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
        self.session = ort.InferenceSession(str(step), options, providers=["CPUExecutionProvider"])
        image = self.meta["image"]
        self.width, self.height, self.window = image["width"], image["height"], self.meta["window"]
        self.mean = np.asarray(image["mean"], np.float32)
        self.std = np.asarray(image["std"], np.float32)
        self.embedding_dim = self.meta["embedding_dim"]
        self.reset()

    def reset(self) -> None:
        self.embeddings, self.goals = [], []
        self.state = None  # a --memory episode student's LSTM (h, c): zeros at the next step, as at an episode's start

    def preprocess(self, rgb: np.ndarray) -> np.ndarray:
        """(h, w, 3) uint8 RGB, any size -> (1, 3, H, W) float32, resized and normalized as in training."""
        if rgb.shape[:2] != (self.height, self.width):
            rgb = cv2.resize(rgb, (self.width, self.height), interpolation=cv2.INTER_AREA)
        x = (rgb.astype(np.float32) / np.float32(255.0) - self.mean) / self.std  # (H, W, 3)
        return np.ascontiguousarray(x.transpose(2, 0, 1)[None])

    def _step(self, frame, cached, goals):
        cached = np.stack(cached, 1) if cached else np.zeros((1, 0, self.embedding_dim), np.float32)
        action, _, embedding = self.session.run(["action", "z", "embedding"],
                                                {"frame": frame, "cached_embeddings": cached, "goals": goals})
        return action, embedding

    def act(self, frame: np.ndarray, goal_local) -> np.ndarray:
        goal = (np.asarray(goal_local, np.float32) / np.float32(self.meta["goal"]["scale_m"]))[None]  # (1, 2)
        if self.meta.get("memory", "window") == "episode":  # the state carried from step to step instead of a window
            if self.state is None:
                self.state = (np.zeros((1, 1, self.meta["state_dim"]), np.float32),) * 2
            action, _, h, c = self.session.run(["action", "z", "h_next", "c_next"], {
                "frame": frame, "goal": goal, "h": self.state[0], "c": self.state[1]})
            self.state = (h, c)
            return action[0].astype(np.float32)
        if not self.goals:  # the window's first step pads it with the frame's own embedding and goal
            padding = [np.zeros((1, self.embedding_dim), np.float32)] * (self.window - 1)
            first = self._step(frame, padding, np.zeros((1, self.window, 2), np.float32))[1]
            self.embeddings, self.goals = [first] * (self.window - 1), [goal] * self.window
        self.goals = self.goals[1:] + [goal]
        action, embedding = self._step(frame, self.embeddings, np.stack(self.goals, 1))
        self.embeddings = (self.embeddings + [embedding])[1:] if self.window > 1 else []
        return action[0].astype(np.float32)

    def velocity(self, action: np.ndarray) -> tuple[float, float, float]:
        """[-1, 1]^3 -> (vx m/s, vy m/s, omega rad/s), the scale the policy was trained with."""
        a = self.meta["action"]
        return (float(action[0]) * a["linear_m_s"], float(action[1]) * a["linear_m_s"],
                float(action[2]) * a["angular_rad_s"])


# sensor_msgs/Image encodings this node reads -> (bytes per pixel, OpenCV's conversion to RGB; None: already RGB).
# ROS's "yuv422" is UYVY byte order, "yuv422_yuy2" YUYV (sensor_msgs/image_encodings.h; cv_bridge converts them so).
IMAGE_ENCODINGS = {"rgb8": (3, None), "bgr8": (3, cv2.COLOR_BGR2RGB), "rgba8": (4, cv2.COLOR_RGBA2RGB),
                   "bgra8": (4, cv2.COLOR_BGRA2RGB), "yuv422": (2, cv2.COLOR_YUV2RGB_UYVY),
                   "yuv422_yuy2": (2, cv2.COLOR_YUV2RGB_YUY2)}
COMPRESSED_FORMATS = ("jpeg", "png")  # sensor_msgs/CompressedImage formats (image_transport's "compressed")


def image_to_rgb(msg) -> np.ndarray:
    """sensor_msgs/Image in one of IMAGE_ENCODINGS (any row padding) -> (h, w, 3) uint8 RGB; ValueError
    naming the encoding otherwise."""
    if msg.encoding not in IMAGE_ENCODINGS:
        raise ValueError(f"image encoding {msg.encoding!r}: this node reads {', '.join(IMAGE_ENCODINGS)}")
    channels, conversion = IMAGE_ENCODINGS[msg.encoding]
    if (msg.height == 0 or msg.width == 0 or msg.step < channels * msg.width or len(msg.data) < msg.step * msg.height
            or (channels == 2 and msg.width % 2)):  # YUV 4:2:2 shares each chroma sample between two pixels
        raise ValueError(f"{msg.encoding} image {msg.width}x{msg.height} with step {msg.step} and {len(msg.data)} "
                         f"bytes is inconsistent")
    rows = np.frombuffer(bytes(msg.data), np.uint8)[:msg.step * msg.height].reshape(msg.height, msg.step)
    image = rows[:, :channels * msg.width].reshape(msg.height, msg.width, channels)
    return image.copy() if conversion is None else cv2.cvtColor(image, conversion)


def compressed_to_rgb(msg) -> np.ndarray:
    """sensor_msgs/CompressedImage, JPEG or PNG (its format field, as image_transport's compressed plugin writes
    it: "jpeg", "rgb8; jpeg compressed bgr8", ...) -> (h, w, 3) uint8 RGB; ValueError naming the format otherwise."""
    fmt = msg.format.lower()
    if not any(name in fmt for name in COMPRESSED_FORMATS) or "compresseddepth" in fmt:
        raise ValueError(f"compressed image format {msg.format!r}: this node reads {' or '.join(COMPRESSED_FORMATS)}")
    # OpenCV decodes either into BGR; the plugin compresses colour images as bgr8 whatever the source encoding
    bgr = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"compressed image ({msg.format!r}, {len(msg.data)} bytes) could not be decoded")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def nanoseconds(stamp) -> int:
    """A ROS time (builtin_interfaces/Time: a header's stamp) in ns."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


TRANSPORT_PROFILE = Path(__file__).resolve().parent / "fastdds_large_images.xml"
PROFILE_VARIABLE = "FASTDDS_DEFAULT_PROFILES_FILE"  # read once, when a process makes its first participant
PROFILE_IN_CWD = "DEFAULT_FASTDDS_PROFILES.xml"  # what Fast DDS loads from the working directory otherwise


def use_large_image_transport(environ=os.environ) -> str:
    """Before rclpy.init(): point Fast DDS at deploy/fastdds_large_images.xml (a shared-memory segment that holds
    full-size frames) unless the user chose a profile (PROFILE_VARIABLE set, or PROFILE_IN_CWD in the working
    directory) or another middleware (RMW_IMPLEMENTATION). -> the line the start log says it with."""
    rmw = environ.get("RMW_IMPLEMENTATION") or "rmw_fastrtps_cpp"
    if not rmw.startswith("rmw_fastrtps"):
        return f"RMW_IMPLEMENTATION {rmw}: the Fast DDS profile does not apply (docs/deploy.md: other middlewares)"
    if environ.get(PROFILE_VARIABLE):
        return f"Fast DDS profile {environ[PROFILE_VARIABLE]} ({PROFILE_VARIABLE}, the user's)"
    if Path(PROFILE_IN_CWD).is_file():
        return f"Fast DDS profile {Path(PROFILE_IN_CWD).resolve()} (the working directory's)"
    environ[PROFILE_VARIABLE] = str(TRANSPORT_PROFILE)
    return f"Fast DDS profile {TRANSPORT_PROFILE} (full-size frames; the camera driver needs it too: docs/deploy.md)"


class FrameCount:
    """The camera's frames as the node gets them, against the rate their stamps show, and the samples the
    middleware reports lost in transport (a best-effort sample lost is never resent).

    The stamps' period is the median gap between consecutive frames (of the last RECENT); a gap of k periods
    (rounded) is k - 1 frames missing, unless it is longer than stale_s (a stall, which the node reports as
    one). The stamps cannot tell a frame lost in transport from one the camera never sent (a driver behind its
    nominal rate, a frame it dropped itself) and undercount where half the frames or more are lost; the
    middleware's count (Fast DDS keeps one) is exact and counts even where no frame arrives. So the loss is the
    middleware's count where it keeps one (middleware_counts), the stamps' where it does not; the stamps' count is
    reported at exit either way. check() says once, when a window of WINDOW_S has seen at least MIN_FRAMES frames
    sent and lost at least LOSS_FRAMES of them and LOSS_FRACTION."""
    RECENT, WINDOW_S, MIN_FRAMES, LOSS_FRAMES, LOSS_FRACTION = 256, 10.0, 20, 3, 0.05

    def __init__(self, stale_s: float, middleware_counts: bool = True):
        self.stale_ns, self.middleware_counts = stale_s * 1e9, middleware_counts
        self.gaps = deque(maxlen=self.RECENT)  # ns between consecutive stamps
        self.last_ns, self.warned, self.window_start = None, False, None
        self.total = {"received": 0, "missing_by_stamps": 0, "lost_in_transport": 0}
        self.window = dict(self.total)

    def _count(self, key: str, n: int) -> None:
        self.total[key] += n
        self.window[key] += n

    def period_ns(self) -> float | None:
        return float(np.median(self.gaps)) if len(self.gaps) >= 3 else None

    def frame(self, stamp_ns: int) -> None:
        self._count("received", 1)
        if self.last_ns is not None and 0 < stamp_ns - self.last_ns <= self.stale_ns:
            self.gaps.append(stamp_ns - self.last_ns)
            period = self.period_ns()
            if period is not None:
                self._count("missing_by_stamps", max(0, round(self.gaps[-1] / period) - 1))
        self.last_ns = stamp_ns

    def lost(self, count: int) -> None:
        """The middleware's lost samples (rclpy's message_lost event: total_count_change)."""
        self._count("lost_in_transport", count)

    def check(self, now: float) -> str | None:
        """Each tick: the warning's numbers, once per node, where this window is losing frames; else None."""
        if self.window_start is None:
            self.window_start = now
        elif now - self.window_start > self.WINDOW_S:
            self.window_start, self.window = now, dict.fromkeys(self.total, 0)
            return None
        lost = self.window["lost_in_transport" if self.middleware_counts else "missing_by_stamps"]
        sent = lost + self.window["received"]
        if self.warned or sent < self.MIN_FRAMES or lost < max(self.LOSS_FRAMES, self.LOSS_FRACTION * sent):
            return None
        self.warned = True
        if self.middleware_counts:
            return f"{lost} of the last {sent} frames lost in transport (the middleware's count)"
        period = self.period_ns()
        return (f"{lost} of the last {sent} frames missing by their stamps" +
                (f" (a {1e9 / period:.0f} Hz camera" if period else " (") + "; this middleware counts no lost samples)")


IMAGE_QOS = ("sensor_data", "reliable")  # the image_qos parameter's values
IMAGE_TRANSPORTS = ("raw", "compressed")  # the image_transport parameter's values
STOP_ACK_S = 4.0  # how long the last zero Twist waits for its acknowledgements (Fast DDS's heartbeat period: 3 s)
IMAGE_DEPTH = 5  # frames the image subscription keeps until the node takes them (the sensor-data profile's depth)


def image_qos_profile(name: str, depth: int = IMAGE_DEPTH):
    """image_qos -> the image subscription's QoSProfile: 'sensor_data' (best effort, volatile, keep last `depth`) or
    'reliable' (keep last `depth`); ValueError for any other name. The node takes every frame and acts on the newest
    at each tick; with keep last 1, a frame was overwritten by the next one whenever the node's process waited for
    a core for one camera period (30 ms at 30 Hz; measured: 2-7% of 30 Hz frames with both cores busy,
    docs/benchmarks.md), which its loss count could not tell from a frame lost in transport."""
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    if name not in IMAGE_QOS:
        raise ValueError(f"parameter image_qos {name!r}: expected one of {', '.join(IMAGE_QOS)}")
    if name == "reliable":
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=qos_profile_sensor_data.reliability,
                      durability=qos_profile_sensor_data.durability)


def make_node():
    """The PolicyNode class (built here so that importing this file needs no ROS)."""
    from geometry_msgs.msg import PointStamped, Twist, TwistStamped
    from rclpy.duration import Duration
    from rclpy.event_handler import SubscriptionEventCallbacks, UnsupportedEventTypeError
    from rclpy.node import Node
    from sensor_msgs.msg import CompressedImage, Image

    class PolicyNode(Node):
        def __init__(self, **overrides):
            super().__init__("omni_distill_policy")
            p = {name: self.declare_parameter(name, overrides.get(name, default)).value for name, default in (
                ("export_dir", ""), ("policy", "rgb_single_infonce"), ("precision", "fp32"),
                ("image_topic", "camera/front/image_raw"), ("goal_topic", "goal"), ("cmd_topic", "cmd_vel"),
                ("robot_frame", "base_link"), ("rate_hz", 0.0), ("stale_s", 0.5), ("goal_jump_m", 1.0), ("threads", 1),
                ("image_qos", "sensor_data"), ("image_transport", "raw"))}
            if not p["export_dir"]:
                raise ValueError("parameter export_dir is required: the export directory of export_onnx.py "
                                 "(-p export_dir:=runs/cpu/export)")
            image_qos = image_qos_profile(p["image_qos"])
            if p["image_transport"] not in IMAGE_TRANSPORTS:
                raise ValueError(f"parameter image_transport {p['image_transport']!r}: expected one of "
                                 f"{', '.join(IMAGE_TRANSPORTS)}")
            compressed = p["image_transport"] == "compressed"
            self.student = StreamingStudent(p["export_dir"], p["policy"], p["precision"], int(p["threads"]))
            self.params = p
            rate = p["rate_hz"] or self.student.meta["control_hz"]
            self.cmd = self.create_publisher(Twist, p["cmd_topic"], 10)
            self.cmd_stamped = self.create_publisher(TwistStamped, p["cmd_topic"] + "_stamped", 10)
            self.decode = compressed_to_rgb if compressed else image_to_rgb
            self.frames = FrameCount(p["stale_s"])
            image_type = CompressedImage if compressed else Image
            try:  # the middleware's count of samples lost in transport, where it keeps one (Fast DDS does)
                self.create_subscription(image_type, p["image_topic"], self.on_image, image_qos, event_callbacks=
                                         SubscriptionEventCallbacks(message_lost=self.on_lost))
            except UnsupportedEventTypeError:
                self.frames.middleware_counts = False
                self.create_subscription(image_type, p["image_topic"], self.on_image, image_qos)
            self.create_subscription(PointStamped, p["goal_topic"], self.on_goal, 10)
            self.image, self.image_time, self.image_stamp = None, None, None
            self.goal, self.goal_time = None, None
            self.used_stamp, self.last_velocity, self.stalled = None, (0.0, 0.0, 0.0), True
            self.step_ms = []  # image-to-Twist time of each step (the benchmark reads it)
            self.timer = self.create_timer(1.0 / rate, self.tick)
            self.get_logger().info(
                f"policy {p['policy']} ({p['precision']}) from {p['export_dir']}: {p['image_topic']} "
                f"({'CompressedImage' if compressed else 'Image'}, QoS "
                f"{p['image_qos']}: {image_qos.reliability.name.lower()}, keep last {image_qos.depth}) + "
                f"{p['goal_topic']} (reliable) -> {p['cmd_topic']} (reliable) at {rate:g} Hz")

        def warn_once(self, reason: str) -> None:
            if not self.stalled:
                self.get_logger().warning(f"stopping: {reason}")
            self.stalled = True
            self.student.reset()  # the window restarts when the stream resumes

        def on_lost(self, info) -> None:
            self.frames.lost(info.total_count_change)

        def on_image(self, msg) -> None:
            self.frames.frame(nanoseconds(msg.header.stamp))
            try:
                self.image = self.decode(msg)
            except ValueError as exc:
                self.image = None
                self.warn_once(str(exc))
                self.publish((0.0, 0.0, 0.0), msg.header.stamp)
                return
            self.image_time, self.image_stamp = time.monotonic(), msg.header.stamp
            self.image_received = time.perf_counter()

        def on_goal(self, msg) -> None:
            goal = np.array([msg.point.x, msg.point.y], np.float64)
            if not np.isfinite(goal).all() or (msg.header.frame_id and msg.header.frame_id != self.params["robot_frame"]):
                self.goal = None
                self.warn_once(f"goal {goal.tolist()} in frame {msg.header.frame_id!r}: need finite x, y in "
                               f"{self.params['robot_frame']!r}")
                return
            if self.goal is not None and np.hypot(*(goal - self.goal)) > self.params["goal_jump_m"]:
                self.student.reset()  # a new goal: a new window
            self.goal, self.goal_time = goal, time.monotonic()

        def publish(self, velocity, stamp) -> None:
            twist = Twist()
            twist.linear.x, twist.linear.y, twist.angular.z = velocity
            self.cmd.publish(twist)
            stamped = TwistStamped()
            stamped.header.stamp, stamped.header.frame_id = stamp, self.params["robot_frame"]
            stamped.twist = twist
            self.cmd_stamped.publish(stamped)

        def tick(self) -> None:
            now, stale = time.monotonic(), self.params["stale_s"]
            losing = self.frames.check(now)
            if losing:
                self.get_logger().warning(
                    f"camera frames are being lost on {self.params['image_topic']}: {losing}; a best-effort frame "
                    f"too large for the sender's buffers (Fast DDS: its shared-memory segment) is dropped whole: give "
                    f"the camera driver's process the transport profile ({PROFILE_VARIABLE}={TRANSPORT_PROFILE} in "
                    f"its environment) or subscribe with -p image_transport:=compressed (docs/deploy.md: Full-size "
                    f"camera frames)")
            if self.image is None or self.goal is None or now - self.image_time > stale or now - self.goal_time > stale:
                self.warn_once("no image" if self.image is None or now - self.image_time > stale else "no goal")
                self.last_velocity = (0.0, 0.0, 0.0)
                self.publish(self.last_velocity, self.get_clock().now().to_msg())
                return
            if self.stalled:
                self.get_logger().info("image and goal: driving")
                self.stalled = False
            stamp = self.image_stamp
            if self.used_stamp is None or (stamp.sec, stamp.nanosec) != (self.used_stamp.sec, self.used_stamp.nanosec):
                action = self.student.act(self.student.preprocess(self.image), self.goal)
                self.last_velocity, self.used_stamp = self.student.velocity(action), stamp
                self.step_ms.append(1000 * (time.perf_counter() - self.image_received))
            self.publish(self.last_velocity, self.used_stamp)

        def stop(self, timeout_s: float = STOP_ACK_S) -> bool:
            """A zero Twist (and its stamped twin), then wait up to timeout_s for every reliable subscriber to
            acknowledge both. -> whether they did. Needs a valid context: call it before rclpy's shutdown."""
            self.last_velocity = (0.0, 0.0, 0.0)
            self.publish(self.last_velocity, self.get_clock().now().to_msg())
            timeout = Duration(nanoseconds=int(timeout_s * 1e9))
            return all([self.cmd.wait_for_all_acked(timeout), self.cmd_stamped.wait_for_all_acked(timeout)])

    return PolicyNode


def import_rclpy():
    """rclpy, or the project's one-line error (exit 2) where ROS 2 is not installed."""
    try:
        import rclpy
    except ModuleNotFoundError as exc:
        print(f"error: {exc.name or 'rclpy'} is not installed: the ROS 2 entry points of deploy/ need it; install "
              f"it with make ros (deploy/requirements-ros.txt) or source your ROS 2 setup", file=sys.stderr)
        raise SystemExit(2)
    return rclpy


def main(argv=None) -> int:
    if any(a in ("-h", "--help") for a in (argv or [])[1:]):
        print(__doc__)
        return 0
    rclpy = import_rclpy()
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    transport = use_large_image_transport()  # before the first participant: Fast DDS reads it then
    # rclpy's own handlers would shut the context down on SIGINT before this code could publish the last zero
    # Twist; with them off, a signal only asks the spin loop below to end, and the context stays valid.
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    signals = []
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda number, frame: signals.append(signal.Signals(number).name))
    try:
        node = make_node()()
    except (ValueError, KeyError, OSError) as exc:  # a bad parameter or export directory: one line, exit 2
        print("error: " + " ".join(str(exc).split()), file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    node.get_logger().info(f"transport: {transport}")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        while not signals and rclpy.ok():  # a signal handler runs between two spins (at most 0.1 s apart)
            executor.spin_once(timeout_sec=0.1)
    finally:
        if rclpy.ok():
            acked = node.stop()
            node.get_logger().info(f"{signals[0] if signals else 'shutdown'}: zero Twist sent on "
                                   f"{node.params['cmd_topic']}" + (", acknowledged" if acked else f" (not acknowledged within {STOP_ACK_S:g} s)"))
            frames = node.frames.total
            node.get_logger().info(f"camera: {frames['received']} frames received, " + (
                f"{frames['lost_in_transport']} lost in transport (the middleware's count), " if
                node.frames.middleware_counts else "") + f"{frames['missing_by_stamps']} missing by their stamps")
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
