"""The one config schema (SPEC §5): TOML files for the app and for scenarios.

The schema is derived from the parameter dataclasses (``ebsm.params``, ``haptic.params``,
``sim_device.params``): each section is one dataclass, each key one field made with
``ebsm.params.param``. Validation errors are one line naming the file, section, key and reason.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any

from ebsm.params import EbsmParams, ParamError, from_table
from firmware_iface.params import DeviceParams
from firmware_iface.zenoh_session import LinkParams
from haptic.params import FoxgloveParams, HapticParams
from onboard.params import MavlinkParams, OnboardParams
from onboard.ros2_params import Ros2Params
from sim_device.params import (
    FaultParams,
    JoystickParams,
    OperatorParams,
    ScannerParams,
    ScenarioParams,
    VehicleParams,
)
from sim_device.world import World, world_from_dicts

SECTIONS: dict[str, type] = {
    "ebsm": EbsmParams,
    "haptic": HapticParams,
    "device": DeviceParams,
    "faults": FaultParams,
    "joystick": JoystickParams,
    "link": LinkParams,
    "scanner": ScannerParams,
    "vehicle": VehicleParams,
    "onboard": OnboardParams,
    "mavlink": MavlinkParams,
    "ros2": Ros2Params,
    "operator": OperatorParams,
    "foxglove": FoxgloveParams,
}
SECTION_DOCS: dict[str, str] = {
    "ebsm": "the method: energies, bounds and unknown bearings (SPEC §2)",
    "haptic": "rendering the E-DKB on the joystick",
    "device": "the joystick: transport, node id, watchdogs, spec (preset or overrides)",
    "faults": "faults injected on the simulated joystick's wire (haptic sim, device emulate)",
    "joystick": "mechanics and sensors of the simulated joystick",
    "link": "the vehicle link over zenoh: endpoints, keys, rates, TLS",
    "scanner": "the simulated range sensor",
    "onboard": "the onboard node on the vehicle (haptic vehicle, vehicle-sim): adapters and guard",
    "mavlink": "the MAVLink autopilot of the onboard node (PX4, ArduPilot)",
    "ros2": "the ROS 2 robot of the onboard node, through rmw_zenoh's wire (LaserScan in, "
            "Twist out)",
    "vehicle": "the simulated vehicle (scenarios)",
    "operator": "the scripted pilot (scenarios): exactly one of v_ref, hand_force, hand_target",
    "foxglove": "the live view in Foxglove (--foxglove): the SDK's WebSocket server",
    "world": "obstacles (scenarios): [[world.obstacles]] tables, see examples/scenarios",
}
OPERATOR_SCRIPTS = ("v_ref", "hand_force", "hand_target")


class ConfigError(ValueError):
    """A config or scenario problem, as one line: ``file: [section] key reason``."""


@dataclasses.dataclass(frozen=True)
class Config:
    """A validated config (and scenario, when it has one)."""

    source: str
    scenario: ScenarioParams
    ebsm: EbsmParams
    haptic: HapticParams
    device: DeviceParams
    faults: FaultParams
    joystick: JoystickParams
    link: LinkParams
    scanner: ScannerParams
    vehicle: VehicleParams
    onboard: OnboardParams
    mavlink: MavlinkParams
    ros2: Ros2Params
    operator: OperatorParams
    world: World
    has_scenario: bool
    foxglove: FoxgloveParams

    @property
    def device_params(self) -> DeviceParams:
        """``[device]`` as used: a simulated joystick of our protocol is a dual one (either
        rendering mode, switchable from the console) unless ``[device] kind`` says otherwise."""
        d = self.device
        if d.transport == "sim" and not d.kind and not d.joint_protocol:
            return dataclasses.replace(d, kind="dual")
        return d


def _where(source: str, section: str | None, key: str) -> str:
    return f"{source}: [{section}] {key}" if section else f"{source}: {key}"


def _section(cls: type, table: dict, source: str, section: str | None, dims: int) -> Any:
    """An instance of parameter dataclass ``cls`` from a TOML table, validated."""
    try:
        return from_table(cls, table, dims)
    except ParamError as exc:
        raise ConfigError(f"{_where(source, section, exc.key)} {exc.reason}") from None


def _world(table: dict, source: str, dims: int) -> World:
    """The scene of ``[world]``: its ``[[world.obstacles]]`` tables."""
    for key in table:
        if key != "obstacles":
            raise ConfigError(f"{source}: [world] {key} is not a known key (known: obstacles)")
    obstacles = table.get("obstacles", [])
    if not isinstance(obstacles, list) or not all(isinstance(o, dict) for o in obstacles):
        raise ConfigError(f"{source}: [world] obstacles must be [[world.obstacles]] tables")
    try:
        return world_from_dicts(obstacles, dims)
    except ValueError as exc:
        raise ConfigError(f"{source}: [world] {exc}") from None


def _cross_section_problem(sections: dict[str, Any]) -> str | None:
    """What the sections break together (each is valid alone), as ``[section] key reason``."""
    operator = sections["operator"]
    given = [k for k in OPERATOR_SCRIPTS if getattr(operator, k) is not None]
    if len(given) > 1:
        return (f"[operator] give exactly one of v_ref, hand_force, hand_target, got "
                f"{', '.join(given)}")
    ebsm = sections["ebsm"]
    if ebsm.max_retreat_speed > ebsm.v_max:
        return (f"[ebsm] max_retreat_speed must be <= v_max ({ebsm.v_max:g}), got "
                f"{ebsm.max_retreat_speed:g}")
    scanner = sections["scanner"]
    if scanner.range_min >= scanner.range_max:
        return (f"[scanner] range_min must be < range_max, got {scanner.range_min:g} >= "
                f"{scanner.range_max:g}")
    if scanner.rows > 1 and scanner.fov_el_deg <= 0.0:
        return f"[scanner] rows > 1 needs fov_el_deg > 0, got {scanner.fov_el_deg:g}"
    return sections["onboard"].pairing_problem()


def parse(data: dict, source: str = "<config>") -> Config:
    """A validated :class:`Config` from a decoded TOML document."""
    top = {k: v for k, v in data.items() if not isinstance(v, dict)}
    tables = {k: v for k, v in data.items() if isinstance(v, dict)}
    known = set(SECTIONS) | {"world"}
    for name in tables:
        if name not in known:
            raise ConfigError(
                f"{source}: [{name}] is not a known section (known: {', '.join(sorted(known))})"
            )
    raw_dims = top.get("dims", 2)
    dims = raw_dims if raw_dims in (2, 3) and not isinstance(raw_dims, bool) else 2
    scenario = _section(ScenarioParams, top, source, None, dims)
    sections = {
        name: _section(cls, tables.get(name, {}), source, name, dims)
        for name, cls in SECTIONS.items()
    }
    world = _world(tables.get("world", {}), source, dims)
    problem = _cross_section_problem(sections)
    if problem:
        raise ConfigError(f"{source}: {problem}")
    ebsm, scanner, operator = sections["ebsm"], sections["scanner"], sections["operator"]
    has_scenario = bool(set(tables) & {"world", "vehicle", "operator"}) or "duration" in top
    return Config(
        source,
        scenario,
        ebsm,
        sections["haptic"],
        sections["device"],
        sections["faults"],
        sections["joystick"],
        sections["link"],
        scanner,
        sections["vehicle"],
        sections["onboard"],
        sections["mavlink"],
        sections["ros2"],
        operator,
        world,
        has_scenario,
        sections["foxglove"],
    )


def load(path: str | Path) -> Config:
    """Read and validate a TOML config or scenario file."""
    return _parsed(_read(path), str(path))


def _read(path: str | Path) -> dict:
    """The TOML tables of a file; its one-line error when it cannot be read or parsed."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: cannot read: not UTF-8 text") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: invalid TOML: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{p}: invalid TOML: nested too deeply") from None


