"""Baseline safety filters compared with EBSM in the ``safety`` benchmark (SPEC §8).

The linear control barrier function keeps ``<v, eta_i> <= alpha (lambda_i - d_sf)`` for every
bearing and ``|v| <= v_max``, and projects the command onto that set with the same exact
projector as the halfspace shape, so the two differ only in the bound per bearing: EBSM's
``b_i`` comes from the energies (Eq. 2-5), the CBF's grows linearly with the clearance.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ebsm.boundary import Boundary
from ebsm.energy import desired_energy, potential_ratio
from ebsm.modulation import Modulation
from ebsm.projection import project_halfspace

Modulator = Callable[[np.ndarray, Boundary], Modulation]


def default_alpha_per_s(v_max_mps: float, d_sf_m: float) -> float:
    """``alpha = v_max / d_sf`` (1/s): the CBF allows full speed toward a return ``2 d_sf``
    away, where EBSM allows ``v_max sqrt(1 - (2/3)^2) ~ 0.75 v_max``."""
    return v_max_mps / d_sf_m


def linear_cbf_bounds(boundary: Boundary, alpha_per_s: float) -> np.ndarray:
    """Bounds ``alpha (lambda_i - d_sf)`` (m/s) of every constraint row of ``boundary``.

    The rows are the boundary's own (every finite return, plus the assumed obstacles of the
    unknown-bearing policy), so both filters see exactly the same scan.
    """
    return alpha_per_s * (boundary.lambda_m - boundary.params.d_sf)


def modulate_linear_cbf(v_ref: np.ndarray, boundary: Boundary, alpha_per_s: float) -> Modulation:
    """The linear-CBF set point: ``argmin |v - v_ref|`` over ``<v, eta_i> <= alpha (lambda_i -
    d_sf)``, ``|v| <= v_max`` (m/s, body frame, 3 components), with EBSM's fallbacks when the
    set is empty (assumed rows yield first). Energies are those of EBSM's binding bearing."""
    x = np.asarray(v_ref, dtype=float).reshape(3)
    if not np.all(np.isfinite(x)):
        x = np.zeros(3)
    params = boundary.params
    b = linear_cbf_bounds(boundary, alpha_per_s)
    keep = b < boundary.radius_mps
    p = project_halfspace(x, boundary.normals[keep], b[keep], boundary.radius_mps,
                          boundary.assumed[keep])
    e_p = float(potential_ratio(np.array(boundary.nearest_lambda_m), params.d_sf)) * params.e_max
    active = tuple(int(i) for i in np.flatnonzero(keep)[list(p.active)])
    return Modulation(
        v_star=p.point,
        status=p.status,
        active=active,
        e_p=e_p,
        e_k_hat=abs(params.e_max - e_p),
        e_d=desired_energy(x, params),
    )


def linear_cbf(alpha_per_s: float) -> Modulator:
    """A modulator ``(v_ref, boundary) -> Modulation`` for the linear CBF with this ``alpha``."""

    def modulator(v_ref: np.ndarray, boundary: Boundary) -> Modulation:
        return modulate_linear_cbf(v_ref, boundary, alpha_per_s)

    return modulator
