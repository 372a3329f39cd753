"""An in-process frame wire between a simulated joystick and its master: two bounded deques per
channel, frames handed over as they are (no copies, no serialisation, no threads).

python-can's ``virtual`` bus deep-copies every message on send (a third of a 1 kHz tick's cost
on a slow machine, SPEC §8); the simulated joystick in the master's own process (``[device]
transport = "sim"``, the loop's tests and benchmarks) needs none of that. A frame is an
``(id, payload)`` pair of an int and immutable bytes; appending to and popping from a deque
are atomic, so the firmware may run in another thread.
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Iterable

from firmware_iface.device import FrameLink, LinkLost

Frame = tuple[int, bytes]
DEPTH = 4096
"""Frames a direction holds; a full one drops its oldest, as a bus nobody reads loses them."""


class MemoryWire:
    """The two directions of one channel."""

    def __init__(self) -> None:
        self.to_master: collections.deque[Frame] = collections.deque(maxlen=DEPTH)
        self.to_device: collections.deque[Frame] = collections.deque(maxlen=DEPTH)


_WIRES: dict[str, MemoryWire] = {}
_LOCK = threading.Lock()


def wire(channel: str) -> MemoryWire:
    """The wire named ``channel`` (made on first use; both ends name the same channel)."""
    with _LOCK:
        w = _WIRES.get(channel)
        if w is None:
            w = _WIRES[channel] = MemoryWire()
        return w


def release(channel: str) -> None:
    """Forget the wire ``channel`` (its frames are dropped)."""
    with _LOCK:
        _WIRES.pop(channel, None)


def drain(queue: collections.deque[Frame]) -> list[Frame]:
    """Every frame in ``queue`` when called, oldest first, taken out (one consumer: frames a
    producer thread appends meanwhile stay for the next call). Counted first rather than
    popped until empty: the ``IndexError`` that ends the other way costs more than the frames
    of a tick."""
    out: list[Frame] = []
    n = len(queue)
    if n:
        pop, put = queue.popleft, out.append
        for _ in range(n):
            put(pop())
    return out


class MemoryLink(FrameLink):
    """The master's end of a memory wire."""

    def __init__(self, channel: str) -> None:
        self.channel = channel
        self.bad_frames = 0
        self._wire: MemoryWire | None = None

    def open(self) -> None:
        self._wire = wire(self.channel)

    def close(self) -> None:
        self._wire = None

    def read(self) -> list[Frame]:
        w = self._wire
        if w is None:
            raise LinkLost(f"memory wire {self.channel} is not open")
        return drain(w.to_master)

    def write(self, can_id: int, data: bytes) -> bool:
        w = self._wire
        if w is None:
            raise LinkLost(f"memory wire {self.channel} is not open")
        w.to_device.append((can_id, data))
        return True

    def write_all(self, frames: Iterable[Frame]) -> None:
        """Several frames at once (tests)."""
        for can_id, data in frames:
            self.write(can_id, data)
