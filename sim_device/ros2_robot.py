"""The ROS 2 robot double (SPEC §9 "ROS 2", ``haptic ros2-sim``): a simulated mobile robot or
copter with a planar laser scanner, speaking rmw_zenoh's wire as a ROS 2 base does, so that
``haptic vehicle`` with ``[onboard] autopilot = "ros2"`` can be flown and demonstrated without
ROS, a robot or a router (``haptic sim --vehicle ros2``).

It flies the scenario's world, scanner and vehicle (``sim_device``'s ``Scanner``, ``Vehicle`` and
``RunTracker``, as the MAVLink autopilot double does) and talks through the ROS 2 double
(:class:`sim_device.ros2_double.Ros2Double`), whose wire is written independently of the
onboard adapter's:

- ``sensor_msgs/msg/LaserScan`` on the scan topic at the scanner's rate (of simulated time),
  beam ``i`` at ``angle_min + i * angle_increment`` counterclockwise from x forward (REP 103),
  ranges as the scanner reports them (REP 117). A LaserScan is planar: a scanner with more than
  one row is refused.
- ``geometry_msgs/msg/Twist`` (or ``TwistStamped``) on the velocity topic: the linear part is
  the body velocity (FLU, REP 103), flown through the scenario's ``[vehicle] tracking`` (its
  lag); the heading is the scenario's fixed ``yaw_deg``, so the angular part is ignored
  (counted when not zero). A command older than ``cmd_vel_timeout_s`` means stop (velocity 0),
  as a base controller's ``cmd_vel`` timeout does (``diff_drive_controller``'s
  ``cmd_vel_timeout``, 0.5 s by default); a command that is not finite is refused (stop).

The physics runs in simulated time, paced by the wall clock like the autopilot double: each
step advances it by exactly ``1 / physics_hz``; a late loop runs its steps back to back to catch
up, and one more than ``max_lag_s`` behind re-anchors its clock (counted). With
``world_from_first_twist`` the scene's clock (its obstacles' motion) starts when the first
velocity command arrives, so that a scene plays out the same however long the node took to
come up. ``nav_msgs/msg/Odometry`` goes out on the odometry topic (REP 105: the pose in
``odom``, the twist in ``base_link``), what the onboard node identifies the robot's response
from. Simplifications: a point vehicle at the scanner's centre, a fixed heading, no TF
published.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from sim_device.closed_loop import Scenario, scenario_scanner, scenario_vehicle
from sim_device.pacing import PaceCounters, run_paced, run_ready, stopped_by_signals
from sim_device.ros2_double import Ros2Double, TwistReceived
from sim_device.summary import RunTracker
from sim_device.vehicle import yaw_matrix

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
"""Where ``haptic ros2-sim`` listens by default: where the onboard node's ``[ros2] connect``
looks for rmw_zenohd by default."""
DEFAULT_SCAN_HZ = 40.0
"""The LaserScan rate when the scenario's scanner has none (``rate_hz = 0``)."""


def _positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be > 0, got {value!r}")


@dataclasses.dataclass(frozen=True)
class RobotOptions:
    """How the robot double behaves, and the ROS 2 names it uses (the same as the onboard
    node's ``[ros2]``, whose keys these mirror).

    ``physics_hz``: the physics step (Hz of simulated time). ``scan_hz``: the LaserScan rate
    (0: the scenario's ``[scanner] rate_hz``, or :data:`DEFAULT_SCAN_HZ` when that is 0; at most
    ``physics_hz``). ``cmd_vel_timeout_s``: an older command means stop. ``max_lag_s``: a loop
    further behind re-anchors. ``world_from_first_twist``: the scene's clock starts at the
    first command, not at start. ``odom_topic``: ``nav_msgs/msg/Odometry`` out at ``odom_hz``
    (of simulated time; "" = none), the pose and the body velocity the vehicle flies.
    """

    physics_hz: float = 250.0
    scan_hz: float = 0.0
    cmd_vel_timeout_s: float = 0.5
    max_lag_s: float = 0.25
    world_from_first_twist: bool = True
    domain_id: int = 0
    namespace: str = ""
    node_name: str = "sim_robot"
    scan_topic: str = "/scan"
    cmd_vel_topic: str = "/cmd_vel"
    cmd_vel_type: str = "Twist"
    frame_id: str = "laser"
    odom_topic: str = "/odom"
    odom_hz: float = 50.0

    def __post_init__(self) -> None:
        for name in ("physics_hz", "cmd_vel_timeout_s", "max_lag_s", "odom_hz"):
            _positive(name, getattr(self, name))
        if not (math.isfinite(self.scan_hz) and 0.0 <= self.scan_hz <= self.physics_hz):
            raise ValueError(f"scan_hz must be in [0, physics_hz = {self.physics_hz}], got "
                             f"{self.scan_hz!r}")


