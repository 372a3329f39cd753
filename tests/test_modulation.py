"""Algorithm 1 (ebsm.modulation.modulate) in both boundary shapes and the workspace projection
P_R of Eq. 30 (SPEC §2, "Two boundary shapes", "Rendering in the joystick workspace")."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import quadprog
from hypothesis import given
from hypothesis import strategies as st
from scipy.optimize import nnls

from ebsm.boundary import Boundary, build_boundary
from ebsm.energy import signed_bound
from ebsm.geometry import ScanGrid, eta
from ebsm.modulation import modulate, project_workspace
from ebsm.params import EbsmParams
from ebsm.scan import Scan

P = EbsmParams()  # v_max 0.5 m/s, d_sf 0.8 m, m 1 kg: E_max = 0.125 J
VM = P.v_max
RING = ScanGrid.from_fov(360.0, 360)  # beam k at -180 + k deg
RING72 = ScanGrid.from_fov(360.0, 72)  # beam k at -180 + 5 k deg
LIDAR = ScanGrid.from_fov(270.0, 1081)
SHAPES = ("halfspace", "radial")


def with_(**kw) -> EbsmParams:
    return dataclasses.replace(P, **kw)


def b_of(lam: float) -> float:
    return float(signed_bound(np.array(lam), P))


def v_at(az_deg: float, speed: float = VM, vz: float = 0.0) -> np.ndarray:
    a = math.radians(az_deg)
    return np.array([speed * math.cos(a), speed * math.sin(a), vz])


def single_return(az_deg: float, lam: float, grid: ScanGrid = RING) -> np.ndarray:
    r = np.full(grid.shape, np.inf)
    r[0, round((az_deg + 180.0) * grid.shape[1] / 360.0) % grid.shape[1]] = lam
    return r


def boundary(ranges: np.ndarray, shape: str = "halfspace", grid: ScanGrid = RING,
             **kw) -> Boundary:
    return build_boundary(Scan(grid, ranges), with_(shape=shape, **kw))


def wall_y(y: float, grid: ScanGrid = RING) -> np.ndarray:
    """Ranges of an infinite wall along x at distance y > 0 to the left."""
    s = np.sin(grid.azimuth_rad)
    return np.where(s > 1e-9, y / np.where(s > 1e-9, s, 1.0), np.inf)[None, :]


# --- nothing active ---------------------------------------------------------------------------


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("v", [(0.2, 0.1, 0.0), (0.0, -0.3, 0.1), (-0.25, 0.25, -0.2),
                               (0.0, 0.0, 0.0), (0.3, 0.4, 0.0)])
def test_v_star_is_v_ref_exactly_when_nothing_is_active(shape: str, v: tuple) -> None:
    # a return at 3 m straight ahead: b = 0.5 sqrt(1 - (1.6/3.8)^2) = 0.45361 > 0.3 = v_x
    B = boundary(single_return(0.0, 3.0), shape)
    v_ref = np.array(v)
    m = modulate(v_ref, B)
    np.testing.assert_array_equal(m.v_star, v_ref)
    assert m.status == "free"
    assert not m.modulated


def test_energies_reported_with_the_set_point() -> None:
    # nearest return at 2 d_sf = 1.6 m: r = 4/9, E_p = 0.125 * 4/9 = 0.055556 J,
    # Ek_hat = 0.125 - 0.055556 = 0.069444 J; E_d = 1/2 (0.09 + 0.16) = 0.125 J
    B = boundary(single_return(90.0, 1.6))
    m = modulate(np.array([0.3, 0.4, 0.0]), B)
    assert m.e_p == pytest.approx(0.125 * 4.0 / 9.0, abs=1e-15)
    assert m.e_k_hat == pytest.approx(0.125 * 5.0 / 9.0, abs=1e-15)
    assert m.e_d == pytest.approx(0.125, abs=1e-15)
    # and in free space E_p = 0, Ek_hat = E_max
    m = modulate(np.zeros(3), Boundary.free(P))
    assert (m.e_p, m.e_k_hat, m.e_d) == (0.0, 0.125, 0.0)


# --- single bearing: halfspace = radial = the closed form -------------------------------------


@pytest.mark.parametrize("lam", [0.3, 0.6, 0.8, 1.0, 1.6, 2.4, 10.0])
@pytest.mark.parametrize("speed", [0.05, 0.2, 0.45, 1.0])
@pytest.mark.parametrize("az", [0.0, 37.0, -120.0])
def test_single_bearing_halfspace_equals_radial(lam: float, speed: float, az: float) -> None:
    ranges = single_return(az, lam)
    v_ref = v_at(az, speed)
    u = eta(math.radians(az), 0.0)
    # Eq. 6: v* = min(|v_ref|, b) u, with |v*| <= v_max
    expected = min(speed, b_of(lam), VM) * u
    got_h = modulate(v_ref, boundary(ranges, "halfspace")).v_star
    got_r = modulate(v_ref, boundary(ranges, "radial")).v_star
    np.testing.assert_allclose(got_h, expected, atol=1e-12)
    np.testing.assert_allclose(got_r, expected, atol=1e-12)


def test_head_on_numbers() -> None:
    # full command toward returns at 3, 2, 1.5, 1 x d_sf: 0.866, 0.745, 0.600, 0 x v_max
    for lam_over_d, frac in ((3.0, 0.8660254), (2.0, 0.7453560), (1.5, 0.6), (1.0, 0.0)):
        for shape in SHAPES:
            got = modulate(v_at(0.0, 1.0), boundary(single_return(0.0, lam_over_d * 0.8), shape))
            np.testing.assert_allclose(got.v_star, [frac * VM, 0.0, 0.0], atol=1e-7)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("tiny", [0.0, 1e-12])
def test_discharge_along_the_nearest_return_when_the_command_is_zero(shape: str,
                                                                     tiny: float) -> None:
    # nearest return at 0.5 m, 60 deg; another at 0.7 m, 150 deg (perpendicular to it)
    r = single_return(60.0, 0.5)
    r[0, 330] = 0.7
    B = boundary(r, shape)
    m = modulate(np.array([tiny, 0.0, 0.0]), B)
    # b_k = -0.5 sqrt((1.6/1.3)^2 - 1) = -0.35875: v* = b_k eta_k, straight away from it
    b_k, b_2 = b_of(0.5), b_of(0.7)
    assert b_k == pytest.approx(-0.358745, abs=1e-6)
    assert b_2 == pytest.approx(-0.185592, abs=1e-6)  # -0.5 sqrt((1.6/1.5)^2 - 1)
    e60, e150 = eta(math.radians(60.0), 0.0), eta(math.radians(150.0), 0.0)
    if shape == "radial":
        np.testing.assert_allclose(m.v_star, b_k * e60, atol=1e-12)
        assert m.status == "discharge"
    else:
        # the halfspace moves off both: the vertex b_k eta_60 + b_2 eta_150 (|v| = 0.404)
        np.testing.assert_allclose(m.v_star, b_k * e60 + b_2 * e150, atol=1e-12)
        assert m.v_star @ e60 <= b_k + 1e-12


def test_radial_discharge_when_the_command_points_at_a_return_inside_d_sf() -> None:
    B = boundary(single_return(0.0, 0.4), "radial")
    m = modulate(v_at(0.0, 0.3), B)
    # b(0.4) = -0.5 sqrt((1.6/1.2)^2 - 1) = -0.5 sqrt(7)/3 = -0.44096: fly back at 0.44096
    np.testing.assert_allclose(m.v_star, [-VM * math.sqrt(7.0) / 3.0, 0.0, 0.0], atol=1e-12)
    assert m.status == "discharge"


# --- speed limit, free and collapsed boundaries --------------------------------------------


@pytest.mark.parametrize("shape", SHAPES)
def test_free_boundary_clips_to_v_max(shape: str) -> None:
    B = Boundary.free(with_(shape=shape))
    np.testing.assert_array_equal(modulate(np.array([0.1, -0.2, 0.3]), B).v_star,
                                  [0.1, -0.2, 0.3])
    # |(3, 4, 0)| = 5 -> 0.5 * (0.6, 0.8, 0)
    np.testing.assert_allclose(modulate(np.array([3.0, 4.0, 0.0]), B).v_star, [0.3, 0.4, 0.0],
                               atol=1e-15)
    np.testing.assert_allclose(modulate(np.array([1e6, 0.0]), B).v_star, [VM, 0.0], atol=1e-15)
    np.testing.assert_allclose(modulate(np.array([0.0, 0.0, -2.0]), B).v_star, [0.0, 0.0, -VM],
                               atol=1e-15)


@pytest.mark.parametrize(
    "shape",
    [
        "halfspace",
        "radial",
    ],
)
def test_free_boundary_clips_3d_commands_keeping_their_direction(shape: str) -> None:
    B = Boundary.free(with_(shape=shape))
    # |(3, 0, 4)| = 5 -> 0.5 * (0.6, 0, 0.8)
    np.testing.assert_allclose(modulate(np.array([3.0, 0.0, 4.0]), B).v_star, [0.3, 0.0, 0.4],
                               atol=1e-12)


@pytest.mark.parametrize("shape", SHAPES)
def test_free_boundary_clips_huge_commands(shape: str) -> None:
    # |v_ref|^2 overflows past ~1.3e154: the set point must still be v_max along v_ref
    B = Boundary.free(with_(shape=shape))
    for big in (1e200, 1e300, -1.7e308):
        np.testing.assert_allclose(modulate(np.array([big, 0.0, 0.0]), B).v_star,
                                   [math.copysign(VM, big), 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(modulate(np.array([1e300, 1e300]), B).v_star,
                               [VM / math.sqrt(2.0), VM / math.sqrt(2.0)], atol=1e-12)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("v", [(0.3, 0.1, 0.0), (0.0, 0.0, 0.0), (-5.0, 2.0, 1.0)])
def test_collapsed_boundary_gives_zero(shape: str, v: tuple) -> None:
    m = modulate(np.array(v), Boundary.collapsed(with_(shape=shape)))
    np.testing.assert_array_equal(m.v_star, np.zeros(3))


@pytest.mark.parametrize("shape", SHAPES)
def test_speed_never_exceeds_v_max(shape: str) -> None:
    r = wall_y(0.5)
    r[0, 180] = 0.2  # and a return just ahead, deep inside d_sf
    B = boundary(r, shape)
    for az in range(-180, 180, 10):
        for speed in (0.1, 0.5, 3.0):
            v = modulate(v_at(az, speed, 0.3 * speed), B).v_star
            assert np.linalg.norm(v) <= VM * (1.0 + 1e-12)


# --- halfspace: every bearing ----------------------------------------------------------------


def test_grazing_approach_halfspace_slides_radial_approaches() -> None:
    # wall at y = 0.8 m = d_sf, command 0.5 m/s at 30 deg toward it
    v_ref = v_at(30.0)
    h = modulate(v_ref, boundary(wall_y(0.8), "halfspace")).v_star
    r = modulate(v_ref, boundary(wall_y(0.8), "radial")).v_star
    # halfspace: no approach to the nearest return (b(d_sf) = 0), but it keeps moving along
    assert h[1] <= 1e-12
    assert h[0] > 0.3
    # radial: the 30 deg bin reads 0.8 / sin 30 = 1.6 m = 2 d_sf, b = 0.5 sqrt(5)/3 = 0.3727
    # along u: it still approaches the wall at 0.3727 sin 30 = 0.1863 m/s
    np.testing.assert_allclose(r, VM * math.sqrt(5.0) / 3.0 * v_ref / VM, atol=1e-9)
    assert r[1] == pytest.approx(0.18634, abs=1e-4)


def test_grazing_approach_halfspace_respects_the_nearest_bound() -> None:
    # wall at 0.9 m: b(0.9) = 0.5 sqrt(1 - (1.6/1.7)^2) = 0.16896 m/s toward it
    v_ref = v_at(30.0)
    h = modulate(v_ref, boundary(wall_y(0.9), "halfspace")).v_star
    assert h[1] <= b_of(0.9) + 1e-12
    r = modulate(v_ref, boundary(wall_y(0.9), "radial")).v_star
    assert r[1] > b_of(0.9)  # the radial form exceeds it (0.197 m/s)


def test_halfspace_keeps_every_bearing_bound_on_a_wall() -> None:
    ranges = wall_y(1.0)
    B = boundary(ranges)
    eta_i = RING.bearings()[0]
    b_i = signed_bound(np.nan_to_num(ranges[0], nan=np.inf), P)
    for az in range(-180, 180, 7):
        v = modulate(v_at(az, 0.9), B).v_star
        assert np.all(eta_i @ v <= b_i + 1e-12)


def test_halfspace_yields_to_measured_returns_behind_a_270_scanner() -> None:
    # return ahead at 0.4 m: v_x <= b = -0.44096 conflicts with the blind sector behind
    # (-v_x <= 0): the assumption yields, the vehicle backs into it at the retreat speed
    r = np.full(LIDAR.shape, np.inf)
    r[0, 540] = 0.4
    B = boundary(r, grid=LIDAR)
    retreat = -VM * math.sqrt(7.0) / 3.0
    for v_ref in (np.zeros(3), np.array([-1.0, 0.0, 0.0]), np.array([0.5, 0.0, 0.0])):
        m = modulate(v_ref, B)
        assert m.status == "yielded"
        np.testing.assert_allclose(m.v_star, [retreat, 0.0, 0.0], atol=1e-12)  # no faster


def test_corridor_narrower_than_two_d_sf_stays_finite_and_approaches_neither_wall() -> None:
    # walls at y = +0.5 and y = -0.7 m, both inside d_sf: every bearing that sees either wall
    # closer than d_sf forbids approaching it, so the vehicle holds (no lateral or forward
    # motion: the forward bearings see the walls inside d_sf too); v_z passes
    s = np.sin(RING.azimuth_rad)
    ranges = np.where(s > 1e-9, 0.5 / np.where(s > 1e-9, s, 1.0),
                      np.where(s < -1e-9, -0.7 / np.where(s < -1e-9, s, 1.0), np.inf))[None]
    B = boundary(ranges)
    inside = B.normals[~B.assumed & (B.bounds_mps < 0.0)]
    for v_ref in (np.zeros(3), v_at(0.0), v_at(90.0), v_at(-90.0), np.array([0.3, 0.3, 0.2])):
        m = modulate(v_ref, B)
        assert m.status == "infeasible"
        assert np.all(np.isfinite(m.v_star))
        assert np.linalg.norm(m.v_star) <= VM * (1.0 + 1e-12)
        assert float((inside @ m.v_star).max()) <= 1e-12
        np.testing.assert_allclose(m.v_star[:2], [0.0, 0.0], atol=1e-12)
        assert m.v_star[2] == pytest.approx(v_ref[2], abs=1e-12)


SQUEEZE_GRIDS = {"ring360": RING, "lidar270": LIDAR, "ring72": RING72,
                 "grid3d": ScanGrid.from_fov(360.0, 36, 5, 60.0)}


@given(
    grid=st.sampled_from(sorted(SQUEEZE_GRIDS)),
    shape=st.sampled_from(SHAPES),
    seed=st.integers(0, 2**32 - 1),
    spread=st.sampled_from([0.0, 0.05, 0.4]),
    command=st.tuples(*[st.floats(-1e9, 1e9, allow_nan=False)] * 3),
    scale=st.sampled_from([0.0, 1e-3, 0.3, 1.0, 1e9]),
)
def test_a_squeeze_never_approaches_a_return_inside_d_sf(
    grid: str, shape: str, seed: int, spread: float, command: tuple, scale: float
) -> None:
    # every return inside d_sf (ties, near-ties, and a spread of ranges), any command
    g = SQUEEZE_GRIDS[grid]
    rng = np.random.default_rng(seed)
    lam = 0.3 + spread * rng.random(g.shape) * (P.d_sf - 0.3 - 1e-3) / max(spread, 1e-300)
    lam = np.where(spread == 0.0, 0.3, lam)
    B = boundary(lam, shape, g)
    v_ref = np.array(command) / max(1.0, float(np.abs(command).max())) * scale
    m = modulate(v_ref, B)
    inside = B.normals[~B.assumed & (B.bounds_mps < 0.0)]
    assert inside.shape[0] > 0
    assert np.all(np.isfinite(m.v_star))
    assert float(np.linalg.norm(m.v_star)) <= VM * (1.0 + 1e-9)
    assert float((inside @ m.v_star).max()) <= 1e-9


def test_the_fuzz_campaigns_squeezes_approach_nothing() -> None:
    # 1081 beams over 270 degrees all at 0.3 m with command (0.4, 0.1) used to give
    # v* = (-0.19, 0.19): 0.27 m/s toward the return at +135 degrees
    B = boundary(np.full(LIDAR.shape, 0.3), grid=LIDAR)
    m = modulate(np.array([0.4, 0.1, 0.0]), B)
    np.testing.assert_allclose(m.v_star, 0.0, atol=1e-12)
    # a command of 1e9 m/s with two returns at 0.3335 m
    r = np.full(RING.shape, np.inf)
    r[0, [100, 250]] = 0.3335
    for shape in SHAPES:
        B = boundary(r, shape)
        inside = B.normals[~B.assumed & (B.bounds_mps < 0.0)]
        for az in range(0, 360, 10):
            m = modulate(v_at(az, 1e9), B)
            assert float((inside @ m.v_star).max()) <= 1e-9


def test_equally_near_returns_are_not_broken_by_beam_order() -> None:
    # a ring of equal returns: the nearest bearing is their mean (none here: the first beam
    # then, for display), and a zero command inside d_sf does not discharge toward the
    # opposite return of the first beam; with the returns in front of a 270-degree scanner the
    # nearest bearing is straight ahead, not the first beam at -135 degrees
    B = boundary(np.full(LIDAR.shape, 0.5), "radial", LIDAR)
    np.testing.assert_allclose(B.nearest_bearing, [1.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(modulate(np.zeros(3), B).v_star, 0.0, atol=1e-12)
    two = np.full(RING.shape, np.inf)
    two[0, [150, 210]] = 0.5  # -30 and +30 degrees
    B = boundary(two, "radial")
    np.testing.assert_allclose(B.nearest_bearing, [1.0, 0.0, 0.0], atol=1e-9)
    v = modulate(np.zeros(3), B).v_star
    assert v[0] < 0.0 and abs(v[1]) <= 1e-12  # straight back, between the two


# --- input forms ------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", SHAPES)
def test_two_and_three_component_commands_agree(shape: str) -> None:
    B = boundary(wall_y(0.7), shape)
    for az in range(-180, 180, 15):
        v3 = v_at(az, 0.4)
        got2 = modulate(v3[:2], B).v_star
        got3 = modulate(v3, B).v_star
        assert got2.shape == (2,)
        np.testing.assert_allclose(got2, got3[:2], atol=1e-12, rtol=0)  # to solver rounding
        assert abs(got3[2]) <= 1e-15


@pytest.mark.parametrize("bad", [(1.0,), (1.0, 2.0, 3.0, 4.0)])
def test_commands_of_other_lengths_are_refused(bad: tuple) -> None:
    with pytest.raises(ValueError):
        modulate(np.array(bad), Boundary.free(P))


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("v", [(np.nan, 0.0, 0.0), (0.1, np.inf, 0.0), (0.0, 0.0, -np.inf),
                               (np.nan, np.nan), (np.inf, 0.2)])
def test_non_finite_commands_are_zero(shape: str, v: tuple) -> None:
    far = boundary(single_return(0.0, 3.0), shape)
    m = modulate(np.array(v), far)
    np.testing.assert_array_equal(m.v_star, np.zeros(len(v)))
    assert m.status == "invalid_input"
    assert m.e_d == 0.0
    # inside d_sf a zero command still discharges: the same set point as an explicit zero
    near = boundary(single_return(0.0, 0.4), shape)
    m = modulate(np.array(v), near)
    np.testing.assert_allclose(m.v_star, modulate(np.zeros(len(v)), near).v_star, atol=0)
    assert m.status == "invalid_input"
    assert np.all(np.isfinite(m.v_star))


@pytest.mark.parametrize("shape", SHAPES)
def test_radial_planar_passes_the_vertical_part(shape: str) -> None:
    # wall ahead at 1.0 m: b = 0.22906, v_z passes. Halfspace: the nearest point of the set
    # is (b, 0, 0.2). Radial: the command is first clipped to v_max (x 0.5 / |(0.5, 0, 0.2)|,
    # keeping its direction), then the horizontal part is clamped
    B = boundary(single_return(0.0, 1.0), shape)
    v = modulate(np.array([0.5, 0.0, 0.2]), B).v_star
    vz = 0.2 if shape == "halfspace" else 0.2 * 0.5 / math.hypot(0.5, 0.2)
    np.testing.assert_allclose(v, [b_of(1.0), 0.0, vz], atol=1e-12)


def test_radial_form_is_eq6_on_random_bins() -> None:
    rng = np.random.default_rng(3)
    lam = rng.choice([0.3, 0.7, 0.8, 0.9, 1.5, 3.0, np.inf], size=RING72.shape)
    B = boundary(lam, "radial", RING72)
    b_bins = signed_bound(lam[0], P)
    inside = RING72.bearings()[0][b_bins < 0.0]
    exact = 0
    for _ in range(300):
        az = rng.uniform(-180.0, 180.0)
        speed = rng.uniform(0.01, 1.0)
        u = eta(math.radians(az), 0.0)
        k = math.floor((az + 180.0 + 2.5) / 5.0) % 72  # bin k spans -180 + 5k +- 2.5 deg
        expected = min(speed, float(b_bins[k])) * u
        expected *= min(1.0, VM / max(np.linalg.norm(expected), 1e-300))
        got = modulate(speed * u, B).v_star
        if b_bins[k] >= 0.0 or float((inside @ expected).max()) <= 0.0:
            np.testing.assert_allclose(got, expected, atol=1e-12)  # Eq. 6 as it stands
            exact += 1
        else:
            # a discharge that would head toward another return inside d_sf: the nearest
            # velocity that approaches none (SPEC §2, the squeeze rule)
            assert float((inside @ got).max()) <= 1e-12
            q = quadprog.solve_qp(np.eye(3) + 1e-12 * np.eye(3), expected, -inside.T,
                                  np.zeros(inside.shape[0]))[0]
            np.testing.assert_allclose(got, q, atol=1e-9)
    assert exact >= 150


# --- the workspace projection (Eq. 30) -------------------------------------------------------


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("k_s", [0.04, 0.15])
def test_project_workspace_is_k_s_times_modulation(shape: str, k_s: float) -> None:
    rng = np.random.default_rng(11)
    r = wall_y(0.9)
    r[0, 170] = 0.5
    B = boundary(r, shape)
    for _ in range(100):
        xi = rng.normal(size=3) * k_s * VM
        # equal to solver rounding (1e-12 m/s in velocity units, times k_s)
        np.testing.assert_allclose(project_workspace(xi, B, k_s),
                                   k_s * modulate(xi / k_s, B).v_star, atol=1e-12 * k_s, rtol=0)
    xi2 = np.array([0.01, -0.02])
    np.testing.assert_allclose(project_workspace(xi2, B, k_s),
                               k_s * modulate(xi2 / k_s, B).v_star, atol=1e-12 * k_s, rtol=0)


def test_project_workspace_head_on_is_beta() -> None:
    # k_s = 0.1: a handle pushed 0.08 m toward a return at 2.4 m = 3 d_sf stops at
    # beta = k_s b = 0.1 * 0.5 * sqrt(3)/2 = 0.0433 m (Eq. 30)
    B = boundary(single_return(0.0, 2.4))
    np.testing.assert_allclose(project_workspace(np.array([0.08, 0.0, 0.0]), B, 0.1),
                               [0.025 * math.sqrt(3.0), 0.0, 0.0], atol=1e-12)


# --- against an independent solver ----------------------------------------------------------


def _halfspace_reference_check(ranges: np.ndarray, v_ref: np.ndarray) -> None:
    B = boundary(ranges, "halfspace", RING72)
    v = modulate(v_ref, B).v_star
    eta_i = RING72.bearings()[0]
    b_i = signed_bound(ranges[0], P)
    assert np.all(eta_i @ v <= b_i + 1e-9)  # every bearing
    assert np.linalg.norm(v) <= VM * (1.0 + 1e-12)
    # the 5 deg ring is densified (rows between adjacent returns, ebsm.boundary): the
    # reference projects onto the boundary's own rows, which hold every beam's row
    A, b = B.normals, B.bounds_mps
    q = quadprog.solve_qp(np.eye(3), v_ref, -A.T, -b)[0]
    if q @ q < VM * VM * (1.0 - 1e-6):
        np.testing.assert_allclose(v, q, atol=1e-9)
    else:
        assert abs(np.linalg.norm(v) - VM) <= 1e-9
        on = np.abs(A @ v - b) <= 1e-9
        _, res = nnls(np.column_stack([A[on].T, v]), v_ref - v)
        assert res <= 1e-8


@given(
    ranges=st.lists(
        st.one_of(st.floats(0.8, 6.0), st.just(math.inf)), min_size=72, max_size=72
    ),
    az=st.floats(-180.0, 180.0),
    speed=st.floats(0.0, 1.5),
    vz=st.floats(-0.5, 0.5),
)
def test_halfspace_is_the_euclidean_projection(ranges: list, az: float, speed: float,
                                               vz: float) -> None:
    # every return at or beyond d_sf: V holds 0, so it is never empty
    _halfspace_reference_check(np.array([ranges]), v_at(az, speed, vz))
