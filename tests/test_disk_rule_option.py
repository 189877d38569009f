"""The disk radius rule (``disk_rule``: "channel" or "scale", Integrator(alpha_rule=...)) on every path that
sets a tile's integrator: evaluate_tile, `pointsss evaluate`, `pointsss render`, the farm's tile settings and
job templates, the evaluate service and the study. Each takes it, refuses a bad value with one clear line,
and the rule asked for is the one used (the pixels follow it and the record names it)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pointsss.cli.main import main as cli_main
from pointsss.errors import InputError
from pointsss.evaluate import evaluate_tile
from pointsss.evaluate.exr import read_exr
from pointsss.integrator import ALPHA_RULES, DEFAULT_ALPHA_RULE
from pointsss.limits import DISK_RULES, check_settings
from scenes import CHANNEL_RADII_MATERIAL, make_plane_stage, plane_points

RES = (24, 16)
CAM = "/World/Camera"
TOKEN = "disk-rule-token"


@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    from pointsss.bake import bake

    root = tmp_path_factory.mktemp("disk-rule")
    stage = make_plane_stage(root / "shot.usda", size=4.0, material_kwargs=CHANNEL_RADII_MATERIAL,
                             light_direction=(0.3, 0.0, -1.0))
    bake(stage, 1, str(root / "cloud"), spacing=0.1, camera=CAM, resolution=RES)
    tiles = {}
    for rule in DISK_RULES:
        out = root / f"lib_{rule}.exr"
        rec = evaluate_tile(stage, 1, root / "cloud", 0, (1, 1), out, disk_rule=rule, camera=CAM, resolution=RES,
                            time_metadata=False)
        tiles[rule] = (read_exr(out).channels, rec)
    return root, stage, tiles


def _same_pixels(a: dict, b: dict) -> bool:
    return all(np.array_equal(a[k], b[k]) for k in ("R", "G", "B", "sss_alpha.Y", "sss_local.B"))


def test_the_rules_are_the_integrators():
    assert sorted(DISK_RULES) == sorted(ALPHA_RULES)
    assert DEFAULT_ALPHA_RULE in DISK_RULES


def test_evaluate_tile_uses_the_rule_and_records_it(baked, tmp_path):
    root, stage, tiles = baked
    channel, scale = tiles["channel"], tiles["scale"]
    assert channel[1]["settings"]["disk_rule"] == "channel"
    assert scale[1]["settings"]["disk_rule"] == "scale"
    assert not _same_pixels(channel[0], scale[0])
    # one radius for every channel against one per channel: the blue channel's (shortest mfp) local term moves
    lit = channel[0]["A"] > 0
    assert np.mean(channel[0]["sss_local.B"][lit] != scale[0]["sss_local.B"][lit]) > 0.25
    # no rule given: the integrator's default, and the default's pixels
    rec = evaluate_tile(stage, 1, root / "cloud", 0, (1, 1), tmp_path / "d.exr", camera=CAM, resolution=RES,
                        time_metadata=False)
    assert rec["settings"]["disk_rule"] == DEFAULT_ALPHA_RULE
    assert _same_pixels(read_exr(tmp_path / "d.exr").channels, tiles[DEFAULT_ALPHA_RULE][0])


@pytest.mark.parametrize("bad", ["wide", "", 3, None.__class__.__name__])
def test_evaluate_tile_refuses_a_bad_rule(baked, tmp_path, bad):
    root, stage, _ = baked
    with pytest.raises(InputError, match="disk rule .* is not one of channel, scale"):
        evaluate_tile(stage, 1, root / "cloud", 0, (1, 1), tmp_path / "x.exr", disk_rule=bad, camera=CAM,
                      resolution=RES)
    assert not (tmp_path / "x.exr").exists()


def test_check_settings_refuses_a_bad_rule():
    assert check_settings({"disk_rule": "scale"})["disk_rule"] == "scale"
    with pytest.raises(InputError, match="job setting disk_rule 'per-channel' is not one of channel, scale"):
        check_settings({"disk_rule": "per-channel"}, "job setting")


def test_cli_evaluate_takes_the_rule(baked, tmp_path, capsys):
    root, stage, tiles = baked
    out = tmp_path / "cli.exr"
    code = cli_main(["evaluate", stage, "--frame", "1", "--cloud", str(root / "cloud"), "--tile", "0", "--tiles",
                     "1x1", "--out", str(out), "--camera", CAM, "--resolution", f"{RES[0]}x{RES[1]}",
                     "--disk-rule", "scale", "--no-time-metadata"])
    assert code == 0
    rec = json.loads(out.with_name("cli.stats.json").read_text())
    assert rec["settings"]["disk_rule"] == "scale"
    assert _same_pixels(read_exr(out).channels, tiles["scale"][0])


@pytest.mark.parametrize("command", ["evaluate", "render", "submit", "study"])
def test_cli_refuses_a_bad_rule_with_exit_2(baked, tmp_path, capsys, command):
    _, stage, _ = baked
    args = {"evaluate": ["--frame", "1", "--cloud", "c", "--tile", "0", "--tiles", "1x1", "--out", "t.exr"],
            "render": ["--frames", "1", "--out", str(tmp_path / "r")],
            "submit": ["--frames", "1", "--out", str(tmp_path / "s")],
            "study": ["--frame", "1", "--out", str(tmp_path / "st")]}[command]
    try:
        code = cli_main([command, stage, *args, "--disk-rule", "wide"])
    except SystemExit as stop:
        code = stop.code
    assert code == 2
    err = capsys.readouterr().err
    assert "--disk-rule" in err and "invalid choice: 'wide'" in err and "channel" in err and "scale" in err
    assert not (tmp_path / "r").exists() and not (tmp_path / "s").exists()


def test_cli_render_takes_the_rule(baked, tmp_path):
    root, stage, tiles = baked
    out = tmp_path / "render"
    code = cli_main(["render", stage, "--frames", "1", "--out", str(out), "--tiles", "1x1", "--camera", CAM,
                     "--resolution", f"{RES[0]}x{RES[1]}", "--spacing", "0.1", "--disk-rule", "scale",
                     "--jobs", "1"])
    assert code == 0
    recs = [json.loads(p.read_text()) for p in out.rglob("*.json") if '"kind": "tile"' in p.read_text()
            or json.loads(p.read_text()).get("kind") == "tile"]
    assert recs and all(r["settings"]["disk_rule"] == "scale" for r in recs)
    frame = next(out.glob("*.exr"))
    # the same cloud (same stage, frame, spacing and seed): the frame is the library's "scale" tile
    assert _same_pixels(read_exr(frame).channels, tiles["scale"][0])


def test_farm_job_carries_the_rule_and_its_task_uses_it(baked, tmp_path):
    from pointsss.farm import JobSpec
    from pointsss.farm import task as farm_task
    from pointsss.farm.job import TILE_SETTINGS

    _, stage, tiles = baked
    assert "disk_rule" in TILE_SETTINGS
    common = dict(stage=stage, frames=[1], tiles=(1, 1), output_dir=tmp_path / "farm", show="test")
    with pytest.raises(InputError, match="disk_rule 'wide' is not one of channel, scale"):
        JobSpec(settings={"disk_rule": "wide"}, **common)
    spec = JobSpec(settings={"disk_rule": "scale", "spacing": 0.1, "camera": CAM,
                             "resolution": f"{RES[0]}x{RES[1]}"}, **common)
    assert json.loads(spec.settings_json)["disk_rule"] == "scale"
    from pointsss.farm.openjd import template

    params = {p["name"]: p for p in template(spec, tmp_path / "jobs")["parameterDefinitions"]}
    assert json.loads(params["Settings"]["default"])["disk_rule"] == "scale"
    settings = spec.settings_json
    args = ["--stage", stage, "--frame", "1", "--tiles", "1x1", "--out-dir", str(tmp_path / "farm"),
            "--settings", settings]
    assert farm_task.main(["bake", *args]) == 0
    assert farm_task.main(["evaluate", *args, "--tile", "0"]) == 0
    tile = next((tmp_path / "farm").rglob("tile.0.exr"))
    stats = [json.loads(p.read_text()) for p in (tmp_path / "farm").rglob("*.json")
             if json.loads(p.read_text()).get("kind") == "tile"]
    assert stats and stats[0]["settings"]["disk_rule"] == "scale"
    assert _same_pixels(read_exr(tile).channels, tiles["scale"][0])
    bad = json.dumps({"disk_rule": "wide"})
    assert farm_task.main(["evaluate", *args[:-1], bad, "--tile", "0"]) == 2


def test_opencue_job_carries_the_rule(baked, tmp_path):
    from pointsss.farm import JobSpec
    from pointsss.farm.opencue import write_job

    _, stage, _ = baked
    spec = JobSpec(stage=stage, frames=[1], tiles=(1, 1), output_dir=tmp_path / "cue", show="test",
                   settings={"disk_rule": "scale"})
    paths = write_job(spec, tmp_path / "cue")
    text = "".join(Path(p).read_text() for p in paths.values() if Path(p).is_file())
    assert "disk_rule" in text and "scale" in text


@pytest.fixture(scope="module")
def worker(baked):
    from pointsss.services.local import spawn

    root, _, _ = baked
    server = spawn("evaluate", roots=[root], token=TOKEN)
    try:
        yield server
    finally:
        server.stop()


def test_evaluate_service_tile_takes_the_rule(baked, worker, tmp_path):
    from pointsss.services.client import EvaluateClient

    root, stage, tiles = baked
    out = root / "svc" / "tile.exr"
    with EvaluateClient(worker.address, token=TOKEN) as client:
        rec = client.evaluate_tile(stage, 1, root / "cloud", 0, (1, 1), out, disk_rule="scale", camera=CAM,
                                   resolution=RES, time_metadata=False)
        assert rec["settings"]["disk_rule"] == "scale"
        assert _same_pixels(read_exr(out).channels, tiles["scale"][0])
        with pytest.raises(InputError, match="disk_rule 'wide' is not one of channel, scale"):
            client.evaluate_tile(stage, 1, root / "cloud", 0, (1, 1), root / "svc" / "bad.exr", disk_rule="wide",
                                 camera=CAM, resolution=RES)
    assert not (root / "svc" / "bad.exr").exists()


def test_evaluate_service_points_take_the_rule(baked, worker):
    from pointsss import Integrator, profile_from_dict
    from pointsss.cloud.store import open_cloud
    from pointsss.services.client import EvaluateClient

    root, _, _ = baked
    store = open_cloud(str(root / "cloud"))
    cloud = store.load()
    group = store.manifest["groups"][0]
    pos, nrm, irr, grp = plane_points(200, group["id"], seed=3)
    got = {}
    with EvaluateClient(worker.address, token=TOKEN) as client:
        for rule in DISK_RULES:
            want = Integrator(cloud, profile_from_dict(group["profile"]), alpha_rule=rule).exitance_terms(
                pos, nrm, irr, grp)
            got[rule] = client.evaluate_points(root / "cloud", pos, nrm, irr, grp, disk_rule=rule, terms=True)
            assert np.array_equal(got[rule]["values"], want["exitance"])
            assert np.array_equal(got[rule]["alpha"], want["alpha"].astype(np.float32))
        with pytest.raises(InputError, match="disk_rule 'wide' is not one of channel, scale"):
            client.evaluate_points(root / "cloud", pos, nrm, irr, grp, disk_rule="wide")
    assert not np.array_equal(got["channel"]["alpha"], got["scale"]["alpha"])


def test_study_takes_the_rule(baked, tmp_path):
    from pointsss.shot.study import run_study

    _, stage, _ = baked
    with pytest.raises(InputError, match="--disk-rule 'wide' is not one of channel, scale"):
        run_study(stage, 1, tmp_path / "bad", disk_rule="wide")
    assert not (tmp_path / "bad").exists()
    out = tmp_path / "st"
    code = cli_main(["study", stage, "--frame", "1", "--out", str(out), "--spacing", "0.2", "--reference-density",
                     "1", "--densities", "1", "--camera", CAM, "--resolution", f"{RES[0]}x{RES[1]}",
                     "--disk-rule", "scale"])
    assert code == 0
    record = json.loads((out / "study.json").read_text())
    assert record["options"]["disk_rule"] == "scale"
    recs = [json.loads(p.read_text()) for p in (out / "frames").rglob("*.tile.json")]
    disk = [r for r in recs if r["settings"]["disk"]]
    assert disk and all(r["settings"]["disk_rule"] == "scale" for r in disk)


def test_one_definition_of_the_option_everywhere():
    import argparse

    from pointsss.cli.main import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))  # noqa: SLF001
    actions = [next(a for a in sub.choices[c]._actions if "--disk-rule" in a.option_strings)  # noqa: SLF001
               for c in ("evaluate", "render", "submit", "study")]
    assert {(a.dest, a.default, tuple(a.choices), a.help) for a in actions} == \
        {("disk_rule", None, DISK_RULES, actions[0].help)}
