"""Starting a pointsss gRPC server: bake or evaluate, with health, auth and limits."""

from __future__ import annotations

import os
import signal
import sys
import threading
from concurrent import futures
from dataclasses import dataclass, field
from typing import Iterable

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from pointsss.errors import InputError, OutputError

from ._rpc import bake_pb2, bake_pb2_grpc, evaluate_pb2, evaluate_pb2_grpc
from ._work import log
from .auth import TokenInterceptor, server_credentials
from .calls import HEALTH_THREADS, CallInterceptor
from .limits import Roots, max_message_bytes

KINDS = ("bake", "evaluate")
DEFAULT_HOST = "127.0.0.1"
DEFAULT_GRACE_S = 5.0
LOOPBACK_HOSTS = ("localhost", "127.0.0.1", "::1", "[::1]")
# exit status of a server that had to leave calls running when its grace period ended
EXIT_ABANDONED = 1
SERVICE_NAMES = {
    "bake": bake_pb2.DESCRIPTOR.services_by_name["BakeService"].full_name,
    "evaluate": evaluate_pb2.DESCRIPTOR.services_by_name["EvaluateService"].full_name,
}


@dataclass
class ServerConfig:
    kind: str
    port: int = 0
    host: str = DEFAULT_HOST
    token: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    max_request_mb: float | None = None
    roots: list[str] = field(default_factory=list)
    threads: int = 8
    cache_clouds: int = 4
    grace_s: float = DEFAULT_GRACE_S


@dataclass
class RunningServer:
    server: grpc.Server
    port: int
    kind: str
    health: health.HealthServicer
    servicer: object
    calls: CallInterceptor

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def stop(self, grace: float | None = 1.0) -> bool:
        """Stop taking calls, give running ones ``grace`` seconds, then cancel them.

        Returns whether every call had ended one second after the grace;
        a handler that ignores its cancellation is left running."""
        self.health.enter_graceful_shutdown()
        wait = None if grace is None else float(grace) + 1.0
        self.server.stop(grace).wait(wait)
        return self.calls.calls.wait_idle(1.0 if wait is not None else None)  # type: ignore[arg-type]


def start_server(config: ServerConfig) -> RunningServer:
    """Build, bind and start a server; returns once it accepts calls."""
    if config.kind not in KINDS:
        raise InputError(f"unknown service {config.kind!r}: choose one of {', '.join(KINDS)}")
    if not 0 <= config.port <= 65535:
        raise InputError(f"--port must be in 0..65535, got {config.port}")
    roots = Roots(config.roots)
    limit = max_message_bytes(config.max_request_mb)
    if config.threads < 1:
        raise InputError(f"--threads must be at least 1, got {config.threads}")
    calls = CallInterceptor(config.kind, config.threads)
    interceptors: list[grpc.ServerInterceptor] = [calls]
    if config.token:
        interceptors.append(TokenInterceptor(config.token))
    options = [("grpc.max_receive_message_length", limit),
               ("grpc.max_send_message_length", max(limit, 256 * 1024 * 1024)),
               ("grpc.so_reuseport", 0),
               # clients ping during long calls to notice a dead server: allow it
               ("grpc.keepalive_permit_without_calls", 1),
               ("grpc.http2.min_ping_interval_without_data_ms", 1000),
               ("grpc.http2.max_ping_strikes", 0)]
    # threads beyond the calls' own: health checks are answered while every call is busy or stuck
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=config.threads + HEALTH_THREADS,
                                                    thread_name_prefix=f"pointsss-{config.kind}"),
                         interceptors=interceptors, options=options)
    from pointsss.scene.layers import prepare_usd

    prepare_usd()  # before the first call: calls never initialise USD at once from several threads
    servicer: object
    if config.kind == "bake":
        from .bake.servicer import BakeServicer

        servicer = BakeServicer(roots)
        bake_pb2_grpc.add_BakeServiceServicer_to_server(servicer, server)
    else:
        from .evaluate.cache import CloudCache
        from .evaluate.servicer import EvaluateServicer

        servicer = EvaluateServicer(roots, CloudCache(config.cache_clouds))
        evaluate_pb2_grpc.add_EvaluateServiceServicer_to_server(servicer, server)
    health_servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    address = f"{config.host}:{config.port}"
    credentials = server_credentials(config.tls_cert, config.tls_key)
    try:
        port = server.add_secure_port(address, credentials) if credentials else server.add_insecure_port(address)
    except RuntimeError as err:
        raise OutputError(f"cannot listen on {address}: {err}") from err
    if port == 0:
        raise OutputError(f"cannot listen on {address}: the port is taken or the host is not local")
    server.start()
    for name in ("", SERVICE_NAMES[config.kind]):
        health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    return RunningServer(server, port, config.kind, health_servicer, servicer, calls)


def exposure_warnings(config: ServerConfig) -> list[str]:
    """What is unsafe about serving ``config`` beyond this machine."""
    if config.host.strip().lower() in LOOPBACK_HOSTS or config.host.startswith("127."):
        return []
    out = []
    if not config.token:
        out.append(f"WARNING: serving on {config.host} without a token: anyone who can reach this server "
                   "may read and write under its roots (pass --token-file or set $POINTSSS_TOKEN)")
    if not config.tls_cert:
        out.append(f"WARNING: serving on {config.host} without TLS: tokens and data cross the network in "
                   "the clear (pass --tls-cert and --tls-key)")
    return out


def serve_forever(config: ServerConfig, *, ready: "Iterable[object] | None" = None) -> int:
    """Run until SIGINT/SIGTERM; prints one line with the address when ready.

    On the first signal the server stops taking calls and gives running ones
    ``config.grace_s`` seconds; calls still running then are cancelled, and
    the process exits even if a handler does not stop (status 1, after a log
    line). A second signal exits at once (130).
    """
    if not config.grace_s >= 0:
        raise InputError(f"--grace must be >= 0 seconds, got {config.grace_s}")
    running = start_server(config)
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        if stop.is_set():
            log("second signal: exiting now", kind=config.kind)
            os._exit(130)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    for line in exposure_warnings(config):
        log(line, kind=config.kind)
    scheme = "tls" if config.tls_cert else "insecure"
    print(f"pointsss {config.kind} service listening on {config.host}:{running.port} ({scheme}"
          f"{', token' if config.token else ''}; roots: {', '.join(str(r) for r in Roots(config.roots).roots)})",
          flush=True)
    stop.wait()
    log(f"stopping: {running.calls.running} call(s) running, {config.grace_s:g} s grace", kind=config.kind)
    if running.stop(grace=config.grace_s):
        log("stopped", kind=config.kind)
        # every call has ended and every output was synced by its writer: exit now, without waiting on
        # the interpreter's shutdown of gRPC's and the executors' threads (which can hang on a loaded machine)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
    log(f"{running.calls.running} call(s) still running after the {config.grace_s:g} s grace: exiting without "
        "them", kind=config.kind)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(EXIT_ABANDONED)
