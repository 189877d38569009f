"""The mc profile's reflection factor (pointsss.hfunction): kappa(mu0, mu), what the half-space's exact
reflection (Chandrasekhar) holds beyond the product of the incidence and the exit factor, against its
closed form; the lights' exact-reflection weighting (LightRig.irradiance exit_cosine=); and a plane lit
and seen obliquely whose radiance is the exact L = E alpha H(mu0) H(mu) / (4 pi (mu0 + mu))."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate

from pointsss.errors import InputError
from pointsss.evaluate.shading import reflection_weights
from pointsss.hfunction import (exact_incidence_factor, exit_factor, h_function, incidence_factor,
                                reflection_factor, single_scattering_albedo)
from pointsss.lighting.lights import Light, LightRig
from test_mc_angular import closed_form_h

ALBEDOS = np.array([0.05, 0.3, 0.6, 0.85, 0.98])  # totals at normal incidence, A(1)
COSINES = np.array([0.05, 0.26, 0.5, 0.87, 1.0])
UP = np.array([[0.0, 0.0, 1.0]])


def exact_over_e(alpha: np.ndarray, mu0: float, mu: float) -> np.ndarray:
    """The half-space's exact radiance per unit irradiance E (cosine included) of a collimated beam:
    alpha H(mu0) H(mu) / (4 pi (mu0 + mu)), per alpha (Nystroem H)."""
    h = h_function(alpha, [mu0, mu])
    return alpha * h[:, 0] * h[:, 1] / (4.0 * math.pi * (mu0 + mu))


# --- kappa ---------------------------------------------------------------------------------------------

def test_reflection_factor_is_one_at_normal_incidence():
    got = reflection_factor(ALBEDOS[:, None], 1.0, COSINES[None, :])
    np.testing.assert_allclose(got, 1.0, atol=1e-12)


@pytest.mark.parametrize("alpha", (0.3, 0.8, 0.99))
def test_reflection_factor_against_its_closed_form(alpha):
    """kappa = [H(mu0) A(1) / (A(mu0) H(1))] (1 + mu) / (mu0 + mu), H by its integral, A = 1 - H sqrt(1 - alpha)."""
    s = math.sqrt(1.0 - alpha)
    h1 = closed_form_h(1.0, alpha)
    a1 = 1.0 - s * h1
    for mu0 in (0.1, 0.5, 0.8):
        h0 = closed_form_h(mu0, alpha)
        for mu in (0.05, 0.5, 1.0):
            want = h0 * a1 * (1.0 + mu) / ((1.0 - s * h0) * h1 * (mu0 + mu))
            assert float(reflection_factor(a1, mu0, mu)) == pytest.approx(want, rel=1e-3), (mu0, mu)


def test_mirror_diagonal_figures():
    """On mu = mu0 the product of the two factors is 1.3 % high at 30 degrees, 2.7 % low at 60 and 22 %
    low at 75 for alpha 0.8 (the module's own figures): kappa is their inverse."""
    a1 = 1.0 - h_function(0.8, 1.0)[0, 0] * math.sqrt(0.2)
    mu = np.cos(np.radians([30.0, 60.0, 75.0]))
    np.testing.assert_allclose(1.0 / reflection_factor(a1, mu, mu), [1.013, 0.973, 0.78], atol=0.006)


def test_the_three_factors_give_the_exact_reflection():
    """A(mu0)/pi x f_out(mu) x kappa (incidence, exit, reflection factor on the normal-incidence total) is
    Chandrasekhar's alpha H(mu0) H(mu) / (4 pi (mu0 + mu)), per unit irradiance."""
    alpha = single_scattering_albedo(ALBEDOS)
    for mu0 in COSINES:
        for mu in COSINES:
            model = (ALBEDOS * incidence_factor(ALBEDOS, mu0) / math.pi * exit_factor(ALBEDOS, mu)
                     * reflection_factor(ALBEDOS, mu0, mu))
            np.testing.assert_allclose(model, exact_over_e(alpha, mu0, mu), rtol=2e-3, err_msg=f"{mu0} {mu}")


def test_exact_incidence_factor_is_incidence_times_reflection():
    a, mu0, mu = ALBEDOS[:, None, None], COSINES[None, :, None], COSINES[None, None, :]
    np.testing.assert_allclose(exact_incidence_factor(a, mu0, mu),
                               incidence_factor(a, mu0) * reflection_factor(a, mu0, mu), rtol=1e-12)
    assert np.isfinite(exact_incidence_factor(0.5, 0.0, 0.0))  # both grazing: finite


def test_the_factor_takes_the_share_of_the_exitance_of_the_points_own_light():
    albedo = np.array([[0.5, 0.5, 0.5], [0.5, 0.5, np.nan], [0.5, 0.5, 0.5]])
    e = np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 0.5], [2.0, 2.0, 2.0]])
    e_exact = np.array([[0.0, 0.0, 0.0], [3.0, 0.5, 0.5], [3.0, 3.0, 3.0]])
    # M = A(1) E (a uniformly lit plane), twice that (half from elsewhere), none of its own (E = 0)
    m = np.array([[0.7, 0.7, 0.7], [1.0, 0.5, 0.3], [2.0, 4.0, 0.0]])
    got = reflection_weights(e, e_exact, albedo, m)
    np.testing.assert_allclose(got, [[1.0, 1.0, 1.0], [1.5, 0.5, 1.0], [1.25, 1.125, 1.5]], rtol=1e-12)
    np.testing.assert_array_equal(reflection_weights(e, None, None, m), np.ones((3, 3)))
    # a channel left unweighted (NaN albedo, E_exact = E) gets exactly 1
    assert got[1, 2] == 1.0


