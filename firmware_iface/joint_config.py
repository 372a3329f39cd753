"""From a ``[device]`` of joint controllers (``protocol = "odrive"``, later ``"moteus"``) to its
linkage, joint bus and :class:`~firmware_iface.joint_device.JointDevice`, the spec derived from
them, and the CAN bus budget (SPEC §11).

**The derived spec.** From the motors' torque limit (times the gear), the Jacobian over the
workspace and the joints' friction and inertia (``firmware_iface.linkage``): the workspace
radius (the linkage's), the peak force rendered in every direction everywhere in it, the
physical damping in the weakest direction, the rated stiffness (Colgate's ``2 b / T`` at 1 kHz)
and the rated damping.

**The bus budget.** Per loop tick every joint sends one encoder frame and receives one command,
all 8-byte standard frames (135 bits each with worst-case bit stuffing and the interframe space,
as in docs/wire.md); the heartbeats and torque reports add their rate; ask by RTR (``encoder
ms = 0``) and each joint adds a remote frame a tick (55 bits). :func:`bus_load` is the fraction
of the bitrate, :func:`bus_problem` refuses a load above ``MAX_BUS_LOAD`` and names the loop
rate the bus carries.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable

import numpy as np

from firmware_iface.device import FrameLink
from firmware_iface.joint_device import JointDevice
from firmware_iface.joints import ForceSensor, JointBus, JointMap, load_offsets
from firmware_iface.linkage import (
    DirectLinkage,
    Linkage,
    effective_mass_kg,
    peak_force_n,
    physical_damping_nspm,
    rated_damping_nspm,
    rated_stiffness_npm,
)
from firmware_iface.odrive import MAX_NODE_ID as ODRIVE_MAX_NODE_ID
from firmware_iface.odrive_joints import ODriveBus
from firmware_iface.params import DeviceParams, DeviceSpec

MAX_BUS_LOAD = 1.0
"""Refused above this worst-case fraction of the bitrate: the bus cannot carry the loop."""
WARN_BUS_LOAD = 0.9
"""Told above this: little room is left for retransmissions after errors."""
JOINTS = 3


def can_frame_bits(data_bytes: int, remote: bool = False) -> int:
    """Bits a classic standard-id frame takes on the wire at worst: 47 + 8 n fixed bits (with
    the 3-bit interframe space) and a stuff bit per 4 of the 34 + 8 n stuffable ones (a remote
    frame carries no data bytes)."""
    n = 0 if remote else data_bytes
    return 47 + 8 * n + (34 + 8 * n - 1) // 4


@dataclasses.dataclass(frozen=True)
class BusBudget:
    """What a joint device puts on its CAN bus at a loop of ``rate_hz``: frames/s by kind
    (``command``, ``encoder``, ``rtr``, ``heartbeat``, ``torque``) and bit/s at worst."""

    rate_hz: float
    bitrate: int
    joints: int
    frames_per_s: dict[str, float]
    bits_per_s: float
    rtr: bool

    @property
    def load(self) -> float:
        """Fraction of the bitrate (worst-case stuffing)."""
        return self.bits_per_s / self.bitrate

    @property
    def max_rate_hz(self) -> float:
        """Hz, the fastest loop the bus carries at ``MAX_BUS_LOAD`` when every joint's
        encoder frame comes once a tick (cyclic at the loop's period, or by RTR), with the
        same heartbeats and torque reports."""
        f = self.frames_per_s
        background = (f["heartbeat"] + f["torque"]) * can_frame_bits(8)
        per_tick = self.joints * (2 * can_frame_bits(8)
                                  + (can_frame_bits(0, remote=True) if self.rtr else 0))
        return max(0.0, (MAX_BUS_LOAD * self.bitrate - background) / per_tick)


def bus_budget(params: DeviceParams, rate_hz: float) -> BusBudget:
    """The CAN traffic of ``params``'s joints at a loop of ``rate_hz``: a command and an
    encoder frame per joint and tick (cyclic at ``odrive_encoder_ms``, or asked by RTR every
    tick), the heartbeats and the torque reports."""
    n = JOINTS
    rtr = params.odrive_encoder_ms <= 0
    frames = {
        "command": n * rate_hz,
        "encoder": n * (rate_hz if rtr else 1000.0 / params.odrive_encoder_ms),
        "rtr": n * rate_hz if rtr else 0.0,
        "heartbeat": n * 1000.0 / params.odrive_heartbeat_ms,
        "torque": n * 1000.0 / params.odrive_torque_ms if params.odrive_torque_ms else 0.0,
    }
    data_frames = frames["command"] + frames["encoder"] + frames["heartbeat"] + frames["torque"]
    bits = data_frames * can_frame_bits(8) + frames["rtr"] * can_frame_bits(0, remote=True)
    return BusBudget(rate_hz, params.bitrate, n, frames, bits, rtr)


def bus_problem(params: DeviceParams, rate_hz: float) -> tuple[str | None, str | None]:
    """(error, warning) of the bus budget: the error when the bus cannot carry the loop (with
    the rate it can), the warning when it is nearly full or the encoder frames come slower
    than the loop; None each when fine or not ODrive joints."""
    if params.protocol != "odrive":
        return None, None
    b = bus_budget(params, rate_hz)
    where = (f"{b.joints} ODrive axes at {rate_hz:g} Hz need {b.bits_per_s / 1000:.0f} kbit/s "
             f"with worst-case bit stuffing ({b.load:.0%} of [device] bitrate = {params.bitrate})")
    if b.load > MAX_BUS_LOAD:
        fit = math.floor(b.max_rate_hz)
        encoder = "" if b.rtr else f" with odrive_encoder_ms = {1000.0 / max(fit, 1):.3g}"
        return (f"{where}: the bus cannot carry them; lower [haptic] rate_hz to {fit:d} Hz or "
                f"less{encoder}, or raise the bitrate"), None
    if b.load > WARN_BUS_LOAD:
        return None, f"{where}: little room is left for retransmissions"
    if not b.rtr and params.odrive_encoder_ms > 1000.0 / rate_hz * (1.0 + 1e-9):
        return None, (f"[device] odrive_encoder_ms = {params.odrive_encoder_ms:g} is slower than "
                      f"the {rate_hz:g} Hz loop: the handle's position is new only every "
                      f"{params.odrive_encoder_ms * rate_hz / 1000.0:.3g} ticks")
    return None, None


def linkage_from_params(params: DeviceParams) -> Linkage:
    """The linkage of ``[device] linkage``."""
    if params.linkage == "direct":
        return DirectLinkage(params.direct_radius, params.joint_limit)
    raise ValueError('[device] linkage = "delta" needs the delta kinematics (issue 28 part A), '
                     'not in this build; use linkage = "direct"')


def joint_map_from_params(params: DeviceParams) -> JointMap:
    """Directions, gear and calibration offsets of the joints."""
    offsets = (load_offsets(params.calibration, JOINTS) if params.calibration
               else np.zeros(JOINTS))
    return JointMap(np.asarray(params.joint_signs), params.gear_ratio, offsets)


def bus_from_params(params: DeviceParams) -> JointBus:
    """The joint bus of ``[device] protocol``."""
    ids = [int(i) for i in params.joint_ids]
    if params.protocol == "odrive":
        if max(ids) > ODRIVE_MAX_NODE_ID:
            raise ValueError(f"[device] joint_ids must be ODrive node ids 0-{ODRIVE_MAX_NODE_ID}, "
                             f"got {ids}")
        return ODriveBus(ids, params.odrive_firmware, params.torque_constant,
                         params.motor_torque_limit, params.velocity_limit,
                         params.odrive_pos_gain, params.odrive_vel_gain,
                         params.odrive_heartbeat_ms / 1000.0, params.odrive_encoder_ms > 0,
                         params.joint_rearm_s)
    raise ValueError(f'[device] protocol = "{params.protocol}" is not in this build (moteus: '
                     "issue 28 part C)")


_SPEC_KEYS = ("linkage", "delta_geometry", "direct_radius", "joint_limit", "gear_ratio",
              "joint_damping", "rotor_inertia", "motor_torque_limit")


def derived_spec(params: DeviceParams) -> DeviceSpec:
    """The spec of a joint device from its motors and linkage (module docstring), at 1 kHz;
    impedance (encoders, torque-controlled motors)."""
    return _derived(tuple(getattr(params, k) for k in _SPEC_KEYS))


@functools.lru_cache(maxsize=32)
def _derived(key: tuple) -> DeviceSpec:
    p = dict(zip(_SPEC_KEYS, key, strict=True))
    linkage = linkage_from_params(DeviceParams(protocol="odrive", **p))
    gear = p["gear_ratio"]
    damping = physical_damping_nspm(linkage, np.full(JOINTS, p["joint_damping"]))
    mass = effective_mass_kg(linkage, np.full(JOINTS, p["rotor_inertia"] * gear * gear), 0.0)
    return DeviceSpec(
        kind="impedance",
        workspace_radius_m=linkage.workspace_radius_m,
        max_force_n=peak_force_n(linkage, np.full(JOINTS, p["motor_torque_limit"] * gear)),
        max_stiffness_npm=rated_stiffness_npm(damping),
        max_damping_nspm=rated_damping_nspm(mass),
        physical_damping_nspm=damping,
    )


def joint_device_from_params(
    params: DeviceParams,
    link_factory: Callable[[], FrameLink],
    clock: Callable[[], float] = time.monotonic,
    on_frame: Callable[[int, bytes, bool], None] | None = None,
    sensor: ForceSensor | None = None,
) -> JointDevice:
    """The (unopened) joint device of ``params`` on links from ``link_factory``, with a force
    sensor when given: then a dual device (its force-controlled motors render impedance, the
    sensor and the position-controlled axes admittance) unless ``[device] kind`` says
    otherwise."""
    spec = params.spec
    if sensor is not None and not params.kind:
        spec = dataclasses.replace(spec, kind="dual")
    return JointDevice(link_factory, spec, bus_from_params(params),
                       linkage_from_params(params), joint_map_from_params(params),
                       params.motor_torque_limit, sensor,
                       master_watchdog_s=params.master_watchdog_ms / 1000.0,
                       reconnect_s=params.reconnect_s, clock=clock, on_frame=on_frame,
                       bitrate=params.bitrate)
