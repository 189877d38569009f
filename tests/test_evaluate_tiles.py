"""Tile evaluation against clouds of controlled density.

The clouds here are written through the real store (pointsss.cloud.store)
from points sampled by the test itself on a jittered grid, so that density
and placement are known exactly; the whole-pipeline tests (with the bake)
are in test_render_pipeline.py.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pointsss.cli.main import main as cli_main
from pointsss.errors import InputError, NotFoundError, OutputError, StaleCloudError
from pointsss.evaluate.assemble import assemble
from pointsss.evaluate.exr import CHANNELS, TIMING_KEYS, read_exr
from pointsss.evaluate.tile import evaluate_tile
from scenes import add_camera, add_distant_light, add_plane, add_sss_material, make_stage

RES = (32, 24)
MATERIAL = dict(color=(0.8, 0.5, 0.3), radius=(1.0, 0.5, 0.25), scale=0.2)


def plane_stage(path, *, size=8.0, light_dir=(0.0, 0.0, -1.0), half_shadow=False, scale=MATERIAL["scale"]):
    """A plane lit by a sun, camera 10 units above. With ``half_shadow`` the
    sun comes in at 45° and a slab outside the camera's view shades x < 0,
    so that the image holds a shadow edge along x = 0."""
    stage = make_stage(path)
    mat = add_sss_material(stage, "/World/Looks/SSS", "standard_surface", **{**MATERIAL, "scale": scale})
    add_plane(stage, "/World/Plane", size, 1, material=mat)
    add_distant_light(stage, "/World/Sun", direction=(1.0, 0.0, -1.0) if half_shadow else light_dir, intensity=2.0)
    add_camera(stage, "/World/Camera", position=(0.0, 0.0, 10.0))
    if half_shadow:
        plain = add_sss_material(stage, "/World/Looks/Plain", "plain")
        from scenes import add_box

        add_box(stage, "/World/Occluder", (20.0, size * 4, 0.1), (-14.0, 0.0, 4.0), material=plain)
    stage.GetRootLayer().Save()
    return str(path)


def grid_cloud(stage_path, frame, out, spacing, *, seed=0, jitter=0.5, chunk_size=256):
    """Sample the stage's SSS meshes on a jittered grid of ``spacing``, light
    the samples with the shared lighting module, and write a cloud store."""
    from pointsss.cloud.manifest import new_manifest, stage_hash
    from pointsss.cloud.pointcloud import PointCloud
    from pointsss.cloud.store import write_cloud
    from pointsss.lighting import LightRig, RayScene
    from pointsss.scene import load_scene, open_stage

    stage = open_stage(stage_path)
    scene = load_scene(stage, frame)
    rs = RayScene(scene.meshes)
    rng = np.random.default_rng(seed)
    pos, nrm, area, grp, groups = [], [], [], [], []
    for gid, m in enumerate(scene.sss_meshes):
        lo, hi = m.points.min(axis=0), m.points.max(axis=0)
        xs = np.arange(lo[0] + spacing / 2, hi[0], spacing)
        ys = np.arange(lo[1] + spacing / 2, hi[1], spacing)
        gx, gy = np.meshgrid(xs, ys)
        p = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, lo[2])], -1)
        p[:, :2] += rng.uniform(-jitter, jitter, (len(p), 2)) * spacing
        pos.append(p)
        nrm.append(np.tile([0.0, 0.0, 1.0], (len(p), 1)))
        area.append(np.full(len(p), spacing * spacing))
        grp.append(np.full(len(p), gid))
        prof = m.material.make_profile()
        groups.append({"id": gid, "name": m.group, "prims": [m.prim_path], "count": len(p),
                       "area": float(len(p) * spacing * spacing), "profile": prof.to_dict()})
    pos, nrm, area, grp = map(np.concatenate, (pos, nrm, area, grp))
    rig = LightRig.from_stage(stage, frame)
    eta = scene.sss_meshes[0].material.eta
    E = rig.irradiance(pos, nrm.astype(np.float32), eta, rs)
    cloud = PointCloud(pos, nrm.astype(np.float32), area.astype(np.float32), E, grp.astype(np.int32),
                       chunk_size=chunk_size)
    man = new_manifest(stage_path=str(stage_path), stage_hash=stage_hash(stage), frame=frame, groups=groups,
                       settings={"spacing": spacing})
    write_cloud(out, cloud, man, codec="lossless")
    return cloud, groups


@pytest.fixture(scope="module")
def plane(tmp_path_factory):
    d = tmp_path_factory.mktemp("plane")
    # mean free paths 0.05 / 0.025 / 0.0125: the profile reaches about 1.2
    # units, so a quarter of the 7.2 x 4.8 view needs only part of a 12-unit plane
    stage = plane_stage(d / "shot.usda", size=12.0, scale=0.05)
    grid_cloud(stage, 1.0, d / "cloud", 0.1)
    return d, stage


def _run(stage, cloud, out, index=0, tiles=(1, 1), **kw):
    return evaluate_tile(stage, 1.0, cloud, index, tiles, out, resolution=RES, camera="/World/Camera", **kw)


def test_tile_outputs_layers_stats_and_reads_only_nearby_chunks(plane, tmp_path):
    d, stage = plane
    st = _run(stage, d / "cloud", tmp_path / "t.exr", index=3, tiles=(2, 2))
    img = read_exr(tmp_path / "t.exr")
    assert img.data_window == (16, 12, 32, 24) and img.display == RES
    assert set(img.channels) == set(CHANNELS)
    assert img.metadata["pointsss:manifest_id"] and "pointsss:time_s" in img.metadata
    assert np.all(img.channels["A"] == 1.0)          # every pixel sees the plane
    assert np.all(img.channels["sss_alpha.Y"] > 0)   # disk radius from the k-NN
    assert np.all(img.channels["sss_nodes.Y"] > 0)
    rgb = np.stack([img.channels[c] for c in "RGB"], -1)
    assert np.all(rgb > 0) and np.all(rgb[..., 0] > rgb[..., 2])
    # local + global = exitance, and radiance = F_t/π · M
    m = img.channels["sss_local.R"] + img.channels["sss_global.R"]
    ratio = img.channels["R"] / m
    assert 0.25 < ratio.min() <= ratio.max() < 1 / np.pi
    rec = json.loads((tmp_path / "t.stats.json").read_text())
    assert rec == st and rec["kind"] == "tile" and rec["tile"]["window"] == [16, 12, 32, 24]
    assert rec["counts"]["shading_points"] == 16 * 12 and rec["counts"]["pixels"] == 16 * 12
    assert rec["counts"]["nodes_visited"] > 0
    for phase in ("camera_rays", "irradiance", "knn", "traversal", "store_read", "exr_write"):
        assert phase in rec["phases"]
    # the tile sees 3.6 x 2.4 units of the plane, plus the profile's reach
    assert 0 < rec["disk"]["chunks_read"] < rec["disk"]["chunks_total"]
    assert rec["disk"]["bytes_read"] > 0


def test_tiles_assembled_equal_one_full_frame_tile_bit_for_bit(plane, tmp_path):
    d, stage = plane
    _run(stage, d / "cloud", tmp_path / "full.exr", spp=2)
    paths = []
    for i in range(6):
        p = tmp_path / f"t{i}.exr"
        _run(stage, d / "cloud", p, index=i, tiles=(3, 2), spp=2)
        paths.append(p)
    assemble(paths, tmp_path / "frame.exr")
    full, frame = read_exr(tmp_path / "full.exr"), read_exr(tmp_path / "frame.exr")
    for name in CHANNELS:
        assert full.channels[name].tobytes() == frame.channels[name].tobytes(), name


def test_same_input_twice_gives_the_same_bytes(plane, tmp_path):
    d, stage = plane
    a, b = tmp_path / "a.exr", tmp_path / "b.exr"
    _run(stage, d / "cloud", a, index=1, tiles=(2, 2), spp=3, time_metadata=False)
    _run(stage, d / "cloud", b, index=1, tiles=(2, 2), spp=3, time_metadata=False)
    assert a.read_bytes() == b.read_bytes()
    # with the wall time in the header, only that attribute differs
    c = tmp_path / "c.exr"
    _run(stage, d / "cloud", c, index=1, tiles=(2, 2), spp=3)
    ia, ic = read_exr(a), read_exr(c)
    assert {k: v for k, v in ic.metadata.items() if k not in TIMING_KEYS} == ia.metadata
    assert all(ia.channels[n].tobytes() == ic.channels[n].tobytes() for n in CHANNELS)


def test_disk_beats_plain_at_low_density_against_a_dense_brute_force_reference(tmp_path):
    """At 2 mean free paths between samples the plain sum is splotchy; the
    disk-corrected one stays near the dense reference."""
    stage = plane_stage(tmp_path / "edge.usda", half_shadow=True)
    from pointsss.integrator import brute_force_exitance
    from pointsss.scene import load_scene, open_stage

    mfp_blue = MATERIAL["radius"][2] * MATERIAL["scale"]  # 0.05
    low = 2.0 * mfp_blue
    grid_cloud(stage, 1.0, tmp_path / "low", low, seed=1)
    ref_cloud, _ = grid_cloud(stage, 1.0, tmp_path / "dense", low / 6, seed=2, chunk_size=4096)
    kw = dict(resolution=(24, 16), camera="/World/Camera")
    evaluate_tile(stage, 1.0, tmp_path / "low", 0, (1, 1), tmp_path / "disk.exr", disk=True, **kw)
    evaluate_tile(stage, 1.0, tmp_path / "low", 0, (1, 1), tmp_path / "plain.exr", disk=False, **kw)
    # reference: brute force over the dense cloud at the same shading points
    evaluate_tile(stage, 1.0, tmp_path / "dense", 0, (1, 1), tmp_path / "dense.exr", disk=False,
                  max_solid_angle=1e-4, **kw)
    scene_stage = open_stage(stage)
    scene = load_scene(scene_stage, 1.0)
    prof = scene.sss_meshes[0].material.make_profile()
    from pointsss.scene.camera import resolve_camera

    cam = resolve_camera(scene_stage, 1.0, "/World/Camera", (24, 16))
    o, dirs, _, _ = cam.generate_rays(None, 1)
    t = -o[:, 2] / dirs[:, 2]
    pts = o + dirs * t[:, None]
    m_ref = brute_force_exitance(ref_cloud, prof, pts, np.zeros(len(pts), np.int32))
    dense = read_exr(tmp_path / "dense.exr")
    m_dense = np.stack([dense.channels[f"sss_local.{c}"] + dense.channels[f"sss_global.{c}"] for c in "RGB"], -1)
    # the tight-tree dense image agrees with brute force, to 0.2 % of each channel's peak
    assert np.all(np.abs(m_dense.reshape(-1, 3) - m_ref) <= 2e-3 * m_ref.max(axis=0))

    def rel_rmse(path):
        """Relative RMSE per channel over the pixels the reference lights
        above 5 % of its peak (the shadow's far side carries no signal)."""
        img = read_exr(path)
        m = np.stack([img.channels[f"sss_local.{c}"] + img.channels[f"sss_global.{c}"] for c in "RGB"], -1)
        m = m.reshape(-1, 3)
        out = []
        for c in range(3):
            sel = m_ref[:, c] > 0.05 * m_ref[:, c].max()
            out.append(float(np.sqrt(np.mean(((m[sel, c] - m_ref[sel, c]) / m_ref[sel, c]) ** 2))))
        return np.array(out)

    e_disk, e_plain = rel_rmse(tmp_path / "disk.exr"), rel_rmse(tmp_path / "plain.exr")
    # measured: disk 0.027 / 0.061 / 0.141, plain 0.062 / 0.159 / 0.322 (R / G / B)
    assert np.all(e_disk < 0.6 * e_plain), (e_disk, e_plain)
    assert e_disk[2] < 0.2 < 0.25 < e_plain[2], (e_disk, e_plain)


def test_stale_cloud_is_refused_unless_allowed(plane, tmp_path):
    d, stage = plane
    with pytest.raises(StaleCloudError, match="frame 1.0, not frame 2"):
        evaluate_tile(stage, 2.0, d / "cloud", 0, (1, 1), tmp_path / "x.exr", resolution=RES,
                      camera="/World/Camera")
    assert not (tmp_path / "x.exr").exists()
    edited = plane_stage(tmp_path / "shot.usda", size=12.0, scale=0.05, light_dir=(0.3, 0.0, -1.0))
    with pytest.raises(StaleCloudError, match="another version of the stage.*--allow-stale-cloud"):
        _run(edited, d / "cloud", tmp_path / "y.exr")
    st = _run(edited, d / "cloud", tmp_path / "y.exr", allow_stale_cloud=True)
    assert st["settings"]["allow_stale_cloud"] is True
    assert "another version" in read_exr(tmp_path / "y.exr").metadata["pointsss:stale_cloud"]


def test_errors_are_clear(plane, tmp_path):
    d, stage = plane
    with pytest.raises(NotFoundError, match="bake frame 1"):
        _run(stage, tmp_path / "nope", tmp_path / "x.exr")
    with pytest.raises(InputError, match="tile index 4 is out of range"):
        _run(stage, d / "cloud", tmp_path / "x.exr", index=4, tiles=(2, 2))
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OutputError, match="cannot write"):
        _run(stage, d / "cloud", blocker / "x.exr")


