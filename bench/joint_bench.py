"""The device benchmark of joints and a linkage (issue 28, ``haptic bench --only device``).

- ``stacks``: the master's cost of a tick (``poll`` + ``send``: decoding, the forward
  kinematics and Jacobian, ``J^T f``, encoding, the link's I/O) through each stack, with the
  double stepped in lockstep (untimed): our protocol, and the shipped example devices on the
  falcon-like delta (``examples/devices``): three ODrive axes, three moteus controllers (their
  frames from the library's templates, and, as ``library-frames``, built and parsed by the
  library in the tick), the ODrive axes with the Net F/T (its 7 kHz stream over loopback UDP);
  on the in-process memory wire and python-can's virtual bus; with the frames per second that
  cost lets each carry;
- ``realtime``: the same master at 1 kHz in real time against ``haptic device emulate`` in its
  own process, the ODrive axes over python-can's slcan on a pseudo-terminal and the moteus
  controllers over CAN-FD between processes (udp_loopback), at SCHED_FIFO where permitted as
  ``haptic sim``'s loop: tick cost and the frames per second that arrived;
- ``kinematics_us``: the forward kinematics with the Jacobian, and ``J^T f``, alone, of the
  direct and the delta linkage;
- ``bus``: the CAN load at 1 kHz and 500 Hz (worst-case bit stuffing,
  ``firmware_iface.joint_config.bus_budget``) and the fastest loop each bus carries: three
  ODrive axes per classic bitrate (cyclic encoder estimates or RTR), three moteus controllers
  per CAN-FD arbitration and data bitrate.

The moteus library's own asyncio transport (``moteus.PythonCan`` with ``Transport.cycle``) was
measured in issue 28 part C and is not repeated here: it awaits every reply, 1661 cycles/s
back to back and 488 of 3000 cycles over 1 ms paced at 1 kHz (``firmware_iface.moteus_joints``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from bench.timing import FULL, QUICK, TINY, percentiles_us, quiet_gc, size, time_calls_ns
from firmware_iface.can_link import CanLink
from firmware_iface.can_protocol import Mode
from firmware_iface.device import Device
from firmware_iface.joint_config import bus_budget, linkage_from_params
from firmware_iface.memory_link import MemoryLink
from firmware_iface.params import DeviceParams
from firmware_iface.realtime import realtime
from firmware_iface.transports import device_from_params
from haptic.config import load
from kinematics.linkage import transpose_times
from sim_device.emulator import LockstepJoystick, master_params
from sim_device.hand import TargetHand

TICKS = {TINY: 200, QUICK: 3000, FULL: 20000}
REALTIME_S = {TINY: 0.5, QUICK: 2.0, FULL: 10.0}
RATE_HZ = 1000.0
FORCE_N = (0.5, -0.3, 0.2)
BITRATES = (1_000_000, 500_000, 250_000)
FD_BITRATES = ((1_000_000, 5_000_000), (1_000_000, 2_000_000), (500_000, 2_000_000))
EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "devices"
_CHANNELS = itertools.count()


def example(name: str) -> DeviceParams:
    """The ``[device]`` of a shipped example device (``examples/devices/<name>.toml``)."""
    return load(EXAMPLES / f"{name}.toml").device_params


def _stack(name: str) -> DeviceParams:
    if name == "ours":
        return DeviceParams(kind="impedance", preset="omega")
    return example(name)


def _master(params: DeviceParams, channel: str, wire: str, clock: list[float],
            library_frames: bool = False) -> Device:
    factory = ((lambda: MemoryLink(channel)) if wire == "memory"
               else (lambda: CanLink("virtual", channel, params.bitrate,
                                     fd=params.protocol == "moteus")))
    device = device_from_params(dataclasses.replace(params, master_watchdog_ms=50.0,
                                                    moteus_stale_ms=50.0),
                                lambda: clock[0], factory)
    if library_frames:
        from firmware_iface.moteus_joints import MoteusBus

        bus = device.bus  # type: ignore[attr-defined]
        device.bus = MoteusBus(bus.ids, bus.source_id, bus.can_prefix,  # type: ignore[attr-defined]
                               params.motor_torque_limit, params.watchdog_ms / 1000.0,
                               bus.stale_s, bus.rearm_s, templates=False)
    return device


def _lockstep_tick_us(name: str, wire: str, ticks: int, library_frames: bool = False) -> dict:
    """Master tick cost (us) on ``wire`` with the double in lockstep, and frames per tick."""
    channel = f"bench-joint-{os.getpid()}-{next(_CHANNELS)}"
    params = _stack(name)
    hand = TargetHand([[0.0, 0.01, 0.0, 0.0]])
    joystick = LockstepJoystick(channel, params, hand=hand, wire=wire)
    clock = [0.0]
    device = _master(master_params(params, joystick.firmware), channel, wire, clock,
                     library_frames)
    joystick.open()
    device.open()
    sensor = getattr(device, "sensor", None)
    samples = np.empty(ticks, dtype=np.int64)
    perf = time.perf_counter_ns
    try:
        with quiet_gc():
            for k in range(ticks):
                joystick.tick(1e-3)
                if sensor is not None:  # the records just sent over loopback UDP
                    select.select([sensor.fileno()], [], [], 0.5)
                clock[0] += 1e-3
                t0 = perf()
                device.poll(clock[0])
                device.send(Mode.FORCE if device.ok else Mode.IDLE, FORCE_N)
                samples[k] = perf() - t0
        ok = device.ok
    finally:
        device.close()
        joystick.close()
    h = device.health
    frames = h.frames_ok + getattr(h, "frames_sent", h.commands_sent)
    per_tick = frames / ticks
    mean_s = float(np.mean(samples)) / 1e9
    out = percentiles_us(samples, (50, 99)) | {
        "frames_per_tick": per_tick, "frames_per_s_capacity": per_tick / mean_s,
        "ok_at_end": ok, "frames_bad": h.frames_bad}
    if sensor is not None:
        out["sensor_records_per_tick"] = sensor.health.records / ticks
    return out


@contextlib.contextmanager
def _emulator(config: str, transport: str, link: str) -> Iterator[str]:
    """``haptic device emulate`` of ``config`` on ``transport``; yields where it listens."""
    proc = subprocess.Popen([sys.executable, "-m", "haptic.cli", "device", "emulate",
                             "--transport", transport, "--config", config, "--link", link],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 30.0)
        where = proc.stdout.readline().strip() if ready else ""
        if not where:
            raise RuntimeError(f"the double did not start: {proc.stderr.read()[-300:]}")
        yield where
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _realtime(name: str, seconds: float) -> dict:
    """The master of example ``name`` at 1 kHz against its double in its own process."""
    params = example(name)
    moteus = params.protocol == "moteus"
    with tempfile.TemporaryDirectory(prefix="bench-joints-") as tmp:
        link = f"239.74.163.2:{_free_udp_port()}" if moteus else os.path.join(tmp, "tty")
        with _emulator(str(EXAMPLES / f"{name}.toml"), "udp" if moteus else "slcan",
                       link) as where:
            if moteus:
                group, _, port = where.rpartition(":")
                reach = dict(interface="udp_loopback", channel=group,
                             can_options={"port": int(port)})
            else:
                reach = dict(interface="slcan", channel=where,
                             can_options={"sleep_after_open": 0})
            device = device_from_params(dataclasses.replace(
                params, transport="can", master_watchdog_ms=25.0, moteus_stale_ms=25.0,
                **reach))
            device.open()
            try:
                # as in haptic sim: the loop above the double's SCHED_FIFO where permitted
                # (else the double, woken by each write, would preempt the timed tick)
                with realtime(-1, -1) as grant:
                    fifo = grant.scheduling.policy == "SCHED_FIFO"
                    return _paced(device, seconds) | {"sched_fifo": fifo}
            finally:
                device.close()


def _paced(device: Device, seconds: float) -> dict:
    """Poll and command ``device`` at 1 kHz for ``seconds``: tick cost and frames/s."""
    period = 1.0 / RATE_HZ
    samples: list[int] = []
    perf = time.perf_counter_ns
    start = time.monotonic()
    ok0 = device.health.frames_ok
    k = 0
    while (now := time.monotonic()) - start < seconds:
        t0 = perf()
        device.poll(now)
        device.send(Mode.FORCE if device.ok else Mode.IDLE, FORCE_N)
        samples.append(perf() - t0)
        k += 1
        wait = start + k * period - time.monotonic()
        if wait > 0:
            time.sleep(wait)
    elapsed = time.monotonic() - start
    h = device.health
    return percentiles_us(samples, (50, 99)) | {
        "ticks": k, "rx_frames_per_s": (h.frames_ok - ok0) / elapsed,
        "tx_frames_per_s": h.frames_sent / elapsed, "frames_bad": h.frames_bad,
        "faults": h.faults, "ok_at_end": device.ok}


def _kinematics_us(repeats: int) -> dict:
    """Forward kinematics with the Jacobian, and ``J^T f``, us per call, of each linkage."""
    out = {}
    for name, params in (("direct", DeviceParams(protocol="odrive")),
                         ("delta", example("odrive-delta"))):
        linkage = linkage_from_params(params)
        q = tuple(c + 0.1 for c in linkage.centre_rad)
        J = linkage.forward_jacobian(q)[1]
        out[name] = {
            "forward_jacobian": percentiles_us(
                time_calls_ns(lambda lk=linkage, q=q: lk.forward_jacobian(q), repeats)),
            "transpose_times": percentiles_us(
                time_calls_ns(lambda J=J: transpose_times(J, FORCE_N), repeats))}
    return out


def _bus_table() -> list[dict]:
    """Load and fastest loop per bus, at 1 kHz and 500 Hz."""
    rows = []
    for rate in (1000.0, 500.0):
        for bitrate in BITRATES:
            for rtr in (False, True):
                p = DeviceParams(protocol="odrive", bitrate=bitrate,
                                 odrive_encoder_ms=0.0 if rtr else 1000.0 / rate)
                rows.append(_row(p, rate, "rtr" if rtr else "cyclic"))
        for bitrate, data in FD_BITRATES:
            p = DeviceParams(protocol="moteus", joint_ids=[1, 2, 3], bitrate=bitrate,
                             moteus_data_bitrate=data)
            rows.append(_row(p, rate, "query"))
    return rows


def _row(p: DeviceParams, rate: float, encoder: str) -> dict:
    b = bus_budget(p, rate)
    return {"protocol": p.protocol, "bitrate": p.bitrate,
            "data_bitrate": p.moteus_data_bitrate if p.protocol == "moteus" else None,
            "rate_hz": rate, "encoder": encoder, "load": b.load,
            "frames_per_s": sum(b.frames_per_s.values()), "max_rate_hz": b.max_rate_hz}


def device_benchmark(quick: bool) -> dict:
    """``device``: tick cost through each stack, the cross-process stacks in real time, the
    kinematics, and the bus budget table."""
    n = size(quick)
    ticks = TICKS[n]
    stacks = {f"ours/{wire}": _lockstep_tick_us("ours", wire, ticks)
              for wire in ("memory", "virtual")}
    for name in ("odrive-delta", "moteus-delta"):
        for wire in ("memory", "virtual"):
            stacks[f"{name}/{wire}"] = _lockstep_tick_us(name, wire, ticks)
    stacks["moteus-delta/memory/library-frames"] = _lockstep_tick_us(
        "moteus-delta", "memory", ticks, library_frames=True)
    stacks["odrive-delta-netft/memory"] = _lockstep_tick_us("odrive-delta-netft", "memory",
                                                            ticks)
    realtime_stacks = {"odrive-delta/slcan": _realtime("odrive-delta", REALTIME_S[n]),
                       "moteus-delta/udp": _realtime("moteus-delta", REALTIME_S[n])}
    return {"stacks": stacks, "realtime": realtime_stacks,
            "kinematics_us": _kinematics_us(ticks), "bus": _bus_table(),
            "load_average": os.getloadavg()}


def device_line(r: dict) -> str:
    """One line for the human-readable report."""
    parts = [f"{name} {v['p50']:.0f}/{v['p99']:.0f} us ({v['frames_per_s_capacity']:.0f} "
             f"frames/s)" for name, v in r["stacks"].items()]
    live = [f"{name} {v['p50']:.0f}/{v['p99']:.0f} us, {v['rx_frames_per_s']:.0f} rx frames/s"
            for name, v in r["realtime"].items()]
    bus = {(b["protocol"], b["bitrate"], b["rate_hz"]): b["load"] for b in r["bus"]
           if b["encoder"] != "rtr" and b["data_bitrate"] in (None, 5_000_000)}
    loads = ", ".join(f"{proto} {bus[(proto, 1_000_000, 1000.0)]:.0%}/"
                      f"{bus[(proto, 1_000_000, 500.0)]:.0%}" for proto in ("odrive", "moteus"))
    return (f"tick p50/p99: {', '.join(parts)}; at 1 kHz across processes: {', '.join(live)}; "
            f"bus at 1 Mbit/s (1 kHz/500 Hz): {loads}")
