"""The farm's memory estimate on instanced shots: a prototype placed many times (native instances,
PointInstancer instances) is refined and held once, so the estimate counts its triangles once plus
a small cost per placement, not once per placement; a shot without repeated prototypes keeps the
formula it was fitted with; and the requirement stays at or above the measured peak RSS of a real
bake and tile of an instanced shot."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

from pointsss.farm import JobSpec
from pointsss.farm.resources import (COPY_BYTES_PER_TRIANGLE, MIB, PLACEMENT_BYTES, estimate_memory,
                                     requirement_mib, task_bytes)
from scenes import (_set_translate, add_camera, add_distant_light, add_plane, add_sphere, add_sss_material,
                    make_plane_stage, make_stage, make_subdiv_cube_stage)

SETTINGS = {"resolution": "64x48", "camera": "/World/Camera", "spacing": 0.05}
ROCK_LAT, ROCK_LON = 80, 160  # the occluder prototype: 2 x 80 x 160 triangles, less the poles'


def _instanced_stage(path: Path, placements: int) -> str:
    """An SSS plane prototype and a dense occluder sphere prototype, each placed ``placements`` times
    as native instances, and the sphere ``placements`` more times by a PointInstancer; a sun and a
    camera looking down at them."""
    stage = make_stage(path)
    mat = add_sss_material(stage, "/World/Looks/SSS", "standard_surface")
    protos = stage.DefinePrim("/World/Protos", "Xform")
    protos.SetSpecifier(Sdf.SpecifierClass)
    for name in ("Tile", "Rock"):
        stage.DefinePrim(f"/World/Protos/{name}", "Xform")
    add_plane(stage, "/World/Protos/Tile/Geo", 1.0, 20, material=mat)
    add_sphere(stage, "/World/Protos/Rock/Geo", 0.3, (0.0, 0.0, 0.5), n_lat=ROCK_LAT, n_lon=ROCK_LON)
    for i in range(placements):
        off = (1.2 * (i % 4) - 1.8, 1.2 * (i // 4) - 1.8, 0.0)
        for name in ("Tile", "Rock"):
            p = stage.DefinePrim(f"/World/{name}{i}", "Xform")
            p.GetInherits().AddInherit(f"/World/Protos/{name}")
            p.SetInstanceable(True)
            _set_translate(UsdGeom.Xformable(p), off)
    inst = UsdGeom.PointInstancer.Define(stage, "/World/Scatter")
    add_sphere(stage, "/World/Scatter/Protos/Pebble", 0.2, n_lat=ROCK_LAT, n_lon=ROCK_LON)
    inst.CreatePrototypesRel().SetTargets([Sdf.Path("/World/Scatter/Protos/Pebble")])
    inst.CreateProtoIndicesAttr(Vt.IntArray([0] * placements))
    inst.CreatePositionsAttr(Vt.Vec3fArray([Gf.Vec3f(0.6 * i - 2.0, 3.0, 0.2) for i in range(placements)]))
    add_distant_light(stage, "/World/Sun")
    add_camera(stage, "/World/Camera", position=(0.0, 0.0, 12.0))
    stage.GetRootLayer().Save()
    return str(path)


def _estimate(stage_path: str, out: Path):
    spec = JobSpec(stage=stage_path, frames=[1], tiles=(1, 1), output_dir=out, settings=SETTINGS)
    return spec.estimate_memory(spec.check_shot())


def test_an_instanced_stage_is_estimated_near_its_single_placement(tmp_path):
    one = _estimate(_instanced_stage(tmp_path / "one.usda", 1), tmp_path / "o1")
    many = _estimate(_instanced_stage(tmp_path / "many.usda", 12), tmp_path / "o12")
    g1, g12 = one.geometry, many.geometry
    assert g1 is not None and g12 is not None
    # each prototype held once: the same triangles, however many placements
    assert many.triangles == one.triangles == g1.traced
    assert g12.traced == 12 * g1.traced
    assert g12.placements == 3 * 11
    tile_cage = 2 * 20 * 20
    assert g12.copies == 11 * tile_cage  # the SSS placements' world copies; the occluders' make none
    # beside the cloud (12 times the SSS area), the placements add their own term alone
    assert many.points == pytest.approx(12 * one.points, rel=0.01)
    held_once = task_bytes(one.triangles, many.points, many.bytes_per_point, many.shading_points, many.pixels)
    extra = PLACEMENT_BYTES * g12.placements + COPY_BYTES_PER_TRIANGLE * g12.copies
    for kind in ("bake", "evaluate"):
        assert many.task_bytes[kind] == pytest.approx(held_once[kind] + extra)
    assert extra < 0.05 * max(many.task_bytes.values())
    # counting every placement's triangles would ask for several times more
    per_placement = max(task_bytes(g12.traced, many.points, many.bytes_per_point, many.shading_points,
                                   many.pixels).values())
    assert requirement_mib(per_placement) > 2 * many.memory_mib
    assert "held once of" in many.line() and "\n" not in many.line()
    assert "held once" not in one.line()


def test_a_stage_without_repeated_prototypes_keeps_its_formula(tmp_path):
    stage = make_plane_stage(tmp_path / "sh.usda", size=4.0, resolution=100)
    settings = {"resolution": "96x72", "camera": "/World/Camera", "spacing": 0.02}
    spec = JobSpec(stage=stage, frames=[1], tiles=(2, 2), output_dir=tmp_path / "out", settings=settings)
    shot = spec.check_shot()
    est = estimate_memory(shot.stage, 1.0, shot.camera, (2, 2), settings)
    assert est.triangles == est.geometry.traced == 2 * 100 * 100
    assert est.geometry.placements == est.geometry.copies == 0
    assert est.memory_mib == requirement_mib(max(task_bytes(est.triangles, est.points, est.bytes_per_point,
                                                            est.shading_points, est.pixels).values()))


def _peak_rss(args: list[str], log: Path) -> int:
    """Run one fresh process; its ru_maxrss in bytes (wait4), which also counts the pages it was forked with."""
    with open(log, "wb") as f:
        proc = subprocess.Popen(args, stdout=f, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    assert proc.returncode == 0, log.read_text(errors="replace")[-4000:]
    return int(usage.ru_maxrss) * 1024  # kilobytes on Linux


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="ru_maxrss in kilobytes is Linux's")
def test_the_instanced_estimate_covers_the_measured_bake_and_tile_peaks(tmp_path):
    stage = _instanced_stage(tmp_path / "sh.usda", 12)
    out = tmp_path / "out"
    est = _estimate(stage, out)
    common = ["--stage", stage, "--frame", "1", "--tiles", "1x1", "--out-dir", str(out),
              "--settings", json.dumps(SETTINGS)]
    task = [sys.executable, "-m", "pointsss.farm.task"]
    # wait4's ru_maxrss of a child also counts the parent's pages it was forked with (a whole test
    # session's, in a full suite): each task's own VmHWM, which its Stats.1 record keeps, is the peak
    forked = [_peak_rss(task + ["bake", *common], tmp_path / "bake.log"),
              _peak_rss(task + ["evaluate", *common, "--tile", "0"], tmp_path / "tile.log")]
    bake, tile = (json.loads((out / "stats" / "0001" / name).read_text())["memory"]["peak_rss_bytes"]
                  for name in ("bake.stats.json", "tile.0.stats.json"))
    assert 0 < bake <= forked[0] and 0 < tile <= forked[1]
    measured = max(bake, tile)
    estimated = est.task_bytes
    # each task's own requirement covers its peak, and the job's covers both
    assert requirement_mib(estimated["bake"]) * MIB >= bake, (est.line(), bake, tile)
    assert requirement_mib(estimated["evaluate"]) * MIB >= tile, (est.line(), bake, tile)
    assert measured <= est.memory_mib * MIB <= 3 * measured, (est.line(), bake, tile)


def test_subdivision_meshes_are_counted_at_the_level_the_bake_refines_them_to(tmp_path):
    """The density plan's levels come from the cages' statistics; a job's subdiv_level fixes them."""
    stage = make_subdiv_cube_stage(tmp_path / "cube.usda")
    opened = Usd.Stage.Open(stage)
    add_camera(opened, "/World/Camera", position=(0.0, 0.0, 8.0))
    opened.GetRootLayer().Save()
    spec = JobSpec(stage=stage, frames=[1], tiles=(1, 1), output_dir=tmp_path / "o",
                   settings={"resolution": "64x48", "camera": "/World/Camera", "spacing": 0.05})
    shot = spec.check_shot()
    cage = 6 * 2  # six quads
    planned = estimate_memory(shot.stage, 1.0, shot.camera, (1, 1), {"spacing": 0.05})
    assert planned.triangles >= cage * 4 ** 2
    fixed = estimate_memory(shot.stage, 1.0, shot.camera, (1, 1), {"spacing": 0.05, "subdiv_level": 1})
    assert fixed.triangles == cage * 4
