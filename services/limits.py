"""What a service may touch: file roots and request sizes.

Every stage, cloud and output path a request names is resolved (symlinks
followed) and must lie inside one of the server's roots; relative paths are
taken from the first root. Anything else is refused with PERMISSION_DENIED.
The refusal names the path as the request wrote it, never where it leads, so
that it tells nothing about files outside the roots.

Requests are bounded before any of their content is used (INVALID_ARGUMENT):

- a path field: at most ``MAX_PATH_BYTES`` bytes (UTF-8), each of its
  components at most ``MAX_NAME_BYTES``;
- ``settings_json``: at most ``MAX_SETTINGS_BYTES`` bytes, nested at most
  ``MAX_SETTINGS_DEPTH`` deep, with at most ``MAX_SETTINGS_ITEMS`` values in all;
- any other string field: at most ``MAX_STRING_BYTES`` bytes;
- a repeated field (an array's shape): at most ``MAX_REPEATED`` entries.

The whole message is bounded by ``--max-request-mb`` (RESOURCE_EXHAUSTED).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Iterable

from pointsss.errors import InputError, PermissionDeniedError

DEFAULT_MAX_REQUEST_MB = 64.0
MAX_PATH_BYTES = 4096
MAX_NAME_BYTES = 255
MAX_SETTINGS_BYTES = 64 * 1024
MAX_SETTINGS_DEPTH = 16
MAX_SETTINGS_ITEMS = 4096
MAX_STRING_BYTES = 1024
MAX_REPEATED = 8
# request fields that name files, checked as paths
PATH_FIELDS = frozenset({"stage_uri", "cloud_uri", "out_uri", "stats_uri"})
JSON_FIELDS = frozenset({"settings_json"})


def _show(text: str, limit: int = 200) -> str:
    """``text`` quoted for an error message, shortened when long."""
    return repr(text) if len(text) <= limit else f"{text[:limit]!r}... ({len(text)} characters)"


def check_path_text(path: str, what: str = "path") -> None:
    """Refuse an empty, NUL-holding or over-long path before anything resolves it."""
    if not path:
        raise InputError(f"{what} is empty")
    size = len(path.encode("utf-8", "surrogatepass"))
    if size > MAX_PATH_BYTES:
        raise InputError(f"{what} is {size} bytes long, more than the {MAX_PATH_BYTES} a path may have")
    if "\x00" in path:
        raise InputError(f"{what} holds a NUL byte")
    for part in path.split("/"):
        if len(part.encode("utf-8", "surrogatepass")) > MAX_NAME_BYTES:
            raise InputError(f"{what} {_show(path)} has a component longer than {MAX_NAME_BYTES} bytes")


def is_inside(real: Path, roots: Iterable[Path]) -> bool:
    return any(real == root or real.is_relative_to(root) for root in roots)


class Roots:
    """The folders a server reads stages and clouds from and writes into."""

    def __init__(self, roots: Iterable[str | os.PathLike[str]] | None = None) -> None:
        given = [Path(r) for r in (roots or [])] or [Path.cwd()]
        self.roots = [Path(os.path.realpath(r)) for r in given]
        for given_root, real in zip(given, self.roots):
            if not real.is_dir():
                raise InputError(f"root {given_root} is not a directory: create it or pass another --root")

    def contains(self, real: Path) -> bool:
        """Is the real (symlink-free, absolute) path ``real`` inside a root?"""
        return is_inside(real, self.roots)

    def root_of(self, real: Path) -> Path:
        """The root holding ``real`` (the deepest, when roots nest)."""
        inside = [r for r in self.roots if real == r or real.is_relative_to(r)]
        if not inside:
            raise self.denied(str(real), "path")
        return max(inside, key=lambda r: len(r.parts))

    def denied(self, path: str, what: str) -> PermissionDeniedError:
        return PermissionDeniedError(
            f"{what} {_show(path)} lies outside the roots this service may use "
            f"({', '.join(str(r) for r in self.roots)}): pass a path inside them or start the server with --root")

    def resolve(self, path: str, what: str = "path") -> Path:
        """The real absolute path of ``path``, or PermissionDeniedError when outside the roots."""
        check_path_text(path, what)
        raw = Path(path)
        joined = raw if raw.is_absolute() else self.roots[0] / raw
        real = Path(os.path.realpath(joined))
        if self.contains(real):
            return real
        raise self.denied(path, what)


def _depth_and_items(value: Any) -> tuple[int, int]:
    """Nesting depth and number of values of a parsed JSON value, without recursion."""
    deepest, items = 0, 0
    stack = [(value, 1)]
    while stack:
        node, depth = stack.pop()
        items += 1
        deepest = max(deepest, depth)
        if deepest > MAX_SETTINGS_DEPTH or items > MAX_SETTINGS_ITEMS:
            break
        if isinstance(node, dict):
            stack.extend((v, depth + 1) for v in node.values())
        elif isinstance(node, list):
            stack.extend((v, depth + 1) for v in node)
    return deepest, items


def parse_settings(text: str, what: str = "settings_json") -> dict[str, Any]:
    """A request's settings JSON object, bounded in size, depth and number of values."""
    if not text:
        return {}
    size = len(text.encode("utf-8", "surrogatepass"))
    if size > MAX_SETTINGS_BYTES:
        raise InputError(f"{what} is {size} bytes, more than the {MAX_SETTINGS_BYTES} it may have")
    try:
        value = json.loads(text)
    except RecursionError:
        raise InputError(f"{what} is nested more than {MAX_SETTINGS_DEPTH} deep") from None
    except json.JSONDecodeError as err:
        raise InputError(f"{what} is not JSON: {err}") from err
    if not isinstance(value, dict):
        raise InputError(f"{what} must be a JSON object")
    depth, items = _depth_and_items(value)
    if depth > MAX_SETTINGS_DEPTH:
        raise InputError(f"{what} is nested more than {MAX_SETTINGS_DEPTH} deep")
    if items > MAX_SETTINGS_ITEMS:
        raise InputError(f"{what} holds more than {MAX_SETTINGS_ITEMS} values")
    return value


