"""The bake models only what the shot needs: per-group density, the camera cap, refinement by need."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scenes import (add_camera, add_distant_light, add_mesh, add_plane, add_sphere, add_sss_material,
                    bind_material, box_arrays, make_plane_stage, make_stage, sphere_arrays)

import pointsss
from pointsss.bake.density import (CAMERA_CAP_PIXELS, EDGES_PER_SPACING, FACET_PIXELS, OCCLUDER_MAX_LEVEL,
                                   SSS_MAX_LEVEL, SSS_MIN_LEVEL)
from pointsss.cloud.store import open_cloud
from pointsss.errors import InputError
from pointsss.scene import load_scene, open_stage
from pointsss.scene import subdiv as sd

# standard_surface subsurface_radius (1, 0.5, 0.25) x scale: the shortest mfp is 0.25 x scale
SHORTEST = 0.25


def _by_name(manifest: dict) -> dict[str, dict]:
    return {g["name"]: g for g in manifest["groups"]}


def _two_material_stage(path, *, scale_a: float, scale_b: float, size: float = 2.0) -> str:
    stage = make_stage(path)
    a = add_sss_material(stage, "/World/Looks/A", scale=scale_a)
    b = add_sss_material(stage, "/World/Looks/B", scale=scale_b)
    add_plane(stage, "/World/A", size, 2, center=(-2.0, 0.0, 0.0), material=a)
    add_plane(stage, "/World/B", size, 2, center=(2.0, 0.0, 0.0), material=b)
    add_distant_light(stage, "/World/Sun")
    add_camera(stage, "/World/Camera", position=(0.0, 0.0, 10.0))
    stage.GetRootLayer().Save()
    return str(path)


def test_each_group_takes_its_own_materials_spacing(tmp_path):
    stage = _two_material_stage(tmp_path / "two.usda", scale_a=0.2, scale_b=0.8)
    res = pointsss.bake(stage, 1, tmp_path / "cloud", cull=False, camera_cap=False)
    groups = _by_name(res.manifest)
    a, b = groups["/World/A"], groups["/World/B"]
    assert a["density"]["from"] == b["density"]["from"] == "material"
    assert a["density"]["spacing"] == pytest.approx(SHORTEST * 0.2, rel=1e-6)
    assert b["density"]["spacing"] == pytest.approx(SHORTEST * 0.8, rel=1e-6)
    # samples follow each group's own density: area / spacing^2 (4 square units each)
    for g in (a, b):
        assert g["count"] == pytest.approx(4.0 / g["density"]["spacing"] ** 2, rel=0.02)
    assert a["count"] > 10 * b["count"]
    s = res.manifest["settings"]
    assert s["spacing"] == pytest.approx(a["density"]["spacing"]) and s["mfp_min"] == pytest.approx(0.05)
    # samples per mfp scales each group's spacing; a user spacing is the same for every group
    k2 = _by_name(pointsss.bake(stage, 1, tmp_path / "k2", samples_per_mfp=2, cull=False,
                                camera_cap=False).manifest)
    assert k2["/World/B"]["density"]["spacing"] == pytest.approx(SHORTEST * 0.8 / 2, rel=1e-6)
    user = _by_name(pointsss.bake(stage, 1, tmp_path / "user", spacing=0.1, cull=False).manifest)
    assert {g["density"]["from"] for g in user.values()} == {"user"}
    assert {g["density"]["spacing"] for g in user.values()} == {0.1}


def test_groups_of_different_densities_evaluate_each_against_its_own_cloud(tmp_path):
    """Two groups meet along x = 0 at densities 4x apart: each renders as it does baked alone at its own spacing,
    because the k-NN disk and the sum of a shading point look at its own group only."""
    from pointsss.evaluate import evaluate_tile
    from pointsss.stats.images import read_exr_channels

    stage = make_stage(tmp_path / "seam.usda")
    a = add_sss_material(stage, "/World/Looks/A", scale=0.1)
    b = add_sss_material(stage, "/World/Looks/B", scale=0.4)
    add_plane(stage, "/World/A", (3.0, 3.0), 6, center=(-1.5, 0.0, 0.0), material=a)
    add_plane(stage, "/World/B", (3.0, 3.0), 6, center=(1.5, 0.0, 0.0), material=b)
    add_distant_light(stage, "/World/Sun", direction=(0.3, 0.0, -1.0))
    add_camera(stage, "/World/Camera", position=(0.0, 0.0, 8.0))
    stage.GetRootLayer().Save()
    path = str(tmp_path / "seam.usda")

    def render(name, **kw):
        res = pointsss.bake(path, 1, tmp_path / name, camera="/World/Camera", resolution=(48, 24), codec="lossless",
                            **kw)
        exr = tmp_path / f"{name}.exr"
        # a tight traversal, so that the tree's own approximation (its nodes differ between the bakes) is not measured
        evaluate_tile(path, 1, res.path, 0, (1, 1), exr, camera="/World/Camera", resolution=(48, 24),
                      max_solid_angle=0.002)
        return res, read_exr_channels(exr, ("R", "G", "B", "A"))[0][..., :3]

    mixed, img = render("mixed", camera_cap=False)
    groups = _by_name(mixed.manifest)
    s_a, s_b = groups["/World/A"]["density"]["spacing"], groups["/World/B"]["density"]["spacing"]
    assert s_b == pytest.approx(4 * s_a)
    _, alone_a = render("alone_a", spacing=s_a)
    _, alone_b = render("alone_b", spacing=s_b)
    # columns 0-23 see A (x < 0), 24-47 see B
    np.testing.assert_allclose(img[:, :23], alone_a[:, :23], rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(img[:, 25:], alone_b[:, 25:], rtol=1e-3, atol=1e-6)
    assert float(np.median(img[:, 25:])) > 0 and float(np.median(img[:, :23])) > 0


def _camera_numbers(distance: float, resolution: int, focal: float = 50.0, aperture: float = 36.0) -> float:
    """A pixel's footprint at ``distance`` for add_camera's square-conformed aperture."""
    return distance * aperture / resolution / focal


def test_the_camera_caps_a_density_finer_than_half_a_pixel_and_says_so(tmp_path):
    stage = make_plane_stage(tmp_path / "plane.usda", size=4.0, material_kwargs={"scale": 0.02})
    res = pointsss.bake(stage, 1, tmp_path / "cloud", camera="/World/Camera", resolution=(64, 64))
    (g,) = res.manifest["groups"]
    d = g["density"]
    footprint = _camera_numbers(10.0, 64)
    assert d["from"] == "camera"
    assert d["camera"]["path"] == "/World/Camera" and d["camera"]["resolution"] == [64, 64]
    assert d["camera"]["distance"] == pytest.approx(10.0)
    assert d["camera"]["pixel_footprint"] == pytest.approx(footprint, rel=1e-9)
    assert d["camera"]["pixels"] == CAMERA_CAP_PIXELS
    assert d["spacing"] == pytest.approx(CAMERA_CAP_PIXELS * footprint, rel=1e-9)
    assert d["material_spacing"] == pytest.approx(SHORTEST * 0.02)
    assert d["samples_per_mfp"] == pytest.approx(d["mfp_min"] / d["spacing"])
    assert res.manifest["settings"]["spacing_from"] == ["camera"]
    # the cloud is about the pixel count over (0.5 px)^2, not the material's 6400 per square unit
    assert res.manifest["counts"]["samples_drawn"] == pytest.approx(16.0 / d["spacing"] ** 2, rel=0.02)
    # off: the material's density; a coarser material is never made finer by the camera
    off = pointsss.bake(stage, 1, tmp_path / "off", camera="/World/Camera", resolution=(64, 64), camera_cap=False)
    assert off.manifest["groups"][0]["density"]["spacing"] == pytest.approx(SHORTEST * 0.02)
    coarse = make_plane_stage(tmp_path / "coarse.usda", size=4.0, material_kwargs={"scale": 1.0})
    c = pointsss.bake(coarse, 1, tmp_path / "c", camera="/World/Camera", resolution=(64, 64)).manifest["groups"][0]["density"]
    assert c["from"] == "material" and c["spacing"] == pytest.approx(SHORTEST)
    assert c["camera"]["spacing"] < c["spacing"]


def test_the_camera_cap_keeps_the_lit_planes_radiance(tmp_path):
    """A uniformly lit plane: radiance at the capped density equals the material density's (and the closed form)."""
    from pointsss.evaluate import evaluate_tile
    from pointsss.stats.images import read_exr_channels

    stage = make_plane_stage(tmp_path / "plane.usda", size=8.0, material_kwargs={"radius": (1, 1, 1), "scale": 0.02})
    out = {}
    for cap in (True, False):
        res = pointsss.bake(stage, 1, tmp_path / f"cloud{cap}", camera="/World/Camera", resolution=(48, 48), camera_cap=cap)
        exr = tmp_path / f"tile{cap}.exr"
        evaluate_tile(stage, 1, res.path, 0, (1, 1), exr, camera="/World/Camera", resolution=(48, 48))
        rgba, _ = read_exr_channels(exr, ("R", "G", "B", "A"))
        out[cap] = (res, rgba[..., :3].reshape(-1, 3))
    capped, full = out[True], out[False]
    assert capped[0].manifest["groups"][0]["density"]["from"] == "camera"
    assert capped[0].manifest["counts"]["points"] < full[0].manifest["counts"]["points"] / 4
    # the plane fills the view: every pixel is the same lit level, to well within 1 %
    ratio = capped[1].mean(axis=0) / full[1].mean(axis=0)
    np.testing.assert_allclose(ratio, 1.0, atol=0.01)
    assert float(np.percentile(np.abs(capped[1] / full[1].mean(axis=0) - 1.0), 99)) < 0.03


