"""Snapshots of the running master for the console and the recorder (SPEC §3).

:func:`snapshot` reads what the loop last published (frozen set point and render results, the
device's counters) without locks and without touching the device, so a 10-30 Hz poller can
call it while the 1 kHz loop runs; :func:`boundary_outline` is the E-DKB along horizontal
display bearings, what the console draws and the recorder keeps of each boundary.

Costs on the 2-core development machine (Python 3.11, numpy 2.4, median / p99 of 2000 calls):
``snapshot`` of a running loop with a link and a vehicle view 24 / 47 us (the link's latency
percentiles are refreshed at most every ``LATENCY_REFRESH_S``, ~0.5 ms when they are). The
impedance rendering's passivity counts add about a sixth (an impedance loop without a link,
on a slower machine: 91 against 78 us median with ``passivity = "off"``).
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
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from ebsm.boundary import Boundary
from ebsm.extent import extent_mps
from ebsm.geometry import TWO_PI
from ebsm.vec3 import vec3
from firmware_iface import vehicle_messages as vm
from firmware_iface.scheduling import Scheduling
from haptic import frame
from haptic.frame import Vec, num

if TYPE_CHECKING:  # the loop's types only: a writer or a live view process needs no loop
    from haptic.loop import HapticLoop, LoopView
    from haptic.render import Rendered

LATENCY_REFRESH_S = 1.0
"""The link's latency percentiles (a partition of its last 1024 samples) are taken at most this
often, s; the counters are read at every snapshot."""
_HAS_CLEARANCE = int(vm.StateFlag.HAS_CLEARANCE)
_HAS_POSITION = int(vm.StateFlag.HAS_POSITION)



class LinkLike(Protocol):
    """What a snapshot reads of the vehicle link (:class:`haptic.link.master.MasterLink`)."""

    counters: Any
    vehicle: str | None
    params: Any
    clock_estimate: Any
    lead_s: float | None

    @property
    def link_up(self) -> bool: ...

    @property
    def vehicle_alive(self) -> bool: ...

    @property
    def control(self) -> Any: ...

    def stats(self) -> dict[str, Any]: ...

    def latency_us(self) -> tuple[float | None, float | None]: ...

    def rtt_ms(self) -> tuple[float | None, float | None]: ...

    def scan_age_s(self, now_s: float | None = None) -> float | None: ...

    def latest_state(self) -> tuple[vm.StateMessage, float] | None: ...


class ViewLike(Protocol):
    """What a snapshot reads of the vehicle view (:class:`haptic.session.VehicleView`)."""

    def as_dict(self) -> dict: ...


_latency: weakref.WeakKeyDictionary[Any, tuple[float, float | None, float | None]] = (
    weakref.WeakKeyDictionary()
)


def _vec(v: Any) -> Vec | None:
    """A vector as a frame's list of 3 numbers (a 2-vector gets z = 0), or None."""
    if v is None:
        return None
    x, y, z = vec3(v)
    return [x, y, z] if math.isfinite(x + y + z) else [num(x), num(y), num(z)]


def _link_latency(link: LinkLike) -> tuple[float | None, float | None]:
    """The link's p50 and p99 latency, us, refreshed at most every ``LATENCY_REFRESH_S``."""
    wall = time.monotonic()
    cached = _latency.get(link)
    if cached is not None and wall - cached[0] < LATENCY_REFRESH_S:
        return cached[1], cached[2]
    p50, p99 = link.latency_us()
    p50 = None if p50 is None else num(p50)
    p99 = None if p99 is None else num(p99)
    _latency[link] = (wall, p50, p99)
    return p50, p99


