"""The disk-corrected sums over the points inside the disk (kept by field, the smaller radii's points
as prefixes of one copy, summed four points at a time) against the sum they stand for, written out in
numpy: with every node opened, a channel's global term is the cloud's sum of w(r / alpha) Rd(r) E A
inside its disk and Rd(r) E A beyond it (a point's own-disk mean Rd cancels inside the disk), and the
local term E(x) T(alpha), for the alpha the channel chose. On both builds of the loops (vector and
baseline), with groups that mix inside leaves, points without area, shading points on cloud points and
leaf sizes that are not a multiple of four."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pointsss import Dipole, Integrator, PointCloud, _core

SKIN1 = Dipole((0.032, 0.17, 0.48), (0.74, 0.88, 1.01), 1.3)  # JMLH 2001, per mm
# the table's Rd against the closed form: within 4e-5 of the terms' largest value here; a 2 % change of
# alpha moves them by over 1e-2
TOLERANCE = 5e-4


def weight(name: str, t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3 - 2 * t) if name == "smoothstep" else t * t * t * (t * (6 * t - 15) + 10)


def reference_terms(p, a, e, groups, q, qe, qg, alpha, wname: str):
    """global and local of each shading point for the alpha given, every point of its group summed."""
    glob = np.zeros((len(q), 3))
    for i, x in enumerate(q):
        r = np.linalg.norm(p - x, axis=1)
        near = (r < SKIN1.max_radius) & (groups == qg[i])
        rd = SKIN1.rd(r[near])
        for c in range(3):
            w = weight(wname, r[near] / alpha[i, c])
            glob[i, c] = np.sum(w * rd[:, c] * e[near, c] * a[near])
    local = qe * np.stack([SKIN1.local_term(alpha[:, c], wname)[:, c] for c in range(3)], axis=1)
    return glob, local


def assert_close(value: np.ndarray, ref: np.ndarray) -> None:
    scale = np.abs(ref).max(axis=0)
    assert np.all(scale > 0)
    assert float((np.abs(value - ref) / scale).max()) < TOLERANCE


@pytest.fixture(scope="module")
def cloud_case():
    rng = np.random.default_rng(31)
    n, radius = 12000, 10.0
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    p = v * radius
    a = np.full(n, 4 * math.pi * radius * radius / n)
    a[::53] = 0.0  # points without area count nowhere
    e = np.clip(v[:, :1], 0, None) * np.array([1.0, 0.8, 0.6]) + 0.05
    groups = (np.arange(n) % 2).astype(np.int32)  # the groups mix inside every leaf
    sel = rng.choice(n, 120, replace=False)
    q = p[sel].copy()
    q[::2] += rng.normal(scale=1e-3, size=(60, 3))  # half exactly on cloud points: inside their own disk
    return p, v, a, e, groups, sel, q


@pytest.mark.parametrize("simd", [True, False])
@pytest.mark.parametrize("leaf_size", [16, 7])
@pytest.mark.parametrize("rule,curvature,wname", [("scale", False, "smoothstep"),
                                                  ("channel", False, "smoothstep"),
                                                  ("channel", False, "smootherstep"),
                                                  ("channel", True, "smoothstep")])
def test_disk_sums_match_the_written_out_sum(cloud_case, simd: bool, leaf_size: int, rule: str, curvature: bool,
                                             wname: str) -> None:
    p, v, a, e, groups, sel, q = cloud_case
    cloud = PointCloud(p, v, a, e, groups, leaf_size=leaf_size)
    kw = {"curvature": curvature} if rule == "channel" else {}
    it = Integrator(cloud, SKIN1, alpha_rule=rule, weight=wname, max_solid_angle=0.0, **kw)
    _core._set_leaf_simd(simd)
    try:
        out = it.exitance_terms(q, v[sel], e[sel], groups=groups[sel])
    finally:
        _core._set_leaf_simd(True)
    alpha = out["alpha"]
    if rule == "channel":
        # the channels' radii differ: the smaller candidates' points are prefixes of the copy
        assert len(np.unique(alpha)) > 3
    glob, local = reference_terms(p, a, e, groups, q, e[sel], groups[sel], alpha, wname)
    assert_close(out["global"], glob)
    if not curvature:
        assert_close(out["local"], local)
    np.testing.assert_allclose(out["exitance"], out["local"] + out["global"], rtol=1e-12)


@pytest.mark.parametrize("k", [1, 2, 3])
def test_small_disks_agree_on_both_builds(k: int) -> None:
    """Disks of a few points (k = 1..3 neighbours: the smallest candidates hold 0 to 3 points, fewer
    than one group of four) give the same choices and terms to rounding on both builds."""
    rng = np.random.default_rng(32 + k)
    n = 3000
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    p, a = v * 10.0, np.full(n, 4 * math.pi * 100.0 / n)
    e = np.clip(v[:, 1:2], 0, None) * np.array([0.9, 1.0, 0.7])
    cloud = PointCloud(p, v, a, e, leaf_size=5)
    sel = rng.choice(n, 200, replace=False)
    q = p[sel] + rng.normal(scale=1e-2, size=(200, 3))
    it = Integrator(cloud, SKIN1, k=k)
    runs = []
    for simd in (True, False):
        _core._set_leaf_simd(simd)
        try:
            runs.append(it.exitance_terms(q, v[sel], e[sel]))
        finally:
            _core._set_leaf_simd(True)
    vec, base = runs
    np.testing.assert_array_equal(vec["alpha"], base["alpha"])
    np.testing.assert_array_equal(vec["nodes"], base["nodes"])
    for key in ("exitance", "local", "global"):
        np.testing.assert_allclose(vec[key], base[key], rtol=1e-9, atol=1e-12 * float(np.abs(base[key]).max()))
    assert np.all(np.isfinite(vec["exitance"])) and np.any(vec["exitance"] > 0)
