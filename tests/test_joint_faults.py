"""Faults of a joystick built from ODrive axes (issue 28): each fault injected in the ODrive
double ends in forces off (every motor's torque zero) and a zero set point within 10 ms of
simulated time, and recovers by itself through the safe engage.

The loop, the joint device and the double run in lockstep on one simulated clock (so "within
10 ms" is simulated time, deterministic); the cross-process runs at the end put the double in
``haptic device emulate --transport slcan`` behind python-can's slcan, as on real hardware.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import itertools
import json
import math
import select
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import numpy as np
import pytest
from test_emulator import STOP_S, emulator, stop_cleanly

from ebsm.boundary import Boundary
from ebsm.params import EbsmParams
from firmware_iface.can_link import CAN_ERR_BUSOFF, CanLink
from firmware_iface.can_protocol import Mode
from firmware_iface.joint_config import joint_device_from_params
from firmware_iface.joint_device import JointDevice
from firmware_iface.params import DeviceParams
from haptic.cli import main
from haptic.config import load
from haptic.loop import BoundaryMailbox, HapticLoop, LoopState
from haptic.params import HapticParams
from sim_device.emulator import lockstep_rig
from sim_device.hand import ScriptedPilot, TargetHand
from sim_device.params import FaultParams

ROOT = Path(__file__).resolve().parents[1]
DT = 1e-3
FAULT_AT_S = 1.0
WITHIN_TICKS = 10
_CHANNELS = itertools.count()
HAND = TargetHand([[0.0, 0.02, 0.0, 0.0], [FAULT_AT_S + 0.1, 0.0, 0.0, 0.0],
                   [FAULT_AT_S + 0.6, 0.02, 0.0, 0.0]])
"""The pilot pulls the handle forward (to 14 mm against the 80 N/m centering spring: 0.14
m/s), brings it back to the centre after the fault (the safe engage waits for a handle that
asks for no force) and pulls again."""


class Rig:
    """The loop (impedance, or ``mode``) on the joint device of ``params`` (the ODrive double
    of ``firmware`` by default) in lockstep."""

    def __init__(self, faults: FaultParams, firmware: str = "0.6",
                 params: DeviceParams | None = None, mode: str = "impedance") -> None:
        params = params or DeviceParams(protocol="odrive", odrive_firmware=firmware,
                                        joint_rearm_s=0.1)
        self.now = [0.0]
        hand = copy.deepcopy(HAND)  # in admittance the pilot lets the loop tare first
        self.double, self.device = lockstep_rig(
            f"jointfault-{next(_CHANNELS)}", params, lambda: self.now[0], faults,
            ScriptedPilot(hand) if mode == "admittance" else hand)
        self.firmware = self.double.firmware
        self.mailbox = BoundaryMailbox()
        self.ebsm = EbsmParams()
        self.loop = HapticLoop(HapticParams(mode=mode, engage_ramp_s=0.05), self.ebsm,
                               self.device, self.mailbox, dims=2, clock=lambda: self.now[0])
        self.sent = Mode.IDLE
        send = self.device.send

        def recording_send(mode: Mode, values: tuple[float, float, float]) -> bool:
            self.sent = mode
            return send(mode, values)

        self.device.send = recording_send

    def run(self, seconds: float, master: bool = True) -> list[tuple]:
        """Tick ``seconds``; per tick (time, loop state, |v*|, largest motor torque, the mode
        the master commanded)."""
        out = []
        for _ in range(round(seconds / DT)):
            self.now[0] += DT
            self.mailbox.publish(Boundary.free(self.ebsm), self.now[0])
            self.double.tick(DT)
            self._sensor_records_arrive()
            if master:
                sp = self.loop.tick(self.now[0])
                speed = float(np.linalg.norm(sp.v_star))
                state = sp.state
            else:
                speed, state = math.nan, self.loop.state
            torque = float(np.max(np.abs(self.firmware.physics.motor_torque_nm)))
            out.append((self.now[0], state, speed, torque, self.sent))
        return out

    def _sensor_records_arrive(self) -> None:
        """Wait for the records the simulated Net F/T box just sent over loopback UDP."""
        box = getattr(self.firmware.physics, "box", None)
        sensor = self.device.sensor
        if box is not None and sensor is not None and box.records_sent != self._sent:
            self._sent = box.records_sent
            select.select([sensor.fileno()], [], [], 1.0)

    _sent = 0

    def close(self) -> None:
        self.device.close()
        self.double.close()


@contextlib.contextmanager
def rig(faults: FaultParams, firmware: str = "0.6", params: DeviceParams | None = None,
        mode: str = "impedance") -> Iterator[Rig]:
    r = Rig(faults, firmware, params, mode)
    try:
        yield r
    finally:
        r.close()


def _flying(rows: list) -> bool:
    _, state, speed, _, _ = rows[-1]
    return state is LoopState.OK and speed > 0.1


def _first(rows: list, start_s: float, ticks: int, what: str,
           cond: Callable[[tuple], bool]) -> int:
    """The tick (from ``start_s``) at which ``cond(row)`` first holds; fails beyond ``ticks``."""
    for k, row in enumerate(r for r in rows if r[0] > start_s - 1e-9):
        if cond(row):
            assert k <= ticks, f"{what} only {k} ms after the fault"
            return k
    raise AssertionError(f"never {what} after the fault")


def _safe_within(rows: list, start_s: float, ticks: int, torque_ticks: int | None = None) -> int:
    """The tick (from ``start_s``) at which our side is safe: a fault state, a zero set point
    and forces off commanded (IDLE), within ``ticks``; and every motor's torque zero within
    ``torque_ticks`` (default ``ticks``)."""
    k = _first(rows, start_s, ticks, "safe", lambda r: (
        r[1] is not LoopState.OK and r[2] == 0.0 and r[4] is Mode.IDLE))
    _first(rows, start_s, ticks if torque_ticks is None else torque_ticks, "without torque",
           lambda r: r[3] == 0.0)
    return k


def _recovers(r: Rig, seconds: float = 3.0) -> None:
    """The loop flies again (rendering, a set point above 0.1 m/s) within ``seconds``."""
    rows: list = []
    while len(rows) * DT < seconds:
        rows += r.run(0.1)
        if _flying(rows):
            return
    assert any(row[1] is LoopState.OK for row in rows), "never recovered"
    raise AssertionError(f"not flying again within {seconds} s: {rows[-1]}")


WATCHDOG_TICKS = round(DeviceParams().watchdog_ms) + 2
FAULTS = {  # the fault, and the ticks until no motor gives torque
    "motor error": (FaultParams(motor_error_at=FAULT_AT_S), WITHIN_TICKS),
    "encoder error": (FaultParams(encoder_error_at=FAULT_AT_S, encoder_error_s=0.2),
                      WITHIN_TICKS),
    # nothing passes: the axes' own watchdog ends their torque ([device] watchdog_ms)
    "bus-off": (FaultParams(bus_off_at=FAULT_AT_S, bus_off_s=0.2), WATCHDOG_TICKS),
    "silent controllers": (FaultParams(stall_at=FAULT_AT_S, stall_s=0.2), WATCHDOG_TICKS),
}


@pytest.mark.parametrize("firmware", ["0.6", "0.5"])
@pytest.mark.parametrize("fault", list(FAULTS))
def test_a_fault_ends_in_forces_off_and_a_zero_set_point_within_10_ms_and_recovers(
        fault: str, firmware: str) -> None:
    faults, torque_ticks = FAULTS[fault]
    with rig(faults, firmware) as r:
        before = r.run(FAULT_AT_S - 0.01)
        assert _flying(before) and before[-1][3] > 0.0  # engaged, rendering, flying
        rows = r.run(0.3)
        _safe_within(rows, FAULT_AT_S, WITHIN_TICKS, torque_ticks)
        _recovers(r)
        assert r.device.health.faults >= 1


@pytest.mark.parametrize("firmware", ["0.6", "0.5"])
def test_a_lost_heartbeat_alone_ends_in_forces_off_within_10_ms_and_recovers(
        firmware: str) -> None:
    """Only the third axis's heartbeats stop (its estimates flow on): lost after 1.5 of its 5 ms
    periods, counted on its own estimates as well as the clock, so within 10 ms."""
    with rig(FaultParams(heartbeat_stop_at=FAULT_AT_S, heartbeat_stop_s=0.2), firmware) as r:
        assert _flying(r.run(FAULT_AT_S - 0.01))
        rows = r.run(0.3)
        k = _safe_within(rows, FAULT_AT_S, WITHIN_TICKS)
        assert k >= round(r.device.bus.heartbeat_timeout_s / DT) - 5  # not before its time
        assert r.device.bus.counts["heartbeat_losses"] == 1
        _recovers(r)
        assert r.device.bus.counts["heartbeat_losses"] == 1


MOTEUS = DeviceParams(protocol="moteus", joint_ids=[1, 2, 3], joint_rearm_s=0.1)
MOTEUS_FAULTS = {  # the fault, and the ticks until no motor gives torque
    "motor error": (FaultParams(motor_error_at=FAULT_AT_S), WITHIN_TICKS),
    "encoder error": (FaultParams(encoder_error_at=FAULT_AT_S, encoder_error_s=0.2),
                      WITHIN_TICKS),
    # moteus has no heartbeat: a controller that stops answering is its loss; it hears
    # nothing either, so its own command timeout ends its torque ([device] watchdog_ms)
    "lost controller": (FaultParams(heartbeat_stop_at=FAULT_AT_S, heartbeat_stop_s=0.2),
                        WATCHDOG_TICKS),
    "bus-off": (FaultParams(bus_off_at=FAULT_AT_S, bus_off_s=0.2), WATCHDOG_TICKS),
    "silent controllers": (FaultParams(stall_at=FAULT_AT_S, stall_s=0.2), WATCHDOG_TICKS),
}


@pytest.mark.parametrize("fault", list(MOTEUS_FAULTS))
def test_a_moteus_fault_ends_in_forces_off_and_a_zero_set_point_within_10_ms_and_recovers(
        fault: str) -> None:
    pytest.importorskip("moteus")
    faults, torque_ticks = MOTEUS_FAULTS[fault]
    with rig(faults, params=MOTEUS) as r:
        before = r.run(FAULT_AT_S - 0.01)
        assert _flying(before) and before[-1][3] > 0.0
        rows = r.run(0.3)
        _safe_within(rows, FAULT_AT_S, WITHIN_TICKS, torque_ticks)
        _recovers(r)
        assert r.device.health.faults >= 1


NETFT = load(ROOT / "examples" / "devices" / "odrive-delta-netft.toml").device_params
SENSOR_FAULTS = {
    "sensor silence": FaultParams(sensor_stall_at=FAULT_AT_S, sensor_stall_s=0.2),
    "sensor status error": FaultParams(sensor_status_at=FAULT_AT_S, sensor_status_s=0.2),
    "sensor saturated": FaultParams(sensor_saturate_at=FAULT_AT_S, sensor_saturate_s=0.05),
}


@pytest.mark.parametrize("fault", list(SENSOR_FAULTS))
def test_a_force_sensor_fault_in_admittance_ends_in_forces_off_within_10_ms_and_recovers(
        fault: str) -> None:
    """ODrive axes on the falcon-like delta with the Net F/T (the shipped example), the loop in
    admittance commanding the arms' angles through the inverse kinematics."""
    params = dataclasses.replace(NETFT, joint_rearm_s=0.1)
    with rig(SENSOR_FAULTS[fault], params=params, mode="admittance") as r:
        before = r.run(FAULT_AT_S - 0.01)
        assert _flying(before) and before[-1][4] is Mode.POSITION
        rows = r.run(0.3)
        _safe_within(rows, FAULT_AT_S, WITHIN_TICKS)
        assert "force sensor" in r.device.health.fault_reason or r.device.ok
        _recovers(r)
        assert r.device.health.faults >= 1 and r.device.sensor.health.records > 1000