def link_health(link: LinkLike) -> frame.LinkHealth:
    """The link's health: up, counters, latency (us), the round trip and the clock (ms), the
    prediction's lead (ms), control."""
    c = link.counters
    p50, p99 = _link_latency(link)
    rtt50, rtt99 = link.rtt_ms()
    control = link.control
    offset = getattr(link.clock_estimate, "offset_ns", None)
    lead = link.lead_s
    return frame.LinkHealth(
        up=bool(link.link_up), vehicle_alive=bool(link.vehicle_alive),
        control=getattr(control, "value", str(control)), scans=int(c.scans),
        states=int(c.states), setpoints=int(c.setpoints_sent), dropped=int(c.dropped),
        lost=int(c.lost), reordered=int(c.reordered),
        latency_us_p50=p50, latency_us_p99=p99,
        rtt_ms_p50=None if rtt50 is None else num(rtt50),
        rtt_ms_p99=None if rtt99 is None else num(rtt99),
        rtt_high=rtt50 is not None and rtt50 > link.params.rtt_warn_ms,
        clock_offset_ms=None if offset is None else num(offset / 1e6),
        predict_lead_ms=None if lead is None else num(lead * 1e3),
        ebsm_differences=list(getattr(link, "ebsm_differences", ())))


def _from_state_message(state: vm.StateMessage) -> dict[str, Any]:
    """The vehicle fields declared as read from the state message or its flags."""
    out: dict[str, Any] = {}
    flags = int(state.flags)
    for f in frame.fields_of(frame.Vehicle):
        if "flag" in f.metadata:
            out[f.name] = bool(flags & f.metadata["flag"])
        elif "state" in f.metadata:
            value = getattr(state, f.metadata["state"] or f.name)
            out[f.name] = (value if isinstance(value, str | None) else
                           _vec(value) if isinstance(value, tuple) else num(value))
    return out


def vehicle(view: ViewLike | None, link: LinkLike | None, now_s: float) -> frame.Vehicle:
    """The vehicle as the master saw it: least clearance so far and position (the view), the
    newest state's own fields, clearance (m) and age (s) when a link is given."""
    out: dict[str, Any] = {"sensor_stale": False, "offboard": False, "autopilot_alive": False}
    if view is not None:
        seen = view.as_dict()
        out["position"] = _vec(seen.get("position"))
        mc = seen.get("min_clearance_m")
        out["min_clearance_m"] = None if mc is None else num(mc)
    latest = link.latest_state() if link is not None else None
    if latest is not None:
        state, received_s = latest
        out["state_age_s"] = num(now_s - received_s)
        flags = int(state.flags)
        if flags & _HAS_CLEARANCE:
            out["clearance_m"] = num(state.clearance_m)
        if out.get("position") is None and flags & _HAS_POSITION:
            out["position"] = _vec(state.position)
        out |= _from_state_message(state)
        out["armed"] = None if state.armed == vm.ARMED_UNKNOWN else bool(state.armed)
    return frame.Vehicle(**out)


def _rendered(r: Rendered | None) -> dict[str, Any]:
    """The frame's fields of one tick's rendering (none before the first)."""
    if r is None:
        return {"energies": frame.Energies()}
    m = r.modulation
    return {"command_mode": r.mode.name.lower(), "handle_m": _vec(r.handle_m),
            "proxy_m": _vec(r.proxy_m), "command": _vec(r.command), "force_n": _vec(r.force_n),
            "gain": num(r.gain), "penetration_m": num(r.penetration_m),
            "modulation_status": m.status,
            "energies": frame.Energies(num(m.e_p), num(m.e_k_hat), num(m.e_d))}


def _passivity(v: LoopView) -> frame.Passivity | None:
    """The rendering's passivity observer and controller (None when it has none)."""
    p = v.passivity
    if p is None:
        return None
    c = p.counts
    return frame.Passivity(
        mode=p.mode, energy_j=num(c.energy_j), min_energy_j=num(c.min_energy_j),
        damping_nspm=num(c.damping_nspm), acted_ticks=int(c.acted_ticks),
        saturated_ticks=int(c.saturated_ticks), ticks=int(c.ticks), saturated=bool(p.saturated),
        wall_updates=int(c.wall_updates), wall_injected_j=num(c.wall_injected_j))


