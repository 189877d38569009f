"""The per-channel disk radius with the local term's curvature correction (Integrator ``curvature``, the
default): ketchup's sphere at 1/24 of the density against the exact reference in every channel, with the
integrator's candidates and with the evaluator's; the correction against its closed form on a sphere, zero
under constant and linear light, linear in the light; and the evaluator taking it back where it corrects the
local term from the light itself."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pointsss import Integrator, PointCloud
from pointsss.errors import InputError
from pointsss.evaluate.tile import _without_curvature
from pointsss.integrator import DEFAULT_CANDIDATES
from test_disk_per_channel import (FRACTION, FULL, LIGHT, RADIUS, lit_sphere, medium, plane_cloud, rel_rms,
                                   sphere_queries, sphere_reference, ups)


def _ketchup_sphere(seed: int):
    prof = medium("ketchup")
    rng = np.random.default_rng(seed)
    q, n, ex = sphere_queries(1500, rng)
    ref = sphere_reference(prof, n @ LIGHT)
    plain = rel_rms(Integrator(lit_sphere(FULL, rng), prof, disk=False).exitance(q, n, ex), ref)
    return prof, lit_sphere(FULL // FRACTION, rng), (q, n, ex), ref, plain


@pytest.mark.parametrize("seed", [1, 11])
@pytest.mark.parametrize("candidates", [DEFAULT_CANDIDATES, DEFAULT_CANDIDATES - 1])
def test_ketchup_sphere_at_1_24_is_within_the_plain_method_at_full_density_in_every_channel(seed: int,
                                                                                           candidates: int) -> None:
    # red (mfp 4.8 mm on a 20 mm sphere) was 1.09x (4 candidates) and 1.56x (3, the evaluator's) the plain
    # method's error: the constant-E local term's curvature bias on the lit side
    prof, sparse, (q, n, ex), ref, plain = _ketchup_sphere(seed)
    new = rel_rms(Integrator(sparse, prof, candidates=candidates).exitance(q, n, ex), ref)
    assert np.all(new <= plain), (new, plain)
    without = rel_rms(Integrator(sparse, prof, candidates=candidates, curvature=False).exitance(q, n, ex), ref)
    assert new[0] < 0.75 * without[0], (new, without)


def _second_moment(prof, alpha: np.ndarray) -> np.ndarray:
    """(M,3) 2 pi Int_0^alpha (1 - w(r/alpha)) Rd(r) r^3 dr, smoothstep w, by Gauss-Legendre on geometric panels."""
    out = np.empty((len(alpha), 3))
    x, w = np.polynomial.legendre.leggauss(8)
    for i, a in enumerate(alpha):
        for c in range(3):
            edges = np.concatenate([[0.0], np.geomspace(1e-4 * a[c], a[c], 200)])
            lo, hi = edges[:-1, None], edges[1:, None]
            r = (0.5 * (hi - lo) * x + 0.5 * (hi + lo)).ravel()
            wr = (0.5 * (hi - lo) * w).ravel()
            t = r / a[c]
            wbar = 1.0 - t * t * (3.0 - 2.0 * t)
            out[i, c] = 2 * math.pi * np.sum(wr * wbar * np.asarray(prof.rd(r))[:, c] * r**3)
    return out


def test_on_a_lit_sphere_the_correction_is_its_closed_form() -> None:
    # E = n.l on a sphere: E(x') - E(x) = g.t - E(x) r^2 / 2R^2 exactly (r the chord), so the local term is
    # off by -E(x) / 2R^2 x the second moment of (1 - w) Rd over the disk
    prof = medium("skin1")
    rng = np.random.default_rng(4)
    cloud = lit_sphere(FULL // 4, rng)
    v = rng.normal(size=(4000, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    v = v[v @ LIGHT > 0.85][:40]  # every disk on the lit side, away from the terminator
    ex = (v @ LIGHT)[:, None] * np.ones(3)
    with_c = Integrator(cloud, prof).exitance_terms(v * RADIUS, v, ex)
    plain_t = Integrator(cloud, prof, curvature=False).exitance_terms(v * RADIUS, v, ex)
    # the choice of radius may differ; compare each against the constant-E term at its own radius
    for terms in (with_c, plain_t):
        assert np.all(terms["alpha"] > 0)
    t_own = np.stack([prof.local_term(with_c["alpha"][:, c])[:, c] for c in range(3)], axis=1)
    correction = with_c["local"] - ex * t_own
    expected = -ex / (2 * RADIUS**2) * _second_moment(prof, with_c["alpha"])
    np.testing.assert_allclose(correction, expected, rtol=0.1, atol=1e-3 * np.abs(expected).max())
    assert np.all(correction < 0)
    t_plain = np.stack([prof.local_term(plain_t["alpha"][:, c])[:, c] for c in range(3)], axis=1)
    np.testing.assert_allclose(plain_t["local"], ex * t_plain, rtol=1e-6)  # E(x) goes in as float32


@pytest.mark.parametrize("slope", [0.0, 0.05])
def test_under_constant_and_linear_light_the_correction_is_zero(slope: float) -> None:
    # a gradient integrates to zero over the disk, and the fit removes it: E = 1 + slope x / (the profile's reach)
    prof = medium("skin2")
    rng = np.random.default_rng(5)
    reach = float(np.max(prof.radius()))
    flat = plane_cloud(prof, 0.42 * float(np.min(prof.mfp)) * math.sqrt(FRACTION), rng)
    p = flat.positions
    cloud = PointCloud(p, flat.normals, flat.areas, (1.0 + slope * p[:, 0] / reach)[:, None] * np.ones(3))
    q = np.column_stack([rng.uniform(-2, 2, (200, 2)), np.zeros(200)])
    ex = (1.0 + slope * q[:, 0] / reach)[:, None] * np.ones(3)
    t = Integrator(cloud, prof).exitance_terms(q, ups(200), ex)
    t_own = np.stack([prof.local_term(t["alpha"][:, c])[:, c] for c in range(3)], axis=1)
    np.testing.assert_allclose(t["local"], ex * t_own, rtol=1e-12 if slope == 0 else 1e-6)


def test_the_correction_scales_with_the_light() -> None:
    # c is linear in E: four times the light (a power of two, exact in float) gives the same radii and
    # four times the exitance
    prof = medium("ketchup")
    rng = np.random.default_rng(6)
    one_cloud = lit_sphere(4000, rng)
    four_cloud = PointCloud(one_cloud.positions, one_cloud.normals, one_cloud.areas, 4.0 * one_cloud.irradiance)
    q, n, ex = sphere_queries(300, rng)
    one = Integrator(one_cloud, prof).exitance_terms(q, n, ex)
    four = Integrator(four_cloud, prof).exitance_terms(q, n, 4.0 * ex)
    np.testing.assert_allclose(four["alpha"], one["alpha"], rtol=1e-12)  # the same cloud rebuilt: the same radii
    np.testing.assert_allclose(four["exitance"], 4.0 * one["exitance"], rtol=1e-9, atol=1e-12)


def test_the_evaluator_takes_the_correction_back_where_it_corrects_from_the_light() -> None:
    prof = medium("skin1")
    rng = np.random.default_rng(8)
    cloud = lit_sphere(FULL // FRACTION, rng)
    q, n, ex = sphere_queries(200, rng)
    terms = Integrator(cloud, prof, candidates=DEFAULT_CANDIDATES - 1).exitance_terms(q, n, ex)
    result = {key: terms[key].copy() for key in ("exitance", "local", "global", "alpha")}
    sel = np.arange(0, 200, 3)
    _without_curvature(result, {0: prof}, ex, np.zeros(200, np.int32), sel, "smoothstep")
    t_own = np.stack([prof.local_term(terms["alpha"][sel, c])[:, c] for c in range(3)], axis=1)
    np.testing.assert_allclose(result["local"][sel], ex[sel] * t_own, rtol=1e-12)
    np.testing.assert_allclose(result["exitance"][sel], result["local"][sel] + terms["global"][sel], rtol=1e-12)
    rest = np.setdiff1d(np.arange(200), sel)
    assert np.array_equal(result["exitance"][rest], terms["exitance"][rest])
    assert np.any(result["local"][sel] != terms["local"][sel])  # the sphere's lit side had a correction


def test_a_bad_curvature_setting_is_a_clear_error() -> None:
    cloud = lit_sphere(500, np.random.default_rng(1))
    for bad in (1, "yes", None):
        with pytest.raises(InputError, match="curvature must be True or False"):
            Integrator(cloud, medium("skin1"), curvature=bad)
    # the correction belongs to the per-channel rule: the single radius and the plain method go without
    assert not Integrator(cloud, medium("skin1"), alpha_rule="scale").curvature
    assert not Integrator(cloud, medium("skin1"), disk=False).curvature
    assert Integrator(cloud, medium("skin1")).settings()["curvature"] is True
