"""Device transports: CanLink (virtual, slcan on a pseudo-terminal), SerialLink (pty), recording
and replay, and the transport factory and link budgets of ``firmware_iface.transports``.

Every bus, port, descriptor and thread a test opens is closed by it; waits are polls against a
deadline, and time-dependent behaviour (watchdog, replay pacing) runs on an injected clock.
"""

from __future__ import annotations

import contextlib
import errno
import os
import pathlib
import select
import time
import uuid
from collections.abc import Callable, Iterator

import can
import pytest
import serial
from hypothesis import given
from hypothesis import strategies as st

from firmware_iface import can_protocol as cp
from firmware_iface.can_link import CanLink, send_failure_is_fatal
from firmware_iface.device import Device, FrameLink, LinkLost
from firmware_iface.params import PRESETS, DeviceParams
from firmware_iface.recording import Recorder, ReplayLink
from firmware_iface.serial_link import SerialLink
from firmware_iface.serial_protocol import Deframer, encode_frame
from firmware_iface.transports import (
    RecordingDevice,
    can_bus_load,
    device_from_params,
    link_factory,
    serial_budget_warning,
)

NODE = 1
SPEC = PRESETS["sim"]
DEADLINE_S = 5.0


class FakeClock:
    """A settable clock (s)."""

    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def wait_for(predicate: Callable[[], object], timeout_s: float = DEADLINE_S) -> None:
    """Poll ``predicate`` with tiny sleeps until it is true; fail at the deadline."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {predicate}")
        time.sleep(0.001)


def state_frames(counter: int, pos: tuple[float, float, float] = (0.01, -0.02, 0.003),
                 force: tuple[float, float, float] = (1.0, -2.0, 0.5),
                 status: int = 3, buttons: int = 1) -> list[tuple[int, bytes]]:
    """The two state frames of one device tick."""
    return [cp.encode(cp.StatePosition(pos, status, counter), NODE),
            cp.encode(cp.StateForce(force, buttons, counter), NODE)]


def channel_name() -> str:
    """A virtual CAN channel no other test uses."""
    return f"test-{uuid.uuid4().hex}"


@contextlib.contextmanager
def virtual_pair(**device_kwargs: object) -> Iterator[tuple[can.BusABC, Device]]:
    """A bus playing the joystick and a :class:`Device` on a CanLink of the same channel."""
    channel = channel_name()
    peer = can.Bus(interface="virtual", channel=channel)
    dev = Device(lambda: CanLink("virtual", channel, 1_000_000), SPEC, node_id=NODE,
                 **device_kwargs)
    try:
        dev.open()
        yield peer, dev
    finally:
        dev.close()
        peer.shutdown()


def send(peer: can.BusABC, frames: list[tuple[int, bytes]]) -> None:
    """Send frames from the bus playing the joystick."""
    for can_id, data in frames:
        peer.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))


# --- CanLink on the virtual bus -------------------------------------------------------------


def test_virtual_state_counters_and_assembly() -> None:
    clock = FakeClock()
    with virtual_pair(clock=clock) as (peer, dev):
        for k in range(3):
            send(peer, state_frames(k, pos=(0.001 * k, 0.0, 0.0), force=(0.1 * k, 0.0, 0.0)))
        state = dev.poll()
        assert dev.health.frames_ok == 6 and dev.health.frames_bad == 0
        assert dev.health.lost == dev.health.reordered == 0
        assert state is not None and state.counter == 2
        assert state.position_m == pytest.approx((0.002, 0.0, 0.0))
        assert state.force_n == pytest.approx((0.2, 0.0, 0.0))
        assert state.status == 3 and state.buttons == 1 and state.engaged

        send(peer, state_frames(5, pos=(0.005, 0, 0), force=(0.5, 0, 0)))
        send(peer, state_frames(4, pos=(0.004, 0, 0), force=(0.4, 0, 0))[:1])
        state = dev.poll()
        assert dev.health.lost == 2
        assert dev.health.reordered == 1
        assert state is not None and state.counter == 5
        assert state.position_m[0] == pytest.approx(0.005)
        assert state.force_n[0] == pytest.approx(0.5)


def test_virtual_force_of_another_tick_is_not_paired() -> None:
    with virtual_pair(clock=FakeClock()) as (peer, dev):
        send(peer, state_frames(0, force=(1.0, 0.0, 0.0)))
        dev.poll()
        pos1, force2 = state_frames(1)[0], state_frames(2, force=(9.0, 0.0, 0.0))[1]
        send(peer, [force2, pos1])
        state = dev.poll()
        assert state is not None and state.counter == 1
        assert state.force_n[0] == pytest.approx(1.0)


def test_virtual_bad_frames_dropped_or_passed_up() -> None:
    channel = channel_name()
    peer = can.Bus(interface="virtual", channel=channel)
    link = CanLink("virtual", channel, 1_000_000)
    dev = Device(lambda: link, SPEC, node_id=NODE, clock=FakeClock())
    try:
        dev.open()
        pos_id = cp.STATE_POS_ID + NODE
        peer.send(can.Message(arbitration_id=pos_id, is_error_frame=True))
        peer.send(can.Message(arbitration_id=pos_id, is_remote_frame=True, dlc=8))
        peer.send(can.Message(arbitration_id=pos_id, is_extended_id=True, data=bytes(8)))
        peer.send(can.Message(arbitration_id=pos_id, is_extended_id=False, data=bytes(5)))
        peer.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes(8)))
        send(peer, state_frames(0))
        dev.poll()
        assert link.bad_frames == 3
        assert dev.health.frames_bad == 4
        assert dev.health.frames_ok == 2
    finally:
        dev.close()
        peer.shutdown()


def test_virtual_read_is_capped() -> None:
    channel = channel_name()
    peer = can.Bus(interface="virtual", channel=channel)
    link = CanLink("virtual", channel, 1_000_000, max_frames_per_read=256)
    try:
        link.open()
        for k in range(600):
            send(peer, state_frames(k % 256)[:1])
        sizes = [len(link.read()) for _ in range(4)]
        assert sizes == [256, 256, 88, 0]
    finally:
        link.close()
        peer.shutdown()


def test_virtual_commands_reach_the_device() -> None:
    with virtual_pair(clock=FakeClock()) as (peer, dev):
        assert dev.send(cp.Mode.POSITION, (0.01, 0.0, -0.02))
        assert dev.send(cp.Mode.FORCE, (1.5, 0.0, 0.0))
        msgs = [peer.recv(timeout=1.0) for _ in range(2)]
        cmds = [cp.decode(m.arbitration_id, bytes(m.data), NODE) for m in msgs if m is not None]
        assert [c.mode for c in cmds] == [cp.Mode.POSITION, cp.Mode.FORCE]
        assert [c.counter for c in cmds] == [0, 1]
        assert cmds[0].values == pytest.approx((0.01, 0.0, -0.02))
        assert dev.health.commands_sent == 2


def test_master_watchdog_trips_and_clears_on_an_injected_clock() -> None:
    clock = FakeClock(100.0)
    with virtual_pair(clock=clock, master_watchdog_s=0.004) as (peer, dev):
        dev.poll()
        assert not dev.ok and dev.health.watchdog_trips == 0
        send(peer, state_frames(0))
        dev.poll()
        assert dev.ok
        clock.t += 0.003
        dev.poll()
        assert dev.ok
        clock.t += 0.002
        dev.poll()
        assert not dev.ok and dev.health.watchdog and dev.health.watchdog_trips == 1
        send(peer, [cp.encode(cp.Heartbeat(cp.NodeState.ACTIVE, 1, 0, 1234), NODE)])
        dev.poll()
        assert not dev.ok, "a heartbeat is not state: it must not clear the master watchdog"
        send(peer, state_frames(1))
        dev.poll()
        assert dev.ok and dev.health.watchdog_trips == 1
        assert dev.heartbeat is not None and dev.heartbeat.uptime_ms == 1234


def test_a_heartbeat_of_another_protocol_version_is_refused_and_faults_the_device() -> None:
    clock = FakeClock(100.0)
    with virtual_pair(clock=clock, master_watchdog_s=0.004) as (peer, dev):
        send(peer, state_frames(0))
        dev.poll()
        assert dev.ok
        send(peer, [cp.encode(cp.Heartbeat(cp.NodeState.ACTIVE, 2, 0, 50), NODE),
                    *state_frames(1)])
        dev.poll()
        assert not dev.ok and dev.health.wrong_version == 1 and dev.health.faults == 1
        assert dev.heartbeat is None  # not taken as the device's word
        send(peer, [cp.encode(cp.Heartbeat(cp.NodeState.ACTIVE, 0, 0, 60), NODE)])
        dev.poll()
        assert dev.health.wrong_version == 2 and dev.health.faults == 1  # one fault, two refusals
        send(peer, [cp.encode(cp.Heartbeat(cp.NodeState.ACTIVE, cp.PROTOCOL_VERSION, 0, 70),
                              NODE), *state_frames(2)])
        dev.poll()
        assert dev.ok and dev.heartbeat is not None and dev.heartbeat.uptime_ms == 70


def test_virtual_bus_closed_under_the_link_reconnects() -> None:
    channel = channel_name()
    peer = can.Bus(interface="virtual", channel=channel)
    links: list[CanLink] = []

    def factory() -> CanLink:
        links.append(CanLink("virtual", channel, 1_000_000))
        return links[-1]

    dev = Device(factory, SPEC, node_id=NODE, reconnect_s=0.01)
    try:
        dev.open()
        assert links[0].bus is not None
        links[0].bus.shutdown()
        dev.poll()
        assert not dev.health.connected and dev.health.faults >= 1
        wait_for(lambda: connected(dev))
        assert dev.health.reconnects == 1
        send(peer, state_frames(7))
        wait_for(lambda: (s := dev.poll()) is not None and s.counter == 7)
    finally:
        dev.close()
        peer.shutdown()
    assert all(link.bus is None for link in links)


def test_link_lost_when_not_open_and_send_failure_classes() -> None:
    link = CanLink("virtual", channel_name())
    with pytest.raises(LinkLost):
        link.read()
    with pytest.raises(LinkLost):
        link.write(0x201, bytes(8))
    link.close()
    full = can.CanOperationError("Could not write")
    full.__cause__ = serial.SerialTimeoutException("Write timeout")
    gone = can.CanOperationError("Could not write")
    gone.__cause__ = serial.SerialException("write failed: [Errno 5] Input/output error")
    assert not send_failure_is_fatal(full)
    assert send_failure_is_fatal(gone)
    assert not send_failure_is_fatal(can.CanOperationError("Transmit buffer full"))
    assert not send_failure_is_fatal(can.CanOperationError("no buffers", errno.ENOBUFS))
    assert send_failure_is_fatal(can.CanOperationError("network down", errno.ENETDOWN))


# --- pseudo-terminals ---------------------------------------------------------------------


class Pty:
    """A pseudo-terminal: the test holds the master end; ``path`` names the slave."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            select.select([], [self.master], [], 1.0)
            view = view[os.write(self.master, view):]

    def read_available(self) -> bytes:
        out = bytearray()
        while select.select([self.master], [], [], 0.0)[0]:
            try:
                chunk = os.read(self.master, 65536)
            except (BlockingIOError, OSError):
                break
            if not chunk:
                break
            out += chunk
        return bytes(out)

    def close(self) -> None:
        for name in ("master", "slave"):
            fd = getattr(self, name)
            if fd is not None:
                os.close(fd)
                setattr(self, name, None)


