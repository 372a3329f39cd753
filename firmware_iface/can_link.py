"""A :class:`FrameLink` over any python-can bus (SPEC §7): ``virtual``, ``slcan``, ``socketcan``...

The bus comes from config: ``can.Bus(interface=..., channel=..., bitrate=..., **options)``, the
``[device] can_options`` table passed through as ``options``. Reading drains ``recv(timeout=0)``
and never waits; writing sends with a zero timeout and drops the frame when the transmit queue is
full. What python-can's interfaces do with that, and what this module does about it:

- ``virtual``: a zero timeout never waits (unbounded queues never fill).
- ``socketcan``: python-can polls the socket for writability (zero timeout); a full transmit
  queue (``ENOBUFS``, "Transmit buffer full") is a dropped frame, an interface gone down
  (``ENETDOWN``, ``ENODEV``) is :class:`LinkLost`.
- ``slcan`` (a serial adapter speaking the Lawicel ASCII protocol):

  * ``open()`` sleeps ``sleep_after_open`` (python-can's default 2 s, for adapters that reset
    when the port opens); set ``can_options = {sleep_after_open = 0}`` for adapters that do not
    (``haptic device emulate --transport slcan``). The sleep happens in whichever thread opens
    the link: the caller of ``Device.open`` or the reconnection thread.
  * python-can's serial read timeout (its ``timeout`` option, default 1 ms) would make every
    idle ``recv(timeout=0)`` wait that long, so this link defaults it to 0 (override with
    ``can_options``).
  * python-can passes the send timeout to pyserial as ``write_timeout``, and pyserial's
    ``write_timeout = 0`` neither raises nor waits on a full buffer: it writes what fits and
    spins while nothing fits. The link therefore polls the serial port for writability first and
    drops the frame when it is not writable. python-can's ``send`` then drains the port
    (``tcdrain``): immediate on a pseudo-terminal, about the frame's USB transfer time on a USB
    adapter, about 2 ms per frame on a real 115200-baud UART.
  * python-can 4.6 reads the port a byte at a time (a read and a select per byte, about 0.8
    of a core at the joystick's 2000 frames/s on the development machine); the link uses
    :class:`BulkSlcanBus`, the same bus reading what is waiting in one call (0.15 of a core),
    and takes standard data frames off its buffer itself (:meth:`BulkSlcanBus.standard_frames`:
    no ``can.Message`` per frame; three ODrive axes send 3400 frames/s).
  * a garbled line (bad hex, a short line, a non-ASCII byte) is counted in ``bad_frames``
    and reading goes on at the next line; acknowledgements (``\\r``, ``z\\r``) are skipped.
    (Other serial interfaces of python-can go through ``recv``: its parser raises
    ``ValueError`` or ``CanOperationError`` on a garbled line, counted the same way, the
    parser's buffer cleared.)

Frames of the wrong length are passed up (the :class:`Device` counts them bad); error frames,
remote frames and extended ids are not part of the protocol: dropped and counted here (a link
opened with ``fd=True``, for moteus, carries CAN-FD frames with extended ids). An error
frame saying the controller went bus-off (SocketCAN's ``CAN_ERR_BUSOFF``) is also counted in
``bus_off``. A payload that is :data:`~firmware_iface.device.REMOTE` goes out as a remote (RTR)
frame of 8 bytes (ODrive's Get_ requests). :meth:`CanLink.write_many` on slcan writes the
batch's lines in one write and one drain (a real adapter drains for each ``send``).
"""

from __future__ import annotations

import contextlib
import errno
import logging
import select
from collections.abc import Mapping
from typing import Any

import can
import serial
from can.exceptions import error_check
from can.interfaces.slcan import slcanBus

from firmware_iface.device import FrameLink, LinkLost, RemoteRequest

log = logging.getLogger(__name__)

