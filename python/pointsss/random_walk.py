"""Monte Carlo transport of our own, the reference the "mc" profile is tabulated from.

``simulate(albedo, photons, seed)`` walks photons of a pencil beam (normal incidence unless told)
through a semi-infinite, homogeneous medium (the numerical core,
pointsss/random_walk.h): free paths exp(-s) in mean free paths 1/sigma_t,
scattering with probability ``albedo`` = sigma_s / sigma_t at each collision,
isotropic or Henyey-Greenstein ``g``, leaving through the surface; ``eta`` > 1
reflects a photon at the surface back in with the dielectric Fresnel
reflectance. Rd counts the photons that leave per photon that entered: the
entry's Fresnel transmission is the lighting's, as for the other profiles.
Results depend on the seed alone, not on the thread count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from pointsss import _core
from pointsss.errors import InputError

#: radial bin edges, mean free paths: [0, 1e-3) and then 16 bins a decade up to 1e5
DEFAULT_EDGES = np.concatenate([[0.0], np.logspace(-3.0, 5.0, 8 * 16 + 1)])
#: a photon still inside after this many collisions is counted as lost (albedo 1 walks can be very long)
DEFAULT_MAX_COLLISIONS = 100_000_000
MAX_PHOTONS = 10**11


@dataclass(frozen=True)
class WalkResult:
    """Photon counts of one medium. Radii in mean free paths; Rd per mfp squared, per incident photon."""

    albedo: float
    photons: int
    seed: int
    g: float
    eta: float
    edges: np.ndarray       # (K+1,) radial bin edges
    single: np.ndarray      # (K,) photons leaving in each bin after one collision
    multiple: np.ndarray    # (K,) ... after more than one
    beyond_single: int      # leaving beyond the last edge
    beyond_multiple: int
    absorbed: int
    lost: int               # still inside after max_collisions
    collisions: int         # summed over all photons
    angle: np.ndarray       # (B,) photons per bin of the exit cosine over [0, 1]

    @property
    def area(self) -> np.ndarray:
        """(K,) the annuli's areas, mfp squared."""
        return math.pi * (self.edges[1:] ** 2 - self.edges[:-1] ** 2)

    @property
    def rd_single(self) -> np.ndarray:
        """(K,) single-scattering Rd, the mean over each annulus."""
        return self.single / (self.photons * self.area)

    @property
    def rd_multiple(self) -> np.ndarray:
        """(K,) multiple-scattering Rd, the mean over each annulus."""
        return self.multiple / (self.photons * self.area)

    @property
    def rd(self) -> np.ndarray:
        """(K,) Rd, the mean over each annulus."""
        return self.rd_single + self.rd_multiple

    @property
    def exited(self) -> int:
        return int(self.single.sum() + self.multiple.sum() + self.beyond_single + self.beyond_multiple)

    @property
    def total(self) -> float:
        """Total diffuse reflectance: the fraction of photons that leave."""
        return self.exited / self.photons

    @property
    def total_single(self) -> float:
        return (int(self.single.sum()) + self.beyond_single) / self.photons

    @property
    def total_multiple(self) -> float:
        return (int(self.multiple.sum()) + self.beyond_multiple) / self.photons

    @property
    def total_stderr(self) -> float:
        """The total's standard error (binomial)."""
        p = self.total
        return math.sqrt(max(p * (1.0 - p), 0.0) / self.photons)

    @property
    def exit_cosine_pdf(self) -> np.ndarray:
        """(B,) density of the exit cosine (outside) over [0, 1] among the photons that leave."""
        b = self.angle.size
        return self.angle * b / max(int(self.angle.sum()), 1)


def _number(value: Any, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} is not a number: {value!r}") from None
    if not math.isfinite(v):
        raise InputError(f"{name} is not finite ({v})")
    return v


