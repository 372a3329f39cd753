"""Faults the device reports itself, and failures outside rendering, end in the safe state."""

from __future__ import annotations

import itertools
import threading
import time

import numpy as np

from ebsm.boundary import Boundary
from ebsm.params import EbsmParams
from firmware_iface.params import DeviceParams
from haptic.loop import BoundaryMailbox, HapticLoop, LoopState
from haptic.params import HapticParams
from sim_device.emulator import lockstep_rig
from sim_device.hand import ForceScript
from sim_device.params import FaultParams

DT = 1e-3
_CHANNELS = itertools.count()


def _rig(faults: FaultParams | None = None):
    channel = f"loopfault-{next(_CHANNELS)}"
    params = DeviceParams(kind="admittance")
    hand = ForceScript([[0.0, 0.0, 0.0, 0.0], [0.3, 3.0, 0.0, 0.0]])
    now = [0.0]
    joystick, device = lockstep_rig(channel, params, lambda: now[0], faults, hand)
    mailbox = BoundaryMailbox()
    ebsm = EbsmParams()
    loop = HapticLoop(HapticParams(engage_ramp_s=0.05), ebsm, device, mailbox, dims=2,
                      clock=lambda: now[0])

    def run(ticks: int, joystick_ticks: bool = True) -> list:
        out = []
        for _ in range(ticks):
            now[0] += DT
            mailbox.publish(Boundary.free(ebsm), now[0])
            if joystick_ticks:
                joystick.tick(DT)
            out.append(loop.tick(now[0]))
        return out

    def close() -> None:
        device.close()
        joystick.close()

    return loop, joystick, run, close


def test_a_stuck_sensor_reported_by_the_device_zeroes_the_set_point() -> None:
    _loop, _joystick, run, close = _rig(FaultParams(stuck_sensor_at=1.0))
    try:
        before = run(990)
        assert before[-1].state is LoopState.OK and np.linalg.norm(before[-1].v_star) > 0.05
        after = run(400)
        assert after[-1].state is LoopState.DEVICE_FAULT
        assert not np.any(after[-1].v_star)
    finally:
        close()


def test_the_device_watchdog_idling_the_motors_makes_forces_re_engage_safely() -> None:
    loop, joystick, run, close = _rig()
    try:
        run(900)
        assert loop.last.gain == 1.0
        # the master stalls 80 ms (> the device's 50 ms watchdog) while the device runs on
        for _ in range(80):
            joystick.tick(DT)
        gains, states = [], []
        for _ in range(100):
            states.append(run(1)[0].state)
            gains.append(loop.last.gain)
        assert LoopState.DEVICE_FAULT in states
        back = states.index(LoopState.OK, states.index(LoopState.DEVICE_FAULT))
        assert gains[back] < 0.1  # the forces come back through the engage ramp, not at once
    finally:
        close()


def test_an_exception_outside_rendering_is_counted_and_safe(monkeypatch) -> None:
    loop, _joystick, run, close = _rig()
    try:
        run(600)
        calls = itertools.count()
        original = loop.device.poll

        def flaky(*a, **kw):
            if next(calls) < 2:
                raise OSError("adapter gone")
            return original(*a, **kw)

        monkeypatch.setattr(loop.device, "poll", flaky)
        sps = run(2)
        assert all(s.state is LoopState.EXCEPTION and not np.any(s.v_star) for s in sps)
        run(600)
        assert loop.setpoint.state is LoopState.OK and loop.counters.exceptions == 2
    finally:
        close()


def test_a_stop_before_run_is_not_lost() -> None:
    loop, _joystick, _run, close = _rig()
    try:
        loop.stop()
        worker = threading.Thread(target=loop.run, args=(5.0,))
        t0 = time.monotonic()
        worker.start()
        worker.join(timeout=3.0)
        assert not worker.is_alive() and time.monotonic() - t0 < 1.0
        assert loop.device.health.commands_sent >= 1
        assert loop.setpoint is None or not np.any(loop.setpoint.v_star)
    finally:
        close()


def test_idle_work_that_raises_is_counted_not_fatal() -> None:
    loop, _joystick, _run, close = _rig()
    try:
        def boom() -> None:
            raise RuntimeError("link hiccup")

        loop.run(0.05, idle=boom)
        assert loop.counters.exceptions >= 1
        assert loop.device.health.commands_sent > 0
    finally:
        close()
