"""Bad geometry and bad numbers in the shot are never silently wrong.

Damaged meshes lose only their bad faces, with a warning naming the prim, the
count and the reason (an error with --strict-geometry); a damaged usdc is a
StageError, not an internal error or a huge allocation; numbers that leave the
range pointsss computes in (lights, exposure, profiles, cameras, frames) are
errors naming what holds them; and the numerical hard cases (extreme mean free
paths and albedos, far coordinates, degenerate meshes) render finite and bounded.
"""

from __future__ import annotations

import json
import math
import struct
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

import pointsss
from pointsss.cli.main import main
from pointsss.errors import InputError, StageError
from pointsss.scene import load_scene
from pointsss.scene import topology as topo
from pointsss.scene.timecode import MAX_EXACT_FRAME, exact_frame, frame_label
from scenes import (add_camera, add_distant_light, add_mesh, add_plane, add_sphere_light, add_sss_material,
                    make_stage, plane_arrays)

REGRESSIONS = Path(__file__).parent / "regressions"
CAMERA = "/World/Camera"


def run_cli(capsys, *argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def _shot(path, *, meshes=(), light=True, camera=False, **material):
    """A stage with an SSS material, the given (name, points, counts, indices) meshes and a sun."""
    stage = make_stage(path)
    mat = add_sss_material(stage, "/World/Looks/SSS", "standard_surface", **material)
    for name, pts, counts, idx in meshes:
        add_mesh(stage, f"/World/{name}", pts, counts, idx, material=mat)
    if light:
        add_distant_light(stage, "/World/Sun", direction=(0.0, 0.0, -1.0), intensity=2.0)
    if camera:
        add_camera(stage, CAMERA, position=(0.0, 0.0, 10.0), clipping_range=(0.1, 1000.0))
    return stage, mat


def _set_points(stage, path, pts):
    UsdGeom.Mesh(stage.GetPrimAtPath(path)).GetPointsAttr().Set(
        Vt.Vec3fArray.FromNumpy(np.asarray(pts, np.float32)))


def _grid(n=2, size=2.0, z=0.0):
    pts, counts, idx = plane_arrays(size, n, center=(0.0, 0.0, z))
    return np.asarray(pts, float), list(counts), list(idx)


def _skipped(manifest, prim):
    return [s["reason"] for s in manifest["skipped"] if s["prim"] == prim]


# --------------------------------------------------------------------------- bad faces are dropped, not meshes


def test_nan_vertex_in_one_of_several_sss_meshes_drops_its_faces_with_a_warning(tmp_path, capsys):
    pts, counts, idx = _grid(2)
    stage, _ = _shot(tmp_path / "shot.usda", meshes=[("A", pts, counts, idx), ("B", pts + [0, 0, 1], counts, idx)])
    bad = pts + [0, 0, 1]
    bad[0] = [np.nan, 0.0, 1.0]  # vertex 0 belongs to one quad of the 2x2 grid
    _set_points(stage, "/World/B", bad)
    stage.GetRootLayer().Save()
    code, _, err = run_cli(capsys, "bake", tmp_path / "shot.usda", "--frame", 1, "--out", tmp_path / "cloud",
                           "--spacing", 0.1, "--quiet")
    assert code == 0, err
    line = next(x for x in err.splitlines() if "/World/B" in x)
    assert line.startswith("pointsss bake: warning: /World/B: 1 face dropped (a point that is not finite")
    assert "the other 3 faces are kept" in line
    man = json.loads((tmp_path / "cloud" / "manifest.json").read_text())
    prims = {p for g in man["groups"] for p in g["prims"]}
    assert prims == {"/World/A", "/World/B"}  # the damaged mesh is still baked
    areas = {g["prims"][0]: g["area"] for g in man["groups"]}
    assert areas["/World/B"] == pytest.approx(0.75 * areas["/World/A"], rel=0.05)
    assert any("1 face dropped" in r for r in _skipped(man, "/World/B"))


def test_kept_faces_of_the_seeded_damaged_mesh(tmp_path):
    """The seed: a 2x2 grid with one quad on a NaN point, one with an index past the
    points and a 2-vertex face; the two good quads are kept, exactly."""
    seed = REGRESSIONS / "geometry.nan-and-out-of-range-faces.usda"
    scene = load_scene(Usd.Stage.Open(str(seed)), 1)
    m = {x.prim_path: x for x in scene.meshes}["/World/Damaged"]
    assert len(m.triangles) == 4 and m.triangle_areas().sum() == pytest.approx(2.0)
    assert np.all(np.isfinite(m.points[np.unique(m.triangles)])) and np.all(np.isfinite(m.normals))
    assert m.info["bad_faces"] == {topo.FEWER_THAN_3: 1, topo.index_outside(10): 1, topo.NONFINITE_POINT: 1}
    (entry,) = [s for s in scene.skipped if s["prim"] == "/World/Damaged"]
    assert entry["dropped_faces"] == 3 and "the other 2 faces are kept" in entry["reason"]
    baked = pointsss.bake(seed, 1, tmp_path / "cloud", spacing=0.1)
    assert any(w.startswith("/World/Damaged: 1 face dropped") for w in baked.warnings), baked.warnings
    assert baked.stats["settings"]["warnings"] == baked.warnings


@pytest.mark.parametrize("case, counts, indices, kept, why", [
    ("negative index", [4, 4], [0, 1, 4, 3, -1, 2, 5, 4], 1, "outside the 9 points"),
    ("index past the points", [4, 4], [0, 1, 4, 3, 1, 2, 99, 4], 1, "outside the 9 points"),
    ("negative count", [4, -3, 4], [0, 1, 4, 3, 1, 2, 5, 4], 2, topo.NEGATIVE_COUNT),
    ("counts run past the indices", [4, 4, 4], [0, 1, 4, 3, 1, 2, 5, 4], 2, "sum to 12 but there are 8"),
    ("absurd count", [4, 2**31 - 1, 4], [0, 1, 4, 3, 1, 2, 5, 4], 1, "past the end"),
    ("count of 70000", [4, 70000], [0, 1, 4, 3] + [1, 2, 5, 4] * 17500, 1, topo.too_many_vertices()),
])
def test_bad_faces_are_dropped_one_by_one(case, counts, indices, kept, why):
    pts, _, _ = _grid(2)
    stage = make_stage()
    mat = add_sss_material(stage)
    add_mesh(stage, "/World/M", pts, counts, indices, material=mat)
    tracemalloc.start()
    try:
        scene = load_scene(stage, 1)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 64 * 2**20, (case, peak)  # nothing sized by an authored count
    (m,) = scene.meshes
    assert len(m.triangles) == 2 * kept, case
    assert m.triangle_areas().sum() == pytest.approx(kept * 1.0), case
    (entry,) = [s for s in scene.skipped if s["prim"] == "/World/M"]
    assert why in entry["reason"], (case, entry)
    assert entry["dropped_faces"] == len(counts) - kept


def test_counts_summing_short_keep_every_face_and_warn(tmp_path, capsys):
    pts, counts, idx = _grid(2)
    stage, _ = _shot(tmp_path / "shot.usda", meshes=[("M", pts, counts, idx + [0, 1, 2])])
    stage.GetRootLayer().Save()
    code, _, err = run_cli(capsys, "bake", tmp_path / "shot.usda", "--frame", 1, "--out", tmp_path / "cloud",
                           "--spacing", 0.1, "--quiet")
    assert code == 0
    assert "warning: /World/M: 3 faceVertexIndices past the last face unused" in err
    assert "the other 4 faces are kept" in err


def test_strict_geometry_makes_each_bad_face_an_error_naming_the_prim(tmp_path, capsys):
    seed = REGRESSIONS / "geometry.nan-and-out-of-range-faces.usda"
    code, _, err = run_cli(capsys, "bake", seed, "--frame", 1, "--out", tmp_path / "cloud", "--spacing", 0.1,
                           "--quiet", "--strict-geometry")
    assert code == StageError.exit_code
    assert err.startswith("pointsss bake: error: mesh /World/Damaged has bad geometry: ")
    assert "not finite" in err and "--strict-geometry" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "cloud").exists()


