"""Layouts, exact collisions and range scans, checked against PyBullet's own collision queries."""
import numpy as np
import pybullet as p
import pytest

from common.geometry import (ARENA_HALF, BOX_HALF_EXTENT_RANGE, CYLINDER_RADIUS_RANGE,
                             DENSITY_RANGE, DENSITY_TOLERANCE, check_in_arena, collision,
                             free_grid, grid_path, make_layout, obstacle_clearance, ray_cast,
                             solvability_clearance, wall_clearance)
from common.world import World

ROBOT_RADIUS = 0.15


def test_layout_is_a_pure_function_of_its_seed():
    a, b = make_layout(7, 0.12), make_layout(7, 0.12)
    np.testing.assert_array_equal(a.cylinders, b.cylinders)
    np.testing.assert_array_equal(a.boxes, b.boxes)
    np.testing.assert_array_equal(a.start, b.start)
    assert a.goal == b.goal
    c = make_layout(8, 0.12)
    assert not np.array_equal(a.start, c.start)


@pytest.mark.parametrize("goal_mode", ["static", "circle"])
def test_density_is_drawn_in_range_and_placed(goal_mode):
    for seed in range(25):
        layout = make_layout(seed, goal_mode=goal_mode)
        assert DENSITY_RANGE[0] <= layout.density <= DENSITY_RANGE[1]
        assert layout.density - DENSITY_TOLERANCE <= layout.footprint_density <= layout.density + 1e-9
    for density in DENSITY_RANGE:
        assert make_layout(3, density, goal_mode).footprint_density == pytest.approx(density, abs=DENSITY_TOLERANCE)
    kinds = np.array([(len(l.cylinders) > 0, len(l.boxes) > 0) for l in map(make_layout, range(10))])
    assert kinds.all(axis=1).any(), "layouts should mix cylinders and boxes"


def test_obstacles_are_inside_disjoint_and_sized():
    for seed in range(20):
        layout = make_layout(seed, 0.2)
        bounds = [(c[:2], c[2]) for c in layout.cylinders] + [(b[:2], np.hypot(b[2], b[3])) for b in layout.boxes]
        for i, (xy, r) in enumerate(bounds):
            assert np.all(np.abs(xy) + r <= ARENA_HALF + 1e-9)
            for xy2, r2 in bounds[i + 1:]:
                assert np.linalg.norm(xy - xy2) >= r + r2  # bounding circles apart: footprints too
        assert np.all(layout.cylinders[:, 2] <= CYLINDER_RADIUS_RANGE[1])
        assert np.all(layout.boxes[:, 2:4] <= BOX_HALF_EXTENT_RANGE[1])


@pytest.mark.parametrize("goal_mode", ["static", "circle"])
def test_every_layout_is_solvable_by_a_collision_free_path(goal_mode):
    """The grid path that proves solvability, sampled every centimetre, never touches anything."""
    for seed in range(15):
        layout = make_layout(seed, [0.05, 0.12, 0.2][seed % 3], goal_mode)
        start, goal = layout.start[:2], layout.goal.position(0.0)
        assert collision(start, layout, ROBOT_RADIUS) is None
        assert obstacle_clearance(goal[None], layout)[0] > ROBOT_RADIUS
        path = grid_path(free_grid(layout, solvability_clearance(ROBOT_RADIUS)), start, goal)
        assert path is not None
        path = np.concatenate([start[None], path, goal[None]])
        for a, b in zip(path[:-1], path[1:]):
            n = max(int(np.linalg.norm(b - a) / 0.01), 1)
            points = a + np.linspace(0, 1, n + 1)[:, None] * (b - a)
            assert np.all(obstacle_clearance(points, layout) >= ROBOT_RADIUS)
            assert np.all(wall_clearance(points) >= ROBOT_RADIUS)


def test_grid_path_reports_unreachable_goals():
    free = np.ones((80, 80), bool)
    free[:, 40] = False  # a wall across the arena at y = 0 (free is indexed [ix, iy])
    assert grid_path(free, (0.0, -1.0), (0.0, 1.0)) is None
    assert grid_path(free, (0.0, -1.0), (0.5, -1.5)) is not None


def test_connected_agrees_with_the_grid_search_on_random_grids():
    """make_layout's flood fill against grid_path's breadth-first search (8 neighbours, no corner cutting):
    random grids near the percolation threshold, where corners and narrow gaps decide, and real layouts."""
    from common.geometry import connected
    rng = np.random.default_rng(0)
    centers = np.linspace(-1.975, 1.975, 80)
    verdicts = []
    for trial in range(300):
        free = rng.random((80, 80)) < rng.uniform(0.45, 0.75)
        a, b = rng.integers(0, 80, (2, 2))
        start, goal = (centers[a[0]], centers[a[1]]), (centers[b[0]], centers[b[1]])
        expected = grid_path(free, start, goal) is not None
        verdicts.append(expected)
        assert connected(free, start, goal) == expected, trial
    for seed in range(20):
        layout = make_layout(seed, 0.2, "static")
        free = free_grid(layout, solvability_clearance(ROBOT_RADIUS) + 0.1 * (seed % 3))
        for start in rng.uniform(-1.9, 1.9, (5, 2)):
            expected = grid_path(free, start, layout.goal.position(0.0)) is not None
            verdicts.append(expected)
            assert connected(free, start, layout.goal.position(0.0)) == expected
    assert 0.1 < np.mean(verdicts) < 0.9  # both answers occur, often


