"""Device limits that every clamp derives from, checked against the config (SPEC §2, §7)."""

from __future__ import annotations

import dataclasses

from ebsm.params import EbsmParams
from firmware_iface.params import DeviceParams, DeviceSpec
from firmware_iface.transports import can_bus_load, serial_budget_warning
from haptic.params import HapticParams
from haptic.passivity import CONTROL_BOUND_FRACTION, DAMPER_MARGIN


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


def controlled_bound_npm(spec: DeviceSpec, rate_hz: float) -> float:
    """N/m, the stiffest wall the passivity controller renders stably on ``spec`` at
    ``rate_hz``: the Z-width bench's measured fraction of ``2 (b' + max_damping) / T``, Colgate's
    bound with the controller's most damping added to the share ``b'`` of the device's damper
    it counts on (``haptic.passivity.DAMPER_MARGIN``); wall damping B only raises it, as the
    bench measures."""
    counted = (1.0 - DAMPER_MARGIN) * spec.physical_damping_nspm
    return CONTROL_BOUND_FRACTION * 2.0 * (counted + spec.max_damping_nspm) * rate_hz


def passivity_problem(haptic: HapticParams, spec: DeviceSpec) -> str | None:
    """Why the impedance wall of ``haptic`` may be unstable on ``spec``, naming the bound it
    was checked against, or None: Colgate's condition with ``passivity`` off or observing,
    the bound the Z-width bench measured with the controller on."""
    k, b, rate = haptic.stiffness, haptic.damping, haptic.rate_hz
    if haptic.passivity == "control":
        bound = controlled_bound_npm(spec, rate)
        if k <= bound:
            return None
        return (f"[haptic] stiffness {k:g} N/m is beyond the {bound:.0f} N/m that the "
                f"passivity controller renders stably on this device at {rate:g} Hz (the bound "
                f"haptic bench --only zwidth measured: {CONTROL_BOUND_FRACTION:g} x 2 "
                f"({1.0 - DAMPER_MARGIN:g} b_device + max_damping) / T, b_device "
                f"{spec.physical_damping_nspm:g} and max_damping {spec.max_damping_nspm:g} "
                f"N s/m)")
    margin = passivity_margin(spec, k, b, rate)
    if margin > 0:
        return None
    return (f"[haptic] stiffness {k:g} N/m and damping {b:g} N s/m break Colgate's passivity "
            f"condition b_device > K T/2 + |B| ({spec.physical_damping_nspm:g} <= "
            f"{spec.physical_damping_nspm - margin:g} N s/m at {rate:g} Hz; the bound used with "
            f"passivity = {haptic.passivity!r}); passivity = \"control\" renders up to "
            f"{controlled_bound_npm(spec, rate):.0f} N/m stably")


def force_limit_n(haptic: HapticParams, spec: DeviceSpec) -> float:
    """The force clamp: the configured limit, never above the device's max force (N)."""
    return min(haptic.max_force, spec.max_force_n) if haptic.max_force > 0 else spec.max_force_n


def device_warnings(params: DeviceParams, rate_hz: float) -> list[str]:
    """What the link to the device cannot carry at the loop rate (SPEC §7 budget)."""
    out = []
    serial = serial_budget_warning(params, rate_hz)
    if serial:
        out.append(serial)
    if params.transport == "can":
        load = can_bus_load(rate_hz, params.bitrate)
        if load > 0.8:
            out.append(f"[device] bitrate = {params.bitrate} puts a {rate_hz:g} Hz loop at "
                       f"{load:.0%} of the CAN bus; use 1 Mbit/s or lower [haptic] rate_hz")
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
    return LimitReport(tuple(errors), tuple(warnings))
