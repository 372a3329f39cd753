"""The ``haptic`` command (SPEC §4): one entry point, subcommands, one-line user errors."""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from collections.abc import Callable, Sequence
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import TYPE_CHECKING

from haptic.config import Config, ConfigError, defaults, load, load_all, render_defaults
from haptic.errors import UserError
from haptic.limits import check_limits, derived_summary, device_errors, device_warnings
from haptic.live.view import DEFAULT_LISTEN
from haptic.output import CsvWriter
from haptic.vehicle import MAX_FLEET, VEHICLES

if TYPE_CHECKING:
    from sim_device.netem import LinkSpec

DISTRIBUTION = "ebsm-haptics"
PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def package_version() -> str:
    """The installed version of the ``ebsm-haptics`` distribution, else the version in the
    source tree's pyproject.toml (``unknown`` when neither is found)."""
    try:
        return version(DISTRIBUTION)
    except PackageNotFoundError:
        pass
    try:
        return str(tomllib.loads(PYPROJECT.read_text())["project"]["version"])
    except (OSError, KeyError, tomllib.TOMLDecodeError):
        return "unknown"


def _cmd_simulate(args: argparse.Namespace) -> int:
    from haptic.scenario import offline_scenario
    from sim_device.closed_loop import COLUMNS, run

    cfg = checked(load(args.scenario))
    if args.out:
        with CsvWriter(Path(args.out), COLUMNS) as out:
            result = run(offline_scenario(cfg), on_rows=out.write, keep_trace=False)
    else:
        result = run(offline_scenario(cfg), keep_trace=False)
    if args.json:
        print(json.dumps(result.summary))
    else:
        s = result.summary
        md = s["min_distance"]
        print(
            f"{s['scenario']}: {s['steps']} steps, shape {s['shape']}, min distance "
            f"{'n/a' if md is None else f'{md:.4f} m'} at t = {s['min_distance_time']:.3f} s, "
            f"collision {'YES' if s['collision'] else 'no'}, final speed "
            f"{s['final_speed']:.3f} m/s"
        )
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from haptic.reproduce import reproduce

    for line in reproduce(Path(args.out)):
        print(line)
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from haptic.plot import plot_recording

    for path in plot_recording(args.recording, args.out):
        print(path)
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from bench.harness import run_benchmarks

    report = run_benchmarks(quick=args.quick, only=args.only, log=None if args.json else print)
    if args.json:
        print(json.dumps(report))
    return 0


def _cmd_doctor(args: argparse.Namespace) -> int:
    from haptic import doctor

    if not args.probe_s > 0:
        raise UserError(f"haptic doctor: --probe-s must be > 0, got {args.probe_s:g}")
    report = doctor.diagnose(args.probe_s)
    if args.json:
        print(json.dumps(doctor.as_json(report)))
    else:
        print("\n".join(doctor.lines(report)))
    return 0


def _load_or_defaults(paths: list[str] | None) -> Config:
    return load_all(list(paths)) if paths else defaults()


def checked(cfg: Config) -> Config:
    """The config if the device can render it (errors refuse it, warnings go to stderr):
    ``config check`` and every command that runs a config pass through here."""
    try:
        spec = cfg.device_params.spec
    except ValueError as exc:
        raise UserError(f"{cfg.source}: {exc}") from None
    report = check_limits(cfg.haptic, cfg.ebsm, spec)
    for warning in (*report.warnings, *device_warnings(cfg.device, cfg.haptic.rate_hz)):
        print(f"haptic: warning: {cfg.source}: {warning}", file=sys.stderr)
    errors = (*report.errors, *device_errors(cfg.device, cfg.haptic.rate_hz))
    if errors:
        raise UserError(f"{cfg.source}: {errors[0]}")
    return cfg


