"""What pointsss understood of each UsdLux light: the inputs it read, defaulted and ignored.

One record per light (plain data, for Stats.1 and ``pointsss inspect``):

    {"prim": "/Lights/Key", "kind": "rect",
     "read": {"inputs:intensity": 5.0, ...},          # authored and used
     "defaulted": {"inputs:exposure": 0.0, ...},      # used, not authored: the schema's fallback
     "ignored": [{"input": "inputs:shaping:cone:angle", "why": "..."}]}   # authored, not used

Only the light's own inputs are listed (``inputs:*``, ``treatAsPoint``, the
light and shadow link collections and ``light:filters``); its transform is
always read.
"""

from __future__ import annotations

import math
from typing import Any

#: Inputs every kind of light uses.
_COMMON = ("inputs:intensity", "inputs:exposure", "inputs:color", "inputs:enableColorTemperature",
           "inputs:shadow:enable")

#: Inputs each kind uses on top of _COMMON.
USED_INPUTS: dict[str, tuple[str, ...]] = {
    "distant": ("inputs:angle", "inputs:normalize"),
    "sphere": ("inputs:radius", "treatAsPoint", "inputs:normalize"),
    "rect": ("inputs:width", "inputs:height", "inputs:texture:file", "inputs:normalize"),
    "disk": ("inputs:radius", "inputs:normalize"),
    "dome": ("inputs:texture:file", "inputs:texture:format"),
}

#: Why an authored input is not used (by name, or by namespace prefix ending in ':').
_WHY_IGNORED = {
    "inputs:diffuse": "a renderer's diffuse-lobe multiplier: the baked irradiance takes the light's full emission",
    "inputs:specular": "a renderer's specular-lobe multiplier: subsurface irradiance has no specular lobe",
    "inputs:normalize": "a dome has no area to normalise by",
    "inputs:shaping:": "ShapingAPI (cone, focus, IES) is not modelled: the light emits unshaped",
    "inputs:shadow:": "ShadowAPI colour, distance and falloff are not modelled: shadows are black and unbounded",
    "inputs:colorTemperature": "inputs:enableColorTemperature is off",
    "inputs:texture:format": "only a DomeLight's texture has a format",
    "inputs:guideRadius": "a viewport guide, not emission",
    "light:filters": "light filters are not modelled",
    "inputs:": "not an input of this light type, or not modelled",
}

_LINKS = ("lightLink", "shadowLink")


def plain_value(v: Any) -> Any:
    """A JSON-safe form of a USD value."""
    if v is None or isinstance(v, (bool, int, str)):
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else str(v)
    if hasattr(v, "path") and hasattr(v, "resolvedPath"):  # Sdf.AssetPath
        return v.path
    try:
        return [plain_value(x) for x in v]
    except TypeError:
        return str(v)


def _why(name: str) -> str:
    if name in _WHY_IGNORED:
        return _WHY_IGNORED[name]
    for key in sorted(_WHY_IGNORED, key=len, reverse=True):
        if key.endswith(":") and name.startswith(key):
            return _WHY_IGNORED[key]
    return "not modelled"


def understood_light(prim: Any, kind: str, tc: Any, temperature_on: bool) -> dict[str, Any]:
    """The record above for one light prim read as ``kind`` at time code ``tc``."""
    from pxr import Usd

    used = set(_COMMON) | set(USED_INPUTS.get(kind, ()))
    if temperature_on:
        used.add("inputs:colorTemperature")
    read: dict[str, Any] = {}
    defaulted: dict[str, Any] = {}
    ignored: list[dict[str, str]] = []
    for attr in prim.GetAttributes():
        name = attr.GetName()
        if not (name.startswith("inputs:") or name == "treatAsPoint"):
            continue
        authored = attr.HasAuthoredValue() or bool(attr.GetConnections())
        if name in used:
            value = plain_value(attr.Get(tc))
            if name == "inputs:texture:file" and not value:
                value, authored = "none: the light's colour alone", False
            (read if authored else defaulted)[name] = value
        elif authored:
            ignored.append({"input": name, "why": _why(name)})
    if "inputs:shadow:enable" not in read:  # ShadowAPI's fallback, also where the API is not applied
        defaulted.setdefault("inputs:shadow:enable", True)
    for link in _LINKS:
        api = Usd.CollectionAPI(prim, link)
        parts = {"includeRoot": api.GetIncludeRootAttr(), "expansionRule": api.GetExpansionRuleAttr()}
        rels = {"includes": api.GetIncludesRel(), "excludes": api.GetExcludesRel()}
        entry: dict[str, Any] = {k: plain_value(a.Get(tc)) for k, a in parts.items() if a and a.HasAuthoredValue()}
        entry.update({k: [str(t) for t in r.GetTargets()] for k, r in rels.items() if r and r.HasAuthoredTargets()})
        key = f"collection:{link}"
        if entry:
            read[key] = entry
        else:
            defaulted[key] = "every mesh" + (" receives light" if link == "lightLink" else " casts shadows")
    filters = prim.GetRelationship("light:filters")
    if filters and filters.GetTargets():
        ignored.append({"input": "light:filters", "why": _why("light:filters")})
    return {"prim": str(prim.GetPath()), "kind": kind, "read": read, "defaulted": defaulted, "ignored": ignored}
