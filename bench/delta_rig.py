"""The smallest stand-ins for a joint-space device (part B of issue 28 builds the real one, with
the ODrive and moteus wires under it), so that the benchmarks can put a delta linkage under the
haptic loop today.

Both present the loop's device interface (``poll``, ``send``, ``ok``, ``spec``, ``health``,
``state``, ``close``: what :class:`haptic.loop.HapticLoop` uses of
:class:`firmware_iface.device.Device`) and do, each tick, what a joint device does: the
encoder angles to the handle's position and Jacobian by :meth:`~kinematics.linkage.Linkage.
forward_jacobian` when polled, the rendered force to joint torques by ``J^T``
(:func:`~kinematics.linkage.transpose_times`) when sent.

- :class:`KinematicWire` is a real :class:`~firmware_iface.device.Device` on the joystick
  double's wire (so the tick keeps its frames' decoding and encoding) with the kinematics
  added; the bench hands it the encoder angles of the double's reading before each tick
  (the inverse kinematics of it, outside the timed tick, standing in for the joint frames'
  payload). ``tick_us``'s ``delta`` row times the loop through it.
- :class:`PhysicsPort` drives :class:`~sim_device.delta_physics.LinkagePhysics` directly (no
  wire): the torques it computes are the ones the double holds over the next step. The
  Z-width through the delta runs on it.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any

from ebsm.vec3 import ZERO, Vec3
from firmware_iface.can_protocol import Mode, Status
from firmware_iface.device import Device, DeviceHealth, DeviceState
from firmware_iface.memory_link import MemoryLink
from firmware_iface.params import DeviceParams, DeviceSpec
from kinematics.linkage import Linkage, Mat3, OutOfReach, transpose_times
from sim_device.delta_physics import LinkagePhysics
from sim_device.emulator import LockstepJoystick
from sim_device.joystick import HandModel

_ENGAGED = int(Status.MOTORS_ON | Status.ENGAGED | Status.CALIBRATED)
_IDENTITY: Mat3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


class KinematicWire(Device):
    """A joint device's kinematics on a Cartesian :class:`Device` (module docstring): the same
    frames, the same health, the state's position from the encoders."""

    def __init__(self, linkage: Linkage, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.linkage = linkage
        self.encoders_rad: Vec3 = linkage.centre_rad
        """The joint angles of the reading the next poll decodes (set by the bench)."""
        self.torques_nm: Vec3 = ZERO
        """``J^T f`` of the last force command (N m)."""
        self._J: Mat3 = linkage.jacobian(linkage.centre_rad)

    def feed(self, position_m: Vec3) -> None:
        """Set :attr:`encoders_rad` to the angles that put the handle at ``position_m`` (the
        reading the double just sent), keeping the last ones when it is out of reach."""
        with contextlib.suppress(OutOfReach):
            self.encoders_rad = self.linkage.inverse(position_m)

    def _update_state(self, now: float) -> None:
        """:meth:`Device._update_state` with the handle position from the encoders by the
        forward kinematics (one state built, as a joint device builds it), the Jacobian kept
        for :meth:`send`."""
        pos = self._pos
        if pos is None:
            return
        force = self._force
        if force is not None and force.counter == pos.counter:
            force_n = force.force_n
        else:
            force_n = self.state.force_n if self.state is not None else ZERO
        x, self._J = self.linkage.forward_jacobian(self.encoders_rad)
        self.state = DeviceState(x, force_n, force.buttons if force is not None else 0,
                                 pos.status, pos.counter, now)

    def send(self, mode: Mode, values: Vec3) -> bool:
        """The joint torques of a force command (``J^T f``), then the command on the wire
        (whose double renders the Cartesian force itself)."""
        if mode is Mode.FORCE:
            self.torques_nm = transpose_times(self._J, values)
        return super().send(mode, values)


def kinematic_rig(channel: str, device: DeviceParams, linkage: Linkage,
                  clock: Callable[[], float], hand: HandModel | None = None
                  ) -> tuple[LockstepJoystick, KinematicWire]:
    """:func:`sim_device.emulator.lockstep_rig` with the master's end a
    :class:`KinematicWire` of ``linkage``, both open."""
    joystick = LockstepJoystick(channel, device, None, hand)
    joystick.open()
    master = KinematicWire(linkage, lambda: MemoryLink(channel), device.spec, device.node_id,
                           master_watchdog_s=0.004, clock=clock)
    master.open()
    return joystick, master


class PhysicsPort:
    """The loop's device made of a physics double and its linkage (module docstring): the
    state is the encoders' forward kinematics, a force command becomes the torques the double
    holds over its next step (zero on IDLE)."""

    def __init__(self, physics: LinkagePhysics, spec: DeviceSpec) -> None:
        self.physics = physics
        self.linkage = physics.linkage
        self.spec = spec
        self.health = DeviceHealth(connected=True, watchdog=False)
        self.ok = True
        self.torques_nm: Vec3 = ZERO
        """What the double holds over its next step (N m)."""
        self.force_n: Vec3 = ZERO
        """The force command those torques render (N)."""
        self.state: DeviceState | None = None
        self._J: Mat3 = _IDENTITY
        self._counter = 0

    def poll(self, now_s: float | None = None) -> DeviceState:
        """The handle position of the encoder angles (forward kinematics)."""
        x, self._J = self.linkage.forward_jacobian(self.physics.sensed_q_rad)
        self._counter = (self._counter + 1) & 0xFF
        self.state = DeviceState(x, ZERO, 0, _ENGAGED, self._counter,
                                 0.0 if now_s is None else now_s)
        self.health.states += 1
        return self.state

    def send(self, mode: Mode, values: Vec3) -> bool:
        """``J^T f`` for a force command, nothing (motors off) for IDLE."""
        if mode is Mode.FORCE:
            self.force_n = values
            self.torques_nm = transpose_times(self._J, values)
        else:
            self.force_n = self.torques_nm = ZERO
        self.health.commands_sent += 1
        return True

    def close(self) -> None:
        self.force_n = self.torques_nm = ZERO
