"""Which shared-memory segment delivers full-size camera frames over best effort: the transport profile's size.

    python benchmarks/bench_ros_transport.py                                  # the sweep behind deploy/'s profile
    python benchmarks/bench_ros_transport.py --segments-mb 4 8 --runs 1 --busy 0

A camera process (tests/ros_camera.py: sensor-data QoS, best effort, keep last 5, as camera drivers publish)
streams --frames frames at --rate Hz to a bare subscription with the node's image QoS (best effort, keep last
5; --depth to change it) in another process, both on this host, both given deploy/fastdds_large_images.xml
with its shared-memory segment set to each size of --segments-mb, as docs/deploy.md tells a robot; the
baseline is the same pair with Fast DDS's defaults (a 512 KB segment), in the same run. Each case runs --runs
times idle and --runs times with --busy processes spinning beside it (a robot's computer is not idle). Prints
one JSON line: per case the fraction of the frames sent that arrived and the samples the middleware counted
lost in transport (a frame can also be overwritten in the subscriber's history by newer ones while its
process waits for a core: not a transport loss; --depth 1 shows it), the smallest segment that delivered
every frame of every size in every run, and the smallest that lost none in transport.
Needs deploy/requirements-ros.txt (make ros).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "deploy"))
from common.cli import OneLineParser, positive  # noqa: E402
from policy_node import IMAGE_DEPTH, image_qos_profile  # noqa: E402

PROFILE = ROOT / "deploy" / "fastdds_large_images.xml"
CAMERA = ROOT / "tests" / "ros_camera.py"


def listen(depth: int) -> None:
    """The subscriber's side (run as its own process, until SIGTERM): the node's image QoS (keep last `depth`),
    counting the frames and the middleware's lost samples."""
    import rclpy
    from rclpy.event_handler import SubscriptionEventCallbacks
    from sensor_msgs.msg import Image
    rclpy.init()
    node = rclpy.create_node("bench_listener")
    stamps, lost = [], [0]
    qos = image_qos_profile("sensor_data", depth)
    events = SubscriptionEventCallbacks(message_lost=lambda info: lost.__setitem__(0, info.total_count))
    node.create_subscription(Image, "camera/front/image_raw",
                             lambda m: stamps.append(m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec),
                             qos, event_callbacks=events)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    while not stop:
        rclpy.spin_once(node, timeout_sec=0.05)
    print(json.dumps({"received": stamps, "lost_by_middleware": lost[0]}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()


def profile_with_segment(segment_bytes: int, folder: Path) -> Path:
    """deploy/'s profile with its shared-memory segment set to segment_bytes, written into folder."""
    text, count = re.subn(r"<segment_size>\d+</segment_size>", f"<segment_size>{segment_bytes}</segment_size>",
                          PROFILE.read_text())
    assert count == 1, f"{PROFILE}: expected one <segment_size>"
    path = folder / f"segment_{segment_bytes}.xml"
    path.write_text(text)
    return path


def one_run(profile: Path | None, width: int, height: int, rate: float, frames: int, busy: int, depth: int) -> dict:
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    env.pop("FASTDDS_DEFAULT_PROFILES_FILE", None)
    if profile is not None:
        env["FASTDDS_DEFAULT_PROFILES_FILE"] = str(profile)
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(busy)]
    try:
        listener = subprocess.Popen([sys.executable, __file__, "--listen", "--depth", str(depth)], env=env,
                                    stdout=subprocess.PIPE, text=True)
        camera = subprocess.run([sys.executable, str(CAMERA), "--width", str(width), "--height", str(height),
                                 "--rate", str(rate), "--frames", str(frames)], env=env, capture_output=True,
                                text=True, timeout=120)
        listener.terminate()  # the camera lingered a second after its last frame
        out, _ = listener.communicate(timeout=60)
    finally:
        for s in spinners:
            s.kill()
    if camera.returncode != 0:
        raise SystemExit(f"error: the camera process failed: {camera.stderr.strip()[-500:]}")
    sent, got = json.loads(camera.stdout.strip().splitlines()[-1])["sent"], json.loads(out.strip().splitlines()[-1])
    return {"delivered": len(set(sent) & set(got["received"])) / len(sent), "lost_by_middleware": got["lost_by_middleware"]}


def main() -> None:
    parser = OneLineParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--segments-mb", type=positive(float), nargs="+", default=[2, 3, 4, 8, 16],
                        help="the shared-memory segment sizes to try (MiB)")
    parser.add_argument("--sizes", nargs="+", default=["640x480", "1280x720"], help="frame sizes, WIDTHxHEIGHT (bgr8)")
    parser.add_argument("--rate", type=positive(float), default=30.0, help="the camera's frame rate (Hz)")
    parser.add_argument("--frames", type=positive(int), default=150, help="frames a run")
    parser.add_argument("--runs", type=positive(int), default=3, help="runs of each case, idle and busy each")
    parser.add_argument("--busy", type=int, default=2, help="processes spinning beside the busy runs (0: none)")
    parser.add_argument("--depth", type=positive(int), default=IMAGE_DEPTH,
                        help="the subscriber's keep-last depth (default: the node's image subscription's)")
    parser.add_argument("--listen", action="store_true", help=argparse.SUPPRESS)  # the subscriber's process
    opts = parser.parse_args()
    if opts.listen:
        return listen(opts.depth)
    sizes = []
    for size in opts.sizes:
        if not re.fullmatch(r"[1-9]\d*x[1-9]\d*", size):
            parser.error(f"--sizes {size!r}: expected WIDTHxHEIGHT, e.g. 640x480")
        sizes.append(tuple(map(int, size.split("x"))))
    if opts.busy < 0:
        parser.error(f"--busy {opts.busy}: expected 0 or more")
    loads = [0] + ([opts.busy] if opts.busy else [])
    results, start = {}, time.monotonic()
    with tempfile.TemporaryDirectory() as folder:
        cases = [("fast_dds_default", None)] + [
            (f"{mb:g}MiB", profile_with_segment(int(mb * 2 ** 20), Path(folder))) for mb in sorted(opts.segments_mb)]
        for name, profile in cases:
            results[name] = {f"{w}x{h}": {("busy" if load else "idle"): [one_run(profile, w, h, opts.rate, opts.frames,
                                                                                 load, opts.depth) for _ in range(opts.runs)]
                                          for load in loads} for w, h in sizes}
    delivered = {name: {size: {load: [r["delivered"] for r in runs] for load, runs in by_load.items()}
                        for size, by_load in by_size.items()} for name, by_size in results.items()}
    lost = {name: {size: {load: [r["lost_by_middleware"] for r in runs] for load, runs in by_load.items()}
                   for size, by_load in by_size.items()} for name, by_size in results.items()}
    every = [name for name, by_size in delivered.items() if name != "fast_dds_default"
             and all(f == 1.0 for by_load in by_size.values() for runs in by_load.values() for f in runs)]
    no_transport_loss = [name for name, by_size in lost.items() if name != "fast_dds_default"
                         and all(n == 0 for by_load in by_size.values() for runs in by_load.values() for n in runs)]
    print(json.dumps({"benchmark": "ros_transport", "rate_hz": opts.rate, "frames_a_run": opts.frames, "runs": opts.runs,
                      "subscriber_depth": opts.depth,
                      "busy_processes": opts.busy, "delivered_fraction": delivered,
                      "lost_in_transport_by_the_middlewares_count": lost,
                      "smallest_delivering_every_frame": every[0] if every else None,
                      "smallest_losing_none_in_transport": no_transport_loss[0] if no_transport_loss else None,
                      "seconds": round(time.monotonic() - start, 1)}))


if __name__ == "__main__":
    main()
