"""Simulated moteus controllers on a CAN-FD bus, answering the register protocol as the firmware
does (SPEC §11), over the linkage's physics double (``sim_device.joint_double``).

The protocol, written from mjbots' reference (``docs/reference.md``, "A.1 Subframes" and "A.2b
Registers", in mjbots/moteus) and independent of the ``moteus`` Python library, which the
double's tests use as the client:

- **CAN id**: ``prefix << 16 | reply_required (bit 15) | source << 8 | destination``; a reply
  goes from the controller's id to the request's source, with the same prefix.
- **Subframes**: ``0x00|type<<2|n`` writes ``n`` consecutive registers (``n = 0``: a varuint
  count follows), ``0x10|type<<2|n`` reads them, ``0x20|type<<2|n`` is their reply, ``0x31``
  a read error, ``0x50`` a NOP (padding); type 0..3 is int8, int16, int32, float32
  (little-endian), registers are varuints.
- **Scaling**: integer values are multiplied by a per-kind scale (position 0.01, 0.0001, 0.00001
  rev for int8/16/32; velocity 0.1, 0.00025, 0.00001 rev/s; torque 0.5, 0.01, 0.001 N m; ...),
  the type's minimum is NaN; floats are unscaled.
- **Modes**: STOPPED 0, FAULT 1, CURRENT 9, POSITION 10, TIMEOUT 11. Writing the mode register
  starts that mode with the command registers the frame wrote and the others at their
  defaults. In POSITION, ``tau = kp kp_scale (x_c - x) + kd kd_scale (v_c - v) + ff`` (x_c NaN:
  no position term), clamped to ``maximum_torque`` and the controller's own limit. A POSITION
  command's ``watchdog_timeout`` (register 0x027, else ``default_timeout_s``; NaN: none)
  elapsing without a further command enters TIMEOUT, motor off (``servo.timeout_mode = 0``);
  FAULT and TIMEOUT ignore every command but a stop, which clears them. CURRENT mode (q and d
  current, torque ``= kt q``) has no timeout, as in the firmware.

:class:`MoteusDouble` is the controllers of ``[device] joint_ids`` over the linkage, stepped like
:class:`~sim_device.joystick.JoystickFirmware` (``step(dt_s, rx)`` returns the frames to send),
so :class:`~sim_device.emulator.FirmwareHost` runs it on any endpoint that carries CAN-FD (the
memory wire, python-can's virtual bus, ``udp_loopback`` between processes). Faults from
``[faults]``: a motor driver fault (code 33) on the first controller, an encoder fault (code
35, while it lasts) on the second, the third silent (``heartbeat_stop``: moteus has no
heartbeat, a controller that stops answering is its loss), nothing in or out (bus-off, stall).
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections.abc import Iterable

import numpy as np

from firmware_iface.params import DeviceParams
from sim_device.faults import FaultSchedule
from sim_device.joint_double import JointMechanics
from sim_device.joystick import HandModel
from sim_device.params import FaultParams, JoystickParams

TWO_PI = 2.0 * math.pi
INT8, INT16, INT32, F32 = 0, 1, 2, 3
_STRUCTS = (struct.Struct("<b"), struct.Struct("<h"), struct.Struct("<i"), struct.Struct("<f"))
_MINIMUM = (-(1 << 7), -(1 << 15), -(1 << 31))
STOPPED, FAULT, CURRENT, POSITION, TIMEOUT = 0, 1, 9, 10, 11
REPLY_REQUIRED = 0x8000
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
READ_ERROR = 0x31
NOP = 0x50
UNKNOWN_REGISTER = 1
MOTOR_DRIVER_FAULT, ENCODER_FAULT = 33, 35
Frame = tuple[int, bytes]

Scale = tuple[float, float, float]
POSITION_SCALE: Scale = (0.01, 0.0001, 0.00001)
VELOCITY_SCALE: Scale = (0.1, 0.00025, 0.00001)
ACCEL_SCALE: Scale = (0.05, 0.001, 0.00001)
TORQUE_SCALE: Scale = (0.5, 0.01, 0.001)
PWM_SCALE: Scale = (1 / 127, 1 / 32767, 1 / 2147483647)
VOLTAGE_SCALE: Scale = (0.5, 0.1, 0.001)
TEMPERATURE_SCALE: Scale = (1.0, 0.1, 0.001)
TIME_SCALE: Scale = (0.01, 0.001, 0.000001)
CURRENT_SCALE: Scale = (1.0, 0.1, 0.001)
POWER_SCALE: Scale = (10.0, 0.05, 0.0001)

REGISTERS: dict[int, tuple[str, Scale | None]] = {
    0x000: ("mode", None), 0x001: ("position", POSITION_SCALE),
    0x002: ("velocity", VELOCITY_SCALE), 0x003: ("torque", TORQUE_SCALE),
    0x004: ("q_current", CURRENT_SCALE), 0x005: ("d_current", CURRENT_SCALE),
    0x006: ("abs_position", POSITION_SCALE), 0x007: ("power", POWER_SCALE),
    0x00A: ("motor_temperature", TEMPERATURE_SCALE), 0x00B: ("trajectory_complete", None),
    0x00C: ("home_state", None), 0x00D: ("voltage", VOLTAGE_SCALE),
    0x00E: ("temperature", TEMPERATURE_SCALE), 0x00F: ("fault", None),
    0x01C: ("command_q_current", CURRENT_SCALE), 0x01D: ("command_d_current", CURRENT_SCALE),
    0x020: ("command_position", POSITION_SCALE), 0x021: ("command_velocity", VELOCITY_SCALE),
    0x022: ("command_feedforward_torque", TORQUE_SCALE), 0x023: ("command_kp_scale", PWM_SCALE),
    0x024: ("command_kd_scale", PWM_SCALE), 0x025: ("command_maximum_torque", TORQUE_SCALE),
    0x026: ("command_stop_position", POSITION_SCALE), 0x027: ("command_timeout", TIME_SCALE),
    0x028: ("command_velocity_limit", VELOCITY_SCALE), 0x029: ("command_accel_limit", ACCEL_SCALE),
    0x02A: ("command_fixed_voltage_override", VOLTAGE_SCALE),
    0x02B: ("command_ilimit_scale", PWM_SCALE),
    0x02C: ("command_fixed_current_override", CURRENT_SCALE),
    0x02D: ("command_ignore_position_bounds", None),
}
REGISTER_OF = {name: reg for reg, (name, _) in REGISTERS.items()}
POSITION_DEFAULTS = {
    "command_position": math.nan, "command_velocity": 0.0, "command_feedforward_torque": 0.0,
    "command_kp_scale": 1.0, "command_kd_scale": 1.0, "command_maximum_torque": math.inf,
    "command_stop_position": math.nan, "command_velocity_limit": math.nan,
    "command_accel_limit": math.nan,
}


class MultiplexError(ValueError):
    """A frame the register protocol cannot parse (bad subframe, truncated value)."""


def read_varuint(data: bytes, offset: int) -> tuple[int, int]:
    """The varuint at ``offset`` (7 bits a byte, least significant first) and the offset after."""
    value = shift = 0
    for i in range(5):
        if offset + i >= len(data):
            break
        byte = data[offset + i]
        value |= (byte & 0x7F) << shift
        shift += 7
        if not byte & 0x80:
            return value, offset + i + 1
    raise MultiplexError(f"bad varuint at byte {offset}")


def varuint(value: int) -> bytes:
    """``value`` as a varuint."""
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


def to_physical(register: int, kind: int, raw: float) -> float:
    """A register's wire value in its unit (scaled integers; the type's minimum is NaN)."""
    scale = REGISTERS.get(register, ("", None))[1]
    if kind == F32:
        return float(raw)
    if scale is None:
        return float(raw)
    if raw == _MINIMUM[kind]:
        return math.nan
    return raw * scale[kind]


def to_wire(register: int, kind: int, value: float) -> float | int:
    """A value in its unit as the register's wire value of type ``kind`` (saturated)."""
    if kind == F32:
        return float(value)
    scale = REGISTERS.get(register, ("", None))[1]
    if not math.isfinite(value):
        return _MINIMUM[kind] if scale is not None else 0
    scaled = value / scale[kind] if scale is not None else value
    top = -_MINIMUM[kind] - 1
    return int(max(-top, min(top, round(scaled))))


