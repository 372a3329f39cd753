"""Fault injection on the simulated joystick's wire (SPEC §4 ``--fault K=V`` and ``[faults]``).

:class:`FaultSchedule` says when the timed faults hold (stall, disconnect, stuck sensor);
:class:`WireFaults` drops, corrupts and delays the frames of one direction of a wire. What a
corrupted frame looks like depends on the wire: on the serial protocol one bit of the encoded
bytes flips (the CRC catches it, :func:`flip_bit`); on CAN, where the bus CRC would silently
drop a corrupted frame, it arrives truncated so the receiver sees and counts it
(:func:`truncate_frame`); on slcan the ASCII line is garbled into a line that still parses but
carries a short frame (:func:`garble_slcan_line`: an slcan line has no checksum, so a flipped
hex digit would pass unnoticed).
"""

from __future__ import annotations

import collections
import dataclasses
from collections.abc import Callable, Iterable, Sequence
from typing import Any, Generic, TypeVar

import numpy as np

from ebsm.params import ParamError, from_table
from sim_device.params import FaultParams

T = TypeVar("T")
Frame = tuple[int, bytes]


class FaultError(ValueError):
    """A bad ``--fault K=V`` argument or ``[faults]`` value, as one line."""


def build_params(cls: type[T], values: dict[str, Any], where: str, dims: int = 2) -> T:
    """An instance of parameter dataclass ``cls`` from a config table (``ebsm.params.from_table``:
    kinds, checks, unknown keys); :class:`FaultError` names ``where``, the key and the reason
    in one line."""
    try:
        return from_table(cls, values, dims)
    except ParamError as exc:
        raise FaultError(f"{where} {exc}") from None


def _parse_text(kind: str, key: str, text: str) -> Any:
    """A ``--fault`` value's text as the field's type (numbers stay text when they do not
    parse, for the check to name)."""
    try:
        if kind == "int":
            return int(text)
        if kind == "float":
            return float(text)
    except ValueError:
        what = "an integer" if kind == "int" else "a number"
        raise FaultError(f"--fault {key} must be {what}, got {text!r}") from None
    return text


