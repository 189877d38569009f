"""Subsurface materials in each form, unit conversion, overrides, bad values."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pxr import Sdf, UsdShade

import scenes
from pointsss.errors import InputError
from pointsss.scene import SSSMaterial, load_scene, open_stage
from pointsss.scene.materials import read_sss_material


def _material(tmp_path, form, mpu=1.0, **kw):
    p = scenes.make_plane_stage(tmp_path / f"{form}_{mpu}.usda", meters_per_unit=mpu, form=form,
                                material_kwargs=kw)
    scene = load_scene(open_stage(p), 1)
    return scene.meshes[0].material


def test_standard_surface(tmp_path):
    m = _material(tmp_path, "standard_surface", color=(0.9, 0.6, 0.4), radius=(1.0, 0.5, 0.2), scale=0.1)
    assert m.source == "standard_surface" and m.profile_kind == "burley"
    assert np.allclose(m.albedo, [0.9, 0.6, 0.4]) and np.allclose(m.mfp, [0.1, 0.05, 0.02])
    # η unauthored: the standard_surface node definition's specular_IOR default
    assert m.eta == pytest.approx(1.5) and m.weight == 1.0
    assert m.material_path == "/World/Looks/SSS"


def test_openpbr_radius_types_swapped(tmp_path):
    # subsurface_radius is the float (scale 0.3), subsurface_radius_scale the colour
    m = _material(tmp_path, "openpbr", color=(0.7, 0.5, 0.3), radius=(1.0, 0.5, 0.25), scale=0.3,
                  weight=0.8, ior=1.5)
    assert m.source == "openpbr" and m.profile_kind == "burley"
    assert np.allclose(m.mfp, [0.3, 0.15, 0.075]) and np.allclose(m.albedo, [0.7, 0.5, 0.3])
    assert m.weight == pytest.approx(0.8) and m.eta == pytest.approx(1.5)


def test_standard_surface_ior(tmp_path):
    assert _material(tmp_path, "standard_surface", ior=1.33).eta == pytest.approx(1.33)


@pytest.mark.parametrize("mpu, expect", [(1.0, 0.001), (0.01, 0.1)])
def test_pxr_surface_dmfp_mm_to_scene_units(tmp_path, mpu, expect):
    # subsurfaceDmfp 2 mm × dmfp colour (1, 0.5, 0.25): a metre scene and a cm scene
    m = _material(tmp_path, "pxr", mpu, radius=(1.0, 0.5, 0.25), scale=2.0)
    assert m.source == "pxr_surface" and m.profile_kind == "burley"
    assert np.allclose(m.mfp, np.array([2.0, 1.0, 0.5]) * expect)


@pytest.mark.parametrize("mpu", [1.0, 0.01])
def test_physical_per_mm_to_per_scene_unit(tmp_path, mpu):
    m = _material(tmp_path, "physical", mpu, sigma_a=(0.032, 0.17, 0.48), sigma_s_prime=(0.74, 0.88, 1.01),
                  eta=1.3)
    mm_per_unit = mpu * 1000.0
    assert m.source == "physical" and m.profile_kind == "dipole" and m.eta == pytest.approx(1.3)
    assert np.allclose(m.sigma_a, np.array([0.032, 0.17, 0.48]) * mm_per_unit, rtol=1e-6)
    assert np.allclose(m.sigma_s_prime, np.array([0.74, 0.88, 1.01]) * mm_per_unit, rtol=1e-6)
    assert m.albedo is None
    # the same medium: mean free path in metres is the same whatever the scene unit
    assert np.allclose(m.mean_free_path * mpu, 1e-3 / np.sqrt(3 * np.array([0.032, 0.17, 0.48])
                                                              * np.array([0.772, 1.05, 1.49])), rtol=1e-5)


def test_cm_and_m_scene_same_physical_size(tmp_path):
    m_m = _material(tmp_path, "pxr", 1.0, scale=5.0)
    m_cm = _material(tmp_path, "pxr", 0.01, scale=5.0)
    assert np.allclose(m_m.mfp * 1.0, m_cm.mfp * 0.01)


def test_overrides_on_any_form(tmp_path):
    m = _material(tmp_path, "standard_surface", eta=1.2, profile="dipole", ior=1.6)
    assert m.profile_kind == "dipole" and m.eta == pytest.approx(1.2)  # pointsss:eta beats specular_IOR
    m = _material(tmp_path, "physical", profile="burley")
    assert m.profile_kind == "burley"


def test_zero_weight_and_plain_are_not_sss(tmp_path):
    assert _material(tmp_path, "standard_surface", weight=0.0) is None
    assert _material(tmp_path, "openpbr", weight=0.0) is None
    assert _material(tmp_path, "pxr", weight=0.0) is None
    assert _material(tmp_path, "plain") is None
    scene = load_scene(open_stage(scenes.make_plane_stage(tmp_path / "plain.usda", form="plain")), 1)
    assert scene.sss_meshes == [] and len(scene.meshes) == 1  # not an error: the bake decides


def test_material_through_node_graph_output():
    stage = scenes.make_stage()
    mat = UsdShade.Material.Define(stage, "/World/Looks/NG")
    ng = UsdShade.NodeGraph.Define(stage, "/World/Looks/NG/Graph")
    sh = UsdShade.Shader.Define(stage, "/World/Looks/NG/Graph/Surf")
    sh.CreateIdAttr("ND_standard_surface_surfaceshader")
    sh.CreateInput("subsurface", Sdf.ValueTypeNames.Float).Set(1.0)
    sh.CreateInput("subsurface_color", Sdf.ValueTypeNames.Color3f).Set((0.5, 0.5, 0.5))
    sh.CreateInput("subsurface_radius", Sdf.ValueTypeNames.Color3f).Set((2.0, 2.0, 2.0))
    # the scale comes through a connection from the node graph's interface input
    iface = ng.CreateInput("scale", Sdf.ValueTypeNames.Float)
    iface.Set(0.25)
    sh.CreateInput("subsurface_scale", Sdf.ValueTypeNames.Float).ConnectToSource(iface)
    out = ng.CreateOutput("surface", Sdf.ValueTypeNames.Token)
    out.ConnectToSource(sh.CreateOutput("out", Sdf.ValueTypeNames.Token))
    mat.CreateSurfaceOutput("mtlx").ConnectToSource(out)
    m = read_sss_material(mat, 1, 1.0)
    assert m is not None and np.allclose(m.mfp, 0.5) and np.allclose(m.albedo, 0.5)


@pytest.mark.parametrize("form, kw, match", [
    ("standard_surface", {"radius": (1.0, -0.5, 1.0)}, r"/World/Looks/SSS/Surface: input subsurface_radius"),
    ("standard_surface", {"color": (1.5, 0.5, 0.5)}, r"material /World/Looks/SSS: .*outside \[0, 1\]"),
    ("openpbr", {"scale": float("nan")}, r"/World/Looks/SSS/Surface: input subsurface_radius .*not finite"),
    # one zero channel is local diffuse (accepted); zero in every channel has no subsurface at all
    ("pxr", {"radius": (0.0, 0.0, 0.0)}, r"material /World/Looks/SSS: subsurfaceDmfp × subsurfaceDmfpColor .* is 0 "
                                          r"in every channel"),
    ("physical", {"sigma_a": (-1.0, 0.1, 0.1)}, r"/World/Looks/SSS: input pointsss:sigma_a .*negative"),
    ("physical", {"sigma_a": (0.0, 0.1, 0.1)}, r"pointsss:sigma_a \[0.0, .*must be > 0"),
    ("standard_surface", {"profile": "gaussian"}, r"pointsss:profile must be one of"),
    ("standard_surface", {"eta": 0.0}, r"material /World/Looks/SSS: eta = 0.0"),
])
def test_invalid_values_name_prim_and_input(tmp_path, form, kw, match):
    with pytest.raises(InputError, match=match):
        _material(tmp_path, form, **kw)


def test_dict_round_trip_json(tmp_path):
    for form in ("standard_surface", "physical"):
        m = _material(tmp_path, form)
        d = json.loads(json.dumps(m.to_dict()))
        back = SSSMaterial.from_dict(d)
        assert back.to_dict() == m.to_dict()
        assert (form == "standard_surface") == (d.get("extra", {}).get("shader") == "/World/Looks/SSS/Surface")
    with pytest.raises(InputError, match="lacks 'source'"):
        SSSMaterial.from_dict({"profile_kind": "burley"})
    with pytest.raises(InputError, match="needs albedo and mfp"):
        SSSMaterial(source="x", profile_kind="burley", albedo=[0.5, 0.5, 0.5])


def test_make_profile(tmp_path):
    profiles = pytest.importorskip("pointsss.profiles")
    m = _material(tmp_path, "standard_surface", color=(0.8, 0.5, 0.3), radius=(1.0, 0.5, 0.25), scale=0.2)
    p = m.make_profile()
    assert isinstance(p, profiles.Burley)
    assert np.allclose(p.total_reflectance(), [0.8, 0.5, 0.3], rtol=1e-3)
    assert p.eta == pytest.approx(1.5)  # standard_surface's specular_IOR default
    m.profile_kind = "dipole"
    d = m.make_profile()
    assert isinstance(d, profiles.Dipole)
    assert np.allclose(d.total_reflectance(), [0.8, 0.5, 0.3], rtol=1e-3)
    ph = _material(tmp_path, "physical", mpu=0.01)
    dp = ph.make_profile()
    assert isinstance(dp, profiles.Dipole)
    assert np.allclose(dp.mfp, ph.mean_free_path, rtol=1e-9)
    ph.profile_kind = "burley"  # physical coefficients into a Burley profile: same albedo as the dipole
    assert np.allclose(ph.make_profile().total_reflectance(), dp.total_reflectance(), rtol=1e-3)


def test_textured_input_uses_its_fallback_and_says_so():
    stage = scenes.make_stage()
    mat = scenes.add_sss_material(stage, "/World/Looks/SSS", "standard_surface", color=(0.6, 0.4, 0.2))
    tex = UsdShade.Shader.Define(stage, "/World/Looks/SSS/Tex")
    tex.CreateIdAttr("ND_image_color3")
    out = tex.CreateOutput("out", Sdf.ValueTypeNames.Color3f)
    surf = UsdShade.Shader(stage.GetPrimAtPath("/World/Looks/SSS/Surface"))
    surf.GetInput("subsurface_color").ConnectToSource(out)  # keeps its authored value as the fallback
    m = read_sss_material(mat, 1, 1.0)
    assert np.allclose(m.albedo, [0.6, 0.4, 0.2])
    assert m.extra["textured_inputs"] == ["subsurface_color"]
