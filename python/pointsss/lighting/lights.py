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

Textures (``inputs:texture:file``, read by lighting/textures.py, sampled by
lighting/envmap.py) multiply the light's emission texel by texel. A DomeLight's
map is lat-long (``inputs:texture:format`` latlong, or automatic on a 2:1
image; mirroredBall, angular and cubeMapVerticalCross are refused), its top
pole along the light's +Y, turned by the rotation of the light's transform;
it is integrated by multiple importance sampling (balance heuristic) of
half the samples drawn from the map's luminance × solid angle and half
cosine-weighted. A RectLight's texture spans the rectangle, pixel (0, 0) at
local (+X, +Y), and its points are drawn by texel luminance.

Light and shadow linking: UsdLux ``collection:lightLink`` and
``collection:shadowLink``, resolved by Usd.CollectionAPI's membership query
against each mesh's prim path (LightRig.link_meshes): a mesh outside a
light's lightLink gets nothing from it, and only the meshes in its
shadowLink shadow it (a RayScene over that subset, built once per distinct
subset). UsdLux's fallback ``includeRoot = true`` links everything until
``includeRoot`` is set false or meshes are excluded.

Not modelled (recorded as warnings when authored): ShapingAPI (cone, focus,
IES), light filters, CylinderLight, DomeLight_1, GeometryLight/MeshLightAPI
and PortalLight. ShadowAPI ``inputs:shadow:enable = false`` is honoured.
"""

from __future__ import annotations

import functools
import math
import os
import threading
from dataclasses import dataclass, field
from collections.abc import Callable
from typing import Any

import numpy as np

from pointsss.errors import InputError, StageError
from pointsss.lighting.fresnel import fresnel_transmittance, fresnel_transmittance_hemispherical
from pointsss.lighting.qmc import mix64, position_hash, rotated_points, string_hash, unit_floats
from pointsss.lighting.rays import parallel_slices

KINDS = ("distant", "sphere", "rect", "disk", "dome")

#: DomeLight inputs:texture:format values read ("automatic" only for a 2:1 image). mirroredBall, angular and
#: cubeMapVerticalCross are refused with an error naming the light.
SUPPORTED_DOME_FORMATS = ("latlong", "automatic")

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
    # dome: an envmap.LatLongMap; rect: an envmap.RectTexture. rgb multiplies the texels.
    texture: Any = None
    texture_file: str = ""
    # UsdLux collection:lightLink / collection:shadowLink: a predicate on a mesh's prim path, or None
    # (unauthored: every mesh receives light from it, every mesh casts shadows for it)
    light_link: Callable[[str], bool] | None = None
    shadow_link: Callable[[str], bool] | None = None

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
        if self.texture is not None:
            d["texture"] = {"file": self.texture_file, "width": int(self.texture.width),
                            "height": int(self.texture.height)}
        if self.light_link is not None:
            d["light_link"] = True
        if self.shadow_link is not None:
            d["shadow_link"] = True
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


def _incidence(albedo: np.ndarray, cos_i: np.ndarray) -> np.ndarray:
    """The incidence factor A(mu0) / A(1) (pointsss.hfunction) of normal-incidence albedos
    (..., 3) at cosines cos_i (...): (..., 3); 1 for a NaN channel (not weighted). Albedos (..., 4)
    carry each point's exit cosine mu last and take the exact reflection's weight
    exact_incidence_factor(albedo, mu0, mu) instead."""
    from pointsss.hfunction import exact_incidence_factor, incidence_factor

    mu0 = np.clip(cos_i, 0.0, 1.0)[..., None]
    if albedo.shape[-1] == 4:
        albedo, mu = albedo[..., :3], albedo[..., 3:]
        nan = np.isnan(albedo)
        f = exact_incidence_factor(np.where(nan, 0.0, albedo), mu0, mu)
    else:
        nan = np.isnan(albedo)
        f = incidence_factor(np.where(nan, 0.0, albedo), mu0)
    return np.where(nan, 1.0, f) if nan.any() else f


def _checked_response(incidence_albedo: Any, m: int,
                      exit_cosine: Any = None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(rows weighted (M,) bool, albedos (M,3)) of irradiance's incidence_albedo, or (None, None);
    with exit_cosine (M,) the albedos are (M,4), each row's exit cosine last (_incidence)."""
    if incidence_albedo is None:
        if exit_cosine is not None:
            raise InputError("exit_cosine needs incidence_albedo: it weights the light of an mc material only")
        return None, None
    a = np.asarray(incidence_albedo, dtype=np.float64)
    if a.shape != (m, 3):
        raise InputError(f"incidence_albedo must have shape ({m}, 3) like points, got {a.shape}")
    rows = ~np.isnan(a).all(axis=1)
    bad = (~(np.isnan(a) | (np.isfinite(a) & (a >= 0) & (a < 1)))).any(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"incidence_albedo[{i}] = {a[i].tolist()} is not an albedo in [0, 1) per channel (NaN: "
                         "that channel is not weighted)")
    if not rows.any():
        return None, None
    if exit_cosine is not None:
        mu = np.asarray(exit_cosine, dtype=np.float64)
        if mu.shape != (m,):
            raise InputError(f"exit_cosine must have shape ({m},), one cosine per point, got {mu.shape}")
        bad = ~(np.isfinite(mu) & (mu >= 0) & (mu <= 1))
        if bad.any():
            i = int(np.argmax(bad))
            raise InputError(f"exit_cosine[{i}] = {float(mu[i])} is not a cosine in [0, 1]")
        a = np.column_stack([a, mu])
    return rows, a


