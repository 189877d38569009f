"""The mc profile's angular factors (pointsss.hfunction): the incidence factor A(mu0) / A(1) on each light
sample, the half-space's exit distribution on the radiance, against Chandrasekhar's H-function in closed
form and against our own random walk; and the flow through the lights, bake and evaluation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, stats

from pointsss import random_walk
from pointsss.errors import InputError
from pointsss.hfunction import (directional_reflectance, exit_factor, h_function, incidence_factor,
                                reflection_factor, single_scattering_albedo)
from pointsss.lighting.lights import Light, LightRig

ALPHAS = (0.3, 0.8, 0.95, 0.999)


def closed_form_h(mu: float, albedo: float) -> float:
    """H(mu) by its integral (Chandrasekhar 1950, ch. V): ln H = -(mu/pi) Int_0^inf ln(1 - albedo atan(x)/x)
    / (1 + mu^2 x^2) dx."""
    def f(x: float) -> float:
        return math.log(1.0 - albedo * (math.atan(x) / x if x > 0 else 1.0)) / (1.0 + mu * mu * x * x)

    val = sum(integrate.quad(f, a, b, limit=500)[0] for a, b in ((0.0, 1e-3), (1e-3, 1.0), (1.0, math.inf)))
    return math.exp(-mu / math.pi * val)


# --- the H-function ------------------------------------------------------------------------------------

@pytest.mark.parametrize("alpha", ALPHAS)
def test_h_function_against_its_closed_form(alpha):
    mu = np.array([0.02, 0.1, 0.5, 1.0])
    got = h_function([alpha], mu)[0]
    want = [closed_form_h(m, alpha) for m in mu]
    np.testing.assert_allclose(got, want, rtol=2e-6)


@pytest.mark.parametrize("alpha", ALPHAS + (1.0,))
def test_h_function_moments(alpha):
    # H(0) = 1; Int_0^1 H dmu = 2 (1 - sqrt(1 - alpha)) / alpha = 2 / (1 + sqrt(1 - alpha)) (the zeroth moment)
    assert h_function([alpha], [0.0])[0, 0] == pytest.approx(1.0, abs=1e-12)
    m0 = integrate.quad(lambda m: h_function([alpha], [m])[0, 0], 0.0, 1.0, epsabs=1e-12)[0]
    assert m0 == pytest.approx(2.0 / (1.0 + math.sqrt(1.0 - alpha)), rel=1e-7)
    # the defining equation at nodes of its own: 1 / H(mu) = sqrt(1 - alpha) + (alpha / 2) Int mu' H(mu') / (mu + mu')
    for mu in (0.05, 0.5, 1.0):
        rhs = integrate.quad(lambda m: m * h_function([alpha], [m])[0, 0] / (mu + m), 0.0, 1.0, epsabs=1e-12)[0]
        assert 1.0 / h_function([alpha], [mu])[0, 0] == pytest.approx(math.sqrt(1.0 - alpha) + alpha / 2.0 * rhs,
                                                                     rel=1e-7)


def test_single_scattering_albedo_inverts_the_total():
    alpha = np.array([0.0, 0.05, 0.5, 0.9, 0.99, 0.9999])
    a1 = directional_reflectance(alpha, [1.0])[:, 0]
    np.testing.assert_allclose(single_scattering_albedo(a1), alpha, atol=2e-5)


# --- the factors ---------------------------------------------------------------------------------------

ALBEDOS = np.array([0.0, 0.01, 0.1, 0.3, 0.6, 0.8, 0.95, 0.999])


def test_incidence_factor_is_one_at_normal_incidence():
    np.testing.assert_allclose(incidence_factor(ALBEDOS, 1.0), 1.0, atol=1e-12)


@pytest.mark.parametrize("alpha", (0.3, 0.8, 0.99))
def test_incidence_factor_is_chandrasekhars_ratio(alpha):
    # A(mu0) / A(1) = (1 - H(mu0) s) / (1 - H(1) s), s = sqrt(1 - alpha), from the closed-form H
    s = math.sqrt(1.0 - alpha)
    a1 = 1.0 - closed_form_h(1.0, alpha) * s
    for deg in (30.0, 60.0, 75.0, 85.0):
        mu0 = math.cos(math.radians(deg))
        want = (1.0 - closed_form_h(mu0, alpha) * s) / a1
        assert incidence_factor(a1, mu0) == pytest.approx(want, rel=2e-4), deg


def test_incidence_factor_figures():
    # alpha 0.8: 1.06 / 1.29 / 1.51 at 30 / 60 / 75 degrees
    a1 = directional_reflectance([0.8], [1.0])[0, 0]
    got = incidence_factor(a1, np.cos(np.radians([30.0, 60.0, 75.0])))
    np.testing.assert_allclose(got, [1.0634, 1.2900, 1.5105], atol=5e-4)


@pytest.mark.parametrize("albedo", ALBEDOS)
def test_exit_factor_cosine_weighted_integral_is_one(albedo):
    val = integrate.quad(lambda m: 2.0 * m * float(exit_factor(albedo, m)), 0.0, 1.0, limit=400)[0]
    assert val == pytest.approx(1.0, abs=2e-5)


def test_exit_factor_is_the_h_functions_shape():
    alpha = 0.8
    a1 = directional_reflectance([alpha], [1.0])[0, 0]
    mu = np.array([0.02, 0.25, 0.5, 1.0])
    shape = np.array([closed_form_h(m, alpha) / (1.0 + m) for m in mu])
    got = exit_factor(a1, mu)
    np.testing.assert_allclose(got / got[-1], shape / shape[-1], rtol=2e-4)
    assert float(exit_factor(a1, 0.0)) == pytest.approx(1.12, abs=0.01)  # about 12 % above Lambert at grazing


def test_factors_refuse_bad_albedos():
    for bad in (1.0, -0.1, math.nan):
        with pytest.raises(InputError, match="albedo"):
            incidence_factor(bad, 0.5)
        with pytest.raises(InputError, match="albedo"):
            exit_factor(bad, 0.5)


# --- against the random walk ---------------------------------------------------------------------------

@pytest.mark.parametrize("alpha,deg", ((0.8, 60.0), (0.95, 75.0)))
def test_incidence_factor_against_the_walk(alpha, deg):
    photons = 300_000
    normal = random_walk.simulate(alpha, photons, seed=11)
    mu0 = math.cos(math.radians(deg))
    oblique = random_walk.simulate(alpha, photons, seed=12, incidence_cosine=mu0)
    ratio = oblique.total / normal.total
    err = ratio * math.hypot(oblique.total_stderr / oblique.total, normal.total_stderr / normal.total)
    want = float(incidence_factor(normal.total, mu0))
    assert abs(ratio - want) < 4.0 * err, (ratio, want, err)


@pytest.mark.parametrize("alpha", (0.5, 0.95))
def test_exit_factor_against_the_walks_exit_cosines(alpha):
    # photons leaving per exit cosine ~ mu x radiance: 2 mu f_out(mu) is their density
    bins = 10
    w = random_walk.simulate(alpha, 400_000, seed=7, angle_bins=bins)
    a1 = directional_reflectance([alpha], [1.0])[0, 0]
    edges = np.linspace(0.0, 1.0, bins + 1)
    dens = np.array([integrate.quad(lambda m: 2.0 * m * float(exit_factor(a1, m)), a, b)[0]
                     for a, b in zip(edges[:-1], edges[1:])])
    expected = dens / dens.sum() * w.angle.sum()
    chi2 = float(np.sum((w.angle - expected) ** 2 / expected))
    assert chi2 < stats.chi2.ppf(0.999, bins - 1), chi2


# --- the lights ----------------------------------------------------------------------------------------

def _distant(deg: float, **kw) -> Light:
    from scenes import _aim_minus_z

    t = math.radians(deg)
    m = np.array(_aim_minus_z((math.sin(t), 0.0, -math.cos(t))), np.float64)
    return Light("distant", (2.0, 2.0, 2.0), m, "/Sun", **kw)


UP = np.array([[0.0, 0.0, 1.0]])


def test_distant_light_is_weighted_per_point_and_channel():
    # each point's own albedo (a textured material's per point), per channel; NaN channels unweighted
    rig = LightRig([_distant(60.0)])
    albedo = np.array([[0.8, 0.3, 0.05], [0.5, np.nan, 0.9]])
    p = np.zeros((2, 3))
    n = np.repeat(UP, 2, axis=0)
    plain = rig.irradiance(p, n)
    got = rig.irradiance(p, n, incidence_albedo=albedo)
    want = plain * np.where(np.isnan(albedo), 1.0, incidence_factor(np.nan_to_num(albedo), 0.5))
    np.testing.assert_allclose(got, want, rtol=1e-6)
    np.testing.assert_allclose(plain, 1.0, rtol=1e-6)  # 2 x cos 60


def test_rows_without_a_response_are_bit_identical():
    # the points of dipole and burley groups (NaN rows) get exactly what they got before, whatever shares
    # their batch
    rig = LightRig([_distant(35.0), Light("dome", (0.3, 0.2, 0.1))])
    rng = np.random.default_rng(3)
    p = rng.uniform(-1, 1, (40, 3))
    n = rng.normal(size=(40, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    albedo = np.full((40, 3), np.nan)
    albedo[::3] = 0.6
    plain = rig.irradiance(p, n, samples=8)
    got = rig.irradiance(p, n, samples=8, incidence_albedo=albedo)
    rows = np.isnan(albedo).all(axis=1)
    np.testing.assert_array_equal(got[rows], plain[rows])
    assert (got[~rows] != plain[~rows]).any()
    np.testing.assert_array_equal(rig.irradiance(p, n, samples=8, incidence_albedo=np.full((40, 3), np.nan)), plain)


def test_uniform_dome_takes_the_cosine_weighted_mean_of_the_factor():
    # E = pi L Int 2 mu f_in(mu) dmu: each direction sample weighted by its own cosine's factor
    a = 0.5
    rig = LightRig([Light("dome", (1.0, 1.0, 1.0))])
    got = rig.irradiance(np.zeros((1, 3)), UP, samples=4096, incidence_albedo=np.full((1, 3), a))[0, 0]
    want = math.pi * integrate.quad(lambda m: 2.0 * m * float(incidence_factor(a, m)), 0.0, 1.0)[0]
    assert got == pytest.approx(want, rel=2e-3)
    assert want > math.pi * 1.05  # the oblique light counts for more than at normal incidence


def test_sampled_lights_weight_each_sample():
    # a wide distant cone and a rect light overhead: the weighted E over the plain one is the mean factor
    # over the light's directions, between the factor at its nearest and farthest cosine
    a = np.full((1, 3), 0.4)
    p, n = np.zeros((1, 3)), UP
    wide = LightRig([_distant(50.0, angle_deg=20.0)])
    ratio = wide.irradiance(p, n, samples=256, incidence_albedo=a)[0, 0] / wide.irradiance(p, n, samples=256)[0, 0]
    lo, hi = incidence_factor(0.4, math.cos(math.radians(40.0))), incidence_factor(0.4, math.cos(math.radians(60.0)))
    assert lo < ratio < hi
    assert ratio == pytest.approx(float(incidence_factor(0.4, math.cos(math.radians(50.0)))), rel=0.01)
    m = np.eye(4)
    m[3, :3] = (3.0, 0.0, 1.0)  # a 1 x 1 rect, facing down, at 71.6 degrees from the normal
    rect = LightRig([Light("rect", (5.0, 5.0, 5.0), m, "/Rect")])
    r = rect.irradiance(p, n, samples=256, incidence_albedo=a)[0, 0] / rect.irradiance(p, n, samples=256)[0, 0]
    assert r == pytest.approx(float(incidence_factor(0.4, 1.0 / math.sqrt(10.0))), rel=0.02)


def test_bad_incidence_albedo_is_refused():
    rig = LightRig([_distant(0.0)])
    with pytest.raises(InputError, match="incidence_albedo must have shape"):
        rig.irradiance(np.zeros((2, 3)), np.repeat(UP, 2, axis=0), incidence_albedo=np.zeros((3, 3)))
    with pytest.raises(InputError, match=r"incidence_albedo\[1\]"):
        rig.irradiance(np.zeros((2, 3)), np.repeat(UP, 2, axis=0), incidence_albedo=[[0.5] * 3, [0.5, 1.2, 0.5]])


# --- the flow ------------------------------------------------------------------------------------------

def _plane_render(tmp_path, profile: str, deg: float, name: str):
    from pointsss.evaluate.exr import read_exr
    from pointsss.scene import load_scene, open_stage
    from pointsss.shot.render import render
    from scenes import add_camera, add_distant_light, add_plane, add_sss_material, make_stage

    path = tmp_path / f"{name}.usda"
    stage = make_stage(path)
    mat = add_sss_material(stage, "/World/Looks/SSS", "standard_surface", color=(0.8, 0.5, 0.3),
                           radius=(1.0, 0.5, 0.25), scale=0.04, eta=1.0, profile=profile)
    add_plane(stage, "/World/Plane", 12.0, 1, material=mat)
    t = math.radians(deg)
    add_distant_light(stage, "/World/Sun", direction=(math.sin(t), 0.0, -math.cos(t)), intensity=2.0)
    add_camera(stage, "/World/Camera", position=(0.0, 0.0, 10.0))
    stage.GetRootLayer().Save()
    prof = load_scene(open_stage(str(path)), 1.0).sss_meshes[0].material.make_profile()
    frames = render(str(path), "1", tmp_path / f"out_{name}", tiles=(1, 1), spacing=0.04, camera="/World/Camera",
                    resolution=(12, 8), jobs=1, disk_scale=3.0, k=16, spp=2, time_metadata=False)
    return prof, read_exr(frames[0]).channels


def test_lit_plane_at_60_degrees_reflects_the_oblique_total(tmp_path):
    """The baked E is the normal-incidence equivalent E cos(60) f_in, so the exitance is A(mu0) x 2 cos 60
    and the radiance that times the exit and the reflection factor over pi."""
    prof, img = _plane_render(tmp_path, "mc", 60.0, "mc60")
    a1 = prof.total_reflectance()
    f_in = incidence_factor(a1, 0.5)
    e = np.stack([img[c] for c in ("sss_irradiance.R", "sss_irradiance.G", "sss_irradiance.B")], -1).reshape(-1, 3)
    np.testing.assert_allclose(e, np.broadcast_to(1.0 * f_in, e.shape), rtol=1e-5)
    m = (np.stack([img[c] for c in ("sss_local.R", "sss_local.G", "sss_local.B")], -1)
         + np.stack([img[c] for c in ("sss_global.R", "sss_global.G", "sss_global.B")], -1)).reshape(-1, 3)
    oblique_total = a1 * f_in  # A(mu0)
    assert np.abs(m / oblique_total - 1.0).max() < 0.01
    rgb = np.stack([img[c] for c in "RGB"], -1).reshape(-1, 3)
    # the exit factor times the reflection factor of the point's own light (the half-space's exact reflection)
    ends = exit_factor(a1[None, :], np.array([[0.9], [1.0]])) * reflection_factor(a1[None, :], 0.5,
                                                                                  np.array([[0.9], [1.0]]))
    assert (rgb >= 0.99 * oblique_total / math.pi * ends.min(axis=0)).all()
    assert (rgb <= 1.01 * oblique_total / math.pi * ends.max(axis=0)).all()


@pytest.mark.parametrize("kind", ("dipole", "burley"))
def test_dipole_and_burley_take_no_angular_factor(tmp_path, kind):
    # their E is the plain Fresnel-free cosine law, their radiance Lambert's M / pi
    prof, img = _plane_render(tmp_path, kind, 60.0, kind)
    e = np.stack([img[c] for c in ("sss_irradiance.R", "sss_irradiance.G", "sss_irradiance.B")], -1).reshape(-1, 3)
    assert np.abs(e - 1.0).max() < 1e-6
    rgb = np.stack([img[c] for c in "RGB"], -1).reshape(-1, 3)
    m = (np.stack([img[c] for c in ("sss_local.R", "sss_local.G", "sss_local.B")], -1)
         + np.stack([img[c] for c in ("sss_global.R", "sss_global.G", "sss_global.B")], -1)).reshape(-1, 3)
    np.testing.assert_allclose(rgb, m / math.pi, rtol=1e-5)


def test_textured_albedo_takes_each_points_own_factor(tmp_path):
    """A plane whose albedo texture is two colours, lit at 60 degrees: far from the seam each half's E is
    weighted by its own albedo's incidence factor (evaluation), and its exitance is its own A(mu0) x E_normal
    (the bake's points weighted by their own texels too)."""
    import pointsss
    import scenes
    from pointsss.evaluate import read_exr
    from pointsss.profiles import MonteCarlo
    from pointsss.scene.materials import SSSMaterial
    from pxr import UsdShade
    from test_textures import COLOUR_A, COLOUR_B, PLANE, add_st, columns_far_from_seam, half_image, uv_texture

    stage = scenes.make_stage(tmp_path / "tex.usda")
    mat = scenes.add_sss_material(stage, "/World/Looks/SSS", color=COLOUR_A, radius=(1.0, 1.0, 1.0), scale=0.1,
                                  eta=1.0, profile="mc")
    out = uv_texture(stage, "/World/Looks/SSS", "Tex", half_image(tmp_path / "half.exr"))
    UsdShade.Shader(stage.GetPrimAtPath("/World/Looks/SSS/Surface")).GetInput("subsurface_color").ConnectToSource(out)
    add_st(scenes.add_plane(stage, "/World/Plane", PLANE, 4, material=mat))
    t = math.radians(60.0)
    scenes.add_distant_light(stage, "/World/Sun", direction=(math.sin(t), 0.0, -math.cos(t)), intensity=2.0)
    scenes.add_camera(stage, "/World/Camera")
    stage.GetRootLayer().Save()
    (frame,) = pointsss.render(str(tmp_path / "tex.usda"), 1, tmp_path / "out", tiles=(1, 1), spacing=0.05,
                               resolution=(36, 24), time_metadata=False, jobs=1, edge_samples=0)
    img = read_exr(frame).channels
    e = np.stack([img[f"sss_irradiance.{c}"] for c in "RGB"], -1)
    m = np.stack([img[f"sss_local.{c}"] + img[f"sss_global.{c}"] for c in "RGB"], -1)
    for cols, colour in zip(columns_far_from_seam(), (COLOUR_A, COLOUR_B)):
        # the albedo the material gives this colour (its mc profile's total at normal incidence)
        prof = SSSMaterial(source="standard_surface", profile_kind="mc", eta=1.0, albedo=colour, mfp=(0.1,) * 3,
                           material_path="/m").make_profile()
        assert isinstance(prof, MonteCarlo)
        a1 = prof.total_reflectance()
        f_in = incidence_factor(a1, 0.5)
        np.testing.assert_allclose(e[:, cols].reshape(-1, 3), np.broadcast_to(f_in, (e[:, cols].size // 3, 3)),
                                   rtol=1e-4)
        got = m[:, cols].reshape(-1, 3) / (a1 * f_in)
        assert np.abs(got - 1.0).max() < 0.02, got


def test_evaluate_points_radiance_takes_the_exit_factor(tmp_path):
    """EvaluatePoints' radiance of an mc group is M / pi times the exit factor of the group's albedo."""
    from pointsss.cloud.store import open_cloud
    from pointsss.services.client import EvaluateClient
    from pointsss.services.local import spawn
    from pointsss.shot.render import render
    from scenes import make_plane_stage

    stage = make_plane_stage(tmp_path / "shot.usda", size=4.0,
                             material_kwargs=dict(color=(0.8, 0.5, 0.3), radius=(1.0, 0.5, 0.25), scale=0.2,
                                                  eta=1.0, profile="mc"))
    render(stage, "1", tmp_path / "local", tiles=(1, 1), jobs=1, resolution=(8, 8), spacing=0.1,
           time_metadata=False)
    cloud_path = tmp_path / "local" / "clouds" / "0001"
    group = open_cloud(str(cloud_path)).manifest["groups"][0]
    assert group["profile"]["kind"] == "mc"
    m = 50
    rng = np.random.default_rng(2)
    pos = np.column_stack([rng.uniform(-1.0, 1.0, (m, 2)), np.zeros(m)])
    nrm = np.tile(np.float32([0, 0, 1]), (m, 1))
    irr = np.ones((m, 3), np.float32)
    grp = np.full(m, group["id"], np.int32)
    theta = np.linspace(0.0, np.radians(85.0), m)
    dirs = np.column_stack([np.sin(theta), np.zeros(m), np.cos(theta)]).astype(np.float32)
    server = spawn("evaluate", roots=[tmp_path], token="mc-angular")
    try:
        with EvaluateClient(server.address, token="mc-angular") as client:
            got = client.evaluate_points(cloud_path, pos, nrm, irr, grp, disk=False)
            rad = client.evaluate_points(cloud_path, pos, nrm, irr, grp, disk=False, quantity="radiance",
                                         directions=dirs)
    finally:
        server.stop()
    cos = np.einsum("ij,ij->i", nrm.astype(np.float64), dirs.astype(np.float64))
    want = exit_factor(np.asarray(group["profile"]["albedo"])[None, :], np.clip(cos, 0, 1)[:, None]) / np.pi
    np.testing.assert_allclose(rad / got, want, rtol=1e-6)


@pytest.mark.parametrize("angle", (0.0, 8.0))
def test_shadow_edge_of_an_oblique_light_keeps_the_weighted_level(tmp_path, angle):
    """An occluded mc plane under a sun at 60 degrees, through the edge correction (a hard sun: the step
    model; an 8 degree one: the line model): its probes take the same incidence weighting as the cloud and
    E(x), so the lit side shows A(mu0) x E_normal, the correction stays unbiased against the cloud's own
    edge (unweighted probes would pull the band down by 5 to 8 % of the lit level) and the shadow is dark."""
    import pointsss
    import scenes
    from pointsss.evaluate import read_exr
    from pointsss.profiles import MonteCarlo
    from pxr import Usd, UsdLux

    t = math.radians(60.0)
    path = scenes.make_occluded_plane_stage(
        tmp_path / "shadow.usda", size=12.0, box_size=2.0, box_height=1.0,
        light_direction=(math.sin(t), 0.0, -math.cos(t)), light_intensity=2.0,
        material_kwargs=dict(color=(0.8, 0.5, 0.3), radius=(1.0, 0.5, 0.25), scale=0.04, eta=1.0, profile="mc"))
    stage = Usd.Stage.Open(path)
    UsdLux.DistantLight(stage.GetPrimAtPath("/World/Sun")).CreateAngleAttr(angle)
    stage.GetRootLayer().Save()
    images = []
    for edge_samples in (None, 0):  # the default edge correction, and none
        (frame,) = pointsss.render(path, 1, tmp_path / f"out{edge_samples}", tiles=(1, 1), spacing=0.04,
                                   resolution=(48, 32), time_metadata=False, jobs=1, camera="/World/Camera",
                                   edge_samples=edge_samples)
        img = read_exr(frame).channels
        images.append(np.stack([img[f"sss_local.{c}"] + img[f"sss_global.{c}"] for c in "RGB"], -1).reshape(-1, 3))
    m, plain = images
    a1 = MonteCarlo((0.8, 0.5, 0.3), (0.04, 0.02, 0.01), eta=1.0).total_reflectance()
    lit = a1 * incidence_factor(a1, 0.5)  # A(mu0) x 2 cos 60
    assert np.abs(np.median(m, axis=0) / lit - 1.0).max() < 0.01
    assert (m <= 1.03 * lit).all()  # no overshoot where the correction meets the cloud
    assert (m.min(axis=0) < 0.05 * lit).all()  # the shadow is there
    band = np.abs(m - plain).max(axis=1) > 1e-4
    assert band.sum() > 50  # the correction ran along the shadow's edges
    assert (np.abs((m - plain)[band].mean(axis=0)) < 0.02 * lit).all()
