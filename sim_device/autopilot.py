"""The autopilot double (SPEC §9, ``haptic autopilot-sim``): a simulated copter with a range
sensor that speaks MAVLink 2 over a pymavlink connection the way PX4 or ArduCopter does, so the
onboard node can be tested and demonstrated without a flight controller.

Every rule is taken from the MAVLink facts (``notes/mavlink_facts.md``, cited as "facts §n"),
which quote the autopilots' own sources:

- HEARTBEAT as the autopilot, with the flavour's ``custom_mode`` and ``base_mode`` (facts
  §1.5, §2.3); ATTITUDE and LOCAL_POSITION_NED from the simulation (ENU, FLU) in NED, FRD.
- Modes and arming: ``MAV_CMD_DO_SET_MODE`` (COMMAND_LONG or COMMAND_INT), the SET_MODE
  message and ``MAV_CMD_COMPONENT_ARM_DISARM``, answered with COMMAND_ACK as each autopilot
  answers (facts §1.4, §2.3).
- SET_POSITION_TARGET_LOCAL_NED checked as each autopilot checks it (targets, frames, type
  mask; facts §1.1, §2.1) and flown only in OFFBOARD (PX4) or GUIDED (ArduCopter): the
  velocity is tracked as the scenario's ``[vehicle] tracking`` says; in every other mode the
  vehicle holds (zero velocity). The double flies velocity set points only: targets that
  use a position or an acceleration alone are counted as unsupported and it holds.
- PX4's offboard loss (``COM_OF_LOSS_T``, then Position mode; facts §1.3) and ArduCopter's
  ``GUID_TIMEOUT`` (zero velocity, stays in GUIDED; facts §2.2).
- A range sensor: the scenario's scanner in the scenario's world, sent as OBSTACLE_DISTANCE
  (PX4 style) or as eight DISTANCE_SENSOR sectors (ArduPilot's proximity style); the
  companion's own OBSTACLE_DISTANCE is received, validated as the autopilot would and kept.
- MAVLink 2 signing both ways when a key is set: unsigned or badly signed messages are
  refused and counted (facts §4.5).

The physics runs in simulated time: each step advances it by exactly ``1 / physics_hz`` and
sends what is due by then, so rates hold whatever the machine does. The loop sleeps until the
wall-clock deadline of the next step; a late loop runs its steps back to back until it has
caught up, and one more than ``max_lag_s`` behind re-anchors its clock (counted). Messages
are taken as they arrive: the connection is drained (bounded) every step.

Simplifications: the heading is the scenario's fixed ``yaw_deg`` (yaw set points are
ignored), the vehicle holds in every mode other than OFFBOARD / GUIDED (a LAND or RTL does not
move it), arming needs no checks, an armed vehicle is flying (so disarming needs the force
value) and a disarmed one holds where it is.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ebsm.scan import Scan
from firmware_iface import mavlink_link as ml
from firmware_iface.frames import body_flu_to_ned, enu_to_ned, frd_to_flu, ned_to_enu, ned_yaw
from firmware_iface.mavlink_ranges import (
    MAV_FRAME_BODY_FRD,
    RangeError,
    distance_sensor_fields,
    obstacle_distance_fields,
    scan_from_obstacle_distance,
)
from sim_device.closed_loop import Scenario, scenario_scanner, scenario_vehicle
from sim_device.pacing import PaceCounters, run_paced, run_ready, stopped_by_signals
from sim_device.summary import RunTracker

FLAVOURS = ("px4", "ardupilot")
DEFAULT_URL = "udpout:127.0.0.1:14540"
"""Like PX4 SITL: send to the companion's port 14540 (the node listens on
``udpin:0.0.0.0:14540``)."""
RANGES = ("auto", "obstacle_distance", "distance_sensor", "none")

MAV_MODE_FLAG_AUTO = 4
MAV_MODE_FLAG_GUIDED = 8
MAV_MODE_FLAG_STABILIZE = 16
MAV_MODE_FLAG_MANUAL_INPUT = 64
MAV_CMD_COMPONENT_ARM_DISARM = 400
MSG_ID_SET_MODE = 11
FORCE_MAGIC = 21196
"""``param2`` of ``MAV_CMD_COMPONENT_ARM_DISARM`` that forces arming or disarming."""
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_SEVERITY_CRITICAL = 2
MAV_SEVERITY_WARNING = 4
MAV_DISTANCE_SENSOR_LASER = 0
PROXIMITY_SENSOR_ID_START = 10
"""ArduPilot's ``id`` of the first proximity sector it sends as DISTANCE_SENSOR."""
STATUSTEXT_LEN = 50
MAV_COMP_ID_MISSIONPLANNER = 190
RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED",
                4: "FAILED"}
COMMAND_NAMES = {ml.MAV_CMD_DO_SET_MODE: "DO_SET_MODE",
                 MAV_CMD_COMPONENT_ARM_DISARM: "COMPONENT_ARM_DISARM",
                 MSG_ID_SET_MODE: "SET_MODE"}

# POSITION_TARGET_TYPEMASK (facts §3): per-axis "ignore" bits and ArduPilot's groups (§2.1)
POS_BITS = (1, 2, 4)
VEL_BITS = (8, 16, 32)
ACC_BITS = (64, 128, 256)
POS_GROUP, VEL_GROUP, ACC_GROUP = 0x007, 0x038, 0x1C0
FORCE_SET = 0x200

