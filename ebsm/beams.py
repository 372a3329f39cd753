"""The per-beam part of building a boundary, in one pass a beam: REP 117 cleaning, narrow
dropouts filled, signed bounds (SPEC §2; Eq. 2-5). The part of a build whose cost grows with
the number of beams; the rest of ``ebsm.boundary`` works on the few rows that remain.

Two implementations give identical results: this module's numpy (the reference) and the
compiled ``ebsm._kernel.beam_bounds``, which every build uses when it is there (it writes into
arrays allocated here). Identical because the same floating-point operations run in the same
order (``r = t * t`` with ``t = (2 d_sf) / (lambda + d_sf)``; numpy's ``maximum``, ``minimum``
and ``fmin`` semantics, NaN included) and the same runs are filled.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ebsm.kernel import COMPILED


@dataclasses.dataclass(frozen=True, eq=False)
class Beams:
    """Every beam of a scan ready for the boundary: ``lambda_m`` the clearance (NaN unknown,
    ``+inf`` free, ``vehicle_radius`` subtracted, floored at 0), ``raw_unknown`` the unknown
    beams as the scan has them (NaN, below ``range_min``, negative), ``unknown`` those left
    after narrow runs took their smallest valid neighbour, ``bounds_mps`` the signed bound of
    each beam's clearance (NaN where unknown), ``rejected`` the negative finite ranges."""


    lambda_m: np.ndarray
    raw_unknown: np.ndarray
    unknown: np.ndarray
    bounds_mps: np.ndarray
    rejected: int
    unknown_count: int
    """Beams still unknown after the filling (``unknown.sum()``)."""


def runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) indices of the runs of True in a 1-D mask."""
    padded = np.concatenate(([False], mask, [False])).astype(np.int8)
    d = np.diff(padded)
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)


def _fill_narrow(lam: np.ndarray, unknown: np.ndarray, max_beams: float) -> np.ndarray:
    """Unknown mask after runs shorter than ``max_beams`` took their smallest valid neighbour
    (written into ``lam`` in place); one row, runs do not wrap."""
    starts, ends = runs(unknown)
    if starts.size == 0:
        return unknown
    n = lam.size
    left = np.where(starts > 0, lam[np.maximum(starts - 1, 0)], np.nan)
    right = np.where(ends < n, lam[np.minimum(ends, n - 1)], np.nan)
    fill = np.fmin(left, right)
    narrow = ((ends - starts) < max_beams * (1.0 - 1e-9)) & ~np.isnan(fill)
    still = unknown.copy()
    if narrow.any():
        lengths = ends[narrow] - starts[narrow]
        idx = np.repeat(starts[narrow], lengths) + (
            np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths)
        )
        lam[idx] = np.repeat(fill[narrow], lengths)
        still[idx] = False
    return still


def _fill_rows(lam: np.ndarray, unknown: np.ndarray, full_circle: bool,
               fill_beams: float) -> None:
    """Narrow unknown runs of every row take their smallest valid neighbour (in place); runs
    wrap around a full circle."""
    for j in np.flatnonzero(unknown.any(axis=1)):
        row_lam, row_unk = lam[j], unknown[j]
        if full_circle and not row_unk.all() and (row_unk[0] or row_unk[-1]):
            shift = int(np.flatnonzero(~row_unk)[0])
            ext_lam = np.roll(row_lam, -shift)
            ext_unk = np.roll(row_unk, -shift)
            ext_lam = np.append(ext_lam, ext_lam[0])
            ext_unk = _fill_narrow(ext_lam, np.append(ext_unk, False), fill_beams)
            lam[j] = np.roll(ext_lam[:-1], shift)
            unknown[j] = np.roll(ext_unk[:-1], shift)
        else:
            unknown[j] = _fill_narrow(row_lam, row_unk, fill_beams)


def beam_bounds_numpy(ranges_m: np.ndarray, range_min_m: float, vehicle_radius_m: float,
                      d_sf_m: float, v_max_mps: float, retreat_cap_mps: float,
                      fill_beams: float, full_circle: bool) -> Beams:
    """The reference implementation (numpy) of :func:`beam_bounds`."""
    r = np.asarray(ranges_m, dtype=float)
    finite = np.isfinite(r)
    negative = finite & (r < 0.0)
    raw_unknown = np.isnan(r) | (finite & (r < range_min_m)) | negative
    lam = np.where(finite, np.maximum(r - vehicle_radius_m, 0.0), np.where(r < 0.0, 0.0, r))
    lam[raw_unknown] = np.nan
    unknown = raw_unknown
    if raw_unknown.any():
        unknown = raw_unknown.copy()
        _fill_rows(lam, unknown, full_circle, fill_beams)
    t = 2.0 * d_sf_m / (lam + d_sf_m)
    ratio = np.square(t)
    speed = v_max_mps * np.sqrt(np.abs(1.0 - ratio))
    bounds = np.where(ratio <= 1.0, speed, -np.minimum(speed, retreat_cap_mps))
    return Beams(lam, raw_unknown, unknown, bounds, int(np.count_nonzero(negative)),
                 int(np.count_nonzero(unknown)))


def beam_bounds(ranges_m: np.ndarray, range_min_m: float, vehicle_radius_m: float,
                d_sf_m: float, v_max_mps: float, retreat_cap_mps: float, fill_beams: float,
                full_circle: bool) -> Beams:
    """Every beam of a scan (``ranges_m``, rows x beams, REP 117) cleaned, its narrow unknown
    runs (fewer than ``fill_beams`` beams; wrapping around a ``full_circle``) filled with their
    smallest valid neighbour, and bounded (:class:`Beams`); compiled when the kernel is."""
    if COMPILED is None:
        return beam_bounds_numpy(ranges_m, range_min_m, vehicle_radius_m, d_sf_m, v_max_mps,
                                 retreat_cap_mps, fill_beams, full_circle)
    r = np.ascontiguousarray(ranges_m, dtype=float)
    lam = np.empty_like(r)
    bounds = np.empty_like(r)
    raw_unknown = np.empty(r.shape, dtype=np.bool_)
    unknown = np.empty(r.shape, dtype=np.bool_)
    rejected, unknown_count = COMPILED.beam_bounds(
        r, lam, raw_unknown, unknown, bounds, r.shape[0], float(range_min_m),
        float(vehicle_radius_m), float(d_sf_m), float(v_max_mps), float(retreat_cap_mps),
        float(fill_beams), bool(full_circle))
    return Beams(lam, raw_unknown, unknown, bounds, rejected, unknown_count)



@dataclasses.dataclass(frozen=True, eq=False)
class MeasuredRows:
    """The beams that measured something (known and not free), in beam order: their bearings
    ``normals`` (k, 3), clearances ``lambda_m`` and bounds ``bounds_mps``; the nearest
    clearance of the scan (``+inf``: none) and the returns as near as it (within 1e-9
    relative): how many (``tied``), the first of them (``first_tied``, an index of the rows)
    and the sum of their bearings in beam order (``tied_sum``)."""

    normals: np.ndarray
    lambda_m: np.ndarray
    bounds_mps: np.ndarray
    nearest_m: float
    tied: int = 0
    first_tied: int = -1
    tied_sum: tuple[float, float, float] = (0.0, 0.0, 0.0)


def measured_rows_numpy(bearings: np.ndarray, beams: Beams) -> MeasuredRows:
    """The reference implementation (numpy) of :func:`measured_rows`."""
    masked = np.where(beams.unknown, np.inf, beams.lambda_m).reshape(-1)
    known = masked < np.inf
    normals = np.compress(known, bearings.reshape(-1, 3), axis=0)
    lam = np.compress(known, beams.lambda_m.reshape(-1))
    nearest = float(masked.min()) if masked.size else np.inf
    rows = MeasuredRows(normals, lam, np.compress(known, beams.bounds_mps.reshape(-1)), nearest)
    if not nearest < np.inf:
        return rows
    tied = np.flatnonzero(lam <= nearest + 1e-9 * max(1.0, nearest))
    total = np.cumsum(normals[tied], axis=0)[-1]  # summed in order, as the compiled twin does
    return dataclasses.replace(rows, tied=int(tied.size), first_tied=int(tied[0]),
                               tied_sum=(float(total[0]), float(total[1]), float(total[2])))


def measured_rows(bearings: np.ndarray, beams: Beams) -> MeasuredRows:
    """The measured rows of ``beams`` (bearings: the grid's, rows x beams x 3)."""
    if COMPILED is None:
        return measured_rows_numpy(bearings, beams)
    n = beams.lambda_m.size
    normals, lam, bounds = np.empty((n, 3)), np.empty(n), np.empty(n)
    k, nearest, tied, first, total = COMPILED.known_rows(
        np.ascontiguousarray(bearings), beams.lambda_m, beams.unknown, beams.bounds_mps,
        normals, lam, bounds)
    return MeasuredRows(normals[:k], lam[:k], bounds[:k], nearest, tied, first, total)
