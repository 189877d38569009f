"""MaterialX documents, node-definition defaults, real material values (zero
radius, albedo 1, wide mfp ratios) and material bindings the way USD resolves
them (strength, collections, purposes, GeomSubsets)."""

from __future__ import annotations

import os

import MaterialX as mx
import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom, UsdShade, Vt

import pointsss
import scenes
from test_core_integrator import jittered_plane
from pointsss import Burley, Dipole, Integrator, PointCloud, brute_force_exitance
from pointsss.cloud.manifest import stage_hash
from pointsss.cloud.store import open_cloud
from pointsss.errors import InputError, StageError
from pointsss.scene import load_scene, open_stage
from pointsss.scene.materials import read_sss_material

UP = (0.0, 0.0, 1.0)


# ---------------------------------------------------------------------------
# procedural MaterialX documents


def write_skin_mtlx(path, *, radius=(1.0, 0.0, 0.068), color=(1.0, 0.6, 0.4), scale=0.2, ior=None):
    """A standard_surface material M_skin (subsurface 1, the given colour and
    radius) whose subsurface_color is wired to a node graph with an image node,
    and an open_pbr_surface material M_wax (subsurface_weight 0.5 only),
    written with MaterialX's Python API."""
    doc = mx.createDocument()
    graph = doc.addNodeGraph("NG_skin")
    img = graph.addNode("image", "albedo_map", "color3")
    img.setInputValue("file", "textures/skin_albedo.<UDIM>.exr", "filename")
    out = graph.addOutput("out", "color3")
    out.setConnectedNode(img)
    skin = doc.addNode("standard_surface", "SR_skin", "surfaceshader")
    skin.setInputValue("subsurface", 1.0)
    sc = skin.addInput("subsurface_color", "color3")
    sc.setValue(mx.Color3(*color))
    sc.setNodeGraphString("NG_skin")
    sc.setOutputString("out")
    skin.setInputValue("subsurface_radius", mx.Color3(*radius))
    skin.setInputValue("subsurface_scale", float(scale))
    if ior is not None:
        skin.setInputValue("specular_IOR", float(ior))
    m = doc.addMaterialNode("M_skin", skin)
    assert m is not None
    wax = doc.addNode("open_pbr_surface", "SR_wax", "surfaceshader")
    wax.setInputValue("subsurface_weight", 0.5)
    doc.addMaterialNode("M_wax", wax)
    mx.writeToXmlFile(doc, str(path))
    write_udim_tile(os.path.join(os.path.dirname(str(path)), "textures", "skin_albedo.1001.exr"), color)
    return str(path)


def write_udim_tile(path, color, size=8):
    """A constant-colour UDIM tile, written with OpenImageIO."""
    import OpenImageIO as oiio

    os.makedirs(os.path.dirname(path), exist_ok=True)
    buf = oiio.ImageBuf(oiio.ImageSpec(size, size, 3, oiio.FLOAT))
    oiio.ImageBufAlgo.fill(buf, [float(c) for c in color])
    assert buf.write(path), oiio.geterror()


def write_plain_mtlx(path):
    """A document with one standard_surface material without subsurface, as XML text."""
    path.write_text('<?xml version="1.0"?>\n<materialx version="1.39">\n'
                    '  <standard_surface name="SR_plain" type="surfaceshader">\n'
                    '    <input name="base_color" type="color3" value="0.2, 0.2, 0.2" />\n'
                    '  </standard_surface>\n'
                    '  <surfacematerial name="M_plain" type="material">\n'
                    '    <input name="surfaceshader" type="surfaceshader" nodename="SR_plain" />\n'
                    '  </surfacematerial>\n</materialx>\n')
    return str(path)


