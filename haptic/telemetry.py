"""Snapshots of the running master for the console and the recorder (SPEC §3).

:func:`snapshot` reads what the loop last published (frozen set point and render results, the
device's counters) without locks and without touching the device, so a 10-30 Hz poller can
call it while the 1 kHz loop runs; :func:`boundary_outline` is the E-DKB along horizontal
display bearings, what the console draws and the recorder keeps of each boundary.

Costs on the 2-core development machine (Python 3.11, numpy 2.4, median / p99 of 2000 calls):
``snapshot`` of a running loop with a link and a vehicle view 24 / 47 us (the link's latency
percentiles are refreshed at most every ``LATENCY_REFRESH_S``, ~0.5 ms when they are);
``boundary_outline`` with 72 bearings of a 1081-beam 270-degree scan (1082 rows) 116 / 228 us
(halfspace), 14 / 29 us (radial). A Python thread doing this beside the loop competes for the
GIL (a 20 Hz thread raised the loop's period error p99 from 3-16 us to 80-560 us), so the
master records from the loop's own slack instead (``haptic.app``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
import weakref
from typing import Any, Protocol

import numpy as np

from ebsm.boundary import Boundary, radial_bounds_mps
from ebsm.geometry import TWO_PI, azimuth_elevation
from firmware_iface import vehicle_messages as vm
from haptic.loop import HapticLoop

LATENCY_REFRESH_S = 1.0
"""The link's latency percentiles (a partition of its last 1024 samples) are taken at most this
often, s; the counters are read at every snapshot."""
_HAS_CLEARANCE = int(vm.StateFlag.HAS_CLEARANCE)
_HAS_POSITION = int(vm.StateFlag.HAS_POSITION)
_SENSOR_STALE = int(vm.StateFlag.SENSOR_STALE)
_OFFBOARD = int(vm.StateFlag.OFFBOARD)
_AUTOPILOT_ALIVE = int(vm.StateFlag.AUTOPILOT_ALIVE)

_FACING = 1e-12
"""Rows whose normal makes ``a.u`` below this with a display bearing do not bound it."""


class LinkLike(Protocol):
    """What a snapshot reads of the vehicle link (:class:`haptic.link.MasterLink`)."""

    counters: Any

    @property
    def link_up(self) -> bool: ...

    @property
    def vehicle_alive(self) -> bool: ...

    @property
    def control(self) -> Any: ...

    def stats(self) -> dict[str, Any]: ...

    def latency_us(self) -> tuple[float | None, float | None]: ...

    def latest_state(self) -> tuple[vm.StateMessage, float] | None: ...


class ViewLike(Protocol):
    """What a snapshot reads of the vehicle view (:class:`haptic.app.VehicleView`)."""

    def as_dict(self) -> dict: ...


_latency: weakref.WeakKeyDictionary[Any, tuple[float, float | None, float | None]] = (
    weakref.WeakKeyDictionary()
)


def _num(x: Any) -> float | None:
    """A finite float, or None (JSON has no NaN or infinity)."""
    v = float(x)
    return v if math.isfinite(v) else None


def _vec(v: Any) -> list[float | None] | None:
    """A vector as a JSON list of 3 numbers (a 2-vector gets z = 0), or None."""
    if v is None:
        return None
    if isinstance(v, tuple) and len(v) == 3:  # the loop's plain-float vectors
        out = [float(v[0]), float(v[1]), float(v[2])]
        if math.isfinite(out[0] + out[1] + out[2]):
            return out
        return [_num(x) for x in out]
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.size == 2:
        a = np.array([a[0], a[1], 0.0])
    if np.isfinite(a).all():
        return a.tolist()
    return [_num(x) for x in a]


def _link_latency(link: LinkLike) -> tuple[float | None, float | None]:
    """The link's p50 and p99 latency, us, refreshed at most every ``LATENCY_REFRESH_S``."""
    wall = time.monotonic()
    cached = _latency.get(link)
    if cached is not None and wall - cached[0] < LATENCY_REFRESH_S:
        return cached[1], cached[2]
    p50, p99 = link.latency_us()
    p50 = None if p50 is None else _num(p50)
    p99 = None if p99 is None else _num(p99)
    _latency[link] = (wall, p50, p99)
    return p50, p99


