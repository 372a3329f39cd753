"""The CAN-FD bus between processes (``interface="udp_loopback"``), and the moteus double served
in a process of its own (``haptic device emulate --transport udp``), answering the official
library's own asyncio transport and our joint device across it."""

from __future__ import annotations

import asyncio
import math
import signal
import socket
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
def served_double(tmp_path):
    """``haptic device emulate --transport udp`` with three moteus controllers on a fresh port;
    (port, process, config), ended after. Timeouts are long (0.5 s): a loaded machine must not
    stop the controllers mid-test."""
    from test_emulator import emulator

    port = free_port()
    config = tmp_path / "moteus.toml"
    config.write_text('[device]\nprotocol = "moteus"\njoint_ids = [1, 2, 3]\nwatchdog_ms = 500.0\n'
                      "moteus_stale_ms = 500.0\nmaster_watchdog_ms = 500.0\n")
    with emulator("--config", str(config), "--link", f"{GROUP}:{port}") as (proc, where):
        assert where == f"{GROUP}:{port}", proc.stderr.read()
        yield port, proc, config


def test_the_library_drives_the_double_in_another_process(served_double) -> None:
    moteus = pytest.importorskip("moteus")
    from moteus.protocol import Mode, Register

    port, proc, _ = served_double

    async def session() -> list:
        transport = moteus.PythonCan(interface="udp_loopback", channel=GROUP, port=port)
        try:
            c = moteus.Controller(2, transport=transport)
            replies = []
            for _ in range(50):
                replies.append(await asyncio.wait_for(c.set_position(
                    position=math.nan, feedforward_torque=0.002, kp_scale=0.0, kd_scale=0.0,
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
    assert replies[49].values[Register.TORQUE] == pytest.approx(0.002, abs=1e-6)
    assert replies[49].values[Register.VELOCITY] > 0
    assert replies[50].values[Register.MODE] == Mode.TIMEOUT
    assert replies[51].values[Register.MODE] == Mode.STOPPED
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=10) == 0


def test_our_joints_drive_the_double_in_another_process(served_double) -> None:
    pytest.importorskip("moteus")
    from firmware_iface.can_protocol import Mode as DeviceMode
    from firmware_iface.params import DeviceParams
    from firmware_iface.transports import device_from_params

    port, _, _ = served_double
    params = DeviceParams(protocol="moteus", joint_ids=[1, 2, 3], transport="can",
                          interface="udp_loopback", channel=GROUP, can_options={"port": port},
                          watchdog_ms=500.0, moteus_stale_ms=500.0, master_watchdog_ms=500.0)
    device = device_from_params(params)
    device.open()
    try:
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            state = device.poll()
            device.send(DeviceMode.FORCE if device.ok else DeviceMode.IDLE, (2.0, 0.0, -2.0))
            if device.ok and state is not None and state.position_m[0] > 0.002:
                break
            time.sleep(0.001)
        assert device.ok and device.health.joints_armed == 7, device.health
        assert state.position_m[0] > 0.002 and state.position_m[2] < -0.002
        assert device.health.frames_bad == 0
    finally:
        device.close()
