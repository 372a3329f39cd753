"""moteus over CAN-FD (issue 28): the double answers the official ``moteus`` library, our bus's
frames are the library's own, and the joint device renders torque, commands positions and
reports the controllers' faults through them.

The library is the client wherever the wire is checked: its ``Controller.make_*`` builds every
request, ``moteus.Transport`` gives it its CAN id, and ``moteus.protocol.parse_registers`` reads
every reply, so a test passes only when the double speaks moteus's wire, not ours; and our
frames are compared byte for byte with the library's for drawn set points.
"""

from __future__ import annotations

import itertools
import math

import can
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

moteus = pytest.importorskip("moteus")

from moteus import multiplex as mp  # noqa: E402
from moteus.protocol import Mode, Register, parse_registers, parse_reply  # noqa: E402

from ebsm.params import ParamError  # noqa: E402
from firmware_iface.can_protocol import Mode as DeviceMode  # noqa: E402
from firmware_iface.joint_config import bus_from_params  # noqa: E402
from firmware_iface.moteus_joints import (  # noqa: E402
    MoteusBus,
    arbitration_id,
    library_frame,
    parsed_reply,
)
from firmware_iface.params import DeviceParams  # noqa: E402
from sim_device.emulator import FirmwareHost, lockstep_rig  # noqa: E402
from sim_device.endpoints import VirtualCanEndpoint  # noqa: E402
from sim_device.moteus_double import (  # noqa: E402
    ControllerParams,
    MoteusDouble,
    encode_reply,
    padded,
)

DT = 0.001
_channels = itertools.count()
MOTEUS = DeviceParams(protocol="moteus", joint_ids=[1, 2, 3])


class Wire:
    """The double hosted on a virtual CAN-FD bus and a client (the library's frames) on it."""

    def __init__(self, params: ControllerParams | None = None) -> None:
        channel = f"moteus-test-{next(_channels)}"
        self.double = MoteusDouble(MOTEUS, params=params)
        self.host = FirmwareHost(self.double, VirtualCanEndpoint(channel))
        self.host.open()
        self.client = can.Bus(interface="virtual", channel=channel, fd=True)

    def send(self, command) -> None:
        can_id, data = library_frame(command)
        self.client.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=True,
                                     is_fd=True, bitrate_switch=True))

    def exchange(self, command, steps: int = 1):
        """Send ``command``, step the double, return the reply as the library parses it."""
        self.send(command)
        for _ in range(steps):
            self.host.tick(DT)
        msg = self.client.recv(timeout=0.5)
        if msg is None:
            return None
        assert (msg.arbitration_id >> 8) & 0x7F == command.destination
        return parse_registers(bytes(msg.data))

    def close(self) -> None:
        self.client.shutdown()
        self.host.close()


@pytest.fixture
def wire():
    w = Wire()
    yield w
    w.close()


# -- our frames are the library's ------------------------------------------------------------


def test_can_ids_and_padding_are_the_librarys_transport_frames() -> None:
    transport = moteus.Transport([])
    for source, prefix, dest in ((0, 0, 1), (5, 0x123, 7), (0, 0x1FFF, 126)):
        c = moteus.Controller(dest, source_can_id=source, can_prefix=prefix)
        for cmd in (c.make_stop(), c.make_stop(query=True), c.make_query(),
                    c.make_position(position=math.nan, feedforward_torque=0.3, kp_scale=0.0,
                                    kd_scale=0.0, query=True)):
            theirs = transport._command_to_frame(cmd)
            can_id, data = library_frame(cmd)
            assert can_id == theirs.arbitration_id
            assert theirs.is_extended_id == (can_id > 0x7FF)  # as our links send it
            dlc = moteus.transport_device.TransportDevice()._round_up_dlc(len(cmd.data))
            assert data == bytes(cmd.data) + b"\x50" * (dlc - len(cmd.data))


_floats = st.floats(-50.0, 50.0, allow_nan=False, width=32)