@pytest.fixture
def ptys() -> Iterator[Callable[[], Pty]]:
    """Makes pseudo-terminals and closes every one at the end of the test."""
    made: list[Pty] = []

    def make() -> Pty:
        made.append(Pty())
        return made[-1]

    yield make
    for pty in made:
        pty.close()


def connected(dev: Device) -> bool:
    """Poll the device once; True when it has a link."""
    dev.poll()
    return dev.health.connected


def collect(link: FrameLink, want: int, timeout_s: float = DEADLINE_S) -> list[tuple[int, bytes]]:
    """Read ``link`` until ``want`` frames arrived (a pty delivers asynchronously)."""
    frames: list[tuple[int, bytes]] = []

    def enough() -> bool:
        frames.extend(link.read())
        return len(frames) >= want

    wait_for(enough, timeout_s)
    return frames


def pty_frames(
    pty: Pty, want: int, between: Callable[[], object] | None = None
) -> tuple[list[tuple[int, bytes]], Deframer]:
    """The serial frames read from ``pty`` until ``want`` arrived, and the deframer that read
    them (its ``bad`` count); ``between`` runs after each read (the link's side, say)."""
    got: list[tuple[int, bytes]] = []
    deframer = Deframer()

    def enough() -> bool:
        got.extend(deframer.feed(pty.read_available()))
        if between is not None:
            between()
        return len(got) >= want

    wait_for(enough)
    return got, deframer