def _device(v: LoopView) -> frame.DeviceHealth:
    h, raw = v.device_health, v.device_state
    return frame.DeviceHealth(
        connected=bool(h.connected), ok=bool(v.device_ok), frames_ok=int(h.frames_ok),
        frames_bad=int(h.frames_bad), lost=int(h.lost), faults=int(h.faults),
        watchdog_trips=int(h.watchdog_trips),
        position_m=None if raw is None else _vec(raw.position_m),
        sensed_force_n=None if raw is None else _vec(raw.force_n),
        status=None if raw is None else int(raw.status),
        buttons=None if raw is None else int(raw.buttons))


def _scheduling(s: Scheduling | None, wait: str) -> frame.LoopScheduling | None:
    """The loop thread's scheduling as the frame carries it (None before the loop runs)."""
    if s is None:
        return None
    return frame.LoopScheduling(s.policy, s.priority, s.how, s.reason, s.revoked, s.cpu, wait)


def telemetry_frame(loop: HapticLoop, link: LinkLike | None = None,
                    view: ViewLike | None = None, *, now_s: float | None = None
                    ) -> frame.TelemetryFrame:
    """One moment of the master (time ``t`` in s on the loop's clock, ``now_s`` or the
    loop's clock when omitted); ``link`` and ``vehicle`` only when a link or a view is
    given."""
    t = loop.clock() if now_s is None else now_s
    v = loop.view()
    sp, c = v.setpoint, v.counters
    return frame.TelemetryFrame(
        t=float(t), vehicle_name=None if link is None else link.vehicle, state=v.state.value,
        degraded=bool(v.degraded),
        estop_release_pending=bool(v.release_pending), mode=v.mode, shape=v.shape,
        gains=frame.Gains(v.gains.k_s, v.gains.stiffness, v.gains.damping),
        v_ref=_vec(sp.v_ref) if sp is not None else None,
        v_star=_vec(sp.v_star) if sp is not None else None,
        modulated=bool(sp.modulated) if sp is not None else False,
        scan_age_s=_scan_age_s(v, link, t),
        loop=frame.LoopHealth(num(v.rate_hz), num(v.lateness_us[0]), num(v.lateness_us[1]),
                              int(v.overruns), int(c.ticks), int(c.stale_ticks),
                              int(c.exceptions), _scheduling(v.scheduling, loop.haptic.wait)),
        device=_device(v), passivity=_passivity(v),
        link=None if link is None else link_health(link),
        vehicle=None if link is None and view is None else vehicle(view, link, t),
        **_rendered(v.rendered))


def _scan_age_s(v: LoopView, link: LinkLike | None, t: float) -> float | None:
    """The newest boundary's scan's age at ``t`` on this master's clock (the link's, through
    the clock offset), else the time since it arrived; None before one."""
    if v.scan_stamp_s is None:
        return None
    age = None if link is None else link.scan_age_s(t)
    return num(t - v.scan_stamp_s if age is None else age)


def fleet_frame(link: Any, now_s: float | None = None) -> frame.Fleet:
    """The fleet as the link heard it (:meth:`haptic.link.master.MasterLink.fleet_vehicles`) and
    the vehicle it flies."""
    selected = link.vehicle
    return frame.Fleet(selected, [
        frame.FleetEntry(v.name, v.name == selected, v.holder, v.guard, v.hovering,
                         None if v.nearest_m is None else num(v.nearest_m),
                         None if v.scan_age_s is None else num(v.scan_age_s), _vec(v.position),
                         None if v.yaw_rad is None else num(v.yaw_rad))
        for v in link.fleet_vehicles(now_s)])


def snapshot(loop: HapticLoop, link: LinkLike | None = None, view: ViewLike | None = None,
             *, now_s: float | None = None) -> dict[str, Any]:
    """:func:`telemetry_frame` as its JSON-ready message (:func:`haptic.frame.as_message`)."""
    return frame.as_message(telemetry_frame(loop, link, view, now_s=now_s))


@dataclasses.dataclass(frozen=True, eq=False)
class DisplayBearings:
    """``n`` horizontal bearings from straight ahead (body x) counter-clockwise: degrees and
    unit vectors (n, 3)."""

    degrees: list[float]
    u: np.ndarray


