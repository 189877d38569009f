"""A UsdGeomPoints preview of a cloud store, for usdview and friends.

The cloud is decimated spatially: points are merged per voxel (and per group)
with the voxel size chosen so that at most ``max_points`` voxels are occupied.
A merged point sits at the area-weighted mean position, carries the summed
area and the area-weighted mean irradiance, and its width is the diameter of a
disk of that area, 2·sqrt(A/π).

``primvars:displayColor`` is the irradiance tone-mapped for display (``color=
"tonemapped"``, the default): Reinhard x/(1+x) of E divided by the mean
luminance, so the average point shows at 0.5, written as linear values (the
viewer applies its display transform). ``color="raw"`` writes E itself. The
untouched irradiance is always in ``primvars:pointsss:irradiance`` and the
group ids in ``primvars:pointsss:group``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import atomic_file
from ..errors import InputError
from ..outputs import PREVIEW

COLOR_MODES = ("tonemapped", "raw")
# Rec. 709 luminance weights
LUMA = np.array([0.2126, 0.7152, 0.0722])


def _voxel_merge(pos: np.ndarray, groups: np.ndarray, voxel: float):
    key = np.floor(pos / voxel).astype(np.int64)
    key = np.concatenate([key, groups[:, None].astype(np.int64)], axis=1)
    _, inverse = np.unique(key, axis=0, return_inverse=True)
    return inverse.reshape(-1), int(inverse.max()) + 1 if len(inverse) else 0


def decimate(positions: np.ndarray, normals: np.ndarray, areas: np.ndarray, irradiance: np.ndarray,
             groups: np.ndarray, max_points: int) -> dict[str, np.ndarray]:
    """Merge points per voxel until at most ``max_points`` remain."""
    n = len(areas)
    if max_points < 1:
        raise InputError(f"--max-points must be ≥ 1, got {max_points}")
    out = {"positions": positions, "normals": normals, "areas": areas, "irradiance": irradiance, "groups": groups,
           "voxel": 0.0}
    if n <= max_points:
        return out
    extent = float(np.ptp(positions, axis=0).max()) or 1.0
    lo, hi = 0.0, extent * 2.0  # voxel sizes: lo gives too many, hi gives one per group
    best = None
    for _ in range(40):
        mid = 0.5 * (lo + hi) if lo > 0 else hi / 2
        inv, m = _voxel_merge(positions, groups, mid)
        if m <= max_points:
            hi, best = mid, (inv, m, mid)
            if m >= 0.9 * max_points:
                break
        else:
            lo = mid
        if lo > 0 and hi - lo < 1e-6 * extent:
            break
    if best is None:
        best = (*_voxel_merge(positions, groups, hi), hi)
    inv, m, voxel = best
    a = areas.astype(np.float64)
    w = np.bincount(inv, a, m)
    wsafe = np.where(w > 0, w, 1.0)
    cnt = np.bincount(inv, minlength=m).astype(np.float64)
    # zero-area points still need a place: fall back to the plain mean
    pos = np.stack([np.where(w > 0, np.bincount(inv, a * positions[:, i], m) / wsafe,
                             np.bincount(inv, positions[:, i], m) / np.maximum(cnt, 1)) for i in range(3)], 1)
    nrm = np.stack([np.bincount(inv, normals[:, i].astype(np.float64), m) for i in range(3)], 1)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-30)
    irr = np.stack([np.bincount(inv, a * irradiance[:, i], m) / wsafe for i in range(3)], 1)
    grp = np.zeros(m, np.int32)
    grp[inv] = groups
    return {"positions": pos, "normals": nrm.astype(np.float32), "areas": w.astype(np.float32),
            "irradiance": irr.astype(np.float32), "groups": grp, "voxel": float(voxel)}


def display_color(irradiance: np.ndarray, mode: str = "tonemapped") -> np.ndarray:
    if mode not in COLOR_MODES:
        raise InputError(f"unknown colour mode {mode!r}: expected one of {', '.join(COLOR_MODES)}")
    e = irradiance.astype(np.float64)
    if mode == "raw":
        return e.astype(np.float32)
    lum = e @ LUMA
    mean = float(lum[lum > 0].mean()) if (lum > 0).any() else 1.0
    x = e / mean
    return (x / (1.0 + x)).astype(np.float32)


def export_points(cloud_path: str | os.PathLike[str], out: str | os.PathLike[str], *, max_points: int | None = None,
                  color: str = "tonemapped") -> dict[str, Any]:
    """Write a UsdGeomPoints preview of the cloud store ``cloud_path`` to ``out`` (.usd/.usda/.usdc)."""
    from pxr import Sdf, Usd, UsdGeom, Vt

    from ..cloud.octahedral import decode_octahedral
    from ..cloud.store import open_cloud

    out = Path(out)
    if out.suffix not in (".usd", ".usda", ".usdc"):
        raise InputError(f"preview {out} must end in .usd, .usda or .usdc")
    if color not in COLOR_MODES:
        raise InputError(f"unknown colour mode {color!r}: expected one of {', '.join(COLOR_MODES)}")
    store = open_cloud(cloud_path)
    arrays = store.read_arrays()
    positions = store.origin + arrays["position"].astype(np.float64)
    d = decimate(positions, decode_octahedral(arrays["normal"]), arrays["area"], arrays["irradiance"], arrays["group"],
                 max_points or max(1, len(arrays["area"])))
    n = len(d["areas"])
    mpu = float(store.manifest["units"]["meters_per_unit"])

    layer = Sdf.Layer.CreateAnonymous(".usda")
    stage = Usd.Stage.Open(layer)
    UsdGeom.SetStageMetersPerUnit(stage, mpu)
    root = UsdGeom.Xform.Define(stage, "/PointsssPreview")
    stage.SetDefaultPrim(root.GetPrim())
    pts = UsdGeom.Points.Define(stage, "/PointsssPreview/Cloud")
    # positions relative to the cloud's origin, with the origin as a translate: float32 points lose nothing far away
    origin = store.origin
    UsdGeom.XformCommonAPI(root).SetTranslate(tuple(float(v) for v in origin))
    local = (d["positions"] - origin).astype(np.float32)
    pts.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(local))
    pts.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(d["normals"].astype(np.float32)))
    pts.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    widths = (2.0 * np.sqrt(np.maximum(d["areas"], 0) / np.pi)).astype(np.float32)
    pts.CreateWidthsAttr(Vt.FloatArray.FromNumpy(widths))
    pts.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
    api = UsdGeom.PrimvarsAPI(pts)
    dc = api.CreatePrimvar("displayColor", Sdf.ValueTypeNames.Color3fArray, UsdGeom.Tokens.vertex)
    dc.Set(Vt.Vec3fArray.FromNumpy(display_color(d["irradiance"], color)))
    api.CreatePrimvar("pointsss:irradiance", Sdf.ValueTypeNames.Color3fArray, UsdGeom.Tokens.vertex).Set(
        Vt.Vec3fArray.FromNumpy(d["irradiance"].astype(np.float32)))
    api.CreatePrimvar("pointsss:group", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.vertex).Set(
        Vt.IntArray.FromNumpy(d["groups"].astype(np.int32)))
    if n:
        lo, hi = local.min(0) - widths.max() / 2, local.max(0) + widths.max() / 2
        pts.CreateExtentAttr(Vt.Vec3fArray([tuple(map(float, lo)), tuple(map(float, hi))]))
    prim = pts.GetPrim()
    prim.SetCustomDataByKey("pointsss:manifestId", store.manifest["id"])
    prim.SetCustomDataByKey("pointsss:displayColor", color)
    prim.SetCustomDataByKey("pointsss:voxel", float(d["voxel"]))
    with atomic_file(out, suffix=out.suffix, ours=PREVIEW) as tmp:
        if not layer.Export(str(tmp)):
            raise InputError(f"USD could not write the preview {out}")
    return {"path": str(out), "points": n, "source_points": int(len(arrays["area"])), "voxel": d["voxel"],
            "color": color}
