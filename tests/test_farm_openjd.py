"""Open Job Description: the template passes openjd check, and openjd run runs
the job as submitted (from another working directory) on a tiny shot."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from pointsss.cli.main import main as cli_main
from pointsss.farm import openjd
from pointsss.farm import task as farm_task
from scenes import make_plane_stage

OPENJD = shutil.which("openjd") or str(Path(sys.executable).with_name("openjd"))
MATERIAL = dict(color=(0.8, 0.5, 0.3), radius=(1.0, 0.5, 0.25), scale=0.2)
SETTINGS = ["--resolution", "32x24", "--camera", "/World/Camera", "--spacing", "0.1"]


def _openjd(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([OPENJD, *args], capture_output=True, text=True, cwd=cwd, timeout=300)


@pytest.fixture(scope="module")
def submitted(tmp_path_factory):
    base = tmp_path_factory.mktemp("farm")
    (base / "shots").mkdir()
    stage = make_plane_stage(base / "shots" / "sh010.usda", size=4.0, material_kwargs=MATERIAL)
    job = base / "job"
    code = cli_main(["submit", stage, "--frames", "1-2", "--tiles", "2x1", "--farm", "openjd", "--out", str(job),
                     "--show", "demo", *SETTINGS])
    assert code == 0
    return base, Path(stage), job


def test_template_passes_openjd_check(submitted):
    base, stage, job = submitted
    proc = _openjd("check", str(job / "template.yaml"), cwd=base)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "passes validation" in proc.stdout
    openjd.check(job / "template.yaml")  # the same through openjd-model


def test_template_structure_and_relative_defaults(submitted):
    base, stage, job = submitted
    tpl = yaml.safe_load((job / "template.yaml").read_text())
    assert tpl["specificationVersion"] == "jobtemplate-2023-09"
    params = {p["name"]: p for p in tpl["parameterDefinitions"]}
    assert params["StagePath"]["type"] == "PATH" and not os.path.isabs(params["StagePath"]["default"])
    assert params["OutputDir"]["type"] == "PATH" and not os.path.isabs(params["OutputDir"]["default"])
    assert (job / params["StagePath"]["default"]).resolve() == stage.resolve()
    assert {"Frames", "Tiles", "TileIndices", "Settings"} <= set(params)
    steps = {s["name"]: s for s in tpl["steps"]}
    assert list(steps) == ["Bake", "Evaluate", "AssembleReport"]
    assert steps["Evaluate"]["dependencies"] == [{"dependsOn": "Bake"}]
    assert steps["AssembleReport"]["dependencies"] == [{"dependsOn": "Evaluate"}]
    names = [p["name"] for p in steps["Evaluate"]["parameterSpace"]["taskParameterDefinitions"]]
    assert names == ["Frame", "Tile"]
    values = json.loads((job / "params.json").read_text())
    assert values["StagePath"] == str(stage) and os.path.isabs(values["OutputDir"])
    assert values["Frames"] == "1-2" and values["Tiles"] == "2x1" and values["TileIndices"] == "0-1"
    assert values["Python"] == sys.executable
    bundle = yaml.safe_load((job / "parameter_values.yaml").read_text())
    assert {p["name"]: p["value"] for p in bundle["parameterValues"]} == values


@pytest.mark.slow
def test_openjd_run_renders_the_job_as_submitted(submitted, tmp_path):
    from pointsss.shot.render import render

    base, stage, job = submitted
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    proc = _openjd("run", str(job / "template.yaml"), "-p", f"file://{job / 'params.json'}", cwd=elsewhere)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-4000:]
    # the tasks' own lines: timestamped progress, and the OpenJD progress and status lines the session reads
    assert re.search(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z INFO +task\.bake: lighting frame 1", log), log[-4000:]
    assert re.search(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z INFO +task\.evaluate: traversal frame 2 tile 1", log)
    percents = [float(p) for p in re.findall(r"openjd_progress: ([0-9.]+)\s*$", log, re.MULTILINE)]
    assert percents and all(0.0 <= p <= 100.0 for p in percents) and percents.count(100.0) >= 2 + 4 + 2
    assert "openjd_status: assembled frame 2" in log
    out = job  # --out: the output folder; the job files go there too (no --job-dir)
    frames = sorted(p.name for p in out.glob("*.exr"))
    assert frames == ["sh010.0001.exr", "sh010.0002.exr"]
    # the same pixels and bytes as the in-process render of the same settings
    local = render(stage, "1-2", tmp_path / "local", tiles=(2, 1), jobs=1, resolution=(32, 24),
                   camera="/World/Camera", spacing=0.1, time_metadata=False)
    for frame in local:
        assert (out / frame.name).read_bytes() == frame.read_bytes()
    # the report, with one row per frame
    report_md = (out / "report.md").read_text()
    assert "sh010" in report_md and "2 frame(s)" in report_md
    assert "\n| 1 |" in report_md and "\n| 2 |" in report_md and "Total (2 frames)" in report_md
    assert (out / "report.html").is_file() and (out / "report.html").stat().st_size > 1000
    for f in ("0001", "0002"):
        assert (out / "stats" / f / "frame.stats.json").is_file()
    assert not list(elsewhere.iterdir())  # nothing written into the working directory

    # run again: every task is up to date and skipped; nothing changes
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*.exr")}
    again = _openjd("run", str(job / "template.yaml"), "-p", f"file://{job / 'params.json'}", cwd=elsewhere)
    assert again.returncode == 0, (again.stdout + again.stderr)[-4000:]
    assert (again.stdout + again.stderr).count("skipped") >= 2 + 4 + 2
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.exr")} == before


def test_task_rerun_gives_the_same_bytes_and_resume_follows_inputs(tmp_path, capsys):
    stage = make_plane_stage(tmp_path / "sh020.usda", size=4.0, material_kwargs=MATERIAL)
    settings = json.dumps({"resolution": "32x24", "camera": "/World/Camera", "spacing": 0.1})
    common = ["--stage", stage, "--frame", "1", "--tiles", "1x1", "--out-dir", str(tmp_path / "out"),
              "--settings", settings]
    assert farm_task.main(["bake", *common]) == 0
    assert farm_task.main(["evaluate", *common, "--tile", "0"]) == 0
    tile = tmp_path / "out" / "tiles" / "0001" / "tile.0.exr"
    first = tile.read_bytes()
    assert farm_task.main(["evaluate", *common, "--tile", "0"]) == 0  # no --resume: re-rendered
    assert tile.read_bytes() == first
    capsys.readouterr()
    assert farm_task.main(["evaluate", *common, "--tile", "0", "--resume"]) == 0
    assert "skipped" in capsys.readouterr().out
    # a new bake (other settings) changes the cloud: the tile is no longer up to date
    other = json.dumps({"resolution": "32x24", "camera": "/World/Camera", "spacing": 0.2})
    common_other = [*common[:-1], other]
    assert farm_task.main(["bake", *common_other, "--resume"]) == 0
    assert "skipped" not in capsys.readouterr().out
    assert farm_task.main(["evaluate", *common_other, "--tile", "0", "--resume"]) == 0
    assert "skipped" not in capsys.readouterr().out
    assert farm_task.main(["assemble", *common_other, "--resume", "--report=false"]) == 0
    assert (tmp_path / "out" / "sh020.0001.exr").is_file()
    capsys.readouterr()
    assert farm_task.main(["bake", *common_other, "--resume"]) == 0
    assert "skipped" in capsys.readouterr().out
    # a change in a layer the stage references (not the root file) makes the bake stale
    from pxr import Sdf, Usd

    lights = tmp_path / "lights.usda"
    layer = Sdf.Layer.CreateNew(str(lights))
    layer.Save()
    root_stage = Usd.Stage.Open(stage)
    root_stage.GetRootLayer().subLayerPaths.append(str(lights))
    root_stage.GetRootLayer().Save()
    assert farm_task.main(["bake", *common_other, "--resume"]) == 0
    capsys.readouterr()
    assert farm_task.main(["bake", *common_other, "--resume"]) == 0
    assert "skipped" in capsys.readouterr().out
    sub = Usd.Stage.Open(str(lights))
    sub.OverridePrim("/World/Sun").CreateAttribute("inputs:intensity", Sdf.ValueTypeNames.Float).Set(3.0)
    sub.GetRootLayer().Save()
    assert farm_task.main(["bake", *common_other, "--resume"]) == 0
    assert "skipped" not in capsys.readouterr().out


def test_task_errors_exit_with_their_codes(tmp_path, capsys):
    common = ["--stage", str(tmp_path / "missing.usda"), "--frame", "1", "--tiles", "1x1",
              "--out-dir", str(tmp_path / "out")]
    assert farm_task.main(["bake", *common]) != 0
    err = capsys.readouterr().err
    assert "missing.usda" in err and len(err.strip().splitlines()) == 1
    assert farm_task.main(["assemble", *common, "--tiles", "2x1"]) == 4  # no tiles: NotFoundError
    assert farm_task.main(["evaluate", *common, "--settings", "[1]", "--tile", "0"]) == 2
