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

    def poll(self, now_s: float, dt_s: float) -> None:
        """Advance the simulation by ``dt_s`` of simulated time."""
        if dt_s <= 0.0:
            return
        n = max(1, math.ceil(dt_s * self.physics_hz - 1e-9))
        h = dt_s / n
        veh = self.vehicle
        for _ in range(n):
            if self._scan_period_s == 0.0 or self.t_s >= self._next_scan_s - 1e-12:
                self._take_scan()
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
        return AutopilotStatus(
            kind="sim", alive=True, mode="SIM", armed=1, offboard=True,
            velocity_body=(float(v_body[0]), float(v_body[1]), float(v_body[2])),
            position_world=(float(veh.position_m[0]), float(veh.position_m[1]),
                            float(veh.position_m[2])),
            clearance_m=float(self.tracker.clearance_m),
        )

    def stats(self) -> dict:
        return {"sim_time_s": self.t_s, "scans": self._seq + 1}

    def summary(self) -> dict:
        sc = self.scenario
        return self.tracker.summary(sc.name, sc.ebsm.shape, self.vehicle.position_m,
                                    self.vehicle.velocity_mps)