PX4_AUTO = 4
PX4_AUTO_LOITER = 3
PX4_AUTO_MISSION = 4
PX4_POSCTL_SLOW = 2
_STAB = MAV_MODE_FLAG_MANUAL_INPUT | MAV_MODE_FLAG_STABILIZE
_AUTO = MAV_MODE_FLAG_AUTO | MAV_MODE_FLAG_STABILIZE | MAV_MODE_FLAG_GUIDED
PX4_BASE_FLAGS = {1: _STAB, 2: _STAB, 3: _STAB, 4: _AUTO, 5: MAV_MODE_FLAG_MANUAL_INPUT,
                  6: _AUTO, 7: _STAB}
"""PX4's ``base_mode`` bits per main mode, besides CUSTOM_MODE_ENABLED and SAFETY_ARMED
(facts §1.5; MANUAL of a multicopter is stabilised)."""
PX4_AUTO_EXTERNAL = frozenset(range(11, 19))
PX4_AUTO_SUBS = frozenset({2, 3, 4, 5, 6, 8, 9}) | PX4_AUTO_EXTERNAL
"""AUTO sub-modes Commander knows (facts §1.4; any other is "Unsupported auto mode"). The
double flies TAKEOFF, LOITER, RTL, LAND, FOLLOW_TARGET and PRECLAND as a hover; MISSION needs
a mission and EXTERNAL1-8 a registered mode, so it refuses both."""
ARDUCOPTER_NUMBERS = frozenset({0, 1, 2, 3, 4, 5, 6, 7, 9, 11, 13, 14, 15, 16, 17, 18, 19, 20,
                                21, 22, 23, 24, 25, 26, 27, 28})
"""ArduCopter's ``Mode::Number`` values (facts §2.3); any other is "No such mode"."""
ARDUCOPTER_GUIDED_FLAG = frozenset({3, 4, 5, 6, 7, 16, 17, 19, 21, 23})
"""Modes whose HEARTBEAT ``base_mode`` has GUIDED_ENABLED (facts §2.3)."""


def _positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be > 0, got {value!r}")


def _non_negative(name: str, value: float) -> None:
    if not (math.isfinite(value) and value >= 0.0):
        raise ValueError(f"{name} must be >= 0, got {value!r}")


@dataclasses.dataclass(frozen=True)
class DoubleOptions:
    """How the double behaves; the defaults are the autopilots' defaults where they have one.

    ``sysid``/``compid``: the autopilot's MAVLink ids. Rates (Hz, of simulated time):
    ``physics_hz`` the physics step, ``telemetry_hz`` ATTITUDE and LOCAL_POSITION_NED,
    ``heartbeat_hz``, ``ranges_hz`` the range sensor (0 turns a stream off).
    ``offboard_loss_s`` is PX4's ``COM_OF_LOSS_T``, ``guided_timeout_s`` ArduCopter's
    ``GUID_TIMEOUT``. ``signing_key_path``: a 32-byte key (raw or 64 hex digits) turns MAVLink
    2 signing on both ways. ``max_messages_per_step`` bounds the messages taken per step (a
    flood cannot starve the physics); ``max_lag_s``: a loop further behind re-anchors.
    ``ranges``: ``"auto"`` is OBSTACLE_DISTANCE for PX4 and DISTANCE_SENSOR sectors for
    ArduPilot; ``"none"`` (or ``ranges_hz = 0``) sends no ranges. ``start_mode``: a mode name
    of the flavour (``"POSCTL"``, ``"OFFBOARD"``, ``"AUTO.LOITER"``; ``"LOITER"``,
    ``"GUIDED"``...), empty for POSCTL / LOITER: the pilot has taken off and hovers.
    ``max_speed`` (m/s) bounds the speed a set point can ask for (PX4's ``MPC_XY_VEL_MAX``
    default); faster set points are scaled down and counted. ``world_from_offboard``: the
    scenario's clock (its obstacles' motion) starts when the autopilot first flies external
    set points (OFFBOARD / GUIDED), not when the double starts, so that a scene plays out the
    same however long the companion took to come up and take control (``haptic sim``).
    """

    sysid: int = 1
    compid: int = 1
    physics_hz: float = 250.0
    telemetry_hz: float = 30.0
    heartbeat_hz: float = 1.0
    ranges_hz: float = 10.0
    ranges: str = "auto"
    offboard_loss_s: float = 1.0
    guided_timeout_s: float = 3.0
    start_armed: bool = True
    start_mode: str = ""
    signing_key_path: str = ""
    baud: int = 921600
    max_messages_per_step: int = 100
    max_lag_s: float = 0.25
    max_speed: float = 12.0
    world_from_offboard: bool = False

    def __post_init__(self) -> None:
        for name in ("sysid", "compid"):
            value = getattr(self, name)
            if not 1 <= value <= 255:
                raise ValueError(f"{name} must be in 1..255, got {value!r}")
        for name in ("physics_hz", "offboard_loss_s", "guided_timeout_s", "max_lag_s",
                     "max_speed"):
            _positive(name, getattr(self, name))
        for name in ("telemetry_hz", "heartbeat_hz", "ranges_hz"):
            _non_negative(name, getattr(self, name))
            if getattr(self, name) > self.physics_hz:
                raise ValueError(f"{name} must be at most physics_hz ({self.physics_hz}), "
                                 f"got {getattr(self, name)!r}")
        if self.ranges not in RANGES:
            raise ValueError(f"ranges must be one of {', '.join(RANGES)}, got {self.ranges!r}")
        if self.max_messages_per_step < 1:
            raise ValueError(f"max_messages_per_step must be >= 1, got "
                             f"{self.max_messages_per_step!r}")


