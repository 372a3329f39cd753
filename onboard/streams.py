"""What the onboard node asks of an autopilot's telemetry streams, and when (SPEC §9 Streams).

A companion computer must ask for what it reads: ArduPilot sends almost nothing on a port
unless a peer asks (measured on ArduCopter SITL's SERIAL1: HEARTBEAT, one SYS_STATUS,
HOME_POSITION, PARAM_VALUEs), while PX4's onboard link streams ATTITUDE and
LOCAL_POSITION_NED unasked. So the node watches each wanted message for ``observe_s`` after
it first hears the autopilot, then asks for the ones that are missing or too slow with
``MAV_CMD_SET_MESSAGE_INTERVAL`` (one command at a time, since a COMMAND_ACK does not name the
message it answers), and falls back to ``REQUEST_DATA_STREAM`` for a message whose request is
refused or unanswered. A message that stops arriving (the autopilot rebooted and forgot every
interval) is asked for again every ``reask_s``; an autopilot that returns after a silence is
observed and asked anew.

This module only decides; :class:`onboard.mavlink.MavlinkVehicle` sends and receives.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

from firmware_iface.mavlink_link import (
    MSG_ATTITUDE,
    MSG_DISTANCE_SENSOR,
    MSG_EXTENDED_SYS_STATE,
    MSG_LOCAL_POSITION_NED,
    MSG_OBSTACLE_DISTANCE,
)

MAV_DATA_STREAM_EXTENDED_STATUS = 2
MAV_DATA_STREAM_POSITION = 6
MAV_DATA_STREAM_EXTRA1 = 10
MAV_DATA_STREAM_EXTRA3 = 12


STREAM_NAMES = {MAV_DATA_STREAM_EXTENDED_STATUS: "EXT_STAT", MAV_DATA_STREAM_POSITION: "POSITION",
                MAV_DATA_STREAM_EXTRA1: "EXTRA1", MAV_DATA_STREAM_EXTRA3: "EXTRA3"}
"""ArduPilot's names for the data streams, as in its per-port stream-rate parameters
(``SRn_EXTRA1``; ``MAVn_EXTRA1`` in 4.7)."""

GROUP_STREAMS: dict[str, int | None] = {
    "ATTITUDE": MAV_DATA_STREAM_EXTRA1, "LOCAL_POSITION_NED": MAV_DATA_STREAM_POSITION,
    "EXTENDED_SYS_STATE": None, "ranges": MAV_DATA_STREAM_EXTRA3}
"""The ArduPilot data stream that carries each group of wanted messages (the fallback);
measured on ArduCopter 4.7: EXTENDED_SYS_STATE is in none (docs/sitl.md)."""

ACK_RESULTS = {0: "accepted", 1: "temporarily rejected", 2: "denied", 3: "unsupported",
               4: "failed", 5: "in progress", 6: "cancelled"}

OBSERVE_S = 1.0
"""s, how long the node listens to what arrives unasked before it asks."""
ACK_TIMEOUT_S = 1.0
"""s, a SET_MESSAGE_INTERVAL unanswered for this long counts as unanswered."""
TRIES = 2
"""Unanswered SET_MESSAGE_INTERVALs before the REQUEST_DATA_STREAM fallback."""
REASK_S = 3.0
"""s, between two requests for a message that still does not arrive."""
MISSING_S = 1.0
"""s, a wanted message not seen for this long (or three of its periods, if longer) is
missing."""
REPORT_AFTER_S = 3.0
"""s after the observation, a group still missing is reported (the requests had their
chance)."""
RATE_SLACK = 0.8
"""A message observed below this fraction of its wanted rate is asked to go faster."""


@dataclasses.dataclass(frozen=True)
class Wanted:
    """A message the node reads: its name and id, the rate it needs (Hz), the data stream
    that carries it on ArduPilot (the fallback), and its group: any message of a group
    arriving gives the node what it needs (DISTANCE_SENSOR or OBSTACLE_DISTANCE are both
    ranges)."""

    name: str
    msg_id: int
    rate_hz: float
    stream_id: int | None
    group: str

    @property
    def missing_after_s(self) -> float:
        """s without this message before it counts as missing."""
        return max(MISSING_S, 3.0 / self.rate_hz)


def wanted_messages(setpoint_rate_hz: float, guard_rate_hz: float,
                    ranges: bool) -> tuple[Wanted, ...]:
    """What the node asks for (SPEC §9): ATTITUDE at twice the set point rate (the yaw that
    rotates each set point), LOCAL_POSITION_NED for the state, EXTENDED_SYS_STATE for the
    landed state that gates the set points, and, when the ranges come from the autopilot,
    DISTANCE_SENSOR and OBSTACLE_DISTANCE at the guard's rate."""
    fast = 2.0 * setpoint_rate_hz
    rows = [("ATTITUDE", MSG_ATTITUDE, fast, "ATTITUDE"),
            ("LOCAL_POSITION_NED", MSG_LOCAL_POSITION_NED, fast, "LOCAL_POSITION_NED"),
            ("EXTENDED_SYS_STATE", MSG_EXTENDED_SYS_STATE, 5.0, "EXTENDED_SYS_STATE")]
    if ranges:
        rows += [("DISTANCE_SENSOR", MSG_DISTANCE_SENSOR, guard_rate_hz, "ranges"),
                 ("OBSTACLE_DISTANCE", MSG_OBSTACLE_DISTANCE, guard_rate_hz, "ranges")]
    return tuple(Wanted(name, ident, rate, GROUP_STREAMS[group], group)
                 for name, ident, rate, group in rows)


