"""The device interface the haptic loop uses for every joystick (SPEC §7).

A :class:`Device` speaks the protocol of ``can_protocol`` over any :class:`FrameLink` (a
python-can bus, a serial port, a recorded session). It never blocks the caller: ``poll`` drains
what has arrived and returns the latest state, ``send`` writes one command or drops it. It runs
the master watchdog (no state for ``master_watchdog_s`` -> fault), counts good, bad, lost and
reordered frames, and when the link breaks it reconnects by itself from a background thread.
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable
from typing import NamedTuple

from firmware_iface.can_protocol import (
    PROTOCOL_VERSION,
    DecodeError,
    Fault,
    Heartbeat,
    Mode,
    StateForce,
    StatePosition,
    Status,
    counter_gap,
    decode,
    encode_command,
)
from firmware_iface.params import DeviceSpec

Frame = tuple[int, bytes]
SERIOUS_FAULTS = Fault.STUCK_SENSOR | Fault.OVER_TEMPERATURE
"""Heartbeat flags counted as faults; the watchdog trip is counted by the master's own
watchdog, and force, workspace and bad-frame flags are informational."""
_SERIOUS = int(SERIOUS_FAULTS)  # a plain int: enum flag arithmetic costs microseconds a tick


class RemoteRequest(bytes):
    """The payload of a remote (RTR) frame: empty bytes that say "send me this id" (ODrive's
    Get_ messages answer one). A link that cannot send remote frames drops it."""

    __slots__ = ()


REMOTE = RemoteRequest()
"""The one remote-request payload (compare with ``is``)."""


class LinkLost(Exception):  # noqa: N818 (public name, used by every transport)
    """The transport under a link failed (port closed, adapter unplugged)."""


class FrameLink(ABC):
    """Raw frame I/O of one transport: CAN ids and 8-byte payloads, never blocking."""

    bad_frames: int = 0

    @abstractmethod
    def open(self) -> None:
        """Open the transport (may block briefly; called from the reconnect thread too)."""

    @abstractmethod
    def close(self) -> None:
        """Close the transport; safe to call twice."""

    @abstractmethod
    def read(self) -> Iterable[tuple[int, bytes]]:
        """Every frame that has arrived, without waiting; :class:`LinkLost` if the link broke."""

    @abstractmethod
    def write(self, can_id: int, data: bytes) -> bool:
        """Send one frame without waiting; False when it had to be dropped."""

    def write_many(self, frames: list[tuple[int, bytes]]) -> int:
        """Send several frames without waiting, in order; how many went out (the first
        dropped one ends the batch: the rest would arrive out of order)."""
        for n, (can_id, data) in enumerate(frames):
            if not self.write(can_id, data):
                return n
        return len(frames)


class DeviceState(NamedTuple):
    """The joystick's latest state: handle position (m) and sensed force (N) in the device
    frame, buttons, status bits, sample counter, and when it arrived (``received_s``, the
    master's monotonic clock)."""

    position_m: tuple[float, float, float]
    force_n: tuple[float, float, float]
    buttons: int
    status: int
    counter: int
    received_s: float

    @property
    def engaged(self) -> bool:
        """True when the device follows commands (motors on, not idled by its watchdog)."""
        return bool(self.status & Status.ENGAGED)


@dataclasses.dataclass
class DeviceHealth:
    """Counters of a device's link (SPEC §6 ``haptic device monitor``)."""

    frames_ok: int = 0
    frames_bad: int = 0
    states: int = 0
    lost: int = 0
    reordered: int = 0
    reconnects: int = 0
    watchdog_trips: int = 0
    faults: int = 0
    fault_flags: int = 0
    commands_sent: int = 0
    commands_dropped: int = 0
    wrong_version: int = 0
    """Heartbeats of a protocol version other than ``PROTOCOL_VERSION`` (refused)."""
    connected: bool = False
    watchdog: bool = True
    version_ok: bool = True
    """False from a heartbeat of another protocol version until one of ours: its frames may
    mean something else, so the device is not ok (forces off, zero set point)."""

    def as_dict(self) -> dict:
        """The counters as a JSON-ready dict."""
        return dataclasses.asdict(self)


class Device:
    """A joystick on a frame link: non-blocking state, commands, watchdog and reconnection."""

    def __init__(
        self,
        link_factory: Callable[[], FrameLink],
        spec: DeviceSpec,
        node_id: int = 1,
        master_watchdog_s: float = 0.004,
        reconnect_s: float = 0.2,
        clock: Callable[[], float] = time.monotonic,
        on_frame: Callable[[int, bytes, bool], None] | None = None,
    ) -> None:
        self.spec = spec
        self.node_id = node_id
        self.master_watchdog_s = master_watchdog_s
        self.reconnect_s = reconnect_s
        self.health = DeviceHealth()
        self.state: DeviceState | None = None
        self.heartbeat: Heartbeat | None = None
        self._factory = link_factory
        self._clock = clock
        self._on_frame = on_frame
        self._link: FrameLink | None = None
        self._pending: FrameLink | None = None
        self._reconnecting: threading.Thread | None = None
        self._closed = threading.Event()
        self._pos: StatePosition | None = None
        self._force: StateForce | None = None
        self._last_rx_s: float | None = None
        self._last_pos_counter: int | None = None
        self._cmd_counter = 0
        self._link_bad_seen = 0
        self._fresh = False

    def open(self) -> None:
        """Open the link; if that fails, keep trying in the background (``poll`` reports it)."""
        self._closed.clear()
        try:
            link = self._factory()
            link.open()
        except Exception:
            self._start_reconnect()
            return
        self._attach(link)

    def close(self) -> None:
        """Stop reconnecting and close the link (send an IDLE command first when possible)."""
        if self._link is not None:
            with contextlib.suppress(LinkLost):
                self.send(Mode.IDLE, (0.0, 0.0, 0.0))
        self._closed.set()
        if self._reconnecting is not None:
            self._reconnecting.join(timeout=2.0)
        for link in (self._link, self._pending):
            if link is not None:
                link.close()
        self._link = self._pending = None
        self.health.connected = False

    def __enter__(self) -> Device:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def ok(self) -> bool:
        """True when connected, the state is fresh (the master watchdog is not tripped), the
        device reports no serious fault (stuck sensor, over temperature) and its last heartbeat
        spoke our protocol version."""
        h = self.health
        return h.connected and not h.watchdog and not h.fault_flags & _SERIOUS and h.version_ok

    def poll(self, now_s: float | None = None) -> DeviceState | None:
        """Drain the arrived frames and run the watchdog; the latest state (None before any)."""
        now = self._clock() if now_s is None else now_s
        if self._link is None and self._pending is not None:
            self._attach(self._pending)
            self._pending = None
            self.health.reconnects += 1
        link = self._link
        if link is not None:
            try:
                for can_id, data in link.read():
                    self._handle(can_id, data, now)
            except LinkLost:
                self._lose_link()
            if self._fresh:
                self._fresh = False
                self._update_state(now)
            bad = link.bad_frames
            if bad != self._link_bad_seen:
                self.health.frames_bad += bad - self._link_bad_seen
                self._link_bad_seen = bad
        self._watchdog(now)
        return self.state

    def send(self, mode: Mode, values: tuple[float, float, float]) -> bool:
        """Send one command (its frames from :meth:`_command_frames`); False when it could not
        go out whole."""
        link = self._link
        if link is None:
            self.health.commands_dropped += 1
            return False
        frames = self._command_frames(mode, values)
        try:
            sent = link.write(*frames[0]) if len(frames) == 1 else link.write_many(frames)
        except LinkLost:
            self._lose_link()
            sent = 0
        if sent == len(frames):
            self.health.commands_sent += 1
        else:
            self.health.commands_dropped += 1
        if self._on_frame is not None:
            for can_id, data in frames[: int(sent)]:
                self._on_frame(can_id, data, False)
        return sent == len(frames)

    def _command_frames(self, mode: Mode, values: tuple[float, float, float]) -> list[Frame]:
        """The frames of one command: our protocol's one MASTER_COMMAND (counter assigned
        here)."""
        frame = encode_command(mode, values, self._cmd_counter, self.node_id)
        self._cmd_counter = (self._cmd_counter + 1) & 0xFF
        return [frame]

    def _handle(self, can_id: int, data: bytes, now: float) -> None:
        """Count and keep one frame (the state frames first: they are every tick's)."""
        try:
            msg = decode(can_id, data, self.node_id)
        except DecodeError:
            self.health.frames_bad += 1
            return
        kind = type(msg)
        if kind is not StatePosition and kind is not StateForce and kind is not Heartbeat:
            return  # another node's frame, or a command (ours, echoed)
        health = self.health
        health.frames_ok += 1
        if self._on_frame is not None:
            self._on_frame(can_id, data, True)
        if kind is Heartbeat:
            self._heartbeat(msg)  # type: ignore[arg-type]
            return
        self._last_rx_s = now
        if kind is StatePosition:
            gap = counter_gap(self._last_pos_counter, msg.counter)  # type: ignore[union-attr]
            if gap > 0:
                health.lost += gap
            elif gap < 0:
                health.reordered += 1
                return
            self._last_pos_counter = msg.counter  # type: ignore[union-attr]
            self._pos = msg  # type: ignore[assignment]
            health.states += 1
        else:
            self._force = msg  # type: ignore[assignment]
        self._fresh = True

    def _heartbeat(self, msg: Heartbeat) -> None:
        """A heartbeat: the protocol version checked, the fault flags taken."""
        health = self.health
        if msg.protocol_version != PROTOCOL_VERSION:
            health.wrong_version += 1
            if health.version_ok:
                health.faults += 1
            health.version_ok = False
            return
        health.version_ok = True
        if msg.fault_flags & ~health.fault_flags & SERIOUS_FAULTS:
            health.faults += 1
        health.fault_flags = msg.fault_flags
        self.heartbeat = msg

    def _update_state(self, now: float) -> None:
        """The state made of the newest position and its force (same sample counter; else
        the last known force), once per poll."""
        pos = self._pos
        if pos is None:
            return
        force = self._force
        if force is not None and force.counter == pos.counter:
            force_n = force.force_n
        else:
            force_n = self.state.force_n if self.state is not None else (0.0, 0.0, 0.0)
        self.state = DeviceState(pos.position_m, force_n,
                                 force.buttons if force is not None else 0, pos.status,
                                 pos.counter, now)

    def _watchdog(self, now: float) -> None:
        stale = self._last_rx_s is None or now - self._last_rx_s > self.master_watchdog_s
        if stale and not self.health.watchdog:
            self.health.watchdog_trips += 1
            self.health.faults += 1
        self.health.watchdog = stale

    def _attach(self, link: FrameLink) -> None:
        self._link = link
        self._link_bad_seen = link.bad_frames
        self._last_pos_counter = None
        self.health.connected = True

    def _lose_link(self) -> None:
        link, self._link = self._link, None
        self.health.connected = False
        self.health.faults += 1
        if link is not None:
            with contextlib.suppress(Exception):
                link.close()
        self._start_reconnect()

    def _start_reconnect(self) -> None:
        if self._closed.is_set() or (self._reconnecting and self._reconnecting.is_alive()):
            return
        self._reconnecting = threading.Thread(target=self._reconnect, name="device-reconnect",
                                              daemon=True)
        self._reconnecting.start()

    def _reconnect(self) -> None:
        while not self._closed.wait(self.reconnect_s):
            try:
                link = self._factory()
                link.open()
            except Exception:
                continue
            if self._closed.is_set():
                link.close()
                return
            self._pending = link
            return
