"""The disk radius rule (``disk_rule``: "channel" or "scale", Integrator(alpha_rule=...)) on every path that
sets a tile's integrator: evaluate_tile, `pointsss evaluate`, `pointsss render`, the farm's tile settings and
job templates, the evaluate service and the study. Each takes it, refuses a bad value with one clear line,
and the rule asked for is the one used (the pixels follow it and the record names it)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from option_parity import (FARM_SETTINGS, cli_evaluate, cli_refusal, cli_render, cli_study, farm_job, farm_task_args,
                           farm_tile, library_tile, option_actions, points_case, same_pixels, service_tile,
                           shot_fixture, worker_fixture)
from pointsss.errors import InputError
from pointsss.evaluate.exr import read_exr
from pointsss.integrator import ALPHA_RULES, DEFAULT_ALPHA_RULE
from pointsss.limits import DISK_RULES, check_settings

TOKEN = "disk-rule-token"


baked = shot_fixture("disk-rule", "disk_rule", DISK_RULES)


def test_the_rules_are_the_integrators():
    assert sorted(DISK_RULES) == sorted(ALPHA_RULES)
    assert DEFAULT_ALPHA_RULE in DISK_RULES


def test_evaluate_tile_uses_the_rule_and_records_it(baked, tmp_path):
    root, stage, tiles = baked
    channel, scale = tiles["channel"], tiles["scale"]
    assert channel[1]["settings"]["disk_rule"] == "channel"
    assert scale[1]["settings"]["disk_rule"] == "scale"
    assert not same_pixels(channel[0], scale[0])
    # one radius for every channel against one per channel: the blue channel's (shortest mfp) local term moves
    lit = channel[0]["A"] > 0
    assert np.mean(channel[0]["sss_local.B"][lit] != scale[0]["sss_local.B"][lit]) > 0.25
    # no rule given: the integrator's default, and the default's pixels
    rec = library_tile(stage, root, tmp_path / "d.exr", time_metadata=False)
    assert rec["settings"]["disk_rule"] == DEFAULT_ALPHA_RULE
    assert same_pixels(read_exr(tmp_path / "d.exr").channels, tiles[DEFAULT_ALPHA_RULE][0])


@pytest.mark.parametrize("bad", ["wide", "", 3, None.__class__.__name__])
def test_evaluate_tile_refuses_a_bad_rule(baked, tmp_path, bad):
    root, stage, _ = baked
    with pytest.raises(InputError, match="disk rule .* is not one of channel, scale"):
        library_tile(stage, root, tmp_path / "x.exr", disk_rule=bad)
    assert not (tmp_path / "x.exr").exists()


def test_check_settings_refuses_a_bad_rule():
    assert check_settings({"disk_rule": "scale"})["disk_rule"] == "scale"
    with pytest.raises(InputError, match="job setting disk_rule 'per-channel' is not one of channel, scale"):
        check_settings({"disk_rule": "per-channel"}, "job setting")


def test_cli_evaluate_takes_the_rule(baked, tmp_path):
    root, stage, tiles = baked
    rec, channels = cli_evaluate(stage, root, tmp_path / "cli.exr", "--disk-rule", "scale")
    assert rec["settings"]["disk_rule"] == "scale"
    assert same_pixels(channels, tiles["scale"][0])


@pytest.mark.parametrize("command", ["evaluate", "render", "submit", "study"])
def test_cli_refuses_a_bad_rule_with_exit_2(baked, tmp_path, capsys, command):
    _, stage, _ = baked
    err = cli_refusal(command, stage, tmp_path, capsys, "--disk-rule", "wide")
    assert "--disk-rule" in err and "invalid choice: 'wide'" in err and "channel" in err and "scale" in err


def test_cli_render_takes_the_rule(baked, tmp_path):
    _, stage, tiles = baked
    recs, frame = cli_render(stage, tmp_path / "render", "--disk-rule", "scale")
    assert recs and all(r["settings"]["disk_rule"] == "scale" for r in recs)
    # the same cloud (same stage, frame, spacing and seed): the frame is the library's "scale" tile
    assert same_pixels(frame, tiles["scale"][0])


def test_farm_job_carries_the_rule_and_its_task_uses_it(baked, tmp_path):
    from pointsss.farm import task as farm_task
    from pointsss.farm.job import TILE_SETTINGS
    from pointsss.farm.openjd import template

    _, stage, tiles = baked
    assert "disk_rule" in TILE_SETTINGS
    with pytest.raises(InputError, match="disk_rule 'wide' is not one of channel, scale"):
        farm_job(stage, tmp_path / "farm", {"disk_rule": "wide"})
    spec = farm_job(stage, tmp_path / "farm", {"disk_rule": "scale", **FARM_SETTINGS})
    assert json.loads(spec.settings_json)["disk_rule"] == "scale"
    params = {p["name"]: p for p in template(spec, tmp_path / "jobs")["parameterDefinitions"]}
    assert json.loads(params["Settings"]["default"])["disk_rule"] == "scale"
    stats, tile = farm_tile(stage, tmp_path / "farm", spec.settings_json)
    assert stats and stats[0]["settings"]["disk_rule"] == "scale"
    assert same_pixels(tile, tiles["scale"][0])
    bad = farm_task_args(stage, tmp_path / "farm", json.dumps({"disk_rule": "wide"}))
    assert farm_task.main(["evaluate", *bad, "--tile", "0"]) == 2


def test_opencue_job_carries_the_rule(baked, tmp_path):
    from pointsss.farm.opencue import write_job

    _, stage, _ = baked
    paths = write_job(farm_job(stage, tmp_path / "cue", {"disk_rule": "scale"}), tmp_path / "cue")
    text = "".join(Path(p).read_text() for p in paths.values() if Path(p).is_file())
    assert "disk_rule" in text and "scale" in text


worker = worker_fixture(TOKEN)


def test_evaluate_service_tile_takes_the_rule(baked, worker):
    root, stage, tiles = baked
    rec, channels = service_tile(worker.address, TOKEN, stage, root, root / "svc" / "tile.exr", disk_rule="scale",
                                 time_metadata=False)
    assert rec["settings"]["disk_rule"] == "scale"
    assert same_pixels(channels, tiles["scale"][0])
    with pytest.raises(InputError, match="disk_rule 'wide' is not one of channel, scale"):
        service_tile(worker.address, TOKEN, stage, root, root / "svc" / "bad.exr", disk_rule="wide")
    assert not (root / "svc" / "bad.exr").exists()


def test_evaluate_service_points_take_the_rule(baked, worker):
    from pointsss import Integrator
    from pointsss.services.client import EvaluateClient

    root, _, _ = baked
    cloud, profile, points = points_case(root)
    got = {}
    with EvaluateClient(worker.address, token=TOKEN) as client:
        for rule in DISK_RULES:
            want = Integrator(cloud, profile, alpha_rule=rule).exitance_terms(*points)
            got[rule] = client.evaluate_points(root / "cloud", *points, disk_rule=rule, terms=True)
            assert np.array_equal(got[rule]["values"], want["exitance"])
            assert np.array_equal(got[rule]["alpha"], want["alpha"].astype(np.float32))
        with pytest.raises(InputError, match="disk_rule 'wide' is not one of channel, scale"):
            client.evaluate_points(root / "cloud", *points, disk_rule="wide")
    assert not np.array_equal(got["channel"]["alpha"], got["scale"]["alpha"])


def test_study_takes_the_rule(baked, tmp_path):
    from pointsss.shot.study import run_study

    _, stage, _ = baked
    with pytest.raises(InputError, match="--disk-rule 'wide' is not one of channel, scale"):
        run_study(stage, 1, tmp_path / "bad", disk_rule="wide")
    assert not (tmp_path / "bad").exists()
    record, recs = cli_study(stage, tmp_path / "st", "--disk-rule", "scale")
    assert record["options"]["disk_rule"] == "scale"
    disk = [r for r in recs if r["settings"]["disk"]]
    assert disk and all(r["settings"]["disk_rule"] == "scale" for r in disk)


def test_one_definition_of_the_option_everywhere():
    actions = option_actions("--disk-rule")
    assert {(a.dest, a.default, tuple(a.choices), a.help) for a in actions} == \
        {("disk_rule", None, DISK_RULES, actions[0].help)}
