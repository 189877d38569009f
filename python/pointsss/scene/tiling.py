"""Parsing image sizes and tilings (``1920x1080``, ``4x2``): plain Python, so that
a farm task can check its arguments before it loads numpy or USD.
pointsss.scene.camera re-exports both."""

from __future__ import annotations

from ..errors import InputError


def parse_resolution(text: str | tuple[int, int] | list[int]) -> tuple[int, int]:
    """``"1920x1080"`` (or a pair) -> (1920, 1080); a clear error otherwise."""
    if isinstance(text, (tuple, list)):
        parts = list(text)
    else:
        parts = str(text).lower().replace("*", "x").split("x")
    try:
        w, h = (int(p) for p in parts)
    except (TypeError, ValueError):
        raise InputError(f"resolution {text!r} is not WIDTHxHEIGHT, e.g. 1920x1080") from None
    if w < 1 or h < 1:
        raise InputError(f"resolution {text!r} must be at least 1x1 pixels")
    return w, h


def parse_tiles(text: str | tuple[int, int] | list[int]) -> tuple[int, int]:
    """``"4x2"`` -> (4 columns, 2 rows)."""
    if isinstance(text, (tuple, list)):
        parts = list(text)
    else:
        parts = str(text).lower().split("x")
    try:
        c, r = (int(p) for p in parts)
    except (TypeError, ValueError):
        raise InputError(f"tiles {text!r} is not COLUMNSxROWS, e.g. 4x2") from None
    if c < 1 or r < 1:
        raise InputError(f"tiles {text!r} must be at least 1x1")
    return c, r
