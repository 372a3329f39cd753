"""The joint device (issue 28): forces to motor torques by J^T through gear and directions,
positions to motor angles by the inverse kinematics, the state by the forward kinematics, the
calibration offsets, RTR polling, the derived spec, the bus budget and ``haptic config check``,
and the device benchmark's structure."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from bench.harness import run_benchmarks
from firmware_iface import odrive
from firmware_iface.can_protocol import Mode, Status
from firmware_iface.joint_config import (
    bus_budget,
    bus_problem,
    can_frame_bits,
    fd_frame_s,
    joint_device_from_params,
)
from firmware_iface.joints import (
    ForceReading,
    ForceSensor,
    JointMap,
    SensorFault,
    load_offsets,
)
from firmware_iface.memory_link import MemoryLink
from firmware_iface.odrive import Cmd
from firmware_iface.params import DeviceParams
from haptic.cli import main
from kinematics.direct import DirectGeometry, DirectLinkage
from kinematics.workspace import derive
from sim_device.emulator import LockstepJoystick, lockstep_rig
from sim_device.hand import TargetHand

_CHANNELS = itertools.count()
DT = 1e-3


class Run:
    """A joint device and the ODrive double in lockstep; the frames the master sends."""

    def __init__(self, params: DeviceParams, hand: TargetHand | None = None) -> None:
        self.now = [0.0]
        self.double, self.device = lockstep_rig(f"joint-{next(_CHANNELS)}", params,
                                                lambda: self.now[0], hand=hand)
        self.sent: list[tuple[int, bytes]] = []
        self.device._on_frame = lambda i, d, rx: None if rx else self.sent.append((i, d))

    def ticks(self, n: int, mode: Mode, values: tuple[float, float, float]) -> None:
        for _ in range(n):
            self.double.tick(DT)
            self.now[0] += DT
            self.device.poll(self.now[0])
            self.device.send(mode if self.device.ok else Mode.IDLE, values)

    def last(self, node: int, cmd: int) -> tuple:
        data = next(d for i, d in reversed(self.sent) if i == odrive.frame_id(node, cmd))
        return odrive.decode("0.6", cmd, data)

    def close(self) -> None:
        self.device.close()
        self.double.close()


def test_joint_map_round_trips_angles_and_torques() -> None:
    m = JointMap(np.array([1.0, -1.0, 1.0]), 4.0, np.array([0.1, -0.2, 0.0]))
    motor = np.array([1.0, 2.0, -3.0])
    assert m.motor_rad(m.joint_rad(motor)) == pytest.approx(motor)
    assert m.joint_rad(motor) == pytest.approx([0.25 - 0.1, -0.5 + 0.2, -0.75])
    tau = np.array([0.4, 0.8, -1.2])
    assert m.joint_torque(m.motor_torque(tau)) == pytest.approx(tau)
    assert m.motor_torque(tau) == pytest.approx([0.1, -0.2, -0.3])  # gear 4, joint 1 reversed


def test_a_force_is_the_motor_torques_of_j_transpose_through_gear_and_directions() -> None:
    params = DeviceParams(protocol="odrive", gear_ratio=2.0, joint_signs=[1, -1, 1],
                          direct_radius=0.02, motor_torque_limit=1.0)
    run = Run(params)
    try:
        run.ticks(50, Mode.FORCE, (1.0, 2.0, -0.5))
        got = [run.last(n, Cmd.SET_INPUT_TORQUE)[0] for n in (0, 1, 2)]
        # tau_joint = r f = (0.02, 0.04, -0.01) N m; motor = sign tau / gear
        assert got == pytest.approx([0.01, -0.02, -0.005], rel=1e-6)
        assert all(a.armed for a in run.double.firmware.axes)
    finally:
        run.close()


def test_a_force_beyond_a_motors_limit_is_scaled_down_keeping_its_direction() -> None:
    params = DeviceParams(protocol="odrive", motor_torque_limit=0.06)
    run = Run(params)
    try:
        run.ticks(50, Mode.FORCE, (8.0, 2.0, 0.0))  # 0.12 and 0.03 N m: twice the limit
        got = [run.last(n, Cmd.SET_INPUT_TORQUE)[0] for n in (0, 1, 2)]
        assert got == pytest.approx([0.06, 0.015, 0.0], rel=1e-6)
    finally:
        run.close()


def test_the_state_is_the_forward_kinematics_of_the_encoders_with_the_offsets(
        tmp_path: Path) -> None:
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"offsets_rad": [0.5, 0.0, -0.25]}))
    params = DeviceParams(protocol="odrive", calibration=str(cal), joint_signs=[1, 1, -1])
    run = Run(params)
    try:
        run.double.firmware.physics.q_rad = (0.5, 1.0, -0.25)  # joint angles
        run.ticks(3, Mode.IDLE, (0.0, 0.0, 0.0))
        x = run.device.state.position_m
        # q_measured = q - offset = (0, 1, 0): x = 15 mm per rad along y only (z sags under
        # gravity by tens of micrometres in the 3 ms)
        assert x[:2] == pytest.approx((0.0, 0.015), abs=0.015 * 2 * math.pi / 16384)
        assert x[2] == pytest.approx(0.0, abs=1e-4)
    finally:
        run.close()


def test_a_position_command_goes_through_the_inverse_kinematics_and_the_axes_hold_it() -> None:
    run = Run(DeviceParams(protocol="odrive"))
    try:
        target = (0.02, -0.01, 0.005)
        run.ticks(400, Mode.POSITION, target)
        turns = [run.last(n, Cmd.SET_INPUT_POS)[0] for n in (0, 1, 2)]
        assert turns == pytest.approx([x / 0.015 / (2 * math.pi) for x in target], rel=1e-5)
        modes = [run.double.firmware.axes[i].control_mode for i in range(3)]
        assert modes == [odrive.ControlMode.POSITION_CONTROL] * 3
        assert run.device.state.position_m == pytest.approx(target, abs=2e-4)
    finally:
        run.close()


def test_encoders_asked_by_rtr_every_tick_give_the_state() -> None:
    hand = TargetHand([[0.0, 0.01, 0.0, 0.0]])
    run = Run(DeviceParams(protocol="odrive", odrive_encoder_ms=0.0), hand)
    try:
        run.ticks(300, Mode.FORCE, (0.0, 0.0, 0.0))
        assert run.device.ok and run.device.health.states >= 290
        assert run.device.state.position_m[0] == pytest.approx(0.01, abs=1e-3)
        assert run.double.firmware.frames_sent > 0
    finally:
        run.close()


def test_idle_disarms_the_axes_and_close_leaves_them_idle() -> None:
    run = Run(DeviceParams(protocol="odrive"))
    try:
        run.ticks(30, Mode.FORCE, (0.0, 0.0, 0.0))
        assert run.double.firmware.engaged
        run.ticks(5, Mode.IDLE, (0.0, 0.0, 0.0))
        assert not any(a.armed for a in run.double.firmware.axes)
        run.ticks(30, Mode.FORCE, (0.0, 0.0, 0.0))
        assert run.double.firmware.engaged
    finally:
        run.device.close()
        run.double.tick(DT)
        assert not any(a.armed for a in run.double.firmware.axes)
        run.double.close()


class ScriptedSensor(ForceSensor):
    """A force sensor double of the interface a real one (Net F/T) implements: a new reading
    each poll, healthy until ``fail_after`` polls, then silent."""

    def __init__(self, force_n: tuple[float, float, float], fail_after: int) -> None:
        self._force = force_n
        self.fail_after = fail_after
        self.polls = 0
        self.opened = self.closed = False
        self._reading: ForceReading | None = None

    def open(self) -> None:
        self.opened = True

    def close(self) -> None:
        self.closed = True

    def bias(self) -> None:
        pass

    def poll(self, now_s: float) -> ForceReading | None:
        self.polls += 1
        if self.polls <= self.fail_after:
            self._reading = ForceReading(self._force, (0.0, 0.0, 0.0), SensorFault(0), 0,
                                         self.polls, now_s)
        return self._reading

    @property
    def fault(self) -> SensorFault:
        return SensorFault(0) if self.polls <= self.fail_after else SensorFault.SILENT

    def report(self) -> dict:
        return {"polls": self.polls}


def test_a_force_sensor_plugs_in_its_force_its_faults_and_the_dual_kind() -> None:
    channel = f"sensor-{next(_CHANNELS)}"
    params = DeviceParams(protocol="odrive")
    now = [0.0]
    double = LockstepJoystick(channel, params)
    sensor = ScriptedSensor((1.5, -0.5, 0.25), fail_after=100)
    device = joint_device_from_params(params, lambda: MemoryLink(channel), lambda: now[0],
                                      sensor=sensor)
    assert device.spec.kind == "dual"
    double.open()
    device.open()
    try:
        oks = []
        for _ in range(150):
            double.tick(DT)
            now[0] += DT
            state = device.poll(now[0])
            device.send(Mode.POSITION if device.ok else Mode.IDLE, (0.0, 0.0, 0.0))
            oks.append(device.ok)
        assert sensor.opened and oks[50] and not oks[-1]
        assert state.force_n == (1.5, -0.5, 0.25)
        assert state.status & Status.ADMITTANCE and state.status & Status.FAULT
        assert device.health.fault_reason == "force sensor: <SensorFault.SILENT: 1>"
        assert device.report()["sensor"] == {"polls": 150}
    finally:
        device.close()
        double.close()
    assert sensor.closed


def test_the_offsets_file_is_checked() -> None:
    with pytest.raises(ValueError, match="does not exist"):
        load_offsets("/nonexistent/cal.json")


@pytest.mark.parametrize("text", ["{", '{"offsets": [1, 2, 3]}', '{"offsets_rad": [1, 2]}',
                                  '{"offsets_rad": "x"}', '{"offsets_rad": [1, 2, NaN]}'])
def test_a_bad_offsets_file_is_one_line(text: str, tmp_path: Path) -> None:
    p = tmp_path / "cal.json"
    p.write_text(text)
    with pytest.raises(ValueError) as info:
        load_offsets(str(p))
    assert "\n" not in str(info.value) and "[device] calibration" in str(info.value)


def test_the_derived_spec_comes_from_the_torque_limits_and_the_jacobian() -> None:
    linkage = DirectLinkage(DirectGeometry((0.01, 0.02, 0.015), ((-4.0, 4.0),) * 3,
                                           centre_rad=(0.0, 0.0, 0.0)))
    w = derive(linkage, (0.2, 0.2, 0.2), 0.001)
    assert w.radius_m == pytest.approx(0.01 * (4.0 - 0.02), abs=1e-5)  # the shortest axis
    assert w.peak_force_n == pytest.approx(0.2 / 0.02)
    assert w.physical_damping_nspm == pytest.approx(0.001 / 0.02**2)
    spec = DeviceParams(protocol="odrive", gear_ratio=3.0).spec
    assert spec.kind == "impedance"
    assert spec.max_force_n == pytest.approx(3 * 0.18 / 0.015)
    assert spec.workspace_radius_m == pytest.approx(0.015 * (5.0 - 0.02), abs=1e-5)
    # the joint damping seen through the gear: b / r^2 (the default 0.001125 N m s/rad)
    assert spec.physical_damping_nspm == pytest.approx(0.001125 / 0.015**2)
    assert spec.max_stiffness_npm == pytest.approx(2 * 5.0 * 1000.0)
    assert DeviceParams(protocol="odrive", max_force=5.0).spec.max_force_n == 5.0


def test_a_can_frame_is_135_bits_at_worst_and_the_budget_adds_up() -> None:
    assert can_frame_bits(8) == 135 and can_frame_bits(0, remote=True) == 55
    b = bus_budget(DeviceParams(protocol="odrive"), 1000.0)
    assert b.frames_per_s == {"command": 3000.0, "encoder": 3000.0, "rtr": 0.0,
                              "heartbeat": 600.0, "torque": 60.0}
    assert b.bits_per_s == pytest.approx(6660 * 135)
    assert b.max_rate_hz == pytest.approx((1e6 - 660 * 135) / (6 * 135))


@pytest.mark.parametrize(("bitrate", "rate", "fits"), [
    (1_000_000, 1000.0, True), (500_000, 1000.0, False), (500_000, 500.0, True),
    (250_000, 500.0, False), (250_000, 180.0, True)])
def test_the_bus_budget_refuses_what_the_bus_cannot_carry(bitrate: int, rate: float,
                                                          fits: bool) -> None:
    p = DeviceParams(protocol="odrive", bitrate=bitrate, odrive_encoder_ms=1000.0 / rate)
    error, _ = bus_problem(p, rate)
    assert (error is None) == fits
    if not fits:
        fit = math.floor(bus_budget(p, rate).max_rate_hz)
        assert f"lower [haptic] rate_hz to {fit} Hz" in error
        assert bus_problem(dataclass_replace(p, odrive_encoder_ms=1000.0 / fit), fit)[0] is None


def dataclass_replace(p: DeviceParams, **kw: object) -> DeviceParams:
    import dataclasses

    return dataclasses.replace(p, **kw)


def _check(tmp_path: Path, text: str, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    f = tmp_path / "c.toml"
    f.write_text(text)
    rc = main(["config", "check", str(f)])
    out = capsys.readouterr()
    return rc, out.out + out.err


def test_config_check_shows_what_it_derived_and_refuses_a_bus_that_cannot_carry_the_loop(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = '[haptic]\nmode = "impedance"\n[device]\nprotocol = "odrive"\n'
    rc, out = _check(tmp_path, base, capsys)
    assert rc == 0 and "workspace radius 74.7 mm" in out and "peak force 12 N" in out
    assert "90% of 1000000 bit/s at 1000 Hz" in out
    rc, out = _check(tmp_path, base + "bitrate = 250000\n", capsys)
    assert rc == 2 and "the bus cannot carry them; lower [haptic] rate_hz to 198 Hz" in out
    rc, out = _check(tmp_path, base.replace('"impedance"\n', '"impedance"\nk_s = 0.2\n'), capsys)
    assert rc == 2 and "k_s v_max fits the 0.0746953 m workspace" in out
    rc, out = _check(tmp_path, base + "joint_signs = [1, 2, 1]\n", capsys)
    assert rc == 2 and "joint_signs must each be 1 or -1" in out


def test_config_check_derives_the_delta_from_its_motors_and_refuses_what_does_not_fit(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    example = (Path(__file__).resolve().parents[1] / "examples" / "devices"
               / "odrive-delta.toml").read_text()
    rc, out = _check(tmp_path, example, capsys)
    assert rc == 0 and "falcon-like linkage: workspace radius 50.7 mm" in out
    assert "peak force 8.05 N" in out and "rated stiffness 1016 N/m" in out
    rc, out = _check(tmp_path, example.replace('mode = "impedance"',
                                               'mode = "impedance"\nk_s = 0.11'), capsys)
    assert rc == 2 and "k_s v_max fits the 0.0506" in out
    rc, out = _check(tmp_path, example.replace("gravity_compensation = false",
                                               "gravity_compensation = true"), capsys)
    assert rc == 0 and "peak force 7.3 N" in out and "(less gravity compensation)" in out
    rc, out = _check(tmp_path, example + "delta_overrides = {arm_mm = 60}\n", capsys)
    assert rc == 2 and "[device] delta_overrides arm_mm is not a delta geometry field" in out
    rc, out = _check(tmp_path, example + "delta_overrides = {arm_m = -0.06}\n", capsys)
    assert rc == 2 and "delta arm_m must be > 0" in out and out.strip().count("\n") == 0
    longer = example + "delta_overrides = {arm_m = 0.07}\n"  # less damping at the handle
    rc, out = _check(tmp_path, longer, capsys)
    assert rc == 2 and "[haptic] stiffness must be <= 783.328 N/m" in out
    rc, out = _check(tmp_path, longer.replace('mode = "impedance"',
                                              'mode = "impedance"\nstiffness = 700.0'), capsys)
    assert rc == 0 and "falcon-like (overridden) linkage" in out


def test_the_example_device_configs_check(capsys: pytest.CaptureFixture[str]) -> None:
    root = Path(__file__).resolve().parents[1] / "examples" / "devices"
    files = sorted(root.glob("*.toml"))
    assert files
    for f in files:
        assert main(["config", "check", str(f)]) == 0, capsys.readouterr().err


def test_the_device_benchmark_times_each_stack_and_tables_the_bus() -> None:
    pytest.importorskip("moteus")
    r = json.loads(json.dumps(run_benchmarks(quick=True, only=["device"], tiny=True)["device"],
                              allow_nan=False))
    assert set(r["stacks"]) == {
        "ours/memory", "ours/virtual", "odrive-delta/memory", "odrive-delta/virtual",
        "moteus-delta/memory", "moteus-delta/virtual", "moteus-delta/memory/library-frames",
        "odrive-delta-netft/memory"}
    for name, s in r["stacks"].items():
        assert s["ok_at_end"] and s["frames_bad"] == 0, name
        assert s["frames_per_tick"] >= (2.0 if name.startswith("ours") else 6.0), name
    assert r["stacks"]["odrive-delta-netft/memory"]["sensor_records_per_tick"] > 6.0  # 7 kHz
    for name, s in r["realtime"].items():
        assert s["frames_bad"] == 0 and s["rx_frames_per_s"] > 0, name
    loads = {(b["protocol"], b["bitrate"], b["rate_hz"], b["encoder"]): b for b in r["bus"]}
    odrive = loads[("odrive", 1_000_000, 1000.0, "cyclic")]
    assert odrive["load"] == pytest.approx(6660 * 135 / 1e6)
    assert loads[("odrive", 500_000, 1000.0, "cyclic")]["load"] > 1.0
    moteus = next(b for b in r["bus"] if b["protocol"] == "moteus" and b["rate_hz"] == 1000.0
                  and b["data_bitrate"] == 5_000_000)
    # three 48-byte commands and three 24-byte replies a tick, at 1 and 5 Mbit/s
    assert moteus["load"] == pytest.approx(1000 * 3 * (fd_frame_s(48, 1e6, 5e6)
                                                       + fd_frame_s(24, 1e6, 5e6)))
    assert 0.5 < moteus["load"] < 1.0
    assert r["kinematics_us"]["delta"]["forward_jacobian"]["p50"] > 0


def test_a_can_fd_frame_takes_its_arbitration_and_data_phases() -> None:
    """An 8-byte FD frame: 56 bits at the arbitration rate, 5 + 64 + 17 stuff + 4 + 17 + 6 + 1
    at the data rate; at 1 Mbit/s both it is the classic frame's order of magnitude."""
    assert fd_frame_s(8, 1e6, 1e6) == pytest.approx((56 + 114) / 1e6)
    assert fd_frame_s(48, 1e6, 5e6) == pytest.approx(56 / 1e6 + 519 / 5e6)


