"""Tests of haptic.config: the one TOML schema (SPEC §5) and its one-line errors (SPEC §4).

The per-key cases are generated from ``dataclasses.fields`` of the section classes, so a key
added to a parameter dataclass is covered here without editing this file.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest
from crafted import CONFIG_ROWS
from hypothesis import given, settings
from hypothesis import strategies as st

from ebsm.params import non_negative, positive
from haptic import config
from haptic.config import (
    OPERATOR_SCRIPTS,
    SECTIONS,
    ConfigError,
    defaults,
    load,
    load_all,
    parse,
)
from sim_device.params import ScenarioParams

SRC = "x.toml"

# (section, class); section None is the top level of a scenario file.
ALL_SECTIONS: list[tuple[str | None, type]] = [(None, ScenarioParams), *SECTIONS.items()]
ALL_FIELDS: list[tuple[str | None, dataclasses.Field]] = [
    (section, f) for section, cls in ALL_SECTIONS for f in dataclasses.fields(cls)
]

# Values of the wrong type for each kind of key (ebsm.params.param).
WRONG_TYPE: dict[str, list[Any]] = {
    "float": ["fast", True, [1.0]],
    "auto_float": ["fast", True, [1.0], "Auto"],
    "int": [1.5, "3", True],
    "str": [1, True, ["a"]],
    "bool": ["yes", 1],
    "vector": ["x", 1.0, [1.0, "a"]],
    "joints": ["x", 1.0, [1.0, "a", 2.0], [1.0, 2.0]],
    "xyz": ["x", 1.0, [1.0, "a", 2.0], [1.0, 2.0]],
    "rows": ["x", [], [1.0, 2.0], [[0.0, "a", 1.0]]],
    "strings": [1, "a", [1]],
    "endpoints": [1, True, [1], ["tcp/127.0.0.1:7447", 2], {"a": "b"}],
    "table": ["x", 1],
}


def _id(section: str | None, f: dataclasses.Field) -> str:
    return f"{section or 'top'}.{f.name}"


def _where(section: str | None, key: str, source: str = SRC) -> str:
    return f"{source}: [{section}] {key}" if section else f"{source}: {key}"


def _doc(section: str | None, key: str, value: Any, **top: Any) -> dict:
    """A decoded TOML document setting one key."""
    data: dict[str, Any] = dict(top)
    if section is None:
        data[key] = value
    else:
        data[section] = {key: value}
    return data


def _error(data: dict, source: str = SRC) -> str:
    """The message of the ConfigError ``parse`` raises; checks it is one line."""
    with pytest.raises(ConfigError) as info:
        parse(data, source)
    msg = str(info.value)
    assert "\n" not in msg and "\r" not in msg, msg
    assert "Traceback" not in msg
    assert msg.startswith(f"{source}: "), msg
    return msg


def _default(f: dataclasses.Field) -> Any:
    return f.default if f.default_factory is dataclasses.MISSING else f.default_factory()


def _fields(kind: str | None = None, check: Any = None) -> list:
    out = []
    for section, f in ALL_FIELDS:
        if kind is not None and f.metadata["kind"] != kind:
            continue
        if check is not None and check not in f.metadata["checks"]:
            continue
        out.append(pytest.param(section, f, id=_id(section, f)))
    return out


def _section_of(cfg: config.Config, section: str | None) -> Any:
    return cfg.scenario if section is None else getattr(cfg, section)


# --- defaults and `config show` -------------------------------------------------------------


def test_every_field_declares_a_known_kind_and_a_doc() -> None:
    for section, f in ALL_FIELDS:
        assert f.metadata["kind"] in WRONG_TYPE, _id(section, f)
        assert f.metadata["doc"].strip(), _id(section, f)


def test_defaults_parse() -> None:
    cfg = defaults()
    assert cfg == parse({}, "<defaults>")
    assert not cfg.has_scenario
    assert cfg.world.obstacles == ()
    for section, f in ALL_FIELDS:
        value = getattr(_section_of(cfg, section), f.name)
        default = _default(f)
        if f.metadata["kind"] == "vector":
            dims = cfg.scenario.dims
            assert value == [float(v) for v in default[:dims]], _id(section, f)
        else:
            assert value == default, _id(section, f)


def test_default_vectors_follow_dims() -> None:
    assert defaults().vehicle.position == [0.0, 0.0]
    cfg = parse({"dims": 3})
    assert cfg.vehicle.position == [0.0, 0.0, 0.0]
    assert cfg.vehicle.velocity == [0.0, 0.0, 0.0]


def _rendered_sections(text: str) -> dict[str | None, list[str]]:
    """Lines of ``render_defaults()`` grouped by their ``[section]`` header."""
    out: dict[str | None, list[str]] = {None: []}
    current: str | None = None
    for line in text.splitlines():
        m = re.match(r"^\[(\w+)\]", line)
        if m:
            current = m.group(1)
            out[current] = []
        else:
            out[current].append(line)
    return out


def test_render_defaults_is_valid_toml_with_the_defaults() -> None:
    data = tomllib.loads(config.render_defaults())
    for section, f in ALL_FIELDS:
        table = data if section is None else data[section]
        default = _default(f)
        if default is None:
            assert f.name not in table, _id(section, f)
        else:
            assert table[f.name] == default, _id(section, f)
    assert set(data) == {f.name for f in dataclasses.fields(ScenarioParams)} | set(SECTIONS)


def test_render_defaults_has_a_comment_on_every_key() -> None:
    sections = _rendered_sections(config.render_defaults())
    for section, f in ALL_FIELDS:
        lines = sections[section]
        pattern = re.compile(rf"^(# )?{re.escape(f.name)} = (.+?)  # (.+)$")
        hits = [m for m in map(pattern.match, lines) if m]
        assert len(hits) == 1, (_id(section, f), lines)
        assert hits[0].group(3) == f.metadata["doc"]
    for section in SECTIONS:
        assert re.search(rf"^\[{section}\]  # \S", config.render_defaults(), re.M), section


def test_render_defaults_parses_back_to_the_defaults() -> None:
    cfg = parse(tomllib.loads(config.render_defaults()), "<defaults>")
    assert dataclasses.replace(cfg, has_scenario=False) == defaults()


def test_explicit_defaults_are_accepted() -> None:
    data: dict[str, Any] = {}
    for section, f in ALL_FIELDS:
        default = _default(f)
        if default is None:
            continue
        if f.metadata["kind"] == "vector":
            default = default[:2]
        table = data if section is None else data.setdefault(section, {})
        table[f.name] = default
    assert dataclasses.replace(parse(data, "<defaults>"), has_scenario=False) == defaults()


@pytest.mark.parametrize(
    ("section", "f"),
    [p for p in _fields("float") if _default(p.values[1]) == int(_default(p.values[1]))],
)
def test_float_keys_accept_integers(section: str | None, f: dataclasses.Field) -> None:
    default = _default(f)
    value = getattr(_section_of(parse(_doc(section, f.name, int(default))), section), f.name)
    assert type(value) is float and value == default


# --- wrong types, ranges, choices -----------------------------------------------------------


_WRONG_CASES = [
    pytest.param(section, f, value, id=f"{_id(section, f)}={value!r}")
    for section, f in ALL_FIELDS
    for value in WRONG_TYPE[f.metadata["kind"]]
]


@pytest.mark.parametrize(("section", "f", "value"), _WRONG_CASES)
def test_wrong_type_is_one_line_naming_source_section_and_key(
    section: str | None, f: dataclasses.Field, value: Any
) -> None:
    msg = _error(_doc(section, f.name, value))
    assert msg.startswith(_where(section, f.name) + " "), msg
    assert "must" in msg[len(_where(section, f.name)) :], msg


@pytest.mark.parametrize(("section", "f"), _fields("float"))
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_float_keys_refuse_non_finite(section: str | None, f: dataclasses.Field, value) -> None:
    msg = _error(_doc(section, f.name, value))
    assert msg.startswith(_where(section, f.name) + " must"), msg


def test_positive_and_non_negative_selection_is_not_vacuous() -> None:
    pos = {f.name for _, f in ALL_FIELDS if positive in f.metadata["checks"]}
    nonneg = {f.name for _, f in ALL_FIELDS if non_negative in f.metadata["checks"]}
    assert {"v_max", "d_sf", "mass", "k_s", "stiffness", "duration", "dt", "tau"} <= pos
    assert {"vehicle_radius", "damping", "noise_std", "range_min"} <= nonneg


@pytest.mark.parametrize(("section", "f"), _fields(check=positive))
@pytest.mark.parametrize("value", [-1.0, 0.0, -1e-9])
def test_positive_keys_refuse_negative_and_zero(
    section: str | None, f: dataclasses.Field, value: float
) -> None:
    if f.metadata["kind"] == "int":
        value = int(value)
    coerced = float(value) if f.metadata["kind"] == "float" else value
    msg = _error(_doc(section, f.name, value))
    assert msg == f"{_where(section, f.name)} must be > 0, got {coerced!r}"


@pytest.mark.parametrize(("section", "f"), _fields(check=non_negative))
def test_non_negative_keys_refuse_negative(section: str | None, f: dataclasses.Field) -> None:
    msg = _error(_doc(section, f.name, -1.0))
    assert msg == f"{_where(section, f.name)} must be >= 0, got -1.0"


def test_the_spec_example_message() -> None:
    assert _error({"haptic": {"k_s": -1.0}}) == "x.toml: [haptic] k_s must be > 0, got -1.0"


_CANDIDATES = {
    "float": [-1e9, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0, 5.0, 181.0, 361.0, 1e9],
    "auto_float": ["auto", -1.0, 0.0, 0.5, 5.0, 6.0, 1e9],
    "int": [-5, -1, 0, 1, 2, 3, 4, 10**6],
    "str": ["", "two words", "a/*", "a//b", "nonsense-endpoint"],
    "endpoints": ["", "nonsense-endpoint", "tcp/127.0.0.1:7447, udp"],
}


@pytest.mark.parametrize(
    ("section", "f"),
    [p for p in _fields() if p.values[1].metadata["checks"]],
)
def test_every_declared_check_is_enforced_with_its_reason(
    section: str | None, f: dataclasses.Field
) -> None:
    kind = f.metadata["kind"]
    refused = 0
    for value in _CANDIDATES.get(kind, []):
        reasons = [r for check in f.metadata["checks"] if (r := check(value))]
        if reasons:
            refused += 1
            assert _error(_doc(section, f.name, value)) == f"{_where(section, f.name)} {reasons[0]}"
    assert refused, f"no candidate violates the checks of {_id(section, f)}"


@pytest.mark.parametrize(
    ("section", "key", "value", "reason"),
    [
        ("scanner", "fov_deg", 361.0, "must be <= 360, got 361.0"),
        ("scanner", "fov_el_deg", 181.0, "must be <= 180, got 181.0"),
        ("scanner", "beams", 0, "must be >= 1, got 0"),
        ("scanner", "rows", 0, "must be >= 1, got 0"),
        ("scanner", "seed", -1, "must be >= 0, got -1"),
        ("scanner", "bins", -1, "must be >= 0, got -1"),
        (None, "dt", 2.0, "must be <= 1, got 2.0"),
        (None, "dims", 4, "must be <= 3, got 4"),
        (None, "dims", 1, "must be >= 2, got 1"),
        (None, "dims", 2.0, "must be an integer, got 2.0"),
    ],
)
def test_range_checks(section: str | None, key: str, value: Any, reason: str) -> None:
    assert _error(_doc(section, key, value)) == f"{_where(section, key)} {reason}"


_CHOICE_FIELDS = [p for p in _fields("str") if p.values[1].metadata.get("choices")]


def test_choice_keys_are_the_documented_ones() -> None:
    names = {(p.values[0], p.values[1].name) for p in _CHOICE_FIELDS}
    assert {("ebsm", "shape"), ("ebsm", "unknown"), ("haptic", "mode")} <= names
    assert ("vehicle", "tracking") in names


@pytest.mark.parametrize(("section", "f"), _CHOICE_FIELDS)
def test_out_of_range_choice_is_refused(section: str | None, f: dataclasses.Field) -> None:
    msg = _error(_doc(section, f.name, "square"))
    assert msg.startswith(f"{_where(section, f.name)} must be one of "), msg
    assert msg.endswith("got 'square'"), msg
    for choice in f.metadata["choices"]:
        assert f'"{choice}"' in msg
    for choice in f.metadata["choices"]:
        doc = _doc(section, f.name, choice)
        if (section, f.name) == ("onboard", "sensor") and choice:
            doc["onboard"]["autopilot"] = choice  # a sensor adapter comes with its autopilot's
        if (section, f.name, choice) == ("device", "protocol", "moteus"):
            doc["device"]["joint_ids"] = [1, 2, 3]  # moteus ids are 1-126
        cfg = parse(doc)
        assert getattr(_section_of(cfg, section), f.name) == choice


_ENDPOINT_FIELDS = _fields("endpoints")
TWO_ENDPOINTS = ["tcp/127.0.0.1:7447", "udp/127.0.0.1:7448"]


def test_endpoint_keys_are_the_link_and_ros2_ones() -> None:
    names = {(p.values[0], p.values[1].name) for p in _ENDPOINT_FIELDS}
    assert names == {("link", "listen"), ("link", "connect"), ("ros2", "listen"),
                     ("ros2", "connect")}


@pytest.mark.parametrize(("section", "f"), _ENDPOINT_FIELDS)
@pytest.mark.parametrize("value", [TWO_ENDPOINTS, TWO_ENDPOINTS[:1]])
def test_endpoint_keys_take_an_array_as_the_comma_separated_string(
    section: str, f: dataclasses.Field, value: list[str]
) -> None:
    from_array = getattr(_section_of(parse(_doc(section, f.name, value)), section), f.name)
    text = ",".join(value)
    assert from_array == text
    assert getattr(_section_of(parse(_doc(section, f.name, text)), section), f.name) == text


def test_endpoint_arrays_from_toml() -> None:
    cfg = parse(tomllib.loads('[link]\nlisten = ["tcp/0.0.0.0:7447", "udp/0.0.0.0:7447"]\n'
                              'connect = []\n[ros2]\nconnect = ["tcp/10.0.0.1:7447"]\n'))
    assert cfg.link.listen == "tcp/0.0.0.0:7447,udp/0.0.0.0:7447"
    assert cfg.link.connect == ""
    assert cfg.ros2.connect == "tcp/10.0.0.1:7447"


@pytest.mark.parametrize(("section", "key"), [("link", "listen"), ("link", "connect"),
                                              ("ros2", "listen")])
def test_an_empty_endpoint_array_is_the_empty_string(section: str, key: str) -> None:
    cfg = parse({section: {key: []}})
    assert getattr(getattr(cfg, section), key) == ""
    assert cfg == parse({section: {key: ""}})


def test_an_endpoint_array_with_a_non_string_is_one_line() -> None:
    msg = _error({"link": {"listen": ["tcp/0.0.0.0:7447", 7447]}})
    assert msg == ("x.toml: [link] listen must be a string or a list of strings, got "
                   "['tcp/0.0.0.0:7447', 7447]")


def test_a_bad_endpoint_in_an_array_is_refused_like_in_a_string() -> None:
    msg = _error({"ros2": {"connect": ["tcp/127.0.0.1:7447", "nonsense"]}})
    assert msg == _error({"ros2": {"connect": "tcp/127.0.0.1:7447,nonsense"}})
    assert msg.startswith("x.toml: [ros2] connect must be comma-separated endpoints"), msg


PAIRS = {
    ("sim", ""): None, ("sim", "sim"): None,
    ("sim", "mavlink"): 'sensor = "mavlink" cannot feed autopilot = "sim"',
    ("sim", "ros2"): 'sensor = "ros2" cannot feed autopilot = "sim"',
    ("mavlink", ""): None, ("mavlink", "mavlink"): None, ("mavlink", "ros2"): None,
    ("mavlink", "sim"): None,
    ("ros2", ""): None, ("ros2", "ros2"): None,
    ("ros2", "mavlink"): 'sensor = "mavlink" needs autopilot = "mavlink", got "ros2"',
    ("ros2", "sim"): 'sensor = "sim" needs autopilot = "sim" or "mavlink", got "ros2"',
}
"""Every [onboard] pair: None where it works, else the start of its refusal's reason."""