def parse_request(data: bytes) -> tuple[list[tuple[int, float]], list[tuple[int, int]]]:
    """A request's writes (register, value in its unit) and reads (register, type), in order;
    parsing ends at padding (NOP) and raises :class:`MultiplexError` on anything else."""
    writes: list[tuple[int, float]] = []
    reads: list[tuple[int, int]] = []
    i = 0
    while i < len(data):
        cmd = data[i]
        i += 1
        if cmd == NOP:
            continue
        upper, kind, count = cmd & 0xF0, (cmd >> 2) & 0x03, cmd & 0x03
        if upper not in (0x00, 0x10):
            raise MultiplexError(f"subframe 0x{cmd:02x} is not a write or a read")
        if count == 0:
            count, i = read_varuint(data, i)
        register, i = read_varuint(data, i)
        for r in range(register, register + count):
            if upper == 0x10:
                reads.append((r, kind))
                continue
            size = _STRUCTS[kind].size
            if i + size > len(data):
                raise MultiplexError(f"write of register 0x{r:03x} is cut short")
            writes.append((r, to_physical(r, kind, _STRUCTS[kind].unpack_from(data, i)[0])))
            i += size
    return writes, reads


def encode_reply(values: Iterable[tuple[int, int, float | None]]) -> bytes:
    """Reply subframes for (register, type, value; None: unknown register -> read error), runs
    of consecutive registers of one type sharing a subframe."""
    out = bytearray()
    run: list[tuple[int, int, float]] = []

    def flush() -> None:
        if not run:
            return
        first, kind = run[0][0], run[0][1]
        n = len(run)
        out.append(0x20 | kind << 2 | (n if n <= 3 else 0))
        if n > 3:
            out.extend(varuint(n))
        out.extend(varuint(first))
        for reg, _, value in run:
            out.extend(_STRUCTS[kind].pack(to_wire(reg, kind, value)))
        run.clear()

    for reg, kind, value in values:
        if value is None:
            flush()
            out += bytes([READ_ERROR]) + varuint(reg) + varuint(UNKNOWN_REGISTER)
            continue
        if run and (run[-1][1] != kind or run[-1][0] + 1 != reg):
            flush()
        run.append((reg, kind, value))
    flush()
    return bytes(out)


