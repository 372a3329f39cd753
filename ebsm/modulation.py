"""Energy-based set point modulation (Algorithm 1) in both boundary shapes, and the projection
``P_R`` of the joystick workspace onto the E-DKB region (Eq. 30).

Vectors have 2 or 3 components (body frame, metres per second); 2-D vectors are treated as 3-D
ones with zero z and returned with 2 components.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from ebsm.boundary import Boundary
from ebsm.projection import FREE, PROJECTED, YIELDED, project_admissible, project_polytope_ball
from ebsm.vec3 import ZERO, Vec3, clamp_norm, scale, vec3

DISCHARGE = "discharge"
INVALID = "invalid_input"
ZERO_SPEED_MPS = 1e-9
HUGE_MPS = 1e9


@dataclasses.dataclass(frozen=True, eq=False)
class Modulation:
    """The modulated set point ``v*`` with the energies of the binding bearing (SPEC §6).

    ``status`` is ``"free"`` when ``v* = v_ref``; otherwise ``"projected"``, ``"yielded"``,
    ``"infeasible"`` (halfspace fallbacks), ``"discharge"`` (radial, Eq. 6 second case or
    zero command inside ``d_sf``) or ``"invalid_input"`` (a non-finite command, treated as 0).
    ``active`` lists the boundary rows active at ``v*`` (halfspace).
    """

    v_star: np.ndarray
    status: str
    active: tuple[int, ...]
    e_p: float
    e_k_hat: float
    e_d: float

    @property
    def modulated(self) -> bool:
        """True when the boundary changed the command."""
        return self.status != FREE


def _clip_norm(v: np.ndarray, radius: float) -> np.ndarray:
    """``v`` scaled down to length ``radius`` if longer (:func:`ebsm.vec3.clamp_norm`)."""
    return np.array(clamp_norm(vec3(v), radius))


def modulate_halfspace(
    v_ref: Vec3, boundary: Boundary, hint: Sequence[int] = ()
) -> tuple[Vec3, str, tuple[int, ...]]:
    """``v* = argmin_{v in V} |v - v_ref|`` over the admissible set (SPEC §2, halfspace);
    ``hint`` (the active rows of the previous tick's projection) is tried first."""
    v, active, status = project_admissible(v_ref, boundary.admissible, hint)
    if status == PROJECTED and boundary.has_yielded:
        rows = np.flatnonzero(boundary.yielded)
        tol = 1e-9 * max(1.0, boundary.radius_mps)
        if np.any(boundary.normals[rows] @ np.array(v) >= boundary.bounds_mps[rows] - tol):
            return v, YIELDED, active
    return v, status, active


def _no_approach(v: np.ndarray, boundary: Boundary) -> np.ndarray:
    """``v`` projected onto ``{<v, eta_i> <= 0 for every measured return inside d_sf,
    |v| <= R}``: a discharge never heads toward another return that is already too close."""
    cone = boundary.no_approach
    if cone.shape[0] == 0 or float((cone @ v).max()) <= 0.0:
        return v
    out, _, ok = project_polytope_ball(v, cone, np.zeros(cone.shape[0]), boundary.radius_mps)
    return out if ok else np.zeros(3)


def modulate_radial(v_ref: np.ndarray, boundary: Boundary) -> tuple[np.ndarray, str, tuple]:
    """``v* = min(|v_ref|, b(u)) u`` with ``b(u)`` the bound of the bin holding ``u`` (Eq. 6).

    A zero command inside ``d_sf`` discharges along the greatest potential gradient
    (``v* = b_k eta_k``, ``k`` the nearest return). With a planar scan the horizontal part of
    the command is modulated and the vertical part passes, then ``|v*| <= v_max``. Neither a
    discharge nor any set point in a squeeze (every measured return inside ``d_sf``)
    approaches a measured return inside ``d_sf`` (SPEC §2): it is then the nearest velocity
    that approaches none. Outside a squeeze the command's own bin decides, as in the paper
    (a grazing approach stops ``d_sf sin(angle)`` from a wall).
    """
    v, status = _radial(v_ref, boundary)
    if status == DISCHARGE or boundary.squeezed:
        kept = _no_approach(v, boundary)
        if status == FREE and not np.array_equal(kept, v):
            status = PROJECTED
        v = kept
    return v, status, ()


def _radial(v_ref: np.ndarray, boundary: Boundary) -> tuple[np.ndarray, str]:
    """Eq. 6 in the radial shape, before the no-approach rule."""
    R = boundary.radius_mps
    x = _clip_norm(v_ref.copy(), R)
    planar = boundary.radial.planar
    h = np.array([x[0], x[1], 0.0]) if planar else x
    speed = math.sqrt(float(h @ h))
    if speed <= ZERO_SPEED_MPS * max(R, 1.0):
        b_k = boundary.nearest_bound_mps
        if b_k < 0.0 and R > 0.0:
            v = b_k * boundary.nearest_bearing
            if planar:
                v = np.array([v[0], v[1], x[2]])
            return _clip_norm(v, R), DISCHARGE
        out = _clip_norm(x, R)
        return out, (FREE if np.array_equal(out, x) else PROJECTED)
    u = h / speed
    b = boundary.radial_bound_mps(u)
    v = min(speed, b) * u
    if planar:
        v[2] = x[2]
    v = _clip_norm(v, R)
    if b < 0.0:
        return v, DISCHARGE
    return v, (FREE if np.array_equal(v, x) else PROJECTED)


class Modulated(NamedTuple):
    """A :class:`Modulation` in plain floats (``v_star`` a 3-tuple): what the 1 kHz path
    uses (:func:`modulate_floats`); :func:`modulate` hands the same with a numpy ``v_star``."""

    v_star: Vec3
    status: str
    active: tuple[int, ...]
    e_p: float
    e_k_hat: float
    e_d: float

    @property
    def modulated(self) -> bool:
        """True when the boundary changed the command."""
        return self.status != FREE


def modulate_floats(x: Vec3, boundary: Boundary, hint: Sequence[int] = ()) -> Modulated:
    """Algorithm 1 for a command ``x`` given as a 3-tuple of floats (m/s, body frame): the
    hot path of :func:`modulate`, with the same result."""
    status_override = None
    x0, x1, x2 = x
    if not (math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2)):
        x = ZERO
        x0 = x1 = x2 = 0.0
        status_override = INVALID
    elif not (-HUGE_MPS <= x0 <= HUGE_MPS and -HUGE_MPS <= x1 <= HUGE_MPS
              and -HUGE_MPS <= x2 <= HUGE_MPS):
        big = max(abs(x0), abs(x1), abs(x2))
        x = scale(x, HUGE_MPS / big)
        x0, x1, x2 = x
    radial, e_p, e_k_hat, half_mass = boundary.tick_constants
    if radial:
        va, status, active = modulate_radial(np.array(x), boundary)
        v: Vec3 = (float(va[0]), float(va[1]), float(va[2]))
    else:
        v, status, active = modulate_halfspace(x, boundary, hint)
    return Modulated(v, status_override or status, active, e_p, e_k_hat,
                     half_mass * (x0 * x0 + x1 * x1 + x2 * x2))


