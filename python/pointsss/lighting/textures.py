"""Reading light textures (DomeLight and RectLight ``inputs:texture:file``) through OpenImageIO.

The image is read whole, as float32 linear RGB: a one-channel image is grey,
channels past the third (alpha) are ignored, and an image whose
``oiio:ColorSpace`` names sRGB (8-bit PNG, JPEG) is linearised with the sRGB
transfer function. Every texel must be finite and >= 0: a NaN or a negative
value in a light is a broken export, never something to guess at.
Reads are cached by (path, size, modification time), so the frames of a
shot and the tiles of an evaluation read a map once per process.
"""

from __future__ import annotations

import functools
import os
from typing import Any

import numpy as np

from pointsss.errors import NotFoundError, StageError

#: The largest texture read (texels): a 16k x 8k lat-long map. Its texels and sampling tables take
#: about 40 bytes each (2.5 GiB for the largest); beyond this, downsample the map.
MAX_TEXTURE_TEXELS = 16384 * 8192

_TEXTURE_CACHE_ENTRIES = 8


def resolve_texture(attr: Any, value: Any, light: str) -> str:
    """The file an ``inputs:texture:file`` asset value names, or a NotFoundError naming the light,
    the attribute and the path as authored."""
    authored = getattr(value, "path", "") or ""
    resolved = getattr(value, "resolvedPath", "") or ""
    if resolved and os.path.isfile(resolved):
        return resolved
    if not resolved and os.path.isabs(authored) and os.path.isfile(authored):
        return authored
    layer = ""
    spec = attr.GetPropertyStack() if attr else []
    if spec:
        layer = f" (authored in {spec[0].layer.identifier})"
    raise NotFoundError(f"light {light}: {attr.GetName() if attr else 'inputs:texture:file'} = @{authored}@ "
                        f"does not resolve to a file{layer}: fix the path, or remove the texture to use the "
                        "light's colour alone")


def read_texture(path: str, light: str, attr_name: str = "inputs:texture:file") -> np.ndarray:
    """Linear RGB float32 (H, W, 3) of the image at ``path``; errors name the light and the attribute."""
    try:
        st = os.stat(path)
    except OSError as e:
        raise NotFoundError(f"light {light}: {attr_name} {path!r} cannot be read: {e.strerror}") from None
    rgb = _read_cached(path, st.st_size, st.st_mtime_ns)
    if isinstance(rgb, str):
        raise StageError(f"light {light}: {attr_name} {path!r}: {rgb}")
    return rgb


@functools.lru_cache(maxsize=_TEXTURE_CACHE_ENTRIES)
def _read_cached(path: str, size: int, mtime_ns: int) -> np.ndarray | str:
    """The texels, or a sentence saying why not (cached too: a bad file stays bad until it changes)."""
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(path)
    spec = buf.spec()
    if buf.has_error or spec.width <= 0 or spec.height <= 0:
        return f"OpenImageIO cannot read it ({(buf.geterror() or 'unknown format').strip()[:200]})"
    if spec.width * spec.height > MAX_TEXTURE_TEXELS:
        return (f"{spec.width}x{spec.height} texels is more than the {MAX_TEXTURE_TEXELS} a light texture may "
                "have: downsample the map")
    px = buf.get_pixels(oiio.FLOAT)
    if px is None or buf.has_error:
        return f"OpenImageIO cannot read its pixels ({(buf.geterror() or '').strip()[:200]})"
    px = np.asarray(px, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
    rgb = np.repeat(px[..., :1], 3, axis=2) if spec.nchannels < 3 else px[..., :3]
    rgb = np.ascontiguousarray(rgb)
    bad = ~np.isfinite(rgb)
    if bad.any():
        y, x, _ = np.argwhere(bad)[0]
        return (f"{int(bad.any(axis=2).sum())} texels are NaN or infinite (first at pixel x={x}, y={y}): "
                "fix the export")
    neg = rgb < 0
    if neg.any():
        y, x, _ = np.argwhere(neg)[0]
        return (f"{int(neg.any(axis=2).sum())} texels are negative (first at pixel x={x}, y={y}, "
                f"{rgb[y, x].tolist()}): a light cannot emit negative light; clamp the map at 0")
    if "srgb" in str(spec.get_string_attribute("oiio:ColorSpace", "")).lower():
        rgb = _srgb_to_linear(rgb)
    rgb.setflags(write=False)
    return rgb


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """The sRGB electro-optical transfer function (IEC 61966-2-1)."""
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)
