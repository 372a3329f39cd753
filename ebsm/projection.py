"""Euclidean projection onto ``{v : A v <= b, |v| <= R}``, exact, for the halfspace shape.

The polytope part is a dual active-set method (Goldfarb and Idnani 1983) specialised to the
identity Hessian: it starts from the unconstrained point and adds the most violated
constraint until none is, so its cost is a few matrix-vector products over all bearings and
tiny (at most 3 x 3) solves. The ball ``|v| <= R`` is handled exactly through the
parametrisation ``argmin_{P∩B} |v - x| = proj_P(s x)`` for the ``s`` in (0, 1] at which the
norm reaches ``R`` (the Lagrangian of the ball constraint scales the target point).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

FREE, PROJECTED, YIELDED, INFEASIBLE = "free", "projected", "yielded", "infeasible"
_MAX_STEPS = 400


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


def _dot(a: list[float], b: list[float]) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _gram_solve(normals: list[list[float]], a: list[float]) -> list[float] | None:
    """``(N N')^{-1} N a`` for at most three active normals (rows of N), in plain floats."""
    return _gram_apply(normals, [_dot(n, a) for n in normals])


def _gram_apply(normals: list[list[float]], rhs: list[float]) -> list[float] | None:
    """``(N N')^{-1} rhs`` for at most three normals (rows of N), in plain floats; None when
    they are dependent."""
    q = len(normals)
    if q == 1:
        g = _dot(normals[0], normals[0])
        return [rhs[0] / g] if g > 0.0 else None
    g = [[_dot(ni, nj) for nj in normals] for ni in normals]
    if q == 2:
        det = g[0][0] * g[1][1] - g[0][1] * g[1][0]
        if abs(det) < 1e-300:
            return None
        return [
            (rhs[0] * g[1][1] - g[0][1] * rhs[1]) / det,
            (g[0][0] * rhs[1] - g[1][0] * rhs[0]) / det,
        ]
    c00 = g[1][1] * g[2][2] - g[1][2] * g[2][1]
    c01 = g[1][2] * g[2][0] - g[1][0] * g[2][2]
    c02 = g[1][0] * g[2][1] - g[1][1] * g[2][0]
    det = g[0][0] * c00 + g[0][1] * c01 + g[0][2] * c02
    if abs(det) < 1e-300:
        return None
    inv = [
        [c00, g[0][2] * g[2][1] - g[0][1] * g[2][2], g[0][1] * g[1][2] - g[0][2] * g[1][1]],
        [c01, g[0][0] * g[2][2] - g[0][2] * g[2][0], g[0][2] * g[1][0] - g[0][0] * g[1][2]],
        [c02, g[0][1] * g[2][0] - g[0][0] * g[2][1], g[0][0] * g[1][1] - g[0][1] * g[1][0]],
    ]
    return [(inv[i][0] * rhs[0] + inv[i][1] * rhs[1] + inv[i][2] * rhs[2]) / det for i in range(3)]


def _verify(
    x: np.ndarray, A: np.ndarray, b: np.ndarray, rows: Sequence[int], tol: float
) -> np.ndarray | None:
    """The projection of ``x`` if ``rows`` is its active set (KKT: on their planes, multipliers
    >= 0, every row satisfied), else None: one matrix-vector product for a good guess."""
    if not rows or len(rows) > 3 or max(rows) >= A.shape[0]:
        return None
    w = x.tolist()
    normals = [A[i].tolist() for i in rows]
    u = _gram_apply(normals, [_dot(n, w) - float(b[i]) for n, i in zip(normals, rows, strict=True)])
    if u is None or min(u) < -1e-12:
        return None
    v = np.array([w[k] - sum(u[j] * normals[j][k] for j in range(len(u))) for k in range(3)])
    return v if float((A @ v - b).max()) <= tol else None


def _polytope(
    x: np.ndarray, A: np.ndarray, b: np.ndarray, tol: float, hint: Sequence[int] = ()
) -> tuple[np.ndarray, list[int], bool]:
    """``proj_P(x)`` for ``P = {v : A v <= b}`` (3-vectors); returns (point, active rows,
    feasible). A ``hint`` (the active set of a nearby problem) is checked first; otherwise one
    matrix-vector product per added constraint, the rest in plain floats."""
    if A.shape[0] == 0:
        return x.copy(), [], True
    if hint:
        warm = _verify(x, A, b, hint, tol)
        if warm is not None:
            return warm, list(hint), True
    v = x.copy()
    w = v.tolist()
    act: list[int] = []
    normals: list[list[float]] = []
    u: list[float] = []
    for _ in range(_MAX_STEPS):
        viol = A @ v - b
        p = int(viol.argmax())
        if viol[p] <= tol:
            return v, act, True
        a = A[p].tolist()
        bp = float(b[p])
        u_p = 0.0
        while True:
            if normals:
                r = _gram_solve(normals, a)
                if r is None:
                    return v, act, False
                z = (
                    [0.0, 0.0, 0.0]
                    if len(normals) == 3
                    else [a[k] - sum(r[j] * normals[j][k] for j in range(len(r))) for k in range(3)]
                )
            else:
                r = []
                z = a
            zz = _dot(z, z)
            t_full = (_dot(a, w) - bp) / zz if zz > 1e-18 else math.inf
            t_drop, j_drop = math.inf, -1
            for j, rj in enumerate(r):
                if rj > 1e-15 and u[j] / rj < t_drop:
                    t_drop, j_drop = u[j] / rj, j
            if math.isinf(t_full) and math.isinf(t_drop):
                return v, act, False
            if t_full <= t_drop:
                w = [w[k] - t_full * z[k] for k in range(3)]
                u = [uj - t_full * rj for uj, rj in zip(u, r, strict=True)] + [u_p + t_full]
                act.append(p)
                normals.append(a)
                break
            if zz > 1e-18:
                w = [w[k] - t_drop * z[k] for k in range(3)]
            u = [uj - t_drop * rj for uj, rj in zip(u, r, strict=True)]
            u_p += t_drop
            del u[j_drop], act[j_drop], normals[j_drop]
        v = np.array(w)
    return v, act, False


def _affine_root(
    x: np.ndarray, A: np.ndarray, b: np.ndarray, act: list[int], R: float, lo: float, hi: float
) -> float | None:
    """The ``s`` in [lo, hi] at which ``|proj(s x)| = R`` if the active set ``act`` held."""
    if act:
        N = A[act]
        G = N @ N.T
        try:
            w = x - N.T @ np.linalg.solve(G, N @ x)
            c = N.T @ np.linalg.solve(G, b[act])
        except np.linalg.LinAlgError:
            return None
    else:
        w, c = x, np.zeros_like(x)
    qa, qb, qc = float(w @ w), 2.0 * float(w @ c), float(c @ c) - R * R
    if qa <= 1e-300:
        return None
    disc = qb * qb - 4.0 * qa * qc
    if disc < 0:
        return None
    s = (-qb + math.sqrt(disc)) / (2.0 * qa)
    return s if lo - 1e-12 <= s <= hi + 1e-12 else None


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
    x: np.ndarray, A: np.ndarray, b: np.ndarray, R: float
) -> tuple[np.ndarray, list[int], bool]:
    """Exact ``proj`` onto ``{A v <= b} ∩ {|v| <= R}``; returns (point, active rows, feasible).

    Infeasible problems return ``feasible = False`` and a point of no meaning.
    """
    x, A, d = _as3(np.asarray(x, dtype=float).reshape(-1), np.asarray(A, dtype=float))
    v, act, ok = _project_polytope_ball(x, A, np.asarray(b, dtype=float), R)
    return v[:d], act, ok


