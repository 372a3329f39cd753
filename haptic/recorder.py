"""Session recording to MCAP: JSON messages with JSON schemas, which Foxglove opens.

One :meth:`Recorder.record` per poll of the master's snapshot poller splits a
:func:`haptic.telemetry.snapshot` (and a :func:`haptic.telemetry.boundary_outline`) into the
channels of ``CHANNELS``; log and publish times are the snapshot's ``t`` on the master's clock,
in ns. Chunks are small (``CHUNK_BYTES``, zstd). ~620 bytes a poll on disk (45 MB an hour at
20 Hz). A recording cut short (the master killed) loses its open chunk, about the last second;
:func:`haptic.plot.read_recording` reads the rest.

The master does not write the file itself: encoding a poll costs ~0.1-0.2 ms, closing a chunk
several (4.3 ms p99 on the slowest machine), and a full disk can block. :class:`RecordingProcess`
hands each poll (a pickle, ~30 us) over a pipe to a writer process (``python -m
haptic.recorder``) that runs the :class:`Recorder`. Nothing handed over is lost on a clean
stop (:meth:`RecordingProcess.close` waits for the writer to finish the file); a poll the
writer is too far behind to take is dropped and counted (``dropped``); a failing disk or a
writer that died is reported (``error``) and never stalls the loop.
"""

from __future__ import annotations

import contextlib
import datetime
import importlib.util
import json
import os
import pickle
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import TracebackType
from typing import Any

from firmware_iface.pipes import PacketReader, PacketWriter, read_packet, write_packet
from haptic.errors import UserError
from haptic.output import encode_json
from haptic.processes import lower_priority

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


MAX_PENDING_BYTES = 1 << 20
"""Polls queued toward the writer beyond this are dropped (counted): ~10 s of polls at 20 Hz,
a writer that far behind is stuck (a disk that blocks)."""
CLOSE_TIMEOUT_S = 30.0
"""How long a clean stop waits for the writer to take every poll and finish the file."""


class RecordingProcess:
    """A recording written by a writer process; the master's end. :meth:`record` never blocks
    (call it from the loop's slack); :meth:`close` finishes the file (it waits, and is called
    once the loop is done or from a console command). ``counts`` (messages per channel) are
    the writer's, known after :meth:`close`."""

    def __init__(self, path: str | Path, started_s: float,
                 metadata: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        self.started_s = float(started_s)
        self.counts = dict.fromkeys(CHANNELS, 0)
        self.handed = 0
        self.dropped = 0
        self.error: str | None = None
        if importlib.util.find_spec("mcap") is None:
            raise UserError("recording needs the mcap package: pip install 'ebsm-haptics[plot]'")
        _check_writable(self.path)
        to_child_r, to_child_w = os.pipe()
        to_parent_r, to_parent_w = os.pipe()
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "haptic.recorder", str(to_child_r), str(to_parent_w)],
                pass_fds=(to_child_r, to_parent_w), stdin=subprocess.DEVNULL,
                start_new_session=True)
        finally:
            os.close(to_child_r)
            os.close(to_parent_w)
        self._writer = PacketWriter(to_child_w, MAX_PENDING_BYTES)
        self._reader = PacketReader(to_parent_r)
        self._closed = False
        self._writer.write(pickle.dumps(("open", str(self.path), self.started_s,
                                         metadata or {})), droppable=False)

    def record(self, snapshot: dict[str, Any], outline: dict[str, Any] | None = None,
               scan: dict[str, Any] | None = None) -> None:
        """Hand one poll to the writer (see :meth:`Recorder.record`); dropped (counted) while
        the writer lags; ignored once closed or failed."""
        if self._closed or self.error is not None:
            return
        self._notices()
        packet = pickle.dumps(("poll", snapshot, outline, scan), protocol=pickle.HIGHEST_PROTOCOL)
        if self._writer.write(packet):
            self.handed += 1
        elif self._writer.broken:
            self.error = self.error or "recording stopped: its writer process is gone"
        else:
            self.dropped += 1

    def _notices(self) -> None:
        """Read what the writer reported (a failure), without waiting."""
        for packet in self._reader.packets():
            reply = pickle.loads(packet)
            if reply[0] == "error" and self.error is None:
                self.error = str(reply[1])
        if self._reader.eof and self.error is None and not self._closed:
            self.error = "recording stopped: its writer process is gone"

    def close(self) -> None:
        """Hand over what is still queued, finish the file and end the writer (waits up to
        ``CLOSE_TIMEOUT_S``); safe to call twice; a one-line UserError when it failed."""
        if self._closed:
            return
        self._closed = True
        deadline = time.monotonic() + CLOSE_TIMEOUT_S
        try:
            os.set_blocking(self._writer.fd, True)
            self._writer.flush()
            if not self._writer.broken:
                write_packet(self._writer.fd, pickle.dumps(("close",)))
            os.set_blocking(self._reader.fd, True)
            while time.monotonic() < deadline:
                reply = read_packet(self._reader.fd)
                if reply is None:
                    self.error = self.error or "recording stopped: its writer process is gone"
                    break
                kind, *rest = pickle.loads(reply)
                if kind == "error":
                    self.error = self.error or str(rest[0])
                elif kind == "closed":
                    self.counts, error = rest
                    self.error = self.error or error
                    break
        except OSError as exc:
            self.error = self.error or f"recording stopped: {exc.strerror or exc}"
        finally:
            self._writer.close()
            self._reader.close()
            try:
                self._proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        if self.dropped and self.error is None:
            self.error = f"{self.dropped} polls dropped: the writer fell behind"
        if self.error is not None:
            raise UserError(f"{self.path}: {self.error}")


def _check_writable(path: Path) -> None:
    """A one-line UserError now, in the master, when ``path`` cannot be created."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("wb"):
            pass
    except OSError as exc:
        raise UserError(f"{path}: cannot write: {exc.strerror or exc}") from None


def _serve(rx_fd: int, tx_fd: int) -> None:
    """The writer: open, record every poll, close on request or when the master is gone."""
    recorder: Recorder | None = None
    reported = False
    try:
        while (packet := read_packet(rx_fd)) is not None:
            kind, *rest = pickle.loads(packet)
            if kind == "open":
                try:
                    recorder = Recorder(*rest)
                except UserError as exc:
                    text = str(exc).removeprefix(f"{rest[0]}: ")
                    write_packet(tx_fd, pickle.dumps(("error", text)))
                    reported = True
            elif kind == "poll" and recorder is not None:
                recorder.record(*rest)
                if recorder.error is not None and not reported:
                    write_packet(tx_fd, pickle.dumps(("error", recorder.error)))
                    reported = True
            elif kind == "close":
                break
    finally:
        error = None
        counts = dict.fromkeys(CHANNELS, 0)
        if recorder is not None:
            counts = dict(recorder.counts)
            try:
                recorder.close()
            except UserError:
                error = recorder.error
        with contextlib.suppress(OSError):
            write_packet(tx_fd, pickle.dumps(("closed", counts, error)))


def main() -> None:
    """``python -m haptic.recorder RX_FD TX_FD``: the writer process."""
    lower_priority()
    with contextlib.suppress(KeyboardInterrupt, BrokenPipeError):
        _serve(int(sys.argv[1]), int(sys.argv[2]))


if __name__ == "__main__":
    main()
