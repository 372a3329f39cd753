"""moteus controllers on CAN-FD as a :class:`~firmware_iface.joints.JointBus` (SPEC §11): one
controller per joint, every frame the official ``moteus`` library's (extra ``moteus``: ``pip
install -e '.[moteus]'``).

**The wire is the library's.** Each request is what ``moteus.Controller(id).make_position``,
``make_stop`` and ``make_query`` build, with the CAN id ``moteus.Transport`` gives it
(:func:`arbitration_id`) and the NOP padding of its ``PythonCan`` transport (:func:`padded`);
each reply is read by ``moteus.protocol.parse_reply``. The tests check both against the library
frame by frame, and the moteus double's tests use the library as the client.

**Why frames from templates, on the device's link (the transport decision, measured in issue 28
part C with ``bench/moteus_transport.py``, load 2.9-4.4 on the 2-core machine):**

- the library's own asyncio transport (``moteus.PythonCan`` and ``Transport.cycle``) awaits
  every reply before it returns: back to back it made 1661 cycles of three controllers a second
  (p99 1.9 ms), and paced at 1 kHz 488 of 3000 cycles overran (1368 at load 2.9): it cannot keep
  a 1 kHz tick;
- the library's frames built and parsed in the tick (``make_position`` and ``parse_reply``, 7-50
  us a frame) cost the tick 215-271 us p50: more than its whole budget;
- the same frames built, sent and parsed by a bus thread of their own cost the tick 15-17 us
  p50, but the thread shares the interpreter's lock with the tick (p99 173-217 us, 279 at load
  8).

So the joint device keeps one interface for every protocol (the bus makes frames, the device's
link carries them, no thread): :class:`MoteusBus` asks the library for each command's frame
once, at construction, finds where the set point's float32 sits in it (by building it twice), and
per tick packs the set point into a copy of that template: the bytes are the library's (the tests
compare them for drawn values). Replies in the layout the queries ask for (mode, position,
velocity, torque, voltage, temperature, fault, which the firmware answers in that order) are
unpacked with one ``struct`` call, checked against ``parse_reply`` in the tests; any other
layout goes through ``parse_reply`` itself. ``haptic bench --only device`` times it.

**Torque.** A torque set point is a position-mode command with ``kp_scale = kd_scale = 0``,
position NaN and the torque as ``feedforward_torque``, not current mode: position mode is the mode
moteus's command timeout watches (current mode has none), its torque is in N m at the output
(``servo.rotor_to_output_ratio``) with moteus's torque model and the ``maximum_torque`` clamp, and
the same frame with ``kp_scale = kd_scale = 1`` and a position is the admittance's position
command (the controller's own ``servo.pid_position`` gains).

**Timeout.** Every drive command carries ``watchdog_timeout`` (register 0x027, ``[device]
watchdog_ms``): with no command for that long a controller enters mode TIMEOUT, motor off
(``servo.timeout_mode = 0``), until a stop. Set ``servo.default_timeout_s`` the same on each
controller so a frame that omits it is watched too.

**Supervision.** A joint is *armed* while its reply says POSITION; FAULT (its fault code kept) or
TIMEOUT is a fault of that joint, as is no reply for ``stale_s``. Forces off (IDLE) sends one
stop to each joint that is not already faulted, then queries every tick (moteus answers only
when asked); a faulted joint gets a stop, which clears FAULT and TIMEOUT, every ``rearm_s`` in
any mode. The loop's next command then drives it again (the safe engage).

**Units.** moteus speaks revolutions of its output; the joint layer radians: ``rad = 2 pi rev``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence
from typing import Any

from firmware_iface.joints import Frame, JointBus, JointFaults, JointMode, JointReadings

try:
    import moteus
    from moteus.protocol import Mode, parse_reply
except ImportError as exc:  # pragma: no cover - the extra is not installed
    raise ImportError("moteus joints need the moteus library: pip install -e '.[moteus]'") from exc

TWO_PI = 2.0 * math.pi
REPLY_REQUIRED = 0x8000
NOP = b"\x50"
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
POSITION, FAULT, TIMEOUT, STOPPED = int(Mode.POSITION), int(Mode.FAULT), int(Mode.TIMEOUT), 0
_MODE_REG, _POS_REG, _VEL_REG, _TORQUE_REG, _FAULT_REG = 0x000, 0x001, 0x002, 0x003, 0x00F
_FLOAT = struct.Struct("<f")
_pack = _FLOAT.pack
_REPLY = struct.Struct("<2xb2x3f2x3b")
"""The reply to the default query: ``21 00 mode``, ``2f 01`` position velocity torque (float32),
``23 0d`` voltage temperature fault (int8)."""
_REPLY_HEADERS = ((0, b"\x21\x00"), (3, b"\x2f\x01"), (17, b"\x23\x0d"))


def arbitration_id(command: Any) -> int:
    """The 29-bit CAN id ``moteus.Transport`` gives a ``moteus.Command`` (its
    ``_command_to_frame``): destination, reply-required bit 15, source << 8, prefix << 16."""
    return (int(command.destination) | (REPLY_REQUIRED if command.reply_required else 0)
            | (int(command.source) << 8) | (int(command.can_prefix) << 16))


def padded(data: bytes) -> bytes:
    """``data`` padded with NOPs (0x50) to the next CAN-FD length, as moteus's ``PythonCan``
    transport pads (``TransportDevice._round_up_dlc``, ``padding_hex = '50'``)."""
    size = next((n for n in FD_LENGTHS if n >= len(data)), len(data))
    return data + NOP * (size - len(data))


def library_frame(command: Any) -> Frame:
    """(CAN id, padded payload) of a ``moteus.Command``, as its transport puts it on the bus."""
    return arbitration_id(command), padded(bytes(command.data))


def parsed_reply(data: bytes) -> tuple[int, float, float, float, int]:
    """(mode, position rev, velocity rev/s, torque N m, fault code) of a reply payload: the
    default query's layout by one ``struct`` call, any other by ``moteus.protocol.parse_reply``
    (missing registers NaN, mode -1); ValueError when it is not a reply."""
    if len(data) >= _REPLY.size and all(data[i:i + 2] == h for i, h in _REPLY_HEADERS):
        mode, pos, vel, torque, _, _, fault = _REPLY.unpack_from(data)
        return mode, pos, vel, torque, fault
    return library_reply(data)


def library_reply(data: bytes) -> tuple[int, float, float, float, int]:
    """:func:`parsed_reply` by ``moteus.protocol.parse_reply`` alone, whatever the layout."""
    try:
        values = parse_reply(bytes(data))
    except Exception as exc:
        raise ValueError(f"not a moteus reply: {exc}") from None
    if _MODE_REG not in values:
        raise ValueError("a moteus reply without its mode")
    nan = math.nan
    return (int(values[_MODE_REG]), float(values.get(_POS_REG, nan)),
            float(values.get(_VEL_REG, nan)), float(values.get(_TORQUE_REG, nan)),
            int(values.get(_FAULT_REG, 0)))


class Template:
    """One command's frame as the library builds it, with the float32 slots of its set points
    found by building it with other values (``build(**values)`` makes a ``moteus.Command``);
    :meth:`frame` packs new set points into a copy. When a slot is not a float32 (a library that
    scales it into an integer), every frame is built by the library instead."""

    def __init__(self, build: Callable[..., Any], base: dict[str, float],
                 slots: Sequence[str]) -> None:
        self._build, self._base, self.slots = build, dict(base), tuple(slots)
        command = build(**base)
        self.can_id = arbitration_id(command)
        self.payload = padded(bytes(command.data))
        offsets = [self._offset(s) for s in slots]
        self._parts: list[bytes] | None = None
        if all(o >= 0 for o in offsets) and len(set(offsets)) == len(offsets):
            order = sorted(range(len(slots)), key=offsets.__getitem__)
            if order == list(range(len(slots))):
                edges = [0, *[e for o in offsets for e in (o, o + 4)], len(self.payload)]
                self._parts = [self.payload[a:b] for a, b in zip(edges[::2], edges[1::2],
                                                                  strict=True)]
        if self._parts is not None and not self._agrees((0.37, -1.25)[:len(slots)]):
            self._parts = None

    def _offset(self, slot: str) -> int:
        """The byte offset of ``slot``'s float32 in the payload (-1 when it is not one)."""
        base = self._base[slot]
        probe = 2.0 if base == 1.0 else 1.0
        other = padded(bytes(self._build(**{**self._base, slot: probe}).data))
        if len(other) != len(self.payload):
            return -1
        diff = [i for i, (a, b) in enumerate(zip(self.payload, other, strict=True)) if a != b]
        if not diff:
            return -1
        for o in range(max(0, diff[-1] - 3), diff[0] + 1):
            if other[o:o + 4] == _FLOAT.pack(probe) and self.payload[o:o + 4] == _FLOAT.pack(base):
                return o
        return -1

    def _agrees(self, values: Sequence[float]) -> bool:
        return self.frame(*values) == library_frame(
            self._build(**{**self._base, **dict(zip(self.slots, values, strict=True))}))[1]

    def frame(self, *values: float) -> bytes:
        """The payload with ``values`` in the slots (each as float32, as the library packs)."""
        parts = self._parts
        if parts is None:
            return library_frame(self._build(
                **{**self._base, **dict(zip(self.slots, values, strict=True))}))[1]
        if len(parts) == 2:
            return parts[0] + _pack(values[0]) + parts[1]
        out = [parts[0]]
        for v, part in zip(values, parts[1:], strict=True):
            out += (_pack(v), part)
        return b"".join(out)

    def unpack(self) -> None:
        """Build every frame with the library from now on (no template)."""
        self._parts = None

    @property
    def from_template(self) -> bool:
        """True when frames are packed from the template (not built by the library)."""
        return self._parts is not None


