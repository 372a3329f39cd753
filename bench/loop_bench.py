"""The haptic loop benchmarks (SPEC §8): ``loop`` (the 1 kHz loop paced for real against the
simulated joystick in its own process) and ``tick_us`` (the cost of one full tick)."""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import itertools
import json
import math
import os
import select
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator

import numpy as np

from bench.adversarial import crafted_scans
from bench.delta_rig import kinematic_rig
from bench.rights import without_sys_nice
from bench.timing import (
    FULL,
    QUICK,
    REFERENCE_CALIBRATION_US,
    TINY,
    at_reference_us,
    calibration_us,
    machine_stalls_per_s,
    percentiles_us,
    size,
    time_calls_calibrated,
)
from ebsm.boundary import Boundary, build_boundary
from ebsm.budget import OverBudgetError
from ebsm.geometry import ScanGrid
from ebsm.params import EbsmParams
from ebsm.scan import Scan
from firmware_iface import rtkit
from firmware_iface import vehicle_messages as vm
from firmware_iface.device import Device
from firmware_iface.params import DeviceParams
from firmware_iface.realtime import (
    GC_EVERY_TICKS,
    TickStats,
    gc_out_of_ticks,
    loop_waiter,
    realtime,
    realtime_permitted,
    run_fixed_rate,
)
from firmware_iface.transports import device_from_params
from firmware_iface.zenoh_session import DEFAULT_VEHICLE
from haptic.config import load_all
from haptic.loop import BoundaryMailbox, HapticLoop
from haptic.params import HapticParams
from haptic.passivity import PortObserver
from haptic.processes import free_tcp_port, interrupt_and_reap, joystick_process
from haptic.reproduce import scenario_path
from haptic.session import MasterSession
from haptic.vehicle import vehicle_process
from kinematics.delta import preset as delta_preset
from kinematics.linkage import Linkage, transpose_times
from sim_device.emulator import lockstep_rig
from sim_device.hand import ForceScript, TargetHand

DURATION_S = {TINY: 0.5, QUICK: 5.0, FULL: 60.0}
TICKS = {TINY: 300, QUICK: 5000, FULL: 30000}
SCAN_RATE_HZ = 40.0
RT_PRIORITY = 50
"""The real-time priority the loop thread asks for in the real-time runs, as ``[haptic]
rt_priority = -1`` does (SCHED_FIFO 50 directly; rtkit grants its highest, 20 by default)."""
TARGETS = {"p99_us": 50.0, "p999_us": 250.0, "overruns": 0, "tick_p99_us": 100.0,
           "passivity_us": 2.0}
DELTA_LINKAGE = "omega-like"
"""The delta geometry of ``tick_us``'s ``delta`` row (its workspace holds the bench hand's
reach; the cost is the same for any geometry)."""
CALIBRATION_BLOCK = 250
"""Ticks between two calibrations in ``tick_us`` (each tick is set against the one after it)."""
TWINS = 3
"""Identical rigs ``tick_us`` steps in turn, tick by tick, for each row: the same inputs give
each the same work, so a tick's own cost is the least of its twins' (a machine stall or a burst
of the machine's own work lands on one of them, microseconds apart, not on all)."""
_CHANNELS = itertools.count()


def _scene_scan() -> Scan:
    """A 1081-beam 270-degree scan with a wall 1.2 m ahead and a post to the left."""
    grid = ScanGrid.from_fov(270.0, 1081)
    c = np.cos(grid.azimuth_rad)
    r = np.where(c > 1e-9, 1.2 / np.where(c > 1e-9, c, 1.0), np.inf)
    r[int(np.argmin(np.abs(grid.azimuth_rad - 1.2)))] = 0.9
    return Scan(grid, r[None, :], 0.05, 30.0)


def _scan_publisher(mailbox: BoundaryMailbox, ebsm: EbsmParams, stop: threading.Event) -> None:
    """Rebuild and publish the boundary at the scan rate, as the link's receiver does."""
    scan = _scene_scan()
    while not stop.wait(1.0 / SCAN_RATE_HZ):
        mailbox.publish(build_boundary(scan, ebsm), time.monotonic())


