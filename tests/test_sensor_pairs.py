"""Any sensor with any autopilot (SPEC §9; issue 19): a ROS 2 lidar's LaserScan guarding a
MAVLink flight controller, the most common real build, end to end.

The node is ``haptic.vehicle.onboard_node`` with ``[onboard] autopilot = "mavlink"`` and
``sensor = "ros2"``: its LaserScans come from ``sim_device.ros2_double.Ros2Double`` over
rmw_zenoh's wire, its autopilot is a pymavlink peer on 127.0.0.1 that speaks as an ArduCopter
in GUIDED, in the air (HEARTBEAT, ATTITUDE, EXTENDED_SYS_STATE) and records what it gets. A
master offers 0.5 m/s forward. The peer must receive the guarded velocity, rotated into NED by
its yaw, and the lidar's ranges as OBSTACLE_DISTANCE (the autopilot's second layer). Every
session, socket and thread the test starts is ended by it.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_link import running
from test_ros2_system import WAIT_S, Offerer, ScanStream, _guarded_command, fan
from zenoh_util import endpoint, free_port, link, wait_for

from ebsm.params import EbsmParams
from firmware_iface import mavlink_link as ml
from firmware_iface.frames import body_flu_to_ned
from firmware_iface.mavlink_ranges import scan_from_obstacle_distance
from haptic.config import load_all
from haptic.link.master import MasterLink
from haptic.vehicle import free_udp_port, onboard_node
from onboard.mavlink import MavlinkVehicle
from onboard.ros2 import Ros2Vehicle
from sim_device.ros2_double import Ros2Double

YAW_NED = 0.5
"""rad, the peer's heading (clockwise from north)."""

NODE_TOML = """
[ebsm]
d_sf = 0.8
v_max = 0.5

[onboard]
autopilot = "mavlink"
sensor = "ros2"
setpoint_timeout_s = 1.5
response_s = 0  # the guard on the scan as it is: the command it gives is computed here

[mavlink]
url = "udpout:127.0.0.1:{port}"
setpoint_rate_hz = 20.0

[ros2]
connect = "{connect}"
listen = "{listen}"
"""


class ArduCopterPeer:
    """A pymavlink peer playing ArduCopter in GUIDED, hovering: HEARTBEAT at 2 Hz, ATTITUDE
    and EXTENDED_SYS_STATE (in the air) at 20 Hz, answering every COMMAND_LONG with ACCEPTED;
    it keeps every message it receives."""

    def __init__(self, port: int) -> None:
        self.conn = ml.connect(f"udpin:127.0.0.1:{port}", 1, 1)
        self.got: list[Any] = []
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="autopilot-peer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        mav, tick = self.conn.mav, 0
        while not self._stop.wait(0.05):
            if tick % 10 == 0:
                mav.heartbeat_send(ml.MAV_TYPE_QUADROTOR, ml.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                   ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | 128 | 8,
                                   ml.ARDUCOPTER_GUIDED, ml.MAV_STATE_ACTIVE)
            if tick > 0:  # udpin: nothing can be sent before the node has spoken
                mav.attitude_send(tick * 50, 0.0, 0.0, YAW_NED, 0.0, 0.0, 0.0)
                mav.extended_sys_state_send(0, 2)
            tick += 1
            while (m := self.conn.recv_match(blocking=False)) is not None:
                if m.get_type() == "COMMAND_LONG":
                    mav.command_ack_send(m.command, 0)
                with self._cond:
                    self.got.append(m)
                    self._cond.notify_all()

    def wait(self, cond: Any, timeout_s: float = WAIT_S) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: cond(list(self.got)), timeout_s)

    def of(self, kind: str) -> list[Any]:
        with self._cond:
            return [m for m in self.got if m.get_type() == kind]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        assert not self._thread.is_alive()
        self.conn.close()


def test_a_ros2_lidar_guards_a_mavlink_autopilot_and_feeds_its_proximity(
        tmp_path: Path) -> None:
    vx, vy, vz = _guarded_command(EbsmParams(d_sf=0.8, v_max=0.5))  # 0.30 m/s ahead
    want_ned = body_flu_to_ned((vx, vy, vz), YAW_NED)
    double_port, mav_port = free_port(), free_udp_port()
    double = Ros2Double(listen=endpoint(double_port)).start()
    peer = ArduCopterPeer(mav_port)
    try:
        path = tmp_path / "vehicle.toml"
        path.write_text(NODE_TOML.format(port=mav_port, connect=endpoint(double_port),
                                         listen=endpoint(free_port())))
        link_ep = endpoint(free_port())
        node = onboard_node(load_all([str(path)]), listen=link_ep)
        assert isinstance(node.sensor, Ros2Vehicle) and isinstance(node.autopilot,
                                                                   MavlinkVehicle)
        with running(node):
            assert double.wait_scan_subscriber(WAIT_S)
            scans = ScanStream(double, fan(1.2))
            try:
                with MasterLink(link(connect=link_ep), 7, ebsm=node.ebsm) as master:
                    assert wait_for(lambda: master.has_control, WAIT_S)
                    offer = Offerer(master, (0.5, 0.0, 0.0))
                    try:
                        def guarded(ms: list[Any]) -> bool:
                            return any(m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
                                       and np.allclose((m.vx, m.vy, m.vz), want_ned, atol=1e-4)
                                       for m in ms)

                        assert peer.wait(guarded), peer.of("SET_POSITION_TARGET_LOCAL_NED")[-3:]
                        assert peer.wait(lambda ms: any(m.get_type() == "OBSTACLE_DISTANCE"
                                                        for m in ms))
                    finally:
                        offer.stop()
            finally:
                scans.stop()
        stats = node.autopilot.stats()
    finally:
        peer.close()
        double.stop()
    od = peer.of("OBSTACLE_DISTANCE")[-1]
    assert od.frame == 12  # MAV_FRAME_BODY_FRD
    scan, _ = scan_from_obstacle_distance(od.distances, od.increment, od.increment_f,
                                          od.angle_offset, od.min_distance, od.max_distance,
                                          od.frame, None)
    ahead = scan.ranges_m[0, int(np.argmin(np.abs(scan.grid.azimuth_rad)))]
    assert ahead == pytest.approx(1.2, abs=0.011)  # the lidar's return, in whole cm
    # the node asked the autopilot for what it reads itself (no ranges: the lidar has them)
    asked = {int(m.param1) for m in peer.of("COMMAND_LONG") if m.command == 511}
    assert asked <= {30, 32, 245} and 132 not in asked and 330 not in asked
    assert stats["mavlink"]["obstacle_distance sent"] > 0

