"""The ``mavlink`` adapters of the onboard node: a PX4 or ArduPilot flight controller over
MAVLink 2 (pymavlink), as autopilot and range sensor (SPEC §9; the facts behind each rule are
in ``docs/frames.md`` and the README's "Flying a real vehicle").

- We are an onboard controller: HEARTBEAT at 1 Hz as ``MAV_TYPE_ONBOARD_CONTROLLER`` /
  ``MAV_AUTOPILOT_INVALID`` from component 191. The autopilot is the first system whose
  HEARTBEAT names PX4 or ArduPilot (or ``target_system``); its flavour comes from that
  HEARTBEAT, heartbeats of any other autopilot are counted and ignored.
- Set points: ``SET_POSITION_TARGET_LOCAL_NED`` in ``MAV_FRAME_LOCAL_NED`` (both autopilots
  take it), velocity only (``type_mask`` 0x0DC7), the guarded body velocity rotated by the
  autopilot's yaw from ``ATTITUDE``, at ``setpoint_rate_hz``. Without a recent ATTITUDE the
  yaw is unknown and the node sends zero velocity, which needs no rotation.
- Ranges in: ``OBSTACLE_DISTANCE`` and ``DISTANCE_SENSOR`` from the autopilot's system
  (``firmware_iface.mavlink_ranges``); ranges out: the node's scan as ``OBSTACLE_DISTANCE``
  when the ranges come from elsewhere, so that the autopilot's own avoidance is a second layer.
- Streams: the node asks for what it reads (``onboard.streams``): ATTITUDE, LOCAL_POSITION_NED,
  EXTENDED_SYS_STATE and, when the ranges are the autopilot's, DISTANCE_SENSOR and
  OBSTACLE_DISTANCE, with ``MAV_CMD_SET_MESSAGE_INTERVAL`` and ``REQUEST_DATA_STREAM`` as the
  fallback; what still does not arrive is said in one line with the fix (``problems``).
- When set points flow: only while the autopilot is in the air (EXTENDED_SYS_STATE
  ``MAV_LANDED_STATE_IN_AIR``). On the ground, taking off and landing the autopilot flies
  itself: ArduCopter in GUIDED takes any velocity set point, zeros included, as its new
  target and would end a takeoff in progress. An autopilot that never sends its landed state
  gets set points whenever it is armed, once ``LANDED_WAIT_S`` have passed.
- Modes: never armed, taken off or switched unless ``take_control``; then, after streaming for
  1 s, OFFBOARD (PX4, ``MAV_CMD_DO_SET_MODE`` 1, 6) or GUIDED (ArduPilot, 1, 4), and the answer
  is reported. Optional MAVLink 2 signing both ways.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np

from ebsm.scan import Scan
from firmware_iface import mavlink_link as ml
from firmware_iface.frames import (
    attitude_enu_flu,
    body_flu_to_ned,
    ned_to_body_flu,
    ned_to_enu,
    ned_yaw,
)
from firmware_iface.mavlink_ranges import (
    RangeError,
    SectorRing,
    obstacle_distance_fields,
    scan_from_obstacle_distance,
    with_vertical,
)
from onboard.adapters import (
    ARMED_UNKNOWN,
    AutopilotAdapter,
    AutopilotStatus,
    Reading,
    ReopeningAdapter,
    SensorAdapter,
)
from onboard.adapters import count as _count
from onboard.params import MavlinkParams
from onboard.streams import (
    ACK_RESULTS,
    OBSERVE_S,
    REPORT_AFTER_S,
    Request,
    StreamKeeper,
    missing_line,
    wanted_messages,
)

STREAM_BEFORE_MODE_S = 1.0
MODE_RETRY_S = 2.0
HEARTBEAT_PERIOD_S = 1.0
NOT_AUTOPILOTS = (6, 18)  # MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER
LANDED_STATES = {ml.LANDED_UNDEFINED: "undefined", ml.ON_GROUND: "on the ground",
                 ml.IN_AIR: "in the air", ml.TAKEOFF: "taking off", ml.LANDING: "landing"}
"""The landed states as the node's summary and hold reasons say them."""
LANDED_STALE_S = 3.0
"""s, a landed state older than this is unknown."""
LANDED_WAIT_S = OBSERVE_S + REPORT_AFTER_S
"""s after first hearing the autopilot: without a landed state by then, set points flow
whenever it is armed."""


