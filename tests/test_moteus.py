"""moteus over CAN-FD (issue 28): the double answers the official ``moteus`` library, and our
joints (the library's frames over our bus) render torque, command positions and report faults.

The library is the client wherever the wire is checked: its ``Controller.make_*`` builds every
request, ``moteus.Transport`` gives it its CAN id, and ``moteus.protocol.parse_registers`` reads
every reply, so a test passes only when the double speaks moteus's wire, not ours.
"""

from __future__ import annotations

import itertools
import math

import can
import numpy as np
import pytest

moteus = pytest.importorskip("moteus")

from moteus import multiplex as mp  # noqa: E402
from moteus.protocol import Mode, Register, parse_registers  # noqa: E402

from firmware_iface.joints import JointFault  # noqa: E402
from firmware_iface.moteus_joints import MoteusJoints, MoteusParams, frame  # noqa: E402
from sim_device.joint_physics import RotorPhysics  # noqa: E402
from sim_device.moteus_double import ControllerParams, MoteusDouble  # noqa: E402

DT = 0.001
_channels = itertools.count()


@pytest.fixture
def bus_pair():
    """Two ends of one virtual CAN-FD bus: (the double's, a client's); both shut down after."""
    channel = f"moteus-test-{next(_channels)}"
    ends = [can.Bus(interface="virtual", channel=channel, fd=True) for _ in range(2)]
    yield channel, ends[0], ends[1]
    for end in ends:
        end.shutdown()


def exchange(double: MoteusDouble, client: can.BusABC, command, steps: int = 1):
    """Send ``command`` (a moteus.Command) as its transport would, step the double, and return
    the reply's registers as the library parses them (None: no reply)."""
    client.send(frame(command))
    for _ in range(steps):
        double.step(DT)
    msg = client.recv(timeout=0.5)
    if msg is None:
        return None
    assert (msg.arbitration_id >> 8) & 0x7F == command.destination
    return parse_registers(bytes(msg.data))


def test_frames_are_the_librarys_transport_frames() -> None:
    """Our CAN id and padding are what moteus.Transport and its PythonCan device produce."""
    transport = moteus.Transport([])
    for source, prefix, dest in ((0, 0, 1), (5, 0x123, 7), (0, 0x1FFF, 126)):
        c = moteus.Controller(dest, source_can_id=source, can_prefix=prefix)
        for cmd in (c.make_stop(), c.make_stop(query=True), c.make_query(),
                    c.make_position(position=math.nan, feedforward_torque=0.3, kp_scale=0.0,
                                    kd_scale=0.0, query=True)):
            theirs = transport._command_to_frame(cmd)
            ours = frame(cmd)
            assert ours.arbitration_id == theirs.arbitration_id
            assert ours.is_extended_id == theirs.is_extended_id
            assert ours.is_fd and ours.bitrate_switch
            dlc = moteus.transport_device.TransportDevice()._round_up_dlc(len(cmd.data))
            assert bytes(ours.data) == bytes(cmd.data) + b"\x50" * (dlc - len(cmd.data))


def test_position_mode_with_zero_gains_applies_the_feedforward_torque(bus_pair) -> None:
    _, dbus, client = bus_pair
    double = MoteusDouble(dbus, ids=(1, 2, 3))
    c = moteus.Controller(2)
    reply = exchange(double, client, c.make_position(
        position=math.nan, velocity=0.0, feedforward_torque=0.25, kp_scale=0.0, kd_scale=0.0,
        maximum_torque=1.0, watchdog_timeout=0.05, query=True))
    assert reply.response[Register.MODE] == Mode.POSITION
    assert double.torques_nm == pytest.approx([0.0, 0.25, 0.0], abs=1e-6)
    reply = exchange(double, client, c.make_query())
    assert reply.response[Register.TORQUE] == pytest.approx(0.25, abs=1e-6)
    assert reply.response[Register.VELOCITY] > 0  # the rotor accelerates under it


def test_maximum_torque_clamps_the_command(bus_pair) -> None:
    _, dbus, client = bus_pair
    double = MoteusDouble(dbus, ids=(1,))
    exchange(double, client, moteus.Controller(1).make_position(
        position=math.nan, feedforward_torque=-5.0, kp_scale=0.0, kd_scale=0.0,
        maximum_torque=0.4, query=True))
    assert double.torques_nm[0] == pytest.approx(-0.4, abs=1e-6)


