"""The rotary delta linkage (Clavel 1988): three actuated arms 120 degrees apart, each driving
a parallelogram forearm to a platform that only translates; the mechanism of the Novint Falcon
and of Force Dimension's omega.3.

**The linkage's own frame** (``n``): the three hips lie in the base plane ``z_n = 0`` at
radius ``R`` (``base_radius_m``), arm ``i`` at azimuth ``phi_i = arm0 + 120 i`` degrees
(unit vector ``e_i``), its joint axis tangential. The arm of length ``L`` (``arm_m``) makes
the angle ``theta_i`` with the base plane, positive toward the handle's side (``-z_n``), so
the elbow is at ``(R + L cos theta) e_i - L sin theta z``; the forearm of length ``l``
(``forearm_m``) reaches the platform joint at ``P + r e_i`` (``platform_radius_m``). With
``S_i = (R - r + L cos theta_i) e_i - L sin theta_i z`` the platform centre ``P`` is on
three spheres ``|P - S_i| = l`` (R. L. Williams II, "The Delta Parallel Robot: Kinematics
Solutions", 2016; Clavel's delta).

- *Forward kinematics* (closed form): the intersection of the three spheres, the
  circumcentre ``C`` of ``S_1 S_2 S_3`` plus ``sqrt(l^2 - |C - S_1|^2)`` along the normal of
  their plane, on the handle's side.
- *Inverse kinematics* (closed form, per arm): in arm ``i``'s plane the elbow circle meets
  the forearm sphere where ``A cos theta + B sin theta = C`` with ``A = -2 u L``, ``B = 2 z
  L``, ``C = l^2 - L^2 - u^2 - t^2 - z^2`` (``u = P . e_i + r - R``, ``t`` the tangential
  and ``z`` the axial component of ``P``): ``theta = atan2(B, A) + acos(C / |(A, B)|)``,
  the elbow-out branch.
- *Jacobian* (analytic): differentiating ``|P - S_i|^2 = l^2`` gives ``s_i . dP =
  (s_i . dS_i/dtheta_i) dtheta_i`` with ``s_i = P - S_i``; so ``J = J_x^-1 diag(beta)``,
  ``J_x`` the rows ``s_i``, ``beta_i = s_i . dS_i/dtheta_i``, and ``J_x^-1`` is the cross
  products ``s_2 x s_3``, ``s_3 x s_1``, ``s_1 x s_2`` over ``s_1 . (s_2 x s_3)``.
  ``beta_i = 0`` is a serial singularity (arm and forearm in line, the reach's edge), a zero
  determinant a parallel one (the forearms coplanar).

**The device frame** (x forward, y left, z up, origin at the workspace centre): the
linkage's axis from the base toward the handle points along ``axis`` (``"-x"`` for the
Falcon, whose base faces the pilot; ``"+z"`` for a base on the desk), the workspace centre
``centre_m`` from the base plane. The mount is a signed permutation of the axes, so it costs
nothing in the tick.

**Dynamics and gravity** (the lumped model of ``kinematics.linkage``): each forearm's mass
is split, half at its elbow and half at the platform (an approximation: the rods' rotation is
neglected), so the moving mass is ``platform + 3/2 forearm`` and each joint's inertia
``arm_inertia + forearm L^2 / 2``.

The hot path (:meth:`DeltaLinkage.forward_jacobian`) is scalar math on plain floats: about
a hundred float operations and six trig calls. Its compiled twin (``kinematics._kernel``, built
by ``pip install`` where a C compiler is found) gives identical results, bit for bit, in a
tenth of the time; an instance uses it when it is there.
"""

from __future__ import annotations

import dataclasses
import math

from ebsm.kernel import compiled
from ebsm.vec3 import Vec3
from kinematics.linkage import (
    GRAVITY_MPS2,
    Limits,
    Mat3,
    OutOfReach,
    check_finite,
    check_limit_pairs,
    check_limits,
    transpose_times,
)

AXES: dict[str, tuple[tuple[int, int, int], tuple[float, float, float]]] = {
    "-z": ((0, 1, 2), (1.0, 1.0, 1.0)),
    "+z": ((0, 1, 2), (1.0, -1.0, -1.0)),
    "-x": ((2, 1, 0), (1.0, 1.0, -1.0)),
    "+x": ((2, 1, 0), (-1.0, 1.0, 1.0)),
    "-y": ((0, 2, 1), (1.0, 1.0, -1.0)),
    "+y": ((0, 2, 1), (1.0, -1.0, 1.0)),
}
"""Per mount ``axis`` (the device direction from the base toward the handle), the signed
permutation from the linkage's frame to the device frame: ``device[k] = sign[k] *
linkage[perm[k]]``, a proper rotation taking the linkage's ``-z`` to ``axis``."""