@dataclasses.dataclass
class DoubleCounters:
    """What the double saw and did. ``setpoints`` counts every SET_POSITION_TARGET_LOCAL_NED;
    each ends in exactly one of ``setpoints_accepted`` (flown), ``setpoints_ignored_mode``
    (valid, but not in OFFBOARD / GUIDED), ``setpoints_ignored_disarmed``,
    ``setpoints_wrong_target``, ``setpoints_refused_frame``, ``setpoints_refused`` (by
    reason) or ``setpoints_unsupported`` (a position or acceleration target the double does
    not fly: it holds). ``commands`` holds results by command and MAV_RESULT name."""

    setpoints: int = 0
    setpoints_accepted: int = 0
    setpoints_ignored_mode: int = 0
    setpoints_ignored_disarmed: int = 0
    setpoints_wrong_target: int = 0
    setpoints_refused_frame: int = 0
    setpoints_refused: dict[str, int] = dataclasses.field(default_factory=dict)
    setpoints_unsupported: int = 0
    setpoints_clipped: int = 0
    commands: dict[str, dict[str, int]] = dataclasses.field(default_factory=dict)
    commands_wrong_target: int = 0
    mode_changes: int = 0
    offboard_losses: int = 0
    guided_timeouts: int = 0
    bad_data: int = 0
    bad_signature: int = 0
    handler_errors: int = 0
    link_errors: int = 0
    heartbeats_sent: int = 0
    attitude_sent: int = 0
    local_position_sent: int = 0
    ranges_sent: int = 0
    statustexts_sent: int = 0
    acks_sent: int = 0
    companion_heartbeats: int = 0
    companion_obstacle_distance: int = 0
    companion_obstacle_distance_bad: dict[str, int] = dataclasses.field(default_factory=dict)
    other_messages: dict[str, int] = dataclasses.field(default_factory=dict)


def _bump(table: dict[str, int], key: str, n: int = 1) -> None:
    table[key] = table.get(key, 0) + n


def _px4_mode(name: str) -> int:
    """PX4's ``custom_mode`` of a mode name (``"POSCTL"``, ``"AUTO.LOITER"``)."""
    main_name, _, sub_name = name.upper().partition(".")
    mains = {v: k for k, v in ml.PX4_MAIN_MODES.items()}
    subs = {v: k for k, v in ml.PX4_AUTO_SUB_MODES.items()}
    if main_name not in mains or (sub_name and (main_name != "AUTO" or sub_name not in subs)):
        raise ValueError(f"unknown PX4 mode {name!r}")
    return ml.px4_custom_mode(mains[main_name], subs.get(sub_name, 0))


def _ardupilot_mode(name: str) -> int:
    numbers = {v: k for k, v in ml.ARDUCOPTER_MODES.items()}
    if name.upper() not in numbers:
        raise ValueError(f"unknown ArduCopter mode {name!r}")
    return numbers[name.upper()]


def _finite(values: tuple[float, ...]) -> bool:
    return all(math.isfinite(v) for v in values)


