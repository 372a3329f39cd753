"""The whole system across processes on 127.0.0.1: ``haptic vehicle-sim`` and ``haptic console
--headless`` (simulated joystick, scripted hand), and the faults of the link: the vehicle frozen
or killed, the master killed."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from zenoh_util import endpoint, free_port, link, raw_session, wait_for

from bench.guard_bench import lemma2_bound_m, master_console
from firmware_iface import vehicle_messages as vm
from firmware_iface.zenoh_session import LinkParams
from haptic.config import load_all
from haptic.loop import HapticLoop, LoopState
from haptic.recorder import CHANNELS
from haptic.scenario import offline_scenario
from haptic.session import MasterSession
from haptic.vehicle import onboard_node, vehicle_process
from sim_device.closed_loop import run

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="process signals as on Linux")

SCENARIO = """
name = "{name}"
duration = {duration}
dt = 0.002
dims = 2

[ebsm]
d_sf = {d_sf}

[scanner]
fov_deg = 360.0
beams = 360
rate_hz = 40.0

[vehicle]
position = [{x0}, 0.0]
yaw_deg = 180.0

[[world.obstacles]]
kind = "point"
position = [0.0, 0.0]
velocity = [{speed}, 0.0]
move_after = {move_after}

[operator]
v_ref = [[0.0, 0.5, 0.0]]

[link]
vehicle = "uav1"  # the vehicle's name, and the one the master flies (without it: none)
"""


def scenario(tmp_path: Path, name: str = "static", duration: float = 8.0, speed: float = 0.0,
             move_after: float = 0.0, x0: float = 1.8, d_sf: float = 0.8) -> Path:
    """A short paper-like scenario file: ``x0`` (1.8 m) from a point obstacle, full speed
    toward it; the obstacle moves toward the vehicle at ``speed`` after ``move_after``."""
    path = tmp_path / f"{name}.toml"
    path.write_text(SCENARIO.format(name=name, duration=duration, speed=speed,
                                    move_after=move_after, x0=x0, d_sf=d_sf))
    return path


def offline_min_distance(path: Path, duration_s: float | None = None) -> float:
    """``haptic simulate``'s least clearance for the scenario in ``path``."""
    sc = offline_scenario(load_all([str(path)]))
    if duration_s is not None:
        sc = dataclasses.replace(sc, duration_s=duration_s)
    return float(run(sc).summary["min_distance"])


def lemma2_bound(d_sf: float, speed: float) -> float:
    """Lemma 2's bound for these scenes (v_max 0.5 m/s, scans at 40 Hz)."""
    return lemma2_bound_m(d_sf, speed, 0.5, 40.0)


def console(files: list[Path], connect: str, duration: float) -> Any:
    """``haptic console --headless --json`` as its own process; ended by the test."""
    return master_console([str(f) for f in files], connect, duration)


def _vehicle_summary(proc: subprocess.Popen) -> dict:
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=20.0)
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


def _two_processes(files: list[Path], duration: float) -> tuple[dict, str]:
    """``haptic vehicle-sim`` and ``haptic console`` (for ``duration`` s) as processes on a
    free port: the vehicle's summary and the console's output, both having ended cleanly."""
    ep = endpoint(free_port())
    with vehicle_process([str(f) for f in files], ep, 60.0) as vehicle:
        with console(files, ep, duration) as master_proc:
            out, err = master_proc.communicate(timeout=60.0)
            assert master_proc.returncode == 0, err
        return _vehicle_summary(vehicle), out


def test_two_processes_stop_at_d_sf_and_their_summaries_agree(tmp_path: Path) -> None:
    summary, out = _two_processes([scenario(tmp_path)], 8.0)
    m = json.loads(out.strip().splitlines()[-1])
    assert not summary["collision"]
    assert summary["min_distance"] >= 0.8 - 0.01
    assert np.linalg.norm(summary["final_position"]) == pytest.approx(0.8, abs=0.03)
    assert m["vehicle"]["min_clearance_m"] == pytest.approx(summary["min_distance"], abs=0.02)
    np.testing.assert_allclose(m["vehicle"]["position"], summary["final_position"], atol=0.03)
    assert m["link"]["control"] == "granted" and m["link"]["scans"] > 200
    assert summary["link"]["setpoints"] == pytest.approx(m["link"]["setpoints"], rel=0.05)
    for key in ("loop", "device", "link", "haptic"):
        assert key in m
    assert m["device"]["frames_bad"] == 0


MOVING_SCENES = {  # name: (d_sf, obstacle speed); v_max 0.5
    "0.2 m/s, d_sf 0.8 (the paper's Fig. 3)": (0.8, 0.2),
    "half of v_max, d_sf 1.0": (1.0, 0.25),
    "0.5 m/s = v_max, d_sf 0.8 (the paper's Fig. 4)": (0.8, 0.5),
}


