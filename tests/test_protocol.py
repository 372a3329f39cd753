"""The device protocol: DBC-derived codecs against cantools, COBS, CRC, serial framing."""

from __future__ import annotations

import math

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_iface import can_protocol as cp
from firmware_iface.dbc import dbc_path, load_layouts, parse_dbc
from firmware_iface.serial_protocol import (
    WIRE_LEN,
    Deframer,
    FrameError,
    cobs_decode,
    cobs_encode,
    crc16,
    decode_frame,
    encode_frame,
)

DB = cantools.database.load_file(dbc_path())
NODE = 5
payloads = st.binary(min_size=8, max_size=8)


def test_every_dbc_message_has_a_codec_of_eight_bytes() -> None:
    layouts = load_layouts()
    assert {m.name for m in DB.messages} == set(layouts)
    for m in DB.messages:
        lay = layouts[m.name]
        assert lay.base_id == m.frame_id
        assert lay.codec.size == m.length == 8
        assert lay.names == tuple(s.name for s in sorted(m.signals, key=lambda s: s.start))


@pytest.mark.parametrize("name", [m.name for m in DB.messages])
@settings(max_examples=60, derandomize=True, deadline=None)
@given(data=payloads)
def test_struct_codecs_decode_like_cantools(name: str, data: bytes) -> None:
    """Raw decoding of any 8 bytes agrees with cantools, signal by signal, with the scales."""
    lay = load_layouts()[name]
    ours = dict(zip(lay.names, lay.unpack_raw(data), strict=True))
    theirs = DB.decode_message(lay.base_id, data, decode_choices=False, scaling=False)
    assert ours == theirs
    scaled = DB.decode_message(lay.base_id, data, decode_choices=False)
    for sig in lay.signals:
        assert math.isclose(
            ours[sig.name] * sig.scale + sig.offset, scaled[sig.name], rel_tol=1e-12, abs_tol=1e-12
        )


def test_state_position_round_trip_and_cantools_encoding() -> None:
    msg = cp.StatePosition(
        (0.01234, -0.0421, 0.07), int(cp.Status.ENGAGED | cp.Status.MOTORS_ON), 201
    )
    can_id, data = cp.encode(msg, NODE)
    assert can_id == 0x180 + NODE
    expected = DB.encode_message(
        "DEVICE_STATE_POS",
        {"pos_x": 0.01234, "pos_y": -0.0421, "pos_z": 0.07, "status": 3, "counter": 201},
    )
    assert data == expected
    back = cp.decode(can_id, data, NODE)
    assert isinstance(back, cp.StatePosition)
    assert back.status == 3 and back.counter == 201
    for a, b in zip(back.position_m, msg.position_m, strict=True):
        assert abs(a - b) <= cp.POSITION_LSB_M / 2 + 1e-15


def test_state_force_command_heartbeat_round_trip() -> None:
    force = cp.StateForce((1.5, -2.25, 0.001), 0b101, 7)
    cmd_pos = cp.Command(cp.Mode.POSITION, (0.02, -0.01, 0.0), 255)
    cmd_force = cp.Command(cp.Mode.FORCE, (3.0, -8.0, 0.5), 0)
    hb = cp.Heartbeat(
        cp.NodeState.ACTIVE, cp.PROTOCOL_VERSION, int(cp.Fault.WORKSPACE_LIMIT), 123456789
    )
    for msg, base in ((force, 0x280), (cmd_pos, 0x200), (cmd_force, 0x200), (hb, 0x700)):
        can_id, data = cp.encode(msg, NODE)
        assert can_id == base + NODE and len(data) == 8
        back = cp.decode(can_id, data, NODE)
        assert type(back) is type(msg)
        if isinstance(msg, cp.Heartbeat):
            assert back == msg
            continue
        vec = "force_n" if isinstance(msg, cp.StateForce) else "values"
        assert getattr(back, vec) == pytest.approx(getattr(msg, vec), abs=1e-12)
        assert back.counter == msg.counter
    decoded = DB.decode_message(0x200, cp.encode(cmd_force, NODE)[1])
    assert decoded["mode"] == "FORCE"
    assert decoded["value_x"] * cp.FORCE_LSB_N == pytest.approx(3.0)


def test_values_saturate_and_nan_encodes_as_zero() -> None:
    _, data = cp.encode(cp.StatePosition((1.0, -1.0, math.nan), 0, 0), NODE)
    back = cp.decode(0x180 + NODE, data, NODE)
    assert back.position_m == pytest.approx((0.32767, -0.32768, 0.0))
    _, data = cp.encode(cp.Command(cp.Mode.FORCE, (math.inf, -math.inf, 0.0), 0), NODE)
    assert cp.decode(0x200 + NODE, data, NODE).values == pytest.approx((32.767, -32.768, 0.0))


