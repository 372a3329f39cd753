"""Writing results: CSV traces."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path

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
