"""ROS 2 through rmw_zenoh's wire, without a ROS install (SPEC §9 "ROS 2"): key expressions,
liveliness tokens, the per-sample attachment, CDR payloads (``rosbags``) and LaserScan to scan.

Pure functions and small frozen dataclasses; nothing here opens a session. The facts come
from rmw_zenoh_cpp's sources (``liveliness_utils.cpp``, ``attachment_helpers.cpp``, ``qos.cpp``,
``type_support_common.cpp``) and its ``docs/design.md``, as released for Jazzy, Kilted and
Rolling:

- data key ``<domain>/<topic without one leading and one trailing '/'>/<pkg>::msg::dds_::<T>_/
  RIHS01_<hash>``; inner slashes of the topic stay real ``/``;
- liveliness ``@ros2_lv/<domain>/<zid>/<nid>/<id>/<NN|MP|MS>/<enclave>/<ns>/<node>[/<topic>/
  <type>/<hash>/<qos>]`` with every ``/`` inside a field mangled to ``%``;
- attachment, 33 bytes: int64 LE sequence number (from 1), int64 LE source timestamp (ns since
  the UNIX epoch), the byte 16 (the gid's length prefix), the 16-byte gid (a hash of the
  entity's liveliness token, see :func:`gid`);
- payload: CDR with its 4-byte encapsulation header ``00 01 00 00`` (little-endian).

A LaserScan is in its sensor's frame, taken as the body frame (FLU, REP 103: angles
counterclockwise from x forward); its values follow REP 117 like our scans.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math
import re
import struct
from collections.abc import Sequence
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_typestore

from ebsm.geometry import FULL_CIRCLE_TOL_RAD, TWO_PI, ScanGrid
from ebsm.scan import Scan
from firmware_iface.frames import wrap_pi
from firmware_iface.vehicle_messages import ANGLE_SLACK_RAD, MAX_BEAMS, MIN_ANGLE_STEP_RAD

ADMIN_SPACE = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"
ENTITY_KINDS = (NODE, PUBLISHER, SUBSCRIPTION)
DOMAIN_ID_MAX = 232
DEFAULT_ENCLAVE = "/"
GID_BYTES = 16
ATTACHMENT = struct.Struct(f"<qqB{GID_BYTES}s")
"""sequence number, source timestamp (ns), gid length (always 16), gid: 33 bytes."""
CDR_LE_HEADER = b"\x00\x01\x00\x00"
LASER_SCAN = "sensor_msgs/msg/LaserScan"
TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
CMD_VEL_TYPES = {"Twist": TWIST, "TwistStamped": TWIST_STAMPED}
"""``[ros2] cmd_vel_type`` -> the ROS type."""
HUMBLE_HASH = "TypeHashNotSupported"
"""What Humble's rmw_zenoh writes in the hash slot (its keys never match Jazzy's)."""

# rmw enums (ros2/rmw types.h) and rmw_zenoh's QoS defaults (qos.cpp)
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
AUTOMATIC = 1
DEFAULT_DEPTH = 42
DURATION_INFINITE = (9223372036, 854775807)
"""RMW_DURATION_INFINITE as (sec, nsec)."""

_OLD_ATTACHMENT_START = b"\x0fsequence_number"
_ZID = re.compile(r"^[1-9a-f][0-9a-f]{0,31}$")
_NAME_TOKEN = re.compile(r"^[A-Za-z0-9_]+$")
_NODE_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_INT32_MAX = 2**31 - 1


class WireError(ValueError):
    """Input that rmw_zenoh's wire cannot carry or that cannot be read; the message is one
    fixed line (a rejection reason that can be counted)."""


# --- names and keys ---------------------------------------------------------------------------


def _tokens_problem(name: str, what: str) -> str | None:
    tokens = name.split("/")[1:]
    if not all(_NAME_TOKEN.match(t) for t in tokens):
        return (f"{what} must be /-separated tokens of letters, digits and _, without empty "
                f"tokens or a trailing /, got {name!r}")
    if tokens and tokens[0][0].isdigit():
        return f"{what} must not start with a digit, got {name!r}"
    return None


def namespace_problem(namespace: str) -> str | None:
    """Why ``namespace`` is no ROS 2 namespace ("" and "/" are the root), or None."""
    if namespace in ("", "/"):
        return None
    if not namespace.startswith("/"):
        return f'namespace must be "" or start with /, got {namespace!r}'
    return _tokens_problem(namespace, "namespace")


def node_name_problem(name: str) -> str | None:
    """Why ``name`` is no ROS 2 node name, or None."""
    ok = bool(_NODE_NAME.match(name))
    return None if ok else f"node name must be letters, digits and _ (not first), got {name!r}"


def topic_problem(topic: str) -> str | None:
    """Why ``topic`` is no ROS 2 topic name (absolute, or relative to the namespace), or None."""
    if not topic or topic == "/":
        return f"topic name must not be empty, got {topic!r}"
    if topic.startswith("~"):
        return f"private topic names (~) are not supported, got {topic!r}"
    return _tokens_problem(topic if topic.startswith("/") else "/" + topic, "topic name")


def _checked(problem: str | None) -> None:
    if problem:
        raise WireError(problem)


def resolve_topic(namespace: str, topic: str) -> str:
    """The fully-qualified name of ``topic`` in ``namespace`` (``scan`` in ``/robot1`` is
    ``/robot1/scan``; an absolute name stays); WireError for invalid names."""
    _checked(namespace_problem(namespace))
    _checked(topic_problem(topic))
    if topic.startswith("/"):
        return topic
    return namespace.rstrip("/") + "/" + topic


def strip_slashes(name: str) -> str:
    """``name`` without one leading and one trailing ``/`` (rmw_zenoh's ``strip_slashes``)."""
    start = 1 if name.startswith("/") else 0
    end = len(name) - 1 if name.endswith("/") and len(name) > start else len(name)
    return name[start:end]


def mangle(name: str) -> str:
    """A name as one liveliness chunk: every ``/`` becomes ``%`` (nothing else changes)."""
    return name.replace("/", "%")


def dds_type_name(ros_type: str) -> str:
    """``std_msgs/msg/String`` -> ``std_msgs::msg::dds_::String_`` (the key's type chunk)."""
    parts = ros_type.split("/")
    if len(parts) != 3 or not all(parts):
        raise WireError("type name must be pkg/msg/Name")
    pkg, sub, name = parts
    return f"{pkg}::{sub}::dds_::{name}_"


@functools.cache
def typestore() -> Any:
    """The rosbags type store used for hashes and CDR (Jazzy's definitions; the hashes of the
    types used here are the same from Humble to Lyrical)."""
    return get_typestore(Stores.ROS2_JAZZY)


@functools.cache
def type_hash(ros_type: str) -> str:
    """``RIHS01_<64 hex>`` of a ROS type, from rosbags."""
    try:
        return str(typestore().hash_rihs01(ros_type))
    except Exception as exc:  # rosbags raises its own errors for unknown types
        raise WireError(f"type {ros_type} unknown to rosbags ({type(exc).__name__})") from None


def _domain(domain_id: int) -> int:
    if not isinstance(domain_id, int) or not 0 <= domain_id <= DOMAIN_ID_MAX:
        raise WireError(f"domain id must be an integer in 0..{DOMAIN_ID_MAX}")
    return domain_id


def topic_key(domain_id: int, topic: str, ros_type: str, namespace: str = "") -> str:
    """The zenoh key expression of ``topic`` (resolved in ``namespace``) carrying ``ros_type``:
    ``<domain>/<topic>/<pkg>::msg::dds_::<T>_/RIHS01_<hash>``."""
    fq = strip_slashes(resolve_topic(namespace, topic))
    return f"{_domain(domain_id)}/{fq}/{dds_type_name(ros_type)}/{type_hash(ros_type)}"


def topic_key_any_hash(domain_id: int, topic: str, ros_type: str, namespace: str = "") -> str:
    """:func:`topic_key` with ``*`` in the hash chunk: a receiver tolerant of publishers that
    write another hash (Humble's placeholder); the hash is then checked per sample."""
    return topic_key(domain_id, topic, ros_type, namespace).rsplit("/", 1)[0] + "/*"


# --- QoS and liveliness tokens ----------------------------------------------------------------


def _duration_str(value: tuple[int, int] | None) -> str:
    sec, nsec = DURATION_INFINITE if value is None or value == (0, 0) else value
    a = "" if sec == DURATION_INFINITE[0] else str(sec)
    b = "" if nsec == DURATION_INFINITE[1] else str(nsec)
    return f"{a},{b}"


@dataclasses.dataclass(frozen=True)
class Qos:
    """A QoS profile as rmw_zenoh puts it in a token (rmw enum values; durations (sec, nsec),
    None for infinite); the defaults are rclcpp's ``QoS(10)``."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 10
    deadline: tuple[int, int] | None = None
    lifespan: tuple[int, int] | None = None
    liveliness: int = AUTOMATIC
    lease: tuple[int, int] | None = None

    def keyexpr(self) -> str:
        """The token's QoS chunk: each component empty where it equals rmw_zenoh's default
        (reliable, volatile, keep last 42, infinite durations, automatic liveliness)."""
        rel = "" if self.reliability in (0, RELIABLE, 3) else str(self.reliability)
        dur = "" if self.durability in (0, VOLATILE, 3) else str(self.durability)
        hist = "" if self.history in (0, KEEP_LAST, 3) else str(self.history)
        depth = "" if self.depth in (0, DEFAULT_DEPTH) else str(self.depth)
        liv = "" if self.liveliness in (0, AUTOMATIC, 4) else str(self.liveliness)
        return (f"{rel}:{dur}:{hist},{depth}:{_duration_str(self.deadline)}:"
                f"{_duration_str(self.lifespan)}:{liv},{_duration_str(self.lease)}")


SENSOR_DATA_QOS = Qos(reliability=BEST_EFFORT, depth=5)
"""rclcpp's SensorDataQoS: what scanners publish; a subscription with it matches reliable and
best-effort publishers alike."""
DEFAULT_QOS = Qos()


@dataclasses.dataclass(frozen=True)
class NodeInfo:
    """A ROS node as its liveliness tokens name it: domain, the zenoh session id (``str`` of
    the session's zid), the node's entity id, namespace, name and SROS enclave."""

    domain_id: int
    zid: str
    node_id: int
    namespace: str
    name: str
    enclave: str = DEFAULT_ENCLAVE

    def __post_init__(self) -> None:
        _domain(self.domain_id)
        if not _ZID.match(self.zid):
            raise WireError("zid must be lowercase hex without leading zeros (str of a ZenohId)")
        if self.node_id < 0:
            raise WireError("node id must be >= 0")
        _checked(namespace_problem(self.namespace))
        _checked(node_name_problem(self.name))
        if not self.enclave.startswith("/"):
            raise WireError("enclave must start with /")

    @property
    def fq_namespace(self) -> str:
        """The namespace as rcl gives it (the root is ``/``)."""
        return self.namespace or "/"


def node_token(node: NodeInfo) -> str:
    """The node's liveliness token: ``@ros2_lv/<d>/<zid>/<nid>/<nid>/NN/<enclave>/<ns>/<name>``."""
    return "/".join((ADMIN_SPACE, str(node.domain_id), node.zid, str(node.node_id),
                     str(node.node_id), NODE, mangle(node.enclave), mangle(node.fq_namespace),
                     mangle(node.name)))


def endpoint_token(node: NodeInfo, entity_id: int, kind: str, topic: str, ros_type: str,
                   qos: Qos = DEFAULT_QOS) -> str:
    """The liveliness token of a publisher (``MP``) or subscription (``MS``) of ``node`` on
    ``topic`` (resolved in the node's namespace)."""
    if kind not in (PUBLISHER, SUBSCRIPTION):
        raise WireError("endpoint kind must be MP or MS")
    if entity_id < 0:
        raise WireError("entity id must be >= 0")
    fq = resolve_topic(node.namespace, topic)
    return "/".join((ADMIN_SPACE, str(node.domain_id), node.zid, str(node.node_id),
                     str(entity_id), kind, mangle(node.enclave), mangle(node.fq_namespace),
                     mangle(node.name), mangle(fq), dds_type_name(ros_type),
                     mangle(type_hash(ros_type)), qos.keyexpr()))


def discovery_key(domain_id: int) -> str:
    """Where a domain's liveliness tokens live (rmw_zenoh's graph subscription)."""
    return f"{ADMIN_SPACE}/{_domain(domain_id)}/**"


# --- gid --------------------------------------------------------------------------------------


def gid(token: str) -> bytes:
    """The 16-byte gid of the entity whose liveliness token is ``token``: BLAKE2b-128 of the
    token (standard library, the same on every machine). rmw_zenoh_cpp takes XXH3-128 of the
    same token; receivers use a gid only to tell publishers apart, so any stable, unique hash
    serves, and a second hashing library is not worth it."""
    return hashlib.blake2b(token.encode(), digest_size=GID_BYTES).digest()


# --- attachment -------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Attachment:
    """What rmw_zenoh attaches to every sample: the publisher's sequence number (from 1), the
    source timestamp (ns since the UNIX epoch, wall clock) and the publisher's 16-byte gid."""

    sequence_number: int
    source_timestamp_ns: int
    gid: bytes


def encode_attachment(att: Attachment) -> bytes:
    """The 33 attachment bytes; WireError when a field does not fit."""
    if len(att.gid) != GID_BYTES:
        raise WireError("gid must be 16 bytes")
    try:
        return ATTACHMENT.pack(att.sequence_number, att.source_timestamp_ns, GID_BYTES,
                               bytes(att.gid))
    except struct.error:
        raise WireError("attachment field out of int64 range") from None


def decode_attachment(raw: bytes | bytearray | memoryview | None) -> Attachment:
    """The attachment of a sample; WireError says in one line why it is not one (rmw_zenoh
    drops such samples)."""
    if raw is None:
        raise WireError("attachment missing")
    data = bytes(raw)
    if data.startswith(_OLD_ATTACHMENT_START):
        raise WireError("attachment in the old string-keyed format (rmw_zenoh before 0.2.4)")
    if len(data) != ATTACHMENT.size:
        raise WireError("attachment length is not 33 bytes")
    seq, stamp_ns, gid_len, gid_bytes = ATTACHMENT.unpack(data)
    if gid_len != GID_BYTES:
        raise WireError("attachment gid length is not 16")
    return Attachment(seq, stamp_ns, gid_bytes)


# --- CDR payloads -----------------------------------------------------------------------------


def _cdr(message: object, ros_type: str) -> bytes:
    return bytes(typestore().serialize_cdr(message, ros_type))


def _uncdr(payload: bytes | bytearray | memoryview, ros_type: str, what: str) -> Any:
    data = bytes(payload)
    if len(data) < 4 or data[0] != 0 or data[1] not in (0, 1):
        raise WireError(f"{what} CDR header invalid")
    try:
        return typestore().deserialize_cdr(data, ros_type)
    except Exception as exc:  # rosbags: SerdeError, and numpy or struct errors on garbage
        raise WireError(f"{what} CDR unreadable ({type(exc).__name__})") from None


def _header(stamp_ns: int, frame_id: str) -> Any:
    types = typestore().types
    sec, nsec = divmod(int(stamp_ns), 10**9)
    if not -_INT32_MAX - 1 <= sec <= _INT32_MAX:
        raise WireError("stamp out of builtin_interfaces/Time range")
    return types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame_id)


def _stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 10**9 + int(header.stamp.nanosec)


@dataclasses.dataclass(frozen=True, eq=False)
class LaserScanMsg:
    """A ``sensor_msgs/msg/LaserScan`` as plain values: beam ``i`` at ``angle_min_rad + i *
    angle_increment_rad`` (counterclockwise), REP 117 ranges (float64 copies)."""

    stamp_ns: int
    frame_id: str
    angle_min_rad: float
    angle_max_rad: float
    angle_increment_rad: float
    time_increment_s: float
    scan_time_s: float
    range_min_m: float
    range_max_m: float
    ranges_m: np.ndarray
    intensities: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))


