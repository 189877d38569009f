"""Reading the renderable meshes of a stage at one time code.

``load_scene`` walks the stage (instance proxies included, so that each
native instance is its own mesh with its own transform), expands
UsdGeomPointInstancers, and returns every renderable mesh in world space,
triangulated, with per-corner normals and its subsurface material (None for
geometry that only occludes). A mesh placed by a similarity transform (native
instances, PointInstancer instances, most plain meshes) is a PlacedMesh: it shares
its refined prototype's arrays with the other placements and makes its world
points and normals only when asked for. What is not returned, or returned only as an
occluder, is listed in ``Scene.skipped`` with the reason.

Rules followed (USD's own where it has one):

- Transforms: UsdGeom.XformCache at the time code; values between samples
  are interpolated and held outside them, as USD's attribute reads do.
- Visibility: UsdGeomImageable.ComputeVisibility; invisible prims are skipped.
- Purpose: UsdGeomImageable.ComputePurpose; only ``purposes`` (default
  ``default`` and ``render``) are kept; ``guide``/``proxy`` are skipped.
- Prims below a PointInstancer are prototypes: they are drawn only through
  the instancer, one MeshInstance per instance, named
  ``<instancer>[<index>]/<prototype-relative path>``. Instances hidden by
  ``invisibleIds`` or the mask are skipped. Instancers nested in prototypes
  are expanded (up to MAX_INSTANCER_DEPTH deep).
- ``subdivisionScheme`` catmullClark (the USD default when unauthored) and
  loop are refined (pointsss.scene.subdiv) before triangulation, and normals
  come from the refined surface; ``none`` and ``bilinear`` are used as they
  are, with authored normals when present.
- ``orientation = leftHanded`` reverses the winding so that every triangle
  is counter-clockwise seen from its front; so does a mirroring transform.
- Scatter groups: ``primvars:pointsss:group`` (string primvar, inherited) or
  the attribute ``pointsss:group`` on the prim or an ancestor; otherwise each
  mesh (each instance) is its own group, named by its prim path.
- Only UsdGeomMesh is read; implicit gprims (Sphere, Cube, ...) are listed as
  skipped.
- Material bindings: ComputeBoundMaterial (full purpose, falling back to
  all-purpose; strength, collections, inheritance). GeomSubsets of the
  ``materialBind`` family split a mesh by material (MaterialCache.face_parts):
  the faces of a subset bound to another material become the mesh
  ``<mesh>/<subset>``, an occluder for a non-SSS material, else its own group
  ``<mesh group>/<subset>`` (or the subset's own ``pointsss:group``).
  Binding cases not followed are ``skipped`` entries with ``"binding": True``.
"""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pointsss.errors import InputError, PointsssError, StageError
from pointsss.scene import geometry as geo
from pointsss.scene import subdiv as sd
from pointsss.scene import topology as topo
from pointsss.scene.materials import MaterialCache
from pointsss.scene.mesh import MeshInstance, PlacedMesh

DEFAULT_PURPOSES = ("default", "render")


@dataclass
class Scene:
    """The renderable meshes of a stage at one time code.

    meshes: every renderable mesh (SSS ones and occluders).
    skipped: what is not baked, as dicts with at least ``prim`` and ``reason``;
        entries with ``"occluder": True`` are meshes without a subsurface
        material (still in ``meshes``, they occlude light and camera rays);
        entries with ``"dropped_triangles"`` name a mesh that lost degenerate
        triangles (also still in ``meshes``); a mesh with no triangles left has
        ``"sss"`` (whether its bound material has subsurface) and
        ``"material_binding"``.
    meters_per_unit, up_axis: stage metadata.
    time: the time code read.
    """

    meshes: list[MeshInstance]
    skipped: list[dict[str, Any]]
    meters_per_unit: float
    up_axis: str
    time: float
    stage_path: str = ""
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def sss_meshes(self) -> list[MeshInstance]:
        return [m for m in self.meshes if m.material is not None]

    def groups(self) -> dict[str, list[str]]:
        """Scatter group name -> the SSS prim paths it covers, sorted by name."""
        out: dict[str, list[str]] = {}
        for m in self.sss_meshes:
            out.setdefault(m.group, []).append(m.prim_path)
        return dict(sorted(out.items()))

    def bounds(self, sss_only: bool = False) -> np.ndarray | None:
        """(2,3) world bounds (lo, hi) of the meshes, or None when there are none."""
        ms = self.sss_meshes if sss_only else self.meshes
        if not ms:
            return None
        lo = np.min([m.points[np.unique(m.triangles)].min(axis=0) for m in ms], axis=0)
        hi = np.max([m.points[np.unique(m.triangles)].max(axis=0) for m in ms], axis=0)
        return np.stack([lo, hi])


class _Skip(Exception):
    pass


