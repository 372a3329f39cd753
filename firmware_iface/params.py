"""The ``[device]`` config section and the reference device presets (SPEC §2, §5, §7)."""

from __future__ import annotations

import dataclasses

from ebsm.params import at_least, at_most, non_negative, param, positive

KINDS = ("admittance", "impedance", "dual")


@dataclasses.dataclass(frozen=True)
class DeviceSpec:
    """What a joystick can do; every clamp of the renderer derives from it.

    ``kind``: admittance devices sense force and are position-controlled, impedance devices
    sense position and are force-controlled, dual devices do both (a force sensor and
    force-controlled motors: either rendering mode, switchable while running).
    """

    kind: str
    workspace_radius_m: float
    max_force_n: float
    max_stiffness_npm: float
    max_damping_nspm: float
    physical_damping_nspm: float


PRESETS: dict[str, DeviceSpec] = {
    # Our simulated joystick (sim_device.joystick): a 3-DOF admittance device.
    "sim": DeviceSpec("admittance", 0.075, 12.0, 5000.0, 30.0, 5.0),
    # Novint Falcon: SPEC's figures; physical damping is a nominal estimate, measure yours.
    "falcon": DeviceSpec("impedance", 0.04, 8.0, 3000.0, 20.0, 2.0),
    # Force Dimension omega: SPEC's figures; physical damping nominal.
    "omega": DeviceSpec("impedance", 0.075, 12.0, 5000.0, 30.0, 3.0),
    # 3D Systems Touch: 400 N/m (SPEC); force, workspace and damping from the vendor's sheet
    # (3.3 N peak, ~160 x 120 x 70 mm), damping nominal.
    "touch": DeviceSpec("impedance", 0.035, 3.3, 400.0, 2.0, 0.5),
}


@dataclasses.dataclass(frozen=True)
class DeviceParams:
    """How to reach the joystick and what it can do (SPEC §5 ``[device]``).

    The spec keys left at 0 (or ``kind = ""``) come from ``preset``.
    """

    transport: str = param(
        "sim",
        'how the joystick is reached: "sim" (simulated firmware on a virtual CAN bus) | "can" '
        '(python-can) | "serial" (pyserial) | "replay" (a recorded session)',
        choices=("sim", "can", "serial", "replay"),
    )
    interface: str = param("virtual", "python-can interface: virtual, slcan, socketcan, pcan, ...")
    channel: str = param("haptic0", "python-can channel (slcan: the serial port)")
    bitrate: int = param(1000000, "bit/s on the CAN bus", at_least(10000), at_most(8000000))
    can_options: dict = param(
        {}, "extra keyword arguments for can.Bus, passed through", kind="table"
    )
    url: str = param("", "pyserial port or URL (serial transport)")
    baud: int = param(1000000, "serial baud rate; a 1 kHz loop needs >= 460800", at_least(1200))
    node_id: int = param(
        1, "CAN node id of the joystick (frame id = base + node id)", at_least(0), at_most(127)
    )
    watchdog_ms: float = param(
        50.0, "ms, the device idles its motors after this long without a command", positive
    )
    master_watchdog_ms: float = param(
        4.0,
        "ms, the master faults (zero set point, forces off) after this long without device state",
        positive,
    )
    reconnect_s: float = param(0.2, "s, interval between reconnection attempts", positive)
    record: str = param("", "record the device traffic to this .blf or .asc file")
    replay: str = param("", "the .blf or .asc file the replay transport plays back")
    preset: str = param("sim", "device spec preset: " + " | ".join(PRESETS), choices=tuple(PRESETS))
    kind: str = param("", 'override the preset: "admittance" | "impedance" | "dual"',
                      choices=("", *KINDS))
    workspace_radius: float = param(0.0, "m, override the preset (0 = preset)", non_negative)
    max_force: float = param(0.0, "N, override the preset (0 = preset)", non_negative)
    max_stiffness: float = param(
        0.0, "N/m at 1 kHz, override the preset (0 = preset)", non_negative
    )
    max_damping: float = param(0.0, "N s/m, override the preset (0 = preset)", non_negative)
    physical_damping: float = param(0.0, "N s/m, override the preset (0 = preset)", non_negative)

    @property
    def spec(self) -> DeviceSpec:
        """The device spec: the preset with the overrides applied."""
        base = PRESETS[self.preset]
        return DeviceSpec(
            kind=self.kind or base.kind,
            workspace_radius_m=self.workspace_radius or base.workspace_radius_m,
            max_force_n=self.max_force or base.max_force_n,
            max_stiffness_npm=self.max_stiffness or base.max_stiffness_npm,
            max_damping_nspm=self.max_damping or base.max_damping_nspm,
            physical_damping_nspm=self.physical_damping or base.physical_damping_nspm,
        )