def encode_laser_scan(msg: LaserScanMsg) -> bytes:
    """The CDR payload (with its header) of a LaserScan."""
    types = typestore().types
    m = types[LASER_SCAN](
        header=_header(msg.stamp_ns, msg.frame_id),
        angle_min=float(msg.angle_min_rad), angle_max=float(msg.angle_max_rad),
        angle_increment=float(msg.angle_increment_rad),
        time_increment=float(msg.time_increment_s), scan_time=float(msg.scan_time_s),
        range_min=float(msg.range_min_m), range_max=float(msg.range_max_m),
        ranges=np.asarray(msg.ranges_m, dtype=np.float32).reshape(-1),
        intensities=np.asarray(msg.intensities, dtype=np.float32).reshape(-1),
    )
    return _cdr(m, LASER_SCAN)


def decode_laser_scan(payload: bytes | bytearray | memoryview) -> LaserScanMsg:
    """A LaserScan from its CDR payload; WireError (one line) for anything unreadable."""
    m = _uncdr(payload, LASER_SCAN, "LaserScan")
    return LaserScanMsg(
        _stamp_ns(m.header), str(m.header.frame_id), float(m.angle_min), float(m.angle_max),
        float(m.angle_increment), float(m.time_increment), float(m.scan_time),
        float(m.range_min), float(m.range_max), np.asarray(m.ranges, dtype=float).copy(),
        np.asarray(m.intensities, dtype=float).copy(),
    )


