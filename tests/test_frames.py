"""Frame conventions at the MAVLink wire (``firmware_iface.frames``) and the range bins of
``OBSTACLE_DISTANCE`` / ``DISTANCE_SENSOR`` (``firmware_iface.mavlink_ranges``), each with known
rotations (SPEC §9 "Frames": "Every conversion has a test with a known rotation").

Ours is REP 103 (body FLU, world ENU, heading counterclockwise from east); MAVLink's is body
FRD, world NED, yaw clockwise from north: ``yaw_ned = pi/2 - psi``. The four headings used
throughout, as (name, ENU heading psi, NED yaw), all in degrees:

    east (0, 90), north (90, 0), west (180, 270), south (270, 180)
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from ebsm.geometry import ScanGrid, eta
from ebsm.scan import Scan, summarize
from firmware_iface import frames as fr
from firmware_iface import mavlink_ranges as mr

TWO_PI = 2.0 * math.pi
RNG_SEED = 20260722

HEADINGS = [("east", 0.0, 90.0), ("north", 90.0, 0.0), ("west", 180.0, 270.0),
            ("south", 270.0, 180.0)]
"""(name, ENU heading psi in degrees, the NED yaw it is in degrees)."""

UNIT_NED = {"north": (1.0, 0.0, 0.0), "east": (0.0, 1.0, 0.0), "south": (-1.0, 0.0, 0.0),
            "west": (0.0, -1.0, 0.0)}
UNIT_ENU = {"east": (1.0, 0.0, 0.0), "north": (0.0, 1.0, 0.0), "west": (-1.0, 0.0, 0.0),
            "south": (0.0, -1.0, 0.0)}
LEFT_OF = {"east": "north", "north": "west", "west": "south", "south": "east"}
"""The compass direction on the vehicle's left when it faces the key."""

BODY_DIRECTIONS = [("ahead", 0.0, 0.0), ("left", 90.0, 270.0), ("behind", 180.0, 180.0),
                   ("right", -90.0, 90.0)]
"""(name, our azimuth in degrees (counterclockwise from forward), MAVLink's clockwise angle
from forward in degrees)."""


def rad(deg: float) -> float:
    return math.radians(deg)


def same_angle(a: float, b: float, tol: float = 1e-9) -> bool:
    """``a`` and ``b`` (radians) are the same direction."""
    return abs(math.remainder(a - b, TWO_PI)) <= tol


def in_range(a: float) -> bool:
    """The documented range of every angle the module returns: [-pi, pi)."""
    return -math.pi <= a < math.pi


def close(v: tuple[float, ...], w: tuple[float, ...], tol: float = 1e-12) -> bool:
    return all(abs(a - b) <= tol for a, b in zip(v, w, strict=True))


def ring_scan(values: dict[float, float], default: float = math.inf, beams: int = 360,
              range_min: float = 0.2, range_max: float = 10.0) -> Scan:
    """A full-circle planar scan of ``beams`` beams (beam k at azimuth -180 + k * 360/beams
    degrees), ``default`` everywhere except at the azimuths (degrees) in ``values``."""
    grid = ScanGrid.from_fov(360.0, beams)
    r = np.full(beams, default)
    for az_deg, value in values.items():
        k = int(np.argmin(np.abs(np.remainder(grid.azimuth_rad - rad(az_deg) + math.pi, TWO_PI)
                                 - math.pi)))
        r[k] = value
    return Scan(grid, r, range_min, range_max)


def beam(scan: Scan, az_deg: float, el_deg: float = 0.0) -> int:
    """The flat index of the beam centred on bearing (``az_deg``, ``el_deg``) (fails when no
    beam is centred there)."""
    idx = int(scan.grid.beam_index(np.array([rad(az_deg)]), np.array([rad(el_deg)]))[0])
    assert idx >= 0, f"no beam holds azimuth {az_deg}"
    centre = scan.grid.bearings().reshape(-1, 3)[idx]
    np.testing.assert_allclose(centre, eta(rad(az_deg), rad(el_deg)), atol=1e-6,
                               err_msg=f"the beam holding {az_deg} deg is not centred on it")
    return idx


def range_at(scan: Scan, az_deg: float, el_deg: float = 0.0) -> float:
    return float(scan.ranges_m.reshape(-1)[beam(scan, az_deg, el_deg)])


