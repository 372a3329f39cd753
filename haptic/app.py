"""The whole system: ``haptic console`` (master loop + link), ``haptic vehicle-sim`` (the
simulated vehicle as its own zenoh node) and ``haptic sim`` (both on one machine).

Process architecture (SPEC §3): the 1 kHz loop owns the device; the zenoh link's decoding and
boundary building run in the loop's own slack (``loop.run(idle=link.service)``), so zenoh's
callbacks only copy bytes and no other Python thread competes for the GIL; the simulated
vehicle and, in ``haptic sim``, the simulated joystick run in their own processes; the live
status line comes from a slow thread that only reads snapshots.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import random
import select
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

from firmware_iface import vehicle_messages as vm
from firmware_iface.lines import LineWriter
from haptic.config import Config
from haptic.console_link import ConsoleActions, ConsoleServer
from haptic.devices import SIM_MASTER_WATCHDOG_MS, open_device
from haptic.errors import UserError
from haptic.limits import LimitReport
from haptic.link import MasterLink
from haptic.loop import HapticLoop
from haptic.params import TUNABLES, HapticParams
from haptic.processes import interrupt_and_reap
from haptic.recorder import RecordingProcess
from haptic.reload import ConfigWatcher
from haptic.telemetry import boundary_outline, scan_points, snapshot
from haptic.vehicle import master_link, signals_stop, simulated_vehicle

STATUS_PERIOD_S = 0.5
RECORD_PERIOD_S = 0.05


def _status_line(loop: HapticLoop, link: MasterLink) -> str:
    sp = loop.setpoint
    stats = loop.stats
    rate = stats.recent_rate_hz()
    v = "-" if sp is None else " ".join(f"{x:+.2f}" for x in sp.v_star)
    state = "-" if sp is None else sp.state.value
    dev = loop.device.health
    flag = " DEGRADED" if loop.degraded else ""
    return (f"{state:12s}{flag} loop {rate:6.0f} Hz  v* [{v}] m/s  device ok {dev.frames_ok} "
            f"bad {dev.frames_bad}  link {'up' if link.link_up else 'DOWN'} control "
            f"{link.control.value}  scans {link.counters.scans}")


@dataclasses.dataclass
class VehicleView:
    """What the master has seen of the vehicle's own state messages (simulated vehicles send
    their true clearance and world position)."""

    min_clearance_m: float = math.inf
    position: tuple[float, float, float] | None = None
    states: int = 0

    def update(self, link: MasterLink) -> None:
        """Fold in the newest state."""
        latest = link.latest_state()
        if latest is None:
            return
        state, _ = latest
        if state.seq == self.states:
            return
        self.states = state.seq
        if state.flags & vm.StateFlag.HAS_CLEARANCE and math.isfinite(state.clearance_m):
            self.min_clearance_m = min(self.min_clearance_m, state.clearance_m)
        if state.flags & vm.StateFlag.HAS_POSITION:
            self.position = state.position

    def as_dict(self) -> dict:
        """JSON-ready form."""
        clearance = self.min_clearance_m if math.isfinite(self.min_clearance_m) else None
        return {"min_clearance_m": clearance,
                "position": None if self.position is None else list(self.position)}


@contextlib.contextmanager
def master(cfg: Config, connect: str | None = None) -> Iterator[tuple[HapticLoop, MasterLink]]:
    """The master's parts, opened: device (simulated or real), zenoh link, and the loop that
    joins them (not yet running: run it as ``loop.run(duration, idle=link.service)``, the
    link's work then happens in the loop's slack); everything is closed on exit, forces off."""
    link_params = master_link(cfg.link, connect)
    master_id = random.SystemRandom().getrandbits(62)
    with open_device(cfg) as (device, _joystick):
        loop_box: list[HapticLoop] = []

        def tunables() -> dict:
            g = loop_box[0].gains() if loop_box else cfg.haptic
            return {k: getattr(g, k) for k in TUNABLES}

        def on_set(name: str, value: Any) -> str | None:
            return _set_tunable(cfg, loop_box[0] if loop_box else None, name, value)

        with MasterLink(link_params, master_id, ebsm=cfg.ebsm, tunables=tunables,
                        on_set=on_set, in_loop=True) as link:
            loop = HapticLoop(cfg.haptic, cfg.ebsm, device, link.mailbox,
                              dims=cfg.scenario.dims, on_setpoint=link.offer)
            loop_box.append(loop)
            yield loop, link


def _watch(loop: HapticLoop, link: MasterLink, view: VehicleView, live: bool,
           stop: threading.Event, watcher: ConfigWatcher | None = None) -> None:
    """The slow side of the master: the vehicle view at 20 Hz, the status line, the config
    reload and the machine check's verdict (once, when the rate does not hold) at 2 Hz."""
    k = 0
    told = False
    while not stop.wait(0.05):
        view.update(link)
        k += 1
        if k % round(STATUS_PERIOD_S / 0.05):
            continue
        lines = list(watcher.poll()) if watcher is not None else []
        machine = None if told else loop.check_machine()
        if machine is not None:
            told = True
            if machine.note is not None:
                lines.append(machine.note)
        for line in lines:
            print(("\n" if live else "") + f"haptic: {line}", file=sys.stderr, flush=True)
        if live:
            print("\r" + _status_line(loop, link), end="", file=sys.stderr, flush=True)