@dataclass
class _LocalMesh:
    points: np.ndarray      # (V,3) f64, prim-local
    triangles: np.ndarray   # (T,3) i64, CCW from the front in local space
    normals: np.ndarray | None  # (T,3,3) authored per-corner normals (local) or None: compute smooth
    info: dict[str, Any]
    tri_face: np.ndarray | None = None  # (T,) authored (cage) face of each triangle, for GeomSubsets
    st: np.ndarray | None = None  # (T,3,2) float32 texture coordinates per corner (primvars:st), or None
    _similar: tuple | None = None  # (triangles, unit corner normals, dropped, kept) in local space, computed once
    # (kept: the indices of the triangles kept, or slice(None) when all are)
    _mirrored: np.ndarray | None = None  # the similar triangles with the winding a mirror gives, made once
    _mirrored_normals: np.ndarray | None = None  # their corner normals in that corner order, made once
    # (mirrored, GeomSubset part or None) -> (prototype id, local points, triangles) of its placements
    placements: dict = field(default_factory=dict)

    def similar_parts(self):
        """What every similarity transform (rotation, uniform scale, mirror,
        translation) of this mesh shares: which triangles are degenerate, and
        the corner normals up to that rotation. Computed once, for instancing."""
        if self._similar is None:
            tris = self.triangles
            fn = geo.face_normals(self.points, tris)
            bad = geo.degenerate_mask(self.points, tris, fn)
            # which triangles are kept: every one (a slice, not T int64 indices) unless some are degenerate
            kept = np.flatnonzero(~bad) if bad.any() else slice(None)
            normals = self.normals
            if bad.any():
                tris, fn = tris[~bad], fn[~bad]
                normals = None if normals is None else normals[~bad]
            if len(tris) == 0:
                corner = None
            elif normals is None:
                corner = geo.smooth_corner_normals(self.points, tris, fn)
            else:
                corner = geo.normalize(normals, np.repeat(geo.normalize(fn)[:, None, :], 3, axis=1))
            # float32 and int32 as MeshInstance keeps them: every instance shares these arrays or
            # transforms them without a conversion
            corner = None if corner is None else corner.astype(np.float32)
            self._similar = (tris.astype(np.int32, copy=False), corner, int(np.count_nonzero(bad)), kept)
        return self._similar

    def mirrored_triangles(self) -> np.ndarray:
        """similar_parts()'s triangles with front and back swapped (what a mirror does), made once."""
        if self._mirrored is None:
            self._mirrored = np.ascontiguousarray(self.similar_parts()[0][:, [0, 2, 1]])
        return self._mirrored

    def placement_normals(self, mirror: bool) -> np.ndarray | None:
        """similar_parts()'s unit corner normals in the corner order of the (mirrored or not) triangles:
        what every similar placement turns by its rotation (pointsss.scene.mesh.place_normals)."""
        corner = self.similar_parts()[1]
        if corner is None or not mirror:
            return corner
        if self._mirrored_normals is None:
            self._mirrored_normals = np.ascontiguousarray(corner[:, [0, 2, 1]])
        return self._mirrored_normals


def _time_code(time):
    from pxr import Usd

    if time is None:
        return Usd.TimeCode.Default()
    if isinstance(time, Usd.TimeCode):
        return time
    from pointsss.scene.timecode import exact_frame

    return Usd.TimeCode(exact_frame(time, "time code"))


def _authored_normals(mesh, tc):
    """(values (N,3), interpolation) of primvars:normals (precedence) or normals."""
    from pxr import UsdGeom

    pv = UsdGeom.PrimvarsAPI(mesh.GetPrim()).GetPrimvar("normals")
    if pv and pv.HasAuthoredValue():
        vals = pv.ComputeFlattened(tc)
        if vals is not None and len(vals):
            return np.asarray(vals, dtype=np.float64).reshape(-1, 3), str(pv.GetInterpolation())
    attr = mesh.GetNormalsAttr()
    if attr and attr.HasAuthoredValue():
        vals = attr.Get(tc)
        if vals is not None and len(vals):
            return np.asarray(vals, dtype=np.float64).reshape(-1, 3), str(mesh.GetNormalsInterpolation())
    return None, None


def _corner_normals(vals, interp, corners, face, tris, n_faces, n_corners):
    """Authored normals per triangle corner (T,3,3), or None with a reason.
    ``corners`` and ``face`` index the authored faceVertexIndices and faces."""
    if interp == "constant":
        if len(vals) < 1:
            return None, "constant normals empty"
        return np.broadcast_to(vals[0], corners.shape + (3,)).copy(), None
    if interp == "uniform":
        if len(vals) != n_faces:
            return None, f"uniform normals: {len(vals)} values for {n_faces} faces"
        return np.repeat(vals[face][:, None, :], 3, axis=1), None
    if interp in ("vertex", "varying"):
        if len(vals) <= int(tris.max(initial=-1)):
            return None, f"{interp} normals: {len(vals)} values for {int(tris.max(initial=-1)) + 1} points"
        return vals[tris], None
    if interp == "faceVarying":
        if len(vals) != n_corners:
            return None, f"faceVarying normals: {len(vals)} values for {n_corners} face-vertices"
        return vals[corners], None
    return None, f"normals interpolation {interp!r} not understood"


#: the primvar texture lookups read (UsdPrimvarReader_float2's and MaterialX's texcoord default)
ST_PRIMVAR = "st"


def _face_vertex_st(mesh, tc, corner_ids, face_ids, counts, indices, n_faces, n_corners):
    """primvars:st per kept face-vertex corner (C,2) float64, or (None, why) when absent or unusable.
    ``corner_ids`` and ``face_ids`` map the kept corners and faces to the authored ones."""
    from pxr import UsdGeom

    pv = UsdGeom.PrimvarsAPI(mesh.GetPrim()).GetPrimvar(ST_PRIMVAR)
    if not pv or not pv.HasAuthoredValue():
        return None, "none authored"
    vals = pv.ComputeFlattened(tc)
    if vals is None or len(vals) == 0:
        return None, "empty"
    arr = np.asarray(vals, dtype=np.float64).reshape(len(vals), -1)
    if arr.shape[1] != 2:
        return None, f"{arr.shape[1]} components, not 2"
    interp = str(pv.GetInterpolation())
    if interp == "constant":
        return np.broadcast_to(arr[0], (len(indices), 2)).copy(), None
    if interp == "uniform":
        if len(arr) != n_faces:
            return None, f"uniform: {len(arr)} values for {n_faces} faces"
        return arr[np.repeat(face_ids, counts)], None
    if interp in ("vertex", "varying"):
        if len(arr) <= int(indices.max(initial=-1)):
            return None, f"{interp}: {len(arr)} values for {int(indices.max(initial=-1)) + 1} points"
        return arr[indices], None
    if interp == "faceVarying":
        if len(arr) != n_corners:
            return None, f"faceVarying: {len(arr)} values for {n_corners} face-vertices"
        return arr[corner_ids], None
    return None, f"interpolation {interp!r} not understood"


