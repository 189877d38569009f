"""UsdLux lights and the irradiance they deliver into a dielectric surface.

Emission follows the UsdLux text (LightAPI): the scalar emission is
``intensity · 2^exposure``, times ``color``, times the blackbody colour of
``colorTemperature`` when ``enableColorTemperature`` is on. For Sphere, Rect
and Disk lights that is radiance; ``normalize`` divides it by the light's
world-space surface area (4πr² for a sphere, πr² for a disk, width·height for
a rect, after the light's transform), taken in square metres
(``metersPerUnit``), so the power a light sends does not change with its size
or with the stage's units (that unit choice is pointsss's reading of "world
space"). A SphereLight with ``treatAsPoint`` is a point of the same power as
its sphere: intensity L·πr² (with ``normalize``: the r → 0 limit, L/4 per m²).

The DistantLight's emission is taken as the illuminance at normal incidence,
with or without ``normalize`` (UsdLux gives that meaning to a normalised
DistantLight; renderers differ on the unnormalised one): ``angle`` spreads it
over a cone of angular diameter ``angle`` with uniform radiance, so softening
a sun does not change how bright it is.

The irradiance is the Fresnel-transmitted one of DESIGN §2:
E(x) = ∫ F_t(η, ω_i) L_i(ω_i) V(x, ω_i) cos θ_i dω_i, with visibility V from
Embree shadow rays against all geometry (RayScene). Area lights, the cone of a
distant light and the dome are integrated with a Hammersley set under a
Cranley–Patterson rotation seeded by a hash of the quantised world position,
so a point gets the same E in every frame and in bake and evaluation alike.
Distant lights narrower than NARROW_CONE_DEG (the sun) take one jittered
shadow ray per point instead of `samples`. Where the unshadowed, Fresnel-free
integral has a closed form (a RectLight by Lambert's polygon formula, a
DiskLight by the same formula on its equal-area 16-gon, a SphereLight wholly
above the horizon, the uniform dome), the samples only
estimate the ratio Σ w·F_t·V / Σ w that scales it, so unshadowed points are
exact at η = 1 and nearly noise-free otherwise.

Not modelled (recorded as warnings when authored): ShapingAPI (cone, focus,
IES), light filters, light linking, textures on Dome and Rect lights (their
uniform colour is used), CylinderLight, GeometryLight/MeshLightAPI and
PortalLight. ShadowAPI ``inputs:shadow:enable = false`` is honoured.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pointsss.errors import InputError, StageError
from pointsss.lighting.fresnel import fresnel_transmittance, fresnel_transmittance_hemispherical
from pointsss.lighting.qmc import mix64, position_hash, rotated_points, string_hash, unit_floats
from pointsss.lighting.rays import parallel_slices

KINDS = ("distant", "sphere", "rect", "disk", "dome")

# Positions are hashed on a grid of this many metres to seed each point's
# sample rotation: fine enough to decorrelate neighbours, coarse enough that a
# shading point found by a float32 camera ray lands in its bake point's cell.
SEED_QUANTUM_M = 1e-4

# Distant lights narrower than this (angular diameter, degrees; the sun is 0.53) take one
# shadow ray per point, jittered within the cone, and their unshadowed E on the cone's axis:
# over such a cone F_t·cos θ varies by under 1e-4 of itself away from grazing.
NARROW_CONE_DEG = 1.0

# Shadow rays towards an area light stop this fraction short of it, so that
# geometry lying on the emitter (a lamp's own shade) does not shadow it.
_SHADOW_SHORTEN = 1e-4

# Rays per pass bound the memory of one thread's pass (about 250 bytes per ray: ~30 MB).
_RAYS_PER_CHUNK = 1 << 17

_F32_MAX = float(np.finfo(np.float32).max)

# The unit disk as a regular 16-gon of the same area (vertex radius √(π / (8 sin(π/8)))), for
# Lambert's formula: its cosine-weighted solid angle is within 4e-5 of the disk's, even close up.
_DISK_SIDES = 16
_DISK_POLYGON = (math.sqrt(math.pi / (_DISK_SIDES / 2 * math.sin(2 * math.pi / _DISK_SIDES)))
                 * np.column_stack([np.cos((np.arange(_DISK_SIDES) + 0.5) * 2 * math.pi / _DISK_SIDES),
                                    np.sin((np.arange(_DISK_SIDES) + 0.5) * 2 * math.pi / _DISK_SIDES)]))


@dataclass
class Light:
    """One light, in world space. Build from a stage with LightRig.from_stage or directly.

    matrix: (4,4) local-to-world, USD row-vector convention (p_world = [p,1] @ matrix).
    rgb: intensity · 2^exposure · color (· blackbody colour): radiance for area
        lights (before normalize), illuminance at normal incidence for distant.
    """

    kind: str
    rgb: Any
    matrix: Any = field(default_factory=lambda: np.eye(4))
    prim_path: str = ""
    normalize: bool = False
    angle_deg: float = 0.0  # distant: angular diameter
    radius: float = 0.5  # sphere, disk
    width: float = 1.0  # rect
    height: float = 1.0
    treat_as_point: bool = False  # sphere
    shadows: bool = True

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise InputError(f"light {self.prim_path or '?'}: unknown kind {self.kind!r}; expected one of {KINDS}")
        self.rgb = np.asarray(self.rgb, dtype=np.float64).reshape(-1)
        if self.rgb.size == 1:
            self.rgb = np.repeat(self.rgb, 3)
        self.matrix = np.asarray(self.matrix, dtype=np.float64).reshape(4, 4)
        if not (np.isfinite(self.rgb).all() and np.isfinite(self.matrix).all()):
            raise InputError(f"light {self.prim_path or '?'}: emission or transform is not finite")
        if (self.rgb < 0).any():
            raise InputError(f"light {self.prim_path or '?'}: emission {self.rgb.tolist()} is negative: a light "
                             "cannot take light away (use intensity 0 to switch it off)")
        if (self.rgb > _F32_MAX).any():
            raise InputError(f"light {self.prim_path or '?'}: emission {self.rgb.tolist()} exceeds the float32 range "
                             f"({_F32_MAX:.3g}) irradiance is stored in")
        for name in ("angle_deg", "radius", "width", "height"):
            if not math.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise InputError(f"light {self.prim_path or '?'}: {name} must be finite and >= 0")

    def describe(self) -> dict[str, Any]:
        d = {"prim": self.prim_path, "kind": self.kind, "rgb": self.rgb.tolist(), "normalize": self.normalize,
             "shadows": self.shadows}
        if self.kind == "distant":
            d["angle_deg"] = self.angle_deg
        if self.kind in ("sphere", "disk"):
            d["radius"] = self.radius
        if self.kind == "sphere":
            d["treat_as_point"] = self.treat_as_point
        if self.kind == "rect":
            d["width"], d["height"] = self.width, self.height
        return d


#: The smallest positive normal float32: an emission that rounds below it is black in the cloud.
_F32_TINY = float(np.finfo(np.float32).tiny)


def _emission(path: str, tc: Any, intensity: float, exposure: float, color: np.ndarray,
              temperature: float | None) -> np.ndarray:
    """intensity · 2^exposure · color (· blackbody(temperature)), or a StageError naming the
    light and the input when a value is not finite, negative, or the product leaves the
    float32 range the irradiance is stored in (too bright, or so dim that it rounds to black)."""
    from pxr import UsdLux

    where = f"light {path} at time {tc}"
    for name, v in (("inputs:intensity", intensity), ("inputs:exposure", exposure)):
        if not math.isfinite(v):
            raise StageError(f"{where}: {name} = {v} is not finite")
    if intensity < 0:
        raise StageError(f"{where}: inputs:intensity = {intensity:g} is negative: a light cannot take light away "
                         "(use intensity 0 to switch it off)")
    if color.shape != (3,) or not np.isfinite(color).all() or (color < 0).any():
        raise StageError(f"{where}: inputs:color = {color.tolist()} must be three finite values >= 0")
    rgb = color.astype(np.float64)
    if temperature is not None:
        if not (math.isfinite(temperature) and temperature > 0):
            raise StageError(f"{where}: inputs:colorTemperature = {temperature:g} must be a positive number of kelvin")
        rgb = rgb * np.array(UsdLux.BlackbodyTemperatureAsRgb(temperature), dtype=np.float64)
    scale = intensity * math.pow(2.0, exposure) if exposure < 1024 else math.inf
    peak = float(rgb.max()) * scale if intensity > 0 and rgb.max() > 0 else 0.0
    if peak > _F32_MAX:
        raise StageError(f"{where}: intensity {intensity:g} · 2^exposure (inputs:exposure = {exposure:g}) · color "
                         f"= {peak:.3g} exceeds the float32 range ({_F32_MAX:.3g}) irradiance is stored in: lower "
                         "the exposure or the intensity")
    if intensity > 0 and rgb.max() > 0 and peak < _F32_TINY:
        raise StageError(f"{where}: intensity {intensity:g} · 2^exposure (inputs:exposure = {exposure:g}) · color "
                         f"= {peak:.3g} is below the smallest float32 ({_F32_TINY:.3g}): the light would be black; "
                         "raise the exposure, or set intensity 0 to switch it off")
    return rgb * scale


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


def _basis(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents completing unit vectors w (…,3) to right-handed frames (Duff et al. 2017)."""
    sign = np.where(w[..., 2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + w[..., 2])
    b = w[..., 0] * w[..., 1] * a
    t = np.stack([1.0 + sign * w[..., 0] ** 2 * a, sign * b, -sign * w[..., 0]], axis=-1)
    s = np.stack([b, sign + w[..., 1] ** 2 * a, -w[..., 1]], axis=-1)
    return t, s


def _cone_dirs(axis: np.ndarray, cos_max: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Directions uniform in solid angle within cones (axis (m,3), cos_max (m,)), u (m,n,2). Returns dirs, cos α."""
    t, s = _basis(axis)
    cos_a = 1.0 - u[..., 0] * (1.0 - cos_max[:, None])
    sin_a = np.sqrt(np.clip(1.0 - cos_a * cos_a, 0.0, 1.0))
    phi = 2.0 * np.pi * u[..., 1]
    d = (t[:, None, :] * (sin_a * np.cos(phi))[..., None] + s[:, None, :] * (sin_a * np.sin(phi))[..., None]
         + axis[:, None, :] * cos_a[..., None])
    return d, cos_a


def _concentric_disk(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shirley–Chiu concentric map of [0,1)² onto the unit disk, area-preserving."""
    a = 2.0 * u[..., 0] - 1.0
    b = 2.0 * u[..., 1] - 1.0
    first = np.abs(a) > np.abs(b)
    safe_a = np.where(a == 0, 1.0, a)
    safe_b = np.where(b == 0, 1.0, b)
    r = np.where(first, a, b)
    phi = np.where(first, (np.pi / 4) * (b / safe_a), (np.pi / 2) - (np.pi / 4) * (a / safe_b))
    phi = np.where((a == 0) & (b == 0), 0.0, phi)
    return r * np.cos(phi), r * np.sin(phi)


def _polygon_irradiance(corners: np.ndarray, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """∫ cos θ dω over a planar polygon seen from points p with normals n (Lambert's formula).

    corners (c,3) in order around the polygon. NaN where any corner lies at or
    below a point's tangent plane (the formula needs the polygon clipped there).
    """
    v = _unit(corners[None, :, :] - p[:, None, :])  # (k,c,3)
    c = np.cross(v, np.roll(v, -1, axis=1))
    sin_g = np.sqrt(np.einsum("ijk,ijk->ij", c, c))
    gamma = np.arctan2(sin_g, np.einsum("ijk,ijk->ij", v, np.roll(v, -1, axis=1)))  # edge angles
    # each edge adds γ · (n · unit(v_i × v_i+1)) = γ / sin γ · (n · (v_i × v_i+1))
    scale = np.divide(gamma, sin_g, out=np.ones_like(gamma), where=sin_g > 0)
    total = 0.5 * np.abs(np.einsum("ij,ijk,ik->i", scale, c, n))
    above = (np.einsum("ijk,ik->ij", v, n) > 0).all(axis=1)
    return np.where(above, total, np.nan)


def _check_irradiance(e: np.ndarray, points: np.ndarray, lights: list[Light]) -> None:
    """Irradiance that is not finite or leaves float32 is a StageError naming the light(s)."""
    bad = ~np.isfinite(e) | (e > _F32_MAX)
    if not bad.any():
        return
    rows = np.flatnonzero(bad.any(axis=1))
    names = ", ".join(light.prim_path or light.kind for light in lights[:4]) + (" ..." if len(lights) > 4 else "")
    what = "is not finite" if not np.isfinite(e[bad]).all() else f"exceeds the float32 range ({_F32_MAX:.3g})"
    raise StageError(f"irradiance from light{'s' if len(lights) > 1 else ''} {names} {what} at {len(rows)} "
                     f"point{'s' if len(rows) != 1 else ''} (e.g. at {points[rows[0]].tolist()}): check "
                     "intensity, exposure, size and normalize")


class LightRig:
    """The lights of a shot at one time code, and the irradiance they give."""

    def __init__(self, lights: list[Light], meters_per_unit: float = 1.0, warnings: list[dict] | None = None):
        if not (math.isfinite(meters_per_unit) and meters_per_unit > 0):
            raise InputError(f"meters_per_unit must be positive and finite, got {meters_per_unit}")
        self.lights = list(lights)
        self.meters_per_unit = float(meters_per_unit)
        self.warnings: list[dict[str, str]] = list(warnings or [])
        self.seed_quantum = SEED_QUANTUM_M / self.meters_per_unit  # scene units
        self.narrow_cone_deg = NARROW_CONE_DEG

    def __len__(self) -> int:
        return len(self.lights)

    def describe(self) -> list[dict[str, Any]]:
        return [light.describe() for light in self.lights]

    # -- reading UsdLux ------------------------------------------------------------------------

    @classmethod
    def from_stage(cls, stage: Any, time: Any = None, meters_per_unit: float | None = None) -> LightRig:
        """Read every active, visible UsdLux light of `stage` at time code `time` (default: Default)."""
        from pxr import Sdf, Tf, Usd, UsdGeom, UsdLux

        if stage is None:
            raise StageError("no stage given to LightRig.from_stage")
        tc = Usd.TimeCode.Default() if time is None else (time if isinstance(time, Usd.TimeCode)
                                                          else Usd.TimeCode(float(time)))
        mpu = float(meters_per_unit) if meters_per_unit else float(UsdGeom.GetStageMetersPerUnit(stage))
        cache = UsdGeom.XformCache(tc)
        lights: list[Light] = []
        warnings: list[dict[str, str]] = []

        def warn(prim: Any, msg: str) -> None:
            warnings.append({"prim": str(prim.GetPath()), "warning": msg})

        prim = None
        try:
            for prim in stage.Traverse():
                if not prim.HasAPI(UsdLux.LightAPI):
                    continue
                if prim.IsA(UsdGeom.Imageable) and UsdGeom.Imageable(prim).ComputeVisibility(tc) == UsdGeom.Tokens.invisible:
                    warn(prim, "light is invisible: skipped")
                    continue
                if prim.IsA(UsdLux.DistantLight):
                    kind = "distant"
                elif prim.IsA(UsdLux.SphereLight):
                    kind = "sphere"
                elif prim.IsA(UsdLux.RectLight):
                    kind = "rect"
                elif prim.IsA(UsdLux.DiskLight):
                    kind = "disk"
                elif prim.IsA(UsdLux.DomeLight):
                    kind = "dome"
                else:
                    what = prim.GetTypeName() or "an untyped prim with LightAPI"
                    warn(prim, f"light type {what} is not supported: skipped")
                    continue
                api = UsdLux.LightAPI(prim)

                def get(attr: Any, default: Any) -> Any:
                    v = attr.Get(tc) if attr else None
                    if v is None:
                        return default
                    if isinstance(v, (Sdf.UnregisteredValue, str)) and not isinstance(default, str):
                        # a damaged or hand-edited layer: an unknown type name, or text where a number goes
                        raise StageError(f"{attr.GetPath()} holds {type(v).__name__} {str(v)[:60]!r}, not a "
                                         f"{attr.GetTypeName() or 'known type'} value: fix the stage")
                    return v

                intensity = float(get(api.GetIntensityAttr(), 1.0))
                exposure = float(get(api.GetExposureAttr(), 0.0))
                color = np.array(get(api.GetColorAttr(), (1.0, 1.0, 1.0)), dtype=np.float64)
                temp = None
                if bool(get(api.GetEnableColorTemperatureAttr(), False)):
                    temp = float(get(api.GetColorTemperatureAttr(), 6500.0))
                rgb = _emission(str(prim.GetPath()), tc, intensity, exposure, color, temp)
                normalize = bool(get(api.GetNormalizeAttr(), False))
                shadows = True
                sh = prim.GetAttribute("inputs:shadow:enable")
                if sh and sh.HasAuthoredValue() and sh.Get(tc) is False:
                    shadows = False
                if prim.HasAPI(UsdLux.ShapingAPI) and any(
                        a.HasAuthoredValue() for a in prim.GetAttributes() if a.GetName().startswith("inputs:shaping:")):
                    warn(prim, "ShapingAPI (cone, focus, IES) is ignored: the light emits unshaped")
                if api.GetFiltersRel() and api.GetFiltersRel().GetTargets():
                    warn(prim, "light filters are ignored")
                link = UsdLux.LightAPI(prim).GetLightLinkCollectionAPI()
                if link and (link.GetIncludesRel().GetTargets() or link.GetExcludesRel().GetTargets()):
                    warn(prim, "light linking is ignored: the light illuminates all geometry")
                matrix = np.array(cache.GetLocalToWorldTransform(prim), dtype=np.float64)
                kw: dict[str, Any] = {}
                if kind == "distant":
                    kw["angle_deg"] = float(get(UsdLux.DistantLight(prim).GetAngleAttr(), 0.53))
                elif kind == "sphere":
                    s = UsdLux.SphereLight(prim)
                    kw["radius"] = float(get(s.GetRadiusAttr(), 0.5))
                    kw["treat_as_point"] = bool(get(s.GetTreatAsPointAttr(), False))
                elif kind == "rect":
                    r = UsdLux.RectLight(prim)
                    kw["width"] = float(get(r.GetWidthAttr(), 1.0))
                    kw["height"] = float(get(r.GetHeightAttr(), 1.0))
                    tex = get(r.GetTextureFileAttr(), None)
                    if tex is not None and getattr(tex, "path", ""):
                        warn(prim, f"RectLight texture {tex.path} is not supported: its uniform colour is used")
                elif kind == "disk":
                    kw["radius"] = float(get(UsdLux.DiskLight(prim).GetRadiusAttr(), 0.5))
                elif kind == "dome":
                    tex = get(UsdLux.DomeLight(prim).GetTextureFileAttr(), None)
                    if tex is not None and getattr(tex, "path", ""):
                        warn(prim, f"DomeLight texture {tex.path} is not supported: its uniform colour is used")
                try:
                    lights.append(Light(kind, rgb, matrix, str(prim.GetPath()), normalize=normalize, shadows=shadows, **kw))
                except InputError as err:
                    raise StageError(f"light {prim.GetPath()} at time {tc}: {err}") from err
        except Tf.ErrorException as e:  # a value USD cannot unpack: a damaged layer
            try:
                text = " ".join(str(e).split())
            except UnicodeDecodeError:
                text = "USD could not unpack a value"
            raise StageError(f"light {prim.GetPath() if prim else '?'} cannot be read from "
                             f"{stage.GetRootLayer().identifier}: {text[-300:]}: is the layer damaged? fix or "
                             "re-export it") from None
        return cls(lights, mpu, warnings)

    # -- irradiance ----------------------------------------------------------------------------

    def irradiance(self, points: Any, normals: Any, eta: Any = 1.0, ray_scene: Any = None, *,
                   samples: int = 16, threads: int = 0, shadow_origins: Any = None) -> np.ndarray:
        """Fresnel-transmitted irradiance E at surface points. (M,3) float32.

        points (M,3) world, normals (M,3) front-facing (normalised here),
        eta scalar or (M,) relative index of the medium below the surface,
        ray_scene: a RayScene for shadows, or None for no occlusion, samples:
        directions per point for each area, dome or finite-angle distant light,
        threads: 0 for every available core. The result does not depend on
        the thread count or on the other points of the batch. A point facing away from a light gets nothing from it; zero normals
        get 0. The result never holds NaN. shadow_origins (M,3): where each point's shadow rays start
        instead of the point itself (pointsss.lighting.terminator: the smooth surface over a coarse,
        smooth-shaded triangle); the shading stays at the points.
        """
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise InputError(f"points must have shape (M, 3), got {p.shape}")
        m = p.shape[0]
        n = np.asarray(normals, dtype=np.float64)
        if n.shape != (m, 3):
            raise InputError(f"normals must have shape ({m}, 3) like points, got {n.shape}")
        e = np.asarray(eta, dtype=np.float64)
        e = np.full(m, float(e)) if e.ndim == 0 else e
        if e.shape != (m,):
            raise InputError(f"eta must be a scalar or have shape ({m},), got {e.shape}")
        for name, arr in (("points", p), ("normals", n), ("eta", e)):
            bad = ~np.isfinite(arr.reshape(m, -1 if m else 1)).all(axis=1)
            if bad.any():
                raise InputError(f"{name} holds a non-finite value at index {int(np.argmax(bad))}")
        if (e <= 0).any():
            raise InputError(f"eta must be positive; index {int(np.argmax(e <= 0))} is {e[np.argmax(e <= 0)]}")
        o = p
        if shadow_origins is not None:
            o = np.asarray(shadow_origins, dtype=np.float64)
            if o.shape != (m, 3):
                raise InputError(f"shadow_origins must have shape ({m}, 3) like points, got {o.shape}")
            bad = ~np.isfinite(o).all(axis=1)
            if bad.any():
                raise InputError(f"shadow_origins holds a non-finite value at index {int(np.argmax(bad))}")
        samples = int(samples)
        if samples < 1:
            raise InputError(f"samples must be >= 1, got {samples}")
        out = np.zeros((m, 3), dtype=np.float32)

        def run(lo: int, hi: int) -> None:
            acc = np.zeros((hi - lo, 3))
            nn = _unit(n[lo:hi])
            with np.errstate(over="ignore", invalid="ignore", divide="ignore", under="ignore"):
                for li, light in enumerate(self.lights):
                    part = self._light_irradiance(li, light, p[lo:hi], nn, e[lo:hi], ray_scene, samples,
                                                  None if shadow_origins is None else o[lo:hi])
                    _check_irradiance(part, p[lo:hi], [light])
                    acc += part
            _check_irradiance(acc, p[lo:hi], self.lights)
            out[lo:hi] = np.clip(acc, 0.0, None)

        per_chunk = max(1, _RAYS_PER_CHUNK // samples)
        parallel_slices(m, threads, run, min_size=max(1, min(per_chunk, 1 << 14)), max_size=per_chunk)
        return out

    def _shifts(self, li: int, light: Light, p: np.ndarray) -> np.ndarray:
        h = position_hash(p, self.seed_quantum, salt=string_hash(f"{li}:{light.prim_path}"))
        return np.column_stack([unit_floats(h), unit_floats(mix64(h))])

    def _visible(self, ray_scene: Any, light: Light, origins: np.ndarray, dirs: np.ndarray,
                 tfar: Any) -> np.ndarray:
        if ray_scene is None or not light.shadows or origins.shape[0] == 0:
            return np.ones(origins.shape[0], dtype=bool)
        if hasattr(ray_scene, "_occluded_unchecked"):
            return ~ray_scene._occluded_unchecked(origins, dirs, tfar)
        return ~ray_scene.occluded(origins, dirs, tfar)

    def _origins(self, ray_scene: Any, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        if ray_scene is None:
            return p
        if hasattr(ray_scene, "_offset_unchecked"):
            return ray_scene._offset_unchecked(p, n)
        return ray_scene.offset_origins(p, n)

    def _light_irradiance(self, li: int, light: Light, p: np.ndarray, n: np.ndarray, eta: np.ndarray,
                          ray_scene: Any, samples: int, o: np.ndarray | None = None) -> np.ndarray:
        """E from one light at points p with unit normals n; shadow rays start at o (default p)."""
        o = p if o is None else o
        m = p.shape[0]
        out = np.zeros((m, 3))
        if m == 0 or not light.rgb.any():
            return out
        M3, T = light.matrix[:3, :3], light.matrix[3, :3]
        mpu2 = self.meters_per_unit**2
        facing = (n != 0).any(axis=1)

        if light.kind == "distant":
            w = _unit(np.array([0.0, 0.0, 1.0]) @ M3)  # towards the light (it shines along -Z)
            half = math.radians(min(light.angle_deg, 360.0)) / 2.0
            if half <= 0.0 or light.angle_deg < self.narrow_cone_deg:
                # parallel light, or a cone so narrow that F_t·cos is constant over it: the
                # unshadowed E is exact on the axis, and one shadow ray, jittered within the cone
                # by the point's seed, resolves the penumbra
                c = n @ w
                idx = np.flatnonzero(facing & (c > 0))
                if idx.size == 0:
                    return out
                if half > 0.0:
                    u = rotated_points(1, self._shifts(li, light, p[idx]))
                    dirs, _ = _cone_dirs(np.broadcast_to(w, (idx.size, 3)), np.full(idx.size, math.cos(half)), u)
                    dirs = dirs[:, 0]
                else:
                    dirs = np.broadcast_to(w, (idx.size, 3))
                vis = self._visible(ray_scene, light, self._origins(ray_scene, o[idx], n[idx]), dirs, np.inf)
                out[idx] = light.rgb * (c[idx] * fresnel_transmittance(eta[idx], c[idx]) * vis)[:, None]
                return out
            cos_max = math.cos(half)
            # uniform radiance whose illuminance at normal incidence is rgb
            proj = math.pi * (math.sin(half) ** 2 if half <= math.pi / 2 else 1.0)
            radiance = light.rgb / proj
            solid = 2.0 * math.pi * (1.0 - cos_max)
            idx = np.flatnonzero(facing)
            u = rotated_points(samples, self._shifts(li, light, p[idx]))
            d, _ = _cone_dirs(np.broadcast_to(w, (idx.size, 3)), np.full(idx.size, cos_max), u)
            tfar = np.inf
            weight_scale = solid / samples
            exact = None
        elif light.kind == "dome":
            idx = np.flatnonzero(facing)
            u = rotated_points(samples, self._shifts(li, light, p[idx]))
            t, s = _basis(n[idx])
            r = np.sqrt(u[..., 0])
            phi = 2.0 * np.pi * u[..., 1]
            cz = np.sqrt(np.clip(1.0 - u[..., 0], 0.0, 1.0))
            d = (t[:, None] * (r * np.cos(phi))[..., None] + s[:, None] * (r * np.sin(phi))[..., None]
                 + n[idx][:, None] * cz[..., None])
            ft = fresnel_transmittance(eta[idx][:, None], cz)
            vis = self._trace(ray_scene, light, o[idx], n[idx], d, np.inf, ft > 0)
            # ratio estimator: exact Fresnel-weighted average when nothing occludes
            num = (ft * vis).sum(axis=1)
            den = ft.sum(axis=1)
            frac = np.divide(num, den, out=np.zeros_like(num), where=den > 0)
            hemi = fresnel_transmittance_hemispherical(np.unique(eta[idx]))
            avg = hemi[np.searchsorted(np.unique(eta[idx]), eta[idx])]
            out[idx] = light.rgb * (math.pi * avg * frac)[:, None]
            return out
        elif light.kind == "sphere":
            centre = T
            scale = abs(np.linalg.det(M3)) ** (1.0 / 3.0)
            radius = light.radius * scale
            to_c = centre - p
            dist = np.linalg.norm(to_c, axis=1)
            area_m2 = 4.0 * math.pi * radius**2 * mpu2
            if light.treat_as_point or radius == 0.0:
                # a point with the power of the sphere it stands for: I = L·πr²
                intensity = light.rgb * (1.0 / (4.0 * mpu2) if light.normalize else math.pi * radius**2)
                w = _unit(to_c)
                c = np.einsum("ij,ij->i", n, w)
                idx = np.flatnonzero(facing & (c > 0) & (dist > 0))
                if idx.size == 0:
                    return out
                far = dist[idx] * (1.0 - _SHADOW_SHORTEN)
                if o is not p:
                    far = np.maximum(far - np.einsum("ij,ij->i", w[idx], o[idx] - p[idx]), 0.0)
                vis = self._visible(ray_scene, light, self._origins(ray_scene, o[idx], n[idx]), w[idx], far)
                out[idx] = intensity * (c[idx] * fresnel_transmittance(eta[idx], c[idx]) * vis
                                        / dist[idx] ** 2)[:, None]
                return out
            radiance = light.rgb / area_m2 if light.normalize else light.rgb
            idx = np.flatnonzero(facing & (dist > 0))
            axis = to_c[idx] / dist[idx, None]
            inside = dist[idx] <= radius
            sin_max = np.where(inside, 1.0, radius / np.where(inside, 1.0, dist[idx]))
            cos_max = np.where(inside, -1.0, np.sqrt(np.clip(1.0 - sin_max**2, 0.0, 1.0)))
            u = rotated_points(samples, self._shifts(li, light, p[idx]))
            d, cos_a = _cone_dirs(axis, cos_max, u)
            dd = dist[idx][:, None]
            disc = np.sqrt(np.clip(radius**2 - dd**2 * (1.0 - cos_a**2), 0.0, None))
            t_hit = np.where(inside[:, None], dd * cos_a + disc, dd * cos_a - disc)
            tfar = np.maximum(t_hit, 0.0) * (1.0 - _SHADOW_SHORTEN)
            solid = 2.0 * math.pi * (1.0 - cos_max)
            weight_scale = solid[:, None] / samples
            # unshadowed, Fresnel-free E of a sphere wholly above the horizon: π sin²θs cos θ
            cos_axis = np.einsum("ij,ij->i", axis, n[idx])
            exact = np.where(~inside & (cos_axis >= sin_max), math.pi * sin_max**2 * cos_axis, np.nan)
        else:  # rect, disk: sample the emitter's area
            if light.kind == "rect":
                ex = np.array([light.width / 2.0, 0.0, 0.0]) @ M3
                ey = np.array([0.0, light.height / 2.0, 0.0]) @ M3
                area = 4.0 * np.linalg.norm(np.cross(ex, ey))
            else:
                ex = np.array([light.radius, 0.0, 0.0]) @ M3
                ey = np.array([0.0, light.radius, 0.0]) @ M3
                area = math.pi * np.linalg.norm(np.cross(ex, ey))
            if area == 0.0:
                return out
            # the emitter plane's normal on the side of local +Z (the light shines along -Z, mirrored or not)
            n_l = _unit(np.cross(ex, ey))
            if float(n_l @ (np.array([0.0, 0.0, 1.0]) @ M3)) < 0:
                n_l = -n_l
            radiance = light.rgb / (area * mpu2) if light.normalize else light.rgb
            idx = np.flatnonzero(facing & (((p - T) @ n_l) < 0))
            if idx.size == 0:
                return out
            u = rotated_points(samples, self._shifts(li, light, p[idx]))
            if light.kind == "rect":
                a, b = 2.0 * u[..., 0] - 1.0, 2.0 * u[..., 1] - 1.0
            else:
                a, b = _concentric_disk(u)
            y = T + a[..., None] * ex + b[..., None] * ey
            v = y - p[idx][:, None, :]
            d2 = np.einsum("ijk,ijk->ij", v, v)
            dist = np.sqrt(d2)
            d = v / np.where(dist > 0, dist, 1.0)[..., None]
            cos_l = np.clip(d @ n_l, 0.0, None)
            tfar = dist * (1.0 - _SHADOW_SHORTEN)
            weight_scale = np.divide(cos_l * area, d2 * samples, out=np.zeros_like(d2), where=d2 > 0)
            if light.kind == "rect":
                exact = _polygon_irradiance(T + np.array([-ex - ey, ex - ey, ex + ey, ey - ex]), p[idx], n[idx])
            else:
                # the disk (an ellipse under scale) as the 16-gon of equal area: within 4e-5 of it
                exact = _polygon_irradiance(T + _DISK_POLYGON[:, :1] * ex + _DISK_POLYGON[:, 1:] * ey, p[idx], n[idx])

        # shared tail for sampled directions d (k,samples,3) with per-sample weight factors
        cos_i = np.einsum("ijk,ik->ij", d, n[idx])
        weight = np.broadcast_to(weight_scale, cos_i.shape) * np.clip(cos_i, 0.0, None)
        ft = fresnel_transmittance(eta[idx][:, None], cos_i)
        contrib = weight * ft
        if o is not p and not np.isscalar(tfar):
            # rays from the moved origin stop where they pass the light sample: shorter by the move along d
            tfar = np.maximum(tfar - np.einsum("ijk,ik->ij", d, o[idx] - p[idx]), 0.0)
        vis = self._trace(ray_scene, light, o[idx], n[idx], d, tfar, contrib > 0)
        estimate = (contrib * vis).sum(axis=1)
        if exact is not None:
            # ratio estimator: where the unshadowed Fresnel-free integral is known in closed form, scale it
            # by the sampled fraction Σ w F_t V / Σ w — exact for unshadowed points at η = 1, and with
            # far less noise than the plain estimate elsewhere
            wsum = weight.sum(axis=1)
            use = np.isfinite(exact) & (wsum > 0)
            estimate[use] = exact[use] * estimate[use] / wsum[use]
        out[idx] = radiance * estimate[:, None]
        return out

    def _trace(self, ray_scene: Any, light: Light, p: np.ndarray, n: np.ndarray, d: np.ndarray, tfar: Any,
               live: np.ndarray) -> np.ndarray:
        """Visibility (k,s) of sample directions d (k,s,3) from points p; only `live` samples are traced."""
        vis = np.zeros(live.shape)
        if ray_scene is None or not light.shadows:
            vis[live] = 1.0
            return vis
        rows, cols = np.nonzero(live)
        if rows.size == 0:
            return vis
        origins = self._origins(ray_scene, p, n)[rows]
        far = np.inf if np.isscalar(tfar) else np.broadcast_to(tfar, live.shape)[rows, cols]
        vis[rows, cols] = self._visible(ray_scene, light, origins, d[rows, cols], far)
        return vis
