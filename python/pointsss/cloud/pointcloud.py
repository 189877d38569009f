"""PointCloud: irradiance samples in Morton order with their chunked tree.

Positions are float64 in world (scene) units at the API and float32 relative
to ``origin`` inside the tree; normals are held as octahedral 2 x uint16 codes
(pointsss.cloud.octahedral, under 0.004 degrees) and decoded on access. The flat
tree arrays are described in docs/architecture.md ("Tree arrays").
"""

from __future__ import annotations

from typing import Any, Iterable, Mapping

import numpy as np

from pointsss import _core
from pointsss.errors import InputError

from .octahedral import decode_octahedral, encode_octahedral

#: the per-point arrays of to_arrays(), in storage order
POINT_ARRAYS = ("position", "normal", "area", "irradiance", "group")
#: the per-node arrays (chunk trees and top tree)
NODE_FIELDS = ("lo", "hi", "centroid", "area", "irradiance", "group")
NODE_ARRAYS = tuple(f"node_{f}" for f in NODE_FIELDS)
TOP_ARRAYS = tuple(f"top_{f}" for f in NODE_FIELDS)
ARRAY_NAMES = ("origin", "meta") + POINT_ARRAYS + NODE_ARRAYS + TOP_ARRAYS
#: what from_arrays needs: the chunk trees are rebuilt from the points
SOURCE_ARRAYS = ("origin", "meta") + POINT_ARRAYS + TOP_ARRAYS
#: point orders: "kd" (group, then a spatial median split at every index
#: midpoint of the tree layout: compact nodes, the default) or "morton"
#: (group, then Morton code of the position)
ORDERINGS = {"morton": 0, "kd": 1}


def checked_array(value: Any, name: str, dtype: Any, columns: int | None, *, finite: bool = True,
              nonnegative: bool = False, rows: int | None = None) -> np.ndarray:
    """Checks and converts an input array; raises InputError naming the array
    and its first bad index. Returns a C-contiguous array of `dtype` (no copy
    when it already is one)."""
    arr = np.asarray(value)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise InputError(f"{name} must be a real numeric array, got dtype {arr.dtype}")
    if np.issubdtype(np.dtype(dtype), np.integer) and not np.issubdtype(arr.dtype, np.integer):
        raise InputError(f"{name} must hold integers, got dtype {arr.dtype}")
    want = "(" + ", ".join([str(rows) if rows is not None else "N"] + ([str(columns)] if columns else [])) + \
        ("," if not columns else "") + ")"
    if columns:
        if arr.ndim != 2 or arr.shape[1] != columns:
            raise InputError(f"{name} must have shape {want}, got {arr.shape}")
    elif arr.ndim != 1:
        raise InputError(f"{name} must have shape {want}, got {arr.shape}")
    if rows is not None and arr.shape[0] != rows:
        raise InputError(f"{name} must have shape {want}, got {arr.shape}")
    if finite and np.issubdtype(arr.dtype, np.floating):
        ok = np.isfinite(arr)
        if not ok.all():
            idx = int(np.flatnonzero(ok.reshape(arr.shape[0], -1).all(axis=1) == False)[0])  # noqa: E712
            raise InputError(f"{name}[{idx}] is not finite ({arr[idx]})")
    if nonnegative:
        neg = arr < 0
        if neg.any():
            idx = int(np.flatnonzero(neg.reshape(arr.shape[0], -1).any(axis=1))[0])
            raise InputError(f"{name}[{idx}] is negative ({arr[idx]})")
    if np.dtype(dtype) == np.float32 and arr.dtype.itemsize > 4 and arr.size:
        big = np.abs(arr) > np.finfo(np.float32).max
        if big.any():
            idx = int(np.flatnonzero(big.reshape(arr.shape[0], -1).any(axis=1))[0])
            raise InputError(f"{name}[{idx}] overflows float32 ({arr[idx]})")
    out = np.ascontiguousarray(arr, dtype=dtype)
    return out