def modulate(v_ref: Sequence[float], boundary: Boundary, hint: Sequence[int] = ()
             ) -> Modulation:
    """Algorithm 1: the modulated velocity set point for command ``v_ref`` (m/s, body frame;
    2 or 3 components, a tuple, list or array), returned with as many.

    ``hint``: the ``active`` rows of the previous modulation on this boundary (a warm start
    for the halfspace projection; a caller that modulates nearby commands keeps it)."""
    flat = v_ref if isinstance(v_ref, tuple) else np.asarray(v_ref, dtype=float).reshape(-1)
    m = modulate_floats(vec3(flat), boundary, hint)
    return Modulation(np.array(m.v_star[: len(flat)]), m.status, m.active, m.e_p, m.e_k_hat,
                      m.e_d)


def project_workspace(xi_m: np.ndarray, boundary: Boundary, k_s: float) -> np.ndarray:
    """``P_R(xi)``: the handle position ``xi`` (metres) projected onto the E-DKB region
    ``R = k_s V`` (Euclidean, halfspace) or the star ``rho <= beta(eta)`` (radial), Eq. 30.

    It is Algorithm 1 in joystick units, ``P_R(xi) = k_s v*(xi / k_s)``, so the set point
    ``P_R(xi) / k_s`` is exactly the modulation of ``v_ref = xi / k_s``.
    """
    return k_s * modulate(np.asarray(xi_m, dtype=float) / k_s, boundary).v_star


__all__ = [
    "DISCHARGE",
    "INVALID",
    "PROJECTED",
    "Modulated",
    "Modulation",
    "modulate",
    "modulate_floats",
    "modulate_halfspace",
    "modulate_radial",
    "project_workspace",
]
