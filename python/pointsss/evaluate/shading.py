"""Array-level pieces of tile shading: hit attributes, radiance, pixel filtering.

Files, USD and the cloud store stay in tile.py; these take arrays and return
arrays.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

INV_PI = 1.0 / np.pi


def hit_positions(origins: np.ndarray, dirs: np.ndarray, t: np.ndarray) -> np.ndarray:
    """World hit points origin + t·dir (float64)."""
    return np.asarray(origins, np.float64) + np.asarray(dirs, np.float64) * np.asarray(t, np.float64)[:, None]


def hit_positions_on_triangles(meshes: Sequence[Any], mesh: np.ndarray, prim: np.ndarray,
                               u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Hit points rebuilt from barycentrics on the float64 triangles, so that
    they lie on the surface to float64 precision whatever the ray length."""
    out = np.zeros((len(mesh), 3))
    for mi in np.unique(mesh):
        sel = np.flatnonzero(mesh == mi)
        m = meshes[int(mi)]
        tri = np.asarray(m.triangles)[prim[sel]]
        # only the corners hit are placed (an instance) and widened to float64, not the whole mesh
        c = m.points_at(tri) if hasattr(m, "points_at") else np.asarray(m.points)[tri]
        w0 = (1.0 - u[sel] - v[sel])[:, None]
        out[sel] = (w0 * c[:, 0].astype(np.float64) + u[sel, None] * c[:, 1].astype(np.float64)
                    + v[sel, None] * c[:, 2].astype(np.float64))
    return out


def shading_normals(meshes: Sequence[Any], mesh: np.ndarray, prim: np.ndarray, u: np.ndarray,
                    v: np.ndarray, ng: np.ndarray | None = None) -> np.ndarray:
    """Unit shading normals interpolated from each mesh's per-corner normals
    (MeshInstance.normals, (T,3,3)); falls back to the geometric normal where
    the interpolated one vanishes."""
    out = np.zeros((len(mesh), 3))
    for mi in np.unique(mesh):
        sel = np.flatnonzero(mesh == mi)
        m = meshes[int(mi)]
        corner = (m.normals_at(prim[sel]) if hasattr(m, "normals_at") else np.asarray(m.normals)[prim[sel]]
                  ).astype(np.float64)  # (S,3,3): only the triangles hit
        w0 = (1.0 - u[sel] - v[sel])[:, None]
        out[sel] = w0 * corner[:, 0] + u[sel, None] * corner[:, 1] + v[sel, None] * corner[:, 2]
    length = np.linalg.norm(out, axis=1, keepdims=True)
    good = length[:, 0] > 1e-12
    out[good] /= length[good]
    if ng is not None and (~good).any():
        out[~good] = np.asarray(ng, np.float64)[~good]
    return out


def radiance_from_exitance(exitance: np.ndarray, eta: np.ndarray, cos_out: np.ndarray) -> np.ndarray:
    """L_o = F_t(η, ω_o)/π · M (JMLH 2001), per channel. ``cos_out`` is the
    cosine between the shading normal and the direction to the eye."""
    from ..lighting.fresnel import fresnel_transmittance

    ft = fresnel_transmittance(np.asarray(eta, np.float64), np.asarray(cos_out, np.float64))
    return np.asarray(exitance, np.float64) * (ft * INV_PI)[:, None]


def exit_weights(albedo: np.ndarray, cos_out: np.ndarray) -> np.ndarray:
    """(n,3) the mc profile's exit factor (pointsss.hfunction.exit_factor) of each point's albedo (n,3) at
    its cosine to the eye (n,); 1 where the albedo is NaN (a point of another kind, or a local channel)."""
    from ..hfunction import exit_factor

    a = np.asarray(albedo, np.float64)
    nan = np.isnan(a)
    cos = np.broadcast_to(np.clip(np.abs(np.asarray(cos_out, np.float64)), 0.0, 1.0)[:, None], a.shape)
    return np.where(nan, 1.0, exit_factor(np.where(nan, 0.0, a), cos))


def profile_incidence(profile: Any) -> np.ndarray | None:
    """(3,) the incidence albedo of an mc profile (its albedo; NaN for a local channel), None for the others."""
    if getattr(profile, "kind", "") != "mc":
        return None
    return np.where(profile.local, np.nan, np.asarray(profile.albedo, np.float64))