def _orthonormal(m3: np.ndarray) -> np.ndarray:
    """The rotation (or rotation-reflection) nearest to m3 (polar decomposition): a dome's map turns
    with its light's transform; scale and shear do not stretch it."""
    u, _, vt = np.linalg.svd(m3)
    return u @ vt


def _texture_input(prim: Any, kind: str, attr: Any, get: Callable[[Any, Any], Any], matrix: np.ndarray,
                   format_attr: Any = None) -> dict[str, Any]:
    """The Light keywords for an authored ``inputs:texture:file`` (none when it is not authored)."""
    from pointsss.lighting.textures import resolve_texture

    value = get(attr, None)
    if value is None or not getattr(value, "path", ""):
        return {}
    path = str(prim.GetPath())
    fmt = "latlong"
    if format_attr is not None:
        fmt = str(get(format_attr, "automatic"))
        if fmt not in SUPPORTED_DOME_FORMATS:
            raise StageError(f"light {path}: inputs:texture:format = {fmt!r} is not supported: pointsss reads "
                             f"{' and '.join(SUPPORTED_DOME_FORMATS)} (2:1 lat-long) maps only; convert the map "
                             "to lat-long")
    file = resolve_texture(attr, value, path)
    rotation = tuple(_orthonormal(matrix[:3, :3]).ravel().tolist()) if kind == "dome" else None
    texture = _texture(file, _file_stamp(file), kind, rotation, path, value.path, fmt)
    return {"texture": texture, "texture_file": file}


def _file_stamp(file: str) -> tuple[int, int]:
    try:
        st = os.stat(file)
    except OSError:
        return (-1, -1)  # read_texture says why
    return (st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=8)
def _texture(file: str, stamp: tuple[int, int], kind: str, rotation: tuple[float, ...] | None, light: str,
             authored: str, fmt: str) -> Any:
    """The texture of a light with its sampling tables, built once per file, version and orientation
    (the frames of a shot and the tiles of an evaluation share it)."""
    from pointsss.lighting.envmap import LatLongMap, RectTexture
    from pointsss.lighting.textures import read_texture

    rgb = read_texture(file, light, "inputs:texture:file")
    h, w = rgb.shape[:2]
    if kind == "dome" and w != 2 * h:
        raise StageError(f"light {light}: inputs:texture:file {authored!r} is {w}x{h}, not a 2:1 lat-long map "
                         f"(inputs:texture:format = {fmt!r}): pointsss reads lat-long maps only")
    if kind == "dome":
        return LatLongMap(rgb, np.array(rotation).reshape(3, 3))
    return RectTexture(rgb)