def test_a_shot_refused_at_the_materials_density_bakes_a_bounded_cloud_under_its_camera(tmp_path):
    """A shader ball, mfp 0.325 mm, 320x320: 3.6e9 samples at the material's density; capped, about the image's size."""
    stage = make_stage(tmp_path / "ball.usda", meters_per_unit=1.0)
    mat = add_sss_material(stage, "/World/Looks/Skin", "pxr", radius=(1.0, 1.0, 1.0), scale=0.325)
    add_sphere(stage, "/World/Ball", 5.5, n_lat=48, n_lon=96, material=mat)
    add_distant_light(stage, "/World/Sun", direction=(-1.0, 0.0, -1.0))
    add_camera(stage, "/World/Camera", position=(0.0, 0.0, 40.0))
    stage.GetRootLayer().Save()
    path = str(tmp_path / "ball.usda")
    with pytest.raises(InputError, match=r"~3\.\d+e\+09 samples .*--spacing") as info:
        pointsss.bake(path, 1, tmp_path / "full", camera="/World/Camera", resolution=(320, 320), camera_cap=False)
    assert "a camera" in str(info.value)
    res = pointsss.bake(path, 1, tmp_path / "cloud", camera="/World/Camera", resolution=(320, 320))
    (g,) = res.manifest["groups"]
    assert g["density"]["from"] == "camera"
    assert g["density"]["camera"]["distance"] == pytest.approx(40.0 - 5.5, rel=1e-3)
    n = res.manifest["counts"]["points"]
    assert 0 < n < 8 * 320 * 320


