"""Simulated ODrive axes on one CAN bus, speaking CANSimple 0.6 or 0.5 (SPEC §11): the double
the joint device's tests and ``haptic sim`` run against.

Each :class:`AxisDouble` answers on its node id with ODrive's wire (``firmware_iface.odrive``):

- **states**: IDLE and CLOSED_LOOP_CONTROL (Set_Axis_State; closed loop is refused while an
  error stands); an error disarms the axis (IDLE).
- **controller**: TORQUE_CONTROL (Set_Input_Torque, clamped to current limit x torque
  constant) and POSITION_CONTROL with its own gains (Set_Pos_Gain, Set_Vel_Gains: velocity set
  point ``pos_gain (pos_in - pos) + vel_ff`` within the velocity limit, torque ``vel_gain
  (vel_sp - vel) + torque_ff``); input mode PASSTHROUGH (another is a controller error).
- **axis watchdog**: no frame for the axis within ``watchdog_s`` (``[device] watchdog_ms``)
  while armed: WATCHDOG_TIMER_EXPIRED, the axis idles. Like the 0.5.6 firmware
  (``can_simple.cpp`` feeds the watchdog on every frame addressed to the axis).
- **errors**: a motor error (DRV fault) and an encoder error (no response; while it lasts the
  axis reports 0.0 turns, as the 0.5 firmware's ``value_or(0.0f)`` does), injected by
  ``[faults]``; Clear_Errors clears what no longer holds.
- **cyclic messages**: the heartbeat, Get_Encoder_Estimates and the torque report (0.6
  Get_Torques, 0.5 Get_Iq) at the configured periods; any Get_ message by RTR.

:class:`ODriveDouble` is the axes over the linkage's physics double with the hand
(``sim_device.joint_double``: the delta's or the direct linkage's), stepped like
:class:`~sim_device.joystick.JoystickFirmware` (``step(dt_s, rx)`` returns the frames to send),
so :class:`~sim_device.emulator.FirmwareHost` runs either.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from firmware_iface import odrive
from firmware_iface.device import RemoteRequest
from firmware_iface.odrive import AxisError05, AxisState, Cmd, ControlMode, Error06, InputMode
from firmware_iface.params import DeviceParams
from sim_device.faults import FaultSchedule
from sim_device.joint_double import JointMechanics
from sim_device.joystick import HandModel
from sim_device.params import FaultParams, JoystickParams

Frame = tuple[int, bytes]
TWO_PI = 2.0 * math.pi
MOTOR_ERROR_05 = 0x8  # DRV_FAULT (Get_Motor_Error)
ENCODER_ERROR_05 = 0x4  # NO_RESPONSE (Get_Encoder_Error)
CONTROLLER_ERROR_05 = 0x2  # INVALID_INPUT_MODE (Get_Controller_Error)
_ERRORS = {  # what each fault sets in Axis_Error, per firmware
    "0.6": {"watchdog": int(Error06.WATCHDOG_TIMER_EXPIRED), "motor": int(Error06.DRV_FAULT),
            "encoder": int(Error06.MISSING_ESTIMATE), "controller": int(Error06.BAD_CONFIG),
            "estop": int(Error06.ESTOP_REQUESTED)},
    "0.5": {"watchdog": int(AxisError05.WATCHDOG_TIMER_EXPIRED),
            "motor": int(AxisError05.MOTOR_FAILED), "encoder": int(AxisError05.ENCODER_FAILED),
            "controller": int(AxisError05.CONTROLLER_FAILED),
            "estop": int(AxisError05.ESTOP_REQUESTED)},
}


class _Periodic:
    """A message due every ``period_s`` (0: never), on the firmware's clock."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.due_s = 0.0

    def due(self, t_s: float) -> bool:
        """True when the message is due at ``t_s`` (and schedules the next)."""
        if self.period_s <= 0.0 or t_s + 1e-9 < self.due_s:
            return False
        self.due_s += self.period_s
        if self.due_s <= t_s:
            self.due_s = t_s + self.period_s
        return True


