"""Device limits that every clamp derives from, checked against the config (SPEC §2, §7)."""

from __future__ import annotations

import dataclasses

from ebsm.params import EbsmParams
from firmware_iface.joint_config import bus_budget, bus_problem, linkage_from_params
from firmware_iface.params import PRESETS, DeviceParams, DeviceSpec
from firmware_iface.transports import can_bus_load, serial_budget_warning
from haptic.params import HapticParams
from haptic.passivity import CHECK_FRACTION, MEASURED_CONTROL_NPM


@dataclasses.dataclass(frozen=True)
class LimitReport:
    """Problems of a config against its device: ``errors`` refuse it, ``warnings`` are told."""

    errors: tuple[str, ...]
    warnings: tuple[str, ...]


def passivity_margin(
    spec: DeviceSpec, stiffness_npm: float, damping_nspm: float, rate_hz: float
) -> float:
    """Colgate's condition ``b_device > K T / 2 + |B|`` as a margin in N s/m (> 0 passes)."""
    return spec.physical_damping_nspm - (stiffness_npm / (2.0 * rate_hz) + abs(damping_nspm))


def colgate_bound_npm(spec: DeviceSpec, damping_nspm: float, rate_hz: float) -> float:
    """N/m, the stiffest wall Colgate's condition allows: ``K < 2 (b_device - |B|) / T``
    (0 when the wall damping alone breaks it)."""
    return max(0.0, 2.0 * (spec.physical_damping_nspm - abs(damping_nspm)) * rate_hz)


def measured_preset(spec: DeviceSpec) -> str | None:
    """The preset whose dynamics ``spec`` has (physical and max damping, max force), so that
    its measured Z-width applies; None for a device no bench run has measured."""
    for name, preset in PRESETS.items():
        if (preset.physical_damping_nspm, preset.max_damping_nspm, preset.max_force_n) == (
                spec.physical_damping_nspm, spec.max_damping_nspm, spec.max_force_n):
            return name
    return None


def controlled_bound_npm(spec: DeviceSpec, rate_hz: float) -> float | None:
    """N/m, the stiffest wall the config check lets the passivity controller render on
    ``spec`` at ``rate_hz``: ``CHECK_FRACTION`` of what the Z-width bench measured for its
    preset, at the nearest measured rate at or above ``rate_hz`` scaled by the square of the
    rate ratio (at or beyond 1 kHz, by the ratio): both conservative, since the measured bound
    grows between linearly (damping-limited) and quadratically (mass-limited) with the rate.
    None when the device's dynamics match no measured preset."""
    name = measured_preset(spec)
    if name is None:
        return None
    measured = MEASURED_CONTROL_NPM[name]
    above = [r for r in sorted(measured) if r >= rate_hz]
    if above:
        rate0 = above[0]
        bound = measured[rate0] * (rate_hz / rate0) ** 2
    else:
        rate0 = max(measured)
        bound = measured[rate0] * rate_hz / rate0
    return CHECK_FRACTION * bound


def passivity_problem(haptic: HapticParams, spec: DeviceSpec) -> str | None:
    """Why the impedance wall of ``haptic`` may be unstable on ``spec``, naming the bound it
    was checked against, or None: with ``passivity = "control"`` the bound the Z-width bench
    measured for the device's preset, else (or for a device not measured) Colgate's
    condition."""
    k, b, rate = haptic.stiffness, haptic.damping, haptic.rate_hz
    controlled = controlled_bound_npm(spec, rate)
    if haptic.passivity == "control" and controlled is not None:
        if k <= controlled:
            return None
        return (f"[haptic] stiffness {k:g} N/m is beyond the {controlled:.0f} N/m that the "
                f"passivity controller renders stably on this device (preset "
                f"{measured_preset(spec)!r}) at {rate:g} Hz (the bound used: {CHECK_FRACTION:g} "
                f"x what haptic bench --only zwidth measured)")
    margin = passivity_margin(spec, k, b, rate)
    if margin > 0:
        return None
    if haptic.passivity == "control":
        why = ("the bound used with passivity = 'control' on a device whose Z-width was not "
               "measured (its damping matches no preset)")
    elif controlled is None:
        why = f"the bound used with passivity = {haptic.passivity!r}"
    else:
        why = (f"the bound used with passivity = {haptic.passivity!r}; passivity = \"control\" "
               f"renders up to {controlled:.0f} N/m stably on this device")
    return (f"[haptic] stiffness {k:g} N/m and damping {b:g} N s/m break Colgate's passivity "
            f"condition b_device > K T/2 + |B| ({spec.physical_damping_nspm:g} <= "
            f"{spec.physical_damping_nspm - margin:g} N s/m at {rate:g} Hz; {why})")