def _occluded_stage(path, *, cage_lat: int, camera_z: float = 10.0) -> str:
    """An SSS plane (no subdivision) under a Catmull-Clark sphere cage that only occludes, a sun from +Z."""
    stage = make_stage(path)
    mat = add_sss_material(stage, "/World/Looks/SSS", scale=0.2)
    plain = add_sss_material(stage, "/World/Looks/Plain", "plain")
    add_plane(stage, "/World/Plane", 4.0, 1, material=mat)
    pts, counts, idx = sphere_arrays(0.6, (0.0, 0.0, 1.5), cage_lat, 2 * cage_lat)
    ball = add_mesh(stage, "/World/Ball", pts, counts, idx, subdivision_scheme=None)
    bind_material(ball.GetPrim(), plain)
    add_distant_light(stage, "/World/Sun", direction=(0.0, 0.0, -1.0))
    add_camera(stage, "/World/Camera", position=(0.0, 0.0, camera_z))
    stage.GetRootLayer().Save()
    return str(path)


def _cage_of(stage_path: str, prim: str):
    scene = load_scene(open_stage(stage_path), 1, subdiv_level=0, cage_stats=True)
    (m,) = [m for m in scene.meshes if m.prim_path == prim]
    return m.info["cage"]


def test_an_occluder_is_refined_only_as_far_as_its_facet_error_needs(tmp_path):
    stage = _occluded_stage(tmp_path / "occ.usda", cage_lat=32)
    res = pointsss.bake(stage, 1, tmp_path / "cloud", spacing=0.05, camera="/World/Camera", resolution=(160, 160))
    levels = res.manifest["settings"]["scene"]["subdiv_levels"]
    cage = _cage_of(stage, "/World/Ball")
    footprint = _camera_numbers(10.0 - 2.1, 160)
    tolerance = min(0.05, FACET_PIXELS * footprint)
    expect = sd.level_for_facet_error(cage["limit_distance"], tolerance, max_level=OCCLUDER_MAX_LEVEL)
    assert levels == {"/World/Ball": expect}
    assert expect < OCCLUDER_MAX_LEVEL  # a dense cage seen from 8 units needs less than the old default
    assert sd.facet_error(cage["limit_distance"], expect) <= tolerance
    assert res.manifest["settings"]["refinement"]["occluders"] == {str(expect): 1}
    # the evaluation reads the same surfaces: the level map travels in the manifest
    again = load_scene(open_stage(stage), 1, **{k: v for k, v in res.manifest["settings"]["scene"].items()
                                               if k != "purposes"})
    (ball,) = [m for m in again.meshes if m.prim_path == "/World/Ball"]
    assert ball.info["subdiv_level"] == expect
    # closer to the camera, or a coarse cage: more levels
    near = _occluded_stage(tmp_path / "near.usda", cage_lat=32, camera_z=2.6)
    near_level = pointsss.bake(near, 1, tmp_path / "near", spacing=0.05, camera="/World/Camera", resolution=(160, 160),
                               cull=False).manifest["settings"]["scene"]["subdiv_levels"]["/World/Ball"]
    assert near_level > expect


