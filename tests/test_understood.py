"""What pointsss understood of a shot: per light and material, the inputs read, defaulted and ignored."""

from __future__ import annotations

import json

import numpy as np
from pxr import Sdf, UsdLux, UsdShade

from pointsss.cli.main import main
from pointsss.lighting import LightRig
from pointsss.scene.understood import understood_materials, understood_shot

from scenes import (add_distant_light, add_plane, add_rect_light, add_sss_material, bind_material, make_stage)


def shot(tmp_path):
    stage = make_stage(tmp_path / "shot.usda")
    skin = add_sss_material(stage, "/World/Looks/Skin", ior=1.44)
    shader = UsdShade.Shader.Get(stage, "/World/Looks/Skin/Surface")
    shader.CreateInput("subsurface_anisotropy", Sdf.ValueTypeNames.Float).Set(0.3)
    shader.CreateInput("specular_roughness", Sdf.ValueTypeNames.Float).Set(0.4)
    add_sss_material(stage, "/World/Looks/Paint", form="plain")
    add_sss_material(stage, "/World/Looks/Wax", form="pxr", eta=1.3)
    plane = add_plane(stage, "/World/Plane", size=2.0)
    bind_material(plane.GetPrim(), skin)
    key = add_rect_light(stage, "/World/Key", intensity=4.0, width=2.0)
    key.CreateDiffuseAttr(0.5)
    UsdLux.ShapingAPI.Apply(key.GetPrim()).CreateShapingConeAngleAttr(30.0)
    key.CreateEnableColorTemperatureAttr(False)
    key.CreateColorTemperatureAttr(3000.0)
    sun = add_distant_light(stage, "/World/Sun", intensity=2.0)
    link = UsdLux.LightAPI(sun).GetLightLinkCollectionAPI()
    link.GetIncludeRootAttr().Set(False)
    link.GetIncludesRel().AddTarget("/World/Plane")
    UsdLux.CylinderLight.Define(stage, "/World/Tube")
    stage.GetRootLayer().Save()
    return stage


def by_prim(records):
    return {r["prim"]: r for r in records}


def ignored(rec):
    return {i["input"]: i["why"] for i in rec["ignored"]}


def test_light_records_list_read_defaulted_and_ignored(tmp_path):
    rig = LightRig.from_stage(shot(tmp_path))
    lights = by_prim(rig.understood)
    key = lights["/World/Key"]
    assert key["kind"] == "rect"
    assert key["read"]["inputs:intensity"] == 4.0 and key["read"]["inputs:width"] == 2.0
    assert key["defaulted"]["inputs:exposure"] == 0.0 and "inputs:texture:file" in key["defaulted"]
    why = ignored(key)
    assert "ShapingAPI" in why["inputs:shaping:cone:angle"]
    assert "diffuse" in why["inputs:diffuse"]
    assert why["inputs:colorTemperature"] == "inputs:enableColorTemperature is off"
    assert key["defaulted"]["collection:lightLink"] == "every mesh receives light"
    sun = lights["/World/Sun"]
    assert sun["read"]["collection:lightLink"] == {"includeRoot": False, "includes": ["/World/Plane"]}
    assert sun["defaulted"]["collection:shadowLink"] == "every mesh casts shadows"
    assert lights["/World/Tube"]["skipped"] == "light type CylinderLight is not supported"


def test_material_records_list_read_defaulted_and_ignored(tmp_path):
    stage = shot(tmp_path)
    mats = by_prim(understood_materials(stage, 1.0))
    skin = mats["/World/Looks/Skin"]
    assert skin["subsurface"] and skin["form"] == "standard_surface" and skin["profile"] == "burley"
    assert skin["read"]["subsurface_scale"] == 1.0 and skin["read"]["specular_IOR"] == np.float32(1.44)
    np.testing.assert_allclose(skin["read"]["subsurface_color"], [0.8, 0.5, 0.3], rtol=1e-6)
    why = ignored(skin)
    assert "isotropic" in why["subsurface_anisotropy"]
    assert "surface-lobe" in why["specular_roughness"] and "base_color" in why
    paint = mats["/World/Looks/Paint"]
    assert not paint["subsurface"] and "only occlude" in paint["why_no_subsurface"]
    wax = mats["/World/Looks/Wax"]
    assert wax["form"] == "pxr_surface" and wax["read"]["pointsss:eta"] == np.float32(1.3)
    assert wax["eta"] == np.float32(1.3)


def test_a_material_default_comes_from_the_node_definition(tmp_path):
    stage = make_stage()
    mat = add_sss_material(stage, "/World/Looks/M")
    UsdShade.Shader.Get(stage, "/World/Looks/M/Surface").GetInput("subsurface_scale").GetAttr().Clear()
    (rec,) = understood_materials(stage, 1.0)
    assert rec["defaulted"]["subsurface_scale"] == 1.0  # MaterialX standard_surface's default
    assert rec["defaulted"]["specular_IOR"] == 1.5
    assert mat.GetPath() == "/World/Looks/M"


def test_bake_stats_carry_the_record_and_validate(tmp_path):
    from pointsss.bake.bake import bake
    from pointsss.stats.record import load_stats

    stage = shot(tmp_path)
    UsdLux.LightAPI(stage.GetPrimAtPath("/World/Sun")).GetLightLinkCollectionAPI().GetIncludeRootAttr().Set(True)
    stage.GetRootLayer().Save()
    result = bake(str(tmp_path / "shot.usda"), 1.0, tmp_path / "cloud", spacing=0.25)
    rec = load_stats(next((tmp_path / "cloud").glob("*stats*.json")))  # validated against the schema
    assert {r["prim"] for r in rec["understood"]["lights"]} == {"/World/Key", "/World/Sun", "/World/Tube"}
    assert "/World/Looks/Skin" in {m["prim"] for m in rec["understood"]["materials"]}
    assert result.stats["understood"] == rec["understood"]


def test_inspect_lists_a_shot(tmp_path, capsys):
    shot(tmp_path)
    assert main(["inspect", str(tmp_path / "shot.usda"), "--frame", "1", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frame"] == 1.0
    assert by_prim(info["lights"])["/World/Key"]["read"]["inputs:intensity"] == 4.0
    assert by_prim(info["materials"])["/World/Looks/Skin"]["subsurface"]
    assert main(["inspect", str(tmp_path / "shot.usda")]) == 0
    table = capsys.readouterr().out
    for text in ("/World/Key", "ShapingAPI", "/World/Looks/Paint", "subsurface_anisotropy"):
        assert text in table


def test_inspect_of_a_shot_with_a_broken_light_says_which(tmp_path):
    stage = shot(tmp_path)
    UsdLux.DomeLight.Define(stage, "/World/Dome").CreateTextureFileAttr(Sdf.AssetPath("gone.exr"))
    stage.GetRootLayer().Save()
    info = understood_shot(stage, 1.0)
    assert "inputs:texture:file = @gone.exr@ does not resolve" in info["lights"][0]["error"]


def test_a_textured_input_is_listed_as_read_from_its_texture(tmp_path):
    from pxr import Usd

    from test_textures import half_image, textured_plane_stage

    path = textured_plane_stage(tmp_path / "tex.usda", half_image(tmp_path / "half.exr"))
    mats = by_prim(understood_materials(Usd.Stage.Open(path), 1.0))
    sss = mats["/World/Looks/SSS"]
    got = sss["read"]["subsurface_color"]
    assert got["texture"].endswith("half.exr") and got["node"].endswith("/Tex") and got["colorspace"] == "linear"
    assert "subsurface_color" not in ignored(sss)
