"""What a service may touch: file roots and request sizes.

Every stage, cloud and output path a request names is resolved (symlinks
followed) and must lie inside one of the server's roots; relative paths are
taken from the first root. Anything else is refused with PERMISSION_DENIED.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

from pointsss.errors import InputError, PermissionDeniedError

DEFAULT_MAX_REQUEST_MB = 64.0


class Roots:
    """The folders a server reads stages and clouds from and writes into."""

    def __init__(self, roots: Iterable[str | os.PathLike[str]] | None = None) -> None:
        given = [Path(r) for r in (roots or [])] or [Path.cwd()]
        self.roots = [Path(os.path.realpath(r)) for r in given]
        for given_root, real in zip(given, self.roots):
            if not real.is_dir():
                raise InputError(f"root {given_root} is not a directory: create it or pass another --root")

    def resolve(self, path: str, what: str = "path") -> Path:
        """The real absolute path of ``path``, or PermissionDeniedError when outside the roots."""
        if not path:
            raise InputError(f"{what} is empty")
        if "\x00" in path:
            raise InputError(f"{what} holds a NUL byte")
        raw = Path(path)
        joined = raw if raw.is_absolute() else self.roots[0] / raw
        real = Path(os.path.realpath(joined))
        for root in self.roots:
            if real == root or real.is_relative_to(root):
                return real
        raise PermissionDeniedError(
            f"{what} {path!r} resolves to {real}, outside the roots this service may use "
            f"({', '.join(str(r) for r in self.roots)}): pass a path inside them or start the server with --root")


def max_message_bytes(max_request_mb: float | None) -> int:
    mb = DEFAULT_MAX_REQUEST_MB if max_request_mb is None else float(max_request_mb)
    if not mb > 0:
        raise InputError(f"--max-request-mb must be positive, got {max_request_mb}")
    return int(mb * 1024 * 1024)
