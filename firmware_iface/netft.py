"""The ATI Net F/T force/torque sensor over RDT (Raw Data Transfer, UDP port 49152), and the
force-sensor interface the joint device reads (SPEC §11).

**The wire** (ATI, *Net F/T Installation and Operation Manual*, document 9620-05-NET FT, section
"UDP Interface Using RDT"; the same layout in ATI's own Java demo ``NetFTRDTPacket.java`` and
in ROS's ``netft_rdt_driver``), every field big-endian:

- request, 8 bytes: ``uint16 command_header = 0x1234``, ``uint16 command``, ``uint32
  sample_count`` (0: stream until stopped). Commands: 0x0000 stop streaming, 0x0002 start
  high-speed real-time streaming, 0x0003 start high-speed buffered streaming, 0x0004 start
  multi-unit streaming, 0x0041 reset threshold latch, 0x0042 set software bias.
- record, 36 bytes: ``uint32 rdt_sequence`` (one per record sent, from 1 at each start),
  ``uint32 ft_sequence`` (the box's internal sample counter), ``uint32 status``, then ``int32
  Fx, Fy, Fz, Tx, Ty, Tz`` in counts. Real-time mode sends one record a datagram, buffered mode
  several (a datagram of ``36 n`` bytes); both are read here.
- Counts become units by the active configuration's counts per force and per torque
  (``cfgcpf``, ``cfgcpt``) in its units (``scfgfu``, ``scfgtu``), which the box serves in
  ``http://<box>/netftapi2.xml``; :func:`calibration_from_xml` reads them.

**Status.** A nonzero status word is a fault of the sensor; bit 31 is ATI's error summary. The
word is kept whole (``ForceReading.status``) for the user to look up in the manual's table: the
manual's bit table was not available to us, so no other bit is decoded here.

**Faults** (:class:`SensorFault`, the joint device's forces off and zero set point): no record
for ``silence_s`` (the stream is also restarted every ``restart_s`` while silent), a nonzero
status, or a reading at or beyond the sensor's calibrated range (saturation). Each clears by
itself once the condition does.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import math
import socket
import struct
import time
import urllib.request
import xml.etree.ElementTree as ET
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from ebsm.params import non_negative, param, positive

RDT_PORT = 49152
RDT_HEADER = 0x1234
STOP_STREAMING = 0x0000
START_REALTIME = 0x0002
START_BUFFERED = 0x0003
START_MULTI_UNIT = 0x0004
RESET_THRESHOLD_LATCH = 0x0041
SET_SOFTWARE_BIAS = 0x0042
STATUS_ERROR = 1 << 31
"""Bit 31 of the status word: ATI's error summary."""
REQUEST = struct.Struct(">HHI")
RECORD = struct.Struct(">III6i")
MAX_DATAGRAMS_PER_POLL = 256
MAX_DATAGRAM = 1500

FORCE_UNITS_N = {"N": 1.0, "kN": 1000.0, "lbf": 4.4482216152605, "klbf": 4448.2216152605,
                 "kgf": 9.80665, "gf": 0.00980665}
"""Newtons per one of each force unit the Net F/T reports (``scfgfu``)."""
TORQUE_UNITS_NM = {"N-m": 1.0, "N-mm": 0.001, "N-cm": 0.01, "kN-m": 1000.0,
                   "lbf-in": 0.1129848290276167, "lbf-ft": 1.3558179483314004,
                   "klbf-in": 112.9848290276167, "kgf-cm": 0.0980665, "gf-cm": 9.80665e-5}
"""Newton metres per one of each torque unit (``scfgtu``)."""


class RdtError(ValueError):
    """Bytes that are not RDT (wrong length)."""


def rdt_request(command: int, sample_count: int = 0) -> bytes:
    """The 8-byte RDT request for ``command`` (``sample_count`` 0: until stopped)."""
    return REQUEST.pack(RDT_HEADER, command, sample_count)


class RdtRecord(NamedTuple):
    """One RDT record as sent: sequence numbers, status word, and the six readings in counts."""

    rdt_sequence: int
    ft_sequence: int
    status: int
    counts: tuple[int, int, int, int, int, int]


def parse_records(datagram: bytes) -> list[RdtRecord]:
    """The records of one datagram (36 bytes each); :class:`RdtError` for any other length."""
    if not datagram or len(datagram) % RECORD.size:
        raise RdtError(f"an RDT datagram is a multiple of {RECORD.size} bytes, got "
                       f"{len(datagram)}")
    out = []
    for offset in range(0, len(datagram), RECORD.size):
        rdt, ft, status, *counts = RECORD.unpack_from(datagram, offset)
        out.append(RdtRecord(rdt, ft, status, tuple(counts)))
    return out


