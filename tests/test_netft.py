"""ATI Net F/T over RDT (issue 28): the byte layout against vectors written by hand from ATI's
description of RDT (9620-05-NET FT, "UDP Interface Using RDT"; ATI's NetFTRDTPacket.java),
the sensor-to-handle transform, and the client against the simulated box on 127.0.0.1, its
faults reported within 10 ms of simulated time."""

from __future__ import annotations

import math
import select
import socket
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_iface.joints import SensorFault
from firmware_iface.netft import (
    SET_SOFTWARE_BIAS,
    START_BUFFERED,
    START_REALTIME,
    STATUS_ERROR,
    STOP_STREAMING,
    Calibration,
    NetFtSensor,
    RdtError,
    RdtRecord,
    SensorMount,
    calibration_from_xml,
    parse_records,
    rdt_request,
    rotation_from_rpy_deg,
    sequence_gap,
)
from firmware_iface.params import DeviceParams
from haptic.config import ConfigError, parse
from sim_device.netft_double import BoxParams, NetFtBox

DT = 0.001
_KEYS = {"address": "netft_address", "port": "netft_port", "http_port": "netft_http_port",
         "calibration": "netft_calibration", "bias_on_open": "netft_bias_on_open",
         "force_range_n": "netft_force_range", "torque_range_nm": "netft_torque_range",
         "rotation_rpy_deg": "netft_rotation_rpy_deg", "offset_m": "netft_offset",
         "http_timeout_s": "netft_http_timeout_s"}


def netft(silence_s: float = 0.005, **keys: object) -> DeviceParams:
    """``[device]`` with a Net F/T and its ``netft_*`` keys (given by their short names)."""
    return DeviceParams(force_sensor="netft", netft_silence_ms=silence_s * 1000.0,
                        **{_KEYS[k]: v for k, v in keys.items()})


# -- the wire, byte for byte -----------------------------------------------------------------


@pytest.mark.parametrize(("command", "count", "wire"), [
    (START_REALTIME, 0, "1234 0002 00000000"),
    (STOP_STREAMING, 0, "1234 0000 00000000"),
    (SET_SOFTWARE_BIAS, 0, "1234 0042 00000000"),
    (START_BUFFERED, 1000, "1234 0003 000003e8"),
    (START_REALTIME, 0x01020304, "1234 0002 01020304"),
])
def test_requests_are_eight_big_endian_bytes(command: int, count: int, wire: str) -> None:
    assert rdt_request(command, count) == bytes.fromhex(wire)


RECORD_HEX = ("00000001" "00000064" "00000000"  # rdt_sequence 1, ft_sequence 100, status 0
              "000f4240" "fff0bdc0" "00000000"  # Fx 1 000 000, Fy -1 000 000, Fz 0
              "000003e8" "7fffffff" "80000000")  # Tx 1000, Ty int32 max, Tz int32 min


def test_a_record_is_36_big_endian_bytes() -> None:
    (record,) = parse_records(bytes.fromhex(RECORD_HEX))
    assert record == RdtRecord(1, 100, 0, (1000000, -1000000, 0, 1000, 2147483647, -2147483648))


def test_the_status_word_is_unsigned_and_buffered_datagrams_hold_several_records() -> None:
    second = "fffffffe" "ffffffff" "80000001" + "00000000" * 6
    first, other = parse_records(bytes.fromhex(RECORD_HEX + second))
    assert other.rdt_sequence == 0xFFFFFFFE and other.ft_sequence == 0xFFFFFFFF
    assert other.status == 0x80000001 and other.status & STATUS_ERROR
    assert first.counts[0] == 1000000


@pytest.mark.parametrize("size", [0, 35, 37, 71])
def test_a_datagram_of_another_length_is_refused(size: int) -> None:
    with pytest.raises(RdtError, match="multiple of 36"):
        parse_records(bytes(size))


@pytest.mark.parametrize(("last", "new", "gap"), [
    (None, 7, 1), (1, 2, 1), (1, 4, 3), (5, 5, 0), (5, 3, -2), (0xFFFFFFFF, 0, 1),
    (0xFFFFFFFE, 1, 3), (0, 0xFFFFFFFF, -1)])
def test_sequence_gaps_wrap_at_32_bits(last: int | None, new: int, gap: int) -> None:
    assert sequence_gap(last, new) == gap


