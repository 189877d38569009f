"""The peer benchmarks' own parts (bench/_sphere.py, bench/_mitsuba.py, bench/bench_peer.py,
bench/bench_profile_truth.py): the scene as Mitsuba would load it, the exact quadrature of pointsss's
model on the sphere, the radial references, the noise correction and the cost-to-error fit.

None of these needs Mitsuba; the one test that renders with it skips where it is not installed.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from script_module import load_script

BENCH = Path(__file__).resolve().parents[1] / "bench"
sys.path.insert(0, str(BENCH))

import _mitsuba  # noqa: E402
import _sphere  # noqa: E402
from _sphere import SphereScene  # noqa: E402

from pointsss import Burley, Dipole  # noqa: E402


# --------------------------------------------------------------------------- the Mitsuba scene as data


def _apply(m, p):
    return (np.asarray(m) @ np.append(np.asarray(p, float), 1.0))[:3]


def test_scene_dict_medium_is_skin1_with_reduced_scattering_and_isotropic_phase():
    d = _mitsuba.scene_dict(SphereScene())
    medium = d["sphere"]["interior"]
    sigma_t = medium["scale"] * np.asarray(medium["sigma_t"]["value"])
    np.testing.assert_allclose(sigma_t, np.add(_sphere.SKIN1_SIGMA_A_MM, _sphere.SKIN1_SIGMA_S_PRIME_MM))
    np.testing.assert_allclose(np.asarray(medium["albedo"]["value"]) * sigma_t, _sphere.SKIN1_SIGMA_S_PRIME_MM)
    assert max(medium["sigma_t"]["value"]) <= 1.0 and max(medium["albedo"]["value"]) < 1.0  # Mitsuba's RGB range
    assert medium["type"] == "homogeneous" and medium["phase"] == {"type": "isotropic"}
    assert d["sphere"]["type"] == "sphere" and d["sphere"]["radius"] == 20.0
    assert d["integrator"] == {"type": "volpathmis", "max_depth": -1}
    assert d["sensor"]["film"]["rfilter"] == {"type": "box"}  # pointsss's pixels are box-filtered


def test_scene_dict_boundary_and_light_follow_eta_and_light():
    plain = _mitsuba.scene_dict(SphereScene(eta=1.0))
    assert plain["sphere"]["bsdf"] == {"type": "null"}
    assert plain["light"]["type"] == "directional" and plain["light"]["direction"] == [0.0, 0.0, -1.0]
    assert plain["light"]["irradiance"]["value"] == [1.0, 1.0, 1.0]
    glass = _mitsuba.scene_dict(SphereScene(eta=1.3, light="dome", intensity=2.0))
    assert glass["sphere"]["bsdf"] == {"type": "dielectric", "int_ior": 1.3, "ext_ior": 1.0}
    assert glass["light"] == {"type": "constant", "radiance": {"type": "rgb", "value": [2.0, 2.0, 2.0]}}
    assert _mitsuba.scene_dict(SphereScene(), integrator="volpath")["integrator"]["type"] == "volpath"
    with pytest.raises(ValueError, match="integrator 'path'"):
        _mitsuba.scene_dict(SphereScene(), integrator="path")


def test_orthographic_sensor_frames_the_same_square_as_the_pointsss_camera():
    scene = SphereScene(half_width_mm=21.0, camera_distance_mm=100.0, resolution=64)
    d = _mitsuba.scene_dict(scene, crop=(0, 0, 32, 32))
    m = d["sensor"]["to_world"]
    # Mitsuba's orthographic film spans local [-1, 1]^2 and looks along local +Z
    np.testing.assert_allclose(_apply(m, (0, 0, 0)), (0, 0, 100))
    corners = np.array([_apply(m, (sx, sy, 0)) for sx in (-1, 1) for sy in (-1, 1)])
    np.testing.assert_allclose(np.abs(corners[:, :2]), 21.0)
    view = _apply(m, (0, 0, 1)) - _apply(m, (0, 0, 0))
    np.testing.assert_allclose(view, (0, 0, -1), atol=1e-12)
    film = d["sensor"]["film"]
    assert (film["width"], film["height"], film["crop_width"], film["crop_height"]) == (64, 64, 32, 32)
    assert _mitsuba.quadrant(scene) == (0, 0, 32, 32)
    with pytest.raises(ValueError, match="even resolution"):
        _mitsuba.quadrant(SphereScene(resolution=63))


def test_look_at_is_a_rigid_frame_toward_the_target():
    m = np.asarray(_mitsuba.look_at((1, 2, 3), (1, 2, -7), (0, 1, 0)))
    r = m[:3, :3]
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(r[:, 2], (0, 0, -1))
    np.testing.assert_allclose(m[:3, 3], (1, 2, 3))


def test_scene_rejects_what_it_cannot_render():
    with pytest.raises(ValueError, match="light 'spot'"):
        SphereScene(light="spot")
    with pytest.raises(ValueError, match="eta 0.9"):
        SphereScene(eta=0.9)
    with pytest.raises(ValueError, match="half width"):
        SphereScene(half_width_mm=19.0)


def test_reflection_of_the_dome_is_fresnel_on_the_disk_and_the_dome_off_it():
    scene = SphereScene(eta=1.3, light="dome", resolution=64)
    refl = _mitsuba.reflection_image(scene)[..., 0]
    centre = refl[31:33, 31:33]
    np.testing.assert_allclose(centre, ((1.3 - 1) / 2.3) ** 2, rtol=2e-3)  # normal incidence
    assert refl[0, 0] == pytest.approx(1.0)  # a corner sees only the dome
    index_matched = _mitsuba.reflection_image(SphereScene(eta=1.0, light="dome", resolution=64))[..., 0]
    assert np.all(index_matched[_sphere.inside_mask(SphereScene(resolution=64))] == 0.0)
    image = np.ones((64, 64, 3))
    assert _mitsuba.subsurface_part(SphereScene(resolution=64), image) is image  # distant: nothing to take out


# --------------------------------------------------------------------------- pixels and references


def test_inside_mask_holds_whole_pixels_on_the_disk_and_bands_ring_the_angle():
    scene = SphereScene(resolution=128)
    mask = _sphere.inside_mask(scene)
    x, y = _sphere.pixel_centres(scene)
    assert np.all(np.hypot(x, y)[mask] < scene.radius_mm - 0.5 * scene.pixel_mm)
    assert mask.sum() == pytest.approx(math.pi * (scene.radius_mm / scene.pixel_mm) ** 2, rel=0.06)
    assert np.array_equal(mask, mask[::-1, ::-1])  # symmetric about the centre
    band = _sphere.angle_band(scene, 60.0)
    rho = np.hypot(x, y)[band]
    assert band.any() and np.all(np.abs(rho - 20.0 * math.sin(math.radians(60))) <= 1.5 * scene.pixel_mm)
    cos = _sphere.view_cosine(scene)[band]
    assert np.all(np.abs(np.degrees(np.arccos(cos)) - 60.0) < 3.0)


def test_radial_reference_recovers_a_radial_image_and_averages_noise_down():
    scene = SphereScene(resolution=128)
    x, y = _sphere.pixel_centres(scene)
    truth = np.stack([np.exp(-np.hypot(x, y) / s) for s in (5.0, 10.0, 20.0)], -1)
    mask = _sphere.inside_mask(scene)
    clean = _sphere.radial_reference(truth, scene)
    assert np.max(np.abs(clean[mask] / truth[mask] - 1)) < 0.02
    noisy = truth * (1 + 0.2 * np.random.default_rng(3).standard_normal(truth.shape))
    again = _sphere.radial_reference(noisy, scene)
    assert _sphere.relative_rmse(again, truth, mask).max() < 0.05 < _sphere.relative_rmse(noisy, truth, mask).min()


def test_noise_corrected_rmse_takes_the_references_own_noise_out():
    rng = np.random.default_rng(4)
    truth = np.full((200, 200, 3), 2.0)
    mask = np.ones((200, 200), bool)
    image = truth * (1 + 0.10 * rng.standard_normal(truth.shape))
    half_a = truth * (1 + 0.08 * rng.standard_normal(truth.shape))
    half_b = truth * (1 + 0.08 * rng.standard_normal(truth.shape))
    ref = 0.5 * (half_a + half_b)  # its own noise: 0.08 / sqrt(2)
    measured = _sphere.relative_rmse(image, ref, mask)
    corrected, own = _sphere.noise_corrected_rmse(image, ref, half_a, half_b, mask)
    np.testing.assert_allclose(own, 0.08 / math.sqrt(2), rtol=0.03)
    np.testing.assert_allclose(corrected, 0.10, rtol=0.04)
    assert np.all(measured > corrected + 0.01)  # sqrt(0.10^2 + 0.057^2) = 0.115


# --------------------------------------------------------------------------- cost to an error


def test_cost_at_error_interpolates_a_power_law_exactly_between_brackets():
    cpu = [1.0, 4.0, 16.0, 64.0]
    err = [0.08 * c**-0.5 for c in cpu]  # 1 % at 64 CPU-s
    c = _sphere.cost_at_error(cpu, err, 0.015)
    assert c.how == "interpolated"
    assert c.cpu_s == pytest.approx((0.08 / 0.015) ** 2, rel=1e-9)
    assert c.exponent == pytest.approx(-0.5)


def test_cost_at_error_says_when_it_extrapolates_and_when_beyond_4x():
    cpu = [1.0, 2.0, 4.0]
    near = _sphere.cost_at_error(cpu, [0.02 * c**-0.5 for c in cpu], 0.01)  # reached at 4 -> bracketed
    assert near.how == "interpolated" and near.cpu_s == pytest.approx(4.0)
    out = _sphere.cost_at_error(cpu, [0.04 * c**-0.5 for c in cpu], 0.01)  # at 16: 4x past 4
    assert out.how == "extrapolated" and out.cpu_s == pytest.approx(16.0)
    far = _sphere.cost_at_error(cpu, [0.1 * c**-0.5 for c in cpu], 0.01)  # at 100
    assert far.how == "extrapolated beyond 4x the measured range" and far.cpu_s == pytest.approx(100.0)
    assert "extrapolated" in far.text()
    below = _sphere.cost_at_error(cpu, [0.001 * c**-0.5 for c in cpu], 0.01)  # already below at 1 CPU-s
    assert below.how.startswith("extrapolated") and below.cpu_s < 1.0


def test_cost_at_error_rejects_curves_it_cannot_read():
    with pytest.raises(ValueError, match="two"):
        _sphere.cost_at_error([1.0], [0.1])
    with pytest.raises(ValueError, match="does not fall"):
        _sphere.cost_at_error([1.0, 2.0], [0.1, 0.2])
    with pytest.raises(ValueError, match="finite and above 0"):
        _sphere.cost_at_error([1.0, 0.0], [0.1, 0.05])


# --------------------------------------------------------------------------- pointsss's model, exactly


@pytest.mark.parametrize("profile", [Dipole((0.032, 0.17, 0.48), (0.74, 0.88, 1.01), 1.0),
                                     Burley((0.4, 0.6, 0.8), (1.0, 2.0, 3.0))], ids=["dipole", "burley"])
def test_exact_exitance_on_a_huge_uniformly_lit_sphere_is_the_plane_total(profile):
    big = SphereScene(radius_mm=5000.0, half_width_mm=5100.0, light="dome")
    m = _sphere.exact_exitance(profile, big, np.array([0.0, 1.0]))
    e = _sphere.dome_irradiance(big)
    assert e == pytest.approx(math.pi)  # eta 1: no Fresnel
    np.testing.assert_allclose(m / (e * profile.total_reflectance()), 1.0, atol=3e-4)  # culling radius: 1e-4


def test_exact_exitance_converges_and_falls_toward_the_terminator():
    profile = Dipole((0.032, 0.17, 0.48), (0.74, 0.88, 1.01), 1.0)
    scene = SphereScene()
    th = np.radians([0.0, 30.0, 60.0, 89.0])
    a = _sphere.exact_exitance(profile, scene, th)
    b = _sphere.exact_exitance(profile, scene, th, psi_nodes=384, gamma_intervals=96, gauss_nodes=12)
    np.testing.assert_allclose(a, b, rtol=1e-4)
    assert np.all(np.diff(a, axis=0) < 0)
    assert np.all(a[-1] > 0)  # light carried past the lit points


def test_dome_irradiance_with_fresnel_is_the_hemispherical_transmittance():
    from pointsss.lighting.fresnel import fresnel_transmittance_hemispherical

    scene = SphereScene(eta=1.3, light="dome", intensity=1.0)
    assert _sphere.dome_irradiance(scene) == pytest.approx(math.pi * float(fresnel_transmittance_hemispherical(1.3)),
                                                           rel=1e-6)


def test_stage_carries_the_scene_and_the_named_profile_kind(tmp_path):
    from pxr import Usd, UsdGeom

    from pointsss.scene.camera import resolve_camera

    scene = SphereScene(eta=1.3, light="dome", resolution=32)
    stage_path = _sphere.write_stage(scene, tmp_path / "s.usda", "burley", n_lat=12, n_lon=24)
    stage = Usd.Stage.Open(str(stage_path))
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.001)
    assert stage.GetPrimAtPath("/World/Dome").IsValid() and not stage.GetPrimAtPath("/World/Sun").IsValid()
    cam = resolve_camera(stage, 1.0)
    assert cam.projection == "orthographic"
    profile = _sphere.stage_profile(stage_path)
    assert profile.kind == "burley" and profile.eta == pytest.approx(1.3)
    dipole = _sphere.stage_profile(_sphere.write_stage(SphereScene(), tmp_path / "d.usda", "dipole", n_lat=12,
                                                       n_lon=24))
    np.testing.assert_allclose(dipole.sigma_a, _sphere.SKIN1_SIGMA_A_MM, rtol=1e-6)  # per mm, in mm units


def test_pointsss_flow_matches_the_exact_quadrature_of_its_model(tmp_path):
    """The reference bench_peer scores pointsss against is pointsss's own model: the real bake and
    evaluation on the sphere land on it to well under the 1 % the bench looks for."""
    scene = SphereScene(resolution=32)
    stage = _sphere.write_stage(scene, tmp_path / "sphere.usda", "dipole")
    run = _sphere.bake_and_evaluate(stage, tmp_path, "t", scene)
    exact = _sphere.exact_image(_sphere.stage_profile(stage), scene)
    mask = _sphere.inside_mask(scene)
    assert run["points"] > 5000 and run["cpu_s"] > 0 and run["core_cpu_s"] > 0
    assert _sphere.relative_rmse(run["image"], exact, mask).max() < 0.008
    assert np.all(run["alpha"][mask] == 1.0)


def test_bench_scripts_name_an_unknown_profile_kind(capsys):
    module = load_script(BENCH / "bench_profile_truth.py", "pointsss_bench_truth")
    with pytest.raises(SystemExit, match="profile kind\\(s\\) gaussian unknown to pointsss"):
        module.main(["--profiles", "dipole", "gaussian"])


# --------------------------------------------------------------------------- with Mitsuba, where it is installed


def test_mitsuba_renders_the_sphere_lit_and_nothing_around_it():
    pytest.importorskip("mitsuba")
    mi = _mitsuba.import_mitsuba("scalar_rgb")
    scene = SphereScene(resolution=16)
    r = _mitsuba.render(mi, scene, 8, pass_spp=4)
    assert r.spp == 8 and r.cpu_s > 0
    mask = _sphere.inside_mask(scene)
    assert np.all(r.image[mask].mean(axis=0) > 0)
    assert r.image[0, 0].sum() == 0.0  # a corner ray misses the sphere: no light there


def test_cost_at_error_follows_the_swept_setting_where_cpu_is_not_monotone():
    # a start-up floor: the sparsest cloud cost a little more CPU than the next one, by timing noise
    density = [0.125, 0.25, 0.5, 1.0]
    cpu = [4.39, 4.22, 6.62, 7.34]
    err = [0.0174, 0.0103, 0.0051, 0.0037]
    by_density = _sphere.cost_at_error(cpu, err, 0.01, sweep=density)
    assert by_density.how == "interpolated"
    assert 4.22 < by_density.cpu_s < 4.5  # between 0.25 and 0.5 per mfp, near 0.25
    by_cpu = _sphere.cost_at_error(cpu, err, 0.01)
    assert by_cpu.cpu_s > by_density.cpu_s  # ordered by CPU, it brackets across the wrong pair