def test_queries_in_every_resolution_read_the_controllers_state(bus_pair) -> None:
    """The library's scaling of int8/int16/int32/float replies agrees with the double's."""
    _, dbus, client = bus_pair
    physics = RotorPhysics.uniform(1)
    physics.position_rad[:] = 2.0 * math.pi * 0.3712
    physics.velocity_rad_s[:] = 2.0 * math.pi * -1.25
    double = MoteusDouble(dbus, ids=(1,), physics=physics)
    controller = double.controllers[0]
    halves = {mp.INT8: (0.005, 0.05), mp.INT16: (0.00005, 0.000125), mp.INT32: (5e-6, 5e-6),
              mp.F32: (1e-6, 1e-6)}  # half a step of position and velocity in each resolution
    for resolution, (pos_tol, vel_tol) in halves.items():
        qr = moteus.QueryResolution()
        qr.position = qr.velocity = qr.torque = qr.q_current = qr.d_current = resolution
        expected = controller.position_rev, controller.velocity_rev_s  # what it will answer
        reply = exchange(double, client, moteus.Controller(1, query_resolution=qr).make_query())
        assert reply.response[Register.POSITION] == pytest.approx(expected[0], abs=pos_tol)
        assert reply.response[Register.VELOCITY] == pytest.approx(expected[1], abs=vel_tol)
        assert reply.response[Register.MODE] == Mode.STOPPED
        assert reply.response[Register.FAULT] == 0
        assert reply.response[Register.VOLTAGE] == pytest.approx(24.0, abs=0.5)
        assert reply.response[Register.Q_CURRENT] == pytest.approx(0.0, abs=1e-6)
    assert controller.position_rev > 0.3712 - 0.01 and controller.velocity_rev_s < -1.0


def test_current_mode_renders_kt_times_q_current(bus_pair) -> None:
    _, dbus, client = bus_pair
    double = MoteusDouble(dbus, ids=(4,), params=ControllerParams(torque_constant_nm_per_a=0.08))
    qr = moteus.QueryResolution()
    qr.q_current = mp.F32
    c = moteus.Controller(4, query_resolution=qr)
    reply = exchange(double, client, c.make_current(d_A=0.0, q_A=2.5, query=True))
    assert reply.response[Register.MODE] == Mode.CURRENT
    assert double.torques_nm[0] == pytest.approx(0.2, abs=1e-6)
    reply = exchange(double, client, c.make_query())
    assert reply.response[Register.Q_CURRENT] == pytest.approx(2.5, abs=1e-5)


def test_own_position_loop_holds_the_commanded_angle(bus_pair) -> None:
    _, dbus, client = bus_pair
    double = MoteusDouble(dbus, ids=(1,))
    c = moteus.Controller(1)
    for _ in range(1500):
        exchange(double, client, c.make_position(position=0.1, velocity=0.0, kp_scale=1.0,
                                                 kd_scale=1.0, watchdog_timeout=0.05,
                                                 query=True))
    assert double.physics.state()[0][0] == pytest.approx(2 * math.pi * 0.1, abs=0.01)


def test_the_command_timeout_stops_the_motor_until_a_stop(bus_pair) -> None:
    _, dbus, client = bus_pair
    double = MoteusDouble(dbus, ids=(1,))
    c = moteus.Controller(1)
    drive = c.make_position(position=math.nan, feedforward_torque=0.2, kp_scale=0.0,
                            kd_scale=0.0, watchdog_timeout=0.01, query=True)
    assert exchange(double, client, drive).response[Register.MODE] == Mode.POSITION
    for _ in range(12):  # 12 ms without a command
        double.step(DT)
    reply = exchange(double, client, drive)  # a late command does not revive it
    assert reply.response[Register.MODE] == Mode.TIMEOUT
    assert double.torques_nm[0] == 0.0
    assert exchange(double, client, c.make_stop(query=True)).response[Register.MODE] == 0
    assert exchange(double, client, drive).response[Register.MODE] == Mode.POSITION
    assert double.torques_nm[0] == pytest.approx(0.2, abs=1e-6)


