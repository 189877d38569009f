"""The cloud store: a PointCloud and its tree as a sharded, checksummed Zarr v3 group.

Layout of ``CLOUD/`` (see docs/architecture.md, "Tree arrays" and "Cloud store")::

    manifest.json              PointCloud.1, store format STORE_VERSION, written last
    zarr.json                  the group
    position normal area irradiance group                 one row per point
    top_*  origin  meta  chunk_box  chunk_bounds          small, one chunk each
    scene/points scene/triangles scene/normals scene/records   the baked scene (pointsss.cloud.scene_cache)

Per-point arrays use the cloud's chunks (``chunk_size`` points) as Zarr inner
chunks, so cloud chunk c is inner chunk c of every per-point array. Inner
chunks are packed ``chunks_per_shard`` to a shard file (the sharding codec),
each compressed and followed by its CRC32C; the shard index carries its own
CRC32C. A partial load reads only the inner chunks it needs.

The chunk trees (node boxes, centroids, area and irradiance sums) are not
stored: a load rebuilds them from the chunk's points in one pass (the build's
arithmetic, so a lossless store gives back the same tree bit for bit, and a
quantized one a tree that holds its decoded points exactly). The top tree
spans every chunk, loaded or not, so it is stored.

Codecs (``codec=``):

- ``"lossless"``: every array as it is in memory; a round trip is bit-exact.
- ``"quantized"``: positions as uint16 relative to their chunk's box; areas
  and irradiance log-quantised to uint16 (relative error ≤ half a step, the
  step being at most 1e-3 in ln, so < 0.05 %; exact zeros stay zero).
  Normals (octahedral 2 × uint16 in memory already), group ids, top tree,
  origin and the chunk index are stored exactly.

Both then use Blosc (zstd, bit-shuffle) per inner chunk; docs/performance.md
("Cloud store") has the bytes per point each option measured.
"""

from __future__ import annotations

import math
import os
import stat
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ..atomic import atomic_directory
from ..errors import CloudError, InputError, NotFoundError
from ..outputs import CLOUD
from .manifest import (MANIFEST_NAME, STORE_VERSION, file_crc32c as _crc32c_file, file_size_problem, finish_manifest,
                       load_manifest, store_version_problem)
from .octahedral import decode_octahedral, encode_octahedral  # noqa: F401 - part of the store's codec API

CODECS = ("quantized", "lossless")
COMPRESSORS = ("zstd", "lz4", "none")
DEFAULT_CHUNKS_PER_SHARD = 32
# Blosc levels: blosc's zstd level 2 is zstd level 3, half the time of level 5 for +1.7 % bytes
# on a baked cloud (docs/performance.md, "Cloud store"); lz4's level barely matters
CLEVEL = {"zstd": 2, "lz4": 5}

POINT_ARRAYS = ("position", "normal", "area", "irradiance", "group")
TOP_ARRAYS = ("top_lo", "top_hi", "top_centroid", "top_area", "top_irradiance", "top_group")
# dtype and trailing shape of each stored tree array in memory
LAYOUT: dict[str, tuple[str, tuple[int, ...]]] = {
    "position": ("float32", (3,)), "normal": ("uint16", (2,)), "area": ("float32", ()),
    "irradiance": ("float32", (3,)), "group": ("int32", ()),
    "top_lo": ("float32", (3,)), "top_hi": ("float32", (3,)), "top_centroid": ("float32", (3,)),
    "top_area": ("float32", ()), "top_irradiance": ("float32", (3,)), "top_group": ("int32", ()),
}
# quantized encoding of each array ("raw" otherwise)
QUANTIZED = {"position": "chunk_uint16", "area": "log_uint16", "irradiance": "log_uint16"}
Q16 = 65535
# largest step in ln for log_uint16: relative error ≤ LOG_STEP_MAX / 2
LOG_STEP_MAX = 1e-3
# rows an array written beside the tree may claim (the scene's points and triangles: Embree indexes
# at most 2^31 vertices of one scene)
MAX_EXTRA_ROWS = 2**31
# the small arrays of every store (one chunk each, read whole at open)
SMALL_ARRAYS = ("origin", "meta", "chunk_box", "chunk_bounds")


# --------------------------------------------------------------------------- encodings

def _chunk_rows(n_rows: int, rows_per_chunk: int) -> np.ndarray:
    return np.arange(n_rows, dtype=np.int64) // rows_per_chunk


def encode_chunk_uint16(x: np.ndarray, box: np.ndarray, chunk_of_row: np.ndarray, rounding: str = "round") -> np.ndarray:
    """(R,3) f32 -> (R,3) uint16 relative to each row's chunk box (n_chunks,2,3)."""
    # float32, per chunk scale gathered per row; rounding in float32 is monotone, so a
    # point's code never falls below its box's floored low code (nor above the ceiled high)
    lo = box[:, 0].astype(np.float32)
    ext = box[:, 1].astype(np.float64) - box[:, 0]
    inv = np.where(ext > 0, Q16 / np.where(ext > 0, ext, 1.0), 0.0).astype(np.float32)
    t = x.astype(np.float32, copy=True)
    t -= lo[chunk_of_row]
    t *= inv[chunk_of_row]
    {"round": np.rint, "floor": np.floor, "ceil": np.ceil}[rounding](t, out=t)
    np.clip(t, 0, Q16, out=t)
    return t.astype(np.uint16)


