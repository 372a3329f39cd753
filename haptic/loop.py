"""The master's real-time loop: device state in, E-DKB rendered, command out (SPEC §2, §3).

:class:`HapticLoop` owns the device. Each :meth:`HapticLoop.tick` polls the device (never
blocking), takes the newest boundary snapshot from a :class:`BoundaryMailbox` (never waiting),
renders it, sends the command and hands the set point to a sink. Stale scans, device faults and
exceptions all end in a zero set point and the boundary collapsed to the origin; everything
recovers by itself, re-engaging the forces safely.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import math
import sys
import threading
import time
from collections.abc import Callable
from typing import NamedTuple

from ebsm.boundary import Boundary
from ebsm.params import EbsmParams
from ebsm.vec3 import ZERO, Vec3, norm, planar
from firmware_iface.can_protocol import MODE_FORCE, Mode, Status
from firmware_iface.device import Device, DeviceHealth, DeviceState
from firmware_iface.realtime import (
    Grant,
    TickStats,
    gc_out_of_ticks,
    loop_waiter,
    realtime,
    run_fixed_rate,
)
from firmware_iface.scheduling import RttimeGuard, Scheduling
from haptic.machine import MachineCheck, due, machine_check
from haptic.params import HapticParams
from haptic.passivity import PassivityCounts
from haptic.render import RENDERERS, Gains, Rendered, Renderer
from haptic.tunables import Refused, Tunables

SCHEDULING_CHECK_S = 1.0
"""How often the slack looks whether the real-time grant still holds (and keeps new threads
off a reserved core)."""
GIL_SWITCH_S = 0.0002
"""While the loop runs, another Python thread holding the GIL must yield it within this (the
default 5 ms would make a woken loop wait that long behind a busy link or joystick thread)."""


RELEASE_CENTRE_FRACTION = 0.1
"""An e-stop release waits until the handle is this close to centre, as a fraction of full
deflection ``k_s v_max``."""


_UNTRUSTED = int(Status.FAULT | Status.WATCHDOG)
"""Status bits of a device that cannot be trusted this tick (a plain int: enum flag arithmetic
costs microseconds)."""


class LoopState(enum.Enum):
    """What the loop is doing this tick."""

    OK = "ok"
    STALE_SCAN = "stale_scan"
    DEVICE_FAULT = "device_fault"
    EXCEPTION = "exception"
    ESTOP = "estop"
    HANDOVER = "handover"
    """Another vehicle was selected: forces off and a zero set point until the stick is back at
    centre and the new vehicle's boundary has arrived (:meth:`HapticLoop.handover`)."""


_OK, _STALE_SCAN = LoopState.OK, LoopState.STALE_SCAN
"""The states every tick names, as module constants (an enum member looked up on its class
costs about 130 ns on the 1 kHz path)."""


def handover_note(vehicle: str | None, have_boundary: bool) -> str:
    """What the pilot must do while a hand-over waits (:attr:`LoopState.HANDOVER`), naming the
    vehicle (the console's banner and the headless status line say it)."""
    name = vehicle or "the new vehicle"
    if not have_boundary:
        return (f"HAND-OVER to {name}: forces off, zero set point: bring the stick to centre; "
                f"waiting for {name}'s first scan")
    return f"HAND-OVER to {name}: forces off, zero set point: bring the stick to centre to fly it"


class Setpoint(NamedTuple):
    """The set point of one tick (body frame, m/s) with its flags (SPEC §7)."""

    stamp_s: float
    v_star: Vec3
    v_ref: Vec3
    state: LoopState
    modulated: bool

    @property
    def stale(self) -> bool:
        """True when the scan was stale."""
        return self.state is LoopState.STALE_SCAN