def reflection_weights(E: np.ndarray, E_exact: np.ndarray | None, albedo: np.ndarray | None,
                       exitance: np.ndarray) -> np.ndarray:
    """(n,3) the mc profile's reflection factor at each shading point (pointsss.hfunction): kappa averaged over
    the point's own light, weighted by its incidence-weighted irradiance (E_exact / E), taken on the share of
    the exitance M that its own light accounts for, A(1) E / M (at most 1); the rest, light that reached the
    point from elsewhere through the medium, keeps 1, as does a point with no light of its own (E = 0) and
    the points and channels E_exact leaves unweighted (there it equals E, and the albedo is NaN). A uniformly
    lit plane, whose M is A(1) E, takes the whole factor."""
    if E_exact is None or albedo is None:
        return np.ones_like(E, dtype=np.float64)
    e = np.asarray(E, np.float64)
    m = np.asarray(exitance, np.float64)
    a = np.nan_to_num(np.asarray(albedo, np.float64), nan=0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        kappa = np.where(e > 0, np.asarray(E_exact, np.float64) / np.where(e > 0, e, 1.0), 1.0)
        share = np.where(m > 0, np.clip(a * e / np.where(m > 0, m, 1.0), 0.0, 1.0), 1.0)
    return 1.0 + (kappa - 1.0) * share


def point_radiance(exitance: np.ndarray, eta: np.ndarray, cos_out: np.ndarray, albedo: np.ndarray | None = None,
                   E: np.ndarray | None = None, E_exact: np.ndarray | None = None) -> np.ndarray:
    """(n,3) the radiance towards the eye of shading points from their exitance M (n,3): F_t/pi M
    (radiance_from_exitance), and where ``albedo`` (n,3, the mc points' incidence albedo, NaN elsewhere) is
    given, times the exit factor (exit_weights) and the reflection factor of the points' own light E
    (incidence-weighted) and E_exact (weighted by the exact reflection towards the eye; None: factor 1)
    (reflection_weights). What evaluate_tile shades its points with, and EvaluatePoints its radiance."""
    L = radiance_from_exitance(exitance, eta, cos_out)
    if albedo is None:
        return L
    return L * exit_weights(albedo, cos_out) * reflection_weights(E, E_exact, albedo, exitance)


def filter_to_pixels(pixel: np.ndarray, weights: np.ndarray, values: np.ndarray, n_pixels: int) -> np.ndarray:
    """Box-filter sample values into pixels: Σ w·value per pixel, float64.

    Sums run in sample order within each pixel, so a pixel gets the same
    bits whatever tile (batch) it was shaded in. Where the samples come as
    the camera makes them (each pixel's spp samples together, pixels in
    order) the sums run as columns; otherwise by np.bincount. Both add
    0.0 + w₀v₀ + w₁v₁ + … in that order, so they give the same bits.
    """
    vals = np.asarray(values, np.float64)
    if vals.ndim == 1:
        vals = vals[:, None]
    w = np.asarray(weights, np.float64)
    pixel = np.asarray(pixel)
    spp = len(pixel) // n_pixels if n_pixels > 0 else 0
    if spp > 0 and len(pixel) == spp * n_pixels and _pixels_in_order(pixel, n_pixels, spp):
        v3, w2 = vals.reshape(n_pixels, spp, vals.shape[1]), w.reshape(n_pixels, spp)
        out = v3[:, 0] * w2[:, 0, None]
        out += 0.0  # 0.0 + x, as bincount starts: -0.0 becomes 0.0
        for s in range(1, spp):
            out += v3[:, s] * w2[:, s, None]
        return out
    out = np.zeros((n_pixels, vals.shape[1]))
    for c in range(vals.shape[1]):
        out[:, c] = np.bincount(pixel, weights=w * vals[:, c], minlength=n_pixels)
    return out


def _pixels_in_order(pixel: np.ndarray, n_pixels: int, spp: int) -> bool:
    """Whether ``pixel`` is 0 (spp times), 1 (spp times), …, n_pixels - 1: the camera's own order."""
    return bool(np.array_equal(pixel.reshape(n_pixels, spp), np.broadcast_to(
        np.arange(n_pixels, dtype=pixel.dtype)[:, None], (n_pixels, spp))))