def checked_groups(groups: Any, rows: int, name: str = "groups") -> np.ndarray | None:
    """Group ids as a C-contiguous int32 array of ``rows`` (one id for all rows when a scalar); None stays
    None; raises InputError naming the first id outside [0, 2^31)."""
    if groups is None:
        return None
    arr = np.asarray(groups)
    if arr.ndim == 0:
        arr = np.full(rows, arr)
    g = checked_array(arr, name, np.int64, None, rows=rows)
    bad = np.flatnonzero((g < 0) | (g > np.iinfo(np.int32).max))
    if bad.size:
        raise InputError(f"{name}[{bad[0]}] = {g[bad[0]]} is not a group id in [0, 2^31)")
    return np.ascontiguousarray(g, dtype=np.int32)


def _tree_array(arrays: Mapping[str, Any], name: str, dtype: Any) -> np.ndarray:
    """A stored tree array as the core takes it: the exact dtype, C order, finite."""
    a = np.asarray(arrays[name])
    if a.dtype != np.dtype(dtype):
        raise InputError(f"tree array {name} must be {np.dtype(dtype).name}, got {a.dtype}")
    a = np.ascontiguousarray(a)
    if a.dtype == np.float32 and not np.isfinite(a).all():
        idx = int(np.flatnonzero(~np.isfinite(a).reshape(a.shape[0] if a.ndim else 1, -1).all(axis=1))[0])
        raise InputError(f"tree array {name}[{idx}] is not finite")
    return a


def _normal_codes(value: Any) -> np.ndarray:
    """The normal array as (N,2) uint16 octahedral codes (float32 (N,3) directions are encoded)."""
    a = np.asarray(value)
    if a.dtype == np.uint16 and a.ndim == 2 and a.shape[1] == 2:
        return np.ascontiguousarray(a)
    if a.dtype == np.float32 and a.ndim == 2 and a.shape[1] == 3:
        if not np.isfinite(a).all():
            idx = int(np.flatnonzero(~np.isfinite(a).all(axis=1))[0])
            raise InputError(f"tree array normal[{idx}] is not finite")
        return encode_octahedral(a)
    raise InputError(f"tree array normal must be (N,2) uint16 octahedral codes or (N,3) float32, "
                     f"got {a.shape} {a.dtype}")


def core_threads(threads: Any) -> int:
    """The core's thread count: ``threads``, or for 0 the count --threads set or the CPUs the task was
    allotted (pointsss.resources.thread_count(); the core's own 0 would be every core of the machine)."""
    from ..resources import thread_count

    t = int(threads)
    if t < 0:
        raise InputError(f"threads must be >= 0 (0 = all cores), got {t}")
    return thread_count(t)


#: largest (points x k) a knn query may return: 2^28 entries, 4 GiB of distances and indices
MAX_KNN_ENTRIES = 1 << 28


