#!/usr/bin/env python3
"""Write the analytic example shots of pointsss as USD text layers.

    python examples/make_examples.py [--out examples]

Every example is a small procedural stage (pxr only, nothing from pointsss):
scene units are centimetres (metersPerUnit 0.01), Z is up, and a UsdRender
settings prim (/Render/Settings, named by the stage's renderSettingsPrimPath)
gives the camera and a 160×120 resolution, so that each renders in seconds:

- lit_plane.usda: a large plane under a distant light, with its closed-form
  radiance in the layer's custom data;
- shadow_edge.usda: the same plane, half in the shadow of an occluder that
  the camera does not see, with the closed form far on the lit side;
- sphere.usda: a sphere lit from one side (the terminator across the frame);
- multi_group.usda: several SSS groups (two prims sharing one group, a
  sphere of its own, a floor of another material) in each material form.

Closed form (JMLH 2001, DESIGN §2): a plane far larger than the profile's
radius, under a distant light of illuminance I at incidence θi, receives the
Fresnel-transmitted irradiance E = I cos θi F_t(η, cos θi) everywhere; its
exitance is M = E · Rd_total with the dipole's total diffuse reflectance
Rd_total = (α'/2)(1 + e^(−(4/3)A√(3(1−α')))) e^(−√(3(1−α'))), and the radiance
seen by a camera looking along the normal is L = F_t(η, 1)/π · M.

The layers carry it as ``customLayerData["pointsss:closed_form"]``:
``radiance`` (RGB), ``window`` (x0 y0 x1 y1 pixels, end exclusive) over
which the frame's mean must match, and a ``description``. `pointsss report`
prints closed form against measured for such stages.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdRender, UsdShade, Vt

RESOLUTION = (160, 120)
METERS_PER_UNIT = 0.01  # centimetres
FRAME = 1

#: Jensen et al. 2001, skin1, per mm.
SKIN1 = {"sigma_a": (0.032, 0.17, 0.48), "sigma_s_prime": (0.74, 0.88, 1.01)}
SKIN_ETA = 1.3

#: Sun for the plane examples: illuminance 1 at normal incidence, tilted 30° off the plane's normal.
SUN_ILLUMINANCE = 1.0
SUN_TILT_DEG = 30.0


# ------------------------------------------------------------------ closed form


def fresnel_transmittance(eta: float, cos_i: float) -> float:
    """1 − F_r of a smooth dielectric (unpolarised), light arriving from index 1."""
    sin2_t = (1.0 - cos_i * cos_i) / (eta * eta)
    if sin2_t >= 1.0:
        return 0.0
    cos_t = math.sqrt(1.0 - sin2_t)
    rs = (cos_i - eta * cos_t) / (cos_i + eta * cos_t)
    rp = (eta * cos_i - cos_t) / (eta * cos_i + cos_t)
    return 1.0 - 0.5 * (rs * rs + rp * rp)


def dipole_total_reflectance(sigma_a, sigma_s_prime, eta: float) -> np.ndarray:
    """∫ Rd 2πr dr of the dipole (JMLH 2001): depends on the reduced albedo and η only."""
    sa, ss = np.asarray(sigma_a, float), np.asarray(sigma_s_prime, float)
    alpha_p = ss / (sa + ss)
    fdr = -1.440 / eta**2 + 0.710 / eta + 0.668 + 0.0636 * eta
    a = (1.0 + fdr) / (1.0 - fdr)
    root = np.sqrt(3.0 * (1.0 - alpha_p))
    return 0.5 * alpha_p * (1.0 + np.exp(-4.0 / 3.0 * a * root)) * np.exp(-root)


def plane_radiance(illuminance: float, tilt_deg: float, sigma_a, sigma_s_prime, eta: float) -> list[float]:
    """Radiance along the normal of an infinite SSS plane under a distant light."""
    cos_i = math.cos(math.radians(tilt_deg))
    e = illuminance * cos_i * fresnel_transmittance(eta, cos_i)
    m = e * dipole_total_reflectance(sigma_a, sigma_s_prime, eta)
    return [float(v) for v in fresnel_transmittance(eta, 1.0) / math.pi * m]


# ------------------------------------------------------------------ stage pieces


def new_stage(path: Path, doc: str) -> Usd.Stage:
    if path.exists():
        path.unlink()
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageMetersPerUnit(stage, METERS_PER_UNIT)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    stage.SetStartTimeCode(FRAME)
    stage.SetEndTimeCode(FRAME)
    stage.SetTimeCodesPerSecond(24)
    stage.GetRootLayer().documentation = doc
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    return stage


def grid(stage: Usd.Stage, path: str, size: float, n: int, *, z: float = 0.0, center=(0.0, 0.0)) -> UsdGeom.Mesh:
    """A square n×n grid of quads in the plane z, facing +Z (counter-clockwise seen from above)."""
    u = np.linspace(-0.5 * size, 0.5 * size, n + 1)
    xx, yy = np.meshgrid(u + center[0], u + center[1], indexing="xy")
    pts = np.stack([xx, yy, np.full_like(xx, z)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="xy")
    a = (j * (n + 1) + i).ravel()
    quads = np.stack([a, a + 1, a + n + 2, a + n + 1], -1)
    return mesh(stage, path, pts, [4] * len(quads), quads.ravel())


def mesh(stage: Usd.Stage, path: str, pts, counts, indices) -> UsdGeom.Mesh:
    m = UsdGeom.Mesh.Define(stage, path)
    pts = np.asarray(pts, dtype=np.float64)
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
    m.CreateFaceVertexCountsAttr(Vt.IntArray([int(c) for c in counts]))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for i in indices]))
    m.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, pts.min(0))), Gf.Vec3f(*map(float, pts.max(0)))]))
    m.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    return m


def uv_sphere(stage: Usd.Stage, path: str, radius: float, center, n_lat: int = 32, n_lon: int = 64) -> UsdGeom.Mesh:
    """A polygonal UV sphere, outward faces counter-clockwise, smooth vertex normals."""
    th = np.linspace(0.0, math.pi, n_lat + 1)[1:-1]
    ph = np.linspace(0.0, 2 * math.pi, n_lon, endpoint=False)
    tt, pp = np.meshgrid(th, ph, indexing="ij")
    ring = np.stack([np.sin(tt) * np.cos(pp), np.sin(tt) * np.sin(pp), np.cos(tt)], -1).reshape(-1, 3)
    unit = np.vstack([[0, 0, 1], ring, [0, 0, -1]])
    south = len(unit) - 1
    counts, idx = [], []

    def r(i: int, j: int) -> int:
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
    m = mesh(stage, path, unit * radius + np.asarray(center, float), counts, idx)
    m.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(unit.astype(np.float32)))
    m.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    return m


def box(stage: Usd.Stage, path: str, size, center) -> UsdGeom.Mesh:
    s = np.asarray(size, float) * 0.5
    corners = np.array([[x, y, z] for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)], float) * s + np.asarray(center, float)
    quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]]
    return mesh(stage, path, corners, [4] * 6, [i for q in quads for i in q])


def physical_material(stage: Usd.Stage, path: str, sigma_a, sigma_s_prime, eta: float, profile: str = "dipole") -> UsdShade.Material:
    """pointsss's explicit coefficients (per mm) on the Material prim."""
    mat = UsdShade.Material.Define(stage, path)
    prim = mat.GetPrim()
    prim.CreateAttribute("pointsss:sigma_a", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*sigma_a))
    prim.CreateAttribute("pointsss:sigma_s_prime", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*sigma_s_prime))
    prim.CreateAttribute("pointsss:eta", Sdf.ValueTypeNames.Float).Set(float(eta))
    prim.CreateAttribute("pointsss:profile", Sdf.ValueTypeNames.Token).Set(profile)
    return mat


