"""The production-like shot of bench/bench_shot.py (built small), what the
scene reader does with its instancing, and what a task imports before it works.

The bench's figures come from running the script; these tests only check
that the shot is what the bench says it is, that sharing a prototype's mesh
between native instances changes nothing in what is read, and that
``import pointsss`` and ``pointsss --help`` stay free of the heavy imports.
"""

from __future__ import annotations

import argparse
import importlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from script_module import load_script

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("matplotlib", "grpc", "pxr", "zarr")


def _bench():
    return load_script(ROOT / "bench" / "bench_shot.py", "pointsss_bench_shot")


# --------------------------------------------------------------------------- the shot


def test_chess_shot_has_payloaded_instanced_subdivision_pieces_lights_and_camera(tmp_path):
    from pxr import Usd, UsdGeom, UsdLux

    from pointsss.scene import load_scene, open_stage
    from pointsss.scene.camera import resolve_camera

    bench = _bench()
    info = bench.build_shot(tmp_path, kind="chess", pieces=32, segments=6, sss_pieces=9, captured=4,
                            resolution=(192, 108))
    assert info["instances"] == 36 and info["sss_instances"] == 9 + 2  # two captured pawns in marble
    stage = open_stage(info["path"])
    pieces = [p for p in stage.GetPrimAtPath("/World/Pieces").GetChildren()]
    assert len(pieces) == 32
    assert all(p.IsInstance() and p.HasPayload() for p in pieces)
    # one prototype per (kind, look) in use: pieces share them
    assert len({p.GetPrototype().GetPath() for p in pieces}) < len(pieces)
    lights = [p for p in stage.Traverse() if p.HasAPI(UsdLux.LightAPI)]
    kinds = sorted(p.GetTypeName() for p in lights)
    assert kinds.count("RectLight") == 3 and "DomeLight" in kinds and "DistantLight" in kinds
    cam = resolve_camera(stage, 1.0)
    assert cam.resolution == (192, 108) and cam.path == "/World/Camera"

    scene = load_scene(stage, 1.0, subdiv_level=1)
    by_prim = {m.prim_path: m for m in scene.meshes}
    assert "/World/Pieces/P00/Geo" in by_prim and "/World/Captured[3]/P0/Geo" in by_prim
    assert len([m for m in scene.meshes if m.material is not None]) == info["sss_instances"]
    pawn = by_prim["/World/Pieces/P08/Geo"]
    assert pawn.info["subdivision_scheme"] == "catmullClark" and pawn.info["subdiv_level"] == 1
    # the cage count the bench prints is the cages' own
    assert pawn.info["cage_faces"] == bench.lathe_cage_faces(6)
    cage = sum(m.info["cage_faces"] for m in scene.meshes)
    assert cage == info["cage_faces"]
    # the camera sees marble: some pixel centre hits an SSS piece
    from pointsss.lighting import RayScene

    o, d, _, _ = cam.generate_rays(None, 1)
    hit = RayScene(scene.meshes).intersect(o, d, tfar=cam.ray_tfar(d))
    sss = np.array([m.is_sss for m in scene.meshes] + [False])
    assert sss[hit["mesh"]].sum() > 50
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.01)
    assert isinstance(stage, Usd.Stage)


def test_full_size_shot_has_over_half_a_million_cage_faces_across_its_instances(tmp_path):
    bench = _bench()
    per_piece = bench.lathe_cage_faces(128)
    assert 36 * per_piece > 500_000  # what --full builds, without writing it here
    info = bench.build_shot(tmp_path, kind="still-life", pieces=20, segments=6, resolution=(64, 36))
    assert info["instances"] == 23 and 0 < info["sss_instances"] < 20


def test_lathe_cage_is_closed_and_faces_outward():
    bench = _bench()
    pts, counts, idx = bench.lathe_arrays(bench.PROFILES["pawn"], 12)
    assert len(counts) == bench.lathe_cage_faces(12)
    # every edge of a closed, consistently wound surface is used once in each direction
    edges = []
    start = 0
    for c in counts:
        f = idx[start:start + c]
        edges += [(int(f[k]), int(f[(k + 1) % c])) for k in range(c)]
        start += c
    assert sorted(edges) == sorted((b, a) for a, b in edges)
    # outward: the signed volume of a fan triangulation is positive
    vol = 0.0
    start = 0
    for c in counts:
        f = pts[idx[start:start + c]]
        for k in range(1, c - 1):
            vol += np.dot(f[0], np.cross(f[k], f[k + 1])) / 6.0
        start += c
    assert vol > 0


