"""The linkages' kinematics against each other over the whole workspace (hypothesis): FK(IK(x))
= x, IK(FK(q)) = q, the Jacobian against central differences, its transpose against virtual
work, the dynamics' terms against their definitions; the presets' workspace derivations; and
the refusals."""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from kinematics import workspace as W  # noqa: N812 (the module is the subject)
from kinematics.delta import PRESETS, DeltaLinkage, preset
from kinematics.direct import DirectGeometry, DirectLinkage
from kinematics.linkage import OutOfReach, times, transpose_times

DIRECT = DirectGeometry.per_turn((0.02, 0.03, 0.025), ((-3.0, 3.0), (-2.0, 2.0), (-1.0, 5.0)),
                                 sign=(1.0, -1.0, 1.0), moving_mass_kg=0.3)
NAMES = (*PRESETS, "direct")


@functools.cache
def linkage(name: str) -> DeltaLinkage | DirectLinkage:
    return DirectLinkage(DIRECT) if name == "direct" else preset(name)


@functools.cache
def radius(name: str) -> float:
    return W.workspace_radius_m(linkage(name))


names = st.sampled_from(NAMES)
unit = st.tuples(*[st.floats(-1.0, 1.0)] * 3).filter(lambda v: 1e-3 < math.hypot(*v) <= 1.0)


@st.composite
def workspace_points(draw: st.DrawFn) -> tuple[str, tuple[float, float, float]]:
    """A linkage and a point anywhere in its workspace sphere (the surface included)."""
    name = draw(names)
    u = np.array(draw(unit))
    frac = draw(st.floats(0.0, 1.0))
    x = radius(name) * frac * u / np.linalg.norm(u)
    return name, (float(x[0]), float(x[1]), float(x[2]))


@st.composite
def joint_angles(draw: st.DrawFn) -> tuple[str, tuple[float, float, float]]:
    """A linkage and joint angles anywhere within its limits."""
    name = draw(names)
    lims = linkage(name).joint_limits_rad
    return name, tuple(draw(st.floats(lo, hi)) for lo, hi in lims)  # type: ignore[return-value]


@given(workspace_points())
def test_forward_of_inverse_is_the_point(case: tuple) -> None:
    name, x = case
    lk = linkage(name)
    q = lk.inverse(x)
    assert np.allclose(lk.forward(q), x, rtol=0.0, atol=1e-12)
    assert W.condition(lk.jacobian(q)) <= W.MAX_CONDITION + 1e-9


@given(joint_angles())
def test_inverse_of_forward_is_the_angles(case: tuple) -> None:
    """Within the limits every pose assembles, on the inverse's (elbow-out) branch."""
    name, q = case
    lk = linkage(name)
    assert np.allclose(lk.inverse(lk.forward(q)), q, rtol=0.0, atol=1e-9)


@given(joint_angles())
def test_jacobian_is_the_derivative_of_forward(case: tuple) -> None:
    name, q = case
    lk = linkage(name)
    x, J = lk.forward_jacobian(q)
    assert x == lk.forward(q)
    e = 1e-6
    numeric = np.empty((3, 3))
    for i in range(3):
        dq = np.eye(3)[i] * e
        numeric[:, i] = (np.array(lk.forward(tuple(q + dq))) -
                         np.array(lk.forward(tuple(q - dq)))) / (2 * e)
    assert np.allclose(J, numeric, rtol=1e-6, atol=1e-9)


@given(joint_angles(), st.tuples(*[st.floats(-10.0, 10.0)] * 3),
       st.tuples(*[st.floats(-1.0, 1.0)] * 3))
def test_joint_torques_do_the_forces_virtual_work(case: tuple, force: tuple,
                                                  direction: tuple) -> None:
    """``f . dx = tau . dq`` to first order along a small joint motion ``dq`` (the
    displacement taken from the forward kinematics, not from J)."""
    name, q = case
    lk = linkage(name)
    tau = lk.joint_torques(q, force)
    assert np.allclose(tau, np.array(lk.jacobian(q)).T @ force, rtol=1e-12, atol=1e-12)
    dq = 1e-6 * np.array(direction)
    dx = (np.array(lk.forward(tuple(q + dq))) - np.array(lk.forward(tuple(q - dq)))) / 2
    scale = np.linalg.norm(force) * 1e-6 * np.abs(lk.jacobian(q)).max() + 1e-15
    assert abs(np.dot(force, dx) - np.dot(tau, dq)) <= 1e-6 * scale


