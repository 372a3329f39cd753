"""The ``[device]`` config section and the reference device presets (SPEC §2, §5, §7)."""

from __future__ import annotations

import dataclasses

from ebsm.params import ParamError, at_least, at_most, non_negative, param, positive

KINDS = ("admittance", "impedance", "dual")
PROTOCOLS = ("ours", "odrive", "moteus")
LINKAGES = ("direct", "delta")
DELTA_PRESETS = ("falcon-like", "omega-like")
ODRIVE_FIRMWARES = ("0.6", "0.5")
FORCE_SENSORS = ("", "netft")
NETFT_CALIBRATIONS = ("config", "box")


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
    protocol: str = param(
        "ours",
        'what the joystick speaks: "ours" (docs/wire.md) | "odrive" (three ODrive axes, '
        'CANSimple) | "moteus" (three moteus controllers, CAN-FD); with "odrive" or "moteus" '
        "the spec keys left at 0 are derived from the joints and the linkage (haptic config "
        "check shows them)",
        choices=PROTOCOLS,
    )
    linkage: str = param(
        "direct",
        'joints to handle: "direct" (one joint per axis, x = direct_radius q) | "delta" '
        "(a parallel delta, geometry from delta_geometry)",
        choices=LINKAGES,
    )
    delta_geometry: str = param(
        "falcon-like", "delta geometry preset (kinematics.delta.PRESETS, sources there): "
        + " | ".join(DELTA_PRESETS), choices=DELTA_PRESETS)
    delta_overrides: dict = param(
        {}, "explicit delta geometry: fields of kinematics.delta.DeltaGeometry replacing the "
        "preset's (base_radius_m, platform_radius_m, arm_m, forearm_m, joint_limits_rad as three "
        "[low, high], centre_m, axis, arm0_deg, platform_mass_kg, arm_mass_kg, arm_com_m, "
        "arm_inertia_kgm2, forearm_mass_kg), e.g. {arm_m = 0.065}", kind="table")
    gravity_compensation: bool = param(
        False, "add the joint torques that hold the linkage's masses against gravity to every "
        "command (the linkage's masses; the derived peak force is what is left)")
    direct_radius: float = param(
        0.015, "m per rad of joint: the capstan radius of a direct linkage", positive)
    joint_limit: float = param(
        5.0, "rad, each joint's travel either side of its calibrated zero (direct)", positive)
    direct_moving_mass: float = param(
        0.15, "kg, what moves with all three axes of a direct linkage (handle and stages)",
        non_negative)
    joint_ids: list = param([0, 1, 2], "CAN node id of each joint's controller", kind="joints")
    joint_signs: list = param(
        [1, 1, 1], "direction of each motor: +1, or -1 when a positive motor turn is a negative "
        "joint turn", kind="joints")
    gear_ratio: float = param(1.0, "motor turns per joint turn", positive)
    torque_constant: float = param(
        0.083, "N m/A of each motor (ODrive's 8.27 / KV)", positive)
    motor_torque_limit: float = param(
        0.18, "N m at the motor shaft: the torque each motor may give", positive)
    velocity_limit: float = param(20.0, "motor turns/s, the controllers' velocity limit",
                                  positive)
    encoder_cpr: int = param(16384, "encoder counts per motor turn", at_least(1))
    joint_damping: float = param(
        0.001125, "N m s/rad at each joint: its viscous friction (measure yours; the derived "
        "physical damping and the simulated joints use it)", non_negative)
    rotor_inertia: float = param(
        1.0e-5, "kg m^2 of each rotor at the motor (the simulated joints, the derived damping)",
        positive)
    joint_friction: float = param(
        0.0, "N m at each joint: its Coulomb friction (the simulated joints)", non_negative)
    calibration: str = param(
        "", "the joint offsets file (JSON {\"offsets_rad\": [3 numbers]}); empty: zero offsets")
    joint_rearm_s: float = param(
        0.5, "s, interval between attempts to re-arm a joint that is idle or in error",
        positive)
    odrive_firmware: str = param('0.6', 'the ODrive firmware: "0.6" (0.6.x) | "0.5" (0.5.x)',
                                 choices=ODRIVE_FIRMWARES)
    odrive_heartbeat_ms: float = param(
        5.0, "ms, the axes' heartbeat period (ODrive's heartbeat_msg_rate_ms / "
        "heartbeat_rate_ms): a motor error is seen within it, a lost heartbeat within 1.5 "
        "periods", positive)
    odrive_encoder_ms: float = param(
        1.0, "ms, the axes' cyclic Get_Encoder_Estimates period (encoder_msg_rate_ms / "
        "encoder_rate_ms; one loop tick); 0 = ask by RTR every tick", non_negative)
    odrive_torque_ms: float = param(
        50.0, "ms, the axes' cyclic torque report (0.6 Get_Torques, 0.5 Get_Iq); 0 = none",
        non_negative)
    odrive_pos_gain: float = param(20.0, "(turns/s)/turn, the axes' position gain (admittance)",
                                   positive)
    odrive_vel_gain: float = param(0.05, "N m/(turns/s), the axes' velocity gain (admittance)",
                                   positive)
    moteus_source_id: int = param(
        0, "our CAN source id on the moteus bus (replies are addressed to it; not a joint's id)",
        at_least(0), at_most(126))
    moteus_can_prefix: int = param(
        0, "the controllers' can_prefix (13 bits of the extended CAN id)", at_least(0),
        at_most(8191))
    moteus_stale_ms: float = param(
        5.0, "ms without a reply before a moteus controller counts as silent", positive)
    moteus_data_bitrate: int = param(
        5000000, "bit/s of the CAN-FD data phase (moteus's default 5 Mbit/s; [device] bitrate is "
        "the arbitration phase's, 1 Mbit/s)", at_least(1000000), at_most(8000000))
    moteus_kp: float = param(
        4.0, "N m per revolution: the controllers' servo.pid_position.kp (set with moteus_tool; "
        "the admittance's position mode and the simulated controllers use it)", positive)
    moteus_kd: float = param(
        0.2, "N m per rev/s: the controllers' servo.pid_position.kd", non_negative)
    force_sensor: str = param(
        "", 'the force/torque sensor at the handle: "" (none) | "netft" (ATI Net F/T over RDT); '
        "with one the device can render admittance (its joints in position mode)",
        choices=FORCE_SENSORS)
    netft_address: str = param("192.168.1.1", "the Net F/T box's IP address")
    netft_port: int = param(49152, "its RDT port (UDP)", at_least(1), at_most(65535))
    netft_http_port: int = param(80, "its web server's port (netftapi2.xml)", at_least(1),
                                 at_most(65535))
    netft_calibration: str = param(
        "config", 'where counts per unit come from: "config" (netft_counts_per_force and '
        '_per_torque) | "box" (cfgcpf, cfgcpt and the units of the box\'s netftapi2.xml, read '
        "when the device opens)", choices=NETFT_CALIBRATIONS)
    netft_counts_per_force: float = param(
        1000000.0, "counts per N (the box's cfgcpf in its configuration's force unit)", positive)
    netft_counts_per_torque: float = param(
        1000000.0, "counts per N m (the box's cfgcpt)", positive)
    netft_rotation_rpy_deg: list = param(
        [0.0, 0.0, 0.0], "deg: the sensor frame's roll, pitch and yaw in the handle frame "
        "(z-y-x)", kind="xyz")
    netft_offset: list = param([0.0, 0.0, 0.0], "m: the sensor's origin in the handle frame",
                               kind="xyz")
    netft_force_range: list = param(
        [0.0, 0.0, 0.0], "N: the calibrated range of Fx, Fy, Fz (0: not checked); a reading at "
        "it is saturated", kind="xyz")
    netft_torque_range: list = param(
        [0.0, 0.0, 0.0], "N m: the calibrated range of Tx, Ty, Tz (0: not checked)", kind="xyz")
    netft_silence_ms: float = param(
        5.0, "ms without a record before the sensor counts as silent", positive)
    netft_restart_s: float = param(
        0.5, "s between start requests while the sensor is silent", positive)
    netft_bias_on_open: bool = param(True, "take the load when the device opens as zero")
    netft_http_timeout_s: float = param(
        2.0, "s to wait for netftapi2.xml when the device opens", positive)

    def __post_init__(self) -> None:
        ids = self.joint_ids
        if any(float(i) != int(i) or i < 0 for i in ids) or len(set(ids)) != len(ids):
            raise ParamError("joint_ids", f"must be distinct whole numbers >= 0, got {ids}")
        if any(s not in (1.0, -1.0) for s in self.joint_signs):
            raise ParamError("joint_signs", f"must each be 1 or -1, got {self.joint_signs}")
        if self.protocol == "moteus" and not all(1 <= i <= 126 for i in ids):
            raise ParamError("joint_ids", f"must be moteus CAN ids 1-126 with protocol = "
                             f'"moteus", got {[int(i) for i in ids]}')
        if self.protocol == "moteus" and self.moteus_source_id in {int(i) for i in ids}:
            raise ParamError("moteus_source_id", f"must be no joint's id ({ids}), got "
                             f"{self.moteus_source_id}")
        if any(v < 0 for v in (*self.netft_force_range, *self.netft_torque_range)):
            raise ParamError("netft_force_range", "and netft_torque_range must be >= 0, got "
                             f"{self.netft_force_range} and {self.netft_torque_range}")
        if self.linkage == "delta" or self.delta_overrides:
            from firmware_iface.joint_config import delta_geometry

            try:
                delta_geometry(self.delta_geometry, self.delta_overrides)
            except (TypeError, ValueError) as exc:
                raise ParamError("delta_overrides", str(exc)) from None

    @property
    def joint_protocol(self) -> bool:
        """True when the device is joint controllers and a linkage (not our protocol)."""
        return self.protocol != "ours"

    @property
    def spec(self) -> DeviceSpec:
        """The device spec: the preset, or for joint controllers the one derived from them
        and the linkage, with the overrides applied."""
        if self.joint_protocol:
            from firmware_iface.joint_config import derived_spec

            base = derived_spec(self)
        else:
            base = PRESETS[self.preset]
        return DeviceSpec(
            kind=self.kind or base.kind,
            workspace_radius_m=self.workspace_radius or base.workspace_radius_m,
            max_force_n=self.max_force or base.max_force_n,
            max_stiffness_npm=self.max_stiffness or base.max_stiffness_npm,
            max_damping_nspm=self.max_damping or base.max_damping_nspm,
            physical_damping_nspm=self.physical_damping or base.physical_damping_nspm,
        )
