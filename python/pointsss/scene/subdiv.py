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

- Creases (``creaseIndices`` / ``creaseLengths`` / ``creaseSharpnesses``,
  per crease or per edge) and corners (``cornerIndices`` /
  ``cornerSharpnesses``): an edge of sharpness s ≥ 1 is refined with the
  sharp rules (edge point at the midpoint; a vertex on two sharp edges moves
  along the crease, on more it stays put), its children get s − 1; a
  sharpness below 1 blends the smooth and sharp rules linearly (the simple
  rules of DeRose et al. 1998, not OpenSubdiv's Chaikin crease smoothing).
  USD's sharpness 10 is infinitely sharp. In the limit projection a crease
  with less than 1/2 sharpness left counts as smooth.

Not implemented: ``triangleSubdivisionRule = smooth``, face-varying
interpolation, and the non-uniform (feature-adaptive) refinement OpenSubdiv
does.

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


#: USD's sharpness at and above which a crease or corner is infinitely sharp
SHARPNESS_INFINITE = 10.0
_SHARP_BIG = 1e30  # stands for an infinitely sharp edge in arithmetic


class Polygons:
    """A polygon mesh as flat arrays: points (V,3) f64, counts (F,) i64,
    indices (sum counts,) i64, hole (F,) bool. ``edges``, when known (after a
    refinement step), is (edge id per corner (sum counts,), ends (E,2), faces
    per edge (E,)) for the corner edges indices[c] -> indices[next c].

    Creases: ``crease_pairs`` (K,2) vertex pairs with ``crease_sharpness``
    (K,), or, after a step, ``sharpness`` (E,) aligned with the edge table.
    ``corner`` (V,) is the corner sharpness of each vertex. USD sharpness
    ≥ SHARPNESS_INFINITE is infinitely sharp."""

    def __init__(self, points, counts, indices, hole=None, edges=None, *, crease_pairs=None,
                 crease_sharpness=None, sharpness=None, corner=None):
        self.points = np.asarray(points, dtype=np.float64)
        self.counts = np.asarray(counts, dtype=np.int64)
        self.indices = np.asarray(indices, dtype=np.int64)
        self.hole = np.zeros(len(self.counts), bool) if hole is None else np.asarray(hole, bool)
        self.edges = edges
        self.crease_pairs = None if crease_pairs is None else np.asarray(crease_pairs, np.int64).reshape(-1, 2)
        self.crease_sharpness = None if crease_sharpness is None else np.asarray(crease_sharpness, np.float64)
        self._sharpness = None if sharpness is None else np.asarray(sharpness, np.float64)
        self.corner = None if corner is None else np.asarray(corner, np.float64)

    @property
    def starts(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.counts)[:-1]]).astype(np.int64)

    def edge_table(self):
        """(edge id per corner, ends (E,2), faces per edge (E,)), computed once."""
        if self.edges is None:
            _face, nxt, _prv = _corner_topology(self.counts)
            self.edges = _edges(self.indices, self.indices[nxt], len(self.points))
        return self.edges

    def edge_sharpness(self) -> np.ndarray:
        """(E,) crease sharpness per edge of the edge table (0 = smooth)."""
        if self._sharpness is None:
            _e, ends, _f = self.edge_table()
            sharp = np.zeros(len(ends))
            if self.crease_pairs is not None and len(self.crease_pairs):
                nv = np.int64(len(self.points))
                key = ends[:, 0] * nv + ends[:, 1]  # sorted: _edges returns unique keys in order
                pk = np.minimum(self.crease_pairs[:, 0], self.crease_pairs[:, 1]) * nv \
                    + np.maximum(self.crease_pairs[:, 0], self.crease_pairs[:, 1])
                pos = np.clip(np.searchsorted(key, pk), 0, max(len(key) - 1, 0))
                found = (len(key) > 0) & (key[pos] == pk) if len(key) else np.zeros(len(pk), bool)
                np.maximum.at(sharp, pos[found], _usd_sharpness(self.crease_sharpness[found]))
            self._sharpness = sharp
        return self._sharpness

    def vertex_corner(self) -> np.ndarray:
        return np.zeros(len(self.points)) if self.corner is None else self.corner


