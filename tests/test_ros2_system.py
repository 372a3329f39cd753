"""The onboard node flying ROS 2 (SPEC §9 "ROS 2"): a master's set point through a real node
(``haptic.vehicle.onboard_node`` with ``[onboard] autopilot = "ros2"``) to the Twist a ROS 2
peer receives, guarded by the node's own LaserScans; a node whose scans stop; garbage and
floods on the scan topic; the ROS 2 robot double (``sim_device.ros2_robot``); and ``haptic sim
--vehicle ros2`` end to end.

The ROS 2 side is ``sim_device.ros2_double.Ros2Double`` (its wire written independently of the
adapter's); the Twists it gets are also decoded here with rosbags on its own session. Every
session is on 127.0.0.1 with multicast scouting off, and every session, thread and process a
test starts is ended by it. Waits are on conditions with generous deadlines; the assertions
are on what was sent and received, not on how fast.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore
from test_link import running
from zenoh_util import endpoint, free_port, link, start_run, wait_for

from ebsm.boundary import build_boundary
from ebsm.guard import MODULATED, SENSOR_STALE, guard
from ebsm.params import EbsmParams
from firmware_iface import rmw_zenoh as rz
from firmware_iface.vehicle_messages import MAX_BEAMS
from haptic.config import Config, load_all
from haptic.link.master import MasterLink
from haptic.loop import LoopState, Setpoint
from haptic.scenario import vehicle_scenario
from haptic.vehicle import onboard_node
from onboard.node import OnboardNode
from onboard.ros2 import Ros2Vehicle
from onboard.ros2_params import Ros2Params
from sim_device.ros2_double import Ros2Double
from sim_device.ros2_robot import RobotOptions, Ros2Robot

TS = get_typestore(Stores.ROS2_JAZZY)
ATTACHMENT = struct.Struct("<qqB16s")
FAN_BEAMS = 1081
FAN_INC = 1.5 * math.pi / (FAN_BEAMS - 1)
FAN_MIN = -0.75 * math.pi
WAIT_S = 20.0
"""Deadline of every wait (a slow, busy machine is fine; a hang is not)."""
DELIVERY_ALLOWANCE_S = 0.5
"""Time a scan may take from the double's put to the node's poll on a busy machine."""

NODE_TOML = """
[ebsm]
d_sf = 0.8
v_max = 0.5

[onboard]
autopilot = "ros2"
setpoint_timeout_s = {setpoint_timeout_s}
response_s = 0  # the guard on the scan as it is: the command it gives is computed here

