"""Three (or N) ODrive axes on one CAN bus as a :class:`~firmware_iface.joints.JointBus`
(SPEC §11): one node id per joint, CANSimple of firmware 0.6 or 0.5 (``firmware_iface.odrive``).

What each axis is expected to send by itself (configured on the ODrive, see the README's
"Build a joystick"): the heartbeat every ``heartbeat_s``, Get_Encoder_Estimates every tick
(``encoder_cyclic``; else this bus asks for them by RTR every tick) and, for the monitor, the
torque applied (0.6 Get_Torques, 0.5 Get_Iq) now and then.

Supervision: an axis is *armed* when its heartbeat says CLOSED_LOOP_CONTROL with no error.
While the loop commands torques or angles, an axis that is not armed (after power-up or an
IDLE) is armed at once and then every ``rearm_s`` until it is: the torque mode at a zero
torque, then CLOSED_LOOP_CONTROL; a mode change of the loop (torque or position) is sent to
armed axes once. An IDLE command disarms the axes (Set_Axis_State IDLE: forces off). An axis
reporting an error gets Clear_Errors every ``rearm_s`` in any mode (what no longer holds then
clears, and the loop engages again).

**A lost heartbeat** is a fault of that axis: none for ``HEARTBEAT_TIMEOUT_PERIODS`` of its
periods (7.5 ms at the default 5 ms, so a heartbeat that stops is a fault within 10 ms). Judged on
the host's clock alone, a USB adapter or a busy host that delivers the bus's frames in batches
would fake such a loss; so while the axis's encoder estimates come cyclically, the heartbeat is
lost only when that axis has also sent as many estimates as the timeout spans since its last
heartbeat (its own clock: a batch delays both alike). An axis silent altogether is caught by
the master watchdog on its encoder estimates, and the heartbeat's timeout then follows.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_iface import odrive
from firmware_iface.device import REMOTE
from firmware_iface.joints import Frame, JointBus, JointFaults, JointMode, JointReadings
from firmware_iface.odrive import AxisState, Cmd, ControlMode, InputMode

TWO_PI = 2.0 * math.pi
HEARTBEAT_TIMEOUT_PERIODS = 1.5
"""A heartbeat is lost after this many of its periods (module docstring)."""
_ENC, _HB, _TORQUES, _IQ = (int(Cmd.GET_ENCODER_ESTIMATES), int(Cmd.HEARTBEAT),
                            int(Cmd.GET_TORQUES), int(Cmd.GET_IQ))
_CONTROL = {JointMode.TORQUE: ControlMode.TORQUE_CONTROL,
            JointMode.POSITION: ControlMode.POSITION_CONTROL}
_IDLE = JointMode.IDLE


class ODriveBus(JointBus):
    """ODrive axes ``node_ids`` (one per joint) speaking ``firmware`` ("0.6" or "0.5")."""

    def __init__(
        self,
        node_ids: list[int],
        firmware: str = "0.6",
        torque_constant_nm_per_a: float = 0.083,
        torque_limit_nm: float = 0.2,
        velocity_limit_turns_s: float = 20.0,
        pos_gain: float = 20.0,
        vel_gain: float = 0.05,
        heartbeat_s: float = 0.005,
        encoder_s: float = 0.001,
        rearm_s: float = 0.5,
    ) -> None:
        if firmware not in odrive.FIRMWARES:
            raise ValueError(f"odrive firmware must be one of {', '.join(odrive.FIRMWARES)}, "
                             f"got {firmware!r}")
        if len(set(node_ids)) != len(node_ids) or not all(
                0 <= n <= odrive.MAX_NODE_ID for n in node_ids):
            raise ValueError(f"odrive node ids must be distinct, 0-{odrive.MAX_NODE_ID}, got "
                             f"{node_ids}")
        self.node_ids = list(node_ids)
        self.count = len(node_ids)
        self.firmware = firmware
        self.torque_constant = torque_constant_nm_per_a
        self.current_limit_a = torque_limit_nm / torque_constant_nm_per_a
        self.velocity_limit = velocity_limit_turns_s
        self.pos_gain, self.vel_gain = pos_gain, vel_gain
        self.heartbeat_timeout_s = HEARTBEAT_TIMEOUT_PERIODS * heartbeat_s
        self.encoder_cyclic = encoder_s > 0.0
        self._estimates_per_timeout = (math.floor(self.heartbeat_timeout_s / encoder_s)
                                       if encoder_s > 0.0 else 0)
        self.rearm_s = rearm_s
        self._watchdog_bit = odrive.WATCHDOG_ERROR[firmware]
        self._ids = {odrive.frame_id(n, cmd): (i, cmd) for i, n in enumerate(node_ids)
                     for cmd in self._received_cmds()}
        self._polls = [(odrive.frame_id(n, _ENC), REMOTE) for n in node_ids]
        self._error_cmds = ((int(Cmd.GET_ERROR),) if firmware == "0.6" else (
            int(Cmd.GET_ERROR), int(Cmd.GET_ENCODER_ERROR), int(Cmd.GET_CONTROLLER_ERROR)))
        self.readings = JointReadings(self.count)
        self.faults = JointFaults()
        self.counts = {"heartbeats": 0, "estimates": 0, "arms": 0, "errors": 0,
                       "axis_watchdog_trips": 0, "heartbeat_losses": 0}
        self._init_axes()

    def _received_cmds(self) -> tuple[int, ...]:
        if self.firmware == "0.6":
            return _ENC, _HB, _TORQUES, int(Cmd.GET_ERROR), _IQ
        return (_ENC, _HB, _IQ, int(Cmd.GET_ERROR), int(Cmd.GET_ENCODER_ERROR),
                int(Cmd.GET_CONTROLLER_ERROR))

    def _init_axes(self) -> None:
        n = self.count
        self.heartbeats: list[odrive.Heartbeat | None] = [None] * n
        self.error_words: list[dict[str, tuple[int, int]]] = [{} for _ in range(n)]
        """Per axis, the error messages' words by message name, as last answered."""
        self._hb_s = [-math.inf] * n
        self._since_hb = [0] * n
        """Per axis, its encoder estimates since its last heartbeat (its own clock)."""
        self._arm_s = [-math.inf] * n
        self._clear_s = [-math.inf] * n
        self._mode_sent: list[JointMode | None] = [None] * n
        self._lost = 0
        self._active = False
        """True while the loop commands torques or angles (the axes are to be armed)."""

    def reset(self) -> None:
        """Forget the axes (a new connection: every axis is armed again)."""
        super().reset()
        self._init_axes()

    # -- frames in ------------------------------------------------------------------------

    def receive(self, can_id: int, data: bytes, now_s: float) -> bool | None:
        entry = self._ids.get(can_id)
        if entry is None:
            return None
        axis, cmd = entry
        if cmd == _ENC:
            pos, vel = odrive.encoder_estimates(data)
            r = self.readings
            r.position_rad[axis] = pos * TWO_PI
            r.velocity_radps[axis] = vel * TWO_PI
            r.heard_s[axis] = now_s
            self._since_hb[axis] += 1
            self.counts["estimates"] += 1
            return True
        if cmd == _HB:
            self._heartbeat(axis, odrive.heartbeat(self.firmware, data), now_s)
        elif cmd == _TORQUES:
            self.readings.torque_nm[axis] = odrive.float_pair(data)[1]
        elif cmd == _IQ:
            if self.firmware == "0.5":
                self.readings.torque_nm[axis] = odrive.float_pair(data)[1] * self.torque_constant
        else:
            self.error_words[axis][odrive.layout(self.firmware, cmd).name] = odrive.error_words(
                self.firmware, cmd, data)
        return False

    def _heartbeat(self, axis: int, hb: odrive.Heartbeat, now_s: float) -> None:
        self.counts["heartbeats"] += 1
        bit = 1 << axis
        before = self.heartbeats[axis]
        self.heartbeats[axis] = hb
        self._hb_s[axis] = now_s
        self._since_hb[axis] = 0
        self._lost &= ~bit
        f = self.faults
        if hb.faulted and (before is None or not before.faulted):
            self.counts["errors"] += 1
        tripped = bool(hb.axis_error & self._watchdog_bit)
        if tripped and not f.watchdog & bit:
            self.counts["axis_watchdog_trips"] += 1
        f.watchdog = f.watchdog | bit if tripped else f.watchdog & ~bit
        armed = hb.axis_state == AxisState.CLOSED_LOOP_CONTROL and not hb.faulted
        f.armed = f.armed | bit if armed else f.armed & ~bit
        self._refresh_faults()

    def _refresh_faults(self) -> None:
        f = self.faults
        errored = 0
        for i, hb in enumerate(self.heartbeats):
            if hb is not None and hb.faulted:
                errored |= 1 << i
        f.faulted = errored | self._lost
        f.reason = self._reason(errored)

    def _reason(self, errored: int) -> str:
        for i, node in enumerate(self.node_ids):
            if self._lost >> i & 1:
                heard = self._hb_s[i] > -math.inf
                return f"odrive node {node}: {'heartbeat lost' if heard else 'no heartbeat'}"
            if errored >> i & 1:
                return f"odrive node {node}: {describe(self.firmware, self.heartbeats[i])}"
        return ""

    # -- frames out -----------------------------------------------------------------------

    def torque_frames(self, torque_nm: np.ndarray) -> list[Frame]:
        return [odrive.input_torque(n, float(t)) for n, t in zip(self.node_ids, torque_nm,
                                                                  strict=True)]

    def position_frames(self, position_rad: np.ndarray, torque_ff_nm: np.ndarray) -> list[Frame]:
        return [odrive.input_pos(n, float(p) / TWO_PI, 0.0, float(t))
                for n, p, t in zip(self.node_ids, position_rad, torque_ff_nm, strict=True)]

    def service(self, now_s: float, mode: JointMode) -> list[Frame]:
        self._check_heartbeats(now_s)
        frames = self._clearing(now_s)
        if mode is _IDLE:
            if self._active:
                frames += self._disarm()
        else:
            self._active = True
            frames += self._arming(now_s, mode)
        if not self.encoder_cyclic:
            frames += self._polls
        return frames

    def _clearing(self, now_s: float) -> list[Frame]:
        """For each axis reporting an error, every ``rearm_s``: its error words asked by RTR
        (answered before the clear, for the monitor), then Clear_Errors."""
        frames: list[Frame] = []
        if not self.faults.faulted & ~self._lost:
            return frames
        for i, hb in enumerate(self.heartbeats):
            if hb is not None and hb.faulted and now_s - self._clear_s[i] >= self.rearm_s:
                self._clear_s[i] = now_s
                node = self.node_ids[i]
                frames += [(odrive.frame_id(node, cmd), REMOTE) for cmd in self._error_cmds]
                frames.append(self.clear_errors(node))
        return frames

    def _arming(self, now_s: float, mode: JointMode) -> list[Frame]:
        """Arm the axes that are not (every ``rearm_s``), switch the armed ones to ``mode``."""
        frames: list[Frame] = []
        armed = self.faults.armed
        for i, node in enumerate(self.node_ids):
            if not armed >> i & 1:
                if now_s - self._arm_s[i] >= self.rearm_s:
                    frames += self._arm(i, node, now_s)
            elif self._mode_sent[i] != mode:
                frames.append(self._encode(node, Cmd.SET_CONTROLLER_MODE, _CONTROL[mode],
                                           InputMode.PASSTHROUGH))
                self._mode_sent[i] = mode
        return frames

    def _disarm(self) -> list[Frame]:
        """IDLE: every axis's motor off; the next command arms them at once."""
        self._active = False
        self._arm_s = [-math.inf] * self.count
        return [self._encode(n, Cmd.SET_AXIS_STATE, AxisState.IDLE) for n in self.node_ids]

    def _check_heartbeats(self, now_s: float) -> None:
        lost = 0
        need = self._estimates_per_timeout
        for i in range(self.count):
            if (now_s - self._hb_s[i] > self.heartbeat_timeout_s
                    and (self._since_hb[i] >= need or self._lost >> i & 1
                         or now_s - self.readings.heard_s[i] > self.heartbeat_timeout_s)):
                lost |= 1 << i
        if lost != self._lost:
            heard = sum(1 << i for i in range(self.count) if self._hb_s[i] > -math.inf)
            self.counts["heartbeat_losses"] += bin(lost & ~self._lost & heard).count("1")
            self._lost = lost
            self.faults.armed &= ~lost
            self._refresh_faults()

    def _arm(self, axis: int, node: int, now_s: float) -> list[Frame]:
        """Torque mode at zero torque, closed loop."""
        self._arm_s[axis] = now_s
        self.counts["arms"] += 1
        self._mode_sent[axis] = JointMode.TORQUE
        return [self._encode(node, Cmd.SET_CONTROLLER_MODE, ControlMode.TORQUE_CONTROL,
                             InputMode.PASSTHROUGH),
                odrive.input_torque(node, 0.0),
                self._encode(node, Cmd.SET_AXIS_STATE, AxisState.CLOSED_LOOP_CONTROL)]

    def clear_errors(self, node: int) -> Frame:
        """Clear_Errors of ``node`` in this firmware's layout."""
        if self.firmware == "0.6":
            return self._encode(node, Cmd.CLEAR_ERRORS, 0)
        return self._encode(node, Cmd.CLEAR_ERRORS)

    def setup_frames(self) -> list[Frame]:
        frames: list[Frame] = []
        for node in self.node_ids:
            frames += [self._encode(node, Cmd.SET_LIMITS, self.velocity_limit,
                                    self.current_limit_a),
                       self._encode(node, Cmd.SET_POS_GAIN, self.pos_gain),
                       self._encode(node, Cmd.SET_VEL_GAINS, self.vel_gain, 0.0)]
        return frames

    def disarm_frames(self) -> list[Frame]:
        frames: list[Frame] = []
        for node in self.node_ids:
            frames += [odrive.input_torque(node, 0.0),
                       self._encode(node, Cmd.SET_AXIS_STATE, AxisState.IDLE)]
        return frames

    def _encode(self, node: int, cmd: Cmd, *values: float) -> Frame:
        return odrive.encode(self.firmware, node, cmd, *values)

    def report(self) -> dict:
        r = self.readings
        axes = []
        for i, node in enumerate(self.node_ids):
            hb = self.heartbeats[i]
            axes.append({
                "node_id": node,
                "state": None if hb is None else state_name(hb.axis_state),
                "axis_error": None if hb is None else f"0x{hb.axis_error:08X}",
                "error": "" if hb is None or not hb.faulted else describe(self.firmware, hb),
                "error_words": {name: [f"0x{w:X}" for w in words]
                                for name, words in self.error_words[i].items()},
                "armed": bool(self.faults.armed >> i & 1),
                "position_turns": float(r.position_rad[i] / TWO_PI),
                "velocity_turns_s": float(r.velocity_radps[i] / TWO_PI),
                "torque_nm": None if math.isnan(r.torque_nm[i]) else float(r.torque_nm[i]),
            })
        return {"protocol": "odrive", "firmware": self.firmware, "axes": axes,
                "reason": self.faults.reason, **self.counts}


def state_name(state: int) -> str:
    """The name of an axis state (its number when unknown)."""
    try:
        return AxisState(state).name
    except ValueError:
        return str(state)


def describe(firmware: str, hb: odrive.Heartbeat | None) -> str:
    """A heartbeat's error in words: the error bits' names (and the 0.5 flags)."""
    if hb is None:
        return "no heartbeat"
    flags = odrive.Error06 if firmware == "0.6" else odrive.AxisError05
    names = [f.name for f in flags if hb.axis_error & f.value and f.name]
    unknown = hb.axis_error & ~sum(f.value for f in flags)
    if unknown:
        names.append(f"0x{unknown:X}")
    names += [name for name, on in (("motor error", hb.motor_error),
                                    ("encoder error", hb.encoder_error),
                                    ("controller error", hb.controller_error)) if on]
    return ", ".join(names) or "no error"
