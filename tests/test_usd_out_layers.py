"""Results back into USD: the sidecar layer and the UsdGeomPoints preview."""

from __future__ import annotations

import os

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom

from pointsss import PointCloud
from pointsss.cloud import store as st
from pointsss.cloud.manifest import new_manifest
from pointsss.errors import InputError
from pointsss.usd_out import export_points, read_sidecar, write_sidecar
from pointsss.usd_out.preview import decimate


def two_group_cloud(n: int = 4000, seed: int = 0) -> PointCloud:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 4, (n, 2))
    pos = np.concatenate([xy, np.zeros((n, 1))], 1)
    groups = (xy[:, 0] > 2).astype(np.int32)
    irr = np.stack([1 + xy[:, 0], 2 + 0 * xy[:, 0], 0.5 + xy[:, 1]], 1).astype(np.float32)
    return PointCloud(pos, np.tile(np.float32([0, 0, 1]), (n, 1)), np.full(n, 16 / n, np.float32), irr, groups,
                      chunk_size=256)


def bake_manifest(cloud):
    counts = np.bincount(cloud.groups, minlength=2)
    groups = [{"id": 0, "name": "/World/skin", "prims": ["/World/Head", "/World/Neck"], "count": int(counts[0])},
              {"id": 1, "name": "marble", "prims": ["/World/Statue"], "count": int(counts[1])}]
    return new_manifest(stage_path="shots/sh010.usda", stage_hash="ab" * 32, frame=1012, groups=groups)


@pytest.fixture()
def store(tmp_path):
    cloud = two_group_cloud()
    rec = st.write_cloud(tmp_path / "cloud", cloud, bake_manifest(cloud), codec="quantized")
    return tmp_path / "cloud", rec, cloud


def test_sidecar_opens_and_points_at_the_store(store, tmp_path):
    path, rec, _ = store
    layer_path = write_sidecar(path, rec)
    assert layer_path == path / "pointsss.usda"
    stage = Usd.Stage.Open(str(layer_path))
    prim = stage.GetPrimAtPath("/PointsssBake")
    assert prim and stage.GetDefaultPrim() == prim
    assert prim.GetAttribute("pointsss:manifestId").Get() == rec["id"]
    assert prim.GetAttribute("pointsss:frame").Get() == 1012.0
    assert prim.GetAttribute("pointsss:stage").Get().path == "shots/sh010.usda"
    manifest_asset = prim.GetAttribute("pointsss:manifest").Get()
    assert os.path.samefile(manifest_asset.resolvedPath, path / "manifest.json")
    cloud_asset = prim.GetAttribute("pointsss:cloud").Get()
    anchored = Sdf.ComputeAssetPathRelativeToLayer(stage.GetRootLayer(), cloud_asset.path)
    assert os.path.samefile(anchored, path)
    # from elsewhere (the pipeline's working directory), the path still resolves to the store
    os.chdir(tmp_path.parent)
    info = read_sidecar(path)
    assert os.path.samefile(info["cloud_resolved"], path)
    assert st.open_cloud(info["cloud_resolved"]).manifest["id"] == info["manifestId"]
    groups = {g["name"]: g for g in info["groups"]}
    assert groups["/World/skin"]["prims"] == ["/World/Head", "/World/Neck"]
    assert groups["marble"]["groupId"] == 1
    assert sum(g["count"] for g in info["groups"]) == 4000
    # the store's integrity is untouched by the extra layer
    st.open_cloud(path).verify()


def test_preview_has_the_expected_points_and_primvars(store, tmp_path):
    path, rec, cloud = store
    info = export_points(path, tmp_path / "preview.usdc")
    assert info["points"] == 4000
    stage = Usd.Stage.Open(str(tmp_path / "preview.usdc"))
    pts = UsdGeom.Points(stage.GetPrimAtPath("/PointsssPreview/Cloud"))
    assert pts
    p = np.array(pts.GetPointsAttr().Get())
    assert p.shape == (4000, 3)
    world = UsdGeom.Xformable(pts).ComputeLocalToWorldTransform(Usd.TimeCode.Default())
    w0 = np.array(world.Transform(tuple(map(float, p[0]))))
    assert np.abs(w0 - cloud.positions[0]).max() < 1e-3
    widths = np.array(pts.GetWidthsAttr().Get())
    np.testing.assert_allclose(widths, 2 * np.sqrt((16 / 4000) / np.pi), rtol=1e-3)
    api = UsdGeom.PrimvarsAPI(pts)
    dc = np.array(api.GetPrimvar("displayColor").Get())
    assert dc.shape == (4000, 3) and dc.min() >= 0 and dc.max() < 1
    irr = np.array(api.GetPrimvar("pointsss:irradiance").Get())
    np.testing.assert_allclose(irr, cloud.irradiance, rtol=1e-3)
    assert set(np.array(api.GetPrimvar("pointsss:group").Get()).tolist()) == {0, 1}
    assert pts.GetPrim().GetCustomDataByKey("pointsss:manifestId") == rec["id"]


def test_preview_decimation_keeps_area_and_groups(store, tmp_path):
    path, _, cloud = store
    info = export_points(path, tmp_path / "small.usda", max_points=300, color="raw")
    assert 100 <= info["points"] <= 300
    stage = Usd.Stage.Open(str(tmp_path / "small.usda"))
    pts = UsdGeom.Points(stage.GetPrimAtPath("/PointsssPreview/Cloud"))
    widths = np.array(pts.GetWidthsAttr().Get())
    area = np.sum(np.pi * (widths / 2) ** 2)
    assert abs(area - 16.0) < 1e-3 * 16
    api = UsdGeom.PrimvarsAPI(pts)
    raw = np.array(api.GetPrimvar("displayColor").Get())
    # raw mode: the area-weighted mean irradiance is preserved
    w = np.pi * (widths / 2) ** 2
    np.testing.assert_allclose((raw * w[:, None]).sum(0) / w.sum(),
                               (cloud.irradiance * cloud.areas[:, None]).sum(0) / cloud.areas.sum(), rtol=2e-3)
    g = np.array(api.GetPrimvar("pointsss:group").Get())
    world = UsdGeom.Xformable(pts).ComputeLocalToWorldTransform(Usd.TimeCode.Default())
    p = np.array([world.Transform(tuple(map(float, v))) for v in pts.GetPointsAttr().Get()])
    assert np.all(p[g == 1, 0] > 2.0 - 1e-4) and np.all(p[g == 0, 0] < 2.0 + 1e-4)  # merged within their group


def test_decimate_and_bad_arguments(store, tmp_path):
    path, _, _ = store
    with pytest.raises(InputError, match="must end in"):
        export_points(path, tmp_path / "p.txt")
    with pytest.raises(InputError, match="unknown colour mode"):
        export_points(path, tmp_path / "p.usda", color="srgb")
    with pytest.raises(InputError, match="max-points"):
        decimate(np.zeros((2, 3)), np.zeros((2, 3)), np.ones(2), np.ones((2, 3)), np.zeros(2, np.int32), 0)
    d = decimate(np.zeros((5, 3)), np.tile([0, 0, 1.0], (5, 1)), np.ones(5), np.ones((5, 3)), np.zeros(5, np.int32), 1)
    assert len(d["areas"]) == 1 and d["areas"][0] == 5