@pytest.mark.parametrize("compensate", [True, False])
def test_gravity_compensation_holds_the_delta_still_where_it_would_fall(compensate: bool) -> None:
    """The falcon-like delta under gravity ([joystick] gravity) with the motors commanded no
    force: with compensation the joints hold the links' weight (the handle stays within 0.5
    mm), without it the handle falls."""
    from haptic.config import load as load_config
    from sim_device.params import JoystickParams

    root = Path(__file__).resolve().parents[1]
    params = dataclass_replace(load_config(root / "examples" / "devices" /
                                             "odrive-delta.toml").device_params,
                                 gravity_compensation=compensate, master_watchdog_ms=50.0)
    channel = f"gravity-{next(_CHANNELS)}"
    double = LockstepJoystick(channel, params, joystick=JoystickParams(gravity=9.80665))
    now = [0.0]
    device = joint_device_from_params(params, lambda: MemoryLink(channel), lambda: now[0])
    double.open()
    device.open()
    try:
        for _ in range(500):
            double.tick(DT)
            now[0] += DT
            device.poll(now[0])
            device.send(Mode.FORCE if device.ok else Mode.IDLE, (0.0, 0.0, 0.0))
        drop = float(np.linalg.norm(double.firmware.physics.position_m))
        assert device.ok and double.firmware.engaged
        if compensate:
            assert drop < 5e-4
            assert device.state.position_m == pytest.approx(double.firmware.physics.position_m,
                                                            abs=1e-4)
        else:
            assert drop > 0.01  # down to the arms' stops
    finally:
        device.close()
        double.close()
