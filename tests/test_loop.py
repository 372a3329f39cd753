"""The haptic loop against the simulated joystick (in-process, lockstep, deterministic), and the
renderers on their own: the checks the best haptics stacks make."""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Iterator

import numpy as np
import pytest

from ebsm.boundary import Boundary, build_boundary
from ebsm.geometry import ScanGrid
from ebsm.modulation import modulate
from ebsm.params import EbsmParams
from ebsm.scan import Scan
from firmware_iface.can_protocol import Mode
from firmware_iface.device import Device
from firmware_iface.params import DeviceParams
from haptic.engage import ENGAGE_FORCE_N, ENGAGE_TICKS
from haptic.limits import check_limits, passivity_margin
from haptic.loop import BoundaryMailbox, HapticLoop, LoopState
from haptic.params import HapticParams
from haptic.render import AdmittanceRenderer, Gains, GodObjectRenderer
from sim_device.emulator import LockstepJoystick, lockstep_rig
from sim_device.hand import ForceScript, TargetHand
from sim_device.params import FaultParams

DT = 1e-3
EBSM = EbsmParams()
RING = ScanGrid.from_fov(360.0, 360)
_CHANNELS = itertools.count()


RELEASE_S = 0.3


def later(rows: list[list[float]]) -> list[list[float]]:
    """Script rows that start after the hand has let go for ``RELEASE_S`` (so forces engage)."""
    return [[0.0, 0.0, 0.0, 0.0]] + [[RELEASE_S + r[0], *r[1:]] for r in rows]


def wall_ahead(distance_m: float, params: EbsmParams = EBSM) -> Boundary:
    """A wall across the x axis at ``distance_m`` metres, seen by a 360-beam ring."""
    c = np.cos(RING.azimuth_rad)
    r = np.where(c > 1e-9, distance_m / np.where(c > 1e-9, c, 1.0), np.inf)
    return build_boundary(Scan(RING, r[None, :]), params)


def point_ahead(distance_m: float, params: EbsmParams = EBSM) -> Boundary:
    """One return straight ahead at ``distance_m`` metres."""
    r = np.full(RING.shape, np.inf)
    r[0, 180] = distance_m
    return build_boundary(Scan(RING, r), params)


@dataclasses.dataclass
class Rig:
    """A loop, its device and the simulated joystick on one virtual bus, on one fake clock."""

    loop: HapticLoop
    joystick: LockstepJoystick
    device: Device
    mailbox: BoundaryMailbox
    now: list[float]
    boundary: Boundary | None

    def joystick_only(self, ticks: int) -> None:
        """Step the joystick alone (the master not yet running)."""
        for _ in range(ticks):
            self.now[0] += DT
            self.joystick.tick(DT)

    def run(self, ticks: int, publish: bool = True) -> list:
        """Step joystick then loop ``ticks`` times; the set points."""
        out = []
        for _ in range(ticks):
            self.now[0] += DT
            if publish and self.boundary is not None:
                self.mailbox.publish(self.boundary, self.now[0])
            self.joystick.tick(DT)
            out.append(self.loop.tick(self.now[0]))
        return out


@pytest.fixture
def rig_factory() -> Iterator:
    opened: list[Rig] = []

    def make(
        mode: str,
        boundary: Boundary | None,
        hand=None,
        faults: FaultParams | None = None,
        ebsm: EbsmParams = EBSM,
        **haptic: float,
    ) -> Rig:
        kind = "admittance" if mode == "admittance" else "impedance"
        dev_params = DeviceParams(kind=kind)
        channel = f"loop-{next(_CHANNELS)}"
        now = [0.0]
        joystick, device = lockstep_rig(channel, dev_params, lambda: now[0], faults, hand)
        mailbox = BoundaryMailbox()
        params = HapticParams(mode=mode, engage_ramp_s=0.05, **haptic)
        loop = HapticLoop(params, ebsm, device, mailbox, dims=2, clock=lambda: now[0])
        rig = Rig(loop, joystick, device, mailbox, now, boundary)
        opened.append(rig)
        return rig

    yield make
    for rig in opened:
        rig.device.close()
        rig.joystick.close()


