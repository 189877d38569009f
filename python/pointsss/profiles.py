"""Diffusion profiles: the dipole (Jensen et al. 2001), normalized diffusion
(Christensen & Burley 2015) and the profile tabulated from our own Monte Carlo
transport (pointsss.mc_table).

Units: coefficients per scene unit, radii and mean free paths in scene units.
Every quantity is per RGB channel. ``rd`` and ``local_term`` return float64
arrays of shape (len(r), 3).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from pointsss import _core
from pointsss.errors import InputError

WEIGHTS = {"none": 0, "smoothstep": 1, "smootherstep": 2}
DEFAULT_ETA = 1.3

#: Mean free paths and profile radii pointsss evaluates, scene units. The
#: integrator squares distances in float32 (largest 3.4e38): a profile reaching
#: beyond 1e18 scene units would overflow there and shade NaN, and a mean free
#: path below 1e-18 has coefficients (1/mfp) whose squares overflow the same way.
MIN_LENGTH = 1e-18
MAX_LENGTH = 1e18

#: The largest albedo (total diffuse reflectance) a profile takes. Burley's fit
#: and the dipole's inversion need A < 1: an albedo of 1 reflects all the light
#: (no absorption, an infinite diffusion length), so the scene reader clamps
#: authored albedos in (MAX_ALBEDO, 1] to MAX_ALBEDO and records the clamp.
MAX_ALBEDO = 0.999


def _rgb(value: float | Sequence[float], name: str) -> tuple[float, float, float]:
    arr = np.asarray(value, dtype=object)
    if arr.ndim == 0:
        vals = [value, value, value]
    else:
        vals = list(np.asarray(value).reshape(-1))
    if len(vals) != 3:
        raise InputError(f"{name} must be one number or three (R, G, B), got {len(vals)} values")
    out = []
    for i, v in enumerate(vals):
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise InputError(f"{name}[{i}] is not a number: {v!r}") from None
        if not math.isfinite(f):
            raise InputError(f"{name}[{i}] is not finite ({f})")
        out.append(f)
    return out[0], out[1], out[2]


def _albedo_and_mfp(albedo: Any, mfp: Any) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """RGB albedo (each in [0, 1)) and mean free path (each >= 0, scene units), checked."""
    alb = _rgb(albedo, "albedo")
    ell = _rgb(mfp, "mfp")
    for i in range(3):
        if not 0.0 <= alb[i] < 1.0:
            raise InputError(f"albedo[{i}] must lie in [0, 1), got {alb[i]}")
        if not ell[i] >= 0:
            raise InputError(f"mfp[{i}] must be >= 0 (scene units), got {ell[i]}")
    return alb, ell


def checked_eta(eta: float) -> float:
    try:
        e = float(eta)
    except (TypeError, ValueError):
        raise InputError(f"eta is not a number: {eta!r}") from None
    if not (math.isfinite(e) and 1.0 <= e <= 3.0):
        raise InputError(f"eta must lie in [1, 3], got {e}")
    return e


def _local_albedo(local_albedo: Any) -> tuple[float, float, float]:
    """Per channel the local channel's albedo, or -1 for a channel with transport."""
    if local_albedo is None:
        return (-1.0, -1.0, -1.0)
    vals = list(local_albedo)
    if len(vals) != 3:
        raise InputError(f"local_albedo must have 3 entries (None or an albedo), got {len(vals)}")
    out = []
    for i, v in enumerate(vals):
        if v is None:
            out.append(-1.0)
            continue
        f = _rgb(v, f"local_albedo[{i}]")[0]
        if not 0.0 <= f < 1.0:
            raise InputError(f"local_albedo[{i}] must lie in [0, 1), got {f}")
        out.append(f)
    return out[0], out[1], out[2]


def weight_code(weight: str) -> int:
    try:
        return WEIGHTS[weight]
    except KeyError:
        raise InputError(f"unknown weight {weight!r}: use one of {sorted(WEIGHTS)}") from None


def checked_radii(r: Any, name: str) -> np.ndarray:
    arr = np.ascontiguousarray(np.asarray(r, dtype=np.float64).reshape(-1))
    bad = np.flatnonzero(~(np.isfinite(arr) | (arr == np.inf)) | (arr < 0))
    if bad.size:
        raise InputError(f"{name}[{bad[0]}] = {arr[bad[0]]} is not a radius >= 0")
    return arr