class RecordingSlot:
    """The session's recording, started and stopped while running (``--record`` or the
    console's key); written from the loop's slack."""

    def __init__(self, loop: HapticLoop, cfg: Config, path: str | None) -> None:
        self.loop = loop
        self.cfg = cfg
        self.path = path
        self.recorder: RecordingProcess | None = None
        self.finished: RecordingProcess | None = None
        """The last recording that was stopped."""

    def start(self) -> str:
        """Open a recording (at ``path``, else a new file in ``recordings/`` named for the
        time to the millisecond), written by its own process (``haptic.recorder``)."""
        if self.recorder is not None:
            return f"recording to {self.recorder.path}"
        wall = time.time()
        path = self.path or (time.strftime("recordings/haptic-%Y%m%d-%H%M%S", time.localtime(wall))
                             + f"{wall % 1.0:.3f}"[1:] + ".mcap")
        self.recorder = RecordingProcess(path, self.loop.clock(), {"config": self.cfg.source})
        self.path = None
        return f"recording to {path}"

    def stop(self) -> str:
        """Finish the recording (its index written), if one is open; a one-line UserError
        when it failed."""
        recorder, self.recorder = self.recorder, None
        if recorder is None:
            return "not recording"
        self.finished = recorder
        recorder.close()
        return f"recorded {sum(recorder.counts.values())} messages to {recorder.path}"

    def stop_and_report(self) -> dict[str, Any]:
        """Finish the open recording and say what the last one holds: its path, the polls
        handed to its writer and dropped, the messages per channel, and any failure."""
        error = None
        try:
            self.stop()
        except UserError as exc:
            error = str(exc)
        rec = self.finished
        assert rec is not None
        return {"path": str(rec.path), "polls": rec.handed, "dropped": rec.dropped,
                "messages": dict(rec.counts), "error": error}

    def toggle(self) -> str:
        """Start when stopped, stop when recording (the console's key: a failure is the
        command's one-line refusal)."""
        try:
            return self.stop() if self.recorder is not None else self.start()
        except UserError as exc:
            raise ValueError(str(exc)) from None

    @property
    def current(self) -> str | None:
        """The path being recorded to, or None (also once writing failed: see ``failure``)."""
        recorder = self.recorder
        return None if recorder is None or recorder.error else str(recorder.path)

    @property
    def failure(self) -> str | None:
        """Why the open recording stopped writing, or None."""
        recorder = self.recorder
        return None if recorder is None else recorder.error

    def record(self, link: MasterLink, view: VehicleView, now_s: float) -> dict[str, Any]:
        """One poll into the open recording (there must be one); the parts it was made of
        (``t``, ``snapshot``, ``boundary``, ``outline``, ``scan``), which the console reuses
        (:meth:`haptic.console_link.ConsoleServer.offer`)."""
        assert self.recorder is not None
        latest = self.loop.mailbox.latest()
        boundary = None if latest is None else latest[0]
        parts: dict[str, Any] = {
            "t": now_s, "snapshot": snapshot(self.loop, link, view, now_s=now_s),
            "boundary": boundary, "outline": None, "scan": None,
        }
        if boundary is not None:
            parts["outline"] = boundary_outline(boundary, self.loop.gains().k_s)
            parts["scan"] = scan_points(boundary)
        self.recorder.record(parts["snapshot"], parts["outline"], parts["scan"])
        return parts


