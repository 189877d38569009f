"""The scene a cloud was baked against, kept in its store (pointsss.cloud.scene_cache):
the tiles of a frame build their meshes from it instead of reading, refining and
triangulating the stage again, and shade the same pixels, bit for bit."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import pointsss
from pointsss.cloud.scene_cache import ARRAYS, NORMALS, read_scene, scene_key, scene_mismatch
from pointsss.cloud.store import open_cloud
from pointsss.errors import CloudError
from pointsss.evaluate.assemble import assemble
from pointsss.evaluate.exr import CHANNELS, read_exr
from pointsss.evaluate.tile import SCENE_CACHE, evaluate_tile
from pointsss.scene import load_scene, open_stage
from scenes import (add_box, add_camera, add_distant_light, add_plane, add_sss_material, make_instancing_stage,
                    make_stage)

RES = (24, 16)
SPACING = 0.06


def _shot(path: Path) -> str:
    """An SSS subdivision cube on an SSS plane, under a sun, with a subdivision occluder
    (no subsurface) casting a shadow across both, and a camera above."""
    stage = make_stage(path)
    sss = add_sss_material(stage, "/World/Looks/SSS", "standard_surface", scale=0.1)
    plain = add_sss_material(stage, "/World/Looks/Plain", "plain")
    add_box(stage, "/World/Cube", 1.0, (0.0, 0.0, 0.5), material=sss, subdivision_scheme="catmullClark")
    add_plane(stage, "/World/Floor", 4.0, 2, material=sss)
    add_box(stage, "/World/Bar", (0.3, 6.0, 0.3), (0.4, 0.0, 2.0), material=plain,
            subdivision_scheme="catmullClark")
    add_distant_light(stage, "/World/Sun", direction=(-0.3, 0.0, -1.0), intensity=2.0)
    add_camera(stage, "/World/Camera", position=(0.0, 0.0, 8.0))
    stage.GetRootLayer().Save()
    return str(path)


@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    d = tmp_path_factory.mktemp("scene_cache")
    stage = _shot(d / "shot.usda")
    cached = pointsss.bake(stage, 1, d / "cloud", spacing=SPACING, camera="/World/Camera", resolution=RES)
    plain = pointsss.bake(stage, 1, d / "cloud_old", spacing=SPACING, camera="/World/Camera", resolution=RES,
                          keep_scene=False)
    return d, stage, cached, plain


def _tile(stage: str, cloud: Path, out: Path, index: int = 0, tiles=(1, 1), **kw) -> dict:
    SCENE_CACHE.clear()  # each tile as a fresh process sees it
    return evaluate_tile(stage, 1, cloud, index, tiles, out, camera="/World/Camera", resolution=RES,
                         time_metadata=False, **kw)


def test_bake_keeps_every_mesh_it_read_in_the_store_as_the_reader_made_it(baked):
    d, stage_path, cached, _ = baked
    man = cached.manifest
    section = man["scene"]
    stage = open_stage(stage_path)
    want = load_scene(stage, 1.0, **{k: (tuple(v) if k == "purposes" else v)
                                     for k, v in man["settings"]["scene"].items()}).meshes
    assert section["meshes"] == len(want) == 3 and section["sss_meshes"] == 2
    assert section["stage_hash"] == man["stage"]["hash"] and section["settings"] == man["settings"]["scene"]
    assert section["triangles"] == sum(len(m.triangles) for m in want) > 12 * 4  # the cubes were refined
    for name in ARRAYS:  # listed with bytes and CRC32C like the tree's files
        spec = man["store"]["arrays"][name]
        assert f"{name}/zarr.json" in man["store"]["files"] and spec["encoding"] == "raw"
        assert any(rel.startswith(name + "/c/") for rel in man["store"]["files"]) == (spec["shape"][0] > 0), name
    assert man["store"]["arrays"]["scene/normal_fixes"]["shape"] == [0]  # smooth normals: one per point
    got = read_scene(open_cloud(cached.path))
    assert [m.prim_path for m in got] == [m.prim_path for m in want]
    for a, b in zip(got, want, strict=True):
        for field in ("points", "triangles", "normals"):
            x, y = getattr(a, field), getattr(b, field)
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), (a.prim_path, field)
        assert (a.group, a.purpose, a.is_sss) == (b.group, b.purpose, b.is_sss)
        if a.is_sss:
            assert a.material.to_dict() == b.material.to_dict()
            assert (a.material.eta, a.material.weight) == (b.material.eta, b.material.weight)
    assert cached.stats["disk"]["scene_bytes"] == sum(man["store"]["arrays"][n]["bytes"] for n in ARRAYS)
    assert "scene_write" in cached.stats["phases"]


def test_instanced_meshes_come_back_the_same(tmp_path):
    stage_path = make_instancing_stage(tmp_path / "inst.usda")
    res = pointsss.bake(stage_path, 1, tmp_path / "cloud", spacing=0.1)
    want = load_scene(open_stage(stage_path), 1.0, purposes=("default", "render")).meshes
    got = read_scene(open_cloud(res.path))
    assert len(got) == len(want) == 7
    for a, b in zip(got, want, strict=True):
        assert a.prim_path == b.prim_path and a.group == b.group
        assert a.points.tobytes() == b.points.tobytes() and a.normals.tobytes() == b.normals.tobytes()
        assert a.triangles.tobytes() == b.triangles.tobytes()
        assert a.info["source_prim"] == b.info["source_prim"]


def test_corner_normals_that_differ_at_a_point_come_back_bit_for_bit(tmp_path):
    """Authored per-face normals give each point of a box three corner normals (and a -0.0)."""
    from scenes import box_arrays

    stage = make_stage(tmp_path / "faceted.usda")
    sss = add_sss_material(stage, "/World/Looks/SSS", "standard_surface", scale=0.1)
    pts, counts, idx = box_arrays(1.0)
    face_n = [(0.0, 0.0, -1.0), (0.0, 0.0, 1.0), (-0.0, -1.0, 0.0), (0.0, 1.0, -0.0), (-1.0, 0.0, 0.0),
              (1.0, 0.0, 0.0)]  # -z +z -y +y -x +x
    from scenes import add_mesh

    add_mesh(stage, "/World/Faceted", pts, counts, idx, normals=face_n, normals_interpolation="uniform",
             material=sss)
    add_distant_light(stage, "/World/Sun")
    stage.GetRootLayer().Save()
    res = pointsss.bake(str(tmp_path / "faceted.usda"), 1, tmp_path / "cloud", spacing=0.1)
    assert res.manifest["store"]["arrays"]["scene/normal_fixes"]["shape"][0] > 0
    want = load_scene(open_stage(str(tmp_path / "faceted.usda")), 1.0).meshes
    got = read_scene(open_cloud(res.path))
    assert [m.normals.tobytes() for m in got] == [m.normals.tobytes() for m in want]


def test_a_tile_from_the_cloud_scene_is_byte_identical_to_one_from_the_stage(baked, tmp_path):
    d, stage, cached, _ = baked
    a = _tile(stage, cached.path, tmp_path / "cloud.exr")
    b = _tile(stage, cached.path, tmp_path / "stage.exr", scene_from="stage")
    assert a["settings"]["scene_from"] == "cloud" and "scene_from_reason" not in a["settings"]
    assert b["settings"]["scene_from"] == "stage" and "asked for" in b["settings"]["scene_from_reason"]
    assert a["counts"]["shading_points"] > 100 and a["counts"]["edge_corrected_points"] > 0
    assert a["counts"]["scene_triangles"] == b["counts"]["scene_triangles"] == cached.manifest["scene"]["triangles"]
    assert (tmp_path / "cloud.exr").read_bytes() == (tmp_path / "stage.exr").read_bytes()


def test_a_cloud_without_the_scene_still_renders_the_same_bytes_from_the_stage(baked, tmp_path):
    d, stage, cached, plain = baked
    assert "scene" not in plain.manifest and not any(k.startswith("scene/") for k in plain.manifest["store"]["files"])
    rec = _tile(stage, plain.path, tmp_path / "old.exr")
    assert rec["settings"]["scene_from"] == "stage"
    assert "holds no scene" in rec["settings"]["scene_from_reason"]
    _tile(stage, cached.path, tmp_path / "new.exr")
    # the two clouds differ only by the scene arrays: the same points, so the same pixels
    assert read_exr(tmp_path / "old.exr").channels["R"].tobytes() == read_exr(tmp_path / "new.exr").channels["R"].tobytes()


def test_any_tiling_through_the_cloud_scene_assembles_to_the_1x1_frame(baked, tmp_path):
    d, stage, cached, _ = baked
    _tile(stage, cached.path, tmp_path / "one.exr")
    paths = []
    for i in range(6):
        p = tmp_path / f"t{i}.exr"
        # a long-lived worker keeps the cloud's scene between tiles: the second tile on takes it from memory
        evaluate_tile(stage, 1, cached.path, i, (3, 2), p, camera="/World/Camera", resolution=RES,
                      time_metadata=False)
        paths.append(p)
    assemble(paths, tmp_path / "frame.exr", time_metadata=False)
    one, frame = read_exr(tmp_path / "one.exr"), read_exr(tmp_path / "frame.exr")
    for name in CHANNELS:
        assert one.channels[name].tobytes() == frame.channels[name].tobytes(), name


def test_a_damaged_scene_array_is_a_cloud_error_naming_it(baked, tmp_path):
    d, stage, cached, _ = baked
    broken = tmp_path / "cloud"
    shutil.copytree(cached.path, broken)
    shard = sorted(p for p in (broken / NORMALS / "c").rglob("*") if p.is_file())[-1]
    data = bytearray(shard.read_bytes())
    data[len(data) // 3] ^= 0xFF  # same size: only the checksums can tell
    shard.write_bytes(bytes(data))
    with pytest.raises(CloudError, match=r"scene/vertex_normals.*failed its checksum.*re-run the bake"):
        _tile(stage, broken, tmp_path / "t.exr")
    problems = open_cloud(broken).check()
    assert any("scene/vertex_normals" in p for p in problems)
    assert not (tmp_path / "t.exr").exists()


def test_a_truncated_scene_file_is_refused_when_the_cloud_is_opened(baked, tmp_path):
    d, stage, cached, _ = baked
    broken = tmp_path / "cloud"
    shutil.copytree(cached.path, broken)
    shard = sorted(p for p in (broken / "scene" / "points" / "c").rglob("*") if p.is_file())[0]
    shard.write_bytes(shard.read_bytes()[:-7])
    with pytest.raises(CloudError, match=r"scene/points/c/\S+ is truncated"):
        _tile(stage, broken, tmp_path / "t.exr")


def test_a_scene_read_for_other_settings_is_not_used(baked, tmp_path):
    d, stage, cached, _ = baked
    section = cached.manifest["scene"]
    key = {k: section[k] for k in ("stage_hash", "frame", "time_code", "settings", "variants")}
    assert scene_mismatch(section, key) is None
    assert "other scene settings" in scene_mismatch(section, {**key, "settings": {**key["settings"], "spacing": 1.0}})
    assert "another version of the stage" in scene_mismatch(section, {**key, "stage_hash": "0" * 64})
    assert "time code 1.0, not 2.0" in scene_mismatch(section, {**key, "time_code": 2.0})
    assert "variant" in scene_mismatch(section, {**key, "variants": {"look": "b"}})
    assert scene_key(stage_hash=key["stage_hash"], frame=1, time_code=1, settings=key["settings"],
                     variants=None) == key


def test_a_stale_cloud_used_anyway_reads_the_edited_stage(baked, tmp_path):
    d, stage, cached, _ = baked
    edited = tmp_path / "shot.usda"
    shutil.copy(stage, edited)
    from pxr import Usd, UsdGeom

    s = Usd.Stage.Open(str(edited))
    UsdGeom.Xformable(s.GetPrimAtPath("/World/Bar")).AddTranslateOp().Set((0.5, 0.0, 0.0))
    s.GetRootLayer().Save()
    rec = _tile(str(edited), cached.path, tmp_path / "t.exr", allow_stale_cloud=True)
    assert rec["settings"]["scene_from"] == "stage"
    assert "another version of the stage" in rec["settings"]["scene_from_reason"]


def test_the_cloud_scene_section_is_in_the_schema(baked):
    from pointsss.cloud.manifest import validate_manifest

    man = json.loads(json.dumps(baked[2].manifest))
    validate_manifest(man)
    man["scene"]["unknown"] = 1
    with pytest.raises(CloudError, match="unknown"):
        validate_manifest(man)


def test_an_unknown_scene_source_is_refused(baked, tmp_path):
    from pointsss.errors import InputError

    d, stage, cached, _ = baked
    with pytest.raises(InputError, match="scene_from 'disk'"):
        _tile(stage, cached.path, tmp_path / "t.exr", scene_from="disk")


def test_points_outside_the_checks_of_the_reader_are_refused(baked, tmp_path):
    """A store re-signed with a scene array whose rows disagree with its mesh records is a CloudError."""
    d, stage, cached, _ = baked
    broken = tmp_path / "cloud"
    shutil.copytree(cached.path, broken)
    store = open_cloud(broken)
    rec = store.manifest
    rec["scene"]["meshes"] += 1
    from pointsss.cloud.manifest import MANIFEST_NAME, manifest_id

    rec["id"] = manifest_id(rec)
    (broken / MANIFEST_NAME).write_text(json.dumps(rec))
    with pytest.raises(CloudError, match="scene/records .* holds 3 meshes, its manifest 4"):
        read_scene(open_cloud(broken))


def test_a_scene_array_claiming_an_absurd_size_is_refused_before_anything_is_allocated(baked, tmp_path):
    """Manifest (re-signed) and zarr.json agree on 2^40 rows: a CloudError, not an allocation."""
    from pointsss.cloud.manifest import MANIFEST_NAME, manifest_id

    d, stage, cached, _ = baked
    broken = tmp_path / "cloud"
    shutil.copytree(cached.path, broken)
    rec = json.loads((broken / MANIFEST_NAME).read_text())
    rec["store"]["arrays"]["scene/points"]["shape"][0] = 2**40
    meta_path = broken / "scene" / "points" / "zarr.json"
    meta = json.loads(meta_path.read_text())
    meta["shape"][0] = 2**40
    meta_path.write_text(json.dumps(meta))
    rec["store"]["files"]["scene/points/zarr.json"]["bytes"] = meta_path.stat().st_size
    from pointsss.cloud.manifest import file_crc32c

    rec["store"]["files"]["scene/points/zarr.json"]["crc32c"] = file_crc32c(meta_path)
    rec["id"] = manifest_id(rec)
    (broken / MANIFEST_NAME).write_text(json.dumps(rec))
    with pytest.raises(CloudError, match=r"scene/points .*claims the shape \[1099511627776, 3\]"):
        _tile(stage, broken, tmp_path / "t.exr")
