"""A simulated ATI Net F/T box on 127.0.0.1: RDT over UDP as the box speaks it, and its
``netftapi2.xml`` over HTTP (SPEC §11).

The box answers requests (8 bytes, big-endian ``0x1234, command, sample_count``): 0x0002 starts
real-time streaming to the requester (``sample_count`` records, 0: until stopped), 0x0000 stops
it, 0x0042 takes the present load as its software bias; anything else is counted and ignored.
Each record (36 bytes, big-endian) carries ``rdt_sequence`` (1 at each start, one per record),
``ft_sequence`` (its internal sample counter, never reset), the status word and the six
readings in counts of its active configuration (``counts_per_force`` per ``force_unit``...).
The load it reads comes from ``load(t_s)``: the wrench (N, N m) on the sensor, in its frame,
at simulated time ``t_s``. A load beyond the calibrated range saturates: the counts stop at the
range and the status word gets bit 31 (ATI's error summary) and ``SATURATION_BIT``.

:meth:`NetFtBox.serve` answers requests and emits the records due by a simulated time (tests
step it), the load sampled once per call (the records of one call carry the same reading, as
the caller's physics is one step further); :meth:`NetFtBox.start` paces it in real time in a
thread of its own.
"""

from __future__ import annotations

import contextlib
import dataclasses
import http.server
import math
import socket
import struct
import threading
import time
from collections.abc import Callable

import numpy as np

from sim_device.pacing import PaceCounters, run_paced

REQUEST = struct.Struct(">HHI")
RECORD = struct.Struct(">III6i")
HEADER = 0x1234
STOP, START_REALTIME, BIAS = 0x0000, 0x0002, 0x0042
STATUS_ERROR = 1 << 31
SATURATION_BIT = 1 << 16
"""The status bit this double sets for a saturated reading, beside bit 31 (the real box's own
bit for it is in the manual's status table; the client treats any nonzero word as a fault)."""
INT32_MAX = (1 << 31) - 1
FORCE_UNIT_N = {"N": 1.0, "lbf": 4.4482216152605}
TORQUE_UNIT_NM = {"N-m": 1.0, "lbf-in": 0.1129848290276167}

Load = Callable[[float], np.ndarray]


@dataclasses.dataclass(frozen=True)
class BoxParams:
    """The simulated box's active configuration and rates."""

    counts_per_force: float = 1000000.0
    counts_per_torque: float = 1000000.0
    force_unit: str = "N"
    torque_unit: str = "N-m"
    rdt_rate_hz: float = 7000.0
    """RDT output rate (``comrdtrate``): records per second while streaming."""
    force_range_n: float = 40.0
    torque_range_nm: float = 2.0


def no_load(_t_s: float) -> np.ndarray:
    """Nothing on the sensor."""
    return np.zeros(6)


class _XmlHandler(http.server.BaseHTTPRequestHandler):
    """Serves ``/netftapi2.xml`` from the box's configuration, 404 for anything else."""

    box: NetFtBox

    def do_GET(self) -> None:
        if self.path.split("?")[0] != "/netftapi2.xml":
            self.send_error(404)
            return
        body = self.box.xml().encode()
        self.send_response(200)
        self.send_header("Content-Type", "text/xml")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format: str, *args: object) -> None:
        """Quiet: tests and the emulator print nothing per request."""