def od_scan(distances: list[int], increment_f: float = 5.0, angle_offset: float = 0.0,
            frame: int = mr.MAV_FRAME_BODY_FRD, yaw_ned: float | None = None,
            increment: int = 0, min_cm: int = 20, max_cm: int = 1000) -> tuple[Scan, int]:
    return mr.scan_from_obstacle_distance(distances, increment, increment_f, angle_offset,
                                          min_cm, max_cm, frame, yaw_ned)


# --- vectors -------------------------------------------------------------------------------

def test_flu_frd_flips_y_and_z_and_is_its_own_inverse() -> None:
    assert fr.flu_to_frd((1.0, 2.0, 3.0)) == (1.0, -2.0, -3.0)
    assert fr.flu_to_frd((0.0, 1.0, 0.0)) == (0.0, -1.0, 0.0)  # left is -right
    assert fr.flu_to_frd((0.0, 0.0, 1.0)) == (0.0, 0.0, -1.0)  # up is -down
    assert fr.frd_to_flu(fr.flu_to_frd((0.3, -0.7, 1.1))) == (0.3, -0.7, 1.1)


def test_enu_ned_positions_swap_x_y_and_flip_z() -> None:
    # a point 1 m east, 2 m north, 3 m up is 2 m north, 1 m east, 3 m "down" negative
    assert fr.enu_to_ned((1.0, 2.0, 3.0)) == (2.0, 1.0, -3.0)
    assert fr.ned_to_enu((2.0, 1.0, -3.0)) == (1.0, 2.0, 3.0)
    for name in UNIT_ENU:
        assert fr.enu_to_ned(UNIT_ENU[name]) == UNIT_NED[name]
        assert fr.ned_to_enu(UNIT_NED[name]) == UNIT_ENU[name]
    rng = np.random.default_rng(RNG_SEED)
    for p in rng.uniform(-100.0, 100.0, (50, 3)):
        v = tuple(float(x) for x in p)
        assert fr.ned_to_enu(fr.enu_to_ned(v)) == v
        assert fr.enu_to_ned(fr.ned_to_enu(v)) == v


@pytest.mark.parametrize(("name", "psi_deg", "yaw_deg"), HEADINGS)
def test_ned_yaw_of_each_enu_heading(name: str, psi_deg: float, yaw_deg: float) -> None:
    yaw = fr.ned_yaw(rad(psi_deg))
    assert same_angle(yaw, rad(yaw_deg)), name
    assert in_range(yaw)
    assert same_angle(fr.enu_yaw(rad(yaw_deg)), rad(psi_deg)), name
    assert in_range(fr.enu_yaw(rad(yaw_deg)))
    # the same heading given the other way round the circle
    assert same_angle(fr.ned_yaw(rad(psi_deg - 360.0)), rad(yaw_deg))
    assert same_angle(fr.enu_yaw(rad(yaw_deg - 360.0)), rad(psi_deg))
    # a heading is the direction the body's x axis points: its NED unit vector
    forward_ned = fr.body_flu_to_ned((1.0, 0.0, 0.0), yaw)
    assert close(forward_ned, UNIT_NED[name], 1e-12)
    assert close(fr.body_flu_to_enu((1.0, 0.0, 0.0), rad(psi_deg)), UNIT_ENU[name], 1e-12)


def test_yaw_values_at_the_wrap() -> None:
    assert fr.ned_yaw(rad(-90.0)) == -math.pi  # south: 180 degrees, given as -pi
    assert fr.ned_yaw(rad(270.0)) == -math.pi
    assert same_angle(fr.ned_yaw(0.0), 0.5 * math.pi)
    assert same_angle(fr.enu_yaw(math.pi), -0.5 * math.pi)  # NED 180 is ENU 270 (= -90)
    assert same_angle(fr.enu_yaw(-math.pi), -0.5 * math.pi)


