"""Fewer constraint rows, never a larger admissible set: how a scan of tens of thousands of
beams becomes a boundary a 1 kHz tick can project onto within its budget (and a radial table
of as few sectors, :func:`merged_sectors`).

Rows ``<v, eta_i> <= b_i`` of unit bearings are merged in runs of ``k`` consecutive rows (beam
order: neighbours in azimuth) into one row ``<v, c> <= b'`` with ``c`` the run's mean bearing
(normalised) and ``b' = min_i (b_i - R |eta_i - c|)``. It holds wherever every row of its run
does within ``|v| <= R``: ``<v, eta_i> = <v, c> + <v, eta_i - c> <= b' + R |eta_i - c| <= b_i``.
So the merged set lies inside the original one, by at most ``R`` times the run's angular
half-width: 0.5 mm/s at 1 m/s for a 65 536-beam full circle merged 32 to a row.
"""

from __future__ import annotations

import math

import numpy as np

MAX_SET_ROWS = 2048
"""Rows of each kind a boundary keeps at most (beams' and assumed rows: more are merged; the
interpolated rows of a coarse grid: more are not made)."""
MAX_BOUNDARY_ROWS = 3 * MAX_SET_ROWS
"""Rows a boundary has at most."""


def merged_rows(
    normals: np.ndarray, bounds_mps: np.ndarray, lambda_m: np.ndarray, radius_mps: float,
    max_rows: int = MAX_SET_ROWS,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(normals, bounds, clearances)`` with at most ``max_rows`` rows, runs of consecutive
    rows merged as the module says (a run's clearance is its least); unchanged when there are
    no more rows than that."""
    n = bounds_mps.size
    if n <= max_rows:
        return normals, bounds_mps, lambda_m
    k = math.ceil(n / max_rows)
    groups = math.ceil(n / k)
    pad = groups * k - n  # the last run is filled up with its last row
    eta = _padded(normals, pad).reshape(groups, k, 3)
    c = eta.sum(axis=1)
    norm = np.sqrt(np.einsum("gi,gi->g", c, c))
    flat = norm <= 1e-9  # a run whose bearings cancel: its first bearing stands for it
    if flat.any():
        c[flat] = eta[flat, 0]
        norm[flat] = 1.0
    c /= norm[:, None]
    off = eta - c[:, None, :]
    spread = np.sqrt(np.einsum("gki,gki->gk", off, off))
    b = (_padded(bounds_mps, pad).reshape(groups, k) - radius_mps * spread).min(axis=1)
    lam = _padded(lambda_m, pad).reshape(groups, k).min(axis=1)
    return c, b, lam


def _padded(a: np.ndarray, pad: int) -> np.ndarray:
    """``a`` with its last row repeated ``pad`` more times."""
    return np.concatenate((a, np.repeat(a[-1:], pad, axis=0))) if pad else a


def merged_sectors(edges: np.ndarray, bounds_mps: np.ndarray, max_sectors: int = MAX_SET_ROWS
                   ) -> tuple[np.ndarray, np.ndarray]:
    """A radial table's sector edges (rows, n + 1) and bounds (rows, n) with at most
    ``max_sectors`` sectors a row: runs of ``k`` adjacent sectors become one with the least
    of their bounds (never more permissive); unchanged when there are no more than that."""
    n = bounds_mps.shape[1]
    if n <= max_sectors:
        return edges, bounds_mps
    k = math.ceil(n / max_sectors)
    groups = math.ceil(n / k)
    pad = groups * k - n
    padded = np.concatenate((bounds_mps, np.repeat(bounds_mps[:, -1:], pad, axis=1)), axis=1)
    merged = padded.reshape(bounds_mps.shape[0], groups, k).min(axis=2)
    cut = np.append(np.arange(0, n, k), n)
    return np.ascontiguousarray(edges[:, cut]), merged
