"""A ROS 2 double for tests: a LaserScan publisher and a ``/cmd_vel`` subscriber (Twist or
TwistStamped) on a real zenoh session, speaking rmw_zenoh's wire (SPEC §9 "ROS 2").

Its keys, liveliness tokens and attachments are written here from rmw_zenoh's sources, on
purpose independently of ``firmware_iface.rmw_zenoh`` (only the CDR comes from ``rosbags``), so
a test of the onboard adapter against it is not the adapter talking to itself. Like an
rmw_zenoh subscription it drops samples without a valid 33-byte attachment, and counts them.
"""

from __future__ import annotations

import ctypes
import dataclasses
import hashlib
import json
import math
import struct
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import zenoh
from rosbags.typesys import Stores, get_typestore

_TS = get_typestore(Stores.ROS2_JAZZY)
_ATTACHMENT = struct.Struct("<qqB16s")
_TYPES = {"Twist": "geometry_msgs/msg/Twist", "TwistStamped": "geometry_msgs/msg/TwistStamped"}
_SCAN_TYPE = "sensor_msgs/msg/LaserScan"
_ODOM_TYPE = "nav_msgs/msg/Odometry"
_QOS_RELIABLE_10 = "::,10:,:,:,,"


def _dds(ros_type: str) -> str:
    pkg, sub, name = ros_type.split("/")
    return f"{pkg}::{sub}::dds_::{name}_"


def _fq(namespace: str, topic: str) -> str:
    if topic.startswith("/"):
        return topic
    return (namespace.rstrip("/") or "") + "/" + topic


def _data_key(domain_id: int, fq_topic: str, ros_type: str) -> str:
    return f"{domain_id}/{fq_topic[1:]}/{_dds(ros_type)}/{_TS.hash_rihs01(ros_type)}"


class _H128(ctypes.Structure):
    _fields_ = (("lo", ctypes.c_uint64), ("hi", ctypes.c_uint64))


def _gid(token: str) -> bytes:
    """XXH3-128 of the token (low then high 64 bits, LE) when libxxhash is there, else a
    BLAKE2b stand-in (subscribers only tell publishers apart by it)."""
    data = token.encode()
    try:
        fn = ctypes.CDLL("libxxhash.so.0").XXH3_128bits
        fn.restype, fn.argtypes = _H128, (ctypes.c_char_p, ctypes.c_size_t)
        h = fn(data, len(data))
        return struct.pack("<QQ", h.lo, h.hi)
    except (OSError, AttributeError):
        return hashlib.blake2b(data, digest_size=16).digest()


@dataclasses.dataclass(frozen=True)
class TwistReceived:
    """A velocity command the double took: linear (m/s) and angular (rad/s) parts, the
    header of a TwistStamped, and the attachment's sequence number, timestamp and gid."""

    linear_mps: tuple[float, float, float]
    angular_radps: tuple[float, float, float]
    stamp_ns: int | None
    frame_id: str
    sequence_number: int
    source_timestamp_ns: int
    gid: bytes
    key: str


