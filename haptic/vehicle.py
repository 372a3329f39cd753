"""The vehicle side of the ``haptic`` command: ``haptic vehicle`` and ``vehicle-sim`` (the
onboard node, ``onboard.node``) and ``haptic autopilot-sim`` (the MAVLink autopilot double),
and starting them as child processes for ``haptic sim``."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

from ebsm.geometry import ScanGrid
from firmware_iface.zenoh_session import LinkParams
from haptic.config import Config
from haptic.errors import UserError
from haptic.processes import interrupt_and_reap
from haptic.scenario import vehicle_scenario
from onboard.adapters import AutopilotAdapter, SensorAdapter
from onboard.node import OnboardNode
from onboard.params import OnboardParams
from onboard.sim import PlacedScanner, SimVehicle
from sim_device.pacing import STOP_SIGNALS, stopped_by_signals
from sim_device.sitl_serve import KINDS as SITL_KINDS

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
READY_TIMEOUT_S = 30.0


def _side(link: LinkParams, role: str, endpoints: str | None) -> LinkParams:
    """``[link]`` for the side that ``role``s ("listen" or "connect"): on ``endpoints`` when
    given (and nothing the other way), else on the loopback default when neither side is
    configured, else as configured."""
    other = "connect" if role == "listen" else "listen"
    if endpoints is not None:
        return dataclasses.replace(link, **{role: endpoints, other: ""})
    if not link.listen and not link.connect:
        return dataclasses.replace(link, **{role: DEFAULT_ENDPOINT})
    return link


def vehicle_link(link: LinkParams, listen: str | None = None) -> LinkParams:
    """The vehicle's ``[link]``: it listens (``listen``, or the loopback default)."""
    return _side(link, "listen", listen)


def master_link(link: LinkParams, connect: str | None = None) -> LinkParams:
    """The master's ``[link]``: it connects (``connect``, or the loopback default)."""
    return _side(link, "connect", connect)


def signals_stop(stop: threading.Event) -> contextlib.AbstractContextManager[None]:
    """SIGINT, SIGTERM and SIGHUP (the terminal closed) set ``stop`` (main thread only) for
    the duration of the block."""
    return stopped_by_signals(stop.set, (*STOP_SIGNALS, signal.SIGHUP))


def onboard_node(cfg: Config, listen: str | None = None, sim: bool = False) -> OnboardNode:
    """The onboard node of ``cfg``: its adapters per ``[onboard]`` (both ``sim`` when
    ``sim``; the pair was checked with the config, ``OnboardParams.pairing_problem``), the
    vehicle's side of ``[link]`` (listening on ``listen`` when given)."""
    onboard = cfg.onboard
    if sim:
        onboard = dataclasses.replace(onboard, autopilot="sim", sensor="")
    if onboard.autopilot != "sim":
        sensor, autopilot = _real_adapters(cfg, onboard)
        grid = _summary_grid(cfg) if onboard.sensor_kind == "sim" else None
        return OnboardNode(vehicle_link(cfg.link, listen), cfg.ebsm, onboard, sensor,
                           autopilot, grid, catch_up=False)
    vehicle = SimVehicle(vehicle_scenario(cfg), onboard.sim_physics_hz)
    s = cfg.scanner
    # the guard steps at least as often as the simulated scanner scans
    scan_hz = s.rate_hz if s.rate_hz > 0 else onboard.sim_physics_hz
    onboard = dataclasses.replace(onboard, rate_hz=max(onboard.rate_hz, scan_hz))
    return OnboardNode(vehicle_link(cfg.link, listen), cfg.ebsm, onboard, vehicle, vehicle,
                       _summary_grid(cfg), catch_up=True)


def _summary_grid(cfg: Config) -> ScanGrid | None:
    """The grid a simulated scanner's scans are summarised on for the master (None: sent
    whole)."""
    s = cfg.scanner
    return ScanGrid.from_fov(s.fov_deg, s.bins, s.rows, s.fov_el_deg) if s.bins > 0 else None


