"""The SITL harness (``sim_device.sitl``): finding the firmware, and real ArduCopter and PX4
flown to a hover by the ground station's side, then stopped with nothing left running.

The flights are skipped (with the reason) when the firmware is not found; see docs/sitl.md.
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import subprocess
import sys
import tarfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from sim_device import sitl

FENCE_NE_M = [(8.0, 5.0), (8.0, -10.0), (-12.0, -10.0), (-12.0, 5.0)]
"""An inclusion fence 8 m north, 5 m east, 12 m south and 10 m west of home."""


def fence_range_m(bearing_rad: float) -> float:
    """How far the fence is from home along ``bearing_rad`` (clockwise from north)."""
    north, east = math.cos(bearing_rad), math.sin(bearing_rad)
    hits = [edge / step for edge, step in ((8.0, north), (-12.0, north), (5.0, east),
                                           (-10.0, east)) if edge * step > 1e-9]
    return min(hits)


def firmware(kind: str) -> Path:
    """The firmware of ``kind``, or skip the test saying where it was looked for."""
    try:
        return sitl.find_autopilots(None, kind)
    except sitl.SitlNotFound as error:
        pytest.skip(str(error))


@pytest.fixture
def fly() -> Iterator[Callable[..., sitl.Flight]]:
    """``fly(kind, **options)``: a prepared flight, closed at the end of the test whatever
    happens (``prepare_flight`` itself stops what it started when it fails)."""
    flights: list[sitl.Flight] = []

    def prepare(kind: str, **options: object) -> sitl.Flight:
        flight = sitl.prepare_flight(kind, firmware=firmware(kind), **options)
        flights.append(flight)
        return flight

    try:
        yield prepare
    finally:
        for flight in flights:
            flight.close()


def assert_stopped(flight: sitl.Flight) -> None:
    """Close the flight and check that the firmware exited on its signal and is gone."""
    assert flight.sitl.process is not None
    pid = flight.sitl.process.pid
    workdir = flight.sitl.workdir
    assert not flight.close(), "the firmware had to be killed"
    assert flight.sitl.stop_s < 5.0
    assert not flight.sitl.alive()
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
    assert not workdir.exists()


SETTLE_S = 20.0
"""How long a hover may take to settle at its altitude after the take-off ended."""


def assert_hovering(flight: sitl.Flight, mode: str, altitude_m: float) -> None:
    """Armed, in ``mode``, in the air near ``altitude_m`` above home: the autopilot's
    estimate and the simulator's truth (PX4 SIH's hold wanders by a few decimetres and its
    estimate is off the truth by up to about 0.6 m)."""
    gcs = flight.gcs
    assert gcs.armed()
    assert gcs.mode() == mode
    assert gcs.landed_state() == "IN_AIR"
    # the climb may still be settling when the mode says the take-off is done (measured: a
    # CPU-starved PX4 went on to 3.64 m, or was still at 2.15 m): the hold is awaited
    deadline = time.monotonic() + SETTLE_S
    while True:
        north_m, east_m, down_m = gcs.position_ned_m()
        if abs(-down_m - altitude_m) <= 0.6 or time.monotonic() > deadline:
            break
    assert -down_m == pytest.approx(altitude_m, abs=0.6)
    assert math.hypot(north_m, east_m) < 1.0
    true_n_m, true_e_m, true_d_m = gcs.truth_ned_m()
    assert -true_d_m == pytest.approx(altitude_m, abs=1.0)
    assert math.hypot(true_n_m, true_e_m) < 1.0


def sector_ranges_m(gcs: sitl.GroundStation) -> dict[int, float]:
    """The range of each of the 8 horizontal DISTANCE_SENSOR sectors (by orientation), m."""
    gcs.request_streams({"DISTANCE_SENSOR": 10.0})
    seen: dict[int, float] = {}

    def all_sectors(msg: Any) -> bool:
        if msg.orientation < 8:  # not the upward one (orientation 24)
            seen[msg.orientation] = msg.current_distance / 100
        return len(seen) == 8

    gcs.wait_message("DISTANCE_SENSOR", 10.0, "not every sector seen", all_sectors)
    return seen


def test_find_autopilots_explicit_path_not_found_is_one_line(tmp_path: Path) -> None:
    bogus = tmp_path / "nowhere"
    with pytest.raises(sitl.SitlNotFound) as caught:
        sitl.find_autopilots(str(bogus), "ardupilot")
    message = str(caught.value)
    assert "\n" not in message
    assert str(bogus) in message
    assert "arducopter-sitl.tar.gz" in message
    assert "HAPTIC_AUTOPILOTS" in message
    assert "./waf configure --board sitl && ./waf copter" in message


def test_find_autopilots_env_not_found_is_one_line(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(sitl.AUTOPILOTS_ENV, str(tmp_path / "empty"))
    with pytest.raises(sitl.SitlNotFound) as caught:
        sitl.find_autopilots(None, "px4")
    message = str(caught.value)
    assert "\n" not in message
    assert "no PX4 SITL found" in message
    assert str(tmp_path / "empty") in message
    assert "px4-sitl.tar.gz" in message


def test_find_autopilots_unpacks_a_tarball_once(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    source = tmp_path / "src" / "px4-sitl"
    (source / "bin").mkdir(parents=True)
    (source / "bin" / "px4").write_text("#!/bin/sh\n")
    (source / "bin" / "px4").chmod(0o755)
    shelf = tmp_path / "shelf"
    shelf.mkdir()
    with tarfile.open(shelf / "px4-sitl.tar.gz", "w:gz") as archive:
        archive.add(source, arcname="px4-sitl")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.setenv(sitl.AUTOPILOTS_ENV, str(shelf))

    found = sitl.find_autopilots(None, "px4")
    assert found.is_relative_to(tmp_path / "cache" / "haptic" / "sitl")
    assert os.access(found / "bin" / "px4", os.X_OK)
    stamp = (found / "bin" / "px4").stat().st_mtime_ns
    assert sitl.find_autopilots(None, "px4") == found
    assert (found / "bin" / "px4").stat().st_mtime_ns == stamp
    assert [p.name for p in found.parent.parent.iterdir()] == [found.parent.name]
    assert sitl.find_autopilots(str(source), "px4") == source


def test_mode_numbers_and_fence_geometry() -> None:
    assert sitl._mode_numbers("ardupilot", "GUIDED") == (4, 0)
    assert sitl._mode_numbers("px4", "AUTO.LOITER") == (4, 3)
    assert sitl._mode_numbers("px4", "offboard") == (6, 0)
    with pytest.raises(ValueError):
        sitl._mode_numbers("px4", "GUIDED")
    with pytest.raises(ValueError):
        sitl.find_autopilots(None, "betaflight")
    lat, lon = sitl.ned_offset_to_global(111.0, 0.0)
    assert lat - sitl.HOME[0] == pytest.approx(111.0 / 111319.5, rel=1e-3)
    assert lon == sitl.HOME[1]
    assert sitl.square_fence(2.0) == [(2.0, 2.0), (2.0, -2.0), (-2.0, -2.0), (-2.0, 2.0)]


def test_ardupilot_sitl_hovers_in_guided_and_sees_its_fence(fly: Callable[..., sitl.Flight]
                                                            ) -> None:
    flight = fly("ardupilot", params={"PRX1_TYPE": 10}, altitude_m=3.0, fence=FENCE_NE_M)
    assert flight.node_url == f"tcp:127.0.0.1:{5762 + 10 * flight.sitl.instance}"
    assert_hovering(flight, "GUIDED", 3.0)

    flight.gcs.request_streams({"ATTITUDE": 10.0})
    yaw_rad = flight.gcs.wait_message("ATTITUDE", 5.0).yaw
    for orientation, range_m in sector_ranges_m(flight.gcs).items():
        # ArduPilot's simulated sensor: the ray through the middle of each sector
        expected_m = fence_range_m(yaw_rad + math.radians(45.0 * orientation))
        assert range_m == pytest.approx(expected_m, abs=0.5), orientation
    assert_stopped(flight)


def test_px4_sitl_hovers_in_auto_loiter(fly: Callable[..., sitl.Flight]) -> None:
    flight = fly("px4", altitude_m=3.0)
    assert flight.node_url == f"udpin:127.0.0.1:{14540 + flight.sitl.instance}"
    assert flight.gcs.target_system == flight.sitl.instance + 1
    assert flight.gcs.read_param("COM_OBL_RC_ACT") == 5
    assert_hovering(flight, "AUTO.LOITER", 3.0)
    assert_stopped(flight)


LOCK_HOLDER = """
import fcntl, os, sys
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o644)
fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
print("locked", flush=True)
sys.stdin.read()
"""


@contextlib.contextmanager
def px4_lock_held(instance: int) -> Iterator[None]:
    """PX4's lock of ``instance`` held the way a running PX4 holds it: a POSIX record lock,
    by another process (a process never conflicts with its own POSIX locks)."""
    path = sitl.Px4Sitl.lock_folder / f"px4_lock-{instance}"
    created = not path.exists()
    holder = subprocess.Popen([sys.executable, "-c", LOCK_HOLDER, str(path)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline() == "locked\n"
        yield
    finally:
        holder.kill()
        holder.communicate()
        if created:
            path.unlink(missing_ok=True)


def first_free(cls: type[sitl.SitlProcess]) -> int:
    """The instance ``cls`` would pick now."""
    probe = cls.__new__(cls)
    return next(n for n in sitl.INSTANCES if probe.instance_free(n))


def test_ardupilot_sitl_skips_an_instance_whose_port_is_taken() -> None:
    path = firmware("ardupilot")
    taken = first_free(sitl.ArduCopterSitl)
    with socket.socket() as squatter:
        squatter.bind(("0.0.0.0", 5762 + 10 * taken))
        with sitl.ArduCopterSitl(path) as process:
            assert process.instance != taken
            assert process.alive()
        assert not process.alive()
        with pytest.raises(sitl.SitlError, match=f"instance {taken} is taken"):
            sitl.ArduCopterSitl(path, instance=taken)


def test_px4_sitl_skips_a_locked_instance_and_retries_a_lost_race(
        monkeypatch: pytest.MonkeyPatch) -> None:
    path = firmware("px4")
    taken = first_free(sitl.Px4Sitl)
    with px4_lock_held(taken):
        with sitl.Px4Sitl(path) as process:
            assert process.instance != taken
        really_free = sitl.Px4Sitl.instance_free
        monkeypatch.setattr(sitl.Px4Sitl, "instance_free",
                            lambda self, n: n == taken or really_free(self, n))
        with sitl.Px4Sitl(path) as process:  # PX4 itself finds the lock taken: next one
            assert process.instance != taken
            assert "already running" in process.log_path.read_text()
        assert not process.alive()


class _RacedSitl(sitl.SitlProcess):
    """A firmware that finds instance 0 taken and says so as it exits (PX4's lost race), and
    starts on any other: a shell one-liner, so the retry is tested without real firmware."""

    kind = "raced"
    started_marker = "listening"
    busy_markers = ("already running",)

    def command(self) -> list[str]:
        if self.instance == 0:
            return ["sh", "-c", "echo 'server already running for instance 0'; exit 255"]
        return ["sh", "-c", "echo listening; exec sleep 30"]

    def instance_free(self, instance: int) -> bool:
        return True


def test_a_lost_race_is_retried_even_when_its_last_words_come_after_the_log_was_read(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The firmware may print why it stops and exit between one read of its log and the look
    at whether it still runs: the log is read again once it has exited (under load this lost
    race was taken for a crash)."""
    real = sitl.SitlProcess._log_since_launch
    reads: list[int] = []

    def late(self: sitl.SitlProcess) -> str:
        reads.append(self.instance)
        if self.instance == 0 and reads.count(0) == 1:
            assert self.process is not None
            self.process.wait(timeout=10)  # it has exited, but this read came before its words
            return ""
        return real(self)

    monkeypatch.setattr(sitl.SitlProcess, "_log_since_launch", late)
    with _RacedSitl(firmware=tmp_path) as process:
        assert process.instance == 1 and process.alive()
    assert not process.alive()
    assert reads.count(0) >= 2