@dataclasses.dataclass
class RobotCounters:
    """What the robot did and saw. ``twists`` counts the commands the double took (valid
    attachment and CDR); each ends as flown, ``twists_not_finite`` (refused: stop) or
    overtaken by a newer one before a physics step saw it (``twists_overtaken``)."""

    scans_published: int = 0
    scan_publish_errors: int = 0
    odometry_published: int = 0
    odometry_publish_errors: int = 0
    twists: int = 0
    twists_flown: int = 0
    twists_not_finite: int = 0
    twists_overtaken: int = 0
    angular_ignored: int = 0
    cmd_vel_timeouts: int = 0


class Ros2Robot:
    """The world, scanner and vehicle of ``scenario`` behind a :class:`Ros2Double` on
    ``connect`` / ``listen`` (a zenoh peer; give ``listen`` for the onboard node to reach it).

    :meth:`run` opens the double's session, sets ``ready`` and runs the physics loop until
    ``duration_s`` of simulated time have passed or :meth:`stop` is called (from any thread);
    :meth:`state` and :meth:`stats` may be called from any thread while it runs.
    ``stop_event``: an event of the caller's that stops it too (:meth:`stop` sets it).
    """

    def __init__(self, scenario: Scenario, connect: str = "", listen: str = DEFAULT_LISTEN,
                 options: RobotOptions | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 stop_event: threading.Event | None = None) -> None:
        opts = options or RobotOptions()
        sc = scenario
        if sc.scanner.rows > 1:
            raise ValueError(f"the scanner has {sc.scanner.rows} rows: a sensor_msgs/LaserScan "
                             "is planar (one row), so the ROS 2 robot double needs [scanner] "
                             "rows = 1")
        if not connect.strip() and not listen.strip():
            raise ValueError("the ROS 2 robot double needs an endpoint to listen on or to "
                             "connect to")
        self.scenario = sc
        self.options = opts
        self.clock = clock
        self.connect, self.listen = connect, listen
        self.double = Ros2Double(connect, listen, opts.domain_id, opts.namespace, opts.node_name,
                                 opts.scan_topic, opts.cmd_vel_topic, opts.cmd_vel_type,
                                 opts.frame_id, odom_topic=opts.odom_topic)
        s = sc.scanner
        self.scanner = scenario_scanner(sc)
        az = self.scanner.grid.azimuth_rad
        self.angle_min_rad = float(az[0])
        self.angle_increment_rad = float(az[1] - az[0]) if az.size > 1 else 0.0
        scan_hz = opts.scan_hz or s.rate_hz or DEFAULT_SCAN_HZ
        self.scan_hz = min(scan_hz, opts.physics_hz)
        self.dt_s = 1.0 / opts.physics_hz
        self.vehicle = scenario_vehicle(sc)
        self.yaw_rad = math.radians(sc.vehicle.yaw_deg)
        self._rot = yaw_matrix(self.yaw_rad)
        self.tracker = RunTracker(sc.world, self.vehicle.position_m, sc.ebsm.vehicle_radius)
        self.counters = RobotCounters()
        self.ready = threading.Event()
        self._stop = stop_event if stop_event is not None else threading.Event()
        self._lock = threading.Lock()
        self.t_s = 0.0
        self.pace = PaceCounters()
        self._world_t0: float | None = None if opts.world_from_first_twist else 0.0
        self._next_scan = 0
        self._next_odom = 0
        self._twists_seen = 0
        self._twist: TwistReceived | None = None
        self._twist_s = -math.inf
        self._command_body: np.ndarray | None = None  # the body velocity flown, None: stop

    # --- public ---------------------------------------------------------------------------

    def stop(self) -> None:
        """Ask :meth:`run` to return after the current step (thread-safe)."""
        self._stop.set()

    def world_time(self, t: float) -> float:
        """The scene's time at simulated time ``t``: from the start, or with
        ``world_from_first_twist`` from the first command (0 until then)."""
        t0 = self._world_t0
        return 0.0 if t0 is None else max(0.0, t - t0)

    def state(self) -> dict[str, Any]:
        """Simulated time, scene time, position and velocity (world ENU, m, m/s), the body
        velocity flown (null: stopped) and the true clearance."""
        with self._lock:
            cmd = self._command_body
            return {"t": self.t_s, "world_t": self.world_time(self.t_s),
                    "position": [float(v) for v in self.vehicle.position_m],
                    "velocity": [float(v) for v in self.vehicle.velocity_mps],
                    "command_body": None if cmd is None else [float(v) for v in cmd],
                    "clearance_m": float(self.tracker.clearance_m)}

    def stats(self) -> dict[str, Any]:
        """The counters (:class:`RobotCounters`), the double's (commands lost by sequence
        number, rejected by reason), the scan rate, when the scene's clock started (simulated
        time, null: not yet) and the last command taken."""
        with self._lock:
            out: dict[str, Any] = dataclasses.asdict(self.counters)
            last = self._twist
            out.update(
                scan_hz=self.scan_hz, scan_topic=self.double.scan_fq,
                cmd_vel_topic=self.double.cmd_fq, cmd_vel_type=self.options.cmd_vel_type,
                cmd_vel_timeout_s=self.options.cmd_vel_timeout_s,
                twists_lost=self.double.lost, twists_rejected=dict(self.double.rejected),
                world_started_s=self._world_t0,
                stopped=self._command_body is None,
                last_twist=None if last is None else {
                    "linear_mps": list(last.linear_mps),
                    "angular_radps": list(last.angular_radps),
                    "sequence_number": last.sequence_number})
            return out

    def run(self, duration_s: float | None = None,
            on_ready: Callable[[], None] | None = None) -> dict[str, Any]:
        """Fly for ``duration_s`` of simulated time (None: until :meth:`stop`); returns the run
        summary of SPEC §6 (``sim_device.summary.RunTracker``) plus ``ros2`` (:meth:`stats`)
        and ``loop`` (rate, steps, overruns, re-anchors). ``on_ready`` is called once the
        session is open. Session errors (``zenoh.ZError``: an endpoint in use) propagate."""
        self.double.start()
        try:
            run_ready(self.ready, on_ready, lambda: self._loop(duration_s))
        finally:
            self.double.stop()
        sc = self.scenario
        with self._lock:
            summary = self.tracker.summary(sc.name, sc.ebsm.shape, self.vehicle.position_m,
                                           self.vehicle.velocity_mps)
        summary["ros2"] = self.stats()
        summary["loop"] = self.pace.summary(self.options.physics_hz, self.t_s)
        return summary

    # --- the loop -------------------------------------------------------------------------

    def _loop(self, duration_s: float | None) -> None:
        run_paced(self._step, self.dt_s, duration_s, self._stop, self.clock,
                  self.options.max_lag_s, self.pace)

    def _step(self, t: float) -> None:
        """One physics step at simulated time ``t``: take the newest command, apply the
        timeout, publish a scan when one is due, then move the vehicle by one ``dt``."""
        with self._lock:
            self.t_s = t
            self._take_twist(t)
            if self._command_body is not None and t - self._twist_s > \
                    self.options.cmd_vel_timeout_s:
                self._command_body = None
                self.counters.cmd_vel_timeouts += 1
            target = self._target_world()
        if self._next_scan / self.scan_hz <= t + 1e-9:
            self._next_scan = math.floor(t * self.scan_hz + 1e-9) + 1
            self._publish_scan(t)
        odom_hz = min(self.options.odom_hz, self.options.physics_hz)
        if self.options.odom_topic and self._next_odom / odom_hz <= t + 1e-9:
            self._next_odom = math.floor(t * odom_hz + 1e-9) + 1
            self._publish_odometry()
        with self._lock:
            before = self.vehicle.position_m
            self.vehicle.step(target, self.dt_s)
            self.tracker.step(before, self.vehicle.position_m, self.vehicle.velocity_mps,
                              self.world_time(t + self.dt_s))
            self.t_s = t + self.dt_s

    def _take_twist(self, t: float) -> None:
        """The double's newest command, if one arrived since the last step (its arrival time
        is this step's, within one physics step of the truth)."""
        count = self.double.twist_count
        if count == self._twists_seen:
            return
        c = self.counters
        c.twists_overtaken += count - self._twists_seen - 1
        c.twists = count
        self._twists_seen = count
        tw = self.double.latest_twist
        if tw is None:
            return
        self._twist, self._twist_s = tw, t
        if self._world_t0 is None:
            self._world_t0 = t
        if any(a != 0.0 for a in tw.angular_radps):
            c.angular_ignored += 1
        v = np.array(tw.linear_mps, dtype=float)
        if not np.all(np.isfinite(v)):
            c.twists_not_finite += 1
            self._command_body = None
            return
        c.twists_flown += 1
        self._command_body = v

    def _target_world(self) -> np.ndarray:
        """The world (ENU) velocity the vehicle tracks: the command rotated by the heading,
        or zero (stop)."""
        cmd = self._command_body
        if cmd is None:
            return np.zeros(3)
        v = self._rot @ cmd
        if self.scenario.dims == 2:
            v[2] = 0.0  # a planar world: the vehicle stays in its plane
        return v

    def _publish_odometry(self) -> None:
        with self._lock:
            position = self.vehicle.position_m.copy()
            v_body = self._rot.T @ self.vehicle.velocity_mps
        try:
            self.double.publish_odometry(position, self.yaw_rad, v_body)
        except Exception:  # zenoh.ZError: the session is closing or the link is down
            self.counters.odometry_publish_errors += 1
            return
        self.counters.odometry_published += 1

    def _publish_scan(self, t: float) -> None:
        with self._lock:
            scan = self.scanner.scan(self.scenario.world, self.world_time(t),
                                     self.vehicle.position_m, self.yaw_rad)
        try:
            self.double.publish_scan(scan.ranges_m.reshape(-1), self.angle_min_rad,
                                     self.angle_increment_rad, self.scanner.range_min_m,
                                     self.scanner.range_max_m)
        except Exception:  # zenoh.ZError: the session is closing or the link is down
            self.counters.scan_publish_errors += 1
            return
        self.counters.scans_published += 1


