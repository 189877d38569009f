"""Path confinement of the services, end to end: every stage, cloud and output
path a request names (bake stage and cloud; tile stage, cloud, output and
stats; EvaluatePoints cloud) is refused with PERMISSION_DENIED when it
escapes the server's roots by `../`, by an absolute path, or through a
symlink, and nothing is written outside the roots.
"""

from __future__ import annotations

import grpc
import numpy as np
import pytest

from pointsss.errors import PermissionDeniedError
from pointsss.services.client import BakeClient, EvaluateClient
from pointsss.services.local import spawn

from scenes import make_plane_stage

CAMERA = "/World/Camera"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    import pointsss

    base = tmp_path_factory.mktemp("paths")
    root, outside = base / "root", base / "outside"
    root.mkdir()
    outside.mkdir()
    stage = make_plane_stage(root / "shot.usda", size=2.0)
    make_plane_stage(outside / "shot.usda", size=2.0)
    pointsss.bake(stage, 1, root / "cloud", spacing=0.2, seed=1, camera=CAMERA)
    pointsss.bake(outside / "shot.usda", 1, outside / "cloud", spacing=0.2, seed=1, camera=CAMERA)
    (root / "link-out").symlink_to(outside, target_is_directory=True)
    (root / "stage-link.usda").symlink_to(outside / "shot.usda")
    (root / "cloud-link").symlink_to(outside / "cloud", target_is_directory=True)
    (root / "dangling.exr").symlink_to(outside / "made-through-a-link.exr")
    with spawn("bake", roots=[root]) as bk, spawn("evaluate", roots=[root]) as ev:
        yield {"root": root, "outside": outside, "bake": bk.address, "evaluate": ev.address,
               "outside_before": sorted(p.name for p in outside.rglob("*"))}


def _escapes(world, name: str) -> list[str]:
    """Hostile spellings of a path called ``name`` outside the root."""
    o = world["outside"]
    return [f"../outside/{name}", f"sub/../../outside/{name}", str(o / name), f"{world['root']}/../outside/{name}",
            f"link-out/{name}", f"./link-out/../link-out/{name}", "/etc/passwd" if name.endswith(".usda") else "/"]


def _denied(call) -> PermissionDeniedError:
    with pytest.raises(PermissionDeniedError) as info:
        call()
    assert info.value.grpc_status == grpc.StatusCode.PERMISSION_DENIED
    assert "outside the roots" in str(info.value)
    return info.value


def test_bake_stage_and_cloud_outside_the_roots_are_denied(world):
    with BakeClient(world["bake"], token="", retries=0) as client:
        for stage in [*_escapes(world, "shot.usda"), "stage-link.usda"]:
            _denied(lambda: client.bake(stage, 1, "cloud-ok", spacing=0.2, camera=CAMERA))
        for cloud in [*_escapes(world, "new-cloud"), "link-out/new-cloud", "cloud-link"]:
            _denied(lambda: client.bake("shot.usda", 1, cloud, spacing=0.2, camera=CAMERA))
        # the same call with paths inside the root works
        r = client.bake("shot.usda", 1, "cloud-ok", spacing=0.2, seed=1, camera=CAMERA)
        assert r.path == world["root"].resolve() / "cloud-ok"
    assert sorted(p.name for p in world["outside"].rglob("*")) == world["outside_before"]


def test_tile_stage_cloud_output_and_stats_outside_the_roots_are_denied(world):
    ok = {"stage_path": "shot.usda", "frame": 1, "cloud_path": "cloud", "tile_index": 0, "tiles": (1, 1),
          "out": "tile.exr"}
    with EvaluateClient(world["evaluate"], token="", retries=0) as client:
        def tile(**change):
            args = {**ok, **change}
            return client.evaluate_tile(args.pop("stage_path"), args.pop("frame"), args.pop("cloud_path"),
                                        args.pop("tile_index"), args.pop("tiles"), args.pop("out"),
                                        camera=CAMERA, resolution=[16, 16], **args)

        for stage in [*_escapes(world, "shot.usda"), "stage-link.usda"]:
            _denied(lambda: tile(stage_path=stage))
        for cloud in [*_escapes(world, "cloud"), "cloud-link"]:
            _denied(lambda: tile(cloud_path=cloud))
        for out in [*_escapes(world, "tile.exr"), "dangling.exr"]:
            _denied(lambda: tile(out=out))
        for stats in _escapes(world, "tile.stats.json"):
            _denied(lambda: tile(stats_out=stats))
        stats = tile(stats_out="tile.stats.json")
        assert stats["kind"] == "tile" and (world["root"] / "tile.exr").is_file()
    assert sorted(p.name for p in world["outside"].rglob("*")) == world["outside_before"]


def test_evaluate_points_cloud_outside_the_roots_is_denied(world):
    m = 8
    pts = (np.zeros((m, 3)), np.tile(np.float32([0, 0, 1]), (m, 1)), np.ones((m, 3), np.float32))
    with EvaluateClient(world["evaluate"], token="", retries=0) as client:
        for cloud in [*_escapes(world, "cloud"), "cloud-link"]:
            _denied(lambda: client.evaluate_points(cloud, *pts))
        assert client.evaluate_points("cloud", *pts).shape == (m, 3)