@pytest.mark.parametrize(("autopilot", "sensor"), sorted(PAIRS))
def test_only_the_sensor_and_autopilot_pairs_that_cannot_work_are_refused(
        autopilot: str, sensor: str) -> None:
    """Any sensor goes with any autopilot that can place it (SPEC §9); each pair the check
    lets through also builds its node's adapters (a rule must not hide a feature)."""
    from haptic.vehicle import onboard_node

    table = {"onboard": {"autopilot": autopilot, "sensor": sensor}}
    reason = PAIRS[(autopilot, sensor)]
    if reason is not None:
        msg = _error(table)
        assert msg.startswith(f"x.toml: [onboard] {reason}"), msg
        assert ": " in msg.split(reason, 1)[1], "the refusal says why"
        return
    node = onboard_node(parse(table, "x.toml"))
    kinds = {"sim": ("SimVehicle", "PlacedScanner"), "mavlink": ("MavlinkVehicle",),
             "ros2": ("Ros2Vehicle",)}
    assert type(node.autopilot).__name__ in kinds[autopilot]
    assert type(node.sensor).__name__ in kinds[sensor or autopilot]
    assert (node.sensor is node.autopilot) == (sensor in ("", autopilot))


def test_shape_square_message() -> None:
    assert (
        _error({"ebsm": {"shape": "square"}})
        == 'x.toml: [ebsm] shape must be one of "halfspace" | "radial", got \'square\''
    )


