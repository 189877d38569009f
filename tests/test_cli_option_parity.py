"""Every scene, bake, shading and service option is defined once (pointsss.cli.options) and means the same in
bake, evaluate, render, submit and study; render and farm tasks pass them on to the bake and the tiles."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from pointsss.cli.main import build_parser, main
from pointsss.services.local import spawn
from scenes import make_variant_shot

CAM = ["--camera", "/World/Camera", "--resolution", "32x24"]
TOKEN = "option-parity-token"

SCENE = ("bake", "render", "submit", "study")
CAMERA = ("bake", "evaluate", "render", "submit", "study")
DENSITY = ("bake", "render", "submit")
SHADING = ("evaluate", "render", "submit")
#: option -> the commands that share its one definition
SHARED = {
    "--variant": SCENE, "--purpose": SCENE, "--subdiv-level": SCENE,
    "--camera": CAMERA, "--resolution": CAMERA,
    "--spacing": DENSITY, "--samples-per-mfp": DENSITY, "--seed": DENSITY,
    "--light-samples": SCENE, "--no-cull": SCENE, "--no-camera-cap": SCENE, "--strict-geometry": SCENE,
    "--spp": SHADING + ("study",), "--disk": SHADING, "--no-disk": SHADING, "--disk-scale": SHADING, "--k": SHADING,
    "--max-solid-angle": SHADING, "--edge-samples": SHADING,
    "--half": SHADING + ("assemble",), "--compression": SHADING + ("assemble",),
    "--token-file": ("render",), "--tls-ca": ("render",),
}


def _parsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))  # noqa: SLF001
    return dict(sub.choices)


def _action(parser: argparse.ArgumentParser, flag: str) -> argparse.Action:
    return next(a for a in parser._actions if flag in a.option_strings)  # noqa: SLF001


def _signature(action: argparse.Action) -> tuple:
    kind = action.type
    type_key = repr(kind) if kind is not None and type(kind).__module__.startswith("pointsss") else kind
    return (type(action).__name__, tuple(action.option_strings), action.dest, action.default, type_key,
            action.help, action.metavar, action.nargs, action.const,
            tuple(action.choices) if action.choices is not None else None)


@pytest.mark.parametrize("flag, commands", sorted(SHARED.items()))
def test_each_shared_option_has_one_definition(flag, commands):
    parsers = _parsers()
    signatures = {command: _signature(_action(parsers[command], flag)) for command in commands}
    first = signatures[commands[0]]
    for command, signature in signatures.items():
        assert signature == first, f"{flag}: {command} differs from {commands[0]}"
    assert _action(parsers[commands[0]], flag).help, f"{flag} has no help"


def test_spacing_and_samples_per_mfp_exclude_each_other_everywhere(capsys):
    parsers = _parsers()
    for command in DENSITY:
        with pytest.raises(SystemExit) as stop:
            parsers[command].parse_args(["x.usda", "--spacing", "0.1", "--samples-per-mfp", "2"])
        assert stop.value.code == 2
        assert "not allowed with argument" in capsys.readouterr().err


# --------------------------------------------------------------------------- render --variant

def _rgba(path: Path) -> np.ndarray:
    return oiio.ImageBuf(str(path)).get_pixels(oiio.FLOAT)[..., :4]


@pytest.fixture(scope="module")
def variant_shot(tmp_path_factory) -> tuple[Path, Path]:
    """A shot that selects the 1-unit "small" plane; --variant size=big makes it the 4-unit one."""
    root = tmp_path_factory.mktemp("parity")
    return root, Path(make_variant_shot(root / "shot", selection="small"))


@pytest.fixture(scope="module")
def reference_tile(variant_shot) -> Path:
    """bake --variant size=big, then evaluate the one tile."""
    root, shot = variant_shot
    cloud, tile = root / "ref" / "cloud", root / "ref" / "tile.exr"
    assert main(["bake", str(shot), "--frame", "1", "--out", str(cloud), "--spacing", "0.1", "--variant", "size=big",
                 "--quiet", *CAM]) == 0
    assert main(["evaluate", str(shot), "--frame", "1", "--cloud", str(cloud), "--tile", "0", "--tiles", "1x1",
                 "--out", str(tile), "--no-time-metadata", *CAM]) == 0
    return tile


def test_render_variant_equals_bake_variant_then_evaluate(variant_shot, reference_tile, capsys):
    root, shot = variant_shot
    out = root / "render-big"
    assert main(["render", str(shot), "--frames", "1", "--tiles", "1x1", "--jobs", "1", "--out", str(out),
                 "--spacing", "0.1", "--variant", "size=big", "--no-time-metadata", *CAM]) == 0, capsys.readouterr().err
    frame = _rgba(out / "shot.0001.exr")
    np.testing.assert_array_equal(frame, _rgba(reference_tile))
    stats = json.loads((out / "stats" / "0001" / "bake.stats.json").read_text())
    assert stats["settings"]["variants"] == {"size": "big"}
    # without the override the authored small plane is rendered: far fewer covered pixels
    small = root / "render-small"
    assert main(["render", str(shot), "--frames", "1", "--tiles", "1x1", "--jobs", "1", "--out", str(small),
                 "--spacing", "0.1", "--no-time-metadata", *CAM]) == 0
    covered_big = int((frame[..., 3] > 0).sum())
    covered_small = int((_rgba(small / "shot.0001.exr")[..., 3] > 0).sum())
    assert covered_big > 4 * covered_small > 0


def test_render_passes_the_bake_flags_and_scene_options_to_the_bake(variant_shot, capsys):
    root, shot = variant_shot
    out = root / "render-flags"
    assert main(["render", str(shot), "--frames", "1", "--tiles", "1x1", "--jobs", "1", "--out", str(out),
                 "--spacing", "0.2", "--purpose", "default", "--purpose", "render", "--subdiv-level", "1",
                 "--light-samples", "4", "--no-camera-cap", "--strict-geometry", "--edge-samples", "0",
                 *CAM]) == 0, capsys.readouterr().err
    bake = json.loads((out / "stats" / "0001" / "bake.stats.json").read_text())["settings"]
    assert (bake["purposes"], bake["subdiv_level"], bake["light_samples"]) == (["default", "render"], 1, 4)
    assert bake["camera_cap"] is False and bake["strict_geometry"] is True
    frame = json.loads((out / "stats" / "0001" / "frame.stats.json").read_text())["settings"]
    assert frame["edge_samples"] == 0


# --------------------------------------------------------------------------- submit -> job -> task

def test_submit_writes_the_scene_options_and_a_bake_task_honours_them(variant_shot, capsys):
    root, shot = variant_shot
    out, job = root / "farm-out", root / "farm-job"
    assert main(["submit", str(shot), "--frames", "1", "--tiles", "1x1", "--farm", "openjd", "--out", str(out),
                 "--job-dir", str(job), "--spacing", "0.1", "--variant", "size=big", "--purpose", "default",
                 "--purpose", "render", "--subdiv-level", "2", "--edge-samples", "0", "--no-camera-cap",
                 *CAM]) == 0, capsys.readouterr().err
    settings = json.loads(json.loads((job / "params.json").read_text())["Settings"])
    assert settings["variants"] == {"size": "big"} and settings["purposes"] == ["default", "render"]
    assert settings["subdiv_level"] == 2 and settings["edge_samples"] == 0 and settings["camera_cap"] is False
    assert "strict_geometry" not in settings and "cull" not in settings  # flags go only when given

    task = [sys.executable, "-m", "pointsss.farm.task"]
    common = ["--stage", str(shot), "--frame", "1", "--tiles", "1x1", "--out-dir", str(out),
              "--settings", json.dumps(settings)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    baked = subprocess.run([*task, "bake", *common], capture_output=True, text=True, env=env, timeout=300)
    assert baked.returncode == 0, baked.stderr
    stats = json.loads((out / "stats" / "0001" / "bake.stats.json").read_text())
    assert stats["settings"]["variants"] == {"size": "big"}
    assert stats["settings"]["purposes"] == ["default", "render"] and stats["settings"]["subdiv_level"] == 2
    assert stats["settings"]["camera_cap"] is False
    # the 4-unit plane at spacing 0.1: well over the 1-unit plane's hundred samples
    assert stats["counts"]["samples"] > 1000
    evaluated = subprocess.run([*task, "evaluate", *common, "--tile", "0"], capture_output=True, text=True,
                               env=env, timeout=300)
    assert evaluated.returncode == 0, evaluated.stderr
    tile = json.loads((out / "stats" / "0001" / "tile.0.stats.json").read_text())
    assert tile["settings"]["edge_samples"] == 0
    assert (_rgba(out / "tiles" / "0001" / "tile.0.exr")[..., 3] > 0).sum() >= 64  # the small plane: 6 or so


@pytest.mark.parametrize("settings, words", [
    ({"variants": {"size": 3}}, "variants must map"),
    ({"variants": ["size=big"]}, "variants must map"),
    ({"purposes": "render"}, "purposes must be a list"),
    ({"purposes": ["render", "preview"]}, "'preview' is not one of"),
    ({"camera_cap": "no"}, "camera_cap must be true or false"),
])
def test_a_task_refuses_bad_scene_settings_in_one_line(variant_shot, settings, words, capsys):
    from pointsss.farm import task

    root, shot = variant_shot
    code = task.main(["bake", "--stage", str(shot), "--frame", "1", "--tiles", "1x1", "--out-dir",
                      str(root / "bad-task"), "--settings", json.dumps(settings)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and words in err, err
    assert not (root / "bad-task" / "clouds").exists()


def test_a_job_refuses_bad_scene_settings(variant_shot):
    from pointsss.errors import InputError
    from pointsss.farm import JobSpec

    root, shot = variant_shot
    with pytest.raises(InputError, match="purposes"):
        JobSpec(stage=str(shot), frames=[1], tiles=(1, 1), output_dir=root / "j", settings={"purposes": ["x"]})


# --------------------------------------------------------------------------- render through services

@pytest.fixture(scope="module")
def protected_services(variant_shot):
    root, _ = variant_shot
    servers = [spawn("bake", roots=[root], token=TOKEN), spawn("evaluate", roots=[root], token=TOKEN)]
    try:
        yield servers
    finally:
        for server in servers:
            server.stop()


def test_render_token_file_reaches_token_protected_services(variant_shot, protected_services, monkeypatch,
                                                            capsys):
    root, shot = variant_shot
    bake, worker = protected_services
    monkeypatch.delenv("POINTSSS_TOKEN", raising=False)
    token_file = root / "token.txt"
    token_file.write_text(TOKEN + "\n")
    argv = ["render", str(shot), "--frames", "1", "--tiles", "1x1", "--spacing", "0.1", "--variant", "size=big",
            "--no-time-metadata", "--bake-service", bake.address, "--workers", worker.address, *CAM]
    code = main([*argv, "--out", str(root / "remote-none")])
    err = capsys.readouterr().err.strip()
    assert code == 7 and "no token" in err and "--token-file" in err, err
    code = main([*argv, "--out", str(root / "remote"), "--token-file", str(token_file)])
    assert code == 0, capsys.readouterr().err
    # the variant reached the bake service: the same frame as the render on this machine
    local = root / "local-big"
    assert main(["render", str(shot), "--frames", "1", "--tiles", "1x1", "--jobs", "1", "--out", str(local),
                 "--spacing", "0.1", "--variant", "size=big", "--no-time-metadata", *CAM]) == 0
    assert (root / "remote" / "shot.0001.exr").read_bytes() == (local / "shot.0001.exr").read_bytes()


@pytest.mark.parametrize("extra, code, words", [
    (["--token-file", "{root}/no-such-token"], 4, "token file"),
    (["--token-file", "{root}/empty-token"], 2, "is empty"),
])
def test_a_bad_token_file_is_one_line_before_any_call(variant_shot, protected_services, extra, code, words, capsys):
    root, shot = variant_shot
    bake, worker = protected_services
    (root / "empty-token").write_text("")
    argv = ["render", str(shot), "--frames", "1", "--tiles", "1x1", "--out", str(root / "bad-token"),
            "--bake-service", bake.address, "--workers", worker.address, *CAM,
            *[e.format(root=root) for e in extra]]
    assert main(argv) == code
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err, err
    assert not (root / "bad-token").exists()


def test_service_options_without_services_are_refused(variant_shot, capsys):
    root, shot = variant_shot
    (root / "t.txt").write_text(TOKEN)
    for extra, names in ((["--token-file", str(root / "t.txt")], "--token-file"), (["--tls-ca", ""], "--tls-ca")):
        code = main(["render", str(shot), "--frames", "1", "--out", str(root / "no-services"), *CAM, *extra])
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1 and names in err and "--bake-service" in err, err
    assert not (root / "no-services").exists()