SerialPty = tuple[Pty, SerialLink]


@pytest.fixture
def serial_pty(ptys: Callable[[], Pty]) -> Iterator[SerialPty]:
    """A pseudo-terminal and an open :class:`SerialLink` on it (1 Mbaud), closed at the end."""
    pty = ptys()
    link = SerialLink(pty.path, 1_000_000)
    link.open()
    try:
        yield pty, link
    finally:
        link.close()


def test_serial_link_frames_both_ways(serial_pty: SerialPty) -> None:
    pty, link = serial_pty
    frames = state_frames(3) + state_frames(4)
    pty.write(b"".join(encode_frame(i, d) for i, d in frames))
    assert collect(link, 4) == frames
    cmd = cp.encode(cp.Command(cp.Mode.FORCE, (0.5, 0.0, 0.0), 9), NODE)
    assert link.write(*cmd)
    assert pty_frames(pty, 1)[0] == [cmd]
    pty.write(b"\x01\x02\x03\x00" + encode_frame(*frames[0]))
    assert collect(link, 1) == [frames[0]]
    assert link.bad_frames == 1


def test_serial_write_never_blocks_and_never_truncates(serial_pty: SerialPty) -> None:
    pty, link = serial_pty
    frame = cp.encode(cp.Command(cp.Mode.POSITION, (0.01, 0.02, 0.03), 0), NODE)
    t0 = time.monotonic()
    results = [link.write(*frame) for _ in range(5000)]
    assert time.monotonic() - t0 < 2.0
    assert not all(results), "a pty nobody reads must fill up and drop frames"
    sent = sum(results)
    got, deframer = pty_frames(pty, sent, link.read)
    assert deframer.bad == 0
    assert len(got) == sent and all(f == frame for f in got)