@given(st.tuples(_floats, _floats, _floats), st.tuples(_floats, _floats, _floats))
def test_every_command_frame_is_the_librarys_for_its_set_point(torques, positions) -> None:
    bus = MoteusBus([1, 2, 3], source_id=0, can_prefix=0x42, max_torque_nm=0.6,
                    watchdog_s=0.05)
    for (can_id, data), c, tau in zip(bus.torque_frames(torques), bus.controllers, torques,
                                      strict=True):
        assert (can_id, data) == library_frame(c.make_position(
            position=math.nan, velocity=0.0, feedforward_torque=tau, kp_scale=0.0,
            kd_scale=0.0, maximum_torque=0.6, watchdog_timeout=0.05, query=True))
    frames = bus.position_frames(positions, torques)
    for (can_id, data), c, q, tau in zip(frames, bus.controllers, positions, torques,
                                         strict=True):
        assert (can_id, data) == library_frame(c.make_position(
            position=q / (2 * math.pi), velocity=0.0, feedforward_torque=tau, kp_scale=1.0,
            kd_scale=1.0, maximum_torque=0.6, watchdog_timeout=0.05, query=True))
    assert all(t.from_template for t in bus.torque_templates + bus.position_templates)
    assert [f[0] for f in bus.disarm_frames()] == [arbitration_id(c.make_stop(query=True))
                                                   for c in bus.controllers]


_regs = st.one_of(st.floats(-100.0, 100.0, width=32), st.just(math.nan))


@given(st.sampled_from([0, 1, 9, 10, 11]), _regs, _regs, _regs, st.integers(0, 127))
def test_replies_read_as_the_library_reads_them(mode, pos, vel, torque, fault) -> None:
    reads = [(0x000, mp.INT8, mode), (0x001, mp.F32, pos), (0x002, mp.F32, vel),
             (0x003, mp.F32, torque), (0x00D, mp.INT8, 24), (0x00E, mp.INT8, 30),
             (0x00F, mp.INT8, fault)]
    data = padded(encode_reply(reads))
    theirs = parse_reply(data)
    ours = parsed_reply(data)
    assert ours[0] == theirs[Register.MODE] and ours[4] == theirs[Register.FAULT]
    for got, reg in zip(ours[1:4], (Register.POSITION, Register.VELOCITY, Register.TORQUE),
                        strict=True):
        assert (math.isnan(got) and math.isnan(theirs[reg])) or got == theirs[reg]
    other = padded(encode_reply([(0x000, mp.INT8, mode), (0x001, mp.INT16, 0.25)]))
    assert parsed_reply(other)[:2] == (mode, pytest.approx(0.25))  # through parse_reply
    with pytest.raises(ValueError):
        parsed_reply(bytes([0x77, 0x00]))


# -- the double answers the library -----------------------------------------------------------


def test_position_mode_with_zero_gains_applies_the_feedforward_torque(wire: Wire) -> None:
    c = moteus.Controller(2)
    reply = wire.exchange(c.make_position(
        position=math.nan, velocity=0.0, feedforward_torque=0.1, kp_scale=0.0, kd_scale=0.0,
        maximum_torque=1.0, watchdog_timeout=0.05, query=True))
    assert reply.response[Register.MODE] == Mode.POSITION
    assert wire.double.torques_nm == pytest.approx([0.0, 0.1, 0.0], abs=1e-6)
    reply = wire.exchange(c.make_query())
    assert reply.response[Register.TORQUE] == pytest.approx(0.1, abs=1e-6)
    assert reply.response[Register.VELOCITY] > 0  # the joint accelerates under it


def test_maximum_torque_clamps_the_command(wire: Wire) -> None:
    wire.exchange(moteus.Controller(1).make_position(
        position=math.nan, feedforward_torque=-5.0, kp_scale=0.0, kd_scale=0.0,
        maximum_torque=0.04, query=True))
    assert wire.double.torques_nm[0] == pytest.approx(-0.04, abs=1e-6)


