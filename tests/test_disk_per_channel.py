"""The disk radius per channel (alpha_rule "channel", the default): each channel's local term
against quadrature, constant irradiance per channel, spheres and planes at 1/24 of the density
against the plain method at full density, the old single radius, bad settings, and the study's
per-channel verdict."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate

from pointsss import Dipole, Integrator, PointCloud
from pointsss.errors import InputError
from pointsss.integrator import CANDIDATE_TOP, DEFAULT_CANDIDATES, DEFAULT_DISK_SCALE

#: Jensen et al. 2001, per mm: sigma_s', sigma_a (R, G, B); eta 1.3
MEDIA = {
    "skin1": ((0.74, 0.88, 1.01), (0.032, 0.17, 0.48)),
    "skin2": ((1.09, 1.59, 1.79), (0.013, 0.070, 0.145)),
    "marble": ((2.19, 2.62, 3.00), (0.0021, 0.0041, 0.0071)),
    "ketchup": ((0.18, 0.07, 0.03), (0.061, 0.97, 1.45)),
}
RADIUS = 20.0  # mm
LIGHT = np.array([1.0, 0.0, 0.0])
FULL = 60000  # points on the sphere at full density; the sparse cloud has 1/24 of them
FRACTION = 24


def medium(name: str) -> Dipole:
    sigma_s_prime, sigma_a = MEDIA[name]
    return Dipole(sigma_a, sigma_s_prime, 1.3)


def ups(m: int) -> np.ndarray:
    return np.tile([0.0, 0.0, 1.0], (m, 1))


def jittered_plane(spacing: float, half: float, rng: np.random.Generator) -> np.ndarray:
    n = int(math.ceil(half / spacing))
    g = np.arange(-n, n + 1) * spacing
    x, y = np.meshgrid(g, g)
    p = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    p[:, :2] += rng.uniform(-0.5, 0.5, (len(p), 2)) * spacing
    return p


def plane_cloud(profile: Dipole, spacing: float, rng, irradiance=(1.0, 1.0, 1.0)) -> PointCloud:
    p = jittered_plane(spacing, float(np.max(profile.radius())) + 4 * spacing, rng)
    return PointCloud(p, ups(len(p)), np.full(len(p), spacing * spacing), np.tile(irradiance, (len(p), 1)))


def fibonacci_sphere(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A spherical Fibonacci lattice, randomly rotated, each point jittered by up to half a spacing."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = math.pi * (1.0 + math.sqrt(5.0)) * i
    v = np.column_stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z])
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    v = v @ q.T
    t = np.cross(v, rng.normal(size=(n, 3)))
    t /= np.linalg.norm(t, axis=1)[:, None]
    v += t * (0.5 * math.sqrt(4 * math.pi / n) * np.sqrt(rng.uniform(size=n)))[:, None]
    v /= np.linalg.norm(v, axis=1)[:, None]
    return v * RADIUS, v


def sphere_reference(profile: Dipole, cos_theta: np.ndarray) -> np.ndarray:
    """Eq. (1) over the whole sphere under E = max(0, n.l), exactly: about any point of a sphere
    dA = r dr dphi (r the chord), and Int max(0, a + b cos phi) dphi = 2 (a phi0 + b sin phi0)."""
    grid = np.linspace(-1.0, 1.0, 801)
    th0 = np.arccos(grid)
    r_max = min(2 * RADIUS, 1.5 * float(np.max(profile.radius())))
    edges = np.concatenate([[0.0], np.geomspace(1e-4 * r_max, r_max, 400)])
    x, w = np.polynomial.legendre.leggauss(8)
    lo, hi = edges[:-1, None], edges[1:, None]
    r = (0.5 * (hi - lo) * x + 0.5 * (hi + lo)).ravel()
    wr = (0.5 * (hi - lo) * w).ravel()
    psi = 2 * np.arcsin(np.clip(r / (2 * RADIUS), 0, 1))
    a = np.cos(th0)[:, None] * np.cos(psi)
    b = np.sin(th0)[:, None] * np.sin(psi)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(b > 0, -a / np.where(b > 0, b, 1.0), np.where(a > 0, -np.inf, np.inf))
    phi0 = np.arccos(np.clip(ratio, -1, 1))
    table = (2 * (a * phi0 + b * np.sin(phi0)) * (wr * r)) @ np.asarray(profile.rd(r))
    return np.stack([np.interp(cos_theta, grid, table[:, c]) for c in range(3)], axis=1)


def rel_rms(m: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Per channel: RMS of the error over the RMS of the reference."""
    return np.sqrt(np.mean((m - ref) ** 2, axis=0) / np.mean(ref**2, axis=0))


