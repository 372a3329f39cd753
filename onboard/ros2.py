"""The ``ros2`` adapters of the onboard node: a ROS 2 system reached through rmw_zenoh's wire
with no ROS install (SPEC §9 "ROS 2"; the wire is ``firmware_iface.rmw_zenoh``).

- Sensor: ``sensor_msgs/msg/LaserScan`` on ``scan_topic``. The zenoh subscriber hands samples
  to a bounded ring (``zenoh.handlers.RingChannel``, no Python in zenoh's threads) that
  :meth:`Ros2Vehicle.poll` drains; a sample needs a valid rmw_zenoh attachment (as for any
  rmw_zenoh subscription), readable CDR and a scan that can be, or its rejection is counted by
  reason. A flood overflows the ring, which keeps the newest: the samples lost show as gaps in
  the publishers' sequence numbers and are counted as dropped.
- Autopilot: the guarded velocity as ``geometry_msgs/msg/Twist`` or ``TwistStamped`` on
  ``cmd_vel_topic`` at every :meth:`Ros2Vehicle.command`, body frame FLU (REP 103, which is
  ours), angular velocity zero, with the attachment (sequence number from 1, wall-clock source
  timestamp, the publisher's gid); and ``nav_msgs/msg/Odometry`` on ``odom_topic`` in (REP 105:
  the twist in the body frame, the pose in the odometry frame), the velocity the response
  identification reads (``onboard.response``).
- Graph: liveliness tokens for the node, the subscription and the publisher, so that
  ``ros2 node list`` and ``ros2 topic list`` see us.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from ebsm.scan import Scan
from firmware_iface import rmw_zenoh as rz
from firmware_iface.zenoh_session import endpoints
from onboard.adapters import (
    ARMED_UNKNOWN,
    AutopilotAdapter,
    AutopilotStatus,
    Reading,
    ReopeningAdapter,
    SensorAdapter,
    count,
)
from onboard.ros2_params import Ros2Params

SCAN_RING = 8
"""Samples the scan ring holds; more between two polls and the oldest are dropped."""
ODOM_RING = 8
"""Odometry samples held between two polls (the newest is read)."""
ODOM_TIMEOUT_S = 0.5
"""s, an Odometry older than this says nothing of the robot's velocity now."""
MAX_TRACKED_PUBLISHERS = 64
"""Publisher gids whose sequence numbers are followed (a flood of forged gids stays bounded)."""
NODE_ID, SUBSCRIPTION_ID, PUBLISHER_ID, ODOM_ID = 0, 1, 2, 3