def _link(link: LinkLike) -> dict[str, Any]:
    """The link's health: up, counters, latency (us), control."""
    c = link.counters
    p50, p99 = _link_latency(link)
    control = link.control
    return {
        "up": bool(link.link_up),
        "vehicle_alive": bool(link.vehicle_alive),
        "control": getattr(control, "value", str(control)),
        "scans": int(c.scans),
        "states": int(c.states),
        "setpoints": int(c.setpoints_sent),
        "dropped": int(c.dropped),
        "latency_us_p50": p50,
        "latency_us_p99": p99,
        "ebsm_differences": list(getattr(link, "ebsm_differences", ())),
    }


def _vehicle(view: ViewLike | None, link: LinkLike | None, now_s: float) -> dict[str, Any]:
    """The vehicle as the master saw it: least clearance so far and position (the view), the
    newest state's own clearance (m) and its age (s) when a link is given."""
    out: dict[str, Any] = {"min_clearance_m": None, "position": None}
    if view is not None:
        out |= view.as_dict()
        pos = out.get("position")
        out["position"] = None if pos is None else _vec(pos)
        mc = out.get("min_clearance_m")
        out["min_clearance_m"] = None if mc is None else _num(mc)
    out |= dict.fromkeys(("clearance_m", "state_age_s", "guard", "v_cmd", "nearest_m",
                          "autopilot", "autopilot_mode", "armed"))
    out |= {"sensor_stale": False, "offboard": False, "autopilot_alive": False}
    latest = link.latest_state() if link is not None else None
    if latest is not None:
        state, received_s = latest
        out["state_age_s"] = _num(now_s - received_s)
        flags = int(state.flags)
        if flags & _HAS_CLEARANCE:
            out["clearance_m"] = _num(state.clearance_m)
        if out["position"] is None and flags & _HAS_POSITION:
            out["position"] = _vec(state.position)
        out |= {
            "guard": state.guard, "v_cmd": _vec(state.v_cmd), "nearest_m": _num(state.nearest_m),
            "autopilot": state.autopilot, "autopilot_mode": state.mode,
            "armed": None if state.armed == vm.ARMED_UNKNOWN else bool(state.armed),
            "sensor_stale": bool(flags & _SENSOR_STALE),
            "offboard": bool(flags & _OFFBOARD),
            "autopilot_alive": bool(flags & _AUTOPILOT_ALIVE),
        }
    return out


