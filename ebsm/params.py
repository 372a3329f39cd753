"""Parameters of the method, declared once with their documentation and checks.

Every tunable of the product is a dataclass field made with :func:`param`; the config schema
(``haptic.config``) is derived from these declarations, so a key, its default, its comment and
its validity rule are written in exactly one place.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from typing import Any

Check = Callable[[Any], str | None]
JOINTS = 3
"""Joints of a device built from parts (``"joints"`` values have one number per joint)."""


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
    (rows of a time and ``dims`` numbers), ``"joints"`` (``JOINTS`` numbers, one per joint of a
    device, whatever ``dims`` is), ``"auto_float"`` (a number or ``"auto"``), ``"strings"``,
    ``"endpoints"`` (a comma-separated string or a list of strings, read as the comma-separated
    string), ``"table"`` (passed through).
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


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _float(value: Any, dims: int, choices: tuple | None) -> float:
    if not _is_number(value):
        raise ValueError(f"must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"must be finite, got {value!r}")
    return float(value)


def _int(value: Any, dims: int, choices: tuple | None) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        raise ValueError(f"must be an integer, got {value!r}")
    return value


def _auto_float(value: Any, dims: int, choices: tuple | None) -> float | str:
    """A number, or the string "auto" (a value the program finds itself)."""
    if value == "auto":
        return "auto"
    if not _is_number(value) or not math.isfinite(value):
        raise ValueError(f'must be a number or "auto", got {value!r}')
    return float(value)


def _bool(value: Any, dims: int, choices: tuple | None) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"must be true or false, got {value!r}")
    return value


def _str(value: Any, dims: int, choices: tuple | None) -> str:
    if not isinstance(value, str):
        raise ValueError(f"must be a string, got {value!r}")
    if choices and value not in choices:
        names = " | ".join(f'"{c}"' for c in choices)
        raise ValueError(f"must be one of {names}, got {value!r}")
    return value


def _endpoints(value: Any, dims: int, choices: tuple | None) -> str:
    """Endpoints as zenoh takes them: a comma-separated string, or a TOML array of them."""
    if isinstance(value, str):
        return value
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ValueError(f"must be a string or a list of strings, got {value!r}")
    return ",".join(value)


def _vector(value: Any, dims: int, choices: tuple | None) -> list[float]:
    if not isinstance(value, list) or not all(_is_number(v) for v in value):
        raise ValueError(f"must be a list of {dims} numbers, got {value!r}")
    if len(value) != dims:
        raise ValueError(f"must have {dims} components (dims = {dims}), got {len(value)}")
    if not all(math.isfinite(v) for v in value):
        raise ValueError(f"must be finite, got {value!r}")
    return [float(v) for v in value]


def _joints(value: Any, dims: int, choices: tuple | None) -> list[float]:
    if not isinstance(value, list) or not all(_is_number(v) for v in value):
        raise ValueError(f"must be a list of {JOINTS} numbers (one per joint), got {value!r}")
    if len(value) != JOINTS:
        raise ValueError(f"must have {JOINTS} numbers (one per joint), got {len(value)}")
    if not all(math.isfinite(v) for v in value):
        raise ValueError(f"must be finite, got {value!r}")
    return [float(v) for v in value]


def _xyz(value: Any, dims: int, choices: tuple | None) -> list[float]:
    if not isinstance(value, list) or not all(_is_number(v) for v in value) or len(value) != 3:
        raise ValueError(f"must be a list of 3 numbers (x, y, z), got {value!r}")
    if not all(math.isfinite(v) for v in value):
        raise ValueError(f"must be finite, got {value!r}")
    return [float(v) for v in value]


def _row(i: int, row: Any, dims: int, previous_t: float | None) -> list[float]:
    """Row ``i`` of a ``rows`` value: ``[t, dims components]``, finite, times not
    decreasing from ``previous_t`` and never negative."""
    if not isinstance(row, list) or not all(_is_number(v) for v in row):
        raise ValueError(f"row {i} must be a list of numbers, got {row!r}")
    if len(row) != dims + 1:
        raise ValueError(
            f"row {i} must have {dims + 1} numbers (t and {dims} components), got {len(row)}")
    if not all(math.isfinite(v) for v in row):
        raise ValueError(f"row {i} must be finite, got {row!r}")
    if previous_t is not None and row[0] < previous_t:
        raise ValueError(f"row {i}: times must not decrease, got {row[0]} after {previous_t}")
    if row[0] < 0:
        raise ValueError(f"row {i}: time must be >= 0, got {row[0]}")
    return [float(v) for v in row]


def _rows(value: Any, dims: int, choices: tuple | None) -> list[list[float]]:
    if not isinstance(value, list) or not value:
        raise ValueError(f"must be a non-empty list of rows [t, {dims} values], got {value!r}")
    rows: list[list[float]] = []
    for i, row in enumerate(value):
        rows.append(_row(i, row, dims, rows[-1][0] if rows else None))
    return rows


def _table(value: Any, dims: int, choices: tuple | None) -> dict:
    if not isinstance(value, dict):
        raise ValueError(f"must be a table, got {value!r}")
    return value


_COERCE: dict[str, Callable[[Any, int, tuple | None], Any]] = {
    "float": _float, "int": _int, "bool": _bool, "str": _str, "endpoints": _endpoints,
    "auto_float": _auto_float,
    "vector": _vector, "rows": _rows, "table": _table, "joints": _joints,
    "xyz": _xyz,
}


def coerce(kind: str, value: Any, dims: int = 2, choices: tuple | None = None) -> Any:
    """A config value converted for its ``kind`` (see :func:`param`); ValueError says why not.

    ``dims`` is the length of vectors (and rows less their time column).
    """
    convert = _COERCE.get(kind)
    return value if convert is None else convert(value, dims, choices)


class ParamError(ValueError):
    """A bad value for ``key``: ``reason`` reads like "must be > 0, got -1"."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"{key} {reason}")
        self.key = key
        self.reason = reason


