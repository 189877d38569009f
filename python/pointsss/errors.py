"""The exceptions pointsss raises.

Every error names the thing that is wrong and, where it can, what to do about
it. The CLI prints ``str(err)`` on one line and exits with ``err.exit_code``;
the gRPC servers map each class to a status code (see services/).
"""

from __future__ import annotations


class PointsssError(Exception):
    """Base class of every error pointsss raises on purpose."""

    exit_code = 1
    grpc_code = "INTERNAL"


class InputError(PointsssError, ValueError):
    """A bad argument or array: wrong shape, dtype, NaN, out of range."""

    exit_code = 2
    grpc_code = "INVALID_ARGUMENT"


class StageError(PointsssError):
    """The USD stage cannot be opened or holds nothing pointsss can use."""

    exit_code = 3
    grpc_code = "INVALID_ARGUMENT"


class NotFoundError(PointsssError, FileNotFoundError):
    """A stage, cloud, tile or prim that was asked for does not exist."""

    exit_code = 4
    grpc_code = "NOT_FOUND"


class CloudError(PointsssError):
    """A cloud store is damaged or does not match what was asked for."""

    exit_code = 5
    grpc_code = "DATA_LOSS"


class StaleCloudError(CloudError):
    """The cloud was baked from another stage or frame than the one evaluated."""

    grpc_code = "FAILED_PRECONDITION"


class OutputError(PointsssError, OSError):
    """An output cannot be written (permissions, full disk, bad path)."""

    exit_code = 6
    grpc_code = "FAILED_PRECONDITION"


class PermissionDeniedError(PointsssError, PermissionError):
    """A path lies outside the roots a service is allowed to touch."""

    exit_code = 7
    grpc_code = "PERMISSION_DENIED"


class ResourceError(PointsssError, MemoryError):
    """This machine has too little memory for the work (the ray scene of a shot, an array): run it on
    a node with more, or make the work smaller."""

    exit_code = 9
    grpc_code = "RESOURCE_EXHAUSTED"
