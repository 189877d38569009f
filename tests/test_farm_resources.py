"""Farm resources and output naming: OpenJD host requirements, timeouts, cancelation and frames per task;
OpenCue cores, memory, tags, service, facility, user and retries (against the cjsl DTD); the memory
estimate against a measured peak RSS; frame patterns, --shot, submit's --out, report of a job folder;
the lone-camera default; EXR half float, compression and the standard camera matrices."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import yaml
from pxr import Gf, Usd, UsdRender

from pointsss.cli.main import main as cli_main
from pointsss.errors import InputError
from pointsss.farm import JobSpec, opencue, openjd
from pointsss.farm.resources import MIB, estimate_memory, existing_cloud, requirement_mib, task_bytes
from pointsss.naming import check_pattern, format_frame, frame_path
from scenes import add_camera, make_plane_stage
from test_farm_opencue import validate_dtd

OPENJD = shutil.which("openjd") or str(Path(sys.executable).with_name("openjd"))
MATERIAL = dict(color=(0.8, 0.5, 0.3), radius=(1.0, 0.5, 0.25), scale=0.2)
SETTINGS = ["--resolution", "32x24", "--camera", "/World/Camera", "--spacing", "0.1"]


def _shot(path: Path, *, render_settings: bool = False) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    stage = make_plane_stage(path, size=4.0, material_kwargs=MATERIAL)
    if render_settings:
        s = Usd.Stage.Open(stage)
        rs = UsdRender.Settings.Define(s, "/Render/Settings")
        rs.CreateCameraRel().SetTargets(["/World/Camera"])
        rs.CreateResolutionAttr(Gf.Vec2i(32, 24))
        s.SetMetadata("renderSettingsPrimPath", "/Render/Settings")
        s.GetRootLayer().Save()
    return stage


# --------------------------------------------------------------------------- OpenJD


def test_openjd_template_has_requirements_timeouts_cancelation_and_chunks(tmp_path):
    stage = _shot(tmp_path / "shots" / "sh010.usda")
    spec = JobSpec(stage=stage, frames=[1, 2, 3, 5], tiles=(2, 1), output_dir=tmp_path / "out", show="demo",
                   settings={"resolution": "32x24", "camera": "/World/Camera", "spacing": 0.1},
                   cpus=4, memory_mib=3072, os_family="linux", cpu_arch="x86_64", timeout_s=3600,
                   cancel_grace_s=45, frames_per_task=2)
    paths = openjd.write_job(spec, tmp_path / "job")
    openjd.check(paths["template"])  # openjd-model validates it (with the TASK_CHUNKING extension)
    tpl = yaml.safe_load(paths["template"].read_text())
    assert tpl["extensions"] == ["TASK_CHUNKING"]
    assert "," not in tpl["name"] and tpl["name"] == "{{Param.Show}}_{{Param.Shot}}_1-5_pointsss"
    for step in tpl["steps"]:
        req = step["hostRequirements"]
        assert req["amounts"] == [{"name": "amount.worker.vcpu", "min": 4},
                                  {"name": "amount.worker.memory", "min": 3072}]
        assert req["attributes"] == [{"name": "attr.worker.os.family", "anyOf": ["linux"]},
                                     {"name": "attr.worker.cpu.arch", "anyOf": ["x86_64"]}]
        on_run = step["script"]["actions"]["onRun"]
        assert on_run["timeout"] == 3600
        assert on_run["cancelation"] == {"mode": "NOTIFY_THEN_TERMINATE", "notifyPeriodInSeconds": 45}
        frame = step["parameterSpace"]["taskParameterDefinitions"][0]
        assert frame["type"] == "CHUNK[INT]" and frame["chunks"] == {"defaultTaskCount": 2,
                                                                     "rangeConstraint": "NONCONTIGUOUS"}
    # one frame per task: plain INT, no extension, and still valid
    spec1 = JobSpec(stage=stage, frames=[1, 2], tiles=(1, 1), output_dir=tmp_path / "out1",
                    settings={"resolution": "32x24", "camera": "/World/Camera"}, memory_mib=512)
    paths1 = openjd.write_job(spec1, tmp_path / "job1")
    openjd.check(paths1["template"])
    tpl1 = yaml.safe_load(paths1["template"].read_text())
    assert "extensions" not in tpl1
    assert tpl1["steps"][0]["parameterSpace"]["taskParameterDefinitions"][0]["type"] == "INT"
    assert tpl1["steps"][0]["hostRequirements"] == {"amounts": [{"name": "amount.worker.memory", "min": 512}]}


def test_jobspec_refuses_bad_resources(tmp_path):
    stage = _shot(tmp_path / "sh.usda")
    base = dict(stage=stage, frames=[1], tiles=(1, 1), output_dir=tmp_path / "o")
    for bad, want in ((dict(cpus=0), "cpus"), (dict(memory_mib=1), "memory_mib"), (dict(timeout_s=0), "timeout"),
                      (dict(cancel_grace_s=601), "cancel_grace"), (dict(frames_per_task=0), "frames_per_task"),
                      (dict(retries=-1), "retries"), (dict(os_family="beos"), "OS family"),
                      (dict(tags=["a b"]), "tag"), (dict(service=""), "service"),
                      (dict(frame_pattern="x.exr"), "frame token")):
        with pytest.raises(InputError, match=want):
            JobSpec(**base, **bad)


@pytest.mark.slow
def test_openjd_run_with_frames_per_task_shot_naming_and_a_job_folder_apart(tmp_path, capsys):
    """Chunks of two frames, frames named after --shot with a pattern, half-float piz EXRs, the job
    files in their own folder: `openjd run` renders it, and `pointsss report JOBDIR` reads the outputs."""
    from pointsss.evaluate.exr import read_exr

    stage = _shot(tmp_path / "shots" / "plate_v003.usda")
    out, job = tmp_path / "renders" / "sss", tmp_path / "jobs" / "sh042"
    code = cli_main(["submit", stage, "--frames", "1-3", "--tiles", "2x1", "--farm", "openjd", "--out", str(out),
                     "--job-dir", str(job), "--shot", "sh042", "--frame-pattern", "{shot}_sss.{frame:04d}.exr",
                     "--frames-per-task", "2", "--half", "--compression", "piz", "--cpus", "1", *SETTINGS])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert sum(1 for line in captured.out.splitlines() if line.startswith("memory per task: ")) == 1
    assert (job / "template.yaml").is_file() and not out.exists()
    proc = subprocess.run([OPENJD, "run", str(job / "template.yaml"), "-p", f"file://{job / 'params.json'}"],
                          capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    assert sorted(p.name for p in out.glob("*.exr")) == [f"sh042_sss.000{f}.exr" for f in (1, 2, 3)]
    frame = read_exr(out / "sh042_sss.0002.exr")
    assert frame.half and frame.compression == "piz"
    assert frame.pixel_types["R"] == "half" and frame.pixel_types["sss_irradiance.R"] == "float"
    # the report of the job folder is the output folder's
    assert cli_main(["report", str(job), "--format", "json", "--no-save"]) == 0
    captured = capsys.readouterr()
    assert f"job folder {job} writes to {out}" in captured.err
    report = json.loads(captured.out)
    assert len(report["rows"]) == 3


# --------------------------------------------------------------------------- OpenCue


def test_opencue_xml_has_the_resources_and_passes_the_dtd(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("USER", "wrangler7")
    monkeypatch.setenv("SHOW", "envshow")
    monkeypatch.setenv("SHOT", "envshot")
    stage = _shot(tmp_path / "shots" / "sh010.usda", render_settings=True)
    out = tmp_path / "out"
    # --show/--shot/--user defaults are read when the parser is built: from the environment
    code = cli_main(["submit", stage, "--frames", "1001-1003", "--tiles", "2x1", "--farm", "opencue",
                     "--out", str(out), "--cpus", "8", "--memory-mib", "6144", "--tags", "general,sss",
                     "--service", "pointsss", "--facility", "lax", "--retries", "5", "--timeout", "3601"])
    assert code == 0, capsys.readouterr().err
    xml = out / "job.xml"
    validate_dtd(xml)
    root = ET.parse(xml).getroot()
    assert root.findtext("facility") == "lax" and root.findtext("show") == "envshow"
    assert root.findtext("shot") == "envshot" and root.findtext("user") == "wrangler7"
    job = root.find("job")
    assert job.get("name") == "envshow_envshot_1001-1003_pointsss"
    assert job.findtext("maxretries") == "5"
    layers = list(job.iter("layer"))
    assert [layer.get("name") for layer in layers] == ["bake", "evaluate_t000", "evaluate_t001", "assemble"]
    for layer in layers:
        assert layer.findtext("cores") == "8.0"
        assert layer.findtext("memory") == "6144m"
        assert layer.findtext("tags") == "general | sss"
        assert layer.findtext("timeout") == "61"  # minutes, rounded up
        assert [s.text for s in layer.find("services")] == ["pointsss"]
    assert "--shot envshot" in layers[-1].findtext("cmd")
    # the memory estimate is the default requirement
    spec = JobSpec(stage=stage, frames=[1], tiles=(1, 1), output_dir=tmp_path / "o2", user="u1")
    estimate = spec.estimate_memory(spec.check_shot())
    assert spec.memory_mib == estimate.memory_mib >= 256
    path = opencue.write_job(spec, tmp_path / "job2")["xml"]
    validate_dtd(path)
    assert ET.parse(path).getroot().find("job").find("layers").find("layer").findtext("memory") == \
        f"{estimate.memory_mib}m"


# --------------------------------------------------------------------------- memory estimate


def _task(kind: str, common: list[str], *extra: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "pointsss.farm.task", kind, *common, *extra],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_memory_estimate_against_the_measured_peak_rss(tmp_path):
    """The requirement is at least the measured peak RSS of the job's bake and tile tasks and at most
    3 times it; a resubmission reads the cloud's manifest (points, bytes per point)."""
    stage = make_plane_stage(tmp_path / "sh.usda", size=4.0, resolution=100)
    out = tmp_path / "out"
    settings = {"resolution": "96x72", "camera": "/World/Camera", "spacing": 0.02}
    spec = JobSpec(stage=stage, frames=[1], tiles=(2, 2), output_dir=out, settings=settings)
    shot = spec.check_shot()
    first = spec.estimate_memory(shot)
    assert first.points == pytest.approx(16.0 / 0.02 ** 2, rel=0.01)  # SSS area / spacing^2
    assert first.triangles == 2 * 100 * 100 and not first.from_cloud
    common = ["--stage", stage, "--frame", "1", "--tiles", "2x2", "--out-dir", str(out),
              "--settings", json.dumps(settings)]
    _task("bake", common)
    _task("evaluate", common, "--tile", "0")
    peaks = [json.loads((out / "stats" / "0001" / name).read_text())["memory"]["peak_rss_bytes"]
             for name in ("bake.stats.json", "tile.0.stats.json")]
    measured = max(peaks)
    required = first.memory_mib * MIB
    assert measured <= required <= 3 * measured, (first.line(), peaks)
    # resubmitting: the cloud is there, and the estimate reads its manifest
    again = estimate_memory(shot.stage, 1.0, shot.camera, (2, 2), settings, cloud=out / "clouds" / "0001")
    points, per_point = existing_cloud(out / "clouds" / "0001")
    assert again.from_cloud and again.points == points and again.bytes_per_point == per_point
    assert 20 < per_point < 120
    assert measured <= again.memory_mib * MIB <= 3 * measured
    assert again.memory_mib == requirement_mib(max(task_bytes(again.triangles, points, per_point,
                                                              again.shading_points, again.pixels).values()))
    assert "memory per task: " in again.line() and "\n" not in again.line()


