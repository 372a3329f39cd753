"""The halfspace shape's sets and projections (SPEC §2): the admissible set of a boundary,
settled once per scan, and the exact Euclidean projection onto it each tick.

The core, the projection onto ``{A v <= b, |v| <= R}``, is ``ebsm.polytope`` (a dual
active-set method with the ball handled exactly) or its compiled twin ``ebsm._kernel``, which
gives identical results. Here: which set a boundary projects onto (the set itself, the
measured rows' when assumptions conflict, or the tie set of the least violation within the
no-approach cone when measurements conflict), the yielding of assumptions, and the
least-violation fallback.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from types import ModuleType

import numpy as np

from ebsm import polytope
from ebsm.budget import CALL_UNITS, Budget, OverBudgetError
from ebsm.compact import Compact
from ebsm.geometry import TWO_PI
from ebsm.kernel import COMPILED
from ebsm.polytope import OVER_BUDGET, SOLVED, UNBOUNDED
from ebsm.vec3 import Vec3

FREE, PROJECTED, YIELDED, INFEASIBLE = "free", "projected", "yielded", "infeasible"
BOUNDED = "bounded"
"""Status of a tick whose projection ran out of its budget (:data:`TICK_VISITS`): the set point
is then the admissible point nearest the command on the segment from the set's anchor."""
TICK_VISITS = 1 << 14
"""Row visits one tick's projection may spend: 8 passes over ``ebsm.coarsen.MAX_SET_ROWS``
rows. The shipped scenes take at most 6 passes without a hint, 1 or 2 with the previous
tick's."""
_MAX_NEWTON_STEPS = 50
_MAX_ROOT_STEPS = 80
RELAX_LP_UNITS = 1 << 18
"""Budget units the projections of :func:`relax_soft` may spend, one per raised assumption;
the assumptions still left then are raised to their value at the least-norm admissible
velocity."""
_RELAX_PAD = 1e-9
"""m/s (relative to max(1, R)): a raised assumption is raised this much more than the least
value the measurements allow, so that rounding cannot make the two conflict."""


@dataclasses.dataclass(frozen=True)
class Projection:
    """A projected point, the indices of the constraints active at it, and how it was found.

    ``status``: ``"free"`` (the point was admissible), ``"projected"`` (exact projection),
    ``"yielded"`` (soft constraints gave way to hard ones), ``"infeasible"`` (the hard
    constraints conflict: least total squared violation).
    """

    point: np.ndarray
    active: tuple[int, ...]
    status: str


KERNEL: ModuleType = COMPILED or polytope
"""The projection's core in use: ``ebsm._kernel`` (compiled) or ``ebsm.polytope`` (Python)."""


