"""The vehicle-link benchmark (SPEC §8 ``link``): zenoh put-to-callback latency on loopback
beside a raw UDP loopback baseline, measured side by side in one run, and the cost of the
set point codec.

Two zenoh sessions live in this process (peer mode, multicast scouting off, one listening on a
free ``tcp/127.0.0.1`` port, the other connecting to it), with publishers declared as the link
declares them (express, priority REAL_TIME, congestion DROP). The set point goes from the
connecting session (the master) to the listening one, the 1081-beam scan the other way (as the
vehicle sends it). The baseline is two UDP sockets on 127.0.0.1 and a receiver thread blocking
in ``recvfrom``. All four series carry the same wire bytes and are interleaved message by
message, one put every :data:`PERIOD_S`, so they share the machine's state and each message
meets an idle link: this measures latency, not queueing. Each put is stamped with
``perf_counter_ns`` just before it leaves (kept by sequence number; the sequence travels in the
message header) and each arrival as the callback (or ``recvfrom``) returns.
"""

from __future__ import annotations

import contextlib
import math
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import zenoh

from bench.timing import FULL, QUICK, TINY, percentiles_us, quiet_gc, size, time_calls_ns
from ebsm.geometry import ScanGrid
from ebsm.scan import Scan
from firmware_iface.vehicle_messages import (
    HEADER,
    Kind,
    ScanMessage,
    SetpointMessage,
    decode,
    encode_scan,
    encode_setpoint,
)
from firmware_iface.zenoh_session import LinkError, LinkParams, open_session

MESSAGES = {TINY: 50, QUICK: 1000, FULL: 10_000}
WARMUP = {TINY: 10, QUICK: 100, FULL: 300}
CODEC_REPEATS = {TINY: 200, QUICK: 5000, FULL: 20_000}
PERIOD_S = 0.002
TARGET_P99_US = 1000.0
SCAN_BEAMS = 1081
DRAIN_S = 0.5
CONNECT_TIMEOUT_S = 10.0
PROBE_PERIOD_S = 0.01
PORT_TRIES = 3
UDP_THREAD = "link-bench-udp"
_SEQ = struct.Struct("<I")
_SEQ_OFFSET = HEADER.size - _SEQ.size
_PROBE_SEQ = 0xFFFFFFFF
SERIES = ("zenoh_setpoint", "zenoh_scan", "udp_setpoint", "udp_scan")


def _setpoint_bytes() -> bytes:
    """A typical set point on the wire (52 bytes)."""
    return encode_setpoint(SetpointMessage(time.monotonic_ns(), 0, 7, (0.31, -0.12, 0.05),
                                           (0.42, -0.2, 0.05), 4))


def _scan_bytes() -> bytes:
    """A 1081-beam 270-degree scan on the wire (4372 bytes): a wall 1.2 m ahead."""
    grid = ScanGrid.from_fov(270.0, SCAN_BEAMS)
    c = np.cos(grid.azimuth_rad)
    r = np.where(c > 1e-9, 1.2 / np.where(c > 1e-9, c, 1.0), np.inf)
    scan = Scan(grid, r[None, :], 0.05, 30.0)
    return encode_scan(ScanMessage(time.monotonic_ns(), 0, scan))


def _seq_of(data: bytes) -> int:
    """The sequence number in a message header."""
    return _SEQ.unpack_from(data, _SEQ_OFFSET)[0]


class _Series:
    """One stream: its template bytes, send stamps by sequence number, and arrivals."""

    def __init__(self, name: str, template: bytes, total: int) -> None:
        self.name = name
        self.buf = bytearray(template)
        self.sent_ns = np.full(total, -1, dtype=np.int64)
        self.arrivals: list[tuple[int, int]] = []
        self.send: Callable[[bytes], object] = lambda data: None

    def payload(self, seq: int) -> bytes:
        _SEQ.pack_into(self.buf, _SEQ_OFFSET, seq)
        return bytes(self.buf)

    def put(self, seq: int) -> None:
        data = self.payload(seq)
        t = time.perf_counter_ns()
        self.send(data)
        self.sent_ns[seq] = t

    def arrived(self, t_ns: int, data: bytes) -> None:
        """Record an arrival (called on the receiving thread, arrival already stamped)."""
        self.arrivals.append((t_ns, _seq_of(data)))

    def latencies_ns(self, first: int) -> np.ndarray:
        """Put-to-arrival latencies of the messages from sequence ``first`` on."""
        out = [t - self.sent_ns[s] for t, s in list(self.arrivals)
               if first <= s < self.sent_ns.size and self.sent_ns[s] >= 0]
        return np.asarray(out, dtype=np.int64)

    def received(self, first: int) -> int:
        return sum(1 for _, s in list(self.arrivals) if first <= s < self.sent_ns.size)


