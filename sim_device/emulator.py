"""Running the simulated joystick: lockstep, in a thread on a virtual bus, or as its own process
behind a pseudo-terminal or a CAN-FD bus (``haptic device emulate``).

:class:`FirmwareHost` couples a firmware (:func:`make_firmware`: our joystick's
:class:`~sim_device.joystick.JoystickFirmware`, the ODrive axes of
:mod:`sim_device.odrive_double` or the moteus controllers of :mod:`sim_device.moteus_double`,
with a Net F/T box when configured) to an
:class:`~sim_device.endpoints.Endpoint` and plays the disconnect fault; :class:`LockstepJoystick`
is one on a python-can virtual bus that a test steps by hand (deterministic);
:class:`VirtualJoystick` runs one in a thread in real time; :func:`run_emulator` serves the
serial protocol or an slcan adapter on a pty, or a CAN-FD bus between processes, printing where
the master connects on its first line.
"""

from __future__ import annotations

import dataclasses
import sys
import threading
from collections.abc import Callable, Iterable
from typing import Protocol

from firmware_iface.device import Device
from firmware_iface.lines import LineReader
from firmware_iface.memory_link import MemoryLink
from firmware_iface.params import DeviceParams
from firmware_iface.realtime import (
    TickStats,
    realtime,
    realtime_permitted,
    run_fixed_rate,
)
from firmware_iface.transports import device_from_params
from sim_device.endpoints import (
    Endpoint,
    MemoryEndpoint,
    PtyPort,
    SerialPtyEndpoint,
    SlcanPtyEndpoint,
    UdpLoopbackEndpoint,
    VirtualCanEndpoint,
)
from sim_device.faults import FaultSchedule
from sim_device.hand import SteeredHand, hand_from_operator
from sim_device.joystick import HandModel, JoystickFirmware
from sim_device.pacing import stopped_by_signals
from sim_device.params import FaultParams, JoystickParams, OperatorParams

TRANSPORTS = ("serial", "slcan", "udp")
DEFAULT_TRANSPORTS = {"ours": "serial", "odrive": "slcan", "moteus": "udp"}
"""The transport ``haptic device emulate`` serves each protocol on unless told."""
UDP_GROUP = "239.74.163.2"
"""The multicast group of ``--transport udp`` when ``--link`` names none."""
DEFAULT_SPIN_S = 0.0002
Frame = tuple[int, bytes]


class Firmware(Protocol):
    """A simulated device's firmware on its own clock: our joystick's, or the ODrive axes'."""

    @property
    def time_s(self) -> float:
        """s since boot."""
        ...

    def step(self, dt_s: float, rx_frames: Iterable[Frame] = ()) -> list[Frame]:
        """Advance ``dt_s`` with the frames received; the frames to send."""
        ...

    def note_bad_frames(self, count: int = 1) -> None:
        """Count frames the transport rejected."""
        ...


def make_firmware(device: DeviceParams | None = None, joystick: JoystickParams | None = None,
                  hand: HandModel | None = None, faults: FaultParams | None = None,
                  netft_port: int | None = None, encoder_origin: str = "absolute") -> Firmware:
    """The simulated firmware of ``[device] protocol``: our joystick, or three ODrive axes or
    three moteus controllers over the linkage's physics double (``sim_device.odrive_double``,
    ``sim_device.moteus_double``), with the Net F/T box of ``[device] force_sensor`` on
    127.0.0.1 at ``netft_port`` (default the config's ``netft_port``; 0: a free port), their
    encoders reading from ``encoder_origin`` (``sim_device.joint_double``)."""
    device = device or DeviceParams()
    if device.protocol == "odrive":
        from sim_device.odrive_double import ODriveDouble

        return ODriveDouble(device, joystick, hand, faults, encoder_origin, netft_port)
    if device.protocol == "moteus":
        from sim_device.moteus_double import MoteusDouble

        return MoteusDouble(device, joystick, hand, faults, encoder_origin=encoder_origin,
                            netft_port=netft_port)
    if device.force_sensor:
        raise ValueError('[device] force_sensor needs joint controllers (protocol = "odrive" or '
                         '"moteus"): our joystick has its own force sensor')
    return JoystickFirmware(device, joystick, hand, faults)


