"""``haptic device calibrate``: what a builder runs once the joints are wired (SPEC §11).

With the joints in torque mode and the calibration offsets at zero, :class:`Calibrator` goes
through four phases, one tick at a time (the CLI ticks it at the loop rate in real time, the
tests in lockstep with the doubles):

1. **direction**: each joint in turn gets a gentle positive torque (``CHECK_FRACTION`` of its
   limit) until its reading has moved ``MOVE_RAD`` (at most ``CHECK_S``), then rests for
   ``REST_S``. A reading that falls means the encoder counts against the motor (set the
   encoder's direction on the controller); one that does not move means a joint stuck,
   unpowered or not in torque mode. Either stops the calibration before anything is written.
   (Which way the arm itself turned, the linkage's convention that ``[device] joint_signs``
   sets, the motor's own encoder cannot tell: watch each arm move toward the handle while this
   runs; a reversed one shows as a handle away from the centre in phase 3.)
2. **home**: every joint is driven gently toward its lower stop (``HOME_FRACTION`` of its limit)
   until all have stayed still for ``SETTLE_S``. The joints' lower limits (the linkage's
   ``joint_limits_rad``; for a delta all arms raised, a well-conditioned pose) are then where
   they are: ``offset = raw angle - lower limit``.
3. **centre**: with those offsets, a joint-space spring-damper in torque mode takes the joints
   to the inverse kinematics of the workspace centre; there the forward kinematics of the
   calibrated angles must put the handle within ``CENTRE_TOLERANCE_M`` of the centre and the
   angles within ``ANGLE_TOLERANCE_RAD`` of the inverse's. That checks the kinematics against a
   known pose: on the hardware, the handle should now be at the workspace centre (look).
4. **done**: the offsets are written to the file ``[device] calibration`` names (JSON
   ``{"offsets_rad": [...]}``, what the joint device loads), with what was found.

Homing by the hard stops stands in for an index search: it needs no index pulse on the
encoders, works with either controller in torque mode, and the stops are where the
kinematics' joint limits are (measure them on your linkage).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from firmware_iface.can_protocol import Mode
from firmware_iface.joint_device import JointDevice
from firmware_iface.realtime import run_fixed_rate
from haptic.config import Config
from haptic.devices import open_device
from haptic.errors import UserError

CHECK_FRACTION = 0.15
"""Of each joint's torque limit: the direction check's gentle torque."""
HOME_FRACTION = 0.15
"""Of each joint's torque limit: the push toward the lower stops."""
CHECK_S = 0.25
MOVE_RAD = 0.02
"""rad a joint must move within ``CHECK_S`` under the check's torque."""
REST_S = 0.15
SETTLE_S = 0.3
STILL_RADPS = 0.02
"""rad/s below which a joint counts as still (at its stop)."""
CENTRE_KP, CENTRE_KD = 0.6, 0.05
"""Of each joint's torque limit per rad and per rad/s: the spring-damper to the centre."""
CENTRE_S = 1.5
CENTRE_TOLERANCE_M = 0.002
ANGLE_TOLERANCE_RAD = 0.02
TIMEOUT_S = 20.0


@dataclasses.dataclass
class Finding:
    """What the calibration found so far (the ``--json`` report)."""

    ok: bool = False
    phase: str = "direction"
    reason: str = ""
    directions: list = dataclasses.field(default_factory=list)
    """Per joint: how far it moved under the check's positive torque (rad)."""
    offsets_rad: list = dataclasses.field(default_factory=list)
    centre_m: list = dataclasses.field(default_factory=list)
    """The forward kinematics at the centre pose, calibrated (m)."""
    centre_error_m: float = math.nan
    written: str = ""