def test_every_sss_mesh_dropped_for_bad_geometry_says_so(tmp_path, capsys):
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    stage, _ = _shot(tmp_path / "shot.usda", meshes=[("Nan", pts, [3], [0, 1, 2]), ("Over", pts, [3], [0, 1, 5])])
    _set_points(stage, "/World/Nan", [[0, 0, 0], [np.nan, 0, 0], [0, 1, 0]])
    stage.GetRootLayer().Save()
    with pytest.raises(StageError) as info:
        pointsss.bake(tmp_path / "shot.usda", 1, tmp_path / "cloud", spacing=0.1)
    msg = str(info.value)
    assert "every mesh with a subsurface material was dropped for bad geometry" in msg
    assert "/World/Nan (no triangles left: 1 face dropped (a point that is not finite" in msg
    assert "/World/Over (no triangles left: 1 face dropped (a face-vertex index outside the 3 points))" in msg
    assert "no mesh with a subsurface material bound" not in msg
    code, _, err = run_cli(capsys, "bake", tmp_path / "shot.usda", "--frame", 1, "--out", tmp_path / "cloud",
                           "--spacing", 0.1, "--quiet")
    assert code == 3 and "dropped for bad geometry" in err


def test_a_prototype_with_bad_faces_is_reported_once_for_all_its_instances(tmp_path):
    stage = make_stage(tmp_path / "inst.usda")
    mat = add_sss_material(stage)
    pts, counts, idx = _grid(2, size=0.5)
    add_mesh(stage, "/World/Protos/Pebble", pts, counts, idx[:-1] + [42], material=mat)
    inst = UsdGeom.PointInstancer.Define(stage, "/World/Scatter")
    inst.CreatePrototypesRel().SetTargets([Sdf.Path("/World/Protos/Pebble")])
    inst.CreateProtoIndicesAttr(Vt.IntArray([0] * 5))
    inst.CreatePositionsAttr(Vt.Vec3fArray([Gf.Vec3f(float(i), 0, 0) for i in range(5)]))
    UsdGeom.Imageable(stage.GetPrimAtPath("/World/Protos")).CreateVisibilityAttr("invisible")
    add_distant_light(stage)
    stage.GetRootLayer().Save()
    baked = pointsss.bake(tmp_path / "inst.usda", 1, tmp_path / "cloud", spacing=0.05)
    bad = [w for w in baked.warnings if "face dropped" in w]
    assert bad == ["/World/Protos/Pebble: 1 face dropped (a face-vertex index outside the 9 points); "
                   "the other 3 faces are kept"]
    assert sum(g["count"] for g in baked.manifest["groups"]) > 0


