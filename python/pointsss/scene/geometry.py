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


def degenerate_mask(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """True for triangles with a repeated vertex or (numerically) zero area."""
    dup = (tris[:, 0] == tris[:, 1]) | (tris[:, 1] == tris[:, 2]) | (tris[:, 0] == tris[:, 2])
    p = points[tris]
    e1 = p[:, 1] - p[:, 0]
    e2 = p[:, 2] - p[:, 0]
    cross2 = np.einsum("ij,ij->i", np.cross(e1, e2), np.cross(e1, e2))
    longest2 = np.max(np.stack([np.einsum("ij,ij->i", e, e) for e in (e1, e2, p[:, 2] - p[:, 1])]), axis=0)
    tiny = cross2 <= (DEGENERATE_RELATIVE_AREA * longest2) ** 2 * 4.0
    bad = ~np.all(np.isfinite(p.reshape(len(p), -1)), axis=1)
    return dup | tiny | bad | (longest2 == 0.0)


def face_normals(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Unnormalised (area × 2) normals of CCW triangles."""
    p = points[tris]
    return np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])


def normalize(v: np.ndarray, fallback: np.ndarray | None = None) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    ok = n > 0
    out = np.divide(v, n, out=np.zeros_like(v), where=ok)
    if fallback is not None:
        out = np.where(ok, out, fallback)
    return out


def smooth_vertex_normals(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (V,3), unit; zero for unused vertices."""
    fn = face_normals(points, tris)
    acc = np.zeros((len(points), 3))
    for k in range(3):
        for c in range(3):
            acc[:, c] += np.bincount(tris[:, k], weights=fn[:, c], minlength=len(points))
    return normalize(acc)


def smooth_corner_normals(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """(T,3,3) per-corner smooth normals; a corner whose vertex normal vanishes
    (e.g. two opposite faces) takes its triangle's normal."""
    vn = smooth_vertex_normals(points, tris)[tris]
    fn = normalize(face_normals(points, tris))
    return normalize(vn, np.repeat(fn[:, None, :], 3, axis=1))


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
