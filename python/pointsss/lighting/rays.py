"""Ray queries against all geometry of a shot, through Embree (embreex).

One Embree scene holds every mesh handed in (SSS or not), so that shadow rays
see every occluder of the stage. Embree works in float32; the scene is rebased
around the centre of its bounds in float64 before the cast, so a character
1e5 units from the origin keeps the precision it would have at the origin.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from pointsss.errors import InputError

# Relative self-intersection offset: 2^-16 of the coordinate magnitude, about
# 500 float32 ulps, well above Embree's intersection error and well below any
# feature size a shot resolves.
RELATIVE_OFFSET = 2.0**-16

# Embree's "no hit" distance when tfar is infinite.
_EMBREE_FAR = np.float32(1e37)

# Embree indexes vertices with 32-bit integers.
_MAX_VERTICES = 2**31 - 1

# Batches smaller than this run on the calling thread.
_PARALLEL_MIN_RAYS = 1 << 15


def available_threads() -> int:
    """The threads of "0 threads": the count --threads set, else the CPUs this process was allotted
    (its CPU affinity and cgroup quota; pointsss.resources)."""
    from pointsss.resources import thread_count

    return thread_count()


def parallel_slices(m: int, threads: int, fn: Callable[[int, int], Any], min_size: int = _PARALLEL_MIN_RAYS,
                    max_size: int | None = None) -> list[Any]:
    """Run fn(lo, hi) over contiguous slices of range(m) on `threads` threads; results in slice order.

    Each slice is independent, so results do not depend on the thread count.
    embreex and numpy release the GIL in their loops, so threads run in parallel.
    """
    threads = available_threads() if threads <= 0 else threads
    size = max(min_size, -(-m // max(1, threads)))
    if max_size is not None:
        size = max(1, min(size, max_size))
    bounds = [(lo, min(m, lo + size)) for lo in range(0, m, size)]
    if threads == 1 or len(bounds) <= 1:
        return [fn(lo, hi) for lo, hi in bounds]
    with ThreadPoolExecutor(max_workers=min(threads, len(bounds))) as pool:
        return list(pool.map(lambda b: fn(*b), bounds))


def _as_points(name: str, a: Any, m: int | None = None) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 1 and arr.shape == (3,):
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"{name} must have shape (M, 3), got {arr.shape}")
    if m is not None and arr.shape[0] != m:
        raise InputError(f"{name} has {arr.shape[0]} rows, expected {m} (one per ray)")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise InputError(f"{name} holds a non-finite value at index {int(np.argmax(bad))}")
    return arr


def _as_per_ray(name: str, a: Any, m: int, *, allow_inf: bool) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(m, float(arr))
    if arr.shape != (m,):
        raise InputError(f"{name} must be a scalar or have shape ({m},), got {arr.shape}")
    bad = np.isnan(arr) | (arr < 0) | (~allow_inf & np.isinf(arr))
    if bad.any():
        raise InputError(f"{name} holds a bad value {arr[np.argmax(bad)]} at index {int(np.argmax(bad))}: "
                         "distances must be finite and non-negative")
    return arr


def offset_origins(points: Any, normals: Any, origin: Any = None, min_offset: float = 0.0) -> np.ndarray:
    """Move ray origins off their surface along `normals` to avoid self-hits.

    The offset is RELATIVE_OFFSET × the largest coordinate magnitude of the
    point relative to `origin` (the frame Embree works in; world origin if
    None), and at least `min_offset` scene units, so it grows with the float32
    spacing of the coordinates. Normals need not be unit; zero normals give no
    offset. Returns float64 (M,3).
    """
    p = _as_points("points", points)
    n = _as_points("normals", normals, p.shape[0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    unit = np.divide(n, length, out=np.zeros_like(n), where=length > 0)
    rel = p if origin is None else p - np.asarray(origin, dtype=np.float64)
    eps = np.maximum(RELATIVE_OFFSET * np.abs(rel).max(axis=1, initial=0.0), float(min_offset))
    return p + unit * eps[:, None]


class RayScene:
    """An Embree scene of all the meshes of a shot (pointsss.scene.mesh.MeshInstance).

    `occluded` answers shadow rays; `intersect` finds the first hit (camera
    rays). Ray directions need not be unit: distances t are in units of the
    direction's length, as in Embree.
    """

    def __init__(self, meshes: Sequence[Any], threads: int = 0):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.meshes = list(meshes)
        pts, tris, offs = [], [], [0]
        vbase = 0
        for i, m in enumerate(self.meshes):
            p = np.asarray(m.points, dtype=np.float64)
            t = np.asarray(m.triangles)
            if p.ndim != 2 or p.shape[1] != 3:
                raise InputError(f"mesh {i} ({m.prim_path}): points must have shape (V, 3), got {p.shape}")
            if t.size and (t.ndim != 2 or t.shape[1] != 3):
                raise InputError(f"mesh {i} ({m.prim_path}): triangles must have shape (T, 3), got {t.shape}")
            t = t.reshape(-1, 3).astype(np.int64)
            if t.size and (t.min() < 0 or t.max() >= p.shape[0]):
                raise InputError(f"mesh {i} ({m.prim_path}): a triangle index lies outside its {p.shape[0]} points")
            if not np.isfinite(p).all():
                bad = int(np.argmax(~np.isfinite(p).all(axis=1)))
                raise InputError(f"mesh {i} ({m.prim_path}): points hold a non-finite value at index {bad}")
            if vbase + p.shape[0] > _MAX_VERTICES:
                raise InputError(f"the shot has more than {_MAX_VERTICES} vertices (at mesh {i}, {m.prim_path}): "
                                 "more than one Embree scene can index; lower the subdivision level")
            pts.append(p)
            # int32, as Embree takes them: half the memory of int64 on a shot of tens of millions of triangles
            tris.append((t + vbase).astype(np.int32))
            vbase += p.shape[0]
            offs.append(offs[-1] + t.shape[0])
        self._tri_offsets = np.asarray(offs, dtype=np.int64)
        self._points = np.concatenate(pts) if pts else np.zeros((0, 3))
        self._tris = np.concatenate(tris) if tris else np.zeros((0, 3), np.int32)
        self.n_triangles = int(self._tris.shape[0])
        if self.n_triangles:
            # a mask, not np.unique: the same vertices without sorting or hashing every corner of the shot
            mask = np.zeros(len(self._points), bool)
            mask[self._tris.ravel()] = True
            used = self._points[mask]
        else:
            used = np.zeros((1, 3))
        lo, hi = used.min(axis=0), used.max(axis=0)
        self.origin = 0.5 * (lo + hi)  # float64 rebase centre
        self.extent = float((hi - lo).max())
        local = used - self.origin
        # Vertex magnitudes set Embree's error: offsets are never smaller than this.
        self.min_offset = RELATIVE_OFFSET * float(np.abs(local).max(initial=0.0))
        self.threads = int(threads)  # 0: the count --threads set, else the CPUs this process was allotted
        self.rays_traced = 0  # rays handed to Embree so far (for stats)
        self._count_lock = threading.Lock()
        self._embree = None
        if self.n_triangles:
            self._embree = rtcore_scene.EmbreeScene(robust=True)
            verts = np.ascontiguousarray((self._points - self.origin).astype(np.float32))
            TriangleMesh(self._embree, verts, np.ascontiguousarray(self._tris))

    def commit(self) -> None:
        """Build Embree's BVH now; otherwise the first query builds it."""
        if self._embree is not None:
            empty = np.zeros((0, 3), np.float32)
            self._embree.run(empty, empty, query="OCCLUDED")

    # -- helpers -------------------------------------------------------------------------------

    def offset_origins(self, points: Any, normals: Any) -> np.ndarray:
        """offset_origins() in this scene's float32 frame (its rebase centre and vertex scale)."""
        return offset_origins(points, normals, origin=self.origin, min_offset=self.min_offset)

    def _prepare(self, origins: Any, dirs: Any, tnear: Any, tfar: Any):
        o = _as_points("origins", origins)
        m = o.shape[0]
        d = np.asarray(dirs, dtype=np.float64)
        if d.shape == (3,):
            d = np.broadcast_to(d, (m, 3))
        d = _as_points("dirs", d, m)
        zero = ~(np.abs(d) > 0).any(axis=1)
        if zero.any():
            raise InputError(f"dirs holds a zero direction at index {int(np.argmax(zero))}")
        tn = _as_per_ray("tnear", tnear, m, allow_inf=False)
        tf = _as_per_ray("tfar", tfar, m, allow_inf=True)
        start = o + d * tn[:, None] - self.origin
        span = tf - tn
        return (np.ascontiguousarray(start.astype(np.float32)), np.ascontiguousarray(d.astype(np.float32)),
                tn, span)

    @staticmethod
    def _embree_far(span: np.ndarray) -> np.ndarray:
        f = np.minimum(span, float(_EMBREE_FAR)).astype(np.float32)
        return np.ascontiguousarray(f)

    def _offset_unchecked(self, p: np.ndarray, unit_n: np.ndarray) -> np.ndarray:
        """offset_origins() for validated float64 points and unit normals (the lighting hot path)."""
        eps = np.abs(p - self.origin).max(axis=1)
        eps *= RELATIVE_OFFSET
        np.maximum(eps, self.min_offset, out=eps)
        return p + unit_n * eps[:, None]

    def _occluded_unchecked(self, origins: np.ndarray, dirs: np.ndarray, tfar: Any) -> np.ndarray:
        """occluded() for validated float64 origins, non-zero dirs and tfar >= 0 (scalar or (M,))."""
        m = origins.shape[0]
        if self._embree is None or m == 0:
            return np.zeros(m, dtype=bool)
        o = np.ascontiguousarray((origins - self.origin).astype(np.float32))
        d = np.ascontiguousarray(np.broadcast_to(dirs, (m, 3)).astype(np.float32))
        far = np.ascontiguousarray(np.minimum(np.broadcast_to(np.asarray(tfar, np.float64), (m,)),
                                              float(_EMBREE_FAR)).astype(np.float32))
        self._count(m)
        return np.asarray(self._embree.run(o, d, dists=far, query="OCCLUDED")) != -1

    def _count(self, n: int) -> None:
        with self._count_lock:
            self.rays_traced += int(n)

    # -- queries -------------------------------------------------------------------------------

    def occluded(self, origins: Any, dirs: Any, tfar: Any = np.inf, tnear: Any = 0.0) -> np.ndarray:
        """True where the segment origin + t·dir, tnear < t < tfar, hits any triangle. (M,) bool."""
        o, d, _, span = self._prepare(origins, dirs, tnear, tfar)
        out = np.zeros(o.shape[0], dtype=bool)
        live = span > 0
        if self._embree is None or not live.any():
            return out
        idx = np.flatnonzero(live)
        self._count(idx.size)
        far = self._embree_far(span[idx])
        o, d = o[idx], d[idx]

        def run(lo: int, hi: int) -> np.ndarray:
            return np.asarray(self._embree.run(o[lo:hi], d[lo:hi], dists=far[lo:hi].copy(), query="OCCLUDED"))

        hit = np.concatenate(parallel_slices(idx.size, self.threads, run))
        out[idx] = hit != -1
        return out

    def intersect(self, origins: Any, dirs: Any, tnear: Any = 0.0, tfar: Any = np.inf) -> dict[str, np.ndarray]:
        """First hit of each ray.

        Returns dict: t (M,) f64 (inf for misses), mesh (M,) int32 index into
        the meshes list (-1 for misses), prim (M,) int32 triangle index in that
        mesh (-1), u, v (M,) f64 barycentrics (hit = (1-u-v)·p0 + u·p1 + v·p2),
        ng (M,3) f64 unit geometric normals of the hit triangle, facing the
        side its counter-clockwise winding makes the front (zero for misses).
        """
        o, d, tn, span = self._prepare(origins, dirs, tnear, tfar)
        m = o.shape[0]
        res = {
            "t": np.full(m, np.inf),
            "mesh": np.full(m, -1, np.int32),
            "prim": np.full(m, -1, np.int32),
            "u": np.zeros(m),
            "v": np.zeros(m),
            "ng": np.zeros((m, 3)),
        }
        live = span > 0
        if self._embree is None or not live.any():
            return res
        idx = np.flatnonzero(live)
        self._count(idx.size)
        far = self._embree_far(span[idx])
        o, d = o[idx], d[idx]

        def run(lo: int, hi: int) -> dict[str, np.ndarray]:
            return self._embree.run(o[lo:hi], d[lo:hi], dists=far[lo:hi].copy(), query="INTERSECT", output=1)

        parts = parallel_slices(idx.size, self.threads, run)
        r = {key: np.concatenate([np.asarray(part[key]) for part in parts]) for key in ("primID", "geomID", "tfar",
                                                                                         "u", "v")}
        gprim = np.asarray(r["primID"]).astype(np.int64)
        hit = (np.asarray(r["geomID"]) != -1) & (gprim >= 0)
        hidx, gp = idx[hit], gprim[hit]
        res["t"][hidx] = tn[hidx] + np.asarray(r["tfar"], dtype=np.float64)[hit]
        mesh = np.searchsorted(self._tri_offsets, gp, side="right") - 1
        res["mesh"][hidx] = mesh
        res["prim"][hidx] = gp - self._tri_offsets[mesh]
        res["u"][hidx] = np.asarray(r["u"], dtype=np.float64)[hit]
        res["v"][hidx] = np.asarray(r["v"], dtype=np.float64)[hit]
        tri = self._points[self._tris[gp]]
        ng = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        ln = np.linalg.norm(ng, axis=1, keepdims=True)
        res["ng"][hidx] = np.divide(ng, ln, out=np.zeros_like(ng), where=ln > 0)
        return res


# The name docs/architecture.md first gave this class.
Occluder = RayScene