def _rows(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.ascontiguousarray(A, dtype=float), np.ascontiguousarray(b, dtype=float)


def _paid(budget: Budget | None, outcome: int, visits: int) -> bool:
    """Charge a kernel call to ``budget`` and say whether it solved its problem; raises
    :class:`~ebsm.budget.OverBudgetError` when it ran out (only a budgeted call can)."""
    if budget is not None:
        budget.spend(visits + CALL_UNITS)
    if outcome == OVER_BUDGET:
        raise OverBudgetError("a projection ran out of its budget")
    return outcome == SOLVED


def _polytope(
    x: np.ndarray, A: np.ndarray, b: np.ndarray, tol: float, budget: Budget | None = None
) -> tuple[np.ndarray, list[int], bool]:
    """``proj_P(x)`` for ``P = {v : A v <= b}`` (3-vectors, any row scale): (point, active
    rows, feasible)."""
    A, b = _rows(A, b)
    limit = UNBOUNDED if budget is None else budget.remaining
    v0, v1, v2, act, outcome, visits = KERNEL.polytope(
        (float(x[0]), float(x[1]), float(x[2])), A, b, tol, (), limit)
    return np.array([v0, v1, v2]), list(act), _paid(budget, outcome, visits)


def _as3(x: np.ndarray, A: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Problems in 1 to 3 dimensions padded to 3 (the solver's inner algebra is 3-D)."""
    d = x.size
    if d == 3:
        return np.asarray(x, dtype=float), np.asarray(A, dtype=float).reshape(-1, 3), 3
    if d > 3:
        raise ValueError(f"projection problems have at most 3 dimensions, got {d}")
    x3 = np.zeros(3)
    x3[:d] = x
    A3 = np.zeros((A.shape[0], 3))
    A3[:, :d] = np.asarray(A, dtype=float).reshape(-1, d)
    return x3, A3, d


def project_polytope_ball(
    x: np.ndarray, A: np.ndarray, b: np.ndarray, R: float, budget: Budget | None = None
) -> tuple[np.ndarray, list[int], bool]:
    """Exact ``proj`` onto ``{A v <= b} ∩ {|v| <= R}``; returns (point, active rows, feasible),
    paid from ``budget`` when given (raising :class:`~ebsm.budget.OverBudgetError` past it).

    Infeasible problems return ``feasible = False`` and a point of no meaning.
    """
    x, A, d = _as3(np.asarray(x, dtype=float).reshape(-1), np.asarray(A, dtype=float))
    v, act, ok = _project_polytope_ball(x, A, np.asarray(b, dtype=float), R, budget)
    return v[:d], act, ok


def _project_polytope_ball(
    x: np.ndarray, A: np.ndarray, b: np.ndarray, R: float, budget: Budget | None = None
) -> tuple[np.ndarray, list[int], bool]:
    A, b = _rows(A, b)
    limit = UNBOUNDED if budget is None else budget.remaining
    v0, v1, v2, act, outcome, visits = KERNEL.polytope_ball(
        (float(x[0]), float(x[1]), float(x[2])), A, b, float(R), (), limit)
    return np.array([v0, v1, v2]), list(act), _paid(budget, outcome, visits)


def _into_ball(v: np.ndarray, R: float) -> np.ndarray:
    """``v`` scaled back onto the ball when rounding left it a hair outside."""
    n = math.sqrt(float(v @ v))
    return v * (R / n) if n > R else v


def planar_cone_rows(C: np.ndarray) -> np.ndarray:
    """Rows describing the same cone ``{v : C v <= 0}`` as ``C``, fewer where that is exact.

    When every row lies in the horizontal plane (a planar scan) the cone's horizontal section
    is fixed by the two rows that border the widest angular gap between the rows: a wedge
    when that gap exceeds 180 degrees, the vertical axis alone (``±x``, ``±y`` rows) when it
    does not. Other rows are returned as they are.
    """
    if C.shape[0] <= 2 or float(np.abs(C[:, 2]).max()) > 1e-12:
        return C
    ang = np.sort(np.arctan2(C[:, 1], C[:, 0]))
    gaps = np.diff(np.append(ang, ang[0] + TWO_PI))
    j = int(np.argmax(gaps))
    if gaps[j] < math.pi - 1e-12:
        return np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]])
    ends = (ang[j], ang[(j + 1) % ang.size])
    return np.array([[math.cos(a), math.sin(a), 0.0] for a in ends])