@dataclasses.dataclass(frozen=True)
class Request:
    """One request to send: ``interval`` is SET_MESSAGE_INTERVAL for message ``ident`` (a
    COMMAND_LONG, answered by COMMAND_ACK), ``data_stream`` is REQUEST_DATA_STREAM for stream
    ``ident`` (a message, unanswered); at ``rate_hz``."""

    kind: Literal["interval", "data_stream"]
    ident: int
    rate_hz: float

    @property
    def interval_us(self) -> float:
        """µs between two messages (SET_MESSAGE_INTERVAL's param2)."""
        return 1e6 / self.rate_hz


@dataclasses.dataclass
class _Track:
    wanted: Wanted
    last_s: float = -math.inf
    arrivals: int = 0
    tries: int = 0
    next_ask_s: float = -math.inf
    asked: bool = False


@dataclasses.dataclass
class StreamCounts:
    """What was asked and answered, for the summary."""

    interval_requests: dict[str, int] = dataclasses.field(default_factory=dict)
    acknowledged: dict[str, int] = dataclasses.field(default_factory=dict)
    refused: dict[str, int] = dataclasses.field(default_factory=dict)
    unanswered: dict[str, int] = dataclasses.field(default_factory=dict)
    data_stream_requests: dict[str, int] = dataclasses.field(default_factory=dict)
    restarts: int = 0


def _bump(table: dict[str, int], key: str) -> None:
    table[key] = table.get(key, 0) + 1


