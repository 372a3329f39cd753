"""The interface every linkage implements, and the small 3x3 helpers they share.

A linkage maps three joint coordinates ``q`` (rad for a rotary joint) to the handle's
position ``x`` in the device frame (x forward, y left, z up, metres, origin at the workspace
centre: the frame the haptic loop renders in, SPEC §2). The loop itself sees only Cartesian
positions and forces; the joint device in between runs, each tick, :meth:`Linkage.
forward_jacobian` on the encoder angles and :func:`transpose_times` (``tau = J^T f``) on the
rendered force. Those two are the hot path: scalar math on tuples, no numpy (a numpy call on
three numbers costs a microsecond, ``ebsm.vec3``).

The Jacobian is ``J[r][c] = dx_r / dq_c`` (rows: x, y, z; columns: the joints), as a tuple of
three row tuples; ``np.array(J)`` gives the matrix. By virtual work ``f . dx = tau . dq``, so
the joint torques that render a handle force ``f`` are ``J^T f``.

Dynamics use the lumped model of parallel-robot practice (Codourey 1998): the links' own
inertia about their joints (``joint_inertia_kgm2``) plus one mass moving with the handle
(``moving_mass_kg``), so ``M(q) = diag(I) + m J^T J`` and the velocity-product force is
``m J^T (dJ/dt) qdot``; a linkage gives the handle acceleration ``(dJ/dt) qdot``
(:meth:`Linkage.velocity_product`).
"""

from __future__ import annotations

import math
from typing import Protocol

from ebsm.vec3 import Vec3

Mat3 = tuple[Vec3, Vec3, Vec3]
"""A 3x3 matrix as three row tuples of plain floats."""
Limits = tuple[tuple[float, float], tuple[float, float], tuple[float, float]]
"""Per joint ``(low, high)`` (rad, or the joint's unit)."""

GRAVITY_MPS2 = 9.80665
"""m/s^2, standard gravity, along the device frame's -z."""


class OutOfReach(ValueError):  # noqa: N818 (a refusal, not an error of the caller's code)
    """A handle position no joint angles reach within their limits, or joint angles the
    linkage cannot assemble; its text says which and by how much."""


class Linkage(Protocol):
    """What the joint device, the physics double and the config check need of a linkage."""

    name: str
    joint_limits_rad: Limits
    """Per joint ``(low, high)``, the hard stops."""
    centre_rad: Vec3
    """The joint angles that put the handle at the workspace centre (the device origin)."""
    moving_mass_kg: float
    """kg, the mass that moves with the handle in the lumped model (module docstring)."""
    joint_inertia_kgm2: Vec3
    """kg m^2, each joint's own link inertia about its axis (the rotors not included)."""

    def forward(self, q_rad: Vec3) -> Vec3:
        """The handle position (m, device frame) at joint angles ``q_rad``;
        :class:`OutOfReach` when they cannot be assembled, ValueError when not finite."""
        ...

    def forward_jacobian(self, q_rad: Vec3) -> tuple[Vec3, Mat3]:
        """``forward(q)`` and ``jacobian(q)`` in one pass (what the joint device runs each
        tick: the two share most of their work)."""
        ...

    def jacobian(self, q_rad: Vec3) -> Mat3:
        """``dx/dq`` at ``q_rad`` (m per rad), rows x, y, z."""
        ...

    def inverse(self, x_m: Vec3) -> Vec3:
        """The joint angles (rad) that put the handle at ``x_m`` (device frame), on the
        linkage's working branch; :class:`OutOfReach` outside reach or outside the joint
        limits, ValueError when not finite."""
        ...

    def joint_torques(self, q_rad: Vec3, force_n: Vec3) -> Vec3:
        """The joint torques (N m) that render the handle force ``force_n`` (N) at
        ``q_rad``: ``J^T f``."""
        ...

    def gravity_torques(self, q_rad: Vec3, gravity_mps2: float = GRAVITY_MPS2) -> Vec3:
        """The joint torques (N m) that hold the links and the handle still against
        gravity at ``q_rad`` (``dV/dq``; add them to ``J^T f`` for gravity compensation)."""
        ...

    def potential_energy_j(self, q_rad: Vec3, gravity_mps2: float = GRAVITY_MPS2) -> float:
        """J, the links' and the handle's potential energy at ``q_rad`` (zero at the
        workspace centre): ``gravity_torques`` is its gradient."""
        ...

    def velocity_product(self, q_rad: Vec3, qdot_radps: Vec3) -> Vec3:
        """m/s^2, the handle's acceleration ``(dJ/dt) qdot`` at zero joint acceleration."""
        ...


def times(J: Mat3, v: Vec3) -> Vec3:
    """``J v`` (e.g. the handle velocity, m/s, from the joint rates ``v``, rad/s)."""
    r0, r1, r2 = J
    a, b, c = v
    return (r0[0] * a + r0[1] * b + r0[2] * c, r1[0] * a + r1[1] * b + r1[2] * c,
            r2[0] * a + r2[1] * b + r2[2] * c)


def transpose_times(J: Mat3, f: Vec3) -> Vec3:
    """``J^T f`` (e.g. the joint torques, N m, that render the handle force ``f``, N)."""
    r0, r1, r2 = J
    a, b, c = f
    return (r0[0] * a + r1[0] * b + r2[0] * c, r0[1] * a + r1[1] * b + r2[1] * c,
            r0[2] * a + r1[2] * b + r2[2] * c)


def check_finite(v: Vec3, what: str) -> None:
    """ValueError naming ``what`` when a component of ``v`` is NaN or infinite."""
    if not (math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])):
        raise ValueError(f"{what} must be finite, got {tuple(v)!r}")


LIMIT_TOLERANCE_RAD = 1e-12
"""How far past a limit an angle may be and still count as at it: the inverse kinematics of a
pose at a limit returns the limit to within rounding (a few 1e-16 rad)."""


def check_limits(q_rad: Vec3, limits: Limits) -> None:
    """:class:`OutOfReach` naming the first joint outside its limits (beyond rounding,
    :data:`LIMIT_TOLERANCE_RAD`), and by how much."""
    tol = LIMIT_TOLERANCE_RAD
    for i, (q, (lo, hi)) in enumerate(zip(q_rad, limits, strict=True)):
        if not lo - tol <= q <= hi + tol:
            beyond = q - hi if q > hi else lo - q
            raise OutOfReach(f"joint {i + 1} at {q:.4f} rad is {beyond:.4f} rad beyond its "
                             f"limits [{lo:.4f}, {hi:.4f}]")


def within(q_rad: Vec3, limits: Limits) -> bool:
    """True when every joint is within its limits."""
    return all(lo <= q <= hi for q, (lo, hi) in zip(q_rad, limits, strict=True))


def check_limit_pairs(limits: Limits, what: str = "joint_limits_rad") -> Limits:
    """``limits`` as three ``(low, high)`` float pairs; ValueError unless each is finite with
    ``low < high``."""
    pairs = tuple((float(lo), float(hi)) for lo, hi in limits)
    if len(pairs) != 3 or not all(math.isfinite(lo) and math.isfinite(hi) and lo < hi
                                  for lo, hi in pairs):
        raise ValueError(f"{what} must be three (low, high) pairs with low < high, got "
                         f"{limits!r}")
    return pairs  # type: ignore[return-value]
