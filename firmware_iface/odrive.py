"""ODrive CANSimple, firmware 0.6.x and 0.5.x: frame ids, enums and codecs (SPEC §11).

Classic CAN, standard 11-bit ids ``node_id << 5 | cmd_id`` (node 0-63), every signal
little-endian and byte-aligned, floats IEEE 754 single. The layouts are written down once here,
as ``struct`` formats per message and firmware, and checked in ``tests/test_odrive_wire.py``
against ODrive's own definitions (shipped in ``tests/vendor/odrive/``): the 0.5.6 DBC
``tools/odrive-cansimple.dbc`` of odriverobotics/ODrive, decoded by cantools, and for 0.6.x the
``can_simple_messages.hpp`` that ODrive generates from its DBC (odriverobotics/ros_odrive).

What differs between the two firmwares, as far as this master uses them:

- **Heartbeat** (0x01): both start with ``Axis_Error`` u32 and ``Axis_State`` u8. 0.5 then has
  one-bit ``Motor_Error_Flag`` (bit 40), ``Encoder_Error_Flag`` (48), ``Controller_Error_Flag``
  (56) and ``Trajectory_Done_Flag`` (63); 0.6 has ``Procedure_Result`` u8 (byte 5) and
  ``Trajectory_Done_Flag`` (bit 48). ``Axis_Error`` means different bits: 0.5's axis errors
  (``MOTOR_FAILED`` 0x40, ``ENCODER_FAILED`` 0x100, ``WATCHDOG_TIMER_EXPIRED`` 0x800, ...), 0.6's
  ODrive errors (``ODriveError``: ``DRV_FAULT`` 0x20, ``MISSING_ESTIMATE`` 0x8,
  ``WATCHDOG_TIMER_EXPIRED`` 0x1000000, ...).
- **0x03**: 0.5 ``Get_Motor_Error`` (one u32 in the DBC; the 0.5 firmware writes 64 bits), 0.6
  ``Get_Error`` (``Active_Errors`` u32, ``Disarm_Reason`` u32). 0.5 also has
  ``Get_Encoder_Error`` (0x04) and ``Get_Controller_Error`` (0x1D); in 0.6 0x04/0x05 are the SDO
  messages and 0x1D is ``Get_Powers``.
- **0x1C**: 0.5 ``Get_ADC_Voltage``, 0.6 ``Get_Torques`` (``Torque_Target``,
  ``Torque_Estimate``, Nm). On 0.5 the torque applied is read as ``Get_Iq`` (0x14, A) times the
  torque constant.
- **Clear_Errors** (0x18): 0 bytes on 0.5, 1 byte (``Identify``) on 0.6.
- The same on both: Set_Axis_State (0x07), Get_Encoder_Estimates (0x09, turns and turns/s),
  Set_Controller_Mode (0x0B), Set_Input_Pos (0x0C; velocity and torque feed-forward as int16
  of 0.001), Set_Input_Torque (0x0E, Nm), Set_Limits (0x0F), Get_Iq (0x14), Set_Pos_Gain
  (0x1A), Set_Vel_Gains (0x1B), the axis states and the control and input modes.

Any Get_ message can also be asked for by a remote (RTR) frame with its id. Estop (0x02) is in
0.6's header; the 0.5 firmware has it too (``can_simple.hpp``) but its DBC does not, and this
master does not send it.
"""

from __future__ import annotations

import enum
import re
import struct
from typing import NamedTuple

FIRMWARES = ("0.6", "0.5")
MAX_NODE_ID = 0x3F
CMD_BITS = 5
CMD_MASK = (1 << CMD_BITS) - 1
FF_LSB = 0.001
"""Turns/s and Nm per bit of Set_Input_Pos's int16 feed-forwards."""


class Cmd(enum.IntEnum):
    """Command ids (the low 5 bits of a frame id) this master and the double use."""

    GET_VERSION = 0x00  # 0.6
    HEARTBEAT = 0x01
    ESTOP = 0x02
    GET_ERROR = 0x03  # 0.6 Get_Error; 0.5 Get_Motor_Error
    GET_ENCODER_ERROR = 0x04  # 0.5 only
    SET_AXIS_STATE = 0x07
    GET_ENCODER_ESTIMATES = 0x09
    SET_CONTROLLER_MODE = 0x0B
    SET_INPUT_POS = 0x0C
    SET_INPUT_VEL = 0x0D
    SET_INPUT_TORQUE = 0x0E
    SET_LIMITS = 0x0F
    GET_IQ = 0x14
    GET_BUS_VOLTAGE_CURRENT = 0x17
    CLEAR_ERRORS = 0x18
    SET_POS_GAIN = 0x1A
    SET_VEL_GAINS = 0x1B
    GET_TORQUES = 0x1C  # 0.6 only (0.5: Get_ADC_Voltage)
    GET_CONTROLLER_ERROR = 0x1D  # 0.5 only (0.6: Get_Powers)


