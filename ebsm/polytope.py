"""The exact Euclidean projection onto ``{A v <= b}`` and onto ``{A v <= b, |v| <= R}`` in 3-D:
the hot core of the halfspace shape, in plain floats.

A dual active-set method (Goldfarb and Idnani 1983) specialised to the identity Hessian: from
the unconstrained point it adds the most violated row until none is, each step a pass over the
rows and at most a 3 x 3 solve. The ball is handled exactly through ``argmin_{P∩B} |v - x| =
proj_P(s x)`` for the ``s`` in (0, 1] at which the norm reaches ``R``. A ``hint`` (the active
rows of a nearby earlier problem: the previous tick) is checked first, by its KKT conditions.

Two implementations give identical results, bit for bit: the compiled ``ebsm._kernel`` (built
by ``pip install`` where a C compiler is found) and this module's Python, used otherwise.
Identical because every floating-point operation is written in the same order in both (a row's
violation is ``((a0 v0 + a1 v1) + a2 v2) - b``, the same in numpy's elementwise passes and in
C compiled without contraction to fused multiply-adds), ties go to the first row, and every
branch is the same. ``tests/test_kernel.py`` checks the two against each other.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

MAX_STEPS = 400
"""Rows added at most in one polytope projection (a bound; real problems take a handful)."""
ROOT_STEPS = 80
"""Scalings ``s`` tried at most when the ball binds."""
UNBOUNDED = 2**62
"""A visit budget that never runs out (one-off problems)."""

EMPTY, SOLVED, OVER_BUDGET = 0, 1, 2
"""Outcomes: the set is empty (the point is of no meaning), the projection was found, or it
would have needed more row visits than its budget (the point is of no meaning either)."""

Vec = tuple[float, float, float]
Result = tuple[float, float, float, tuple[int, ...], int, int]
"""(v0, v1, v2, active rows, outcome, row visits spent)."""


class _Work:
    """Row visits spent against a budget: every pass over the rows is paid before it runs."""

    __slots__ = ("budget", "visits")

    def __init__(self, budget: int) -> None:
        self.budget = budget
        self.visits = 0

    def afford(self, rows: int) -> bool:
        """Pay for one pass over ``rows`` rows; False (nothing paid) when it would overrun."""
        if self.visits + rows > self.budget:
            return False
        self.visits += rows
        return True


def _dot(a: Sequence[float], b: Sequence[float]) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _gram_apply(normals: list[list[float]], rhs: list[float]) -> list[float] | None:
    """``(N N')^{-1} rhs`` for at most three normals (rows of N); None when dependent."""
    q = len(normals)
    if q == 1:
        g = _dot(normals[0], normals[0])
        return [rhs[0] / g] if g > 0.0 else None
    g = [[_dot(ni, nj) for nj in normals] for ni in normals]
    if q == 2:
        det = g[0][0] * g[1][1] - g[0][1] * g[1][0]
        if abs(det) < 1e-300:
            return None
        return [(rhs[0] * g[1][1] - g[0][1] * rhs[1]) / det,
                (g[0][0] * rhs[1] - g[1][0] * rhs[0]) / det]
    c00 = g[1][1] * g[2][2] - g[1][2] * g[2][1]
    c01 = g[1][2] * g[2][0] - g[1][0] * g[2][2]
    c02 = g[1][0] * g[2][1] - g[1][1] * g[2][0]
    det = g[0][0] * c00 + g[0][1] * c01 + g[0][2] * c02
    if abs(det) < 1e-300:
        return None
    i0 = (c00, g[0][2] * g[2][1] - g[0][1] * g[2][2], g[0][1] * g[1][2] - g[0][2] * g[1][1])
    i1 = (c01, g[0][0] * g[2][2] - g[0][2] * g[2][0], g[0][2] * g[1][0] - g[0][0] * g[1][2])
    i2 = (c02, g[0][1] * g[2][0] - g[0][0] * g[2][1], g[0][0] * g[1][1] - g[0][1] * g[1][0])
    return [(i[0] * rhs[0] + i[1] * rhs[1] + i[2] * rhs[2]) / det for i in (i0, i1, i2)]


def _combine(w: Sequence[float], coef: Sequence[float], normals: list[list[float]]) -> list[float]:
    """``w - sum_j coef_j normals_j``, summed in row order from 0.0."""
    out = []
    for k in range(3):
        s = 0.0
        for j in range(len(coef)):
            s = s + coef[j] * normals[j][k]
        out.append(w[k] - s)
    return out


def _worst(A: np.ndarray, b: np.ndarray, v: Sequence[float]) -> tuple[int, float]:
    """The most violated row at ``v`` (the first of equals) and its violation."""
    viol = A[:, 0] * v[0] + A[:, 1] * v[1] + A[:, 2] * v[2] - b
    p = int(viol.argmax())
    return p, float(viol[p])


def _verify(x: Vec, A: np.ndarray, b: np.ndarray, rows: Sequence[int], tol: float
            ) -> list[float] | None:
    """The projection of ``x`` if ``rows`` is its active set (on their planes, multipliers
    >= 0, every row satisfied), else None: one pass over the rows for a good guess."""
    m = A.shape[0]
    if not rows or len(rows) > 3 or min(rows) < 0 or max(rows) >= m:
        return None
    normals = [[float(A[i, 0]), float(A[i, 1]), float(A[i, 2])] for i in rows]
    u = _gram_apply(normals, [_dot(n, x) - float(b[i]) for n, i in zip(normals, rows,
                                                                       strict=True)])
    if u is None or min(u) < -1e-12:
        return None
    v = _combine(x, u, normals)
    return v if _worst(A, b, v)[1] <= tol else None


def polytope(x: Vec, A: np.ndarray, b: np.ndarray, tol: float, hint: Sequence[int] = (),
             budget: int = UNBOUNDED) -> Result:
    """``proj_P(x)`` for ``P = {v : A v <= b}`` within ``budget`` row visits (each pass over
    the rows costs their number): see :data:`Result`."""
    work = _Work(budget)
    v0, v1, v2, act, outcome = _polytope(x, A, b, tol, hint, work)
    return v0, v1, v2, act, outcome, work.visits


def _polytope(x: Vec, A: np.ndarray, b: np.ndarray, tol: float, hint: Sequence[int],
              work: _Work) -> tuple[float, float, float, tuple[int, ...], int]:
    w = [float(x[0]), float(x[1]), float(x[2])]
    m = A.shape[0]
    if m == 0:
        return w[0], w[1], w[2], (), SOLVED
    if hint and len(hint) <= 3:  # a longer one is no active set in 3-D: ignored, unpaid
        if not work.afford(m):
            return w[0], w[1], w[2], (), OVER_BUDGET
        warm = _verify(w, A, b, hint, tol)
        if warm is not None:
            return warm[0], warm[1], warm[2], tuple(hint), SOLVED
    act: list[int] = []
    normals: list[list[float]] = []
    u: list[float] = []
    for _ in range(MAX_STEPS):
        if not work.afford(m):
            return w[0], w[1], w[2], tuple(act), OVER_BUDGET
        p, worst = _worst(A, b, w)
        if worst <= tol:
            return w[0], w[1], w[2], tuple(act), SOLVED
        a = [float(A[p, 0]), float(A[p, 1]), float(A[p, 2])]
        if not _take_row(w, u, act, normals, a, float(b[p]), p):
            return w[0], w[1], w[2], tuple(act), EMPTY
    return w[0], w[1], w[2], tuple(act), EMPTY


def _take_row(w: list[float], u: list[float], act: list[int], normals: list[list[float]],
              a: list[float], bp: float, p: int) -> bool:
    """Move ``w`` onto row ``p`` (normal ``a``, bound ``bp``) within the active rows' face,
    dropping an active row whenever its multiplier in ``u`` would turn negative first (the
    dual step); the lists are updated in place. False when no step exists (empty set)."""
    u_p = 0.0
    while True:
        if normals:
            r = _gram_apply(normals, [_dot(n, a) for n in normals])
            if r is None:
                return False
            z = [0.0, 0.0, 0.0] if len(normals) == 3 else _combine(a, r, normals)
        else:
            r = []
            z = a
        zz = _dot(z, z)
        t_full = (_dot(a, w) - bp) / zz if zz > 1e-18 else math.inf
        t_drop, j_drop = math.inf, -1
        for j in range(len(r)):
            if r[j] > 1e-15 and u[j] / r[j] < t_drop:
                t_drop, j_drop = u[j] / r[j], j
        if math.isinf(t_full) and math.isinf(t_drop):
            return False
        if t_full <= t_drop:
            w[:] = [w[k] - t_full * z[k] for k in range(3)]
            u[:] = [u[j] - t_full * r[j] for j in range(len(r))] + [u_p + t_full]
            act.append(p)
            normals.append(a)
            return True
        if zz > 1e-18:
            w[:] = [w[k] - t_drop * z[k] for k in range(3)]
        u[:] = [u[j] - t_drop * r[j] for j in range(len(r))]
        u_p = u_p + t_drop
        del u[j_drop], act[j_drop], normals[j_drop]


def _affine_root(x: Vec, A: np.ndarray, b: np.ndarray, act: Sequence[int], R: float,
                 lo: float, hi: float) -> float | None:
    """The ``s`` in [lo, hi] at which ``|proj(s x)| = R`` if the active set ``act`` held:
    ``proj(s x) = s w + c`` with ``w = x - N' G^-1 N x`` and ``c = N' G^-1 b_act``."""
    if act:
        normals = [[float(A[i, 0]), float(A[i, 1]), float(A[i, 2])] for i in act]
        gx = _gram_apply(normals, [_dot(n, x) for n in normals])
        gb = _gram_apply(normals, [float(b[i]) for i in act])
        if gx is None or gb is None:
            return None
        w = _combine(x, gx, normals)
        c = _combine((0.0, 0.0, 0.0), gb, normals)
        c = [-c[0], -c[1], -c[2]]
    else:
        w, c = [float(x[0]), float(x[1]), float(x[2])], [0.0, 0.0, 0.0]
    qa = _dot(w, w)
    qb = 2.0 * _dot(w, c)
    qc = _dot(c, c) - R * R
    if qa <= 1e-300:
        return None
    disc = qb * qb - 4.0 * qa * qc
    if disc < 0.0:
        return None
    s = (-qb + math.sqrt(disc)) / (2.0 * qa)
    return s if lo - 1e-12 <= s <= hi + 1e-12 else None


def _into_ball(v: Sequence[float], R: float) -> list[float]:
    """``v`` scaled back onto the ball when rounding left it a hair outside."""
    n = math.sqrt(_dot(v, v))
    if n > R:
        k = R / n
        return [v[0] * k, v[1] * k, v[2] * k]
    return [v[0], v[1], v[2]]


def polytope_ball(x: Vec, A: np.ndarray, b: np.ndarray, R: float, hint: Sequence[int] = (),
                  budget: int = UNBOUNDED) -> Result:
    """Exact ``proj`` onto ``{A v <= b} ∩ {|v| <= R}`` within ``budget`` row visits over all
    the polytope projections it takes: see :data:`Result`."""
    work = _Work(budget)
    v0, v1, v2, act, outcome = _polytope_ball(x, A, b, R, hint, work)
    return v0, v1, v2, act, outcome, work.visits


def _polytope_ball(x: Vec, A: np.ndarray, b: np.ndarray, R: float, hint: Sequence[int],
                   work: _Work) -> tuple[float, float, float, tuple[int, ...], int]:
    tol = 1e-12 * max(1.0, R)
    xs = (float(x[0]), float(x[1]), float(x[2]))
    big = max(abs(xs[0]), abs(xs[1]), abs(xs[2])) / (FAR * max(1.0, R))
    # far commands: v = x - t z carries rounding of the size of |x|, so judge it at that scale
    v0, v1, v2, act, outcome = _polytope(xs, A, b, tol * max(1.0, big), hint, work)
    if outcome != SOLVED:
        return v0, v1, v2, act, outcome
    if v0 * v0 + v1 * v1 + v2 * v2 <= R * R * (1.0 + 1e-12):
        return v0, v1, v2, act, SOLVED
    lo, hi = 0.0, 1.0
    best: list[float] | None = None
    best_act: tuple[int, ...] = ()
    root = _affine_root(xs, A, b, act, R, lo, hi)
    s = root if root is not None and lo < root < hi else 0.5
    for _ in range(ROOT_STEPS):
        sx = (s * xs[0], s * xs[1], s * xs[2])
        w0, w1, w2, act_s, outcome = _polytope(sx, A, b, tol, act, work)
        if outcome == OVER_BUDGET:
            return w0, w1, w2, act_s, OVER_BUDGET
        n = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        if abs(n - R) <= 1e-10 * R:
            v = _into_ball((w0, w1, w2), R)
            return v[0], v[1], v[2], act_s, SOLVED
        if n > R:
            hi = min(hi, s)
        else:
            lo = max(lo, s)
            best, best_act = [w0, w1, w2], act_s
        if hi - lo < 1e-15:
            break
        act = act_s
        root = _affine_root(xs, A, b, act_s, R, lo, hi)
        s = root if root is not None and lo < root < hi else 0.5 * (lo + hi)
    if best is None:
        return _origin_in_ball(A, b, R, tol, work)
    v = _into_ball(best, R)
    return v[0], v[1], v[2], best_act, SOLVED


def _origin_in_ball(A: np.ndarray, b: np.ndarray, R: float, tol: float,
                    work: _Work) -> tuple[float, float, float, tuple[int, ...], int]:
    """The fallback when no scaled command landed inside the ball: the projection of the
    origin, if it lies within the ball (else the set is empty)."""
    z0, z1, z2, act0, outcome = _polytope((0.0, 0.0, 0.0), A, b, tol, (), work)
    if outcome == OVER_BUDGET:
        return z0, z1, z2, act0, OVER_BUDGET
    if z0 * z0 + z1 * z1 + z2 * z2 > R * R * (1.0 + 1e-9):
        return z0, z1, z2, (), EMPTY
    v = _into_ball([z0, z1, z2], R)
    return v[0], v[1], v[2], act0, SOLVED


def segment_reach(p: Vec, x: Vec, A: np.ndarray, b: np.ndarray) -> float:
    """The largest ``t`` in [0, 1] with ``A (p + t (x - p)) <= b``, for ``p`` a point of the
    set (rows ``p`` violates by rounding count as tight; a NaN row gives 0): how far toward
    ``x`` one can go from ``p`` and stay in the set, in one pass over the rows."""
    d0, d1, d2 = x[0] - p[0], x[1] - p[1], x[2] - p[2]
    rate = A[:, 0] * d0 + A[:, 1] * d1 + A[:, 2] * d2
    room = b - (A[:, 0] * p[0] + A[:, 1] * p[1] + A[:, 2] * p[2])
    moving = rate > 0.0
    if not moving.any():
        return 1.0
    t = float((np.maximum(room[moving], 0.0) / rate[moving]).min())
    if t != t:  # a NaN row: stay at p
        return 0.0
    return min(1.0, t)


FAR = 1e3
"""Commands beyond this many times the radius are projected at their own rounding scale."""
