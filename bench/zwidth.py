"""``zwidth``: the Z-width of the impedance rendering (Colgate and Brown 1994): the wall
stiffness K and damping B that the loop renders stably, with the passivity controller off and
on (docs/method.md "Passivity at the device port").

Every trial runs in lockstep, with no wall clock: the master's :class:`~haptic.loop.HapticLoop`
(god-object rendering, the product's code) against the joystick double on the in-process
memory wire, joystick first, then the master. The force the master computes from the position
read at one tick is held by the motors over the next tick (a zero-order hold: one sample of
command delay, as on the real device). The device is a preset's (Touch by default); the hand
and the measurements read the double's true mechanics.

Two trials per (rate, passivity, B, K):

- *press and tap*: a hand presses the handle into a flat wall with a firm grip (a damper that
  fades), then holds it with a constant 2 N and no damping of its own (a light hand, the worst
  case), is tapped (for 5 ms, sized so that the wall answers with 0.06 mm: ``sqrt(K m)
  a / 5 ms``, 0.05 N on the softest wall swept, 0.4 N on the stiffest), and lets go.
  Stable when, after the tap, the oscillation decays (the log of its envelope falls), stays
  under 0.1 mm, the handle never leaves the wall, and the device generates under 1 mJ;
- *impact*: the hand throws the handle at the wall at 0.2 m/s and lets go just before it
  hits. Stable when the device generates under 1 mJ from the moment of contact.

Sign convention: energy the device absorbs from the hand counts as positive; the device's
energy is the hand's work minus the handle's kinetic energy (what its damper and motors took),
and "generated" is how far it ever falls below zero.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable, Iterable

import numpy as np

from bench.delta_rig import DeltaRig, delta_spec, handle_figures
from bench.timing import FULL, QUICK, TINY, size
from ebsm.boundary import Boundary, build_boundary
from ebsm.geometry import ScanGrid
from ebsm.params import EbsmParams
from ebsm.scan import Scan
from firmware_iface.params import PRESETS, DeviceParams, DeviceSpec
from haptic.limits import colgate_bound_npm, controlled_bound_npm
from haptic.loop import BoundaryMailbox, HapticLoop
from haptic.params import HapticParams
from haptic.passivity import MEASURED_CONTROL_NPM, PassivityCounts
from sim_device.delta_physics import DRIVES
from sim_device.emulator import lockstep_rig

PUSH_N = 2.0
TAP_AMPLITUDE_M, TAP_S = 6e-5, 0.005
IMPACT_MPS = 0.2
MAX_AMPLITUDE_M = 1e-4
MAX_GENERATED_J = 1e-3
WINDOW_S = 0.25
"""s, the windows over which the oscillation's energy is averaged after the tap."""
FLOOR_M = 2e-6
"""m, an oscillation below this counts as decayed (the 10 um position LSB's own floor)."""
K_S = 0.02
"""m per m/s: the wall then sits 2.4 mm ahead of centre, well inside any preset's workspace."""
WALL_RANGE_M = 0.85
SWEEP = tuple(0.25 * math.sqrt(2.0) ** i for i in range(11))
"""K over Colgate's bound (B = 0): 0.25x to 8x in steps of sqrt(2)."""

_CHANNELS = itertools.count()

Script = Callable[[float, np.ndarray, np.ndarray], np.ndarray]
"""A hand's force (N) from time (s), handle position (m) and velocity (m/s)."""


@dataclasses.dataclass(frozen=True)
class Trial:
    """One lockstep run's settings."""

    preset: str
    rate_hz: float
    passivity: str
    stiffness_npm: float
    damping_nspm: float
    linkage: str = ""
    """A delta geometry (``bench.delta_rig.DeltaRig``, its own spec) instead of the joystick
    double of ``preset``."""


@dataclasses.dataclass(frozen=True)
class TapResult:
    """What the press-and-tap trial measured (m, 1/s, J): ``growth_per_s`` is the growth rate
    of the oscillation's amplitude after the tap, from the slope of the log of its energy
    (``m v^2 / 2 + K (x - x_mean)^2 / 2``, averaged over ``WINDOW_S`` windows: smoother than
    peaks, which the 10 um position LSB makes noisy); it ``decays`` when that rate is negative
    or the oscillation has fallen below ``FLOOR_M``."""

    growth_per_s: float
    decays: bool
    amplitude_m: float
    thrown_out: bool
    generated_j: float
    transparency: float
    acted_ticks: int
    saturated_ticks: int
    observed_min_j: float
    """J, the lowest balance the master's own observer saw (0 with passivity off)."""
    max_damping_nspm: float
    """N s/m, the most damping the controller added on any tick."""

    @property
    def stable(self) -> bool:
        """All four criteria of the module's docstring."""
        return (self.decays and self.amplitude_m < MAX_AMPLITUDE_M
                and not self.thrown_out and self.generated_j < MAX_GENERATED_J)


