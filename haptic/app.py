"""The master's entry points: ``haptic console`` (:func:`run_master`) and ``haptic sim``
(:func:`run_sim`, the whole system on one machine).

Everything a run holds and does belongs to :class:`haptic.session.MasterSession`; the child
processes are started by :mod:`haptic.processes` and :mod:`haptic.vehicle`. What is here only
wires them for the command line: signals, the slow thread, the summary.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import tempfile
import threading
import time
from collections.abc import Callable

from firmware_iface.lines import LineWriter
from firmware_iface.params import DeviceParams
from firmware_iface.zenoh_session import LinkParams
from haptic.config import Config
from haptic.devices import SIM_MASTER_WATCHDOG_MS
from haptic.emulated_link import emulated_link
from haptic.link.router import loopback_bytes, router_process
from haptic.processes import console_fds, free_tcp_port, joystick_process
from haptic.reload import ConfigWatcher
from haptic.session import MasterSession, Selection
from haptic.vehicle import (
    fleet_names,
    free_udp_port,
    signals_stop,
    simulated_fleet,
    simulated_vehicle,
)
from sim_device.netem import LinkSpec

VEHICLE_GRACE_S = 30.0
"""The simulated vehicle outlives the master's planned duration by this much at most."""


def run_master(cfg: Config, duration_s: float | None, live: bool,
               connect: str | None = None, files: list[str] | None = None,
               record: str | None = None, serve_console: bool = False,
               steer: LineWriter | None = None,
               finish: Callable[[dict], dict] | None = None,
               script: list[Selection] | None = None, live_view: str = "") -> dict:
    """``haptic console --headless``: the master loop against the configured device and
    vehicle for ``duration_s`` (or until a signal); the summary of SPEC §6 and what it saw of
    the vehicle. Edits of the tunables in ``files`` apply while running (validated, ramped);
    ``record`` names an MCAP file for the session. With ``serve_console`` the operator
    console is served on stdin/stdout (its quitting ends the run), ``steer`` carries its hand
    keys to a simulated joystick; ``finish`` completes the summary before it is sent;
    ``script`` selects vehicles at given times (``--select``); ``live_view`` is where the live
    view in Foxglove listens (HOST:PORT; "" none)."""
    stop = threading.Event()
    with contextlib.ExitStack() as stack:
        stack.enter_context(signals_stop(stop))
        session = stack.enter_context(MasterSession.open(cfg, connect, record, steer, script,
                                                         live_view))
        if record is not None:
            session.recording.start()
        session.live.start()
        console = session.serve_console(*console_fds()) if serve_console else None
        reload = ConfigWatcher(files or [], cfg, session.set_tunable)
        watcher = threading.Thread(target=session.watch, args=(live, stop, reload), daemon=True)
        watcher.start()
        threading.Thread(target=lambda: (stop.wait(), session.loop.stop()), daemon=True).start()
        summary = None
        try:
            session.loop.run(duration_s, idle=session.serve_slack)
            summary = session.summary()
            error = (summary.get("recording") or {}).get("error")
            if error:
                print(f"haptic: {error}", file=sys.stderr)
            for line in session.live.news():
                print(f"haptic: {line}", file=sys.stderr)
            if finish is not None:
                summary = finish(summary)
        finally:
            stop.set()
            watcher.join(timeout=1.0)
            if live:
                print(file=sys.stderr)
            if console is not None:
                console.close(summary)
        return summary


def simulated_link(cfg: Config, port: str, netft_port: int | None = None) -> DeviceParams:
    """``[device]`` reaching the simulated joystick of ``haptic sim`` at ``port``: our serial
    protocol, python-can's slcan at the configured bitrate for ODrive axes, the CAN-FD bus
    between processes (``udp_loopback`` at GROUP:PORT) for moteus controllers, the Net F/T box
    on 127.0.0.1 at ``netft_port``; the master watchdog, and the silence of a moteus controller
    or the sensor, at least ``SIM_MASTER_WATCHDOG_MS`` (the processes share a machine)."""
    watchdog = max(cfg.device.master_watchdog_ms, SIM_MASTER_WATCHDOG_MS)
    device = dataclasses.replace(  # silence judged as the watchdog is, across processes
        cfg.device_params, moteus_stale_ms=max(cfg.device.moteus_stale_ms, watchdog),
        netft_silence_ms=max(cfg.device.netft_silence_ms, watchdog))
    if netft_port is not None:
        device = dataclasses.replace(device, netft_address="127.0.0.1", netft_port=netft_port)
    if device.protocol == "moteus":
        group, _, udp_port = port.rpartition(":")
        return dataclasses.replace(device, transport="can", interface="udp_loopback",
                                   channel=group, can_options={"port": int(udp_port)},
                                   master_watchdog_ms=watchdog)
    if device.joint_protocol:
        return dataclasses.replace(device, transport="can", interface="slcan",
                                   channel=port, can_options={"sleep_after_open": 0},
                                   master_watchdog_ms=watchdog)
    return dataclasses.replace(device, transport="serial", url=port, baud=1_000_000,
                               master_watchdog_ms=watchdog)