def _cmd_config(args: argparse.Namespace) -> int:
    if args.action == "show":
        sys.stdout.write(render_defaults())
        return 0
    if not args.file:
        raise UserError("haptic config check: give the file to check")
    cfg = checked(load(args.file))
    derived = derived_summary(cfg.device_params, cfg.haptic.rate_hz)
    if derived:
        print(f"{cfg.source}: {derived}")
    print(f"{cfg.source}: ok")
    return 0


def _cmd_device(args: argparse.Namespace) -> int:
    cfg = _load_or_defaults(args.config)
    if args.action == "monitor":
        from haptic.devices import monitor

        report = monitor(cfg, args.seconds, live=not args.json)
        if args.json:
            print(json.dumps(report))
        return 0
    if args.action == "calibrate":
        from haptic.calibrate import calibrate_device

        result = calibrate_device(cfg, live=not args.json)
        if args.json:
            print(json.dumps(result))
        return 0 if result["ok"] else 1
    from sim_device.emulator import DEFAULT_TRANSPORTS, run_emulator
    from sim_device.faults import FaultError, parse_fault_args

    try:
        faults = parse_fault_args(args.fault or [], cfg.faults)
    except FaultError as exc:
        raise UserError(str(exc)) from None
    from haptic.devices import scripted_pilot

    hand = None if args.steer else scripted_pilot(cfg)
    try:
        run_emulator(cfg.device_params,
                     args.transport or DEFAULT_TRANSPORTS[cfg.device.protocol], faults,
                     operator=cfg.operator, hand=hand, rate_hz=cfg.haptic.rate_hz,
                     link_path=args.link, joystick=cfg.joystick,
                     steer_fd=sys.stdin.fileno() if args.steer else None,
                     netft_port=args.netft_port)
    except ValueError as exc:
        raise UserError(f"{cfg.source}: {exc}") from None
    return 0


DEFAULT_SIM_SCENARIO = "paper_static.toml"


def _files(args: argparse.Namespace, default_scenario: str | None = None) -> list[str]:
    files = list(args.config or [])
    scenario = getattr(args, "scenario", None)
    if scenario:
        files.append(scenario)
    elif default_scenario is not None:
        from haptic.reproduce import scenario_path

        files.append(str(scenario_path(default_scenario)))
    return files


def _demo_config(args: argparse.Namespace) -> Config:
    """The checked config of a simulated vehicle's command: its files, or the demo scene when
    it is given none."""
    return checked(load_all(_files(args) or _files(args, DEFAULT_SIM_SCENARIO)))


def _print_summary(args: argparse.Namespace, summary: dict, line: Callable[[dict], str]) -> int:
    """Print a run's summary, as JSON with ``--json`` or as ``line`` gives it; the exit code."""
    if args.json:
        print(json.dumps(summary), flush=True)
    else:
        print(line(summary))
    return 0


def _cmd_vehicle(args: argparse.Namespace) -> int:
    from haptic.vehicle import run_vehicle

    cfg = checked(load_all(_files(args)))
    summary = run_vehicle(cfg, args.duration, args.listen, quiet=False,
                          sim=args.command == "vehicle-sim")
    return _print_summary(args, summary, _vehicle_line)


def _cmd_router(args: argparse.Namespace) -> int:
    import threading

    from firmware_iface.zenoh_session import LinkError
    from haptic.link.router import run_router
    from sim_device.pacing import stopped_by_signals

    cfg = checked(load_all(list(args.config or [])))
    stop = threading.Event()
    try:
        with stopped_by_signals(stop.set):
            summary = run_router(cfg.link, args.listen, args.duration, stop)
    except LinkError as exc:
        raise UserError(str(exc)) from None
    return _print_summary(args, summary, lambda s: (
        f"haptic router: served {s['served_s']:.1f} s on {', '.join(s['listen'])}; saw "
        f"{len(s['seen'])} liveliness tokens, {len(s['alive'])} alive at the end"))


