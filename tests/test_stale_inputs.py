"""A cloud is stale when a file its stage reads besides its layers changes: a texture map, a
UDIM tile, a light's map, a MaterialX document or one it includes. The stale message names the
file; an unchanged stage keeps the cloud current; a missing texture gets the reader's error."""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
from pxr import Sdf, Usd, UsdShade

import pointsss
import scenes
from test_light_textures import sky_map, write_exr
from test_scene_mtlx_bindings import mtlx_shot, write_udim_tile
from test_textures import COLOUR_A, half_image, textured_plane_stage, write_image
from pointsss.cloud.manifest import RACY_MARGIN_NS, file_digest, load_manifest, stage_identity
from pointsss.errors import NotFoundError, PermissionDeniedError, StaleCloudError
from pointsss.evaluate import check_cloud_matches, evaluate_tile
from pointsss.scene import open_stage
from pointsss.scene.layers import open_confined_stage

SPACING = 0.5  # coarse: these tests are about the manifest, not the image


def bake(stage: str, out) -> dict:
    pointsss.bake(stage, 1, out, spacing=SPACING)
    return load_manifest(out)


def check(manifest: dict, stage: str, cloud="cloud") -> list[str]:
    return check_cloud_matches(manifest, open_stage(stage), 1.0, cloud_path=str(cloud))


def change_one_texel(path) -> None:
    """Rewrite ``path`` with one texel changed (in the same pixel format)."""
    buf = oiio.ImageBuf(str(path))
    px = np.array(buf.get_pixels(oiio.FLOAT))
    px[0, 0, 0] = px[0, 0, 0] * 0.5 + 0.25
    write_image(path, px, fmt=buf.spec().format)


def stale_message(manifest: dict, stage: str) -> str:
    with pytest.raises(StaleCloudError) as err:
        check(manifest, stage)
    return str(err.value)


def test_a_changed_texel_of_a_texture_makes_the_cloud_stale_naming_the_file(tmp_path):
    tex = half_image(tmp_path / "albedo.exr")
    stage = textured_plane_stage(tmp_path / "shot.usda", tex)
    man = bake(stage, tmp_path / "cloud")
    (entry,) = [e for e in man["stage"]["inputs"] if e["kind"] == "texture"]
    assert entry["path"] == tex and entry["prim"] == "/World/Looks/SSS/Tex" and len(entry["hash"]) == 128
    assert check(man, stage) == []
    change_one_texel(tex)
    msg = stale_message(man, stage)
    assert f"texture {tex} (of /World/Looks/SSS/Tex) changed since the bake" in msg, msg
    assert "--allow-stale-cloud" in msg
    # the tile itself refuses it, with the same message
    with pytest.raises(StaleCloudError, match=re.escape(f"texture {tex}")):
        evaluate_tile(stage, 1, tmp_path / "cloud", 0, (1, 1), tmp_path / "tile.exr", resolution=(8, 6))


def test_the_same_bytes_written_again_keep_the_cloud_current(tmp_path):
    tex = half_image(tmp_path / "albedo.exr")
    stage = textured_plane_stage(tmp_path / "shot.usda", tex)
    man = bake(stage, tmp_path / "cloud")
    data = Path(tex).read_bytes()
    with open(tex, "wb") as fh:  # a new mtime and ctime, the same content
        fh.write(data)
    assert check(man, stage) == []
    assert stage_identity(open_stage(stage))["hash"] == man["stage"]["hash"]


def test_a_changed_hdri_makes_the_cloud_stale_naming_the_map(tmp_path):
    stage_path = str(tmp_path / "shot.usda")
    stage = scenes.make_stage(stage_path)
    mat = scenes.add_sss_material(stage, "/World/Looks/SSS")
    scenes.add_plane(stage, "/World/Plane", 4.0, 2, material=mat)
    dome = scenes.add_dome_light(stage, intensity=1.0)
    sky = write_exr(tmp_path / "sky.exr", sky_map())
    dome.CreateTextureFileAttr(Sdf.AssetPath("./sky.exr"))
    stage.GetRootLayer().Save()
    man = bake(stage_path, tmp_path / "cloud")
    assert [(e["kind"], e["prim"]) for e in man["stage"]["inputs"]] == [("light texture", "/World/Dome")]
    assert check(man, stage_path) == []
    change_one_texel(sky)
    msg = stale_message(man, stage_path)
    assert f"light texture {sky} (of /World/Dome) changed since the bake" in msg, msg