def sensor_port(firmware: Firmware) -> int | None:
    """The UDP port of the simulated Net F/T box ``firmware`` serves (None without one)."""
    box = getattr(getattr(firmware, "physics", None), "box", None)
    return None if box is None else int(box.address[1])


def master_params(device: DeviceParams, firmware: Firmware) -> DeviceParams:
    """``device`` as the master reaches ``firmware`` in this process: its force sensor at the
    simulated box on 127.0.0.1."""
    port = sensor_port(firmware)
    if port is None:
        return device
    return dataclasses.replace(device, netft_address="127.0.0.1", netft_port=port)


class FirmwareHost:
    """A firmware on an endpoint: each :meth:`tick` moves the received frames in, steps the
    firmware and puts its frames out, and closes / reopens the endpoint on the disconnect
    fault."""

    def __init__(self, firmware: Firmware, endpoint: Endpoint,
                 faults: FaultParams | None = None) -> None:
        self.firmware = firmware
        self.endpoint = endpoint
        self.schedule = FaultSchedule(faults or FaultParams())
        self.disconnects = 0

    @property
    def time_s(self) -> float:
        """The firmware's clock (s since start)."""
        return self.firmware.time_s

    def open(self) -> None:
        """Bring the endpoint up."""
        self.endpoint.open()

    def close(self) -> None:
        """Take the endpoint down (and what the firmware serves beside it)."""
        self.endpoint.close()
        close = getattr(self.firmware, "close", None)
        if close is not None:
            close()

    def tick(self, dt_s: float) -> None:
        """One firmware tick of ``dt_s`` (s)."""
        fw, ep = self.firmware, self.endpoint
        t = fw.time_s
        down = self.schedule.disconnected(t)
        if down and ep.is_open:
            ep.close()
            self.disconnects += 1
        elif not down and not ep.is_open:
            ep.open()
        rx = ep.receive(t) if ep.is_open else []
        bad = ep.take_bad()
        if bad:
            fw.note_bad_frames(bad)
        tx = fw.step(dt_s, rx)
        if ep.is_open:
            ep.send(fw.time_s, tx)

    def __enter__(self) -> FirmwareHost:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


WIRES = ("memory", "virtual")


class LockstepJoystick(FirmwareHost):
    """A simulated joystick on wire ``channel``, stepped by the caller (``tick(dt_s)``) for
    deterministic tests; the master side opens the same channel: a memory wire
    (``firmware_iface.memory_link.MemoryLink``, no copies; the default) or, with ``wire =
    "virtual"``, a python-can virtual bus (``CanLink("virtual", channel)``)."""

    def __init__(
        self,
        channel: str,
        device: DeviceParams | None = None,
        faults: FaultParams | None = None,
        hand: HandModel | None = None,
        joystick: JoystickParams | None = None,
        wire: str = "memory",
        encoder_origin: str = "absolute",
    ) -> None:
        firmware = make_firmware(device, joystick, hand, faults, 0, encoder_origin)
        if wire not in WIRES:
            raise ValueError(f"wire must be one of {', '.join(WIRES)}, got {wire!r}")
        endpoint: Endpoint = (MemoryEndpoint(channel, faults) if wire == "memory"
                              else VirtualCanEndpoint(channel, faults))
        super().__init__(firmware, endpoint, faults)


def lockstep_rig(channel: str, device: DeviceParams, clock: Callable[[], float],
                 faults: FaultParams | None = None,
                 hand: HandModel | None = None) -> tuple[LockstepJoystick, Device]:
    """A :class:`LockstepJoystick` on memory wire ``channel`` and the master's
    :class:`~firmware_iface.device.Device` reading it on ``clock``, both open: the
    deterministic rig of the loop's tests and benchmarks (4 ms master watchdog)."""
    joystick = LockstepJoystick(channel, device, faults, hand)
    joystick.open()
    params = master_params(dataclasses.replace(device, master_watchdog_ms=4.0, record=""),
                           joystick.firmware)
    master = device_from_params(params, clock, lambda: MemoryLink(channel))
    master.open()
    return joystick, master


