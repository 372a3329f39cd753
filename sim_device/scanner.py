"""A simulated laser scanner: ray casting plus the nearest-point rule (SPEC §5 ``[scanner]``).

Each beam's range is the first hit of its centre ray, lowered to the distance of any
obstacle's nearest point whose bearing falls in that beam's sector, so the closest point of
every obstacle is seen exactly and a point obstacle is visible. A planar grid sees only the
horizontal plane through the sensor. Values follow ROS REP 117.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ebsm.geometry import ScanGrid, azimuth_elevation
from ebsm.scan import Scan
from sim_device.world import Snapshot, World, point3


def ray_sphere_ranges(
    origin: np.ndarray, dirs: np.ndarray, centres: np.ndarray, radii: np.ndarray
) -> np.ndarray:
    """Distance (m) along each unit ray ``dirs`` (M, 3) to the first ball it enters; inf if none.

    The origin must lie outside every ball.
    """
    oc = origin - centres
    b = oc @ dirs.T
    c = np.einsum("ij,ij->i", oc, oc) - radii**2
    disc = b * b - c[:, None]
    hit = (disc >= 0.0) & (b < 0.0)
    t = -b - np.sqrt(np.where(hit, disc, 0.0))
    return np.where(hit, t, np.inf).min(axis=0)


def ray_wall_ranges(
    origin: np.ndarray, dirs: np.ndarray, starts: np.ndarray, ends: np.ndarray
) -> np.ndarray:
    """Distance (m) along each unit ray to the first wall it meets, inf if none.

    A wall is the segment in 2-D, a vertical wall of infinite height through it in 3-D, so
    the intersection is solved in the xy-plane and the 3-D path length returned.
    """
    es = ends[:, :2] - starts[:, :2]
    so = starts[:, :2] - origin[:2]
    dx, dy = dirs[:, 0], dirs[:, 1]
    denom = dx[None, :] * es[:, 1:2] - dy[None, :] * es[:, 0:1]
    t_num = (so[:, 0] * es[:, 1] - so[:, 1] * es[:, 0])[:, None]
    u_num = so[:, 0:1] * dy[None, :] - so[:, 1:2] * dx[None, :]
    crossing = denom != 0.0
    safe = np.where(crossing, denom, 1.0)
    with np.errstate(over="ignore"):
        t, u = t_num / safe, u_num / safe
    hit = crossing & (t >= 0.0) & (u >= 0.0) & (u <= 1.0)
    return np.where(hit, t, np.inf).min(axis=0)


def ray_box_ranges(
    origin: np.ndarray, dirs: np.ndarray, mins: np.ndarray, maxs: np.ndarray
) -> np.ndarray:
    """Distance (m) along each unit ray to the first axis-aligned box it enters (slab method)."""
    parallel = dirs == 0.0
    safe = np.where(parallel, 1.0, dirs)
    with np.errstate(over="ignore"):
        t1 = (mins - origin)[:, None, :] / safe[None]
        t2 = (maxs - origin)[:, None, :] / safe[None]
    in_slab = ((mins <= origin) & (origin <= maxs))[:, None, :]
    lo = np.where(parallel[None], np.where(in_slab, -np.inf, np.inf), np.minimum(t1, t2))
    hi = np.where(parallel[None], np.where(in_slab, np.inf, -np.inf), np.maximum(t1, t2))
    near, far = lo.max(axis=-1), hi.min(axis=-1)
    hit = (near <= far) & (far >= 0.0)
    return np.where(hit, np.maximum(near, 0.0), np.inf).min(axis=0)


def ray_ranges(snapshot: Snapshot, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """First-hit distance (m) of every unit ray (M, 3) from ``origin``; inf where none hits.

    Point obstacles are never hit by a ray (measure zero).
    """
    r = np.full(len(dirs), np.inf)
    s = snapshot
    if len(s.sphere_radii):
        r = np.minimum(r, ray_sphere_ranges(origin, dirs, s.sphere_centres, s.sphere_radii))
    if len(s.wall_starts):
        r = np.minimum(r, ray_wall_ranges(origin, dirs, s.wall_starts, s.wall_ends))
    if len(s.box_mins):
        r = np.minimum(r, ray_box_ranges(origin, dirs, s.box_mins, s.box_maxs))
    return r


def body_from_world(v: np.ndarray, yaw_rad: float) -> np.ndarray:
    """World-frame vectors (K, 3) expressed in a body frame of heading ``yaw_rad`` (Rz(-yaw) v)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.column_stack((c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1], v[:, 2]))