[ros2]
connect = "{connect}"
listen = "{listen}"
"""


def fan(obstacle_m: float) -> np.ndarray:
    """A 270-degree LaserScan's ranges: one return ``obstacle_m`` straight ahead, else free."""
    r = np.full(FAN_BEAMS, np.inf)
    r[FAN_BEAMS // 2] = obstacle_m
    return r


def node_config(tmp_path: Path, double_port: int, setpoint_timeout_s: float = 0.3) -> Config:
    """The node's config: the ROS 2 adapters, a zenoh peer listening on a free port and
    connecting to the double."""
    path = tmp_path / "vehicle.toml"
    path.write_text(NODE_TOML.format(connect=endpoint(double_port), listen=endpoint(free_port()),
                                     setpoint_timeout_s=setpoint_timeout_s))
    return load_all([str(path)])


def ahead_m(node: OnboardNode) -> float:
    """The range straight ahead in the node's newest scan (nan before the first)."""
    reading = node.sensor.reading()
    if reading is None:
        return math.nan
    scan = reading.scan
    return float(scan.ranges_m[0, int(np.argmin(np.abs(scan.grid.azimuth_rad)))])


class TwistLog:
    """Every Twist on the double's ``/cmd_vel`` key, decoded here with rosbags: (sequence
    number, source timestamp ns, linear velocity)."""

    def __init__(self, double: Ros2Double) -> None:
        self.twists: list[tuple[int, int, tuple[float, float, float]]] = []
        self._cond = threading.Condition()
        self._sub = double.session.declare_subscriber(double.cmd_key, self._on)

    def _on(self, sample: Any) -> None:
        seq, stamp, _, _ = ATTACHMENT.unpack(sample.attachment.to_bytes())
        m = TS.deserialize_cdr(sample.payload.to_bytes(), rz.TWIST)
        with self._cond:
            self.twists.append((seq, stamp, (m.linear.x, m.linear.y, m.linear.z)))
            self._cond.notify_all()

    def wait(self, cond: Any, timeout_s: float = WAIT_S) -> bool:
        """True once ``cond(twists)`` holds."""
        with self._cond:
            return self._cond.wait_for(lambda: cond(self.twists), timeout_s)

    def close(self) -> None:
        self._sub.undeclare()


class ScanStream:
    """Publishes ``ranges`` from the double at ``rate_hz`` in a thread until :meth:`stop`;
    ``last_start_ns`` is the wall-clock time just before the last publish began."""

    def __init__(self, double: Ros2Double, ranges: np.ndarray, rate_hz: float = 40.0) -> None:
        self.double, self.ranges, self.period = double, ranges, 1.0 / rate_hz
        self.last_start_ns = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="scans", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            self.last_start_ns = time.time_ns()
            self.double.publish_scan(self.ranges, FAN_MIN, FAN_INC)
            if self._stop.wait(self.period):
                return

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        assert not self._thread.is_alive()


class Offerer:
    """Offers the master link a constant set point ``v_star`` at ``rate_hz`` (a new one each
    time, as the haptic loop does)."""

    def __init__(self, master: MasterLink, v_star: tuple[float, float, float],
                 rate_hz: float = 100.0) -> None:
        self.master, self.v, self.period = master, np.array(v_star), 1.0 / rate_hz
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="offerer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self.master.offer(Setpoint(time.monotonic(), self.v, self.v, LoopState.OK, False))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        assert not self._thread.is_alive()


@contextlib.contextmanager
def ros2_node(tmp_path: Path, setpoint_timeout_s: float = 0.3
              ) -> Iterator[tuple[OnboardNode, Ros2Double, str]]:
    """The double (a peer listening on a free port), the onboard node (its ROS 2 adapter a
    peer connected to the double, its master side listening on another free port) running in
    a thread; yields them and the node's master endpoint."""
    double_port = free_port()
    double = Ros2Double(listen=endpoint(double_port)).start()
    try:
        cfg = node_config(tmp_path, double_port, setpoint_timeout_s)
        assert cfg.ros2.mode == "peer"
        link_ep = endpoint(free_port())
        node = onboard_node(cfg, listen=link_ep)
        assert isinstance(node.sensor, Ros2Vehicle) and node.sensor is node.autopilot
        with running(node):
            yield node, double, link_ep
    finally:
        double.stop()


# --- a: a master's set point, guarded by the node's own LaserScans, out as a Twist -----------


def test_a_set_point_through_the_node_is_guarded_by_its_laserscan_and_zeroed_when_scans_stop(
    tmp_path: Path,
) -> None:
    # the set point stays fresh for 1.5 s, so that in this test only the scan timeout zeroes
    # the command (a starved master thread cannot)
    with ros2_node(tmp_path, setpoint_timeout_s=1.5) as (node, double, link_ep):
        ebsm = node.ebsm
        want = _guarded_command(ebsm)
        assert want == pytest.approx((0.30, 0.0, 0.0), abs=0.01)  # 0.5 sqrt(1 - (1.6/2)^2)

        def guarded(v: tuple[float, float, float]) -> bool:
            return bool(np.allclose(v, want, rtol=0.0, atol=1e-9))

        log = TwistLog(double)
        assert double.wait_scan_subscriber(WAIT_S)
        scans = ScanStream(double, fan(1.2))
        try:
            with MasterLink(link(connect=link_ep), 7, ebsm=ebsm) as master:
                assert wait_for(lambda: master.has_control, WAIT_S)
                offer = Offerer(master, (0.5, 0.0, 0.0))
                try:
                    assert log.wait(lambda tw: any(guarded(t[2]) for t in tw)), log.twists[-3:]
                    assert wait_for(lambda: (s := master.latest_state()) is not None
                                    and s[0].guard == MODULATED, WAIT_S)
                    # the scans stop; the master keeps asking for 0.5 m/s
                    scans.stop()
                    last_ns = scans.last_start_ns
                    timeout_ns = int(ebsm.scan_timeout * 1e9)
                    period_ns = int(1e9 / node.params.rate_hz)
                    late_ns = last_ns + timeout_ns + period_ns + int(DELIVERY_ALLOWANCE_S * 1e9)
                    assert log.wait(lambda tw: tw[-1][1] > late_ns + 5 * period_ns)
                    assert wait_for(lambda: (s := master.latest_state()) is not None
                                    and s[0].guard == SENSOR_STALE, WAIT_S)
                    assert node.counters.hover_events == 0  # the set point never timed out
                finally:
                    offer.stop()
        finally:
            scans.stop()
            log.close()
        twists = list(log.twists)
    assert double.lost == 0
    _assert_guarded_then_zeroed(twists, guarded, last_ns, last_ns + timeout_ns, late_ns)
    assert node.counters.guard[SENSOR_STALE] > 0 and node.counters.guard[MODULATED] > 0


def _guarded_command(ebsm: EbsmParams) -> tuple[float, ...]:
    """What the guard must command for 0.5 m/s forward: our own scan of the LaserScan the
    double sends (float32 on the wire), modulated with the same ebsm code."""
    assert (ebsm.d_sf, ebsm.v_max) == (0.8, 0.5)
    f32 = np.float32
    scan = rz.scan_from_laser_scan(float(f32(FAN_MIN)), float(f32(FAN_INC)),
                                   fan(1.2).astype(f32), float(f32(0.1)), 30.0)
    expected = guard(np.array([0.5, 0.0, 0.0]), build_boundary(scan, ebsm))
    assert expected.status == MODULATED
    return tuple(float(v) for v in expected.v_cmd)


def _assert_guarded_then_zeroed(twists: list, guarded: Callable[[Any], bool], last_ns: int,
                                timeout_at_ns: int, late_ns: int) -> None:
    """The Twists of one publisher, all received in order (sequence numbers n, n + 1, ...),
    never more than the guard allows (zero, or the guarded value), the guarded value flown on
    the last scan (``last_ns``) and then zero for good: not before the scan timeout counted
    from it, and by ``late_ns`` (one step and a delivery allowance later)."""
    seqs = [t[0] for t in twists]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    for t in twists:
        assert t[2] == (0.0, 0.0, 0.0) or guarded(t[2]), t
    last = max(i for i, t in enumerate(twists) if guarded(t[2]))
    assert twists[last][1] >= last_ns
    zero = twists[last + 1]
    assert timeout_at_ns - 5_000_000 <= zero[1] <= late_ns, (zero[1] - last_ns) / 1e9
    assert all(t[2] == (0.0, 0.0, 0.0) for t in twists[last + 1:])


# --- c: garbage and floods on the scan topic ---------------------------------------------------


def _laser_scan_cdr(ranges: np.ndarray, intensities: np.ndarray, angle_min: float = 0.0,
                    angle_increment: float = 0.1) -> bytes:
    t = TS.types
    header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=1, nanosec=2),
                                      frame_id="laser")
    n = ranges.size
    msg = t[rz.LASER_SCAN](header=header, angle_min=angle_min,
                           angle_max=angle_min + angle_increment * max(n - 1, 0),
                           angle_increment=angle_increment, time_increment=0.0, scan_time=0.1,
                           range_min=0.1, range_max=30.0, ranges=ranges.astype(np.float32),
                           intensities=intensities.astype(np.float32))
    return bytes(TS.serialize_cdr(msg, rz.LASER_SCAN))


