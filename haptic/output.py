"""Writing results: CSV traces and strict JSON."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from haptic.errors import UserError


def write_csv(path: Path, columns: Sequence[str], rows: Sequence[Sequence[float]]) -> None:
    """A CSV with a header row; numbers with 9 significant digits."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(columns)
            w.writerows([[f"{v:.9g}" for v in row] for row in rows])
    except OSError as exc:
        raise UserError(f"{path}: cannot write: {exc.strerror or exc}") from None


def _finite(x: Any) -> Any:
    """``x`` with every non-finite float replaced by None, through dicts and lists."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    return x


def encode_json(message: dict[str, Any]) -> bytes:
    """A message as compact strict JSON, UTF-8 (non-finite numbers become null: JSON has no
    NaN, and Foxglove's parser refuses it), one line: the recorder's and the console's."""
    try:
        text = json.dumps(message, separators=(",", ":"), allow_nan=False)
    except ValueError:
        text = json.dumps(_finite(message), separators=(",", ":"), allow_nan=False)
    return text.encode()