@given(joint_angles(), st.tuples(*[st.floats(-3.0, 3.0)] * 3))
def test_velocity_product_is_the_rate_of_the_jacobian(case: tuple, qdot: tuple) -> None:
    name, q = case
    lk = linkage(name)
    e = 1e-6
    rate = (np.array(lk.jacobian(tuple(q + e * np.array(qdot)))) -
            np.array(lk.jacobian(tuple(q - e * np.array(qdot))))) / (2 * e)
    assert np.allclose(lk.velocity_product(q, qdot), rate @ qdot, rtol=1e-5, atol=1e-9)
    assert np.allclose(times(lk.jacobian(q), qdot), np.array(lk.jacobian(q)) @ qdot)


@given(joint_angles())
def test_gravity_torques_are_the_gradient_of_the_potential(case: tuple) -> None:
    name, q = case
    lk = linkage(name)
    e = 1e-6
    grad = [(lk.potential_energy_j(tuple(q + e * np.eye(3)[i])) -
             lk.potential_energy_j(tuple(q - e * np.eye(3)[i]))) / (2 * e) for i in range(3)]
    assert np.allclose(lk.gravity_torques(q), grad, rtol=1e-6, atol=1e-10)
    assert lk.potential_energy_j(lk.centre_rad) == pytest.approx(0.0, abs=1e-15)


def test_gravity_compensation_holds_the_moving_mass_up() -> None:
    """At the centre of a delta whose only mass is the platform, the holding torques are
    ``J^T (0, 0, m g)``: they push the handle up with its weight."""
    g = dataclasses.replace(PRESETS["falcon-like"], arm_mass_kg=0.0, forearm_mass_kg=0.0,
                            arm_inertia_kgm2=0.0, platform_mass_kg=0.1)
    lk = DeltaLinkage(g)
    q = lk.centre_rad
    assert np.allclose(lk.gravity_torques(q, 9.8),
                       transpose_times(lk.jacobian(q), (0.0, 0.0, 0.1 * 9.8)), atol=1e-15)


def test_the_hot_path_is_plain_floats() -> None:
    """What the tick runs gives tuples of Python floats (no numpy scalars: SPEC §8)."""
    for name in NAMES:
        lk = linkage(name)
        x, J = lk.forward_jacobian(lk.centre_rad)
        tau = transpose_times(J, (1.0, 2.0, 3.0))
        for v in (x, *J, tau):
            assert isinstance(v, tuple) and all(type(c) is float for c in v)
        assert np.allclose(x, 0.0, atol=1e-15)


def test_mounts_put_the_handle_where_they_say() -> None:
    """Bending every arm down moves the handle along the mount's axis, away from the base."""
    for axis in ("-z", "+z", "-x", "+x", "-y", "+y"):
        lk = DeltaLinkage(dataclasses.replace(PRESETS["falcon-like"], axis=axis))
        x = lk.forward(tuple(q + 0.1 for q in lk.centre_rad))
        k = "xyz".index(axis[1])
        sign = 1.0 if axis[0] == "+" else -1.0
        assert sign * x[k] > 0.005
        assert abs(x[(k + 1) % 3]) < 1e-12 and abs(x[(k + 2) % 3]) < 1e-12


# -- the workspace derivations ---------------------------------------------------------------


def test_preset_workspaces_are_the_devices() -> None:
    """The derived spheres: the Falcon-like one about the Falcon's (a 4-inch cube: 0.05 m),
    the omega-like one SPEC §2's 0.075 m; the preset centres maximise them (5 mm either side
    gives no more)."""
    assert radius("falcon-like") == pytest.approx(0.0507, abs=0.001)
    assert radius("omega-like") == pytest.approx(0.0748, abs=0.001)
    for name in PRESETS:
        g = PRESETS[name]
        for dh in (-0.005, 0.005):
            other = DeltaLinkage(dataclasses.replace(g, centre_m=g.centre_m + dh))
            assert W.workspace_radius_m(other) <= radius(name) + 1e-4
    assert radius("direct") == pytest.approx(min(0.02 * 2.98, 0.03 * 1.98, 0.025 * 2.98)
                                             / (2 * math.pi), rel=1e-3)


