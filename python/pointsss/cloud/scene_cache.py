"""The scene a cloud was baked against, kept in its store for the tiles of the frame.

The bake has already read the stage, refined its subdivision meshes and
triangulated every mesh (SSS meshes and occluders) when it writes the cloud, so
it writes those meshes into the store too; a tile then builds its meshes from
the store instead of reading, refining and triangulating the stage again.

Layout, inside ``CLOUD/`` (sharded, Blosc-compressed, CRC32C per inner chunk and
per shard index, every file listed with its bytes and CRC32C in the manifest's
``store.files``, like the tree arrays)::

    scene/points          (V, 3) float64  every mesh's world points, mesh after mesh
    scene/triangles       (T, 3) int32    every mesh's triangles, indices into its own points
    scene/vertex_normals  (V, 3) float32  a world normal per point: the corner normal of the
                                          corners at that point
    scene/normal_fixes    (K,) int64      the corners (of the meshes with normals, in order)
                                          whose normal is not their point's (a crease, an
                                          authored faceVarying normal), and
    scene/normal_fix_values (K, 3) float32  their normals
    scene/prototype_points (P, 3) float64 the local points of each prototype (a mesh placed by
                                          several transforms: instances), prototype after prototype
    scene/records         (B,) uint8      zlib-compressed JSON: per mesh its prim path, group,
                                          purpose, material (an index into a table of material
                                          records), vertex and triangle counts, dtypes and info,
                                          and for a placement of a prototype its index into the
                                          table of prototypes (their vertex counts) and its 4x4
                                          transform

Smooth corner normals repeat their point's normal at every corner that meets
there, so the per-corner normals (36 bytes a triangle) are kept as one normal
a point (12 bytes, about half a triangle's worth) plus the corners that differ,
compared bit for bit: the corners come back exactly as they were.

The manifest's ``scene`` section says for which stage hash, frame, time code,
scene settings (``settings.scene``) and variants the meshes were read, and how
many there are. The arrays hold the meshes as the reader keeps them, so a tile
built from them traces the same rays and shades the same pixels, bit for bit,
as one that reads the stage; the placements of a prototype come back sharing
its local points, so that the tile's ray scene builds each prototype once.
"""

from __future__ import annotations

import json
import math
import zlib
from typing import Any, Callable

import numpy as np

from ..errors import CloudError
from ..scene.mesh import MeshInstance

SCENE_VERSION = 2
#: rows per inner chunk of the scene arrays (64 Ki points or triangles, 1.5-2.3 MB raw)
ROWS_PER_CHUNK = 1 << 16
POINTS, TRIANGLES, RECORDS = "scene/points", "scene/triangles", "scene/records"
NORMALS, FIXES, FIX_VALUES = "scene/vertex_normals", "scene/normal_fixes", "scene/normal_fix_values"
PROTOTYPE_POINTS = "scene/prototype_points"
ARRAYS = (POINTS, TRIANGLES, NORMALS, FIXES, FIX_VALUES, PROTOTYPE_POINTS, RECORDS)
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


def _prototypes(meshes: list[Any]) -> tuple[list[int | None], list[np.ndarray]]:
    """Each mesh's index into the table of prototypes placed more than once (None: a mesh of its own),
    and the table's local points, in order of first placement."""
    counts: dict[Any, int] = {}
    for m in meshes:
        if getattr(m, "prototype", None) is not None and m.local_points is not None and m.transform is not None:
            counts[m.prototype] = counts.get(m.prototype, 0) + 1
    table: dict[Any, int] = {}
    points: list[np.ndarray] = []
    index: list[int | None] = []
    for m in meshes:
        key = getattr(m, "prototype", None)
        if counts.get(key, 0) < 2:
            index.append(None)
            continue
        if key not in table:
            table[key] = len(points)
            points.append(np.asarray(m.local_points, dtype=DTYPES[POINTS]).reshape(-1, 3))
        index.append(table[key])
    return index, points


