"""The compiled kernel (``ebsm._kernel``) and its Python twin (``ebsm.polytope``) give identical
results, bit for bit, on any problem: the same point, the same active rows, the same verdict."""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from ebsm import polytope as python

compiled = pytest.importorskip("ebsm._kernel", reason="the kernel was not built here")


def _same(a: tuple, b: tuple) -> bool:
    """Same point, active rows, outcome and row visits."""
    return a[3:] == b[3:] and all(
        p == q or (math.isnan(p) and math.isnan(q)) for p, q in zip(a[:3], b[:3], strict=True))


def _problem(seed: int, m: int, unit: bool, planar: bool, scale: float
             ) -> tuple[tuple[float, float, float], np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(m, 3))
    if planar:
        A[:, 2] = 0.0
    if unit and m:
        A /= np.maximum(np.linalg.norm(A, axis=1, keepdims=True), 1e-300)
    b = rng.uniform(-0.6, 0.6, m)
    x = tuple(float(v) for v in rng.normal(size=3) * scale)
    return x, np.ascontiguousarray(A), b


@given(
    seed=st.integers(0, 2**32 - 1),
    m=st.sampled_from([0, 1, 2, 3, 4, 7, 30, 200, 1081]),
    unit=st.booleans(),
    planar=st.booleans(),
    scale=st.sampled_from([0.0, 1e-3, 0.4, 3.0, 1e6]),
    radius=st.sampled_from([1e-4, 0.5, 2.0]),
    hint=st.lists(st.integers(-2, 1100), max_size=4),
    budget=st.sampled_from([0, 1, 7, 1081, 5000, python.UNBOUNDED]),
)
def test_the_twins_agree_bit_for_bit(seed: int, m: int, unit: bool, planar: bool, scale: float,
                                     radius: float, hint: list[int], budget: int) -> None:
    x, A, b = _problem(seed, m, unit, planar, scale)
    assert _same(python.polytope(x, A, b, 1e-12, hint, budget),
                 compiled.polytope(x, A, b, 1e-12, hint, budget))
    assert _same(python.polytope_ball(x, A, b, radius, hint, budget),
                 compiled.polytope_ball(x, A, b, radius, hint, budget))
    p = (0.0, 0.0, 0.0) if b.size == 0 or b.min() >= 0.0 else x
    assert python.segment_reach(p, x[::-1], A, b) == compiled.segment_reach(p, x[::-1], A, b)


@given(seed=st.integers(0, 2**32 - 1), m=st.sampled_from([1, 30, 1081]),
       budget=st.integers(0, 20000))
def test_no_projection_visits_more_rows_than_its_budget(seed: int, m: int, budget: int) -> None:
    x, A, b = _problem(seed, m, True, seed % 2 == 0, 0.6)
    for kernel in (python, compiled):
        *_, outcome, visits = kernel.polytope_ball(x, A, b, 0.5, (), budget)
        assert visits <= budget
        full = kernel.polytope_ball(x, A, b, 0.5)
        if outcome == python.OVER_BUDGET:
            assert full[5] > budget  # it needed more
        else:
            assert full[:5] == kernel.polytope_ball(x, A, b, 0.5, (), budget)[:5]


def test_segment_reach_stops_at_the_first_row_and_stays_at_a_nan_one() -> None:
    A = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    b = np.array([0.25, 2.0])
    for kernel in (python, compiled):
        assert kernel.segment_reach((0.0, 0.0, 0.0), (1.0, 1.0, 0.0), A, b) == 0.25
        assert kernel.segment_reach((0.0, 0.0, 0.0), (-1.0, 0.0, 0.0), A, b) == 1.0
        assert kernel.segment_reach((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), A,
                                    np.array([np.nan, 2.0])) == 0.0


def test_a_warm_start_from_its_own_answer_agrees_too() -> None:
    for seed in range(300):
        x, A, b = _problem(seed, (5, 60, 1081)[seed % 3], True, seed % 2 == 0, 0.6)
        cold = compiled.polytope_ball(x, A, b, 0.5)
        nearby = (x[0] + 1e-4, x[1] - 2e-4, x[2])
        assert _same(python.polytope_ball(nearby, A, b, 0.5, cold[3]),
                     compiled.polytope_ball(nearby, A, b, 0.5, cold[3]))


