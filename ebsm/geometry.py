"""Bearings and scan grids in the vehicle's body frame (x forward, y left, z up)."""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

TWO_PI = 2.0 * math.pi


def eta(theta_rad: np.ndarray | float, phi_rad: np.ndarray | float) -> np.ndarray:
    """Unit bearing vectors for azimuth ``theta`` and elevation ``phi`` (Eq. 1), shape (..., 3)."""
    theta = np.asarray(theta_rad, dtype=float)
    phi = np.asarray(phi_rad, dtype=float)
    cphi = np.cos(phi)
    return np.stack(
        np.broadcast_arrays(np.cos(theta) * cphi, np.sin(theta) * cphi, np.sin(phi)), -1
    )


def azimuth_elevation(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Azimuth in [-pi, pi) and elevation in [-pi/2, pi/2] of vectors ``v`` (..., 3), radians."""
    v = np.asarray(v, dtype=float)
    az = np.arctan2(v[..., 1], v[..., 0])
    el = np.arctan2(v[..., 2], np.hypot(v[..., 0], v[..., 1]))
    return wrap_angle(az), el


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to [-pi, pi), radians."""
    return (np.asarray(a, dtype=float) + math.pi) % TWO_PI - math.pi


def spread(fov_rad: float, count: int, full_circle_spacing: bool) -> np.ndarray:
    """``count`` angles spread evenly over ``fov_rad`` centred on zero, ends inclusive.

    A full circle (``full_circle_spacing``) instead spaces them ``2 pi / count`` apart from
    ``-pi``, as a 360-degree LaserScan does, so that no bearing is duplicated.
    """
    if count <= 1:
        return np.zeros(max(count, 0))
    if full_circle_spacing:
        return -math.pi + np.arange(count) * (TWO_PI / count)
    return np.linspace(-fov_rad / 2.0, fov_rad / 2.0, count)


FULL_CIRCLE_TOL_RAD = 1e-5
"""Azimuth sectors this close to a whole turn cover it (float32 angles on the wire)."""


@dataclasses.dataclass(frozen=True, eq=False)
class ScanGrid:
    """Beam directions of a scan: an azimuth x elevation grid of beam centres.

    ``azimuth_rad`` (ascending, within [-pi, pi)) and ``elevation_rad`` (ascending) are the
    beam-centre angles; each beam covers the angular sector half a spacing either side of its
    centre. A planar scan has one row at elevation 0 and covers no elevation band.
    """

    azimuth_rad: np.ndarray
    elevation_rad: np.ndarray

    @staticmethod
    def from_fov(
        fov_deg: float = 270.0, beams: int = 1081, rows: int = 1, fov_el_deg: float = 0.0
    ) -> ScanGrid:
        """The grid of a scanner with the given fields of view, centred on +x and the horizon."""
        full = fov_deg >= 360.0 - 1e-9
        az = spread(math.radians(min(fov_deg, 360.0)), beams, full)
        el = spread(math.radians(fov_el_deg), rows, False) if rows > 1 else np.zeros(1)
        return ScanGrid(az, el)

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, beams per row)."""
        return (self.elevation_rad.size, self.azimuth_rad.size)

    @property
    def size(self) -> int:
        """Number of beams."""
        return self.azimuth_rad.size * self.elevation_rad.size

    @property
    def planar(self) -> bool:
        """True for a single row at the horizon (a 2-D scanner)."""
        return self.elevation_rad.size == 1

    @functools.cached_property
    def azimuth_step_rad(self) -> float:
        """Spacing of beam centres in azimuth (the full circle for a single beam)."""
        a = self.azimuth_rad
        return float(np.median(np.diff(a))) if a.size > 1 else TWO_PI

    @functools.cached_property
    def elevation_step_rad(self) -> float:
        """Spacing of rows in elevation; 0 for a planar grid."""
        e = self.elevation_rad
        return float(np.median(np.diff(e))) if e.size > 1 else 0.0

    @functools.cached_property
    def full_circle(self) -> bool:
        """True when the azimuth sectors cover the whole circle, to within ``FULL_CIRCLE_TOL_RAD``
        (a grid that crossed a wire as float32 angles falls short of 2 pi by ~1e-7 rad; that
        is no blind sector)."""
        return self.azimuth_rad.size * self.azimuth_step_rad >= TWO_PI - FULL_CIRCLE_TOL_RAD

    @functools.cached_property
    def _azimuth_edges(self) -> np.ndarray:
        a = self.azimuth_rad
        h = self.azimuth_step_rad / 2.0
        mids = (a[1:] + a[:-1]) / 2.0
        edges = np.concatenate(([a[0] - h], mids, [a[-1] + h]))
        edges.setflags(write=False)
        return edges

    @functools.cached_property
    def _bearings(self) -> np.ndarray:
        phi, theta = np.meshgrid(self.elevation_rad, self.azimuth_rad, indexing="ij")
        b = eta(theta, phi)
        b.setflags(write=False)
        return b

    def azimuth_edges(self) -> np.ndarray:
        """Sector edges in azimuth, shape (beams + 1,), radians (may extend past +-pi)."""
        return self._azimuth_edges

    def elevation_edges(self) -> np.ndarray:
        """Sector edges in elevation, shape (rows + 1,), radians; [0, 0] for a planar grid."""
        e = self.elevation_rad
        h = self.elevation_step_rad / 2.0
        mids = (e[1:] + e[:-1]) / 2.0
        return np.concatenate(([e[0] - h], mids, [e[-1] + h]))

    def bearings(self) -> np.ndarray:
        """Unit bearing of every beam, row-major (rows, beams, 3); read-only, cached."""
        return self._bearings

    def beam_index(self, az_rad: np.ndarray, el_rad: np.ndarray) -> np.ndarray:
        """Flat index of the beam whose sector holds each bearing, -1 where none does."""
        az = wrap_angle(az_rad)
        edges = self.azimuth_edges()
        a0 = edges[0]
        rel = (az - a0) % TWO_PI
        col = np.searchsorted(edges - a0, rel, side="right") - 1
        col = np.where(self.full_circle, np.minimum(col, self.azimuth_rad.size - 1), col)
        ok_az = (col >= 0) & (col < self.azimuth_rad.size)
        if self.planar:
            row = np.zeros_like(col)
            ok_el = np.abs(np.asarray(el_rad)) <= 1e-9
        else:
            e_edges = self.elevation_edges()
            row = np.searchsorted(e_edges, el_rad, side="right") - 1
            row = np.where(np.asarray(el_rad) == e_edges[-1], row - 1, row)
            ok_el = (row >= 0) & (row < self.elevation_rad.size)
        ok = ok_az & ok_el
        return np.where(ok, row * self.azimuth_rad.size + col, -1)
