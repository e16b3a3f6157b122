"""The deploy/ rules that need no ROS graph (make test): the node's count of lost camera frames
(policy_node.FrameCount) on streams whose losses are known, and the bag path's control ticks
(bag_to_dataset.control_ticks) on cameras whose frames at each tick are known in closed form."""
import re
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "deploy"))

from bag_to_dataset import control_ticks  # noqa: E402
from policy_node import TRANSPORT_PROFILE, FrameCount, use_large_image_transport  # noqa: E402

NS = 1_000_000_000


def camera_stamps(rate_hz: float, seconds: float, jitter_s: float, seed: int = 0) -> np.ndarray:
    """A driver's stamps: k / rate plus jitter drawn uniformly in [-jitter_s, jitter_s], in ns from 100 s."""
    k = np.arange(int(seconds * rate_hz))
    jitter = np.random.default_rng(seed).uniform(-jitter_s, jitter_s, len(k))
    return (100 * NS + (k / rate_hz + jitter) * NS).astype(np.int64)


def feed(count: FrameCount, stamps, every_s: float = 0.1):
    """The stamps into the count, check() at the node's ticks (every_s of the stamps' time) -> the warnings."""
    warnings, next_tick = [], stamps[0] / NS
    for s in stamps:
        count.frame(int(s))
        while s / NS >= next_tick:
            warnings.append(count.check(next_tick))
            next_tick += every_s
    return [w for w in warnings if w]


@pytest.mark.parametrize("rate_hz", [10, 15, 30])
def test_a_lossless_jittering_camera_is_counted_whole_and_never_warned_about(rate_hz):
    stamps = camera_stamps(rate_hz, 30, jitter_s=0.2 / rate_hz)  # a fifth of a period either way
    count = FrameCount(stale_s=0.5, middleware_counts=False)
    assert feed(count, stamps) == []
    assert count.total == {"received": len(stamps), "missing_by_stamps": 0, "lost_in_transport": 0}


@pytest.mark.parametrize("rate_hz,lost_fraction", [(30, 0.1), (15, 0.25), (30, 0.35)])
def test_frames_lost_from_a_stream_are_counted_by_their_stamps_and_warned_about_once(rate_hz, lost_fraction):
    """Frames dropped at random, up to a third of them (the first four kept, so that the period is known from
    the start): the stamps' count equals the number dropped. Where the middleware counts no lost samples that is
    the loss: one warning, naming the count and the camera's rate; where it does, frames missing by the stamps
    alone are the camera's own (a driver behind its rate), not a transport loss: no warning."""
    stamps = camera_stamps(rate_hz, 30, jitter_s=0.1 / rate_hz, seed=1)
    keep = np.random.default_rng(2).random(len(stamps)) >= lost_fraction
    keep[:4] = True
    kept = stamps[keep]
    count = FrameCount(stale_s=0.5, middleware_counts=False)
    warnings = feed(count, kept)
    first, last = np.flatnonzero(keep)[[0, -1]]
    assert count.total["missing_by_stamps"] == int((~keep[first:last + 1]).sum())
    assert count.total["received"] == len(kept)
    assert len(warnings) == 1, warnings
    rate = re.search(r"frames missing by their stamps \(a (\d+) Hz camera; this middleware counts no", warnings[0])
    assert rate and abs(int(rate[1]) - rate_hz) <= 0.1 * rate_hz, warnings
    trusted = FrameCount(stale_s=0.5)  # a middleware that counts: frames missing by the stamps alone are the camera's
    assert feed(trusted, kept) == [] and trusted.total["missing_by_stamps"] == count.total["missing_by_stamps"]


def test_gaps_longer_than_stale_s_are_stalls_not_losses():
    """Single frames seconds apart, and a stream that stops for two seconds and resumes: nothing missing."""
    count = FrameCount(stale_s=0.5, middleware_counts=False)
    seconds_apart = 100 * NS + np.arange(8) * 2 * NS
    assert feed(count, seconds_apart) == [] and count.total["missing_by_stamps"] == 0
    stream = camera_stamps(30, 5, 0.002)
    resumed = np.concatenate([stream, stream[-1] + 2 * NS + (stream - stream[0])])
    count = FrameCount(stale_s=0.5, middleware_counts=False)
    assert feed(count, resumed) == [] and count.total["missing_by_stamps"] == 0


