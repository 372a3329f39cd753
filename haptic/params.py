"""Parameters of the master's haptic rendering (SPEC §5 ``[haptic]``), declared once."""

from __future__ import annotations

import dataclasses

from ebsm.params import non_negative, param, positive


@dataclasses.dataclass(frozen=True)
class HapticParams:
    """How the E-DKB is rendered on the joystick."""

    mode: str = param(
        "admittance",
        'rendering: "admittance" (force-sensing, position-'
        'controlled) | "impedance" (position-sensing, force-controlled)',
        choices=("admittance", "impedance"),
    )
    k_s: float = param(0.1, "m of joystick deflection per m/s of velocity (Eq. 29)", positive)
    rate_hz: float = param(1000.0, "Hz, rate of the haptic loop", positive)
    stiffness: float = param(1000.0, "N/m, boundary wall stiffness (impedance)", positive)
    damping: float = param(2.0, "N s/m, damping along the boundary normal in contact", non_negative)
