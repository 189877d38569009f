"""Ray queries against all geometry of a shot, through Embree 3 (pointsss._core.RayScene).

One Embree scene holds every mesh handed in (SSS or not), so that shadow rays
see every occluder of the stage. Embree works in float32; the scene is rebased
around the centre of its bounds in float64 before the cast, so a character
1e5 units from the origin keeps the precision it would have at the origin.
"""

from __future__ import annotations

import contextlib
import re
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from pointsss.errors import InputError, PointsssError, ResourceError, StageError
from pointsss.scene.mesh import placed_bounds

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
    The ray queries and numpy release the GIL in their loops, so threads run in parallel.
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


def _prototype_key(m: Any) -> Any:
    """What places a mesh as an instance of a shared prototype (MeshInstance.prototype with its
    local_points and transform), or None."""
    proto = getattr(m, "prototype", None)
    if proto is None or getattr(m, "local_points", None) is None or getattr(m, "transform", None) is None:
        return None
    local = np.asarray(m.local_points)
    if local.ndim != 2 or local.shape != (_vertex_count(m), 3) or np.shape(m.transform) not in ((4, 4), (16,)):
        return None
    if not _invertible(np.asarray(m.transform, np.float64).reshape(4, 4)[:3, :3]):
        return None  # placed by a collapsing transform: its own triangles, never an Embree instance
    return proto


#: an instance transform whose smallest singular value is below this share of its largest, or below
#: MIN_INSTANCE_SCALE, goes to Embree as world-space triangles: Embree takes rays into an instance by
#: the inverse transform, and a scale of 0 on an axis or near it (a flattened card, an instance scaled
#: to nothing to hide it) gives rays Embree cannot take (the core aborted the process on Embree's ray
#: check with a scale of 1e-20; 1e-10 was fine)
MIN_INSTANCE_CONDITION = 1e-6
MIN_INSTANCE_SCALE = 1e-9


def _invertible(linear: np.ndarray) -> bool:
    """Whether a 3x3 placement is far enough from collapsing an axis for Embree to invert in float32."""
    if not np.isfinite(linear).all():
        return False
    sv = np.linalg.svd(linear, compute_uv=False)
    return bool(sv[-1] > max(MIN_INSTANCE_CONDITION * sv[0], MIN_INSTANCE_SCALE))


def _vertex_count(m: Any) -> int:
    """A mesh's vertex count, without making the world points of a placement that makes them on demand."""
    n = getattr(m, "n_points", None)
    return int(n) if n is not None else int(len(m.points))


def _vertices(m: Any) -> np.ndarray:
    """The points to check of a mesh: a placement's local points (its world points follow from them by
    a finite transform), else its points."""
    if _prototype_key(m) is not None:
        return np.asarray(m.local_points)
    return np.asarray(m.points)


def _world_points(m: Any) -> np.ndarray:
    """A mesh's world points, made and let go for a placement that makes them on demand."""
    return m.world_points() if hasattr(m, "world_points") else np.asarray(m.points)


def _same(a: Any, b: Any) -> bool:
    return a is b or (np.shape(a) == np.shape(b) and np.array_equal(a, b))


def _same_placement(first: Any, m: Any) -> bool:
    """Whether mesh ``m`` (triangles ``t``) places what its prototype's first placement ``first`` places:
    the same triangles over the same local points (the same arrays, as the scene reader hands them, or
    equal ones, as the cloud's scene cache does)."""
    return _same(first.local_points, m.local_points) and _same(first.triangles, m.triangles)


def _as_uint32(t: np.ndarray) -> np.ndarray:
    """Checked non-negative triangle indices as C-contiguous uint32 (T,3): a view of int32 or uint32 input."""
    if t.dtype in (np.int32, np.uint32) and t.flags.c_contiguous:
        return t.view(np.uint32)
    return np.ascontiguousarray(t, dtype=np.uint32)


_EMBREE_TEXT = re.compile(r"^Embree \((?P<step>[^)]*)\): (?P<kind>[^:]+)(?:: (?P<message>.*))?$", re.S)
#: Embree's error kinds that say the geometry handed to it is wrong (pointsss checks it first, so these
#: are rare: a mesh Embree refuses for a reason of its own)
_GEOMETRY_KINDS = ("invalid argument", "invalid operation")


