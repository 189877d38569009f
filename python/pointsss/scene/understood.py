"""What pointsss understood of a shot's materials and lights, for Stats.1 and ``pointsss inspect``.

Per Material prim (the same reading as the bake, pointsss.scene.materials):

    {"prim": "/Looks/Skin", "shader": "/Looks/Skin/Surface", "form": "standard_surface",
     "subsurface": true,
     "read": {"subsurface_color": [...], ...},        # authored and used
     "defaulted": {"subsurface_scale": 1.0, ...},     # used, not authored: the node definition's default
     "ignored": [{"input": "base_color", "why": "..."}]}

A material without subsurface is listed with ``"subsurface": false`` (its
meshes only occlude); one whose inputs are invalid carries ``"error"``.
The lights' records come from LightRig.from_stage (pointsss.lighting.understood).
"""

from __future__ import annotations

from typing import Any

from pointsss.errors import PointsssError
from pointsss.scene import materials as mt

#: The inputs each form uses: on the surface shader, and on the Material prim (overrides).
FORM_INPUTS: dict[str, tuple[str, ...]] = {
    "standard_surface": ("subsurface", "subsurface_color", "subsurface_radius", "subsurface_scale", "specular_IOR"),
    "openpbr": ("subsurface_weight", "subsurface_color", "subsurface_radius", "subsurface_radius_scale",
                "specular_ior"),
    "pxr_surface": ("subsurfaceGain", "subsurfaceColor", "subsurfaceDmfp", "subsurfaceDmfpColor"),
    "physical": (),
}
MATERIAL_INPUTS = {"physical": ("pointsss:sigma_a", "pointsss:sigma_s_prime", "pointsss:eta", "pointsss:profile"),
                   "": ("pointsss:eta", "pointsss:profile")}

#: Defaults pointsss applies where the form has no node definition (RenderMan's PxrSurface).
_PXR_DEFAULTS = {"subsurfaceColor": [0.830, 0.791, 0.753], "subsurfaceDmfp": 10.0,
                 "subsurfaceDmfpColor": [0.851, 0.557, 0.395]}

_WHY_SHADER = {
    "subsurface_anisotropy": "not modelled: the diffusion profiles are isotropic",
    "subsurface_type": "not modelled: the profile is pointsss:profile's (Burley unless set)",
    "subsurfaceType": "not modelled: the profile is pointsss:profile's (Burley unless set)",
}
_WHY_SURFACE = "a surface-lobe input: pointsss bakes subsurface irradiance only; the renderer shades the rest"


def _plain(v: Any) -> Any:
    from pointsss.lighting.understood import plain_value

    return plain_value(v)


def _form(sss: mt.SSSMaterial | None, shader: Any) -> str:
    if sss is not None:
        return sss.source
    sid = mt.shader_id(shader) if shader is not None else ""
    if sid.startswith(mt.STANDARD_SURFACE_ID):
        return "standard_surface"
    if sid.startswith(mt.OPENPBR_ID):
        return "openpbr"
    if sid == mt.PXR_SURFACE_ID:
        return "pxr_surface"
    return sid or "unknown"


def _default(form: str, shader: Any, name: str) -> Any:
    if form == "pxr_surface":
        return _PXR_DEFAULTS.get(name)
    sid = mt.shader_id(shader) or (mt.STANDARD_SURFACE_ID if form == "standard_surface" else mt.OPENPBR_ID)
    try:
        return _plain(mt.nodedef_default(sid, name))
    except (KeyError, PointsssError):
        return None