MAX_FRAMES_PER_READ = 256
MAX_SLCAN_LINE = 256
"""Bytes; the longest slcan line (a CAN FD frame) is under 150. Longer without a terminator is
garbage: dropped, counted as one bad frame."""
CAN_ERR_BUSOFF = 0x40
"""SocketCAN's error class bit of a bus-off error frame (linux/can/error.h)."""
REMOTE_DLC = 8
_FULL_ERRNOS = frozenset({errno.ENOBUFS, errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR})
_GONE_ERRNOS = frozenset({errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.EIO, errno.EBADF,
                          errno.EPIPE, errno.ENOENT, errno.ESHUTDOWN, errno.ENOTCONN})


def _chain(exc: BaseException) -> list[BaseException]:
    """An exception and its causes, outermost first."""
    out: list[BaseException] = []
    cur: BaseException | None = exc
    while cur is not None and cur not in out:
        out.append(cur)
        cur = cur.__cause__ or cur.__context__
    return out


def send_failure_is_fatal(exc: BaseException) -> bool:
    """True when a failed send means the port or interface is gone (LinkLost), False when the
    frame was merely dropped (transmit buffer full, write timeout, unknown transient error)."""
    for e in _chain(exc):
        if isinstance(e, serial.SerialTimeoutException):
            return False
        if isinstance(e, OSError) and e.errno in _FULL_ERRNOS:
            return False
        if isinstance(e, serial.SerialException | OSError):
            return True
        if isinstance(e, can.CanOperationError) and e.error_code is not None:
            if e.error_code in _FULL_ERRNOS:
                return False
            if e.error_code in _GONE_ERRNOS:
                return True
    return False


def _is_garbled(exc: BaseException) -> bool:
    """True when a receive error means one malformed frame rather than a broken port."""
    if isinstance(exc, ValueError | IndexError):
        return True
    return isinstance(exc, can.CanOperationError) and isinstance(exc.__cause__,
                                                                 UnicodeDecodeError)


def _writable(fd: int) -> bool:
    """True when ``fd`` can take more bytes now (zero-timeout poll)."""
    return bool(select.select([], [fd], [], 0.0)[1])


def _message(can_id: int, data: bytes) -> can.Message:
    """The python-can message of a standard-id frame (a remote one for :data:`REMOTE`)."""
    if isinstance(data, RemoteRequest):
        return can.Message(arbitration_id=can_id, is_extended_id=False, is_remote_frame=True,
                           dlc=REMOTE_DLC)
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def _fd_message(can_id: int, data: bytes) -> can.Message:
    """The python-can message of a CAN-FD frame with bit-rate switching (an extended id above
    0x7FF), as moteus's own transport sends one."""
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=can_id > 0x7FF,
                       is_fd=True, bitrate_switch=True)


def _slcan_line(can_id: int, data: bytes) -> bytes:
    """The Lawicel line python-can's slcan ``send`` writes for a standard-id frame."""
    if isinstance(data, RemoteRequest):
        return f"r{can_id:03X}{REMOTE_DLC}\r".encode()
    return f"t{can_id:03X}{len(data)}{data.hex().upper()}\r".encode()