def _timing(stats: TickStats) -> dict:
    """The timing of one paced run: rate, period error, overruns, the loop thread's CPU (a
    share of one core) and its wait, with the 1-minute load average at its end."""
    report = stats.report()
    err = report.period_error_us
    return {
        "rate_hz": report.rate_hz,
        "period_error_us": err,
        "overruns": report.overruns,
        "missed_ticks": report.missed_ticks,
        "cpu_share": report.cpu_share,
        "wait": report.wait,
        "load_1min": os.getloadavg()[0],
        "meets_target": bool(err["p99"] <= TARGETS["p99_us"] and err["p999"] <= TARGETS["p999_us"]
                             and report.overruns == 0),
    }


def _figures(stats: TickStats, device: Device) -> dict:
    """Timing and device counters of one paced run."""
    report = stats.report()
    return _timing(stats) | {
        "idle_forced": report.idle_forced,
        "tick_us": report.tick_us,
        "device": {"frames_ok": device.health.frames_ok, "frames_bad": device.health.frames_bad,
                   "watchdog_trips": device.health.watchdog_trips},
    }


POLICIES = {"no_rights_sleep": (0, "sleep", False), "no_rights_hybrid": (0, "hybrid", False),
            "rtkit": (RT_PRIORITY, "hybrid", True), "fifo": (RT_PRIORITY, "hybrid", False)}
"""The ``loop`` bench's policies (SPEC §12): ``[haptic] rt_priority``, ``wait``, and whether
the loop thread may not set SCHED_FIFO itself (rtkit's run: the thread's CAP_SYS_NICE
dropped, so that it asks RealtimeKit as an unprivileged loop does)."""


def _rights(no_fifo: bool) -> contextlib.AbstractContextManager:
    return without_sys_nice() if no_fifo else contextlib.nullcontext()


def bare_loop(policy: str, duration: float) -> dict:
    """The machine's own floor for ``policy``: the timing loop alone (an empty tick) under the
    same scheduling and wait as the master's run of it."""
    rt, wait, no_fifo = POLICIES[policy]
    with _rights(no_fifo), realtime(rt, -1, rtkit=True) as grant, gc_out_of_ticks():
        waiter = loop_waiter(wait, -1.0, grant.scheduling.realtime, 1e-3)
        stats = run_fixed_rate(lambda _t, _dt: None, 1000.0, lambda: False,
                               duration_s=duration, waiter=waiter)
    return _timing(stats) | {"scheduling": grant.scheduling.as_dict()}


def _unavailable(policy: str) -> str | None:
    """Why ``policy`` cannot be run here (None: it can)."""
    if policy == "fifo" and not realtime_permitted(RT_PRIORITY):
        return "SCHED_FIFO is not permitted here (not root, no CAP_SYS_NICE)"
    if policy == "rtkit":
        try:
            rtkit.rtkit_limits()
        except rtkit.RtkitError as exc:
            return str(exc)
    return None


def _policy_rows(path: str, duration: float, policies: tuple[str, ...]) -> dict:
    """Each of ``policies``' master run (link and console) beside its bare timing loop."""
    rows: dict = {}
    for policy in policies:
        rt, wait, no_fifo = POLICIES[policy]
        why = _unavailable(policy)
        if why is not None:
            rows[policy] = {"skipped": why}
            continue
        rows[policy] = {"loop": _with_link(path, duration, console=True, rt_priority=rt,
                                           wait=wait, no_fifo=no_fifo),
                        "bare": bare_loop(policy, duration)}
    return rows


def _device_only(path: str, duration: float) -> dict:
    """The loop against the emulator, the boundary rebuilt at 40 Hz by a thread, no link."""
    ebsm = EbsmParams()
    params = DeviceParams(transport="serial", url=path, master_watchdog_ms=20.0)
    device = device_from_params(params)
    mailbox = BoundaryMailbox()
    mailbox.publish(build_boundary(_scene_scan(), ebsm), time.monotonic())
    stop = threading.Event()
    publisher = threading.Thread(target=_scan_publisher, args=(mailbox, ebsm, stop),
                                 daemon=True)
    device.open()
    publisher.start()
    try:
        loop = HapticLoop(HapticParams(), ebsm, device, mailbox, dims=2)
        stats = loop.run(duration)
    finally:
        stop.set()
        publisher.join(timeout=2.0)
        device.close()
    return _figures(stats, device)


