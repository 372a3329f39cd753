"""The onboard guard (SPEC §9): what the vehicle flies, whatever it was asked.

Each step the onboard node modulates the set point it holds with its own freshest boundary:
``v_cmd = modulate(v_in, boundary)``. ``v_in`` is the latest accepted set point while fresh and
0 otherwise, so a hovering vehicle still discharges away from an obstacle that closes in
(Lemma 2); without a fresh boundary of its own the guard commands zero. It never turns off.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from ebsm.boundary import Boundary
from ebsm.modulation import Modulation, modulate

FREE = "free"
MODULATED = "modulated"
DISCHARGE = "discharge"
NO_SETPOINT = "no_setpoint"
SENSOR_STALE = "sensor_stale"
STATUSES = (FREE, MODULATED, DISCHARGE, NO_SETPOINT, SENSOR_STALE)
"""Every status the guard reports, in their wire order (``firmware_iface.vehicle_messages``)."""

ZERO3 = np.zeros(3)


@dataclasses.dataclass(frozen=True, eq=False)
class GuardStep:
    """One step of the guard: the velocity to fly (body frame, m/s), what the guard did, and
    the modulation behind it (None when the boundary was stale)."""

    v_cmd: np.ndarray
    status: str
    modulation: Modulation | None

    @property
    def active(self) -> tuple[int, ...]:
        """The projection's active rows: the warm start for the next step."""
        return () if self.modulation is None else self.modulation.active


def guard(v_in: np.ndarray | None, boundary: Boundary | None, hint: Sequence[int] = ()
          ) -> GuardStep:
    """The guarded velocity for set point ``v_in`` (None: stale, missing or e-stopped) on the
    node's own ``boundary`` (None: its scan is stale).

    Statuses: ``sensor_stale`` (no fresh boundary: zero), ``no_setpoint`` (hovering: nothing
    to discharge), ``discharge`` (something is inside ``d_sf`` and the set point was changed to
    back away, with or without a set point), ``modulated`` (the set point was changed, nothing
    inside ``d_sf``), ``free`` (flown as asked).
    """
    if boundary is None:
        return GuardStep(ZERO3.copy(), SENSOR_STALE, None)
    x = ZERO3 if v_in is None else np.asarray(v_in, dtype=float).reshape(3)
    m = modulate(x, boundary, hint)
    inside = boundary.no_approach.shape[0] > 0
    if v_in is None:
        status = DISCHARGE if inside and bool(np.any(m.v_star)) else NO_SETPOINT
    elif not m.modulated:
        status = FREE
    else:
        status = DISCHARGE if inside else MODULATED
    return GuardStep(np.asarray(m.v_star, dtype=float), status, m)
