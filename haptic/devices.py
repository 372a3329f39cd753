"""Opening the configured joystick, simulated or real, and ``haptic device monitor``."""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator

from firmware_iface import memory_link
from firmware_iface.can_protocol import Mode
from firmware_iface.device import Device
from firmware_iface.joint_config import (
    MOTEUS_COMMAND_BYTES,
    MOTEUS_REPLY_BYTES,
    bus_budget,
    can_frame_bits,
    fd_frame_s,
)
from firmware_iface.joint_device import JointDevice
from firmware_iface.memory_link import MemoryLink
from firmware_iface.realtime import run_fixed_rate
from firmware_iface.transports import device_from_params
from haptic.config import Config
from haptic.errors import UserError
from haptic.limits import device_warnings
from sim_device.emulator import VirtualJoystick, master_params
from sim_device.hand import ScriptedPilot, hand_from_operator
from sim_device.joystick import HandModel

_SIM_CHANNELS = itertools.count()
SIM_MASTER_WATCHDOG_MS = 25.0
"""The in-process simulated joystick runs in a Python thread beside the loop, whose scheduling
jitter reaches a few ms; its master watchdog is at least this (real devices keep theirs)."""


def scripted_hand(cfg: Config) -> HandModel | None:
    """The scenario's scripted hand (:func:`sim_device.hand.hand_from_operator`), a ``v_ref``
    script holding the handle against the centering spring of ``[haptic]`` and, when the
    rendering reads forces (admittance), its deadband."""
    h = cfg.haptic
    return hand_from_operator(cfg.operator, h.k_s, h.centering,
                              h.deadband if h.mode == "admittance" else 0.0)


def scripted_pilot(cfg: Config) -> ScriptedPilot | None:
    """The scenario's scripted pilot: its scripted hand (:func:`scripted_hand`), taking the
    stick once the forces are on and centring it whenever they go off
    (:class:`sim_device.hand.ScriptedPilot`, with the ``[operator]`` hand's stiffness and
    damping); None without a script."""
    script = scripted_hand(cfg)
    op = cfg.operator
    return None if script is None else ScriptedPilot(script, op.hand_stiffness,
                                                      op.hand_damping)


@contextlib.contextmanager
def open_device(
    cfg: Config, clock: Callable[[], float] = time.monotonic, hand: HandModel | None = None
) -> Iterator[tuple[Device, VirtualJoystick | None]]:
    """The configured device, opened; with ``transport = "sim"`` the simulated joystick runs
    in a thread on a private memory wire (``firmware_iface.memory_link``; its hand from
    ``[operator]`` unless ``hand`` is given). Everything is closed on exit."""
    params = cfg.device_params
    joystick: VirtualJoystick | None = None
    if params.transport == "sim":
        channel = f"haptic-sim-{os.getpid()}-{next(_SIM_CHANNELS)}"
        if hand is None:
            hand = scripted_pilot(cfg)
        try:
            joystick = VirtualJoystick(channel, params, cfg.faults, hand, cfg.haptic.rate_hz,
                                       cfg.joystick)
        except ValueError as exc:
            raise UserError(f"{cfg.source}: {exc}") from None
        params = master_params(dataclasses.replace(
            params, master_watchdog_ms=max(params.master_watchdog_ms, SIM_MASTER_WATCHDOG_MS)),
            joystick.firmware)
    try:
        device = device_from_params(
            params, clock, (lambda: MemoryLink(channel)) if joystick is not None else None)
    except ValueError as exc:
        raise UserError(f"{cfg.source}: {exc}") from None
    try:
        if joystick is not None:
            joystick.start()
        device.open()
        yield device, joystick
    finally:
        device.close()
        if joystick is not None:
            joystick.stop()
            memory_link.release(joystick.host.endpoint.path)


def monitor(cfg: Config, seconds: float | None, live: bool,
            stop: threading.Event | None = None) -> dict:
    """Poll the device at the loop rate (sending IDLE commands so its watchdog stays quiet),
    show a live status line when ``live``, and return the stats of SPEC §6."""
    stop = stop or threading.Event()
    for warning in device_warnings(cfg.device, cfg.haptic.rate_hz):
        print(f"haptic: warning: {cfg.source}: {warning}", file=sys.stderr)
    with open_device(cfg) as (device, _):
        start = time.monotonic()
        shown = [start]

        def tick(_now: float, _dt: float) -> None:
            now = time.monotonic()
            device.poll(now)
            device.send(Mode.IDLE, (0.0, 0.0, 0.0))
            if live and now - shown[0] >= 0.2:
                shown[0] = now
                print("\r" + status_line(device, now - start), end="", file=sys.stderr,
                      flush=True)

        with contextlib.suppress(KeyboardInterrupt):
            run_fixed_rate(tick, cfg.haptic.rate_hz, stop.is_set, duration_s=seconds)
        elapsed = time.monotonic() - start
        if live:
            print(file=sys.stderr)
        return monitor_report(device, elapsed, cfg)