def _cmd_autopilot_sim(args: argparse.Namespace) -> int:
    from haptic.scenario import vehicle_scenario
    from sim_device.autopilot import DoubleOptions, run_autopilot_sim

    cfg = _demo_config(args)
    try:
        # its range sensor scans at the scenario's [scanner] rate (at most 50 Hz)
        ranges_hz = min(50.0, cfg.scanner.rate_hz) if cfg.scanner.rate_hz > 0 else 10.0
        summary = run_autopilot_sim(args.flavour, vehicle_scenario(cfg), args.url,
                                    args.duration, DoubleOptions(
                                        ranges_hz=ranges_hz,
                                        world_from_offboard=args.world_from_offboard),
                                    quiet=False)
    except OSError as exc:
        raise UserError(f"haptic autopilot-sim: cannot open {args.url}: {exc}") from None
    return _print_summary(args, summary, _summary_line)


def _cmd_ros2_sim(args: argparse.Namespace) -> int:
    import zenoh

    from firmware_iface.zenoh_session import endpoints_problem
    from haptic.scenario import vehicle_scenario
    from sim_device.ros2_robot import RobotOptions, run_ros2_sim

    cfg = _demo_config(args)
    r = cfg.ros2
    # by default it listens where the onboard node's [ros2] connect looks for rmw_zenohd
    listen = r.connect if args.listen is None else args.listen
    connect = args.connect or ""
    for flag, value in (("--listen", listen), ("--connect", connect)):
        problem = endpoints_problem(value)
        if problem:
            raise UserError(f"haptic ros2-sim: {flag} {problem}")
    try:
        options = RobotOptions(domain_id=r.domain_id, namespace=r.namespace,
                               scan_topic=r.scan_topic, cmd_vel_topic=r.cmd_vel_topic,
                               cmd_vel_type=r.cmd_vel_type, odom_topic=r.odom_topic)
        summary = run_ros2_sim(vehicle_scenario(cfg), connect, listen, args.duration, options)
    except ValueError as exc:
        raise UserError(f"haptic ros2-sim: {exc}") from None
    except zenoh.ZError as exc:
        where = " and ".join(e for e in (listen, connect) if e)
        reason = (str(exc).splitlines() or [repr(exc)])[0][:200]
        raise UserError(f"haptic ros2-sim: cannot open a zenoh session on {where}: "
                        f"{reason}") from None
    return _print_summary(args, summary, _summary_line)


def _console_ui(args: argparse.Namespace, command: str) -> int:
    """The operator console: this process runs the UI, the master runs as a child serving
    it (``--serve-console``) with the same arguments."""
    from haptic.console.app import run_console

    argv = [sys.executable, "-m", "haptic.cli", command, "--headless", "--serve-console"]
    for f in args.config or []:
        argv += ["--config", f]
    for flag in ("scenario", "duration", "record", "connect", "vehicle", "sitl", "fleet",
                 "select", "foxglove", "link"):
        value = getattr(args, flag, None)
        if value is not None:
            argv += [f"--{flag}", str(value)]
    summary = run_console(argv, exit_with_master=args.duration is not None)
    if summary is not None:
        print(json.dumps(summary) if args.json else _master_line(summary))
        if "scenario" in summary and not args.json:
            print(_summary_line(summary))
    return 0


def _interactive(args: argparse.Namespace) -> bool:
    """True when the console should open: not ``--headless`` and a terminal to draw on
    (without one, e.g. in a script or a pipe, the run goes headless and says so)."""
    if args.headless or args.serve_console:
        return False
    if sys.stdin.isatty() and sys.stdout.isatty():
        return True
    print("haptic: no terminal for the console: running headless", file=sys.stderr)
    return False


def _cmd_console(args: argparse.Namespace) -> int:
    from haptic.app import run_master

    files = _files(args)
    cfg = checked(load_all(files))
    script = _script(args)
    if _interactive(args):
        return _console_ui(args, "console")
    summary = run_master(cfg, args.duration, live=not (args.json or args.serve_console),
                         connect=args.connect, files=files, record=args.record,
                         serve_console=args.serve_console, script=script,
                         live_view=_listen(args, cfg))
    if args.json and not args.serve_console:
        print(json.dumps(summary))
    return 0


