"""Tiles an earlier render of a frame left with another tiling.

A frame re-rendered into the same folder with another tiling (3x3, then 2x2)
overwrites only the tiles whose indices it shares; the others, and their
Stats.1 records, would stay and be counted by ``pointsss report``. Before a
frame's tiles run, ``remove_other_tilings`` deletes them.

Only files pointsss wrote are removed, each recognised twice: by its name
(``tile.<i>.exr``, ``tile.<i>.stats.json``, ``evaluate.<frame>.<i>.json``)
and by its content (a pointsss tile EXR header naming tile ``i`` of a grid; a
valid Stats.1 tile record of tile ``i``; a task record listing such a tile).
A file that fails either test is left alone, whatever its name.
"""

from __future__ import annotations

import contextlib
import json
import re
from pathlib import Path
from typing import Any

from ..resume import Layout, load_record

_TILE_EXR = re.compile(r"^tile\.(\d+)\.exr$")
_TILE_STATS = re.compile(r"^tile\.(\d+)\.stats\.json$")


def _grid(tile: Any, index: int) -> tuple[int, int] | None:
    """(columns, rows) of a tile description naming tile ``index``, else None."""
    if not isinstance(tile, dict) or tile.get("index") != index:
        return None
    grid = tile.get("tiles")
    if not (isinstance(grid, (list, tuple)) and len(grid) == 2 and all(isinstance(v, int) for v in grid)):
        return None
    return int(grid[0]), int(grid[1])


def exr_tile_grid(path: Path, index: int) -> tuple[int, int] | None:
    """The grid of a pointsss tile EXR of tile ``index``; None for any other file."""
    import OpenEXR

    try:
        with OpenEXR.File(str(path), header_only=True) as f:  # the header is the file's only while open
            header = f.header()
            if "pointsss:manifest_id" not in header or "pointsss:version" not in header:
                return None
            tile = json.loads(str(header.get("pointsss:tile", "")))
        return _grid(tile, index)
    except Exception:  # noqa: BLE001 - unreadable or foreign: not ours to delete
        return None


def stats_tile_grid(path: Path, index: int) -> tuple[int, int] | None:
    """The grid of a Stats.1 tile record of tile ``index``; None for any other file."""
    from ..stats.record import load_stats

    try:
        rec = load_stats(path)
    except Exception:  # noqa: BLE001 - not a Stats.1 record: not ours to delete
        return None
    return _grid(rec.get("tile"), index) if rec.get("kind") == "tile" else None


def _remove(path: Path, removed: list[Path]) -> None:
    with contextlib.suppress(FileNotFoundError):
        path.unlink()
        removed.append(path)


def _stale(folder: Path, pattern: re.Pattern[str], grid_of: Any, tiles: tuple[int, int]) -> list[tuple[Path, int]]:
    if not folder.is_dir():
        return []
    found = []
    for p in sorted(folder.iterdir()):
        m = pattern.match(p.name)
        if m and p.is_file():
            grid = grid_of(p, int(m.group(1)))
            if grid is not None and grid != tuple(tiles):
                found.append((p, int(m.group(1))))
    return found


def _remove_task_record(lay: Layout, index: int, tile_exr: Path, removed: list[Path]) -> None:
    record = lay.tile_record(index)
    body = load_record(record)
    if body is not None and "fingerprint" in body and any(Path(o).name == tile_exr.name
                                                          for o in body.get("outputs", [])):
        _remove(record, removed)


def remove_other_tilings(lay: Layout, tiles: tuple[int, int]) -> list[Path]:
    """Delete the frame's tile EXRs, tile records and their task records made
    with a grid other than ``tiles``; returns what was removed."""
    removed: list[Path] = []
    for path, index in _stale(lay.tiles, _TILE_EXR, exr_tile_grid, tiles):
        _remove(path, removed)
        _remove_task_record(lay, index, path, removed)
    for path, _ in _stale(lay.stats, _TILE_STATS, stats_tile_grid, tiles):
        _remove(path, removed)
    return removed
