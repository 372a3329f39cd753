"""Wire endpoints of the simulated joystick firmware: where its frames go in and out.

- :class:`MemoryEndpoint`: an in-process memory wire (no copies): the simulated joystick in
  the master's own process, the loop's tests and benchmarks.
- :class:`VirtualCanEndpoint`: a python-can ``virtual`` bus in this process;
  :class:`UdpLoopbackEndpoint`: a CAN-FD bus between processes of this host (moteus across
  processes: slcan carries no FD frames).

A remote (RTR) frame reaches the firmware with :data:`~firmware_iface.device.REMOTE` as its
payload (the ODrive double answers it).
- :class:`PtyPort`: a pseudo-terminal in raw mode behind a stable symlink; on a simulated
  disconnect the master side closes (the reader gets EIO) and the symlink goes away, and on
  reconnect a new pty is made and the symlink re-pointed atomically.
- :class:`SerialPtyEndpoint`: the serial protocol (COBS + CRC-16 frames) on a :class:`PtyPort`.
- :class:`SlcanPtyEndpoint`: an slcan (Lawicel ASCII) USB-CAN adapter emulation on a
  :class:`PtyPort`, which python-can's own ``slcan`` interface opens.

Every endpoint applies the wire faults (:class:`~sim_device.faults.WireFaults`) to both
directions, with the corruption proper to its wire. Nothing here blocks.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
import tempfile
import tty
from abc import ABC, abstractmethod
from collections.abc import Iterable
from pathlib import Path

import can

from firmware_iface import memory_link
from firmware_iface.device import REMOTE
from firmware_iface.serial_protocol import MAX_BUFFER, Deframer, encode_frame
from sim_device.faults import WireFaults, flip_bit, garble_slcan_line, truncate_frame
from sim_device.params import FaultParams

Frame = tuple[int, bytes]
_TX, _RX = 1, 2
_OUT_CAP = 2048
SLCAN_BITRATES = {"S0": 10000, "S1": 20000, "S2": 50000, "S3": 100000, "S4": 125000,
                  "S5": 250000, "S6": 500000, "S7": 750000, "S8": 1000000, "S9": 83300}
SLCAN_VERSION = b"V0101\r"
SLCAN_SERIAL = b"NSIM1\r"
_OK, _ERR = b"\r", b"\a"


class Endpoint(ABC):
    """One wire of the firmware: frames in and out, never blocking."""

    path: str = ""

    @property
    @abstractmethod
    def is_open(self) -> bool:
        """True while the wire is up (not disconnected)."""

    @abstractmethod
    def open(self) -> None:
        """Bring the wire up (again, after a disconnect)."""

    @abstractmethod
    def close(self) -> None:
        """Take the wire down; safe to call twice."""

    @abstractmethod
    def receive(self, now_s: float) -> list[Frame]:
        """Frames that arrived for the firmware by ``now_s`` (firmware clock, s)."""

    @abstractmethod
    def send(self, now_s: float, frames: Iterable[Frame]) -> None:
        """Put the firmware's frames on the wire (or drop them when nobody listens)."""

    def take_bad(self) -> int:
        """Frames the wire rejected before decoding since the last call (CRC, syntax)."""
        return 0

    def __enter__(self) -> Endpoint:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _frame_key(frame: Frame) -> int:
    return frame[0]


class _ChannelEndpoint(Endpoint):
    """Common part of the in-process endpoints on a named ``channel``, whose frames go over
    whole: a corrupted frame arrives truncated."""

    def __init__(self, channel: str, faults: FaultParams | None = None) -> None:
        self.channel = channel
        self.path = channel
        params = faults or FaultParams()
        self.tx_faults: WireFaults[Frame] = WireFaults(params, truncate_frame, _TX, _frame_key)
        self.rx_faults: WireFaults[Frame] = WireFaults(params, truncate_frame, _RX, _frame_key)

    def _clear_faults(self) -> None:
        """Forget the frames in flight in both directions (the wire went down)."""
        self.tx_faults.clear()
        self.rx_faults.clear()