class MoteusBus(JointBus):
    """moteus controllers ``ids`` (one per joint, CAN ids 1-126) on one CAN-FD link."""

    def __init__(self, ids: Sequence[int], source_id: int = 0, can_prefix: int = 0,
                 max_torque_nm: float = 1.0, watchdog_s: float = 0.05, stale_s: float = 0.005,
                 rearm_s: float = 0.5, templates: bool = True) -> None:
        ids = [int(i) for i in ids]
        if len(set(ids)) != len(ids) or not all(1 <= i <= 126 for i in ids):
            raise ValueError(f"moteus ids must be distinct CAN ids 1-126, got {ids}")
        if source_id in ids:
            raise ValueError(f"moteus source id {source_id} must be no joint's id {ids}")
        self.ids, self.count = ids, len(ids)
        self.source_id, self.can_prefix = source_id, can_prefix
        self.stale_s, self.rearm_s = stale_s, rearm_s
        self.controllers = [moteus.Controller(i, source_can_id=source_id, can_prefix=can_prefix)
                            for i in ids]
        common = {"velocity": 0.0, "maximum_torque": max_torque_nm,
                  "watchdog_timeout": watchdog_s, "query": True}
        self.torque_templates = [Template(c.make_position, {
            **common, "position": math.nan, "feedforward_torque": 0.0, "kp_scale": 0.0,
            "kd_scale": 0.0}, ("feedforward_torque",)) for c in self.controllers]
        self.position_templates = [Template(c.make_position, {
            **common, "position": 0.0, "feedforward_torque": 0.0, "kp_scale": 1.0,
            "kd_scale": 1.0}, ("position", "feedforward_torque")) for c in self.controllers]
        self.templates = templates
        """False: every frame built and every reply parsed by the library in the tick (the
        cost the templates avoid; ``haptic bench --only device`` times both)."""
        if not templates:
            for t in (*self.torque_templates, *self.position_templates):
                t.unpack()
        self._stops = [library_frame(c.make_stop(query=True)) for c in self.controllers]
        self._queries = [library_frame(c.make_query()) for c in self.controllers]
        self._joint_of = {(can_prefix << 16) | (i << 8) | source_id: j for j, i in enumerate(ids)}
        self.readings = JointReadings(self.count)
        self.faults = JointFaults()
        self.counts = {"replies": 0, "faults": 0, "timeouts": 0, "silences": 0, "stops": 0}
        self._init_joints()

    def _init_joints(self) -> None:
        n = self.count
        self.modes = [-1] * n
        """Each controller's mode in its last reply (-1: none yet)."""
        self.fault_codes = [0] * n
        """Each controller's fault code (moteus's, e.g. 33 motor driver fault) when in FAULT."""
        self._silent = 0
        self._clear_s = [-math.inf] * n
        self._active = False
        self._since_s: float | None = None
        """When this connection was first serviced (a controller not yet heard is silent only
        ``stale_s`` after it: the first queries go out then)."""

    def reset(self) -> None:
        """Forget the controllers (a new connection)."""
        super().reset()
        self._init_joints()

    # -- frames in ------------------------------------------------------------------------

    def receive(self, can_id: int, data: bytes, now_s: float) -> bool | None:
        j = self._joint_of.get(can_id)
        if j is None:
            return None
        mode, pos, vel, torque, fault = (parsed_reply(data) if self.templates
                                         else library_reply(data))
        r = self.readings
        r.position_rad[j] = pos * TWO_PI
        r.velocity_radps[j] = vel * TWO_PI
        r.torque_nm[j] = torque
        r.heard_s[j] = now_s
        self.counts["replies"] += 1
        before = self.modes[j]
        if mode != before:
            if mode == FAULT:
                self.counts["faults"] += 1
            elif mode == TIMEOUT:
                self.counts["timeouts"] += 1
        self.modes[j] = mode
        self.fault_codes[j] = fault if mode == FAULT else 0
        self._refresh_faults()
        return not math.isnan(pos)

    def _refresh_faults(self) -> None:
        f = self.faults
        faulted = timeout = armed = 0
        for j, mode in enumerate(self.modes):
            bit = 1 << j
            if mode in (FAULT, TIMEOUT):
                faulted |= bit
            if mode == TIMEOUT:
                timeout |= bit
            if mode == POSITION and not self._silent & bit:
                armed |= bit
        f.faulted, f.watchdog, f.armed = faulted | self._silent, timeout, armed
        f.reason = self._reason()

    def _reason(self) -> str:
        for j, cid in enumerate(self.ids):
            if self._silent >> j & 1:
                heard = self.readings.heard_s[j] > -math.inf
                return f"moteus id {cid}: {'no reply' if heard else 'never answered'}"
            if self.modes[j] == FAULT:
                return f"moteus id {cid}: FAULT (fault code {self.fault_codes[j]})"
            if self.modes[j] == TIMEOUT:
                return f"moteus id {cid}: TIMEOUT (its command timeout stopped it)"
        return ""

    # -- frames out -----------------------------------------------------------------------

    def torque_frames(self, torque_nm: Sequence[float]) -> list[Frame]:
        return [(t.can_id, t.frame(tau))
                for t, tau in zip(self.torque_templates, torque_nm, strict=True)]

    def position_frames(self, position_rad: Sequence[float],
                        torque_ff_nm: Sequence[float]) -> list[Frame]:
        return [(t.can_id, t.frame(q / TWO_PI, tau))
                for t, q, tau in zip(self.position_templates, position_rad, torque_ff_nm,
                                     strict=True)]

    def idle_frames(self) -> list[Frame]:
        """Queries: with the forces off a controller answers only when asked."""
        return list(self._queries)

    def service(self, now_s: float, mode: JointMode) -> list[Frame]:
        self._check_silence(now_s)
        frames: list[Frame] = []
        faulted = self.faults.faulted & ~self._silent
        for j in range(self.count):
            if faulted >> j & 1 and now_s - self._clear_s[j] >= self.rearm_s:
                self._clear_s[j] = now_s
                self.counts["stops"] += 1
                frames.append(self._stops[j])
        if mode is JointMode.IDLE:
            if self._active:
                self._active = False
                frames += [self._stops[j] for j in range(self.count) if not faulted >> j & 1]
        else:
            self._active = True
        return frames

    def _check_silence(self, now_s: float) -> None:
        if self._since_s is None:
            self._since_s = now_s
        heard = self.readings.heard_s
        silent = 0
        for j in range(self.count):
            if now_s - max(heard[j], self._since_s) > self.stale_s:
                silent |= 1 << j
        if silent != self._silent:
            self.counts["silences"] += bin(silent & ~self._silent).count("1")
            self._silent = silent
            self._refresh_faults()

    def setup_frames(self) -> list[Frame]:
        """A query to each controller (its state before the first command)."""
        return list(self._queries)

    def disarm_frames(self) -> list[Frame]:
        return list(self._stops)

    def report(self) -> dict:
        r = self.readings
        joints = []
        for j, cid in enumerate(self.ids):
            joints.append({
                "id": cid, "mode": mode_name(self.modes[j]), "fault_code": self.fault_codes[j],
                "armed": bool(self.faults.armed >> j & 1),
                "position_rev": float(r.position_rad[j] / TWO_PI),
                "velocity_rev_s": float(r.velocity_radps[j] / TWO_PI),
                "torque_nm": None if math.isnan(r.torque_nm[j]) else float(r.torque_nm[j]),
            })
        return {"protocol": "moteus", "joints": joints, "reason": self.faults.reason,
                "from_templates": all(t.from_template for t in self.torque_templates),
                **self.counts}

    def frame_lengths(self) -> dict[str, int]:
        """Payload bytes of each kind of frame on the bus (for the bus budget)."""
        reply = len(padded(b"\x21\x00\x00\x2f\x01" + bytes(12) + b"\x23\x0d" + bytes(3)))
        return {"torque": len(self.torque_templates[0].payload),
                "position": len(self.position_templates[0].payload),
                "query": len(self._queries[0][1]), "reply": reply}


def mode_name(mode: int) -> str:
    """The name of a moteus mode (its number when unknown, "-" before any reply)."""
    if mode < 0:
        return "-"
    try:
        return Mode(mode).name
    except ValueError:
        return str(mode)
