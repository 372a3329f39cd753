"""MAVLink 2 connections through pymavlink, shared by the onboard node and the autopilot double.

pymavlink picks MAVLink 1 or 2 from the ``MAVLINK20`` environment variable when it is first
imported (without it, ``OBSTACLE_DISTANCE``, id 330, cannot even be sent), so every use goes
through :func:`mavutil`. A connection never blocks its owner: :func:`drain` takes what has
arrived, up to a bound (a flood cannot starve the caller), garbage included as ``BAD_DATA``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

MAV_TYPE_QUADROTOR = 2
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_INVALID = 8
MAV_AUTOPILOT_PX4 = 12
MAV_COMP_ID_AUTOPILOT1 = 1
MAV_COMP_ID_ONBOARD_COMPUTER = 191
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_OFFSET_NED = 7
MAV_FRAME_BODY_NED = 8
MAV_FRAME_BODY_OFFSET_NED = 9
MAV_CMD_DO_SET_MODE = 176
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_FAILED = 4
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MSG_ATTITUDE = 30
MSG_LOCAL_POSITION_NED = 32
MSG_DISTANCE_SENSOR = 132
MSG_EXTENDED_SYS_STATE = 245
MSG_OBSTACLE_DISTANCE = 330
LANDED_UNDEFINED, ON_GROUND, IN_AIR, TAKEOFF, LANDING = 0, 1, 2, 3, 4
"""``EXTENDED_SYS_STATE.landed_state`` (``MAV_LANDED_STATE``)."""
LANDED_STATE_NAMES = {LANDED_UNDEFINED: "UNDEFINED", ON_GROUND: "ON_GROUND", IN_AIR: "IN_AIR",
                      TAKEOFF: "TAKEOFF", LANDING: "LANDING"}
VELOCITY_ONLY_MASK = 0x0DC7
"""``type_mask``: ignore position, acceleration, yaw and yaw rate; use vx, vy, vz."""
PX4_MAIN_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
                  7: "STABILIZED", 8: "RATTITUDE"}
PX4_AUTO_SUB_MODES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND",
                      8: "FOLLOW_TARGET", 9: "PRECLAND"}
PX4_OFFBOARD = 6
PX4_POSCTL = 3
ARDUCOPTER_MODES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED",
                    5: "LOITER", 6: "RTL", 7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT",
                    14: "FLIP", 15: "AUTOTUNE", 16: "POSHOLD", 17: "BRAKE", 18: "THROW",
                    19: "AVOID_ADSB", 20: "GUIDED_NOGPS", 21: "SMART_RTL", 22: "FLOWHOLD",
                    23: "FOLLOW", 24: "ZIGZAG", 25: "SYSTEMID", 26: "AUTOROTATE",
                    27: "AUTO_RTL", 28: "TURTLE"}
"""ArduCopter's flight modes (``ArduCopter/mode.h``, ``enum class Number``)."""
ARDUCOPTER_GUIDED = 4
ARDUCOPTER_LOITER = 5
ARDUCOPTER_LAND = 9
FLAVOURS = {MAV_AUTOPILOT_PX4: "px4", MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot"}


def mavutil() -> ModuleType:
    """pymavlink's ``mavutil``, imported for MAVLink 2 (the ``all`` dialect: common messages
    and ArduPilot's)."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil as module

    return module


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT ``custom_mode``: main mode in bits 16-23, sub mode in bits 24-31."""
    return ((sub & 0xFF) << 24) | ((main & 0xFF) << 16)


def mode_name(flavour: str, custom_mode: int) -> str:
    """The flight mode's name from a HEARTBEAT's ``custom_mode`` (``"MODE(n)"`` if unknown)."""
    if flavour == "px4":
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        name = PX4_MAIN_MODES.get(main, f"MODE({main})")
        return f"AUTO.{PX4_AUTO_SUB_MODES.get(sub, sub)}" if main == 4 and sub else name
    if flavour == "ardupilot":
        return ARDUCOPTER_MODES.get(custom_mode, f"MODE({custom_mode})")
    return f"MODE({custom_mode})"


def offboard_mode(flavour: str, custom_mode: int) -> bool:
    """True when the autopilot flies external velocity set points: PX4 OFFBOARD, ArduPilot
    GUIDED."""
    if flavour == "px4":
        return (custom_mode >> 16) & 0xFF == PX4_OFFBOARD
    return flavour == "ardupilot" and custom_mode == ARDUCOPTER_GUIDED


def signing_key(path: str) -> bytes:
    """The 32-byte MAVLink 2 signing key in file ``path`` (raw, or 64 hex digits);
    ValueError says why not."""
    data = Path(path).read_bytes()
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(data) != 32:
        raise ValueError(f"{path}: a signing key is 32 bytes (or 64 hex digits), got {len(data)}")
    return data


def connect(url: str, source_system: int, source_component: int, baud: int = 921600,
            key: bytes | None = None) -> Any:
    """A pymavlink connection (MAVLink 2, robust parsing: garbage arrives as ``BAD_DATA``)
    that signs what it sends with ``key`` and refuses unsigned or badly signed messages."""
    conn = mavutil().mavlink_connection(url, baud=baud, source_system=source_system,
                                        source_component=source_component, autoreconnect=True)
    if key is not None:
        conn.setup_signing(key, sign_outgoing=True)
    return conn


def drain(conn: Any, limit: int) -> Iterator[Any]:
    """The messages that have arrived, at most ``limit`` of them, without waiting."""
    for _ in range(limit):
        msg = conn.recv_match(blocking=False)
        if msg is None:
            return
        yield msg