def _layer_name(layer) -> str:
    """A layer's name for messages: the file behind a .mtlx stand-in (pointsss.scene.mtlx)."""
    from pointsss.scene.mtlx import stand_in_origin

    return stand_in_origin(layer) or str(layer.identifier)


def _layer_of(attr, tc) -> str:
    """The layer that holds ``attr``'s value at ``tc`` (for messages)."""
    try:
        stack = attr.GetPropertyStack(tc)
        if stack:
            return _layer_name(stack[0].layer)
    except Exception:  # noqa: BLE001 - only for a message; USD raises its own types
        pass
    return _layer_name(attr.GetStage().GetRootLayer())


def _read_array(attr, tc, limit: int):
    """An array attribute's value at ``tc`` (None when unauthored). A value USD
    cannot unpack, or one larger than ``limit``, is a StageError naming the
    attribute and its layer: a damaged layer, never a crash or a huge copy."""
    from pxr import Tf

    try:
        value = attr.Get(tc)
    except Tf.ErrorException as e:
        raise StageError(f"{attr.GetPath()} cannot be read from {_layer_of(attr, tc)}: "
                         f"{_tf_text(e)}: is the layer damaged? fix or re-export it") from None
    if value is not None and len(value) > limit:
        raise StageError(f"{attr.GetPath()} holds {len(value)} values (in {_layer_of(attr, tc)}), more than the "
                         f"{limit} one mesh may have: is the layer damaged? fix or re-export it")
    return value


def _tf_text(err) -> str:
    try:
        text = " ".join(str(err).split())
    except UnicodeDecodeError:
        return "USD could not unpack the value"
    # USD's messages start with the C++ function; the part after the file and line says what happened
    quoted = re.findall(r" in file \S+ : '(.*?)'(?= Error in|$)", text)
    return (quoted[0] if quoted else text)[:300]


def _drop_faces(points, counts, indices):
    """Check the faces (pointsss.scene.topology) and keep the drawable ones:
    (points with the unreferenced non-finite ones zeroed, kept counts, kept
    indices, kept face ids (into the authored faces), kept corner ids (into
    the authored faceVertexIndices), the FaceCheck)."""
    check = topo.check_faces(points, counts, indices)
    if not check.problems:
        return points, counts, indices, np.arange(len(counts)), np.arange(len(indices)), check
    corner = check.corner_mask(len(indices))
    face_ids = np.flatnonzero(check.keep)
    corner_ids = np.flatnonzero(corner)
    bad_pts = ~np.isfinite(points).all(axis=1)
    if bad_pts.any():  # only dropped faces use them: keep every later step finite
        points = points.copy()
        points[bad_pts] = 0.0
    return points, counts[check.keep], indices[corner], face_ids, corner_ids, check


