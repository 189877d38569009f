"""A whole shot through real gRPC servers on loopback, against the in-process render."""

from __future__ import annotations

import os
import signal
import threading

import numpy as np
import pytest

from pointsss.errors import InputError, NotFoundError, StaleCloudError
from pointsss.services.client import BakeClient, EvaluateClient, render_via_services
from pointsss.services.local import spawn
from scenes import CHANNEL_RADII_MATERIAL, make_plane_stage, plane_points

RES = (32, 24)
LIGHT_COLOUR = (1.0, 0.5, 0.25)  # a channel crossed anywhere on the way through the services shows
CAMERA = "/World/Camera"
SETTINGS = dict(resolution=RES, camera=CAMERA, spacing=0.1, time_metadata=False)
TOKEN = "render-test-token"


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    root = tmp_path_factory.mktemp("services-root")
    stage = make_plane_stage(root / "shot.usda", size=4.0, material_kwargs=CHANNEL_RADII_MATERIAL,
                             light_color=LIGHT_COLOUR)
    return root, stage


@pytest.fixture(scope="module")
def local_render(shot):
    from pointsss.shot.render import render

    root, stage = shot
    frames = render(stage, "1-2", root / "local", tiles=(2, 2), jobs=1, **SETTINGS)
    return root / "local", frames


@pytest.fixture(scope="module")
def services(shot):
    root, _ = shot
    servers = [spawn("bake", roots=[root], token=TOKEN), spawn("evaluate", roots=[root], token=TOKEN),
               spawn("evaluate", roots=[root], token=TOKEN)]
    try:
        yield servers
    finally:
        for s in servers:
            s.stop()


def _files(base):
    return sorted(p.relative_to(base) for p in base.rglob("*.exr"))


def test_frames_through_grpc_equal_the_in_process_render_bit_for_bit(shot, local_render, services):
    root, stage = shot
    local_dir, local_frames = local_render
    bake, w1, w2 = services
    out = root / "remote"
    frames = render_via_services(stage, "1-2", out, bake_service=bake.address, workers=[w1.address, w2.address],
                                 tiles=(2, 2), token=TOKEN, **SETTINGS)
    assert [p.name for p in frames] == [p.name for p in local_frames] == ["shot.0001.exr", "shot.0002.exr"]
    assert _files(out) == _files(local_dir)
    assert len(_files(out)) == 2 + 2 * 4
    for rel in _files(out):
        assert (out / rel).read_bytes() == (local_dir / rel).read_bytes(), rel
    for frame in ("0001", "0002"):
        for name in ("bake", "tile.0", "tile.3", "assemble", "frame"):
            assert (out / "stats" / frame / f"{name}.stats.json").is_file()
    # the light's colour comes through per channel: E and the radiance keep its order
    from pointsss.evaluate.exr import read_exr

    img = read_exr(frames[0])
    lit = img.channels["A"] > 0.999
    e = np.stack([img.channels[f"sss_irradiance.{c}"][lit] for c in "RGB"], -1).astype(np.float64)
    np.testing.assert_allclose(e / e[:, :1], np.broadcast_to(LIGHT_COLOUR, e.shape), rtol=1e-5)
    # the clouds hold the same points: same manifest id
    from pointsss.cloud.store import open_cloud

    assert open_cloud(str(out / "clouds" / "0001")).manifest["id"] == \
        open_cloud(str(local_dir / "clouds" / "0001")).manifest["id"]


def test_killed_worker_mid_job_its_tile_is_rendered_elsewhere(shot, local_render, services):
    root, stage = shot
    local_dir, _ = local_render
    bake, good, _ = services
    victim = spawn("evaluate", roots=[root], token=TOKEN)
    events: list[str] = []
    tiles_done = threading.Semaphore(0)

    def progress(what, done, total):
        events.append(what)
        if what.startswith("tile"):
            tiles_done.release()

    # Frozen, the victim accepts its first tile and never answers: the call is in flight.
    os.kill(victim.process.pid, signal.SIGSTOP)
    result: dict[str, object] = {}

    def go():
        try:
            result["frames"] = render_via_services(stage, "1", root / "killed", bake_service=bake.address,
                                                   workers=[victim.address, good.address], tiles=(2, 2),
                                                   token=TOKEN, progress=progress, **SETTINGS)
        except BaseException as err:  # noqa: BLE001 - reported below
            result["error"] = err

    th = threading.Thread(target=go)
    th.start()
    try:
        for _ in range(3):  # the good worker renders the other three tiles
            assert tiles_done.acquire(timeout=120)
    finally:
        victim.kill()  # SIGKILL mid-call
    th.join(timeout=120)
    assert not th.is_alive()
    assert "error" not in result, result.get("error")
    assert victim.process.returncode == -signal.SIGKILL
    retries = [e for e in events if e.startswith("retry")]
    assert retries and victim.address in retries[0]
    assert sum(e.startswith("tile") for e in events) == 4
    frame = root / "killed" / "shot.0001.exr"
    assert frame.read_bytes() == (local_dir / "shot.0001.exr").read_bytes()