@dataclasses.dataclass(frozen=True)
class ImpactResult:
    """What the impact trial measured (m/s, J)."""

    impact_mps: float
    rebound_mps: float
    generated_j: float

    @property
    def stable(self) -> bool:
        """The device generated under 1 mJ."""
        return self.generated_j < MAX_GENERATED_J


def flat_wall() -> Boundary:
    """One return straight ahead: a single halfspace, flat, its normal along x."""
    ring = ScanGrid.from_fov(360.0, 360)
    r = np.full(ring.shape, np.inf)
    r[0, 180] = WALL_RANGE_M
    return build_boundary(Scan(ring, r), EbsmParams())


class MeteredHand:
    """A scripted hand that books its own work exactly: its force is held over each of the
    firmware's substeps, so the work of a substep is that force times the displacement that
    the next call reveals. ``script(t, x, v)`` gives the force (N, 3-vector)."""

    def __init__(self, script: Script) -> None:
        self.script = script
        self.work_j = 0.0
        self._last: tuple[np.ndarray, np.ndarray] | None = None

    def force(self, t_s: float, position_m: np.ndarray, velocity_mps: np.ndarray) -> np.ndarray:
        """The scripted force, after booking the last substep's work."""
        if self._last is not None:
            f, x = self._last
            self.work_j += float(f @ (position_m - x))
        f = np.asarray(self.script(t_s, position_m, velocity_mps), dtype=float)
        self._last = (f, position_m.copy())
        return f

    def work_to(self, position_m: np.ndarray) -> float:
        """The hand's work (J) up to the handle at ``position_m`` now."""
        if self._last is None:
            return self.work_j
        f, x = self._last
        return self.work_j + float(f @ (position_m - x))


def _haptic(trial: Trial, mode: str) -> HapticParams:
    """The master's ``[haptic]`` of a trial."""
    return HapticParams(mode=mode, rate_hz=trial.rate_hz, k_s=K_S,
                        stiffness=trial.stiffness_npm, damping=trial.damping_nspm,
                        centering=0.0, engage_ramp_s=0.05, passivity=trial.passivity)


def _rig(trial: Trial, hand: MeteredHand, mode: str = "impedance") -> _Rig | DeltaRig:
    """The trial's rig: the joystick double, or the delta double of ``trial.linkage``."""
    if not trial.linkage:
        return _Rig(trial, hand, mode)
    wall = flat_wall()
    return DeltaRig(trial.linkage, _haptic(trial, mode), hand, wall,
                    K_S * float(wall.bounds_mps[0]))


class _Rig:
    """A trial's loop and joystick on one fake clock."""

    def __init__(self, trial: Trial, hand: MeteredHand, mode: str = "impedance") -> None:
        self.dt = 1.0 / trial.rate_hz
        self.now = [0.0]
        device = DeviceParams(preset=trial.preset, kind=mode)
        self.joystick, self.device = lockstep_rig(f"zwidth-{next(_CHANNELS)}", device,
                                                  lambda: self.now[0], hand=hand)
        self.mailbox = BoundaryMailbox()
        self.loop = HapticLoop(_haptic(trial, mode), EbsmParams(), self.device, self.mailbox,
                               dims=2, clock=lambda: self.now[0])
        self.wall = flat_wall()
        self.wall_m = K_S * float(self.wall.bounds_mps[0])
        self.hand = hand
        self.fw = self.joystick.firmware
        self.mass = self.fw.params.mass

    def step(self) -> None:
        """One tick: the joystick, then the master."""
        self.now[0] += self.dt
        self.mailbox.publish(self.wall, self.now[0])
        self.joystick.tick(self.dt)
        self.loop.tick(self.now[0])

    def absorbed_j(self) -> float:
        """J the device has absorbed so far: the hand's work minus the kinetic energy."""
        v = self.fw.velocity_mps
        return self.hand.work_to(self.fw.position_m) - 0.5 * self.mass * float(v @ v)

    def close(self) -> None:
        self.device.close()
        self.joystick.close()

    def observer(self) -> PassivityCounts:
        """The master's observer counts (all zero with passivity off)."""
        obs = self.loop.renderer.passivity
        return PassivityCounts() if obs is None else obs.counts


