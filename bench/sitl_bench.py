"""The ``sitl`` benchmark (issue 29): the onboard guard flying real ArduCopter and PX4 firmware
into a wall ahead, a slanted wall and a point obstacle, with ``[onboard] response_s`` 0, the
old hand-set value (PX4 1.0, ArduCopter 0) and ``auto``. ``haptic bench --only sitl``; never by
``haptic bench`` alone nor in CI: the full matrix is 108 flights of real firmware in real time.

One SITL flight per firmware serves all of its runs (booted once, ArduCopter at speedup 10
until ready; every flight at speedup 1, the node runs in real time). A run places its scene
ahead of the vehicle where it hovers (``sensor = "sim"``: the scenario's world around the
firmware, placed by its own pose), starts ``haptic vehicle`` (a process), takes control from
this process's master link (a ``MasterLink``, the pilot pushing ``v_max`` forward at 100 Hz),
and ends when the vehicle has come to rest at the obstacle (its closing speed below
``REST_MPS`` for ``REST_HOLD_S``) or has passed it (the point). Per run: the closest approach
(the node's summary: the autopilot's own position estimate, as the suite's SITL tests measure
it), the overshoot past ``d_sf``, the time from the start of the motion to rest, and the
model the node identified (``autopilot.response``). ``python -m bench.sitl_bench --help`` runs
a part of the matrix.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.timing import TINY, size
from firmware_iface.zenoh_session import LinkParams
from haptic.config import load_all
from haptic.errors import UserError
from haptic.processes import free_tcp_port
from haptic.scenario import vehicle_scenario
from haptic.vehicle import summary_of, vehicle_process

D_SF = 0.8
START_M = 4.5
"""m from the vehicle to the obstacle's nearest point along its path at the start."""
FIRMWARES = ("ardupilot", "px4")
V_MAX = (0.5, 1.0)
SCENES = ("wall", "slanted", "point")
SETTINGS = ("0", "old", "auto")
OLD_RESPONSE_S = {"ardupilot": 0.0, "px4": 1.0}
"""What ``haptic sim --vehicle *-sitl`` set by hand before issue 29."""
RUNS = 3
SLANT_DEG = 35.0
"""The slanted wall's normal, this far from the path."""
POINT_OFFSET_M = 0.2
"""The point obstacle sits this far left of the path, so that the guard slides around it."""
REST_MPS = 0.05
REST_HOLD_S = 1.0
MOVING_MPS = 0.1
SETTLE_S = 10.0
RUN_TIMEOUT_S = 45.0
MASTER_HZ = 100.0
K_S = 0.05
"""m per m/s: the joystick scale the config checks (``k_s v_max`` within the default device's
0.075 m workspace at v_max 1.0); the pilot here is a script."""


@dataclasses.dataclass(frozen=True)
class Run:
    """One flight of the matrix."""

    firmware: str
    scene: str
    v_max: float
    setting: str
    index: int

    @property
    def response_s(self) -> str:
        """``[onboard] response_s`` as TOML."""
        if self.setting == "auto":
            return '"auto"'
        value = OLD_RESPONSE_S[self.firmware] if self.setting == "old" else float(self.setting)
        return f"{value:g}"


def matrix(firmwares: Sequence[str] = FIRMWARES, scenes: Sequence[str] = SCENES,
           v_maxes: Sequence[float] = V_MAX, settings: Sequence[str] = SETTINGS,
           runs: int = RUNS) -> list[Run]:
    """Every run, each cell's three runs interleaved with the other cells' (a drift of the
    machine's load over the hour spreads over all cells instead of biasing one)."""
    return [Run(f, s, v, c, k) for f in firmwares for k in range(runs) for v in v_maxes
            for s in scenes for c in settings]