def _read_local_mesh(mesh, tc, *, subdiv_level, spacing, scale, cage_stats=False) -> _LocalMesh:
    pts = _read_array(mesh.GetPointsAttr(), tc, topo.MAX_MESH_POINTS)
    if pts is None or len(pts) == 0:
        raise _Skip("no points")
    points = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    counts_v = _read_array(mesh.GetFaceVertexCountsAttr(), tc, topo.MAX_MESH_FACE_VERTICES)
    idx_v = _read_array(mesh.GetFaceVertexIndicesAttr(), tc, topo.MAX_MESH_FACE_VERTICES)
    if counts_v is None or idx_v is None or len(counts_v) == 0:
        raise _Skip("no faces")
    counts = np.asarray(counts_v, dtype=np.int64)
    indices = np.asarray(idx_v, dtype=np.int64)
    n_faces, n_corners = len(counts), len(indices)
    small = int(np.count_nonzero(counts < 3))
    points, counts, indices, face_ids, corner_ids, check = _drop_faces(points, counts, indices)
    holes_v = mesh.GetHoleIndicesAttr().Get(tc)
    holes = np.asarray(holes_v, dtype=np.int64) if holes_v is not None else np.zeros(0, np.int64)
    if len(face_ids) != n_faces:  # hole indices name authored faces: renumber them over the kept ones
        new_id = np.full(n_faces, -1, np.int64)
        new_id[face_ids] = np.arange(len(face_ids))
        holes = new_id[holes[(holes >= 0) & (holes < n_faces)]]
        holes = holes[holes >= 0]
    scheme = str(mesh.GetSubdivisionSchemeAttr().Get() or "catmullClark")
    orientation = str(mesh.GetOrientationAttr().Get(tc) or "rightHanded")
    info: dict[str, Any] = {"subdivision_scheme": scheme, "orientation": orientation,
                            "cage_faces": int(n_faces)}
    if check.problems:
        info["bad_faces"] = dict(check.problems)
    if check.unused_indices:
        info["unused_face_vertex_indices"] = int(check.unused_indices)
    authored = None
    st = None
    if len(counts) == 0:
        tris = np.zeros((0, 3), np.int64)
        tri_face = np.zeros(0, np.int64)
        info["normals"] = "none (no face left)"
    elif scheme in (sd.CATMULL_CLARK, sd.LOOP):
        if subdiv_level is not None:
            level = int(subdiv_level)
        else:
            local_spacing = None if spacing is None else float(spacing) / max(scale, 1e-300)
            level = sd.level_for_spacing(points, counts, indices, local_spacing)
        capped = sd.capped_level(counts, scheme, level)
        if capped < level:
            info["subdiv_level_capped"] = {"asked": level, "used": capped, "max_faces": int(sd.MAX_REFINED_FACES)}
            level = capped
        boundary = str(mesh.GetInterpolateBoundaryAttr().Get(tc) or "edgeAndCorner")
        hole = np.zeros(len(counts), bool)
        hole[holes[(holes >= 0) & (holes < len(counts))]] = True
        pairs, sharpness, corner = sd.crease_pairs_from_usd(
            mesh.GetCreaseIndicesAttr().Get(tc), mesh.GetCreaseLengthsAttr().Get(tc),
            mesh.GetCreaseSharpnessesAttr().Get(tc), mesh.GetCornerIndicesAttr().Get(tc),
            mesh.GetCornerSharpnessesAttr().Get(tc), len(points))
        if len(pairs) or np.any(corner > 0):
            info["creases"] = int(len(pairs))
            info["corners"] = int(np.count_nonzero(corner > 0))
        cage = sd.Polygons(points, counts, indices, hole, crease_pairs=pairs, crease_sharpness=sharpness,
                           corner=corner)
        if cage_stats:
            # what the bake's density plan needs to choose this mesh's level (local units)
            info["cage"] = {"edge_p90": sd.edge_length_p90(points, counts, indices),
                            "limit_distance": sd.limit_distance(cage, scheme, boundary=boundary)}
        refined = sd.refine(cage, scheme, level, boundary=boundary)
        corners, _face = geo.triangulate(refined.counts, refined.indices)
        points = refined.points
        # int32 as MeshInstance keeps them (refinement never makes more than MAX_REFINED_FACES faces):
        # the triangles every similar placement shares are this array, not a copy
        tris = refined.indices[corners].astype(np.int32)
        tri_face = face_ids[refined.face_parent[_face]].astype(np.int32)
        del refined
        info["subdiv_level"] = level
        fv, why_st = _face_vertex_st(mesh, tc, corner_ids, face_ids, counts, indices, n_faces, n_corners)
        if fv is not None and scheme == sd.CATMULL_CLARK:
            # st refined linearly per face, positions to the limit surface
            st = sd.refine_face_varying(fv, counts, hole, level)[corners].astype(np.float32)
            info["st"] = "authored (refined linearly per face)"
        else:
            info["st"] = why_st if fv is None else "not read on a Loop subdivision surface"
        if _authored_normals(mesh, tc)[0] is not None:
            info["normals"] = "authored normals ignored on a subdivision surface; computed from the refined surface"
        else:
            info["normals"] = "smooth, from the refined surface"
    else:
        corners, face = geo.triangulate(counts, indices, holes, points)
        tris = indices[corners]
        tri_face = face_ids[face]
        fv, why_st = _face_vertex_st(mesh, tc, corner_ids, face_ids, counts, indices, n_faces, n_corners)
        st = None if fv is None else fv[corners].astype(np.float32)
        info["st"] = "authored" if st is not None else why_st
        vals, interp = _authored_normals(mesh, tc)
        if vals is not None:
            authored, why = _corner_normals(vals, interp, corner_ids[corners], face_ids[face], tris,
                                            n_faces, n_corners)
            info["normals"] = f"authored ({interp})" if authored is not None else f"smooth ({why})"
        else:
            info["normals"] = "smooth"
    if orientation == "leftHanded":
        tris = tris[:, [0, 2, 1]]
        if authored is not None:
            authored = authored[:, [0, 2, 1]]
        if st is not None:
            st = st[:, [0, 2, 1]]
    info["small_faces"] = small
    return _LocalMesh(points, tris, authored, info, tri_face=tri_face, st=st)


def _final_st(local: _LocalMesh, m: np.ndarray, kept: np.ndarray) -> np.ndarray | None:
    """The corner st of the triangles _finish kept, wound as it winds them."""
    if local.st is None:
        return None
    st = local.st[:, [0, 2, 1]] if np.linalg.det(m[:3, :3]) < 0.0 else local.st
    return np.ascontiguousarray(st[kept])


def _is_similarity(a: np.ndarray) -> bool:
    """True for a 3×3 (row-vector) matrix that is a rotation times a uniform,
    non-zero scale, possibly mirrored."""
    det = abs(float(np.linalg.det(a)))
    if not np.isfinite(det) or det < 1e-300:
        return False
    s2 = det ** (2.0 / 3.0)
    return bool(np.allclose(a @ a.T, s2 * np.eye(3), rtol=0.0, atol=1e-9 * s2))