def sequence_gap(last: int | None, new: int) -> int:
    """How far ``new`` is past ``last`` on a 32-bit sequence (1: the next one; <= 0: old)."""
    if last is None:
        return 1
    d = (new - last) & 0xFFFFFFFF
    return d - (1 << 32) if d >= 1 << 31 else d


@dataclasses.dataclass(frozen=True)
class Calibration:
    """Counts per force unit and per torque unit, and those units as the box names them."""

    counts_per_force: float
    counts_per_torque: float
    force_unit: str = "N"
    torque_unit: str = "N-m"

    def __post_init__(self) -> None:
        if not (self.counts_per_force > 0 and self.counts_per_torque > 0):
            raise ValueError(f"Net F/T counts per force and torque must be > 0, got "
                             f"{self.counts_per_force} and {self.counts_per_torque}")
        if self.force_unit not in FORCE_UNITS_N:
            raise ValueError(f"Net F/T force unit must be one of {', '.join(FORCE_UNITS_N)}, "
                             f"got {self.force_unit!r}")
        if self.torque_unit not in TORQUE_UNITS_NM:
            raise ValueError(f"Net F/T torque unit must be one of {', '.join(TORQUE_UNITS_NM)}, "
                             f"got {self.torque_unit!r}")

    def si_per_count(self) -> np.ndarray:
        """N per count (three forces) and N m per count (three torques)."""
        f = FORCE_UNITS_N[self.force_unit] / self.counts_per_force
        t = TORQUE_UNITS_NM[self.torque_unit] / self.counts_per_torque
        return np.array([f, f, f, t, t, t])


def calibration_from_xml(text: str | bytes) -> Calibration:
    """The active configuration's scaling from the box's ``netftapi2.xml`` (``cfgcpf``,
    ``cfgcpt``, ``scfgfu``, ``scfgtu``); ValueError naming what is missing or bad."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ValueError(f"netftapi2.xml is not XML: {exc}") from None
    fields = {}
    for tag in ("cfgcpf", "cfgcpt", "scfgfu", "scfgtu"):
        node = root.find(tag)
        if node is None or not (node.text or "").strip():
            raise ValueError(f"netftapi2.xml has no {tag}")
        fields[tag] = node.text.strip()
    try:
        cpf, cpt = float(fields["cfgcpf"]), float(fields["cfgcpt"])
    except ValueError:
        raise ValueError(f"netftapi2.xml cfgcpf and cfgcpt must be numbers, got "
                         f"{fields['cfgcpf']!r} and {fields['cfgcpt']!r}") from None
    return Calibration(cpf, cpt, fields["scfgfu"], fields["scfgtu"])


def fetch_calibration(address: str, http_port: int = 80, timeout_s: float = 2.0) -> Calibration:
    """The box's active scaling over HTTP (blocks up to ``timeout_s``: call it when opening)."""
    url = f"http://{address}:{http_port}/netftapi2.xml"
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as reply:
            return calibration_from_xml(reply.read())
    except OSError as exc:
        raise ValueError(f"cannot read {url}: {exc}") from None


def rotation_from_rpy_deg(rpy_deg: tuple[float, float, float] | list[float]) -> np.ndarray:
    """The rotation (3x3) of roll, pitch, yaw in degrees about x, y, z: ``Rz Ry Rx``."""
    r, p, y = np.radians(np.asarray(rpy_deg, dtype=float))
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