@pytest.mark.parametrize(("name", "psi_deg", "yaw_deg"), HEADINGS)
def test_body_velocity_forward_left_up_in_ned(name: str, psi_deg: float, yaw_deg: float
                                               ) -> None:
    yaw = rad(yaw_deg)
    assert close(fr.body_flu_to_ned((1.0, 0.0, 0.0), yaw), UNIT_NED[name])
    assert close(fr.body_flu_to_ned((0.0, 1.0, 0.0), yaw), UNIT_NED[LEFT_OF[name]])
    assert close(fr.body_flu_to_ned((0.0, 0.0, 1.0), yaw), (0.0, 0.0, -1.0))  # up: -down
    # a mix: 2 forward, 0.5 right, 1 down
    v_ned = fr.body_flu_to_ned((2.0, -0.5, -1.0), yaw)
    want = tuple(2.0 * f - 0.5 * lf for f, lf in zip(UNIT_NED[name], UNIT_NED[LEFT_OF[name]],
                                                       strict=True))
    assert close(v_ned[:2], want[:2]) and v_ned[2] == pytest.approx(1.0)
    # and back
    assert close(fr.ned_to_body_flu(UNIT_NED[name], yaw), (1.0, 0.0, 0.0))
    assert close(fr.ned_to_body_flu(UNIT_NED[LEFT_OF[name]], yaw), (0.0, 1.0, 0.0))
    assert close(fr.ned_to_body_flu((0.0, 0.0, -1.0), yaw), (0.0, 0.0, 1.0))
    # in ENU with the ENU heading
    psi = rad(psi_deg)
    assert close(fr.body_flu_to_enu((1.0, 0.0, 0.0), psi), UNIT_ENU[name])
    assert close(fr.body_flu_to_enu((0.0, 1.0, 0.0), psi), UNIT_ENU[LEFT_OF[name]])
    assert close(fr.body_flu_to_enu((0.0, 0.0, 1.0), psi), (0.0, 0.0, 1.0))


def test_round_trips_both_ways_and_the_two_paths_agree() -> None:
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(200):
        v = tuple(float(x) for x in rng.uniform(-5.0, 5.0, 3))
        yaw = float(rng.uniform(-math.pi, math.pi))
        assert close(fr.ned_to_body_flu(fr.body_flu_to_ned(v, yaw), yaw), v, 1e-12)
        assert close(fr.body_flu_to_ned(fr.ned_to_body_flu(v, yaw), yaw), v, 1e-12)
        # rotations keep lengths
        assert math.hypot(*fr.body_flu_to_ned(v, yaw)) == pytest.approx(math.hypot(*v))
        # body -> ENU -> NED is body -> NED with the heading's NED yaw
        psi = float(rng.uniform(-2.0 * math.pi, 2.0 * math.pi))
        assert close(fr.enu_to_ned(fr.body_flu_to_enu(v, psi)),
                     fr.body_flu_to_ned(v, fr.ned_yaw(psi)), 1e-12)
        assert same_angle(fr.enu_yaw(fr.ned_yaw(psi)), psi)
        assert same_angle(fr.ned_yaw(fr.enu_yaw(yaw)), yaw)
        a = float(rng.uniform(-3.0 * math.pi, 3.0 * math.pi))
        assert same_angle(fr.azimuth_to_clockwise(fr.clockwise_to_azimuth(a)), a)


# --- bearings ------------------------------------------------------------------------------

@pytest.mark.parametrize(("name", "az_deg", "cw_deg"), BODY_DIRECTIONS)
def test_clockwise_angle_from_forward_is_our_azimuth(name: str, az_deg: float, cw_deg: float
                                                     ) -> None:
    az = fr.clockwise_to_azimuth(rad(cw_deg))
    assert same_angle(az, rad(az_deg)), name
    assert in_range(az)
    assert same_angle(fr.azimuth_to_clockwise(rad(az_deg)), rad(cw_deg)), name


@pytest.mark.parametrize(("heading", "psi_deg", "yaw_deg"), HEADINGS)
@pytest.mark.parametrize(("name", "az_deg", "cw_deg"), BODY_DIRECTIONS)
def test_north_aligned_angle_is_our_azimuth_at_each_yaw(
        heading: str, psi_deg: float, yaw_deg: float, name: str, az_deg: float, cw_deg: float
) -> None:
    # an obstacle at clockwise angle cw from forward is at yaw + cw clockwise from north
    from_north = rad(yaw_deg + cw_deg)
    az = fr.north_to_azimuth(from_north, rad(yaw_deg))
    assert same_angle(az, rad(az_deg)), (heading, name)
    assert in_range(az)
    # the same from the compass: facing east, north is on the left
    compass = {"north": 0.0, "east": 90.0, "south": 180.0, "west": 270.0}
    assert same_angle(fr.north_to_azimuth(rad(compass[LEFT_OF[heading]]), rad(yaw_deg)),
                      rad(90.0))
    assert same_angle(fr.north_to_azimuth(rad(compass[heading]), rad(yaw_deg)), 0.0)


