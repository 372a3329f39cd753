"""What a linkage's joints and motors give the haptic loop: the workspace sphere, the force it
can render everywhere in it, the handle's damping and mass, and the rated stiffness (SPEC §11;
``haptic config check`` derives a device's spec from these).

**Workspace** (:func:`workspace_radius_m`): the largest sphere about the device origin (the
workspace centre) within which every point is reachable with every joint at least
``limit_margin_rad`` inside its limits and the Jacobian's condition number at most
``max_condition`` (a margin from both singularities: at a serial one a column of ``J``
vanishes, at a parallel one ``J`` blows up). Method: along each of ``directions`` rays (a
Fibonacci lattice on the sphere, and the six axis directions) the radius is stepped out by
``step_m`` until a point fails, then bisected to ``tolerance_m``; the workspace radius is the
smallest over the rays.
The sphere so found is then checked on a denser lattice (``refine`` points) and shrunk to
any failing point's own ray; a failing region narrower than that lattice's spacing (about
``sqrt(4 pi / refine)`` rad) could still be missed, which the tests bound at 0.1 % of the
radius for the presets.

**Peak force** (:func:`peak_force_n`): at a pose the force ``f`` needs ``tau = J^T f``; the
largest ``F`` such that *every* ``f`` with ``|f| <= F`` fits the torque limits is ``min_i
tau_max_i / |J[:, i]|`` (``tau_i = J[:, i] . f`` is largest along the column). The peak force is
the smallest of those over the workspace (the centre and ``shells`` spheres of ``directions``
points), less the torque gravity compensation takes when ``gravity_mps2`` is given.

**Handle damping and mass** (:func:`handle_damping_nspm`, :func:`handle_mass_kg`): joint
viscous friction ``b`` (N m s/rad, the same on each joint) is seen at the handle as ``B_x =
J^-T b J^-1``; along a direction ``n``, with the other directions free (a wall's tangent),
the damping felt is ``1 / (n^T B_x^-1 n) = b / |J^T n|^2``, in the worst direction ``b /
sigma_max(J)^2``. Likewise the mass felt along ``n`` is ``1 / (n^T J M^-1 J^T n)`` with ``M =
diag(I_joint) + m J^T J``.

**Rated stiffness** (:func:`rated_stiffness_npm`): Colgate's passivity bound for a sampled wall,
``K < 2 b_x / T``, with the device's damping ``b_x`` in the worst direction at the worst pose
of the workspace: the stiffest wall its own friction keeps passive everywhere at ``rate_hz``
without the passivity controller (which renders several times more, ``haptic bench --only
zwidth``). For multi-axis damping ``B_x`` the sampled wall ``K n n^T`` is passive when ``B_x -
K T / 2 n n^T`` is positive semi-definite, i.e. ``K <= 2 / (T n^T B_x^-1 n)``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from ebsm.vec3 import Vec3
from kinematics.linkage import GRAVITY_MPS2, Linkage, Mat3, OutOfReach

MAX_CONDITION = 4.0
"""The default bound on ``cond(J)`` inside the workspace: the handle's stiffness, force and
damping vary by at most this factor with direction at any pose."""
LIMIT_MARGIN_RAD = 0.02
"""rad, how far inside its limits every joint stays in the default workspace."""


def fibonacci_directions(n: int) -> np.ndarray:
    """``n`` unit vectors spread evenly over the sphere (a Fibonacci lattice), ``(n, 3)``."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    rho = np.sqrt(1.0 - z * z)
    return np.column_stack((rho * np.cos(phi), rho * np.sin(phi), z))


def condition(J: Mat3) -> float:
    """The 2-norm condition number of ``J`` (inf when singular)."""
    s = np.linalg.svd(np.asarray(J), compute_uv=False)
    return float(s[0] / s[2]) if s[2] > 0.0 else math.inf


def pose(linkage: Linkage, x_m: Vec3, limit_margin_rad: float = 0.0
         ) -> tuple[Vec3, Mat3] | None:
    """The joint angles and Jacobian at handle position ``x_m``, or None when it is out of
    reach or within ``limit_margin_rad`` of a joint limit."""
    try:
        q = linkage.inverse(x_m)
        _, J = linkage.forward_jacobian(q)
    except OutOfReach:
        return None
    for qi, (lo, hi) in zip(q, linkage.joint_limits_rad, strict=True):
        if qi < lo + limit_margin_rad or qi > hi - limit_margin_rad:
            return None
    return q, J