class _Membership:
    """Usd.CollectionAPI membership of a mesh's prim path (a point-instancer instance counts as its
    instancer, "<instancer>[i]/..." -> "<instancer>")."""

    def __init__(self, query: Any, name: str):
        self.query = query
        self.name = name

    def __call__(self, prim_path: str) -> bool:
        from pxr import Sdf

        path = prim_path.split("[", 1)[0]
        return bool(self.query.IsPathIncluded(Sdf.Path(path)))


def _collection_predicate(stage: Any, prim: Any, name: str) -> _Membership | None:
    """Membership of a light's ``collection:<name>`` (lightLink or shadowLink), or None when nothing
    of it is authored (UsdLux's fallback: every prim). A target that is not on the stage is a
    StageError naming the light and the relationship."""
    from pxr import Usd

    api = Usd.CollectionAPI(prim, name)
    rels = (api.GetIncludesRel(), api.GetExcludesRel())
    attrs = (api.GetIncludeRootAttr(), api.GetExpansionRuleAttr(),
             prim.GetAttribute(f"collection:{name}:membershipExpression"))
    if not (any(r and r.HasAuthoredTargets() for r in rels) or any(a and a.HasAuthoredValue() for a in attrs)):
        return None
    for rel in rels:
        for target in (rel.GetTargets() if rel else []):
            target_prim = stage.GetPrimAtPath(target.GetPrimPath())
            if not (target_prim and target_prim.IsValid()):
                raise StageError(f"light {prim.GetPath()}: {rel.GetName()} names {target}, which is not on the "
                                 "stage: fix the path, or remove the target")
            if target.IsPropertyPath() and not Usd.CollectionAPI.GetCollection(stage, target):
                raise StageError(f"light {prim.GetPath()}: {rel.GetName()} names the collection {target}, which "
                                 f"{target.GetPrimPath()} does not have: fix the path, or remove the target")
    return _Membership(api.ComputeMembershipQuery(), f"collection:{name}")