# --- unknown keys and sections --------------------------------------------------------------


@pytest.mark.parametrize("section", [s for s, _ in ALL_SECTIONS], ids=lambda s: s or "top")
@pytest.mark.parametrize("key", ["no_such_key", "K_S", "vmax"])
def test_unknown_key_is_refused(section: str | None, key: str) -> None:
    msg = _error(_doc(section, key, 1.0))
    assert msg.startswith(f"{_where(section, key)} is not a known key"), msg


@pytest.mark.parametrize("name", ["ebsmm", "Haptic", "scanners", "obstacles"])
def test_unknown_section_is_refused(name: str) -> None:
    msg = _error({name: {"k": 1}})
    assert msg.startswith(f"{SRC}: [{name}] is not a known section"), msg


def test_unknown_world_key_is_refused() -> None:
    msg = _error({"world": {"walls": []}})
    assert msg.startswith(f"{SRC}: [world] walls is not a known key"), msg


# --- vectors and operator rows --------------------------------------------------------------


@pytest.mark.parametrize(("section", "f"), _fields("vector"))
@pytest.mark.parametrize("dims", [2, 3])
def test_vector_length_must_match_dims(section: str, f: dataclasses.Field, dims: int) -> None:
    for n in (dims - 1, dims + 1, 0):
        msg = _error(_doc(section, f.name, [1.0] * n, dims=dims))
        assert msg == (
            f"{_where(section, f.name)} must have {dims} components (dims = {dims}), got {n}"
        )
    cfg = parse(_doc(section, f.name, list(range(1, dims + 1)), dims=dims))
    value = getattr(_section_of(cfg, section), f.name)
    assert value == [float(v) for v in range(1, dims + 1)]
    assert all(type(v) is float for v in value)


