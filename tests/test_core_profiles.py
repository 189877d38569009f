"""Profiles: closed forms against quadrature, normalisation, the inversion,
the radius and the local-term table of eq. (2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate

from pointsss import Burley, Dipole, profile_from_dict
from pointsss.errors import InputError

# Jensen, Marschner, Levoy & Hanrahan 2001, measured media: sigma_s' and
# sigma_a per mm (R, G, B), eta = 1.3.
JENSEN_2001 = {
    "apple": ((2.29, 2.39, 1.97), (0.0030, 0.0034, 0.046)),
    "chicken1": ((0.15, 0.21, 0.38), (0.015, 0.077, 0.19)),
    "chicken2": ((0.19, 0.25, 0.32), (0.018, 0.088, 0.20)),
    "cream": ((7.38, 5.47, 3.15), (0.0002, 0.0028, 0.0163)),
    "ketchup": ((0.18, 0.07, 0.03), (0.061, 0.97, 1.45)),
    "marble": ((2.19, 2.62, 3.00), (0.0021, 0.0041, 0.0071)),
    "potato": ((0.68, 0.70, 0.55), (0.0024, 0.0090, 0.12)),
    "skimmilk": ((0.70, 1.22, 1.90), (0.0014, 0.0025, 0.0142)),
    "skin1": ((0.74, 0.88, 1.01), (0.032, 0.17, 0.48)),
    "skin2": ((1.09, 1.59, 1.79), (0.013, 0.070, 0.145)),
    "wholemilk": ((2.55, 3.21, 3.77), (0.0011, 0.0024, 0.014)),
}


def medium(name: str) -> Dipole:
    sigma_s_prime, sigma_a = JENSEN_2001[name]
    return Dipole(sigma_a, sigma_s_prime, 1.3)


def radial_integral(f, lo: float, hi: float, scales) -> float:
    """Adaptive quadrature of f over [lo, hi], split at the profile's scales."""
    pts = sorted({lo, hi, *[s for s in scales if lo < s < hi]})
    total = 0.0
    for a, b in zip(pts[:-1], pts[1:]):
        val, _ = integrate.quad(f, a, b, epsabs=0.0, epsrel=1e-11, limit=400)
        total += val
    return total


def dipole_scales(p: Dipole, c: int) -> list[float]:
    zr = 1.0 / (p.sigma_a[c] + p.sigma_s_prime[c])
    ell = 1.0 / p.sigma_tr[c]
    return [zr * 0.1, zr, zr * 10, ell, 3 * ell, 10 * ell, 30 * ell]


@pytest.mark.parametrize("name", sorted(JENSEN_2001))
def test_dipole_total_reflectance_matches_quadrature(name: str) -> None:
    p = medium(name)
    closed = p.total_reflectance()
    for c in range(3):
        ell = 1.0 / p.sigma_tr[c]
        numeric = radial_integral(lambda r: 2 * math.pi * r * p.rd([r])[0, c], 0.0, 200 * ell, dipole_scales(p, c))
        assert numeric == pytest.approx(closed[c], rel=1e-6, abs=0)


@pytest.mark.parametrize("albedo", [0.001, 0.05, 0.3, 0.8, 0.999])
def test_burley_integrates_to_its_albedo(albedo: float) -> None:
    p = Burley([albedo] * 3, [0.1, 1.0, 10.0])
    for c, ell in enumerate([0.1, 1.0, 10.0]):
        numeric = radial_integral(lambda r: 2 * math.pi * r * p.rd([r])[0, c], 0.0, 300 * ell,
                                  [ell * 1e-3, ell * 0.1, ell, 10 * ell, 50 * ell])
        assert numeric == pytest.approx(albedo, rel=1e-6)
    assert np.allclose(p.total_reflectance(), albedo, rtol=0, atol=0)


@pytest.mark.parametrize("name", sorted(JENSEN_2001))
def test_albedo_mfp_inversion_round_trip(name: str) -> None:
    p = medium(name)
    q = Dipole.from_albedo_mfp(p.total_reflectance(), 1.0 / p.sigma_tr, eta=1.3)
    assert np.allclose(q.sigma_a, p.sigma_a, rtol=1e-9)
    assert np.allclose(q.sigma_s_prime, p.sigma_s_prime, rtol=1e-9)


@pytest.mark.parametrize("albedo", [0.001, 0.2, 0.5, 0.9, 0.999])
def test_from_albedo_mfp_hits_its_targets(albedo: float) -> None:
    mfp = np.array([0.5, 2.0, 8.0])
    p = Dipole.from_albedo_mfp([albedo] * 3, mfp, eta=1.4)
    assert np.allclose(p.total_reflectance(), albedo, rtol=1e-10)
    assert np.allclose(p.mfp, mfp, rtol=1e-12)


def test_fresnel_and_eta_change_the_total() -> None:
    # a larger eta reflects more light back in at the boundary: less leaves
    matched = Dipole(0.01, 1.0, 1.0).total_reflectance()
    glass = Dipole(0.01, 1.0, 1.5).total_reflectance()
    assert np.all(glass < matched)
    # eta = 1: Fdr = -0.0014 + ... , A from JMLH 2001's fit
    fdr = -1.440 + 0.710 + 0.668 + 0.0636
    a = (1 + fdr) / (1 - fdr)
    ap = 1.0 / 1.01
    root = math.sqrt(3 * (1 - ap))
    assert matched[0] == pytest.approx(0.5 * ap * (1 + math.exp(-4 / 3 * a * root)) * math.exp(-root), rel=1e-12)


