"""The joints' bus I/O in a thread (firmware_iface.joint_thread) against the moteus double
running in real time: set points handed over render, and a caller that stops commanding lets
the controllers' own timeout stop the motors."""

from __future__ import annotations

import itertools
import threading
import time

import can
import pytest

pytest.importorskip("moteus")

from firmware_iface.joint_thread import ThreadedJoints
from firmware_iface.joints import JointFault
from firmware_iface.moteus_joints import MoteusJoints, MoteusParams
from sim_device.moteus_double import TIMEOUT, MoteusDouble

_channels = itertools.count()


def wait_for(predicate, timeout_s: float = 10.0, step=None) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "not within the timeout"
        if step is not None:
            step()
        time.sleep(0.001)


@pytest.fixture
def live():
    """The double stepping at 1 kHz in a thread, and threaded joints on the same bus."""
    channel = f"joint-thread-{next(_channels)}"
    dbus = can.Bus(interface="virtual", channel=channel, fd=True)
    double = MoteusDouble(dbus)
    stop = threading.Event()
    runner = threading.Thread(target=double.run, args=(1000.0, stop, time.monotonic), daemon=True)
    runner.start()
    joints = ThreadedJoints(MoteusJoints(
        lambda: can.Bus(interface="virtual", channel=channel, fd=True),
        MoteusParams(watchdog_timeout_s=0.3, stale_s=0.3)))  # long: a loaded CI must not trip
    joints.open()
    try:
        yield double, joints
    finally:
        joints.close()
        stop.set()
        runner.join(timeout=5)
        dbus.shutdown()


def test_handed_over_torques_render(live) -> None:
    double, joints = live
    assert joints.command_torques([0.02, 0.0, -0.02]) == 0  # not enabled yet
    joints.enable()

    def drive() -> None:
        if joints.fault & JointFault.TIMEOUT:  # this machine stalled us for 0.3 s
            joints.enable()
        joints.command_torques([0.02, 0.0, -0.02])

    wait_for(lambda: joints.poll()[0] is not None and joints.fault == JointFault(0)
             and joints.poll()[0].velocity_rad_s > 1.0, step=drive)
    states = joints.poll()
    assert states[2].velocity_rad_s < -1.0 and states[0].torque_nm == pytest.approx(0.02, 1e-6)
    joints.stop()
    wait_for(lambda: double.torques_nm.tolist() == [0.0, 0.0, 0.0])
    wait_for(lambda: joints.poll() and joints.fault & JointFault.DISABLED)


def test_a_caller_that_stops_commanding_is_stopped_by_the_controllers(live) -> None:
    double, joints = live
    joints.enable()
    wait_for(lambda: joints.poll() and joints.fault == JointFault(0),
             step=lambda: joints.command_torques([0.01] * 3))
    # no more set points: the thread keeps querying but commands nothing
    wait_for(lambda: all(c.mode == TIMEOUT for c in double.controllers))
    wait_for(lambda: joints.poll() and joints.fault & JointFault.TIMEOUT)
    assert double.torques_nm.tolist() == [0.0, 0.0, 0.0]
    joints.enable()
    wait_for(lambda: joints.poll() and joints.fault == JointFault(0),
             step=lambda: joints.command_torques([0.01] * 3))


def test_a_wrong_number_of_set_points_is_refused(live) -> None:
    _, joints = live
    joints.enable()
    with pytest.raises(ValueError, match="3 joint set points needed, got 2"):
        joints.command_positions([0.0, 0.0])