def obstacles_toml(scene: str, start_m: np.ndarray, heading_rad: float) -> str:
    """The scene's obstacles (TOML) ahead of a vehicle at ``start_m`` (ENU, m) facing
    ``heading_rad`` (ENU)."""
    f = np.array([math.cos(heading_rad), math.sin(heading_rad)])
    left = np.array([-f[1], f[0]])
    ahead = start_m[:2] + START_M * f

    def pt(p: np.ndarray) -> str:
        return f"[{p[0]:.4f}, {p[1]:.4f}]"

    if scene == "point":
        point = pt(ahead + POINT_OFFSET_M * left)
        return f'[[world.obstacles]]\nkind = "point"\nposition = {point}\n'
    turn = math.radians(SLANT_DEG) if scene == "slanted" else 0.0
    along = math.cos(turn) * left + math.sin(turn) * f
    # the slanted wall's nearest point to the start is START_M away, as the others'
    centre = start_m[:2] + START_M * (math.cos(turn) * f - math.sin(turn) * left)
    return (f'[[world.obstacles]]\nkind = "segment"\nstart = {pt(centre - 10.0 * along)}\n'
            f"end = {pt(centre + 10.0 * along)}\n")


def scenario_toml(run: Run, start_m: np.ndarray, heading_rad: float) -> str:
    """The run's scenario: its scene around the vehicle, the scanner the node simulates."""
    return (f'name = "sitl bench: {run.scene}"\nduration = 600.0\ndims = 2\n\n[ebsm]\n'
            f"v_max = {run.v_max}\nd_sf = {D_SF}\n\n[haptic]\nk_s = {K_S}\n\n[scanner]\n"
            f"fov_deg = 360.0\nbeams = 360\nrate_hz = 20.0\nbins = 72\n\n[vehicle]\n"
            f"position = [0.0, 0.0]\n"
            f"yaw_deg = {math.degrees(heading_rad):.4f}\n\n"
            + obstacles_toml(run.scene, start_m, heading_rad))


def node_toml(run: Run, url: str) -> str:
    """The node's override: the firmware's MAVLink port, the scenario's world placed by its
    pose, and the run's ``response_s``."""
    return (f'[onboard]\nautopilot = "mavlink"\nsensor = "sim"\nresponse_s = {run.response_s}\n'
            f'\n[mavlink]\nurl = "{url}"\ntake_control = true\nsetpoint_rate_hz = 50.0\n')


@dataclasses.dataclass
class Trace:
    """The vehicle as the ground station sees it (LOCAL_POSITION_NED, ENU): times (s),
    positions and velocities (m, m/s), and the clearance to the scene (m)."""

    t: list[float] = dataclasses.field(default_factory=list)
    p: list[np.ndarray] = dataclasses.field(default_factory=list)
    v: list[np.ndarray] = dataclasses.field(default_factory=list)
    clearance: list[float] = dataclasses.field(default_factory=list)
    closing: list[float] = dataclasses.field(default_factory=list)
    truth: list[float] = dataclasses.field(default_factory=list)
    """The clearance of the simulator's true position (m)."""
    target: list[tuple[float, float, float]] = dataclasses.field(default_factory=list)
    """(t, vx, vy) ENU of the autopilot's velocity target (POSITION_TARGET_LOCAL_NED)."""

    def rows(self, every_s: float = 0.05) -> list[list[float]]:
        """The trace thinned to one row per ``every_s``: t, clearance, closing speed, speed,
        x, y (ENU, m)."""
        out: list[list[float]] = []
        for t, c, s, v, p in zip(self.t, self.clearance, self.closing, self.v, self.p,
                                 strict=True):
            if not out or t - out[-1][0] >= every_s:
                out.append([round(t, 3), round(c, 4), round(s, 4),
                            round(float(np.hypot(v[0], v[1])), 4), round(float(p[0]), 4),
                            round(float(p[1]), 4)])
        return out

    def moving_since(self) -> float | None:
        """When the vehicle first moved faster than ``MOVING_MPS`` (None: not yet)."""
        for t, v in zip(self.t, self.v, strict=True):
            if float(np.hypot(v[0], v[1])) > MOVING_MPS:
                return t
        return None

    def rest_since(self) -> float | None:
        """The start of the first ``REST_HOLD_S`` after the motion began in which the vehicle
        closed on the scene slower than ``REST_MPS`` within 0.5 m of ``d_sf`` (None: not
        yet)."""
        start = self.moving_since()
        if start is None:
            return None
        since = None
        for t, c, s in zip(self.t, self.clearance, self.closing, strict=True):
            if t < start:
                continue
            if abs(s) < REST_MPS and c < D_SF + 0.5:
                since = t if since is None else since
                if t - since >= REST_HOLD_S:
                    return since
            else:
                since = None
        return None