def _integer(value: Any, name: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InputError(f"{name} must be an integer, got {value!r}")
    if not lo <= int(value) <= hi:
        raise InputError(f"{name} must lie in [{lo}, {hi}], got {value}")
    return int(value)


def checked_edges(edges: Any) -> np.ndarray:
    e = np.ascontiguousarray(np.asarray(edges, dtype=np.float64).reshape(-1))
    if e.size < 2 or e[0] != 0.0 or not np.all(np.isfinite(e)) or np.any(np.diff(e) <= 0.0):
        raise InputError("edges must start at 0 and increase, finite, at least two (radii in mean free paths)")
    return e


def simulate(albedo: float, photons: int, seed: int = 1, *, edges: Any = None, g: float = 0.0, eta: float = 1.0,
             angle_bins: int = 0, max_collisions: int = DEFAULT_MAX_COLLISIONS, threads: int = 0,
             incidence_cosine: float = 1.0) -> WalkResult:
    """Walk ``photons`` photons through the medium of single-scattering ``albedo`` (see the module).
    ``incidence_cosine``: the beam's cosine to the normal outside (1, normal incidence, is what the profile
    table holds; an oblique beam's radial tallies average over the azimuth)."""
    a = _number(albedo, "albedo")
    if not 0.0 <= a <= 1.0:
        raise InputError(f"albedo (single-scattering, sigma_s / sigma_t) must lie in [0, 1], got {a}")
    n = _integer(photons, "photons", 1, MAX_PHOTONS)
    s = _integer(seed, "seed", 0, 2**64 - 1)
    gg = _number(g, "g")
    if not -1.0 < gg < 1.0:
        raise InputError(f"g (Henyey-Greenstein asymmetry) must lie in (-1, 1), got {gg}")
    e_ = _number(eta, "eta")
    if not 1.0 <= e_ <= 3.0:
        raise InputError(f"eta must lie in [1, 3], got {e_}")
    ed = checked_edges(DEFAULT_EDGES if edges is None else edges)
    nb = _integer(angle_bins, "angle_bins", 0, 100_000)
    mc = _integer(max_collisions, "max_collisions", 1, 2**62)
    th = _integer(threads, "threads", 0, 4096)
    mu0 = _number(incidence_cosine, "incidence_cosine")
    if not 0.0 < mu0 <= 1.0:
        raise InputError(f"incidence_cosine must lie in (0, 1], got {mu0}")
    d = _core.simulate_walk(a, n, s, ed, gg, e_, nb, mc, th, mu0)
    return WalkResult(albedo=a, photons=n, seed=s, g=gg, eta=e_, edges=ed,
                      single=np.asarray(d["single"], np.int64), multiple=np.asarray(d["multiple"], np.int64),
                      beyond_single=int(d["beyond_single"]), beyond_multiple=int(d["beyond_multiple"]),
                      absorbed=int(d["absorbed"]), lost=int(d["lost"]), collisions=int(d["collisions"]),
                      angle=np.asarray(d["angle"], np.int64))


def sample_free_paths(n: int, seed: int = 1, stream: int = 0) -> np.ndarray:
    """(n,) free path lengths as the walk draws them (mean free paths)."""
    out = np.empty(_integer(n, "n", 0, 10**9), np.float64)
    _core.sample_free_paths_into(_integer(seed, "seed", 0, 2**64 - 1), _integer(stream, "stream", 0, 2**63), out)
    return out


def sample_directions(n: int, g: float = 0.0, seed: int = 1, stream: int = 0) -> np.ndarray:
    """(n,3) unit directions the walk scatters into from +z (Henyey-Greenstein g; 0: isotropic)."""
    gg = _number(g, "g")
    if not -1.0 < gg < 1.0:
        raise InputError(f"g (Henyey-Greenstein asymmetry) must lie in (-1, 1), got {gg}")
    out = np.empty((_integer(n, "n", 0, 10**9), 3), np.float64)
    _core.sample_directions_into(_integer(seed, "seed", 0, 2**64 - 1), _integer(stream, "stream", 0, 2**63), gg, out)
    return out


def diffusion_length(albedo: float) -> float:
    """nu0, mean free paths: the exact transport's slowest spatial decay exp(-r / nu0) in an infinite medium of
    isotropic scattering, the root of albedo nu0 atanh(1 / nu0) = 1 (Case & Zweifel 1967); inf at albedo 1."""
    a = float(albedo)
    if a >= 1.0:
        return math.inf
    if a <= 0.0:
        return 1.0
    # bracket: f(nu) = a nu atanh(1/nu) - 1 falls from +inf at nu -> 1 to a - 1 < 0 at nu -> inf
    hi = 2.0
    while a * hi * math.atanh(1.0 / hi) - 1.0 > 0.0:
        hi *= 2.0
    lo = 1.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if a * mid * math.atanh(1.0 / mid) - 1.0 > 0.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


__all__ = ["DEFAULT_EDGES", "WalkResult", "diffusion_length", "sample_directions", "sample_free_paths", "simulate"]
