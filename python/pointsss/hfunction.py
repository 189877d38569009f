"""Chandrasekhar's H-function of isotropic scattering and the angular factors of the "mc" profile.

A semi-infinite medium of isotropic scattering (single-scattering albedo ``alpha``) under a matched
boundary (eta 1) reflects light with the BRDF (Chandrasekhar 1960, ch. IV)

    f_r(mu, mu0) = alpha H(mu) H(mu0) / (4 pi (mu + mu0)),

H the solution of 1 / H(mu) = sqrt(1 - alpha) + (alpha / 2) Int_0^1 mu' H(mu') / (mu + mu') dmu'.
Integrating over the exit hemisphere with that identity gives the directional-hemispherical
reflectance A(mu0) = 1 - H(mu0) sqrt(1 - alpha): A(1) is the total the mc profile's table holds
(normal incidence), and it rises towards grazing incidence.

The mc profile spreads light as if it entered at normal incidence and leaves it as if it left a
Lambertian surface. Its two angular factors correct both, per channel:

- ``incidence_factor(albedo, mu0)`` = A(mu0) / A(1): light arriving at cosine mu0 counts as that
  much light at normal incidence (1 at mu0 = 1);
- ``exit_factor(albedo, mu)``: the radiance leaving at cosine mu under normal incidence,
  H(mu) / (1 + mu), normalised so that Int 2 mu f dmu = 1 (Lambert is 1 everywhere).

``albedo`` is the mc profile's albedo, the total reflectance at normal incidence A(1) in [0, 1);
its single-scattering albedo comes from inverting A(1) = 1 - H(1) sqrt(1 - alpha). H is computed
once (Nystroem method on Gauss-Legendre nodes, solved by Newton's method for every albedo of the
grid at once) and tabulated over s = sqrt(1 - alpha) x mu in memory; the factors interpolate
bilinearly. The product of the two is exact at normal incidence or normal exit; elsewhere
f_r's 1 / (mu + mu0) does not factor (on the mirror diagonal mu = mu0 the product is 1.3 % high
at 30 degrees, 2.7 % low at 60 and 22 % low at 75 for alpha 0.8).

What the product misses is

- ``reflection_factor(albedo, mu0, mu)`` = kappa(mu0, mu) = [H(mu0) A(1) / (A(mu0) H(1))] (1 + mu) / (mu0 + mu),

the exact f_r over f_in(mu0) f_out(mu) (1 at mu0 = 1), and ``exact_incidence_factor(albedo, mu0, mu)`` =
f_in kappa = [H(mu0) / H(1)] (1 + mu) / (mu0 + mu) is the weight that turns each light's irradiance into
the normal-incidence light whose exit factor at mu gives the exact reflection.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from pointsss.errors import InputError

#: Gauss-Legendre nodes on [0, 1] of the Nystroem solution
QUADRATURE_NODES = 64
#: the table's grids: s = sqrt(1 - alpha) and mu, uniform on [0, 1]
S_NODES = 129
MU_NODES = 257
_TOLERANCE = 1e-14
#: the smallest mu0 + mu exact_incidence_factor divides by (both cosines grazing)
_MIN_COSINE_SUM = 1e-6


def _quadrature() -> tuple[np.ndarray, np.ndarray]:
    x, w = np.polynomial.legendre.leggauss(QUADRATURE_NODES)
    return 0.5 * (x + 1.0), 0.5 * w


def h_function(alpha: Any, mu: Any) -> np.ndarray:
    """H(alpha, mu) of isotropic scattering: (len(alpha), len(mu)), alpha in [0, 1], mu in [0, 1]."""
    a = np.atleast_1d(np.asarray(alpha, np.float64))
    m = np.atleast_1d(np.asarray(mu, np.float64))
    if not (np.isfinite(a).all() and ((a >= 0) & (a <= 1)).all()):
        raise InputError("alpha (single-scattering albedo) must lie in [0, 1]")
    if not (np.isfinite(m).all() and ((m >= 0) & (m <= 1)).all()):
        raise InputError("mu (a cosine) must lie in [0, 1]")
    x, w = _quadrature()
    s = np.sqrt(1.0 - a)[:, None]
    kernel = (w * x)[None, :] / (x[:, None] + x[None, :])  # (node, node')
    # Newton's method on G(h) = h (s + (alpha/2) K h) - 1, all albedos at once (plain iteration
    # crawls as alpha -> 1)
    h = np.ones((a.size, x.size))
    half = 0.5 * a[:, None]
    for _ in range(100):
        kh = h @ kernel.T
        g = h * (s + half * kh) - 1.0
        if np.max(np.abs(g)) < _TOLERANCE:
            break
        jac = half[:, :, None] * h[:, :, None] * kernel[None, :, :]
        idx = np.arange(x.size)
        jac[:, idx, idx] += s + half * kh
        h = h - np.linalg.solve(jac, g[:, :, None])[:, :, 0]
    at = (w * x)[None, :] / (m[:, None] + x[None, :])  # (mu, node')
    with np.errstate(divide="ignore", invalid="ignore"):
        out = 1.0 / (s + 0.5 * a[:, None] * (h @ at.T))
    return out


@functools.lru_cache(maxsize=1)
def _tables() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """s grid, A(1) on it (increasing as s falls), mu grid, f_in, f_out and H(mu) / H(1) on (s, mu)."""
    s = np.linspace(0.0, 1.0, S_NODES)
    mu = np.linspace(0.0, 1.0, MU_NODES)
    alpha = 1.0 - s * s
    h = h_function(alpha, mu)  # (s, mu)
    refl = 1.0 - h * s[:, None]  # A(mu) per s
    a1 = refl[:, -1]
    x, w = _quadrature()
    hq = h_function(alpha, x)
    with np.errstate(divide="ignore", invalid="ignore"):
        f_in = refl / a1[:, None]
        f_out = (h / (1.0 + mu)) / (2.0 * (hq * (w * x / (1.0 + x))).sum(axis=1))[:, None]
    # alpha -> 0 (s = 1): single scattering, A(mu0) ~ (alpha / 2)(1 - mu0 ln(1 + 1/mu0)) and H -> 1
    with np.errstate(divide="ignore", invalid="ignore"):
        single = np.where(mu > 0, 1.0 - mu * np.log1p(1.0 / np.where(mu > 0, mu, 1.0)), 1.0)
    f_in[-1] = single / single[-1]
    f_out[-1] = (1.0 / (1.0 + mu)) / (2.0 * (w * x / (1.0 + x)).sum())
    h_ratio = h / h[:, -1:]
    return s, a1, mu, f_in, f_out, h_ratio


def single_scattering_albedo(albedo: Any) -> np.ndarray:
    """The alpha whose half-space reflects ``albedo`` = A(1) at normal incidence (same shape)."""
    s, a1 = _tables()[:2]
    a = _checked_albedo(albedo)
    ss = np.interp(a, a1[::-1], s[::-1])
    return 1.0 - ss * ss


def _checked_albedo(albedo: Any) -> np.ndarray:
    a = np.asarray(albedo, np.float64)
    if not (np.isfinite(a).all() and ((a >= 0) & (a < 1)).all()):
        raise InputError("albedo (total reflectance at normal incidence) must lie in [0, 1)")
    return a


def _lookup(table: np.ndarray, albedo: Any, mu: Any) -> np.ndarray:
    """Bilinear in (s, mu); the albedo's position along s is found once per albedo, not per cosine."""
    s, a1, mus = _tables()[:3]
    a = _checked_albedo(albedo)
    m = np.clip(np.nan_to_num(np.asarray(mu, np.float64), nan=0.0), 0.0, 1.0)
    # fractional index along s (A(1) falls as s rises) and along mu
    fs = np.interp(a, a1[::-1], np.arange(s.size)[::-1].astype(np.float64))
    fm = m * (mus.size - 1)
    i = np.minimum(fs.astype(np.int64), s.size - 2)
    j = np.minimum(fm.astype(np.int64), mus.size - 2)
    ts, tm = fs - i, fm - j
    flat = table.ravel()
    row = i * mus.size  # broadcasts against j below
    lo = (1 - tm) * flat[row + j] + tm * flat[row + j + 1]
    hi = (1 - tm) * flat[row + mus.size + j] + tm * flat[row + mus.size + j + 1]
    return (1 - ts) * lo + ts * hi


