"""A CAN-FD bus between processes on one machine: python-can's ``udp_multicast`` wire, pinned to
the loopback interface.

Why not the others: slcan (a pseudo-terminal) carries classic frames only, this kernel has no
``vcan`` module (``ip link add vcan0 type vcan`` answers "Unknown device type"), and python-can's
``virtual`` bus stays inside one process. python-can's own ``udp_multicast`` bus does carry FD
frames, but it joins its group on the default interface and sends with the routing table's
choice, so its frames can leave the machine; and it hears its own frames. This bus packs frames
exactly as ``udp_multicast`` does (msgpack, ``can.interfaces.udp_multicast.utils``) and differs
in three things:

- it joins the group on ``127.0.0.1`` and sends through it with TTL 0 (``IP_MULTICAST_IF``,
  ``IP_MULTICAST_TTL``): nothing leaves the host;
- it sends from a socket of its own and drops what that socket sent (``receive_own_messages``
  is False, as on a real adapter);
- its receive buffer is 1 MiB, room for a few thousand frames.

python-can finds it by name, ``interface="udp_loopback"`` (entry point ``can.interface`` in
pyproject), so ``moteus.PythonCan(interface="udp_loopback", ...)`` uses it too.
"""

from __future__ import annotations

import contextlib
import select
import socket
import struct
from typing import Any

import can
from can.interfaces.udp_multicast.utils import is_msgpack_installed, pack_message, unpack_message

DEFAULT_GROUP = "239.74.163.2"
DEFAULT_PORT = 43113
LOOPBACK = "127.0.0.1"
RECEIVE_BUFFER_BYTES = 1 << 20
MAX_DATAGRAM = 4096


def _receive_socket(group: str, port: int) -> socket.socket:
    """A socket bound to ``port`` that has joined ``group`` on the loopback interface only."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        sock.bind((group, port))
        membership = socket.inet_aton(group) + socket.inet_aton(LOOPBACK)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
        sock.setblocking(False)
    except OSError:
        sock.close()
        raise
    return sock


def _send_socket() -> socket.socket:
    """A socket that sends multicast through the loopback interface, TTL 0 (this host only)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(LOOPBACK))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, struct.pack("B", 0))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        sock.bind((LOOPBACK, 0))
    except OSError:
        sock.close()
        raise
    return sock


class UdpLoopbackBus(can.BusABC):
    """CAN and CAN-FD frames among every process on this host that opened the same ``channel``
    (an IPv4 multicast group) and ``port``."""

    def __init__(self, channel: str = DEFAULT_GROUP, port: int = DEFAULT_PORT,
                 fd: bool = True, receive_own_messages: bool = False, **kwargs: Any) -> None:
        is_msgpack_installed()
        if receive_own_messages:
            raise can.CanInterfaceNotImplementedError("udp_loopback never receives its own frames")
        group = str(channel or DEFAULT_GROUP)
        try:
            if not socket.inet_aton(group)[0] & 0xF0 == 0xE0:
                raise ValueError
        except (OSError, ValueError):
            raise can.CanInitializationError(
                f"udp_loopback channel must be an IPv4 multicast group (224.0.0.0/4), "
                f"got {channel!r}") from None
        try:
            self._rx = _receive_socket(group, int(port))
        except OSError as exc:
            raise can.CanInitializationError(f"udp_loopback {group}:{port}: {exc}") from exc
        try:
            self._tx = _send_socket()
        except OSError as exc:
            self._rx.close()
            raise can.CanInitializationError(f"udp_loopback send socket: {exc}") from exc
        self._own = self._tx.getsockname()
        self._destination = (group, int(port))
        self._fd = fd
        self.channel_info = f"udp_loopback {group}:{port}"
        super().__init__(channel=group, **kwargs)

    @property
    def protocol(self) -> can.CanProtocol:
        """CAN FD when opened with ``fd=True`` (the default), classic CAN otherwise."""
        return can.CanProtocol.CAN_FD if self._fd else can.CanProtocol.CAN_20

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        while True:
            try:
                data, sender = self._rx.recvfrom(MAX_DATAGRAM)
            except BlockingIOError:
                if timeout is not None and timeout <= 0:
                    return None, False
                ready, _, _ = select.select([self._rx], [], [], timeout)
                if not ready:
                    return None, False
                timeout = 0.0
                continue
            except OSError as exc:
                raise can.CanOperationError(f"udp_loopback receive: {exc}") from exc
            if sender == self._own:
                continue
            try:
                msg = unpack_message(data, check=True)
            except Exception as exc:
                raise can.CanOperationError("udp_loopback: a datagram that is no frame") from exc
            if msg.is_fd and not self._fd:
                continue
            return msg, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send one frame (never blocks: a full socket buffer raises ``CanOperationError``)."""
        if msg.is_fd and not self._fd:
            raise can.CanOperationError("udp_loopback opened with fd=False cannot send FD frames")
        try:
            self._tx.sendto(pack_message(msg), socket.MSG_DONTWAIT, self._destination)
        except OSError as exc:
            raise can.CanOperationError(f"udp_loopback send: {exc}", exc.errno) from exc

    def fileno(self) -> int:
        """The receiving socket's descriptor (for ``select``)."""
        return self._rx.fileno()

    def shutdown(self) -> None:
        """Close both sockets."""
        super().shutdown()
        for sock in (self._rx, self._tx):
            with contextlib.suppress(OSError):
                sock.close()