def snapshot(
    loop: HapticLoop,
    link: LinkLike | None = None,
    view: ViewLike | None = None,
    *,
    now_s: float | None = None,
) -> dict[str, Any]:
    """One moment of the master as a JSON-ready dict (SI units, time ``t`` in s on the loop's
    clock, ``now_s`` or the loop's clock when omitted); ``link`` and ``vehicle`` only when a
    link or a view is given."""
    t = loop.clock() if now_s is None else now_s
    sp = loop.setpoint
    rendered = loop.last
    gains = loop.gains()
    device = loop.device
    health = device.health
    raw = device.state
    latest = loop.mailbox.latest()
    stats = loop.stats
    err_p99, err_max = stats.recent_lateness_us()
    out: dict[str, Any] = {
        "t": float(t),
        "state": (sp.state if sp is not None else loop.state).value,
        "degraded": bool(loop.degraded),
        "estop_release_pending": bool(loop.release_pending),
        "mode": loop.mode,
        "shape": loop.ebsm.shape,
        "gains": {"k_s": gains.k_s, "stiffness": gains.stiffness, "damping": gains.damping},
        "command_mode": None,
        "handle_m": None,
        "proxy_m": None,
        "command": None,
        "force_n": None,
        "gain": None,
        "penetration_m": None,
        "modulation_status": None,
        "v_ref": _vec(sp.v_ref) if sp is not None else None,
        "v_star": _vec(sp.v_star) if sp is not None else None,
        "modulated": bool(sp.modulated) if sp is not None else False,
        "energies": {"E_p": None, "E_k_hat": None, "E_d": None},
        "scan_age_s": None if latest is None else _num(t - latest[1]),
        "loop": {
            "rate_hz": _num(stats.recent_rate_hz()),
            "period_error_us_p99": _num(err_p99),
            "period_error_us_max": _num(err_max),
            "overruns": int(stats.overruns),
            "ticks": int(loop.counters.ticks),
            "stale_ticks": int(loop.counters.stale_ticks),
            "exceptions": int(loop.counters.exceptions),
        },
        "device": {
            "connected": bool(health.connected),
            "ok": bool(device.ok),
            "frames_ok": int(health.frames_ok),
            "frames_bad": int(health.frames_bad),
            "lost": int(health.lost),
            "faults": int(health.faults),
            "watchdog_trips": int(health.watchdog_trips),
            "position_m": None if raw is None else _vec(raw.position_m),
            "sensed_force_n": None if raw is None else _vec(raw.force_n),
            "status": None if raw is None else int(raw.status),
            "buttons": None if raw is None else int(raw.buttons),
        },
    }
    if rendered is not None:
        m = rendered.modulation
        out |= {
            "command_mode": rendered.mode.name.lower(),
            "handle_m": _vec(rendered.handle_m),
            "proxy_m": _vec(rendered.proxy_m),
            "command": _vec(rendered.command),
            "force_n": _vec(rendered.force_n),
            "gain": _num(rendered.gain),
            "penetration_m": _num(rendered.penetration_m),
            "modulation_status": m.status,
            "energies": {"E_p": _num(m.e_p), "E_k_hat": _num(m.e_k_hat), "E_d": _num(m.e_d)},
        }
    if link is not None:
        out["link"] = _link(link)
    if link is not None or view is not None:
        out["vehicle"] = _vehicle(view, link, t)
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class DisplayBearings:
    """``n`` horizontal bearings from straight ahead (body x) counter-clockwise: degrees,
    unit vectors (n, 3) and azimuths in [-pi, pi) as ``ebsm.geometry`` computes them, rad."""

    degrees: list[float]
    u: np.ndarray
    azimuth_rad: np.ndarray


@functools.lru_cache(maxsize=8)
def display_bearings(n: int) -> DisplayBearings:
    """The ``n`` display bearings (cached: the console and the recorder ask every poll)."""
    theta = np.arange(n) * (TWO_PI / n)
    u = np.stack((np.cos(theta), np.sin(theta), np.zeros(n)), axis=1)
    az, _ = azimuth_elevation(u)
    u.setflags(write=False)
    az.setflags(write=False)
    return DisplayBearings([360.0 * k / n for k in range(n)], u, az)


def _radial_horizontal(boundary: Boundary, az: np.ndarray) -> np.ndarray:
    """``b(u)`` of the radial table for horizontal directions of azimuths ``az``, m/s: the
    lookup of :func:`ebsm.boundary.radial_bounds_mps` on the one row that holds elevation 0,
    by bisection instead of a comparison with every edge."""
    table = boundary.radial
    radius = boundary.radius_mps
    j = 0
    if not table.planar:
        el = table.el_edges
        if not el[0] <= 0.0 <= el[-1]:
            return np.full(az.shape, radius)
        j = min(max(int(np.searchsorted(el, 0.0, side="right")) - 1, 0), el.size - 2)
    edges = table.az_edges[j]
    a0 = edges[0]
    col = np.searchsorted(edges[1:] - a0, (az - a0) % TWO_PI, side="right")
    col = np.minimum(col, table.bounds_mps.shape[1] - 1)
    return np.minimum(table.bounds_mps[j, col], radius)