# --- the lights ----------------------------------------------------------------------------------------

def _distant(deg: float) -> LightRig:
    t = math.radians(deg)
    m = np.eye(4)
    # local -Z turned to shine along (sin t, 0, -cos t)
    m[:3, :3] = [[math.cos(t), 0.0, -math.sin(t)], [0.0, 1.0, 0.0], [math.sin(t), 0.0, math.cos(t)]]
    return LightRig([Light(kind="distant", prim_path="/Sun", rgb=np.array([2.0, 2.0, 2.0]), matrix=m)])


def test_distant_light_takes_the_exact_weight_at_each_exit_cosine():
    rig = _distant(60.0)
    p, n = np.zeros((3, 3)), np.repeat(UP, 3, axis=0)
    albedo = np.array([[0.8, 0.5, 0.2], [0.3, np.nan, 0.6], [np.nan] * 3])
    mu = np.array([0.9, 0.3, 0.5])
    plain = rig.irradiance(p, n)
    got = rig.irradiance(p, n, incidence_albedo=albedo, exit_cosine=mu)
    want = plain * np.where(np.isnan(albedo), 1.0,
                            exact_incidence_factor(np.nan_to_num(albedo), 0.5, mu[:, None]))
    np.testing.assert_allclose(got, want, rtol=1e-6)
    np.testing.assert_array_equal(got[2], plain[2])  # a row with no response: the same bits


def test_uniform_dome_takes_the_cosine_weighted_mean_of_the_exact_weight():
    rig = LightRig([Light(kind="dome", prim_path="/Dome", rgb=np.array([1.0, 1.0, 1.0]), matrix=np.eye(4))])
    a, mu = 0.7, 0.4
    got = rig.irradiance(np.zeros((1, 3)), UP, samples=4096, incidence_albedo=np.full((1, 3), a),
                         exit_cosine=[mu])[0, 0]
    want = math.pi * integrate.quad(lambda m: 2.0 * m * float(exact_incidence_factor(a, m, mu)), 0.0, 1.0)[0]
    assert got == pytest.approx(want, rel=0.01)


