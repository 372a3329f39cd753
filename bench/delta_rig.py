"""The smallest joint-space devices the benchmarks put a delta linkage under the haptic loop
with, without a joint protocol's frames: they isolate what they measure. (The real joint device,
with the ODrive and moteus wires under it, is ``firmware_iface.joint_device``;
``haptic bench --only device`` times it.)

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
  wire): the torques it computes are the ones the double holds over the next step, as a
  motor controller holds its last torque command. The Z-width through the delta runs on it
  (:class:`DeltaRig`): the device's own dynamic range, the wire's float32 payloads left out.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import numpy as np

from ebsm.boundary import Boundary
from ebsm.params import EbsmParams
from ebsm.vec3 import ZERO, Vec3
from firmware_iface.can_protocol import MODE_FORCE, Mode, Status
from firmware_iface.device import Device, DeviceHealth, DeviceState
from firmware_iface.memory_link import MemoryLink
from firmware_iface.params import PRESETS, DeviceParams, DeviceSpec
from haptic.loop import BoundaryMailbox, HapticLoop
from haptic.params import HapticParams
from haptic.passivity import PassivityCounts
from kinematics.delta import preset as delta_preset
from kinematics.linkage import Linkage, Mat3, OutOfReach, transpose_times
from kinematics.workspace import Workspace, derive, handle_damping_nspm, handle_mass_kg
from sim_device.delta_physics import DRIVES, LinkagePhysics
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
        if mode is MODE_FORCE:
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
        if mode is MODE_FORCE:
            self.force_n = values
            self.torques_nm = transpose_times(self._J, values)
        else:
            self.force_n = self.torques_nm = ZERO
        self.health.commands_sent += 1
        return True

    def close(self) -> None:
        self.force_n = self.torques_nm = ZERO


DELTA_DEVICES = {"falcon-like": "falcon", "omega-like": "omega"}
"""The device preset (``firmware_iface.params.PRESETS``) whose ``max_damping`` each delta
geometry's spec takes (SPEC §2's figure for the device it is like)."""


@functools.cache
def delta_spec(name: str, rate_hz: float) -> tuple[DeviceSpec, Workspace]:
    """The spec a config check derives for the delta double ``name`` (its geometry and drive
    estimates, ``kinematics.workspace.derive``) at ``rate_hz``: the workspace sphere, the
    peak force everywhere in it, the rated stiffness, the handle damping in the worst
    direction at the worst pose as ``physical_damping``, and the like device's
    ``max_damping``; with the derivation itself."""
    drive = DRIVES[name]
    ws = derive(delta_preset(name), (drive.torque_limit_nm,) * 3, drive.viscous_nmspr,
                (drive.rotor_inertia_kgm2,) * 3, rate_hz)
    like = PRESETS[DELTA_DEVICES[name]]
    return DeviceSpec("impedance", ws.radius_m, ws.peak_force_n, ws.rated_stiffness_npm,
                      like.max_damping_nspm, ws.physical_damping_nspm), ws


def handle_figures(name: str, at_m: Vec3, direction: Vec3) -> tuple[float, float]:
    """The damping (N s/m) and mass (kg) the delta double ``name`` has at the handle position
    ``at_m`` along unit ``direction``, the other directions free (``kinematics.workspace``):
    what Colgate's bound for a wall there takes."""
    linkage, drive = delta_preset(name), DRIVES[name]
    J = linkage.jacobian(linkage.inverse(at_m))
    inertia = tuple(i + drive.rotor_inertia_kgm2 for i in linkage.joint_inertia_kgm2)
    return (handle_damping_nspm(J, drive.viscous_nmspr, direction),
            handle_mass_kg(J, inertia, linkage.moving_mass_kg, direction))  # type: ignore[arg-type]


class HandleView:
    """The double's handle as the Z-width bench reads the joystick double's (``position_m``,
    ``velocity_mps`` and ``motor_force_n`` as numpy vectors, device frame)."""

    def __init__(self, physics: LinkagePhysics, port: PhysicsPort) -> None:
        self.physics = physics
        self.port = port

    @property
    def position_m(self) -> np.ndarray:
        return np.array(self.physics.position_m)

    @property
    def velocity_mps(self) -> np.ndarray:
        return np.array(self.physics.velocity_mps)

    @property
    def motor_force_n(self) -> np.ndarray:
        """The force the motors render: the command, whose torques stay within the drive's
        limit inside the workspace (its peak force is the spec's force limit)."""
        return np.array(self.port.force_n)


class DeltaRig:
    """A Z-width trial's loop on the delta double (``sim_device.delta_physics``, gravity and
    Coulomb friction off: a wall's stability is the viscous damping's, and Colgate's bound
    has no Coulomb term) through :class:`PhysicsPort`, on one fake clock: the surface of
    ``bench.zwidth``'s joystick rig (``step``, ``fw``, ``mass``, ``wall_m``, ``absorbed_j``,
    ``observer``, ``close``). The loop renders in 3-D, so the wall along x is the only
    stiffness (in 2-D the loop also holds z with the wall's stiffness, which on a delta has a
    bound of its own). ``mass`` is the handle's mass along the wall's normal at the wall."""

    def __init__(self, name: str, haptic: HapticParams, hand: HandModel, wall: Boundary,
                 wall_m: float) -> None:
        self.dt = 1.0 / haptic.rate_hz
        self.now = [0.0]
        drive = dataclasses.replace(DRIVES[name], coulomb_nm=0.0)
        self.physics = LinkagePhysics(delta_preset(name), drive, hand, gravity_mps2=0.0)
        self.spec, _ = delta_spec(name, haptic.rate_hz)
        self.port = PhysicsPort(self.physics, self.spec)
        self.mailbox = BoundaryMailbox()
        self.loop = HapticLoop(haptic, EbsmParams(), self.port, self.mailbox,  # type: ignore[arg-type]
                               dims=3, clock=lambda: self.now[0])
        self.wall, self.wall_m = wall, wall_m
        self.hand = hand
        self.fw = HandleView(self.physics, self.port)
        _, self.mass = handle_figures(name, (wall_m, 0.0, 0.0), (1.0, 0.0, 0.0))

    def step(self) -> None:
        """One tick: the double under the last torques, then the master."""
        self.now[0] += self.dt
        self.mailbox.publish(self.wall, self.now[0])
        self.physics.step(self.dt, self.port.torques_nm)
        self.loop.tick(self.now[0])

    def absorbed_j(self) -> float:
        """J the device has absorbed so far: the hand's work minus the kinetic energy of the
        whole mechanism (``qdot^T M qdot / 2``)."""
        return (self.hand.work_to(self.fw.position_m)  # type: ignore[attr-defined]
                - self.physics.kinetic_energy_j)

    def observer(self) -> PassivityCounts:
        """The master's observer counts (all zero with passivity off)."""
        obs = self.loop.renderer.passivity
        return PassivityCounts() if obs is None else obs.counts

    def close(self) -> None:
        self.port.close()
