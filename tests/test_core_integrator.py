"""The integrator against closed forms and quadrature (DESIGN §2 checks), the
tree against brute force, and the hard cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate

from pointsss import Burley, Dipole, Integrator, PointCloud, brute_force_exitance

SKIN1 = Dipole((0.032, 0.17, 0.48), (0.74, 0.88, 1.01), 1.3)  # JMLH 2001, per mm
BLUE = 2
UP = (0.0, 0.0, 1.0)


def jittered_plane(spacing: float, half: float, rng: np.random.Generator, jitter: float = 1.0,
                   offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    n = int(math.ceil(half / spacing))
    g = np.arange(-n, n + 1) * spacing
    x, y = np.meshgrid(g, g)
    p = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    p[:, :2] += rng.uniform(-0.5, 0.5, (len(p), 2)) * spacing * jitter
    return p + np.asarray(offset)


def plane_cloud(spacing: float, half: float, rng, irradiance=1.0, offset=(0.0, 0.0, 0.0), **kw) -> PointCloud:
    p = jittered_plane(spacing, half, rng, offset=offset)
    n = len(p)
    e = np.broadcast_to(np.asarray(irradiance, dtype=np.float64), (n, 3)) if np.ndim(irradiance) < 2 else irradiance
    return PointCloud(p, np.tile(UP, (n, 1)), np.full(n, spacing * spacing), e, **kw)


def centre_queries(width: float, m: int, rng, offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    q = np.column_stack([rng.uniform(-width, width, (m, 2)), np.zeros(m)])
    return q + np.asarray(offset)


def rel_rmse(value: np.ndarray, ref: np.ndarray) -> float:
    return float(np.sqrt(np.mean((value / ref - 1.0) ** 2)))


def ups(m: int) -> np.ndarray:
    return np.tile(UP, (m, 1))


@pytest.mark.parametrize("spacing_mfp", [0.25, 0.5, 1.0, 2.0, 4.0])
def test_uniform_plane_matches_closed_form(spacing_mfp: float) -> None:
    rng = np.random.default_rng(7)
    mfp = 1.0 / SKIN1.sigma_tr[BLUE]
    h = spacing_mfp * mfp
    cloud = plane_cloud(h, SKIN1.radius()[BLUE] + 3 * h, rng)
    q = centre_queries(3 * h, 300, rng)
    exact = SKIN1.total_reflectance()[BLUE]
    disk = Integrator(cloud, SKIN1, disk=True).exitance(q, ups(300), np.ones((300, 3)))[:, BLUE]
    plain = Integrator(cloud, SKIN1, disk=False).exitance(q, ups(300), np.ones((300, 3)))[:, BLUE]
    # the disk-corrected method holds at every density; the plain one only when dense
    assert rel_rmse(disk, exact) < {0.25: 0.01, 0.5: 0.015, 1.0: 0.02, 2.0: 0.02, 4.0: 0.05}[spacing_mfp]
    if spacing_mfp <= 0.25:
        assert rel_rmse(plain, exact) < 0.02
    if spacing_mfp >= 2.0:
        assert rel_rmse(plain, exact) > 0.3
        assert rel_rmse(plain, exact) > 10 * rel_rmse(disk, exact)


def test_skin1_blue_at_two_mfp_disk_under_two_percent() -> None:
    rng = np.random.default_rng(11)
    h = 2.0 / SKIN1.sigma_tr[BLUE]
    cloud = plane_cloud(h, SKIN1.radius()[BLUE] + 3 * h, rng)
    q = centre_queries(4 * h, 1000, rng)
    exact = SKIN1.total_reflectance()[BLUE]
    disk = Integrator(cloud, SKIN1).exitance(q, ups(1000), np.ones((1000, 3)))[:, BLUE]
    plain = Integrator(cloud, SKIN1, disk=False).exitance(q, ups(1000), np.ones((1000, 3)))[:, BLUE]
    assert rel_rmse(disk, exact) < 0.02
    assert rel_rmse(plain, exact) > 0.3


def shadow_edge_reference(profile, c: int, xs: np.ndarray) -> np.ndarray:
    """M(x) for E = 1 on x' < 0 and 0 beyond, by 1D quadrature of eq. (1):
    M(x) = Int_x^inf F(u) du with F(u) = Int Rd(sqrt(u^2 + y^2)) dy."""
    radius = profile.radius()[c]

    def line(u: float) -> float:
        return 2 * integrate.quad(lambda y: profile.rd([math.hypot(u, y)])[0, c], 0, 2 * radius,
                                  points=[0.05 * radius, 0.2 * radius], limit=200, epsrel=1e-9)[0]

    out = []
    for x in xs:
        if x >= 0:
            val = integrate.quad(line, x, 2 * radius, points=[x + 0.05 * radius], limit=200, epsrel=1e-8)[0]
        else:
            val = profile.total_reflectance()[c] - integrate.quad(line, -x, 2 * radius, points=[-x + 0.05 * radius],
                                                                  limit=200, epsrel=1e-8)[0]
        out.append(val)
    return np.asarray(out)


@pytest.mark.parametrize("spacing_mfp", [0.25, 1.0])
def test_shadow_edge_matches_quadrature(spacing_mfp: float) -> None:
    rng = np.random.default_rng(3)
    mfp = 1.0 / SKIN1.sigma_tr[BLUE]
    h = spacing_mfp * mfp
    half = SKIN1.radius()[BLUE] + 3 * h
    p = jittered_plane(h, half, rng)
    e = np.where(p[:, :1] < 0, 1.0, 0.0) * np.ones(3)
    cloud = PointCloud(p, ups(len(p)), np.full(len(p), h * h), e)
    xs = np.linspace(-3 * mfp, 3 * mfp, 25)
    q = np.column_stack([xs, rng.uniform(-h, h, xs.size), np.zeros(xs.size)])
    ex = np.where(xs < 0, 1.0, 0.0)[:, None] * np.ones(3)
    ref = shadow_edge_reference(SKIN1, BLUE, xs)
    peak = SKIN1.total_reflectance()[BLUE]
    # tolerances from the study in docs/defaults.md: at an edge the local term's
    # constant-E assumption costs accuracy, less so with a smaller disk (the
    # evaluator corrects it from the light model: tests/test_evaluate_edge.py)
    tolerances = {0.25: {"plain": 0.02, "default": 0.05, "disk1": 0.015},
                  1.0: {"plain": 0.15, "default": 0.15, "disk1": 0.09}}[spacing_mfp]
    errors = {}
    for key, kw in (("plain", {"disk": False}), ("default", {}), ("disk1", {"disk_scale": 1.0})):
        got = Integrator(cloud, SKIN1, **kw).exitance(q, ups(xs.size), ex)[:, BLUE]
        # error relative to the lit level, over the whole edge profile
        errors[key] = np.sqrt(np.mean((got - ref) ** 2)) / peak
        assert errors[key] < tolerances[key], (key, errors[key])
    if spacing_mfp >= 1.0:
        assert errors["disk1"] < errors["default"]


def lit_sphere(n: int, radius: float, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    area = np.full(n, 4 * math.pi * radius * radius / n)
    e = np.clip(v[:, :1], 0, None) * np.array([1.0, 0.8, 0.6])
    return v * radius, v, area, e


def test_tree_error_rises_with_solid_angle_and_is_small_at_default() -> None:
    rng = np.random.default_rng(5)
    p, n, a, e = lit_sphere(40000, 20.0, rng)
    cloud = PointCloud(p, n, a, e)
    sel = rng.choice(len(p), 300, replace=False)
    q = p[sel] + rng.normal(scale=0.01, size=(300, 3))
    ref = brute_force_exitance(cloud, SKIN1, q)
    errors, nodes = [], []
    default = Integrator(cloud, SKIN1, disk=False)
    for eps in (0.003, 0.01, 0.03, 0.1, 0.3, 1.0, default.max_solid_angle):
        out = Integrator(cloud, SKIN1, disk=False, max_solid_angle=eps).exitance_terms(q, n[sel], e[sel])
        errors.append(np.sqrt(np.mean((out["exitance"] - ref) ** 2)) / np.sqrt(np.mean(ref**2)))
        nodes.append(out["nodes"].mean())
    *sweep, at_default = errors
    assert all(b > a for a, b in zip(sweep, sweep[1:])), sweep
    assert all(b < a for a, b in zip(nodes[:-2], nodes[1:-1])), nodes
    assert at_default < 0.01
    # eps = 0 never accepts a node: the brute-force sum up to the profile's radius
    exact = Integrator(cloud, SKIN1, disk=False, max_solid_angle=0.0).exitance(q, n[sel], e[sel])
    assert np.allclose(exact, ref, rtol=2e-4, atol=2e-4 * ref.max())


def test_disk_tree_error_small_at_default() -> None:
    rng = np.random.default_rng(6)
    p, n, a, e = lit_sphere(20000, 10.0, rng)
    cloud = PointCloud(p, n, a, e)
    sel = rng.choice(len(p), 200, replace=False)
    ref = Integrator(cloud, SKIN1, max_solid_angle=0.0).exitance(p[sel], n[sel], e[sel])
    got = Integrator(cloud, SKIN1).exitance(p[sel], n[sel], e[sel])
    assert np.sqrt(np.mean((got - ref) ** 2)) / np.sqrt(np.mean(ref**2)) < 0.01


def test_results_do_not_depend_on_thread_count() -> None:
    rng = np.random.default_rng(8)
    p, n, a, e = lit_sphere(30000, 5.0, rng)
    c1 = PointCloud(p, n, a, e, threads=1)
    c2 = PointCloud(p, n, a, e, threads=2)
    for k, v in c1.to_arrays().items():
        assert np.array_equal(v, c2.to_arrays()[k]), k
    q = p[:2000] + 0.01
    for disk in (True, False):
        one = Integrator(c1, SKIN1, disk=disk, threads=1).exitance_terms(q, n[:2000], e[:2000])
        two = Integrator(c2, SKIN1, disk=disk, threads=2).exitance_terms(q, n[:2000], e[:2000])
        for k in one:
            assert np.array_equal(one[k], two[k]), k
    assert np.array_equal(brute_force_exitance(c1, SKIN1, q[:50], threads=1),
                          brute_force_exitance(c1, SKIN1, q[:50], threads=2))


def test_terms_add_up_and_plain_has_no_local_term() -> None:
    rng = np.random.default_rng(9)
    cloud = plane_cloud(0.5, 8.0, rng)
    q = centre_queries(1.0, 50, rng)
    t = Integrator(cloud, SKIN1).exitance_terms(q, ups(50), np.ones((50, 3)))
    assert np.array_equal(t["exitance"], t["local"] + t["global"])
    assert np.all(t["alpha"] > 0) and np.all(t["local"] > 0) and np.all(t["missing"] == 0)
    dist, _ = cloud.knn(q, 10)
    assert np.allclose(t["scale"], dist[:, -1])
    one = Integrator(cloud, SKIN1, alpha_rule="scale").exitance_terms(q, ups(50), np.ones((50, 3)))
    assert np.allclose(one["alpha"], Integrator(cloud, SKIN1).disk_scale * dist[:, -1:])
    plain = Integrator(cloud, SKIN1, disk=False).exitance_terms(q, ups(50), np.ones((50, 3)))
    assert np.all(plain["local"] == 0) and np.all(plain["alpha"] == 0)


def test_smootherstep_weight_also_converges() -> None:
    rng = np.random.default_rng(10)
    h = 1.0 / SKIN1.sigma_tr[BLUE]
    cloud = plane_cloud(h, SKIN1.radius()[BLUE] + 3 * h, rng)
    q = centre_queries(2 * h, 300, rng)
    got = Integrator(cloud, SKIN1, weight="smootherstep").exitance(q, ups(300), np.ones((300, 3)))[:, BLUE]
    assert rel_rmse(got, SKIN1.total_reflectance()[BLUE]) < 0.03


def test_burley_plane_matches_its_albedo() -> None:
    rng = np.random.default_rng(12)
    prof = Burley([0.3, 0.6, 0.9], [1.0, 1.0, 1.0])
    cloud = plane_cloud(1.0, prof.max_radius + 3, rng)
    q = centre_queries(3.0, 300, rng)
    got = Integrator(cloud, prof).exitance(q, ups(300), np.ones((300, 3)))
    for c in range(3):
        assert rel_rmse(got[:, c], prof.total_reflectance()[c]) < 0.03


def test_groups_gather_only_their_own_points() -> None:
    rng = np.random.default_rng(13)
    a = jittered_plane(0.5, 6.0, rng)
    b = a + [0.0, 0.0, 0.2]  # a parallel sheet just above
    p = np.concatenate([a, b])
    g = np.repeat([0, 1], len(a))
    e = np.concatenate([np.ones((len(a), 3)), 5 * np.ones((len(b), 3))])
    cloud = PointCloud(p, ups(len(p)), np.full(len(p), 0.25), e, groups=g)
    only_a = PointCloud(a, ups(len(a)), np.full(len(a), 0.25), np.ones((len(a), 3)))
    q = centre_queries(1.0, 40, rng)
    for disk in (True, False):
        # with every node opened the two sums are the same up to float rounding
        grouped = Integrator(cloud, SKIN1, disk=disk, max_solid_angle=0).exitance(
            q, ups(40), np.ones((40, 3)), groups=np.zeros(40, int))
        alone = Integrator(only_a, SKIN1, disk=disk, max_solid_angle=0).exitance(q, ups(40), np.ones((40, 3)))
        assert np.allclose(grouped, alone, rtol=1e-5)
        # and with the default criterion, within the tree error
        grouped = Integrator(cloud, SKIN1, disk=disk).exitance(q, ups(40), np.ones((40, 3)), groups=np.zeros(40, int))
        assert np.allclose(grouped, alone, rtol=0.01)
        mixed = Integrator(cloud, SKIN1, disk=disk).exitance(q, ups(40), np.ones((40, 3)))
        assert np.all(mixed > 2 * alone)
    ref = brute_force_exitance(only_a, SKIN1, q)
    assert np.allclose(brute_force_exitance(cloud, SKIN1, q, groups=np.zeros(40, int)), ref, rtol=1e-12)
    _, idx = cloud.knn(q, 5, groups=np.ones(40, int))
    assert np.all(cloud.groups[idx] == 1)