def test_wrap_at_plus_minus_180() -> None:
    assert fr.wrap_pi(math.pi) == -math.pi
    assert fr.wrap_pi(-math.pi) == -math.pi
    assert fr.wrap_pi(0.0) == 0.0
    assert same_angle(fr.wrap_pi(rad(181.0)), rad(-179.0)) and fr.wrap_pi(rad(181.0)) < 0
    assert same_angle(fr.wrap_pi(rad(-181.0)), rad(179.0)) and fr.wrap_pi(rad(-181.0)) > 0
    assert same_angle(fr.wrap_pi(rad(179.0)), rad(179.0)) and fr.wrap_pi(rad(179.0)) > 0
    assert same_angle(fr.wrap_pi(3.0 * math.pi), -math.pi)
    assert fr.clockwise_to_azimuth(math.pi) == -math.pi  # behind, either way round
    assert fr.clockwise_to_azimuth(-math.pi) == -math.pi
    assert same_angle(fr.clockwise_to_azimuth(rad(190.0)), rad(170.0))
    assert same_angle(fr.north_to_azimuth(rad(350.0), rad(10.0)), rad(20.0))  # across north
    assert same_angle(fr.north_to_azimuth(rad(10.0), rad(-170.0)), rad(180.0))
    rng = np.random.default_rng(RNG_SEED)
    for a in rng.uniform(-20.0, 20.0, 500):
        w = fr.wrap_pi(float(a))
        assert in_range(w) and same_angle(w, float(a))


def test_wrap_is_in_range_just_below_minus_180() -> None:
    """``wrap_pi`` promises [-pi, pi). An angle a hair below -pi (an obstacle 26 degrees
    east of north seen from yaw -154 degrees: straight behind) must come back as -pi, not pi
    (Python's float ``%`` rounds ``-tiny % 2pi`` up to 2pi)."""
    just_below = math.nextafter(-math.pi, -math.inf)
    assert in_range(fr.wrap_pi(just_below)), fr.wrap_pi(just_below)
    behind = fr.north_to_azimuth(rad(26.0), rad(-154.0))
    assert same_angle(behind, math.pi)
    assert in_range(behind), behind
    assert in_range(fr.clockwise_to_azimuth(math.nextafter(math.pi, math.inf)))


# --- OBSTACLE_DISTANCE: our scan out ---------------------------------------------------------

@pytest.mark.parametrize(("name", "az_deg", "cw_deg"), BODY_DIRECTIONS)
def test_obstacle_ahead_left_behind_right_lands_in_its_body_frd_bin(
        name: str, az_deg: float, cw_deg: float) -> None:
    scan = ring_scan({az_deg: 2.5})
    f = mr.obstacle_distance_fields(scan)
    assert f["frame"] == mr.MAV_FRAME_BODY_FRD == 12
    assert f["increment_f"] == 5.0 and f["increment"] == 5 and f["angle_offset"] == 0.0
    assert (f["min_distance"], f["max_distance"]) == (20, 1000)
    d = f["distances"]
    assert len(d) == 72
    want_bin = {"ahead": 0, "right": 18, "behind": 36, "left": 54}[name]
    assert round(cw_deg / 5.0) % 72 == want_bin
    assert d[want_bin] == 250, name
    assert [j for j, x in enumerate(d) if x != 1001] == [want_bin]  # all else free: max + 1
    # and back to our bearings
    back, zeros = od_scan(d, f["increment_f"], f["angle_offset"], f["frame"],
                          increment=f["increment"], min_cm=f["min_distance"],
                          max_cm=f["max_distance"])
    assert zeros == 0
    assert range_at(back, az_deg) == pytest.approx(2.5)
    assert np.count_nonzero(np.isfinite(back.ranges_m)) == 1
    assert np.all(np.isposinf(back.ranges_m[~np.isfinite(back.ranges_m)]))


