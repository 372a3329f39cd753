"""Recording device traffic to BLF or ASC files and playing a recording back as a device.

:class:`Recorder` writes every frame the :class:`~firmware_iface.device.Device` accepted from
the joystick (``is_rx``) and every command it sent (``is_tx``) through python-can's writers
(``can.Logger`` picks BLF or ASC by the file's suffix), so the files open in Vector CANalyzer,
python-can's tools and cantools. The loop thread only appends to a queue; a background thread
formats and writes (in small chunks, sleeping between them, so it never holds the GIL for long).
:class:`ReplayLink` plays a recording back through the :class:`FrameLink` interface: the
device's frames, paced in real time relative to the first one.

Debugging a pilot's session:

1. Record it: ``[device] record = "session.blf"`` in the pilot's config (or pass
   ``Recorder("session.blf").record`` as ``Device(on_frame=...)``). The recorder is closed with
   the device; a file whose process was killed loses what was still queued.
2. Look at it: ``python -m can.logconvert session.blf session.asc`` gives a text log;
   ``can.LogReader("session.blf")`` iterates ``can.Message`` objects, and
   ``cantools.database.load_file(firmware_iface.dbc.dbc_path()).decode_message(id - node_id,
   data)`` names the signals (``DEVICE_STATE_POS`` position in m, force in N, counters); or
   decode with :func:`firmware_iface.can_protocol.decode` directly.
3. Fly it again: ``[device] transport = "replay"`` and ``replay = "session.blf"``, then
   ``haptic device monitor`` shows the session's state, rate, counters and faults as it
   happened, and ``haptic console`` renders the boundary against the recorded hand: the
   master's commands are accepted and discarded. In a test or a notebook,
   ``Device(lambda: ReplayLink("session.blf", clock=my_clock), spec)`` steps through it on an
   injected clock. When the file ends the link goes quiet and the master watchdog trips, as it
   would when a real device stops.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import pathlib
import threading
import time
from collections.abc import Callable, Iterator

import can

from firmware_iface.device import FrameLink, LinkLost

log = logging.getLogger(__name__)

SUFFIXES = (".blf", ".asc")
MAX_FRAMES_PER_READ = 256
_CHUNK = 4
_YIELD_S = 5e-5


def check_suffix(path: str | pathlib.Path) -> str:
    """``path`` as a string when it names a .blf or .asc file; ValueError otherwise."""
    suffix = pathlib.Path(path).suffix.lower()
    if suffix not in SUFFIXES:
        raise ValueError(f"{path}: recordings must be .blf or .asc files, got {suffix!r}")
    return str(path)


class Recorder:
    """Writes device traffic to ``path`` (.blf or .asc); ``record`` matches ``Device(on_frame=)``.

    ``clock`` gives the timestamps (s, default wall-clock ``time.time``). With ``background``
    the loop thread only queues frames (about 1 us) and a writer thread drains the queue every
    ``flush_interval_s``; beyond ``max_pending`` queued frames new ones are dropped and counted.
    """

    def __init__(
        self,
        path: str | pathlib.Path,
        clock: Callable[[], float] = time.time,
        background: bool = True,
        flush_interval_s: float = 0.05,
        max_pending: int = 200_000,
    ) -> None:
        self.path = check_suffix(path)
        self.recorded = 0
        self.dropped = 0
        self.error: str | None = None
        self.max_pending = max_pending
        self._clock = clock
        self._flush_interval_s = flush_interval_s
        self._pending: collections.deque[tuple[float, int, bytes, bool]] = collections.deque()
        self._writer: can.io.generic.MessageWriter | None = can.Logger(self.path)
        self._closed = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if background:
            self._thread = threading.Thread(target=self._run, name="device-recorder",
                                            daemon=True)
            self._thread.start()

    @property
    def writing(self) -> bool:
        """True while the background writer thread runs (until :meth:`close` has joined it)."""
        return self._thread is not None

    def record(self, can_id: int, data: bytes, rx: bool) -> None:
        """Queue one frame: ``rx`` True for a frame from the device, False for one sent to it."""
        if self._closed:
            return
        if len(self._pending) >= self.max_pending:
            self.dropped += 1
            return
        self._pending.append((self._clock(), can_id, bytes(data), rx))
        if self._thread is None:
            self._drain(yielding=False)

    def close(self) -> None:
        """Write what is queued and close the file; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        self._drain(yielding=False)
        writer, self._writer = self._writer, None
        if writer is not None:
            try:
                writer.stop()
            except Exception as exc:
                self.error = self.error or f"{self.path}: {exc}"

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> None:
        while not self._stop.wait(self._flush_interval_s):
            self._drain(yielding=True)

    def _drain(self, yielding: bool) -> None:
        """Write the queued frames (sleeping briefly every few frames when ``yielding``)."""
        pending = self._pending
        n = 0
        while pending:
            t, can_id, data, rx = pending.popleft()
            writer = self._writer
            if writer is None or self.error is not None:
                self.dropped += 1
                continue
            try:
                writer.on_message_received(can.Message(
                    timestamp=t, arbitration_id=can_id, is_extended_id=False, is_rx=rx,
                    data=data))
            except Exception as exc:
                self.error = f"{self.path}: {exc}"
                log.error("recording stopped: %s", self.error)
                self.dropped += 1
                continue
            self.recorded += 1
            n += 1
            if yielding and n % _CHUNK == 0:
                time.sleep(_YIELD_S)


