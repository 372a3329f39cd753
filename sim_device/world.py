"""Obstacles in the world frame and their exact geometry (SPEC §5 ``[[world.obstacles]]``).

Every obstacle is stored with 3-vectors (z = 0 in a 2-D world, which is the plane z = 0).
A ``Segment`` is a wall: in 2-D a line segment, in 3-D a vertical wall of infinite height
through the segment, so its distances are measured in the xy-plane only and the z of its
``start`` and ``end`` is ignored. Every obstacle may move: at time ``t`` it is displaced by
``velocity * max(0, t - move_after)`` (metres, m/s, seconds, world frame).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from ebsm import vec3 as v3

Vec3 = tuple[float, float, float]
ZERO3: Vec3 = (0.0, 0.0, 0.0)
KINDS = ("point", "sphere", "segment", "box")
PLANE_TOL_M = 1e-9


def vec3(v: Sequence[float] | np.ndarray, name: str = "vector") -> Vec3:
    """``v`` (2 or 3 finite components) as a 3-tuple, with z = 0 when it has 2."""
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.size not in (2, 3):
        raise ValueError(f"{name} must have 2 or 3 components, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a.tolist()}")
    return v3.vec3(a)


def point3(p: Sequence[float] | np.ndarray) -> np.ndarray:
    """A query point (2 or 3 components, metres) as a float array of shape (3,)."""
    a = np.asarray(p, dtype=float).reshape(-1)
    if a.size not in (2, 3):
        raise ValueError(f"a point must have 2 or 3 components, got {a.size}")
    return np.array(v3.vec3(a))


@dataclasses.dataclass(frozen=True)
class _Obstacle:
    """Motion shared by every obstacle: ``velocity`` (m/s) from ``move_after`` (s) on."""

    kind: ClassVar[str] = ""
    velocity: Vec3 = dataclasses.field(default=ZERO3, kw_only=True)
    move_after: float = dataclasses.field(default=0.0, kw_only=True)

    def _store(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)

    def _check_motion(self) -> None:
        self._store("velocity", vec3(self.velocity, "velocity"))
        if not math.isfinite(self.move_after):
            raise ValueError(f"move_after must be finite, got {self.move_after}")
        self._store("move_after", float(self.move_after))

    def anchors(self) -> tuple[Vec3, Vec3, float]:
        """The two defining points and the radius (metres) used to stack obstacles of a kind."""
        raise NotImplementedError

    def offset_m(self, t: float) -> np.ndarray:
        """Displacement at time ``t`` (s) from the defining position, metres, shape (3,)."""
        return np.asarray(self.velocity) * max(0.0, t - self.move_after)


@dataclasses.dataclass(frozen=True)
class Point(_Obstacle):
    """A point obstacle at ``position`` (metres)."""

    kind: ClassVar[str] = "point"
    position: Vec3

    def __post_init__(self) -> None:
        self._store("position", vec3(self.position, "position"))
        self._check_motion()

    def anchors(self) -> tuple[Vec3, Vec3, float]:
        """Position twice, radius 0."""
        return self.position, self.position, 0.0


@dataclasses.dataclass(frozen=True)
class Sphere(_Obstacle):
    """A solid ball (a disc in 2-D) of ``radius`` (m) centred at ``position`` (m)."""

    kind: ClassVar[str] = "sphere"
    position: Vec3
    radius: float

    def __post_init__(self) -> None:
        self._store("position", vec3(self.position, "position"))
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"radius must be > 0, got {self.radius}")
        self._store("radius", float(self.radius))
        self._check_motion()

    def anchors(self) -> tuple[Vec3, Vec3, float]:
        """Centre twice and the radius."""
        return self.position, self.position, self.radius


@dataclasses.dataclass(frozen=True)
class Segment(_Obstacle):
    """A wall from ``start`` to ``end`` (m); in 3-D vertical and infinitely high (z ignored)."""

    kind: ClassVar[str] = "segment"
    start: Vec3
    end: Vec3

    def __post_init__(self) -> None:
        self._store("start", vec3(self.start, "start"))
        self._store("end", vec3(self.end, "end"))
        self._check_motion()

    def anchors(self) -> tuple[Vec3, Vec3, float]:
        """Start, end, radius 0."""
        return self.start, self.end, 0.0


@dataclasses.dataclass(frozen=True)
class Box(_Obstacle):
    """A solid axis-aligned box (a rectangle in 2-D) from corner ``min`` to corner ``max`` (m)."""

    kind: ClassVar[str] = "box"
    min: Vec3
    max: Vec3

    def __post_init__(self) -> None:
        self._store("min", vec3(self.min, "min"))
        self._store("max", vec3(self.max, "max"))
        if any(lo > hi for lo, hi in zip(self.min, self.max, strict=True)):
            raise ValueError(f"min must be <= max in every component, got {self.min} {self.max}")
        self._check_motion()

    def anchors(self) -> tuple[Vec3, Vec3, float]:
        """Min corner, max corner, radius 0."""
        return self.min, self.max, 0.0


Obstacle = Point | Sphere | Segment | Box


def nearest_on_spheres(p: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Nearest point of each solid ball to ``p`` (``p`` itself when inside), (K, 3) metres."""
    v = p - centres
    n = np.sqrt(np.einsum("ij,ij->i", v, v))
    return centres + v * (radii / np.maximum(n, radii))[:, None]


