"""REP 117 handling (clean_ranges, build_boundary), unknown-bearing policies and the elevation
coverage of a planar scan (SPEC §2, "Invalid and missing ranges", "Unknown bearings")."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ebsm.boundary import Boundary, build_boundary
from ebsm.energy import signed_bound
from ebsm.geometry import ScanGrid, eta
from ebsm.modulation import modulate
from ebsm.params import EbsmParams
from ebsm.scan import Scan, clean_ranges

P = EbsmParams()  # v_max 0.5 m/s, d_sf 0.8 m, unknown "sector" at d_sf, fill 5 deg
VM = P.v_max
D_SF = P.d_sf
RING = ScanGrid.from_fov(360.0, 360)  # beam k at azimuth -180 + k degrees
LIDAR = ScanGrid.from_fov(270.0, 1081)  # 0.25 deg, beam k at -135 + k/4 degrees
CAMERA = ScanGrid.from_fov(90.0, 91)  # 1 deg, beam k at -45 + k degrees


def ring_beam(az_deg: float) -> int:
    return round(az_deg + 180.0) % 360


def b_of(lam: float, params: EbsmParams = P) -> float:
    return float(signed_bound(np.array(lam), params))


def with_(**kw) -> EbsmParams:
    return dataclasses.replace(P, **kw)


def v_at(az_deg: float, speed: float = VM, vz: float = 0.0) -> np.ndarray:
    a = math.radians(az_deg)
    return np.array([speed * math.cos(a), speed * math.sin(a), vz])


def free_scan(grid: ScanGrid) -> np.ndarray:
    return np.full(grid.shape, np.inf)


def vstar(ranges: np.ndarray, grid: ScanGrid, v_ref: np.ndarray, params: EbsmParams = P,
          **scan_kw) -> np.ndarray:
    return modulate(v_ref, build_boundary(Scan(grid, ranges, **scan_kw), params)).v_star


def azimuths_deg(boundary: Boundary) -> np.ndarray:
    n = boundary.normals
    return np.degrees(np.arctan2(n[:, 1], n[:, 0]))


# --- REP 117 ---------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", ["halfspace", "radial"])
def test_plus_inf_is_free_and_not_range_max(shape: str) -> None:
    # +inf everywhere: no constraint at all. Substituting range_max = 2 m would have given
    # b(2) = 0.5 sqrt(1 - (1.6/2.8)^2) = 0.41 m/s.
    B = build_boundary(Scan(RING, free_scan(RING), range_max_m=2.0), with_(shape=shape))
    assert B.normals.shape == (0, 3)
    assert B.nearest_lambda_m == math.inf
    for az in range(-180, 180, 15):
        v = v_at(az)
        m = modulate(v, B)
        np.testing.assert_array_equal(m.v_star, v)
        assert m.status == "free"


def test_minus_inf_is_zero_range_full_repulsion() -> None:
    r = free_scan(RING)
    r[0, ring_beam(0)] = -np.inf
    B = build_boundary(Scan(RING, r), P)
    # lambda = 0: r = 4, retreat v_max sqrt(3) capped at v_max: b = -0.5
    np.testing.assert_array_equal(B.lambda_m, [0.0])
    np.testing.assert_allclose(B.bounds_mps, [-VM], atol=1e-15)
    assert B.nearest_lambda_m == 0.0
    np.testing.assert_allclose(B.nearest_bearing, [1.0, 0.0, 0.0], atol=1e-15)
    # a zero command retreats at full speed, a forward one too
    np.testing.assert_allclose(modulate(np.zeros(3), B).v_star, [-VM, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(modulate(v_at(0.0), B).v_star, [-VM, 0.0, 0.0], atol=1e-12)


def test_minus_inf_stays_full_repulsion_with_range_min_and_radius() -> None:
    r = free_scan(RING)
    r[0, ring_beam(90)] = -np.inf
    c = clean_ranges(Scan(RING, r, range_min_m=0.2), vehicle_radius_m=0.3)
    assert c.lambda_m[0, ring_beam(90)] == 0.0
    assert not c.unknown[0, ring_beam(90)]


def test_clean_ranges_classifies_every_value() -> None:
    grid = ScanGrid.from_fov(360.0, 8)
    raw = np.array([[np.inf, -np.inf, np.nan, -0.5, 0.05, 0.1, 2.0, 1e300]])
    c = clean_ranges(Scan(grid, raw, range_min_m=0.1))
    # NaN, negative finite and below range_min (0.05 < 0.1) are unknown with lambda NaN;
    # range_min itself (0.1) is a valid reading
    np.testing.assert_array_equal(c.unknown, [[False, False, True, True, True, False, False,
                                               False]])
    np.testing.assert_array_equal(c.lambda_m[0, [0, 1, 5, 6, 7]], [np.inf, 0.0, 0.1, 2.0, 1e300])
    assert np.isnan(c.lambda_m[0, [2, 3, 4]]).all()
    assert c.rejected == 1


def test_negative_ranges_are_rejected_and_counted() -> None:
    r = np.full(RING.shape, 2.0)
    r[0, [10, 100, 200]] = [-1.0, -1e-9, -1e300]
    c = clean_ranges(Scan(RING, r))
    assert c.rejected == 3
    assert c.unknown[0, [10, 100, 200]].all()
    B = build_boundary(Scan(RING, r), P)
    assert B.rejected == 3
    # isolated rejected beams are narrow dropouts: they take the wall's 2 m, never a negative
    assert np.all(B.lambda_m >= 0.0)
    assert np.all(np.isfinite(B.bounds_mps))
    assert build_boundary(Scan(RING, np.full(RING.shape, -3.0)), P).rejected == 360


def test_rejected_count_is_zero_for_valid_scans() -> None:
    r = free_scan(RING)
    r[0, :5] = [np.nan, -np.inf, 0.0, 1.0, np.inf]
    assert build_boundary(Scan(RING, r), P).rejected == 0


def test_vehicle_radius_is_subtracted() -> None:
    params = with_(vehicle_radius=0.3)
    r = free_scan(RING)
    r[0, ring_beam(0)] = 1.5  # clearance 1.2: b = 0.5 sqrt(1 - (1.6/2.0)^2) = 0.5 * 0.6 = 0.3
    r[0, ring_beam(90)] = 0.2  # inside the hull: clearance clipped to 0, b = -0.5
    B = build_boundary(Scan(RING, r), params)
    order = np.argsort(azimuths_deg(B))
    np.testing.assert_allclose(B.lambda_m[order], [1.2, 0.0], atol=1e-12)
    np.testing.assert_allclose(B.bounds_mps[order], [0.3, -0.5], atol=1e-12)
    assert B.nearest_lambda_m == 0.0
    # head-on at full speed is slowed to 0.3 m/s
    only_ahead = free_scan(RING)
    only_ahead[0, ring_beam(0)] = 1.5
    np.testing.assert_allclose(vstar(only_ahead, RING, v_at(0.0), params), [0.3, 0.0, 0.0],
                               atol=1e-12)


def test_vehicle_radius_keeps_free_and_clean_ranges_agrees() -> None:
    raw = np.array([[np.inf, -np.inf, 0.1, 0.25, 2.0]])
    c = clean_ranges(Scan(ScanGrid.from_fov(360.0, 5), raw), vehicle_radius_m=0.25)
    np.testing.assert_allclose(c.lambda_m, [[np.inf, 0.0, 0.0, 0.0, 1.75]])


# --- narrow dropouts --------------------------------------------------------------------------


def test_narrow_dropout_in_a_wall_takes_the_smallest_neighbour() -> None:
    # wall x = 2 m: beam at azimuth a reads 2 / cos(a); beams -1, 0, +1 deg drop out
    a = RING.azimuth_rad
    c = np.cos(a)
    wall = np.where(c > 1e-9, 2.0 / np.where(c > 1e-9, c, 1.0), np.inf)[None, :]
    r = wall.copy()
    r[0, [ring_beam(-1), ring_beam(0), ring_beam(1)]] = np.nan
    B = build_boundary(Scan(RING, r), P)
    assert not B.assumed.any()  # nothing blocked by assumption
    near = 2.0 / math.cos(math.radians(2.0))  # both neighbours read 2 / cos(2 deg) = 2.00122
    assert B.nearest_lambda_m == pytest.approx(near, rel=1e-12)
    filled = np.isin(np.round(azimuths_deg(B)), [-1.0, 0.0, 1.0])
    assert filled.sum() == 3  # not freed either: the three bearings hold a constraint
    np.testing.assert_allclose(B.lambda_m[filled], near, rtol=1e-12)
    # head-on: b(2.00122) = 0.5 sqrt(1 - (1.6/2.80122)^2) = 0.41045 m/s (b(2) = 0.41033)
    got = vstar(r, RING, v_at(0.0))
    assert got[0] == pytest.approx(b_of(near), abs=1e-9)
    assert got[0] == pytest.approx(0.41045, abs=1e-4)


def test_narrow_dropout_in_free_space_frees_nothing_and_blocks_nothing() -> None:
    r = free_scan(RING)
    r[0, [ring_beam(-1), ring_beam(0), ring_beam(1)]] = np.nan
    B = build_boundary(Scan(RING, r), P)
    assert B.normals.shape[0] == 0
    np.testing.assert_array_equal(vstar(r, RING, v_at(0.0)), v_at(0.0))


def test_narrow_dropout_next_to_minus_inf_takes_zero() -> None:
    r = free_scan(RING)
    r[0, ring_beam(0)] = -np.inf
    r[0, ring_beam(1)] = np.nan
    B = build_boundary(Scan(RING, r), P)
    np.testing.assert_allclose(B.lambda_m, [0.0, 0.0])


def test_narrow_dropout_at_the_edge_of_the_field_of_view_takes_its_one_neighbour() -> None:
    r = free_scan(LIDAR)
    r[0, :3] = np.nan
    r[0, 3] = 1.3
    B = build_boundary(Scan(LIDAR, r), P)
    measured = ~B.assumed
    np.testing.assert_allclose(B.lambda_m[measured], [1.3, 1.3, 1.3, 1.3])


def test_wide_dropout_blocks_toward_it_under_sector() -> None:
    # 10 NaN beams (10 deg > 5 deg) around azimuth 0 of a wall at 2 m: one assumed obstacle at
    # unknown_range = d_sf on the run's centre: b = 0, no approach toward it
    r = np.full(RING.shape, 2.0)
    r[0, ring_beam(-5) : ring_beam(5)] = np.nan  # beams -5 .. +4 deg, centre -0.5 deg
    B = build_boundary(Scan(RING, r), P)
    assert B.assumed.sum() == 1
    assert azimuths_deg(B)[B.assumed][0] == pytest.approx(-0.5, abs=1e-9)
    assert B.bounds_mps[B.assumed][0] == pytest.approx(0.0, abs=1e-15)
    got = vstar(r, RING, v_at(-0.5))
    assert np.linalg.norm(got) < 1e-9


@pytest.mark.parametrize(("beams", "filled"), [(19, True), (21, False)])
def test_fill_width_threshold_at_quarter_degree(beams: int, filled: bool) -> None:
    # 0.25 deg beams: 19 beams = 4.75 deg < 5 (filled), 21 beams = 5.25 deg (a sector)
    r = np.full(LIDAR.shape, 2.0)
    r[0, 540 - beams // 2 : 540 - beams // 2 + beams] = np.nan
    B = build_boundary(Scan(LIDAR, r), P)
    n_pieces = int(B.assumed.sum()) - 1  # minus the piece of the blind sector behind
    assert n_pieces == (0 if filled else 1)


@pytest.mark.parametrize(("grid", "start", "beams"), [(LIDAR, 530, 20), (RING, 100, 5)],
                         ids=["quarter-degree", "ring"])
def test_run_exactly_fill_width_is_not_filled(grid: ScanGrid, start: int, beams: int) -> None:
    r = np.full(grid.shape, 2.0)
    r[0, start : start + beams] = np.nan  # exactly 5 deg: not narrower than 5 deg
    B = build_boundary(Scan(grid, r), P)
    assert int(B.assumed.sum()) - (0 if grid.full_circle else 1) == 1


def test_run_exactly_fill_width_is_not_filled_at_one_degree() -> None:
    grid = ScanGrid.from_fov(270.0, 271)
    r = np.full(grid.shape, 2.0)
    r[0, 100:105] = np.nan  # 5 beams * 1 deg = 5 deg
    assert int(build_boundary(Scan(grid, r), P).assumed.sum()) == 2  # the run + blind sector


def test_narrow_dropout_takes_smallest_neighbour_away_from_the_seam() -> None:
    r = np.full(RING.shape, 3.0)
    r[0, 12] = 1.0
    r[0, [10, 11]] = np.nan  # neighbours: beam 9 (3.0 m) and beam 12 (1.0 m)
    B = build_boundary(Scan(RING, r), P)
    idx = np.isin(np.round(azimuths_deg(B)), [-170.0, -169.0])
    np.testing.assert_allclose(B.lambda_m[idx], [1.0, 1.0])


@pytest.mark.parametrize(
    ("dropped", "near_beam", "probe_deg"),
    [
        ([0, 1], 2, -179.5),  # NaN at -180, -179 deg; 1.0 m at -178 deg, 3.0 m at 179 deg
        ([358, 359], 0, 178.5),  # NaN at 178, 179 deg; 1.0 m at -180 deg, 3.0 m at 177 deg
    ],
    ids=["from-beam-0", "up-to-beam-359"],
)
@pytest.mark.parametrize("shape", ["halfspace", "radial"])
def test_narrow_dropout_at_the_seam_takes_smallest_neighbour(
    shape: str, dropped: list, near_beam: int, probe_deg: float
) -> None:
    r = np.full(RING.shape, 3.0)
    r[0, near_beam] = 1.0
    r[0, dropped] = np.nan
    B = build_boundary(Scan(RING, r), with_(shape=shape))
    idx = np.isin(np.round(azimuths_deg(B)) % 360.0, (np.array(dropped) - 180.0) % 360.0)
    np.testing.assert_allclose(B.lambda_m[idx], [1.0, 1.0])
    # radial toward the dropout: b(1.0) = 0.5 sqrt(1 - (1.6/1.8)^2) = 0.22906 m/s, not b(3.0)
    assert B.radial_bound_mps(eta(math.radians(probe_deg), 0.0)) == pytest.approx(0.22906,
                                                                               abs=1e-4)


# --- unknown policies -------------------------------------------------------------------------


@pytest.mark.parametrize("shape", ["halfspace", "radial"])
def test_sector_behind_270_scanner_blocks_backward_only(shape: str) -> None:
    params = with_(shape=shape)
    B = build_boundary(Scan(LIDAR, free_scan(LIDAR)), params)
    # the 89.75 deg blind sector is one piece, an obstacle at d_sf straight behind: b = 0
    assert B.assumed.all()
    assert B.normals.shape[0] == 1
    np.testing.assert_allclose(B.normals[0], [-1.0, 0.0, 0.0], atol=1e-12)
    assert B.bounds_mps[0] == pytest.approx(0.0, abs=1e-15)
    assert B.nearest_lambda_m == math.inf  # an assumption is not a measured return
    for v in (v_at(0.0), v_at(90.0), v_at(-90.0), v_at(45.0), v_at(0.0, 0.2)):
        np.testing.assert_array_equal(modulate(v, B).v_star, v)  # forward and strafing free
    assert np.linalg.norm(modulate(v_at(180.0), B).v_star) < 1e-12  # backward blocked


def test_sector_halfspace_removes_backward_component() -> None:
    B = build_boundary(Scan(LIDAR, free_scan(LIDAR)), P)
    np.testing.assert_allclose(modulate(np.array([-0.3, 0.4, 0.0]), B).v_star,
                               [0.0, 0.4, 0.0], atol=1e-12)


@pytest.mark.parametrize("shape", ["halfspace", "radial"])
def test_camera_90_allows_forward_flight_only(shape: str) -> None:
    B = build_boundary(Scan(CAMERA, free_scan(CAMERA)), with_(shape=shape))
    # the 269 deg blind arc is split into 3 pieces of 89.67 deg, centres +-90.33 and 180 deg
    assert B.assumed.sum() == 3
    np.testing.assert_allclose(np.sort(np.abs(azimuths_deg(B))), [90.0 + 1 / 3, 90.0 + 1 / 3,
                                                                  180.0], atol=1e-9)
    np.testing.assert_array_equal(modulate(v_at(0.0), B).v_star, v_at(0.0))
    for az in (90.0, -90.0, 135.0, 180.0, -135.0):
        assert np.linalg.norm(modulate(v_at(az), B).v_star) <= 0.01 * VM
    if shape == "halfspace":
        # a diagonal command keeps only its forward part: (0.3, 0.3) -> ~(0.3, 0)
        got = modulate(np.array([0.3, 0.3, 0.0]), B).v_star
        assert got[0] == pytest.approx(0.3, abs=0.01)
        assert abs(got[1]) <= 0.01 * got[0]


def test_strict_270_leaves_a_45_degree_forward_cone() -> None:
    B = build_boundary(Scan(LIDAR, free_scan(LIDAR)), with_(unknown="strict"))
    assert B.assumed.all()
    # the blind arc starts at 135.125 deg: allowed directions are within 45.125 deg of +x
    for az in (0.0, 30.0, -44.0, 44.0):
        np.testing.assert_array_equal(modulate(v_at(az), B).v_star, v_at(az))
    for az in (90.0, -90.0):
        got = modulate(v_at(az), B).v_star
        # projected onto the cone edge: |v*| = 0.5 cos(44.875 deg) = 0.35432
        assert np.linalg.norm(got) == pytest.approx(VM * math.cos(math.radians(44.875)),
                                                    abs=1e-3)
        assert abs(math.degrees(math.atan2(got[1], got[0]))) == pytest.approx(45.125, abs=0.01)
    for az in (135.0, 180.0, -150.0):
        assert np.linalg.norm(modulate(v_at(az), B).v_star) <= 2e-3


def test_strict_constrains_every_unknown_beam_in_the_field_of_view() -> None:
    r = np.full(RING.shape, np.inf)
    r[0, ring_beam(90)] = np.nan  # one dropout next to free beams
    r[0, ring_beam(0) - 20 : ring_beam(0) + 20] = np.nan  # 40 deg unknown ahead
    B = build_boundary(Scan(RING, r), with_(unknown="strict"))
    # the narrow dropout takes its free neighbours; the 40 wide-run beams each hold an
    # obstacle at unknown_range
    assert B.assumed.sum() == 40
    assert np.linalg.norm(vstar(r, RING, v_at(0.0), with_(unknown="strict"))) < 1e-9
    np.testing.assert_array_equal(vstar(r, RING, v_at(180.0), with_(unknown="strict")),
                                  v_at(180.0))
    # strafing would approach the assumed obstacle at 19 deg: projected onto the cone edge
    # at 19 + 90 = 109 deg, |v*| = 0.5 cos(19 deg) = 0.47275
    got = vstar(r, RING, v_at(90.0), with_(unknown="strict"))
    assert np.linalg.norm(got) == pytest.approx(VM * math.cos(math.radians(19.0)), abs=1e-9)
    assert math.degrees(math.atan2(got[1], got[0])) == pytest.approx(109.0, abs=1e-6)


@pytest.mark.parametrize("grid", [LIDAR, CAMERA, RING], ids=["lidar", "camera", "ring"])
@pytest.mark.parametrize("shape", ["halfspace", "radial"])
def test_free_policy_treats_unknown_as_free(grid: ScanGrid, shape: str) -> None:
    params = with_(unknown="free", shape=shape)
    r = free_scan(grid)
    r[0, : grid.shape[1] // 3] = np.nan  # a wide unknown run as well
    B = build_boundary(Scan(grid, r), params)
    assert B.normals.shape[0] == 0
    for az in range(-180, 180, 30):
        np.testing.assert_array_equal(modulate(v_at(az), B).v_star, v_at(az))


@pytest.mark.parametrize("unknown", ["sector", "strict"])
@pytest.mark.parametrize("shape", ["halfspace", "radial"])
def test_all_unknown_ring_blocks_horizontal_flight(unknown: str, shape: str) -> None:
    # unknown is never free by accident: a scan of nothing but NaN stops horizontal motion
    params = with_(unknown=unknown, shape=shape)
    B = build_boundary(Scan(RING, np.full(RING.shape, np.nan)), params)
    for az in range(-180, 180, 20):
        assert np.linalg.norm(modulate(v_at(az), B).v_star[:2]) <= 1e-9


def test_sector_pieces_of_a_3d_grid_are_per_row() -> None:
    grid = ScanGrid.from_fov(270.0, 55, rows=3, fov_el_deg=30.0)
    B = build_boundary(Scan(grid, free_scan(grid)), P)
    assert B.assumed.sum() == 3
    el = np.degrees(np.arcsin(B.normals[:, 2]))
    np.testing.assert_allclose(np.sort(el), [-15.0, 0.0, 15.0], atol=1e-9)


def test_unknown_range_is_honoured() -> None:
    # unknown_range 1.6 = 2 d_sf: b = 0.5 sqrt(1 - 4/9) = 0.3727: backing up at that speed
    params = with_(unknown_range=1.6)
    got = modulate(v_at(180.0), build_boundary(Scan(LIDAR, free_scan(LIDAR)), params)).v_star
    np.testing.assert_allclose(got, [-VM * math.sqrt(5.0) / 3.0, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("d_sf", [0.5, 1.0, 1.2])
def test_unknown_range_defaults_to_d_sf(d_sf: float) -> None:
    # the blind sector holds an obstacle at d_sf: b = 0, so backing up is blocked, and a zero
    # command holds still (an obstacle assumed inside d_sf would push the vehicle forward)
    params = EbsmParams(d_sf=d_sf)
    B = build_boundary(Scan(LIDAR, free_scan(LIDAR)), params)
    np.testing.assert_allclose(B.lambda_m[B.assumed], [d_sf])
    np.testing.assert_allclose(B.bounds_mps[B.assumed], [0.0], atol=1e-15)
    got = modulate(np.zeros(3), build_boundary(Scan(LIDAR, free_scan(LIDAR)), params)).v_star
    np.testing.assert_allclose(got, np.zeros(3), atol=1e-12)


# --- directions outside a planar scan's coverage -------------------------------------------


@pytest.mark.parametrize("shape", ["halfspace", "radial"])
@pytest.mark.parametrize("unknown", ["sector", "strict", "free"])
def test_straight_up_is_only_limited_by_v_max(shape: str, unknown: str) -> None:
    params = with_(shape=shape, unknown=unknown)
    # a ring of returns at 0.9 m (b = 0.5 sqrt(1 - (1.6/1.7)^2) = 0.169 m/s) behind a 270 scan
    B = build_boundary(Scan(LIDAR, np.full(LIDAR.shape, 0.9)), params)
    np.testing.assert_array_equal(modulate(np.array([0.0, 0.0, 0.45]), B).v_star,
                                  [0.0, 0.0, 0.45])
    np.testing.assert_array_equal(modulate(np.array([0.0, 0.0, -0.3]), B).v_star,
                                  [0.0, 0.0, -0.3])
    np.testing.assert_allclose(modulate(np.array([0.0, 0.0, 2.0]), B).v_star, [0.0, 0.0, VM],
                               atol=1e-15)


def test_radial_3d_grid_leaves_directions_above_its_band_free() -> None:
    # rows at -15, 0, 15 deg elevation, edges +-22.5 deg; every return at 0.9 m (outside d_sf)
    grid = ScanGrid.from_fov(360.0, 36, rows=3, fov_el_deg=30.0)
    B = build_boundary(Scan(grid, np.full(grid.shape, 0.9)), with_(shape="radial"))
    up = np.array([0.0, 0.0, 0.4])
    np.testing.assert_array_equal(modulate(up, B).v_star, up)
    steep = eta(0.3, math.radians(60.0)) * 0.4  # 60 deg elevation: outside the band
    np.testing.assert_allclose(modulate(steep, B).v_star, steep, atol=1e-15)
    level = eta(0.3, 0.0) * 0.4  # inside: b = 0.5 sqrt(1 - (1.6/1.7)^2) = 0.169 m/s
    np.testing.assert_allclose(modulate(level, B).v_star, eta(0.3, 0.0) * 0.5 * math.sqrt(
        1.0 - (1.6 / 1.7) ** 2), atol=1e-12)


def test_radial_3d_squeeze_approaches_no_return_even_above_its_band() -> None:
    # every return inside d_sf (0.3 m) on rows at -15, 0, 15 deg: straight up approaches the
    # returns of the +15 deg row, so the squeeze rule holds it; nothing is left but hovering
    grid = ScanGrid.from_fov(360.0, 36, rows=3, fov_el_deg=30.0)
    B = build_boundary(Scan(grid, np.full(grid.shape, 0.3)), with_(shape="radial"))
    assert B.squeezed
    for v in (np.array([0.0, 0.0, 0.4]), eta(0.3, math.radians(60.0)) * 0.4,
              eta(0.3, 0.0) * 0.4, np.zeros(3)):
        np.testing.assert_allclose(modulate(v, B).v_star, 0.0, atol=1e-12)


# --- coarse rows: interpolated bearings between returns ------------------------------------


FIVE = ScanGrid.from_fov(270.0, 55)  # 5 deg, beam k at -135 + 5 k degrees
RING72 = ScanGrid.from_fov(360.0, 72)  # 5 deg, beam k at -180 + 5 k degrees


def wall_ranges(grid: ScanGrid, dist: float, normal_deg: float) -> np.ndarray:
    """Ranges of an infinite straight wall at ``dist`` whose normal points at ``normal_deg``."""
    c = np.cos(grid.azimuth_rad - math.radians(normal_deg))
    return np.where(c > 1e-12, dist / np.where(c > 1e-12, c, 1.0), np.inf)[None, :]


def measured_rows(B: Boundary) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    keep = ~B.assumed
    return B.normals[keep], B.lambda_m[keep], B.bounds_mps[keep]


@pytest.mark.parametrize("grid", [LIDAR, RING, CAMERA, ScanGrid.from_fov(270.0, 271)],
                         ids=["quarter-degree", "ring", "camera", "one-degree"])
def test_fine_scans_get_no_interpolated_rows(grid: ScanGrid) -> None:
    # 1 degree or finer: one row per finite beam, as before (and no work at build time)
    r = wall_ranges(grid, 1.5, 20.0)
    B = build_boundary(Scan(grid, r), P)
    assert int((~B.assumed).sum()) == int(np.isfinite(r).sum())


def test_flat_wall_at_five_degrees_is_densified_exactly() -> None:
    r = wall_ranges(FIVE, 1.3, 37.0)
    B = build_boundary(Scan(FIVE, r), P)
    normals, lam, bounds = measured_rows(B)
    finite = np.isfinite(r[0])
    pairs = int((finite[1:] & finite[:-1]).sum())
    assert lam.size == finite.sum() + 4 * pairs  # 4 bearings, 1 deg apart, in every gap
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-12)
    az = np.degrees(np.arctan2(normals[:, 1], normals[:, 0]))
    np.testing.assert_allclose(az, np.round(az), atol=1e-9)  # on whole degrees
    # every row on the wall: the range along its bearing is dist / cos(bearing - normal)
    np.testing.assert_allclose(lam, 1.3 / np.cos(np.radians(az - 37.0)), rtol=1e-12)
    np.testing.assert_allclose(bounds, signed_bound(lam, P), rtol=0, atol=0)
    assert not B.yielded.any()
    # the beams' own rows are all still there, unchanged: the admissible set only shrinks
    beams = FIVE.bearings()[0][finite]
    for e, b in zip(beams, signed_bound(r[0][finite], P), strict=True):
        assert np.any((np.abs(normals - e).max(axis=1) < 1e-15) & (bounds == b))


def test_tilted_plane_in_a_3d_grid_is_densified_exactly() -> None:
    # rows at -15, 0, 15 deg elevation; the bearings inserted between two beams of a row lie
    # on the great circle through them, so every interpolated return is on the plane n.p = d
    grid = ScanGrid.from_fov(360.0, 72, rows=3, fov_el_deg=30.0)
    n = np.array([1.0, 0.3, 0.4]) / math.hypot(1.0, 0.3, 0.4)
    c = grid.bearings() @ n
    r = np.where(c > 1e-9, 2.0 / np.where(c > 1e-9, c, 1.0), np.inf)
    B = build_boundary(Scan(grid, r), P)
    normals, lam, _ = measured_rows(B)
    assert lam.size > 4 * np.isfinite(r).sum()
    np.testing.assert_allclose(lam * (normals @ n), 2.0, rtol=1e-12)


def test_interpolation_is_on_sensor_ranges_then_vehicle_radius() -> None:
    params = with_(vehicle_radius=0.3)
    r = wall_ranges(RING72, 2.0, 0.0)
    normals, lam, _ = measured_rows(build_boundary(Scan(RING72, r), params))
    az = np.arctan2(normals[:, 1], normals[:, 0])
    np.testing.assert_allclose(lam, 2.0 / np.cos(az) - 0.3, rtol=1e-12)


def test_point_obstacle_between_free_beams_gets_no_extra_rows() -> None:
    for grid in (FIVE, RING72):
        r = free_scan(grid)
        r[0, 20] = 1.2
        B = build_boundary(Scan(grid, r), P)
        np.testing.assert_array_equal(measured_rows(B)[1], [1.2])


@pytest.mark.parametrize(
    "gap",
    [math.inf, math.nan, -math.inf, 0.0, -1.0, 0.05],  # 0.05: below range_min
    ids=["free", "unknown", "minus-inf", "zero", "negative", "below-range-min"],
)
def test_no_row_is_interpolated_next_to_a_beam_without_a_usable_return(gap: float) -> None:
    # beams 20..24 (-35 .. -15 deg) of a 5 deg scan see a wall; beam 22 (-25 deg) has no
    # usable return: the gaps -30..-25 and -25..-20 get no interpolated rows, -35..-30 and
    # -20..-15 get 4 each. A 5 deg dropout is not narrower than unknown_fill_deg: it is not
    # filled (and becomes an assumed sector); a contact is a row of its own
    r = free_scan(FIVE)
    r[0, 20:25] = 1.5
    r[0, 22] = gap
    B = build_boundary(Scan(FIVE, r, range_min_m=0.1 if gap == 0.05 else 0.0), P)
    normals, _, _ = measured_rows(B)
    az = np.degrees(np.arctan2(normals[:, 1], normals[:, 0]))
    contact = gap in (0.0, -math.inf)
    assert az.size == 4 + (1 if contact else 0) + 8
    assert not np.any((az > -30.0 + 1e-9) & (az < -20.0 - 1e-9) & (np.round(az) != -25.0))
    assert np.sum((az > -35.0 + 1e-9) & (az < -30.0 - 1e-9)) == 4
    assert np.sum((az > -20.0 + 1e-9) & (az < -15.0 - 1e-9)) == 4


def test_no_row_spans_the_blind_arc_but_the_seam_of_a_circle_is_a_gap_like_any() -> None:
    # a ring of returns at 2 m: a 270 deg scan gets none behind it (|az| > 135 deg), a full
    # circle gets its 4 bearings between 175 and -180 deg like every other gap
    for grid, gaps in ((FIVE, 54), (RING72, 72)):
        B = build_boundary(Scan(grid, np.full(grid.shape, 2.0)), P)
        normals, lam, _ = measured_rows(B)
        assert lam.size == grid.shape[1] + 4 * gaps
        az = np.degrees(np.arctan2(normals[:, 1], normals[:, 0]))
        # the ring: 17 beams beyond +-135 deg and the 4 bearings of the 18 gaps between them
        assert np.sum(np.abs(az) > 135.0 + 1e-9) == (0 if grid is FIVE else 17 + 4 * 18)


def test_interpolated_rows_are_measured_and_never_yield() -> None:
    # a wall inside d_sf ahead (retreat) and the blind sector behind: the interpolated rows
    # are measured rows, only the assumption behind yields
    r = wall_ranges(FIVE, 0.5, 0.0)
    B = build_boundary(Scan(FIVE, r), P)
    assert int((~B.assumed).sum()) > int(np.isfinite(r).sum())
    assert not np.any(B.yielded & ~B.assumed)
    assert B.yielded[B.assumed].all()


@pytest.mark.parametrize("scene", ["ring", "scattered"])
def test_interpolated_rows_yield_to_the_beams_own(scene: str) -> None:
    # every return at or beyond d_sf (b >= 0: the beams alone admit v = 0), but the chords
    # between adjacent returns at d_sf dip inside it, so that all rows together admit nothing:
    # the interpolated rows give way, no beam's bound is traded for theirs (the least-violation
    # fallback over all rows approached a return at d_sf at 0.023 m/s in the scattered scene)
    r = np.full(RING72.shape, np.inf)
    if scene == "ring":
        r[:] = D_SF
        v_ref = v_at(30.0, 0.3, 0.1)
    else:
        beams = [4, 6, 10, 11, 12, 13, 15, 16, 18, 21, 22, 23, 28, 31, 35, 38, 43, 44, 45, 46,
                 48, 51, 53, 54, 55, 56, 58, 62, 63, 69]
        r[0, beams] = [0.8, 0.85, 0.8, 0.8, 0.8, 0.8, 0.85, 1.0, 2.0, 2.0, 1.0, 1.0, 2.0, 0.81,
                       2.0, 0.81, 0.8, 2.0, 2.0, 1.0, 0.85, 0.8, 0.8, 0.8, 2.0, 0.8, 0.8, 0.8,
                       0.8, 0.8]
        v_ref = np.array([-0.23918121, -0.00488069, 0.0])
    B = build_boundary(Scan(RING72, r), P)
    finite = np.isfinite(r[0])
    interpolated = ~B.assumed
    interpolated[: int(finite.sum())] = False
    assert np.any(B.yielded & interpolated)
    assert not np.any(B.yielded & ~B.assumed & ~interpolated)  # the beams' rows never
    m = modulate(v_ref, B)
    assert m.status == "yielded"
    eta_i, b_i = RING72.bearings()[0][finite], signed_bound(r[0][finite], P)
    assert np.all(eta_i @ m.v_star <= b_i + 1e-12)
    if scene == "ring":
        np.testing.assert_allclose(m.v_star, [0.0, 0.0, 0.1], atol=1e-12)


def test_concave_and_convex_surfaces_between_two_beams() -> None:
    # inside a round room of radius 2 (concave as seen from the vehicle) the chord is nearer
    # than the wall: the interpolated rows are more conservative than the truth
    _, lam, _ = measured_rows(build_boundary(Scan(RING72, np.full(RING72.shape, 2.0)), P))
    assert lam.max() <= 2.0 and lam.min() >= 2.0 * math.cos(math.radians(2.5)) - 1e-12
    # a pillar of radius 0.5 at 2 m (convex): the interpolated returns lie on the chords, at
    # most a sagitta c^2 / (8 R) behind the surface (< 7.6 mm here)
    centre, radius = np.array([2.0, 0.0]), 0.5
    u = RING72.bearings()[0][:, :2]
    along = u @ centre
    disc = along**2 - (centre @ centre - radius**2)
    r = np.where((disc >= 0.0) & (along > 0.0), along - np.sqrt(np.maximum(disc, 0.0)), np.inf)
    normals, lam, _ = measured_rows(build_boundary(Scan(RING72, r[None, :]), P))
    points = lam[:, None] * normals[:, :2]
    depth = radius - np.linalg.norm(points - centre, axis=1)  # > 0: inside the pillar
    hits = np.flatnonzero(np.isfinite(r))
    chord = np.linalg.norm(np.diff(r[hits][:, None] * u[hits], axis=0), axis=1).max()
    assert lam.size > hits.size
    assert depth.max() <= chord**2 / (8.0 * radius) + 1e-12
    assert depth.max() < 7.6e-3


# --- the boundary's bookkeeping -------------------------------------------------------------


def test_nearest_return_and_beta() -> None:
    r = free_scan(RING)
    r[0, ring_beam(30)] = 2.0
    r[0, ring_beam(-60)] = 1.0
    B = build_boundary(Scan(RING, r), P)
    assert B.nearest_lambda_m == 1.0
    np.testing.assert_allclose(B.nearest_bearing, eta(math.radians(-60.0), 0.0), atol=1e-12)
    # b(1.0) = 0.5 sqrt(1 - (1.6/1.8)^2) = 0.5 sqrt(17)/9 = 0.22906
    assert B.nearest_bound_mps == pytest.approx(0.5 * math.sqrt(17.0) / 9.0, abs=1e-12)
    np.testing.assert_allclose(B.beta_m(0.08), 0.08 * B.bounds_mps)


def test_free_and_collapsed_boundaries() -> None:
    free = Boundary.free(P)
    assert free.normals.shape == (0, 3)
    assert free.radius_mps == VM
    assert free.nearest_bound_mps == VM
    collapsed = Boundary.collapsed(P)
    assert collapsed.radius_mps == 0.0