def slack_work(loop: HapticLoop, link: MasterLink, view: VehicleView,
                recording: RecordingSlot, console: ConsoleServer | None) -> Callable[[], None]:
    """The loop's idle work: the link's slice, a recording poll every ``RECORD_PERIOD_S``
    while recording, and the console's slice; all in the loop's own slack so no other thread
    takes the GIL. Each slice does one of the recording and the console (the link always),
    so no slack runs long; each part is guarded on its own (one that raises is counted and
    does not starve the others). While recording, the console's telemetry reuses the
    recording's snapshot, outline and scan instead of building them again."""
    due = [0.0]

    def work() -> None:
        loop.guarded(link.service)
        now = loop.clock()
        if recording.recorder is not None and now >= due[0]:
            due[0] = max(due[0] + RECORD_PERIOD_S, now - RECORD_PERIOD_S)  # 20 Hz on average
            loop.guarded(lambda: record(now))
        elif console is not None:
            loop.guarded(console.service)

    def record(now: float) -> None:
        parts = recording.record(link, view, now)
        if console is not None:
            console.offer(parts)

    return work


def console_actions(cfg: Config, loop: HapticLoop, recording: RecordingSlot,
                     steer: LineWriter | None) -> ConsoleActions:
    """What the console's commands do on this master."""

    def set_mode(mode: str) -> str:
        if mode == loop.mode:
            return f"already rendering {mode}"
        _, limits = candidate_limits(cfg, loop, mode=mode)
        if limits.errors:
            raise ValueError(limits.errors[0])
        loop.set_mode(mode)
        warn = f" (warning: {limits.warnings[0]})" if limits.warnings else ""
        return f"mode {mode}: forces re-engage over {cfg.haptic.engage_ramp_s:g} s{warn}"

    def tune(name: str, value: float | None, factor: float | None) -> str:
        if value is None and name in TUNABLES:
            value = loop.gain_target(name) * (1.0 if factor is None else factor)
        error = _set_tunable(cfg, loop, name, value)
        if error is not None:
            raise ValueError(error)
        return f"{name} -> {value:.4g} (ramping over {cfg.haptic.param_ramp_s:g} s)"

    def estop(engaged: bool) -> str:
        if engaged:
            loop.estop(True)
            return "E-STOP: zero set point, forces off"
        if not loop.estopped:
            return "not in e-stop"
        loop.estop(False)
        return "e-stop released: centre the stick to resume (forces then re-engage)"

    def steer_to(target: list[float] | None) -> str:
        assert steer is not None
        line = "off" if target is None else " ".join(f"{x:.6f}" for x in target)
        if not steer.write(line.encode(), droppable=False):
            raise ValueError("the simulated joystick is gone")
        return "hand off" if target is None else "hand target " + line

    return ConsoleActions(set_mode=set_mode, tune=tune, estop=estop, record=recording.toggle,
                          recording=lambda: recording.current,
                          recording_error=lambda: recording.failure, quit=loop.stop,
                          steer=steer_to if steer is not None else None)


def console_hello(cfg: Config, loop: HapticLoop, steer: bool) -> dict[str, Any]:
    """What the console needs to know once: the scene's dimensions, the device, the limits."""
    spec = cfg.device_params.spec
    return {"dims": loop.dims, "device_kind": spec.kind,
            "workspace_radius_m": spec.workspace_radius_m, "steer": steer,
            "config": cfg.source, "d_sf_m": cfg.ebsm.d_sf, "vehicle": cfg.link.vehicle}