class _LinkedMeshes:
    """Per light, which meshes receive its light and which cast its shadows (LightRig.link_meshes)."""

    def __init__(self, lights: list[Light], meshes: list[Any]):
        self.meshes = list(meshes)
        paths = [m.prim_path for m in self.meshes]
        self.receive = [None if lt.light_link is None else np.array([lt.light_link(p) for p in paths], bool)
                        for lt in lights]
        self.casters = [None if lt.shadow_link is None else tuple(i for i, p in enumerate(paths) if lt.shadow_link(p))
                        for lt in lights]
        self._scenes: dict[tuple[int, ...], Any] = {}
        self._lock = threading.Lock()

    def shadow_scene(self, li: int, ray_scene: Any) -> Any:
        """The RayScene light li's shadow rays see: all geometry, or only its shadowLink's meshes
        (one scene per distinct subset, built on first use)."""
        subset = self.casters[li]
        if ray_scene is None or subset is None:
            return ray_scene
        if len(subset) == len(self.meshes):
            return ray_scene
        with self._lock:
            if subset not in self._scenes:
                from pointsss.lighting.rays import RayScene

                scene = RayScene([self.meshes[i] for i in subset], threads=getattr(ray_scene, "threads", 0))
                scene.commit()
                self._scenes[subset] = scene
            return self._scenes[subset]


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
        # per light: what was read, defaulted and ignored (pointsss.lighting.understood); from_stage fills it
        self.understood: list[dict[str, Any]] = []
        self._linked: _LinkedMeshes | None = None

    def __len__(self) -> int:
        return len(self.lights)

    def describe(self) -> list[dict[str, Any]]:
        return [light.describe() for light in self.lights]

    @property
    def linked(self) -> bool:
        """Whether any light has an authored light or shadow link (irradiance then needs receivers)."""
        return any(lt.light_link is not None or lt.shadow_link is not None for lt in self.lights)

    def receives(self, index: int) -> np.ndarray | None:
        """Per mesh given to link_meshes, whether light ``index`` lights it; None when it lights every mesh."""
        return None if self._linked is None else self._linked.receive[index]

    def link_meshes(self, meshes: list[Any]) -> LightRig:
        """Resolve every light's lightLink and shadowLink against `meshes` (the list that a
        RayScene holds, whose indices irradiance's ``receivers`` name). Returns self."""
        self._linked = _LinkedMeshes(self.lights, meshes)
        return self

    # -- reading UsdLux ------------------------------------------------------------------------

    @classmethod
    def from_stage(cls, stage: Any, time: Any = None, meters_per_unit: float | None = None) -> LightRig:
        """Read every active, visible UsdLux light of `stage` at time code `time` (default: Default)."""
        from pxr import Sdf, Tf, Usd, UsdGeom, UsdLux

        from pointsss.lighting.understood import understood_light

        if stage is None:
            raise StageError("no stage given to LightRig.from_stage")
        tc = Usd.TimeCode.Default() if time is None else (time if isinstance(time, Usd.TimeCode)
                                                          else Usd.TimeCode(float(time)))
        mpu = float(meters_per_unit) if meters_per_unit else float(UsdGeom.GetStageMetersPerUnit(stage))
        cache = UsdGeom.XformCache(tc)
        lights: list[Light] = []
        warnings: list[dict[str, str]] = []
        understood: list[dict[str, Any]] = []

        def warn(prim: Any, msg: str) -> None:
            warnings.append({"prim": str(prim.GetPath()), "warning": msg})

        prim = None
        try:
            for prim in stage.Traverse():
                if not prim.HasAPI(UsdLux.LightAPI):
                    continue
                if prim.IsA(UsdGeom.Imageable) and UsdGeom.Imageable(prim).ComputeVisibility(tc) == UsdGeom.Tokens.invisible:
                    warn(prim, "light is invisible: skipped")
                    understood.append({"prim": str(prim.GetPath()), "kind": prim.GetTypeName(), "read": {},
                                       "defaulted": {}, "ignored": [], "skipped": "invisible"})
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
                    understood.append({"prim": str(prim.GetPath()), "kind": prim.GetTypeName(), "read": {},
                                       "defaulted": {}, "ignored": [],
                                       "skipped": f"light type {what} is not supported"})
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
                    kw.update(_texture_input(prim, kind, r.GetTextureFileAttr(), get, matrix))
                elif kind == "disk":
                    kw["radius"] = float(get(UsdLux.DiskLight(prim).GetRadiusAttr(), 0.5))
                elif kind == "dome":
                    kw.update(_texture_input(prim, kind, UsdLux.DomeLight(prim).GetTextureFileAttr(), get, matrix,
                                             UsdLux.DomeLight(prim).GetTextureFormatAttr()))
                kw["light_link"] = _collection_predicate(stage, prim, "lightLink")
                kw["shadow_link"] = _collection_predicate(stage, prim, "shadowLink")
                understood.append(understood_light(prim, kind, tc, temp is not None))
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
        rig = cls(lights, mpu, warnings)
        rig.understood = understood
        return rig

    # -- irradiance ----------------------------------------------------------------------------

    def irradiance(self, points: Any, normals: Any, eta: Any = 1.0, ray_scene: Any = None, *,
                   samples: int = 16, threads: int = 0, receivers: Any = None,
                   shadow_origins: Any = None, incidence_albedo: Any = None,
                   exit_cosine: Any = None) -> np.ndarray:
        """Fresnel-transmitted irradiance E at surface points. (M,3) float32.

        points (M,3) world, normals (M,3) front-facing (normalised here),
        eta scalar or (M,) relative index of the medium below the surface,
        ray_scene: a RayScene for shadows, or None for no occlusion, samples:
        directions per point for each area, dome or finite-angle distant light,
        threads: 0 for every available core. The result does not depend on
        the thread count or on the other points of the batch. A point facing away from a light gets nothing from it; zero normals
        get 0. The result never holds NaN.
        receivers: (M,) index of each point's mesh in the list given to link_meshes; needed when a
        light has a light or shadow link (a point of a mesh outside a light's lightLink gets nothing
        from it; only meshes in its shadowLink shadow it).
        shadow_origins (M,3): where each point's shadow rays start instead of the point itself
        (pointsss.lighting.terminator: the smooth surface over a coarse, smooth-shaded triangle); the
        shading stays at the points.
        incidence_albedo (M,3): the response of an "mc" material, each point's albedo (total reflectance
        at normal incidence): every direction sample of a light is weighted, per channel, by the
        incidence factor A(mu0) / A(1) at its cosine mu0 to the normal (pointsss.hfunction), so that E
        is the normal-incidence light that reflects what the oblique light does. Rows of NaN (and the
        default None) are not weighted.
        exit_cosine (M,): with incidence_albedo, each point's cosine mu to the eye: every direction
        sample is weighted by exact_incidence_factor(albedo, mu0, mu) instead (pointsss.hfunction), so
        that E times exit_factor(albedo, mu) is the half-space's exact reflection towards the eye, not
        the product of the incidence and the exit factor.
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
        resp, albedo = _checked_response(incidence_albedo, m, exit_cosine)
        recv, scenes = self._links(m, receivers, ray_scene)
        out = np.zeros((m, 3), dtype=np.float32)

        def run(lo: int, hi: int) -> None:
            acc = np.zeros((hi - lo, 3))
            nn = _unit(n[lo:hi])
            with np.errstate(over="ignore", invalid="ignore", divide="ignore", under="ignore"):
                for li, light in enumerate(self.lights):
                    oo = None if shadow_origins is None else o[lo:hi]
                    mask = self._linked.receive[li] if self._linked is not None else None
                    rows = np.ones(hi - lo, bool) if mask is None else mask[recv[lo:hi]]
                    part = np.zeros((hi - lo, 3))
                    # the weighted points apart from the others: those stay as without a response
                    weighted = np.zeros(hi - lo, bool) if resp is None else resp[lo:hi]
                    for sel, rr in ((np.flatnonzero(rows & ~weighted), None),
                                    (np.flatnonzero(rows & weighted), None if resp is None else albedo[lo:hi])):
                        if sel.size == 0:
                            continue
                        whole = sel.size == hi - lo
                        part_sel = self._light_irradiance(
                            li, light, p[lo:hi] if whole else p[lo:hi][sel], nn if whole else nn[sel],
                            e[lo:hi] if whole else e[lo:hi][sel], scenes[li], samples,
                            None if oo is None else (oo if whole else oo[sel]),
                            None if rr is None else rr[sel])
                        if whole:
                            part = part_sel
                        else:
                            part[sel] = part_sel
                    _check_irradiance(part, p[lo:hi], [light])
                    acc += part
            _check_irradiance(acc, p[lo:hi], self.lights)
            out[lo:hi] = np.clip(acc, 0.0, None)

        per_chunk = max(1, _RAYS_PER_CHUNK // samples)
        parallel_slices(m, threads, run, min_size=max(1, min(per_chunk, 1 << 14)), max_size=per_chunk)
        return out

    def _links(self, m: int, receivers: Any, ray_scene: Any) -> tuple[np.ndarray | None, list[Any]]:
        """Checked receivers, and the RayScene each light's shadow rays see."""
        if not self.linked:
            return None, [ray_scene] * len(self.lights)
        first = next(lt.prim_path for lt in self.lights if lt.light_link is not None or lt.shadow_link is not None)
        if self._linked is None or receivers is None:
            raise InputError(f"light {first} has an authored light or shadow link: call link_meshes(meshes) on the "
                             "rig and pass receivers= (each point's mesh index) to irradiance")
        recv = np.asarray(receivers, dtype=np.int64).reshape(-1)
        if recv.shape != (m,):
            raise InputError(f"receivers must have shape ({m},), one mesh index per point, got {recv.shape}")
        if m and (recv.min() < 0 or recv.max() >= len(self._linked.meshes)):
            raise InputError(f"receivers hold a mesh index outside the {len(self._linked.meshes)} linked meshes")
        return recv, [self._linked.shadow_scene(li, ray_scene) for li in range(len(self.lights))]

    def _shifts(self, li: int, light: Light, p: np.ndarray, strategy: str = "") -> np.ndarray:
        key = f"{li}:{light.prim_path}" + (f":{strategy}" if strategy else "")
        h = position_hash(p, self.seed_quantum, salt=string_hash(key))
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
                          ray_scene: Any, samples: int, o: np.ndarray | None = None,
                          resp: np.ndarray | None = None) -> np.ndarray:
        """E from one light at points p with unit normals n; shadow rays start at o (default p).
        resp (m,3): each point's normal-incidence albedo, weighting each direction by the incidence
        factor (pointsss.hfunction; None: unweighted)."""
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
                if resp is not None:
                    out[idx] *= _incidence(resp[idx], c[idx])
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
            if light.texture is not None:
                return self._dome_map_irradiance(li, light, p, n, eta, ray_scene, samples, o, resp)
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
            den = ft.sum(axis=1)
            hemi = fresnel_transmittance_hemispherical(np.unique(eta[idx]))
            avg = hemi[np.searchsorted(np.unique(eta[idx]), eta[idx])]
            if resp is not None:  # each direction weighted by its incidence factor
                num3 = np.einsum("ij,ijk->ik", ft * vis, _incidence(resp[idx][:, None, :], cz))
                frac3 = np.divide(num3, den[:, None], out=np.zeros_like(num3), where=den[:, None] > 0)
                out[idx] = light.rgb * (math.pi * avg)[:, None] * frac3
                return out
            num = (ft * vis).sum(axis=1)
            frac = np.divide(num, den, out=np.zeros_like(num), where=den > 0)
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
                if resp is not None:
                    out[idx] *= _incidence(resp[idx], c[idx])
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
        elif light.kind == "rect" and light.texture is not None:
            return self._rect_texture_irradiance(li, light, p, n, eta, ray_scene, samples, o, resp)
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
        if resp is not None:  # each sample weighted by its own incidence factor, per channel
            est3 = np.einsum("ij,ijk->ik", contrib * vis, _incidence(resp[idx][:, None, :], cos_i))
            if exact is not None:
                wsum = weight.sum(axis=1)
                use = np.isfinite(exact) & (wsum > 0)
                est3[use] = (exact[use] / wsum[use])[:, None] * est3[use]
            out[idx] = radiance * est3
            return out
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

    def _dome_map_irradiance(self, li: int, light: Light, p: np.ndarray, n: np.ndarray, eta: np.ndarray,
                             ray_scene: Any, samples: int, o: np.ndarray | None = None,
                             resp: np.ndarray | None = None) -> np.ndarray:
        """E from a lat-long dome: multiple importance sampling (balance heuristic, Veach 1997 ch. 9) of
        ceil(samples/2) directions from the map's distribution and the rest cosine-weighted, each set
        a Hammersley set under its own rotation of the point's seed."""
        env = light.texture
        out = np.zeros((p.shape[0], 3))
        idx = np.flatnonzero((n != 0).any(axis=1))
        if idx.size == 0 or env.dist is None:
            return out
        n_map = (samples + 1) // 2
        n_cos = samples - n_map
        shifts = self._shifts(li, light, p[idx])
        nn = n[idx]
        d_map, pdf_map, rad_map = env.sample(rotated_points(n_map, shifts))
        sets = [(d_map, pdf_map, rad_map)]
        if n_cos:
            u = rotated_points(n_cos, self._shifts(li, light, p[idx], "cosine"))
            t, s = _basis(nn)
            r = np.sqrt(u[..., 0])
            phi = 2.0 * np.pi * u[..., 1]
            cz = np.sqrt(np.clip(1.0 - u[..., 0], 0.0, 1.0))
            d_cos = (t[:, None] * (r * np.cos(phi))[..., None] + s[:, None] * (r * np.sin(phi))[..., None]
                     + nn[:, None] * cz[..., None])
            sets.append((d_cos, env.pdf(d_cos), env.radiance(d_cos)))
        total = np.zeros((idx.size, 3))
        for d, pdf_l, rad in sets:
            cos_i = np.einsum("ijk,ik->ij", d, nn)
            pos = np.clip(cos_i, 0.0, None)
            # balance heuristic over both strategies: f / (n_map p_map + n_cos p_cos)
            denom = n_map * pdf_l + n_cos * pos / math.pi
            w = np.divide(pos * fresnel_transmittance(eta[idx][:, None], cos_i), denom,
                          out=np.zeros_like(pos), where=denom > 0)
            live = (w > 0) & (rad > 0).any(axis=-1)
            vis = self._trace(ray_scene, light, (p if o is None else o)[idx], nn, d, np.inf, live)
            if resp is not None:
                rad = rad * _incidence(resp[idx][:, None, :], cos_i)
            total += np.einsum("ij,ijk->ik", w * vis, rad)
        out[idx] = light.rgb * total
        return out

    def _rect_texture_irradiance(self, li: int, light: Light, p: np.ndarray, n: np.ndarray, eta: np.ndarray,
                                 ray_scene: Any, samples: int, o: np.ndarray | None = None,
                                 resp: np.ndarray | None = None) -> np.ndarray:
        """E from a textured RectLight: points on the rectangle drawn by texel luminance (area
        importance), radiance rgb · texel, the estimate Σ L G F_t V / (pdf · samples)."""
        tex = light.texture
        out = np.zeros((p.shape[0], 3))
        M3, T = light.matrix[:3, :3], light.matrix[3, :3]
        ex = np.array([light.width / 2.0, 0.0, 0.0]) @ M3
        ey = np.array([0.0, light.height / 2.0, 0.0]) @ M3
        area = 4.0 * np.linalg.norm(np.cross(ex, ey))
        if area == 0.0 or tex.dist is None:
            return out
        n_l = _unit(np.cross(ex, ey))
        if float(n_l @ (np.array([0.0, 0.0, 1.0]) @ M3)) < 0:
            n_l = -n_l
        radiance = light.rgb / (area * self.meters_per_unit**2) if light.normalize else light.rgb
        idx = np.flatnonzero((n != 0).any(axis=1) & (((p - T) @ n_l) < 0))
        if idx.size == 0:
            return out
        a, b, pdf_ab, texel = tex.sample(rotated_points(samples, self._shifts(li, light, p[idx])))
        y = T + a[..., None] * ex + b[..., None] * ey
        v = y - p[idx][:, None, :]
        d2 = np.einsum("ijk,ijk->ij", v, v)
        dist = np.sqrt(d2)
        d = v / np.where(dist > 0, dist, 1.0)[..., None]
        cos_l = np.clip(d @ n_l, 0.0, None)
        cos_i = np.einsum("ijk,ik->ij", d, n[idx])
        # [-1,1]² maps onto the rectangle with Jacobian area/4: pdf per world area is pdf_ab · 4/area
        g = np.divide(cos_l * np.clip(cos_i, 0.0, None) * area, d2 * 4.0 * pdf_ab * samples,
                      out=np.zeros_like(d2), where=(d2 > 0) & (pdf_ab > 0))
        w = g * fresnel_transmittance(eta[idx][:, None], cos_i)
        vis = self._trace(ray_scene, light, (p if o is None else o)[idx], n[idx], d, dist * (1.0 - _SHADOW_SHORTEN),
                          w > 0)
        if resp is not None:
            texel = texel * _incidence(resp[idx][:, None, :], cos_i)
        out[idx] = radiance * np.einsum("ij,ijk->ik", w * vis, texel)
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