def padded(data: bytes) -> bytes:
    """``data`` padded with NOPs to the next CAN-FD length (as the firmware pads)."""
    size = next((n for n in FD_LENGTHS if n >= len(data)), len(data))
    return data + bytes([NOP]) * (size - len(data))


@dataclasses.dataclass(frozen=True)
class ControllerParams:
    """One simulated controller's configuration (the firmware's ``conf`` values it uses)."""

    kp_nm_per_rev: float = 4.0
    """``servo.pid_position.kp`` (N m per revolution)."""
    kd_nm_s_per_rev: float = 0.2
    """``servo.pid_position.kd`` (N m per rev/s)."""
    max_torque_nm: float = 2.0
    """The controller's own torque limit (``servo.max_current_A`` times its torque constant)."""
    torque_constant_nm_per_a: float = 0.1
    default_timeout_s: float = 0.1
    """``servo.default_timeout_s``: a POSITION command that omits ``watchdog_timeout``."""
    voltage_v: float = 24.0
    temperature_c: float = 30.0


class MoteusController:
    """The register protocol and modes of one controller (its own clock is the caller's)."""

    def __init__(self, can_id: int, params: ControllerParams | None = None) -> None:
        self.can_id = can_id
        self.params = params or ControllerParams()
        self.mode = STOPPED
        self.fault_code = 0
        self.command: dict[str, float] = {}
        self.position_rev = 0.0
        self.velocity_rev_s = 0.0
        self.torque_nm = 0.0
        self.timeout_s = math.nan
        self.last_command_s = 0.0
        self.timeouts = 0

    def receive(self, data: bytes, now_s: float) -> list[tuple[int, int]]:
        """Apply a request's writes at ``now_s``; the reads it asks (register, type)."""
        writes, reads = parse_request(data)
        values = dict(writes)
        mode = values.pop(REGISTER_OF["mode"], None)
        if mode is not None:
            named = {REGISTERS[r][0]: v for r, v in values.items() if r in REGISTERS}
            self._start(int(mode), named, now_s)
        return reads

    def _start(self, mode: int, command: dict[str, float], now_s: float) -> None:
        if mode == STOPPED:
            self.mode, self.fault_code, self.command = STOPPED, 0, {}
            return
        if self.mode in (FAULT, TIMEOUT) or mode not in (POSITION, CURRENT):
            return
        defaults = POSITION_DEFAULTS if mode == POSITION else {"command_q_current": 0.0,
                                                                "command_d_current": 0.0}
        self.mode = mode
        self.command = {**defaults, **{k: v for k, v in command.items() if k in defaults}}
        timeout = command.get("command_timeout", self.params.default_timeout_s)
        self.timeout_s = timeout if mode == POSITION else math.nan
        self.last_command_s = now_s

    def supervise(self, now_s: float) -> None:
        """The command timeout: POSITION with no command for ``timeout_s`` enters TIMEOUT."""
        if (self.mode == POSITION and math.isfinite(self.timeout_s)
                and now_s - self.last_command_s > self.timeout_s):
            self.mode = TIMEOUT
            self.timeouts += 1

    def inject_fault(self, code: int) -> None:
        """Enter FAULT with ``code`` (a moteus fault code, e.g. 33 motor driver fault)."""
        self.mode, self.fault_code = FAULT, int(code)

    def motor_torque(self) -> float:
        """The torque (N m) the motor applies in the present mode and state."""
        c, p = self.command, self.params
        if self.mode == POSITION:
            target = c["command_position"]
            tau = c["command_feedforward_torque"] + p.kd_nm_s_per_rev * c["command_kd_scale"] * (
                c["command_velocity"] - self.velocity_rev_s)
            if math.isfinite(target):
                tau += p.kp_nm_per_rev * c["command_kp_scale"] * (target - self.position_rev)
            limit = min(p.max_torque_nm, abs(c["command_maximum_torque"]))
        elif self.mode == CURRENT:
            tau, limit = p.torque_constant_nm_per_a * c["command_q_current"], p.max_torque_nm
        else:
            return 0.0
        return max(-limit, min(limit, tau)) if math.isfinite(tau) else 0.0

    def sense(self, position_rad: float, velocity_rad_s: float, torque_nm: float) -> None:
        """The encoder's angle and velocity and the torque applied, for the next replies."""
        self.position_rev = position_rad / TWO_PI
        self.velocity_rev_s = velocity_rad_s / TWO_PI
        self.torque_nm = torque_nm

    def register(self, register: int) -> float | None:
        """A register's value in its unit (None: a register this double does not serve)."""
        name = REGISTERS.get(register, ("", None))[0]
        p = self.params
        live = {
            "mode": float(self.mode), "position": self.position_rev,
            "velocity": self.velocity_rev_s, "torque": self.torque_nm,
            "q_current": self.torque_nm / p.torque_constant_nm_per_a, "d_current": 0.0,
            "abs_position": self.position_rev, "power": 0.0, "motor_temperature": p.temperature_c,
            "trajectory_complete": 0.0, "home_state": 0.0, "voltage": p.voltage_v,
            "temperature": p.temperature_c, "fault": float(self.fault_code),
        }
        if name in live:
            return live[name]
        if name.startswith("command_"):
            return self.command.get(name, math.nan)
        return None

    def reply(self, reads: list[tuple[int, int]]) -> bytes:
        """The reply payload to ``reads`` (register, type)."""
        return encode_reply((reg, kind, self.register(reg)) for reg, kind in reads)