# --------------------------------------------------------------------------- damaged usdc


def _usdc_with_patched_count(tmp_path, attr: str, count: int) -> Path:
    """A one-mesh usdc whose ``attr`` array count is overwritten with ``count``.

    The count is found as the 8-byte little-endian element count that crate
    files write right before an array's data (points: raw float32 triples;
    faceVertexIndices of 16+ elements: compressed, count then compressed size):
    the mesh's values are chosen so that the byte pattern occurs exactly once."""
    path = tmp_path / f"{attr}.usdc"
    stage = make_stage(path)
    mat = add_sss_material(stage)
    pts, counts, idx = _grid(4)
    pts = pts + np.array([0.123, 0.456, 0.789])  # no point equals the extent's corners
    add_mesh(stage, "/World/M", pts, counts, idx, material=mat)
    add_distant_light(stage)
    stage.GetRootLayer().Save()
    raw = bytearray(path.read_bytes())
    if attr == "points":
        key = struct.pack("<Q", len(pts)) + np.asarray(pts, np.float32).tobytes()[:24]
    else:
        key = struct.pack("<Q", len(idx))
        cands = [i for i in range(len(raw) - 16) if raw[i:i + 8] == key and 0 < struct.unpack(
            "<Q", raw[i + 8:i + 16])[0] < len(idx) * 4]  # followed by a plausible compressed size
        assert len(cands) == 1, cands
        raw[cands[0]:cands[0] + 8] = struct.pack("<Q", count)
        path.write_bytes(bytes(raw))
        return path
    assert raw.count(key) == 1
    at = raw.find(key)
    raw[at:at + 8] = struct.pack("<Q", count)
    path.write_bytes(bytes(raw))
    return path