def test_vehicle_position_wrong_length_messages() -> None:
    assert (
        _error({"vehicle": {"position": [1.0, 2.0, 3.0]}})
        == "x.toml: [vehicle] position must have 2 components (dims = 2), got 3"
    )
    assert (
        _error({"dims": 3, "vehicle": {"position": [1.0, 2.0]}})
        == "x.toml: [vehicle] position must have 3 components (dims = 3), got 2"
    )


@pytest.mark.parametrize(("section", "f"), _fields("rows"))
@pytest.mark.parametrize("dims", [2, 3])
def test_rows_of_the_wrong_length_are_refused(
    section: str, f: dataclasses.Field, dims: int
) -> None:
    where = _where(section, f.name)
    good = [0.0] + [0.1] * dims
    for n in (dims, dims + 2, 1):
        msg = _error(_doc(section, f.name, [good, [1.0] * n], dims=dims))
        assert msg.startswith(f"{where} row 1 must have {dims + 1} numbers"), msg
        assert msg.endswith(f"got {n}"), msg
    cfg = parse(_doc(section, f.name, [good, [2] + [1] * dims], dims=dims))
    assert getattr(cfg.operator, f.name) == [good, [2.0] + [1.0] * dims]


@pytest.mark.parametrize(("section", "f"), _fields("rows"))
def test_rows_times_must_not_decrease_nor_be_negative(section: str, f: dataclasses.Field) -> None:
    where = _where(section, f.name)
    msg = _error(_doc(section, f.name, [[0.0, 1.0, 0.0], [2.0, 1.0, 0.0], [1.0, 0.0, 0.0]]))
    assert msg == f"{where} row 2: times must not decrease, got 1.0 after 2.0"
    msg = _error(_doc(section, f.name, [[-1.0, 1.0, 0.0]]))
    assert msg.startswith(f"{where} row 0: time must be >= 0"), msg
    msg = _error(_doc(section, f.name, [[0.0, math.nan, 0.0]]))
    assert msg.startswith(f"{where} row 0 must be finite"), msg
    # equal times are allowed (a step at one instant)
    parse(_doc(section, f.name, [[1.0, 1.0, 0.0], [1.0, 0.0, 0.0]]))


