"""From the ``[device]`` config to a running :class:`Device`, and the link budgets of SPEC §7.

``transport = "can"`` builds a :class:`CanLink` (any python-can interface), ``"serial"`` a
:class:`SerialLink`, ``"replay"`` a :class:`ReplayLink`; ``"sim"`` (the simulated firmware on a
virtual CAN bus) is built by ``sim_device``, which passes its own ``link_factory``.
"""

from __future__ import annotations

import math
import pathlib
import time
from collections.abc import Callable

import can

from firmware_iface.can_link import CanLink
from firmware_iface.device import Device, FrameLink
from firmware_iface.params import DeviceParams, DeviceSpec
from firmware_iface.recording import Recorder, ReplayLink, check_suffix
from firmware_iface.serial_link import SerialLink
from firmware_iface.serial_protocol import WIRE_LEN

FRAMES_PER_TICK = 3
CAN_FRAME_BITS = 135
SERIAL_BITS_PER_BYTE = 10
SLCAN_BITRATES = frozenset({10000, 20000, 50000, 83300, 100000, 125000, 250000, 500000, 750000,
                            1000000})
STANDARD_BAUDS = (115200, 230400, 460800, 921600, 1000000, 1500000, 2000000, 3000000, 4000000)
_BAUD_MARGIN = 1.25


def link_factory(params: DeviceParams,
                 clock: Callable[[], float] = time.monotonic) -> Callable[[], FrameLink]:
    """A factory of fresh, unopened links for ``params.transport``; ValueError for a transport
    this module does not build ("sim") or a config that cannot work (``clock``, s, paces a
    replay)."""
    transport = params.transport
    if transport == "can":
        interface, channel, bitrate = params.interface, params.channel, params.bitrate
        if interface not in can.VALID_INTERFACES:
            raise ValueError(f"[device] interface {interface!r} is not a python-can interface "
                             f"(one of {', '.join(sorted(can.VALID_INTERFACES))})")
        if interface == "slcan" and bitrate not in SLCAN_BITRATES:
            raise ValueError(f"[device] bitrate {bitrate} is not an slcan bitrate (one of "
                             f"{', '.join(str(b) for b in sorted(SLCAN_BITRATES))})")
        options = dict(params.can_options)
        fd = params.protocol == "moteus"
        return lambda: CanLink(interface, channel, bitrate, options, fd=fd)
    if transport == "serial":
        if not params.url:
            raise ValueError('[device] transport = "serial" needs url (a port or pyserial URL)')
        url, baud = params.url, params.baud
        return lambda: SerialLink(url, baud)
    if transport == "replay":
        if not params.replay:
            raise ValueError('[device] transport = "replay" needs replay (a .blf or .asc file)')
        path = check_suffix(params.replay)
        if not pathlib.Path(path).is_file():
            raise ValueError(f"[device] replay: {path} does not exist")
        return lambda: ReplayLink(path, clock=clock)
    if transport == "sim":
        raise ValueError('[device] transport = "sim" is built by sim_device (the simulated '
                         "firmware on a virtual CAN bus), not by firmware_iface.transports")
    raise ValueError(f"[device] transport {transport!r} is unknown")


_default_link_factory = link_factory


class RecordingDevice(Device):
    """A :class:`Device` that records its traffic: each ``open`` starts ``record_path`` (.blf or
    .asc) afresh, ``close`` closes it after the final IDLE command."""

    def __init__(
        self,
        link_factory: Callable[[], FrameLink],
        spec: DeviceSpec,
        record_path: str,
        node_id: int = 1,
        master_watchdog_s: float = 0.004,
        reconnect_s: float = 0.2,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__(link_factory, spec, node_id=node_id, master_watchdog_s=master_watchdog_s,
                         reconnect_s=reconnect_s, clock=clock, on_frame=self._record)
        self.record_path = check_suffix(record_path)
        self.recorder: Recorder | None = None

    def open(self) -> None:
        """Start the recording, then open the link."""
        if self.recorder is None:
            self.recorder = Recorder(self.record_path)
        super().open()

    def close(self) -> None:
        """Close the link, then the recording."""
        try:
            super().close()
        finally:
            recorder, self.recorder = self.recorder, None
            if recorder is not None:
                recorder.close()

    def _record(self, can_id: int, data: bytes, rx: bool) -> None:
        recorder = self.recorder
        if recorder is not None:
            recorder.record(can_id, data, rx)


def device_from_params(
    params: DeviceParams,
    clock: Callable[[], float] = time.monotonic,
    link_factory: Callable[[], FrameLink] | None = None,
) -> Device:
    """The (unopened) device of a ``[device]`` config: node id, watchdog (ms), reconnection
    interval (s), spec, and a recording when ``record`` is set; joint controllers and a linkage
    (a :class:`~firmware_iface.joint_device.JointDevice`) with ``protocol`` other than ours;
    ``link_factory`` replaces the transport's (how ``sim_device`` plugs its firmware in)."""
    factory = link_factory if link_factory is not None else _default_link_factory(params, clock)
    if params.joint_protocol:
        if params.record:
            raise ValueError(f'[device] record is not supported with protocol = '
                             f'"{params.protocol}" yet (our protocol only)')
        from firmware_iface.joint_config import joint_device_from_params

        return joint_device_from_params(params, factory, clock)
    watchdog_s = params.master_watchdog_ms / 1000.0
    if params.record:
        return RecordingDevice(factory, params.spec, params.record, node_id=params.node_id,
                               master_watchdog_s=watchdog_s, reconnect_s=params.reconnect_s,
                               clock=clock)
    return Device(factory, params.spec, node_id=params.node_id, master_watchdog_s=watchdog_s,
                  reconnect_s=params.reconnect_s, clock=clock)


def serial_bits_per_s(rate_hz: float) -> float:
    """bit/s a loop at ``rate_hz`` needs on a serial link: state + force + command frames of
    ``WIRE_LEN`` bytes per tick, 10 bits per byte (8N1)."""
    return FRAMES_PER_TICK * WIRE_LEN * SERIAL_BITS_PER_BYTE * rate_hz


def serial_budget_warning(params: DeviceParams, rate_hz: float = 1000) -> str | None:
    """One line saying that the serial link's baud cannot carry a loop at ``rate_hz``; None when
    it can or the transport is not serial."""
    if params.transport != "serial":
        return None
    need = serial_bits_per_s(rate_hz)
    if need <= params.baud:
        return None
    fit = next((b for b in STANDARD_BAUDS if b >= _BAUD_MARGIN * need), None)
    advice = f"use {fit} baud or more" if fit else "lower [haptic] rate_hz or use CAN"
    return (f"[device] baud = {params.baud} cannot carry a {rate_hz:g} Hz loop: "
            f"{FRAMES_PER_TICK} frames x {WIRE_LEN} bytes x {SERIAL_BITS_PER_BYTE} bits per tick "
            f"need {math.ceil(need)} bit/s ({need / params.baud:.0%} of the link); {advice}")


def can_bus_load(rate_hz: float, bitrate: float) -> float:
    """Fraction of a CAN bus at ``bitrate`` (bit/s) a loop at ``rate_hz`` needs: 3 standard
    8-byte frames per tick of 135 bits each (worst-case bit stuffing, interframe space)."""
    return FRAMES_PER_TICK * CAN_FRAME_BITS * rate_hz / bitrate
