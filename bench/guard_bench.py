"""The ``guard`` benchmark (SPEC §8): moving obstacles through the whole system, the master
healthy and starved, the least clearance against the offline value and Lemma 2's bound.

Every run is the whole system in separate processes on loopback: ``haptic vehicle-sim`` (the
onboard node with the simulated vehicle), ``haptic console --headless`` (the master and its
simulated joystick) and zenoh between them. Modes:

- ``normal``: nothing is done to the master;
- ``stopped``: once the obstacle pushes the vehicle inside ``d_sf``, the master is stopped
  (SIGSTOP) for 6 s, then continued;
- ``slowed``: from then on the master runs 10 ms in every 40 (SIGSTOP for 30 ms, SIGCONT for
  10 ms): a loop at a quarter of its rate, with its link and slack starved alike.

The offline value is ``haptic simulate`` of the same scenario: the pilot pushing throughout,
the guard on every step. Lemma 2's bound is ``(sqrt(2) - 1) d_sf`` less what the obstacle and
the vehicle travel in one scan period. Quick runs short paper-like scenes (9 s); full runs
the paper's shipped moving scenes (20 s) and one at half of ``v_max`` with ``d_sf`` 1.0.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

from bench.timing import FULL, QUICK, TINY, size
from firmware_iface.zenoh_session import DEFAULT_VEHICLE
from haptic.config import load_all
from haptic.processes import free_tcp_port
from haptic.reproduce import scenario_path
from haptic.scenario import offline_scenario
from haptic.vehicle import summary_of, vehicle_process
from sim_device.closed_loop import run

MODES = ("normal", "stopped", "slowed")
STOP_S = 6.0
SLOW_RUN_S, SLOW_STOP_S = 0.010, 0.030
TOLERANCE_M = 0.1

SCENE = """
name = "{name}"
duration = {duration}
dt = 0.002
dims = 2

[ebsm]
d_sf = {d_sf}
v_max = 0.5

[scanner]
fov_deg = 360.0
beams = 360
rate_hz = {scan_hz}

[vehicle]
position = [{x0}, 0.0]
yaw_deg = 180.0

[[world.obstacles]]
kind = "point"
position = [0.0, 0.0]
velocity = [{speed}, 0.0]
move_after = {move_after}

[operator]
v_ref = [[0.0, 0.5, 0.0]]
"""


def closing_scene(path: Path, name: str, d_sf: float, speed: float, x0: float,
                  move_after: float, duration_s: float, scan_hz: float = 40.0) -> Path:
    """Write a scenario: the vehicle ``x0`` from a point obstacle, the pilot at full speed
    toward it, the obstacle closing at ``speed`` after ``move_after``."""
    path.write_text(SCENE.format(name=name, duration=duration_s, d_sf=d_sf, speed=speed,
                                 x0=x0, move_after=move_after, scan_hz=scan_hz))
    return path


def lemma2_bound_m(d_sf: float, speed: float, v_max: float, scan_hz: float) -> float:
    """Lemma 2's least clearance: ``(sqrt(2) - 1) d_sf`` less one scan period's travel."""
    return (math.sqrt(2.0) - 1.0) * d_sf - (speed + v_max) / scan_hz


@contextlib.contextmanager
def master_console(files: list[str], connect: str, duration_s: float
                   ) -> Iterator[subprocess.Popen]:
    """``haptic console --headless --json`` as a child process flying the scenario's vehicle
    (``--select``: the scenarios name none, and a master without one flies none); ended and
    reaped."""
    args = [sys.executable, "-m", "haptic.cli", "console", "--headless", "--json",
            "--duration", str(duration_s), "--connect", connect,
            "--select", f"0:{DEFAULT_VEHICLE}"]
    for f in files:
        args += ["--config", f]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, signal.SIGCONT)
            proc.kill()
        proc.communicate()


def _starve(proc: subprocess.Popen, mode: str, stop: threading.Event) -> None:
    """Stop the master once (``stopped``) or keep it at a quarter of its time (``slowed``)
    until ``stop``; it is always left running."""
    try:
        if mode == "stopped":
            os.kill(proc.pid, signal.SIGSTOP)
            stop.wait(STOP_S)
            return
        while not stop.is_set():
            os.kill(proc.pid, signal.SIGSTOP)
            stop.wait(SLOW_STOP_S)
            os.kill(proc.pid, signal.SIGCONT)
            stop.wait(SLOW_RUN_S)
    except ProcessLookupError:
        return
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, signal.SIGCONT)


def run_scene(path: Path, mode: str, starve_after_s: float, starve_for_s: float,
              duration_s: float) -> dict:
    """One run of the whole system on scenario ``path``; the vehicle's summary. The master is
    starved (``mode``) from ``starve_after_s`` after it started, for ``starve_for_s``."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    files = [str(path)]
    with vehicle_process(files, endpoint, duration_s + 60.0) as vehicle:
        with master_console(files, endpoint, duration_s) as master:
            if mode != "normal":
                time.sleep(starve_after_s)
                stop = threading.Event()
                starver = threading.Thread(target=_starve, args=(master, mode, stop),
                                           daemon=True)
                starver.start()
                time.sleep(starve_for_s)
                stop.set()
                starver.join(timeout=5.0)
            master.communicate(timeout=duration_s + 60.0)
        return summary_of(vehicle, "the simulated vehicle")