def mtlx_shot(tmp_path, **skin_kw):
    """looks/skin.mtlx referenced at /World/Looks, looks/plain.mtlx as a
    sublayer, and a payload of skin.mtlx at /World/Payloaded; three planes
    bound to M_skin, M_wax (through the reference) and M_plain (sublayer)."""
    (tmp_path / "looks").mkdir()
    write_skin_mtlx(tmp_path / "looks" / "skin.mtlx", **skin_kw)
    write_plain_mtlx(tmp_path / "looks" / "plain.mtlx")
    stage = scenes.make_stage(tmp_path / "shot.usda")
    stage.GetRootLayer().subLayerPaths.append("./looks/plain.mtlx")
    stage.DefinePrim("/World/Looks").GetReferences().AddReference("./looks/skin.mtlx", "/MaterialX")
    stage.DefinePrim("/World/Payloaded").GetPayloads().AddPayload("./looks/skin.mtlx")
    for name, x in (("Skin", -6.0), ("Wax", 0.0), ("Plain", 6.0)):
        plane = scenes.add_plane(stage, f"/World/{name}", 4.0, 2, center=(x, 0, 0))
        UsdShade.MaterialBindingAPI.Apply(plane.GetPrim())
    rel = {"Skin": "/World/Looks/Materials/M_skin", "Wax": "/World/Payloaded/Materials/M_wax",
           "Plain": "/MaterialX/Materials/M_plain"}
    for name, target in rel.items():
        stage.GetPrimAtPath(f"/World/{name}").CreateRelationship("material:binding").SetTargets([target])
    scenes.add_distant_light(stage, "/World/Sun")
    stage.GetRootLayer().Save()
    return str(tmp_path / "shot.usda")


def _file_states(root):
    return {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(root.rglob("*")) if p.is_file()}


def test_mtlx_sublayer_reference_and_payload_compose_and_bake(tmp_path):
    shot = mtlx_shot(tmp_path)
    before = _file_states(tmp_path)
    stage = open_stage(shot)
    # usdMtlx's layout: materials, their shader (info:id = the nodedef), node graphs with the image node
    sr = UsdShade.Shader(stage.GetPrimAtPath("/World/Looks/Materials/M_skin/SR_skin"))
    assert sr.GetShaderId() == "ND_standard_surface_surfaceshader"
    assert sr.GetInput("subsurface_radius").GetTypeName() == Sdf.ValueTypeNames.Color3f
    img = UsdShade.Shader(stage.GetPrimAtPath("/World/Looks/NodeGraphs/NG_skin/albedo_map"))
    assert img.GetShaderId() == "ND_image_color3"
    file_value = img.GetInput("file").Get()
    assert file_value.path == os.path.join(str(tmp_path / "looks"), "textures", "skin_albedo.<UDIM>.exr")
    src = sr.GetInput("subsurface_color").GetConnectedSources()[0][0]
    assert src.source.GetPath() == Sdf.Path("/World/Looks/Materials/M_skin/NG_skin")
    assert UsdShade.Material(stage.GetPrimAtPath("/MaterialX/Materials/M_plain"))  # the sublayer's

    res = pointsss.bake(shot, 1, tmp_path / "cloud", spacing=0.1)
    groups = {g["name"]: g for g in res.manifest["groups"]}
    assert set(groups) == {"/World/Skin", "/World/Wax"}  # M_plain has no subsurface: an occluder
    skin = groups["/World/Skin"]["material"]
    assert skin["source"] == "standard_surface"
    np.testing.assert_allclose(skin["mfp"], [0.2, 0.0, 0.2 * 0.068], rtol=1e-6)
    np.testing.assert_allclose(skin["albedo"], [0.999, 0.6, 0.4], rtol=1e-6)  # red 1.0, clamped
    assert skin["eta"] == pytest.approx(1.5)  # specular_IOR unauthored: the nodedef's default
    report = skin["extra"]["read_report"]
    assert len(report) == 1 and report[0].startswith("subsurface_color: read from texture")
    assert "skin_albedo.<UDIM>.exr" in report[0]
    assert skin["textures"]["subsurface_color"]["node_id"] == "ND_image_color3"
    wax = groups["/World/Wax"]["material"]
    assert wax["source"] == "openpbr" and wax["weight"] == pytest.approx(0.5)
    np.testing.assert_allclose(wax["albedo"], [0.8] * 3, rtol=1e-6)  # nodedef defaults
    np.testing.assert_allclose(wax["mfp"], [1.0, 0.5, 0.25], rtol=1e-6)
    # the stage hash follows the files (the .mtlx included), and a second open agrees with the bake
    layers = {os.path.basename(e["identifier"]) for e in res.manifest["stage"]["layers"]}
    assert {"shot.usda", "skin.mtlx", "plain.mtlx"} <= layers
    assert stage_hash(open_stage(shot)) == res.manifest["stage"]["hash"]
    # nothing written next to the inputs, nothing changed in them
    assert _file_states(tmp_path / "looks") == {p: v for p, v in before.items() if "looks" in p.parts}
    assert (tmp_path / "shot.usda").read_bytes() == before[tmp_path / "shot.usda"][0]
    assert (tmp_path / "shot.usda").stat().st_mtime_ns == before[tmp_path / "shot.usda"][1]


