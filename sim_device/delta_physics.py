"""The physics double of a delta (or any ``kinematics`` linkage): what the motor controller
doubles (ODrive, moteus) drive and read, beneath their wires.

**State**: the joint angles ``q`` (rad) and rates ``qdot`` (rad/s). **Dynamics** (the lumped
model of ``kinematics.linkage``)::

    M(q) qdot' = tau + J^T f_hand - dV/dq - m J^T (J' qdot) - b qdot - tau_c sign(qdot)
    M(q) = diag(I_links + I_rotor) + m J^T J

with ``tau`` the motor torques held over the step (a zero-order hold, as a motor controller
applies a torque command), ``f_hand`` the hand's force on the handle (a
``sim_device.hand`` model, evaluated every substep, or a force held over the step),
gravity through the potential ``V``, the velocity-product force ``m J^T (J' qdot)``, viscous
friction ``b`` and Coulomb friction ``tau_c`` at each joint (:class:`DriveParams`); the joint
limits are hard stops (perfectly inelastic).

**Integration, exactly between commands for the linear part** (as
``sim_device.joystick`` integrates its handle, docs/method.md "Passivity at the device port":
an Euler step would make a sampled wall look stable that is not): over each substep of at most
``max_substep_s`` the mass matrix is frozen at the substep's start and diagonalised,
``M = V diag(lambda) V^T``; with the same viscous ``b`` on every joint the modal rates
``z = V^T qdot`` obey ``lambda_k z_k' + b z_k = (V^T u)_k`` for the held generalised force
``u`` (everything above but the viscous term, evaluated at the substep's start), which
``sim_device.joystick.zoh_coefficients`` solves exactly. With a constant ``M`` (a direct
linkage) the result is the exact solution; for a delta the error is the change of ``M``,
gravity and the velocity product over one substep (second order in the substep).

Coulomb friction never reverses a joint within a substep: a joint whose rate would change sign
under it stops (its rate set to zero) and stays stuck while the other torques on it stay
within ``tau_c``.

**Outputs**: the encoder angles (quantised to ``counts_per_turn`` counts per joint turn), the
rates, and the truth for tests: ``q_rad``, ``qdot_radps``, the handle's ``position_m`` and
``velocity_mps`` (device frame), ``energy_j``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from ebsm.vec3 import Vec3
from firmware_iface.params import DeviceParams
from kinematics.delta import preset as delta_preset
from kinematics.linkage import GRAVITY_MPS2, Linkage, times, transpose_times
from sim_device.joystick import HandModel, zoh_coefficients

TWO_PI = 2.0 * math.pi


@dataclasses.dataclass(frozen=True)
class DriveParams:
    """One joint's motor as its joint sees it (after any gearing: a capstan of ratio ``N``
    multiplies the rotor's inertia and viscous friction by ``N^2``, its torque and encoder
    counts by ``N``)."""

    rotor_inertia_kgm2: float
    """The rotor's inertia reflected to the joint."""
    viscous_nmspr: float
    """N m s/rad, viscous friction at the joint (the same on every joint)."""
    coulomb_nm: float
    """N m, Coulomb friction at the joint."""
    counts_per_turn: int
    """Encoder counts per turn of the joint."""
    torque_limit_nm: float
    """N m, the most torque the motor gives at the joint."""

    def __post_init__(self) -> None:
        for name in ("rotor_inertia_kgm2", "viscous_nmspr", "coulomb_nm"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"drive {name} must be >= 0, got {value!r}")
        if not (isinstance(self.counts_per_turn, int) and self.counts_per_turn >= 1):
            raise ValueError(f"drive counts_per_turn must be an integer >= 1, got "
                             f"{self.counts_per_turn!r}")
        if not (math.isfinite(self.torque_limit_nm) and self.torque_limit_nm > 0.0):
            raise ValueError(f"drive torque_limit_nm must be > 0, got {self.torque_limit_nm!r}")