@dataclasses.dataclass(frozen=True)
class DeltaGeometry:
    """A rotary delta's dimensions (m), joint limits (rad), mount and link masses (kg)."""

    base_radius_m: float
    """``R``: the base centre to each hip."""
    platform_radius_m: float
    """``r``: the platform centre to each forearm's platform joint."""
    arm_m: float
    """``L``: each actuated arm, hip to elbow."""
    forearm_m: float
    """``l``: each parallelogram forearm, elbow to platform."""
    joint_limits_rad: Limits
    """Per arm ``(low, high)``; 0 is the arm in the base plane, positive toward the handle."""
    centre_m: float
    """The workspace centre's distance from the base plane along the axis."""
    axis: str = "+z"
    """The device direction from the base toward the handle: one of ``AXES``."""
    arm0_deg: float = 0.0
    """Azimuth of arm 1 about the axis in the linkage's frame."""
    platform_mass_kg: float = 0.0
    """The platform with the handle (grip) on it."""
    arm_mass_kg: float = 0.0
    arm_com_m: float = 0.0
    """The hip to the arm's centre of mass."""
    arm_inertia_kgm2: float = 0.0
    """Each arm about its hip axis (the motor's rotor not included)."""
    forearm_mass_kg: float = 0.0
    """Each parallelogram forearm, both rods and their cross pieces."""

    def __post_init__(self) -> None:
        for name in ("base_radius_m", "platform_radius_m", "arm_m", "forearm_m", "centre_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"delta {name} must be > 0, got {value!r}")
        for name in ("platform_mass_kg", "arm_mass_kg", "arm_com_m", "arm_inertia_kgm2",
                     "forearm_mass_kg"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"delta {name} must be >= 0, got {value!r}")
        if self.axis not in AXES:
            raise ValueError(f"delta axis must be one of {', '.join(AXES)}, got {self.axis!r}")
        if not math.isfinite(self.arm0_deg):
            raise ValueError(f"delta arm0_deg must be finite, got {self.arm0_deg!r}")
        object.__setattr__(self, "joint_limits_rad",
                           check_limit_pairs(self.joint_limits_rad, "delta joint_limits_rad"))


FALCON_LIKE = DeltaGeometry(
    base_radius_m=0.0372, platform_radius_m=0.014, arm_m=0.060, forearm_m=0.1025,
    joint_limits_rad=((-0.65, 1.45),) * 3, centre_m=0.100, axis="-x", arm0_deg=90.0,
    platform_mass_kg=0.060, arm_mass_kg=0.020, arm_com_m=0.030, arm_inertia_kgm2=2.4e-5,
    forearm_mass_kg=0.010)
"""Clavel's delta with the Novint Falcon's dimensions, mounted as the Falcon is (its base
faces the pilot, the handle toward him: ``axis = "-x"``, arm 1 on top).

Sources: the link lengths and radii are libnifalcon's ``include/falcon/core/FalconGeometry.h``
(BSD), which takes them from the kinematic diagram (p. 30) of R. E. Stamper's 1997 PhD thesis
on a translational parallel manipulator (University of Maryland; libnifalcon's
``PhD_97-4.pdf``): the arm ``a = 60 mm``, the parallelogram ``b = 102.5 mm``, the leg base's
radial offset ``r = 37.2 mm`` (our ``R``) and the effector's ``c = 14 mm`` (our ``r``). The
Falcon's own figures (Novint's: a 4 x 4 x 4 inch workspace, over 2 lb of force; as commonly
quoted, no stored copy checked) are what the derived workspace and peak force are compared
with; Martin and Hillier 2009, "Characterisation of the Novint Falcon haptic device for
application as a robot manipulator", characterise the same device. An idealisation, hence
*-like*: the Falcon's legs are also offset out of their planes (libnifalcon's ``s = -27.3 mm``
at the base, ``f = -25 mm`` at the effector, which nearly cancel: 2.3 mm) and tilted 15
degrees from the desk plane, both dropped here. *Estimates* (no published figure): the joint
limits (chosen so that the arms stop short of both singularities), the workspace centre (the
height that maximises the derived workspace sphere, ``kinematics.workspace.best_centre_m``),
and the masses (a 60 g grip and platform, 20 g arms, 10 g forearms).
"""

OMEGA_LIKE = DeltaGeometry(
    base_radius_m=0.055, platform_radius_m=0.021, arm_m=0.089, forearm_m=0.152,
    joint_limits_rad=((-0.65, 1.45),) * 3, centre_m=0.148, axis="+z", arm0_deg=-90.0,
    platform_mass_kg=0.120, arm_mass_kg=0.060, arm_com_m=0.045, arm_inertia_kgm2=2.0e-4,
    forearm_mass_kg=0.030)
"""Clavel's delta sized as Force Dimension's omega.3: base on the desk, the handle above it
(``axis = "+z"``). Force Dimension publishes the omega.3's workspace (a cylinder of 160 mm
diameter and 110 mm height), its force (12 N continuous) and its resolution (< 0.01 mm), not
its link lengths (those figures as we know the product page; no stored copy was checked):
*every dimension here is an estimate*, the falcon-like geometry scaled by 1.48 so that the
derived workspace sphere is SPEC §2's 0.075 m for the omega (the inscribed sphere of the
datasheet's cylinder would be 0.055 m), its centre again the height that maximises it.
Masses and joint limits are estimates too."""

KERNEL = compiled("kinematics._kernel")
"""The compiled twin of :meth:`DeltaLinkage.forward_jacobian` (``kinematics/_kernel.c``, identical
results), or None where it is not built or ``EBSM_KERNEL=python``."""

PRESETS: dict[str, DeltaGeometry] = {"falcon-like": FALCON_LIKE, "omega-like": OMEGA_LIKE}
"""The delta geometry presets (``[device] linkage`` geometry)."""


class DeltaLinkage:
    """The kinematics of one :class:`DeltaGeometry` (``kinematics.linkage.Linkage``)."""

    def __init__(self, geometry: DeltaGeometry, name: str = "delta") -> None:
        g = geometry
        self.geometry = g
        self.name = name
        self.joint_limits_rad: Limits = g.joint_limits_rad
        self._L, self._l2 = g.arm_m, g.forearm_m * g.forearm_m
        self._k = g.base_radius_m - g.platform_radius_m
        self._R, self._r = g.base_radius_m, g.platform_radius_m
        self._h = g.centre_m
        phis = [math.radians(g.arm0_deg + 120.0 * i) for i in range(3)]
        self._e = tuple((math.cos(p), math.sin(p)) for p in phis)
        self._perm, self._sign = AXES[g.axis]
        self.moving_mass_kg = g.platform_mass_kg + 1.5 * g.forearm_mass_kg
        inertia = g.arm_inertia_kgm2 + 0.5 * g.forearm_mass_kg * g.arm_m * g.arm_m
        self.joint_inertia_kgm2: Vec3 = (inertia, inertia, inertia)
        self._arm_moment = g.arm_mass_kg * g.arm_com_m + 0.5 * g.forearm_mass_kg * g.arm_m
        """kg m, the first moment of each arm and its share of the forearm about the hip."""
        self.centre_rad: Vec3 = self._inverse_native((0.0, 0.0, -g.centre_m))
        check_limits(self.centre_rad, self.joint_limits_rad)
        self._v0_per_g = 0.0
        self._v0_per_g = self.potential_energy_j(self.centre_rad, 1.0)
        """J per m/s^2, the potential at the centre (it is linear in gravity)."""
        if KERNEL is not None:  # the compiled twin of the hot path, where it is built
            self.forward_jacobian = KERNEL.Delta(  # type: ignore[method-assign]
                self._L, self._k, self._l2, self._h, *self._e, self._perm, self._sign,
                self._refuse, self._singular).forward_jacobian

    # -- frames -----------------------------------------------------------------------------

    def _to_device(self, p: Vec3) -> Vec3:
        """A native vector in the device frame."""
        (a, b, c), (sa, sb, sc) = self._perm, self._sign
        return (sa * p[a], sb * p[b], sc * p[c])

    def _to_native(self, v: Vec3) -> Vec3:
        """A device-frame vector in the linkage's frame."""
        out = [0.0, 0.0, 0.0]
        for k in range(3):
            out[self._perm[k]] = self._sign[k] * v[k]
        return (out[0], out[1], out[2])

    # -- the hot path -------------------------------------------------------------------------

    def forward_jacobian(self, q_rad: Vec3) -> tuple[Vec3, Mat3]:
        """The handle position (m, device frame) and ``dx/dq`` (m/rad) at ``q_rad``, in one
        pass (module docstring; :meth:`_solve` is the same, written out for reuse):
        :class:`OutOfReach` when the arms cannot be assembled or are at a parallel
        singularity. The tick's hot path: plain floats only."""
        t1, t2, t3 = q_rad
        L, k = self._L, self._k
        (e1x, e1y), (e2x, e2y), (e3x, e3y) = self._e
        try:
            ct1, st1, ct2, st2 = math.cos(t1), math.sin(t1), math.cos(t2), math.sin(t2)
            ct3, st3 = math.cos(t3), math.sin(t3)
        except ValueError:  # cos(inf)
            return self._refuse(q_rad)
        u1, u2, u3 = k + L * ct1, k + L * ct2, k + L * ct3
        x1, y1, z1 = u1 * e1x, u1 * e1y, -L * st1
        ax, ay, az = u2 * e2x - x1, u2 * e2y - y1, -L * st2 - z1
        bx, by, bz = u3 * e3x - x1, u3 * e3y - y1, -L * st3 - z1
        nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
        nn = nx * nx + ny * ny + nz * nz
        aa, bb = ax * ax + ay * ay + az * az, bx * bx + by * by + bz * bz
        wx, wy, wz = aa * bx - bb * ax, aa * by - bb * ay, aa * bz - bb * az
        if not nn > 0.0:
            return self._refuse(q_rad)
        half = 0.5 / nn
        px, py, pz = ((wy * nz - wz * ny) * half, (wz * nx - wx * nz) * half,
                      (wx * ny - wy * nx) * half)
        disc = (self._l2 - (px * px + py * py + pz * pz)) / nn
        if not disc >= 0.0:
            return self._refuse(q_rad)
        h = math.sqrt(disc) if nz >= 0.0 else -math.sqrt(disc)
        s1x, s1y, s1z = px - h * nx, py - h * ny, pz - h * nz
        s2x, s2y, s2z = s1x - ax, s1y - ay, s1z - az
        s3x, s3y, s3z = s1x - bx, s1y - by, s1z - bz
        c1x, c1y, c1z = s2y * s3z - s2z * s3y, s2z * s3x - s2x * s3z, s2x * s3y - s2y * s3x
        c2x, c2y, c2z = s3y * s1z - s3z * s1y, s3z * s1x - s3x * s1z, s3x * s1y - s3y * s1x
        c3x, c3y, c3z = s1y * s2z - s1z * s2y, s1z * s2x - s1x * s2z, s1x * s2y - s1y * s2x
        det = s1x * c1x + s1y * c1y + s1z * c1z
        if det == 0.0:
            return self._singular(q_rad)
        m = -L / det
        k1 = m * (st1 * (s1x * e1x + s1y * e1y) + ct1 * s1z)
        k2 = m * (st2 * (s2x * e2x + s2y * e2y) + ct2 * s2z)
        k3 = m * (st3 * (s3x * e3x + s3y * e3y) + ct3 * s3z)
        native = ((x1 + s1x, y1 + s1y, z1 + s1z + self._h),
                  (c1x * k1, c2x * k2, c3x * k3), (c1y * k1, c2y * k2, c3y * k3),
                  (c1z * k1, c2z * k2, c3z * k3))
        (pa, pb, pc), (sa, sb, sc) = self._perm, self._sign
        P = native[0]
        ra, rb, rc = native[pa + 1], native[pb + 1], native[pc + 1]
        return ((sa * P[pa], sb * P[pb], sc * P[pc]),
                ((sa * ra[0], sa * ra[1], sa * ra[2]), (sb * rb[0], sb * rb[1], sb * rb[2]),
                 (sc * rc[0], sc * rc[1], sc * rc[2])))

    def _singular(self, q_rad: Vec3) -> tuple[Vec3, Mat3]:
        """:class:`OutOfReach`: ``q_rad`` is a parallel singularity."""
        raise OutOfReach(f"joint angles {tuple(q_rad)!r} are a parallel singularity")

    def _refuse(self, q_rad: Vec3) -> tuple[Vec3, Mat3]:
        """Why ``q_rad`` has no forward kinematics: ValueError when not finite, else
        :class:`OutOfReach`."""
        check_finite(q_rad, "joint angles")
        raise OutOfReach(f"joint angles {tuple(q_rad)!r} cannot be assembled: the forearms "
                         "do not reach a common platform position")

    def _solve(self, q_rad: Vec3) -> tuple:
        """The native platform centre ``P``, the forearm vectors ``s_i``, the cross products
        ``c_i`` (``J_x^-1`` times the determinant), ``dS_i/dtheta_i``, ``beta_i`` and the
        determinant ``s_1 . (s_2 x s_3)``."""
        check_finite(q_rad, "joint angles")
        t1, t2, t3 = q_rad
        L, k = self._L, self._k
        (e1x, e1y), (e2x, e2y), (e3x, e3y) = self._e
        ct1, st1, ct2, st2 = math.cos(t1), math.sin(t1), math.cos(t2), math.sin(t2)
        ct3, st3 = math.cos(t3), math.sin(t3)
        u1, u2, u3 = k + L * ct1, k + L * ct2, k + L * ct3
        x1, y1, z1 = u1 * e1x, u1 * e1y, -L * st1
        ax, ay, az = u2 * e2x - x1, u2 * e2y - y1, -L * st2 - z1
        bx, by, bz = u3 * e3x - x1, u3 * e3y - y1, -L * st3 - z1
        nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
        nn = nx * nx + ny * ny + nz * nz
        aa, bb = ax * ax + ay * ay + az * az, bx * bx + by * by + bz * bz
        wx, wy, wz = aa * bx - bb * ax, aa * by - bb * ay, aa * bz - bb * az
        half = 0.5 / nn if nn > 0.0 else math.inf
        px, py, pz = ((wy * nz - wz * ny) * half, (wz * nx - wx * nz) * half,
                      (wx * ny - wy * nx) * half)
        disc = (self._l2 - (px * px + py * py + pz * pz)) / nn if nn > 0.0 else -1.0
        if not disc >= 0.0:
            return self._refuse(q_rad)  # type: ignore[return-value]
        h = math.sqrt(disc)
        if nz < 0.0:
            h = -h
        Px, Py, Pz = x1 + px - h * nx, y1 + py - h * ny, z1 + pz - h * nz
        s1 = (Px - x1, Py - y1, Pz - z1)
        s2 = (Px - u2 * e2x, Py - u2 * e2y, Pz + L * st2)
        s3 = (Px - u3 * e3x, Py - u3 * e3y, Pz + L * st3)
        d1 = (-L * st1 * e1x, -L * st1 * e1y, -L * ct1)
        d2 = (-L * st2 * e2x, -L * st2 * e2y, -L * ct2)
        d3 = (-L * st3 * e3x, -L * st3 * e3y, -L * ct3)
        beta = (s1[0] * d1[0] + s1[1] * d1[1] + s1[2] * d1[2],
                s2[0] * d2[0] + s2[1] * d2[1] + s2[2] * d2[2],
                s3[0] * d3[0] + s3[1] * d3[1] + s3[2] * d3[2])
        c1 = _cross(s2, s3)
        c2 = _cross(s3, s1)
        c3 = _cross(s1, s2)
        det = s1[0] * c1[0] + s1[1] * c1[1] + s1[2] * c1[2]
        return (Px, Py, Pz), (s1, s2, s3), (c1, c2, c3), (d1, d2, d3), beta, det

    # -- the rest of the interface -------------------------------------------------------------

    def forward(self, q_rad: Vec3) -> Vec3:
        """The handle position (m, device frame) at ``q_rad``."""
        return self.forward_jacobian(q_rad)[0]

    def jacobian(self, q_rad: Vec3) -> Mat3:
        """``dx/dq`` (m/rad, device frame) at ``q_rad``."""
        return self.forward_jacobian(q_rad)[1]

    def joint_torques(self, q_rad: Vec3, force_n: Vec3) -> Vec3:
        """``J^T f`` (N m) for the handle force ``force_n`` (N, device frame)."""
        return transpose_times(self.jacobian(q_rad), force_n)

    def inverse(self, x_m: Vec3) -> Vec3:
        """The elbow-out joint angles (rad) that put the handle at ``x_m`` (device frame);
        :class:`OutOfReach` beyond an arm's reach or its joint limits."""
        check_finite(x_m, "handle position")
        p = self._to_native(x_m)
        q = self._inverse_native((p[0], p[1], p[2] - self._h))
        check_limits(q, self.joint_limits_rad)
        return q

    def _inverse_native(self, P: Vec3) -> Vec3:
        """Per arm, the closed-form solution (module docstring) for native ``P``."""
        L, R, r = self._L, self._R, self._r
        out = []
        for i, (ex, ey) in enumerate(self._e):
            u = P[0] * ex + P[1] * ey + r - R
            t = -P[0] * ey + P[1] * ex
            z = P[2]
            A, B = -2.0 * u * L, 2.0 * z * L
            C = self._l2 - L * L - u * u - t * t - z * z
            norm = math.hypot(A, B)
            if norm == 0.0 or abs(C) > norm:
                raise OutOfReach(f"handle position {self._to_device(P)!r} (linkage frame "
                                 f"{P!r}) is beyond arm {i + 1}'s reach")
            out.append(math.atan2(B, A) + math.acos(C / norm))
        return (out[0], out[1], out[2])

    def gravity_torques(self, q_rad: Vec3, gravity_mps2: float = GRAVITY_MPS2) -> Vec3:
        """The torques (N m) that hold the links still at ``q_rad``: ``dV/dq`` (lumped model:
        the moving mass through ``J^T``, each arm's first moment about its hip)."""
        _, _, c, d, beta, det = self._solve(q_rad)
        g = self._to_native((0.0, 0.0, -gravity_mps2))
        m, mu_l = self.moving_mass_kg, self._arm_moment / self._L
        k = 1.0 / det
        out = []
        for i in range(3):
            ci, di = c[i], d[i]
            jt_g = beta[i] * k * (ci[0] * g[0] + ci[1] * g[1] + ci[2] * g[2])
            out.append(-m * jt_g - mu_l * (di[0] * g[0] + di[1] * g[1] + di[2] * g[2]))
        return (out[0], out[1], out[2])

    def potential_energy_j(self, q_rad: Vec3, gravity_mps2: float = GRAVITY_MPS2) -> float:
        """J, the moving mass's and the arms' potential energy, zero at the workspace
        centre (the forearms' halves at the elbows count with the arms)."""
        P = self._solve(q_rad)[0]
        g = self._to_native((0.0, 0.0, -gravity_mps2))
        L, mu_l = self._L, self._arm_moment / self._L
        v = -self.moving_mass_kg * (g[0] * P[0] + g[1] * P[1] + g[2] * P[2])
        for (ex, ey), t in zip(self._e, q_rad, strict=True):
            ux, uy, uz = L * math.cos(t) * ex, L * math.cos(t) * ey, -L * math.sin(t)
            v -= mu_l * (g[0] * ux + g[1] * uy + g[2] * uz)
        return v - gravity_mps2 * self._v0_per_g

    def velocity_product(self, q_rad: Vec3, qdot_radps: Vec3) -> Vec3:
        """m/s^2 (device frame), ``(dJ/dt) qdot``: the second derivative of the constraints
        ``|P - S_i|^2 = l^2`` at zero joint acceleration, ``s_i . P'' = (s_i . S_i'')
        - |P' - S_i'|^2``, solved with ``J_x^-1``."""
        _, s, c, d, beta, det = self._solve(q_rad)
        L, k = self._L, 1.0 / det
        w = []
        pdot = [0.0, 0.0, 0.0]
        for i in range(3):
            ki = beta[i] * k * qdot_radps[i]
            for j in range(3):
                pdot[j] += c[i][j] * ki
        for i, ((ex, ey), t) in enumerate(zip(self._e, q_rad, strict=True)):
            qd = qdot_radps[i]
            dd = (-L * math.cos(t) * ex, -L * math.cos(t) * ey, L * math.sin(t))
            si, di = s[i], d[i]
            sdot = [pdot[j] - di[j] * qd for j in range(3)]
            w.append((si[0] * dd[0] + si[1] * dd[1] + si[2] * dd[2]) * qd * qd
                     - (sdot[0] ** 2 + sdot[1] ** 2 + sdot[2] ** 2))
        acc = tuple(k * (c[0][j] * w[0] + c[1][j] * w[1] + c[2][j] * w[2]) for j in range(3))
        return self._to_device(acc)  # type: ignore[arg-type]


def _cross(a: Vec3, b: Vec3) -> Vec3:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def preset(name: str) -> DeltaLinkage:
    """The linkage of a geometry preset (``PRESETS``); ValueError naming them otherwise."""
    if name not in PRESETS:
        raise ValueError(f"delta geometry preset must be one of {', '.join(PRESETS)}, got "
                         f"{name!r}")
    return DeltaLinkage(PRESETS[name], name)