def _usd_sharpness(s: np.ndarray) -> np.ndarray:
    s = np.asarray(s, dtype=np.float64)
    return np.where(s >= SHARPNESS_INFINITE, _SHARP_BIG, np.maximum(s, 0.0))


def crease_pairs_from_usd(crease_indices, crease_lengths, crease_sharpnesses, corner_indices, corner_sharpnesses,
                          n_points: int):
    """USD's crease and corner attributes as (pairs (K,2), sharpness (K,),
    corner (V,)). Creases are vertex chains of creaseLengths vertices; their
    sharpness is one per crease or one per edge. Malformed entries are dropped."""
    idx = np.asarray(crease_indices if crease_indices is not None else [], dtype=np.int64)
    lengths = np.asarray(crease_lengths if crease_lengths is not None else [], dtype=np.int64)
    sharp = np.asarray(crease_sharpnesses if crease_sharpnesses is not None else [], dtype=np.float64)
    pairs, values = [], []
    if len(lengths) and lengths.min() >= 0 and lengths.sum() == len(idx):
        n_edges = int(np.maximum(lengths - 1, 0).sum())
        per_edge = len(sharp) == n_edges and len(sharp) != len(lengths)
        if per_edge or len(sharp) == len(lengths):
            start = 0
            k = 0
            for c, length in enumerate(lengths):
                chain = idx[start:start + length]
                for a, b in zip(chain[:-1], chain[1:], strict=True):
                    pairs.append((a, b))
                    values.append(sharp[k] if per_edge else sharp[c])
                    k += 1
                start += length
    pairs_a = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    values_a = np.asarray(values, dtype=np.float64)
    ok = np.all((pairs_a >= 0) & (pairs_a < n_points), axis=1) & (pairs_a[:, 0] != pairs_a[:, 1])
    corner = np.zeros(n_points)
    ci = np.asarray(corner_indices if corner_indices is not None else [], dtype=np.int64)
    cs = np.asarray(corner_sharpnesses if corner_sharpnesses is not None else [], dtype=np.float64)
    if len(ci) and len(ci) == len(cs):
        good = (ci >= 0) & (ci < n_points)
        np.maximum.at(corner, ci[good], _usd_sharpness(cs[good]))
    return pairs_a[ok], values_a[ok], corner


def _corner_topology(counts: np.ndarray):
    """face id, next-corner index and previous-corner index for each corner."""
    counts = np.asarray(counts, dtype=np.int64)
    if len(counts) and np.all(counts == counts[0]):  # all quads or all triangles: no ragged bookkeeping
        k = int(counts[0])
        c = np.arange(len(counts) * k, dtype=np.int64).reshape(-1, k)
        face = np.repeat(np.arange(len(counts), dtype=np.int64), k)
        return face, np.roll(c, -1, axis=1).ravel(), np.roll(c, 1, axis=1).ravel()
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
    return inv.reshape(-1), ends, cnt


