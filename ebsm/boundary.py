"""The boundary of admissible velocities built from a scan (SPEC §2).

A :class:`Boundary` holds the per-bearing signed bounds ``b_i`` as linear constraints
``<v, eta_i> <= b_i`` (the halfspace shape) and as a lookup table over the whole circle or
sphere of directions (the radial shape, Eq. 6 / Eq. 30). It is built from the bounds of single
bearings and never from sums of them, so the same wall sampled finer or coarser gives the same
boundary.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from ebsm.energy import potential_ratio, signed_bound
from ebsm.geometry import TWO_PI, ScanGrid, azimuth_elevation, eta
from ebsm.params import EbsmParams
from ebsm.projection import relax_soft
from ebsm.scan import Scan, clean_ranges

MAX_PIECE_RAD = math.pi / 2.0


@dataclasses.dataclass(frozen=True, eq=False)
class RadialTable:
    """Bounds over every direction, for the radial shape.

    Row ``j`` covers elevations ``el_edges[j]..el_edges[j+1]`` (a planar table has one row and
    is looked up with the horizontal part of a direction); within a row, sector ``k`` spans
    azimuths ``az_edges[j, k]..az_edges[j, k+1]`` (ascending, the row covers a full turn from
    ``az_edges[j, 0]``) with bound ``bounds_mps[j, k]``.
    """

    az_edges: np.ndarray
    bounds_mps: np.ndarray
    el_edges: np.ndarray
    planar: bool


@dataclasses.dataclass(frozen=True, eq=False)
class Boundary:
    """Admissible velocities ``{v : <v, eta_i> <= b_i, |v| <= radius}`` plus the radial table.

    ``normals`` (M, 3) are unit bearings, ``bounds_mps`` (M,) their signed bounds,
    ``assumed`` (M,) marks constraints that stand for unknown bearings (they yield first when
    the constraints conflict), ``yielded`` (M,) those of them whose bound was raised because
    the measured ones forbid it (``ebsm.projection.relax_soft``), ``lambda_m`` (M,) the
    clearances behind them. ``nearest_*``
    describe the nearest measured return (the binding bearing of the energies, largest
    ``E_p``), ``rejected`` counts invalid beams of the scan; ``hint`` remembers the active
    rows of the last projection onto this boundary, a warm start for the next (the loop projects
    nearby commands 1000 times a second).
    """

    params: EbsmParams
    normals: np.ndarray
    bounds_mps: np.ndarray
    assumed: np.ndarray
    lambda_m: np.ndarray
    radial: RadialTable
    radius_mps: float
    yielded: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=bool))
    hint: list = dataclasses.field(default_factory=list)
    nearest_lambda_m: float = math.inf
    nearest_bearing: np.ndarray = dataclasses.field(
        default_factory=lambda: np.array([1.0, 0.0, 0.0])
    )
    rejected: int = 0

    @functools.cached_property
    def nearest_e_p(self) -> float:
        """``E_p`` of the nearest measured return (the binding bearing), J (Eq. 2)."""
        return float(potential_ratio(np.array(self.nearest_lambda_m), self.params.d_sf)) * (
            self.params.e_max
        )

    @property
    def nearest_bound_mps(self) -> float:
        """Signed bound of the nearest measured return, m/s (``v_max`` when there is none)."""
        return float(signed_bound(np.array(self.nearest_lambda_m), self.params))

    def beta_m(self, k_s: float) -> np.ndarray:
        """The E-DKB ``beta_i = k_s b_i`` of every constraint, metres (Eq. 29)."""
        return k_s * self.bounds_mps

    def radial_bound_mps(self, direction: np.ndarray) -> float:
        """Bound ``b(u)`` of the bearing bin that holds unit direction ``u`` (Eq. 6), m/s."""
        return float(
            radial_bounds_mps(self.radial, np.asarray(direction)[None, :], self.radius_mps)[0]
        )

    @staticmethod
    def free(params: EbsmParams) -> Boundary:
        """No obstacle anywhere: only ``|v| <= v_max`` holds."""
        return _empty(params, params.v_max)

    @staticmethod
    def collapsed(params: EbsmParams) -> Boundary:
        """The boundary shrunk to the origin (stale scan or fault): every set point is zero."""
        return _empty(params, 0.0)


def radial_bounds_mps(table: RadialTable, directions: np.ndarray, radius_mps: float) -> np.ndarray:
    """Bounds ``b(u)`` for unit directions (K, 3); directions outside the elevation band of the
    table are unconstrained by the scan (``radius_mps``)."""
    az, el = azimuth_elevation(directions)
    if table.planar:
        row = np.zeros(az.shape, dtype=int)
        inside = np.ones(az.shape, dtype=bool)
    else:
        row = np.clip(
            np.searchsorted(table.el_edges, el, side="right") - 1, 0, table.el_edges.size - 2
        )
        inside = (el >= table.el_edges[0]) & (el <= table.el_edges[-1])
    a0 = table.az_edges[row, 0]
    rel = (az - a0) % TWO_PI
    rel_edges = table.az_edges[row] - a0[:, None]
    col = (rel[:, None] >= rel_edges[:, 1:]).sum(axis=1)
    col = np.minimum(col, table.bounds_mps.shape[1] - 1)
    b = table.bounds_mps[row, col]
    return np.where(inside, np.minimum(b, radius_mps), radius_mps)


def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) indices of the runs of True in a 1-D mask."""
    padded = np.concatenate(([False], mask, [False])).astype(np.int8)
    d = np.diff(padded)
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)


