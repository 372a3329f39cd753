"""The autopilot's velocity response (issue 29): the simulated vehicle's dead time is an exact
delay line; the node identifies its lag online within 10 % across a sweep of (tau, dead time);
with ``response_s = "auto"`` a lagging vehicle stops at ``d_sf`` where the guard without it
overshoots; the model is logged when it settles and in the summary; the identification holds
on logs of the real firmware (``tests/data/*_response.csv``, recorded by ``python -m
bench.sitl_response``); ``response_s`` takes ``"auto"`` or seconds and nothing else.

The node is stepped by hand in simulated time (``OnboardNode.step`` with the real control
arbitration, no zenoh): deterministic and fast.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from test_link import setpoint_bytes
from zenoh_util import link

from ebsm.geometry import ScanGrid
from ebsm.params import EbsmParams
from ebsm.scan import Scan, nearer, seen_from, shifted
from firmware_iface import vehicle_messages as vm
from haptic.config import ConfigError, load_all
from onboard.node import OnboardNode
from onboard.params import OnboardParams
from onboard.response import (
    CONFIDENT_FIT_ERROR,
    MARGIN,
    PRIOR,
    AxisModel,
    Drift,
    ResponseEstimator,
    command_integral,
    simulated,
)
from onboard.sim import SimVehicle
from sim_device.closed_loop import Scenario
from sim_device.params import ScannerParams, VehicleParams
from sim_device.vehicle import Vehicle
from sim_device.world import Segment, World

DATA = Path(__file__).resolve().parent / "data"
RATE_HZ = 50.0
DT = 1.0 / RATE_HZ
D_SF = 0.8


class SimClock:
    """The node's clock, advanced by the test."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def scenario(tau_s: float, dead_time_s: float, world: World, v_max: float = 0.5) -> Scenario:
    return Scenario(
        name="lagging vehicle", duration_s=60.0, dt_s=0.002, dims=2,
        ebsm=EbsmParams(v_max=v_max, d_sf=D_SF),
        scanner=ScannerParams(fov_deg=360.0, beams=360, rate_hz=25.0),
        vehicle=VehicleParams(position=[0.0, 0.0], velocity=[0.0, 0.0], yaw_deg=0.0,
                              tracking="first_order", tau=tau_s, dead_time=dead_time_s),
        world=world, v_ref_rows=(),
    )


class Flown:
    """A node flying the simulated vehicle of a scenario, stepped in simulated time, its
    set points given through the real control arbitration."""

    def __init__(self, sc: Scenario, response_s: float | str = "auto") -> None:
        self.clock = SimClock()
        self.vehicle = SimVehicle(sc, 250.0)
        onboard = OnboardParams(rate_hz=RATE_HZ, response_s=response_s)
        self.node = OnboardNode(link(), sc.ebsm, onboard, self.vehicle, self.vehicle,
                                catch_up=True, clock=self.clock)
        grant = self.node.control.answer(json.dumps({"master_id": 5}).encode())
        assert grant["granted"]
        self.grant, self.key = grant["grant"], bytes.fromhex(grant["key"])
        self.seq = 0

    def fly(self, seconds: float, command: Callable[[float], np.ndarray]) -> None:
        """``seconds`` of guard steps, the pilot asking ``command(t)`` (body m/s)."""
        for _ in range(round(seconds * RATE_HZ)):
            v = tuple(float(x) for x in command(self.clock.t))
            self.node.control.on_setpoint(setpoint_bytes(5, v, self.seq, grant=self.grant,
                                                         key=self.key), self.clock.t)
            self.seq += 1
            self.node.step(self.clock.t, DT)
            self.clock.t += DT


def excitation(t_s: float) -> np.ndarray:
    """Seeded steps every 1.5 s on x, and on y every other one (m/s)."""
    k = int(t_s / 1.5)
    r = np.random.default_rng(k)
    return np.array([r.uniform(-0.5, 0.5), r.uniform(-0.3, 0.3) if k % 2 else 0.0, 0.0])


# --- the simulated vehicle's lag -----------------------------------------------------------


