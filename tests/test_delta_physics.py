"""The physics double of a delta (``sim_device.delta_physics``): exact against the analytic
single-axis solution, energy kept with no friction and no input, a spring rendered through
``J^T`` stable below Colgate's bound for the handle's damping and unstable above, gravity held
by the kinematics' own torques, friction, hard stops, encoders and refusals."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from kinematics import workspace
from kinematics.delta import preset
from kinematics.direct import DirectGeometry, DirectLinkage
from kinematics.linkage import transpose_times
from sim_device.delta_physics import DRIVES, DriveParams, LinkagePhysics, delta_double
from sim_device.hand import TargetHand

FINE = 1 << 24
"""Encoder counts per turn fine enough that quantisation plays no part."""


def frictionless(name: str, **changes: object) -> DriveParams:
    return dataclasses.replace(DRIVES[name], viscous_nmspr=0.0, coulomb_nm=0.0, **changes)


def test_direct_axis_is_the_analytic_mass_damper_exactly() -> None:
    """One axis of a direct linkage is ``I q'' + b q' = tau + J^T f``, ``I`` the rotor, the
    axis's own inertia and the moving mass through the scale: after a run of held torques
    (and a held hand force) the double is the closed-form solution to rounding."""
    s, m, i_own = 0.004, 0.4, 2e-5
    lk = DirectLinkage(DirectGeometry((s, s, s), ((-50.0, 50.0),) * 3, moving_mass_kg=m,
                                      joint_inertia_kgm2=(i_own,) * 3))
    drive = DriveParams(1e-5, 2e-4, 0.0, FINE, 10.0)
    phys = LinkagePhysics(lk, drive, gravity_mps2=0.0, max_substep_s=3e-4)
    inertia, b = 1e-5 + i_own + m * s * s, 2e-4
    q, v = lk.centre_rad[0], 0.0
    rng = np.random.default_rng(1)
    for _ in range(200):
        tau, f, dt = rng.uniform(-0.01, 0.01), rng.uniform(-2.0, 2.0), 1e-3
        u = tau + s * f
        decay = math.exp(-b * dt / inertia)
        q += u / b * dt + (v - u / b) * inertia / b * (1.0 - decay)
        v = u / b + (v - u / b) * decay
        phys.step(dt, (tau, 0.0, 0.0), (f, 0.0, 0.0))
    assert phys.q_rad[0] == pytest.approx(q, rel=1e-11, abs=1e-11)
    assert phys.qdot_radps[0] == pytest.approx(v, rel=1e-10, abs=1e-12)
    assert phys.q_rad[1:] == lk.centre_rad[1:]


@pytest.mark.parametrize("name", list(DRIVES))
def test_energy_is_kept_without_friction_or_input(name: str) -> None:
    """Free motion of the delta, every joint moving: the kinetic plus potential energy stays
    what it was (to 1e-8 of it without gravity over 0.15 s, 1e-5 with gravity over 60 ms,
    before the handle falls to a stop)."""
    for gravity, steps, tol in ((0.0, 150, 1e-8), (9.80665, 60, 1e-5)):
        phys = LinkagePhysics(preset(name), frictionless(name), gravity_mps2=gravity)
        phys.qdot_radps = (2.0, -1.0, 0.5)
        e0 = phys.energy_j
        for _ in range(steps):
            phys.step(1e-3, (0.0, 0.0, 0.0))
            assert phys.energy_j == pytest.approx(e0, rel=tol)
        assert not phys.at_limit
        assert np.linalg.norm(np.subtract(phys.q_rad, preset(name).centre_rad)) > 0.1


@pytest.mark.parametrize("name", list(DRIVES))
def test_viscous_friction_only_takes_energy(name: str) -> None:
    phys = LinkagePhysics(preset(name), dataclasses.replace(DRIVES[name], coulomb_nm=0.0),
                          gravity_mps2=0.0)
    phys.qdot_radps = (1.0, -0.5, 0.2)
    energies = [phys.energy_j]
    for _ in range(100):
        phys.step(1e-3, (0.0, 0.0, 0.0))
        energies.append(phys.energy_j)
    assert np.all(np.diff(energies) < 0.0)


def _spring_run(name: str, factor: float, direction: tuple[float, float, float]
                ) -> tuple[float, float]:
    """A spring ``K n n^T`` at the workspace centre rendered through ``J^T`` at 1 kHz from the
    encoder angles, the force held over each period; ``K`` is ``factor`` times Colgate's
    bound ``2 b_n / T`` for the handle damping along ``n``. After a start 1 mm out along
    ``n``: the largest amplitude along ``n`` over 2 s, and the one over its last 0.1 s."""
    lk = preset(name)
    drive = dataclasses.replace(DRIVES[name], coulomb_nm=0.0, counts_per_turn=FINE)
    n = np.array(direction) / np.linalg.norm(direction)
    b_n = workspace.handle_damping_nspm(lk.jacobian(lk.centre_rad), drive.viscous_nmspr,
                                        tuple(n))
    k = factor * 2.0 * b_n * 1000.0
    phys = LinkagePhysics(lk, drive, gravity_mps2=0.0, q0_rad=lk.inverse(tuple(1e-3 * n)))
    tau = (0.0, 0.0, 0.0)
    along = []
    for _ in range(2000):
        q, _ = phys.step(1e-3, tau)
        x, J = lk.forward_jacobian(q)
        tau = transpose_times(J, tuple(-k * float(np.dot(x, n)) * n))
        along.append(abs(float(np.dot(phys.position_m, n))))
    return max(along), max(along[-100:])


@pytest.mark.parametrize(("name", "direction"), [("falcon-like", (1.0, 0.0, 0.0)),
                                                 ("falcon-like", (0.0, 0.6, 0.8)),
                                                 ("omega-like", (0.0, 0.0, 1.0))])
def test_a_sampled_spring_is_stable_below_colgates_bound_and_unstable_above(
        name: str, direction: tuple[float, float, float]) -> None:
    """Colgate's condition ``K < 2 b / T`` holds for the double with ``b`` the handle damping
    along the spring (``b_joint / |J^T n|^2``, the other directions free): at 0.8 x the
    oscillation decays from its 1 mm start (to under a fifth in 2 s, never above it), at
    1.25 x it grows past twice its start (until the handle has drifted sideways to where the
    spring is passive again, or the arms reach their stops)."""
    peak, end = _spring_run(name, 0.8, direction)
    assert peak <= 1.001e-3 and end < 2e-4
    peak, _ = _spring_run(name, 1.25, direction)
    assert peak > 2e-3


def test_gravity_torques_hold_the_handle_still() -> None:
    """The kinematics' own holding torques, applied each period, keep the handle of the
    double at the centre against gravity (and without them it falls)."""
    lk = preset("omega-like")
    phys = LinkagePhysics(lk, DRIVES["omega-like"])
    for _ in range(1000):
        phys.step(1e-3, lk.gravity_torques(phys.q_rad))
    assert np.linalg.norm(phys.position_m) < 1e-6
    fall = LinkagePhysics(lk, dataclasses.replace(DRIVES["omega-like"], coulomb_nm=0.0))
    for _ in range(100):
        fall.step(1e-3, (0.0, 0.0, 0.0))
    assert fall.position_m[2] < -0.005


def test_coulomb_friction_holds_a_small_torque_and_stops_a_coasting_joint() -> None:
    s = 0.004
    lk = DirectLinkage(DirectGeometry((s, s, s), ((-50.0, 50.0),) * 3, moving_mass_kg=0.2))
    drive = DriveParams(1e-5, 0.0, 0.01, FINE, 10.0)
    phys = LinkagePhysics(lk, drive, gravity_mps2=0.0)
    for _ in range(100):
        phys.step(1e-3, (0.009, -0.009, 0.0))
    assert phys.q_rad == lk.centre_rad and phys.qdot_radps == (0.0, 0.0, 0.0)
    for _ in range(50):
        phys.step(1e-3, (0.02, 0.0, 0.0))
    assert phys.qdot_radps[0] > 0.0
    rates = []
    for _ in range(500):
        rates.append(phys.step(1e-3, (0.0, 0.0, 0.0))[1][0])
    assert min(rates) == 0.0 and rates[-1] == 0.0
    assert min(rates) >= 0.0


def test_joint_limits_are_hard_stops() -> None:
    lk = preset("falcon-like")
    phys = LinkagePhysics(lk, DRIVES["falcon-like"], gravity_mps2=0.0)
    for _ in range(300):
        phys.step(1e-3, (0.3, 0.0, 0.0))
    hi = lk.joint_limits_rad[0][1]
    assert phys.q_rad[0] == hi and phys.at_limit
    assert phys.qdot_radps[0] <= 0.0


def test_encoders_are_quantised_to_their_counts() -> None:
    phys = delta_double("falcon-like", gravity_mps2=0.0)
    phys.step(0.02, (0.05, -0.02, 0.01))
    step = 2 * math.pi / DRIVES["falcon-like"].counts_per_turn
    for true, sensed, count in zip(phys.q_rad, phys.sensed_q_rad, phys.encoder_counts,
                                   strict=True):
        assert sensed == count * step
        assert abs(sensed - true) <= step / 2 + 1e-15
    assert phys.sensed_q_rad != phys.q_rad


def test_a_hand_model_pulls_the_handle_to_its_target() -> None:
    """A ``sim_device.hand`` model acts on the handle in the device frame, evaluated every
    substep: a damped spring hand brings the handle to its target (no Coulomb friction,
    which would hold it short)."""
    target = (0.01, -0.02, 0.015)
    hand = TargetHand([[0.0, *target]], stiffness_npm=200.0, damping_nspm=5.0)
    drive = dataclasses.replace(DRIVES["omega-like"], coulomb_nm=0.0)
    phys = LinkagePhysics(preset("omega-like"), drive, hand, gravity_mps2=0.0)
    for _ in range(2000):
        phys.step(1e-3, (0.0, 0.0, 0.0))
    assert np.allclose(phys.position_m, target, atol=2e-4)
    assert np.allclose(phys.hand_force_n, 0.0, atol=0.05)


def test_torques_are_clamped_and_bad_input_refused() -> None:
    phys = delta_double("falcon-like")
    phys.step(1e-3, (5.0, -5.0, 0.0))
    limit = DRIVES["falcon-like"].torque_limit_nm
    assert phys.torque_nm == (limit, -limit, 0.0)
    with pytest.raises(ValueError, match="joint torques must be three finite numbers"):
        phys.step(1e-3, (math.nan, 0.0, 0.0))
    with pytest.raises(ValueError, match="drive counts_per_turn must be an integer >= 1"):
        DriveParams(1e-5, 0.0, 0.0, 0, 1.0)
    with pytest.raises(ValueError, match="drive viscous_nmspr must be >= 0"):
        DriveParams(1e-5, -1.0, 0.0, 100, 1.0)
    with pytest.raises(ValueError, match="delta double preset must be one of"):
        delta_double("phantom")
