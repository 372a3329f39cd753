"""The serial protocol: the CAN payloads in COBS frames with CRC-16/CCITT-FALSE (SPEC §7).

A packet is ``id (uint16 LE, the CAN id) | payload (8 bytes) | crc (uint16 LE)``, the CRC
(``binascii.crc_hqx``, init 0xFFFF) taken over id and payload; the packet is COBS-encoded and
ends with one 0x00 delimiter: 14 bytes on the wire per message. ``docs/wire.md`` shows it byte by
byte.
"""

from __future__ import annotations

import binascii
import struct
from collections.abc import Iterator

DELIMITER = b"\x00"
PAYLOAD_LEN = 8
PACKET_LEN = 2 + PAYLOAD_LEN + 2
WIRE_LEN = PACKET_LEN + 2
MAX_BUFFER = 4096
_ID = struct.Struct("<H")
_CRC = struct.Struct("<H")


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xorout 0)."""
    return binascii.crc_hqx(data, 0xFFFF)


def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing: ``data`` without zero bytes, one byte longer (for
    packets under 254 bytes)."""
    out = bytearray()
    for block in data.split(b"\x00"):
        while len(block) >= 254:
            out.append(255)
            out += block[:254]
            block = block[254:]
        out.append(len(block) + 1)
        out += block
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Inverse of :func:`cobs_encode`; ValueError on a malformed frame."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        end = i + code
        if code == 0 or end > n:
            raise ValueError("malformed COBS block")
        block = data[i + 1 : end]
        if 0 in block:
            raise ValueError("zero byte inside a COBS frame")
        out += block
        i = end
        if code != 255 and i < n:
            out.append(0)
    return bytes(out)


def encode_frame(can_id: int, payload: bytes) -> bytes:
    """The wire bytes of one message."""
    packet = _ID.pack(can_id) + payload
    return cobs_encode(packet + _CRC.pack(crc16(packet))) + DELIMITER


class FrameError(ValueError):
    """A serial frame that failed COBS, length or CRC checks."""


def decode_frame(frame: bytes) -> tuple[int, bytes]:
    """(CAN id, payload) of one frame without its delimiter; :class:`FrameError` otherwise."""
    try:
        packet = cobs_decode(frame)
    except ValueError as exc:
        raise FrameError(str(exc)) from None
    if len(packet) != PACKET_LEN:
        raise FrameError(f"packet of {len(packet)} bytes, expected {PACKET_LEN}")
    body, (crc,) = packet[:-2], _CRC.unpack(packet[-2:])
    if crc16(body) != crc:
        raise FrameError("CRC mismatch")
    return _ID.unpack(body[:2])[0], body[2:]


class Deframer:
    """Splits a byte stream into frames; counts what it had to drop.

    ``feed`` takes whatever bytes arrived and yields (CAN id, payload) of every complete good
    frame; bad frames increment ``bad`` and are dropped; a runaway stream without delimiters is
    discarded past ``MAX_BUFFER`` bytes.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.good = 0
        self.bad = 0

    def feed(self, data: bytes) -> Iterator[tuple[int, bytes]]:
        """Frames completed by ``data``."""
        self._buf += data
        while True:
            end = self._buf.find(0)
            if end < 0:
                if len(self._buf) > MAX_BUFFER:
                    self._buf.clear()
                    self.bad += 1
                return
            frame = bytes(self._buf[:end])
            del self._buf[: end + 1]
            if not frame:
                continue
            try:
                decoded = decode_frame(frame)
            except FrameError:
                self.bad += 1
                continue
            self.good += 1
            yield decoded
