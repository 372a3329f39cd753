"""The CAN-FD bus between processes (``interface="udp_loopback"``), and the moteus double served
in a process of its own, answering the official library's own asyncio transport across it."""

from __future__ import annotations

import asyncio
import json
import math
import signal
import socket
import subprocess
import sys
import time

import can
import pytest

GROUP = "239.74.163.2"


def free_port() -> int:
    """A UDP port nobody on 127.0.0.1 is bound to now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def open_bus(port: int, **kwargs) -> can.BusABC:
    return can.Bus(interface="udp_loopback", channel=GROUP, port=port, **kwargs)


def recv_within(bus: can.BusABC, timeout_s: float = 2.0) -> can.Message | None:
    return bus.recv(timeout=timeout_s)


def test_fd_and_classic_frames_reach_every_other_bus_but_not_the_sender() -> None:
    port = free_port()
    a, b, c = open_bus(port), open_bus(port), open_bus(port)
    try:
        fd = can.Message(arbitration_id=0x18001, is_extended_id=True, is_fd=True,
                         bitrate_switch=True, data=bytes(range(48)))
        classic = can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02")
        a.send(fd)
        a.send(classic)
        for other in (b, c):
            got = [recv_within(other), recv_within(other)]
            assert [(m.arbitration_id, bytes(m.data), m.is_fd, m.bitrate_switch) for m in got] == [
                (0x18001, bytes(range(48)), True, True), (0x123, b"\x01\x02", False, False)]
        assert a.recv(timeout=0.05) is None
    finally:
        for bus in (a, b, c):
            bus.shutdown()


def test_another_port_is_another_bus() -> None:
    a, b = open_bus(free_port()), open_bus(free_port())
    try:
        a.send(can.Message(arbitration_id=1, data=b"x"))
        assert b.recv(timeout=0.1) is None
    finally:
        a.shutdown()
        b.shutdown()


def test_a_classic_bus_refuses_fd_frames_and_a_bad_group_is_one_line() -> None:
    bus = open_bus(free_port(), fd=False)
    try:
        with pytest.raises(can.CanOperationError, match="fd=False"):
            bus.send(can.Message(arbitration_id=1, is_fd=True, data=bytes(12)))
    finally:
        bus.shutdown()
    with pytest.raises(can.CanInitializationError, match="multicast group") as info:
        can.Bus(interface="udp_loopback", channel="127.0.0.1", port=free_port())
    assert "\n" not in str(info.value)


@pytest.fixture
def served_double():
    """``python -m sim_device.moteus_serve`` on a fresh port; (port, process), ended after.
    Timeouts are long (0.5 s): a loaded machine must not stop the controllers mid-test."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "sim_device.moteus_serve", "--port", str(port),
                             "--ids", "1,2,3", "--timeout", "0.5"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("ready udp_loopback"), proc.stderr.read()
        yield port, proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_the_library_drives_the_double_in_another_process(served_double) -> None:
    moteus = pytest.importorskip("moteus")
    from moteus.protocol import Mode, Register

    port, proc = served_double

    async def session() -> list:
        transport = moteus.PythonCan(interface="udp_loopback", channel=GROUP, port=port)
        try:
            c = moteus.Controller(2, transport=transport)
            replies = []
            for _ in range(50):
                replies.append(await asyncio.wait_for(c.set_position(
                    position=math.nan, feedforward_torque=0.05, kp_scale=0.0, kd_scale=0.0,
                    watchdog_timeout=0.5, query=True), timeout=2.0))
                await asyncio.sleep(0.002)
            await asyncio.sleep(1.0)  # no command for twice the timeout: it stops
            replies.append(await asyncio.wait_for(c.query(), timeout=2.0))
            replies.append(await asyncio.wait_for(c.set_stop(query=True), timeout=2.0))
            return replies
        finally:
            transport.close()

    replies = asyncio.run(session())
    assert all(r.values[Register.MODE] == Mode.POSITION for r in replies[1:50])
    assert replies[49].values[Register.TORQUE] == pytest.approx(0.05, abs=1e-6)
    assert replies[49].values[Register.VELOCITY] > 0
    assert replies[50].values[Register.MODE] == Mode.TIMEOUT
    assert replies[51].values[Register.MODE] == Mode.STOPPED
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=10)
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["timeouts"] == 1 and summary["replies"] >= 52


def test_our_joints_drive_the_double_in_another_process(served_double) -> None:
    pytest.importorskip("moteus")
    from firmware_iface.joints import JointFault
    from firmware_iface.moteus_joints import MoteusJoints, MoteusParams, bus_factory

    port, _ = served_double
    joints = MoteusJoints(bus_factory("udp_loopback", GROUP, {"port": port}),
                          MoteusParams(watchdog_timeout_s=0.5, stale_s=0.5))
    joints.open()
    try:
        joints.enable()
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            joints.command_torques([0.02, 0.0, -0.02])
            states = joints.poll()
            if joints.fault == JointFault(0) and states[0].velocity_rad_s > 1.0:
                break
            time.sleep(0.001)
        assert joints.fault == JointFault(0)
        assert states[0].velocity_rad_s > 1.0 and states[2].velocity_rad_s < -1.0
        assert states[0].torque_nm == pytest.approx(0.02, abs=1e-6)
    finally:
        joints.close()