def _cone_qp(H: np.ndarray, g: np.ndarray, C: np.ndarray, R: float, budget: Budget | None
             ) -> np.ndarray:
    """``argmin 1/2 v'Hv - g'v`` over ``{C v <= 0, |v| <= R}`` for a 3 x 3 positive definite
    ``H``: with ``H = L L'`` and ``v = L^-T w`` it is the projection of ``L^-1 g`` onto a
    polyhedral cone; when that lands outside the ball, ``H + nu I`` for the ``nu >= 0`` at which
    the norm reaches ``R`` (the norm falls with ``nu``; safeguarded secant on ``1/|v|``)."""
    eye = np.eye(3)
    zeros = np.zeros(C.shape[0])

    def solve(nu: float) -> np.ndarray:
        L = np.linalg.cholesky(H + nu * eye)
        Lt_inv = np.linalg.inv(L).T
        if budget is not None:
            budget.pass_over(C.shape[0])  # the cone's rows in the new coordinates
        w, _, _ = _polytope(np.linalg.solve(L, g), C @ Lt_inv, zeros, 1e-15, budget)
        return Lt_inv @ w

    v = solve(0.0)
    norm = math.sqrt(float(v @ v))
    if norm <= R:
        return v
    lo, hi = 0.0, math.sqrt(float(g @ g)) / max(R, 1e-300) + 1.0
    f_lo = 1.0 / norm - 1.0 / R
    best = solve(hi)
    n_hi = math.sqrt(float(best @ best))
    f_hi = (1.0 / n_hi if n_hi > 0 else math.inf) - 1.0 / R
    for _ in range(_MAX_ROOT_STEPS):
        if f_hi <= 1e-12 / R or hi - lo <= 1e-15 * max(1.0, hi):
            break
        nu = hi - f_hi * (hi - lo) / (f_hi - f_lo) if math.isfinite(f_hi) else 0.5 * (lo + hi)
        if not lo < nu < hi:
            nu = 0.5 * (lo + hi)
        v = solve(nu)
        n = math.sqrt(float(v @ v))
        f = (1.0 / n if n > 0 else math.inf) - 1.0 / R
        if f < 0.0:
            lo, f_lo = nu, f
        else:
            hi, f_hi, best = nu, f, v
    return _into_ball(best, R)


def _violation_cost(A: np.ndarray, b: np.ndarray, v: np.ndarray, mu: float,
                    budget: Budget | None) -> float:
    if budget is not None:
        budget.pass_over(A.shape[0])
    e = np.maximum(A @ v - b, 0.0)
    return 0.5 * float(e @ e) + 0.5 * mu * float(v @ v)


def least_violation(A: np.ndarray, b: np.ndarray, C: np.ndarray, R: float,
                    budget: Budget | None = None) -> np.ndarray:
    """A minimiser of the total squared violation ``sum (A v - b)_+^2`` over the velocities
    that approach nothing ``C`` stands for (``C v <= 0``) within ``|v| <= R`` (SPEC §2, an
    empty admissible set); the one of least norm among equals (a 1e-12 Tikhonov term).

    Semi-smooth Newton from ``v = 0`` (in the set): each step minimises the quadratic that
    holds on the current violated rows over the same set exactly (:func:`_cone_qp`), with
    backtracking on the true cost. It does not depend on the command: it is computed once
    per boundary; :func:`tie_set` then gives the set of its equals. Every pass is paid from
    ``budget``.
    """
    mu = 1e-12
    v = np.zeros(3)
    f = _violation_cost(A, b, v, mu, budget)
    for _ in range(_MAX_NEWTON_STEPS):
        if budget is not None:
            budget.pass_over(A.shape[0], 3)  # the violated rows and their normal matrix
        J = (A @ v - b) > 0.0
        AJ = A[J]
        cand = _cone_qp(AJ.T @ AJ + mu * np.eye(3), AJ.T @ b[J], C, R, budget)
        step = cand - v
        t, f_new = 1.0, _violation_cost(A, b, cand, mu, budget)
        while f_new > f + 1e-18 and t > 1e-8:
            t *= 0.5
            cand = v + t * step
            f_new = _violation_cost(A, b, cand, mu, budget)
        if f_new > f + 1e-18:
            break
        converged = float(np.abs(cand - v).max()) <= 1e-14 * max(1.0, R)
        v, f = cand, f_new
        if converged:
            break
    return v