def test_obstacle_distance_bins_hold_the_nearest_return_of_their_5_degrees() -> None:
    # a 1-degree scan: bin j (clockwise 5 j from forward) covers azimuths -5 j +- 2.5 deg
    scan = ring_scan({2.0: 4.0, -2.0: 3.0, 3.0: 2.0, 88.0: 1.5, 93.0: 1.2, 180.0: 0.9},
                     beams=360)
    d = mr.obstacle_distance_fields(scan)["distances"]
    assert d[0] == 300  # 2 and -2 deg: the nearer one
    assert d[71] == 200  # 3 deg left: the next bin counterclockwise is clockwise 355
    assert d[54] == 150 and d[53] == 120  # 88 deg left: 272 clockwise; 93: 267
    assert d[36] == 90
    assert sum(1 for x in d if x != 1001) == 5


def test_obstacle_distance_values_unknown_free_and_too_close() -> None:
    scan = ring_scan({0.0: math.nan, 90.0: -math.inf, 180.0: 0.001, -90.0: 0.1, 45.0: 12.0,
                      -45.0: 10.0, 135.0: 0.2, -135.0: 3.456},
                     beams=72, range_min=0.0, range_max=10.0)
    f = mr.obstacle_distance_fields(scan)
    d = f["distances"]
    assert f["min_distance"] == 1  # a 0 range_min: the least that is not "touching"
    assert d[0] == mr.UINT16_MAX  # unknown
    assert d[54] == 0  # -inf: closer than the sensor can measure, the only 0
    assert d[36] == 1  # 1 mm: not 0 (0 is "touching")
    assert d[18] == 10
    assert d[63] == 1001  # 12 m > range_max: free
    assert d[9] == 1000  # exactly range_max: a return
    assert d[45] == 20
    assert d[27] == 346
    assert [j for j, x in enumerate(d) if x == 0] == [54]
    # below range_min is unknown (REP 117 says -inf for "too close")
    d2 = mr.obstacle_distance_fields(ring_scan({0.0: 0.1}, beams=72, range_min=0.2))[
        "distances"]
    assert d2[0] == mr.UINT16_MAX
    # an unbounded scanner: max_distance is the largest that leaves room for max + 1
    f3 = mr.obstacle_distance_fields(ring_scan({0.0: 7.0}, range_max=math.inf))
    assert f3["max_distance"] == 65533 and f3["distances"][1] == 65534
    assert f3["distances"][0] == 700


def test_a_270_degree_scan_leaves_the_back_unknown() -> None:
    grid = ScanGrid.from_fov(270.0, 271)
    scan = Scan(grid, np.full(271, 5.0), 0.1, 20.0)
    d = mr.obstacle_distance_fields(scan)["distances"]
    # clockwise 135..225 (our azimuths beyond +-135) is not seen
    for j in range(72):
        cw = 5 * j
        if 140 <= cw <= 220:
            assert d[j] == mr.UINT16_MAX, j
        elif cw <= 130 or cw >= 230:
            assert d[j] == 500, j


# --- OBSTACLE_DISTANCE: in, to our scan -------------------------------------------------------

def body_bins(values: dict[int, int], free: int = 1001) -> list[int]:
    d = [free] * 72
    for j, v in values.items():
        d[j] = v
    return d


@pytest.mark.parametrize(("heading", "psi_deg", "yaw_deg"), HEADINGS)
@pytest.mark.parametrize(("name", "az_deg", "cw_deg"), BODY_DIRECTIONS)
@pytest.mark.parametrize("frame", [mr.MAV_FRAME_GLOBAL, mr.MAV_FRAME_LOCAL_NED])
def test_north_aligned_bins_at_each_yaw(heading: str, psi_deg: float, yaw_deg: float,
                                        name: str, az_deg: float, cw_deg: float, frame: int
                                        ) -> None:
    # in a north-aligned frame bin j is 5 j clockwise from north
    want_bin = {
        ("north", "ahead"): 0, ("north", "right"): 18, ("north", "behind"): 36,
        ("north", "left"): 54,
        ("east", "ahead"): 18, ("east", "right"): 36, ("east", "behind"): 54,
        ("east", "left"): 0,
        ("south", "ahead"): 36, ("south", "right"): 54, ("south", "behind"): 0,
        ("south", "left"): 18,
        ("west", "ahead"): 54, ("west", "right"): 0, ("west", "behind"): 18,
        ("west", "left"): 36,
    }[(heading, name)]
    assert round((yaw_deg + cw_deg) / 5.0) % 72 == want_bin
    scan, zeros = od_scan(body_bins({want_bin: 333}), frame=frame, yaw_ned=rad(yaw_deg))
    assert zeros == 0
    assert range_at(scan, az_deg) == pytest.approx(3.33)
    assert np.count_nonzero(np.isfinite(scan.ranges_m)) == 1
    # the same yaw given the other way round (ATTITUDE reports -pi..pi)
    scan2, _ = od_scan(body_bins({want_bin: 333}), frame=frame,
                       yaw_ned=fr.wrap_pi(rad(yaw_deg)))
    assert range_at(scan2, az_deg) == pytest.approx(3.33)


