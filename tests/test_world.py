"""The four cameras and their depth buffers, checked against PyBullet ray casts and the pinhole model."""
import math
import subprocess
import sys

import cv2
import numpy as np
import pybullet as p
import pytest

from common.geometry import GoalMotion, Layout, make_layout
from common.scenes import (APPEARANCE_SEED_RANGES, SCENE_NAMES, TEST_SCENES, TRAIN_SCENES, check_training_scene,
                           get_scene, held_out_appearances, procedural_scene)
from common.world import CAMERA_YAW_OFFSETS_DEG, CameraModel, World, split_omni, to_omni

CAMERA = CameraModel(width=96, height=48)


def _ray_cast_depth(world, pose, k):
    """Depth along camera k's optical axis at every pixel centre, from Bullet ray casts:
    ((H, W) metres clipped to max_depth, (H, W) hit body ids, -1 for none)."""
    cam = world.camera
    v, u = np.meshgrid(np.arange(cam.height), np.arange(cam.width), indexing="ij")
    d_cam = cam.pixel_direction(u.ravel(), v.ravel())  # (H*W, 3), camera frame: x fwd, y left, z up
    heading = pose[2] + math.radians(CAMERA_YAW_OFFSETS_DEG[k])
    c, s = math.cos(heading), math.sin(heading)
    d_world = np.stack([c * d_cam[:, 0] - s * d_cam[:, 1], s * d_cam[:, 0] + c * d_cam[:, 1], d_cam[:, 2]], -1)
    eye = np.array([pose[0], pose[1], cam.mount_height])
    reach = 2 * cam.max_depth
    hits = p.rayTestBatch([eye.tolist()] * len(d_world), (eye + reach * d_world).tolist(),
                          physicsClientId=world.client)
    body = np.array([h[0] for h in hits])
    axial = np.where(body >= 0, np.array([h[2] for h in hits]) * reach * d_cam[:, 0], np.inf)
    return np.minimum(axial, cam.max_depth).reshape(u.shape), body.reshape(u.shape)


def test_depth_equals_ray_cast_depth():
    """Rendered metric depth against ray casts through the same pixel centres, away from edges
    (pixels whose 4-neighbours' rays hit another body, where one sample decides between two
    surfaces). Planar surfaces (floor, walls, boxes): within 1 mm, the float
    depth buffer's precision after linearization (measured: < 0.1 mm). Cylinders: TinyRenderer
    draws them as polygonal prisms while rays hit the exact cylinder, so the error is the
    polygon's sagitta seen at an angle: median under 1 cm and 95% under 3 cm (measured: 3 mm, 1.3 cm)."""
    with World(CAMERA) as world:
        for seed in (3, 11):
            layout = make_layout(seed, 0.2)
            world.load(layout, "lab")
            cylinder_ids = world.obstacle_ids[:len(layout.cylinders)]
            _, depth = world.render(layout.start)
            planar_err, cylinder_err = [], []
            for k in range(4):
                ref, body = _ray_cast_depth(world, layout.start, k)
                pad_body = np.pad(body, 1, mode="edge")
                edge = np.zeros(ref.shape, bool)
                for dv, du in ((0, 1), (2, 1), (1, 0), (1, 2)):
                    nb_body = pad_body[dv:dv + ref.shape[0], du:du + ref.shape[1]]
                    edge |= nb_body != body
                err = np.abs(depth[k] - ref)[~edge]
                on_cylinder = np.isin(body[~edge], cylinder_ids)
                planar_err.append(err[~on_cylinder])
                cylinder_err.append(err[on_cylinder])
                assert (~edge).mean() > 0.7
            planar_err, cylinder_err = np.concatenate(planar_err), np.concatenate(cylinder_err)
            assert planar_err.max() < 1e-3
            assert len(cylinder_err) > 100
            assert np.median(cylinder_err) < 0.01 and np.quantile(cylinder_err, 0.95) < 0.03


def _single_post_layout(xy, radius=0.05):
    """No obstacles but one thin cylinder (a post) at xy; robot at the origin facing +x."""
    return Layout(seed=0, density=0.0, cylinders=np.array([[xy[0], xy[1], radius, 1.0]]),
                  boxes=np.zeros((0, 6)), start=np.zeros(3), goal=GoalMotion(center=(1.5, 1.5)))