def test_mtlx_edit_changes_the_stage_hash(tmp_path):
    shot = mtlx_shot(tmp_path)
    h0 = stage_hash(open_stage(shot))
    write_skin_mtlx(tmp_path / "looks" / "skin.mtlx", radius=(2.0, 0.0, 0.1))
    stage = open_stage(shot)
    assert stage_hash(stage) != h0
    m = read_sss_material(UsdShade.Material(stage.GetPrimAtPath("/World/Looks/Materials/M_skin")), 1, 1.0)
    np.testing.assert_allclose(m.mfp, [0.4, 0.0, 0.02], rtol=1e-6)


def test_mtlx_reached_through_a_referenced_usd_layer(tmp_path):
    """A shot that references an asset layer, which references the .mtlx: both are stood in for."""
    (tmp_path / "asset" / "looks").mkdir(parents=True)
    write_skin_mtlx(tmp_path / "asset" / "looks" / "skin.mtlx")
    asset = scenes.make_stage(tmp_path / "asset" / "asset.usda")
    asset.DefinePrim("/World/Looks").GetReferences().AddReference("./looks/skin.mtlx")
    plane = scenes.add_plane(asset, "/World/Geo", 2.0)
    UsdShade.MaterialBindingAPI.Apply(plane.GetPrim()).Bind(
        UsdShade.Material(asset.GetPrimAtPath("/World/Looks")))  # target only; resolved after composition
    plane.GetPrim().GetRelationship("material:binding").SetTargets(["/World/Looks/Materials/M_skin"])
    asset.GetRootLayer().Save()
    shot = scenes.make_stage(tmp_path / "shot.usda")
    shot.GetPrimAtPath("/World").GetReferences().AddReference("./asset/asset.usda")
    shot.GetRootLayer().Save()
    scene = load_scene(open_stage(str(tmp_path / "shot.usda")), 1)
    assert [m.prim_path for m in scene.sss_meshes] == ["/World/Geo"]
    assert scene.stage_path == str(tmp_path / "shot.usda")


def test_mtlx_in_a_variant_selected_after_opening(tmp_path):
    """A .mtlx named only inside a variant that is not selected when the stage opens:
    the built layer is kept for when a variant override selects it."""
    import gc

    write_skin_mtlx(tmp_path / "skin.mtlx")
    stage = scenes.make_stage(tmp_path / "shot.usda")
    looks = stage.DefinePrim("/World/Looks")
    vset = looks.GetVariantSets().AddVariantSet("look")
    vset.AddVariant("none")
    vset.AddVariant("skin")
    vset.SetVariantSelection("skin")
    with vset.GetVariantEditContext():
        looks.GetReferences().AddReference("./skin.mtlx", "/MaterialX")
    vset.SetVariantSelection("none")
    plane = scenes.add_plane(stage, "/World/Geo", 2.0)
    UsdShade.MaterialBindingAPI.Apply(plane.GetPrim())
    plane.GetPrim().CreateRelationship("material:binding").SetTargets(["/World/Looks/Materials/M_skin"])
    stage.GetRootLayer().Save()
    opened = open_stage(str(tmp_path / "shot.usda"))
    gc.collect()
    assert load_scene(opened, 1).sss_meshes == []
    from pointsss.scene import apply_variants

    apply_variants(opened, {"look": "skin"})
    assert [m.prim_path for m in load_scene(opened, 1).sss_meshes] == ["/World/Geo"]