def test_the_vehicles_dead_time_is_an_exact_delay_line() -> None:
    """A step given at 0.1 s acts from 0.1 + L exactly, whatever the step length: perfect
    tracking moves by the delayed command's integral, first order by the exact response."""
    for dt in (0.02, 0.013, 0.004):
        veh = Vehicle(np.zeros(3), np.zeros(3), "perfect", dead_time_s=0.05)
        t = 0.0
        while t < 0.5 - 1e-12:
            veh.step(np.array([1.0, 0.0, 0.0]) if t >= 0.1 - 1e-12 else np.zeros(3), dt)
            t += dt
        given = math.ceil(0.1 / dt - 1e-9) * dt  # the first step that gives the command
        assert veh.position_m[0] == pytest.approx(t - given - 0.05, abs=1e-9)
        lag = Vehicle(np.zeros(3), np.zeros(3), "first_order", tau_s=0.2, dead_time_s=0.05)
        for _ in range(round(1.0 / dt)):
            lag.step(np.array([1.0, 0.0, 0.0]), dt)
        s = round(1.0 / dt) * dt - 0.05
        assert lag.velocity_mps[0] == pytest.approx(1.0 - math.exp(-s / 0.2), abs=1e-9)
        assert lag.position_m[0] == pytest.approx(s - 0.2 * (1.0 - math.exp(-s / 0.2)), abs=1e-9)


def test_the_models_response_is_the_vehicles() -> None:
    """``onboard.response.simulated`` (what the fit error compares with) is exactly the
    simulated vehicle's velocity for the same commands."""
    model = AxisModel(0.13, 0.27)
    veh = Vehicle(np.zeros(3), np.zeros(3), "first_order", model.tau_s, model.dead_time_s)
    t, u, s, v = [], [], [], []
    for k in range(400):
        cmd = excitation(k * DT)
        t.append(k * DT)
        u.append(cmd[0])
        veh.step(cmd, DT)
        s.append((k + 1) * DT)
        v.append(veh.velocity_mps[0])
    got = simulated(np.array(t), np.array(u), np.array(s), 0.0, model)
    np.testing.assert_allclose(got, v, atol=1e-9)


# --- identification --------------------------------------------------------------------


@pytest.mark.parametrize(("tau_s", "dead_time_s"), [(0.1, 0.05), (0.25, 0.1), (0.4, 0.25),
                                                    (0.6, 0.4), (0.3, 0.6), (0.15, 0.0)])
def test_the_node_identifies_the_simulated_lag_within_10_percent(
        tau_s: float, dead_time_s: float) -> None:
    run = Flown(scenario(tau_s, dead_time_s, World((), 2)))
    run.fly(12.0, excitation)
    model = run.node.response()
    assert model.confident and not model.prior
    for axis in model.axes:
        assert axis.tau_s == pytest.approx(tau_s, rel=0.1)
        assert axis.dead_time_s == pytest.approx(dead_time_s, rel=0.1, abs=0.005)
    assert model.fit_error < 0.05
    reported = run.node.summary()["autopilot"]["response"]
    assert reported["confident"] and reported["samples"] == model.samples > 300
    assert reported["tau_s"] == pytest.approx(max(a.tau_s for a in model.axes), abs=1e-4)


def test_without_excitation_the_prior_is_flown_and_said_once(
        capsys: pytest.CaptureFixture[str]) -> None:
    """A hover (no command) identifies nothing: the prior stays, said once in the log; the
    first moves identify it, said once more."""
    run = Flown(scenario(0.3, 0.2, World((), 2)))
    run.fly(4.0, lambda t: np.zeros(3))
    model = run.node.response()
    assert model.prior and model.axes == (PRIOR, PRIOR)
    run.fly(8.0, excitation)
    assert run.node.response().confident
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "response:" in ln]
    assert lines[0].startswith("vehicle: response: prior (dead time 0.40 s")
    assert "identified dead time 0.2" in lines[1]
    assert len(lines) <= 3  # settles, then stays (a change of more than 10 % is said again)


def test_the_state_message_carries_the_model_the_node_flies() -> None:
    """The state the master receives holds the flown model: the prior with
    ``RESPONSE_IDENTIFIED`` clear until confident, then the identified one with it set."""

    class Sent:
        def __init__(self) -> None:
            self.states: list[vm.StateMessage] = []

        def put(self, data: bytes) -> None:
            msg = vm.decode(data)
            assert isinstance(msg, vm.StateMessage)
            self.states.append(msg)

    run = Flown(scenario(0.3, 0.2, World((), 2)))
    sent = Sent()
    run.node._state_pub = sent
    run.fly(1.0, lambda t: np.zeros(3))
    first = sent.states[-1]
    assert not first.flags & vm.StateFlag.RESPONSE_IDENTIFIED
    assert (first.response_dead_s, first.response_tau_s) == pytest.approx(
        (PRIOR.dead_time_s, PRIOR.tau_s))
    run.fly(10.0, excitation)
    last, model = sent.states[-1], run.node.response()
    assert model.confident and last.flags & vm.StateFlag.RESPONSE_IDENTIFIED
    assert (last.response_dead_s, last.response_tau_s, last.response_fit) == pytest.approx(
        (model.dead_time_s, model.tau_s, model.fit_error))
    assert last.response_tau_s == pytest.approx(0.3, rel=0.1)