def _real_adapters(cfg: Config, onboard: OnboardParams) -> tuple[SensorAdapter,
                                                                  AutopilotAdapter]:
    """The sensor and autopilot adapters of ``[onboard]`` for a real autopilot (``mavlink``,
    ``ros2``); one object when both roles are the same kind, and ``sim`` as the sensor is the
    scenario's scanner placed by the autopilot's pose."""
    sensor_kind = onboard.sensor_kind
    made: dict[str, Any] = {}
    if "mavlink" in (onboard.autopilot, sensor_kind):
        from onboard.mavlink import MavlinkVehicle

        try:
            made["mavlink"] = MavlinkVehicle(cfg.mavlink, cfg.ebsm.scan_timeout,
                                             ranges_in=sensor_kind == "mavlink",
                                             guard_rate_hz=onboard.rate_hz)
        except (OSError, ValueError) as exc:
            raise UserError(f"{cfg.source}: [mavlink] signing_key {exc}") from None
    if "ros2" in (onboard.autopilot, sensor_kind):
        from onboard.ros2 import Ros2Vehicle

        made["ros2"] = Ros2Vehicle(cfg.ros2, cfg.ebsm.scan_timeout,
                                   sensor=sensor_kind == "ros2",
                                   autopilot=onboard.autopilot == "ros2")
    if sensor_kind == "sim":
        made["sim"] = PlacedScanner(vehicle_scenario(cfg), made[onboard.autopilot])
    return made[sensor_kind], made[onboard.autopilot]


def run_vehicle(cfg: Config, duration_s: float | None, listen: str | None = None,
                quiet: bool = False, sim: bool = False) -> dict:
    """``haptic vehicle`` (``vehicle-sim`` with ``sim``): serve until ``duration_s`` or a
    signal; the run summary (SPEC §6)."""
    node = onboard_node(cfg, listen, sim)
    stop = threading.Event()
    with signals_stop(stop):
        watcher = threading.Thread(target=lambda: (stop.wait(), node.stop()), daemon=True)
        watcher.start()
        name = "vehicle-sim" if sim else "vehicle"
        announcer = threading.Thread(target=_announce_ready, args=(node, name, quiet),
                                     daemon=True)
        announcer.start()
        try:
            return node.run(duration_s)
        finally:
            stop.set()


def _announce_ready(node: OnboardNode, name: str, quiet: bool) -> None:
    if node.ready.wait(READY_TIMEOUT_S) and not quiet:
        link = node.link
        print(f"{name}: ready, {link.keys.base} on {link.listen or link.connect}",
              file=sys.stderr, flush=True)


def _await_ready(proc: subprocess.Popen, what: str, timeout_s: float = READY_TIMEOUT_S) -> str:
    """Wait for a child's ``...: ready`` line on stderr, and return it. A child that ends
    first is a UserError at once, with its exit code and the last line it said; one that says
    nothing in time, a UserError saying so."""
    deadline = time.monotonic() + timeout_s
    said: list[str] = []
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stderr], [], [], 0.5)
        line = proc.stderr.readline() if ready else ""
        if "ready" in line:
            return line.strip()
        if line.strip():
            said.append(line.strip())
        if (ready and not line) or proc.poll() is not None:  # its end of the pipe closed
            said += [text.strip() for text in proc.stderr.read().splitlines() if text.strip()]
            try:
                ended = f"it exited with code {proc.wait(timeout=STOP_WAIT_S)}"
            except subprocess.TimeoutExpired:
                ended = "it closed its stderr"
            last = f": {said[-1]}" if said else ""
            raise UserError(f"{what} did not start: {ended}{last}")
    last = f" (its last line: {said[-1]})" if said else ""
    raise UserError(f"{what} did not start: nothing said within {timeout_s:.0f} s{last}")


def _child(args: list[str], files: list[str]) -> subprocess.Popen:
    for f in files:
        args += ["--config", f]
    return subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            env=os.environ | {"PYTHONUNBUFFERED": "1"})


@contextlib.contextmanager
def vehicle_process(files: list[str], listen: str, duration_s: float | None,
                    command: str = "vehicle-sim") -> Iterator[subprocess.Popen]:
    """``haptic vehicle-sim`` (or ``command``, e.g. ``vehicle`` with a MAVLink autopilot) as a
    child process, ready to serve (for ``duration_s``, or until ended when None); always ended
    and reaped."""
    duration = "inf" if duration_s is None else str(duration_s)
    proc = _child([sys.executable, "-m", "haptic.cli", command, "--listen", listen,
                   "--duration", duration, "--json"], files)
    try:
        _await_ready(proc, "the onboard node")
        yield proc
    finally:
        interrupt_and_reap(proc, 5.0)