def shader_material(stage: Usd.Stage, path: str, form: str, color, radius, scale: float, ior: float = 1.4) -> UsdShade.Material:
    """A MaterialX standard_surface, an OpenPBR surface or a PxrSurface with subsurface on."""
    mat = UsdShade.Material.Define(stage, path)
    sh = UsdShade.Shader.Define(stage, path + "/Surface")
    c3, f1 = Sdf.ValueTypeNames.Color3f, Sdf.ValueTypeNames.Float
    if form == "standard_surface":
        sh.CreateIdAttr("ND_standard_surface_surfaceshader")
        sh.CreateInput("subsurface", f1).Set(1.0)
        sh.CreateInput("subsurface_color", c3).Set(Gf.Vec3f(*color))
        sh.CreateInput("subsurface_radius", c3).Set(Gf.Vec3f(*radius))
        sh.CreateInput("subsurface_scale", f1).Set(float(scale))
        sh.CreateInput("specular_IOR", f1).Set(float(ior))
        mat.CreateSurfaceOutput("mtlx").ConnectToSource(sh.CreateOutput("out", Sdf.ValueTypeNames.Token))
    elif form == "openpbr":
        sh.CreateIdAttr("ND_open_pbr_surface_surfaceshader")
        sh.CreateInput("subsurface_weight", f1).Set(1.0)
        sh.CreateInput("subsurface_color", c3).Set(Gf.Vec3f(*color))
        sh.CreateInput("subsurface_radius", f1).Set(float(scale))
        sh.CreateInput("subsurface_radius_scale", c3).Set(Gf.Vec3f(*radius))
        sh.CreateInput("specular_ior", f1).Set(float(ior))
        mat.CreateSurfaceOutput("mtlx").ConnectToSource(sh.CreateOutput("out", Sdf.ValueTypeNames.Token))
    elif form == "pxr":  # subsurfaceDmfp is in mm
        sh.CreateIdAttr("PxrSurface")
        sh.CreateInput("subsurfaceGain", f1).Set(1.0)
        sh.CreateInput("subsurfaceColor", c3).Set(Gf.Vec3f(*color))
        sh.CreateInput("subsurfaceDmfp", f1).Set(float(scale))
        sh.CreateInput("subsurfaceDmfpColor", c3).Set(Gf.Vec3f(*radius))
        mat.CreateSurfaceOutput("ri").ConnectToSource(sh.CreateOutput("out", Sdf.ValueTypeNames.Token))
    elif form == "plain":  # not subsurface: an occluder
        sh.CreateIdAttr("ND_standard_surface_surfaceshader")
        sh.CreateInput("base_color", c3).Set(Gf.Vec3f(*color))
        sh.CreateInput("subsurface", f1).Set(0.0)
        mat.CreateSurfaceOutput("mtlx").ConnectToSource(sh.CreateOutput("out", Sdf.ValueTypeNames.Token))
    else:
        raise ValueError(form)
    return mat


