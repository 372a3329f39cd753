"""Parameters of the simulated parts (scanner, vehicle, operator, scenario), declared once."""

from __future__ import annotations

import dataclasses
import math

from ebsm.params import ParamError, at_least, at_most, non_negative, param, positive
from firmware_iface.vehicle_messages import MAX_BEAMS

MAX_STEPS = 1e8
"""Steps an offline simulation may take (duration / dt): beyond it a run takes days."""


def _count(value: int) -> str | None:
    return None if value >= 1 else f"must be >= 1, got {value!r}"


@dataclasses.dataclass(frozen=True)
class ScannerParams:
    """The simulated range sensor (SPEC §5 ``[scanner]``)."""

    fov_deg: float = param(
        270.0, "deg, horizontal field of view centred on +x", positive, at_most(360.0)
    )
    beams: int = param(1081, "beams per row, spread evenly, ends inclusive", _count)
    rows: int = param(1, "rows; > 1 makes a 3-D grid over fov_el_deg", _count)
    fov_el_deg: float = param(
        0.0, "deg, vertical field of view centred on the horizon", non_negative, at_most(180.0)
    )
    range_min: float = param(0.0, "m, closer returns read -inf (REP 117)", non_negative)
    range_max: float = param(30.0, "m, farther returns read +inf (REP 117)", positive)
    rate_hz: float = param(40.0, "Hz, scan rate; 0 = every simulation step", non_negative,
                           at_most(10000.0))
    noise_std: float = param(0.0, "m, Gaussian range noise", non_negative)
    seed: int = param(0, "seed of the range noise", at_least(0))
    bins: int = param(
        0, "azimuth bins of the scan summary sent to the master; 0 = every beam", at_least(0)
    )

    def __post_init__(self) -> None:
        if self.beams * self.rows > MAX_BEAMS:
            raise ParamError("beams", f"x rows must be at most {MAX_BEAMS} (what a scan message "
                             f"carries), got {self.beams} x {self.rows}")


@dataclasses.dataclass(frozen=True)
class VehicleParams:
    """The simulated vehicle (SPEC §5 ``[vehicle]``); vectors are in the world frame."""

    position: list = param([0.0, 0.0], "m, start position (world frame)", kind="vector")
    velocity: list = param([0.0, 0.0], "m/s, start velocity (world frame)", kind="vector")
    yaw_deg: float = param(0.0, "deg, fixed heading: body x points this way in the world")
    tracking: str = param(
        "perfect",
        'velocity tracking: "perfect" (v = v*) | "first_order"',
        choices=("perfect", "first_order"),
    )
    tau: float = param(0.1, "s, time constant of first_order tracking", positive)
    dead_time: float = param(
        0.0, "s, dead time of the velocity tracking (either kind): each set point is flown "
        "this long after it is given (a delay line on the command at the physics rate)",
        non_negative, at_most(5.0),
    )
    origin: list = param(
        [0.0, 0.0],
        "m, where this vehicle's copy of the world sits in a frame shared with other vehicles "
        "(a fleet): the world position its states report is offset by it (haptic sim --fleet "
        "places the copies side by side)",
        kind="vector",
    )


@dataclasses.dataclass(frozen=True)
class OperatorParams:
    """The scripted pilot (SPEC §5 ``[operator]``): exactly one of the three scripts."""

    v_ref: list | None = param(
        None, "rows [t, vx, vy(, vz)]: piecewise-constant command, m/s, body frame", kind="rows"
    )
    hand_force: list | None = param(
        None, "rows [t, fx, fy(, fz)]: force of the hand on the handle, N", kind="rows"
    )
    hand_target: list | None = param(
        None, "rows [t, x, y(, z)]: the hand pulls the handle there, m", kind="rows"
    )
    hand_stiffness: float = param(
        200.0, "N/m, stiffness of the hand pulling to hand_target", positive
    )
    hand_damping: float = param(5.0, "N s/m, damping of the hand", non_negative)


@dataclasses.dataclass(frozen=True)
class ScenarioParams:
    """Top-level keys of a scenario file (SPEC §5)."""

    name: str = param("unnamed", "a name for the run")
    duration: float = param(20.0, "s, simulated time", positive)
    dt: float = param(0.001, "s, integration step", positive, at_most(1.0))
    dims: int = param(
        2, "2 or 3: vectors of the scenario have this many components", at_least(2), at_most(3)
    )

    def __post_init__(self) -> None:
        if self.duration / self.dt > MAX_STEPS:
            raise ParamError("duration", f"/ dt must be at most {MAX_STEPS:.0e} steps, got "
                             f"{self.duration / self.dt:.3g}")