def run_ros2_sim(scenario: Scenario, connect: str = "", listen: str = DEFAULT_LISTEN,
                 duration_s: float | None = None, options: RobotOptions | None = None,
                 ready_cb: Callable[[], None] | None = None, quiet: bool = False,
                 stop: threading.Event | None = None) -> dict[str, Any]:
    """``haptic ros2-sim``: run the robot double until ``duration_s`` of simulated time (None:
    until SIGINT or SIGTERM, which stop it cleanly when called from the main thread, or until
    ``stop`` is set from another thread); prints ``ros2-sim: ready, ...`` to stderr once its
    session is open (unless ``quiet``), then calls ``ready_cb``; returns the summary of
    :meth:`Ros2Robot.run`."""
    robot = Ros2Robot(scenario, connect, listen, options, stop_event=stop)

    def ready() -> None:
        if not quiet:
            where = ", ".join(e for e in (listen and f"listening on {listen}",
                                          connect and f"connected to {connect}") if e)
            print(f"ros2-sim: ready, {robot.double.scan_fq} and {robot.double.cmd_fq} "
                  f"({robot.options.cmd_vel_type}), {where}", file=sys.stderr, flush=True)
        if ready_cb is not None:
            ready_cb()

    with stopped_by_signals(robot.stop):
        return robot.run(duration_s, on_ready=ready)
