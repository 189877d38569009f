"""Stitch tile EXRs into the frame EXR.

Tiles must agree on what they are (frame, cloud manifest, stage, display
window, channels, settings) and must cover the frame exactly once; anything
else fails naming the tiles at fault. Pixels are copied, never resampled, so
an assembled frame equals one full-frame tile bit for bit: half-float tiles
make a half-float frame, and the frame keeps the tiles' compression and
camera matrices (worldToCamera, worldToNDC) unless told otherwise.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, NotFoundError
from ..stats.record import StatsRecorder
from .exr import ExrImage, read_exr, write_exr

#: Header attributes every tile of one frame must share.
MUST_MATCH = ("pointsss:manifest_id", "pointsss:frame", "pointsss:stage", "pointsss:settings", "pointsss:camera")


class AssembleError(InputError):
    """Tiles that cannot make one frame: missing, overlapping or mismatched."""


def _tile_info(img: ExrImage) -> dict[str, Any] | None:
    raw = img.metadata.get("pointsss:tile")
    if not raw:
        return None
    try:
        return json.loads(raw)
    except (TypeError, json.JSONDecodeError):
        return None


def _overlap(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def assemble(tile_paths: list[str | os.PathLike[str]], out: str | os.PathLike[str], *, time_metadata: bool = True,
             stats_out: str | os.PathLike[str] | None = None, half: bool | None = None,
             compression: str | None = None) -> dict[str, Any]:
    """Write the frame EXR ``out`` from ``tile_paths``; returns its Stats.1 record
    (also written to ``FRAME.stats.json`` or ``stats_out``).

    ``half``: None keeps the tiles' pixel types; True writes the beauty as half
    (rounding float tiles). ``compression``: None keeps the tiles'."""
    from .exr import COMPRESSIONS
    from .tile import stats_path_for

    if compression is not None and compression not in COMPRESSIONS:
        raise AssembleError(f"compression {compression!r} is not one of {', '.join(COMPRESSIONS)}")

    paths = [Path(p) for p in tile_paths]
    if not paths:
        raise AssembleError("no tiles to assemble: pass the tile EXRs of one frame")
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise NotFoundError(f"tile {missing[0]} does not exist" if len(missing) == 1
                            else f"tiles do not exist: {', '.join(missing)}")
    dupes = sorted({str(p) for p in paths if paths.count(p) > 1})
    if dupes:
        raise AssembleError(f"tile {dupes[0]} is listed more than once")

    rec = StatsRecorder("assemble", "", 0.0)
    with rec.phase("assemble"):
        images = [read_exr(p) for p in paths]
        first = images[0]
        for img in images[1:]:
            if img.display != first.display:
                raise AssembleError(f"tile {img.path} is for a {img.display[0]}x{img.display[1]} frame, "
                                    f"tile {first.path} for {first.display[0]}x{first.display[1]}: "
                                    "tiles of different renders cannot be assembled")
            if img.channel_names != first.channel_names:
                raise AssembleError(f"tile {img.path} has channels {', '.join(img.channel_names)}, tile {first.path} "
                                    f"has {', '.join(first.channel_names)}")
            if img.pixel_types != first.pixel_types:
                raise AssembleError(f"tile {img.path} stores {_types(img)}, tile {first.path} {_types(first)}: "
                                    "tiles of one frame must all be half or all float (--half)")
            for key in MUST_MATCH:
                if img.metadata.get(key) != first.metadata.get(key):
                    what = key.split(":", 1)[1]
                    raise AssembleError(f"tile {img.path} has {what} {img.metadata.get(key)!r}, tile {first.path} has "
                                        f"{first.metadata.get(key)!r}: all tiles must come from one frame, cloud "
                                        "and set of settings")
        for i, a in enumerate(images):
            for b in images[i + 1:]:
                if _overlap(a.data_window, b.data_window):
                    raise AssembleError(f"tiles {a.path} {list(a.data_window)} and {b.path} {list(b.data_window)} "
                                        "overlap")
        width, height = first.display
        covered = np.zeros((height, width), bool)
        for img in images:
            x0, y0, x1, y1 = img.data_window
            if x0 < 0 or y0 < 0 or x1 > width or y1 > height:
                raise AssembleError(f"tile {img.path} window {list(img.data_window)} lies outside the "
                                    f"{width}x{height} frame")
            covered[y0:y1, x0:x1] = True
        if not covered.all():
            raise AssembleError(_missing_message(images, covered))
        planes = {name: np.zeros((height, width), np.float32) for name in first.channel_names}
        for img in images:
            x0, y0, x1, y1 = img.data_window
            for name in planes:
                planes[name][y0:y1, x0:x1] = img.channels[name]

    meta: dict[str, Any] = {k: v for k, v in first.metadata.items()
                            if k not in ("pointsss:tile", "pointsss:time_s", "pointsss:tile_times")}
    tile_list = []
    times = []
    for img in sorted(images, key=lambda im: (im.data_window[1], im.data_window[0])):
        info = _tile_info(img) or {}
        tile_list.append({"index": info.get("index"), "window": list(img.data_window)})
        if "pointsss:time_s" in img.metadata:
            times.append(float(img.metadata["pointsss:time_s"]))
    meta["pointsss:tiles"] = json.dumps(tile_list)
    if time_metadata and len(times) == len(images):
        meta["pointsss:tile_times"] = json.dumps(times)
    rec.stage = str(first.metadata.get("pointsss:stage", ""))
    rec.shot = Path(rec.stage).stem if rec.stage else Path(out).stem.split(".")[0]
    try:
        rec.frame = float(first.metadata.get("pointsss:frame", 0.0))
    except (TypeError, ValueError):
        rec.frame = 0.0
    rec.settings = {"tiles": [str(p) for p in paths]}
    with rec.phase("exr_write"):
        size = write_exr(out, planes, (0, 0, width, height), (width, height), meta,
                         half=first.half if half is None else bool(half),
                         compression=(first.compression if first.compression in COMPRESSIONS else "zip")
                         if compression is None else compression,
                         matrices=first.matrices or None)
    rec.count("pixels", width * height)
    rec.count("tiles", len(images))
    rec.disk["bytes_written"] = size
    rec.disk["bytes_read"] = int(sum(p.stat().st_size for p in paths))
    rec.outputs.append(str(out))
    return rec.write(stats_out if stats_out is not None else stats_path_for(out))


def _types(img: ExrImage) -> str:
    kinds = sorted(set(img.pixel_types.values()))
    return "half and float channels" if len(kinds) > 1 else f"{kinds[0] if kinds else 'no'} channels"


def _missing_message(images: list[ExrImage], covered: np.ndarray) -> str:
    infos = [_tile_info(img) for img in images]
    height, width = covered.shape
    if all(info and "tiles" in info for info in infos):
        cols, rows = infos[0]["tiles"]
        have = {int(info["index"]) for info in infos}
        absent = [i for i in range(int(cols) * int(rows)) if i not in have]
        if absent:
            from ..scene.camera import tile_window

            named = ", ".join(f"{i} {list(tile_window(i, (int(cols), int(rows)), (width, height)))}" for i in absent)
            return f"tiles missing from the {cols}x{rows} tiling of this frame: {named}"
    ys, xs = np.nonzero(~covered)
    return (f"the tiles leave {len(xs)} of {width * height} pixels uncovered, within "
            f"[{xs.min()}, {ys.min()}, {xs.max() + 1}, {ys.max() + 1}]: a tile is missing")
