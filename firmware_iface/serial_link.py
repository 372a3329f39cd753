"""A :class:`FrameLink` over a serial port (pyserial): the COBS/CRC frames of ``serial_protocol``.

The port is opened with ``serial.serial_for_url(url, baudrate, timeout=0, write_timeout=0)``, so
``url`` may be a device path (``/dev/ttyACM0``, a pseudo-terminal) or any pyserial URL.
Reading takes whatever bytes have arrived and never waits. On a POSIX port pyserial's
``write_timeout = 0`` writes what fits and spins while nothing fits (it never raises
``SerialTimeoutException``), so the link polls the port for writability first and drops a frame
that cannot start now; the tail of a frame the kernel took only in part is kept and sent first on
the next call, so the stream never carries a truncated frame. Ports without a file descriptor
(``loop://``, ``rfc2217://``...) write directly and drop on ``SerialTimeoutException``.
A port that vanished (a closed pseudo-terminal reads ``EIO``, an unplugged USB adapter)
raises :class:`LinkLost`.
"""

from __future__ import annotations

import contextlib
import os
import select

import serial

from firmware_iface.device import FrameLink, LinkLost
from firmware_iface.serial_protocol import Deframer, encode_frame

READ_CHUNK = 4096
MAX_CHUNKS_PER_READ = 4


class SerialLink(FrameLink):
    """Frames on a serial port at ``baud`` bit/s; ``bad_frames`` counts what the deframer dropped
    (COBS, length or CRC failures, runaway data without delimiters)."""

    def __init__(self, url: str, baud: int = 1_000_000) -> None:
        self.url = url
        self.baud = baud
        self.port: serial.SerialBase | None = None
        self._deframer = Deframer()
        self._bad_before = 0
        self._fd: int | None = None
        self._tail = b""

    @property
    def bad_frames(self) -> int:
        """Frames dropped as malformed since the link was made (all openings)."""
        return self._bad_before + self._deframer.bad

    def open(self) -> None:
        """Open the port (raises ``serial.SerialException`` when it is not there)."""
        self.close()
        port = serial.serial_for_url(self.url, baudrate=self.baud, timeout=0, write_timeout=0)
        try:
            self._fd = port.fileno()
            os.set_blocking(self._fd, False)
        except Exception:
            self._fd = None
        self._bad_before += self._deframer.bad
        self._deframer = Deframer()
        self._tail = b""
        self.port = port

    def close(self) -> None:
        """Close the port; safe to call twice and on a port that vanished."""
        port, self.port, self._fd = self.port, None, None
        if port is not None:
            with contextlib.suppress(Exception):
                port.close()

    def read(self) -> list[tuple[int, bytes]]:
        """The good frames completed by the bytes that have arrived, as (CAN id, payload)."""
        port = self._port()
        frames: list[tuple[int, bytes]] = []
        try:
            if self._tail:
                self._push_tail(port)
            for _ in range(MAX_CHUNKS_PER_READ):
                data = self._read_chunk(port)
                if data:
                    frames.extend(self._deframer.feed(data))
                if len(data) < READ_CHUNK:
                    break
        except (serial.SerialException, OSError) as exc:
            raise LinkLost(f"{self.url}: {exc}") from exc
        return frames

    def write(self, can_id: int, data: bytes) -> bool:
        """Send one frame without waiting; False when the port cannot take it now."""
        port = self._port()
        try:
            if self._tail and not self._push_tail(port):
                return False
            wire = encode_frame(can_id, data)
            n = self._write_some(port, wire)
            if n == 0:
                return False
        except serial.SerialTimeoutException:
            return False
        except (serial.SerialException, OSError) as exc:
            raise LinkLost(f"{self.url}: {exc}") from exc
        if n is not None and n < len(wire):
            self._tail = wire[n:]
        return True

    def _port(self) -> serial.SerialBase:
        """The open port, or :class:`LinkLost`."""
        if self.port is None:
            raise LinkLost(f"{self.url} is not open")
        return self.port

    def _read_chunk(self, port: serial.SerialBase) -> bytes:
        """What has arrived, without waiting: straight from the non-blocking descriptor when
        there is one (pyserial's own read costs tens of microseconds a call)."""
        if self._fd is None:
            return port.read(READ_CHUNK)
        try:
            data = os.read(self._fd, READ_CHUNK)
        except BlockingIOError:
            return b""
        if not data and self._hung_up():
            raise LinkLost(f"{self.url}: the port hung up")
        return data

    def _hung_up(self) -> bool:
        """True when the descriptor reports a hang-up (an empty read alone only means no data
        with the port's VMIN = 0)."""
        assert self._fd is not None
        poller = select.poll()
        poller.register(self._fd, select.POLLIN)
        return any(ev & (select.POLLHUP | select.POLLERR | select.POLLNVAL)
                   for _, ev in poller.poll(0))

    def _write_some(self, port: serial.SerialBase, data: bytes) -> int:
        """Bytes of ``data`` written without waiting (0 when the port takes none now)."""
        if self._fd is None:
            n = port.write(data)
            return len(data) if n is None else n
        try:
            return os.write(self._fd, data)
        except BlockingIOError:
            return 0

    def _push_tail(self, port: serial.SerialBase) -> bool:
        """Send what is left of a partly written frame; True when nothing is left."""
        try:
            n = self._write_some(port, self._tail)
        except serial.SerialTimeoutException:
            return False
        self._tail = self._tail[n:]
        return not self._tail