def test_serial_partial_write_keeps_the_tail_for_the_next_call(serial_pty: SerialPty) -> None:
    pty, link = serial_pty
    assert link.port is not None
    real_write = link.port.write
    link.port.write = lambda data: real_write(data[:5])
    first = cp.encode(cp.Command(cp.Mode.FORCE, (1.0, 0.0, 0.0), 1), NODE)
    second = cp.encode(cp.Command(cp.Mode.FORCE, (2.0, 0.0, 0.0), 2), NODE)
    assert link.write(*first)
    link.port.write = real_write
    assert link.write(*second)
    got, deframer = pty_frames(pty, 2)
    assert got == [first, second] and deframer.bad == 0


def test_serial_link_lost_when_the_pty_closes(serial_pty: SerialPty) -> None:
    pty, link = serial_pty
    pty.close()
    with pytest.raises(LinkLost):
        for _ in range(100):
            link.read()
            time.sleep(0.001)
    link.close()  # the fixture closes it once more: closing is safe twice


SENTINEL_UPTIME_MS = 0x5EED1234
SENTINEL = cp.encode(cp.Heartbeat(cp.NodeState.ACTIVE, 1, 0, SENTINEL_UPTIME_MS), NODE)


def counted_ok(can_id: int, data: bytes) -> bool:
    """True when the device counts a frame as good (its own node's state or heartbeat)."""
    try:
        msg = cp.decode(can_id, data, NODE)
    except cp.DecodeError:
        return False
    return msg is not None and not isinstance(msg, cp.Command)