@pytest.mark.parametrize("bearing_deg", [-50, -30, -10, 0, 15, 40])
def test_post_appears_at_the_pinhole_column(bearing_deg):
    """A post at a known bearing from camera 0's axis shows up at column
    u = W/2 - f * tan(bearing) - 1/2 of a 110-degree pinhole (to within one pixel)."""
    bearing = math.radians(bearing_deg)
    post = 0.7 * np.array([math.cos(bearing), math.sin(bearing)])
    with World(CAMERA) as world:
        world.load(_single_post_layout(post), "lab")
        _, depth = world.render(np.zeros(3))
    row = depth[0, CAMERA.height // 2]
    on_post = row < 1.0  # walls are >= 2 m away, >= 2 cos(55 deg) = 1.15 m along the axis
    assert on_post.any()
    observed = np.mean(np.nonzero(on_post)[0])
    predicted = CAMERA.width / 2 - CAMERA.focal_px * math.tan(bearing) - 0.5
    assert abs(observed - predicted) <= 1.0


def test_four_cameras_see_all_around_at_their_offsets():
    """A post at any bearing is seen by the camera(s) whose 110-degree view covers it, and by no
    other; every bearing is covered by at least one camera (two where neighbours overlap)."""
    half_fov = math.radians(CAMERA.hfov_deg) / 2 - 0.05  # stay a post's width inside the edges
    with World(CAMERA) as world:
        for bearing_deg in range(0, 360, 20):
            bearing = math.radians(bearing_deg)
            world.load(_single_post_layout(0.7 * np.array([math.cos(bearing), math.sin(bearing)])), "lab")
            _, depth = world.render(np.array([0.0, 0.0, 0.3]))  # the robot is turned by 0.3 rad
            sees = [bool(np.any(depth[k, CAMERA.height // 2] < 1.0)) for k in range(4)]  # walls: >= 1.15 m
            for k, offset in enumerate(CAMERA_YAW_OFFSETS_DEG):
                off_axis = abs((bearing - 0.3 - math.radians(offset) + math.pi) % (2 * math.pi) - math.pi)
                if off_axis < half_fov:
                    assert sees[k], (bearing_deg, k)
                elif off_axis > math.radians(CAMERA.hfov_deg) / 2 + 0.1:
                    assert not sees[k], (bearing_deg, k)
            assert any(sees)


def test_rendering_is_deterministic():
    layout = make_layout(5, 0.15, "circle")
    images = []
    for _ in range(2):
        with World(CAMERA) as world:
            world.load(layout, "warehouse")
            images.append(world.render(layout.start))
    np.testing.assert_array_equal(images[0][0], images[1][0])
    np.testing.assert_array_equal(images[0][1], images[1][1])


def test_rendering_a_subset_of_cameras_equals_those_of_the_full_render():
    layout = make_layout(4, 0.15)
    with World(CAMERA) as world:
        world.load(layout, "office")
        rgb, depth = world.render(layout.start)
        for cameras in ((0,), (1, 3), ()):
            sub_rgb, sub_depth = world.render(layout.start, cameras)
            for k in range(4):
                if k in cameras:
                    np.testing.assert_array_equal(sub_rgb[k], rgb[k]), np.testing.assert_array_equal(sub_depth[k], depth[k])
                else:
                    assert not sub_rgb[k].any() and not sub_depth[k].any()
        with pytest.raises(ValueError, match="cameras"):
            world.render(layout.start, (4,))


def test_reserved_appearance_ranges():
    (train_lo, train_hi), (eval_lo, eval_hi) = APPEARANCE_SEED_RANGES["train"], APPEARANCE_SEED_RANGES["eval"]
    assert train_hi <= eval_lo and eval_hi <= 1_000_000  # disjoint, and every seed above is the user's
    assert check_training_scene("lab") == "lab" and check_training_scene(f"proc-{train_lo}") == f"proc-{train_lo}"
    assert check_training_scene("proc-1000000") == "proc-1000000"  # a user's seed
    for held_out in ("night", "desert", f"proc-{eval_lo}", f"proc-{eval_hi - 1}"):
        with pytest.raises(ValueError, match="held out for evaluation"):
            check_training_scene(held_out)
    scenes = held_out_appearances(6, (2_000_000,))
    assert scenes[:6] == [f"proc-{eval_lo + k}" for k in range(6)] and scenes[6] == "proc-2000000"
    with pytest.raises(ValueError, match="reserved training range"):
        held_out_appearances(6, (train_lo + 3,))


def test_training_stages_never_draw_held_out_appearances():
    from collect_expert import record_episode_options
    from common.dagger import STUDENT_SEED_BASE, TEACHER_SEED_BASE, dagger_episode_options, validation_episode_options
    drawn = {record_episode_options("train", i)["scene"] for i in range(200)}
    drawn |= {dagger_episode_options(base, r, i)["scene"] for base in (STUDENT_SEED_BASE, TEACHER_SEED_BASE)
              for r in range(3) for i in range(100)}
    drawn |= {validation_episode_options(i)["scene"] for i in range(100)}
    assert drawn == set(TRAIN_SCENES)


def test_appearance_changes_rgb_but_never_depth():
    layout = make_layout(2, 0.15)
    pose = layout.start
    renders = {}
    with World(CAMERA) as world:
        world.load(layout, "lab")
        for name in (*SCENE_NAMES, "proc-0", "proc-12345"):
            world.set_scene(name)
            renders[name] = world.render(pose)
    rgb_lab, depth_lab = renders["lab"]
    for name, (rgb, depth) in renders.items():
        assert rgb.dtype == np.uint8 and rgb.shape == (4, CAMERA.height, CAMERA.width, 3)
        assert depth.dtype == np.float32 and depth.shape == (4, CAMERA.height, CAMERA.width)
        np.testing.assert_array_equal(depth, depth_lab)
        if name != "lab":
            assert np.abs(rgb.astype(int) - rgb_lab).mean() > 10, name


def test_scene_sets_are_named_and_disjoint():
    assert len(TRAIN_SCENES) >= 4 and len(TEST_SCENES) >= 2
    assert not set(TRAIN_SCENES) & set(TEST_SCENES)
    assert procedural_scene(7) == get_scene("proc-7") and procedural_scene(7) != procedural_scene(8)


def test_omni_split_is_the_exact_inverse():
    rng = np.random.default_rng(0)
    views = rng.integers(0, 255, (4, 6, 10, 3), dtype=np.uint8)
    omni = to_omni(views)
    assert omni.shape == (6, 40, 3)
    np.testing.assert_array_equal(omni[:, 10:20], views[1])
    np.testing.assert_array_equal(split_omni(omni), views)
    depth = rng.random((4, 6, 10)).astype(np.float32)
    np.testing.assert_array_equal(split_omni(to_omni(depth)), depth)


def test_bad_inputs_name_the_value():
    with pytest.raises(ValueError, match="'moon'"):
        get_scene("moon")
    with pytest.raises(ValueError, match="proc-x"):
        get_scene("proc-x")
    with pytest.raises(ValueError, match="width.*0"):
        CameraModel(width=0)
    with pytest.raises(ValueError, match="height.*-4"):
        CameraModel(height=-4)
    with pytest.raises(ValueError, match="divisible"):
        split_omni(np.zeros((4, 10)))
    with World(CameraModel(16, 8)) as world:
        world.load(make_layout(0), "lab")
        with pytest.raises(ValueError, match="2.100"):
            world.render((2.1, 0.0, 0.0))
        with pytest.raises(ValueError, match="'moon'"):
            world.set_scene("moon")


def test_preview_cli_writes_a_picture(tmp_path):
    out = tmp_path / "preview.png"
    subprocess.run([sys.executable, "-m", "common.world", "--preview", str(out), "--scene", "desert",
                    "--layout-seed", "2", "--goal-mode", "circle", "--width", "48", "--height", "24"],
                   check=True, capture_output=True)
    image = cv2.imread(str(out))
    assert image is not None and image.shape[0] > 300 and image.shape[1] > 900
    assert image.std() > 20  # not blank
    assert list(tmp_path.iterdir()) == [out]  # no temporary file left behind
