"""Parameters of the onboard node's ROS 2 adapter (SPEC §9 ``[ros2]``), declared once."""

from __future__ import annotations

import dataclasses
from typing import Any

from ebsm.params import ParamError, at_least, at_most, param
from firmware_iface.rmw_zenoh import (
    CMD_VEL_TYPES,
    DOMAIN_ID_MAX,
    namespace_problem,
    node_name_problem,
    topic_problem,
)
from firmware_iface.zenoh_session import endpoints_problem


def _namespace(value: Any) -> str | None:
    return namespace_problem(value)


def _node_name(value: Any) -> str | None:
    return node_name_problem(value)


def _topic(value: Any) -> str | None:
    return topic_problem(value)


def _optional_topic(value: Any) -> str | None:
    return None if value == "" else topic_problem(value)


@dataclasses.dataclass(frozen=True)
class Ros2Params:
    """The ROS 2 adapter: which zenoh router or peer it reaches, the ROS domain, its node, and
    the LaserScan and velocity topics (through rmw_zenoh's wire, no ROS install)."""

    connect: str = param(
        "tcp/127.0.0.1:7447",
        "zenoh endpoints to connect to, comma-separated or a list (the rmw_zenohd router by "
        "default); with listen empty the adapter is a zenoh client of it, else a peer",
        endpoints_problem, kind="endpoints",
    )
    listen: str = param(
        "", 'endpoints to listen on as a zenoh peer, comma-separated or a list (e.g. '
        '"tcp/0.0.0.0:0", so ROS peers reach us directly as '
        "rmw_zenoh's peers do); empty = client mode",
        endpoints_problem, kind="endpoints",
    )
    domain_id: int = param(0, "ROS_DOMAIN_ID (the first chunk of every key)", at_least(0),
                           at_most(DOMAIN_ID_MAX))
    namespace: str = param("", 'the node\'s namespace ("" = root, else "/a/b")', _namespace)
    node_name: str = param("haptic_vehicle", "the node's name (ros2 node list)", _node_name)
    scan_topic: str = param(
        "/scan", "sensor_msgs/msg/LaserScan in (relative names are in the namespace)", _topic
    )
    cmd_vel_topic: str = param(
        "/cmd_vel", "the guarded velocity out, body frame FLU (REP 103)", _topic
    )
    odom_topic: str = param(
        "/odom", "nav_msgs/msg/Odometry in: the robot's velocity (twist, body frame) and pose, "
        'which the response identification reads (docs/method.md, Lag); "" = none',
        _optional_topic,
    )
    cmd_vel_type: str = param(
        "Twist", 'message type on cmd_vel_topic: "Twist" | "TwistStamped"',
        choices=tuple(CMD_VEL_TYPES),
    )
    frame_id: str = param("base_link", "frame_id in TwistStamped headers")

    def __post_init__(self) -> None:
        if not self.connect.strip() and not self.listen.strip():
            raise ParamError("connect", "must be set when listen is empty (nothing to reach)")

    @property
    def mode(self) -> str:
        """The zenoh mode: ``client`` of the router in ``connect`` unless we listen."""
        return "peer" if self.listen.strip() else "client"