def bind(prim_schema, material: UsdShade.Material) -> None:
    UsdShade.MaterialBindingAPI.Apply(prim_schema.GetPrim()).Bind(material)


def set_group(prim_schema, group: str) -> None:
    UsdGeom.PrimvarsAPI(prim_schema.GetPrim()).CreatePrimvar(
        "pointsss:group", Sdf.ValueTypeNames.String, UsdGeom.Tokens.constant).Set(group)


def sun(stage: Usd.Stage, path: str, *, rotate_y_deg: float = 0.0, rotate_x_deg: float = 0.0,
        illuminance: float = SUN_ILLUMINANCE) -> UsdLux.DistantLight:
    """A hard distant light (angle 0) emitting along its local −Z, turned by the given rotations."""
    light = UsdLux.DistantLight.Define(stage, path)
    light.CreateIntensityAttr(float(illuminance))
    light.CreateAngleAttr(0.0)
    if rotate_y_deg:
        light.AddRotateYOp().Set(float(rotate_y_deg))
    if rotate_x_deg:
        light.AddRotateXOp().Set(float(rotate_x_deg))
    return light


def camera(stage: Usd.Stage, path: str, *, position, orthographic_width: float | None = None,
           focal_length: float = 50.0, look_at=None) -> UsdGeom.Camera:
    """A camera at ``position`` looking down −Z (or at ``look_at``); orthographic when a width (scene units) is given.

    Apertures are in tenths of a scene unit (UsdGeomCamera)."""
    cam = UsdGeom.Camera.Define(stage, path)
    aspect = RESOLUTION[1] / RESOLUTION[0]
    if orthographic_width is not None:
        cam.CreateProjectionAttr(UsdGeom.Tokens.orthographic)
        cam.CreateHorizontalApertureAttr(float(orthographic_width * 10.0))
        cam.CreateVerticalApertureAttr(float(orthographic_width * 10.0 * aspect))
    else:
        cam.CreateProjectionAttr(UsdGeom.Tokens.perspective)
        cam.CreateFocalLengthAttr(float(focal_length))
        cam.CreateHorizontalApertureAttr(36.0)
        cam.CreateVerticalApertureAttr(36.0 * aspect)
    cam.CreateClippingRangeAttr(Gf.Vec2f(0.1, 1000.0))
    if look_at is None:
        cam.AddTranslateOp().Set(Gf.Vec3d(*map(float, position)))
    else:
        eye, target = Gf.Vec3d(*map(float, position)), Gf.Vec3d(*map(float, look_at))
        view = Gf.Matrix4d().SetLookAt(eye, target, Gf.Vec3d(0, 0, 1))
        cam.AddTransformOp().Set(view.GetInverse())
    return cam