def test_a_command_without_watchdog_timeout_uses_default_timeout_s(bus_pair) -> None:
    _, dbus, client = bus_pair
    double = MoteusDouble(dbus, ids=(1,), params=ControllerParams(default_timeout_s=0.005))
    c = moteus.Controller(1)
    exchange(double, client, c.make_position(position=math.nan, feedforward_torque=0.1,
                                             kp_scale=0.0, kd_scale=0.0, query=True))
    for _ in range(6):
        double.step(DT)
    assert exchange(double, client, c.make_query()).response[Register.MODE] == Mode.TIMEOUT


def test_a_fault_holds_with_its_code_until_a_stop(bus_pair) -> None:
    _, dbus, client = bus_pair
    double = MoteusDouble(dbus, ids=(1,))
    c = moteus.Controller(1)
    double.controllers[0].inject_fault(33)
    reply = exchange(double, client, c.make_position(position=math.nan, feedforward_torque=0.2,
                                                     kp_scale=0.0, kd_scale=0.0, query=True))
    assert reply.response[Register.MODE] == Mode.FAULT
    assert reply.response[Register.FAULT] == 33
    assert double.torques_nm[0] == 0.0
    reply = exchange(double, client, c.make_stop(query=True))
    assert (reply.response[Register.MODE], reply.response[Register.FAULT]) == (0, 0)


def test_unknown_registers_get_read_errors_and_garbage_is_counted(bus_pair) -> None:
    _, dbus, client = bus_pair
    double = MoteusDouble(dbus, ids=(1,))
    reply = exchange(double, client, moteus.Controller(1).make_custom_query({0x200: mp.INT8}))
    assert reply.errors == [(0x200, 1)]
    client.send(can.Message(arbitration_id=0x8001, is_extended_id=True, is_fd=True,
                            data=bytes([0x01, 0x00, 0x0A, 0x0C])))  # a write cut short
    client.send(can.Message(arbitration_id=0x8001, is_extended_id=True, is_fd=True,
                            data=bytes([0x77, 0x00])))  # no such subframe
    double.step(DT)
    assert double.health.bad_frames == 2
    assert client.recv(timeout=0.0) is None


def test_no_reply_without_the_reply_bit_and_none_to_other_ids(bus_pair) -> None:
    _, dbus, client = bus_pair
    double = MoteusDouble(dbus, ids=(1,))
    assert exchange(double, client, moteus.Controller(1).make_stop()) is None
    assert exchange(double, client, moteus.Controller(9).make_query()) is None
    assert double.health.foreign_frames == 1


# -- our joints: the library's frames over our own bus --------------------------------------


class Rig:
    """MoteusJoints and the double on one virtual bus, on one simulated clock."""

    def __init__(self, channel: str, dbus: can.BusABC, params: MoteusParams | None = None,
                 controller: ControllerParams | None = None) -> None:
        self.t = 0.0
        self.double = MoteusDouble(dbus, ids=(params or MoteusParams()).ids, params=controller)
        self.joints = MoteusJoints(lambda: can.Bus(interface="virtual", channel=channel, fd=True),
                                   params, clock=lambda: self.t)
        self.joints.open()

    def tick(self, torques: list[float] | None = None, positions: list[float] | None = None):
        if torques is not None:
            self.joints.command_torques(torques)
        if positions is not None:
            self.joints.command_positions(positions)
        self.double.step(DT)
        self.t += DT
        return self.joints.poll(self.t)

    def run_until(self, predicate, limit_s: float = 0.05, **command) -> float:
        """Tick until ``predicate()``; the simulated time it took (s)."""
        start = self.t
        while not predicate():
            assert self.t - start < limit_s, "not within the limit"
            self.tick(**command)
        return self.t - start


@pytest.fixture
def rig(bus_pair):
    channel, dbus, _ = bus_pair
    r = Rig(channel, dbus)
    yield r
    r.joints.close()


def test_joints_render_torque_and_report_radians(rig: Rig) -> None:
    rig.joints.enable()
    for _ in range(200):
        states = rig.tick(torques=[0.01, 0.0, -0.02])
    assert rig.joints.fault == JointFault(0)
    q, v = rig.double.physics.state()
    assert np.sign(v).tolist() == [1.0, 0.0, -1.0]
    for j in range(3):  # one tick old, at the protocol's float resolution
        assert states[j].position_rad == pytest.approx(q[j], abs=abs(v[j]) * DT * 1.01 + 1e-6)
        assert states[j].mode == Mode.POSITION
    assert states[0].torque_nm == pytest.approx(0.01, abs=1e-6)