def test_workspace_sphere_holds_on_a_denser_sampling() -> None:
    """Every point of another, denser sampling 0.1 % inside the sphere is reachable,
    inside the joint margins and conditioned, and just beyond the sphere some point is
    not."""
    for name in PRESETS:
        lk, r = linkage(name), radius(name)
        for p in W.ball_points(0.999 * r, 600, 8):
            found = W.pose(lk, tuple(p), W.LIMIT_MARGIN_RAD - 1e-9)
            assert found is not None
            assert W.condition(found[1]) <= W.MAX_CONDITION + 1e-6
        beyond = [W.pose(lk, tuple(p), W.LIMIT_MARGIN_RAD) for p in
                  W.ball_points(1.02 * r, 600, 1)[1:]]
        assert any(f is None or W.condition(f[1]) > W.MAX_CONDITION for f in beyond)


def test_peak_force_fits_every_direction_everywhere_and_is_tight() -> None:
    """Every force of the derived peak's size, in any direction anywhere in the sphere, is
    within the torque limits; at the worst sampled pose 1 % more along the weakest column is
    not."""
    limits = (0.62, 0.5, 0.7)
    lk, r = linkage("falcon-like"), radius("falcon-like")
    peak = W.peak_force_n(lk, limits, r)
    rng = np.random.default_rng(3)
    for p in W.ball_points(r, 60, 3):
        J = np.array(lk.jacobian(lk.inverse(tuple(p))))
        for _ in range(20):
            f = rng.normal(size=3)
            f *= peak / np.linalg.norm(f)
            assert np.all(np.abs(J.T @ f) <= np.array(limits) * (1 + 1e-9))
    worst = min((W.force_capacity_n(lk.jacobian(lk.inverse(tuple(p))), limits), tuple(p))
                for p in W.ball_points(r))
    assert worst[0] == pytest.approx(peak)
    J = np.array(lk.jacobian(lk.inverse(worst[1])))
    i = int(np.argmin(np.array(limits) / np.linalg.norm(J, axis=0)))
    f = 1.01 * peak * J[:, i] / np.linalg.norm(J[:, i])
    assert abs((J.T @ f)[i]) > limits[i]


def test_peak_force_leaves_room_for_gravity_compensation() -> None:
    lk, r = linkage("omega-like"), radius("omega-like")
    assert W.peak_force_n(lk, (1.4,) * 3, r, gravity_mps2=9.81) < W.peak_force_n(
        lk, (1.4,) * 3, r)


def test_handle_damping_and_mass_are_the_jacobians_images() -> None:
    """``b / |J^T n|^2`` and ``1 / (n^T J M^-1 J^T n)`` are what ``J^-T b J^-1`` and ``J^-T M
    J^-1`` give along ``n`` with the other directions free; the worst direction is the
    smallest eigenvalue."""
    lk = linkage("omega-like")
    q = lk.inverse((0.01, -0.02, 0.015))
    J = np.array(lk.jacobian(q))
    b, inertia = 0.03, (2e-4, 2e-4, 2e-4)
    Bx = np.linalg.inv(J).T @ (b * np.eye(3)) @ np.linalg.inv(J)
    M = np.diag(inertia) + lk.moving_mass_kg * J.T @ J
    Mx = np.linalg.inv(J).T @ M @ np.linalg.inv(J)
    n = np.array([0.6, 0.0, 0.8])
    assert W.handle_damping_nspm(lk.jacobian(q), b, tuple(n)) == pytest.approx(
        1.0 / (n @ np.linalg.inv(Bx) @ n))
    assert W.handle_damping_nspm(lk.jacobian(q), b) == pytest.approx(
        np.linalg.eigvalsh(Bx)[0])
    assert W.handle_mass_kg(lk.jacobian(q), inertia, lk.moving_mass_kg, tuple(n)) == \
        pytest.approx(1.0 / (n @ np.linalg.inv(Mx) @ n))


