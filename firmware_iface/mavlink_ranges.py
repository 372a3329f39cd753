"""Range data in MAVLink's terms (``OBSTACLE_DISTANCE``, ``DISTANCE_SENSOR``) and our scans
(SPEC §9), both ways; pure functions on message fields, no connection.

In: ``OBSTACLE_DISTANCE`` holds up to 72 uint16 distances in cm, bin ``j`` at the clockwise
angle ``angle_offset + j * increment`` (``increment_f`` wins over ``increment`` when non-zero;
negative is counterclockwise), from forward in ``MAV_FRAME_BODY_FRD`` or from north in
``MAV_FRAME_GLOBAL``/``MAV_FRAME_LOCAL_NED`` (then rotated by the vehicle's yaw). ``UINT16_MAX``
is unknown, ``max_distance + 1`` (anything above ``max_distance``) free, below
``min_distance`` unknown; a 0 reading is counted and taken as unknown (ArduPilot skips it too).
``DISTANCE_SENSOR`` orientations 0-7 are 45-degree sectors clockwise from forward,
``PITCH_90`` up and ``PITCH_270`` down. Both become REP 117 scan grids (NaN unknown, +inf free).

Out: a scan as ``OBSTACLE_DISTANCE`` in ``MAV_FRAME_BODY_FRD``, 72 bins of 5 degrees centred on
forward + 5 j clockwise with ``increment_f`` set, cm, ``max_distance + 1`` where free,
``UINT16_MAX`` where unknown, 0 only where the scan says "closer than the sensor can measure".
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from ebsm.geometry import ScanGrid, azimuth_elevation, wrap_angle
from ebsm.scan import Scan, summarize
from firmware_iface.frames import clockwise_to_azimuth, north_to_azimuth, wrap_pi

UINT16_MAX = 65535
OBSTACLE_BINS = 72
OBSTACLE_INCREMENT_DEG = 5.0
MAV_FRAME_GLOBAL = 0
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_FRD = 12
NORTH_ALIGNED = (MAV_FRAME_GLOBAL, MAV_FRAME_LOCAL_NED)
SENSOR_YAW_315 = 7
SENSOR_PITCH_90 = 24
SENSOR_PITCH_270 = 25
SECTOR_DEG = 45.0
RING = ScanGrid.from_fov(360.0, OBSTACLE_BINS)
"""Our 72-bin grid: beam ``k`` at azimuth ``-180 + 5 k`` degrees (counterclockwise)."""


class RangeError(ValueError):
    """A range message that cannot be read (its one-line reason is the counted rejection)."""


def _cm_limits(min_cm: int, max_cm: int) -> tuple[int, int]:
    if not 0 <= min_cm < max_cm < UINT16_MAX:
        raise RangeError("range limits absurd")
    return min_cm, max_cm


def _reading_m(d_cm: np.ndarray, min_cm: int, max_cm: int) -> tuple[np.ndarray, int]:
    """Ranges (m, REP 117) of raw cm readings, and how many were 0."""
    d = d_cm.astype(float)
    zero = d == 0.0
    out = np.where(d == UINT16_MAX, np.nan,
                   np.where(d > max_cm, np.inf, np.where(d < max(min_cm, 1), np.nan, d / 100.0)))
    return out, int(np.count_nonzero(zero))


def scan_from_obstacle_distance(
    distances: Sequence[int],
    increment_deg: int,
    increment_f_deg: float,
    angle_offset_deg: float,
    min_cm: int,
    max_cm: int,
    frame: int,
    yaw_ned_rad: float | None,
) -> tuple[Scan, int]:
    """Our scan (body frame, REP 117) of an ``OBSTACLE_DISTANCE``, and the count of 0 readings;
    :class:`RangeError` says why a message cannot be read (no increment, an unknown frame, a
    north-aligned one without the vehicle's yaw, absurd limits or angles)."""
    min_cm, max_cm = _cm_limits(int(min_cm), int(max_cm))
    inc = float(increment_f_deg) if increment_f_deg else float(increment_deg)
    if not math.isfinite(inc) or inc == 0.0 or abs(inc) > 360.0:
        raise RangeError("increment invalid")
    if not math.isfinite(angle_offset_deg):
        raise RangeError("angle_offset not finite")
    raw = np.asarray(distances, dtype=np.int64).reshape(-1)[:OBSTACLE_BINS]
    n = min(raw.size, max(1, int(360.0 / abs(inc) + 0.5)))
    if frame == MAV_FRAME_BODY_FRD:
        first = clockwise_to_azimuth(math.radians(angle_offset_deg))
    elif frame in NORTH_ALIGNED:
        if yaw_ned_rad is None:
            raise RangeError("north-aligned ranges without the vehicle's attitude")
        if not math.isfinite(yaw_ned_rad):
            raise RangeError("north-aligned ranges with a vehicle yaw that is not finite")
        first = north_to_azimuth(math.radians(angle_offset_deg), yaw_ned_rad)
    else:
        raise RangeError(f"frame {frame} unsupported")
    ranges, zeros = _reading_m(raw[:n], min_cm, max_cm)
    step = -math.radians(inc)  # counterclockwise step of our azimuth
    if step < 0.0:  # clockwise bins: ascending azimuths run from the last bin back to the first
        ranges = ranges[::-1]
        first, step = first + step * (n - 1), -step
    first = wrap_pi(first)
    if n * step >= 2.0 * math.pi - 1e-9:  # a whole turn: start at the first bin from -180 deg
        shift = math.floor((first + math.pi) / step + 1e-9) % n
        ranges, first = np.roll(ranges, shift), first - shift * step
        if first < -math.pi - 1e-9:
            ranges, first = np.roll(ranges, -1), first + step
    grid = ScanGrid(first + step * np.arange(n), np.zeros(1))
    return Scan(grid, ranges[None, :], min_cm / 100.0, max_cm / 100.0), zeros


def _horizontal(scan: Scan) -> Scan:
    """A 3-D scan seen as a planar one (every row projected onto the horizon, the nearest
    return per bearing): what a 2-D ``OBSTACLE_DISTANCE`` can say of it."""
    if scan.grid.planar:
        return scan
    bearings = scan.grid.bearings().reshape(-1, 3)
    az, _ = azimuth_elevation(bearings)
    return Scan(ScanGrid(np.sort(az), np.zeros(1)), scan.ranges_m.reshape(1, -1)[
        :, np.argsort(az)], scan.range_min_m, scan.range_max_m)


def obstacle_distance_fields(scan: Scan, max_cm: int | None = None) -> dict:
    """The fields of an ``OBSTACLE_DISTANCE`` (``MAV_FRAME_BODY_FRD``, 72 x 5 degrees,
    ``increment_f`` set) holding ``scan``: the nearest return of each bin."""
    flat = _horizontal(scan)
    rmax = scan.range_max_m if math.isfinite(scan.range_max_m) else 655.33
    max_cm = max_cm or int(min(round(rmax * 100.0), UINT16_MAX - 2))
    min_cm = max(1, min(round(scan.range_min_m * 100.0), max_cm - 1))
    binned = summarize(flat, RING).ranges_m[0]
    # bin j (clockwise 5 j from forward) is our beam at azimuth -5 j: k = (36 - j) mod 72
    per_bin = binned[(OBSTACLE_BINS // 2 - np.arange(OBSTACLE_BINS)) % OBSTACLE_BINS]
    with np.errstate(invalid="ignore"):
        cm = np.where(np.isnan(per_bin), UINT16_MAX,
                      np.where(np.isneginf(per_bin), 0,
                               np.where(per_bin * 100.0 > max_cm, max_cm + 1,
                                        np.clip(np.round(per_bin * 100.0), min_cm, max_cm))))
    return {
        "distances": [int(v) for v in cm],
        "increment": int(OBSTACLE_INCREMENT_DEG),
        "min_distance": min_cm,
        "max_distance": max_cm,
        "increment_f": OBSTACLE_INCREMENT_DEG,
        "angle_offset": 0.0,
        "frame": MAV_FRAME_BODY_FRD,
    }


@dataclasses.dataclass
class _Sector:
    range_m: float
    received_s: float


RING_STEP_DEG = 5.0
RING_AZIMUTHS_RAD = np.radians(-180.0 + RING_STEP_DEG * np.arange(round(360.0 / RING_STEP_DEG)))
"""The bearings of the sector ring's scan (REP 103 azimuths, every 5 degrees)."""
RING_SECTORS = (np.round(-np.degrees(RING_AZIMUTHS_RAD) / SECTOR_DEG) % 8).astype(int)
"""The DISTANCE_SENSOR orientation (45 k degrees clockwise) that each ring bearing lies in."""


class SectorRing:
    """``DISTANCE_SENSOR`` readings gathered into a scan: 8 horizontal sectors of 45 degrees
    (orientation ``k`` at ``45 k`` clockwise from forward) and, once such sensors have spoken,
    straight up (``PITCH_90``) and down (``PITCH_270``). A reading older than the ring's
    timeout is unknown again.

    A sector's reading is the nearest return anywhere in its 45 degrees (ArduPilot's proximity
    sectors, our own :func:`distance_sensor_fields`), so it is given to every bearing of the
    sector (``RING_AZIMUTHS_RAD``, 9 per sector): on the centre bearing alone, an obstacle near
    the sector's edge would have been met up to 1 / cos 22.5 = 8 % faster than Eq. (3)
    allows."""

    def __init__(self, timeout_s: float) -> None:
        self.timeout_s = timeout_s
        self._sectors: dict[int, _Sector] = {}

    def update(self, orientation: int, current_cm: int, min_cm: int, max_cm: int,
               now_s: float) -> int:
        """Fold in one reading; returns 1 when it was a 0 reading (counted), else 0;
        :class:`RangeError` for an orientation that is not a sector, up or down."""
        if not (0 <= orientation <= SENSOR_YAW_315
                or orientation in (SENSOR_PITCH_90, SENSOR_PITCH_270)):
            raise RangeError(f"orientation {orientation} unsupported")
        min_cm, max_cm = _cm_limits(int(min_cm), int(max_cm))
        (value,), zeros = _reading_m(np.array([int(current_cm)]), min_cm, max_cm)
        self._sectors[orientation] = _Sector(float(value), now_s)
        return zeros

    @property
    def horizontal(self) -> bool:
        """True once any of the 8 horizontal sectors has spoken (a lone downward range finder,
        as every PX4 has, makes no ring)."""
        return any(0 <= k <= SENSOR_YAW_315 for k in self._sectors)

    def _value(self, key: int, now_s: float) -> float:
        s = self._sectors.get(key)
        return s.range_m if s is not None and now_s - s.received_s < self.timeout_s else math.nan

    def vertical(self, now_s: float) -> tuple[float | None, float | None]:
        """The up and down ranges (m, REP 117; NaN when old; None when never heard)."""
        return tuple(self._value(k, now_s) if k in self._sectors else None  # type: ignore
                     for k in (SENSOR_PITCH_90, SENSOR_PITCH_270))

    def scan(self, now_s: float) -> Scan | None:
        """The ring as a scan, with the up and down rows once heard (None before any
        horizontal sector)."""
        if not self.horizontal:
            return None
        ring = np.array([self._value(k, now_s) for k in range(8)])[RING_SECTORS]
        flat = Scan(ScanGrid(RING_AZIMUTHS_RAD, np.zeros(1)), ring[None, :])
        return with_vertical(flat, *self.vertical(now_s))


def with_vertical(scan: Scan, up_m: float | None, down_m: float | None) -> Scan:
    """A planar ``scan`` with a row straight up and one straight down added where given
    (DISTANCE_SENSOR ``PITCH_90`` / ``PITCH_270``: one range for every bearing)."""
    if up_m is None and down_m is None:
        return scan
    beams = scan.grid.azimuth_rad.size
    rows, elevations = [scan.ranges_m[0]], [0.0]
    if up_m is not None:
        rows.append(np.full(beams, up_m))
        elevations.append(0.5 * math.pi)
    if down_m is not None:
        rows.insert(0, np.full(beams, down_m))
        elevations.insert(0, -0.5 * math.pi)
    return Scan(ScanGrid(scan.grid.azimuth_rad, np.array(elevations)), np.array(rows),
                scan.range_min_m, scan.range_max_m)


def distance_sensor_fields(scan: Scan, orientation: int, max_cm: int | None = None) -> dict:
    """The fields of a ``DISTANCE_SENSOR`` for one 45-degree sector ``orientation`` (0-7) of a
    scan: the nearest return within the sector (cm; ``max_distance + 1`` when free)."""
    flat = _horizontal(scan)
    rmax = scan.range_max_m if math.isfinite(scan.range_max_m) else 655.33
    max_cm = max_cm or int(min(round(rmax * 100.0), UINT16_MAX - 2))
    min_cm = max(1, min(round(scan.range_min_m * 100.0), max_cm - 1))
    centre = clockwise_to_azimuth(math.radians(SECTOR_DEG * orientation))
    inside = np.abs(wrap_angle(flat.grid.azimuth_rad - centre)) <= math.radians(SECTOR_DEG / 2)
    r = flat.ranges_m[0][inside]
    known = r[~np.isnan(r)]
    if known.size == 0:
        current = max_cm + 1
    else:
        nearest = float(known.min())
        current = 0 if nearest == -math.inf else (
            max_cm + 1 if nearest * 100.0 > max_cm else int(np.clip(round(nearest * 100.0),
                                                                    min_cm, max_cm)))
    return {"min_distance": min_cm, "max_distance": max_cm, "current_distance": int(current),
            "orientation": int(orientation)}