def test_the_occluders_shadow_on_the_cloud_matches_the_fully_refined_one(tmp_path):
    """Irradiance of the plane's samples (same samples: same seed and spacing) under the planned level against
    level 3 (the old default): differences only along the shadow's edge, at most the facet error wide."""
    stage = _occluded_stage(tmp_path / "occ.usda", cage_lat=12)
    planned = pointsss.bake(stage, 1, tmp_path / "planned", spacing=0.02, camera="/World/Camera", resolution=(160, 160), cull=False)
    level = planned.manifest["settings"]["scene"]["subdiv_levels"]["/World/Ball"]
    assert level < 3
    full = pointsss.bake(stage, 1, tmp_path / "full", spacing=0.02, subdiv_level=3, cull=False)
    a, b = open_cloud(planned.path).load(), open_cloud(full.path).load()
    order_a, order_b = np.lexsort(a.positions.T), np.lexsort(b.positions.T)
    np.testing.assert_allclose(a.positions[order_a], b.positions[order_b], atol=1e-5)
    ea, eb = a.irradiance[order_a, 1].astype(np.float64), b.irradiance[order_b, 1].astype(np.float64)
    lit = float(np.max(eb))
    differ = np.abs(ea - eb) > 0.5 * lit
    err = sd.facet_error(_cage_of(stage, "/World/Ball")["limit_distance"], level)
    # the shadow's radius is ~0.56: a ring of the facet error's width (plus a sample spacing) holds every change
    ring = 2 * math.pi * 0.56 * (2 * err + 0.02) / 0.02**2
    assert differ.sum() <= ring
    assert float(np.mean(np.abs(ea - eb))) / lit < 0.005
    shadow_a, shadow_b = (ea < 0.5 * lit).sum(), (eb < 0.5 * lit).sum()
    assert shadow_a == pytest.approx(shadow_b, rel=0.05)


def _subdiv_cube(path, *, scale: float) -> str:
    stage = make_stage(path)
    mat = add_sss_material(stage, "/World/Looks/SSS", scale=scale)
    pts, counts, idx = box_arrays(2.0)
    add_mesh(stage, "/World/Cube", pts, counts, idx, subdivision_scheme=None, material=mat)
    add_distant_light(stage, "/World/Sun")
    stage.GetRootLayer().Save()
    return str(path)


@pytest.mark.parametrize("k", [0.5, 1.0, 4.0])
def test_an_sss_mesh_is_refined_as_far_as_its_spacing_needs_with_samples_per_mfp(tmp_path, k):
    stage = _subdiv_cube(tmp_path / "cube.usda", scale=1.0)
    res = pointsss.bake(stage, 1, tmp_path / "cloud", samples_per_mfp=k)
    spacing = res.manifest["groups"][0]["density"]["spacing"]
    assert spacing == pytest.approx(SHORTEST / k)
    expect = sd.level_for_edge(2.0, spacing, edges_per_spacing=EDGES_PER_SPACING, min_level=SSS_MIN_LEVEL,
                               max_level=SSS_MAX_LEVEL)
    assert expect == {0.5: 1, 1.0: 2, 4.0: 4}[k]
    assert res.manifest["settings"]["scene"]["subdiv_levels"] == {"/World/Cube": expect}
    assert res.manifest["settings"]["refinement"]["sss"] == {str(expect): 1}
    # the refined edges are within EDGES_PER_SPACING spacings, and not much shorter than the spacing
    edge = 2.0 / 2**expect
    assert edge <= EDGES_PER_SPACING * spacing and (expect == SSS_MIN_LEVEL or edge > spacing)