class AxisState(enum.IntEnum):
    """``Axis_State`` / ``Axis_Requested_State`` (the same on both firmwares)."""

    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8


class ControlMode(enum.IntEnum):
    """``Control_Mode`` of Set_Controller_Mode."""

    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(enum.IntEnum):
    """``Input_Mode`` of Set_Controller_Mode (this master uses PASSTHROUGH)."""

    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2
    POS_FILTER = 3
    TRAP_TRAJ = 5
    TORQUE_RAMP = 6


class Error06(enum.IntFlag):
    """0.6 ``ODriveError`` bits (heartbeat ``Axis_Error``, Get_Error ``Active_Errors`` and
    ``Disarm_Reason``), as in ros_odrive's ``odrive_enums.h``."""

    INITIALIZING = 0x1
    SYSTEM_LEVEL = 0x2
    TIMING_ERROR = 0x4
    MISSING_ESTIMATE = 0x8
    BAD_CONFIG = 0x10
    DRV_FAULT = 0x20
    MISSING_INPUT = 0x40
    DC_BUS_OVER_VOLTAGE = 0x100
    DC_BUS_UNDER_VOLTAGE = 0x200
    DC_BUS_OVER_CURRENT = 0x400
    DC_BUS_OVER_REGEN_CURRENT = 0x800
    CURRENT_LIMIT_VIOLATION = 0x1000
    MOTOR_OVER_TEMP = 0x2000
    INVERTER_OVER_TEMP = 0x4000
    VELOCITY_LIMIT_VIOLATION = 0x8000
    POSITION_LIMIT_VIOLATION = 0x10000
    WATCHDOG_TIMER_EXPIRED = 0x1000000
    ESTOP_REQUESTED = 0x2000000
    SPINOUT_DETECTED = 0x4000000
    BRAKE_RESISTOR_DISARMED = 0x8000000
    THERMISTOR_DISCONNECTED = 0x10000000
    CALIBRATION_ERROR = 0x40000000


class AxisError05(enum.IntFlag):
    """0.5 axis error bits (heartbeat ``Axis_Error``), as in the 0.5.6 DBC's value table."""

    INVALID_STATE = 0x1
    MOTOR_FAILED = 0x40
    SENSORLESS_ESTIMATOR_FAILED = 0x80
    ENCODER_FAILED = 0x100
    CONTROLLER_FAILED = 0x200
    WATCHDOG_TIMER_EXPIRED = 0x800
    MIN_ENDSTOP_PRESSED = 0x1000
    MAX_ENDSTOP_PRESSED = 0x2000
    ESTOP_REQUESTED = 0x4000
    HOMING_WITHOUT_ENDSTOP = 0x20000
    OVER_TEMP = 0x40000
    UNKNOWN_POSITION = 0x80000


WATCHDOG_ERROR = {"0.6": int(Error06.WATCHDOG_TIMER_EXPIRED),
                  "0.5": int(AxisError05.WATCHDOG_TIMER_EXPIRED)}
"""The ``Axis_Error`` bit of an expired axis watchdog, per firmware."""


class Heartbeat(NamedTuple):
    """An axis heartbeat, either firmware: ``axis_error`` (that firmware's bits), state, and the
    0.5 error flags (0 on 0.6) or the 0.6 procedure result (0 on 0.5)."""

    axis_error: int
    axis_state: int
    procedure_result: int = 0
    trajectory_done: bool = False
    motor_error: bool = False
    encoder_error: bool = False
    controller_error: bool = False

    @property
    def faulted(self) -> bool:
        """True when the axis reports any error."""
        return bool(self.axis_error or self.motor_error or self.encoder_error
                    or self.controller_error)


class Layout(NamedTuple):
    """One message of one firmware: its vendor name, command id, ``struct`` format and the
    signal names it packs, in order (``scales``: physical units per raw unit, 1 for floats)."""

    name: str
    cmd: int
    fmt: struct.Struct
    signals: tuple[str, ...]
    scales: tuple[float, ...]
    codes: str
    """The ``struct`` codes of the signals, padding left out."""


def _layout(name: str, cmd: Cmd, fmt: str, signals: tuple[str, ...],
            scales: tuple[float, ...] | None = None) -> Layout:
    codes = re.sub(r"\d*x", "", fmt[1:])
    if len(codes) != len(signals):
        raise ValueError(f"{name}: {fmt} packs {len(codes)} signals, {len(signals)} named")
    return Layout(name, int(cmd), struct.Struct(fmt), signals,
                  scales if scales is not None else (1.0,) * len(signals), codes)


