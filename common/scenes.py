"""Appearance scenes: how the arena looks, never where anything is.

The paper's claim is about scene transfer (Section IV-B): scenes that share a layout but differ in
appearance. A `Scene` fixes the floor, wall and obstacle textures and the light; it never touches
geometry, so one layout rendered under two scenes gives the same depth and different RGB (a test
checks this). There are named training scenes, named held-out test scenes that no stage trains or
tunes on, and procedural scenes generated from any integer appearance seed (`proc-<seed>`).

Textures are made here with numpy and OpenCV (RGB uint8 images) and written to PNG files only
because PyBullet's `loadTexture` reads files.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

TEXTURE_KINDS = ("solid", "checker", "stripes", "noise", "tiles", "blobs")


@dataclass(frozen=True)
class Texture:
    """A procedural texture: a pattern of two RGB colours (0-255) repeated `repeats` times."""
    kind: str
    color_a: tuple[int, int, int]
    color_b: tuple[int, int, int] = (0, 0, 0)
    repeats: int = 4
    seed: int = 0

    def image(self, size: int = 128) -> np.ndarray:
        """(size, size, 3) uint8 RGB."""
        if self.kind not in TEXTURE_KINDS:
            raise ValueError(f"texture kind {self.kind!r} is not one of {TEXTURE_KINDS}")
        u, v = np.meshgrid(np.arange(size), np.arange(size), indexing="xy")
        cell = size / max(self.repeats, 1)
        rng = np.random.default_rng(self.seed)
        if self.kind == "solid":
            mix = np.zeros((size, size))
        elif self.kind == "checker":
            mix = ((u // cell + v // cell) % 2).astype(float)
        elif self.kind == "stripes":
            mix = ((u // (cell / 2)) % 2).astype(float)
        elif self.kind == "tiles":  # square tiles with grout lines
            mix = (((u % cell) < max(cell * 0.08, 1)) | ((v % cell) < max(cell * 0.08, 1))).astype(float)
        elif self.kind == "noise":  # fine grain, like concrete or carpet
            mix = cv2.GaussianBlur(rng.random((size, size)), (0, 0), 1.0)
            mix = (mix - mix.min()) / (np.ptp(mix) + 1e-9)
        else:  # blobs: large smooth patches, like camouflage or grass
            mix = cv2.GaussianBlur(rng.random((size, size)), (0, 0), size / (2 * self.repeats))
            mix = (mix > np.median(mix)).astype(float)
            mix = cv2.GaussianBlur(mix, (0, 0), 1.5)
        a, b = np.array(self.color_a, float), np.array(self.color_b, float)
        img = a[None, None] * (1 - mix[..., None]) + b[None, None] * mix[..., None]
        return np.clip(img, 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class Scene:
    """The look of the arena: textures and light, passed to PyBullet's TinyRenderer."""
    name: str
    floor: Texture
    wall: Texture
    obstacles: tuple[Texture, ...]  # obstacle i gets obstacles[i % len(obstacles)]
    light_direction: tuple[float, float, float] = (1.0, 1.0, 2.0)
    light_color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.6
    diffuse: float = 0.35
    specular: float = 0.05


TRAIN_SCENES = {
    "lab": Scene(
        "lab", floor=Texture("tiles", (200, 200, 195), (120, 120, 120), repeats=8),
        wall=Texture("solid", (225, 225, 230)),
        obstacles=(Texture("solid", (40, 90, 170)), Texture("stripes", (230, 140, 30), (40, 40, 40), 6)),
        light_direction=(0.5, 0.3, 2.0)),
    "warehouse": Scene(
        "warehouse", floor=Texture("noise", (150, 140, 125), (95, 90, 80), seed=1),
        wall=Texture("stripes", (170, 60, 40), (140, 140, 140), 10),
        obstacles=(Texture("tiles", (160, 120, 70), (90, 60, 30), 3), Texture("solid", (70, 110, 60))),
        light_direction=(-1.0, 0.5, 1.5), light_color=(1.0, 0.95, 0.85)),
    "office": Scene(
        "office", floor=Texture("noise", (70, 80, 110), (40, 45, 70), seed=2),
        wall=Texture("tiles", (235, 230, 210), (190, 180, 160), 4),
        obstacles=(Texture("solid", (200, 200, 200)), Texture("checker", (150, 30, 30), (230, 230, 230), 4)),
        light_direction=(0.0, -1.0, 2.0), ambient=0.7, diffuse=0.25),
    "garden": Scene(
        "garden", floor=Texture("blobs", (70, 130, 50), (110, 160, 70), repeats=6, seed=3),
        wall=Texture("noise", (130, 100, 70), (90, 70, 50), seed=4),
        obstacles=(Texture("blobs", (110, 80, 50), (60, 40, 25), 3, seed=5), Texture("solid", (180, 170, 60))),
        light_direction=(1.0, -0.5, 1.0), light_color=(1.0, 1.0, 0.9), ambient=0.5, diffuse=0.45),
}