def _fits(linkage: Linkage, x_m: Vec3, max_condition: float, margin: float) -> bool:
    found = pose(linkage, x_m, margin)
    return found is not None and condition(found[1]) <= max_condition


def workspace_radius_m(linkage: Linkage, max_condition: float = MAX_CONDITION,
                       limit_margin_rad: float = LIMIT_MARGIN_RAD, directions: int = 146,
                       step_m: float = 0.002, tolerance_m: float = 1e-5,
                       reach_m: float = 1.0, refine: int = 1000) -> float:
    """m, the radius of the workspace sphere (module docstring); 0 when the centre itself
    fails. The rays' result is then checked on a ``refine``-point lattice of its sphere, and
    each failing point's ray bisected too."""
    if not _fits(linkage, (0.0, 0.0, 0.0), max_condition, limit_margin_rad):
        return 0.0
    best = reach_m
    rays = np.vstack([np.eye(3), -np.eye(3), fibonacci_directions(directions)])
    for u in rays:
        best = _ray_radius_m(linkage, u, best, max_condition, limit_margin_rad, step_m,
                             tolerance_m)
    for u in fibonacci_directions(refine) if refine else ():
        if not _fits(linkage, tuple(best * u), max_condition, limit_margin_rad):
            best = _ray_radius_m(linkage, u, best, max_condition, limit_margin_rad, step_m,
                                 tolerance_m)
    return best


def _ray_radius_m(linkage: Linkage, u: np.ndarray, best: float, max_condition: float,
                  margin: float, step_m: float, tolerance_m: float) -> float:
    """The radius along unit ``u`` up to which every stepped point fits, at most ``best``
    (stepped by ``step_m``, the first failure bisected to ``tolerance_m``)."""
    ok, r = 0.0, step_m
    while r < best and _fits(linkage, tuple(r * u), max_condition, margin):
        ok, r = r, r + step_m
    if r >= best:
        if _fits(linkage, tuple(best * u), max_condition, margin):
            return best
        r = best
    bad = r
    while bad - ok > tolerance_m:
        mid = 0.5 * (ok + bad)
        if _fits(linkage, tuple(mid * u), max_condition, margin):
            ok = mid
        else:
            bad = mid
    return min(best, ok)


def ball_points(radius_m: float, directions: int = 146, shells: int = 4) -> np.ndarray:
    """The centre and ``shells`` evenly spaced spheres of ``directions`` points up to
    ``radius_m``, ``(1 + shells * directions, 3)``: where the workspace's figures are
    sampled."""
    u = fibonacci_directions(directions)
    radii = radius_m * np.arange(1, shells + 1) / shells
    return np.vstack([np.zeros((1, 3)), (radii[:, None, None] * u[None]).reshape(-1, 3)])


def _jacobians(linkage: Linkage, points: np.ndarray) -> list[tuple[Vec3, Mat3]]:
    """The pose at every point; :class:`OutOfReach` naming the first unreachable one."""
    out = []
    for p in points:
        found = pose(linkage, (float(p[0]), float(p[1]), float(p[2])))
        if found is None:
            raise OutOfReach(f"the sampled workspace point {tuple(p)} is out of reach")
        out.append(found)
    return out


def force_capacity_n(J: Mat3, torque_limits_nm: Vec3, reserved_nm: Vec3 = (0.0, 0.0, 0.0)
                     ) -> float:
    """N, the largest force renderable in every direction at a pose with Jacobian ``J``:
    ``min_i (tau_max_i - |reserved_i|) / |J[:, i]|`` (0 when a joint has no headroom)."""
    out = math.inf
    for i in range(3):
        col = math.sqrt(J[0][i] ** 2 + J[1][i] ** 2 + J[2][i] ** 2)
        room = max(0.0, torque_limits_nm[i] - abs(reserved_nm[i]))
        out = min(out, room / col if col > 0.0 else math.inf)
    return out


