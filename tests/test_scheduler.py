"""The fixed-rate scheduler, the loop's timing report, the degraded state and the clean stop."""

from __future__ import annotations

import itertools
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from zenoh_util import wait_for

from ebsm.boundary import Boundary
from ebsm.params import EbsmParams
from firmware_iface.can_protocol import Mode
from firmware_iface.device import Device
from firmware_iface.memory_link import MemoryLink
from firmware_iface.params import DeviceParams
from firmware_iface.realtime import IDLE_EVERY_S, TickStats, run_fixed_rate
from haptic.config import load_all
from haptic.devices import open_device
from haptic.loop import BoundaryMailbox, HapticLoop
from haptic.params import HapticParams
from sim_device.emulator import VirtualJoystick

_CHANNELS = itertools.count()


def test_run_fixed_rate_keeps_the_rate_and_reports_it() -> None:
    seen: list[float] = []
    stats = run_fixed_rate(lambda now, dt: seen.append(dt), 500.0, lambda: False,
                           duration_s=0.2)
    report = stats.report()
    # Every deadline of the 0.2 s is either ticked or counted as missed, however loaded the
    # machine; the rate reported is the one the ticks' own stamps give.
    assert report.ticks == len(seen)
    assert report.ticks + report.missed_ticks == pytest.approx(100, abs=2)
    assert stats.first_s is not None and stats.last_s is not None
    assert report.rate_hz == pytest.approx((report.ticks - 1) / (stats.last_s - stats.first_s))
    assert set(report.period_error_us) == {"p50", "p99", "p999", "max"}
    assert set(report.tick_us) == {"p50", "p99", "max"}
    assert all(dt == pytest.approx(1 / 500.0) for dt in seen)


