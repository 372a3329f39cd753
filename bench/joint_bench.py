"""The device benchmark of joints and a linkage (issue 28, ``haptic bench --only device``).

- ``stacks``: the master's cost of a tick (``poll`` + ``send``: decoding, the forward
  kinematics, ``J^T f``, encoding, the link's I/O) through each stack, our protocol beside
  three ODrive axes, on the in-process memory wire and python-can's virtual bus (the double
  stepped in lockstep, untimed), and the frames per second that cost lets the stack carry;
- ``slcan``: the same master at 1 kHz in real time against ``haptic device emulate
  --transport slcan`` in its own process (python-can's slcan on a pseudo-terminal), at
  SCHED_FIFO where permitted as ``haptic sim``'s loop: tick cost and the frames per second that
  arrived;
- ``kinematics_us``: the forward kinematics and ``J^T f`` alone;
- ``bus``: the CAN load of three ODrive axes at 1 kHz and 500 Hz per bitrate (worst-case bit
  stuffing, ``firmware_iface.joint_config.bus_budget``) and the fastest loop each carries.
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
from sim_device.emulator import LockstepJoystick
from sim_device.hand import TargetHand

TICKS = {TINY: 200, QUICK: 3000, FULL: 20000}
SLCAN_S = {TINY: 0.5, QUICK: 2.0, FULL: 10.0}
RATE_HZ = 1000.0
FORCE_N = (0.5, -0.3, 0.2)
BITRATES = (1_000_000, 500_000, 250_000)
_CHANNELS = itertools.count()


def _params(protocol: str) -> DeviceParams:
    return DeviceParams(protocol=protocol, kind="impedance" if protocol == "ours" else "",
                        preset="omega")


def _lockstep_tick_us(protocol: str, wire: str, ticks: int) -> dict:
    """Master tick cost (us) on ``wire`` with the double in lockstep, and frames per tick."""
    channel = f"bench-joint-{os.getpid()}-{next(_CHANNELS)}"
    params = _params(protocol)
    hand = TargetHand([[0.0, 0.01, 0.0, 0.0]])
    joystick = LockstepJoystick(channel, params, hand=hand, wire=wire)
    clock = [0.0]
    factory = ((lambda: MemoryLink(channel)) if wire == "memory"
               else (lambda: CanLink("virtual", channel, params.bitrate)))
    device = device_from_params(dataclasses.replace(params, master_watchdog_ms=50.0),
                                lambda: clock[0], factory)
    joystick.open()
    device.open()
    samples = np.empty(ticks, dtype=np.int64)
    perf = time.perf_counter_ns
    try:
        with quiet_gc():
            for k in range(ticks):
                joystick.tick(1e-3)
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
    return percentiles_us(samples, (50, 99)) | {
        "frames_per_tick": per_tick, "frames_per_s_capacity": per_tick / mean_s,
        "ok_at_end": ok, "frames_bad": h.frames_bad}


@contextlib.contextmanager
def _emulator(config: str, link: str) -> Iterator[str]:
    """``haptic device emulate --transport slcan`` with ``config``; yields its port."""
    proc = subprocess.Popen([sys.executable, "-m", "haptic.cli", "device", "emulate",
                             "--transport", "slcan", "--config", config, "--link", link],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 30.0)
        path = proc.stdout.readline().strip() if ready else ""
        if not path:
            raise RuntimeError(f"the ODrive double did not start: {proc.stderr.read()[-300:]}")
        yield path
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()


def _slcan_realtime(seconds: float) -> dict:
    """The ODrive master at 1 kHz against the double in its own process over slcan."""
    with tempfile.TemporaryDirectory(prefix="bench-odrive-") as tmp:
        config = os.path.join(tmp, "odrive.toml")
        with open(config, "w") as f:
            f.write('[device]\nprotocol = "odrive"\n')
        with _emulator(config, os.path.join(tmp, "tty")) as path:
            params = DeviceParams(protocol="odrive", transport="can", interface="slcan",
                                  channel=path, can_options={"sleep_after_open": 0},
                                  master_watchdog_ms=25.0)
            device = device_from_params(params)
            device.open()
            try:
                # as in haptic sim: the loop above the double's SCHED_FIFO where permitted
                # (else the double, woken by each write, would preempt the timed tick)
                with realtime(-1, -1) as fifo:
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
    """Forward kinematics and ``J^T f`` of the configured linkage, us per call."""
    linkage = linkage_from_params(DeviceParams(protocol="odrive"))
    q = np.array([0.1, -0.2, 0.3])
    f = np.array(FORCE_N)
    return {"linkage": "direct",
            "forward": percentiles_us(time_calls_ns(lambda: linkage.forward(q), repeats)),
            "joint_torques": percentiles_us(
                time_calls_ns(lambda: linkage.joint_torques(q, f), repeats))}


def _bus_table() -> list[dict]:
    """Load and fastest loop per bitrate, at 1 kHz and 500 Hz, cyclic encoders and by RTR."""
    rows = []
    for bitrate in BITRATES:
        for rate in (1000.0, 500.0):
            for rtr in (False, True):
                p = DeviceParams(protocol="odrive", bitrate=bitrate,
                                 odrive_encoder_ms=0.0 if rtr else 1000.0 / rate)
                b = bus_budget(p, rate)
                rows.append({"bitrate": bitrate, "rate_hz": rate,
                             "encoder": "rtr" if rtr else "cyclic", "load": b.load,
                             "frames_per_s": sum(b.frames_per_s.values()),
                             "max_rate_hz": b.max_rate_hz})
    return rows


def device_benchmark(quick: bool) -> dict:
    """``device``: tick cost through each stack, the slcan stack in real time, the
    kinematics, and the bus budget table."""
    n = size(quick)
    stacks = {f"{protocol}/{wire}": _lockstep_tick_us(protocol, wire, TICKS[n])
              for protocol in ("ours", "odrive") for wire in ("memory", "virtual")}
    return {"stacks": stacks, "slcan": _slcan_realtime(SLCAN_S[n]),
            "kinematics_us": _kinematics_us(TICKS[n]), "bus": _bus_table()}


def device_line(r: dict) -> str:
    """One line for the human-readable report."""
    s = r["stacks"]
    parts = [f"{name} {v['p50']:.0f}/{v['p99']:.0f} us ({v['frames_per_s_capacity']:.0f} "
             f"frames/s)" for name, v in s.items()]
    sl = r["slcan"]
    bus = {(b["bitrate"], b["rate_hz"]): b["load"] for b in r["bus"] if b["encoder"] == "cyclic"}
    return (f"tick p50/p99: {', '.join(parts)}; odrive/slcan at 1 kHz {sl['p50']:.0f}/"
            f"{sl['p99']:.0f} us, {sl['rx_frames_per_s']:.0f} rx frames/s; bus at 1 Mbit/s "
            f"{bus[(1_000_000, 1000.0)]:.0%} (1 kHz), {bus[(1_000_000, 500.0)]:.0%} (500 Hz)")