class AxisDouble:
    """One simulated ODrive axis on node ``node_id`` (its controller and its wire)."""

    def __init__(self, node_id: int, firmware: str, device: DeviceParams) -> None:
        self.node_id = node_id
        self.firmware = firmware
        self.kt = device.torque_constant
        self.watchdog_s = device.watchdog_ms / 1000.0
        self.cpr = device.encoder_cpr
        self.state = AxisState.IDLE
        self.control_mode = ControlMode.TORQUE_CONTROL
        self.input_mode = InputMode.PASSTHROUGH
        self.input_torque = self.input_pos = self.vel_ff = self.torque_ff = 0.0
        self.pos_gain, self.vel_gain, self.vel_integrator_gain = 20.0, 0.16, 0.0
        self.vel_limit, self.current_limit = 2.0, 10.0
        self.axis_error = 0
        self.disarm_reason = 0
        self.motor_error = self.encoder_error = self.controller_error = 0
        self.encoder_failed = False
        self.last_feed_s = 0.0
        self.watchdog_trips = 0
        self.frames_received = 0
        self.pos_turns = self.vel_turns = 0.0
        self.torque_nm = 0.0
        self.heartbeat = _Periodic(device.odrive_heartbeat_ms / 1000.0)
        self.encoder = _Periodic(device.odrive_encoder_ms / 1000.0)
        self.torques = _Periodic(device.odrive_torque_ms / 1000.0)
        self._errors = _ERRORS[firmware]

    @property
    def armed(self) -> bool:
        """True in CLOSED_LOOP_CONTROL."""
        return self.state == AxisState.CLOSED_LOOP_CONTROL

    @property
    def torque_limit_nm(self) -> float:
        """N m: the current limit times the torque constant."""
        return self.current_limit * self.kt

    # -- wire in --------------------------------------------------------------------------

    def receive(self, cmd: int, data: bytes, t_s: float) -> list[Frame]:
        """Take one frame for this axis; the replies (an RTR's answer)."""
        self.frames_received += 1
        self.last_feed_s = t_s
        if isinstance(data, RemoteRequest):
            reply = self.message(cmd)
            return [] if reply is None else [reply]
        try:
            values = odrive.decode(self.firmware, cmd, data)
        except (KeyError, odrive.DecodeError):
            return []
        self._apply(cmd, values)
        return []

    def _apply(self, cmd: int, v: tuple) -> None:
        if cmd == Cmd.SET_INPUT_TORQUE:
            self.input_torque = float(v[0])
        elif cmd == Cmd.SET_INPUT_POS:
            self.input_pos, self.vel_ff, self.torque_ff = (float(x) for x in v)
        elif cmd == Cmd.SET_AXIS_STATE:
            self.request_state(int(v[0]))
        elif cmd == Cmd.SET_CONTROLLER_MODE:
            self.control_mode, self.input_mode = int(v[0]), int(v[1])
            if self.input_mode != InputMode.PASSTHROUGH:
                self.controller_error = CONTROLLER_ERROR_05
                self.fail("controller")
        elif cmd == Cmd.SET_LIMITS:
            self.vel_limit, self.current_limit = float(v[0]), float(v[1])
        elif cmd == Cmd.SET_POS_GAIN:
            self.pos_gain = float(v[0])
        elif cmd == Cmd.SET_VEL_GAINS:
            self.vel_gain, self.vel_integrator_gain = float(v[0]), float(v[1])
        elif cmd == Cmd.CLEAR_ERRORS:
            self.clear_errors()
        elif cmd == Cmd.ESTOP:
            self.fail("estop")

    def request_state(self, state: int) -> None:
        """Set_Axis_State: IDLE always; CLOSED_LOOP_CONTROL when no error stands (the input
        is taken from where the axis is, so arming does not jump)."""
        if state == AxisState.IDLE:
            self.state = AxisState.IDLE
        elif state == AxisState.CLOSED_LOOP_CONTROL and not self.axis_error:
            self.state = AxisState.CLOSED_LOOP_CONTROL
            self.input_pos = self.pos_turns

    def clear_errors(self) -> None:
        """Clear_Errors: every error whose cause is gone."""
        self.axis_error = self.disarm_reason = 0
        self.motor_error = self.controller_error = 0
        self.encoder_error = 0
        if self.encoder_failed:
            self.fail("encoder")

    def fail(self, kind: str) -> None:
        """Raise error ``kind`` (watchdog, motor, encoder, controller, estop): the axis
        disarms."""
        bit = self._errors[kind]
        self.axis_error |= bit
        if self.armed:
            self.disarm_reason |= self.axis_error
        if kind == "motor":
            self.motor_error |= MOTOR_ERROR_05
        elif kind == "encoder":
            self.encoder_error |= ENCODER_ERROR_05
        self.state = AxisState.IDLE

    # -- controller -----------------------------------------------------------------------

    def supervise(self, t_s: float) -> None:
        """The axis watchdog."""
        if self.armed and self.watchdog_s > 0.0 and t_s - self.last_feed_s > self.watchdog_s:
            self.watchdog_trips += 1
            self.fail("watchdog")

    def torque(self, pos_turns: float, vel_turns: float) -> float:
        """The motor torque (N m) the axis applies at this angle and velocity."""
        if not self.armed:
            return 0.0
        limit = self.torque_limit_nm
        if self.control_mode == ControlMode.POSITION_CONTROL:
            vel_sp = self.pos_gain * (self.input_pos - pos_turns) + self.vel_ff
            vel_sp = max(-self.vel_limit, min(self.vel_limit, vel_sp))
            tau = self.vel_gain * (vel_sp - vel_turns) + self.torque_ff
        elif self.control_mode == ControlMode.TORQUE_CONTROL:
            tau = self.input_torque
        else:
            tau = 0.0
        return max(-limit, min(limit, tau))

    # -- wire out -------------------------------------------------------------------------

    def heartbeat_message(self) -> odrive.Heartbeat:
        """The heartbeat now."""
        if self.firmware == "0.6":
            return odrive.Heartbeat(self.axis_error, int(self.state))
        return odrive.Heartbeat(self.axis_error, int(self.state), 0, False,
                                bool(self.motor_error), bool(self.encoder_error),
                                bool(self.controller_error))

    def message(self, cmd: int) -> Frame | None:
        """The axis's answer to Get_ message ``cmd`` (None for what it does not send)."""
        fw, node = self.firmware, self.node_id
        if cmd == Cmd.HEARTBEAT:
            return odrive.encode_heartbeat(fw, node, self.heartbeat_message())
        if cmd == Cmd.GET_ENCODER_ESTIMATES:
            pos = 0.0 if self.encoder_failed else round(self.pos_turns * self.cpr) / self.cpr
            vel = 0.0 if self.encoder_failed else self.vel_turns
            return odrive.encode(fw, node, cmd, pos, vel)
        if cmd == Cmd.GET_IQ:
            iq = self.torque_nm / self.kt
            return odrive.encode(fw, node, cmd, iq, iq)
        if cmd == Cmd.GET_TORQUES and fw == "0.6":
            target = self.input_torque if self.armed else 0.0
            return odrive.encode(fw, node, cmd, target, self.torque_nm)
        if cmd == Cmd.GET_ERROR:
            return (odrive.encode(fw, node, cmd, self.axis_error, self.disarm_reason)
                    if fw == "0.6" else odrive.encode(fw, node, cmd, self.motor_error))
        if fw == "0.5" and cmd == Cmd.GET_ENCODER_ERROR:
            return odrive.encode(fw, node, cmd, self.encoder_error)
        if fw == "0.5" and cmd == Cmd.GET_CONTROLLER_ERROR:
            return odrive.encode(fw, node, cmd, self.controller_error)
        return None

    def emit(self, t_s: float, heartbeat: bool = True) -> list[Frame]:
        """The cyclic messages due at ``t_s`` (the heartbeat left out when not ``heartbeat``)."""
        out = []
        if self.heartbeat.due(t_s) and heartbeat:
            out.append(self.message(Cmd.HEARTBEAT))
        if self.encoder.due(t_s):
            out.append(self.message(Cmd.GET_ENCODER_ESTIMATES))
        if self.torques.due(t_s):
            out.append(self.message(Cmd.GET_TORQUES if self.firmware == "0.6" else Cmd.GET_IQ))
        return out