class _StepClock:
    """A clock that moves 1 us per reading, plus what a tick says it took: the scheduler's
    arithmetic on a busy machine, without the machine (no real stall can add overruns)."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        self.t += 1e-6
        return self.t


def test_a_late_master_skips_missed_deadlines_and_a_device_catches_up() -> None:
    clock = _StepClock()

    def slow_once(now: float, dt: float, done=[False]) -> None:  # noqa: B006
        if not done[0]:
            done[0] = True
            clock.t += 0.01

    master = run_fixed_rate(slow_once, 1000.0, lambda: False, duration_s=0.05, clock=clock,
                            spin_s=0.0)
    assert master.missed >= 5 and master.overruns <= 2
    dts: list[float] = []
    clock = _StepClock()

    def slow_then_record(now: float, dt: float, done=[False]) -> None:  # noqa: B006
        dts.append(dt)
        if not done[0]:
            done[0] = True
            clock.t += 0.01

    run_fixed_rate(slow_then_record, 1000.0, lambda: False, duration_s=0.05, max_catchup=3,
                   clock=clock, spin_s=0.0)
    assert max(dts) > 1.5e-3  # the skipped deadlines are stepped over in one longer tick


def _idle_runs(tick_cost_s: float) -> tuple[TickStats, list[float]]:
    """0.2 s at 1 kHz on a step clock whose ticks each take ``tick_cost_s``: the stats and
    the clock readings at which the slack work ran."""
    clock = _StepClock()
    ran: list[float] = []

    def tick(now: float, dt: float) -> None:
        clock.t += tick_cost_s

    def sleep(s: float) -> None:
        clock.t += s

    stats = run_fixed_rate(tick, 1000.0, lambda: False, duration_s=0.2, clock=clock,
                           spin_s=0.0, idle=lambda: ran.append(clock.t), sleep=sleep)
    return stats, ran


def test_slack_work_runs_after_every_tick_that_leaves_slack_for_it() -> None:
    stats, ran = _idle_runs(0.0003)
    assert len(ran) == stats.count and stats.idle_forced == 0


def test_a_tick_too_slow_for_the_slack_does_not_starve_the_slack_work() -> None:
    # A tick of 600 us (a slow machine's) leaves 400 us, under the 500 us the slack work
    # waits for: it still runs every IDLE_EVERY_S, as the link must (its scans go stale).
    stats, ran = _idle_runs(0.0006)
    assert stats.count > 150 and stats.idle_forced == len(ran) > 0
    assert max(np.diff([0.0, *ran])) <= IDLE_EVERY_S + 2e-3
    assert stats.report().idle_forced == stats.idle_forced


def test_tick_stats_percentiles_and_recent_rate() -> None:
    stats = TickStats(1e-3)
    for k in range(100):
        stats.record(k * 0.004, 0.002 if k == 50 else 0.0, 1e-5)
    assert stats.overruns == 1
    assert stats.recent_rate_hz() == pytest.approx(250.0)
    assert stats.report().period_error_us["max"] == pytest.approx(2000.0)


def _loop_on_virtual_joystick(rate_hz: float = 1000.0) -> tuple[HapticLoop, VirtualJoystick]:
    channel = f"sched-{next(_CHANNELS)}"
    dev_params = DeviceParams()
    joystick = VirtualJoystick(channel, dev_params).start()
    device = Device(lambda: MemoryLink(channel), dev_params.spec,
                    dev_params.node_id, master_watchdog_s=0.05)
    device.open()
    ebsm = EbsmParams()
    return (HapticLoop(HapticParams(rate_hz=rate_hz), ebsm, device, free_for_an_hour(ebsm),
                       dims=2), joystick)


def free_for_an_hour(ebsm: EbsmParams) -> BoundaryMailbox:
    """A mailbox holding the free boundary, fresh for an hour (no scans needed)."""
    mailbox = BoundaryMailbox()
    mailbox.publish(Boundary.free(ebsm), time.monotonic() + 3600.0)
    return mailbox


def test_the_loop_reports_degraded_below_400_hz() -> None:
    loop, joystick = _loop_on_virtual_joystick(rate_hz=200.0)
    try:
        loop.run(0.4)
        assert loop.stats.count > 40 and loop.degraded
        fast, joystick2 = _loop_on_virtual_joystick(rate_hz=1000.0)
        try:
            fast.run(0.3)
            assert not fast.degraded
        finally:
            fast.device.close()
            joystick2.stop()
    finally:
        loop.device.close()
        joystick.stop()


def test_stop_ends_with_forces_off_and_a_zero_set_point() -> None:
    loop, joystick = _loop_on_virtual_joystick()
    try:
        worker = threading.Thread(target=loop.run)
        worker.start()
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and not (loop.last and loop.last.gain > 0):
            time.sleep(0.01)
        assert loop.last is not None and loop.last.mode is Mode.POSITION
        loop.stop()
        worker.join(timeout=2.0)
        assert not worker.is_alive()
        assert not np.any(loop.setpoint.v_star)
        assert wait_for(lambda: joystick.firmware.mode is Mode.IDLE
                        and not joystick.firmware.motors_on, 2.0)
    finally:
        loop.device.close()
        joystick.stop()


def test_a_master_that_starts_late_still_engages_under_the_simulated_pilot(
    tmp_path: Path,
) -> None:
    # The simulated pilot takes the stick when the forces come on. A master that opens the
    # device and starts its loop only once the joystick's clock is past 1 s (a slow start)
    # still finds the handle hand-free, engages, and then feels the hand push it to v_ref.
    scene = tmp_path / "push.toml"
    scene.write_text("[operator]\nv_ref = [[0.0, 0.3, 0.0]]\n")
    cfg = load_all([scene])
    with open_device(cfg) as (device, joystick):
        assert joystick is not None
        assert wait_for(lambda: joystick.firmware.time_s > 1.0, 10.0)
        assert not np.any(joystick.firmware.hand_force_n)
        loop = HapticLoop(cfg.haptic, cfg.ebsm, device, free_for_an_hour(cfg.ebsm), dims=2)
        worker = threading.Thread(target=loop.run, daemon=True)
        worker.start()
        try:
            assert wait_for(lambda: loop.setpoint is not None
                              and loop.setpoint.v_ref[0] > 0.2, 20.0), loop.setpoint
            assert loop.last is not None and loop.last.gain > 0.0
        finally:
            loop.stop()
            worker.join(timeout=3.0)

