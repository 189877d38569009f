"""LightRig.from_stage: UsdLux lights read from procedural stages, at a time code, with units."""

import math

import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom, UsdLux

from pointsss.lighting import LightRig, fresnel_transmittance as Ft
from pointsss.lighting import fresnel_transmittance_hemispherical as Fhemi

UP = np.array([[0.0, 0.0, 1.0]])
ORIGIN = np.zeros((1, 3))


def stage(mpu=1.0):
    s = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageMetersPerUnit(s, mpu)
    UsdGeom.SetStageUpAxis(s, UsdGeom.Tokens.z)
    return s


def test_distant_light_rotation_exposure_color_and_time():
    s = stage()
    world = UsdGeom.Xform.Define(s, "/World")
    sun = UsdLux.DistantLight.Define(s, "/World/sun")
    sun.CreateIntensityAttr(1000.0)
    sun.CreateExposureAttr(1.0)
    sun.CreateColorAttr(Gf.Vec3f(1.0, 0.5, 0.25))
    sun.CreateAngleAttr(0.0)
    rot = UsdGeom.Xformable(sun).AddRotateXOp()
    rot.Set(0.0, 1.0)
    rot.Set(60.0, 2.0)
    for time, tilt in ((1.0, 0.0), (2.0, 60.0), (1.5, 30.0)):
        rig = LightRig.from_stage(s, time)
        c = math.cos(math.radians(tilt))
        expect = 2000.0 * np.array([1.0, 0.5, 0.25]) * c * Ft(1.4, c)
        np.testing.assert_allclose(rig.irradiance(ORIGIN, UP, 1.4)[0], expect, rtol=1e-5)
    # the parent transform is applied too (XformCache)
    world.AddRotateYOp().Set(90.0)
    rig = LightRig.from_stage(s, 1.0)
    assert rig.irradiance(ORIGIN, UP, 1.0)[0, 0] == pytest.approx(0.0, abs=1e-3)


def test_sphere_light_radius_scale_treat_as_point_and_normalize():
    s = stage()
    sph = UsdLux.SphereLight.Define(s, "/L")
    sph.CreateIntensityAttr(10.0)
    sph.CreateRadiusAttr(0.5)
    xf = UsdGeom.Xformable(sph)
    xf.AddTranslateOp().Set(Gf.Vec3d(0, 0, 5))
    xf.AddScaleOp().Set(Gf.Vec3f(2, 2, 2))  # world radius 1
    rig = LightRig.from_stage(s, Usd.TimeCode.Default())
    light = rig.lights[0]
    assert light.kind == "sphere" and light.radius == 0.5
    e = rig.irradiance(ORIGIN, UP, 1.0, samples=64)[0, 0]
    assert e == pytest.approx(math.pi * 10.0 * (1 / 5) ** 2, rel=3e-3)
    sph.CreateTreatAsPointAttr(True)
    e_pt = LightRig.from_stage(s).irradiance(ORIGIN, UP, 1.0)[0, 0]
    assert e_pt == pytest.approx(10.0 * math.pi * 1.0 / 25.0, rel=1e-6)
    sph.CreateTreatAsPointAttr(False)
    sph.CreateNormalizeAttr(True)
    e_n = LightRig.from_stage(s).irradiance(ORIGIN, UP, 1.0, samples=64)[0, 0]
    assert e_n == pytest.approx(e / (4 * math.pi * 1.0), rel=1e-5)


def test_normalized_rect_light_is_unit_independent():
    """The same 1 m × 0.5 m normalised light 3 m away, authored in metres and in centimetres."""
    results = []
    for mpu, k in ((1.0, 1.0), (0.01, 100.0)):
        s = stage(mpu)
        rect = UsdLux.RectLight.Define(s, "/rect")
        rect.CreateWidthAttr(1.0 * k)
        rect.CreateHeightAttr(0.5 * k)
        rect.CreateIntensityAttr(50.0)
        rect.CreateNormalizeAttr(True)
        UsdGeom.Xformable(rect).AddTranslateOp().Set(Gf.Vec3d(0.3 * k, 0, 3 * k))
        rig = LightRig.from_stage(s)
        assert rig.meters_per_unit == pytest.approx(mpu)
        results.append(rig.irradiance(ORIGIN, UP, 1.3)[0, 0])
    assert results[1] == pytest.approx(results[0], rel=1e-5)
    # unnormalised, radiance is radiance: E depends only on the solid angle, also unit-free
    assert results[0] > 0