def _finish(local: _LocalMesh, m: np.ndarray):
    """World points, triangles, per-corner normals, the dropped count, the
    kept triangles' indices into ``local.triangles`` and, where the triangles
    are the ones every similar placement of ``local`` shares, whether ``m``
    mirrors (else None). For such a placement the points and normals are None:
    the placement makes them from the prototype's (``placement``)."""
    a = m[:3, :3]
    if _is_similarity(a):
        # angles and area ratios are kept: reuse the local degenerate test and normals; the world
        # points and normals are the placement's to make when asked for (pointsss.scene.mesh.PlacedMesh)
        tris, _corner, dropped, kept = local.similar_parts()
        mirror = float(np.linalg.det(a)) < 0.0  # a mirror swaps front and back of the winding
        if mirror:
            tris = local.mirrored_triangles()
        return None, tris, None, dropped, kept, mirror
    points = geo.transform_points(local.points, m)
    tris = local.triangles
    normals = local.normals
    if np.linalg.det(m[:3, :3]) < 0.0:  # a mirror swaps front and back of the winding
        tris = tris[:, [0, 2, 1]]
        if normals is not None:
            normals = normals[:, [0, 2, 1]]
    fn = geo.face_normals(points, tris)
    bad = geo.degenerate_mask(points, tris, fn)
    dropped = int(np.count_nonzero(bad))
    kept = np.flatnonzero(~bad)
    if dropped:
        tris, fn = tris[~bad], fn[~bad]
        if normals is not None:
            normals = normals[~bad]
    if len(tris) == 0:
        return points, tris, None, dropped, kept, None
    if normals is None:
        corner_n = geo.smooth_corner_normals(points, tris, fn)
    else:
        corner_n = geo.transform_normals(normals, m)
        corner_n = geo.normalize(corner_n, np.repeat(geo.normalize(fn)[:, None, :], 3, axis=1))
    return points, tris, corner_n.astype(np.float32), dropped, kept, None


def _authored_group(prim) -> str | None:
    from pxr import UsdGeom

    pv = UsdGeom.PrimvarsAPI(prim).FindPrimvarWithInheritance("pointsss:group")
    if pv and pv.HasAuthoredValue():
        v = pv.Get()
        if v:
            return str(v)
    p = prim
    while p and not p.IsPseudoRoot():
        a = p.GetAttribute("pointsss:group")
        if a and a.HasAuthoredValue():
            v = a.Get()
            if v:
                return str(v)
        p = p.GetParent()
    return None


def _mesh(proto: tuple | None, m: np.ndarray, **fields: Any) -> MeshInstance:
    """A mesh of its own (``proto`` None), or the placement by ``m`` of the prototype ``proto``
    (id, local points, triangles, local corner normals): a PlacedMesh that holds no world arrays."""
    if proto is None:
        return MeshInstance(**fields)
    for name in ("points", "normals", "triangles"):
        fields.pop(name, None)
    return PlacedMesh(prototype=proto[0], local_points=proto[1], triangles=proto[2], local_normals=proto[3],
                      transform=m, **fields)


def _m(gf_matrix) -> np.ndarray:
    return np.array(gf_matrix, dtype=np.float64).reshape(4, 4)