class PointCloud:
    """Irradiance samples {p_i, n_i, A_i, E_i, g_i} and their tree.

    positions (N,3) world units; normals (N,3) unit; areas (N,) >= 0 in scene
    units squared; irradiance (N,3) >= 0 (Fresnel-transmitted); groups (N,)
    int >= 0 or None (all in group 0). The cloud keeps the points sorted by
    group, then spatially (``ordering``, see ORDERINGS); ``order`` maps them
    back: sorted[i] = input[order[i]] (kept only with keep_order, 4 bytes per
    point). leaf_size: points per tree leaf; chunk_size: points per chunk,
    rounded up to leaf_size * 2^d; threads: 0 = all cores (the result does not
    depend on it). Normals are kept as unit directions on the octahedral map
    (2 x uint16, under 0.004 degrees off); the integrator does not use them.
    """

    def __init__(self, positions: Any, normals: Any, areas: Any, irradiance: Any, groups: Any = None, *,
                 leaf_size: int = 16, chunk_size: int = 4096, threads: int = 0, ordering: str = "kd",
                 keep_order: bool = True) -> None:
        pos = checked_array(positions, "positions", np.float64, 3)
        n = pos.shape[0]
        nrm = checked_array(normals, "normals", np.float32, 3, rows=n)
        area = checked_array(areas, "areas", np.float32, None, rows=n, nonnegative=True)
        irr = checked_array(irradiance, "irradiance", np.float32, 3, rows=n, nonnegative=True)
        grp = checked_groups(groups, n)
        leaf = int(leaf_size)
        if leaf < 1:
            raise InputError(f"leaf_size must be >= 1, got {leaf}")
        chunk = int(chunk_size)
        if chunk < leaf:
            raise InputError(f"chunk_size ({chunk}) must be >= leaf_size ({leaf})")
        if ordering not in ORDERINGS:
            raise InputError(f"ordering must be one of {sorted(ORDERINGS)}, got {ordering!r}")
        self._tree = _core.PointTree.build(pos, nrm, area, irr, grp, leaf, chunk, core_threads(threads),
                                           ORDERINGS[ordering], bool(keep_order))
        self._partial = False

    @classmethod
    def _wrap(cls, tree: Any, partial: bool) -> "PointCloud":
        obj = cls.__new__(cls)
        obj._tree = tree
        obj._partial = partial
        return obj

    # -- attributes --------------------------------------------------------
    @property
    def n_points(self) -> int:
        """Points held (of the loaded chunks for a partial cloud)."""
        return int(self._tree.n_local)

    def __len__(self) -> int:
        return self.n_points

    @property
    def n_points_total(self) -> int:
        """Points of the whole cloud, loaded or not."""
        return int(self._tree.n_total)

    @property
    def origin(self) -> np.ndarray:
        return np.asarray(self._tree.origin, dtype=np.float64)

    @property
    def positions(self) -> np.ndarray:
        """(N,3) float64 world positions (a new array)."""
        return self._tree.view("position").astype(np.float64) + self.origin

    @property
    def local_positions(self) -> np.ndarray:
        """(N,3) float32 positions relative to origin (read-only view)."""
        return self._tree.view("position")

    @property
    def normals(self) -> np.ndarray:
        """(N,3) float32 unit normals, decoded from the octahedral codes (a new array)."""
        return decode_octahedral(self._tree.view("normal"))

    @property
    def areas(self) -> np.ndarray:
        return self._tree.view("area")

    @property
    def irradiance(self) -> np.ndarray:
        return self._tree.view("irradiance")

    @property
    def groups(self) -> np.ndarray:
        return self._tree.view("group")

    @property
    def order(self) -> np.ndarray:
        """(N,) int64: sorted[i] = input[order[i]]; only for clouds built here."""
        if not self._tree.has_order:
            raise InputError("this cloud's input order is not known: it was loaded from arrays or built "
                             "with keep_order=False")
        return self._tree.view("order").astype(np.int64)

    @property
    def nbytes(self) -> int:
        """Bytes held in memory by the cloud and its tree."""
        return int(self._tree.nbytes)

    @property
    def n_chunks(self) -> int:
        return int(self._tree.n_chunks)

    @property
    def chunk_size(self) -> int:
        return int(self._tree.chunk_size)

    @property
    def leaf_size(self) -> int:
        return int(self._tree.leaf_size)

    @property
    def chunk_ids(self) -> np.ndarray:
        """The chunks held, in storage order."""
        return np.asarray(self._tree.slot_chunk, dtype=np.int64)

    @property
    def is_partial(self) -> bool:
        return self._partial

    @property
    def chunk_bounds(self) -> np.ndarray:
        """(n_chunks,2,3) float64 world (lo, hi) of every chunk, loaded or not."""
        first = int(self._tree.top_nodes) // 2
        lo = self._tree.view("top_lo")[first:first + self.n_chunks].astype(np.float64) + self.origin
        hi = self._tree.view("top_hi")[first:first + self.n_chunks].astype(np.float64) + self.origin
        return np.stack([lo, hi], axis=1)

    # -- queries -----------------------------------------------------------
    def knn(self, points: Any, k: int, groups: Any = None, *, threads: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest cloud points of each query point (of its group when
        groups is given): distances (M,k) float64 and indices (M,k) int64 into
        the cloud's (sorted) arrays, ascending; -1 / inf where there are fewer."""
        pts = checked_array(points, "points", np.float64, 3)
        kk = int(k)
        if kk < 1:
            raise InputError(f"k must be >= 1, got {kk}")
        # the answer is (M,k) doubles and int64s: refuse what cannot be held before allocating it
        if pts.shape[0] * kk > MAX_KNN_ENTRIES:
            raise InputError(f"knn of {pts.shape[0]} points with k = {kk} would return {pts.shape[0] * kk} "
                             f"neighbours (limit {MAX_KNN_ENTRIES}): query in batches or with a smaller k")
        grp = checked_groups(groups, pts.shape[0])
        dist = np.empty((pts.shape[0], kk), dtype=np.float64)
        index = np.empty((pts.shape[0], kk), dtype=np.int64)
        self._tree.knn_into(pts, kk, grp, dist, index, core_threads(threads))
        return dist, index

    # -- flat arrays -------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        """The flat arrays of docs/architecture.md "Tree arrays" (read-only views)."""
        out: dict[str, np.ndarray] = {
            "origin": self.origin,
            "meta": np.array([self.n_points_total, self.chunk_size, self.leaf_size, self.n_chunks], dtype=np.int64),
        }
        for name in POINT_ARRAYS + NODE_ARRAYS + TOP_ARRAYS:
            out[name] = self._tree.view(name)
        return out

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, Any], chunk_ids: Iterable[int] | None = None, *,
                    threads: int = 0) -> "PointCloud":
        """A cloud from to_arrays() output, without a re-sort. The chunk trees
        are rebuilt from the points (one pass per chunk; the same arithmetic as
        the build, so the same points give the same tree bit for bit): node
        arrays in ``arrays`` are not needed and not read. With chunk_ids, the
        per-point arrays hold only those chunks, concatenated in that order (the
        top arrays are always whole). ``normal`` is (N,2) uint16 octahedral
        codes, or (N,3) float32 directions (encoded here)."""
        missing = [k for k in SOURCE_ARRAYS if k not in arrays]
        if missing:
            raise InputError(f"tree arrays lack {', '.join(missing)}")
        origin = checked_array(np.asarray(arrays["origin"]).reshape(-1), "origin", np.float64, None, rows=3)
        meta = checked_array(np.asarray(arrays["meta"]).reshape(-1), "meta", np.int64, None, rows=4)
        n_total, chunk, leaf, n_chunks = (int(v) for v in meta)
        if n_total < 0 or leaf < 1 or chunk < leaf or chunk % leaf or (chunk // leaf) & (chunk // leaf - 1):
            raise InputError(f"meta {meta.tolist()} is not [n_points, chunk_size = leaf_size * 2^d, leaf_size, n_chunks]")
        if n_chunks != (n_total + chunk - 1) // chunk:
            raise InputError(f"meta {meta.tolist()}: n_chunks does not match n_points / chunk_size")
        partial = chunk_ids is not None
        ids = list(range(n_chunks)) if chunk_ids is None else [int(c) for c in chunk_ids]
        bad = [c for c in ids if not 0 <= c < n_chunks]
        if bad:
            raise InputError(f"chunk id {bad[0]} is out of range [0, {n_chunks})")
        if len(set(ids)) != len(ids):
            raise InputError("chunk_ids lists a chunk twice")
        if partial and len(ids) == n_chunks and ids == list(range(n_chunks)):
            partial = False
        names = POINT_ARRAYS + TOP_ARRAYS
        args = [_normal_codes(arrays["normal"]) if n == "normal" else
                _tree_array(arrays, n, np.int32 if n.endswith("group") else np.float32) for n in names]
        try:
            tree = _core.PointTree.from_points(origin, meta, ids, *args, core_threads(threads))
        except ValueError as err:
            raise InputError(str(err)) from None
        return cls._wrap(tree, partial)

    def __repr__(self) -> str:
        part = ", partial" if self._partial else ""
        return f"PointCloud({self.n_points} points, {self.n_chunks} chunks{part})"


__all__ = ["PointCloud", "ARRAY_NAMES", "SOURCE_ARRAYS"]