# --------------------------------------------------------------------------- naming


def test_frame_patterns_pad_and_keep_the_minus_sign():
    assert format_frame("{shot}.$F4.exr", 1001, "sh010") == "sh010.1001.exr"
    assert format_frame("{shot}.$F4.exr", 7, "sh010") == "sh010.0007.exr"
    assert format_frame("{shot}.$F4.exr", -1, "sh010") == "sh010.-001.exr"
    assert format_frame("beauty.{frame:04d}.exr", -1, "x") == "beauty.-001.exr"
    assert format_frame("beauty.{frame:06d}.exr", 42, "x") == "beauty.000042.exr"
    assert format_frame("b_$F.exr", -12, "x") == "b_-12.exr"
    assert format_frame("b.{frame}.exr", 3, "x") == "b.3.exr"
    assert format_frame(None, -1001, "sh") == "sh.-1001.exr"  # the padding is a minimum width
    assert check_pattern("s.{frame:04d}.exr") == "s.$F4.exr"
    assert frame_path("/r", "/shots/sh010.usda", 5) == Path("/r/sh010.0005.exr")
    assert frame_path("/r", "/shots/sh010.usda", 5, shot="sh099") == Path("/r/sh099.0005.exr")
    for bad, want in (("s.exr", "exactly one frame token"), ("$F.$F4.exr", "exactly one frame token"),
                      ("../s.$F4.exr", "no folder part"), ("s.$F4.tif", "end in .exr"),
                      ("s.{frame:4x}.$F.exr", "brace"), ("s.$F10.exr", "more than 9"),
                      ("{show}.$F4.exr", "brace")):
        with pytest.raises(InputError, match=want.replace("(", r"\(").replace("$", r"\$")):
            check_pattern(bad)
    with pytest.raises(InputError, match="folder part"):
        format_frame(None, 1, "a/b")