def test_c_garbage_and_floods_are_counted_and_the_node_keeps_guarding(tmp_path: Path) -> None:
    with ros2_node(tmp_path) as (node, double, _):
        adapter = node.sensor
        assert isinstance(adapter, Ros2Vehicle)
        assert double.wait_scan_subscriber(WAIT_S)
        double.publish_scan(fan(3.0), FAN_MIN, FAN_INC)
        assert wait_for(lambda: ahead_m(node) == pytest.approx(3.0), WAIT_S)
        gid = b"\xab" * 16
        seq = iter(range(1, 10**6))

        def att() -> bytes:
            return ATTACHMENT.pack(next(seq), time.time_ns(), 16, gid)

        good = _laser_scan_cdr(np.ones(4), np.zeros(0))
        cases: list[tuple[str, Any]] = [
            ("LaserScan CDR unreadable (SerdeError)",
             lambda: double.publish_raw(rz.CDR_LE_HEADER + b"\xff" * 40, att())),
            ("LaserScan CDR header invalid", lambda: double.publish_raw(b"garbage!", att())),
            ("attachment missing", lambda: double.publish_raw(good, None)),
            ("attachment length is not 33 bytes", lambda: double.publish_raw(good, b"\x01\x02")),
            ("angle_increment not finite",
             lambda: double.publish_scan(np.ones(5), 0.0, math.nan, angle_max_rad=0.4)),
            ("ranges empty", lambda: double.publish_scan(np.zeros(0), 0.0, 0.1)),
            ("intensities length differs from ranges",
             lambda: double.publish_raw(_laser_scan_cdr(np.ones(5), np.ones(3)), att())),
            ("more beams than a scan may have (65536)",
             lambda: double.publish_scan(np.ones(MAX_BEAMS + 1), 0.0, 1e-5)),
        ]
        twists = double.twist_count
        for reason, send in cases:
            send()
            assert wait_for(lambda r=reason: adapter.rejected.get(r) == 1, WAIT_S), \
                (reason, adapter.rejected)
        assert adapter.rejected == {reason: 1 for reason, _ in cases}
        assert ahead_m(node) == pytest.approx(3.0)  # no garbage became a scan
        assert double.wait_twists(twists + 5, WAIT_S)  # still publishing the whole time
        # a flood: 2000 small scans back to back, far faster than the node polls its ring of
        # 8; the ones overwritten are counted as dropped (gaps in the sequence numbers)
        flood = _laser_scan_cdr(np.full(10, 5.0), np.zeros(0), -0.45, 0.1)
        for _ in range(2000):
            double.publish_raw(flood, att())
        double.publish_scan(fan(2.5), FAN_MIN, FAN_INC)  # after the flood, the newest
        assert wait_for(lambda: ahead_m(node) == pytest.approx(2.5), WAIT_S)
        assert 0 < adapter.dropped <= 2000 - 1
        assert adapter.stats()["ros2"]["ring full at poll"] >= 1
        assert adapter.rejected == {reason: 1 for reason, _ in cases}
        # the node goes on guarding: a return inside d_sf, no master: it backs away (Lemma 2)
        twists = double.twist_count
        stream = ScanStream(double, fan(0.5))
        try:
            assert wait_for(lambda: (t := double.latest_twist) is not None
                            and t.linear_mps[0] < -0.1, WAIT_S)
        finally:
            stream.stop()
        assert double.twist_count > twists and double.rejected == {}
    summary = node.summary()
    assert summary["autopilot"]["kind"] == "ros2"
    assert summary["autopilot"]["ros2_rejected"] == {reason: 1 for reason, _ in cases}
    assert summary["autopilot"]["ros2"]["dropped"] == adapter.dropped