def test_bad_exit_cosines_are_refused():
    rig = _distant(0.0)
    p, n, a = np.zeros((2, 3)), np.repeat(UP, 2, axis=0), np.full((2, 3), 0.5)
    with pytest.raises(InputError, match="exit_cosine must have shape"):
        rig.irradiance(p, n, incidence_albedo=a, exit_cosine=[0.5])
    with pytest.raises(InputError, match=r"exit_cosine\[1\]"):
        rig.irradiance(p, n, incidence_albedo=a, exit_cosine=[0.5, 1.5])
    with pytest.raises(InputError, match=r"exit_cosine\[0\]"):
        rig.irradiance(p, n, incidence_albedo=a, exit_cosine=[math.nan, 0.5])
    with pytest.raises(InputError, match="exit_cosine needs incidence_albedo"):
        rig.irradiance(p, n, exit_cosine=[0.5, 0.5])


# --- the flow: a uniformly lit plane seen obliquely ----------------------------------------------------

VIEW_DEG = 70.0


def _oblique_plane(tmp_path, profile: str, light_deg: float, name: str):
    """A plane lit by a distant light at ``light_deg`` from its normal (normal illuminance 2, so E = 2 mu0)
    and seen by an orthographic camera at VIEW_DEG on the light's other side (one exit cosine everywhere)."""
    from pointsss.evaluate.exr import read_exr
    from pointsss.scene import load_scene, open_stage
    from pointsss.shot.render import render
    from scenes import add_camera, add_distant_light, add_plane, add_sss_material, make_stage

    path = tmp_path / f"{name}.usda"
    stage = make_stage(path)
    mat = add_sss_material(stage, "/World/Looks/SSS", "standard_surface", color=(0.8, 0.5, 0.3),
                           radius=(1.0, 0.5, 0.25), scale=0.04, eta=1.0, profile=profile)
    add_plane(stage, "/World/Plane", 12.0, 1, material=mat)
    t = math.radians(light_deg)
    add_distant_light(stage, "/World/Sun", direction=(math.sin(t), 0.0, -math.cos(t)), intensity=2.0)
    v = math.radians(VIEW_DEG)
    add_camera(stage, "/World/Camera", position=(10.0 * math.sin(v), 0.0, 10.0 * math.cos(v)),
               direction=(-math.sin(v), 0.0, -math.cos(v)), projection="orthographic",
               horizontal_aperture=18.0, vertical_aperture=12.0)
    stage.GetRootLayer().Save()
    prof = load_scene(open_stage(str(path)), 1.0).sss_meshes[0].material.make_profile()
    frames = render(str(path), "1", tmp_path / f"out_{name}", tiles=(1, 1), spacing=0.04, camera="/World/Camera",
                    resolution=(12, 8), jobs=1, disk_scale=3.0, k=16, spp=2, time_metadata=False)
    img = read_exr(frames[0]).channels
    rgb = np.stack([img[c] for c in "RGB"], -1).reshape(-1, 3)
    m = (np.stack([img[f"sss_local.{c}"] for c in "RGB"], -1)
         + np.stack([img[f"sss_global.{c}"] for c in "RGB"], -1)).reshape(-1, 3)
    return prof, rgb, m


@pytest.mark.parametrize("light_deg", (0.0, 45.0, 75.0))
def test_plane_reflects_the_exact_half_space_radiance(tmp_path, light_deg):
    prof, rgb, _ = _oblique_plane(tmp_path, "mc", light_deg, f"mc{int(light_deg)}")
    mu0, mu = math.cos(math.radians(light_deg)), math.cos(math.radians(VIEW_DEG))
    alpha = single_scattering_albedo(prof.total_reflectance())
    want = 2.0 * mu0 * exact_over_e(alpha, mu0, mu)
    np.testing.assert_allclose(rgb, np.broadcast_to(want, rgb.shape), rtol=0.005)  # kappa: 1 to 1.2 here


@pytest.mark.parametrize("kind", ("dipole", "burley"))
def test_dipole_and_burley_stay_lambertian_seen_obliquely(tmp_path, kind):
    _, rgb, m = _oblique_plane(tmp_path, kind, 45.0, kind)
    np.testing.assert_allclose(rgb, m / math.pi, rtol=1e-6)
