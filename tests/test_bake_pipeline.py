"""The bake end to end on procedural stages: counts, areas, irradiance, determinism, culling."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from pxr import Usd

import pointsss
from pointsss.cloud.store import open_cloud
from pointsss.errors import InputError, NotFoundError, StageError
from pointsss.lighting import fresnel_transmittance
from pointsss.stats import load_stats
from pointsss.usd_out import read_sidecar
from scenes import (add_camera, add_plane, add_sss_material, make_plane_stage, make_sphere_stage, make_stage,
                    make_two_group_stage)


def mesh_area(stage_path: str, prim: str) -> float:
    from pointsss.scene import load_scene, open_stage

    scene = load_scene(open_stage(stage_path), 1.0)
    return float(sum(m.triangle_areas().sum() for m in scene.meshes if m.prim_path == prim))


def test_plane_bake_counts_areas_and_closed_form_irradiance(tmp_path):
    stage = make_plane_stage(tmp_path / "plane.usda", size=10.0, camera=False, light_intensity=2.0,
                             material_kwargs={"ior": 1.33}, light_color=(1.0, 0.5, 0.25))
    res = pointsss.bake(stage, 1001, tmp_path / "cloud", spacing=0.2, codec="lossless")
    cloud = open_cloud(res.path).load()
    # 100 square units at spacing 0.2: 2500 samples, and the areas tile the plane
    assert abs(cloud.n_points - 2500) <= 25
    assert abs(float(cloud.areas.astype(np.float64).sum()) - 100.0) < 1e-3
    assert np.all(np.abs(cloud.positions[:, 2]) < 1e-9)
    assert np.allclose(cloud.normals, [0, 0, 1], atol=1e-6)
    # a distant light straight down: E = illuminance * colour * cos(0) * F_t(eta, 1), per channel
    expect = 2.0 * np.array([1.0, 0.5, 0.25]) * float(fresnel_transmittance(1.33, 1.0))
    np.testing.assert_allclose(cloud.irradiance, np.broadcast_to(expect, cloud.irradiance.shape), rtol=1e-6)
    m = res.manifest
    assert m["frame"] == 1001 and m["time_code"] == 1001
    assert m["groups"][0]["prims"] == ["/World/Plane"] and m["groups"][0]["count"] == cloud.n_points
    assert m["groups"][0]["material"]["eta"] == pytest.approx(1.33)
    assert m["settings"]["spacing"] == 0.2 and m["settings"]["camera"] is None
    # the stats record sits beside the store and validates
    st = load_stats(tmp_path / "cloud" / "bake.stats.json")
    assert st == res.stats
    assert st["counts"]["samples"] == cloud.n_points
    assert {"sampling", "lighting", "store_write"} <= set(st["phases"])
    assert st["memory"]["cloud_bytes"] >= cloud.nbytes  # the baked cloud also holds its sort order
    assert st["disk"]["bytes_on_disk"] == m["store"]["bytes_on_disk"] > 0
    # the sidecar points at the store and names the manifest
    side = read_sidecar(tmp_path / "cloud")
    assert side["manifestId"] == m["id"] and side["frame"] == 1001.0
    assert os.path.samefile(side["stage"], stage) and side["stageAsGiven"] == stage
    assert side["groups"][0]["prims"] == ["/World/Plane"]


def test_sphere_bake_matches_the_lit_hemisphere(tmp_path):
    stage = make_sphere_stage(tmp_path / "sphere.usda", radius=1.0, camera=False, light_color=(1.0, 0.5, 0.25))
    res = pointsss.bake(stage, 1, tmp_path / "cloud", spacing=0.05)
    cloud = open_cloud(res.path).load()
    area = mesh_area(stage, "/World/Sphere")
    assert abs(float(cloud.areas.astype(np.float64).sum()) / area - 1) < 1e-4
    assert abs(cloud.n_points - area / 0.05**2) < 0.02 * cloud.n_points
    # light travels along -x: cos = n . (+x); away from the terminator E is the closed form
    eta = res.manifest["groups"][0]["material"]["eta"]
    cos = cloud.normals[:, 0].astype(np.float64)
    lit = cos > 0.2
    expect = cos[lit] * np.asarray(fresnel_transmittance(eta, cos[lit]))
    for c, colour in enumerate((1.0, 0.5, 0.25)):
        np.testing.assert_allclose(cloud.irradiance[lit, c], colour * expect, rtol=1e-3)
    assert np.all(cloud.irradiance[cos < -0.05] == 0)


def test_samples_per_mfp_sets_the_spacing(tmp_path):
    stage = make_plane_stage(tmp_path / "plane.usda", size=4.0, camera=False,
                             material_kwargs={"radius": (1.0, 0.5, 0.25), "scale": 0.4})
    res = pointsss.bake(stage, 1, tmp_path / "cloud", samples_per_mfp=2)
    s = res.manifest["settings"]
    assert s["mfp_min"] == pytest.approx(0.1, rel=1e-6)
    assert s["spacing"] == pytest.approx(0.05, rel=1e-6)
    assert abs(res.manifest["counts"]["points"] - 16 / 0.05**2) < 0.02 * 6400
    default = pointsss.bake(stage, 1, tmp_path / "default")
    assert default.manifest["settings"]["samples_per_mfp"] == pointsss.bake.DEFAULT_SAMPLES_PER_MFP
    with pytest.raises(InputError, match="not both"):
        pointsss.bake(stage, 1, tmp_path / "x", spacing=0.1, samples_per_mfp=2)
    with pytest.raises(InputError, match="would make"):
        pointsss.bake(stage, 1, tmp_path / "x", spacing=1e-5)


def test_same_seed_same_bytes_other_seed_other_samples(tmp_path):
    stage = make_two_group_stage(tmp_path / "groups.usda")
    a = pointsss.bake(stage, 1, tmp_path / "a", spacing=0.2, seed=7)
    b = pointsss.bake(stage, 1, tmp_path / "b", spacing=0.2, seed=7)
    assert a.manifest["id"] == b.manifest["id"]
    assert a.manifest["store"]["files"] == b.manifest["store"]["files"]
    for rel in a.manifest["store"]["files"]:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes()
    c = pointsss.bake(stage, 1, tmp_path / "c", spacing=0.2, seed=8)
    assert c.manifest["id"] != a.manifest["id"]
    # two scatter groups: "skin" (A and B) and C on its own
    groups = {g["name"]: g for g in a.manifest["groups"]}
    assert sorted(groups["skin"]["prims"]) == ["/World/A", "/World/B"]
    assert groups["/World/C"]["prims"] == ["/World/C"]
    cloud = open_cloud(a.path).load()
    assert np.bincount(cloud.groups).tolist() == [groups[n]["count"] for n in sorted(groups)]
    assert set(np.unique(cloud.groups[cloud.positions[:, 0] > 3.0])) == {groups["/World/C"]["id"]}


def test_camera_culls_without_moving_samples(tmp_path):
    path = tmp_path / "plane.usda"
    make_plane_stage(path, size=20.0, camera=True, material_kwargs={"scale": 0.02})  # profile radius ~0.1
    stage = Usd.Stage.Open(str(path))
    add_camera(stage, "/World/Side", position=(6.0, 0.0, 10.0))
    stage.GetRootLayer().Save()
    full = pointsss.bake(str(path), 1, tmp_path / "full", spacing=0.25, codec="lossless")
    a = pointsss.bake(str(path), 1, tmp_path / "a", spacing=0.25, codec="lossless", camera="/World/Camera",
                      resolution=(64, 48))
    b = pointsss.bake(str(path), 1, tmp_path / "b", spacing=0.25, codec="lossless", camera="/World/Side",
                      resolution=(64, 48))
    from scipy.spatial import cKDTree

    pf = open_cloud(full.path).load().positions
    tree = cKDTree(pf)
    for res in (a, b):
        p = open_cloud(res.path).load().positions
        assert 0 < len(p) < len(pf)
        # a subset at the same positions (up to the float32 rounding of each cloud's local frame)
        dist, _ = tree.query(p)
        assert dist.max() < 1e-5
        culled = res.stats["counts"]["samples_culled"]
        assert culled == len(pf) - len(p)
        assert any("outside the view" in s["reason"] and s["prim"] == "/World/Plane" for s in res.stats["skipped"])
    # the frustum (36x24 mm back at 10 units) plus the profile radius margin
    radius = pointsss.profile_from_dict(a.manifest["groups"][0]["profile"]).max_radius
    pa = open_cloud(a.path).load().positions
    assert np.abs(pa[:, 0]).max() <= 10 * 18 / 50 + radius + 0.25
    assert np.abs(pa[:, 0]).max() >= 10 * 18 / 50
    pb = open_cloud(b.path).load().positions
    assert pb[:, 0].mean() > pa[:, 0].mean() + 4


def test_bad_inputs_raise_clear_errors(tmp_path):
    with pytest.raises(NotFoundError, match="not found"):
        pointsss.bake(tmp_path / "missing.usda", 1, tmp_path / "c")
    plain = make_stage(tmp_path / "plain.usda")
    add_plane(plain, "/World/Plane", 4.0, material=add_sss_material(plain, "/World/Looks/P", "plain"))
    plain.GetRootLayer().Save()
    with pytest.raises(StageError, match="no mesh with a subsurface material bound"):
        pointsss.bake(tmp_path / "plain.usda", 1, tmp_path / "c")
    assert not (tmp_path / "c").exists()
    degenerate = make_stage(tmp_path / "degenerate.usda")
    mat = add_sss_material(degenerate, "/World/Looks/SSS")
    from scenes import add_mesh

    add_mesh(degenerate, "/World/Flat", [(0, 0, 0), (1, 0, 0), (2, 0, 0)], [3], [0, 1, 2], material=mat)
    degenerate.GetRootLayer().Save()
    with pytest.raises(StageError, match="/World/Flat .*only degenerate triangles"):
        pointsss.bake(tmp_path / "degenerate.usda", 1, tmp_path / "c")
    stage = make_plane_stage(tmp_path / "plane.usda", size=2.0, camera=False)
    with pytest.raises(InputError, match="unknown cloud codec"):
        pointsss.bake(stage, 1, tmp_path / "c", codec="png")
    with pytest.raises(InputError, match="frame must be"):
        pointsss.bake(stage, "soon", tmp_path / "c")


def test_frame_outside_the_time_range_is_held_with_a_warning(tmp_path):
    path = tmp_path / "anim.usda"
    stage = make_stage(path, start=1001, end=1010)
    mat = add_sss_material(stage, "/World/Looks/SSS")
    mesh = add_plane(stage, "/World/Plane", 2.0, material=mat)
    from pxr import UsdGeom

    from scenes import add_distant_light

    op = UsdGeom.Xformable(mesh).AddTranslateOp()
    op.Set((0.0, 0.0, 0.0), 1001)
    op.Set((0.0, 0.0, 5.0), 1010)
    add_distant_light(stage)
    stage.GetRootLayer().Save()
    res = pointsss.bake(str(path), 1200, tmp_path / "late", spacing=0.2)
    assert any("outside the stage's time range 1001-1010" in w for w in res.warnings)
    assert res.stats["settings"]["warnings"] == res.warnings
    z = open_cloud(res.path).load().positions[:, 2]
    assert np.allclose(z, 5.0)  # held at the last sample
    mid = pointsss.bake(str(path), 1005.5, tmp_path / "mid", spacing=0.2)
    assert mid.warnings == []
    assert np.allclose(open_cloud(mid.path).load().positions[:, 2], 2.5)
    assert json.loads((tmp_path / "mid" / "manifest.json").read_text())["time_code"] == 1005.5


def test_occluder_casts_its_shadow_into_the_cloud(tmp_path):
    from scenes import make_occluded_plane_stage

    stage = make_occluded_plane_stage(tmp_path / "occluded.usda", size=10.0, box_size=2.0, box_height=2.0,
                                      camera=False)
    res = pointsss.bake(stage, 1, tmp_path / "cloud", spacing=0.1)
    cloud = open_cloud(res.path).load()
    assert res.manifest["groups"][0]["prims"] == ["/World/Plane"]  # the box occludes, it is not baked
    assert any(s["prim"] == "/World/Occluder" and "occluder" in s["reason"] for s in res.stats["skipped"])
    p = cloud.positions
    under = np.all(np.abs(p[:, :2]) < 0.95, axis=1)
    clear = np.any(np.abs(p[:, :2]) > 1.05, axis=1)
    eta = res.manifest["groups"][0]["material"]["eta"]
    assert np.all(cloud.irradiance[under] == 0)
    np.testing.assert_allclose(cloud.irradiance[clear], float(fresnel_transmittance(eta, 1.0)), rtol=1e-3)
    # the shadow's area is the box's footprint
    dark = float(cloud.areas[np.all(cloud.irradiance == 0, axis=1)].astype(np.float64).sum())
    assert abs(dark - 4.0) < 0.25


def test_a_failed_bake_leaves_no_cloud_and_keeps_the_old_one(tmp_path, monkeypatch):
    import pointsss.usd_out.sidecar as sidecar

    stage = make_plane_stage(tmp_path / "plane.usda", size=2.0, camera=False)
    old = pointsss.bake(stage, 1, tmp_path / "cloud", spacing=0.2)

    def broken(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(sidecar, "write_sidecar", broken)
    with pytest.raises(OSError):
        pointsss.bake(stage, 1, tmp_path / "new", spacing=0.2)
    with pytest.raises(OSError):
        pointsss.bake(stage, 1, tmp_path / "cloud", spacing=0.1)
    assert not (tmp_path / "new").exists()
    assert open_cloud(tmp_path / "cloud").manifest["id"] == old.manifest["id"]
    assert load_stats(tmp_path / "cloud" / "bake.stats.json") == old.stats
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cloud", "plane.usda"]


def test_baked_plane_gives_the_closed_form_exitance(tmp_path):
    """Bake (default density: one sample per mfp) -> store -> core: M = E * total reflectance away from the
    edges, within the disk method's error at this density; the quantized store changes M by < 0.1 %."""
    from pointsss import Integrator

    stage = make_plane_stage(tmp_path / "plane.usda", size=4.0, camera=False,
                             material_kwargs={"radius": (1.0, 1.0, 1.0), "scale": 0.05})
    out = {}
    for codec in ("quantized", "lossless"):
        res = pointsss.bake(stage, 1, tmp_path / codec, codec=codec)
        assert res.manifest["settings"]["spacing"] == pytest.approx(0.05)
        cloud = open_cloud(res.path).load()
        profile = pointsss.profile_from_dict(res.manifest["groups"][0]["profile"])
        radius = float(profile.max_radius)
        assert radius < 1.5
        inner = np.all(np.abs(cloud.positions[:, :2]) < 2.0 - radius, axis=1)
        q, n, e = cloud.positions[inner][::7], cloud.normals[inner][::7], cloud.irradiance[inner][::7]
        out[codec] = (Integrator(cloud, profile).exitance(q, n, e), e * profile.total_reflectance())
    m, expect = out["quantized"]
    assert len(m) > 50
    rel = m / expect - 1
    assert np.sqrt(np.mean(rel**2)) < 0.02 and np.abs(rel).max() < 0.03
    m_lossless, _ = out["lossless"]
    assert np.abs(m / m_lossless - 1).max() < 1e-3