def test_the_double_idles_its_motors_when_our_commands_stop_and_the_loop_engages_again() -> None:
    with rig(FaultParams()) as r:
        assert _flying(r.run(FAULT_AT_S))
        watchdog_s = DeviceParams().watchdog_ms / 1000.0
        quiet = r.run(watchdog_s + 0.03, master=False)  # the master stalls; the axes run on
        assert quiet[0][3] > 0.0  # still holding the last torque command
        assert quiet[-1][3] == 0.0  # idled by their watchdog
        assert all(not a.armed for a in r.firmware.axes)
        assert all(a.watchdog_trips == 1 for a in r.firmware.axes)
        rows = r.run(0.02)
        _safe_within(rows, rows[0][0], WITHIN_TICKS)  # the master sees the watchdog's error
        assert r.device.bus.counts["axis_watchdog_trips"] == 3
        _recovers(r)
        assert r.loop.last.gain == pytest.approx(1.0)


def test_the_forces_come_back_through_the_engage_ramp() -> None:
    with rig(FaultParams(motor_error_at=FAULT_AT_S)) as r:
        r.run(FAULT_AT_S + 0.05)
        gains = []
        for _ in range(400):
            r.run(DT)
            if r.loop.state is LoopState.OK:
                gains.append(r.loop.last.gain)
        assert gains and gains[0] < 0.1 and gains[-1] == pytest.approx(1.0)


