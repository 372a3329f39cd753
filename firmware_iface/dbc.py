"""Precomputed ``struct`` codecs derived from the shipped DBC file, the protocol's one source.

The DBC (``haptic_device.dbc``) is read once at import; every message becomes a
:class:`MessageLayout` whose ``struct.Struct`` and scale factors encode and decode a frame in a
couple of microseconds. Only what the protocol uses is supported: little-endian, byte-aligned
signals of 8, 16 or 32 bits that tile the payload. Tests check these codecs against
``cantools`` decoding of the same file.
"""

from __future__ import annotations

import dataclasses
import re
import struct
from importlib import resources

DBC_NAME = "haptic_device.dbc"
_BO = re.compile(r"^BO_\s+(\d+)\s+(\w+)\s*:\s*(\d+)\s+(\w+)")
_SG = re.compile(
    r"^\s+SG_\s+(\w+)\s*:\s*(\d+)\|(\d+)@([01])([+-])\s*\(([^,]+),([^)]+)\)\s*"
    r"\[([^|]+)\|([^\]]+)\]\s*\"([^\"]*)\""
)
_FORMATS = {
    (8, False): "B",
    (8, True): "b",
    (16, False): "H",
    (16, True): "h",
    (32, False): "I",
    (32, True): "i",
}


@dataclasses.dataclass(frozen=True)
class Signal:
    """One signal of a message: raw integer ``* scale + offset`` is the physical value."""

    name: str
    start_bit: int
    length: int
    signed: bool
    scale: float
    offset: float
    minimum: float
    maximum: float
    unit: str


@dataclasses.dataclass(frozen=True)
class MessageLayout:
    """A message's base frame id (node 0), name, signals in payload order and their codec."""

    base_id: int
    name: str
    length: int
    signals: tuple[Signal, ...]
    codec: struct.Struct

    @property
    def names(self) -> tuple[str, ...]:
        """Signal names in payload order."""
        return tuple(s.name for s in self.signals)

    def pack_raw(self, *raw: int) -> bytes:
        """The payload of raw integer signal values (in payload order)."""
        return self.codec.pack(*raw)

    def unpack_raw(self, data: bytes) -> tuple[int, ...]:
        """Raw integer signal values of a payload (struct.error when the length is wrong)."""
        return self.codec.unpack(data)


def parse_dbc(text: str) -> dict[str, MessageLayout]:
    """Message layouts of a DBC text; raises ValueError for what the protocol does not use."""
    messages: dict[str, MessageLayout] = {}
    current: tuple[int, str, int] | None = None
    signals: list[Signal] = []

    def flush() -> None:
        if current is None:
            return
        base_id, name, length = current
        ordered = tuple(sorted(signals, key=lambda s: s.start_bit))
        bit = 0
        fmt = "<"
        for s in ordered:
            if s.start_bit != bit or (s.length, s.signed) not in _FORMATS:
                raise ValueError(
                    f"{name}.{s.name}: signals must be byte-aligned 8/16/32 bits tiling the payload"
                )
            fmt += _FORMATS[(s.length, s.signed)]
            bit += s.length
        if bit != 8 * length:
            raise ValueError(f"{name}: signals cover {bit} bits of {8 * length}")
        messages[name] = MessageLayout(base_id, name, length, ordered, struct.Struct(fmt))

    for line in text.splitlines():
        if m := _BO.match(line):
            flush()
            current = (int(m.group(1)), m.group(2), int(m.group(3)))
            signals = []
        elif (m := _SG.match(line)) and current is not None:
            if m.group(4) != "1":
                raise ValueError(f"{current[1]}.{m.group(1)}: only little-endian signals")
            signals.append(
                Signal(
                    m.group(1),
                    int(m.group(2)),
                    int(m.group(3)),
                    m.group(5) == "-",
                    float(m.group(6)),
                    float(m.group(7)),
                    float(m.group(8)),
                    float(m.group(9)),
                    m.group(10),
                )
            )
    flush()
    return messages


def dbc_path() -> str:
    """Filesystem path of the shipped DBC."""
    return str(resources.files("firmware_iface") / DBC_NAME)


def load_layouts() -> dict[str, MessageLayout]:
    """The layouts of the shipped DBC."""
    return parse_dbc((resources.files("firmware_iface") / DBC_NAME).read_text(encoding="utf-8"))