class Calibrator:
    """The four phases of the module docstring on an open joint device (its offsets at zero);
    :meth:`tick` once a tick after the device's poll, until it returns True."""

    def __init__(self, device: JointDevice, torque_limit_nm: float) -> None:
        self.device = device
        self.limit = torque_limit_nm
        """N m at each joint."""
        self.found = Finding()
        n = device.bus.count
        self._joint = 0
        self._since: float | None = None
        self._moved: float | None = None
        self._start_q = np.zeros(n)
        self._still_since: float | None = None
        self._lows = np.array([lo for lo, _ in device.linkage.joint_limits_rad])
        self._offsets = np.zeros(n)
        self._centre_q = np.asarray(device.linkage.inverse((0.0, 0.0, 0.0)))

    def raw(self) -> tuple[np.ndarray, np.ndarray]:
        """The joints' angles (rad, with the motors' gear and directions, no offsets) and
        rates (rad/s), straight from the controllers."""
        r, m = self.device.bus.readings, self.device.joint_map
        return m.uncalibrated_rad(r.position_rad), m.joint_velocity(r.velocity_radps)

    def tick(self, now_s: float) -> bool:
        """One tick of the present phase; True when the calibration has ended (see
        ``found.ok``)."""
        if self.found.phase in ("done", "failed"):
            return True
        if not np.all(np.isfinite(self.device.bus.readings.heard_s)):
            return self._idle()
        q, qd = self.raw()
        phase = self.found.phase
        if phase == "direction":
            self._direction(now_s, q)
        elif phase == "home":
            self._home(now_s, q, qd)
        elif phase == "centre":
            self._centre(now_s, q, qd)
        return self.found.phase in ("done", "failed")

    def _idle(self) -> bool:
        self.device.send(Mode.IDLE, (0.0, 0.0, 0.0))
        return False

    def _fail(self, reason: str) -> None:
        self.found.phase, self.found.reason = "failed", reason
        self.device.send(Mode.IDLE, (0.0, 0.0, 0.0))

    def _direction(self, now: float, q: np.ndarray) -> None:
        j = self._joint
        if self._since is None:
            self._since, self._start_q, self._moved = now, q.copy(), None
        if self._moved is None:
            moved = float(q[j] - self._start_q[j])
            if abs(moved) < MOVE_RAD and now - self._since < CHECK_S:
                torque = np.zeros(3)
                torque[j] = CHECK_FRACTION * self.limit
                self.device.send_joint_torques(tuple(torque))
                return
            self._moved, self._since = moved, now
            self.found.directions.append(moved)
            if not self._direction_ok(j, moved):
                return
        self.device.send_joint_torques((0.0, 0.0, 0.0))
        if now - self._since >= REST_S:
            self._joint, self._since = j + 1, None
            if self._joint == len(q):
                self.found.phase = "home"

    def _direction_ok(self, j: int, moved: float) -> bool:
        if moved <= -MOVE_RAD:
            self._fail(f"joint {j + 1}'s reading fell under a positive torque ({moved:+.3f} rad): "
                       "its encoder counts against its motor; set the encoder's direction on the "
                       "controller")
            return False
        if moved < MOVE_RAD:
            self._fail(f"joint {j + 1} did not move under {CHECK_FRACTION * self.limit:.3g} N m "
                       f"({moved:+.3f} rad in {CHECK_S:g} s): stuck, unpowered, or its "
                       "controller not in torque mode")
            return False
        return True

    def _home(self, now: float, q: np.ndarray, qd: np.ndarray) -> None:
        if self._since is None:
            self._since = now
        self.device.send_joint_torques(tuple(np.full(3, -HOME_FRACTION * self.limit)))
        still = bool(np.all(np.abs(qd) < STILL_RADPS))
        if not still or now - self._since < CHECK_S:
            self._still_since = None
            return
        if self._still_since is None:
            self._still_since = now
        if now - self._still_since >= SETTLE_S:
            self._offsets = q - self._lows
            self.found.offsets_rad = [float(v) for v in self._offsets]
            self.found.phase, self._since = "centre", None

    def _centre(self, now: float, q: np.ndarray, qd: np.ndarray) -> None:
        if self._since is None:
            self._since = now
        calibrated = q - self._offsets
        err = self._centre_q - calibrated
        torque = np.clip(self.limit * (CENTRE_KP * err - CENTRE_KD * qd), -self.limit,
                         self.limit)
        if now - self._since < CENTRE_S:
            self.device.send_joint_torques(tuple(torque))
            return
        self.device.send(Mode.IDLE, (0.0, 0.0, 0.0))
        x = self.device.linkage.forward(tuple(float(v) for v in calibrated))
        self.found.centre_m = [float(v) for v in x]
        self.found.centre_error_m = float(np.linalg.norm(x))
        angle_error = float(np.max(np.abs(err)))
        if self.found.centre_error_m > CENTRE_TOLERANCE_M or angle_error > ANGLE_TOLERANCE_RAD:
            self._fail(f"at the centre pose the kinematics put the handle "
                       f"{self.found.centre_error_m * 1000:.1f} mm from the centre (joints "
                       f"{angle_error:.3f} rad off): check the geometry and the joint limits")
            return
        self.found.phase, self.found.ok = "done", True


def write_offsets(path: str, found: Finding) -> None:
    """The calibration file the joint device loads (``{"offsets_rad": [...]}``), with what
    the calibration found beside it."""
    record = {"offsets_rad": found.offsets_rad, "written_by": "haptic device calibrate",
              "written_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
              "direction_check_rad": found.directions, "centre_m": found.centre_m}
    Path(path).write_text(json.dumps(record, indent=1) + "\n")


def calibrate_device(cfg: Config, live: bool = True) -> dict:
    """``haptic device calibrate``: the :class:`Calibrator` at the loop rate in real time on
    the configured device (with zero offsets), the offsets written to ``[device]
    calibration``; the finding as a dict."""
    params = cfg.device_params
    if not params.joint_protocol:
        raise UserError(f'{cfg.source}: haptic device calibrate needs joint controllers ([device] '
                        'protocol = "odrive" or "moteus")')
    if not params.calibration:
        raise UserError(f"{cfg.source}: [device] calibration must name the file to write the "
                        "offsets to")
    raw = dataclasses.replace(cfg, device=dataclasses.replace(params, calibration=""))
    with open_device(raw) as (device, _):
        assert isinstance(device, JointDevice)
        cal = Calibrator(device, params.motor_torque_limit * params.gear_ratio)
        start = time.monotonic()

        def tick(now: float, _dt: float) -> None:
            device.poll(now)
            if cal.tick(now) and live:
                print(f"haptic: calibration {cal.found.phase}", file=sys.stderr)

        def over() -> bool:
            return cal.found.phase in ("done", "failed") or time.monotonic() - start > TIMEOUT_S

        with contextlib.suppress(KeyboardInterrupt):
            run_fixed_rate(tick, cfg.haptic.rate_hz, over)
    found = cal.found
    if found.phase not in ("done", "failed"):
        found.reason = f"not done within {TIMEOUT_S:g} s (in phase {found.phase})"
    if found.ok:
        write_offsets(params.calibration, found)
        found.written = params.calibration
    if live:
        print(f"haptic: {cfg.source}: " + (f"offsets {found.offsets_rad} written to "
                                          f"{found.written}" if found.ok else found.reason),
              file=sys.stderr)
    return dataclasses.asdict(found)
