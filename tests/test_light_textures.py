"""Textured DomeLight and RectLight, light and shadow linking: against numerical references and closed forms."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, UsdGeom, UsdLux
from scipy import stats as sps

from pointsss.errors import InputError, NotFoundError, StageError
from pointsss.lighting import Light, LightRig, RayScene, fresnel_transmittance
from pointsss.lighting.envmap import Distribution2D, LatLongMap, RectTexture
from pointsss.scene.mesh import MeshInstance

from scenes import add_dome_light, add_rect_light, make_stage

#: Estimates are means over this many points, each with its own rotation of the sample set: the
#: error bound is Z_BOUND standard errors of that mean.
POINTS = 3000
Z_BOUND = 5.0


def write_exr(path: Path, rgb: np.ndarray) -> str:
    import OpenImageIO as oiio

    rgb = np.ascontiguousarray(rgb, dtype=np.float32)
    spec = oiio.ImageSpec(rgb.shape[1], rgb.shape[0], rgb.shape[2], oiio.FLOAT)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec)
    assert out.write_image(rgb)
    out.close()
    return str(path)


def sky_map(h: int = 16, w: int = 32, seed: int = 3) -> np.ndarray:
    """A map with a smooth sky, a ground and a small bright sun: the case importance sampling is for."""
    rng = np.random.default_rng(seed)
    rgb = (0.2 + rng.random((h, w, 3)) ** 3).astype(np.float32)
    rgb[h // 2:] *= 0.1  # ground
    rgb[3, 9] = [400.0, 350.0, 300.0]  # the sun
    return rgb


def brute_force_dome(rgb: np.ndarray, rotation: np.ndarray, normal: np.ndarray, eta: float, sub: int = 16):
    """∫ L(ω) F_t(η, cos) cos⁺ dω of a nearest-texel lat-long map: midpoint rule, sub² points per texel."""
    h, w = rgb.shape[:2]
    t = (np.arange(h * sub) + 0.5) / (h * sub)
    s = (np.arange(w * sub) + 0.5) / (w * sub)
    lat, lon = np.meshgrid(math.pi / 2 - math.pi * t, math.pi - 2 * math.pi * s, indexing="ij")
    d = np.stack([np.sin(lon) * np.cos(lat), np.sin(lat), np.cos(lon) * np.cos(lat)], axis=-1) @ rotation
    d_omega = cell_solid_angles(h * sub, w * sub)
    rad = rgb[np.arange(h * sub) // sub][:, np.arange(w * sub) // sub].astype(np.float64)
    c = d @ normal
    weight = np.clip(c, 0, None) * fresnel_transmittance(np.full(c.shape, eta), c) * d_omega
    return np.einsum("ij,ijk->k", weight, rad)


def cell_solid_angles(h: int, w: int) -> np.ndarray:
    """The exact solid angle of each cell of an (h, w) lat-long grid."""
    sin_edges = np.sin(math.pi / 2 - math.pi * np.arange(h + 1) / h)
    return np.repeat(((2 * math.pi / w) * (sin_edges[:-1] - sin_edges[1:]))[:, None], w, axis=1)


def mean_and_error(e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    e = np.asarray(e, np.float64)
    return e.mean(axis=0), e.std(axis=0, ddof=1) / math.sqrt(len(e))


def scattered_points(n: int = POINTS, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-50, 50, (n, 3))


def rot_x(deg: float) -> np.ndarray:
    """Row-vector rotation about X (d_world = d_local @ R): +Y goes to +Z at 90°."""
    a = math.radians(deg)
    return np.array([[1, 0, 0], [0, math.cos(a), math.sin(a)], [0, -math.sin(a), math.cos(a)]])


def matrix4(m3: np.ndarray, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = m3
    m[3, :3] = t
    return m


# -- the sampler ---------------------------------------------------------------------------------


def test_pdf_integrates_to_one_over_the_sphere():
    env = LatLongMap(sky_map(), np.eye(3))
    # midpoint rule over the sphere, 8x8 points per texel (exact for a pdf constant over each texel)
    h, w = 16 * 8, 32 * 8
    t, s = (np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w
    lat, lon = np.meshgrid(math.pi / 2 - math.pi * t, math.pi - 2 * math.pi * s, indexing="ij")
    d = np.stack([np.sin(lon) * np.cos(lat), np.sin(lat), np.cos(lon) * np.cos(lat)], axis=-1)
    d_omega = cell_solid_angles(h, w)
    assert float((env.pdf(d) * d_omega).sum()) == pytest.approx(1.0, abs=1e-9)
    assert float(env.dist.prob.sum()) == pytest.approx(1.0, abs=1e-12)
    # a turned dome carries its density with it (a rotation keeps solid angle)
    turned = LatLongMap(sky_map(), rot_x(30))
    np.testing.assert_allclose(turned.pdf(d @ rot_x(30)), env.pdf(d), rtol=1e-6)


def test_sample_pdf_matches_pdf_lookup_and_samples_lie_in_their_texel():
    env = LatLongMap(sky_map(), rot_x(-40))
    u = np.random.default_rng(5).random((20000, 2))
    d, pdf, rad = env.sample(u)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(env.pdf(d), pdf, rtol=1e-9)
    np.testing.assert_array_equal(env.radiance(d), rad)


def test_sample_histogram_matches_the_map_chi_square():
    rgb = sky_map(8, 16, seed=11)
    rgb[2, 5] = 30.0
    env = LatLongMap(rgb, np.eye(3))
    n = 200_000
    u = np.random.default_rng(7).random((n, 2))
    d, _, _ = env.sample(u)
    row, col = env.texels(d)
    observed = np.bincount(row * 16 + col, minlength=8 * 16).astype(np.float64)
    expected = n * env.dist.prob.ravel()
    # texels weigh luminance times solid angle (the sin θ weight)
    lum = rgb.astype(np.float64) @ np.array([0.2126, 0.7152, 0.0722])
    weight = lum * env.row_solid_angle[:, None]
    np.testing.assert_allclose(env.dist.prob, weight / weight.sum())
    keep = expected >= 5
    chi2 = float((((observed - expected) ** 2)[keep] / expected[keep]).sum())
    p = sps.chi2.sf(chi2, int(keep.sum()) - 1)
    assert p > 1e-3, f"chi-square {chi2:.1f} on {keep.sum() - 1} degrees of freedom, p = {p:.2e}"


def test_distribution_skips_zero_cells_and_keeps_stratification():
    w = np.array([[0.0, 1.0, 0.0, 3.0], [0.0, 0.0, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0]])
    dist = Distribution2D(w)
    u = np.random.default_rng(1).random((10000, 2))
    row, col, fv, fu = dist.sample(u)
    assert set(zip(row.tolist(), col.tolist())) == {(0, 1), (0, 3), (2, 0)}
    assert ((fv >= 0) & (fv < 1) & (fu >= 0) & (fu < 1)).all()
    counts = {k: int(((row == k[0]) & (col == k[1])).sum()) for k in [(0, 1), (0, 3), (2, 0)]}
    assert counts[(0, 3)] / 10000 == pytest.approx(0.5, abs=0.02)
    with pytest.raises(ValueError):
        Distribution2D(np.zeros((2, 2)))


# -- dome irradiance against a numerical integral of the same map ----------------------------------


@pytest.mark.parametrize("normal, eta, rotation", [
    ((0.0, 1.0, 0.0), 1.0, 0.0),  # a plane facing the dome's pole
    ((0.3, 0.8, -0.5), 1.4, 0.0),  # a tilted normal, with Fresnel
    ((0.0, 0.0, 1.0), 1.3, 90.0),  # the dome turned: its pole along +Z
])
def test_textured_dome_matches_brute_force(normal, eta, rotation):
    rgb = sky_map()
    n = np.asarray(normal) / np.linalg.norm(normal)
    rig = LightRig([Light("dome", [2.0, 1.0, 0.5], matrix=matrix4(rot_x(rotation)),
                          texture=LatLongMap(rgb, rot_x(rotation)))])
    samples = 32
    e = rig.irradiance(scattered_points(), np.tile(n, (POINTS, 1)), eta, samples=samples)
    mean, err = mean_and_error(e)
    ref = np.array([2.0, 1.0, 0.5]) * brute_force_dome(rgb, rot_x(rotation), n, eta)
    assert np.all(np.abs(mean - ref) <= Z_BOUND * err + 2e-3 * ref), (mean, ref, err)
    # importance sampling earns its keep: the relative error of one point's estimate stays small
    assert float((err * math.sqrt(POINTS) / ref).max()) < 0.5


def test_constant_texture_dome_equals_the_untextured_dome():
    flat = np.full((8, 16, 3), 0.75, np.float32)
    n = np.tile([0.2, 0.9, 0.1] / np.linalg.norm([0.2, 0.9, 0.1]), (POINTS, 1))
    pts = scattered_points()
    textured = LightRig([Light("dome", 2.0, texture=LatLongMap(flat, np.eye(3)))]).irradiance(pts, n, 1.4, samples=16)
    plain = LightRig([Light("dome", 1.5)]).irradiance(pts, n, 1.4, samples=16)
    mean, err = mean_and_error(textured)
    assert np.all(np.abs(mean - plain.mean(axis=0)) <= Z_BOUND * err + 1e-6)
    assert float(err.max()) < 2e-3 * float(plain.mean())


def test_textured_dome_is_deterministic_per_point_and_shadowed_by_geometry():
    rig = LightRig([Light("dome", 1.0, texture=LatLongMap(sky_map(), np.eye(3)))])
    p = scattered_points(64)
    up = np.tile([0.0, 1.0, 0.0], (64, 1))
    a = rig.irradiance(p, up, 1.0, samples=8)
    b = rig.irradiance(p[::-1], up, 1.0, samples=8)[::-1]
    np.testing.assert_array_equal(a, b)
    # a roof over the origin blocks the upper hemisphere: only the ground half of the map is left
    roof = MeshInstance("/roof", np.array([[-1e3, 1, -1e3], [1e3, 1, -1e3], [1e3, 1, 1e3], [-1e3, 1, 1e3]], np.float64),
                        np.array([[0, 2, 1], [0, 3, 2]], np.int32), np.zeros((2, 3, 3), np.float32))
    e = rig.irradiance(np.zeros((1, 3)), np.array([[0.0, 1.0, 0.0]]), 1.0, RayScene([roof]), samples=64)
    assert float(e.max()) < 1e-2 * float(a.mean())


def test_dome_map_orientation_follows_the_openexr_convention():
    # one bright texel at the image centre looks along local +Z, one a quarter of the way along +X
    for col, axis in ((16, [0, 0, 1.0]), (8, [1.0, 0, 0]), (24, [-1.0, 0, 0]), (0, [0, 0, -1.0])):
        rgb = np.zeros((16, 32, 3), np.float32)
        rgb[7:9, col] = 100.0
        rgb[7:9, col - 1] = 100.0
        rig = LightRig([Light("dome", 1.0, texture=LatLongMap(rgb, np.eye(3)))])
        towards = rig.irradiance(np.zeros((1, 3)), np.array([axis]), 1.0, samples=16)[0, 0]
        away = rig.irradiance(np.zeros((1, 3)), -np.array([axis]), 1.0, samples=16)[0, 0]
        assert towards > 0 and away == 0.0, (col, axis)


# -- USD: DomeLight texture:file --------------------------------------------------------------------


def dome_stage(tmp_path: Path, rgb: np.ndarray | None = None, fmt: str | None = None, name: str = "sky.exr"):
    stage = make_stage(tmp_path / "shot.usda", up_axis="Y")
    dome = add_dome_light(stage, intensity=3.0, exposure=1.0, color=(1.0, 0.5, 0.25))
    if rgb is not None:
        write_exr(tmp_path / name, rgb)
    dome.CreateTextureFileAttr(Sdf.AssetPath(f"./{name}"))
    if fmt is not None:
        dome.CreateTextureFormatAttr(fmt)
    dome.AddRotateXOp().Set(90.0)
    stage.GetRootLayer().Save()
    return stage


def test_usd_dome_texture_with_transform_and_emission(tmp_path):
    rgb = sky_map()
    stage = dome_stage(tmp_path, rgb, fmt="latlong")
    rig = LightRig.from_stage(stage)
    (light,) = rig.lights
    assert light.texture.width == 32 and light.texture.height == 16
    n = np.array([0.0, 0.0, 1.0])
    e = rig.irradiance(scattered_points(), np.tile(n, (POINTS, 1)), 1.0, samples=32)
    mean, err = mean_and_error(e)
    # rotateX 90 (USD column convention) takes the dome's +Y pole to +Z
    ref = 3.0 * 2.0 * np.array([1.0, 0.5, 0.25]) * brute_force_dome(rgb, rot_x(90), n, 1.0)
    assert np.all(np.abs(mean - ref) <= Z_BOUND * err + 2e-3 * ref), (mean, ref)
    (rec,) = rig.understood
    assert rec["read"]["inputs:texture:file"] == "./sky.exr" and rec["read"]["inputs:texture:format"] == "latlong"


def test_usd_dome_automatic_format_reads_a_two_to_one_map(tmp_path):
    rig = LightRig.from_stage(dome_stage(tmp_path, sky_map()))
    assert rig.lights[0].texture is not None


def test_missing_texture_names_the_light_and_attribute(tmp_path):
    with pytest.raises(NotFoundError, match=r"light /World/Dome: inputs:texture:file = @\./sky\.exr@ does not resolve"):
        LightRig.from_stage(dome_stage(tmp_path, None))


@pytest.mark.parametrize("fmt", ["mirroredBall", "angular", "cubeMapVerticalCross"])
def test_non_latlong_formats_are_refused(tmp_path, fmt):
    with pytest.raises(StageError, match=rf"light /World/Dome: inputs:texture:format = '{fmt}' is not supported"):
        LightRig.from_stage(dome_stage(tmp_path, sky_map(), fmt=fmt))


def test_a_map_that_is_not_two_to_one_is_refused(tmp_path):
    with pytest.raises(StageError, match=r"light /World/Dome: .* is 16x16, not a 2:1 lat-long map"):
        LightRig.from_stage(dome_stage(tmp_path, np.ones((16, 16, 3), np.float32)))


@pytest.mark.parametrize("value, word", [(np.nan, "NaN or infinite"), (np.inf, "NaN or infinite"),
                                         (-0.5, "negative")])
def test_texels_that_are_not_finite_or_negative_are_refused(tmp_path, value, word):
    rgb = sky_map()
    rgb[4, 7, 1] = value
    name = f"bad{word[:3]}{value}.exr"
    with pytest.raises(StageError, match=rf"light /World/Dome: inputs:texture:file .*: 1 texels are {word} "
                                         r"\(first at pixel x=7, y=4"):
        LightRig.from_stage(dome_stage(tmp_path, rgb, name=name))


# -- RectLight texture:file -------------------------------------------------------------------------


def test_half_black_rect_texture_equals_the_lit_half_rectangle():
    tex = np.zeros((4, 8, 3), np.float32)
    tex[:, :4] = 1.0  # the left half of the image: pixel columns at +X (UsdLux: min coordinates at +X)
    down = np.diag([1.0, -1.0, -1.0])  # a light at z = 2 shining down (-Z local -> -Z world turned to face down)
    textured = Light("rect", 5.0, matrix4(down, (0, 0, 2)), width=2.0, height=1.0, texture=RectTexture(tex))
    # after the flip, local +X is still world +X: the lit half is x in [0, 1]
    half = Light("rect", 5.0, matrix4(down, (0.5, 0, 2)), width=1.0, height=1.0)
    pts = np.random.default_rng(2).uniform(-1.5, 1.5, (POINTS, 3)) * [1, 1, 0]
    up = np.tile([0.0, 0.0, 1.0], (POINTS, 1))
    e_tex = LightRig([textured]).irradiance(pts, up, 1.0, samples=64)
    e_half = LightRig([half]).irradiance(pts, up, 1.0, samples=64)  # exact: Lambert's polygon formula
    diff = (e_tex - e_half)[:, 0].astype(np.float64)
    mean, err = mean_and_error(diff[:, None])
    assert abs(float(mean[0])) <= Z_BOUND * float(err[0])
    np.testing.assert_allclose(e_tex, e_half, rtol=0.05, atol=1e-3 * float(e_half.max()))


def test_uniform_rect_texture_equals_the_untextured_rect_and_normalize_applies():
    tex = np.full((3, 5, 3), 0.5, np.float32)
    m = matrix4(np.diag([1.0, -1.0, -1.0]), (0, 0, 1.5))
    pts = np.random.default_rng(4).uniform(-2, 2, (POINTS, 3)) * [1, 1, 0]
    up = np.tile([0.0, 0.0, 1.0], (POINTS, 1))
    for normalize in (False, True):
        a = LightRig([Light("rect", 4.0, m, width=1.5, height=0.5, normalize=normalize,
                            texture=RectTexture(tex))]).irradiance(pts, up, 1.4, samples=64)
        b = LightRig([Light("rect", 2.0, m, width=1.5, height=0.5, normalize=normalize)]).irradiance(pts, up, 1.4,
                                                                                                     samples=64)
        mean, err = mean_and_error((a - b)[:, :1])
        assert abs(float(mean[0])) <= Z_BOUND * float(err[0]) + 1e-6
        np.testing.assert_allclose(a, b, rtol=0.03, atol=1e-3 * float(b.max()))


def test_usd_rect_texture_orientation(tmp_path):
    stage = make_stage(tmp_path / "shot.usda")
    rect = add_rect_light(stage, position=(0, 0, 1), width=4.0, height=4.0, intensity=2.0)
    tex = np.zeros((2, 2, 3), np.float32)
    tex[0, 0] = 1.0  # pixel (0, 0): the (+X, +Y) corner
    write_exr(tmp_path / "panel.exr", tex)
    rect.CreateTextureFileAttr(Sdf.AssetPath("panel.exr"))
    stage.GetRootLayer().Save()
    rig = LightRig.from_stage(stage)
    assert rig.understood[0]["read"]["inputs:texture:file"] == "panel.exr"
    # the light aims down -Z; see where its local +X, +Y corner lands in the world
    corner = np.array([1.0, 1.0, 0.0, 1.0]) @ rig.lights[0].matrix
    up = np.array([[0.0, 0.0, 1.0]] * 2)
    e = rig.irradiance(np.array([[corner[0], corner[1], 0.0], [-corner[0], -corner[1], 0.0]]), up, 1.0, samples=64)
    assert e[0, 0] > 10 * e[1, 0]


# -- light linking and shadow linking ---------------------------------------------------------------


def quad(path: str, z: float, x0: float, x1: float) -> MeshInstance:
    p = np.array([[x0, -5, z], [x1, -5, z], [x1, 5, z], [x0, 5, z]], np.float64)
    return MeshInstance(path, p, np.array([[0, 1, 2], [0, 2, 3]], np.int32),
                        np.tile([0.0, 0.0, 1.0], (2, 3, 1)).astype(np.float32))


def linked_stage():
    stage = make_stage()
    for path in ("/World/Geo/A", "/World/Geo/B", "/World/Geo/Roof"):
        UsdGeom.Mesh.Define(stage, path)
    sun = UsdLux.DistantLight.Define(stage, "/World/Sun")
    sun.CreateIntensityAttr(2.0)
    sun.CreateAngleAttr(0.0)
    sun.AddRotateXOp().Set(30.0)  # tilted: E = 2 cos 30° on an unshadowed plane (η = 1)
    return stage, sun


MESHES = [quad("/World/Geo/A", 0.0, -10, 0), quad("/World/Geo/B", 0.0, 0, 10), quad("/World/Geo/Roof", 3.0, -20, 20)]
POINTS_AB = np.array([[-5.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
UP2 = np.array([[0.0, 0.0, 1.0]] * 2)
SUN_E = 2.0 * math.cos(math.radians(30.0))


def irradiance_linked(stage, meshes=MESHES, with_roof=False):
    rig = LightRig.from_stage(stage).link_meshes(meshes)
    scene = RayScene(meshes if with_roof else meshes[:2])
    return rig.irradiance(POINTS_AB, UP2, 1.0, scene, receivers=[0, 1])[:, 0]


def test_light_link_include_and_exclude():
    stage, sun = linked_stage()
    link = UsdLux.LightAPI(sun).GetLightLinkCollectionAPI()
    link.GetIncludeRootAttr().Set(False)
    link.GetIncludesRel().AddTarget("/World/Geo/A")
    np.testing.assert_allclose(irradiance_linked(stage), [SUN_E, 0.0], rtol=1e-6)
    # includeRoot (UsdLux's fallback) with an exclude: everything but B
    link.GetIncludeRootAttr().Clear()
    link.GetIncludesRel().ClearTargets(True)
    link.GetExcludesRel().AddTarget("/World/Geo/B")
    np.testing.assert_allclose(irradiance_linked(stage), [SUN_E, 0.0], rtol=1e-6)
    # including the parent includes its children (expandPrims)
    link.GetExcludesRel().ClearTargets(True)
    link.GetIncludeRootAttr().Set(False)
    link.GetIncludesRel().AddTarget("/World/Geo")
    np.testing.assert_allclose(irradiance_linked(stage), [SUN_E, SUN_E], rtol=1e-6)


def test_shadow_link_decides_which_meshes_cast_shadows():
    stage, sun = linked_stage()
    assert irradiance_linked(stage, with_roof=True).tolist() == [0.0, 0.0]  # unlinked: the roof shadows both
    shadow = UsdLux.LightAPI(sun).GetShadowLinkCollectionAPI()
    shadow.GetExcludesRel().AddTarget("/World/Geo/Roof")
    np.testing.assert_allclose(irradiance_linked(stage, with_roof=True), [SUN_E, SUN_E], rtol=1e-6)
    shadow.GetExcludesRel().ClearTargets(True)
    shadow.GetIncludeRootAttr().Set(False)
    shadow.GetIncludesRel().AddTarget("/World/Geo/Roof")
    assert irradiance_linked(stage, with_roof=True).tolist() == [0.0, 0.0]


def test_linked_rig_needs_receivers_and_shares_subset_scenes():
    stage, sun = linked_stage()
    UsdLux.LightAPI(sun).GetShadowLinkCollectionAPI().GetExcludesRel().AddTarget("/World/Geo/Roof")
    rig = LightRig.from_stage(stage)
    with pytest.raises(InputError, match="light /World/Sun has an authored light or shadow link"):
        rig.irradiance(POINTS_AB, UP2, 1.0, RayScene(MESHES))
    rig.link_meshes(MESHES)
    with pytest.raises(InputError, match="receivers must have shape"):
        rig.irradiance(POINTS_AB, UP2, 1.0, RayScene(MESHES), receivers=[0])
    scene = RayScene(MESHES)
    rig.irradiance(POINTS_AB, UP2, 1.0, scene, receivers=[0, 1])
    rig.irradiance(POINTS_AB, UP2, 1.0, scene, receivers=[0, 1])
    assert len(rig._linked._scenes) == 1  # built once, on first use


@pytest.mark.parametrize("which", ["lightLink", "shadowLink"])
def test_collection_naming_a_missing_prim_is_refused(which):
    stage, sun = linked_stage()
    api = UsdLux.LightAPI(sun)
    coll = api.GetLightLinkCollectionAPI() if which == "lightLink" else api.GetShadowLinkCollectionAPI()
    coll.GetIncludesRel().AddTarget("/World/Geo/Gone")
    with pytest.raises(StageError, match=rf"light /World/Sun: collection:{which}:includes names /World/Geo/Gone, "
                                         "which is not on the stage"):
        LightRig.from_stage(stage)


def test_instancer_instances_take_their_instancer_link():
    stage, sun = linked_stage()
    link = UsdLux.LightAPI(sun).GetLightLinkCollectionAPI()
    link.GetIncludeRootAttr().Set(False)
    link.GetIncludesRel().AddTarget("/World/Geo/A")
    meshes = [quad("/World/Geo/A[3]/World/Proto/ball", 0.0, -10, 0), MESHES[1]]
    np.testing.assert_allclose(irradiance_linked(stage, meshes), [SUN_E, 0.0], rtol=1e-6)


def test_bake_honours_light_links(tmp_path):
    from scenes import add_distant_light, add_plane, add_sss_material, bind_material

    from pointsss.bake.bake import bake
    from pointsss.cloud.store import open_cloud

    stage = make_stage(tmp_path / "linked.usda")
    mat = add_sss_material(stage)
    a = add_plane(stage, "/World/A", size=2.0, center=(-2.0, 0.0, 0.0))
    b = add_plane(stage, "/World/B", size=2.0, center=(2.0, 0.0, 0.0))
    for m in (a, b):
        bind_material(m.GetPrim(), mat)
    sun = add_distant_light(stage, direction=(0, 0, -1), intensity=1.0)
    link = UsdLux.LightAPI(sun).GetLightLinkCollectionAPI()
    link.GetIncludeRootAttr().Set(False)
    link.GetIncludesRel().AddTarget("/World/A")
    stage.GetRootLayer().Save()
    bake(str(tmp_path / "linked.usda"), 1.0, tmp_path / "cloud", spacing=0.2)
    cloud = open_cloud(tmp_path / "cloud").load()
    x = np.asarray(cloud.positions)[:, 0]
    e = np.asarray(cloud.irradiance)[:, 0]
    assert (e[x < 0] > 0.5).all() and (e[x > 0] == 0).all()


def test_render_honours_light_links_in_the_bake_and_at_shading_points(tmp_path):
    import pointsss
    from pointsss.evaluate import read_exr

    from scenes import add_camera, add_distant_light, add_plane, add_sss_material

    path = tmp_path / "linked_render.usda"
    stage = make_stage(path, meters_per_unit=0.001)
    mat = add_sss_material(stage, "/World/Looks/Skin", "physical", eta=1.4)
    add_plane(stage, "/World/A", 40.0, 4, center=(-30.0, 0.0, 0.0), material=mat)
    add_plane(stage, "/World/B", 40.0, 4, center=(30.0, 0.0, 0.0), material=mat)
    sun = add_distant_light(stage, "/World/Sun", direction=(0.0, 0.0, -1.0), intensity=1.0)
    link = UsdLux.LightAPI(sun).GetLightLinkCollectionAPI()
    link.GetIncludeRootAttr().Set(False)
    link.GetIncludesRel().AddTarget("/World/A")
    add_camera(stage, "/World/Camera", position=(0.0, 0.0, 100.0), direction=(0.0, 0.0, -1.0), focal_length=30.0)
    stage.GetRootLayer().Save()
    (frame,) = pointsss.render(str(path), 1, tmp_path / "render", tiles=(2, 1), spacing=1.0, camera="/World/Camera",
                               resolution=(64, 32), time_metadata=False, jobs=1)
    img = read_exr(frame)
    hit = img.channels["A"] > 0.999
    left, right = hit.copy(), hit.copy()
    left[:, 32:] = False
    right[:, :32] = False
    assert left.sum() > 100 and right.sum() > 100
    red = img.channels["R"]
    assert (red[left] > 0).all() and (red[right] == 0).all()


def test_bake_with_a_textured_dome_matches_the_integral_of_the_map(tmp_path):
    from scenes import add_plane, add_sss_material

    from pointsss.bake.bake import bake
    from pointsss.cloud.store import open_cloud

    rgb = sky_map()
    write_exr(tmp_path / "sky.exr", rgb)
    stage = make_stage(tmp_path / "dome.usda")
    mat = add_sss_material(stage, "/World/Looks/Skin", eta=1.3)
    add_plane(stage, "/World/Plane", 20.0, 2, material=mat)
    dome = add_dome_light(stage, intensity=0.5)
    dome.CreateTextureFileAttr(Sdf.AssetPath("sky.exr"))
    dome.AddRotateXOp().Set(90.0)  # the Z-up stage: the dome's +Y pole to +Z
    stage.GetRootLayer().Save()
    bake(str(tmp_path / "dome.usda"), 1.0, tmp_path / "cloud", spacing=0.4, light_samples=16)
    e = np.asarray(open_cloud(tmp_path / "cloud").load().irradiance, np.float64)
    mean, err = mean_and_error(e)
    ref = 0.5 * brute_force_dome(rgb, rot_x(90), np.array([0.0, 0.0, 1.0]), 1.3)
    assert len(e) > 1000
    assert np.all(np.abs(mean - ref) <= Z_BOUND * err + 2e-3 * ref), (mean, ref, err)


def test_unreadable_texture_and_missing_rect_texture_name_the_light(tmp_path):
    stage = dome_stage(tmp_path, None, name="broken.exr")
    (tmp_path / "broken.exr").write_bytes(b"not an image at all")
    with pytest.raises(StageError, match=r"light /World/Dome: inputs:texture:file .*broken\.exr.*: OpenImageIO cannot "
                                         "read it"):
        LightRig.from_stage(stage)
    stage = make_stage()
    add_rect_light(stage).CreateTextureFileAttr(Sdf.AssetPath("/nowhere/panel.exr"))
    with pytest.raises(NotFoundError, match=r"light /World/RectLight: inputs:texture:file = @/nowhere/panel\.exr@"):
        LightRig.from_stage(stage)