# --- free space -------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["admittance", "impedance"])
def test_free_space_gives_zero_force_and_proxy_equals_handle(rig_factory, mode: str) -> None:
    hand = (
        ForceScript(later([[0.0, 1.0, 0.5, 0.0]]))
        if mode == "admittance"
        else TargetHand(later([[0.0, 0.01, 0.005, 0.0]]))
    )
    rig = rig_factory(mode, Boundary.free(EBSM), hand, centering=0.0)
    sps = rig.run(600)
    last = rig.loop.last
    assert last.gain == 1.0 and last.penetration_m == 0.0
    np.testing.assert_allclose(last.proxy_m, last.handle_m, atol=1e-12)
    np.testing.assert_allclose(sps[-1].v_star, sps[-1].v_ref, atol=1e-12)
    if mode == "impedance":
        np.testing.assert_allclose(last.command, 0.0, atol=1e-12)


# --- pushing into the boundary -------------------------------------------------------------


def test_admittance_constant_push_saturates_at_beta_along_the_bearing(rig_factory) -> None:
    boundary = point_ahead(1.2)
    beta = 0.1 * float(signed_bound_ahead(boundary))
    rig = rig_factory("admittance", boundary, ForceScript(later([[0.0, 6.0, 0.0, 0.0]])))
    rig.run(1500)
    r = rig.loop.renderer
    peak = 0.0
    for _ in range(500):
        rig.run(1)
        peak = max(peak, float(rig.loop.last.proxy_m[0]))
        assert float(r.xi[0]) <= beta + rig.loop.haptic.proxy_epsilon
        assert float(rig.loop.last.command[0]) <= beta + 1e-12
    assert peak == pytest.approx(beta, abs=1e-9)
    assert rig.loop.setpoint.v_star[0] == pytest.approx(beta / 0.1, abs=1e-9)
    assert rig.joystick.firmware.position_m[0] == pytest.approx(beta, abs=2e-3)


def signed_bound_ahead(boundary: Boundary) -> float:
    """The bound (m/s) straight ahead."""
    return float(modulate(np.array([1.0, 0.0, 0.0]), boundary).v_star[0])


def test_impedance_push_gives_stiffness_times_depth_along_the_normal(rig_factory) -> None:
    boundary = wall_ahead(1.5)
    rig = rig_factory(
        "impedance",
        boundary,
        TargetHand(
            [[0.0, 0.0, 0.0, 0.0], [0.3, 0.06, 0.0, 0.0]], stiffness_npm=600.0, damping_nspm=8.0
        ),
        centering=0.0,
        stiffness=1000.0,
        damping=2.0,
    )
    rig.run(2500)
    last = rig.loop.last
    assert last.penetration_m > 1e-3
    force = np.array(last.command)
    d = np.subtract(last.proxy_m, last.handle_m)
    assert np.linalg.norm(force) == pytest.approx(1000.0 * last.penetration_m, rel=2e-2)
    assert float(force @ d) / (np.linalg.norm(force) * np.linalg.norm(d)) > 0.999


def test_sliding_along_the_boundary_stays_on_it(rig_factory) -> None:
    boundary = wall_ahead(1.5)
    hand = ForceScript(later([[0.0, 5.0, 0.0, 0.0], [1.5, 5.0, 2.0, 0.0], [2.5, 5.0, -2.0, 0.0]]))
    rig = rig_factory("admittance", boundary, hand)
    rig.run(1200)
    A, b = boundary.normals, boundary.bounds_mps
    ys = []
    for _ in range(2000):
        rig.run(1)
        v = rig.loop.setpoint.v_star
        gap = float(np.max(A @ v - b))
        assert gap <= 1e-9
        ys.append(float(v[1]))
        if rig.loop.last.penetration_m > 0:
            assert gap >= -1e-6  # on the boundary, not inside it, while pushed into it
    assert max(ys) > 0.05 and min(ys) < -0.05  # it slid both ways


