"""Energies of the method (Eq. 2-5), the signed permissible speed b (SPEC §2) and the E-DKB
beta = k_s b (Eq. 29), with numbers worked out by hand from the definitions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from ebsm.energy import (
    desired_energy,
    edkb,
    permissible_kinetic_energy,
    potential_energy,
    potential_ratio,
    signed_bound,
)
from ebsm.params import EbsmParams

P = EbsmParams()  # v_max = 0.5 m/s, d_sf = 0.8 m, m = 1 kg
D = P.d_sf
VM = P.v_max
HEAVY = EbsmParams(mass=2.0)  # E_max = 1/2 * 2 kg * (0.5 m/s)^2 = 0.25 J


def b_of(lam: float, params: EbsmParams = P) -> float:
    return float(signed_bound(np.array(lam), params))


# --- E_max, r, E_p, Ek_hat, E_d -------------------------------------------------------------


def test_e_max_is_half_m_vmax_squared() -> None:
    # 1/2 * 1 kg * 0.25 = 0.125 J ; 1/2 * 2 kg * 0.25 = 0.25 J ; 1/2 * 3 * 4 = 6 J
    assert P.e_max == pytest.approx(0.125, abs=1e-15)
    assert HEAVY.e_max == pytest.approx(0.25, abs=1e-15)
    assert EbsmParams(v_max=2.0, mass=3.0).e_max == pytest.approx(6.0, abs=1e-12)


@pytest.mark.parametrize(
    ("lam_over_d", "r"),
    [
        (0.0, 4.0),  # (2d / (0 + d))^2 = 4, the maximum (paper, after Eq. 3)
        (1.0, 1.0),  # (2d / 2d)^2 = 1: E_p reaches the ceiling at d_sf
        (2.0, 4.0 / 9.0),  # (2 / 3)^2
        (3.0, 0.25),  # (2 / 4)^2
        (1.5, 0.64),  # (2 / 2.5)^2 = 0.8^2
        (0.5, 16.0 / 9.0),  # (2 / 1.5)^2
        (math.inf, 0.0),  # free: no potential
    ],
)
def test_potential_ratio(lam_over_d: float, r: float) -> None:
    got = float(potential_ratio(np.array(lam_over_d * D), D))
    assert got == pytest.approx(r, rel=1e-12, abs=1e-15)


def test_potential_energy_and_permissible_kinetic_energy() -> None:
    lam = np.array([0.0, D, 3.0 * D, math.inf])
    # E_p = r E_max with E_max = 0.25 J: r = 4, 1, 1/4, 0
    np.testing.assert_allclose(potential_energy(lam, HEAVY), [1.0, 0.25, 0.0625, 0.0], atol=1e-15)
    # Ek_hat = |E_max - E_p| = |0.25 - [1, 0.25, 0.0625, 0]| = [0.75, 0, 0.1875, 0.25]
    np.testing.assert_allclose(
        permissible_kinetic_energy(lam, HEAVY), [0.75, 0.0, 0.1875, 0.25], atol=1e-15
    )


def test_desired_energy() -> None:
    # 1/2 * 2 kg * (0.3^2 + 0.4^2) = 0.25 J, for a 2-D and a 3-D command alike
    assert desired_energy(np.array([0.3, 0.4, 0.0]), HEAVY) == pytest.approx(0.25, abs=1e-15)
    assert desired_energy(np.array([0.3, 0.4]), HEAVY) == pytest.approx(0.25, abs=1e-15)
    # 1/2 * 1 kg * (1 + 4 + 4) = 4.5 J
    assert desired_energy(np.array([1.0, -2.0, 2.0]), P) == pytest.approx(4.5, abs=1e-12)
    assert desired_energy(np.zeros(3), P) == 0.0


# --- the signed bound b ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("lam_over_d", "table", "exact"),
    [
        (3.0, 0.866, math.sqrt(3.0) / 2.0),  # r = 1/4:  sqrt(1 - 1/4) = sqrt(3)/2
        (2.0, 0.745, math.sqrt(5.0) / 3.0),  # r = 4/9:  sqrt(5/9) = sqrt(5)/3
        (1.5, 0.600, 0.6),  # r = 0.64: sqrt(0.36) = 0.6
        (1.0, 0.0, 0.0),  # r = 1:    sqrt(0) = 0, approach speed zero at d_sf
    ],
)
def test_head_on_bound_table(lam_over_d: float, table: float, exact: float) -> None:
    b = b_of(lam_over_d * D)
    assert b / VM == pytest.approx(table, abs=5e-4)
    assert b / VM == pytest.approx(exact, abs=1e-12)


def test_bound_is_v_max_for_free_bearings() -> None:
    # lambda = +inf: r = 0, b = v_max sqrt(1 - 0) = v_max
    assert b_of(math.inf) == VM
    assert b_of(1e300) == pytest.approx(VM, rel=1e-15)


def test_bound_inside_safety_distance_is_a_retreat() -> None:
    # lambda = d/2: r = 16/9, v_max sqrt(r - 1) = 0.5 sqrt(7)/3 = 0.44096 < cap 0.5
    assert b_of(0.5 * D) == pytest.approx(-VM * math.sqrt(7.0) / 3.0, abs=1e-12)
    # lambda = 0: r = 4, v_max sqrt(3) = 0.866 > cap v_max -> b = -v_max
    assert b_of(0.0) == pytest.approx(-VM, abs=1e-15)
    # a retreat cap below v_max binds: -min(0.44096, 0.3) = -0.3
    capped = EbsmParams(max_retreat_speed=0.3)
    assert b_of(0.5 * D, capped) == pytest.approx(-0.3, abs=1e-15)
    # ... and a cap above v_max cannot raise it past v_max: -min(0.866, min(0.9, 0.5)) = -0.5
    assert b_of(0.0, EbsmParams(max_retreat_speed=0.9)) == pytest.approx(-VM, abs=1e-15)


@pytest.mark.parametrize("lam_over_d", [0.0, 0.05, 0.2, 0.3, 0.5, 0.9, 0.999])
def test_bound_inside_formula(lam_over_d: float) -> None:
    r = (2.0 / (lam_over_d + 1.0)) ** 2
    expected = -min(VM * math.sqrt(r - 1.0), P.retreat_cap)
    assert b_of(lam_over_d * D) == pytest.approx(expected, abs=1e-12)


def test_bound_is_continuous_at_safety_distance() -> None:
    # b -> 0 from both sides; at d(1 +- 1e-8): |b| ~ v_max sqrt(1e-8) = 5e-5
    assert abs(b_of(D * (1.0 + 1e-8))) < 1e-4
    assert abs(b_of(D * (1.0 - 1e-8))) < 1e-4
    assert b_of(D * (1.0 + 1e-8)) >= 0.0 >= b_of(D * (1.0 - 1e-8))


def test_bound_is_vectorised_over_bearings() -> None:
    lam = np.array([math.inf, 3.0 * D, D, 0.5 * D, 0.0])
    expected = VM * np.array([1.0, math.sqrt(3.0) / 2.0, 0.0, -math.sqrt(7.0) / 3.0, -1.0])
    np.testing.assert_allclose(signed_bound(lam, P), expected, atol=1e-12)


@pytest.mark.parametrize("mass", [0.3, 1.0, 2.5])
@pytest.mark.parametrize("lam_over_d", [(math.sqrt(2.0) - 1.0) + 1e-9, 0.5, 0.8, 1.0, 1.5, 3.0,
                                        10.0, math.inf])
def test_bound_magnitude_is_speed_of_permissible_energy(mass: float, lam_over_d: float) -> None:
    # |b| = sqrt(2 Ek_hat / m) (SPEC §2) wherever the retreat cap does not bind, i.e. for
    # r <= 2 <=> lambda >= (sqrt(2) - 1) d_sf (then v_max sqrt(r - 1) <= v_max = cap).
    params = EbsmParams(mass=mass)
    lam = np.array(lam_over_d * D)
    speed = math.sqrt(2.0 * float(permissible_kinetic_energy(lam, params)) / mass)
    assert abs(b_of(float(lam), params)) == pytest.approx(speed, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("lam_over_d", [0.0, 0.1, 0.3])
def test_bound_magnitude_below_lemma2_distance_is_the_cap(lam_over_d: float) -> None:
    # r > 2: sqrt(2 Ek_hat / m) = v_max sqrt(r - 1) > v_max, so |b| = min(that, cap) = cap
    lam = np.array(lam_over_d * D)
    speed = math.sqrt(2.0 * float(permissible_kinetic_energy(lam, P)) / P.mass)
    assert speed > P.retreat_cap
    assert abs(b_of(float(lam))) == pytest.approx(min(speed, P.retreat_cap), abs=1e-15)


def test_bound_does_not_depend_on_mass() -> None:
    lam = np.array([0.0, 0.3, D, 2.0, math.inf])
    np.testing.assert_array_equal(signed_bound(lam, P), signed_bound(lam, EbsmParams(mass=7.0)))


@given(
    lam=st.one_of(st.floats(0.0, 1e6, allow_nan=False), st.just(math.inf)),
    v_max=st.floats(0.05, 5.0),
    d_sf=st.floats(0.05, 5.0),
)
def test_bound_sign_and_range(lam: float, v_max: float, d_sf: float) -> None:
    params = EbsmParams(v_max=v_max, d_sf=d_sf, max_retreat_speed=v_max)
    b = b_of(lam, params)
    assert math.isfinite(b)
    assert -params.retreat_cap - 1e-15 <= b <= v_max * (1.0 + 1e-15)
    if lam > d_sf * (1.0 + 1e-9):
        assert b >= 0.0
    if lam < d_sf * (1.0 - 1e-9):
        assert b <= 0.0


@given(
    lam1=st.floats(0.0, 100.0),
    lam2=st.floats(0.0, 100.0),
)
def test_bound_grows_with_clearance(lam1: float, lam2: float) -> None:
    lo, hi = sorted((lam1, lam2))
    assert b_of(lo) <= b_of(hi) + 1e-15


# --- E-DKB (Eq. 29) -------------------------------------------------------------------------


def test_edkb_is_k_s_times_bound() -> None:
    # k_s = 0.04 m/(m/s): beta(3 d) = 0.04 * 0.5 * sqrt(3)/2 = 0.017320508 m,
    # beta(0) = 0.04 * (-0.5) = -0.02 m, beta(inf) = 0.04 * 0.5 = 0.02 m
    b = signed_bound(np.array([3.0 * D, 0.0, math.inf]), P)
    np.testing.assert_allclose(edkb(b, 0.04), [0.01 * math.sqrt(3.0), -0.02, 0.02], atol=1e-15)


def test_edkb_matches_eq29_form() -> None:
    # Eq. 29: beta = +-k_s sqrt(|1 - r|) ||v_max||, the sign of (E_max - E_p)
    k_s = 0.075 / 0.5
    for lam in (0.5, 0.7, 0.8, 1.0, 2.4, 10.0):
        r = (2.0 * D / (lam + D)) ** 2
        eq29 = math.copysign(k_s * math.sqrt(abs(1.0 - r)) * VM, 1.0 - r) if r != 1.0 else 0.0
        got = float(edkb(signed_bound(np.array(lam), P), k_s))
        assert got == pytest.approx(eq29, abs=1e-12)


# --- defaults the SPEC ties to other parameters ----------------------------------------------


@pytest.mark.parametrize("v_max", [0.5, 2.0, 3.0])
def test_retreat_speed_defaults_to_v_max(v_max: float) -> None:
    params = EbsmParams(v_max=v_max)
    # lambda = 0: v_max sqrt(3) capped at the default cap, v_max itself (SPEC §2)
    assert params.retreat_cap == pytest.approx(v_max)
    assert b_of(0.0, params) == pytest.approx(-v_max)
    # lambda = d/2: v_max sqrt(7)/3 = 0.882 v_max < v_max, uncapped
    assert b_of(0.5 * params.d_sf, params) == pytest.approx(-v_max * math.sqrt(7.0) / 3.0)
