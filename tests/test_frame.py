"""The telemetry frame (haptic.frame): one declaration from which the messages and the
recorder's schemas come."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ebsm import guard
from ebsm.boundary import Boundary, build_boundary
from ebsm.geometry import ScanGrid
from ebsm.params import EbsmParams
from ebsm.scan import Scan
from firmware_iface import vehicle_messages as vm
from haptic import frame
from haptic.console import BANNERS, GUARD_STYLES
from haptic.loop import LoopState
from haptic.recorder import SCHEMAS
from haptic.telemetry import boundary_outline, scan_points, side_outline, vehicle

PARTS = (frame.TelemetryFrame, frame.Gains, frame.Energies, frame.LoopHealth,
         frame.DeviceHealth, frame.LinkHealth, frame.Vehicle, frame.Passivity, frame.Outline,
         frame.Nearest, frame.SideOutline, frame.ScanPoints)


@pytest.mark.parametrize("cls", PARTS, ids=lambda c: c.__name__)
def test_every_field_has_a_description_and_its_schema(cls: type) -> None:
    schema = frame.json_schema(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    assert list(schema["properties"]) == names
    for f in dataclasses.fields(cls):
        assert f.metadata["doc"], f.name
        assert schema["properties"][f.name]["description"] == f.metadata["doc"]


def test_the_recorders_telemetry_schema_is_the_frames() -> None:
    assert SCHEMAS["/telemetry"] == frame.json_schema(frame.TelemetryFrame, "haptic.Telemetry")
    props = SCHEMAS["/telemetry"]["properties"]
    assert props["vehicle"]["properties"]["guard"]["type"] == "string"
    assert props["v_star"] == {"type": "array", "items": {"type": "number"},
                               "description": "m/s, the modulated set point, body frame"}
    assert props["loop"]["properties"]["overruns"]["type"] == "integer"
    assert set(SCHEMAS["/vehicle"]["properties"]) == {"t"} | {
        f.name for f in dataclasses.fields(frame.Vehicle)}


def test_a_message_keeps_the_declared_order_and_nests() -> None:
    msg = frame.as_message(frame.TelemetryFrame(t=1.0, gains=frame.Gains(0.1, 1000.0, 2.0)))
    assert list(msg) == [f.name for f in dataclasses.fields(frame.TelemetryFrame)]
    assert msg["gains"] == {"k_s": 0.1, "stiffness": 1000.0, "damping": 2.0}
    assert msg["link"] is None


PASSIVITY = frame.Passivity(mode="control", energy_j=-2.5e-4, min_energy_j=-8.3e-2,
                            damping_nspm=2.0, acted_ticks=1532, saturated_ticks=1428,
                            ticks=3000, saturated=True)


def test_the_passivity_round_trips_through_its_message() -> None:
    snap = frame.TelemetryFrame(t=1.0, mode="impedance", passivity=PASSIVITY)
    msg = frame.as_message(snap)
    assert msg["passivity"] == {"mode": "control", "energy_j": -2.5e-4, "min_energy_j": -8.3e-2,
                                "damping_nspm": 2.0, "acted_ticks": 1532,
                                "saturated_ticks": 1428, "ticks": 3000, "saturated": True}
    assert list(msg["passivity"]) == [f.name for f in dataclasses.fields(frame.Passivity)]
    back = frame.from_message(frame.TelemetryFrame, msg)
    assert back == snap and isinstance(back.passivity, frame.Passivity)
    bare = frame.from_message(frame.TelemetryFrame, frame.as_message(frame.TelemetryFrame(t=1.0)))
    assert bare is not None and bare.passivity is None  # passivity off, or admittance


def test_the_device_channel_carries_the_passivity_with_its_schema() -> None:
    assert "passivity" in frame.RENDER_FIELDS
    device = SCHEMAS["/device"]["properties"]
    telemetry = SCHEMAS["/telemetry"]["properties"]
    assert device["passivity"] == telemetry["passivity"]
    docs = {f.name: f.metadata["doc"] for f in dataclasses.fields(frame.TelemetryFrame)}
    assert device["passivity"] == frame.json_schema(frame.Passivity) | {
        "description": docs["passivity"]}
    props = device["passivity"]["properties"]
    assert {k: v["type"] for k, v in props.items()} == {
        "mode": "string", "energy_j": "number", "min_energy_j": "number",
        "damping_nspm": "number", "acted_ticks": "integer", "saturated_ticks": "integer",
        "ticks": "integer", "saturated": "boolean"}
    assert props["energy_j"]["description"].startswith("J, ")
    assert props["damping_nspm"]["description"].startswith("N s/m, ")
    msg = frame.as_message(frame.TelemetryFrame(t=1.0, passivity=PASSIVITY))
    _conforms({"t": 1.0, "mode": "impedance"} | {k: msg[k] for k in frame.RENDER_FIELDS}
              | {"health": None}, SCHEMAS["/device"])


def test_the_vehicles_state_fields_name_real_attributes_of_the_state_message() -> None:
    state = vm.StateMessage(1, 2, (0.1, 0.0, 0.0), flags=int(vm.StateFlag.OFFBOARD),
                            guard="discharge", autopilot="px4", mode="OFFBOARD",
                            v_cmd=(0.2, 0.0, 0.0), nearest_m=1.5, armed=1)

    class Link:
        def latest_state(self) -> tuple[vm.StateMessage, float]:
            return state, 0.5

    seen = vehicle(None, Link(), 1.0)  # type: ignore[arg-type]
    assert seen.guard == "discharge" and seen.autopilot == "px4"
    assert seen.autopilot_mode == "OFFBOARD" and seen.armed is True
    assert seen.v_cmd == [0.2, 0.0, 0.0] and seen.nearest_m == 1.5
    assert seen.offboard and not seen.sensor_stale and not seen.autopilot_alive
    assert seen.state_age_s == pytest.approx(0.5)
    for f in dataclasses.fields(frame.Vehicle):
        if "state" in f.metadata:
            assert hasattr(state, f.metadata["state"] or f.name), f.name


def test_an_unknown_nearest_range_is_null() -> None:
    assert frame.num(math.inf) is None and frame.num(2.0) == 2.0


def test_the_console_has_a_banner_for_every_loop_state_and_a_colour_for_every_guard_status(
) -> None:
    assert set(BANNERS) == set(LoopState)
    assert set(GUARD_STYLES) == set(guard.STATUSES)


def _conforms(message: dict, schema: dict) -> None:
    """``message`` has exactly the schema's properties, each of its type or null."""
    assert list(message) == list(schema["properties"])
    types = {"number": (int, float), "integer": int, "string": str, "array": list,
             "object": dict, "boolean": bool}
    for key, value in message.items():
        prop = schema["properties"][key]
        assert value is None or isinstance(value, types[prop["type"]]), (key, value)
        if prop["type"] == "object" and value is not None:
            _conforms(value, prop)


def test_the_outline_and_scan_channels_carry_what_their_schemas_declare() -> None:
    ebsm = EbsmParams()
    near = build_boundary(Scan(ScanGrid.from_fov(360.0, 72), np.full((1, 72), 1.5)), ebsm)
    for boundary in (near, Boundary.free(ebsm)):
        t = {"t": 1.0}
        _conforms(t | boundary_outline(boundary, 0.1), SCHEMAS["/boundary"])
        _conforms(t | scan_points(boundary), SCHEMAS["/scan"])
        _conforms(side_outline(boundary, 0.1), frame.json_schema(frame.SideOutline))
    assert boundary_outline(near, 0.1)["nearest"]["lambda_m"] == pytest.approx(1.5)
    assert len(scan_points(near)["range_m"]) > 0