class Profile:
    """Base of the profiles: the shared per-channel API over the C++ table."""

    kind = ""
    _core_profile: Any

    @property
    def eta(self) -> float:
        """Relative index of refraction of the medium."""
        return float(self._core_profile.eta)

    @property
    def local(self) -> np.ndarray:
        """(3,) bool: channels without transport (mean free path 0). Such a
        channel is local diffuse: M = total reflectance x E(x) exactly, no point sum."""
        return np.asarray(self._core_profile.local(), dtype=bool)

    @property
    def max_radius(self) -> float:
        """Largest of radius() over the channels, in scene units."""
        return float(self._core_profile.max_radius)

    def rd(self, r: Any) -> np.ndarray:
        """Rd at radii r (scene units), per scene unit squared: (len(r), 3)."""
        arr = checked_radii(r, "r")
        out = np.empty((arr.size, 3), dtype=np.float64)
        self._core_profile.rd_into(arr, out)
        return out

    def total_reflectance(self) -> np.ndarray:
        """The integral of Rd over the plane, per channel (closed form): (3,)."""
        return np.asarray(self._core_profile.total(), dtype=np.float64)

    def radius(self) -> np.ndarray:
        """Radius holding all but 1e-4 of the total reflectance, per channel: (3,)."""
        return np.asarray(self._core_profile.radius(), dtype=np.float64)

    def local_term(self, alpha: Any, weight: str = "smoothstep") -> np.ndarray:
        """T(alpha) = 2 pi Int_0^alpha (1 - w(r/alpha)) Rd(r) r dr of eq. (2), from the table.

        ``weight="none"`` gives the plain cumulative integral 2 pi Int_0^alpha Rd r dr.
        """
        arr = checked_radii(alpha, "alpha")
        out = np.empty((arr.size, 3), dtype=np.float64)
        self._core_profile.local_term_into(arr, weight_code(weight), out)
        return out

    def to_dict(self) -> dict[str, Any]:
        raise NotImplementedError

    def _check_range(self, mfp: np.ndarray) -> None:
        """The derived lengths and coefficients must be finite and within [MIN_LENGTH, MAX_LENGTH]."""
        radius = np.asarray(self._core_profile.radius(), dtype=np.float64)
        total = np.asarray(self._core_profile.total(), dtype=np.float64)
        mfp = np.asarray(mfp, dtype=np.float64)[~self.local]  # local channels have no length
        radius = radius[~self.local]
        if not mfp.size:
            return
        if not (np.isfinite(mfp).all() and np.isfinite(radius).all() and np.isfinite(total).all()):
            raise InputError(f"{self.kind} profile: derived mean free path {mfp.tolist()}, radius {radius.tolist()} "
                             f"or total reflectance {total.tolist()} is not finite (the coefficients overflow)")
        if mfp.min() < MIN_LENGTH or max(mfp.max(), radius.max()) > MAX_LENGTH:
            raise InputError(f"{self.kind} profile: mean free path {[float(f'{v:.4g}') for v in mfp]} and radius "
                             f"{[float(f'{v:.4g}') for v in radius]} scene units leave the range pointsss evaluates "
                             f"({MIN_LENGTH:g} to {MAX_LENGTH:g}; beyond it squared distances and coefficients "
                             "overflow float32)")

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.to_dict()})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Profile) and self.to_dict() == other.to_dict()

    def __hash__(self) -> int:
        return hash(repr(self.to_dict()))


