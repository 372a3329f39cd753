"""Config reload while running: tunables apply ramped after validation; a bad edit is refused
with its one-line error and the old values stay."""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import pytest

from firmware_iface.device import Device
from firmware_iface.memory_link import MemoryLink
from haptic.config import load_all
from haptic.loop import BoundaryMailbox, HapticLoop
from haptic.reload import ConfigWatcher
from haptic.session import MasterSession
from sim_device.emulator import LockstepJoystick

_CHANNELS = itertools.count()


def _write(path: Path, text: str) -> None:
    path.write_text(text)
    st = os.stat(path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10_000_000))


@pytest.fixture
def running(tmp_path: Path):
    cfg_path = tmp_path / "console.toml"
    _write(cfg_path, "[haptic]\nk_s = 0.1\nstiffness = 1000.0\n")
    cfg = load_all([str(cfg_path)])
    channel = f"reload-{next(_CHANNELS)}"
    joystick = LockstepJoystick(channel, cfg.device_params)
    joystick.open()
    device = Device(lambda: MemoryLink(channel), cfg.device_params.spec)
    device.open()
    loop = HapticLoop(cfg.haptic, cfg.ebsm, device, BoundaryMailbox(), dims=2)
    watcher = ConfigWatcher([cfg_path], cfg, MasterSession(cfg, loop, None).set_tunable)
    yield cfg_path, loop, watcher
    device.close()
    joystick.close()


def test_a_tunable_edit_is_applied_ramped(running) -> None:
    path, loop, watcher = running
    assert watcher.poll() == []
    _write(path, "[haptic]\nk_s = 0.08\nstiffness = 1000.0\n")
    lines = watcher.poll()
    assert lines == [f"{path}: [haptic] k_s 0.1 -> 0.08 (ramped)"]
    assert loop.tunables.gains().k_s == pytest.approx(0.1)  # ramped, not stepped
    for _ in range(int(loop.haptic.param_ramp_s * 1000) + 5):
        loop.tick()
    assert loop.tunables.gains().k_s == pytest.approx(0.08)


def test_an_invalid_edit_is_refused_and_the_old_values_stay(running) -> None:
    path, loop, watcher = running
    _write(path, "[haptic]\nk_s = -1.0\n")
    assert watcher.poll() == [f"{path}: [haptic] k_s must be > 0, got -1.0 (reload refused, the "
                              "old values stay)"]
    _write(path, "[haptic]\nk_s = 0.1\nstiffness = 99999.0\n")
    (line,) = watcher.poll()
    assert "stiffness must be <= 5000" in line and "stays 1000" in line
    assert loop.tunables.target("stiffness") == pytest.approx(1000.0)


def test_other_changes_wait_for_the_next_start(running) -> None:
    path, _loop, watcher = running
    _write(path, '[haptic]\nk_s = 0.1\nstiffness = 1000.0\nmode = "impedance"\n')
    lines = watcher.poll()
    assert any("[haptic] mode" in line and "next start" in line for line in lines)
