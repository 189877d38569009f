"""Exact unpolarised Fresnel transmittance against closed forms."""

import numpy as np
import pytest
from scipy import integrate

from pointsss.lighting import fresnel_transmittance, fresnel_transmittance_hemispherical


def walter_reflectance(eta, c):
    """Fresnel reflectance in the g-form of Walter et al. 2007 (eq. 22), an independent formula."""
    g2 = eta * eta - 1.0 + c * c
    if g2 < 0:
        return 1.0
    g = np.sqrt(g2)
    a = (g - c) / (g + c)
    b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0)
    return 0.5 * a * a * (1.0 + b * b)


@pytest.mark.parametrize("eta", [1.0, 1.33, 1.4, 1.5, 2.0, 2.5])
def test_normal_incidence(eta):
    assert fresnel_transmittance(eta, 1.0) == pytest.approx(1.0 - ((eta - 1) / (eta + 1)) ** 2, rel=1e-12)


@pytest.mark.parametrize("eta", [1.2, 1.5, 0.75])
def test_matches_independent_form_at_all_angles(eta):
    c = np.linspace(0.01, 1.0, 50)
    ours = fresnel_transmittance(eta, c)
    ref = np.array([1.0 - walter_reflectance(eta, ci) for ci in c])
    np.testing.assert_allclose(ours, ref, atol=1e-12)


def test_grazing_and_unit_index():
    for eta in (1.1, 1.5, 2.0):
        assert fresnel_transmittance(eta, 0.0) == 0.0
        assert fresnel_transmittance(eta, 1e-6) < 1e-4
        assert np.all(np.diff(fresnel_transmittance(eta, np.linspace(0, 1, 200))) >= 0)  # monotone
    np.testing.assert_array_equal(fresnel_transmittance(1.0, np.linspace(1e-3, 1, 7)), 1.0)


def test_total_internal_reflection_and_range():
    eta = 0.7  # leaving a denser medium: critical cos θ = sqrt(1 - η²)
    crit = np.sqrt(1 - eta**2)
    assert fresnel_transmittance(eta, crit * 0.99) == 0.0
    assert fresnel_transmittance(eta, crit * 1.05) > 0.0
    ft = fresnel_transmittance(np.array([[1.3], [0.6]]), np.linspace(-1, 2, 31))  # broadcasts, clamps
    assert ft.shape == (2, 31) and np.all((ft >= 0) & (ft <= 1))


@pytest.mark.parametrize("eta", [1.0, 1.33, 1.5, 2.0])
def test_hemispherical_average_against_quadrature(eta):
    ref, _ = integrate.quad(lambda mu: 2 * mu * fresnel_transmittance(eta, mu), 0, 1, epsabs=1e-13)
    assert fresnel_transmittance_hemispherical(eta) == pytest.approx(ref, rel=1e-9)
    # water's external diffuse reflectance is about 6.6 %
    if eta == 1.33:
        assert 1 - ref == pytest.approx(0.066, abs=0.003)