DRIVES: dict[str, DriveParams] = {
    "falcon-like": DriveParams(rotor_inertia_kgm2=6.0e-5, viscous_nmspr=0.00474,
                               coulomb_nm=0.004, counts_per_turn=126484, torque_limit_nm=0.62),
    "omega-like": DriveParams(rotor_inertia_kgm2=2.5e-4, viscous_nmspr=0.0271,
                              coulomb_nm=0.008, counts_per_turn=65536, torque_limit_nm=1.37),
}
"""Drive estimates for the geometry presets (``kinematics.delta.PRESETS``), as a builder's
motors on a motor controller would give them.

*falcon-like*: the Falcon's capstan ratio, 7.72 (libnifalcon's arm drum of 110 mm on a
14.25 mm motor shaft, ``FalconGeometry.h``), with the 14-bit magnetic encoder of the motor
controller (16384 counts per motor turn, as the moteus r4's AS5047P): ``16384 x 7.72 =
126484`` counts per arm turn, 3 um at the handle. (The Falcon's own encoder wheel has 320 slots,
9881 counts per arm turn read in quadrature; with it the Z-width is quantisation-limited.)
*Estimates*: the rotor (1e-6 kg m^2, a small motor, times ``7.72^2``), the viscous friction
(chosen so that the handle damping along x at the centre is 2 N s/m, SPEC §2's nominal figure
for the Falcon; 1.16 N s/m in the weakest direction there), the Coulomb friction (0.07 N at
the handle), and the torque limit (so that the derived peak force is about 8 N, SPEC §2's
Falcon figure).

*omega-like*: every figure an estimate: the encoder so that one count moves the handle less
than the omega.3's 0.01 mm resolution, the viscous friction for 3 N s/m along x at the centre
(SPEC §2's nominal figure for the omega; x is its weakest direction there), the torque limit
for a 12 N peak force (its datasheet)."""


