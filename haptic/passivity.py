"""Time-domain passivity at the device port: an observer (PO) and a controller (PC) for the
impedance rendering (Hannaford and Ryu 2002; docs/method.md "Passivity at the device port").

Sign convention: energy the device *absorbs* from the hand counts as positive. Each tick the
observer books the last hold interval exactly: the force ``f`` commanded at the previous tick
was held (zero-order hold) while the handle moved by ``dx``, so the motors did ``f . dx`` of
work on the hand; the mechanism's own damper ``b`` absorbed at least ``b |dx|^2 / T``
(Cauchy-Schwarz: the mean velocity over the interval is ``dx / T``). The balance compares that
with the *continuous* rendering along the same path, whose force ``g`` did ``(g0 + g1) / 2 .
dx`` (the trapezoid, exact for a spring): ``E += b |dx|^2 / T - (f - (g0 + g1) / 2) . dx``.
A passive rendering keeps it >= 0; a sampled spring creates ``K |dx|^2 / 2`` per tick and
shows at once, not only after the energy its spring stores is spent (the reference-energy
idea of Ryu, Preusche, Hannaford and Hirzinger 2005). For a fixed wall and no wall damping the
per-tick balance is ``(b / T - K / 2) |dx|^2``: Colgate's condition, tick by tick. A wall that
moves (a scan update, a live change of ``k_s`` or ``K``) pushes the hand as the continuous
rendering would, which is the E-DKB's feedback, not energy the sampling created: it is not
booked in the balance. It is booked apart (:meth:`PortObserver.book_wall`, issue 31): on each
tick a new boundary arrived, the work the wall's move did on the wall spring, ``K/2 (|d1|^2 -
|d0|^2) + K (d0 + d1) / 2 . dx`` (``d`` the proxy minus the handle, before and after; zero for
a wall that stays put), which the spring hands on to the hand: positive when the wall moved
into it (``wall_injected_j``), negative when it withdrew.

The controller adds, in contact only, the damping ``alpha = -E / (|v|^2 T)`` along the
velocity estimate ``v = dx / T`` that dissipates a negative balance within one tick, at most
the device's ``max_damping`` and at most ``K T`` (see :meth:`PortObserver.step`). It acts on
a second balance that counts only half the damper (``DAMPER_MARGIN``), so that what it leaves
is strictly dissipative. Both balances restart at 0 at each new contact and keep at most
``CREDIT_CAP_J`` of credit, so a long, well-damped contact cannot mask a new burst.

Real-time section: :meth:`PortObserver.step` runs inside the tick, once, on plain floats;
nothing here allocates beyond its one tuple.
"""

from __future__ import annotations

import dataclasses
import math

from ebsm.vec3 import ZERO, Vec3
from firmware_iface.params import DeviceSpec
from haptic.params import PASSIVITY_MODES

DAMPER_MARGIN = 0.5
"""The share of the mechanism's damper the *controller* does not count on: it keeps the
balance with only ``1 - DAMPER_MARGIN`` of the damper's credit above zero, so a controlled wall
still dissipates at least half of what the damper alone would, and an oscillation decays
instead of ringing on losslessly (as it does at exactly Colgate's bound)."""

CREDIT_CAP_J = 1e-5
"""J, the most credit (energy absorbed beyond the wall's store) the observer keeps: a burst may
create at most this much before the controller acts; on a 3000 N/m wall that is an oscillation
of 0.08 mm (``sqrt(2 E / K)``)."""

MEASURED_CONTROL_NPM: dict[str, dict[float, float]] = {
    "touch": {1000.0: 4861.0, 500.0: 2484.0},
    "falcon": {1000.0: 15657.0, 500.0: 9310.0},
    "omega": {1000.0: 17722.0, 500.0: 9663.0},
    "sim": {1000.0: 17563.0, 500.0: 13839.0},
}
"""N/m, the stiffest wall (B = 0) each device preset rendered stably with the controller, per
loop rate, as ``haptic bench --only zwidth`` measured it (its ``presets`` section, which also
reports any drift from these figures). Colgate's bound for the same presets: 1000, 4000, 6000
and 10000 N/m at 1 kHz."""

CHECK_FRACTION = 0.9
"""The config check warns beyond this fraction of the measured bound."""

