"""The live tunables of a running master (``k_s``, ``stiffness``, ``damping``): one owner.

:data:`haptic.params.TUNABLES` names them beside their declarations (whose checks are their
limits); :class:`Tunables` holds their ramps (``[haptic] param_ramp_s``) and the one
validation path, which checks a change against ``[haptic]``'s own rules and the device's
limits (SPEC §7) and raises :class:`Refused`. The console, the config reload and the link's
params queryable all go through it and turn a refusal into text only at their edge.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from ebsm.params import EbsmParams, ParamError, from_table
from firmware_iface.params import DeviceSpec
from haptic.filters import Ramp
from haptic.limits import check_limits
from haptic.params import TUNABLES, HapticParams
from haptic.render import Gains


class Refused(ValueError):  # noqa: N818 - the operations' word: a refusal, not a fault
    """A live change the master will not make; its text is the one-line reason."""


class Tunables:
    """The tunables' ramps and their validation against ``[haptic]`` and the device."""

    def __init__(self, haptic: HapticParams, ebsm: EbsmParams, spec: DeviceSpec) -> None:
        self.haptic = haptic
        self.ebsm = ebsm
        self.spec = spec
        self._ramps = {k: Ramp(getattr(haptic, k), haptic.param_ramp_s) for k in TUNABLES}
        self._gains = self._current()
        self._changes = 0
        """Bumped by :meth:`set` after it aims a ramp (any thread)."""
        self._settled_at = 0
        """The value of ``_changes`` after which every ramp was found at its target."""

    # -- real-time section: called by the loop's tick, no allocation beyond one tuple --------

    def step(self, dt_s: float) -> None:
        """Advance every ramp by one tick; nothing to do once all have settled and no change
        came since (the common tick)."""
        changes = self._changes
        if self._settled_at == changes:
            return
        ramps = self._ramps.values()
        for ramp in ramps:
            ramp.step(dt_s)
        self._gains = self._current()
        if all(r.value == r.target for r in ramps):
            self._settled_at = changes

    def gains(self) -> Gains:
        """The tunables as they stand this tick."""
        return self._gains

    def _current(self) -> Gains:
        r = self._ramps
        return Gains(r["k_s"].value, r["stiffness"].value, r["damping"].value)

    # -- non-real-time: the console, the reload and the link ---------------------------------

    def target(self, name: str) -> float:
        """The value a tunable ramps toward (its current value once reached)."""
        return self._ramps[name].target

    def targets(self) -> dict[str, float]:
        """Every tunable's target, by name."""
        return {k: r.target for k, r in self._ramps.items()}

    def values(self) -> dict[str, float]:
        """Every tunable as it stands now, by name (the link's params queryable)."""
        return {k: r.value for k, r in self._ramps.items()}

    def candidate(self, mode: str, **changes: Any) -> tuple[HapticParams, tuple[str, ...]]:
        """``[haptic]`` as it will stand once the ramps settle, rendering ``mode``, with
        ``changes`` applied, and the warnings of its check against the device; raises
        :class:`Refused` with the first error."""
        table = dataclasses.asdict(self.haptic) | self.targets() | {"mode": mode} | changes
        try:
            params = from_table(HapticParams, table)
        except ParamError as exc:
            raise Refused(f"[haptic] {exc}") from None
        report = check_limits(params, self.ebsm, self.spec)
        if report.errors:
            raise Refused(report.errors[0])
        return params, report.warnings

    def set(self, name: str, value: Any, mode: str) -> float:
        """Validate one tunable's new value (rendering ``mode``) and ramp to it; the value
        taken, or :class:`Refused`."""
        if name not in self._ramps:
            raise Refused(f"{name} is not a tunable (tunables: {', '.join(TUNABLES)})")
        params, _ = self.candidate(mode, **{name: value})
        taken = float(getattr(params, name))
        self._ramps[name].set(taken)
        self._changes += 1
        return taken
