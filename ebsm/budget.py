"""Work budgets: how much a boundary build or a tick may cost, counted, not timed.

A scan decides how much work its boundary takes (how many rows, how many steps the fallbacks of
SPEC §2 need), so a crafted one could take seconds. Every pass over rows and every call into the
projection is paid from a :class:`Budget` before it runs; a build that would overrun raises
:class:`OverBudgetError` and its scan is refused. The units are row visits (one row of one pass),
with each call paying ``CALL_UNITS`` more for its fixed cost, so the same scan costs the same on
every machine and a test can assert the bound; ``haptic bench`` measures what a unit costs in
time.

A unit is about one row visit of the compiled projection (2-3 ns on the slowest machine); a row
of a numpy pass costs ``NUMPY_ROW_UNITS`` (several operations on three floats), a call
``CALL_UNITS`` more. Without the compiled kernel the same scan costs the same units, more time.
"""

from __future__ import annotations

CALL_UNITS = 2048
"""Units one call into numpy or the projection costs beyond its rows: about what a Python-level
call costs next to visiting a row in the compiled kernel (~5 us against ~2.5 ns)."""
NUMPY_ROW_UNITS = 8
"""Units a row of one numpy pass costs."""
BEAM_UNITS = 64
"""Units a beam of a scan costs for the per-beam part of a build (cleaning, bounds, the
measured rows, their merging, the nearest return)."""

BUILD_UNITS = 1 << 23
"""What one boundary may cost to build: 8.4 million units, 80-100 ms on the slowest machine
(about 10 ns a unit there, ``haptic bench`` reports the worst build it finds), less than half
of ``scan_timeout``. A 1081-beam scan takes about 1 % of it (3 % squeezed between walls, where
the least-violation fallback runs), a 65 536-beam one about half."""


class OverBudgetError(Exception):
    """The work would overrun its budget (the boundary is not built; the scan is refused)."""


class Budget:
    """Units left to spend; :meth:`spend` raises :class:`OverBudgetError` past the limit."""

    __slots__ = ("limit", "used")

    def __init__(self, limit: int = BUILD_UNITS) -> None:
        self.limit = int(limit)
        self.used = 0

    @property
    def remaining(self) -> int:
        """Units still available (never negative)."""
        return max(0, self.limit - self.used)

    def spend(self, units: int) -> None:
        """Pay ``units``; raises :class:`OverBudgetError` when that passes the limit."""
        self.used += int(units)
        if self.used > self.limit:
            raise OverBudgetError(f"the boundary would cost more than {self.limit} units")

    def pass_over(self, rows: int, passes: int = 1) -> None:
        """Pay for ``passes`` numpy passes over ``rows`` rows (their rows and their calls)."""
        self.spend(passes * (NUMPY_ROW_UNITS * rows + CALL_UNITS))