SATURATED_J = 1e-4
"""J: a tick counts as saturated when the controller needed more than ``max_damping`` while the
balance was below ``-SATURATED_J`` (a tenth of the 1 mJ the Z-width bench allows). Near a
velocity reversal ``alpha = -E / (|v|^2 T)`` asks for more than any device has for a
microjoule; only a deficit the device cannot work off means the wall is too stiff for it."""

SATURATION_SHOW_S = 1.0
"""s, the console shows the saturation banner this long after the controller last hit
``max_damping``."""


@dataclasses.dataclass
class PassivityCounts:
    """What the observer and controller did since the loop started (copied into the view)."""

    energy_j: float = 0.0
    """J, the observer's balance now (negative: the sampled rendering created energy)."""
    damping_nspm: float = 0.0
    """N s/m, the controller's damping this tick."""
    min_energy_j: float = 0.0
    """J, the lowest balance seen."""
    acted_ticks: int = 0
    """Ticks on which the controller added damping."""
    saturated_ticks: int = 0
    """Ticks on which it needed more than ``max_damping`` to work off a real deficit
    (``SATURATED_J``)."""
    last_saturated_tick: int = -1
    """The observer tick of the last saturation (-1: never)."""
    wall_updates: int = 0
    """Ticks a new boundary arrived on (each a move of the felt wall, in contact or not)."""
    wall_injected_j: float = 0.0
    """J, the energy the wall's moves put into the wall spring, to be handed to the hand (the
    positive bookings of :meth:`PortObserver.book_wall`)."""
    wall_withdrawn_j: float = 0.0
    """J, the energy they took back out (the negative ones, as a positive number)."""
    ticks: int = 0
    """Ticks observed."""


