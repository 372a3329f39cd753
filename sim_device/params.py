"""Parameters of the simulated parts (scanner, vehicle, operator, scenario), declared once."""

from __future__ import annotations

import dataclasses

from ebsm.params import at_least, at_most, non_negative, param, positive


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
    rate_hz: float = param(40.0, "Hz, scan rate; 0 = every simulation step", non_negative)
    noise_std: float = param(0.0, "m, Gaussian range noise", non_negative)
    seed: int = param(0, "seed of the range noise", at_least(0))
    bins: int = param(
        0, "azimuth bins of the scan summary sent to the master; 0 = every beam", at_least(0)
    )


@dataclasses.dataclass(frozen=True)
class VehicleParams:
    """The simulated vehicle (SPEC §5 ``[vehicle]``); vectors are in the world frame."""

    position: list = param([0.0, 0.0, 0.0], "m, start position (world frame)", kind="vector")
    velocity: list = param([0.0, 0.0, 0.0], "m/s, start velocity (world frame)", kind="vector")
    yaw_deg: float = param(0.0, "deg, fixed heading: body x points this way in the world")
    tracking: str = param(
        "perfect",
        'velocity tracking: "perfect" (v = v*) | "first_order"',
        choices=("perfect", "first_order"),
    )
    tau: float = param(0.1, "s, time constant of first_order tracking", positive)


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
