"""The joint layer under a :class:`~firmware_iface.joint_device.JointDevice` (SPEC §11): what
a joint protocol (ODrive, moteus) and a force sensor (ATI Net F/T) provide, so that either plugs
in without the loop or the device changing. This is the one interface of both:

- A :class:`JointBus` is N joint controllers of one protocol on one frame link. It turns the
  frames that arrived into :class:`JointReadings` (motor-side angles, velocities and torques,
  with when each was heard), and joint commands into frames. It never does I/O itself: the
  device reads and writes the link, so the link's non-blocking rules and reconnection stay the
  device's, and a protocol's cost in the tick is only its frames' packing and parsing (which
  is why the moteus bus packs the library's frames from templates: ``moteus_joints``).
- A :class:`ForceSensor` owns its own transport (UDP for Net F/T) and is polled once a tick,
  never blocking; its newest :class:`ForceReading` carries a :class:`SensorFault` that the
  device turns into forces off and a zero set point.

Units are the motor's: rad, rad/s and N m at the motor shaft; the device applies the gear,
directions and calibration offsets (:class:`JointMap`) and the linkage.
"""

from __future__ import annotations

import enum
import json
import math
import pathlib
from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

Frame = tuple[int, bytes]


class JointMode(enum.IntEnum):
    """What the joints are asked to do: nothing (motors off), follow torques or angles."""

    IDLE = 0
    TORQUE = 1
    POSITION = 2


class JointReadings:
    """The newest reading of each joint, written by the bus as frames arrive: motor angle
    (rad), velocity (rad/s), the torque it applies (N m; NaN until reported) and when the angle
    was heard (s, the master's clock; -inf before)."""

    def __init__(self, count: int) -> None:
        self.position_rad = np.zeros(count)
        self.velocity_radps = np.zeros(count)
        self.torque_nm = np.full(count, math.nan)
        self.heard_s = np.full(count, -math.inf)

    def clear(self) -> None:
        """Forget everything (a new connection)."""
        self.position_rad[:] = 0.0
        self.velocity_radps[:] = 0.0
        self.torque_nm[:] = math.nan
        self.heard_s[:] = -math.inf


class JointFaults:
    """Per-joint conditions as bit masks (bit i: joint i), refreshed by :meth:`JointBus.service`
    and by the frames that report them, with a one-line reason for the first fault."""

    def __init__(self) -> None:
        self.faulted = 0
        """Joints reporting an error, or whose controller went silent (heartbeat lost)."""
        self.watchdog = 0
        """Joints idled by their own command watchdog."""
        self.armed = 0
        """Joints following commands (closed loop, in the mode asked)."""
        self.reason = ""


class JointBus(ABC):
    """N joint controllers of one protocol on one frame link (no I/O of its own)."""

    count: int
    readings: JointReadings
    faults: JointFaults

    @abstractmethod
    def receive(self, can_id: int, data: bytes, now_s: float) -> bool | None:
        """Take one arrived frame: None when it is not this bus's, True when it brought a
        joint angle (the handle's state is due), False for anything else of this bus's. A
        frame that is this bus's but malformed raises ``ValueError`` (counted bad)."""

    @abstractmethod
    def torque_frames(self, torque_nm: np.ndarray) -> list[Frame]:
        """The frames that command each joint's torque (N m at the motor)."""

    @abstractmethod
    def position_frames(self, position_rad: np.ndarray, torque_ff_nm: np.ndarray) -> list[Frame]:
        """The frames that command each joint's angle (rad at the motor) with a feed-forward
        torque (N m)."""

    def idle_frames(self) -> list[Frame]:
        """The frames of a tick with the forces off (after :meth:`service` disarmed the joints):
        a zero torque by default; a protocol whose controllers answer only when asked (moteus)
        asks for their state here."""
        return self.torque_frames(np.zeros(self.count))

    @abstractmethod
    def service(self, now_s: float, mode: JointMode) -> list[Frame]:
        """Frames that put and keep the joints in ``mode``, sent before the tick's command:
        disarming for IDLE, (re)arming and mode changes otherwise, clearing reported errors in
        any mode, polls; empty on most ticks. Also refreshes :attr:`faults` for what the clock
        alone reveals (a silent controller)."""

    @abstractmethod
    def setup_frames(self) -> list[Frame]:
        """The frames of a new connection: limits and gains (arming waits for a command)."""

    @abstractmethod
    def disarm_frames(self) -> list[Frame]:
        """The frames that turn every joint's motor off (the device closing)."""

    @abstractmethod
    def report(self) -> dict:
        """The joints as ``haptic device monitor`` shows them (JSON-ready)."""

    def reset(self) -> None:
        """Forget the joints' state (a new connection)."""
        self.readings.clear()
        self.faults = JointFaults()