def test_unreadable_mtlx_names_the_file_and_materialx_message(tmp_path):
    (tmp_path / "bad.mtlx").write_text('<?xml version="1.0"?>\n<materialx version="1.39">\n  <nodegraph name="x"\n')
    stage = scenes.make_stage(tmp_path / "shot.usda")
    stage.DefinePrim("/World/Looks").GetReferences().AddReference("./bad.mtlx", "/MaterialX")
    stage.GetRootLayer().Save()
    with pytest.raises(StageError) as err:
        open_stage(str(tmp_path / "shot.usda"))
    text = str(err.value)
    assert str(tmp_path / "bad.mtlx") in text and "MaterialX document" in text
    assert "search path" not in text


def test_missing_mtlx_is_still_a_missing_asset(tmp_path):
    stage = scenes.make_stage(tmp_path / "shot.usda")
    stage.DefinePrim("/World/Looks").GetReferences().AddReference("./gone.mtlx", "/MaterialX")
    stage.GetRootLayer().Save()
    with pytest.raises(StageError, match="gone.mtlx"):
        open_stage(str(tmp_path / "shot.usda"))


# ---------------------------------------------------------------------------
# node-definition defaults


def _one_shader_material(form: str, **inputs):
    stage = scenes.make_stage()
    mat = UsdShade.Material.Define(stage, "/World/Looks/M")
    sh = UsdShade.Shader.Define(stage, "/World/Looks/M/Surface")
    sh.CreateIdAttr({"standard_surface": "ND_standard_surface_surfaceshader",
                     "standard_surface_100": "ND_standard_surface_surfaceshader_100",
                     "openpbr": "ND_open_pbr_surface_surfaceshader", "pxr": "PxrSurface"}[form])
    for name, v in inputs.items():
        sh.CreateInput(name, Sdf.ValueTypeNames.Float).Set(float(v))
    ctx = "ri" if form == "pxr" else "mtlx"
    mat.CreateSurfaceOutput(ctx).ConnectToSource(sh.CreateOutput("out", Sdf.ValueTypeNames.Token))
    return read_sss_material(mat, Usd.TimeCode.Default(), 1.0)


def test_unauthored_inputs_take_the_node_definition_defaults():
    std = _one_shader_material("standard_surface", subsurface=1.0)
    assert std.eta == pytest.approx(1.5)  # specular_IOR's default, not 1.4
    np.testing.assert_allclose(std.mfp, [1.0, 1.0, 1.0])  # subsurface_radius 1 x subsurface_scale 1
    np.testing.assert_allclose(std.albedo, [0.999] * 3)  # subsurface_color (1, 1, 1), clamped
    assert std.clamped[0]["original"] == [1.0, 1.0, 1.0]
    pbr = _one_shader_material("openpbr", subsurface_weight=1.0)
    assert pbr.eta == pytest.approx(1.5)  # specular_ior's default
    np.testing.assert_allclose(pbr.mfp, [1.0, 0.5, 0.25])
    np.testing.assert_allclose(pbr.albedo, [0.8] * 3)
    assert _one_shader_material("standard_surface") is None  # subsurface defaults to 0
    # an asset written against standard_surface 1.0.0 names the versioned nodedef: same reading
    old = _one_shader_material("standard_surface_100", subsurface=1.0, subsurface_scale=0.5)
    assert old.eta == pytest.approx(1.5) and np.allclose(old.mfp, 0.5)
    assert _one_shader_material("openpbr", specular_ior=1.33, subsurface_weight=1.0).eta == pytest.approx(1.33)
    # PxrSurface keeps RenderMan's defaults and pointsss's η 1.4
    pxr = _one_shader_material("pxr", subsurfaceGain=1.0)
    assert pxr.eta == pytest.approx(1.4)
    np.testing.assert_allclose(pxr.albedo, [0.830, 0.791, 0.753])


