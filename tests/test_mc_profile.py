"""The random walk (pointsss.random_walk) and the mc profile tabulated from it (pointsss.MonteCarlo).

Closed forms against numerical references (Chandrasekhar's H-function), normalisation of the walk, the
table and the integrator, the samplers' statistics, determinism, and the hard and bad inputs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import integrate, stats

from pointsss import Burley, Dipole, Integrator, MonteCarlo, PointCloud, profile_from_dict
from pointsss import mc_table, random_walk
from pointsss.errors import InputError
from pointsss.profile_table import ProfileTable, table_of_profile
from pointsss.scene.materials import SSSMaterial

SIGMAS = 3.0


def chandrasekhar_h(mu: float, albedo: float) -> float:
    """H(mu) of isotropic scattering by its closed-form integral (Chandrasekhar 1950, ch. V):
    ln H(mu) = -(mu / pi) Int_0^inf ln(1 - albedo atan(x) / x) / (1 + mu^2 x^2) dx."""
    def f(x: float) -> float:
        t = 1.0 - albedo * (math.atan(x) / x if x > 0 else 1.0)
        return math.log(t) / (1.0 + mu * mu * x * x)

    # ln(1 - albedo + albedo x^2 / 3) is near-singular at x = 0 as the albedo nears 1: split there
    val = sum(integrate.quad(f, a, b, limit=500)[0] for a, b in ((0.0, 1e-3), (1e-3, 1.0), (1.0, math.inf)))
    return math.exp(-mu / math.pi * val)


def exact_total(albedo: float) -> float:
    """A(mu0 = 1) = 1 - H(1) sqrt(1 - albedo): the total diffuse reflectance at normal incidence, eta 1."""
    return 1.0 - chandrasekhar_h(1.0, albedo) * math.sqrt(1.0 - albedo)


def test_h_function_reference_values():
    # conservative scattering: H(1) = 2.9078 (Chandrasekhar 1950, table XI)
    assert chandrasekhar_h(1.0, 1.0 - 1e-12) == pytest.approx(2.9078, abs=2e-3)
    # its zeroth moment: Int_0^1 H dmu = (2 / albedo)(1 - sqrt(1 - albedo))
    x, w = np.polynomial.legendre.leggauss(48)
    for albedo in (0.5, 0.99):
        moment = sum(0.5 * wi * chandrasekhar_h(0.5 * (xi + 1.0), albedo) for xi, wi in zip(x, w))
        assert moment == pytest.approx(2.0 / albedo * (1.0 - math.sqrt(1.0 - albedo)), rel=1e-6)


# --- closed form vs numerical reference ------------------------------------------------------------------

@pytest.mark.parametrize("albedo", [0.2, 0.8, 0.99, 0.999])
def test_total_reflectance_is_chandrasekhars(albedo):
    w = random_walk.simulate(albedo, 200_000, seed=7)
    assert abs(w.total - exact_total(albedo)) < SIGMAS * w.total_stderr, (w.total, exact_total(albedo))


@pytest.mark.parametrize("mu0", [0.5, 0.26])
def test_oblique_total_reflectance_is_chandrasekhars(mu0):
    # A(mu0) = 1 - H(mu0) sqrt(1 - albedo): more light comes back from a grazing beam
    albedo = 0.8
    w = random_walk.simulate(albedo, 200_000, seed=9, incidence_cosine=mu0)
    exact = 1.0 - chandrasekhar_h(mu0, albedo) * math.sqrt(1.0 - albedo)
    assert abs(w.total - exact) < SIGMAS * w.total_stderr, (w.total, exact)


@pytest.mark.parametrize("albedo", [0.05, 0.5, 0.9])
def test_single_scattering_total_is_closed_form(albedo):
    # once scattered at depth z, out along mu: Int_0^1 (albedo / 2) mu / (1 + mu) dmu = (albedo / 2)(1 - ln 2)
    w = random_walk.simulate(albedo, 200_000, seed=3)
    expected = 0.5 * albedo * (1.0 - math.log(2.0))
    err = math.sqrt(expected * (1.0 - expected) / w.photons)
    assert abs(w.total_single - expected) < SIGMAS * err


def test_exit_cosine_follows_h_function():
    # leaving radiance under normal incidence ~ H(mu) / (1 + mu) (Chandrasekhar): the exit cosine's
    # density (flux, so times mu) is mu H(mu) / (1 + mu), normalised
    albedo, bins = 0.9, 10
    w = random_walk.simulate(albedo, 400_000, seed=5, angle_bins=bins)
    edges = np.linspace(0.0, 1.0, bins + 1)
    dens = [integrate.quad(lambda m: m * chandrasekhar_h(m, albedo) / (1.0 + m), a, b)[0]
            for a, b in zip(edges[:-1], edges[1:])]
    expected = np.array(dens) / sum(dens) * w.angle.sum()
    chi2 = float(np.sum((w.angle - expected) ** 2 / expected))
    assert chi2 < stats.chi2.ppf(0.999, bins - 1), chi2


# --- normalisation ---------------------------------------------------------------------------------------

def test_albedo_one_conserves_energy():
    w = random_walk.simulate(1.0, 2_000, seed=11, max_collisions=10_000_000)
    assert w.absorbed == 0
    assert w.exited + w.lost == w.photons
    assert w.lost <= 0.01 * w.photons  # walks longer than 1e7 collisions are that rare
    assert w.total >= 0.99


def test_binned_rd_integrates_to_simulated_total():
    w = random_walk.simulate(0.9, 50_000, seed=2)
    binned = float(np.sum(w.rd * w.area)) + (w.beyond_single + w.beyond_multiple) / w.photons
    assert binned == pytest.approx(w.total, rel=1e-12)
    assert w.total_single + w.total_multiple == pytest.approx(w.total, rel=1e-12)


def test_table_integrates_to_its_simulated_totals():
    shapes = mc_table.shapes_for(1.0)
    rec = mc_table.table_record(1.0)
    for j, node in enumerate(rec["nodes"]):
        assert shapes.integral(j) == pytest.approx(node["total"], rel=0.01), node["alpha"]


def test_table_totals_are_chandrasekhars():
    for node in mc_table.table_record(1.0)["nodes"]:
        assert abs(node["total"] - exact_total(node["alpha"])) < SIGMAS * node["total_stderr"] + 1e-12


def test_profile_total_and_local_term_reach_the_albedo():
    p = MonteCarlo((0.2, 0.6, 0.95), (0.5, 1.0, 2.0))
    np.testing.assert_allclose(p.total_reflectance(), [0.2, 0.6, 0.95], rtol=1e-12)
    np.testing.assert_allclose(p.local_term([np.inf], weight="none")[0], [0.2, 0.6, 0.95], rtol=1e-9)
    # the quadrature of Rd 2 pi r dr agrees with the stated total
    r = np.geomspace(1e-6, 1e3, 40001)
    f = p.rd(r) * 2 * np.pi * r[:, None]
    np.testing.assert_allclose(integrate.trapezoid(f, r, axis=0), [0.2, 0.6, 0.95], rtol=2e-3)


def _plane(spacing: float, half: float) -> np.ndarray:
    g = np.arange(-half, half + spacing / 2, spacing)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)


def test_plane_under_uniform_light_gives_total_times_irradiance():
    prof = MonteCarlo((0.3, 0.6, 0.8), (0.02, 0.03, 0.04))
    assert prof.max_radius < 2.5  # the plane reaches beyond the profile from every query
    spacing = 0.015
    pts = _plane(spacing, 3.0)
    n = len(pts)
    up = np.tile((0.0, 0.0, 1.0), (n, 1))
    cloud = PointCloud(pts, up, np.full(n, spacing**2), np.full((n, 3), 2.0))
    q = np.array([[0.0, 0.0, 0.0], [0.31, -0.17, 0.0]])
    e = np.full((2, 3), 2.0)
    m = Integrator(cloud, prof).exitance(q, np.tile((0.0, 0.0, 1.0), (2, 1)), e)
    np.testing.assert_allclose(m, np.tile(2.0 * prof.total_reflectance(), (2, 1)), rtol=0.01)
    # per point (the textured path): the same albedo and mfp in every point give the same answer
    mv = Integrator(cloud, prof).exitance_terms(q, np.tile((0.0, 0.0, 1.0), (2, 1)), e,
                                                albedo=np.tile(prof.albedo, (2, 1)),
                                                mfp=np.tile(prof.mfp, (2, 1)))["exitance"]
    np.testing.assert_allclose(mv, m, rtol=1e-3)


def test_per_point_table_matches_the_profile():
    table = ProfileTable("mc", 1.0)
    for a in (0.0, 0.01, 0.3, 0.77, 0.95, 0.999):
        p = MonteCarlo(a, 1.5) if a > 0 else MonteCarlo(1e-9, 1.5)
        r = np.geomspace(1e-3, 50, 60)
        got = table.rd(r, (a,) * 3, (1.5,) * 3)
        ref = p.rd(r) * (a / p.albedo[0] if a > 0 else 0.0)
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-300)


def test_profile_is_monotone_in_r():
    for a in (0.01, 0.3, 0.8, 0.99, 0.999):
        rd = MonteCarlo(a, 1.0).rd(np.geomspace(1e-5, 1e4, 3000))[:, 0]
        assert np.all(np.diff(rd) <= 0.0), a


def test_profile_is_close_to_the_walk():
    # the table's shape reproduces the simulator's Rd (a fresh seed) where it has photons
    alpha = 0.9
    w = random_walk.simulate(alpha, 1_000_000, seed=99)
    total = float(mc_table.total_from_alpha(np.array([alpha]), 1.0)[0])
    p = MonteCarlo(total, 1.0)
    keep = (w.single + w.multiple >= 5000) & (w.edges[:-1] >= 0.01)
    r = np.sqrt(w.edges[:-1] * w.edges[1:])[keep]
    ratio = p.rd(r)[:, 0] / w.rd[keep]
    assert np.sqrt(np.mean((ratio - 1.0) ** 2)) < 0.03


# --- the samplers ----------------------------------------------------------------------------------------

def test_free_paths_follow_exp():
    s = random_walk.sample_free_paths(100_000, seed=1)
    assert stats.kstest(s, "expon").pvalue > 1e-3
    assert s.min() > 0.0 and np.all(np.isfinite(s))


def test_isotropic_directions_are_uniform():
    d = random_walk.sample_directions(100_000, g=0.0, seed=4)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-12)
    assert stats.kstest(d[:, 2], stats.uniform(-1, 2).cdf).pvalue > 1e-3  # cos theta uniform in [-1, 1]
    phi = np.arctan2(d[:, 1], d[:, 0])
    assert stats.kstest(phi, stats.uniform(-np.pi, 2 * np.pi).cdf).pvalue > 1e-3


def test_henyey_greenstein_directions():
    g = 0.6
    c = random_walk.sample_directions(100_000, g=g, seed=8)[:, 2]

    def cdf(mu):
        # Int_-1^mu (1 - g^2) / (2 (1 + g^2 - 2 g m)^1.5) dm
        return (1 - g * g) / (2 * g) * (1 / np.sqrt(1 + g * g - 2 * g * mu) - 1 / (1 + g))

    assert stats.kstest(c, cdf).pvalue > 1e-3
    assert c.mean() == pytest.approx(g, abs=0.01)


def test_walk_is_deterministic_per_seed_and_thread_count():
    a = random_walk.simulate(0.95, 30_000, seed=12, angle_bins=8, threads=1)
    b = random_walk.simulate(0.95, 30_000, seed=12, angle_bins=8, threads=2)
    c = random_walk.simulate(0.95, 30_000, seed=12, angle_bins=8, threads=7)
    for x in (b, c):
        np.testing.assert_array_equal(a.single, x.single)
        np.testing.assert_array_equal(a.multiple, x.multiple)
        np.testing.assert_array_equal(a.angle, x.angle)
        assert (a.absorbed, a.collisions) == (x.absorbed, x.collisions)
    d = random_walk.simulate(0.95, 30_000, seed=13, threads=2)
    assert not np.array_equal(a.multiple, d.multiple)


def test_vendored_table_is_reproducible_from_its_seed():
    rec = mc_table.table_record(1.0)
    node = next(n for n in rec["nodes"] if n["alpha"] == 0.3)
    w = random_walk.simulate(0.3, node["photons"], rec["seed"], angle_bins=mc_table.ANGLE_BINS, threads=2)
    row = mc_table.node_from_walk(w)
    assert row["log_rd"] == node["log_rd"]
    assert row["total"] == node["total"]
    assert rec["command"].startswith("python tools/make_mc_profile_table.py")


# --- refractive boundary ---------------------------------------------------------------------------------

def test_fresnel_boundary_reflects_more_back():
    matched = random_walk.simulate(0.9, 100_000, seed=6)
    glass = random_walk.simulate(0.9, 100_000, seed=6, eta=1.5)
    # internal reflection sends light back into an absorbing medium: less leaves
    assert glass.total < matched.total - 10 * matched.total_stderr


def test_fresnel_exit_reflectance_limits():
    from pointsss import _core

    assert _core.fresnel_exit_reflectance(1.0, 1.5) == pytest.approx(0.04)
    assert _core.fresnel_exit_reflectance(0.5, 1.5) == 1.0  # beyond the critical angle
    assert _core.fresnel_exit_reflectance(0.3, 1.0) == pytest.approx(0.0, abs=1e-15)


# --- hard cases ------------------------------------------------------------------------------------------

def test_albedo_zero_and_near_zero():
    w = random_walk.simulate(0.0, 10_000, seed=1)
    assert w.total == 0.0 and w.absorbed == w.photons
    p = MonteCarlo(0.0, 1.0)
    assert np.all(p.rd([0.1, 1.0]) == 0.0)
    tiny = MonteCarlo(1e-6, 1.0)
    assert tiny.total_reflectance()[0] == pytest.approx(1e-6)
    assert np.all(np.isfinite(tiny.rd([1e-3, 1.0, 10.0])))


def test_albedo_near_one():
    p = MonteCarlo(0.999, 1.0)
    assert p.total_reflectance()[0] == pytest.approx(0.999)
    assert p.max_radius > 100.0  # the diffusion length of A = 0.999 runs to ~2000 mfp
    a = float(mc_table.total_from_alpha(np.array([0.999]), 1.0)[0])
    assert a == pytest.approx(exact_total(0.999), abs=2e-3)


@pytest.mark.parametrize("mfp", [1e-12, 1e-3, 1e4, 1e12])
def test_extreme_mean_free_paths_scale(mfp):
    p = MonteCarlo(0.7, mfp)
    unit = MonteCarlo(0.7, 1.0)
    np.testing.assert_allclose(p.rd([0.5 * mfp]), unit.rd([0.5]) / mfp**2, rtol=1e-9)
    np.testing.assert_allclose(p.radius(), unit.radius() * mfp, rtol=1e-9)


def test_mean_free_path_beyond_range_is_refused():
    with pytest.raises(InputError, match="range pointsss evaluates"):
        MonteCarlo(0.7, 1e17)


@pytest.mark.parametrize("albedo,match", [(-0.1, r"albedo\[0\].*-0.1"), (1.0, r"albedo\[0\].*1.0"),
                                          (float("nan"), r"albedo\[0\] is not finite")])
def test_bad_profile_albedo(albedo, match):
    with pytest.raises(InputError, match=match):
        MonteCarlo(albedo, 1.0)


def test_bad_profile_mfp_and_eta():
    with pytest.raises(InputError, match=r"mfp\[1\].*-2"):
        MonteCarlo(0.5, (1.0, -2.0, 1.0))
    with pytest.raises(InputError, match="tabulated for eta"):
        MonteCarlo(0.5, 1.0, eta=1.4)
    with pytest.raises(InputError, match=r"sigma_a\[0\]"):
        MonteCarlo.from_coefficients(0.0, 1.0)


@pytest.mark.parametrize("kw,match", [({"albedo": 1.5}, "albedo .*1.5"), ({"albedo": float("nan")}, "albedo is not finite"),
                                      ({"albedo": -0.2}, "albedo .*-0.2"), ({"photons": 0}, "photons"),
                                      ({"photons": 2.5}, "photons must be an integer"), ({"g": 1.0}, "g .*1.0"),
                                      ({"eta": 0.5}, "eta .*0.5"), ({"seed": -1}, "seed"),
                                      ({"edges": [0.1, 1.0]}, "edges must start at 0"),
                                      ({"incidence_cosine": 0.0}, "incidence_cosine .*0.0")])
def test_bad_walk_inputs(kw, match):
    args = {"albedo": 0.5, "photons": 10, **kw}
    with pytest.raises(InputError, match=match):
        random_walk.simulate(args.pop("albedo"), args.pop("photons"), **args)


# --- every place a profile is accepted -------------------------------------------------------------------

def test_round_trip_through_its_record():
    p = MonteCarlo((0.1, 0.5, 0.9), (0.2, 0.0, 3.0))
    d = json.loads(json.dumps(p.to_dict()))
    assert d["kind"] == "mc"
    q = profile_from_dict(d)
    assert isinstance(q, MonteCarlo) and q == p
    np.testing.assert_array_equal(q.rd([0.3, 1.0]), p.rd([0.3, 1.0]))
    assert list(q.local) == [False, True, False]
    assert table_of_profile(q).kind == "mc"


def test_from_coefficients_matches_its_medium():
    p = MonteCarlo.from_coefficients((0.1, 0.01, 0.001), (0.9, 0.99, 0.999))
    np.testing.assert_allclose(p.mfp, 1.0)
    np.testing.assert_allclose(p.albedo, [exact_total(a) for a in (0.9, 0.99, 0.999)], atol=2e-3)


def test_material_chooses_mc_by_name():
    m = SSSMaterial(source="standard_surface", profile_kind="mc", eta=1.0, albedo=(0.8, 0.5, 0.2),
                    mfp=(1.0, 0.5, 0.25), material_path="/Looks/Skin")
    p = m.make_profile()
    assert isinstance(p, MonteCarlo)
    np.testing.assert_allclose(p.total_reflectance(), [0.8, 0.5, 0.2])
    again = SSSMaterial.from_dict(json.loads(json.dumps(m.to_dict())))
    assert again.make_profile() == p
    phys = SSSMaterial(source="physical", profile_kind="mc", eta=1.0, sigma_a=(0.1, 0.1, 0.1),
                       sigma_s_prime=(0.9, 0.9, 0.9), material_path="/Looks/Wax").make_profile()
    np.testing.assert_allclose(phys.mfp, 1.0)
    with pytest.raises(InputError, match="/Looks/Skin: the mc profile is tabulated for eta"):
        SSSMaterial(source="standard_surface", profile_kind="mc", eta=1.5, albedo=(0.8, 0.5, 0.2),
                    mfp=(1.0, 0.5, 0.25), material_path="/Looks/Skin")


def test_dipole_and_burley_unchanged_by_the_new_kind():
    # the kinds keep their own tables: a MonteCarlo profile built first changes neither
    before = (Dipole.from_albedo_mfp(0.6, 1.0).rd([0.5]), Burley(0.6, 1.0).rd([0.5]))
    MonteCarlo(0.6, 1.0)
    after = (Dipole.from_albedo_mfp(0.6, 1.0).rd([0.5]), Burley(0.6, 1.0).rd([0.5]))
    np.testing.assert_array_equal(before[0], after[0])
    np.testing.assert_array_equal(before[1], after[1])


def test_render_of_a_uniform_plane_with_the_mc_profile(tmp_path):
    """A MaterialX material that names the mc profile, through bake, manifest, tile and frame: an
    infinite, uniformly lit plane shows E x A / pi (eta 1: no Fresnel at either side) x the exit factor."""
    from pointsss.cloud.store import open_cloud
    from pointsss.evaluate.exr import read_exr
    from pointsss.scene import load_scene, open_stage
    from pointsss.shot.render import render
    from scenes import add_camera, add_distant_light, add_plane, add_sss_material, make_stage

    stage = make_stage(tmp_path / "shot.usda")
    mat = add_sss_material(stage, "/World/Looks/SSS", "standard_surface", color=(0.8, 0.5, 0.3),
                           radius=(1.0, 0.5, 0.25), scale=0.04, eta=1.0, profile="mc")
    add_plane(stage, "/World/Plane", 12.0, 1, material=mat)
    add_distant_light(stage, "/World/Sun", direction=(0.0, 0.0, -1.0), intensity=2.0)
    add_camera(stage, "/World/Camera", position=(0.0, 0.0, 10.0))
    stage.GetRootLayer().Save()
    path = str(tmp_path / "shot.usda")
    prof = load_scene(open_stage(path), 1.0).sss_meshes[0].material.make_profile()
    assert isinstance(prof, MonteCarlo) and prof.max_radius < 2.1  # the view's 3.6 plus this stays on the plane
    frames = render(path, "1", tmp_path / "out", tiles=(1, 1), spacing=0.04, camera="/World/Camera",
                    resolution=(12, 8), jobs=1, disk_scale=3.0, k=16, spp=2)
    img = read_exr(frames[0])
    got = np.stack([img.channels[c] for c in "RGB"], -1).reshape(-1, 3)
    # the mc profile's radiance leaves by the half-space's exit distribution (pointsss.hfunction): between
    # its values at the view's widest cosine (corner pixels, about 0.9) and at normal exit
    from pointsss.hfunction import exit_factor

    ends = exit_factor(prof.total_reflectance()[None, :], np.array([[0.9], [1.0]]))
    lambert = 2.0 * prof.total_reflectance() / np.pi
    assert (got >= 0.99 * lambert * ends.min(axis=0)).all() and (got <= 1.01 * lambert * ends.max(axis=0)).all()
    cloud_dir = next((tmp_path / "out").rglob("manifest.json")).parent
    manifest = open_cloud(cloud_dir).manifest
    assert manifest["groups"][0]["profile"]["kind"] == "mc"
