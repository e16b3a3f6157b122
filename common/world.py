"""The PyBullet world: the arena's 3-D bodies, four robot cameras, RGB and metric depth.

One `World` holds one PyBullet client (p.DIRECT, CPU TinyRenderer). `load(layout, scene)` builds
a layout's obstacles and paints them with a scene; `render(pose)` returns what the robot's four
cameras see at a pose:

    rgb   (4, H, W, 3) uint8            camera order: 0 front, 1 left (+90 deg), 2 back, 3 right
    depth (4, H, W)    float32 metres   distance along each camera's optical axis, <= max_depth

The omni view is the four views side by side, (H, 4W), in camera order (`to_omni`, `split_omni`);
it is not stitched: neighbouring 110-degree views overlap by 20 degrees at each seam, and the
seams do not join (camera 0's right edge looks where camera 3's left edge looks).

Preview one layout as a picture:
    python -m common.world --preview out.png --scene lab --layout-seed 3
"""
from __future__ import annotations

import math
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np


def _import_pybullet_quietly():
    """pybullet prints 'pybullet build time: ...' on stderr when imported, once per process (15-25
    times a run with worker processes): import it with stderr pointed at /dev/null (an import error
    still raises, with its message)."""
    import os
    import sys
    sys.stderr.flush()
    saved, devnull = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        import pybullet
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)
    return pybullet


p = _import_pybullet_quietly()

from common.cli import OneLineParser, positive, user_error, user_errors
from common.geometry import ARENA_HALF, DENSITY_RANGE, GOAL_MODES, Layout, check_in_arena, make_layout
from common.io import atomic_write_bytes
from common.scenes import SCENE_NAMES, Scene, Texture, get_scene

WALL_HEIGHT = 0.8  # m; taller than the cameras, so every horizontal ray meets a wall
WALL_THICKNESS = 0.1  # m; the walls' inner faces lie on |x| = ARENA_HALF and |y| = ARENA_HALF
NUM_CAMERAS = 4
CAMERA_YAW_OFFSETS_DEG = (0.0, 90.0, 180.0, 270.0)  # from the robot's heading, counter-clockwise


