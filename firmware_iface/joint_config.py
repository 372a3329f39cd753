"""From a ``[device]`` of joint controllers (``protocol = "odrive"`` or ``"moteus"``) to its
linkage, joint bus, force sensor and :class:`~firmware_iface.joint_device.JointDevice`, the spec
derived from them, and the CAN bus budget (SPEC §11).

**The linkage** is one of ``kinematics`` (the one set of kinematics and derivations): a delta
of a geometry preset with ``delta_overrides`` replacing any of its fields, or a direct linkage
(one joint per axis, ``x = direct_radius q`` about the calibrated zero).

**The derived spec** (``kinematics.workspace.derive``): from the motors' torque limits (times
the gear), the Jacobian over the workspace and the joints' friction and inertia: the workspace
radius (the largest sphere reachable with every joint 0.02 rad inside its limits and cond(J)
<= 4), the peak force rendered in every direction everywhere in it (less what gravity
compensation takes), the physical damping in the weakest direction at the worst pose, the rated
stiffness (Colgate's ``2 b / T`` with it at 1 kHz) and the rated damping (a tenth of a sampled
damper's bound ``2 m / T`` on the lightest handle mass).

**The bus budget.** ODrive (classic CAN): per loop tick every joint receives one command and
sends one encoder frame, 8-byte standard frames of 135 bits each with worst-case bit stuffing
and the interframe space (docs/wire.md); the heartbeats and torque reports add their rate; asked
by RTR (``odrive_encoder_ms = 0``) each joint adds a remote frame a tick (55 bits). moteus
(CAN-FD, extended ids, bit-rate switching): per tick every joint receives one command (48
bytes) and answers it (24 bytes), each frame's arbitration phase at ``bitrate`` and its data
phase at ``moteus_data_bitrate`` (:func:`fd_frame_s`). :func:`bus_problem` refuses a load above
``MAX_BUS_LOAD`` and names the loop rate the bus carries.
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
from firmware_iface.odrive import MAX_NODE_ID as ODRIVE_MAX_NODE_ID
from firmware_iface.params import DeviceParams, DeviceSpec
from kinematics.delta import PRESETS as DELTA_PRESETS
from kinematics.delta import DeltaGeometry, DeltaLinkage
from kinematics.direct import DirectGeometry, DirectLinkage
from kinematics.linkage import GRAVITY_MPS2, Linkage
from kinematics.workspace import derive

MAX_BUS_LOAD = 1.0
"""Refused above this worst-case fraction of the bus: it cannot carry the loop."""
WARN_BUS_LOAD = 0.9
"""Told above this: little room is left for retransmissions after errors."""
JOINTS = 3
DAMPER_FRACTION = 0.1
"""The rated damping is this fraction of a sampled damper's stability bound ``2 m / T``."""
REFERENCE_RATE_HZ = 1000.0
"""The loop rate the rated stiffness and damping are stated at (``max_stiffness`` "at 1 kHz")."""
MOTEUS_COMMAND_BYTES, MOTEUS_REPLY_BYTES = 48, 24
"""The moteus frames' padded payloads: a position-mode command with its query (42 bytes of the
library's, padded to 48) and the reply to the query (22, padded to 24); checked against the
library in the tests."""


def can_frame_bits(data_bytes: int, remote: bool = False) -> int:
    """Bits a classic standard-id frame takes on the wire at worst: 47 + 8 n fixed bits (with
    the 3-bit interframe space) and a stuff bit per 4 of the 34 + 8 n stuffable ones (a remote
    frame carries no data bytes)."""
    n = 0 if remote else data_bytes
    return 47 + 8 * n + (34 + 8 * n - 1) // 4


def fd_frame_s(data_bytes: int, bitrate: float, data_bitrate: float) -> float:
    """s a CAN-FD frame with an extended id and bit-rate switching takes at worst (ISO
    11898-1:2015). At the arbitration rate: SOF, the 29-bit id with SRR and IDE, RRS, FDF, res
    and BRS (36 bits, a stuff bit per 4 after the first), then ACK, its delimiter, EOF and the
    interframe space (12). At the data rate: ESI, DLC and the data (a stuff bit per 4), the
    stuff count (4), the CRC (17 bits up to 16 bytes, 21 beyond) with its fixed stuff bits
    (one per 4 bits of stuff count and CRC) and the CRC delimiter."""
    nominal = 36 + 35 // 4 + 12
    dynamic = 5 + 8 * data_bytes
    crc = 17 if data_bytes <= 16 else 21
    data = dynamic + (dynamic - 1) // 4 + 4 + crc + math.ceil((4 + crc) / 4) + 1
    return nominal / bitrate + data / data_bitrate


