"""The device-stack benchmark (SPEC §8 ``can``): frames per second through the stack, the CAN
bus load of a 1 kHz loop, and the serial link's capacity at the configured baud."""

from __future__ import annotations

import itertools
import os
import time
import tty

import can

from bench.timing import FULL, QUICK, TINY, size
from firmware_iface.can_link import CanLink
from firmware_iface.can_protocol import StateForce, StatePosition, encode
from firmware_iface.device import Device
from firmware_iface.params import DeviceParams
from firmware_iface.serial_link import SerialLink
from firmware_iface.serial_protocol import WIRE_LEN, encode_frame
from firmware_iface.transports import can_bus_load, serial_bits_per_s

FRAMES = {TINY: 400, QUICK: 20_000, FULL: 100_000}
BATCH = 200
_CHANNELS = itertools.count()


def _state_frames(n: int, node: int) -> list[tuple[int, bytes]]:
    """``n`` alternating position/force frames of consecutive ticks."""
    out = []
    for k in range(n // 2):
        out.append(encode(StatePosition((0.001 * (k % 7), 0.0, 0.0), 3, k & 0xFF), node))
        out.append(encode(StateForce((0.1, 0.0, 0.0), 0, k & 0xFF), node))
    return out


def _virtual_can_fps(n: int) -> dict:
    """Frames/s a Device decodes from a python-can virtual bus (sent by a second bus object),
    and the send rate of that bus; both sides in this thread, timed separately."""
    params = DeviceParams()
    channel = f"bench-can-{os.getpid()}-{next(_CHANNELS)}"
    sender = can.Bus(interface="virtual", channel=channel)
    device = Device(lambda: CanLink("virtual", channel, params.bitrate), params.spec,
                    params.node_id, master_watchdog_s=10.0)
    frames = [can.Message(arbitration_id=i, data=d, is_extended_id=False)
              for i, d in _state_frames(n, params.node_id)]
    device.open()
    send_s = recv_s = 0.0
    try:
        for k in range(0, len(frames), BATCH):
            t0 = time.perf_counter()
            for m in frames[k : k + BATCH]:
                sender.send(m)
            t1 = time.perf_counter()
            while device.health.frames_ok < k + BATCH:
                device.poll()
            recv_s += time.perf_counter() - t1
            send_s += t1 - t0
    finally:
        device.close()
        sender.shutdown()
    ok = device.health.frames_ok
    return {"frames": ok, "frames_per_s": ok / recv_s, "send_frames_per_s": len(frames) / send_s,
            "frames_bad": device.health.frames_bad, "lost": device.health.lost}


def _serial_pty_fps(n: int) -> dict:
    """Frames/s and bytes/s a Device reads through SerialLink from a pseudo-terminal."""
    params = DeviceParams(transport="serial")
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    device = Device(lambda: SerialLink(path, params.baud), params.spec, params.node_id,
                    master_watchdog_s=10.0)
    wire = [encode_frame(i, d) for i, d in _state_frames(n, params.node_id)]
    device.open()
    elapsed = 0.0
    try:
        for k in range(0, len(wire), BATCH):
            chunk = b"".join(wire[k : k + BATCH])
            t0 = time.perf_counter()
            view = memoryview(chunk)
            while view:
                view = view[os.write(master, view):]
                device.poll()
            while device.health.frames_ok < k + BATCH:
                device.poll()
            elapsed += time.perf_counter() - t0
    finally:
        device.close()
        os.close(master)
        os.close(slave)
    ok = device.health.frames_ok
    return {"frames": ok, "frames_per_s": ok / elapsed, "bytes_per_s": ok * WIRE_LEN / elapsed,
            "frames_bad": device.health.frames_bad}


def can_benchmark(quick: bool) -> dict:
    """``can``: stack throughput on the virtual bus and a pty, and the link budgets at 1 kHz."""
    n = FRAMES[size(quick)]
    params = DeviceParams()
    serial = _serial_pty_fps(n)
    return {
        "virtual_bus": _virtual_can_fps(n),
        "serial_pty": serial,
        "loop_frames_per_s": 3 * 1000,
        "bus_load_1khz_at_1mbit": can_bus_load(1000.0, 1_000_000),
        "serial_bits_per_s_needed_1khz": serial_bits_per_s(1000.0),
        "serial_baud": params.baud,
        "serial_capacity_bytes_per_s": params.baud / 10,
        "serial_fits_1khz": serial_bits_per_s(1000.0) <= params.baud,
        "serial_115200_fits_1khz": serial_bits_per_s(1000.0) <= 115200,
    }


def can_line(r: dict) -> str:
    """One line for the human-readable report."""
    return (f"virtual bus {r['virtual_bus']['frames_per_s']:.0f} frames/s decoded "
            f"(a 1 kHz loop needs {r['loop_frames_per_s']}), pty serial "
            f"{r['serial_pty']['frames_per_s']:.0f} frames/s; bus load at 1 Mbit/s "
            f"{r['bus_load_1khz_at_1mbit']:.0%}; serial needs "
            f"{r['serial_bits_per_s_needed_1khz']:.0f} bit/s (115200 fits: "
            f"{r['serial_115200_fits_1khz']})")