PRESS_S, FADE_S, TAP_AT_S, RELEASE_AT_S, PRESS_END_S = 0.1, (0.7, 1.0), 1.2, 3.2, 3.5
"""s: the press starts (after the forces engage), the grip fades, the tap, the release, the end."""


def tap_n(stiffness_npm: float, mass_kg: float) -> float:
    """N, the tap that answers with ``TAP_AMPLITUDE_M`` on a wall of ``stiffness_npm``: the
    impulse ``a sqrt(K m)`` spread over ``TAP_S``."""
    return TAP_AMPLITUDE_M * math.sqrt(stiffness_npm * mass_kg) / TAP_S


class _Press:
    """The press-and-tap hand: off until the forces are on, a 2 N press with a grip that
    fades, a tap of ``tap_n``, a release."""

    def __init__(self, tap: float) -> None:
        self.tap = tap

    def __call__(self, t: float, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        if t < PRESS_S or t >= RELEASE_AT_S:
            return np.zeros(3)
        push = PUSH_N * min(1.0, (t - PRESS_S) / 0.2)
        grip = 3.0 * min(1.0, max(0.0, (FADE_S[1] - t) / (FADE_S[1] - FADE_S[0])))
        if TAP_AT_S <= t < TAP_AT_S + TAP_S:
            push += self.tap
        return np.array([push - grip * v[0], -grip * v[1], -grip * v[2]])


def press_and_tap(trial: Trial) -> TapResult:
    """The press-and-tap trial (module docstring)."""
    rig = _rig(trial, MeteredHand(lambda *a: np.zeros(3)))
    rig.hand.script = _Press(tap_n(trial.stiffness_npm, rig.mass))
    try:
        ticks = round(PRESS_END_S * trial.rate_hz)
        times, xs, vs, forces = (np.empty(ticks) for _ in range(4))
        lowest = most_damping = 0.0
        counts = rig.observer()
        for i in range(ticks):
            rig.step()
            times[i] = rig.now[0]
            xs[i] = rig.fw.position_m[0]
            vs[i] = rig.fw.velocity_mps[0]
            forces[i] = rig.fw.motor_force_n[0]
            lowest = min(lowest, rig.absorbed_j())
            most_damping = max(most_damping, counts.damping_nspm)
    finally:
        rig.close()
    after = (times >= TAP_AT_S + 0.05) & (times < RELEASE_AT_S)
    held = (times >= FADE_S[1]) & (times < RELEASE_AT_S)
    u = xs - rig.wall_m
    thrown = bool(np.any(u[held] <= 0.0))
    centre = float(np.mean(xs[after]))
    energy = 0.5 * rig.mass * vs**2 + 0.5 * trial.stiffness_npm * (xs - centre) ** 2
    starts = np.arange(TAP_AT_S + 0.05, RELEASE_AT_S - WINDOW_S + 1e-9, WINDOW_S)
    means = np.array([np.mean(energy[(times >= t0) & (times < t0 + WINDOW_S)])
                      for t0 in starts])
    swing = np.sqrt(2.0 * np.maximum(means, 1e-30) / trial.stiffness_npm)
    growth = float(np.polyfit(starts + WINDOW_S / 2, np.log(swing), 1)[0])
    decays = bool(growth < 0.0 or swing[-1] < FLOOR_M)
    steady = (times >= RELEASE_AT_S - 0.25) & (times < RELEASE_AT_S)
    depth = float(np.mean(u[steady]))
    force = -float(np.mean(forces[steady]))
    transparency = force / (trial.stiffness_npm * depth) if depth > 0.0 else 0.0
    amplitude = float(np.max(np.abs(xs[after] - centre)))
    return TapResult(growth, decays, amplitude, thrown, max(0.0, -lowest), transparency,
                     counts.acted_ticks, counts.saturated_ticks, counts.min_energy_j,
                     most_damping)


class _Throw:
    """The impact's hand: it draws the handle back 15 mm, then carries it toward the wall at
    0.2 m/s and lets go 0.4 mm before it."""

    START_M = -0.015

    def __init__(self, wall_m: float) -> None:
        self.release_m = wall_m - 4e-4
        self.let_go = False

    def __call__(self, t: float, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        if t < 0.1 or self.let_go or x[0] >= self.release_m:
            self.let_go = self.let_go or x[0] >= self.release_m
            return np.zeros(3)
        if t < 0.4:
            target, speed = self.START_M * min(1.0, (t - 0.1) / 0.1), 0.0
        else:
            target, speed = self.START_M + IMPACT_MPS * (t - 0.4), IMPACT_MPS
        return np.array([400.0 * (target - x[0]) + 8.0 * (speed - v[0]),
                         -8.0 * v[1], -8.0 * v[2]])


def impact(trial: Trial) -> ImpactResult:
    """The impact trial (module docstring)."""
    rig = _rig(trial, MeteredHand(lambda *a: np.zeros(3)))
    throw = _Throw(rig.wall_m)
    rig.hand.script = throw
    try:
        lowest, v_in, v_out = 0.0, 0.0, 0.0
        entry: float | None = None
        for _ in range(round(0.65 * trial.rate_hz)):
            rig.step()
            x, v = float(rig.fw.position_m[0]), float(rig.fw.velocity_mps[0])
            if x > rig.wall_m and entry is None:
                entry, v_in = rig.absorbed_j(), v
            if entry is not None:
                lowest = min(lowest, rig.absorbed_j() - entry)
                if x < rig.wall_m:
                    v_out = max(v_out, -v)
    finally:
        rig.close()
    return ImpactResult(v_in, v_out, max(0.0, -lowest))


def admittance_energy(rate_hz: float) -> dict:
    """The admittance path's port, measured as the impedance one is: the lowest energy the
    device (the simulated admittance joystick, its inner position controller included) has
    absorbed over the press-and-tap and the impact against the same flat wall (mJ; negative
    would mean its position controller created energy), and the net at the end."""
    out: dict = {}
    trial = Trial("sim", rate_hz, "off", 1000.0, 0.0)
    for name in ("press", "impact"):
        rig = _Rig(trial, MeteredHand(lambda *a: np.zeros(3)), mode="admittance")
        rig.hand.script = _Press(tap_n(1000.0, rig.mass)) if name == "press" else _Throw(
            rig.wall_m)
        lowest = 0.0
        try:
            for _ in range(round((PRESS_END_S if name == "press" else 0.65) * rate_hz)):
                rig.step()
                lowest = min(lowest, rig.absorbed_j())
            out[name] = {"min_absorbed_mj": lowest * 1e3, "absorbed_mj": rig.absorbed_j() * 1e3}
        finally:
            rig.close()
    out["generates"] = any(r["min_absorbed_mj"] < 0.0 for r in out.values())
    return out


def _stable(trial: Trial) -> tuple[bool, TapResult, ImpactResult]:
    tap, hit = press_and_tap(trial), impact(trial)
    return tap.stable and hit.stable, tap, hit


def device_spec(preset: str, linkage: str, rate_hz: float) -> DeviceSpec:
    """The spec Colgate's bound of a trial takes: the joystick preset's, or, for a delta, its
    derived spec with the handle damping along the wall's normal at the wall as the physical
    damping (the wall sees that one; the derived spec's own is the worst direction's at the
    worst pose, which the master's observer is given)."""
    if not linkage:
        return PRESETS[preset]
    spec, _ = delta_spec(linkage, rate_hz)
    damping, _ = handle_figures(linkage, (K_S * float(flat_wall().bounds_mps[0]), 0.0, 0.0),
                                (1.0, 0.0, 0.0))
    return dataclasses.replace(spec, physical_damping_nspm=damping)


def max_stable(preset: str, rate_hz: float, passivity: str, damping_nspm: float,
               sweep: Iterable[float], bisections: int, linkage: str = "") -> dict:
    """The largest stable K on ``sweep`` (factors of Colgate's B = 0 bound), refined by
    ``bisections`` log-bisections toward the first unstable one; what it measured there."""
    spec = device_spec(preset, linkage, rate_hz)
    bound = colgate_bound_npm(spec, 0.0, rate_hz)
    best: tuple[float, TapResult, ImpactResult] | None = None
    first_bad: float | None = None
    tried = 0

    def trial(factor: float) -> Trial:
        return Trial(preset, rate_hz, passivity, factor * bound, damping_nspm, linkage)

    for factor in sweep:
        tried += 1
        ok, tap, hit = _stable(trial(factor))
        if not ok:
            first_bad = factor
            break
        best = (factor, tap, hit)
    if best is not None and first_bad is not None:
        lo, hi = best[0], first_bad
        for _ in range(bisections):
            mid = math.sqrt(lo * hi)
            tried += 1
            ok, tap, hit = _stable(trial(mid))
            if ok:
                lo, best = mid, (mid, tap, hit)
            else:
                hi = mid
    row: dict = {"B_nspm": damping_nspm, "colgate_npm": colgate_bound_npm(spec, damping_nspm,
                                                                          rate_hz),
                 "trials": tried, "unstable_from_x": first_bad}
    if best is None:
        row.update({"max_stable_npm": 0.0, "max_stable_x": 0.0})
        return row
    factor, tap, hit = best
    row.update({
        "max_stable_npm": factor * bound, "max_stable_x": factor,
        "transparency": tap.transparency, "growth_per_s": tap.growth_per_s,
        "amplitude_mm": tap.amplitude_m * 1e3, "tap_generated_mj": tap.generated_j * 1e3,
        "impact_mps": hit.impact_mps, "rebound_mps": hit.rebound_mps,
        "impact_generated_mj": hit.generated_j * 1e3, "pc_acted_ticks": tap.acted_ticks,
        "pc_saturated_ticks": tap.saturated_ticks})
    return row


SIZES = {TINY: ((1000.0,), (0.0,), 0, (SWEEP[3], SWEEP[5]), False),
         QUICK: ((1000.0, 500.0), (0.0, 0.5), 3, SWEEP, True),
         FULL: ((1000.0, 500.0), (0.0, 0.25, 0.5, 1.0), 4, SWEEP, True)}
"""Per run size: rates (Hz), wall dampings B (N s/m), bisections, K sweep, and whether every
preset is measured too."""


def preset_bounds(rates: Iterable[float], bisections: int) -> dict:
    """Per preset and rate, the controller's largest stable K (B = 0) measured now, beside
    the figure the config check uses (``haptic.passivity.MEASURED_CONTROL_NPM``), and whether
    the check's bound (``haptic.limits.controlled_bound_npm``) is stable: the check's table
    kept honest."""
    out: dict = {}
    for name, spec in PRESETS.items():
        per: dict = {}
        for rate in rates:
            row = max_stable(name, rate, "control", 0.0, SWEEP, bisections)
            table = MEASURED_CONTROL_NPM[name].get(rate)
            check = controlled_bound_npm(spec, rate)
            ok, _, _ = _stable(Trial(name, rate, "control", check, 0.0))
            per[f"{rate:g}_hz"] = {
                "colgate_npm": colgate_bound_npm(spec, 0.0, rate),
                "measured_npm": row["max_stable_npm"], "table_npm": table,
                "measured_over_table": row["max_stable_npm"] / table if table else None,
                "check_npm": check, "check_stable": ok,
                "transparency": row.get("transparency")}
        out[name] = per
    out["all_check_bounds_stable"] = all(
        r["check_stable"] for per in out.values() if isinstance(per, dict)
        for r in per.values())
    return out


DELTA = "falcon-like"
"""The delta double the Z-width is measured through (``sim_device.delta_physics``)."""


def delta_zwidth(rates: Iterable[float], sweep: Iterable[float], bisections: int,
                 linkage: str = DELTA) -> dict:
    """The Z-width through the delta double ``linkage`` (``bench.delta_rig.DeltaRig``: the
    god-object's force through ``J^T`` to the joints' torques, the double's encoder angles
    through the forward kinematics back to the loop), controller off and on, B = 0, per
    rate, beside Colgate's bound for the handle's damping along the wall's normal at the
    wall: ``b_x = b_joint / |J^T e_x|^2`` (viscous joint friction seen at the handle with the
    other directions free, ``kinematics.workspace.handle_damping_nspm``)."""
    wall_m = K_S * float(flat_wall().bounds_mps[0])
    damping, mass = handle_figures(linkage, (wall_m, 0.0, 0.0), (1.0, 0.0, 0.0))
    spec, ws = delta_spec(linkage, 1000.0)
    out: dict = {
        "linkage": linkage, "handle_damping_nspm": damping, "handle_mass_kg": mass,
        "observer_damping_nspm": spec.physical_damping_nspm,
        "max_damping_nspm": spec.max_damping_nspm, "peak_force_n": spec.max_force_n,
        "workspace_radius_m": ws.radius_m, "drive": dataclasses.asdict(DRIVES[linkage]),
        "setup": "gravity and Coulomb friction off; the loop in 3-D (the wall along x the "
                 "only stiffness); the master's observer given the derived spec's damping "
                 "(the worst direction at the worst pose); Colgate's bound with the damping "
                 "along the wall's normal at the wall"}
    for rate in rates:
        per: dict = {"colgate_npm": colgate_bound_npm(device_spec("", linkage, rate), 0.0,
                                                      rate)}
        for mode in ("off", "control"):
            per[mode] = max_stable("", rate, mode, 0.0, sweep, bisections, linkage)
        per["off_over_colgate"] = per["off"]["max_stable_x"]
        per["control_over_colgate"] = per["control"]["max_stable_x"]
        out[f"{rate:g}_hz"] = per
    first = out[f"{next(iter(rates)):g}_hz"]
    out["meets_target"] = bool(first["control_over_colgate"] >= 3.0
                               and first["control"].get("transparency", 0.0) >= 0.9)
    return out


def zwidth_benchmark(quick: bool, preset: str = "touch") -> dict:
    """``zwidth``: per rate and passivity mode, the largest stable K for each B beside
    Colgate's bound, with the transparency there."""
    rates, dampings, bisections, sweep, presets = SIZES[size(quick)]
    spec = PRESETS[preset]
    out: dict = {"preset": preset, "physical_damping_nspm": spec.physical_damping_nspm,
                 "max_damping_nspm": spec.max_damping_nspm, "push_n": PUSH_N,
                 "criteria": {"max_amplitude_mm": MAX_AMPLITUDE_M * 1e3,
                              "max_generated_mj": MAX_GENERATED_J * 1e3,
                              "tap": f"{TAP_S * 1e3:g} ms, sized for a "
                                     f"{TAP_AMPLITUDE_M * 1e3:g} mm answer",
                              "impact_mps": IMPACT_MPS},
                 "sign": "energy absorbed by the device counts as positive"}
    for rate in rates:
        per_rate: dict = {"colgate_npm": colgate_bound_npm(spec, 0.0, rate)}
        for mode in ("off", "control"):
            per_rate[mode] = [max_stable(preset, rate, mode, b, sweep, bisections)
                              for b in dampings]
        zero = {m: per_rate[m][0] for m in ("off", "control")}
        per_rate["off_over_colgate"] = zero["off"]["max_stable_x"]
        per_rate["control_over_colgate"] = zero["control"]["max_stable_x"]
        per_rate["admittance"] = admittance_energy(rate)
        out[f"{rate:g}_hz"] = per_rate
    if presets:
        out["presets"] = preset_bounds(rates, bisections)
    out["delta"] = delta_zwidth(rates, sweep, bisections)
    first = out[f"{rates[0]:g}_hz"]
    ctrl = first["control"][0]
    out["meets_target"] = bool(abs(first["off_over_colgate"] - 1.0) <= 0.1
                               and first["control_over_colgate"] >= 3.0
                               and ctrl.get("transparency", 0.0) >= 0.9
                               and out["delta"]["meets_target"])
    return out


def zwidth_line(r: dict) -> str:
    """One line: per rate, off and control at B = 0 over Colgate's bound."""
    parts = []
    for key, per in r.items():
        if key.endswith("_hz"):
            c = per["control"][0]
            parts.append(f"{key.replace('_hz', ' Hz')}: off {per['off_over_colgate']:.2f}x, "
                         f"control {per['control_over_colgate']:.2f}x of Colgate "
                         f"({per['colgate_npm']:.0f} N/m), transparency "
                         f"{c.get('transparency', 0.0):.3f}")
    delta = r["delta"]
    parts.append(f"through the {delta['linkage']} delta: " + ", ".join(
        f"{key.replace('_hz', ' Hz')} off {per['off_over_colgate']:.2f}x, control "
        f"{per['control_over_colgate']:.2f}x of Colgate ({per['colgate_npm']:.0f} N/m)"
        for key, per in delta.items() if key.endswith("_hz"))
        + f" (b_x {delta['handle_damping_nspm']:.2f} N s/m, m_x "
          f"{delta['handle_mass_kg']:.3f} kg)")
    verdict = "met" if r["meets_target"] else "MISSED"
    line = f"{r['preset']}: " + "; ".join(parts) + f" -> {verdict}"
    presets = r.get("presets")
    if presets:
        line += ("; every preset's config-check bound stable: "
                 f"{'yes' if presets['all_check_bounds_stable'] else 'NO'}")
    return line