def test_the_distance_in_flight_is_the_queued_commands_and_the_lags() -> None:
    """After a long constant command u the vehicle still travels ``(L + tau) u``; with the
    command just set to zero, what is queued and the lag's tail ``tau v``."""
    est = ResponseEstimator(RATE_HZ)
    for k in range(100):
        est.command(k * DT, np.array([0.5, 0.0, 0.0]))
    d = est.in_flight_m(100 * DT, np.array([0.5, 0.0, 0.0]))
    assert d[0] == pytest.approx(0.5 * PRIOR.lag_s, abs=1e-9) and d[1] == 0.0
    est.command(100 * DT, np.zeros(3))
    d = est.in_flight_m(100 * DT + PRIOR.dead_time_s / 2, np.array([0.4, 0.0, 0.0]))
    assert d[0] == pytest.approx(0.5 * PRIOR.dead_time_s / 2 + 0.4 * PRIOR.tau_s, abs=1e-9)
    np.testing.assert_allclose(
        command_integral(np.array([0.0, 1.0]), np.array([[1.0], [2.0]]),
                         np.array([-1.0, 0.5, 3.0]))[:, 0], [0.0, 0.5, 5.0])


def test_an_identified_model_is_flown_with_its_margin() -> None:
    """Once identified, the distance in flight after a long constant command is
    ``MARGIN (L + tau) gain u``, with one model for every axis (the slower axis')."""
    run = Flown(scenario(0.3, 0.2, World((), 2)))
    run.fly(8.0, excitation)
    assert run.node.response().confident
    axis = run.node.response().flown
    axes = run.node.response().axes
    assert axis.dead_time_s == max(a.dead_time_s for a in axes)
    assert axis.tau_s == max(a.tau_s for a in axes)
    assert axis.gain == pytest.approx(1.0, abs=0.01)
    est = run.node._response
    v = np.array([0.5, 0.0, 0.0])
    for k in range(100):
        est.command(run.clock.t + k * DT, v)
    d = est.in_flight_m(run.clock.t + 100 * DT, v)
    queued = MARGIN * axis.dead_time_s * 0.5 * max(axis.gain, 1.0)
    assert d[0] == pytest.approx(queued + MARGIN * axis.tau_s * 0.5, rel=1e-6)


def test_shifted_ranges_shorten_by_what_the_displacement_closes() -> None:
    grid = ScanGrid.from_fov(360.0, 4)  # azimuths -180, -90, 0, 90
    scan = Scan(grid, np.array([[2.0, np.inf, 1.0, 3.0]]))
    moved = shifted(scan, np.array([0.3, 0.2, 0.0]))
    np.testing.assert_allclose(moved.ranges_m, [[2.0, np.inf, 0.7, 2.8]])
    np.testing.assert_allclose(shifted(scan, np.array([2.0, 0.0, 0.0])).ranges_m[0, 2], 0.0)


def test_seen_from_moves_the_return_points_into_the_new_view() -> None:
    """A wall 2 m ahead, sampled at 1 degree: moving 0.5 m along it changes nothing a beam
    sees beyond the sampling (where ``shifted`` shortens the oblique beams toward the move),
    moving 0.3 m toward it brings every point 0.3 m nearer along the normal; a point obstacle
    passed at 0.5 m is seen at its true new bearing and range; free beams stay free."""
    grid = ScanGrid.from_fov(360.0, 360)
    az = grid.azimuth_rad
    with np.errstate(divide="ignore"):
        wall = np.where(np.cos(az) > 0.2, 2.0 / np.cos(az), np.inf)
    scan = Scan(grid, wall[None, :])
    along = seen_from(scan, np.array([0.0, 0.5, 0.0])).ranges_m[0]
    ahead = np.abs(az) < math.radians(60.0)
    np.testing.assert_allclose(along[ahead] * np.cos(az[ahead]), 2.0, atol=0.03)
    k45 = int(np.argmin(np.abs(az - math.radians(45.0))))
    oblique = shifted(scan, np.array([0.0, 0.5, 0.0])).ranges_m[0, k45]
    assert oblique == pytest.approx(wall[k45] - 0.5 * math.sin(az[k45]), abs=1e-9)
    assert along[k45] == pytest.approx(wall[k45], abs=0.03)
    toward = seen_from(scan, np.array([0.3, 0.0, 0.0])).ranges_m[0]
    np.testing.assert_allclose(toward[ahead] * np.cos(az[ahead]), 1.7, atol=0.03)
    assert np.all(np.isinf(toward[np.cos(az) < -0.5]))
    point = Scan(grid, np.where(np.arange(360) == int(np.argmin(np.abs(az))), 2.0,
                                np.inf)[None, :])
    passed = seen_from(point, np.array([0.0, 0.5, 0.0])).ranges_m[0]
    now = int(np.argmin(np.abs(az - math.atan2(-0.5, 2.0))))
    assert passed[now] == pytest.approx(math.hypot(2.0, 0.5), abs=1e-9)
    near = seen_from(Scan(grid, wall[None, :], range_min_m=0.5), np.array([1.8, 0.0, 0.0]))
    assert np.isneginf(near.ranges_m[0, int(np.argmin(np.abs(az)))])