def _fill_narrow(lam: np.ndarray, unknown: np.ndarray, max_beams: float) -> np.ndarray:
    """Unknown mask after runs shorter than ``max_beams`` took their smallest valid neighbour
    (written into ``lam`` in place); one row, runs do not wrap."""
    starts, ends = _runs(unknown)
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


def _pieces(start_rad: float, width_rad: float) -> np.ndarray:
    """Centre bearings of an unknown arc split into equal pieces no wider than 90 degrees."""
    n = max(1, math.ceil(width_rad / MAX_PIECE_RAD - 1e-9))
    return start_rad + (np.arange(n) + 0.5) * (width_rad / n)


@dataclasses.dataclass(frozen=True, eq=False)
class _Layout:
    """What a boundary needs of a grid and the parameters alone, computed once per pair."""

    fill_beams: float
    unknown_b: float
    blind_normals: np.ndarray
    table_edges: np.ndarray
    blind_bounds: np.ndarray
    el_edges: np.ndarray


@functools.lru_cache(maxsize=64)
def _layout(grid: ScanGrid, params: EbsmParams) -> _Layout:
    """The blind arc behind the field of view, split per policy, and the radial table's edges."""
    step = grid.azimuth_step_rad
    edges = grid.azimuth_edges()
    blind_start = float(edges[-1])
    blind_width = 0.0 if grid.full_circle else TWO_PI - float(edges[-1] - edges[0])
    unknown_b = float(signed_bound(np.array(params.unknown_range_m), params))
    centres = _pieces(blind_start, blind_width) if blind_width > 1e-12 else np.zeros(0)
    blind_edges = blind_start + np.arange(centres.size + 1) * (blind_width / max(centres.size, 1))
    if params.unknown == "strict" and centres.size:
        n = max(2, math.ceil(blind_width / step) + 1)
        arc = blind_start + np.linspace(0.0, blind_width, n)
    elif params.unknown == "sector":
        arc = centres
    else:
        arc = np.zeros(0)
    phi, theta = np.meshgrid(grid.elevation_rad, arc, indexing="ij")
    blind_b = params.v_max if params.unknown == "free" else unknown_b
    rows = grid.shape[0]
    return _Layout(
        fill_beams=math.radians(params.unknown_fill_deg) / step if step > 0 else 0.0,
        unknown_b=unknown_b,
        blind_normals=eta(theta, phi).reshape(-1, 3),
        table_edges=np.tile(np.concatenate((edges, blind_edges[1:])), (rows, 1)),
        blind_bounds=np.full((rows, centres.size), blind_b),
        el_edges=grid.elevation_edges(),
    )


def _fill_rows(lam: np.ndarray, unknown: np.ndarray, grid: ScanGrid, fill_beams: float) -> None:
    """Narrow unknown runs of every row take their smallest valid neighbour (in place); runs
    wrap around a full circle."""
    for j in np.flatnonzero(unknown.any(axis=1)):
        row_lam, row_unk = lam[j], unknown[j]
        if grid.full_circle and not row_unk.all() and (row_unk[0] or row_unk[-1]):
            shift = int(np.flatnonzero(~row_unk)[0])
            ext_lam = np.roll(row_lam, -shift)
            ext_unk = np.roll(row_unk, -shift)
            ext_lam = np.append(ext_lam, ext_lam[0])
            ext_unk = _fill_narrow(ext_lam, np.append(ext_unk, False), fill_beams)
            lam[j] = np.roll(ext_lam[:-1], shift)
            unknown[j] = np.roll(ext_unk[:-1], shift)
        else:
            unknown[j] = _fill_narrow(row_lam, row_unk, fill_beams)