def ned_to_enu_xy(north: float, east: float) -> np.ndarray:
    return np.array([east, north, 0.0])


def pose(gcs: Any) -> tuple[np.ndarray, float]:
    """The vehicle's local position (ENU, m) and heading (ENU, rad) now."""
    gcs.catch_up()
    lp = gcs.wait_message("LOCAL_POSITION_NED", 5.0)
    att = gcs.wait_message("ATTITUDE", 5.0)
    return ned_to_enu_xy(lp.x, lp.y), math.pi / 2.0 - float(att.yaw)


def settle(gcs: Any) -> None:
    """Wait (at most ``SETTLE_S``) until the vehicle has hovered below ``MOVING_MPS`` for 1 s."""
    deadline = time.monotonic() + SETTLE_S
    since = None
    while time.monotonic() < deadline:
        msg = gcs.recv(0.5)
        if msg is None or msg.get_type() != "LOCAL_POSITION_NED":
            continue
        if math.hypot(msg.vx, msg.vy) < MOVING_MPS:
            since = since or time.monotonic()
            if time.monotonic() - since >= 1.0:
                return
        else:
            since = None


@contextlib.contextmanager
def pilot(endpoint: str, v_max: float) -> Iterator[Callable[[], bool]]:
    """A master link connected to the node at ``endpoint`` pushing ``v_max`` forward at
    ``MASTER_HZ``; yields whether it holds control."""
    from ebsm.params import EbsmParams
    from haptic.link.master import MasterLink
    from haptic.loop import LoopState, Setpoint

    stop = threading.Event()
    ebsm = EbsmParams(d_sf=D_SF, v_max=v_max)
    v = np.array([v_max, 0.0, 0.0])
    with MasterLink(LinkParams(connect=endpoint, scouting=False), 42, ebsm=ebsm) as master:

        def push() -> None:
            while not stop.wait(1.0 / MASTER_HZ):
                master.offer(Setpoint(time.monotonic(), v, v, LoopState.OK, False))

        thread = threading.Thread(target=push, daemon=True)
        thread.start()
        try:
            yield lambda: master.has_control
        finally:
            stop.set()
            thread.join(2.0)


def _follow(gcs: Any, world: Any, trace: Trace, t0: float, truth_to_local: np.ndarray) -> None:
    """Add the ground station's newest message to ``trace``: LOCAL_POSITION_NED (the estimate),
    the simulator's truth (placed in the local frame by ``truth_to_local``, the offset between
    the two at the run's start) and the autopilot's velocity target."""
    from sim_device.sitl import TRUTH_MESSAGES

    msg = gcs.recv(0.1)
    kind = "" if msg is None else msg.get_type()
    if kind == "POSITION_TARGET_LOCAL_NED":
        trace.target.append((time.monotonic() - t0, float(msg.vy), float(msg.vx)))
    if kind == TRUTH_MESSAGES[gcs.kind]:
        north, east, _ = gcs.truth_ned_of(msg)
        p = ned_to_enu_xy(north, east) + truth_to_local
        trace.truth.append(float(np.min(np.linalg.norm(world.nearest_points(p, 0.0) - p,
                                                       axis=1))))
    if kind != "LOCAL_POSITION_NED":
        return
    p = ned_to_enu_xy(msg.x, msg.y)
    v = ned_to_enu_xy(msg.vx, msg.vy)
    t = time.monotonic() - t0
    nearest = world.nearest_points(p, 0.0)
    gaps = nearest - p
    dist = np.linalg.norm(gaps, axis=1)
    k = int(np.argmin(dist))
    trace.t.append(t)
    trace.p.append(p)
    trace.v.append(v)
    trace.clearance.append(float(dist[k]))
    trace.closing.append(float(v @ gaps[k] / max(dist[k], 1e-9)))


def _done(run: Run, trace: Trace, heading_rad: float, start_m: np.ndarray) -> bool:
    """The run's end: at rest at the walls, past the point obstacle."""
    if run.scene != "point":
        return trace.rest_since() is not None
    if not trace.p:
        return False
    f = np.array([math.cos(heading_rad), math.sin(heading_rad), 0.0])
    return float((trace.p[-1] - start_m) @ f) > START_M + 1.0