@pytest.mark.parametrize("attr, count", [("points", 2**40), ("points", 2**63), ("points", 10**6),
                                         ("faceVertexIndices", 2**40), ("faceVertexIndices", 2**62)])
def test_a_usdc_with_a_patched_array_count_is_a_stage_error(tmp_path, attr, count):
    path = _usdc_with_patched_count(tmp_path, attr, count)
    with pytest.raises(StageError) as info:
        pointsss.bake(path, 1, tmp_path / "cloud", spacing=0.1)
    msg = str(info.value)
    assert f"/World/M.{attr}" in msg and str(path) in msg and "damaged" in msg, msg
    assert "Error in '" not in msg  # USD's C++ location is left out; its own words are kept
    assert not (tmp_path / "cloud").exists()


def test_a_patched_usdc_through_the_cli_exits_3_with_little_memory(tmp_path):
    path = _usdc_with_patched_count(tmp_path, "points", 2**40)
    # the command in a fresh process that reports its own peak resident memory last
    # (its own high-water mark, VmHWM: ru_maxrss would also count the test session it was forked from)
    code = ("import sys\n"
            "from pointsss.cli.main import main\n"
            "from pointsss.stats.record import peak_rss_bytes\n"
            "rc = main(sys.argv[1:])\n"
            "print('peak_kib', peak_rss_bytes() // 1024, file=sys.stderr)\n"
            "sys.exit(rc)\n")
    r = subprocess.run([sys.executable, "-c", code, "bake", str(path), "--frame", "1", "--out",
                        str(tmp_path / "cloud"), "--spacing", "0.1", "--quiet"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 3, r.stderr
    line = [x for x in r.stderr.splitlines() if x.startswith("pointsss bake:")]
    assert len(line) == 1 and "/World/M.points cannot be read from" in line[0] and "internal error" not in r.stderr
    peak_kib = int(r.stderr.split("peak_kib")[-1].split()[0])
    assert peak_kib < 2 * 2**20, peak_kib  # under 2 GiB: nothing sized by the patched count
    assert not (tmp_path / "cloud").exists()


# --------------------------------------------------------------------------- profiles


@pytest.mark.parametrize("form, scale, inputs", [
    ("standard_surface", 1e25, "subsurface_radius × subsurface_scale"),
    ("openpbr", 1e25, "subsurface_radius × subsurface_radius_scale"),
    ("standard_surface", 1e-25, "subsurface_radius × subsurface_scale"),
])
def test_a_profile_whose_coefficients_overflow_names_the_material_and_inputs(tmp_path, capsys, form, scale, inputs):
    stage = make_stage(tmp_path / "shot.usda")
    mat = add_sss_material(stage, "/World/Looks/Skin", form, scale=scale)
    add_plane(stage, "/World/Plane", 4.0, material=mat)
    add_distant_light(stage)
    stage.GetRootLayer().Save()
    with pytest.raises(InputError) as info:
        pointsss.bake(tmp_path / "shot.usda", 1, tmp_path / "cloud", spacing=0.1)
    msg = str(info.value)
    assert msg.startswith("material /World/Looks/Skin: /World/Looks/Skin/Surface inputs " + inputs), msg
    assert "1e-18 to 1e+18" in msg
    code, _, err = run_cli(capsys, "bake", tmp_path / "shot.usda", "--frame", 1, "--out", tmp_path / "cloud",
                           "--spacing", 0.1, "--quiet")
    assert code == 2 and "/World/Looks/Skin" in err and "internal error" not in err


def test_profile_records_outside_the_range_are_refused():
    with pytest.raises(InputError, match="leave the range"):
        pointsss.profile_from_dict({"kind": "burley", "albedo": [0.5] * 3, "mfp": [1e25] * 3})
    with pytest.raises(InputError, match="not finite"):
        pointsss.Dipole([1e-300] * 3, [1e-300] * 3)


# --------------------------------------------------------------------------- lights


def _lit_plane(tmp_path, light_kwargs, *, kind="distant"):
    stage = make_stage(tmp_path / "shot.usda")
    mat = add_sss_material(stage, radius=(0.4, 0.2, 0.1))
    add_plane(stage, "/World/Plane", 4.0, material=mat)
    if kind == "distant":
        add_distant_light(stage, "/World/Key", **light_kwargs)
    else:
        add_sphere_light(stage, "/World/Key", **light_kwargs)
    add_camera(stage, CAMERA, position=(0.0, 0.0, 10.0), clipping_range=(0.1, 1000.0))
    stage.GetRootLayer().Save()
    return tmp_path / "shot.usda"


@pytest.mark.parametrize("kwargs, words", [
    ({"intensity": -1.0}, "inputs:intensity = -1 is negative"),
    ({"color": (1.0, -0.5, 1.0)}, "inputs:color"),
    ({"exposure": 1000.0}, "inputs:exposure = 1000"),
    ({"exposure": 128.0}, "exceeds the float32 range"),
    ({"exposure": -1000.0}, "the light would be black"),
    ({"intensity": float("inf")}, "inputs:intensity = inf is not finite"),
])
def test_light_values_out_of_range_are_errors_naming_the_light(tmp_path, capsys, kwargs, words):
    shot = _lit_plane(tmp_path, kwargs)
    with pytest.raises(StageError) as info:
        pointsss.bake(shot, 1, tmp_path / "cloud", spacing=0.1)
    assert "light /World/Key" in str(info.value) and words in str(info.value), str(info.value)
    code, _, err = run_cli(capsys, "bake", shot, "--frame", 1, "--out", tmp_path / "cloud", "--spacing", 0.1,
                           "--quiet")
    assert code == 3 and "/World/Key" in err and "internal error" not in err
    assert not (tmp_path / "cloud").exists()


def test_zero_intensity_is_allowed_and_black(tmp_path):
    shot = _lit_plane(tmp_path, {"intensity": 0.0})
    baked = pointsss.bake(shot, 1, tmp_path / "cloud", spacing=0.2)
    assert baked.manifest["counts"]["points"] > 0


def test_irradiance_beyond_float32_is_an_error_naming_the_light(tmp_path):
    # each term fits float32, but a sphere light close to the plane gathers more than float32 holds
    shot = _lit_plane(tmp_path, {"intensity": 3e38, "radius": 1.0, "position": (0.0, 0.0, 1.2)}, kind="sphere")
    with pytest.raises(StageError) as info:
        pointsss.bake(shot, 1, tmp_path / "cloud", spacing=0.2)
    assert "irradiance from light /World/Key exceeds the float32 range" in str(info.value)
    from pointsss.lighting.lights import Light, LightRig

    rig = LightRig([Light("distant", [2e38] * 3, np.eye(4), "/A"), Light("distant", [2e38] * 3, np.eye(4), "/B")])
    with pytest.raises(StageError, match=r"irradiance from lights /A, /B exceeds the float32 range"):
        rig.irradiance(np.zeros((4, 3)), np.tile([0.0, 0.0, 1.0], (4, 1)), 1.4)
    with pytest.raises(InputError, match="negative"):
        Light("distant", [-1.0, 1.0, 1.0], np.eye(4), "/N")


def test_tile_radiance_is_finite_and_within_float32(tmp_path):
    from pointsss.evaluate import evaluate_tile
    from pointsss.evaluate.exr import read_exr

    shot = _lit_plane(tmp_path, {"intensity": 1e38})
    pointsss.bake(shot, 1, tmp_path / "cloud", spacing=0.2, camera=CAMERA)
    evaluate_tile(str(shot), 1, tmp_path / "cloud", 0, (1, 1), tmp_path / "t.exr", camera=CAMERA,
                  resolution=(8, 6), time_metadata=False)
    img = read_exr(tmp_path / "t.exr")
    for name, plane in img.channels.items():
        assert np.all(np.isfinite(plane)) and np.all(np.abs(plane) < np.finfo(np.float32).max), name


# --------------------------------------------------------------------------- cameras


@pytest.mark.parametrize("attr, value, words", [
    ("horizontalAperture", 0.0, "horizontalAperture = 0 must be a positive number"),
    ("verticalAperture", -24.0, "verticalAperture = -24"),
    ("focalLength", 0.0, "focalLength = 0"),
    ("focalLength", float("nan"), "focalLength = nan"),
])
def test_zero_or_negative_lens_values_are_errors_naming_the_camera(tmp_path, capsys, attr, value, words):
    from pointsss.evaluate import evaluate_tile

    shot = _lit_plane(tmp_path, {})
    pointsss.bake(shot, 1, tmp_path / "cloud", spacing=0.2, camera=CAMERA)
    stage = Usd.Stage.Open(str(shot))
    stage.GetPrimAtPath(CAMERA).GetAttribute(attr).Set(value)
    stage.GetRootLayer().Save()
    with pytest.raises(StageError) as info:
        evaluate_tile(str(shot), 1, tmp_path / "cloud", 0, (1, 1), tmp_path / "t.exr", camera=CAMERA,
                      resolution=(8, 6), allow_stale_cloud=True)
    assert f"camera {CAMERA}" in str(info.value) and words in str(info.value), str(info.value)
    assert not (tmp_path / "t.exr").exists()
    # the bake's culling camera is refused the same way
    code, _, err = run_cli(capsys, "bake", shot, "--frame", 1, "--out", tmp_path / "cloud2", "--spacing", 0.2,
                           "--camera", CAMERA, "--quiet")
    assert code == 3 and f"camera {CAMERA}" in err and "internal error" not in err


# --------------------------------------------------------------------------- frames


@pytest.mark.parametrize("frame", [2**63 - 1, float(2**63 - 1), 2**53 + 1, -(2**60), "9223372036854775807",
                                   "4503599627370496.5", "nan", "1e400"])
def test_frames_a_time_code_cannot_hold_are_errors_naming_the_frame(tmp_path, frame):
    shot = _lit_plane(tmp_path, {})
    with pytest.raises(InputError) as info:
        pointsss.bake(shot, frame, tmp_path / "cloud", spacing=0.2)
    msg = str(info.value)
    assert msg.startswith("frame"), msg
    assert not (tmp_path / "cloud").exists()


def test_frames_up_to_2_53_and_subframes_are_exact():
    assert exact_frame(2**53) == float(2**53)
    assert exact_frame("1001.25") == 1001.25 and exact_frame(1.1) == 1.1 and exact_frame("-7") == -7.0
    with pytest.raises(InputError, match=r"lies beyond ±2\^53"):
        exact_frame(MAX_EXACT_FRAME + 1)
    with pytest.raises(InputError, match="must be a number"):
        exact_frame(True)


def test_huge_frames_through_the_cli_and_frame_ranges(tmp_path, capsys):
    from pointsss.limits import parse_frames

    shot = _lit_plane(tmp_path, {})
    # the CLI and frame ranges hold frames to the documented +-1e9 (pointsss.limits); the
    # library's own exact-time-code rule (above) is the wider one
    code, _, err = run_cli(capsys, "bake", shot, "--frame", str(2**63 - 1), "--out", tmp_path / "cloud", "--quiet")
    assert code == 2 and "--frame" in err and "out of range" in err
    with pytest.raises(InputError, match=r"frames '9223372036854775807': frame 9223372036854775807 is out of range"):
        parse_frames("9223372036854775807")
    with pytest.raises(InputError, match="out of range"):
        parse_frames(f"1-{2**53 + 2}x{2**52}")
    assert parse_frames("1000000000") == [10**9]
    assert not (tmp_path / "cloud").exists()


def test_frame_labels_never_merge_two_frames():
    from pointsss.shot.study import _frame_name

    assert frame_label(1001.0) == "1001" and frame_label(-3.0) == "-3"
    assert frame_label(1001.0625) == "1001.0625" and frame_label(123456.5) == "123456.5"
    frames = [1001.0, 1001.06, 1001.0625, 1001.0626, 123456.0, 123456.5, 7.0]
    names = [_frame_name(f) for f in frames]
    assert len(set(names)) == len(frames), names
    assert _frame_name(7.0) == "0007"


# --------------------------------------------------------------------------- numerical hard cases


def _render(tmp_path, name, *, translate=(0.0, 0.0, 0.0), mesh=None, spacing=0.25, **material):
    from pointsss.evaluate import evaluate_tile
    from pointsss.evaluate.exr import read_exr

    d = tmp_path / name
    d.mkdir()
    stage = make_stage(d / "shot.usda")
    mat = add_sss_material(stage, **material)
    if mesh is None:
        add_plane(stage, "/World/Plane", 10.0, 1, material=mat, translate=translate)
    else:
        add_mesh(stage, "/World/Plane", *mesh, material=mat, translate=translate)
    add_distant_light(stage, "/World/Sun", direction=(0.0, 0.0, -1.0), intensity=2.0)
    t = np.asarray(translate, float)
    add_camera(stage, CAMERA, position=tuple(t + [0.0, 0.0, 10.0]), clipping_range=(0.1, 1000.0))
    stage.GetRootLayer().Save()
    baked = pointsss.bake(d / "shot.usda", 1, d / "cloud", spacing=spacing, camera=CAMERA)
    evaluate_tile(str(d / "shot.usda"), 1, d / "cloud", 0, (1, 1), d / "t.exr", camera=CAMERA,
                  resolution=(16, 12), time_metadata=False)
    img = read_exr(d / "t.exr")
    rgb = np.stack([img.channels[c] for c in "RGB"], -1)
    e = np.stack([img.channels[f"sss_irradiance.{c}"] for c in "RGB"], -1)
    return baked, rgb, e, img


def _plane_bound(baked, e):
    from pointsss import profile_from_dict
    from pointsss.lighting import fresnel_transmittance

    prof = profile_from_dict(baked.manifest["groups"][0]["profile"])
    return fresnel_transmittance(prof.eta, 1.0) / np.pi * np.asarray(prof.total_reflectance()) * e


def _finite_bounded(baked, rgb, e, img, tol=1.05):
    for name, plane in img.channels.items():
        assert np.all(np.isfinite(plane)), name
    covered = img.channels["A"] == 1.0  # pixels wholly on the surface
    assert covered.any() and np.all(rgb >= 0) and np.all(e[covered] > 0)
    bound = _plane_bound(baked, e)
    assert np.all(rgb[covered] <= tol * bound[covered]), (rgb[covered] / bound[covered]).max()
    return bound[covered]


@pytest.mark.parametrize("scale", [1e-6, 1e6])
def test_extreme_mean_free_paths_render_finite_and_bounded(tmp_path, scale):
    baked, rgb, e, img = _render(tmp_path, f"mfp{scale:g}", scale=scale)
    bound = _finite_bounded(baked, rgb, e, img)
    covered = img.channels["A"] == 1.0
    if scale < 1:  # all local: the infinite plane's exitance, exactly what the bound says
        assert rgb[covered].mean() == pytest.approx(bound.mean(), rel=0.02)
    else:  # a 10-unit plane holds a vanishing share of a 1e6-unit profile
        assert rgb.max() < 1e-3 * bound.max()


@pytest.mark.parametrize("albedo", [1e-4, 0.9999])
@pytest.mark.parametrize("profile", ["burley", "dipole"])
def test_albedo_near_0_and_1_renders_finite_and_bounded(tmp_path, albedo, profile):
    baked, rgb, e, img = _render(tmp_path, f"{profile}{albedo:g}", color=(albedo,) * 3, profile=profile,
                                 radius=(0.4, 0.2, 0.1))
    bound = _finite_bounded(baked, rgb, e, img)
    assert rgb[img.channels["A"] == 1.0].mean() > 0.5 * bound.mean()


def test_albedo_of_exactly_1_is_clamped_recorded_and_renders_finite(tmp_path):
    # real materials author subsurface_color 1.0: it is clamped to the profiles' largest albedo, with the
    # clamp in the manifest and a warning naming the material and input (it used to be refused)
    baked, rgb, e, img = _render(tmp_path, "white", color=(1.0, 1.0, 1.0))
    group = baked.manifest["groups"][0]
    assert group["clamped"] == [{"input": "subsurface_color", "original": [1.0, 1.0, 1.0],
                                 "clamped": [0.999, 0.999, 0.999]}]
    assert any(w.startswith("material /World/Looks/SSS: subsurface_color") for w in baked.warnings)
    _finite_bounded(baked, rgb, e, img)


def test_a_plane_1e7_from_the_origin_renders_like_the_plane_at_the_origin(tmp_path):
    base = _render(tmp_path, "origin", radius=(0.4, 0.2, 0.1))
    far = _render(tmp_path, "far", translate=(1e7, 1e7, 1e7), radius=(0.4, 0.2, 0.1))
    _finite_bounded(*far)
    assert far[0].manifest["counts"]["points"] == base[0].manifest["counts"]["points"]
    rel = np.abs(far[1] / base[1] - 1)
    assert rel.max() < 2e-2, rel.max()


def test_degenerate_meshes(tmp_path):
    # every triangle zero-area: an SSS mesh with nothing to bake is an error naming it
    flat = (np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], float), [3, 3], [0, 1, 2, 1, 2, 3])
    with pytest.raises(StageError, match="/World/Plane has a subsurface material but only degenerate triangles"):
        _render(tmp_path, "flat", mesh=flat)
    # a single triangle bakes and renders
    tri = (np.array([[-5, -5, 0], [5, -5, 0], [0, 5, 0]], float), [3], [0, 1, 2])
    baked, rgb, e, img = _render(tmp_path, "tri", mesh=tri, radius=(0.4, 0.2, 0.1))
    _finite_bounded(baked, rgb, e, img)
    assert baked.manifest["groups"][0]["area"] == pytest.approx(50.0, rel=0.02)
    # duplicate points (two vertices on each position, the quad split along the duplicates)
    pts = np.array([[-5, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0], [5, 5, 0], [-5, -5, 0]], float)
    dup = (pts, [3, 3], [0, 1, 2, 5, 4, 3])
    baked, rgb, e, img = _render(tmp_path, "dup", mesh=dup, radius=(0.4, 0.2, 0.1))
    _finite_bounded(baked, rgb, e, img)
    assert baked.manifest["groups"][0]["area"] == pytest.approx(100.0, rel=0.02)
    assert not math.isnan(float(rgb.mean()))