class Dipole(Profile):
    """The classical dipole of Jensen, Marschner, Levoy & Hanrahan 2001.

    sigma_a, sigma_s_prime: absorption and reduced scattering coefficients per
    channel, per scene unit (sigma_a > 0). eta: relative index of refraction.
    local_albedo: None, or per channel None or an albedo in [0, 1): that
    channel has no transport (mean free path 0) and is local diffuse with that
    total reflectance; its sigma_a and sigma_s_prime are ignored (0 by convention).
    """

    kind = "dipole"

    def __init__(self, sigma_a: float | Sequence[float], sigma_s_prime: float | Sequence[float],
                 eta: float = DEFAULT_ETA, *, local_albedo: Sequence[float | None] | None = None) -> None:
        sa = _rgb(sigma_a, "sigma_a")
        ss = _rgb(sigma_s_prime, "sigma_s_prime")
        loc = _local_albedo(local_albedo)
        for i in range(3):
            if loc[i] >= 0:
                continue
            if not sa[i] > 0:
                raise InputError(f"sigma_a[{i}] must be > 0 (per scene unit), got {sa[i]}")
            if not ss[i] >= 0:
                raise InputError(f"sigma_s_prime[{i}] must be >= 0 (per scene unit), got {ss[i]}")
        self.sigma_a = np.where(np.asarray(loc) >= 0, 0.0, sa)
        self.sigma_s_prime = np.where(np.asarray(loc) >= 0, 0.0, ss)
        self.local_albedo = loc
        self._core_profile = _core.Profile.dipole(tuple(self.sigma_a), tuple(self.sigma_s_prime), checked_eta(eta), loc)
        with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
            self._check_range(1.0 / np.asarray(self._core_profile.sigma_tr(), dtype=np.float64))

    @classmethod
    def from_albedo_mfp(cls, albedo: float | Sequence[float], mfp: float | Sequence[float],
                        eta: float = DEFAULT_ETA) -> "Dipole":
        """The dipole whose total diffuse reflectance is `albedo` and whose
        mean free path 1/sigma_tr is `mfp` (scene units), per channel
        (Jensen & Buehler 2002): the total formula is inverted for alpha'.
        A channel with mfp 0 has no transport (see ``local_albedo``); one with
        albedo 0 reflects nothing."""
        alb = _rgb(albedo, "albedo")
        ell = _rgb(mfp, "mfp")
        e = checked_eta(eta)
        sa, ss = [], []
        loc: list[float | None] = [None, None, None]
        for i in range(3):
            if not 0.0 <= alb[i] < 1.0:
                raise InputError(f"albedo[{i}] must lie in [0, 1), got {alb[i]}")
            if not ell[i] >= 0:
                raise InputError(f"mfp[{i}] must be >= 0 (scene units), got {ell[i]}")
            if ell[i] == 0.0:
                loc[i] = alb[i]
                sa.append(0.0)
                ss.append(0.0)
                continue
            # albedo 0: no scattering at all (the inversion would stop at a tiny alpha' > 0)
            ap = 0.0 if alb[i] == 0.0 else _core.dipole_alpha_prime_from_albedo(alb[i], e)
            sigma_tr = 1.0 / ell[i]
            sigma_t_prime = sigma_tr / math.sqrt(3.0 * (1.0 - ap))
            ss.append(ap * sigma_t_prime)
            sa.append(sigma_t_prime - ap * sigma_t_prime)
        return cls(sa, ss, e, local_albedo=loc if any(v is not None for v in loc) else None)

    @property
    def sigma_tr(self) -> np.ndarray:
        """Effective transport coefficient sqrt(3 sigma_a sigma_t'), per scene unit."""
        return np.asarray(self._core_profile.sigma_tr())

    @property
    def alpha_prime(self) -> np.ndarray:
        """Reduced albedo sigma_s' / sigma_t'."""
        return np.asarray(self._core_profile.alpha_prime())

    @property
    def mfp(self) -> np.ndarray:
        """Mean free path 1/sigma_tr in scene units (0 for a local channel)."""
        with np.errstate(divide="ignore"):
            return np.where(self.local, 0.0, 1.0 / self.sigma_tr)

    def to_dict(self) -> dict[str, Any]:
        d = {"kind": "dipole", "sigma_a": [float(v) for v in self.sigma_a],
             "sigma_s_prime": [float(v) for v in self.sigma_s_prime], "eta": self.eta}
        if any(v >= 0 for v in self.local_albedo):
            d["local_albedo"] = [float(v) if v >= 0 else None for v in self.local_albedo]
        return d


class Burley(Profile):
    """Normalized diffusion (Christensen & Burley 2015), R(r) = A s (e^(-s r/l) +
    e^(-s r/(3 l))) / (8 pi l r), with s fitted for diffuse surface transmission.

    albedo: the total reflectance A per channel, in [0, 1). mfp: l, scene units;
    a channel with mfp 0 has no transport and is local diffuse (M = A E(x)).
    """

    kind = "burley"

    def __init__(self, albedo: float | Sequence[float], mfp: float | Sequence[float], *,
                 eta: float = DEFAULT_ETA) -> None:
        alb, ell = _albedo_and_mfp(albedo, mfp)
        self.albedo = np.asarray(alb)
        self.mfp = np.asarray(ell)
        self._core_profile = _core.Profile.burley(alb, ell, checked_eta(eta))
        self._check_range(self.mfp)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "burley", "albedo": [float(v) for v in self.albedo],
                "mfp": [float(v) for v in self.mfp], "eta": self.eta}


