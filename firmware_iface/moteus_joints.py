"""moteus controllers on CAN-FD as :class:`JointControllers` (SPEC §11), through the official
``moteus`` library's frame builders and parser (extra ``moteus``: ``pip install -e '.[moteus]'``).

The wire is the library's: each frame's payload is what ``moteus.Controller(id).make_position``,
``make_stop`` and ``make_query`` build, its CAN id is what ``moteus.Transport`` gives it
(:func:`arbitration_id`), its padding is the ``PythonCan`` transport's (NOP bytes 0x50 up to the
next FD length), and each reply is decoded by ``moteus.protocol.parse_reply``. Only the
transport is ours: one python-can bus with ``fd=True``, sent to without waiting and drained with
``recv(timeout=0)``. The library's asyncio ``Transport.cycle`` awaits every reply before it
returns, so a tick using it blocks for the round trip, and back to back it made 1660 cycles of
three controllers a second (p99 1.9 ms) where a 1 kHz schedule needs every one under 1 ms
(``bench/moteus_transport.py``). Building and parsing with the library still costs a tick too
much (tens of microseconds a frame), so the loop runs these joints behind
:class:`~firmware_iface.joint_thread.ThreadedJoints`, the bus in a thread of its own.

**Torque.** A torque set point is a position-mode command with ``kp_scale = kd_scale = 0``,
position NaN and the torque as ``feedforward_torque``, not a current-mode command: position mode
is the mode moteus's command timeout watches (current mode has none), its torque is in N m at
the output with moteus's own torque model and ``maximum_torque`` clamp, and the same frame with
``kp_scale = kd_scale = 1`` is the admittance loop's position command.

**Timeout.** Every drive command carries ``watchdog_timeout`` (register 0x027): with no command
for that long a controller enters mode TIMEOUT, motor off (``servo.timeout_mode = 0``), and stays
there until a stop (:meth:`MoteusJoints.enable`). Set ``servo.default_timeout_s`` to the same
value on each controller so a frame that omits it is watched too.

**Units.** moteus speaks revolutions of its output (``servo.rotor_to_output_ratio`` takes the
reduction); joints here are radians: ``rad = 2 pi rev``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import can

from ebsm.params import at_most, param, positive
from firmware_iface.can_link import send_failure_is_fatal
from firmware_iface.joints import JointControllers, JointFault, JointState

try:
    import moteus
    from moteus.protocol import Mode, Register, parse_reply
except ImportError as exc:  # pragma: no cover - the extra is not installed
    raise ImportError("moteus joints need the moteus library: pip install -e '.[moteus]'") from exc

log = logging.getLogger(__name__)

TWO_PI = 2.0 * math.pi
REPLY_REQUIRED = 0x8000
NOP = b"\x50"
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
_FAULT_MODE, _TIMEOUT_MODE, _STOPPED_MODE = int(Mode.FAULT), int(Mode.TIMEOUT), int(Mode.STOPPED)
_MODE, _POS, _VEL, _TORQUE, _FAULT = (int(Register.MODE), int(Register.POSITION),
                                      int(Register.VELOCITY), int(Register.TORQUE),
                                      int(Register.FAULT))


@dataclasses.dataclass(frozen=True)
class MoteusParams:
    """The moteus joints of a device (``[device.moteus]``)."""

    ids: list = param([1, 2, 3], "CAN id (id.id) of each joint's controller, in joint order",
                      kind="table")
    source_id: int = param(0, "our CAN source id (0..126); replies are addressed to it")
    can_prefix: int = param(0, "moteus can_prefix (13 bits) the controllers are set to")
    max_torque_nm: float = param(1.0, "N m at the joint: maximum_torque sent with every command",
                                 positive)
    watchdog_timeout_s: float = param(
        0.02, "s without a command before a controller stops itself (mode TIMEOUT)", positive,
        at_most(10.0))
    stale_s: float = param(0.005, "s without a reply before a joint counts as silent", positive)
    reconnect_s: float = param(0.2, "s between attempts to reopen a lost bus", positive)

    def __post_init__(self) -> None:
        ids = self.ids
        if (not isinstance(ids, list) or not ids
                or not all(isinstance(i, int) and not isinstance(i, bool) and 1 <= i <= 126
                           for i in ids)):
            raise ValueError(f"[device.moteus] ids must be a list of CAN ids 1..126, got {ids!r}")
        if len(set(ids)) != len(ids):
            raise ValueError(f"[device.moteus] ids must differ from each other, got {ids!r}")
        if not 0 <= self.source_id <= 126 or self.source_id in ids:
            raise ValueError(f"[device.moteus] source_id must be 0..126 and no joint's id, got "
                             f"{self.source_id}")
        if not 0 <= self.can_prefix < 1 << 13:
            raise ValueError(f"[device.moteus] can_prefix must be 0..8191, got {self.can_prefix}")


@dataclasses.dataclass
class MoteusHealth:
    """Counters of the moteus bus (``haptic device monitor``)."""

    frames_sent: int = 0
    frames_dropped: int = 0
    replies: int = 0
    foreign_frames: int = 0
    bad_replies: int = 0
    reconnects: int = 0
    connected: bool = False


def arbitration_id(command: Any) -> int:
    """The 29-bit CAN id ``moteus.Transport`` gives a ``moteus.Command`` (its
    ``_command_to_frame``): destination, reply-required bit 15, source << 8, prefix << 16."""
    return (int(command.destination) | (REPLY_REQUIRED if command.reply_required else 0)
            | (int(command.source) << 8) | (int(command.can_prefix) << 16))


def padded(data: bytes) -> bytes:
    """``data`` padded with NOPs (0x50) to the next CAN-FD length, as moteus's ``PythonCan``
    transport pads (``TransportDevice._round_up_dlc``, ``padding_hex = '50'``)."""
    size = next(n for n in FD_LENGTHS if n >= len(data)) if len(data) <= 64 else len(data)
    return data + NOP * (size - len(data))


def frame(command: Any) -> can.Message:
    """The CAN-FD frame (bit-rate switched) of a ``moteus.Command``, as its transport sends it."""
    can_id = arbitration_id(command)
    return can.Message(arbitration_id=can_id, data=padded(bytes(command.data)),
                       is_extended_id=can_id > 0x7FF, is_fd=True, bitrate_switch=True)


def joint_state(values: dict, received_s: float, fault: JointFault) -> JointState:
    """A reply's registers (``parse_reply``: revolutions, rev/s, N m) as a :class:`JointState`."""
    return JointState(values.get(_POS, math.nan) * TWO_PI, values.get(_VEL, math.nan) * TWO_PI,
                      values.get(_TORQUE, math.nan), int(values.get(_MODE, -1)),
                      int(values.get(_FAULT, 0)), fault, received_s)