# --------------------------------------------------------------------------- instancing in the reader


def test_native_instances_read_exactly_as_the_same_meshes_uninstanced(tmp_path):
    """Instances share their prototype's refined mesh; the result is what reading each one gives."""
    from pointsss.scene import load_scene, open_stage

    bench = _bench()
    info = bench.build_shot(tmp_path / "a", pieces=12, segments=6, sss_pieces=3, captured=2, resolution=(64, 36))
    shared = load_scene(open_stage(info["path"]), 1.0, subdiv_level=2)
    stage = open_stage(info["path"])
    for p in stage.GetPrimAtPath("/World/Pieces").GetChildren():
        p.SetInstanceable(False)  # session edits in memory: each piece read on its own
    alone = load_scene(stage, 1.0, subdiv_level=2)
    a = {m.prim_path: m for m in shared.meshes}
    b = {m.prim_path: m for m in alone.meshes}
    assert a.keys() == b.keys()
    for path, m in a.items():
        n = b[path]
        np.testing.assert_array_equal(m.triangles, n.triangles)
        np.testing.assert_allclose(m.points, n.points, rtol=0, atol=1e-12)
        np.testing.assert_allclose(m.normals, n.normals, rtol=0, atol=1e-6)
        assert m.group == n.group and (m.material is None) == (n.material is None)


def test_mirrored_and_scaled_instances_keep_unit_outward_normals(tmp_path):
    from pxr import Gf, UsdGeom

    from pointsss.scene import load_scene, open_stage

    bench = _bench()
    info = bench.build_shot(tmp_path, pieces=3, segments=6, sss_pieces=3, captured=0, resolution=(64, 36))
    stage = open_stage(info["path"])
    x = UsdGeom.Xformable(stage.GetPrimAtPath("/World/Pieces/P01"))
    x.AddScaleOp().Set(Gf.Vec3f(-2.0, 2.0, 2.0))  # a mirror and a uniform scale
    scene = load_scene(stage, 1.0, subdiv_level=1)
    for m in scene.meshes:
        if not m.prim_path.startswith("/World/Pieces/"):
            continue
        n = m.normals.reshape(-1, 3).astype(np.float64)
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
        # outward: the corner normals agree with the winding's face normals
        t = m.points[m.triangles]
        fn = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        assert np.mean(np.einsum("ij,ij->i", fn, m.normals[:, 0]) > 0) > 0.99


def test_ray_scene_bounds_cover_only_used_vertices():
    from pointsss.lighting import RayScene
    from pointsss.scene.mesh import MeshInstance

    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [500, 500, 500]], float)  # the last one is unused
    mesh = MeshInstance(prim_path="/M", points=pts, triangles=np.array([[0, 1, 2]], np.int32), normals=None,
                        material=None, group="/M")
    rs = RayScene([mesh])
    np.testing.assert_allclose(rs.origin, [0.5, 0.5, 0.0])
    assert rs.extent == pytest.approx(1.0)


# --------------------------------------------------------------------------- start-up imports


def _imported_after(code: str) -> dict:
    probe = code + "\nimport json, sys\nprint(json.dumps({m: m in sys.modules for m in %r}))" % (HEAVY,)
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True, cwd=ROOT)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_import_pointsss_loads_none_of_the_heavy_modules():
    assert _imported_after("import pointsss") == {m: False for m in HEAVY}


def test_pointsss_help_loads_none_of_the_heavy_modules():
    code = ("from pointsss.cli.main import main\n"
            "try:\n    main(['--help'])\nexcept SystemExit as e:\n    assert e.code == 0\n")
    assert _imported_after(code) == {m: False for m in HEAVY}
    code = code.replace("['--help']", "['evaluate', '--help']")
    assert _imported_after(code) == {m: False for m in HEAVY}


def test_installed_command_help_lists_every_subcommand():
    exe = Path(sys.executable).with_name("pointsss")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "pointsss.cli"]
    out = subprocess.run(cmd + ["--help"], capture_output=True, text=True, check=True).stdout
    from pointsss.cli.main import COMMANDS

    for name in COMMANDS:
        assert name in out


