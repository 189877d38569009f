"""Shadow-ray origins that keep a coarse, smooth-shaded mesh free of the shadow terminator.

A point on a flat triangle shaded with interpolated normals sees a light its
shading normal faces but its facet (or the next one) hides: the shadow ray
leaves the true faceted surface, runs under the smooth surface the normals
describe and hits a neighbouring facet, so a dark band follows the mesh's
edges. Hanika (2021, "Hacking the shadow terminator", Ray Tracing Gems II
ch. 4) moves the ray's origin to where the smooth surface would be: project
the point onto each corner's tangent plane (the plane through the corner
with that corner's normal), only where the point lies below it, and blend
the three projections with the point's barycentric coordinates:

    p' = p − Σ_k b_k · min(0, (p − v_k)·n_k) · n_k

Flat-shaded triangles (corner normals equal to the facet normal) and concave
parts (the point lies above the corners' planes) are left where they are.
Only the shadow rays start at p': the shading (normal, Fresnel, the position
seeding the light samples) stays at p.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pointsss.errors import InputError


def _lift(p: np.ndarray, corners: list[np.ndarray], normals: list[np.ndarray], b: np.ndarray) -> np.ndarray:
    """p − Σ_k b_k · min(0, (p − v_k)·n_k) · n_k for corners v_k (M,3) and unit normals n_k (M,3)."""
    out = p.copy()
    for k in range(3):
        n = normals[k]
        height = np.einsum("ij,ij->i", p - corners[k], n)
        np.minimum(height, 0.0, out=height)
        height *= b[:, k]
        out -= height[:, None] * n
    bad = ~np.isfinite(out).all(axis=1)
    if bad.any():
        out[bad] = p[bad]
    return out


def tangent_plane_origins(points: Any, corners: Any, corner_normals: Any, barycentric: Any) -> np.ndarray:
    """p' of Hanika 2021 for points (M,3) on triangles with corners (M,3,3), corner normals (M,3,3)
    (normalised here) and barycentric weights (M,3) of those corners. Returns float64 (M,3)."""
    p = np.asarray(points, dtype=np.float64)
    v = np.asarray(corners, dtype=np.float64)
    n = np.asarray(corner_normals, dtype=np.float64)
    b = np.asarray(barycentric, dtype=np.float64)
    m = p.shape[0] if p.ndim == 2 else -1
    if p.shape != (m, 3) or v.shape != (m, 3, 3) or n.shape != (m, 3, 3) or b.shape != (m, 3):
        raise InputError(f"tangent_plane_origins: points (M,3), corners (M,3,3), corner normals (M,3,3) and "
                         f"barycentrics (M,3) expected, got {p.shape}, {v.shape}, {n.shape}, {b.shape}")
    ln = np.linalg.norm(n, axis=2, keepdims=True)
    n = np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)
    return _lift(p, [v[:, k] for k in range(3)], [n[:, k] for k in range(3)], b)


def mesh_shadow_origins(meshes: Any, mesh_index: Any, triangle: Any, points: Any, barycentric: Any) -> np.ndarray:
    """tangent_plane_origins() for samples on MeshInstances: sample i lies on triangle triangle[i] of
    meshes[mesh_index[i]] at `points[i]` with weights barycentric[i] of its corners. The meshes' corner
    normals are taken as unit (MeshInstance's); meshes without them leave their points where they are.
    Returns float64 (M,3)."""
    p = np.asarray(points, dtype=np.float64)
    mi = np.asarray(mesh_index, dtype=np.int64)
    tri = np.asarray(triangle, dtype=np.int64)
    b = np.asarray(barycentric, dtype=np.float64)
    out = p.copy()
    for k in np.unique(mi):
        mesh = meshes[int(k)]
        placed = hasattr(mesh, "world_arrays_made")  # a PlacedMesh: its corner normals (T,3,3) made on demand
        normals = None if placed else getattr(mesh, "normals", None)
        if (not mesh.has_normals) if placed else normals is None:
            continue
        sel = np.flatnonzero(mi == k) if len(meshes) > 1 else slice(None)
        t = np.asarray(mesh.triangles)[tri[sel]]
        if placed:
            # only the corners of the sampled triangles are placed, not the whole instance
            at, nat = mesh.points_at(t).astype(np.float64), mesh.normals_at(tri[sel])
            corners = [at[:, c] for c in range(3)]
            corner_n = [nat[:, c].astype(np.float64) for c in range(3)]
            out[sel] = _lift(p[sel], corners, corner_n, b[sel])
            continue
        pts, normals = np.asarray(mesh.points, dtype=np.float64), np.asarray(normals)
        corners = [pts[t[:, c]] for c in range(3)]
        if normals.ndim == 3:
            corner_n = [normals[tri[sel], c].astype(np.float64) for c in range(3)]
        else:
            corner_n = [normals[t[:, c]].astype(np.float64) for c in range(3)]
        out[sel] = _lift(p[sel], corners, corner_n, b[sel])
    return out
