"""A service opens a stage whose looks are MaterialX documents inside its roots, and refuses one
whose document lies outside them (pointsss.scene.layers.open_confined_stage)."""

from __future__ import annotations

import shutil

import pytest

from pointsss.errors import PermissionDeniedError
from pointsss.scene.layers import open_confined_stage
from test_scene_mtlx_bindings import mtlx_shot


def test_a_confined_stage_composes_its_mtlx_looks(tmp_path):
    shot = mtlx_shot(tmp_path)
    confined = open_confined_stage(shot, [tmp_path])
    stage = confined.stage
    assert stage.GetPrimAtPath("/World/Looks/Materials/M_skin").IsValid()
    assert stage.GetPrimAtPath("/MaterialX/Materials/M_plain").IsValid()
    assert {p.rsplit("/", 1)[-1] for p in confined.assets} >= {"skin.mtlx", "plain.mtlx"}


def test_an_mtlx_outside_the_roots_is_refused(tmp_path):
    inside = tmp_path / "shot"
    inside.mkdir()
    shot = mtlx_shot(inside)
    outside = tmp_path / "elsewhere"
    shutil.move(str(inside / "looks"), str(outside))
    (inside / "looks").symlink_to(outside, target_is_directory=True)
    with pytest.raises(PermissionDeniedError, match="skin.mtlx|plain.mtlx"):
        open_confined_stage(shot, [inside])


def test_a_bake_service_bakes_a_shot_whose_looks_are_mtlx(tmp_path):
    # through a real bake server on 127.0.0.1 with its root at the shot's folder
    from pointsss.cloud.store import open_cloud
    from pointsss.services.client import BakeClient
    from pointsss.services.local import spawn

    shot = mtlx_shot(tmp_path)
    with spawn("bake", roots=[tmp_path], token="") as server:
        with BakeClient(server.address, token="") as client:
            client.bake(shot, 1, "cloud", spacing=0.5)
    manifest = open_cloud(tmp_path / "cloud").manifest
    assert manifest["counts"]["points"] > 0
    assert len(manifest["groups"]) >= 2  # the skin and wax planes: materials read from the documents