def incidence_factor(albedo: Any, mu0: Any) -> np.ndarray:
    """A(mu0) / A(1) for the half-space whose normal-incidence total is ``albedo`` (broadcast)."""
    return _lookup(_tables()[3], albedo, mu0)


def exit_factor(albedo: Any, mu: Any) -> np.ndarray:
    """The radiance leaving at cosine ``mu`` under normal incidence, relative to Lambert's (broadcast):
    H(mu) / (1 + mu) normalised to a cosine-weighted hemisphere integral of 1."""
    return _lookup(_tables()[4], albedo, mu)


def _cosines(mu0: Any, mu: Any) -> tuple[np.ndarray, np.ndarray]:
    m0 = np.clip(np.nan_to_num(np.asarray(mu0, np.float64), nan=0.0), 0.0, 1.0)
    m = np.clip(np.nan_to_num(np.asarray(mu, np.float64), nan=0.0), 0.0, 1.0)
    return m0, m


def exact_incidence_factor(albedo: Any, mu0: Any, mu: Any) -> np.ndarray:
    """[H(mu0) / H(1)] (1 + mu) / (mu0 + mu) (broadcast): light arriving at cosine ``mu0`` weighted so
    that, times exit_factor(albedo, mu), it reflects the half-space's exact radiance towards cosine ``mu``
    (incidence_factor x reflection_factor). Where mu0 and mu both vanish it takes mu0 + mu = 1e-6."""
    m0, m = _cosines(mu0, mu)
    return _lookup(_tables()[5], albedo, m0) * (1.0 + m) / np.maximum(m0 + m, _MIN_COSINE_SUM)


def reflection_factor(albedo: Any, mu0: Any, mu: Any) -> np.ndarray:
    """kappa(mu0, mu) (broadcast): the half-space's exact reflection over the product
    incidence_factor(albedo, mu0) x exit_factor(albedo, mu); 1 at mu0 = 1."""
    m0, _ = _cosines(mu0, mu)
    f_in = incidence_factor(albedo, m0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(f_in > 0, exact_incidence_factor(albedo, mu0, mu) / np.where(f_in > 0, f_in, 1.0), 1.0)


def directional_reflectance(alpha: Any, mu0: Any) -> np.ndarray:
    """A(alpha, mu0) = 1 - H(alpha, mu0) sqrt(1 - alpha): (len(alpha), len(mu0))."""
    a = np.atleast_1d(np.asarray(alpha, np.float64))
    return 1.0 - h_function(a, mu0) * np.sqrt(1.0 - a)[:, None]


__all__ = ["directional_reflectance", "exact_incidence_factor", "exit_factor", "h_function", "incidence_factor",
           "reflection_factor", "single_scattering_albedo"]