def understood_material(material: Any, time: Any, meters_per_unit: float) -> dict[str, Any]:
    """The record above for one UsdShade.Material at time code ``time``."""
    prim = material.GetPrim()
    rec: dict[str, Any] = {"prim": str(prim.GetPath()), "read": {}, "defaulted": {}, "ignored": []}
    try:
        sss = mt.read_sss_material(material, time, meters_per_unit)
    except PointsssError as err:
        sss = None
        rec["error"] = str(err)
    shaders = mt._surface_shaders(material)
    shader = None
    if sss is not None and sss.extra.get("shader"):
        shader = next((s for s in shaders if str(s.GetPath()) == sss.extra["shader"]), None)
    elif shaders:
        shader = shaders[0]
    form = _form(sss, shader)
    rec.update({"shader": str(shader.GetPath()) if shader is not None else None, "form": form,
                "subsurface": sss is not None})
    if sss is not None:
        rec["profile"] = sss.profile_kind
        rec["eta"] = float(sss.eta)
    textured = set((sss.extra.get("textured_inputs") if sss is not None else None) or [])
    textures = dict(getattr(sss, "textures", None) or {}) if sss is not None else {}
    used = FORM_INPUTS.get(form, ())
    for name in MATERIAL_INPUTS["physical" if form == "physical" else ""]:
        attr = prim.GetAttribute(name)
        if attr and attr.HasAuthoredValue():
            rec["read"][name] = _plain(attr.Get(time))
    if shader is None or form == "physical":
        if form == "physical" and shader is not None:
            rec["ignored"] += [{"input": i.GetBaseName(), "why": "the Material's pointsss:sigma_a/sigma_s_prime "
                                "take precedence over its shader"} for i in shader.GetInputs() if _authored(i)]
        return rec
    for inp in shader.GetInputs():
        name = inp.GetBaseName()
        if name in used:
            tex = textures.get(name)
            if tex is not None:  # read per point through OpenImageIO (pointsss.scene.textures)
                rec["read"][name] = {"texture": tex.file, "node": tex.node, "node_id": tex.node_id,
                                     "colorspace": "sRGB" if tex.srgb else "linear"}
                continue
            if name in textured:
                rec["ignored"].append({"input": name, "why": "driven by a node pointsss does not evaluate (only "
                                       "image, tiledimage and UsdUVTexture are read): its authored constant (or "
                                       "the default) is used"})
            if _authored(inp):
                attr = inp.GetValueProducingAttributes()
                rec["read"][name] = _plain(attr[0].Get(time) if attr else inp.Get(time))
        elif _authored(inp):
            rec["ignored"].append({"input": name, "why": _WHY_SHADER.get(name, _WHY_SURFACE)})
    if sss is not None:
        for name in used:
            if name not in rec["read"]:
                rec["defaulted"][name] = _default(form, shader, name)
    if sss is None and "error" not in rec:
        rec["why_no_subsurface"] = ("no subsurface weight > 0 on a recognised surface shader "
                                    f"({', '.join(FORM_INPUTS)}): its meshes only occlude")
    return rec


def _authored(inp: Any) -> bool:
    return bool(inp.GetAttr().HasAuthoredValue() or inp.HasConnectedSource())


def understood_materials(stage: Any, time: Any, meters_per_unit: float | None = None) -> list[dict[str, Any]]:
    """Records of every Material prim of the stage (instance proxies included), in path order."""
    from pxr import Usd, UsdGeom, UsdShade

    mpu = float(meters_per_unit) if meters_per_unit else float(UsdGeom.GetStageMetersPerUnit(stage))
    out = []
    for prim in stage.Traverse(Usd.TraverseInstanceProxies()):
        if prim.IsA(UsdShade.Material):
            out.append(understood_material(UsdShade.Material(prim), time, mpu))
    return sorted(out, key=lambda r: r["prim"])


def understood_shot(stage: Any, time: Any, meters_per_unit: float | None = None) -> dict[str, Any]:
    """{"lights": [...], "materials": [...]} for a stage at one time code (None: the default time)."""
    from pxr import Usd

    from pointsss.lighting import LightRig

    if time is None:
        time = Usd.TimeCode.Default()

    try:
        lights = LightRig.from_stage(stage, time, meters_per_unit=meters_per_unit).understood
    except PointsssError as err:  # a light that cannot be read: the listing says so rather than failing
        lights = [{"prim": "?", "kind": "?", "read": {}, "defaulted": {}, "ignored": [], "error": str(err)}]
    return {"lights": lights, "materials": understood_materials(stage, time, meters_per_unit)}