def world_from_body(v: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Body-frame vectors (K, 3) of heading ``yaw_rad`` expressed in the world frame (Rz(yaw) v)."""
    return body_from_world(v, -yaw_rad)


class Scanner:
    """A laser scanner with beams on ``grid`` (body frame), mounted at the vehicle's centre.

    Ranges in metres; ``range_min_m``/``range_max_m`` bound what it can measure; Gaussian noise
    of ``noise_std_m`` comes from a generator seeded once with ``seed``, so a run is repeatable.
    """

    def __init__(
        self,
        grid: ScanGrid,
        range_min_m: float = 0.0,
        range_max_m: float = 30.0,
        noise_std_m: float = 0.0,
        seed: int = 0,
    ) -> None:
        if not (math.isfinite(range_min_m) and range_min_m >= 0.0):
            raise ValueError(f"range_min_m must be >= 0, got {range_min_m}")
        if not range_max_m > range_min_m:
            raise ValueError(f"range_max_m must be > range_min_m, got {range_max_m}")
        if not (math.isfinite(noise_std_m) and noise_std_m >= 0.0):
            raise ValueError(f"noise_std_m must be >= 0, got {noise_std_m}")
        self.grid = grid
        self.range_min_m = float(range_min_m)
        self.range_max_m = float(range_max_m)
        self.noise_std_m = float(noise_std_m)
        self._rng = np.random.default_rng(seed)
        self._body_dirs = grid.bearings().reshape(-1, 3)
        self._yaw = 0.0
        self._world_dirs = self._body_dirs

    def directions_world(self, yaw_rad: float) -> np.ndarray:
        """Unit beam directions (beams, 3) in the world frame for heading ``yaw_rad``."""
        if yaw_rad != self._yaw:
            self._world_dirs = world_from_body(self._body_dirs, yaw_rad)
            self._yaw = yaw_rad
        return self._world_dirs

    def scan(
        self,
        world: World,
        t: float,
        position_world: Sequence[float] | np.ndarray,
        yaw_rad: float,
    ) -> Scan:
        """The scan seen at time ``t`` (s) from ``position_world`` (m) with heading ``yaw_rad``.

        REP 117: ``-inf`` everywhere when the sensor is inside (or on) a ball or box and on
        beams below ``range_min_m``, ``+inf`` for no return within ``range_max_m``; noise is
        added to finite ranges only, then clipped at 0.
        """
        o = point3(position_world)
        snapshot = world.at(t)
        if snapshot.contains(o):
            ranges = np.full(self.grid.size, -np.inf)
        else:
            ranges = self._reported(self._true_ranges(snapshot, o, yaw_rad))
        return Scan(self.grid, ranges.reshape(self.grid.shape), self.range_min_m, self.range_max_m)

    def _true_ranges(self, snapshot: Snapshot, origin: np.ndarray, yaw_rad: float) -> np.ndarray:
        """Noise-free range (m) of every beam, flat row-major, inf where nothing is hit."""
        r = ray_ranges(snapshot, origin, self.directions_world(yaw_rad))
        self._lower_to_nearest_points(r, snapshot, origin, yaw_rad)
        return r

    def _reported(self, true: np.ndarray) -> np.ndarray:
        """True ranges (m) as the sensor reports them: REP 117 limits, then noise on finite ones."""
        ranges = np.where(true < self.range_min_m, -np.inf, true)
        ranges = np.where(true > self.range_max_m, np.inf, ranges)
        if self.noise_std_m > 0.0:
            noisy = np.maximum(ranges + self._rng.normal(0.0, self.noise_std_m, true.size), 0.0)
            ranges = np.where(np.isfinite(ranges), noisy, ranges)
        return ranges

    def _lower_to_nearest_points(
        self, r: np.ndarray, snapshot: Snapshot, origin: np.ndarray, yaw_rad: float
    ) -> None:
        """Lower ``r`` in place to each obstacle's nearest-point distance on the beam holding it."""
        if self.grid.planar:
            q, valid = snapshot.nearest_points_in_plane(origin)  # q[:, 2] == origin z: el = 0
            q = q[valid]
        else:
            q = snapshot.nearest_points(origin)
        if not len(q):
            return
        v = q - origin
        dist = np.sqrt(np.einsum("ij,ij->i", v, v))
        az, el = azimuth_elevation(body_from_world(v, yaw_rad))
        idx = self.grid.beam_index(az, el)
        seen = idx >= 0
        np.minimum.at(r, idx[seen], dist[seen])