@dataclasses.dataclass(frozen=True)
class BusBudget:
    """What a joint device puts on its CAN bus at a loop of ``rate_hz``: frames/s by kind and
    the bus time they take at worst (``busy_s_per_s``, the load); ``per_tick_s`` and
    ``background_s_per_s`` give the fastest loop the bus carries."""

    protocol: str
    rate_hz: float
    bitrate: int
    joints: int
    frames_per_s: dict[str, float]
    busy_s_per_s: float
    per_tick_s: float
    background_s_per_s: float
    rtr: bool

    @property
    def load(self) -> float:
        """Fraction of the bus's time (worst-case stuffing)."""
        return self.busy_s_per_s

    @property
    def bits_per_s(self) -> float:
        """The load as bit/s at ``bitrate`` (for a classic bus, the bits sent)."""
        return self.busy_s_per_s * self.bitrate

    @property
    def max_rate_hz(self) -> float:
        """Hz, the fastest loop the bus carries at ``MAX_BUS_LOAD`` when every joint's state
        comes once a tick, with the same background traffic (heartbeats, torque reports)."""
        return max(0.0, (MAX_BUS_LOAD - self.background_s_per_s) / self.per_tick_s)


def bus_budget(params: DeviceParams, rate_hz: float) -> BusBudget:
    """The CAN traffic of ``params``'s joints at a loop of ``rate_hz`` (module docstring)."""
    if params.protocol == "moteus":
        return _moteus_budget(params, rate_hz)
    n, bit = JOINTS, 1.0 / params.bitrate
    rtr = params.odrive_encoder_ms <= 0
    frames = {
        "command": n * rate_hz,
        "encoder": n * (rate_hz if rtr else 1000.0 / params.odrive_encoder_ms),
        "rtr": n * rate_hz if rtr else 0.0,
        "heartbeat": n * 1000.0 / params.odrive_heartbeat_ms,
        "torque": n * 1000.0 / params.odrive_torque_ms if params.odrive_torque_ms else 0.0,
    }
    data_frames = frames["command"] + frames["encoder"] + frames["heartbeat"] + frames["torque"]
    busy = (data_frames * can_frame_bits(8) + frames["rtr"] * can_frame_bits(0, remote=True)) * bit
    per_tick = n * (2 * can_frame_bits(8) + (can_frame_bits(0, remote=True) if rtr else 0)) * bit
    background = (frames["heartbeat"] + frames["torque"]) * can_frame_bits(8) * bit
    return BusBudget("odrive", rate_hz, params.bitrate, n, frames, busy, per_tick, background, rtr)


def _moteus_budget(params: DeviceParams, rate_hz: float) -> BusBudget:
    n = JOINTS
    rates = (params.bitrate, params.moteus_data_bitrate)
    per_tick = n * (fd_frame_s(MOTEUS_COMMAND_BYTES, *rates) + fd_frame_s(MOTEUS_REPLY_BYTES,
                                                                          *rates))
    frames = {"command": n * rate_hz, "reply": n * rate_hz}
    return BusBudget("moteus", rate_hz, params.bitrate, n, frames, per_tick * rate_hz, per_tick,
                     0.0, False)


