"""The configuration reference page (``docs/config.md``), generated from the config schema.

Every key, default, comment, allowed choice and described check comes from the parameter
dataclasses behind ``haptic.config.SECTIONS``, so the page cannot drift from the schema.
Regenerate it with ``python3 -m haptic.config_doc > docs/config.md``.
"""

from __future__ import annotations

import dataclasses
import inspect
import sys
from typing import Any

from ebsm.params import Check, non_negative, positive
from haptic.config import SECTION_DOCS, SECTIONS, _toml_value
from sim_device.params import ScenarioParams
from sim_device.world import KINDS, MOTION_KEYS, SHAPE_KEYS

NONE = "(none)"
_KIND_NAMES = {
    "float": "number",
    "auto_float": 'number or `"auto"`',
    "int": "integer",
    "bool": "true or false",
    "str": "string",
    "vector": "list of `dims` numbers",
    "joints": "list of 3 numbers, one per joint",
    "xyz": "list of 3 numbers (x, y, z)",
    "rows": "list of rows [t, then `dims` numbers], t not decreasing",
    "strings": "list of strings",
    "endpoints": "string of comma-separated endpoints, or a list of strings",
    "table": "table",
}
_BOUNDS = {"at_most": "<=", "at_least": ">="}

INTRO = (
    "One TOML schema serves the app and the scenarios: a scenario file is a config file "
    "that also has the top-level keys, `[vehicle]`, `[operator]` and `[[world.obstacles]]`. "
    "Later `--config` files override earlier ones table by table. Unknown keys and bad "
    "values are one-line errors naming the file, section, key and reason. "
    "`haptic config check F` validates a file against the schema and the device's limits. "
    "This page is generated from the parameter declarations; regenerate it with "
    "`python3 -m haptic.config_doc > docs/config.md`."
)
TOP_LEVEL = (
    "Keys outside any table (scenario files). `dims` is the length of every vector of the "
    "file; a vector left out takes its default padded with zeros to `dims` components."
)


def _cell(text: str) -> str:
    """``text`` made safe for one Markdown table cell."""
    return text.replace("\n", " ").replace("|", "\\|")


def _code(text: str) -> str:
    """``text`` as an inline code span."""
    return f"`` {text} ``" if "`" in text else f"`{text}`"


def _default(f: dataclasses.Field) -> Any:
    """The default value of dataclass field ``f``."""
    return f.default if f.default_factory is dataclasses.MISSING else f.default_factory()


def default_cell(f: dataclasses.Field) -> str:
    """The default of ``f`` as TOML in a code span, the way ``haptic config show`` writes it,
    or ``(none)``."""
    value = _default(f)
    return NONE if value is None else _cell(_code(_toml_value(value)))


def rule(check: Check) -> str | None:
    """A short human-readable form of one check, or None when it has no description."""
    if check is positive:
        return "> 0"
    if check is non_negative:
        return ">= 0"
    factory = getattr(check, "__qualname__", "").split(".<locals>.")[0]
    if factory in _BOUNDS:
        limit = inspect.getclosurevars(check).nonlocals["limit"]
        shown = str(int(limit)) if float(limit).is_integer() else f"{limit:g}"
        return f"{_BOUNDS[factory]} {shown}"
    doc = inspect.getdoc(check) or ""
    if doc.startswith("Rule:"):
        return doc.removeprefix("Rule:").strip().rstrip(".")
    return None


def meaning_cell(f: dataclasses.Field) -> str:
    """The comment of ``f`` followed by its type, allowed choices and described checks."""
    meta = f.metadata
    facts = [_KIND_NAMES.get(meta["kind"], meta["kind"])]
    if meta.get("choices"):
        facts.append("one of " + ", ".join(_code(_toml_value(c)) for c in meta["choices"]))
    facts += [r for r in map(rule, meta["checks"]) if r]
    return _cell(f"{meta['doc']} — *{', '.join(facts)}*")


def key_table(cls: type) -> list[str]:
    """The ``| key | default | meaning |`` table of parameter dataclass ``cls``."""
    rows = ["| key | default | meaning |", "| --- | --- | --- |"]
    for f in dataclasses.fields(cls):
        rows.append(f"| {_code(f.name)} | {default_cell(f)} | {meaning_cell(f)} |")
    return rows


def _sentence(text: str) -> str:
    """``text`` capitalised and ended with a full stop."""
    text = text[:1].upper() + text[1:]
    return text if text.endswith(".") else text + "."


def obstacles_note() -> list[str]:
    """The ``[[world.obstacles]]`` section: its note and the keys of each obstacle kind."""
    lines = [
        "## [[world.obstacles]]",
        "",
        _sentence(SECTION_DOCS["world"])
        + " Each obstacle is one table whose `kind` says which keys it needs; vectors have "
        "`dims` components, in m in the world frame.",
        "",
        "| kind | keys |",
        "| --- | --- |",
    ]
    for kind in KINDS:
        lines.append(f"| {_code(_toml_value(kind))} | {', '.join(map(_code, SHAPE_KEYS[kind]))} |")
    motion = ", ".join(map(_code, MOTION_KEYS))
    lines += [
        "",
        f"Any kind may also move ({motion}): from `move_after` s on, it moves at "
        "`velocity` m/s (default: it stays put).",
    ]
    return lines


def markdown_reference() -> str:
    """The configuration reference page as Markdown."""
    lines = ["# Configuration reference", "", INTRO, ""]
    lines += ["## Top-level keys", "", TOP_LEVEL, ""]
    lines += [*key_table(ScenarioParams), ""]
    for name, cls in SECTIONS.items():
        lines += [f"## [{name}]", "", _sentence(SECTION_DOCS[name]), ""]
        lines += [*key_table(cls), ""]
    lines += obstacles_note()
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.stdout.write(markdown_reference())