class BulkSlcanBus(slcanBus):
    """python-can's slcan bus with one change: :meth:`_read` takes every byte waiting on the
    port in one read and hands out a line at a time, instead of a read per byte. Parsing,
    writing and configuration stay python-can's."""

    def _read(self, timeout: float | None) -> str | None:
        """The next whole line (with its ``\r`` or ``\a``), None when none came in
        ``timeout`` seconds (0: what has arrived; None: wait)."""
        deadline = serial.Timeout(timeout)
        with error_check("Could not read from serial device"):
            while True:
                line = self._next_line()
                if line is not None:
                    return line
                port = self.serialPortOrig
                chunk = port.read(max(1, port.in_waiting))
                if chunk:
                    self._buffer.extend(chunk)
                elif deadline.expired():
                    return None

    def standard_frames(self, limit: int) -> tuple[list[tuple[int, bytes]], int]:
        """Up to ``limit`` standard data frames waiting (``tIIIL<hex>`` lines), parsed here,
        and how many lines were rejected: garbled ones, and the frames a :class:`CanLink`
        does not carry (remote, extended, FD); acknowledgements are skipped. Raises what the
        port raises."""
        frames: list[tuple[int, bytes]] = []
        rejected = 0
        while self._queue.qsize() and len(frames) < limit:  # lines kept by a command reply
            rejected += self._take_line(self._queue.get_nowait().encode(), frames)
        port = self.serialPortOrig
        waiting = port.in_waiting
        if waiting:
            self._buffer.extend(port.read(waiting))
        buf = self._buffer
        while len(frames) < limit:
            ends = [i for i in (buf.find(self._OK), buf.find(self._ERROR)) if i >= 0]
            if not ends:
                if len(buf) > MAX_SLCAN_LINE:
                    buf.clear()
                    rejected += 1
                break
            end = min(ends)
            raw = bytes(buf[:end])
            del buf[: end + 1]
            rejected += self._take_line(raw, frames)
        return frames, rejected

    @staticmethod
    def _take_line(raw: bytes, frames: list[tuple[int, bytes]]) -> int:
        """Append the frame of one slcan line (without its terminator) to ``frames``; 1 when
        the line is rejected, else 0."""
        kind = raw[:1]
        if kind == b"t":
            try:
                n = int(raw[4:5])
                frames.append((int(raw[1:4], 16), bytes.fromhex(raw[5 : 5 + 2 * n].decode())))
            except ValueError:
                return 1
            return 0
        return 1 if kind and kind in b"TxrRdDbB" else 0

    def _next_line(self) -> str | None:
        """The first complete line taken off the buffer; raises ``ValueError`` for an overlong
        one (dropped) and ``UnicodeDecodeError`` for a non-UTF-8 one (also taken off)."""
        buf = self._buffer
        ends = [i for i in (buf.find(self._OK), buf.find(self._ERROR)) if i >= 0]
        if not ends:
            if len(buf) > MAX_SLCAN_LINE:
                buf.clear()
                raise ValueError("slcan line too long")
            return None
        end = min(ends) + 1
        raw = bytes(buf[:end])
        del buf[:end]
        return raw.decode()


