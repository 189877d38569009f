"""Array-only mesh helpers: triangulation, degenerate removal, normals, transforms."""

from __future__ import annotations

import numpy as np

from pointsss.scene.subdiv import fan_triangles

#: a triangle whose area is below this fraction of its squared longest edge is degenerate
DEGENERATE_RELATIVE_AREA = 1e-12


def triangulate(counts: np.ndarray, indices: np.ndarray, hole_faces=None, points: np.ndarray | None = None):
    """Triangulate polygons given as USD face-vertex counts and indices.

    Returns (corners (T,3) int64 positions in ``indices`` of each triangle's
    corners, face (T,) int64 the polygon of each triangle). Faces with fewer
    than 3 vertices and hole faces give no triangle. Convex faces are fanned.
    With ``points``, concave faces are handled too: a concave quad is split
    along the diagonal through its reflex vertex, and a concave n-gon is ear
    clipped in its best-fit plane (a self-intersecting face falls back to a fan).
    """
    counts = np.asarray(counts, dtype=np.int64)
    indices = np.asarray(indices, dtype=np.int64)
    corners, face = fan_triangles(counts, indices)
    if points is not None and len(corners):
        corners = _fix_concave(points, counts, indices, corners, face)
    if hole_faces is not None and len(hole_faces):
        hole = np.zeros(len(counts), bool)
        hf = np.asarray(hole_faces, dtype=np.int64)
        hole[hf[(hf >= 0) & (hf < len(counts))]] = True
        keep = ~hole[face]
        corners, face = corners[keep], face[keep]
    return corners, face


def _fix_concave(points, counts, indices, corners, face):
    """Re-triangulate the faces whose fan folds over (see triangulate)."""
    big = counts[face] > 3
    if not big.any():
        return corners
    sel = np.nonzero(big)[0]
    tri = indices[corners[sel]]
    fn = face_normals(points, tri)
    # the fan's normals add up to the polygon's vector area (Newell's normal)
    f = face[sel]
    area_vec = np.stack([np.bincount(f, weights=fn[:, k], minlength=len(counts)) for k in range(3)], axis=1)
    folded = np.einsum("ij,ij->i", fn, area_vec[f]) < 0.0
    if not folded.any():
        return corners
    bad_faces = np.unique(f[folded])
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    first = np.concatenate([[0], np.cumsum(np.maximum(counts - 2, 0))[:-1]]).astype(np.int64)
    corners = corners.copy()
    for b in bad_faces:
        n, s = int(counts[b]), int(starts[b])
        local = _ear_clip(points[indices[s:s + n]], area_vec[b])
        if local is not None:
            corners[first[b]:first[b] + n - 2] = s + local
    return corners


def _ear_clip(poly: np.ndarray, normal: np.ndarray) -> np.ndarray | None:
    """Ear clipping of one simple polygon (n,3) whose front is ``normal``:
    (n-2, 3) local vertex triples, CCW about the normal; None if it is not simple."""
    n = len(poly)
    axis = int(np.argmax(np.abs(normal)))
    u, v = [(1, 2), (2, 0), (0, 1)][axis]
    xy = poly[:, [u, v]]
    if normal[axis] < 0:
        xy = xy[:, ::-1]  # keep the polygon counter-clockwise in the projection
    remaining = list(range(n))
    out = []

    def cross2(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    guard = 0
    while len(remaining) > 3 and guard < n * n:
        guard += 1
        m = len(remaining)
        for k in range(m):
            i0, i1, i2 = remaining[k - 1], remaining[k], remaining[(k + 1) % m]
            a, b, c = xy[i0], xy[i1], xy[i2]
            if cross2(a, b, c) <= 0.0:
                continue  # reflex or flat corner: not an ear
            inside = False
            for j in remaining:
                if j in (i0, i1, i2):
                    continue
                pnt = xy[j]
                if cross2(a, b, pnt) >= 0 and cross2(b, c, pnt) >= 0 and cross2(c, a, pnt) >= 0:
                    inside = True
                    break
            if not inside:
                out.append((i0, i1, i2))
                remaining.pop(k)
                break
        else:
            return None
    if len(remaining) == 3:
        out.append(tuple(remaining))
    if len(out) != n - 2:
        return None
    return np.asarray(out, dtype=np.int64)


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