class CanBusEndpoint(_ChannelEndpoint):
    """The firmware on a python-can bus (``interface``, ``channel``, ``options`` for
    ``can.Bus``); a corrupted frame arrives truncated. Frames with an id above 0x7FF go out
    extended and those longer than 8 bytes as CAN-FD with bit-rate switching (moteus)."""

    interface = "virtual"

    def __init__(self, channel: str, faults: FaultParams | None = None,
                 options: dict | None = None) -> None:
        super().__init__(channel, faults)
        self.options = dict(options or {})
        self._bus: can.BusABC | None = None

    @property
    def is_open(self) -> bool:
        return self._bus is not None

    def open(self) -> None:
        if self._bus is None:
            self._bus = can.Bus(interface=self.interface, channel=self.channel,
                                receive_own_messages=False, **self.options)

    def close(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            bus.shutdown()
        self._clear_faults()

    def receive(self, now_s: float) -> list[Frame]:
        bus = self._bus
        if bus is None:
            return []
        frames = []
        while (msg := bus.recv(0.0)) is not None:
            if msg.is_remote_frame:
                frames.append((msg.arbitration_id, REMOTE))
            elif not msg.is_error_frame:
                frames.append((msg.arbitration_id, bytes(msg.data)))
        return self.rx_faults.apply(now_s, frames)

    def send(self, now_s: float, frames: Iterable[Frame]) -> None:
        bus = self._bus
        if bus is None:
            return
        for can_id, data in self.tx_faults.apply(now_s, frames):
            fd = len(data) > 8
            bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=can_id > 0x7FF,
                                 is_fd=fd, bitrate_switch=fd))


class VirtualCanEndpoint(CanBusEndpoint):
    """The firmware on a python-can ``virtual`` bus ``channel`` (in this process; CAN-FD frames
    too)."""

    interface = "virtual"


class UdpLoopbackEndpoint(CanBusEndpoint):
    """The firmware on a CAN-FD bus between processes of this host (``udp_loopback``,
    ``firmware_iface.udp_loopback_bus``): multicast group ``channel``, UDP ``port``."""

    interface = "udp_loopback"

    def __init__(self, channel: str, port: int, faults: FaultParams | None = None) -> None:
        super().__init__(channel, faults, {"port": port, "fd": True})
        self.path = f"{channel}:{port}"


class MemoryEndpoint(_ChannelEndpoint):
    """The firmware on an in-process memory wire ``channel`` (``firmware_iface.memory_link``):
    frames handed over as they are, no copies; a corrupted frame arrives truncated."""

    def __init__(self, channel: str, faults: FaultParams | None = None) -> None:
        super().__init__(channel, faults)
        self._wire: memory_link.MemoryWire | None = None

    @property
    def is_open(self) -> bool:
        return self._wire is not None

    def open(self) -> None:
        self._wire = memory_link.wire(self.channel)

    def close(self) -> None:
        self._wire = None
        self._clear_faults()

    def receive(self, now_s: float) -> list[Frame]:
        w = self._wire
        if w is None:
            return []
        return self.rx_faults.apply(now_s, memory_link.drain(w.to_device))

    def send(self, now_s: float, frames: Iterable[Frame]) -> None:
        w = self._wire
        if w is None:
            return
        w.to_master.extend(self.tx_faults.apply(now_s, frames))