# ---------------------------------------------------------------------------
# real material values against the closed form M = E * total reflectance


def plane_cloud(spacing: float, half: float, seed: int = 3, irradiance=(1.0, 1.0, 1.0)) -> PointCloud:
    """A jittered plane of points facing +Z, each of area spacing², under constant irradiance (a scalar
    or per channel)."""
    p = jittered_plane(spacing, half, np.random.default_rng(seed))
    e = np.broadcast_to(np.asarray(irradiance, np.float64), (len(p), 3))
    return PointCloud(p, np.tile(UP, (len(p), 1)), np.full(len(p), spacing * spacing), e)


def queries(width: float, m: int = 200, seed: int = 5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-width, width, (m, 2)), np.zeros(m)])


@pytest.mark.parametrize("kind", ["burley", "dipole"])
def test_zero_radius_channel_is_local_diffuse_exactly(kind):
    albedo, mfp = (0.6, 0.5, 0.4), (0.2, 0.0, 0.2 * 0.068)
    prof = Burley(albedo, mfp) if kind == "burley" else Dipole.from_albedo_mfp(albedo, mfp, eta=1.5)
    assert prof.local.tolist() == [False, True, False]
    assert prof.radius()[1] == 0.0 and prof.total_reflectance()[1] == pytest.approx(0.5)
    assert np.all(prof.rd([0.0, 1e-6, 0.1])[:, 1] == 0.0)
    # density follows the shortest non-zero mfp (the blue channel), not the zero one
    h = 0.5 * mfp[2]
    cloud = plane_cloud(h, prof.max_radius + 4 * h)
    q = queries(4 * h)
    e = np.tile([2.0, 3.0, 5.0], (len(q), 1))
    total = prof.total_reflectance()
    for disk in (True, False):
        terms = Integrator(cloud, prof, disk=disk).exitance_terms(q, np.tile(UP, (len(q), 1)), e)
        # green: M = albedo E exactly (float32 E), all of it local, no point sum
        assert np.all(terms["exitance"][:, 1] == 0.5 * np.float32(3.0))
        assert np.all(terms["global"][:, 1] == 0.0) and np.all(terms["local"][:, 1] == 0.5 * 3.0)
    # the other channels: the closed form of a uniformly lit plane (the cloud's E is 1)
    m = Integrator(cloud, prof).exitance(q, np.tile(UP, (len(q), 1)), np.ones((len(q), 3)))
    np.testing.assert_allclose(m[:, [0, 2]].mean(axis=0), total[[0, 2]], rtol=0.02)
    bf = brute_force_exitance(cloud, prof, q[:5], irradiance=e[:5])
    assert np.all(bf[:, 1] == 0.5 * 3.0)
    assert np.all(brute_force_exitance(cloud, prof, q[:5])[:, 1] == 0.0)  # no E(x) given: no local term


@pytest.mark.parametrize("kind", ["burley", "dipole"])
def test_mfp_ratio_1e4_and_zero_albedo_match_the_closed_form(kind):
    albedo, mfp = (0.5, 0.0, 0.7), (1.0, 1e-2, 1e-4)
    prof = Burley(albedo, mfp) if kind == "burley" else Dipole.from_albedo_mfp(albedo, mfp, eta=1.3)
    total = prof.total_reflectance()
    assert total[1] == 0.0
    # a density for the longest channel: the disk's local term carries the 1e-4 channel whole
    h = 0.5
    cloud = plane_cloud(h, prof.max_radius + 4 * h)
    q = queries(2.0)
    m = Integrator(cloud, prof, disk_scale=3.0, k=16).exitance(q, np.tile(UP, (len(q), 1)), np.ones((len(q), 3)))
    assert np.all(np.isfinite(m))
    assert np.all(m[:, 1] == 0.0)
    np.testing.assert_allclose(m[:, 0].mean(), total[0], rtol=0.02)
    np.testing.assert_allclose(m[:, 2], total[2], rtol=0.002)


