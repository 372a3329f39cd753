"""How far the admissible set reaches along given directions: the E-DKB's extent, which the
console draws and the recorder keeps (Eq. 29 maps it to joystick deflection by ``k_s``)."""

from __future__ import annotations

import numpy as np

from ebsm.boundary import Boundary, radial_bounds_mps

FACING = 1e-12
"""Rows whose normal makes ``a.u`` below this with a direction do not bound it."""


def halfspace_extent_mps(boundary: Boundary, u: np.ndarray) -> np.ndarray:
    """``max t`` with ``t u`` in ``V`` along unit directions ``u`` (K, 3), m/s, not yet capped:
    ``min b_i / (a_i.u)`` over the rows facing ``u``. Rows with ``b_i > 0`` bound it by
    ``1 / max (a_i / b_i).u`` (one product, no division of a K x M array); the few with
    ``b_i <= 0`` (inside ``d_sf``) are taken row by row."""
    a, b = boundary.normals, boundary.bounds_mps
    t = np.full(u.shape[0], np.inf)
    pos = b > 0.0
    if pos.any():
        s = (u @ (a[pos] / b[pos, None]).T).max(axis=1)
        with np.errstate(divide="ignore"):
            t = np.where(s > 0.0, 1.0 / s, np.inf)
    if not pos.all():
        c = u @ a[~pos].T
        ratio = np.full(c.shape, np.inf)
        facing = c > FACING
        ratio[facing] = np.broadcast_to(b[~pos], c.shape)[facing] / c[facing]
        t = np.minimum(t, ratio.min(axis=1))
    return t


def extent_mps(boundary: Boundary, u: np.ndarray) -> np.ndarray:
    """``max t`` with ``t u`` in ``V`` along unit directions ``u`` (K, 3), m/s, within
    ``[-r, r]`` (``r`` the boundary's radius; negative where the origin itself is outside,
    inside ``d_sf``): halfspace by the rows, radial by its table (Eq. 6)."""
    radius = boundary.radius_mps
    if boundary.params.shape == "radial":
        t = radial_bounds_mps(boundary.radial, u, radius)
    elif boundary.normals.shape[0]:
        t = halfspace_extent_mps(boundary, u)
    else:
        t = np.full(u.shape[0], radius)
    return np.clip(t, -radius, radius)
