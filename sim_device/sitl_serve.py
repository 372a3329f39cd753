"""A SITL flight served as a child process of ``haptic sim --vehicle px4-sitl|ardupilot-sitl``:
``python -m sim_device.sitl_serve KIND [--sitl PATH]`` boots the firmware, takes off and
hovers (``sim_device.sitl.prepare_flight``), says ``sitl: ready at NODE_URL`` on stderr, then
keeps the ground station's link alive (its heartbeat, its reading) until SIGINT or SIGTERM,
when it stops the firmware and prints its summary as one JSON line on stdout.

A process of its own: the ground station's reading would otherwise be a Python thread in the
master's process, beside the 1 kHz loop.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from collections.abc import Sequence
from typing import Any

from sim_device.pacing import STOP_SIGNALS, stopped_by_signals
from sim_device.sitl import SitlError, SitlNotFound, find_autopilots, prepare_flight

KINDS = {"px4-sitl": "px4", "ardupilot-sitl": "ardupilot"}
"""``haptic sim --vehicle`` names and the firmware kind each flies."""
READY_WORD = "sitl: ready at "


def serve(kind: str, sitl_path: str | None, altitude_m: float) -> dict[str, Any]:
    """Fly the firmware of ``kind`` (``px4`` or ``ardupilot``) to ``altitude_m`` and hold the
    ground station's side until a stop signal; the summary."""
    firmware = find_autopilots(sitl_path, kind)
    stop = threading.Event()
    flight = prepare_flight(kind, altitude_m=altitude_m, firmware=firmware)  # a signal aborts
    with stopped_by_signals(stop.set, STOP_SIGNALS):
        try:
            print(f"{READY_WORD}{flight.node_url}", file=sys.stderr, flush=True)
            gcs = flight.gcs
            while not stop.is_set():
                gcs.recv(0.2)
            summary = {"kind": kind, "instance": flight.sitl.instance,
                       "firmware": str(firmware), "ready_s": round(flight.ready_s, 2),
                       "takeoff_s": round(flight.takeoff_s, 2), "mode": gcs.mode(),
                       "armed": gcs.armed(), "landed_state": gcs.landed_state(),
                       "statustexts": list(gcs.statustexts)[-5:]}
        finally:
            killed = flight.close()
    return summary | {"killed": killed}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim_device.sitl_serve")
    parser.add_argument("kind", choices=sorted(KINDS.values()))
    parser.add_argument("--sitl", help="folder of the SITL firmware (tarballs or unpacked)")
    parser.add_argument("--altitude", type=float, default=3.0, help="m, hover height")
    args = parser.parse_args(argv)
    try:
        summary = serve(args.kind, args.sitl, args.altitude)
    except (SitlNotFound, SitlError) as exc:
        print(f"sitl: {exc}", file=sys.stderr, flush=True)
        return 2
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
