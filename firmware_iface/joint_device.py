"""A joystick built from joint controllers and a linkage (SPEC §11), behind the interface the
loop uses for every device (:class:`~firmware_iface.device.Device`).

:class:`JointDevice` is a ``Device`` whose frames are a :class:`~firmware_iface.joints.JointBus`'s
(ODrive, moteus) instead of our protocol's: the link, its non-blocking reads and writes, the
master watchdog, reconnection and the counters are the base class's. What it adds:

- **state**: the handle position from the joint angles by the forward kinematics, once per
  poll that brought a new angle; the master watchdog runs on the oldest joint's last angle, so
  one silent joint is a stale device; the force from the :class:`ForceSensor` when there is one.
- **commands**: a force (impedance) becomes joint torques by ``J(q)^T f``, the motor torques
  scaled down together when one would pass its limit (the force keeps its direction); a
  position (admittance) becomes joint angles by the inverse kinematics; IDLE disarms the
  joints (forces off; the next command arms them again) and sends a zero torque.
- **faults**: a joint error, a lost heartbeat, its own watchdog having idled a joint, or a
  sensor fault make the device not ``ok`` and set the FAULT (or WATCHDOG) status bit: the loop
  then sends forces off and a zero set point. The bus clears the joints' errors by itself and
  the loop's next commands arm them again (safe engage).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import numpy as np

from firmware_iface.can_protocol import Mode, Status
from firmware_iface.device import Device, DeviceHealth, DeviceState, Frame, FrameLink
from firmware_iface.joints import ForceSensor, JointBus, JointMap, JointMode
from firmware_iface.linkage import Linkage
from firmware_iface.params import DeviceSpec

_OK_STATUS = int(Status.CALIBRATED)
_ENGAGED = int(Status.MOTORS_ON | Status.ENGAGED)
_FAULT, _WATCHDOG, _ADMITTANCE = int(Status.FAULT), int(Status.WATCHDOG), int(Status.ADMITTANCE)
_ZERO3 = (0.0, 0.0, 0.0)
_JOINT_MODES = {Mode.IDLE: JointMode.IDLE, Mode.FORCE: JointMode.TORQUE,
                Mode.POSITION: JointMode.POSITION}


@dataclasses.dataclass
class JointHealth(DeviceHealth):
    """The device counters, and the joints': faults, watchdog trips and armed joints (bit i:
    joint i), arm commands, lost heartbeats, bus-off events, frames sent, and the reason of the
    first fault."""

    joint_faults: int = 0
    joint_watchdog: int = 0
    joints_armed: int = 0
    arms: int = 0
    heartbeat_losses: int = 0
    bus_off: int = 0
    frames_sent: int = 0
    sensor_ok: bool = True
    fault_reason: str = ""


class JointDevice(Device):
    """A device of ``bus``'s joints through ``linkage`` (``joint_map`` between motor and
    joint), with an optional force sensor; ``motor_torque_limit_nm`` caps each motor;
    ``bitrate`` (bit/s) is the bus's, for the monitor."""

    def __init__(
        self,
        link_factory: Callable[[], FrameLink],
        spec: DeviceSpec,
        bus: JointBus,
        linkage: Linkage,
        joint_map: JointMap,
        motor_torque_limit_nm: float,
        sensor: ForceSensor | None = None,
        master_watchdog_s: float = 0.004,
        reconnect_s: float = 0.2,
        clock: Callable[[], float] = time.monotonic,
        on_frame: Callable[[int, bytes, bool], None] | None = None,
        bitrate: int | None = None,
    ) -> None:
        super().__init__(link_factory, spec, 0, master_watchdog_s, reconnect_s, clock, on_frame)
        self.bitrate = bitrate
        """bit/s of the CAN bus (for the monitor's load; None when unknown)."""
        self.health: JointHealth = JointHealth()
        self.bus = bus
        self.linkage = linkage
        self.joint_map = joint_map
        self.motor_torque_limit_nm = motor_torque_limit_nm
        self.sensor = sensor
        self.joint_rad = np.zeros(bus.count)
        """The joint angles (rad) of the latest state."""
        self._now = -math.inf
        self._setup: list[Frame] = []
        self._counter = 0
        self._zero_torque = np.zeros(bus.count)
        self._closing = False
        self._all_joints = (1 << bus.count) - 1

    # -- lifecycle ------------------------------------------------------------------------

    def open(self) -> None:
        """Open the sensor, then the link (see :meth:`Device.open`)."""
        self._closing = False
        if self.sensor is not None:
            self.sensor.open()
        super().open()

    def close(self) -> None:
        """Disarm the joints (zero torque, motors idle: the base class's last IDLE command),
        then close the link and the sensor."""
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
        """The base device's ``ok``, no joint fault and a healthy sensor (joints not yet
        armed are not a fault: the loop's commands arm them, as our protocol's motors come on
        with the first command)."""
        h = self.health
        return super().ok and not h.joint_faults and h.sensor_ok

    def poll(self, now_s: float | None = None) -> DeviceState | None:
        """Take the sensor's reading and the frames that arrived; the latest state."""
        now = self._clock() if now_s is None else now_s
        self._now = now
        sensor = self.sensor
        if sensor is not None and sensor.poll(now):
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
        """The handle's state from the newest angle of every joint (none until each has one)."""
        r = self.bus.readings
        oldest = float(r.heard_s.min())
        if oldest == -math.inf:
            return
        self._last_rx_s = oldest
        q = self.joint_map.joint_rad(r.position_rad)
        self.joint_rad = q
        x = self.linkage.forward(q)
        self.health.states += 1
        self._counter = (self._counter + 1) & 0xFF
        force = self.sensor.force_n if self.sensor is not None else _ZERO3
        self.state = DeviceState((float(x[0]), float(x[1]), float(x[2])), force, 0,
                                 self._status(), self._counter, now)

    def _status(self) -> int:
        f = self.bus.faults
        s = _OK_STATUS | (_ADMITTANCE if self.sensor is not None else 0)
        if f.armed == self._all_joints:
            s |= _ENGAGED
        if f.faulted or not self.health.sensor_ok:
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
        h.heartbeat_losses = counts.get("heartbeat_losses", 0)
        h.bus_off = getattr(self._link, "bus_off", h.bus_off)
        sensor_ok = self.sensor is None or self.sensor.ok
        if h.sensor_ok and not sensor_ok:
            h.faults += 1
        h.sensor_ok = sensor_ok
        h.fault_reason = f.reason or ("" if sensor_ok else "force sensor fault")
        state = self.state
        if state is not None and state.status != self._status():
            self.state = state._replace(status=self._status())

    # -- commands -------------------------------------------------------------------------

    def _command_frames(self, mode: Mode, values: tuple[float, float, float]) -> list[Frame]:
        """The service frames of the bus (first the setup of a new connection), then each
        joint's torque or angle for ``mode``."""
        if self._closing:
            return self.bus.disarm_frames()
        position = mode is Mode.POSITION
        frames = self.bus.service(self._now, _JOINT_MODES[mode])
        if self._setup:
            frames = self._setup + frames
            self._setup = []
        if mode is Mode.FORCE and self.state is not None:
            torque = self.joint_map.motor_torque(
                self.linkage.joint_torques(self.joint_rad, np.asarray(values)))
            frames += self.bus.torque_frames(self._capped(torque))
        elif position and self.state is not None:
            angles = self.joint_map.motor_rad(self.linkage.inverse(np.asarray(values)))
            frames += self.bus.position_frames(angles, self._zero_torque)
        else:
            frames += self.bus.torque_frames(self._zero_torque)
        self.health.frames_sent += len(frames)
        return frames

    def _capped(self, torque_nm: np.ndarray) -> np.ndarray:
        """``torque_nm`` scaled down together so that no motor passes its limit."""
        peak = max(abs(float(t)) for t in torque_nm)
        limit = self.motor_torque_limit_nm
        return torque_nm * (limit / peak) if peak > limit else torque_nm

    def report(self) -> dict:
        """The joints, the handle and the sensor for ``haptic device monitor``."""
        out = {"joints": self.bus.report(),
               "joint_rad": [float(v) for v in self.joint_rad],
               "sensor": None if self.sensor is None else self.sensor.report()}
        return out