class PtyPort:
    """A raw-mode pseudo-terminal reached through a symlink that stays put across
    disconnects (``link_path``, or ``tty`` in a new temporary directory)."""

    def __init__(self, link_path: str | os.PathLike | None = None) -> None:
        self._tmpdir: str | None = None
        if link_path is None:
            self._tmpdir = tempfile.mkdtemp(prefix="haptic-joystick-")
            link_path = os.path.join(self._tmpdir, "tty")
        link = Path(link_path)
        if link.exists() and not link.is_symlink():
            raise FileExistsError(f"{link} exists and is not a symlink")
        self.path = str(link)
        self.slave_name = ""
        self.client = False
        self.client_sessions = 0
        self.dropped_bytes = 0
        self._fd: int | None = None
        self._out = bytearray()

    @property
    def is_open(self) -> bool:
        """True while the pty exists."""
        return self._fd is not None

    def open(self) -> None:
        """Make a new pty in raw mode and point the symlink at its slave, atomically."""
        if self._fd is not None:
            return
        master, slave = os.openpty()
        try:
            tty.setraw(slave)
            name = os.ttyname(slave)
        finally:
            os.close(slave)
        fcntl.fcntl(master, fcntl.F_SETFL, fcntl.fcntl(master, fcntl.F_GETFL) | os.O_NONBLOCK)
        tmp = f"{self.path}.{os.getpid()}.tmp"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        os.symlink(name, tmp)
        os.replace(tmp, self.path)
        self._fd, self.slave_name, self.client = master, name, False

    def close(self) -> None:
        """Close the pty (a client on it gets EIO) and remove the symlink."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)
        with contextlib.suppress(FileNotFoundError):
            if os.path.islink(self.path):
                os.unlink(self.path)
        self._out.clear()
        self.client = False

    def cleanup(self) -> None:
        """Close and remove the temporary directory made for the symlink, if any."""
        self.close()
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None

    def read(self) -> bytes:
        """What the client wrote (b"" when nothing or no client); updates ``client``."""
        fd = self._fd
        if fd is None:
            return b""
        try:
            data = os.read(fd, 65536)
        except BlockingIOError:
            data = b""
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            if self.client:
                self._out.clear()
            self.client = False
            return b""
        if not self.client:
            self.client = True
            self.client_sessions += 1
        return data

    def write(self, data: bytes) -> None:
        """Queue ``data`` for the client and write what the pty takes now; dropped whole when no
        client is there or the backlog is full (the client stopped reading)."""
        fd = self._fd
        if fd is None or not self.client:
            self.dropped_bytes += len(data)
            return
        if len(self._out) + len(data) > _OUT_CAP:
            self.dropped_bytes += len(data)
        else:
            self._out += data
        if not self._out:
            return
        try:
            n = os.write(fd, self._out)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            self._out.clear()
            self.client = False
            return
        del self._out[:n]


class _PtyEndpoint(Endpoint):
    """Common part of the endpoints on a :class:`PtyPort`."""

    def __init__(self, port: PtyPort) -> None:
        self.port = port
        self.path = port.path
        self._bad = 0

    @property
    def is_open(self) -> bool:
        return self.port.is_open

    def open(self) -> None:
        self.port.open()

    def close(self) -> None:
        self.port.close()
        self._reset()

    def take_bad(self) -> int:
        bad, self._bad = self._bad, 0
        return bad

    def _reset(self) -> None:
        """Forget the state of a session (partial input, frames in flight)."""


class SerialPtyEndpoint(_PtyEndpoint):
    """The serial protocol on a pty: COBS frames with CRC-16 each way; a corrupted frame has
    one flipped bit (the CRC catches it)."""

    def __init__(self, port: PtyPort, faults: FaultParams | None = None) -> None:
        super().__init__(port)
        params = faults or FaultParams()
        self.tx_faults: WireFaults[bytes] = WireFaults(params, flip_bit, _TX)
        self.rx_faults: WireFaults[bytes] = WireFaults(params, flip_bit, _RX)
        self._deframer = Deframer()
        self._rx_buf = bytearray()
        self._bad_seen = 0
        self._had_client = False

    def _reset(self) -> None:
        self._deframer = Deframer()
        self._bad_seen = 0
        self._rx_buf.clear()
        self.tx_faults.clear()
        self.rx_faults.clear()

    def receive(self, now_s: float) -> list[Frame]:
        data = self.port.read()
        if self._had_client and not self.port.client:
            self._reset()
        self._had_client = self.port.client
        units: list[bytes] = []
        if data:
            self._rx_buf += data
            start = 0
            while (end := self._rx_buf.find(0, start)) >= 0:
                units.append(bytes(self._rx_buf[start : end + 1]))
                start = end + 1
            del self._rx_buf[:start]
            if len(self._rx_buf) > MAX_BUFFER:
                self._rx_buf.clear()
                self._bad += 1
        units = self.rx_faults.apply(now_s, units)
        if not units:
            return []
        frames = list(self._deframer.feed(b"".join(units)))
        bad = self._deframer.bad
        self._bad += bad - self._bad_seen
        self._bad_seen = bad
        return frames

    def send(self, now_s: float, frames: Iterable[Frame]) -> None:
        if not self.port.client:
            return
        units = self.tx_faults.apply(now_s, [encode_frame(i, d) for i, d in frames])
        if units:
            self.port.write(b"".join(units))


class SlcanPtyEndpoint(_PtyEndpoint):
    """An slcan adapter on a pty, on a CAN bus at ``bitrate`` with the firmware: answers the
    Lawicel commands python-can sends (``C``, ``S0``-``S8``, ``O``, ``L``, ``V``, ``N``, ``F``,
    ...) with CR (ok) or BEL (error), and carries ``tIIIL<hex>`` frame lines both ways while the
    channel is open at the bus's bitrate. A corrupted frame's line is cut short."""

    def __init__(self, port: PtyPort, faults: FaultParams | None = None,
                 bitrate: int = 1000000) -> None:
        super().__init__(port)
        params = faults or FaultParams()
        self.tx_faults: WireFaults[bytes] = WireFaults(params, garble_slcan_line, _TX)
        self.rx_faults: WireFaults[bytes] = WireFaults(params, garble_slcan_line, _RX)
        self.bus_bitrate = bitrate
        self.bitrate: int | None = None
        self.channel_open = False
        self.listen_only = False
        self.commands: list[str] = []
        self._line = bytearray()
        self._had_client = False

    def _reset(self) -> None:
        self.channel_open = False
        self.listen_only = False
        self.bitrate = None
        self._line.clear()
        self.tx_faults.clear()
        self.rx_faults.clear()

    @property
    def flowing(self) -> bool:
        """True when frames pass: channel open at the bus's bitrate."""
        return self.channel_open and self.bitrate in (None, self.bus_bitrate)

    def receive(self, now_s: float) -> list[Frame]:
        data = self.port.read()
        if self._had_client and not self.port.client:
            self._reset()
        self._had_client = self.port.client
        frame_lines: list[bytes] = []
        replies = bytearray()
        if data:
            self._line += data
            while (end := self._line.find(b"\r")) >= 0:
                line = bytes(self._line[:end]).strip(b"\n")
                del self._line[: end + 1]
                if line[:1] in (b"t", b"T", b"r", b"R"):
                    if self.flowing and not self.listen_only:
                        frame_lines.append(line + b"\r")
                    else:
                        replies += _ERR
                else:
                    replies += self._command(line)
            if len(self._line) > MAX_BUFFER:
                self._line.clear()
                self._bad += 1
        if replies:
            self.port.write(bytes(replies))
        frames = []
        for line in self.rx_faults.apply(now_s, frame_lines):
            frame = parse_slcan_line(line)
            if frame is None:
                self._bad += 1
            else:
                frames.append((frame[0], REMOTE if frame[1] is None else frame[1]))
        return frames

    def _command(self, line: bytes) -> bytes:
        text = line.decode("ascii", errors="replace")
        self.commands.append(text)
        if text == "":
            return _OK
        op = text[0]
        if op == "C":
            self.channel_open = False
            return _OK
        if op in ("O", "L"):
            self.channel_open, self.listen_only = True, op == "L"
            return _OK
        if op == "S":
            if text not in SLCAN_BITRATES or self.channel_open:
                return _ERR
            self.bitrate = SLCAN_BITRATES[text]
            return _OK
        if op == "s":
            if self.channel_open:
                return _ERR
            self.bitrate = None
            return _OK
        if op == "V":
            return SLCAN_VERSION
        if op == "N":
            return SLCAN_SERIAL
        if op == "F":
            return b"F00\r"
        if op in ("Z", "M", "m", "X", "Q", "W"):
            return _OK
        return _ERR

    def send(self, now_s: float, frames: Iterable[Frame]) -> None:
        if not self.flowing:
            return
        lines = [slcan_line(i, d) for i, d in frames]
        units = self.tx_faults.apply(now_s, lines)
        if units:
            self.port.write(b"".join(units))


def slcan_line(can_id: int, data: bytes) -> bytes:
    """The slcan line of a classic CAN frame: ``tIIIL<hex>\\r`` (``TIIIIIIIIL...`` extended)."""
    if can_id > 0x7FF:
        return f"T{can_id:08X}{len(data)}{data.hex().upper()}\r".encode()
    return f"t{can_id:03X}{len(data)}{data.hex().upper()}\r".encode()


def parse_slcan_line(line: bytes) -> tuple[int, bytes | None] | None:
    """(CAN id, payload) of an slcan frame line (payload None for a remote frame); None when
    the line is malformed."""
    text = line.rstrip(b"\r").decode("ascii", errors="replace")
    if not text:
        return None
    op = text[0]
    width = 3 if op in "tr" else 8 if op in "TR" else 0
    if not width or len(text) < width + 2 or not text[width + 1].isdigit():
        return None
    try:
        can_id = int(text[1 : width + 1], 16)
        dlc = int(text[width + 1])
        if dlc > 8:
            return None
        if op in "rR":
            return can_id, None
        hexdata = text[width + 2 :]
        if len(hexdata) != 2 * dlc:
            return None
        return can_id, bytes.fromhex(hexdata)
    except ValueError:
        return None
