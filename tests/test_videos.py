"""The collision diagnosis (common/collisions.py) on episodes whose answer follows from geometry, and the
videos (common/videos.py) of a real rendered episode: one frame per observation, the camera panel the
observation itself, the map's robot where the pose says, the MP4 read back by OpenCV. The evaluation's
videos of scored episodes: tests/test_evaluate.py."""
import math

import cv2
import numpy as np
import pytest

from common import collisions
from common.collisions import PAPER_T, collision_geometry, collision_summary, collisions_by_group
from common.env import NavEnv
from common.geometry import ARENA_HALF, GoalMotion, Layout
from common.rollouts import run_episode
from common.videos import CAPTION_H, MAP_SIZE, ROBOT_BGR, gif_from_mp4, policy_column, side_by_side, write_mp4
from common.world import CameraModel
from test_evaluate import Scripted as StateScripted

HFOV = 110.0


class Scripted(StateScripted):
    """A fixed action; it 'uses' the front camera, so that a video shows it."""
    obs_mode, cameras = "images", (0,)


def layout_with(cylinders, start=(0.0, 0.0, 0.0)) -> Layout:
    return Layout(seed=0, density=0.0, cylinders=np.array(cylinders, np.float64).reshape(-1, 4), boxes=np.zeros((0, 6)),
                  start=np.array(start, np.float64), goal=GoalMotion(center=(-1.5, -1.5)))


def drive(layout, action, max_steps=60, frames=None, camera=None):
    env = NavEnv(obs_mode="images", camera=camera or CameraModel(width=32, height=16), max_steps=max_steps, cameras=(0,),
                 observe_state=False)
    try:
        return run_episode(env, Scripted(action), {"layout": layout}, frames)
    finally:
        env.close()


def angle_to(pose, point) -> float:
    """The unsigned angle (degrees) between a pose's heading and the direction to `point`, by the dot product."""
    heading = np.array([math.cos(pose[2]), math.sin(pose[2])])
    direction = np.asarray(point) - pose[:2]
    return math.degrees(math.acos(np.clip(heading @ direction / np.linalg.norm(direction), -1, 1)))


def test_a_sideways_crash_is_beside_the_view_and_was_never_in_it():
    """Full speed to the left (vy) into a cylinder straight left of the start: the contact is at +90 degrees,
    the command points left, and the front camera never had the point in view."""
    episode = drive(layout_with([[0.0, 0.6, 0.2, 0.5]]), [0, 1, 0])
    assert episode["event"] == "collision" and episode["collision"] == "obstacle"
    g = collision_geometry(episode["pose"], episode["action"], layout_with([[0.0, 0.6, 0.2, 0.5]]), "obstacle", HFOV, 5)
    assert g["bearing_deg"] == pytest.approx(90.0, abs=1e-6) and g["motion_deg"] == pytest.approx(90.0)
    np.testing.assert_allclose(g["contact_xy"], [0.0, 0.4], atol=1e-9)  # the cylinder's edge towards the robot
    assert not g["in_view_at_contact"] and not g["in_view_in_window"] and not g["in_view_in_recent"]
    assert not g["moving_forward"]


def test_a_wall_ahead_is_in_view_and_hit_driving_forward():
    episode = drive(layout_with([], start=(1.2, 0.3, 0.0)), [1, 0, 0])
    assert episode["event"] == "collision" and episode["collision"] == "boundary"
    g = collision_geometry(episode["pose"], episode["action"], layout_with([]), "boundary", HFOV, 5)
    np.testing.assert_allclose(g["contact_xy"], [ARENA_HALF, episode["pose"][-1, 1]], atol=1e-12)
    assert g["bearing_deg"] == pytest.approx(0.0, abs=1e-9) and g["in_view_at_contact"] and g["moving_forward"]


def test_passing_too_close_was_seen_moments_ago_and_hit_beside():
    """Straight ahead past a cylinder 0.29 m to the left of the line: the disc clips it. The expected answers
    from the final pose alone (the contact on the line between the centres) and dot products: beside the view
    at contact, inside it a few frames before, so inside the last 2 s; inside the last T frames only for a T
    that reaches back to the last frame that saw it."""
    cylinder = [0.9, 0.29, 0.15, 0.5]
    layout = layout_with([cylinder])
    episode = drive(layout, [1, 0, 0])
    assert episode["event"] == "collision"
    pose = episode["pose"]
    centre = np.array(cylinder[:2])
    contact = centre - cylinder[2] * (centre - pose[-1, :2]) / np.linalg.norm(centre - pose[-1, :2])
    seen = [angle_to(q, contact) <= HFOV / 2 for q in pose[:-1]]
    last_seen = len(seen) - 1 - seen[::-1].index(True)  # the last observation that had it in view
    frames_since = len(seen) - last_seen  # how far back the window must reach
    assert 1 < frames_since < 20 and not seen[-1]
    for window in (frames_since - 1, frames_since):
        g = collision_geometry(pose, episode["action"], layout, "obstacle", HFOV, window)
        np.testing.assert_allclose(g["contact_xy"], contact, atol=1e-9)
        assert g["bearing_deg"] == pytest.approx(math.degrees(math.atan2(contact[1] - pose[-1, 1], contact[0] - pose[-1, 0])))
        assert g["bearing_deg"] > HFOV / 2 and not g["in_view_at_contact"] and g["in_view_in_recent"]
        assert g["in_view_in_window"] == (window >= frames_since) and g["moving_forward"]
    s = collision_summary([g, collision_geometry(pose, episode["action"], layout, "obstacle", HFOV, 1)], episodes=3)
    assert (s["collisions"], s["episodes"], s["beside_at_contact"], s["in_view_in_window"]) == (2, 3, 2, 1)
    with pytest.raises(ValueError, match="one action per pose"):
        collision_geometry(pose, episode["action"][:-1], layout, "obstacle", HFOV, 5)


