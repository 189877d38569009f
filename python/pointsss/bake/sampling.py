"""Area-uniform, blue-noise surface samples for the bake.

Default method, ``"elimination"``: weighted sample elimination (Yuksel 2015)
over every mesh of a region (a scatter group at one spacing) at once. Each
mesh gets OVERSAMPLE times its share of candidates, placed by systematic
sampling along the line of its cumulative triangle area (every triangle gets
its expected share to within one) at a uniformly random point of the
triangle, hashed from (seed, prim path, candidate index). The core
(pointsss._core.eliminate_samples) then removes candidates, the most crowded
first, until the region keeps round(area / spacing²) of them: a Poisson-disk
set across triangle and mesh boundaries alike, without the per-triangle
patterns a lattice leaves. A mesh that would keep none keeps its last
eliminated candidate, so every mesh with area gets at least one sample.

The samples carry the areas of their Voronoi cells (in each sample's
tangent plane, pointsss._core.voronoi_areas), which add up to their mesh's
area; the cells left open at an open border share the area the closed ones
leave. Equal shares would let the cells' spread (about 10 % for a
Poisson-disk set) into every integral, where a lattice's cells are all
alike. Candidates interact by 3D distance when their facets are less than
120° apart, so the two sides of a sheet thinner than the spacing keep their
own samples. Along an open border (a mesh edge no other triangle of the
region shares) candidates lack neighbours on one side and survive more
often: on a flat square the half spacing next to the border holds 1.35
times the mean density and the next half 0.93.

``"stratified"`` (the former default) keeps each mesh to itself: its N
samples sit at (k + φ)·h on its line of cumulative area, with h = A/N ≈
spacing² and φ hashed from (seed, prim path); within a triangle the line
gives one coordinate and a golden-ratio Kronecker sequence hashed from
(seed, prim path, triangle) the other. The result is a lattice per
triangle, whose direction changes at triangle boundaries.

Either way Heitz's low-distortion area-preserving map (2019) takes the unit
square onto each triangle, every sample records its triangle and its
barycentric coordinates (for the shadow terminator offset,
pointsss.lighting.terminator), and nothing depends on the camera: a static
mesh gets the same samples in every frame for a given seed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pointsss.errors import InputError
from pointsss.lighting.qmc import hash_combine, mix64, string_hash, unit_floats
from pointsss.lighting.rays import available_threads, parallel_slices

METHODS = ("elimination", "stratified")
DEFAULT_METHOD = "stratified"
#: candidates per kept sample (Yuksel 2015 uses 5): on the unit square at 4096 samples, 3, 4 and 5 gave a
#: low band (below half the sampling frequency) of 0.157, 0.140, 0.132 of white noise's power and minimum
#: neighbour distances of 0.61, 0.63, 0.63 d_max; 3 takes about 0.6 of 4's time
OVERSAMPLE = 3.0
#: the oversampling shrinks (to no less than MIN_OVERSAMPLE) so that a bake holds at most this many candidates
MAX_CANDIDATES = 1 << 26
MIN_OVERSAMPLE = 2.0
#: Voronoi cells are cut by the neighbours within this many spacings (a cell of a Poisson-disk set reaches
#: about 0.7 spacing); one still open at this reach lies on an open border
VORONOI_REACH = 2.0
# Golden-ratio conjugate: the Kronecker step of the stratified method's second coordinate.
_GOLDEN_STEP = (math.sqrt(5.0) - 1.0) / 2.0
_BELOW_ONE = float(np.nextafter(1.0, 0.0))
# Samples per pass: keeps the temporaries in cache and memory bounded.
_CHUNK = 1 << 17
# Salt of the candidates' in-triangle coordinates (apart from the stratified method's hashes).
_CANDIDATE_SALT = 0x5E1EC7


def _first_sample(start: float, phi: float, h: float) -> int:
    """Index of the first sample in the triangle that starts at `start` on the line: least k with (k + φ)h ≥ start."""
    k = max(0, math.ceil(start / h - phi))
    # guard the float rounding of the comparison the searchsorted made
    while k > 0 and (k - 1 + phi) * h >= start:
        k -= 1
    while (k + phi) * h < start:
        k += 1
    return k


@dataclass
class Samples:
    """Surface samples: positions (N,3) f64 world, normals (N,3) f32 unit, areas (N,) f32 scene units²,
    mesh_index (N,) i32 into the meshes sampled, triangle (N,) i32 in that mesh, barycentric (N,3) f32
    weights of the triangle's corners 0, 1, 2 (position = Σ b_k · corner k)."""

    positions: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    mesh_index: np.ndarray
    triangle: np.ndarray
    barycentric: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.barycentric is None:
            self.barycentric = np.zeros((len(self.areas), 3), np.float32)

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    @property
    def total_area(self) -> float:
        return float(self.areas.sum(dtype=np.float64))

    def select(self, index: Any) -> Samples:
        return Samples(self.positions[index], self.normals[index], self.areas[index], self.mesh_index[index],
                       self.triangle[index], self.barycentric[index])


