"""The profiles' Rd(r) point by point against formulas written out here, from
the papers, independently of the core:

- the dipole of Jensen, Marschner, Levoy & Hanrahan 2001 (their eqs. for
  z_r, z_v, d_r, d_v, sigma_tr and the diffuse Fresnel fit of Egan & Hilgeman);
- normalized diffusion of Christensen & Burley 2015 (diffuse surface
  transmission fit of s).

Radii run from 1e-4 to 30 mean free paths and albedo from 0.01 to 0.99. The
integrator's own Rd table is checked the same way through a one-point cloud.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import pointsss
from pointsss import Burley, Dipole, Integrator, PointCloud

ALBEDOS = [0.01, 0.1, 0.3, 0.5, 0.7, 0.9, 0.99]
ETAS = [1.0, 1.3, 1.5]
RADII_IN_MFP = np.geomspace(1e-4, 30.0, 97)


def fdr_egan_hilgeman(eta: float) -> float:
    """Diffuse Fresnel reflectance, the polynomial fit JMLH 2001 quote."""
    return -1.440 / eta**2 + 0.710 / eta + 0.668 + 0.0636 * eta


def dipole_rd_reference(r: np.ndarray, sigma_a: float, sigma_s_prime: float, eta: float) -> np.ndarray:
    """JMLH 2001: Rd(r) = alpha'/(4 pi) [z_r (1 + s_tr d_r) e^(-s_tr d_r)/d_r^3 + z_v (...)/d_v^3]."""
    sigma_t_prime = sigma_a + sigma_s_prime
    alpha_prime = sigma_s_prime / sigma_t_prime
    sigma_tr = math.sqrt(3.0 * sigma_a * sigma_t_prime)
    fdr = fdr_egan_hilgeman(eta)
    big_a = (1.0 + fdr) / (1.0 - fdr)
    z_r = 1.0 / sigma_t_prime
    z_v = z_r * (1.0 + 4.0 * big_a / 3.0)
    d_r = np.sqrt(r * r + z_r * z_r)
    d_v = np.sqrt(r * r + z_v * z_v)
    real = z_r * (1.0 + sigma_tr * d_r) * np.exp(-sigma_tr * d_r) / d_r**3
    virtual = z_v * (1.0 + sigma_tr * d_v) * np.exp(-sigma_tr * d_v) / d_v**3
    return alpha_prime / (4.0 * math.pi) * (real + virtual)


def dipole_total_reference(alpha_prime: float, eta: float) -> float:
    """JMLH 2001: the dipole's total diffuse reflectance."""
    fdr = fdr_egan_hilgeman(eta)
    big_a = (1.0 + fdr) / (1.0 - fdr)
    root = math.sqrt(3.0 * (1.0 - alpha_prime))
    return 0.5 * alpha_prime * (1.0 + math.exp(-4.0 / 3.0 * big_a * root)) * math.exp(-root)


def burley_rd_reference(r: np.ndarray, albedo: float, mfp: float) -> np.ndarray:
    """Christensen & Burley 2015: R(r) = A s (e^(-s r/l) + e^(-s r/(3 l))) / (8 pi l r),
    s = 1.9 - A + 3.5 (A - 0.8)^2 for diffuse surface transmission."""
    s = 1.9 - albedo + 3.5 * (albedo - 0.8) ** 2
    return albedo * s * (np.exp(-s * r / mfp) + np.exp(-s * r / (3.0 * mfp))) / (8.0 * math.pi * mfp * r)


@pytest.mark.parametrize("eta", ETAS)
@pytest.mark.parametrize("albedo", ALBEDOS)
def test_dipole_rd_matches_jmlh_2001_point_by_point(albedo, eta):
    # three channels with different mean free paths (scene units)
    mfp = (0.5, 1.0, 3.0)
    profile = Dipole.from_albedo_mfp((albedo,) * 3, mfp, eta)
    for c, ell in enumerate(mfp):
        r = RADII_IN_MFP * ell
        want = dipole_rd_reference(r, float(profile.sigma_a[c]), float(profile.sigma_s_prime[c]), eta)
        got = profile.rd(r)[:, c]
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=0.0)
    # the artist inversion hits the asked albedo through the paper's total formula
    for c in range(3):
        assert dipole_total_reference(float(profile.alpha_prime[c]), eta) == pytest.approx(albedo, rel=1e-9)
    np.testing.assert_allclose(profile.total_reflectance(), albedo, rtol=1e-9)
    # and the mean free path is 1 / sigma_tr
    sigma_t_prime = profile.sigma_a + profile.sigma_s_prime
    np.testing.assert_allclose(1.0 / np.sqrt(3.0 * profile.sigma_a * sigma_t_prime), mfp, rtol=1e-10)


@pytest.mark.parametrize("albedo", ALBEDOS)
def test_burley_rd_matches_christensen_burley_2015_point_by_point(albedo):
    mfp = (0.5, 1.0, 3.0)
    profile = Burley((albedo,) * 3, mfp)
    for c, ell in enumerate(mfp):
        r = RADII_IN_MFP * ell
        np.testing.assert_allclose(profile.rd(r)[:, c], burley_rd_reference(r, albedo, ell), rtol=1e-12, atol=0.0)
    # normalised: it integrates to the albedo
    np.testing.assert_allclose(profile.total_reflectance(), albedo, rtol=1e-9)


def test_rd_differs_per_channel_in_the_right_order():
    """A channel swap in the core would pass a grey test: here the channels differ."""
    profile = Burley((0.2, 0.5, 0.8), (1.0, 2.0, 4.0))
    r = np.array([0.5, 2.0, 8.0])
    for c, (a, ell) in enumerate(zip((0.2, 0.5, 0.8), (1.0, 2.0, 4.0))):
        np.testing.assert_allclose(profile.rd(r)[:, c], burley_rd_reference(r, a, ell), rtol=1e-12)


@pytest.mark.parametrize("kind", ["dipole", "burley"])
def test_integrator_rd_table_matches_the_reference_through_a_one_point_cloud(kind):
    """The traversal reads Rd from its own table: one tiny point of area A and
    irradiance 1 seen from distance r gives Rd(r) A, within the table's error."""
    albedo, mfp = (0.3, 0.6, 0.9), (0.5, 1.0, 2.0)
    profile = Dipole.from_albedo_mfp(albedo, mfp, 1.3) if kind == "dipole" else Burley(albedo, mfp)
    area = 1e-10
    irradiance = np.array([[1.0, 2.0, 4.0]])
    cloud = PointCloud(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]), np.array([area]), irradiance)
    # each point's own traversal (no packets: a packet would take the point as a node of its far field's
    # expansion, which is not the table's value)
    integ = Integrator(cloud, profile, disk=False, packets=False)
    r = np.geomspace(1e-3, 8.0, 40)  # below the culling radius of every channel
    points = np.stack([r, np.zeros_like(r), np.zeros_like(r)], axis=1)
    normals = np.tile([0.0, 0.0, 1.0], (r.size, 1))
    got = integ.exitance(points, normals, np.zeros((r.size, 3)))
    for c in range(3):
        if kind == "dipole":
            want = dipole_rd_reference(r, float(profile.sigma_a[c]), float(profile.sigma_s_prime[c]), 1.3)
        else:
            want = burley_rd_reference(r, albedo[c], mfp[c])
        inside = r < profile.radius()[c]
        np.testing.assert_allclose(got[inside, c], want[inside] * area * irradiance[0, c], rtol=2e-3)


def test_public_names_are_the_ones_the_reference_uses():
    assert pointsss.Dipole is Dipole and pointsss.Burley is Burley