def test_bad_arrays_are_refused_with_a_reason() -> None:
    with pytest.raises(ValueError, match="C-contiguous float64"):
        compiled.polytope_ball((0.0, 0.0, 0.0), np.zeros((3, 2)), np.zeros(3), 0.5)
    with pytest.raises(ValueError, match="C-contiguous float64"):
        compiled.polytope_ball((0.0, 0.0, 0.0), np.zeros((3, 3), dtype=np.float32),
                               np.zeros(3), 0.5)
    with pytest.raises(ValueError, match="C-contiguous"):
        compiled.polytope_ball((0.0, 0.0, 0.0), np.zeros((3, 3))[:, ::-1], np.zeros(3), 0.5)


def test_ebsm_kernel_python_selects_the_python_twin() -> None:
    code = "from ebsm.projection import KERNEL; print(KERNEL.__name__)"
    env = os.environ | {"EBSM_KERNEL": "python"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "ebsm.polytope"
    env.pop("EBSM_KERNEL")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "ebsm._kernel"


def _same_beams(a: object, b: object) -> bool:
    for name in ("lambda_m", "bounds_mps"):
        x, y = getattr(a, name), getattr(b, name)
        if not (np.array_equal(np.isnan(x), np.isnan(y))
                and np.array_equal(x[~np.isnan(x)], y[~np.isnan(y)])):
            return False
    return all(np.array_equal(getattr(a, n), getattr(b, n)) for n in ("raw_unknown", "unknown")
               ) and a.rejected == b.rejected and a.unknown_count == b.unknown_count


@given(
    seed=st.integers(0, 2**32 - 1),
    rows=st.sampled_from([1, 2, 5]),
    beams=st.sampled_from([1, 2, 3, 8, 72, 360, 1081]),
    nan_share=st.sampled_from([0.0, 0.05, 0.3, 1.0]),
    bursts=st.integers(0, 4),
    fill=st.sampled_from([0.0, 1.0, 3.5, 20.0]),
    full_circle=st.booleans(),
    range_min=st.sampled_from([0.0, 0.1]),
    radius=st.sampled_from([0.0, 0.2]),
)
def test_the_beam_twins_agree(seed: int, rows: int, beams: int, nan_share: float, bursts: int,
                              fill: float, full_circle: bool, range_min: float,
                              radius: float) -> None:
    from ebsm.beams import Beams, beam_bounds_numpy, measured_rows_numpy

    rng = np.random.default_rng(seed)
    r = rng.uniform(-0.5, 5.0, (rows, beams))
    u = rng.random((rows, beams))
    r[u < nan_share] = np.nan
    r[(u > 0.9) & (u < 0.93)] = np.inf
    r[(u > 0.93) & (u < 0.95)] = -np.inf
    for _ in range(bursts):
        s = int(rng.integers(0, beams))
        r[:, s : s + int(rng.integers(1, 12))] = np.nan
    args = (r, range_min, radius, 0.8, 0.5, 0.5, fill, full_circle)
    lam, bounds = np.empty_like(r), np.empty_like(r)
    raw, unknown = np.empty(r.shape, bool), np.empty(r.shape, bool)
    rejected, unknown_count = compiled.beam_bounds(r, lam, raw, unknown, bounds, rows,
                                                   *args[1:])
    ours = Beams(lam, raw, unknown, bounds, rejected, unknown_count)
    reference = beam_bounds_numpy(*args)
    assert _same_beams(ours, reference)
    bearings = np.ascontiguousarray(rng.normal(size=(rows, beams, 3)))
    n = lam.size
    out_n, out_l, out_b = np.empty((n, 3)), np.empty(n), np.empty(n)
    if seed % 3 == 0:  # ties: every return at one clearance
        lam = np.where(np.isnan(lam), lam, np.where(np.isfinite(lam), 1.25, lam))
        reference = dataclasses.replace(reference, lambda_m=lam)
    k, nearest, tied, first, total = compiled.known_rows(bearings, lam, unknown, bounds, out_n,
                                                         out_l, out_b)
    want = measured_rows_numpy(bearings, reference)
    assert nearest == want.nearest_m
    assert (tied, first, total) == (want.tied, want.first_tied, want.tied_sum)
    np.testing.assert_array_equal(out_n[:k], want.normals)
    np.testing.assert_array_equal(out_l[:k], want.lambda_m)
    np.testing.assert_array_equal(out_b[:k], want.bounds_mps)