def render_settings(stage: Usd.Stage, camera_path: str) -> None:
    settings = UsdRender.Settings.Define(stage, "/Render/Settings")
    settings.CreateCameraRel().SetTargets([Sdf.Path(camera_path)])
    settings.CreateResolutionAttr(Gf.Vec2i(*RESOLUTION))
    settings.CreatePixelAspectRatioAttr(1.0)
    stage.SetMetadata("renderSettingsPrimPath", "/Render/Settings")


def set_closed_form(stage: Usd.Stage, radiance, window, description: str) -> None:
    data = dict(stage.GetRootLayer().customLayerData)
    data["pointsss:closed_form"] = {
        "radiance": Vt.DoubleArray([float(v) for v in radiance]),
        "window": Vt.IntArray([int(v) for v in window]),
        "description": description,
    }
    stage.GetRootLayer().customLayerData = data


# ------------------------------------------------------------------ the examples

PLANE_SIZE = 40.0  # cm: far larger than the view plus the profile's radius (under 6 cm for skin1)


def lit_plane(out: Path) -> Path:
    path = out / "lit_plane.usda"
    radiance = plane_radiance(SUN_ILLUMINANCE, SUN_TILT_DEG, SKIN1["sigma_a"], SKIN1["sigma_s_prime"], SKIN_ETA)
    stage = new_stage(path, "pointsss example: a 40 cm skin1 plane under a distant light (illuminance 1, 30 degrees off "
                            "the normal), seen along the normal by an orthographic camera 6 cm wide. Closed form: "
                            "L = F_t(eta,1)/pi * Rd_total * cos(30) * F_t(eta, cos 30) * 1, per channel; see "
                            "customLayerData pointsss:closed_form.")
    mat = physical_material(stage, "/World/Looks/Skin1", SKIN1["sigma_a"], SKIN1["sigma_s_prime"], SKIN_ETA)
    bind(grid(stage, "/World/Plane", PLANE_SIZE, 8), mat)
    sun(stage, "/World/Sun", rotate_y_deg=SUN_TILT_DEG)
    camera(stage, "/World/Camera", position=(0.0, 0.0, 20.0), orthographic_width=6.0)
    render_settings(stage, "/World/Camera")
    w, h = RESOLUTION
    set_closed_form(stage, radiance, [w // 4, h // 4, 3 * w // 4, 3 * h // 4],
                    "infinite skin1 plane (dipole, eta 1.3) under a distant light at 30 degrees, seen along the normal")
    stage.GetRootLayer().Save()
    return path


def shadow_edge(out: Path) -> Path:
    """The plane, sun straight down, a non-SSS occluder above the camera shadowing x < 0."""
    path = out / "shadow_edge.usda"
    stage = new_stage(path, "pointsss example: a skin1 plane under a sun straight down, shadowed for x < 0 by an "
                            "occluder above the camera (which the camera does not see). The exitance crosses from 0 to "
                            "E * Rd_total over a few mean free paths of the edge x = 0; far on the lit side it is the "
                            "lit plane's closed form (customLayerData pointsss:closed_form).")
    mat = physical_material(stage, "/World/Looks/Skin1", SKIN1["sigma_a"], SKIN1["sigma_s_prime"], SKIN_ETA)
    bind(grid(stage, "/World/Plane", PLANE_SIZE, 8), mat)
    blocker = shader_material(stage, "/World/Looks/Blocker", "plain", (0.2, 0.2, 0.2), (1, 1, 1), 1.0)
    occ = grid(stage, "/World/Occluder", PLANE_SIZE, 2, z=40.0, center=(-PLANE_SIZE / 2, 0.0))
    bind(occ, blocker)
    sun(stage, "/World/Sun")
    camera(stage, "/World/Camera", position=(0.0, 0.0, 20.0), orthographic_width=16.0)
    render_settings(stage, "/World/Camera")
    w, h = RESOLUTION
    # Lit side, 6.5 to 8 cm from the edge: skin1's red profile has lost all but ~1e-6 of its energy there.
    radiance = plane_radiance(SUN_ILLUMINANCE, 0.0, SKIN1["sigma_a"], SKIN1["sigma_s_prime"], SKIN_ETA)
    set_closed_form(stage, radiance, [w - w * 3 // 32, h // 4, w, 3 * h // 4],
                    "lit side, 6.5-8 cm from the shadow edge: the infinite lit plane's radiance (sun at normal incidence)")
    stage.GetRootLayer().Save()
    return path


def sphere(out: Path) -> Path:
    path = out / "sphere.usda"
    stage = new_stage(path, "pointsss example: a 4 cm skin1 sphere lit from one side (+x) by a distant light, seen from "
                            "the front so that the terminator and the light bleeding past it cross the frame.")
    mat = physical_material(stage, "/World/Looks/Skin1", SKIN1["sigma_a"], SKIN1["sigma_s_prime"], SKIN_ETA)
    bind(uv_sphere(stage, "/World/Sphere", 4.0, (0.0, 0.0, 0.0)), mat)
    sun(stage, "/World/Sun", rotate_y_deg=90.0)  # emits along -x: lights the +x side
    camera(stage, "/World/Camera", position=(0.0, -20.0, 0.0), look_at=(0.0, 0.0, 0.0), focal_length=50.0)
    render_settings(stage, "/World/Camera")
    stage.GetRootLayer().Save()
    return path


def multi_group(out: Path) -> Path:
    path = out / "multi_group.usda"
    stage = new_stage(path, "pointsss example: several SSS groups. Two touching boxes share pointsss:group 'skin' "
                            "(standard_surface) and scatter into each other; a sphere (PxrSurface) and the floor (OpenPBR) "
                            "are each their own group, so no light crosses between them.")
    skin = shader_material(stage, "/World/Looks/Skin", "standard_surface", (0.85, 0.55, 0.4), (0.4, 0.2, 0.1), 1.0)
    jade = shader_material(stage, "/World/Looks/Jade", "pxr", (0.45, 0.8, 0.55), (1.0, 0.8, 0.6), 3.0)
    wax = shader_material(stage, "/World/Looks/Wax", "openpbr", (0.9, 0.85, 0.7), (1.0, 0.7, 0.5), 0.3)
    floor = grid(stage, "/World/Floor", 30.0, 6)
    bind(floor, wax)
    for name, cx in (("BoxA", -4.0), ("BoxB", -1.0)):
        b = box(stage, f"/World/{name}", (3.0, 3.0, 3.0), (cx, 0.0, 1.5))
        bind(b, skin)
        set_group(b, "skin")
    ball = uv_sphere(stage, "/World/Ball", 2.0, (4.0, 0.0, 2.0), n_lat=24, n_lon=48)
    bind(ball, jade)
    sun(stage, "/World/Sun", rotate_y_deg=35.0, rotate_x_deg=-20.0)
    camera(stage, "/World/Camera", position=(0.0, -22.0, 12.0), look_at=(0.0, 0.0, 1.5), focal_length=45.0)
    render_settings(stage, "/World/Camera")
    stage.GetRootLayer().Save()
    return path


EXAMPLES = {"lit_plane": lit_plane, "shadow_edge": shadow_edge, "sphere": sphere, "multi_group": multi_group}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent), help="folder to write the .usda files into")
    parser.add_argument("names", nargs="*", choices=[[], *EXAMPLES], help="which examples (default: all)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in args.names or EXAMPLES:
        print(EXAMPLES[name](out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