def _records(meshes: list[Any], protos: list[int | None], proto_points: list[np.ndarray]) -> bytes:
    """The per-mesh records, the material and prototype tables, as zlib-compressed canonical JSON."""
    materials: list[dict[str, Any]] = []
    index: dict[str, int] = {}
    out = []
    for m, proto in zip(meshes, protos, strict=True):
        mat = None
        if m.material is not None:
            d = m.material.to_dict()
            text = json.dumps(d, sort_keys=True, default=_jsonable)
            if text not in index:
                index[text] = len(materials)
                materials.append(d)
            mat = index[text]
        normals = m.normals is not None
        out.append({"prim": str(m.prim_path), "group": str(m.group), "purpose": str(m.purpose), "material": mat,
                    "vertices": int(len(m.points)), "triangles": int(len(m.triangles)), "normals": normals,
                    "dtypes": [str(np.asarray(m.points).dtype), str(np.asarray(m.triangles).dtype),
                               str(np.asarray(m.normals).dtype) if normals else None],
                    "info": m.info})
        if proto is not None:
            out[-1]["prototype"] = proto
            out[-1]["transform"] = [float(x) for x in np.asarray(m.transform, dtype=np.float64).reshape(16)]
    body = {"version": SCENE_VERSION, "materials": materials, "meshes": out,
            "prototypes": [{"vertices": int(len(p))} for p in proto_points]}
    return zlib.compress(json.dumps(body, sort_keys=True, separators=(",", ":"), default=_jsonable).encode(), 6)


def write_scene(write_array: WriteArray, meshes: list[Any], key: dict[str, Any]) -> dict[str, Any]:
    """Write ``meshes`` (MeshInstance, in scene order) through ``write_array(name, array, rows_per_chunk)``;
    returns the manifest's ``scene`` section (``key`` plus what was written)."""
    meshes = list(meshes)
    n_points = sum(len(m.points) for m in meshes)
    n_tris = sum(len(m.triangles) for m in meshes)
    points = np.empty((n_points, 3), DTYPES[POINTS])
    triangles = np.empty((n_tris, 3), DTYPES[TRIANGLES])
    per_point = np.zeros((n_points, 3), DTYPES[NORMALS])
    fixes, values = [np.zeros(0, np.int64)], [np.zeros((0, 3), DTYPES[NORMALS])]
    v = t = c = 0
    for m in meshes:  # mesh by mesh: no shot-sized temporaries beyond the arrays written
        nv, nt = len(m.points), len(m.triangles)
        points[v:v + nv] = np.asarray(m.points).reshape(-1, 3)
        tris = np.asarray(m.triangles).reshape(-1, 3).astype(DTYPES[TRIANGLES], copy=False)
        triangles[t:t + nt] = tris
        if m.normals is not None:
            corner_n = np.asarray(m.normals).reshape(-1, 3, 3).astype(DTYPES[NORMALS], copy=False)
            differ = _split_normals(tris, corner_n, per_point[v:v + nv])
            fixes.append(differ + c)
            values.append(corner_n.reshape(-1, 3)[differ])
            c += 3 * nt
        v += nv
        t += nt
    protos, proto_points = _prototypes(meshes)
    records = np.frombuffer(_records(meshes, protos, proto_points), np.uint8)
    local = np.concatenate(proto_points) if proto_points else np.zeros((0, 3), DTYPES[POINTS])
    for name, a in ((POINTS, points), (TRIANGLES, triangles), (NORMALS, per_point), (FIXES, np.concatenate(fixes)),
                    (FIX_VALUES, np.concatenate(values)), (PROTOTYPE_POINTS, local), (RECORDS, records)):
        write_array(name, a, ROWS_PER_CHUNK)
    return {**key, "version": SCENE_VERSION, "arrays": list(ARRAYS), "meshes": len(meshes),
            "prototypes": len(proto_points),
            "sss_meshes": sum(1 for m in meshes if m.material is not None),
            "vertices": int(n_points), "triangles": int(n_tris)}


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


def _prototype_points(local: np.ndarray, counts: list[int], what: str, rerun: str) -> list[np.ndarray]:
    """The table of prototypes' local points: views of the one array."""
    if len(local) != sum(counts):
        raise CloudError(f"{what} holds {len(local)} rows, its prototype records {sum(counts)}: {rerun}")
    offsets = np.cumsum([0] + counts)
    return [local[a:b] for a, b in zip(offsets[:-1], offsets[1:], strict=True)]