class BoundaryMailbox:
    """The newest boundary and the local time it was received; written by any thread, read
    by the loop without locks (one tuple swapped atomically)."""

    def __init__(self) -> None:
        self._latest: tuple[Boundary, float] | None = None

    def publish(self, boundary: Boundary, received_s: float) -> None:
        """Offer a new boundary (``received_s`` on the loop's clock)."""
        self._latest = (boundary, received_s)

    def latest(self) -> tuple[Boundary, float] | None:
        """The newest (boundary, received time), or None before the first."""
        return self._latest

    def clear(self) -> None:
        """Forget the boundary (another vehicle is selected): the loop waits for a new one."""
        self._latest = None


@dataclasses.dataclass
class LoopCounters:
    """Event counts of a run: ``stale_events`` counts the times the scan went stale after one
    was fresh, ``stale_ticks`` those ticks, ``waiting_ticks`` the ticks before the first scan
    (also zero set points, but no fault: the vehicle had not been heard yet)."""

    ticks: int = 0
    stale_ticks: int = 0
    stale_events: int = 0
    waiting_ticks: int = 0
    device_fault_ticks: int = 0
    exceptions: int = 0
    max_force_n: float = 0.0
    max_penetration_m: float = 0.0


class PassivityView(NamedTuple):
    """The rendering's passivity observer as the view found it: its mode (``"observe"`` |
    ``"control"``), a copy of its counts (J, N s/m, ticks) and whether the controller hit the
    device's ``max_damping`` on a real deficit within ``haptic.passivity.SATURATION_SHOW_S``."""

    mode: str
    counts: PassivityCounts
    saturated: bool


class LoopView(NamedTuple):
    """What the loop last published, as one frozen record (:meth:`HapticLoop.view`): read
    from the loop's own thread (its slack), so it needs no lock; what the telemetry frame is
    made of. ``scan_stamp_s`` is when the newest boundary arrived (None before any);
    ``passivity`` is None when the renderer has no observer (admittance, or ``[haptic]
    passivity = "off"``)."""

    setpoint: Setpoint | None
    state: LoopState
    degraded: bool
    release_pending: bool
    handover_pending: bool
    mode: str
    shape: str
    gains: Gains
    rendered: Rendered | None
    counters: LoopCounters
    rate_hz: float
    lateness_us: tuple[float, float]
    overruns: int
    device_ok: bool
    device_health: DeviceHealth
    device_state: DeviceState | None
    scan_stamp_s: float | None
    passivity: PassivityView | None
    scheduling: Scheduling | None