class LinkagePhysics:
    """The joints, links and handle of one linkage driven by three motors (module docstring);
    :meth:`step` advances it by one command period."""

    def __init__(self, linkage: Linkage, drive: DriveParams, hand: HandModel | None = None,
                 gravity_mps2: float = GRAVITY_MPS2, max_substep_s: float = 2.5e-4,
                 q0_rad: Vec3 | None = None) -> None:
        if not (math.isfinite(max_substep_s) and max_substep_s > 0.0):
            raise ValueError(f"max_substep_s must be > 0, got {max_substep_s!r}")
        self.linkage = linkage
        self.drive = drive
        self.hand = hand
        self.gravity_mps2 = gravity_mps2
        self.max_substep_s = max_substep_s
        self.q_rad: Vec3 = linkage.centre_rad if q0_rad is None else tuple(q0_rad)
        self.qdot_radps: Vec3 = (0.0, 0.0, 0.0)
        self.torque_nm: Vec3 = (0.0, 0.0, 0.0)
        """The torques applied over the last step (N m, within the drive's limit)."""
        self.hand_force_n: Vec3 = (0.0, 0.0, 0.0)
        """The hand's force over the last substep (N, device frame)."""
        self.at_limit = False
        """True when a joint met its hard stop in the last step."""
        self.time_s = 0.0
        self._inertia = np.asarray(linkage.joint_inertia_kgm2) + drive.rotor_inertia_kgm2
        self._stuck = [False, False, False]
        self._holding = [False, False, False]
        self._rad_per_count = TWO_PI / drive.counts_per_turn

    # -- outputs ------------------------------------------------------------------------------

    @property
    def encoder_counts(self) -> tuple[int, int, int]:
        """Each joint's encoder reading (counts from the joint's zero)."""
        k = self.drive.counts_per_turn / TWO_PI
        return tuple(round(q * k) for q in self.q_rad)  # type: ignore[return-value]

    @property
    def sensed_q_rad(self) -> Vec3:
        """The joint angles as the encoders give them (rad, quantised)."""
        a = self._rad_per_count
        c0, c1, c2 = self.encoder_counts
        return (c0 * a, c1 * a, c2 * a)

    @property
    def position_m(self) -> Vec3:
        """The handle's true position (m, device frame)."""
        return self.linkage.forward(self.q_rad)

    @property
    def velocity_mps(self) -> Vec3:
        """The handle's true velocity (m/s, device frame)."""
        return times(self.linkage.jacobian(self.q_rad), self.qdot_radps)

    def mass_matrix(self, q_rad: Vec3 | None = None) -> np.ndarray:
        """``M(q)`` (kg m^2) at ``q_rad`` (now by default)."""
        J = np.asarray(self.linkage.jacobian(self.q_rad if q_rad is None else q_rad))
        return np.diag(self._inertia) + self.linkage.moving_mass_kg * (J.T @ J)

    @property
    def kinetic_energy_j(self) -> float:
        """J, ``qdot^T M qdot / 2``."""
        qd = np.asarray(self.qdot_radps)
        return 0.5 * float(qd @ self.mass_matrix() @ qd)

    @property
    def energy_j(self) -> float:
        """J, kinetic plus potential energy (zero at rest at the workspace centre)."""
        return self.kinetic_energy_j + self.linkage.potential_energy_j(self.q_rad,
                                                                       self.gravity_mps2)

    # -- the step -----------------------------------------------------------------------------

    def step(self, dt_s: float, joint_torques_nm: Sequence[float],
             hand_force_n: Sequence[float] | None = None) -> tuple[Vec3, Vec3]:
        """Advance by ``dt_s`` (s) with ``joint_torques_nm`` held (each within the drive's
        limit) and the hand's force: ``hand_force_n`` (N, device frame) held over the step
        when given, else the hand model's every substep (none: no hand); the encoder angles
        (rad) and the joint rates (rad/s) after it."""
        limit = self.drive.torque_limit_nm
        raw = tuple(float(t) for t in joint_torques_nm)
        if len(raw) != 3 or not all(math.isfinite(t) for t in raw):
            raise ValueError(f"joint torques must be three finite numbers, got {raw!r}")
        tau = tuple(max(-limit, min(limit, t)) for t in raw)
        self.torque_nm = tau  # type: ignore[assignment]
        held = None if hand_force_n is None else tuple(float(f) for f in hand_force_n)
        self.at_limit = False
        if dt_s > 0.0:
            n = max(1, math.ceil(dt_s / self.max_substep_s - 1e-9))
            h = dt_s / n
            for i in range(n):
                self._substep(h, tau, held, self.time_s + i * h)  # type: ignore[arg-type]
            self.time_s += dt_s
        return self.sensed_q_rad, self.qdot_radps

    def _hand(self, t_s: float, x: Vec3, J, qdot: Vec3,
              held: Vec3 | None) -> Vec3:
        """The hand's force this substep (N, device frame)."""
        if held is not None:
            return held
        if self.hand is None:
            return (0.0, 0.0, 0.0)
        v = times(J, qdot)
        f = self.hand.force(t_s, np.array(x), np.array(v))
        return (float(f[0]), float(f[1]), float(f[2]))

    def _substep(self, h: float, tau: Vec3, held: Vec3 | None, t_s: float) -> None:
        """One substep of ``h`` seconds (module docstring): the hand's force taken at its
        start and held, the mechanics' own nonlinear terms and mass matrix at its midpoint
        (predicted by a first pass from the start), the linear part exact."""
        q, qd = self.q_rad, self.qdot_radps
        x, J = self.linkage.forward_jacobian(q)
        f_hand = self._hand(t_s, x, J, qd, held)
        self.hand_force_n = f_hand
        drive = tuple(t + f for t, f in zip(tau, transpose_times(J, f_hand), strict=True))
        q1, qd1 = self._exact(h, q, qd, q, qd, drive, J)
        mid_q = tuple(0.5 * (a + float(b)) for a, b in zip(q, q1, strict=True))
        mid_qd = tuple(0.5 * (a + float(b)) for a, b in zip(qd, qd1, strict=True))
        J_mid = self.linkage.jacobian(mid_q)
        drive = tuple(t + f for t, f in zip(tau, transpose_times(J_mid, f_hand), strict=True))
        q1, qd1 = self._exact(h, q, qd, mid_q, mid_qd, drive, J_mid)
        self._settle(q, qd, q1, qd1)
        self._stops(q1, qd1)
        self.q_rad = (float(q1[0]), float(q1[1]), float(q1[2]))
        self.qdot_radps = (float(qd1[0]), float(qd1[1]), float(qd1[2]))

    def _exact(self, h: float, q: Vec3, qd: Vec3, at_q: Vec3, at_qd: Vec3, drive: Vec3,
               J) -> tuple[np.ndarray, np.ndarray]:
        """``(q, qdot)`` after ``h`` from ``(q, qd)``: ``M`` and the held generalised force
        (``drive``, the motors' and the hand's, plus gravity, the velocity product and
        Coulomb friction) taken at ``(at_q, at_qd)`` with Jacobian ``J``, the modal
        mass-damper solved exactly (module docstring)."""
        lk = self.linkage
        m = lk.moving_mass_kg
        g = self.gravity_mps2
        grav = lk.gravity_torques(at_q, g) if g else (0.0, 0.0, 0.0)
        vp = transpose_times(J, lk.velocity_product(at_q, at_qd)) if m > 0.0 else (0.0,) * 3
        u = self._coulomb(np.array([drive[i] - grav[i] - m * vp[i] for i in range(3)]), qd)
        Jm = np.asarray(J)
        lam, V = np.linalg.eigh(np.diag(self._inertia) + m * (Jm.T @ Jm))
        z, uz = V.T @ np.asarray(qd), V.T @ u
        z1, dy = np.empty(3), np.empty(3)
        b = self.drive.viscous_nmspr
        for k in range(3):
            keep_v, v_per_n, x_per_v, x_per_n = zoh_coefficients(float(lam[k]), b, h)
            z1[k] = keep_v * z[k] + v_per_n * uz[k]
            dy[k] = x_per_v * z[k] + x_per_n * uz[k]
        return np.asarray(q) + V @ dy, V @ z1

    def _coulomb(self, u: np.ndarray, qd: Vec3) -> np.ndarray:
        """``u`` with each joint's Coulomb friction: against its motion, or, for a joint at
        rest, whatever within ``tau_c`` holds it still (it is then stuck: :meth:`_settle`)."""
        tc = self.drive.coulomb_nm
        self._holding = [False, False, False]
        if tc <= 0.0:
            return u
        out = u.copy()
        for i in range(3):
            if self._stuck[i] or qd[i] == 0.0:
                if abs(u[i]) <= tc:
                    out[i] = 0.0
                    self._holding[i] = True
                else:
                    out[i] = u[i] - math.copysign(tc, u[i])
            else:
                out[i] = u[i] - math.copysign(tc, qd[i])
        return out

    def _settle(self, q0: Vec3, qd0: Vec3, q1: np.ndarray, qd1: np.ndarray) -> None:
        """Keep a joint that friction holds where it was, and stop one that friction would
        otherwise reverse within the substep."""
        if self.drive.coulomb_nm <= 0.0:
            return
        for i in range(3):
            reversed_ = qd0[i] != 0.0 and qd0[i] * qd1[i] < 0.0 and not self._stuck[i]
            if self._holding[i]:
                q1[i] = q0[i]
            self._stuck[i] = self._holding[i] or reversed_
            if self._stuck[i]:
                qd1[i] = 0.0

    def _stops(self, q1: np.ndarray, qd1: np.ndarray) -> None:
        """The joint limits as hard stops: a joint beyond one is put on it, its rate into it
        removed."""
        for i, (lo, hi) in enumerate(self.linkage.joint_limits_rad):
            if q1[i] < lo:
                q1[i] = lo
                qd1[i] = max(0.0, qd1[i])
                self.at_limit = True
            elif q1[i] > hi:
                q1[i] = hi
                qd1[i] = min(0.0, qd1[i])
                self.at_limit = True


