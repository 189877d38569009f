"""Material inputs read from textures, through OpenImageIO's TextureSystem.

The texture networks pointsss evaluates, per shader input:

- ``UsdUVTexture`` (UsdPreviewSurface) whose ``st`` comes from a
  ``UsdPrimvarReader_float2`` (its ``varname``, default ``st``); outputs
  ``rgb``, ``r``, ``g``, ``b``, ``a``; ``scale`` and ``bias`` (float4) applied
  after the lookup; ``wrapS``/``wrapT``; ``sourceColorSpace`` ``sRGB``,
  ``raw`` or ``auto`` (8-bit files sRGB, others raw); ``fallback`` for
  lookups outside a clamp-to-black wrap is not used (OpenImageIO's fill is 0).
- MaterialX ``ND_image_<type>`` and ``ND_tiledimage_<type>`` (float, color3,
  color4, vector2/3/4) in the in-memory network of pointsss.scene.mtlx, with
  ``texcoord`` from the primvar ``st`` (MaterialX's texcoord index 0),
  ``uaddressmode``/``vaddressmode``, ``uvtiling``/``uvoffset`` of tiledimage,
  and the file input's colour space (``colorSpace`` metadata, as usdMtlx
  writes it: ``srgb_texture`` and the other sRGB-curve names decode, the
  linear spaces pass through).

Lookups are mip-mapped and filtered: the caller gives, per point, the
footprint width in scene units (the pixel footprint at a shading point, the
sample spacing at a bake point); it is turned into st derivatives with the
triangle's own st-to-surface scale. OpenImageIO builds the MIP levels of an
untiled or unmipped file on the fly (``automip``). sRGB texels are decoded
to linear before filtering where the OpenImageIO build can (a colour
transform in the texture system), else right after the lookup.

File paths are those the stage's asset resolver gives (``Sdf.AssetPath``'s
resolved path, as composed); a stage opened for a service has had every
asset path checked against its roots already (pointsss.scene.layers). A file
that does not exist is a NotFoundError naming the material, input and file;
one that OpenImageIO cannot read, a StageError.
"""

from __future__ import annotations

import glob
import os
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pointsss.errors import NotFoundError, StageError
from pointsss.scene.inputs import MX_IMAGE, UDIM_TOKEN, UV_TEXTURE_ID, texture_file_input

PRIMVAR_READER_ID = "UsdPrimvarReader_float2"
DEFAULT_PRIMVAR = "st"
# UsdUVTexture outputs -> (first channel, channel count)
UV_OUTPUTS = {"rgb": (0, 3), "r": (0, 1), "g": (1, 1), "b": (2, 1), "a": (3, 1), "rgba": (0, 4)}
MX_CHANNELS = {"float": 1, "color3": 3, "color4": 4, "vector2": 2, "vector3": 3, "vector4": 4}
# colour-space names (MaterialX, OCIO, UsdUVTexture) with the sRGB transfer curve
SRGB_NAMES = {"srgb", "srgb_texture", "srgb_tx", "srgb_rec709_scene", "g22_rec709", "utility - srgb - texture",
              "srgb - texture", "srgb_displayp3"}
WRAPS = {"periodic": "periodic", "repeat": "periodic", "clamp": "clamp", "mirror": "mirror", "black": "black",
         "constant": "black", "useMetadata": "default", "": "default"}


@dataclass
class TextureInput:
    """One shader input driven by a texture.

    input: the shader input (e.g. ``subsurface_color``); node: the texture
    node prim; node_id: its shader id; file: the file as authored; path: the
    file as resolved; srgb: decode the sRGB curve; first_channel, channels:
    which channels of the file; scale, bias: per channel, after the lookup
    (UsdUVTexture); wrap_s, wrap_t: OpenImageIO wrap names; primvar: the
    texture coordinate primvar; tiling, offset: uv transform of tiledimage.
    """

    input: str
    node: str
    node_id: str
    file: str
    path: str
    srgb: bool
    first_channel: int = 0
    channels: int = 3
    scale: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0, 1.0])
    bias: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])
    wrap_s: str = "periodic"
    wrap_t: str = "periodic"
    primvar: str = DEFAULT_PRIMVAR
    tiling: list[float] = field(default_factory=lambda: [1.0, 1.0])
    offset: list[float] = field(default_factory=lambda: [0.0, 0.0])

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TextureInput:
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


# ---------------------------------------------------------------------------
# reading the network


def _token(shader, name: str, time, default: str = "") -> str:
    inp = shader.GetInput(name)
    if not inp:
        return default
    attrs = inp.GetValueProducingAttributes()
    v = attrs[0].Get(time) if attrs else None
    return str(v) if v is not None else default