_time = st.floats(0.0, 100.0, allow_nan=False)
_val = st.floats(-10.0, 10.0, allow_nan=False)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.lists(st.tuples(_time, _val, _val), min_size=1, max_size=8))
def test_v_ref_rows_accepted_iff_times_do_not_decrease(rows: list[tuple[float, ...]]) -> None:
    data = {"operator": {"v_ref": [list(r) for r in rows]}}
    times = [r[0] for r in rows]
    if all(a <= b for a, b in itertools.pairwise(times)):
        assert parse(data).operator.v_ref == [list(r) for r in rows]
    else:
        assert "times must not decrease" in _error(data)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    st.sampled_from([p.values for p in _fields(check=positive)]),
    st.floats(max_value=0.0, allow_nan=False, allow_infinity=False),
)
def test_positive_keys_refuse_any_non_positive_number(pair: tuple, value: float) -> None:
    section, f = pair
    if f.metadata["kind"] == "int":
        value = int(value)
    msg = _error(_doc(section, f.name, value))
    assert msg.startswith(f"{_where(section, f.name)} must be > 0, got "), msg


# --- cross-key rules ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "given",
    [c for n in (2, 3) for c in itertools.combinations(OPERATOR_SCRIPTS, n)],
    ids="+".join,
)
def test_two_operator_scripts_are_refused(given: tuple[str, ...]) -> None:
    msg = _error({"operator": {k: [[0.0, 0.1, 0.0]] for k in given}})
    assert msg == (
        f"{SRC}: [operator] give exactly one of v_ref, hand_force, hand_target, "
        f"got {', '.join(given)}"
    )