@pytest.mark.parametrize("name", sorted(MOVING_SCENES))
def test_moving_obstacles_through_the_whole_system_keep_the_offline_clearance(
    tmp_path: Path, name: str
) -> None:
    # haptic sim --headless: joystick, master, zenoh and the onboard node in their own
    # processes. The node guards with its own scans in simulated time, so the clearance is
    # the offline one (within 0.1 m) whatever the master's machine is doing.
    d_sf, speed = MOVING_SCENES[name]
    path = scenario(tmp_path, "moving", duration=9.0, speed=speed, move_after=2.0,
                    x0=d_sf + 0.15, d_sf=d_sf)
    offline = offline_min_distance(path)
    summary = _sim_json(path)
    assert not summary["collision"]
    assert summary["min_distance"] >= lemma2_bound(d_sf, speed)
    assert summary["min_distance"] == pytest.approx(offline, abs=0.1)
    assert summary["guard"]["steps"]["discharge"] > 0


def _sim_json(path: Path, *extra: str) -> dict:
    proc = subprocess.run(
        [sys.executable, "-m", "haptic.cli", "sim", "--headless", "--json", "--scenario",
         str(path), *extra], capture_output=True, text=True, timeout=180,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_through_a_mavlink_autopilot_double_the_vehicle_stops_at_d_sf(
    tmp_path: Path, flavour: str
) -> None:
    # joystick, master, zenoh, haptic vehicle (MAVLink adapters, take_control) and the
    # autopilot double on UDP: the node asks for OFFBOARD / GUIDED and flies it to d_sf. While
    # the node still flies its conservative prior (the double's near-perfect tracking is not
    # always identified within the run) the vehicle stops short and creeps in at the prior's
    # pace (docs/method.md, Lag): then it may end up to 0.1 m short, never inside
    summary = _sim_json(scenario(tmp_path, "static", duration=8.0, x0=1.3), "--vehicle",
                        flavour)
    assert not summary["collision"]
    assert summary["min_distance"] >= 0.8 - 0.03
    autopilot = summary["autopilot"]
    response = autopilot["response"]
    short = 0.03 + response["drift_margin_m"] + (0.0 if response["confident"] else 0.07)
    final = math.hypot(*summary["final_position"][:2])
    assert 0.8 - 0.03 <= final <= 0.8 + short, (final, response)
    assert autopilot["kind"] == flavour and autopilot["armed"] == 1
    assert autopilot["mode"] == ("OFFBOARD" if flavour == "px4" else "GUIDED")
    assert autopilot["mavlink"]["mode change accepted"] == 1
    assert autopilot["double"]["setpoints_accepted"] > 50
    assert summary["vehicle_link"]["setpoints"] > 0 and summary["link"]["control"] == "granted"


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_through_a_mavlink_autopilot_double_a_moving_obstacle_is_kept_clear_of(
    tmp_path: Path, flavour: str
) -> None:
    path = scenario(tmp_path, "moving", duration=7.0, speed=0.3, move_after=1.5, x0=0.95)
    summary = _sim_json(path, "--vehicle", flavour)
    assert not summary["collision"]
    # the double's range sensor scans at 40 Hz like the scenario's scanner
    assert summary["min_distance"] >= lemma2_bound(0.8, 0.3)
    assert summary["guard"]["steps"]["discharge"] > 0


def _watch_states(session: Any, key: str, seen: list) -> Any:
    return session.declare_subscriber(
        key, lambda s: seen.append(vm.decode(s.payload.to_bytes(), vm.Kind.STATE)))


def test_a_master_stopped_for_6_s_leaves_the_vehicle_guarded(tmp_path: Path) -> None:
    # the pilot flies toward the obstacle, which starts closing in at 0.3 m/s; the master
    # process is then stopped (SIGSTOP) for 6 s: the vehicle flies v_in = 0, and its guard
    # still discharges, so the clearance is the offline one (the master pushing throughout)
    path = scenario(tmp_path, "sigstop", duration=60.0, speed=0.3, move_after=4.0)
    offline = offline_min_distance(path, 14.0)
    ep = endpoint(free_port())
    states: list = []
    with vehicle_process([str(path)], ep, 90.0) as vehicle, \
            raw_session(link(connect=ep)) as raw:
        sub = _watch_states(raw, LinkParams().keys.state, states)
        try:
            with console([path], ep, 60.0) as master_proc:
                def closing() -> bool:
                    s = states[-1] if states else None
                    return isinstance(s, vm.StateMessage) and s.clearance_m < 0.75
                assert wait_for(closing, 40.0)  # the obstacle is pushing in
                os.kill(master_proc.pid, signal.SIGSTOP)
                try:
                    time.sleep(6.0)  # the scenario: the master is stopped for 6 s
                    during = [s for s in states[-150:] if isinstance(s, vm.StateMessage)]
                finally:
                    os.kill(master_proc.pid, signal.SIGCONT)
                time.sleep(1.0)
                master_proc.send_signal(signal.SIGINT)
                master_proc.communicate(timeout=30.0)
        finally:
            sub.undeclare()
        summary = _vehicle_summary(vehicle)
    assert any(s.guard == "discharge" and s.flags & vm.StateFlag.HOVERING for s in during)
    assert not summary["collision"]
    assert summary["min_distance"] >= lemma2_bound(0.8, 0.3)
    assert summary["min_distance"] == pytest.approx(offline, abs=0.1)


def test_a_moving_obstacle_is_kept_clear_of(tmp_path: Path) -> None:
    files = [scenario(tmp_path, "moving", duration=10.0, speed=0.3, move_after=4.0)]
    summary, _ = _two_processes(files, 10.0)
    # lambda_eq = 2 d_sf / sqrt(1 + 0.36) - d_sf = 0.572 m; no collision, well above Lemma 2
    assert not summary["collision"]
    assert summary["min_distance"] > (2**0.5 - 1) * 0.8


@contextlib.contextmanager
def running_master(files: list[Path], connect: str) -> Iterator:
    """The master's loop running in a thread of this process, against ``connect``."""
    cfg = load_all([str(f) for f in files])
    with MasterSession.open(cfg, connect) as session:
        loop, link = session.loop, session.link
        worker = threading.Thread(target=loop.run, kwargs={"idle": link.service},
                                  daemon=True)
        worker.start()
        try:
            yield loop, link
        finally:
            loop.stop()
            worker.join(timeout=3.0)


def _moving(loop) -> bool:
    sp = loop.setpoint
    return sp is not None and sp.state is LoopState.OK and float(np.linalg.norm(sp.v_star)) > 0.05


def _seen(loop: HapticLoop, link: Any) -> str:
    """What the master saw, for a failed wait's message."""
    return (f"state {loop.state}, set point {loop.setpoint}, link up {link.link_up}, "
            f"{link.stats()}, ticks {loop.stats.count}, slack runs {loop.stats.idle_count} "
            f"({loop.stats.idle_forced} forced)")


def _zeroed(loop) -> bool:
    sp = loop.setpoint
    return sp is not None and not np.any(sp.v_star)


def _slowed_ticks(monkeypatch: pytest.MonkeyPatch, extra_s: float) -> None:
    """Every tick of the master's loop made ``extra_s`` longer (busy), as on a slow machine."""
    tick = HapticLoop.tick

    def slow(self: HapticLoop, now_s: float) -> None:
        end = time.perf_counter() + extra_s
        while time.perf_counter() < end:
            pass
        tick(self, now_s)

    monkeypatch.setattr(HapticLoop, "tick", slow)


def test_a_master_whose_ticks_leave_the_link_no_slack_still_flies_the_vehicle(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Ticks of 550 us (a slow machine's) leave less than the 500 us of slack the link's slice
    # waits for: it runs anyway every few ticks, so scans arrive, the set point is not held at
    # zero as stale, and the vehicle is flown toward the obstacle.
    _slowed_ticks(monkeypatch, 550e-6)
    files = [scenario(tmp_path, duration=60.0)]
    ep = endpoint(free_port())
    with vehicle_process([str(f) for f in files], ep, 60.0), running_master(
        files, ep
    ) as (loop, link):

        def clearance_m() -> float:
            state = link.latest_state()
            return math.inf if state is None else state[0].clearance_m

        assert wait_for(lambda: clearance_m() < 1.5, 30.0), _seen(loop, link)
        assert link.counters.scans > 10 and loop.stats.idle_forced > 0, _seen(loop, link)
        assert loop.state is LoopState.OK, _seen(loop, link)


def test_a_frozen_vehicle_zeroes_the_set_point_and_recovers(tmp_path: Path) -> None:
    files = [scenario(tmp_path, duration=60.0)]
    ep = endpoint(free_port())
    with vehicle_process([str(f) for f in files], ep, 60.0) as vehicle, running_master(
        files, ep
    ) as (loop, link):
        assert wait_for(lambda: _moving(loop) and link.link_up, 30.0), _seen(loop, link)
        os.kill(vehicle.pid, signal.SIGSTOP)
        try:
            t0 = time.monotonic()
            assert wait_for(lambda: _zeroed(loop) and not link.link_up, 3.0), _seen(loop, link)
            took = time.monotonic() - t0
            # the scan timeout (0.2 s) zeroes the set point; the link timeout (0.5 s) marks it down
            assert took < loop.ebsm.scan_timeout + link.params.link_timeout_s + 0.5
            assert loop.setpoint.state is LoopState.STALE_SCAN
        finally:
            os.kill(vehicle.pid, signal.SIGCONT)
        assert wait_for(lambda: link.link_up and _moving(loop), 5.0), _seen(loop, link)


def test_a_killed_vehicle_is_seen_down_and_a_new_one_is_flown(tmp_path: Path) -> None:
    files = [scenario(tmp_path, duration=60.0)]
    ep = endpoint(free_port())
    with running_master(files, ep) as (loop, link):
        with vehicle_process([str(f) for f in files], ep, 60.0) as vehicle:
            assert wait_for(lambda: _moving(loop) and link.link_up, 30.0), _seen(loop, link)
            vehicle.kill()
            vehicle.wait()
            assert wait_for(lambda: _zeroed(loop) and not link.link_up, 3.0), _seen(loop, link)
        with vehicle_process([str(f) for f in files], ep, 60.0):
            assert wait_for(lambda: link.link_up and _moving(loop), 30.0), _seen(loop, link)


def test_a_killed_master_leaves_the_vehicle_hovering(tmp_path: Path) -> None:
    files = [scenario(tmp_path, duration=60.0)]
    cfg = load_all([str(f) for f in files])
    port = free_port()
    node = onboard_node(cfg, endpoint(port), sim=True)
    summary: list[dict] = []
    runner = threading.Thread(target=lambda: summary.append(node.run(60.0)), daemon=True)
    runner.start()
    try:
        assert node.ready.wait(10.0)
        with console(files, endpoint(port), 60.0) as master_proc:
            assert wait_for(lambda: not node.hovering and node.control.holder is not None, 15.0)
            master_proc.kill()
            master_proc.wait()
            t0 = time.monotonic()
            assert wait_for(lambda: node.hovering, 2.0)
            assert time.monotonic() - t0 < cfg.onboard.setpoint_timeout_s + 0.5
        vehicle = node.autopilot.vehicle
        assert wait_for(lambda: np.linalg.norm(vehicle.velocity_mps) < 1e-9, 2.0)
    finally:
        node.stop()
        runner.join(timeout=5.0)
    assert summary and not summary[0]["collision"]


def test_a_500_hz_loop_flies_end_to_end(tmp_path: Path) -> None:
    config = tmp_path / "rate.toml"
    config.write_text("[haptic]\nrate_hz = 500.0\n")
    proc = subprocess.run(
        [sys.executable, "-m", "haptic.cli", "sim", "--headless", "--json", "--duration", "5",
         "--config", str(config), "--scenario", str(scenario(tmp_path, duration=5.0))],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["machine"]["rate_hz"] == 500.0  # judged against the configured period
    assert summary["loop"]["tick_us"]["p50"] > 0 and summary["haptic"]["exceptions"] == 0
    assert summary["device"]["frames_bad"] == 0 and summary["device"]["frames_ok"] > 0
    assert summary["link"]["control"] == "granted" and summary["link"]["setpoints"] > 0
    assert not summary["collision"]
    assert summary["min_distance"] >= 0.8 - 0.02  # d_sf, as at 1 kHz


def test_a_recorded_sim_run_holds_every_channel_and_plots(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    rec = tmp_path / "session.mcap"
    proc = subprocess.run(
        [sys.executable, "-m", "haptic.cli", "sim", "--headless", "--json", "--duration", "4",
         "--scenario", str(scenario(tmp_path, duration=4.0)), "--record", str(rec)],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert not summary["collision"]
    with rec.open("rb") as fh:
        stats = make_reader(fh).get_summary()
    counts = {c.topic: stats.statistics.channel_message_counts[c.id]
              for c in stats.channels.values()}
    assert set(counts) == set(CHANNELS)
    report = summary["recording"]
    assert report["error"] is None and report["dropped"] == 0 and report["polls"] > 0
    # every poll handed to the writer is in the file, on every channel a poll always has
    assert report["messages"] == counts
    for topic in ("/telemetry", "/setpoint", "/device", "/link", "/vehicle"):
        assert counts[topic] == report["polls"]
    assert 0 < counts["/boundary"] <= report["polls"]
    assert counts["/ros/scan"] == counts["/scan"] > 0
    assert 0 < counts["/ros/setpoint"] <= report["polls"]
    out = subprocess.run([sys.executable, "-m", "haptic.cli", "plot", str(rec), "--out",
                          str(tmp_path / "plots")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    pngs = [Path(line) for line in out.stdout.split()]
    assert pngs and all(p.suffix == ".png" and p.stat().st_size > 10_000 for p in pngs)