@contextlib.contextmanager
def autopilot_process(files: list[str], flavour: str, url: str) -> Iterator[subprocess.Popen]:
    """``haptic autopilot-sim`` (the MAVLink autopilot double) as a child process, ready, its
    scene's clock started when the node has taken control; always ended and reaped."""
    proc = _child([sys.executable, "-m", "haptic.cli", "autopilot-sim", "--flavour", flavour,
                   "--url", url, "--json", "--world-from-offboard"], files)
    try:
        _await_ready(proc, f"the {flavour} autopilot double")
        yield proc
    finally:
        interrupt_and_reap(proc, 5.0)


@contextlib.contextmanager
def sitl_process(kind: str, sitl_path: str | None) -> Iterator[tuple[subprocess.Popen, str]]:
    """Real firmware (``px4-sitl`` or ``ardupilot-sitl``) booted, armed and hovering, its
    ground station in a child process (``sim_device.sitl_serve``); yields the process and the
    URL the onboard node reaches it on; always ended and reaped (the child stops the firmware).
    A missing firmware is the one-line UserError that says where to get it."""
    from sim_device.sitl import SitlNotFound, find_autopilots

    firmware = SITL_KINDS[kind]
    try:
        find_autopilots(sitl_path, firmware)
    except SitlNotFound as exc:
        raise UserError(str(exc)) from None
    args = [sys.executable, "-m", "sim_device.sitl_serve", firmware]
    proc = _child(args + (["--sitl", sitl_path] if sitl_path else []), [])
    try:
        line = _await_ready(proc, f"{kind} (SITL)", SITL_READY_TIMEOUT_S)
        yield proc, line.rsplit(" ", 1)[-1]
    finally:
        interrupt_and_reap(proc, STOP_WAIT_S)


@contextlib.contextmanager
def ros2_robot_process(files: list[str], listen: str) -> Iterator[subprocess.Popen]:
    """``haptic ros2-sim`` (the ROS 2 robot double) as a child process listening on
    ``listen``, ready, its scene's clock started by the first velocity command; always ended
    and reaped."""
    proc = _child([sys.executable, "-m", "haptic.cli", "ros2-sim", "--listen", listen,
                   "--json"], files)
    try:
        _await_ready(proc, "the ROS 2 robot double")
        yield proc
    finally:
        interrupt_and_reap(proc, 5.0)


SITL_READY_TIMEOUT_S = 240.0
"""s a SITL firmware may take to boot, get its fix, arm and take off (about 40 s at
ArduCopter's speedup 1; booted at 10 it is some 10 s, more on a slow, loaded machine)."""

VEHICLES = ("sim", "px4", "ardupilot", "ros2", *SITL_KINDS)
"""What ``haptic sim --vehicle`` flies: the simulated vehicle, or a MAVLink autopilot double
or a ROS 2 robot double behind the onboard node, or real PX4 or ArduCopter firmware in SITL
(its world the scenario's, seen by the simulated scanner placed by the firmware's pose)."""


MAX_FLEET = 64
"""The most vehicles ``haptic sim --fleet`` starts (each is a process)."""
FLEET_NAME = "uav{}"
"""The names of ``haptic sim --fleet``'s vehicles, from 1."""
LIGHT_FLEET = 6
"""From this many vehicles on, ``haptic sim --fleet`` gives each a lighter simulation (see
``LIGHT_OVERRIDE``): 2 cores hold about five full ones beside the master."""
LIGHT_OVERRIDE = (
    "[scanner]\nrate_hz = 20.0\n\n[onboard]\nsim_physics_hz = 100.0\nrate_hz = 20.0\n"
    "state_rate_hz = 20.0\n"
)
"""A large fleet's lighter vehicles: scans, guard and states at 20 Hz, physics at 100 Hz."""


FLEET_SPACING_M = 20.0
"""How far apart along world y ``haptic sim --fleet`` places its vehicles' copies of the world
(``[vehicle] origin``), so that their reported positions do not coincide."""


def fleet_names(count: int) -> list[str]:
    """The names of a fleet of ``count`` simulated vehicles: uav1, uav2, ..."""
    return [FLEET_NAME.format(k + 1) for k in range(count)]