def reply_fault(mode: int) -> JointFault:
    """What a reply's mode says by itself: FAULT, TIMEOUT, or nothing."""
    if mode == _FAULT_MODE:
        return JointFault.CONTROLLER
    if mode == _TIMEOUT_MODE:
        return JointFault.TIMEOUT
    return JointFault(0)


class Snapshot(NamedTuple):
    """The joints' latest replies and what their faults depend on (``received_s`` clock)."""

    states: tuple[JointState | None, ...]
    last_rx: tuple[float | None, ...]
    driving_since: tuple[float | None, ...]
    enabled: bool
    connected: bool


def judged(snap: Snapshot, now: float, stale_s: float
           ) -> tuple[tuple[JointState | None, ...], JointFault]:
    """Each joint's state with its fault at ``now``, and their union: the reply's mode (FAULT,
    TIMEOUT), no reply for ``stale_s`` or no bus (SILENT), and a motor that is off while it
    should drive, not enabled or still STOPPED ``stale_s`` after the first drive (DISABLED)."""
    union = JointFault(0)
    out: list[JointState | None] = []
    for state, last, since in zip(snap.states, snap.last_rx, snap.driving_since, strict=True):
        fault = reply_fault(state.mode) if state is not None else JointFault(0)
        if last is None or now - last > stale_s or not snap.connected:
            fault |= JointFault.SILENT
        off = state is None or state.mode == _STOPPED_MODE
        if not snap.enabled or (off and (since is None or now - since > stale_s)):
            fault |= JointFault.DISABLED
        out.append(state._replace(fault=fault) if state is not None and fault != state.fault
                   else state)
        union |= fault
    return tuple(out), union


