"""OpenCue: the shot job serialised by pyoutline, valid against the cjsl DTD."""

from __future__ import annotations

import shutil
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from pxr import Gf, Usd, UsdRender

from pointsss.cli.main import main as cli_main
from pointsss.errors import InputError, NotFoundError
from pointsss.farm import JobSpec, compact_frames
from pointsss.farm import opencue
from scenes import make_plane_stage

REPO = Path(__file__).resolve().parents[1]
DTD = Path(__file__).resolve().parent / "vendor" / "opencue" / "cjsl-1.15.dtd"


def validate_dtd(xml_path: Path) -> None:
    """Raise AssertionError with the validator's message when the XML breaks the DTD."""
    assert DTD.is_file(), f"the cjsl DTD is expected at {DTD}"
    try:
        from lxml import etree
    except ImportError:
        etree = None
    if etree is not None:
        dtd = etree.DTD(str(DTD))
        doc = etree.parse(str(xml_path), etree.XMLParser(load_dtd=False, no_network=True))
        assert dtd.validate(doc), dtd.error_log.filter_from_errors()
        return
    xmllint = shutil.which("xmllint")
    assert xmllint, "validating the OpenCue XML needs lxml (pip install '.[test]') or xmllint"
    proc = subprocess.run([xmllint, "--noout", "--nonet", "--dtdvalid", str(DTD), str(xml_path)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


@pytest.fixture
def stage(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))  # pyoutline writes its session under $HOME/.opencue
    path = tmp_path / "shots" / "sh010.usda"
    path.parent.mkdir()
    # a real shot (an SSS plane, a camera, render settings): submit checks the stage before writing a job
    make_plane_stage(path, size=4.0)
    stage = Usd.Stage.Open(str(path))
    settings = UsdRender.Settings.Define(stage, "/Render/Settings")
    settings.CreateCameraRel().SetTargets(["/World/Camera"])
    settings.CreateResolutionAttr(Gf.Vec2i(32, 24))
    stage.SetMetadata("renderSettingsPrimPath", "/Render/Settings")
    stage.GetRootLayer().Save()
    return path


def test_job_xml_is_valid_against_the_cjsl_dtd(stage, tmp_path):
    spec = JobSpec(stage=stage, frames=[1001, 1002, 1003], tiles=(3, 2), output_dir=tmp_path / "out",
                   show="myshow", settings={"spp": 2, "disk": False})
    path = opencue.write_job(spec, tmp_path / "job")["xml"]
    validate_dtd(path)
    root = ET.parse(path).getroot()
    assert root.findtext("show") == "myshow" and root.findtext("shot") == "sh010"
    job = root.find("job")
    assert job is not None and job.get("name") == "myshow_sh010_1001-1003_pointsss"
    layers = {layer.get("name"): layer for layer in job.iter("layer")}
    assert list(layers) == ["bake"] + [f"evaluate_t{i:03d}" for i in range(6)] + ["assemble"]
    for layer in layers.values():
        assert layer.findtext("range") == "1001-1003"
        assert layer.findtext("chunk") == "1"
        assert "#IFRAME#" in layer.findtext("cmd")
    assert "--tile 4" in layers["evaluate_t004"].findtext("cmd")
    assert "-m pointsss.farm.task assemble" in layers["assemble"].findtext("cmd")
    depends = [(d.get("type"), d.findtext("deplayer"), d.findtext("onlayer")) for d in root.iter("depend")]
    assert ("FRAME_BY_FRAME", "evaluate_t000", "bake") in depends
    assert sum(1 for d in depends if d[1] == "assemble") == 6
    assert all(t == "FRAME_BY_FRAME" for t, _, _ in depends) and len(depends) == 12
    # the session went under the temporary HOME, nowhere else
    assert (tmp_path / "home" / ".opencue" / "sessions").is_dir()


def test_cli_submit_opencue_writes_the_xml(stage, tmp_path, capsys):
    code = cli_main(["submit", str(stage), "--frames", "1-4x2", "--tiles", "2x1", "--farm", "opencue",
                     "--out", str(tmp_path / "job"), "--show", "s1"])
    assert code == 0
    xml = tmp_path / "job" / "job.xml"
    validate_dtd(xml)
    assert ET.parse(xml).getroot().find("job").find("layers").find("layer").findtext("range") == "1,3"
    assert "job.xml" in capsys.readouterr().out
    cmd = ET.parse(xml).getroot().find("job").find("layers").find("layer").findtext("cmd")
    assert "--resume=true" in cmd
    assert cli_main(["submit", str(stage), "--frames", "1", "--farm", "opencue", "--out", str(tmp_path / "job2"),
                     "--no-resume"]) == 0
    cmd = ET.parse(tmp_path / "job2" / "job.xml").getroot().find("job").find("layers").find("layer").findtext("cmd")
    assert "--resume=false" in cmd


def test_bad_submissions_are_clear(stage, tmp_path, capsys):
    assert cli_main(["submit", str(tmp_path / "nope.usda"), "--frames", "1", "--farm", "opencue",
                     "--out", str(tmp_path / "j")]) == NotFoundError.exit_code
    assert "does not exist" in capsys.readouterr().err
    assert cli_main(["submit", str(stage), "--frames", "5-1", "--farm", "opencue",
                     "--out", str(tmp_path / "j")]) == InputError.exit_code
    assert cli_main(["submit", str(stage), "--frames", "1", "--tiles", "0x2", "--farm", "opencue",
                     "--out", str(tmp_path / "j")]) == InputError.exit_code
    assert not (tmp_path / "j").exists()


def test_compact_frames():
    assert compact_frames([1005, 1001, 1002, 1003]) == "1001-1003,1005"
    assert compact_frames([7]) == "7"
    with pytest.raises(InputError):
        compact_frames([])