@dataclass(frozen=True)
class CameraModel:
    """Four identical pinhole cameras at the robot centre, `mount_height` above the floor, looking
    horizontally at the yaw offsets above. Depth is linearized from PyBullet's [0, 1] depth buffer
    with the near/far planes below; the far plane is max_depth, so anything farther (or the empty
    sky above the walls) reads exactly max_depth."""
    width: int = 96  # pixels per view
    height: int = 48
    hfov_deg: float = 110.0  # horizontal field of view (paper IV-A)
    mount_height: float = 0.25  # m
    near: float = 0.05  # m
    max_depth: float = 6.0  # m, > the arena diagonal (5.66 m)

    def __post_init__(self):
        for name in ("width", "height"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value <= 0:
                raise ValueError(f"camera image {name} must be a positive integer, got {value!r}")
        if not 0 < self.hfov_deg < 180:
            raise ValueError(f"camera hfov_deg {self.hfov_deg} must be in (0, 180) degrees")
        if not 0 < self.near < self.max_depth:
            raise ValueError(f"camera planes need 0 < near < max_depth, got near={self.near}, "
                             f"max_depth={self.max_depth}")

    @property
    def vfov_deg(self) -> float:
        """Vertical field of view for square pixels (PyBullet's projection takes the vertical)."""
        half_h = math.tan(math.radians(self.hfov_deg) / 2)
        return math.degrees(2 * math.atan(half_h * self.height / self.width))

    @property
    def focal_px(self) -> float:
        return (self.width / 2) / math.tan(math.radians(self.hfov_deg) / 2)

    def pixel_direction(self, u, v) -> np.ndarray:
        """Unit ray through pixel centre (u, v) in the camera frame (x forward, y left, z up);
        u counts columns from the image's left edge, v rows from the top. (..., 3)."""
        u, v = np.asarray(u, float), np.asarray(v, float)
        left = (self.width / 2 - (u + 0.5)) / self.focal_px
        up = (self.height / 2 - (v + 0.5)) / self.focal_px
        d = np.stack([np.ones_like(left), left, up], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def projection_matrix(self) -> list[float]:
        """OpenGL projection (column-major, as PyBullet takes it) whose pixels sample their centres.

        TinyRenderer samples each pixel at its integer raster corner (x right, y up from the
        bottom), half a pixel off the centre. Shifting the frustum by half a pixel in x and y
        (the P[0, 2] and P[1, 2] entries) makes pixel (u, v) see exactly pixel_direction(u, v),
        which the ray-cast test checks to micrometres on planar surfaces."""
        proj = list(p.computeProjectionMatrixFOV(self.vfov_deg, self.width / self.height,
                                                 self.near, self.max_depth))
        proj[8] += 1.0 / self.width  # column 2, row 0
        proj[9] += 1.0 / self.height  # column 2, row 1
        return proj

    def linearize_depth(self, depth_buffer: np.ndarray) -> np.ndarray:
        """PyBullet depth buffer in [0, 1] -> metric depth along the optical axis, float32."""
        far, near = self.max_depth, self.near
        depth = far * near / (far - (far - near) * depth_buffer.astype(np.float64))
        return np.minimum(depth, self.max_depth).astype(np.float32)


def to_omni(views: np.ndarray) -> np.ndarray:
    """(4, H, W[, C]) -> (H, 4W[, C]): views side by side in camera order."""
    return np.concatenate(list(views), axis=1)


def split_omni(omni: np.ndarray) -> np.ndarray:
    """(H, 4W[, C]) -> (4, H, W[, C]); the exact inverse of to_omni."""
    if omni.shape[1] % NUM_CAMERAS:
        raise ValueError(f"omni image width {omni.shape[1]} is not divisible by {NUM_CAMERAS}")
    return np.stack(np.split(omni, NUM_CAMERAS, axis=1))


class World:
    """A PyBullet client holding the arena, one layout's obstacles and one scene's look."""

    def __init__(self, camera: CameraModel = CameraModel()):
        self.camera = camera
        self.client = p.connect(p.DIRECT)
        self._texture_dir = Path(tempfile.mkdtemp(prefix="omni_kd_textures_"))
        self._texture_ids: dict[Texture, int] = {}
        self.layout: Layout | None = None
        self.scene: Scene | None = None
        self._obstacle_ids: list[int] = []
        self._projection = camera.projection_matrix()
        floor_half = ARENA_HALF + WALL_THICKNESS
        self._floor_id = self._box([0, 0, -0.01], [floor_half, floor_half, 0.01])
        self._wall_ids = []
        for axis in (0, 1):
            for sign in (-1, 1):
                centre = [0.0, 0.0, WALL_HEIGHT / 2]
                centre[axis] = sign * (ARENA_HALF + WALL_THICKNESS / 2)
                half = [floor_half, floor_half, WALL_HEIGHT / 2]
                half[axis] = WALL_THICKNESS / 2
                self._wall_ids.append(self._box(centre, half))

    def _box(self, centre, half_extents, yaw: float = 0.0) -> int:
        kw = dict(physicsClientId=self.client)
        return p.createMultiBody(
            0, p.createCollisionShape(p.GEOM_BOX, halfExtents=half_extents, **kw),
            p.createVisualShape(p.GEOM_BOX, halfExtents=half_extents, **kw),
            basePosition=centre, baseOrientation=p.getQuaternionFromEuler([0, 0, yaw]), **kw)

    def _cylinder(self, centre, radius: float, height: float) -> int:
        kw = dict(physicsClientId=self.client)
        return p.createMultiBody(
            0, p.createCollisionShape(p.GEOM_CYLINDER, radius=radius, height=height, **kw),
            p.createVisualShape(p.GEOM_CYLINDER, radius=radius, length=height, **kw),
            basePosition=centre, **kw)

    def _texture(self, texture: Texture, size: int) -> int:
        if texture not in self._texture_ids:
            path = self._texture_dir / f"texture_{len(self._texture_ids)}.png"
            cv2.imwrite(str(path), cv2.cvtColor(texture.image(size), cv2.COLOR_RGB2BGR))
            self._texture_ids[texture] = p.loadTexture(str(path), physicsClientId=self.client)
        return self._texture_ids[texture]

    def _paint(self, body: int, texture: Texture, size: int = 128) -> None:
        p.changeVisualShape(body, -1, textureUniqueId=self._texture(texture, size),
                            rgbaColor=[1, 1, 1, 1], physicsClientId=self.client)

    @property
    def obstacle_ids(self) -> list[int]:
        """PyBullet body ids of the loaded obstacles: cylinders first, then boxes (as in Layout)."""
        return list(self._obstacle_ids)

    def load(self, layout: Layout, scene: Scene | str) -> None:
        """Replace the obstacles with the layout's, and paint everything with the scene."""
        for body in self._obstacle_ids:
            p.removeBody(body, physicsClientId=self.client)
        self._obstacle_ids = [self._cylinder([cx, cy, h / 2], r, h) for cx, cy, r, h in layout.cylinders]
        self._obstacle_ids += [self._box([cx, cy, h / 2], [hx, hy, h / 2], yaw)
                               for cx, cy, hx, hy, yaw, h in layout.boxes]
        self.layout = layout
        self.set_scene(scene)

    def set_scene(self, scene: Scene | str) -> None:
        """Change only the appearance; bodies and so depth stay exactly as they are."""
        scene = get_scene(scene) if isinstance(scene, str) else scene
        self._paint(self._floor_id, scene.floor, size=256)
        for wall in self._wall_ids:
            self._paint(wall, scene.wall)
        for i, body in enumerate(self._obstacle_ids):
            self._paint(body, scene.obstacles[i % len(scene.obstacles)])
        self.scene = scene

    def view_matrix(self, pose, camera_index: int):
        x, y, yaw = (float(v) for v in pose)
        heading = yaw + math.radians(CAMERA_YAW_OFFSETS_DEG[camera_index])
        eye = [x, y, self.camera.mount_height]
        target = [x + math.cos(heading), y + math.sin(heading), self.camera.mount_height]
        return p.computeViewMatrix(eye, target, [0, 0, 1], physicsClientId=self.client)

    def render(self, pose, cameras=tuple(range(NUM_CAMERAS))) -> tuple[np.ndarray, np.ndarray]:
        """The cameras at pose (x, y, yaw): rgb (4, H, W, 3) uint8, depth (4, H, W) float32 m.

        Only the cameras listed in `cameras` are rendered (a front-camera policy needs camera 0
        alone, a quarter of the cost); the others are left zero, so shapes never change."""
        if self.scene is None:
            raise RuntimeError("World.render called before World.load(layout, scene)")
        check_in_arena(pose, "robot pose")
        cam, scene = self.camera, self.scene
        if any(k not in range(NUM_CAMERAS) for k in cameras):
            raise ValueError(f"cameras {tuple(cameras)}: each must be in 0..{NUM_CAMERAS - 1}")
        rgb = np.zeros((NUM_CAMERAS, cam.height, cam.width, 3), np.uint8)
        depth = np.zeros((NUM_CAMERAS, cam.height, cam.width), np.float32)
        for k in cameras:
            _, _, rgba, depth_buffer, _ = p.getCameraImage(
                cam.width, cam.height, self.view_matrix(pose, k), self._projection,
                renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK, shadow=0,
                lightDirection=scene.light_direction, lightColor=scene.light_color,
                lightAmbientCoeff=scene.ambient, lightDiffuseCoeff=scene.diffuse,
                lightSpecularCoeff=scene.specular, physicsClientId=self.client)
            rgb[k] = np.asarray(rgba).reshape(cam.height, cam.width, 4)[..., :3]
            depth[k] = cam.linearize_depth(np.asarray(depth_buffer).reshape(cam.height, cam.width))
        return rgb, depth

    def close(self) -> None:
        if self.client is not None and p.isConnected(self.client):
            p.disconnect(self.client)
        self.client = None
        shutil.rmtree(self._texture_dir, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ----------------------------------------------------------------------------------------------
# A picture a person can look at: views, depth and a top-down map
# ----------------------------------------------------------------------------------------------
CAMERA_COLORS_BGR = ((0, 0, 230), (0, 170, 0), (200, 120, 0), (0, 160, 230))


def map_pixel(xy, size: int) -> tuple[int, int]:
    """The (column, row) of world point xy (m) on a (size, size) top_down_map: +x right, +y up."""
    scale = size / (2 * ARENA_HALF)
    return int(round((xy[0] + ARENA_HALF) * scale)), int(round((ARENA_HALF - xy[1]) * scale))


def top_down_map(layout: Layout, pose, goal_xy, camera: CameraModel, size: int = 400,
                 trajectories: dict | None = None, cameras=tuple(range(NUM_CAMERAS))) -> np.ndarray:
    """(size, size, 3) BGR map of the arena: obstacles, robot, the frusta of `cameras`, goal (and
    its circle), and optional {name: (N, 2) xy} trajectories. +x points right, +y up (map_pixel)."""
    scale = size / (2 * ARENA_HALF)

    def px(xy):
        return map_pixel(xy, size)

    img = np.full((size, size, 3), 245, np.uint8)
    cv2.rectangle(img, (0, 0), (size - 1, size - 1), (40, 40, 40), 3)
    for cx, cy, r, _ in layout.cylinders:
        cv2.circle(img, px((cx, cy)), int(round(r * scale)), (110, 110, 110), -1, cv2.LINE_AA)
    for cx, cy, hx, hy, yaw, _ in layout.boxes:
        corners = cv2.boxPoints(((0, 0), (2 * hx, 2 * hy), math.degrees(yaw)))
        pts = np.array([px((cx + x, cy + y)) for x, y in corners], np.int32)
        cv2.fillPoly(img, [pts], (110, 110, 110), cv2.LINE_AA)
    goal = layout.goal
    if goal.mode == "circle":
        cv2.circle(img, px(goal.center), int(round(goal.radius * scale)), (0, 200, 230), 1, cv2.LINE_AA)
    for i, (name, xy) in enumerate((trajectories or {}).items()):
        color = CAMERA_COLORS_BGR[i % len(CAMERA_COLORS_BGR)]
        cv2.polylines(img, [np.array([px(q) for q in xy], np.int32)], False, color, 2, cv2.LINE_AA)
        cv2.putText(img, name, (8, 18 + 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1, cv2.LINE_AA)
    x, y, yaw = pose
    half_fov = math.radians(camera.hfov_deg) / 2
    for k in cameras:
        heading = yaw + math.radians(CAMERA_YAW_OFFSETS_DEG[k])
        ends = [px((x + 0.7 * math.cos(heading + s * half_fov), y + 0.7 * math.sin(heading + s * half_fov)))
                for s in (-1, 1)]
        overlay = img.copy()
        cv2.fillPoly(overlay, [np.array([px((x, y)), *ends], np.int32)], CAMERA_COLORS_BGR[k])
        img = cv2.addWeighted(overlay, 0.18, img, 0.82, 0)
        cv2.putText(img, str(k), px((x + 0.45 * math.cos(heading), y + 0.45 * math.sin(heading))),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, CAMERA_COLORS_BGR[k], 1, cv2.LINE_AA)
    cv2.circle(img, px((x, y)), max(int(round(0.15 * scale)), 2), (30, 30, 30), 2, cv2.LINE_AA)
    cv2.line(img, px((x, y)), px((x + 0.25 * math.cos(yaw), y + 0.25 * math.sin(yaw))), (0, 0, 230), 2)
    cv2.drawMarker(img, px(goal_xy), (0, 140, 255), cv2.MARKER_STAR, 18, 2)
    return img


def preview_image(rgb: np.ndarray, depth: np.ndarray, map_bgr: np.ndarray, max_depth: float,
                  title: str = "") -> np.ndarray:
    """Stack the omni RGB (top) and the colour-mapped omni depth (below) beside a top-down map."""
    omni_rgb = cv2.cvtColor(to_omni(rgb), cv2.COLOR_RGB2BGR)
    depth_u8 = (255 * (1 - np.clip(to_omni(depth) / max_depth, 0, 1))).astype(np.uint8)
    omni_depth = cv2.applyColorMap(depth_u8, cv2.COLORMAP_VIRIDIS)
    h = map_bgr.shape[0] // 2  # two strips as tall as the map
    width = int(round(omni_rgb.shape[1] * h / omni_rgb.shape[0]))
    rows = []
    for strip, label in ((omni_rgb, "RGB, cameras 0 1 2 3"), (omni_depth, f"depth (bright = near, max {max_depth} m)")):
        strip = cv2.resize(strip, (width, h), interpolation=cv2.INTER_NEAREST)
        for k in range(1, NUM_CAMERAS):
            cv2.line(strip, (k * width // NUM_CAMERAS, 0), (k * width // NUM_CAMERAS, h), (255, 255, 255), 1)
        cv2.rectangle(strip, (0, 0), (8 + 9 * len(label), 22), (0, 0, 0), -1)
        cv2.putText(strip, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(strip)
    left = np.concatenate(rows, axis=0)
    height = max(left.shape[0], map_bgr.shape[0])
    canvas = np.full((height + 24, width + map_bgr.shape[1], 3), 255, np.uint8)
    canvas[24:24 + left.shape[0], :width] = left
    canvas[24:24 + map_bgr.shape[0], width:] = map_bgr
    cv2.putText(canvas, title, (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return canvas


def main(argv=None) -> None:
    parser = OneLineParser(description="Render one layout and write a preview PNG.")
    parser.add_argument("--preview", required=True, help="output PNG path")
    parser.add_argument("--scene", default="lab", help=f"one of {SCENE_NAMES} or proc-<seed>")
    parser.add_argument("--layout-seed", type=int, default=0, help="the layout's seed (obstacles, start, goal)")
    parser.add_argument("--density", type=float, default=None,
                        help=f"footprint density in [{DENSITY_RANGE[0]}, {DENSITY_RANGE[1]}]; None: drawn from the seed")
    parser.add_argument("--goal-mode", default="static", choices=GOAL_MODES, help="static or circling goal")
    parser.add_argument("--width", type=positive(int), default=96, help="pixels per view")
    parser.add_argument("--height", type=positive(int), default=48, help="pixels per view")
    args = parser.parse_args(argv)
    if args.density is not None and not DENSITY_RANGE[0] <= args.density <= DENSITY_RANGE[1]:
        user_error(f"--density {args.density:g} is outside the range the layouts use, "
                   f"[{DENSITY_RANGE[0]}, {DENSITY_RANGE[1]}]")
    camera = CameraModel(width=args.width, height=args.height)
    with user_errors():  # an unknown scene name: the allowed names in one line
        scene = get_scene(args.scene)
    layout = make_layout(args.layout_seed, args.density, args.goal_mode)
    with World(camera) as world:
        world.load(layout, scene)
        rgb, depth = world.render(layout.start)
    title = (f"scene {scene.name} | layout seed {layout.seed} | density {layout.footprint_density:.3f} | "
             f"{layout.num_obstacles} obstacles | goal {layout.goal.mode} | {camera.width}x{camera.height} per view")
    image = preview_image(rgb, depth, top_down_map(layout, layout.start, layout.goal.position(0.0), camera),
                          camera.max_depth, title)
    ok, png = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError("OpenCV could not encode the preview as PNG")
    atomic_write_bytes(args.preview, png.tobytes())
    print(f"wrote {args.preview} ({image.shape[1]}x{image.shape[0]})")


if __name__ == "__main__":
    main()