def test_a_one_tick_jump_through_the_surface_does_not_pop_through() -> None:
    boundary = wall_ahead(1.2)
    spec = DeviceParams(kind="impedance").spec
    r = GodObjectRenderer(HapticParams(mode="impedance", centering=0.0, force_slew=1e9), spec)
    r.reset(np.zeros(3))
    gains = Gains(0.1, 1000.0, 0.0)
    for _ in range(10):
        r.step(np.zeros(3), np.zeros(3), boundary, gains)
    r.engage.gain = 1.0
    inside = np.array([0.01, 0.0, 0.0])
    r.step(inside, np.zeros(3), boundary, gains)
    beyond = np.array([0.07, 0.0, 0.0])
    out = r.step(beyond, np.zeros(3), boundary, gains)
    beta = 0.1 * signed_bound_ahead(boundary)
    assert out.proxy_m[0] == pytest.approx(beta, abs=1e-9)
    assert out.command[0] < 0.0  # pushed back, not through
    assert out.penetration_m == pytest.approx(0.07 - beta, abs=1e-9)


def test_tangential_motion_in_contact_adds_no_damping() -> None:
    boundary = wall_ahead(1.2)
    spec = DeviceParams(kind="impedance").spec
    params = HapticParams(mode="impedance", centering=0.0, force_slew=1e9, max_force=12.0)
    forces = {}
    for damping in (0.0, 20.0):
        r = GodObjectRenderer(params, spec)
        r.reset(np.array([0.05, 0.0, 0.0]))
        r.engage.gain = 1.0
        gains = Gains(0.1, 1000.0, damping)
        for k in range(200):
            out = r.step(np.array([0.05, 0.0001 * k, 0.0]), np.zeros(3), boundary, gains)
        forces[damping] = np.array(out.command)
    normal_part = forces[20.0] - forces[0.0]
    assert np.linalg.norm(normal_part) < 0.05 * np.linalg.norm(forces[0.0])


def test_requested_force_above_the_limit_is_scaled_to_exactly_the_limit() -> None:
    boundary = wall_ahead(1.0)
    spec = DeviceParams(kind="impedance").spec
    r = GodObjectRenderer(
        HapticParams(mode="impedance", centering=0.0, force_slew=1e9, max_force=5.0), spec
    )
    r.reset(np.zeros(3))
    r.engage.gain = 1.0
    out = r.step(np.array([0.06, 0.03, 0.0]), np.zeros(3), boundary, Gains(0.1, 5000.0, 0.0))
    raw = 5000.0 * (np.array(out.proxy_m) - np.array([0.06, 0.03, 0.0]))
    assert np.linalg.norm(out.command) == pytest.approx(5.0, abs=1e-12)
    np.testing.assert_allclose(np.array(out.command) / 5.0, raw / np.linalg.norm(raw),
                               atol=1e-12)


# --- engage, faults, live tuning -------------------------------------------------------------


def test_starting_inside_the_boundary_gives_no_force_until_engage_holds(rig_factory) -> None:
    boundary = point_ahead(1.0)
    beta = 0.1 * signed_bound_ahead(boundary)
    hand = TargetHand(
        [[0.0, beta + 0.02, 0.0, 0.0], [0.7, 0.0, 0.0, 0.0]], stiffness_npm=400.0, damping_nspm=8.0
    )
    rig = rig_factory("impedance", boundary, hand, centering=0.0)
    rig.joystick_only(300)  # the hand holds the handle beyond the boundary before the start
    assert rig.joystick.firmware.position_m[0] > beta + 0.01
    quiet = 0
    engaged_at = None
    for k in range(1500):
        rig.run(1)
        last = rig.loop.last
        if last is None:
            continue
        requested = rig.loop.haptic.stiffness * last.penetration_m
        quiet = quiet + 1 if requested < ENGAGE_FORCE_N else 0
        if last.gain == 0.0:
            assert last.mode is Mode.IDLE and not np.any(rig.loop.setpoint.v_star)
        elif engaged_at is None:
            engaged_at = k
            assert quiet > ENGAGE_TICKS
    assert engaged_at is not None and engaged_at > 350