def test_a_stateful_student_and_the_teacher_count_the_papers_t_frames_and_a_windowed_one_its_own(monkeypatch):
    """evaluate.py's collisions_by_group on the passing-too-close episode: a student whose LSTM state carries over
    the episode (window 1) counts "seen in the last T frames" over the paper's T = 5, as does the teacher (no window)
    when that student is ours; a windowed student of T = 1 over its one frame. The answers from dot products."""
    cylinder = [0.9, 0.29, 0.15, 0.5]
    layout = layout_with([cylinder])
    episode = drive(layout, [1, 0, 0])
    pose, centre = episode["pose"], np.array(cylinder[:2])
    contact = centre - cylinder[2] * (centre - pose[-1, :2]) / np.linalg.norm(centre - pose[-1, :2])
    seen = [angle_to(q, contact) <= HFOV / 2 for q in pose[:-1]]
    frames_since = len(seen) - (len(seen) - 1 - seen[::-1].index(True))  # back to the last frame that saw it
    assert 1 < frames_since <= PAPER_T  # out of the last frame's view, inside the paper's window
    monkeypatch.setattr(collisions, "make_layout", lambda *args: layout)
    described = {"ours": {"method": "ours", "window": 1, "memory": "episode"},
                 "windowed": {"method": "RGB single, imitation only", "window": 1, "memory": "window"},
                 "teacher": {"method": "omni-depth teacher"}}
    key = (0, "lab", 0)
    got = collisions_by_group(described, {(n, *key): episode for n in described}, {"test": [key]},
                              lambda *k: {"layout_seed": 0, "density": 0.0, "goal_mode": "static"}, HFOV)
    seen_in_t = {n: got[n]["test_scenes"]["in_view_in_window"] for n in described}
    assert seen_in_t == {"ours": 1, "windowed": 0, "teacher": 1}
    assert all(got[n]["test_scenes"]["in_view_in_recent"] == 1 for n in described)


def test_a_video_is_the_episode_frame_by_frame(tmp_path):
    """A real rendered episode (the front camera, 32 x 16): steps + 1 frames; in each the camera panel is the
    observation enlarged 8 x without smoothing, and the map's robot disc is centred where the pose is (pixel
    position computed here from the arena's size); the MP4 reads back with as many frames."""
    camera = CameraModel(width=32, height=16)
    layout = layout_with([[0.9, 0.29, 0.15, 0.5]])
    frames = []
    episode = drive(layout, [1, 0, 0.2], frames=frames, camera=camera)
    assert len(frames) == episode["steps"] + 1 == len(episode["pose"]) and episode["steps"] > 5
    column = policy_column(episode, frames, "scripted", "lab, layout 0", layout, camera, "rgb", (0,))
    assert len(column) == episode["steps"] + 1
    factor = 256 // camera.width
    for k in (0, episode["steps"] // 2, episode["steps"]):
        panel = column[k][CAPTION_H:CAPTION_H + camera.height * factor, :camera.width * factor]
        np.testing.assert_array_equal(panel[::factor, ::factor], frames[k]["rgb"][0][..., ::-1])
        assert (panel == np.repeat(np.repeat(panel[::factor, ::factor], factor, 0), factor, 1)).all()  # no smoothing
        map_img = column[k][CAPTION_H + camera.height * factor:]
        assert map_img.shape[:2] == (MAP_SIZE, MAP_SIZE)
        x, y = episode["pose"][k, :2]
        expected = ((x + ARENA_HALF) / (2 * ARENA_HALF) * MAP_SIZE, (ARENA_HALF - y) / (2 * ARENA_HALF) * MAP_SIZE)
        rows, cols = np.nonzero((map_img == ROBOT_BGR).all(axis=2))
        assert len(rows) > 20
        assert abs(cols.mean() - expected[0]) < 1.5 and abs(rows.mean() - expected[1]) < 1.5
    shorter = column[:3]
    video = side_by_side([column, shorter])
    assert len(video) == len(column) and video[0].shape[1] == 2 * column[0].shape[1] + 4
    np.testing.assert_array_equal(video[-1][:, -column[0].shape[1]:], shorter[-1])  # an ended column holds its end
    path = tmp_path / "videos" / "scripted.mp4"
    write_mp4(path, video)
    capture = cv2.VideoCapture(str(path))
    count, size = 0, None
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        count, size = count + 1, frame.shape[:2]
    capture.release()
    assert count == len(video) and size == tuple(d + d % 2 for d in video[0].shape[:2])
    assert not list(path.parent.glob(".*partial*"))
    gif = tmp_path / "figures" / "drive.gif"  # the README's picture: within its byte budget, the end kept
    made = gif_from_mp4(path, gif, max_bytes=400_000)
    ok, animation = cv2.imreadanimation(str(gif))
    assert ok and len(animation.frames) == made["frames"] == len(range(0, count, made["every_kth_frame"])) + \
        ((count - 1) % made["every_kth_frame"] > 0)
    assert gif.stat().st_size == made["bytes"] <= 400_000 and not list(gif.parent.glob(".*partial*"))
    with pytest.raises(ValueError, match="expected"):
        policy_column(episode, frames[:-1], "scripted", "lab", layout, camera, "rgb", (0,))