def load_scene(stage, time, *, purposes=DEFAULT_PURPOSES, subdiv_level: int | None = None,
               spacing: float | None = None, subdiv_levels: dict[str, int] | None = None,
               cage_stats: bool = False) -> Scene:
    """Every renderable mesh of ``stage`` at ``time`` (a time code / frame), in
    world space. ``subdiv_level`` fixes the refinement level of subdivision
    meshes; otherwise it follows from ``spacing`` (scene units): refined until
    the edges fall below two spacings, at least 1 and at most 4 levels, 3
    when neither is given (see pointsss.scene.subdiv for the accuracy).

    ``subdiv_levels`` maps a mesh prim's path (a prototype's own path for
    the instances of a PointInstancer) to its level, ahead of both rules: the
    bake's density plan (pointsss.bake.density) chooses one per mesh, and the
    evaluation reads the stage again with the same map. ``cage_stats`` records
    in each subdivision mesh's ``info["cage"]`` its cage's 90th-percentile
    edge and the distance of its level-1 control points from the limit
    surface (local units) and the world scale of its transform."""
    from pxr import Tf, Usd, UsdGeom

    if stage is None:
        raise StageError("load_scene needs an open stage")
    if subdiv_level is not None and not (0 <= int(subdiv_level) <= sd.MAX_SCENE_LEVEL):
        raise InputError(f"subdiv_level must be in [0, {sd.MAX_SCENE_LEVEL}], not {subdiv_level}")
    tc = _time_code(time)
    mpu = float(UsdGeom.GetStageMetersPerUnit(stage))
    up = str(UsdGeom.GetStageUpAxis(stage))
    xcache = UsdGeom.XformCache(tc)
    mats = MaterialCache(tc, mpu)
    purposes = tuple(str(p) for p in purposes)
    meshes: list[MeshInstance] = []
    skipped: list[dict[str, Any]] = []
    levels = _level_map(subdiv_levels, subdiv_level)

    def vis_purpose_skip(prim) -> str | None:
        img = UsdGeom.Imageable(prim)
        if img.ComputeVisibility(tc) == UsdGeom.Tokens.invisible:
            return "invisible"
        purpose = str(img.ComputePurpose())
        if purpose not in purposes:
            return f"purpose {purpose} (not in {list(purposes)})"
        return None

    reported_bad: set[str] = set()
    prototype_ids = itertools.count()  # one id for each (local mesh, mirroring, part) placed

    def add(path, prim, local, m, group, purpose, extra=None):
        points, tris, normals, dropped, kept, mirror = _finish(local, m)
        st = _final_st(local, m, kept) if len(tris) else None
        parts = mats.face_parts(prim, int(local.info.get("cage_faces", 0)))
        material, mat_path = mats.for_prim(prim)
        if parts is not None and any(p.material is not None for p in parts):
            material = next(p.material for p in parts if p.material is not None)  # "has SSS" for the records
        info = dict(local.info, source_prim=str(prim.GetPath()), material_binding=mat_path)
        if "cage" in info:
            info["cage"] = dict(info["cage"], world_scale=scale_of(m))
        if extra:
            info.update(extra)
        if dropped:
            info["dropped_triangles"] = dropped
        bad = local.info.get("bad_faces")
        if len(tris) == 0:
            if bad and set(bad) != {topo.FEWER_THAN_3}:
                why = f"no triangles left: {topo.describe(bad)}"
                if dropped:
                    why += f", {dropped} degenerate triangles dropped"
            elif dropped:
                why = f"no triangles left ({dropped} degenerate dropped)"
            else:
                why = "no triangles (every face is a hole or has fewer than 3 vertices)"
            entry = {"prim": path, "reason": why, "material_binding": mat_path, "sss": material is not None}
            if bad:
                entry["bad_faces"] = dict(bad)
                entry["dropped_faces"] = int(sum(bad.values()))
            skipped.append(entry)
            return
        source = str(prim.GetPath())
        if (bad or local.info.get("unused_face_vertex_indices")) and source not in reported_bad:
            # once per mesh prim, however many point-instancer instances draw it
            reported_bad.add(source)
            skipped.append(_bad_face_entry(source, local.info, material is not None))
        if dropped:
            skipped.append({"prim": path, "reason": f"{dropped} degenerate triangles dropped (zero area or "
                                                    "repeated vertex)", "dropped_triangles": dropped})
        cap = local.info.get("subdiv_level_capped")
        if cap:
            skipped.append({"prim": path, "reason": f"subdivision level {cap['asked']} would make more than "
                                                    f"{cap['max_faces']} faces: refined to level {cap['used']}",
                            "subdiv_level_capped": cap})
        if parts is not None:
            _add_parts(path, local, points, tris, normals, kept, parts, group, purpose, info, m, mirror, st)
            return
        if material is None:
            why = "no material bound" if mat_path is None else f"material {mat_path} has no subsurface"
            skipped.append({"prim": path, "reason": f"{why}: occluder only", "occluder": True})
        proto = placement(local, mirror, None, tris)
        meshes.append(_mesh(proto, m, prim_path=path, points=points, triangles=tris.astype(np.int32, copy=False),
                            normals=normals, material=material, group=group or path, purpose=purpose, info=info,
                            st=st))

    def placement(local, mirror, part, tris, used=None, inverse=None, sel=None):
        """(prototype id, local points, triangles, local corner normals) shared by the similar placements of
        ``local`` with the same mirroring and GeomSubset part (None where the triangles are this placement's
        own)."""
        if mirror is None:
            return None
        key = (mirror, part)
        if key not in local.placements:
            pts = local.points if used is None else local.points[used]
            t = tris if inverse is None else inverse
            nrm = local.placement_normals(mirror)
            if nrm is not None and sel is not None:
                nrm = np.ascontiguousarray(nrm[sel])
            local.placements[key] = (next(prototype_ids), pts, np.ascontiguousarray(t, dtype=np.int32), nrm)
        return local.placements[key]

    def _add_parts(path, local, points, tris, normals, kept, parts, group, purpose, mesh_info, m, mirror, st=None):
        """A mesh with GeomSubset material bindings: one MeshInstance per bound
        material, holding the triangles of the faces bound to it."""
        tri_face = local.tri_face[kept]
        for part in parts:
            sel = part.faces[tri_face]
            if not sel.any():
                continue
            used, inverse = np.unique(tris[sel], return_inverse=True)
            inverse = inverse.reshape(-1, 3)
            name = path if part.main else f"{path}/{part.name}"
            info = dict(mesh_info, material_binding=part.material_path, geom_subsets=list(part.subsets))
            if part.main:
                part_group = group or path
            else:  # a subset with its own material scatters on its own, unless it names a group
                part_group = part.group or f"{group or path}/{part.name}"
            if part.material is None:
                why = ("no material bound" if part.material_path is None
                       else f"material {part.material_path} has no subsurface")
                skipped.append({"prim": name, "reason": f"{why}: occluder only", "occluder": True})
            proto = placement(local, mirror, (part.name, sel.tobytes()), tris, used, inverse, sel)
            meshes.append(_mesh(proto, m, prim_path=name, points=None if proto else points[used],
                                triangles=inverse.astype(np.int32), normals=None if normals is None else normals[sel],
                                material=part.material, group=part_group, purpose=purpose, info=info,
                                st=None if st is None else st[sel]))

    def scale_of(m) -> float:
        return float(abs(np.linalg.det(m[:3, :3])) ** (1.0 / 3.0)) or 1.0

    # native instances of one prototype share its mesh: read and refine it once, not once per instance
    shared: dict[tuple, _LocalMesh] = {}

    def read_shared(prim, m) -> _LocalMesh:
        scale = scale_of(m)
        level = levels(str(prim.GetPath()))
        if not prim.IsInstanceProxy():
            return _read_local_mesh(UsdGeom.Mesh(prim), tc, subdiv_level=level, spacing=spacing, scale=scale,
                                    cage_stats=cage_stats)
        # the level is the density plan's for this instance, or follows the spacing in the mesh's own
        # units: both are part of the key
        by_spacing = None if level is not None or spacing is None else float(spacing) / scale
        key = (str(prim.GetPrimInPrototype().GetPath()), level, by_spacing)
        if key not in shared:
            shared[key] = _read_local_mesh(UsdGeom.Mesh(prim), tc, subdiv_level=level, spacing=spacing,
                                           scale=scale, cage_stats=cage_stats)
        return shared[key]

    def read_prim(prim, it) -> None:
        if prim.IsA(UsdGeom.PointInstancer):
            it.PruneChildren()
            why = vis_purpose_skip(prim)
            if why:
                skipped.append({"prim": str(prim.GetPath()), "reason": why})
                return
            _point_instancer(stage, prim, tc, xcache, purposes, levels, spacing, add, skipped, scale_of, cage_stats)
            return
        if not prim.IsA(UsdGeom.Gprim):
            return
        path = str(prim.GetPath())
        if not prim.IsA(UsdGeom.Mesh):
            skipped.append({"prim": path, "reason": f"{prim.GetTypeName()} is not a Mesh: pointsss reads "
                                                    "UsdGeomMesh only"})
            return
        why = vis_purpose_skip(prim)
        if why:
            skipped.append({"prim": path, "reason": why})
            return
        m = _m(xcache.GetLocalToWorldTransform(prim))
        try:
            local = read_shared(prim, m)
        except _Skip as e:
            skipped.append(_skip_entry(path, str(e), prim, mats))
            return
        except PointsssError:
            raise
        except (TypeError, ValueError) as e:  # e.g. points of a type name USD does not know
            raise StageError(f"mesh {path} holds a value pointsss cannot read ({type(e).__name__}: {e}): "
                             "is the layer damaged? fix or re-export it") from e
        add(path, prim, local, m, _authored_group(prim), str(UsdGeom.Imageable(prim).ComputePurpose()))

    it = iter(Usd.PrimRange.Stage(stage, Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)))
    for prim in it:
        try:
            read_prim(prim, it)
        except Tf.ErrorException as e:  # a value USD cannot unpack: a damaged layer
            raise StageError(f"prim {prim.GetPath()} cannot be read from {_layer_name(stage.GetRootLayer())}: "
                             f"{_tf_text(e)}: is the layer damaged? fix or re-export it") from None
    from pointsss.scene.stage import composition_problems

    skipped.extend(mats.warnings)
    for kind, msg in composition_problems(stage):
        skipped.append({"prim": _layer_name(stage.GetRootLayer()), "reason": f"{kind}: {msg}",
                        "composition": True})
    return Scene(meshes=meshes, skipped=skipped, meters_per_unit=mpu, up_axis=up,
                 time=float(tc.GetValue()) if not tc.IsDefault() else float("nan"),
                 stage_path=_layer_name(stage.GetRootLayer()),
                 settings={"purposes": list(purposes), "subdiv_level": subdiv_level, "spacing": spacing,
                           **({"subdiv_levels": dict(subdiv_levels)} if subdiv_levels is not None else {})})