EMULATOR_PRIORITY = 19
"""The emulator's SCHED_FIFO priority where the OS permits it: below a master loop's, whether
it took SCHED_FIFO 50 directly or SCHED_RR 20 through RealtimeKit (rtkit's highest by
default); it stands for firmware on its own processor, which a busy PC does not delay, and
must not delay the master's loop either."""


def realtime_loop(
    tick: Callable[[float], None],
    rate_hz: float,
    stop: threading.Event,
    spin_s: float = DEFAULT_SPIN_S,
    max_catchup: int = 50,
    idle: Callable[[], None] | None = None,
) -> TickStats:
    """Call ``tick(dt_s)`` at ``rate_hz`` until ``stop`` is set, on the shared fixed-rate
    scheduler; late ticks run back to back to catch up (up to ``max_catchup``), as a real
    device's buffered frames would arrive. ``idle`` (bounded work) runs in the slack."""
    return run_fixed_rate(lambda _now, dt: tick(dt), rate_hz, stop.is_set, spin_s,
                          max_catchup=max_catchup, idle=idle)


class VirtualJoystick:
    """A simulated joystick on wire ``channel`` (as :class:`LockstepJoystick`), running in its
    own thread at ``rate_hz`` (sleeping to each deadline, no spinning, to leave the GIL to the
    master loop); ``start``/``stop`` or a ``with`` block. An exception that ends the thread is
    kept in ``error``."""

    def __init__(
        self,
        channel: str,
        device: DeviceParams | None = None,
        faults: FaultParams | None = None,
        hand: HandModel | None = None,
        rate_hz: float = 1000.0,
        joystick: JoystickParams | None = None,
        wire: str = "memory",
    ) -> None:
        self.host = LockstepJoystick(channel, device, faults, hand, joystick, wire)
        self.firmware = self.host.firmware
        self.rate_hz = rate_hz
        self.stats: TickStats | None = None
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> VirtualJoystick:
        """Open the bus and start the firmware thread."""
        if self._thread is not None:
            return self
        self._stop.clear()
        self.host.open()
        self._thread = threading.Thread(target=self._run, name="virtual-joystick", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and close the bus."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self.host.close()

    def _run(self) -> None:
        try:
            self.stats = realtime_loop(self.host.tick, self.rate_hz, self._stop, spin_s=0.0)
        except Exception as exc:
            self.error = exc
            raise

    def __enter__(self) -> VirtualJoystick:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def run_emulator(
    device: DeviceParams,
    transport: str = "serial",
    faults: FaultParams | None = None,
    operator: OperatorParams | None = None,
    k_s: float = 0.1,
    rate_hz: float = 1000.0,
    link_path: str | None = None,
    print_fn: Callable[[str], object] = print,
    stop_event: threading.Event | None = None,
    hand: HandModel | None = None,
    joystick: JoystickParams | None = None,
    spin_s: float = DEFAULT_SPIN_S,
    steer_fd: int | None = None,
    netft_port: int | None = None,
) -> TickStats:
    """Serve the simulated joystick until SIGINT/SIGTERM or ``stop_event``.

    ``transport`` is ``"serial"`` (the serial protocol on a new pty), ``"slcan"`` (an slcan
    adapter on a CAN bus at ``device.bitrate``, on a new pty: ODrive axes) or ``"udp"`` (a
    CAN-FD bus between processes, ``udp_loopback``: moteus controllers). The first line printed
    is where the master connects: the port's path (a symlink that survives simulated
    disconnects: ``link_path`` or one in a temporary directory), or for ``udp`` the bus's
    ``GROUP:PORT`` (``link_path``, default ``UDP_GROUP`` on the udp_loopback default port).
    With ``[device] force_sensor = "netft"`` a Net F/T box also streams on 127.0.0.1 at
    ``netft_port`` (default the config's ``netft_port``). The hand is ``hand``, else the one of
    ``operator`` (``v_ref`` rows scaled by ``k_s``, m per m/s). With ``steer_fd`` the hand is a
    :class:`~sim_device.hand.SteeredHand` taking its targets from the lines read there
    (non-blocking, in the loop's slack: the console's keys); its end of file (the master gone)
    ends the emulator. Returns the loop's timing.
    """
    _check_transport(device, transport)
    faults = faults or FaultParams()
    stop = stop_event or threading.Event()
    idle = None
    steer_reader = None if steer_fd is None else LineReader(steer_fd, max_line_bytes=4096)
    if steer_reader is not None:
        steered = SteeredHand(*_hand_gains(operator), reach_m=device.spec.workspace_radius_m)
        hand, idle = steered, _steering(steered, steer_reader, stop)
    elif hand is None and operator is not None:
        hand = hand_from_operator(operator, k_s)
    endpoint, port = _endpoint(device, transport, faults, link_path)
    host = FirmwareHost(make_firmware(device, joystick, hand, faults, netft_port), endpoint,
                        faults)
    try:
        with stopped_by_signals(stop.set):
            host.open()
            print_fn(endpoint.path)
            sys.stdout.flush()
            prioritised = realtime_permitted(EMULATOR_PRIORITY)
            with realtime(EMULATOR_PRIORITY if prioritised else 0, -1):
                # at real-time priority its sleeps end on time: no spinning (a busy machine may
                # run several simulations; their spinning would take the CPU from everything
                # else)
                return realtime_loop(host.tick, rate_hz, stop, 0.0 if prioritised else spin_s,
                                     idle=idle)
    finally:
        host.close()
        if port is not None:
            port.cleanup()
        if steer_reader is not None:
            steer_reader.release()


def _check_transport(device: DeviceParams, transport: str) -> None:
    """ValueError in one line when ``transport`` cannot carry ``device``'s protocol."""
    if transport not in TRANSPORTS:
        raise ValueError(f"transport must be one of {', '.join(TRANSPORTS)}, got {transport!r}")
    wanted = {"ours": ("serial", "slcan"), "odrive": ("slcan",), "moteus": ("udp",)}
    if transport not in wanted[device.protocol]:
        names = " or ".join(f"--transport {t}" for t in wanted[device.protocol])
        raise ValueError(f'the simulated {device.protocol} device cannot be served over '
                         f'{transport}: serve it with {names}')


def _endpoint(device: DeviceParams, transport: str, faults: FaultParams,
              link_path: str | None) -> tuple[Endpoint, PtyPort | None]:
    """The endpoint of ``transport`` (and its pty, for the serial ones)."""
    if transport == "udp":
        from firmware_iface.udp_loopback_bus import DEFAULT_PORT

        group, _, port_text = (link_path or f"{UDP_GROUP}:{DEFAULT_PORT}").rpartition(":")
        try:
            udp_port = int(port_text)
        except ValueError:
            raise ValueError(f"--link for udp must be GROUP:PORT, got {link_path!r}") from None
        return UdpLoopbackEndpoint(group or UDP_GROUP, udp_port, faults), None
    port = PtyPort(link_path)
    if transport == "serial":
        return SerialPtyEndpoint(port, faults), port
    return SlcanPtyEndpoint(port, faults, device.bitrate), port


def _hand_gains(operator: OperatorParams | None) -> tuple[float, float]:
    """Hand stiffness (N/m) and damping (N s/m): the scenario's ``[operator]`` or defaults."""
    op = operator or OperatorParams()
    return op.hand_stiffness, op.hand_damping


def _steering(hand: SteeredHand, reader: LineReader,
              stop: threading.Event) -> Callable[[], None]:
    """The slack work of a steered hand: apply the lines that arrived; the steering end
    closing (the master gone) ends the emulator."""

    def poll() -> None:
        for line in reader.lines(4096):
            hand.apply(line)
        if reader.eof:
            stop.set()

    return poll