class HapticLoop:
    """One device, one renderer, one boundary mailbox; ``tick(now)`` runs a cycle."""

    def __init__(
        self,
        haptic: HapticParams,
        ebsm: EbsmParams,
        device: Device,
        mailbox: BoundaryMailbox,
        dims: int = 3,
        on_setpoint: Callable[[Setpoint], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.haptic = haptic
        self.ebsm = ebsm
        self.device = device
        self.mailbox = mailbox
        self.dims = dims
        self.on_setpoint = on_setpoint
        self.clock = clock
        self.collapsed = Boundary.collapsed(ebsm)
        self.counters = LoopCounters()
        self.state = LoopState.DEVICE_FAULT
        self.last: Rendered | None = None
        self.setpoint: Setpoint | None = None
        self.stats = TickStats(1.0 / haptic.rate_hz)
        self._dt_s = 1.0 / haptic.rate_hz
        self.tunables = Tunables(haptic, ebsm, device.spec)
        """The live tunables: their ramps and the one path that validates a change."""
        self._estop = False
        self.release_pending = False
        """True after an e-stop release until the stick is back at centre (see :meth:`estop`)."""
        self.handover_pending = False
        """True after a hand-over until the stick is back at centre and the new vehicle's
        boundary has arrived (see :meth:`handover`)."""
        self._stop = threading.Event()
        self._needs_reset = True
        self.machine: MachineCheck | None = None
        """The verdict of :meth:`check_machine` once made."""
        self.scheduling: Scheduling | None = None
        """What the loop thread got (:mod:`firmware_iface.scheduling`), from the start of
        :meth:`run`; a new record when a grant is revoked."""
        self.tare_n: Vec3 = ZERO
        """The force sensor's zero, N (admittance; kept across mode switches)."""
        self._tare_request = haptic.mode == "admittance"
        self.mode = haptic.mode
        self.renderer = self._renderer(self.mode)

    def _renderer(self, mode: str) -> Renderer:
        renderer = RENDERERS[mode](self.haptic, self.device.spec, self.dims)
        renderer.tare(self.tare_n)
        return renderer

    def set_mode(self, mode: str) -> None:
        """Switch between admittance and impedance; forces re-engage safely. The force
        sensor keeps its zero (no new tare is taken: the pilot's hand may be on the stick);
        switching to the mode in use does nothing."""
        if mode == self.mode:
            return
        self.mode = mode
        self._tare_request = False
        self.renderer = self._renderer(mode)
        self._needs_reset = True

    def estop(self, engaged: bool = True) -> None:
        """Emergency stop: zero set point, forces off. A release takes effect once the stick
        is back within ``RELEASE_CENTRE_FRACTION`` of full deflection of the centre (the set
        point never jumps to where the hand holds it), then forces re-engage safely; a
        release while not stopped does nothing."""
        if engaged:
            self._estop = True
            self.release_pending = False
        elif self._estop:
            self.release_pending = True

    @property
    def estopped(self) -> bool:
        """True while the e-stop holds (including a release waiting for the stick)."""
        return self._estop

    def handover(self) -> None:
        """Another vehicle is flown from now on. Whatever the pilot holds, the forces go off
        and the set point stays zero until the stick is back within
        ``RELEASE_CENTRE_FRACTION`` of full deflection of the centre and the new vehicle's
        first boundary has arrived (the link clears the mailbox:
        :meth:`BoundaryMailbox.clear`); then the forces engage safely, as at start (the
        requested force small for a few ticks, then the engage ramp). The deflection held was
        the pilot's command to the vehicle let go, in its surroundings: it is never handed to
        the new one, not even ramped (docs/method.md, "Hand-over")."""
        self.handover_pending = True
        self._needs_reset = True

    def tare(self) -> None:
        """Zero the force sensor at the next tick, hands off (admittance only)."""
        if self.mode != "admittance":
            raise Refused("tare needs admittance rendering (the force sensor's zero)")
        self._tare_request = True

    def tick(self, now_s: float | None = None) -> Setpoint:
        """One cycle of the loop; whatever raises in it ends in the safe state, counted."""
        now = self.clock() if now_s is None else now_s
        try:
            return self._tick(now)
        except Exception:
            self.counters.exceptions += 1
            self._needs_reset = True
            return self._safe(now, LoopState.EXCEPTION)

    # -- real-time section: the tick and everything it calls run at rate_hz on the loop's
    # thread; nothing here blocks, takes a lock or builds more than the tick's own tuples.

    def _tick(self, now: float) -> Setpoint:
        """One haptic cycle in four steps: read the device, see whether anything stops the
        tick, take the boundary, render and write the command."""
        self.counters.ticks += 1
        state = self.device.poll(now)
        self.tunables.step(self._dt_s)
        stopped = self._stopped(state)
        if stopped is not None or state is None:
            return self._safe(now, stopped or LoopState.DEVICE_FAULT)
        boundary, fresh = self._boundary(now)
        try:
            rendered = self._render(state, boundary)
        except Exception:
            self.counters.exceptions += 1
            self._needs_reset = True
            return self._safe(now, LoopState.EXCEPTION)
        self._write(rendered)
        v_star = rendered.setpoint_mps if rendered.gain > 0.0 and fresh else ZERO
        return self._emit(now, v_star, rendered.v_ref_mps,
                          _OK if fresh else _STALE_SCAN, rendered.modulation.modulated)

    def _stopped(self, state: DeviceState | None) -> LoopState | None:
        """What stops this tick with forces off: the e-stop (until a release finds the stick
        at centre) or a device fault; None when the tick may render."""
        if self._estop:
            if not (self.release_pending and state is not None and self._centred(state)):
                return LoopState.ESTOP
            self._estop = self.release_pending = False
            self._needs_reset = True
        if state is None or not self.device.ok or state.status & _UNTRUSTED:
            # the device cannot be trusted this tick: no fresh state, a fault it reports, or
            # its own watchdog idled the motors (forces must re-engage safely)
            self.counters.device_fault_ticks += 1
            self._needs_reset = True
            return LoopState.DEVICE_FAULT
        if self.handover_pending:
            assert state is not None
            if not self._centred(state) or self.mailbox.latest() is None:
                return LoopState.HANDOVER
            self.handover_pending = False
            self._needs_reset = True
        return None

    def _boundary(self, now: float) -> tuple[Boundary, bool]:
        """The boundary to render and whether it is fresh: the newest scan's, or the
        collapsed one (zero set point) before the first scan and once it is stale."""
        latest = self.mailbox.latest()
        if latest is not None and now - latest[1] < self.ebsm.scan_timeout:
            return latest[0], True
        if latest is None:
            self.counters.waiting_ticks += 1
        else:
            self.counters.stale_ticks += 1
            if self.state is not _STALE_SCAN:
                self.counters.stale_events += 1
        return self.collapsed, False

    def _write(self, rendered: Rendered) -> None:
        """Send the tick's command to the device and keep what it rendered."""
        mode, command = rendered.mode, rendered.command
        self.device.send(mode, command)
        self.last = rendered
        c = self.counters
        if rendered.penetration_m > c.max_penetration_m:
            c.max_penetration_m = rendered.penetration_m
        if mode is MODE_FORCE:
            f0, f1, f2 = command
            f = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
            if f > c.max_force_n:
                c.max_force_n = f

    def _centred(self, state: DeviceState) -> bool:
        """True when the handle is within ``RELEASE_CENTRE_FRACTION`` of full deflection
        (``k_s v_max``) of the centre."""
        reach = self.tunables.gains().k_s * self.ebsm.v_max
        return norm(planar(state.position_m, self.dims)) <= RELEASE_CENTRE_FRACTION * reach

    def _render(self, state: DeviceState, boundary: Boundary) -> Rendered:
        handle, force = state.position_m, state.force_n
        renderer = self.renderer
        if self._needs_reset:
            renderer.reset(handle)
            self._needs_reset = False
        if self._tare_request and renderer.tare(force):
            self.tare_n = force
            self._tare_request = False
        return renderer.step(handle, force, boundary, self.tunables.gains())

    def _safe(self, now: float, state: LoopState) -> Setpoint:
        """Forces off and a zero set point (even when the device itself is what failed)."""
        with contextlib.suppress(Exception):
            self.device.send(Mode.IDLE, (0.0, 0.0, 0.0))
        return self._emit(now, ZERO, ZERO, state, False)

    def _emit(
        self, now: float, v_star: Vec3, v_ref: Vec3, state: LoopState, modulated: bool
    ) -> Setpoint:
        self.state = state
        sp = Setpoint(now, v_star, v_ref, state, modulated)
        self.setpoint = sp
        if self.on_setpoint is not None:
            self.on_setpoint(sp)
        return sp

    # -- end of the real-time section: what follows runs in the slack or on other threads.

    def view(self) -> LoopView:
        """The loop as it stands, frozen (counters, device health and the passivity counts
        copied)."""
        latest = self.mailbox.latest()
        sp = self.setpoint
        device = self.device
        return LoopView(
            sp, sp.state if sp is not None else self.state, self.degraded,
            self.release_pending, self.handover_pending, self.mode, self.ebsm.shape,
            self.tunables.gains(), self.last,
            dataclasses.replace(self.counters), self.stats.recent_rate_hz(),
            self.stats.recent_lateness_us(), self.stats.overruns, device.ok,
            dataclasses.replace(device.health), device.state,
            None if latest is None else latest[1], self._passivity_view(), self.scheduling)

    def _passivity_view(self) -> PassivityView | None:
        """The renderer's passivity observer, copied (None when it has none: only the
        god-object renderer carries one, and only with ``passivity`` on); saturated only
        while the wall is rendered (not under an e-stop or a fault, which stop the
        observer's clock)."""
        obs = self.renderer.passivity
        if obs is None:
            return None
        rendering = self.state in (LoopState.OK, LoopState.STALE_SCAN)
        return PassivityView(obs.mode, dataclasses.replace(obs.counts),
                             rendering and obs.saturated_recently())

    @property
    def degraded(self) -> bool:
        """True when the loop runs below ``degraded_hz``."""
        rate = self.stats.recent_rate_hz()
        return self.stats.count >= 2 and rate < self.haptic.degraded_hz

    def guarded(self, work: Callable[[], None]) -> None:
        """Background work in the loop's slack: an exception is counted, never fatal."""
        try:
            work()
        except Exception:
            self.counters.exceptions += 1

    def _slack(self, grant: Grant, idle: Callable[[], None] | None) -> Callable[[], None]:
        """The slack work: ``idle`` (guarded) and, every ``SCHEDULING_CHECK_S``, a look at
        whether the real-time grant still holds (:meth:`Grant.check`)."""
        next_check = [self.clock() + SCHEDULING_CHECK_S]

        def check() -> None:
            if grant.check():
                self.scheduling = grant.scheduling

        def slack() -> None:
            now = self.clock()
            if now >= next_check[0]:
                next_check[0] = now + SCHEDULING_CHECK_S
                self.guarded(check)
            if idle is not None:
                self.guarded(idle)

        return slack

    def check_machine(self) -> MachineCheck | None:
        """Whether this machine holds ``rate_hz``, judged on ``CHECK_TICKS`` deadlines after
        the run's first ``WARMUP_TICKS`` (None before them); computed once, by whoever asks
        first (the app's slow thread, the summary), never in a tick."""
        if self.machine is None and due(self.stats):
            self.machine = machine_check(self.stats, self.haptic.rate_hz)
        return self.machine

    def stop(self) -> None:
        """Ask :meth:`run` to return after the current tick (also before it started)."""
        self._stop.set()

    def run(self, duration_s: float | None = None,
            idle: Callable[[], None] | None = None) -> TickStats:
        """Run at ``rate_hz`` until :meth:`stop`, ``duration_s`` or Ctrl-C; always ends with a
        zero set point and forces off. ``idle`` (bounded work, e.g. the link's) runs in the
        slack after ticks. The thread asks for real-time priority and its core as configured
        (``rt_priority``, ``cpu``, ``isolate_cpu``: directly, then through RealtimeKit) and
        says what it got in :attr:`scheduling`; it waits as ``wait`` says."""
        h = self.haptic
        switch = sys.getswitchinterval()
        sys.setswitchinterval(GIL_SWITCH_S)
        RttimeGuard.install()  # SIGXCPU caught on the main thread (a no-op elsewhere)
        try:
            with realtime(h.rt_priority, h.cpu, rtkit=True, isolate=h.isolate_cpu) as grant, \
                    gc_out_of_ticks():
                self.scheduling = grant.scheduling
                waiter = loop_waiter(h.wait, h.spin_us, grant.scheduling.realtime,
                                     1.0 / h.rate_hz)
                run_fixed_rate(
                    lambda _t, _dt: self.tick(self.clock()),
                    h.rate_hz,
                    self._stop.is_set,
                    duration_s=duration_s,
                    stats=self.stats,
                    idle=self._slack(grant, idle),
                    waiter=waiter,
                )
        finally:
            sys.setswitchinterval(switch)
            self._safe(self.clock(), LoopState.ESTOP if self._estop else self.state)
            self._stop.clear()
        return self.stats
