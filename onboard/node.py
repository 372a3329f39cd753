"""The onboard node (``haptic vehicle``, SPEC §9): the guard where the sensor is.

At ``[onboard] rate_hz`` the node polls its adapters, builds the boundary from its own freshest
scan, and sends the autopilot ``v_cmd = guard(v_in, boundary)`` (``ebsm.guard``): the master's
latest accepted set point while fresh, else 0, so that a hovering vehicle still discharges away
from an obstacle that closes in; a stale scan of its own gives zero velocity. The master is one
link and one busy PC away; the node does not depend on it for safety. It identifies its
autopilot's velocity response from its own commands and the velocity reported
(``onboard.response``) and, with ``[onboard] response_s = "auto"``, builds the boundary from
where the vehicle would come to rest, so that a lagging autopilot still stops at ``d_sf``.

Toward the master the node owns the zenoh side (SPEC §7): scan summaries out, set points in
(``onboard.control``: control arbitration bound to the grant's key), state out (with the
guard's status, ``v_cmd`` and the nearest range), liveliness, and a queryable with its
``[ebsm]``, which is authoritative: the master compares its own with it at connect.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from ebsm.boundary import Boundary, build_boundary
from ebsm.geometry import ScanGrid
from ebsm.guard import NO_SETPOINT, SENSOR_STALE, STATUSES, GuardStep, guard
from ebsm.params import EbsmParams
from ebsm.scan import Scan, nearer, predicted, seen_from, summarize
from firmware_iface import vehicle_messages as vm
from firmware_iface.frames import body_flu_to_enu, enu_to_body_flu
from firmware_iface.realtime import TickStats, run_fixed_rate
from firmware_iface.zenoh_session import LinkParams, clock_id, open_session
from onboard.adapters import Adapter, AutopilotAdapter, AutopilotStatus, SensorAdapter
from onboard.control import ControlArbiter
from onboard.params import AUTO, OnboardParams
from onboard.response import Drift, ResponseEstimator, ResponseModel, changed

ZERO3 = np.zeros(3)


def _rounded(value: float) -> float | None:
    """``value`` to 4 decimals for a JSON summary (None when not a number)."""
    return round(value, 4) if math.isfinite(value) else None


@dataclasses.dataclass
class NodeCounters:
    """What the node did (beyond the arbitration's own counts)."""

    scans: int = 0
    states: int = 0
    hover_events: int = 0
    clock_pings: int = 0
    """Clock pings answered (``haptic.link.clock``)."""
    boundary_failures: int = 0
    guard: dict[str, int] = dataclasses.field(default_factory=lambda: dict.fromkeys(STATUSES, 0))


class OnboardNode:
    """One vehicle's guard and zenoh side; :meth:`run` blocks until :meth:`stop`, a duration
    or an exception. ``catch_up`` (simulated adapters) replays missed steps in simulated time
    instead of skipping them."""

    def __init__(
        self,
        link: LinkParams,
        ebsm: EbsmParams,
        onboard: OnboardParams,
        sensor: SensorAdapter,
        autopilot: AutopilotAdapter,
        summary_grid: ScanGrid | None = None,
        catch_up: bool = False,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.link = link
        self.ebsm = ebsm
        self.params = onboard
        self.sensor = sensor
        self.autopilot = autopilot
        self.summary_grid = summary_grid
        self.catch_up = catch_up
        self.clock = clock
        self.keys = link.keys
        self.control = ControlArbiter(link.keys.vehicle, onboard.control_release_s,
                                      onboard.setpoint_timeout_s, clock)
        self.counters = NodeCounters()
        self.stats = TickStats(1.0 / onboard.rate_hz)
        self.ready = threading.Event()
        self._stop = threading.Event()
        self._clock_id = clock_id()
        self._boundary: Boundary | None = None
        self._reading_seq = -1
        self._scan_age_s = math.nan
        """Age (s) of the scan the guard last used, at its last step (NaN before one)."""
        self._last: GuardStep | None = None
        self._had_setpoint = False
        self._scan_seq = 0
        self._state_seq = 0
        self._state_every = max(1, round(onboard.rate_hz / onboard.state_rate_hz))
        self._steps = 0
        self._scan_pub: Any = None
        self._problems: set[str] = set()
        self._state_pub: Any = None
        self._clock_pub: Any = None
        self._response = ResponseEstimator(onboard.rate_hz)
        self._drift = Drift(onboard.rate_hz)
        self._response_said: ResponseModel | None = None
        self._velocity_seq = -1

    @property
    def adapters(self) -> list[Adapter]:
        """The distinct adapters (one object may be sensor and autopilot)."""
        return [self.sensor] if self.sensor is self.autopilot else [self.sensor, self.autopilot]

    @property
    def last_step(self) -> GuardStep | None:
        """The guard's latest step."""
        return self._last

    @property
    def hovering(self) -> bool:
        """True while the guard has no fresh set point (v_in = 0)."""
        last = self._last
        return last is None or last.status in (NO_SETPOINT, SENSOR_STALE) or not self._had_setpoint

    def stop(self) -> None:
        """Ask :meth:`run` to return after the current step."""
        self._stop.set()

    def run(self, duration_s: float | None = None) -> dict[str, Any]:
        """Serve for ``duration_s`` seconds (None or infinity: until :meth:`stop`); the summary
        (SPEC §6 from a simulated vehicle, plus ``link``, ``guard`` and ``autopilot``)."""
        duration = None if duration_s is None or not math.isfinite(duration_s) else duration_s
        opened: list[Adapter] = []
        try:
            for adapter in self.adapters:
                adapter.open()
                opened.append(adapter)
            with open_session(self.link) as session:
                entities = self._declare(session)
                self.ready.set()
                try:
                    self._loop(duration)
                finally:
                    self.ready.clear()
                    self._safe_stop()
                    for e in reversed(entities):
                        e.undeclare()
            return self.summary()
        finally:
            for adapter in reversed(opened):
                adapter.close()

    def _declare(self, session: zenoh.Session) -> list[Any]:
        k = self.keys
        live = session.liveliness()
        pub = dict(express=True, priority=zenoh.Priority.REAL_TIME,
                   congestion_control=zenoh.CongestionControl.DROP,
                   reliability=zenoh.Reliability.BEST_EFFORT)
        self._scan_pub = session.declare_publisher(k.scan, **pub)
        self._state_pub = session.declare_publisher(k.state, **pub)
        self._clock_pub = session.declare_publisher(k.clock_reply, **pub)
        return [
            self._scan_pub, self._state_pub, self._clock_pub,
            session.declare_subscriber(k.setpoint, self._on_setpoint),
            session.declare_subscriber(k.clock, self._on_clock),
            session.declare_queryable(k.control, self._on_control),
            session.declare_queryable(k.onboard, self._on_onboard),
            live.declare_subscriber(k.alive("master") + "/*", self._on_master_alive,
                                    history=True),
            live.declare_token(k.alive("vehicle")),
        ]

    def _loop(self, duration_s: float | None) -> None:
        rate = self.params.rate_hz
        catchup = round(self.params.sim_catchup_s * rate) if self.catch_up else 0
        run_fixed_rate(self.step, rate, self._stop.is_set, 0.0, duration_s, self.stats,
                       max_catchup=catchup, clock=self.clock)

    def step(self, now_s: float, dt_s: float) -> GuardStep:
        """One guard step at ``now_s`` (the node's clock) after ``dt_s`` of (simulated) time."""
        for adapter in self.adapters:
            adapter.poll(now_s, dt_s)
        status = self.autopilot.status()
        self._observe(status, now_s)
        reading = self.sensor.reading()
        if reading is not None and reading.seq != self._reading_seq:
            self._reading_seq = reading.seq
            self._new_scan(reading.scan, now_s, status, reading.age_s)
        fresh = reading is not None and reading.age_s < self.ebsm.scan_timeout
        self._scan_age_s = math.nan if reading is None else float(reading.age_s)
        v_in = self.control.setpoint(now_s)
        if v_in is None and self._had_setpoint:
            self.counters.hover_events += 1
        self._had_setpoint = v_in is not None
        hint = () if self._last is None else self._last.active
        result = guard(v_in, self._boundary if fresh else None, hint)
        self.autopilot.command(result.v_cmd, now_s)
        self._response.command(now_s, result.v_cmd)
        self._last = result
        self.counters.guard[result.status] += 1
        if self._steps % self._state_every == 0:
            self._publish_state(result, now_s)
        self._steps += 1
        return result

    def response(self) -> ResponseModel:
        """The autopilot's velocity response as the node knows it now (``onboard.response``):
        identified once confident, else the conservative prior (``confident`` False)."""
        return self._response.model()

    def _observe(self, status: AutopilotStatus, now_s: float) -> None:
        """Feed the response identification a new velocity reading while the autopilot flies
        our set points (a gap restarts its window), and log the model when it settles and
        whenever it changes."""
        flying = status.alive and status.offboard and not status.held
        if not flying or status.velocity_body is None:
            self._response.pause()
            self._drift.clear()
            return
        if status.velocity_seq != self._velocity_seq:
            self._velocity_seq = status.velocity_seq
            v = np.asarray(status.velocity_body, dtype=float)
            self._response.velocity(now_s, v)
            if status.position_world is not None and status.yaw_world_rad is not None:
                self._drift.reading(now_s, np.asarray(status.position_world, dtype=float),
                                    np.array(body_flu_to_enu(tuple(v), status.yaw_world_rad)))
        model = self._response.model()
        if changed(self._response_said, model, 2.0 / self.params.rate_hz):
            self._response_said = model
            print(f"vehicle: {model.line()}", file=sys.stderr, flush=True)

    def _new_scan(self, scan: Scan, now_s: float, status: AutopilotStatus,
                  age_s: float) -> None:
        try:
            self._boundary = build_boundary(self._ahead(scan, now_s, status, age_s), self.ebsm)
        except Exception:
            self._boundary = None
            self.counters.boundary_failures += 1
        summary = scan if self.summary_grid is None else summarize(scan, self.summary_grid)
        msg = vm.ScanMessage(time.monotonic_ns(), self._scan_seq, summary)
        self._scan_seq += 1
        if self._scan_pub is not None:
            self._scan_pub.put(vm.encode_scan(msg))
        self.counters.scans += 1
        self.autopilot.ranges_out(scan, now_s)

    def _ahead(self, scan: Scan, now_s: float, status: AutopilotStatus, age_s: float) -> Scan:
        """The scan the guard builds its boundary from (docs/method.md, "Lag").

        ``response_s = "auto"``: the ranges from where the vehicle will come to rest if every
        command from now on is zero (``ebsm.scan.seen_from`` the identified model's distance
        in flight, plus what the vehicle flew since the scan was taken), so that it stops at
        ``d_sf`` whatever its autopilot's lag, less a margin for the estimator's drift
        (:meth:`_drift_margin_m`). A number: the ranges predicted that far ahead
        at the vehicle's velocity (``ebsm.scan.predicted``; 0: the scan itself)."""
        lead = self.params.response_s
        velocity = status.velocity_body
        if lead == AUTO:
            v, drift = self._motion(now_s, status)
            path = v if drift is None else v + drift
            rest = seen_from(scan, self._response.in_flight_m(now_s, v, drift)
                             + path * max(age_s, 0.0))
            return nearer(rest, self._drift_margin_m())
        if lead > 0.0 and velocity is not None:
            return predicted(scan, np.asarray(velocity), lead)
        return scan

    def _drift_margin_m(self) -> float:
        """m kept from everything for the reported position's drift that the prediction does
        not foresee: its RMS over the flight times the response time (``L + tau`` flown)."""
        rms = self._drift.rms_mps
        return self._response.flown().lag_s * rms if math.isfinite(rms) else 0.0

    def _motion(self, now_s: float, status: AutopilotStatus) -> tuple[np.ndarray,
                                                                       np.ndarray | None]:
        """The body velocity (m/s) the prediction starts from (the reported one, else the
        last command), and the drift of the reported position apart from it
        (``onboard.response.Drift``, body frame; None when unknown)."""
        if status.velocity_body is None:
            last = ZERO3.copy() if self._last is None else np.asarray(self._last.v_cmd, float)
            return last, None
        drift = self._drift.velocity(now_s)
        v = np.asarray(status.velocity_body, dtype=float)
        if drift is None or status.yaw_world_rad is None:
            return v, None
        return v, np.array(enu_to_body_flu(tuple(drift), status.yaw_world_rad))

    def _publish_state(self, result: GuardStep, now_s: float) -> None:
        status = self.autopilot.status()
        flags = 0
        velocity = status.velocity_body or (0.0, 0.0, 0.0)
        position = status.position_world or (math.nan, math.nan, math.nan)
        if status.position_world is not None:
            flags |= vm.StateFlag.HAS_POSITION
        if math.isfinite(status.clearance_m):
            flags |= vm.StateFlag.HAS_CLEARANCE
        if result.status == SENSOR_STALE:
            flags |= vm.StateFlag.SENSOR_STALE
        if self.hovering:
            flags |= vm.StateFlag.HOVERING
        if status.alive:
            flags |= vm.StateFlag.AUTOPILOT_ALIVE
        if status.offboard:
            flags |= vm.StateFlag.OFFBOARD
        if "ATTITUDE" in status.missing:
            flags |= vm.StateFlag.NO_ATTITUDE
        if "ranges" in status.missing:
            flags |= vm.StateFlag.NO_RANGES
        if status.held and status.alive:
            flags |= vm.StateFlag.SETPOINTS_HELD
        if self.control.holder is not None:
            flags |= vm.StateFlag.CONTROLLED
        if status.attitude_world is not None:
            flags |= vm.StateFlag.HAS_ATTITUDE
        response = self._response.model()
        if response.confident:
            flags |= vm.StateFlag.RESPONSE_IDENTIFIED
        self._log_problems(status.problems + self._wire_problems())
        boundary = self._boundary
        nearest = math.inf if boundary is None else boundary.nearest_lambda_m
        msg = vm.StateMessage(
            time.monotonic_ns(), self._state_seq, tuple(float(v) for v in velocity),
            tuple(float(v) for v in position), float(status.clearance_m), int(flags),
            tuple(float(v) for v in result.v_cmd), float(nearest), result.status,
            status.kind, status.mode, status.armed,
            status.attitude_world or (1.0, 0.0, 0.0, 0.0), self._scan_age_s,
            response.dead_time_s, response.tau_s, response.fit_error,
        )
        self._state_seq += 1
        if self._state_pub is not None:
            self._state_pub.put(vm.encode_state(msg))
        self.counters.states += 1

    def _wire_problems(self) -> tuple[str, ...]:
        """One line per other wire version a master's set points came in (refused)."""
        reasons = self.control.counters.rejected.copy()  # one C call: safe beside its writer
        return tuple(f"set points refused: {r}" for r in reasons if r.startswith("wire version"))

    def _log_problems(self, problems: tuple[str, ...]) -> None:
        """Say each new problem of the autopilot once on stderr (the log), and when it is
        gone."""
        now = set(problems)
        for line in sorted(now - self._problems):
            print(f"vehicle: {line}", file=sys.stderr, flush=True)
        for line in sorted(self._problems - now):
            print(f"vehicle: resolved: {line}", file=sys.stderr, flush=True)
        self._problems = now

    def _safe_stop(self) -> None:
        """The last word to the autopilot: zero velocity, for one more step (if it is still
        there to hear it)."""
        with contextlib.suppress(Exception):
            self.autopilot.command(ZERO3.copy(), self.clock())
            for adapter in self.adapters:
                adapter.poll(self.clock(), 1.0 / self.params.rate_hz)

    def _on_setpoint(self, sample: zenoh.Sample) -> None:
        self.control.on_setpoint(sample.payload.to_bytes(), self.clock())

    def _on_clock(self, sample: zenoh.Sample) -> None:
        """Answer a master's clock ping at once, stamped on this node's clock (the reply goes
        to every master flying this vehicle; each keeps its own)."""
        now_ns = time.monotonic_ns()
        msg = vm.decode(sample.payload.to_bytes(), vm.Kind.CLOCK)
        if not isinstance(msg, vm.ClockMessage) or msg.reply:
            self.control.reject("clock ping malformed" if isinstance(msg, vm.ClockMessage)
                                else f"clock: {msg.reason}")
            return
        pub = self._clock_pub
        if pub is not None:
            pub.put(vm.encode_clock(msg.answer(now_ns)))
            self.counters.clock_pings += 1

    def _on_control(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        answer = self.control.answer(payload)
        answer.update(vehicle=self.keys.vehicle, clock_id=self._clock_id)
        query.reply(query.key_expr, json.dumps(answer).encode())

    def _on_onboard(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, json.dumps(self.description()).encode())

    def description(self) -> dict[str, Any]:
        """What the onboard queryable answers: the node's ``[ebsm]`` (authoritative),
        ``[onboard]`` and the wire version."""
        return {"vehicle": self.keys.vehicle, "version": vm.VERSION,
                "ebsm": dataclasses.asdict(self.ebsm), "onboard": dataclasses.asdict(self.params)}

    def _on_master_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            self.control.master_gone(str(sample.key_expr).rsplit("/", 1)[-1])

    def summary(self) -> dict[str, Any]:
        """SPEC §6 keys from a simulated vehicle's adapter, plus ``link`` (set points, scans,
        states, arbitration), ``guard`` (steps per status) and ``autopilot``."""
        c = self.counters
        status = self.autopilot.status()
        out: dict[str, Any] = {}
        for adapter in self.adapters:
            out |= adapter.summary()
        return out | {
            "link": self.control.stats() | {"scans": c.scans, "states": c.states,
                                            "hover_events": c.hover_events,
                                            "clock_pings": c.clock_pings},
            "guard": {"steps": dict(c.guard), "rate_hz": self.stats.report().rate_hz,
                      "boundary_failures": c.boundary_failures},
            "autopilot": {"kind": status.kind, "mode": status.mode, "armed": status.armed,
                          "alive": status.alive, "offboard": status.offboard,
                          "response": self.response().summary()
                          | {"drift_rms_mps": _rounded(self._drift.rms_mps),
                             "drift_jumps": self._drift.jumps,
                             "drift_margin_m": round(self._drift_margin_m(), 4)}}
            | {k: v for a in self.adapters for k, v in a.stats().items()},
        }
