"""Small signal blocks of the haptic loop on plain-float 3-vectors (``ebsm.vec3``): low-pass,
deadband, slew limit and a ramped scalar."""

from __future__ import annotations

import math

from ebsm.vec3 import ZERO, Vec3, add, clamp_norm, norm, scale, sub


def slew(previous: Vec3, target: Vec3, max_step: float) -> Vec3:
    """``target`` approached from ``previous`` by a step no longer than ``max_step``."""
    return add(previous, clamp_norm(sub(target, previous), max_step))


def deadband(v: Vec3, width: float) -> Vec3:
    """Zero below ``width``, then shrunk by ``width`` so the output is continuous."""
    n = norm(v)
    return scale(v, (n - width) / n) if n > width else ZERO


class LowPass:
    """First-order low-pass filter on a 3-vector, cutoff in Hz, step ``dt_s`` seconds."""

    def __init__(self, cutoff_hz: float, dt_s: float) -> None:
        self.alpha = 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt_s)
        self.value: Vec3 = ZERO
        self.primed = False

    def reset(self, value: Vec3 | None = None) -> None:
        """Forget the history (start from ``value`` when given)."""
        self.primed = value is not None
        self.value = ZERO if value is None else value

    def __call__(self, x: Vec3) -> Vec3:
        """The filtered value after input ``x``."""
        if not self.primed:
            self.value = x
            self.primed = True
        else:
            v, a = self.value, self.alpha
            self.value = (v[0] + a * (x[0] - v[0]), v[1] + a * (x[1] - v[1]),
                          v[2] + a * (x[2] - v[2]))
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
        if d == 0.0:
            return self.value
        step = self._rate * dt_s
        self.value = self.target if abs(d) <= step else self.value + math.copysign(step, d)
        return self.value