# Held out: no stage trains or tunes on these. Their looks are deliberately unlike any training
# scene (dark floors, saturated obstacle colours, low light from another side).
TEST_SCENES = {
    "night": Scene(
        "night", floor=Texture("checker", (30, 30, 45), (60, 60, 80), repeats=10),
        wall=Texture("solid", (50, 40, 70)),
        obstacles=(Texture("stripes", (240, 220, 40), (20, 20, 20), 8), Texture("solid", (220, 60, 160))),
        light_direction=(-0.5, -1.0, 0.8), light_color=(0.8, 0.8, 1.0), ambient=0.45, diffuse=0.5),
    "desert": Scene(
        "desert", floor=Texture("blobs", (210, 180, 120), (180, 140, 90), repeats=4, seed=6),
        wall=Texture("checker", (90, 160, 200), (240, 240, 240), 6),
        obstacles=(Texture("noise", (90, 60, 120), (150, 120, 180), seed=7), Texture("tiles", (30, 140, 130), (10, 60, 60), 4)),
        light_direction=(-1.0, 1.0, 0.7), light_color=(1.0, 0.9, 0.75), ambient=0.55, diffuse=0.45),
}

SCENE_NAMES = tuple(TRAIN_SCENES) + tuple(TEST_SCENES)
PROCEDURAL_PREFIX = "proc-"
# Reserved appearance-seed ranges for procedural scenes, [start, stop). Training stages may draw
# only from the training range and must refuse the evaluation range; evaluation draws its held-out
# appearances from the evaluation range and refuses the training range. Seeds >= 1_000_000 are the
# user's own (neither rule applies to them).
APPEARANCE_SEED_RANGES = {"train": (0, 500_000), "eval": (500_000, 1_000_000)}


@lru_cache(maxsize=4096)  # a Scene is immutable; a recording names each of its pool's looks every episode
def procedural_scene(appearance_seed: int) -> Scene:
    """A random look from an integer seed: random texture kinds, colours and light direction."""
    rng = np.random.default_rng([appearance_seed, 7919])

    def texture() -> Texture:
        kind = str(rng.choice(TEXTURE_KINDS))
        a, b = rng.integers(0, 256, 3), rng.integers(0, 256, 3)
        return Texture(kind, tuple(int(x) for x in a), tuple(int(x) for x in b),
                       repeats=int(rng.integers(2, 11)), seed=int(rng.integers(1 << 31)))

    azimuth, elevation = rng.uniform(-np.pi, np.pi), rng.uniform(0.3, 1.3)
    light = (np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation), np.sin(elevation))
    ambient = float(rng.uniform(0.4, 0.75))
    return Scene(f"{PROCEDURAL_PREFIX}{appearance_seed}", floor=texture(), wall=texture(),
                 obstacles=(texture(), texture(), texture()),
                 light_direction=tuple(float(x) for x in light),
                 light_color=tuple(float(x) for x in rng.uniform(0.75, 1.0, 3)),
                 ambient=ambient, diffuse=float(min(0.95 - ambient, rng.uniform(0.2, 0.5))),
                 specular=0.05)


def get_scene(name: str) -> Scene:
    """A scene by name: one of SCENE_NAMES, or 'proc-<integer seed>'."""
    if name in TRAIN_SCENES:
        return TRAIN_SCENES[name]
    if name in TEST_SCENES:
        return TEST_SCENES[name]
    if isinstance(name, str) and name.startswith(PROCEDURAL_PREFIX):
        seed = name[len(PROCEDURAL_PREFIX):]
        if seed.lstrip("-").isdigit():
            return procedural_scene(int(seed))
    raise ValueError(f"unknown scene {name!r}; allowed: training scenes {list(TRAIN_SCENES)}, "
                     f"held-out test scenes {list(TEST_SCENES)}, or '{PROCEDURAL_PREFIX}<integer seed>'")