def test_render_prints_the_bakes_warnings(tmp_path, capfd):
    from pointsss.shot.render import render

    seed = REGRESSIONS / "geometry.nan-and-out-of-range-faces.usda"
    stage = Usd.Stage.Open(str(seed))
    stage.Export(str(tmp_path / "shot.usda"))
    stage = Usd.Stage.Open(str(tmp_path / "shot.usda"))
    add_camera(stage, CAMERA, position=(0.0, 0.0, 10.0), clipping_range=(0.1, 1000.0))
    stage.GetRootLayer().Save()
    render(tmp_path / "shot.usda", "1", tmp_path / "out", tiles=(1, 1), jobs=1, camera=CAMERA, resolution=(8, 6),
           spacing=0.2)
    err = capfd.readouterr().err
    assert "pointsss render: warning: frame 1: /World/Damaged: 1 face dropped" in err


@pytest.mark.parametrize("interp", ["uniform", "faceVarying"])
def test_authored_normals_follow_the_kept_faces(interp):
    """Normals authored per face or per face-vertex index the authored faces: after a bad face
    is dropped, each kept face still gets its own."""
    pts, counts, idx = _grid(2)  # 4 quads
    idx[0] = 99  # face 0 is bad
    tilt = np.array([[0.0, 0.6, 0.8], [0.6, 0.0, 0.8], [0.0, -0.6, 0.8], [-0.6, 0.0, 0.8]])
    normals = tilt if interp == "uniform" else np.repeat(tilt, 4, axis=0)
    stage = make_stage()
    add_mesh(stage, "/World/M", pts, counts, idx, normals=normals, normals_interpolation=interp)
    (m,) = load_scene(stage, 1).meshes
    assert m.info["normals"] == f"authored ({interp})"
    assert len(m.triangles) == 6
    centroids = m.points[m.triangles].mean(axis=1)
    for tri, c in zip(m.normals, centroids, strict=True):
        face = int(c[0] > 0) + 2 * int(c[1] > 0)  # the grid's quads in row-major order
        assert face != 0
        assert np.allclose(tri, tilt[face], atol=1e-6), (face, tri)