def _sector_normals(unknown: np.ndarray, grid: ScanGrid) -> np.ndarray:
    """Policy "sector" inside the field of view: each wide unknown run is split into pieces no
    wider than 90 degrees holding an obstacle at ``unknown_range`` on their centre bearings."""
    step = grid.azimuth_step_rad
    az = grid.azimuth_rad
    out = []
    for j in np.flatnonzero(unknown.any(axis=1)):
        starts, ends = _runs(unknown[j])
        for s, e in zip(starts, ends, strict=True):
            out.append(eta(_pieces(az[s] - step / 2.0, (e - s) * step), grid.elevation_rad[j]))
    return np.concatenate(out).reshape(-1, 3) if out else np.zeros((0, 3))


def build_boundary(scan: Scan, params: EbsmParams) -> Boundary:
    """The boundary of a scan under the unknown-bearing policy of ``params`` (SPEC §2)."""
    grid = scan.grid
    layout = _layout(grid, params)
    clean = clean_ranges(scan, params.vehicle_radius)
    lam, unknown = clean.lambda_m, clean.unknown
    if unknown.any():
        lam, unknown = lam.copy(), unknown.copy()
        _fill_rows(lam, unknown, grid, layout.fill_beams)
    has_unknown = bool(unknown.any())
    bearings = grid.bearings()
    beam_b = signed_bound(lam, params)
    masked = np.where(unknown, np.inf, lam)
    known = masked < np.inf
    normals = [bearings[known]]
    lams = [lam[known]]
    bounds = [beam_b[known]]
    n_measured = lams[0].size
    if params.unknown == "free":
        if has_unknown:
            beam_b = np.where(unknown, params.v_max, beam_b)
    else:
        if has_unknown:
            beam_b = np.where(unknown, layout.unknown_b, beam_b)
            normals.append(
                bearings[unknown] if params.unknown == "strict" else _sector_normals(unknown, grid)
            )
        normals.append(layout.blind_normals)
        n_assumed = sum(n.shape[0] for n in normals[1:])
        lams.append(np.full(n_assumed, params.unknown_range_m))
        bounds.append(np.full(n_assumed, layout.unknown_b))
    nearest_lambda, nearest_bearing = math.inf, np.array([1.0, 0.0, 0.0])
    if n_measured:
        k = int(np.argmin(masked))
        nearest_lambda = float(masked.flat[k])
        nearest_bearing = bearings.reshape(-1, 3)[k]
    normals_all = np.concatenate(normals) if len(normals) > 1 else normals[0]
    bounds_all = np.concatenate(bounds) if len(bounds) > 1 else bounds[0]
    assumed = np.zeros(bounds_all.size, dtype=bool)
    assumed[n_measured:] = True
    yielded = np.zeros(bounds_all.size, dtype=bool)
    if n_measured < bounds_all.size and bounds_all.min() < 0.0:
        relaxed = relax_soft(normals_all, bounds_all, params.v_max, assumed)
        yielded = relaxed > bounds_all
        bounds_all = relaxed
    table = RadialTable(
        layout.table_edges,
        np.concatenate((beam_b, layout.blind_bounds), axis=1),
        layout.el_edges,
        grid.planar,
    )
    return Boundary(
        params=params,
        normals=normals_all,
        bounds_mps=bounds_all,
        assumed=assumed,
        lambda_m=np.concatenate(lams) if len(lams) > 1 else lams[0],
        radial=table,
        radius_mps=params.v_max,
        yielded=yielded,
        nearest_lambda_m=nearest_lambda,
        nearest_bearing=nearest_bearing,
        rejected=clean.rejected,
    )


def _empty(params: EbsmParams, radius_mps: float) -> Boundary:
    """A boundary without constraint rows: only ``|v| <= radius_mps`` holds."""
    table = RadialTable(
        np.array([[-math.pi, math.pi]]), np.array([[params.v_max]]), np.zeros(2), True
    )
    return Boundary(
        params,
        np.zeros((0, 3)),
        np.zeros(0),
        np.zeros(0, dtype=bool),
        np.zeros(0),
        table,
        radius_mps,
    )