BOX_XML = """<?xml version="1.0" encoding="utf-8"?>
<netft><setcfgsel>0</setcfgsel><cfgnam>Config 1</cfgnam><cfgcpf>1000000</cfgcpf>
<cfgcpt>1000000</cfgcpt><scfgfu>lbf</scfgfu><scfgtu>lbf-in</scfgtu><comrdtrate>7000</comrdtrate>
</netft>"""


def test_counts_per_unit_come_from_netftapi2_xml() -> None:
    cal = calibration_from_xml(BOX_XML)
    assert cal == Calibration(1e6, 1e6, "lbf", "lbf-in")
    assert cal.si_per_count() == pytest.approx([4.4482216152605e-6] * 3
                                               + [0.1129848290276167e-6] * 3)


@pytest.mark.parametrize(("xml", "message"), [
    ("<netft><cfgcpt>1</cfgcpt></netft>", "has no cfgcpf"),
    ("<netft><cfgcpf>x</cfgcpf><cfgcpt>1</cfgcpt><scfgfu>N</scfgfu><scfgtu>N-m</scfgtu>"
     "</netft>", "must be numbers"),
    ("<netft><cfgcpf>1</cfgcpf><cfgcpt>1</cfgcpt><scfgfu>stone</scfgfu><scfgtu>N-m</scfgtu>"
     "</netft>", "force unit must be one of"),
    ("<netft", "is not XML"),
])
def test_a_bad_netftapi2_xml_is_one_line(xml: str, message: str) -> None:
    with pytest.raises(ValueError, match=message) as info:
        calibration_from_xml(xml)
    assert "\n" not in str(info.value)


# -- sensor frame to handle frame ----------------------------------------------------------


def test_rotation_and_offset_by_hand() -> None:
    mount = SensorMount(rotation_from_rpy_deg([0, 0, 90]), np.array([0.0, 0.0, 0.1]))
    force, torque = mount.wrench_in_handle(np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.5]))
    assert force == pytest.approx([0.0, 1.0, 0.0], abs=1e-12)
    # the sensor's own torque turns with it; the force at 0.1 m up adds r x f = (-0.1, 0, 0)
    assert torque == pytest.approx([-0.1, 0.0, 0.5], abs=1e-12)