def test_instances_of_one_prototype_share_the_finest_level_any_of_them_needs(tmp_path):
    """A PointInstancer's prototype is refined once: at the level of its nearest instance."""
    from pxr import Gf, Sdf, UsdGeom, Vt

    stage = make_stage(tmp_path / "inst.usda")
    plain = add_sss_material(stage, "/World/Looks/Plain", "plain")
    sss = add_sss_material(stage, "/World/Looks/SSS", scale=0.2)
    add_plane(stage, "/World/Floor", 40.0, 1, material=sss)
    inst = UsdGeom.PointInstancer.Define(stage, "/World/Rocks")
    pts, counts, idx = sphere_arrays(0.5, (0.0, 0.0, 0.0), 24, 48)
    proto = add_mesh(stage, "/World/Rocks/Protos/Rock", pts, counts, idx, subdivision_scheme=None)
    bind_material(proto.GetPrim(), plain)
    inst.CreatePrototypesRel().SetTargets([Sdf.Path("/World/Rocks/Protos/Rock")])
    inst.CreateProtoIndicesAttr(Vt.IntArray([0, 0]))
    inst.CreatePositionsAttr(Vt.Vec3fArray([Gf.Vec3f(0, 0, 1), Gf.Vec3f(0, 0, 8.5)]))
    add_distant_light(stage, "/World/Sun")
    add_camera(stage, "/World/Camera", position=(0.0, 0.0, 10.0))
    stage.GetRootLayer().Save()
    res = pointsss.bake(str(tmp_path / "inst.usda"), 1, tmp_path / "cloud", camera="/World/Camera", resolution=(200, 200))
    levels = res.manifest["settings"]["scene"]["subdiv_levels"]
    assert list(levels) == ["/World/Rocks/Protos/Rock"]
    counts = res.manifest["settings"]["refinement"]["occluders"]
    assert sum(counts.values()) == 2 and len(counts) == 2  # the far instance needs fewer levels
    assert levels["/World/Rocks/Protos/Rock"] == max(int(k) for k in counts)


def test_bad_density_inputs_are_named(tmp_path):
    stage = make_plane_stage(tmp_path / "plane.usda", size=2.0, camera=False)
    with pytest.raises(InputError, match="not both"):
        pointsss.bake(stage, 1, tmp_path / "a", spacing=0.1, samples_per_mfp=2)
    with pytest.raises(InputError, match="spacing"):
        pointsss.bake(stage, 1, tmp_path / "b", spacing=-1.0)
    with pytest.raises(InputError, match="samples per mean free path"):
        pointsss.bake(stage, 1, tmp_path / "c", samples_per_mfp=float("nan"))
    with pytest.raises(InputError, match="subdivision level"):
        load_scene(open_stage(stage), 1, subdiv_levels={"/World/Plane": 99})


def test_the_cli_turns_the_camera_cap_off(tmp_path):
    from pointsss.cli.main import main

    stage = make_plane_stage(tmp_path / "plane.usda", size=2.0, material_kwargs={"scale": 0.02})
    common = ["bake", stage, "--frame", "1", "--camera", "/World/Camera", "--resolution", "32x32", "--quiet"]
    assert main(common + ["--out", str(tmp_path / "capped")]) == 0
    assert main(common + ["--out", str(tmp_path / "full"), "--no-camera-cap"]) == 0
    capped = open_cloud(tmp_path / "capped").manifest["groups"][0]["density"]
    full = open_cloud(tmp_path / "full").manifest["groups"][0]["density"]
    assert capped["from"] == "camera" and full["from"] == "material"
    assert full["spacing"] == pytest.approx(SHORTEST * 0.02)
    assert capped["spacing"] > full["spacing"]


def test_a_named_camera_that_does_not_exist_is_refused_with_or_without_culling(tmp_path):
    """A camera the user names is checked before any work (pointsss.validate), culling or
    not: a typo is an error naming it, never a bake that silently lost its density cap."""
    from pointsss.errors import NotFoundError

    stage = make_plane_stage(tmp_path / "plane.usda", size=2.0, material_kwargs={"scale": 0.02})
    for cull, out in ((False, "uncapped"), (True, "culled")):
        with pytest.raises(NotFoundError, match="NoSuchCamera"):
            pointsss.bake(stage, 1, tmp_path / out, cull=cull, camera="/World/NoSuchCamera", resolution=(32, 32))
        assert not (tmp_path / out).exists()
