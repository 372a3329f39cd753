"""Safe engage (as CHAI3D does): forces come on only once the requested force has stayed small
for a few ticks, then ramp in (SPEC §2)."""

from __future__ import annotations

import enum

ENGAGE_FORCE_N = 0.2
ENGAGE_TICKS = 3


class EngageState(enum.Enum):
    """Where the engage sequence is."""

    WAITING = "waiting"
    RAMPING = "ramping"
    ENGAGED = "engaged"


class Engage:
    """Gain in [0, 1] applied to the rendered force.

    After :meth:`reset` (start, reconnect, mode switch, fault) the gain is 0 until the
    requested force has been below 0.2 N for more than 3 consecutive ticks; it then rises
    linearly to 1 over ``ramp_s`` seconds.
    """

    def __init__(self, ramp_s: float) -> None:
        self.ramp_s = ramp_s
        self.reset()

    def reset(self) -> None:
        """Back to waiting: forces off until the engage condition holds again."""
        self.state = EngageState.WAITING
        self.quiet_ticks = 0
        self.gain = 0.0

    def update(self, requested_force_n: float, dt_s: float) -> float:
        """Advance one tick given the magnitude of the force the renderer asks for."""
        if self.state is EngageState.WAITING:
            self.quiet_ticks = self.quiet_ticks + 1 if requested_force_n < ENGAGE_FORCE_N else 0
            if self.quiet_ticks > ENGAGE_TICKS:
                self.state = EngageState.RAMPING
                self.gain = 0.0
            return self.gain
        if self.state is EngageState.RAMPING:
            self.gain = 1.0 if self.ramp_s <= 0 else min(1.0, self.gain + dt_s / self.ramp_s)
            if self.gain >= 1.0:
                self.state = EngageState.ENGAGED
        return self.gain
