"""``haptic device calibrate`` (issue 28) against the ODrive and moteus doubles of the
falcon-like delta whose encoders read from where the arms were at power-up: it checks each
motor's direction against its encoder, homes the arms on their stops, checks the kinematics at
the workspace centre and writes offsets with which the joint device's forward kinematics is the
handle's true position; an encoder counting the wrong way or a missing file name stops it in
one line."""

from __future__ import annotations

import dataclasses
import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from firmware_iface.can_protocol import Mode
from firmware_iface.memory_link import MemoryLink
from firmware_iface.params import DeviceParams
from firmware_iface.transports import device_from_params
from haptic.calibrate import Calibrator, write_offsets
from haptic.cli import main
from haptic.config import load
from sim_device.emulator import LockstepJoystick

ROOT = Path(__file__).resolve().parents[1]
DT = 1e-3
_CHANNELS = itertools.count()
ODRIVE = load(ROOT / "examples" / "devices" / "odrive-delta.toml").device_params
MOTEUS = load(ROOT / "examples" / "devices" / "moteus-delta.toml").device_params
POWER_UP_RAD = (0.31, 0.74, 0.12)
"""Where the arms rest at power-up (the encoders' zero): each joint's offset differs."""


class Bench:
    """The double (``physical`` params, its encoders zeroed at ``POWER_UP_RAD``) and a joint
    device of ``params`` on one memory wire, in lockstep."""

    def __init__(self, params: DeviceParams, physical: DeviceParams | None = None) -> None:
        channel = f"calibrate-{next(_CHANNELS)}"
        self.now = [0.0]
        self.host = LockstepJoystick(channel, physical or params, encoder_origin="power_up")
        mech = self.host.firmware.physics
        mech.q_rad = POWER_UP_RAD
        mech.origin_rad = np.array(POWER_UP_RAD)
        self.host.open()
        self.params = params
        self.device = device_from_params(dataclasses.replace(params, master_watchdog_ms=50.0),
                                         lambda: self.now[0], lambda: MemoryLink(channel))
        self.device.open()

    def calibrate(self, limit_s: float = 10.0) -> Calibrator:
        cal = Calibrator(self.device, self.params.motor_torque_limit * self.params.gear_ratio)
        while self.now[0] < limit_s:
            self.host.tick(DT)
            self.now[0] += DT
            self.device.poll(self.now[0])
            if cal.tick(self.now[0]):
                return cal
        raise AssertionError(f"calibration still in {cal.found.phase} after {limit_s} s")

    def close(self) -> None:
        self.device.close()
        self.host.close()


@pytest.mark.parametrize("params", [ODRIVE, MOTEUS], ids=["odrive", "moteus"])
def test_the_offsets_it_writes_put_the_kinematics_on_the_true_handle(
        params: DeviceParams, tmp_path: Path) -> None:
    if params.protocol == "moteus":
        pytest.importorskip("moteus")
    bench = Bench(params)
    try:
        cal = bench.calibrate()
        found = cal.found
        assert found.ok, found.reason
        assert all(d > 0.02 for d in found.directions)
        # the encoders' zero was at POWER_UP_RAD: that is the offset of each joint
        assert found.offsets_rad == pytest.approx([-q for q in POWER_UP_RAD], abs=0.01)
        mech = bench.host.firmware.physics
        assert mech.position_m == pytest.approx((0.0, 0.0, 0.0), abs=0.002)  # at the centre
        path = tmp_path / "offsets.json"
        write_offsets(str(path), found)
    finally:
        bench.close()
    assert json.loads(path.read_text())["offsets_rad"] == found.offsets_rad
    calibrated = Bench(dataclasses.replace(params, calibration=str(path)))
    try:
        for _ in range(300):  # the pilot pulls the handle about; the device follows it
            calibrated.host.firmware.physics.physics.q_rad = tuple(
                q + 0.001 for q in calibrated.host.firmware.physics.q_rad)
            calibrated.host.tick(DT)
            calibrated.now[0] += DT
            calibrated.device.poll(calibrated.now[0])
            calibrated.device.send(Mode.IDLE, (0.0, 0.0, 0.0))
        true = calibrated.host.firmware.physics.position_m
        assert np.linalg.norm(true) > 0.005
        assert calibrated.device.state.position_m == pytest.approx(true, abs=2e-4)
        assert calibrated.device.ok
    finally:
        calibrated.close()


def test_an_encoder_counting_against_its_motor_stops_the_calibration_naming_its_joint() -> None:
    bench = Bench(ODRIVE)
    bench.host.firmware.physics.encoder_signs = np.array([1.0, -1.0, 1.0])
    try:
        found = bench.calibrate().found
    finally:
        bench.close()
    assert not found.ok and found.phase == "failed"
    assert found.reason.startswith("joint 2's reading fell under a positive torque")
    assert not found.offsets_rad and len(found.directions) == 2


def test_the_command_refuses_a_config_without_a_file_to_write(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "d.toml"
    cfg.write_text((ROOT / "examples" / "devices" / "odrive-delta.toml").read_text())
    assert main(["device", "calibrate", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "[device] calibration must name the file" in err and err.count("\n") == 1


def test_the_command_calibrates_the_simulated_device_and_writes_the_file(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    offsets = tmp_path / "offsets.json"
    cfg = tmp_path / "d.toml"
    cfg.write_text((ROOT / "examples" / "devices" / "odrive-delta.toml").read_text()
                   + f'calibration = "{offsets}"\nmaster_watchdog_ms = 50.0\n')
    assert main(["device", "calibrate", "--config", str(cfg), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] and report["written"] == str(offsets)
    # the simulated encoders are absolute at the workspace's joint zero: no offsets
    assert json.loads(offsets.read_text())["offsets_rad"] == pytest.approx([0, 0, 0], abs=0.01)