def _project_polytope_ball(
    x: np.ndarray, A: np.ndarray, b: np.ndarray, R: float, hint: Sequence[int] = ()
) -> tuple[np.ndarray, list[int], bool]:
    tol = 1e-12 * max(1.0, R)
    v, act, ok = _polytope(x, A, b, tol, hint)
    if not ok:
        return v, act, False
    if float(v @ v) <= R * R * (1.0 + 1e-12):
        return v, act, True
    lo, hi = 0.0, 1.0
    best: np.ndarray | None = None
    best_act: list[int] = []
    root = _affine_root(x, A, b, act, R, lo, hi)
    s = root if root is not None and lo < root < hi else 0.5
    for _ in range(80):
        vs, act_s, _ = _polytope(s * x, A, b, tol, act)
        n = math.sqrt(float(vs @ vs))
        if abs(n - R) <= 1e-10 * R:
            return _into_ball(vs, R), act_s, True
        if n > R:
            hi = min(hi, s)
        else:
            lo = max(lo, s)
            best, best_act = vs, act_s
        if hi - lo < 1e-15:
            break
        act = act_s
        root = _affine_root(x, A, b, act_s, R, lo, hi)
        s = root if root is not None and lo < root < hi else 0.5 * (lo + hi)
    if best is None:
        v0, act0, _ = _polytope(np.zeros_like(x), A, b, tol)
        if float(v0 @ v0) > R * R * (1.0 + 1e-9):
            return v0, [], False
        best, best_act = v0, act0
    return _into_ball(best, R), best_act, True


def _into_ball(v: np.ndarray, R: float) -> np.ndarray:
    """``v`` scaled back onto the ball when rounding left it a hair outside."""
    n = math.sqrt(float(v @ v))
    return v * (R / n) if n > R else v


def least_violation(x: np.ndarray, A: np.ndarray, b: np.ndarray, R: float) -> np.ndarray:
    """Minimiser of the total squared violation ``sum (A v - b)_+^2`` within ``|v| <= R``,
    then of the distance to ``x`` (a tiny Tikhonov term); semi-smooth Newton with backtracking."""
    mu = 1e-9
    d = x.size

    def cost(v: np.ndarray) -> float:
        e = np.maximum(A @ v - b, 0.0)
        return 0.5 * float(e @ e) + 0.5 * mu * float((v - x) @ (v - x))

    v = _into_ball(x.copy(), R)
    f = cost(v)
    for _ in range(60):
        J = (A @ v - b) > -1e-12
        AJ = A[J]
        H = AJ.T @ AJ + mu * np.eye(d)
        g = AJ.T @ b[J] + mu * x
        cand = _ball_solve(H, g, R)
        step = cand - v
        t, f_new = 1.0, cost(cand)
        while f_new > f + 1e-18 and t > 1e-6:
            t *= 0.5
            cand = v + t * step
            f_new = cost(cand)
        if f_new > f + 1e-18:
            break
        converged = float(np.abs(cand - v).max()) <= 1e-13 * max(1.0, R)
        v, f = cand, f_new
        if converged:
            break
    return _into_ball(v, R)


