"""The whole pipeline on this machine: bake, tiles in worker processes, assembly."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pointsss.cli.main import main as cli_main
from pointsss.errors import InputError
from pointsss.evaluate.exr import CHANNELS, read_exr
from pointsss.limits import parse_frames
from pointsss.naming import frame_path
from pointsss.shot.render import render
from pointsss.evaluate.tile import evaluate_tile
from scenes import add_camera, add_distant_light, add_plane, add_sss_material, make_stage

ILLUMINANCE = 2.0
LIGHT_COLOUR = (1.0, 0.5, 0.25)  # a channel swap anywhere shows
RES = (24, 16)
SHADING = dict(disk_scale=3.0, k=16, spp=4)


def uniform_plane_stage(path):
    """A 16-unit SSS plane under a sun straight down, camera 10 units above:
    the view (7.2 x 4.8 units) plus the red profile's reach (2.4 units) stays
    inside the plane, so every pixel sees an infinite uniformly lit plane."""
    stage = make_stage(path)
    mat = add_sss_material(stage, "/World/Looks/SSS", "standard_surface", color=(0.8, 0.5, 0.3),
                           radius=(1.0, 0.5, 0.25), scale=0.1)
    add_plane(stage, "/World/Plane", 16.0, 1, material=mat)
    add_distant_light(stage, "/World/Sun", direction=(0.0, 0.0, -1.0), intensity=ILLUMINANCE, color=LIGHT_COLOUR)
    add_camera(stage, "/World/Camera", position=(0.0, 0.0, 10.0))
    stage.GetRootLayer().Save()
    return str(path)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    d = tmp_path_factory.mktemp("render")
    stage = uniform_plane_stage(d / "shot.usda")
    out = d / "out"
    # 0.025 units = 1 mean free path of the blue channel; smooth lighting,
    # so the wider disk (disk_scale 3, k 16) that suits it
    frames = render(stage, "1-2", out, tiles=(2, 2), spacing=0.025, camera="/World/Camera",
                    resolution=RES, jobs=2, **SHADING)
    return d, stage, out, frames


def test_uniform_plane_matches_the_closed_form_through_camera_rays_and_fresnel(rendered):
    from pointsss.lighting import fresnel_transmittance
    from pointsss.scene import open_stage
    from pointsss.scene.camera import resolve_camera
    from pointsss.scene import load_scene

    d, stage_path, out, frames = rendered
    img = read_exr(frames[0])
    stage = open_stage(stage_path)
    mat = load_scene(stage, 1.0).sss_meshes[0].material
    prof = mat.make_profile()
    eta = mat.eta
    # E = illuminance · colour · cos θi · F_t(η, cos θi), per channel; M = E · ∫Rd; L = F_t(η, ω_o)/π · M
    e = ILLUMINANCE * np.asarray(LIGHT_COLOUR) * fresnel_transmittance(eta, 1.0)
    cam = resolve_camera(stage, 1.0, "/World/Camera", RES)
    _, dirs, pixel, weights = cam.generate_rays(None, SHADING["spp"])
    # the box filter of F_t(η, ω_o) over each pixel's camera rays
    ft = np.bincount(pixel, weights=weights * fresnel_transmittance(eta, -dirs[:, 2]))
    want = (ft / np.pi)[:, None] * e[None, :] * prof.total_reflectance()[None, :]
    got = np.stack([img.channels[c] for c in "RGB"], -1).reshape(-1, 3)
    rel = got / want - 1.0
    # measured: every pixel within 0.25 / 0.2 / 0.72 % (R / G / B); mean -0.14 / -0.04 / 0.21 %
    assert np.abs(rel).max() < 0.01, np.abs(rel).max(axis=0)
    assert np.all(np.abs(rel.mean(axis=0)) < 0.005), rel.mean(axis=0)
    for c, name in enumerate("RGB"):
        np.testing.assert_allclose(img.channels[f"sss_irradiance.{name}"], e[c], rtol=1e-5)
    assert np.all(img.channels["A"] == 1.0)


def test_render_layout_and_frame_stats(rendered):
    d, stage_path, out, frames = rendered
    assert frames == [out / "shot.0001.exr", out / "shot.0002.exr"]
    assert frame_path(out, stage_path, 1) == frames[0]
    for f in (1, 2):
        assert (out / "clouds" / f"{f:04d}" / "manifest.json").is_file()
        assert sorted(p.name for p in (out / "tiles" / f"{f:04d}").glob("*.exr")) == [f"tile.{i}.exr" for i in range(4)]
        sdir = out / "stats" / f"{f:04d}"
        names = sorted(p.name for p in sdir.glob("*.stats.json"))
        assert names == ["assemble.stats.json", "bake.stats.json", "frame.stats.json",
                         *[f"tile.{i}.stats.json" for i in range(4)]]
        frame = json.loads((sdir / "frame.stats.json").read_text())
        tiles = [json.loads((sdir / f"tile.{i}.stats.json").read_text()) for i in range(4)]
        bake = json.loads((sdir / "bake.stats.json").read_text())
        assert frame["kind"] == "frame" and frame["frame"] == f
        assert frame["counts"]["shading_points"] == sum(t["counts"]["shading_points"] for t in tiles) \
            == RES[0] * RES[1] * SHADING["spp"]
        assert frame["counts"]["samples"] == bake["counts"]["samples"] > 0
        assert frame["disk"]["bytes_read"] == sum(t["disk"]["bytes_read"] for t in tiles) + \
            json.loads((sdir / "assemble.stats.json").read_text())["disk"]["bytes_read"]
        wall = sum(t["phases"]["traversal"]["wall_s"] for t in tiles)
        assert frame["phases"]["traversal"]["wall_s"] == pytest.approx(wall)
        assert "sampling" in frame["phases"] and "exr_write" in frame["phases"]
        assert frame["outputs"] == [str(out / f"shot.{f:04d}.exr")]


def test_rendered_frame_equals_one_full_frame_tile_bit_for_bit(rendered, tmp_path):
    d, stage_path, out, frames = rendered
    evaluate_tile(stage_path, 1, out / "clouds" / "0001", 0, (1, 1), tmp_path / "full.exr", camera="/World/Camera",
                  resolution=RES, **SHADING)
    full, frame = read_exr(tmp_path / "full.exr"), read_exr(frames[0])
    for name in CHANNELS:
        assert full.channels[name].tobytes() == frame.channels[name].tobytes(), name
    # a static stage: both frames bake the same cloud and give the same pixels
    other = read_exr(frames[1])
    assert all(other.channels[n].tobytes() == frame.channels[n].tobytes() for n in CHANNELS)


def test_parse_frames():
    assert parse_frames("1001-1003") == [1001, 1002, 1003]
    assert parse_frames("1") == [1]
    assert parse_frames("1,3,5-7") == [1, 3, 5, 6, 7]
    assert parse_frames("1-9x4") == [1, 5, 9]
    for bad in ("", "a-b", "5-1", "1-3x0", "1--2"):
        with pytest.raises(InputError, match="frame"):
            parse_frames(bad)


def test_cli_render_one_frame(tmp_path, capsys):
    stage = uniform_plane_stage(tmp_path / "plate.usda")
    code = cli_main(["render", stage, "--frames", "7", "--out", str(tmp_path / "out"), "--tiles", "1x2",
                     "--jobs", "1", "--spacing", "0.1", "--resolution", "12x8", "--camera", "/World/Camera",
                     "--no-disk"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert (tmp_path / "out" / "plate.0007.exr").is_file()
    assert "rendered 1 frame" in captured.out
    img = read_exr(tmp_path / "out" / "plate.0007.exr")
    assert img.data_window == (0, 0, 12, 8)
    assert json.loads(img.metadata["pointsss:settings"])["disk"] is False


def test_cli_render_errors(tmp_path, capsys):
    assert cli_main(["render", str(tmp_path / "nope.usda"), "--frames", "1", "--out", str(tmp_path / "o")]) != 0
    assert "does not exist" in capsys.readouterr().err
    stage = uniform_plane_stage(tmp_path / "p.usda")
    assert cli_main(["render", stage, "--frames", "3-1", "--out", str(tmp_path / "o")]) == 2
    assert "ends before it starts" in capsys.readouterr().err
    assert cli_main(["render", stage, "--frames", "1", "--out", str(tmp_path / "o"), "--workers", "h:1"]) == 2
    assert "--bake-service and --workers go together" in capsys.readouterr().err


def test_render_twice_without_time_metadata_gives_the_same_bytes(tmp_path):
    stage = uniform_plane_stage(tmp_path / "again.usda")
    kw = dict(tiles=(2, 1), spacing=0.1, camera="/World/Camera", resolution=(12, 8), jobs=1, time_metadata=False)
    (a,) = render(stage, "3", tmp_path / "a", **kw)
    (b,) = render(stage, "3", tmp_path / "b", **kw)
    assert a.read_bytes() == b.read_bytes()
    for i in range(2):
        ta = (tmp_path / "a" / "tiles" / "0003" / f"tile.{i}.exr").read_bytes()
        assert ta == (tmp_path / "b" / "tiles" / "0003" / f"tile.{i}.exr").read_bytes()


def test_two_group_stage_renders_every_plane_and_its_tiles_match(tmp_path):
    """Planes A and B share the group "skin", C is its own: each is shaded
    with its group's cloud points, the gaps stay empty."""
    from scenes import make_two_group_stage

    stage = make_two_group_stage(tmp_path / "groups.usda")
    (frame,) = render(stage, "1", tmp_path / "out", tiles=(3, 1), spacing=0.1, camera="/World/Camera",
                      resolution=(36, 24), jobs=2)
    img = read_exr(frame)
    r, a = img.channels["R"], img.channels["A"]
    # the camera at z = 20 sees x in [-7.2, 7.2], 0.4 units per pixel: plane centres at
    # columns 5 (A), 18 (B), 30 (C); column 11 (x = -2.6) and 24 (x = 2.6) fall in the gaps
    for col in (5, 18, 30):
        assert a[12, col] == 1.0 and r[12, col] > 0.0, col
    for col in (11, 24):
        assert a[12, col] == 0.0 and r[12, col] == 0.0, col
    manifest = json.loads((tmp_path / "out" / "clouds" / "0001" / "manifest.json").read_text())
    assert sorted(g["name"] for g in manifest["groups"]) == ["/World/C", "skin"]
    evaluate_tile(stage, 1, tmp_path / "out" / "clouds" / "0001", 0, (1, 1), tmp_path / "full.exr",
                  camera="/World/Camera", resolution=(36, 24))
    full = read_exr(tmp_path / "full.exr")
    assert all(full.channels[n].tobytes() == img.channels[n].tobytes() for n in CHANNELS)
