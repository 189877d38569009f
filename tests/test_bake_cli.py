"""pointsss bake / inspect / export-points from the command line: output, errors, exit codes."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from pxr import Usd, UsdGeom

from pointsss.cli.main import main
from scenes import add_mesh, add_plane, add_sss_material, make_plane_stage, make_stage


@pytest.fixture()
def shot(tmp_path):
    """A plane stage alone in its own folder, to check nothing is written next to it."""
    d = tmp_path / "shots"
    d.mkdir()
    make_plane_stage(d / "plane.usda", size=4.0, camera=False)
    return d / "plane.usda"


def run_cli(capsys, *argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_bake_prints_the_table_and_writes_only_the_cloud(shot, tmp_path, capsys):
    before = sorted(os.listdir(shot.parent))
    code, out, err = run_cli(capsys, "bake", shot, "--frame", 1, "--out", tmp_path / "cloud", "--spacing", 0.1)
    assert code == 0, err
    for label in ("samples", "time to sample", "time to light", "bytes in memory", "bytes on disk"):
        assert label in out
    assert "1,600" in out  # 16 square units at spacing 0.1
    assert sorted(os.listdir(shot.parent)) == before
    assert (tmp_path / "cloud" / "manifest.json").is_file()
    assert (tmp_path / "cloud" / "pointsss.usda").is_file()
    assert (tmp_path / "cloud" / "bake.stats.json").is_file()


def test_inspect_json_and_table(shot, tmp_path, capsys):
    assert run_cli(capsys, "bake", shot, "--frame", 1, "--out", tmp_path / "cloud", "--spacing", 0.1,
                   "--quiet")[0] == 0
    code, out, err = run_cli(capsys, "inspect", tmp_path / "cloud", "--json")
    assert code == 0, err
    info = json.loads(out)
    assert info["counts"]["points"] == 1600 and info["frame"] == 1
    assert info["groups"][0]["name"] == "/World/Plane" and info["groups"][0]["count"] == 1600
    assert info["integrity"]["ok"] and info["integrity"]["problems"] == []
    assert 0 <= info["bytes_on_disk"] - sum(a["bytes"] for a in info["arrays"].values()) < 1000  # + group zarr.json
    lo, hi = info["bounds"]
    assert lo[0] == pytest.approx(-2, abs=0.1) and hi[1] == pytest.approx(2, abs=0.1)
    assert set(info["arrays"]) >= {"position", "normal", "area", "irradiance", "group", "top_lo"}
    assert info["manifest"]["id"] == info["id"] and info["manifest"]["schema"] == "PointCloud.1"
    assert info["manifest"]["groups"][0]["profile"]["kind"] == info["groups"][0]["profile"]
    code, out, _ = run_cli(capsys, "inspect", tmp_path / "cloud")
    assert code == 0 and "integrity: ok" in out and "irradiance" in out and "/World/Plane" in out
    # damage one shard: inspect reports it and exits non-zero, naming the chunk
    shard = tmp_path / "cloud" / "irradiance" / "c" / "0" / "0"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    code, out, err = run_cli(capsys, "inspect", tmp_path / "cloud", "--json")
    assert code == 5
    assert json.loads(out)["integrity"]["ok"] is False
    assert "irradiance/c/0/0" in err and "re-run the bake for frame 1" in err and len(err.strip().splitlines()) == 1


def test_export_points(shot, tmp_path, capsys):
    assert run_cli(capsys, "bake", shot, "--frame", 1, "--out", tmp_path / "cloud", "--spacing", 0.05,
                   "--quiet")[0] == 0
    code, out, err = run_cli(capsys, "export-points", tmp_path / "cloud", "--out", tmp_path / "preview.usdc",
                             "--max-points", 500)
    assert code == 0, err
    stage = Usd.Stage.Open(str(tmp_path / "preview.usdc"))
    pts = UsdGeom.Points(stage.GetPrimAtPath("/PointsssPreview/Cloud"))
    n = len(pts.GetPointsAttr().Get())
    assert 200 <= n <= 500 and f"wrote {n:,} of 6,400 points" in out
    pv = UsdGeom.PrimvarsAPI(pts)
    assert len(pv.GetPrimvar("displayColor").Get()) == n and len(pts.GetWidthsAttr().Get()) == n
    code, _, err = run_cli(capsys, "export-points", tmp_path / "nothing", "--out", tmp_path / "p.usdc")
    assert code == 4 and "does not exist" in err


def _one_line_error(code, err, fragment):
    assert code != 0
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err and fragment in lines[0], err


def test_cli_errors_are_one_line_and_non_zero(tmp_path, capsys):
    code, _, err = run_cli(capsys, "bake", tmp_path / "missing.usda", "--frame", 1, "--out", tmp_path / "c")
    _one_line_error(code, err, "not found")
    plain = make_stage(tmp_path / "plain.usda")
    add_plane(plain, "/World/Plane", 4.0, material=add_sss_material(plain, "/World/Looks/P", "plain"))
    plain.GetRootLayer().Save()
    code, _, err = run_cli(capsys, "bake", tmp_path / "plain.usda", "--frame", 1, "--out", tmp_path / "c")
    _one_line_error(code, err, "no mesh with a subsurface material bound")
    deg = make_stage(tmp_path / "deg.usda")
    add_mesh(deg, "/World/Flat", [(0, 0, 0), (1, 0, 0), (2, 0, 0)], [3], [0, 1, 2],
             material=add_sss_material(deg, "/World/Looks/SSS"))
    deg.GetRootLayer().Save()
    code, _, err = run_cli(capsys, "bake", tmp_path / "deg.usda", "--frame", 1, "--out", tmp_path / "c")
    _one_line_error(code, err, "/World/Flat has a subsurface material but only degenerate triangles")
    # one good and one zero-area triangle: dropped with a warning, or an error under --strict-geometry
    part = make_stage(tmp_path / "part.usda")
    add_mesh(part, "/World/Part", [(0, 0, 0), (1, 0, 0), (0, 1, 0), (2, 0, 0)], [3, 3], [0, 1, 2, 0, 1, 3],
             material=add_sss_material(part, "/World/Looks/SSS"))
    part.GetRootLayer().Save()
    code, _, err = run_cli(capsys, "bake", tmp_path / "part.usda", "--frame", 1, "--out", tmp_path / "p",
                           "--spacing", 0.05, "--quiet")
    assert code == 0 and "warning: /World/Part: 1 degenerate triangles dropped" in err
    code, _, err = run_cli(capsys, "bake", tmp_path / "part.usda", "--frame", 1, "--out", tmp_path / "c",
                           "--strict-geometry")
    _one_line_error(code, err, "mesh /World/Part has 1 degenerate triangles")
    (tmp_path / "broken.usda").write_text("#usda 1.0\n(\n this is not usd\n")
    code, _, err = run_cli(capsys, "bake", tmp_path / "broken.usda", "--frame", 1, "--out", tmp_path / "c")
    _one_line_error(code, err, "cannot read stage")
    assert not (tmp_path / "c").exists()


def test_frame_outside_time_samples_warns_and_succeeds(tmp_path, capsys):
    stage = make_stage(tmp_path / "anim.usda", start=1001, end=1010)
    add_plane(stage, "/World/Plane", 2.0, material=add_sss_material(stage, "/World/Looks/SSS"))
    stage.GetRootLayer().Save()
    code, out, err = run_cli(capsys, "bake", tmp_path / "anim.usda", "--frame", 990, "--out", tmp_path / "c",
                             "--spacing", 0.2)
    assert code == 0
    assert "warning: frame 990 lies outside the stage's time range 1001-1010" in err
    assert "no UsdLux light" in err


def test_installed_script(shot, tmp_path):
    exe = shutil.which("pointsss", path=str(Path(sys.executable).parent)) or shutil.which("pointsss")
    if exe is None:
        pytest.skip("the pointsss console script is not installed in this environment")
    r = subprocess.run([exe, "bake", str(shot), "--frame", "1", "--out", str(tmp_path / "cloud"), "--spacing",
                        "0.2", "--quiet"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([exe, "inspect", str(tmp_path / "cloud"), "--json"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0 and json.loads(r.stdout)["counts"]["points"] == 400
    r = subprocess.run([exe, "bake", str(shot), "--frame", "1", "--out", str(tmp_path / "x"), "--variant", "oops"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "SET=NAME" in r.stderr