def decode_chunk_uint16(q: np.ndarray, box: np.ndarray, chunk_of_row: np.ndarray) -> np.ndarray:
    # float32 throughout: the uint16 grid is far coarser than float32's rounding, and the
    # formula is monotone in q, so decoded points stay inside their decoded node boxes
    lo = box[:, 0].astype(np.float32)
    step = ((box[:, 1].astype(np.float64) - box[:, 0]) / Q16).astype(np.float32)
    out = q.astype(np.float32)
    out *= step[chunk_of_row]
    out += lo[chunk_of_row]
    return out


def log_params(x: np.ndarray) -> dict[str, float]:
    """The log grid of a non-negative array: codes 1..65535 span [log_min, log_min + 65534 log_step] in ln,
    log_step ≤ LOG_STEP_MAX (a range wider than that clamps its smallest values up to the grid's low end)."""
    pos = x[x > 0]
    if pos.size == 0:
        return {"log_min": 0.0, "log_step": LOG_STEP_MAX}
    lmax = float(np.log(pos.max(), dtype=np.float64))
    lmin = max(float(np.log(pos.min(), dtype=np.float64)), lmax - LOG_STEP_MAX * (Q16 - 1))
    step = max((lmax - lmin) / (Q16 - 1), 1e-12)
    return {"log_min": lmin, "log_step": step}


def encode_log_uint16(x: np.ndarray, params: dict[str, float]) -> np.ndarray:
    """Non-negative values -> uint16; 0 stays code 0, the rest on a log grid."""
    x64 = x.astype(np.float64)
    with np.errstate(divide="ignore"):
        t = (np.log(np.where(x64 > 0, x64, 1.0)) - params["log_min"]) / params["log_step"]
    code = np.clip(np.rint(t), 0, Q16 - 1) + 1
    return np.where(x64 > 0, code, 0).astype(np.uint16)


def decode_log_uint16(q: np.ndarray, params: dict[str, float]) -> np.ndarray:
    v = np.exp(params["log_min"] + (q.astype(np.float64) - 1) * params["log_step"])
    return np.where(q > 0, v, 0.0).astype(np.float32)


# --------------------------------------------------------------------------- zarr plumbing

def _compressors(name: str) -> list[Any]:
    from zarr.codecs import BloscCodec, BloscShuffle, Crc32cCodec

    if name == "none":
        return [Crc32cCodec()]
    return [BloscCodec(cname=name, clevel=CLEVEL[name], shuffle=BloscShuffle.bitshuffle), Crc32cCodec()]


def _counting_store(path: Path, guard: Any = None):
    from zarr.storage import LocalStore, WrapperStore

    counter = [0]
    check = guard or (lambda key: None)

    class CountingStore(WrapperStore):
        """Counts the bytes zarr reads (shared by copies zarr makes of the store); ``guard(key)``
        runs before each read and raises for a file that may not be read."""

        async def get(self, key, prototype, byte_range=None):  # type: ignore[override]
            check(key)
            buf = await self._store.get(key, prototype, byte_range)
            if buf is not None:
                counter[0] += len(buf)
            return buf

        async def get_partial_values(self, prototype, key_ranges):  # type: ignore[override]
            key_ranges = list(key_ranges)
            for key, _ in key_ranges:
                check(key)
            bufs = await self._store.get_partial_values(prototype, key_ranges)
            counter[0] += sum(len(b) for b in bufs if b is not None)
            return bufs

    return CountingStore(LocalStore(str(path), read_only=True)), counter


def _frame_text(frame: Any) -> str:
    f = float(frame)
    return str(int(f)) if f.is_integer() else f"{f:g}"


# --------------------------------------------------------------------------- write

def _check_arrays(arrays: dict[str, np.ndarray]) -> tuple[int, int, int, int]:
    for key in ("origin", "meta", *LAYOUT):
        if key not in arrays:
            raise InputError(f"tree arrays lack {key!r}: pass cloud.to_arrays()")
    n, s, leaf, n_chunks = (int(v) for v in np.asarray(arrays["meta"]).reshape(-1)[:4])
    for name, (dtype, tail) in LAYOUT.items():
        a = np.asarray(arrays[name])
        rows = n if name in POINT_ARRAYS else None
        if a.dtype != np.dtype(dtype) or a.shape[1:] != tail or (rows is not None and a.shape[0] != rows):
            raise InputError(f"tree array {name!r} has shape {a.shape} {a.dtype}, expected ({rows}, {tail}) {dtype}")
    if n_chunks != (math.ceil(n / s) if n else 0):
        raise InputError(f"tree meta {list(arrays['meta'])} is inconsistent: {n} points in chunks of {s}")
    return n, s, leaf, n_chunks


def chunk_boxes(position: np.ndarray, chunk_size: int) -> np.ndarray:
    """(n_chunks, 2, 3) float32 (lo, hi) of each chunk's points: its root node's box, the frame the
    quantised positions are relative to."""
    if position.shape[0] == 0:
        return np.zeros((0, 2, 3), np.float32)
    starts = np.arange(0, position.shape[0], chunk_size)
    return np.stack([np.minimum.reduceat(position, starts, axis=0),
                     np.maximum.reduceat(position, starts, axis=0)], axis=1).astype(np.float32)


