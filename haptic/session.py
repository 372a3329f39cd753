"""The master session: one owner of the device, the loop, the link, the recording and the
console server, and the operations a pilot or a tool asks of them (SPEC §3).

The console, the config reload, the link's params queryable and the bench all go through
:class:`MasterSession`: set a tunable, switch the rendering mode, e-stop and release, tare,
record, serve the loop's slack, and the run's summary. Each operation returns the text of
its reply and raises :class:`haptic.tunables.Refused` (a ``ValueError``) with a one-line
reason when it will not act; the edges turn that into text.

Process architecture: the 1 kHz loop owns the device; the zenoh link's decoding, the
recording and the console are served in the loop's own slack (:meth:`MasterSession.serve_slack`),
so zenoh's callbacks only copy bytes and no other Python thread competes for the GIL; a slow
thread (:meth:`MasterSession.watch`) keeps the vehicle view, the status line and the reload.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import math
import random
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

from firmware_iface import vehicle_messages as vm
from firmware_iface.lines import LineWriter
from haptic.config import Config
from haptic.console_link import ConsoleActions, ConsoleServer
from haptic.devices import open_device
from haptic.errors import UserError
from haptic.link import MasterLink
from haptic.loop import BoundaryMailbox, HapticLoop
from haptic.params import TUNABLES
from haptic.recorder import RecordingProcess
from haptic.reload import ConfigWatcher
from haptic.telemetry import boundary_outline, scan_points, snapshot
from haptic.tunables import Refused
from haptic.vehicle import master_link

STATUS_PERIOD_S = 0.5
VIEW_PERIOD_S = 0.05
RECORD_PERIOD_S = 0.05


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


class RecordingSlot:
    """The session's recording, started and stopped while running (``--record`` or the
    console's key); written from the loop's slack by its own process."""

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
        """Start when stopped, stop when recording (a failure is the command's refusal)."""
        try:
            return self.stop() if self.recorder is not None else self.start()
        except UserError as exc:
            raise Refused(str(exc)) from None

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

    def record(self, link: MasterLink | None, view: VehicleView | None,
               now_s: float) -> dict[str, Any]:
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
            parts["outline"] = boundary_outline(boundary, self.loop.tunables.gains().k_s)
            parts["scan"] = scan_points(boundary)
        self.recorder.record(parts["snapshot"], parts["outline"], parts["scan"])
        return parts


class MasterSession:
    """One master run: its loop (which owns the device), its vehicle link, what it saw of
    the vehicle, its recording and, when served, its console."""

    def __init__(self, cfg: Config, loop: HapticLoop, link: MasterLink | None,
                 record: str | None = None, steer: LineWriter | None = None) -> None:
        self.cfg = cfg
        self.loop = loop
        self.link = link
        self.view = VehicleView()
        self.recording = RecordingSlot(loop, cfg, record)
        self.steer_writer = steer
        self.console: ConsoleServer | None = None
        self._record_due_s = 0.0

    @classmethod
    @contextlib.contextmanager
    def open(cls, cfg: Config, connect: str | None = None, record: str | None = None,
             steer: LineWriter | None = None) -> Iterator[MasterSession]:
        """The master's parts, opened: device (simulated or real), the loop on its boundary
        mailbox, and the zenoh link that fills the mailbox, takes the loop's set points and
        serves the session's tunables (the loop is not yet running: ``loop.run(idle=
        session.serve_slack)`` runs it); everything is closed on exit, forces off, the
        recording finished."""
        master_id = random.SystemRandom().getrandbits(62)
        with open_device(cfg) as (device, _joystick), contextlib.ExitStack() as stack:
            mailbox = BoundaryMailbox()
            loop = HapticLoop(cfg.haptic, cfg.ebsm, device, mailbox, dims=cfg.scenario.dims)
            session = cls(cfg, loop, None, record, steer)
            session.link = stack.enter_context(MasterLink(
                master_link(cfg.link, connect), master_id, ebsm=cfg.ebsm, mailbox=mailbox,
                tunables=loop.tunables.values, on_set=session.set_tunable, in_loop=True))
            loop.on_setpoint = session.link.offer
            stack.callback(session.recording.stop)
            yield session

    # -- operations --------------------------------------------------------------------------

    def set_tunable(self, name: str, value: Any) -> float:
        """Validate one tunable against ``[haptic]`` and the device and ramp to it; the value
        taken, or :class:`Refused`."""
        return self.loop.tunables.set(name, value, self.loop.mode)

    def tune(self, name: str, value: float | None = None, factor: float | None = None) -> str:
        """Set a tunable to ``value``, or its target times ``factor`` (the console's keys)."""
        if value is None and name in TUNABLES:
            value = self.loop.tunables.target(name) * (1.0 if factor is None else factor)
        taken = self.set_tunable(name, value)
        return f"{name} -> {taken:.4g} (ramping over {self.cfg.haptic.param_ramp_s:g} s)"

    def set_mode(self, mode: str | None = None) -> str:
        """Switch the rendering to ``mode`` (None: the other one), when the device renders it
        with the tunables as they are."""
        if mode is None:
            mode = "impedance" if self.loop.mode == "admittance" else "admittance"
        if mode == self.loop.mode:
            return f"already rendering {mode}"
        _, warnings = self.loop.tunables.candidate(mode)
        self.loop.set_mode(mode)
        warn = f" (warning: {warnings[0]})" if warnings else ""
        return f"mode {mode}: forces re-engage over {self.cfg.haptic.engage_ramp_s:g} s{warn}"

    def estop(self, engaged: bool = True) -> str:
        """Engage the e-stop (zero set point, forces off), or release it (``engaged`` False):
        the release takes effect once the stick is back at centre."""
        loop = self.loop
        if engaged:
            loop.estop(True)
            return "E-STOP: zero set point, forces off"
        if not loop.estopped:
            return "not in e-stop"
        loop.estop(False)
        return "e-stop released: centre the stick to resume (forces then re-engage)"

    def tare(self) -> str:
        """Zero the force sensor at the next tick (admittance; hands off the handle)."""
        self.loop.tare()
        return "force sensor zeroed at the next tick (hands off the handle)"

    def steer(self, target: list[float] | None) -> str:
        """Send the simulated hand to ``target`` (m), or let go (None)."""
        if self.steer_writer is None:
            raise Refused("no simulated hand to steer (haptic sim has one)")
        line = "off" if target is None else " ".join(f"{x:.6f}" for x in target)
        if not self.steer_writer.write(line.encode(), droppable=False):
            raise Refused("the simulated joystick is gone")
        return "hand off" if target is None else "hand target " + line

    def record(self) -> str:
        """Start a recording, or stop the one running."""
        return self.recording.toggle()

    # -- the console -------------------------------------------------------------------------

    def console_actions(self) -> ConsoleActions:
        """What the console's commands do on this session."""
        return ConsoleActions(set_mode=self.set_mode, tune=self.tune, estop=self.estop,
                              record=self.record, recording=lambda: self.recording.current,
                              recording_error=lambda: self.recording.failure,
                              quit=self.loop.stop, tare=self.tare,
                              steer=self.steer if self.steer_writer is not None else None)

    def hello(self) -> dict[str, Any]:
        """What the console needs to know once: the scene's dimensions, the device and the
        method's limits (SI units)."""
        spec = self.cfg.device_params.spec
        return {"dims": self.loop.dims, "device_kind": spec.kind,
                "workspace_radius_m": spec.workspace_radius_m,
                "steer": self.steer_writer is not None, "config": self.cfg.source,
                "d_sf_m": self.cfg.ebsm.d_sf, "v_max_mps": self.cfg.ebsm.v_max,
                "vehicle": self.cfg.link.vehicle}

    def serve_console(self, rx_fd: int, tx_fd: int) -> ConsoleServer:
        """Serve the operator console on a pipe, from the loop's slack."""
        self.console = ConsoleServer(self.loop, rx_fd, tx_fd, self.console_actions(),
                                     self.hello(), self.link, self.view)
        return self.console

    # -- running -----------------------------------------------------------------------------

    def serve_slack(self) -> None:
        """The loop's idle work: the link's slice, a recording poll every
        ``RECORD_PERIOD_S`` while recording, and the console's slice. Each slice does one of
        the recording and the console (the link always), so no slack runs long; each part
        is guarded on its own. While recording, the console reuses the recording's parts."""
        loop = self.loop
        if self.link is not None:
            loop.guarded(self.link.service)
        now = loop.clock()
        if self.recording.recorder is not None and now >= self._record_due_s:
            self._record_due_s = max(self._record_due_s + RECORD_PERIOD_S, now - RECORD_PERIOD_S)
            loop.guarded(lambda: self._record(now))
        elif self.console is not None:
            loop.guarded(self.console.service)

    def _record(self, now_s: float) -> None:
        parts = self.recording.record(self.link, self.view, now_s)
        if self.console is not None:
            self.console.offer(parts)

    def watch(self, live: bool, stop: threading.Event, reload: ConfigWatcher | None) -> None:
        """The slow side of the master (its own thread): the vehicle view at 20 Hz, and at
        2 Hz the status line, the config reload and the machine check's verdict (once)."""
        told = False
        for k in itertools.count(1):
            if stop.wait(VIEW_PERIOD_S):
                return
            if self.link is not None:
                self.view.update(self.link)
            if k % round(STATUS_PERIOD_S / VIEW_PERIOD_S):
                continue
            lines = reload.poll() if reload is not None else []
            machine = None if told else self.loop.check_machine()
            if machine is not None:
                told = True
                lines += [machine.note] if machine.note is not None else []
            for line in lines:
                print(("\n" if live else "") + f"haptic: {line}", file=sys.stderr, flush=True)
            if live:
                print("\r" + self.status_line(), end="", file=sys.stderr, flush=True)

    def status_line(self) -> str:
        """The one-line status of a headless run."""
        loop, link = self.loop, self.link
        sp = loop.setpoint
        v = "-" if sp is None else " ".join(f"{x:+.2f}" for x in sp.v_star)
        state = "-" if sp is None else sp.state.value
        dev = loop.device.health
        flag = " DEGRADED" if loop.degraded else ""
        link_text = "no link" if link is None else (
            f"link {'up' if link.link_up else 'DOWN'} control {link.control.value}  "
            f"scans {link.counters.scans}")
        return (f"{state:12s}{flag} loop {loop.stats.recent_rate_hz():6.0f} Hz  v* [{v}] m/s  "
                f"device ok {dev.frames_ok} bad {dev.frames_bad}  {link_text}")

    def summary(self) -> dict[str, Any]:
        """``loop``, ``device``, ``link``, ``machine`` and ``haptic`` of the run (SPEC §6),
        what it saw of the vehicle, and its recording when there was one."""
        loop = self.loop
        r = loop.stats.report()
        h = loop.device.health
        c = loop.counters
        if self.link is not None:
            self.view.update(self.link)
        out: dict[str, Any] = {
            "loop": {"rate_hz": r.rate_hz, "period_error_us": r.period_error_us,
                     "overruns": r.overruns, "tick_us": r.tick_us,
                     "missed_ticks": r.missed_ticks, "idle_forced": r.idle_forced},
            "device": {"frames_ok": h.frames_ok, "frames_bad": h.frames_bad,
                       "faults": h.faults, "lost": h.lost, "watchdog_trips": h.watchdog_trips,
                       "reconnects": h.reconnects},
            "link": (self.link.stats() if self.link is not None else {})
            | {"stale_events": c.stale_events},
            "machine": None if (m := loop.check_machine()) is None else m.as_dict(),
            "haptic": {"max_force_n": c.max_force_n, "max_penetration_m": c.max_penetration_m,
                       "stale_ticks": c.stale_ticks, "waiting_ticks": c.waiting_ticks,
                       "device_fault_ticks": c.device_fault_ticks, "exceptions": c.exceptions},
            "vehicle": self.view.as_dict(),
        }
        if self.recording.recorder is not None or self.recording.finished is not None:
            out["recording"] = self.recording.stop_and_report()
        return out