def test_idle_command_carries_no_values() -> None:
    _, data = cp.encode(cp.Command(cp.Mode.IDLE, (1.0, 2.0, 3.0), 9), NODE)
    assert cp.decode(0x200 + NODE, data, NODE).values == (0.0, 0.0, 0.0)


def test_other_nodes_are_ignored_and_bad_frames_raise_decode_error() -> None:
    _, data = cp.encode(cp.StateForce((0.0, 0.0, 0.0), 0, 0), NODE)
    assert cp.decode(0x280 + NODE + 1, data, NODE) is None
    with pytest.raises(cp.DecodeError):
        cp.decode(0x280 + NODE, data[:7], NODE)
    with pytest.raises(cp.DecodeError):
        cp.decode(0x200 + NODE, bytes([7]) + bytes(7), NODE)
    with pytest.raises(cp.DecodeError):
        cp.decode(0x700 + NODE, bytes([9]) + bytes(7), NODE)


@pytest.mark.parametrize(
    ("prev", "cur", "gap"),
    [(None, 9, 0), (5, 6, 0), (5, 8, 2), (255, 0, 0), (250, 3, 8), (5, 5, -1), (5, 3, -3)],
)
def test_counter_gap(prev: int | None, cur: int, gap: int) -> None:
    assert cp.counter_gap(prev, cur) == gap


def test_crc16_ccitt_false_check_value() -> None:
    assert crc16(b"123456789") == 0x29B1
    assert crc16(b"") == 0xFFFF


@pytest.mark.parametrize(
    ("raw", "encoded"),
    [
        (b"\x00", b"\x01\x01"),
        (b"\x00\x00", b"\x01\x01\x01"),
        (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
        (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
        (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
        (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255)) + b"\x01"),
    ],
)
def test_cobs_reference_vectors(raw: bytes, encoded: bytes) -> None:
    assert cobs_encode(raw) == encoded
    assert cobs_decode(encoded) == raw


@settings(max_examples=300, derandomize=True, deadline=None)
@given(st.binary(max_size=600))
def test_cobs_round_trip_has_no_zero_bytes(data: bytes) -> None:
    enc = cobs_encode(data)
    assert 0 not in enc
    assert cobs_decode(enc) == data


def test_serial_frame_layout_byte_by_byte() -> None:
    """docs/wire.md: id LE, payload, CRC LE over id + payload, COBS, one 0x00."""
    can_id, data = cp.encode(cp.StatePosition((0.01, -0.02, 0.0), 3, 7), NODE)
    wire = encode_frame(can_id, data)
    assert len(wire) == WIRE_LEN == 14 and wire[-1] == 0
    packet = cobs_decode(wire[:-1])
    assert packet[:2] == can_id.to_bytes(2, "little")
    assert packet[2:10] == data
    assert int.from_bytes(packet[10:], "little") == crc16(packet[:10])
    assert decode_frame(wire[:-1]) == (can_id, data)


def test_every_single_bit_flip_is_caught() -> None:
    wire = encode_frame(*cp.encode(cp.StateForce((1.0, 2.0, 3.0), 1, 2), NODE))
    for i in range(len(wire) - 1):
        for bit in range(8):
            bad = bytearray(wire)
            bad[i] ^= 1 << bit
            d = Deframer()
            frames = list(d.feed(bytes(bad)))
            assert frames == [] and d.bad >= 1, (i, bit)


def test_deframer_resynchronises_after_garbage_and_split_reads() -> None:
    frame = encode_frame(*cp.encode(cp.StateForce((1.0, 2.0, 3.0), 1, 2), NODE))
    d = Deframer()
    stream = b"\x13\x37garbage\x00" + frame + frame
    got = []
    for i in range(0, len(stream), 5):
        got += list(d.feed(stream[i : i + 5]))
    assert len(got) == 2 and d.good == 2 and d.bad == 1


def test_deframer_discards_a_runaway_stream() -> None:
    d = Deframer()
    assert list(d.feed(b"\x01" * 5000)) == []
    assert d.bad == 1
    frame = encode_frame(*cp.encode(cp.StateForce((0.0, 0.0, 0.0), 0, 0), NODE))
    assert len(list(d.feed(b"\x00" + frame))) == 1


def test_frame_error_on_wrong_length_packet() -> None:
    with pytest.raises(FrameError):
        decode_frame(cobs_encode(b"\x01\x02\x03"))


def test_parse_dbc_refuses_what_the_codecs_cannot_do() -> None:
    text = 'BO_ 1 M: 8 X\n SG_ a : 0|12@1+ (1,0) [0|1] "" Y\n SG_ b : 12|52@1+ (1,0) [0|1] "" Y\n'
    with pytest.raises(ValueError, match="byte-aligned"):
        parse_dbc(text)
    big_endian = 'BO_ 1 M: 8 X\n SG_ a : 7|64@0+ (1,0) [0|1] "" Y\n'
    with pytest.raises(ValueError, match="little-endian"):
        parse_dbc(big_endian)