@pytest.mark.parametrize(("name", "az_deg", "cw_deg"), BODY_DIRECTIONS)
def test_body_frd_bins_to_our_bearings(name: str, az_deg: float, cw_deg: float) -> None:
    j = round(cw_deg / 5.0) % 72
    scan, _ = od_scan(body_bins({j: 150}))
    assert range_at(scan, az_deg) == pytest.approx(1.5), name
    assert scan.grid.planar and scan.grid.size == 72 and scan.grid.full_circle
    assert (scan.range_min_m, scan.range_max_m) == (0.2, 10.0)


def test_increment_f_wins_over_increment_and_negative_is_counterclockwise() -> None:
    d = body_bins({18: 200, 9: 300, 40: 400})
    # increment 10 alone: 36 bins of 10 degrees clockwise; bin 9 is at 90 (right), 18 behind;
    # bin 40 is past 360 degrees and not read
    s10, _ = od_scan(d, increment_f=0.0, increment=10)
    assert s10.grid.size == 36
    assert range_at(s10, -90.0) == pytest.approx(3.0)
    assert range_at(s10, 180.0) == pytest.approx(2.0)
    assert np.count_nonzero(np.isfinite(s10.ranges_m)) == 2
    # increment_f 5 wins over increment 10
    s5, _ = od_scan(d, increment_f=5.0, increment=10)
    assert s5.grid.size == 72
    assert range_at(s5, -45.0) == pytest.approx(3.0)
    assert range_at(s5, -90.0) == pytest.approx(2.0)
    assert range_at(s5, -200.0) == pytest.approx(4.0)  # clockwise 200
    # negative increment_f: bin j at 5 j counterclockwise, so bin 18 is on the left
    sneg, _ = od_scan(d, increment_f=-5.0, increment=10)
    assert range_at(sneg, 90.0) == pytest.approx(2.0)
    assert range_at(sneg, 45.0) == pytest.approx(3.0)
    assert range_at(sneg, 200.0) == pytest.approx(4.0)


def test_angle_offset_and_partial_sectors() -> None:
    # a forward sensor: 19 bins of 5 degrees from 45 left (offset -45) to 45 right
    d = body_bins({0: 100, 9: 200, 18: 300}, free=1001)
    scan, _ = od_scan(d[:19] + [mr.UINT16_MAX] * 53, increment_f=5.0, angle_offset=-45.0)
    assert range_at(scan, 45.0) == pytest.approx(1.0)  # bin 0: 45 deg left
    assert range_at(scan, 0.0) == pytest.approx(2.0)
    assert range_at(scan, -45.0) == pytest.approx(3.0)
    # 1-degree bins: 72 degrees of view, from 36 left
    scan1, _ = od_scan(body_bins({0: 100, 36: 200, 71: 300}), increment_f=1.0,
                       angle_offset=-36.0)
    assert scan1.grid.size == 72 and not scan1.grid.full_circle
    assert range_at(scan1, 36.0) == pytest.approx(1.0)
    assert range_at(scan1, 0.0) == pytest.approx(2.0)
    assert range_at(scan1, -35.0) == pytest.approx(3.0)
    # behind is outside the view
    assert int(scan1.grid.beam_index(np.array([math.pi]), np.array([0.0]))[0]) == -1


@pytest.mark.parametrize("increment_f", [5.0, -5.0, 10.0, -10.0, 2.5, 1.0, 7.5])
@pytest.mark.parametrize("angle_offset", [0.0, 2.5, -45.0, 90.0, 177.5, -180.0, 33.3])
def test_every_bin_lands_on_its_bearing(increment_f: float, angle_offset: float) -> None:
    n = min(72, int(360.0 / abs(increment_f) + 0.5))
    d = [100 + j for j in range(72)]
    scan, zeros = od_scan(d, increment_f=increment_f, angle_offset=angle_offset, max_cm=5000)
    assert zeros == 0 and scan.grid.size == n
    assert np.all(np.diff(scan.grid.azimuth_rad) > 0)
    for j in range(n):
        az = -(angle_offset + j * increment_f)
        assert range_at(scan, az) == pytest.approx((100 + j) / 100.0), (j, az)


