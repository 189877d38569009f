"""The sidecar layer a bake leaves in its cloud store: ``CLOUD/pointsss.usda``.

A pipeline finds a frame's bake through USD by opening that layer. Its
``/PointsssBake`` prim records::

    asset    pointsss:cloud         @./@                 the store (relative to the layer)
    asset    pointsss:manifest      @./manifest.json@
    string   pointsss:manifestId    content hash of the manifest
    asset    pointsss:stage         the stage (absolute when it was a file path)
    string   pointsss:stageAsGiven  the stage path as given to the bake
    string   pointsss:stageHash
    double   pointsss:frame, pointsss:timeCode
    string   pointsss:codec;  int64 pointsss:points
    /PointsssBake/Groups/<name>:  string pointsss:name, int pointsss:groupId,
                                  string[] pointsss:prims, int64 pointsss:count

Nothing is written into the input stage's layers: the sidecar is a layer of
its own, built in memory and written atomically.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

from ..atomic import write_bytes_atomic
from ..errors import CloudError, NotFoundError
from ..outputs import SIDECAR

SIDECAR_NAME = "pointsss.usda"
PRIM_PATH = "/PointsssBake"


def _prim_name(name: str, used: set[str]) -> str:
    base = re.sub(r"[^A-Za-z0-9_]", "_", name) or "group"
    if base[0].isdigit():
        base = "_" + base
    out, i = base, 1
    while out in used:
        i += 1
        out = f"{base}_{i}"
    used.add(out)
    return out


def sidecar_text(manifest: dict[str, Any]) -> str:
    """The sidecar layer for ``manifest`` as usda text."""
    from pxr import Sdf, Usd, Vt

    layer = Sdf.Layer.CreateAnonymous(".usda")
    stage = Usd.Stage.Open(layer)
    prim = stage.DefinePrim(PRIM_PATH, "Scope")
    stage.SetDefaultPrim(prim)
    layer.documentation = "pointsss bake of one frame: open this layer to find the cloud store"

    def attr(p, name, type_, value):
        p.CreateAttribute(f"pointsss:{name}", type_, custom=True).Set(value)

    attr(prim, "cloud", Sdf.ValueTypeNames.Asset, Sdf.AssetPath("./"))
    attr(prim, "manifest", Sdf.ValueTypeNames.Asset, Sdf.AssetPath("./manifest.json"))
    attr(prim, "manifestId", Sdf.ValueTypeNames.String, manifest["id"])
    # a stage given as a file path relative to the bake's working directory would resolve against
    # this layer's folder instead: record it absolute, and the path as given beside it
    given = manifest["stage"]["path"]
    stage_asset = os.path.abspath(given) if given and os.path.isfile(given) else given
    attr(prim, "stage", Sdf.ValueTypeNames.Asset, Sdf.AssetPath(stage_asset))
    attr(prim, "stageAsGiven", Sdf.ValueTypeNames.String, given)
    attr(prim, "stageHash", Sdf.ValueTypeNames.String, manifest["stage"].get("hash") or "")
    attr(prim, "frame", Sdf.ValueTypeNames.Double, float(manifest["frame"]))
    attr(prim, "timeCode", Sdf.ValueTypeNames.Double, float(manifest["time_code"]))
    attr(prim, "codec", Sdf.ValueTypeNames.String, manifest["store"]["codec"])
    attr(prim, "points", Sdf.ValueTypeNames.Int64, int(manifest["counts"]["points"]))
    groups = stage.DefinePrim(PRIM_PATH + "/Groups", "Scope")
    used: set[str] = set()
    for g in manifest["groups"]:
        gp = stage.DefinePrim(groups.GetPath().AppendChild(_prim_name(g["name"], used)), "Scope")
        attr(gp, "name", Sdf.ValueTypeNames.String, g["name"])
        attr(gp, "groupId", Sdf.ValueTypeNames.Int, int(g["id"]))
        attr(gp, "prims", Sdf.ValueTypeNames.StringArray, Vt.StringArray(list(g["prims"])))
        attr(gp, "count", Sdf.ValueTypeNames.Int64, int(g["count"]))
    return layer.ExportToString()


def write_sidecar(cloud_dir: str | os.PathLike[str], manifest: dict[str, Any]) -> Path:
    """Write ``CLOUD/pointsss.usda`` atomically; returns its path."""
    path = Path(cloud_dir) / SIDECAR_NAME
    write_bytes_atomic(path, sidecar_text(manifest).encode(), ours=SIDECAR)
    return path


def read_sidecar(path: str | os.PathLike[str]) -> dict[str, Any]:
    """What a sidecar layer (or the cloud directory holding one) records, with the store path resolved."""
    from pxr import Sdf, Usd

    p = Path(path)
    if p.is_dir():
        p = p / SIDECAR_NAME
    if not p.is_file():
        raise NotFoundError(f"sidecar layer {p} does not exist: is this a pointsss bake?")
    stage = Usd.Stage.Open(str(p))
    prim = stage.GetPrimAtPath(PRIM_PATH) if stage else None
    if not prim:
        raise CloudError(f"sidecar layer {p} has no {PRIM_PATH} prim: re-run the bake")
    out: dict[str, Any] = {}
    for a in prim.GetAttributes():
        v = a.Get()
        out[a.GetName().split(":", 1)[-1]] = v.path if isinstance(v, Sdf.AssetPath) else v
    layer = stage.GetRootLayer()
    out["cloud_resolved"] = os.path.normpath(Sdf.ComputeAssetPathRelativeToLayer(layer, out["cloud"]))
    out["groups"] = [{a.GetName().split(":", 1)[-1]: (list(a.Get()) if a.GetName().endswith("prims") else a.Get())
                      for a in g.GetAttributes()} for g in prim.GetChild("Groups").GetChildren()]
    return out
