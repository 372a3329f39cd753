"""Session recording to MCAP: JSON messages with JSON schemas, which Foxglove opens.

One :meth:`Recorder.record` per poll of the master's snapshot poller splits a
:func:`haptic.telemetry.snapshot` (and a :func:`haptic.telemetry.boundary_outline`) into the
channels of ``CHANNELS``; log and publish times are the snapshot's ``t`` on the master's clock,
in ns. Chunks are small (``CHUNK_BYTES``, zstd) so that closing one never takes long. Measured
on the 2-core development machine: a call costs ~100 us median (~180 us for a session whose
numbers change every poll), p99 ~250 us when it closes a chunk; ~620 bytes a poll on disk
(45 MB an hour at 20 Hz). A recording cut short (the master killed) loses its open chunk,
about the last second; :func:`haptic.plot.read_recording` reads the rest.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import threading
from pathlib import Path
from types import TracebackType
from typing import Any

from haptic.errors import UserError
from haptic.telemetry import encode_json

CHUNK_BYTES = 64 * 1024
"""Uncompressed size at which a chunk is compressed and written."""

PROFILE = ""
LIBRARY = "ebsm-haptics recorder"
SESSION_METADATA = "session"

# The schemas keep to what Foxglove's JSON-schema reader takes: one type name per field
# ("object" with "properties", "array" with typed "items", number, integer, boolean, string);
# a field that is unknown at a moment is null in the message, which it shows as empty.
_NUM = {"type": "number"}
_INT = {"type": "integer"}
_BOOL = {"type": "boolean"}
_STR = {"type": "string"}
_VEC = {"type": "array", "items": {"type": "number"}}


def _obj(title: str | None = None, **props: dict) -> dict[str, Any]:
    """A JSON schema of an object with these properties."""
    out: dict[str, Any] = {"type": "object", "properties": props}
    if title is not None:
        out = {"title": title, **out}
    return out


_T = {"type": "number", "description": "s, the master's clock"}
_GAINS = _obj(k_s=_NUM, stiffness=_NUM, damping=_NUM)
_ENERGIES = _obj(E_p=_NUM, E_k_hat=_NUM, E_d=_NUM)
_LOOP = _obj(rate_hz=_NUM, period_error_us_p99=_NUM, period_error_us_max=_NUM, overruns=_INT,
             ticks=_INT, stale_ticks=_INT, exceptions=_INT)
_HEALTH = _obj(
    connected=_BOOL, ok=_BOOL, frames_ok=_INT, frames_bad=_INT, lost=_INT, faults=_INT,
    watchdog_trips=_INT, position_m=_VEC, sensed_force_n=_VEC, status=_INT, buttons=_INT,
)
_STRS = {"type": "array", "items": {"type": "string"}}
_LINK = dict(
    up=_BOOL, vehicle_alive=_BOOL, control=_STR, scans=_INT, states=_INT, setpoints=_INT,
    dropped=_INT, latency_us_p50=_NUM, latency_us_p99=_NUM, ebsm_differences=_STRS,
)
_VEHICLE = dict(
    min_clearance_m=_NUM, clearance_m=_NUM, state_age_s=_NUM, position=_VEC, guard=_STR,
    v_cmd=_VEC, nearest_m=_NUM, autopilot=_STR, autopilot_mode=_STR, armed=_BOOL,
    sensor_stale=_BOOL, offboard=_BOOL, autopilot_alive=_BOOL,
)
_RENDER = dict(
    command_mode=_STR, handle_m=_VEC, proxy_m=_VEC, command=_VEC, force_n=_VEC, gain=_NUM,
    penetration_m=_NUM, modulation_status=_STR,
)
_SETPOINT = dict(v_ref=_VEC, v_star=_VEC, state=_STR, modulated=_BOOL)

SCHEMAS: dict[str, dict[str, Any]] = {
    "/telemetry": _obj(
        "haptic.Telemetry", t=_T, degraded=_BOOL, estop_release_pending=_BOOL, mode=_STR,
        shape=_STR, gains=_GAINS, energies=_ENERGIES, scan_age_s=_NUM, loop=_LOOP, device=_HEALTH,
        link=_obj(**_LINK), vehicle=_obj(**_VEHICLE),
        **_RENDER, **_SETPOINT,
    ),
    "/boundary": _obj(
        "haptic.BoundaryOutline", t=_T, shape=_STR, k_s=_NUM, n=_INT, bearing_deg=_VEC,
        extent_m=_VEC, radius_m=_NUM, d_sf_m=_NUM, v_max_mps=_NUM, rows=_INT, rejected=_INT,
        nearest=_obj(lambda_m=_NUM, bearing=_VEC, azimuth_rad=_NUM),
    ),
    "/scan": _obj("haptic.Scan", t=_T, azimuth_rad=_VEC, range_m=_VEC),
    "/setpoint": _obj("haptic.Setpoint", t=_T, **_SETPOINT),
    "/device": _obj("haptic.Device", t=_T, mode=_STR, **_RENDER, health=_HEALTH),
    "/link": _obj("haptic.Link", t=_T, **_LINK),
    "/vehicle": _obj("haptic.Vehicle", t=_T, **_VEHICLE),
}
CHANNELS = tuple(SCHEMAS)
"""Every channel a recording holds (``/link`` and ``/vehicle`` only get messages when the
snapshots carry them)."""


def split(snapshot: dict[str, Any], outline: dict[str, Any] | None = None,
          scan: dict[str, Any] | None = None) -> dict[str, dict]:
    """The channel messages of one poll: topic -> message (``/boundary`` only with an outline,
    ``/scan`` only with the scan's points, ``/link`` and ``/vehicle`` only when the snapshot
    has them)."""
    t = snapshot["t"]
    out: dict[str, dict] = {
        "/telemetry": snapshot,
        "/setpoint": {"t": t} | {k: snapshot.get(k) for k in _SETPOINT},
        "/device": {"t": t, "mode": snapshot.get("mode")}
        | {k: snapshot.get(k) for k in _RENDER}
        | {"health": snapshot.get("device")},
    }
    if outline is not None:
        out["/boundary"] = {"t": t} | outline
    if scan is not None:
        out["/scan"] = {"t": t} | scan
    if snapshot.get("link") is not None:
        out["/link"] = {"t": t} | snapshot["link"]
    if snapshot.get("vehicle") is not None:
        out["/vehicle"] = {"t": t} | snapshot["vehicle"]
    return out


class Recorder:
    """An MCAP file being written: one :meth:`record` per poll, :meth:`close` to finalise
    (also as a context manager); ``started_s`` (the master's clock, s) is kept as metadata.
    A failing disk never reaches the poller: recording stops, ``error`` says why and
    :meth:`close` raises it as a one-line :class:`UserError`."""

    def __init__(self, path: str | Path, started_s: float,
                 metadata: dict[str, str] | None = None) -> None:
        try:
            from mcap.writer import CompressionType, Writer
        except ImportError:
            raise UserError(
                "recording needs the mcap package: pip install 'ebsm-haptics[plot]'"
            ) from None
        self.path = Path(path)
        self.started_s = float(started_s)
        self.counts = dict.fromkeys(CHANNELS, 0)
        self.error: str | None = None
        self._lock = threading.Lock()
        self._closed = False
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = self.path.open("wb")
        except OSError as exc:
            raise UserError(f"{self.path}: cannot write: {exc.strerror or exc}") from None
        self._writer = Writer(self._fh, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        try:
            self._writer.start(profile=PROFILE, library=LIBRARY)
            self._channels: dict[str, int] = {}
            for topic, schema in SCHEMAS.items():
                schema_id = self._writer.register_schema(
                    name=schema["title"], encoding="jsonschema",
                    data=json.dumps(schema).encode(),
                )
                self._channels[topic] = self._writer.register_channel(
                    topic=topic, message_encoding="json", schema_id=schema_id
                )
            wall = datetime.datetime.now(datetime.UTC).isoformat(timespec="milliseconds")
            self._writer.add_metadata(
                SESSION_METADATA,
                {"started_s": repr(self.started_s), "clock": "master monotonic, s",
                 "wall_clock_at_start": wall} | (metadata or {}),
            )
        except OSError as exc:
            self._fh.close()
            raise UserError(f"{self.path}: cannot write: {exc.strerror or exc}") from None

    def record(self, snapshot: dict[str, Any], outline: dict[str, Any] | None = None,
               scan: dict[str, Any] | None = None) -> None:
        """Write one poll: the snapshot (with the E-DKB outline and the scan's points, see
        :func:`split`) split into its channels at its time ``t``; ignored once closed or
        failed."""
        messages = split(snapshot, outline, scan)
        stamp = max(0, round(float(snapshot["t"]) * 1e9))
        encoded = [(topic, encode_json(m)) for topic, m in messages.items()]
        with self._lock:
            if self._closed or self.error is not None:
                return
            try:
                for topic, data in encoded:
                    self._writer.add_message(
                        self._channels[topic], log_time=stamp, data=data, publish_time=stamp,
                        sequence=self.counts[topic],
                    )
                    self.counts[topic] += 1
            except (OSError, ValueError) as exc:
                self.error = f"recording stopped: {getattr(exc, 'strerror', None) or exc}"

    def close(self) -> None:
        """Finalise the file (summary and index written); safe to call twice; a one-line
        UserError when the recording failed."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                if self.error is None:
                    self._writer.finish()
            except (OSError, ValueError) as exc:
                self.error = f"cannot finish: {getattr(exc, 'strerror', None) or exc}"
            finally:
                with contextlib.suppress(OSError):
                    self._fh.close()
        if self.error is not None:
            raise UserError(f"{self.path}: {self.error}")

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
            return
        with contextlib.suppress(UserError):
            self.close()
