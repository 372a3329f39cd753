"""Parameters of the onboard node (SPEC §9 ``[onboard]``, ``[mavlink]``), declared once."""

from __future__ import annotations

import dataclasses

from ebsm.params import at_least, at_most, param, positive

ADAPTERS = ("sim", "mavlink", "ros2")
AUTO = "auto"
RESPONSE_MAX_S = 5.0


def _response(value: float | str) -> str | None:
    """Rule: "auto", or a number from 0 to 5 (s)."""
    if value == AUTO or (isinstance(value, float) and 0.0 <= value <= RESPONSE_MAX_S):
        return None
    return f'must be "auto" or a number of seconds from 0 to {RESPONSE_MAX_S:g}, got {value!r}'


def _url(value: str) -> str | None:
    if not value.strip():
        return 'must be a pymavlink connection string such as "udpin:0.0.0.0:14540"'
    return None


@dataclasses.dataclass(frozen=True)
class OnboardParams:
    """The onboard node: which autopilot and sensor it speaks to, and how its guard runs."""

    autopilot: str = param(
        "sim", 'the autopilot adapter: "sim" (simulated vehicle) | "mavlink" (PX4, ArduPilot) '
        '| "ros2" (Twist on [ros2] cmd_vel_topic)',
        choices=ADAPTERS,
    )
    sensor: str = param(
        "", 'where the ranges come from: "" (the autopilot adapter\'s own: the simulated '
        'scanner with sim, OBSTACLE_DISTANCE / DISTANCE_SENSOR with mavlink, LaserScan with '
        'ros2) | "sim" | "mavlink" | "ros2"',
        choices=("", *ADAPTERS),
    )
    rate_hz: float = param(
        50.0, "Hz, rate of the onboard guard (at least the scan rate)", at_least(1.0),
        at_most(1000.0),
    )
    setpoint_timeout_s: float = param(
        0.3, "s, a set point older than this is stale: the guard then flies v_in = 0 "
        "(hover, and discharge away from what closes in)", positive,
    )
    state_rate_hz: float = param(
        50.0, "Hz, rate of the vehicle state messages to the master (at most rate_hz)",
        positive,
    )
    control_release_s: float = param(
        2.0, "s, control is released when its holder sends no set point for this long",
        positive,
    )
    response_s: float | str = param(
        AUTO, 'the autopilot\'s velocity response: "auto" (identified online from the set '
        "points and the velocity the autopilot reports; until it is, a conservative prior): "
        "the guard builds its boundary from where the vehicle would come to rest, so that a "
        "lagging autopilot still stops at d_sf (docs/method.md, Lag); a number fixes it as "
        "the old lead (s): the ranges predicted this far ahead at the vehicle's velocity; "
        "0 = off",
        _response, kind="auto_float",
    )
    sim_physics_hz: float = param(
        250.0, "Hz, physics substeps of the simulated vehicle (autopilot = sim)",
        at_least(1.0), at_most(10000.0),
    )
    sim_catchup_s: float = param(
        0.25, "s, a simulated vehicle that falls this far behind the clock (a starved process) "
        "catches up in simulated time, then skips ahead", positive,
    )

    @property
    def sensor_kind(self) -> str:
        """The sensor adapter in use: ``sensor``, or the autopilot's when it is empty."""
        return self.sensor or self.autopilot

    def pairing_problem(self) -> str | None:
        """Why this sensor cannot go with this autopilot (None: it can). Any sensor goes with
        any autopilot that can place it (SPEC §9); only these pairs cannot work."""
        autopilot, sensor = self.autopilot, self.sensor_kind
        if autopilot == "sim" and sensor != "sim":
            return (f'[onboard] sensor = "{sensor}" cannot feed autopilot = "sim": the '
                    'simulated vehicle flies in the scenario\'s world, which only the simulated '
                    'scanner sees (sensor = "" or "sim")')
        if sensor == "mavlink" and autopilot != "mavlink":
            return (f'[onboard] sensor = "mavlink" needs autopilot = "mavlink", got '
                    f'"{autopilot}": MAVLink ranges come from the autopilot the node flies')
        if sensor == "sim" and autopilot not in ("sim", "mavlink"):
            return (f'[onboard] sensor = "sim" needs autopilot = "sim" or "mavlink", got '
                    f'"{autopilot}": the simulated scanner is placed by the autopilot\'s own '
                    "pose, which a ROS 2 velocity interface does not report")
        return None


@dataclasses.dataclass(frozen=True)
class MavlinkParams:
    """The MAVLink autopilot (PX4 or ArduPilot) of the onboard node (SPEC §9 ``[mavlink]``)."""

    url: str = param(
        "udpin:0.0.0.0:14540",
        'pymavlink connection: "udpin:HOST:PORT" (listen), "udpout:HOST:PORT", '
        '"tcp:HOST:PORT", or a serial device (then baud)',
        _url,
    )
    baud: int = param(921600, "serial baud rate", at_least(1200))
    source_system: int = param(1, "our MAVLink system id (the vehicle's)", at_least(1),
                               at_most(255))
    source_component: int = param(191, "our component id (191: onboard computer)", at_least(1),
                                  at_most(255))
    target_system: int = param(
        0, "the autopilot's system id (0: the first autopilot heard)", at_least(0),
        at_most(255),
    )
    setpoint_rate_hz: float = param(
        20.0, "Hz, SET_POSITION_TARGET_LOCAL_NED rate (PX4 needs > 2 Hz)", at_least(2.5),
        at_most(200.0),
    )
    obstacle_rate_hz: float = param(
        10.0, "Hz, OBSTACLE_DISTANCE to the autopilot (its own avoidance: a second layer); 0 "
        "= off", at_least(0.0), at_most(100.0),
    )
    heartbeat_timeout_s: float = param(
        3.0, "s, the autopilot counts as lost after this long without its HEARTBEAT", positive
    )
    attitude_timeout_s: float = param(
        0.5, "s, without an ATTITUDE this recent the yaw is unknown and the node sends zero "
        "velocity (a zero set point needs no rotation)", positive,
    )
    take_control: bool = param(
        False, "ask for OFFBOARD (PX4) / GUIDED (ArduPilot) after streaming set points for 1 "
        "s; the node never arms, takes off or changes mode otherwise",
    )
    signing_key: str = param(
        "", "path of a 32-byte MAVLink 2 signing key: sign what we send, refuse what is not "
        "signed with it",
    )
    max_messages_per_step: int = param(
        400, "messages read per guard step at most (a flood cannot stall the node)",
        at_least(1),
    )
