"""The scene a cloud was baked against, kept in its store for the tiles of the frame.

The bake has already read the stage, refined its subdivision meshes and
triangulated every mesh (SSS meshes and occluders) when it writes the cloud, so
it writes those meshes into the store too; a tile then builds its meshes from
the store instead of reading, refining and triangulating the stage again.

Layout, inside ``CLOUD/`` (sharded, Blosc-compressed, CRC32C per inner chunk and
per shard index, every file listed with its bytes and CRC32C in the manifest's
``store.files``, like the tree arrays). The arrays hold blocks: first every mesh
of its own (its world arrays), mesh after mesh, then every prototype (a mesh
placed by two or more similarity transforms: native instances, PointInstancer
instances) once, in its own space, whatever the number of its placements::

    scene/points          (V, 3) float64  each block's points (world, or the prototype's local ones)
    scene/triangles       (T, 3) int32    each block's triangles, indices into its own points
    scene/vertex_normals  (V, 3) float32  a normal per point: the corner normal of the corners
                                          at that point (a prototype's before its placements'
                                          rotations)
    scene/normal_fixes    (K,) int64      the corners (of the blocks with normals, in order)
                                          whose normal is not their point's (a crease, an
                                          authored faceVarying normal), and
    scene/normal_fix_values (K, 3) float32  their normals
    scene/records         (B,) uint8      zlib-compressed JSON: per mesh its prim path, group,
                                          purpose, material (an index into a table of material
                                          records), info and either its block's vertex and
                                          triangle counts and dtypes or, for a placement, its
                                          index into the table of prototypes (their blocks'
                                          counts and dtypes) and its 4x4 transform

Smooth corner normals repeat their point's normal at every corner that meets
there, so the per-corner normals (36 bytes a triangle) are kept as one normal
a point (12 bytes, about half a triangle's worth) plus the corners that differ,
compared bit for bit: the corners come back exactly as they were.

The manifest's ``scene`` section says for which stage hash, frame, time code,
scene settings (``settings.scene``) and variants the meshes were read, and how
many there are (``vertices`` and ``triangles`` across every mesh, as the ray scene
sees them; ``stored_vertices`` and ``stored_triangles``, what the arrays hold). The
arrays hold the meshes as the reader keeps them, so a tile built from them traces
the same rays and shades the same pixels, bit for bit, as one that reads the
stage; the placements of a prototype come back as PlacedMesh sharing its arrays
(pointsss.scene.mesh), so that the tile's ray scene builds each prototype once and
only the placements a tile looks at closely (the SSS meshes its camera rays hit)
make world copies.
"""

from __future__ import annotations

import json
import math
import zlib
from typing import Any, Callable

import numpy as np

from ..errors import CloudError
from ..scene.mesh import MeshInstance

SCENE_VERSION = 3
#: rows per inner chunk of the scene arrays (64 Ki points or triangles, 1.5-2.3 MB raw)
ROWS_PER_CHUNK = 1 << 16
POINTS, TRIANGLES, RECORDS = "scene/points", "scene/triangles", "scene/records"
NORMALS, FIXES, FIX_VALUES = "scene/vertex_normals", "scene/normal_fixes", "scene/normal_fix_values"
ARRAYS = (POINTS, TRIANGLES, NORMALS, FIXES, FIX_VALUES, RECORDS)
# the dtypes the scene reader keeps (pointsss.scene.mesh.MeshInstance); a mesh given others is stored
# in these and its own recorded, so that it comes back as it went in
DTYPES = {POINTS: np.dtype("float64"), TRIANGLES: np.dtype("int32"), NORMALS: np.dtype("float32")}


def _split_normals(triangles: np.ndarray, normals: np.ndarray, per_point: np.ndarray) -> np.ndarray:
    """Fill ``per_point`` (the mesh's rows) from its corner normals (T,3,3); returns the corners
    (into the mesh's T*3) whose normal differs from their point's, bit for bit."""
    corner = triangles.reshape(-1)
    values = normals.reshape(-1, 3)
    per_point[corner] = values
    return np.flatnonzero((per_point[corner].view(np.uint32) != values.view(np.uint32)).any(axis=1))