def check_request(message: Any, prefix: str = "") -> None:
    """Refuse a request whose strings or repeated fields are over the limits above.

    Runs over the fields that are set, before the servicer reads any of them.
    """
    for field, value in message.ListFields():
        name = f"{prefix}{field.name}"
        repeated = field.is_repeated if hasattr(field, "is_repeated") else field.label == field.LABEL_REPEATED
        if repeated:
            if len(value) > MAX_REPEATED:
                raise InputError(f"{name} has {len(value)} entries, more than the {MAX_REPEATED} it may have")
            if field.type == field.TYPE_MESSAGE:
                for item in value:
                    check_request(item, f"{name}.")
        elif field.type == field.TYPE_MESSAGE:
            check_request(value, f"{name}.")
        elif field.type == field.TYPE_STRING:
            if field.name in PATH_FIELDS:
                check_path_text(value, name)
            elif field.name in JSON_FIELDS:
                size = len(value.encode("utf-8", "surrogatepass"))
                if size > MAX_SETTINGS_BYTES:
                    raise InputError(f"{name} is {size} bytes, more than the {MAX_SETTINGS_BYTES} it may have")
            elif len(value) > MAX_STRING_BYTES:
                raise InputError(f"{name} is {len(value)} characters, more than the {MAX_STRING_BYTES} it may have")


def max_message_bytes(max_request_mb: float | None) -> int:
    mb = DEFAULT_MAX_REQUEST_MB if max_request_mb is None else float(max_request_mb)
    if not mb > 0:
        raise InputError(f"--max-request-mb must be positive, got {max_request_mb}")
    return int(mb * 1024 * 1024)
