"""Opening stages: paths, the resolver, payloads, variants and their overrides."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from pxr import UsdGeom

import scenes
from pointsss.errors import NotFoundError, StageError
from pointsss.scene import load_scene, open_stage


def _shot(directory, selection="big"):
    return Path(scenes.make_variant_shot(directory, selection=selection))


def _areas(scene):
    return {m.prim_path: float(m.triangle_areas().sum()) for m in scene.meshes}


def test_payloaded_referenced_variant_selected_loads(tmp_path):
    shot = _shot(tmp_path, "big")
    stage = open_stage(shot)
    scene = load_scene(stage, 1)
    assert _areas(scene) == {"/World/Hero/Geo_big": pytest.approx(16.0)}
    m = scene.meshes[0]
    assert m.is_sss
    assert np.allclose(m.points[:, 2], 3.0)  # the shot's transform on the referenced asset


def test_variant_override_only_in_session_layer(tmp_path):
    shot = _shot(tmp_path, "big")
    before = {p: (tmp_path / p).read_bytes() for p in ("shot.usda", "set.usda", "asset.usda")}
    stage = open_stage(str(shot), variants={"size": "small"})
    assert _areas(load_scene(stage, 1)) == {"/World/Hero/Geo_small": pytest.approx(1.0)}
    assert stage.GetSessionLayer().GetPrimAtPath("/World/Hero").variantSelections["size"] == "small"
    stage.Save()  # even a save must not carry the override into the inputs
    after = {p: (tmp_path / p).read_bytes() for p in before}
    assert after == before
    # a per-prim key works too, and the authored selection stays the default
    stage2 = open_stage(str(shot), variants={"/World/Hero{size}": "small"})
    assert list(_areas(load_scene(stage2, 1))) == ["/World/Hero/Geo_small"]
    assert list(_areas(load_scene(open_stage(shot), 1))) == ["/World/Hero/Geo_big"]


def test_variant_override_errors(tmp_path):
    shot = _shot(tmp_path)
    with pytest.raises(StageError, match=r"offers \['big', 'small'\]"):
        open_stage(shot, variants={"size": "huge"})
    with pytest.raises(NotFoundError, match="no prim on the stage has a variant set named 'lod'"):
        open_stage(shot, variants={"lod": "high"})
    with pytest.raises(NotFoundError, match="no prim '/World/Nope'"):
        open_stage(shot, variants={"/World/Nope{size}": "big"})


def test_payload_loaded_and_relative_path_from_cwd(tmp_path, monkeypatch):
    shot = _shot(tmp_path)
    monkeypatch.chdir(tmp_path)
    stage = open_stage("shot.usda")
    assert stage.GetPrimAtPath("/World/Hero").IsLoaded()
    assert len(load_scene(stage, 1).meshes) == 1
    assert os.path.samefile(stage.GetRootLayer().realPath, shot)


def test_asset_path_through_resolver(tmp_path, monkeypatch):
    """A search-path asset path that is no file under the working directory
    is opened through USD's resolver, and its own relative references resolve."""
    from pxr import Ar

    (tmp_path / "assets").mkdir()
    shot = _shot(tmp_path / "assets")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    Ar.DefaultResolver.SetDefaultSearchPath([str(shot.parent)])
    try:
        stage = open_stage("shot.usda")
        assert list(_areas(load_scene(stage, 1))) == ["/World/Hero/Geo_big"]
    finally:
        Ar.DefaultResolver.SetDefaultSearchPath([])
    with pytest.raises(NotFoundError, match="asset resolver does not resolve it"):
        open_stage("shot.usda")
    with pytest.raises(NotFoundError, match="not found"):
        open_stage(tmp_path / "missing" / "shot.usda")


def test_bad_stage_errors(tmp_path):
    bad = tmp_path / "broken.usda"
    bad.write_text("#usda 1.0\ndef Xform \"World\" {\n  this is not usd\n")
    with pytest.raises(StageError, match="cannot read stage"):
        open_stage(bad)
    with pytest.raises(NotFoundError, match="is a directory"):
        open_stage(tmp_path)
    with pytest.raises(NotFoundError):
        open_stage("")


def test_metadata_kept(tmp_path):
    p = scenes.make_plane_stage(tmp_path / "cm.usda", meters_per_unit=0.01)
    scene = load_scene(open_stage(p), 1)
    assert scene.meters_per_unit == pytest.approx(0.01)
    assert scene.up_axis == "Z"
    assert scene.time == 1.0


def test_missing_sublayer_or_reference_is_an_error(tmp_path):
    stage = scenes.make_stage(tmp_path / "shot.usda")
    stage.GetRootLayer().subLayerPaths.append("./lighting_missing.usda")
    scenes.add_plane(stage, "/World/P", material=scenes.add_sss_material(stage))
    stage.DefinePrim("/World/Prop").GetReferences().AddReference("./prop_missing.usda")
    stage.GetRootLayer().Save()
    with pytest.raises(StageError, match=r"incomplete: .*prop_missing.usda.*lighting_missing.usda|"
                                         r"incomplete: .*lighting_missing.usda.*prop_missing.usda"):
        open_stage(tmp_path / "shot.usda")
    stage = open_stage(tmp_path / "shot.usda", allow_missing_assets=True)
    scene = load_scene(stage, 1)
    assert len(scene.sss_meshes) == 1
    problems = [s["reason"] for s in scene.skipped if s.get("composition")]
    assert len(problems) == 2 and all(p.startswith("missing asset: ") for p in problems)


def test_reopen_after_the_file_changed_reads_the_new_file(tmp_path):
    path = scenes.make_plane_stage(tmp_path / "p.usda", size=2.0)
    first = open_stage(path)  # kept alive: USD would hand back this copy of the layer
    assert _areas(load_scene(first, 1)) == {"/World/Plane": pytest.approx(4.0)}
    scenes.make_plane_stage(tmp_path / "p2.usda", size=6.0)
    os.replace(tmp_path / "p2.usda", path)
    second = open_stage(path)
    assert _areas(load_scene(second, 1)) == {"/World/Plane": pytest.approx(36.0)}
    # a stage with unsaved edits is left alone
    stage = scenes.make_stage(tmp_path / "edited.usda")
    stage.GetRootLayer().Save()
    scenes.add_plane(stage, "/World/Unsaved", 1.0)
    again = open_stage(tmp_path / "edited.usda")
    assert "/World/Unsaved" in _areas(load_scene(again, 1))
    del first