@pytest.mark.parametrize("script", OPERATOR_SCRIPTS)
def test_one_operator_script_is_accepted(script: str) -> None:
    op = parse({"operator": {script: [[0.0, 0.1, 0.0]]}}).operator
    for k in OPERATOR_SCRIPTS:
        assert (getattr(op, k) is not None) == (k == script)


def test_max_retreat_speed_above_v_max_is_refused() -> None:
    msg = _error({"ebsm": {"v_max": 0.5, "max_retreat_speed": 0.6}})
    assert msg == f"{SRC}: [ebsm] max_retreat_speed must be <= v_max (0.5), got 0.6"
    assert parse({"ebsm": {"v_max": 0.5, "max_retreat_speed": 0.5}}).ebsm.retreat_cap == 0.5
    assert parse({"ebsm": {"v_max": 1.0, "max_retreat_speed": 0.3}}).ebsm.retreat_cap == 0.3


def test_max_retreat_speed_defaults_to_v_max() -> None:
    ebsm = parse({"ebsm": {"v_max": 0.3}}).ebsm
    assert ebsm.retreat_cap == 0.3


def test_unknown_range_defaults_to_d_sf() -> None:
    assert parse({"ebsm": {"d_sf": 1.2}}).ebsm.unknown_range_m == 1.2