def decode_fails(can_id: int, data: bytes) -> bool:
    """True when the protocol rejects a frame as malformed."""
    try:
        cp.decode(can_id, data, NODE)
    except cp.DecodeError:
        return True
    return False


WIRE_FRAMES = st.builds(encode_frame, st.sampled_from([0x181, 0x281, 0x201, 0x701, 0x182, 0x7FF]),
                        st.binary(min_size=8, max_size=8))


@given(st.lists(st.one_of(st.binary(max_size=40), WIRE_FRAMES), max_size=20))
def test_serial_random_bytes_are_counted_never_raised(chunks: list[bytes]) -> None:
    pty = Pty()
    link = SerialLink(pty.path, 1_000_000)
    dev = Device(lambda: link, SPEC, node_id=NODE, clock=FakeClock())
    try:
        dev.open()
        stream = b"".join(chunks) + b"\x00" + encode_frame(*SENTINEL)
        reference = Deframer()
        expected = list(reference.feed(stream))
        pty.write(stream)

        def sentinel_seen() -> bool:
            """Poll; True once the heartbeat sent after the noise has arrived."""
            dev.poll()
            return dev.heartbeat is not None and dev.heartbeat.uptime_ms == SENTINEL_UPTIME_MS

        wait_for(sentinel_seen)
        assert link.bad_frames == reference.bad
        assert dev.health.frames_bad == reference.bad + sum(decode_fails(*f) for f in expected)
        assert dev.health.frames_ok == sum(counted_ok(*f) for f in expected)
        assert dev.health.connected
    finally:
        dev.close()
        pty.close()


class ListLink(FrameLink):
    """An in-memory link: ``read`` hands out the queued frames once."""

    def __init__(self, frames: list[tuple[int, bytes]]) -> None:
        self.frames = frames

    def open(self) -> None:
        pass

    def close(self) -> None:
        pass

    def read(self) -> list[tuple[int, bytes]]:
        out, self.frames = self.frames, []
        return out

    def write(self, can_id: int, data: bytes) -> bool:
        return True


PROTOCOL_IDS = [base + NODE for base in (cp.STATE_POS_ID, cp.STATE_FORCE_ID, cp.COMMAND_ID,
                                         cp.HEARTBEAT_ID)]


@given(st.lists(st.tuples(st.one_of(st.sampled_from(PROTOCOL_IDS), st.integers(0, 0x7FF)),
                          st.binary(max_size=12)), max_size=60))
def test_device_poll_survives_random_frames(frames: list[tuple[int, bytes]]) -> None:
    dev = Device(lambda: ListLink(list(frames)), SPEC, node_id=NODE, clock=FakeClock())
    dev.open()
    try:
        state = dev.poll()
        assert dev.health.frames_bad == sum(decode_fails(*f) for f in frames)
        assert dev.health.frames_ok == sum(counted_ok(*f) for f in frames)
        if state is not None:
            assert all(abs(v) < 1.0 for v in state.position_m)
            assert all(abs(v) < 40.0 for v in state.force_n)
    finally:
        dev.close()


# --- slcan on a pseudo-terminal -----------------------------------------------------------


class SlcanAdapter:
    """Just enough of an slcan (Lawicel) adapter on a pty master: answers commands with ``\\r``
    and transmitted frames with ``z\\r``; records the frames the master sent."""

    def __init__(self, pty: Pty) -> None:
        self.pty = pty
        self.commands: list[str] = []
        self.sent: list[tuple[int, bytes]] = []
        self._buf = b""

    def service(self) -> None:
        self._buf += self.pty.read_available()
        *lines, self._buf = self._buf.split(b"\r")
        for raw in lines:
            line = raw.decode()
            if line[:1] == "t":
                self.sent.append((int(line[1:4], 16), bytes.fromhex(line[5:5 + 2 * int(line[4])])))
                self.pty.write(b"z\r")
            else:
                self.commands.append(line)
                self.pty.write(b"\r")

    def frame(self, can_id: int, data: bytes) -> None:
        self.pty.write(f"t{can_id:03X}{len(data)}{data.hex().upper()}\r".encode())