def _parsed(data: dict, source: str) -> Config:
    """:func:`parse`, with a value no check foresaw (an integer too large for a float, ...)
    still the file's one-line error, never a traceback."""
    try:
        return parse(data, source)
    except ConfigError:
        raise
    except (ArithmeticError, RecursionError, ValueError, TypeError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ConfigError(f"{source}: invalid value: {reason}") from None


def _merge(base: dict, top: dict) -> dict:
    """``top`` over ``base``, tables merged key by key."""
    out = dict(base)
    for k, v in top.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_all(paths: list[str | Path]) -> Config:
    """A config from several files (a config and a scenario), later files overriding earlier
    ones table by table. Each file is validated as it is merged over the ones before it (its
    own syntax first, then its values where they meet theirs: a file that gives a 3-D
    ``[vehicle] origin`` over a scenario of ``dims = 3`` is valid, alone it would not be), so
    an error names the file that brought it."""
    if not paths:
        return defaults()
    merged: dict = {}
    for path in paths:
        data = _read(path)
        merged = _merge(merged, data)
        cfg = _parsed(merged, str(path))
    return cfg if len(paths) == 1 else parse(merged, " + ".join(str(p) for p in paths))


def defaults() -> Config:
    """The config with every default."""
    return parse({}, "<defaults>")


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return str(value)


def render_defaults() -> str:
    """Every section and key with its default and comment, as TOML (``haptic config show``)."""
    lines = [
        "# ebsm-haptics configuration: every key with its default.",
        "# Scenario files use the same schema plus the top-level keys below, [vehicle],",
        "# [operator] and [[world.obstacles]].",
        "",
    ]

    def emit(cls: type, header: str | None) -> None:
        if header:
            lines.append(f"[{header}]  # {SECTION_DOCS[header]}")
        for f in dataclasses.fields(cls):
            default = f.default if f.default_factory is dataclasses.MISSING else f.default_factory()
            doc = f.metadata["doc"]
            if default is None:
                lines.append(f"# {f.name} = ...  # {doc}")
            else:
                lines.append(f"{f.name} = {_toml_value(default)}  # {doc}")
        lines.append("")

    emit(ScenarioParams, None)
    for name, cls in SECTIONS.items():
        emit(cls, name)
    lines += [
        f"# [[world.obstacles]]  # {SECTION_DOCS['world']}",
        '# kind = "point" | "sphere" | "segment" | "box"; position, radius, start, end,',
        "# min, max, velocity (m/s), move_after (s)",
    ]
    return "\n".join(lines) + "\n"