def test_the_middlewares_lost_samples_warn_where_no_frame_arrives():
    """Every frame lost in transport (none received, so the stamps tell nothing): the middleware's count warns,
    once, when 20 frames have been sent; the lost frames the stamps see too are counted once."""
    count = FrameCount(stale_s=0.5)
    warnings = []
    for tick in range(30):
        count.lost(3)
        warnings.append(count.check(tick * 0.1))
    warnings = [w for w in warnings if w]
    assert warnings == ["21 of the last 21 frames lost in transport (the middleware's count)"], warnings
    both = FrameCount(stale_s=0.5)
    both.check(0.0)
    stamps = camera_stamps(30, 1, 0.0)
    for k, s in enumerate(stamps):
        if k % 4 != 3:  # every fourth frame lost: 7 of 30, each seen by the stamps and the middleware alike
            both.frame(int(s))
    both.lost(7)
    assert both.check(0.5) == "7 of the last 30 frames lost in transport (the middleware's count)"
    assert both.total == {"received": 23, "missing_by_stamps": 7, "lost_in_transport": 7}


def test_the_node_loads_the_large_image_profile_unless_the_user_chose_one(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    environ = {}
    assert "full-size frames" in use_large_image_transport(environ)
    assert environ == {"FASTDDS_DEFAULT_PROFILES_FILE": str(TRANSPORT_PROFILE)} and TRANSPORT_PROFILE.is_file()
    environ = {"FASTDDS_DEFAULT_PROFILES_FILE": "/robot/fastdds.xml"}
    assert "/robot/fastdds.xml" in use_large_image_transport(environ) and environ == {
        "FASTDDS_DEFAULT_PROFILES_FILE": "/robot/fastdds.xml"}
    environ = {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}
    assert "does not apply" in use_large_image_transport(environ) and "FASTDDS_DEFAULT_PROFILES_FILE" not in environ
    (tmp_path / "DEFAULT_FASTDDS_PROFILES.xml").write_text("<dds/>")
    environ = {}
    assert "working directory" in use_large_image_transport(environ) and environ == {}


def test_the_profile_gives_shared_memory_a_segment_larger_than_a_1280x720_frame():
    """The profile Fast DDS would read (its XML, parsed): a shared-memory transport whose segment holds a 1280x720
    bgr8 frame with room to spare, UDPv4 beside it (discovery, other hosts), the builtin transports off."""
    import xml.etree.ElementTree as ET
    ns = {"d": "http://www.eprosima.com"}
    root = ET.parse(TRANSPORT_PROFILE).getroot()
    descriptors = {d.find("d:transport_id", ns).text: d for d in root.iterfind(".//d:transport_descriptor", ns)}
    kinds = {d.find("d:type", ns).text: d for d in descriptors.values()}
    assert set(kinds) == {"SHM", "UDPv4"}
    assert int(kinds["SHM"].find("d:segment_size", ns).text) > 2 * 1280 * 720 * 3
    participant = root.find(".//d:participant", ns)
    assert participant.get("is_default_profile") == "true"
    assert {t.text for t in participant.iterfind(".//d:userTransports/d:transport_id", ns)} == set(descriptors)
    assert participant.find(".//d:useBuiltinTransports", ns).text == "false"


@pytest.mark.parametrize("rate_hz,expected", [
    (30, lambda j: 3 * j + 1),  # ticks at 50 + 100 j ms: the newest frame of k / 30 s is floor(1.5 + 3 j)
    (15, lambda j: int(np.floor(0.75 + 1.5 * j))),
    (10, lambda j: j)])
def test_control_ticks_take_the_newest_frame_at_each_tick_from_a_camera_of_any_rate(rate_hz, expected):
    """An 8 s drive: 80 frames +- 1 at 10 Hz whatever the camera's rate, each the one the formula names (the
    jitter, under a sixth of the smallest margin, changes none)."""
    stamps = camera_stamps(rate_hz, 8, jitter_s=0.003)
    (taken,) = control_ticks(stamps, 10.0, stale_s=0.5)
    assert abs(len(taken) - 80) <= 1, len(taken)
    assert taken[:-1] == [expected(j) for j in range(len(taken) - 1)]
    assert taken[-1] == len(stamps) - 1 or taken[-1] == expected(len(taken) - 1)


def test_control_ticks_restart_after_a_stall():
    first = camera_stamps(30, 2, 0.0)
    second = first[-1] + NS + (first - first[0])  # a second's stall, then the same again
    streams = control_ticks(np.concatenate([first, second]), 10.0, stale_s=0.5)
    assert len(streams) == 2 and streams[1][0] == len(first) + 1 and streams[0] == [3 * j + 1 for j in range(20)] + [59]
