"""Array-only mesh helpers: triangulation, degenerate removal, normals, transforms."""

from __future__ import annotations

import numpy as np

from pointsss.scene.subdiv import fan_triangles

#: a triangle whose area is below this fraction of its squared longest edge is degenerate
DEGENERATE_RELATIVE_AREA = 1e-12


def triangulate(counts: np.ndarray, indices: np.ndarray, hole_faces=None):
    """Fan-triangulate polygons given as USD face-vertex counts and indices.

    Returns (corners (T,3) int64 positions in ``indices`` of each triangle's
    corners, face (T,) int64 the polygon of each triangle). Faces with fewer
    than 3 vertices and hole faces give no triangle. Fans are exact for convex
    polygons; a concave polygon may get overlapping triangles.
    """
    corners, face = fan_triangles(counts, indices)
    if hole_faces is not None and len(hole_faces):
        hole = np.zeros(len(counts), bool)
        hf = np.asarray(hole_faces, dtype=np.int64)
        hole[hf[(hf >= 0) & (hf < len(counts))]] = True
        keep = ~hole[face]
        corners, face = corners[keep], face[keep]
    return corners, face


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N,3) arrays (faster than np.cross for large N)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), dtype=np.result_type(a, b))
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def face_normals(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Unnormalised (area × 2) normals of CCW triangles."""
    p0 = points[tris[:, 0]]
    return cross(points[tris[:, 1]] - p0, points[tris[:, 2]] - p0)


def degenerate_mask(points: np.ndarray, tris: np.ndarray, fn: np.ndarray | None = None) -> np.ndarray:
    """True for triangles with a repeated vertex or (numerically) zero area:
    area below DEGENERATE_RELATIVE_AREA × the squared longest edge."""
    dup = (tris[:, 0] == tris[:, 1]) | (tris[:, 1] == tris[:, 2]) | (tris[:, 0] == tris[:, 2])
    p0, p1, p2 = points[tris[:, 0]], points[tris[:, 1]], points[tris[:, 2]]
    if fn is None:
        fn = cross(p1 - p0, p2 - p0)
    cross2 = np.einsum("ij,ij->i", fn, fn)
    longest2 = np.maximum(np.maximum(np.einsum("ij,ij->i", p1 - p0, p1 - p0), np.einsum("ij,ij->i", p2 - p0, p2 - p0)),
                          np.einsum("ij,ij->i", p2 - p1, p2 - p1))
    tiny = cross2 <= (2.0 * DEGENERATE_RELATIVE_AREA * longest2) ** 2
    bad = ~(np.isfinite(cross2) & np.isfinite(longest2))
    return dup | tiny | bad | (longest2 == 0.0)


def normalize(v: np.ndarray, fallback: np.ndarray | None = None) -> np.ndarray:
    n = np.sqrt(np.einsum("...i,...i->...", v, v))[..., None]
    ok = n > 0
    out = np.divide(v, n, out=np.zeros_like(v), where=ok)
    if fallback is not None:
        out = np.where(ok, out, fallback)
    return out


def smooth_vertex_normals(points: np.ndarray, tris: np.ndarray, fn: np.ndarray | None = None) -> np.ndarray:
    """Area-weighted vertex normals (V,3), unit; zero for unused vertices."""
    if fn is None:
        fn = face_normals(points, tris)
    acc = np.zeros((len(points), 3))
    flat = tris.ravel()
    rep = np.repeat(fn, 3, axis=0)
    for c in range(3):
        acc[:, c] = np.bincount(flat, weights=rep[:, c], minlength=len(points))
    return normalize(acc)


def smooth_corner_normals(points: np.ndarray, tris: np.ndarray, fn: np.ndarray | None = None) -> np.ndarray:
    """(T,3,3) per-corner smooth normals; a corner whose vertex normal vanishes
    (e.g. two opposite faces) takes its triangle's normal."""
    if fn is None:
        fn = face_normals(points, tris)
    vn = smooth_vertex_normals(points, tris, fn)[tris]
    bad = ~np.any(vn != 0.0, axis=2)
    if bad.any():
        unit = normalize(fn)
        vn[bad] = np.repeat(unit[:, None, :], 3, axis=1)[bad]
    return vn


def transform_points(points: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Points (V,3) through a USD (row-vector) 4×4 matrix."""
    return points @ m[:3, :3] + m[3, :3]


def transform_normals(normals: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Normals (…,3) through a USD (row-vector) 4×4 matrix: the inverse transpose, renormalised."""
    a = m[:3, :3]
    try:
        nm = np.linalg.inv(a).T
    except np.linalg.LinAlgError:
        nm = a
    shape = normals.shape
    return normalize(normals.reshape(-1, 3) @ nm).reshape(shape)
