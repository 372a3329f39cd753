"""Small signal blocks of the haptic loop: low-pass, deadband, slew and norm limits."""

from __future__ import annotations

import math

import numpy as np


def clamp_norm(v: np.ndarray, limit: float) -> np.ndarray:
    """``v`` scaled down to length ``limit`` if longer (same direction)."""
    n = math.sqrt(float(v @ v))
    return v * (limit / n) if n > limit else v


def slew(previous: np.ndarray, target: np.ndarray, max_step: float) -> np.ndarray:
    """``target`` approached from ``previous`` by a step no longer than ``max_step``."""
    return previous + clamp_norm(target - previous, max_step)


def deadband(v: np.ndarray, width: float) -> np.ndarray:
    """Zero below ``width``, then shrunk by ``width`` so the output is continuous."""
    n = math.sqrt(float(v @ v))
    return v * ((n - width) / n) if n > width else np.zeros_like(v)


class LowPass:
    """First-order low-pass filter on a vector, cutoff in Hz, step ``dt_s`` seconds."""

    def __init__(self, cutoff_hz: float, dt_s: float, dims: int = 3) -> None:
        self.alpha = 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt_s)
        self.value = np.zeros(dims)
        self.primed = False

    def reset(self, value: np.ndarray | None = None) -> None:
        """Forget the history (start from ``value`` when given)."""
        self.primed = value is not None
        self.value = np.zeros_like(self.value) if value is None else np.array(value, dtype=float)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """The filtered value after input ``x``."""
        if not self.primed:
            self.value = np.array(x, dtype=float)
            self.primed = True
        else:
            self.value = self.value + self.alpha * (x - self.value)
        return self.value


class Ramp:
    """A scalar that follows its target linearly over ``ramp_s`` seconds (live tuning)."""

    def __init__(self, value: float, ramp_s: float) -> None:
        self.value = value
        self.target = value
        self.ramp_s = ramp_s
        self._rate = 0.0

    def set(self, target: float) -> None:
        """Aim at a new value; it is reached ``ramp_s`` seconds later."""
        self.target = target
        self._rate = abs(target - self.value) / self.ramp_s if self.ramp_s > 0 else math.inf

    def step(self, dt_s: float) -> float:
        """Advance by ``dt_s`` and return the current value."""
        d = self.target - self.value
        step = self._rate * dt_s
        self.value = self.target if abs(d) <= step else self.value + math.copysign(step, d)
        return self.value
