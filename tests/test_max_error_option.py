"""The tree error criterion's target (``max_error``, Integrator(max_error=...)) on every path that sets a
tile's integrator: evaluate_tile, `pointsss evaluate`, `pointsss render`, the farm's tile settings, the
evaluate service (tiles and points) and the study. Each takes it, refuses a bad value with one clear line
before anything is written, and the target asked for is the one used: a smaller one opens more nodes, the
record names it, and the pixels are those of the library's Integrator."""

from __future__ import annotations

import numpy as np
import pytest

from option_parity import (FARM_SETTINGS, cli_evaluate, cli_refusal, cli_render, cli_study, farm_job, farm_tile,
                           library_tile, option_actions, points_case, same_pixels, service_tile,
                           shot_fixture, worker_fixture)
from pointsss.errors import InputError
from pointsss.limits import check_settings

TOKEN = "max-error-token"
TIGHT = 0.02


baked = shot_fixture("max-error", "max_error", (None, TIGHT))


def test_a_tighter_target_opens_more_nodes_and_is_recorded(baked):
    _, _, tiles = baked
    default, tight = tiles[None], tiles[TIGHT]
    assert "max_error" not in default[1]["settings"]
    assert tight[1]["settings"]["max_error"] == TIGHT
    assert tight[1]["counts"]["nodes_visited"] > default[1]["counts"]["nodes_visited"]
    # a closer sum of the same cloud: the pixels move, a little
    lit = default[0]["A"] > 0
    r0, r1 = default[0]["R"][lit], tight[0]["R"][lit]
    assert not np.array_equal(r0, r1)
    assert np.max(np.abs(r1 - r0) / np.maximum(r1, 1e-12)) < 0.05


@pytest.mark.parametrize("bad", [-0.1, 1.5, float("nan"), "tight"])
def test_evaluate_tile_refuses_a_bad_target_before_writing(baked, tmp_path, bad):
    root, stage, _ = baked
    with pytest.raises(InputError, match="max_error"):
        library_tile(stage, root, tmp_path / "x.exr", max_error=bad)
    assert not (tmp_path / "x.exr").exists()


def test_check_settings_takes_and_refuses_it():
    assert check_settings({"max_error": "0.1"})["max_error"] == pytest.approx(0.1)
    with pytest.raises(InputError, match="job setting max_error"):
        check_settings({"max_error": 2.0}, "job setting")


def test_cli_evaluate_takes_the_target(baked, tmp_path):
    root, stage, tiles = baked
    rec, channels = cli_evaluate(stage, root, tmp_path / "cli.exr", "--max-error", str(TIGHT))
    assert rec["settings"]["max_error"] == TIGHT
    assert same_pixels(channels, tiles[TIGHT][0])


@pytest.mark.parametrize("command", ["evaluate", "render", "submit", "study"])
def test_cli_refuses_a_bad_target_with_exit_2(baked, tmp_path, capsys, command):
    _, stage, _ = baked
    err = cli_refusal(command, stage, tmp_path, capsys, "--max-error", "3")
    assert "--max-error" in err and "3" in err


def test_cli_render_takes_the_target(baked, tmp_path):
    _, stage, tiles = baked
    recs, frame = cli_render(stage, tmp_path / "render", "--max-error", str(TIGHT))
    assert recs and all(r["settings"]["max_error"] == TIGHT for r in recs)
    # the same cloud (same stage, frame, spacing and seed): the frame is the library's tight tile
    assert same_pixels(frame, tiles[TIGHT][0])


def test_farm_job_carries_the_target_and_its_task_uses_it(baked, tmp_path):
    _, stage, tiles = baked
    with pytest.raises(InputError, match="max_error"):
        farm_job(stage, tmp_path / "farm", {"max_error": -1})
    spec = farm_job(stage, tmp_path / "farm", {"max_error": TIGHT, **FARM_SETTINGS})
    stats, tile = farm_tile(stage, tmp_path / "farm", spec.settings_json)
    assert stats and stats[0]["settings"]["max_error"] == TIGHT
    assert same_pixels(tile, tiles[TIGHT][0])


worker = worker_fixture(TOKEN)


def test_evaluate_service_tile_takes_the_target(baked, worker):
    root, stage, tiles = baked
    rec, channels = service_tile(worker.address, TOKEN, stage, root, root / "svc" / "tile.exr", max_error=TIGHT,
                                 time_metadata=False)
    assert rec["settings"]["max_error"] == TIGHT
    assert same_pixels(channels, tiles[TIGHT][0])
    with pytest.raises(InputError, match="integrator max_error"):
        service_tile(worker.address, TOKEN, stage, root, root / "svc" / "bad.exr", max_error=7.0)
    assert not (root / "svc" / "bad.exr").exists()


def test_evaluate_service_points_take_the_target(baked, worker):
    from pointsss import Integrator
    from pointsss.services.client import EvaluateClient

    root, _, _ = baked
    cloud, profile, points = points_case(root)
    with EvaluateClient(worker.address, token=TOKEN) as client:
        want = Integrator(cloud, profile, max_error=TIGHT).exitance_terms(*points)
        got = client.evaluate_points(root / "cloud", *points, max_error=TIGHT, terms=True)
        assert np.array_equal(got["values"], want["exitance"])
        assert np.array_equal(got["nodes"], want["nodes"].astype(np.int32))


def test_study_takes_the_target_for_the_disk_evaluations_only(baked, tmp_path):
    from pointsss.shot.study import run_study

    _, stage, _ = baked
    with pytest.raises(InputError, match="--max-error"):
        run_study(stage, 1, tmp_path / "bad", max_error=2.0)
    assert not (tmp_path / "bad").exists()
    record, recs = cli_study(stage, tmp_path / "st", "--max-error", str(TIGHT))
    assert record["options"]["max_error"] == TIGHT
    disk = [r for r in recs if r["settings"]["disk"]]
    plain = [r for r in recs if not r["settings"]["disk"]]
    assert disk and all(r["settings"]["max_error"] == TIGHT for r in disk)
    assert plain and all("max_error" not in r["settings"] for r in plain)


def test_one_definition_of_the_option_everywhere():
    assert len({(a.dest, a.default, a.help) for a in option_actions("--max-error")}) == 1