def test_albedo_one_is_clamped_recorded_and_matches_the_closed_form(tmp_path):
    shot = scenes.make_plane_stage(tmp_path / "shot.usda", size=8.0, camera=False,
                                   material_kwargs={"color": (1.0, 0.5, 0.3), "radius": (1.0, 0.5, 0.25),
                                                    "scale": 0.1})
    res = pointsss.bake(shot, 1, tmp_path / "cloud", spacing=0.025)
    g = res.manifest["groups"][0]
    assert g["clamped"] == [{"input": "subsurface_color", "original": [1.0, 0.5, pytest.approx(0.3)],
                             "clamped": [0.999, 0.5, pytest.approx(0.3)]}]
    assert g["material"]["clamped"] == g["clamped"]
    assert any("/World/Looks/SSS: subsurface_color [1.0," in w and "clamped to [0.999" in w for w in res.warnings)
    prof = pointsss.profiles.profile_from_dict(g["profile"])
    cloud = open_cloud(res.path).load()
    e = cloud.irradiance.astype(np.float64).mean(axis=0)
    q = queries(1.0, 100)
    m = Integrator(cloud, prof).exitance(q, np.tile(UP, (len(q), 1)), np.tile(e, (len(q), 1)))
    np.testing.assert_allclose(m[:, 0].mean(), e[0] * 0.999, rtol=0.01)


def test_zero_radius_material_bakes_with_the_shortest_nonzero_mfp(tmp_path):
    shot = scenes.make_plane_stage(tmp_path / "shot.usda", size=4.0, camera=False, form="openpbr",
                                   material_kwargs={"radius": (1.0, 0.0, 0.068), "scale": 1.0})
    res = pointsss.bake(shot, 1, tmp_path / "cloud", samples_per_mfp=1.0)
    assert res.manifest["settings"]["mfp_min"] == pytest.approx(0.068, rel=1e-6)
    assert res.manifest["groups"][0]["profile"]["mfp"][1] == 0.0


@pytest.mark.parametrize("color, match", [((1.2, 0.5, 0.5), r"material /World/Looks/SSS: subsurface_color "
                                                          r"\(albedo\) \[1.2.*outside \[0, 1\]"),
                                          ((0.5, -0.1, 0.5), r"/World/Looks/SSS/Surface: input subsurface_color")])
def test_albedo_beyond_one_is_still_refused_naming_material_and_input(tmp_path, color, match):
    p = scenes.make_plane_stage(tmp_path / "s.usda", material_kwargs={"color": color})
    with pytest.raises(InputError, match=match):
        load_scene(open_stage(p), 1)


# ---------------------------------------------------------------------------
# bindings


def teapot_stage(path, *, lid_material="plain", scheme="none", family="materialBind"):
    """A 4x4-quad plane /World/Teapot (side 4, z = 0) bound to the SSS material;
    the GeomSubset /World/Teapot/lid (the top row, y > 1) binds another one."""
    stage = scenes.make_stage(path)
    sss = scenes.add_sss_material(stage, "/World/Looks/SSS", radius=(0.5, 0.25, 0.1), scale=1.0)
    other = scenes.add_sss_material(stage, "/World/Looks/Other", lid_material,
                                    color=(0.3, 0.3, 0.3), radius=(0.2, 0.2, 0.2))
    mesh = scenes.add_plane(stage, "/World/Teapot", 4.0, 4, material=sss, subdivision_scheme=scheme)
    lid = UsdGeom.Subset.CreateGeomSubset(UsdGeom.Imageable(mesh), "lid", UsdGeom.Tokens.face,
                                          Vt.IntArray([12, 13, 14, 15]), family)
    UsdShade.MaterialBindingAPI.Apply(lid.GetPrim()).Bind(other)
    scenes.add_distant_light(stage, "/World/Sun")
    scenes.add_camera(stage, "/World/Camera", position=(0.0, 0.0, 12.0))
    stage.GetRootLayer().Save()
    return str(path)