def _probability(value: float) -> str | None:
    ok = math.isfinite(value) and 0.0 <= value <= 1.0
    return None if ok else f"must be a probability in [0, 1], got {value!r}"


@dataclasses.dataclass(frozen=True)
class FaultParams:
    """Faults injected on the simulated joystick's wire (SPEC §4 ``[faults]``); all off by
    default. Times are seconds of the firmware's run time; a negative time means never."""

    drop: float = param(0.0, "probability that a frame is lost (each direction)", _probability)
    corrupt: float = param(
        0.0,
        "probability that a frame gets a flipped bit (each direction): the serial CRC catches "
        "it; CAN and slcan deliver it truncated, so the receiver counts it as bad",
        _probability,
    )
    delay_ms: float = param(0.0, "ms, extra latency of every frame (each direction)", non_negative)
    stall_at: float = param(-1.0, "s, the firmware stops answering at this time (< 0 never)")
    stall_s: float = param(1.0, "s, how long a stall lasts", non_negative)
    disconnect_at: float = param(-1.0, "s, the port closes at this time (< 0 never)")
    reconnect_after: float = param(
        1.0, "s, the port comes back this long after it closed", non_negative
    )
    stuck_sensor_at: float = param(
        -1.0, "s, the sensor readings freeze from this time on (< 0 never)"
    )
    seed: int = param(0, "seed of the drop and corrupt draws", at_least(0))
    motor_error_at: float = param(
        -1.0, "s, the simulated joint 0 reports a motor error (ODrive DRV fault, moteus fault "
        "33) at this time and disarms; Clear_Errors (a stop) clears it (< 0 never)")
    encoder_error_at: float = param(
        -1.0, "s, the simulated joint 1's encoder fails at this time (moteus: fault 35) (< 0 "
        "never)")
    encoder_error_s: float = param(
        0.3, "s, how long the encoder stays failed (Clear_Errors clears the error after)",
        non_negative)
    heartbeat_stop_at: float = param(
        -1.0, "s, the simulated ODrive axis 2 stops sending heartbeats (moteus: controller 2 "
        "stops answering) (< 0 never)")
    heartbeat_stop_s: float = param(0.3, "s, how long its heartbeats stay away", non_negative)
    bus_off_at: float = param(
        -1.0, "s, the simulated joint controllers' CAN bus goes bus-off at this time: nothing "
        "passes either way (< 0 never)")
    bus_off_s: float = param(0.3, "s, how long the bus stays off", non_negative)
    sensor_stall_at: float = param(
        -1.0, "s, the simulated Net F/T box stops sending records at this time (< 0 never)")
    sensor_stall_s: float = param(0.3, "s, how long it stays silent", non_negative)
    sensor_status_at: float = param(
        -1.0, "s, the simulated Net F/T box reports an error in its status word (bit 31) at "
        "this time (< 0 never)")
    sensor_status_s: float = param(0.3, "s, how long the error stands", non_negative)
    sensor_saturate_at: float = param(
        -1.0, "s, a load beyond the simulated Net F/T's calibrated range from this time (a "
        "knock on the handle; < 0 never)")
    sensor_saturate_s: float = param(0.05, "s, how long the overload lasts", non_negative)


@dataclasses.dataclass(frozen=True)
class JoystickParams:
    """Mechanics and sensors of the simulated joystick firmware (``sim_device.joystick``)."""

    mass: float = param(0.15, "kg, moving mass of the handle", positive)
    position_kp: float = param(
        4000.0, "N/m, stiffness of the admittance device's inner position controller", positive
    )
    position_kd: float = param(
        44.0,
        "N s/m, damping of the inner position controller (about critical with 0.15 kg and "
        "5 N s/m physical damping)",
        non_negative,
    )
    position_noise: float = param(0.0, "m, std of the Gaussian position sensor noise", non_negative)
    force_noise: float = param(
        0.01, "N, std of the Gaussian force sensor noise (admittance)", non_negative
    )
    seed: int = param(0, "seed of the sensor noise", at_least(0))
    max_substep: float = param(
        0.0005, "s, longest integration substep of the handle mechanics", positive
    )
    gravity: float = param(
        0.0, "m/s^2, gravity on the links of a simulated joint device (ODrive, moteus: "
        "sim_device.delta_physics); 0 stands for a counterbalanced linkage. The scripted pilot "
        "holds no weight: with gravity the handle falls while the motors are off, and the safe "
        "engage then waits for a pilot who brings it back (set [device] gravity_compensation)",
        non_negative)