@dataclasses.dataclass
class DoubleHealth:
    """What the bus double saw."""

    frames: int = 0
    replies: int = 0
    bad_frames: int = 0
    foreign_frames: int = 0


def controller_params(device: DeviceParams) -> ControllerParams:
    """The simulated controllers' configuration from ``[device]``: ``moteus_kp`` and
    ``moteus_kd`` (``servo.pid_position``), the torque limit, the torque constant and the
    command timeout (``servo.default_timeout_s`` = ``watchdog_ms``)."""
    return ControllerParams(kp_nm_per_rev=device.moteus_kp, kd_nm_s_per_rev=device.moteus_kd,
                            max_torque_nm=device.motor_torque_limit,
                            torque_constant_nm_per_a=device.torque_constant,
                            default_timeout_s=device.watchdog_ms / 1000.0)


class MoteusDouble:
    """The moteus controllers of ``[device] joint_ids`` (prefix ``moteus_can_prefix``) over the
    linkage's physics with the hand, on their own clock (``time_s``); ``params`` overrides
    their configuration (:func:`controller_params`)."""

    def __init__(self, device: DeviceParams | None = None,
                 joystick: JoystickParams | None = None, hand: HandModel | None = None,
                 faults: FaultParams | None = None, params: ControllerParams | None = None,
                 encoder_origin: str = "absolute", netft_port: int | None = None) -> None:
        self.device = device or DeviceParams(protocol="moteus", joint_ids=[1, 2, 3])
        d = self.device
        config = params or controller_params(d)
        self.controllers = [MoteusController(int(i), config) for i in d.joint_ids]
        self._by_id = {c.can_id: j for j, c in enumerate(self.controllers)}
        self.can_prefix = d.moteus_can_prefix
        sim = joystick or JoystickParams()
        self.physics = JointMechanics(d, hand, sim.max_substep, encoder_origin,
                                      netft_port=netft_port, gravity_mps2=sim.gravity,
                                      faults=faults)
        """The linkage's physics behind the controllers' motors (``sim_device.joint_double``)."""
        self.schedule = FaultSchedule(faults or FaultParams())
        self.health = DoubleHealth()
        self.muted: set[int] = set()
        """Indices of controllers that answer nothing (a cut wire, a dead board)."""
        self._silenced: set[int] = set()
        self.bad_frames = 0
        self.torques_nm = np.zeros(len(self.controllers))
        self._clock_ns = 0
        self._motor_faulted = False
        self._sense()

    @property
    def time_s(self) -> float:
        """s since boot (whole nanoseconds)."""
        return self._clock_ns / 1e9

    @property
    def engaged(self) -> bool:
        """True when every controller is in POSITION mode (driving its motor)."""
        return all(c.mode == POSITION for c in self.controllers)

    def note_bad_frames(self, count: int = 1) -> None:
        """Frames the transport rejected before decoding."""
        self.bad_frames += max(0, count)

    def close(self) -> None:
        """Close what the double serves beside the bus (the Net F/T box)."""
        self.physics.close()

    def step(self, dt_s: float, rx_frames: Iterable[Frame] = ()) -> list[Frame]:
        """Answer the frames received (at the present time), run the injected faults and each
        controller's timeout, then the mechanics for ``dt_s`` under the motors' torques; the
        replies to send."""
        t = self.time_s
        s = self.schedule
        off = s.bus_off(t) or s.stalled(t)
        replies: list[Frame] = []
        if not off:
            for can_id, data in rx_frames:
                reply = self._frame(can_id, data, t)
                if reply is not None:
                    replies.append(reply)
        self._inject(t)
        for c in self.controllers:
            c.supervise(t)
        self.physics.motors(self.engaged, t)
        self.physics.step(dt_s, self._torques)
        self._clock_ns += round(dt_s * 1e9)
        self._sense()
        self.physics.serve_sensor(self.time_s)
        return [] if off else replies

    def _inject(self, t: float) -> None:
        """The faults of ``[faults]`` due at ``t`` (module docstring)."""
        s = self.schedule
        if s.motor_error(t) and not self._motor_faulted:
            self._motor_faulted = True
            self.controllers[0].inject_fault(MOTOR_DRIVER_FAULT)
        if len(self.controllers) > 1 and s.encoder_failed(t):
            enc = self.controllers[1]
            if enc.mode != FAULT:
                enc.inject_fault(ENCODER_FAULT)
        self._silenced = {2} if len(self.controllers) > 2 and s.heartbeat_stopped(t) else set()

    def _torques(self, motor_rad: np.ndarray, motor_radps: np.ndarray) -> np.ndarray:
        """Each controller's motor torque (N m) at these motor angles and velocities."""
        for c, q, w in zip(self.controllers, motor_rad, motor_radps, strict=True):
            c.position_rev, c.velocity_rev_s = float(q) / TWO_PI, float(w) / TWO_PI
        self.torques_nm = np.array([c.motor_torque() for c in self.controllers])
        return self.torques_nm

    def _sense(self) -> None:
        q, v = self.physics.motor_rad, self.physics.motor_radps
        tau = self.physics.motor_torque_nm
        for j, c in enumerate(self.controllers):
            c.sense(float(q[j]), float(v[j]), float(tau[j]))

    def _frame(self, can_id: int, data: bytes, now: float) -> Frame | None:
        """The reply to one frame (None: not for us, no reply asked, or muted)."""
        j = self._by_id.get(can_id & 0x7F)
        if j is None or (can_id >> 16) & 0x1FFF != self.can_prefix:
            self.health.foreign_frames += 1
            return None
        self.health.frames += 1
        if j in self.muted or j in self._silenced:
            return None
        target = self.controllers[j]
        try:
            reads = target.receive(bytes(data), now)
        except MultiplexError:
            self.health.bad_frames += 1
            return None
        if not (can_id & REPLY_REQUIRED and reads):
            return None
        source = (can_id >> 8) & 0x7F
        self.health.replies += 1
        return ((self.can_prefix << 16) | (target.can_id << 8) | source,
                padded(target.reply(reads)))