WriteArray = Callable[[str, np.ndarray, int], None]


def scene_key(*, stage_hash: str | None, frame: float, time_code: float, settings: dict[str, Any],
              variants: dict[str, str] | None) -> dict[str, Any]:
    """What the meshes depend on: the stage's content, the time code read, the reader's settings, variants."""
    return {"stage_hash": stage_hash, "frame": float(frame), "time_code": float(time_code),
            "settings": json.loads(json.dumps(settings)), "variants": dict(variants or {})}


def _jsonable(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    return str(o)


def _prototypes(meshes: list[Any]) -> tuple[list[int | None], list[Any]]:
    """Each mesh's index into the table of prototypes placed more than once (None: a mesh of its own),
    and the table: the first placement of each, in order of first placement."""
    counts: dict[Any, int] = {}
    for m in meshes:
        if _is_placement(m):
            counts[m.prototype] = counts.get(m.prototype, 0) + 1
    table: dict[Any, int] = {}
    first: list[Any] = []
    index: list[int | None] = []
    for m in meshes:
        key = m.prototype if _is_placement(m) else None
        if counts.get(key, 0) < 2:
            index.append(None)
            continue
        if key not in table:
            table[key] = len(first)
            first.append(m)
        index.append(table[key])
    return index, first


def _is_placement(m: Any) -> bool:
    """A PlacedMesh (its corner normals follow from the prototype's): a MeshInstance that only names a
    prototype keeps world normals of its own, so it is stored as a mesh of its own."""
    return (getattr(m, "prototype", None) is not None and getattr(m, "local_points", None) is not None
            and getattr(m, "transform", None) is not None and hasattr(m, "local_normals"))


def _local_normals(m: Any) -> np.ndarray | None:
    """A placement's corner normals before its rotation (pointsss.scene.mesh.PlacedMesh), or None."""
    return getattr(m, "local_normals", None)


def _block(m: Any, prototype: bool) -> dict[str, Any]:
    """One stored block (a mesh of its own, or a prototype): its counts, and how to get its arrays, made
    when written, one block at a time (a lone placement's world arrays are made for the write and let go)."""
    if prototype:
        get = (lambda: (m.local_points, m.triangles, _local_normals(m)))  # noqa: E731
        nv = len(m.local_points)
    elif hasattr(m, "world_points"):
        get = (lambda: (m.world_points(), m.triangles, m.world_normals()))  # noqa: E731
        nv = m.n_points
    else:
        get = (lambda: (m.points, m.triangles, m.normals))  # noqa: E731
        nv = len(m.points)
    return {"get": get, "vertices": int(nv), "triangles": int(len(m.triangles))}


def _blocks(meshes: list[Any], protos: list[int | None], first: list[Any]) -> list[dict[str, Any]]:
    """The stored blocks, in order: every mesh of its own (its world arrays), then every prototype
    (its local points, triangles and unrotated corner normals, once for all its placements)."""
    own = [_block(m, False) for m, k in zip(meshes, protos, strict=True) if k is None]
    return own + [_block(m, True) for m in first]


def _records(meshes: list[Any], protos: list[int | None], blocks: list[dict[str, Any]], n_own: int) -> bytes:
    """The per-mesh records, the material and prototype tables, as zlib-compressed canonical JSON."""
    materials: list[dict[str, Any]] = []
    index: dict[str, int] = {}
    out = []
    own = iter(blocks[:n_own])
    for m, proto in zip(meshes, protos, strict=True):
        mat = None
        if m.material is not None:
            d = m.material.to_dict()
            text = json.dumps(d, sort_keys=True, default=_jsonable)
            if text not in index:
                index[text] = len(materials)
                materials.append(d)
            mat = index[text]
        rec = {"prim": str(m.prim_path), "group": str(m.group), "purpose": str(m.purpose), "material": mat,
               "info": m.info}
        if proto is None:
            b = next(own)
            rec.update(vertices=b["vertices"], triangles=b["triangles"], normals=b["normals"], dtypes=b["dtypes"])
        else:
            rec["prototype"] = proto
            rec["transform"] = [float(x) for x in np.asarray(m.transform, dtype=np.float64).reshape(16)]
        out.append(rec)
    table = [{k: b[k] for k in ("vertices", "triangles", "normals", "dtypes")} for b in blocks[n_own:]]
    body = {"version": SCENE_VERSION, "materials": materials, "meshes": out, "prototypes": table}
    return zlib.compress(json.dumps(body, sort_keys=True, separators=(",", ":"), default=_jsonable).encode(), 6)


def write_scene(write_array: WriteArray, meshes: list[Any], key: dict[str, Any]) -> dict[str, Any]:
    """Write ``meshes`` (MeshInstance, in scene order) through ``write_array(name, array, rows_per_chunk)``;
    returns the manifest's ``scene`` section (``key`` plus what was written). A prototype placed more
    than once is written once, its placements as transforms: the store grows with the prototypes'
    triangles, not the instances'."""
    meshes = list(meshes)
    protos, first = _prototypes(meshes)
    blocks = _blocks(meshes, protos, first)
    n_own = sum(1 for k in protos if k is None)
    n_points = sum(b["vertices"] for b in blocks)
    n_tris = sum(b["triangles"] for b in blocks)
    points = np.empty((n_points, 3), DTYPES[POINTS])
    triangles = np.empty((n_tris, 3), DTYPES[TRIANGLES])
    per_point = np.zeros((n_points, 3), DTYPES[NORMALS])
    fixes, values = [np.zeros(0, np.int64)], [np.zeros((0, 3), DTYPES[NORMALS])]
    v = t = c = 0
    for b in blocks:  # block by block: no shot-sized temporaries beyond the arrays written
        p, tr, nrm = b["get"]()
        p, tr, nrm = np.asarray(p), np.asarray(tr), None if nrm is None else np.asarray(nrm)
        b["normals"] = nrm is not None
        b["dtypes"] = [str(p.dtype), str(tr.dtype), str(nrm.dtype) if nrm is not None else None]
        nv, nt = b["vertices"], b["triangles"]
        points[v:v + nv] = p.reshape(-1, 3)
        tris = tr.reshape(-1, 3).astype(DTYPES[TRIANGLES], copy=False)
        triangles[t:t + nt] = tris
        if nrm is not None:
            corner_n = nrm.reshape(-1, 3, 3).astype(DTYPES[NORMALS], copy=False)
            differ = _split_normals(tris, corner_n, per_point[v:v + nv])
            fixes.append(differ + c)
            values.append(corner_n.reshape(-1, 3)[differ])
            c += 3 * nt
        v += nv
        t += nt
        del p, tr, nrm
    records = np.frombuffer(_records(meshes, protos, blocks, n_own), np.uint8)
    del blocks
    for name, a in ((POINTS, points), (TRIANGLES, triangles), (NORMALS, per_point), (FIXES, np.concatenate(fixes)),
                    (FIX_VALUES, np.concatenate(values)), (RECORDS, records)):
        write_array(name, a, ROWS_PER_CHUNK)
    return {**key, "version": SCENE_VERSION, "arrays": list(ARRAYS), "meshes": len(meshes),
            "prototypes": len(first),
            "sss_meshes": sum(1 for m in meshes if m.material is not None),
            "vertices": int(sum(m.n_points if hasattr(m, "n_points") else len(m.points) for m in meshes)),
            "triangles": int(sum(len(m.triangles) for m in meshes)),
            "stored_vertices": int(n_points), "stored_triangles": int(n_tris)}


def scene_mismatch(section: dict[str, Any] | None, key: dict[str, Any]) -> str | None:
    """Why the cloud's scene cannot stand in for reading the stage with ``key`` (None: it can)."""
    if not section:
        return "the cloud holds no scene (baked before the scene was kept in the store)"
    if int(section.get("version", 0)) != SCENE_VERSION:
        return f"the cloud's scene is version {section.get('version')}, this pointsss reads {SCENE_VERSION}"
    if section.get("stage_hash") != key["stage_hash"]:
        return "the cloud's scene was read from another version of the stage"
    for name in ("frame", "time_code"):
        if not math.isclose(float(section.get(name, math.nan)), float(key[name]), rel_tol=0.0, abs_tol=1e-9):
            return f"the cloud's scene was read at {name.replace('_', ' ')} {section.get(name)}, not {key[name]}"
    if section.get("settings") != key["settings"]:
        return "the cloud's scene was read with other scene settings"
    if dict(section.get("variants") or {}) != key["variants"]:
        return "the cloud's scene was read with other variant selections"
    return None


class _CornerNormals:
    """A mesh's corner normals (T,3,3) from its per-point normals and the corners that differ, made
    when first asked for: a tile needs them only on the meshes its shading points lie on."""

    __slots__ = ("per_point", "triangles", "fixes", "values", "dtype")

    def __init__(self, per_point: np.ndarray, triangles: np.ndarray, fixes: np.ndarray, values: np.ndarray,
                 dtype: str) -> None:
        self.per_point, self.triangles, self.fixes, self.values, self.dtype = per_point, triangles, fixes, values, dtype

    def __call__(self) -> np.ndarray:
        flat = self.per_point[self.triangles.reshape(-1)]
        flat[self.fixes] = self.values
        return flat.reshape(-1, 3, 3).astype(self.dtype, copy=False)


class StoredMesh(MeshInstance):
    """A MeshInstance read from a cloud's scene: the same arrays, its corner normals made on first use."""

    @property  # type: ignore[override]
    def normals(self) -> np.ndarray | None:
        value = self.__dict__.get("_normals")
        if isinstance(value, _CornerNormals):
            value = self.__dict__["_normals"] = value()
        return value

    @normals.setter
    def normals(self, value: Any) -> None:
        self.__dict__["_normals"] = value


def _check_block(r: dict[str, Any], what: str, where: str, rerun: str) -> tuple[int, int]:
    """A block record's vertex and triangle counts, checked to be what the bake writes."""
    try:
        nv, nt = int(r["vertices"]), int(r["triangles"])
        ok = nv >= 0 and nt >= 0 and isinstance(r["normals"], bool) and len(r["dtypes"]) == 3
    except (KeyError, TypeError, ValueError):
        ok = False
    if not ok:
        raise CloudError(f"cloud array {RECORDS} of {where}: {r.get('prim', what) if isinstance(r, dict) else what} "
                         f"has a record the bake does not write: {rerun}")
    return nv, nt


def _transform(r: dict[str, Any], n_protos: int, where: str, rerun: str) -> np.ndarray:
    k = r.get("prototype")
    xf = np.asarray(r.get("transform") or [], dtype=np.float64)
    if not isinstance(k, int) or not 0 <= k < n_protos or xf.shape != (16,) or not np.isfinite(xf).all():
        raise CloudError(f"cloud array {RECORDS} of {where}: mesh {r['prim']} names prototype {k} of {n_protos} "
                         f"with a {xf.size}-value transform, which do not match: {rerun}")
    return xf.reshape(4, 4)


class _Blocks:
    """The stored blocks (meshes of their own, then prototypes) as views of the scene arrays, each
    block's corner normals made when first asked for."""

    def __init__(self, store: Any, records: list[dict[str, Any]], where: str) -> None:
        self.where, self.rerun = where, store.rerun
        points, triangles, per_point, fixes, values = (store.read_extra(name) for name in ARRAYS[:-1])
        counts = [_check_block(r, f"block {i}", where, store.rerun) for i, r in enumerate(records)]
        want = {POINTS: sum(nv for nv, _ in counts), TRIANGLES: sum(nt for _, nt in counts)}
        want[NORMALS], want[FIX_VALUES] = want[POINTS], len(fixes)
        for name, a in ((POINTS, points), (TRIANGLES, triangles), (NORMALS, per_point), (FIX_VALUES, values)):
            if len(a) != want[name]:
                raise CloudError(f"cloud array {name} of {where} holds {len(a)} rows, its mesh records "
                                 f"{want[name]}: {store.rerun}")
        n_corners = 3 * sum(nt for (_, nt), r in zip(counts, records, strict=True) if r["normals"])
        if len(fixes) and (int(fixes.min()) < 0 or int(fixes.max()) >= n_corners or np.any(np.diff(fixes) <= 0)):
            raise CloudError(f"cloud array {FIXES} of {where} names corners out of order or outside the {n_corners} "
                             f"there are: {store.rerun}")
        self.blocks = []
        v = t = c = 0
        for (nv, nt), r in zip(counts, records, strict=True):
            p_dtype, t_dtype, n_dtype = r["dtypes"]
            tris = triangles[t:t + nt]
            if nt and (int(tris.min()) < 0 or int(tris.max()) >= nv):
                raise CloudError(f"cloud array {TRIANGLES} of {where}: {r.get('prim', 'a prototype')} indexes "
                                 f"outside its {nv} points: {store.rerun}")
            nrm = None
            if r["normals"]:
                lo, hi = np.searchsorted(fixes, [c, c + 3 * nt])
                nrm = _CornerNormals(per_point[v:v + nv], tris, fixes[lo:hi] - c, values[lo:hi], n_dtype)
                c += 3 * nt
            self.blocks.append((points[v:v + nv].astype(p_dtype, copy=False), tris.astype(t_dtype, copy=False), nrm))
            v += nv
            t += nt


def read_scene(store: Any) -> list[Any]:
    """The meshes of the store's scene (MeshInstance, in scene order), every chunk checked by its CRC32C;
    the placements of a prototype come back as PlacedMesh sharing its arrays."""
    from ..scene.materials import SSSMaterial
    from ..scene.mesh import PlacedMesh, SharedArray

    section = store.manifest.get("scene") or {}
    where = f"cloud store {store.path}"
    try:
        body = json.loads(zlib.decompress(store.read_extra(RECORDS).tobytes()))
        materials = [SSSMaterial.from_dict(d) for d in body["materials"]]
        records = body["meshes"]
        proto_records = list(body["prototypes"])
    except CloudError:
        raise
    except Exception as err:  # noqa: BLE001 - checksummed but not what the bake writes
        raise CloudError(f"cloud array {RECORDS} of {where} cannot be decoded ({type(err).__name__}): "
                         f"{store.rerun}") from err
    if len(records) != int(section.get("meshes", -1)):
        raise CloudError(f"cloud array {RECORDS} of {where} holds {len(records)} meshes, its manifest "
                         f"{section.get('meshes')}: {store.rerun}")
    own = [r for r in records if r.get("prototype") is None]
    blocks = _Blocks(store, own + proto_records, where).blocks
    # each prototype's local corner normals made once, for all its placements, when one is first asked for
    shared = [(p, t, None if n is None else SharedArray(n)) for p, t, n in blocks[len(own):]]
    meshes = []
    own_blocks = iter(blocks[:len(own)])
    for r in records:
        mat = r["material"]
        fields = {"prim_path": r["prim"], "material": None if mat is None else materials[int(mat)],
                  "group": r["group"], "purpose": r["purpose"], "info": dict(r["info"] or {})}
        if r.get("prototype") is None:
            pts, tris, nrm = next(own_blocks)
            meshes.append(StoredMesh(points=pts, triangles=tris, normals=nrm, **fields))
            continue
        xf = _transform(r, len(shared), where, store.rerun)
        k = int(r["prototype"])
        local, tris, nrm = shared[k]
        meshes.append(PlacedMesh(prototype=k, local_points=local, triangles=tris, local_normals=nrm, transform=xf,
                                 **fields))
    return meshes
