"""Shared-secret tokens and TLS for the pointsss services.

A client sends ``authorization: Bearer <token>`` in the call metadata, once.
A server started with a token refuses any other call with UNAUTHENTICATED:
no token, a wrong one, or more than one ``authorization`` entry.
Health checks are exempt, so that orchestrators (docker, Kubernetes) can probe
a server without the secret.
"""

from __future__ import annotations

import hmac
import os
from pathlib import Path
from typing import Any, Callable

import grpc

from pointsss.errors import InputError, NotFoundError

TOKEN_ENV = "POINTSSS_TOKEN"
METADATA_KEY = "authorization"
_EXEMPT_PREFIX = "/grpc.health.v1.Health/"


def load_token(token_file: str | os.PathLike[str] | None = None, *, env: bool = True) -> str | None:
    """The shared secret: from ``token_file`` (first line) or else $POINTSSS_TOKEN."""
    if token_file:
        path = Path(token_file)
        try:
            text = path.read_text(encoding="utf-8").strip()
        except FileNotFoundError as err:
            raise NotFoundError(f"token file {path} does not exist") from err
        except OSError as err:
            raise InputError(f"cannot read token file {path}: {err.strerror}") from err
        if not text:
            raise InputError(f"token file {path} is empty: write the shared secret in it")
        return text.splitlines()[0].strip()
    if env:
        value = os.environ.get(TOKEN_ENV, "").strip()
        return value or None
    return None


def call_metadata(token: str | None) -> tuple[tuple[str, str], ...]:
    return ((METADATA_KEY, f"Bearer {token}"),) if token else ()


def _deny(message: str) -> grpc.RpcMethodHandler:
    def handler(request: Any, context: grpc.ServicerContext) -> Any:
        context.abort(grpc.StatusCode.UNAUTHENTICATED, message)

    return grpc.unary_unary_rpc_method_handler(handler)


class TokenInterceptor(grpc.ServerInterceptor):
    """Refuses calls whose bearer token is not the server's."""

    def __init__(self, token: str) -> None:
        self._expected = f"Bearer {token}".encode()

    def intercept_service(self, continuation: Callable[[grpc.HandlerCallDetails], grpc.RpcMethodHandler],
                          handler_call_details: grpc.HandlerCallDetails) -> grpc.RpcMethodHandler:
        if handler_call_details.method.startswith(_EXEMPT_PREFIX):
            return continuation(handler_call_details)
        sent = [value.encode() if isinstance(value, str) else value
                for key, value in handler_call_details.invocation_metadata or () if key.lower() == METADATA_KEY]
        if len(sent) > 1:
            return _deny(f"{len(sent)} authorization headers: send the shared secret once, as one "
                         "'authorization: Bearer <token>'")
        if sent and hmac.compare_digest(sent[0], self._expected):
            return continuation(handler_call_details)
        reason = "wrong token" if sent else "no token"
        return _deny(f"{reason}: send the shared secret as 'authorization: Bearer <token>' "
                     f"(pointsss clients read --token-file or ${TOKEN_ENV})")


def server_credentials(cert: str | None, key: str | None) -> grpc.ServerCredentials | None:
    if not cert and not key:
        return None
    if not (cert and key):
        raise InputError("TLS needs both --tls-cert and --tls-key")
    try:
        return grpc.ssl_server_credentials([(Path(key).read_bytes(), Path(cert).read_bytes())])
    except FileNotFoundError as err:
        raise NotFoundError(f"TLS file {err.filename} does not exist") from err


def channel_credentials(ca: str | None) -> grpc.ChannelCredentials:
    root = Path(ca).read_bytes() if ca else None
    return grpc.ssl_channel_credentials(root_certificates=root)
