"""The integrator's fast paths: the points inside the largest disk gathered during the traversal
and summed per candidate afterwards, the spread and moments of the chosen candidate only, and the
k-NN searches and timings per block of queries. Checked against the sums written out in numpy
(every node opened) and for rows that stay a function of their own shading point alone."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pointsss import Dipole, Integrator, PointCloud

SKIN1 = Dipole((0.032, 0.17, 0.48), (0.74, 0.88, 1.01), 1.3)  # JMLH 2001, per mm
UP = (0.0, 0.0, 1.0)


def graded_plane(spacing: float, half: float, rng: np.random.Generator):
    """A jittered plane lit by a coloured ramp along x (so the disk's irradiance strays from E(x))."""
    n = int(math.ceil(half / spacing))
    g = np.arange(-n, n + 1) * spacing
    x, y = np.meshgrid(g, g)
    p = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    p[:, :2] += rng.uniform(-0.5, 0.5, (len(p), 2)) * spacing
    ramp = 1.0 + 0.5 * p[:, :1] / half
    e = ramp * np.array([1.0, 0.7, 0.4])
    area = np.full(len(p), spacing * spacing)
    return p, e, area


def smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def global_by_hand(profile, p, e, area, x, alpha) -> np.ndarray:
    """The disk-corrected global term at x with every point summed: points within the profile's
    radius with their own-disk mean Rd, and inside channel c's disk the weight's share taken back."""
    r = np.linalg.norm(p - x, axis=1)
    seen = r < profile.max_radius
    r, e_s, a = r[seen], e[seen], area[seen]
    rd = profile.rd(r)
    rp = rd.copy()
    own = r * r * math.pi < a
    if own.any():
        rho = np.sqrt(a[own] / math.pi)
        rp[own] = profile.local_term(rho, weight="none") / a[own, None]
    out = np.empty(3)
    for c in range(3):
        inside = r < alpha[c]
        w = smoothstep(r / alpha[c])
        out[c] = np.sum(rp[:, c] * e_s[:, c] * a) + np.sum(((w * rd[:, c] - rp[:, c]) * e_s[:, c] * a)[inside])
    return out


@pytest.fixture(scope="module")
def plane():
    rng = np.random.default_rng(11)
    p, e, area = graded_plane(1.0, SKIN1.max_radius + 4.0, rng)
    cloud = PointCloud(p, np.tile(UP, (len(p), 1)), area, e, threads=1)
    q = np.column_stack([rng.uniform(-3.0, 3.0, (6, 2)), np.zeros(6)])
    ex = (1.0 + 0.5 * q[:, :1] / (SKIN1.max_radius + 4.0)) * np.array([1.0, 0.7, 0.4])
    return p, e, area, cloud, q, ex


@pytest.mark.parametrize("rule", ["scale", "channel"])
def test_global_term_matches_the_sum_written_out(plane, rule: str) -> None:
    p, e, area, cloud, q, ex = plane
    it = Integrator(cloud, SKIN1, max_solid_angle=0.0, alpha_rule=rule, threads=1)
    t = it.exitance_terms(q, np.tile(UP, (len(q), 1)), ex)
    for i in range(len(q)):
        ref = global_by_hand(SKIN1, p, e, area, q[i], t["alpha"][i])
        # the core reads Rd from its table (relative error ~1e-4)
        np.testing.assert_allclose(t["global"][i], ref, rtol=2e-3)
    if rule == "channel":
        # the candidates' radii: disk_scale x scale x 4 / 2^j, some capped per channel
        assert (t["alpha"] > 0).all()
        assert (t["alpha"] <= 4 * 3.0 * t["scale"][:, None] * (1 + 1e-12)).all()


def test_spread_is_that_of_the_chosen_disk(plane) -> None:
    p, e, area, cloud, q, ex = plane
    t = Integrator(cloud, SKIN1, max_solid_angle=0.0, alpha_rule="scale", threads=1).exitance_terms(
        q, np.tile(UP, (len(q), 1)), ex)
    assert (t["spread"] > 0).all()
    for i in range(len(q)):
        r = np.linalg.norm(p - q[i], axis=1)
        inside = (r < t["alpha"][i].max()) & (r < SKIN1.max_radius)
        es, xs = e[inside].sum(axis=1), ex[i].sum()
        ref = np.max(np.abs(es - xs) / np.maximum(es, xs))
        assert t["spread"][i] == pytest.approx(ref, rel=1e-5)


def sphere(n: int, rng):
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    area = np.full(n, 4 * math.pi * 100.0 / n)
    e = np.clip(v[:, :1], 0, None) * np.array([1.0, 0.8, 0.6]) + 0.05
    return v * 10.0, v, area, e


@pytest.mark.parametrize("rule", ["scale", "channel"])
def test_rows_do_not_depend_on_order_blocks_or_threads(rule: str) -> None:
    rng = np.random.default_rng(5)
    p, nrm, area, e = sphere(20000, rng)
    cloud = PointCloud(p, nrm, area, e, threads=2)
    sel = rng.choice(len(p), 300, replace=False)
    q = p[sel] + rng.normal(scale=1e-3, size=(300, 3))
    qn, qe = nrm[sel], e[sel]
    keys = ("exitance", "local", "global", "alpha", "scale", "nodes", "spread", "residual", "gradient",
            "residual_mean")
    full = Integrator(cloud, SKIN1, alpha_rule=rule, threads=1).exitance_terms(q, qn, qe)
    perm = rng.permutation(300)
    shuffled = Integrator(cloud, SKIN1, alpha_rule=rule, threads=2).exitance_terms(q[perm], qn[perm], qe[perm])
    part = Integrator(cloud, SKIN1, alpha_rule=rule, threads=1).exitance_terms(q[37:101], qn[37:101], qe[37:101])
    for k in keys:
        assert np.array_equal(shuffled[k], full[k][perm]), k
        assert np.array_equal(part[k], full[k][37:101]), k


def test_textured_rows_do_not_depend_on_order() -> None:
    rng = np.random.default_rng(8)
    p, nrm, area, e = sphere(8000, rng)
    cloud = PointCloud(p, nrm, area, e, threads=1)
    sel = rng.choice(len(p), 150, replace=False)
    q, qn, qe = p[sel], nrm[sel], e[sel]
    albedo = rng.uniform(0.2, 0.9, (150, 3))
    mfp = rng.uniform(0.2, 2.0, (150, 3))
    it = Integrator(cloud, SKIN1, threads=2)
    full = it.exitance_terms(q, qn, qe, albedo=albedo, mfp=mfp)
    perm = rng.permutation(150)
    shuffled = it.exitance_terms(q[perm], qn[perm], qe[perm], albedo=albedo[perm], mfp=mfp[perm])
    for k in ("exitance", "alpha", "spread", "residual"):
        assert np.array_equal(shuffled[k], full[k][perm]), k


@pytest.mark.parametrize("disk", [True, False])
def test_timings_are_shares_of_the_time_spent(disk: bool) -> None:
    rng = np.random.default_rng(3)
    p, nrm, area, e = sphere(5000, rng)
    cloud = PointCloud(p, nrm, area, e, threads=1)
    t = Integrator(cloud, SKIN1, disk=disk, threads=2).exitance_terms(p[:200], nrm[:200], e[:200], timing=True)
    assert np.isfinite(t["knn_s"]).all() and np.isfinite(t["query_s"]).all()
    assert (t["knn_s"] >= 0).all() and (t["query_s"] > 0).all()
    assert (t["knn_s"] <= t["query_s"]).all()
    if not disk:
        assert (t["knn_s"] == 0).all()
    else:
        assert t["knn_s"].sum() > 0
