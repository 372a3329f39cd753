"""Which implementation of the hot cores runs: the compiled kernels where ``pip install``
built them (``ebsm._kernel``, ``kinematics._kernel``), else their Python twins (``ebsm.polytope``,
``ebsm.beams``, ``kinematics.delta``), which give identical results. ``EBSM_KERNEL=python`` in
the environment forces the twins, for every kernel."""

from __future__ import annotations

import importlib
import os
from types import ModuleType


def compiled(module: str) -> ModuleType | None:
    """The compiled kernel ``module`` when it is built and not refused, else None."""
    if os.environ.get("EBSM_KERNEL", "") == "python":
        return None
    try:
        return importlib.import_module(module)
    except ImportError:
        return None


COMPILED = compiled("ebsm._kernel")
"""``ebsm._kernel`` when it is built and not refused, else None."""