class MoteusJoints(JointControllers):
    """N moteus controllers on one CAN-FD bus, ``bus_factory`` making a fresh python-can bus
    (``fd=True``); ``clock`` (s, monotonic) stamps what ``poll`` is not told."""

    def __init__(self, bus_factory: Callable[[], can.BusABC], params: MoteusParams | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.params = params or MoteusParams()
        p = self.params
        self.joints = len(p.ids)
        self.health = MoteusHealth()
        self._factory = bus_factory
        self._clock = clock
        self._controllers = [moteus.Controller(i, source_can_id=p.source_id,
                                               can_prefix=p.can_prefix) for i in p.ids]
        self._joint_of = {cid: j for j, cid in enumerate(p.ids)}
        self._stop_frames = [frame(c.make_stop(query=True)) for c in self._controllers]
        self._query_frames = [frame(c.make_query()) for c in self._controllers]
        self._states: list[JointState | None] = [None] * self.joints
        self._last_rx: list[float | None] = [None] * self.joints
        self._driving_since: list[float | None] = [None] * self.joints
        self._enabled = False
        self._opened_s = 0.0
        self._fault = JointFault.SILENT
        self._bus: can.BusABC | None = None
        self._pending: can.BusABC | None = None
        self._closed = threading.Event()
        self._reconnecting: threading.Thread | None = None

    # -- life cycle ----------------------------------------------------------------------

    def open(self) -> None:
        """Open the bus (raises when it cannot) and ask every controller for its state."""
        self._closed.clear()
        self._bus = self._factory()
        self.health.connected = True
        self._opened_s = self._clock()
        self._send_all(self._query_frames)

    def close(self) -> None:
        """Stop every joint, stop reconnecting and close the bus."""
        with contextlib.suppress(Exception):
            self.stop()
        self._closed.set()
        if self._reconnecting is not None:
            self._reconnecting.join(timeout=2.0)
        for bus in (self._bus, self._pending):
            if bus is not None:
                with contextlib.suppress(Exception):
                    bus.shutdown()
        self._bus = self._pending = None
        self.health.connected = False

    def __enter__(self) -> MoteusJoints:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def fileno(self) -> int:
        """The bus's descriptor for ``select`` (-1 without a bus or one that has none)."""
        try:
            return self._bus.fileno() if self._bus is not None else -1
        except (AttributeError, NotImplementedError):
            return -1

    # -- commands ------------------------------------------------------------------------

    def enable(self) -> None:
        """A stop to every controller (it leaves FAULT and TIMEOUT); drive commands follow."""
        self._send_all(self._stop_frames)
        self._enabled = True
        self._driving_since = [None] * self.joints

    def stop(self) -> None:
        """Motors off (a stop to every controller) until :meth:`enable`."""
        self._enabled = False
        self._send_all(self._stop_frames)

    def command_torques(self, torques_nm: Sequence[float]) -> int:
        """Each joint's torque (N m) as a position-mode command with kp = kd = 0, with its
        reply requested; nothing is sent before :meth:`enable`. The number of frames sent."""
        p = self.params
        frames = [frame(c.make_position(
            position=math.nan, velocity=0.0, feedforward_torque=float(t), kp_scale=0.0,
            kd_scale=0.0, maximum_torque=p.max_torque_nm, watchdog_timeout=p.watchdog_timeout_s,
            query=True)) for c, t in zip(self._controllers, torques_nm, strict=True)]
        return self._drive(frames)

    def command_positions(self, positions_rad: Sequence[float]) -> int:
        """Each joint's angle (rad) for the controller's own position loop (its configured
        ``servo.pid_position`` gains, kp_scale = kd_scale = 1), zero velocity and feed-forward."""
        p = self.params
        frames = [frame(c.make_position(
            position=float(q) / TWO_PI, velocity=0.0, feedforward_torque=0.0, kp_scale=1.0,
            kd_scale=1.0, maximum_torque=p.max_torque_nm, watchdog_timeout=p.watchdog_timeout_s,
            query=True)) for c, q in zip(self._controllers, positions_rad, strict=True)]
        return self._drive(frames)

    def query(self) -> int:
        """Ask every controller for its state without commanding it; the frames sent."""
        return self._send_all(self._query_frames)

    def _drive(self, frames: list[can.Message]) -> int:
        if not self._enabled:
            return 0
        now = self._clock()
        self._driving_since = [now if s is None else s for s in self._driving_since]
        return self._send_all(frames)

    def _send_all(self, frames: list[can.Message]) -> int:
        sent = 0
        for msg in frames:
            sent += self._send(msg)
        return sent

    def _send(self, msg: can.Message) -> bool:
        bus = self._bus
        if bus is None:
            self.health.frames_dropped += 1
            return False
        try:
            bus.send(msg, timeout=0.0)
        except Exception as exc:
            self.health.frames_dropped += 1
            if send_failure_is_fatal(exc):
                self._lose_bus()
            else:
                log.debug("moteus frame 0x%X dropped: %s", msg.arbitration_id, exc)
            return False
        self.health.frames_sent += 1
        return True

    # -- replies -------------------------------------------------------------------------

    def poll(self, now_s: float | None = None) -> tuple[JointState | None, ...]:
        """Drain the replies (at most 256 frames), then judge each joint at ``now_s``."""
        now = self._clock() if now_s is None else now_s
        self._attach_pending()
        bus = self._bus
        if bus is not None:
            try:
                for _ in range(256):
                    msg = bus.recv(timeout=0.0)
                    if msg is None:
                        break
                    self._handle(msg, now)
            except can.CanError as exc:
                log.warning("moteus bus lost: %s", exc)
                self._lose_bus()
        self._judge(now)
        return tuple(self._states)

    def _handle(self, msg: can.Message, now: float) -> None:
        can_id = msg.arbitration_id
        p = self.params
        joint = self._joint_of.get((can_id >> 8) & 0x7F)
        if (joint is None or can_id & 0x7F != p.source_id or (can_id >> 16) & 0x1FFF != p.can_prefix
                or msg.is_error_frame or msg.is_remote_frame):
            self.health.foreign_frames += 1
            return
        try:
            values = parse_reply(bytes(msg.data))
        except Exception:
            self.health.bad_replies += 1
            return
        if _MODE not in values:
            self.health.bad_replies += 1
            return
        self.health.replies += 1
        self._last_rx[joint] = now
        self._states[joint] = joint_state(values, now, reply_fault(int(values[_MODE])))

    def _judge(self, now: float) -> None:
        """Each joint's fault at ``now`` (see :func:`judged`)."""
        states, self._fault = judged(self.snapshot(), now, self.params.stale_s)
        self._states = list(states)

    def snapshot(self) -> Snapshot:
        """What the joints' faults are judged from, as one immutable value."""
        return Snapshot(tuple(self._states), tuple(self._last_rx), tuple(self._driving_since),
                        self._enabled, self._bus is not None)

    @property
    def fault(self) -> JointFault:
        """The union of the joints' faults at the last :meth:`poll`."""
        return self._fault

    # -- a lost bus ----------------------------------------------------------------------

    def _lose_bus(self) -> None:
        bus, self._bus = self._bus, None
        self.health.connected = False
        if bus is not None:
            with contextlib.suppress(Exception):
                bus.shutdown()
        if self._closed.is_set() or (self._reconnecting and self._reconnecting.is_alive()):
            return
        self._reconnecting = threading.Thread(target=self._reconnect, name="moteus-reconnect",
                                              daemon=True)
        self._reconnecting.start()

    def _reconnect(self) -> None:
        while not self._closed.wait(self.params.reconnect_s):
            try:
                bus = self._factory()
            except Exception:
                continue
            if self._closed.is_set():
                bus.shutdown()
            else:
                self._pending = bus
            return

    def _attach_pending(self) -> None:
        if self._bus is None and self._pending is not None:
            self._bus, self._pending = self._pending, None
            self.health.reconnects += 1
            self.health.connected = True
            self._send_all(self._query_frames)


def bus_factory(interface: str, channel: str, options: dict | None = None
                ) -> Callable[[], can.BusABC]:
    """A factory of python-can CAN-FD buses (``fd=True``); ``options`` go to ``can.Bus`` (a
    socketcan interface takes its bit rates from ``ip link``; others take ``bitrate``,
    ``data_bitrate`` or a ``timing``)."""
    kwargs = dict(options or {})
    kwargs.setdefault("fd", True)
    return lambda: can.Bus(interface=interface, channel=channel, **kwargs)