def test_queries_in_every_resolution_read_the_controllers_state(wire: Wire) -> None:
    """The library's scaling of int8/int16/int32/float replies agrees with the double's."""
    wire.double.physics.q_rad = (2.0 * math.pi * 0.3712, 0.0, 0.0)
    wire.double.physics.physics.qdot_radps = (2.0 * math.pi * -1.25, 0.0, 0.0)
    controller = wire.double.controllers[0]
    halves = {mp.INT8: (0.005, 0.05), mp.INT16: (0.00005, 0.000125), mp.INT32: (5e-6, 5e-6),
              mp.F32: (1e-6, 1e-6)}  # half a step of position and velocity in each resolution
    for resolution, (pos_tol, vel_tol) in halves.items():
        wire.host.tick(DT)
        qr = moteus.QueryResolution()
        qr.position = qr.velocity = qr.torque = qr.q_current = qr.d_current = resolution
        expected = controller.position_rev, controller.velocity_rev_s  # what it will answer
        reply = wire.exchange(moteus.Controller(1, query_resolution=qr).make_query())
        assert reply.response[Register.POSITION] == pytest.approx(expected[0], abs=pos_tol)
        assert reply.response[Register.VELOCITY] == pytest.approx(expected[1], abs=vel_tol)
        assert reply.response[Register.MODE] == Mode.STOPPED
        assert reply.response[Register.FAULT] == 0
        assert reply.response[Register.VOLTAGE] == pytest.approx(24.0, abs=0.5)
    assert controller.position_rev == pytest.approx(0.3712, abs=0.05)
    assert controller.velocity_rev_s < -1.0


def test_current_mode_renders_kt_times_q_current() -> None:
    w = Wire(params=ControllerParams(torque_constant_nm_per_a=0.08))
    try:
        qr = moteus.QueryResolution()
        qr.q_current = mp.F32
        c = moteus.Controller(1, query_resolution=qr)
        reply = w.exchange(c.make_current(d_A=0.0, q_A=1.5, query=True))
        assert reply.response[Register.MODE] == Mode.CURRENT
        assert w.double.torques_nm[0] == pytest.approx(0.12, abs=1e-6)
        reply = w.exchange(c.make_query())
        assert reply.response[Register.Q_CURRENT] == pytest.approx(1.5, abs=1e-5)
    finally:
        w.close()


def test_own_position_loop_holds_the_commanded_angle(wire: Wire) -> None:
    c = moteus.Controller(1)
    for _ in range(1500):
        wire.exchange(c.make_position(position=0.1, velocity=0.0, kp_scale=1.0, kd_scale=1.0,
                                      watchdog_timeout=0.05, query=True))
    assert wire.double.physics.q_rad[0] == pytest.approx(2 * math.pi * 0.1, abs=0.01)


def test_the_command_timeout_stops_the_motor_until_a_stop(wire: Wire) -> None:
    c = moteus.Controller(1)
    drive = c.make_position(position=math.nan, feedforward_torque=0.02, kp_scale=0.0,
                            kd_scale=0.0, watchdog_timeout=0.01, query=True)
    assert wire.exchange(drive).response[Register.MODE] == Mode.POSITION
    for _ in range(12):  # 12 ms without a command
        wire.host.tick(DT)
    reply = wire.exchange(drive)  # a late command does not revive it
    assert reply.response[Register.MODE] == Mode.TIMEOUT
    assert wire.double.torques_nm[0] == 0.0
    assert wire.exchange(c.make_stop(query=True)).response[Register.MODE] == 0
    assert wire.exchange(drive).response[Register.MODE] == Mode.POSITION
    assert wire.double.torques_nm[0] == pytest.approx(0.02, abs=1e-6)


def test_a_command_without_watchdog_timeout_uses_default_timeout_s() -> None:
    w = Wire(params=ControllerParams(default_timeout_s=0.005))
    try:
        c = moteus.Controller(1)
        w.exchange(c.make_position(position=math.nan, feedforward_torque=0.01, kp_scale=0.0,
                                   kd_scale=0.0, query=True))
        for _ in range(6):
            w.host.tick(DT)
        assert w.exchange(c.make_query()).response[Register.MODE] == Mode.TIMEOUT
    finally:
        w.close()