def test_free_grid_equals_the_clearance_of_every_cell():
    """free_grid measures each obstacle only near it: the same cells as obstacle_clearance on the whole grid."""
    from common.geometry import grid_centers
    c = grid_centers()
    xx, yy = np.meshgrid(c, c, indexing="ij")
    points = np.stack([xx.ravel(), yy.ravel()], axis=-1)
    blocked = []
    for seed in range(40):
        layout = make_layout(seed, [0.05, 0.12, 0.2][seed % 3], ("static", "circle")[seed % 2])
        for clearance in (0.0, 0.16, 0.2, 0.27, solvability_clearance(ROBOT_RADIUS), 0.6):
            reference = ((obstacle_clearance(points, layout) >= clearance)
                         & (wall_clearance(points) >= clearance)).reshape(len(c), len(c))
            free = free_grid(layout, clearance)
            assert np.array_equal(free, reference), (seed, clearance)
            blocked.append(1 - free.mean())
    assert min(blocked) > 0.02 and np.median(blocked) < 0.8  # obstacles matter, and many cells stay free


def test_circling_goal_moves_on_its_circle_and_keeps_clear():
    for seed in range(10):
        layout = make_layout(seed, 0.15, "circle")
        goal = layout.goal
        assert goal.mode == "circle" and goal.radius > 0 and goal.angular_speed != 0
        times = np.linspace(0, 2 * np.pi / abs(goal.angular_speed), 200)
        path = np.array([goal.position(t) for t in times])
        np.testing.assert_allclose(np.linalg.norm(path - goal.center, axis=1), goal.radius, atol=1e-12)
        np.testing.assert_allclose(path[0], path[-1], atol=1e-9)  # one full period
        speed = np.linalg.norm(goal.velocity(times[3]))
        assert speed == pytest.approx(goal.radius * abs(goal.angular_speed))
        finite_difference = (goal.position(times[3] + 1e-6) - goal.position(times[3])) / 1e-6
        np.testing.assert_allclose(goal.velocity(times[3]), finite_difference, atol=1e-5)
        assert np.all(obstacle_clearance(path, layout) > ROBOT_RADIUS)
        assert np.all(wall_clearance(path) > ROBOT_RADIUS)
    assert make_layout(0, 0.1, "static").goal.mode == "static"


def _pybullet_robot(world, radius=ROBOT_RADIUS):
    shape = p.createCollisionShape(p.GEOM_CYLINDER, radius=radius, height=0.3, physicsClientId=world.client)
    return p.createMultiBody(0, shape, -1, [0, 0, 0.15], physicsClientId=world.client)


def test_analytic_collision_agrees_with_pybullet_near_obstacles():
    """4000 poses near obstacle surfaces and walls: the disc's analytic clearance equals Bullet's
    closest-point distance (convex GJK/EPA on the exact primitive shapes) within 1 mm, and the
    collision verdicts agree wherever the robot is more than 1 mm from touching."""
    rng = np.random.default_rng(0)
    checked, worst = 0, 0.0
    with World() as world:
        robot = _pybullet_robot(world)
        for seed in range(4):
            layout = make_layout(seed, 0.2)
            world.load(layout, "lab")
            bodies = world.obstacle_ids + world._wall_ids
            centres = np.concatenate([layout.cylinders[:, :2], layout.boxes[:, :2]])
            for _ in range(1000):
                if rng.random() < 0.15:  # near a wall
                    xy = rng.uniform(-ARENA_HALF, ARENA_HALF, 2)
                    xy[rng.integers(2)] = rng.choice([-1, 1]) * (ARENA_HALF - rng.uniform(0.0, 0.3))
                else:  # near an obstacle
                    xy = centres[rng.integers(len(centres))] + rng.uniform(-0.8, 0.8, 2)
                    xy = np.clip(xy, -ARENA_HALF + 0.01, ARENA_HALF - 0.01)
                p.resetBasePositionAndOrientation(robot, [xy[0], xy[1], 0.15], [0, 0, 0, 1],
                                                  physicsClientId=world.client)
                bullet = min((pt[8] for b in bodies for pt in p.getClosestPoints(
                    robot, b, 1.0, physicsClientId=world.client)), default=1.0)
                analytic = min(obstacle_clearance(xy[None], layout)[0], wall_clearance(xy[None])[0]) - ROBOT_RADIUS
                if -0.01 < analytic < 0.9:  # Bullet's penetration depth is approximate deeper in
                    worst = max(worst, abs(bullet - analytic))
                if abs(analytic) > 1e-3:
                    assert (collision(xy, layout, ROBOT_RADIUS) is not None) == (bullet < 0), (xy, bullet)
                checked += 1
    assert checked == 4000 and worst < 1e-3


