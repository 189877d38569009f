"""The paths that set a tile's integrator, for the tests of one integrator option on each of them.

evaluate_tile, `pointsss evaluate`, `render`, `submit` and `study`, the farm's job and task, and the evaluate
service's tiles and points: each function here runs one path with the option given as keyword arguments
(library, farm, service) or command-line words (CLI) on one small baked shot, and gives back what came out
(records, pixels, error text) for the option's own test to check. Import as ``from option_parity import ...``
(pytest puts tests/ on sys.path).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from pointsss.cli.main import build_parser
from pointsss.cli.main import main as cli_main
from pointsss.evaluate import evaluate_tile
from pointsss.evaluate.exr import read_exr
from scenes import CHANNEL_RADII_MATERIAL, make_plane_stage, plane_points

RES = (24, 16)
CAM = "/World/Camera"
CAMERA_ARGS = ["--camera", CAM, "--resolution", f"{RES[0]}x{RES[1]}"]
#: the commands that take a tile integrator option
COMMANDS = ("evaluate", "render", "submit", "study")
#: what a farm job needs besides the option to bake and evaluate the shot as the library tiles were
FARM_SETTINGS = {"spacing": 0.1, "camera": CAM, "resolution": f"{RES[0]}x{RES[1]}"}
PIXEL_CHANNELS = ("R", "G", "B", "sss_alpha.Y", "sss_local.B")


def same_pixels(a: dict, b: dict) -> bool:
    return all(np.array_equal(a[k], b[k]) for k in PIXEL_CHANNELS)


def library_tile(stage: str, root: Path, out: Path, **options) -> dict:
    """Tile 0 of 1x1 of frame 1 from ``root``/cloud, by evaluate_tile: its record."""
    return evaluate_tile(stage, 1, root / "cloud", 0, (1, 1), out, camera=CAM, resolution=RES, **options)


def bake_shot(root: Path, option: str, values) -> tuple[str, dict]:
    """A lit plane with a radius per channel, baked at spacing 0.1 into ``root``/cloud, and its library tile
    for each of ``values`` of ``option``: (stage, {value: (channels, record)})."""
    from pointsss.bake import bake

    stage = make_plane_stage(root / "shot.usda", size=4.0, material_kwargs=CHANNEL_RADII_MATERIAL,
                             light_direction=(0.3, 0.0, -1.0))
    bake(stage, 1, str(root / "cloud"), spacing=0.1, camera=CAM, resolution=RES)
    tiles = {}
    for value in values:
        out = root / f"lib_{value}.exr"
        rec = library_tile(stage, root, out, time_metadata=False, **{option: value})
        tiles[value] = (read_exr(out).channels, rec)
    return stage, tiles


def shot_fixture(name: str, option: str, values):
    """A module fixture: the shot baked into a fresh folder ``name`` with its library tiles for ``values`` of
    ``option`` (bake_shot): (root, stage, tiles)."""
    @pytest.fixture(scope="module")
    def baked(tmp_path_factory):
        root = tmp_path_factory.mktemp(name)
        return (root, *bake_shot(root, option, values))

    return baked


def worker_fixture(token: str):
    """A module fixture: an evaluate server on loopback, confined to the shot's folder, with ``token``."""
    @pytest.fixture(scope="module")
    def worker(baked):
        from pointsss.services.local import spawn

        with spawn("evaluate", roots=[baked[0]], token=token) as server:
            yield server

    return worker


def _run_cli(words: list[str]) -> int:
    try:
        return cli_main(words)
    except SystemExit as stop:
        return stop.code


def cli_evaluate(stage: str, root: Path, out: Path, *option_args: str) -> tuple[dict, dict]:
    """`pointsss evaluate` of the library's tile into ``out``: (record, channels)."""
    code = _run_cli(["evaluate", stage, "--frame", "1", "--cloud", str(root / "cloud"), "--tile", "0", "--tiles",
                     "1x1", "--out", str(out), *CAMERA_ARGS, *option_args, "--no-time-metadata"])
    assert code == 0
    return json.loads(out.with_name(f"{out.stem}.stats.json").read_text()), read_exr(out).channels