def whole_state_arrived(dev: Device, counter: int, force_n: tuple[float, float, float]) -> bool:
    """Poll; True once the state of ``counter`` has its own force too (both of the tick's frames
    arrived: the position frame alone already gives a state of that counter)."""
    state = dev.poll()
    return (state is not None and state.counter == counter
            and state.force_n == pytest.approx(force_n, abs=1e-3))


def slcan_factory(path: str) -> Callable[[], CanLink]:
    """CanLinks on python-can's slcan interface at ``path``, without the 2 s open delay."""
    return lambda: CanLink("slcan", path, 1_000_000, {"sleep_after_open": 0})


def test_slcan_opens_frames_flow_and_garbage_is_counted(ptys: Callable[[], Pty]) -> None:
    pty = ptys()
    adapter = SlcanAdapter(pty)
    link = slcan_factory(pty.path)()
    dev = Device(lambda: link, SPEC, node_id=NODE, clock=FakeClock())
    try:
        dev.open()
        wait_for(lambda: adapter.service() or "O" in adapter.commands)
        assert adapter.commands[:2] == ["C", "S8"]

        for can_id, data in state_frames(0, force=(1.0, -2.0, 0.5)):
            adapter.frame(can_id, data)
        wait_for(lambda: whole_state_arrived(dev, 0, (1.0, -2.0, 0.5)))
        assert dev.health.frames_ok == 2

        assert dev.send(cp.Mode.POSITION, (0.01, 0.0, 0.0))
        wait_for(lambda: adapter.service() or adapter.sent)
        cmd = cp.decode(*adapter.sent[0], NODE)
        assert isinstance(cmd, cp.Command) and cmd.mode == cp.Mode.POSITION

        pty.write(b"t18G8zz\r")
        pty.write(b"t181\xff\xfe\r")
        pty.write(b"r1818\r")
        pty.write(b"T000001818" + bytes(8).hex().encode() + b"\r")
        for can_id, data in state_frames(1, force=(2.0, -1.0, 0.25)):
            adapter.frame(can_id, data)
        wait_for(lambda: whole_state_arrived(dev, 1, (2.0, -1.0, 0.25)))
        assert link.bad_frames == 4
        assert dev.health.frames_bad == 4
        assert dev.health.connected and dev.health.frames_ok == 4
    finally:
        dev.close()
    assert link.bus is None


def test_slcan_write_never_blocks_on_an_adapter_that_stopped_reading(
    ptys: Callable[[], Pty],
) -> None:
    pty = ptys()
    link = slcan_factory(pty.path)()
    link.open()
    try:
        t0 = time.monotonic()
        results = [link.write(cp.COMMAND_ID + NODE, bytes(8)) for _ in range(5000)]
        assert time.monotonic() - t0 < 2.0
        assert any(results) and not all(results)
        received = bytearray()

        def all_arrived() -> bool:
            received.extend(pty.read_available())
            return received.count(b"t2018") >= sum(results)

        wait_for(all_arrived)
        frames = [line for line in bytes(received).split(b"\r") if line.startswith(b"t")]
        assert len(frames) == sum(results)
        assert all(line == b"t2018" + b"0" * 16 for line in frames)
    finally:
        link.close()


def serial_factory(path: str) -> Callable[[], SerialLink]:
    """SerialLinks at ``path``."""
    return lambda: SerialLink(path, 1_000_000)