def test_a_udim_tile_changed_or_added_makes_the_cloud_stale_naming_the_tile(tmp_path):
    shot = mtlx_shot(tmp_path)  # skin.mtlx reads textures/skin_albedo.<UDIM>.exr
    man = bake(shot, tmp_path / "cloud")
    tile = str(tmp_path / "looks" / "textures" / "skin_albedo.1001.exr")
    (entry,) = man["stage"]["inputs"]
    assert entry["path"] == tile and entry["file"].endswith("skin_albedo.1001.exr")
    assert check(man, shot) == []
    change_one_texel(tile)
    msg = stale_message(man, shot)
    assert f"texture {tile} (of /World/Looks/Materials/M_skin/NG_skin/albedo_map) changed" in msg, msg
    man = bake(shot, tmp_path / "cloud2")
    new_tile = str(tmp_path / "looks" / "textures" / "skin_albedo.1002.exr")
    write_udim_tile(new_tile, (0.5, 0.5, 0.5))
    msg = stale_message(man, shot)
    assert f"texture {new_tile} (of /World/Looks/Materials/M_skin/NG_skin/albedo_map) is new since the bake" in msg


def test_an_edited_mtlx_and_an_edited_include_make_the_cloud_stale_naming_them(tmp_path):
    shot = mtlx_shot(tmp_path)
    looks = tmp_path / "looks"
    (looks / "inc.mtlx").write_text('<?xml version="1.0"?>\n<materialx version="1.39">\n'
                                    '  <standard_surface name="SR_inc" type="surfaceshader">\n'
                                    '    <input name="base_color" type="color3" value="0.2, 0.2, 0.2" />\n'
                                    '  </standard_surface>\n</materialx>\n')
    plain = looks / "plain.mtlx"
    plain.write_text(plain.read_text().replace('<materialx version="1.39">',
                                               '<materialx version="1.39">\n  <xi:include href="inc.mtlx" />'))
    man = bake(shot, tmp_path / "cloud")
    assert [(e["kind"], e["path"]) for e in man["stage"]["inputs"] if e["kind"] == "mtlx include"] == \
        [("mtlx include", str(looks / "inc.mtlx"))]
    assert check(man, shot) == []
    (looks / "inc.mtlx").write_text((looks / "inc.mtlx").read_text().replace("0.2, 0.2, 0.2", "0.3, 0.2, 0.2"))
    msg = stale_message(man, shot)
    assert f"mtlx include {looks / 'inc.mtlx'} (of {plain}) changed since the bake" in msg, msg
    man = bake(shot, tmp_path / "cloud2")
    skin = looks / "skin.mtlx"
    skin.write_text(skin.read_text().replace('value="0.2"', 'value="0.25"'))
    msg = stale_message(man, shot)
    assert f"layer {skin} changed since the bake" in msg, msg


def test_a_same_size_edit_that_keeps_the_mtime_changes_the_digest(tmp_path):
    """The digest cache trusts (size, mtime, ctime) only for files older than the racy margin; an
    edit that puts the old mtime back still moves the ctime, which no user can set."""
    path = tmp_path / "map.bin"
    path.write_bytes(b"a" * 4096)
    old = time.time_ns() - 10 * RACY_MARGIN_NS
    os.utime(path, ns=(old, old))
    first = file_digest(str(path))
    assert file_digest(str(path)) == first
    st = os.stat(path)
    with open(path, "r+b") as fh:
        fh.write(b"b")
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert os.stat(path).st_size == st.st_size and os.stat(path).st_mtime_ns == st.st_mtime_ns
    assert file_digest(str(path)) != first
    assert file_digest(str(tmp_path / "nothing")) is None and file_digest(str(tmp_path)) is None


def test_a_missing_texture_is_the_readers_error(tmp_path):
    stage = textured_plane_stage(tmp_path / "shot.usda", str(tmp_path / "gone.exr"))
    with pytest.raises(NotFoundError, match=r"material /World/Looks/SSS: input subsurface_color reads texture "
                                            r"'.*gone\.exr'.*does not exist"):
        pointsss.bake(stage, 1, tmp_path / "cloud", spacing=SPACING)
    assert not (tmp_path / "cloud").exists()


def test_a_texture_deleted_after_the_bake_is_named_as_missing(tmp_path):
    tex = half_image(tmp_path / "albedo.exr")
    stage = textured_plane_stage(tmp_path / "shot.usda", tex)
    man = bake(stage, tmp_path / "cloud")
    os.remove(tex)
    with pytest.raises(NotFoundError, match=re.escape(f"texture {tex} (of /World/Looks/SSS/Tex), which cloud "
                                                      "cloud was baked with, is missing now")):
        check(man, stage)
    # used anyway: the reader names the material, input and file
    assert any("is missing now" in p for p in check_cloud_matches(man, open_stage(stage), 1.0, allow_stale=True))