def cli_refusal(command: str, stage: str, tmp_path: Path, capsys, *option_args: str) -> str:
    """``command`` with a bad option: it exits 2 before writing anything; what it wrote to stderr."""
    args = {"evaluate": ["--frame", "1", "--cloud", "c", "--tile", "0", "--tiles", "1x1", "--out", "t.exr"],
            "render": ["--frames", "1", "--out", str(tmp_path / "r")],
            "submit": ["--frames", "1", "--out", str(tmp_path / "s")],
            "study": ["--frame", "1", "--out", str(tmp_path / "st")]}[command]
    assert _run_cli([command, stage, *args, *option_args]) == 2
    assert not any((tmp_path / d).exists() for d in ("r", "s", "st"))
    return capsys.readouterr().err


def tile_records(folder: Path, pattern: str = "*.json") -> list[dict]:
    """The tile records (kind "tile") among the JSON files below ``folder``."""
    recs = [json.loads(p.read_text()) for p in folder.rglob(pattern)]
    return [r for r in recs if r.get("kind") == "tile"]


def cli_render(stage: str, out: Path, *option_args: str) -> tuple[list[dict], dict]:
    """`pointsss render` of the shot, baked as the library's cloud was: (tile records, frame channels)."""
    code = _run_cli(["render", stage, "--frames", "1", "--out", str(out), "--tiles", "1x1", *CAMERA_ARGS,
                     "--spacing", "0.1", *option_args, "--jobs", "1"])
    assert code == 0
    return tile_records(out), read_exr(next(out.glob("*.exr"))).channels


def farm_job(stage: str, out: Path, settings: dict):
    """A farm JobSpec of the shot's frame 1 in one tile, writing to ``out``."""
    from pointsss.farm import JobSpec

    return JobSpec(stage=stage, frames=[1], tiles=(1, 1), output_dir=out, show="test", settings=settings)


def farm_task_args(stage: str, out: Path, settings_json: str) -> list[str]:
    """The words a farm task of frame 1 in one tile is run with, its settings last."""
    return ["--stage", stage, "--frame", "1", "--tiles", "1x1", "--out-dir", str(out), "--settings", settings_json]


def farm_tile(stage: str, out: Path, settings_json: str) -> tuple[list[dict], dict]:
    """The farm's bake and evaluate tasks of the shot into ``out``: (tile records, tile channels)."""
    from pointsss.farm import task as farm_task

    args = farm_task_args(stage, out, settings_json)
    assert farm_task.main(["bake", *args]) == 0
    assert farm_task.main(["evaluate", *args, "--tile", "0"]) == 0
    return tile_records(out), read_exr(next(out.rglob("tile.0.exr"))).channels


def service_tile(address: str, token: str, stage: str, root: Path, out: Path, **options) -> tuple[dict, dict]:
    """The library's tile through the evaluate service into ``out``: (record, channels)."""
    from pointsss.services.client import EvaluateClient

    with EvaluateClient(address, token=token) as client:
        rec = client.evaluate_tile(stage, 1, root / "cloud", 0, (1, 1), out, camera=CAM, resolution=RES,
                                   **options)
    return rec, read_exr(out).channels


def points_case(root: Path):
    """The baked cloud, its first group's profile and 200 points on the plane in that group:
    (cloud, profile, (positions, normals, irradiance, groups))."""
    from pointsss import profile_from_dict
    from pointsss.cloud.store import open_cloud

    store = open_cloud(str(root / "cloud"))
    group = store.manifest["groups"][0]
    return store.load(), profile_from_dict(group["profile"]), plane_points(200, group["id"], seed=3)


def cli_study(stage: str, out: Path, *option_args: str) -> tuple[dict, list[dict]]:
    """`pointsss study` of the shot at one density: (study record, its frames' tile records)."""
    code = _run_cli(["study", stage, "--frame", "1", "--out", str(out), "--spacing", "0.2", "--reference-density",
                     "1", "--densities", "1", *CAMERA_ARGS, *option_args])
    assert code == 0
    recs = [json.loads(p.read_text()) for p in (out / "frames").rglob("*.tile.json")]
    return json.loads((out / "study.json").read_text()), recs


def option_actions(flag: str) -> list[argparse.Action]:
    """The parser's action for ``flag`` in each of COMMANDS."""
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))  # noqa: SLF001
    return [next(a for a in sub.choices[c]._actions if flag in a.option_strings)  # noqa: SLF001
            for c in COMMANDS]