def bus_problem(params: DeviceParams, rate_hz: float) -> tuple[str | None, str | None]:
    """(error, warning) of the bus budget: the error when the bus cannot carry the loop (with
    the rate it can), the warning when it is nearly full or the ODrive encoder frames come
    slower than the loop; None each when fine or not joint controllers."""
    if not params.joint_protocol:
        return None, None
    b = bus_budget(params, rate_hz)
    if b.protocol == "moteus":
        where = (f"{b.joints} moteus controllers at {rate_hz:g} Hz take {b.load:.0%} of the "
                 f"CAN-FD bus at worst-case stuffing ([device] bitrate = {params.bitrate}, "
                 f"moteus_data_bitrate = {params.moteus_data_bitrate})")
    else:
        where = (f"{b.joints} ODrive axes at {rate_hz:g} Hz need {b.bits_per_s / 1000:.0f} "
                 f"kbit/s with worst-case bit stuffing ({b.load:.0%} of [device] bitrate = "
                 f"{params.bitrate})")
    if b.load > MAX_BUS_LOAD:
        fit = math.floor(b.max_rate_hz)
        encoder = ("" if b.rtr or b.protocol != "odrive"
                   else f" with odrive_encoder_ms = {1000.0 / max(fit, 1):.3g}")
        return (f"{where}: the bus cannot carry them; lower [haptic] rate_hz to {fit:d} Hz or "
                f"less{encoder}, or raise the bitrate"), None
    if b.load > WARN_BUS_LOAD:
        return None, f"{where}: little room is left for retransmissions"
    if (b.protocol == "odrive" and not b.rtr
            and params.odrive_encoder_ms > 1000.0 / rate_hz * (1.0 + 1e-9)):
        return None, (f"[device] odrive_encoder_ms = {params.odrive_encoder_ms:g} is slower than "
                      f"the {rate_hz:g} Hz loop: the handle's position is new only every "
                      f"{params.odrive_encoder_ms * rate_hz / 1000.0:.3g} ticks")
    return None, None


def delta_geometry(preset: str, overrides: dict) -> DeltaGeometry:
    """The delta geometry ``preset`` with the fields ``overrides`` gives replaced; ValueError
    naming an unknown field or what the geometry refuses."""
    fields = [f.name for f in dataclasses.fields(DeltaGeometry)]
    unknown = [k for k in overrides if k not in fields]
    if unknown:
        raise ValueError(f"{unknown[0]} is not a delta geometry field (fields: "
                         f"{', '.join(fields)})")
    return dataclasses.replace(DELTA_PRESETS[preset], **overrides)


def _frozen(value: object) -> object:
    """``value`` hashable (lists and dicts as tuples), for the caches."""
    if isinstance(value, dict):
        return tuple(sorted((k, _frozen(v)) for k, v in value.items()))
    if isinstance(value, list | tuple):
        return tuple(_frozen(v) for v in value)
    return value


_LINKAGE_KEYS = ("linkage", "delta_geometry", "delta_overrides", "direct_radius", "joint_limit",
                 "direct_moving_mass")


def linkage_from_params(params: DeviceParams) -> Linkage:
    """The linkage of ``[device] linkage`` (module docstring)."""
    return _linkage(tuple(_frozen(getattr(params, k)) for k in _LINKAGE_KEYS))


@functools.lru_cache(maxsize=32)
def _linkage(key: tuple) -> Linkage:
    p = dict(zip(_LINKAGE_KEYS, key, strict=True))
    if p["linkage"] == "delta":
        overrides = {k: v for k, v in p["delta_overrides"]}
        name = p["delta_geometry"] + (" (overridden)" if overrides else "")
        return DeltaLinkage(delta_geometry(p["delta_geometry"], overrides), name)
    r, limit = p["direct_radius"], p["joint_limit"]
    return DirectLinkage(DirectGeometry((r, r, r), ((-limit, limit),) * 3, centre_rad=(0.0,) * 3,
                                        moving_mass_kg=p["direct_moving_mass"]))


def joint_map_from_params(params: DeviceParams) -> JointMap:
    """Directions, gear and calibration offsets of the joints."""
    offsets = (load_offsets(params.calibration, JOINTS) if params.calibration
               else np.zeros(JOINTS))
    return JointMap(np.asarray(params.joint_signs), params.gear_ratio, offsets)


