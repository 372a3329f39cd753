"""Rendering the E-DKB on the joystick: admittance (Eq. 30) and god-object impedance (SPEC §2).

Both renderers are clock-free state machines stepped once per tick with ``dt_s``; the loop
feeds them device readings and the latest boundary. The set point always comes from
``ebsm.modulation`` (one source of truth for the math): admittance sends
``xi_ref / k_s = v*(xi / k_s)``, impedance ``p / k_s = v*(xi / k_s)``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ebsm.boundary import Boundary
from ebsm.modulation import Modulation, modulate
from firmware_iface.can_protocol import Mode
from firmware_iface.params import DeviceSpec
from haptic.engage import Engage
from haptic.filters import LowPass, clamp_norm, deadband, slew
from haptic.limits import force_limit_n
from haptic.params import HapticParams

ZERO3 = np.zeros(3)
VELOCITY_CUTOFF_HZ = 100.0


@dataclasses.dataclass(frozen=True, slots=True)
class Gains:
    """The live tunables of one tick (ramped by the loop)."""

    k_s: float
    stiffness: float
    damping: float


@dataclasses.dataclass(frozen=True, slots=True)
class Rendered:
    """One tick's output: the device command, the set point and what the console shows.

    ``handle_m`` is the virtual handle ``xi`` (admittance) or the device position (impedance),
    ``proxy_m`` the point on the boundary ``P_R(xi)``, ``force_n`` the hand's force (admittance)
    or the commanded force (impedance), ``penetration_m`` how far the handle is beyond the
    boundary.
    """

    mode: Mode
    command: np.ndarray
    setpoint_mps: np.ndarray
    v_ref_mps: np.ndarray
    handle_m: np.ndarray
    proxy_m: np.ndarray
    force_n: np.ndarray
    penetration_m: float
    gain: float
    modulation: Modulation


def _planar(v: np.ndarray, dims: int) -> np.ndarray:
    """``v`` with z zeroed for a 2-D vehicle."""
    if dims == 2:
        v = v.copy()
        v[2] = 0.0
    return v


class AdmittanceRenderer:
    """Force in, position out (Sect. 4, Eq. 30).

    The pilot's force ``f_h`` (low-pass, tare, deadband) drives virtual dynamics
    ``M_v xi'' = f_h - B_v xi' - K_c xi`` (semi-implicit Euler). The device is sent
    ``xi_ref = P_R(xi)``; when clamped the virtual handle is put on the boundary and its outward
    velocity removed (no wind-up). The position controller engages once the hand's force has
    stayed below 0.2 N (nobody is pushing), from where the handle is, then the command ramps
    to ``xi_ref``: a handle held beyond the boundary at start is brought back gently.
    """

    def __init__(self, haptic: HapticParams, spec: DeviceSpec, dims: int = 3) -> None:
        self.params = haptic
        self.spec = spec
        self.dims = dims
        self.dt_s = 1.0 / haptic.rate_hz
        self.engage = Engage(haptic.engage_ramp_s)
        self.filter = LowPass(haptic.force_cutoff_hz, self.dt_s)
        self.tare_n = np.zeros(3)
        self.xi = np.zeros(3)
        self.xi_dot = np.zeros(3)
        self.command = np.zeros(3)
        self.hint: tuple[int, ...] = ()
        """The active rows of the last projection: tried first at the next tick."""

    def tare(self, raw_force_n: np.ndarray) -> None:
        """Take the current reading as zero force (at start and on request)."""
        self.tare_n = np.array(raw_force_n, dtype=float)
        self.filter.reset()

    def reset(self, handle_m: np.ndarray) -> None:
        """Restart from the device's handle position with forces off (engage again)."""
        self.xi = _planar(np.array(handle_m, dtype=float), self.dims)
        self.xi_dot = np.zeros(3)
        self.command = np.array(handle_m, dtype=float)
        self.filter.reset()
        self.engage.reset()

    def step(
        self, handle_m: np.ndarray, raw_force_n: np.ndarray, boundary: Boundary, gains: Gains
    ) -> Rendered:
        """One tick: handle position and force readings in, position command out."""
        p = self.params
        dt = self.dt_s
        f_h = deadband(self.filter(raw_force_n - self.tare_n), p.deadband)
        if self.engage.gain <= 0.0:
            self.xi = _planar(np.array(handle_m, dtype=float), self.dims)
            self.xi_dot = np.zeros(3)
        else:
            acc = (f_h - p.virtual_damping * self.xi_dot - p.centering * self.xi) / p.virtual_mass
            self.xi_dot = _planar(self.xi_dot + dt * acc, self.dims)
            self.xi = self.xi + dt * self.xi_dot
        self.xi = clamp_norm(self.xi, self.spec.workspace_radius_m)
        v_ref = self.xi / gains.k_s
        mod = modulate(v_ref, boundary, self.hint)
        self.hint = mod.active
        setpoint = _planar(mod.v_star, self.dims)
        xi_ref = gains.k_s * setpoint
        out = self.xi - xi_ref
        depth = math.sqrt(float(out @ out))
        if depth > p.proxy_epsilon:
            n = out / depth
            self.xi_dot = self.xi_dot - max(0.0, float(self.xi_dot @ n)) * n
            self.xi = xi_ref.copy()
        handle = np.array(handle_m, dtype=float)
        gain = self.engage.update(math.sqrt(float(f_h @ f_h)), dt)
        target = handle + gain * (xi_ref - handle)
        self.command = slew(self.command, target, p.position_slew * dt)
        mode = Mode.POSITION if gain > 0.0 else Mode.IDLE
        if gain <= 0.0:
            self.command = handle.copy()
        return Rendered(
            mode,
            self.command.copy(),
            setpoint,
            v_ref,
            self.xi.copy(),
            xi_ref,
            f_h,
            depth,
            gain,
            mod,
        )


