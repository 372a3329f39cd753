"""One motor per Cartesian axis (a gantry or a test rig): the handle's coordinate along each
device axis is a linear function of one joint, ``x_k = sign_k scale_k (q_k - q0_k)``.

``scale_m_per_rad`` is the axis's travel per radian of its joint (a belt or capstan of radius
``r`` gives ``r``; a lead screw of pitch ``p`` per turn gives ``p / 2 pi``:
:meth:`DirectGeometry.per_turn` takes metres per turn). The workspace centre is the middle of
each joint's range unless ``centre_rad`` says otherwise. The Jacobian is the constant
``diag(sign scale)``; there is no singularity, and ``velocity_product`` is zero.
"""

from __future__ import annotations

import dataclasses
import math

from ebsm.vec3 import Vec3
from kinematics.linkage import (
    GRAVITY_MPS2,
    Limits,
    Mat3,
    check_finite,
    check_limit_pairs,
    check_limits,
)


@dataclasses.dataclass(frozen=True)
class DirectGeometry:
    """Per axis x, y, z: travel per joint radian (m/rad), sign (+1 or -1), joint limits
    (rad), and the moving mass and each joint's own inertia."""

    scale_m_per_rad: Vec3
    joint_limits_rad: Limits
    sign: Vec3 = (1.0, 1.0, 1.0)
    centre_rad: Vec3 | None = None
    """The joint angles at the workspace centre; None: the middle of each range."""
    moving_mass_kg: float = 0.0
    """The handle and every stage that moves with all three axes (lumped model)."""
    joint_inertia_kgm2: Vec3 = (0.0, 0.0, 0.0)
    """Each axis's own drive inertia (pulleys, screw) about its joint, rotors not included."""

    def __post_init__(self) -> None:
        if len(self.scale_m_per_rad) != 3 or not all(
                math.isfinite(s) and s > 0.0 for s in self.scale_m_per_rad):
            raise ValueError("direct scale_m_per_rad must be three numbers > 0, got "
                             f"{tuple(self.scale_m_per_rad)!r}")
        if len(self.sign) != 3 or any(s not in (1.0, -1.0) for s in self.sign):
            raise ValueError(f"direct sign must be three of +1 or -1, got {tuple(self.sign)!r}")
        limits = check_limit_pairs(self.joint_limits_rad, "direct joint_limits_rad")
        object.__setattr__(self, "joint_limits_rad", limits)
        if self.centre_rad is None:
            object.__setattr__(self, "centre_rad",
                               tuple(0.5 * (lo + hi) for lo, hi in limits))
        check_finite(self.centre_rad, "direct centre_rad")  # type: ignore[arg-type]
        check_limits(self.centre_rad, limits)  # type: ignore[arg-type]
        if not (math.isfinite(self.moving_mass_kg) and self.moving_mass_kg >= 0.0):
            raise ValueError(f"direct moving_mass_kg must be >= 0, got {self.moving_mass_kg!r}")
        if len(self.joint_inertia_kgm2) != 3 or not all(
                math.isfinite(i) and i >= 0.0 for i in self.joint_inertia_kgm2):
            raise ValueError("direct joint_inertia_kgm2 must be three numbers >= 0, got "
                             f"{tuple(self.joint_inertia_kgm2)!r}")

    @classmethod
    def per_turn(cls, metres_per_turn: Vec3, joint_limits_rad: Limits,
                 **rest: object) -> DirectGeometry:
        """The geometry of axes given in metres of travel per joint turn."""
        scale = tuple(m / (2.0 * math.pi) for m in metres_per_turn)
        return cls(scale, joint_limits_rad, **rest)  # type: ignore[arg-type]


class DirectLinkage:
    """The kinematics of one :class:`DirectGeometry` (``kinematics.linkage.Linkage``)."""

    def __init__(self, geometry: DirectGeometry, name: str = "direct") -> None:
        g = geometry
        self.geometry = g
        self.name = name
        self.joint_limits_rad: Limits = g.joint_limits_rad
        self.centre_rad: Vec3 = g.centre_rad  # type: ignore[assignment]
        self.moving_mass_kg = g.moving_mass_kg
        self.joint_inertia_kgm2 = g.joint_inertia_kgm2
        self._k = tuple(s * c for s, c in zip(g.sign, g.scale_m_per_rad, strict=True))
        k0, k1, k2 = self._k
        self._J: Mat3 = ((k0, 0.0, 0.0), (0.0, k1, 0.0), (0.0, 0.0, k2))

    def forward(self, q_rad: Vec3) -> Vec3:
        """``x_k = sign_k scale_k (q_k - q0_k)`` (m); ValueError when not finite."""
        (k0, k1, k2), (c0, c1, c2) = self._k, self.centre_rad
        x = (k0 * (q_rad[0] - c0), k1 * (q_rad[1] - c1), k2 * (q_rad[2] - c2))
        if not (math.isfinite(x[0]) and math.isfinite(x[1]) and math.isfinite(x[2])):
            check_finite(q_rad, "joint angles")
        return x

    def forward_jacobian(self, q_rad: Vec3) -> tuple[Vec3, Mat3]:
        """:meth:`forward` and the constant Jacobian."""
        return self.forward(q_rad), self._J

    def jacobian(self, q_rad: Vec3) -> Mat3:
        """``diag(sign scale)`` (m/rad)."""
        return self._J

    def inverse(self, x_m: Vec3) -> Vec3:
        """The joint angles (rad) for ``x_m``; :class:`~kinematics.linkage.OutOfReach`
        beyond the joint limits."""
        check_finite(x_m, "handle position")
        q = tuple(c + x / k for x, k, c in zip(x_m, self._k, self.centre_rad, strict=True))
        check_limits(q, self.joint_limits_rad)  # type: ignore[arg-type]
        return q  # type: ignore[return-value]

    def joint_torques(self, q_rad: Vec3, force_n: Vec3) -> Vec3:
        """``J^T f`` (N m)."""
        k0, k1, k2 = self._k
        return (k0 * force_n[0], k1 * force_n[1], k2 * force_n[2])

    def gravity_torques(self, q_rad: Vec3, gravity_mps2: float = GRAVITY_MPS2) -> Vec3:
        """The z axis holds the moving mass: ``J^T (0, 0, m g)`` (N m)."""
        return (0.0, 0.0, self._k[2] * self.moving_mass_kg * gravity_mps2)

    def potential_energy_j(self, q_rad: Vec3, gravity_mps2: float = GRAVITY_MPS2) -> float:
        """J, ``m g z``, zero at the workspace centre."""
        return self.moving_mass_kg * gravity_mps2 * self.forward(q_rad)[2]

    def velocity_product(self, q_rad: Vec3, qdot_radps: Vec3) -> Vec3:
        """Zero: the Jacobian is constant."""
        return (0.0, 0.0, 0.0)