def _level_map(subdiv_levels: dict[str, int] | None, subdiv_level: int | None):
    """prim path -> the level asked for it: the map's entry, else ``subdiv_level`` (None: by spacing)."""
    table = {}
    for path, level in (subdiv_levels or {}).items():
        if not (isinstance(level, int) and 0 <= level <= sd.MAX_SCENE_LEVEL):
            raise InputError(f"subdivision level {level!r} for {path} must be an integer in [0, {sd.MAX_SCENE_LEVEL}]")
        table[str(path)] = int(level)
    return lambda path: table.get(path, subdiv_level)


def _skip_entry(path: str, reason: str, prim, mats) -> dict[str, Any]:
    """A mesh not read at all, with its material binding (so that a bake can
    tell an SSS mesh lost to damage from an occluder)."""
    material, mat_path = mats.for_prim(prim)
    return {"prim": path, "reason": reason, "material_binding": mat_path, "sss": material is not None}


def _bad_face_entry(prim_path: str, info: dict[str, Any], sss: bool) -> dict[str, Any]:
    """The skipped record of a mesh that lost faces to damage but keeps the rest."""
    bad = dict(info.get("bad_faces") or {})
    parts = [topo.describe(bad)] if bad else []
    unused = int(info.get("unused_face_vertex_indices") or 0)
    if unused:
        parts.append(f"{unused} faceVertexIndices past the last face unused (faceVertexCounts sum short)")
    kept = int(info.get("cage_faces", 0)) - int(sum(bad.values()))
    return {"prim": prim_path, "reason": "; ".join(parts) + f"; the other {kept} faces are kept",
            "bad_faces": bad, "dropped_faces": int(sum(bad.values())), "unused_face_vertex_indices": unused,
            "sss": sss}


MAX_INSTANCER_DEPTH = 4


def _point_instancer(stage, prim, tc, xcache, purposes, levels, spacing, add, skipped, scale_of, cage_stats) -> None:
    """Add one mesh per instance of the PointInstancer ``prim`` (and of any
    instancers nested in its prototypes)."""
    from pxr import UsdGeom

    ipath = str(prim.GetPath())
    world = _m(xcache.GetLocalToWorldTransform(prim))
    entries = _instancer_entries(stage, prim, tc, xcache, purposes, levels, spacing, skipped,
                                 scale_of(world), cage_stats, inherited_group=None,
                                 inherited_purpose=str(UsdGeom.Imageable(prim).ComputePurpose()), depth=0)
    for suffix, p, local, rel, group, purpose, extra in entries:
        add(f"{ipath}{suffix}", p, local, rel @ world, group, purpose, extra=extra)