def _encode(name: str, a: np.ndarray, codec: str, box: np.ndarray,
            rows_per_chunk: int) -> tuple[np.ndarray, str, dict[str, Any]]:
    enc = QUANTIZED.get(name, "raw") if codec == "quantized" else "raw"
    if enc == "raw" or a.shape[0] == 0 or not np.isfinite(a).all():
        return a, "raw", {}
    if enc == "chunk_uint16":
        return encode_chunk_uint16(a, box, _chunk_rows(a.shape[0], rows_per_chunk)), enc, {}
    # log_uint16
    if (a < 0).any():
        return a, "raw", {}
    params = log_params(a)
    return encode_log_uint16(a, params), enc, params


def _decode(name: str, q: np.ndarray, enc: str, params: dict[str, Any], box: np.ndarray,
            chunk_of_row: np.ndarray) -> np.ndarray:
    if enc == "raw":
        return q
    if enc == "chunk_uint16":
        return decode_chunk_uint16(q, box, chunk_of_row)
    return decode_log_uint16(q, params)


def _write_shards(array_dir: Path, q: np.ndarray, rows_per_chunk: int, chunks_per_shard: int,
                  compressor: str) -> None:
    """Write the shard files of one array as the zarr v3 sharding codec lays them out.

    Each inner chunk (``rows_per_chunk`` rows, the last padded with the fill value 0) is
    Blosc-compressed (bit-shuffle, typesize = the item size) and followed by its CRC32C
    (4 bytes, little endian); the shard ends with its index, (offset, nbytes) uint64 little
    endian per inner chunk, and the index's CRC32C. zarr's generic writer does the same,
    with a per-chunk overhead that dominated a bake's time.
    """
    import crc32c
    from numcodecs import Blosc

    codec = None if compressor == "none" else Blosc(cname=compressor, clevel=CLEVEL[compressor], shuffle=Blosc.BITSHUFFLE)
    n = q.shape[0]
    n_inner = -(-n // rows_per_chunk)
    n_shards = -(-n_inner // chunks_per_shard)
    q = np.ascontiguousarray(q, dtype=q.dtype.newbyteorder("<"))
    trailing = "/0" * (q.ndim - 1)
    for shard in range(n_shards):
        parts: list[bytes] = []
        index = np.full((chunks_per_shard, 2), np.iinfo(np.uint64).max, np.uint64)
        offset = 0
        for j in range(chunks_per_shard):
            c = shard * chunks_per_shard + j
            if c >= n_inner:
                break
            block = q[c * rows_per_chunk:(c + 1) * rows_per_chunk]
            if block.shape[0] < rows_per_chunk:
                pad = np.zeros((rows_per_chunk, *q.shape[1:]), q.dtype)
                pad[:block.shape[0]] = block
                block = pad
            data = bytes(codec.encode(np.ascontiguousarray(block))) if codec is not None else block.tobytes()
            data += crc32c.crc32c(data).to_bytes(4, "little")
            index[j] = (offset, len(data))
            offset += len(data)
            parts.append(data)
        raw_index = index.astype("<u8").tobytes()
        parts.append(raw_index + crc32c.crc32c(raw_index).to_bytes(4, "little"))
        path = array_dir / f"c/{shard}{trailing}"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"".join(parts))


def write_cloud(path: str | os.PathLike[str], cloud: Any, manifest: dict[str, Any], *,
                codec: str = "quantized", compressor: str = "zstd",
                chunks_per_shard: int = DEFAULT_CHUNKS_PER_SHARD,
                extra: Any = None, finalize: Any = None) -> dict[str, Any]:
    """Write ``cloud`` (a PointCloud, or its ``to_arrays()`` dict) to the store ``path``.

    ``finalize(tmp_dir, manifest)``, when given, runs after the manifest is written and
    before the store is moved into place, to add files (the bake's sidecar and stats) that
    must appear together with it.

    ``extra(write_array)``, when given, runs after the tree arrays are written and before
    the files are listed: ``write_array(name, array, rows_per_chunk)`` adds a raw array
    (sharded, compressed and checksummed like the tree arrays, its files in
    ``store.files``; read back with ``CloudStore.read_extra``), and the dict ``extra``
    returns is merged into the manifest (the bake's ``scene`` section).

    ``manifest`` is a manifest without its store section (see
    ``pointsss.cloud.manifest.new_manifest``); counts, origin, store and id are
    filled in here. The write is atomic: the store appears under ``path`` only
    when complete. Returns the finished manifest.
    """
    import zarr

    if codec not in CODECS:
        raise InputError(f"unknown cloud codec {codec!r}: expected one of {', '.join(CODECS)}")
    if compressor not in COMPRESSORS:
        raise InputError(f"unknown compressor {compressor!r}: expected one of {', '.join(COMPRESSORS)}")
    if chunks_per_shard < 1:
        raise InputError(f"chunks_per_shard must be ≥ 1, got {chunks_per_shard}")
    arrays = cloud if isinstance(cloud, dict) else cloud.to_arrays()
    arrays = {k: np.ascontiguousarray(v) for k, v in arrays.items()}
    n, s, leaf, n_chunks = _check_arrays(arrays)
    origin = np.asarray(arrays["origin"], np.float64).reshape(3)
    box = chunk_boxes(arrays["position"], s)
    bounds = getattr(cloud, "chunk_bounds", None) if not isinstance(cloud, dict) else arrays.get("chunk_bounds")
    if bounds is None:
        bounds = origin + box.astype(np.float64)
    bounds = np.asarray(bounds, np.float64).reshape(n_chunks, 2, 3)

    out = Path(path)
    store_info: dict[str, Any] = {"format": "zarr3", "version": STORE_VERSION, "codec": codec, "compressor": compressor,
                                  "chunks_per_shard": int(chunks_per_shard), "arrays": {}, "files": {},
                                  "bytes_on_disk": 0}
    with atomic_directory(out, ours=CLOUD) as tmp:
        root = zarr.open_group(str(tmp), mode="w", zarr_format=3,
                               attributes={"pointsss": {"schema": "PointCloud.1", "store_version": STORE_VERSION,
                                                        "codec": codec}})
        small = {"origin": origin, "meta": np.asarray(arrays["meta"], np.int64).reshape(-1)[:4],
                 "chunk_box": box, "chunk_bounds": bounds}
        small.update({name: arrays[name] for name in TOP_ARRAYS})
        for name, a in small.items():
            arr = root.create_array(name, shape=a.shape, dtype=a.dtype, chunks=tuple(max(d, 1) for d in a.shape),
                                    compressors=_compressors(compressor), config={"write_empty_chunks": True})
            if a.size:
                arr[...] = a
            store_info["arrays"][name] = {"encoding": "raw", "dtype": str(a.dtype), "shape": list(a.shape), "bytes": 0}
        for name in POINT_ARRAYS:
            rows_per_chunk = s
            q, enc, params = _encode(name, arrays[name], codec, box, rows_per_chunk)
            inner = (rows_per_chunk, *q.shape[1:])
            shard = (rows_per_chunk * chunks_per_shard, *q.shape[1:])
            # zarr writes the array's metadata; the shards are written here, to the same spec
            root.create_array(name, shape=q.shape, dtype=q.dtype, chunks=inner, shards=shard,
                              compressors=_compressors(compressor), config={"write_empty_chunks": True},
                              attributes={"encoding": enc, "params": params}, fill_value=0)
            if q.shape[0]:
                _write_shards(tmp / name, q, rows_per_chunk, chunks_per_shard, compressor)
            store_info["arrays"][name] = {"encoding": enc, "dtype": str(q.dtype), "shape": list(q.shape),
                                          "bytes": 0, "params": params}
        sections: dict[str, Any] = {}
        if extra is not None:
            def write_array(name: str, a: np.ndarray, rows_per_chunk: int) -> None:
                _write_extra_array(root, tmp, store_info, name, a, rows_per_chunk, chunks_per_shard, compressor)

            sections = dict(extra(write_array) or {})
        for f in sorted(p for p in tmp.rglob("*") if p.is_file()):
            rel = f.relative_to(tmp).as_posix()
            size = f.stat().st_size
            store_info["files"][rel] = {"bytes": size, "crc32c": _crc32c_file(f)}
            owner = _array_of(rel, store_info["arrays"])
            if owner is not None:
                store_info["arrays"][owner]["bytes"] += size
        store_info["bytes_on_disk"] = sum(v["bytes"] for v in store_info["files"].values())

        rec = {**dict(manifest), **sections}
        k = 2 * (s // leaf) - 1
        rec["counts"] = {**dict(rec.get("counts") or {}), "points": n, "chunks": n_chunks, "chunk_size": s,
                         "leaf_size": leaf, "nodes_per_chunk": k}
        rec["origin"] = origin.tolist()
        rec["store"] = store_info
        rec.setdefault("settings", {})["codec"] = codec
        rec = finish_manifest(rec)
        import json

        (tmp / MANIFEST_NAME).write_text(json.dumps(rec, indent=2, sort_keys=True) + "\n")
        if finalize is not None:
            finalize(tmp, rec)
    return rec


def _array_of(rel: str, arrays: dict[str, Any]) -> str | None:
    """The array whose folder holds the store file ``rel`` (the longest name that is a prefix), or None."""
    best = None
    for name in arrays:
        if rel.startswith(name + "/") and (best is None or len(name) > len(best)):
            best = name
    return best


def _write_extra_array(root: Any, tmp: Path, store_info: dict[str, Any], name: str, a: np.ndarray,
                       rows_per_chunk: int, chunks_per_shard: int, compressor: str) -> None:
    """One raw array beside the tree arrays (``name`` may hold a group, e.g. ``scene/points``)."""
    if name in store_info["arrays"] or name in LAYOUT:
        raise InputError(f"cloud array {name} is written twice")
    if rows_per_chunk < 1:
        raise InputError(f"rows per chunk must be ≥ 1, got {rows_per_chunk}")
    a = np.ascontiguousarray(a)
    inner = (rows_per_chunk, *a.shape[1:])
    shard = (rows_per_chunk * chunks_per_shard, *a.shape[1:])
    root.create_array(name, shape=a.shape, dtype=a.dtype, chunks=inner, shards=shard,
                      compressors=_compressors(compressor), config={"write_empty_chunks": True},
                      attributes={"encoding": "raw", "params": {"rows_per_chunk": int(rows_per_chunk)}}, fill_value=0)
    if a.shape[0]:
        _write_shards(tmp / name, a, rows_per_chunk, chunks_per_shard, compressor)
    store_info["arrays"][name] = {"encoding": "raw", "dtype": str(a.dtype), "shape": list(a.shape), "bytes": 0,
                                  "params": {"rows_per_chunk": int(rows_per_chunk)}}


# --------------------------------------------------------------------------- read

class CloudStore:
    """An opened cloud store: manifest, chunk index, partial and full loads."""

    def __init__(self, path: str | os.PathLike[str], *, strict: bool = True) -> None:
        """``strict=False`` opens a store with damaged shard files (for ``inspect``): loads
        then fail on the damaged chunks, and ``check()`` lists every problem."""
        import zarr

        self.path = Path(path)
        if not self.path.exists():
            raise NotFoundError(f"cloud store {self.path} does not exist: bake it first (pointsss bake)")
        if not self.path.is_dir():
            raise CloudError(f"{self.path} is not a cloud store (not a directory)")
        self._real = Path(os.path.realpath(self.path))
        self._frame = "?"
        if self._confined(MANIFEST_NAME) is None:
            raise NotFoundError(f"cloud manifest {self.path / MANIFEST_NAME} does not exist: is {self.path} a "
                                "cloud store? bake it first")
        self.manifest = load_manifest(self.path)
        c = self.manifest["counts"]
        self.n_points, self.chunk_size = int(c["points"]), int(c["chunk_size"])
        self.n_chunks, self.nodes_per_chunk = int(c["chunks"]), int(c["nodes_per_chunk"])
        self.leaf_size = int(c["leaf_size"])
        self._info = self.manifest["store"]
        self._frame = _frame_text(self.manifest["frame"])
        problem = store_version_problem(self.path, self.manifest)
        if problem:
            raise CloudError(f"{problem}: {self._rerun}")
        self._store, self._counter = _counting_store(self.path, self._confined)
        self.chunks_read = 0
        if strict:
            self._check_files(self._info["files"], quick=True)
        try:
            self._root = zarr.open_group(self._store, mode="r", zarr_format=3)
        except Exception as err:  # noqa: BLE001 - any zarr failure is a damaged store
            raise CloudError(f"cloud store {self.path} cannot be opened ({err}): {self._rerun}") from err
        self._arrays: dict[str, Any] = {}
        self._layouts: dict[str, dict[str, Any] | None] = {}
        for name, spec in self._info["arrays"].items():
            self._arrays[name] = self._open_array(name, spec)
        small = {name: self._read_whole(name) for name in ("origin", "meta", "chunk_box", "chunk_bounds", *TOP_ARRAYS)}
        self._small = small
        meta = small["meta"]
        if [int(v) for v in meta] != [self.n_points, self.chunk_size, self.leaf_size, self.n_chunks]:
            raise CloudError(f"cloud store {self.path}: meta {meta.tolist()} disagrees with its manifest: {self._rerun}")

    # -- helpers
    @property
    def _rerun(self) -> str:
        return f"re-run the bake for frame {self._frame}"

    @property
    def bytes_read(self) -> int:
        return int(self._counter[0])

    def _open_array(self, name: str, spec: dict[str, Any]):
        try:
            arr = self._root[name]
        except Exception as err:  # noqa: BLE001
            raise CloudError(f"cloud array {name} is missing or unreadable in {self.path}: {self._rerun}") from err
        expect_shape = tuple(spec["shape"])
        rows = {n: self.n_points for n in POINT_ARRAYS}
        if name in rows and (not expect_shape or expect_shape[0] != rows[name]):
            raise CloudError(f"cloud array {name} has {expect_shape} rows, the manifest implies {rows[name]}: {self._rerun}")
        if tuple(arr.shape) != expect_shape or str(arr.dtype) != spec["dtype"]:
            raise CloudError(f"cloud array {name} is {tuple(arr.shape)} {arr.dtype}, the manifest says "
                             f"{expect_shape} {spec['dtype']}: {self._rerun}")
        if name in SMALL_ARRAYS:
            pass
        elif name not in LAYOUT:
            rows_per_chunk = (spec.get("params") or {}).get("rows_per_chunk")
            if spec["encoding"] != "raw" or not isinstance(rows_per_chunk, int) or rows_per_chunk < 1:
                raise CloudError(f"cloud array {name} claims encoding {spec['encoding']} and params "
                                 f"{spec.get('params')}, which pointsss never writes: {self._rerun}")
        if name in LAYOUT:
            dtype, tail = LAYOUT[name]
            enc = spec["encoding"]
            if enc not in ("raw", QUANTIZED.get(name)):
                raise CloudError(f"cloud array {name} claims encoding {enc}, which pointsss never uses for it: "
                                 f"{self._rerun}")
            want_dtype = dtype if enc == "raw" else "uint16"
            if spec["dtype"] != want_dtype or expect_shape[1:] != tail:
                raise CloudError(f"cloud array {name} is {expect_shape} {spec['dtype']}, which encoding {enc} "
                                 f"cannot hold: {self._rerun}")
        return arr

    def _confined(self, rel: str) -> Path | None:
        """The real path of the store's file ``rel`` once it is known to be a regular file inside
        the store; None when there is no such file. A name that leaves the store (absolute, ``..``,
        or a link leading out) or that is not a regular file raises CloudError, and nothing is said
        of what lies outside."""
        parts = rel.split("/")
        if not rel or "\x00" in rel or rel.startswith("/") or any(p in ("", ".", "..") for p in parts):
            raise CloudError(f"cloud store {self.path} names the file {rel[:200]!r}, which is not a path inside "
                             f"the store: {self._rerun}")
        real = Path(os.path.realpath(self._real / rel))
        if not real.is_relative_to(self._real):
            raise CloudError(f"cloud file {rel} of {self.path} is a link that leads outside the store: {self._rerun}")
        try:
            mode = os.stat(real).st_mode
        except (FileNotFoundError, NotADirectoryError):
            return None
        if not stat.S_ISREG(mode):
            raise CloudError(f"cloud file {rel} of {self.path} is not a regular file: {self._rerun}")
        return real

    def _check_files(self, files: dict[str, Any], *, quick: bool, only: Iterable[str] | None = None) -> list[str]:
        """Missing or wrong-sized files (and, unless quick, wrong CRC32C); raise on the first when quick."""
        problems = []
        keys = files if only is None else [k for k in only if k in files]
        for rel in keys:
            want = files[rel]
            try:
                p = self._confined(rel)
            except CloudError as err:
                if quick:
                    raise
                problems.append(str(err))
                continue
            problem = file_size_problem(rel, p, want["bytes"])
            if problem:
                problems.append(problem)
                continue
            if not quick and _crc32c_file(p) != want["crc32c"]:
                problems.append(f"cloud chunk {rel} failed its checksum")
        if quick and problems:
            raise CloudError(f"{problems[0]}: {self._rerun}")
        return problems

    def _shard_key(self, name: str, chunk: int) -> str:
        cps = int(self._info["chunks_per_shard"])
        nd = len(self._info["arrays"][name]["shape"])
        return f"{name}/c/{chunk // cps}" + "/0" * (nd - 1)

    def _read_whole(self, name: str) -> np.ndarray:
        spec = self._info["arrays"][name]
        try:
            return np.asarray(self._arrays[name][...]) if math.prod(spec["shape"]) else np.zeros(spec["shape"], spec["dtype"])
        except Exception as err:  # noqa: BLE001
            raise CloudError(f"cloud array {name} failed its checksum or cannot be decoded ({err}): {self._rerun}") from err

    def _direct_layout(self, name: str, rows_per_chunk: int) -> dict[str, Any] | None:
        """The shard layout of ``name`` when it is the one write_cloud makes, else None (read via zarr)."""
        cached = self._layouts.get(name)
        if cached is not None or name in self._layouts:
            return cached
        layout = None
        try:
            meta = self._arrays[name].metadata
            (shard_codec,) = meta.codecs
            from zarr.codecs import BloscCodec, BytesCodec, Crc32cCodec, ShardingCodec

            inner = list(shard_codec.codecs)
            index = list(shard_codec.index_codecs)
            ok = (isinstance(shard_codec, ShardingCodec) and str(shard_codec.index_location.value) == "end"
                  and tuple(shard_codec.chunk_shape)[0] == rows_per_chunk
                  and isinstance(inner[0], BytesCodec) and isinstance(inner[-1], Crc32cCodec)
                  and len(inner) in (2, 3) and (len(inner) == 2 or isinstance(inner[1], BloscCodec))
                  and len(index) == 2 and isinstance(index[0], BytesCodec) and isinstance(index[1], Crc32cCodec)
                  and (inner[0].endian is None or str(inner[0].endian.value) == "little"))
            if ok:
                shard_rows = int(meta.chunk_grid.chunk_shape[0])
                layout = {"chunk_shape": tuple(int(v) for v in shard_codec.chunk_shape),
                          "per_shard": shard_rows // rows_per_chunk, "blosc": len(inner) == 3,
                          "dtype": np.dtype(str(self._info["arrays"][name]["dtype"])).newbyteorder("<")}
        except Exception:  # noqa: BLE001 - anything unexpected: let zarr read it
            layout = None
        self._layouts[name] = layout
        return layout

    def _read_direct(self, name: str, ids: np.ndarray, rows_per_chunk: int, layout: dict[str, Any]) -> np.ndarray:
        """Read inner chunks straight from the shard files (zarr v3 sharding, index at the end),
        verifying the index and each chunk's CRC32C: far less overhead per chunk than zarr's
        generic path, and a range read of only the inner chunks asked for."""
        import crc32c
        from numcodecs import Blosc

        arr = self._arrays[name]
        total = int(arr.shape[0])
        per = layout["per_shard"]
        tail = layout["chunk_shape"][1:]
        dtype = layout["dtype"]
        index_bytes = per * 16 + 4
        blosc = Blosc() if layout["blosc"] else None
        out = np.empty((sum(min(rows_per_chunk, total - int(c) * rows_per_chunk) for c in ids), *tail), dtype.newbyteorder("="))
        order = np.argsort(ids, kind="stable")
        starts = np.concatenate([[0], np.cumsum([min(rows_per_chunk, total - int(c) * rows_per_chunk) for c in ids])])
        fh = None
        shard_open = -1
        index = None
        try:
            for pos in order:
                c = int(ids[pos])
                shard, inner = divmod(c, per)
                key = self._shard_key(name, c)
                where = f"cloud chunk {key} (chunk {c} of {name})"
                if shard != shard_open:
                    if fh is not None:
                        fh.close()
                    try:
                        real = self._confined(key)
                        if real is None:
                            raise FileNotFoundError(key)
                        # no following a link swapped in since the check, no blocking on a FIFO
                        fd = os.open(real, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
                        fh = os.fdopen(fd, "rb")
                        if not stat.S_ISREG(os.fstat(fd).st_mode):
                            raise CloudError(f"cloud file {key} of {self.path} is not a regular file: {self._rerun}")
                    except (FileNotFoundError, NotADirectoryError):
                        raise CloudError(f"cloud chunk {key} is missing: {self._rerun}") from None
                    except OSError as err:
                        raise CloudError(f"cloud chunk {key} cannot be read ({err.strerror}): {self._rerun}") from None
                    size = os.fstat(fh.fileno()).st_size
                    if size < index_bytes:
                        raise CloudError(f"cloud chunk {key} is truncated ({size} bytes): {self._rerun}")
                    fh.seek(size - index_bytes)
                    raw = fh.read(index_bytes)
                    self._counter[0] += len(raw)
                    if crc32c.crc32c(raw[:-4]) != int.from_bytes(raw[-4:], "little"):
                        raise CloudError(f"cloud chunk {key} failed its checksum (shard index): {self._rerun}")
                    index = np.frombuffer(raw[:-4], dtype="<u8").reshape(per, 2)
                    shard_open, shard_size = shard, size
                off, length = (int(v) for v in index[inner])
                if off == 2**64 - 1 or length < 4 or off + length > shard_size:
                    raise CloudError(f"{where} is missing from its shard: {self._rerun}")
                fh.seek(off)
                buf = fh.read(length)
                self._counter[0] += len(buf)
                if crc32c.crc32c(buf[:-4]) != int.from_bytes(buf[-4:], "little"):
                    raise CloudError(f"{where} failed its checksum: {self._rerun}")
                try:
                    data = blosc.decode(buf[:-4]) if blosc is not None else buf[:-4]
                    block = np.frombuffer(data, dtype=dtype).reshape(layout["chunk_shape"])
                except Exception as err:  # noqa: BLE001
                    raise CloudError(f"{where} cannot be decoded ({err}): {self._rerun}") from err
                rows = starts[pos + 1] - starts[pos]
                out[starts[pos]:starts[pos + 1]] = block[:rows]
        finally:
            if fh is not None:
                fh.close()
        return out

    def _read_rows(self, name: str, ids: np.ndarray, rows_per_chunk: int) -> np.ndarray:
        """Rows of the inner chunks ``ids`` of array ``name``, in that order."""
        layout = self._direct_layout(name, rows_per_chunk)
        if layout is not None:
            return self._read_direct(name, ids, rows_per_chunk, layout)
        arr = self._arrays[name]
        total = arr.shape[0]
        touched = sorted({self._shard_key(name, int(c)) for c in ids})
        self._check_files(self._info["files"], quick=True, only=touched)
        parts = []
        # contiguous runs of ids read in one call each
        start = 0
        while start < len(ids):
            end = start + 1
            while end < len(ids) and ids[end] == ids[end - 1] + 1:
                end += 1
            a, b = int(ids[start]) * rows_per_chunk, min(int(ids[end - 1] + 1) * rows_per_chunk, total)
            try:
                parts.append(np.asarray(arr[a:b]))
            except Exception:  # noqa: BLE001 - find the damaged chunk
                for c in ids[start:end]:
                    lo, hi = int(c) * rows_per_chunk, min(int(c + 1) * rows_per_chunk, total)
                    try:
                        arr[lo:hi]
                    except Exception as err:  # noqa: BLE001
                        raise CloudError(f"cloud chunk {self._shard_key(name, int(c))} (chunk {int(c)} of {name}) "
                                         f"failed its checksum: {self._rerun}") from err
                raise CloudError(f"cloud array {name} cannot be decoded: {self._rerun}")
            start = end
        if not parts:
            return np.zeros((0, *arr.shape[1:]), arr.dtype)
        return np.concatenate(parts, axis=0)

    # -- public
    @property
    def rerun(self) -> str:
        """What to do about a damaged store, for messages: re-run the bake for its frame."""
        return self._rerun

    def read_extra(self, name: str) -> np.ndarray:
        """The whole of an array written beside the tree (``write_cloud(extra=...)``), every inner chunk
        checked against its CRC32C; CloudError naming the array and the chunk when one is damaged."""
        spec = self._info["arrays"].get(name)
        if spec is None or name in LAYOUT or name in SMALL_ARRAYS:
            raise CloudError(f"cloud store {self.path} holds no array {name}: {self._rerun}")
        rows = int(spec["params"]["rows_per_chunk"])
        shape = [int(v) for v in spec["shape"]]
        if not shape or shape[0] > MAX_EXTRA_ROWS or rows > MAX_EXTRA_ROWS or math.prod(shape[1:]) > 64:
            raise CloudError(f"cloud array {name} of {self.path} claims the shape {shape} in chunks of {rows} rows, "
                             f"more than pointsss writes (at most {MAX_EXTRA_ROWS} rows): refusing to read it; "
                             f"{self._rerun}")
        n_inner = -(-shape[0] // rows)
        try:
            return self._read_rows(name, np.arange(n_inner, dtype=np.int64), rows)
        except MemoryError:
            raise CloudError(f"cloud array {name} of {self.path} ({shape} {spec['dtype']}) does not fit in memory: "
                             f"{self._rerun}") from None

    @property
    def chunk_bounds(self) -> np.ndarray:
        """(n_chunks, 2, 3) float64 world bounds (lo, hi) of each chunk."""
        return self._small["chunk_bounds"]

    @property
    def origin(self) -> np.ndarray:
        return self._small["origin"]

    def select_chunks(self, lo: Any, hi: Any, margin: float = 0.0) -> np.ndarray:
        """Ids of the chunks whose bounds come within ``margin`` of the box [lo, hi] (world)."""
        lo = np.asarray(lo, np.float64).reshape(3) - float(margin)
        hi = np.asarray(hi, np.float64).reshape(3) + float(margin)
        b = self.chunk_bounds
        hit = np.all((b[:, 0] <= hi) & (b[:, 1] >= lo), axis=1)
        return np.nonzero(hit)[0].astype(np.int64)

    def read_arrays(self, chunk_ids: Iterable[int] | None = None) -> dict[str, np.ndarray]:
        """The stored tree arrays (decoded): origin, meta, the top tree and the per-point arrays of all
        chunks or only ``chunk_ids`` (in that order). The chunk trees are built by ``load``."""
        full = chunk_ids is None
        ids = np.arange(self.n_chunks, dtype=np.int64) if full else np.asarray(list(chunk_ids), np.int64).reshape(-1)
        if ids.size and (ids.min() < 0 or ids.max() >= self.n_chunks):
            raise InputError(f"chunk ids must lie in [0, {self.n_chunks}), got {ids.min()}..{ids.max()}")
        if not full and len(np.unique(ids)) != len(ids):
            raise InputError("chunk ids must not repeat")
        box = self._small["chunk_box"]
        s = self.chunk_size
        out: dict[str, np.ndarray] = {"origin": self._small["origin"], "meta": self._small["meta"]}
        out.update({name: self._small[name] for name in TOP_ARRAYS})
        point_chunk = np.concatenate([np.full(min(s, self.n_points - c * s), c, np.int64) for c in ids]) if ids.size else np.zeros(0, np.int64)
        for name in POINT_ARRAYS:
            spec = self._info["arrays"][name]
            q = self._read_rows(name, ids, s)
            out[name] = _decode(name, q, spec["encoding"], spec.get("params", {}), box, point_chunk)
        self.chunks_read += int(ids.size)
        return out

    def load(self, chunk_ids: Iterable[int] | None = None):
        """A PointCloud of the whole store, or of ``chunk_ids`` only (plus the top tree)."""
        from .pointcloud import PointCloud

        ids = None if chunk_ids is None else np.asarray(list(chunk_ids), np.int64).reshape(-1)
        arrays = self.read_arrays(ids)
        try:
            return PointCloud.from_arrays(arrays, chunk_ids=ids)
        except (ValueError, TypeError) as err:
            raise CloudError(f"cloud store {self.path} holds arrays the core rejects ({err}): {self._rerun}") from err

    def check(self) -> list[str]:
        """Every integrity problem found (files, sizes, CRC32C, inner-chunk checksums); [] when sound."""
        problems = self._check_files(self._info["files"], quick=False)
        if problems:
            return problems
        saved = self._counter[0]
        try:
            for name in POINT_ARRAYS:
                try:
                    self._read_rows(name, np.arange(self.n_chunks, dtype=np.int64), self.chunk_size)
                except CloudError as err:
                    problems.append(str(err))
            for name in self._info["arrays"]:
                if name not in LAYOUT and name not in SMALL_ARRAYS:
                    try:
                        self.read_extra(name)
                    except CloudError as err:
                        problems.append(str(err))
        finally:
            self._counter[0] = saved
        return problems

    def verify(self) -> None:
        """Raise CloudError naming the first damaged chunk, if any."""
        problems = self.check()
        if problems:
            msg = problems[0]
            raise CloudError(msg if "re-run" in msg else f"{msg}: {self._rerun}")


def open_cloud(path: str | os.PathLike[str], *, strict: bool = True) -> CloudStore:
    """Open a cloud store for reading (the manifest is validated, nothing large is read)."""
    return CloudStore(path, strict=strict)