_COMMON = (
    _layout("Set_Axis_State", Cmd.SET_AXIS_STATE, "<I4x", ("Axis_Requested_State",)),
    _layout("Get_Encoder_Estimates", Cmd.GET_ENCODER_ESTIMATES, "<ff",
            ("Pos_Estimate", "Vel_Estimate")),
    _layout("Set_Controller_Mode", Cmd.SET_CONTROLLER_MODE, "<II", ("Control_Mode", "Input_Mode")),
    _layout("Set_Input_Pos", Cmd.SET_INPUT_POS, "<fhh", ("Input_Pos", "Vel_FF", "Torque_FF"),
            (1.0, FF_LSB, FF_LSB)),
    _layout("Set_Input_Vel", Cmd.SET_INPUT_VEL, "<ff", ("Input_Vel", "Input_Torque_FF")),
    _layout("Set_Input_Torque", Cmd.SET_INPUT_TORQUE, "<f4x", ("Input_Torque",)),
    _layout("Set_Limits", Cmd.SET_LIMITS, "<ff", ("Velocity_Limit", "Current_Limit")),
    _layout("Get_Iq", Cmd.GET_IQ, "<ff", ("Iq_Setpoint", "Iq_Measured")),
    _layout("Get_Bus_Voltage_Current", Cmd.GET_BUS_VOLTAGE_CURRENT, "<ff",
            ("Bus_Voltage", "Bus_Current")),
    _layout("Set_Pos_Gain", Cmd.SET_POS_GAIN, "<f4x", ("Pos_Gain",)),
    _layout("Set_Vel_Gains", Cmd.SET_VEL_GAINS, "<ff", ("Vel_Gain", "Vel_Integrator_Gain")),
)
LAYOUTS: dict[str, dict[int, Layout]] = {
    "0.6": {lay.cmd: lay for lay in (
        *_COMMON,
        _layout("Estop", Cmd.ESTOP, "<", ()),
        _layout("Heartbeat", Cmd.HEARTBEAT, "<IBBBx",
                ("Axis_Error", "Axis_State", "Procedure_Result", "Trajectory_Done_Flag")),
        _layout("Get_Error", Cmd.GET_ERROR, "<II", ("Active_Errors", "Disarm_Reason")),
        _layout("Clear_Errors", Cmd.CLEAR_ERRORS, "<B", ("Identify",)),
        _layout("Get_Torques", Cmd.GET_TORQUES, "<ff", ("Torque_Target", "Torque_Estimate")),
    )},
    "0.5": {lay.cmd: lay for lay in (
        *_COMMON,
        # byte 7 packs Controller_Error_Flag (bit 56) and Trajectory_Done_Flag (bit 63)
        _layout("Heartbeat", Cmd.HEARTBEAT, "<IBBBB",
                ("Axis_Error", "Axis_State", "Motor_Error_Flag", "Encoder_Error_Flag",
                 "Controller_Error_Flag")),
        _layout("Get_Motor_Error", Cmd.GET_ERROR, "<I4x", ("Motor_Error",)),
        _layout("Get_Encoder_Error", Cmd.GET_ENCODER_ERROR, "<I4x", ("Encoder_Error",)),
        _layout("Get_Controller_Error", Cmd.GET_CONTROLLER_ERROR, "<I4x", ("Controller_Error",)),
        _layout("Clear_Errors", Cmd.CLEAR_ERRORS, "<", ()),
    )},
}

_F32 = struct.Struct("<f4x")
_FF = struct.Struct("<ff")
_II = struct.Struct("<II")
_POS = LAYOUTS["0.6"][Cmd.SET_INPUT_POS].fmt
_HB06 = LAYOUTS["0.6"][Cmd.HEARTBEAT].fmt
_HB05 = LAYOUTS["0.5"][Cmd.HEARTBEAT].fmt
_I16 = 32767


class DecodeError(ValueError):
    """A frame that is not what its id says (wrong length)."""


def frame_id(node_id: int, cmd: int) -> int:
    """The CAN id of command ``cmd`` of axis ``node_id``."""
    return (node_id << CMD_BITS) | cmd


def split_id(can_id: int) -> tuple[int, int]:
    """(node id, command id) of a CAN id."""
    return can_id >> CMD_BITS, can_id & CMD_MASK


def layout(firmware: str, cmd: int) -> Layout:
    """The layout of command ``cmd`` on ``firmware``; KeyError when that firmware has none."""
    return LAYOUTS[firmware][cmd]


