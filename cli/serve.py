"""``pointsss serve bake|evaluate --port P``: run a gRPC service until stopped."""

from __future__ import annotations

import argparse

from pointsss import limits


def register(subparsers: "argparse._SubParsersAction[argparse.ArgumentParser]") -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "serve", help="run the bake service or an evaluation worker as a gRPC server",
        description="Run the bake service or an evaluation worker as a long-lived gRPC server "
                    "(contracts: proto/pointsss/rpc/v1). Standard gRPC health checking is served too.")
    p.add_argument("service", choices=["bake", "evaluate"], help="which service to run")
    p.add_argument("--port", type=limits.arg("port"), required=True, help="TCP port to listen on (0: any free port)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1; 0.0.0.0 or [::] to serve other machines)")
    p.add_argument("--token-file", default=None,
                   help="file holding the shared secret clients must send (default: $POINTSSS_TOKEN, else none)")
    p.add_argument("--tls-cert", default=None, help="PEM certificate chain for TLS")
    p.add_argument("--tls-key", default=None, help="PEM private key for TLS")
    p.add_argument("--max-request-mb", type=limits.arg("max_request_mb"), default=None,
                   help="largest request accepted, in MB (default 64); larger ones get RESOURCE_EXHAUSTED")
    p.add_argument("--root", action="append", default=None, metavar="DIR",
                   help="folder the service may read stages and clouds from and write into (repeatable; "
                        "default: the working directory); relative request paths are taken from the first")
    p.add_argument("--threads", type=limits.arg("server_threads"), default=8,
                   help="concurrent calls: how many calls are served at once (default 8), not the threads of one "
                        "call; one more gets RESOURCE_EXHAUSTED. Health checks have threads of their own")
    p.add_argument("--grace", type=limits.arg("grace"), default=5.0, metavar="SECONDS",
                   help="on SIGTERM/SIGINT, how long running calls may go on before they are cancelled and "
                        "the server exits (default 5)")
    p.add_argument("--cache-clouds", type=limits.arg("cache_clouds"), default=4,
                   help="evaluate: clouds kept open for EvaluatePoints (LRU, default 4)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from pointsss.services.auth import load_token
    from pointsss.services.server import ServerConfig, serve_forever

    config = ServerConfig(kind=args.service, port=args.port, host=args.host,
                          token=load_token(args.token_file), tls_cert=args.tls_cert, tls_key=args.tls_key,
                          max_request_mb=args.max_request_mb, roots=list(args.root or []), threads=args.threads,
                          cache_clouds=args.cache_clouds, grace_s=args.grace)
    return serve_forever(config)