def _value(shader, name: str, time):
    inp = shader.GetInput(name)
    if not inp:
        return None
    attrs = inp.GetValueProducingAttributes()
    return attrs[0].Get(time) if attrs else None


def _colorspace_is_srgb(name: str, path: str) -> bool:
    n = str(name).strip().lower()
    if n in ("auto", ""):
        return _auto_is_srgb(path)
    return n in SRGB_NAMES


def _auto_is_srgb(path: str) -> bool:
    """UsdUVTexture's ``auto``: an 8-bit colour image (3 or 4 channels) is sRGB, anything else raw
    (by the file's header; by its extension when it cannot be opened yet)."""
    try:
        inp = _oiio().ImageInput.open(path) if path and UDIM_TOKEN not in path else None
    except Exception:  # noqa: BLE001 - only a hint; check_file reports an unreadable file
        inp = None
    if inp is None:
        return os.path.splitext(path)[1].lower() in (".png", ".jpg", ".jpeg", ".tga", ".bmp", ".gif")
    spec = inp.spec()
    inp.close()
    return spec.format.basetype == _oiio().UINT8 and spec.nchannels >= 3


def _primvar_of(shader, name: str, time) -> str:
    """The primvar a texture's coordinate input reads (``st`` unless a reader says otherwise)."""
    from pxr import UsdShade

    inp = shader.GetInput(name)
    if not inp:
        return DEFAULT_PRIMVAR
    for src in inp.GetValueProducingAttributes():
        if UsdShade.Utils.GetType(src.GetName()) != UsdShade.AttributeType.Output:
            continue
        reader = UsdShade.Shader(src.GetPrim())
        rid = str(reader.GetShaderId() or "")
        if rid == PRIMVAR_READER_ID or rid.startswith("ND_geompropvalue"):
            return _token(reader, "varname" if rid == PRIMVAR_READER_ID else "geomprop", time, DEFAULT_PRIMVAR)
        if rid.startswith("ND_texcoord"):
            index = _value(reader, "index", time)
            return DEFAULT_PRIMVAR if not index else f"st{int(index)}"
    return DEFAULT_PRIMVAR


def texture_of(source_attr, input_name: str, time) -> TextureInput | None:
    """The TextureInput behind a shader input driven by ``source_attr`` (a node's output),
    or None when that node is not a texture pointsss reads (the fallback value is used)."""
    from pxr import UsdShade

    node = UsdShade.Shader(source_attr.GetPrim())
    sid = str(node.GetShaderId() or "")
    out_name = UsdShade.Utils.GetBaseNameAndType(source_attr.GetName())[0]
    if sid == UV_TEXTURE_ID:
        first, count = UV_OUTPUTS.get(str(out_name), (0, 3))
        authored, resolved, _attr = texture_file_input(node, time)
        if not authored:
            return None
        scale = _value(node, "scale", time)
        bias = _value(node, "bias", time)
        return TextureInput(input=input_name, node=str(node.GetPath()), node_id=sid, file=authored, path=resolved,
                            srgb=_colorspace_is_srgb(_token(node, "sourceColorSpace", time, "auto"), resolved),
                            first_channel=first, channels=count,
                            scale=[1.0] * 4 if scale is None else [float(x) for x in scale],
                            bias=[0.0] * 4 if bias is None else [float(x) for x in bias],
                            wrap_s=WRAPS.get(_token(node, "wrapS", time, "useMetadata"), "default"),
                            wrap_t=WRAPS.get(_token(node, "wrapT", time, "useMetadata"), "default"),
                            primvar=_primvar_of(node, "st", time))
    m = MX_IMAGE.match(sid)
    if m:
        authored, resolved, attr = texture_file_input(node, time)
        if not authored:
            return None
        cs = attr.GetColorSpace() if attr is not None and attr.HasColorSpace() else ""
        # MaterialX applies a colour space to colour images only
        srgb = m.group(2).startswith("color") and _colorspace_is_srgb(cs or "lin_rec709", resolved)
        tiling = _value(node, "uvtiling", time) if m.group(1) else None
        offset = _value(node, "uvoffset", time) if m.group(1) else None
        return TextureInput(input=input_name, node=str(node.GetPath()), node_id=sid, file=authored, path=resolved,
                            srgb=srgb, first_channel=0, channels=MX_CHANNELS[m.group(2)],
                            wrap_s=WRAPS.get(_token(node, "uaddressmode", time, "periodic"), "periodic"),
                            wrap_t=WRAPS.get(_token(node, "vaddressmode", time, "periodic"), "periodic"),
                            primvar=_primvar_of(node, "texcoord", time),
                            tiling=[1.0, 1.0] if tiling is None else [float(x) for x in tiling],
                            offset=[0.0, 0.0] if offset is None else [float(x) for x in offset])
    return None