@pytest.mark.parametrize("case", ["missing", "stale", "range", "unwritable"])
def test_cli_errors_exit_non_zero_with_one_line(plane, tmp_path, capsys, case):
    d, stage = plane
    blocker = tmp_path / "file"
    blocker.write_text("x")
    args = {"missing": dict(cloud=str(tmp_path / "nope")), "stale": dict(frame="2"),
            "range": dict(tile="9"), "unwritable": dict(out=str(blocker / "t.exr"))}[case]
    a = dict(frame="1", cloud=str(d / "cloud"), tile="0", out=str(tmp_path / "t.exr"))
    a.update(args)
    code = cli_main(["evaluate", stage, "--frame", a["frame"], "--cloud", a["cloud"], "--tile", a["tile"],
                     "--tiles", "2x2", "--out", a["out"], "--resolution", "32x24", "--camera", "/World/Camera"])
    err = capsys.readouterr().err.strip()
    assert code not in (0, 70), err
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert {"missing": "does not exist", "stale": "stale", "range": "out of range",
            "unwritable": "cannot write"}[case] in err


def test_cli_evaluate_prints_a_closing_line(plane, tmp_path, capsys):
    d, stage = plane
    code = cli_main(["evaluate", stage, "--frame", "1", "--cloud", str(d / "cloud"), "--tile", "0", "--tiles", "1x1",
                     "--out", str(tmp_path / "t.exr"), "--resolution", "32x24", "--camera", "/World/Camera",
                     "--spp", "1", "--no-disk", "--k", "8"])
    out = capsys.readouterr().out
    assert code == 0
    assert "shading points 768" in out and "nodes/point" in out and "read" in out
    assert json.loads(read_exr(tmp_path / "t.exr").metadata["pointsss:settings"])["disk"] is False


