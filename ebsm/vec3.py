"""3-vectors as tuples of plain floats, for the 1 kHz path: a numpy call on three numbers costs
a microsecond or two, a float operation a few tens of nanoseconds (SPEC §8, ``tick_us``).

One home for the small vector helpers every layer needs (norm limits, the planar cut, 2-D
inputs taken as 3-D), so that no module keeps its own copy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

Vec3 = tuple[float, float, float]
ZERO: Vec3 = (0.0, 0.0, 0.0)


def vec3(v: Sequence[float]) -> Vec3:
    """A 2- or 3-component vector (list, tuple, numpy array) as a 3-tuple of floats (z = 0
    for 2-D); ValueError for other lengths."""
    n = len(v)
    if n == 3:
        return (float(v[0]), float(v[1]), float(v[2]))
    if n == 2:
        return (float(v[0]), float(v[1]), 0.0)
    raise ValueError(f"a vector has 2 or 3 components, got {n}")


def add(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def sub(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def scale(a: Vec3, k: float) -> Vec3:
    return (a[0] * k, a[1] * k, a[2] * k)


def dot(a: Vec3, b: Vec3) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def norm(a: Vec3) -> float:
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


def clamp_norm(v: Vec3, limit: float) -> Vec3:
    """``v`` scaled down to length ``limit`` if longer (same direction)."""
    n = norm(v)
    return scale(v, limit / n) if n > limit else v


def planar(v: Vec3, dims: int) -> Vec3:
    """``v`` with z zeroed when ``dims`` is 2 (a 2-D vehicle)."""
    return (v[0], v[1], 0.0) if dims == 2 else v


def finite(v: Vec3) -> bool:
    """True when every component is finite."""
    return math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])
