"""Pictures for the report and the study: EXR channels read back, tone-mapped
thumbnails, heat maps and plots as base64 PNGs for a self-contained page.

numpy, OpenImageIO and matplotlib are imported inside each function, so that
importing this module costs nothing.
"""

from __future__ import annotations

import base64
import io
import math
import os
from typing import Any, Sequence

from ..errors import CloudError


def read_exr_channels(path: str | os.PathLike[str], names: Sequence[str]) -> tuple[Any, dict[str, int]]:
    """Channels ``names`` of an EXR as a float32 (H, W, len(names)) array over its display window.

    Raises CloudError naming the file when it cannot be read or lacks a channel.
    """
    import numpy as np
    import OpenImageIO as oiio

    p = str(path)
    buf = oiio.ImageBuf(p)
    if buf.has_error:
        raise CloudError(f"cannot read image {p}: {buf.geterror()}")
    spec = buf.spec()
    index = {n: i for i, n in enumerate(spec.channelnames)}
    missing = [n for n in names if n not in index]
    if missing:
        raise CloudError(f"image {p} has no channel {', '.join(missing)} (it has {', '.join(spec.channelnames)})")
    roi = oiio.ROI(spec.full_x, spec.full_x + spec.full_width, spec.full_y, spec.full_y + spec.full_height, 0, 1,
                   0, spec.nchannels)
    pixels = buf.get_pixels(oiio.FLOAT, roi)
    if pixels is None or buf.has_error:
        raise CloudError(f"cannot read the pixels of {p}: {buf.geterror()}")
    pixels = np.asarray(pixels, dtype=np.float32).reshape(spec.full_height, spec.full_width, spec.nchannels)
    return pixels[:, :, [index[n] for n in names]], index


def exr_channel_names(path: str | os.PathLike[str]) -> list[str]:
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(str(path))
    if buf.has_error:
        raise CloudError(f"cannot read image {path}: {buf.geterror()}")
    return list(buf.spec().channelnames)


def downsample(arr: Any, max_width: int) -> Any:
    """``arr`` (H, W, ...) box-filtered by a whole factor to at most ``max_width`` pixels across."""
    import numpy as np

    h, w = arr.shape[:2]
    f = max(1, math.ceil(w / max_width))
    if f == 1:
        return arr
    h2, w2 = h // f, w // f
    arr = arr[: h2 * f, : w2 * f]
    return arr.reshape(h2, f, w2, f, *arr.shape[2:]).mean(axis=(1, 3)).astype(np.float32)


def srgb_encode(linear: Any) -> Any:
    """Linear [0, 1] -> sRGB-encoded [0, 1] (IEC 61966-2-1 transfer function)."""
    import numpy as np

    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def tone_map(rgb: Any, exposure_scale: float) -> Any:
    """Scene-linear RGB -> 8-bit sRGB: scale, Reinhard on luminance-ish max, sRGB curve."""
    import numpy as np

    x = np.maximum(np.nan_to_num(rgb, nan=0.0, posinf=0.0, neginf=0.0), 0.0) * exposure_scale
    x = x / (1.0 + x)  # keeps highlights from clipping hard
    return (srgb_encode(x) * 255.0 + 0.5).astype(np.uint8)


def exposure_for(images: Sequence[Any]) -> float:
    """One scale for all frames of a shot (so flicker shows): the 99th percentile of the lit pixels maps to sRGB ~0.8."""
    import numpy as np

    vals = [img[img > 0] for img in images if img is not None and img.size]
    vals = [v for v in vals if v.size]
    if not vals:
        return 1.0
    p99 = float(np.percentile(np.concatenate(vals), 99))
    return 1.5 / p99 if p99 > 0 else 1.0  # x/(1+x) = 0.6 at x = 1.5: sRGB 0.8, highlights kept


def png_base64(rgb_or_gray: Any) -> str:
    """An image array (uint8 RGB, or float gray already in [0, 1]) as a base64 PNG."""
    from matplotlib.image import imsave

    buf = io.BytesIO()
    imsave(buf, rgb_or_gray, format="png")
    return base64.b64encode(buf.getvalue()).decode("ascii")


def figure_base64(fig: Any) -> str:
    """A matplotlib Figure (no pyplot, no display needed) as a base64 PNG at 100 dpi."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def heat_map_base64(nodes: Any, title: str, label: str = "nodes visited per pixel") -> str:
    """Nodes visited per pixel (or any per-pixel figure) as a colour-mapped PNG with a colour bar."""
    import numpy as np
    from matplotlib.figure import Figure

    h, w = nodes.shape
    fig = Figure(figsize=(4.0, 4.0 * h / w + 0.6), layout="constrained")
    ax = fig.add_subplot()
    vmax = float(np.percentile(nodes, 99.5)) if nodes.size and np.any(nodes > 0) else 1.0
    im = ax.imshow(nodes, cmap="inferno", vmin=0.0, vmax=max(vmax, 1e-9), interpolation="nearest")
    ax.set_axis_off()
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, shrink=0.8, label=label)
    return figure_base64(fig)