@pytest.mark.slow
def test_render_names_frames_after_the_shot_with_a_pattern_and_negative_frames(tmp_path, capsys):
    stage = _shot(tmp_path / "plate_v003.usda")
    out = tmp_path / "out"
    code = cli_main(["render", stage, "--frames=-1", "--tiles", "1x1", "--out", str(out), "--jobs", "1",
                     "--shot", "sh042", "--frame-pattern", "{shot}.$F4.exr", *SETTINGS])
    assert code == 0, capsys.readouterr().err
    assert sorted(p.name for p in out.glob("*.exr")) == ["sh042.-001.exr"]
    # the default: the stage's name, 4 digits
    code = cli_main(["render", stage, "--frames", "2", "--tiles", "1x1", "--out", str(tmp_path / "o2"),
                     "--jobs", "1", *SETTINGS])
    assert code == 0
    assert [p.name for p in (tmp_path / "o2").glob("*.exr")] == ["plate_v003.0002.exr"]
    assert cli_main(["render", stage, "--frames", "2", "--out", str(tmp_path / "o3"), "--frame-pattern",
                     "x.exr", *SETTINGS]) == InputError.exit_code
    assert "exactly one frame token" in capsys.readouterr().err
    assert not (tmp_path / "o3").exists()


def test_submit_out_is_the_output_folder_and_output_dir_an_alias(tmp_path, capsys):
    stage = _shot(tmp_path / "shots" / "sh010.usda")
    args = ["submit", stage, "--frames", "1-2", "--farm", "openjd", "--tiles", "1x1", *SETTINGS]
    assert cli_main([*args, "--output-dir", str(tmp_path / "a")]) == 0
    captured = capsys.readouterr()
    assert "warning: --output-dir is the old name of --out" in captured.err
    assert json.loads((tmp_path / "a" / "params.json").read_text())["OutputDir"] == str(tmp_path / "a")
    assert cli_main([*args, "--out", str(tmp_path / "b"), "--output-dir", str(tmp_path / "c")]) == 2
    assert "--out and --output-dir name two folders" in capsys.readouterr().err
    assert cli_main(args) == 2
    assert "submit needs --out DIR" in capsys.readouterr().err
    assert not (tmp_path / "b").exists() and not (tmp_path / "c").exists()
    # --help says which is which
    assert cli_main(["submit", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "the job's output folder" in text and "the old name of --out" in text and "--job-dir" in text


def test_report_follows_an_opencue_job_folder(tmp_path, monkeypatch, capsys):
    """The OpenCue job folder names its output folder in its commands: report reads it from there."""
    from pointsss.farm.job import recorded_output_dir

    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    stage = _shot(tmp_path / "shots" / "sh010.usda")
    out, job = tmp_path / "renders", tmp_path / "jobs" / "sh010"
    assert cli_main(["submit", stage, "--frames", "1", "--farm", "opencue", "--tiles", "1x1", "--out", str(out),
                     "--job-dir", str(job), *SETTINGS]) == 0
    assert recorded_output_dir(job) == out
    capsys.readouterr()
    assert cli_main(["report", str(job)]) == 4  # nothing rendered yet: the output folder does not exist
    assert f"job folder {job} writes to {out}" in capsys.readouterr().err
    common = ["--stage", stage, "--frame", "1", "--tiles", "1x1", "--out-dir", str(out), "--settings",
              json.dumps({"resolution": "32x24", "camera": "/World/Camera", "spacing": 0.1})]
    from pointsss.farm import task as farm_task

    assert farm_task.main(["bake", *common]) == 0
    assert farm_task.main(["evaluate", *common, "--tile", "0"]) == 0
    assert farm_task.main(["assemble", *common, "--report=false"]) == 0
    capsys.readouterr()
    assert cli_main(["report", str(job), "--format", "json", "--no-save"]) == 0
    assert len(json.loads(capsys.readouterr().out)["rows"]) == 1


# --------------------------------------------------------------------------- the lone camera


def test_a_lone_camera_without_render_settings_is_used_with_a_notice(tmp_path, capsys):
    from pointsss.scene import open_stage
    from pointsss.scene.camera import DEFAULT_WIDTH, resolve_camera
    from pointsss.validate import check_shot

    stage_path = _shot(tmp_path / "one.usda")  # a 36 x 24 aperture, no render settings
    cam = resolve_camera(open_stage(stage_path), 1.0)
    assert cam.path == "/World/Camera" and cam.resolution == (DEFAULT_WIDTH, 1280)
    err = capsys.readouterr().err
    assert "notice" in err and "/World/Camera" in err and "1920x1280" in err and len(err.splitlines()) == 1
    # a 16:9 aperture gives 1920x1080; a given resolution is kept
    s = Usd.Stage.Open(stage_path)
    s.GetPrimAtPath("/World/Camera").GetAttribute("verticalAperture").Set(20.25)
    s.GetRootLayer().Save()
    assert check_shot(stage_path, [1.0]).camera.resolution == (1920, 1080)
    assert resolve_camera(open_stage(stage_path), 1.0, resolution=(64, 36)).resolution == (64, 36)
    capsys.readouterr()
    # two cameras and no settings: an error naming them
    add_camera(s, "/World/Witness", position=(5.0, 0.0, 10.0))
    s.GetRootLayer().Save()
    with pytest.raises(InputError, match=r"2 cameras \(/World/Camera, /World/Witness\); pass --camera"):
        check_shot(stage_path, [1.0])
    assert check_shot(stage_path, [1.0], camera="/World/Witness", resolution=(32, 24)).camera.path == "/World/Witness"


@pytest.mark.slow
def test_submit_and_render_a_lone_camera_shot(tmp_path, capsys):
    stage = _shot(tmp_path / "sh.usda")
    code = cli_main(["render", stage, "--frames", "1", "--tiles", "1x1", "--out", str(tmp_path / "o"), "--jobs",
                     "1", "--spacing", "0.1", "--resolution", "32x24"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "rendering its only camera /World/Camera" in err
    from pointsss.evaluate.exr import read_exr

    assert read_exr(tmp_path / "o" / "sh.0001.exr").metadata["pointsss:camera"] == "/World/Camera"


# --------------------------------------------------------------------------- EXR


@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    from pointsss.bake import bake

    base = tmp_path_factory.mktemp("exr")
    stage = _shot(base / "sh.usda")
    bake(stage, 1, str(base / "cloud"), spacing=0.1, camera="/World/Camera", resolution=(32, 24))
    return base, stage


def _oiio(path: Path):
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    spec = inp.spec()
    pixels = inp.read_image(oiio.FLOAT)
    inp.close()
    return spec, pixels


def test_exr_half_compression_and_camera_matrices_read_back(baked, tmp_path):
    from pointsss.evaluate import assemble, evaluate_tile
    from pointsss.scene import open_stage
    from pointsss.scene.camera import resolve_camera

    base, stage = baked
    kw = dict(camera="/World/Camera", resolution=(32, 24), time_metadata=False, half=True, compression="piz")
    full = tmp_path / "full.exr"
    evaluate_tile(stage, 1, str(base / "cloud"), 0, (1, 1), str(full), **kw)
    spec, pixels = _oiio(full)
    names = list(spec.channelnames)
    formats = [str(f) for f in spec.channelformats] or [str(spec.format)] * len(names)
    types = dict(zip(names, formats))
    assert all(types[c] == "half" for c in "RGBA") and types["sss_irradiance.R"] == "float"
    assert spec.getattribute("compression") == "piz"
    cam = resolve_camera(open_stage(stage), 1.0, "/World/Camera", (32, 24))
    w2c = np.array(spec.getattribute("worldtocamera"), dtype=np.float64).reshape(4, 4)
    w2ndc = np.array(spec.getattribute("worldtondc"), dtype=np.float64).reshape(4, 4)
    np.testing.assert_allclose(w2c, cam.to_camera, rtol=1e-6, atol=1e-6)
    # worldToNDC takes world points to the display window's [0, 1] x [0, 1] (y down), as the camera projects them
    points = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.0], [-1.5, 1.0, 0.2]])
    h = np.c_[points, np.ones(len(points))] @ w2ndc
    ndc = h[:, :2] / h[:, 3:4]
    raster, _ = cam.project(points)
    np.testing.assert_allclose(ndc * np.array(cam.resolution), raster, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(ndc[0], [0.5, 0.5], atol=1e-6)
    # two half tiles assemble into the frame, bit for bit the one-tile render, half and piz kept
    tiles = []
    for i in range(2):
        t = tmp_path / f"tile.{i}.exr"
        evaluate_tile(stage, 1, str(base / "cloud"), i, (2, 1), str(t), **kw)
        tiles.append(str(t))
    frame = tmp_path / "frame.exr"
    assemble(tiles, str(frame), time_metadata=False)
    fspec, fpixels = _oiio(frame)
    assert list(fspec.channelnames) == names and [str(f) for f in fspec.channelformats] == formats
    assert fspec.getattribute("compression") == "piz"
    assert np.array_equal(fpixels, pixels)
    assert np.array_equal(np.array(fspec.getattribute("worldtondc")), np.array(spec.getattribute("worldtondc")))
    # float tiles, the default: float, zip, and the matrices too
    plain = tmp_path / "plain.exr"
    evaluate_tile(stage, 1, str(base / "cloud"), 0, (1, 1), str(plain), camera="/World/Camera",
                  resolution=(32, 24), time_metadata=False)
    pspec, ppixels = _oiio(plain)
    assert set(str(f) for f in pspec.channelformats) <= {"float"} and pspec.getattribute("compression") == "zip"
    assert pspec.getattribute("worldtocamera") is not None
    np.testing.assert_allclose(ppixels[..., :4], pixels[..., :4], rtol=1e-3, atol=1e-3)  # half rounds
    # mixed tiles are refused, naming them
    from pointsss.evaluate.assemble import AssembleError

    other = tmp_path / "other.1.exr"
    evaluate_tile(stage, 1, str(base / "cloud"), 1, (2, 1), str(other), camera="/World/Camera",
                  resolution=(32, 24), time_metadata=False)
    with pytest.raises(AssembleError, match="half"):
        assemble([tiles[0], str(other)], str(tmp_path / "mixed.exr"))


def test_exr_options_on_the_commands(baked, tmp_path, capsys):
    from pointsss.evaluate.exr import read_exr

    base, stage = baked
    t = tmp_path / "t.exr"
    assert cli_main(["evaluate", stage, "--frame", "1", "--cloud", str(base / "cloud"), "--tile", "0",
                     "--out", str(t), "--camera", "/World/Camera", "--resolution", "32x24", "--half",
                     "--compression", "dwaa"]) == 0
    img = read_exr(t)
    assert img.half and img.compression == "dwaa" and set(img.matrices) == {"worldToCamera", "worldToNDC"}
    f = tmp_path / "f.exr"
    assert cli_main(["assemble", str(t), "--out", str(f), "--compression", "none"]) == 0
    frame = read_exr(f)
    assert frame.half and frame.compression == "none"
    for name in ("R", "sss_irradiance.G"):
        assert np.array_equal(frame.channels[name], img.channels[name])
    capsys.readouterr()
    assert cli_main(["evaluate", stage, "--frame", "1", "--cloud", "c", "--tile", "0", "--out", "x.exr",
                     "--compression", "lzw"]) == 2
    assert "invalid choice: 'lzw'" in capsys.readouterr().err


def test_submit_warns_of_options_the_farm_has_no_place_for(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    stage = _shot(tmp_path / "sh010.usda")
    assert cli_main(["submit", stage, "--frames", "1", "--farm", "opencue", "--tiles", "1x1", "--out",
                     str(tmp_path / "o"), "--frames-per-task", "3", "--os-family", "linux", *SETTINGS]) == 0
    err = capsys.readouterr().err
    assert "warning: --os-family, --frames-per-task do not apply to --farm opencue: ignored" in err
    assert cli_main(["submit", stage, "--frames", "1", "--farm", "openjd", "--tiles", "1x1", "--out",
                     str(tmp_path / "p"), "--tags", "sss", *SETTINGS]) == 0
    assert "warning: --tags does not apply to --farm openjd" in capsys.readouterr().err


def test_a_cancelled_task_exits_143_and_leaves_nothing_half_written(tmp_path):
    """OpenJD's NOTIFY_THEN_TERMINATE sends SIGTERM first: the task stops, removes what it was writing
    and exits 143 with one line."""
    import signal
    import time

    stage = make_plane_stage(tmp_path / "sh.usda", size=4.0, resolution=50)
    out = tmp_path / "out"
    argv = [sys.executable, "-m", "pointsss.farm.task", "bake", "--stage", stage, "--frame", "1", "--tiles", "1x1",
            "--out-dir", str(out), "--settings", json.dumps({"spacing": 0.002})]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert "starting on" in proc.stdout.readline()
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert "terminated by SIGTERM (cancelled)" in err and "Traceback" not in err
    clouds = out / "clouds"
    assert not (clouds / "0001").exists()
    assert not [p for p in clouds.rglob("*") if p.name.startswith(".pointsss-tmp")] if clouds.exists() else True


def test_memory_mib_given_is_asked_for_and_local_only_options_are_refused_with_services(tmp_path, capsys):
    stage = _shot(tmp_path / "sh010.usda")
    assert cli_main(["submit", stage, "--frames", "1", "--farm", "openjd", "--tiles", "1x1", "--out",
                     str(tmp_path / "o"), "--memory-mib", "2048", *SETTINGS]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("memory per task: ")]
    assert len(lines) == 1 and lines[0].endswith("asking for 2048 MiB (--memory-mib)")
    tpl = yaml.safe_load((tmp_path / "o" / "template.yaml").read_text())
    assert tpl["steps"][0]["hostRequirements"]["amounts"] == [{"name": "amount.worker.memory", "min": 2048}]
    code = cli_main(["render", stage, "--frames", "1", "--out", str(tmp_path / "r"), "--bake-service", "h:1",
                     "--workers", "h:2", "--half", "--frame-pattern", "a.$F4.exr", *SETTINGS])
    assert code == 2
    assert "--half, --frame-pattern work for renders on this machine" in capsys.readouterr().err