def appearance_seed(name: str) -> int | None:
    """The appearance seed of 'proc-<seed>', or None for a named scene."""
    if name.startswith(PROCEDURAL_PREFIX) and name[len(PROCEDURAL_PREFIX):].lstrip("-").isdigit():
        return int(name[len(PROCEDURAL_PREFIX):])
    return None


def appearance_range(seed: int) -> str | None:
    """'train' or 'eval' when a procedural appearance seed lies in a reserved range, else None."""
    return next((k for k, (lo, hi) in APPEARANCE_SEED_RANGES.items() if lo <= seed < hi), None)


def check_training_scene(name: str) -> str:
    """A scene a training stage may render: a named training scene or 'proc-<seed>' outside the
    evaluation range. Raises ValueError naming the value and the rule otherwise."""
    get_scene(name)
    seed = appearance_seed(name)
    if name in TEST_SCENES or (seed is not None and appearance_range(seed) == "eval"):
        lo, hi = APPEARANCE_SEED_RANGES["eval"]
        raise ValueError(f"scene {name!r} is held out for evaluation (the named test scenes {list(TEST_SCENES)} and "
                         f"proc-<seed> for seeds in [{lo}, {hi})); training stages may not render it")
    return name


def held_out_appearances(count: int, extra_seeds=()) -> list[str]:
    """The evaluation's procedural held-out appearances: the first `count` seeds of the evaluation
    range, then the user's own `extra_seeds` (which must not lie in the training range)."""
    for seed in extra_seeds:
        if appearance_range(seed) == "train":
            lo, hi = APPEARANCE_SEED_RANGES["train"]
            raise ValueError(f"appearance seed {seed} lies in the reserved training range [{lo}, {hi}); held-out "
                             f"appearances must come from [{hi}, 1000000) (the evaluation range) or be >= 1000000")
    start = APPEARANCE_SEED_RANGES["eval"][0]
    seeds = list(range(start, start + count)) + [s for s in extra_seeds if not start <= s < start + count]
    return [f"{PROCEDURAL_PREFIX}{s}" for s in seeds]


# The held-out verdict's sample of looks (evaluate.py --held-out-looks): procedural seeds from here on,
# a part of the evaluation range that no evaluation drew from before the look became the unit
# (every earlier comparison saw proc-500000 ... proc-500005; docs/experiments/unit_of_appearance.md).
HELD_OUT_LOOK_START = 600_000


def held_out_looks(count: int) -> list[str]:
    """The first `count` looks of the verdict's sample: proc-600000, proc-600001, ..."""
    hi = APPEARANCE_SEED_RANGES["eval"][1]
    if not 0 <= count <= hi - HELD_OUT_LOOK_START:
        raise ValueError(f"{count} held-out looks: the sample holds at most {hi - HELD_OUT_LOOK_START} "
                         f"(seeds [{HELD_OUT_LOOK_START}, {hi}))")
    return [f"{PROCEDURAL_PREFIX}{HELD_OUT_LOOK_START + i}" for i in range(count)]


def _luminance(rgb: np.ndarray) -> np.ndarray:
    """Rec. 601 luma of RGB values in [0, 255] (..., 3) -> (...) in [0, 1]."""
    return (np.asarray(rgb, np.float64) @ np.array([0.299, 0.587, 0.114])) / 255