class SensorFault(enum.IntFlag):
    """Why a force reading cannot be trusted now (0: it can)."""

    SILENT = 1
    """No reading for longer than the sensor's silence limit."""
    STATUS = 2
    """The sensor reports an error in its status word."""
    SATURATED = 4
    """A reading at or beyond the sensor's calibrated range."""


class ForceReading(NamedTuple):
    """A sensor's newest reading in the handle frame: force (N), torque (N m, about the
    handle's origin), the fault holding at the last poll, the sensor's raw status word, its
    sample counter and when the reading arrived (``received_s``, the caller's clock)."""

    force_n: tuple[float, float, float]
    torque_nm: tuple[float, float, float]
    fault: SensorFault
    status: int
    sequence: int
    received_s: float


class ForceSensor(ABC):
    """A force/torque sensor at the handle, polled once a tick without blocking (``open`` and
    ``close`` may block)."""

    @abstractmethod
    def open(self) -> None:
        """Reach the sensor and start its stream; raises ValueError or OSError when it
        cannot."""

    @abstractmethod
    def close(self) -> None:
        """Stop the stream and let go of the sensor; safe to call twice."""

    @abstractmethod
    def bias(self) -> None:
        """Take the present load as zero (the handle at rest, nobody touching it)."""

    @abstractmethod
    def poll(self, now_s: float) -> ForceReading | None:
        """Drain what arrived and judge the sensor at ``now_s``; the newest reading (None
        before the first)."""

    @property
    @abstractmethod
    def fault(self) -> SensorFault:
        """The fault at the last :meth:`poll` (0: the reading can be used)."""

    @abstractmethod
    def report(self) -> dict:
        """Rate, counters and state for ``haptic device monitor`` (JSON-ready)."""


class JointMap:
    """Motor to joint: ``q = sign 2 pi turns / gear - offset`` in rad (``sign`` +-1 per joint,
    ``gear`` motor turns per joint turn, ``offset`` the calibrated zero, rad); torques the other
    way by virtual work."""

    def __init__(self, signs: np.ndarray, gear: float, offsets_rad: np.ndarray) -> None:
        self.signs = np.asarray(signs, dtype=float)
        self.gear = float(gear)
        self.offsets_rad = np.asarray(offsets_rad, dtype=float)
        self._to_joint = self.signs / self.gear
        self._k = tuple(float(k) for k in self._to_joint)
        self._off = tuple(float(o) for o in self.offsets_rad)

    def joint_angles(self, motor_rad: Sequence[float]) -> tuple[float, ...]:
        """:meth:`joint_rad` on plain floats (the tick's hot path)."""
        return tuple(m * k - o for m, k, o in zip(motor_rad, self._k, self._off, strict=True))

    def motor_torques(self, joint_torque_nm: Sequence[float]) -> tuple[float, ...]:
        """:meth:`motor_torque` on plain floats (the tick's hot path)."""
        return tuple(t * k for t, k in zip(joint_torque_nm, self._k, strict=True))

    def joint_rad(self, motor_rad: np.ndarray) -> np.ndarray:
        """Joint angles (rad) of motor angles (rad)."""
        return motor_rad * self._to_joint - self.offsets_rad

    def uncalibrated_rad(self, motor_rad: np.ndarray) -> np.ndarray:
        """Joint angles (rad) of motor angles before the calibration offsets (what ``haptic
        device calibrate`` measures them from)."""
        return motor_rad * self._to_joint

    def joint_velocity(self, motor_radps: np.ndarray) -> np.ndarray:
        """Joint velocities (rad/s) of motor velocities."""
        return motor_radps * self._to_joint

    def motor_rad(self, joint_rad: np.ndarray) -> np.ndarray:
        """Motor angles (rad) that put the joints at ``joint_rad``."""
        return (joint_rad + self.offsets_rad) * self.gear * self.signs

    def motor_torque(self, joint_torque_nm: np.ndarray) -> np.ndarray:
        """Motor torques (N m) that put ``joint_torque_nm`` on the joints."""
        return joint_torque_nm * self._to_joint

    def joint_torque(self, motor_torque_nm: np.ndarray) -> np.ndarray:
        """Joint torques (N m) of motor torques."""
        return motor_torque_nm / self._to_joint


def load_offsets(path: str, count: int = 3) -> np.ndarray:
    """The calibration offsets (rad) of a file ``haptic device calibrate`` writes: JSON
    ``{"offsets_rad": [...]}``; ValueError with the reason when it is not one."""
    p = pathlib.Path(path)
    if not p.is_file():
        raise ValueError(f"[device] calibration: {path} does not exist")
    try:
        offsets = json.loads(p.read_text())["offsets_rad"]
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"[device] calibration: {path} is not a calibration file "
                         f'({{"offsets_rad": [{count} numbers]}}): {exc}') from None
    arr = np.asarray(offsets, dtype=float) if isinstance(offsets, list) else np.zeros(0)
    if arr.shape != (count,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"[device] calibration: {path} offsets_rad must be {count} finite "
                         f"numbers, got {offsets!r}")
    return arr
