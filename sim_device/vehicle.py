"""Simulated vehicle velocity tracking and the fixed-heading body frame."""

from __future__ import annotations

import dataclasses
import math

import numpy as np


def yaw_matrix(yaw_rad: float) -> np.ndarray:
    """Rotation from the body frame to the world frame for heading ``yaw_rad`` (about z)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclasses.dataclass
class Vehicle:
    """A point vehicle in the world frame that tracks a velocity set point.

    ``tracking = "perfect"`` sets ``v = v*`` each step (the Lemmas' assumption);
    ``"first_order"`` lets ``v`` follow ``v*`` with time constant ``tau_s`` (exact discretisation).
    """

    position_m: np.ndarray
    velocity_mps: np.ndarray
    tracking: str = "perfect"
    tau_s: float = 0.1

    def step(self, v_star_world: np.ndarray, dt_s: float) -> None:
        """Advance one step of ``dt_s`` seconds toward the set point (m/s, world frame)."""
        if self.tracking == "perfect":
            self.velocity_mps = np.array(v_star_world, dtype=float)
            self.position_m = self.position_m + self.velocity_mps * dt_s
            return
        a = math.exp(-dt_s / self.tau_s)
        v0 = self.velocity_mps
        v1 = v_star_world + (v0 - v_star_world) * a
        self.position_m = (
            self.position_m + v_star_world * dt_s + (v0 - v_star_world) * (self.tau_s * (1.0 - a))
        )
        self.velocity_mps = v1
