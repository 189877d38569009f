"""Services under faults, against real `pointsss serve` processes on loopback:
a worker killed mid-request, a client that disconnects (deadline), a slow
client, and a bake server restarted during a job. Each ends with the job
complete (and its output verified) or with a clear, retryable error, and
never with a partial output under the final name.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import grpc
import pytest

from pointsss.cloud.store import open_cloud
from pointsss.services.client import BakeClient, EvaluateClient
from pointsss.services.errors import ServiceError, UnavailableError
from pointsss.services.local import spawn

from scenes import make_plane_stage

CAMERA = "/World/Camera"
# a tile that takes many seconds: the faults land while it runs
LONG_TILE = {"resolution": [1536, 1536], "spp": 4, "camera": CAMERA}


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    import pointsss

    base = tmp_path_factory.mktemp("faults")
    stage = make_plane_stage(base / "plane.usda", size=2.0)
    cloud = base / "cloud"
    ref = pointsss.bake(stage, 1, cloud, spacing=0.1, seed=1, camera=CAMERA)
    return {"base": base, "stage": stage, "cloud": cloud, "manifest_id": ref.manifest["id"]}


def _long_tile_in_thread(client: EvaluateClient, shot, out: Path) -> tuple[threading.Thread, dict]:
    box: dict = {}

    def go() -> None:
        try:
            box["stats"] = client.evaluate_tile(shot["stage"], 1, shot["cloud"], 0, (1, 1), out, **LONG_TILE)
        except Exception as err:  # noqa: BLE001 - judged by the test
            box["error"] = err

    th = threading.Thread(target=go)
    th.start()
    return th, box


def _wait_for(pred, timeout_s: float = 60.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return False


def test_worker_killed_mid_request_is_a_clear_retryable_error_and_leaves_no_tile(shot):
    out = shot["base"] / "killed" / "tile.0.exr"
    with spawn("evaluate", roots=[shot["base"]]) as worker:
        client = EvaluateClient(worker.address, token="", retries=0)
        try:
            th, box = _long_tile_in_thread(client, shot, out)
            # the worker has read the stage and the cloud and is shading
            assert _wait_for(lambda: worker.process.poll() is None and (out.parent.exists() or th.is_alive()))
            time.sleep(1.0)
            assert th.is_alive(), "the long tile finished before the fault: make LONG_TILE larger"
            worker.kill()
            th.join(timeout=60)
        finally:
            client.close()
    err = box.get("error")
    assert isinstance(err, UnavailableError), repr(err)
    assert err.code == grpc.StatusCode.UNAVAILABLE
    assert worker.address in str(err)
    assert not out.exists()


def test_client_that_disconnects_cancels_its_work_and_the_server_carries_on(shot):
    out = shot["base"] / "gone" / "tile.0.exr"
    with spawn("evaluate", roots=[shot["base"]]) as worker:
        with EvaluateClient(worker.address, token="", retries=0, timeout_s=1.5) as impatient:
            with pytest.raises(ServiceError) as info:
                impatient.evaluate_tile(shot["stage"], 1, shot["cloud"], 0, (1, 1), out, **LONG_TILE)
        assert info.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
        gone = time.monotonic()
        # the server notices the caller has gone and stops that work
        assert _wait_for(lambda: any("cancelled by the client" in line for line in worker.log), 60)
        print(f"\nwork stopped {time.monotonic() - gone:.1f} s after the client's deadline")
        assert not out.exists()
        # and answers the next caller in full
        small = shot["base"] / "after" / "tile.0.exr"
        with EvaluateClient(worker.address, token="", retries=0) as client:
            stats = client.evaluate_tile(shot["stage"], 1, shot["cloud"], 0, (2, 2), small,
                                         resolution=[32, 32], camera=CAMERA)
        assert stats["kind"] == "tile" and small.is_file()


def test_slow_client_reading_bake_progress_still_gets_the_whole_result(shot):
    seen = []

    def slow(phase: str, fraction: float, message: str) -> None:
        seen.append(phase)
        time.sleep(0.15)  # a client that reads its stream slowly

    out = shot["base"] / "slow" / "cloud"
    with spawn("bake", roots=[shot["base"]]) as server:
        with BakeClient(server.address, token="", retries=0) as client:
            r = client.bake(shot["stage"], 1, out, spacing=0.1, seed=1, camera=CAMERA, progress=slow)
    assert len(seen) >= 3
    assert r.manifest_id == shot["manifest_id"]
    open_cloud(out).verify()


def test_bake_server_restarted_during_a_job_the_retried_bake_completes(shot):
    out = shot["base"] / "restarted" / "cloud"
    first = spawn("bake", roots=[shot["base"]])
    port = first.port
    state: dict = {"restarted": None}

    def restart() -> None:
        first.kill()
        time.sleep(0.3)
        state["restarted"] = spawn("bake", roots=[shot["base"]], args=["--port", str(port)])

    restarter: list[threading.Thread] = []

    def on_progress(phase: str, fraction: float, message: str) -> None:
        if not restarter:  # the first event: the job is running on the first server
            th = threading.Thread(target=restart)
            th.start()
            restarter.append(th)
            th.join()

    try:
        with BakeClient(first.address, token="", retries=8, backoff_s=0.25) as client:
            r = client.bake(shot["stage"], 1, out, spacing=0.1, seed=1, camera=CAMERA, progress=on_progress)
        assert restarter, "the bake gave no progress before its result"
        assert first.process.returncode is not None  # the first server really died
        assert r.manifest_id == shot["manifest_id"]
        store = open_cloud(out)
        store.verify()
        assert store.manifest["id"] == shot["manifest_id"]
    finally:
        first.stop()
        if state["restarted"] is not None:
            state["restarted"].stop()


def test_no_server_at_all_is_a_clear_retryable_error(shot):
    with BakeClient("127.0.0.1:1", token="", retries=2, backoff_s=0.01) as client:
        with pytest.raises(UnavailableError) as info:
            client.bake(shot["stage"], 1, shot["base"] / "nowhere", spacing=0.1)
    assert "127.0.0.1:1" in str(info.value)
    assert not (shot["base"] / "nowhere").exists()


def test_only_worker_restarted_during_a_render_fails_retryably_then_the_rerun_matches_local(shot, tmp_path):
    """`pointsss render --workers` with its one worker killed after the bake:
    the render ends with a clear, retryable UnavailableError; with the worker
    restarted on the same port, re-running the render completes and gives the
    same frame, byte for byte, as the in-process render."""
    from pointsss.shot.render import render
    from pointsss.services.client import render_via_services

    settings = {"camera": CAMERA, "resolution": (32, 32), "spacing": 0.1, "seed": 1, "time_metadata": False}
    local = render(shot["stage"], "1", tmp_path / "local", tiles=(2, 2), jobs=1, **settings)
    out = shot["base"] / "restart-render"
    with spawn("bake", roots=[shot["base"]]) as baker:
        worker = spawn("evaluate", roots=[shot["base"]])
        port = worker.port
        try:
            def kill_after_bake(what: str, done: int, total: int) -> None:
                if what.startswith("bake") and worker.process.poll() is None:
                    worker.kill()

            with pytest.raises(UnavailableError) as info:
                render_via_services(shot["stage"], "1", out, bake_service=baker.address, workers=[worker.address],
                                    tiles=(2, 2), token="", progress=kill_after_bake, **settings)
            assert "unavailable" in str(info.value) and "re-run" in str(info.value)
            assert not (out / "plane.0001.exr").exists()
            worker = spawn("evaluate", roots=[shot["base"]], args=["--port", str(port)])
            frames = render_via_services(shot["stage"], "1", out, bake_service=baker.address,
                                         workers=[worker.address], tiles=(2, 2), token="", **settings)
        finally:
            worker.stop()
    assert frames[0].read_bytes() == local[0].read_bytes()