def delta_double(name: str, hand: HandModel | None = None, **kwargs: object) -> LinkagePhysics:
    """The physics double of a delta geometry preset with its drive estimates (``DRIVES``)."""
    if name not in DRIVES:
        raise ValueError(f"delta double preset must be one of {', '.join(DRIVES)}, got {name!r}")
    return LinkagePhysics(delta_preset(name), DRIVES[name], hand, **kwargs)  # type: ignore[arg-type]


def physics_from_params(device: DeviceParams, hand: HandModel | None = None,
                        max_substep_s: float = 2.5e-4,
                        gravity_mps2: float = GRAVITY_MPS2) -> LinkagePhysics:
    """The physics double of a ``[device]`` of joint controllers: its linkage
    (``firmware_iface.joint_config.linkage_from_params``) driven by its motors as the joints
    see them through the gear (``rotor_inertia``, ``joint_damping``, ``joint_friction``,
    ``encoder_cpr``, ``motor_torque_limit``), under ``gravity_mps2`` (the linkage's masses), at
    rest at the workspace centre."""
    from firmware_iface.joint_config import linkage_from_params

    gear = device.gear_ratio
    drive = DriveParams(rotor_inertia_kgm2=device.rotor_inertia * gear * gear,
                        viscous_nmspr=device.joint_damping, coulomb_nm=device.joint_friction,
                        counts_per_turn=max(1, round(device.encoder_cpr * gear)),
                        torque_limit_nm=device.motor_torque_limit * gear)
    return LinkagePhysics(linkage_from_params(device), drive, hand, gravity_mps2,
                          max_substep_s=max_substep_s)