def _instancer_entries(stage, prim, tc, xcache, purposes, levels, spacing, skipped, world_scale, cage_stats, *,
                       inherited_group, inherited_purpose, depth):
    """The instances of PointInstancer ``prim`` as (name suffix "[i]/<path>",
    mesh prim, local mesh, transform into the instancer's space, authored group
    or None, purpose, info) with each prototype's meshes read once."""
    from pxr import Tf, Usd, UsdGeom

    inst = UsdGeom.PointInstancer(prim)
    ipath = str(prim.GetPath())
    protos = inst.GetPrototypesRel().GetForwardedTargets()
    proto_idx = inst.GetProtoIndicesAttr().Get(tc)
    if not protos or proto_idx is None or len(proto_idx) == 0:
        skipped.append({"prim": ipath, "reason": "point instancer without prototypes or instances"})
        return []
    proto_idx = np.asarray(proto_idx, dtype=np.int64)
    xforms = inst.ComputeInstanceTransformsAtTime(tc, tc, UsdGeom.PointInstancer.IncludeProtoXform,
                                                  UsdGeom.PointInstancer.IgnoreMask)
    if xforms is None or len(xforms) != len(proto_idx):
        skipped.append({"prim": ipath, "reason": "point instancer: instance transforms could not be computed "
                                                 "(positions and protoIndices disagree)"})
        return []
    mask = inst.ComputeMaskAtTime(tc)
    mask = np.ones(len(proto_idx), bool) if mask is None or len(mask) == 0 else np.asarray(mask, bool)
    inst_group = _authored_group(prim) or inherited_group
    # each prototype's meshes read once, in the prototype root's parent space
    proto_entries: list[list[tuple]] = []
    for j, target in enumerate(protos):
        root = stage.GetPrimAtPath(target)
        entries: list[tuple] = []
        proto_entries.append(entries)
        if not root:
            skipped.append({"prim": f"{ipath} prototype {j}", "reason": f"prototype {target} does not exist"})
            continue
        parent_path = root.GetPath().GetParentPath()
        # prototypes often sit under an "over" or "class" parent: defined-ness and abstractness don't matter
        rng = iter(Usd.PrimRange(root, Usd.TraverseInstanceProxies(Usd.PrimIsActive & Usd.PrimIsLoaded)))
        for p in rng:
            is_instancer = p.IsA(UsdGeom.PointInstancer)
            if not is_instancer and not p.IsA(UsdGeom.Mesh):
                continue
            if is_instancer:
                rng.PruneChildren()
            vis, own_purpose = _within_prototype(p, root, tc)
            if vis == UsdGeom.Tokens.invisible:
                skipped.append({"prim": str(p.GetPath()), "reason": "invisible prototype "
                                + ("instancer" if is_instancer else "mesh")})
                continue
            purpose = own_purpose or inherited_purpose
            rel = np.eye(4) if p == root else _m(xcache.ComputeRelativeTransform(p, root)[0])
            name = str(p.GetPath().MakeRelativePath(parent_path))
            if is_instancer:
                if depth + 1 >= MAX_INSTANCER_DEPTH:
                    skipped.append({"prim": str(p.GetPath()), "reason": f"point instancers nested deeper than "
                                                                        f"{MAX_INSTANCER_DEPTH} are not read"})
                    continue
                inner = _instancer_entries(stage, p, tc, xcache, purposes, levels, spacing, skipped,
                                           world_scale, cage_stats, inherited_group=inst_group,
                                           inherited_purpose=purpose,
                                           depth=depth + 1)
                for suffix, q, local, qrel, group, qpurpose, extra in inner:
                    entries.append((f"{name}{suffix}", q, local, qrel @ rel, group, qpurpose, extra))
                continue
            if purpose not in purposes:
                skipped.append({"prim": str(p.GetPath()), "reason": f"prototype purpose {purpose}"})
                continue
            try:
                local = _read_local_mesh(UsdGeom.Mesh(p), tc, subdiv_level=levels(str(p.GetPath())),
                                         spacing=spacing, scale=world_scale * _scale(rel), cage_stats=cage_stats)
            except _Skip as e:
                skipped.append({"prim": str(p.GetPath()), "reason": str(e)})
                continue
            except Tf.ErrorException as e:
                raise StageError(f"mesh {p.GetPath()} cannot be read from {_layer_name(stage.GetRootLayer())}: "
                                 f"{_tf_text(e)}: is the layer damaged? fix or re-export it") from None
            entries.append((name, p, local, rel, _authored_group(p) or inst_group, purpose, {}))
    out = []
    hidden = 0
    for i, (j, xf) in enumerate(zip(proto_idx, xforms, strict=True)):
        if not mask[i]:
            hidden += 1
            continue
        if j < 0 or j >= len(protos):
            skipped.append({"prim": f"{ipath}[{i}]", "reason": f"protoIndex {int(j)} out of range"})
            continue
        inst_m = _m(xf)
        for name, p, local, rel, group, purpose, extra in proto_entries[j]:
            info = {"instancer": ipath, "instance": i, "prototype": str(protos[j])}
            if extra:  # an inner instancer's own record, kept under "nested"
                info["nested"] = extra
            out.append((f"[{i}]/{name}", p, local, rel @ inst_m, group, purpose, info))
    if hidden:
        skipped.append({"prim": ipath, "reason": f"{hidden} instances hidden (invisibleIds or mask)",
                        "hidden_instances": hidden})
    return out


def _scale(m: np.ndarray) -> float:
    return float(abs(np.linalg.det(m[:3, :3])) ** (1.0 / 3.0)) or 1.0


def _within_prototype(prim, root, tc) -> tuple[str, str | None]:
    """Visibility and purpose of a prototype mesh, judged from the mesh up to
    its prototype root only (the prototype is drawn where the instancer is, so
    the ancestors above the root, often an invisible or "class" holder, don't
    count): ("invisible" or "inherited", the nearest authored purpose or None)."""
    from pxr import UsdGeom

    visibility = UsdGeom.Tokens.inherited
    purpose = None
    p = prim
    while p:
        img = UsdGeom.Imageable(p)
        if img:
            v = img.GetVisibilityAttr().Get(tc)
            if v == UsdGeom.Tokens.invisible:
                visibility = UsdGeom.Tokens.invisible
            pa = img.GetPurposeAttr()
            if purpose is None and pa.HasAuthoredValue():
                purpose = str(pa.Get())
        if p == root:
            break
        p = p.GetParent()
    return str(visibility), purpose


def collect_meshes(stage, time, **kwargs) -> list[MeshInstance]:
    """``load_scene(stage, time, **kwargs).meshes``."""
    return load_scene(stage, time, **kwargs).meshes
