"""Area-uniform, stratified surface samples for the bake.

Each mesh's triangles are laid end to end on a line of cumulative area, and N
samples sit at (k + φ)·h on it, with h = A/N ≈ spacing² and φ a random offset
hashed from (seed, prim path): systematic sampling, so every triangle gets
its expected share of samples to within one and every sample carries the
same area h, which makes the areas sum to the mesh's area exactly. Within a
triangle the samples' positions along that line give one coordinate,
equally spaced; a golden-ratio Kronecker sequence with an offset hashed from
(seed, prim path, triangle index) gives the other; Heitz's low-distortion
area-preserving map (2019) takes the pair onto the triangle. The result is a
lattice-like, blue-noise-like set in each triangle.

Nothing depends on the camera or on other meshes: a static mesh gets the
same samples in every frame for a given seed. A deforming mesh's samples
move with its surface and slide a little as its triangle areas change.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pointsss.errors import InputError
from pointsss.lighting.qmc import hash_combine, mix64, string_hash, unit_floats
from pointsss.lighting.rays import parallel_slices

# Golden-ratio conjugate: the Kronecker step of the second coordinate.
_GOLDEN_STEP = (math.sqrt(5.0) - 1.0) / 2.0
_BELOW_ONE = float(np.nextafter(1.0, 0.0))
# Samples per pass: keeps the temporaries in cache and memory bounded.
_CHUNK = 1 << 17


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
    mesh_index (N,) i32 into the meshes sampled, triangle (N,) i32 in that mesh."""

    positions: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    mesh_index: np.ndarray
    triangle: np.ndarray

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    @property
    def total_area(self) -> float:
        return float(self.areas.sum(dtype=np.float64))

    def select(self, index: Any) -> Samples:
        return Samples(self.positions[index], self.normals[index], self.areas[index], self.mesh_index[index],
                       self.triangle[index])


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
    return [_Mesh(getattr(m, "prim_path", ""), np.asarray(m.points), np.asarray(m.triangles),
                  None if getattr(m, "normals", None) is None else np.asarray(m.normals)) for m in meshes]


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
    t = t.astype(np.int64)
    out = (t < 0) | (t >= p.shape[0])
    if out.any():
        raise InputError(f"{name}: triangle {int(np.argmax(out.any(axis=1)))} indexes outside its {p.shape[0]} points")
    n = m.normals
    if n is not None:
        n = np.asarray(n, dtype=np.float64)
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


def sample_surface(meshes: Any, spacing: Any, seed: int = 0, *, threads: int = 0) -> Samples:
    """Area-uniform stratified samples about `spacing` scene units apart (one per spacing² of area).

    meshes: a MeshInstance, a list of them, or (points, triangles[, normals]).
    spacing: one number for every mesh, or one per mesh (groups of different
    densities). Every mesh with area gets at least one sample; the areas of a
    mesh's samples sum to its area. Deterministic for a seed, whatever the
    thread count (threads: 0 for every available core).
    """
    mesh_list = _as_meshes(meshes)
    spacings = _spacings(spacing, len(mesh_list))
    parts: list[tuple[np.ndarray, ...]] = []
    seed_hash = mix64(np.array([np.uint64(int(seed) & 0xFFFFFFFFFFFFFFFF)]))
    for i, mesh in enumerate(mesh_list):
        cell = spacings[i] * spacings[i]
        p, t, n = _check(i, mesh)
        if t.shape[0] == 0:
            continue
        v0, v1, v2 = p[t[:, 0]], p[t[:, 1]], p[t[:, 2]]
        cross = np.cross(v1 - v0, v2 - v0)
        area = 0.5 * np.linalg.norm(cross, axis=1)
        cum = np.cumsum(area)
        total = float(cum[-1])
        if not total > 0:
            continue
        count = max(1, int(round(total / cell)))
        h = total / count
        if count > 2**31 - 1:
            raise InputError(f"mesh {i} ({mesh.prim_path}): {count} samples at spacing {spacings[i]} is too many")
        cum_prev = np.concatenate([[0.0], cum[:-1]])
        mesh_hash = hash_combine(seed_hash, np.uint64(string_hash(mesh.prim_path)))
        phi = float(unit_floats(mesh_hash)[0])
        # per-triangle data for p = v2 + b0 (v0 − v2) + b1 (v1 − v2)
        e0, e1 = v0 - v2, v1 - v2
        geo = (cross / np.maximum(2.0 * area, np.finfo(np.float64).tiny)[:, None]).astype(np.float32)
        n0 = n1 = n2 = None
        n0 = n1 = n2 = None
        if n is not None:
            n2 = n[:, 2].astype(np.float32)
            n0, n1 = n[:, 0].astype(np.float32) - n2, n[:, 1].astype(np.float32) - n2

        # one pass per slice of samples; the closure runs to completion inside this iteration
        def run(lo: int, hi: int) -> tuple[np.ndarray, ...]:
            k = np.arange(lo, hi, dtype=np.int64)
            s = (k + phi) * h
            tri = np.minimum(np.searchsorted(cum, s, side="right"), t.shape[0] - 1)
            with np.errstate(divide="ignore", invalid="ignore"):
                u1 = np.clip((s - cum_prev[tri]) / area[tri], 0.0, _BELOW_ONE)
            # rank of each sample within its triangle (tri is sorted); a triangle cut by the chunk
            # boundary keeps counting from its first sample in the mesh
            first = np.searchsorted(tri, tri, side="left") + lo
            cut = tri == tri[0]
            if lo and cut.any():
                first[cut] = _first_sample(float(cum_prev[tri[0]]), phi, h)
            psi = unit_floats(hash_combine(np.broadcast_to(mesh_hash, tri.shape), tri))
            u2 = np.mod((k - first) * _GOLDEN_STEP + psi, 1.0)
            # Heitz 2019 low-distortion square-to-triangle map (area preserving)
            d = u2 - u1
            b0 = 0.5 * (u1 - np.minimum(d, 0.0))
            b1 = 0.5 * (u2 + np.maximum(d, 0.0))
            pos = np.take(v2, tri, axis=0)
            pos += b0[:, None] * np.take(e0, tri, axis=0)
            pos += b1[:, None] * np.take(e1, tri, axis=0)
            if n is None:
                nrm = np.take(geo, tri, axis=0)
            else:
                f0, f1 = b0.astype(np.float32)[:, None], b1.astype(np.float32)[:, None]
                nrm = np.take(n2, tri, axis=0)
                nrm += f0 * np.take(n0, tri, axis=0)
                nrm += f1 * np.take(n1, tri, axis=0)
                ln = np.sqrt(np.einsum("ij,ij->i", nrm, nrm))
                bad = ~(np.isfinite(ln) & (ln > 1e-6))
                nrm /= np.where(bad, 1.0, ln)[:, None]
                if bad.any():
                    nrm[bad] = geo[tri[bad]]
            return (pos, nrm, np.full(k.size, h, np.float32), np.full(k.size, i, np.int32),
                    tri.astype(np.int32))

        parts.extend(parallel_slices(count, threads, run, min_size=_CHUNK, max_size=_CHUNK))
    if not parts:
        return Samples(np.zeros((0, 3)), np.zeros((0, 3), np.float32), np.zeros(0, np.float32),
                       np.zeros(0, np.int32), np.zeros(0, np.int32))
    return Samples(*(np.concatenate([part[j] for part in parts]) for j in range(5)))