@pytest.mark.parametrize("scheme", ["none", "catmullClark"])
def test_geom_subset_bound_to_a_non_sss_material_is_an_occluder(tmp_path, scheme):
    shot = teapot_stage(tmp_path / "teapot.usda", scheme=scheme)
    scene = load_scene(open_stage(shot), 1, subdiv_level=2)
    by_path = {m.prim_path: m for m in scene.meshes}
    assert set(by_path) == {"/World/Teapot", "/World/Teapot/lid"}
    assert by_path["/World/Teapot/lid"].material is None
    assert by_path["/World/Teapot"].material.material_path == "/World/Looks/SSS"
    lid_pts = by_path["/World/Teapot/lid"].points[by_path["/World/Teapot/lid"].triangles]
    assert lid_pts[..., 1].min() >= 1.0 - 0.2  # the lid's faces (limit surface moves the edge a little)
    assert any(s["prim"] == "/World/Teapot/lid" and s.get("occluder") for s in scene.skipped)
    res = pointsss.bake(shot, 1, tmp_path / "cloud", spacing=0.05, subdiv_level=2 if scheme != "none" else None)
    cloud = open_cloud(res.path).load()
    assert [g["prims"] for g in res.manifest["groups"]] == [["/World/Teapot"]]
    assert cloud.positions[:, 1].max() < 1.0 + 0.05  # no sample on the lid
    # 12 of 16 faces of the 4x4 plane: 12 square units (the limit surface is a little smaller)
    area = float(cloud.areas.astype(np.float64).sum())
    assert (area == pytest.approx(12.0, rel=1e-4)) if scheme == "none" else (10.0 < area < 12.0)


def test_geom_subset_lid_is_not_shaded_as_sss(tmp_path):
    from pointsss.evaluate.exr import read_exr
    from pointsss.evaluate.tile import evaluate_tile

    shot = teapot_stage(tmp_path / "teapot.usda")
    res = pointsss.bake(shot, 1, tmp_path / "cloud", spacing=0.05)
    evaluate_tile(shot, 1, res.path, 0, (1, 1), tmp_path / "t.exr", resolution=(24, 24), camera="/World/Camera",
                  edge_samples=0)
    img = read_exr(tmp_path / "t.exr")
    r, a = img.channels["R"], img.channels["A"]
    # the camera 12 units up sees 7.2 x 7.2 units: the plane spans pixels 5..18; rows are top-down (+y up)
    lid_rows, body_rows = slice(6, 8), slice(10, 17)
    assert np.all(a[lid_rows, 7:17] == 1.0)  # the lid is there (it occludes and covers)...
    assert np.all(r[lid_rows, 7:17] == 0.0)  # ...but gets no SSS
    assert np.all(r[body_rows, 7:17] > 0.0)


def test_two_subsets_with_two_sss_materials_make_two_groups(tmp_path):
    shot = teapot_stage(tmp_path / "teapot.usda", lid_material="standard_surface")
    res = pointsss.bake(shot, 1, tmp_path / "cloud", spacing=0.05)
    groups = {g["name"]: g for g in res.manifest["groups"]}
    assert set(groups) == {"/World/Teapot", "/World/Teapot/lid"}
    assert groups["/World/Teapot/lid"]["material"]["material_path"] == "/World/Looks/Other"
    assert groups["/World/Teapot"]["material"]["material_path"] == "/World/Looks/SSS"
    assert groups["/World/Teapot/lid"]["area"] == pytest.approx(4.0, rel=1e-4)
    assert groups["/World/Teapot"]["area"] == pytest.approx(12.0, rel=1e-4)
    assert groups["/World/Teapot/lid"]["profile"] != groups["/World/Teapot"]["profile"]


