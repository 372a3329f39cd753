"""What the motor-controller doubles (``sim_device.odrive_double``, ``sim_device.moteus_double``)
stand on: the linkage's physics double seen from the motors, the pilot's hand on its handle,
and a simulated Net F/T box reading that hand (SPEC §11).

:class:`JointMechanics` is :class:`~sim_device.delta_physics.LinkagePhysics` (any
``kinematics`` linkage: the delta of ``[device] linkage = "delta"``, or the direct one) with
each motor's gear and direction between it and the controllers: motor angle ``= sign gear (q -
origin)``, joint torque ``= sign gear`` motor torque. ``origin`` is the joint angle at which a
motor's encoder reads zero: the workspace's joint zero by default (an absolute encoder, or one
whose index the controller found at power-up), or where the joints were at power-up
(``encoder_origin = "power_up"``: an incremental encoder, what ``haptic device calibrate`` is
for). The controllers' torques are their control laws evaluated every substep (an ODrive or a
moteus runs its loops at several kHz), held over the substep (zero-order hold).

With ``[device] force_sensor = "netft"`` a :class:`~sim_device.netft_double.NetFtBox` on
127.0.0.1 streams the hand's force on the handle as the sensor mounted per ``netft_rotation_
rpy_deg`` and ``netft_offset`` measures it (force and moment in the sensor's frame), with
the sensor faults of ``[faults]`` (``sensor_stall_at``, ``sensor_status_at``,
``sensor_saturate_at``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from firmware_iface.netft import sensor_mount
from firmware_iface.params import DeviceParams
from sim_device.delta_physics import LinkagePhysics, physics_from_params
from sim_device.faults import FaultSchedule
from sim_device.hand import ScriptedPilot
from sim_device.joystick import HandModel
from sim_device.netft_double import STATUS_ERROR, BoxParams, NetFtBox
from sim_device.params import FaultParams

TorqueLaw = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""Motor torques (N m) from motor angles (rad) and velocities (rad/s): the controllers' laws."""
ENCODER_ORIGINS = ("absolute", "power_up")