def test_a_texture_on_a_material_without_sss_is_listed_but_never_read_as_missing(tmp_path):
    stage_path = str(tmp_path / "shot.usda")
    stage = Usd.Stage.Open(textured_plane_stage(stage_path, None))
    other = UsdShade.Shader.Define(stage, "/World/Looks/Other/Tex")
    other.CreateIdAttr("UsdUVTexture")
    other.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath("./not_there.png"))
    stage.GetRootLayer().Save()
    man = bake(stage_path, tmp_path / "cloud")
    assert [(e["file"], e["path"], e["hash"]) for e in man["stage"]["inputs"]] == [("./not_there.png", "", None)]
    assert check(man, stage_path) == []


def test_an_untextured_stage_keeps_the_hash_it_always_had(tmp_path):
    """No input files: the hash is the layers' alone, as before, so its earlier clouds stay current."""
    import hashlib

    stage = textured_plane_stage(tmp_path / "shot.usda", None)
    ident = stage_identity(open_stage(stage))
    assert ident["inputs"] == []
    h = hashlib.sha256()
    for layer in ident["layers"]:
        h.update(layer["hash"].encode())
    assert ident["hash"] == h.hexdigest()


def test_a_cloud_from_before_texture_records_is_stale_when_the_stage_has_textures(tmp_path):
    tex = half_image(tmp_path / "albedo.exr")
    stage = textured_plane_stage(tmp_path / "shot.usda", tex)
    man = bake(stage, tmp_path / "cloud")
    old = {**man, "stage": {k: v for k, v in man["stage"].items() if k != "inputs"}}
    old["stage"]["hash"] = "0" * 64
    with pytest.raises(StaleCloudError, match="did not record the stage's texture files"):
        check(old, stage)


def test_render_resume_re_bakes_a_frame_whose_texture_changed(tmp_path):
    tex = half_image(tmp_path / "albedo.exr")
    stage = textured_plane_stage(tmp_path / "shot.usda", tex)
    kw = dict(tiles=(1, 1), spacing=SPACING, resolution=(8, 6), time_metadata=False, jobs=1, edge_samples=0,
              resume=True)
    pointsss.render(stage, 1, tmp_path / "out", **kw)
    cloud = tmp_path / "out" / "clouds" / "0001"
    first = load_manifest(cloud)["id"]
    pointsss.render(stage, 1, tmp_path / "out", **kw)
    assert load_manifest(cloud)["id"] == first  # nothing changed: the bake was kept
    change_one_texel(tex)
    pointsss.render(stage, 1, tmp_path / "out", **kw)
    again = load_manifest(cloud)
    assert again["id"] != first and again["stage"]["inputs"][0]["hash"] == file_digest(tex)


def test_a_confined_stage_checks_each_udim_tile_and_each_mtlx_texture(tmp_path):
    inside, outside = tmp_path / "shot", tmp_path / "elsewhere"
    inside.mkdir()
    outside.mkdir()
    shot = mtlx_shot(inside)
    checked = open_confined_stage(shot, [str(inside)])
    assert str(inside / "looks" / "textures" / "skin_albedo.1001.exr") in checked.assets
    # a tile that is a link leading out of the roots is refused before anything reads it
    write_udim_tile(str(outside / "skin_albedo.1002.exr"), COLOUR_A)
    os.symlink(outside / "skin_albedo.1002.exr", inside / "looks" / "textures" / "skin_albedo.1002.exr")
    with pytest.raises(PermissionDeniedError, match=r"skin_albedo\.1002\.exr.*outside the roots"):
        open_confined_stage(shot, [str(inside)])


def test_inspect_lists_the_files_the_stage_hash_covers(tmp_path, capsys):
    from pointsss.cli.main import main

    tex = half_image(tmp_path / "albedo.exr")
    bake(textured_plane_stage(tmp_path / "shot.usda", tex), tmp_path / "cloud")
    assert main(["inspect", str(tmp_path / "cloud"), "--json"]) == 0
    import json

    info = json.loads(capsys.readouterr().out)
    assert [(e["kind"], e["path"], e["prim"]) for e in info["stage_inputs"]] == [("texture", tex, "/World/Looks/SSS/Tex")]
    assert main(["inspect", str(tmp_path / "cloud")]) == 0
    assert "texture: " in capsys.readouterr().out
