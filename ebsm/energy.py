"""The energies of the method and the signed permissible speed per bearing (Eq. 2-5, 29)."""

from __future__ import annotations

import numpy as np

from ebsm.params import EbsmParams


def potential_ratio(lambda_m: np.ndarray, d_sf_m: float) -> np.ndarray:
    """``r = (2 d_sf / (lambda + d_sf))^2``, the potential energy in units of ``E_max`` (Eq. 2).

    ``lambda = +inf`` (free) gives 0, ``lambda = 0`` gives the maximum 4.
    """
    lam = np.asarray(lambda_m, dtype=float)
    return np.square(2.0 * d_sf_m / (lam + d_sf_m))


def potential_energy(lambda_m: np.ndarray, params: EbsmParams) -> np.ndarray:
    """``E_p`` in joules for clearances ``lambda_m`` (Eq. 2)."""
    return potential_ratio(lambda_m, params.d_sf) * params.e_max


def permissible_kinetic_energy(lambda_m: np.ndarray, params: EbsmParams) -> np.ndarray:
    """``Ek_hat = |E_max - E_p|`` in joules (Eq. 5)."""
    return np.abs(params.e_max - potential_energy(lambda_m, params))


def desired_energy(v_ref: np.ndarray, params: EbsmParams) -> float:
    """``E_d = 1/2 m |v_ref|^2`` in joules, the user's desired kinetic energy (Eq. 4)."""
    v = np.asarray(v_ref, dtype=float)
    return 0.5 * params.mass * float(v @ v)


def signed_bound(lambda_m: np.ndarray, params: EbsmParams) -> np.ndarray:
    """Signed permissible speed ``b_i`` along each bearing, m/s (SPEC §2).

    ``+v_max sqrt(1 - r)`` outside ``d_sf`` (approach allowed up to that speed) and
    ``-min(v_max sqrt(r - 1), retreat cap)`` inside it (the excess potential drives the vehicle
    away, Eq. 6 second case); ``|b_i| = sqrt(2 Ek_hat_i / m)``.
    """
    r = potential_ratio(lambda_m, params.d_sf)
    speed = params.v_max * np.sqrt(np.abs(1.0 - r))
    return np.where(r <= 1.0, speed, -np.minimum(speed, params.retreat_cap))


def edkb(bound_mps: np.ndarray, k_s_m_per_mps: float) -> np.ndarray:
    """The energy-based dynamic kinesthetic boundary ``beta = k_s b`` in metres (Eq. 29)."""
    return k_s_m_per_mps * np.asarray(bound_mps, dtype=float)