class JointMechanics:
    """The linkage's physics behind three motors (module docstring), under ``gravity_mps2``
    (``[joystick] gravity``); ``netft_port`` (0: a free one) is where the Net F/T box listens
    when ``device`` has one."""

    def __init__(self, device: DeviceParams, hand: HandModel | None = None,
                 max_substep_s: float = 5e-4, encoder_origin: str = "absolute",
                 q0_rad: tuple[float, float, float] | None = None,
                 netft_port: int | None = None, gravity_mps2: float = 0.0,
                 faults: FaultParams | None = None) -> None:
        if encoder_origin not in ENCODER_ORIGINS:
            raise ValueError(f"encoder origin must be one of {', '.join(ENCODER_ORIGINS)}, got "
                             f"{encoder_origin!r}")
        self.device = device
        self.hand = hand
        self.physics: LinkagePhysics = physics_from_params(device, hand, max_substep_s,
                                                           gravity_mps2)
        if q0_rad is not None:
            self.physics.q_rad = tuple(float(q) for q in q0_rad)  # type: ignore[assignment]
        self.max_substep_s = max_substep_s
        self._to_motor = np.asarray(device.joint_signs, dtype=float) * device.gear_ratio
        self.encoder_signs = np.ones(3)
        """Per motor, +1 when its encoder counts with the motor's torque, -1 when against it
        (an encoder mounted or configured the other way: what ``haptic device calibrate``'s
        direction check catches)."""
        self.origin_rad = (np.asarray(self.physics.q_rad, dtype=float)
                           if encoder_origin == "power_up" else np.zeros(3))
        """The joint angles at which the motors' encoders read zero."""
        self.motor_torque_nm = np.zeros(3)
        """Each motor's torque over the last substep (N m, within its limit)."""
        self._limit = device.motor_torque_limit
        self.schedule = FaultSchedule(faults or FaultParams())
        self.box: NetFtBox | None = None
        if device.force_sensor == "netft":
            self.box = self._box(device, device.netft_port if netft_port is None else netft_port)

    def _box(self, device: DeviceParams, port: int) -> NetFtBox:
        mount = sensor_mount(device)
        rotation_t, offset = mount.rotation.T, mount.offset_m
        ranges = [r for r in device.netft_force_range if r > 0.0]
        torques = [r for r in device.netft_torque_range if r > 0.0]
        params = BoxParams(counts_per_force=device.netft_counts_per_force,
                           counts_per_torque=device.netft_counts_per_torque,
                           force_range_n=min(ranges) if ranges else 40.0,
                           torque_range_nm=min(torques) if torques else 2.0)

        overload = 10.0 * max(params.force_range_n, params.torque_range_nm)

        ox, oy, oz = (float(v) for v in offset)

        def load(t_s: float) -> np.ndarray:
            fx, fy, fz = self.physics.hand_force_n
            if self.schedule.sensor_saturated(t_s):
                fz += overload
            moment = np.array([fy * oz - fz * oy, fz * ox - fx * oz, fx * oy - fy * ox])
            f = np.array([fx, fy, fz])
            return np.concatenate([rotation_t @ f, rotation_t @ moment])

        return NetFtBox(load, params, port=port)

    @property
    def q_rad(self) -> tuple[float, float, float]:
        """The joint angles (rad); set them to put the linkage in a pose (tests)."""
        return self.physics.q_rad

    @q_rad.setter
    def q_rad(self, q_rad: tuple[float, float, float]) -> None:
        self.physics.q_rad = tuple(float(q) for q in q_rad)  # type: ignore[assignment]

    @property
    def motor_rad(self) -> np.ndarray:
        """Each motor's angle (rad from its encoder's zero)."""
        return (np.asarray(self.physics.q_rad) - self.origin_rad) * self._to_motor \
            * self.encoder_signs

    @property
    def motor_radps(self) -> np.ndarray:
        """Each motor's velocity (rad/s)."""
        return np.asarray(self.physics.qdot_radps) * self._to_motor * self.encoder_signs

    @property
    def position_m(self) -> np.ndarray:
        """The handle's true position (m, device frame)."""
        return np.asarray(self.physics.position_m)

    @property
    def velocity_mps(self) -> np.ndarray:
        """The handle's true velocity (m/s)."""
        return np.asarray(self.physics.velocity_mps)

    @property
    def hand_force_n(self) -> np.ndarray:
        """The hand's force on the handle over the last substep (N)."""
        return np.asarray(self.physics.hand_force_n)

    def motors(self, on: bool, t_s: float) -> None:
        """Tell a scripted pilot whether the motors follow the master's commands."""
        if isinstance(self.hand, ScriptedPilot):
            self.hand.motors(on, t_s)

    def step(self, dt_s: float, torque_law: TorqueLaw) -> None:
        """Advance ``dt_s`` (s): per substep the motors' torques from ``torque_law`` (clamped
        to their limit), held, through the gear onto the joints."""
        if dt_s <= 0.0:
            return
        n = max(1, math.ceil(dt_s / self.max_substep_s - 1e-9))
        h = dt_s / n
        limit = self._limit
        for _ in range(n):
            tau = np.clip(torque_law(self.motor_rad, self.motor_radps), -limit, limit)
            self.motor_torque_nm = tau
            self.physics.step(h, tau * self._to_motor)

    def serve_sensor(self, t_s: float) -> None:
        """Let the Net F/T box answer and send what is due by ``t_s`` (the firmware's clock)."""
        box = self.box
        if box is not None:
            s = self.schedule
            box.stalled = s.sensor_stalled(t_s)
            box.status_word = STATUS_ERROR if s.sensor_status(t_s) else 0
            box.serve(t_s)

    def close(self) -> None:
        """Close the Net F/T box (its sockets and web server)."""
        if self.box is not None:
            self.box.close()
            self.box = None