@pytest.mark.parametrize(("lo", "hi"), [(5.0, 5.0), (6.0, 5.0)])
def test_range_min_must_be_below_range_max(lo: float, hi: float) -> None:
    msg = _error({"scanner": {"range_min": lo, "range_max": hi}})
    assert msg == f"{SRC}: [scanner] range_min must be < range_max, got {lo:g} >= {hi:g}"


def test_rows_above_one_need_an_elevation_field_of_view() -> None:
    msg = _error({"scanner": {"rows": 3}})
    assert msg == f"{SRC}: [scanner] rows > 1 needs fov_el_deg > 0, got 0"
    assert parse({"scanner": {"rows": 3, "fov_el_deg": 30.0}}).scanner.rows == 3
    assert parse({"scanner": {"rows": 1, "fov_el_deg": 0.0}}).scanner.rows == 1


# --- world ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("obstacles", "dims", "reason"),
    [
        ([{"kind": "cube", "position": [0, 0]}], 2, "obstacle 0: unknown kind 'cube'"),
        ([{"position": [0, 0]}], 2, "obstacle 0: missing key 'kind'"),
        ([{"kind": "sphere", "position": [0, 0]}], 2, "obstacle 0 (sphere): missing key 'radius'"),
        (
            [{"kind": "sphere", "position": [0, 0], "radius": -1.0}],
            2,
            "obstacle 0 (sphere): radius must be > 0",
        ),
        (
            [{"kind": "point", "position": [0.0, 0.0, 0.0]}],
            2,
            "obstacle 0 (point): position must have 2 components",
        ),
        (
            [{"kind": "point", "position": [0.0, 0.0]}],
            3,
            "obstacle 0 (point): position must have 3 components",
        ),
        (
            [{"kind": "box", "min": [1.0, 1.0], "max": [0.0, 2.0]}],
            2,
            "obstacle 0 (box): min must be <= max",
        ),
        (
            [{"kind": "point", "position": [0, 0], "radius": 1.0}],
            2,
            "obstacle 0 (point): unknown key 'radius'",
        ),
        (
            [{"kind": "point", "position": [0, 0], "move_after": "soon"}],
            2,
            "obstacle 0 (point): move_after must be a finite number",
        ),
        (
            [{"kind": "point", "position": [0, 0]}, {"kind": "segment", "start": [0, 0]}],
            2,
            "obstacle 1 (segment): missing key 'end'",
        ),
    ],
)
def test_world_obstacle_errors_have_the_world_prefix(
    obstacles: list, dims: int, reason: str
) -> None:
    msg = _error({"dims": dims, "world": {"obstacles": obstacles}})
    assert msg.startswith(f"{SRC}: [world] {reason}"), msg