def embree_error(err: BaseException, *, scene: str, prim: str | None = None) -> PointsssError | None:
    """The pointsss error for ``err``, raised while Embree built the ray scene ``scene`` (a description
    of its meshes) or added the mesh ``prim``: out of memory (Embree's own, or a MemoryError) is a
    ResourceError naming the scene, geometry Embree refuses a StageError naming the prim. None for
    anything else (a bug: it stays an internal error)."""
    text = " ".join(str(err).split())
    match = _EMBREE_TEXT.match(text)
    kind = match["kind"] if match else ""
    detail = f" ({match['message']})" if match and match["message"] else ""
    if isinstance(err, MemoryError) or kind == "out of memory":
        return ResourceError(f"out of memory building the ray scene of {scene}{detail}: run the task on a node "
                             "with more memory, or lower the subdivision level (--subdiv-level)")
    if kind in _GEOMETRY_KINDS:
        what = f"mesh {prim}" if prim else f"the ray scene of {scene}"
        return StageError(f"{what}: Embree refuses its geometry ({kind}{detail}, while adding "
                          f"{match['step']}): fix the mesh, or hide it from the render")
    return None


class RayScene:
    """An Embree scene of all the meshes of a shot (pointsss.scene.mesh.MeshInstance).

    `occluded` answers shadow rays; `intersect` finds the first hit (camera
    rays). Ray directions need not be unit: distances t are in units of the
    direction's length, as in Embree.

    Meshes that share a prototype (the same ``triangles`` over the same
    ``local_points``, placed by their ``transform``; see MeshInstance) go in
    as one Embree scene of the prototype's triangles, built once, and one
    instance per mesh; every other mesh goes in as its own triangles in the
    rebased world frame. Vertex and index buffers are shared with Embree, not
    copied: this object keeps them alive.
    """

    def __init__(self, meshes: Sequence[Any], threads: int = 0, *, memory_limit_bytes: int = 0):
        """``memory_limit_bytes``: what Embree may allocate for the scene (0: no limit); past it the
        build fails with a ResourceError, as when the machine runs out."""
        from pointsss import _core

        self.meshes = list(meshes)
        self.threads = int(threads)  # 0: the count --threads set, else the CPUs this process was allotted
        self.rays_traced = 0  # rays handed to Embree so far (for stats)
        self._count_lock = threading.Lock()
        protos = self._check_meshes()
        lo, hi = self._bounds(protos)
        self.origin = 0.5 * (lo + hi)  # float64 rebase centre
        self.extent = float((hi - lo).max())
        # Vertex magnitudes set Embree's error: offsets are never smaller than this.
        self.min_offset = RELATIVE_OFFSET * float(np.maximum(np.abs(lo - self.origin), np.abs(hi - self.origin)).max())
        self.n_triangles = int(sum(len(m.triangles) for m in self.meshes))
        self._embree = None
        self._built = False
        self._buffers: list[np.ndarray] = []  # the arrays Embree reads: alive as long as this scene
        if self.n_triangles:
            with self._embree_errors():
                self._embree = _core.RayScene(self._query_threads(), int(memory_limit_bytes))
            self._add_instanced(protos)
            self._add_flat([i for i, m in enumerate(self.meshes) if self._proto_of[i] is None and len(m.triangles)])

    # -- building ------------------------------------------------------------------------------

    def _check_meshes(self) -> dict[Any, list[int]]:
        """Validate every mesh; returns prototype key -> the meshes (two or more) that place it."""
        by_proto: dict[Any, list[int]] = {}
        self._tris32: list[np.ndarray] = []
        for i, m in enumerate(self.meshes):
            p = _vertices(m)
            t = np.asarray(m.triangles)
            if p.ndim != 2 or p.shape[1] != 3:
                raise InputError(f"mesh {i} ({m.prim_path}): points must have shape (V, 3), got {p.shape}")
            if t.size and (t.ndim != 2 or t.shape[1] != 3):
                raise InputError(f"mesh {i} ({m.prim_path}): triangles must have shape (T, 3), got {t.shape}")
            t = t.reshape(-1, 3)
            if p.shape[0] > _MAX_VERTICES:
                raise InputError(f"mesh {i} ({m.prim_path}) has more than {_MAX_VERTICES} vertices, more than "
                                 "one Embree geometry can index; lower the subdivision level")
            key = _prototype_key(m)
            first = by_proto.get(key, [None])[0] if key is not None else None
            if first is not None and _same_placement(self.meshes[first], m):
                tris = self._tris32[first]  # checked with the prototype's first placement
            else:
                if t.size and (int(t.min()) < 0 or int(t.max()) >= p.shape[0]):
                    raise InputError(f"mesh {i} ({m.prim_path}): a triangle index lies outside its "
                                     f"{p.shape[0]} points")
                tris = _as_uint32(t)
                if first is not None:
                    key = None  # not the prototype's triangles: a mesh of its own
            if (first is None or not _same(self.meshes[first].local_points, m.local_points)) and \
                    not np.isfinite(p).all():
                bad = int(np.argmax(~np.isfinite(p).all(axis=1)))
                raise InputError(f"mesh {i} ({m.prim_path}): points hold a non-finite value at index {bad}")
            self._tris32.append(tris)
            if key is not None and len(t):
                by_proto.setdefault(key, []).append(i)
        protos = {k: v for k, v in by_proto.items() if len(v) > 1}
        self._proto_of: list[Any] = [None] * len(self.meshes)
        for k, members in protos.items():
            for i in members:
                self._proto_of[i] = k
        return protos

    def _bounds(self, protos: dict[Any, list[int]]) -> tuple[np.ndarray, np.ndarray]:
        """World bounds (lo, hi) of the vertices that triangles use, float64."""
        los, his = [], []
        masks: dict[Any, np.ndarray | None] = {}
        for i, m in enumerate(self.meshes):
            tris = self._tris32[i]
            if not len(tris):
                continue
            key = self._proto_of[i]
            if key is None or key not in masks:
                mask = np.zeros(_vertex_count(m), bool)
                mask[tris.ravel()] = True
                mask = None if mask.all() else mask  # a mask, not np.unique: no sorting of every corner
                if key is not None:
                    masks[key] = mask
            else:
                mask = masks[key]
            if key is None:
                p = np.asarray(_world_points(m), dtype=np.float64)
                used = p if mask is None else p[mask]
                los.append(used.min(axis=0))
                his.append(used.max(axis=0))
            else:  # a placement's bounds, the same bits as its world points' without making them all
                local = np.asarray(m.local_points)
                lo, hi = placed_bounds(local if mask is None else local[mask], m.transform)
                los.append(lo)
                his.append(hi)
        if not los:
            return np.zeros(3), np.zeros(3)
        return np.min(los, axis=0), np.max(his, axis=0)

    def _add_flat(self, index: list[int]) -> None:
        """Meshes of their own, in the rebased world frame, in one shared float32 vertex buffer."""
        if not index:
            return
        counts = [_vertex_count(self.meshes[i]) for i in index]
        verts = np.zeros((sum(counts) + 1, 3), np.float32)  # + one row Embree may read past the last
        first = 0
        for i, n in zip(index, counts, strict=True):
            np.subtract(np.asarray(_world_points(self.meshes[i]), dtype=np.float64), self.origin, out=verts[first:first + n],
                        casting="same_kind")
            with self._embree_errors(i):
                self._embree.add_mesh(i, verts, first, n, self._tris32[i])
            first += n
        self._buffers.append(verts)

    def _add_instanced(self, protos: dict[Any, list[int]]) -> None:
        """Each prototype once, centred on its local bounds; one instance per mesh that places it."""
        for members in protos.values():
            m0 = self.meshes[members[0]]
            local = np.asarray(m0.local_points, dtype=np.float64)
            tris = self._tris32[members[0]]
            mask = np.zeros(len(local), bool)
            mask[tris.ravel()] = True
            used = local[mask]
            centre = 0.5 * (used.min(axis=0) + used.max(axis=0))
            verts = np.zeros((len(local) + 1, 3), np.float32)
            np.subtract(local, centre, out=verts[:-1], casting="same_kind")
            with self._embree_errors(members[0]):
                pid = self._embree.add_prototype(verts, 0, len(local), tris)
            self._buffers.append(verts)
            for i in members:
                xf = np.asarray(self.meshes[i].transform, dtype=np.float64).reshape(4, 4)
                a = xf[:3, :3]  # row vectors: world = local @ a + xf[3, :3]
                shift = centre @ a + xf[3, :3] - self.origin
                with self._embree_errors(i):
                    self._embree.add_instance(i, pid, np.ascontiguousarray(np.column_stack([a.T, shift])))

    def _query_threads(self) -> int:
        return available_threads() if self.threads <= 0 else self.threads

    def commit(self) -> None:
        """Build Embree's BVHs now; otherwise the first query builds them."""
        if self._embree is not None and not self._built:
            with self._embree_errors():
                self._embree.commit()
            self._built = True

    def describe(self) -> str:
        """The scene in a few words, for messages: its meshes, triangles and largest mesh."""
        if not self.meshes:
            return "no meshes"
        n, i = max((len(m.triangles), i) for i, m in enumerate(self.meshes))
        return (f"{len(self.meshes)} meshes, {self.n_triangles:,} triangles (the largest {self._prim(i)}, "
                f"{n:,} triangles)")

    def _prim(self, i: int) -> str:
        return str(getattr(self.meshes[i], "prim_path", "") or f"mesh {i}")

    @contextlib.contextmanager
    def _embree_errors(self, mesh: int | None = None) -> Iterator[None]:
        """Embree's out of memory and refused geometry as pointsss errors (embree_error)."""
        try:
            yield
        except (RuntimeError, MemoryError) as err:  # pointsss._core.EmbreeError is a RuntimeError
            mapped = embree_error(err, scene=self.describe(), prim=None if mesh is None else self._prim(mesh))
            if mapped is None:
                raise
            raise mapped from err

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
        """occluded() for validated float64 origins, non-zero dirs and tfar >= 0 (scalar or (M,)), on the
        calling thread (its callers run it on their own threads)."""
        m = origins.shape[0]
        if self._embree is None or m == 0:
            return np.zeros(m, dtype=bool)
        o = np.ascontiguousarray((origins - self.origin).astype(np.float32))
        d = np.ascontiguousarray(np.broadcast_to(dirs, (m, 3)).astype(np.float32))
        far = np.ascontiguousarray(np.minimum(np.broadcast_to(np.asarray(tfar, np.float64), (m,)),
                                              float(_EMBREE_FAR)).astype(np.float32))
        self._count(m)
        if not self._built:
            self.commit()
        return self._embree.occluded(o, d, far, 1)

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
        if not self._built:
            self.commit()
        if live.all():  # the common case: no gather, no scatter
            self._count(live.size)
            return self._embree.occluded(o, d, self._embree_far(span), self._query_threads())
        idx = np.flatnonzero(live)
        self._count(idx.size)
        far = self._embree_far(span[idx])
        out[idx] = self._embree.occluded(o[idx], d[idx], far, self._query_threads())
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
        live = span > 0
        if self._embree is not None and not self._built and live.any():
            self.commit()
        if self._embree is not None and m and live.all():  # the common case: no gather, no scatter
            self._count(m)
            t, mesh, prim, u, v, ng = self._embree.intersect(o, d, self._embree_far(span), self._query_threads())
            hit = mesh >= 0
            # misses come back with mesh and prim -1, u, v and ng zero
            return {"t": np.where(hit, tn + t, np.inf), "mesh": mesh, "prim": prim, "u": u.astype(np.float64),
                    "v": v.astype(np.float64), "ng": ng}
        res = {
            "t": np.full(m, np.inf),
            "mesh": np.full(m, -1, np.int32),
            "prim": np.full(m, -1, np.int32),
            "u": np.zeros(m),
            "v": np.zeros(m),
            "ng": np.zeros((m, 3)),
        }
        if self._embree is None or not live.any():
            return res
        idx = np.flatnonzero(live)
        self._count(idx.size)
        far = self._embree_far(span[idx])
        t, mesh, prim, u, v, ng = self._embree.intersect(o[idx], d[idx], far, self._query_threads())
        hit = mesh >= 0
        hidx = idx[hit]
        res["t"][hidx] = tn[hidx] + t[hit].astype(np.float64)
        res["mesh"][hidx] = mesh[hit]
        res["prim"][hidx] = prim[hit]
        res["u"][hidx] = u[hit]
        res["v"][hidx] = v[hit]
        res["ng"][hidx] = ng[hit]
        return res


# The name docs/architecture.md first gave this class.
Occluder = RayScene
