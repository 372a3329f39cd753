"""A joystick built from joint controllers and a linkage (SPEC §11), behind the interface the
loop uses for every device (:class:`~firmware_iface.device.Device`).

:class:`JointDevice` is a ``Device`` whose frames are a :class:`~firmware_iface.joints.JointBus`'s
(ODrive, moteus) instead of our protocol's: the link, its non-blocking reads and writes, the
master watchdog, reconnection and the counters are the base class's. What it adds:

- **state**: once per poll that brought a new angle, the handle position and the Jacobian in
  one pass of the linkage's kinematics (``forward_jacobian``, ``kinematics``); the master
  watchdog runs on the oldest joint's last angle, so one silent joint is a stale device; the
  force from the :class:`~firmware_iface.joints.ForceSensor` when there is one.
- **commands**: a force (impedance) becomes joint torques by ``J(q)^T f`` with that Jacobian,
  plus the torques that hold the links against gravity when ``gravity_mps2`` is set; the
  rendering's share is scaled down (the force keeps its direction) when a motor would pass its
  limit. A position (admittance) becomes joint angles by the inverse kinematics (a position out
  of reach keeps the last one reached, counted), the gravity torques as their feed-forward.
  IDLE disarms the joints (forces off; the next command arms them again).
- **faults**: a joint error, a lost heartbeat or a silent controller, its own watchdog having
  stopped a joint, joint angles the kinematics cannot place, or a sensor fault (silent,
  saturated, a status error) make the device not ``ok`` and set the FAULT (or WATCHDOG) status
  bit: the loop then sends forces off and a zero set point. The bus clears the joints' errors by
  itself, the sensor's faults clear when their cause does, and the loop's next commands arm the
  joints again (safe engage).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import numpy as np

from ebsm.vec3 import Vec3
from firmware_iface.can_protocol import MODE_FORCE, MODE_POSITION, Mode, Status
from firmware_iface.device import Device, DeviceHealth, DeviceState, Frame, FrameLink
from firmware_iface.joints import ForceReading, ForceSensor, JointBus, JointMap, JointMode
from firmware_iface.params import DeviceSpec
from kinematics.linkage import Linkage, Mat3, OutOfReach, transpose_times

_OK_STATUS = int(Status.CALIBRATED)
_ENGAGED = int(Status.MOTORS_ON | Status.ENGAGED)
_FAULT, _WATCHDOG, _ADMITTANCE = int(Status.FAULT), int(Status.WATCHDOG), int(Status.ADMITTANCE)
_ZERO3: Vec3 = (0.0, 0.0, 0.0)
_JOINT_MODES = {Mode.IDLE: JointMode.IDLE, Mode.FORCE: JointMode.TORQUE,
                Mode.POSITION: JointMode.POSITION}


@dataclasses.dataclass
class JointHealth(DeviceHealth):
    """The device counters, and the joints': faults, watchdog trips and armed joints (bit i:
    joint i), arm commands, lost heartbeats, bus-off events, frames sent, joint angles the
    kinematics could not place and positions out of reach, the sensor's state, and the reason
    of the first fault."""

    joint_faults: int = 0
    joint_watchdog: int = 0
    joints_armed: int = 0
    arms: int = 0
    heartbeat_losses: int = 0
    bus_off: int = 0
    frames_sent: int = 0
    kinematics_faults: int = 0
    out_of_reach: int = 0
    sensor_ok: bool = True
    sensor_readings: int = 0
    fault_reason: str = ""


class JointDevice(Device):
    """A device of ``bus``'s joints through ``linkage`` (``joint_map`` between motor and
    joint), with an optional force sensor; ``motor_torque_limit_nm`` caps each motor;
    ``gravity_mps2`` > 0 compensates the linkage's weight; ``bitrate`` and ``data_bitrate``
    (bit/s, CAN-FD's data phase) are the bus's, for the monitor."""

    def __init__(
        self,
        link_factory: Callable[[], FrameLink],
        spec: DeviceSpec,
        bus: JointBus,
        linkage: Linkage,
        joint_map: JointMap,
        motor_torque_limit_nm: float,
        sensor: ForceSensor | None = None,
        gravity_mps2: float = 0.0,
        master_watchdog_s: float = 0.004,
        reconnect_s: float = 0.2,
        clock: Callable[[], float] = time.monotonic,
        on_frame: Callable[[int, bytes, bool], None] | None = None,
        bitrate: int | None = None,
        data_bitrate: int | None = None,
    ) -> None:
        super().__init__(link_factory, spec, 0, master_watchdog_s, reconnect_s, clock, on_frame)
        self.bitrate = bitrate
        """bit/s of the CAN bus (for the monitor's load; None when unknown)."""
        self.data_bitrate = data_bitrate
        """bit/s of a CAN-FD bus's data phase (moteus; None on classic CAN)."""
        self.health: JointHealth = JointHealth()
        self.bus = bus
        self.linkage = linkage
        self.joint_map = joint_map
        self.motor_torque_limit_nm = motor_torque_limit_nm
        self.sensor = sensor
        self.gravity_mps2 = gravity_mps2
        self.joint_rad: Vec3 = linkage.centre_rad
        """The joint angles (rad) of the latest state."""
        self.jacobian: Mat3 | None = None
        """``dx/dq`` (m/rad) at :attr:`joint_rad`; None before the first state."""
        self.reading: ForceReading | None = None
        """The sensor's newest reading (None without a sensor or before its first)."""
        self._now = -math.inf
        self._setup: list[Frame] = []
        self._counter = 0
        self._zero_torque = np.zeros(bus.count)
        self._closing = False
        self._all_joints = (1 << bus.count) - 1
        self._kinematics_fault = ""
        self._last_angles: np.ndarray | None = None

    # -- lifecycle ------------------------------------------------------------------------

    def open(self) -> None:
        """Open the sensor (a sensor that cannot be reached is a fault until it can), then the
        link (see :meth:`Device.open`)."""
        self._closing = False
        if self.sensor is not None:
            try:
                self.sensor.open()
            except (OSError, ValueError) as exc:
                self.health.fault_reason = f"force sensor: {exc}"
        super().open()

    def close(self) -> None:
        """Disarm the joints (the base class's last IDLE command), then close the link and the
        sensor."""
        self._closing = True
        try:
            super().close()
        finally:
            if self.sensor is not None:
                self.sensor.close()

    def _attach(self, link: FrameLink) -> None:
        super()._attach(link)
        self.bus.reset()
        self._setup = self.bus.setup_frames()

    # -- state ----------------------------------------------------------------------------

    @property
    def ok(self) -> bool:
        """The base device's ``ok``, no joint fault, angles the kinematics place and a healthy
        sensor (joints not yet armed are not a fault: the loop's commands arm them, as our
        protocol's motors come on with the first command)."""
        h = self.health
        return super().ok and not h.joint_faults and h.sensor_ok and not self._kinematics_fault

    def poll(self, now_s: float | None = None) -> DeviceState | None:
        """Take the sensor's reading and the frames that arrived; the latest state."""
        now = self._clock() if now_s is None else now_s
        self._now = now
        sensor = self.sensor
        if sensor is not None:
            reading = sensor.poll(now)
            if reading is not None and reading is not self.reading:
                self.reading = reading
                self.health.sensor_readings += 1
                self._fresh = self._fresh or self.state is not None
        super().poll(now)
        self._refresh_health()
        return self.state

    def _handle(self, can_id: int, data: bytes, now: float) -> None:
        try:
            angle = self.bus.receive(can_id, data, now)
        except ValueError:
            self.health.frames_bad += 1
            return
        if angle is None:
            return
        self.health.frames_ok += 1
        if self._on_frame is not None:
            self._on_frame(can_id, data, True)
        if angle:
            self._fresh = True

    def _update_state(self, now: float) -> None:
        """The handle's state and Jacobian from the newest angle of every joint (none until
        each has one); angles the kinematics cannot place are a fault, the state kept."""
        r = self.bus.readings
        oldest = min(r.heard_s.tolist())
        if oldest == -math.inf:
            return
        self._last_rx_s = oldest
        q = self.joint_map.joint_angles(r.position_rad.tolist())
        try:
            x, J = self.linkage.forward_jacobian(q)
        except ValueError as exc:
            if not self._kinematics_fault:
                self.health.kinematics_faults += 1
                self.health.faults += 1
            self._kinematics_fault = f"joint angles {q} out of the kinematics: {exc}"
            return
        self._kinematics_fault = ""
        self.joint_rad, self.jacobian = q, J
        self.health.states += 1
        self._counter = (self._counter + 1) & 0xFF
        reading = self.reading
        force = reading.force_n if reading is not None else _ZERO3
        self.state = DeviceState(x, force, 0, self._status(), self._counter, now)

    def _status(self) -> int:
        f = self.bus.faults
        s = _OK_STATUS | (_ADMITTANCE if self.sensor is not None else 0)
        if f.armed == self._all_joints:
            s |= _ENGAGED
        if f.faulted or not self.health.sensor_ok or self._kinematics_fault:
            s |= _FAULT
        if f.watchdog:
            s |= _WATCHDOG
        return s

    def _refresh_health(self) -> None:
        h, f = self.health, self.bus.faults
        if f.faulted and not h.joint_faults:
            h.faults += 1
        h.joint_faults, h.joint_watchdog, h.joints_armed = f.faulted, f.watchdog, f.armed
        counts = getattr(self.bus, "counts", {})
        h.arms = counts.get("arms", 0)
        h.heartbeat_losses = counts.get("heartbeat_losses", counts.get("silences", 0))
        h.bus_off = getattr(self._link, "bus_off", h.bus_off)
        sensor_ok = self._sensor_ok()
        if h.sensor_ok and not sensor_ok:
            h.faults += 1
        h.sensor_ok = sensor_ok
        h.fault_reason = (f.reason or self._kinematics_fault
                          or ("" if sensor_ok else self._sensor_reason()) or self._stale())
        state = self.state
        if state is not None and state.status != self._status():
            self.state = state._replace(status=self._status())

    def _stale(self) -> str:
        h = self.health
        if not h.connected:
            return "link lost (reconnecting)"
        if h.watchdog:
            return (f"master watchdog: no state from every joint within "
                    f"{self.master_watchdog_s * 1000:g} ms")
        return ""

    def _sensor_ok(self) -> bool:
        sensor = self.sensor
        return sensor is None or (self.reading is not None and not sensor.fault)

    def _sensor_reason(self) -> str:
        sensor = self.sensor
        if sensor is None:
            return ""
        if self.reading is None:
            return "force sensor: no reading yet"
        return f"force sensor: {sensor.fault!r}"

    # -- commands -------------------------------------------------------------------------

    def _command_frames(self, mode: Mode, values: tuple[float, float, float]) -> list[Frame]:
        """The service frames of the bus (first the setup of a new connection), then each
        joint's torque or angle for ``mode``."""
        bus = self.bus
        if self._closing:
            return bus.disarm_frames()
        frames = bus.service(self._now, _JOINT_MODES[mode])
        if self._setup:
            frames = self._setup + frames
            self._setup = []
        J = self.jacobian
        if mode is MODE_FORCE and J is not None:
            frames += bus.torque_frames(self._motor_torques(J, values))
        elif mode is MODE_POSITION and J is not None:
            angles, feed = self._motor_angles(values)
            frames += bus.position_frames(angles, feed)
        else:
            frames += bus.idle_frames()
        self.health.frames_sent += len(frames)
        return frames

    def _gravity(self, q: Vec3) -> Vec3:
        """The joint torques (N m) that hold the links still at ``q`` (zero without gravity
        compensation)."""
        return self.linkage.gravity_torques(q, self.gravity_mps2) if self.gravity_mps2 else _ZERO3

    def _motor_torques(self, J: Mat3, force_n: Vec3) -> tuple[float, ...]:
        """The motor torques (N m) of ``J^T f`` plus gravity, the rendering's share scaled down
        together so that no motor passes its limit (plain floats: the tick's hot path)."""
        m = self.joint_map
        render = m.motor_torques(transpose_times(J, force_n))
        if not self.gravity_mps2:
            peak = max(abs(t) for t in render)
            limit = self.motor_torque_limit_nm
            return render if peak <= limit else tuple(t * (limit / peak) for t in render)
        hold = m.motor_torques(self._gravity(self.joint_rad))
        scale = 1.0
        for t, h in zip(render, hold, strict=True):
            room = max(self.motor_torque_limit_nm - abs(h), 0.0)
            if abs(t) > room:
                scale = min(scale, room / abs(t))
        return tuple(t * scale + h for t, h in zip(render, hold, strict=True))

    def _motor_angles(self, x_m: Vec3) -> tuple[np.ndarray, np.ndarray]:
        """The motor angles (rad) that put the handle at ``x_m`` and the gravity torques there
        as feed-forward (N m at the motors); a position out of reach keeps the last angles."""
        m = self.joint_map
        try:
            q = self.linkage.inverse((float(x_m[0]), float(x_m[1]), float(x_m[2])))
        except (OutOfReach, ValueError):
            self.health.out_of_reach += 1
            q = self.joint_rad if self._last_angles is None else tuple(self._last_angles)
        self._last_angles = np.asarray(q, dtype=float)
        return m.motor_rad(self._last_angles), m.motor_torque(np.asarray(self._gravity(q)))

    def send_joint_torques(self, joint_torque_nm: Vec3) -> bool:
        """Command each joint's torque (N m at the joint) directly, the joints armed as for a
        force command (``haptic device calibrate``: homing and the direction check); False when
        it could not go out whole."""
        link = self._link
        if link is None:
            return False
        torque = np.clip(self.joint_map.motor_torque(np.asarray(joint_torque_nm, dtype=float)),
                         -self.motor_torque_limit_nm, self.motor_torque_limit_nm)
        frames = self.bus.service(self._now, JointMode.TORQUE) + self.bus.torque_frames(torque)
        if self._setup:
            frames, self._setup = self._setup + frames, []
        self.health.frames_sent += len(frames)
        return link.write_many(frames) == len(frames)

    def report(self) -> dict:
        """The joints, the handle and the sensor for ``haptic device monitor``."""
        return {"joints": self.bus.report(),
                "joint_rad": [float(v) for v in self.joint_rad],
                "linkage": self.linkage.name,
                "sensor": None if self.sensor is None else self.sensor.report()}
