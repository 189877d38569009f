"""Tile and frame EXRs: standard channel names, data window = tile, display window = frame.

Written with the OpenEXR Python bindings, which put nothing in the header that
we did not ask for (no wall-clock DateTime), so the same pixels and metadata
give the same bytes. Pixels are 32-bit float by default: SSS radiance and
irradiance can exceed half float's 65504. ``half=True`` writes the beauty
(R, G, B, A) as 16-bit half, the AOV layers staying float; ``compression``
is one of ``COMPRESSIONS`` (zip by default; dwaa is lossy).

With a camera, the header also carries OpenEXR's standard ``worldToCamera``
and ``worldToNDC`` matrices (M44f, row vectors as Imath and USD use them: a
world point p maps to [p, 1] @ M). NDC is the OpenEXR one: x right and y
down, (0, 0) and (1, 1) the top-left and bottom-right corners of the
display window, after the divide by the fourth coordinate.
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

#: The beauty channels --half writes as half float.
BEAUTY = ("R", "G", "B", "A")
#: --compression choices, the first the default.
COMPRESSIONS = ("zip", "piz", "dwaa", "none")
DEFAULT_COMPRESSION = "zip"


def _compression(name: str) -> Any:
    import OpenEXR

    table = {"zip": OpenEXR.ZIP_COMPRESSION, "piz": OpenEXR.PIZ_COMPRESSION, "dwaa": OpenEXR.DWAA_COMPRESSION,
             "none": OpenEXR.NO_COMPRESSION}
    if name not in table:
        raise InputError(f"compression {name!r} is not one of {', '.join(COMPRESSIONS)}")
    return table[name]


def compression_name(value: Any) -> str:
    """The COMPRESSIONS name of an OpenEXR header's compression (or its lower-case name)."""
    text = str(getattr(value, "name", value)).lower().replace("_compression", "")
    return {"no": "none"}.get(text, text)


def camera_matrices(camera: Any) -> dict[str, np.ndarray]:
    """OpenEXR's standard worldToCamera and worldToNDC (float32 4x4, row vectors) of a pointsss Camera."""
    to_cam = np.asarray(camera.to_camera, dtype=np.float64)
    return {"worldToCamera": to_cam.astype(np.float32),
            "worldToNDC": (to_cam @ camera.ndc_projection()).astype(np.float32)}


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
    #: channel name -> "half" or "float", as stored in the file
    pixel_types: dict[str, str] = field(default_factory=dict)
    compression: str = DEFAULT_COMPRESSION
    #: the standard worldToCamera / worldToNDC matrices, when the file has them
    matrices: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def half(self) -> bool:
        """The beauty is stored as half float."""
        return any(self.pixel_types.get(n) == "half" for n in BEAUTY)

    @property
    def channel_names(self) -> tuple[str, ...]:
        return tuple(sorted(self.channels))

    def stacked(self, names=CHANNELS) -> np.ndarray:
        return np.stack([self.channels[n] for n in names], axis=-1)


def write_exr(path: str | os.PathLike[str], channels: dict[str, np.ndarray], data_window: tuple[int, int, int, int],
              display: tuple[int, int], metadata: dict[str, Any] | None = None, *, half: bool = False,
              compression: str = DEFAULT_COMPRESSION, camera: Any = None,
              matrices: dict[str, np.ndarray] | None = None) -> int:
    """Write an EXR atomically; returns its size in bytes.

    ``half``: the beauty channels (BEAUTY) as half float. ``compression``: a
    COMPRESSIONS name. ``camera`` (a pointsss Camera) or ``matrices`` (as
    camera_matrices gives them): the standard worldToCamera / worldToNDC.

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
        dtype = np.float16 if half and name in BEAUTY else np.float32
        arr = np.ascontiguousarray(np.asarray(plane, dtype=dtype))
        if arr.shape != (h, w):
            raise InputError(f"EXR channel {name} has shape {arr.shape}, expected {(h, w)} for window {data_window}")
        planes[name] = arr
    header: dict[str, Any] = {
        "compression": _compression(compression),
        "type": OpenEXR.scanlineimage,
        "dataWindow": (np.array([x0, y0], dtype=np.int32), np.array([x1 - 1, y1 - 1], dtype=np.int32)),
        "displayWindow": (np.array([0, 0], dtype=np.int32),
                          np.array([int(display[0]) - 1, int(display[1]) - 1], dtype=np.int32)),
    }
    for key, value in (matrices if matrices is not None else
                       (camera_matrices(camera) if camera is not None else {})).items():
        header[key] = np.ascontiguousarray(np.asarray(value, dtype=np.float32).reshape(4, 4))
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
            raw = f.channels()
            chans = {name: np.array(c.pixels, dtype=np.float32, copy=True) for name, c in raw.items()}
            types = {name: ("half" if np.asarray(c.pixels).dtype == np.float16 else "float") for name, c in raw.items()}
    except (RuntimeError, OSError, ValueError) as err:
        raise CloudError(f"{p} is not a readable OpenEXR file: {err}") from err
    try:
        lo, hi = hdr["dataWindow"]
        dlo, dhi = hdr["displayWindow"]
        meta = {k: (v if isinstance(v, (str, float, int)) else str(v)) for k, v in hdr.items()
                if k.startswith(META_PREFIX)}
        matrices = {k: np.asarray(hdr[k], dtype=np.float32).reshape(4, 4) for k in ("worldToCamera", "worldToNDC")
                    if k in hdr}
        compression = compression_name(hdr.get("compression", DEFAULT_COMPRESSION))
    except (KeyError, TypeError, ValueError) as err:  # a damaged header (e.g. a string that is not UTF-8)
        raise CloudError(f"{p} has a damaged OpenEXR header ({type(err).__name__}: {err}): re-render it") from err
    if int(dlo[0]) != 0 or int(dlo[1]) != 0:
        raise InputError(f"{p}: display window starts at {tuple(int(v) for v in dlo)}, pointsss expects (0, 0)")
    return ExrImage(channels=chans,
                    data_window=(int(lo[0]), int(lo[1]), int(hi[0]) + 1, int(hi[1]) + 1),
                    display=(int(dhi[0]) + 1, int(dhi[1]) + 1), metadata=meta, path=str(p), pixel_types=types,
                    compression=compression, matrices=matrices)
