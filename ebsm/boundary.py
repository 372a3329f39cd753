"""The boundary of admissible velocities built from a scan (SPEC §2).

A :class:`Boundary` holds the per-bearing signed bounds ``b_i`` as linear constraints
``<v, eta_i> <= b_i`` (the halfspace shape) and as a lookup table over the whole circle or
sphere of directions (the radial shape, Eq. 6 / Eq. 30). It is built from the bounds of single
bearings and never from sums of them, so the same wall sampled finer or coarser gives the same
boundary; beams coarser than ~1 degree are densified first (:func:`_densify_layout`), so that
the admissible set of a coarse scan has as many facets between two returns as a fine one.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import numpy as np

from ebsm.beams import Beams, MeasuredRows, beam_bounds, measured_rows, runs
from ebsm.budget import BEAM_UNITS, CALL_UNITS, Budget
from ebsm.coarsen import MAX_SET_ROWS, merged_rows, merged_sectors
from ebsm.compact import Compact
from ebsm.energy import potential_ratio, signed_bound
from ebsm.geometry import TWO_PI, ScanGrid, azimuth_elevation, eta
from ebsm.params import EbsmParams
from ebsm.projection import (
    Admissible,
    admissible_set,
    planar_cone_rows,
    project_polytope_ball,
    relax_soft,
)
from ebsm.scan import Scan

MAX_PIECE_RAD = math.pi / 2.0
# Adjacent beams of a row further apart than this get interpolated rows between them, no more
# than this apart (a 1-degree scan already gives the 0.25-degree set point within 1 %)...
DENSIFY_STEP_RAD = math.radians(1.0)
# ...up to this gap: two returns further apart are no longer "a wall between two beams".
DENSIFY_MAX_GAP_RAD = math.radians(30.0)
# A grid that would need more interpolated rows than this is not densified (a 3-D grid of
# hundreds of coarse rows: its set keeps every beam's bound, without the 1 % of SPEC §2).
DENSIFY_MAX_ROWS = MAX_SET_ROWS
# Ranges are floored here before their reciprocal (no overflow; the clearance is 0 anyway).
_TINY_RANGE_M = 1e-300


@dataclasses.dataclass(frozen=True, eq=False)
class RadialTable(Compact):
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
class Boundary(Compact):
    """Admissible velocities ``{v : <v, eta_i> <= b_i, |v| <= radius}`` plus the radial table.

    ``normals`` (M, 3) are unit bearings, ``bounds_mps`` (M,) their signed bounds,
    ``assumed`` (M,) marks constraints that stand for unknown bearings (they yield first when
    the constraints conflict), ``yielded`` (M,) those of them whose bound was raised because
    the measured ones forbid it (``ebsm.projection.relax_soft``), and the interpolated rows of a
    coarse scan raised because they conflicted with the beams' own rows
    (:func:`_yield_to_beams`), ``lambda_m`` (M,) the clearances behind them. ``nearest_*``
    describe the nearest measured return (the binding bearing of the energies, largest
    ``E_p``; among equally near returns the direction of their mean bearing, never the first
    beam's), ``rejected`` counts invalid beams of the scan. :attr:`admissible` is the set the
    halfspace shape projects onto and :attr:`no_approach` the rows no set point may approach
    (every measured row inside ``d_sf``), both fixed by the boundary alone.
    """

    params: EbsmParams
    normals: np.ndarray
    bounds_mps: np.ndarray
    assumed: np.ndarray
    lambda_m: np.ndarray
    radial: RadialTable
    radius_mps: float
    yielded: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=bool))
    nearest_lambda_m: float = math.inf
    nearest_bearing: np.ndarray = dataclasses.field(
        default_factory=lambda: np.array([1.0, 0.0, 0.0])
    )
    rejected: int = 0
    prepared: Admissible | None = None
    """The set of the halfspace shape when it was settled with the boundary (in its budget)."""

    @functools.cached_property
    def nearest_e_p(self) -> float:
        """``E_p`` of the nearest measured return (the binding bearing), J (Eq. 2)."""
        return float(potential_ratio(np.array(self.nearest_lambda_m), self.params.d_sf)) * (
            self.params.e_max
        )

    @functools.cached_property
    def tick_constants(self) -> tuple[bool, float, float, float]:
        """What every modulation against this boundary repeats, computed once: whether the
        shape is radial, ``E_p`` and ``|E_max - E_p|`` of the binding bearing (J), and ``m /
        2`` (kg) for ``E_d`` (``ebsm.modulation.modulate_floats``, the 1 kHz path)."""
        p = self.params
        e_p = self.nearest_e_p
        return p.shape == "radial", e_p, abs(p.e_max - e_p), 0.5 * p.mass

    @functools.cached_property
    def no_approach(self) -> np.ndarray:
        """Normals ``eta_i`` of the measured rows inside ``d_sf`` (``b_i < 0``), as few as
        describe the same cone ``{v : <v, eta_i> <= 0}``: in a squeeze no set point has a
        positive component along any of them (SPEC §2)."""
        inside = ~self.assumed & (self.bounds_mps < 0.0)
        return planar_cone_rows(self.normals[inside]) if inside.any() else np.zeros((0, 3))

    @functools.cached_property
    def has_yielded(self) -> bool:
        """True when some row was raised (:attr:`yielded`): a projected set point may then be
        held by an assumption that gave way."""
        return bool(self.yielded.any())

    @functools.cached_property
    def squeezed(self) -> bool:
        """True when every measured row lies inside ``d_sf`` (``b_i < 0``): no direction is
        both measured and clear."""
        measured = ~self.assumed
        return bool(measured.any()) and bool((self.bounds_mps[measured] < 0.0).all())

    @functools.cached_property
    def admissible(self) -> Admissible:
        """The set of the halfspace shape (:class:`ebsm.projection.Admissible`); built with
        the boundary when the shape is halfspace (:attr:`prepared`), so no tick pays for it."""
        if self.prepared is not None:
            return self.prepared
        return admissible_set(self.normals, self.bounds_mps, self.radius_mps, self.assumed,
                              unit=True)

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
    table are unconstrained by the scan (``radius_mps``). Each is found by bisection in its
    row's sectors (a table of tens of thousands of sectors costs a tick microseconds)."""
    az, el = azimuth_elevation(directions)
    if table.planar:
        row = np.zeros(az.shape, dtype=int)
        inside = np.ones(az.shape, dtype=bool)
    else:
        row = np.clip(
            np.searchsorted(table.el_edges, el, side="right") - 1, 0, table.el_edges.size - 2
        )
        inside = (el >= table.el_edges[0]) & (el <= table.el_edges[-1])
    col = np.empty(az.shape, dtype=int)
    for j in np.unique(row):
        here = row == j
        edges = table.az_edges[j]
        a0 = edges[0]
        col[here] = np.searchsorted(edges[1:] - a0, (az[here] - a0) % TWO_PI, side="right")
    col = np.minimum(col, table.bounds_mps.shape[1] - 1)
    b = table.bounds_mps[row, col]
    return np.where(inside, np.minimum(b, radius_mps), radius_mps)


def _pieces(start_rad: float, width_rad: float) -> np.ndarray:
    """Centre bearings of an unknown arc split into equal pieces no wider than 90 degrees."""
    n = max(1, math.ceil(width_rad / MAX_PIECE_RAD - 1e-9))
    return start_rad + (np.arange(n) + 0.5) * (width_rad / n)


@dataclasses.dataclass(frozen=True, eq=False)
class _Densify:
    """Interpolated bearings between adjacent beams of a coarse grid (:func:`_densify_layout`).

    Insert ``k`` lies between the beams with flat indices ``first[k]`` and ``second[k]`` (same
    row, adjacent in azimuth, across the seam of a full circle) on the great circle through
    them: ``normals[k] = w1[k] eta_first + w2[k] eta_second`` (unit), and the ray along it
    meets the straight segment between the two returns at range ``1 / (w1/rho_1 + w2/rho_2)``.

    Why. With the halfspace shape the admissible set ``{v : <v, eta_i> <= b_i, |v| <= v_max}``
    has one facet per beam, and between two facets a vertex that sticks out past the bound of
    the bearing it points at: a wall sampled every 5 degrees admits up to ~2 % of ``v_max``
    more than the same wall sampled every 0.25 degrees (SPEC §2 asks for 1 %). Each gap wider
    than ``DENSIFY_STEP_RAD`` (central angle, up to ``DENSIFY_MAX_GAP_RAD``) therefore gets
    ``ceil(gap / DENSIFY_STEP_RAD) - 1`` evenly spaced bearings on the great circle through the
    two beams, and at build time (:func:`_densified_rows`) those of them between two finite,
    known, positive returns get a measured row whose range is where the ray meets the straight
    segment joining the two returns ``p1 = rho_1 eta_1``, ``p2 = rho_2 eta_2``.

    The range. With ``eta = (sin(g - s) eta_1 + sin(s) eta_2) / sin(g)`` (``g`` the gap, ``s``
    the angle from ``eta_1``) the ray meets the segment at ``1/rho = w1/rho_1 + w2/rho_2``,
    ``w1 = sin(g - s)/sin(g)``, ``w2 = sin(s)/sin(g)``: the reciprocal range is interpolated
    with the slerp weights (write ``rho eta = a p1 + (1 - a) p2``). This is exact for any flat
    surface through the two returns. Weights linear in the angle (``(g - s)/g``, ``s/g``) would
    not be: they sum to 1 where the sine weights sum to ``cos(s - g/2)/cos(g/2) >= 1``, so they
    put a wall seen at equal ranges on the arc instead of the chord, ``1 - cos(g/2)`` too far
    (0.1 % at 5 degrees), the unsafe side. The interpolation runs on the sensor's ranges
    (straight lines are straight there), ``vehicle_radius`` is subtracted afterwards.

    Never less safe than before. The rows are added to the beams' own rows, none of which is
    changed or dropped, so the admissible set can only shrink: every bound of SPEC §2 still
    holds for every measured return, and the set point never approaches one faster than
    before. The one way more rows could hurt is an empty set where the beams alone left one
    (returns at about ``d_sf`` on several sides: the chords dip below them), where the
    least-violation fallback over all rows would trade a beam's bound for a chord's;
    :func:`_yield_to_beams` raises the interpolated rows just enough that the set keeps the
    velocity the beams alone give a zero command. Only where the beams alone conflict already
    (a corridor narrower than ``2 d_sf``) does SPEC §2's least-violation fallback run over the
    interpolated rows as well, as it would over the beams of a finer scan of the same walls.

    Against the truth on the inserted bearing, the row assumes a straight segment between the
    two returns:

    - flat surface (the wall of SPEC §2): exact, whatever its incidence;
    - concave as seen from the vehicle (an inside corner, the inside of a curved wall): the
      surface between the returns lies behind the chord, the interpolated range is shorter
      than the true one and, ``b`` increasing in the range, the row is more conservative than
      the truth;
    - convex (an outside corner, a pillar, a sphere): the surface bulges in front of the chord
      by at most its sagitta, and there the row is less conservative than the truth, by the
      sagitta: ``c^2 / (8 R)`` for a curvature radius ``R`` and a chord ``c ~ rho g``, 7.6 mm
      for a 0.5 m pillar at 2 m seen every 5 degrees; the tip of a corner of apex angle
      ``alpha`` centred between two beams sticks out by ``(c/2) cot(alpha/2)`` (``c/2`` for a
      right angle). Without the row that bearing had no constraint at all, so the row is still
      closer to the truth than the boundary it adds to; what sticks out between two beams is
      what that beam spacing cannot see (an isolated point obstacle between two beams is
      invisible at any interpolation);
    - a depth step (the edge of a near object in front of a far surface): on the bearings
      between, the truth is either the far surface (behind the chord: conservative) or the
      near object reaching past its last return (the convex case).

    What is not bridged: a beam that is unknown (NaN, below ``range_min``, negative, or a
    dropout that took its neighbour's range), free (``+inf``) or a contact (``-inf`` or 0,
    whose extent is unknown) has no interpolated row on either side, and no row spans the
    blind arc of a scanner short of a full circle. So a doorway or gap that at least one beam
    sees through stays open, and a point obstacle alone on a beam between free beams gets no
    extra rows. A 3-D grid is interpolated along each of its elevation rows (in azimuth), not
    between rows. Gaps wider than ``DENSIFY_MAX_GAP_RAD`` (sparse range sensors) are left
    alone: two returns that far apart are rarely one flat surface, and the chord would be a
    guess rather than an interpolation.

    Cost: the bearings and weights are computed once per grid (cached); a build adds about
    20 us for a 72-beam scan (4x more measured rows at 5 degrees) and nothing for a grid of
    1 degree or finer, for which this returns None, as for one that would need more than
    ``DENSIFY_MAX_ROWS`` interpolated rows.
    """

    first: np.ndarray
    second: np.ndarray
    w1: np.ndarray
    w2: np.ndarray
    normals: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class _Layout:
    """What a boundary needs of a grid and the parameters alone, computed once per pair."""

    fill_beams: float
    unknown_b: float
    blind_normals: np.ndarray
    blind_rows: tuple[np.ndarray, np.ndarray, np.ndarray]
    table_edges: np.ndarray
    blind_bounds: np.ndarray
    el_edges: np.ndarray
    densify: _Densify | None = None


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
        # the blind arc at the beam spacing, no finer than DENSIFY_STEP_RAD (a 1-degree facet
        # sticks out 0.004 % past its bound; a crafted grid of tiny steps asks for millions)
        n = max(2, math.ceil(blind_width / max(step, DENSIFY_STEP_RAD)) + 1)
        arc = blind_start + np.linspace(0.0, blind_width, n)
    elif params.unknown == "sector":
        arc = centres
    else:
        arc = np.zeros(0)
    phi, theta = np.meshgrid(grid.elevation_rad, arc, indexing="ij")
    blind_b = params.v_max if params.unknown == "free" else unknown_b
    rows = grid.shape[0]
    blind_normals = eta(theta, phi).reshape(-1, 3)
    n_blind = blind_normals.shape[0]
    return _Layout(
        fill_beams=math.radians(params.unknown_fill_deg) / step if step > 0 else 0.0,
        unknown_b=unknown_b,
        blind_normals=blind_normals,
        blind_rows=merged_rows(blind_normals, np.full(n_blind, unknown_b),
                               np.full(n_blind, params.unknown_range_m), params.v_max),
        table_edges=np.tile(np.concatenate((edges, blind_edges[1:])), (rows, 1)),
        blind_bounds=np.full((rows, centres.size), blind_b),
        el_edges=grid.elevation_edges(),
        densify=_densify_layout(grid),
    )


@functools.lru_cache(maxsize=64)
def _densify_layout(grid: ScanGrid) -> _Densify | None:
    """The bearings inserted between adjacent beams of a coarse grid; None when there are none
    (every gap at most ``DENSIFY_STEP_RAD``, e.g. any scan of 1 degree or finer). The why,
    the range and the safety argument are :class:`_Densify`'s.
    """
    beams = grid.azimuth_rad.size
    if beams < 2:
        return None
    i1 = np.arange(beams - 1)
    i2 = i1 + 1
    if grid.full_circle:
        i1, i2 = np.append(i1, beams - 1), np.append(i2, 0)
    bearings = grid.bearings()
    e1, e2 = bearings[:, i1], bearings[:, i2]  # (rows, pairs, 3)
    gap = np.arccos(np.clip(np.einsum("rpk,rpk->rp", e1, e2), -1.0, 1.0))
    inserts = np.ceil(gap / DENSIFY_STEP_RAD * (1.0 - 1e-9)).astype(int) - 1
    inserts = np.where(gap <= DENSIFY_MAX_GAP_RAD * (1.0 + 1e-9), np.maximum(inserts, 0), 0)
    counts = inserts.reshape(-1)
    total = int(counts.sum())
    if total == 0 or total > DENSIFY_MAX_ROWS:
        return None
    pair = np.repeat(np.arange(counts.size), counts)
    k = 1 + np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    g = gap.reshape(-1)[pair]
    s = g * k / (counts[pair] + 1)
    w1, w2 = np.sin(g - s) / np.sin(g), np.sin(s) / np.sin(g)
    row = pair // i1.size
    first = row * beams + i1[pair % i1.size]
    second = row * beams + i2[pair % i1.size]
    flat = bearings.reshape(-1, 3)
    normals = w1[:, None] * flat[first] + w2[:, None] * flat[second]
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    out = _Densify(first, second, w1, w2, normals)
    for a in (first, second, w1, w2, normals):
        a.setflags(write=False)
    return out


def _densified_rows(
    dense: _Densify, scan: Scan, unknown: np.ndarray, vehicle_radius_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Normals and clearances of the interpolated rows whose two beams are both finite, known
    and positive (``unknown`` as the scan has it, before narrow dropouts took a neighbour)."""
    rho = scan.ranges_m.reshape(-1)
    ok = (rho > 0.0) & (rho < math.inf)  # NaN, +-inf, 0 and negative ranges are not
    if unknown.any():
        ok &= ~unknown.reshape(-1)  # below range_min
    inv = np.where(ok, 1.0 / np.maximum(rho, _TINY_RANGE_M), np.nan)
    inv_ins = dense.w1 * inv[dense.first] + dense.w2 * inv[dense.second]
    sel = inv_ins >= 0.0  # not NaN: both beams usable
    normals = dense.normals
    if not sel.all():
        normals, inv_ins = normals[sel], inv_ins[sel]
    lam = 1.0 / inv_ins
    if vehicle_radius_m:
        lam = np.maximum(lam - vehicle_radius_m, 0.0)
    return normals, lam


def _yield_to_beams(
    beam_normals: np.ndarray,
    beam_b: np.ndarray,
    normals: np.ndarray,
    bounds: np.ndarray,
    radius_mps: float,
    budget: Budget,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Bounds of the interpolated rows, raised where they would empty a set the beams' own rows
    leave non-empty, and which were raised (None when none was).

    Only called when some measured bound is negative (otherwise ``v = 0`` satisfies every
    row). If the beams and the interpolated rows together leave no velocity within
    ``|v| <= radius`` but the beams alone do, each interpolated row is raised to
    ``max(b_k, <eta_k, v0>)``, ``v0`` the least-norm velocity the beams allow (the set point of
    a zero command without interpolated rows): the set then holds ``v0`` and is still within
    the beams' own, so no beam's bound is ever traded for an interpolated one. When the beams
    alone conflict, nothing is raised: SPEC §2's least total squared violation then runs over
    every measured row, as it would for a finer scan of the same surfaces.
    """
    zero = np.zeros(3)
    _, _, ok = project_polytope_ball(
        zero, np.concatenate((beam_normals, normals)), np.concatenate((beam_b, bounds)),
        radius_mps, budget,
    )
    if ok:
        return bounds, None
    v0, _, ok_beams = project_polytope_ball(zero, beam_normals, beam_b, radius_mps, budget)
    if not ok_beams:
        return bounds, None
    raised = np.maximum(bounds, normals @ v0)
    return raised, raised > bounds


def _sector_normals(unknown: np.ndarray, grid: ScanGrid, budget: Budget) -> np.ndarray:
    """Policy "sector" inside the field of view: each wide unknown run is split into pieces no
    wider than 90 degrees holding an obstacle at ``unknown_range`` on their centre bearings."""
    step = grid.azimuth_step_rad
    az = grid.azimuth_rad
    out = []
    for j in np.flatnonzero(unknown.any(axis=1)):
        budget.pass_over(unknown.shape[1])
        starts, ends = runs(unknown[j])
        for s, e in zip(starts, ends, strict=True):
            out.append(eta(_pieces(az[s] - step / 2.0, (e - s) * step), grid.elevation_rad[j]))
    return np.concatenate(out).reshape(-1, 3) if out else np.zeros((0, 3))


class _Rows(NamedTuple):
    """A boundary's rows in parts (measured beams, interpolated, assumed), in that order."""

    normals: list[np.ndarray]
    bounds: list[np.ndarray]
    lams: list[np.ndarray]


def _measured_part(layout: _Layout, scan: Scan, beams: Beams, measured: MeasuredRows,
                   params: EbsmParams, budget: Budget
                   ) -> tuple[_Rows, int, np.ndarray | None]:
    """The measured rows: the beams' (merged, :func:`ebsm.coarsen.merged_rows`) and, on a
    coarse grid, the interpolated ones between adjacent returns (measured, never yielding to
    the assumed rows, but raised where they alone would empty the set: their ``yielded``);
    and the number of the beams' rows."""
    beam_normals, beam_bnd, beam_lam = merged_rows(
        measured.normals, measured.bounds_mps, measured.lambda_m, params.v_max)
    rows = _Rows([beam_normals], [beam_bnd], [beam_lam])
    if layout.densify is None or beam_lam.size <= 1:
        return rows, beam_lam.size, None
    extra_normals, extra_lam = _densified_rows(layout.densify, scan, beams.raw_unknown,
                                               params.vehicle_radius)
    if not extra_lam.size:
        return rows, beam_lam.size, None
    extra_b = signed_bound(extra_lam, params)
    extra_yielded = None
    if min(beam_bnd.min(), extra_b.min()) < 0.0:  # else v = 0 satisfies every row
        extra_b, extra_yielded = _yield_to_beams(beam_normals, beam_bnd, extra_normals,
                                                 extra_b, params.v_max, budget)
    rows.normals.append(extra_normals)
    rows.bounds.append(extra_b)
    rows.lams.append(extra_lam)
    return rows, beam_lam.size, extra_yielded


def _assumed_part(rows: _Rows, layout: _Layout, beams: Beams, bearings: np.ndarray,
                  grid: ScanGrid, params: EbsmParams, budget: Budget) -> np.ndarray:
    """Append the assumed rows of the unknown-bearing policy (the blind arc's and those of
    unknown beams: each bearing under ``strict``, each sector under ``sector``, none under
    ``free``) to ``rows``; returns the beams' bounds for the radial table (m/s)."""
    unknown = beams.unknown
    has_unknown = beams.unknown_count > 0
    beam_b = beams.bounds_mps
    if params.unknown == "free":
        return np.where(unknown, params.v_max, beam_b) if has_unknown else beam_b
    a_normals, a_bounds, a_lam = layout.blind_rows  # the assumed rows without unknown beams
    if has_unknown:
        beam_b = np.where(unknown, layout.unknown_b, beam_b)
        a_normals = np.concatenate((bearings[unknown] if params.unknown == "strict"
                                    else _sector_normals(unknown, grid, budget),
                                    layout.blind_normals))
        a_normals, a_bounds, a_lam = merged_rows(
            a_normals, np.full(a_normals.shape[0], layout.unknown_b),
            np.full(a_normals.shape[0], params.unknown_range_m), params.v_max)
    rows.normals.append(a_normals)
    rows.bounds.append(a_bounds)
    rows.lams.append(a_lam)
    return beam_b


def build_boundary(scan: Scan, params: EbsmParams, budget: Budget | None = None) -> Boundary:
    """The boundary of a scan under the unknown-bearing policy of ``params`` (SPEC §2).

    Its cost is bounded by construction: at most ``MAX_SET_ROWS`` measured and as many
    assumed rows (:func:`ebsm.coarsen.merged_rows`), and every pass and projection paid from
    ``budget`` (a fresh :class:`~ebsm.budget.Budget` when None); a scan that would overrun it
    raises :class:`~ebsm.budget.OverBudgetError`.
    """
    budget = Budget() if budget is None else budget
    grid = scan.grid
    layout = _layout(grid, params)
    budget.spend(BEAM_UNITS * grid.size + 8 * CALL_UNITS)  # the per-beam part below
    beams = beam_bounds(scan.ranges_m, scan.range_min_m, params.vehicle_radius, params.d_sf,
                        params.v_max, params.retreat_cap, layout.fill_beams, grid.full_circle)
    bearings = grid.bearings()
    measured = measured_rows(bearings, beams)
    rows, n_beams, extra_yielded = _measured_part(layout, scan, beams, measured, params, budget)
    n_measured = sum(lam.size for lam in rows.lams)
    beam_b = _assumed_part(rows, layout, beams, bearings, grid, params, budget)
    nearest_lambda, nearest_bearing = _nearest(measured)
    normals_all, bounds_all, lam_all = (np.concatenate(x) if len(x) > 1 else x[0]
                                        for x in (rows.normals, rows.bounds, rows.lams))
    assumed = np.zeros(bounds_all.size, dtype=bool)
    assumed[n_measured:] = True
    yielded = np.zeros(bounds_all.size, dtype=bool)
    if n_measured < bounds_all.size and bounds_all.min() < 0.0:
        relaxed = relax_soft(normals_all, bounds_all, params.v_max, assumed, budget)
        yielded = relaxed > bounds_all
        bounds_all = relaxed
    if extra_yielded is not None:
        yielded[n_beams:n_measured] |= extra_yielded
    table = RadialTable(
        *merged_sectors(layout.table_edges, np.concatenate((beam_b, layout.blind_bounds), axis=1)),
        layout.el_edges,
        grid.planar,
    )
    prepared = (admissible_set(normals_all, bounds_all, params.v_max, assumed, unit=True,
                               budget=budget)
                if params.shape == "halfspace" else None)
    boundary = Boundary(
        params=params,
        normals=normals_all,
        bounds_mps=bounds_all,
        assumed=assumed,
        lambda_m=lam_all,
        radial=table,
        radius_mps=params.v_max,
        yielded=yielded,
        nearest_lambda_m=nearest_lambda,
        nearest_bearing=nearest_bearing,
        rejected=beams.rejected,
        prepared=prepared,
    )
    if prepared is None:  # settled now, not in the first tick that uses it
        _ = boundary.no_approach
    return boundary


def _nearest(measured: MeasuredRows) -> tuple[float, np.ndarray]:
    """The smallest clearance of a scan and its bearing; equally near returns (within 1e-9
    relative) give the direction of their mean bearing (the first of them when they cancel),
    so no tie is broken by beam order."""
    lam = measured.nearest_m
    if not math.isfinite(lam):
        return lam, np.array([1.0, 0.0, 0.0])
    first = measured.normals[measured.first_tied]
    if measured.tied == 1:
        return lam, first
    sx, sy, sz = measured.tied_sum
    norm = math.sqrt(sx * sx + sy * sy + sz * sz)
    return lam, (np.array([sx / norm, sy / norm, sz / norm]) if norm > 1e-9 else first)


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