def _ball_solve(H: np.ndarray, g: np.ndarray, R: float) -> np.ndarray:
    """Minimiser of ``1/2 v'Hv - g'v`` within ``|v| <= R`` (H symmetric positive definite)."""
    v = np.linalg.solve(H, g)
    if float(v @ v) <= R * R:
        return v
    lam, Q = np.linalg.eigh(H)
    q = Q.T @ g
    lo, hi = 0.0, float(np.linalg.norm(g)) / max(R, 1e-300) + 1.0
    for _ in range(200):
        nu = 0.5 * (lo + hi)
        n2 = float(np.sum((q / (lam + nu)) ** 2))
        if n2 > R * R:
            lo = nu
        else:
            hi = nu
        if hi - lo <= 1e-15 * max(1.0, hi):
            break
    return _into_ball(Q @ (q / (lam + hi)), R)


def relax_soft(A: np.ndarray, b: np.ndarray, R: float, soft: np.ndarray) -> np.ndarray:
    """Bounds where each ``soft`` row that conflicts with the hard rows (within ``|v| <= R``)
    is raised to the least value they allow: ``max(b_i, min over hard ∩ ball of <a_i, v>)``.

    This is how assumptions about unknown bearings yield to measurements (SPEC §2): a retreat
    may back into a blind sector at the retreat speed and no faster. It depends on the
    boundary alone, so it is done once per scan, not once per tick.
    """
    b = np.asarray(b, dtype=float)
    soft_idx = np.flatnonzero(soft)
    if soft_idx.size == 0:
        return b
    x, A3, _ = _as3(np.zeros(np.asarray(A).shape[1]), np.asarray(A, dtype=float))
    hard_idx = np.flatnonzero(~soft)
    A_h, b_h = A3[hard_idx], b[hard_idx]
    v0, _, ok = _project_polytope_ball(x, A_h, b_h, R)
    if not ok:
        return b
    out = b.copy()
    far = 1e6 * R
    for i in soft_idx[(A3[soft_idx] @ v0) > b[soft_idx] + 1e-12 * max(1.0, R)]:
        extreme, _, ok_i = _project_polytope_ball(-far * A3[i], A_h, b_h, R)
        if ok_i:
            out[i] = max(b[i], float(A3[i] @ extreme))
    return out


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

    ``hint``, the active rows of a nearby earlier problem (the previous tick), is tried first.
    When the set is empty, ``soft`` rows (assumptions about unknown bearings) yield first:
    each conflicting one is raised to the least value the hard rows allow (:func:`relax_soft`;
    pass ``relaxed=True`` when ``b`` already went through it, as a Boundary's bounds do); if
    they still conflict they are dropped; if the hard rows alone conflict, the result minimises
    their total squared violation within the ball, never approaching the nearest return.
    """
    x0 = np.asarray(x, dtype=float).reshape(-1)
    x, A, d = _as3(x0, np.asarray(A, dtype=float))
    b = np.asarray(b, dtype=float)
    p = _project_halfspace(x, A, b, R, soft, relaxed, hint)
    return Projection(p.point[:d], p.active, p.status)


def _project_halfspace(
    x: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    R: float,
    soft: np.ndarray | None,
    relaxed: bool,
    hint: Sequence[int] = (),
) -> Projection:
    if R <= 0.0:
        return Projection(np.zeros_like(x), (), PROJECTED)
    v, act, ok = _project_polytope_ball(x, A, b, R, hint)
    if ok:
        free = not act and float(x @ x) <= R * R * (1.0 + 1e-12)
        return Projection(x.copy() if free else v, tuple(act), FREE if free else PROJECTED)
    soft = np.zeros(A.shape[0], dtype=bool) if soft is None else soft
    if soft.any() and not relaxed:
        v, act, ok = _project_polytope_ball(x, A, relax_soft(A, b, R, soft), R)
        if ok:
            return Projection(v, tuple(act), YIELDED)
    hard_idx = np.flatnonzero(~soft)
    A_h, b_h = A[hard_idx], b[hard_idx]
    if soft.any():
        v_h, act_h, ok_h = _project_polytope_ball(x, A_h, b_h, R)
        if ok_h:
            return Projection(v_h, tuple(int(hard_idx[k]) for k in act_h), YIELDED)
    v = least_violation(x, A_h, b_h, R)
    k = int(np.argmin(b_h))
    excess = float(A_h[k] @ v) - max(float(b_h[k]), 0.0)
    if excess > 0.0:
        v = v - excess * A_h[k]
    return Projection(v, (), INFEASIBLE)
