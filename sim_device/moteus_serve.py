"""Run the moteus double in a process of its own, paced in real time, on any python-can CAN-FD
bus: ``python -m sim_device.moteus_serve --interface udp_loopback --port 43113``.

It prints ``ready <interface> <channel>`` once its bus is open, and stops on SIGINT or SIGTERM
(or after ``--duration`` s), printing one JSON line of what it did.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import can

from sim_device.moteus_double import ControllerParams, MoteusDouble
from sim_device.pacing import stopped_by_signals


def _arguments(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m sim_device.moteus_serve",
                                     description="simulated moteus controllers on a CAN-FD bus")
    parser.add_argument("--interface", default="udp_loopback", help="python-can interface")
    parser.add_argument("--channel", default="239.74.163.2", help="python-can channel")
    parser.add_argument("--port", type=int, default=None, help="udp_loopback port")
    parser.add_argument("--ids", default="1,2,3", help="controller CAN ids, comma-separated")
    parser.add_argument("--rate", type=float, default=1000.0, help="control steps per second")
    parser.add_argument("--timeout", type=float, default=0.1, help="servo.default_timeout_s")
    parser.add_argument("--duration", type=float, default=None, help="s of simulated time")
    parser.add_argument("--reactive", action="store_true",
                        help="answer each frame when it arrives (the bus needs a fileno)")
    args = parser.parse_args(argv)
    try:
        args.ids = [int(i) for i in args.ids.split(",")]
    except ValueError:
        parser.error(f"--ids must be comma-separated integers, got {args.ids!r}")
    if args.rate <= 0:
        parser.error(f"--rate must be > 0, got {args.rate}")
    return args


def main(argv: list[str] | None = None) -> int:
    """Serve until stopped; 0 when it ran, 2 when the bus could not be opened."""
    args = _arguments(argv)
    options = {"port": args.port} if args.port is not None else {}
    try:
        bus = can.Bus(interface=args.interface, channel=args.channel, fd=True, **options)
    except (can.CanError, OSError, ValueError) as exc:
        print(f"moteus_serve: cannot open {args.interface} {args.channel}: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    double = MoteusDouble(bus, args.ids, params=ControllerParams(default_timeout_s=args.timeout))
    try:
        print(f"ready {args.interface} {args.channel}", flush=True)
        with stopped_by_signals(stop.set):
            if args.reactive:
                counters = double.run_reactive(args.rate, stop, time.monotonic)
            else:
                counters = double.run(args.rate, stop, time.monotonic, args.duration)
    finally:
        bus.shutdown()
    summary = {"time_s": double.time_s, "frames": double.health.frames,
               "replies": double.health.replies, "bad_frames": double.health.bad_frames,
               "timeouts": sum(c.timeouts for c in double.controllers),
               "loop": counters.summary(args.rate, double.time_s)}
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
