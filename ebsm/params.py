"""Parameters of the method, declared once with their documentation and checks.

Every tunable of the product is a dataclass field made with :func:`param`; the config schema
(``haptic.config``) is derived from these declarations, so a key, its default, its comment and
its validity rule are written in exactly one place.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

Check = Callable[[Any], str | None]


def param(
    default: Any,
    doc: str,
    *checks: Check,
    choices: Sequence[str] | None = None,
    kind: str | None = None,
) -> Any:
    """A dataclass field carrying its config comment (``doc``) and validity rules.

    ``kind`` is the value's type for the config: inferred from the default (``"float"``,
    ``"int"``, ``"str"``, ``"bool"``) or given: ``"vector"`` (``dims`` numbers), ``"rows"``
    (rows of a time and ``dims`` numbers), ``"strings"``, ``"table"`` (passed through).
    """
    if kind is None:
        kind = {bool: "bool", int: "int", float: "float", str: "str"}.get(type(default), "table")
    meta: dict[str, Any] = {"doc": doc, "checks": tuple(checks), "kind": kind}
    if choices is not None:
        meta["choices"] = tuple(choices)
    if isinstance(default, list | dict):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def positive(value: Any) -> str | None:
    """Rule: strictly positive and finite."""
    return None if math.isfinite(value) and value > 0 else f"must be > 0, got {value!r}"


def non_negative(value: Any) -> str | None:
    """Rule: zero or positive and finite."""
    return None if math.isfinite(value) and value >= 0 else f"must be >= 0, got {value!r}"


def at_most(limit: float) -> Check:
    """Rule: no larger than ``limit``."""

    def check(value: Any) -> str | None:
        return None if value <= limit else f"must be <= {limit:g}, got {value!r}"

    return check


def at_least(limit: float) -> Check:
    """Rule: no smaller than ``limit``."""

    def check(value: Any) -> str | None:
        return None if value >= limit else f"must be >= {limit:g}, got {value!r}"

    return check


@dataclasses.dataclass(frozen=True)
class EbsmParams:
    """The method's parameters (SPEC §2, §5 ``[ebsm]``)."""

    v_max: float = param(0.5, "m/s, maximum speed of the vehicle (Eq. 3)", positive)
    d_sf: float = param(0.8, "m, safety distance: clearance from the hull (Eq. 2)", positive)
    mass: float = param(1.0, "kg, vehicle mass m (isotropic inertia M_s = m I)", positive)
    shape: str = param(
        "halfspace",
        'boundary shape: "halfspace" (every bearing, Lemma-consistent) | "radial" (Eq. 6/30)',
        choices=("halfspace", "radial"),
    )
    unknown: str = param(
        "sector",
        'unknown bearings: "sector" (wide gaps hold an obstacle at unknown_range on their '
        'centre) | "strict" (every unknown bearing does) | "free"',
        choices=("sector", "strict", "free"),
    )
    unknown_range: float = param(
        0.0, "m, range assumed for unknown bearings (0 = d_sf)", non_negative
    )
    unknown_fill_deg: float = param(
        5.0, "deg, unknown runs narrower than this take the smallest valid neighbour", non_negative
    )
    max_retreat_speed: float = param(
        0.0, "m/s, cap on the retreat speed inside d_sf (0 = v_max; never above v_max)",
        non_negative,
    )
    vehicle_radius: float = param(0.0, "m, subtracted from every range", non_negative)
    scan_timeout: float = param(0.2, "s, a scan older than this is stale", positive)

    @property
    def retreat_cap(self) -> float:
        """m/s, the effective retreat speed limit: ``min(max_retreat_speed, v_max)``."""
        return min(self.max_retreat_speed or self.v_max, self.v_max)

    @property
    def unknown_range_m(self) -> float:
        """m, the range assumed on unknown bearings: ``unknown_range``, or ``d_sf`` when 0."""
        return self.unknown_range or self.d_sf

    @property
    def e_max(self) -> float:
        """J, the energy ceiling ``E_max = 1/2 m v_max^2`` (Eq. 3)."""
        return 0.5 * self.mass * self.v_max**2