class GodObjectRenderer:
    """Position in, force out (Zilles and Salisbury 1995).

    The proxy is ``p = P_R(xi)``, on the boundary surface for both shapes (at most three
    active planes in 3-D for halfspace; the exact projection of a convex region cannot pop
    through). The force ``K (p - xi) - B v_n`` damps only along the surface normal and only in
    contact, plus the centering spring; it is clamped by scaling to the force limit and
    slew-limited so that a scan update never jolts the hand.
    """

    def __init__(self, haptic: HapticParams, spec: DeviceSpec, dims: int = 3) -> None:
        self.params = haptic
        self.spec = spec
        self.dims = dims
        self.dt_s = 1.0 / haptic.rate_hz
        self.engage = Engage(haptic.engage_ramp_s)
        self.velocity = LowPass(VELOCITY_CUTOFF_HZ, self.dt_s)
        self.previous: np.ndarray | None = None
        self.force = np.zeros(3)
        self.limit_n = force_limit_n(haptic, spec)
        self.hint: tuple[int, ...] = ()
        """The active rows of the last projection: tried first at the next tick."""

    def reset(self, handle_m: np.ndarray) -> None:
        """Restart with forces off (engage again)."""
        self.previous = np.array(handle_m, dtype=float)
        self.velocity.reset(np.zeros(3))
        self.force = np.zeros(3)
        self.engage.reset()

    def step(self, handle_m: np.ndarray, boundary: Boundary, gains: Gains) -> Rendered:
        """One tick: handle position in, force command out."""
        p = self.params
        dt = self.dt_s
        xi = np.array(handle_m, dtype=float)
        prev = xi if self.previous is None else self.previous
        vel = self.velocity((xi - prev) / dt)
        self.previous = xi
        v_ref = xi / gains.k_s
        mod = modulate(v_ref, boundary, self.hint)
        self.hint = mod.active
        setpoint = _planar(mod.v_star, self.dims)
        proxy = gains.k_s * setpoint
        d = proxy - xi
        depth = math.sqrt(float(d @ d))
        force = -p.centering * xi
        if depth > p.proxy_epsilon:
            n = -d / depth
            force = force + gains.stiffness * d - gains.damping * float(vel @ n) * n
        else:
            proxy = xi.copy()
            depth = 0.0
        if self.dims == 2:
            force[2] = -gains.stiffness * xi[2]
        force = clamp_norm(force, self.limit_n)
        gain = self.engage.update(math.sqrt(float(force @ force)), dt)
        target = clamp_norm(gain * force, self.limit_n)
        self.force = clamp_norm(slew(self.force, target, p.force_slew * dt), self.limit_n)
        mode = Mode.FORCE if gain > 0.0 else Mode.IDLE
        return Rendered(
            mode, self.force.copy(), setpoint, v_ref, xi, proxy, self.force.copy(), depth, gain, mod
        )