def status_line(device: Device, elapsed_s: float) -> str:
    """One line: connection, rate, counters, the handle (position and force, the Cartesian
    state); for joints also each joint's angle and whether it is armed, the bus's load, the
    sensor's rate and state, and the first fault."""
    h = device.health
    s = device.state
    pos = "-" if s is None else " ".join(f"{v * 1000:+7.2f}" for v in s.position_m)
    force = "-" if s is None else " ".join(f"{v:+6.2f}" for v in s.force_n)
    state = "ok" if device.ok else ("STALE" if h.connected else "DISCONNECTED")
    rate = h.states / elapsed_s if elapsed_s > 0 else 0.0
    line = (f"{state:12s} {rate:7.1f} Hz  ok {h.frames_ok} bad {h.frames_bad} lost {h.lost} "
            f"faults {h.faults} reconnects {h.reconnects}  pos mm [{pos}]  force N [{force}]")
    if isinstance(device, JointDevice):
        joints = " ".join(f"{q:+6.3f}{'*' if device.health.joints_armed >> i & 1 else ' '}"
                          for i, q in enumerate(device.joint_rad))
        bus = bus_measured(device, elapsed_s)
        line += f"  joints rad [{joints}]  bus {bus['load']:.0%}"
        if device.sensor is not None:
            sensor = device.sensor.report()
            line += f"  sensor {sensor['rate_hz']:.0f} Hz {sensor['fault'] or 'ok'}"
        line += f"{'  ' + h.fault_reason if h.fault_reason else ''}"
    return line


def bus_measured(device: JointDevice, elapsed_s: float) -> dict:
    """The frames a joint device's bus carried (received and sent) per second, and the share
    of the bus's time they took at worst-case bit stuffing: 8-byte classic frames at the
    bitrate, or (CAN-FD, moteus) replies and commands of their sizes with the data phase at
    the data bitrate."""
    h = device.health
    rx, tx = h.frames_ok + h.frames_bad, h.frames_sent
    bitrate = device.bitrate or 1_000_000
    if device.data_bitrate:
        busy = (rx * fd_frame_s(MOTEUS_REPLY_BYTES, bitrate, device.data_bitrate)
                + tx * fd_frame_s(MOTEUS_COMMAND_BYTES, bitrate, device.data_bitrate))
    else:
        busy = (rx + tx) * can_frame_bits(8) / bitrate
    per = 1.0 / elapsed_s if elapsed_s > 0 else 0.0
    return {"frames_per_s": (rx + tx) * per, "load": busy * per, "bitrate": bitrate,
            "data_bitrate": device.data_bitrate}


def monitor_report(device: Device, elapsed_s: float, cfg: Config | None = None) -> dict:
    """``haptic device monitor --json``: rate_hz, frames_ok, frames_bad, faults, reconnects,
    last_state, and the other counters; for joints also ``joints`` (each joint's controller),
    ``joint_rad``, ``bus`` (measured frames/s and load, the budget's load at the loop rate)
    and ``sensor``."""
    h = device.health
    s = device.state
    last = None if s is None else {
        "position_m": list(s.position_m), "force_n": list(s.force_n), "buttons": s.buttons,
        "status": s.status, "counter": s.counter,
    }
    extra: dict = {}
    if isinstance(device, JointDevice):
        extra = device.report() | {"health": h.as_dict()}
        extra["bus"] = bus_measured(device, elapsed_s)
        if cfg is not None:
            budget = bus_budget(cfg.device_params, cfg.haptic.rate_hz)
            extra["bus"] |= {"budget_load": budget.load, "max_rate_hz": budget.max_rate_hz}
    return extra | {
        "rate_hz": h.states / elapsed_s if elapsed_s > 0 else 0.0,
        "frames_ok": h.frames_ok,
        "frames_bad": h.frames_bad,
        "faults": h.faults,
        "reconnects": h.reconnects,
        "last_state": last,
        "lost": h.lost,
        "reordered": h.reordered,
        "watchdog_trips": h.watchdog_trips,
        "fault_flags": h.fault_flags,
        "seconds": elapsed_s,
    }