def bus_from_params(params: DeviceParams) -> JointBus:
    """The joint bus of ``[device] protocol``."""
    ids = [int(i) for i in params.joint_ids]
    rearm = params.joint_rearm_s
    if params.protocol == "odrive":
        from firmware_iface.odrive_joints import ODriveBus

        if max(ids) > ODRIVE_MAX_NODE_ID:
            raise ValueError(f"[device] joint_ids must be ODrive node ids 0-{ODRIVE_MAX_NODE_ID}, "
                             f"got {ids}")
        return ODriveBus(ids, params.odrive_firmware, params.torque_constant,
                         params.motor_torque_limit, params.velocity_limit,
                         params.odrive_pos_gain, params.odrive_vel_gain,
                         params.odrive_heartbeat_ms / 1000.0, params.odrive_encoder_ms / 1000.0,
                         rearm)
    if params.protocol == "moteus":
        if not all(1 <= i <= 126 for i in ids):
            raise ValueError(f"[device] joint_ids must be moteus CAN ids 1-126, got {ids}")
        from firmware_iface.moteus_joints import MoteusBus

        return MoteusBus(ids, params.moteus_source_id, params.moteus_can_prefix,
                         params.motor_torque_limit, params.watchdog_ms / 1000.0,
                         params.moteus_stale_ms / 1000.0, rearm)
    raise ValueError(f'[device] protocol = "{params.protocol}" is not a joint protocol')


def sensor_from_params(params: DeviceParams,
                       clock: Callable[[], float] = time.monotonic) -> ForceSensor | None:
    """The force sensor of ``[device] force_sensor`` (None without one)."""
    if params.force_sensor == "netft":
        from firmware_iface.netft import NetFtSensor

        return NetFtSensor(params, clock)
    return None


_SPEC_KEYS = (*_LINKAGE_KEYS, "gear_ratio", "joint_damping", "rotor_inertia",
              "motor_torque_limit", "gravity_compensation")


def derived_spec(params: DeviceParams) -> DeviceSpec:
    """The spec of a joint device from its motors and linkage (module docstring), at 1 kHz;
    impedance (torque-controlled motors), dual with a force sensor (position-controlled
    joints for admittance too)."""
    spec = _derived(tuple(_frozen(getattr(params, k)) for k in _SPEC_KEYS))
    return dataclasses.replace(spec, kind="dual") if params.force_sensor else spec


@functools.lru_cache(maxsize=32)
def _derived(key: tuple) -> DeviceSpec:
    p = dict(zip(_SPEC_KEYS, key, strict=True))
    linkage = _linkage(tuple(p[k] for k in _LINKAGE_KEYS))
    gear = p["gear_ratio"]
    w = derive(linkage, (p["motor_torque_limit"] * gear,) * JOINTS, p["joint_damping"],
               (p["rotor_inertia"] * gear * gear,) * JOINTS, REFERENCE_RATE_HZ,
               GRAVITY_MPS2 if p["gravity_compensation"] else 0.0)
    return DeviceSpec(
        kind="impedance",
        workspace_radius_m=w.radius_m,
        max_force_n=w.peak_force_n,
        max_stiffness_npm=w.rated_stiffness_npm,
        max_damping_nspm=DAMPER_FRACTION * 2.0 * w.lightest_mass_kg * REFERENCE_RATE_HZ,
        physical_damping_nspm=w.physical_damping_nspm,
    )


def joint_device_from_params(
    params: DeviceParams,
    link_factory: Callable[[], FrameLink],
    clock: Callable[[], float] = time.monotonic,
    on_frame: Callable[[int, bytes, bool], None] | None = None,
    sensor: ForceSensor | None = None,
) -> JointDevice:
    """The (unopened) joint device of ``params`` on links from ``link_factory``, with the force
    sensor of ``[device] force_sensor`` or ``sensor`` when given: then a dual device (its
    torque-controlled motors render impedance, the sensor and the position-controlled joints
    admittance) unless ``[device] kind`` says otherwise."""
    sensor = sensor if sensor is not None else sensor_from_params(params, clock)
    spec = params.spec
    if sensor is not None and not params.kind:
        spec = dataclasses.replace(spec, kind="dual")
    return JointDevice(link_factory, spec, bus_from_params(params),
                       linkage_from_params(params), joint_map_from_params(params),
                       params.motor_torque_limit, sensor,
                       gravity_mps2=GRAVITY_MPS2 if params.gravity_compensation else 0.0,
                       master_watchdog_s=params.master_watchdog_ms / 1000.0,
                       reconnect_s=params.reconnect_s, clock=clock, on_frame=on_frame,
                       bitrate=params.bitrate,
                       data_bitrate=params.moteus_data_bitrate
                       if params.protocol == "moteus" else None)