@contextlib.contextmanager
def simulated_fleet(files: list[str], count: int, router: str,
                    duration_s: float | None) -> Iterator[Any]:
    """``count`` simulated vehicles (``haptic vehicle-sim``, each its own process with its
    own copy of the scenario's world, the copies ``FLEET_SPACING_M`` apart, lighter from
    ``LIGHT_FLEET`` on), clients of the router
    at ``router``, all ready. Yields a function that ends them and returns their summaries by
    name; they are always ended and reaped."""
    import tempfile

    from haptic.config import load_all

    duration = "inf" if duration_s is None else str(duration_s)
    dims = load_all(files).scenario.dims
    procs: dict[str, subprocess.Popen] = {}
    with tempfile.TemporaryDirectory(prefix="haptic-fleet-") as tmp:
        try:
            for k, name in enumerate(fleet_names(count)):
                origin = [0.0, k * FLEET_SPACING_M, 0.0][:dims]
                override = os.path.join(tmp, f"{name}.toml")
                with open(override, "w", encoding="utf-8") as fh:
                    fh.write((LIGHT_OVERRIDE + "\n" if count >= LIGHT_FLEET else "")
                             + f'[link]\nmode = "client"\nlisten = ""\nconnect = "{router}"\n'
                             f'vehicle = "{name}"\n\n[vehicle]\norigin = {origin}\n')
                procs[name] = _child([sys.executable, "-m", "haptic.cli", "vehicle-sim",
                                      "--duration", duration, "--json"], [*files, override])
            for name, proc in procs.items():
                _await_ready(proc, f"vehicle {name}", READY_TIMEOUT_S + count)

            def finish() -> dict[str, dict]:
                for proc in procs.values():
                    if proc.poll() is None:
                        proc.send_signal(signal.SIGINT)
                return {name: summary_of(proc, f"vehicle {name}", interrupted=True)
                        for name, proc in procs.items()}

            yield finish
        finally:
            for proc in procs.values():
                interrupt_and_reap(proc, 5.0)


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


STOP_WAIT_S = 15.0
"""s a child is given to print its summary and exit after SIGINT, then again after SIGTERM,
before it is killed (a SITL or a starved double can take long)."""


