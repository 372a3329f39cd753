"""The ODrive wire against ODrive's own definitions (issue 28): the 0.5.6 DBC through cantools
and the 0.6 ``can_simple_messages.hpp`` ODrive generates from its DBC (``odrive_vendor``).

- every layout of ``firmware_iface.odrive`` is the vendor's message of that name: id, length,
  and values through our encoder decode with the vendor's to the same values and back;
- our enums are the vendor's;
- every frame the master sends in a run (setup, arming, torques, positions, mode changes,
  RTR polls, Clear_Errors, disarm) decodes with the vendor's definition to what was meant;
- every frame the ODrive double sends (heartbeats in and out of error, estimates, torque
  reports, every Get_ answer) is one the vendor's definition encodes, byte for byte.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from cantools.database.can import Message
from hypothesis import given, settings
from hypothesis import strategies as st
from odrive_vendor import NODES, database, dbc_05, enum_06, hpp_06_layouts

from firmware_iface import odrive
from firmware_iface.can_protocol import Mode
from firmware_iface.device import REMOTE
from firmware_iface.odrive import LAYOUTS, AxisError05, AxisState, Cmd, ControlMode, InputMode
from firmware_iface.params import DeviceParams
from sim_device.emulator import lockstep_rig
from sim_device.hand import ForceScript
from sim_device.params import FaultParams

FIRMWARES = ("0.6", "0.5")
_CHANNELS = itertools.count()
F32 = st.floats(width=32, allow_nan=False, allow_infinity=False)


def _vendor_message(firmware: str, node: int, name: str) -> Message:
    return database(firmware).get_message_by_name(f"Axis{node}_{name}")


def _value_strategy(lay: odrive.Layout) -> st.SearchStrategy:
    parts = []
    for code, scale in zip(lay.codes, lay.scales, strict=True):
        if code == "f":
            parts.append(F32)
        elif code == "h":
            parts.append(st.integers(-32768, 32767).map(lambda k, s=scale: round(k * s, 3)))
        elif code == "B":
            parts.append(st.integers(0, 255))
        else:
            parts.append(st.integers(0, 2**32 - 1))
    return st.tuples(*parts)


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_every_layout_is_the_vendors_message_of_that_name(firmware: str) -> None:
    for lay in LAYOUTS[firmware].values():
        for node in NODES:
            msg = _vendor_message(firmware, node, lay.name)
            assert msg.frame_id == odrive.frame_id(node, lay.cmd), lay.name
            assert msg.length == lay.fmt.size, lay.name
            if lay.name != "Heartbeat" or firmware == "0.6":
                assert [s.name for s in msg.signals] == list(lay.signals) or sorted(
                    s.name for s in msg.signals) == sorted(lay.signals), lay.name


def _check_roundtrip(firmware: str, lay: odrive.Layout, values: tuple) -> None:
    node = 3
    can_id, data = odrive.encode(firmware, node, lay.cmd, *values)
    msg = database(firmware).get_message_by_frame_id(can_id)
    decoded = msg.decode(data, decode_choices=False, scaling=True)
    for name, v in zip(lay.signals, values, strict=True):
        assert decoded[name] == pytest.approx(v, abs=1e-9), (lay.name, name)
    vendor_bytes = msg.encode({name: decoded.get(name, 0) for name in
                               (s.name for s in msg.signals)}, scaling=True)
    assert vendor_bytes == data, lay.name
    assert odrive.decode(firmware, lay.cmd, vendor_bytes) == pytest.approx(values, abs=1e-9)


@pytest.mark.parametrize("firmware", FIRMWARES)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_our_encoding_decodes_with_the_vendors_definition_and_back(
        firmware: str, data: st.DataObject) -> None:
    for lay in LAYOUTS[firmware].values():
        if lay.name == "Heartbeat":
            continue  # its bit flags: test_heartbeats_are_the_vendors
        _check_roundtrip(firmware, lay, data.draw(_value_strategy(lay), label=lay.name))


@pytest.mark.parametrize("firmware", FIRMWARES)
@settings(max_examples=100, deadline=None)
@given(error=st.integers(0, 2**32 - 1), state=st.integers(0, 14), result=st.integers(0, 255),
       flags=st.tuples(*[st.booleans()] * 4))
def test_heartbeats_are_the_vendors(firmware: str, error: int, state: int, result: int,
                                    flags: tuple[bool, ...]) -> None:
    done, motor, encoder, controller = flags
    if firmware == "0.6":
        hb = odrive.Heartbeat(error, state, result, done)
        want = {"Axis_Error": error, "Axis_State": state, "Procedure_Result": result,
                "Trajectory_Done_Flag": int(done)}
    else:
        hb = odrive.Heartbeat(error, state, 0, done, motor, encoder, controller)
        want = {"Axis_Error": error, "Axis_State": state, "Motor_Error_Flag": int(motor),
                "Encoder_Error_Flag": int(encoder), "Controller_Error_Flag": int(controller),
                "Trajectory_Done_Flag": int(done)}
    can_id, data = odrive.encode_heartbeat(firmware, 5, hb)
    msg = database(firmware).get_message_by_frame_id(can_id)
    assert msg.name == "Axis5_Heartbeat"
    assert msg.decode(data, decode_choices=False) == want
    assert msg.encode(want) == data
    assert odrive.heartbeat(firmware, data) == hb


def test_the_enums_are_the_vendors() -> None:
    errors = {k.removeprefix("ODRIVE_ERROR_"): v for k, v in enum_06("ODriveError").items()
              if v}
    assert {f.name: f.value for f in odrive.Error06} == errors
    states = enum_06("ODriveAxisState")
    for s in AxisState:
        assert states[f"AXIS_STATE_{s.name}"] == s.value
    for c in ControlMode:
        assert enum_06("ODriveControlMode")[f"CONTROL_MODE_{c.name}"] == c.value
    for i in InputMode:
        assert enum_06("ODriveInputMode")[f"INPUT_MODE_{i.name}"] == i.value
    table = dbc_05().get_message_by_name("Axis0_Heartbeat").get_signal_by_name("Axis_Error")
    assert {f.name: f.value for f in AxisError05} == {
        str(name): value for value, name in table.choices.items() if value}
    modes = dbc_05().get_message_by_name("Axis0_Set_Controller_Mode")
    for c in ControlMode:
        assert str(modes.get_signal_by_name("Control_Mode").choices[c.value]) == c.name


def test_the_header_and_the_dbc_agree_where_the_firmwares_do() -> None:
    """The messages both firmwares have with one layout: the same ids and signals in both
    definitions (what this module writes once as ``_COMMON``)."""
    hpp = hpp_06_layouts()
    for lay in odrive._COMMON:
        cmd, length, signals = hpp[lay.name]
        msg = dbc_05().get_message_by_name(f"Axis0_{lay.name}")
        assert (cmd, length) == (msg.frame_id, msg.length)
        assert sorted((s[0], s[2], s[3]) for s in signals) == sorted(
            (s.name, s.start, s.length) for s in msg.signals)


# -- the frames of a run --------------------------------------------------------------------


def _run(firmware: str, encoder_ms: float) -> tuple[list, list, DeviceParams]:
    """A master and the double in lockstep through IDLE, forces, positions, a motor error and
    close; (the master's frames, the double's frames, the config)."""
    device = DeviceParams(protocol="odrive", odrive_firmware=firmware, joint_ids=[1, 4, 7],
                          odrive_encoder_ms=encoder_ms, joint_rearm_s=0.05)
    faults = FaultParams(motor_error_at=0.3)
    clock = [0.0]
    joystick, master = lockstep_rig(f"wire-{next(_CHANNELS)}", device, lambda: clock[0], faults,
                                    ForceScript([[0.0, 0.0, 0.0, 0.0]]))
    sent, answered = [], []
    master._on_frame = lambda i, d, rx: None if rx else sent.append((i, d))
    step = joystick.firmware.step

    def recording_step(dt: float, rx: list) -> list:
        out = step(dt, rx)
        answered.extend(out)
        return out

    joystick.firmware.step = recording_step
    plan = [(Mode.IDLE, (0.0, 0.0, 0.0))] * 20 + [(Mode.FORCE, (1.0, -2.0, 0.5))] * 150 + [
        (Mode.POSITION, (0.01, 0.0, -0.01))] * 100 + [(Mode.FORCE, (0.0, 0.0, 0.0))] * 300
    for mode, values in plan:
        joystick.tick(0.001)
        clock[0] += 0.001
        master.poll(clock[0])
        master.send(mode if master.ok else Mode.IDLE, values)
    master.close()
    joystick.close()
    return sent, answered, device


@pytest.fixture(scope="module", params=[(f, e) for f in FIRMWARES for e in (1.0, 0.0)],
                ids=lambda p: f"{p[0]}-{'cyclic' if p[1] else 'rtr'}")
def run(request: pytest.FixtureRequest) -> tuple[list, list, DeviceParams]:
    return _run(*request.param)


def test_every_master_frame_decodes_with_the_vendors_definition_to_what_was_meant(
        run: tuple[list, list, DeviceParams]) -> None:
    sent, _, device = run
    fw = device.odrive_firmware
    db = database(fw)
    nodes = [int(n) for n in device.joint_ids]
    seen: dict[str, list[dict]] = {}
    for can_id, data in sent:
        msg = db.get_message_by_frame_id(can_id)
        node, _ = odrive.split_id(can_id)
        assert node in nodes
        if data is REMOTE:
            assert "_Get_" in msg.name
            seen.setdefault("RTR " + msg.name.split("_", 1)[1], []).append({})
            continue
        assert len(data) == msg.length, msg.name
        seen.setdefault(msg.name.split("_", 1)[1], []).append(
            msg.decode(data, decode_choices=False))
    limits = seen["Set_Limits"][0]
    assert limits["Velocity_Limit"] == pytest.approx(device.velocity_limit)
    assert limits["Current_Limit"] == pytest.approx(
        device.motor_torque_limit / device.torque_constant, rel=1e-6)
    assert seen["Set_Pos_Gain"][0]["Pos_Gain"] == pytest.approx(device.odrive_pos_gain)
    assert seen["Set_Vel_Gains"][0]["Vel_Gain"] == pytest.approx(device.odrive_vel_gain)
    states = [m["Axis_Requested_State"] for m in seen["Set_Axis_State"]]
    assert AxisState.CLOSED_LOOP_CONTROL in states and states[-1] == AxisState.IDLE
    modes = {m["Control_Mode"] for m in seen["Set_Controller_Mode"]}
    assert modes == {ControlMode.TORQUE_CONTROL, ControlMode.POSITION_CONTROL}
    assert {m["Input_Mode"] for m in seen["Set_Controller_Mode"]} == {InputMode.PASSTHROUGH}
    # a force of (1, -2, 0.5) N through a 15 mm direct linkage is 15, -30, 7.5 mN m
    torques = {round(m["Input_Torque"], 6) for m in seen["Set_Input_Torque"]}
    assert {0.015, -0.03, 0.0075} <= torques
    # a position of (10, 0, -10) mm is 0.667 rad: 0.1061 turns
    pos = {round(m["Input_Pos"], 4) for m in seen["Set_Input_Pos"]}
    assert {round(0.01 / 0.015 / (2 * math.pi), 4), 0.0,
            -round(0.01 / 0.015 / (2 * math.pi), 4)} <= pos
    assert len(seen["Clear_Errors"]) >= 1  # after the motor error, its words asked first
    assert "RTR Get_Error" in seen if fw == "0.6" else {
        "RTR Get_Motor_Error", "RTR Get_Encoder_Error", "RTR Get_Controller_Error"} <= set(seen)
    assert ("RTR Get_Encoder_Estimates" in seen) == (device.odrive_encoder_ms == 0)


def test_every_frame_the_double_sends_is_one_the_vendors_definition_encodes(
        run: tuple[list, list, DeviceParams]) -> None:
    _, answered, device = run
    fw = device.odrive_firmware
    db = database(fw)
    names = set()
    for can_id, data in answered:
        msg = db.get_message_by_frame_id(can_id)
        values = msg.decode(data, decode_choices=False)
        assert msg.encode(values) == bytes(data), msg.name
        names.add(msg.name.split("_", 1)[1])
    torque_report = "Get_Torques" if fw == "0.6" else "Get_Iq"
    assert {"Heartbeat", "Get_Encoder_Estimates", torque_report} <= names
    errors = [db.get_message_by_frame_id(i).decode(d, decode_choices=False)
              for i, d in answered if odrive.split_id(i) == (1, Cmd.HEARTBEAT)]
    drv = (enum_06("ODriveError")["ODRIVE_ERROR_DRV_FAULT"] if fw == "0.6"
           else AxisError05.MOTOR_FAILED)
    assert any(e["Axis_Error"] & drv for e in errors)  # the injected motor error
    assert errors[-1]["Axis_Error"] == 0  # cleared, and the axes were re-armed after it
    if fw == "0.5":
        assert any(e["Motor_Error_Flag"] for e in errors)
    words = [db.get_message_by_frame_id(i).decode(d, decode_choices=False)
             for i, d in answered if odrive.split_id(i) == (1, Cmd.GET_ERROR)]
    key = "Active_Errors" if fw == "0.6" else "Motor_Error"
    assert any(w[key] for w in words)  # the RTR answered before the clear, with the error


@pytest.mark.parametrize("firmware", FIRMWARES)
def test_the_double_answers_every_get_request_with_the_vendors_message(firmware: str) -> None:
    from sim_device.odrive_double import ODriveDouble

    double = ODriveDouble(DeviceParams(protocol="odrive", odrive_firmware=firmware,
                                       odrive_encoder_ms=0, odrive_torque_ms=0))
    db = database(firmware)
    gets = [lay for lay in LAYOUTS[firmware].values() if lay.name.startswith("Get_")]
    asks = [(odrive.frame_id(0, lay.cmd), REMOTE) for lay in gets]
    replies = [f for f in double.step(0.001, asks) if odrive.split_id(f[0])[1] != Cmd.HEARTBEAT]
    assert sorted(db.get_message_by_frame_id(i).name for i, _ in replies) == sorted(
        f"Axis0_{lay.name}" for lay in gets if lay.name != "Get_Bus_Voltage_Current")
    for can_id, data in replies:
        msg = db.get_message_by_frame_id(can_id)
        assert msg.encode(msg.decode(data, decode_choices=False)) == data


def test_the_double_quantises_its_encoder_to_its_counts() -> None:
    from sim_device.odrive_double import ODriveDouble

    double = ODriveDouble(DeviceParams(protocol="odrive", encoder_cpr=4096))
    double.physics.q_rad = np.array([0.123456, 0.0, 0.0])
    frames = double.step(0.0, [])
    pos = [odrive.encoder_estimates(d)[0] for i, d in frames
           if i == odrive.frame_id(0, Cmd.GET_ENCODER_ESTIMATES)]
    assert pos and pos[0] * 4096 == pytest.approx(round(pos[0] * 4096), abs=1e-6)
    assert pos[0] == pytest.approx(0.123456 / (2 * math.pi), abs=1.0 / 4096)
