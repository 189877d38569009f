"""Exact Fresnel transmittance of a smooth dielectric boundary, unpolarised light.

Light arrives from outside (index 1) onto a medium of relative index `eta`
(DESIGN §2: the irradiance stored is the one transmitted into the surface).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np

# Gauss-Legendre nodes for the hemispherical average; F_t is smooth in cos θ,
# 64 nodes reach float64 round-off for 1 ≤ η ≤ 3.
_HEMI_NODES = 64


def fresnel_transmittance(eta: Any, cos_theta: Any) -> np.ndarray:
    """1 − F_r for unpolarised light at incidence cos θ (clamped to [0, 1]).

    F_r = (r_s² + r_p²)/2 with r_s = (cos θi − η cos θt)/(cos θi + η cos θt),
    r_p = (η cos θi − cos θt)/(η cos θi + cos θt) and Snell's sin θt = sin θi/η.
    Gives 1 − ((η−1)/(η+1))² at normal incidence, 0 at grazing and under total
    internal reflection (η < 1), 1 for η = 1. Broadcasts eta against cos_theta.
    """
    eta = np.asarray(eta, dtype=np.float64)
    ci = np.clip(np.asarray(cos_theta, dtype=np.float64), 0.0, 1.0)
    eta, ci = np.broadcast_arrays(eta, ci)
    sin2_t = (1.0 - ci * ci) / (eta * eta)
    tir = sin2_t >= 1.0
    ct = np.sqrt(np.clip(1.0 - sin2_t, 0.0, 1.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        rs = (ci - eta * ct) / (ci + eta * ct)
        rp = (eta * ci - ct) / (eta * ci + ct)
    fr = 0.5 * (rs * rs + rp * rp)
    ft = np.where(tir | ~np.isfinite(fr), 0.0, 1.0 - fr)
    return np.clip(ft, 0.0, 1.0)


@lru_cache(maxsize=256)
def _hemi_avg(eta: float) -> float:
    x, w = np.polynomial.legendre.leggauss(_HEMI_NODES)
    mu = 0.5 * (x + 1.0)  # cos θ on (0, 1)
    return float(np.sum(0.5 * w * 2.0 * mu * fresnel_transmittance(eta, mu)))


def fresnel_transmittance_hemispherical(eta: Any) -> np.ndarray:
    """Cosine-weighted hemispherical average 2∫₀¹ F_t(η, μ) μ dμ (uniform diffuse incidence)."""
    eta = np.asarray(eta, dtype=np.float64)
    flat = np.array([_hemi_avg(float(e)) for e in eta.ravel()])
    return flat.reshape(eta.shape)