def test_evaluate_points_matches_the_in_process_integrator(shot, local_render, services):
    from pointsss import Integrator, profile_from_dict
    from pointsss.cloud.store import open_cloud

    root, _ = shot
    local_dir, _ = local_render
    _, worker, _ = services
    cloud_path = local_dir / "clouds" / "0001"
    store = open_cloud(str(cloud_path))
    cloud = store.load()
    group = store.manifest["groups"][0]
    m = 500
    pos, nrm, irr, grp = plane_points(m, group["id"], seed=7, half_width=1.5)
    for disk in (True, False):
        want = Integrator(cloud, profile_from_dict(group["profile"]), disk=disk).exitance(pos, nrm, irr, grp)
        with EvaluateClient(worker.address, token=TOKEN) as client:
            got = client.evaluate_points(cloud_path, pos, nrm, irr, grp, disk=disk)
            terms = client.evaluate_points(cloud_path, pos, nrm, irr, grp, disk=disk, terms=True)
        assert got.shape == (m, 3)
        assert np.array_equal(got, np.asarray(want, dtype=np.float64))
        assert np.array_equal(terms["values"], got)
        assert np.all(terms["nodes"] > 0)
    assert float(np.mean(got)) > 0.0
    # radiance = F_t(eta, cos w_o) / pi * M per point, over views from the normal to grazing
    theta = np.linspace(0.0, np.radians(88.0), m)
    dirs = np.column_stack([np.sin(theta), np.zeros(m), np.cos(theta)]).astype(np.float32)
    with EvaluateClient(worker.address, token=TOKEN) as client:
        rad = client.evaluate_points(cloud_path, pos, nrm, irr, grp, disk=False, quantity="radiance",
                                     directions=dirs)
    eta = float(group["profile"].get("eta", 1.3))
    cos_i = np.einsum("ij,ij->i", nrm.astype(np.float64), dirs.astype(np.float64))
    ratio = rad / got
    want = _fresnel_transmittance_reference(eta, cos_i)[:, None] / np.pi
    np.testing.assert_allclose(ratio, np.broadcast_to(want, ratio.shape), rtol=1e-6)
    assert want.max() / want.min() > 1.05  # the views span a real change of F_t


def _fresnel_transmittance_reference(eta: float, cos_i: np.ndarray) -> np.ndarray:
    """1 - unpolarised dielectric Fresnel reflectance (Born & Wolf), written out here."""
    sin_t2 = (1.0 - cos_i**2) / eta**2
    cos_t = np.sqrt(1.0 - sin_t2)
    rs = (cos_i - eta * cos_t) / (cos_i + eta * cos_t)
    rp = (eta * cos_i - cos_t) / (eta * cos_i + cos_t)
    return 1.0 - 0.5 * (rs**2 + rp**2)


def test_service_errors_come_back_typed(shot, local_render, services):
    root, stage = shot
    local_dir, _ = local_render
    bake, worker, _ = services
    cloud1 = local_dir / "clouds" / "0001"
    with EvaluateClient(worker.address, token=TOKEN) as client:
        with pytest.raises(InputError, match="tile"):
            client.evaluate_tile(stage, 1, cloud1, 9, (2, 2), root / "e" / "t.exr", resolution=RES, camera=CAMERA)
        with pytest.raises(NotFoundError):
            client.evaluate_tile(stage, 1, root / "no-cloud", 0, (2, 2), root / "e" / "t.exr",
                                 resolution=RES, camera=CAMERA)
        with pytest.raises(StaleCloudError):  # the cloud of frame 1, evaluated at frame 2
            client.evaluate_tile(stage, 2, cloud1, 0, (2, 2), root / "e" / "t.exr", resolution=RES, camera=CAMERA)
    with BakeClient(bake.address, token=TOKEN) as client:
        with pytest.raises(NotFoundError):
            client.bake(root / "missing.usda", 1, root / "e" / "cloud")


def test_cli_render_through_services(shot, local_render, services, monkeypatch, capsys):
    from pointsss.cli.main import main as cli_main

    root, stage = shot
    local_dir, _ = local_render
    bake, w1, w2 = services
    monkeypatch.setenv("POINTSSS_TOKEN", TOKEN)
    code = cli_main(["render", stage, "--frames", "2", "--tiles", "2x2", "--out", str(root / "cli"),
                     "--bake-service", bake.address, "--workers", f"{w1.address},{w2.address}",
                     "--resolution", "32x24", "--camera", CAMERA, "--spacing", "0.1", "--no-time-metadata"])
    assert code == 0, capsys.readouterr().err
    assert (root / "cli" / "shot.0002.exr").read_bytes() == (local_dir / "shot.0002.exr").read_bytes()
    monkeypatch.setenv("POINTSSS_TOKEN", "not-the-token")
    code = cli_main(["render", stage, "--frames", "2", "--tiles", "2x2", "--out", str(root / "cli2"),
                     "--bake-service", bake.address, "--workers", w1.address,
                     "--resolution", "32x24", "--camera", CAMERA])
    assert code == 7  # UnauthenticatedError's exit code
    assert "wrong token" in capsys.readouterr().err


def test_cloud_cache_is_a_bounded_lru(local_render):
    from pointsss.services.evaluate.cache import CloudCache

    local_dir, _ = local_render
    c1, c2 = local_dir / "clouds" / "0001", local_dir / "clouds" / "0002"
    cache = CloudCache(capacity=1)
    first = cache.get(c1)
    assert cache.get(c1) is first and cache.loads == 1  # a hit loads nothing
    second = cache.get(c2)
    assert len(cache) == 1 and cache.loads == 2 and second["manifest"]["frame"] == 2
    assert cache.get(c1) is not first and cache.loads == 3  # c1 was evicted
    assert first["cloud"].n_points == second["cloud"].n_points > 0
    with pytest.raises(InputError):
        CloudCache(capacity=0)