class ReplayLink(FrameLink):
    """Plays a recording back as the device: frames recorded as received (``is_rx``), released
    when ``clock()`` (s, monotonic) has advanced as far past the first ``read`` as the frame's
    timestamp is past the first frame's; writes are accepted and discarded.

    With ``loop`` the file starts over after its last frame (one mean interval between recorded
    timestamps later), otherwise the link goes quiet; ``error`` tells why a damaged file ended
    early. A bus capture (``python -m can.logger``) marks every frame received: the master's
    commands then come back too, and the :class:`Device` ignores them.
    """

    def __init__(
        self,
        path: str | pathlib.Path,
        clock: Callable[[], float] = time.monotonic,
        loop: bool = False,
        max_frames_per_read: int = MAX_FRAMES_PER_READ,
    ) -> None:
        self.path = str(path)
        self.loop = loop
        self.max_frames_per_read = max_frames_per_read
        self.bad_frames = 0
        self.frames_played = 0
        self.commands_discarded = 0
        self.passes = 0
        self.error: str | None = None
        self._clock = clock
        self._reader: can.io.generic.MessageReader | None = None
        self._messages: Iterator[can.Message] | None = None
        self._next: can.Message | None = None
        self._offset: float | None = None
        self._first_ts: float | None = None
        self._last_ts = 0.0
        self._count = self._steps = 0
        self._ended = False

    def open(self) -> None:
        """Open the file (raises when it is missing or not a log python-can can read)."""
        self.close()
        self.passes = self._count = self._steps = 0
        self._first_ts = None
        self._ended = False
        self._offset = None
        self._start_pass()

    def close(self) -> None:
        """Close the file; safe to call twice."""
        reader, self._reader, self._messages, self._next = self._reader, None, None, None
        if reader is not None:
            with contextlib.suppress(Exception):
                reader.stop()

    @property
    def finished(self) -> bool:
        """True once the file has been played to its end (never with ``loop``)."""
        return self._ended

    def read(self) -> list[tuple[int, bytes]]:
        """The recorded device frames that are due by now, as (CAN id, payload)."""
        if self._reader is None and not self._ended:
            raise LinkLost(f"replay of {self.path} is not open")
        now = self._clock()
        frames: list[tuple[int, bytes]] = []
        while len(frames) < self.max_frames_per_read:
            msg = self._peek()
            if msg is None:
                break
            if self._offset is None:
                self._offset = now - msg.timestamp
            if msg.timestamp + self._offset > now:
                break
            self._next = None
            frames.append((msg.arbitration_id, bytes(msg.data)))
        self.frames_played += len(frames)
        return frames

    def write(self, can_id: int, data: bytes) -> bool:
        """Accept and discard a command."""
        self.commands_discarded += 1
        return True

    def _start_pass(self) -> None:
        self._reader = can.LogReader(self.path)
        self._messages = iter(self._reader)
        self._next = None
        self.passes += 1

    def _peek(self) -> can.Message | None:
        """The next device frame of the file (starting over with ``loop``); None at the end."""
        if self._next is not None:
            return self._next
        while self._messages is not None:
            try:
                msg = next(self._messages)
            except StopIteration:
                msg = None
            except Exception as exc:
                self.error = f"{self.path}: {exc}"
                log.warning("replay ends early: %s", self.error)
                msg = None
            if msg is None:
                self._end_pass()
                continue
            if not msg.is_rx:
                continue
            if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                self.bad_frames += 1
                continue
            if self.passes == 1:
                if self._first_ts is None:
                    self._first_ts = msg.timestamp
                elif msg.timestamp != self._last_ts:
                    self._steps += 1
                self._last_ts = msg.timestamp
                self._count += 1
            self._next = msg
            return msg
        return None

    def _end_pass(self) -> None:
        """Close the file at its end; start it over when looping over a non-empty recording."""
        self.close()
        if not self.loop or self._count == 0 or self.error is not None:
            self._ended = True
            return
        assert self._first_ts is not None
        span = self._last_ts - self._first_ts
        gap = span / self._steps if self._steps else 1e-3
        if self._offset is not None:
            self._offset += span + gap
        self._start_pass()
