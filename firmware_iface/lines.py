"""Newline-delimited messages over pipes without ever blocking the reader or the writer.

The console and the simulated hand talk to the master process through pipes (SPEC §3): the
master reads and writes them in its loop's slack, so neither side may wait. :class:`LineReader`
returns the complete lines that have arrived; :class:`LineWriter` queues lines and writes what
the pipe takes, dropping (and counting) droppable lines when the reader falls behind
(:class:`~firmware_iface.pipes.PipeWriter`).
"""

from __future__ import annotations

import contextlib
import os

from firmware_iface.pipes import PipeWriter

READ_CHUNK_BYTES = 65536
MAX_LINE_BYTES = 1 << 20
"""A line longer than this is discarded (counted in ``overlong``): the peer is not ours."""


class LineReader:
    """Complete lines from a non-blocking file descriptor; ``eof`` once the writer closed."""

    def __init__(self, fd: int, max_line_bytes: int = MAX_LINE_BYTES) -> None:
        self.fd = fd
        self.max_line_bytes = max_line_bytes
        self.eof = False
        self.overlong = 0
        self._buf = bytearray()
        self._skipping = False
        self._was_blocking = os.get_blocking(fd)
        os.set_blocking(fd, False)

    def release(self, close: bool = False) -> None:
        """Give the descriptor back as it was (blocking again if it was: a terminal must not
        be left non-blocking for the shell), and close it with ``close``."""
        with contextlib.suppress(OSError):
            os.set_blocking(self.fd, self._was_blocking)
            if close:
                os.close(self.fd)
        self.eof = True

    def lines(self, max_bytes: int = READ_CHUNK_BYTES) -> list[bytes]:
        """The lines (without their newline) read now, at most ``max_bytes`` of input."""
        if self.eof:
            return []
        try:
            data = os.read(self.fd, max_bytes)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError:
            data = b""
        if not data:
            self.eof = True
            return []
        self._buf += data
        *complete, rest = self._buf.split(b"\n")
        if self._skipping and complete:
            complete = complete[1:]
            self._skipping = False
        self._buf = bytearray(rest)
        if len(self._buf) > self.max_line_bytes:
            self._buf.clear()
            if not self._skipping:
                self.overlong += 1
            self._skipping = True
        out = [bytes(line) for line in complete if len(line) <= self.max_line_bytes]
        self.overlong += len(complete) - len(out)
        return out


class LineWriter(PipeWriter):
    """Lines queued to a non-blocking file descriptor; ``broken`` once the reader is gone."""

    def write(self, line: bytes, droppable: bool = True) -> bool:
        """Queue one line (no newline in it) and write what the pipe takes; False when it is
        lost: a droppable line while earlier ones still wait beyond ``max_pending_bytes``, or
        any line once the reader is gone."""
        return self.send((line, b"\n"), droppable)
