"""Frame conventions at the wire: ours (REP 103) and MAVLink's, and the conversions between them.

Ours is REP 103: the body frame is FLU (x forward, y left, z up) and the world frame ENU (x
east, y north, z up); a heading ``psi`` is counterclockwise from east. MAVLink's body frame is
FRD (x forward, y right, z down) and its world frame NED (x north, y east, z down); its yaw is
clockwise from north. So y and z change sign between FLU and FRD, x and y swap and z changes
sign between ENU and NED, and ``yaw_ned = pi/2 - psi``. Bearings in MAVLink range messages are
clockwise angles (from forward in FRD, from north in a north-aligned frame); ours are
counterclockwise azimuths from forward. ``docs/frames.md`` draws them.
"""

from __future__ import annotations

import math

Vec3 = tuple[float, float, float]


def wrap_pi(angle_rad: float) -> float:
    """``angle_rad`` in [-pi, pi) (``%`` can round a hair below -pi up to +pi: folded back)."""
    a = (angle_rad + math.pi) % (2.0 * math.pi) - math.pi
    return a - 2.0 * math.pi if a >= math.pi else a


def flu_to_frd(v: Vec3) -> Vec3:
    """A body vector from FLU to FRD (and back: the map is its own inverse)."""
    return (float(v[0]), -float(v[1]), -float(v[2]))


frd_to_flu = flu_to_frd


def enu_to_ned(v: Vec3) -> Vec3:
    """A world vector from ENU to NED (and back: the map is its own inverse)."""
    return (float(v[1]), float(v[0]), -float(v[2]))


ned_to_enu = enu_to_ned


def ned_yaw(enu_yaw_rad: float) -> float:
    """MAVLink's yaw (clockwise from north) of a heading ``psi`` (counterclockwise from
    east), radians in [-pi, pi); the map is its own inverse."""
    return wrap_pi(0.5 * math.pi - enu_yaw_rad)


enu_yaw = ned_yaw


def _rotate_z(v: Vec3, angle_rad: float) -> Vec3:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return (c * v[0] - s * v[1], s * v[0] + c * v[1], float(v[2]))


def body_flu_to_ned(v_flu: Vec3, yaw_ned_rad: float) -> Vec3:
    """A body-frame (FLU) velocity as a world NED velocity for a vehicle at MAVLink yaw
    ``yaw_ned_rad`` (roll and pitch taken as level: a velocity set point is horizontal-frame)."""
    return _rotate_z(flu_to_frd(v_flu), yaw_ned_rad)


def ned_to_body_flu(v_ned: Vec3, yaw_ned_rad: float) -> Vec3:
    """The inverse of :func:`body_flu_to_ned`."""
    return frd_to_flu(_rotate_z(v_ned, -yaw_ned_rad))


def body_flu_to_enu(v_flu: Vec3, enu_yaw_rad: float) -> Vec3:
    """A body-frame (FLU) vector in the world ENU frame for heading ``enu_yaw_rad``."""
    return _rotate_z(v_flu, enu_yaw_rad)


def enu_to_body_flu(v_enu: Vec3, enu_yaw_rad: float) -> Vec3:
    """The inverse of :func:`body_flu_to_enu`."""
    return _rotate_z(v_enu, -enu_yaw_rad)


def clockwise_to_azimuth(angle_rad: float) -> float:
    """Our azimuth (counterclockwise from forward, FLU) of a clockwise angle from forward
    (FRD, as in ``OBSTACLE_DISTANCE`` with ``MAV_FRAME_BODY_FRD``); its own inverse."""
    return wrap_pi(-angle_rad)


azimuth_to_clockwise = clockwise_to_azimuth


def north_to_azimuth(angle_rad: float, yaw_ned_rad: float) -> float:
    """Our body azimuth of a clockwise angle from north (a north-aligned ``OBSTACLE_DISTANCE``,
    ``MAV_FRAME_GLOBAL`` or ``MAV_FRAME_LOCAL_NED``) seen from a vehicle at yaw ``yaw_ned_rad``."""
    return wrap_pi(yaw_ned_rad - angle_rad)


Quaternion = tuple[float, float, float, float]
"""A unit quaternion (w, x, y, z)."""
_HALF_SQRT2 = math.sqrt(0.5)
Q_ENU_FROM_NED: Quaternion = (0.0, _HALF_SQRT2, _HALF_SQRT2, 0.0)
"""The rotation taking NED axes to ENU ones (half a turn about the north-east diagonal)."""
Q_FRD_FROM_FLU: Quaternion = (0.0, 1.0, 0.0, 0.0)
"""The rotation taking FLU axes to FRD ones (half a turn about x)."""


def yaw_quaternion(yaw_rad: float) -> Quaternion:
    """The attitude of a level vehicle heading ``yaw_rad`` (a turn about z)."""
    return (math.cos(0.5 * yaw_rad), 0.0, 0.0, math.sin(0.5 * yaw_rad))


def quaternion_product(a: Quaternion, b: Quaternion) -> Quaternion:
    """The Hamilton product ``a b`` (the rotation ``b``, then ``a``)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def attitude_enu_flu(roll_rad: float, pitch_rad: float, yaw_ned_rad: float) -> Quaternion:
    """The vehicle's attitude as ours (body FLU to world ENU) from MAVLink's ``ATTITUDE``
    (roll, pitch, yaw: body FRD to world NED, ZYX Euler angles)."""
    def half(angle: float) -> tuple[float, float]:
        return math.cos(0.5 * angle), math.sin(0.5 * angle)

    (cr, sr), (cp, sp), (cy, sy) = half(roll_rad), half(pitch_rad), half(yaw_ned_rad)
    ned_frd = (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
               cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)
    return quaternion_product(quaternion_product(Q_ENU_FROM_NED, ned_frd), Q_FRD_FROM_FLU)
