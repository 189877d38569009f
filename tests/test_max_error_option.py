"""The tree error criterion's target (``max_error``, Integrator(max_error=...)) on every path that sets a
tile's integrator: evaluate_tile, `pointsss evaluate`, `pointsss render`, the farm's tile settings, the
evaluate service (tiles and points) and the study. Each takes it, refuses a bad value with one clear line
before anything is written, and the target asked for is the one used: a smaller one opens more nodes, the
record names it, and the pixels are those of the library's Integrator."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pointsss.cli.main import main as cli_main
from pointsss.errors import InputError
from pointsss.evaluate import evaluate_tile
from pointsss.evaluate.exr import read_exr
from pointsss.limits import check_settings
from scenes import CHANNEL_RADII_MATERIAL, make_plane_stage, plane_points

RES = (24, 16)
CAM = "/World/Camera"
TOKEN = "max-error-token"
TIGHT = 0.02


@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    from pointsss.bake import bake

    root = tmp_path_factory.mktemp("max-error")
    stage = make_plane_stage(root / "shot.usda", size=4.0, material_kwargs=CHANNEL_RADII_MATERIAL,
                             light_direction=(0.3, 0.0, -1.0))
    bake(stage, 1, str(root / "cloud"), spacing=0.1, camera=CAM, resolution=RES)
    tiles = {}
    for tol in (None, TIGHT):
        out = root / f"lib_{tol}.exr"
        rec = evaluate_tile(stage, 1, root / "cloud", 0, (1, 1), out, max_error=tol, camera=CAM, resolution=RES,
                            time_metadata=False)
        tiles[tol] = (read_exr(out).channels, rec)
    return root, stage, tiles


def _same_pixels(a: dict, b: dict) -> bool:
    return all(np.array_equal(a[k], b[k]) for k in ("R", "G", "B", "sss_alpha.Y", "sss_local.B"))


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
        evaluate_tile(stage, 1, root / "cloud", 0, (1, 1), tmp_path / "x.exr", max_error=bad, camera=CAM,
                      resolution=RES)
    assert not (tmp_path / "x.exr").exists()


def test_check_settings_takes_and_refuses_it():
    assert check_settings({"max_error": "0.1"})["max_error"] == pytest.approx(0.1)
    with pytest.raises(InputError, match="job setting max_error"):
        check_settings({"max_error": 2.0}, "job setting")


def test_cli_evaluate_takes_the_target(baked, tmp_path):
    root, stage, tiles = baked
    out = tmp_path / "cli.exr"
    code = cli_main(["evaluate", stage, "--frame", "1", "--cloud", str(root / "cloud"), "--tile", "0", "--tiles",
                     "1x1", "--out", str(out), "--camera", CAM, "--resolution", f"{RES[0]}x{RES[1]}",
                     "--max-error", str(TIGHT), "--no-time-metadata"])
    assert code == 0
    rec = json.loads(out.with_name("cli.stats.json").read_text())
    assert rec["settings"]["max_error"] == TIGHT
    assert _same_pixels(read_exr(out).channels, tiles[TIGHT][0])


@pytest.mark.parametrize("command", ["evaluate", "render", "submit", "study"])
def test_cli_refuses_a_bad_target_with_exit_2(baked, tmp_path, capsys, command):
    _, stage, _ = baked
    args = {"evaluate": ["--frame", "1", "--cloud", "c", "--tile", "0", "--tiles", "1x1", "--out", "t.exr"],
            "render": ["--frames", "1", "--out", str(tmp_path / "r")],
            "submit": ["--frames", "1", "--out", str(tmp_path / "s")],
            "study": ["--frame", "1", "--out", str(tmp_path / "st")]}[command]
    try:
        code = cli_main([command, stage, *args, "--max-error", "3"])
    except SystemExit as stop:
        code = stop.code
    assert code == 2
    err = capsys.readouterr().err
    assert "--max-error" in err and "3" in err
    assert not any((tmp_path / d).exists() for d in ("r", "s", "st"))


def test_cli_render_takes_the_target(baked, tmp_path):
    _, stage, tiles = baked
    out = tmp_path / "render"
    code = cli_main(["render", stage, "--frames", "1", "--out", str(out), "--tiles", "1x1", "--camera", CAM,
                     "--resolution", f"{RES[0]}x{RES[1]}", "--spacing", "0.1", "--max-error", str(TIGHT),
                     "--jobs", "1"])
    assert code == 0
    recs = [json.loads(p.read_text()) for p in out.rglob("*.json")]
    tiles_recs = [r for r in recs if r.get("kind") == "tile"]
    assert tiles_recs and all(r["settings"]["max_error"] == TIGHT for r in tiles_recs)
    # the same cloud (same stage, frame, spacing and seed): the frame is the library's tight tile
    assert _same_pixels(read_exr(next(out.glob("*.exr"))).channels, tiles[TIGHT][0])


def test_farm_job_carries_the_target_and_its_task_uses_it(baked, tmp_path):
    from pointsss.farm import JobSpec
    from pointsss.farm import task as farm_task

    _, stage, tiles = baked
    common = dict(stage=stage, frames=[1], tiles=(1, 1), output_dir=tmp_path / "farm", show="test")
    with pytest.raises(InputError, match="max_error"):
        JobSpec(settings={"max_error": -1}, **common)
    spec = JobSpec(settings={"max_error": TIGHT, "spacing": 0.1, "camera": CAM,
                             "resolution": f"{RES[0]}x{RES[1]}"}, **common)
    args = ["--stage", stage, "--frame", "1", "--tiles", "1x1", "--out-dir", str(tmp_path / "farm"),
            "--settings", spec.settings_json]
    assert farm_task.main(["bake", *args]) == 0
    assert farm_task.main(["evaluate", *args, "--tile", "0"]) == 0
    tile = next((tmp_path / "farm").rglob("tile.0.exr"))
    stats = [json.loads(p.read_text()) for p in (tmp_path / "farm").rglob("*.json")
             if json.loads(p.read_text()).get("kind") == "tile"]
    assert stats and stats[0]["settings"]["max_error"] == TIGHT
    assert _same_pixels(read_exr(tile).channels, tiles[TIGHT][0])


@pytest.fixture(scope="module")
def worker(baked):
    from pointsss.services.local import spawn

    root, _, _ = baked
    server = spawn("evaluate", roots=[root], token=TOKEN)
    try:
        yield server
    finally:
        server.stop()


def test_evaluate_service_tile_takes_the_target(baked, worker):
    from pointsss.services.client import EvaluateClient

    root, stage, tiles = baked
    out = root / "svc" / "tile.exr"
    with EvaluateClient(worker.address, token=TOKEN) as client:
        rec = client.evaluate_tile(stage, 1, root / "cloud", 0, (1, 1), out, max_error=TIGHT, camera=CAM,
                                   resolution=RES, time_metadata=False)
        assert rec["settings"]["max_error"] == TIGHT
        assert _same_pixels(read_exr(out).channels, tiles[TIGHT][0])
        with pytest.raises(InputError, match="integrator max_error"):
            client.evaluate_tile(stage, 1, root / "cloud", 0, (1, 1), root / "svc" / "bad.exr", max_error=7.0,
                                 camera=CAM, resolution=RES)
    assert not (root / "svc" / "bad.exr").exists()


def test_evaluate_service_points_take_the_target(baked, worker):
    from pointsss import Integrator, profile_from_dict
    from pointsss.cloud.store import open_cloud
    from pointsss.services.client import EvaluateClient

    root, _, _ = baked
    store = open_cloud(str(root / "cloud"))
    cloud = store.load()
    group = store.manifest["groups"][0]
    pos, nrm, irr, grp = plane_points(200, group["id"], seed=3)
    with EvaluateClient(worker.address, token=TOKEN) as client:
        want = Integrator(cloud, profile_from_dict(group["profile"]), max_error=TIGHT).exitance_terms(
            pos, nrm, irr, grp)
        got = client.evaluate_points(root / "cloud", pos, nrm, irr, grp, max_error=TIGHT, terms=True)
        assert np.array_equal(got["values"], want["exitance"])
        assert np.array_equal(got["nodes"], want["nodes"].astype(np.int32))


def test_study_takes_the_target_for_the_disk_evaluations_only(baked, tmp_path):
    from pointsss.shot.study import run_study

    _, stage, _ = baked
    with pytest.raises(InputError, match="--max-error"):
        run_study(stage, 1, tmp_path / "bad", max_error=2.0)
    assert not (tmp_path / "bad").exists()
    out = tmp_path / "st"
    code = cli_main(["study", stage, "--frame", "1", "--out", str(out), "--spacing", "0.2", "--reference-density",
                     "1", "--densities", "1", "--camera", CAM, "--resolution", f"{RES[0]}x{RES[1]}",
                     "--max-error", str(TIGHT)])
    assert code == 0
    assert json.loads((out / "study.json").read_text())["options"]["max_error"] == TIGHT
    recs = [json.loads(p.read_text()) for p in (out / "frames").rglob("*.tile.json")]
    disk = [r for r in recs if r["settings"]["disk"]]
    plain = [r for r in recs if not r["settings"]["disk"]]
    assert disk and all(r["settings"]["max_error"] == TIGHT for r in disk)
    assert plain and all("max_error" not in r["settings"] for r in plain)


def test_one_definition_of_the_option_everywhere():
    import argparse

    from pointsss.cli.main import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))  # noqa: SLF001
    actions = [next(a for a in sub.choices[c]._actions if "--max-error" in a.option_strings)  # noqa: SLF001
               for c in ("evaluate", "render", "submit", "study")]
    assert len({(a.dest, a.default, a.help) for a in actions}) == 1