class AutopilotDouble:
    """A simulated PX4 (``flavour = "px4"``) or ArduCopter (``"ardupilot"``) flying
    ``scenario`` and speaking MAVLink 2 on the pymavlink connection ``url``.

    :meth:`run` opens the connection, sets ``ready`` and runs the physics loop until
    ``duration_s`` of simulated time have passed or :meth:`stop` is called (from any thread).
    ``clock`` (s, monotonic) paces the loop. :meth:`stats` and :meth:`state` may be called
    from any thread while it runs.
    """

    def __init__(self, flavour: str, scenario: Scenario, url: str = DEFAULT_URL,
                 options: DoubleOptions | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if flavour not in FLAVOURS:
            raise ValueError(f"flavour must be px4 or ardupilot, got {flavour!r}")
        opts = options or DoubleOptions()
        self.flavour = flavour
        self.scenario = scenario
        self.url = url
        self.options = opts
        self.clock = clock
        self.key = ml.signing_key(opts.signing_key_path) if opts.signing_key_path else None
        self.ranges = opts.ranges if opts.ranges != "auto" else (
            "obstacle_distance" if flavour == "px4" else "distance_sensor")
        if opts.ranges_hz == 0.0:
            self.ranges = "none"
        px4 = flavour == "px4"
        if opts.start_mode:
            start = _px4_mode(opts.start_mode) if px4 else _ardupilot_mode(opts.start_mode)
        else:
            start = ml.px4_custom_mode(ml.PX4_POSCTL) if px4 else ml.ARDUCOPTER_LOITER
        self.custom_mode = start
        self.armed = bool(opts.start_armed)
        self.counters = DoubleCounters()
        self.ready = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.dt_s = 1.0 / opts.physics_hz
        sc = scenario
        self.scanner = scenario_scanner(sc)
        self.vehicle = scenario_vehicle(sc)
        self.yaw_enu_rad = math.radians(sc.vehicle.yaw_deg)
        self.yaw_ned_rad = ned_yaw(self.yaw_enu_rad)
        self.tracker = RunTracker(sc.world, self.vehicle.position_m, sc.ebsm.vehicle_radius)
        self.t_s = 0.0
        self._world_t0: float | None = None if opts.world_from_offboard else 0.0
        if self._offboard():
            self._world_t0 = 0.0
        self.pace = PaceCounters()
        self._conn: Any = None
        self._command_ned: np.ndarray | None = None  # the velocity set point flown, or hold
        self._setpoint_s = -math.inf  # PX4: last proof of life; ArduPilot: last velocity
        self._statustext_id = 0
        self._next: dict[str, int] = {"heartbeat": 0, "telemetry": 0, "ranges": 0}
        self.companion_scan: Scan | None = None
        self.companion_scan_s = -math.inf
        self.companion_fields: dict[str, Any] | None = None

    # --- public ---------------------------------------------------------------------------

    def stop(self) -> None:
        """Ask :meth:`run` to return after the current step (thread-safe)."""
        self._stop.set()

    @property
    def mode(self) -> str:
        """The flight mode's name (``"POSCTL"``, ``"OFFBOARD"``; ``"LOITER"``, ``"GUIDED"``)."""
        return ml.mode_name(self.flavour, self.custom_mode)

    def state(self) -> dict[str, Any]:
        """Simulated time, mode, armed state, position and velocity (ENU, m, m/s)."""
        with self._lock:
            return {"t": self.t_s, "mode": self.mode, "custom_mode": self.custom_mode,
                    "armed": self.armed, "position": [float(v) for v in self.vehicle.position_m],
                    "velocity": [float(v) for v in self.vehicle.velocity_mps]}

    def stats(self) -> dict[str, Any]:
        """The counters (:class:`DoubleCounters`) with the flavour, final mode and armed state,
        and the nearest range of the companion's last OBSTACLE_DISTANCE (null: none)."""
        with self._lock:
            out = dataclasses.asdict(self.counters)
            out.update(flavour=self.flavour, mode=self.mode, custom_mode=self.custom_mode,
                       armed=self.armed, ranges=self.ranges,
                       signing=self.key is not None,
                       companion_nearest_m=self._companion_nearest())
            return out

    def run(self, duration_s: float | None = None,
            on_ready: Callable[[], None] | None = None) -> dict[str, Any]:
        """Fly for ``duration_s`` of simulated time (None: until :meth:`stop`); returns the run
        summary of SPEC §6 (``sim_device.summary.RunTracker``) plus ``mavlink``
        (:meth:`stats`) and ``loop`` (rate, steps, overruns, re-anchors). ``on_ready`` is called
        once the connection is open. Connection errors propagate."""
        o = self.options
        self._conn = ml.connect(self.url, o.sysid, o.compid, o.baud, self.key)
        try:
            run_ready(self.ready, on_ready, lambda: self._loop(duration_s))
        finally:
            conn, self._conn = self._conn, None
            conn.close()
        with self._lock:
            summary = self.tracker.summary(self.scenario.name, self.scenario.ebsm.shape,
                                           self.vehicle.position_m, self.vehicle.velocity_mps)
        summary["mavlink"] = self.stats()
        summary["loop"] = self.pace.summary(o.physics_hz, self.t_s)
        return summary

    # --- the loop -------------------------------------------------------------------------

    def _loop(self, duration_s: float | None) -> None:
        run_paced(self._locked_step, self.dt_s, duration_s, self._stop, self.clock,
                  self.options.max_lag_s, self.pace)

    def _locked_step(self, t: float) -> None:
        with self._lock:
            self._step(t)

    def _step(self, t: float) -> None:
        """One physics step at simulated time ``t``: take what arrived, apply the
        autopilot's timeouts, send what is due, then move the vehicle by one ``dt``."""
        self.t_s = t
        self._receive(t)
        self._supervise(t)
        self._send_due(t)
        dt = self.dt_s
        before = self.vehicle.position_m
        self.vehicle.step(self._target_world(), dt)
        self.tracker.step(before, self.vehicle.position_m, self.vehicle.velocity_mps,
                          self.world_time(t + dt))
        self.t_s = t + dt

    def _target_world(self) -> np.ndarray:
        """The world (ENU) velocity the vehicle tracks: the set point when it is flown,
        otherwise zero (hold)."""
        cmd = self._command_ned
        if cmd is None or not self.armed or not self._offboard():
            return np.zeros(3)
        v = np.array(ned_to_enu((float(cmd[0]), float(cmd[1]), float(cmd[2]))))
        if self.scenario.dims == 2:
            v[2] = 0.0  # a planar world: the vehicle stays in its plane
        return v

    def _offboard(self) -> bool:
        return ml.offboard_mode(self.flavour, self.custom_mode)

    def _supervise(self, t: float) -> None:
        """PX4: no proof of life for ``COM_OF_LOSS_T`` in OFFBOARD -> Position mode (facts
        §1.3; ``COM_OBL_RC_ACT`` default 0). ArduCopter: no velocity update for
        ``GUID_TIMEOUT`` in GUIDED -> zero velocity, still GUIDED (facts §2.2)."""
        if not self._offboard():
            return
        if self.flavour == "px4":
            if t - self._setpoint_s >= self.options.offboard_loss_s:
                self.counters.offboard_losses += 1
                self._change_mode(ml.px4_custom_mode(ml.PX4_POSCTL))
                self._statustext(MAV_SEVERITY_CRITICAL,
                                 "Failsafe: offboard signal lost, Position mode")
        elif (self._command_ned is not None
              and t - self._setpoint_s > self.options.guided_timeout_s):
            self.counters.guided_timeouts += 1
            self._command_ned = None

    def _change_mode(self, custom_mode: int) -> None:
        """Switch to ``custom_mode`` (the same mode again changes nothing). A new mode starts
        holding: ModeGuided::init, and PX4 OFFBOARD flies only the set points that arrive
        while in it (facts §1.1, §2.1)."""
        if custom_mode != self.custom_mode:
            self.custom_mode = custom_mode
            self.counters.mode_changes += 1
            self._command_ned = None
            if self._world_t0 is None and self._offboard():
                self._world_t0 = self.t_s

    def world_time(self, t: float) -> float:
        """The scenario's time at simulated time ``t``: from the start, or with
        ``world_from_offboard`` from the first OFFBOARD / GUIDED (0 until then)."""
        t0 = self._world_t0
        return 0.0 if t0 is None else max(0.0, t - t0)

    # --- receiving ------------------------------------------------------------------------

    def _receive(self, t: float) -> None:
        try:
            for msg in ml.drain(self._conn, self.options.max_messages_per_step):
                try:
                    self._handle(msg, t)
                except Exception:  # a message must never stop the vehicle
                    self.counters.handler_errors += 1
        except Exception:  # a socket error, or pymavlink choking on what it was sent
            self.counters.link_errors += 1

    def _handle(self, msg: Any, t: float) -> None:
        kind = msg.get_type()
        c = self.counters
        if kind == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if "signature" in reason.lower():
                c.bad_signature += 1
            else:
                c.bad_data += 1
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "HEARTBEAT":
            c.companion_heartbeats += 1
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            c.setpoints += 1
            if self.flavour == "px4":
                self._setpoint_px4(msg, t)
            else:
                self._setpoint_ardupilot(msg, t)
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(msg, src, t)
        elif kind == "SET_MODE":
            self._set_mode_message(msg, src, t)
        elif kind == "OBSTACLE_DISTANCE":
            self._companion_obstacles(msg, t)
        else:
            _bump(c.other_messages, kind)

    def _targets_ok(self, target_system: int, target_component: int) -> bool:
        """0 or our id for both (PX4's set point gate, facts §1.1; ArduPilot's routing,
        facts §2.1)."""
        o = self.options
        return target_system in (0, o.sysid) and target_component in (0, o.compid)

    def _setpoint_px4(self, msg: Any, t: float) -> None:
        """``MavlinkReceiver::handle_message_set_position_target_local_ned`` (facts §1.1):
        wrong targets dropped silently; frames other than LOCAL_NED and BODY_NED dropped with
        a STATUSTEXT; every valid message is proof of life in any mode, and flown only in
        OFFBOARD. BODY_NED velocities are rotated by yaw only; BODY_NED positions are NaN."""
        c = self.counters
        if not self._targets_ok(msg.target_system, msg.target_component):
            c.setpoints_wrong_target += 1
            return
        frame = msg.coordinate_frame
        if frame not in (ml.MAV_FRAME_LOCAL_NED, ml.MAV_FRAME_BODY_NED):
            c.setpoints_refused_frame += 1
            self._statustext(MAV_SEVERITY_CRITICAL,
                             f"SET_POSITION_TARGET_LOCAL_NED coordinate frame {frame} "
                             "unsupported")
            return
        mask = msg.type_mask

        def axes(bits: tuple[int, ...], values: tuple[float, ...]) -> list[float]:
            return [math.nan if mask & b else float(v) for b, v in zip(bits, values, strict=True)]

        pos = axes(POS_BITS, (msg.x, msg.y, msg.z))
        if frame == ml.MAV_FRAME_BODY_NED:
            pos = [math.nan] * 3
        vel = axes(VEL_BITS, (msg.vx, msg.vy, msg.vz))
        acc = axes(ACC_BITS, (msg.afx, msg.afy, msg.afz))
        use_pos, use_vel, use_acc = (any(math.isfinite(v) for v in g) for g in (pos, vel, acc))
        if mask & FORCE_SET and use_acc:
            _bump(c.setpoints_refused, "force")
            self._statustext(MAV_SEVERITY_CRITICAL,
                             "SET_POSITION_TARGET_LOCAL_NED force not supported")
            return
        if not (use_pos or use_vel or use_acc):
            _bump(c.setpoints_refused, "invalid")
            self._statustext(MAV_SEVERITY_CRITICAL, "SET_POSITION_TARGET_LOCAL_NED invalid")
            return
        self._setpoint_s = t  # offboard_control_mode published: proof of life
        if not self._offboard():
            c.setpoints_ignored_mode += 1
            return
        if use_pos or not use_vel:
            c.setpoints_unsupported += 1
            self._command_ned = None
            return
        v = tuple(v if math.isfinite(v) else 0.0 for v in vel)
        if frame == ml.MAV_FRAME_BODY_NED:
            v = body_flu_to_ned(frd_to_flu(v), self.yaw_ned_rad)
        self._fly(v)

    def _setpoint_ardupilot(self, msg: Any, t: float) -> None:
        """``GCS_MAVLINK_Copter::handle_message_set_position_target_local_ned`` (facts
        §2.1): ignored unless GUIDED; frames other than 1, 7, 8, 9, FORCE_SET with an
        acceleration, a non-finite velocity or a mask that uses nothing -> stop and hold. Mask
        groups: any bit of a group ignores the whole group. BODY_* velocities are rotated by
        yaw; LOCAL_OFFSET_NED velocity is LOCAL_NED."""
        c = self.counters
        if not self._targets_ok(msg.target_system, msg.target_component):
            c.setpoints_wrong_target += 1
            return
        if not self._offboard():
            c.setpoints_ignored_mode += 1
            return
        frame = msg.coordinate_frame
        if frame not in (ml.MAV_FRAME_LOCAL_NED, ml.MAV_FRAME_LOCAL_OFFSET_NED,
                         ml.MAV_FRAME_BODY_NED, ml.MAV_FRAME_BODY_OFFSET_NED):
            c.setpoints_refused_frame += 1
            self._command_ned = None  # mode_guided.init(true): "input is not valid so stop"
            return
        mask = msg.type_mask
        pos_ignore, vel_ignore, acc_ignore = (bool(mask & g) for g in
                                              (POS_GROUP, VEL_GROUP, ACC_GROUP))
        if mask & FORCE_SET and not acc_ignore:
            _bump(c.setpoints_refused, "force")
            self._command_ned = None
            return
        vel = (float(msg.vx), float(msg.vy), float(msg.vz))
        if not vel_ignore and not _finite(vel):
            _bump(c.setpoints_refused, "velocity not finite")
            self._command_ned = None
            return
        if not pos_ignore or (vel_ignore and not acc_ignore):
            c.setpoints_unsupported += 1  # position or acceleration control: the double holds
            self._command_ned = None
            return
        if vel_ignore:
            _bump(c.setpoints_refused, "mask")  # nothing to use: init(true), stop
            self._command_ned = None
            return
        if frame in (ml.MAV_FRAME_BODY_NED, ml.MAV_FRAME_BODY_OFFSET_NED):
            vel = body_flu_to_ned(frd_to_flu(vel), self.yaw_ned_rad)
        self._setpoint_s = t  # update_time_ms: GUID_TIMEOUT counts from here
        self._fly(vel)

    def _fly(self, v_ned: tuple[float, float, float]) -> None:
        c = self.counters
        if not self.armed:
            c.setpoints_ignored_disarmed += 1
            self._command_ned = None
            return
        v = np.array(v_ned, dtype=float)
        speed = float(np.linalg.norm(v))
        if speed > self.options.max_speed:
            v *= self.options.max_speed / speed
            c.setpoints_clipped += 1
        c.setpoints_accepted += 1
        self._command_ned = v

    # --- commands and modes ---------------------------------------------------------------

    def _command(self, msg: Any, src: tuple[int, int], t: float) -> None:
        o = self.options
        if src == (o.sysid, o.compid):
            return  # "ignoring CMD with same SYS/COMP"
        cmd = int(msg.command)
        px4 = self.flavour == "px4"
        # PX4 evaluate_target_ok: target_system must be ours, 0 refused (FAILED); ArduPilot
        # routing: 0 or ours, anything else is not for us (no answer). Facts §1.4, §2.1.
        sys_ok = msg.target_system == o.sysid or (not px4 and msg.target_system == 0)
        comp_ok = msg.target_component in (0, o.compid)
        if not (sys_ok and comp_ok):
            self.counters.commands_wrong_target += 1
            if px4:
                self._ack(cmd, ml.MAV_RESULT_FAILED, src)
            return
        p1, p2, p3 = float(msg.param1), float(msg.param2), float(msg.param3)
        if cmd == ml.MAV_CMD_DO_SET_MODE:
            if not _finite((p1, p2, p3)):
                result = MAV_RESULT_DENIED
            elif px4:
                result = self._set_mode_px4(int(p1) & 0xFF, int(p2) & 0xFF, int(p3) & 0xFF, src,
                                            t)
            else:
                result = self._set_mode_ardupilot(int(p1) & 0xFF, int(p2), t)
        elif cmd == MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._arm_disarm(p1, p2)
        else:
            result = MAV_RESULT_UNSUPPORTED
        self._ack(cmd, result, src)

    def _set_mode_message(self, msg: Any, src: tuple[int, int], t: float) -> None:
        """SET_MODE (11), for ``target_system`` 0 or ours (there is no target component).
        PX4 turns it into DO_SET_MODE (main and sub mode unpacked from ``custom_mode``) and
        answers for command 176; ArduPilot answers with ``command = 11`` (facts §1.4, §2.3).
        """
        o = self.options
        if msg.target_system not in (0, o.sysid):
            self.counters.commands_wrong_target += 1
            return
        base, custom = int(msg.base_mode), int(msg.custom_mode)
        if self.flavour == "px4":
            result = self._set_mode_px4(base, (custom >> 16) & 0xFF, (custom >> 24) & 0xFF, src,
                                        t)
            self._ack(ml.MAV_CMD_DO_SET_MODE, result, src, counted_as="SET_MODE")
        else:
            result = self._set_mode_ardupilot(base, custom, t)
            self._ack(MSG_ID_SET_MODE, result, src)

    def _set_mode_px4(self, base: int, main: int, sub: int, src: tuple[int, int],
                      t: float) -> int:
        """Commander's ``VEHICLE_CMD_DO_SET_MODE`` (facts §1.4): a mode that cannot run now
        is TEMPORARILY_REJECTED (OFFBOARD without a set point younger than
        ``COM_OF_LOSS_T``); an unknown main mode changes nothing and is ACCEPTED, as in
        Commander."""
        desired: int | None = None
        if base & ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            if main in (1, 2, 5, 6, 7):
                desired = ml.px4_custom_mode(main)
            elif main == ml.PX4_POSCTL:
                desired = ml.px4_custom_mode(main, PX4_POSCTL_SLOW if sub == PX4_POSCTL_SLOW
                                             else 0)
            elif main == PX4_AUTO:
                sub = sub or PX4_AUTO_MISSION
                if sub not in PX4_AUTO_SUBS:
                    self._statustext(MAV_SEVERITY_CRITICAL, "Unsupported auto mode")
                    return ml.MAV_RESULT_TEMPORARILY_REJECTED
                desired = ml.px4_custom_mode(PX4_AUTO, sub)
        elif base & MAV_MODE_FLAG_AUTO:
            desired = ml.px4_custom_mode(PX4_AUTO, PX4_AUTO_MISSION)
        elif base & MAV_MODE_FLAG_MANUAL_INPUT:
            desired = ml.px4_custom_mode(3 if base & MAV_MODE_FLAG_GUIDED else
                                         7 if base & MAV_MODE_FLAG_STABILIZE else 1)
        if desired is None:
            return ml.MAV_RESULT_ACCEPTED  # TRANSITION_NOT_CHANGED
        if not self._px4_can_run(desired, t):
            if src[1] == MAV_COMP_ID_MISSIONPLANNER:  # printRejectMode, for QGC only
                name = ml.mode_name("px4", desired)
                self._statustext(MAV_SEVERITY_CRITICAL,
                                 f"Switching to {name} is currently not available")
            return ml.MAV_RESULT_TEMPORARILY_REJECTED
        self._change_mode(desired)
        return ml.MAV_RESULT_ACCEPTED

    def _px4_can_run(self, custom_mode: int, t: float) -> bool:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        if main == ml.PX4_OFFBOARD:
            return t - self._setpoint_s < self.options.offboard_loss_s  # offboardCheck.cpp
        return not (main == PX4_AUTO and (sub == PX4_AUTO_MISSION or sub in PX4_AUTO_EXTERNAL))

    def _set_mode_ardupilot(self, base: int, number: int, t: float) -> int:
        """``GCS_MAVLINK::_set_mode_common`` (facts §2.3): custom modes only; a mode that
        ``set_mode`` refuses (here: an unknown number) is FAILED."""
        if not base & ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return MAV_RESULT_UNSUPPORTED
        if number not in ARDUCOPTER_NUMBERS:
            self._statustext(MAV_SEVERITY_WARNING, f"No such mode {number}")
            return ml.MAV_RESULT_FAILED
        self._change_mode(number)
        return ml.MAV_RESULT_ACCEPTED

    def _arm_disarm(self, p1: float, p2: float) -> int:
        """``MAV_CMD_COMPONENT_ARM_DISARM`` (facts §1.4): 1 arms, 0 disarms, ``param2 =
        21196`` forces. The double is flying whenever armed, so a disarm needs the force
        value: PX4 denies it TEMPORARILY_REJECTED, ArduCopter (disarm checks) FAILED."""
        if not (math.isfinite(p1) and math.isfinite(p2)):
            return MAV_RESULT_UNSUPPORTED
        action, forced = round(p1), round(p2) == FORCE_MAGIC
        if action == 1:
            self.armed = True
            return ml.MAV_RESULT_ACCEPTED
        if action != 0:
            if self.flavour == "px4":
                self._statustext(MAV_SEVERITY_CRITICAL, f"Unsupported ARM_DISARM param: {p1:.3f}")
            return MAV_RESULT_UNSUPPORTED
        if self.armed and not forced:
            return (ml.MAV_RESULT_TEMPORARILY_REJECTED if self.flavour == "px4"
                    else ml.MAV_RESULT_FAILED)
        self.armed = False
        self._command_ned = None
        return ml.MAV_RESULT_ACCEPTED

    # --- the companion's ranges -----------------------------------------------------------

    def _companion_obstacles(self, msg: Any, t: float) -> None:
        """The companion's OBSTACLE_DISTANCE (facts §1.6, §2.4): ``increment_f`` wins when
        non-zero, no increment at all is refused; PX4 takes frames GLOBAL / LOCAL_NED
        (north-aligned) and BODY_FRD and refuses others, ArduPilot ignores the frame (always
        body-relative)."""
        c = self.counters
        c.companion_obstacle_distance += 1
        frame = msg.frame if self.flavour == "px4" else MAV_FRAME_BODY_FRD
        try:
            scan, _ = scan_from_obstacle_distance(
                msg.distances, msg.increment, msg.increment_f, msg.angle_offset,
                msg.min_distance, msg.max_distance, frame, self.yaw_ned_rad)
        except RangeError as exc:
            _bump(c.companion_obstacle_distance_bad, str(exc))
            return
        self.companion_scan, self.companion_scan_s = scan, t
        self.companion_fields = {k: getattr(msg, k) for k in (
            "time_usec", "sensor_type", "increment", "min_distance", "max_distance",
            "increment_f", "angle_offset", "frame")}
        self.companion_fields["distances"] = list(msg.distances)

    def _companion_nearest(self) -> float | None:
        if self.companion_scan is None:
            return None
        r = self.companion_scan.ranges_m
        finite = r[np.isfinite(r)]
        return float(finite.min()) if finite.size else None

    # --- sending --------------------------------------------------------------------------

    def _send_due(self, t: float) -> None:
        """Send each stream whose next slot (``n / rate`` s of simulated time) has come."""
        o = self.options
        for name, hz, send in (("heartbeat", o.heartbeat_hz, self._send_heartbeat),
                               ("telemetry", o.telemetry_hz, self._send_telemetry),
                               ("ranges", o.ranges_hz, self._send_ranges)):
            if hz <= 0.0 or self._next[name] / hz > t + 1e-9:
                continue
            self._next[name] = math.floor(t * hz + 1e-9) + 1
            try:
                send(t)
            except OSError:
                self.counters.link_errors += 1

    def _send_heartbeat(self, t: float) -> None:
        """As PX4's ``MavlinkStreamHeartbeat`` or ``GCS_MAVLINK_Copter::base_mode`` (facts
        §1.5, §2.3)."""
        mav = self._conn.mav
        base = ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= ml.MAV_MODE_FLAG_SAFETY_ARMED
        if self.flavour == "px4":
            base |= PX4_BASE_FLAGS.get((self.custom_mode >> 16) & 0xFF, 0)
            autopilot = ml.MAV_AUTOPILOT_PX4
        else:
            base |= MAV_MODE_FLAG_STABILIZE | MAV_MODE_FLAG_MANUAL_INPUT
            if self.custom_mode in ARDUCOPTER_GUIDED_FLAG:
                base |= MAV_MODE_FLAG_GUIDED
            autopilot = ml.MAV_AUTOPILOT_ARDUPILOTMEGA
        status = ml.MAV_STATE_ACTIVE if self.armed else ml.MAV_STATE_STANDBY
        mav.heartbeat_send(ml.MAV_TYPE_QUADROTOR, autopilot, base, self.custom_mode, status)
        self.counters.heartbeats_sent += 1

    def _send_telemetry(self, t: float) -> None:
        mav = self._conn.mav
        ms = int(t * 1000.0) & 0xFFFFFFFF
        mav.attitude_send(ms, 0.0, 0.0, self.yaw_ned_rad, 0.0, 0.0, 0.0)
        self.counters.attitude_sent += 1
        p = self.vehicle.position_m
        v = self.vehicle.velocity_mps
        ned = enu_to_ned((float(p[0]), float(p[1]), float(p[2]))) + enu_to_ned(
            (float(v[0]), float(v[1]), float(v[2])))
        mav.local_position_ned_send(ms, *(c + 0.0 for c in ned))  # + 0.0: no -0.0
        self.counters.local_position_sent += 1

    def _send_ranges(self, t: float) -> None:
        """The scanner's scan as OBSTACLE_DISTANCE (BODY_FRD, 72 x 5 degrees) or as eight
        DISTANCE_SENSOR sectors with one ``time_boot_ms``, as ArduPilot sends its proximity
        sectors (facts §1.6, §2.4)."""
        if self.ranges == "none":
            return
        scan = self.scanner.scan(self.scenario.world, self.world_time(t),
                                 self.vehicle.position_m, self.yaw_enu_rad)
        mav = self._conn.mav
        if self.ranges == "obstacle_distance":
            f = obstacle_distance_fields(scan)
            mav.obstacle_distance_send(int(t * 1e6), MAV_DISTANCE_SENSOR_LASER, f["distances"],
                                       f["increment"], f["min_distance"], f["max_distance"],
                                       f["increment_f"], f["angle_offset"], f["frame"])
            self.counters.ranges_sent += 1
            return
        ms = int(t * 1000.0) & 0xFFFFFFFF
        for orientation in range(8):
            f = distance_sensor_fields(scan, orientation)
            mav.distance_sensor_send(ms, f["min_distance"], f["max_distance"],
                                     f["current_distance"], MAV_DISTANCE_SENSOR_LASER,
                                     PROXIMITY_SENSOR_ID_START + orientation, orientation, 0)
            self.counters.ranges_sent += 1

    def _ack(self, command: int, result: int, src: tuple[int, int],
             counted_as: str | None = None) -> None:
        name = counted_as or COMMAND_NAMES.get(command, f"CMD_{command}")
        table = self.counters.commands.setdefault(name, {})
        _bump(table, RESULT_NAMES.get(result, str(result)))
        try:
            self._conn.mav.command_ack_send(command, result, 0, 0, src[0], src[1])
            self.counters.acks_sent += 1
        except OSError:
            self.counters.link_errors += 1

    def _statustext(self, severity: int, text: str) -> None:
        """A STATUSTEXT, in 50-character chunks (``id``, ``chunk_seq``) when longer."""
        data = text.encode("ascii", "replace")
        chunks = [data[i:i + STATUSTEXT_LEN] for i in range(0, len(data), STATUSTEXT_LEN)]
        ident = 0
        if len(chunks) > 1:
            self._statustext_id = self._statustext_id % 65535 + 1
            ident = self._statustext_id
            if len(chunks[-1]) == STATUSTEXT_LEN:
                chunks.append(b"")  # a chunk without a NUL is not the last one
        try:
            for seq, chunk in enumerate(chunks):
                self._conn.mav.statustext_send(severity, chunk, ident, seq)
            self.counters.statustexts_sent += 1
        except OSError:
            self.counters.link_errors += 1


def run_autopilot_sim(flavour: str, scenario: Scenario, url: str = DEFAULT_URL,
                      duration_s: float | None = None, options: DoubleOptions | None = None,
                      quiet: bool = False) -> dict[str, Any]:
    """``haptic autopilot-sim``: run the double until ``duration_s`` (None: until SIGINT or
    SIGTERM, which stop it cleanly when called from the main thread); prints
    ``autopilot-sim: ready, <flavour> on <url>`` to stderr once the connection is open
    (unless ``quiet``) and returns the summary of :meth:`AutopilotDouble.run`."""
    double = AutopilotDouble(flavour, scenario, url, options)

    def ready() -> None:
        if not quiet:
            print(f"autopilot-sim: ready, {flavour} on {url}", file=sys.stderr, flush=True)

    with stopped_by_signals(double.stop):
        return double.run(duration_s, on_ready=ready)
