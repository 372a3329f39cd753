"""A log of real firmware's velocity response (``python -m bench.sitl_response KIND OUT.csv``):
SITL hovering, the onboard node's MAVLink adapter taking control and flying an excitation of
steps and ramps along body x and y, each guard step's command and the velocity the autopilot
reports written as CSV (``t_s, ux, uy, vx, vy, new, x, y, yaw``: node clock s, body FLU m/s, 1
when that velocity is a new LOCAL_POSITION_NED, the position it reports (world ENU, m) and the
heading (ENU, rad)). These
logs are what ``onboard.response`` is fitted on in ``tests/test_response.py`` and
docs/method.md (the residuals of each model form).
"""

from __future__ import annotations

import csv
import math
import sys
import time
from collections.abc import Sequence

import numpy as np

from firmware_iface.realtime import run_fixed_rate
from onboard.mavlink import MavlinkVehicle
from onboard.params import MavlinkParams
from sim_device.sitl import find_autopilots, prepare_flight

RATE_HZ = 50.0
EXCITATION = (
    # (start s, end s, kind, axis, from m/s, to m/s): steps hold "to"; ramps go from -> to
    (0.0, 4.0, "step", 0, 0.0, 0.5),
    (4.0, 8.0, "step", 0, 0.5, 0.0),
    (8.0, 11.0, "step", 1, 0.0, 0.3),
    (11.0, 14.0, "step", 1, 0.3, -0.3),
    (14.0, 17.0, "step", 1, -0.3, 0.0),
    (17.0, 20.0, "step", 0, 0.0, 1.0),
    (20.0, 24.0, "ramp", 0, 1.0, 0.0),
    (24.0, 27.0, "step", 0, 0.0, -0.5),
    (27.0, 30.0, "ramp", 0, -0.5, 0.0),
    (30.0, 32.0, "step", 0, 0.0, 0.25),
    (32.0, 34.0, "step", 0, 0.25, 0.75),
    (34.0, 38.0, "ramp", 0, 0.75, 0.0),
    (38.0, 41.0, "step", 0, 0.0, 0.0),
)
"""The excitation: what a pilot and the guard ask of the vehicle (steps of 0.25 to 1 m/s,
reversals, and the guard's constant-deceleration stop, a ramp to zero)."""


def excitation(t_s: float) -> np.ndarray:
    """The commanded body velocity (m/s) at ``t_s`` after the start."""
    v = np.zeros(3)
    for start, end, kind, axis, a, b in EXCITATION:
        if start <= t_s < end:
            v[axis] = b if kind == "step" else a + (b - a) * (t_s - start) / (end - start)
    return v


def record(kind: str, out: str, sitl_path: str | None = None) -> int:
    """Fly the excitation on SITL firmware of ``kind`` and write the log to ``out``; rows."""
    firmware = find_autopilots(sitl_path, kind)
    rows: list[tuple[float, ...]] = []
    with prepare_flight(kind, firmware=firmware) as flight:
        params = MavlinkParams(url=flight.node_url, take_control=True, setpoint_rate_hz=50.0)
        ap = MavlinkVehicle(params, 0.5, ranges_in=False, guard_rate_hz=RATE_HZ)
        ap.open()
        t0: list[float] = []
        seq = [-1]
        total = EXCITATION[-1][1]

        def step(now: float, dt: float) -> None:
            flight.gcs.catch_up()
            ap.poll(now, dt)
            st = ap.status()
            flying = st.offboard and not st.held
            if flying and not t0:
                t0.append(now)
            u = excitation(now - t0[0]) if t0 else np.zeros(3)
            ap.command(u, now)
            v = st.velocity_body
            if t0 and v is not None:
                new = float(st.velocity_seq != seq[0])
                seq[0] = st.velocity_seq
                p = st.position_world or (math.nan, math.nan, math.nan)
                yaw = math.nan if st.yaw_world_rad is None else st.yaw_world_rad
                rows.append((now - t0[0], u[0], u[1], v[0], v[1], new, p[0], p[1], yaw))

        stop = time.monotonic() + 60.0 + total
        run_fixed_rate(step, RATE_HZ, lambda: time.monotonic() > stop or bool(
            t0 and rows and rows[-1][0] > total), clock=time.monotonic)
        ap.close()
    with open(out, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "ux", "uy", "vx", "vy", "new", "x", "y", "yaw"])
        w.writerows([[f"{x:.4f}" for x in r] for r in rows])
    return len(rows)


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    n = record(args[0], args[1], args[2] if len(args) > 2 else None)
    print(f"{n} rows in {args[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