def tie_set(
    A: np.ndarray, b: np.ndarray, C: np.ndarray, R: float, v0: np.ndarray,
    budget: Budget | None = None,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Rows ``(A', b')`` of every velocity as good as ``v0`` (:func:`least_violation`), so
    that the command's nearest one among them is a projection; None when ``v0`` is the only
    one.

    All minimisers of a sum of ``(t)_+^2`` terms share the violation of each row violated at
    one of them (the function is strictly convex on ``t > 0``): so they are the velocities of
    ``{C v <= 0, |v| <= R}`` on which the violated rows take the values they take at ``v0``
    (an affine subspace, written as two rows per direction of their span) and no other row is
    violated.
    """
    if budget is not None:
        budget.pass_over(A.shape[0] + C.shape[0], 4)
    viol = A @ v0 - b
    tol = 1e-10 * max(1.0, R)
    J0 = viol > tol
    AJ = A[J0]
    w, Q = np.linalg.eigh(AJ.T @ AJ)
    span = Q[:, w > 1e-9 * max(float(w.max()), 1e-300)].T
    if span.shape[0] == 3:
        return None
    c = span @ v0
    eps = 1e-12 * max(1.0, R)
    rest = ~J0
    return (
        np.concatenate((span, -span, A[rest], C)),
        np.concatenate((c + eps, eps - c, np.maximum(b[rest], (A @ v0)[rest]),
                        np.maximum(C @ v0, 0.0))),
    )


def relax_soft(A: np.ndarray, b: np.ndarray, R: float, soft: np.ndarray,
               budget: Budget | None = None) -> np.ndarray:
    """Bounds where each ``soft`` row that conflicts with the hard rows (within ``|v| <= R``)
    is raised to the least value they allow: ``max(b_i, min over hard ∩ ball of <a_i, v>)``.

    This is how assumptions about unknown bearings yield to measurements (SPEC §2): a retreat
    may back into a blind sector at the retreat speed and no faster. It depends on the
    boundary alone, so it is done once per scan, not once per tick. Each raised row costs one
    projection, paid from ``budget``; once they have spent ``RELAX_LP_UNITS`` (hundreds of
    conflicting rows: an unknown bearing per beam of a wide scan under the "strict" policy),
    each row left is raised instead to its value at the least-norm velocity the hard rows
    allow, ``<a_i, v0>``: never less than the least value, so those rows hold at ``v0``.
    """
    b = np.asarray(b, dtype=float)
    soft_idx = np.flatnonzero(soft)
    if soft_idx.size == 0:
        return b
    x, A3, _ = _as3(np.zeros(np.asarray(A).shape[1]), np.asarray(A, dtype=float))
    hard_idx = np.flatnonzero(~soft)
    A_h, b_h = A3[hard_idx], b[hard_idx]
    v0, _, ok = _project_polytope_ball(x, A_h, b_h, R, budget)
    if not ok:
        return b
    if budget is not None:
        budget.pass_over(soft_idx.size)
    pad = _RELAX_PAD * max(1.0, R)
    at_v0 = A3[soft_idx] @ v0
    conflicting = at_v0 > b[soft_idx] + 1e-12 * max(1.0, R)
    out = b.copy()
    far = 1e6 * R
    start = 0 if budget is None else budget.used
    for k in np.flatnonzero(conflicting):
        i = soft_idx[k]
        if budget is not None and budget.used - start > RELAX_LP_UNITS:
            out[i] = max(b[i], float(at_v0[k]) + pad)
            continue
        extreme, _, ok_i = _project_polytope_ball(-far * A3[i], A_h, b_h, R, budget)
        if ok_i:
            out[i] = max(b[i], float(A3[i] @ extreme) + pad)
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class Admissible(Compact):
    """The set the halfspace shape projects onto, fixed once per boundary (SPEC §2).

    Which set that is depends on the boundary alone, not on the command, so it is settled
    when the boundary is built and each tick is one exact projection onto it:

    - ``regime = "projected"``: every row holds somewhere in the ball; the set is
      ``{A v <= b, |v| <= R}`` itself;
    - ``"yielded"``: the assumed rows conflict with the measured ones even after relaxing;
      the set is the measured rows' alone;
    - ``"infeasible"``: the measured rows conflict; the set is that of the velocities of least
      total squared violation that approach no measured return inside ``d_sf``
      (:func:`least_violation`, :func:`tie_set`), or the single ``point`` when only one is.

    ``A``/``b`` are the rows of the set (rows that cannot bind within the ball, ``b_i >= R
    |a_i|``, left out); ``R`` the radius; ``anchor`` a velocity of the set (the least-norm
    one, or the least violation), from which a tick that runs out of its budget goes toward
    the command as far as the set allows.
    """

    A: np.ndarray
    b: np.ndarray
    R: float
    regime: str
    point: np.ndarray | None = None
    anchor: Vec3 = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("A", "b"):
            a = getattr(self, name)
            if not (a.flags.c_contiguous and a.dtype == np.float64):
                object.__setattr__(self, name, np.ascontiguousarray(a, dtype=float))


def _extent(b: np.ndarray) -> tuple[float, float]:
    """``(b.min(), b.max())`` of a non-empty vector, in one pass when compiled."""
    if COMPILED is not None and b.flags.c_contiguous and b.dtype == np.float64:
        lo, hi = COMPILED.extent(b)
        return lo, hi
    return float(b.min()), float(b.max())


def _within_ball(A: np.ndarray, b: np.ndarray, R: float, unit: bool = False
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The rows that can bind within the ball ``|v| <= R`` (``b_i < R |a_i|``; ``unit``: the
    rows are unit vectors, as a boundary's bearings are)."""
    if b.size == 0:
        return A, b
    if unit:
        if _extent(b)[1] < R:
            return A, b
        keep = b < R
    else:
        keep = b < R * np.sqrt(np.einsum("ij,ij->i", A, A))
        if keep.all():
            return A, b
    return A[keep], b[keep]


def _least_norm(A: np.ndarray, b: np.ndarray, R: float, budget: Budget | None
                ) -> Vec3 | None:
    """The velocity of least norm of ``{A v <= b, |v| <= R}``; None when that set is empty."""
    if A.shape[0] == 0 or _extent(b)[0] >= 0.0:
        return (0.0, 0.0, 0.0)
    v, _, ok = _project_polytope_ball(np.zeros(3), A, b, R, budget)
    return (float(v[0]), float(v[1]), float(v[2])) if ok else None


def admissible_set(
    A: np.ndarray, b: np.ndarray, R: float, soft: np.ndarray | None = None, unit: bool = False,
    budget: Budget | None = None,
) -> Admissible:
    """The :class:`Admissible` of 3-D rows ``A v <= b`` (``soft`` marks the assumed rows,
    already relaxed: :func:`relax_soft`; ``unit``: the rows are unit vectors) within
    ``|v| <= R``; every projection and pass is paid from ``budget``."""
    A = np.asarray(A, dtype=float).reshape(-1, 3)
    b = np.asarray(b, dtype=float)
    if R <= 0.0:
        return Admissible(np.zeros((0, 3)), np.zeros(0), 0.0, PROJECTED, np.zeros(3))
    lo, hi = _extent(b) if b.size else (0.0, 0.0)
    if lo >= 0.0:  # v = 0 holds every row: the common case, in one pass
        A_all, b_all = (A, b) if unit and hi < R else _within_ball(A, b, R, unit)
        return Admissible(A_all, b_all, R, PROJECTED)
    A_all, b_all = _within_ball(A, b, R, unit)
    anchor = _least_norm(A_all, b_all, R, budget)
    if anchor is not None:
        return Admissible(A_all, b_all, R, PROJECTED, anchor=anchor)
    hard = np.ones(b.size, dtype=bool) if soft is None else ~np.asarray(soft, dtype=bool)
    A_h, b_h = A[hard], b[hard]
    if soft is not None and soft.any():
        A_k, b_k = _within_ball(A_h, b_h, R, unit)
        anchor = _least_norm(A_k, b_k, R, budget)
        if anchor is not None:
            return Admissible(A_k, b_k, R, YIELDED, anchor=anchor)
    cone = planar_cone_rows(A_h[b_h < 0.0])
    v0 = least_violation(A_h, b_h, cone, R, budget)
    anchor = (float(v0[0]), float(v0[1]), float(v0[2]))
    rows = tie_set(A_h, b_h, cone, R, v0, budget)
    if rows is None:
        return Admissible(np.zeros((0, 3)), np.zeros(0), R, INFEASIBLE, v0, anchor)
    A_s, b_s = _within_ball(*rows, R)
    alone = _least_norm(A_s, b_s, R, budget) is None
    return Admissible(A_s, b_s, R, INFEASIBLE, v0 if alone else None, anchor)


def _toward(x: Vec3, adm: Admissible) -> Vec3:
    """The point of ``adm`` nearest ``x`` on the segment from its anchor to ``x`` (clipped
    to the ball): admissible, in one pass over the rows (a tick over its budget)."""
    R = adm.R
    n2 = x[0] * x[0] + x[1] * x[1] + x[2] * x[2]
    if n2 > R * R:
        k = R / math.sqrt(n2)
        x = (x[0] * k, x[1] * k, x[2] * k)
    p = adm.anchor
    t = KERNEL.segment_reach(p, x, adm.A, adm.b)
    return (p[0] + t * (x[0] - p[0]), p[1] + t * (x[1] - p[1]), p[2] + t * (x[2] - p[2]))


def project_admissible(
    x: Vec3, adm: Admissible, hint: Sequence[int] = (), budget: int = TICK_VISITS
) -> tuple[Vec3, tuple[int, ...], str]:
    """The nearest point to ``x`` (a 3-tuple of floats) of ``adm``, its active rows and its
    status (``free``: ``x`` itself); ``hint``, the active rows of a nearby earlier projection
    onto the same set (the previous tick), is tried first. The 1 kHz path: plain floats.

    The projection may visit ``budget`` rows; one that needs more (never seen on a real
    scan) gives :data:`BOUNDED` and the admissible point of :func:`_toward` instead."""
    point = adm.point
    if point is not None:
        return (float(point[0]), float(point[1]), float(point[2])), (), adm.regime
    v0, v1, v2, act, outcome, _ = KERNEL.polytope_ball(x, adm.A, adm.b, adm.R, hint, budget)
    if outcome != SOLVED:  # over budget, or rounding at the edge of a set that holds a point
        return _toward(x, adm), (), BOUNDED
    if adm.regime == PROJECTED:
        R = adm.R
        if not act and x[0] * x[0] + x[1] * x[1] + x[2] * x[2] <= R * R * (1.0 + 1e-12):
            return x, act, FREE
        return (v0, v1, v2), act, PROJECTED
    return (v0, v1, v2), act, adm.regime


def project_halfspace(
    x: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    R: float,
    soft: np.ndarray | None = None,
    relaxed: bool = False,
    hint: Sequence[int] = (),
) -> Projection:
    """Nearest point to ``x`` in ``{A v <= b, |v| <= R}``, with the fallbacks of SPEC §2.

    When the set is empty, ``soft`` rows (assumptions about unknown bearings) yield first:
    each conflicting one is raised to the least value the hard rows allow (:func:`relax_soft`;
    pass ``relaxed=True`` when ``b`` already went through it, as a Boundary's bounds do); if
    they still conflict they are dropped; if the hard rows alone conflict, the result
    minimises their total squared violation within the ball and without approaching any hard
    row with ``b_i < 0`` (a return inside ``d_sf``), then the distance to ``x``.
    A one-off call; a boundary prepares its set once (:func:`admissible_set`).
    """
    x0 = np.asarray(x, dtype=float).reshape(-1)
    x3, A3, d = _as3(x0, np.asarray(A, dtype=float))
    b = np.asarray(b, dtype=float)
    soft_mask = None if soft is None else np.asarray(soft, dtype=bool)
    raised = None
    if soft_mask is not None and soft_mask.any() and not relaxed:
        b_relaxed = relax_soft(A3, b, R, soft_mask)
        raised, b = b_relaxed > b, b_relaxed
    v, active, status = project_admissible(
        (float(x3[0]), float(x3[1]), float(x3[2])), admissible_set(A3, b, R, soft_mask),
        tuple(hint), UNBOUNDED)
    point = np.array(v)
    if status == PROJECTED and raised is not None and raised.any():
        tol = 1e-9 * max(1.0, R)
        if np.any(A3[raised] @ point >= b[raised] - tol):
            status = YIELDED  # a raised assumption binds
    return Projection(point[:d], active, status)