def force_limit_n(haptic: HapticParams, spec: DeviceSpec) -> float:
    """The force clamp: the configured limit, never above the device's max force (N)."""
    return min(haptic.max_force, spec.max_force_n) if haptic.max_force > 0 else spec.max_force_n


def device_errors(params: DeviceParams, rate_hz: float) -> list[str]:
    """What refuses the device's link at the loop rate: a CAN bus that cannot carry the
    joints' frames (SPEC §11)."""
    error, _ = bus_problem(params, rate_hz)
    return [error] if error else []


def device_warnings(params: DeviceParams, rate_hz: float) -> list[str]:
    """What the link to the device carries badly at the loop rate (SPEC §7, §11 budgets)."""
    out = []
    serial = serial_budget_warning(params, rate_hz)
    if serial:
        out.append(serial)
    _, joints = bus_problem(params, rate_hz)
    if joints:
        out.append(joints)
    if params.transport == "can" and not params.joint_protocol:
        load = can_bus_load(rate_hz, params.bitrate)
        if load > 0.8:
            out.append(f"[device] bitrate = {params.bitrate} puts a {rate_hz:g} Hz loop at "
                       f"{load:.0%} of the CAN bus; use 1 Mbit/s or lower [haptic] rate_hz")
    return out


def derived_summary(params: DeviceParams, rate_hz: float) -> str | None:
    """What ``haptic config check`` derived for a device of joints and a linkage: the spec
    (workspace, peak force, rated stiffness and damping) and the bus budget; None for our
    protocol."""
    if not params.joint_protocol:
        return None
    s = params.spec
    linkage = linkage_from_params(params).name
    out = (f"[device] {params.protocol} joints, {linkage} linkage: workspace radius "
           f"{s.workspace_radius_m * 1000:.1f} mm, peak force {s.max_force_n:.3g} N in every "
           f"direction everywhere in it"
           f"{' (less gravity compensation)' if params.gravity_compensation else ''}, rated "
           f"stiffness {s.max_stiffness_npm:.0f} N/m and "
           f"damping {s.max_damping_nspm:.3g} N s/m at 1 kHz, physical damping "
           f"{s.physical_damping_nspm:.3g} N s/m")
    b = bus_budget(params, rate_hz)
    bus = ("CAN bus" if params.protocol == "odrive" else
           f"CAN-FD bus (data phase at {params.moteus_data_bitrate} bit/s)")
    out += (f"; {bus} {b.load:.0%} of {params.bitrate} bit/s at {rate_hz:g} Hz (worst-case "
            f"stuffing; it carries up to {b.max_rate_hz:.0f} Hz)")
    return out


def check_limits(haptic: HapticParams, ebsm: EbsmParams, spec: DeviceSpec) -> LimitReport:
    """Refuse what the device cannot render and warn about what it renders badly.

    Messages read ``[section] key reason`` so a caller can prefix the file name.
    """
    errors: list[str] = []
    warnings: list[str] = []
    if haptic.stiffness > spec.max_stiffness_npm:
        errors.append(
            f"[haptic] stiffness must be <= {spec.max_stiffness_npm:g} N/m (the "
            f"device's max at 1 kHz), got {haptic.stiffness:g}"
        )
    if haptic.damping > spec.max_damping_nspm:
        errors.append(
            f"[haptic] damping must be <= {spec.max_damping_nspm:g} N s/m (the "
            f"device's max), got {haptic.damping:g}"
        )
    if haptic.max_force > spec.max_force_n:
        errors.append(
            f"[haptic] max_force must be <= {spec.max_force_n:g} N (the device's "
            f"max), got {haptic.max_force:g}"
        )
    reach = haptic.k_s * ebsm.v_max
    if reach > spec.workspace_radius_m:
        errors.append(
            f"[haptic] k_s must be <= {spec.workspace_radius_m / ebsm.v_max:g} so that "
            f"k_s v_max fits the {spec.workspace_radius_m:g} m workspace, got "
            f"{haptic.k_s:g} ({reach:g} m)"
        )
    if haptic.mode == "impedance":
        problem = passivity_problem(haptic, spec)
        if problem:
            (errors if haptic.strict_passivity else warnings).append(problem)
    if spec.kind != "dual" and haptic.mode != spec.kind:
        errors.append(
            f"[haptic] mode {haptic.mode!r} needs an {haptic.mode} device, the [device] is an "
            f"{spec.kind} one (set [device] kind or preset)"
        )
    if haptic.wait == "sleep" and haptic.spin_us >= 0:
        errors.append(
            f'[haptic] spin_us is the hybrid wait\'s spin: it needs wait = "hybrid" (or remove '
            f'spin_us), got spin_us = {haptic.spin_us:g} with wait = "sleep"'
        )
    return LimitReport(tuple(errors), tuple(warnings))