def run_master(cfg: Config, duration_s: float | None, live: bool,
               connect: str | None = None, files: list[str] | None = None,
               record: str | None = None, serve_console: bool = False,
               steer: LineWriter | None = None,
               finish: Callable[[dict], dict] | None = None) -> dict:
    """``haptic console --headless``: the master loop against the configured device and
    vehicle for ``duration_s`` (or until a signal); the summary of SPEC §6 (loop, device,
    link, haptic) and what it saw of the vehicle. Edits of the tunables in ``files`` apply
    while running (validated, ramped); ``record`` names an MCAP file for the session. With
    ``serve_console`` the operator console is served on stdin/stdout (``haptic.console_link``;
    its quitting ends the run), ``steer`` carries its hand keys to a simulated joystick;
    ``finish`` completes the summary (with what the caller adds) before it is sent."""
    stop = threading.Event()
    view = VehicleView()
    with contextlib.ExitStack() as stack:
        stack.enter_context(signals_stop(stop))
        loop, link = stack.enter_context(master(cfg, connect))
        recording = RecordingSlot(loop, cfg, record)
        stack.callback(recording.stop)
        if record is not None:
            recording.start()
        console = None
        if serve_console:
            rx, tx = _console_fds()
            console = ConsoleServer(loop, rx, tx, console_actions(cfg, loop, recording, steer),
                                    console_hello(cfg, loop, steer is not None), link, view)
        reload = ConfigWatcher(files or [], cfg,
                               lambda new, name, value: _set_tunable(new, loop, name, value))
        watcher = threading.Thread(target=_watch, args=(loop, link, view, live, stop, reload),
                                   daemon=True)
        watcher.start()
        stopper = threading.Thread(target=lambda: (stop.wait(), loop.stop()), daemon=True)
        stopper.start()
        summary = None
        try:
            loop.run(duration_s, idle=slack_work(loop, link, view, recording, console))
            view.update(link)
            summary = master_summary(loop, link) | {"vehicle": view.as_dict()}
            if recording.recorder is not None or recording.finished is not None:
                summary["recording"] = recording.stop_and_report()
                if summary["recording"]["error"]:
                    print(f"haptic: {summary['recording']['error']}", file=sys.stderr)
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


def _console_fds() -> tuple[int, int]:
    """The console's pipe, taken off stdin and stdout (duplicated), with stdout then pointing
    at stderr: a stray print can no longer corrupt the protocol."""
    rx, tx = os.dup(sys.stdin.fileno()), os.dup(sys.stdout.fileno())
    sys.stdout.flush()
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    return rx, tx


def candidate_limits(cfg: Config, loop: HapticLoop | None,
                     **changes: Any) -> tuple[HapticParams | None, LimitReport]:
    """``[haptic]`` as it will stand once the ramps settle (the tunables' targets and the
    rendering mode in use, or the config's without a loop) with ``changes`` applied, and its
    check against the device's limits; no params when a value is invalid."""
    from ebsm.params import ParamError, from_table
    from haptic.limits import check_limits

    values: dict[str, Any] = {}
    if loop is not None:
        values = {k: loop.gain_target(k) for k in TUNABLES} | {"mode": loop.mode}
    try:
        candidate = from_table(HapticParams, dataclasses.asdict(cfg.haptic) | values | changes)
    except ParamError as exc:
        return None, LimitReport((f"[haptic] {exc}",), ())
    return candidate, check_limits(candidate, cfg.ebsm, cfg.device_params.spec)


def _set_tunable(cfg: Config, loop: HapticLoop | None, name: str, value: Any) -> str | None:
    """Validate and ramp one tunable; the error text, or None when accepted."""
    if name not in TUNABLES:
        return f"{name} is not a tunable (tunables: {', '.join(TUNABLES)})"
    candidate, limits = candidate_limits(cfg, loop, **{name: value})
    if candidate is None or limits.errors:
        return limits.errors[0]
    if loop is not None:
        loop.set_gain(name, float(getattr(candidate, name)))
    return None


