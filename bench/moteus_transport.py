"""Can moteus's asyncio transport keep a 1 kHz tick for three controllers, or do its frames go
over our own bus? Measured against the moteus double in a process of its own on the CAN-FD bus
between processes (``udp_loopback``), answering each frame as it arrives.

``python -m bench.moteus_transport [--seconds 3]`` prints one JSON object:

- ``library``: ``moteus.PythonCan`` + ``Transport.cycle`` of three position commands with
  queries; ``unpaced`` cycles back to back (cycles/s, the cycle's latency quantiles), ``paced``
  a 1 kHz schedule with ``asyncio.sleep`` to each deadline (how late each cycle starts, how long
  it blocks, cycles over 1 ms);
- ``ours``: :class:`~firmware_iface.moteus_joints.MoteusJoints`, the same frames over our
  python-can bus; ``unpaced`` round trips (send three, wait for three replies), ``paced`` a
  1 kHz tick of ``poll`` + ``command_torques`` (its cost, and the share of ticks whose three
  replies to the previous tick's commands had all arrived);
- ``threaded``: the same joints behind :class:`~firmware_iface.joint_thread.ThreadedJoints`, the
  tick handing over set points (its cost, and the age of the oldest reply it read).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import time

import numpy as np

GROUP = "239.74.163.2"
IDS = (1, 2, 3)


def _quantiles_us(samples: list[float]) -> dict:
    a = np.asarray(samples) * 1e6
    return {"n": len(a), "p50_us": round(float(np.percentile(a, 50)), 1),
            "p99_us": round(float(np.percentile(a, 99)), 1), "max_us": round(float(a.max()), 1)}


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _commands(controllers: list, torque: float) -> list:
    return [c.make_position(position=math.nan, velocity=0.0, feedforward_torque=torque,
                            kp_scale=0.0, kd_scale=0.0, maximum_torque=1.0,
                            watchdog_timeout=0.1, query=True) for c in controllers]


async def _library(port: int, seconds: float) -> dict:
    import moteus

    transport = moteus.PythonCan(interface="udp_loopback", channel=GROUP, port=port)
    controllers = [moteus.Controller(i, transport=transport) for i in IDS]
    try:
        await transport.cycle(_commands(controllers, 0.0))
        lat, end = [], time.perf_counter() + seconds
        while time.perf_counter() < end:
            t0 = time.perf_counter()
            replies = await transport.cycle(_commands(controllers, 0.001))
            lat.append(time.perf_counter() - t0)
            assert len(replies) == len(IDS)
        unpaced = {"cycles_per_s": round(len(lat) / seconds, 1), **_quantiles_us(lat)}
        late, block, over = [], [], 0
        start = time.perf_counter()
        for k in range(int(seconds * 1000)):
            deadline = start + k * 0.001
            delay = deadline - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            t0 = time.perf_counter()
            late.append(t0 - deadline)
            await transport.cycle(_commands(controllers, 0.001))
            block.append(time.perf_counter() - t0)
            over += block[-1] > 0.001
        await transport.cycle([c.make_stop() for c in controllers])
        return {"unpaced": unpaced, "paced": {"start_late": _quantiles_us(late),
                                              "cycle": _quantiles_us(block),
                                              "cycles_over_1ms": over}}
    finally:
        transport.close()


def _ours(port: int, seconds: float) -> dict:
    from firmware_iface.moteus_joints import MoteusJoints, MoteusParams, bus_factory

    joints = MoteusJoints(bus_factory("udp_loopback", GROUP, {"port": port}),
                          MoteusParams(ids=list(IDS), watchdog_timeout_s=0.1, stale_s=0.01))
    joints.open()
    try:
        joints.enable()
        rtt, end = [], time.perf_counter() + seconds
        while time.perf_counter() < end:
            before = joints.health.replies
            t0 = time.perf_counter()
            joints.command_torques([0.001] * 3)
            while joints.health.replies < before + 3 and time.perf_counter() - t0 < 0.1:
                select.select([joints.fileno()], [], [], 0.01)
                joints.poll()
            rtt.append(time.perf_counter() - t0)
        unpaced = {"round_trips_per_s": round(len(rtt) / seconds, 1), **_quantiles_us(rtt)}
        cost, late, fresh = [], [], 0
        start = time.perf_counter()
        ticks = int(seconds * 1000)
        for k in range(ticks):
            deadline = start + k * 0.001
            while (delay := deadline - time.perf_counter()) > 0:
                time.sleep(delay)
            t0 = time.perf_counter()
            late.append(t0 - deadline)
            before = joints.health.replies
            joints.poll()
            fresh += joints.health.replies - before >= 3
            joints.command_torques([0.001] * 3)
            cost.append(time.perf_counter() - t0)
        return {"unpaced": unpaced, "paced": {"tick_cost": _quantiles_us(cost),
                                              "start_late": _quantiles_us(late),
                                              "ticks_with_all_replies": round(fresh / ticks, 4)}}
    finally:
        joints.close()


def _threaded(port: int, seconds: float) -> dict:
    from firmware_iface.joint_thread import ThreadedJoints
    from firmware_iface.moteus_joints import MoteusJoints, MoteusParams, bus_factory

    joints = ThreadedJoints(MoteusJoints(
        bus_factory("udp_loopback", GROUP, {"port": port}),
        MoteusParams(ids=list(IDS), watchdog_timeout_s=0.1, stale_s=0.01)))
    joints.open()
    try:
        joints.enable()
        time.sleep(0.05)
        cost, age, late, faulty = [], [], [], 0
        start = time.perf_counter()
        ticks = int(seconds * 1000)
        for k in range(ticks):
            deadline = start + k * 0.001
            while (delay := deadline - time.perf_counter()) > 0:
                time.sleep(delay)
            t0 = time.perf_counter()
            late.append(t0 - deadline)
            now = time.monotonic()
            states = joints.poll(now)
            joints.command_torques([0.001] * 3)
            cost.append(time.perf_counter() - t0)
            faulty += joints.fault != 0
            if all(s is not None for s in states):
                age.append(now - min(s.received_s for s in states))
        return {"paced": {"tick_cost": _quantiles_us(cost), "start_late": _quantiles_us(late),
                          "reply_age": _quantiles_us(age), "ticks_with_a_fault": faulty,
                          "thread_cycles": joints.cycles}}
    finally:
        joints.close()


def measure(seconds: float) -> dict:
    """Both transports against one served double; the double is ended however this ends."""
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "sim_device.moteus_serve", "--port", str(port),
                             "--reactive", "--timeout", "0.1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        if not proc.stdout.readline().startswith("ready"):
            raise RuntimeError(f"the moteus double did not start: {proc.stderr.read()}")
        library = asyncio.run(_library(port, seconds))
        ours = _ours(port, seconds)
        threaded = _threaded(port, seconds)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return {"load_average": os.getloadavg(), "seconds": seconds, "library": library, "ours": ours,
            "threaded": threaded}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.moteus_transport")
    parser.add_argument("--seconds", type=float, default=3.0, help="s per measurement")
    args = parser.parse_args(argv)
    print(json.dumps(measure(args.seconds), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