def fly(run: Run, gcs: Any, url: str, tmp: Path, traces: bool = False) -> dict[str, Any]:
    """One run on a hovering flight; its figures."""
    settle(gcs)
    start_m, heading = pose(gcs)
    north, east, _ = gcs.truth_ned_m()
    truth_to_local = start_m - ned_to_enu_xy(north, east)
    scenario, node = tmp / "scenario.toml", tmp / "node.toml"
    scenario.write_text(scenario_toml(run, start_m, heading))
    node.write_text(node_toml(run, url))
    world = vehicle_scenario(load_all([str(scenario)])).world
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    trace = Trace()
    t0 = time.monotonic()
    error = ""
    with vehicle_process([str(scenario), str(node)], endpoint, None, "vehicle") as proc, \
            pilot(endpoint, run.v_max):
        while time.monotonic() - t0 < RUN_TIMEOUT_S and not _done(run, trace, heading,
                                                                    start_m):
            _follow(gcs, world, trace, t0, truth_to_local)
        if not _done(run, trace, heading, start_m):
            error = f"not done within {RUN_TIMEOUT_S:.0f} s"
        summary = summary_of(proc, "the onboard node")
    return figures(run, trace, summary, error, traces)


def attempt(run: Run, gcs: Any, url: str, tmp: Path, log: Callable[[str], None],
            traces: bool = False, tries: int = 2) -> dict[str, Any]:
    """:func:`fly`, tried again when the node does not start (a loaded machine); a run that
    fails every time is a row with its error."""
    for k in range(tries):
        try:
            return fly(run, gcs, url, tmp, traces)
        except UserError as exc:
            log(f"{run}: {exc} (try {k + 1} of {tries})")
            error = str(exc)
    return figures(run, Trace(), {}, error)


def figures(run: Run, trace: Trace, summary: dict[str, Any], error: str,
            traces: bool = False) -> dict[str, Any]:
    """A run's row: closest approach, overshoot, time to rest, the identified model (and the
    trace, with ``traces``)."""
    start, rest = trace.moving_since(), trace.rest_since()
    closest = summary.get("min_distance")
    return {
        "firmware": run.firmware, "scene": run.scene, "v_max": run.v_max,
        "setting": run.setting, "index": run.index,
        "closest_m": closest,
        "overshoot_m": None if closest is None else D_SF - closest,
        "closest_gcs_m": min(trace.clearance) if trace.clearance else None,
        "closest_truth_m": min(trace.truth) if trace.truth else None,
        "rest_s": None if start is None or rest is None or run.scene == "point"
        else rest - start,
        "max_speed_mps": summary.get("max_speed"),
        "response": summary.get("autopilot", {}).get("response"),
        "collision": summary.get("collision"),
        "error": error or summary.get("error", ""),
    } | ({"trace": trace.rows(), "target": [[round(x, 3) for x in r] for r in trace.target]}
         if traces else {})