def from_table(cls: type, table: dict, dims: int = 2) -> Any:
    """An instance of parameter dataclass ``cls`` from a config table, every value coerced and
    checked; unknown keys refused; vectors left out take their default padded to ``dims``."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values: dict[str, Any] = {}
    for key, raw in table.items():
        if key not in fields:
            raise ParamError(key, f"is not a known key (known: {', '.join(fields)})")
        meta = fields[key].metadata
        try:
            value = coerce(meta["kind"], raw, dims, meta.get("choices"))
        except ValueError as exc:
            raise ParamError(key, str(exc)) from None
        for check in meta["checks"]:
            reason = check(value)
            if reason:
                raise ParamError(key, reason)
        values[key] = value
    for name, f in fields.items():
        if name not in values and f.metadata["kind"] == "vector":
            default = f.default_factory() if f.default_factory is not dataclasses.MISSING else []
            values[name] = [float(v) for v in ([*default, 0.0, 0.0, 0.0])[:dims]]
    return cls(**values)


@dataclasses.dataclass(frozen=True)
class EbsmParams:
    """The method's parameters (SPEC §2, §5 ``[ebsm]``)."""

    v_max: float = param(0.5, "m/s, maximum speed of the vehicle (Eq. 3)", positive,
                         at_most(50.0))
    d_sf: float = param(0.8, "m, safety distance: clearance from the hull (Eq. 2)", positive,
                        at_most(100.0))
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
        0.0,
        "m/s, cap on the retreat speed inside d_sf (0 = v_max; never above v_max)",
        non_negative,
    )
    vehicle_radius: float = param(0.0, "m, subtracted from every range", non_negative)
    scan_timeout: float = param(0.2, "s, a scan older than this is stale", positive)

    def __hash__(self) -> int:
        """The hash of the values, computed once (every boundary build looks its layout up by
        the grid and these parameters)."""
        cached = self.__dict__.get("_hash")
        if cached is None:
            cached = hash(tuple(getattr(self, f.name) for f in dataclasses.fields(self)))
            object.__setattr__(self, "_hash", cached)
        return cached

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        """Pickled as its values; unpickled equal to ones seen before, it is that same object
        (parameters come with every boundary from the builder process)."""
        return (_interned_ebsm, (tuple(getattr(self, f.name) for f in dataclasses.fields(self)),))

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


@functools.lru_cache(maxsize=16)
def _interned_ebsm(values: tuple[Any, ...]) -> EbsmParams:
    return EbsmParams(*values)
