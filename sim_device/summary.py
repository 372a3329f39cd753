"""The run summary of SPEC §6, kept step by step: one builder for the offline simulation and the
simulated vehicles (the onboard node's ``sim`` adapter, the MAVLink autopilot double)."""

from __future__ import annotations

import math

import numpy as np

from sim_device.world import World


class RunTracker:
    """True clearance (from the world's geometry, never from a scan), path and speeds of a
    simulated vehicle over a run; :meth:`summary` gives the JSON object of SPEC §6."""

    def __init__(self, world: World, position_m: np.ndarray, vehicle_radius_m: float = 0.0,
                 t0_s: float = 0.0) -> None:
        self.world = world
        self.radius_m = vehicle_radius_m
        self.clearance_m = world.clearance(position_m, t0_s) - vehicle_radius_m
        self.min_distance_m = self.clearance_m
        self.min_time_s = t0_s
        self.path_m = 0.0
        self.max_speed_mps = 0.0
        self.steps = 0

    def step(self, before_m: np.ndarray, after_m: np.ndarray, velocity_mps: np.ndarray,
             t_after_s: float) -> float:
        """Fold in one step that moved the vehicle from ``before_m`` to ``after_m``, ending at
        ``t_after_s``; returns the clearance there (m)."""
        clearance = self.world.clearance(after_m, t_after_s) - self.radius_m
        self.clearance_m = clearance
        if clearance < self.min_distance_m:
            self.min_distance_m, self.min_time_s = clearance, t_after_s
        d = after_m - before_m
        self.path_m += math.sqrt(float(d @ d))
        self.max_speed_mps = max(self.max_speed_mps, math.sqrt(float(velocity_mps @ velocity_mps)))
        self.steps += 1
        return clearance

    def summary(self, scenario: str, shape: str, position_m: np.ndarray,
                velocity_mps: np.ndarray) -> dict:
        """``scenario, shape, steps, min_distance, min_distance_time, collision,
        final_position, final_speed, path_length, max_speed`` (SPEC §6); an empty world has
        ``min_distance`` null (JSON has no infinity)."""
        md = self.min_distance_m
        return {
            "scenario": scenario,
            "shape": shape,
            "steps": self.steps,
            "min_distance": float(md) if math.isfinite(md) else None,
            "min_distance_time": round(self.min_time_s, 9),
            "collision": bool(md <= 0.0),
            "final_position": [float(v) for v in position_m],
            "final_speed": float(np.linalg.norm(velocity_mps)),
            "path_length": self.path_m,
            "max_speed": self.max_speed_mps,
        }
