"""ODrive's own message definitions, for the wire tests: the 0.5.6 DBC through cantools, and a
cantools database built from the 0.6 ``can_simple_messages.hpp`` that ODrive generates from its
DBC (parsed here: every ``can_set_signal_raw<T>(buf, Name, start, length, true[, factor,
offset])`` line of a message's ``encode_buf``). Both files are in ``tests/vendor/odrive`` with
their licences."""

from __future__ import annotations

import functools
import re
from pathlib import Path

import cantools
from cantools.database.can import Database, Message, Signal
from cantools.database.conversion import BaseConversion

VENDOR = Path(__file__).parent / "vendor" / "odrive"
DBC_05 = VENDOR / "odrive-cansimple-0.5.6.dbc"
HPP_06 = VENDOR / "can_simple_messages.hpp"
ENUMS_06 = VENDOR / "odrive_enums.h"
NODES = range(8)
"""Node ids the 0.5.6 DBC defines (Axis0 ... Axis7); the 0.6 database is built for the same."""

_STRUCT = re.compile(r"struct (\w+)_msg_t final \{(.*?)\n\};", re.S)
_SET = re.compile(r"can_set_signal_raw<(\w+)>\(buf, (\w+), (\d+), (\d+), true"
                  r"(?:, ([\d.e+-]+)f, ([\d.e+-]+)f)?\)")
_CMD = re.compile(r"cmd_id = (0x[0-9A-Fa-f]+);")
_LEN = re.compile(r"msg_length = (\d+);")
_SIGNED = {"int8_t", "int16_t", "int32_t", "int64_t"}


@functools.cache
def dbc_05() -> Database:
    """The 0.5.6 DBC as ODrive ships it."""
    return cantools.database.load_file(str(DBC_05))


@functools.cache
def hpp_06_layouts() -> dict[str, tuple[int, int, list[tuple[str, str, int, int, float, float]]]]:
    """name -> (cmd id, length, [(signal, C type, start bit, length, factor, offset)]) of every
    message in the 0.6 header."""
    out = {}
    for name, body in _STRUCT.findall(HPP_06.read_text()):
        encode = body.split("void encode_buf", 1)[1].split("void decode_buf", 1)[0]
        signals = [(sig, ctype, int(start), int(length), float(f or 1.0), float(o or 0.0))
                   for ctype, sig, start, length, f, o in _SET.findall(encode)]
        out[name] = (int(_CMD.search(body).group(1), 16), int(_LEN.search(body).group(1)),
                     signals)
    return out


@functools.cache
def hpp_06() -> Database:
    """A cantools database of the 0.6 header's messages for nodes 0-7, named as in the 0.5
    DBC (``Axis{n}_{message}``)."""
    messages = []
    for node in NODES:
        for name, (cmd, length, signals) in hpp_06_layouts().items():
            sigs = [Signal(sig, start, size, byte_order="little_endian",
                           is_signed=ctype in _SIGNED,
                           conversion=BaseConversion.factory(
                               scale=factor, offset=offset, is_float=ctype == "float"))
                    for sig, ctype, start, size, factor, offset in signals]
            messages.append(Message(node << 5 | cmd, f"Axis{node}_{name}", length, sigs))
    return Database(messages)


def enum_06(name: str) -> dict[str, int]:
    """The members of one C enum of the 0.6 ``odrive_enums.h`` (``ODriveError``, ...)."""
    text = ENUMS_06.read_text()
    body = re.search(r"enum " + name + r" \{(.*?)\};", text, re.S).group(1)
    return {k: int(v, 0) for k, v in re.findall(r"(\w+)\s*=\s*(0x[0-9A-Fa-f]+|\d+)", body)}


def database(firmware: str) -> Database:
    """ODrive's definition of ``firmware`` ("0.6" or "0.5") as a cantools database."""
    return hpp_06() if firmware == "0.6" else dbc_05()