class NetFtBox:
    """The box on ``127.0.0.1:port`` (0: a free port, see ``address``), reading ``load``."""

    def __init__(self, load: Load = no_load, params: BoxParams | None = None, port: int = 0,
                 http: bool = True) -> None:
        self.params = params or BoxParams()
        p = self.params
        self.load = load
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.address = self.sock.getsockname()
        self.status_word = 0
        """Extra status bits to report (fault injection)."""
        self.stalled = False
        """True: streaming but sending nothing (a cable pulled, a box hung)."""
        self.requests = self.bad_requests = self.records_sent = 0
        self.bias_counts = np.zeros(6)
        self._per_count = np.array([FORCE_UNIT_N[p.force_unit] / p.counts_per_force] * 3
                                   + [TORQUE_UNIT_NM[p.torque_unit] / p.counts_per_torque] * 3)
        self._range = np.array([p.force_range_n] * 3 + [p.torque_range_nm] * 3)
        self._client: tuple[str, int] | None = None
        self._remaining = 0
        self._rdt_seq = 0
        self._ft_seq = 0
        self._due = 0.0
        self._time_s = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._http: http.server.ThreadingHTTPServer | None = None
        self.http_port = 0
        if http:
            self._serve_xml()

    def _serve_xml(self) -> None:
        handler = type("Handler", (_XmlHandler,), {"box": self})
        self._http = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        self.http_port = self._http.server_address[1]
        threading.Thread(target=self._http.serve_forever, name="netft-http", daemon=True).start()

    def xml(self) -> str:
        """``netftapi2.xml`` of the active configuration (the fields a client reads)."""
        p = self.params
        return (f"<?xml version=\"1.0\" encoding=\"utf-8\"?>\n<netft><cfgcpf>"
                f"{p.counts_per_force:g}</cfgcpf><cfgcpt>{p.counts_per_torque:g}</cfgcpt>"
                f"<scfgfu>{p.force_unit}</scfgfu><scfgtu>{p.torque_unit}</scfgtu>"
                f"<comrdtrate>{p.rdt_rate_hz:g}</comrdtrate></netft>\n")

    @property
    def streaming(self) -> bool:
        """True while a client asked for records and has not had them all."""
        return self._client is not None

    def counts(self, t_s: float) -> tuple[np.ndarray, bool]:
        """The readings (counts, biased) of the load at ``t_s``, and whether it saturates."""
        wrench = np.asarray(self.load(t_s), dtype=float)
        saturated = bool(np.any(np.abs(wrench) >= self._range))
        clipped = np.clip(wrench, -self._range, self._range)
        raw = np.clip(np.round(clipped / self._per_count), -INT32_MAX, INT32_MAX)
        return raw - self.bias_counts, saturated

    def serve(self, t_s: float) -> int:
        """Answer the requests waiting, then send the records due by ``t_s`` (simulated s) at
        the RDT rate; the number sent."""
        self._time_s = t_s
        self._answer(t_s)
        sent = 0
        period = 1.0 / self.params.rdt_rate_hz
        sample = None
        while self._client is not None and self._due <= t_s + 1e-12:
            self._ft_seq = (self._ft_seq + 1) & 0xFFFFFFFF
            if not self.stalled:
                sample = sample or self.counts(t_s)
                sent += self._send_record(sample)
            self._due += period
        return sent

    def reset(self) -> None:
        """A power cycle: the stream stops and the bias is gone (the sample counter goes on)."""
        self._client = None
        self.bias_counts = np.zeros(6)

    def _answer(self, t_s: float) -> None:
        for _ in range(64):
            try:
                data, sender = self.sock.recvfrom(64)
            except (BlockingIOError, InterruptedError):
                return
            self.requests += 1
            if len(data) != REQUEST.size or REQUEST.unpack(data)[0] != HEADER:
                self.bad_requests += 1
                continue
            _, command, count = REQUEST.unpack(data)
            if command == START_REALTIME:
                self._client, self._remaining = sender, count
                self._rdt_seq, self._due = 0, t_s
            elif command == STOP:
                self._client = None
            elif command == BIAS:
                counts, _ = self.counts(t_s)
                self.bias_counts = self.bias_counts + counts
            else:
                self.bad_requests += 1

    def _send_record(self, sample: tuple[np.ndarray, bool]) -> int:
        counts, saturated = sample
        status = self.status_word | ((STATUS_ERROR | SATURATION_BIT) if saturated else 0)
        self._rdt_seq = (self._rdt_seq + 1) & 0xFFFFFFFF
        record = RECORD.pack(self._rdt_seq, self._ft_seq, status,
                             *(int(c) for c in np.clip(counts, -INT32_MAX, INT32_MAX)))
        with contextlib.suppress(OSError):
            self.sock.sendto(record, self._client)
        self.records_sent += 1
        if self._remaining:
            self._remaining -= 1
            if not self._remaining:
                self._client = None
        return 1

    def start(self, step_hz: float = 1000.0, clock: Callable[[], float] = time.monotonic
              ) -> None:
        """Serve in real time from a thread, ``step_hz`` times a second (each step sends the
        records due at the RDT rate)."""
        self._stop.clear()
        counters = PaceCounters()
        dt = 1.0 / step_hz
        self._thread = threading.Thread(
            target=run_paced, args=(self.serve, dt, math.inf, self._stop, clock, 0.05, counters),
            name="netft-box", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the thread and the web server and close the socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
        self.sock.close()

    def __enter__(self) -> NetFtBox:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
