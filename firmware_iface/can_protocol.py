"""The joystick's CAN protocol (SPEC §7): typed messages and their hot-path codecs.

Frame layouts come from the shipped DBC (``firmware_iface.dbc``); this module only gives them
types and physical units. Frame id = the DBC's base id + node id (CANopen style: state
``0x180``/``0x280``, command ``0x200``, heartbeat ``0x700``), so several joysticks share a bus.
"""

from __future__ import annotations

import enum
import math
import struct
from typing import NamedTuple

from firmware_iface.dbc import MessageLayout, load_layouts

LAYOUTS = load_layouts()
_POS = LAYOUTS["DEVICE_STATE_POS"]
_FORCE = LAYOUTS["DEVICE_STATE_FORCE"]
_CMD = LAYOUTS["MASTER_COMMAND"]
_HB = LAYOUTS["DEVICE_HEARTBEAT"]
_CMD_PACK = _CMD.codec.pack
_POS_UNPACK, _FORCE_UNPACK = _POS.codec.unpack, _FORCE.codec.unpack

STATE_POS_ID = _POS.base_id
STATE_FORCE_ID = _FORCE.base_id
COMMAND_ID = _CMD.base_id
HEARTBEAT_ID = _HB.base_id
MAX_NODE_ID = 0x7F
PROTOCOL_VERSION = 1
POSITION_LSB_M = _POS.signals[0].scale
FORCE_LSB_N = _FORCE.signals[0].scale
_RAW_MIN, _RAW_MAX = -32768, 32767


class Mode(enum.IntEnum):
    """What the device does with a command's three values."""

    IDLE = 0
    POSITION = 1
    FORCE = 2


MODE_IDLE, MODE_POSITION, MODE_FORCE = Mode.IDLE, Mode.POSITION, Mode.FORCE
"""The modes as module constants, for the 1 kHz path: looking a member up on its enum class
costs about 130 ns a time, a module constant a tenth of it."""


class Status(enum.IntFlag):
    """Status bits of the device state (DBC comment of ``status``)."""

    MOTORS_ON = 1
    ENGAGED = 2
    WATCHDOG = 4
    FAULT = 8
    CALIBRATED = 16
    ADMITTANCE = 32


class Fault(enum.IntFlag):
    """Fault flags of the heartbeat (DBC comment of ``fault_flags``)."""

    WATCHDOG_TRIP = 1
    STUCK_SENSOR = 2
    FORCE_LIMIT = 4
    WORKSPACE_LIMIT = 8
    BAD_FRAMES = 16
    OVER_TEMPERATURE = 32


class NodeState(enum.IntEnum):
    """The device's state in its heartbeat."""

    BOOT = 0
    IDLE = 1
    ACTIVE = 2
    FAULT = 3


class StatePosition(NamedTuple):
    """``DEVICE_STATE_POS``: handle position (m, device frame), status bits, sample counter."""

    position_m: tuple[float, float, float]
    status: int
    counter: int


class StateForce(NamedTuple):
    """``DEVICE_STATE_FORCE``: sensed handle force (N), buttons, the same sample counter."""

    force_n: tuple[float, float, float]
    buttons: int
    counter: int


class Command(NamedTuple):
    """``MASTER_COMMAND``: a mode and three values (m in POSITION mode, N in FORCE mode)."""

    mode: Mode
    values: tuple[float, float, float]
    counter: int


class Heartbeat(NamedTuple):
    """``DEVICE_HEARTBEAT``: node state, protocol version, fault flags, uptime (ms)."""

    node_state: NodeState
    protocol_version: int
    fault_flags: int
    uptime_ms: int


Message = StatePosition | StateForce | Command | Heartbeat


class DecodeError(ValueError):
    """A frame that is not a valid message of this protocol (counted and dropped)."""


def _raw(value: float, lsb: float) -> int:
    """A physical value as a saturated int16 raw value (NaN -> 0)."""
    if not math.isfinite(value):
        return 0 if math.isnan(value) else (_RAW_MAX if value > 0 else _RAW_MIN)
    return max(_RAW_MIN, min(_RAW_MAX, round(value / lsb)))


def _fit_vector(values: tuple[float, float, float], lsb: float) -> tuple[float, float, float]:
    """A command vector scaled as a whole into the int16 range, so saturation keeps its
    direction (non-finite components are left to :func:`_raw`)."""
    limit = _RAW_MAX * lsb
    a, b, c = values
    if -limit <= a <= limit and -limit <= b <= limit and -limit <= c <= limit:
        return values  # in range (and finite): the common case, without a generator
    big = max((abs(v) for v in values if math.isfinite(v)), default=0.0)
    if big <= limit:
        return values
    k = limit / big
    return (values[0] * k, values[1] * k, values[2] * k)