class Ros2Double:
    """A ROS 2 node on rmw_zenoh's wire: publishes LaserScans on ``scan_topic`` and takes
    ``cmd_vel_type`` messages on ``cmd_vel_topic``; :meth:`start` opens its session and
    declares its liveliness tokens, :meth:`stop` undoes it."""

    def __init__(self, connect: str = "", listen: str = "", domain_id: int = 0,
                 namespace: str = "", node_name: str = "ros2_double", scan_topic: str = "/scan",
                 cmd_vel_topic: str = "/cmd_vel", cmd_vel_type: str = "Twist",
                 frame_id: str = "laser", mode: str = "peer", odom_topic: str = "") -> None:
        if cmd_vel_type not in _TYPES:
            raise ValueError(f"cmd_vel_type must be Twist or TwistStamped, got {cmd_vel_type!r}")
        self.connect, self.listen, self.mode = connect, listen, mode
        self.domain_id = domain_id
        self.namespace = namespace
        self.node_name = node_name
        self.scan_fq = _fq(namespace, scan_topic)
        self.cmd_fq = _fq(namespace, cmd_vel_topic)
        self.cmd_type = _TYPES[cmd_vel_type]
        self.stamped = cmd_vel_type == "TwistStamped"
        self.frame_id = frame_id
        self.scan_key = _data_key(domain_id, self.scan_fq, _SCAN_TYPE)
        self.odom_fq = _fq(namespace, odom_topic) if odom_topic else ""
        self.odom_key = _data_key(domain_id, self.odom_fq, _ODOM_TYPE) if odom_topic else ""
        self._odom_pub: Any = None
        self._odom_gid = b""
        self._odom_seq = 0
        self.odometry_published = 0
        self.cmd_key = _data_key(domain_id, self.cmd_fq, self.cmd_type)
        self.tokens: list[str] = []
        self.scans_published = 0
        self.rejected: dict[str, int] = {}
        self.lost = 0
        self._session: Any = None
        self._entities: list[Any] = []
        self._pub: Any = None
        self._gid = b""
        self._seq = 0
        self._cond = threading.Condition()
        self._twists = 0
        self._latest: TwistReceived | None = None
        self._last_seq: dict[bytes, int] = {}
        self._matched = threading.Event()

    # --- lifecycle --------------------------------------------------------------------------

    def _config(self) -> zenoh.Config:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(self.mode))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("listen/endpoints", json.dumps(
            [e.strip() for e in self.listen.split(",") if e.strip()]))
        cfg.insert_json5("connect/endpoints", json.dumps(
            [e.strip() for e in self.connect.split(",") if e.strip()]))
        return cfg

    def start(self) -> Ros2Double:
        """Open the session, declare the node, its publisher and subscription (and their
        tokens, node id 0, entity ids 1 and 2, as rmw_zenoh numbers them per session)."""
        self._session = zenoh.open(self._config())
        s = self._session
        zid = str(s.info.zid())
        ns = (self.namespace or "/").replace("/", "%")
        base = f"@ros2_lv/{self.domain_id}/{zid}/0"
        node = f"%/{ns}/{self.node_name}"
        scan_hash, cmd_hash = _TS.hash_rihs01(_SCAN_TYPE), _TS.hash_rihs01(self.cmd_type)
        self.tokens = [
            f"{base}/0/NN/{node}",
            f"{base}/1/MP/{node}/{self.scan_fq.replace('/', '%')}/{_dds(_SCAN_TYPE)}/"
            f"{scan_hash}/{_QOS_RELIABLE_10}",
            f"{base}/2/MS/{node}/{self.cmd_fq.replace('/', '%')}/{_dds(self.cmd_type)}/"
            f"{cmd_hash}/{_QOS_RELIABLE_10}",
        ]
        self._gid = _gid(self.tokens[1])
        self._pub = s.declare_publisher(self.scan_key, reliability=zenoh.Reliability.RELIABLE,
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        self._matched.clear()
        listener = self._pub.declare_matching_listener(self._on_matching)
        self._entities = [self._pub, listener, s.declare_subscriber(self.cmd_key, self._on_cmd)]
        if self.odom_key:
            self.tokens.append(
                f"{base}/3/MP/{node}/{self.odom_fq.replace('/', '%')}/{_dds(_ODOM_TYPE)}/"
                f"{_TS.hash_rihs01(_ODOM_TYPE)}/{_QOS_RELIABLE_10}")
            self._odom_gid = _gid(self.tokens[-1])
            self._odom_pub = s.declare_publisher(self.odom_key,
                                                 congestion_control=zenoh.CongestionControl.DROP)
            self._entities.append(self._odom_pub)
        self._entities += [s.liveliness().declare_token(t) for t in self.tokens]
        return self

    def stop(self) -> None:
        """Undeclare everything and close the session; safe to call twice."""
        for e in reversed(self._entities):
            e.undeclare()
        self._entities = []
        self._pub = self._odom_pub = None
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> Ros2Double:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def session(self) -> Any:
        """The zenoh session while started (None otherwise)."""
        return self._session

    @property
    def zid(self) -> str:
        """The session's zenoh id (as in its tokens)."""
        return str(self._session.info.zid())

    # --- publishing scans -------------------------------------------------------------------

    def publish_scan(self, ranges_m: Sequence[float] | np.ndarray,
                     angle_min_rad: float = -0.75 * math.pi,
                     angle_increment_rad: float | None = None, range_min_m: float = 0.1,
                     range_max_m: float = 30.0, stamp_ns: int | None = None,
                     angle_max_rad: float | None = None) -> int:
        """Publish one LaserScan (REP 117 ranges, beam ``i`` at ``angle_min + i * increment``;
        the increment defaults to a 270-degree fan); returns its sequence number."""
        r = np.asarray(ranges_m, dtype=np.float32).reshape(-1)
        if angle_increment_rad is None:
            angle_increment_rad = 1.5 * math.pi / max(r.size - 1, 1)
        if angle_max_rad is None:
            angle_max_rad = angle_min_rad + angle_increment_rad * max(r.size - 1, 0)
        now = time.time_ns() if stamp_ns is None else stamp_ns
        t = _TS.types
        msg = t[_SCAN_TYPE](
            header=t["std_msgs/msg/Header"](
                stamp=t["builtin_interfaces/msg/Time"](sec=now // 10**9, nanosec=now % 10**9),
                frame_id=self.frame_id),
            angle_min=angle_min_rad, angle_max=angle_max_rad,
            angle_increment=angle_increment_rad, time_increment=0.0, scan_time=0.1,
            range_min=range_min_m, range_max=range_max_m, ranges=r,
            intensities=np.zeros(0, dtype=np.float32))
        payload = bytes(_TS.serialize_cdr(msg, _SCAN_TYPE))
        self._seq += 1
        self.publish_raw(payload, _ATTACHMENT.pack(self._seq, time.time_ns(), 16, self._gid))
        self.scans_published += 1
        return self._seq

    def publish_odometry(self, position_m: Sequence[float], yaw_rad: float,
                         velocity_body_mps: Sequence[float], stamp_ns: int | None = None) -> int:
        """Publish one Odometry (REP 105: pose in ``odom``, ENU; twist in ``base_link``, the
        body frame FLU); returns its sequence number."""
        if self._odom_pub is None:
            raise RuntimeError("the double has no odometry topic")
        now = time.time_ns() if stamp_ns is None else stamp_ns
        t = _TS.types
        px, py, pz = (float(c) for c in position_m)
        vx, vy, vz = (float(c) for c in velocity_body_mps)
        msg = t[_ODOM_TYPE](
            header=t["std_msgs/msg/Header"](
                stamp=t["builtin_interfaces/msg/Time"](sec=now // 10**9, nanosec=now % 10**9),
                frame_id="odom"),
            child_frame_id="base_link",
            pose=t["geometry_msgs/msg/PoseWithCovariance"](
                pose=t["geometry_msgs/msg/Pose"](
                    position=t["geometry_msgs/msg/Point"](x=px, y=py, z=pz),
                    orientation=t["geometry_msgs/msg/Quaternion"](
                        x=0.0, y=0.0, z=math.sin(0.5 * yaw_rad), w=math.cos(0.5 * yaw_rad))),
                covariance=np.zeros(36)),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](
                twist=t["geometry_msgs/msg/Twist"](
                    linear=t["geometry_msgs/msg/Vector3"](x=vx, y=vy, z=vz),
                    angular=t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)),
                covariance=np.zeros(36)))
        self._odom_seq += 1
        self._odom_pub.put(bytes(_TS.serialize_cdr(msg, _ODOM_TYPE)), attachment=_ATTACHMENT.pack(
            self._odom_seq, time.time_ns(), 16, self._odom_gid))
        self.odometry_published += 1
        return self._odom_seq

    def _on_matching(self, status: Any) -> None:
        if status.matching:
            self._matched.set()
        else:
            self._matched.clear()

    def wait_scan_subscriber(self, timeout_s: float) -> bool:
        """True once some subscriber matches the scan key (so a scan published now is
        heard), False after ``timeout_s``."""
        return self._matched.wait(timeout_s)

    def publish_raw(self, payload: bytes, attachment: bytes | None) -> None:
        """Put any bytes on the scan key (garbage, floods, foreign attachments)."""
        if self._pub is None:
            raise RuntimeError("the double is not started")
        if attachment is None:
            self._pub.put(payload)
        else:
            self._pub.put(payload, attachment=attachment)

    # --- taking velocity commands -----------------------------------------------------------

    def _reject(self, reason: str) -> None:
        with self._cond:
            self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        att = sample.attachment
        if att is None:
            self._reject("no attachment")
            return
        raw = att.to_bytes()
        if len(raw) != _ATTACHMENT.size or raw[16] != 16:
            self._reject("bad attachment")
            return
        seq, stamp, _, gid = _ATTACHMENT.unpack(raw)
        try:
            m = _TS.deserialize_cdr(sample.payload.to_bytes(), self.cmd_type)
        except Exception:
            self._reject("bad CDR")
            return
        tw = m.twist if self.stamped else m
        header = (int(m.header.stamp.sec) * 10**9 + int(m.header.stamp.nanosec),
                  str(m.header.frame_id)) if self.stamped else (None, "")
        got = TwistReceived(
            (float(tw.linear.x), float(tw.linear.y), float(tw.linear.z)),
            (float(tw.angular.x), float(tw.angular.y), float(tw.angular.z)),
            header[0], header[1], seq, stamp, gid, str(sample.key_expr))
        with self._cond:
            last = self._last_seq.get(gid)
            if last is not None and seq > last + 1:
                self.lost += seq - last - 1
            self._last_seq[gid] = seq
            self._latest = got
            self._twists += 1
            self._cond.notify_all()

    @property
    def latest_twist(self) -> TwistReceived | None:
        """The newest velocity command taken, None before the first."""
        with self._cond:
            return self._latest

    @property
    def twist_count(self) -> int:
        """How many velocity commands were taken."""
        with self._cond:
            return self._twists

    def wait_twists(self, count: int, timeout_s: float) -> bool:
        """True once ``count`` commands were taken in all, False after ``timeout_s``."""
        with self._cond:
            return self._cond.wait_for(lambda: self._twists >= count, timeout_s)

    def graph(self, timeout_s: float = 2.0) -> list[str]:
        """The liveliness tokens of the domain (what ``ros2 node list`` / ``topic list``
        build on), sorted."""
        replies = self._session.liveliness().get(f"@ros2_lv/{self.domain_id}/**",
                                                  timeout=timeout_s)
        return sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)