@dataclasses.dataclass(frozen=True)
class Scene:
    """A moving-obstacle scene of the benchmark."""

    name: str
    path: Path
    d_sf: float
    speed: float
    move_after_s: float
    duration_s: float
    scan_hz: float


def _scenes(tmp: Path, kind: str) -> list[Scene]:
    if kind == FULL:
        out = []
        for name in ("paper_moving_0.2.toml", "paper_moving_0.5.toml"):
            cfg = load_all([str(scenario_path(name))])
            (obstacle,) = cfg.world.obstacles
            out.append(Scene(cfg.scenario.name, scenario_path(name), cfg.ebsm.d_sf,
                             float(math.hypot(*obstacle.velocity)), obstacle.move_after,
                             cfg.scenario.duration, cfg.scanner.rate_hz))
        half = closing_scene(tmp / "half.toml", "half of v_max, d_sf 1.0", 1.0, 0.25, 3.0,
                             10.0, 20.0)
        return [*out, Scene("half of v_max, d_sf 1.0", half, 1.0, 0.25, 10.0, 20.0, 40.0)]
    duration = 9.0 if kind == QUICK else 5.0
    specs = [("paper-like, 0.2 m/s", 0.8, 0.2), ("half of v_max, d_sf 1.0", 1.0, 0.25),
             ("paper-like, 0.5 m/s = v_max", 0.8, 0.5)]
    if kind == TINY:
        specs = specs[2:]
    return [Scene(name, closing_scene(tmp / f"scene{i}.toml", name, d, u, d + 0.15, 2.0,
                                      duration), d, u, 2.0, duration, 40.0)
            for i, (name, d, u) in enumerate(specs)]


def guard_benchmark(quick: bool) -> dict:
    """``guard``: least clearance per scene and mode against the offline value and Lemma 2."""
    kind = size(quick)
    modes = ("normal", "stopped") if kind == TINY else MODES
    out: dict = {"modes": list(modes), "tolerance_m": TOLERANCE_M, "scenes": []}
    with tempfile.TemporaryDirectory(prefix="haptic-guard-bench-") as tmp:
        for scene in _scenes(Path(tmp), kind):
            offline = run(offline_scenario(load_all([str(scene.path)]))).summary
            bound = lemma2_bound_m(scene.d_sf, scene.speed, 0.5, scene.scan_hz)
            row: dict = {"scene": scene.name, "offline_m": offline["min_distance"],
                         "lemma2_bound_m": bound, "runs": {}}
            stop_for = STOP_S if kind != TINY else 2.0
            for mode in modes:
                summary = run_scene(scene.path, mode, scene.move_after_s + 1.0,
                                    stop_for if mode == "stopped" else scene.duration_s * 0.5,
                                    scene.duration_s)
                md = summary["min_distance"]
                row["runs"][mode] = {
                    "min_m": md, "diff_m": md - offline["min_distance"],
                    "within_tolerance": abs(md - offline["min_distance"]) <= TOLERANCE_M,
                    "above_bound": md >= bound, "collision": summary["collision"],
                    "guard_steps": summary.get("guard", {}).get("steps", {}),
                    "setpoints": summary.get("link", {}).get("setpoints", 0),
                }
            out["scenes"].append(row)
    runs = [r for s in out["scenes"] for r in s["runs"].values()]
    out["all_within_tolerance"] = all(r["within_tolerance"] for r in runs)
    out["all_above_bound"] = all(r["above_bound"] for r in runs)
    return out


def guard_line(r: dict) -> str:
    """The log line of ``guard``."""
    parts = []
    for s in r["scenes"]:
        runs = ", ".join(f"{m} {v['min_m']:.3f}" for m, v in s["runs"].items())
        parts.append(f"{s['scene']}: offline {s['offline_m']:.3f} m, {runs} "
                     f"(bound {s['lemma2_bound_m']:.3f})")
    verdict = ("met" if r["all_within_tolerance"] and r["all_above_bound"] else "MISSED")
    return "; ".join(parts) + f" -> {verdict}"
