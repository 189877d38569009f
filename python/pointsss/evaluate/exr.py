"""Tile and frame EXRs: standard channel names, data window = tile, display window = frame.

Written with the OpenEXR Python bindings, which put nothing in the header that
we did not ask for (no wall-clock DateTime), so the same pixels and metadata
give the same bytes. Pixels are 32-bit float throughout: SSS radiance and
irradiance can exceed half float's 65504.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import atomic_file
from ..errors import CloudError, InputError, NotFoundError, OutputError
from ..outputs import EXR

#: Channel names in the order pointsss writes them: RGBA radiance, then AOV layers.
CHANNELS = (
    "R", "G", "B", "A",
    "sss_irradiance.R", "sss_irradiance.G", "sss_irradiance.B",
    "sss_alpha.Y",
    "sss_local.R", "sss_local.G", "sss_local.B",
    "sss_global.R", "sss_global.G", "sss_global.B",
    "sss_nodes.Y",
)

#: Header attributes that vary from run to run (wall times); everything else
#: in a pointsss EXR is a function of its inputs.
TIMING_KEYS = ("pointsss:time_s", "pointsss:tile_times")

META_PREFIX = "pointsss:"


@dataclass
class ExrImage:
    """An EXR in memory: float32 planes (h, w) per channel name.

    data_window: (x0, y0, x1, y1), end exclusive, in frame pixels.
    display: (width, height) of the frame (display window origin at 0, 0).
    metadata: the ``pointsss:*`` header attributes, as str/float values.
    """

    channels: dict[str, np.ndarray]
    data_window: tuple[int, int, int, int]
    display: tuple[int, int]
    metadata: dict[str, Any] = field(default_factory=dict)
    path: str = ""

    @property
    def channel_names(self) -> tuple[str, ...]:
        return tuple(sorted(self.channels))

    def stacked(self, names=CHANNELS) -> np.ndarray:
        return np.stack([self.channels[n] for n in names], axis=-1)


def write_exr(path: str | os.PathLike[str], channels: dict[str, np.ndarray], data_window: tuple[int, int, int, int],
              display: tuple[int, int], metadata: dict[str, Any] | None = None) -> int:
    """Write an EXR atomically; returns its size in bytes.

    ``metadata`` keys get the ``pointsss:`` prefix when they lack it; values
    are written as strings, except floats (kept as float attributes) and
    dicts/lists (JSON strings).
    """
    import OpenEXR

    x0, y0, x1, y1 = (int(v) for v in data_window)
    w, h = x1 - x0, y1 - y0
    if w <= 0 or h <= 0:
        raise InputError(f"EXR data window {data_window} is empty")
    planes: dict[str, np.ndarray] = {}
    for name, plane in channels.items():
        arr = np.ascontiguousarray(np.asarray(plane, dtype=np.float32))
        if arr.shape != (h, w):
            raise InputError(f"EXR channel {name} has shape {arr.shape}, expected {(h, w)} for window {data_window}")
        planes[name] = arr
    header: dict[str, Any] = {
        "compression": OpenEXR.ZIP_COMPRESSION,
        "type": OpenEXR.scanlineimage,
        "dataWindow": (np.array([x0, y0], dtype=np.int32), np.array([x1 - 1, y1 - 1], dtype=np.int32)),
        "displayWindow": (np.array([0, 0], dtype=np.int32),
                          np.array([int(display[0]) - 1, int(display[1]) - 1], dtype=np.int32)),
    }
    for key, value in (metadata or {}).items():
        k = key if key.startswith(META_PREFIX) else META_PREFIX + key
        if isinstance(value, float):
            header[k] = float(value)
        elif isinstance(value, (dict, list, tuple)):
            header[k] = json.dumps(value, sort_keys=True)
        else:
            header[k] = str(value)
    target = Path(path)
    with atomic_file(target, suffix=".exr", ours=EXR) as tmp:
        try:
            with OpenEXR.File(header, planes) as f:
                f.write(str(tmp))
        except (RuntimeError, OSError) as err:
            raise OutputError(f"cannot write {target}: {err}") from err
        size = tmp.stat().st_size
    return size


def read_exr(path: str | os.PathLike[str]) -> ExrImage:
    """Read an EXR that pointsss (or anything else) wrote, as float32 planes."""
    import OpenEXR

    p = Path(path)
    if not p.is_file():
        raise NotFoundError(f"EXR {p} does not exist")
    try:
        with OpenEXR.File(str(p), separate_channels=True) as f:
            hdr = {k: (tuple(np.array(x, copy=True) for x in v) if isinstance(v, tuple) else v)
                   for k, v in f.header().items()}
            chans = {name: np.array(c.pixels, dtype=np.float32, copy=True) for name, c in f.channels().items()}
    except (RuntimeError, OSError, ValueError) as err:
        raise CloudError(f"{p} is not a readable OpenEXR file: {err}") from err
    try:
        lo, hi = hdr["dataWindow"]
        dlo, dhi = hdr["displayWindow"]
        meta = {k: (v if isinstance(v, (str, float, int)) else str(v)) for k, v in hdr.items()
                if k.startswith(META_PREFIX)}
    except (KeyError, TypeError, ValueError) as err:  # a damaged header (e.g. a string that is not UTF-8)
        raise CloudError(f"{p} has a damaged OpenEXR header ({type(err).__name__}: {err}): re-render it") from err
    if int(dlo[0]) != 0 or int(dlo[1]) != 0:
        raise InputError(f"{p}: display window starts at {tuple(int(v) for v in dlo)}, pointsss expects (0, 0)")
    return ExrImage(channels=chans,
                    data_window=(int(lo[0]), int(lo[1]), int(hi[0]) + 1, int(hi[1]) + 1),
                    display=(int(dhi[0]) + 1, int(dhi[1]) + 1), metadata=meta, path=str(p))