def _half(e: np.ndarray, v: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """The id of the child of old edge e that touches old vertex v (children 2e, 2e+1)."""
    return 2 * e + (ends[e, 0] != v)


def _split_edges(ends: np.ndarray, faces: np.ndarray, nv: int):
    """Children of each old edge a-b with edge point m = nv + e: (a, m), (m, b)."""
    e = np.arange(len(ends), dtype=np.int64)
    m = nv + e
    child = np.empty((2 * len(ends), 2), dtype=np.int64)
    child[0::2, 0], child[0::2, 1] = ends[:, 0], m
    child[1::2, 0], child[1::2, 1] = m, ends[:, 1]
    return child, np.repeat(faces, 2)


def _scatter_add(index: np.ndarray, values: np.ndarray, size: int) -> np.ndarray:
    """out[index[i]] += values[i], values (n,3) or (n,)."""
    if values.ndim == 1:
        return np.bincount(index, weights=values, minlength=size)
    return np.stack([np.bincount(index, weights=values[:, k], minlength=size) for k in range(values.shape[1])],
                    axis=1)


def _pinned(nb, valence, n_faces_v, ends, edge_faces, boundary):
    """Vertices that stay where they are: non-manifold ones, unused points and
    (edgeAndCorner) corners, i.e. boundary vertices of a single face."""
    nv = len(nb)
    keep = (nb > 2) | (valence == 0) | (n_faces_v == 0)
    keep |= np.bincount(ends[edge_faces > 2].ravel(), minlength=nv) > 0
    if boundary != "edgeOnly":
        keep |= (nb > 0) & (n_faces_v == 1)
    return keep


def _sharp_rules(mesh: Polygons, p: np.ndarray, ends: np.ndarray, edge_faces: np.ndarray):
    """Per-edge sharpness with boundary edges infinitely sharp (E,), and per
    vertex: number of sharp incident edges, sum of the neighbours across them,
    and the mean sharpness of those edges."""
    nv = len(p)
    s_eff = np.where(edge_faces == 1, _SHARP_BIG, mesh.edge_sharpness())
    sharp = s_eff > 0.0
    se = ends[sharp]
    k = np.bincount(se.ravel(), minlength=nv)
    nsum = _scatter_add(se.ravel(), p[se[:, ::-1].ravel()], nv)
    ssum = np.bincount(se.ravel(), weights=np.repeat(np.minimum(s_eff[sharp], _SHARP_BIG), 2), minlength=nv)
    with np.errstate(invalid="ignore", divide="ignore"):
        savg = np.where(k > 0, ssum / np.maximum(k, 1), 0.0)
    return s_eff, k, nsum, savg


def _apply_vertex_sharpness(p, smooth, k, nsum, savg, corner):
    """Crease (2 sharp edges: 3/4 P + 1/8 (a + b)) and corner (> 2, or a corner
    sharpness: P) rules, blended with the smooth rule for sharpness below 1."""
    crease = 0.75 * p + 0.125 * nsum
    rule = np.where((k == 2)[:, None], crease, np.where((k > 2)[:, None], p, smooth))
    w = np.where(k >= 2, np.clip(savg, 0.0, 1.0), 0.0)[:, None]
    out = smooth + w * (rule - smooth)
    wc = np.clip(corner, 0.0, 1.0)[:, None]
    return out + wc * (p - out)


def _children_sharpness(s: np.ndarray, n_inner: int) -> np.ndarray:
    """Sharpness of the edges after a step: each half of an old edge keeps
    s − 1 (infinite stays infinite), new inner edges are smooth."""
    child = np.where(s >= _SHARP_BIG, _SHARP_BIG, np.maximum(s - 1.0, 0.0))
    return np.concatenate([np.repeat(child, 2), np.zeros(n_inner)])


def _children_corner(corner: np.ndarray, n_new: int) -> np.ndarray:
    c = np.where(corner >= _SHARP_BIG, _SHARP_BIG, np.maximum(corner - 1.0, 0.0))
    return np.concatenate([c, np.zeros(n_new)])


def catmull_clark_step(mesh: Polygons, boundary: str = "edgeAndCorner") -> Polygons:
    """One level of Catmull-Clark refinement; the result is all quads."""
    p = mesh.points
    nv = len(p)
    counts, idx = mesh.counts, mesh.indices
    nf = len(counts)
    face, nxt, prv = _corner_topology(counts)
    e_of_c, ends, edge_faces = mesh.edge_table()
    ne = len(ends)
    # face points
    fp = _scatter_add(face, p[idx], nf) / counts[:, None]
    # edge points: (a + b + adjacent face points) / (2 + faces); boundary and
    # sharp edges: midpoints; semi-sharp: in between
    s_eff, k, nsum, savg = _sharp_rules(mesh, p, ends, edge_faces)
    mid = 0.5 * (p[ends[:, 0]] + p[ends[:, 1]])
    fsum = _scatter_add(e_of_c, fp[face], ne)
    smooth_ep = (p[ends[:, 0]] + p[ends[:, 1]] + fsum) / (2.0 + edge_faces)[:, None]
    ep = smooth_ep + np.clip(s_eff, 0.0, 1.0)[:, None] * (mid - smooth_ep)
    # vertex points: (F + 2R + (n - 3) P) / n; creases and boundaries: 3/4 P + 1/8 (a + b)
    n_faces_v = np.bincount(idx, minlength=nv).astype(np.float64)
    valence = np.bincount(ends.ravel(), minlength=nv).astype(np.float64)
    r_sum = _scatter_add(ends.ravel(), np.repeat(mid, 2, axis=0), nv)
    with np.errstate(invalid="ignore", divide="ignore"):
        f_avg = _scatter_add(idx, fp[face], nv) / n_faces_v[:, None]
        r_avg = r_sum / valence[:, None]
        vp = (f_avg + 2.0 * r_avg + (valence - 3.0)[:, None] * p) / valence[:, None]
    vp = _apply_vertex_sharpness(p, vp, k, nsum, savg, mesh.vertex_corner())
    nb = np.bincount(ends[edge_faces == 1].ravel(), minlength=nv)
    vp = np.where(_pinned(nb, valence, n_faces_v, ends, edge_faces, boundary)[:, None], p, vp)
    # new mesh: vertex points [0,nv), edge points [nv, nv+ne), face points after;
    # the quad of old corner c is (v_c, e_c, f, e_prev)
    new_p = np.concatenate([vp, ep, fp])
    v = idx
    quads = np.stack([v, nv + e_of_c, nv + ne + face, nv + e_of_c[prv]], axis=1)
    # its edges: half of e_c at v, inner (e_c, f), inner (f, e_prev), half of e_prev at v
    c = np.arange(len(idx), dtype=np.int64)
    new_e = np.stack([_half(e_of_c, v, ends), 2 * ne + c, 2 * ne + prv, _half(e_of_c[prv], v, ends)], axis=1)
    split, split_faces = _split_edges(ends, edge_faces, nv)
    inner = np.stack([nv + e_of_c, nv + ne + face], axis=1)
    new_ends = np.concatenate([split, inner])
    new_faces = np.concatenate([split_faces, np.full(len(idx), 2, dtype=split_faces.dtype)])
    return Polygons(new_p, np.full(len(quads), 4), quads.ravel(), mesh.hole[face],
                    edges=(new_e.ravel(), new_ends, new_faces),
                    sharpness=_children_sharpness(mesh.edge_sharpness(), len(idx)),
                    corner=_children_corner(mesh.vertex_corner(), ne + nf))


def catmull_clark_limit(mesh: Polygons, boundary: str = "edgeAndCorner") -> np.ndarray:
    """Limit positions of the vertices of an all-quad mesh (after ≥ 1 level).

    Interior vertex of valence n: (n² P + 4 Σ edge neighbours + Σ diagonal
    neighbours) / (n (n + 5)); boundary vertex: (a + 4 P + b) / 6.
    """
    p = mesh.points
    nv = len(p)
    q = mesh.indices.reshape(-1, 4)
    n_faces_v = np.bincount(q.ravel(), minlength=nv).astype(np.float64)
    _e, ends, edge_faces = mesh.edge_table()
    n = np.bincount(ends.ravel(), minlength=nv).astype(np.float64)
    # edge neighbours once each, over the unique edges; diagonals once per quad
    e_sum = _scatter_add(ends.ravel(), p[ends[:, ::-1].ravel()], nv)
    d_sum = np.zeros_like(p)
    for k in range(4):
        d_sum += _scatter_add(q[:, k], p[q[:, (k + 2) % 4]], nv)
    with np.errstate(invalid="ignore", divide="ignore"):
        lim = (n[:, None] ** 2 * p + 4.0 * e_sum + d_sum) / (n * (n + 5.0))[:, None]
    lim = _limit_sharpness(mesh, p, ends, edge_faces, lim)
    nb = np.bincount(ends[edge_faces == 1].ravel(), minlength=nv)
    return np.where(_pinned(nb, n, n_faces_v, ends, edge_faces, boundary)[:, None], p, lim)


def _limit_sharpness(mesh, p, ends, edge_faces, smooth_limit):
    """Limit positions on creases and boundaries, (a + 4P + b) / 6, and at
    corners, P. Sharpness left below 1/2 at the last level counts as smooth
    (an approximation for semi-sharp creases)."""
    _s, k, nsum, savg = _sharp_rules(mesh, p, ends, edge_faces)
    sharp = savg >= 0.5
    lim = np.where(((k == 2) & sharp)[:, None], (4.0 * p + nsum) / 6.0, smooth_limit)
    lim = np.where(((k > 2) & sharp)[:, None], p, lim)
    return np.where((mesh.vertex_corner() >= 0.5)[:, None], p, lim)


def fan_triangles(counts: np.ndarray, indices: np.ndarray):
    """Fan triangulation: (corner index triples (T,3), face of each triangle)."""
    counts = np.asarray(counts, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    if len(counts) and np.all(counts == counts[0]) and counts[0] >= 3:
        k = int(counts[0])
        s = np.repeat(starts, k - 2)
        j = np.tile(np.arange(1, k - 1, dtype=np.int64), len(counts))
        return np.stack([s, s + j, s + j + 1], axis=1), np.repeat(np.arange(len(counts)), k - 2)
    ntri = np.maximum(counts - 2, 0)
    face = np.repeat(np.arange(len(counts)), ntri)
    first = np.concatenate([[0], np.cumsum(ntri)[:-1]]).astype(np.int64)
    k = np.arange(int(ntri.sum())) - first[face] + 1
    s = starts[face]
    return np.stack([s, s + k, s + k + 1], axis=1), face


def _loop_beta(n: np.ndarray) -> np.ndarray:
    """Loop's vertex weight: (5/8 − (3/8 + 1/4 cos(2π/n))²) / n."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return (0.625 - (0.375 + 0.25 * np.cos(2.0 * np.pi / n)) ** 2) / n


def loop_step(mesh: Polygons, boundary: str = "edgeAndCorner") -> Polygons:
    """One level of Loop refinement of a triangle mesh."""
    p = mesh.points
    nv = len(p)
    t = mesh.indices.reshape(-1, 3)
    nt = len(t)
    # corner edges: (a,b), (b,c), (c,a) with opposite vertex c, a, b
    opp = t[:, [2, 0, 1]].ravel()
    e_of_c, ends, edge_faces = mesh.edge_table()
    ne = len(ends)
    # edge points: 3/8 (a + b) + 1/8 (c + d); boundary: midpoints
    s_eff, k, ksum, savg = _sharp_rules(mesh, p, ends, edge_faces)
    opp_sum = _scatter_add(e_of_c, p[opp], ne)
    a, b = p[ends[:, 0]], p[ends[:, 1]]
    smooth_ep = np.where((edge_faces == 2)[:, None], 0.375 * (a + b) + 0.125 * opp_sum, 0.5 * (a + b))
    ep = smooth_ep + np.clip(s_eff, 0.0, 1.0)[:, None] * (0.5 * (a + b) - smooth_ep)
    # vertex points: (1 − nβ) P + β Σ neighbours; creases and boundaries: 3/4 P + 1/8 (a + b)
    n = np.bincount(ends.ravel(), minlength=nv).astype(np.float64)
    nsum = _scatter_add(ends.ravel(), p[ends[:, ::-1].ravel()], nv)
    beta = _loop_beta(n)
    vp = (1.0 - n * beta)[:, None] * p + beta[:, None] * nsum
    vp = _apply_vertex_sharpness(p, vp, k, ksum, savg, mesh.vertex_corner())
    nb = np.bincount(ends[edge_faces == 1].ravel(), minlength=nv)
    n_faces_v = np.bincount(t.ravel(), minlength=nv)
    vp = np.where(_pinned(nb, n, n_faces_v, ends, edge_faces, boundary)[:, None], p, vp)
    new_p = np.concatenate([vp, ep])
    e = e_of_c.reshape(nt, 3)  # e[:,0] = ab, e[:,1] = bc, e[:,2] = ca
    m = nv + e
    tris = np.concatenate([
        np.stack([t[:, 0], m[:, 0], m[:, 2]], 1),
        np.stack([m[:, 0], t[:, 1], m[:, 1]], 1),
        np.stack([m[:, 2], m[:, 1], t[:, 2]], 1),
        np.stack([m[:, 0], m[:, 1], m[:, 2]], 1),
    ])
    # edges of the children: halves of the old edges, and the 3 inner edges
    # of each old triangle: k=0 (ab, bc), k=1 (bc, ca), k=2 (ca, ab)
    inner = 2 * ne + 3 * np.arange(nt, dtype=np.int64)[:, None] + np.arange(3)
    h = lambda k, v: _half(e[:, k], t[:, v], ends)  # noqa: E731 - half of edge k at corner v
    new_e = np.concatenate([
        np.stack([h(0, 0), inner[:, 2], h(2, 0)], 1),
        np.stack([h(0, 1), h(1, 1), inner[:, 0]], 1),
        np.stack([inner[:, 1], h(1, 2), h(2, 2)], 1),
        np.stack([inner[:, 0], inner[:, 1], inner[:, 2]], 1),
    ])
    split, split_faces = _split_edges(ends, edge_faces, nv)
    inner_ends = np.stack([m[:, [0, 1]], m[:, [1, 2]], m[:, [2, 0]]], axis=1).reshape(-1, 2)
    new_ends = np.concatenate([split, inner_ends])
    new_faces = np.concatenate([split_faces, np.full(3 * nt, 2, dtype=split_faces.dtype)])
    return Polygons(new_p, np.full(len(tris), 3), tris.ravel(), np.tile(mesh.hole, 4),
                    edges=(new_e.ravel(), new_ends, new_faces),
                    sharpness=_children_sharpness(mesh.edge_sharpness(), 3 * nt),
                    corner=_children_corner(mesh.vertex_corner(), ne))


def loop_limit(mesh: Polygons, boundary: str = "edgeAndCorner") -> np.ndarray:
    """Limit positions of a Loop mesh's vertices: interior
    (1 − nχ) P + χ Σ neighbours with χ = 1/(3/(8β) + n); boundary (a + 4P + b)/6."""
    p = mesh.points
    nv = len(p)
    t = mesh.indices.reshape(-1, 3)
    _e, ends, edge_faces = mesh.edge_table()
    n = np.bincount(ends.ravel(), minlength=nv).astype(np.float64)
    nsum = _scatter_add(ends.ravel(), p[ends[:, ::-1].ravel()], nv)
    with np.errstate(invalid="ignore", divide="ignore"):
        chi = 1.0 / (3.0 / (8.0 * _loop_beta(n)) + n)
        lim = (1.0 - n * chi)[:, None] * p + chi[:, None] * nsum
    lim = _limit_sharpness(mesh, p, ends, edge_faces, lim)
    nb = np.bincount(ends[edge_faces == 1].ravel(), minlength=nv)
    n_faces_v = np.bincount(t.ravel(), minlength=nv)
    return np.where(_pinned(nb, n, n_faces_v, ends, edge_faces, boundary)[:, None], p, lim)


def refine(mesh: Polygons, scheme: str, level: int, *, boundary: str = "edgeAndCorner",
           limit: bool = True) -> Polygons:
    """Refine ``level`` times with ``scheme`` ("catmullClark" or "loop"), then
    (``limit``) move the vertices to the limit surface. Level 0 returns the
    cage (as triangles for loop) untouched. Hole faces are dropped. The
    result's ``face_parent`` (F,) gives the cage face each refined face came
    from (for GeomSubsets, which name cage faces)."""
    level = int(level)
    if level < 0 or level > MAX_LEVEL:
        raise ValueError(f"subdivision level must be in [0, {MAX_LEVEL}], not {level}")
    mesh, parent = _loop_ready(mesh, scheme)
    step = {CATMULL_CLARK: catmull_clark_step, LOOP: loop_step}[scheme]
    for _ in range(level):
        # Catmull-Clark makes one quad per corner, in corner order; Loop four blocks of the triangles
        parent = np.repeat(parent, mesh.counts) if scheme == CATMULL_CLARK else np.tile(parent, 4)
        mesh = step(mesh, boundary)
    if limit and level > 0:
        lim = (catmull_clark_limit if scheme == CATMULL_CLARK else loop_limit)(mesh, boundary)
        mesh = Polygons(lim, mesh.counts, mesh.indices, mesh.hole)
    if mesh.hole.any():
        keep = ~mesh.hole
        face = np.repeat(np.arange(len(mesh.counts)), mesh.counts)
        mesh = Polygons(mesh.points, mesh.counts[keep], mesh.indices[keep[face]])
        parent = parent[keep]
    mesh.face_parent = parent
    return mesh


def refine_face_varying(values: np.ndarray, counts: np.ndarray, hole: np.ndarray, level: int) -> np.ndarray:
    """Face-varying data (one row per face-vertex corner of the cage) through ``level``
    Catmull-Clark steps with linear interpolation (OpenSubdiv's "all linear" face-varying
    rule): a child corner takes its corner's value, the mean of its edge's two corners or the
    mean of its face, in the corner order of catmull_clark_step, holes dropped as refine()
    drops them. Returns one row per corner of the refined faces."""
    values = np.asarray(values, dtype=np.float64)
    counts = np.asarray(counts, dtype=np.int64)
    hole = np.asarray(hole, dtype=bool)
    for _ in range(int(level)):
        face, nxt, prv = _corner_topology(counts)
        centre = _scatter_add(face, values, len(counts)) / counts[:, None]
        # the quad of old corner c is (v_c, e_c, f, e_prev), as in catmull_clark_step
        quads = np.stack([values, 0.5 * (values + values[nxt]), centre[face], 0.5 * (values[prv] + values)], axis=1)
        values = quads.reshape(-1, values.shape[1])
        hole = hole[face]
        counts = np.full(len(face), 4, dtype=np.int64)
    if hole.any():
        values = values[np.repeat(~hole, counts)]
    return values


def _loop_ready(mesh: Polygons, scheme: str) -> tuple[Polygons, np.ndarray]:
    """Loop refines triangles: other polygons are fan-triangulated first. Returns the
    mesh and, per face of it, the face of ``mesh`` it came from."""
    if scheme != LOOP or not np.any(mesh.counts != 3):
        return mesh, np.arange(len(mesh.counts), dtype=np.int64)
    tri, face = fan_triangles(mesh.counts, mesh.indices)
    return (Polygons(mesh.points, np.full(len(tri), 3), mesh.indices[tri].ravel(), mesh.hole[face],
                     crease_pairs=mesh.crease_pairs, crease_sharpness=mesh.crease_sharpness, corner=mesh.corner),
            np.asarray(face, np.int64))


def limit_distance(mesh: Polygons, scheme: str, *, boundary: str = "edgeAndCorner") -> float:
    """The largest distance between a vertex of one refinement step and its
    limit position (units of the mesh's points): how far the level-1 control
    mesh lies from the limit surface. It falls about 4x per further level, as
    the chord error does (see the table above), so the facet error of level L
    is about ``limit_distance * 4**(1 - L)`` (facet_error)."""
    if len(mesh.counts) == 0:
        return 0.0
    one = {CATMULL_CLARK: catmull_clark_step, LOOP: loop_step}[scheme](_loop_ready(mesh, scheme)[0], boundary)
    lim = (catmull_clark_limit if scheme == CATMULL_CLARK else loop_limit)(one, boundary)
    d = np.linalg.norm(lim - one.points, axis=1)
    d = d[np.isfinite(d)]
    return float(d.max()) if d.size else 0.0


def facet_error(limit_distance_1: float, level: int) -> float:
    """Estimated distance between the flat triangles of refinement level
    ``level`` and the limit surface, from ``limit_distance`` (level 1's)."""
    return float(limit_distance_1) * 4.0 ** (1 - int(level))


def level_for_facet_error(limit_distance_1: float, tolerance: float, *, max_level: int = 3) -> int:
    """The lowest level in [0, max_level] whose facet_error is within ``tolerance``."""
    if not (np.isfinite(tolerance) and tolerance > 0):
        return int(max_level)
    for level in range(int(max_level) + 1):
        if facet_error(limit_distance_1, level) <= tolerance:
            return level
    return int(max_level)


def edge_length_p90(points: np.ndarray, counts: np.ndarray, indices: np.ndarray) -> float:
    """The 90th percentile of the polygon edge lengths (units of the points); 0 for no edges."""
    counts = np.asarray(counts, dtype=np.int64)
    idx = np.asarray(indices, dtype=np.int64)
    if len(idx) == 0:
        return 0.0
    _face, nxt, _prv = _corner_topology(counts)
    return float(np.percentile(np.linalg.norm(points[idx[nxt]] - points[idx], axis=1), 90))


def level_for_edge(edge: float, spacing: float, *, edges_per_spacing: float = 2.0, min_level: int = 1,
                   max_level: int = 4) -> int:
    """The level at which an edge of length ``edge`` (halved per level) falls
    within ``edges_per_spacing`` spacings, within [min_level, max_level]."""
    target = edges_per_spacing * float(spacing)
    if not (np.isfinite(target) and target > 0) or edge <= target:
        return int(min_level)
    return int(np.clip(np.ceil(np.log2(edge / target)), min_level, max_level))


#: refinement never makes more faces than this per mesh (32 M triangles: 1.2 GB of corner normals alone)
MAX_REFINED_FACES = 16_000_000


def refined_faces(counts: np.ndarray, scheme: str, level: int) -> int:
    """How many faces ``level`` refinement steps make from the cage ``counts``."""
    counts = np.asarray(counts, dtype=np.int64)
    if level <= 0:
        return int(len(counts))
    if scheme == LOOP:
        return int(np.maximum(counts - 2, 0).sum()) * 4 ** level
    return int(counts.sum()) * 4 ** (level - 1)


def capped_level(counts: np.ndarray, scheme: str, level: int, budget: int | None = None) -> int:
    """The highest level ≤ ``level`` whose refinement stays within ``budget``
    faces (MAX_REFINED_FACES by default)."""
    budget = MAX_REFINED_FACES if budget is None else budget
    while level > 0 and refined_faces(counts, scheme, level) > budget:
        level -= 1
    return level


def level_for_spacing(points: np.ndarray, counts: np.ndarray, indices: np.ndarray, spacing: float | None, *,
                      edges_per_spacing: float = 2.0, min_level: int = 1, max_level: int = 4,
                      default_level: int = 3) -> int:
    """The refinement level at which the refined edges (cage edges / 2^L) fall
    below ``edges_per_spacing`` sample spacings, within [min_level, max_level];
    ``default_level`` when no spacing is given."""
    if spacing is None or not np.isfinite(spacing) or spacing <= 0:
        return default_level
    if len(indices) == 0:
        return min_level
    return level_for_edge(edge_length_p90(points, counts, indices), spacing, edges_per_spacing=edges_per_spacing,
                          min_level=min_level, max_level=max_level)