class CanLink(FrameLink):
    """Frames on a python-can bus: ``interface`` and ``channel`` as python-can names them,
    ``bitrate`` in bit/s (None leaves it to the interface), ``options`` passed to ``can.Bus``."""

    def __init__(
        self,
        interface: str,
        channel: str,
        bitrate: int | None = None,
        options: Mapping[str, Any] | None = None,
        send_timeout_s: float = 0.0,
        max_frames_per_read: int = MAX_FRAMES_PER_READ,
        fd: bool = False,
    ) -> None:
        self.interface = interface
        self.fd = fd
        """CAN-FD (moteus): frames go out as FD with bit-rate switching, extended ids above
        0x7FF, and FD and extended frames are taken in; classic standard frames otherwise."""
        self.channel = channel
        self.bitrate = bitrate
        self.options = dict(options or {})
        if interface == "slcan":
            self.options.setdefault("timeout", 0.0)
        self.send_timeout_s = send_timeout_s
        self.max_frames_per_read = max_frames_per_read
        self.bad_frames = 0
        self.bus_off = 0
        """Bus-off error frames seen (the controller left the bus)."""
        self.bus: can.BusABC | None = None
        self._fd: int | None = None

    def open(self) -> None:
        """Create the bus (may block: slcan sleeps ``sleep_after_open``); raises on failure."""
        self.close()
        kwargs = dict(self.options)
        if self.bitrate is not None:
            kwargs["bitrate"] = self.bitrate
        if self.fd:
            if self.interface == "slcan":
                raise can.CanInterfaceNotImplementedError(
                    "slcan carries no CAN-FD frames: moteus needs an FD adapter (socketcan, "
                    "pcan, ...) or udp_loopback between processes")
            kwargs.setdefault("fd", True)
        if self.interface == "slcan":
            bus: can.BusABC = BulkSlcanBus(self.channel, **kwargs)
        else:
            bus = can.Bus(interface=self.interface, channel=self.channel, **kwargs)
        port = getattr(bus, "serialPortOrig", None)
        try:
            self._fd = port.fileno() if port is not None else None
        except Exception:
            self._fd = None
        self.bus = bus

    def close(self) -> None:
        """Shut the bus down; a bus whose port already vanished is closed as far as possible."""
        bus, self.bus, self._fd = self.bus, None, None
        if bus is None:
            return
        try:
            bus.shutdown()
        except Exception as exc:
            log.debug("shutting down %s %s: %s", self.interface, self.channel, exc)
            port = getattr(bus, "serialPortOrig", None)
            if port is not None:
                with contextlib.suppress(Exception):
                    port.close()

    def read(self) -> list[tuple[int, bytes]]:
        """Up to ``max_frames_per_read`` frames that have arrived, as (CAN id, payload)."""
        bus = self.bus
        if bus is None:
            raise LinkLost(f"{self.interface} {self.channel} is not open")
        if isinstance(bus, BulkSlcanBus):
            try:
                frames, rejected = bus.standard_frames(self.max_frames_per_read)
            except Exception as exc:
                raise LinkLost(f"{self.interface} {self.channel}: {exc}") from exc
            self.bad_frames += rejected
            return frames
        frames = []
        for _ in range(self.max_frames_per_read):
            try:
                msg = bus.recv(timeout=0.0)
            except Exception as exc:
                if _is_garbled(exc):
                    self.bad_frames += 1
                    self._reset_parser(bus)
                    continue
                raise LinkLost(f"{self.interface} {self.channel}: {exc}") from exc
            if msg is None:
                if self._bytes_waiting(bus):
                    continue
                break
            if msg.is_error_frame or msg.is_remote_frame or (msg.is_extended_id
                                                              and not self.fd):
                self.bad_frames += 1
                if msg.is_error_frame and msg.arbitration_id & CAN_ERR_BUSOFF:
                    self.bus_off += 1
                continue
            frames.append((msg.arbitration_id, bytes(msg.data)))
        return frames

    def write(self, can_id: int, data: bytes) -> bool:
        """Send one standard-id frame without waiting; False when it had to be dropped."""
        bus = self.bus
        if bus is None:
            raise LinkLost(f"{self.interface} {self.channel} is not open")
        try:
            if self._fd is not None and not _writable(self._fd):
                return False
            msg = _fd_message(can_id, data) if self.fd else _message(can_id, data)
            bus.send(msg, timeout=self.send_timeout_s)
        except Exception as exc:
            if send_failure_is_fatal(exc):
                raise LinkLost(f"{self.interface} {self.channel}: {exc}") from exc
            log.debug("frame 0x%03X dropped: %s", can_id, exc)
            return False
        return True

    def write_many(self, frames: list[tuple[int, bytes]]) -> int:
        """Send several frames in order without waiting; on slcan in one write and one drain
        (all or none: a port that is not writable drops the batch)."""
        bus = self.bus
        if not isinstance(bus, slcanBus):
            return super().write_many(frames)
        try:
            if self._fd is not None and not _writable(self._fd):
                return 0
            port = bus.serialPortOrig
            if port.write_timeout != self.send_timeout_s:
                port.write_timeout = self.send_timeout_s
            with error_check("Could not write to serial device"):
                port.write(b"".join(_slcan_line(i, d) for i, d in frames))
                port.flush()
        except Exception as exc:
            if send_failure_is_fatal(exc):
                raise LinkLost(f"{self.interface} {self.channel}: {exc}") from exc
            log.debug("%d frames dropped: %s", len(frames), exc)
            return 0
        return len(frames)

    def _bytes_waiting(self, bus: can.BusABC) -> bool:
        """True when a serial adapter (slcan) still has bytes in its port after a None."""
        port = getattr(bus, "serialPortOrig", None)
        if port is None:
            return False
        try:
            return port.in_waiting > 0
        except Exception as exc:
            raise LinkLost(f"{self.interface} {self.channel}: {exc}") from exc

    @staticmethod
    def _reset_parser(bus: can.BusABC) -> None:
        """Forget a partial line python-can's slcan parser kept after a decoding error (the bulk
        reader has taken the bad line off already, and what follows it is good)."""
        if isinstance(bus, BulkSlcanBus):
            return
        buffer = getattr(bus, "_buffer", None)
        if isinstance(buffer, bytearray):
            buffer.clear()
