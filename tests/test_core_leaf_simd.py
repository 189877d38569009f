"""The per-point loops' vector path (AVX2 with FMA, chosen at run time: the leaf's distances and Rd four
points at a time, and the candidates' sums over the points inside the disk four points at a time)
against the baseline path: the same candidate, node count and density scale for every shading point and
outputs equal to rounding, whatever the profile, rule, weight, groups, leaf size or thread count; the
same bits for any thread count; and the closed form of a uniformly lit plane."""

from __future__ import annotations

import math
import platform
from pathlib import Path

import numpy as np
import pytest

from pointsss import Burley, Dipole, Integrator, PointCloud, _core

SKIN1 = Dipole((0.032, 0.17, 0.48), (0.74, 0.88, 1.01), 1.3)  # JMLH 2001, per mm
BLUE = 2
UP = (0.0, 0.0, 1.0)
# outputs that are timings, not results
TIMINGS = ("knn_seconds", "query_seconds")


def lit_sphere(n: int, radius: float, rng: np.random.Generator):
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    area = np.full(n, 4 * math.pi * radius * radius / n)
    e = np.clip(v[:, :1], 0, None) * np.array([1.0, 0.8, 0.6]) + 0.05
    return v * radius, v, area, e


def terms(integrator: Integrator, q, n, e, simd: bool, **kw) -> dict[str, np.ndarray]:
    _core._set_leaf_simd(simd)
    try:
        out = integrator.exitance_terms(q, n, e, **kw)
    finally:
        _core._set_leaf_simd(True)
    return {k: v for k, v in out.items() if k not in TIMINGS}


def max_relative_difference(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> float:
    worst = 0.0
    for k in a:
        x, y = a[k].astype(np.float64), b[k].astype(np.float64)
        scale = np.maximum(np.abs(x), np.abs(y))
        rel = np.where(scale > 0, np.abs(x - y) / np.where(scale > 0, scale, 1.0), 0.0)
        worst = max(worst, float(rel.max(initial=0.0)))
    return worst


def assert_same_bits(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k]), (k, max_relative_difference({k: a[k]}, {k: b[k]}))


# the choices: exactly the same on both paths
EXACT = ("alpha", "scale", "nodes", "missing")
# each value to this relative difference (the two paths add in the same order; FMA rounds once)
TERMS = ("exitance", "local", "global")
ROUNDING = 1e-9