def master_summary(loop: HapticLoop, link: MasterLink) -> dict:
    """``loop``, ``device``, ``link`` and ``haptic`` of a master run (SPEC §6)."""
    r = loop.stats.report()
    h = loop.device.health
    link_stats = link.stats()
    return {
        "loop": {"rate_hz": r.rate_hz, "period_error_us": r.period_error_us,
                 "overruns": r.overruns, "tick_us": r.tick_us, "missed_ticks": r.missed_ticks},
        "device": {"frames_ok": h.frames_ok, "frames_bad": h.frames_bad, "faults": h.faults,
                   "lost": h.lost, "watchdog_trips": h.watchdog_trips,
                   "reconnects": h.reconnects},
        "link": link_stats | {"stale_events": loop.counters.stale_events},
        "machine": None if (m := loop.check_machine()) is None else m.as_dict(),
        "haptic": {"max_force_n": loop.counters.max_force_n,
                   "max_penetration_m": loop.counters.max_penetration_m,
                   "stale_ticks": loop.counters.stale_ticks,
                   "waiting_ticks": loop.counters.waiting_ticks,
                   "device_fault_ticks": loop.counters.device_fault_ticks,
                   "exceptions": loop.counters.exceptions},
    }


def free_tcp_port() -> int:
    """A free TCP port on 127.0.0.1."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def joystick_process(files: list[str], link_path: str,
                     steer: bool = False) -> Iterator[tuple[str, LineWriter | None]]:
    """``haptic device emulate`` (serial protocol on a pseudo-terminal) as a child process with
    the scenario's scripted hand, or with ``steer`` a hand steered through the yielded writer
    (its stdin); yields the port's path and that writer, always ends and reaps the process."""
    args = [sys.executable, "-m", "haptic.cli", "device", "emulate", "--transport", "serial",
            "--link", link_path, *(["--steer"] if steer else [])]
    for f in files:
        args += ["--config", f]
    proc = subprocess.Popen(args, stdin=subprocess.PIPE if steer else subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 30.0)
        path = proc.stdout.readline().strip() if ready else ""
        if not path:
            raise UserError(f"the simulated joystick did not start: {proc.stderr.read()[-200:]}")
        yield path, None if proc.stdin is None else LineWriter(proc.stdin.fileno())
    finally:
        interrupt_and_reap(proc, 3.0)
        for stream in (proc.stdin, proc.stdout, proc.stderr):
            if stream is not None:
                with contextlib.suppress(OSError):
                    stream.close()


def run_sim(cfg: Config, files: list[str], duration_s: float | None, live: bool,
            record: str | None = None, serve_console: bool = False, vehicle: str = "sim") -> dict:
    """``haptic sim``: the vehicle side (``vehicle``: the simulated vehicle, or a PX4 or
    ArduPilot double behind the onboard node) and the simulated joystick each in their own
    processes (so no Python thread competes with the loop), the master here; zenoh on a free
    loopback port, the joystick on a pseudo-terminal with the scenario's scripted hand. With
    ``serve_console`` the console is served on stdin/stdout and steers the hand, and the run
    lasts until it quits (or ``duration_s``)."""
    duration = duration_s if serve_console or duration_s is not None else cfg.scenario.duration
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    link_path = os.path.join(tempfile.mkdtemp(prefix="haptic-sim-"), "joystick")
    with joystick_process(files, link_path, steer=serve_console) as (port, steer), \
            simulated_vehicle(files, vehicle, endpoint,
                              None if duration is None else duration + 30.0) as finish:
        device = dataclasses.replace(
            cfg.device_params, transport="serial", url=port, baud=1_000_000,
            master_watchdog_ms=max(cfg.device.master_watchdog_ms, SIM_MASTER_WATCHDOG_MS),
        )
        master_cfg = dataclasses.replace(cfg, device=device)

        def with_vehicle(master: dict) -> dict:
            summary = finish()
            return summary | master | {"vehicle_link": summary.get("link", {})}

        return run_master(master_cfg, duration, live, connect=endpoint, record=record,
                          serve_console=serve_console, steer=steer, finish=with_vehicle)
