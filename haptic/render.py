"""Rendering the E-DKB on the joystick: admittance (Eq. 30) and god-object impedance (SPEC §2).

Both renderers are clock-free state machines with one interface: :meth:`Renderer.step` takes
the device's handle position and sensed force (metres, newtons, device frame) and the latest
boundary, once per tick, and gives the device command and the set point. The set point always
comes from ``ebsm.modulation`` (one source of truth for the math): admittance sends
``xi_ref / k_s = v*(xi / k_s)``, impedance ``p / k_s = v*(xi / k_s)``. Vectors are 3-tuples of
plain floats (``ebsm.vec3``): this is the 1 kHz path.

Real-time section: every ``reset``, ``tare`` and ``step`` here runs inside the loop's tick
(``HapticLoop._tick``); none may block, log or allocate beyond its tuples. Each renderer owns
its projection's warm start (``hint``, the active rows of its last tick).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import NamedTuple

from ebsm.boundary import Boundary
from ebsm.modulation import Modulated, modulate_floats
from ebsm.vec3 import ZERO, Vec3, clamp_norm, planar
from firmware_iface.can_protocol import MODE_FORCE, MODE_IDLE, MODE_POSITION, Mode
from firmware_iface.params import DeviceSpec
from haptic.engage import Engage
from haptic.filters import LowPass, deadband, slew
from haptic.limits import force_limit_n
from haptic.params import HapticParams
from haptic.passivity import PortObserver

VELOCITY_CUTOFF_HZ = 100.0
_FORCE, _IDLE, _POSITION = MODE_FORCE, MODE_IDLE, MODE_POSITION


class Gains(NamedTuple):
    """The live tunables of one tick (ramped by the loop)."""

    k_s: float
    stiffness: float
    damping: float


class Rendered(NamedTuple):
    """One tick's output: the device command, the set point and what the console shows.

    ``handle_m`` is the virtual handle ``xi`` (admittance) or the device position (impedance),
    ``proxy_m`` the point on the boundary ``P_R(xi)``, ``force_n`` the hand's force (admittance)
    or the commanded force (impedance), ``penetration_m`` how far the handle is beyond the
    boundary. Vectors are 3-tuples (m, m/s, N).
    """

    mode: Mode
    command: Vec3
    setpoint_mps: Vec3
    v_ref_mps: Vec3
    handle_m: Vec3
    proxy_m: Vec3
    force_n: Vec3
    penetration_m: float
    gain: float
    modulation: Modulated


class Renderer(ABC):
    """What both renderings share: the device's limits, the safe engage and the projection's
    warm start (the active rows of the last tick, tried first at the next)."""

    def __init__(self, haptic: HapticParams, spec: DeviceSpec, dims: int = 3) -> None:
        self.params = haptic
        self.spec = spec
        self.dims = dims
        self.dt_s = 1.0 / haptic.rate_hz
        self.engage = Engage(haptic.engage_ramp_s)
        self.hint: tuple[int, ...] = ()
        self.passivity: PortObserver | None = None
        """The port's passivity observer and controller (impedance with ``passivity`` on)."""

    @abstractmethod
    def reset(self, handle_m: Vec3) -> None:
        """Restart from the device's handle position with forces off (engage again)."""

    def tare(self, raw_force_n: Vec3) -> bool:
        """Take ``raw_force_n`` as the force sensor's zero; False when this rendering reads
        no force (impedance), so there is nothing to zero."""
        return False

    @abstractmethod
    def step(self, handle_m: Vec3, force_n: Vec3, boundary: Boundary, gains: Gains) -> Rendered:
        """One tick: the device's handle position and sensed force in, a command out."""

    def _modulate(self, v_ref: Vec3, boundary: Boundary) -> tuple[Vec3, Modulated]:
        """The set point of ``v_ref`` (planar for a 2-D vehicle) and its modulation."""
        mod = modulate_floats(v_ref, boundary, self.hint)
        self.hint = mod.active
        v = mod.v_star
        return ((v[0], v[1], 0.0) if self.dims == 2 else v), mod