def check_file(tex: TextureInput, material_path: str) -> None:
    """NotFoundError naming the material, input and file when the texture's file is not there."""
    where = f"material {material_path}: input {tex.input} reads texture {tex.file!r} ({tex.node})"
    path = tex.path
    if not path:
        raise NotFoundError(f"{where}, which the stage's asset resolver cannot find: check the path")
    if UDIM_TOKEN in path:
        if not glob.glob(glob.escape(path).replace(glob.escape(UDIM_TOKEN), "1[0-9][0-9][0-9]")):
            raise NotFoundError(f"{where}: no UDIM tile of {path!r} exists")
        return
    if not os.path.exists(path):
        raise NotFoundError(f"{where}: {path!r} does not exist")
    if not os.path.isfile(path):
        raise StageError(f"{where}: {path!r} is not a file (a folder, FIFO or device)")
    _check_readable(tex, material_path, path)


_READABLE: dict[str, tuple[int, int]] = {}  # path -> (size, mtime) of the version checked


def _check_readable(tex: TextureInput, material_path: str, path: str) -> None:
    """StageError with OpenImageIO's message when the file is not an image it reads (checked once
    per file version). A file changed since it was read is dropped from the texture cache, so a
    long-lived service reads what is on disk now."""
    st = os.stat(path)
    key = (st.st_size, st.st_mtime_ns)
    seen = _READABLE.get(path)
    if seen == key:
        return
    if seen is not None:
        texture_system().invalidate(path)
    oiio = _oiio()
    inp = oiio.ImageInput.open(path)
    if inp is None:
        msg = " ".join(oiio.geterror().split())[:300] or "not an image OpenImageIO reads"
        raise StageError(f"material {material_path}: input {tex.input} reads texture {tex.file!r}, which "
                         f"OpenImageIO cannot read: {msg}")
    inp.close()
    _READABLE[path] = key


# ---------------------------------------------------------------------------
# lookups

_SYSTEM: list[Any] = []
_LOCK = threading.Lock()


def _oiio():
    import OpenImageIO as oiio

    return oiio


def texture_system():
    """One OpenImageIO TextureSystem per process (its tile cache shared by every lookup)."""
    with _LOCK:
        if not _SYSTEM:
            oiio = _oiio()
            ts = oiio.TextureSystem(False)
            ts.attribute("automip", 1)  # an unmipped file gets its MIP levels on the fly
            ts.attribute("accept_untiled", 1)
            ts.attribute("accept_unmipped", 1)
            _SYSTEM.append(ts)
        return _SYSTEM[0]


def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    """The sRGB decoding curve (IEC 61966-2-1)."""
    v = np.asarray(v, dtype=np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((np.maximum(v, 0.0) + 0.055) / 1.055) ** 2.4)


def _wrap(oiio, name: str):
    return {"periodic": oiio.Wrap.Periodic, "clamp": oiio.Wrap.Clamp, "mirror": oiio.Wrap.Mirror,
            "black": oiio.Wrap.Black}.get(name, oiio.Wrap.Default)


