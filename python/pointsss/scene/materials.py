"""Subsurface materials read from a USD material binding.

usd-core's Sdr registry knows neither the MaterialX ``ND_*`` node ids nor the
RenderMan ``Pxr*`` ids, so the surface shader's inputs are read by name. The
forms recognised (first match wins):

1. Explicit physical coefficients on the Material prim:
   ``pointsss:sigma_a`` and ``pointsss:sigma_s_prime`` (color3, per mm),
   ``pointsss:eta`` (default 1.4), ``pointsss:profile`` = dipole|burley|mc
   (default dipole; mc is tabulated for eta 1 only, so it needs ``pointsss:eta`` = 1).
2. MaterialX standard_surface (``ND_standard_surface_surfaceshader``):
   ``subsurface`` > 0, ``subsurface_color`` (color3, the albedo),
   ``subsurface_radius`` (color3) × ``subsurface_scale`` (float) = the mean
   free path per channel, in scene units.
3. OpenPBR (``ND_open_pbr_surface_surfaceshader``): ``subsurface_weight`` > 0,
   ``subsurface_color``, ``subsurface_radius`` (float) ×
   ``subsurface_radius_scale`` (color3), in scene units.
4. RenderMan PxrSurface: ``subsurfaceGain`` > 0, ``subsurfaceColor``,
   ``subsurfaceDmfp`` (float, mm) × ``subsurfaceDmfpColor`` (color3).

Artist forms (2–4) default to the Burley (normalized diffusion) profile; the
Material prim's ``pointsss:profile`` and ``pointsss:eta`` override profile
and η on any form. η otherwise comes from ``specular_IOR`` /
``specular_ior``. Unauthored inputs of forms 2 and 3 take the node
definition's default from MaterialX's standard library (η 1.5, subsurface
radius, scale, weight and colour); PxrSurface's defaults are RenderMan's
(η 1.4, which PxrSurface has no input for), and the physical form's η is 1.4.

Real material values: a channel whose mean free path is 0 has no transport
and is shaded as local diffuse (M = albedo · E, pointsss.profiles); an
albedo in (MAX_ALBEDO, 1] is clamped to MAX_ALBEDO and the clamp recorded
in ``SSSMaterial.clamped`` (and so in the cloud manifest).

All lengths in an SSSMaterial are in scene units: per-mm values are converted
with the stage's ``metersPerUnit``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pointsss.errors import InputError
from pointsss.profiles import MAX_ALBEDO
from pointsss.scene.mtlx import nodedef_defaults
from pointsss.scene.textures import TextureInput, check_file, texture_of

#: η of the physical form and of PxrSurface (which has no IOR input for its subsurface lobe)
DEFAULT_ETA = 1.4
PROFILE_KINDS = ("dipole", "burley", "mc")

STANDARD_SURFACE_ID = "ND_standard_surface_surfaceshader"
OPENPBR_ID = "ND_open_pbr_surface_surfaceshader"
PXR_SURFACE_ID = "PxrSurface"

MM_PER_METER = 1000.0


def mm_to_scene_units(length_mm, meters_per_unit: float):
    """A length in mm expressed in scene units."""
    return np.asarray(length_mm, dtype=np.float64) / (MM_PER_METER * meters_per_unit)


@dataclass
class SSSMaterial:
    """A subsurface material in scene units.

    source: the form it came from: "physical", "standard_surface", "openpbr", "pxr_surface".
    material_path: the USD Material prim.
    profile_kind: "dipole", "burley" or "mc".
    albedo, mfp: (3,) diffuse albedo in [0, 1] and mean free path (scene units),
        for the artist forms; None for the physical form.
    sigma_a, sigma_s_prime: (3,) per scene unit, for the physical form; None otherwise.
    eta: relative index of refraction.
    weight: the subsurface weight / gain as authored (1 for the physical form).
    """

    source: str
    profile_kind: str
    eta: float = DEFAULT_ETA
    albedo: np.ndarray | None = None
    mfp: np.ndarray | None = None
    sigma_a: np.ndarray | None = None
    sigma_s_prime: np.ndarray | None = None
    weight: float = 1.0
    material_path: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    #: clamps applied to authored values: {"input", "original", "clamped"} each
    clamped: list[dict[str, Any]] = field(default_factory=list)
    #: inputs read from textures (pointsss.scene.textures.TextureInput), by input name
    textures: dict[str, Any] = field(default_factory=dict)
    #: the constant value of every input the profile and weight come from (a texture's input: its
    #: authored fallback), and "mfp_unit" (scene units per authored length unit), for point_values
    inputs: dict[str, Any] = field(default_factory=dict)
    _bounds: Any = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        where = f"material {self.material_path or '<unnamed>'}"
        if self.profile_kind not in PROFILE_KINDS:
            raise InputError(f"{where}: pointsss:profile must be one of {PROFILE_KINDS}, "
                             f"not {self.profile_kind!r}")
        self.eta = _check_scalar(self.eta, where, "eta", lo=1e-3)
        if self.profile_kind == "mc":
            from pointsss.mc_table import VENDORED

            if self.eta not in VENDORED:
                raise InputError(f"{where}: the mc profile is tabulated for eta {sorted(VENDORED)} only, got eta "
                                 f"{self.eta}: author pointsss:eta = 1 on the Material, or choose pointsss:profile "
                                 "dipole or burley")
        self.weight = _check_scalar(self.weight, where, "weight", lo=0.0)
        for name in ("albedo", "mfp", "sigma_a", "sigma_s_prime"):
            v = getattr(self, name)
            if v is not None:
                setattr(self, name, _check_color(v, where, name))
        if self.sigma_a is not None or self.sigma_s_prime is not None:
            if self.sigma_a is None or self.sigma_s_prime is None:
                raise InputError(f"{where}: pointsss:sigma_a and pointsss:sigma_s_prime must both be authored")
        elif self.albedo is None or self.mfp is None:
            raise InputError(f"{where}: needs albedo and mfp, or sigma_a and sigma_s_prime")
        if self.albedo is not None and (np.any(self.albedo < 0.0) or np.any(self.albedo > 1.0)):
            raise InputError(f"{where}: {ALBEDO_INPUTS.get(self.source, 'subsurface colour')} (albedo) "
                             f"{self.albedo.tolist()} lies outside [0, 1]; clamp it in the look")
        if self.albedo is not None and np.any(self.albedo > MAX_ALBEDO):
            self._clamp_albedo()
        if self.mfp is not None and not np.any(self.mfp > 0.0):
            raise InputError(f"{where}: {PROFILE_INPUTS.get(self.source, 'subsurface radius')} (mean free path) "
                             f"{self.mfp.tolist()} is 0 in every channel: no light travels under the surface; "
                             "give a radius, or set the subsurface weight to 0 for a plain diffuse material")
        if self.sigma_a is not None and np.any(self.sigma_a <= 0.0):
            raise InputError(f"{where}: pointsss:sigma_a {self.sigma_a.tolist()} must be > 0 in every channel "
                             "(a medium that absorbs nothing has no finite diffusion length)")

    def _clamp_albedo(self) -> None:
        """Albedo 1 reflects all light, which no profile takes: clamp to MAX_ALBEDO, recorded."""
        original = [float(v) for v in self.albedo]
        self.albedo = np.minimum(self.albedo, MAX_ALBEDO)
        self.clamped.append({"input": ALBEDO_INPUTS.get(self.source, "subsurface colour"), "original": original,
                             "clamped": [float(v) for v in self.albedo]})

    def clamp_warnings(self) -> list[str]:
        """One line per clamp, naming the material and input."""
        def short(v):
            return [float(f"{x:.4g}") for x in v]

        return [f"material {self.material_path}: {c['input']} {short(c['original'])} clamped to "
                f"{short(c['clamped'])} (an albedo of 1 absorbs nothing; the profiles take at most {MAX_ALBEDO})"
                for c in self.clamped]

    # -- profile ---------------------------------------------------------

    def make_profile(self):
        """The pointsss profile (Dipole, Burley or MonteCarlo) in scene units."""
        from pointsss import profiles

        if self.profile_kind == "mc":
            if self.sigma_a is not None:
                return profiles.MonteCarlo.from_coefficients(tuple(self.sigma_a), tuple(self.sigma_s_prime), self.eta)
            return profiles.MonteCarlo(tuple(self.albedo), tuple(self.mfp), eta=self.eta)
        if self.profile_kind == "dipole":
            if self.sigma_a is not None:
                return profiles.Dipole(tuple(self.sigma_a), tuple(self.sigma_s_prime), self.eta)
            return profiles.Dipole.from_albedo_mfp(tuple(self.albedo), tuple(self.mfp), self.eta)
        if self.albedo is None:
            albedo, mfp = _burley_albedo_mfp(self.sigma_a, self.sigma_s_prime, self.eta)
        else:
            albedo, mfp = self.albedo, self.mfp
        return profiles.Burley(tuple(albedo), tuple(mfp), eta=self.eta)

    @property
    def mean_free_path(self) -> np.ndarray:
        """(3,) mean free path 1/σtr in scene units, whichever form (0 in a channel without transport)."""
        if self.mfp is not None:
            return self.mfp
        sigma_t = self.sigma_a + self.sigma_s_prime
        return 1.0 / np.sqrt(3.0 * self.sigma_a * sigma_t)

    @property
    def shortest_mfp(self) -> float:
        """The smallest non-zero mean free path, scene units: the one sample density follows
        (a channel without transport is local diffuse and needs no samples). With textured
        radius or scale inputs, the smallest non-zero value the textures can give (their
        constant fallbacks do not count)."""
        return self.shortest_mfp_over(None)

    @property
    def longest_mfp(self) -> float:
        """The largest mean free path any point can have, scene units (for culling margins)."""
        mfp = self.mean_free_path
        if self.textures:
            mfp = np.concatenate([mfp, self.mfp_bounds()[1]])
        return float(np.max(mfp))

    def _form_inputs(self) -> tuple[str, str, str, str]:
        return FORM_INPUTS[self.source]  # type: ignore[return-value]

    def _range(self, name: str, st_box=None) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) per channel (3,) of an input over its texture (the part st_box reads), or its constant."""
        from pointsss.scene.textures import value_range

        if name in self.textures:
            lo, hi = value_range(self.textures[name], self.material_path, st_box)
            return _rgb3(lo), _rgb3(hi)
        c = _rgb3(self.inputs[name])
        return c, c

    def mfp_bounds(self, st_box: tuple[float, float, float, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(3,) smallest and largest mean free path over the textures, scene units, per channel;
        with ``st_box`` (s0, t0, s1, t1), over the part of the textures those st read."""
        if self._bounds is None:
            self._bounds = {}
        if st_box not in self._bounds:
            _color, radius, scale, _weight = self._form_inputs()
            r_lo, r_hi = self._range(radius, st_box)
            s_lo, s_hi = self._range(scale, st_box)
            unit = float(self.inputs.get("mfp_unit", 1.0))
            self._bounds[st_box] = (np.maximum(r_lo * s_lo * unit, 0.0), np.maximum(r_hi * s_hi * unit, 0.0))
        return self._bounds[st_box]

    def shortest_mfp_over(self, st_box: tuple[float, float, float, float] | None) -> float:
        """shortest_mfp over the part of the textures st in ``st_box`` read (a mesh's st bounds):
        the bake's density follows the values a mesh can show, not the whole image's."""
        mfp = self.mean_free_path
        if self.textures:
            lo, hi = self.mfp_bounds(st_box)
            # a channel whose texture reaches 0 is local diffuse there; its smallest non-zero value is
            # unknown (pixel statistics give the minimum only): the constant fallback's, or the largest
            mfp = np.where(lo > 0.0, lo, np.where(mfp > 0.0, np.minimum(mfp, hi), hi))
            if not np.any(mfp > 0.0):
                mfp = self.mean_free_path
        return float(np.min(mfp[mfp > 0.0]))

    def point_values(self, st: np.ndarray, dst: np.ndarray) -> dict[str, np.ndarray]:
        """Per point the material's albedo (N,3), mean free path (N,3, scene units) and
        weight (N,), textures looked up at st (N,2) with footprint dst (N,2) in st units.
        Albedos above MAX_ALBEDO are clamped to it (``clamped``: how many points), negative
        values to 0."""
        from pointsss.scene.textures import lookup

        n = len(st)

        def get(name: str) -> np.ndarray:
            if name in self.textures:
                return _rgb3_rows(lookup(self.textures[name], self.material_path, st, dst))
            return np.broadcast_to(_rgb3(self.inputs[name]), (n, 3))

        color, radius, scale, weight = self._form_inputs()
        raw = get(color)
        albedo = np.clip(raw, 0.0, MAX_ALBEDO)
        mfp = np.maximum(get(radius) * get(scale) * float(self.inputs.get("mfp_unit", 1.0)), 0.0)
        w = np.maximum(get(weight)[:, 0], 0.0)
        return {"albedo": np.ascontiguousarray(albedo), "mfp": np.ascontiguousarray(mfp), "weight": w,
                "clamped": np.array(int(np.count_nonzero(np.any(raw > MAX_ALBEDO, axis=1))))}

    # -- serialisation ---------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"source": self.source, "profile_kind": self.profile_kind,
                             "eta": float(self.eta), "weight": float(self.weight),
                             "material_path": self.material_path}
        for name in ("albedo", "mfp", "sigma_a", "sigma_s_prime"):
            v = getattr(self, name)
            d[name] = None if v is None else [float(x) for x in v]
        if self.extra:
            d["extra"] = {str(k): (list(v) if isinstance(v, (list, tuple)) else str(v)) for k, v in self.extra.items()}
        if self.clamped:
            d["clamped"] = [dict(c) for c in self.clamped]
        if self.textures:  # constant materials keep the record they always had
            d["textures"] = {k: t.to_dict() for k, t in sorted(self.textures.items())}
            d["inputs"] = {k: (list(v) if isinstance(v, (list, tuple, np.ndarray)) else v)
                           for k, v in sorted(self.inputs.items())}
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SSSMaterial:
        try:
            return cls(source=str(d["source"]), profile_kind=str(d["profile_kind"]), eta=d.get("eta", DEFAULT_ETA),
                       albedo=d.get("albedo"), mfp=d.get("mfp"), sigma_a=d.get("sigma_a"),
                       sigma_s_prime=d.get("sigma_s_prime"), weight=d.get("weight", 1.0),
                       material_path=str(d.get("material_path", "")), extra=dict(d.get("extra") or {}),
                       clamped=[dict(c) for c in d.get("clamped") or []],
                       textures={k: TextureInput.from_dict(t) for k, t in (d.get("textures") or {}).items()},
                       inputs={k: (np.asarray(v, np.float64) if isinstance(v, list) else v)
                               for k, v in (d.get("inputs") or {}).items()})
        except KeyError as e:
            raise InputError(f"SSS material record lacks {e.args[0]!r}") from None


def _rgb3(v) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    return np.full(3, a[0]) if a.size == 1 else a[:3]


def _rgb3_rows(a: np.ndarray) -> np.ndarray:
    """(N,k) texture values as (N,3): one channel repeated, a fourth (alpha) dropped."""
    return np.repeat(a[:, :1], 3, axis=1) if a.shape[1] < 3 else a[:, :3]


def _check_scalar(v, where: str, name: str, lo: float) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise InputError(f"{where}: {name} must be a number, not {v!r}") from None
    if not math.isfinite(x) or x < lo:
        raise InputError(f"{where}: {name} = {x} must be finite and >= {lo}")
    return x


def _check_color(v, where: str, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.ndim == 0:
        a = np.full(3, float(a))
    if a.shape != (3,):
        raise InputError(f"{where}: {name} must have 3 channels, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{where}: {name} {a.tolist()} is not finite")
    if np.any(a < 0.0):
        raise InputError(f"{where}: {name} {a.tolist()} is negative")
    return a


def _burley_albedo_mfp(sigma_a: np.ndarray, sigma_s_prime: np.ndarray, eta: float):
    """Physical coefficients as Burley's parameters: the total diffuse reflectance of a
    dipole (JMLH 2001) and the mean free path 1/σt' = 1/(σa + σs'), the length ℓ of
    Christensen & Burley's fit (not the dipole's diffusion length 1/σtr)."""
    sigma_t = sigma_a + sigma_s_prime
    alpha_p = sigma_s_prime / sigma_t
    fdr = -1.440 / eta**2 + 0.710 / eta + 0.668 + 0.0636 * eta
    a = (1.0 + fdr) / (1.0 - fdr)
    root = np.sqrt(3.0 * (1.0 - alpha_p))
    albedo = 0.5 * alpha_p * (1.0 + np.exp(-4.0 / 3.0 * a * root)) * np.exp(-root)
    return albedo, 1.0 / sigma_t


# ---------------------------------------------------------------------------
# USD side


def _attr_value(prim, name: str, time):
    attr = prim.GetAttribute(name)
    if not attr or not attr.HasAuthoredValue():
        return None
    return attr.Get(time)


def _input_value(shader, name: str, time, textured: list[str] | None = None, report: list[str] | None = None,
                 textures: dict[str, TextureInput] | None = None):
    """A shader input's value, following connections to interface inputs and
    other shaders' authored values; None when unauthored. An input driven by
    another node's output has no single value: its own authored value is the
    constant fallback, and its name is added to ``textured``; when that node is
    a texture pointsss reads (pointsss.scene.textures), it goes to ``textures``."""
    from pxr import UsdShade

    inp = shader.GetInput(name)
    if not inp:
        return None
    attrs = inp.GetValueProducingAttributes()
    if attrs:
        src = attrs[0]
        if UsdShade.Utils.GetType(src.GetName()) == UsdShade.AttributeType.Output:
            tex = texture_of(src, name, time) if textures is not None else None
            if tex is not None:
                textures[name] = tex
            if textured is not None:
                textured.append(name)
                if report is not None:
                    how = (f"read from texture {tex.file!r}" if tex is not None else
                           "ignored (only image, tiledimage and UsdUVTexture nodes are read; the fallback is used)")
                    report.append(f"{name}: {how}: driven by {_describe_source(src)}")
            attr = inp.GetAttr()
            return attr.Get(time) if attr.HasAuthoredValue() else None
        v = src.Get(time)
        if v is not None:
            return v
    return None


def nodedef_default(nodedef: str, name: str):
    """The default of input ``name`` in MaterialX's node definition ``nodedef``
    (the unversioned definition when the library lacks that version)."""
    try:
        return nodedef_defaults(nodedef).get(name)
    except KeyError:
        base = STANDARD_SURFACE_ID if nodedef.startswith(STANDARD_SURFACE_ID) else OPENPBR_ID
        return nodedef_defaults(base).get(name)


def _describe_source(attr) -> str:
    """The node behind a texture-driven input, with its file when it is an image node."""
    prim = attr.GetPrim()
    sid = prim.GetAttribute("info:id").Get() if prim.HasAttribute("info:id") else None
    text = f"{prim.GetPath()}" + (f" ({sid})" if sid else "")
    f = prim.GetAttribute("inputs:file")
    if f and f.HasAuthoredValue():
        v = f.Get()
        text += f", file {getattr(v, 'path', v)}"
    return text


def _surface_shaders(material):
    """The shaders behind the material's surface outputs, one per render
    context (``outputs:surface``, ``outputs:mtlx:surface``, ``outputs:ri:surface``...),
    following node-graph connections."""
    out = []
    seen = set()
    for output in material.GetSurfaceOutputs():
        parts = output.GetBaseName().split(":")
        context = parts[0] if len(parts) > 1 else ""
        shader, _name, _kind = material.ComputeSurfaceSource(context)
        if shader and shader.GetPath() not in seen:
            seen.add(shader.GetPath())
            out.append(shader)
    return out


def shader_id(shader) -> str:
    sid = shader.GetShaderId()
    if sid:
        return str(sid)
    return ""


def _vec(v) -> np.ndarray | None:
    if v is None:
        return None
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    return np.full(3, a[0]) if a.size == 1 else a


def read_sss_material(material, time, meters_per_unit: float) -> SSSMaterial | None:
    """The SSSMaterial of a UsdShade.Material, or None when it carries no
    subsurface. Raises InputError for invalid values, naming the prim and
    input, also when the values are valid but the profile they make is not
    (coefficients that overflow, lengths outside profiles.MIN_LENGTH..MAX_LENGTH)."""
    found = _read_sss_material(material, time, meters_per_unit)
    if found is not None:
        check_profile(found)
    return found


def _read_sss_material(material, time, meters_per_unit: float) -> SSSMaterial | None:
    prim = material.GetPrim()
    mpath = str(prim.GetPath())
    profile_override = _attr_value(prim, "pointsss:profile", time)
    eta_override = _attr_value(prim, "pointsss:eta", time)
    if profile_override is not None:
        profile_override = str(profile_override)

    sa = _attr_value(prim, "pointsss:sigma_a", time)
    ss = _attr_value(prim, "pointsss:sigma_s_prime", time)
    if sa is not None or ss is not None:
        per_mm = 1.0 / mm_to_scene_units(1.0, meters_per_unit)  # mm per scene unit
        sa_v = _checked_input(sa, mpath, "pointsss:sigma_a")
        ss_v = _checked_input(ss, mpath, "pointsss:sigma_s_prime")
        return SSSMaterial(source="physical", profile_kind=profile_override or "dipole",
                           eta=DEFAULT_ETA if eta_override is None else eta_override,
                           sigma_a=None if sa_v is None else sa_v * per_mm,
                           sigma_s_prime=None if ss_v is None else ss_v * per_mm,
                           material_path=mpath)

    for shader in _surface_shaders(material):
        sid = shader_id(shader)
        spath = str(shader.GetPath())
        names = {i.GetBaseName() for i in shader.GetInputs()}
        tex: list[str] = []
        report: list[str] = []
        maps: dict[str, TextureInput] = {}

        def value(name, default_from=None):
            v = _input_value(shader, name, time, tex, report, maps)
            if v is None and default_from is not None:
                v = nodedef_default(default_from, name)
            return v

        if sid.startswith(STANDARD_SURFACE_ID) or (not sid and "subsurface_scale" in names):
            nd = sid or STANDARD_SURFACE_ID  # a versioned nodedef (..._100) has its own defaults
            weight = value("subsurface", nd)
            if weight is None or float(weight) <= 0.0:
                continue
            color = _vec(value("subsurface_color", nd))
            radius = _checked_input(_vec(value("subsurface_radius", nd)), spath, "subsurface_radius")
            scale = _checked_input(value("subsurface_scale", nd), spath, "subsurface_scale")
            return _textured(SSSMaterial(source="standard_surface", profile_kind=profile_override or "burley",
                                         eta=_eta(eta_override, value("specular_IOR", nd)),
                                         albedo=_checked_input(color, spath, "subsurface_color"),
                                         mfp=radius * scale, weight=float(weight), material_path=mpath,
                                         extra=_extra(spath, tex, report)),
                             maps, {"subsurface": float(weight), "subsurface_color": color,
                                    "subsurface_radius": radius, "subsurface_scale": scale, "mfp_unit": 1.0})
        if sid.startswith(OPENPBR_ID) or (not sid and "subsurface_radius_scale" in names):
            nd = sid or OPENPBR_ID
            weight = value("subsurface_weight", nd)
            if weight is None or float(weight) <= 0.0:
                continue
            color = _vec(value("subsurface_color", nd))
            radius = _checked_input(value("subsurface_radius", nd), spath, "subsurface_radius")
            rscale = _checked_input(_vec(value("subsurface_radius_scale", nd)), spath, "subsurface_radius_scale")
            return _textured(SSSMaterial(source="openpbr", profile_kind=profile_override or "burley",
                                         eta=_eta(eta_override, value("specular_ior", nd)),
                                         albedo=_checked_input(color, spath, "subsurface_color"),
                                         mfp=radius * rscale, weight=float(weight), material_path=mpath,
                                         extra=_extra(spath, tex, report)),
                             maps, {"subsurface_weight": float(weight), "subsurface_color": color,
                                    "subsurface_radius": radius, "subsurface_radius_scale": rscale,
                                    "mfp_unit": 1.0})
        if sid == PXR_SURFACE_ID or (not sid and "subsurfaceDmfp" in names):
            gain = value("subsurfaceGain")
            if gain is None or float(gain) <= 0.0:
                continue
            color = _vec(value("subsurfaceColor"))
            dmfp = value("subsurfaceDmfp")
            dcolor = _vec(value("subsurfaceDmfpColor"))
            color = np.array([0.830, 0.791, 0.753]) if color is None else color  # PxrSurface defaults
            dmfp = 10.0 if dmfp is None else float(dmfp)
            dcolor = np.array([0.851, 0.557, 0.395]) if dcolor is None else dcolor
            _checked_input(dmfp, spath, "subsurfaceDmfp")
            _checked_input(dcolor, spath, "subsurfaceDmfpColor")
            return _textured(SSSMaterial(source="pxr_surface", profile_kind=profile_override or "burley",
                                         eta=_eta(eta_override, None),
                                         albedo=_checked_input(color, spath, "subsurfaceColor"),
                                         mfp=mm_to_scene_units(dmfp * dcolor, meters_per_unit), weight=float(gain),
                                         material_path=mpath, extra=_extra(spath, tex, report)),
                             maps, {"subsurfaceGain": float(gain), "subsurfaceColor": color,
                                    "subsurfaceDmfp": dmfp, "subsurfaceDmfpColor": dcolor,
                                    "mfp_unit": float(mm_to_scene_units(1.0, meters_per_unit))})
    return None


#: The authored inputs behind a material's mean free path, per form.
PROFILE_INPUTS = {"physical": "pointsss:sigma_a and pointsss:sigma_s_prime",
                  "standard_surface": "subsurface_radius × subsurface_scale",
                  "openpbr": "subsurface_radius × subsurface_radius_scale",
                  "pxr_surface": "subsurfaceDmfp × subsurfaceDmfpColor"}


#: The authored input behind a material's albedo, per form.
ALBEDO_INPUTS = {"physical": "pointsss:sigma_a and pointsss:sigma_s_prime", "standard_surface": "subsurface_color",
                 "openpbr": "subsurface_color", "pxr_surface": "subsurfaceColor"}


def check_profile(material: SSSMaterial):
    """The material's profile, or an InputError naming the material, its
    shader and the inputs the profile comes from when it cannot be built."""
    try:
        return material.make_profile()
    except InputError as err:
        where = material.extra.get("shader") or material.material_path or "<unnamed>"
        if str(err).startswith("albedo"):
            inputs = ALBEDO_INPUTS.get(material.source, "subsurface colour")
            got = f" (albedo {material.albedo.tolist()})" if material.albedo is not None else ""
        else:
            inputs = PROFILE_INPUTS.get(material.source, "subsurface inputs")
            mfp = material.mfp.tolist() if material.mfp is not None else None
            got = f" (mean free path {[float(f'{v:.4g}') for v in mfp]} scene units)" if mfp else ""
        raise InputError(f"material {material.material_path}: {where} inputs {inputs}{got} make no usable "
                         f"profile: {err}") from None


def _textured(material: SSSMaterial, maps: dict[str, TextureInput], inputs: dict[str, Any]) -> SSSMaterial:
    """The material with the textures that drive its profile and weight inputs (each file checked)."""
    used = {k: t for k, t in maps.items() if k in FORM_INPUTS[material.source]}
    for tex in used.values():
        check_file(tex, material.material_path)
    if used:
        material.textures = used
        material.inputs = {k: v for k, v in inputs.items() if v is not None}
        _, radius, scale, _ = FORM_INPUTS[material.source]
        if radius in used or scale in used:
            _check_textured_lengths(material, [n for n in (radius, scale) if n in used])
    return material


def _check_textured_lengths(material: SSSMaterial, names: list[str]) -> None:
    """The mean free paths textured radius and scale inputs can give must lie in the range the
    profiles take (profiles.MIN_LENGTH..MAX_LENGTH), as a constant one must."""
    from pointsss.profiles import MAX_LENGTH, MIN_LENGTH

    lo, hi = material.mfp_bounds()
    positive = lo[lo > 0.0]
    if hi.max() > MAX_LENGTH or (positive.size and positive.min() < MIN_LENGTH):
        files = ", ".join(f"{n} from {material.textures[n].file!r}" for n in names)
        raise InputError(f"material {material.material_path}: textured inputs ({files}) give mean free paths "
                         f"{float(lo.min()):.4g} to {float(hi.max()):.4g} scene units, outside the range pointsss "
                         f"evaluates ({MIN_LENGTH:g} to {MAX_LENGTH:g}): check the texture's values and the scale")


#: per form, the inputs behind (albedo, radius, radius scale, weight)
FORM_INPUTS = {"standard_surface": ("subsurface_color", "subsurface_radius", "subsurface_scale", "subsurface"),
               "openpbr": ("subsurface_color", "subsurface_radius", "subsurface_radius_scale", "subsurface_weight"),
               "pxr_surface": ("subsurfaceColor", "subsurfaceDmfp", "subsurfaceDmfpColor", "subsurfaceGain"),
               "physical": ()}


def _extra(shader_path: str, textured: list[str], report: list[str] | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {"shader": shader_path}
    if textured:
        out["textured_inputs"] = sorted(set(textured))
    if report:
        out["read_report"] = sorted(set(report))
    return out


def _eta(override, ior) -> float:
    if override is not None:
        return float(override)
    if ior is not None:
        return float(ior)
    return DEFAULT_ETA


def _checked_input(v, where: str, name: str):
    """Finite, non-negative values, else an InputError naming prim and input."""
    if v is None:
        return None
    a = np.asarray(v, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise InputError(f"{where}: input {name} = {a.tolist()} is not finite")
    if np.any(a < 0.0):
        raise InputError(f"{where}: input {name} = {a.tolist()} is negative")
    if a.ndim == 0:
        return float(a)
    return _vec(a)


@dataclass
class FacePart:
    """The faces of a mesh bound to one material (GeomSubset material bindings).

    main: the mesh's own binding (faces in no subset, and subsets resolving to
        the same material); name: the first subset's name for the others;
    faces: (F,) bool over the authored faces; subsets: the GeomSubset paths;
    group: ``pointsss:group`` authored on the subset itself, or None.
    """

    main: bool
    name: str
    material: SSSMaterial | None
    material_path: str | None
    faces: np.ndarray
    subsets: list[str]
    group: str | None = None


MATERIAL_BIND = "materialBind"


class MaterialCache:
    """Resolves bound materials once per Material prim, the way USD does:
    ``ComputeBoundMaterial`` with the ``full`` purpose, falling back to the
    all-purpose binding (binding strength, collection bindings and inherited
    bindings included), and GeomSubsets of the ``materialBind`` family.
    Binding cases pointsss does not follow are listed in ``warnings`` (dicts
    with ``prim``, ``reason`` and ``"binding": True``), once per prim."""

    def __init__(self, time, meters_per_unit: float):
        self.time = time
        self.meters_per_unit = meters_per_unit
        self.warnings: list[dict[str, Any]] = []
        self._warned: set[tuple[str, str]] = set()
        self._by_path: dict[str, SSSMaterial | None] = {}
        self._by_prim: dict[str, tuple[SSSMaterial | None, str | None]] = {}
        self._parts: dict[str, list[FacePart] | None] = {}

    def _warn(self, prim_path: str, reason: str) -> None:
        if (prim_path, reason) not in self._warned:
            self._warned.add((prim_path, reason))
            self.warnings.append({"prim": prim_path, "reason": reason, "binding": True})

    def bound_material_path(self, prim) -> str | None:
        from pxr import UsdShade

        api = UsdShade.MaterialBindingAPI(prim)
        # the "full" purpose falls back to the all-purpose binding
        mat, _rel = api.ComputeBoundMaterial(UsdShade.Tokens.full)
        if mat:
            return str(mat.GetPath())
        self._check_unbound(prim, api)
        return None

    def _check_unbound(self, prim, api) -> None:
        """Warnings for bindings that exist but do not bind a material for the final render."""
        from pxr import UsdShade

        path = str(prim.GetPath())
        for purpose in (UsdShade.Tokens.allPurpose, UsdShade.Tokens.full):
            rel = api.GetDirectBindingRel(purpose)
            targets = rel.GetTargets() if rel else []
            if targets and not UsdShade.Material(prim.GetStage().GetPrimAtPath(targets[0])):
                self._warn(path, f"material binding {rel.GetName()} targets {targets[0]}, which is not a "
                                 "Material: the mesh is an occluder")
        preview, _rel = api.ComputeBoundMaterial(UsdShade.Tokens.preview)
        if preview:
            self._warn(path, f"material {preview.GetPath()} is bound for the preview purpose only, which the "
                             "final render does not use: the mesh is an occluder")

    def _material(self, path: str) -> SSSMaterial | None:
        from pxr import UsdShade

        if path not in self._by_path:
            mat = UsdShade.Material(self._stage.GetPrimAtPath(path))
            self._by_path[path] = read_sss_material(mat, self.time, self.meters_per_unit)
        return self._by_path[path]

    def for_prim(self, prim) -> tuple[SSSMaterial | None, str | None]:
        """(SSS material or None, bound material path or None)."""
        key = str(prim.GetPath())
        if key in self._by_prim:  # point-instancer prototypes are asked once per instance
            return self._by_prim[key]
        self._stage = prim.GetStage()
        path = self.bound_material_path(prim)
        self._by_prim[key] = (None, None) if path is None else (self._material(path), path)
        return self._by_prim[key]

    def face_parts(self, prim, n_faces: int) -> list[FacePart] | None:
        """The mesh's faces split by material when GeomSubsets of the
        ``materialBind`` family bind other materials than the mesh's own, else
        None (the whole mesh has the mesh's binding). Overlapping subsets: the
        first (in USD's order) wins, with a warning."""
        key = str(prim.GetPath())
        if key not in self._parts:
            self._parts[key] = self._face_parts(prim, int(n_faces))
        return self._parts[key]

    def _face_parts(self, prim, n_faces: int) -> list[FacePart] | None:
        from pxr import UsdGeom, UsdShade

        self._stage = prim.GetStage()
        subsets = UsdGeom.Subset.GetAllGeomSubsets(UsdGeom.Imageable(prim))
        if not subsets:
            return None
        main_material, main_path = self.for_prim(prim)
        owner = np.full(n_faces, -1, np.int64)  # which part each face belongs to
        parts = [FacePart(True, prim.GetName(), main_material, main_path, np.zeros(n_faces, bool), [])]
        by_path: dict[str | None, int] = {main_path: 0}
        for s in subsets:
            spath = str(s.GetPath())
            family = str(s.GetFamilyNameAttr().Get() or "")
            binds = any(r.HasAuthoredTargets() for r in s.GetPrim().GetRelationships()
                        if r.GetName().startswith("material:binding"))
            if family != MATERIAL_BIND:
                if binds:
                    self._warn(spath, f"GeomSubset binds a material but its familyName is {family!r}, not "
                                      f"{MATERIAL_BIND!r}: USD ignores the binding, and so does pointsss")
                continue
            element = str(s.GetElementTypeAttr().Get() or "face")
            if element != "face":
                self._warn(spath, f"GeomSubset of elementType {element!r}: material bindings are read for faces "
                                  "only; this subset is ignored")
                continue
            idx = s.GetIndicesAttr().Get(self.time)
            idx = np.asarray(idx if idx is not None else [], dtype=np.int64)
            bad = (idx < 0) | (idx >= n_faces)
            if bad.any():
                self._warn(spath, f"GeomSubset has {int(bad.sum())} face indices outside the mesh's {n_faces} "
                                  "faces: those are ignored")
                idx = idx[~bad]
            taken = owner[idx] >= 0
            if taken.any():
                self._warn(spath, f"GeomSubset shares {int(taken.sum())} faces with an earlier materialBind "
                                  "subset (the family should not overlap): the earlier subset's material is used")
                idx = idx[~taken]
            mat_obj = UsdShade.MaterialBindingAPI(s.GetPrim()).ComputeBoundMaterial(UsdShade.Tokens.full)[0]
            mpath = str(mat_obj.GetPath()) if mat_obj else None
            if mpath is None:
                self._check_unbound(s.GetPrim(), UsdShade.MaterialBindingAPI(s.GetPrim()))
            if mpath not in by_path:
                by_path[mpath] = len(parts)
                group = s.GetPrim().GetAttribute("pointsss:group")
                parts.append(FacePart(False, s.GetPrim().GetName(), None if mpath is None else self._material(mpath),
                                      mpath, np.zeros(n_faces, bool), [],
                                      str(group.Get()) if group and group.HasAuthoredValue() else None))
            j = by_path[mpath]
            owner[idx] = j
            parts[j].subsets.append(spath)
        if len(parts) == 1:
            return None  # every subset resolves to the mesh's own material
        for j, part in enumerate(parts):
            part.faces = owner == j if j else owner <= 0
        return parts