finite = st.floats(-10.0, 10.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(rpy=st.tuples(*[st.floats(-180, 180)] * 3), offset=st.tuples(*[finite] * 3),
       point=st.tuples(*[finite] * 3), f=st.tuples(*[finite] * 3))
def test_a_force_at_a_point_has_the_same_moment_in_either_frame(rpy, offset, point, f) -> None:
    """A force ``f`` at point ``p`` (sensor frame) is the sensor's wrench ``(f, p x f)``; in the
    handle frame it is the force ``R f`` at ``R p + offset``, whose moment is computed here
    directly."""
    R = rotation_from_rpy_deg(rpy)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    mount = SensorMount(R, np.array(offset))
    p, fs = np.array(point), np.array(f)
    force, torque = mount.wrench_in_handle(np.concatenate([fs, np.cross(p, fs)]))
    assert force == pytest.approx(R @ fs, abs=1e-9)
    assert torque == pytest.approx(np.cross(R @ p + np.array(offset), R @ fs), abs=1e-9)


# -- the client against the box ------------------------------------------------------------


class Rig:
    """A box and a sensor on 127.0.0.1, stepped on one simulated clock."""

    def __init__(self, load=None, box: BoxParams | None = None, **params) -> None:
        self.t = 0.0
        self.wrench = np.zeros(6)
        self.box = NetFtBox(load or (lambda _t: self.wrench), box)
        self.sensor = NetFtSensor(netft(address="127.0.0.1", port=self.box.address[1],
                                              http_port=self.box.http_port, **params),
                                  clock=lambda: self.t)

    def tick(self):
        self.t += DT
        if self.box.serve(self.t):
            select.select([self.sensor.fileno()], [], [], 2.0)
        return self.sensor.poll(self.t)

    def until(self, predicate, limit_s: float = 0.05) -> float:
        start = self.t
        while not predicate(self.tick()):
            assert self.t - start < limit_s, "not within the limit"
        return self.t - start

    def close(self) -> None:
        self.sensor.close()
        self.box.close()


@pytest.fixture
def rig():
    r = Rig(force_range_n=[40.0] * 3, torque_range_nm=[2.0] * 3, bias_on_open=False)
    r.sensor.open()
    yield r
    r.close()


def test_readings_are_the_load_in_the_handle_frame(rig: Rig) -> None:
    rig.wrench = np.array([1.5, -2.0, 3.25, 0.01, 0.02, -0.03])
    reading = rig.tick()
    assert reading.force_n == pytest.approx((1.5, -2.0, 3.25), abs=1e-6)
    assert reading.torque_nm == pytest.approx((0.01, 0.02, -0.03), abs=1e-6)
    assert reading.fault == SensorFault(0) and reading.status == 0
    for _ in range(10):
        rig.tick()
    h = rig.sensor.health
    for _ in range(100):  # what is still on its way over loopback
        if h.records == rig.box.records_sent:
            break
        select.select([rig.sensor.fileno()], [], [], 0.05)
        rig.sensor.poll(rig.t)
    # 7 kHz from the start request's arrival at 1 ms: 1 record then 7 a millisecond
    assert h.records == rig.box.records_sent == 1 + 7 * 10
    assert h.lost == 0 and h.reordered == 0


def test_mounted_rotated_and_offset() -> None:
    r = Rig(rotation_rpy_deg=[180.0, 0.0, 0.0], offset_m=[0.0, 0.0, -0.05], bias_on_open=False)
    r.sensor.open()
    try:
        r.wrench = np.array([0.0, 2.0, 1.0, 0.0, 0.0, 0.0])
        reading = r.tick()
        assert reading.force_n == pytest.approx((0.0, -2.0, -1.0), abs=1e-6)
        assert reading.torque_nm == pytest.approx((-0.1, 0.0, 0.0), abs=1e-6)
    finally:
        r.close()


def test_bias_on_open_zeroes_the_preload_and_bias_takes_a_new_zero() -> None:
    r = Rig()
    r.wrench = np.array([0.0, 0.0, -4.0, 0.0, 0.0, 0.0])  # the handle's weight
    r.sensor.open()
    try:
        assert r.tick().force_n == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
        r.wrench = np.array([1.0, 0.0, -4.0, 0.0, 0.0, 0.0])
        assert r.tick().force_n == pytest.approx((1.0, 0.0, 0.0), abs=1e-6)
        r.sensor.bias()
        assert r.tick().force_n == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
    finally:
        r.close()


def test_counts_per_unit_read_from_the_boxs_xml() -> None:
    r = Rig(box=BoxParams(counts_per_force=500000.0, counts_per_torque=2000.0, force_unit="lbf",
                          torque_unit="lbf-in"), calibration="box", bias_on_open=False)
    r.sensor.open()
    try:
        assert r.sensor.calibration == Calibration(500000.0, 2000.0, "lbf", "lbf-in")
        r.wrench = np.array([10.0, 0.0, 0.0, 0.0, 0.0, 0.5])  # N and N m on the sensor
        reading = r.tick()
        assert reading.force_n == pytest.approx((10.0, 0.0, 0.0), abs=1e-5)
        assert reading.torque_nm == pytest.approx((0.0, 0.0, 0.5), abs=1e-4)
    finally:
        r.close()


def test_an_unreachable_xml_is_one_line() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nobody listens here
    sensor = NetFtSensor(netft(address="127.0.0.1", http_port=port, calibration="box",
                                     http_timeout_s=1.0))
    with pytest.raises(ValueError, match=r"cannot read http://127\.0\.0\.1") as info:
        sensor.open()
    assert "\n" not in str(info.value)


def test_loss_and_reordering_are_counted_and_old_records_dropped() -> None:
    box = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    box.bind(("127.0.0.1", 0))
    t = [0.0]
    sensor = NetFtSensor(netft(address="127.0.0.1", port=box.getsockname()[1],
                                     bias_on_open=False), clock=lambda: t[0])
    sensor.open()
    try:
        request, client = box.recvfrom(64)
        assert request == bytes.fromhex("1234 0002 00000000")
        for seq, fx in ((1, 10), (2, 20), (5, 50), (4, 40), (6, 60)):
            box.sendto(struct.pack(">III6i", seq, seq, 0, fx, 0, 0, 0, 0, 0), client)
        box.sendto(b"\x00" * 20, client)
        for _ in range(100):
            select.select([sensor.fileno()], [], [], 0.1)
            reading = sensor.poll(0.0)
            if sensor.health.datagrams == 6:
                break
        h = sensor.health
        assert (h.records, h.lost, h.reordered, h.bad_datagrams) == (4, 2, 1, 1)
        assert reading.force_n[0] == pytest.approx(60e-6)
    finally:
        sensor.close()
        box.close()


def test_silence_is_reported_within_10_ms_and_the_stream_restarts(rig: Rig) -> None:
    rig.until(lambda r: r is not None and r.fault == SensorFault(0))
    rig.box.stalled = True
    took = rig.until(lambda r: r.fault & SensorFault.SILENT)
    assert took <= 0.010
    rig.box.stalled = False
    rig.until(lambda r: r.fault == SensorFault(0))
    rig.box.reset()  # the box powers up again: no stream until asked
    rig.until(lambda r: r.fault & SensorFault.SILENT)
    starts = rig.sensor.health.starts
    rig.until(lambda r: r.fault == SensorFault(0), limit_s=1.0)  # within restart_s and a bit
    assert rig.sensor.health.starts == starts + 1


def test_saturation_is_reported_within_10_ms_and_clears(rig: Rig) -> None:
    rig.until(lambda r: r is not None and r.fault == SensorFault(0))
    rig.wrench = np.array([0.0, 0.0, 55.0, 0.0, 0.0, 0.0])  # beyond the 40 N range
    took = rig.until(lambda r: r.fault & SensorFault.SATURATED)
    assert took <= 0.010
    rig.wrench = np.zeros(6)
    rig.until(lambda r: r.fault == SensorFault(0))


def test_saturation_from_the_range_alone_without_a_status_bit() -> None:
    r = Rig(box=BoxParams(force_range_n=1000.0), force_range_n=[20.0, 20.0, 20.0],
            bias_on_open=False)
    r.sensor.open()
    try:
        r.wrench = np.array([20.5, 0.0, 0.0, 0.0, 0.0, 0.0])
        reading = r.tick()
        assert reading.fault == SensorFault.SATURATED and reading.status == 0
    finally:
        r.close()


def test_a_status_error_is_reported_within_10_ms_and_clears(rig: Rig) -> None:
    rig.until(lambda r: r is not None and r.fault == SensorFault(0))
    rig.box.status_word = STATUS_ERROR | 0x1
    took = rig.until(lambda r: r.fault & SensorFault.STATUS)
    assert took <= 0.010
    assert rig.sensor.poll(rig.t).status == STATUS_ERROR | 0x1
    rig.box.status_word = 0
    rig.until(lambda r: r.fault == SensorFault(0))


def test_close_stops_the_stream(rig: Rig) -> None:
    rig.tick()
    assert rig.box.streaming
    rig.sensor.close()
    rig.box.serve(rig.t + DT)
    assert not rig.box.streaming


def test_the_box_streams_in_real_time_at_its_rdt_rate() -> None:
    box = NetFtBox(lambda t: np.array([math.sin(t), 0, 0, 0, 0, 0]))
    sensor = NetFtSensor(netft(address="127.0.0.1", port=box.address[1],
                                     bias_on_open=False, silence_s=0.5))
    box.start()
    sensor.open()
    try:
        for _ in range(2000):
            select.select([sensor.fileno()], [], [], 0.5)
            sensor.poll()
            if sensor.health.records >= 700:
                break
        assert sensor.health.records >= 700 and sensor.health.reordered == 0
        assert sensor.fault == SensorFault(0)
    finally:
        sensor.close()
        box.close()


@pytest.mark.parametrize(("keys", "message"), [
    ({"netft_offset": [0.0, 0.1]}, "[device] netft_offset must be a list of 3 numbers"),
    ({"netft_rotation_rpy_deg": [0.0, math.nan, 0.0]}, "netft_rotation_rpy_deg must be finite"),
    ({"netft_force_range": [-1.0, 0.0, 0.0]}, "netft_torque_range must be >= 0"),
    ({"netft_port": 0}, "[device] netft_port must be >= 1"),
    ({"force_sensor": "ati"}, "[device] force_sensor must be one of"),
])
def test_bad_netft_keys_are_one_line(keys: dict, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse({"device": {"protocol": "odrive", "force_sensor": "netft", **keys}}, "c.toml")
    assert message in str(info.value) and "\n" not in str(info.value)
    assert str(info.value).startswith("c.toml: [device]")