def spacing_from_mfp(mfp_min: Any, samples_per_mfp: float) -> float:
    """Sample spacing (scene units) that puts `samples_per_mfp` samples across the shortest mean free path."""
    mfp = float(np.min(np.asarray(mfp_min, dtype=np.float64)))
    k = float(samples_per_mfp)
    if not (math.isfinite(mfp) and mfp > 0):
        raise InputError(f"mean free path must be positive and finite, got {mfp}")
    if not (math.isfinite(k) and k > 0):
        raise InputError(f"samples per mean free path must be positive and finite, got {k}")
    return mfp / k


@dataclass
class _Mesh:
    prim_path: str
    points: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray | None


def _as_meshes(meshes: Any) -> list[_Mesh]:
    if isinstance(meshes, tuple) and len(meshes) in (2, 3) and isinstance(meshes[0], np.ndarray | list):
        pts, tris = meshes[0], meshes[1]
        nrm = meshes[2] if len(meshes) == 3 else None
        return [_Mesh("", np.asarray(pts), np.asarray(tris), None if nrm is None else np.asarray(nrm))]
    if hasattr(meshes, "triangles"):
        meshes = [meshes]
    if not isinstance(meshes, Sequence):
        raise InputError("sample_surface takes a MeshInstance, a list of them, or (points, triangles, normals)")
    return [_as_mesh(m) for m in meshes]


def _as_mesh(m: Any) -> _Mesh:
    """A mesh's arrays for sampling; a placement's world arrays made for it, not kept on the placement
    (the lighting reads the corners it needs from the placement again: pointsss.scene.mesh.PlacedMesh)."""
    if hasattr(m, "world_points"):
        nrm = m.world_normals()
        return _Mesh(getattr(m, "prim_path", ""), np.asarray(m.world_points()), np.asarray(m.triangles),
                     None if nrm is None else np.asarray(nrm))
    return _Mesh(getattr(m, "prim_path", ""), np.asarray(m.points), np.asarray(m.triangles),
                 None if getattr(m, "normals", None) is None else np.asarray(m.normals))


