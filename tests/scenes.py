"""Small procedural USD stages for the tests of every part.

Import from a test as ``from scenes import make_plane_stage`` (pytest puts
tests/ on sys.path) or ``from tests.scenes import ...``. Every function writes
only where it is told; stages are built with pxr only (catmull_clark_limit_area
alone uses pointsss.scene.subdiv).

Conventions: scene units, ``upAxis`` Z by default so that a plane at z = 0
faces +Z and a default camera (looking down -Z) sees it from above. Meshes get
``subdivisionScheme = "none"`` unless asked otherwise (USD's own default is
catmullClark, which the scene reader refines).

The signatures here are a contract for other tests: add keyword arguments,
never change or remove existing ones.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt

Vec3 = Sequence[float]

# ---------------------------------------------------------------------------
# stage and meshes


def make_stage(path: str | os.PathLike | None = None, *, meters_per_unit: float = 1.0,
               up_axis: str = "Z", start: float | None = None, end: float | None = None) -> Usd.Stage:
    """A new stage (in memory when path is None) with a /World xform as default prim."""
    stage = Usd.Stage.CreateNew(str(path)) if path is not None else Usd.Stage.CreateInMemory()
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if up_axis.upper() == "Z" else UsdGeom.Tokens.y)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    if start is not None:
        stage.SetStartTimeCode(start)
    if end is not None:
        stage.SetEndTimeCode(end)
    return stage


def _set_translate(xformable: UsdGeom.Xformable, translate: Vec3 | None) -> None:
    if translate is not None and any(float(t) != 0.0 for t in translate):
        xformable.AddTranslateOp().Set(Gf.Vec3d(*map(float, translate)))


def add_mesh(stage: Usd.Stage, path: str, points, face_counts, face_indices, *,
             subdivision_scheme: str | None = "none", orientation: str | None = None,
             normals=None, normals_interpolation: str = "vertex", translate: Vec3 | None = None,
             material: UsdShade.Material | None = None, group: str | None = None,
             purpose: str | None = None, visibility: str | None = None) -> UsdGeom.Mesh:
    """Define a mesh prim. ``subdivision_scheme=None`` leaves it unauthored
    (USD's default, catmullClark). ``normals`` go to ``primvars:normals`` with
    the given interpolation. ``group`` authors the string primvar
    ``primvars:pointsss:group``."""
    mesh = UsdGeom.Mesh.Define(stage, path)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([int(c) for c in face_counts]))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for i in face_indices]))
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]))
    if subdivision_scheme is not None:
        mesh.CreateSubdivisionSchemeAttr(subdivision_scheme)
    if orientation is not None:
        mesh.CreateOrientationAttr(orientation)
    if normals is not None:
        n = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
        pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("normals", Sdf.ValueTypeNames.Normal3fArray,
                                                     normals_interpolation)
        pv.Set(Vt.Vec3fArray.FromNumpy(n))
    _set_translate(mesh, translate)
    if material is not None:
        bind_material(mesh.GetPrim(), material)
    if group is not None:
        set_group(mesh.GetPrim(), group)
    if purpose is not None:
        mesh.CreatePurposeAttr(purpose)
    if visibility is not None:
        mesh.CreateVisibilityAttr(visibility)
    return mesh


def plane_arrays(size: float | tuple[float, float] = 10.0, resolution: int = 1, *,
                 center: Vec3 = (0.0, 0.0, 0.0), axis: str = "Z"):
    """(points, face_counts, face_indices) of a square grid of quads facing +axis."""
    sx, sy = (size, size) if np.isscalar(size) else size
    n = int(resolution)
    u = np.linspace(-0.5 * sx, 0.5 * sx, n + 1)
    v = np.linspace(-0.5 * sy, 0.5 * sy, n + 1)
    uu, vv = np.meshgrid(u, v, indexing="xy")
    zero = np.zeros_like(uu)
    if axis.upper() == "Z":
        pts = np.stack([uu, vv, zero], -1)
    elif axis.upper() == "Y":  # +Y facing: (u, 0, -v) keeps CCW seen from +Y
        pts = np.stack([uu, zero, -vv], -1)
    elif axis.upper() == "X":
        pts = np.stack([zero, uu, vv], -1)
    else:
        raise ValueError(f"axis must be X, Y or Z, not {axis!r}")
    pts = pts.reshape(-1, 3) + np.asarray(center, dtype=np.float64)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="xy")
    a = (j * (n + 1) + i).ravel()
    quads = np.stack([a, a + 1, a + n + 2, a + n + 1], -1)
    return pts, np.full(len(quads), 4), quads.ravel()


def add_plane(stage: Usd.Stage, path: str = "/World/Plane", size: float | tuple[float, float] = 10.0,
              resolution: int = 1, *, center: Vec3 = (0.0, 0.0, 0.0), axis: str = "Z",
              **mesh_kwargs) -> UsdGeom.Mesh:
    """A flat grid of ``resolution``² quads, side ``size``, facing +axis."""
    pts, counts, idx = plane_arrays(size, resolution, center=center, axis=axis)
    return add_mesh(stage, path, pts, counts, idx, **mesh_kwargs)


def box_arrays(size: float | Vec3 = 1.0, center: Vec3 = (0.0, 0.0, 0.0)):
    """(points, face_counts, face_indices) of an axis-aligned box, 6 outward quads."""
    s = np.broadcast_to(np.asarray(size, dtype=np.float64), (3,)) * 0.5
    corners = np.array([[x, y, z] for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)], dtype=np.float64)
    pts = corners * s + np.asarray(center, dtype=np.float64)
    # vertex index = x + 2y + 4z (bits); faces CCW seen from outside
    quads = [[0, 2, 3, 1],  # -z
             [4, 5, 7, 6],  # +z
             [0, 1, 5, 4],  # -y
             [2, 6, 7, 3],  # +y
             [0, 4, 6, 2],  # -x
             [1, 3, 7, 5]]  # +x
    return pts, [4] * 6, [i for q in quads for i in q]


def add_box(stage: Usd.Stage, path: str = "/World/Box", size: float | Vec3 = 1.0,
            center: Vec3 = (0.0, 0.0, 0.0), **mesh_kwargs) -> UsdGeom.Mesh:
    """An axis-aligned box of 6 quads with outward (CCW) faces."""
    pts, counts, idx = box_arrays(size, center)
    return add_mesh(stage, path, pts, counts, idx, **mesh_kwargs)


def sphere_arrays(radius: float = 1.0, center: Vec3 = (0.0, 0.0, 0.0), n_lat: int = 24, n_lon: int = 48):
    """(points, face_counts, face_indices) of a UV sphere: triangle fans at the
    poles, quads elsewhere, all CCW seen from outside."""
    th = np.linspace(0.0, math.pi, n_lat + 1)[1:-1]
    ph = np.linspace(0.0, 2 * math.pi, n_lon, endpoint=False)
    tt, pp = np.meshgrid(th, ph, indexing="ij")
    ring = np.stack([np.sin(tt) * np.cos(pp), np.sin(tt) * np.sin(pp), np.cos(tt)], -1).reshape(-1, 3)
    pts = np.vstack([[0, 0, 1], ring, [0, 0, -1]]) * radius + np.asarray(center, dtype=np.float64)
    south = len(pts) - 1
    counts, idx = [], []

    def r(i, j):  # ring i (0 = nearest north), longitude j
        return 1 + i * n_lon + (j % n_lon)

    for j in range(n_lon):
        counts.append(3)
        idx += [0, r(0, j), r(0, j + 1)]
    for i in range(n_lat - 2):
        for j in range(n_lon):
            counts.append(4)
            idx += [r(i, j), r(i + 1, j), r(i + 1, j + 1), r(i, j + 1)]
    for j in range(n_lon):
        counts.append(3)
        idx += [south, r(n_lat - 2, j + 1), r(n_lat - 2, j)]
    return pts, counts, idx


def sphere_mesh(n_lat: int, n_lon: int, radius: float = 1.0, path: str = "/sphere"):
    """sphere_arrays() as a pointsss MeshInstance at the origin: each quad split into (a, b, c) and
    (a, c, d), corner normals the exact sphere's."""
    from pointsss.scene.mesh import MeshInstance

    pts, counts, idx = sphere_arrays(radius, n_lat=n_lat, n_lon=n_lon)
    tris, at = [], 0
    for n in counts:
        face = idx[at:at + n]
        tris += [[face[0], face[k], face[k + 1]] for k in range(1, n - 1)]
        at += n
    tris = np.asarray(tris, np.int32)
    return MeshInstance(path, pts, tris, (pts / radius)[tris].astype(np.float32))


def add_sphere(stage: Usd.Stage, path: str = "/World/Sphere", radius: float = 1.0,
               center: Vec3 = (0.0, 0.0, 0.0), *, n_lat: int = 24, n_lon: int = 48,
               **mesh_kwargs) -> UsdGeom.Mesh:
    """A polygonal UV sphere (not a UsdGeom.Sphere gprim: pointsss reads meshes)."""
    pts, counts, idx = sphere_arrays(radius, center, n_lat, n_lon)
    return add_mesh(stage, path, pts, counts, idx, **mesh_kwargs)


def set_group(prim: Usd.Prim, group: str) -> None:
    """Author the scatter group as the string primvar ``primvars:pointsss:group``."""
    pv = UsdGeom.PrimvarsAPI(prim).CreatePrimvar("pointsss:group", Sdf.ValueTypeNames.String,
                                                 UsdGeom.Tokens.constant)
    pv.Set(group)


# ---------------------------------------------------------------------------
# materials

#: Jensen et al. 2001 skin1, per mm (sigma_s', sigma_a) RGB.
SKIN1_SIGMA_S_PRIME_MM = (0.74, 0.88, 1.01)
SKIN1_SIGMA_A_MM = (0.032, 0.17, 0.48)

#: an artist-form (standard_surface) material whose channels differ in radius, so that each channel's
#: disk and local term are its own: add_sss_material's / make_plane_stage's material_kwargs
CHANNEL_RADII_MATERIAL = dict(color=(0.8, 0.5, 0.3), radius=(1.0, 0.5, 0.25), scale=0.2)


def add_sss_material(stage: Usd.Stage, path: str = "/World/Looks/SSS", form: str = "standard_surface", *,
                     color: Vec3 = (0.8, 0.5, 0.3), radius: Vec3 | float = (1.0, 0.5, 0.25),
                     scale: float | Vec3 = 1.0, weight: float = 1.0, ior: float | None = None,
                     sigma_a: Vec3 = SKIN1_SIGMA_A_MM, sigma_s_prime: Vec3 = SKIN1_SIGMA_S_PRIME_MM,
                     eta: float | None = None, profile: str | None = None) -> UsdShade.Material:
    """A material whose surface shader carries subsurface in one of the forms
    pointsss reads:

    - ``standard_surface`` (MaterialX ND_standard_surface_surfaceshader):
      subsurface=weight, subsurface_color=color, subsurface_radius=radius
      (color3), subsurface_scale=scale (float); specular_IOR=ior if given.
    - ``openpbr`` (ND_open_pbr_surface_surfaceshader): subsurface_weight=weight,
      subsurface_color=color, subsurface_radius=scale (float),
      subsurface_radius_scale=radius (color3); specular_ior=ior if given.
    - ``pxr`` (PxrSurface): subsurfaceGain=weight, subsurfaceColor=color,
      subsurfaceDmfp=scale (float, mm), subsurfaceDmfpColor=radius (color3).
    - ``physical``: pointsss:sigma_a / pointsss:sigma_s_prime (color3, per mm)
      on the Material prim, pointsss:eta (default 1.4), pointsss:profile (default dipole).
    - ``plain``: a standard_surface with subsurface 0 (not an SSS material).

    ``eta`` / ``profile`` author the pointsss:eta / pointsss:profile overrides
    on the Material prim for any form.
    """
    mat = UsdShade.Material.Define(stage, path)
    prim = mat.GetPrim()
    c3 = Sdf.ValueTypeNames.Color3f
    f1 = Sdf.ValueTypeNames.Float

    def vec(v):
        v = np.broadcast_to(np.asarray(v, dtype=np.float64), (3,))
        return Gf.Vec3f(*map(float, v))

    if form in ("standard_surface", "plain", "openpbr", "pxr"):
        sh = UsdShade.Shader.Define(stage, path + "/Surface")
        if form in ("standard_surface", "plain"):
            sh.CreateIdAttr("ND_standard_surface_surfaceshader")
            sh.CreateInput("base_color", c3).Set(vec(color))
            sh.CreateInput("subsurface", f1).Set(0.0 if form == "plain" else float(weight))
            sh.CreateInput("subsurface_color", c3).Set(vec(color))
            sh.CreateInput("subsurface_radius", c3).Set(vec(radius))
            sh.CreateInput("subsurface_scale", f1).Set(float(np.mean(scale)))
            if ior is not None:
                sh.CreateInput("specular_IOR", f1).Set(float(ior))
            out = sh.CreateOutput("out", Sdf.ValueTypeNames.Token)
            mat.CreateSurfaceOutput("mtlx").ConnectToSource(out)
        elif form == "openpbr":
            sh.CreateIdAttr("ND_open_pbr_surface_surfaceshader")
            sh.CreateInput("subsurface_weight", f1).Set(float(weight))
            sh.CreateInput("subsurface_color", c3).Set(vec(color))
            sh.CreateInput("subsurface_radius", f1).Set(float(np.mean(scale)))
            sh.CreateInput("subsurface_radius_scale", c3).Set(vec(radius))
            if ior is not None:
                sh.CreateInput("specular_ior", f1).Set(float(ior))
            out = sh.CreateOutput("out", Sdf.ValueTypeNames.Token)
            mat.CreateSurfaceOutput("mtlx").ConnectToSource(out)
        else:
            sh.CreateIdAttr("PxrSurface")
            sh.CreateInput("subsurfaceGain", f1).Set(float(weight))
            sh.CreateInput("subsurfaceColor", c3).Set(vec(color))
            sh.CreateInput("subsurfaceDmfp", f1).Set(float(np.mean(scale)))
            sh.CreateInput("subsurfaceDmfpColor", c3).Set(vec(radius))
            out = sh.CreateOutput("out", Sdf.ValueTypeNames.Token)
            mat.CreateSurfaceOutput("ri").ConnectToSource(out)
    elif form == "physical":
        prim.CreateAttribute("pointsss:sigma_a", c3).Set(vec(sigma_a))
        prim.CreateAttribute("pointsss:sigma_s_prime", c3).Set(vec(sigma_s_prime))
        if eta is None:
            eta = 1.4
        if profile is None:
            profile = "dipole"
    else:
        raise ValueError(f"unknown material form {form!r}")
    if eta is not None:
        prim.CreateAttribute("pointsss:eta", f1).Set(float(eta))
    if profile is not None:
        prim.CreateAttribute("pointsss:profile", Sdf.ValueTypeNames.Token).Set(profile)
    return mat


def bind_material(prim: Usd.Prim, material: UsdShade.Material) -> None:
    """Bind ``material`` to ``prim`` (all purposes)."""
    UsdShade.MaterialBindingAPI.Apply(prim).Bind(material)


# ---------------------------------------------------------------------------
# lights and camera


def _aim_minus_z(direction: Vec3) -> Gf.Matrix4d:
    """A rotation that takes the local -Z axis to ``direction``."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    z = -d
    helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = Gf.Matrix4d(1.0)
    for r, row in enumerate((x, y, z)):  # USD row-vector convention: rows are the axes
        m.SetRow(r, Gf.Vec4d(float(row[0]), float(row[1]), float(row[2]), 0.0))
    return m


def _place(xformable: UsdGeom.Xformable, position: Vec3 | None, direction: Vec3 | None) -> None:
    m = _aim_minus_z(direction) if direction is not None else Gf.Matrix4d(1.0)
    if position is not None:
        m.SetTranslateOnly(Gf.Vec3d(*map(float, position)))
    if m != Gf.Matrix4d(1.0):
        xformable.AddTransformOp().Set(m)


def _light_common(light, intensity, exposure, color, normalize):
    light.CreateIntensityAttr(float(intensity))
    if exposure:
        light.CreateExposureAttr(float(exposure))
    light.CreateColorAttr(Gf.Vec3f(*map(float, color)))
    if normalize is not None:
        light.CreateNormalizeAttr(bool(normalize))


def add_distant_light(stage: Usd.Stage, path: str = "/World/Sun", *, direction: Vec3 = (0.0, 0.0, -1.0),
                      intensity: float = 1.0, exposure: float = 0.0, color: Vec3 = (1.0, 1.0, 1.0),
                      angle: float | None = 0.0, normalize: bool | None = None) -> UsdLux.DistantLight:
    """A distant light travelling along ``direction`` (its local -Z).
    ``angle`` defaults to 0 (a hard sun), not USD's 0.53."""
    light = UsdLux.DistantLight.Define(stage, path)
    _light_common(light, intensity, exposure, color, normalize)
    if angle is not None:
        light.CreateAngleAttr(float(angle))
    _place(light, None, direction)
    return light


def add_sphere_light(stage: Usd.Stage, path: str = "/World/SphereLight", *, position: Vec3 = (0.0, 0.0, 5.0),
                     radius: float = 0.5, intensity: float = 1.0, exposure: float = 0.0,
                     color: Vec3 = (1.0, 1.0, 1.0), treat_as_point: bool = False,
                     normalize: bool | None = None) -> UsdLux.SphereLight:
    light = UsdLux.SphereLight.Define(stage, path)
    _light_common(light, intensity, exposure, color, normalize)
    light.CreateRadiusAttr(float(radius))
    if treat_as_point:
        light.CreateTreatAsPointAttr(True)
    _place(light, position, None)
    return light


def add_rect_light(stage: Usd.Stage, path: str = "/World/RectLight", *, position: Vec3 = (0.0, 0.0, 5.0),
                   direction: Vec3 = (0.0, 0.0, -1.0), width: float = 1.0, height: float = 1.0,
                   intensity: float = 1.0, exposure: float = 0.0, color: Vec3 = (1.0, 1.0, 1.0),
                   normalize: bool | None = None) -> UsdLux.RectLight:
    """A rect light at ``position`` emitting along ``direction`` (its local -Z)."""
    light = UsdLux.RectLight.Define(stage, path)
    _light_common(light, intensity, exposure, color, normalize)
    light.CreateWidthAttr(float(width))
    light.CreateHeightAttr(float(height))
    _place(light, position, direction)
    return light


def add_disk_light(stage: Usd.Stage, path: str = "/World/DiskLight", *, position: Vec3 = (0.0, 0.0, 5.0),
                   direction: Vec3 = (0.0, 0.0, -1.0), radius: float = 0.5, intensity: float = 1.0,
                   exposure: float = 0.0, color: Vec3 = (1.0, 1.0, 1.0),
                   normalize: bool | None = None) -> UsdLux.DiskLight:
    light = UsdLux.DiskLight.Define(stage, path)
    _light_common(light, intensity, exposure, color, normalize)
    light.CreateRadiusAttr(float(radius))
    _place(light, position, direction)
    return light


def add_dome_light(stage: Usd.Stage, path: str = "/World/Dome", *, intensity: float = 1.0,
                   exposure: float = 0.0, color: Vec3 = (1.0, 1.0, 1.0)) -> UsdLux.DomeLight:
    light = UsdLux.DomeLight.Define(stage, path)
    _light_common(light, intensity, exposure, color, None)
    return light


def add_camera(stage: Usd.Stage, path: str = "/World/Camera", *, position: Vec3 = (0.0, 0.0, 10.0),
               direction: Vec3 = (0.0, 0.0, -1.0), focal_length: float = 50.0,
               horizontal_aperture: float = 36.0, vertical_aperture: float = 24.0,
               clipping_range: tuple[float, float] = (0.1, 10000.0),
               projection: str = "perspective") -> UsdGeom.Camera:
    """A camera at ``position`` looking along ``direction`` (its local -Z).
    Focal length and apertures in tenths of a scene unit, as USD has them."""
    cam = UsdGeom.Camera.Define(stage, path)
    cam.CreateFocalLengthAttr(float(focal_length))
    cam.CreateHorizontalApertureAttr(float(horizontal_aperture))
    cam.CreateVerticalApertureAttr(float(vertical_aperture))
    cam.CreateClippingRangeAttr(Gf.Vec2f(*map(float, clipping_range)))
    cam.CreateProjectionAttr(projection)
    _place(cam, position, direction)
    return cam


# ---------------------------------------------------------------------------
# whole stages


def make_plane_stage(path: str | os.PathLike, *, size: float = 10.0, resolution: int = 1,
                     meters_per_unit: float = 1.0, form: str = "standard_surface",
                     light_intensity: float | None = 1.0, light_direction: Vec3 = (0.0, 0.0, -1.0),
                     camera: bool = True, material_kwargs: dict | None = None,
                     light_color: Vec3 = (1.0, 1.0, 1.0)) -> str:
    """Save a stage with an SSS plane /World/Plane (z = 0, facing +Z), a
    distant light /World/Sun (None: no light) and a camera /World/Camera at
    z = 10 looking down. Returns the path as a string."""
    stage = make_stage(path, meters_per_unit=meters_per_unit)
    mat = add_sss_material(stage, "/World/Looks/SSS", form, **(material_kwargs or {}))
    add_plane(stage, "/World/Plane", size, resolution, material=mat)
    if light_intensity is not None:
        add_distant_light(stage, "/World/Sun", direction=light_direction, intensity=light_intensity,
                          color=light_color)
    if camera:
        add_camera(stage, "/World/Camera")
    stage.GetRootLayer().Save()
    return str(path)


def make_sphere_stage(path: str | os.PathLike, *, radius: float = 1.0, center: Vec3 = (0.0, 0.0, 0.0),
                      n_lat: int = 24, n_lon: int = 48, meters_per_unit: float = 1.0,
                      form: str = "standard_surface", light_intensity: float | None = 1.0,
                      light_direction: Vec3 = (-1.0, 0.0, 0.0), camera: bool = True,
                      material_kwargs: dict | None = None, light_color: Vec3 = (1.0, 1.0, 1.0)) -> str:
    """Save a stage with an SSS UV sphere /World/Sphere lit from one side by
    /World/Sun (travelling along ``light_direction``) and a camera at z = 10."""
    stage = make_stage(path, meters_per_unit=meters_per_unit)
    mat = add_sss_material(stage, "/World/Looks/SSS", form, **(material_kwargs or {}))
    add_sphere(stage, "/World/Sphere", radius, center, n_lat=n_lat, n_lon=n_lon, material=mat)
    if light_intensity is not None:
        add_distant_light(stage, "/World/Sun", direction=light_direction, intensity=light_intensity,
                          color=light_color)
    if camera:
        add_camera(stage, "/World/Camera", position=(center[0], center[1], center[2] + 10.0))
    stage.GetRootLayer().Save()
    return str(path)


def make_occluded_plane_stage(path: str | os.PathLike, *, size: float = 10.0, box_size: float = 2.0,
                              box_height: float = 2.0, **kwargs) -> str:
    """The plane stage plus a non-SSS box /World/Occluder above the plane's
    centre (bottom at ``box_height``), which casts a shadow under a sun from +Z."""
    make_plane_stage(path, size=size, **kwargs)
    stage = Usd.Stage.Open(str(path))
    plain = add_sss_material(stage, "/World/Looks/Plain", "plain")
    add_box(stage, "/World/Occluder", box_size, (0.0, 0.0, box_height + 0.5 * box_size), material=plain)
    stage.GetRootLayer().Save()
    return str(path)


def make_two_group_stage(path: str | os.PathLike, *, size: float = 4.0, gap: float = 1.0,
                         meters_per_unit: float = 1.0) -> str:
    """Three SSS planes: /World/A and /World/B share group "skin", /World/C has
    no authored group (its own). Side by side along x, lit from +Z."""
    stage = make_stage(path, meters_per_unit=meters_per_unit)
    mat = add_sss_material(stage, "/World/Looks/SSS", "standard_surface")
    step = size + gap
    add_plane(stage, "/World/A", size, 2, center=(-step, 0, 0), material=mat, group="skin")
    add_plane(stage, "/World/B", size, 2, center=(0, 0, 0), material=mat, group="skin")
    add_plane(stage, "/World/C", size, 2, center=(step, 0, 0), material=mat)
    add_distant_light(stage, "/World/Sun")
    add_camera(stage, "/World/Camera", position=(0.0, 0.0, 20.0))
    stage.GetRootLayer().Save()
    return str(path)


# ---------------------------------------------------------------------------
# production-style stages (payloads, variants, instancing, subdivision)


def make_variant_shot(directory: str | os.PathLike, *, selection: str = "big",
                      sizes: dict[str, float] | None = None, offset: Vec3 = (0.0, 0.0, 3.0)) -> str:
    """Write asset.usda, set.usda and shot.usda under ``directory`` and
    return the shot's path.

    asset.usda: /Asset with variant set "size" (default {"small": 1, "big": 4}),
    each variant an SSS plane /Asset/Geo_<name> of that side, facing +Z; the
    asset's own selection is "small". set.usda payloads the asset on
    /World/Holder. shot.usda references set.usda's /World/Holder as
    /World/Hero, translated by ``offset``, and selects ``selection``. A sun
    from +Z and a camera at z = 20 looking down are in the shot.
    """
    d = os.fspath(directory)
    sizes = sizes or {"small": 1.0, "big": 4.0}
    stage = make_stage(os.path.join(d, "asset.usda"))
    asset = UsdGeom.Xform.Define(stage, "/Asset")
    stage.SetDefaultPrim(asset.GetPrim())
    mat = add_sss_material(stage, "/Asset/Looks/SSS", "standard_surface")
    vset = asset.GetPrim().GetVariantSets().AddVariantSet("size")
    for name, size in sizes.items():
        vset.AddVariant(name)
        vset.SetVariantSelection(name)
        with vset.GetVariantEditContext():
            add_plane(stage, f"/Asset/Geo_{name}", size, material=mat)
    vset.SetVariantSelection(next(iter(sizes)))
    stage.GetRootLayer().Save()
    set_stage = make_stage(os.path.join(d, "set.usda"))
    set_stage.DefinePrim("/World/Holder", "Xform").GetPayloads().AddPayload("./asset.usda")
    set_stage.GetRootLayer().Save()
    shot = make_stage(os.path.join(d, "shot.usda"))
    hero = shot.DefinePrim("/World/Hero", "Xform")
    hero.GetReferences().AddReference("./set.usda", "/World/Holder")
    hero.GetVariantSets().GetVariantSet("size").SetVariantSelection(selection)
    _set_translate(UsdGeom.Xformable(hero), offset)
    add_distant_light(shot, "/World/Sun")
    add_camera(shot, "/World/Camera", position=(0.0, 0.0, 20.0))
    shot.GetRootLayer().Save()
    return os.path.join(d, "shot.usda")


#: where make_instancing_stage puts its instances (world positions of each instance's origin)
NATIVE_INSTANCE_OFFSETS = ((0.0, 0.0, 0.0), (10.0, 0.0, 0.0), (0.0, 20.0, 5.0))
POINT_INSTANCE_POSITIONS = ((-10.0, -10.0, 0.0), (-5.0, -10.0, 0.0), (-10.0, -5.0, 0.0), (-5.0, -5.0, 0.0))


def make_instancing_stage(path: str | os.PathLike, *, size: float = 1.0) -> str:
    """Save a stage with 3 native instances /World/Rock{0,1,2} of a class
    prototype holding an SSS plane "Geo" (side ``size``), at
    NATIVE_INSTANCE_OFFSETS, and a PointInstancer /World/Scatter with 4
    instances of an SSS plane prototype at POINT_INSTANCE_POSITIONS. The
    meshes read as /World/Rock<i>/Geo and /World/Scatter[<i>]/Pebble. Every
    plane faces +Z; a sun from +Z lights them."""
    stage = make_stage(path)
    mat = add_sss_material(stage, "/World/Looks/SSS", "standard_surface")
    protos = stage.DefinePrim("/World/Protos", "Xform")
    protos.SetSpecifier(Sdf.SpecifierClass)
    rock = stage.DefinePrim("/World/Protos/Rock", "Xform")
    add_plane(stage, "/World/Protos/Rock/Geo", size, material=mat)
    for i, off in enumerate(NATIVE_INSTANCE_OFFSETS):
        p = stage.DefinePrim(f"/World/Rock{i}", "Xform")
        p.GetInherits().AddInherit(rock.GetPath())
        p.SetInstanceable(True)
        _set_translate(UsdGeom.Xformable(p), off)
    inst = UsdGeom.PointInstancer.Define(stage, "/World/Scatter")
    add_plane(stage, "/World/Scatter/Protos/Pebble", size, material=mat)
    inst.CreatePrototypesRel().SetTargets([Sdf.Path("/World/Scatter/Protos/Pebble")])
    inst.CreateProtoIndicesAttr(Vt.IntArray([0] * len(POINT_INSTANCE_POSITIONS)))
    inst.CreatePositionsAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, p)) for p in POINT_INSTANCE_POSITIONS]))
    add_distant_light(stage, "/World/Sun")
    stage.GetRootLayer().Save()
    return str(path)