@contextlib.contextmanager
def _console_process(seconds: float) -> Iterator[tuple[int, int, subprocess.Popen]]:
    """The operator console (Textual, rendering headless) in its own process on a fresh pair
    of pipes; yields the master's ends (commands in, telemetry out) and the process."""
    cmd_r, cmd_w = os.pipe()
    tel_r, tel_w = os.pipe()
    proc = subprocess.Popen(
        [sys.executable, "-m", "haptic.console.app", str(tel_r), str(cmd_w), "--seconds",
         str(seconds), "--headless"],
        pass_fds=(tel_r, cmd_w), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    os.close(tel_r)
    os.close(cmd_w)
    try:
        ready, _, _ = select.select([cmd_r], [], [], 30.0)
        if not ready:
            raise RuntimeError("the console did not start")
        yield cmd_r, tel_w, proc
    finally:
        interrupt_and_reap(proc, 5.0)
        for fd in (cmd_r, tel_w):
            with contextlib.suppress(OSError):
                os.close(fd)


@contextlib.contextmanager
def _live_client(port: int, seconds: float) -> Iterator[subprocess.Popen]:
    """A client of the live view (``bench.foxglove_client``) in its own process, subscribed
    to every channel of ``ws://127.0.0.1:PORT`` by the time this yields; interrupted (it then
    prints what it received, JSON, on stdout) and reaped by the end."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "bench.foxglove_client", f"ws://127.0.0.1:{port}", "--seconds",
         str(seconds)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], 60.0)
        if not ready or proc.stdout.readline().strip() != "subscribed":
            raise RuntimeError("the live view's client did not subscribe")
        yield proc
    finally:
        interrupt_and_reap(proc, 10.0)
        if proc.stdout is not None:
            proc.stdout.close()


def _with_link(path: str, duration: float, console: bool, rt_priority: int = 0,
               live: bool = False, wait: str = "hybrid", no_fifo: bool = False) -> dict:
    """The real master (``haptic.session.MasterSession``: loop, zenoh link served in the
    loop's slack) against the emulator and ``haptic vehicle-sim`` flying the paper's static
    scenario; with ``console`` the operator console in its own process served from the slack
    too; the loop thread at SCHED_FIFO ``rt_priority`` when given (``[haptic] rt_priority``);
    with ``live`` the live view in Foxglove served too (its own process, fed from the slack)
    and a client of it (its own process) subscribed to every channel throughout; ``wait`` is
    ``[haptic] wait``, and with ``no_fifo`` the loop thread may not set SCHED_FIFO itself (it
    goes on to ask rtkit)."""
    files = [str(scenario_path("paper_static.toml"))]
    cfg = load_all(files)
    cfg = dataclasses.replace(
        cfg, device=DeviceParams(transport="serial", url=path, master_watchdog_ms=20.0),
        haptic=dataclasses.replace(cfg.haptic, rt_priority=rt_priority, wait=wait),
        link=dataclasses.replace(cfg.link, vehicle=DEFAULT_VEHICLE))  # the vehicle-sim's
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with contextlib.ExitStack() as stack:
        if console:  # started first and drawing, as when the console starts the master
            cmd_r, tel_w, _proc = stack.enter_context(_console_process(duration + 60.0))
        stack.enter_context(vehicle_process(files, endpoint, duration + 30.0))
        port = free_tcp_port()
        session = stack.enter_context(MasterSession.open(
            cfg, endpoint, live=f"127.0.0.1:{port}" if live else ""))
        loop, link = session.loop, session.link
        client = None
        if live:
            session.live.start()
            client = stack.enter_context(_live_client(port, duration + 60.0))
        server = session.serve_console(cmd_r, tel_w) if console else None
        with _rights(no_fifo):
            stats = loop.run(duration, idle=session.serve_slack)
        out = _figures(stats, loop.device)
        out["scheduling"] = None if loop.scheduling is None else loop.scheduling.as_dict()
        if client is not None:
            served = session.live.stop_and_report() or {}
            interrupt_and_reap(client, 10.0)
            assert client.stdout is not None
            received = json.loads(client.stdout.read() or "{}")
            out["live"] = {k: served.get(k) for k in ("handed", "dropped", "clients", "error")}
            out["live"]["received"] = received.get("messages", {})
            out["live"]["received_bytes"] = sum(received.get("bytes", {}).values())
        out["link"] = {k: link.stats()[k] for k in ("scans", "setpoints", "latency_us",
                                                    "dropped")}
        if server is not None:
            out["console"] = {"telemetry_sent": server.sent, "dropped": server.writer.dropped}
    return out


def loop_benchmark(quick: bool) -> dict:
    """``loop``: the master loop paced at 1 kHz for ``duration_s`` against ``haptic device
    emulate`` (serial protocol on a pseudo-terminal, its own process) with the zenoh link, a
    simulated vehicle process and the console, at each policy of ``POLICIES`` beside the bare
    timing loop of that policy; the headline is the best policy run here (SCHED_FIFO, else
    rtkit, else none with the hybrid wait). With SCHED_FIFO (else normal scheduling, hybrid)
    also with a live-view client, without the console, and with the device alone; rtkit's
    runs come last."""
    duration = DURATION_S[size(quick)]
    rt = RT_PRIORITY if realtime_permitted(RT_PRIORITY) else 0
    with realtime(rt, -1):
        stalls = machine_stalls_per_s(min(2.0, duration))
    link = os.path.join(tempfile.mkdtemp(prefix="ebsm-bench-"), "joystick")
    with joystick_process([], link) as (path, _):
        policies = _policy_rows(path, duration, ("no_rights_sleep", "no_rights_hybrid", "fifo"))
        best = "fifo" if "loop" in policies["fifo"] else "no_rights_hybrid"
        rt_best, wait_best, _ = POLICIES[best]
        with_live_client = _with_link(path, duration, console=True, rt_priority=rt_best,
                                      live=True, wait=wait_best)
        without_console = _with_link(path, duration, console=False, rt_priority=rt_best,
                                     wait=wait_best)
        alone = _device_only(path, duration)
        # last: rtkit's RLIMIT_RTTIME stays lowered for the process (raising it back takes
        # CAP_SYS_RESOURCE), and the runs above must not run under it
        policies |= _policy_rows(path, duration, ("rtkit",))
        if best != "fifo" and "loop" in policies["rtkit"]:
            best = "rtkit"
    policies = {name: policies[name] for name in POLICIES}
    return policies[best]["loop"] | {
        "duration_s": duration,
        "policy": best,
        "rt_priority": rt_best,
        "machine_stalls_per_s": stalls,
        "machine_overruns_expected": stalls["over_1000us"] * duration,
        "policies": policies,
        "with_live_client": with_live_client,
        "without_console": without_console,
        "device_only": alone,
        "setup": "admittance; joystick emulator process on a pty (serial); vehicle-sim process "
                 "over zenoh on loopback (the paper's static scene); the operator console "
                 "(Textual, headless) in its own process, served from the loop's slack at "
                 "10 Hz. policies: that run at each scheduling policy, beside the bare timing "
                 "loop (an empty tick) of the same policy and wait: no_rights_* with "
                 "[haptic] rt_priority = 0 (normal scheduling, as a user without rights "
                 "gets) and wait sleep / hybrid; rtkit with the loop thread's CAP_SYS_NICE "
                 "dropped (SCHED_FIFO refused, so it asks RealtimeKit: SCHED_RR at rtkit's "
                 f"highest); fifo: SCHED_FIFO {RT_PRIORITY} directly. The headline is the "
                 "best policy run here (policy); with_live_client: fifo (else no_rights_hybrid) "
                 "again with the live view "
                 "in Foxglove served (its own process, fed from the slack at 20 Hz) and a "
                 "WebSocket client process subscribed to every channel; without_console: no "
                 "console; device_only: no link either (default scheduling); "
                 "machine_stalls_per_s: a tight clock-reading loop, how often this machine "
                 "takes the CPU away. load_1min: the load average at the end of each run; "
                 "cpu_share: the loop thread's CPU time per second",
        "targets": TARGETS,
    }


def _lockstep_costs(mode: str, ticks: int, boundary: Boundary | None = None,
                    calibrations: list[float] | None = None) -> np.ndarray:
    """Cost (ns) of ``HapticLoop.tick`` against ``boundary`` (the scene's by default) with the
    hand pushing into it, lockstep joystick, under the loop's own collector policy (frozen,
    automatic collection off, a young-generation pass every ``GC_EVERY_TICKS`` ticks outside
    the timed tick, as ``run_fixed_rate`` does it in the slack). With ``calibrations``, the
    calibration is measured after every ``CALIBRATION_BLOCK`` ticks, outside the timing, and
    appended there once per tick (this machine's speed changes from second to second)."""
    return _interleaved_costs(mode, ticks, (HapticParams().passivity,), boundary,
                              calibrations)[0]


def _interleaved_costs(mode: str, ticks: int, passivities: tuple[str, ...],
                       boundary: Boundary | None = None,
                       calibrations: list[float] | None = None,
                       linkages: tuple[Linkage | None, ...] | None = None) -> np.ndarray:
    """:func:`_lockstep_costs` of one rig per ``passivities`` entry, stepped in turn tick by
    tick (side by side: the machine's speed, which swings from second to second here, is the
    same for all of them); costs (ns), one row per rig. A rig with a ``linkages`` entry runs
    through a :class:`bench.delta_rig.KinematicWire`: the tick with the forward kinematics,
    the Jacobian and ``J^T`` as a joint device runs them, its encoders fed the inverse
    kinematics of the double's reading before the tick (not timed)."""
    ebsm = EbsmParams()
    kind = "admittance" if mode == "admittance" else "impedance"
    boundary = build_boundary(_scene_scan(), ebsm) if boundary is None else boundary
    now = [0.0]
    rigs = []
    for passivity, linkage in zip(passivities, linkages or (None,) * len(passivities),
                                  strict=True):
        hand = (ForceScript([[0.0, 0.0, 0.0, 0.0], [0.3, 6.0, 1.0, 0.0]])
                if kind == "admittance"
                else TargetHand([[0.0, 0.0, 0.0, 0.0], [0.3, 0.06, 0.01, 0.0]], 600.0, 8.0))
        channel = f"bench-loop-{os.getpid()}-{next(_CHANNELS)}"
        params = DeviceParams(kind=kind)
        if linkage is None:
            joystick, device = lockstep_rig(channel, params, lambda: now[0], hand=hand)
            wire = None
        else:
            joystick, device = kinematic_rig(channel, params, linkage, lambda: now[0],
                                                    hand)
            wire = device
        mailbox = BoundaryMailbox()
        loop = HapticLoop(HapticParams(mode=mode, engage_ramp_s=0.1, passivity=passivity),
                          ebsm, device, mailbox, dims=2, clock=lambda: now[0])
        rigs.append((joystick, device, mailbox, loop, wire))
    costs = np.zeros((len(rigs), ticks))
    try:
        with gc_out_of_ticks():
            for k in range(600 + ticks):
                now[0] += 1e-3
                for r, (joystick, _, mailbox, loop, wire) in enumerate(rigs):
                    mailbox.publish(boundary, now[0])
                    joystick.tick(1e-3)
                    if wire is not None:
                        p = joystick.firmware.sensed_position_m
                        wire.feed((float(p[0]), float(p[1]), float(p[2])))
                    t0 = time.perf_counter_ns()
                    loop.tick(now[0])
                    if k >= 600:
                        costs[r, k - 600] = time.perf_counter_ns() - t0
                if k % GC_EVERY_TICKS == 0:
                    gc.collect(0)
                done = k - 599
                if calibrations is not None and done > 0 and (
                        done % CALIBRATION_BLOCK == 0 or done == ticks):
                    block = done - len(calibrations)
                    calibrations.extend([calibration_us(7, 20)] * block)
    finally:
        for joystick, device, _, _, _ in rigs:
            device.close()
            joystick.close()
    return costs


def _row(mode: str, ticks: int, linkage: Linkage | None = None) -> dict:
    """One row of ``tick_us``: :data:`TWINS` identical rigs stepped in turn (the loop's own
    passivity setting, ``linkage`` under each rig when given), each tick set against
    its block's calibration. ``p50``/``p99`` and ``at_reference_us`` are every tick as timed
    (what a loop on this machine spends, its stalls included); ``own`` is each tick's own cost,
    the least of its twins (the work the tick does: a slow input is slow in every twin, a
    machine stall hits one), with its ``at_reference_us``; ``twins_agree_p50`` is the median
    ratio of a tick's slowest twin to its fastest."""
    cals: list[float] = []
    costs = _interleaved_costs(mode, ticks, (HapticParams().passivity,) * TWINS,
                               calibrations=cals, linkages=(linkage,) * TWINS)
    cal = np.asarray(cals)
    own = costs.min(axis=0)
    out = percentiles_us(costs.ravel(), (50, 99))
    out["at_reference_us"] = percentiles_us(at_reference_us(costs, cal).ravel(), (50, 99))
    out["own"] = percentiles_us(own, (50, 99))
    out["own"]["at_reference_us"] = percentiles_us(at_reference_us(own, cal), (50, 99))
    out["twins_agree_p50"] = float(np.median(costs.max(axis=0) / np.maximum(own, 1)))
    out["calibration_us"] = float(np.median(cal))
    out["calibrations"] = cals
    return out


def _passivity_cost(repeats: int) -> dict:
    """The port observer and controller's share of an impedance tick: the one call the tick
    makes for them (:meth:`~haptic.passivity.PortObserver.step`, the call included), timed
    alone in contact on a wall it must damp (Touch preset, 4000 N/m, ``"control"``), less the
    cost of picking its arguments, timed beside it: p50 and p99 (us), here and at the
    reference machine."""
    spec = DeviceParams(preset="touch").spec
    obs = PortObserver("control", spec, 1000.0)
    handles = [(0.003 + 2e-5 * math.sin(0.3 * k), 1e-5 * math.cos(0.2 * k), 0.0)
               for k in range(65)]
    moves = [(b[0] - a[0], b[1] - a[1], b[2] - a[2]) for a, b in itertools.pairwise(handles)]
    ideals = [(-4000.0 * (h[0] - 0.0024), 0.0, 0.0) for h in handles[1:]]
    state = itertools.count()
    step = obs.step

    def one() -> None:
        k = next(state) & 63
        step(moves[k], ideals[k], True, (-2.0, 0.0, 0.0), True, 3.3, 4000.0)

    def frame() -> None:
        k = next(state) & 63
        moves[k], ideals[k]  # the arguments' cost, without the call

    costs, cal = time_calls_calibrated(one, repeats, warmup=200)
    overhead, _ = time_calls_calibrated(frame, repeats, warmup=200)
    net = np.maximum(costs - np.median(overhead), 0)
    out = percentiles_us(net, (50, 99))
    out["at_reference_us"] = percentiles_us(at_reference_us(net, cal), (50, 99))
    out["overhead_us"] = percentiles_us(overhead, (50,))["p50"]
    out["calibration_us"] = cal
    out["target_us"] = TARGETS["passivity_us"]
    out["meets_target"] = out["at_reference_us"]["p50"] <= TARGETS["passivity_us"]
    out["acted"] = obs.counts.acted_ticks
    out["method"] = ("p50 is the target (the p99 of a one-microsecond call is the timer's and "
                     "the machine's); the cost of picking the arguments subtracted")
    return out


def _kinematics_cost(repeats: int) -> dict:
    """The delta's own share of a joint device's tick: the forward kinematics with the
    Jacobian (:meth:`~kinematics.delta.DeltaLinkage.forward_jacobian`) and ``J^T f``, timed
    alone over joint angles spread through the workspace: p50 and p99 (us), here and at the
    reference machine."""
    linkage = delta_preset(DELTA_LINKAGE)
    c = linkage.centre_rad
    angles = [(c[0] + 0.3 * math.sin(0.1 * k), c[1] + 0.3 * math.cos(0.13 * k),
               c[2] - 0.2 * math.sin(0.07 * k)) for k in range(64)]
    force = (1.5, -0.5, 2.0)
    state = itertools.count()
    fj = linkage.forward_jacobian

    def one() -> None:
        _, J = fj(angles[next(state) & 63])
        transpose_times(J, force)

    costs, cal = time_calls_calibrated(one, repeats, warmup=200)
    out = percentiles_us(costs, (50, 99))
    out["at_reference_us"] = percentiles_us(at_reference_us(costs, cal), (50, 99))
    out["calibration_us"] = cal
    out["linkage"] = DELTA_LINKAGE
    return out


def _delta_ticks(ticks: int) -> dict:
    """``tick_us``'s ``delta`` row: the impedance tick through a joint device's kinematics
    (:class:`bench.delta_rig.KinematicWire`), measured as the impedance row is (:func:`_row`),
    and the kinematics' share: the p50 of the same rig side by side with the plain one, tick by
    tick."""
    linkage = delta_preset(DELTA_LINKAGE)
    out = _row("impedance", ticks, linkage)
    delta, plain = _interleaved_costs("impedance", ticks, ("control", "control"),
                                      linkages=(linkage, None))
    side = {"delta": percentiles_us(delta, (50, 99)), "plain": percentiles_us(plain, (50, 99))}
    side["p50_difference_us"] = side["delta"]["p50"] - side["plain"]["p50"]
    out["side_by_side"] = side
    out["linkage"] = DELTA_LINKAGE
    out["setup"] = ("impedance, passivity control, the joystick double's wire as today plus "
                    "forward kinematics, Jacobian and J^T in the tick (bench.delta_rig."
                    "KinematicWire); side_by_side: the same rig and one without them, stepped "
                    "in turn tick by tick")
    return out


def _adversarial_ticks(ticks: int) -> dict:
    """Tick cost (us) against the boundary of each crafted scan that builds (impedance, the
    hand pushing into it): p99 and max per scan, and the worst max."""
    out: dict = {}
    for name, data in crafted_scans().items():
        msg = vm.decode(data, vm.Kind.SCAN)
        if isinstance(msg, vm.Rejected):
            out[name] = {"outcome": "rejected at decode"}
            continue
        try:
            boundary = build_boundary(msg.scan, EbsmParams())
        except OverBudgetError:
            out[name] = {"outcome": "refused (over budget)"}
            continue
        costs = _lockstep_costs("impedance", ticks, boundary)
        out[name] = percentiles_us(costs, (50, 99)) | {
            "max": float(costs.max()) / 1e3, "outcome": "built",
            "rows": int(boundary.admissible.A.shape[0])}
    built = [r for r in out.values() if "max" in r]
    return {"scans": out, "max_us": max((r["max"] for r in built), default=0.0),
            "worst_p99_us": max((r["p99"] for r in built), default=0.0)}


def tick_us_benchmark(quick: bool) -> dict:
    """``tick_us``: one full tick (read device, render, write command), p50/p99, both modes,
    beside this machine's calibration (the target holds at the reference machine's speed),
    and the worst tick against the boundaries of the crafted scans."""
    ticks = TICKS[size(quick)]
    out: dict = {"target_p99_us": TARGETS["tick_p99_us"],
                 "setup": "in contact with a 1081-beam boundary, lockstep joystick on the "
                          "in-process memory wire, the loop's collector policy"}
    ok = True
    cals_all: list[float] = []
    out["at_reference_us"] = {}
    rt = RT_PRIORITY if realtime_permitted(RT_PRIORITY) else 0
    out["rt_priority"] = rt
    with realtime(rt, -1):
        out["machine_stalls_per_s"] = machine_stalls_per_s(1.0 if size(quick) != TINY else 0.05)
        rows = {mode: _row(mode, ticks) for mode in ("admittance", "impedance")}
        out["passivity"] = _passivity_cost(ticks)
        pair = _interleaved_costs("impedance", ticks, ("control", "off"))
        out["delta"] = _delta_ticks(ticks)
        out["kinematics"] = _kinematics_cost(ticks)
        out["adversarial"] = _adversarial_ticks(max(100, ticks // 10))
    rows["delta"] = out["delta"]
    out["own_at_reference_us"] = {}
    for mode, row in rows.items():
        out[mode] = row
        out["at_reference_us"][mode] = row["at_reference_us"]
        out["own_at_reference_us"][mode] = row["own"]["at_reference_us"]
        ok = ok and row["own"]["at_reference_us"]["p99"] <= TARGETS["tick_p99_us"]
        cals_all += row.pop("calibrations")
    ok = ok and out["passivity"]["meets_target"]
    side = {name: percentiles_us(row, (50, 99)) for name, row in zip(("control", "off"), pair,
                                                                      strict=True)}
    side["p50_difference_us"] = side["control"]["p50"] - side["off"]["p50"]
    out["passivity"]["tick_side_by_side"] = side
    cal = float(np.median(cals_all))
    out["calibration_us"] = cal
    out["calibration_spread_us"] = {"min": min(cals_all), "max": max(cals_all)}
    out["meets_target"] = ok
    out["wall_meets_target"] = all(
        v["p99"] <= TARGETS["tick_p99_us"] for v in out["at_reference_us"].values())
    out["method"] = (f"each tick's cost times {REFERENCE_CALIBRATION_US:g} us over the "
                     f"calibration measured after its block of {CALIBRATION_BLOCK} ticks; each "
                     f"row {TWINS} identical rigs stepped in turn: p50/p99 and at_reference_us "
                     "every tick as timed, own (own_at_reference_us) the least of a tick's "
                     "twins, the work the tick itself does; the target is judged on own, "
                     "wall_meets_target says whether every tick as timed meets it too; the "
                     f"thread at SCHED_FIFO {rt} (0: not permitted here); machine_stalls_per_s: "
                     "how often the machine itself stops the thread")
    adv = out["adversarial"]
    adv["worst_p99_at_reference_us"] = at_reference_us(adv["worst_p99_us"], cal)
    adv["max_at_reference_us"] = at_reference_us(adv["max_us"], cal)
    return out


def loop_line(r: dict) -> str:
    """One line for the report: the headline run, then each policy's p99 / p999 / overruns /
    CPU beside its bare loop's, then the other runs."""

    def brief(x: dict) -> str:
        e = x["period_error_us"]
        return (f"p99 {e['p99']:.0f} p999 {e['p999']:.0f} us {x['overruns']} overruns "
                f"cpu {x.get('cpu_share', 0.0):.0%}")

    e = r["period_error_us"]
    rows = [f"{name}: {brief(row['loop'])} (bare {brief(row['bare'])}, load "
            f"{row['loop']['load_1min']:.2f})" if "loop" in row else f"{name}: skipped"
            for name, row in r["policies"].items()]
    others = [f"{name.replace('_', ' ')}: {brief(r[name])}"
              for name in ("with_live_client", "without_console", "device_only") if r.get(name)]
    return (f"{r['rate_hz']:.1f} Hz for {r['duration_s']:g} s with link and console, "
            f"{r['policy']}: period error p50 {e['p50']:.0f} p99 {e['p99']:.0f} "
            f"p999 {e['p999']:.0f} max {e['max']:.0f} us, overruns {r['overruns']} (target p99 "
            f"<= 50, p999 <= 250, 0; the machine alone stalls over 1 ms "
            f"{r['machine_stalls_per_s']['over_1000us']:.1f} times a second); "
            + "; ".join(rows + others))


def tick_line(r: dict) -> str:
    """One line for the report."""
    a, i = r["admittance"], r["impedance"]
    ref, own = r["at_reference_us"], r["own_at_reference_us"]
    adv = r["adversarial"]
    po = r["passivity"]
    d, kin = r["delta"], r["kinematics"]
    return (f"admittance p50 {a['p50']:.0f} p99 {a['p99']:.0f} us, impedance p50 "
            f"{i['p50']:.0f} p99 {i['p99']:.0f} us, through a delta p50 {d['p50']:.0f} p99 "
            f"{d['p99']:.0f} us (its kinematics alone p50 {kin['p50']:.2f} us, "
            f"{kin['at_reference_us']['p50']:.2f} us at reference; side by side "
            f"{d['side_by_side']['p50_difference_us']:+.1f} us p50) (the passivity "
            f"controller's own share p50 "
            f"{po['p50']:.2f} us, {po['at_reference_us']['p50']:.2f} us at reference, target <= "
            f"{po['target_us']:g}; side by side, the tick's p50 "
            f"{po['tick_side_by_side']['control']['p50']:.1f} us with it, "
            f"{po['tick_side_by_side']['off']['p50']:.1f} us without); at the "
            f"reference machine p99, each tick's own cost (the least of {TWINS} twins) "
            f"{own['admittance']['p99']:.0f} / {own['impedance']['p99']:.0f} / "
            f"{own['delta']['p99']:.0f} us (target <= 100), every tick as timed "
            f"{ref['admittance']['p99']:.0f} / {ref['impedance']['p99']:.0f} / "
            f"{ref['delta']['p99']:.0f} us; "
            f"crafted scans: worst p99 {adv['worst_p99_us']:.0f} us, max {adv['max_us']:.0f} us; "
            f"the machine stalls over 1 ms {r['machine_stalls_per_s']['over_1000us']:.1f} "
            "times a second")