def _halfspace_extent(boundary: Boundary, u: np.ndarray) -> np.ndarray:
    """``max t`` with ``t u`` in ``V`` along unit directions ``u`` (K, 3), m/s, not yet capped:
    ``min b_i / (a_i.u)`` over the rows facing ``u``. Rows with ``b_i > 0`` bound it by
    ``1 / max (a_i / b_i).u`` (one product, no division of a K x M array); the few with
    ``b_i <= 0`` (inside ``d_sf``) are taken row by row."""
    a, b = boundary.normals, boundary.bounds_mps
    t = np.full(u.shape[0], np.inf)
    pos = b > 0.0
    if pos.any():
        s = (u @ (a[pos] / b[pos, None]).T).max(axis=1)
        with np.errstate(divide="ignore"):
            t = np.where(s > 0.0, 1.0 / s, np.inf)
    if not pos.all():
        c = u @ a[~pos].T
        ratio = np.full(c.shape, np.inf)
        facing = c > _FACING
        ratio[facing] = np.broadcast_to(b[~pos], c.shape)[facing] / c[facing]
        t = np.minimum(t, ratio.min(axis=1))
    return t


def _extent_mps(boundary: Boundary, u: np.ndarray, azimuth_rad: np.ndarray | None = None
                ) -> np.ndarray:
    """``max t`` with ``t u`` in ``V`` along unit directions ``u`` (K, 3), m/s, within
    ``[-r, r]`` (``r`` the boundary's radius): halfspace by the rows, radial by the table
    (``azimuth_rad`` given: horizontal directions, looked up by bisection)."""
    radius = boundary.radius_mps
    if boundary.params.shape == "radial":
        t = (_radial_horizontal(boundary, azimuth_rad) if azimuth_rad is not None
             else radial_bounds_mps(boundary.radial, u, radius))
    elif boundary.normals.shape[0]:
        t = _halfspace_extent(boundary, u)
    else:
        t = np.full(u.shape[0], radius)
    return np.clip(t, -radius, radius)


def outline_extent_m(boundary: Boundary, k_s: float, bearings: DisplayBearings) -> np.ndarray:
    """E-DKB extent along horizontal display bearings, metres of joystick deflection, within
    ``[-k_s r, k_s r]`` (``r`` the boundary's radius): halfspace ``max t`` with ``t u`` in
    ``k_s V``; radial ``k_s b(u)``; negative where the origin itself is outside (inside
    ``d_sf``)."""
    return k_s * _extent_mps(boundary, bearings.u, bearings.azimuth_rad)


OUTLINE_BEARINGS = 72
SCAN_BINS = 120


@dataclasses.dataclass(frozen=True, eq=False)
class BoundaryViews:
    """What the console and the recording draw of one boundary, independent of ``k_s``: the
    extents (m/s) along the ``OUTLINE_BEARINGS`` display bearings from above and from the
    side (None for a planar scan), and the scan's points (:func:`scan_points`). Made once per
    boundary, where it is built (``haptic.builder``), so the loop's slack never computes
    them; :func:`views_of` finds them."""

    outline_mps: np.ndarray
    side_mps: np.ndarray | None
    scan: dict[str, Any]


_views: weakref.WeakKeyDictionary[Boundary, BoundaryViews] = weakref.WeakKeyDictionary()


def _side_bearings(n: int) -> np.ndarray:
    theta = np.arange(n) * (TWO_PI / n)
    return np.stack((np.cos(theta), np.zeros(n), np.sin(theta)), axis=1)


def boundary_views(boundary: Boundary) -> BoundaryViews:
    """The :class:`BoundaryViews` of ``boundary``, computed."""
    bearings = display_bearings(OUTLINE_BEARINGS)
    side = None
    if not boundary.radial.planar:
        side = _extent_mps(boundary, _side_bearings(OUTLINE_BEARINGS))
    return BoundaryViews(_extent_mps(boundary, bearings.u, bearings.azimuth_rad), side,
                         _scan_points(boundary, SCAN_BINS))