def lookup(tex: TextureInput, material_path: str, st: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Filtered texture values (N, tex.channels), linear, scale and bias applied.

    st: (N,2) texture coordinates (USD convention: t = 0 at the image's
    bottom); dst: (N,2) the footprint's extent in s and in t."""
    oiio = _oiio()
    ts = texture_system()
    check_file(tex, material_path)
    opt = oiio.TextureOpt()
    opt.firstchannel = int(tex.first_channel)
    opt.swrap = _wrap(oiio, tex.wrap_s)
    opt.twrap = _wrap(oiio, tex.wrap_t)
    s = st[:, 0] * tex.tiling[0] + tex.offset[0]
    t = 1.0 - (st[:, 1] * tex.tiling[1] + tex.offset[1])  # OpenImageIO's t runs down the image
    ds = np.abs(dst[:, 0]) * abs(tex.tiling[0])
    dt = np.abs(dst[:, 1]) * abs(tex.tiling[1])
    n = len(s)
    k = int(tex.channels)
    out = np.zeros((n, k), np.float64)
    name = tex.path
    failed = False
    for i in range(n):
        res = ts.texture(name, opt, float(s[i]), float(t[i]), float(ds[i]), 0.0, 0.0, float(dt[i]), k)
        if res is None or len(res) < k:
            failed = True
            break
        out[i] = res[:k]
    err = ts.geterror()
    if err or failed:
        err = err or "the lookup returned no value"
        raise StageError(f"material {material_path}: input {tex.input} reads texture {tex.file!r}, which "
                         f"OpenImageIO cannot read: {' '.join(err.split())[:300]}")
    if not np.all(np.isfinite(out)):
        raise StageError(f"material {material_path}: input {tex.input} reads texture {tex.file!r}, which holds "
                         "non-finite texels (NaN or infinity): fix the image")
    if tex.srgb:
        out[:, :min(k, 3)] = srgb_to_linear(out[:, :min(k, 3)])
    sc = np.asarray(tex.scale[tex.first_channel:tex.first_channel + k] + [1.0] * 4, np.float64)[:k]
    bi = np.asarray(tex.bias[tex.first_channel:tex.first_channel + k] + [0.0] * 4, np.float64)[:k]
    return out * sc + bi


def _roi(tex: TextureInput, buf: Any, st_box: tuple[float, float, float, float] | None):
    """The pixels (with a texel of margin for the filter) that st in ``st_box`` (s0, t0, s1, t1)
    reads, or every pixel when the box (after tiling and offset) leaves [0, 1]."""
    oiio = _oiio()
    if st_box is None:
        return oiio.ROI.All
    s0, t0, s1, t1 = st_box
    s0, s1 = s0 * tex.tiling[0] + tex.offset[0], s1 * tex.tiling[0] + tex.offset[0]
    t0, t1 = t0 * tex.tiling[1] + tex.offset[1], t1 * tex.tiling[1] + tex.offset[1]
    s0, s1, t0, t1 = min(s0, s1), max(s0, s1), min(t0, t1), max(t0, t1)
    if s0 < 0.0 or t0 < 0.0 or s1 > 1.0 or t1 > 1.0:
        return oiio.ROI.All
    spec = buf.spec()
    w, h = spec.width, spec.height
    x0, x1 = max(0, int(np.floor(s0 * w)) - 1), min(w, int(np.ceil(s1 * w)) + 1)
    y0, y1 = max(0, int(np.floor((1.0 - t1) * h)) - 1), min(h, int(np.ceil((1.0 - t0) * h)) + 1)
    return oiio.ROI(spec.x + x0, spec.x + x1, spec.y + y0, spec.y + y1)


def value_range(tex: TextureInput, material_path: str,
                st_box: tuple[float, float, float, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per channel the smallest and largest value the texture can give (linear, scale and bias
    applied); with ``st_box`` (s0, t0, s1, t1), over the part of the image those st read."""
    oiio = _oiio()
    check_file(tex, material_path)
    paths = [tex.path]
    if UDIM_TOKEN in tex.path:
        paths = sorted(glob.glob(glob.escape(tex.path).replace(glob.escape(UDIM_TOKEN), "1[0-9][0-9][0-9]")))
    lo = np.full(tex.channels, np.inf)
    hi = np.full(tex.channels, -np.inf)
    for p in paths:
        buf = oiio.ImageBuf(p)
        if buf.has_error:
            raise StageError(f"material {material_path}: input {tex.input} reads texture {tex.file!r}, which "
                             f"OpenImageIO cannot read: {' '.join(buf.geterror().split())[:300]}")
        stats = oiio.ImageBufAlgo.computePixelStats(buf, roi=_roi(tex, buf, st_box if len(paths) == 1 else None))
        mn = np.asarray(stats.min, np.float64)
        mx = np.asarray(stats.max, np.float64)
        sel = slice(tex.first_channel, tex.first_channel + tex.channels)
        mn, mx = mn[sel], mx[sel]
        if mn.size < tex.channels:  # a one-channel file read as colour repeats its channel
            mn = np.resize(mn, tex.channels)
            mx = np.resize(mx, tex.channels)
        lo, hi = np.minimum(lo, mn), np.maximum(hi, mx)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise StageError(f"material {material_path}: input {tex.input} reads texture {tex.file!r}, which holds "
                         "non-finite texels (NaN or infinity): fix the image")
    if tex.srgb:
        lo[:3], hi[:3] = srgb_to_linear(lo[:3]), srgb_to_linear(hi[:3])
    k = tex.channels
    sc = np.asarray(tex.scale[tex.first_channel:tex.first_channel + k] + [1.0] * 4, np.float64)[:k]
    bi = np.asarray(tex.bias[tex.first_channel:tex.first_channel + k] + [0.0] * 4, np.float64)[:k]
    a, b = lo * sc + bi, hi * sc + bi
    return np.minimum(a, b), np.maximum(a, b)


# ---------------------------------------------------------------------------
# points on meshes


def barycentrics(mesh: Any, tri: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) of points on their triangles, p = (1 - u - v) p0 + u p1 + v p2 (Embree's convention)."""
    t = np.asarray(mesh.triangles)[tri]
    p = np.asarray(mesh.points, np.float64)
    p0 = p[t[:, 0]]
    e1, e2, d = p[t[:, 1]] - p0, p[t[:, 2]] - p0, np.asarray(points, np.float64) - p0
    a11, a12, a22 = (np.einsum("ij,ij->i", e1, e1), np.einsum("ij,ij->i", e1, e2), np.einsum("ij,ij->i", e2, e2))
    b1, b2 = np.einsum("ij,ij->i", d, e1), np.einsum("ij,ij->i", d, e2)
    det = a11 * a22 - a12 * a12
    det = np.where(det > 0.0, det, 1.0)
    return (a22 * b1 - a12 * b2) / det, (a11 * b2 - a12 * b1) / det


def st_and_scale(mesh: Any, tri: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """st (N,2) at barycentrics (u, v) of triangles ``tri``, and per point the st length per scene
    unit of the triangle's mapping (N,): sqrt(st area / surface area), for the lookup footprint."""
    c = np.asarray(mesh.st, np.float64)[tri]
    w0 = (1.0 - u - v)[:, None]
    st = w0 * c[:, 0] + u[:, None] * c[:, 1] + v[:, None] * c[:, 2]
    t = np.asarray(mesh.triangles)[tri]
    p = np.asarray(mesh.points, np.float64)
    area = 0.5 * np.linalg.norm(np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]]), axis=1)
    d1, d2 = c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]
    st_area = 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
    return st, np.sqrt(st_area / np.maximum(area, np.finfo(np.float64).tiny))


