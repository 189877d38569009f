"""Frame file names: a husk-like output pattern with frame padding.

A pattern names the frame EXR inside the output folder. It holds exactly one
frame token and may hold the shot:

    $F        the frame number, unpadded            sh010.$F.exr      -> sh010.7.exr
    $F4       padded to 4 characters (1-9 digits)   sh010.$F4.exr     -> sh010.0007.exr
    {frame}   as $F;  {frame:04d} as $F4            sh010.{frame:04d}.exr
    {shot}    the shot name (--shot, else the stage's file name up to its first dot)

The default is ``{shot}.$F4.exr`` (``sh010.1001.exr``). Negative frames keep
the minus sign inside the padding, as printf's ``%04d``, Houdini's ``$F4`` and
Python's ``{:04d}`` all do: frame -1 with ``$F4`` is ``sh010.-001.exr``. A
pattern is a file name, not a path: no ``/``, no ``..``, and it ends in
``.exr``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from .errors import InputError

DEFAULT_PATTERN = "{shot}.$F4.exr"
#: The widest padding a pattern may ask for.
MAX_PADDING = 9

_TOKEN = re.compile(r"\$F(\d*)(?![A-Za-z_])|\{frame(?::0(\d+)d)?\}")


def shot_name(stage_path: str | os.PathLike[str], shot: str | None = None) -> str:
    """``shot`` when given, else the stage file's name up to its first dot (``sh010.usda`` -> ``sh010``)."""
    if shot:
        return str(shot)
    return Path(str(stage_path)).name.split(".")[0] or "shot"


def check_pattern(pattern: str | None, label: str = "--frame-pattern") -> str:
    """The pattern in its canonical ``$F<n>`` spelling, or an InputError naming what is wrong."""
    text = DEFAULT_PATTERN if pattern is None else str(pattern)
    head = f"{label} {text!r}"
    tokens = list(_TOKEN.finditer(text))
    if len(tokens) != 1:
        raise InputError(f"{head} must hold exactly one frame token ($F, $F4 or {{frame:04d}}), it holds "
                         f"{len(tokens)}")
    if "/" in text or "\\" in text or text in (".", "..") or "\0" in text:
        raise InputError(f"{head} must be a file name inside the output folder, with no folder part")
    if not text.lower().endswith(".exr"):
        raise InputError(f"{head} must end in .exr")
    token = tokens[0]
    digits = token.group(1) if token.group(0).startswith("$") else (token.group(2) or "")
    width = int(digits) if digits else 0
    if width > MAX_PADDING:
        raise InputError(f"{head} pads to {width} characters, more than {MAX_PADDING}")
    rest = text[:token.start()] + text[token.end():]
    leftover = re.sub(r"\{shot\}", "", rest)
    if "{" in leftover or "}" in leftover:
        raise InputError(f"{head} has a brace that is not {{shot}}, {{frame}} or {{frame:04d}}")
    if "$F" in leftover:
        raise InputError(f"{head} has a $F token that is not $F or $F<digits>")
    return text[:token.start()] + (f"$F{width}" if width else "$F") + text[token.end():]


def format_frame(pattern: str | None, frame: int, shot: str) -> str:
    """The file name of ``frame`` under ``pattern`` (checked), e.g. ``sh010.-001.exr``."""
    canon = check_pattern(pattern)
    token = _TOKEN.search(canon)
    assert token is not None
    width = int(token.group(1) or 0)
    number = f"{int(frame):0{width}d}" if width else f"{int(frame)}"
    name = canon[:token.start()] + number + canon[token.end():]
    if "/" in shot or "\\" in shot or shot in (".", ".."):
        raise InputError(f"shot name {shot!r} cannot name a file: it has a folder part")
    return name.replace("{shot}", shot)


def frame_path(out_dir: str | os.PathLike[str], stage_path: str | os.PathLike[str], frame: int,
               pattern: str | None = None, shot: str | None = None) -> Path:
    """DIR/<pattern>: by default DIR/<shot>.<frame, 4 digits>.exr (VFX convention, e.g. sh010.1001.exr),
    the shot being ``shot`` or the stage's file name."""
    return Path(out_dir) / format_frame(pattern, frame, shot_name(stage_path, shot))


__all__ = ["DEFAULT_PATTERN", "check_pattern", "format_frame", "frame_path", "shot_name"]
