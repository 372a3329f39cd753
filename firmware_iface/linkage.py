"""The linkage between a device's joints and its handle: the interface the joint device uses,
the ``direct`` linkage, and the figures the config check derives from a linkage (SPEC §11).

A linkage maps joint angles ``q`` (rad, three joints) to the handle position ``x`` (m, device
frame) and back: ``forward(q)``, ``inverse(x)``, ``jacobian(q)`` (``dx/dq``, 3x3) and
``joint_torques(q, f) = J(q)^T f`` (N m for a force in N at the handle, by virtual work), with
its joint limits and the radius of the sphere about the centre it reaches everywhere.

The ``direct`` linkage is one joint per Cartesian axis (a capstan gantry, a test rig):
``x_i = r_i q_i``. The delta linkage (``kinematics``, issue 28 part A) has the same
interface. The derivations at the end are the config check's: they sample the workspace and
take the worst point, so they hold for any linkage.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

REFERENCE_RATE_HZ = 1000.0
"""The loop rate the rated stiffness is stated at (``[device] max_stiffness`` is "at 1 kHz")."""
DAMPER_FRACTION = 0.1
"""The rated damping is this fraction of a sampled damper's stability bound ``2 m / T``."""


class Linkage(Protocol):
    """Joint angles (rad) to handle position (m) and back, with the Jacobian."""

    workspace_radius_m: float
    """m, the radius of the sphere about the centre the handle reaches everywhere."""
    joint_limits_rad: np.ndarray
    """(2, 3): the lowest and highest angle of each joint, rad."""

    def forward(self, q_rad: np.ndarray) -> np.ndarray:
        """The handle position (m, 3-vector) at joint angles ``q_rad``."""
        ...

    def inverse(self, x_m: np.ndarray) -> np.ndarray:
        """The joint angles (rad) that put the handle at ``x_m``."""
        ...

    def jacobian(self, q_rad: np.ndarray) -> np.ndarray:
        """``dx/dq`` at ``q_rad``: 3x3, m per rad."""
        ...

    def joint_torques(self, q_rad: np.ndarray, force_n: np.ndarray) -> np.ndarray:
        """The joint torques (N m) that put ``force_n`` (N) on the handle: ``J(q)^T f``."""
        ...


class DirectLinkage:
    """One joint per Cartesian axis: ``x_i = r_i q_i`` (``r_i`` m per rad, a capstan's
    radius), each joint within ``+-limit_rad`` of its zero."""

    def __init__(self, radius_m: np.ndarray | float, limit_rad: float) -> None:
        self.radius_m = np.broadcast_to(np.asarray(radius_m, dtype=float), (3,)).copy()
        if np.any(self.radius_m == 0.0) or limit_rad <= 0.0:
            raise ValueError("a direct linkage needs non-zero radii and a positive joint limit")
        self.joint_limits_rad = np.array([[-limit_rad] * 3, [limit_rad] * 3])
        self.workspace_radius_m = float(np.min(np.abs(self.radius_m)) * limit_rad)
        self._jacobian = np.diag(self.radius_m)
        self._r = tuple(float(r) for r in self.radius_m)

    def forward(self, q_rad: np.ndarray) -> np.ndarray:
        """``r q`` (m)."""
        return self.radius_m * q_rad

    def inverse(self, x_m: np.ndarray) -> np.ndarray:
        """``x / r`` (rad)."""
        return np.asarray(x_m, dtype=float) / self.radius_m

    def jacobian(self, q_rad: np.ndarray) -> np.ndarray:
        """``diag(r)``, the same everywhere."""
        return self._jacobian

    def joint_torques(self, q_rad: np.ndarray, force_n: np.ndarray) -> np.ndarray:
        """``r f`` (N m)."""
        return self.radius_m * np.asarray(force_n, dtype=float)


def workspace_samples(linkage: Linkage, per_axis: int = 7) -> np.ndarray:
    """(n, 3) joint angles of a grid over the workspace ball (its centre, surface and inside),
    by the inverse kinematics."""
    r = linkage.workspace_radius_m
    axis = np.linspace(-r, r, per_axis)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    inside = grid[np.linalg.norm(grid, axis=1) <= r * (1.0 + 1e-9)]
    return np.array([linkage.inverse(x) for x in inside])


def peak_force_n(linkage: Linkage, joint_torque_nm: np.ndarray) -> float:
    """N, the largest force the joints' torque limits render in every direction at every
    sampled point: the radius of the force ball inside ``|J^T f|_i <= tau_i``, which is
    ``min_i tau_i / |J[:, i]|``, at the worst point."""
    tau = np.broadcast_to(np.asarray(joint_torque_nm, dtype=float), (3,))
    worst = math.inf
    for q in workspace_samples(linkage):
        columns = np.linalg.norm(linkage.jacobian(q), axis=0)
        worst = min(worst, float(np.min(tau / columns)))
    return worst


def _cartesian(linkage: Linkage, joint_diagonal: np.ndarray) -> float:
    """The smallest eigenvalue over the workspace of ``J^-T D J^-1`` for a diagonal joint-space
    matrix ``D`` (damping, inertia): what the handle feels in its weakest direction."""
    d = np.diag(np.broadcast_to(np.asarray(joint_diagonal, dtype=float), (3,)))
    worst = math.inf
    for q in workspace_samples(linkage):
        j_inv = np.linalg.inv(linkage.jacobian(q))
        worst = min(worst, float(np.min(np.linalg.eigvalsh(j_inv.T @ d @ j_inv))))
    return worst


def physical_damping_nspm(linkage: Linkage, joint_damping_nmsprad: np.ndarray) -> float:
    """N s/m, the handle's damping in its weakest direction from the joints' viscous friction
    (N m s/rad at the joint)."""
    return _cartesian(linkage, joint_damping_nmsprad)


def effective_mass_kg(linkage: Linkage, joint_inertia_kgm2: np.ndarray,
                      handle_mass_kg: float) -> float:
    """kg, the lightest mass the handle has in any direction: the joints' inertia (kg m² at
    the joint) reflected through the linkage, plus the handle's own mass."""
    return _cartesian(linkage, joint_inertia_kgm2) + handle_mass_kg


def rated_stiffness_npm(physical_damping: float, rate_hz: float = REFERENCE_RATE_HZ) -> float:
    """N/m, the stiffest sampled wall Colgate's condition lets the device's own damping hold
    passive at ``rate_hz``: ``2 b / T``."""
    return 2.0 * physical_damping * rate_hz


def rated_damping_nspm(mass_kg: float, rate_hz: float = REFERENCE_RATE_HZ) -> float:
    """N s/m, a tenth (``DAMPER_FRACTION``) of the stability bound ``2 m / T`` of a damper
    sampled at ``rate_hz`` on the lightest reflected mass."""
    return DAMPER_FRACTION * 2.0 * mass_kg * rate_hz