def run(connect: str = "tcp/127.0.0.1:7447", listen: str = "", domain_id: int = 0,
        namespace: str = "", scan_topic: str = "/scan", cmd_vel_topic: str = "/cmd_vel",
        cmd_vel_type: str = "Twist", obstacle_m: float = 1.2, fov_deg: float = 270.0,
        beams: int = 1081, rate_hz: float = 10.0, duration_s: float | None = None,
        stop: threading.Event | None = None) -> dict[str, Any]:
    """Serve as a scanner seeing one return ``obstacle_m`` straight ahead (every other beam
    free) at ``rate_hz`` until ``duration_s`` or ``stop``; the summary of what it did and got."""
    stop = stop or threading.Event()
    fov = math.radians(fov_deg)
    ranges = np.full(beams, np.inf)
    ranges[beams // 2] = obstacle_m
    inc = fov / beams if fov_deg >= 360.0 else fov / max(beams - 1, 1)
    a0 = -math.pi if fov_deg >= 360.0 else -fov / 2.0
    end = math.inf if duration_s is None else time.monotonic() + duration_s
    with Ros2Double(connect, listen, domain_id, namespace, scan_topic=scan_topic,
                    cmd_vel_topic=cmd_vel_topic, cmd_vel_type=cmd_vel_type) as double:
        next_s = time.monotonic()
        while not stop.is_set() and time.monotonic() < end:
            double.publish_scan(ranges, a0, inc)
            next_s += 1.0 / rate_hz
            stop.wait(max(0.0, min(next_s, end) - time.monotonic()))
        last = double.latest_twist
        return {"scans": double.scans_published, "twists": double.twist_count,
                "lost": double.lost, "rejected": dict(double.rejected),
                "last_twist": None if last is None else {
                    "linear_mps": list(last.linear_mps), "angular_radps": list(last.angular_radps),
                    "sequence_number": last.sequence_number}}
