"""The simulated vehicle as a zenoh node (``haptic vehicle-sim``, SPEC §4, §7).

A real-time physics loop steps the world, the scanner (at ``[scanner] rate_hz``, binned into
``bins`` azimuth bins when set) and the velocity tracking at a fixed rate, sleeping until just
before each step and spinning the rest. Set points come from the master holding control; when
none arrives within ``vehicle_setpoint_timeout_s`` the vehicle hovers (zero velocity set
point): liveliness alone is not a safety mechanism.

Arbitration: the first master to ask the control queryable holds control; it is released when
that master's liveliness token disappears, when it asks to release, or when it sends no set
point for ``control_release_s``. Set points of other masters are ignored and counted.
The control queryable takes JSON ``{"master_id": 7, "action": "acquire" | "release"}`` and
answers ``{"granted": bool, "holder": id | null, "reason": str, "vehicle": id, "clock_id": str}``.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from ebsm.geometry import ScanGrid
from ebsm.scan import Scan, summarize
from firmware_iface import vehicle_messages as vm
from firmware_iface.zenoh_session import LinkParams, clock_id, open_session
from sim_device.closed_loop import Scenario, scan_grid
from sim_device.params import VehicleNodeParams
from sim_device.scanner import Scanner
from sim_device.vehicle import Vehicle, yaw_matrix

ZERO3 = np.zeros(3)


@dataclasses.dataclass
class NodeCounters:
    """Event counts of the vehicle node."""

    setpoints: int = 0
    ignored: int = 0
    reordered: int = 0
    hover_events: int = 0
    scans: int = 0
    states: int = 0
    late_resets: int = 0
    late_estops: int = 0
    releases: dict[str, int] = dataclasses.field(default_factory=dict)
    rejected: dict[str, int] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class _Accepted:
    v_star_body: np.ndarray
    flags: int
    received_s: float


class VehicleNode:
    """World, scanner and vehicle of ``scenario`` served over zenoh; :meth:`run` blocks.

    ``ready`` is set once the session and every declaration are up; :meth:`stop` ends the run
    early. ``clock`` (s, monotonic) paces the physics and times the set points out.
    """

    def __init__(
        self,
        link: LinkParams,
        scenario: Scenario,
        node: VehicleNodeParams | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        sc = scenario
        self.link = link
        self.scenario = sc
        self.node = node or VehicleNodeParams()
        self.clock = clock
        self.keys = link.keys
        self.counters = NodeCounters()
        self.ready = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.dt_s = 1.0 / self.node.physics_hz if self.node.physics_hz > 0 else sc.dt_s
        self.scanner = Scanner(
            scan_grid(sc.scanner),
            sc.scanner.range_min,
            sc.scanner.range_max,
            sc.scanner.noise_std,
            sc.scanner.seed,
        )
        s = sc.scanner
        self.summary_grid: ScanGrid | None = (
            ScanGrid.from_fov(s.fov_deg, s.bins, s.rows, s.fov_el_deg) if s.bins > 0 else None
        )
        pos, vel = np.zeros(3), np.zeros(3)
        pos[: sc.dims] = sc.vehicle.position[: sc.dims]
        vel[: sc.dims] = sc.vehicle.velocity[: sc.dims]
        self.vehicle = Vehicle(pos, vel, sc.vehicle.tracking, sc.vehicle.tau)
        self.yaw_rad = math.radians(sc.vehicle.yaw_deg)
        self._rot = yaw_matrix(self.yaw_rad)
        self._clock_id = clock_id()
        self._holder: int | None = None
        self._last_holder: int | None = None
        self._holder_seen_s = -math.inf
        self._last_seq = -1
        self._accepted: _Accepted | None = None
        self.hovering = True
        self._scan_seq = 0
        self._state_seq = 0
        self._scan_pub: Any = None
        self._state_pub: Any = None

    @property
    def holder(self) -> int | None:
        """The master id holding control, or None."""
        return self._holder

    def stop(self) -> None:
        """Ask :meth:`run` to return after the current step."""
        self._stop.set()

    def run(self, duration_s: float | None = None) -> dict[str, Any]:
        """Serve the vehicle for ``duration_s`` (default: the scenario's; infinity: until
        stopped) or until :meth:`stop`;
        returns the summary of ``sim_device.closed_loop.run`` plus ``link`` counters."""
        duration = self.scenario.duration_s if duration_s is None else duration_s
        k = self.keys
        with open_session(self.link) as session:
            live = session.liveliness()
            pub = dict(express=True, priority=zenoh.Priority.REAL_TIME,
                       congestion_control=zenoh.CongestionControl.DROP)
            self._scan_pub = session.declare_publisher(k.scan, **pub)
            self._state_pub = session.declare_publisher(k.state, **pub)
            entities = [
                session.declare_subscriber(k.setpoint, self._on_setpoint),
                session.declare_queryable(k.control, self._on_control),
                live.declare_subscriber(
                    k.alive("master") + "/*", self._on_master_alive, history=True
                ),
                live.declare_token(k.alive("vehicle")),
            ]
            self.ready.set()
            try:
                return self._physics(duration)
            finally:
                self.ready.clear()
                for e in reversed(entities):
                    e.undeclare()

    def _physics(self, duration_s: float) -> dict[str, Any]:
        sc, dt = self.scenario, self.dt_s
        ticks = range(round(duration_s / dt)) if math.isfinite(duration_s) else itertools.count()
        scan_every = (
            1 if sc.scanner.rate_hz <= 0 else max(1, round(1.0 / (sc.scanner.rate_hz * dt)))
        )
        state_every = max(1, round(1.0 / (self.node.state_rate_hz * dt)))
        radius = sc.ebsm.vehicle_radius
        veh = self.vehicle
        min_dist = sc.world.clearance(veh.position_m, 0.0) - radius
        min_time, path, max_speed = 0.0, 0.0, 0.0
        clearance = min_dist
        spin = self.node.spin_us * 1e-6
        t0 = self.clock()
        done = 0
        for step in ticks:
            if self._stop.is_set():
                break
            deadline = t0 + step * dt
            now = self._wait_until(deadline, spin)
            if now - deadline > self.node.max_lag_s:
                t0 = now - step * dt
                self.counters.late_resets += 1
            t = step * dt
            if step % scan_every == 0:
                self._publish_scan(t)
            v_body = self._command(now)
            before = veh.position_m
            veh.step(self._rot @ v_body, dt)
            clearance = sc.world.clearance(veh.position_m, t + dt) - radius
            if clearance < min_dist:
                min_dist, min_time = clearance, t + dt
            path += float(np.linalg.norm(veh.position_m - before))
            max_speed = max(max_speed, float(np.linalg.norm(veh.velocity_mps)))
            if step % state_every == 0:
                self._publish_state(clearance)
            done += 1
        return {
            "scenario": sc.name,
            "shape": sc.ebsm.shape,
            "steps": done,
            "min_distance": float(min_dist) if math.isfinite(min_dist) else None,
            "min_distance_time": round(min_time, 9),
            "collision": bool(min_dist <= 0.0),
            "final_position": [float(v) for v in veh.position_m],
            "final_speed": float(np.linalg.norm(veh.velocity_mps)),
            "path_length": path,
            "max_speed": max_speed,
            "link": self.link_stats(),
        }

    def link_stats(self) -> dict[str, Any]:
        """The node's link counters: set points accepted, ignored (not the holder),
        reordered, hover events (set point timeouts), scans and states sent, rejections."""
        c = self.counters
        with self._lock:
            return {
                "setpoints": c.setpoints,
                "ignored": c.ignored,
                "reordered": c.reordered,
                "hover_events": c.hover_events,
                "scans": c.scans,
                "states": c.states,
                "late_resets": c.late_resets,
                "late_estops": c.late_estops,
                "releases": dict(c.releases),
                "rejected": dict(c.rejected),
                "holder": self._holder,
            }

    def _wait_until(self, deadline: float, spin_s: float) -> float:
        """Sleep until ``spin_s`` before ``deadline``, then spin; returns the clock (s)."""
        now = self.clock()
        if deadline - now > spin_s:
            self._stop.wait(deadline - now - spin_s)
        now = self.clock()
        while now < deadline:
            now = self.clock()
        return now

    def _command(self, now: float) -> np.ndarray:
        """The body-frame velocity set point (m/s) of this step: the holder's, or hover."""
        with self._lock:
            if (
                self._holder is not None
                and now - self._holder_seen_s > self.node.control_release_s
            ):
                self._release_locked("silent")
            acc = self._accepted
        fresh = acc is not None and now - acc.received_s < self.link.vehicle_setpoint_timeout_s
        if not fresh or acc is None or acc.flags & vm.SetpointFlag.ESTOP:
            if not self.hovering:
                self.counters.hover_events += 1
            self.hovering = True
            return ZERO3
        self.hovering = False
        return acc.v_star_body

    def _publish_scan(self, t: float) -> None:
        scan: Scan = self.scanner.scan(
            self.scenario.world, t, self.vehicle.position_m, self.yaw_rad
        )
        if self.summary_grid is not None:
            scan = summarize(scan, self.summary_grid)
        msg = vm.ScanMessage(time.monotonic_ns(), self._scan_seq, scan)
        self._scan_seq += 1
        self._scan_pub.put(vm.encode_scan(msg))
        self.counters.scans += 1

    def _publish_state(self, clearance_m: float) -> None:
        v_body = self._rot.T @ self.vehicle.velocity_mps
        flags = vm.StateFlag.HAS_POSITION | vm.StateFlag.HAS_CLEARANCE
        if self.hovering:
            flags |= vm.StateFlag.HOVERING
        msg = vm.StateMessage(
            time.monotonic_ns(),
            self._state_seq,
            tuple(float(v) for v in v_body),
            tuple(float(v) for v in self.vehicle.position_m),
            float(clearance_m) if math.isfinite(clearance_m) else math.nan,
            int(flags),
        )
        self._state_seq += 1
        self._state_pub.put(vm.encode_state(msg))
        self.counters.states += 1

    def _count(self, table: dict[str, int], reason: str) -> None:
        table[reason] = table.get(reason, 0) + 1

    def _release_locked(self, why: str) -> None:
        self._last_holder = self._holder
        self._holder = None
        self._accepted = None
        self._count(self.counters.releases, why)

    def _on_setpoint(self, sample: zenoh.Sample) -> None:
        now = self.clock()
        msg = vm.decode(sample.payload.to_bytes(), vm.Kind.SETPOINT)
        with self._lock:
            if isinstance(msg, vm.Rejected):
                self._count(self.counters.rejected, msg.reason)
                return
            if self._holder is None or msg.master_id != self._holder:
                if msg.master_id == self._last_holder and msg.flags & vm.SetpointFlag.ESTOP:
                    self.counters.late_estops += 1  # its stop overtaken by its release
                    return
                self.counters.ignored += 1
                return
            if msg.seq <= self._last_seq:
                self.counters.reordered += 1
                return
            self._last_seq = msg.seq
            self._holder_seen_s = now
            self._accepted = _Accepted(np.array(msg.v_star, dtype=float), msg.flags, now)
            self.counters.setpoints += 1

    def _on_control(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        answer = self._control_answer(payload)
        answer.update(vehicle=self.link.vehicle, clock_id=self._clock_id)
        query.reply(query.key_expr, json.dumps(answer).encode())

    def _control_answer(self, payload: bytes) -> dict[str, Any]:
        try:
            request = json.loads(payload)
            master = request["master_id"]
            action = request.get("action", "acquire")
            if not isinstance(master, int) or isinstance(master, bool) or master < 0:
                raise TypeError("master_id")
            if action not in ("acquire", "release"):
                raise ValueError("action")
        except (ValueError, KeyError, TypeError, AttributeError):
            with self._lock:
                self._count(self.counters.rejected, "control request malformed")
            return {"granted": False, "holder": self._holder,
                    "reason": 'bad request: expected {"master_id": int, "action": "acquire"}'}
        with self._lock:
            holder = self._holder
            if action == "release":
                if holder == master:
                    self._release_locked("asked")
                return {"granted": False, "holder": self._holder, "reason": "released"}
            if holder is None:
                self._holder = master
                self._holder_seen_s = self.clock()
                self._last_seq = -1
                self._accepted = None
                return {"granted": True, "holder": master, "reason": "granted"}
            if holder == master:
                return {"granted": True, "holder": master, "reason": "granted"}
            return {
                "granted": False,
                "holder": holder,
                "reason": f"vehicle {self.link.vehicle} is controlled by master {holder}",
            }

    def _on_master_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.DELETE:
            return
        ident = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if self._holder is not None and ident == str(self._holder):
                self._release_locked("liveliness lost")