def attach_views(boundary: Boundary, views: BoundaryViews) -> None:
    """Remember ``views`` (made elsewhere) as those of ``boundary``."""
    _views[boundary] = views


def views_of(boundary: Boundary) -> BoundaryViews:
    """The views of ``boundary``: those attached to it, else computed once and kept (for as
    long as the boundary lives)."""
    views = _views.get(boundary)
    if views is None:
        views = _views[boundary] = boundary_views(boundary)
    return views


def boundary_outline(boundary: Boundary, k_s: float, n: int = OUTLINE_BEARINGS
                     ) -> dict[str, Any]:
    """The E-DKB seen from above: its extent (m of joystick deflection, to 0.1 um) along ``n``
    evenly spaced horizontal bearings (degrees from body x, counter-clockwise), with the
    scan's nearest return; JSON-ready."""
    bearings = display_bearings(n)
    extent_mps = (views_of(boundary).outline_mps if n == OUTLINE_BEARINGS
                  else _extent_mps(boundary, bearings.u, bearings.azimuth_rad))
    extent = np.round(k_s * extent_mps, 7)
    lam = boundary.nearest_lambda_m
    bearing = boundary.nearest_bearing
    finite = math.isfinite(lam)
    params = boundary.params
    return {
        "shape": params.shape,
        "k_s": float(k_s),
        "n": n,
        "bearing_deg": bearings.degrees,
        "extent_m": extent.tolist(),
        "radius_m": float(k_s * boundary.radius_mps),
        "d_sf_m": float(params.d_sf),
        "v_max_mps": float(params.v_max),
        "rows": int(boundary.normals.shape[0]),
        "rejected": int(boundary.rejected),
        "nearest": {
            "lambda_m": float(lam) if finite else None,
            "bearing": [float(bearing[0]), float(bearing[1]), float(bearing[2])]
            if finite else None,
            "azimuth_rad": float(math.atan2(bearing[1], bearing[0])) if finite else None,
        },
    }


def side_outline(boundary: Boundary, k_s: float, n: int = OUTLINE_BEARINGS) -> dict[str, Any]:
    """The E-DKB seen from the side (the body x-z plane, for 3-D): its extent (m of joystick
    deflection) along ``n`` bearings from body x toward body z (degrees); JSON-ready."""
    side = views_of(boundary).side_mps if n == OUTLINE_BEARINGS else None
    if side is None:
        side = _extent_mps(boundary, _side_bearings(n))
    extent = np.round(k_s * side, 7)
    return {"n": n, "bearing_deg": [360.0 * k / n for k in range(n)],
            "extent_m": extent.tolist(), "radius_m": float(k_s * boundary.radius_mps)}


def scan_points(boundary: Boundary, bins: int = SCAN_BINS) -> dict[str, Any]:
    """The measured returns behind the boundary seen from above, the nearest per azimuth bin
    (``bins`` over a full turn): azimuth (rad, from body x counter-clockwise) and horizontal
    range (m) of each bin that holds a finite return; JSON-ready, for the console's scan."""
    return views_of(boundary).scan if bins == SCAN_BINS else _scan_points(boundary, bins)


def _scan_points(boundary: Boundary, bins: int) -> dict[str, Any]:
    measured = ~boundary.assumed & np.isfinite(boundary.lambda_m)
    a = boundary.normals[measured]
    lam = boundary.lambda_m[measured]
    if lam.size == 0:
        return {"azimuth_rad": [], "range_m": []}
    az = np.arctan2(a[:, 1], a[:, 0])
    horizontal = lam * np.hypot(a[:, 0], a[:, 1])
    k = ((az + math.pi) * (bins / TWO_PI)).astype(int) % bins
    nearest = np.full(bins, np.inf)
    np.minimum.at(nearest, k, horizontal)
    keep = np.isfinite(nearest)
    centres = (np.arange(bins) + 0.5) * (TWO_PI / bins) - math.pi
    return {"azimuth_rad": np.round(centres[keep], 4).tolist(),
            "range_m": np.round(nearest[keep], 4).tolist()}