def parse_fault_args(items: Sequence[str], base: FaultParams | None = None) -> FaultParams:
    """:class:`FaultParams` from ``--fault K=V`` strings, on top of ``base`` (e.g. the config's
    ``[faults]``); :class:`FaultError` with one line for an unknown key or a bad value."""
    kinds = {f.name: f.metadata["kind"] for f in dataclasses.fields(FaultParams)}
    values = dataclasses.asdict(base) if base is not None else {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise FaultError(f"--fault {item!r} must look like KEY=VALUE (e.g. drop=0.01)")
        if key not in kinds:
            raise FaultError(f"--fault {key} is not a known key (known: {', '.join(kinds)})")
        one = build_params(FaultParams, {key: _parse_text(kinds[key], key, text.strip())},
                           "--fault")
        values[key] = getattr(one, key)
    return FaultParams(**values)


_EPS_S = 1e-9


def _window(start_s: float, length_s: float, t_s: float) -> bool:
    """True when ``t_s`` is in [start, start + length), to the nanosecond (the firmware's
    clock)."""
    return start_s >= 0.0 and start_s - _EPS_S <= t_s < start_s + length_s - _EPS_S


@dataclasses.dataclass(frozen=True)
class FaultSchedule:
    """When the timed faults of a :class:`FaultParams` hold, on the firmware's clock (s)."""

    params: FaultParams

    def stalled(self, t_s: float) -> bool:
        """True while the firmware stops answering."""
        return _window(self.params.stall_at, self.params.stall_s, t_s)

    def disconnected(self, t_s: float) -> bool:
        """True while the port is closed."""
        return _window(self.params.disconnect_at, self.params.reconnect_after, t_s)

    def stuck(self, t_s: float) -> bool:
        """True once the sensor readings have frozen."""
        return 0.0 <= self.params.stuck_sensor_at <= t_s + _EPS_S

    def motor_error(self, t_s: float) -> bool:
        """True once the motor error is due (it latches in the axis until cleared)."""
        return 0.0 <= self.params.motor_error_at <= t_s + _EPS_S

    def encoder_failed(self, t_s: float) -> bool:
        """True while the encoder is failed."""
        return _window(self.params.encoder_error_at, self.params.encoder_error_s, t_s)

    def heartbeat_stopped(self, t_s: float) -> bool:
        """True while the heartbeats stay away."""
        return _window(self.params.heartbeat_stop_at, self.params.heartbeat_stop_s, t_s)

    def bus_off(self, t_s: float) -> bool:
        """True while the bus is off."""
        return _window(self.params.bus_off_at, self.params.bus_off_s, t_s)

    def sensor_stalled(self, t_s: float) -> bool:
        """True while the force sensor sends nothing."""
        return _window(self.params.sensor_stall_at, self.params.sensor_stall_s, t_s)

    def sensor_status(self, t_s: float) -> bool:
        """True while the force sensor reports an error in its status word."""
        return _window(self.params.sensor_status_at, self.params.sensor_status_s, t_s)

    def sensor_saturated(self, t_s: float) -> bool:
        """True while the load on the force sensor is beyond its range."""
        return _window(self.params.sensor_saturate_at, self.params.sensor_saturate_s, t_s)


def flip_bit(wire: bytes, rng: np.random.Generator) -> bytes:
    """A serial frame (COBS bytes and their 0x00 delimiter) with one bit flipped before the
    delimiter, never making a zero byte (which would split the frame in two)."""
    body = bytearray(wire[:-1] if wire.endswith(b"\x00") else wire)
    if not body:
        return bytes(wire)
    i = int(rng.integers(len(body)))
    bits = [b for b in range(8) if body[i] ^ (1 << b)]
    body[i] ^= 1 << bits[int(rng.integers(len(bits)))]
    return bytes(body) + wire[len(body):]


def truncate_frame(frame: Frame, rng: np.random.Generator) -> Frame:
    """A CAN frame cut to a random shorter length (0 to len - 1 bytes)."""
    can_id, data = frame
    return can_id, data[: int(rng.integers(len(data)))] if data else data


def garble_slcan_line(line: bytes, rng: np.random.Generator) -> bytes:
    """An slcan frame line (``tIIIL<hex>\\r``) whose length digit and payload are cut short:
    it still parses, as a short frame the receiver rejects."""
    if len(line) < 5 or line[:1] not in (b"t", b"T"):
        return line[:-1][: max(1, len(line) // 2)] + b"\r"
    head = 4 if line[:1] == b"t" else 9
    dlc = int(chr(line[head])) if chr(line[head]).isdigit() else 0
    n = int(rng.integers(dlc)) if dlc > 0 else 0
    return line[:head] + str(n).encode() + line[head + 1 : head + 1 + 2 * n] + b"\r"


class WireFaults(Generic[T]):
    """Drop, corrupt and delay for one direction of a wire, on units ``T`` of that wire (frames,
    encoded bytes or slcan lines). Seeded: the same params, ``stream`` and traffic give the same
    faults."""

    def __init__(
        self,
        params: FaultParams,
        corrupt_fn: Callable[[T, np.random.Generator], T],
        stream: int = 0,
        key: Callable[[T], int] | None = None,
    ) -> None:
        self.params = params
        self._corrupt = corrupt_fn
        self._rng = np.random.default_rng([params.seed, stream])
        self._delay_s = params.delay_ms * 1e-3
        self._queue: collections.deque[tuple[float, T]] = collections.deque()
        self._key = key
        self.active = params.drop > 0.0 or params.corrupt > 0.0 or params.delay_ms > 0.0
        self.passed = 0
        self.dropped = 0
        self.corrupted = 0
        self.dropped_by_key: collections.Counter[int] = collections.Counter()
        self.corrupted_by_key: collections.Counter[int] = collections.Counter()

    def apply(self, now_s: float, units: Iterable[T]) -> list[T]:
        """The units that come out of the wire at ``now_s``: ``units`` (entering now) minus the
        dropped ones, some corrupted, and any delayed ones now due."""
        if not self.active:
            out = list(units)
            self.passed += len(out)
            return out
        p = self.params
        out: list[T] = []
        for unit in units:
            if p.drop > 0.0 and self._rng.random() < p.drop:
                self.dropped += 1
                if self._key is not None:
                    self.dropped_by_key[self._key(unit)] += 1
                continue
            if p.corrupt > 0.0 and self._rng.random() < p.corrupt:
                self.corrupted += 1
                if self._key is not None:
                    self.corrupted_by_key[self._key(unit)] += 1
                unit = self._corrupt(unit, self._rng)
            if self._delay_s > 0.0:
                self._queue.append((now_s + self._delay_s, unit))
            else:
                out.append(unit)
        while self._queue and self._queue[0][0] <= now_s + 1e-9:
            out.append(self._queue.popleft()[1])
        self.passed += len(out)
        return out

    def clear(self) -> None:
        """Forget the frames in flight (the wire was cut)."""
        self._queue.clear()