class StreamKeeper:
    """Decides the stream requests for one autopilot link (pure: no I/O, the caller's clock
    in seconds)."""

    def __init__(self, wanted: tuple[Wanted, ...]) -> None:
        self.wanted = wanted
        self.counts = StreamCounts()
        self._tracks = {w.msg_id: _Track(w) for w in wanted}
        self._since_s: float | None = None
        self._started = False
        self._outstanding: tuple[_Track, float] | None = None
        self._queue: list[Request] = []

    def start(self, now_s: float) -> None:
        """A new autopilot (first heard, or back after a silence): observe, then ask anew."""
        if self._started:
            self.counts.restarts += 1
        self._started = True
        self._since_s = now_s
        self._outstanding = None
        self._queue.clear()
        for msg_id, track in self._tracks.items():
            self._tracks[msg_id] = _Track(track.wanted)

    def stop(self) -> None:
        """The autopilot is gone: ask nothing until it is heard again."""
        self._since_s = None
        self._outstanding = None
        self._queue.clear()

    def seen(self, msg_id: int, now_s: float) -> None:
        """A message arrived from the autopilot."""
        track = self._tracks.get(msg_id)
        if track is not None:
            track.last_s = now_s
            track.arrivals += 1

    def answered(self, result: int, now_s: float) -> None:
        """The COMMAND_ACK of a SET_MESSAGE_INTERVAL: accepted, or the fallback follows."""
        if self._outstanding is None:
            return
        track, _ = self._outstanding
        self._outstanding = None
        name = track.wanted.name
        if result == 0:
            _bump(self.counts.acknowledged, name)
            return
        _bump(self.counts.refused, f"{name}: {ACK_RESULTS.get(result, f'result {result}')}")
        self._fall_back(track)

    def due(self, now_s: float) -> list[Request]:
        """The requests to send now."""
        if self._since_s is None or now_s - self._since_s < OBSERVE_S:
            return []
        self._check_outstanding(now_s)
        for track in self._tracks.values():
            if self._needs_asking(track, now_s) and now_s >= track.next_ask_s:
                track.next_ask_s = now_s + REASK_S
                track.tries = 0
                track.asked = True
                self._queue.append(Request("interval", track.wanted.msg_id,
                                           track.wanted.rate_hz))
        # REQUEST_DATA_STREAM is unanswered: all go at once; one command waits for its ack
        out = [r for r in self._queue if r.kind == "data_stream"]
        self._queue = [r for r in self._queue if r.kind == "interval"]
        for request in out:
            _bump(self.counts.data_stream_requests, STREAM_NAMES.get(request.ident,
                                                                     str(request.ident)))
        if self._queue and self._outstanding is None:
            request = self._queue.pop(0)
            track = self._tracks[request.ident]
            self._outstanding = (track, now_s)
            _bump(self.counts.interval_requests, track.wanted.name)
            out.append(request)
        return out

    def missing(self, now_s: float) -> list[Wanted]:
        """One wanted message per group of which nothing arrives although the requests have
        had their chance (empty while observing)."""
        if self._since_s is None or now_s - self._since_s < OBSERVE_S + REPORT_AFTER_S:
            return []
        groups: dict[str, list[_Track]] = {}
        for track in self._tracks.values():
            groups.setdefault(track.wanted.group, []).append(track)
        return [tracks[0].wanted for tracks in groups.values()
                if not any(self._fresh(t, now_s) for t in tracks)]

    def _fresh(self, track: _Track, now_s: float) -> bool:
        return now_s - track.last_s < track.wanted.missing_after_s

    def _needs_asking(self, track: _Track, now_s: float) -> bool:
        """Missing (none of its group arrives), or, never asked, slower than wanted."""
        group = [t for t in self._tracks.values() if t.wanted.group == track.wanted.group]
        if not any(self._fresh(t, now_s) for t in group):
            return True
        if track.asked or not self._fresh(track, now_s):
            return False
        assert self._since_s is not None
        window = now_s - self._since_s
        return window > 0.0 and track.arrivals / window < RATE_SLACK * track.wanted.rate_hz

    def _check_outstanding(self, now_s: float) -> None:
        if self._outstanding is None:
            return
        track, sent_s = self._outstanding
        if now_s - sent_s < ACK_TIMEOUT_S:
            return
        self._outstanding = None
        _bump(self.counts.unanswered, track.wanted.name)
        track.tries += 1
        if track.tries >= TRIES:
            self._fall_back(track)
        else:
            self._queue.insert(0, Request("interval", track.wanted.msg_id, track.wanted.rate_hz))

    def _fall_back(self, track: _Track) -> None:
        """REQUEST_DATA_STREAM for the message's stream, unless it has none or another
        message of its group was granted (ArduCopter denies OBSTACLE_DISTANCE, which it never
        sends, and grants DISTANCE_SENSOR)."""
        stream = track.wanted.stream_id
        group = track.wanted.group
        if stream is None or any(t.wanted.group == group and t.wanted.name in
                                 self.counts.acknowledged for t in self._tracks.values()):
            return
        rate = float(math.ceil(track.wanted.rate_hz))
        if not any(r.kind == "data_stream" and r.ident == stream for r in self._queue):
            self._queue.append(Request("data_stream", stream, rate))

    def stats(self, now_s: float) -> dict[str, object]:
        """JSON-ready counts, with the messages missing now."""
        return dataclasses.asdict(self.counts) | {
            "missing": [w.name for w in self.missing(now_s)]}


def fix_for(group: str, flavour: str, rate_hz: float | None = None) -> str:
    """How to make the autopilot send the messages of ``group`` (a :class:`Wanted` group) on a
    link, for ``flavour`` (``px4``; anything else is said the ArduPilot way)."""
    name = "DISTANCE_SENSOR" if group == "ranges" else group
    if flavour == "px4":
        rate = "" if rate_hz is None else f" -r {rate_hz:g}"
        return (f"allow message-interval requests or stream it on that link (mavlink stream "
                f"-s {name}{rate} in etc/extras.txt)")
    stream_id = GROUP_STREAMS[group]
    if stream_id is None:
        return "allow message-interval requests (no stream rate parameter carries it)"
    stream = STREAM_NAMES[stream_id]
    return (f"allow message-interval requests or set its stream rate (SRn_{stream} / "
            f"MAVn_{stream}, n its port)")


def missing_line(wanted: Wanted, flavour: str, url: str) -> str:
    """The one line that says a wanted message does not arrive, on which link, and the fix."""
    what = "no range messages (DISTANCE_SENSOR / OBSTACLE_DISTANCE)" if (
        wanted.group == "ranges") else f"no {wanted.name}"
    return f"autopilot sends {what} on {url}: {fix_for(wanted.group, flavour, wanted.rate_hz)}"
