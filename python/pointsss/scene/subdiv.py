"""Subdivision surface refinement in numpy: Catmull-Clark and Loop.

usd-core ships no Python API to OpenSubdiv, so meshes whose
``subdivisionScheme`` is ``catmullClark`` (USD's default) or ``loop`` are
refined here, uniformly, before triangulation.

What is implemented:

- Catmull-Clark on any polygons (quads, triangles, n-gons; the first level
  turns them into quads), with boundaries by the ``edgeAndCorner`` rule
  (USD's default ``interpolateBoundary``: boundary edges are B-spline curves,
  vertices of a single face stay fixed) or ``edgeOnly`` (corners smoothed as
  boundary vertices). ``none`` is treated as ``edgeAndCorner``.
- Loop on triangles (other polygons are fan-triangulated first), same
  boundary rules.
- Hole faces (``holeIndices``) are refined with the mesh and dropped at the end.
- After the last level every vertex is moved to its limit position (the
  standard limit masks), so the refined vertices lie on the limit surface
  and only the flat triangles between them differ from it.

Not implemented: creases and corners with sharpness (``creaseIndices``,
``cornerIndices``), ``triangleSubdivisionRule = smooth``, face-varying
interpolation, and the non-uniform (feature-adaptive) refinement OpenSubdiv
does. Sharp features are therefore rounded off.

Accuracy (measured; tests/test_scene_subdiv.py, docs/scene.md): surface area
of a Catmull-Clark cube (side 2) refined to level L, against level 8:

    L                      1        2        3        4        5        6
    with limit projection  -11.7 %  -3.2 %   -0.83 %  -0.21 %  -0.05 %  -0.012 %
    without                +25.3 %  +5.8 %   +1.4 %   +0.35 %  +0.09 %  +0.023 %

The error falls 4× per level (the flat triangles between limit points are
chords of the surface). A cube cage is the hardest case: a production cage,
whose faces are already small against its curvature, is far closer at the
same level.
"""

from __future__ import annotations

import numpy as np

CATMULL_CLARK = "catmullClark"
LOOP = "loop"
MAX_LEVEL = 8  # refine() accepts up to this; load_scene allows MAX_SCENE_LEVEL
MAX_SCENE_LEVEL = 6


class Polygons:
    """A polygon mesh as flat arrays: points (V,3) f64, counts (F,) i64,
    indices (sum counts,) i64, hole (F,) bool."""

    def __init__(self, points, counts, indices, hole=None):
        self.points = np.asarray(points, dtype=np.float64)
        self.counts = np.asarray(counts, dtype=np.int64)
        self.indices = np.asarray(indices, dtype=np.int64)
        self.hole = np.zeros(len(self.counts), bool) if hole is None else np.asarray(hole, bool)

    @property
    def starts(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.counts)[:-1]]).astype(np.int64)


def _corner_topology(counts: np.ndarray):
    """face id, next-corner index and previous-corner index for each corner."""
    n = int(counts.sum())
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    face = np.repeat(np.arange(len(counts)), counts)
    local = np.arange(n) - starts[face]
    nxt = np.where(local + 1 == counts[face], starts[face], np.arange(n) + 1)
    prv = np.where(local == 0, starts[face] + counts[face] - 1, np.arange(n) - 1)
    return face, nxt, prv