def material_values(meshes: Any, mesh_index: np.ndarray, tri: np.ndarray, u: np.ndarray, v: np.ndarray,
                    width: np.ndarray) -> dict[str, np.ndarray]:
    """Per point (on SSS meshes) the material's albedo (N,3), mean free path (N,3), scene units,
    and weight (N,): textures looked up with a footprint ``width`` (N,) scene units wide, constant
    materials their own values. ``clamped``: points whose textured albedo was clamped."""
    n = len(mesh_index)
    out = {"albedo": np.zeros((n, 3)), "mfp": np.zeros((n, 3)), "weight": np.zeros(n), "clamped": 0}
    for mi in np.unique(mesh_index):
        sel = np.flatnonzero(mesh_index == mi)
        mesh = meshes[int(mi)]
        mat = mesh.material
        if not mat.textures:
            out["albedo"][sel] = mat.albedo if mat.albedo is not None else mat.make_profile().total_reflectance()
            out["mfp"][sel] = mat.mean_free_path
            out["weight"][sel] = mat.weight
            continue
        if mesh.st is None:
            why = mesh.info.get("st", "none authored")
            raise StageError(f"mesh {mesh.prim_path}: material {mat.material_path} reads "
                             f"{', '.join(sorted(mat.textures))} from textures, but the mesh has no usable "
                             f"primvars:{DEFAULT_PRIMVAR} ({why}): author st, or bind a constant material")
        for name, tex in mat.textures.items():
            if tex.primvar != DEFAULT_PRIMVAR:
                raise StageError(f"material {mat.material_path}: input {name} reads texture coordinates from "
                                 f"primvar {tex.primvar!r}; pointsss reads {DEFAULT_PRIMVAR!r} only")
        st, scale = st_and_scale(mesh, tri[sel], u[sel], v[sel])
        dst = np.repeat((np.asarray(width, np.float64)[sel] * scale)[:, None], 2, axis=1)
        vals = mat.point_values(st, dst)
        out["albedo"][sel], out["mfp"][sel], out["weight"][sel] = vals["albedo"], vals["mfp"], vals["weight"]
        out["clamped"] += int(vals["clamped"])
    return out


def st_box(mesh: Any) -> tuple[float, float, float, float] | None:
    """(s0, t0, s1, t1): the bounds of a mesh's texture coordinates, or None without them."""
    if getattr(mesh, "st", None) is None or not len(mesh.st):
        return None
    st = np.asarray(mesh.st, np.float64).reshape(-1, 2)
    lo, hi = st.min(axis=0), st.max(axis=0)
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def textured(material: Any) -> bool:
    """Whether a material (or None) reads any input from a texture."""
    return bool(material is not None and getattr(material, "textures", None))
