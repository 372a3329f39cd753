"""Range scans with ROS REP 117 values, their cleaning, and min-per-bin summaries."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ebsm.geometry import ScanGrid, azimuth_elevation


@dataclasses.dataclass(frozen=True, eq=False)
class Scan:
    """One range scan in the body frame.

    ``ranges_m`` has the grid's shape (rows, beams) and REP 117 values: ``+inf`` no return
    within range, ``-inf`` closer than the sensor can measure, ``NaN`` unknown.
    """

    grid: ScanGrid
    ranges_m: np.ndarray
    range_min_m: float = 0.0
    range_max_m: float = math.inf

    def __post_init__(self) -> None:
        r = np.asarray(self.ranges_m, dtype=float).reshape(self.grid.shape)
        object.__setattr__(self, "ranges_m", r)


@dataclasses.dataclass(frozen=True, eq=False)
class CleanRanges:
    """A scan's ranges made ready for the energies.

    ``lambda_m`` are clearances (``vehicle_radius`` subtracted, clipped at 0; ``+inf`` free,
    ``-inf`` -> 0); ``unknown`` marks NaN, below-``range_min`` and rejected beams (their
    ``lambda_m`` is NaN); ``rejected`` counts negative finite ranges, which are invalid input.
    """

    lambda_m: np.ndarray
    unknown: np.ndarray
    rejected: int


def clean_ranges(scan: Scan, vehicle_radius_m: float = 0.0) -> CleanRanges:
    """Apply REP 117 and ``vehicle_radius`` to a scan's ranges (SPEC §2, invalid ranges): the
    cleaning step of ``ebsm.beams`` (which boundaries use), without the filling of dropouts."""
    from ebsm.beams import beam_bounds

    b = beam_bounds(scan.ranges_m, scan.range_min_m, vehicle_radius_m, 1.0, 1.0, 1.0, 0.0,
                    scan.grid.full_circle)
    return CleanRanges(b.lambda_m, b.raw_unknown, b.rejected)


def summarize(scan: Scan, summary_grid: ScanGrid) -> Scan:
    """A coarser scan holding, per bin of ``summary_grid``, the minimum range of the beams in it.

    REP 117 is kept: a bin with any ``-inf`` is ``-inf``; otherwise the smallest known range
    (``+inf`` if all known beams are free); ``NaN`` only when every beam in it is unknown or
    the bin holds no beam. Below-``range_min`` and negative values count as unknown.
    """
    bearings = scan.grid.bearings().reshape(-1, 3)
    az, el = azimuth_elevation(bearings)
    if scan.grid.planar and summary_grid.planar:
        el = np.zeros_like(el)
    idx = summary_grid.beam_index(az, el)
    r = scan.ranges_m.reshape(-1).astype(float)
    with np.errstate(invalid="ignore"):
        bad = np.isnan(r) | (np.isfinite(r) & (r < scan.range_min_m)) | (np.isfinite(r) & (r < 0))
    key = np.where(bad, np.inf, np.where(np.isneginf(r), -np.inf, r))
    out = np.full(summary_grid.size, np.inf)
    seen = np.zeros(summary_grid.size, dtype=bool)
    ok = idx >= 0
    np.minimum.at(out, idx[ok], key[ok])
    seen[idx[ok & ~bad]] = True
    out = np.where(seen, out, np.nan)
    return Scan(summary_grid, out.reshape(summary_grid.shape), scan.range_min_m, scan.range_max_m)


def predicted(scan: Scan, velocity_mps: np.ndarray, lead_s: float) -> Scan:
    """The scan as the vehicle will see it ``lead_s`` seconds on at its current body velocity
    (m/s): :func:`shifted` by ``lead_s`` times the velocity.

    A vehicle that answers a velocity set point with a lag (a real autopilot's velocity loop)
    keeps closing for about that lag after the guard's Eq. (3) has asked it to slow; building
    the boundary from the predicted ranges starts the slowing that much sooner, and at rest
    (v = 0) the boundary is the scan's own."""
    return shifted(scan, lead_s * np.asarray(velocity_mps, dtype=float))


def shifted(scan: Scan, displacement_m: np.ndarray) -> Scan:
    """The scan as seen after the vehicle moves by ``displacement_m`` (body frame, m): each
    finite range shortened by what the move closes toward its beam, ``r - max(0, d . eta)``,
    never below 0 (a beam the move goes away from keeps its range, so the boundary is never
    looser than the scan's own). Exact for the nearest return of a flat wall; for curved
    surfaces it is the first-order change of each beam's range."""
    d = np.asarray(displacement_m, dtype=float)
    closing = np.maximum(scan.grid.bearings() @ d, 0.0)
    r = scan.ranges_m
    with np.errstate(invalid="ignore"):
        shorter = np.where(np.isfinite(r), np.maximum(r - closing, 0.0), r)
    return Scan(scan.grid, shorter, scan.range_min_m, scan.range_max_m)