def test_drift_is_the_position_moving_apart_from_the_velocity() -> None:
    """A position that creeps at 0.2 m/s while the velocity says 0.5 m/s forward drifts
    0.2 m/s (the estimator's inconsistency, PX4 SIH's); one that follows its velocity drifts
    nothing; a step of 0.5 m is an estimator reset, not a drift; a gap restarts."""
    drift = Drift(RATE_HZ)
    for k in range(50):
        t = k * DT
        drift.reading(t, np.array([0.7 * t, 0.0, 0.0]), np.array([0.5, 0.0, 0.0]))
    np.testing.assert_allclose(drift.velocity(49 * DT), [0.2, 0.0, 0.0], atol=1e-9)
    assert drift.rms_mps == pytest.approx(0.2, abs=1e-9) and drift.jumps == 0
    clean = Drift(RATE_HZ)
    for k in range(50):
        t = k * DT
        reset = 0.5 if k >= 30 else 0.0  # the estimator re-anchors its position once
        clean.reading(t, np.array([0.5 * t + reset, 0.0, 0.0]), np.array([0.5, 0.0, 0.0]))
    assert clean.jumps == 1 and clean.rms_mps < 1e-6
    clean.reading(49 * DT + 1.0, np.array([0.5, 0.0, 0.0]), np.zeros(3))
    assert clean.velocity(49 * DT + 1.0) is None  # the window restarted after the gap
    moved = nearer(Scan(ScanGrid.from_fov(360.0, 4), np.array([[2.0, np.inf, 0.15, np.nan]]),
                        range_min_m=0.1), 0.1)
    np.testing.assert_array_equal(moved.ranges_m, [[1.9, np.inf, -np.inf, np.nan]])


# --- the guard with the identified response --------------------------------------------------


def wall_ahead(distance_m: float) -> World:
    return World((Segment((distance_m, -8.0), (distance_m, 8.0)),), 2)


@pytest.mark.parametrize("v_max", [0.5, 1.0])
def test_auto_stops_a_lagging_vehicle_at_d_sf_where_no_lead_overshoots(v_max: float) -> None:
    """The vehicle lags as the real firmware measured (L 0.25 s, tau 0.4 s); the pilot pushes
    v_max toward a wall 4.5 m ahead. Without a lead the guard lets it overshoot d_sf; with
    ``auto`` (the prior first, then the model identified on the way) it stops at d_sf."""
    closest, final = {}, {}
    for response_s in (0.0, "auto"):
        run = Flown(scenario(0.4, 0.25, wall_ahead(4.5), v_max), response_s)
        run.fly(1.0, lambda t: np.zeros(3))  # hovering, then the pilot pushes
        run.fly(25.0, lambda t: np.array([v_max, 0.0, 0.0]))
        s = run.vehicle.summary()
        assert not s["collision"]
        closest[response_s], final[response_s] = s["min_distance"], s["final_speed"]
    assert D_SF - closest[0.0] > 0.03
    assert D_SF - 0.01 <= closest["auto"] <= D_SF + 0.05, closest
    assert final["auto"] < 0.01, final  # at rest (without the lead, at 1 m/s it rings)


# --- the real firmware's logs -----------------------------------------------------------