@dataclasses.dataclass(frozen=True)
class TwistMsg:
    """A ``geometry_msgs/msg/Twist`` (or ``TwistStamped`` with ``stamp_ns`` and ``frame_id``):
    linear velocity (m/s) and angular velocity (rad/s), in the frame the topic says (body FLU
    for ``/cmd_vel``)."""

    linear_mps: tuple[float, float, float]
    angular_radps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    stamp_ns: int | None = None
    frame_id: str = ""


def _vec3(types: dict[str, Any], v: Sequence[float]) -> Any:
    x, y, z = (float(c) for c in v)
    return types["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)


def encode_twist(msg: TwistMsg, stamped: bool = False) -> bytes:
    """The CDR payload of a Twist, or of a TwistStamped (``stamped``; its header from
    ``stamp_ns``, 0 when None, and ``frame_id``)."""
    types = typestore().types
    twist = types[TWIST](linear=_vec3(types, msg.linear_mps),
                         angular=_vec3(types, msg.angular_radps))
    if not stamped:
        return _cdr(twist, TWIST)
    header = _header(msg.stamp_ns or 0, msg.frame_id)
    return _cdr(types[TWIST_STAMPED](header=header, twist=twist), TWIST_STAMPED)


def decode_twist(payload: bytes | bytearray | memoryview, stamped: bool = False) -> TwistMsg:
    """A Twist (or TwistStamped) from its CDR payload; WireError for anything unreadable."""
    if stamped:
        m = _uncdr(payload, TWIST_STAMPED, "TwistStamped")
        t, stamp, frame = m.twist, _stamp_ns(m.header), str(m.header.frame_id)
    else:
        t, stamp, frame = _uncdr(payload, TWIST, "Twist"), None, ""
    lin = (float(t.linear.x), float(t.linear.y), float(t.linear.z))
    ang = (float(t.angular.x), float(t.angular.y), float(t.angular.z))
    return TwistMsg(lin, ang, stamp, frame)


@dataclasses.dataclass(frozen=True)
class OdometryMsg:
    """A ``nav_msgs/msg/Odometry`` as plain values (REP 105): the pose in ``frame_id`` (the
    odometry frame, ENU) and the twist in ``child_frame_id`` (the body, FLU), metres, m/s."""

    stamp_ns: int
    frame_id: str
    child_frame_id: str
    position_m: tuple[float, float, float]
    orientation_xyzw: tuple[float, float, float, float]
    linear_mps: tuple[float, float, float]
    angular_radps: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def yaw_rad(self) -> float:
        """The heading about z of the orientation (rad, counterclockwise from x)."""
        x, y, z, w = self.orientation_xyzw
        return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def encode_odometry(msg: OdometryMsg) -> bytes:
    """The CDR payload of an Odometry (covariances zero: unknown)."""
    types = typestore().types
    px, py, pz = (float(c) for c in msg.position_m)
    qx, qy, qz, qw = (float(c) for c in msg.orientation_xyzw)
    pose = types["geometry_msgs/msg/PoseWithCovariance"](
        pose=types["geometry_msgs/msg/Pose"](
            position=types["geometry_msgs/msg/Point"](x=px, y=py, z=pz),
            orientation=types["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw)),
        covariance=np.zeros(36))
    twist = types["geometry_msgs/msg/TwistWithCovariance"](
        twist=types[TWIST](linear=_vec3(types, msg.linear_mps),
                           angular=_vec3(types, msg.angular_radps)),
        covariance=np.zeros(36))
    m = types[ODOMETRY](header=_header(msg.stamp_ns, msg.frame_id),
                        child_frame_id=msg.child_frame_id, pose=pose, twist=twist)
    return _cdr(m, ODOMETRY)


def decode_odometry(payload: bytes | bytearray | memoryview) -> OdometryMsg:
    """An Odometry from its CDR payload; WireError for anything unreadable or not finite."""
    m = _uncdr(payload, ODOMETRY, "Odometry")
    p, q, v = m.pose.pose.position, m.pose.pose.orientation, m.twist.twist.linear
    a = m.twist.twist.angular
    values = tuple(float(c) for c in (p.x, p.y, p.z, q.x, q.y, q.z, q.w, v.x, v.y, v.z))
    if not all(math.isfinite(c) for c in values):
        raise WireError("Odometry not finite")
    return OdometryMsg(_stamp_ns(m.header), str(m.header.frame_id), str(m.child_frame_id),
                       values[0:3], values[3:7], values[7:10],
                       (float(a.x), float(a.y), float(a.z)))


# --- LaserScan -> our scan --------------------------------------------------------------------


def _fold(ranges_m: np.ndarray, beams: int, range_min_m: float) -> np.ndarray:
    """Beams a whole turn after an earlier one (to within half a step) share its bearing: fold
    them onto it, the nearest known return winning (``-inf`` first; NaN only where every
    folded beam is unknown)."""
    pad = (-ranges_m.size) % beams
    rows = np.concatenate((ranges_m, np.full(pad, np.nan))).reshape(-1, beams)
    with np.errstate(invalid="ignore"):
        unknown = np.isnan(rows) | (np.isfinite(rows) & (rows < range_min_m))
    out = np.fmin.reduce(np.where(unknown, np.nan, rows), axis=0)
    return np.where(np.isnan(out), rows[0], out)


def scan_from_laser_scan(angle_min_rad: float, angle_increment_rad: float,
                         ranges_m: np.ndarray | Sequence[float], range_min_m: float,
                         range_max_m: float) -> Scan:
    """Our planar scan (body frame, REP 117) of a LaserScan's fields; WireError says why a
    scan cannot be (no beams, too many, non-finite or degenerate angles, a fan past a full
    turn, absurd range limits).

    ``+inf`` (nothing within range), ``-inf`` (too close), ``NaN`` and values below
    ``range_min`` (unknown) pass as they are, the scan keeping ``range_min``; a finite value
    above ``range_max`` is "no return" and becomes ``+inf``, as ``max_distance + 1`` does in
    ``OBSTACLE_DISTANCE``. Beams that close a full turn onto the first ones (a fan from -pi to
pi inclusive) are folded onto them, the nearest return winning.
    """
    r = np.asarray(ranges_m, dtype=float).reshape(-1)
    n = r.size
    if n == 0:
        raise WireError("ranges empty")
    if n > MAX_BEAMS:
        raise WireError("more beams than a scan may have (65536)")
    if not math.isfinite(angle_min_rad):
        raise WireError("angle_min not finite")
    if not math.isfinite(angle_increment_rad):
        raise WireError("angle_increment not finite")
    if not (math.isfinite(range_min_m) and range_min_m >= 0.0):
        raise WireError("range_min invalid")
    if not (math.isfinite(range_max_m) and range_max_m > range_min_m):
        raise WireError("range_max invalid")
    step = abs(float(angle_increment_rad))
    if n > 1 and step < MIN_ANGLE_STEP_RAD:
        raise WireError("angle_increment degenerate (below 1e-5 rad)")
    if (n - 1) * step > TWO_PI + ANGLE_SLACK_RAD:
        raise WireError("fan beyond a full turn")
    first = float(angle_min_rad)
    if angle_increment_rad < 0.0:  # clockwise beams: ascending azimuths from the last one
        r = r[::-1]
        first += angle_increment_rad * (n - 1)
    with np.errstate(invalid="ignore"):
        r = np.where(np.isfinite(r) & (r > range_max_m), np.inf, r)
    if n > 1:  # beams within half a step of one a whole turn before share its bearing
        beams = min(n, math.ceil(TWO_PI / step - 0.5))
        if beams < n:
            r = _fold(r, beams, range_min_m)
            n = beams
    first = wrap_pi(first)
    if n > 1 and n * step >= TWO_PI - FULL_CIRCLE_TOL_RAD:  # a whole turn: start nearest -pi
        shift = math.floor((first + math.pi) / step + 1e-9) % n
        r, first = np.roll(r, shift), first - shift * step
        if first < -math.pi - 1e-9:
            r, first = np.roll(r, -1), first + step
    grid = ScanGrid(first + step * np.arange(n), np.zeros(1))
    return Scan(grid, r[None, :], float(range_min_m), float(range_max_m))


def scan_from_message(msg: LaserScanMsg) -> Scan:
    """:func:`scan_from_laser_scan` of a decoded LaserScan, also refusing a non-finite
    ``angle_max`` and intensities that are neither empty nor one per range."""
    if not math.isfinite(msg.angle_max_rad):
        raise WireError("angle_max not finite")
    if msg.intensities.size not in (0, msg.ranges_m.size):
        raise WireError("intensities length differs from ranges")
    return scan_from_laser_scan(msg.angle_min_rad, msg.angle_increment_rad, msg.ranges_m,
                                msg.range_min_m, msg.range_max_m)
