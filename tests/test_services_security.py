"""Service edges that need no baked cloud: health, tokens, request size, path roots."""

from __future__ import annotations

import os

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from pointsss.errors import InputError, NotFoundError, PermissionDeniedError
from pointsss.services import errors as service_errors
from pointsss.services.client import EvaluateClient, parse_target
from pointsss.services.limits import Roots
from pointsss.services.local import spawn
from pointsss.services.errors import ResourceExhaustedError, UnauthenticatedError

TOKEN = "s3cret-token-for-tests"


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory):
    return tmp_path_factory.mktemp("root")


@pytest.fixture(scope="module")
def server(root):
    with spawn("evaluate", roots=[root], token=TOKEN, args=["--max-request-mb", "1"]) as srv:
        yield srv


def _points(m: int):
    rng = np.random.default_rng(1)
    return (rng.normal(size=(m, 3)), np.tile(np.float32([0, 0, 1]), (m, 1)), np.ones((m, 3), np.float32))


def test_health_is_serving_without_token(server):
    with grpc.insecure_channel(server.address) as ch:
        reply = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=""), timeout=5)
        assert reply.status == health_pb2.HealthCheckResponse.SERVING
        named = health_pb2_grpc.HealthStub(ch).Check(
            health_pb2.HealthCheckRequest(service="pointsss.rpc.v1.EvaluateService"), timeout=5)
        assert named.status == health_pb2.HealthCheckResponse.SERVING


def test_server_binds_loopback_only(server):
    assert server.host == "127.0.0.1"


@pytest.mark.parametrize("token", [None, "wrong-token"])
def test_wrong_or_missing_token_is_unauthenticated(server, token):
    env_token = os.environ.pop("POINTSSS_TOKEN", None)
    try:
        with EvaluateClient(server.address, token=token or "") as client:
            with pytest.raises(UnauthenticatedError) as info:
                client.evaluate_points("cloud", *_points(4))
    finally:
        if env_token is not None:
            os.environ["POINTSSS_TOKEN"] = env_token
    assert info.value.grpc_status == grpc.StatusCode.UNAUTHENTICATED
    assert ("wrong token" if token else "no token") in str(info.value)


def test_right_token_reaches_the_servicer(server):
    with EvaluateClient(server.address, token=TOKEN) as client:
        with pytest.raises(NotFoundError) as info:
            client.evaluate_points("no-such-cloud", *_points(4))
    assert info.value.grpc_status == grpc.StatusCode.NOT_FOUND
    assert "no-such-cloud" in str(info.value)


def test_oversized_request_is_resource_exhausted(server):
    # 100k points = 2.4 MB of positions alone, over the 1 MB cap.
    with EvaluateClient(server.address, token=TOKEN) as client:
        with pytest.raises(ResourceExhaustedError) as info:
            client.evaluate_points("cloud", *_points(100_000))
    assert info.value.grpc_status == grpc.StatusCode.RESOURCE_EXHAUSTED


@pytest.mark.parametrize("path", ["../outside", "/etc", "sub/../../outside", "link-out/x"])
def test_paths_outside_roots_are_permission_denied(server, root, tmp_path_factory, path):
    outside = tmp_path_factory.mktemp("outside")
    link = root / "link-out"
    if not link.exists():
        link.symlink_to(outside, target_is_directory=True)
    with EvaluateClient(server.address, token=TOKEN) as client:
        with pytest.raises(PermissionDeniedError) as info:
            client.evaluate_points(path, *_points(4))
    assert info.value.grpc_status == grpc.StatusCode.PERMISSION_DENIED
    assert "outside the roots" in str(info.value)


def test_tile_paths_outside_roots_are_permission_denied(server, root):
    with EvaluateClient(server.address, token=TOKEN) as client:
        with pytest.raises(PermissionDeniedError):
            client.evaluate_tile("shot.usda", 1, "cloud", 0, (1, 1), "/tmp/../etc/tile.exr")


def test_bad_arrays_are_invalid_argument(server):
    pos, nrm, irr = _points(4)
    with EvaluateClient(server.address, token=TOKEN) as client:
        with pytest.raises(InputError) as info:
            client.evaluate_points("cloud", pos, nrm[:3], irr)
    assert info.value.grpc_status == grpc.StatusCode.INVALID_ARGUMENT
    assert "normals" in str(info.value)


def test_unavailable_is_retried_then_raised():
    with EvaluateClient("127.0.0.1:1", token=TOKEN, retries=2, backoff_s=0.01) as client:
        with pytest.raises(service_errors.UnavailableError):
            client.evaluate_points("cloud", *_points(2))


def test_roots_resolve(tmp_path):
    (tmp_path / "a").mkdir()
    roots = Roots([tmp_path])
    assert roots.resolve("a/b.usd") == tmp_path.resolve() / "a" / "b.usd"
    assert roots.resolve(str(tmp_path / "a")) == tmp_path.resolve() / "a"
    for bad in ("..", "a/../../x", "/"):
        with pytest.raises(PermissionDeniedError):
            roots.resolve(bad)


def test_parse_target():
    assert parse_target("7000") == "127.0.0.1:7000"
    assert parse_target("render01:50051") == "render01:50051"
    for bad in ("host", "host:", ":80", "host:99999"):
        with pytest.raises(InputError):
            parse_target(bad)


def test_tls_server_answers_tls_clients_only(tmp_path):
    import shutil
    import subprocess

    from pointsss.services.healthcheck import check

    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("openssl is needed to make a test certificate")
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run([openssl, "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert),
                    "-days", "1", "-subj", "/CN=localhost", "-addext", "subjectAltName=IP:127.0.0.1,DNS:localhost"],
                   check=True, capture_output=True)
    with spawn("evaluate", roots=[tmp_path], args=["--tls-cert", str(cert), "--tls-key", str(key)],
               tls_ca=str(cert)) as srv:
        assert check(srv.address, tls_ca=str(cert))
        assert not check(srv.address, timeout_s=1.0)  # plaintext is refused
        with EvaluateClient(srv.address, token="", tls_ca=str(cert)) as client:
            with pytest.raises(NotFoundError):
                client.evaluate_points("no-cloud", *_points(2))
        with EvaluateClient(srv.address, token="", retries=0) as plain:
            with pytest.raises(service_errors.UnavailableError):
                plain.evaluate_points("no-cloud", *_points(2))


def test_no_generated_code_in_the_source_tree():
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    generated = [p for base in ("python", "services", "proto", "cli") for p in (repo / base).rglob("*_pb2*.py*")]
    assert generated == [], "gRPC code is generated at build time, never kept in the source tree"