def test_a_fault_holds_with_its_code_until_a_stop(wire: Wire) -> None:
    c = moteus.Controller(1)
    wire.double.controllers[0].inject_fault(33)
    reply = wire.exchange(c.make_position(position=math.nan, feedforward_torque=0.02,
                                          kp_scale=0.0, kd_scale=0.0, query=True))
    assert reply.response[Register.MODE] == Mode.FAULT
    assert reply.response[Register.FAULT] == 33
    assert wire.double.torques_nm[0] == 0.0
    reply = wire.exchange(c.make_stop(query=True))
    assert (reply.response[Register.MODE], reply.response[Register.FAULT]) == (0, 0)


def test_unknown_registers_get_read_errors_and_garbage_is_counted(wire: Wire) -> None:
    reply = wire.exchange(moteus.Controller(1).make_custom_query({0x200: mp.INT8}))
    assert reply.errors == [(0x200, 1)]
    wire.client.send(can.Message(arbitration_id=0x8001, is_extended_id=True, is_fd=True,
                                 data=bytes([0x01, 0x00, 0x0A, 0x0C])))  # a write cut short
    wire.client.send(can.Message(arbitration_id=0x8001, is_extended_id=True, is_fd=True,
                                 data=bytes([0x77, 0x00])))  # no such subframe
    wire.host.tick(DT)
    assert wire.double.health.bad_frames == 2
    assert wire.client.recv(timeout=0.0) is None


def test_no_reply_without_the_reply_bit_and_none_to_other_ids(wire: Wire) -> None:
    assert wire.exchange(moteus.Controller(1).make_stop()) is None
    assert wire.exchange(moteus.Controller(9).make_query()) is None
    assert wire.double.health.foreign_frames == 1


# -- the joint device on moteus joints --------------------------------------------------------


class Rig:
    """A joint device on the moteus double in lockstep (memory wire, one simulated clock)."""

    def __init__(self, params: DeviceParams = MOTEUS) -> None:
        self.now = [0.0]
        self.host, self.device = lockstep_rig(f"moteus-rig-{next(_channels)}", params,
                                              lambda: self.now[0])
        self.double: MoteusDouble = self.host.firmware  # type: ignore[assignment]

    def tick(self, mode: DeviceMode = DeviceMode.IDLE, values=(0.0, 0.0, 0.0),
             master: bool = True) -> None:
        self.host.tick(DT)
        self.now[0] += DT
        if master:
            self.device.poll(self.now[0])
            self.device.send(mode, values)

    def until(self, what, limit_s: float, **command) -> float:
        """Tick until ``what()``; the simulated time it took (s), failing beyond ``limit_s``."""
        start = self.now[0]
        while not what():
            assert self.now[0] - start <= limit_s + 1e-9, f"not within {limit_s} s"
            self.tick(**command)
        return self.now[0] - start

    def close(self) -> None:
        self.device.close()
        self.host.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


FORCE = {"mode": DeviceMode.FORCE, "values": (0.5, -0.2, 0.1)}


def test_forces_render_as_j_transpose_through_the_controllers(rig: Rig) -> None:
    rig.until(lambda: rig.device.ok and rig.double.engaged, 0.05, **FORCE)
    for _ in range(20):
        rig.tick(**FORCE)
    J = rig.device.jacobian
    expected = np.asarray(J).T @ np.array(FORCE["values"])
    assert rig.double.torques_nm == pytest.approx(expected, rel=1e-5)
    speed = float(np.linalg.norm(rig.double.physics.velocity_mps))  # the state is a tick old
    assert rig.device.state.position_m == pytest.approx(rig.double.physics.position_m,
                                                        abs=1.5 * speed * DT + 1e-6)
    assert rig.device.bus.report()["from_templates"]


