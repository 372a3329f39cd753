"""The whole system across processes on 127.0.0.1: ``haptic vehicle-sim`` and ``haptic console
--headless`` (simulated joystick, scripted hand), and the faults of the link: the vehicle frozen
or killed, the master killed."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from zenoh_util import endpoint, free_port, wait_for

from haptic.app import master, vehicle_process
from haptic.config import load_all
from haptic.loop import LoopState
from haptic.scenario import offline_scenario
from sim_device.vehicle_node import VehicleNode

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="process signals as on Linux")

SCENARIO = """
name = "{name}"
duration = {duration}
dt = 0.002
dims = 2

[scanner]
fov_deg = 360.0
beams = 360
rate_hz = 40.0

[vehicle]
position = [1.8, 0.0]
yaw_deg = 180.0

[[world.obstacles]]
kind = "point"
position = [0.0, 0.0]
velocity = [{speed}, 0.0]
move_after = {move_after}

[operator]
v_ref = [[0.0, 0.5, 0.0]]
"""


def scenario(tmp_path: Path, name: str = "static", duration: float = 8.0, speed: float = 0.0,
             move_after: float = 0.0) -> Path:
    """A short paper-like scenario file: 1.8 m from a point obstacle, full speed toward it."""
    path = tmp_path / f"{name}.toml"
    path.write_text(SCENARIO.format(name=name, duration=duration, speed=speed,
                                    move_after=move_after))
    return path


@contextlib.contextmanager
def console(files: list[Path], connect: str, duration: float) -> Iterator[subprocess.Popen]:
    """``haptic console --headless --json`` as its own process; ended by the test."""
    args = [sys.executable, "-m", "haptic.cli", "console", "--headless", "--json",
            "--duration", str(duration), "--connect", connect]
    for f in files:
        args += ["--config", str(f)]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


def _vehicle_summary(proc: subprocess.Popen) -> dict:
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=20.0)
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


def test_two_processes_stop_at_d_sf_and_their_summaries_agree(tmp_path: Path) -> None:
    files = [scenario(tmp_path)]
    ep = endpoint(free_port())
    with vehicle_process([str(f) for f in files], ep, 60.0) as vehicle:
        with console(files, ep, 8.0) as master_proc:
            out, err = master_proc.communicate(timeout=60.0)
            assert master_proc.returncode == 0, err
        summary = _vehicle_summary(vehicle)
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


def test_a_moving_obstacle_is_kept_clear_of(tmp_path: Path) -> None:
    files = [scenario(tmp_path, "moving", duration=10.0, speed=0.3, move_after=4.0)]
    ep = endpoint(free_port())
    with vehicle_process([str(f) for f in files], ep, 60.0) as vehicle:
        with console(files, ep, 10.0) as master_proc:
            _, err = master_proc.communicate(timeout=60.0)
            assert master_proc.returncode == 0, err
        summary = _vehicle_summary(vehicle)
    # lambda_eq = 2 d_sf / sqrt(1 + 0.36) - d_sf = 0.572 m; no collision, well above Lemma 2
    assert not summary["collision"]
    assert summary["min_distance"] > (2**0.5 - 1) * 0.8


@contextlib.contextmanager
def running_master(files: list[Path], connect: str) -> Iterator:
    """The master's loop running in a thread of this process, against ``connect``."""
    cfg = load_all([str(f) for f in files])
    with master(cfg, connect) as (loop, link):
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


def _zeroed(loop) -> bool:
    sp = loop.setpoint
    return sp is not None and not np.any(sp.v_star)


def test_a_frozen_vehicle_zeroes_the_set_point_and_recovers(tmp_path: Path) -> None:
    files = [scenario(tmp_path, duration=60.0)]
    ep = endpoint(free_port())
    with vehicle_process([str(f) for f in files], ep, 60.0) as vehicle, running_master(
        files, ep
    ) as (loop, link):
        assert wait_for(lambda: _moving(loop) and link.link_up, 10.0)
        os.kill(vehicle.pid, signal.SIGSTOP)
        try:
            t0 = time.monotonic()
            assert wait_for(lambda: _zeroed(loop) and not link.link_up, 3.0)
            took = time.monotonic() - t0
            # the scan timeout (0.2 s) zeroes the set point; the link timeout (0.5 s) marks it down
            assert took < loop.ebsm.scan_timeout + link.params.link_timeout_s + 0.5
            assert loop.setpoint.state is LoopState.STALE_SCAN
        finally:
            os.kill(vehicle.pid, signal.SIGCONT)
        assert wait_for(lambda: link.link_up and _moving(loop), 5.0)


def test_a_killed_vehicle_is_seen_down_and_a_new_one_is_flown(tmp_path: Path) -> None:
    files = [scenario(tmp_path, duration=60.0)]
    ep = endpoint(free_port())
    with running_master(files, ep) as (loop, link):
        with vehicle_process([str(f) for f in files], ep, 60.0) as vehicle:
            assert wait_for(lambda: _moving(loop) and link.link_up, 30.0)
            vehicle.kill()
            vehicle.wait()
            assert wait_for(lambda: _zeroed(loop) and not link.link_up, 3.0)
        with vehicle_process([str(f) for f in files], ep, 60.0):
            assert wait_for(lambda: link.link_up and _moving(loop), 30.0)


def test_a_killed_master_leaves_the_vehicle_hovering(tmp_path: Path) -> None:
    files = [scenario(tmp_path, duration=60.0)]
    cfg = load_all([str(f) for f in files])
    port = free_port()
    from haptic.app import vehicle_link

    node = VehicleNode(vehicle_link(cfg.link, endpoint(port)), offline_scenario(cfg),
                       cfg.vehicle_node)
    summary: list[dict] = []
    runner = threading.Thread(target=lambda: summary.append(node.run(60.0)), daemon=True)
    runner.start()
    try:
        assert node.ready.wait(10.0)
        with console(files, endpoint(port), 60.0) as master_proc:
            assert wait_for(lambda: not node.hovering and node.holder is not None, 15.0)
            master_proc.kill()
            master_proc.wait()
            t0 = time.monotonic()
            assert wait_for(lambda: node.hovering, 2.0)
            assert time.monotonic() - t0 < cfg.link.vehicle_setpoint_timeout_s + 0.3
        assert np.linalg.norm(node.vehicle.velocity_mps) == pytest.approx(0.0, abs=1e-9)
    finally:
        node.stop()
        runner.join(timeout=5.0)
    assert summary and not summary[0]["collision"]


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
    assert set(counts) == {"/telemetry", "/boundary", "/scan", "/setpoint", "/device", "/link",
                           "/vehicle"}
    assert all(n > 40 for n in counts.values())  # 20 Hz for ~4 s
    out = subprocess.run([sys.executable, "-m", "haptic.cli", "plot", str(rec), "--out",
                          str(tmp_path / "plots")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    pngs = [Path(line) for line in out.stdout.split()]
    assert pngs and all(p.suffix == ".png" and p.stat().st_size > 10_000 for p in pngs)
