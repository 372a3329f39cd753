"""Tests of sim_device.world: obstacle geometry, motion and scenario parsing."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_device.world import Box, Point, Segment, Sphere, World, world_from_dicts

coord = st.floats(-5.0, 5.0, allow_nan=False)


def test_empty_world_clearance_is_infinite() -> None:
    assert World().clearance((1.0, 2.0, 3.0), 0.0) == math.inf
    assert World().nearest_points((0.0, 0.0), 0.0).shape == (0, 3)


def test_point_clearance_is_distance_to_it() -> None:
    w = World((Point((3.0, 4.0)),), dims=2)
    assert w.clearance((0.0, 0.0), 0.0) == pytest.approx(5.0)


def test_sphere_clearance_outside_and_inside() -> None:
    w = World((Sphere((0.0, 0.0, 0.0), 1.0),))
    assert w.clearance((0.0, 3.0, 0.0), 0.0) == pytest.approx(2.0)
    assert w.clearance((1.0, 1.0, 1.0), 0.0) == pytest.approx(math.sqrt(3.0) - 1.0)
    assert w.clearance((0.2, 0.1, 0.0), 0.0) == 0.0
    assert w.clearance((0.0, 0.0, 0.0), 0.0) == 0.0


def test_segment_clearance_perpendicular_and_past_the_ends() -> None:
    w = World((Segment((2.0, -1.0), (2.0, 1.0)),), dims=2)
    assert w.clearance((0.0, 0.5), 0.0) == pytest.approx(2.0)
    assert w.clearance((2.0, 4.0), 0.0) == pytest.approx(3.0)
    assert w.clearance((5.0, -5.0), 0.0) == pytest.approx(5.0)


def test_segment_in_3d_is_an_infinitely_high_wall() -> None:
    w = World((Segment((2.0, -1.0, 0.0), (2.0, 1.0, 0.0)),))
    assert w.clearance((0.0, 0.0, 100.0), 0.0) == pytest.approx(2.0)
    np.testing.assert_allclose(w.nearest_points((0.0, 0.0, 7.0), 0.0), [[2.0, 0.0, 7.0]])


def test_degenerate_segment_is_a_pole() -> None:
    w = World((Segment((1.0, 1.0), (1.0, 1.0)),), dims=2)
    assert w.clearance((4.0, 5.0), 0.0) == pytest.approx(5.0)


def test_box_clearance_face_corner_and_inside() -> None:
    w = World((Box((1.0, 1.0, 1.0), (2.0, 2.0, 2.0)),))
    assert w.clearance((1.5, 1.5, 4.0), 0.0) == pytest.approx(2.0)
    assert w.clearance((0.0, 0.0, 0.0), 0.0) == pytest.approx(math.sqrt(3.0))
    assert w.clearance((1.5, 1.2, 1.9), 0.0) == 0.0
    assert w.clearance((2.0, 2.0, 2.0), 0.0) == 0.0


def test_rectangle_in_2d() -> None:
    w = World((Box((1.0, -1.0), (3.0, 1.0)),), dims=2)
    assert w.clearance((0.0, 0.0), 0.0) == pytest.approx(1.0)
    assert w.clearance((2.0, 0.5), 0.0) == 0.0


def test_clearance_is_the_nearest_obstacle() -> None:
    w = World((Point((10.0, 0.0)), Sphere((0.0, 3.0), 1.0), Box((-5.0, -5.0), (-4.0, 5.0))), dims=2)
    assert w.clearance((0.0, 0.0), 0.0) == pytest.approx(2.0)


def test_nearest_points_follow_obstacle_order() -> None:
    obstacles = (
        Box((4.0, -1.0), (5.0, 1.0)),
        Point((0.0, 7.0)),
        Segment((-3.0, -1.0), (-3.0, 1.0)),
        Sphere((0.0, -2.0), 1.0),
        Point((1.0, 1.0)),
    )
    q = World(obstacles, dims=2).nearest_points((0.0, 0.0), 0.0)
    expected = [[4, 0, 0], [0, 7, 0], [-3, 0, 0], [0, -1, 0], [1, 1, 0]]
    np.testing.assert_allclose(q, expected, atol=1e-12)


def test_moving_obstacle_waits_for_move_after() -> None:
    w = World((Point((5.0, 0.0), velocity=(-1.0, 0.0), move_after=2.0),), dims=2)
    assert w.clearance((0.0, 0.0), 0.0) == pytest.approx(5.0)
    assert w.clearance((0.0, 0.0), 2.0) == pytest.approx(5.0)
    assert w.clearance((0.0, 0.0), 3.0) == pytest.approx(4.0)
    np.testing.assert_allclose(w.nearest_points((0.0, 0.0), 4.5), [[2.5, 0.0, 0.0]])


def test_moving_box_and_segment_translate_rigidly() -> None:
    w = World(
        (
            Box((1.0, -1.0), (2.0, 1.0), velocity=(0.0, 1.0)),
            Segment((-2.0, 0.0), (-2.0, 1.0), velocity=(1.0, 0.0), move_after=1.0),
        ),
        dims=2,
    )
    np.testing.assert_allclose(
        w.nearest_points((0.0, 0.0), 2.0), [[1.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]
    )


def test_obstacles_store_three_vectors_and_are_hashable() -> None:
    p = Point([1, 2])
    assert p.position == (1.0, 2.0, 0.0)
    assert p.velocity == (0.0, 0.0, 0.0)
    assert hash(World((p, Sphere((0, 0), 1.0)), dims=2)) == hash(
        World((p, Sphere((0, 0), 1)), dims=2)
    )


def test_direct_construction_checks() -> None:
    with pytest.raises(ValueError, match="radius must be > 0"):
        Sphere((0.0, 0.0), 0.0)
    with pytest.raises(ValueError, match="min must be <= max"):
        Box((1.0, 0.0), (0.0, 1.0))
    with pytest.raises(ValueError, match="2 or 3 components"):
        Point((1.0,))
    with pytest.raises(ValueError, match="dims must be 2 or 3"):
        World((), dims=4)


@settings(max_examples=150, derandomize=True, deadline=None)
@given(
    c=st.tuples(coord, coord, coord),
    r=st.floats(0.1, 2.0),
    p=st.tuples(coord, coord, coord),
)
def test_sphere_clearance_formula(c: tuple, r: float, p: tuple) -> None:
    w = World((Sphere(c, r),))
    expected = max(0.0, math.dist(c, p) - r)
    assert w.clearance(p, 0.0) == pytest.approx(expected, abs=1e-12)


@settings(max_examples=150, derandomize=True, deadline=None)
@given(
    a=st.tuples(coord, coord, coord),
    b=st.tuples(coord, coord, coord),
    p=st.tuples(coord, coord, coord),
)
def test_box_clearance_is_below_every_surface_sample(a: tuple, b: tuple, p: tuple) -> None:
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    w = World((Box(tuple(lo), tuple(hi)),))
    d = w.clearance(p, 0.0)
    q = w.nearest_points(p, 0.0)[0]
    assert np.all(q >= lo - 1e-12) and np.all(q <= hi + 1e-12)
    assert d == pytest.approx(float(np.linalg.norm(np.subtract(p, q))), abs=1e-12)
    grid = np.random.default_rng(0).uniform(lo, hi, size=(200, 3))
    assert d <= np.linalg.norm(grid - np.asarray(p), axis=1).min() + 1e-12


@settings(max_examples=150, derandomize=True, deadline=None)
@given(
    s=st.tuples(coord, coord),
    e=st.tuples(coord, coord),
    p=st.tuples(coord, coord),
)
def test_segment_clearance_matches_dense_sampling(s: tuple, e: tuple, p: tuple) -> None:
    w = World((Segment(s, e),), dims=2)
    u = np.linspace(0.0, 1.0, 2001)[:, None]
    samples = np.asarray(s) + u * (np.asarray(e) - np.asarray(s))
    sampled = np.linalg.norm(samples - np.asarray(p), axis=1).min()
    d = w.clearance(p, 0.0)
    assert d <= sampled + 1e-12
    assert d >= sampled - math.dist(s, e) / 2000.0 - 1e-12


# --- world_from_dicts --------------------------------------------------------------------


def test_world_from_dicts_builds_every_kind() -> None:
    rows = [
        {"kind": "point", "position": [0.0, 0.0]},
        {"kind": "sphere", "position": [3.0, 0.0], "radius": 0.5, "velocity": [0.0, 1.0]},
        {"kind": "segment", "start": [2.0, -1.0], "end": [2.0, 1.0], "move_after": 1.5},
        {"kind": "box", "min": [-2, -2], "max": [-1, -1]},
    ]
    w = world_from_dicts(rows, dims=2)
    assert w.dims == 2
    assert [type(o) for o in w.obstacles] == [Point, Sphere, Segment, Box]
    assert w.obstacles[1].velocity == (0.0, 1.0, 0.0)
    assert w.obstacles[2].move_after == 1.5
    assert w.obstacles[3].max == (-1.0, -1.0, 0.0)


def test_world_from_dicts_in_3d() -> None:
    w = world_from_dicts([{"kind": "box", "min": [0, 0, 0], "max": [1, 1, 1]}], dims=3)
    assert w.clearance((0.5, 0.5, 3.0), 0.0) == pytest.approx(2.0)


def test_world_from_dicts_empty() -> None:
    assert world_from_dicts([], dims=3).obstacles == ()


@pytest.mark.parametrize(
    ("rows", "dims", "message"),
    [
        ([{"kind": "cube", "position": [0, 0]}], 2, r"^obstacle 0: unknown kind 'cube'"),
        ([{"position": [0, 0]}], 2, r"^obstacle 0: missing key 'kind'"),
        (["point"], 2, r"^obstacle 0: must be a table"),
        (
            [{"kind": "point", "position": [0, 0]}, {"kind": "sphere", "position": [0, 0]}],
            2,
            r"^obstacle 1 \(sphere\): missing key 'radius'$",
        ),
        (
            [{"kind": "point", "position": [0, 0], "radius": 1.0}],
            2,
            r"^obstacle 0 \(point\): unknown key 'radius'",
        ),
        (
            [{"kind": "point", "position": [0, 0], "colour": "red", "mass": 1}],
            2,
            r"^obstacle 0 \(point\): unknown keys 'colour', 'mass'",
        ),
        (
            [
                {"kind": "point", "position": [0, 0]},
                {"kind": "point", "position": [0, 0]},
                {"kind": "box", "min": [0, 0, 0], "max": [1, 1]},
            ],
            2,
            r"^obstacle 2 \(box\): min must have 2 components, got 3$",
        ),
        (
            [{"kind": "point", "position": [0, 0]}],
            3,
            r"^obstacle 0 \(point\): position must have 3 components, got 2$",
        ),
        (
            [{"kind": "point", "position": "origin"}],
            2,
            r"^obstacle 0 \(point\): position must be a list of 2 numbers",
        ),
        (
            [{"kind": "point", "position": [0, "a"]}],
            2,
            r"^obstacle 0 \(point\): position must be a list of 2 numbers",
        ),
        (
            [{"kind": "point", "position": [0, math.nan]}],
            2,
            r"^obstacle 0 \(point\): position must be finite",
        ),
        (
            [
                {"kind": "point", "position": [0, 0]},
                {"kind": "sphere", "position": [0, 0], "radius": -1},
            ],
            2,
            r"^obstacle 1 \(sphere\): radius must be > 0, got -1$",
        ),
        (
            [{"kind": "sphere", "position": [0, 0], "radius": "big"}],
            2,
            r"^obstacle 0 \(sphere\): radius must be a finite number",
        ),
        (
            [{"kind": "box", "min": [0, 2], "max": [1, 1]}],
            2,
            r"^obstacle 0 \(box\): min must be <= max in every component",
        ),
        (
            [{"kind": "segment", "start": [0, 0]}],
            2,
            r"^obstacle 0 \(segment\): missing key 'end'$",
        ),
        (
            [{"kind": "point", "position": [0, 0], "velocity": [1, 0, 0]}],
            2,
            r"^obstacle 0 \(point\): velocity must have 2 components, got 3$",
        ),
        (
            [{"kind": "point", "position": [0, 0], "move_after": True}],
            2,
            r"^obstacle 0 \(point\): move_after must be a finite number",
        ),
        ([], 4, r"^dims must be 2 or 3, got 4$"),
        ({"kind": "point"}, 2, r"^world.obstacles must be a list of tables"),
    ],
)
def test_world_from_dicts_errors(rows: object, dims: int, message: str) -> None:
    with pytest.raises(ValueError, match=message) as info:
        world_from_dicts(rows, dims)  # type: ignore[arg-type]
    assert "\n" not in str(info.value)