def lit_sphere(n: int, rng) -> PointCloud:
    p, nrm = fibonacci_sphere(n, rng)
    return PointCloud(p, nrm, np.full(n, 4 * math.pi * RADIUS**2 / n), np.clip(nrm @ LIGHT, 0, None)[:, None] * np.ones(3))


def sphere_queries(m: int, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    v = rng.normal(size=(4 * m, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    v = v[v @ LIGHT > -0.3][:m]  # the lit side and a band past the terminator
    return v * RADIUS, v, np.clip(v @ LIGHT, 0, None)[:, None] * np.ones(3)


# ------------------------------------------------------------------ the local term, channel by channel


def test_each_channels_local_term_is_its_own_radius_closed_form_and_matches_quadrature() -> None:
    prof = medium("skin1")
    rng = np.random.default_rng(3)
    cloud = lit_sphere(FULL // FRACTION, rng)
    q, n, ex = sphere_queries(40, rng)
    # eq. (2)'s constant-E local term (the curvature correction: tests/test_channel_choice.py)
    t = Integrator(cloud, prof, curvature=False).exitance_terms(q, n, ex)
    assert np.all(t["alpha"] > 0)
    # the channels do not all share one radius: red's mean free path is 5x blue's
    assert np.any(t["alpha"][:, 0] != t["alpha"][:, 2])
    for c in range(3):
        table = np.asarray(prof.local_term(t["alpha"][:, c]))[:, c]
        # E(x) reaches the core as float32
        np.testing.assert_allclose(t["local"][:, c], ex[:, c].astype(np.float32) * table, rtol=1e-12, atol=0)
    # the table against 2 pi Int_0^alpha (1 - w(r/alpha)) Rd(r) r dr, smoothstep w
    for row in range(0, 40, 8):
        for c in range(3):
            a = float(t["alpha"][row, c])

            def f(r: float) -> float:
                s = r / a
                return 2 * math.pi * (1 - s * s * (3 - 2 * s)) * float(prof.rd([r])[0, c]) * r

            ref = integrate.quad(f, 0, a, points=[min(a, 0.1 * float(prof.mfp[c]))], limit=400, epsrel=1e-10)[0]
            assert float(prof.local_term([a])[0, c]) == pytest.approx(ref, rel=1e-3), (row, c, a)


def test_constant_irradiance_gives_e_times_the_total_per_channel() -> None:
    # coloured light, so that a channel mixed up with another shows
    e = np.array([0.3, 1.0, 2.5])
    for name in ("skin1", "ketchup"):
        prof = medium(name)
        rng = np.random.default_rng(5)
        h = 0.42 * float(np.min(prof.mfp)) * math.sqrt(FRACTION)
        cloud = plane_cloud(prof, h, rng, e)
        q = np.column_stack([rng.uniform(-2 * h, 2 * h, (300, 2)), np.zeros(300)])
        t = Integrator(cloud, prof).exitance_terms(q, ups(300), np.tile(e, (300, 1)))
        exact = e * np.asarray(prof.total_reflectance())
        err = np.sqrt(np.mean((t["exitance"] / exact - 1) ** 2, axis=0))
        assert np.all(err < 0.003), (name, err)
        # nothing varies inside any disk: every channel takes its largest candidate radius (or 3x its
        # profile's radius, beyond which a larger disk changes nothing)
        top = DEFAULT_DISK_SCALE * CANDIDATE_TOP * t["scale"][:, None]
        cap = np.maximum(top * 2.0 ** (1 - DEFAULT_CANDIDATES), 3 * np.asarray(prof.radius())[None, :])
        np.testing.assert_allclose(t["alpha"], np.minimum(top, cap), rtol=1e-12)
    # far below the spacing, every channel's disk holds all of its profile: M = E x total exactly
    prof = Dipole.from_albedo_mfp([0.3, 0.6, 0.9], [1e-3, 2e-3, 4e-3])
    cloud = plane_cloud(prof, 1.0, np.random.default_rng(6), e)
    q = np.column_stack([np.random.default_rng(7).uniform(-3, 3, (50, 2)), np.zeros(50)])
    got = Integrator(cloud, prof).exitance(q, ups(50), np.tile(e, (50, 1)))
    np.testing.assert_allclose(got, np.tile(e * np.asarray(prof.total_reflectance()), (50, 1)), rtol=1e-4)


def test_the_scale_rule_keeps_one_radius_for_every_channel() -> None:
    prof = medium("skin1")
    rng = np.random.default_rng(8)
    cloud = lit_sphere(FULL // FRACTION, rng)
    q, n, ex = sphere_queries(100, rng)
    t = Integrator(cloud, prof, alpha_rule="scale").exitance_terms(q, n, ex)
    dist, _ = cloud.knn(q, 10)
    np.testing.assert_allclose(t["scale"], dist[:, -1])
    np.testing.assert_allclose(t["alpha"], DEFAULT_DISK_SCALE * dist[:, -1:] * np.ones(3))
    assert Integrator(cloud, prof, alpha_rule="scale").settings()["alpha_rule"] == "scale"


def test_a_disk_reaching_off_the_surface_is_not_taken() -> None:
    # a patch smaller than the largest candidate disk (mfp far above it: Rd is flat): near its
    # edge the cloud covers only part of that disk, whose local term would count surface that
    # is not there
    from test_core_inputs import patch_integral

    rng = np.random.default_rng(2)
    prof = Dipole.from_albedo_mfp([0.3, 0.6, 0.9], 1000.0)
    p = jittered_plane(1.0, 19.5, rng)  # 41 x 41 unit cells: the patch is [-20.5, 20.5]^2
    cloud = PointCloud(p, ups(len(p)), np.ones(len(p)), np.ones((len(p), 3)))
    q = np.column_stack([rng.uniform(-18, 18, (60, 2)), np.zeros(60)])
    t = Integrator(cloud, prof).exitance_terms(q, ups(60), np.ones((60, 3)))
    top = DEFAULT_DISK_SCALE * CANDIDATE_TOP * t["scale"]
    near = 20.5 - np.max(np.abs(q[:, :2]), axis=1) < 0.25 * top
    assert near.sum() > 10 and np.all(t["alpha"][near] < top[near, None])
    np.testing.assert_allclose(t["exitance"], patch_integral(prof, q, 20.5), rtol=0.02)


# ------------------------------------------------------------------ 1/24 of the density against the plain method


def _sphere_errors(name: str, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    prof = medium(name)
    rng = np.random.default_rng(seed)
    q, n, ex = sphere_queries(1500, rng)
    ref = sphere_reference(prof, n @ LIGHT)
    plain = rel_rms(Integrator(lit_sphere(FULL, rng), prof, disk=False).exitance(q, n, ex), ref)
    sparse = lit_sphere(FULL // FRACTION, rng)
    new = rel_rms(Integrator(sparse, prof).exitance(q, n, ex), ref)
    old = rel_rms(Integrator(sparse, prof, alpha_rule="scale").exitance(q, n, ex), ref)
    return plain, new, old


#: ketchup's red (mfp 4.8 mm on a 20 mm sphere) is at 0.91-1.09x the plain method's error over seeds: the
#: local term's curvature bias at the radius its noise needs (docs/defaults.md, "Per-channel disk radius")
SPHERE_LIMIT = {"ketchup": (1.1, 1.0, 1.0)}


@pytest.mark.parametrize("name", list(MEDIA))
def test_a_sphere_at_1_24_of_the_density_is_within_the_plain_method_at_full_density(name: str) -> None:
    plain, new, old = _sphere_errors(name, 11)
    assert np.all(new <= plain * np.asarray(SPHERE_LIMIT.get(name, (1.0, 1.0, 1.0)))), (name, new, plain)
    # and better than one radius for every channel where that one was off
    assert np.all(new <= np.maximum(old, plain)), (name, new, old)


@pytest.mark.parametrize("name", list(MEDIA))
def test_a_plane_at_1_24_of_the_density_is_within_the_plain_method_at_full_density(name: str) -> None:
    prof = medium(name)
    rng = np.random.default_rng(12)
    h = 0.42 * float(np.min(prof.mfp))
    exact = np.asarray(prof.total_reflectance())
    w = max(2 * h, 0.05 * float(np.max(prof.radius())))
    q = np.column_stack([rng.uniform(-w, w, (1500, 2)), np.zeros(1500)])
    ones = np.ones((1500, 3))
    plain = rel_rms(Integrator(plane_cloud(prof, h, rng), prof, disk=False).exitance(q, ups(1500), ones), exact)
    new = rel_rms(Integrator(plane_cloud(prof, h * math.sqrt(FRACTION), rng), prof).exitance(q, ups(1500), ones),
                  exact)
    assert np.all(new <= plain), (name, new, plain)


# ------------------------------------------------------------------ invariance and bad settings


def test_a_point_gets_the_same_bits_in_any_batch_and_with_any_thread_count() -> None:
    prof = medium("skin2")
    rng = np.random.default_rng(9)
    cloud = lit_sphere(6000, rng)
    q, n, ex = sphere_queries(600, rng)
    whole = Integrator(cloud, prof, threads=2).exitance_terms(q, n, ex)
    part = np.arange(0, 600, 7)[::-1]
    alone = Integrator(cloud, prof, threads=1).exitance_terms(q[part], n[part], ex[part])
    for key in ("exitance", "local", "global", "alpha", "scale", "residual_mean", "gradient"):
        assert np.array_equal(whole[key][part], alone[key]), key


def test_bad_rule_and_candidates_are_clear_errors() -> None:
    prof = medium("skin1")
    cloud = lit_sphere(500, np.random.default_rng(1))
    with pytest.raises(InputError, match="alpha_rule must be one of"):
        Integrator(cloud, prof, alpha_rule="per-channel")
    for bad in (0, 5, 2.5, True, "4"):
        with pytest.raises(InputError, match="candidates must be an integer from 1 to"):
            Integrator(cloud, prof, candidates=bad)


# ------------------------------------------------------------------ the study's per-channel verdict


def test_the_study_verdict_says_yes_or_no_per_channel() -> None:
    from pointsss.shot.study import error_summary, render_study_table, verdict

    ref = np.ones((4, 4, 3))
    img = ref * np.array([1.01, 1.0, 1.0])  # R 1 % off
    mask = np.ones((4, 4), bool)
    e = error_summary(img, ref, mask)
    assert e["channels"] == pytest.approx([0.01, 0.0, 0.0])
    rows = []
    for d, disk, ch in ((1.0, False, [0.010, 0.010, 0.030]), (1 / 12, True, [0.012, 0.005, 0.004])):
        rmse = float(np.sqrt(np.mean(np.square(ch))))
        rows.append({"label": f"d={d:g} {'disk' if disk else 'plain'}", "density": d, "disk": disk,
                     "max_solid_angle": None, "samples": int(1200 * d), "bake_s": 1.0, "evaluate_s": 1.0,
                     "bytes_on_disk": 1000, "total_s": 2.0, "flicker": None, "pareto": True,
                     "error": {"rel_rmse": rmse, "p99": rmse, "max": rmse, "pixels": 10, "channels": ch}})
    v = verdict(rows)
    pc = v["per_channel"]
    assert v["answer"] is True and pc["answer"] is False
    assert pc["channels"] == {"R": False, "G": True, "B": True}
    assert pc["text"].startswith("VERDICT per channel: relative RMSE R / G / B 1.20 / 0.50 / 0.40 %")
    assert "R NO G YES B YES" in pc["text"] and "not within in R" in pc["text"]
    record = {"reference": {"density_factor": 12, "samples": 14400, "bake_s": 1, "evaluate_s": 1, "bytes_on_disk": 1,
                            "max_solid_angle": 0.005}, "settings": rows, "stage": "s.usda", "frame": 1.0}
    assert "1.2 / 0.5 / 0.4 %" in render_study_table(record, rich_terminal=False)
    # records without per-channel errors (older studies) keep their one verdict
    for r in rows:
        del r["error"]["channels"]
    assert "per_channel" not in verdict(rows)


def test_pointsss_study_prints_and_records_the_per_channel_verdict(tmp_path) -> None:
    import json
    import subprocess
    import sys
    from pathlib import Path

    from test_study_sweep import _tiny_stage

    from pointsss.schema import validate

    stage = _tiny_stage(tmp_path / "edge.usda")
    out = tmp_path / "study"
    exe = Path(sys.executable).with_name("pointsss")
    proc = subprocess.run([str(exe), "study", stage, "--frame", "1", "--out", str(out), "--spacing", "1.0",
                           "--reference-density", "12", "--densities", "1,1/12", "--reference-max-solid-angle", "0.01"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    record = json.loads((out / "study.json").read_text())
    validate(record, "Study", what="study record")
    pc = record["verdict"]["per_channel"]
    rows = {r["label"]: r for r in record["settings"]}
    disk, plain = rows[record["verdict"]["disk_setting"]], rows[record["verdict"]["plain_setting"]]
    assert pc["channels"] == {n: d <= p for n, d, p in zip("RGB", disk["error"]["channels"], plain["error"]["channels"])}
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("VERDICT per channel: ")]
    assert lines == [pc["text"]]
    assert "R / G / B" in proc.stdout and pc["text"].split(":")[0] in (out / "study.html").read_text()


def test_a_channel_without_transport_keeps_e_times_its_albedo_and_widens_no_disk() -> None:
    from pointsss import Burley

    prof = Burley([0.4, 0.5, 0.6], [0.0, 1.0, 2.0])  # red leaves where it entered
    rng = np.random.default_rng(4)
    e = np.array([0.7, 1.0, 1.3])
    cloud = plane_cloud(prof, 0.5, rng, e)
    q = np.column_stack([rng.uniform(-1, 1, (40, 2)), np.zeros(40)])
    t = Integrator(cloud, prof).exitance_terms(q, ups(40), np.tile(e, (40, 1)))
    np.testing.assert_allclose(t["exitance"][:, 0], e[0] * 0.4, rtol=1e-6)
    np.testing.assert_allclose(t["alpha"][:, 0], DEFAULT_DISK_SCALE * t["scale"])
    assert np.all(t["alpha"][:, 1:] >= t["alpha"][:, :1])