def _placement(r: dict[str, Any], nv: int, prototypes: list[np.ndarray], where: str, rerun: str) -> dict[str, Any]:
    """A record's prototype fields for MeshInstance (none for a mesh of its own)."""
    if r.get("prototype") is None:
        return {}
    k = int(r["prototype"])
    xf = np.asarray(r.get("transform") or [], dtype=np.float64)
    if not 0 <= k < len(prototypes) or len(prototypes[k]) != nv or xf.shape != (16,):
        raise CloudError(f"cloud array {RECORDS} of {where}: mesh {r['prim']} names prototype {k} of "
                         f"{len(prototypes)}, with {nv} points and a {xf.size}-value transform, which do not "
                         f"match: {rerun}")
    return {"prototype": k, "local_points": prototypes[k], "transform": xf.reshape(4, 4)}


def read_scene(store: Any) -> list[Any]:
    """The meshes of the store's scene (MeshInstance, in scene order), every chunk checked by its CRC32C."""
    from ..scene.materials import SSSMaterial

    section = store.manifest.get("scene") or {}
    where = f"cloud store {store.path}"
    try:
        body = json.loads(zlib.decompress(store.read_extra(RECORDS).tobytes()))
        materials = [SSSMaterial.from_dict(d) for d in body["materials"]]
        records = body["meshes"]
        proto_counts = [int(p["vertices"]) for p in body["prototypes"]]
    except CloudError:
        raise
    except Exception as err:  # noqa: BLE001 - checksummed but not what the bake writes
        raise CloudError(f"cloud array {RECORDS} of {where} cannot be decoded ({type(err).__name__}): "
                         f"{store.rerun}") from err
    if len(records) != int(section.get("meshes", -1)):
        raise CloudError(f"cloud array {RECORDS} of {where} holds {len(records)} meshes, its manifest "
                         f"{section.get('meshes')}: {store.rerun}")
    points, triangles, per_point, fixes, values, local = (store.read_extra(name) for name in ARRAYS[:-1])
    prototypes = _prototype_points(local, proto_counts, f"cloud array {PROTOTYPE_POINTS} of {where}", store.rerun)
    n_points = sum(int(r["vertices"]) for r in records)
    want = {POINTS: n_points, TRIANGLES: sum(int(r["triangles"]) for r in records), NORMALS: n_points,
            FIX_VALUES: len(fixes)}
    for name, a in ((POINTS, points), (TRIANGLES, triangles), (NORMALS, per_point), (FIX_VALUES, values)):
        if len(a) != want[name]:
            raise CloudError(f"cloud array {name} of {where} holds {len(a)} rows, its mesh records "
                             f"{want[name]}: {store.rerun}")
    n_corners = 3 * sum(int(r["triangles"]) for r in records if r["normals"])
    if len(fixes) and (int(fixes.min()) < 0 or int(fixes.max()) >= n_corners or np.any(np.diff(fixes) <= 0)):
        raise CloudError(f"cloud array {FIXES} of {where} names corners out of order or outside the {n_corners} "
                         f"there are: {store.rerun}")
    meshes = []
    v = t = c = 0
    for r in records:
        nv, nt = int(r["vertices"]), int(r["triangles"])
        p_dtype, t_dtype, n_dtype = r["dtypes"]
        tris = triangles[t:t + nt]
        if nt and (int(tris.min()) < 0 or int(tris.max()) >= nv):
            raise CloudError(f"cloud array {TRIANGLES} of {where}: mesh {r['prim']} indexes outside its {nv} "
                             f"points: {store.rerun}")
        nrm = None
        if r["normals"]:
            lo, hi = np.searchsorted(fixes, [c, c + 3 * nt])
            nrm = _CornerNormals(per_point[v:v + nv], tris, fixes[lo:hi] - c, values[lo:hi], n_dtype)
            c += 3 * nt
        mat = r["material"]
        meshes.append(StoredMesh(prim_path=r["prim"], points=points[v:v + nv].astype(p_dtype, copy=False),
                                   triangles=tris.astype(t_dtype, copy=False), normals=nrm,
                                   material=None if mat is None else materials[int(mat)], group=r["group"],
                                   purpose=r["purpose"], info=dict(r["info"] or {}),
                                   **_placement(r, nv, prototypes, where, store.rerun)))
        v += nv
        t += nt
    return meshes