def _check(i: int, m: _Mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    name = f"mesh {i} ({m.prim_path or 'unnamed'})"
    p = np.asarray(m.points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"{name}: points must have shape (V, 3), got {p.shape}")
    bad = ~np.isfinite(p).all(axis=1)
    if bad.any():
        raise InputError(f"{name}: points hold a non-finite value at index {int(np.argmax(bad))}")
    t = np.asarray(m.triangles)
    if t.size == 0:
        return p, np.zeros((0, 3), np.int64), None
    if t.ndim != 2 or t.shape[1] != 3 or not np.issubdtype(t.dtype, np.integer):
        raise InputError(f"{name}: triangles must be integer (T, 3), got {t.dtype} {t.shape}")
    if t.dtype not in (np.int32, np.int64):
        t = t.astype(np.int64)
    out = (t.min(axis=1) < 0) | (t.max(axis=1) >= p.shape[0])
    if out.any():
        raise InputError(f"{name}: triangle {int(np.argmax(out))} indexes outside its {p.shape[0]} points")
    n = m.normals
    if n is not None:
        n = np.asarray(n)  # float32 corner normals stay float32: they are cast to float32 where used
        if n.dtype not in (np.float32, np.float64):
            n = n.astype(np.float64)
        if n.shape == (t.shape[0], 3, 3):
            pass
        elif n.shape == p.shape:
            n = n[t]  # per-vertex normals to per-corner
        else:
            raise InputError(f"{name}: normals must be per corner (T,3,3) or per vertex (V,3), got {n.shape}")
    return p, t, n


def _spacings(spacing: Any, n: int) -> list[float]:
    """One spacing per mesh from a number or a sequence of n numbers."""
    values = [spacing] * n if np.ndim(spacing) == 0 else list(np.asarray(spacing, dtype=np.float64).ravel())
    if len(values) != n:
        raise InputError(f"spacing: {len(values)} values for {n} meshes")
    for v in values:
        if not (math.isfinite(float(v)) and float(v) > 0):
            raise InputError(f"spacing must be positive and finite (scene units), got {v}")
    return [float(v) for v in values]


class _Prepared:
    """One mesh's triangles, ready to place samples: p = v2 + b0 (v0 − v2) + b1 (v1 − v2)."""

    def __init__(self, index: int, mesh: _Mesh, seed_hash: np.ndarray):
        self.index = index
        self.prim_path = mesh.prim_path
        p, t, n = _check(index, mesh)
        self.t = t
        self.total = 0.0
        if t.shape[0] == 0:
            return
        # the mesh's own points and triangles, not per-triangle float64 copies of its corners and edges
        # (72 bytes a triangle): corners and edges are gathered for the triangles a pass samples
        self.p = p
        v0, v1, v2 = p[t[:, 0]], p[t[:, 1]], p[t[:, 2]]
        cross = np.cross(v1 - v0, v2 - v0)
        del v0, v1, v2
        self.area = 0.5 * np.linalg.norm(cross, axis=1)
        self.cum = np.cumsum(self.area)
        self.total = float(self.cum[-1])
        self.geo = (cross / np.maximum(2.0 * self.area, np.finfo(np.float64).tiny)[:, None]).astype(np.float32)
        del cross
        self.has_normals = n is not None
        if n is not None:
            self.n2 = n[:, 2].astype(np.float32)
            self.n0, self.n1 = n[:, 0].astype(np.float32) - self.n2, n[:, 1].astype(np.float32) - self.n2
        self.hash = hash_combine(seed_hash, np.uint64(string_hash(mesh.prim_path)))
        self.phi = float(unit_floats(self.hash)[0])
        used = np.zeros(len(p), bool)
        used[t.ravel()] = True
        lo, hi = p[used].min(axis=0), p[used].max(axis=0)
        self.centre = 0.5 * (lo + hi)

    def cum_prev(self, tri: np.ndarray) -> np.ndarray:
        """The cumulative area before each of the triangles ``tri``."""
        return np.where(tri > 0, self.cum[np.maximum(tri - 1, 0)], 0.0)

    def corners(self, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(v2, v0 − v2, v1 − v2) of the triangles ``tri``, float64."""
        t = np.take(self.t, tri, axis=0)
        v2 = np.take(self.p, t[:, 2], axis=0)
        return v2, np.take(self.p, t[:, 0], axis=0) - v2, np.take(self.p, t[:, 1], axis=0) - v2

    def line_triangles(self, k: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
        """Positions s = (k + φ)h on the line of cumulative area, and their triangles."""
        s = (k + self.phi) * h
        return s, np.minimum(np.searchsorted(self.cum, s, side="right"), self.t.shape[0] - 1)

    def place(self, tri: np.ndarray, b0: np.ndarray, b1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World positions (f64) and unit normals (f32, interpolated from the corners when the mesh has them)."""
        pos, e0, e1 = self.corners(tri)
        pos += b0[:, None] * e0
        pos += b1[:, None] * e1
        del e0, e1
        if not self.has_normals:
            return pos, np.take(self.geo, tri, axis=0)
        f0, f1 = b0.astype(np.float32)[:, None], b1.astype(np.float32)[:, None]
        nrm = np.take(self.n2, tri, axis=0)
        nrm += f0 * np.take(self.n0, tri, axis=0)
        nrm += f1 * np.take(self.n1, tri, axis=0)
        ln = np.sqrt(np.einsum("ij,ij->i", nrm, nrm))
        bad = ~(np.isfinite(ln) & (ln > 1e-6))
        nrm /= np.where(bad, 1.0, ln)[:, None]
        if bad.any():
            nrm[bad] = self.geo[tri[bad]]
        return pos, nrm


def _square_to_triangle(u1: np.ndarray, u2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Heitz 2019 low-distortion square-to-triangle map (area preserving): barycentrics of corners 0 and 1."""
    d = u2 - u1
    return 0.5 * (u1 - np.minimum(d, 0.0)), 0.5 * (u2 + np.maximum(d, 0.0))


def _barycentric(b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
    return np.column_stack([b0, b1, np.clip(1.0 - b0 - b1, 0.0, 1.0)]).astype(np.float32)


def _stratified_mesh(m: _Prepared, spacing: float, threads: int) -> list[tuple[np.ndarray, ...]]:
    """The stratified method's samples of one mesh (see the module's text)."""
    count = max(1, int(round(m.total / (spacing * spacing))))
    if count > 2**31 - 1:
        raise InputError(f"mesh {m.index} ({m.prim_path}): {count} samples at spacing {spacing} is too many")
    h = m.total / count

    # one pass per slice of samples; the closure runs to completion inside this call
    def run(lo: int, hi: int) -> tuple[np.ndarray, ...]:
        k = np.arange(lo, hi, dtype=np.int64)
        s, tri = m.line_triangles(k, h)
        with np.errstate(divide="ignore", invalid="ignore"):
            u1 = np.clip((s - m.cum_prev(tri)) / m.area[tri], 0.0, _BELOW_ONE)
        # rank of each sample within its triangle (tri is sorted); a triangle cut by the chunk
        # boundary keeps counting from its first sample in the mesh
        first = np.searchsorted(tri, tri, side="left") + lo
        cut = tri == tri[0]
        if lo and cut.any():
            first[cut] = _first_sample(float(m.cum_prev(tri[:1])[0]), m.phi, h)
        psi = unit_floats(hash_combine(np.broadcast_to(m.hash, tri.shape), tri))
        u2 = np.mod((k - first) * _GOLDEN_STEP + psi, 1.0)
        b0, b1 = _square_to_triangle(u1, u2)
        pos, nrm = m.place(tri, b0, b1)
        return (pos, nrm, np.full(k.size, h, np.float32), np.full(k.size, m.index, np.int32),
                tri.astype(np.int32), _barycentric(b0, b1))

    return parallel_slices(count, threads, run, min_size=_CHUNK, max_size=_CHUNK)


def _candidates(m: _Prepared, count: int, origin: np.ndarray, threads: int) -> tuple[np.ndarray, ...]:
    """`count` candidates on one mesh: triangles by systematic sampling of its area, uniformly random points in
    them. Returns tri (c,) i32, b0, b1 (c,) f64, positions relative to `origin` (c,3) f32, facet normals (c,3) f32."""
    h = m.total / count
    salt = hash_combine(m.hash, np.uint64(_CANDIDATE_SALT))

    def run(lo: int, hi: int) -> tuple[np.ndarray, ...]:
        k = np.arange(lo, hi, dtype=np.int64)
        _, tri = m.line_triangles(k, h)
        hk = hash_combine(np.broadcast_to(salt, k.shape), k)
        b0, b1 = _square_to_triangle(unit_floats(hk), unit_floats(mix64(hk)))
        v2, e0, e1 = m.corners(tri)
        pos = v2 - origin
        pos += b0[:, None] * e0
        pos += b1[:, None] * e1
        return tri.astype(np.int32), b0, b1, pos.astype(np.float32), np.take(m.geo, tri, axis=0)

    parts = parallel_slices(count, threads, run, min_size=_CHUNK, max_size=_CHUNK)
    return tuple(np.concatenate([part[j] for part in parts]) for j in range(5))


def _oversample(prepared: list[_Prepared], spacings: list[float]) -> float:
    """Candidates per kept sample: OVERSAMPLE, lowered for a bake so large that the candidates would not fit."""
    planned = sum(m.total / (s * s) for m, s in zip(prepared, spacings))
    if planned <= 0:
        return OVERSAMPLE
    return float(min(OVERSAMPLE, max(MIN_OVERSAMPLE, MAX_CANDIDATES / planned)))


def _eliminate_region(members: list[_Prepared], spacing: float, factor: float, threads: int,
                      ) -> list[tuple[np.ndarray, ...]]:
    """Blue-noise samples over the meshes of one region (one scatter group at one spacing), mesh by mesh."""
    from pointsss import _core

    cell = spacing * spacing
    area = sum(m.total for m in members)
    target = max(1, int(round(area / cell)))
    counts = [max(1, int(round(factor * m.total / cell))) for m in members]
    if sum(counts) > 2**31 - 1:
        raise InputError(f"{members[0].prim_path or 'mesh'} and its group: {target} samples at spacing {spacing} "
                         "are too many")
    origin = np.mean([m.centre for m in members], axis=0)
    cand = [_candidates(m, c, origin, threads) for m, c in zip(members, counts)]
    positions = np.concatenate([c[3] for c in cand])
    facets = np.concatenate([c[4] for c in cand])
    r_max = math.sqrt(area / (2.0 * math.sqrt(3.0) * target))
    threads = available_threads() if threads <= 0 else threads
    removed = np.asarray(_core.eliminate_samples(positions, facets, target, r_max, threads=threads))
    keeps, start = [], 0
    for count in counts:
        keep = removed[start:start + count] < 0
        if not keep.any():  # a mesh too small to hold its own against its neighbours keeps one sample
            keep[int(np.argmax(removed[start:start + count]))] = True
        keeps.append(keep)
        start += count
    kept = np.concatenate(keeps)
    cells = np.asarray(_core.voronoi_areas(positions[kept], facets[kept], VORONOI_REACH * spacing,
                                           threads=threads))
    parts, start = [], 0
    for m, c, keep in zip(members, cand, keeps):
        tri, b0, b1 = c[0][keep], c[1][keep], c[2][keep]
        pos, nrm = m.place(tri.astype(np.int64), b0, b1)
        parts.append((pos, nrm, _mesh_areas(cells[start:start + tri.size], m.total),
                      np.full(tri.size, m.index, np.int32), tri, _barycentric(b0, b1)))
        start += tri.size
    return parts


def _mesh_areas(cells: np.ndarray, total: float) -> np.ndarray:
    """Per-sample areas of one mesh from its samples' Voronoi cells, adding up to the mesh's area: closed
    cells keep their own; the cells left open at an open border share what remains (the mesh's mean share
    when the closed cells leave less than half of it to them, and then all are scaled to the total)."""
    closed = cells > 0
    open_count = int((~closed).sum())
    areas = np.where(closed, cells, 0.0)
    if open_count:
        share = total / cells.size
        rest = total - float(areas.sum())
        areas[~closed] = rest / open_count if rest >= 0.5 * share * open_count else share
    return (areas * (total / areas.sum())).astype(np.float32)


def _regions(prepared: list[_Prepared], spacings: list[float], groups: Any) -> list[list[int]]:
    """Mesh indices per region: meshes of one group at one spacing, in mesh order; each mesh alone without groups."""
    if groups is None:
        return [[m.index] for m in prepared if m.total > 0]
    keys = list(groups)
    if len(keys) != len(prepared):
        raise InputError(f"groups: {len(keys)} values for {len(prepared)} meshes")
    regions: dict[tuple[Any, float], list[int]] = {}
    for m in prepared:
        if m.total > 0:
            regions.setdefault((keys[m.index], spacings[m.index]), []).append(m.index)
    return list(regions.values())


def sample_surface(meshes: Any, spacing: Any, seed: int = 0, *, groups: Any = None, method: str = DEFAULT_METHOD,
                   threads: int = 0) -> Samples:
    """Area-uniform samples about `spacing` scene units apart (one per spacing² of area).

    meshes: a MeshInstance, a list of them, or (points, triangles[, normals]).
    spacing: one number for every mesh, or one per mesh (groups of different
    densities). groups: one key per mesh (the scatter group's name); with the
    elimination method the meshes of one group at one spacing are sampled as
    one surface, round(its area / spacing²) samples in all, so the pattern
    runs on across their boundaries. Without groups every mesh is sampled on
    its own. method: "elimination" (default) or "stratified" (see the
    module's text). Every mesh with area gets at least one sample; the areas
    of a mesh's samples sum to its area. Deterministic for a seed, whatever
    the thread count (threads: 0 for every available core).
    """
    if method not in METHODS:
        raise InputError(f"unknown sampling method {method!r}: expected one of {', '.join(METHODS)}")
    mesh_list = _as_meshes(meshes)
    spacings = _spacings(spacing, len(mesh_list))
    seed_hash = mix64(np.array([np.uint64(int(seed) & 0xFFFFFFFFFFFFFFFF)]))
    prepared = [_Prepared(i, mesh, seed_hash) for i, mesh in enumerate(mesh_list)]
    regions = _regions(prepared, spacings, groups)
    by_mesh: dict[int, tuple[np.ndarray, ...]] = {}
    if method == "stratified":
        for region in regions:
            for i in region:
                parts = _stratified_mesh(prepared[i], spacings[i], threads)
                by_mesh[i] = tuple(np.concatenate([part[j] for part in parts]) for j in range(6))
    else:
        factor = _oversample([prepared[i] for r in regions for i in r], [spacings[i] for r in regions for i in r])
        for region in regions:
            members = [prepared[i] for i in region]
            for m, part in zip(members, _eliminate_region(members, spacings[region[0]], factor, threads)):
                by_mesh[m.index] = part
    if not by_mesh:
        return Samples(np.zeros((0, 3)), np.zeros((0, 3), np.float32), np.zeros(0, np.float32),
                       np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros((0, 3), np.float32))
    ordered = [by_mesh[i] for i in sorted(by_mesh)]
    return Samples(*(np.concatenate([part[j] for part in ordered]) for j in range(6)))