def _free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def _zenoh_pair() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """(listening session, connecting session) on a free loopback port; both closed on exit."""
    with contextlib.ExitStack() as stack:
        for attempt in range(PORT_TRIES):
            endpoint = f"tcp/127.0.0.1:{_free_port()}"
            try:
                listener = stack.enter_context(
                    open_session(LinkParams(listen=endpoint, scouting=False)))
                break
            except LinkError:
                if attempt == PORT_TRIES - 1:
                    raise
        connector = stack.enter_context(open_session(LinkParams(connect=endpoint,
                                                                scouting=False)))
        yield listener, connector


def _zenoh_route(series: _Series, sender: zenoh.Session, receiver: zenoh.Session,
                 key: str, stack: contextlib.ExitStack) -> None:
    """Wire ``series`` through a publisher on ``sender`` and a callback subscriber on
    ``receiver``; both undeclared when ``stack`` closes (before the sessions)."""
    clock = time.perf_counter_ns

    def on_sample(sample: zenoh.Sample) -> None:
        t = clock()
        series.arrived(t, sample.payload.to_bytes())

    sub = receiver.declare_subscriber(key, on_sample)
    stack.callback(sub.undeclare)
    pub = sender.declare_publisher(key, express=True, priority=zenoh.Priority.REAL_TIME,
                                   congestion_control=zenoh.CongestionControl.DROP)
    stack.callback(pub.undeclare)
    series.send = pub.put


def _udp_receiver(sock: socket.socket, routes: dict[int, _Series]) -> None:
    """Block in ``recvfrom`` and record arrivals until an empty datagram says stop."""
    clock = time.perf_counter_ns
    while True:
        data, addr = sock.recvfrom(65536)
        t = clock()
        if not data:
            return
        series = routes.get(addr[1])
        if series is not None:
            series.arrived(t, data)


@contextlib.contextmanager
def _udp_routes(series: list[_Series]) -> Iterator[None]:
    """Wire each of ``series`` through its own sender socket to one receiver socket served by
    a thread; the thread is stopped and joined and every socket closed on exit."""
    socks: list[socket.socket] = []
    thread: threading.Thread | None = None
    try:
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        socks.append(rx)
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        rx.bind(("127.0.0.1", 0))
        dest = rx.getsockname()
        routes: dict[int, _Series] = {}
        for s in series:
            tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(tx)
            tx.bind(("127.0.0.1", 0))
            tx.connect(dest)
            routes[tx.getsockname()[1]] = s
            s.send = tx.send
        thread = threading.Thread(target=_udp_receiver, args=(rx, routes), name=UDP_THREAD,
                                  daemon=True)
        thread.start()
        yield
    finally:
        if thread is not None:
            with contextlib.suppress(OSError):
                socks[1].send(b"")
            thread.join(timeout=2.0)
        for s in socks:
            s.close()


def _wait_connected(series: list[_Series]) -> None:
    """Probe every series until one message of each has arrived (zenoh sessions need a moment
    to connect and learn the subscriptions); RuntimeError after :data:`CONNECT_TIMEOUT_S`."""
    deadline = time.monotonic() + CONNECT_TIMEOUT_S
    waiting = list(series)
    while waiting:
        if time.monotonic() > deadline:
            names = ", ".join(s.name for s in waiting)
            raise RuntimeError(f"link bench: no message arrived on {names} within "
                               f"{CONNECT_TIMEOUT_S:g} s")
        for s in waiting:
            s.send(s.payload(_PROBE_SEQ))
        time.sleep(PROBE_PERIOD_S)
        waiting = [s for s in waiting if not s.arrivals]


def _paced_puts(series: list[_Series], first: int, count: int) -> None:
    """Sequences ``first .. first+count-1`` on every series, interleaved, one put every
    :data:`PERIOD_S` (sleeping to absolute deadlines; no catch-up burst when late)."""
    next_t = time.perf_counter()
    for seq in range(first, first + count):
        for s in series:
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.perf_counter()
            s.put(seq)
            next_t += PERIOD_S


def _drain(series: list[_Series], total: int) -> None:
    """Wait (at most :data:`DRAIN_S`) for the last messages to arrive."""
    deadline = time.monotonic() + DRAIN_S
    while time.monotonic() < deadline:
        if all(s.received(0) >= total for s in series):
            return
        time.sleep(0.005)


