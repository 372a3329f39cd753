"""Config reload while running: edits of the tunables in the config files are validated and
applied ramped; an invalid edit is refused with its one-line error and the old values stay."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from pathlib import Path

from haptic.config import Config, ConfigError, load_all
from haptic.params import TUNABLES
from haptic.tunables import Refused

Apply = Callable[[str, float], object]
"""Validate and ramp one tunable (``MasterSession.set_tunable``); raises ``Refused``."""


class ConfigWatcher:
    """Polls the modification times of ``files``; on a change reloads them and hands each
    changed tunable to ``apply(name, value)`` (which validates it against the running limits
    and ramps it, raising :class:`~haptic.tunables.Refused`). Other changed keys take effect
    at the next start, and the watcher says so."""

    def __init__(self, files: Sequence[str | Path], current: Config, apply: Apply) -> None:
        self.files = [Path(f) for f in files]
        self.current = current
        self.apply = apply
        self._stamps = self._mtimes()

    def _mtimes(self) -> list[float | None]:
        out: list[float | None] = []
        for f in self.files:
            try:
                out.append(os.stat(f).st_mtime_ns)
            except OSError:
                out.append(None)
        return out

    def poll(self) -> list[str]:
        """Reload when a file changed; one line per thing applied, refused or deferred."""
        stamps = self._mtimes()
        if stamps == self._stamps or not self.files:
            return []
        self._stamps = stamps
        try:
            new = load_all([str(f) for f in self.files])
        except ConfigError as exc:
            return [f"{exc} (reload refused, the old values stay)"]
        lines = []
        for name in TUNABLES:
            old_v, new_v = getattr(self.current.haptic, name), getattr(new.haptic, name)
            if new_v == old_v:
                continue
            try:
                self.apply(name, new_v)
            except Refused as exc:
                lines.append(f"{new.source}: {exc} (reload refused, {name} stays {old_v:g})")
                continue
            lines.append(f"{new.source}: [haptic] {name} {old_v:g} -> {new_v:g} (ramped)")
            self.current = _with_tunable(self.current, name, new_v)
        others = _changed_sections(self.current, new)
        if others:
            lines.append(f"{new.source}: changes to {', '.join(others)} apply at the next start")
        return lines


def _with_tunable(cfg: Config, name: str, value: float) -> Config:
    return dataclasses.replace(cfg, haptic=dataclasses.replace(cfg.haptic, **{name: value}))


def _changed_sections(old: Config, new: Config) -> list[str]:
    """Sections (and haptic keys other than the tunables) that differ."""
    out = []
    for f in dataclasses.fields(old):
        if f.name in ("source", "has_scenario", "world"):
            continue
        a, b = getattr(old, f.name), getattr(new, f.name)
        if f.name == "haptic":
            keys = [k.name for k in dataclasses.fields(a)
                    if k.name not in TUNABLES and getattr(a, k.name) != getattr(b, k.name)]
            out += [f"[haptic] {k}" for k in keys]
        elif a != b:
            out.append(f"[{f.name}]")
    return out