def encode(firmware: str, node_id: int, cmd: int, *values: float) -> tuple[int, bytes]:
    """The frame of message ``cmd`` with its signals' physical ``values`` (in the layout's
    order; scaled fields rounded and saturated to their integer range)."""
    lay = LAYOUTS[firmware][cmd]
    raw = [float(v) if code == "f" else _raw_int(v, scale, code)
           for v, scale, code in zip(values, lay.scales, lay.codes, strict=True)]
    return frame_id(node_id, cmd), lay.fmt.pack(*raw)


def _raw_int(value: float, scale: float, code: str) -> int:
    r = round(float(value) / scale)
    if code == "h":
        return max(-_I16 - 1, min(_I16, r))
    return r


def decode(firmware: str, cmd: int, data: bytes) -> tuple[float | int, ...]:
    """The physical signal values of a frame of message ``cmd`` (DecodeError on a wrong
    length)."""
    lay = LAYOUTS[firmware][cmd]
    if len(data) != lay.fmt.size:
        raise DecodeError(f"{lay.name} must be {lay.fmt.size} bytes, got {len(data)}")
    raw = lay.fmt.unpack(data)
    return tuple(r * s if s != 1.0 else r for r, s in zip(raw, lay.scales, strict=True))


# -- the hot path: what runs every tick, specialised ------------------------------------------


def input_torque(node_id: int, torque_nm: float) -> tuple[int, bytes]:
    """Set_Input_Torque (Nm, at the motor), either firmware."""
    return (node_id << CMD_BITS) | 0x0E, _F32.pack(torque_nm)


def input_pos(node_id: int, pos_turns: float, vel_ff: float = 0.0,
              torque_ff: float = 0.0) -> tuple[int, bytes]:
    """Set_Input_Pos: position (turns), velocity (turns/s) and torque (Nm) feed-forwards."""
    v = max(-_I16 - 1, min(_I16, round(vel_ff / FF_LSB)))
    t = max(-_I16 - 1, min(_I16, round(torque_ff / FF_LSB)))
    return (node_id << CMD_BITS) | 0x0C, _POS.pack(pos_turns, v, t)


def encoder_estimates(data: bytes) -> tuple[float, float]:
    """(position turns, velocity turns/s) of a Get_Encoder_Estimates frame."""
    if len(data) != 8:
        raise DecodeError(f"Get_Encoder_Estimates must be 8 bytes, got {len(data)}")
    return _FF.unpack(data)


def float_pair(data: bytes) -> tuple[float, float]:
    """The two floats of Get_Iq, Get_Torques or Get_Bus_Voltage_Current."""
    if len(data) != 8:
        raise DecodeError(f"a two-float message must be 8 bytes, got {len(data)}")
    return _FF.unpack(data)


def heartbeat(firmware: str, data: bytes) -> Heartbeat:
    """The heartbeat in ``data`` on ``firmware``."""
    if len(data) != 8:
        raise DecodeError(f"Heartbeat must be 8 bytes, got {len(data)}")
    if firmware == "0.6":
        err, state, result, done = _HB06.unpack(data)
        return Heartbeat(err, state, result, bool(done & 1))
    err, state, motor, encoder, last = _HB05.unpack(data)
    return Heartbeat(err, state, 0, bool(last & 0x80), bool(motor & 1), bool(encoder & 1),
                     bool(last & 1))


def encode_heartbeat(firmware: str, node_id: int, hb: Heartbeat) -> tuple[int, bytes]:
    """The heartbeat frame an axis on ``firmware`` sends (the double's)."""
    can_id = frame_id(node_id, Cmd.HEARTBEAT)
    if firmware == "0.6":
        return can_id, _HB06.pack(hb.axis_error, hb.axis_state, hb.procedure_result,
                                  int(hb.trajectory_done))
    last = int(hb.controller_error) | (0x80 if hb.trajectory_done else 0)
    return can_id, _HB05.pack(hb.axis_error, hb.axis_state, int(hb.motor_error),
                              int(hb.encoder_error), last)


def error_words(firmware: str, cmd: int, data: bytes) -> tuple[int, int]:
    """The error words of an error message: 0.6 Get_Error (active errors, disarm reason), 0.5
    Get_Motor_Error (64 bits as the firmware writes them, 0), Get_Encoder_Error or
    Get_Controller_Error (the error, 0)."""
    if len(data) != 8:
        raise DecodeError(f"an error message must be 8 bytes, got {len(data)}")
    if firmware == "0.6":
        return _II.unpack(data)
    if cmd == Cmd.GET_ERROR:
        return struct.unpack("<Q", data)[0], 0
    return _II.unpack(data)[0], 0
