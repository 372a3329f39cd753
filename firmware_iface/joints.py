"""The joint-controller interface (SPEC §11): N motor controllers on one bus, one per joint.

A joint device (the linkage's kinematics over its joint controllers) drives any vendor's
controllers through :class:`JointControllers`: it enables them, sends one torque (impedance) or
position (admittance) set point per joint per tick, drains their replies without waiting, and
stops them. Each joint's latest reply is a :class:`JointState` in SI units of the joint (rad,
rad/s, N m), with a :class:`JointFault` the device turns into forces off and a zero set point.
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import NamedTuple


class JointFault(enum.IntFlag):
    """Why a joint cannot render force now (0: it can)."""

    CONTROLLER = 1
    """The controller reports a fault of its own (moteus mode FAULT, an ODrive axis error)."""
    TIMEOUT = 2
    """The controller's own command watchdog stopped it (moteus TIMEOUT, ODrive watchdog)."""
    SILENT = 4
    """No reply from the controller for longer than the interface's ``stale_s``."""
    DISABLED = 8
    """The motor is off while the interface was asked to drive it (stopped, never enabled)."""


class JointState(NamedTuple):
    """One joint's latest reply: angle (rad), velocity (rad/s) and torque (N m) at the joint,
    the vendor's mode and fault codes as sent (``mode``, ``vendor_fault``), what they mean to us
    (``fault``), and when the reply arrived (``received_s``, the caller's monotonic clock)."""

    position_rad: float
    velocity_rad_s: float
    torque_nm: float
    mode: int
    vendor_fault: int
    fault: JointFault
    received_s: float


class JointControllers(ABC):
    """N joint controllers, never blocking the caller (``open`` and ``close`` may)."""

    joints: int

    @abstractmethod
    def open(self) -> None:
        """Open the bus; raises when it cannot be opened."""

    @abstractmethod
    def close(self) -> None:
        """Stop every joint and close the bus; safe to call twice."""

    @abstractmethod
    def enable(self) -> None:
        """Clear the controllers' latched stops and faults and let the next command drive them
        (moteus: a stop command, which also leaves TIMEOUT and FAULT)."""

    @abstractmethod
    def stop(self) -> None:
        """Motors off now (every joint), until ``enable``."""

    @abstractmethod
    def command_torques(self, torques_nm: Sequence[float]) -> int:
        """Send each joint its torque (N m at the joint); the number of frames sent."""

    @abstractmethod
    def command_positions(self, positions_rad: Sequence[float]) -> int:
        """Send each joint its angle (rad) for the controller's own position loop; the number
        of frames sent."""

    @abstractmethod
    def poll(self, now_s: float) -> tuple[JointState | None, ...]:
        """Drain the replies that have arrived and judge silence at ``now_s`` (s, the clock of
        ``received_s``); each joint's latest state, None before its first reply."""

    @property
    @abstractmethod
    def fault(self) -> JointFault:
        """The union of the joints' faults at the last ``poll`` (0: every joint can render)."""