@pytest.mark.parametrize("transport", ["slcan", "serial"])
def test_pty_loss_then_reconnect_at_the_same_path(
    transport: str, ptys: Callable[[], Pty], tmp_path: pathlib.Path
) -> None:
    port = tmp_path / "joystick"
    first = ptys()
    os.symlink(first.path, port)
    factory = slcan_factory(str(port)) if transport == "slcan" else serial_factory(str(port))

    def emit(pty: Pty, counter: int) -> None:
        """The device's two state frames of one tick, on this transport's wire."""
        for can_id, data in state_frames(counter):
            if transport == "slcan":
                SlcanAdapter(pty).frame(can_id, data)
            else:
                pty.write(encode_frame(can_id, data))

    dev = Device(factory, SPEC, node_id=NODE, reconnect_s=0.01)
    try:
        dev.open()
        assert dev.health.connected
        emit(first, 10)
        wait_for(lambda: (s := dev.poll()) is not None and s.counter == 10)

        first.close()
        wait_for(lambda: not connected(dev))
        assert dev.health.faults >= 1 and dev.health.reconnects == 0

        second = ptys()
        tmp_link = tmp_path / "joystick.new"
        os.symlink(second.path, tmp_link)
        os.replace(tmp_link, port)

        def reconnected() -> bool:
            """Drain what the reopened port wrote to the new adapter, then poll."""
            second.read_available()
            return connected(dev)

        wait_for(reconnected)
        assert dev.health.reconnects == 1
        emit(second, 11)
        wait_for(lambda: (s := dev.poll()) is not None and s.counter == 11)
        assert dev.health.connected and dev.health.lost == 0
    finally:
        dev.close()


# --- recording and replay -----------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_record_then_replay_through_a_device(suffix: str, tmp_path: pathlib.Path) -> None:
    path = tmp_path / f"session{suffix}"
    wall = FakeClock(1_700_000_000.0)
    recorder = Recorder(path, clock=wall)
    live: list[cp.StatePosition] = []
    with virtual_pair(clock=FakeClock(), on_frame=recorder.record) as (peer, dev):
        for k in range(10):
            wall.t = 1_700_000_000.0 + 0.001 * k
            send(peer, state_frames(k, pos=(0.001 * k, 0.0, 0.0), force=(0.01 * k, 0.0, 0.0)))
            state = dev.poll()
            assert state is not None
            live.append(state)
            dev.send(cp.Mode.POSITION, state.position_m)
    recorder.close()
    assert recorder.recorded == 31 and recorder.dropped == 0 and recorder.error is None

    with can.LogReader(str(path)) as reader:
        messages = list(reader)
    rx = [m for m in messages if m.is_rx]
    tx = [m for m in messages if not m.is_rx]
    assert [(m.arbitration_id, bytes(m.data)) for m in rx] == [
        f for k in range(10) for f in state_frames(k, pos=(0.001 * k, 0.0, 0.0),
                                                   force=(0.01 * k, 0.0, 0.0))]
    assert len(tx) == 11 and all(m.arbitration_id == cp.COMMAND_ID + NODE for m in tx)
    assert rx[-1].timestamp - rx[0].timestamp == pytest.approx(0.009, abs=1e-6)

    clock = FakeClock(50.0)
    replay = ReplayLink(path, clock=clock)
    dev = Device(lambda: replay, SPEC, node_id=NODE, clock=clock, master_watchdog_s=0.004)
    try:
        dev.open()
        state = dev.poll()
        assert state is not None and state.counter == 0 and dev.health.frames_ok == 2
        clock.t += 0.0045
        state = dev.poll()
        assert state is not None and state.counter == 4 and dev.ok
        assert (state.position_m, state.force_n) == (live[4].position_m, live[4].force_n)
        clock.t += 0.005
        state = dev.poll()
        assert state is not None and state.counter == 9 and dev.health.frames_ok == 20
        assert dev.health.lost == dev.health.reordered == dev.health.frames_bad == 0
        assert replay.finished
        assert dev.send(cp.Mode.IDLE, (0.0, 0.0, 0.0))
        clock.t += 0.005
        dev.poll()
        assert not dev.ok and dev.health.watchdog_trips == 1 and dev.health.connected
    finally:
        dev.close()


def test_replay_loops_and_a_missing_file_raises(tmp_path: pathlib.Path) -> None:
    path = tmp_path / "short.asc"
    wall = FakeClock(1000.0)
    with Recorder(path, clock=wall, background=False) as recorder:
        for k in range(3):
            wall.t = 1000.0 + 0.001 * k
            for can_id, data in state_frames(k):
                recorder.record(can_id, data, rx=True)
            recorder.record(cp.COMMAND_ID + NODE, bytes(8), rx=False)
    clock = FakeClock()
    replay = ReplayLink(path, clock=clock, loop=True)
    replay.open()
    try:
        assert len(replay.read()) == 2
        clock.t = 0.0025
        assert len(replay.read()) == 4
        clock.t = 0.0031
        assert [cp.decode(i, d, NODE).counter for i, d in replay.read()] == [0, 0]
        assert replay.passes == 2 and not replay.finished
    finally:
        replay.close()
    with pytest.raises(OSError):
        ReplayLink(tmp_path / "missing.blf").open()
    with pytest.raises(ValueError, match=r"\.blf or \.asc"):
        Recorder(tmp_path / "x.csv")