def test_positions_go_through_the_inverse_kinematics_to_the_controllers_position_loop() -> None:
    r = Rig(DeviceParams(protocol="moteus", joint_ids=[1, 2, 3], moteus_kp=40.0,
                         moteus_kd=0.5, motor_torque_limit=0.5))
    try:
        target = (0.01, -0.005, 0.004)
        for _ in range(800):
            r.tick(DeviceMode.POSITION if r.device.ok else DeviceMode.IDLE, target)
        assert r.double.physics.position_m == pytest.approx(target, abs=2e-4)
        assert [c.mode for c in r.double.controllers] == [10, 10, 10]
    finally:
        r.close()


def test_idle_stops_the_controllers_and_queries_them(rig: Rig) -> None:
    rig.until(lambda: rig.double.engaged, 0.05, **FORCE)
    rig.tick()
    rig.tick()
    assert [c.mode for c in rig.double.controllers] == [0, 0, 0]
    replies = rig.double.health.replies
    for _ in range(10):
        rig.tick()
    assert rig.device.ok and rig.double.health.replies == replies + 30


@pytest.mark.parametrize(("inject", "code"), [
    (lambda d: d.controllers[1].inject_fault(33), "FAULT (fault code 33)"),
    (lambda d: d.muted.add(2), "no reply"),
])
def test_a_controller_fault_or_silence_is_a_fault_within_10_ms_and_recovers(
        rig: Rig, inject, code: str) -> None:
    rig.until(lambda: rig.device.ok and rig.double.engaged, 0.05, **FORCE)
    inject(rig.double)
    took = rig.until(lambda: not rig.device.ok, 0.010, **FORCE)
    rig.until(lambda: code in rig.device.health.fault_reason, 0.010 - took, **FORCE)
    rig.double.muted.clear()
    rig.until(lambda: rig.device.ok and rig.double.engaged, 1.0, **FORCE)


def test_the_controllers_own_timeout_stops_a_stalled_master_and_it_recovers(rig: Rig) -> None:
    rig.until(lambda: rig.device.ok and rig.double.engaged, 0.05, **FORCE)
    timeout = MOTEUS.watchdog_ms / 1000.0
    for _ in range(round(timeout / DT) + 5):  # the master stalls: nothing sent
        rig.tick(master=False)
    assert [c.mode for c in rig.double.controllers] == [11, 11, 11]
    assert rig.double.torques_nm.tolist() == [0.0, 0.0, 0.0]
    took = rig.until(lambda: not rig.device.ok, 0.010, **FORCE)
    assert "TIMEOUT" in rig.device.health.fault_reason and took <= 0.010
    rig.until(lambda: rig.device.ok and rig.double.engaged, 1.0, **FORCE)


def test_close_stops_every_controller(rig: Rig) -> None:
    rig.until(lambda: rig.double.engaged, 0.05, **FORCE)
    rig.device.close()
    rig.host.tick(DT)
    assert [c.mode for c in rig.double.controllers] == [0, 0, 0]


@pytest.mark.parametrize(("keys", "message"), [
    ({"joint_ids": [0, 1, 2]}, "joint_ids must be moteus CAN ids 1-126"),
    ({"joint_ids": [1, 2, 3], "moteus_source_id": 2}, "moteus_source_id must be no joint's id"),
])
def test_bad_moteus_keys_are_one_line(keys: dict, message: str) -> None:
    with pytest.raises(ParamError, match=message) as info:
        DeviceParams(protocol="moteus", **keys)
    assert "\n" not in str(info.value)


def test_the_bus_of_the_config_is_the_moteus_bus() -> None:
    bus = bus_from_params(DeviceParams(protocol="moteus", joint_ids=[4, 5, 6],
                                       moteus_can_prefix=3, motor_torque_limit=0.7))
    assert isinstance(bus, MoteusBus) and bus.ids == [4, 5, 6]
    assert bus.torque_frames((0.0, 0.0, 0.0))[0][0] == (3 << 16) | 0x8000 | 4
    assert bus.frame_lengths() == {"torque": 48, "position": 48, "query": 6, "reply": 24}