def make_subdiv_cube_stage(path: str | os.PathLike, *, size: float = 2.0, scheme: str | None = None,
                           form: str = "standard_surface") -> str:
    """Save a stage with an SSS cube cage /World/Cube whose subdivisionScheme
    is left unauthored (USD's default, catmullClark) unless ``scheme`` is given,
    lit by a sun from +Z."""
    stage = make_stage(path)
    mat = add_sss_material(stage, "/World/Looks/SSS", form)
    add_box(stage, "/World/Cube", size, subdivision_scheme=scheme, material=mat)
    add_distant_light(stage, "/World/Sun")
    stage.GetRootLayer().Save()
    return str(path)


def catmull_clark_limit_area(size: float = 2.0, level: int = 6) -> float:
    """The limit-surface area of a Catmull-Clark cube cage of side ``size``,
    by dense refinement (level 6 is within 0.02 % of level 8)."""
    from pointsss.scene import subdiv

    p, c, i = box_arrays(size)
    m = subdiv.refine(subdiv.Polygons(p, c, i), subdiv.CATMULL_CLARK, level)
    corners, _ = subdiv.fan_triangles(m.counts, m.indices)
    t = m.indices[corners]
    q = m.points
    return float(0.5 * np.linalg.norm(np.cross(q[t[:, 1]] - q[t[:, 0]], q[t[:, 2]] - q[t[:, 0]]), axis=1).sum())


# ---------------------------------------------------------------------------
# shading points


def plane_points(m: int, group_id: int, *, seed: int, half_width: float = 1.0):
    """``m`` shading points on the plane z = 0 within ``half_width`` of its centre, facing +Z, with
    irradiance in [0.5, 2) per channel, for ``group_id``: (positions (m,3) float64, normals (m,3)
    float32, irradiance (m,3) float32, group ids (m,) int32), the same for the same seed."""
    rng = np.random.default_rng(seed)
    pos = np.column_stack([rng.uniform(-half_width, half_width, (m, 2)), np.zeros(m)])
    nrm = np.tile(np.float32([0, 0, 1]), (m, 1))
    irr = rng.uniform(0.5, 2.0, (m, 3)).astype(np.float32)
    return pos, nrm, irr, np.full(m, group_id, np.int32)
