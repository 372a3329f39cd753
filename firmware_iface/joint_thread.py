"""Joint controllers' bus I/O in a thread of their own, so the haptic tick only hands over set
points and reads the newest states (SPEC §11, §3: nothing slow in a tick).

Why: one tick of three moteus controllers through the official library costs the tick
hundreds of microseconds of Python (``make_position`` and ``parse_reply`` are each 7-50 us per
frame on the reference machine, measured in ``bench/moteus_transport.py``), more than the whole
tick's budget. :class:`ThreadedJoints` wraps a :class:`~firmware_iface.moteus_joints.MoteusJoints`:
``command_torques`` and ``command_positions`` store the set point and wake the thread, which
builds and sends the frames at once; the thread drains and parses the replies as they come and
publishes a :class:`~firmware_iface.moteus_joints.Snapshot`, from which ``poll`` judges the
faults at the tick's own time (a stalled thread reads as SILENT).

A set point is sent once, when the caller gives it: with no new set point the thread only
queries (every ``1 / query_hz`` s), so a caller that stops commanding lets the controllers'
own command timeout stop the motors, as it would without the thread.

The thread still shares the interpreter's lock with the tick: each piece of its work between
two socket calls (one frame built, one reply parsed) can delay the tick by that long.
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import time
from collections.abc import Callable, Sequence

from firmware_iface.joints import JointControllers, JointFault, JointState
from firmware_iface.moteus_joints import MoteusJoints, judged

IDLE_POLL_S = 0.0002
"""s between looks at a bus that has no descriptor to wait on (python-can's virtual bus)."""


class ThreadedJoints(JointControllers):
    """``inner``'s frames built, sent, received and parsed by a thread; ``clock`` must be the
    clock ``inner`` stamps its replies with."""

    def __init__(self, inner: MoteusJoints, query_hz: float = 1000.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.inner = inner
        self.joints = inner.joints
        self.query_hz = query_hz
        self._clock = clock
        self._pending: tuple[str, tuple[float, ...]] | None = None
        self._control: list[str] = []
        self._snapshot = inner.snapshot()
        self._fault = JointFault.SILENT
        self._enabled = False
        self._halt = threading.Event()
        self._thread: threading.Thread | None = None
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self.cycles = 0

    def open(self) -> None:
        """Open ``inner``'s bus and start the thread."""
        self.inner.open()
        self._halt.clear()
        self._thread = threading.Thread(target=self._run, name="joint-bus", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the thread, then stop the joints and close the bus (``inner.close``)."""
        self._halt.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self.inner.close()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._wake_r = self._wake_w = -1

    def enable(self) -> None:
        """Enable at the thread's next cycle (at once: it is woken)."""
        self._enabled = True
        self._control.append("enable")
        self._wake()

    def stop(self) -> None:
        """Stop at the thread's next cycle (at once: it is woken)."""
        self._enabled = False
        self._pending = None
        self._control.append("stop")
        self._wake()

    def command_torques(self, torques_nm: Sequence[float]) -> int:
        """Hand the torques (N m) to the thread; the frames it will send (0 before enable)."""
        return self._hand_over("torque", torques_nm)

    def command_positions(self, positions_rad: Sequence[float]) -> int:
        """Hand the angles (rad) to the thread; the frames it will send (0 before enable)."""
        return self._hand_over("position", positions_rad)

    def _hand_over(self, kind: str, values: Sequence[float]) -> int:
        if not self._enabled:
            return 0
        if len(values) != self.joints:
            raise ValueError(f"{self.joints} joint set points needed, got {len(values)}")
        self._pending = (kind, tuple(float(v) for v in values))
        self._wake()
        return self.joints

    def poll(self, now_s: float | None = None) -> tuple[JointState | None, ...]:
        """The newest states the thread published, judged at ``now_s``."""
        now = self._clock() if now_s is None else now_s
        states, self._fault = judged(self._snapshot, now, self.inner.params.stale_s)
        return states

    @property
    def fault(self) -> JointFault:
        """The union of the joints' faults at the last :meth:`poll`."""
        return self._fault

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"!")

    def _run(self) -> None:
        period = 1.0 / self.query_hz
        next_query = self._clock()
        while not self._halt.is_set():
            bus_fd = self.inner.fileno()
            wait = max(0.0, next_query - self._clock())
            fds = [self._wake_r] if bus_fd < 0 else [self._wake_r, bus_fd]
            select.select(fds, [], [], wait if bus_fd >= 0 else min(wait, IDLE_POLL_S))
            with contextlib.suppress(OSError):
                os.read(self._wake_r, 4096)
            next_query = self._cycle(next_query, period)
            self.cycles += 1

    def _cycle(self, next_query: float, period: float) -> float:
        """Drain, apply enable/stop, send the set point or the due queries, publish; the time
        the next query is due."""
        inner = self.inner
        inner.poll(self._clock())
        while self._control:
            (inner.enable if self._control.pop(0) == "enable" else inner.stop)()
        pending, self._pending = self._pending, None
        now = self._clock()
        if pending is not None:
            kind, values = pending
            (inner.command_torques if kind == "torque" else inner.command_positions)(values)
            next_query = now + period
        elif now >= next_query:
            inner.query()
            next_query = max(next_query + period, now)
        self._snapshot = inner.snapshot()
        return next_query