@pytest.mark.parametrize("kind", ["ardupilot", "px4"])
def test_identification_on_the_real_firmwares_logs(kind: str) -> None:
    """ArduCopter 4.7 and PX4 1.16 SITL flying steps and ramps (bench.sitl_response): the
    forward axis is identified and explains the data (its fit error well under 1), and at the
    end of the last ramp to zero the distance it predicts in flight is at least what the
    vehicle then flew (conservative where the guard stops)."""
    d = np.genfromtxt(DATA / f"{kind}_response.csv", delimiter=",", names=True)
    est = ResponseEstimator(RATE_HZ)
    end = None
    for row in d:
        if row["t_s"] >= 38.0 and end is None:
            end = est.in_flight_m(row["t_s"], np.array([row["vx"], row["vy"], 0.0]))[0]
            k = int(np.searchsorted(d["t_s"], row["t_s"]))
        est.command(row["t_s"], np.array([row["ux"], row["uy"], 0.0]))
        if row["new"]:
            est.velocity(row["t_s"], np.array([row["vx"], row["vy"]]))
    model = est.model()
    assert model.confident
    forward = model.axes[0]
    assert 0.4 <= forward.lag_s <= 0.8, forward
    assert model.fit_error < 0.35
    flown = float(np.trapezoid(d["vx"][k:], d["t_s"][k:]))
    assert end >= flown - 0.01


def test_px4_beside_a_cpu_burner_flies_no_model_faster_than_its_fit_to_the_wall() -> None:
    """The node's own trace of a PX4 SIH flight to a wall beside a CPU burner (the SITL
    hand-over flight; 50 Hz guard steps, its commands and the velocity PX4 reported), which
    came to rest 0.05 m inside d_sf: there the flown ``L + tau`` fell to 0.2 s on the ramp to
    the wall, where an output-error fit of the approach gives 0.5-0.9 s. Replayed, every
    step flies a model whose recent fit is good, and in the last 4 s before the closest point
    one no faster than 0.45 s (``HOLD_S``; docs/method.md, "The scatter")."""
    d = np.genfromtxt(DATA / "px4_burner_approach.csv", delimiter=",", names=True)
    closest = int(np.nanargmin(d["clearance_m"]))  # NaN before the first pose
    est = ResponseEstimator(RATE_HZ)
    near_wall = []
    for i, row in enumerate(d):
        if not row["flying"]:
            est.pause()
        elif row["new"]:
            est.velocity(row["t_s"], np.array([row["vx"], row["vy"]]))
        est.command(row["t_s"], np.array([row["ux"], row["uy"], 0.0]))
        model = est.model()
        assert not model.confident or model.fit_error <= CONFIDENT_FIT_ERROR, (row["t_s"], model)
        if i < closest and row["t_s"] >= d["t_s"][closest] - 4.0 and abs(row["ux"]) > 0.05:
            near_wall.append(est.flown().lag_s)
    assert near_wall and min(near_wall) >= 0.45, min(near_wall)


# --- the parameter -------------------------------------------------------------------------


def test_response_s_takes_auto_or_seconds_and_nothing_else(tmp_path: Path) -> None:
    good = tmp_path / "good.toml"
    good.write_text('[onboard]\nresponse_s = 0.6\n')
    assert load_all([good]).onboard.response_s == 0.6
    assert load_all([]).onboard.response_s == "auto"
    for value, reason in (('"fast"', 'must be a number or "auto", got \'fast\''),
                          ("-1", 'must be "auto" or a number of seconds from 0 to 5, got -1.0'),
                          ("true", 'must be a number or "auto", got True')):
        bad = tmp_path / "bad.toml"
        bad.write_text(f"[onboard]\nresponse_s = {value}\n")
        with pytest.raises(ConfigError) as err:
            load_all([bad])
        assert str(err.value) == f"{bad}: [onboard] response_s {reason}"


def test_a_number_fixes_the_old_lead() -> None:
    """Flying 0.5 m/s toward a wall, the guard's boundary is the scan's own with
    ``response_s`` 0, and the ranges 1 s ahead at the vehicle's velocity with 1.0."""
    gaps = {}
    for response_s in (0.0, 1.0):
        run = Flown(scenario(0.4, 0.25, wall_ahead(8.0)), response_s)
        run.fly(4.0, lambda t: np.array([0.5, 0.0, 0.0]))
        v = float(run.vehicle.vehicle.velocity_mps[0])
        gaps[response_s] = (run.vehicle.tracker.clearance_m
                            - run.node._boundary.nearest_lambda_m) / v
    scan_period_s = 1.0 / 25.0  # the boundary's scan is up to this old: farther by v times it
    assert -scan_period_s - 0.01 <= gaps[0.0] <= 0.01
    assert 1.0 - scan_period_s - 0.01 <= gaps[1.0] <= 1.0 + 0.01
