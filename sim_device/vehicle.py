"""Simulated vehicle velocity tracking and the fixed-heading body frame."""

from __future__ import annotations

import collections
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
    ``dead_time_s`` delays every set point by that long first (a delay line on the command,
    exact at any step: a set point given within a step starts acting part-way through the
    step it falls due in), so ``tau v' + v = v*(t - dead_time)``.
    """

    position_m: np.ndarray
    velocity_mps: np.ndarray
    tracking: str = "perfect"
    tau_s: float = 0.1
    dead_time_s: float = 0.0
    t_s: float = 0.0
    _line: collections.deque = dataclasses.field(default_factory=collections.deque, repr=False)

    def step(self, v_star_world: np.ndarray, dt_s: float) -> None:
        """Advance one step of ``dt_s`` seconds toward the set point (m/s, world frame), given
        now and held until the next step."""
        v_star = np.array(v_star_world, dtype=float)
        if self.dead_time_s <= 0.0:
            self._fly(v_star, dt_s)
            self.t_s += dt_s
            return
        line = self._line
        if not line:  # before the first set point acts, the vehicle keeps its velocity
            line.append((-math.inf, self.velocity_mps.copy()))
        if not np.array_equal(line[-1][1], v_star):
            line.append((self.t_s + self.dead_time_s, v_star))
        end = self.t_s + dt_s
        while len(line) > 1 and line[1][0] < end:
            due = line[1][0]
            if due > self.t_s:
                self._fly(line[0][1], due - self.t_s)
                self.t_s = due
            line.popleft()
        self._fly(line[0][1], end - self.t_s)
        self.t_s = end

    def _fly(self, v_star: np.ndarray, dt_s: float) -> None:
        """``dt_s`` seconds with the acting set point ``v_star`` (exact for the tracking)."""
        if self.tracking == "perfect":
            self.velocity_mps = np.array(v_star, dtype=float)
            self.position_m = self.position_m + self.velocity_mps * dt_s
            return
        a = math.exp(-dt_s / self.tau_s)
        v0 = self.velocity_mps
        v1 = v_star + (v0 - v_star) * a
        self.position_m = self.position_m + v_star * dt_s + (v0 - v_star) * (self.tau_s * (1.0 - a))
        self.velocity_mps = v1