def cells(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (firmware, scene, v_max, setting): closest approach and overshoot (max, median),
    time to rest (median, max) and the identified models."""
    keys = sorted({(r["firmware"], r["scene"], r["v_max"], r["setting"]) for r in rows})
    out = []
    for key in keys:
        group = [r for r in rows if (r["firmware"], r["scene"], r["v_max"], r["setting"]) == key]
        over = [r["overshoot_m"] for r in group if r["overshoot_m"] is not None]
        rest = [r["rest_s"] for r in group if r["rest_s"] is not None]
        closest = [r["closest_m"] for r in group if r["closest_m"] is not None]
        out.append({
            "firmware": key[0], "scene": key[1], "v_max": key[2], "setting": key[3],
            "runs": len(group), "closest_min_m": min(closest) if closest else None,
            "overshoot_max_m": max(over) if over else None,
            "overshoot_median_m": float(np.median(over)) if over else None,
            "rest_median_s": float(np.median(rest)) if rest else None,
            "rest_max_s": max(rest) if rest else None,
            "models": [r["response"] for r in group if r["response"]],
            "errors": [r["error"] for r in group if r["error"]],
        })
    return out


def run_matrix(runs: list[Run], log: Callable[[str], None] = print,
               sitl_path: str | None = None, traces: bool = False,
               fly_speedup: float = 1.0) -> dict[str, Any]:
    """Fly ``runs`` (one SITL flight per firmware; ArduCopter at ``fly_speedup``, which the
    node, in real time, does not follow: only to show that it changes the result); rows,
    cells and the load beside them."""
    from sim_device.sitl import find_autopilots, prepare_flight

    rows: list[dict[str, Any]] = []
    loads = [os.getloadavg()]
    for firmware in dict.fromkeys(r.firmware for r in runs):
        path = find_autopilots(sitl_path, firmware)
        with prepare_flight(firmware, firmware=path, fly_speedup=fly_speedup) as flight, \
                tempfile.TemporaryDirectory(prefix="haptic-sitl-bench-") as tmp:
            gcs = flight.gcs
            gcs.set_message_interval(32, 20.0)  # LOCAL_POSITION_NED
            gcs.set_message_interval(30, 10.0)  # ATTITUDE
            gcs.set_message_interval(85, 20.0)  # POSITION_TARGET_LOCAL_NED (refused: none)
            gcs.request_truth(20.0)
            for run in (r for r in runs if r.firmware == firmware):
                t0 = time.monotonic()
                row = attempt(run, gcs, flight.node_url, Path(tmp), log, traces)
                row |= {"load_1min": os.getloadavg()[0], "wall_s": time.monotonic() - t0,
                        "speedup": fly_speedup if firmware == "ardupilot" else 1.0}
                rows.append(row)
                log(json.dumps(row))
        loads.append(os.getloadavg())
    return {"rows": rows, "cells": cells(rows), "load_avg": loads, "d_sf_m": D_SF,
            "start_m": START_M}


def sitl_benchmark(quick: bool) -> dict[str, Any]:
    """``haptic bench --only sitl``: the full matrix (quick: one run per cell); skipped when
    the firmware is not found."""
    from sim_device.sitl import SitlNotFound, find_autopilots

    if size(quick) == TINY:
        return {"skipped": "not run in tests (real firmware, real time)"}
    try:
        for firmware in FIRMWARES:
            find_autopilots(None, firmware)
    except SitlNotFound as exc:
        return {"skipped": str(exc)}
    return run_matrix(matrix(runs=1 if quick else RUNS), log=lambda line: print(
        line, file=sys.stderr, flush=True))


def sitl_line(r: dict[str, Any]) -> str:
    """The log line of ``sitl``."""
    if "skipped" in r:
        return f"skipped: {r['skipped']}"
    parts = [f"{c['firmware']} {c['scene']} {c['v_max']:g} {c['setting']}: over max "
             f"{c['overshoot_max_m']:.3f}" for c in r["cells"] if c["overshoot_max_m"] is not None]
    return "; ".join(parts)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.sitl_bench",
                                     description="a part of the sitl benchmark's matrix")
    parser.add_argument("--firmware", action="append", choices=FIRMWARES)
    parser.add_argument("--scene", action="append", choices=SCENES)
    parser.add_argument("--v-max", action="append", type=float)
    parser.add_argument("--setting", action="append",
                        help='response_s: "0", "old", "auto" or a number')
    parser.add_argument("--runs", type=int, default=RUNS)
    parser.add_argument("--sitl", help="folder of the SITL firmware")
    parser.add_argument("--out", help="write the JSON report here")
    parser.add_argument("--traces", action="store_true", help="keep each run's trace")
    parser.add_argument("--fly-speedup", type=float, default=1.0,
                        help="ArduCopter's SIM_SPEEDUP in flight (the node runs in real time)")
    args = parser.parse_args(argv)
    runs = matrix(args.firmware or FIRMWARES, args.scene or SCENES, args.v_max or V_MAX,
                  args.setting or SETTINGS, args.runs)
    report = run_matrix(runs, sitl_path=args.sitl, traces=args.traces,
                        fly_speedup=args.fly_speedup)
    text = json.dumps(report, indent=1)
    if args.out:
        Path(args.out).write_text(text)
    for cell in report["cells"]:
        print(json.dumps(cell))
    return 0


if __name__ == "__main__":
    sys.exit(main())