def _cmd_sim(args: argparse.Namespace) -> int:
    from haptic.app import run_sim

    files = _files(args, DEFAULT_SIM_SCENARIO)
    cfg = checked(load_all(files))
    script = _script(args)
    if args.fleet is not None and not 1 <= args.fleet <= MAX_FLEET:
        raise UserError(f"haptic sim: --fleet must be 1 to {MAX_FLEET}, got {args.fleet}")
    if args.fleet is not None and args.vehicle != "sim":
        raise UserError("haptic sim: --fleet flies simulated vehicles (no --vehicle)")
    link = _link_spec(args)
    if _interactive(args):
        return _console_ui(args, "sim")
    summary = run_sim(cfg, files, args.duration, live=not (args.json or args.serve_console),
                      record=args.record, serve_console=args.serve_console,
                      vehicle=args.vehicle, sitl=args.sitl, fleet=args.fleet, script=script,
                      live_view=_listen(args, cfg), link=link)
    if args.serve_console:
        return 0
    return _print_summary(args, summary, _fleet_line if args.fleet else _summary_line)


def _link_spec(args: argparse.Namespace) -> LinkSpec | None:
    """The ``--link`` emulated link (``sim_device.netem.LinkSpec``), or None; UserError in
    one line when it is not one."""
    if args.link is None:
        return None
    from sim_device.netem import LinkSpecError, parse_link

    try:
        return parse_link(args.link)
    except LinkSpecError as exc:
        raise UserError(f"haptic sim: --{exc}") from None


def _listen(args: argparse.Namespace, cfg: Config) -> str:
    """Where the live view listens: ``--foxglove`` (checked: UserError in one line), else
    ``[foxglove] listen`` ("" none)."""
    from haptic.live.view import parse_listen

    if args.foxglove is None:
        return cfg.foxglove.listen
    try:
        parse_listen(args.foxglove)
    except ValueError as exc:
        raise UserError(f"haptic {args.command}: --foxglove: {exc}") from None
    return args.foxglove


def _script(args: argparse.Namespace) -> list | None:
    """The ``--select`` script, or None; UserError in one line when it is not one."""
    from haptic.session import selection_script

    if args.select is None:
        return None
    try:
        return selection_script(args.select)
    except ValueError as exc:
        raise UserError(f"haptic {args.command}: {exc}") from None


def _fleet_line(s: dict) -> str:
    """One line of a fleet run: what each vehicle's world saw, and which were flown."""
    parts = [f"{name}: min distance "
             + ("n/a" if v.get("min_distance") is None else f"{v['min_distance']:.3f} m")
             + (", COLLISION" if v.get("collision") else "")
             for name, v in sorted(s.get("vehicles", {}).items())]
    flown = " -> ".join(str(sel["vehicle"]) for sel in s.get("fleet", {}).get("selections", []))
    return f"fleet of {len(parts)} ({'; '.join(parts)}); flown: {flown or 'none'}"


def _master_line(s: dict) -> str:
    """One line of a console session's summary."""
    loop, dev, link = s["loop"], s["device"], s["link"]
    clearance = (s.get("vehicle") or {}).get("min_clearance_m")
    seen = "n/a" if clearance is None else f"{clearance:.3f} m"
    return (f"loop {loop['rate_hz']:.1f} Hz (period error p99 {loop['period_error_us']['p99']:.0f}"
            f" us, {loop['overruns']} overruns); device {dev['frames_ok']} frames ok, "
            f"{dev['frames_bad']} bad, {dev['faults']} faults; link {link['setpoints']} set "
            f"points, {link['scans']} scans; least clearance seen {seen}")


