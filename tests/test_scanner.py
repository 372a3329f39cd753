"""Tests of sim_device.scanner: ray casting, the nearest-point rule, REP 117 values, noise."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from ebsm.geometry import ScanGrid, azimuth_elevation
from ebsm.scan import Scan
from sim_device.scanner import Scanner, body_from_world, world_from_body
from sim_device.world import Box, Obstacle, Point, Segment, Sphere, World

LIDAR = ScanGrid.from_fov(270.0, 1081)
RING = ScanGrid.from_fov(360.0, 360)


def ranges(
    world: World, position: tuple, yaw: float = 0.0, grid: ScanGrid = LIDAR, **kw
) -> np.ndarray:
    """Flat ranges (m) of one noise-free scan."""
    return Scanner(grid, **kw).scan(world, 0.0, position, yaw).ranges_m.reshape(-1)


def beam_at(grid: ScanGrid, az_deg: float, el_deg: float = 0.0) -> int:
    """Flat index of the beam whose sector holds the bearing (degrees)."""
    return int(grid.beam_index(math.radians(az_deg), math.radians(el_deg)))


# --- hand-worked geometry -----------------------------------------------------------------


def test_wall_head_on_gives_2_over_cos() -> None:
    grid = ScanGrid.from_fov(90.0, 91)
    w = World((Segment((2.0, -10.0), (2.0, 10.0)),), dims=2)
    r = ranges(w, (0.0, 0.0), grid=grid)
    assert r[45] == pytest.approx(2.0, abs=1e-12)
    np.testing.assert_allclose(r, 2.0 / np.cos(grid.azimuth_rad), rtol=1e-12)


def test_wall_beams_past_its_end_and_behind_see_nothing() -> None:
    w = World((Segment((2.0, -10.0), (2.0, 10.0)),), dims=2)
    r = ranges(w, (0.0, 0.0))
    az = LIDAR.azimuth_rad
    reaches = np.abs(2.0 * np.tan(az)) <= 10.0
    ahead = np.abs(az) < math.pi / 2
    np.testing.assert_allclose(r[ahead & reaches], 2.0 / np.cos(az[ahead & reaches]), rtol=1e-12)
    assert np.all(np.isposinf(r[~(ahead & reaches)]))


def test_wall_in_3d_is_vertical_and_infinitely_high() -> None:
    grid = ScanGrid.from_fov(60.0, 61, rows=5, fov_el_deg=80.0)
    w = World((Segment((2.0, -10.0, 0.0), (2.0, 10.0, 0.0)),))
    r = ranges(w, (0.0, 0.0, 5.0), grid=grid).reshape(grid.shape)
    theta, phi = np.meshgrid(grid.azimuth_rad, grid.elevation_rad)
    np.testing.assert_allclose(r, 2.0 / (np.cos(theta) * np.cos(phi)), rtol=1e-12)


def test_sphere_on_the_centre_beam() -> None:
    w = World((Sphere((3.0, 0.0), 0.5),), dims=2)
    r = ranges(w, (0.0, 0.0))
    assert r[540] == pytest.approx(2.5, abs=1e-12)
    assert r.min() == pytest.approx(2.5, abs=1e-12)
    half_angle = math.asin(0.5 / 3.0)
    misses = np.abs(LIDAR.azimuth_rad) > half_angle + LIDAR.azimuth_step_rad
    assert np.all(np.isposinf(r[misses]))
    hits = np.abs(LIDAR.azimuth_rad) < half_angle
    assert np.all(np.isfinite(r[hits]))


def test_sphere_in_3d_on_the_centre_beam() -> None:
    grid = ScanGrid.from_fov(90.0, 91, rows=7, fov_el_deg=60.0)
    w = World((Sphere((3.0, 0.0, 0.0), 0.5),))
    r = ranges(w, (0.0, 0.0, 0.0), grid=grid)
    assert r[beam_at(grid, 0.0, 0.0)] == pytest.approx(2.5, abs=1e-12)
    assert r.min() == pytest.approx(2.5, abs=1e-12)


@pytest.mark.parametrize(("grid", "centre_deg"), [(RING, 10.0), (LIDAR, 10.0)])
def test_point_seen_by_exactly_the_beam_holding_its_bearing(
    grid: ScanGrid, centre_deg: float
) -> None:
    b = math.radians(10.1)
    w = World((Point((4.0 * math.cos(b), 4.0 * math.sin(b))),), dims=2)
    r = ranges(w, (0.0, 0.0), grid=grid)
    k = int(np.argmin(np.abs(grid.azimuth_rad - math.radians(centre_deg))))
    assert r[k] == pytest.approx(4.0, abs=1e-12)
    assert np.count_nonzero(np.isfinite(r)) == 1


def test_point_behind_a_270_degree_scanner_is_not_seen() -> None:
    w = World((Point((-4.0, 0.0)),), dims=2)
    assert np.all(np.isposinf(ranges(w, (0.0, 0.0))))


def test_point_straight_behind_a_360_degree_scanner() -> None:
    w = World((Point((-4.0, 0.0)),), dims=2)
    r = ranges(w, (0.0, 0.0), grid=RING)
    assert r[0] == pytest.approx(4.0)
    assert np.count_nonzero(np.isfinite(r)) == 1


def test_yaw_180_turns_the_world_origin_to_body_azimuth_0() -> None:
    for obstacle, expected in ((Point((0.0, 0.0)), 3.0), (Sphere((0.0, 0.0), 0.5), 2.5)):
        w = World((obstacle,), dims=2)
        r = ranges(w, (3.0, 0.0), yaw=math.pi)
        assert r[540] == pytest.approx(expected, abs=1e-12)
        assert r.min() == pytest.approx(expected, abs=1e-12)


def test_yaw_90_sees_world_y_straight_ahead() -> None:
    w = World((Segment((-10.0, 5.0), (10.0, 5.0)),), dims=2)
    r = ranges(w, (0.0, 1.0), yaw=math.pi / 2)
    assert r[540] == pytest.approx(4.0, abs=1e-12)
    assert r.min() == pytest.approx(4.0, abs=1e-12)


def test_box_overhead_is_seen_only_by_a_3d_grid() -> None:
    w = World((Box((2.0, -1.0, 1.0), (3.0, 1.0, 2.0)),))
    assert np.all(np.isposinf(ranges(w, (0.0, 0.0, 0.0))))
    grid = ScanGrid.from_fov(360.0, 180, rows=16, fov_el_deg=60.0)
    r = ranges(w, (0.0, 0.0, 0.0), grid=grid)
    assert r.min() == pytest.approx(math.sqrt(5.0), abs=1e-12)
    nearest = r.argmin()
    assert nearest == beam_at(grid, 0.0, math.degrees(math.atan2(1.0, 2.0)))


def test_box_face_slab_method() -> None:
    w = World((Box((2.0, -1.0), (3.0, 1.0)),), dims=2)
    r = ranges(w, (0.0, 0.0), grid=ScanGrid.from_fov(40.0, 41))
    az = ScanGrid.from_fov(40.0, 41).azimuth_rad
    front = np.abs(2.0 * np.tan(az)) <= 1.0
    np.testing.assert_allclose(r[front], 2.0 / np.cos(az[front]), rtol=1e-12)
    assert np.all(np.isposinf(r[~front]))


def test_planar_scanner_cuts_a_sphere_at_its_height() -> None:
    w = World((Sphere((3.0, 0.0, 0.6), 1.0),))
    r = ranges(w, (0.0, 0.0, 0.0))
    assert r[540] == pytest.approx(3.0 - 0.8, abs=1e-12)
    assert r.min() == pytest.approx(2.2, abs=1e-12)
    assert np.all(np.isposinf(ranges(World((Sphere((3.0, 0.0, 1.5), 1.0),)), (0.0, 0.0, 0.0))))


def test_planar_scanner_sees_points_only_in_its_plane() -> None:
    assert np.isfinite(ranges(World((Point((3.0, 1.0, 0.5)),)), (0.0, 0.0, 0.5))).sum() == 1
    assert np.isfinite(ranges(World((Point((3.0, 1.0, 0.6)),)), (0.0, 0.0, 0.5))).sum() == 0


def test_planar_scanner_sees_walls_at_any_height() -> None:
    w = World((Segment((2.0, -1.0, 0.0), (2.0, 1.0, 0.0)),))
    assert ranges(w, (0.0, 0.0, 40.0))[540] == pytest.approx(2.0)


def test_nearest_point_rule_shows_a_sphere_between_beams() -> None:
    grid = ScanGrid.from_fov(90.0, 10)
    w = World((Sphere((10.0, 0.0), 0.05),), dims=2)
    r = ranges(w, (0.0, 0.0), grid=grid)
    assert r.min() == pytest.approx(9.95, abs=1e-12)
    assert np.count_nonzero(np.isfinite(r)) == 1


def test_nearest_obstacle_wins_the_beam() -> None:
    w = World((Sphere((6.0, 0.0), 0.5), Box((2.0, -0.1), (2.5, 0.1)), Point((8.0, 0.0))), dims=2)
    assert ranges(w, (0.0, 0.0))[540] == pytest.approx(2.0)


def test_empty_world_is_all_free() -> None:
    r = ranges(World(dims=2), (0.0, 0.0))
    assert r.shape == (1081,) and np.all(np.isposinf(r))


# --- REP 117 limits and noise -------------------------------------------------------------


def test_ranges_beyond_range_max_are_inf() -> None:
    w = World((Sphere((40.0, 0.0), 0.5), Point((0.0, 31.0))), dims=2)
    assert np.all(np.isposinf(ranges(w, (0.0, 0.0))))
    near = ranges(w, (0.0, 0.0), range_max_m=50.0)
    assert near[540] == pytest.approx(39.5)


def test_ranges_below_range_min_are_minus_inf() -> None:
    w = World((Point((0.05, 0.0)), Sphere((0.0, 3.0), 0.5)), dims=2)
    r = ranges(w, (0.0, 0.0), range_min_m=0.1)
    assert np.isneginf(r[540])
    assert np.count_nonzero(np.isneginf(r)) == 1
    assert r[beam_at(LIDAR, 90.0)] == pytest.approx(2.5)


@pytest.mark.parametrize(
    ("obstacle", "position"),
    [
        (Box((-1.0, -1.0), (1.0, 1.0)), (0.0, 0.0)),
        (Sphere((0.0, 0.0), 1.0), (0.3, 0.3)),
        (Box((-1.0, -1.0), (1.0, 1.0)), (1.0, 0.0)),
    ],
)
def test_inside_a_solid_every_beam_is_minus_inf(obstacle: Obstacle, position: tuple) -> None:
    w = World((obstacle, Point((5.0, 0.0))), dims=2)
    r = ranges(w, position, noise_std_m=0.1)
    assert np.all(np.isneginf(r))


def test_inside_a_box_with_a_3d_grid() -> None:
    grid = ScanGrid.from_fov(360.0, 36, rows=4, fov_el_deg=40.0)
    w = World((Box((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)),))
    assert np.all(np.isneginf(ranges(w, (0.0, 0.0, 0.5), grid=grid)))


def test_scan_carries_grid_shape_and_limits() -> None:
    grid = ScanGrid.from_fov(360.0, 72, rows=3, fov_el_deg=20.0)
    s = Scanner(grid, range_min_m=0.2, range_max_m=12.0).scan(World(), 0.0, (0, 0, 0), 0.0)
    assert isinstance(s, Scan)
    assert s.ranges_m.shape == (3, 72)
    assert (s.range_min_m, s.range_max_m) == (0.2, 12.0)


def test_noise_is_deterministic_per_seed_and_only_on_finite_ranges() -> None:
    w = World((Segment((2.0, -3.0), (2.0, 3.0)),), dims=2)

    def run(seed: int) -> np.ndarray:
        sc = Scanner(LIDAR, noise_std_m=0.05, seed=seed)
        return np.stack([sc.scan(w, 0.0, (0.0, 0.0), 0.0).ranges_m for _ in range(3)])

    a, b, c = run(7), run(7), run(8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert not np.array_equal(a[0], a[1])
    clean = ranges(w, (0.0, 0.0))
    finite = np.isfinite(clean)
    np.testing.assert_array_equal(np.isposinf(a[0].reshape(-1)), ~finite)
    error = a[0].reshape(-1)[finite] - clean[finite]
    assert 0.03 < error.std() < 0.07
    assert abs(error.mean()) < 0.02


def test_noise_is_clipped_at_zero() -> None:
    w = World((Segment((0.01, -3.0), (0.01, 3.0)),), dims=2)
    r = Scanner(LIDAR, noise_std_m=1.0, seed=1).scan(w, 0.0, (0.0, 0.0), 0.0).ranges_m
    finite = r[np.isfinite(r)]
    assert finite.min() == 0.0
    assert np.count_nonzero(finite == 0.0) > 10


def test_moving_obstacle_in_the_scan() -> None:
    w = World((Point((5.0, 0.0), velocity=(-1.0, 0.0), move_after=2.0),), dims=2)
    sc = Scanner(LIDAR)
    assert sc.scan(w, 1.0, (0.0, 0.0), 0.0).ranges_m[0, 540] == pytest.approx(5.0)
    assert sc.scan(w, 3.5, (0.0, 0.0), 0.0).ranges_m[0, 540] == pytest.approx(3.5)


def test_scanner_checks_its_limits() -> None:
    with pytest.raises(ValueError, match="range_min_m"):
        Scanner(LIDAR, range_min_m=-1.0)
    with pytest.raises(ValueError, match="range_max_m"):
        Scanner(LIDAR, range_min_m=2.0, range_max_m=1.0)
    with pytest.raises(ValueError, match="noise_std_m"):
        Scanner(LIDAR, noise_std_m=-0.1)


def test_body_and_world_rotations_are_inverse() -> None:
    v = np.array([[1.0, 2.0, 3.0], [-4.0, 0.5, 0.0]])
    np.testing.assert_allclose(world_from_body(body_from_world(v, 0.7), 0.7), v)
    np.testing.assert_allclose(
        body_from_world(np.array([[0.0, 1.0, 0.0]]), math.pi / 2), [[1, 0, 0]], atol=1e-15
    )


def test_scan_is_fast() -> None:
    w = World(
        (
            Segment((2.0, -10.0), (2.0, 10.0)),
            Sphere((-3.0, 0.0), 0.5),
            Point((0.0, 4.0)),
            Box((-1.0, -5.0), (1.0, -4.0)),
            Sphere((1.0, 1.0), 0.2),
        ),
        dims=2,
    )
    sc = Scanner(LIDAR)
    times = []
    for i in range(200):
        t0 = time.perf_counter()
        sc.scan(w, 0.0, (0.0, 0.0), 0.001 * i)
        times.append(time.perf_counter() - t0)
    assert float(np.median(times)) < 2e-3


# --- properties on random scenes ----------------------------------------------------------

coord = st.floats(-6.0, 6.0, allow_nan=False)


@st.composite
def obstacles(draw: st.DrawFn, dims: int) -> Obstacle:
    """One random obstacle of ``dims`` dimensions."""
    vec = st.tuples(*[coord] * dims)
    kind = draw(st.sampled_from(("point", "sphere", "segment", "box")))
    if kind == "point":
        return Point(draw(vec))
    if kind == "sphere":
        return Sphere(draw(vec), draw(st.floats(0.1, 2.0)))
    if kind == "segment":
        return Segment(draw(vec), draw(vec))
    a, size = np.array(draw(vec)), np.array(draw(st.tuples(*[st.floats(0.0, 3.0)] * dims)))
    return Box(tuple(a), tuple(a + size))


def scenes(dims: int) -> st.SearchStrategy:
    """A random world, sensor position (m) and heading (rad)."""
    return st.tuples(
        st.lists(obstacles(dims), min_size=1, max_size=5).map(lambda o: World(tuple(o), dims)),
        st.tuples(*[st.floats(-3.0, 3.0)] * dims),
        st.floats(-math.pi, math.pi),
    )


def nearest_beam(grid: ScanGrid, world: World, position: tuple, yaw: float) -> int:
    """Beam holding the bearing of the world's nearest obstacle point, -1 if out of view."""
    p = np.array([*position, 0.0][:3])
    q = world.nearest_points(p, 0.0)
    v = q - p
    k = int(np.argmin(np.linalg.norm(v, axis=1)))
    az, el = azimuth_elevation(body_from_world(v[k : k + 1], yaw))
    return int(grid.beam_index(az, el if not grid.planar else np.zeros(1))[0])