def _stats(s: _Series, first: int, sent: int) -> dict:
    lat = s.latencies_ns(first)
    if lat.size == 0:
        stats = {"p50": math.nan, "p99": math.nan, "max": math.nan}
    else:
        stats = {**percentiles_us(lat), "max": float(lat.max()) / 1e3}
    return {**stats, "count": int(lat.size), "lost": sent - int(lat.size)}


def _codec_us(setpoint: bytes, scan: bytes, repeats: int) -> dict:
    """p50/p99 (us) of encoding and decoding one set point and one 1081-beam scan."""
    sp = decode(setpoint, Kind.SETPOINT)
    sc = decode(scan, Kind.SCAN)
    if not isinstance(sp, SetpointMessage) or not isinstance(sc, ScanMessage):
        raise RuntimeError("link bench: the benchmark messages do not decode")
    calls = {
        "encode_setpoint": lambda: encode_setpoint(sp),
        "decode_setpoint": lambda: decode(setpoint, Kind.SETPOINT),
        "encode_scan": lambda: encode_scan(sc),
        "decode_scan": lambda: decode(scan, Kind.SCAN),
    }
    scan_repeats = max(1, repeats // 10)
    return {name: percentiles_us(time_calls_ns(fn, scan_repeats if "scan" in name else repeats))
            for name, fn in calls.items()}


def link_benchmark(quick: bool) -> dict:
    """``link``: zenoh and raw UDP loopback latency side by side, and the codec's cost."""
    run = size(quick)
    n, warm = MESSAGES[run], WARMUP[run]
    total = warm + n
    setpoint, scan = _setpoint_bytes(), _scan_bytes()
    series = {
        "zenoh_setpoint": _Series("zenoh_setpoint", setpoint, total),
        "zenoh_scan": _Series("zenoh_scan", scan, total),
        "udp_setpoint": _Series("udp_setpoint", setpoint, total),
        "udp_scan": _Series("udp_scan", scan, total),
    }
    keys = LinkParams(vehicle="bench").keys
    all_series = [series[name] for name in SERIES]
    with _zenoh_pair() as (vehicle, master), contextlib.ExitStack() as routes:
        _zenoh_route(series["zenoh_setpoint"], master, vehicle, keys.setpoint, routes)
        _zenoh_route(series["zenoh_scan"], vehicle, master, keys.scan, routes)
        routes.enter_context(_udp_routes([series["udp_setpoint"], series["udp_scan"]]))
        _wait_connected(all_series)
        _paced_puts(all_series, 0, warm)
        with quiet_gc():
            _paced_puts(all_series, warm, n)
            _drain(all_series, total)
    out: dict = {name: _stats(series[name], warm, n) for name in SERIES}
    zs, us = out["zenoh_setpoint"], out["udp_setpoint"]
    zc, uc = out["zenoh_scan"], out["udp_scan"]
    out.update({
        "ratio_p50_setpoint": zs["p50"] / us["p50"] if us["p50"] else math.nan,
        "ratio_p50_scan": zc["p50"] / uc["p50"] if uc["p50"] else math.nan,
        "target_p99_us": TARGET_P99_US,
        "meets_target": bool(zs["p99"] <= TARGET_P99_US),
        "setpoint_bytes": len(setpoint),
        "scan_bytes": len(scan),
        "period_ms": PERIOD_S * 1e3,
        "warmup": warm,
        "endpoint": "tcp/127.0.0.1 (zenoh peer, express, REAL_TIME, DROP) vs UDP 127.0.0.1",
        "codec_us": _codec_us(setpoint, scan, CODEC_REPEATS[run]),
    })
    return out


def link_line(r: dict) -> str:
    """One line for the human-readable report."""
    zs, zc, us, uc = (r[k] for k in SERIES)
    codec = r["codec_us"]
    return (f"zenoh set point p50 {zs['p50']:.0f} p99 {zs['p99']:.0f} us "
            f"(UDP {us['p50']:.0f}/{us['p99']:.0f} us, ratio {r['ratio_p50_setpoint']:.1f}x), "
            f"scan p50 {zc['p50']:.0f} p99 {zc['p99']:.0f} us "
            f"(UDP {uc['p50']:.0f}/{uc['p99']:.0f} us); encode/decode set point "
            f"{codec['encode_setpoint']['p50']:.1f}/{codec['decode_setpoint']['p50']:.1f} us "
            f"(target p99 <= {r['target_p99_us']:g}: "
            f"{'met' if r['meets_target'] else 'MISSED'})")
