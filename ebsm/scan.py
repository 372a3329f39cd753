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


def seen_from(scan: Scan, displacement_m: np.ndarray) -> Scan:
    """The scan as the vehicle would see it from ``displacement_m`` (body frame, m) away:
    every return point moved into the new view (its range and bearing from there, binned
    onto the grid, the nearest per beam). A beam no point lands in takes the range
    interpolated between the nearest beams that got one within ``SEEN_FILL_BEAMS`` on either
    side of its row, else its own range shortened as :func:`shifted` does (free and unknown
    beams stay as they were), and no beam reads farther than it does now (a prediction that
    errs never loosens the boundary). Unlike :func:`shifted` it does not shorten the oblique
    beams of a wall the move runs along (their points do not come closer), so a predicted
    slide along a wall keeps ``d_sf`` rather than more. A planar scan is moved in its plane; a
    point that comes closer than ``range_min`` reads ``-inf`` (REP 117)."""
    d = np.asarray(displacement_m, dtype=float).reshape(3).copy()
    bearings = scan.grid.bearings().reshape(-1, 3)
    r = scan.ranges_m.reshape(-1)
    if scan.grid.planar:
        d[2] = 0.0
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(r) & (r >= scan.range_min_m) & (r >= 0.0)
        fallback = np.where(valid, np.maximum(r - np.maximum(bearings @ d, 0.0), 0.0), r)
    points = r[valid, None] * bearings[valid] - d
    az, el = azimuth_elevation(points)
    idx = scan.grid.beam_index(az, np.zeros_like(el) if scan.grid.planar else el)
    landed = np.full(r.size, np.inf)
    np.minimum.at(landed, idx[idx >= 0], np.linalg.norm(points, axis=1)[idx >= 0])
    landed = _filled(landed.reshape(scan.grid.shape), valid.reshape(scan.grid.shape),
                     scan.grid.full_circle).reshape(-1)
    out = np.where(np.isfinite(landed), landed, fallback)
    with np.errstate(invalid="ignore"):
        out = np.where(valid & (out > r), r, out)  # never farther than the scan says now
    out = np.where(np.isfinite(landed) & (landed < scan.range_min_m), -np.inf, out)
    return Scan(scan.grid, out.reshape(scan.grid.shape), scan.range_min_m, scan.range_max_m)


def nearer(scan: Scan, margin_m: float) -> Scan:
    """The scan with every measured range (finite, at least ``range_min``) ``margin_m``
    shorter, never below 0 (one that comes below ``range_min`` reads ``-inf``, REP 117): a
    margin kept from everything the scan sees."""
    if margin_m <= 0.0:
        return scan
    r = scan.ranges_m
    with np.errstate(invalid="ignore"):
        measured = np.isfinite(r) & (r >= scan.range_min_m)
        out = np.where(measured, np.maximum(r - margin_m, 0.0), r)
        out = np.where(measured & (out < scan.range_min_m), -np.inf, out)
    return Scan(scan.grid, out, scan.range_min_m, scan.range_max_m)


SEEN_FILL_BEAMS = 5
"""Beams a return may be missing over, in :func:`seen_from`, and still be interpolated."""


def _filled(landed: np.ndarray, valid: np.ndarray, full_circle: bool) -> np.ndarray:
    """``landed`` (rows, beams) with each beam that had a return of its own but got no
    moved point interpolated along its row between the nearest that got one, when both lie
    within ``SEEN_FILL_BEAMS`` (around the circle for a full one)."""
    out = landed.copy()
    beams = landed.shape[1]
    for row in range(landed.shape[0]):
        have = np.flatnonzero(np.isfinite(landed[row]))
        want = np.flatnonzero(valid[row] & ~np.isfinite(landed[row]))
        if have.size < 2 or want.size == 0:
            continue
        xs, ys = have, landed[row, have]
        if full_circle:
            xs = np.concatenate([have - beams, have, have + beams])
            ys = np.tile(ys, 3)
        k = np.searchsorted(xs, want)
        ok = (k > 0) & (k < xs.size)
        k = np.clip(k, 1, xs.size - 1)
        near = ok & (want - xs[k - 1] <= SEEN_FILL_BEAMS) & (xs[k] - want <= SEEN_FILL_BEAMS)
        out[row, want[near]] = np.interp(want[near], xs, ys)
    return out