def assert_scan_minimum_is_clearance(scene: tuple, grid: ScanGrid) -> None:
    """No beam of ``grid`` reads less than the true clearance, and the nearest range equals
    it when a beam points at the nearest point."""
    world, position, yaw = scene
    clearance = world.clearance(position, 0.0)
    assume(clearance > 1e-6)
    r = Scanner(grid, range_max_m=100.0).scan(world, 0.0, position, yaw).ranges_m
    assert r.min() >= clearance - 1e-9
    if nearest_beam(grid, world, position, yaw) >= 0:
        assert r.min() == pytest.approx(clearance, abs=1e-9)


PROPERTY = settings(max_examples=120, derandomize=True, deadline=None)
GRID_3D = ScanGrid.from_fov(360.0, 72, rows=9, fov_el_deg=100.0)


@PROPERTY
@given(scene=scenes(2), grid=st.sampled_from([LIDAR, RING, ScanGrid.from_fov(90.0, 30)]))
def test_scan_minimum_equals_clearance_in_2d(scene: tuple, grid: ScanGrid) -> None:
    assert_scan_minimum_is_clearance(scene, grid)


@PROPERTY
@given(scene=scenes(3))
def test_scan_minimum_equals_clearance_in_3d(scene: tuple) -> None:
    assert_scan_minimum_is_clearance(scene, GRID_3D)