def test_tile_reads_the_same_chunks_when_the_cloud_grows_out_of_view(tmp_path):
    """A second SSS plane, 50 units away and 9x the area of the first, makes
    the cloud 10x larger; the tile reads about what it read before (the
    Morton order, and so the chunking, follows the whole cloud's bounds)."""
    small = plane_stage(tmp_path / "small.usda", size=6.0, scale=0.05)
    big = plane_stage(tmp_path / "big.usda", size=6.0, scale=0.05)
    from pxr import Usd
    from pointsss.evaluate.exr import read_exr as _read
    from scenes import add_plane as _add_plane

    stage = Usd.Stage.Open(big)
    from pxr import UsdShade

    mat = UsdShade.Material(stage.GetPrimAtPath("/World/Looks/SSS"))
    _add_plane(stage, "/World/Far", 18.0, 1, center=(50.0, 0.0, 0.0), material=mat)
    stage.GetRootLayer().Save()
    grid_cloud(small, 1.0, tmp_path / "c_small", 0.1)
    grid_cloud(big, 1.0, tmp_path / "c_big", 0.1)
    a = _run(small, tmp_path / "c_small", tmp_path / "a.exr", index=0, tiles=(2, 2))
    b = _run(big, tmp_path / "c_big", tmp_path / "b.exr", index=0, tiles=(2, 2))
    assert b["disk"]["chunks_total"] >= 9 * a["disk"]["chunks_total"]
    assert a["disk"]["chunks_read"] < a["disk"]["chunks_total"]
    assert b["disk"]["chunks_read"] <= 1.3 * a["disk"]["chunks_read"]
    assert b["memory"]["cloud_bytes"] <= 1.3 * a["memory"]["cloud_bytes"]
    assert b["disk"]["bytes_read"] <= 1.3 * a["disk"]["bytes_read"]
    for n in ("R", "G", "B"):
        np.testing.assert_allclose(_read(tmp_path / "b.exr").channels[n], _read(tmp_path / "a.exr").channels[n],
                                   rtol=0.02)


