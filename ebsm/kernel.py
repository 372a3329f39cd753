"""Which implementation of the hot cores runs: the compiled ``ebsm._kernel`` where ``pip
install`` built it, else the Python twins (``ebsm.polytope``, ``ebsm.beams``), which give
identical results. ``EBSM_KERNEL=python`` in the environment forces the twins."""

from __future__ import annotations

import os
from types import ModuleType


def _compiled() -> ModuleType | None:
    if os.environ.get("EBSM_KERNEL", "") == "python":
        return None
    try:
        from ebsm import _kernel
    except ImportError:
        return None
    return _kernel


COMPILED = _compiled()
"""``ebsm._kernel`` when it is built and not refused, else None."""
