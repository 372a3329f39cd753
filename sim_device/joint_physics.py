"""The mechanics beneath simulated joint controllers: joint torques in, joint angles out.

A controller double (``sim_device.moteus_double``) asks its :class:`JointPhysics` to advance by
one step under the torques its motors apply; :class:`RotorPhysics` is the simplest such world,
each joint a rotor with its own inertia, viscous and Coulomb friction and nothing coupling them.
The delta linkage's physics (configuration-dependent mass, the hand) takes its place by
implementing the same two members.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np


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