class AdmittanceRenderer(Renderer):
    """Force in, position out (Sect. 4, Eq. 30).

    The pilot's force ``f_h`` (low-pass, tare, deadband) drives virtual dynamics
    ``M_v xi'' = f_h - B_v xi' - K_c xi`` (semi-implicit Euler). The device is sent
    ``xi_ref = P_R(xi)``; when clamped the virtual handle is put on the boundary and its outward
    velocity removed (no wind-up). The position controller engages once the hand's force has
    stayed below 0.2 N (nobody is pushing), from where the handle is, then the command ramps
    to ``xi_ref``: a handle held beyond the boundary at start is brought back gently.
    """

    def __init__(self, haptic: HapticParams, spec: DeviceSpec, dims: int = 3) -> None:
        super().__init__(haptic, spec, dims)
        self.filter = LowPass(haptic.force_cutoff_hz, self.dt_s)
        self._virtual = (haptic.virtual_mass, haptic.virtual_damping, haptic.centering)
        self._slew_step = haptic.position_slew * self.dt_s
        self.tare_n: Vec3 = ZERO
        self.xi: Vec3 = ZERO
        self.xi_dot: Vec3 = ZERO
        self.command: Vec3 = ZERO

    def tare(self, raw_force_n: Vec3) -> bool:
        """Take the current reading as zero force (at start and on request)."""
        self.tare_n = raw_force_n
        self.filter.reset()
        return True

    def reset(self, handle_m: Vec3) -> None:
        self.xi = planar(handle_m, self.dims)
        self.xi_dot = ZERO
        self.command = handle_m
        self.filter.reset()
        self.engage.reset()

    def step(self, handle_m: Vec3, force_n: Vec3, boundary: Boundary, gains: Gains) -> Rendered:
        """The class docstring's steps, on plain floats in the order of the vector helpers'
        own arithmetic (the tick's hot path: a call costs more than its flops)."""
        f_h = self._hand_force(force_n)
        dt = self.dt_s
        if self.engage.gain <= 0.0:
            xi = (handle_m[0], handle_m[1], 0.0) if self.dims == 2 else handle_m
            xi_dot = ZERO
        else:
            (d0, d1, d2), (x0, x1, x2) = self.xi_dot, self.xi
            m, b, k = self._virtual
            a0, a1, a2 = ((f_h[0] - b * d0 - k * x0) / m, (f_h[1] - b * d1 - k * x1) / m,
                          (f_h[2] - b * d2 - k * x2) / m)
            xi_dot = (d0 + a0 * dt, d1 + a1 * dt, 0.0 if self.dims == 2 else d2 + a2 * dt)
            xi = (x0 + xi_dot[0] * dt, x1 + xi_dot[1] * dt, x2 + xi_dot[2] * dt)
        xi = clamp_norm(xi, self.spec.workspace_radius_m)
        k_s = gains.k_s
        ik = 1.0 / k_s
        v_ref = (xi[0] * ik, xi[1] * ik, xi[2] * ik)
        setpoint, mod = self._modulate(v_ref, boundary)
        xi_ref = (setpoint[0] * k_s, setpoint[1] * k_s, setpoint[2] * k_s)
        o0, o1, o2 = xi[0] - xi_ref[0], xi[1] - xi_ref[1], xi[2] - xi_ref[2]
        depth = math.sqrt(o0 * o0 + o1 * o1 + o2 * o2)
        if depth > self.params.proxy_epsilon:
            k = 1.0 / depth
            n0, n1, n2 = o0 * k, o1 * k, o2 * k
            out = max(0.0, xi_dot[0] * n0 + xi_dot[1] * n1 + xi_dot[2] * n2)
            xi_dot = (xi_dot[0] - n0 * out, xi_dot[1] - n1 * out, xi_dot[2] - n2 * out)
            xi = xi_ref
        self.xi, self.xi_dot = xi, xi_dot
        gain = self.engage.update(math.sqrt(f_h[0] * f_h[0] + f_h[1] * f_h[1]
                                            + f_h[2] * f_h[2]), dt)
        if gain <= 0.0:
            self.command = handle_m
            mode = _IDLE
        else:
            h0, h1, h2 = handle_m
            target = (h0 + (xi_ref[0] - h0) * gain, h1 + (xi_ref[1] - h1) * gain,
                      h2 + (xi_ref[2] - h2) * gain)
            self.command = slew(self.command, target, self._slew_step)
            mode = _POSITION
        return Rendered(mode, self.command, setpoint, v_ref, xi, xi_ref, f_h, depth, gain, mod)

    def _hand_force(self, force_n: Vec3) -> Vec3:
        """The pilot's force: the reading less the tare, low-passed, past the deadband."""
        t0, t1, t2 = self.tare_n
        raw = (force_n[0] - t0, force_n[1] - t1, force_n[2] - t2)
        return deadband(self.filter(raw), self.params.deadband)


