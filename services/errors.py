"""pointsss errors <-> gRPC status codes.

A server aborts with the status code named by the error class's
``grpc_code`` and sends the class name in the trailing metadata
``pointsss-error``; the client raises the same class again.
"""

from __future__ import annotations

from typing import NoReturn

import grpc

from pointsss import errors as _errors

ERROR_METADATA_KEY = "pointsss-error"

# Classes a client may rebuild, by name.
_CLASSES: dict[str, type[_errors.PointsssError]] = {
    cls.__name__: cls
    for cls in vars(_errors).values()
    if isinstance(cls, type) and issubclass(cls, _errors.PointsssError)
}


class ServiceError(_errors.PointsssError):
    """A service answered with a status that no pointsss error explains."""

    exit_code = 8

    def __init__(self, message: str, code: grpc.StatusCode | None = None) -> None:
        super().__init__(message)
        self.code = code


class UnauthenticatedError(_errors.PointsssError, PermissionError):
    """The service refused the token (wrong or missing shared secret)."""

    exit_code = 7
    grpc_code = "UNAUTHENTICATED"


class ResourceExhaustedError(_errors.InputError):
    """The request was over the service's size limit, or the service is full."""

    grpc_code = "RESOURCE_EXHAUSTED"


class ServerBusyError(ResourceExhaustedError):
    """The server already runs as many calls as it takes (``--threads``): retry later or elsewhere."""


class UnavailableError(ServiceError):
    """No service answered at the address (down, restarting, unreachable)."""

    grpc_code = "UNAVAILABLE"


class CancelledError(ServiceError):
    """The call was cancelled."""

    grpc_code = "CANCELLED"


_CLASSES.update({c.__name__: c for c in (ServiceError, UnauthenticatedError, ResourceExhaustedError,
                                         ServerBusyError, UnavailableError, CancelledError)})

# Status code -> the class a client raises when no class name came back.
_BY_CODE: dict[grpc.StatusCode, type[_errors.PointsssError]] = {
    grpc.StatusCode.INVALID_ARGUMENT: _errors.InputError,
    grpc.StatusCode.NOT_FOUND: _errors.NotFoundError,
    grpc.StatusCode.FAILED_PRECONDITION: _errors.OutputError,
    grpc.StatusCode.DATA_LOSS: _errors.CloudError,
    grpc.StatusCode.PERMISSION_DENIED: _errors.PermissionDeniedError,
    grpc.StatusCode.UNAUTHENTICATED: UnauthenticatedError,
    grpc.StatusCode.RESOURCE_EXHAUSTED: ResourceExhaustedError,
    grpc.StatusCode.UNAVAILABLE: UnavailableError,
    grpc.StatusCode.CANCELLED: CancelledError,
}


def status_code(err: BaseException) -> grpc.StatusCode:
    """The status code a server answers ``err`` with."""
    if isinstance(err, _errors.PointsssError):
        return getattr(grpc.StatusCode, err.grpc_code, grpc.StatusCode.INTERNAL)
    from ._work import Cancelled

    if isinstance(err, Cancelled):
        return grpc.StatusCode.CANCELLED
    if isinstance(err, FileNotFoundError):
        return grpc.StatusCode.NOT_FOUND
    if isinstance(err, PermissionError):
        return grpc.StatusCode.PERMISSION_DENIED
    if isinstance(err, (ValueError, TypeError)):
        return grpc.StatusCode.INVALID_ARGUMENT
    if isinstance(err, MemoryError):
        return grpc.StatusCode.RESOURCE_EXHAUSTED
    return grpc.StatusCode.INTERNAL


def abort(context: grpc.ServicerContext, err: BaseException) -> NoReturn:
    """End the call with the status of ``err``; never returns."""
    if context.code() not in (None, grpc.StatusCode.OK):  # ``err`` is gRPC's own abort: keep its status
        raise err
    code = status_code(err)
    name = type(err).__name__ if isinstance(err, _errors.PointsssError) else ""
    if name:
        context.set_trailing_metadata(((ERROR_METADATA_KEY, name),))
    message = str(err) or type(err).__name__
    if code == grpc.StatusCode.INTERNAL:
        message = f"internal error: {type(err).__name__}: {message}"
    context.abort(code, message)
    raise AssertionError("unreachable")  # context.abort raises


def from_rpc_error(err: grpc.RpcError, what: str = "") -> _errors.PointsssError:
    """The typed pointsss exception for a failed call."""
    code = err.code() if hasattr(err, "code") else None
    details = (err.details() if hasattr(err, "details") else None) or str(err)
    name = ""
    trailing = err.trailing_metadata() if hasattr(err, "trailing_metadata") else None
    for key, value in trailing or ():
        if key == ERROR_METADATA_KEY:
            name = value if isinstance(value, str) else value.decode()
    cls = _CLASSES.get(name) or _BY_CODE.get(code) or ServiceError  # type: ignore[arg-type]
    prefix = f"{what}: " if what else ""
    if issubclass(cls, ServiceError):
        exc: _errors.PointsssError = cls(f"{prefix}{details}", code)
    else:
        exc = cls(f"{prefix}{details}")
    exc.grpc_status = code  # type: ignore[attr-defined]
    return exc