def peak_force_n(linkage: Linkage, torque_limits_nm: Vec3, radius_m: float,
                 gravity_mps2: float = 0.0, directions: int = 146, shells: int = 4) -> float:
    """N, the force the linkage renders in every direction everywhere in the sphere of
    ``radius_m`` (module docstring); with ``gravity_mps2`` the torque gravity compensation
    holds is not available to the rendering."""
    _check_torques(torque_limits_nm)
    worst = math.inf
    for q, J in _jacobians(linkage, ball_points(radius_m, directions, shells)):
        reserved = linkage.gravity_torques(q, gravity_mps2) if gravity_mps2 else (0.0,) * 3
        worst = min(worst, force_capacity_n(J, torque_limits_nm, reserved))
    return worst


def handle_damping_nspm(J: Mat3, joint_damping_nmspr: float,
                        direction: Vec3 | None = None) -> float:
    """N s/m, the damping felt at the handle along unit ``direction`` (``b / |J^T n|^2``), or
    in the worst direction (``b / sigma_max(J)^2``) when None."""
    if direction is None:
        s = np.linalg.svd(np.asarray(J), compute_uv=False)[0]
        return joint_damping_nmspr / float(s * s)
    jt = np.asarray(J).T @ np.asarray(direction, dtype=float)
    return joint_damping_nmspr / float(jt @ jt)


def handle_mass_kg(J: Mat3, joint_inertia_kgm2: Vec3, moving_mass_kg: float,
                   direction: Vec3) -> float:
    """kg, the mass felt at the handle along unit ``direction`` with the other directions
    free: ``1 / (n^T J M^-1 J^T n)``, ``M = diag(I) + m J^T J`` (``joint_inertia_kgm2``: the
    links' and the rotors' inertia about each joint)."""
    Jm = np.asarray(J)
    M = np.diag(np.asarray(joint_inertia_kgm2, dtype=float)) + moving_mass_kg * Jm.T @ Jm
    jt = Jm.T @ np.asarray(direction, dtype=float)
    try:
        return 1.0 / float(jt @ np.linalg.solve(M, jt))
    except np.linalg.LinAlgError:  # nothing moves with mass: a massless handle
        return 0.0


def lightest_mass_kg(J: Mat3, joint_inertia_kgm2: Vec3, moving_mass_kg: float) -> float:
    """kg, the lightest mass felt at the handle at a pose with Jacobian ``J``, in any
    direction: the smallest eigenvalue of ``(J M^-1 J^T)^-1``, ``M = diag(I) + m J^T J``
    (:func:`handle_mass_kg` in its worst direction)."""
    Jm = np.asarray(J)
    M = np.diag(np.asarray(joint_inertia_kgm2, dtype=float)) + moving_mass_kg * Jm.T @ Jm
    try:
        mobility = Jm @ np.linalg.solve(M, Jm.T)
    except np.linalg.LinAlgError:  # nothing moves with mass: a massless handle
        return 0.0
    return 1.0 / float(np.linalg.eigvalsh(0.5 * (mobility + mobility.T))[-1])


def rated_stiffness_npm(linkage: Linkage, joint_damping_nmspr: float, rate_hz: float,
                        radius_m: float, directions: int = 146, shells: int = 4) -> float:
    """N/m, Colgate's bound ``2 b_x / T`` with the handle damping in the worst direction at
    the worst pose of the sphere of ``radius_m`` (module docstring)."""
    worst = min(handle_damping_nspm(J, joint_damping_nmspr) for _, J in
                _jacobians(linkage, ball_points(radius_m, directions, shells)))
    return 2.0 * worst * rate_hz


@dataclasses.dataclass(frozen=True)
class Workspace:
    """What :func:`derive` found for one linkage and its motors."""

    radius_m: float
    """The workspace sphere's radius."""
    max_condition: float
    """The largest ``cond(J)`` sampled inside it."""
    peak_force_n: float
    """The force renderable in every direction everywhere inside it."""
    physical_damping_nspm: float
    """The handle damping in the worst direction at the worst pose (N s/m)."""
    rated_stiffness_npm: float
    """Colgate's bound with that damping at the rate derived for."""
    centre_damping_nspm: float
    """The handle damping in the worst direction at the centre."""
    centre_mass_kg: tuple[float, float, float]
    """The mass felt at the centre along x, y and z."""
    lightest_mass_kg: float
    """The lightest mass felt anywhere inside it, in any direction (kg): the smallest
    eigenvalue of the handle's mass matrix ``(J M^-1 J^T)^-1`` over the sampled poses."""