def _vehicle_line(s: dict) -> str:
    """One line of an onboard node's run: the world's summary when it was simulated, and
    what the guard did."""
    guard = s.get("guard", {}).get("steps", {})
    did = ", ".join(f"{k} {v}" for k, v in guard.items() if v) or "no steps"
    link = s.get("link", {})
    tail = (f"guard: {did}; {link.get('setpoints', 0)} set points accepted, "
            f"{link.get('unauthenticated', 0)} unauthenticated, {link.get('ignored', 0)} ignored")
    return (_summary_line(s) + "; " + tail) if "scenario" in s else tail


def _summary_line(s: dict) -> str:
    md = s.get("min_distance")
    dist = "n/a" if md is None else f"{md:.4f} m"
    return (f"{s['scenario']}: min distance {dist} at t = {s['min_distance_time']:.3f} s, "
            f"collision {'YES' if s['collision'] else 'no'}, final speed "
            f"{s['final_speed']:.3f} m/s")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    p = argparse.ArgumentParser(
        prog="haptic",
        description="Energy-based haptic teleoperation "
        "master: EBSM set point modulation and the E-DKB.",
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("simulate", help="offline closed-loop simulation of a scenario")
    s.add_argument("scenario", help="scenario TOML file")
    s.add_argument("--out", help="write the per-step trace to this CSV")
    s.add_argument("--json", action="store_true", help="print the run summary as JSON")
    s.set_defaults(func=_cmd_simulate)

    def run_args(p: argparse.ArgumentParser, scenario_help: str) -> argparse.ArgumentParser:
        p.add_argument("--config", action="append", help="config TOML file (repeatable)")
        p.add_argument("--scenario", help=scenario_help)
        p.add_argument("--duration", type=float, help="seconds (default: the scenario's)")
        p.add_argument("--json", action="store_true", help="print the run summary as JSON")
        return p

    def record_arg(p: argparse.ArgumentParser) -> None:
        p.add_argument("--record", metavar="MCAP", help="record the session to this MCAP file "
                       "(Foxglove opens it; haptic plot draws it)")

    def select_arg(p: argparse.ArgumentParser) -> None:
        p.add_argument("--select", metavar="T:NAME,...", help="a script of selections: fly "
                       "vehicle NAME from T seconds after the start (e.g. 0:uav1,8:uav2; "
                       "NAME - : none), as the console's fleet keys would")

    def foxglove_arg(p: argparse.ArgumentParser) -> None:
        p.add_argument("--foxglove", nargs="?", const=DEFAULT_LISTEN, metavar="HOST:PORT",
                       help="serve the session live to the Foxglove app over its WebSocket "
                       f"protocol (default {DEFAULT_LISTEN}; overrides [foxglove] listen): "
                       "the recording's channels, the scan and the boundary in 3-D")

    def serve_arg(p: argparse.ArgumentParser) -> None:
        p.add_argument("--serve-console", action="store_true", help=argparse.SUPPRESS)

    sm = run_args(sub.add_parser("sim", help="the whole system on one machine (the demo)"),
                  f"scenario TOML file (default {DEFAULT_SIM_SCENARIO})")
    sm.add_argument("--headless", action="store_true",
                    help="no console: the scenario's scripted pilot flies")
    sm.add_argument("--vehicle", choices=VEHICLES, default="sim",
                    help="the vehicle side: the simulated vehicle (default), or the onboard node "
                    "flying a PX4 or ArduPilot autopilot double over MAVLink, a ROS 2 robot "
                    "double over rmw_zenoh's wire, or real PX4 or ArduCopter firmware in SITL "
                    "(px4-sitl, ardupilot-sitl: the scenario's world around it), on 127.0.0.1")
    sm.add_argument("--sitl", metavar="PATH", help="folder of the SITL firmware, tarballs or "
                    "unpacked (default: $HAPTIC_AUTOPILOTS, ~/.local/share/haptic/autopilots, "
                    "../shared/autopilots)")
    sm.add_argument("--fleet", type=int, metavar="N", help="a fleet: a zenoh router and N "
                    "simulated vehicles (uav1 ... uavN, each its own copy of the scenario's "
                    "world; lighter from 6 on), the master flying uav1 ([link] vehicle) and "
                    "picking the others from the console's fleet panel")
    sm.add_argument("--link", metavar="SPEC", help="emulate a network between the master and "
                    'the vehicle (or the fleet\'s router): e.g. "delay=80ms,jitter=20ms,'
                    'loss=2%%,reorder=1%%,rate=10mbit" each way, transport=udp (default: set '
                    "points, scans and states as datagrams, control over TCP) or tcp; see "
                    'docs/wire.md "Emulated links"')
    select_arg(sm)
    record_arg(sm)
    foxglove_arg(sm)
    serve_arg(sm)
    sm.set_defaults(func=_cmd_sim)

    co = run_args(sub.add_parser("console", help="the master loop and console against the "
                                 "configured device and vehicle"),
                  "scenario: the scripted pilot of a simulated device")
    co.add_argument("--headless", action="store_true", help="no console UI, a status line")
    co.add_argument("--connect", help="zenoh endpoints of the vehicle (overrides [link])")
    select_arg(co)
    record_arg(co)
    foxglove_arg(co)
    serve_arg(co)
    co.set_defaults(func=_cmd_console)

    for name, text in (("vehicle", "the onboard node for the vehicle's companion computer: the "
                        "guard, the autopilot and sensor adapters of [onboard] (sim, mavlink, "
                        "ros2)"),
                       ("vehicle-sim", "the onboard node with the simulated vehicle (haptic "
                        "vehicle with [onboard] autopilot and sensor = sim)")):
        vs = run_args(sub.add_parser(name, help=text),
                      "scenario TOML file: world, vehicle, scanner (simulated adapters)")
        vs.add_argument("--listen", help="zenoh endpoints to listen on (overrides [link])")
        vs.set_defaults(func=_cmd_vehicle)

    ro = sub.add_parser("router", help="a zenoh router for a fleet: vehicles and masters "
                        "connect to it as clients ([link] mode = \"client\")")
    ro.add_argument("--config", action="append", help="config TOML file (repeatable): its "
                    "[link] prefix and TLS keys")
    ro.add_argument("--listen", action="append", metavar="EP", help="zenoh endpoint to listen "
                    "on (repeatable or comma-separated; default [link] listen, else "
                    "tcp/0.0.0.0:7447, tls/ with TLS)")
    ro.add_argument("--duration", type=float, help="seconds (default: until Ctrl-C)")
    ro.add_argument("--json", action="store_true", help="print the summary as JSON")
    ro.set_defaults(func=_cmd_router)

    ap = run_args(sub.add_parser("autopilot-sim", help="a MAVLink autopilot double: a simulated "
                                 "copter and range sensor speaking MAVLink 2 as PX4 or "
                                 "ArduPilot do"),
                  "scenario TOML file: world, vehicle, scanner (default, with no --config "
                  f"either: {DEFAULT_SIM_SCENARIO})")
    ap.add_argument("--flavour", choices=("px4", "ardupilot"), required=True,
                    help="which autopilot to behave as")
    ap.add_argument("--url", default="udpout:127.0.0.1:14540",
                    help="pymavlink connection string (default udpout:127.0.0.1:14540, where "
                    "the onboard node listens by default)")
    ap.add_argument("--world-from-offboard", action="store_true",
                    help="the scenario's clock (moving obstacles) starts when the autopilot "
                    "first flies external set points (OFFBOARD / GUIDED), not at start")
    ap.set_defaults(func=_cmd_autopilot_sim)

    rs = run_args(sub.add_parser("ros2-sim", help="a ROS 2 robot double: a simulated vehicle "
                                 "publishing LaserScan and flying Twist on /cmd_vel over "
                                 "rmw_zenoh's wire (no ROS install)"),
                  "scenario TOML file: world, vehicle, scanner (default, with no --config "
                  f"either: {DEFAULT_SIM_SCENARIO})")
    rs.add_argument("--listen", help="zenoh endpoints to listen on as a peer (default: [ros2] "
                    "connect, where haptic vehicle looks for rmw_zenohd)")
    rs.add_argument("--connect", help="zenoh endpoints to connect to (a router; default none)")
    rs.set_defaults(func=_cmd_ros2_sim)

    pl = sub.add_parser("plot", help="PNG plots of a recorded session (MCAP)")
    pl.add_argument("recording", help="MCAP file written with --record")
    pl.add_argument("--out", default="out/plot", help="output folder (default out/plot)")
    pl.set_defaults(func=_cmd_plot)

    r = sub.add_parser("reproduce", help="regenerate the paper's Figs. 2-4 (PNG and CSV)")
    r.add_argument("--out", default="out/reproduce", help="output folder (default out/reproduce)")
    r.set_defaults(func=_cmd_reproduce)

    b = sub.add_parser("bench", help="run the benchmarks (SPEC §8)")
    b.add_argument("--quick", action="store_true", help="short runs, for CI")
    b.add_argument("--json", action="store_true", help="print the report as one JSON object")
    b.add_argument("--only", action="append", help="run only this benchmark (repeatable)")
    b.set_defaults(func=_cmd_bench)

    dr = sub.add_parser("doctor", help="what this machine gives a 1 kHz loop (real-time "
                        "rights, governor, SMT, wake-up latency) and what to do")
    dr.add_argument("--json", action="store_true", help="print the findings as one JSON object")
    dr.add_argument("--probe-s", type=float, default=5.0,
                    help="seconds of wake-up latency probe at each policy (default 5)")
    dr.set_defaults(func=_cmd_doctor)

    d = sub.add_parser("device", help="monitor or calibrate the configured joystick, or "
                       "emulate one")
    d.add_argument("action", choices=("monitor", "calibrate", "emulate"))
    d.add_argument("--config", action="append",
                   help="config TOML file (repeatable; default: the defaults)")
    d.add_argument("--seconds", type=float, help="monitor: stop after this long")
    d.add_argument("--json", action="store_true",
                   help="monitor, calibrate: print the result as JSON")
    d.add_argument("--transport", choices=("serial", "slcan", "udp"), default=None,
                   help="emulate: our serial protocol or an slcan adapter on a pseudo-terminal, "
                   "or a CAN-FD bus between processes (udp_loopback); default: serial for our "
                   "protocol, slcan for ODrive axes, udp for moteus controllers")
    d.add_argument("--netft-port", type=int, default=None,
                   help="emulate: the simulated Net F/T box's UDP port on 127.0.0.1 (default "
                   "[device] netft_port)")
    d.add_argument("--fault", action="append", metavar="K=V",
                   help="emulate: inject a fault (drop, corrupt, delay_ms, stall_at, stall_s, "
                   "disconnect_at, reconnect_after, stuck_sensor_at); repeatable")
    d.add_argument("--link", help="emulate: keep the port reachable at this path (udp: the "
                   "bus's GROUP:PORT)")
    d.add_argument("--steer", action="store_true", help="emulate: the hand pulls toward the "
                   "targets read from stdin, one 'x y z' (m) or 'off' a line (the console's "
                   "keys), instead of the scenario's script")
    d.set_defaults(func=_cmd_device)

    c = sub.add_parser("config", help="show the defaults or check a file")
    c.add_argument("action", choices=("show", "check"))
    c.add_argument("file", nargs="?", help="the file to check")
    c.set_defaults(func=_cmd_config)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``haptic`` command; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ConfigError, UserError) as exc:
        print(f"haptic: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("haptic: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