@pytest.mark.parametrize("increment_f", [5.0, -5.0, 10.0])
@pytest.mark.parametrize("angle_offset", [0.0, 2.5, -45.0, 177.5])
def test_a_whole_turn_grid_keeps_its_azimuths_in_minus_pi_pi(increment_f: float,
                                                              angle_offset: float) -> None:
    """``ScanGrid.azimuth_rad`` is "ascending, within [-pi, pi)"; the module says a whole turn
    starts "at the bin nearest -180 deg"."""
    scan, _ = od_scan([150] * 72, increment_f=increment_f, angle_offset=angle_offset)
    az = scan.grid.azimuth_rad
    assert scan.grid.full_circle
    assert az[0] >= -math.pi and az[-1] < math.pi, (math.degrees(az[0]), math.degrees(az[-1]))


def test_reading_values_in() -> None:
    d = body_bins({0: mr.UINT16_MAX, 1: 1001, 2: 5000, 3: 19, 4: 20, 5: 1000, 6: 0, 7: 1,
                   8: 999})
    scan, zeros = od_scan(d, min_cm=20, max_cm=1000)
    assert zeros == 1
    r = {j: range_at(scan, -5.0 * j) for j in range(9)}
    assert math.isnan(r[0])  # UINT16_MAX: unknown
    assert r[1] == math.inf and r[2] == math.inf  # max + 1 (and anything above max): free
    assert math.isnan(r[3])  # below min_distance: unknown
    assert r[4] == pytest.approx(0.2) and r[5] == pytest.approx(10.0)
    assert math.isnan(r[6])  # 0: counted and unknown
    assert math.isnan(r[7])
    assert r[8] == pytest.approx(9.99)
    assert (scan.range_min_m, scan.range_max_m) == (0.2, 10.0)


@pytest.mark.parametrize(("kwargs", "reason"), [
    ({"increment_f": 0.0, "increment": 0}, "increment invalid"),
    ({"increment_f": math.nan}, "increment invalid"),
    ({"increment_f": math.inf}, "increment invalid"),
    ({"increment_f": 400.0}, "increment invalid"),
    ({"angle_offset": math.nan}, "angle_offset not finite"),
    ({"angle_offset": -math.inf}, "angle_offset not finite"),
    ({"frame": 8}, "frame 8 unsupported"),
    ({"frame": 7}, "frame 7 unsupported"),
    ({"frame": mr.MAV_FRAME_LOCAL_NED}, "north-aligned ranges without the vehicle's attitude"),
    ({"frame": mr.MAV_FRAME_GLOBAL}, "north-aligned ranges without the vehicle's attitude"),
    ({"min_cm": 1000, "max_cm": 1000}, "range limits absurd"),
    ({"min_cm": 20, "max_cm": mr.UINT16_MAX}, "range limits absurd"),
])
def test_unreadable_obstacle_distance_says_why(kwargs: dict, reason: str) -> None:
    with pytest.raises(mr.RangeError, match=reason):
        od_scan([100] * 72, **kwargs)


def test_fields_out_and_back_keep_the_scan() -> None:
    rng = np.random.default_rng(RNG_SEED)
    r = rng.uniform(0.3, 9.5, 72)
    r[rng.choice(72, 8, replace=False)] = np.inf
    r[rng.choice(72, 5, replace=False)] = np.nan
    scan = Scan(mr.RING, r, 0.2, 10.0)
    f = mr.obstacle_distance_fields(scan)
    back, zeros = od_scan(f["distances"], f["increment_f"], f["angle_offset"], f["frame"],
                          increment=f["increment"], min_cm=f["min_distance"],
                          max_cm=f["max_distance"])
    assert zeros == 0
    want = summarize(scan, mr.RING).ranges_m[0]
    for k, az in enumerate(np.degrees(mr.RING.azimuth_rad)):
        got = range_at(back, float(az))
        if np.isnan(want[k]):
            assert math.isnan(got)
        elif np.isinf(want[k]):
            assert got == math.inf
        else:
            assert got == pytest.approx(want[k], abs=0.005)