# --- factory, device_from_params, budgets -------------------------------------------------


def test_link_factory_per_transport(tmp_path: pathlib.Path) -> None:
    can_link = link_factory(DeviceParams(transport="can", interface="virtual", channel="c",
                                         can_options={"receive_own_messages": False}))()
    assert isinstance(can_link, CanLink) and can_link.options == {"receive_own_messages": False}
    serial_link = link_factory(DeviceParams(transport="serial", url="/dev/ttyX", baud=921600))()
    assert isinstance(serial_link, SerialLink) and serial_link.baud == 921600
    recording = tmp_path / "r.blf"
    with Recorder(recording, background=False):
        pass
    assert isinstance(link_factory(DeviceParams(transport="replay", replay=str(recording)))(),
                      ReplayLink)
    with pytest.raises(ValueError, match="sim_device"):
        link_factory(DeviceParams(transport="sim"))
    with pytest.raises(ValueError, match="needs url"):
        link_factory(DeviceParams(transport="serial"))
    with pytest.raises(ValueError, match="does not exist"):
        link_factory(DeviceParams(transport="replay", replay=str(tmp_path / "none.blf")))
    with pytest.raises(ValueError, match="not a python-can interface"):
        link_factory(DeviceParams(transport="can", interface="nosuchbus"))
    with pytest.raises(ValueError, match="slcan bitrate"):
        link_factory(DeviceParams(transport="can", interface="slcan", bitrate=2_000_000))


def test_device_from_params_records_and_closes(tmp_path: pathlib.Path) -> None:
    channel = channel_name()
    path = tmp_path / "flight.blf"
    params = DeviceParams(transport="can", interface="virtual", channel=channel, node_id=5,
                          master_watchdog_ms=8.0, reconnect_s=0.5, record=str(path),
                          preset="omega")
    clock = FakeClock()
    dev = device_from_params(params, clock=clock)
    assert isinstance(dev, RecordingDevice)
    assert (dev.node_id, dev.master_watchdog_s, dev.reconnect_s) == (5, 0.008, 0.5)
    assert dev.spec == PRESETS["omega"]
    peer = can.Bus(interface="virtual", channel=channel)
    try:
        dev.open()
        recorder = dev.recorder
        assert recorder is not None
        dev.send(cp.Mode.IDLE, (0.0, 0.0, 0.0))
    finally:
        dev.close()
        peer.shutdown()
    assert dev.recorder is None and not recorder.writing
    with can.LogReader(str(path)) as reader:
        assert [m.arbitration_id for m in reader] == [cp.COMMAND_ID + 5] * 2
    plain = device_from_params(DeviceParams(transport="can", interface="virtual"),
                               link_factory=lambda: ListLink([]))
    assert type(plain) is Device and plain.master_watchdog_s == pytest.approx(0.004)


def test_budgets() -> None:
    slow = serial_budget_warning(DeviceParams(transport="serial", url="/dev/x", baud=115200))
    assert slow is not None and "\n" not in slow
    assert "115200" in slow and "420000 bit/s" in slow and "921600" in slow
    assert serial_budget_warning(DeviceParams(transport="serial", url="/dev/x",
                                              baud=1_000_000)) is None
    assert serial_budget_warning(DeviceParams(transport="serial", url="/dev/x", baud=115200),
                                 rate_hz=200) is None
    assert serial_budget_warning(DeviceParams(transport="can", baud=115200)) is None
    assert can_bus_load(1000, 1_000_000) == pytest.approx(0.405)
    assert can_bus_load(1000, 500_000) == pytest.approx(0.81)
