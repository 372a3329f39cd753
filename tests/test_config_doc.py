"""The generated configuration reference (docs/config.md) matches the config schema."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from ebsm.params import at_least, at_most, non_negative, positive
from haptic.config import SECTIONS
from haptic.config_doc import NONE, markdown_reference, rule
from sim_device.params import ScenarioParams
from sim_device.world import KINDS

DOC = Path(__file__).resolve().parents[1] / "docs" / "config.md"
TOP = "Top-level keys"
TABLES: dict[str, type] = {TOP: ScenarioParams, **{f"[{n}]": c for n, c in SECTIONS.items()}}
_PIPE = re.compile(r"(?<!\\)\|")


def _cells(row: str) -> list[str]:
    """The cells of a Markdown table row, unescaped."""
    parts = _PIPE.split(row.strip())
    assert parts[0] == "" and parts[-1] == "", f"not a table row: {row!r}"
    return [p.strip().replace("\\|", "|") for p in parts[1:-1]]


def _unwrap(cell: str) -> str:
    """The text of a cell that is one inline code span."""
    m = re.fullmatch(r"(`+) ?(.*?) ?\1", cell)
    assert m, f"not a code span: {cell!r}"
    return m.group(2)


def _sections(page: str) -> dict[str, list[list[str]]]:
    """Each ``## `` heading of the page with the body rows of its table."""
    out: dict[str, list[list[str]]] = {}
    current = None
    for line in page.splitlines():
        if line.startswith("## "):
            current = line[3:]
            out[current] = []
        elif line.startswith("|") and current is not None:
            cells = _cells(line)
            if cells[0] not in ("key", "kind") and set(cells[0]) != {"-"}:
                out[current].append(cells)
    return out


@pytest.fixture(scope="module")
def page() -> str:
    return markdown_reference()


@pytest.fixture(scope="module")
def rows(page: str) -> dict[str, dict[str, list[str]]]:
    """Per section heading: key -> its cells (key, default, meaning)."""
    return {
        heading: {_unwrap(r[0]): r for r in body}
        for heading, body in _sections(page).items()
        if heading in TABLES
    }


def _default(f: dataclasses.Field):
    return f.default if f.default_factory is dataclasses.MISSING else f.default_factory()


def test_checked_in_page_is_current(page: str) -> None:
    assert DOC.read_text(encoding="utf-8") == page, (
        "docs/config.md is out of date with the config schema; regenerate it with "
        "`python3 -m haptic.config_doc > docs/config.md`"
    )


def test_module_prints_the_page(page: str) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "haptic.config_doc"],
        capture_output=True, text=True, check=True, timeout=60,
    ).stdout
    assert out == page


def test_title_and_intro(page: str) -> None:
    assert page.startswith("# Configuration reference\n\n")
    intro = page.split("\n\n")[1]
    for phrase in ("--config", "haptic config check", "python3 -m haptic.config_doc"):
        assert phrase in intro


def test_sections_in_schema_order(page: str) -> None:
    headings = list(_sections(page))
    assert headings == [*TABLES, "[[world.obstacles]]"]


@pytest.mark.parametrize("heading", list(TABLES))
def test_every_key_under_its_section(rows: dict, heading: str) -> None:
    fields = [f.name for f in dataclasses.fields(TABLES[heading])]
    assert list(rows[heading]) == fields


@pytest.mark.parametrize("heading", list(TABLES))
def test_defaults_parse_back(rows: dict, heading: str) -> None:
    for f in dataclasses.fields(TABLES[heading]):
        cell = rows[heading][f.name][1]
        default = _default(f)
        if default is None:
            assert cell == NONE, f"{heading} {f.name}"
            continue
        parsed = tomllib.loads(f"x = {_unwrap(cell)}")["x"]
        assert parsed == default, f"{heading} {f.name}: {cell} != {default!r}"
        assert type(parsed) is type(default), f"{heading} {f.name}: {cell}"


@pytest.mark.parametrize(
    ("heading", "key", "value"),
    [
        ("[ebsm]", "v_max", 0.5),
        ("[ebsm]", "shape", "halfspace"),
        ("[haptic]", "strict_passivity", False),
        ("[haptic]", "proxy_epsilon", 1e-4),
        ("[device]", "bitrate", 1000000),
        ("[device]", "can_options", {}),
        ("[vehicle]", "position", [0.0, 0.0]),
        (TOP, "dt", 0.001),
    ],
)
def test_some_defaults(rows: dict, heading: str, key: str, value: object) -> None:
    assert tomllib.loads(f"x = {_unwrap(rows[heading][key][1])}")["x"] == value


@pytest.mark.parametrize("heading", list(TABLES))
def test_meaning_has_doc_choices_and_rules(rows: dict, heading: str) -> None:
    for f in dataclasses.fields(TABLES[heading]):
        meaning = rows[heading][f.name][2]
        assert meaning.startswith(f.metadata["doc"]), f"{heading} {f.name}"
        for choice in f.metadata.get("choices", ()):
            assert f'`"{choice}"`' in meaning, f"{heading} {f.name}: {choice!r}"
        for check in f.metadata["checks"]:
            described = rule(check)
            if described:
                assert described in meaning, f"{heading} {f.name}: {described}"


def test_rules_in_rows(rows: dict) -> None:
    assert rows["[ebsm]"]["v_max"][2].endswith("*number, > 0, <= 50*")
    assert "> 0, <= 360" in rows["[scanner]"]["fov_deg"][2]
    assert ">= 10000, <= 8000000" in rows["[device]"]["bitrate"][2]
    assert rows["[operator]"]["v_ref"][1] == NONE


def test_rule() -> None:
    def documented(value: object) -> str | None:
        """Rule: a power of two."""
        return None

    assert rule(positive) == "> 0"
    assert rule(non_negative) == ">= 0"
    assert rule(at_most(2.5)) == "<= 2.5"
    assert rule(at_least(-1)) == ">= -1"
    assert rule(documented) == "a power of two"
    assert rule(lambda value: None) is None


def test_pipes_are_escaped(page: str) -> None:
    for line in page.splitlines():
        if line.startswith("|"):
            assert len(_cells(line)) in (2, 3), line
    assert '"halfspace" (every bearing, Lemma-consistent) \\| "radial"' in page


def test_world_obstacles(page: str) -> None:
    body = _sections(page)["[[world.obstacles]]"]
    assert [_unwrap(r[0]) for r in body] == [f'"{k}"' for k in KINDS]
    assert "`velocity`" in page.split("## [[world.obstacles]]")[1]
