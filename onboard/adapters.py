"""What the onboard node needs of an autopilot and of a range sensor (SPEC §9).

An adapter is polled once per guard step and never blocks: the sensor hands over its newest
scan (body frame FLU, REP 117 values) with its age, the autopilot takes the guarded velocity
(body frame FLU, m/s) and reports its state. One object may be both (the simulated vehicle; a
MAVLink autopilot with its range sensor).
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from ebsm.scan import Scan

ARMED_UNKNOWN = 2
REOPEN_S = 1.0
"""Seconds between two tries to open a connection that failed or was lost."""


def count(table: dict[str, int], reason: str, n: int = 1) -> None:
    """Add ``n`` to the count of ``reason`` in ``table`` (the adapters' counters by reason)."""
    table[reason] = table.get(reason, 0) + n


@dataclasses.dataclass(frozen=True)
class Reading:
    """A scan from the sensor (body frame), how old it is on the sensor's clock (s), and its
    sequence number (a new number: a new scan)."""

    scan: Scan
    age_s: float
    seq: int


@dataclasses.dataclass(frozen=True)
class AutopilotStatus:
    """What the autopilot says of itself: its kind (``sim``, ``px4``, ``ardupilot``), whether
    it is heard, its flight mode, armed (0, 1, ``ARMED_UNKNOWN``), whether that mode flies our
    set points (``offboard``), and what it knows of the vehicle: body velocity (FLU, m/s),
    world position (ENU, m), heading (ENU, rad, counterclockwise from east), attitude and, for a
    simulated vehicle, the true clearance (m); ``velocity_seq`` numbers the velocity readings (a
    new number: a new reading, -1 before the first), so that the node's response identification
    takes each once. ``held``: why set points are withheld now (the
    autopilot is on the ground, taking off or landing: that is its own), empty while they
    flow; ``missing``: the wanted messages that do not arrive (``ATTITUDE``, ``ranges``...);
    ``problems``: one line each for the pilot and the log, naming the fix."""

    kind: str = "none"
    alive: bool = False
    mode: str = ""
    armed: int = ARMED_UNKNOWN
    offboard: bool = False
    velocity_body: tuple[float, float, float] | None = None
    velocity_seq: int = -1
    position_world: tuple[float, float, float] | None = None
    yaw_world_rad: float | None = None
    attitude_world: tuple[float, float, float, float] | None = None
    """The attitude (a unit quaternion w, x, y, z, body FLU to world ENU), when known."""
    clearance_m: float = math.nan
    note: str = ""
    held: str = ""
    missing: tuple[str, ...] = ()
    problems: tuple[str, ...] = ()


class Adapter(ABC):
    """The part every adapter has: opened and closed by the node, polled once per step."""

    def open(self) -> None:  # noqa: B027 (most adapters have nothing to open)
        """Bring the adapter up (may take a moment; called once before the first step)."""

    def close(self) -> None:  # noqa: B027
        """Release what it holds; safe to call twice."""

    @abstractmethod
    def poll(self, now_s: float, dt_s: float) -> None:
        """One step of its work: receive what arrived (bounded), or advance a simulation by
        ``dt_s`` seconds of simulated time."""

    def stats(self) -> dict[str, Any]:
        """Its counters, JSON-ready."""
        return {}

    def summary(self) -> dict[str, Any]:
        """The run summary of SPEC §6 when the adapter knows the truth (a simulated world),
        else empty."""
        return {}


class ReopeningAdapter(Adapter):
    """An adapter on a connection that may fail or drop: :meth:`_reconnecting` opens it again
    every ``REOPEN_S`` while it is down, and a failing close is counted in ``counts``."""

    counts: dict[str, int]
    _reopen_at: float = 0.0

    def _reconnecting(self, handle: Any, now_s: float) -> bool:
        """True while ``handle`` (its connection or session) is down, None; then :meth:`open`
        is tried again when the last try is ``REOPEN_S`` old (called from poll)."""
        if handle is not None:
            return False
        if now_s >= self._reopen_at:
            self._reopen_at = now_s + REOPEN_S
            self.open()
        return True

    def _close_counted(self, handle: Any) -> None:
        """Close ``handle`` (a connection or a session; None: nothing), counting a failure
        as ``close failures`` instead of raising it."""
        if handle is not None:
            try:
                handle.close()
            except Exception:
                count(self.counts, "close failures")


class SensorAdapter(Adapter):
    """A source of range scans."""

    @abstractmethod
    def reading(self) -> Reading | None:
        """The newest scan, None before the first."""


class AutopilotAdapter(Adapter):
    """The vehicle's flight controller, flying the velocity the guard commands."""

    @abstractmethod
    def command(self, v_body_mps: np.ndarray, now_s: float) -> None:
        """The guarded velocity (body frame FLU, m/s) from now on."""

    @abstractmethod
    def status(self) -> AutopilotStatus:
        """What the autopilot reports."""

    def ranges_out(self, scan: Scan, now_s: float) -> None:
        """The node's scan, for the autopilot's own avoidance (a second layer); optional."""