def test_rect_scale_enters_normalize_area():
    s = stage()
    rect = UsdLux.RectLight.Define(s, "/rect")
    rect.CreateNormalizeAttr(True)
    xf = UsdGeom.Xformable(rect)
    xf.AddTranslateOp().Set(Gf.Vec3d(0, 0, 50))
    scale = xf.AddScaleOp()
    scale.Set(Gf.Vec3f(1, 1, 1))
    e1 = LightRig.from_stage(s).irradiance(ORIGIN, UP, 1.0)[0, 0]
    scale.Set(Gf.Vec3f(2, 3, 1))
    e6 = LightRig.from_stage(s).irradiance(ORIGIN, UP, 1.0)[0, 0]
    assert e6 == pytest.approx(e1, rel=2e-3)  # 6× the area, the same power far away
    rect.CreateNormalizeAttr(False)
    assert LightRig.from_stage(s).irradiance(ORIGIN, UP, 1.0)[0, 0] == pytest.approx(6 * e1, rel=2e-3)


def test_disk_light_facing_down_and_away():
    s = stage()
    disk = UsdLux.DiskLight.Define(s, "/disk")
    disk.CreateRadiusAttr(0.2)
    disk.CreateIntensityAttr(4.0)
    UsdGeom.Xformable(disk).AddTranslateOp().Set(Gf.Vec3d(0, 0, 2))
    e = LightRig.from_stage(s).irradiance(ORIGIN, UP, 1.0)[0, 0]
    # on-axis closed form for a disk: E = π L r² / (r² + d²)
    assert e == pytest.approx(math.pi * 4.0 * 0.04 / (0.04 + 4.0), rel=1e-3)
    UsdGeom.Xformable(disk).AddRotateXOp().Set(180.0)  # now shines up, away from the receiver
    assert LightRig.from_stage(s).irradiance(ORIGIN, UP, 1.0)[0, 0] == 0.0


def test_dome_texture_warning_color_temperature_and_skips():
    s = stage()
    dome = UsdLux.DomeLight.Define(s, "/dome")
    dome.CreateIntensityAttr(2.0)
    dome.CreateEnableColorTemperatureAttr(True)
    dome.CreateColorTemperatureAttr(3200.0)
    UsdLux.CylinderLight.Define(s, "/tube")
    hidden = UsdLux.SphereLight.Define(s, "/hidden")
    UsdGeom.Imageable(hidden).MakeInvisible()
    rig = LightRig.from_stage(s)
    assert [light.kind for light in rig.lights] == ["dome"]
    texts = " | ".join(w["prim"] + ": " + w["warning"] for w in rig.warnings)
    assert "/tube: light type CylinderLight is not supported" in texts
    assert "/hidden: light is invisible" in texts
    blackbody = np.array(UsdLux.BlackbodyTemperatureAsRgb(3200.0))
    np.testing.assert_allclose(rig.irradiance(ORIGIN, UP, 1.4)[0], 2.0 * blackbody * math.pi * Fhemi(1.4), rtol=1e-5)


def test_shadow_enable_off_and_inactive_light():
    from pointsss.lighting import RayScene
    from pointsss.scene.mesh import MeshInstance

    s = stage()
    sun = UsdLux.DistantLight.Define(s, "/sun")
    sun.CreateAngleAttr(0.0)
    sun.CreateIntensityAttr(1.0)
    roof = MeshInstance("/roof", np.array([[-5, -5, 1], [5, -5, 1], [5, 5, 1], [-5, 5, 1.0]]),
                        np.array([[0, 1, 2], [0, 2, 3]], np.int32), np.zeros((2, 3, 3), np.float32))
    scene = RayScene([roof])
    assert LightRig.from_stage(s).irradiance(ORIGIN, UP, 1.0, scene)[0, 0] == 0.0
    UsdLux.ShadowAPI.Apply(sun.GetPrim()).CreateShadowEnableAttr(False)
    assert LightRig.from_stage(s).irradiance(ORIGIN, UP, 1.0, scene)[0, 0] == pytest.approx(1.0)
    sun.GetPrim().SetActive(False)
    assert len(LightRig.from_stage(s)) == 0


def test_shaping_is_reported_as_ignored():
    s = stage()
    spot = UsdLux.SphereLight.Define(s, "/spot")
    UsdLux.ShapingAPI.Apply(spot.GetPrim()).CreateShapingConeAngleAttr(20.0)
    rig = LightRig.from_stage(s)
    assert len(rig) == 1 and any("ShapingAPI" in w["warning"] for w in rig.warnings)
