"""Seeded scenes for the benchmarks: a fixed lidar scene, random scans and random goal scenes.

Every scene is 2-D (the plane z = 0), in metres, and built with the ``sim_device.world``
constructors so that the simulated scanner and the true clearance use the same geometry.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ebsm.geometry import ScanGrid
from ebsm.scan import Scan
from sim_device.scanner import Scanner
from sim_device.world import Box, Obstacle, Point, Segment, Sphere, World

LIDAR_FOV_DEG = 270.0
RANGE_MIN_M = 0.05
RANGE_MAX_M = 30.0


def lidar_world() -> World:
    """A room corner with clutter: three walls, two posts, a pillar and a crate."""
    return World(
        (
            Segment((4.0, -6.0), (4.0, 5.0)),
            Segment((-5.0, 3.0), (4.0, 3.0)),
            Segment((-5.0, -4.5), (1.0, -4.5)),
            Point((1.5, -0.8)),
            Point((-1.2, 1.7)),
            Sphere((2.2, 1.4), 0.35),
            Box((-2.5, -2.6), (-1.6, -1.8)),
        ),
        dims=2,
    )


def dropout_scan(grid: ScanGrid, world: World, position: tuple[float, float], seed: int) -> Scan:
    """The scan of ``world`` from ``position`` (yaw 0) with NaN dropouts at fixed bearings.

    About 1 % of the beams drop out singly, and six short bursts (0.5-3 degrees wide, at
    bearings drawn from ``seed``) drop out as arcs, so every grid resolution loses the same
    directions.
    """
    rng = np.random.default_rng(seed)
    scanner = Scanner(grid, RANGE_MIN_M, RANGE_MAX_M)
    ranges = scanner.scan(world, 0.0, position, 0.0).ranges_m.copy()
    az = grid.azimuth_rad
    half = math.radians(LIDAR_FOV_DEG) / 2.0
    lost = rng.random(az.size) < 0.01
    for centre, width in zip(rng.uniform(-half, half, 6), rng.uniform(0.5, 3.0, 6), strict=True):
        lost |= np.abs(az - centre) <= math.radians(width) / 2.0
    ranges[:, lost] = np.nan
    return Scan(grid, ranges, RANGE_MIN_M, RANGE_MAX_M)


def random_obstacle(rng: np.random.Generator, centre: np.ndarray) -> Obstacle:
    """One random point, disc, wall or box near ``centre`` (m): discs 0.2-1 m in radius,
    walls 1-4 m long at any angle, boxes 0.4-2 m a side."""
    kind = rng.integers(4)
    c = (float(centre[0]), float(centre[1]))
    if kind == 0:
        return Point(c)
    if kind == 1:
        return Sphere(c, float(rng.uniform(0.2, 1.0)))
    if kind == 2:
        half = 0.5 * rng.uniform(1.0, 4.0)
        a = rng.uniform(0.0, math.pi)
        d = half * np.array([math.cos(a), math.sin(a)])
        return Segment(tuple(centre - d), tuple(centre + d))
    half_sides = rng.uniform(0.2, 1.0, 2)
    return Box(tuple(centre - half_sides), tuple(centre + half_sides))


@dataclasses.dataclass(frozen=True)
class GoalScene:
    """A start at the origin, a goal 6-10 m away and random obstacles among and behind them."""

    seed: int
    goal_m: tuple[float, float]
    world: World


def goal_scene(seed: int, d_sf_m: float) -> GoalScene:
    """Scene number ``seed``: 4-9 obstacles scattered along the way to the goal and past it.

    Obstacles are kept at least ``d_sf + 0.5`` m clear of the start (the run starts safe) and
    ``d_sf + 0.2`` m clear of the goal (the goal is reachable in principle).
    """
    rng = np.random.default_rng([7, seed])
    distance = rng.uniform(6.0, 10.0)
    heading = rng.uniform(-math.pi, math.pi)
    u = np.array([math.cos(heading), math.sin(heading)])
    n = np.array([-u[1], u[0]])
    goal = distance * u
    start = np.zeros(2)
    wanted = int(rng.integers(4, 10))
    obstacles: list[Obstacle] = []
    for _ in range(200):
        if len(obstacles) == wanted:
            break
        along = rng.uniform(0.15, 1.15) * distance
        centre = along * u + rng.normal(0.0, 1.2) * n
        candidate = random_obstacle(rng, centre)
        probe = World((candidate,), dims=2)
        if (probe.clearance(start, 0.0) >= d_sf_m + 0.5
                and probe.clearance(goal, 0.0) >= d_sf_m + 0.2):
            obstacles.append(candidate)
    return GoalScene(seed, (float(goal[0]), float(goal[1])), World(tuple(obstacles), dims=2))


def random_position(rng: np.random.Generator, world: World, low_m: float, high_m: float,
                    extent_m: float = 4.0) -> np.ndarray:
    """A position (m, 2-D) within ``extent_m`` of the origin whose clearance to ``world`` lies
    in [low_m, high_m], and outside every solid obstacle."""
    for _ in range(10_000):
        p = rng.uniform(-extent_m, extent_m, 2)
        c = world.clearance(p, 0.0)
        if low_m <= c <= high_m:
            return p
    raise RuntimeError("no position with the wanted clearance in this scene")


def random_clutter(rng: np.random.Generator, count: int, extent_m: float = 5.0) -> World:
    """``count`` random obstacles within ``extent_m`` of the origin."""
    return World(
        tuple(random_obstacle(rng, rng.uniform(-extent_m, extent_m, 2)) for _ in range(count)),
        dims=2,
    )
