"""The files a stage's images depend on besides its layers: texture maps, light maps, MaterialX includes.

A cloud records the stage it was baked from by the content of every layer
(pointsss.cloud.manifest) and of every file listed here, so that repainting a
map marks the cloud stale as editing a layer does:

- ``texture``: the ``file`` input of every UsdUVTexture and MaterialX
  ``ND_image_*`` / ``ND_tiledimage_*`` node on the stage (a ``<UDIM>`` pattern
  gives one entry per tile on disk);
- ``light texture``: the ``inputs:texture:file`` of every light (DomeLight and
  RectLight maps);
- ``mtlx include``: the documents a ``.mtlx`` stand-in read through
  ``xi:include`` (the ``.mtlx`` documents themselves are layers of the stage).

Every texture node and light counts, also one on a material without SSS: a
change there re-bakes for nothing, never gives a wrong image. The default
value and every time sample of each input are listed. Paths are as the stage's
asset resolver gives them, which for a stage opened for a service were checked
against its roots (pointsss.scene.layers); a file that does not exist is
listed without content, and the reader reports it where it is used.
"""

from __future__ import annotations

import glob
import os
import re
from dataclasses import dataclass
from typing import Any, Iterator


# the texture nodes whose ``file`` input a stage's identity covers (pointsss.scene.textures reads them)
UV_TEXTURE_ID = "UsdUVTexture"
MX_IMAGE = re.compile(r"^ND_(tiled)?image_(float|color3|color4|vector2|vector3|vector4)$")
UDIM_TOKEN = "<UDIM>"


def texture_file_input(shader, time) -> tuple[str, str, Any]:
    """(authored file, resolved path, the attribute) of a texture node's ``file`` input."""
    inp = shader.GetInput("file")
    if not inp:
        return "", "", None
    attrs = inp.GetValueProducingAttributes()
    attr = attrs[0] if attrs else inp.GetAttr()
    v = attr.Get(time)
    if v is None:
        return "", "", attr
    authored = str(getattr(v, "path", v))
    resolved = str(getattr(v, "resolvedPath", "") or "")
    if not resolved and authored and os.path.isabs(authored):
        resolved = authored
    if not resolved and authored and UDIM_TOKEN in authored:
        # Ar does not resolve a UDIM pattern: anchor it to the layer that authors it
        layer = attr.GetPropertyStack(time)[0].layer if attr.GetPropertyStack(time) else None
        resolved = layer.ComputeAbsolutePath(authored) if layer is not None else authored
    return authored, resolved, attr


TEXTURE = "texture"
LIGHT_TEXTURE = "light texture"
MTLX_INCLUDE = "mtlx include"
LIGHT_TEXTURE_ATTR = "inputs:texture:file"
UDIM_TILES = "1[0-9][0-9][0-9]"


@dataclass(frozen=True)
class InputFile:
    """One file the stage reads: ``kind`` (TEXTURE, LIGHT_TEXTURE, MTLX_INCLUDE), ``prim`` (the node,
    light or document that names it), ``file`` (as authored; a UDIM tile: the pattern with its
    number), ``path`` (as resolved; "" when it resolves to nothing)."""

    kind: str
    prim: str
    file: str
    path: str


def udim_tiles(pattern: str) -> list[tuple[str, str]]:
    """(tile number, file) of each file on disk that a ``<UDIM>`` pattern names, sorted."""

    head, tail = pattern.split(UDIM_TOKEN, 1)
    files = sorted(glob.glob(glob.escape(pattern).replace(glob.escape(UDIM_TOKEN), UDIM_TILES)))
    return [(f[len(head):len(f) - len(tail)], f) for f in files]


def _prims(stage: Any) -> Iterator[Any]:
    """Every prim the stage composes, each instance prototype's once."""
    from pxr import Usd

    yield from stage.Traverse()
    for proto in stage.GetPrototypes():
        yield from Usd.PrimRange(proto)


def _times(attr: Any) -> list[Any]:
    from pxr import Usd

    return [Usd.TimeCode.Default(), *attr.GetTimeSamples()]


def _texture_files(prim: Any) -> Iterator[tuple[str, str]]:
    """(authored, resolved) of a texture node's ``file`` input, at every time it has a value."""
    from pxr import UsdShade


    sid = str(UsdShade.Shader(prim).GetShaderId() or "")
    if sid != UV_TEXTURE_ID and not MX_IMAGE.match(sid):
        return
    inp = UsdShade.Shader(prim).GetInput("file")
    if not inp:
        return
    attrs = inp.GetValueProducingAttributes()
    for time in _times(attrs[0] if attrs else inp.GetAttr()):
        authored, resolved, _attr = texture_file_input(UsdShade.Shader(prim), time)
        if authored:
            yield authored, resolved


def _light_files(prim: Any) -> Iterator[tuple[str, str]]:
    attr = prim.GetAttribute(LIGHT_TEXTURE_ATTR)
    if not attr or not attr.HasAuthoredValue():
        return
    for time in _times(attr):
        value = attr.Get(time)
        authored = str(getattr(value, "path", "") or "")
        if authored:
            resolved = str(getattr(value, "resolvedPath", "") or "")
            yield authored, resolved or (authored if os.path.isabs(authored) else "")


def _expanded(kind: str, prim: str, authored: str, resolved: str) -> Iterator[InputFile]:

    if UDIM_TOKEN not in resolved:
        yield InputFile(kind, prim, authored, resolved)
        return
    tiles = udim_tiles(resolved)
    if not tiles:  # no tile at all: listed as missing, the reader says so where it is used
        yield InputFile(kind, prim, authored, "")
    for number, tile in tiles:
        yield InputFile(kind, prim, authored.replace(UDIM_TOKEN, number), tile)


def stage_input_files(stage: Any) -> list[InputFile]:
    """Every texture, light texture and MaterialX include the stage names, once each, sorted by
    kind and path (see the module's text)."""
    from pxr import UsdShade

    from .mtlx import included_documents, stand_in_origin

    seen: dict[tuple[str, str, str], InputFile] = {}

    def add(entries: Iterator[InputFile]) -> None:
        for entry in entries:
            seen.setdefault((entry.kind, entry.path or entry.file, entry.file), entry)

    for prim in _prims(stage):
        if prim.IsA(UsdShade.Shader):
            for authored, resolved in _texture_files(prim):
                add(_expanded(TEXTURE, str(prim.GetPath()), authored, resolved))
        else:
            for authored, resolved in _light_files(prim):
                add(_expanded(LIGHT_TEXTURE, str(prim.GetPath()), authored, resolved))
    for layer in stage.GetUsedLayers():
        origin = stand_in_origin(layer)
        for doc in included_documents(origin) if origin else ():
            add(iter([InputFile(MTLX_INCLUDE, origin, doc, doc)]))
    return sorted(seen.values(), key=lambda e: (e.kind, e.path or e.file, e.file))
