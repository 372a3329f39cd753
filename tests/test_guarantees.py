"""The guarantees of SPEC §2 as properties: robustness to any input, the speed limit, v* = v_ref
away from obstacles, resolution invariance, and, in closed loop with perfect tracking
(sim_device.closed_loop), the static clearance of Lemma 1 and the moving-obstacle clearance and
equilibrium of Lemma 2."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ebsm.boundary import build_boundary
from ebsm.energy import signed_bound
from ebsm.geometry import ScanGrid, eta
from ebsm.modulation import modulate
from ebsm.params import EbsmParams
from ebsm.projection import project_halfspace
from ebsm.scan import Scan
from sim_device.closed_loop import Scenario, run
from sim_device.params import ScannerParams, VehicleParams
from sim_device.world import Box, Point, Segment, Sphere, World

P = EbsmParams()  # v_max 0.5 m/s, d_sf 0.8 m
VM, D_SF = P.v_max, P.d_sf
STATUSES = {"free", "projected", "yielded", "infeasible", "discharge", "invalid_input"}

GRIDS = [
    ScanGrid.from_fov(360.0, 1),
    ScanGrid.from_fov(270.0, 1),
    ScanGrid.from_fov(360.0, 36),
    ScanGrid.from_fov(270.0, 55),
    ScanGrid.from_fov(90.0, 10),
    ScanGrid.from_fov(360.0, 24, rows=5, fov_el_deg=60.0),
    ScanGrid.from_fov(270.0, 30, rows=3, fov_el_deg=30.0),
    ScanGrid.from_fov(120.0, 10, rows=4, fov_el_deg=180.0),
]
SPECIAL = [math.nan, math.inf, -math.inf, -1.0, -1e300, 0.0, 1e-300, 1e300, 0.3, D_SF, 2.0]

range_value = st.one_of(
    st.sampled_from(SPECIAL),
    st.floats(-5.0, 50.0),
    st.floats(allow_nan=True, allow_infinity=True),
)
component = st.one_of(
    st.floats(-2.0, 2.0),
    st.sampled_from([0.0, 1e-12, -1e-12, 1e300, -1e300, math.nan, math.inf, -math.inf]),
)
params_st = st.builds(
    EbsmParams,
    shape=st.sampled_from(["halfspace", "radial"]),
    unknown=st.sampled_from(["sector", "strict", "free"]),
    vehicle_radius=st.sampled_from([0.0, 0.25]),
    max_retreat_speed=st.sampled_from([0.5, 0.2]),
)


@st.composite
def scans(draw: st.DrawFn) -> Scan:
    grid = draw(st.sampled_from(GRIDS))
    n = grid.size
    mode = draw(st.sampled_from(["mixed", "constant", "finite"]))
    if mode == "constant":
        values = [draw(range_value)] * n
    elif mode == "finite":
        values = draw(st.lists(st.one_of(st.floats(0.0, 6.0), st.just(math.inf)),
                               min_size=n, max_size=n))
    else:
        values = draw(st.lists(range_value, min_size=n, max_size=n))
    range_min = draw(st.sampled_from([0.0, 0.1]))
    return Scan(grid, np.array(values, dtype=float).reshape(grid.shape), range_min)


# --- any input --------------------------------------------------------------------------------


@settings(max_examples=300)
@given(scan=scans(), params=params_st,
       v_ref=st.lists(component, min_size=2, max_size=3))
@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_no_nan_no_exception_on_any_input(scan: Scan, params: EbsmParams, v_ref: list) -> None:
    B = build_boundary(scan, params)
    assert np.all(np.isfinite(B.bounds_mps))
    assert np.all(np.isfinite(B.normals))
    assert B.rejected >= 0
    m = modulate(np.array(v_ref), B)
    assert m.v_star.shape == (len(v_ref),)
    assert np.all(np.isfinite(m.v_star))
    assert float(np.linalg.norm(m.v_star)) <= params.v_max * (1.0 + 1e-9)
    assert m.status in STATUSES
    assert math.isfinite(m.e_p)
    assert math.isfinite(m.e_k_hat)
    assert not math.isnan(m.e_d)
    if not np.all(np.isfinite(v_ref)):
        assert m.status == "invalid_input"


UNIFORM_SCANS = {
    "all-nan": math.nan,
    "all-minus-inf": -math.inf,
    "all-plus-inf": math.inf,
    "all-negative": -2.0,
    "all-huge": 1e300,
    "all-zero": 0.0,
    "all-inside": 0.5,
}
COMMANDS = [(0.0, 0.0, 0.0), (0.3, -0.2, 0.1), (-1.0, 0.0, 0.0), (0.0, 0.0, 5.0), (1e300, 0.0),
            (math.nan, 0.0, 0.0), (0.2, 0.2)]


@pytest.mark.parametrize("value", list(UNIFORM_SCANS.values()), ids=list(UNIFORM_SCANS))
@pytest.mark.parametrize("grid", GRIDS, ids=[f"{g.shape[0]}x{g.shape[1]}-{i}"
                                              for i, g in enumerate(GRIDS)])
@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_degenerate_scans_every_shape_and_policy(grid: ScanGrid, value: float) -> None:
    scan = Scan(grid, np.full(grid.shape, value))
    for shape in ("halfspace", "radial"):
        for unknown in ("sector", "strict", "free"):
            params = dataclasses.replace(P, shape=shape, unknown=unknown)
            B = build_boundary(scan, params)
            assert B.rejected == (grid.size if value == -2.0 else 0)
            for v_ref in COMMANDS:
                m = modulate(np.array(v_ref), B)
                assert np.all(np.isfinite(m.v_star))
                assert float(np.linalg.norm(m.v_star)) <= VM * (1.0 + 1e-9)
                assert m.status in STATUSES


# --- speed limit and v* = v_ref ---------------------------------------------------------------


RING72 = ScanGrid.from_fov(360.0, 72)  # bin k spans -180 + 5 k +- 2.5 deg


def chord_rows(grid: ScanGrid, lam: np.ndarray, sub_deg: float = 1.0) -> tuple[np.ndarray,
                                                                           np.ndarray]:
    """Bearings and bounds of the interpolated rows of a planar full ring, worked out from the
    geometry: between two adjacent beams with finite positive ranges, evenly spaced bearings
    at most ``sub_deg`` apart, each with the range at which its ray meets the straight segment
    joining the two returns (``rho u = p1 + t (p2 - p1)``, solved with 2-D cross products)."""
    az, n = grid.azimuth_rad, grid.azimuth_rad.size
    step = 2.0 * math.pi / n
    inserts = math.ceil(math.degrees(step) / sub_deg - 1e-9) - 1
    ok = (lam > 0.0) & np.isfinite(lam)
    bearings, rho = [], []
    for k in np.flatnonzero(ok & np.roll(ok, -1)):
        p1 = lam[k] * np.array([math.cos(az[k]), math.sin(az[k])])
        k2 = (k + 1) % n
        p2 = lam[k2] * np.array([math.cos(az[k2]), math.sin(az[k2])])
        d = p2 - p1
        for j in range(1, inserts + 1):
            a = az[k] + j * step / (inserts + 1)
            u = np.array([math.cos(a), math.sin(a)])
            rho.append((p1[0] * d[1] - p1[1] * d[0]) / (u[0] * d[1] - u[1] * d[0]))
            bearings.append([u[0], u[1], 0.0])
    return np.array(bearings).reshape(-1, 3), signed_bound(np.array(rho), P)


@given(
    ranges=st.lists(st.one_of(st.floats(0.0, 8.0), st.just(math.inf)), min_size=72,
                    max_size=72),
    shape=st.sampled_from(["halfspace", "radial"]),
    az=st.floats(-180.0, 180.0),
    speed=st.one_of(st.floats(0.0, 0.3), st.floats(0.0, 3.0)),
    vz=st.floats(-0.4, 0.4),
)
def test_speed_limit_and_identity_when_nothing_is_active(
    ranges: list, shape: str, az: float, speed: float, vz: float
) -> None:
    lam = np.array([ranges])
    B = build_boundary(Scan(RING72, lam), dataclasses.replace(P, shape=shape))
    a = math.radians(az)
    v_ref = np.array([speed * math.cos(a), speed * math.sin(a), vz])
    v = modulate(v_ref, B).v_star
    assert float(np.linalg.norm(v)) <= VM * (1.0 + 1e-9)
    # the constraints worked out independently from the scan: bearings and Eq. 2-5 bounds
    b_i = signed_bound(lam[0], P)
    within = float(v_ref @ v_ref) <= VM * VM
    if shape == "halfspace":
        # the 5 deg ring is densified: the rows between two returns count as well
        eta_c, b_c = chord_rows(RING72, lam[0])
        inactive = (within and bool(np.all(RING72.bearings()[0] @ v_ref < b_i - 1e-12))
                    and bool(np.all(eta_c @ v_ref < b_c - 1e-12)))
    else:
        k = math.floor((az + 180.0 + 2.5) / 5.0) % 72
        horizontal = math.hypot(v_ref[0], v_ref[1])
        # a (near) zero command inside d_sf discharges along the nearest return: active
        discharging = horizontal <= 1e-9 and bool(np.any(b_i < 0.0))
        inactive = within and horizontal < b_i[k] - 1e-12 and not discharging
    if inactive:
        np.testing.assert_array_equal(v, v_ref)


# --- resolution invariance ---------------------------------------------------------------------


RESOLUTIONS = {step: ScanGrid.from_fov(270.0, round(270.0 / step) + 1) for step in (0.25, 1, 5)}


def wall_set_point(step: float, dist: float, normal_deg: float, v_ref: np.ndarray) -> np.ndarray:
    """Halfspace set point for an infinite straight wall at ``dist`` whose normal points at
    ``normal_deg``, seen by a 270 deg scanner with beams ``step`` degrees apart."""
    grid = RESOLUTIONS[step]
    c = np.cos(grid.azimuth_rad - math.radians(normal_deg))
    ranges = np.where(c > 1e-12, dist / np.where(c > 1e-12, c, 1.0), np.inf)[None, :]
    return modulate(v_ref, build_boundary(Scan(grid, ranges), P)).v_star


walls = dict(
    dist=st.floats(1.0, 4.0),
    normal_deg=st.floats(-135.0, 135.0),
    az=st.floats(-180.0, 180.0),
    speed=st.floats(0.0, 1.5 * VM),
)


@given(**walls)
def test_resolution_invariance_quarter_and_one_degree(dist: float, normal_deg: float, az: float,
                                                      speed: float) -> None:
    v_ref = speed * eta(math.radians(az), 0.0)
    fine = wall_set_point(0.25, dist, normal_deg, v_ref)
    assert np.linalg.norm(wall_set_point(1, dist, normal_deg, v_ref) - fine) <= 0.01 * VM


def test_resolution_invariance_five_degrees() -> None:
    # a seeded sample of the same walls and commands as above (plain numpy, so that the check
    # is deterministic and leaves no hypothesis example behind); the 5 deg rows are densified
    # with interpolated bearings (ebsm.boundary._densify_layout), without them this was ~2 %
    rng = np.random.default_rng(2024)
    worst = 0.0
    for _ in range(300):
        dist, normal_deg = rng.uniform(1.0, 4.0), rng.uniform(-135.0, 135.0)
        v_ref = rng.uniform(0.0, 1.5 * VM) * eta(math.radians(rng.uniform(-180, 180)), 0.0)
        fine = wall_set_point(0.25, dist, normal_deg, v_ref)
        worst = max(worst, float(np.linalg.norm(wall_set_point(5, dist, normal_deg, v_ref)
                                                - fine)))
    assert worst <= 0.01 * VM


def test_resolution_invariance_five_degrees_worst_case() -> None:
    v_ref = 0.75 * eta(math.radians(50.0), 0.0)
    fine = wall_set_point(0.25, 1.0, 72.5, v_ref)
    np.testing.assert_allclose(fine, [0.22146, 0.14922, 0.0], atol=1e-5)
    assert np.linalg.norm(wall_set_point(5, 1.0, 72.5, v_ref) - fine) <= 0.01 * VM


def test_identity_sees_the_interpolated_rows() -> None:
    # two returns 5 deg apart at 1 m (b(1.0) = 0.22906): a command of 0.2292 m/s between them
    # keeps below both beams' bounds (0.2292 cos 2.5 deg = 0.22898) but not below the row of
    # the wall between them at 2 deg (rho = cos 2.5 / cos 0.5 = 0.99909 m, b = 0.22862 <
    # 0.2292 cos 0.5 deg = 0.22919): it is projected, not passed through
    lam = np.full(72, np.inf)
    lam[[36, 37]] = 1.0  # 0 and 5 deg
    B = build_boundary(Scan(RING72, lam[None, :]), P)
    v_ref = 0.2292 * eta(math.radians(2.5), 0.0)
    assert np.all(RING72.bearings()[0, [36, 37]] @ v_ref < signed_bound(np.array(1.0), P))
    eta_c, b_c = chord_rows(RING72, lam)
    assert eta_c.shape[0] == 4 and np.any(eta_c @ v_ref > b_c)
    m = modulate(v_ref, B)
    assert m.status == "projected"
    assert np.all(eta_c @ m.v_star <= b_c + 1e-12)


def doorway_ranges(grid: ScanGrid, x: float, back_x: float | None = None) -> np.ndarray:
    """Ranges seen from (x, 0) of a wall at x = 2 m with a 2.4 m doorway (|y| < 1.2 m), wider
    than 2 d_sf, and optionally a back wall at ``back_x`` seen through it (else free)."""
    c = np.cos(grid.azimuth_rad)
    cs = np.where(c > 1e-12, c, 1.0)
    t = np.where(c > 1e-12, (2.0 - x) / cs, np.inf)
    through = np.abs(t * np.sin(grid.azimuth_rad)) < 1.2
    far = np.where(c > 1e-12, (back_x - x) / cs, np.inf) if back_x else np.inf
    return np.where(through, far, t)[None, :]


@pytest.mark.parametrize("back_x", [None, 8.0], ids=["free-beyond", "back-wall"])
@pytest.mark.parametrize("x", [0.0, 0.5, 1.0, 1.5])
def test_doorway_at_five_degrees_is_not_bridged(x: float, back_x: float | None) -> None:
    # 5 deg beams, several of which see through the doorway: no interpolated row spans it, so
    # the set point toward any point of the doorway is the projection onto the beams' own
    # rows (worked out here from the scan alone), straight through it v_ref itself when
    # nothing is behind it
    grid = RESOLUTIONS[5]
    r = doorway_ranges(grid, x, back_x)
    B = build_boundary(Scan(grid, r), P)
    half_deg = math.degrees(math.atan2(1.2, 2.0 - x))
    through = np.abs(np.degrees(grid.azimuth_rad)) < half_deg
    assert through.sum() >= 3  # a gap wider than a beam spacing
    row_deg = np.abs(np.degrees(np.arctan2(B.normals[:, 1], B.normals[:, 0])))
    if back_x is None:
        assert not np.any(row_deg < half_deg - 1e-9)
    else:
        # between the outermost beams that see through it only the back wall's rows; the
        # chords from the back wall to the wall lie beyond them, up to the first wall beam
        between = row_deg <= np.degrees(np.abs(grid.azimuth_rad[through])).max() + 1e-9
        assert np.all(B.lambda_m[between] >= back_x - x - 1e-9)
    finite = np.isfinite(r[0])
    A = np.vstack([grid.bearings()[0][finite], [[-1.0, 0.0, 0.0]]])  # + the blind sector
    b = np.append(signed_bound(r[0][finite], P), 0.0)
    soft = np.arange(b.size) == b.size - 1
    for y in (-1.0, -0.5, 0.0, 0.6, 1.1):
        u = np.array([2.0 - x, y, 0.0]) / math.hypot(2.0 - x, y)
        got = modulate(VM * u, B).v_star
        beams_only = project_halfspace(VM * u, A, b, VM, soft).point
        np.testing.assert_allclose(got, beams_only, atol=1e-12)
        if back_x is None and y == 0.0:
            np.testing.assert_array_equal(got, VM * u)


@pytest.mark.parametrize("back_x", [None, 6.0], ids=["free-beyond", "back-wall"])
def test_doorway_at_five_degrees_lets_the_vehicle_through(back_x: float | None) -> None:
    # closed loop, a 270 deg scanner with 5 deg beams, v_max straight at the doorway for 12 s:
    # it flies through (the jambs pass 1.2 m > d_sf to either side) and, with a back wall,
    # slows down in front of it
    walls = [Segment((2.0, 1.2), (2.0, 20.0)), Segment((2.0, -1.2), (2.0, -20.0))]
    if back_x is not None:
        walls.append(Segment((back_x, -20.0), (back_x, 20.0)))
    scanner = ScannerParams(fov_deg=270.0, beams=55, rate_hz=0.0)
    result = run(scenario(World(tuple(walls), dims=2), ((0.0, VM, 0.0),), duration=12.0,
                          scanner=scanner))
    summary = result.summary
    assert summary["min_distance"] >= D_SF - VM * DT
    if back_x is None:
        assert summary["final_position"][0] > 5.5
        assert float(result.trace[:, 10].min()) > 0.95 * VM  # v*_x: never more than 5 % off
    else:
        assert 4.5 < summary["final_position"][0] <= back_x - D_SF + VM * DT


@pytest.mark.parametrize(("dist", "normal_deg"), [(1.0, 0.0), (2.0, 30.0), (3.5, -100.0)])
def test_resolution_invariance_head_on(dist: float, normal_deg: float) -> None:
    # straight at the wall, beams on its normal at every resolution: the same b(dist)
    v_ref = VM * eta(math.radians(normal_deg), 0.0)
    for step in (0.25, 1, 5):
        got = wall_set_point(step, dist, normal_deg, v_ref)
        assert float(np.linalg.norm(got)) == pytest.approx(float(signed_bound(np.array(dist), P)),
                                                           abs=0.01 * VM)


# --- closed loop: static scenes (Lemma 1) -----------------------------------------------------


DT = 0.01
RING_SCANNER = ScannerParams(fov_deg=360.0, beams=360, rate_hz=0.0)


def scenario(world: World, rows: tuple, *, shape: str = "halfspace", duration: float = 3.0,
             dt: float = DT, scanner: ScannerParams = RING_SCANNER, dims: int = 2) -> Scenario:
    vehicle = VehicleParams(position=[0.0] * dims, velocity=[0.0] * dims)
    return Scenario("test", duration, dt, dims, dataclasses.replace(P, shape=shape), scanner,
                    vehicle, world, rows)


def _far_enough(o) -> bool:
    return World((o,), dims=2).clearance((0.0, 0.0), 0.0) >= D_SF + 0.05


coord = st.floats(-3.0, 3.0)
obstacle = st.one_of(
    st.builds(lambda x, y: Point((x, y)), coord, coord),
    st.builds(lambda x, y, r: Sphere((x, y), r), coord, coord, st.floats(0.1, 0.8)),
    st.builds(
        lambda x, y, a, length: Segment(
            (x - 0.5 * length * math.cos(a), y - 0.5 * length * math.sin(a)),
            (x + 0.5 * length * math.cos(a), y + 0.5 * length * math.sin(a)),
        ),
        coord, coord, st.floats(0.0, math.pi), st.floats(0.3, 5.0),
    ),
    st.builds(lambda x, y, hx, hy: Box((x - hx, y - hy), (x + hx, y + hy)), coord, coord,
              st.floats(0.05, 1.0), st.floats(0.05, 1.0)),
).filter(_far_enough)
command_row = st.tuples(st.floats(-math.pi, math.pi), st.floats(0.2, 1.0))


@settings(max_examples=20)
@given(obstacles=st.lists(obstacle, min_size=1, max_size=6),
       commands=st.lists(command_row, min_size=3, max_size=3))
def test_static_clearance_lemma1_halfspace(obstacles: list, commands: list) -> None:
    world = World(tuple(obstacles), dims=2)
    # piecewise-constant commands toward random goals, one per second, up to 2 v_max
    rows = tuple((float(k), s * math.cos(a), s * math.sin(a)) for k, (a, s) in
                 enumerate(commands))
    summary = run(scenario(world, rows)).summary
    assert summary["min_distance"] >= D_SF - VM * DT


@pytest.mark.parametrize("shape", ["halfspace", "radial"])
@pytest.mark.parametrize(
    "world",
    [
        World((Segment((2.0, -5.0), (2.0, 5.0)),), dims=2),
        World((Sphere((2.5, 0.0), 0.5),), dims=2),
        World((Box((1.5, -0.5), (3.0, 0.5)),), dims=2),
        World((Point((2.0, 0.0)),), dims=2),
    ],
    ids=["wall", "sphere", "box", "point"],
)
def test_static_clearance_straight_approach(shape: str, world: World) -> None:
    # full command straight at the obstacle for 6 s: it stops at d_sf (radial too)
    result = run(scenario(world, ((0.0, 1.0, 0.0),), shape=shape, duration=6.0))
    assert result.summary["min_distance"] >= D_SF - VM * DT
    assert result.summary["min_distance"] <= D_SF + 0.01  # and it does get there


@pytest.mark.parametrize(
    ("world", "command"),
    [
        (World((Sphere((2.0, 0.3, 0.2), 0.5),), dims=3), (0.6, 0.1, 0.05)),
        (World((Box((1.5, -1.0, -1.0), (2.5, 1.0, 1.0)),), dims=3), (0.5, 0.3, 0.2)),
        (World((Segment((-5.0, 1.2, 0.0), (5.0, 1.2, 0.0)),), dims=3), (0.4, 0.3, 0.1)),
    ],
    ids=["sphere", "box", "wall"],
)
def test_static_clearance_3d_halfspace(world: World, command: tuple) -> None:
    # a 3-D grid of 72 x 9 beams over +-60 deg elevation; oblique commands into each obstacle
    scanner = ScannerParams(fov_deg=360.0, beams=72, rows=9, fov_el_deg=120.0, rate_hz=0.0)
    result = run(scenario(world, ((0.0, *command),), duration=6.0, scanner=scanner, dims=3))
    assert result.summary["min_distance"] >= D_SF - VM * DT


@pytest.mark.parametrize("angle_deg", [30.0, 45.0])
def test_grazing_approach_closed_loop(angle_deg: float) -> None:
    # wall y = 1.2 m, command 0.5 m/s at angle_deg toward it for 10 s
    world = World((Segment((-50.0, 1.2), (50.0, 1.2)),), dims=2)
    a = math.radians(angle_deg)
    rows = ((0.0, VM * math.cos(a), VM * math.sin(a)),)
    half = run(scenario(world, rows, duration=10.0))
    # halfspace: never closer than d_sf (minus one step), and it keeps sliding along the wall
    assert half.summary["min_distance"] >= D_SF - VM * DT
    assert half.trace[-1, 10] > 0.3  # v*_x at the end, m/s
    assert half.summary["final_position"][0] > 3.0
    # radial: stops at d_sf sin(angle) from the wall (SPEC §2)
    radial = run(scenario(world, rows, shape="radial", duration=10.0))
    assert radial.summary["min_distance"] == pytest.approx(D_SF * math.sin(a), abs=0.01)
    assert radial.summary["final_speed"] < 0.01


# --- closed loop: a moving obstacle (Lemma 2) -------------------------------------------------


def lambda_eq(u: float) -> float:
    """The distance at which the retreat speed v_max sqrt(r - 1) equals u:
    r = 1 + u^2/v_max^2 <=> 2 d_sf / (lambda + d_sf) = sqrt(1 + u^2/v_max^2)."""
    return 2.0 * D_SF / math.sqrt(1.0 + (u / VM) ** 2) - D_SF


def test_lambda_eq_numbers() -> None:
    # u = v_max: 2 d / sqrt(2) - d = (sqrt(2) - 1) d = 0.33137 m;
    # u = 0.3: 1.6 / sqrt(1 + 0.36) - 0.8 = 1.6 / 1.16619 - 0.8 = 0.57199 m
    assert lambda_eq(VM) == pytest.approx((math.sqrt(2.0) - 1.0) * D_SF, abs=1e-12)
    assert lambda_eq(0.3) == pytest.approx(0.57199, abs=1e-5)
    assert lambda_eq(0.0) == pytest.approx(D_SF)


@settings(max_examples=12)
@given(
    u=st.floats(0.1, VM),
    # beam centres of the 1 deg ring (head-on along a beam) and bearings anywhere between
    bearing_deg=st.one_of(st.integers(-180, 179).map(float), st.floats(-180.0, 180.0)),
    start=st.floats(0.9, 1.5),
    shape=st.sampled_from(["halfspace", "radial"]),
    rate_hz=st.sampled_from([0.0, 20.0]),
)
def test_moving_obstacle_lemma2(u: float, bearing_deg: float, start: float, shape: str,
                                rate_hz: float) -> None:
    a = math.radians(bearing_deg)
    e = (math.cos(a), math.sin(a))
    # a point obstacle at ``start`` on that bearing, flying at the vehicle at u
    world = World((Point((start * e[0], start * e[1]), velocity=(-u * e[0], -u * e[1])),),
                  dims=2)
    period = DT if rate_hz == 0.0 else 1.0 / rate_hz
    scanner = dataclasses.replace(RING_SCANNER, rate_hz=rate_hz)
    # time to close in, then ~4 time constants of the slowest settling (u = v_max: the
    # retreat speed grows by v_max/2 |dr/dlambda| = 0.88 m/s per metre at lambda_eq)
    duration = (start - lambda_eq(u)) / u + 5.0
    result = run(scenario(world, ((0.0, 0.0, 0.0),), shape=shape, duration=duration,
                          scanner=scanner))
    bound = (math.sqrt(2.0) - 1.0) * D_SF - (u + VM) * period
    assert result.summary["min_distance"] >= bound
    if bearing_deg.is_integer():
        # head-on along a beam centre it settles where the retreat matches the approach (off a
        # beam centre the retreat runs along the beam, half a degree off the obstacle's
        # track, so the obstacle slowly drifts past the vehicle instead)
        assert result.trace[-1, 17] == pytest.approx(lambda_eq(u), abs=0.01)


@pytest.mark.parametrize("shape", ["halfspace", "radial"])
def test_moving_obstacle_at_v_max(shape: str) -> None:
    # the worst case u = v_max: clearance (sqrt(2) - 1) d_sf = 0.331 m, minus one scan period
    world = World((Point((1.2, 0.0), velocity=(-VM, 0.0)),), dims=2)
    result = run(scenario(world, ((0.0, 0.0, 0.0),), shape=shape, duration=8.0))
    assert result.summary["min_distance"] >= (math.sqrt(2.0) - 1.0) * D_SF - 2.0 * VM * DT
    assert result.trace[-1, 17] == pytest.approx(lambda_eq(VM), abs=0.005)


# --- regressions ------------------------------------------------------------------------------


def test_3d_scan_of_contacts_does_not_raise() -> None:
    # a 270 deg, 3-row scanner half of whose beams read 0 (contact), the rest free; strict
    grid = ScanGrid.from_fov(270.0, 30, rows=3, fov_el_deg=30.0)
    inf = math.inf
    ranges = np.array([
        [inf, 0, 0, inf, inf, inf, inf, 0, inf, 0, inf, 0, 0, inf, inf, 0, inf, inf, 0, 0, 0, 0,
         0, inf, 0, 0, inf, inf, 0, inf],
        [0, 0, inf, 0, inf, inf, inf, inf, inf, 0, 0, inf, 0, inf, 0, 0, inf, inf, 0, inf, 0, 0,
         0, inf, 0, inf, inf, inf, 0, 0],
        [0, inf, 0, 0, inf, 0, 0, inf, 0, 0, 0, 0, inf, 0, 0, 0, inf, 0, 0, 0, 0, inf, 0, inf,
         inf, inf, 0, 0, inf, inf],
    ], dtype=float)
    B = build_boundary(Scan(grid, ranges), dataclasses.replace(P, unknown="strict"))
    m = modulate(np.array([0.35842469006471817, -1.0114753757753894, 0.34344714112073166]), B)
    assert np.all(np.isfinite(m.v_star))
    assert float(np.linalg.norm(m.v_star)) <= VM * (1.0 + 1e-9)