def test_installed_script_reports_a_missing_cloud(plane, tmp_path):
    import shutil
    import subprocess
    import sys

    d, stage = plane
    exe = shutil.which("pointsss", path=str(Path(sys.executable).parent))
    cmd = [exe] if exe else [sys.executable, "-m", "pointsss.cli"]
    proc = subprocess.run([*cmd, "evaluate", stage, "--frame", "1", "--cloud", str(tmp_path / "none"), "--tile", "0",
                           "--tiles", "1x1", "--out", str(tmp_path / "t.exr"), "--resolution", "32x24",
                           "--camera", "/World/Camera"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == NotFoundError.exit_code
    assert "does not exist" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "t.exr").exists()


def test_non_sss_hits_and_misses_are_black_with_alpha_coverage(tmp_path):
    """A 3-unit SSS plane (the view is 7.2 x 4.8), a non-SSS box over its
    centre: misses have A = 0, the box A = 1 and no radiance, the plane both."""
    from scenes import add_box

    stage = make_stage(tmp_path / "mixed.usda")
    mat = add_sss_material(stage, "/World/Looks/SSS", "standard_surface", **{**MATERIAL, "scale": 0.05})
    plain = add_sss_material(stage, "/World/Looks/Plain", "plain")
    add_plane(stage, "/World/Plane", 3.0, 1, material=mat)
    add_box(stage, "/World/Box", (0.6, 0.6, 0.2), (0.0, 0.0, 0.5), material=plain)
    add_distant_light(stage, "/World/Sun", direction=(0.0, 0.0, -1.0), intensity=2.0)
    add_camera(stage, "/World/Camera", position=(0.0, 0.0, 10.0))
    stage.GetRootLayer().Save()
    path = str(tmp_path / "mixed.usda")
    grid_cloud(path, 1.0, tmp_path / "cloud", 0.05)
    st = evaluate_tile(path, 1.0, tmp_path / "cloud", 0, (1, 1), tmp_path / "t.exr", resolution=(36, 24),
                       camera="/World/Camera")
    img = read_exr(tmp_path / "t.exr")
    a, r = img.channels["A"], img.channels["R"]
    # pixel (18, 12) is the box, (1, 1) a miss, (12, 12) the plane (x = -1.1 units)
    assert a[12, 18] == 1.0 and r[12, 18] == 0.0 and img.channels["sss_irradiance.R"][12, 18] == 0.0
    assert a[1, 1] == 0.0 and r[1, 1] == 0.0
    assert a[12, 12] == 1.0 and r[12, 12] > 0.0
    plane_px = int(np.sum(r > 0))
    assert st["counts"]["shading_points"] == plane_px
    assert 0 < plane_px < int(np.sum(a == 1.0)) < 36 * 24


def test_a_worker_reads_the_stage_once_per_frame_and_the_result_does_not_change(plane, tmp_path):
    from pointsss.evaluate.tile import SCENE_CACHE

    d, stage = plane
    SCENE_CACHE.clear()
    hits = SCENE_CACHE.hits
    _run(stage, d / "cloud", tmp_path / "a.exr", index=0, tiles=(2, 1), time_metadata=False)
    _run(stage, d / "cloud", tmp_path / "b.exr", index=0, tiles=(2, 1), time_metadata=False)
    assert SCENE_CACHE.hits == hits + 1
    assert (tmp_path / "a.exr").read_bytes() == (tmp_path / "b.exr").read_bytes()