def zenoh_config(params: Ros2Params) -> zenoh.Config:
    """The adapter's zenoh config: client of ``connect`` or peer listening on ``listen``,
    multicast scouting off."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(params.mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    for name in ("listen", "connect"):
        cfg.insert_json5(f"{name}/endpoints", json.dumps(endpoints(getattr(params, name))))
    return cfg


class Ros2Vehicle(ReopeningAdapter, SensorAdapter, AutopilotAdapter):
    """A ROS 2 robot over rmw_zenoh: LaserScans in (``sensor``) and the guarded velocity out
    (``autopilot``); one object may play both roles or either one."""

    def __init__(self, params: Ros2Params, scan_timeout_s: float = 0.2, sensor: bool = True,
                 autopilot: bool = True, clock: Callable[[], float] = time.monotonic,
                 wall_clock_ns: Callable[[], int] = time.time_ns) -> None:
        self.params = params
        self.scan_timeout_s = scan_timeout_s
        self.is_sensor = sensor
        self.is_autopilot = autopilot
        self.clock = clock
        self.wall_clock_ns = wall_clock_ns
        self.cmd_type = rz.CMD_VEL_TYPES[params.cmd_vel_type]
        self.stamped = self.cmd_type == rz.TWIST_STAMPED
        self.scan_key = rz.topic_key_any_hash(params.domain_id, params.scan_topic, rz.LASER_SCAN,
                                              params.namespace)
        self.cmd_key = rz.topic_key(params.domain_id, params.cmd_vel_topic, self.cmd_type,
                                    params.namespace)
        self._scan_hashes = (rz.type_hash(rz.LASER_SCAN), rz.HUMBLE_HASH)
        self.counts: dict[str, int] = {}
        self.rejected: dict[str, int] = {}
        self.tokens: list[str] = []
        self._session: Any = None
        self._entities: list[Any] = []
        self._sub: Any = None
        self._pub: Any = None
        self._gid = b""
        self._pub_seq = 1
        self._last_seq: dict[bytes, int] = {}
        self._scan: Scan | None = None
        self._scan_s = -math.inf
        self._seq = -1
        self._now = clock()
        self._matched = False
        self._note = ""
        self.odom_key = (rz.topic_key_any_hash(params.domain_id, params.odom_topic, rz.ODOMETRY,
                                               params.namespace) if params.odom_topic else "")
        self._odom_sub: Any = None
        self._odom: rz.OdometryMsg | None = None
        self._odom_s = -math.inf
        self._odom_seq = -1

    # --- lifecycle ------------------------------------------------------------------------

    def open(self) -> None:
        """Open the zenoh session and declare the subscription, the publisher and the tokens;
        a failure (no router yet) is noted, counted and retried in :meth:`poll`."""
        try:
            session = zenoh.open(zenoh_config(self.params))
        except zenoh.ZError as exc:
            self._note = f"cannot open the zenoh session: {exc}".splitlines()[0]
            count(self.counts, "open failures")
            return
        self._session = session
        try:
            self._declare(session)
        except BaseException:
            self.close()
            raise
        self._note = ""

    def _declare(self, session: zenoh.Session) -> None:
        p = self.params
        node = rz.NodeInfo(p.domain_id, str(session.info.zid()), NODE_ID, p.namespace,
                           p.node_name)
        tokens = [rz.node_token(node)]
        if self.is_sensor:
            self._sub = session.declare_subscriber(self.scan_key,
                                                   zenoh.handlers.RingChannel(SCAN_RING))
            self._entities.append(self._sub)
            tokens.append(rz.endpoint_token(node, SUBSCRIPTION_ID, rz.SUBSCRIPTION,
                                            p.scan_topic, rz.LASER_SCAN, rz.SENSOR_DATA_QOS))
        if self.is_autopilot and self.odom_key:
            self._odom_sub = session.declare_subscriber(self.odom_key,
                                                        zenoh.handlers.RingChannel(ODOM_RING))
            self._entities.append(self._odom_sub)
            tokens.append(rz.endpoint_token(node, ODOM_ID, rz.SUBSCRIPTION, p.odom_topic,
                                            rz.ODOMETRY, rz.DEFAULT_QOS))
        if self.is_autopilot:
            mp = rz.endpoint_token(node, PUBLISHER_ID, rz.PUBLISHER, p.cmd_vel_topic,
                                   self.cmd_type, rz.DEFAULT_QOS)
            self._gid = rz.gid(mp)
            self._pub = session.declare_publisher(
                self.cmd_key, reliability=zenoh.Reliability.RELIABLE,
                congestion_control=zenoh.CongestionControl.DROP)
            self._entities.append(self._pub)
            tokens.append(mp)
        live = session.liveliness()
        self._entities += [live.declare_token(t) for t in tokens]
        self.tokens = tokens

    def close(self) -> None:
        """A last zero velocity (when publishing), then undeclare and close; safe twice."""
        if self._pub is not None:
            with contextlib.suppress(Exception):
                self._publish(np.zeros(3))
        for e in reversed(self._entities):
            with contextlib.suppress(Exception):
                e.undeclare()
        self._entities, self._sub, self._pub, self._odom_sub = [], None, None, None
        session, self._session = self._session, None
        self._close_counted(session)

    # --- receiving ------------------------------------------------------------------------

    def poll(self, now_s: float, dt_s: float) -> None:
        self._now = now_s
        if self._reconnecting(self._session, now_s):
            return
        if self._pub is not None:
            self._matched = bool(self._pub.matching_status.matching)
        if self._odom_sub is not None:
            self._take_odometry(now_s)
        if self._sub is None:
            return
        newest: Scan | None = None
        taken = 0
        while taken < SCAN_RING and (sample := self._sub.try_recv()) is not None:
            taken += 1
            scan = self._take(sample)
            if scan is not None:
                newest = scan
        if taken == SCAN_RING:
            count(self.counts, "ring full at poll")
        if newest is not None:
            self._scan, self._scan_s = newest, now_s
            self._seq += 1
            count(self.counts, "scans")

    def _take(self, sample: zenoh.Sample) -> Scan | None:
        """The scan of one sample, None (and the reason counted) when it has none."""
        if str(sample.key_expr).rsplit("/", 1)[-1] not in self._scan_hashes:
            count(self.rejected, "type hash differs")
            return None
        att = sample.attachment
        try:
            a = rz.decode_attachment(None if att is None else att.to_bytes())
        except rz.WireError as exc:
            count(self.rejected, str(exc))
            return None
        self._follow(a)
        try:
            return rz.scan_from_message(rz.decode_laser_scan(sample.payload.to_bytes()))
        except rz.WireError as exc:
            count(self.rejected, str(exc))
            return None

    def _take_odometry(self, now_s: float) -> None:
        """The newest readable Odometry since the last poll (rejections counted by reason)."""
        newest = None
        taken = 0
        while taken < ODOM_RING and (sample := self._odom_sub.try_recv()) is not None:
            taken += 1
            try:
                rz.decode_attachment(None if sample.attachment is None
                                     else sample.attachment.to_bytes())
                newest = rz.decode_odometry(sample.payload.to_bytes())
            except rz.WireError as exc:
                count(self.rejected, f"odometry: {exc}")
        if newest is not None:
            self._odom, self._odom_s = newest, now_s
            self._odom_seq += 1
            count(self.counts, "odometry")

    def _follow(self, a: rz.Attachment) -> None:
        """Count the samples a publisher's sequence numbers say were lost (ring overflow or
        the network)."""
        last = self._last_seq.pop(a.gid, None)
        if last is not None:
            if a.sequence_number > last + 1:
                count(self.counts, "dropped", a.sequence_number - last - 1)
            elif a.sequence_number <= last:
                count(self.counts, "sequence restarted")
        elif len(self._last_seq) >= MAX_TRACKED_PUBLISHERS:
            self._last_seq.pop(next(iter(self._last_seq)))
        self._last_seq[a.gid] = a.sequence_number

    @property
    def session(self) -> Any:
        """The zenoh session while open (None otherwise)."""
        return self._session

    @property
    def dropped(self) -> int:
        """Samples lost before :meth:`poll` took them (gaps in sequence numbers)."""
        return self.counts.get("dropped", 0)

    def reading(self) -> Reading | None:
        if not self.is_sensor or self._scan is None:
            return None
        return Reading(self._scan, self._now - self._scan_s, self._seq)

    # --- sending --------------------------------------------------------------------------

    def _publish(self, v_body_mps: np.ndarray) -> None:
        stamp = self.wall_clock_ns()
        lin = (float(v_body_mps[0]), float(v_body_mps[1]), float(v_body_mps[2]))
        payload = rz.encode_twist(rz.TwistMsg(lin, (0.0, 0.0, 0.0), stamp,
                                              self.params.frame_id), self.stamped)
        att = rz.encode_attachment(rz.Attachment(self._pub_seq, stamp, self._gid))
        self._pub_seq += 1
        self._pub.put(payload, attachment=att)

    def command(self, v_body_mps: np.ndarray, now_s: float) -> None:
        """The guarded velocity as a Twist / TwistStamped, published at once."""
        if self._pub is None:
            return
        v = np.asarray(v_body_mps, dtype=float).reshape(3)
        if not np.all(np.isfinite(v)):
            v = np.zeros(3)
            count(self.counts, "zero sent: command not finite")
        try:
            self._publish(v)
        except zenoh.ZError:
            count(self.counts, "publish failures")
            return
        count(self.counts, "commands sent")

    def status(self) -> AutopilotStatus:
        """Kind ``ros2``; alive while scans are fresh (or, without the sensor role, while a
        subscriber listens on ``cmd_vel_topic``); ``offboard`` while one does."""
        if self.is_sensor:
            alive = self._scan is not None and self._now - self._scan_s < self.scan_timeout_s
        else:
            alive = self._matched
        odom = self._odom if self._now - self._odom_s < ODOM_TIMEOUT_S else None
        return AutopilotStatus(
            kind="ros2", alive=alive, mode=self.params.cmd_vel_type, armed=ARMED_UNKNOWN,
            offboard=self._matched, note=self._note,
            velocity_body=None if odom is None else odom.linear_mps, velocity_seq=self._odom_seq,
            position_world=None if odom is None else odom.position_m,
            yaw_world_rad=None if odom is None else odom.yaw_rad)

    def stats(self) -> dict[str, Any]:
        return {"ros2": dict(self.counts), "ros2_rejected": dict(self.rejected),
                "note": self._note}
