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


def _polytope(
    x: np.ndarray, A: np.ndarray, b: np.ndarray, tol: float
) -> tuple[np.ndarray, list[int], bool]:
    """``proj_P(x)`` for ``P = {v : A v <= b}``; returns (point, active rows, feasible)."""
    v = x.copy()
    act: list[int] = []
    u = np.zeros(0)
    if A.shape[0] == 0:
        return v, act, True
    for _ in range(_MAX_STEPS):
        viol = A @ v - b
        p = int(np.argmax(viol))
        if viol[p] <= tol:
            return v, act, True
        a = A[p]
        u_p = 0.0
        while True:
            if act:
                N = A[act]
                try:
                    r = np.linalg.solve(N @ N.T, N @ a)
                except np.linalg.LinAlgError:
                    r = np.linalg.lstsq(N.T, a, rcond=None)[0]
                z = a - N.T @ r
            else:
                r = np.zeros(0)
                z = a
            zz = float(z @ z)
            t_full = (float(a @ v) - b[p]) / zz if zz > 1e-18 else math.inf
            pos = r > 1e-15
            t_drop, j_drop = math.inf, -1
            if pos.any():
                ratios = np.where(pos, u / np.where(pos, r, 1.0), math.inf)
                j_drop = int(np.argmin(ratios))
                t_drop = float(ratios[j_drop])
            if math.isinf(t_full) and math.isinf(t_drop):
                return v, act, False
            if t_full <= t_drop:
                v = v - t_full * z
                u = np.append(u - t_full * r, u_p + t_full)
                act.append(p)
                break
            if zz > 1e-18:
                v = v - t_drop * z
            u = np.delete(u - t_drop * r, j_drop)
            u_p += t_drop
            del act[j_drop]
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


def project_polytope_ball(
    x: np.ndarray, A: np.ndarray, b: np.ndarray, R: float
) -> tuple[np.ndarray, list[int], bool]:
    """Exact ``proj`` onto ``{A v <= b} ∩ {|v| <= R}``; returns (point, active rows, feasible).

    Infeasible problems return ``feasible = False`` and a point of no meaning.
    """
    tol = 1e-12 * max(1.0, R)
    v, act, ok = _polytope(x, A, b, tol)
    if not ok:
        return v, act, False
    if float(v @ v) <= R * R * (1.0 + 1e-12):
        return v, act, True
    v0, _, _ = _polytope(np.zeros_like(x), A, b, tol)
    if float(v0 @ v0) > R * R * (1.0 + 1e-9):
        return v0, [], False
    lo, hi, cur = 0.0, 1.0, act
    best = v0
    for _ in range(80):
        s = _affine_root(x, A, b, cur, R, lo, hi)
        if s is not None:
            vs, act_s, _ = _polytope(s * x, A, b, tol)
            if abs(math.sqrt(float(vs @ vs)) - R) <= 1e-10 * R:
                return _into_ball(vs, R), act_s, True
        mid = 0.5 * (lo + hi)
        vm, cur, _ = _polytope(mid * x, A, b, tol)
        if float(vm @ vm) > R * R:
            hi = mid
        else:
            lo, best = mid, vm
        if hi - lo < 1e-15:
            break
    return _into_ball(best, R), cur, True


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


def project_halfspace(
    x: np.ndarray, A: np.ndarray, b: np.ndarray, R: float, soft: np.ndarray | None = None
) -> Projection:
    """Nearest point to ``x`` in ``{A v <= b, |v| <= R}``, with the fallbacks of SPEC §2.

    When the set is empty, ``soft`` rows (assumptions about unknown bearings) yield first: each
    conflicting one is relaxed to the least value the hard rows allow (a retreat may back into
    a blind sector at the retreat speed and no faster). If the hard rows alone conflict, the
    result minimises their total squared violation, never approaching the nearest return.
    """
    x = np.asarray(x, dtype=float)
    if R <= 0.0:
        return Projection(np.zeros_like(x), (), PROJECTED)
    v, act, ok = project_polytope_ball(x, A, b, R)
    if ok:
        free = not act and float(x @ x) <= R * R * (1.0 + 1e-12)
        return Projection(x.copy() if free else v, tuple(act), FREE if free else PROJECTED)
    soft = np.zeros(A.shape[0], dtype=bool) if soft is None else soft
    hard_idx = np.flatnonzero(~soft)
    A_h, b_h = A[hard_idx], b[hard_idx]
    v_h, act_h, ok_h = project_polytope_ball(x, A_h, b_h, R)
    if ok_h:
        soft_idx = np.flatnonzero(soft)
        b_relaxed = b.copy()
        far = 1e6 * R
        for i in soft_idx[(A[soft_idx] @ v_h) > b[soft_idx]]:
            extreme, _, _ = project_polytope_ball(-far * A[i], A_h, b_h, R)
            b_relaxed[i] = max(b[i], float(A[i] @ extreme))
        v2, act2, ok2 = project_polytope_ball(x, A, b_relaxed, R)
        if ok2:
            return Projection(v2, tuple(act2), YIELDED)
        return Projection(v_h, tuple(int(hard_idx[k]) for k in act_h), YIELDED)
    v = least_violation(x, A_h, b_h, R)
    k = int(np.argmin(b_h))
    excess = float(A_h[k] @ v) - max(float(b_h[k]), 0.0)
    if excess > 0.0:
        v = v - excess * A_h[k]
    return Projection(v, (), INFEASIBLE)