def command_lsb(mode: Mode) -> float:
    """Units of a command's raw values: metres or newtons per bit (1 for IDLE)."""
    return POSITION_LSB_M if mode == MODE_POSITION else FORCE_LSB_N if mode == MODE_FORCE else 1.0


def frame_id(base_id: int, node_id: int) -> int:
    """The CAN id of a message for a node."""
    return base_id + node_id


def encode_command(mode: Mode, values: tuple[float, float, float], counter: int,
                   node_id: int) -> tuple[int, bytes]:
    """(CAN id, payload) of a ``MASTER_COMMAND``: :func:`encode` of a :class:`Command`
    without building one (the loop sends one a tick)."""
    if mode == MODE_IDLE:
        return COMMAND_ID + node_id, _CMD_PACK(0, counter & 0xFF, 0, 0, 0)
    lsb = POSITION_LSB_M if mode == MODE_POSITION else FORCE_LSB_N
    x, y, z = values
    limit = _RAW_MAX * lsb
    if -limit <= x <= limit and -limit <= y <= limit and -limit <= z <= limit:
        # finite and in range (the common case): _raw's clamps cannot bind, since |v| /
        # lsb <= 32767 rounds to at most 32767
        return COMMAND_ID + node_id, _CMD_PACK(mode, counter & 0xFF, round(x / lsb),
                                               round(y / lsb), round(z / lsb))
    x, y, z = _fit_vector(values, lsb)
    return COMMAND_ID + node_id, _CMD_PACK(int(mode), counter & 0xFF, _raw(x, lsb),
                                           _raw(y, lsb), _raw(z, lsb))


def _pack_state(layout: MessageLayout, vector: tuple[float, float, float], lsb: float,
                bits: int, counter: int) -> bytes:
    """The payload of a device state frame: a saturated vector in ``lsb`` units, then its
    status or button byte and the sample counter (both halves of a sample share the shape)."""
    x, y, z = vector
    return layout.codec.pack(_raw(x, lsb), _raw(y, lsb), _raw(z, lsb), bits & 0xFF,
                             counter & 0xFF)


def encode(message: Message, node_id: int) -> tuple[int, bytes]:
    """(CAN id, 8-byte payload) of a message for ``node_id``; values saturate at the range."""
    if isinstance(message, StatePosition):
        data = _pack_state(_POS, message.position_m, POSITION_LSB_M, message.status,
                           message.counter)
        return STATE_POS_ID + node_id, data
    if isinstance(message, StateForce):
        data = _pack_state(_FORCE, message.force_n, FORCE_LSB_N, message.buttons,
                           message.counter)
        return STATE_FORCE_ID + node_id, data
    if isinstance(message, Command):
        return encode_command(message.mode, message.values, message.counter, node_id)
    if isinstance(message, Heartbeat):
        data = _HB.codec.pack(
            int(message.node_state),
            message.protocol_version & 0xFF,
            message.fault_flags & 0xFFFF,
            message.uptime_ms & 0xFFFFFFFF,
        )
        return HEARTBEAT_ID + node_id, data
    raise TypeError(f"not a protocol message: {message!r}")


def decode(can_id: int, data: bytes, node_id: int) -> Message | None:
    """The message of a frame addressed to/from ``node_id``; ``None`` for other ids (another
    node's traffic); :class:`DecodeError` for a malformed frame of ours."""
    base = can_id - node_id
    try:
        if base == STATE_POS_ID:
            x, y, z, status, counter = _POS_UNPACK(data)
            return StatePosition(
                (x * POSITION_LSB_M, y * POSITION_LSB_M, z * POSITION_LSB_M), status, counter
            )
        if base == STATE_FORCE_ID:
            x, y, z, buttons, counter = _FORCE_UNPACK(data)
            return StateForce((x * FORCE_LSB_N, y * FORCE_LSB_N, z * FORCE_LSB_N), buttons, counter)
        if base == COMMAND_ID:
            mode, counter, x, y, z = _CMD.codec.unpack(data)
            if mode > Mode.FORCE:
                raise DecodeError(f"command mode {mode} is not IDLE, POSITION or FORCE")
            lsb = command_lsb(Mode(mode))
            return Command(Mode(mode), (x * lsb, y * lsb, z * lsb), counter)
        if base == HEARTBEAT_ID:
            state, version, faults, uptime = _HB.codec.unpack(data)
            if state > NodeState.FAULT:
                raise DecodeError(f"heartbeat node state {state} is unknown")
            return Heartbeat(NodeState(state), version, faults, uptime)
    except struct.error:
        raise DecodeError(f"frame 0x{can_id:03X} has {len(data)} bytes, expected 8") from None
    return None


def counter_gap(previous: int | None, current: int) -> int:
    """Frames missing between two counters (mod 256): 0 in order, > 0 lost, < 0 reordered or
    repeated (a step back of up to 127)."""
    if previous is None:
        return 0
    d = (current - previous - 1) % 256
    return d if d < 128 else d - 256
