"""The shadow-edge correction depends on the shading point alone: any tiling of
a frame, and any number of render jobs, assembles to the 1x1 frame bit for bit
with the correction on (pointsss/evaluate/edge.py, evaluate/tile.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import pointsss
from pointsss.evaluate.assemble import assemble
from pointsss.evaluate.exr import CHANNELS, read_exr
from pointsss.evaluate.tile import evaluate_tile
from scenes import add_box, add_sss_material, make_sphere_stage

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _frame(stage: str, cloud: Path, tiles: tuple[int, int], out: Path, resolution: tuple[int, int],
           method: str = "line") -> tuple[Path, int]:
    """Evaluate every tile of ``tiles`` and assemble them; returns the frame and the points corrected."""
    paths, corrected = [], 0
    for i in range(tiles[0] * tiles[1]):
        p = out / f"t{tiles[0]}x{tiles[1]}_{i}.exr"
        rec = evaluate_tile(stage, 1, cloud, i, tiles, p, camera="/World/Camera", resolution=resolution,
                            time_metadata=False, edge_method=method)
        corrected += rec["counts"].get("edge_corrected_points", 0)
        paths.append(p)
    frame = out / f"frame{tiles[0]}x{tiles[1]}.exr"
    assemble(paths, frame, time_metadata=False)
    return frame, corrected


def _assert_same_pixels(a: Path, b: Path) -> None:
    ia, ib = read_exr(a), read_exr(b)
    for name in CHANNELS:
        assert ia.channels[name].tobytes() == ib.channels[name].tobytes(), name


def _occluded_sphere(path: Path) -> str:
    """A sphere under a hard sun with a bar above it: a hard shadow across the lit cap."""
    make_sphere_stage(path, radius=1.0, n_lat=24, n_lon=48, light_direction=(0.0, 0.0, -1.0),
                      material_kwargs={"scale": 0.05})
    from pxr import Usd

    stage = Usd.Stage.Open(str(path))
    plain = add_sss_material(stage, "/World/Looks/Plain", "plain")
    add_box(stage, "/World/Bar", (0.3, 4.0, 0.3), (0.1, 0.0, 2.0), material=plain)
    stage.GetRootLayer().Save()
    return str(path)


@pytest.fixture(scope="module")
def shadow_edge(tmp_path_factory):
    d = tmp_path_factory.mktemp("shadow_edge")
    stage = str(EXAMPLES / "shadow_edge.usda")
    pointsss.bake(stage, 1, d / "cloud")
    return stage, d / "cloud"


@pytest.fixture(scope="module")
def occluded_sphere(tmp_path_factory):
    d = tmp_path_factory.mktemp("occluded_sphere")
    stage = _occluded_sphere(d / "sphere.usda")
    pointsss.bake(stage, 1, d / "cloud", spacing=0.02)
    return stage, d / "cloud"


@pytest.mark.parametrize("scene,method", [("shadow_edge", "line"), ("occluded_sphere", "line"),
                                          ("occluded_sphere", "disk")])
def test_any_tiling_assembles_to_the_one_tile_frame_with_the_edge_correction_on(scene, method, request, tmp_path):
    stage, cloud = request.getfixturevalue(scene)
    res = (48, 36)
    full, corrected = _frame(stage, cloud, (1, 1), tmp_path, res, method)
    assert corrected > 0  # the correction ran: the shadow's edge is in view
    for tiles in ((2, 2), (3, 2)):
        frame, n = _frame(stage, cloud, tiles, tmp_path, res, method)
        assert n == corrected
        _assert_same_pixels(full, frame)


def test_render_jobs_1_and_2_give_the_same_frame(tmp_path):
    stage = _occluded_sphere(tmp_path / "sphere.usda")
    frames = {}
    for jobs in (1, 2):
        out = pointsss.render(stage, "1", tmp_path / f"jobs{jobs}", tiles=(2, 1), camera="/World/Camera",
                              resolution=(32, 24), spacing=0.03, time_metadata=False, jobs=jobs)
        frames[jobs] = out[0]
    _assert_same_pixels(frames[1], frames[2])
    stats = [json.loads(p.read_text()) for p in (tmp_path / "jobs1").rglob("*.stats.json")]
    assert sum(s.get("counts", {}).get("edge_corrected_points", 0) for s in stats) > 0


def test_a_points_correction_does_not_depend_on_the_rest_of_its_batch():
    # the same shading point alone, and in a batch whose other disks are 100x smaller
    from pointsss.evaluate.edge import local_edge_correction
    from test_core_integrator import SKIN1, ups

    def step(p, n):
        return np.where(p[:, :1] < 0, 1.0, 0.0) * np.ones(3)

    q = np.array([[0.05, 0.3, 0.0], [2.0, 0.0, 0.0], [-1.0, 0.5, 0.0]])
    alpha = np.array([2.0, 0.02, 0.03])
    alone = local_edge_correction(SKIN1, alpha[:1], q[:1], ups(1), step(q[:1], None), step)
    batch = local_edge_correction(SKIN1, alpha, q, ups(3), step(q, None), step)
    assert alone[0].tobytes() == batch[0].tobytes()
    assert np.all(alone[0] > 0)  # x dark, part of its disk lit


@pytest.mark.parametrize("kw,words", [({"edge_light_samples": 0}, "edge_light_samples 0 is out of range"),
                                      ({"edge_method": "grid"}, "edge method 'grid'"),
                                      ({"edge_threshold": 2.0}, "edge_threshold 2.0 is out of range")])
def test_bad_edge_settings_are_refused_with_a_clear_error(shadow_edge, tmp_path, kw, words):
    from pointsss.errors import InputError

    stage, cloud = shadow_edge
    with pytest.raises(InputError, match=words):
        evaluate_tile(stage, 1, cloud, 0, (1, 1), tmp_path / "t.exr", resolution=(8, 6), **kw)
    assert not (tmp_path / "t.exr").exists()
