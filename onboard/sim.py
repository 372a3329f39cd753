"""The ``sim`` adapters of the onboard node: the simulated vehicle, world and scanner of a
scenario, as autopilot and sensor at once (``haptic vehicle-sim`` is ``haptic vehicle`` with
both set to ``sim``).

The simulation runs in simulated time, advanced by the node's steps: each step integrates the
vehicle over ``dt_s`` in substeps of at most ``1 / physics_hz`` with the guard's last command
held (as a real vehicle flies its last set point until the next), and takes a scan whenever
the scanner's period comes round. A starved process therefore slows the simulated world instead
of letting it fly unguarded between late steps (the node catches up in simulated time, SPEC §9);
on a real vehicle the node has its own computer.
"""

from __future__ import annotations

import math

import numpy as np

from ebsm.scan import Scan
from ebsm.vec3 import vec3
from firmware_iface.frames import yaw_quaternion
from onboard.adapters import AutopilotAdapter, AutopilotStatus, Reading, SensorAdapter
from sim_device.closed_loop import Scenario, scenario_scanner, scenario_vehicle
from sim_device.summary import RunTracker
from sim_device.vehicle import yaw_matrix


class SimVehicle(SensorAdapter, AutopilotAdapter):
    """The world, scanner and vehicle of ``scenario``, stepped by the node."""

    def __init__(self, scenario: Scenario, physics_hz: float) -> None:
        sc = scenario
        self.scenario = sc
        self.physics_hz = physics_hz
        s = sc.scanner
        self.scanner = scenario_scanner(sc)
        self.vehicle = scenario_vehicle(sc)
        self.yaw_rad = math.radians(sc.vehicle.yaw_deg)
        self._rot = yaw_matrix(self.yaw_rad)
        self.tracker = RunTracker(sc.world, self.vehicle.position_m, sc.ebsm.vehicle_radius)
        self.t_s = 0.0
        self._scan_period_s = 1.0 / s.rate_hz if s.rate_hz > 0 else 0.0
        self._next_scan_s = 0.0
        self._scan: Scan | None = None
        self._scan_t_s = 0.0
        self._seq = -1
        self._v_world = np.zeros(3)
        self._origin = np.asarray(vec3(sc.vehicle.origin), dtype=float)
        self._polls = 0

    def poll(self, now_s: float, dt_s: float) -> None:
        """Advance the simulation by ``dt_s`` of simulated time. Of the scans due within it
        only the last is computed (the guard reads only the newest): a starved process handed a
        long step catches up instead of spending it on scans nobody reads. The ones skipped
        still count in the sequence, as a real sensor's overwritten scans would."""
        if dt_s <= 0.0:
            return
        self._polls += 1
        n = max(1, math.ceil(dt_s * self.physics_hz - 1e-9))
        h = dt_s / n
        end_s = self.t_s + dt_s
        veh = self.vehicle
        for _ in range(n):
            due = self._scan_period_s == 0.0 or self.t_s >= self._next_scan_s - 1e-12
            if due and self.t_s + self._scan_period_s >= end_s - h - 1e-12:
                self._take_scan()
            elif due:  # a later one falls due within this step: skip this one
                self._seq += 1
                self._next_scan_s += self._scan_period_s
            before = veh.position_m
            veh.step(self._v_world, h)
            self.t_s += h
            self.tracker.step(before, veh.position_m, veh.velocity_mps, self.t_s)

    def _take_scan(self) -> None:
        self._scan = self.scanner.scan(self.scenario.world, self.t_s, self.vehicle.position_m,
                                       self.yaw_rad)
        self._scan_t_s = self.t_s
        self._seq += 1
        if self._scan_period_s > 0.0:
            while self._next_scan_s <= self.t_s + 1e-12:
                self._next_scan_s += self._scan_period_s

    def reading(self) -> Reading | None:
        if self._scan is None:
            return None
        return Reading(self._scan, self.t_s - self._scan_t_s, self._seq)

    def command(self, v_body_mps: np.ndarray, now_s: float) -> None:
        self._v_world = self._rot @ np.asarray(v_body_mps, dtype=float)

    def status(self) -> AutopilotStatus:
        veh = self.vehicle
        v_body = self._rot.T @ veh.velocity_mps
        shared = veh.position_m + self._origin  # in the frame shared with other vehicles
        return AutopilotStatus(
            kind="sim", alive=True, mode="SIM", armed=1, offboard=True,
            velocity_body=(float(v_body[0]), float(v_body[1]), float(v_body[2])),
            velocity_seq=self._polls,
            position_world=(float(shared[0]), float(shared[1]), float(shared[2])),
            yaw_world_rad=self.yaw_rad, attitude_world=yaw_quaternion(self.yaw_rad),
            clearance_m=float(self.tracker.clearance_m),
        )

    def stats(self) -> dict:
        return {"sim_time_s": self.t_s, "scans": self._seq + 1}

    def summary(self) -> dict:
        sc = self.scenario
        return self.tracker.summary(sc.name, sc.ebsm.shape, self.vehicle.position_m,
                                    self.vehicle.velocity_mps)