def test_public_names_stay_importable_from_pointsss():
    import pointsss

    for name in pointsss.__all__:
        assert getattr(pointsss, name) is not None, name
    from pointsss import Burley, Dipole, Integrator, PointCloud, brute_force_exitance  # noqa: F401
    from pointsss import assemble, bake, evaluate_tile, render  # noqa: F401

    assert callable(pointsss.bake) and pointsss.bake.bake is pointsss.bake.__dict__["bake"]
    assert isinstance(pointsss.__version__, str)
    assert set(pointsss.__all__) <= set(dir(pointsss))
    with pytest.raises(AttributeError):
        pointsss.not_a_name  # noqa: B018


def test_subcommand_summaries_match_what_each_module_registers():
    """main.py lists every subcommand without importing it: its help lines must be the modules' own."""
    from pointsss.cli.main import COMMANDS

    for name, (module, summary) in COMMANDS.items():
        sub = argparse.ArgumentParser().add_subparsers()
        importlib.import_module(f"pointsss.cli.{module}").register(sub)
        (action,) = sub._choices_actions
        assert action.dest == name and action.help == summary, name


def test_named_subcommand_parses_as_with_the_full_parser():
    from pointsss.cli.main import build_parser

    argv = ["--debug", "evaluate", "shot.usda", "--frame", "3", "--cloud", "c", "--tile", "1", "--tiles", "2x2",
            "--out", "t.exr"]
    lazy, full = build_parser(argv).parse_args(argv), build_parser().parse_args(argv)
    assert {k: v for k, v in vars(lazy).items() if k != "func"} == {k: v for k, v in vars(full).items() if k != "func"}
    assert lazy.func is full.func


def _farm_job(tmp_path):
    from scenes import make_plane_stage

    from pointsss.farm import task as farm_task

    stage = make_plane_stage(tmp_path / "sh030.usda", size=4.0)
    settings = json.dumps({"resolution": "16x12", "camera": "/World/Camera", "spacing": 0.2})
    common = ["--stage", stage, "--frame", "1", "--tiles", "1x1", "--out-dir", str(tmp_path / "out"),
              "--settings", settings]
    assert farm_task.main(["bake", *common]) == 0
    assert farm_task.main(["evaluate", *common, "--tile", "0"]) == 0
    return common


def test_resumed_task_that_skips_loads_neither_numpy_nor_zarr_nor_the_core(tmp_path):
    common = _farm_job(tmp_path)
    for argv in (["bake", *common, "--resume"], ["evaluate", *common, "--tile", "0", "--resume"]):
        probe = ("import json, sys\nfrom pointsss.farm.task import main\n"
                 f"assert main({argv!r}) == 0\n"
                 "print(json.dumps({m: m in sys.modules for m in "
                 "('numpy', 'zarr', 'jsonschema', 'pointsss._core', 'matplotlib', 'grpc')}))")
        out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True, cwd=ROOT)
        assert "skipped" in out.stdout, out.stdout
        assert not any(json.loads(out.stdout.strip().splitlines()[-1]).values()), (argv[0], out.stdout)


def test_resume_rebakes_a_cloud_with_a_missing_or_truncated_shard(tmp_path, capsys):
    from pointsss.farm import task as farm_task

    common = _farm_job(tmp_path)
    cloud = tmp_path / "out" / "clouds" / "0001"
    shard = next(p for p in sorted(cloud.rglob("*")) if p.is_file() and "/position/c/" in p.as_posix())
    shard.write_bytes(shard.read_bytes()[:-3])
    capsys.readouterr()
    assert farm_task.main(["bake", *common, "--resume"]) == 0
    assert "skipped" not in capsys.readouterr().out
    assert farm_task.main(["bake", *common, "--resume"]) == 0
    assert "skipped" in capsys.readouterr().out
    shard = next(p for p in sorted(cloud.rglob("*")) if p.is_file() and "/position/c/" in p.as_posix())
    shard.unlink()
    assert farm_task.main(["bake", *common, "--resume"]) == 0
    assert "skipped" not in capsys.readouterr().out


def test_resumed_tile_with_an_edited_manifest_fails_with_the_manifest_named(tmp_path, capsys):
    from pointsss.farm import task as farm_task

    common = _farm_job(tmp_path)
    manifest = tmp_path / "out" / "clouds" / "0001" / "manifest.json"
    rec = json.loads(manifest.read_text())
    rec["frame"] = 2.0  # edited after the bake: its id no longer matches
    manifest.write_text(json.dumps(rec))
    capsys.readouterr()
    assert farm_task.main(["evaluate", *common, "--tile", "0", "--resume"]) == 5
    err = capsys.readouterr().err
    assert "manifest.json" in err and "does not match its id" in err