def _joystick_where(cfg: Config) -> tuple[str, str, int | None]:
    """The transport ``haptic sim`` serves its simulated joystick on, where (a pty's symlink,
    or a free GROUP:PORT for the CAN-FD bus) and the Net F/T box's port (None without one)."""
    from sim_device.emulator import DEFAULT_TRANSPORTS, UDP_GROUP

    transport = DEFAULT_TRANSPORTS[cfg.device.protocol]
    where = (f"{UDP_GROUP}:{free_udp_port()}" if transport == "udp"
             else os.path.join(tempfile.mkdtemp(prefix="haptic-sim-"), "joystick"))
    return transport, where, free_udp_port() if cfg.device.force_sensor else None


def run_sim(cfg: Config, files: list[str], duration_s: float | None, live: bool,
            record: str | None = None, serve_console: bool = False, vehicle: str = "sim",
            sitl: str | None = None, fleet: int | None = None,
            script: list[Selection] | None = None, live_view: str = "",
            link: LinkSpec | None = None) -> dict:
    """``haptic sim``: the vehicle side (``vehicle``: the simulated vehicle, or a PX4 or
    ArduPilot double behind the onboard node, a ROS 2 robot double, or real firmware in SITL
    from the folder ``sitl``) and the simulated
    joystick each in their own processes (so no Python thread competes with the loop), the
    master here; zenoh on a free loopback port, the joystick on a pseudo-terminal with the
    scenario's scripted hand. With ``serve_console`` the console is served on stdin/stdout
    and steers the hand, and the run lasts until it quits (or ``duration_s``). With ``fleet``
    the vehicle side is a router and that many simulated vehicles, its clients, as is the
    master (flying ``[link] vehicle``, else uav1); ``script`` selects vehicles at given
    times (``--select``); ``live_view`` is where the live view listens ("" none). With
    ``link`` the network emulator stands between the master and the vehicle (or the fleet's
    router: :mod:`haptic.emulated_link`), and the summary gets its counts (``emulator``)."""
    duration = duration_s if serve_console or duration_s is not None else cfg.scenario.duration
    transport, link_path, netft_port = _joystick_where(cfg)
    vehicle_s = None if duration is None else duration + VEHICLE_GRACE_S
    with contextlib.ExitStack() as stack:
        port, steer = stack.enter_context(joystick_process(
            files, link_path, steer=serve_console, transport=transport, netft_port=netft_port))
        ends = _link_ends(stack, cfg, files, link)
        if fleet is None:
            finish = stack.enter_context(
                simulated_vehicle(ends.files, vehicle, ends.listen, vehicle_s, sitl))
            master_link = dataclasses.replace(ends.link, vehicle=cfg.link.keys.vehicle)

            def with_vehicle(master: dict) -> dict:
                summary = finish()
                return summary | master | {"vehicle_link": summary.get("link", {})}
        else:
            stack.enter_context(router_process(ends.files, ends.listen))
            finish_fleet = stack.enter_context(simulated_fleet(ends.files, fleet, ends.router,
                                                               vehicle_s))
            first = cfg.link.vehicle or fleet_names(fleet)[0]
            master_link = dataclasses.replace(ends.link, mode="client", listen="",
                                              connect=ends.connect, vehicle=first)
            before, since = loopback_bytes(), time.monotonic()

            def with_vehicle(master: dict) -> dict:
                after, over_s = loopback_bytes(), time.monotonic() - since
                traffic = None if before is None or after is None else {
                    "loopback_bytes": after - before, "over_s": over_s,
                    "loopback_bytes_per_s_per_vehicle": (after - before) / over_s / fleet}
                return {"vehicles": finish_fleet(), "router": traffic} | master
        device = simulated_link(cfg, port, netft_port)

        def finished(master: dict) -> dict:
            out = with_vehicle(master)
            return out if ends.emulator is None else out | {"emulator": ends.emulator()}

        return run_master(dataclasses.replace(cfg, device=device, link=master_link), duration,
                          live, connect=ends.connect, record=record,
                          serve_console=serve_console, steer=steer, finish=finished,
                          script=script, live_view=live_view)


@dataclasses.dataclass(frozen=True)
class _Ends:
    """Where ``haptic sim``'s two ends meet: the vehicle side (or router) listens on
    ``listen`` with ``files`` as its config, a fleet's vehicles reach the router on
    ``router``, the master connects to ``connect`` with ``link``; ``emulator`` ends the
    network emulator and gives its summary (None: no emulator)."""

    listen: str
    router: str
    connect: str
    files: list[str]
    link: LinkParams
    emulator: Callable[[], dict] | None


def _link_ends(stack: contextlib.ExitStack, cfg: Config, files: list[str],
               spec: LinkSpec | None) -> _Ends:
    """One free loopback port for both ends, or with ``spec`` the emulator between them
    (started on ``stack``) and its ``[link]`` for both (:mod:`haptic.emulated_link`)."""
    if spec is None:
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        return _Ends(endpoint, endpoint, endpoint, files, cfg.link, None)
    ends, finish = stack.enter_context(emulated_link(spec))
    link = dataclasses.replace(cfg.link, max_links=2 if ends.udp_pairs else 1,
                               shared_memory=False)
    return _Ends(ends.listen, ends.tcp, ends.connect, [*files, ends.override], link, finish)