class PlacedScanner(SensorAdapter):
    """The scenario's scanner in its ``[world]``, carried by a real autopilot (``[onboard]
    sensor = "sim"`` with ``autopilot = "mavlink"``): obstacles around a SITL vehicle without
    Gazebo.

    The vehicle is placed by the autopilot's own estimate (``LOCAL_POSITION_NED`` and
    ``ATTITUDE``, through its adapter's status in our frames): the autopilot's local origin
    is the scenario's ``[vehicle] position``, and its local frame is turned so that its
    heading at the first pose is the scenario's ``yaw_deg`` (forward is the scenario's
    forward whatever way the firmware faced at boot). A 2-D scenario keeps its plane. The
    world's clock (moving obstacles) starts when the autopilot first flies our set points.
    Without a fresh pose no scan is taken, so the reading ages and the guard goes
    ``sensor_stale`` (zero velocity). The run summary's clearance is measured from the same
    pose: the autopilot's estimate, not ground truth.
    """

    def __init__(self, scenario: Scenario, autopilot: AutopilotAdapter) -> None:
        self.scenario = scenario
        self.autopilot = autopilot
        self.scanner = scenario_scanner(scenario)
        s = scenario.scanner
        self._scan_period_s = 1.0 / s.rate_hz if s.rate_hz > 0 else 0.0
        self._origin_m = scenario_vehicle(scenario).position_m
        self._turn_rad: float | None = None
        self._world_t0_s: float | None = None
        self._position_m: np.ndarray | None = None
        self._velocity_mps = np.zeros(3)
        self._yaw_rad = math.radians(scenario.vehicle.yaw_deg)
        self.tracker = RunTracker(scenario.world, self._origin_m, scenario.ebsm.vehicle_radius)
        self._next_scan_s = -math.inf
        self._scan: Scan | None = None
        self._scan_s = 0.0
        self._now_s = 0.0
        self._seq = -1
        self.placed = 0
        self.unplaced = 0

    def pose(self, position_local_m: tuple[float, float, float],
             yaw_local_rad: float) -> tuple[np.ndarray, float]:
        """The scenario-world position (m) and heading (rad, ENU) of a local pose (ENU, m and
        rad), once the turn between the two frames is known."""
        assert self._turn_rad is not None
        p = self._origin_m + yaw_matrix(self._turn_rad) @ np.asarray(position_local_m, float)
        if self.scenario.dims == 2:
            p[2] = self._origin_m[2]
        return p, yaw_local_rad + self._turn_rad

    def poll(self, now_s: float, dt_s: float) -> None:
        """Place the vehicle by the autopilot's newest pose; scan when the period comes."""
        self._now_s = now_s
        status = self.autopilot.status()
        if status.position_world is None or status.yaw_world_rad is None:
            self.unplaced += 1
            return
        if self._turn_rad is None:
            self._turn_rad = math.radians(self.scenario.vehicle.yaw_deg) - status.yaw_world_rad
        if self._world_t0_s is None and status.offboard and not status.held:
            self._world_t0_s = now_s
        position, self._yaw_rad = self.pose(status.position_world, status.yaw_world_rad)
        v_body = np.asarray(status.velocity_body or (0.0, 0.0, 0.0), float)
        self._velocity_mps = yaw_matrix(self._yaw_rad) @ v_body
        before = position if self._position_m is None else self._position_m
        self._position_m = position
        t_world = self.world_time(now_s)
        self.tracker.step(before, position, self._velocity_mps, t_world)
        self.placed += 1
        if now_s >= self._next_scan_s:
            self._scan = self.scanner.scan(self.scenario.world, t_world, position, self._yaw_rad)
            self._scan_s = now_s
            self._seq += 1
            self._next_scan_s = max(self._next_scan_s + self._scan_period_s,
                                    now_s + 0.5 * self._scan_period_s)

    def world_time(self, now_s: float) -> float:
        """The scenario's time (s): 0 until the autopilot first flies our set points."""
        return 0.0 if self._world_t0_s is None else now_s - self._world_t0_s

    def reading(self) -> Reading | None:
        if self._scan is None:
            return None
        return Reading(self._scan, self._now_s - self._scan_s, self._seq)

    def stats(self) -> dict:
        return {"placed_scanner": {"scans": self._seq + 1, "placed": self.placed,
                                   "without_pose": self.unplaced,
                                   "turn_deg": None if self._turn_rad is None else math.degrees(
                                       self._turn_rad)}}

    def summary(self) -> dict:
        sc = self.scenario
        position = self._origin_m if self._position_m is None else self._position_m
        return self.tracker.summary(sc.name, sc.ebsm.shape, position, self._velocity_mps)
