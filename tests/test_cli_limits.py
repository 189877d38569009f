"""Every number a user gives has limits, and every command validates before it works.

Through the real CLI (``pointsss.cli.main.main``, and the installed module for
the read-only cases), the library entry points, the farm job and real gRPC
servers: a value out of range, a wrong camera or tiling, a shot with nothing to
bake, an output that is a file or cannot be written all fail with one line and
the right exit code, before any bake, process pool or job file.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import shutil
import stat
import subprocess
import sys
import time
from pathlib import Path

import grpc
import pytest

from pointsss import limits
from pointsss.cli.main import EXIT_INTERNAL, build_parser, main
from pointsss.errors import InputError, NotFoundError, OutputError, StageError
from scenes import add_camera, add_distant_light, add_plane, add_sss_material, make_plane_stage, make_stage

CAM = ["--camera", "/World/Camera"]
RES = ["--resolution", "160x120"]


@pytest.fixture(scope="module")
def shot(tmp_path_factory) -> Path:
    """An SSS plane with a camera at /World/Camera (no render settings: --camera and --resolution are given)."""
    d = tmp_path_factory.mktemp("shot")
    return Path(make_plane_stage(d / "plane.usda", size=4.0))


def run(capsys, *argv) -> tuple[int, str]:
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err.strip()
    return code, err


def one_line(err: str) -> str:
    assert err and len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


# --------------------------------------------------------------------------- reported numbers

@pytest.mark.parametrize("argv, names", [
    (["bake", "{shot}", "--frame", "1", "--out", "{tmp}/c", "--spacing", "1e-300"], ["--spacing", "1e-300", "1e-09"]),
    (["bake", "{shot}", "--frame", "1", "--out", "{tmp}/c", "--light-samples", str(2**31)],
     ["--light-samples", str(2**31), "4,096"]),
    (["bake", "{shot}", "--frame", "1", "--out", "{tmp}/c", "--light-samples", str(2**63)],
     ["--light-samples", str(2**63), "4,096"]),
    (["bake", "{shot}", "--frame", "nan", "--out", "{tmp}/c"], ["--frame", "nan", "not finite"]),
    (["bake", "{shot}", "--frame", "1", "--out", "{tmp}/c", "--subdiv-level", "40"], ["--subdiv-level", "40", "0 to 6"]),
    (["bake", "{shot}", "--frame", "1", "--out", "{tmp}/c", "--seed", "-1"], ["--seed", "-1"]),
    (["render", "{shot}", "--frames", "1", "--out", "{tmp}/r", "--jobs", str(2**63 - 1)],
     ["--jobs", str(2**63 - 1), "1 to 256"]),
    (["render", "{shot}", "--frames", "1", "--out", "{tmp}/r", "--tiles", "1000x1000"],
     ["--tiles", "1000x1000", "65,536"]),
    (["render", "{shot}", "--frames", "1-200000", "--out", "{tmp}/r"], ["--frames", "100000"]),
    (["render", "{shot}", "--frames", "2000000000", "--out", "{tmp}/r"], ["--frames", "2000000000", "1e+09"]),
    (["render", "{shot}", "--frames", "1", "--out", "{tmp}/r", "--spp", "0"], ["--spp", "0", "1 to 1,024"]),
    (["render", "{shot}", "--frames", "1", "--out", "{tmp}/r", "--resolution", "40000x10"],
     ["--resolution", "40000", "32,768"]),
    (["render", "{shot}", "--frames", "1", "--out", "{tmp}/r", "--max-solid-angle", "inf"], ["--max-solid-angle", "inf"]),
    (["evaluate", "{shot}", "--frame", "1", "--cloud", "{tmp}/c", "--tile", "0", "--out", "{tmp}/t.exr",
      "--edge-samples", "1e7"], ["--edge-samples", "1e7", "0 to 1,024"]),
    (["evaluate", "{shot}", "--frame", "1", "--cloud", "{tmp}/c", "--tile", "0", "--out", "{tmp}/t.exr",
      "--k", "100000"], ["--k", "100000"]),
    (["submit", "{shot}", "--frames", "1", "--farm", "openjd", "--out", "{tmp}/j", "--tiles", "65536x65536"],
     ["--tiles", "65536x65536", "4,294,967,296"]),
    (["submit", "{shot}", "--frames", "1", "--farm", "openjd", "--out", "{tmp}/j", "--tiles", f"{2**63 - 1}x1"],
     ["--tiles", str(2**63 - 1)]),
    (["submit", "{shot}", "--frames", "1", "--farm", "opencue", "--out", "{tmp}/j", "--priority", "99999999"],
     ["--priority", "99999999"]),
    (["serve", "bake", "--port", "70000"], ["--port", "70000", "65,535"]),
    (["serve", "bake", "--port", "0", "--max-request-mb", "1e9"], ["--max-request-mb", "1e9"]),
    (["serve", "evaluate", "--port", "0", "--cache-clouds", "0"], ["--cache-clouds", "0"]),
    (["study", "{shot}", "--frame", "1", "--out", "{tmp}/s", "--densities", "1,2"], ["--densities", "'1,2'"]),
    (["export-points", "{tmp}/c", "--out", "{tmp}/p.usda", "--max-points", "0"], ["--max-points", "0"]),
])
def test_a_number_out_of_range_exits_2_with_one_line(shot, tmp_path, capsys, argv, names):
    argv = [a.format(shot=shot, tmp=tmp_path) for a in argv]
    code, err = run(capsys, *argv, *(CAM if argv[0] in ("render", "submit", "evaluate") else []))
    assert code == InputError.exit_code, err
    line = one_line(err)
    assert line.startswith(f"pointsss {argv[0]}: error: argument ")
    for name in names:
        assert name in line, (name, line)
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing written, nothing created


# --------------------------------------------------------------------------- outputs

@pytest.mark.parametrize("command", ["bake", "render", "submit", "study", "evaluate"])
def test_out_that_is_a_file_exits_6(shot, tmp_path, capsys, command):
    blocker = tmp_path / "taken"
    blocker.write_text("keep me")
    target = blocker if command != "evaluate" else tmp_path  # evaluate writes a file: a folder is the clash
    argv = {"bake": ["bake", shot, "--frame", "1", "--out", target, "--quiet"],
            "render": ["render", shot, "--frames", "1", "--out", target, *CAM, *RES],
            "submit": ["submit", shot, "--frames", "1", "--farm", "openjd", "--out", target, *CAM, *RES],
            "study": ["study", shot, "--frame", "1", "--out", target],
            "evaluate": ["evaluate", shot, "--frame", "1", "--cloud", tmp_path / "c", "--tile", "0",
                         "--out", target, *CAM, *RES]}[command]
    code, err = run(capsys, *argv)
    assert code == OutputError.exit_code, err
    assert ("is a file, not a folder" if command != "evaluate" else "is a folder") in one_line(err)
    assert blocker.read_text() == "keep me"  # never replaced by a cloud or a job


def _unprivileged(argv: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    """Run the installed CLI as a user that file permissions apply to (root without DAC override)."""
    cmd = [sys.executable, "-m", "pointsss.cli", *map(str, argv)]
    if os.geteuid() == 0:
        cmd = ["capsh", "--drop=cap_dac_override,cap_dac_read_search", "--", "-c", shlex.join(cmd)]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, timeout=120)


needs_permissions = pytest.mark.skipif(os.geteuid() == 0 and shutil.which("capsh") is None,
                                       reason="running as root without capsh: file permissions do not apply")


@pytest.fixture()
def read_only(tmp_path):
    folder = tmp_path / "locked"
    folder.mkdir()
    folder.chmod(stat.S_IRUSR | stat.S_IXUSR | stat.S_IRGRP | stat.S_IXGRP | stat.S_IROTH | stat.S_IXOTH)
    yield folder
    folder.chmod(stat.S_IRWXU)


@needs_permissions
@pytest.mark.parametrize("command", ["bake", "render", "render-inside", "submit", "evaluate", "assemble"])
def test_read_only_output_folder_exits_6(shot, tmp_path, read_only, command):
    argv = {"bake": ["bake", shot, "--frame", "1", "--out", read_only / "cloud", "--quiet"],
            "render": ["render", shot, "--frames", "1", "--out", read_only, *CAM, *RES],
            "render-inside": ["render", shot, "--frames", "1", "--out", read_only / "new" / "dir", *CAM, *RES],
            "submit": ["submit", shot, "--frames", "1", "--farm", "openjd", "--out", read_only / "job", *CAM, *RES],
            "evaluate": ["evaluate", shot, "--frame", "1", "--cloud", tmp_path / "c", "--tile", "0",
                         "--out", read_only / "t.exr", *CAM, *RES],
            "assemble": ["assemble", tmp_path / "t.exr", "--out", read_only / "f.exr"]}[command]
    proc = _unprivileged(argv, tmp_path)
    assert proc.returncode == OutputError.exit_code, proc.stderr
    line = one_line(proc.stderr.strip())
    assert "cannot write" in line and "not writable" in line and str(read_only) in line
    assert list(read_only.iterdir()) == []


# --------------------------------------------------------------------------- validate first

def test_render_with_a_bad_camera_or_tiling_fails_before_the_bake(shot, tmp_path, capsys):
    # the bake this render would run first, for scale
    t0 = time.perf_counter()
    code, err = run(capsys, "bake", shot, "--frame", "1", "--out", tmp_path / "ref", "--spacing", "0.02", "--quiet")
    bake_s = time.perf_counter() - t0
    assert code == 0, err
    cases = {
        "camera": (["--camera", "/World/Nope", *RES], NotFoundError.exit_code, "camera /World/Nope does not exist"),
        "not a camera": (["--camera", "/World/Plane", *RES], StageError.exit_code, "not a UsdGeom.Camera"),
        "no resolution": (CAM, InputError.exit_code, "no resolution"),
        "tiling": ([*CAM, *RES, "--tiles", "200x100"], InputError.exit_code,
                   "tiles 200x100 do not fit the 160x120 image of /World/Camera"),
        "spp per tile": ([*CAM, "--resolution", "16384x8192", "--tiles", "1x1", "--spp", "4"], InputError.exit_code,
                         "shading points per tile"),
    }
    for name, (extra, want_code, want) in cases.items():
        out = tmp_path / name.replace(" ", "_")
        t0 = time.perf_counter()
        code, err = run(capsys, "render", shot, "--frames", "1-3", "--out", out, "--spacing", "0.02", *extra)
        fail_s = time.perf_counter() - t0
        assert code == want_code, (name, err)
        assert want in one_line(err), (name, err)
        assert not out.exists(), name  # no cloud, no tile, no folder: nothing ran
        assert fail_s < bake_s / 2, (name, fail_s, bake_s)


def test_library_render_checks_before_the_pool(shot, tmp_path):
    from pointsss.shot.render import render

    with pytest.raises(InputError, match="do not fit the 160x120 image"):
        render(shot, "1", tmp_path / "o", tiles=(161, 1), camera="/World/Camera", resolution=(160, 120))
    with pytest.raises(InputError, match=r"jobs .* is out of range"):
        render(shot, "1", tmp_path / "o", jobs=2**63 - 1, camera="/World/Camera", resolution=(160, 120))
    with pytest.raises(InputError, match="edge_samples 10000000 is out of range"):
        render(shot, "1", tmp_path / "o", edge_samples=10**7, camera="/World/Camera", resolution=(160, 120))
    assert not (tmp_path / "o").exists()


def test_library_bake_and_tile_refuse_before_allocating(shot, tmp_path):
    from pointsss.bake import bake
    from pointsss.evaluate.tile import evaluate_tile

    for kw, want in [({"light_samples": 2**63}, "light_samples"), ({"light_samples": 2**31}, "light_samples"),
                     ({"spacing": 1e-300}, "spacing"), ({"seed": 2**64}, "seed"), ({"chunk_size": 1}, "chunk_size"),
                     ({"camera": "/World/Nope"}, "/World/Nope")]:
        with pytest.raises((InputError, NotFoundError), match=want):
            bake(shot, 1, tmp_path / "c", **kw)
    assert not (tmp_path / "c").exists()
    with pytest.raises(InputError, match="edge_samples 10000000 is out of range"):
        evaluate_tile(shot, 1, tmp_path / "nope", 0, (1, 1), tmp_path / "t.exr", edge_samples=10**7)
    with pytest.raises(InputError, match="light_samples"):
        evaluate_tile(shot, 1, tmp_path / "nope", 0, (1, 1), tmp_path / "t.exr", light_samples=2**31)
    assert not (tmp_path / "t.exr").exists()


def test_bake_with_a_file_as_out_keeps_the_file(shot, tmp_path):
    from pointsss.bake import bake

    f = tmp_path / "cloud"
    f.write_text("not a cloud")
    with pytest.raises(OutputError, match="is a file, not a folder"):
        bake(shot, 1, f, spacing=0.1)
    assert f.read_text() == "not a cloud"


# --------------------------------------------------------------------------- submit

def _no_sss_stage(path: Path) -> Path:
    stage = make_stage(path)
    plain = add_sss_material(stage, "/World/Looks/Plain", "plain")
    add_plane(stage, "/World/Plane", 4.0, 1, material=plain)
    add_distant_light(stage, "/World/Sun")
    add_camera(stage, "/World/Camera")
    stage.GetRootLayer().Save()
    return path


def test_submit_checks_the_shot_before_writing_a_job(shot, tmp_path, capsys):
    job = tmp_path / "job"
    flat = _no_sss_stage(tmp_path / "flat.usda")
    no_cam = Path(make_plane_stage(tmp_path / "nocam.usda", size=4.0, camera=False))
    cases = [
        ([flat, *CAM, *RES], StageError.exit_code, "has no mesh with a subsurface material"),
        ([no_cam, *RES], InputError.exit_code, "no camera"),
        ([no_cam, "--camera", "/World/Camera", *RES], NotFoundError.exit_code, "camera /World/Camera does not exist"),
        ([shot, *CAM], InputError.exit_code, "no resolution"),
        ([shot, *CAM, *RES, "--tiles", "161x1"], InputError.exit_code, "do not fit the 160x120 image"),
        ([shot, *CAM, "--resolution", "16384x8192", "--tiles", "1x1", "--spp", "4"], InputError.exit_code,
         "shading points per tile"),
    ]
    for farm in ("openjd", "opencue"):
        for extra, want_code, want in cases:
            stage, rest = extra[0], extra[1:]
            code, err = run(capsys, "submit", stage, "--frames", "1-3", "--farm", farm, "--out", job, *rest)
            assert code == want_code, (farm, extra, err)
            assert want in one_line(err), (farm, extra, err)
            assert not job.exists(), (farm, extra)
    # the same shot, right: the job is written
    code, err = run(capsys, "submit", shot, "--frames", "1-3", "--farm", "openjd", "--out", job, *CAM, *RES,
                    "--tiles", "4x2")
    assert code == 0, err
    assert (job / "template.yaml").is_file()


def test_jobspec_refuses_out_of_range_numbers(shot, tmp_path):
    from pointsss.farm import JobSpec

    base = dict(stage=shot, frames=[1], output_dir=tmp_path / "o")
    with pytest.raises(InputError, match="columns 9223372036854775807 is out of range"):
        JobSpec(tiles=(2**63 - 1, 1), **base)
    with pytest.raises(InputError, match="more than a frame may have"):
        JobSpec(tiles=(65536, 65536), **base)
    with pytest.raises(InputError, match="priority"):
        JobSpec(tiles=(1, 1), priority=10**9, **base)
    with pytest.raises(InputError, match="spp 0 is out of range"):
        JobSpec(tiles=(1, 1), settings={"spp": 0}, **base)
    with pytest.raises(InputError, match="frame"):
        JobSpec(tiles=(1, 1), **{**base, "frames": [10**12]})


def test_farm_task_refuses_bad_numbers(tmp_path, capsys):
    from pointsss.farm import task

    common = ["--stage", str(tmp_path / "s.usda"), "--out-dir", str(tmp_path / "o")]
    assert task.main(["bake", "--frame", "1", "--tiles", "65536x65536", *common]) == 2
    assert "more than a frame may have" in capsys.readouterr().err
    assert task.main(["bake", "--frame", "1", "--tiles", "1x1", *common,
                      "--settings", json.dumps({"light_samples": 2**31})]) == 2
    assert "--settings light_samples 2147483648 is out of range" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


# --------------------------------------------------------------------------- services

def test_services_refuse_bad_settings_before_allocating(shot, tmp_path):
    from pointsss.services._rpc import bake_pb2, bake_pb2_grpc, common_pb2, evaluate_pb2, evaluate_pb2_grpc
    from pointsss.services.healthcheck import check
    from pointsss.services.local import spawn

    root = shot.parent
    with spawn("bake", roots=[root]) as baker, grpc.insecure_channel(baker.address) as channel:
        stub = bake_pb2_grpc.BakeServiceStub(channel)
        for settings, frame, want in [({"light_samples": 2**31}, 1.0, "light_samples 2147483648 is out of range"),
                                      ({"light_samples": 2**63}, 1.0, "light_samples"),
                                      ({"subdiv_level": 99}, 1.0, "subdiv_level 99"),
                                      ({"resolution": "99999x1"}, 1.0, "width 99999"),
                                      ({}, 1e300, "frame 1e+300 is out of range")]:
            request = bake_pb2.BakeRequest(stage_uri=str(shot), frame=frame, cloud_uri=str(root / "svc_cloud"),
                                           settings_json=json.dumps(settings))
            with pytest.raises(grpc.RpcError) as info:
                list(stub.Bake(request, timeout=60))
            assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT, info.value.details()
            assert want in info.value.details()
        assert check(baker.address, timeout_s=5.0)  # still serving: nothing was allocated
        assert baker.process.poll() is None
    assert not (root / "svc_cloud").exists()

    with spawn("evaluate", roots=[root]) as worker, grpc.insecure_channel(worker.address) as channel:
        stub = evaluate_pb2_grpc.EvaluateServiceStub(channel)
        for settings, tiles, index, want in [({"edge_samples": 10**7}, (1, 1), 0, "edge_samples 10000000"),
                                             ({"light_samples": 2**31}, (1, 1), 0, "light_samples"),
                                             ({}, (65536, 65536), 0, "more than a frame may have"),
                                             ({}, (1, 1), 2**31 - 1, "tile_index")]:
            request = evaluate_pb2.EvaluateTileRequest(
                stage_uri=str(shot), frame=1.0, cloud_uri=str(root / "nope"), tile_index=index,
                tiles=common_pb2.Tiles(columns=tiles[0], rows=tiles[1]), out_uri=str(root / "svc_tile.exr"),
                settings_json=json.dumps(settings))
            with pytest.raises(grpc.RpcError) as info:
                stub.EvaluateTile(request, timeout=60)
            assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT, info.value.details()
            assert want in info.value.details()
        assert worker.process.poll() is None
    assert not (root / "svc_tile.exr").exists()


# --------------------------------------------------------------------------- every option has a limit

#: Options that take text, not numbers: (command, dest). A new option must be added here or get a limit.
TEXT_OPTIONS = {
    ("render", "stage"), ("render", "out"), ("render", "camera"), ("render", "bake_service"), ("render", "workers"),
    ("bake", "stage"), ("bake", "out"), ("bake", "camera"), ("bake", "variant"),
    ("evaluate", "stage"), ("evaluate", "cloud"), ("evaluate", "out"), ("evaluate", "camera"),
    ("assemble", "tiles"), ("assemble", "out"),
    ("submit", "stage"), ("submit", "out"), ("submit", "show"), ("submit", "shot"),
    ("submit", "python"), ("submit", "camera"), ("submit", "output_dir_alias"), ("submit", "job_dir"),
    ("submit", "frame_pattern"), ("submit", "tags"), ("submit", "service"), ("submit", "facility"), ("submit", "user"),
    ("render", "frame_pattern"), ("render", "shot"), ("task", "frame_pattern"), ("task", "shot"),
    ("serve", "host"), ("serve", "token_file"), ("serve", "tls_cert"), ("serve", "tls_key"), ("serve", "root"),
    ("report", "dir"), ("report", "output"),
    ("study", "stage"), ("study", "out"), ("study", "camera"), ("study", "variant"),
    ("render", "variant"), ("submit", "variant"), ("render", "token_file"), ("render", "tls_ca"),
    ("inspect", "cloud"),
    ("export-points", "cloud"), ("export-points", "out"),
    ("task", "stage"), ("task", "out_dir"), ("task", "settings"), ("task", "resume"), ("task", "report"),
}

_FLAGS = (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse._HelpAction, argparse._VersionAction,
          argparse.BooleanOptionalAction, argparse._StoreConstAction)


def _commands() -> dict[str, argparse.ArgumentParser]:
    from pointsss.farm import task

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {**dict(sub.choices), "task": task.build_parser()}


def _value_actions(parser: argparse.ArgumentParser):
    for action in parser._actions:
        if isinstance(action, _FLAGS) or action.nargs == 0:
            continue
        if action.choices is not None and not isinstance(action.type, limits.ArgType):
            continue
        yield action


def _good(action: argparse.Action) -> str:
    """A valid text for a required argument."""
    t = action.type
    if isinstance(t, limits.ArgType):
        return {"tiles": "1x1", "resolution": "16x12", "frames": "1"}.get(t.__name__, "1")
    if action.choices is not None:
        return sorted(action.choices)[0]
    return "x"


def _bad_values(t: limits.ArgType) -> list[str]:
    name = t.__name__
    if name == "tiles":
        return ["0x1", "65537x1", "256x257", "2x"]
    if name == "resolution":
        return ["0x1", "32769x1", "16384x16384", "wide"]
    if name == "frames":
        return ["1-200000", "2000000000", "5-1"]
    lim = t.limits[0]
    if isinstance(t, limits._NumberList):
        return [f"1,{lim.hi * 2:g}", ",".join(["1"] * 65)]
    if lim.kind is int:
        return [str(int(lim.lo) - 1), str(int(lim.hi) + 1), "1.5", "nan", "x"]
    below = lim.lo if lim.lo_open else lim.lo - 1
    return [repr(float(below)), repr(float(lim.hi) * 2), "nan", "inf", "x"]


def test_every_numeric_option_has_a_limit_and_refuses_out_of_range():
    checked = 0
    for command, parser in _commands().items():
        for action in _value_actions(parser):
            key = (command, action.dest)
            if not isinstance(action.type, limits.ArgType):
                assert action.type not in (int, float), f"{command} {action.option_strings}: use pointsss.limits"
                assert key in TEXT_OPTIONS, (f"{command} {action.option_strings or action.dest} takes a value with no "
                                             "limit: give it a type from pointsss.limits, or list it as text")
                continue
            checked += 1
            for lim in action.type.limits:
                assert limits.LIMITS[lim.name] is lim and lim.lo <= lim.hi and lim.what
            if isinstance(action.default, str):
                action.type(action.default)
            elif action.default is not None:
                action.type(str(action.default))  # the default is inside the limits too
            required = [a for a in parser._actions if (a.required or not a.option_strings) and a is not action
                        and not isinstance(a, _FLAGS) and a.nargs != 0]
            base: list[str] = []
            for a in required:
                base += ([a.option_strings[0]] if a.option_strings else []) + [_good(a)]
            flag = action.option_strings[0] if action.option_strings else None
            for bad in _bad_values(action.type):
                argv = base + ([flag, bad] if flag else [bad])
                with pytest.raises(SystemExit) as stop:
                    parser.parse_args(argv)
                assert stop.value.code == 2, (command, argv)
    assert checked >= 40


def test_usage_errors_are_one_line(capsys):
    code, err = run(capsys, "render", "x.usda", "--frames", "1", "--out", "o", "--spp", "0")
    assert code == 2
    assert one_line(err) == ("pointsss render: error: argument --spp: 0 is out of range (camera samples per pixel: "
                             "an integer from 1 to 1,024); see pointsss render --help")


def test_every_limit_names_itself_and_its_range():
    for name, lim in limits.LIMITS.items():
        assert lim.name == name and lim.kind in (int, float) and lim.lo <= lim.hi
        assert math.isfinite(lim.lo) and math.isfinite(lim.hi)
        with pytest.raises(InputError) as info:
            lim.check(lim.hi * 2 + 1, lim.flag)
        msg = str(info.value)
        assert msg.startswith(lim.flag) and lim.allowed() in msg and lim.what in msg
        assert lim.check(lim.hi) == lim.hi
        if not lim.lo_open:
            assert lim.check(lim.lo) == lim.lo
    assert EXIT_INTERNAL == 70
