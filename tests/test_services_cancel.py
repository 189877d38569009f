"""A client that goes away cancels its work on the server."""

from __future__ import annotations

import time

import grpc
import pytest

from pointsss.services._rpc import bake_pb2, bake_pb2_grpc
from pointsss.services.local import spawn
from scenes import make_plane_stage


def test_cancelled_bake_stops_and_leaves_no_cloud(tmp_path):
    stage = make_plane_stage(tmp_path / "big.usda", size=8.0, camera=False)
    with spawn("bake", roots=[tmp_path]) as server:
        with grpc.insecure_channel(server.address) as channel:
            stub = bake_pb2_grpc.BakeServiceStub(channel)
            # 640 k samples: seconds of work, far longer than the cancel takes to arrive
            call = stub.Bake(bake_pb2.BakeRequest(stage_uri=stage, frame=1, cloud_uri="cloud", spacing=0.01))
            first = next(call)
            assert first.HasField("progress")
            call.cancel()
            with pytest.raises(grpc.RpcError) as info:
                next(call)
            assert info.value.code() == grpc.StatusCode.CANCELLED
        deadline = time.monotonic() + 60
        while not any("cancelled by the client" in line for line in server.log):
            assert time.monotonic() < deadline, (server.log[-5:], (tmp_path / "cloud").exists())
            time.sleep(0.05)
        assert any("bake of" in line and "cancelled" in line for line in server.log)
    assert not (tmp_path / "cloud").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".pointsss-tmp-")]


def test_a_frozen_server_fails_the_call_instead_of_hanging_it(tmp_path):
    import os
    import signal

    from pointsss.services.client import BakeClient
    from pointsss.services.errors import UnavailableError

    stage = make_plane_stage(tmp_path / "big.usda", size=8.0, camera=False)
    server = spawn("bake", roots=[tmp_path])
    frozen = []

    def freeze(phase, fraction, message):
        if not frozen:  # the call is established and the bake under way: the machine stops answering
            os.kill(server.process.pid, signal.SIGSTOP)
            frozen.append(time.monotonic())

    try:
        with BakeClient(server.address, token="", retries=0, keepalive_s=1.0) as client:
            with pytest.raises(UnavailableError):
                client.bake(stage, 1, "cloud", spacing=0.01, progress=freeze)
        assert frozen and time.monotonic() - frozen[0] < 30
    finally:
        os.kill(server.process.pid, signal.SIGCONT)
        server.kill()
