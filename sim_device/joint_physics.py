"""The mechanics beneath the simulated joint controllers: independent rotors through a linkage,
with the hand on the handle (SPEC §11; until the delta's physics double, issue 28 part A).

Each joint is a rotor of inertia ``I_i = rotor gear² + m r_i²`` (the rotor reflected through the
gear and the handle's mass ``m`` through a direct linkage's radius) with viscous friction ``b_i``
(N m s/rad at the joint), driven by its motor's torque times the gear and by the hand's force
through ``J^T``. Over each substep the torques are held (zero-order hold, as a motor driver
holds its command) and every joint is integrated exactly (``sim_device.joystick.
zoh_coefficients``), so the double adds no phase of its own; a joint at its limit stops there.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Protocol

import numpy as np

from firmware_iface.linkage import DirectLinkage
from sim_device.joystick import HandModel, zoh_coefficients

TorqueLaw = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""Motor torques (N m) from joint angles and velocities: the controllers, run every substep."""


class RotorJoints:
    """Three rotors behind a direct linkage with a hand on the handle: ``q_rad``,
    ``qd_radps`` (the joints), ``position_m``, ``velocity_mps`` (the handle), ``hand_force_n``.
    """

    def __init__(
        self,
        linkage: DirectLinkage,
        rotor_inertia_kgm2: float,
        gear: float,
        signs: np.ndarray,
        joint_damping_nmsprad: float,
        handle_mass_kg: float,
        hand: HandModel | None = None,
        max_substep_s: float = 0.0005,
    ) -> None:
        self.linkage = linkage
        self.gear = gear
        self.signs = np.asarray(signs, dtype=float)
        r = linkage.radius_m
        self.inertia = rotor_inertia_kgm2 * gear * gear + handle_mass_kg * r * r
        self.damping = np.full(3, float(joint_damping_nmsprad))
        self.hand = hand
        self.max_substep_s = max_substep_s
        self.q_rad = np.zeros(3)
        self.qd_radps = np.zeros(3)
        self.hand_force_n = np.zeros(3)
        self.motor_torque_nm = np.zeros(3)
        self.at_limit = False
        self._limits = linkage.joint_limits_rad
        self._cache: tuple[float, tuple[np.ndarray, ...]] | None = None

    @property
    def position_m(self) -> np.ndarray:
        """The handle position (m)."""
        return self.linkage.forward(self.q_rad)

    @property
    def velocity_mps(self) -> np.ndarray:
        """The handle velocity (m/s)."""
        return self.linkage.jacobian(self.q_rad) @ self.qd_radps

    @property
    def motor_rad(self) -> np.ndarray:
        """Each motor's angle (rad): the joint's times the gear, in the motor's direction."""
        return self.q_rad * self.gear * self.signs

    @property
    def motor_radps(self) -> np.ndarray:
        """Each motor's velocity (rad/s)."""
        return self.qd_radps * self.gear * self.signs

    def step(self, dt_s: float, t_s: float, torque_law: TorqueLaw) -> None:
        """Advance ``dt_s`` seconds from time ``t_s`` (for the hand), the motor torques from
        ``torque_law(motor angles, motor velocities)`` held over each substep."""
        if dt_s <= 0.0:
            return
        n = max(1, math.ceil(dt_s / self.max_substep_s - 1e-9))
        h = dt_s / n
        keep, per_tau, q_per_qd, q_per_tau = self._zoh(h)
        q, qd = self.q_rad, self.qd_radps
        lo, hi = self._limits
        at_limit = False
        for i in range(n):
            tau_m = torque_law(q * self.gear * self.signs, qd * self.gear * self.signs)
            self.motor_torque_nm = tau_m
            tau = tau_m * self.gear * self.signs + self._hand_torque(t_s + i * h, q, qd)
            q = q + q_per_qd * qd + q_per_tau * tau
            qd = keep * qd + per_tau * tau
            stop = (q < lo) | (q > hi)
            if stop.any():
                at_limit = True
                q = np.clip(q, lo, hi)
                qd = np.where(stop & (np.sign(qd) == np.sign(q)), 0.0, qd)
        self.q_rad, self.qd_radps, self.at_limit = q, qd, at_limit

    def _hand_torque(self, t_s: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """The joint torques (N m) of the hand's force on the handle, by ``J^T``."""
        if self.hand is None:
            return np.zeros(3)
        x = self.linkage.forward(q)
        v = self.linkage.jacobian(q) @ qd
        f = np.asarray(self.hand.force(t_s, x, v), dtype=float)
        self.hand_force_n = f
        return self.linkage.joint_torques(q, f)

    def _zoh(self, h_s: float) -> tuple[np.ndarray, ...]:
        """Each joint's exact-step coefficients for substep ``h_s`` (cached)."""
        cached = self._cache
        if cached is None or cached[0] != h_s:
            rows = [zoh_coefficients(m, b, h_s) for m, b in zip(self.inertia, self.damping,
                                                                 strict=True)]
            cached = (h_s, tuple(np.array(c) for c in zip(*rows, strict=True)))
            self._cache = cached
        return cached[1]

# -- part C's joint physics (merged as is; replaced by delta_physics in the next commits) --
class JointPhysics(Protocol):
    """Joint angles (rad) and velocities (rad/s) under applied joint torques (N m)."""

    def step(self, dt_s: float, torques_nm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance ``dt_s`` (s) with ``torques_nm`` held; the new angles and velocities."""
        ...

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """The angles (rad) and velocities (rad/s) now."""
        ...


@dataclasses.dataclass
class RotorPhysics:
    """Independent rotors: ``J qddot = tau - b qdot - c sign(qdot)`` per joint, integrated exactly
    for a held torque (the viscous term's exponential); a rotor whose velocity would cross zero
    within a step stops where it comes to rest and sticks while ``|tau| <= c``."""

    inertia_kgm2: np.ndarray
    viscous_nms: np.ndarray
    coulomb_nm: np.ndarray
    position_rad: np.ndarray
    velocity_rad_s: np.ndarray

    @classmethod
    def uniform(cls, joints: int = 3, inertia_kgm2: float = 1e-4, viscous_nms: float = 1e-3,
                coulomb_nm: float = 2e-3) -> RotorPhysics:
        """``joints`` equal rotors at rest at zero (a small BLDC with a light arm)."""
        def full(v: float) -> np.ndarray:
            return np.full(joints, float(v))
        return cls(full(inertia_kgm2), full(viscous_nms), full(coulomb_nm), np.zeros(joints),
                   np.zeros(joints))

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the angles (rad) and velocities (rad/s)."""
        return self.position_rad.copy(), self.velocity_rad_s.copy()

    def step(self, dt_s: float, torques_nm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance every rotor by ``dt_s`` under ``torques_nm`` (held over the step)."""
        tau = np.asarray(torques_nm, dtype=float)
        v0 = self.velocity_rad_s
        stuck = (v0 == 0.0) & (np.abs(tau) <= self.coulomb_nm)
        direction = np.where(v0 != 0.0, np.sign(v0), np.sign(tau))
        net = tau - self.coulomb_nm * direction
        J, b = self.inertia_kgm2, self.viscous_nms
        viscous = b > 0.0
        rate = np.where(viscous, b, 1.0) / J
        v_inf = net / np.where(viscous, b, 1.0)
        decay = np.exp(-rate * dt_s)
        v1 = np.where(viscous, v_inf + (v0 - v_inf) * decay, v0 + net / J * dt_s)
        dq = np.where(viscous, v_inf * dt_s + (v0 - v_inf) * (1.0 - decay) / rate,
                      v0 * dt_s + 0.5 * net / J * dt_s ** 2)
        crossed = (v0 != 0.0) & (np.sign(v1) != np.sign(v0))
        dq = np.where(crossed, self._distance_to_rest(v0, v_inf, rate, net, viscous), dq)
        v1 = np.where(crossed | stuck, 0.0, v1)
        self.position_rad = self.position_rad + np.where(stuck, 0.0, dq)
        self.velocity_rad_s = v1
        return self.state()

    def _distance_to_rest(self, v0: np.ndarray, v_inf: np.ndarray, rate: np.ndarray,
                          net: np.ndarray, viscous: np.ndarray) -> np.ndarray:
        """How far a rotor that friction stops within the step travels until it stops (rad):
        ``v(t*) = 0`` solved exactly (it starts again, if the torque wins, at the next step)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            t_viscous = np.log((v0 - v_inf) / -v_inf) / rate
            d_viscous = v_inf * t_viscous + v0 / rate
            t_free = -v0 * self.inertia_kgm2 / net
            d_free = 0.5 * v0 * t_free
        return np.where(viscous, d_viscous, d_free)