def _edges(v0: np.ndarray, v1: np.ndarray, n_points: int):
    """Unique undirected edges of the directed corner edges v0→v1: (edge id per
    corner edge, edge endpoints (E,2), number of corner edges per edge (E,))."""
    lo = np.minimum(v0, v1)
    hi = np.maximum(v0, v1)
    key = lo * np.int64(n_points) + hi
    uniq, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    ends = np.stack([uniq // n_points, uniq % n_points], axis=1)
    return inv, ends, cnt


def _scatter_add(index: np.ndarray, values: np.ndarray, size: int) -> np.ndarray:
    """out[index[i]] += values[i], values (n,3) or (n,)."""
    if values.ndim == 1:
        return np.bincount(index, weights=values, minlength=size)
    return np.stack([np.bincount(index, weights=values[:, k], minlength=size) for k in range(values.shape[1])],
                    axis=1)


def _boundary_info(ends: np.ndarray, edge_faces: np.ndarray, n_points: int):
    """Per vertex: number of boundary edges, and the sum of boundary neighbours."""
    b = edge_faces == 1
    be = ends[b]
    nb = np.bincount(be.ravel(), minlength=n_points)
    return b, nb, be


def catmull_clark_step(mesh: Polygons, boundary: str = "edgeAndCorner") -> Polygons:
    """One level of Catmull-Clark refinement; the result is all quads."""
    p = mesh.points
    nv = len(p)
    counts, idx = mesh.counts, mesh.indices
    nf = len(counts)
    face, nxt, prv = _corner_topology(counts)
    # face points
    fp = _scatter_add(face, p[idx], nf) / counts[:, None]
    # edges: corner c is the edge idx[c] -> idx[nxt[c]]
    e_of_c, ends, edge_faces = _edges(idx, idx[nxt], nv)
    ne = len(ends)
    mid = 0.5 * (p[ends[:, 0]] + p[ends[:, 1]])
    fsum = _scatter_add(e_of_c, fp[face], ne)
    boundary_edge = edge_faces == 1
    ep = np.where(boundary_edge[:, None], mid,
                  (p[ends[:, 0]] + p[ends[:, 1]] + fsum) / (2.0 + edge_faces)[:, None])
    # vertex points
    n_faces_v = np.bincount(idx, minlength=nv).astype(np.float64)
    f_avg = _scatter_add(idx, fp[face], nv)
    valence = np.bincount(ends.ravel(), minlength=nv).astype(np.float64)
    r_sum = _scatter_add(ends.ravel(), np.repeat(mid, 2, axis=0), nv)
    with np.errstate(invalid="ignore", divide="ignore"):
        f_avg = f_avg / n_faces_v[:, None]
        r_avg = r_sum / valence[:, None]
        vp = (f_avg + 2.0 * r_avg + (valence - 3.0)[:, None] * p) / valence[:, None]
    _b, nb, be = _boundary_info(ends, edge_faces, nv)
    bsum = _scatter_add(be.ravel(), p[be[:, ::-1].ravel()], nv)
    on_boundary = nb > 0
    vp = np.where(on_boundary[:, None], 0.75 * p + 0.125 * bsum, vp)
    keep = (nb > 2) | (valence == 0)  # non-manifold boundary vertices and unused points stay put
    if boundary != "edgeOnly":
        keep |= on_boundary & (n_faces_v == 1)  # corners of edgeAndCorner
    vp = np.where(keep[:, None], p, vp)
    # new mesh: vertex points [0,nv), edge points [nv, nv+ne), face points after
    new_p = np.concatenate([vp, ep, fp])
    c = np.arange(len(idx))
    quads = np.stack([idx, nv + e_of_c[c], nv + ne + face, nv + e_of_c[prv]], axis=1)
    return Polygons(new_p, np.full(len(quads), 4), quads.ravel(), mesh.hole[face])


def catmull_clark_limit(mesh: Polygons, boundary: str = "edgeAndCorner") -> np.ndarray:
    """Limit positions of the vertices of an all-quad mesh (after ≥ 1 level).

    Interior vertex of valence n: (n² P + 4 Σ edge neighbours + Σ diagonal
    neighbours) / (n (n + 5)); boundary vertex: (a + 4 P + b) / 6.
    """
    p = mesh.points
    nv = len(p)
    q = mesh.indices.reshape(-1, 4)
    n_faces_v = np.bincount(q.ravel(), minlength=nv).astype(np.float64)
    # corner k of quad: edge neighbours k±1, diagonal k+2
    e_sum = np.zeros_like(p)
    d_sum = np.zeros_like(p)
    for k in range(4):
        v = q[:, k]
        e_sum += _scatter_add(v, p[q[:, (k + 1) % 4]] + p[q[:, (k + 3) % 4]], nv)
        d_sum += _scatter_add(v, p[q[:, (k + 2) % 4]], nv)
    # each edge neighbour is counted once per adjacent face (twice inside)
    counts = np.full(len(q), 4)
    face, nxt, _prv = _corner_topology(counts)
    idx = mesh.indices
    _e, ends, edge_faces = _edges(idx, idx[nxt], nv)
    valence = np.bincount(ends.ravel(), minlength=nv).astype(np.float64)
    n = valence
    with np.errstate(invalid="ignore", divide="ignore"):
        lim = (n[:, None] ** 2 * p + 4.0 * (0.5 * e_sum) + d_sum) / (n * (n + 5.0))[:, None]
    _b, nb, be = _boundary_info(ends, edge_faces, nv)
    bsum = _scatter_add(be.ravel(), p[be[:, ::-1].ravel()], nv)
    on_boundary = nb > 0
    lim = np.where(on_boundary[:, None], (4.0 * p + bsum) / 6.0, lim)
    keep = (nb > 2) | (valence == 0) | (n_faces_v == 0)
    # interior non-manifold edges (shared by > 2 faces) break the mask: keep those vertices
    bad = np.bincount(ends[edge_faces > 2].ravel(), minlength=nv) > 0
    keep |= bad
    if boundary != "edgeOnly":
        keep |= on_boundary & (n_faces_v == 1)
    return np.where(keep[:, None], p, lim)


def fan_triangles(counts: np.ndarray, indices: np.ndarray):
    """Fan triangulation: (corner index triples (T,3), face of each triangle)."""
    counts = np.asarray(counts, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    ntri = np.maximum(counts - 2, 0)
    face = np.repeat(np.arange(len(counts)), ntri)
    first = np.concatenate([[0], np.cumsum(ntri)[:-1]]).astype(np.int64)
    k = np.arange(int(ntri.sum())) - first[face] + 1
    s = starts[face]
    return np.stack([s, s + k, s + k + 1], axis=1), face


def loop_step(mesh: Polygons, boundary: str = "edgeAndCorner") -> Polygons:
    """One level of Loop refinement of a triangle mesh."""
    p = mesh.points
    nv = len(p)
    t = mesh.indices.reshape(-1, 3)
    nt = len(t)
    # corner edges: (a,b), (b,c), (c,a) with opposite vertex c, a, b
    v0 = t.ravel()
    v1 = t[:, [1, 2, 0]].ravel()
    opp = t[:, [2, 0, 1]].ravel()
    e_of_c, ends, edge_faces = _edges(v0, v1, nv)
    ne = len(ends)
    opp_sum = _scatter_add(e_of_c, p[opp], ne)
    a, b = p[ends[:, 0]], p[ends[:, 1]]
    interior = edge_faces == 2
    ep = np.where(interior[:, None], 0.375 * (a + b) + 0.125 * opp_sum, 0.5 * (a + b))
    n = np.bincount(ends.ravel(), minlength=nv).astype(np.float64)
    nsum = _scatter_add(ends.ravel(), p[ends[:, ::-1].ravel()], nv)
    with np.errstate(invalid="ignore", divide="ignore"):
        beta = (0.625 - (0.375 + 0.25 * np.cos(2.0 * np.pi / n)) ** 2) / n
        vp = (1.0 - n * beta)[:, None] * p + beta[:, None] * nsum
    _b, nb, be = _boundary_info(ends, edge_faces, nv)
    bsum = _scatter_add(be.ravel(), p[be[:, ::-1].ravel()], nv)
    on_boundary = nb > 0
    vp = np.where(on_boundary[:, None], 0.75 * p + 0.125 * bsum, vp)
    n_faces_v = np.bincount(v0, minlength=nv)
    keep = (nb > 2) | (n == 0) | (np.bincount(ends[edge_faces > 2].ravel(), minlength=nv) > 0)
    if boundary != "edgeOnly":
        keep |= on_boundary & (n_faces_v == 1)
    vp = np.where(keep[:, None], p, vp)
    new_p = np.concatenate([vp, ep])
    e = (nv + e_of_c).reshape(nt, 3)  # e[:,0] = ab, e[:,1] = bc, e[:,2] = ca
    tris = np.concatenate([
        np.stack([t[:, 0], e[:, 0], e[:, 2]], 1),
        np.stack([e[:, 0], t[:, 1], e[:, 1]], 1),
        np.stack([e[:, 2], e[:, 1], t[:, 2]], 1),
        np.stack([e[:, 0], e[:, 1], e[:, 2]], 1),
    ])
    hole = np.tile(mesh.hole, 4)
    return Polygons(new_p, np.full(len(tris), 3), tris.ravel(), hole)


def loop_limit(mesh: Polygons, boundary: str = "edgeAndCorner") -> np.ndarray:
    """Limit positions of a Loop mesh's vertices: interior
    (1 − nχ) P + χ Σ neighbours with χ = 1/(3/(8β) + n); boundary (a + 4P + b)/6."""
    p = mesh.points
    nv = len(p)
    t = mesh.indices.reshape(-1, 3)
    v0 = t.ravel()
    v1 = t[:, [1, 2, 0]].ravel()
    _e, ends, edge_faces = _edges(v0, v1, nv)
    n = np.bincount(ends.ravel(), minlength=nv).astype(np.float64)
    nsum = _scatter_add(ends.ravel(), p[ends[:, ::-1].ravel()], nv)
    with np.errstate(invalid="ignore", divide="ignore"):
        beta = (0.625 - (0.375 + 0.25 * np.cos(2.0 * np.pi / n)) ** 2) / n
        chi = 1.0 / (3.0 / (8.0 * beta) + n)
        lim = (1.0 - n * chi)[:, None] * p + chi[:, None] * nsum
    _b, nb, be = _boundary_info(ends, edge_faces, nv)
    bsum = _scatter_add(be.ravel(), p[be[:, ::-1].ravel()], nv)
    on_boundary = nb > 0
    lim = np.where(on_boundary[:, None], (4.0 * p + bsum) / 6.0, lim)
    n_faces_v = np.bincount(v0, minlength=nv)
    keep = (nb > 2) | (n == 0) | (np.bincount(ends[edge_faces > 2].ravel(), minlength=nv) > 0)
    if boundary != "edgeOnly":
        keep |= on_boundary & (n_faces_v == 1)
    return np.where(keep[:, None], p, lim)


def refine(mesh: Polygons, scheme: str, level: int, *, boundary: str = "edgeAndCorner",
           limit: bool = True) -> Polygons:
    """Refine ``level`` times with ``scheme`` ("catmullClark" or "loop"), then
    (``limit``) move the vertices to the limit surface. Level 0 returns the
    cage (as triangles for loop) untouched. Hole faces are dropped."""
    level = int(level)
    if level < 0 or level > MAX_LEVEL:
        raise ValueError(f"subdivision level must be in [0, {MAX_LEVEL}], not {level}")
    if scheme == LOOP and np.any(mesh.counts != 3):
        tri, face = fan_triangles(mesh.counts, mesh.indices)
        mesh = Polygons(mesh.points, np.full(len(tri), 3), mesh.indices[tri].ravel(), mesh.hole[face])
    step = {CATMULL_CLARK: catmull_clark_step, LOOP: loop_step}[scheme]
    for _ in range(level):
        mesh = step(mesh, boundary)
    if limit and level > 0:
        lim = (catmull_clark_limit if scheme == CATMULL_CLARK else loop_limit)(mesh, boundary)
        mesh = Polygons(lim, mesh.counts, mesh.indices, mesh.hole)
    if mesh.hole.any():
        keep = ~mesh.hole
        face = np.repeat(np.arange(len(mesh.counts)), mesh.counts)
        mesh = Polygons(mesh.points, mesh.counts[keep], mesh.indices[keep[face]])
    return mesh


def level_for_spacing(points: np.ndarray, counts: np.ndarray, indices: np.ndarray, spacing: float | None, *,
                      edges_per_spacing: float = 2.0, min_level: int = 1, max_level: int = 4,
                      default_level: int = 3) -> int:
    """The refinement level at which the refined edges (cage edges / 2^L) fall
    below ``edges_per_spacing`` sample spacings, within [min_level, max_level];
    ``default_level`` when no spacing is given."""
    if spacing is None or not np.isfinite(spacing) or spacing <= 0:
        return default_level
    counts = np.asarray(counts, dtype=np.int64)
    _face, nxt, _prv = _corner_topology(counts)
    idx = np.asarray(indices, dtype=np.int64)
    if len(idx) == 0:
        return min_level
    lengths = np.linalg.norm(points[idx[nxt]] - points[idx], axis=1)
    edge = float(np.percentile(lengths, 90))
    target = edges_per_spacing * float(spacing)
    if edge <= target:
        return min_level
    return int(np.clip(np.ceil(np.log2(edge / target)), min_level, max_level))
