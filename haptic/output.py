"""Writing results: CSV traces and strict JSON."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from haptic.errors import UserError


class CsvWriter:
    """A CSV with a header row written as rows arrive (numbers with 9 significant digits), so
    a long run's trace never has to fit in memory; a one-line UserError when it cannot be
    written."""

    def __init__(self, path: Path, columns: Sequence[str]) -> None:
        self.path = path
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = path.open("w", newline="")
        except OSError as exc:
            raise self._error(exc) from None
        self._csv = csv.writer(self._fh)
        try:
            self._csv.writerow(columns)
        except OSError as exc:
            raise self._error(exc) from None

    def _error(self, exc: OSError) -> UserError:
        return UserError(f"{self.path}: cannot write: {exc.strerror or exc}")

    def write(self, rows: Sequence[Sequence[float]]) -> None:
        """Append rows of numbers."""
        try:
            self._csv.writerows([[f"{v:.9g}" for v in row] for row in rows])
        except OSError as exc:
            raise self._error(exc) from None

    def close(self) -> None:
        try:
            self._fh.close()
        except OSError as exc:
            raise self._error(exc) from None

    def __enter__(self) -> CsvWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_csv(path: Path, columns: Sequence[str], rows: Sequence[Sequence[float]]) -> None:
    """A CSV with a header row; numbers with 9 significant digits."""
    with CsvWriter(path, columns) as out:
        out.write(rows)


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