def derive(linkage: Linkage, torque_limits_nm: Vec3, joint_damping_nmspr: float,
           rotor_inertia_kgm2: Vec3 = (0.0, 0.0, 0.0), rate_hz: float = 1000.0,
           gravity_mps2: float = 0.0, max_condition: float = MAX_CONDITION,
           limit_margin_rad: float = LIMIT_MARGIN_RAD) -> Workspace:
    """Every figure of the module docstring for ``linkage`` driven by motors with
    ``torque_limits_nm`` and viscous friction ``joint_damping_nmspr`` (at the joints), their
    rotors' inertia reflected to the joints ``rotor_inertia_kgm2``, rendered at ``rate_hz``."""
    if not (math.isfinite(joint_damping_nmspr) and joint_damping_nmspr >= 0.0):
        raise ValueError(f"joint damping must be >= 0 N m s/rad, got {joint_damping_nmspr!r}")
    radius = workspace_radius_m(linkage, max_condition, limit_margin_rad)
    if radius <= 0.0:
        raise OutOfReach(f"{linkage.name}: the workspace centre itself is out of reach, at a "
                         "joint limit or too close to a singularity")
    poses = _jacobians(linkage, ball_points(radius))
    conds = [condition(J) for _, J in poses]
    damping = min(handle_damping_nspm(J, joint_damping_nmspr) for _, J in poses)
    peak = peak_force_n(linkage, torque_limits_nm, radius, gravity_mps2)
    J0 = poses[0][1]
    inertia = tuple(a + b for a, b in zip(linkage.joint_inertia_kgm2, rotor_inertia_kgm2,
                                          strict=True))
    masses = tuple(handle_mass_kg(J0, inertia, linkage.moving_mass_kg, e)  # type: ignore[arg-type]
                   for e in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)))
    lightest = min(lightest_mass_kg(J, inertia, linkage.moving_mass_kg)  # type: ignore[arg-type]
                   for _, J in poses)
    return Workspace(radius, max(conds), peak, damping, 2.0 * damping * rate_hz,
                     handle_damping_nspm(J0, joint_damping_nmspr), masses,  # type: ignore[arg-type]
                     lightest)


def best_centre_m(make: type | object, lo_m: float, hi_m: float, steps: int = 12,
                  **workspace: float) -> float:
    """The workspace centre height in ``[lo_m, hi_m]`` whose sphere is largest: ``make(h)``
    gives the linkage with its centre ``h`` from the base (a golden-section search; how the
    presets' ``centre_m`` was chosen)."""
    ratio = (math.sqrt(5.0) - 1.0) / 2.0

    def radius(h: float) -> float:
        try:
            return workspace_radius_m(make(h), **workspace)  # type: ignore[operator]
        except OutOfReach:
            return 0.0

    a, b = lo_m, hi_m
    c, d = b - ratio * (b - a), a + ratio * (b - a)
    rc, rd = radius(c), radius(d)
    for _ in range(steps):
        if rc >= rd:
            b, d, rd = d, c, rc
            c = b - ratio * (b - a)
            rc = radius(c)
        else:
            a, c, rc = c, d, rd
            d = a + ratio * (b - a)
            rd = radius(d)
    return 0.5 * (a + b)


def _check_torques(torque_limits_nm: Sequence[float]) -> None:
    if len(torque_limits_nm) != 3 or not all(math.isfinite(t) and t > 0.0
                                             for t in torque_limits_nm):
        raise ValueError(f"torque limits must be three numbers > 0 N m, got "
                         f"{tuple(torque_limits_nm)!r}")


__all__ = ["GRAVITY_MPS2", "LIMIT_MARGIN_RAD", "MAX_CONDITION", "Workspace", "ball_points",
           "best_centre_m", "condition", "derive", "fibonacci_directions", "force_capacity_n",
           "handle_damping_nspm", "handle_mass_kg", "lightest_mass_kg", "peak_force_n", "pose",
           "rated_stiffness_npm", "workspace_radius_m"]