def test_a_5ms_device_stall_raises_the_fault_path_and_zero_force(rig_factory) -> None:
    hand = ForceScript(later([[0.0, 3.0, 0.0, 0.0]]))
    rig = rig_factory(
        "admittance", point_ahead(2.0), hand, faults=FaultParams(stall_at=1.0, stall_s=0.005)
    )
    sps = rig.run(990)
    assert sps[-1].state is LoopState.OK and np.linalg.norm(sps[-1].v_star) > 0.1
    during = rig.run(20)
    faulted = [s for s in during if s.state is LoopState.DEVICE_FAULT]
    assert faulted and all(not np.any(s.v_star) for s in faulted)
    after = rig.run(800)
    assert after[-1].state is LoopState.OK
    assert rig.device.health.watchdog_trips >= 1


def test_a_stale_scan_collapses_the_boundary_and_recovers(rig_factory) -> None:
    hand = ForceScript(later([[0.0, 3.0, 0.0, 0.0]]))
    rig = rig_factory("admittance", point_ahead(2.0), hand)
    rig.run(800)
    assert rig.loop.setpoint.state is LoopState.OK
    sps = rig.run(400, publish=False)
    stale = [s for s in sps if s.state is LoopState.STALE_SCAN]
    assert len(stale) >= 190 and all(not np.any(s.v_star) for s in stale)
    assert np.linalg.norm(rig.loop.last.command) < 0.02  # the handle pulled toward centre
    assert rig.loop.counters.stale_events == 1
    rig.run(500)
    assert rig.loop.setpoint.state is LoopState.OK and rig.loop.setpoint.v_star[0] > 0.1


def test_an_exception_in_rendering_ends_in_a_safe_state_and_recovers(
    rig_factory, monkeypatch
) -> None:
    rig = rig_factory("admittance", point_ahead(2.0), ForceScript(later([[0.0, 3.0, 0.0, 0.0]])))
    rig.run(600)
    original = rig.loop.renderer.step
    calls = itertools.count()

    def flaky(*args, **kw):
        if next(calls) < 3:
            raise RuntimeError("boom")
        return original(*args, **kw)

    monkeypatch.setattr(rig.loop.renderer, "step", flaky)
    sps = rig.run(3)
    assert all(s.state is LoopState.EXCEPTION and not np.any(s.v_star) for s in sps)
    rig.run(600)
    assert rig.loop.setpoint.state is LoopState.OK and rig.loop.counters.exceptions == 3


@pytest.mark.parametrize("name,value", [("stiffness", 2500.0), ("damping", 8.0), ("k_s", 0.05)])
def test_live_changes_never_step_the_force_beyond_the_bound(
    rig_factory, name: str, value: float
) -> None:
    boundary = wall_ahead(1.5)
    rig = rig_factory(
        "impedance",
        boundary,
        TargetHand(later([[0.0, 0.06, 0.0, 0.0]]), stiffness_npm=600.0, damping_nspm=8.0),
        centering=0.0,
    )
    rig.run(2500)
    assert rig.loop.last.penetration_m > 1e-3
    renderer = rig.loop.renderer
    previous = np.array(rig.loop.last.command)
    handle, velocity = np.array(rig.loop.last.handle_m), np.array(renderer.velocity.value)
    rig.loop.tunables.set(name, value, rig.loop.mode)
    for _ in range(1000):
        rig.run(1)
        gains = rig.loop.tunables.gains()
        moved = np.array(rig.loop.last.handle_m) - handle
        turned = np.array(renderer.velocity.value) - velocity
        # beyond the slew bound, only what the handle's own motion explains (the spring
        # follows the hand without lag) and the passivity controller's damping
        followed = (gains.stiffness * np.linalg.norm(moved) + gains.damping
                    * np.linalg.norm(turned) + renderer.passivity.counts.damping_nspm
                    * np.linalg.norm(moved) / DT)
        step = float(np.linalg.norm(np.subtract(rig.loop.last.command, previous)))
        assert step <= rig.loop.haptic.force_slew * DT + followed + 1e-12
        previous = np.array(rig.loop.last.command)
        handle, velocity = np.array(rig.loop.last.handle_m), np.array(renderer.velocity.value)
    assert getattr(rig.loop.tunables.gains(), name) == pytest.approx(value)