class MonteCarlo(Profile):
    """Rd(r) of the random walk itself (pointsss.random_walk): a semi-infinite medium of isotropic
    scattering lit by a pencil beam at normal incidence, tabulated over albedo x r/mfp once
    (pointsss.mc_table, the vendored table) and interpolated, monotone, in ln Rd against ln r.

    albedo: the total diffuse reflectance A per channel, in [0, 1) (the table gives the shape of the medium
    whose walk reflects A). mfp: the mean free path 1/sigma_t, scene units (as Burley's); a channel with
    mfp 0 has no transport and is local diffuse. eta: the boundary the table was made for (1, a matched
    boundary, is the one vendored).
    """

    kind = "mc"

    def __init__(self, albedo: float | Sequence[float], mfp: float | Sequence[float], *, eta: float = 1.0) -> None:
        from pointsss import mc_table

        alb, ell = _albedo_and_mfp(albedo, mfp)
        e = checked_eta(eta)
        self.albedo = np.asarray(alb)
        self.mfp = np.asarray(ell)
        self._core_profile = _core.Profile.tabulated(mc_table.shapes_for(e), alb, ell, e)
        self._check_range(self.mfp)

    @classmethod
    def from_coefficients(cls, sigma_a: float | Sequence[float], sigma_s: float | Sequence[float],
                          eta: float = 1.0) -> "MonteCarlo":
        """The profile of the medium itself: absorption and (isotropic, or reduced) scattering coefficients
        per scene unit, sigma_a > 0. Its albedo is the table's total reflectance at sigma_s / sigma_t (at most
        MAX_ALBEDO), its mfp 1/sigma_t."""
        from pointsss import mc_table

        sa = np.asarray(_rgb(sigma_a, "sigma_a"))
        ss = np.asarray(_rgb(sigma_s, "sigma_s"))
        for i in range(3):
            if not sa[i] > 0:
                raise InputError(f"sigma_a[{i}] must be > 0 (per scene unit), got {sa[i]}")
            if not ss[i] >= 0:
                raise InputError(f"sigma_s[{i}] must be >= 0 (per scene unit), got {ss[i]}")
        e = checked_eta(eta)
        sigma_t = sa + ss
        albedo = np.minimum(mc_table.total_from_alpha(ss / sigma_t, e), MAX_ALBEDO)
        return cls(tuple(albedo), tuple(1.0 / sigma_t), eta=e)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "mc", "albedo": [float(v) for v in self.albedo],
                "mfp": [float(v) for v in self.mfp], "eta": self.eta}


#: the profile kinds by name, as records, materials and options spell them
KINDS = ("dipole", "burley", "mc")


def profile_from_dict(d: dict[str, Any]) -> Profile:
    """The inverse of Profile.to_dict()."""
    if not isinstance(d, dict) or "kind" not in d:
        raise InputError(f"a profile record must be a dict with a 'kind' of {' or '.join(map(repr, KINDS))}")
    kind = d["kind"]
    try:
        if kind == "dipole":
            return Dipole(d["sigma_a"], d["sigma_s_prime"], d.get("eta", DEFAULT_ETA),
                          local_albedo=d.get("local_albedo"))
        if kind == "burley":
            return Burley(d["albedo"], d["mfp"], eta=d.get("eta", DEFAULT_ETA))
        if kind == "mc":
            return MonteCarlo(d["albedo"], d["mfp"], eta=d.get("eta", 1.0))
    except KeyError as err:
        raise InputError(f"profile record of kind {kind!r} lacks {err.args[0]!r}") from None
    raise InputError(f"unknown profile kind {kind!r}: use {', '.join(map(repr, KINDS))}")


__all__ = ["Burley", "Dipole", "KINDS", "MAX_ALBEDO", "MonteCarlo", "Profile", "profile_from_dict", "WEIGHTS"]