def test_joints_follow_position_commands(rig: Rig) -> None:
    rig.joints.enable()
    target = [0.3, -0.2, 0.0]
    for _ in range(1500):
        states = rig.tick(positions=target)
    assert [s.position_rad for s in states] == pytest.approx(target, abs=0.01)


def test_nothing_drives_before_enable_and_stop_turns_motors_off(rig: Rig) -> None:
    assert rig.joints.command_torques([0.1, 0.1, 0.1]) == 0
    rig.tick()
    assert rig.joints.fault & JointFault.DISABLED
    rig.joints.enable()
    rig.tick(torques=[0.1, 0.1, 0.1])
    assert rig.double.torques_nm == pytest.approx([0.1] * 3, abs=1e-6)
    rig.joints.stop()
    rig.tick()
    assert rig.double.torques_nm.tolist() == [0.0, 0.0, 0.0]
    assert rig.joints.fault & JointFault.DISABLED


def test_a_controller_fault_is_reported_within_10_ms_and_recovers(rig: Rig) -> None:
    rig.joints.enable()
    rig.run_until(lambda: rig.joints.fault == JointFault(0), torques=[0.0] * 3)
    rig.double.controllers[1].inject_fault(33)
    took = rig.run_until(lambda: rig.joints.fault & JointFault.CONTROLLER, torques=[0.0] * 3)
    assert took <= 0.010
    assert rig.joints.poll(rig.t)[1].vendor_fault == 33
    rig.joints.enable()
    took = rig.run_until(lambda: rig.joints.fault == JointFault(0), torques=[0.0] * 3)
    assert took <= 0.010


def test_the_controllers_timeout_is_reported_within_10_ms(bus_pair) -> None:
    channel, dbus, _ = bus_pair
    rig = Rig(channel, dbus, MoteusParams(watchdog_timeout_s=0.02))
    try:
        rig.joints.enable()
        rig.run_until(lambda: rig.joints.fault == JointFault(0), torques=[0.05] * 3)
        for _ in range(25):  # the master stalls: no commands, only its queries
            rig.tick()
        assert rig.double.torques_nm.tolist() == [0.0, 0.0, 0.0]  # the controllers stopped
        rig.joints.command_torques([0.05] * 3)
        took = rig.run_until(lambda: rig.joints.fault & JointFault.TIMEOUT, torques=[0.05] * 3)
        assert took <= 0.010
        rig.joints.enable()
        rig.run_until(lambda: rig.joints.fault == JointFault(0), torques=[0.05] * 3)
        assert rig.double.torques_nm == pytest.approx([0.05] * 3, abs=1e-6)
    finally:
        rig.joints.close()


def test_a_silent_controller_is_reported_within_10_ms(rig: Rig) -> None:
    rig.joints.enable()
    rig.run_until(lambda: rig.joints.fault == JointFault(0), torques=[0.0] * 3)
    rig.double.muted.add(2)
    took = rig.run_until(lambda: rig.joints.fault & JointFault.SILENT, torques=[0.0] * 3)
    assert took <= 0.010
    assert not rig.joints.poll(rig.t)[0].fault
    rig.double.muted.clear()
    rig.run_until(lambda: rig.joints.fault == JointFault(0), torques=[0.0] * 3)


def test_close_stops_every_controller(rig: Rig) -> None:
    rig.joints.enable()
    rig.tick(torques=[0.1, 0.1, 0.1])
    rig.joints.close()
    rig.double.step(DT)
    assert [c.mode for c in rig.double.controllers] == [0, 0, 0]


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"ids": [1, 1, 2]}, "ids must differ"),
    ({"ids": [0, 1]}, "ids must be a list of CAN ids 1..126"),
    ({"ids": "1,2,3"}, "ids must be a list"),
    ({"source_id": 1}, "source_id must be 0..126 and no joint's id"),
    ({"can_prefix": 1 << 13}, "can_prefix must be 0..8191"),
])
def test_bad_moteus_params_are_refused_in_one_line(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message) as info:
        MoteusParams(**kwargs)
    assert "\n" not in str(info.value) and str(info.value).startswith("[device.moteus]")