@functools.lru_cache(maxsize=8)
def display_bearings(n: int) -> DisplayBearings:
    """The ``n`` display bearings (cached: the console and the recorder ask every poll)."""
    theta = np.arange(n) * (TWO_PI / n)
    u = np.stack((np.cos(theta), np.sin(theta), np.zeros(n)), axis=1)
    u.setflags(write=False)
    return DisplayBearings([360.0 * k / n for k in range(n)], u)


def outline_extent_m(boundary: Boundary, k_s: float, bearings: DisplayBearings) -> np.ndarray:
    """E-DKB extent along horizontal display bearings, metres of joystick deflection, within
    ``[-k_s r, k_s r]`` (``r`` the boundary's radius): halfspace ``max t`` with ``t u`` in
    ``k_s V``; radial ``k_s b(u)``; negative where the origin itself is outside (inside
    ``d_sf``)."""
    return k_s * extent_mps(boundary, bearings.u)


OUTLINE_BEARINGS = 72
SCAN_BINS = 120


@dataclasses.dataclass(frozen=True, eq=False)
class BoundaryViews:
    """What the console and the recording draw of one boundary, independent of ``k_s``: the
    extents (m/s) along the ``OUTLINE_BEARINGS`` display bearings from above and from the
    side (None for a planar scan), and the scan's points (:func:`scan_points`). Made once per
    boundary, where it is built (``haptic.link.builder``), so the loop's slack never computes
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
        side = extent_mps(boundary, _side_bearings(OUTLINE_BEARINGS))
    return BoundaryViews(extent_mps(boundary, bearings.u), side,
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
    reach_mps = (views_of(boundary).outline_mps if n == OUTLINE_BEARINGS
                 else extent_mps(boundary, bearings.u))
    extent = np.round(k_s * reach_mps, 7)
    lam = boundary.nearest_lambda_m
    bearing = boundary.nearest_bearing
    finite = math.isfinite(lam)
    params = boundary.params
    nearest = (frame.Nearest(float(lam), _vec(bearing), math.atan2(bearing[1], bearing[0]))
               if finite else frame.Nearest())
    return frame.as_message(frame.Outline(
        shape=params.shape, k_s=float(k_s), n=n, bearing_deg=bearings.degrees,
        extent_m=extent.tolist(), radius_m=float(k_s * boundary.radius_mps),
        d_sf_m=float(params.d_sf), v_max_mps=float(params.v_max),
        rows=int(boundary.normals.shape[0]), rejected=int(boundary.rejected), nearest=nearest))


def side_outline(boundary: Boundary, k_s: float, n: int = OUTLINE_BEARINGS) -> dict[str, Any]:
    """The E-DKB seen from the side (the body x-z plane, for 3-D): its extent (m of joystick
    deflection) along ``n`` bearings from body x toward body z (degrees); JSON-ready."""
    side = views_of(boundary).side_mps if n == OUTLINE_BEARINGS else None
    if side is None:
        side = extent_mps(boundary, _side_bearings(n))
    extent = np.round(k_s * side, 7)
    return frame.as_message(frame.SideOutline(
        n, [360.0 * k / n for k in range(n)], extent.tolist(), float(k_s * boundary.radius_mps)))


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
        return frame.as_message(frame.ScanPoints([], []))
    az = np.arctan2(a[:, 1], a[:, 0])
    horizontal = lam * np.hypot(a[:, 0], a[:, 1])
    k = ((az + math.pi) * (bins / TWO_PI)).astype(int) % bins
    nearest = np.full(bins, np.inf)
    np.minimum.at(nearest, k, horizontal)
    keep = np.isfinite(nearest)
    centres = (np.arange(bins) + 0.5) * (TWO_PI / bins) - math.pi
    return frame.as_message(frame.ScanPoints(np.round(centres[keep], 4).tolist(),
                                             np.round(nearest[keep], 4).tolist()))
