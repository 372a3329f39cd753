"""The compiled kernel (``ebsm._kernel``) and its Python twin (``ebsm.polytope``) give identical
results, bit for bit, on any problem: the same point, the same active rows, the same verdict."""

from __future__ import annotations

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
    return a[3] == b[3] and a[4] == b[4] and all(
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
)
def test_the_twins_agree_bit_for_bit(seed: int, m: int, unit: bool, planar: bool, scale: float,
                                     radius: float, hint: list[int]) -> None:
    x, A, b = _problem(seed, m, unit, planar, scale)
    assert _same(python.polytope(x, A, b, 1e-12, hint), compiled.polytope(x, A, b, 1e-12, hint))
    assert _same(python.polytope_ball(x, A, b, radius, hint),
                 compiled.polytope_ball(x, A, b, radius, hint))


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