class MavlinkVehicle(ReopeningAdapter, SensorAdapter, AutopilotAdapter):
    """A flight controller on a pymavlink connection; ``ranges_in`` when the node's ranges
    come from it (``[onboard] sensor = "mavlink"``)."""

    def __init__(self, params: MavlinkParams, scan_timeout_s: float, ranges_in: bool = True,
                 clock: Callable[[], float] = time.monotonic, guard_rate_hz: float = 50.0) -> None:
        self.params = params
        self.ranges_in = ranges_in
        self.clock = clock
        self.key = ml.signing_key(params.signing_key) if params.signing_key else None
        self.conn: Any = None
        self.counts: dict[str, int] = {}
        self.rejected: dict[str, int] = {}
        self._t0 = clock()
        self._now = self._t0
        self._target: tuple[int, int] | None = None
        self._flavour = ""
        self._mode = ""
        self._custom_mode = 0
        self._armed = ARMED_UNKNOWN
        self._heartbeat_s = -math.inf
        self._lost = False
        self._yaw: float | None = None
        self._yaw_s = -math.inf
        self._attitude_q: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
        self._velocity_ned: tuple[float, float, float] | None = None
        self._velocity_seq = -1
        self._position_ned: tuple[float, float, float] | None = None
        self._position_s = -math.inf
        self._v_cmd = np.zeros(3)
        self._next_heartbeat = -math.inf
        self._next_setpoint = -math.inf
        self._next_obstacle = -math.inf
        self._stream_since: float | None = None
        self._mode_asked_s = -math.inf
        self._note = ""
        self._ring = SectorRing(scan_timeout_s)
        self._ring_dirty = False
        self._od_scan: Scan | None = None
        self._od_s = -math.inf
        self._scan: Scan | None = None
        self._scan_s = 0.0
        self._seq = -1
        self._out_scan: Scan | None = None
        self._streams = StreamKeeper(wanted_messages(params.setpoint_rate_hz, guard_rate_hz,
                                                     ranges_in))
        self._heard_s = -math.inf  # when this autopilot was (again) first heard
        self._landed = ml.LANDED_UNDEFINED
        self._landed_s = -math.inf

    def open(self) -> None:
        """Open the connection (a serial device or a socket; errors retry in :meth:`poll`)."""
        try:
            self.conn = ml.connect(self.params.url, self.params.source_system,
                                   self.params.source_component, self.params.baud, self.key)
        except Exception as exc:
            self.conn = None
            self._note = f"cannot open {self.params.url}: {exc}"
            _count(self.counts, "open failures")

    def close(self) -> None:
        """Send a last zero set point (when an autopilot is known) and close."""
        conn = self.conn
        if conn is not None and self._target is not None and not self._held(self.clock()):
            self._v_cmd = np.zeros(3)
            with contextlib.suppress(Exception):
                self._send_setpoint(self.clock())
        self.conn = None
        self._close_counted(conn)

    # --- receiving ------------------------------------------------------------------------

    def poll(self, now_s: float, dt_s: float) -> None:
        self._now = now_s
        if self._reconnecting(self.conn, now_s):
            return
        try:
            for msg in ml.drain(self.conn, self.params.max_messages_per_step):
                self._handle(msg, now_s)
            if self._ring_dirty:
                self._ring_dirty = False
                self._ring_changed(now_s)
            self._send_due(now_s)
        except (OSError, ConnectionError) as exc:
            self._link_lost(exc)

    def _link_lost(self, exc: Exception) -> None:
        """The connection broke: note and count it and close (:meth:`poll` reopens it)."""
        self._note = f"link lost: {exc}"
        _count(self.counts, "link errors")
        if self._target is not None:
            self._lost = True  # whoever answers when it reopens is asked for its streams anew
            self._streams.stop()
        self.close()

    def _handle(self, msg: Any, now: float) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            reason = str(getattr(msg, "reason", "bad data"))
            _count(self.rejected, "invalid signature" if "signature" in reason.lower()
                   else "bad data")
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == (self.params.source_system, self.params.source_component):
            return  # our own, echoed by a router
        if kind == "HEARTBEAT":
            self._heartbeat(msg, src, now)
            return
        if self._target is None:
            _count(self.counts, "messages before the autopilot's heartbeat")
            return
        if src[0] != self._target[0]:
            _count(self.counts, "messages from other systems")
            return
        if src != self._target and kind not in self._ANY_COMPONENT:
            # the vehicle's attitude and position are the autopilot's word, not a gimbal's
            _count(self.counts, f"{kind.lower()} from another component")
            return
        self._streams.seen(msg.get_msgId(), now)
        handler = self._HANDLERS.get(kind)
        if handler is not None:
            try:
                handler(self, msg, now)
            except (ValueError, TypeError, OverflowError) as exc:
                _count(self.rejected, f"{kind.lower()} unreadable ({type(exc).__name__})")

    def _heartbeat(self, msg: Any, src: tuple[int, int], now: float) -> None:
        if msg.autopilot not in ml.FLAVOURS or msg.type in NOT_AUTOPILOTS:
            return  # a ground station, another companion, a gimbal...
        wanted = self.params.target_system
        if self._target is None and wanted in (0, src[0]):
            self._target = src
        if src != self._target:
            _count(self.rejected, "heartbeat of a second autopilot")
            return
        if self._lost or not math.isfinite(self._heartbeat_s):
            if self._lost:
                _count(self.counts, "autopilot returned")
            self._lost = False
            self._heard_s = now
            self._streams.start(now)  # a (re)booted autopilot forgot what it was asked
        self._flavour = ml.FLAVOURS[msg.autopilot]
        self._custom_mode = int(msg.custom_mode)
        self._mode = ml.mode_name(self._flavour, self._custom_mode)
        self._armed = 1 if msg.base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED else 0
        self._heartbeat_s = now
        _count(self.counts, "heartbeats")

    def _attitude(self, msg: Any, now: float) -> None:
        roll, pitch, yaw = float(msg.roll), float(msg.pitch), float(msg.yaw)
        if not all(math.isfinite(v) for v in (roll, pitch, yaw)):
            _count(self.rejected, "attitude not finite")
            return
        self._yaw, self._yaw_s = yaw, now
        self._attitude_q = attitude_enu_flu(roll, pitch, yaw)

    def _local_position(self, msg: Any, now: float) -> None:
        vals = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
        if not all(math.isfinite(v) for v in vals):
            _count(self.rejected, "local position not finite")
            return
        self._position_ned = (float(msg.x), float(msg.y), float(msg.z))
        self._position_s = now
        self._velocity_ned = (float(msg.vx), float(msg.vy), float(msg.vz))
        self._velocity_seq += 1

    def _obstacle_distance(self, msg: Any, now: float) -> None:
        if not self.ranges_in:
            return
        try:
            scan, zeros = scan_from_obstacle_distance(
                msg.distances, msg.increment, msg.increment_f, msg.angle_offset,
                msg.min_distance, msg.max_distance, msg.frame, self._fresh_yaw(now))
        except RangeError as exc:
            _count(self.rejected, f"obstacle_distance: {exc}")
            return
        if zeros:
            self.rejected["obstacle_distance: 0 cm readings"] = (
                self.rejected.get("obstacle_distance: 0 cm readings", 0) + zeros)
        self._od_scan, self._od_s = scan, now
        self._new_scan(with_vertical(scan, *self._ring.vertical(now)), now)

    def _ring_changed(self, now: float) -> None:
        """New DISTANCE_SENSOR readings: the horizontal ranges are a fresh OBSTACLE_DISTANCE's
        when there is one, else the sector ring's; the up and down range finders (every PX4
        has a downward one) only add their rows and never make a scan alone."""
        if self._od_scan is not None and now - self._od_s < self._ring.timeout_s:
            self._new_scan(with_vertical(self._od_scan, *self._ring.vertical(now)), self._od_s)
            return
        ring = self._ring.scan(now)
        if ring is not None:
            self._new_scan(ring, now)

    def _distance_sensor(self, msg: Any, now: float) -> None:
        if not self.ranges_in:
            return
        try:
            zeros = self._ring.update(msg.orientation, msg.current_distance, msg.min_distance,
                                      msg.max_distance, now)
        except RangeError as exc:
            _count(self.rejected, f"distance_sensor: {exc}")
            return
        if zeros:
            _count(self.rejected, "distance_sensor: 0 cm reading")
        self._ring_dirty = True

    def _extended_sys_state(self, msg: Any, now: float) -> None:
        self._landed, self._landed_s = int(msg.landed_state), now

    def _command_ack(self, msg: Any, now: float) -> None:
        if msg.command == ml.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._streams.answered(int(msg.result), now)
            return
        if msg.command == ml.MAV_CMD_DO_SET_MODE:
            result = ACK_RESULTS.get(msg.result, f"result {msg.result}")
            self._note = f"mode change {result}"
            _count(self.counts, f"mode change {result}")

    def _statustext(self, msg: Any, now: float) -> None:
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("ascii", "replace")
        self._note = "autopilot: " + text.rstrip("\x00")

    _ANY_COMPONENT: ClassVar[frozenset[str]] = frozenset(
        {"OBSTACLE_DISTANCE", "DISTANCE_SENSOR", "STATUSTEXT"})
    """What any component of the autopilot's system may say (range sensors, its texts)."""

    _HANDLERS: ClassVar[dict[str, Callable[[MavlinkVehicle, Any, float], None]]] = {
        "ATTITUDE": _attitude,
        "LOCAL_POSITION_NED": _local_position,
        "EXTENDED_SYS_STATE": _extended_sys_state,
        "OBSTACLE_DISTANCE": _obstacle_distance,
        "DISTANCE_SENSOR": _distance_sensor,
        "COMMAND_ACK": _command_ack,
        "STATUSTEXT": _statustext,
    }

    def _new_scan(self, scan: Scan, taken_s: float) -> None:
        """A new reading, as old as its horizontal ranges (``taken_s``)."""
        self._scan, self._scan_s = scan, taken_s
        self._seq += 1

    def _fresh_yaw(self, now: float) -> float | None:
        return self._yaw if now - self._yaw_s < self.params.attitude_timeout_s else None

    # --- sending --------------------------------------------------------------------------

    def _send_due(self, now: float) -> None:
        mav = self.conn.mav
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + HEARTBEAT_PERIOD_S
            mav.heartbeat_send(ml.MAV_TYPE_ONBOARD_CONTROLLER, ml.MAV_AUTOPILOT_INVALID, 0, 0,
                               ml.MAV_STATE_ACTIVE)
        if self._target is None:
            return
        alive = now - self._heartbeat_s < self.params.heartbeat_timeout_s
        if not alive and not self._lost and math.isfinite(self._heartbeat_s):
            self._lost = True
            self._stream_since = None  # a returning autopilot gets a fresh second of set points
            self._streams.stop()
            _count(self.counts, "autopilot lost")
        for request in self._streams.due(now):
            self._send_request(request)
        if (self._out_scan is not None and self.params.obstacle_rate_hz > 0
                and now >= self._next_obstacle):
            self._next_obstacle = now + 1.0 / self.params.obstacle_rate_hz
            fields = obstacle_distance_fields(self._out_scan)
            mav.obstacle_distance_send(int((now - self._t0) * 1e6), 0, fields["distances"],
                                       fields["increment"], fields["min_distance"],
                                       fields["max_distance"], fields["increment_f"],
                                       fields["angle_offset"], fields["frame"])
            _count(self.counts, "obstacle_distance sent")
        if self.params.take_control and alive:
            self._take_control(now)

    def _send_request(self, request: Request) -> None:
        """A stream request to the autopilot: SET_MESSAGE_INTERVAL (answered by COMMAND_ACK)
        or REQUEST_DATA_STREAM (unanswered)."""
        assert self._target is not None
        sysid, compid = self._target
        if request.kind == "interval":
            self.conn.mav.command_long_send(sysid, compid, ml.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                            request.ident, request.interval_us, 0, 0, 0, 0, 0)
        else:
            self.conn.mav.request_data_stream_send(sysid, compid, request.ident,
                                                   round(request.rate_hz), 1)

    def _held(self, now: float) -> str:
        """Why set points must not flow now ("" when they may): the autopilot on the ground,
        taking off or landing flies itself (SPEC §9)."""
        if now - self._landed_s < LANDED_STALE_S:
            if self._landed == ml.IN_AIR:
                return ""
            return LANDED_STATES.get(self._landed, f"landed state {self._landed}")
        if now - self._heard_s < LANDED_WAIT_S:
            return "waiting for its landed state"
        return "" if self._armed == 1 else "disarmed"

    def _send_setpoint(self, now: float) -> None:
        yaw = self._fresh_yaw(now)
        v = self._v_cmd
        if yaw is None:
            if np.any(v):
                _count(self.counts, "zero sent: yaw unknown")
            ned = (0.0, 0.0, 0.0)
        else:
            ned = body_flu_to_ned((float(v[0]), float(v[1]), float(v[2])), yaw)
        assert self._target is not None
        sysid, compid = self._target
        self.conn.mav.set_position_target_local_ned_send(
            int((now - self._t0) * 1000.0) & 0xFFFFFFFF, sysid, compid,
            ml.MAV_FRAME_LOCAL_NED, ml.VELOCITY_ONLY_MASK, 0.0, 0.0, 0.0, *ned, 0.0, 0.0, 0.0,
            0.0, 0.0)
        if self._stream_since is None and now - self._heartbeat_s < self.params.heartbeat_timeout_s:
            self._stream_since = now  # streaming to an autopilot that hears us
        _count(self.counts, "setpoints sent")

    def _take_control(self, now: float) -> None:
        if ml.offboard_mode(self._flavour, self._custom_mode):
            return
        streamed = self._stream_since is not None and now - self._stream_since >= (
            STREAM_BEFORE_MODE_S)
        if not streamed or now - self._mode_asked_s < MODE_RETRY_S:
            return
        self._mode_asked_s = now
        main = ml.PX4_OFFBOARD if self._flavour == "px4" else ml.ARDUCOPTER_GUIDED
        assert self._target is not None
        self.conn.mav.command_long_send(self._target[0], self._target[1], ml.MAV_CMD_DO_SET_MODE,
                                        0, ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, 0, 0, 0, 0,
                                        0)
        self._note = "OFFBOARD requested" if self._flavour == "px4" else "GUIDED requested"
        _count(self.counts, "mode requests")

    # --- the node's side ------------------------------------------------------------------

    def reading(self) -> Reading | None:
        if not self.ranges_in or self._scan is None:
            return None
        return Reading(self._scan, self._now - self._scan_s, self._seq)

    def command(self, v_body_mps: np.ndarray, now_s: float) -> None:
        """The guarded velocity; sent at once when a set point is due (not one step late)."""
        self._v_cmd = np.asarray(v_body_mps, dtype=float).copy()
        if self.conn is None or self._target is None or now_s < self._next_setpoint:
            return
        period = 1.0 / self.params.setpoint_rate_hz
        # due on a fixed grid; a late step sends at once and the grid moves on
        self._next_setpoint = max(self._next_setpoint + period, now_s + 0.5 * period)
        held = self._held(now_s)
        if held:
            self._stream_since = None
            _count(self.counts, f"setpoints held: {held}")
            return
        try:
            self._send_setpoint(now_s)
        except (OSError, ConnectionError) as exc:
            self._link_lost(exc)

    def ranges_out(self, scan: Scan, now_s: float) -> None:
        if not self.ranges_in:
            self._out_scan = scan

    def status(self) -> AutopilotStatus:
        now = self._now
        alive = self._target is not None and now - self._heartbeat_s < (
            self.params.heartbeat_timeout_s)
        yaw = self._fresh_yaw(now)
        velocity = position = None
        if self._velocity_ned is not None and yaw is not None:
            velocity = ned_to_body_flu(self._velocity_ned, yaw)
        if self._position_ned is not None and now - self._position_s < (
                self.params.attitude_timeout_s):
            position = ned_to_enu(self._position_ned)
        missing = self._streams.missing(now) if alive else []
        problems = tuple(missing_line(w, self._flavour, self.params.url) for w in missing)
        return AutopilotStatus(
            kind=self._flavour or "none", alive=alive, mode=self._mode, armed=self._armed,
            offboard=alive and ml.offboard_mode(self._flavour, self._custom_mode),
            velocity_body=velocity, velocity_seq=self._velocity_seq, position_world=position,
            yaw_world_rad=None if yaw is None else ned_yaw(yaw),
            attitude_world=None if yaw is None else self._attitude_q, note=self._note,
            held=self._held(now) if alive else "autopilot not heard",
            missing=tuple(w.group for w in missing), problems=problems,
        )

    def stats(self) -> dict[str, Any]:
        return {"mavlink": dict(self.counts), "mavlink_rejected": dict(self.rejected),
                "note": self._note, "target": None if self._target is None else list(
                    self._target), "streams": self._streams.stats(self._now),
                "landed_state": LANDED_STATES.get(self._landed, str(self._landed))}
