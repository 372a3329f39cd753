"""The ATI Net F/T force/torque sensor over RDT (Raw Data Transfer, UDP port 49152), a
:class:`~firmware_iface.joints.ForceSensor` the joint device reads (SPEC §11, ``[device]
force_sensor = "netft"`` and the ``netft_*`` keys).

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
for ``netft_silence_ms`` (the stream is also restarted every ``netft_restart_s`` while silent),
a nonzero status, or a reading at or beyond the sensor's calibrated range (saturation). Each
clears by itself once the condition does.
"""

from __future__ import annotations

import contextlib
import dataclasses
import socket
import struct
import time
import urllib.request
import xml.etree.ElementTree as ET
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from firmware_iface.joints import ForceReading, ForceSensor, SensorFault
from firmware_iface.params import DeviceParams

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
_SEQUENCE = struct.Struct(">I")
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


def sensor_mount(params: DeviceParams) -> SensorMount:
    """The sensor's pose on the handle (``[device] netft_rotation_rpy_deg``, ``netft_offset``)."""
    return SensorMount(rotation_from_rpy_deg(params.netft_rotation_rpy_deg),
                       np.asarray(params.netft_offset, dtype=float))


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
    """An ATI Net F/T over RDT (``[device] netft_*``): real-time streaming at the box's RDT rate
    (up to 7 kHz), drained by :meth:`poll` without waiting, the newest record kept and turned to
    the handle frame."""

    def __init__(self, params: DeviceParams | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.params = params or DeviceParams(force_sensor="netft")
        p = self.params
        self.silence_s = p.netft_silence_ms / 1000.0
        self.health = NetFtHealth()
        self.calibration: Calibration | None = None
        self.rate_hz = 0.0
        """Records per second over the last second (``haptic device monitor``)."""
        self._clock = clock
        self._mount = sensor_mount(p)
        self._window = (0.0, 0)
        self._sock: socket.socket | None = None
        self._scale = np.ones(6)
        self._range_counts = np.full(6, np.inf)
        self._last_seq: int | None = None
        self._last_rx: float | None = None
        self._last_start = 0.0
        self._newest_raw: tuple[bytes, int] | None = None
        self._reading: ForceReading | None = None
        self._fault = SensorFault.SILENT

    def open(self) -> None:
        """Read the scaling (from config or the box), open the socket, start streaming, and
        bias when configured to; raises ValueError or OSError when it cannot."""
        p = self.params
        if p.netft_calibration == "box":
            self.calibration = fetch_calibration(p.netft_address, p.netft_http_port,
                                                 p.netft_http_timeout_s)
        else:
            self.calibration = Calibration(p.netft_counts_per_force, p.netft_counts_per_torque)
        self._scale = self.calibration.si_per_count()
        ranges = np.array([*p.netft_force_range, *p.netft_torque_range], dtype=float)
        self._range_counts = np.where(ranges > 0, ranges / self._scale, np.inf)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.connect((p.netft_address, p.netft_port))
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        self._sock = sock
        now = self._clock()
        self._start(now)
        self._window = (now, self.health.records)
        if p.netft_bias_on_open:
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
        silent = self._last_rx is None or now - self._last_rx > self.silence_s
        if silent and not self._fault & SensorFault.SILENT:
            self.health.silences += 1
        if silent and now - self._last_start > self.params.netft_restart_s:
            self._start(now)
        since, records = self._window
        if now - since >= 1.0:
            self.rate_hz = (self.health.records - records) / (now - since)
            self._window = (now, self.health.records)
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
            size = len(datagram)
            if not size or size % RECORD.size:
                self.health.bad_datagrams += 1
                continue
            for offset in range(0, size, RECORD.size):
                fresh |= self._take(datagram, offset)
        if fresh:
            self._last_rx = now
        return fresh

    def _take(self, datagram: bytes, offset: int) -> bool:
        """Count the record at ``offset`` by its sequence number and keep it when it is the
        newest (only the newest is unpacked whole: at 7 kHz a tick sees seven)."""
        seq = _SEQUENCE.unpack_from(datagram, offset)[0]
        gap = sequence_gap(self._last_seq, seq)
        if gap <= 0:
            self.health.reordered += 1
            return False
        self.health.lost += gap - 1
        self.health.records += 1
        self._last_seq = seq
        self._newest_raw = (datagram, offset)
        return True

    @property
    def _newest(self) -> RdtRecord | None:
        """The newest record taken, unpacked."""
        raw = self._newest_raw
        if raw is None:
            return None
        rdt, ft, status, *counts = RECORD.unpack_from(*raw)
        return RdtRecord(rdt, ft, status, tuple(counts))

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

    def report(self) -> dict:
        """The stream's rate, counters, fault and newest reading (``haptic device monitor``)."""
        reading = self._reading
        return {"sensor": "netft", "address": f"{self.params.netft_address}:"
                f"{self.params.netft_port}", "rate_hz": self.rate_hz,
                "fault": self._fault.name or "", "fault_bits": int(self._fault),
                "force_n": None if reading is None else list(reading.force_n),
                "torque_nm": None if reading is None else list(reading.torque_nm),
                "status": None if reading is None else f"0x{reading.status:08X}",
                **dataclasses.asdict(self.health)}