def test_live_k_s_change_never_steps_the_position_beyond_the_bound(rig_factory) -> None:
    rig = rig_factory("admittance", point_ahead(1.2), ForceScript(later([[0.0, 6.0, 0.0, 0.0]])))
    rig.run(1500)
    bound = rig.loop.haptic.position_slew * DT
    previous = np.array(rig.loop.last.command)
    rig.loop.tunables.set("k_s", 0.05, rig.loop.mode)
    for _ in range(800):
        rig.run(1)
        assert float(np.linalg.norm(np.subtract(rig.loop.last.command, previous))) <= bound + 1e-12
        previous = np.array(rig.loop.last.command)


# --- one source of truth for the math ----------------------------------------------------------


@pytest.mark.parametrize("shape", ["halfspace", "radial"])
@pytest.mark.parametrize("mode", ["admittance", "impedance"])
def test_the_loop_set_point_is_ebsm_modulation_of_the_pilot_command(
    rig_factory, shape: str, mode: str
) -> None:
    params = dataclasses.replace(EBSM, shape=shape)
    boundary = wall_ahead(1.3, params)
    hand = (
        ForceScript(later([[0.0, 5.0, 2.0, 0.0]]))
        if mode == "admittance"
        else TargetHand(later([[0.0, 0.05, 0.02, 0.0]]), stiffness_npm=400.0, damping_nspm=8.0)
    )
    rig = rig_factory(mode, boundary, hand, ebsm=params)
    rig.run(1200)
    for _ in range(300):
        sp = rig.run(1)[0]
        expected = modulate(sp.v_ref, boundary).v_star
        expected[2] = 0.0
        np.testing.assert_allclose(sp.v_star, expected, atol=1e-12)
    assert rig.loop.setpoint.modulated


# --- device limits -------------------------------------------------------------------------


def test_stiffness_and_damping_above_the_spec_are_refused() -> None:
    spec = DeviceParams(preset="falcon").spec
    report = check_limits(HapticParams(mode="impedance", stiffness=3500.0, k_s=0.05), EBSM, spec)
    assert report.errors == (
        "[haptic] stiffness must be <= 3000 N/m (the device's max at 1 kHz), got 3500",
    )
    report = check_limits(HapticParams(mode="impedance", damping=25.0, k_s=0.05), EBSM, spec)
    assert any("damping must be <= 20" in e for e in report.errors)


def test_k_s_v_max_must_fit_the_workspace() -> None:
    spec = DeviceParams(preset="falcon").spec
    report = check_limits(HapticParams(mode="impedance", k_s=0.1), EBSM, spec)
    assert any("k_s must be <= 0.08" in e for e in report.errors)


def test_colgate_passivity_warns_and_strict_mode_refuses() -> None:
    spec = DeviceParams(preset="omega").spec  # physical damping 3 N s/m
    assert passivity_margin(spec, 5000.0, 2.0, 1000.0) == pytest.approx(3.0 - 2.5 - 2.0)
    for passivity in ("off", "observe"):  # "control" has its own bound (test_passivity.py)
        loose = check_limits(HapticParams(mode="impedance", stiffness=5000.0, damping=2.0,
                                          passivity=passivity), EBSM, spec)
        assert not loose.errors and any("Colgate" in w for w in loose.warnings)
        strict = check_limits(
            HapticParams(mode="impedance", stiffness=5000.0, damping=2.0, strict_passivity=True,
                         passivity=passivity),
            EBSM,
            spec,
        )
        assert any("Colgate" in e for e in strict.errors)
        fine = check_limits(HapticParams(mode="impedance", stiffness=1000.0, damping=1.0,
                                         passivity=passivity), EBSM, spec)
        assert not any("Colgate" in w for w in (*fine.warnings, *fine.errors))


def test_admittance_renderer_never_exceeds_the_workspace() -> None:
    spec = DeviceParams().spec
    r = AdmittanceRenderer(HapticParams(centering=0.0), spec)
    r.reset(np.zeros(3))
    r.engage.gain = 1.0
    for _ in range(3000):
        out = r.step(
            np.zeros(3), np.array([20.0, 0.0, 0.0]), Boundary.free(EBSM), Gains(0.2, 1000.0, 2.0)
        )
    assert np.linalg.norm(r.xi) <= spec.workspace_radius_m + 1e-12
    assert math.isfinite(float(np.linalg.norm(out.command)))