class ODriveDouble:
    """Three simulated ODrive axes (``[device] joint_ids``, ``odrive_firmware``) over the joint
    mechanics with a hand, on their own clock (``time_s``). Faults from ``[faults]``: a motor
    error on the first axis, an encoder error on the second, lost heartbeats on the third, a
    bus-off of all (nothing in or out), and the stall."""

    def __init__(
        self,
        device: DeviceParams | None = None,
        joystick: JoystickParams | None = None,
        hand: HandModel | None = None,
        faults: FaultParams | None = None,
        encoder_origin: str = "absolute",
        netft_port: int | None = None,
    ) -> None:
        self.device = device or DeviceParams(protocol="odrive")
        self.params = joystick or JoystickParams()
        firmware = self.device.odrive_firmware
        self.axes = [AxisDouble(int(n), firmware, self.device) for n in self.device.joint_ids]
        self._by_node = {a.node_id: a for a in self.axes}
        self.hand = hand
        self.physics = JointMechanics(self.device, hand, self.params.max_substep,
                                      encoder_origin, netft_port=netft_port,
                                      gravity_mps2=self.params.gravity, faults=faults)
        """The linkage's physics behind the axes' motors (``sim_device.joint_double``)."""
        self.schedule = FaultSchedule(faults or FaultParams())
        self.bad_frames = 0
        self.frames_sent = 0
        self.bus_offs = 0
        self._clock_ns = 0
        self._motor_failed = False
        self._was_off = False

    @property
    def time_s(self) -> float:
        """s since boot (whole nanoseconds)."""
        return self._clock_ns / 1e9

    @property
    def engaged(self) -> bool:
        """True when every axis is in closed loop."""
        return all(a.armed for a in self.axes)

    @property
    def position_m(self) -> np.ndarray:
        """The true handle position (m)."""
        return self.physics.position_m

    def close(self) -> None:
        """Close what the double serves beside the bus (the Net F/T box)."""
        self.physics.close()

    def note_bad_frames(self, count: int = 1) -> None:
        """Frames the transport rejected before decoding."""
        self.bad_frames += max(0, count)

    def step(self, dt_s: float, rx_frames: Iterable[Frame] = ()) -> list[Frame]:
        """Advance ``dt_s`` (s): take the frames received, run the axes' watchdogs and the
        injected faults, the mechanics under the axes' torques; the frames to send."""
        t = self.time_s
        off = self.schedule.bus_off(t) or self.schedule.stalled(t)
        if off and not self._was_off:
            self.bus_offs += 1
        self._was_off = off
        replies: list[Frame] = []
        if not off:
            for can_id, data in rx_frames:
                replies += self._receive(can_id, data, t)
        self._inject(t)
        for axis in self.axes:
            axis.supervise(t)
        self.physics.motors(self.engaged, t)
        self.physics.step(dt_s, self._torques)
        self._sample()
        self._clock_ns += round(dt_s * 1e9)
        self.physics.serve_sensor(self.time_s)
        if off:
            return []
        quiet = self.schedule.heartbeat_stopped(self.time_s)
        frames = replies
        for i, axis in enumerate(self.axes):
            frames += axis.emit(self.time_s, heartbeat=not (quiet and i == 2))
        self.frames_sent += len(frames)
        return frames

    def _receive(self, can_id: int, data: bytes, t: float) -> list[Frame]:
        node, cmd = odrive.split_id(can_id)
        axis = self._by_node.get(node)
        if axis is None:
            return []
        return axis.receive(cmd, data, t)

    def _inject(self, t: float) -> None:
        """The faults of ``[faults]`` due at ``t``."""
        s = self.schedule
        if s.motor_error(t) and not self._motor_failed:
            self._motor_failed = True
            self.axes[0].fail("motor")
        if len(self.axes) > 1:
            enc = self.axes[1]
            failed = s.encoder_failed(t)
            if failed and not enc.encoder_failed:
                enc.fail("encoder")
            enc.encoder_failed = failed

    def _torques(self, motor_rad: np.ndarray, motor_radps: np.ndarray) -> np.ndarray:
        """Each axis's motor torque (N m) at these motor angles and velocities."""
        return np.array([a.torque(q / TWO_PI, w / TWO_PI)
                         for a, q, w in zip(self.axes, motor_rad, motor_radps, strict=True)])

    def _sample(self) -> None:
        """Give each axis its motor's angle, velocity and torque (its encoder)."""
        q, w, tau = self.physics.motor_rad, self.physics.motor_radps, self.physics.motor_torque_nm
        for i, axis in enumerate(self.axes):
            axis.pos_turns = float(q[i]) / TWO_PI
            axis.vel_turns = float(w[i]) / TWO_PI
            axis.torque_nm = float(tau[i])