def summary_of(proc: subprocess.Popen, what: str, wait_s: float = STOP_WAIT_S,
               interrupted: bool = False) -> dict:
    """Interrupt a child that prints its JSON summary last (unless ``interrupted`` already: a
    second Ctrl-C could cut its summary short), and read that summary. A child
    that does not stop in time is terminated, then killed; never raises for that: the
    summary says ``{"stopped": "terminated" | "killed", "child": what}`` (with whatever it
    printed), and a child that printed no summary gives ``{"error": ...}``."""
    import json

    if not interrupted:
        proc.send_signal(signal.SIGINT)
    stopped = ""
    try:
        out, err = proc.communicate(timeout=wait_s)
    except subprocess.TimeoutExpired:
        proc.terminate()
        stopped = "terminated"
        try:
            out, err = proc.communicate(timeout=wait_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            stopped = "killed"
            out, err = proc.communicate()
    try:
        summary = json.loads(out.strip().splitlines()[-1])
    except (json.JSONDecodeError, IndexError):
        summary = {"error": f"{what} gave no summary: {err.strip()[-200:]}"}
    if not isinstance(summary, dict):
        summary = {"error": f"{what} gave no summary object"}
    if stopped:
        summary["stopped"] = {"child": what, "how": stopped}
    return summary


@contextlib.contextmanager
def _sitl_vehicle(files: list[str], kind: str, endpoint: str, duration_s: float | None,
                  sitl_path: str | None) -> Iterator[Any]:
    """``haptic vehicle`` with the MAVLink autopilot (``take_control``) and the simulated
    scanner placed by its pose (``sensor = "sim"``: the scenario's world around the SITL
    vehicle), flying real firmware hovering in SITL (:func:`sitl_process`)."""
    import tempfile

    with sitl_process(kind, sitl_path) as (sitl, url), \
            tempfile.TemporaryDirectory(prefix=f"haptic-sim-{kind}-") as tmp:
        override = os.path.join(tmp, f"{kind}.toml")
        with open(override, "w", encoding="utf-8") as fh:
            # [onboard] response_s is the default, "auto": the node identifies the firmware's
            # velocity response itself (issue 29)
            fh.write(f'[onboard]\nautopilot = "mavlink"\nsensor = "sim"\n\n[mavlink]\n'
                     f'url = "{url}"\ntake_control = true\nsetpoint_rate_hz = 50.0\n')
        with vehicle_process([*files, override], endpoint, duration_s, "vehicle") as node:

            def finish() -> dict:
                onboard = summary_of(node, "the onboard node")
                firmware = summary_of(sitl, f"{kind} (SITL)")
                autopilot = onboard.get("autopilot", {}) | {"sitl": firmware}
                return with_stragglers(onboard | {"autopilot": autopilot}, onboard, firmware)

            yield finish


def with_stragglers(summary: dict, *parts: dict) -> dict:
    """``summary`` with ``stopped``: every child of ``parts`` that had to be terminated or
    killed (absent when all stopped in time)."""
    late = [p["stopped"] for p in parts if "stopped" in p]
    out = {k: v for k, v in summary.items() if k != "stopped"}
    return out | ({"stopped": late} if late else {})


@contextlib.contextmanager
def simulated_vehicle(files: list[str], kind: str, endpoint: str,
                      duration_s: float | None, sitl_path: str | None = None) -> Iterator[Any]:
    """The vehicle side of ``haptic sim`` in child processes, ready: ``sim`` is ``haptic
    vehicle-sim``; ``px4`` and ``ardupilot`` are ``haptic vehicle`` with MAVLink adapters (and
    ``take_control``) flying ``haptic autopilot-sim`` over UDP on 127.0.0.1; ``ros2`` is
    ``haptic vehicle`` with the ROS 2 adapters (a zenoh client) flying ``haptic ros2-sim``
    (a zenoh peer listening on a free TCP port of 127.0.0.1). Yields a function that ends them
    and returns the vehicle's summary (SPEC §6 from whoever simulates the world, plus the
    node's ``link``, ``guard`` and ``autopilot``, the double's counters under ``autopilot``
    ``double``)."""
    if kind == "sim":
        with vehicle_process(files, endpoint, duration_s) as proc:
            yield lambda: summary_of(proc, "the simulated vehicle")
        return
    if kind not in VEHICLES:
        raise UserError(f"unknown vehicle {kind!r} (one of {', '.join(VEHICLES)})")
    if kind in SITL_KINDS:
        with _sitl_vehicle(files, kind, endpoint, duration_s, sitl_path) as finish:
            yield finish
        return
    import tempfile

    if kind == "ros2":
        ros2_ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        # client mode (listen empty) reaches the double's peer as it would reach rmw_zenohd
        override_text = (f'[onboard]\nautopilot = "ros2"\nsensor = ""\n\n[ros2]\n'
                         f'connect = "{ros2_ep}"\nlisten = ""\n')
        double_cm = ros2_robot_process(files, ros2_ep)
        what, counters = "the ROS 2 robot double", "ros2"
    else:
        port = free_udp_port()
        override_text = (f'[onboard]\nautopilot = "mavlink"\n\n[mavlink]\n'
                         f'url = "udpin:127.0.0.1:{port}"\ntake_control = true\n'
                         "setpoint_rate_hz = 50.0\n")
        double_cm = autopilot_process(files, kind, f"udpout:127.0.0.1:{port}")
        what, counters = f"the {kind} autopilot double", "mavlink"
    with tempfile.TemporaryDirectory(prefix=f"haptic-sim-{kind}-") as tmp:
        override = os.path.join(tmp, f"{kind}.toml")
        with open(override, "w", encoding="utf-8") as fh:
            fh.write(override_text)
        with double_cm as double, \
                vehicle_process([*files, override], endpoint, duration_s, "vehicle") as node:

            def finish() -> dict:
                # the simulated world stops first: without its node it would fly unguarded
                world = summary_of(double, what)
                onboard = summary_of(node, "the onboard node")
                autopilot = onboard.get("autopilot", {}) | {"double": world.get(counters, {})}
                return with_stragglers(
                    world | {k: onboard[k] for k in ("link", "guard") if k in onboard}
                    | {"autopilot": autopilot}, world, onboard)

            yield finish
