"""The exact projection onto {A v <= b, |v| <= R} (ebsm.projection), checked against quadprog
(an independent QP solver) and against the KKT conditions, plus the fallbacks of SPEC §2 for
empty sets (soft rows yield first, least violation of the hard rows)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import quadprog
from hypothesis import given
from hypothesis import strategies as st
from scipy.optimize import nnls

from ebsm.energy import signed_bound
from ebsm.params import EbsmParams
from ebsm.projection import project_halfspace, project_polytope_ball

R = 0.5
SIZES = (1, 2, 3, 5, 10, 50, 200, 2000)


def unit_rows(rng: np.random.Generator, n: int, d: int) -> np.ndarray:
    a = rng.normal(size=(n, d))
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def quadprog_polytope(x: np.ndarray, A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """argmin 1/2 |v|^2 - x.v  s.t.  -A v >= -b, i.e. the projection of x onto {A v <= b}."""
    return quadprog.solve_qp(np.eye(x.size), x, -A.T, -b)[0]


def feasible_problem(rng: np.random.Generator, n: int, d: int):
    """Unit normals, a strictly interior point of the ball, bounds through or beyond it, and a
    target up to 2.5 R away (so the ball is active in a share of the problems)."""
    A = unit_rows(rng, n, d)
    v0 = unit_rows(rng, 1, d)[0] * rng.uniform(0.0, 0.8 * R)
    slack = rng.exponential(0.1, n) * (rng.random(n) < 0.7)
    b = A @ v0 + slack
    x = unit_rows(rng, 1, d)[0] * rng.uniform(0.0, 2.5 * R)
    return x, A, b


def kkt_residual(x: np.ndarray, v: np.ndarray, A: np.ndarray, b: np.ndarray) -> float:
    """Residual of x - v = sum mu_i a_i + nu v with mu, nu >= 0 over the active rows."""
    on = np.abs(A @ v - b) <= 1e-9
    M = np.column_stack([A[on].T, v])
    _, res = nnls(M, x - v)
    return float(res)


# --- agreement with quadprog ------------------------------------------------------------------


@pytest.mark.parametrize("d", [2, 3])
def test_agrees_with_quadprog_when_the_ball_is_inactive(d: int) -> None:
    rng = np.random.default_rng(20240 + d)
    compared = 0
    for trial in range(300):
        n = SIZES[trial % len(SIZES)]
        x, A, b = feasible_problem(rng, n, d)
        q = quadprog_polytope(x, A, b)
        if q @ q >= R * R * (1.0 - 1e-6):
            continue  # the ball is active: checked by the KKT test below
        v, act, ok = project_polytope_ball(x, A, b, R)
        assert ok
        np.testing.assert_allclose(v, q, atol=1e-9, rtol=0)
        p = project_halfspace(x, A, b, R)
        np.testing.assert_allclose(p.point, q, atol=1e-9, rtol=0)
        assert p.status in ("free", "projected")
        # the reported active rows hold with equality
        assert np.all(np.abs(A[list(act)] @ v - b[list(act)]) <= 1e-9)
        compared += 1
    assert compared >= 200  # a few hundred problems in all


@pytest.mark.parametrize("d", [2, 3])
def test_kkt_conditions_when_the_ball_is_active(d: int) -> None:
    rng = np.random.default_rng(777 + d)
    checked = 0
    for trial in range(400):
        n = SIZES[trial % len(SIZES)]
        x, A, b = feasible_problem(rng, n, d)
        x = x * 3.0  # push the target out so that the ball binds more often
        q = quadprog_polytope(x, A, b)
        if q @ q <= R * R * (1.0 + 1e-6):
            continue
        v, _, ok = project_polytope_ball(x, A, b, R)
        assert ok
        assert np.all(np.isfinite(v))
        assert float(np.max(A @ v - b)) <= 1e-9  # primal feasibility
        # the quadprog point lies outside the ball, so the projection lies on the sphere
        assert abs(float(np.linalg.norm(v)) - R) <= 1e-9
        assert kkt_residual(x, v, A, b) <= 1e-8  # dual feasibility + stationarity
        checked += 1
    assert checked >= 50


def test_unconstrained_is_identity_inside_and_radial_clip_outside() -> None:
    A, b = np.zeros((0, 3)), np.zeros(0)
    x = np.array([0.1, -0.2, 0.3])
    p = project_halfspace(x, A, b, R)
    np.testing.assert_array_equal(p.point, x)
    assert p.status == "free"
    assert p.active == ()
    far = np.array([3.0, 4.0, 0.0])  # |far| = 5 -> 0.5 * (0.6, 0.8)
    np.testing.assert_allclose(project_halfspace(far, A, b, R).point, [0.3, 0.4, 0.0],
                               atol=1e-15)


def test_single_halfspace_hand_worked() -> None:
    # v_x <= 0.2 from x = (0.4, 0.1, 0): (0.2, 0.1, 0), active row 0
    A, b = np.array([[1.0, 0.0, 0.0]]), np.array([0.2])
    p = project_halfspace(np.array([0.4, 0.1, 0.0]), A, b, R)
    np.testing.assert_allclose(p.point, [0.2, 0.1, 0.0], atol=1e-15)
    assert p.active == (0,)
    assert p.status == "projected"
    # x = (0.45, 0.45, 0): the polytope point (0.2, 0.45) has norm 0.4924 < R, ball inactive
    np.testing.assert_allclose(project_halfspace(np.array([0.45, 0.45, 0.0]), A, b, R).point,
                               [0.2, 0.45, 0.0], atol=1e-15)
    # x = (0.3, 0.6, 0): polytope point (0.2, 0.6) has norm 0.632 > R, so the ball binds:
    # v = (0.2, sqrt(0.25 - 0.04)) = (0.2, 0.458258), multipliers nu, mu > 0
    v = project_halfspace(np.array([0.3, 0.6, 0.0]), A, b, R).point
    np.testing.assert_allclose(v, [0.2, math.sqrt(0.21), 0.0], atol=1e-12)


def test_duplicate_and_parallel_rows() -> None:
    # v_x <= 0.2 three times and v_x <= 0.3 once: the tightest wins, no singular solve
    A = np.array([[1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0]])
    b = np.array([0.2, 0.2, 0.3, 0.2])
    p = project_halfspace(np.array([0.4, 0.0, 0.1]), A, b, R)
    np.testing.assert_allclose(p.point, [0.2, 0.0, 0.1], atol=1e-15)


def test_vertex_of_three_planes() -> None:
    # v_x <= 0.1, v_y <= 0.1, v_z <= 0.1 from (1, 1, 1) -> the vertex (0.1, 0.1, 0.1)
    A, b = np.eye(3), np.full(3, 0.1)
    p = project_halfspace(np.array([1.0, 1.0, 1.0]), A, b, R)
    np.testing.assert_allclose(p.point, [0.1, 0.1, 0.1], atol=1e-15)
    assert sorted(p.active) == [0, 1, 2]


def test_zero_radius_gives_zero() -> None:
    A, b = np.array([[1.0, 0, 0]]), np.array([-0.3])
    p = project_halfspace(np.array([0.1, 0.2, 0.3]), A, b, 0.0)
    np.testing.assert_array_equal(p.point, np.zeros(3))


# --- empty sets -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "x", [(0.0, 0.0, 0.0), (0.2, 0.1, 0.0), (-0.5, 0.0, 0.2), (0.0, 0.45, 0.0), (-2.0, 0, 0)]
)
def test_soft_rows_yield_first(x: tuple) -> None:
    # hard v_x <= -0.3 (retreat from a measured return), soft -v_x <= 0 (a blind sector
    # behind): the soft row gives way to the least value the hard rows allow, v_x = -0.3
    A = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    b = np.array([-0.3, 0.0])
    p = project_halfspace(np.array(x), A, b, R, np.array([False, True]))
    # the soft row is raised 1e-9 beyond the least value (a thin slab, so that rounding cannot
    # empty it): the retreat into the blind sector is the hard row's, to that margin
    assert p.point[0] == pytest.approx(-0.3, abs=2e-9)
    assert p.status == "yielded"
    assert float(np.linalg.norm(p.point)) <= R * (1.0 + 1e-12)
    assert np.all(np.isfinite(p.point))


def test_soft_rows_yield_keeps_the_rest_of_the_command() -> None:
    A = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    b = np.array([-0.3, 0.0])
    # from (0.2, 0.1, 0): v_x = -0.3 and v_y = 0.1 untouched (|v| = 0.316 < R)
    p = project_halfspace(np.array([0.2, 0.1, 0.0]), A, b, R, np.array([False, True]))
    np.testing.assert_allclose(p.point, [-0.3, 0.1, 0.0], atol=1e-15)
    # from (0, 0.45, 0): |(-0.3, 0.45)| = 0.54 > R, so v_y = sqrt(0.25 - 0.09) = 0.4
    p = project_halfspace(np.array([0.0, 0.45, 0.0]), A, b, R, np.array([False, True]))
    np.testing.assert_allclose(p.point, [-0.3, 0.4, 0.0], atol=1e-12)


def corridor_rows() -> tuple[np.ndarray, np.ndarray, float, float]:
    # walls at y = +0.5 and y = -0.7 m (1.2 m apart < 2 d_sf = 1.6 m)
    params = EbsmParams()
    b_near = float(signed_bound(np.array(0.5), params))  # -0.5 sqrt((1.6/1.3)^2 - 1) = -0.35875
    b_far = float(signed_bound(np.array(0.7), params))  # -0.5 sqrt((1.6/1.5)^2 - 1) = -0.18559
    A = np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])
    return A, np.array([b_near, b_far]), b_near, b_far


@pytest.mark.parametrize(
    "x", [(0.0, 0.0, 0.0), (0.0, 0.5, 0.0), (0.0, -0.5, 0.0), (0.0, 3.0, 0.0), (0.3, 0.3, 0.2)]
)
def test_corridor_narrower_than_two_d_sf_approaches_neither_wall(x: tuple) -> None:
    A, b, b_near, b_far = corridor_rows()
    assert b_near == pytest.approx(-0.35875, abs=1e-5)
    assert b_far == pytest.approx(-0.18559, abs=1e-5)
    p = project_halfspace(np.array(x), A, b, R)
    assert p.status == "infeasible"
    v = p.point
    assert np.all(np.isfinite(v))
    assert float(np.linalg.norm(v)) <= R * (1.0 + 1e-12)
    # both walls are inside d_sf: v_y <= 0 and -v_y <= 0 (approach neither), and within that
    # (v_y - b_near)_+^2 + (-v_y - b_far)_+^2 is least at v_y = 0; the rest follows x
    assert abs(v[1]) <= 1e-12
    np.testing.assert_allclose(v[[0, 2]], np.array(x)[[0, 2]] * min(
        1.0, R / max(float(np.linalg.norm(np.array(x)[[0, 2]])), 1e-300)), atol=1e-12)


def test_corridor_keeps_motion_along_it() -> None:
    A, b, _, _ = corridor_rows()
    # the distance to x = (0.5, 0.1, 0) among the least-violation velocities: (0.5, 0, 0)
    v = project_halfspace(np.array([0.5, 0.1, 0.0]), A, b, R).point
    np.testing.assert_allclose(v, [0.5, 0.0, 0.0], atol=1e-12)


def test_a_conflict_retreats_from_the_return_inside_d_sf_only() -> None:
    # a return inside d_sf at +y asks v_y <= -0.45; one outside d_sf at -y allows -v_y <= 0.1:
    # they conflict. Approaching the inside one is refused (v_y <= 0); approaching the outside
    # one is not: (v_y + 0.45)_+^2 + (-v_y - 0.1)_+^2 is least at v_y = -0.275
    A = np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])
    p = project_halfspace(np.zeros(3), A, np.array([-0.45, 0.1]), R)
    assert p.status == "infeasible"
    np.testing.assert_allclose(p.point, [0.0, -0.275, 0.0], atol=1e-9)
    # both inside d_sf: neither is approached, v_y = 0
    p = project_halfspace(np.array([0.0, 0.4, 0.0]), A, np.array([-0.2, -0.3]), R)
    assert p.status == "infeasible"
    np.testing.assert_allclose(p.point, [0.0, 0.0, 0.0], atol=1e-12)


@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.sampled_from([2, 3, 6, 20, 300]),
    d=st.sampled_from([2, 3]),
    scale=st.sampled_from([0.0, 0.3, 1.0, 10.0, 1e6]),
    soft_share=st.sampled_from([0.0, 0.3, 1.0]),
)
def test_any_problem_never_raises_never_nan_stays_in_ball(
    seed: int, n: int, d: int, scale: float, soft_share: float
) -> None:
    rng = np.random.default_rng(seed)
    A = unit_rows(rng, n, d)
    b = rng.uniform(-0.6, 0.2, n)  # mostly empty: many rows ask for a retreat
    x = rng.normal(size=d) * scale
    soft = rng.random(n) < soft_share
    p = project_halfspace(x, A, b, R, soft)
    assert p.point.shape == (d,)
    assert np.all(np.isfinite(p.point))
    assert float(np.linalg.norm(p.point)) <= R * (1.0 + 1e-9)
    assert p.status in ("free", "projected", "yielded", "infeasible")
    if p.status in ("free", "projected"):
        assert float(np.max(A @ p.point - b)) <= 1e-9
    if p.status == "infeasible":
        # no hard row that asks for a retreat (a return inside d_sf) is approached
        inside = ~soft & (b < 0.0)
        if inside.any():
            assert float(np.max(A[inside] @ p.point)) <= 1e-9


@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 8),
    d=st.sampled_from([2, 3]),
)
def test_small_random_problems_match_quadprog(seed: int, n: int, d: int) -> None:
    rng = np.random.default_rng(seed)
    x, A, b = feasible_problem(rng, n, d)
    q = quadprog_polytope(x, A, b)
    v, _, ok = project_polytope_ball(x, A, b, R)
    assert ok
    if q @ q < R * R * (1.0 - 1e-6):
        np.testing.assert_allclose(v, q, atol=1e-9, rtol=0)
    else:
        assert abs(float(np.linalg.norm(v)) - R) <= 1e-9
        assert float(np.max(A @ v - b)) <= 1e-9
        assert kkt_residual(x, v, A, b) <= 1e-8


# --- regressions ------------------------------------------------------------------------------

# Five unit normals whose hard rows conflict; from x the dual active-set loop of _polytope adds a
# fourth row to three active ones (z = a - N'r is rounding noise, not zero), and the 3 x 3 Gram
# solve then returns 3 multipliers for 4 rows. Found by test_any_problem_never_raises... with
# more examples (numpy default_rng(691), n=20, d=3, scale=10, soft_share=0.3) and shrunk to this.
CRASH_A = np.array([
    [-0.0031883414514143, -0.15991938300003447, 0.9871249289829923],
    [0.9705907984030891, -0.24061027322918838, 0.00775876741688073],
    [-0.43357858235397717, 0.8923483034068501, 0.1253958465453767],
    [-0.7092698648739204, -0.08901778158570314, 0.6992939963586782],
    [0.43085929251024874, -0.8632452410547676, -0.2629979540868405],
])
CRASH_B = np.array([-0.21951224374461664, -0.02463204386568507, -0.15708594116729252,
                    -0.5073543749883589, -0.5684857830039339])
CRASH_X = np.array([2.3069056096479685, 6.846804489220494, 2.9267126949661364])


def test_conflicting_rows_from_far_do_not_raise() -> None:
    p = project_halfspace(CRASH_X, CRASH_A, CRASH_B, R)
    assert p.status == "infeasible"
    assert np.all(np.isfinite(p.point))
    assert float(np.linalg.norm(p.point)) <= R * (1.0 + 1e-12)
    _, _, ok = project_polytope_ball(CRASH_X, CRASH_A, CRASH_B, R)
    assert not ok


def test_seeded_conflicting_problems_never_raise() -> None:
    # ~0.5 % of these random 3-D problems hit the crash above (seeds 454, 599, 659, 683, ...)
    for seed in range(1000):
        rng = np.random.default_rng(seed)
        n = (20, 50, 300)[seed % 3]
        A = unit_rows(rng, n, 3)
        b = rng.uniform(-0.6, 0.2, n)
        x = rng.normal(size=3) * 10.0
        soft = rng.random(n) < 0.3
        p = project_halfspace(x, A, b, R, soft)
        assert np.all(np.isfinite(p.point))
        assert float(np.linalg.norm(p.point)) <= R * (1.0 + 1e-9)