def test_range_scan_agrees_with_pybullet_ray_casts():
    """Analytic ray casts equal Bullet's, measured along the surface normal, within 1.5 mm.
    Bullet's convex ray cast on cylinders stops up to ~1 mm outside the true surface (measured;
    boxes and walls agree to 1e-12 m), and a hit at incidence angle theta turns that offset into
    offset / cos(theta) along the ray, hence the comparison along the normal. A ray that grazes a
    surface can hit in one and miss in the other; such rays (those whose hit moves by > 5 mm when
    the origin shifts 1 mm sideways) are skipped, and must be few."""
    rng = np.random.default_rng(1)
    compared = grazing = 0
    with World() as world:
        for seed in range(3):
            layout = make_layout(seed, 0.15)
            world.load(layout, "lab")
            for _ in range(20):
                origin = rng.uniform(-1.9, 1.9, 2)
                if obstacle_clearance(origin[None], layout)[0] <= 0.01:
                    continue
                angles = rng.uniform(-np.pi, np.pi, 64)
                dirs = np.stack([np.cos(angles), np.sin(angles)], -1)
                hits = p.rayTestBatch([[*origin, 0.1]] * 64, [[*(origin + 10 * d), 0.1] for d in dirs],
                                      physicsClientId=world.client)
                for d, angle, hit in zip(dirs, angles, hits):
                    analytic = ray_cast(origin, [angle], layout, 10.0)[0]
                    side = 1e-3 * np.array([-d[1], d[0]])
                    shifted = [ray_cast(origin + s, [angle], layout, 10.0)[0] for s in (side, -side)]
                    if max(abs(t - analytic) for t in shifted) > 5e-3:
                        grazing += 1
                        continue
                    expected, normal = hit[2] * 10, np.array(hit[4][:2])
                    assert abs(analytic - expected) * abs(d @ normal) < 1.5e-3, (origin, angle, analytic, expected)
                    assert abs(analytic - expected) < 0.02
                    compared += 1
    assert compared > 2000 and grazing < 0.05 * compared  # ~2% measured: rays within 1 mm of a silhouette


def test_bad_inputs_name_the_value():
    with pytest.raises(ValueError, match="0.3"):
        make_layout(0, density=0.3)
    with pytest.raises(ValueError, match="0.01"):
        make_layout(0, density=0.01)
    with pytest.raises(ValueError, match="spiral"):
        make_layout(0, goal_mode="spiral")
    with pytest.raises(ValueError, match="2.500"):
        check_in_arena((2.5, 0.0))
    with pytest.raises(ValueError, match="nan"):
        check_in_arena((float("nan"), 0.0))


def test_vectorized_cells_and_line_of_sight_match_the_point_by_point_reference():
    from common.expert import PlannerExpert
    from common.geometry import ARENA_HALF, GRID_RESOLUTION, free_grid, make_layout, point_to_cell, points_to_cells
    rng = np.random.default_rng(0)
    xy = rng.uniform(-ARENA_HALF - 0.3, ARENA_HALF + 0.3, (500, 2))  # some outside: clipped to the grid
    n = int(round(2 * ARENA_HALF / GRID_RESOLUTION))
    reference = [(min(max(int(np.floor((x + ARENA_HALF) / GRID_RESOLUTION)), 0), n - 1),
                  min(max(int(np.floor((y + ARENA_HALF) / GRID_RESOLUTION)), 0), n - 1)) for x, y in xy]
    ix, iy = points_to_cells(xy)
    assert list(zip(ix.tolist(), iy.tolist())) == reference == [point_to_cell(p) for p in xy]
    planner, layout = PlannerExpert(), make_layout(5, 0.2, "static")
    free = free_grid(layout, 0.2)
    verdicts = []
    for a, b in rng.uniform(-ARENA_HALF, ARENA_HALF, (300, 2, 2)):
        steps = max(int(np.linalg.norm(b - a) / (GRID_RESOLUTION / 2)), 1)
        cells = [point_to_cell(a + t * (b - a)) for t in np.linspace(0, 1, steps + 1)]
        expected = all(free[c] for c in cells if c != point_to_cell(a))  # the segment's cells, one by one
        verdicts.append(expected)
        assert planner._line_of_sight(free, a, b) == expected
    assert 0 < sum(verdicts) < len(verdicts)  # both answers occur