def test_a_bus_off_error_frame_is_counted_and_the_watchdog_trips() -> None:
    """SocketCAN reports its controller leaving the bus with an error frame
    (``CAN_ERR_BUSOFF``); the link counts it, the device shows it, and the silence that follows
    trips the master watchdog."""
    channel = f"busoff-{next(_CHANNELS)}"
    clock = [0.0]
    params = DeviceParams(protocol="odrive")
    device = joint_device_from_params(params, lambda: CanLink("virtual", channel),
                                      lambda: clock[0])
    other = can.Bus(interface="virtual", channel=channel)
    device.open()
    try:
        other.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, dlc=8))
        device.poll(clock[0])
        clock[0] += 0.01
        device.poll(clock[0])
        assert device.health.bus_off == 1 and not device.ok
        assert device.health.frames_bad == 1
    finally:
        device.close()
        other.shutdown()


# -- across processes: the double behind ``haptic device emulate --transport slcan`` ---------

pytestmark_linux = pytest.mark.skipif(sys.platform != "linux", reason="pseudo-terminals")


def _config(tmp_path: Path, **keys: object) -> Path:
    lines = ["[device]", 'protocol = "odrive"', "joint_rearm_s = 0.1"]
    lines += [f"{k} = {json.dumps(v)}" for k, v in keys.items()]
    path = tmp_path / "odrive.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _drive(device: JointDevice, seconds: float, force: tuple = (0.5, 0.0, 0.0)) -> list[bool]:
    """Poll and command ``device`` at about 1 kHz; ``ok`` per tick."""
    oks = []
    start = time.monotonic()
    k = 0
    while time.monotonic() - start < seconds:
        device.poll()
        device.send(Mode.FORCE if device.ok else Mode.IDLE, force)
        oks.append(device.ok)
        k += 1
        wait = start + k * 1e-3 - time.monotonic()
        if wait > 0:
            time.sleep(wait)
    return oks


