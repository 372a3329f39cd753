"""Cross-process fault tests of the device stack (issue: the device layer): ``haptic device
emulate`` on a pseudo-terminal with faults injected, read at 1 kHz by a real Device over the
serial protocol and over python-can's slcan; and ``haptic device monitor --json``."""

from __future__ import annotations

import contextlib
import json
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from test_emulator import SPEC, STOP_S, drive, emulator, stop_cleanly

from firmware_iface.can_link import CanLink
from firmware_iface.device import SERIOUS_FAULTS, Device, FrameLink
from firmware_iface.serial_link import SerialLink
from haptic.cli import main

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="pseudo-terminals as on Linux")

LINKS: dict[str, Callable[[str], FrameLink]] = {
    "serial": lambda path: SerialLink(path, 1_000_000),
    "slcan": lambda path: CanLink("slcan", path, 1_000_000, {"sleep_after_open": 0}),
}


def _device(transport: str, path: str) -> Device:
    return Device(lambda: LINKS[transport](path), SPEC, master_watchdog_s=0.02, reconnect_s=0.05)


@contextlib.contextmanager
def faulty_device(transport: str, tmp_path: Path, *faults: str) -> Iterator[Device]:
    """An open Device on ``haptic device emulate`` with ``faults`` (``name=value``) injected;
    on leaving, the device closes and the emulator must stop within a second."""
    flags = [arg for fault in faults for arg in ("--fault", fault)]
    with emulator("--transport", transport, "--link", str(tmp_path / "j"), *flags) as (
        proc, path,
    ):
        device = _device(transport, path)
        device.open()
        try:
            yield device
        finally:
            device.close()
        assert stop_cleanly(proc) < STOP_S


@pytest.mark.parametrize("transport", ["serial", "slcan"])
def test_corrupt_and_dropped_frames_are_counted_and_the_stack_goes_on(
    transport: str, tmp_path: Path
) -> None:
    with faulty_device(transport, tmp_path, "corrupt=0.05", "drop=0.05", "seed=7") as device:
        seconds = drive(device, 1.5)
        h = device.health
        frames = 2010 * seconds
        assert h.frames_bad == pytest.approx(0.05 * frames, rel=0.35)
        # a position frame is missing when dropped or corrupted (then discarded as bad)
        assert h.lost == pytest.approx((0.05 + 0.05) * 1000 * seconds, rel=0.4)
        assert h.frames_ok > 0.8 * frames
        assert not h.fault_flags & SERIOUS_FAULTS  # a corrupted frame never reads as a fault
        deadline = time.monotonic() + 1.0
        while not device.ok and time.monotonic() < deadline:  # a loaded machine may stall
            drive(device, 0.01)
        assert device.state is not None and device.ok


@pytest.mark.parametrize("transport", ["serial", "slcan"])
def test_a_stall_trips_the_master_watchdog_and_it_clears(transport: str, tmp_path: Path) -> None:
    with faulty_device(transport, tmp_path, "stall_at=0.5", "stall_s=0.3") as device:
        drive(device, 0.2)
        assert device.ok and device.health.watchdog_trips == 0
        seen_stale = False
        start = time.monotonic()
        while time.monotonic() - start < 3.0 and not (seen_stale and device.ok):
            drive(device, 0.01)
            seen_stale = seen_stale or not device.ok
        assert seen_stale and device.ok
        assert device.health.watchdog_trips >= 1 and device.health.connected


@pytest.mark.parametrize("transport", ["serial", "slcan"])
def test_disconnect_and_return_the_device_is_back_within_a_second(
    transport: str, tmp_path: Path
) -> None:
    with faulty_device(transport, tmp_path, "disconnect_at=0.5", "reconnect_after=0.5") as device:
        drive(device, 0.2)
        assert device.ok
        down_at = back_at = None
        start = time.monotonic()
        while time.monotonic() - start < 4.0 and back_at is None:
            drive(device, 0.01)
            now = time.monotonic()
            if down_at is None and not device.ok:
                down_at = now
            elif down_at is not None and device.ok:
                back_at = now
        assert down_at is not None and back_at is not None
        # down for the 0.5 s the port is away, back within a second of its return
        assert back_at - down_at < 0.5 + 1.0
        assert device.health.faults >= 1
        drive(device, 0.2)
        assert device.ok and device.state.engaged


def test_device_monitor_json_reports_the_stats(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with emulator("--transport", "serial", "--link", str(tmp_path / "j")) as (proc, path):
        cfg = tmp_path / "monitor.toml"
        cfg.write_text(f'[device]\ntransport = "serial"\nurl = "{path}"\nbaud = 1000000\n'
                       "master_watchdog_ms = 20.0\n")
        assert main(["device", "monitor", "--config", str(cfg), "--seconds", "1", "--json"]) == 0
        report = json.loads(capsys.readouterr().out)
        assert stop_cleanly(proc) < STOP_S
    for key in ("rate_hz", "frames_ok", "frames_bad", "faults", "reconnects", "last_state"):
        assert key in report
    assert report["rate_hz"] == pytest.approx(1000.0, rel=0.1)
    assert report["frames_bad"] == 0 and report["frames_ok"] > 1500
    assert len(report["last_state"]["position_m"]) == 3


def test_device_monitor_of_the_simulated_joystick(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["device", "monitor", "--seconds", "0.5", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["frames_ok"] > 500 and report["frames_bad"] == 0