@dataclasses.dataclass(frozen=True)
class SensorMount:
    """Where the sensor sits on the handle: ``rotation`` takes sensor-frame vectors to the handle
    frame, ``offset_m`` is the sensor's origin in the handle frame (m)."""

    rotation: np.ndarray
    offset_m: np.ndarray

    def wrench_in_handle(self, wrench_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Force (N) and torque (N m, about the handle's origin) in the handle frame of a
        sensor-frame wrench ``[Fx, Fy, Fz, Tx, Ty, Tz]``: forces rotate, and the torque picks
        up ``offset x force``."""
        force = self.rotation @ wrench_s[:3]
        return force, self.rotation @ wrench_s[3:] + np.cross(self.offset_m, force)


class SensorFault(enum.IntFlag):
    """Why a force reading cannot be trusted now (0: it can)."""

    SILENT = 1
    """No record for longer than ``silence_s``."""
    STATUS = 2
    """The box reports a nonzero status word (bit 31: its error summary)."""
    SATURATED = 4
    """A reading at or beyond the sensor's calibrated range."""


class ForceReading(NamedTuple):
    """The newest reading in the handle frame: force (N), torque (N m), the fault holding at
    the last poll, the raw status word, the box's sample counter and when it arrived
    (``received_s``, the caller's monotonic clock)."""

    force_n: tuple[float, float, float]
    torque_nm: tuple[float, float, float]
    fault: SensorFault
    status: int
    ft_sequence: int
    received_s: float


class ForceSensor(ABC):
    """A force/torque sensor read without blocking (``open`` and ``close`` may block)."""

    @abstractmethod
    def open(self) -> None:
        """Reach the sensor and start its stream; raises when it cannot."""

    @abstractmethod
    def close(self) -> None:
        """Stop the stream and let go of the sensor; safe to call twice."""

    @abstractmethod
    def bias(self) -> None:
        """Take the present load as zero (the handle at rest, nobody touching it)."""

    @abstractmethod
    def poll(self, now_s: float) -> ForceReading | None:
        """Drain what has arrived and judge the sensor at ``now_s``; the newest reading (None
        before the first)."""

    @property
    @abstractmethod
    def fault(self) -> SensorFault:
        """The fault at the last ``poll`` (0: the reading can be used)."""


@dataclasses.dataclass(frozen=True)
class NetFtParams:
    """An ATI Net F/T box (``[device.netft]``)."""

    address: str = param("192.168.1.1", "the Net F/T box's IP address")
    port: int = param(RDT_PORT, "its RDT port (UDP)")
    http_port: int = param(80, "its web server's port, for netftapi2.xml")
    calibration: str = param(
        "config", 'where counts per unit come from: "config" (the two keys below, counts per N '
        'and per N m) | "box" (cfgcpf and cfgcpt of the box\'s netftapi2.xml, read at open)',
        choices=("config", "box"))
    counts_per_force: float = param(1000000.0, "counts per N (the box's cfgcpf)", positive)
    counts_per_torque: float = param(1000000.0, "counts per N m (the box's cfgcpt)", positive)
    rotation_rpy_deg: list = param([0.0, 0.0, 0.0], "deg: the sensor frame's roll, pitch, yaw "
                                   "in the handle frame (z-y-x)", kind="vector")
    offset_m: list = param([0.0, 0.0, 0.0], "m: the sensor's origin in the handle frame",
                           kind="vector")
    force_range_n: list = param([0.0, 0.0, 0.0], "N: the calibrated range of Fx, Fy, Fz "
                                "(0: not checked); a reading at it is saturated", kind="vector")
    torque_range_nm: list = param([0.0, 0.0, 0.0], "N m: the calibrated range of Tx, Ty, Tz "
                                  "(0: not checked)", kind="vector")
    silence_s: float = param(0.005, "s without a record before the sensor counts as silent",
                             positive)
    restart_s: float = param(0.5, "s between start requests while the sensor is silent",
                             positive)
    bias_on_open: bool = param(True, "take the load at open as zero (software bias)")
    http_timeout_s: float = param(2.0, "s to wait for netftapi2.xml at open", non_negative)

    def __post_init__(self) -> None:
        for key in ("rotation_rpy_deg", "offset_m", "force_range_n", "torque_range_nm"):
            value = getattr(self, key)
            if (not isinstance(value, list | tuple) or len(value) != 3
                    or not all(isinstance(v, int | float) and math.isfinite(v) for v in value)):
                raise ValueError(f"[device.netft] {key} must be 3 finite numbers, got {value!r}")
        for key in ("force_range_n", "torque_range_nm"):
            if any(v < 0 for v in getattr(self, key)):
                raise ValueError(f"[device.netft] {key} must be >= 0, got {getattr(self, key)}")
        for key in ("port", "http_port"):
            if not 0 < getattr(self, key) < 65536:
                raise ValueError(f"[device.netft] {key} must be 1..65535, got "
                                 f"{getattr(self, key)}")

    def mount(self) -> SensorMount:
        """The sensor's pose on the handle."""
        return SensorMount(rotation_from_rpy_deg(self.rotation_rpy_deg),
                           np.asarray(self.offset_m, dtype=float))


@dataclasses.dataclass
class NetFtHealth:
    """Counters of the RDT stream (``haptic device monitor``)."""

    datagrams: int = 0
    records: int = 0
    lost: int = 0
    reordered: int = 0
    bad_datagrams: int = 0
    status_records: int = 0
    saturated_records: int = 0
    silences: int = 0
    starts: int = 0


class NetFtSensor(ForceSensor):
    """An ATI Net F/T over RDT: real-time streaming at the box's RDT rate (up to 7 kHz), drained
    by :meth:`poll` without waiting, the newest record kept and turned to the handle frame."""

    def __init__(self, params: NetFtParams | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.params = params or NetFtParams()
        self.health = NetFtHealth()
        self.calibration: Calibration | None = None
        self._clock = clock
        self._mount = self.params.mount()
        self._sock: socket.socket | None = None
        self._scale = np.ones(6)
        self._range_counts = np.full(6, np.inf)
        self._last_seq: int | None = None
        self._last_rx: float | None = None
        self._last_start = 0.0
        self._newest: RdtRecord | None = None
        self._reading: ForceReading | None = None
        self._fault = SensorFault.SILENT

    def open(self) -> None:
        """Read the scaling (from config or the box), open the socket, start streaming, and
        bias when configured to; raises ValueError or OSError when it cannot."""
        p = self.params
        if p.calibration == "box":
            self.calibration = fetch_calibration(p.address, p.http_port, p.http_timeout_s)
        else:
            self.calibration = Calibration(p.counts_per_force, p.counts_per_torque)
        self._scale = self.calibration.si_per_count()
        ranges = np.array([*p.force_range_n, *p.torque_range_nm], dtype=float)
        self._range_counts = np.where(ranges > 0, ranges / self._scale, np.inf)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.connect((p.address, p.port))
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        self._sock = sock
        self._start(self._clock())
        if p.bias_on_open:
            self.bias()

    def close(self) -> None:
        """Ask the box to stop streaming and close the socket."""
        sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.send(rdt_request(STOP_STREAMING))
            sock.close()

    def __enter__(self) -> NetFtSensor:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def fileno(self) -> int:
        """The socket's descriptor (for ``select``); -1 when closed."""
        return self._sock.fileno() if self._sock is not None else -1

    def bias(self) -> None:
        """Software bias: the box subtracts the present load from what it sends from now on."""
        self._request(SET_SOFTWARE_BIAS)

    def _start(self, now: float) -> None:
        self._request(START_REALTIME)
        self._last_start = now
        self._last_seq = None
        self.health.starts += 1

    def _request(self, command: int) -> None:
        sock = self._sock
        if sock is not None:
            with contextlib.suppress(OSError):  # a lost request is retried while silent
                sock.send(rdt_request(command))

    def poll(self, now_s: float | None = None) -> ForceReading | None:
        """Drain the socket, keep the newest record, and judge the sensor at ``now_s``."""
        now = self._clock() if now_s is None else now_s
        fresh = self._drain(now)
        silent = self._last_rx is None or now - self._last_rx > self.params.silence_s
        if silent and not self._fault & SensorFault.SILENT:
            self.health.silences += 1
        if silent and now - self._last_start > self.params.restart_s:
            self._start(now)
        fault = SensorFault.SILENT if silent else SensorFault(0)
        if fresh and self._newest is not None:
            self._reading = self._read(self._newest, now, fault)
        elif self._reading is not None:
            base = self._reading.fault & ~SensorFault.SILENT
            self._reading = self._reading._replace(fault=base | fault)
        self._fault = self._reading.fault if self._reading is not None else fault
        return self._reading

    def _drain(self, now: float) -> bool:
        """Take every datagram waiting; True when a newer record than the last arrived."""
        sock = self._sock
        fresh = False
        if sock is None:
            return False
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                datagram = sock.recv(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ICMP port unreachable: nobody at the box's port (yet)
                continue
            self.health.datagrams += 1
            try:
                records = parse_records(datagram)
            except RdtError:
                self.health.bad_datagrams += 1
                continue
            for record in records:
                fresh |= self._take(record)
        if fresh:
            self._last_rx = now
        return fresh

    def _take(self, record: RdtRecord) -> bool:
        gap = sequence_gap(self._last_seq, record.rdt_sequence)
        if gap <= 0:
            self.health.reordered += 1
            return False
        self.health.lost += gap - 1
        self.health.records += 1
        self._last_seq = record.rdt_sequence
        self._newest = record
        return True

    def _read(self, record: RdtRecord, now: float, fault: SensorFault) -> ForceReading:
        """The record in the handle frame, with its status and saturation faults."""
        counts = np.asarray(record.counts, dtype=float)
        if record.status:
            fault |= SensorFault.STATUS
            self.health.status_records += 1
        if np.any(np.abs(counts) >= self._range_counts):
            fault |= SensorFault.SATURATED
            self.health.saturated_records += 1
        force, torque = self._mount.wrench_in_handle(counts * self._scale)
        return ForceReading(tuple(force.tolist()), tuple(torque.tolist()), fault, record.status,
                            record.ft_sequence, now)

    @property
    def fault(self) -> SensorFault:
        """The fault at the last :meth:`poll`."""
        return self._fault