def assert_same_to_rounding(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    """The same choices, the terms to ROUNDING relative to each value, and the diagnostics (spread,
    residuals, gradient: differences of sums, which cancel) to ROUNDING relative to their largest value."""
    assert a.keys() == b.keys()
    for k in a:
        if k in EXACT:
            assert np.array_equal(a[k], b[k]), k
        elif k in TERMS:
            assert max_relative_difference({k: a[k]}, {k: b[k]}) < ROUNDING, k
        else:
            scale = float(np.max(np.abs(a[k]), initial=0.0))
            assert float(np.max(np.abs(a[k] - b[k]), initial=0.0)) <= ROUNDING * scale, k
    assert np.all(np.isfinite(a["exitance"])) and np.all(np.isfinite(b["exitance"]))


@pytest.fixture(scope="module")
def sphere():
    rng = np.random.default_rng(21)
    p, n, a, e = lit_sphere(40000, 10.0, rng)
    sel = rng.choice(len(p), 600, replace=False)
    q = p[sel] + rng.normal(scale=1e-3, size=(600, 3))
    return p, n, a, e, q, n[sel], e[sel]


def test_vector_path_is_on_where_the_processor_has_it() -> None:
    _core._set_leaf_simd(False)
    try:
        assert not _core._leaf_simd()
    finally:
        _core._set_leaf_simd(True)
    # on an x86-64 processor with AVX2 the vector path is the default
    cpuinfo = Path("/proc/cpuinfo")
    if platform.machine() == "x86_64" and cpuinfo.exists():
        has_avx2 = " avx2" in cpuinfo.read_text(encoding="ascii", errors="replace")
        assert _core._leaf_simd() == has_avx2


@pytest.mark.parametrize("leaf_size", [16, 7, 1])
@pytest.mark.parametrize("rule", ["scale", "channel"])
def test_vector_and_scalar_paths_agree_to_rounding(sphere, leaf_size: int, rule: str) -> None:
    p, n, a, e, q, qn, qe = sphere
    # leaf sizes not a multiple of 4 take the scalar tail after the vector loop
    cloud = PointCloud(p, n, a, e, leaf_size=leaf_size)
    it = Integrator(cloud, SKIN1, alpha_rule=rule)
    vec, scalar = terms(it, q, qn, qe, True), terms(it, q, qn, qe, False)
    assert_same_to_rounding(vec, scalar)
    # the disk's terms are there to compare: every shading point has points inside its disk
    assert np.all(vec["spread"] >= 0) and np.any(vec["local"] > 0) and np.any(vec["residual"] > 0)
    plain = Integrator(cloud, SKIN1, disk=False)
    assert_same_to_rounding(terms(plain, q, qn, qe, True), terms(plain, q, qn, qe, False))


@pytest.mark.parametrize("weight", ["smoothstep", "smootherstep"])
def test_paths_agree_with_burley_groups_and_radii_per_channel(weight: str) -> None:
    rng = np.random.default_rng(22)
    p, n, a, e = lit_sphere(30000, 8.0, rng)
    groups = (p[:, 2] > 0).astype(np.int32)
    a[::97] = 0.0  # points without area are skipped on both paths
    cloud = PointCloud(p, n, a, e, groups)
    sel = rng.choice(len(p), 400, replace=False)
    q = p[sel] + rng.normal(scale=1e-3, size=(400, 3))
    # a short mean free path in red: its candidate radii are clamped to 3x its profile radius, so the
    # channels' radii differ (the candidates' sums per channel, not the three-channel pass)
    burley = Burley((0.4, 0.5, 0.6), (0.05, 2.0, 8.0))
    for rule in ("scale", "channel"):
        it = Integrator(cloud, burley, alpha_rule=rule, weight=weight)
        vec = terms(it, q, n[sel], e[sel], True, groups=groups[sel])
        assert_same_to_rounding(vec, terms(it, q, n[sel], e[sel], False, groups=groups[sel]))
    alpha = Integrator(cloud, burley).exitance_terms(q, n[sel], e[sel], groups=groups[sel])["alpha"]
    assert np.any(alpha[:, 0] != alpha[:, 2])


def test_per_point_profiles_agree_to_rounding(sphere) -> None:
    p, n, a, e, q, qn, qe = sphere
    cloud = PointCloud(p, n, a, e)
    rng = np.random.default_rng(23)
    albedo, mfp = rng.uniform(0.3, 0.8, (len(q), 3)), rng.uniform(0.5, 3.0, (len(q), 3))
    for rule in ("scale", "channel"):
        it = Integrator(cloud, Burley((0.5, 0.5, 0.5), (1.0, 2.0, 3.0)), alpha_rule=rule)
        assert_same_to_rounding(terms(it, q, qn, qe, True, albedo=albedo, mfp=mfp),
                                terms(it, q, qn, qe, False, albedo=albedo, mfp=mfp))


@pytest.mark.parametrize("rule", ["scale", "channel"])
def test_vector_path_results_do_not_depend_on_thread_count(sphere, rule: str) -> None:
    p, n, a, e, q, qn, qe = sphere
    cloud = PointCloud(p, n, a, e)
    one = terms(Integrator(cloud, SKIN1, alpha_rule=rule, threads=1), q, qn, qe, True)
    for threads in (2, 3):
        assert_same_bits(one, terms(Integrator(cloud, SKIN1, alpha_rule=rule, threads=threads), q, qn, qe, True))


@pytest.mark.parametrize("rule", ["scale", "channel"])
def test_vector_path_matches_the_uniform_plane_closed_form(rule: str) -> None:
    rng = np.random.default_rng(24)
    h = 0.5 / SKIN1.sigma_tr[BLUE]
    half = SKIN1.radius()[BLUE] + 3 * h
    k = int(math.ceil(half / h))
    g = np.arange(-k, k + 1) * h
    x, y = np.meshgrid(g, g)
    p = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    p[:, :2] += rng.uniform(-0.5, 0.5, (len(p), 2)) * h
    cloud = PointCloud(p, np.tile(UP, (len(p), 1)), np.full(len(p), h * h), np.ones((len(p), 3)))
    q = np.column_stack([rng.uniform(-3 * h, 3 * h, (300, 2)), np.zeros(300)])
    it = Integrator(cloud, SKIN1, alpha_rule=rule)
    vec = terms(it, q, np.tile(UP, (300, 1)), np.ones((300, 3)), True)
    exact = SKIN1.total_reflectance()[BLUE]
    scalar = terms(it, q, np.tile(UP, (300, 1)), np.ones((300, 3)), False)
    for out in (vec, scalar):
        assert float(np.sqrt(np.mean((out["exitance"][:, BLUE] / exact - 1) ** 2))) < 0.015
    assert_same_to_rounding(vec, scalar)