def test_derive_gives_the_spec_figures() -> None:
    """The derivation's figures agree with the functions it is made of; the rated stiffness
    is Colgate's ``2 b / T`` with the worst handle damping, and halves at half the rate."""
    lk = linkage("falcon-like")
    ws = W.derive(lk, (0.62,) * 3, 0.0082, (6e-5,) * 3, rate_hz=1000.0)
    assert ws.radius_m == radius("falcon-like")
    assert ws.peak_force_n == pytest.approx(W.peak_force_n(lk, (0.62,) * 3, ws.radius_m))
    assert 7.5 < ws.peak_force_n < 8.5
    assert ws.rated_stiffness_npm == pytest.approx(2000.0 * ws.physical_damping_nspm)
    assert ws.rated_stiffness_npm == pytest.approx(
        W.rated_stiffness_npm(lk, 0.0082, 1000.0, ws.radius_m))
    assert ws.centre_damping_nspm == pytest.approx(2.0, rel=0.01)
    assert ws.physical_damping_nspm < ws.centre_damping_nspm
    assert 1.0 < ws.max_condition <= W.MAX_CONDITION
    assert all(0.05 < m < 0.2 for m in ws.centre_mass_kg)
    half = W.derive(lk, (0.62,) * 3, 0.0082, rate_hz=500.0)
    assert half.rated_stiffness_npm == pytest.approx(ws.rated_stiffness_npm / 2)


# -- refusals -------------------------------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_out_of_reach_is_a_clear_refusal(name: str) -> None:
    lk = linkage(name)
    with pytest.raises(OutOfReach, match=r"beyond (arm \d's reach|its limits)"):
        lk.inverse((0.0, 0.0, 1.0))
    with pytest.raises(OutOfReach, match=r"joint \d at .* beyond its limits"):
        hi = lk.joint_limits_rad[0][1]
        bad = (hi + 0.3, *lk.centre_rad[1:])
        lk.inverse(lk.forward(bad))


@pytest.mark.parametrize("name", NAMES)
def test_nan_is_refused_by_name(name: str) -> None:
    lk = linkage(name)
    with pytest.raises(ValueError, match="handle position must be finite"):
        lk.inverse((math.nan, 0.0, 0.0))
    with pytest.raises(ValueError, match="joint angles must be finite"):
        lk.forward((0.1, math.inf, 0.2))
    with pytest.raises(ValueError, match="joint angles must be finite"):
        lk.forward_jacobian((math.nan, 0.0, 0.0))


def test_unassemblable_angles_are_refused() -> None:
    """Arms folded far apart leave the forearms no common platform position."""
    lk = linkage("falcon-like")
    with pytest.raises(OutOfReach, match="cannot be assembled"):
        lk.forward((-3.0, 0.0, 0.0))


def test_bad_geometry_is_refused_by_name() -> None:
    g = PRESETS["falcon-like"]
    with pytest.raises(ValueError, match="delta forearm_m must be > 0"):
        dataclasses.replace(g, forearm_m=-0.1)
    with pytest.raises(ValueError, match="delta axis must be one of"):
        dataclasses.replace(g, axis="up")
    with pytest.raises(ValueError, match="joint_limits_rad must be three"):
        dataclasses.replace(g, joint_limits_rad=((1.0, 0.0),) * 3)
    with pytest.raises(OutOfReach, match="beyond arm 1's reach"):
        DeltaLinkage(dataclasses.replace(g, centre_m=0.5))
    with pytest.raises(ValueError, match="direct scale_m_per_rad must be"):
        DirectGeometry((0.01, 0.0, 0.01), ((-1.0, 1.0),) * 3)
    with pytest.raises(ValueError, match="direct sign must be"):
        DirectGeometry((0.01,) * 3, ((-1.0, 1.0),) * 3, sign=(1.0, 2.0, 1.0))
    with pytest.raises(ValueError, match="delta geometry preset must be one of"):
        preset("phantom")
    with pytest.raises(ValueError, match="torque limits must be three numbers > 0"):
        W.peak_force_n(linkage("falcon-like"), (0.5, -1.0, 0.5), 0.01)


def test_direct_is_a_signed_scaled_shift() -> None:
    lk = linkage("direct")
    assert lk.centre_rad == (0.0, 0.0, 2.0)
    k = 0.03 / (2 * math.pi)
    assert lk.forward((0.0, 1.0, 2.0)) == pytest.approx((0.0, -k, 0.0))
    assert lk.jacobian((9.0, 9.0, 9.0)) == lk.jacobian(lk.centre_rad)
    assert lk.gravity_torques(lk.centre_rad, 9.8)[2] == pytest.approx(
        0.025 / (2 * math.pi) * 0.3 * 9.8)