def appearance_properties(scene: Scene, size: int = 64) -> dict:
    """What a look is made of, from its textures and light (not from renders): brightness of the floor,
    the obstacles and the wall (mean luma, 0-1), the floor-obstacle brightness contrast and colour
    distance, the floor pattern's own contrast (luma SD), the floor colour's saturation, and the light
    on the floor (ambient + diffuse x the sun's elevation). Hue is left out: it is circular, and a rank
    correlation with it would depend on where the circle is cut."""
    floor, wall = scene.floor.image(size), scene.wall.image(size)
    obstacles = [t.image(size) for t in scene.obstacles]
    floor_rgb = floor.reshape(-1, 3).mean(axis=0)
    obstacle_rgb = np.array([o.reshape(-1, 3).mean(axis=0) for o in obstacles])  # (O, 3)
    light = np.asarray(scene.light_direction, np.float64)
    sun = max(0.0, light[2] / np.linalg.norm(light))
    return {"floor_brightness": float(_luminance(floor_rgb)),
            "obstacle_brightness": float(_luminance(obstacle_rgb).mean()),
            "wall_brightness": float(_luminance(wall.reshape(-1, 3).mean(axis=0))),
            "floor_obstacle_contrast": float(np.abs(_luminance(obstacle_rgb) - _luminance(floor_rgb)).mean()),
            "floor_obstacle_colour_distance": float(np.linalg.norm(obstacle_rgb - floor_rgb, axis=1).mean() / 255),
            "floor_pattern_contrast": float(_luminance(floor.reshape(-1, 3).astype(np.float64)).std()),
            "floor_saturation": float((floor_rgb.max() - floor_rgb.min()) / max(floor_rgb.max(), 1e-9)),
            "light_on_floor": float((scene.ambient + scene.diffuse * sun) * np.mean(scene.light_color))}


# ----------------------------------------------------------------------------------------------
# Training appearance pools and paired rendering (collect_expert.py --train-appearances,
# --appearances-per-episode; the student's DAgger rounds render the same way).
# ----------------------------------------------------------------------------------------------
# Procedural appearances a pool may hold come from [0, VALIDATION_APPEARANCE_START) of the training
# range; the rest of the training range is kept for choosing recipes (never trained on, never held out).
VALIDATION_APPEARANCE_START = 400_000
POOL_SPEC_HELP = ("'named' (the four training scenes), 'named:N' (the first N of them), 'named+proc:N' (them and "
                  f"proc-0 ... proc-<N-1>), or a comma-separated list of training scenes and proc-<seed> with seed "
                  f"in [0, {VALIDATION_APPEARANCE_START})")


def appearance_pool(spec: str) -> list[str]:
    """The training appearances a spec names, in order (see POOL_SPEC_HELP); ValueError naming the
    spec and the rule otherwise."""
    named = list(TRAIN_SCENES)
    if spec == "named":
        return named
    if spec.startswith("named:") and spec[6:].isdigit() and 1 <= int(spec[6:]) <= len(named):
        return named[:int(spec[6:])]
    if spec.startswith("named+proc:") and spec[11:].isdigit() and 1 <= int(spec[11:]) <= VALIDATION_APPEARANCE_START:
        return named + [f"{PROCEDURAL_PREFIX}{s}" for s in range(int(spec[11:]))]
    if "," in spec or spec in SCENE_NAMES or spec.startswith(PROCEDURAL_PREFIX):
        pool = [s.strip() for s in spec.split(",") if s.strip()]
        for name in pool:
            check_training_scene(name)
            seed = appearance_seed(name)
            if seed is not None and not 0 <= seed < VALIDATION_APPEARANCE_START:
                raise ValueError(f"appearance {name!r} in {spec!r} lies outside the training pool range "
                                 f"[0, {VALIDATION_APPEARANCE_START}) of procedural seeds")
        if len(set(pool)) != len(pool):
            raise ValueError(f"appearance pool {spec!r} names an appearance twice")
        return pool
    raise ValueError(f"appearance pool {spec!r} is not understood; allowed: {POOL_SPEC_HELP}")


def episode_appearances(pool: list[str], index: int, count: int) -> list[str]:
    """The `count` distinct appearances episode `index` is rendered in: pool[index % len(pool)] first
    (so that count = 1 over the named scenes is the original one-scene-per-layout recording), then
    count - 1 others drawn without replacement by a generator seeded with the index: a pure function."""
    if not 1 <= count <= len(pool):
        raise ValueError(f"{count} appearances per episode from a pool of {len(pool)} ({pool}): must be in "
                         f"[1, {len(pool)}]")
    first = index % len(pool)
    others = [i for i in range(len(pool)) if i != first]
    extra = np.random.default_rng([index, 7349]).choice(others, count - 1, replace=False) if count > 1 else []
    return [pool[first]] + [pool[int(i)] for i in extra]


def validation_appearances(count: int) -> list[str]:
    """Procedural appearances from the top of the training range that no pool may hold: new looks for
    choosing a recipe without touching the held-out evaluation appearances."""
    return [f"{PROCEDURAL_PREFIX}{VALIDATION_APPEARANCE_START + i}" for i in range(count)]