# --- the ROS 2 robot double ----------------------------------------------------------------


ROBOT_SCENE = """
name = "{name}"
duration = {duration}
dt = 0.002
dims = 2

[ebsm]
d_sf = 0.8

[scanner]
fov_deg = 360.0
beams = 360
rate_hz = 40.0
rows = {rows}
{el}

[vehicle]
position = [{x0}, 0.0]
yaw_deg = 180.0

[[world.obstacles]]
kind = "point"
position = [0.0, 0.0]

[operator]
v_ref = [[0.0, 0.5, 0.0]]
"""


def scene(tmp_path: Path, name: str = "static", duration: float = 6.0, x0: float = 1.3,
          rows: int = 1) -> Path:
    """A short static scene: a point obstacle at the origin, the vehicle ``x0`` from it
    facing it, the pilot at full speed toward it."""
    path = tmp_path / f"{name}.toml"
    path.write_text(ROBOT_SCENE.format(name=name, duration=duration, x0=x0, rows=rows,
                                       el="fov_el_deg = 30.0" if rows > 1 else ""))
    return path


def test_the_robot_double_refuses_a_scanner_with_rows(tmp_path: Path) -> None:
    sc = vehicle_scenario(load_all([str(scene(tmp_path, rows=3))]))
    with pytest.raises(ValueError, match="LaserScan is planar"):
        Ros2Robot(sc, listen=endpoint(free_port()))
    proc = subprocess.run([sys.executable, "-m", "haptic.cli", "ros2-sim", "--scenario",
                           str(scene(tmp_path, "rows", rows=3)), "--listen",
                           endpoint(free_port()), "--duration", "1"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "planar" in proc.stderr, proc.stderr


def test_the_robot_double_scans_its_world_flies_twists_and_stops_when_they_stop(
    tmp_path: Path,
) -> None:
    sc = vehicle_scenario(load_all([str(scene(tmp_path, x0=2.0))]))
    sc = dataclasses.replace(sc, vehicle=dataclasses.replace(sc.vehicle, yaw_deg=90.0))
    port = free_port()
    robot = Ros2Robot(sc, listen=endpoint(port), options=RobotOptions(cmd_vel_timeout_s=0.5))
    thread, out = start_run(robot.run, "robot")
    # the onboard adapter as the ROS side: a client reading the scans and sending Twists
    adapter = Ros2Vehicle(Ros2Params(connect=endpoint(port)), scan_timeout_s=0.5)
    try:
        assert wait_for(lambda: robot.ready.is_set() or "error" in out, WAIT_S), out
        adapter.open()
        assert adapter.session is not None, adapter.stats()

        def polled(cond: Any) -> bool:
            return wait_for(lambda: (adapter.poll(time.monotonic(), 0.02), cond())[1], WAIT_S)

        assert polled(lambda: adapter.reading() is not None), adapter.stats()
        k = _beam_to_the_obstacle(adapter.reading().scan)
        assert robot.state()["command_body"] is None  # nothing flown before a command
        assert polled(lambda: adapter.status().offboard)  # the robot subscribes to /cmd_vel

        def flying() -> bool:  # 0.2 m/s forward (body): north in the world
            adapter.command(np.array([0.2, 0.0, 0.0]), time.monotonic())
            time.sleep(0.02)
            v = robot.state()["velocity"]
            return math.isclose(v[1], 0.2, abs_tol=1e-9) and abs(v[0]) < 1e-9

        assert wait_for(flying, WAIT_S), robot.state()
        # one last command: it arrives at this simulated time or later
        seen = robot.stats()["twists"]
        sent_t = robot.state()["t"]
        adapter.command(np.array([0.2, 0.0, 0.0]), time.monotonic())
        assert wait_for(lambda: robot.stats()["twists"] > seen, WAIT_S)
        # the commands stop: the robot stops after its cmd_vel timeout (simulated time)
        assert wait_for(lambda: robot.state()["command_body"] is None, WAIT_S)
        state = robot.state()
        assert state["t"] - sent_t >= 0.5 and robot.stats()["cmd_vel_timeouts"] == 1
        assert wait_for(lambda: robot.state()["velocity"] == [0.0, 0.0, 0.0], WAIT_S)
        assert state["position"][1] > 0.0  # it went north
        # the robot's scans saw it move: the obstacle is farther now
        assert polled(lambda: adapter.reading().scan.ranges_m[0, k] > 2.0 + 1e-3)
    finally:
        adapter.close()  # its close sends a last zero Twist
        robot.stop()
        thread.join(10.0)
    assert not thread.is_alive() and "error" not in out, out.get("error")
    s = out["ros2"]
    assert s["twists"] >= 2 and s["twists_flown"] >= 1 and s["twists_rejected"] == {}
    assert s["cmd_vel_timeouts"] == 1 and s["twists_not_finite"] == 0
    assert s["world_started_s"] is not None and s["scans_published"] > 0
    assert out["path_length"] > 0.0 and not out["collision"]
    assert out["min_distance"] == pytest.approx(2.0, abs=1e-6)
    assert out["loop"]["steps"] > 0


def _beam_to_the_obstacle(r: Any) -> int:
    """The beam of the robot double's first scan that sees the obstacle: 360 beams from -pi,
    the obstacle 2 m west of a robot at (2, 0) heading north, so on its left, at azimuth
    +90 degrees (REP 103)."""
    assert r.grid.azimuth_rad.size == 360 and r.grid.full_circle
    k = int(np.argmin(np.where(np.isfinite(r.ranges_m[0]), r.ranges_m[0], np.inf)))
    assert math.degrees(r.grid.azimuth_rad[k]) == pytest.approx(90.0, abs=1.0)
    assert r.ranges_m[0, k] == pytest.approx(2.0, abs=1e-5)
    return k


# --- b: haptic sim --vehicle ros2 ------------------------------------------------------------


def test_b_haptic_sim_flies_the_ros2_robot_double_to_d_sf(tmp_path: Path) -> None:
    # joystick, master, zenoh, haptic vehicle (ROS 2 adapters, a zenoh client) and haptic
    # ros2-sim (a zenoh peer on a free port): LaserScans in, guarded Twists out
    path = scene(tmp_path, duration=6.0, x0=1.3)
    proc = subprocess.run([sys.executable, "-m", "haptic.cli", "sim", "--headless", "--json",
                           "--vehicle", "ros2", "--scenario", str(path), "--duration", "6"],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert not summary["collision"]
    assert summary["min_distance"] >= 0.8 - 0.05
    assert math.hypot(*summary["final_position"][:2]) == pytest.approx(0.8, abs=0.05)
    autopilot = summary["autopilot"]
    assert autopilot["kind"] == "ros2" and autopilot["mode"] == "Twist"
    assert autopilot["ros2_rejected"] == {} and autopilot["ros2"]["commands sent"] > 50
    double = autopilot["double"]
    assert double["twists_flown"] > 50 and double["scans_published"] > 50
    assert double["twists_rejected"] == {} and double["twists_lost"] == 0
    assert double["world_started_s"] is not None and double["odometry_published"] > 100
    # the node read the robot's Odometry: its response identification had velocity samples
    assert autopilot["ros2"]["odometry"] > 100 and autopilot["ros2_rejected"] == {}
    assert autopilot["response"]["samples"] > 0, autopilot["response"]
    assert summary["guard"]["steps"]["modulated"] > 0
    assert summary["vehicle_link"]["setpoints"] > 0 and summary["link"]["control"] == "granted"