def test_subset_of_another_family_is_ignored_with_a_warning(tmp_path):
    shot = teapot_stage(tmp_path / "teapot.usda", family="partsOfTeapot")
    scene = load_scene(open_stage(shot), 1)
    assert [m.prim_path for m in scene.meshes] == ["/World/Teapot"]  # the whole mesh is SSS, as USD says
    warn = [s for s in scene.skipped if s.get("binding")]
    assert warn and warn[0]["prim"] == "/World/Teapot/lid" and "familyName is 'partsOfTeapot'" in warn[0]["reason"]
    res = pointsss.bake(shot, 1, tmp_path / "cloud", spacing=0.1)
    assert any(w.startswith("/World/Teapot/lid: GeomSubset binds a material") for w in res.warnings)


def _binding_stage():
    stage = scenes.make_stage()
    sss = scenes.add_sss_material(stage, "/World/Looks/SSS")
    plain = scenes.add_sss_material(stage, "/World/Looks/Plain", "plain")
    UsdGeom.Xform.Define(stage, "/World/Hero")
    mesh = scenes.add_plane(stage, "/World/Hero/Geo", 2.0)
    return stage, sss, plain, mesh


def test_stronger_than_descendants_wins_over_the_mesh_binding():
    stage, sss, plain, mesh = _binding_stage()
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(plain)
    UsdShade.MaterialBindingAPI.Apply(stage.GetPrimAtPath("/World/Hero")).Bind(
        sss, UsdShade.Tokens.strongerThanDescendants)
    (m,) = load_scene(stage, 1).meshes
    assert m.material is not None and m.info["material_binding"] == "/World/Looks/SSS"
    # weaker (the default): the mesh's own binding wins
    UsdShade.MaterialBindingAPI(stage.GetPrimAtPath("/World/Hero")).Bind(sss, UsdShade.Tokens.weakerThanDescendants)
    assert load_scene(stage, 1).meshes[0].material is None


def test_collection_binding():
    stage, sss, plain, mesh = _binding_stage()
    world = stage.GetPrimAtPath("/World")
    coll = Usd.CollectionAPI.Apply(world, "skin")
    coll.GetIncludesRel().AddTarget("/World/Hero")
    UsdShade.MaterialBindingAPI.Apply(world).Bind(coll, sss, "skinBinding")
    (m,) = load_scene(stage, 1).meshes
    assert m.material is not None and m.info["material_binding"] == "/World/Looks/SSS"


def test_full_purpose_binding_wins_over_all_purpose():
    stage, sss, plain, mesh = _binding_stage()
    api = UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim())
    api.Bind(plain)
    api.Bind(sss, materialPurpose=UsdShade.Tokens.full)
    (m,) = load_scene(stage, 1).meshes
    assert m.material is not None and m.info["material_binding"] == "/World/Looks/SSS"
    # and the other way round: a full-purpose plain binding beats an all-purpose SSS one
    api.Bind(sss)
    api.Bind(plain, materialPurpose=UsdShade.Tokens.full)
    assert load_scene(stage, 1).meshes[0].material is None


def test_preview_only_and_non_material_bindings_are_warned_about():
    stage, sss, plain, mesh = _binding_stage()
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(sss, materialPurpose=UsdShade.Tokens.preview)
    other = scenes.add_plane(stage, "/World/Other", 1.0, center=(3, 0, 0))
    UsdShade.MaterialBindingAPI.Apply(other.GetPrim())
    other.GetPrim().CreateRelationship("material:binding").SetTargets(["/World/Hero"])
    scene = load_scene(stage, 1)
    assert scene.sss_meshes == []
    warned = {s["prim"]: s["reason"] for s in scene.skipped if s.get("binding")}
    assert "preview purpose only" in warned["/World/Hero/Geo"]
    assert "targets /World/Hero, which is not a Material" in warned["/World/Other"]
