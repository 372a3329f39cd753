"""Discovery of the fleet under ``[link] prefix`` (issue 21, deliverable 2).

:class:`Fleet` is the clock-free model: it is told of liveliness tokens, state messages and
scans, and answers with the vehicles as they stand. A vehicle appears as soon as its token
does; it leaves the list when its token goes, or when nothing (state or scan) has come from it
for ``link_timeout_s`` (a killed vehicle's token outlives it by the zenoh lease). Who holds
control is only ever "this master" (the caller's own grant), "another master" (the state's
``CONTROLLED`` flag without our grant) or "free": a master's id proves nothing, so none is
shown. :class:`FleetWatcher` feeds a :class:`Fleet` from a zenoh session.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from firmware_iface import vehicle_messages as vm

THIS_MASTER, ANOTHER_MASTER, FREE = "this master", "another master", "free"
HOLDERS = (THIS_MASTER, ANOTHER_MASTER, FREE)


@dataclasses.dataclass(frozen=True)
class FleetVehicle:
    """One vehicle as the fleet sees it: ``guard`` is its onboard guard's status (None before
    its first state), ``nearest_m`` its nearest range (m, None when unknown or none) and
    ``scan_age_s`` the age of its newest scan (s, None before one)."""

    name: str
    alive: bool
    holder: str
    guard: str | None
    nearest_m: float | None
    scan_age_s: float | None


@dataclasses.dataclass
class _Seen:
    token: bool = False
    heard_s: float = -math.inf
    scan_s: float | None = None
    state: vm.StateMessage | None = None


class Fleet:
    """The vehicles under one prefix, from what was heard of them (times on one clock, s)."""

    def __init__(self, link_timeout_s: float) -> None:
        self.link_timeout_s = link_timeout_s
        self._seen: dict[str, _Seen] = {}
        self._lock = threading.Lock()

    def _entry(self, name: str) -> _Seen:
        return self._seen.setdefault(name, _Seen())

    def token(self, name: str, present: bool, now_s: float) -> None:
        """Vehicle ``name``'s liveliness token came (``present``) or went."""
        with self._lock:
            seen = self._entry(name)
            seen.token = present
            if present:
                seen.heard_s = now_s

    def state(self, name: str, message: vm.StateMessage, now_s: float) -> None:
        """A state message from vehicle ``name``."""
        with self._lock:
            seen = self._entry(name)
            seen.state, seen.heard_s = message, now_s

    def scan(self, name: str, now_s: float) -> None:
        """A scan from vehicle ``name`` (only its arrival matters here)."""
        with self._lock:
            seen = self._entry(name)
            seen.scan_s = seen.heard_s = now_s

    def vehicles(self, now_s: float, held_here: str | None = None) -> list[FleetVehicle]:
        """The vehicles alive now, by name; ``held_here`` is the one this master holds."""
        out = []
        with self._lock:
            for name in sorted(self._seen):
                seen = self._seen[name]
                if not seen.token or now_s - seen.heard_s > self.link_timeout_s:
                    continue
                state = seen.state
                if name == held_here:
                    holder = THIS_MASTER
                elif state is not None and state.flags & vm.StateFlag.CONTROLLED:
                    holder = ANOTHER_MASTER
                else:
                    holder = FREE
                nearest = None if state is None or not math.isfinite(state.nearest_m) \
                    else float(state.nearest_m)
                out.append(FleetVehicle(
                    name, True, holder, None if state is None else state.guard, nearest,
                    None if seen.scan_s is None else now_s - seen.scan_s))
        return out


def _vehicle_of(prefix: str, key: str) -> str | None:
    """The vehicle chunk of ``{prefix}/{vehicle}/...``, or None for another key."""
    if not key.startswith(prefix + "/"):
        return None
    name, _, _ = key[len(prefix) + 1:].partition("/")
    return name or None


class FleetWatcher:
    """Feeds a :class:`Fleet` from ``session``: the vehicles' liveliness tokens (with their
    history, so that the ones already there appear at once), their states and their scans
    under ``prefix``; :meth:`close` undeclares everything."""

    def __init__(self, session: zenoh.Session, prefix: str, fleet: Fleet,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.fleet = fleet
        self.prefix = prefix
        self.clock = clock
        self.rejected = 0
        live = session.liveliness()
        self._entities: list[Any] = [
            live.declare_subscriber(f"{prefix}/*/alive/vehicle", self._on_token, history=True),
            session.declare_subscriber(f"{prefix}/*/state", self._on_state),
            session.declare_subscriber(f"{prefix}/*/scan", self._on_scan),
        ]

    def _on_token(self, sample: zenoh.Sample) -> None:
        name = _vehicle_of(self.prefix, str(sample.key_expr))
        if name is not None:
            self.fleet.token(name, sample.kind == zenoh.SampleKind.PUT, self.clock())

    def _on_state(self, sample: zenoh.Sample) -> None:
        name = _vehicle_of(self.prefix, str(sample.key_expr))
        msg = vm.decode(sample.payload.to_bytes(), vm.Kind.STATE)
        if name is None or not isinstance(msg, vm.StateMessage):
            self.rejected += 1
            return
        self.fleet.state(name, msg, self.clock())

    def _on_scan(self, sample: zenoh.Sample) -> None:
        name = _vehicle_of(self.prefix, str(sample.key_expr))
        if name is not None:
            self.fleet.scan(name, self.clock())

    def close(self) -> None:
        """Undeclare the subscriptions."""
        for entity in self._entities:
            entity.undeclare()
        self._entities = []