def nearest_on_walls(p: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Nearest point of each wall to ``p``, measured in the xy-plane, at ``p``'s z, (K, 3) m."""
    d = ends[:, :2] - starts[:, :2]
    w = p[:2] - starts[:, :2]
    length2 = np.einsum("ij,ij->i", d, d)
    u = np.einsum("ij,ij->i", w, d) / np.where(length2 > 0.0, length2, 1.0)
    q = starts[:, :2] + np.clip(u, 0.0, 1.0)[:, None] * d
    return np.column_stack((q, np.full(len(q), p[2])))


def nearest_on_boxes(p: np.ndarray, mins: np.ndarray, maxs: np.ndarray) -> np.ndarray:
    """Nearest point of each solid box to ``p`` (``p`` itself when inside), (K, 3) metres."""
    return np.clip(p, mins, maxs)


def nearest_on_disc_slices(
    p: np.ndarray, centres: np.ndarray, radii: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest point of each ball's cut by the plane z = p_z, and whether the plane cuts it."""
    dz = p[2] - centres[:, 2]
    valid = np.abs(dz) <= radii
    rho = np.sqrt(np.maximum(radii**2 - dz**2, 0.0))
    v = p[:2] - centres[:, :2]
    n = np.sqrt(np.einsum("ij,ij->i", v, v))
    reach = np.maximum(n, rho)
    scale = np.divide(rho, reach, out=np.ones_like(rho), where=reach > 0.0)
    q = centres[:, :2] + v * scale[:, None]
    return np.column_stack((q, np.full(len(q), p[2]))), valid


@dataclasses.dataclass(frozen=True, eq=False)
class Snapshot:
    """Every obstacle's geometry at one instant, grouped by kind, in the world frame (metres).

    ``order[k]`` is the index in ``World.obstacles`` of row ``k`` of the kind-grouped
    results (points, then spheres, then walls, then boxes).
    """

    points: np.ndarray
    sphere_centres: np.ndarray
    sphere_radii: np.ndarray
    wall_starts: np.ndarray
    wall_ends: np.ndarray
    box_mins: np.ndarray
    box_maxs: np.ndarray
    order: np.ndarray

    def nearest_points(self, p: np.ndarray) -> np.ndarray:
        """Nearest point of every obstacle to ``p`` (3,), kind-grouped rows, (N, 3) metres."""
        return np.concatenate(
            (
                self.points,
                nearest_on_spheres(p, self.sphere_centres, self.sphere_radii),
                nearest_on_walls(p, self.wall_starts, self.wall_ends),
                nearest_on_boxes(p, self.box_mins, self.box_maxs),
            )
        )

    def nearest_points_in_plane(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest point of every obstacle's cut by the plane z = p_z, and whether it exists.

        Kind-grouped rows, (N, 3) metres and (N,) bool: a point only if it lies in the plane
        (within 1e-9 m), a ball if the plane cuts it, a wall always, a box if p_z is in its z span.
        """
        z = p[2]
        on_plane = np.abs(self.points[:, 2] - z) <= PLANE_TOL_M
        pts = np.column_stack((self.points[:, :2], np.full(len(self.points), z)))
        discs, cut = nearest_on_disc_slices(p, self.sphere_centres, self.sphere_radii)
        walls = nearest_on_walls(p, self.wall_starts, self.wall_ends)
        in_span = (self.box_mins[:, 2] <= z) & (z <= self.box_maxs[:, 2])
        rects = nearest_on_boxes(p, self.box_mins, self.box_maxs)
        rects[:, 2] = z
        q = np.concatenate((pts, discs, walls, rects))
        valid = np.concatenate((on_plane, cut, np.ones(len(walls), dtype=bool), in_span))
        return q, valid

    def contains(self, p: np.ndarray) -> bool:
        """True when ``p`` (3,) is inside or on the surface of a ball or a box."""
        v = p - self.sphere_centres
        in_ball = np.einsum("ij,ij->i", v, v) <= self.sphere_radii**2
        in_box = np.all((self.box_mins <= p) & (p <= self.box_maxs), axis=1)
        return bool(in_ball.any() or in_box.any())


def _kind_rank(obstacle: Obstacle) -> int:
    return KINDS.index(obstacle.kind)


@dataclasses.dataclass(frozen=True)
class World:
    """A set of obstacles in the world frame; ``dims`` (2 or 3) is the scenario's dimension."""

    obstacles: tuple[Obstacle, ...] = ()
    dims: int = 3
    _order: np.ndarray = dataclasses.field(init=False, repr=False, compare=False)
    _a: np.ndarray = dataclasses.field(init=False, repr=False, compare=False)
    _b: np.ndarray = dataclasses.field(init=False, repr=False, compare=False)
    _radius: np.ndarray = dataclasses.field(init=False, repr=False, compare=False)
    _velocity: np.ndarray = dataclasses.field(init=False, repr=False, compare=False)
    _move_after: np.ndarray = dataclasses.field(init=False, repr=False, compare=False)
    _bounds: tuple[int, ...] = dataclasses.field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        obstacles = tuple(self.obstacles)
        for i, o in enumerate(obstacles):
            if not isinstance(o, Point | Sphere | Segment | Box):
                raise TypeError(f"obstacle {i} is not an obstacle: {o!r}")
        if self.dims not in (2, 3):
            raise ValueError(f"dims must be 2 or 3, got {self.dims}")
        order = sorted(range(len(obstacles)), key=lambda i: _kind_rank(obstacles[i]))
        rows = [obstacles[i].anchors() for i in order]
        counts = [sum(o.kind == k for o in obstacles) for k in KINDS]
        store = object.__setattr__
        store(self, "obstacles", obstacles)
        store(self, "_order", np.array(order, dtype=int))
        store(self, "_a", np.array([r[0] for r in rows], dtype=float).reshape(-1, 3))
        store(self, "_b", np.array([r[1] for r in rows], dtype=float).reshape(-1, 3))
        store(self, "_radius", np.array([r[2] for r in rows], dtype=float))
        vel = [obstacles[i].velocity for i in order]
        store(self, "_velocity", np.array(vel, dtype=float).reshape(-1, 3))
        store(self, "_move_after", np.array([obstacles[i].move_after for i in order]))
        store(self, "_bounds", tuple(np.cumsum([0, *counts]).tolist()))

    def at(self, t: float) -> Snapshot:
        """The obstacles' geometry at time ``t`` (s)."""
        off = self._velocity * np.maximum(0.0, t - self._move_after)[:, None]
        a, b = self._a + off, self._b + off
        p, s, g, x, end = self._bounds
        return Snapshot(
            points=a[p:s],
            sphere_centres=a[s:g],
            sphere_radii=self._radius[s:g],
            wall_starts=a[g:x],
            wall_ends=b[g:x],
            box_mins=a[x:end],
            box_maxs=b[x:end],
            order=self._order,
        )

    def nearest_points(self, point_world: Sequence[float] | np.ndarray, t: float) -> np.ndarray:
        """For every obstacle, in ``obstacles`` order, its point nearest ``point_world``, (N, 3) m.

        For a ball or box that holds the point, that is the point itself; for a wall it is
        the nearest point in the xy-plane at the query's z.
        """
        q = self.at(t).nearest_points(point3(point_world))
        out = np.empty_like(q)
        out[self._order] = q
        return out

    def clearance(self, point_world: Sequence[float] | np.ndarray, t: float) -> float:
        """Distance (m) from ``point_world`` to the nearest obstacle surface at ``t`` (s).

        0 inside a ball or box; ``inf`` for an empty world.
        """
        if not self.obstacles:
            return math.inf
        p = point3(point_world)
        d = self.at(t).nearest_points(p) - p
        return float(np.sqrt(np.einsum("ij,ij->i", d, d)).min())


SHAPE_KEYS: dict[str, tuple[str, ...]] = {
    "point": ("position",),
    "sphere": ("position", "radius"),
    "segment": ("start", "end"),
    "box": ("min", "max"),
}
MOTION_KEYS = ("velocity", "move_after")
"""The keys of an obstacle table: each kind's shape keys, and the motion any kind may have
(what the config reference documents)."""


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _vector(row: Mapping[str, Any], key: str, dims: int, where: str) -> Vec3:
    value = row[key]
    if isinstance(value, str | bytes) or not isinstance(value, Sequence | np.ndarray):
        raise ValueError(f"{where}: {key} must be a list of {dims} numbers, got {value!r}")
    items = list(value)
    if len(items) != dims:
        raise ValueError(f"{where}: {key} must have {dims} components, got {len(items)}")
    if not all(_is_number(c) or isinstance(c, np.floating | np.integer) for c in items):
        raise ValueError(f"{where}: {key} must be a list of {dims} numbers, got {value!r}")
    if not all(math.isfinite(c) for c in items):
        raise ValueError(f"{where}: {key} must be finite, got {value!r}")
    return vec3(items, key)


def _scalar(row: Mapping[str, Any], key: str, where: str) -> float:
    value = row[key]
    if not _is_number(value) or not math.isfinite(value):
        raise ValueError(f"{where}: {key} must be a finite number, got {value!r}")
    return float(value)


def _kind_of(row: Any, i: int) -> str:
    if not isinstance(row, Mapping):
        raise ValueError(f"obstacle {i}: must be a table, got {row!r}")
    if "kind" not in row:
        raise ValueError(f"obstacle {i}: missing key 'kind' (one of {', '.join(KINDS)})")
    kind = row["kind"]
    if kind not in SHAPE_KEYS:
        raise ValueError(f"obstacle {i}: unknown kind {kind!r} (one of {', '.join(KINDS)})")
    return kind


def _check_keys(row: Mapping[str, Any], kind: str, where: str) -> None:
    allowed = ("kind", *SHAPE_KEYS[kind], *MOTION_KEYS)
    unknown = sorted(str(k) for k in row if k not in allowed)
    if unknown:
        names = ", ".join(repr(k) for k in unknown)
        word = "key" if len(unknown) == 1 else "keys"
        raise ValueError(f"{where}: unknown {word} {names} (allowed: {', '.join(allowed)})")
    for key in SHAPE_KEYS[kind]:
        if key not in row:
            raise ValueError(f"{where}: missing key {key!r}")


def obstacle_from_dict(row: Mapping[str, Any], dims: int, i: int = 0) -> Obstacle:
    """One obstacle from a scenario row (SPEC §5); ``ValueError`` naming obstacle ``i`` if bad."""
    kind = _kind_of(row, i)
    where = f"obstacle {i} ({kind})"
    _check_keys(row, kind, where)
    motion: dict[str, Any] = {}
    if "velocity" in row:
        motion["velocity"] = _vector(row, "velocity", dims, where)
    if "move_after" in row:
        motion["move_after"] = _scalar(row, "move_after", where)
    if kind == "point":
        return Point(_vector(row, "position", dims, where), **motion)
    if kind == "sphere":
        radius = _scalar(row, "radius", where)
        if radius <= 0:
            raise ValueError(f"{where}: radius must be > 0, got {row['radius']!r}")
        return Sphere(_vector(row, "position", dims, where), radius, **motion)
    if kind == "segment":
        start, end = _vector(row, "start", dims, where), _vector(row, "end", dims, where)
        return Segment(start, end, **motion)
    lo, hi = _vector(row, "min", dims, where), _vector(row, "max", dims, where)
    if any(a > b for a, b in zip(lo, hi, strict=True)):
        raise ValueError(
            f"{where}: min must be <= max in every component, got min {row['min']!r} "
            f"max {row['max']!r}"
        )
    return Box(lo, hi, **motion)


def world_from_dicts(obstacles: Sequence[Mapping[str, Any]], dims: int) -> World:
    """A ``World`` from scenario rows ``[[world.obstacles]]`` whose vectors have ``dims`` parts."""
    if dims not in (2, 3):
        raise ValueError(f"dims must be 2 or 3, got {dims!r}")
    if isinstance(obstacles, str | bytes | Mapping) or not isinstance(obstacles, Sequence):
        raise ValueError(f"world.obstacles must be a list of tables, got {obstacles!r}")
    return World(tuple(obstacle_from_dict(row, dims, i) for i, row in enumerate(obstacles)), dims)