@pytest.mark.parametrize("profile", [medium("skin1"), medium("marble"), Burley([0.2, 0.5, 0.9], [0.3, 1.0, 3.0])],
                         ids=["skin1", "marble", "burley"])
def test_radius_holds_all_but_1e4_of_the_energy(profile) -> None:
    radius = profile.radius()
    total = profile.total_reflectance()
    for c in range(3):
        tail = integrate.quad(lambda r: 2 * math.pi * r * profile.rd([r])[0, c], radius[c], 100 * radius[c],
                              limit=400, epsrel=1e-10)[0]
        assert tail / total[c] == pytest.approx(1e-4, rel=0.02)
    assert profile.max_radius == pytest.approx(radius.max())


def exact_local_term(profile, alpha: float, c: int, weight: str, scales) -> float:
    if weight == "smoothstep":
        wbar = lambda t: 1 - t * t * (3 - 2 * t)  # noqa: E731
    elif weight == "smootherstep":
        wbar = lambda t: 1 - t**3 * (t * (6 * t - 15) + 10)  # noqa: E731
    else:
        wbar = lambda t: 1.0  # noqa: E731
    return radial_integral(lambda r: 2 * math.pi * wbar(r / alpha) * profile.rd([r])[0, c] * r, 0.0, alpha,
                           [s for s in scales if s < alpha])


@pytest.mark.parametrize("weight", ["smoothstep", "smootherstep", "none"])
@pytest.mark.parametrize("which", ["skin1", "ketchup", "burley"])
def test_local_term_table_against_adaptive_quadrature(which: str, weight: str) -> None:
    if which == "burley":
        p = Burley([0.05, 0.5, 0.95], [0.2, 1.0, 5.0])
        lengths = p.mfp
    else:
        p = medium(which)
        lengths = 1.0 / p.sigma_tr
    x = np.geomspace(1e-4, 1e3, 29)  # alpha sigma_tr (dipole) or alpha / mfp (burley)
    worst = 0.0
    for c in range(3):
        alphas = x * lengths[c]
        table = p.local_term(alphas, weight)[:, c]
        scales = dipole_scales(p, c) if which != "burley" else [lengths[c] * f for f in (1e-3, 0.1, 1, 10, 50)]
        for a, t in zip(alphas, table):
            exact = exact_local_term(p, a, c, weight, scales)
            worst = max(worst, abs(t / exact - 1))
    assert worst < 1e-4


def test_local_term_limits() -> None:
    d = medium("skin1")
    b = Burley([0.3, 0.6, 0.9], [1.0, 2.0, 3.0])
    for p, power in ((d, 2.0), (b, 1.0)):
        # -> the total as alpha -> infinity
        assert np.allclose(p.local_term([np.inf])[0], p.total_reflectance(), rtol=1e-6)
        assert np.allclose(p.local_term([1e6])[0], p.total_reflectance(), rtol=1e-6)
        # ~ alpha^2 (dipole) or alpha (Burley) as alpha -> 0
        small = p.local_term([1e-6, 2e-6], "smoothstep")
        assert np.allclose(small[1] / small[0], 2.0**power, rtol=1e-3)
        assert np.all(p.local_term([0.0]) == 0)
        # monotone in alpha
        t = p.local_term(np.geomspace(1e-5, 1e3, 500))
        assert np.all(np.diff(t, axis=0) >= 0)


def test_weights_order_the_local_term() -> None:
    # wbar = 1 - w; smootherstep's w is smaller below t = 1/2 and larger above,
    # but both lie under the unweighted cumulative integral
    p = medium("skin2")
    a = np.geomspace(1e-3, 10, 20)
    none = p.local_term(a, "none")
    assert np.all(p.local_term(a, "smoothstep") < none)
    assert np.all(p.local_term(a, "smootherstep") < none)


def test_profile_dict_round_trip() -> None:
    for p in (medium("marble"), Burley([0.1, 0.2, 0.3], [1, 2, 3], eta=1.4)):
        q = profile_from_dict(p.to_dict())
        assert type(q) is type(p) and q == p
        assert np.array_equal(q.rd([0.1, 1.0]), p.rd([0.1, 1.0]))


@pytest.mark.parametrize(
    "make, words",
    [
        (lambda: Dipole(0.0, 1.0), "sigma_a[0]"),
        (lambda: Dipole([0.1, -1, 0.1], 1.0), "sigma_a[1]"),
        (lambda: Dipole(0.1, [1, 1, float("nan")]), "sigma_s_prime[2]"),
        (lambda: Dipole(0.1, [1, 1]), "sigma_s_prime"),
        (lambda: Dipole.from_albedo_mfp(1.2, 1.0), "albedo[0]"),
        # mfp 0 is a channel without transport (local diffuse): only a negative one is refused
        (lambda: Dipole.from_albedo_mfp(0.5, [1, -1, 1]), "mfp[1]"),
        (lambda: Burley(0.5, 1.0, eta=0.5), "eta"),
        (lambda: Burley([0.5, 1.0, 0.5], 1.0), "albedo[1]"),
        (lambda: profile_from_dict({"kind": "gaussian"}), "gaussian"),
        (lambda: medium("skin1").rd([0.1, float("nan")]), "r[1]"),
        (lambda: medium("skin1").local_term([1.0], "box"), "box"),
    ],
)
def test_bad_profile_parameters_are_named(make, words: str) -> None:
    with pytest.raises(InputError, match=words.replace("[", r"\[").replace("]", r"\]")):
        make()