class PortObserver:
    """The passivity observer and, in ``"control"`` mode, the controller of one rendering."""

    def __init__(self, mode: str, spec: DeviceSpec, rate_hz: float) -> None:
        if mode not in PASSIVITY_MODES:
            raise ValueError(f"passivity must be one of {', '.join(PASSIVITY_MODES)}, got {mode!r}")
        self.mode = mode
        self.controls = mode == "control"
        self.dt_s = 1.0 / rate_hz
        self.damper_credit = spec.physical_damping_nspm / self.dt_s
        self.margin_credit = (1.0 - DAMPER_MARGIN) * self.damper_credit
        self.max_damping_nspm = spec.max_damping_nspm
        self.counts = PassivityCounts()
        self.reset()

    def reset(self) -> None:
        """Forget the last tick (forces off, fault, engage): nothing is held any more."""
        self._held: Vec3 = ZERO
        """The force held over the coming interval minus half the continuous rendering's
        now (N): the interval's booking needs only this and the next tick's half."""
        self._wall_d: Vec3 = ZERO
        """The last tick's proxy minus handle (m; zero out of contact)."""
        self._contact = False
        self._margin_j = 0.0
        self.counts.energy_j = 0.0
        self.counts.damping_nspm = 0.0

    def step(self, moved_m: Vec3, ideal_n: Vec3, contact: bool, command_n: Vec3,
             engaged: bool, limit_n: float, stiffness_npm: float) -> Vec3:
        """One tick: book the hold interval over which the handle moved by ``moved_m`` (m, the
        renderer's own difference of its readings), at whose end the continuous rendering
        asks for ``ideal_n`` (N), into both balances (restarted at a new contact, each capped
        at ``CREDIT_CAP_J``), then give the force to send (N): the rendering's ``command_n``
        plus, in ``"control"`` and in contact, the damping that works off a negative margin
        balance (:meth:`_damped`), the sum within ``limit_n``. The force sent is held as the
        next interval's (zero while not ``engaged``: the motors are off). The booking is
        written out here, not called: this is the 1 kHz path."""
        c = self.counts
        c.ticks += 1
        i0, i1, i2 = ideal_n
        d0, d1, d2 = moved_m
        dd = d0 * d0 + d1 * d1 + d2 * d2
        h0, h1, h2 = self._held
        created = (h0 - 0.5 * i0) * d0 + (h1 - 0.5 * i1) * d1 + (h2 - 0.5 * i2) * d2
        if contact and not self._contact:
            e = margin_j = 0.0
        else:
            e = c.energy_j + self.damper_credit * dd - created
            margin_j = self._margin_j + self.margin_credit * dd - created
            if e > CREDIT_CAP_J:
                e = CREDIT_CAP_J
            if margin_j > CREDIT_CAP_J:
                margin_j = CREDIT_CAP_J
            if e < c.min_energy_j:
                c.min_energy_j = e
        c.energy_j = e
        self._margin_j = margin_j
        self._contact = contact
        if not engaged:
            self._held = (-0.5 * i0, -0.5 * i1, -0.5 * i2)
            c.damping_nspm = 0.0
            return command_n
        if margin_j < 0.0 and contact and dd > 0.0 and self.controls:
            command_n = self._damped(command_n, moved_m, margin_j, dd, limit_n, stiffness_npm)
        elif c.damping_nspm:
            c.damping_nspm = 0.0
        f0, f1, f2 = command_n
        self._held = (f0 - 0.5 * i0, f1 - 0.5 * i1, f2 - 0.5 * i2)
        return command_n

    def book_wall(self, depth_m: Vec3, stiffness_npm: float, moved_m: Vec3,
                  new_wall: bool) -> None:
        """Book what the wall's move did this tick when a new boundary arrived (``new_wall``):
        ``K/2 (|d1|^2 - |d0|^2) + K (d0 + d1) / 2 . dx``, J, with ``d1 = depth_m`` the proxy
        minus the handle now (m, zero out of contact), ``d0`` the last tick's, ``dx`` the
        handle's move and ``K`` the wall's stiffness as felt (N/m, the engage gain in it).
        Other ticks cost one assignment (the 1 kHz path)."""
        d0 = self._wall_d
        self._wall_d = depth_m
        if not new_wall:
            return
        c = self.counts
        a0, a1, a2 = d0
        b0, b1, b2 = depth_m
        m0, m1, m2 = moved_m
        work = 0.5 * stiffness_npm * (b0 * b0 + b1 * b1 + b2 * b2 - a0 * a0 - a1 * a1 - a2 * a2
                                      + (a0 + b0) * m0 + (a1 + b1) * m1 + (a2 + b2) * m2)
        c.wall_updates += 1
        if work > 0.0:
            c.wall_injected_j += work
        else:
            c.wall_withdrawn_j -= work

    def _damped(self, command_n: Vec3, moved_m: Vec3, margin_j: float, dd: float,
                limit_n: float, stiffness_npm: float) -> Vec3:
        """``command_n`` plus the damping ``alpha = -E T / |dx|^2`` along the motion that
        dissipates the deficit ``margin_j`` within one tick, the sum within ``limit_n``.
        ``alpha`` is at most ``max_damping`` and at most ``K T`` for the wall's
        ``stiffness_npm`` (twice what a held spring needs, ``K T / 2``): near a velocity
        reversal the formula asks for far more, on a velocity one tick stale, and a damper
        that large on a stale velocity creates energy itself (Colgate's ``|B|``)."""
        c = self.counts
        dt = self.dt_s
        alpha = -margin_j * dt / dd
        cap = stiffness_npm * dt
        if cap > self.max_damping_nspm:
            cap = self.max_damping_nspm
        if alpha > cap:
            alpha = cap
            if margin_j < -SATURATED_J:
                c.saturated_ticks += 1
                c.last_saturated_tick = c.ticks
        c.acted_ticks += 1
        c.damping_nspm = alpha
        k = alpha / dt
        d0, d1, d2 = moved_m
        f0, f1, f2 = command_n
        f0, f1, f2 = f0 - k * d0, f1 - k * d1, f2 - k * d2
        n2 = f0 * f0 + f1 * f1 + f2 * f2
        if n2 > limit_n * limit_n:
            r = limit_n / math.sqrt(n2)
            f0, f1, f2 = f0 * r, f1 * r, f2 * r
        return (f0, f1, f2)

    def saturated_recently(self) -> bool:
        """True when the controller hit ``max_damping`` within ``SATURATION_SHOW_S``."""
        last = self.counts.last_saturated_tick
        return last >= 0 and (self.counts.ticks - last) * self.dt_s <= SATURATION_SHOW_S
