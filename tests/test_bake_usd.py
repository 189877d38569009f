"""The bake on production-style stages: payloads, references, variants, units, stage hashes."""

from __future__ import annotations

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom

import pointsss
from pointsss.cloud.manifest import stage_hash
from pointsss.cloud.store import open_cloud
from pointsss.usd_out import read_sidecar
from scenes import add_distant_light, add_plane, add_sss_material, make_plane_stage, make_stage


def make_asset_shot(tmp_path) -> str:
    """asset.usda: /Asset with variant set "size" (small: 2x2 plane, large: 6x6 plane) and its SSS look;
    shot.usda: /World/Hero payloads the asset (selection "small"), plus a distant light."""
    asset = make_stage(tmp_path / "asset.usda")
    root = UsdGeom.Xform.Define(asset, "/Asset").GetPrim()
    asset.SetDefaultPrim(root)
    mat = add_sss_material(asset, "/Asset/Looks/SSS")
    vset = root.GetVariantSets().AddVariantSet("size")
    for name, size in (("small", 2.0), ("large", 6.0)):
        vset.AddVariant(name)
        vset.SetVariantSelection(name)
        with vset.GetVariantEditContext():
            add_plane(asset, "/Asset/Geo", size, material=mat)
    vset.SetVariantSelection("small")
    asset.GetRootLayer().Save()
    shot = make_stage(tmp_path / "shot.usda")
    hero = shot.DefinePrim("/World/Hero", "Xform")
    hero.GetPayloads().AddPayload("./asset.usda")
    add_distant_light(shot)
    shot.GetRootLayer().Save()
    return str(tmp_path / "shot.usda")


def test_payloaded_variant_asset_bakes_the_selected_variant(tmp_path):
    shot = make_asset_shot(tmp_path)
    small = pointsss.bake(shot, 1, tmp_path / "small", spacing=0.1)
    large = pointsss.bake(shot, 1, tmp_path / "large", spacing=0.1, variants={"size": "large"})
    a_small = open_cloud(small.path).load().areas.astype(np.float64).sum()
    a_large = open_cloud(large.path).load().areas.astype(np.float64).sum()
    assert a_small == pytest.approx(4.0, rel=1e-4)
    assert a_large == pytest.approx(36.0, rel=1e-4)
    assert small.manifest["groups"][0]["prims"] == ["/World/Hero/Geo"]
    assert large.manifest["settings"]["variants"] == {"size": "large"}
    assert small.manifest["id"] != large.manifest["id"]
    # the override lives in this process's session layer only: the input layers are untouched
    assert Usd.Stage.Open(shot).GetPrimAtPath("/World/Hero").GetVariantSet("size").GetVariantSelection() == "small"
    assert "large" not in (tmp_path / "shot.usda").read_text()
    # the stage hash covers the payloaded layer: editing the asset changes it
    layers = {e["identifier"].rsplit("/", 1)[-1] for e in small.manifest["stage"]["layers"]}
    assert {"shot.usda", "asset.usda"} <= layers
    before = small.manifest["stage"]["hash"]
    layer = Sdf.Layer.FindOrOpen(str(tmp_path / "asset.usda"))
    layer.documentation = "edited"
    layer.Save()
    stage = Usd.Stage.Open(shot)
    assert stage_hash(stage) != before
    assert read_sidecar(small.path)["stageHash"] == before


def test_units_are_recorded_and_honoured(tmp_path):
    """A cm scene: a PxrSurface dmfp in mm becomes scene units (cm), and the manifest says so."""
    for mpu, name in ((0.01, "cm"), (1.0, "m")):
        stage = make_plane_stage(tmp_path / f"{name}.usda", size=4.0, camera=False, meters_per_unit=mpu,
                                 form="pxr", material_kwargs={"radius": (1.0, 1.0, 1.0), "scale": 10.0})
        res = pointsss.bake(stage, 1, tmp_path / name, spacing=0.2)
        assert res.manifest["units"]["meters_per_unit"] == mpu
        mfp = res.manifest["groups"][0]["material"]["mfp"]
        # 10 mm = 1 cm = 0.01 m
        assert np.allclose(mfp, 10.0 * 0.001 / mpu, rtol=1e-3)
        assert res.manifest["settings"]["mfp_min"] == pytest.approx(min(mfp), rel=1e-6)