def test_world_obstacles_must_be_tables() -> None:
    msg = _error({"world": {"obstacles": 3}})
    assert msg.startswith(f"{SRC}: [world] obstacles must be"), msg
    msg = _error({"world": {"obstacles": [1, 2]}})
    assert msg.startswith(f"{SRC}: [world] obstacles must be"), msg


def test_a_world_makes_a_scenario() -> None:
    cfg = parse({"world": {"obstacles": [{"kind": "point", "position": [1, 2]}]}})
    assert cfg.has_scenario
    assert len(cfg.world.obstacles) == 1
    assert parse({"duration": 3.0}).has_scenario
    assert not parse({"ebsm": {"d_sf": 1.0}}).has_scenario


# --- files ----------------------------------------------------------------------------------


def _load_error(path: Path) -> str:
    with pytest.raises(ConfigError) as info:
        load(path)
    msg = str(info.value)
    assert "\n" not in msg, msg
    assert msg.startswith(f"{path}: "), msg
    return msg


def test_load_reads_a_file_and_names_it_in_errors(tmp_path: Path) -> None:
    good = tmp_path / "good.toml"
    good.write_text('name = "t"\n[haptic]\nk_s = 0.2\nrate_hz = 500\n')
    cfg = load(good)
    assert cfg.source == str(good)
    assert cfg.haptic.k_s == 0.2 and cfg.haptic.rate_hz == 500.0
    bad = tmp_path / "bad.toml"
    bad.write_text("[haptic]\nk_s = -1\n")
    assert _load_error(bad) == f"{bad}: [haptic] k_s must be > 0, got -1.0"


@pytest.mark.parametrize(
    "text", ["k_s = \n", "[ebsm]\nv_max = 0.5\n[ebsm]\n", 'name = "open\n', "[haptic\n"]
)
def test_invalid_toml_is_one_line(tmp_path: Path, text: str) -> None:
    path = tmp_path / "broken.toml"
    path.write_text(text)
    assert _load_error(path).startswith(f"{path}: invalid TOML: ")


def test_missing_file_is_one_line(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    assert _load_error(path).startswith(f"{path}: cannot read")
    assert _load_error(tmp_path).startswith(f"{tmp_path}: cannot read")


def test_non_utf8_file_is_one_line(tmp_path: Path) -> None:
    path = tmp_path / "binary.toml"
    path.write_bytes(b"\xff\xfe\x00name = 1\n")
    _load_error(path)


@pytest.mark.parametrize(("text", "reason"), [r[:2] for r in CONFIG_ROWS],
                         ids=[r[2] for r in CONFIG_ROWS])
def test_implausible_or_unforeseen_values_are_the_files_one_line_error(
    tmp_path: Path, text: str, reason: str
) -> None:
    path = tmp_path / "scene.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load(path)
    assert str(err.value).startswith(f"{path}: {reason}") and "\n" not in str(err.value)


def test_files_are_validated_over_the_ones_before_them(tmp_path: Path) -> None:
    # a fleet vehicle's override gives a 3-D origin over a 3-D scene: valid together, though
    # alone (at the default dims = 2) it would not be; a wrong one is named in the error
    scene = Path(__file__).resolve().parents[1] / "examples" / "scenarios" / "box_overhead_3d.toml"
    override = tmp_path / "uav2.toml"
    override.write_text("[vehicle]\norigin = [0.0, 20.0, 0.0]\n", encoding="utf-8")
    cfg = load_all([scene, override])
    assert cfg.scenario.dims == 3 and cfg.vehicle.origin == [0.0, 20.0, 0.0]
    flat = tmp_path / "flat.toml"
    flat.write_text("[vehicle]\norigin = [0.0, 20.0]\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"^[^\n]*flat\.toml: \[vehicle\] origin must have 3"):
        load_all([scene, flat])
    with pytest.raises(ConfigError, match=r"uav2\.toml: \[vehicle\] origin must have 2"):
        load_all([override])  # alone: dims = 2
