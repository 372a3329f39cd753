"""Byte streams over pipes without ever blocking, and length-prefixed packets on them.

The master's loop talks to its helper processes (the console, the boundary builder, the
recorder's writer) through pipes from its slack (SPEC §3), so it may never wait on one.
:class:`PipeWriter` queues bytes and writes what the pipe takes, dropping (and counting)
droppable messages while the reader lags; :class:`PacketWriter` and :class:`PacketReader` carry
binary packets (a 4-byte little-endian length, then the bytes) for peers that are not
line-oriented.
"""

from __future__ import annotations

import contextlib
import os
import struct

READ_CHUNK_BYTES = 1 << 18
MAX_PACKET_BYTES = 1 << 24
"""A packet announced longer than this ends the stream (``corrupt``): the peer is not ours."""
_LENGTH = struct.Struct("<I")


class PipeWriter:
    """Messages queued to a non-blocking file descriptor; ``broken`` once the reader is gone."""

    def __init__(self, fd: int, max_pending_bytes: int = 1 << 20) -> None:
        self.fd = fd
        self.max_pending_bytes = max_pending_bytes
        self.broken = False
        self.dropped = 0
        self._pending = bytearray()
        self._was_blocking = os.get_blocking(fd)
        os.set_blocking(fd, False)

    @property
    def pending_bytes(self) -> int:
        """Bytes queued and not yet taken by the pipe."""
        return len(self._pending)

    def send(self, parts: tuple[bytes, ...], droppable: bool = True) -> bool:
        """Queue one message (``parts`` joined) and write what the pipe takes; False when it is
        lost: a droppable message while earlier ones still wait beyond ``max_pending_bytes``,
        or any message once the reader is gone."""
        if self.broken:
            return False
        if droppable and len(self._pending) > self.max_pending_bytes:
            self.dropped += 1
            return False
        for part in parts:
            self._pending += part
        self.flush()
        return not self.broken

    def flush(self) -> None:
        """Write as much of the queue as the pipe takes now."""
        while self._pending and not self.broken:
            try:
                n = os.write(self.fd, self._pending)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self.broken = True
                self._pending.clear()
                return
            del self._pending[:n]

    def close(self) -> None:
        """Close the descriptor, blocking again if it was (queued messages that the pipe did
        not take are lost)."""
        with contextlib.suppress(OSError):
            os.set_blocking(self.fd, self._was_blocking)
        with contextlib.suppress(OSError):
            os.close(self.fd)
        self.broken = True


class PacketWriter(PipeWriter):
    """Length-prefixed packets queued to a non-blocking file descriptor."""

    def write(self, packet: bytes, droppable: bool = True) -> bool:
        """Queue one packet; see :meth:`PipeWriter.send`."""
        return self.send((_LENGTH.pack(len(packet)), packet), droppable)


class PacketReader:
    """Complete packets from a non-blocking file descriptor; ``eof`` once the writer closed
    (or sent a length beyond ``max_packet_bytes``: ``corrupt``)."""

    def __init__(self, fd: int, max_packet_bytes: int = MAX_PACKET_BYTES) -> None:
        self.fd = fd
        self.max_packet_bytes = max_packet_bytes
        self.eof = False
        self.corrupt = False
        self._buf = bytearray()
        os.set_blocking(fd, False)

    def packets(self, max_bytes: int = READ_CHUNK_BYTES) -> list[bytes]:
        """The packets complete now, reading at most ``max_bytes`` of input."""
        if not self.eof:
            try:
                data = os.read(self.fd, max_bytes)
            except (BlockingIOError, InterruptedError):
                data = None
            except OSError:
                data = b""
            if data is not None:
                if data:
                    self._buf += data
                else:
                    self.eof = True
        out: list[bytes] = []
        buf = self._buf
        at = 0
        while len(buf) - at >= _LENGTH.size:
            (n,) = _LENGTH.unpack_from(buf, at)
            if n > self.max_packet_bytes:
                self.corrupt = self.eof = True
                buf.clear()
                return out
            if len(buf) - at - _LENGTH.size < n:
                break
            out.append(bytes(buf[at + _LENGTH.size : at + _LENGTH.size + n]))
            at += _LENGTH.size + n
        del buf[:at]
        return out

    def close(self) -> None:
        """Close the descriptor."""
        with contextlib.suppress(OSError):
            os.close(self.fd)
        self.eof = True


def read_packet(fd: int) -> bytes | None:
    """One packet from a blocking descriptor (a helper process's end); None at end of file."""
    head = _read_exactly(fd, _LENGTH.size)
    if head is None:
        return None
    (n,) = _LENGTH.unpack(head)
    if n > MAX_PACKET_BYTES:
        return None
    return _read_exactly(fd, n)


def write_packet(fd: int, packet: bytes) -> None:
    """One packet to a blocking descriptor (a helper process's end)."""
    data = _LENGTH.pack(len(packet)) + packet
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def _read_exactly(fd: int, n: int) -> bytes | None:
    chunks = bytearray()
    while len(chunks) < n:
        data = os.read(fd, n - len(chunks))
        if not data:
            return None
        chunks += data
    return bytes(chunks)
