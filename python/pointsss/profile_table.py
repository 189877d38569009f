"""Profiles whose albedo and mean free path vary per point (textured materials).

Both profiles scale with the mean free path l: Rd(r; A, l) = g_A(r / l) / l^2
and the local term T(alpha; A, l) = T_A(alpha / l). A ``ProfileTable`` holds
one profile per albedo node (129 nodes over [0, MAX_ALBEDO], closer together
towards 1; the "mc" kind: its table's own nodes), each at l = 1 with its own r/mfp tables, and blends the two nodes
about a point's albedo linearly. The blend integrates to exactly the blend of
the node albedos, so normalisation is kept at every albedo; at a node the
table is the 1D profile itself. Built once per (kind, eta) and cached.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from pointsss import _core
from pointsss.errors import InputError
from pointsss.profiles import MAX_ALBEDO, WEIGHTS, Profile, checked_eta, checked_radii, weight_code

KINDS = {"dipole": 0, "burley": 1, "mc": 2}


def checked_params(value: Any, name: str, n: int, *, upper: float | None = None) -> np.ndarray:
    arr = np.ascontiguousarray(np.broadcast_to(np.asarray(value, dtype=np.float64), (n, 3)))
    bad = ~np.isfinite(arr) | (arr < 0.0)
    if upper is not None:
        bad |= arr > upper
    if bad.any():
        i = int(np.flatnonzero(bad.any(axis=1))[0])
        rng = f"[0, {upper}]" if upper is not None else ">= 0"
        raise InputError(f"{name}[{i}] = {arr[i].tolist()} must lie in {rng}")
    return arr


class ProfileTable:
    """The 2D (albedo x r/mfp) table of one profile kind ("burley", "dipole" or "mc") and eta."""

    def __init__(self, kind: str, eta: float) -> None:
        if kind not in KINDS:
            raise InputError(f"profile kind must be one of {sorted(KINDS)}, not {kind!r}")
        self.kind = kind
        self.eta = checked_eta(eta)
        shapes = None
        if kind == "mc":
            from pointsss.mc_table import shapes_for

            shapes = shapes_for(self.eta)
        self._core_table = _core.ProfileTable.build(KINDS[kind], self.eta, shapes)

    @property
    def albedo_nodes(self) -> np.ndarray:
        """The albedos the table holds profiles for."""
        t = self._core_table
        return np.array([t.node_albedo(j) for j in range(t.nodes)])

    def _evaluate(self, r: np.ndarray, albedo: Any, mfp: Any, what: int, weight: str = "none") -> np.ndarray:
        n = r.size
        alb = checked_params(albedo, "albedo", n, upper=1.0)
        ell = checked_params(mfp, "mfp", n)
        out = np.empty((n, 3), np.float64)
        self._core_table.evaluate_into(r, alb, ell, what, weight_code(weight), out)
        return out

    def rd(self, r: Any, albedo: Any, mfp: Any) -> np.ndarray:
        """Rd at radii r (N,) with per-point albedo and mfp ((3,) or (N,3)): (N,3)."""
        arr = checked_radii(r, "r")
        return self._evaluate(arr, albedo, mfp, 0)

    def local_term(self, alpha: Any, albedo: Any, mfp: Any, weight: str = "smoothstep") -> np.ndarray:
        """T(alpha) of eq. (2) per point: (N,3); ``weight="none"`` is the plain cumulative integral."""
        arr = checked_radii(alpha, "alpha")
        return self._evaluate(arr, albedo, mfp, 1, weight)

    def total_reflectance(self, albedo: Any, mfp: Any = 1.0) -> np.ndarray:
        """The integral of Rd over the plane per point: (N,3)."""
        alb = np.asarray(albedo, dtype=np.float64)
        n = 1 if alb.ndim <= 1 else alb.shape[0]
        return self._evaluate(np.zeros(n), albedo, mfp, 2)

    def max_radius(self, albedo: Any, mfp: Any) -> np.ndarray:
        """Per point the radius holding all but 1e-4 of the energy in every channel, (N,)."""
        alb = np.asarray(albedo, dtype=np.float64)
        n = 1 if alb.ndim <= 1 else alb.shape[0]
        return self._evaluate(np.zeros(n), albedo, mfp, 3)[:, 0]


@functools.lru_cache(maxsize=8)
def table_for(kind: str, eta: float) -> ProfileTable:
    """The cached table of a profile kind and eta."""
    return ProfileTable(kind, float(eta))


def table_of_profile(profile: Profile) -> ProfileTable:
    """The table of the kind and eta of ``profile``."""
    return table_for(profile.kind, float(profile.eta))


__all__ = ["KINDS", "MAX_ALBEDO", "ProfileTable", "WEIGHTS", "table_for", "table_of_profile"]
