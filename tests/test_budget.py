"""No scan can stall the loop: every scan that decodes is built within the build budget or
refused, its admissible set keeps a bounded number of rows, and a tick's projection onto it
visits at most its budget of rows and still lands in the set (SPEC §8, worst case)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from bench.adversarial import crafted_scans, wire_scan
from ebsm.boundary import build_boundary
from ebsm.budget import BUILD_UNITS, Budget, OverBudgetError
from ebsm.coarsen import MAX_BOUNDARY_ROWS, MAX_SET_ROWS, merged_rows, merged_sectors
from ebsm.geometry import ScanGrid
from ebsm.params import EbsmParams
from ebsm.projection import KERNEL, TICK_VISITS, project_admissible
from firmware_iface import vehicle_messages as vm

PARAMS = (EbsmParams(), EbsmParams(unknown="strict"), EbsmParams(shape="radial"))
SPECIAL = (math.nan, math.inf, -math.inf, 0.0, -1.0, 0.3, 0.79, 0.8, 5.0)


def _commands(rng: np.random.Generator, n: int) -> list[tuple[float, float, float]]:
    v = rng.normal(size=(n, 3)) * rng.choice([0.0, 0.3, 1.0, 1e3], size=(n, 1))
    return [(float(a), float(b), float(c)) for a, b, c in v]


def _check(data: bytes, params: EbsmParams, seed: int) -> str:
    """Decode, build and tick one scan; what happened to it."""
    msg = vm.decode(data, vm.Kind.SCAN)
    if isinstance(msg, vm.Rejected):
        return "rejected"
    budget = Budget()
    try:
        boundary = build_boundary(msg.scan, params, budget)
    except OverBudgetError:
        assert budget.used > BUILD_UNITS
        return "refused"
    assert budget.used <= BUILD_UNITS
    assert boundary.normals.shape[0] <= MAX_BOUNDARY_ROWS
    assert boundary.radial.bounds_mps.shape[1] <= MAX_SET_ROWS
    adm = boundary.admissible
    assert adm.A.shape[0] <= 2 * MAX_BOUNDARY_ROWS + 6
    rng = np.random.default_rng(seed)
    for x in _commands(rng, 8):
        *_, visits = KERNEL.polytope_ball(x, adm.A, adm.b, adm.R, (), TICK_VISITS)
        assert visits <= TICK_VISITS
        v, _, status = project_admissible(x, adm)
        assert all(math.isfinite(c) for c in v)
        assert math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2) <= adm.R * (1.0 + 1e-9)
        if adm.point is None and adm.A.shape[0]:  # a point of the set, whatever the status
            tol = 1e-9 * max(1.0, adm.R, max(abs(c) for c in x))
            assert float(np.max(adm.A @ np.array(v) - adm.b)) <= tol, status
    return "built"


@settings(max_examples=120, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(
    beams=st.sampled_from([1, 2, 3, 72, 200, 1081, 4096]),
    rows=st.sampled_from([1, 2, 16, 64]),
    fov_az=st.sampled_from([0.0, 1e-3, 0.05, 1.57, 4.71, 2 * math.pi]),
    fov_el=st.sampled_from([0.0, 1e-3, 0.5, 3.0]),
    fill=st.sampled_from(["special", "uniform", "constant", "alternating"]),
    params=st.sampled_from(PARAMS),
    seed=st.integers(0, 2**31 - 1),
)
def test_any_scan_is_built_within_budget_or_refused_and_ticks_stay_bounded(
        beams: int, rows: int, fov_az: float, fov_el: float, fill: str, params: EbsmParams,
        seed: int) -> None:
    if beams * rows > 65536:
        rows = 65536 // beams
    daz, de = fov_az / beams, fov_el / rows
    rng = np.random.default_rng(seed)
    n = beams * rows
    if fill == "special":
        ranges = rng.choice(SPECIAL, n)
    elif fill == "uniform":
        ranges = rng.uniform(0.0, 3.0, n)
    elif fill == "constant":
        ranges = np.full(n, rng.choice(SPECIAL))
    else:
        ranges = np.where(np.arange(n) % 2 == 0, 0.3, math.inf)
    el0 = -0.5 * de * (rows - 1)
    event(_check(wire_scan(beams, rows, -0.5 * daz * (beams - 1), daz, el0, de, ranges), params,
                 seed))


@pytest.mark.parametrize("params", PARAMS)
def test_the_crafted_scans_are_rejected_refused_or_bounded(params: EbsmParams) -> None:
    outcomes = {name: _check(data, params, 0) for name, data in crafted_scans().items()}
    assert outcomes["zero_steps_2x800"] == "rejected"  # degenerate grid, counted at decode
    built = ("surrounded_1081", "minus_inf_1081", "random_65535", "hair_apart_200")
    assert all(outcomes[name] == "built" for name in built)
    assert set(outcomes.values()) <= {"rejected", "refused", "built"}


def test_a_scan_over_its_budget_raises_and_the_full_budget_builds_it() -> None:
    data = wire_scan(1081, 1, -2.356, 0.004363, 0.0, 0.0, np.full(1081, 0.3))
    scan = vm.decode(data, vm.Kind.SCAN).scan
    with pytest.raises(OverBudgetError):
        build_boundary(scan, EbsmParams(), Budget(20_000))
    budget = Budget()
    build_boundary(scan, EbsmParams(), budget)
    assert 20_000 < budget.used <= BUILD_UNITS


def test_merged_rows_never_admit_more() -> None:
    rng = np.random.default_rng(7)
    grid = ScanGrid.from_fov(360.0, 20000)
    normals = grid.bearings().reshape(-1, 3)
    bounds = rng.uniform(-0.5, 0.5, normals.shape[0])
    lam = rng.uniform(0.0, 3.0, normals.shape[0])
    c, b, lam_m = merged_rows(normals, bounds, lam, 0.5)
    assert c.shape[0] <= MAX_SET_ROWS and b.shape == lam_m.shape == (c.shape[0],)
    v = rng.normal(size=(5000, 3))
    v *= 0.5 / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 0.5)
    ok_merged = (v @ c.T <= b).all(axis=1)
    ok_original = (v @ normals.T <= bounds + 1e-12).all(axis=1)
    assert not (ok_merged & ~ok_original).any()  # the merged set lies inside the original
    assert lam_m.min() == lam.min()


def test_merged_sectors_take_the_least_bound_of_each_run() -> None:
    edges = np.linspace(-math.pi, math.pi, 5001)[None, :]
    bounds = np.random.default_rng(1).uniform(-0.5, 0.5, (1, 5000))
    e, b = merged_sectors(edges, bounds)
    assert b.shape[1] <= MAX_SET_ROWS and e.shape[1] == b.shape[1] + 1
    assert e[0, 0] == edges[0, 0] and e[0, -1] == edges[0, -1]
    k = math.ceil(5000 / MAX_SET_ROWS)
    assert b[0, 0] == bounds[0, :k].min()