# --- DISTANCE_SENSOR ---------------------------------------------------------------------------

@pytest.mark.parametrize("orientation", range(8))
def test_distance_sensor_sector_k_is_45_k_clockwise(orientation: int) -> None:
    ring = mr.SectorRing(timeout_s=1.0)
    assert ring.scan(0.0) is None
    assert ring.update(orientation, 150, 10, 1000, 0.0) == 0
    scan = ring.scan(0.0)
    az = -45.0 * orientation  # clockwise 45 k from forward
    assert range_at(scan, az) == pytest.approx(1.5)
    # the reading is the nearest in the whole sector: every bearing within 22.5 degrees has it
    known = np.degrees(scan.grid.azimuth_rad[~np.isnan(scan.ranges_m[0])])
    offsets = (known - az + 180.0) % 360.0 - 180.0
    assert sorted(offsets) == pytest.approx(np.arange(-20.0, 20.1, 5.0))
    assert np.all(scan.ranges_m[~np.isnan(scan.ranges_m)] == 1.5)
    # and our scan back to that sector
    f = mr.distance_sensor_fields(ring_scan({az: 2.0}), orientation)
    assert f["orientation"] == orientation and f["current_distance"] == 200
    assert (f["min_distance"], f["max_distance"]) == (20, 1000)
    other = (orientation + 4) % 8
    assert mr.distance_sensor_fields(ring_scan({az: 2.0}), other)["current_distance"] == 1001


def test_distance_sensor_names_by_orientation() -> None:
    ring = mr.SectorRing(timeout_s=1.0)
    ring.update(0, 100, 10, 1000, 0.0)  # NONE: forward
    ring.update(2, 200, 10, 1000, 0.0)  # YAW_90: right (clockwise)
    ring.update(4, 300, 10, 1000, 0.0)  # YAW_180: behind
    ring.update(6, 400, 10, 1000, 0.0)  # YAW_270: left
    ring.update(mr.SENSOR_PITCH_90, 250, 10, 1000, 0.0)  # up
    ring.update(mr.SENSOR_PITCH_270, 30, 10, 1000, 0.0)  # down
    scan = ring.scan(0.5)
    assert range_at(scan, 0.0) == pytest.approx(1.0)
    assert range_at(scan, -90.0) == pytest.approx(2.0)
    assert range_at(scan, 180.0) == pytest.approx(3.0)
    assert range_at(scan, 90.0) == pytest.approx(4.0)
    assert math.isnan(range_at(scan, 45.0))
    assert range_at(scan, 0.0, 90.0) == pytest.approx(2.5)
    assert range_at(scan, 0.0, -90.0) == pytest.approx(0.3)
    # older than the timeout: unknown again
    later = ring.scan(1.0)
    assert math.isnan(range_at(later, 0.0)) and math.isnan(range_at(later, 0.0, 90.0))


def test_distance_sensor_values_and_rejections() -> None:
    ring = mr.SectorRing(timeout_s=1.0)
    assert ring.update(0, 0, 10, 1000, 0.0) == 1  # a 0 reading: counted, unknown
    ring.update(1, 1001, 10, 1000, 0.0)  # above max: free
    ring.update(2, 5, 10, 1000, 0.0)  # below min: unknown
    ring.update(3, mr.UINT16_MAX, 10, 999, 0.0)
    scan = ring.scan(0.0)
    assert math.isnan(range_at(scan, 0.0))
    assert range_at(scan, -45.0) == math.inf
    assert math.isnan(range_at(scan, -90.0))
    assert math.isnan(range_at(scan, -135.0))
    for bad in (8, 12, 23, 26, 100):
        with pytest.raises(mr.RangeError, match=f"orientation {bad} unsupported"):
            ring.update(bad, 100, 10, 1000, 0.0)
    with pytest.raises(mr.RangeError, match="range limits absurd"):
        ring.update(0, 100, 500, 400, 0.0)
    # distance_sensor_fields: -inf is 0, unknown everywhere is free (max + 1)
    assert mr.distance_sensor_fields(ring_scan({0.0: -math.inf}), 0)["current_distance"] == 0
    assert mr.distance_sensor_fields(ring_scan({}, default=math.nan), 0)[
        "current_distance"] == 1001