class GodObjectRenderer(Renderer):
    """Position in, force out (Zilles and Salisbury 1995).

    The proxy is ``p = P_R(xi)``, on the boundary surface for both shapes (at most three
    active planes in 3-D for halfspace; the exact projection of a convex region cannot pop
    through). The force ``K (p - xi) - B v_n`` damps only along the surface normal and only in
    contact (beyond ``proxy_epsilon``), plus the centering spring; the spring itself has no
    dead zone, since a force that jumps by ``K proxy_epsilon`` at contact, sampled, creates
    energy at every crossing (a 9500 N/m wall chattered on it). The force is clamped by
    scaling to the force limit and slew-limited beyond what the handle's own motion explains
    (``(K + K_c) |dxi| + B |dv|`` per tick), so that a scan update never jolts the hand while
    the wall follows the hand without lag: a lagging spring creates energy, and a stiff wall
    entered fast would throw the hand out (docs/method.md). With ``[haptic] passivity`` on, a
    :class:`~haptic.passivity.PortObserver` books the energy at the device port and (in
    ``"control"``) adds its dissipating damping after the slew limit, within the force limit.
    """

    def __init__(self, haptic: HapticParams, spec: DeviceSpec, dims: int = 3) -> None:
        super().__init__(haptic, spec, dims)
        self.velocity = LowPass(VELOCITY_CUTOFF_HZ, self.dt_s)
        self.previous: Vec3 | None = None
        self.force: Vec3 = ZERO
        self.boundary: Boundary | None = None
        """The boundary rendered at the last tick (a new one is a move of the felt wall)."""
        self.limit_n = force_limit_n(haptic, spec)
        self._inv_dt = 1.0 / self.dt_s
        self._slew_step = haptic.force_slew * self.dt_s
        self._centering = haptic.centering
        self._epsilon = haptic.proxy_epsilon
        if haptic.passivity != "off":
            self.passivity = PortObserver(haptic.passivity, spec, haptic.rate_hz)

    def reset(self, handle_m: Vec3) -> None:
        self.previous = handle_m
        self.velocity.reset(ZERO)
        self.force = ZERO
        self.boundary = None
        self.engage.reset()
        if self.passivity is not None:
            self.passivity.reset()

    def step(self, handle_m: Vec3, force_n: Vec3, boundary: Boundary, gains: Gains) -> Rendered:
        """The wall's force from the handle's motion and the proxy (the class docstring),
        then :meth:`_command`. Written out on plain floats, in the order of the vector
        helpers' own arithmetic (the tick's hot path: a call costs more than its flops)."""
        x0, x1, x2 = handle_m
        prev = self.previous
        if prev is None:
            m0 = m1 = m2 = 0.0
        else:
            m0, m1, m2 = x0 - prev[0], x1 - prev[1], x2 - prev[2]
        lp = self.velocity
        prev_vel = lp.value
        inv = self._inv_dt
        s0, s1, s2 = m0 * inv, m1 * inv, m2 * inv
        if lp.primed:
            a = lp.alpha
            u0, u1, u2 = prev_vel
            vel = (u0 + a * (s0 - u0), u1 + a * (s1 - u1), u2 + a * (s2 - u2))
        else:
            vel = (s0, s1, s2)
            lp.primed = True
        lp.value = vel
        self.previous = handle_m
        k_s, stiffness, damping = gains
        ik = 1.0 / k_s
        v_ref = (x0 * ik, x1 * ik, x2 * ik)
        setpoint, mod = self._modulate(v_ref, boundary)
        proxy = (setpoint[0] * k_s, setpoint[1] * k_s, setpoint[2] * k_s)
        d0, d1, d2 = proxy[0] - x0, proxy[1] - x1, proxy[2] - x2
        depth = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        c = -self._centering
        f0, f1, f2 = x0 * c + d0 * stiffness, x1 * c + d1 * stiffness, x2 * c + d2 * stiffness
        contact = depth > self._epsilon
        if contact:
            k = -1.0 / depth
            n0, n1, n2 = d0 * k, d1 * k, d2 * k
            along = damping * (vel[0] * n0 + vel[1] * n1 + vel[2] * n2)
            f0, f1, f2 = f0 - n0 * along, f1 - n1 * along, f2 - n2 * along
        else:
            proxy = handle_m
            depth = 0.0
        if self.dims == 2:
            f2 = -stiffness * x2
        command, gain, target = self._command(f0, f1, f2, (m0, m1, m2), vel, prev_vel,
                                              stiffness + self._centering, damping)
        obs = self.passivity
        if obs is not None:  # books the last interval against the continuous force, damps
            moved = (m0, m1, m2)
            obs.book_wall((d0, d1, d2) if contact else ZERO, stiffness * gain, moved,
                          boundary is not self.boundary and self.boundary is not None)
            command = obs.step(moved, target, contact, command, gain > 0.0, self.limit_n,
                               stiffness)
        self.boundary = boundary
        mode = _FORCE if gain > 0.0 else _IDLE
        return Rendered(mode, command, setpoint, v_ref, handle_m, proxy, command, depth, gain,
                        mod)

    def _command(self, f0: float, f1: float, f2: float, moved: Vec3, vel: Vec3,
                 prev_vel: Vec3, spring: float, damping: float) -> tuple[Vec3, float, Vec3]:
        """The force ``(f0, f1, f2)`` clamped to the limit, the engage gain on it (the
        target, clamped again), and the force sent: the last one slewed toward the target by
        at most ``force_slew dt`` plus what the handle's own motion explains (``spring
        |moved| + damping |vel - prev_vel|``, only worked out when the step is larger than
        the first term), clamped; (sent, gain, target)."""
        limit = self.limit_n
        n = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
        if n > limit:
            r = limit / n
            f0, f1, f2 = f0 * r, f1 * r, f2 * r
            n = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
        gain = self.engage.update(n, self.dt_s)
        t0, t1, t2 = f0 * gain, f1 * gain, f2 * gain
        n = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
        if n > limit:
            r = limit / n
            t0, t1, t2 = t0 * r, t1 * r, t2 * r
        g0, g1, g2 = self.force
        e0, e1, e2 = t0 - g0, t1 - g1, t2 - g2
        n = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        if n > self._slew_step:
            m0, m1, m2 = moved
            u0, u1, u2 = vel[0] - prev_vel[0], vel[1] - prev_vel[1], vel[2] - prev_vel[2]
            step = self._slew_step + (spring * math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
                                      + damping * math.sqrt(u0 * u0 + u1 * u1 + u2 * u2))
            if n > step:
                r = step / n
                e0, e1, e2 = e0 * r, e1 * r, e2 * r
        g0, g1, g2 = g0 + e0, g1 + e1, g2 + e2
        n = math.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
        if n > limit:
            r = limit / n
            g0, g1, g2 = g0 * r, g1 * r, g2 * r
        self.force = (g0, g1, g2)
        return self.force, gain, (t0, t1, t2)


RENDERERS: dict[str, type[Renderer]] = {"admittance": AdmittanceRenderer,
                                        "impedance": GodObjectRenderer}
"""The renderer of each ``[haptic] mode``."""