@pytestmark_linux
@pytest.mark.parametrize("fault", ["motor_error_at=0.8", "bus_off_at=0.8",
                                   "disconnect_at=0.8"])
def test_across_processes_a_fault_is_seen_and_recovers_over_slcan(
        fault: str, tmp_path: Path) -> None:
    cfg = _config(tmp_path, master_watchdog_ms=25.0)
    with emulator("--transport", "slcan", "--config", str(cfg), "--link", str(tmp_path / "j"),
                  "--fault", fault) as (proc, path):
        params = DeviceParams(protocol="odrive", transport="can", interface="slcan",
                              channel=path, can_options={"sleep_after_open": 0},
                              master_watchdog_ms=25.0, joint_rearm_s=0.1)
        device = joint_device_from_params(params, lambda: CanLink(
            "slcan", path, 1_000_000, {"sleep_after_open": 0}))
        device.open()
        try:
            oks = _drive(device, 0.5)
            deadline = time.monotonic() + 5.0
            while not (any(oks) and not all(oks[oks.index(True):]) and oks[-1]):
                assert time.monotonic() < deadline, device.health
                oks += _drive(device, 0.1)
            deadline = time.monotonic() + 5.0
            while device.health.joints_armed != 7:  # ok again; the next commands arm the axes
                assert time.monotonic() < deadline, device.health
                _drive(device, 0.05)
            h = device.health
            assert h.faults >= 1 and h.frames_bad == 0
        finally:
            device.close()
        assert stop_cleanly(proc) < STOP_S


@pytestmark_linux
def test_device_monitor_json_shows_the_joints(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    cfg = _config(tmp_path)
    with emulator("--transport", "slcan", "--config", str(cfg), "--link", str(tmp_path / "j")) as (
            proc, path):
        mon = tmp_path / "monitor.toml"
        mon.write_text(cfg.read_text() + f'transport = "can"\ninterface = "slcan"\n'
                       f'channel = "{path}"\nmaster_watchdog_ms = 25.0\n'
                       "[device.can_options]\nsleep_after_open = 0\n")
        assert main(["device", "monitor", "--config", str(mon), "--seconds", "1", "--json"]) == 0
        report = json.loads(capsys.readouterr().out)
        assert stop_cleanly(proc) < STOP_S
    joints = report["joints"]
    assert [a["node_id"] for a in joints["axes"]] == [0, 1, 2]
    assert all(a["state"] == "IDLE" for a in joints["axes"])  # the monitor commands IDLE
    assert report["last_state"]["position_m"] == [0.0, 0.0, 0.0]
    assert report["bus"]["budget_load"] == pytest.approx(0.90, abs=0.01)  # 1 kHz at 1 Mbit/s
    assert report["bus"]["frames_per_s"] > 0 and report["health"]["frames_bad"] == 0