def first_hits(world: World, origin: np.ndarray, dirs: np.ndarray, far: float) -> np.ndarray:
    """First-hit distance (m) of each ray by sphere tracing the world's clearance; NaN if unsure."""
    out = np.full(len(dirs), np.nan)
    for i, d in enumerate(dirs):
        s = 0.0
        for _ in range(300):
            c = world.clearance(origin + s * d, 0.0)
            if c < 1e-10:
                out[i] = s
                break
            s += c
            if s > far:
                out[i] = np.inf
                break
    return out


@settings(max_examples=40, derandomize=True, deadline=None)
@given(scene=scenes(2))
def test_every_range_is_the_first_hit_or_a_nearest_point(scene: tuple) -> None:
    world, position, yaw = scene
    grid = ScanGrid.from_fov(360.0, 36)
    p = np.array([*position, 0.0])
    assume(world.clearance(p, 0.0) > 1e-6)
    r = Scanner(grid, range_max_m=1e9).scan(world, 0.0, p, yaw).ranges_m.reshape(-1)
    hits = first_hits(world, p, world_from_body(grid.bearings().reshape(-1, 3), yaw), 40.0)
    v = world.nearest_points(p, 0.0) - p
    az, _ = azimuth_elevation(body_from_world(v, yaw))
    owner = grid.beam_index(az, np.zeros_like(az))
    dist = np.linalg.norm(v, axis=1)
    for i in np.flatnonzero(~np.isnan(hits)):
        explained = np.any(np.isclose(dist[owner == i], r[i], atol=1e-9))
        if np.isinf(hits[i]):
            assert np.isposinf(r[i]) or explained
        else:
            assert r[i] <= hits[i] + 1e-6
            assert r[i] >= hits[i] - 1e-6 or explained
