"""Regressions of one cleanup round: the physical form's Burley length."""

from __future__ import annotations

import numpy as np
import pytest

import scenes
from pointsss.profiles import Burley
from pointsss.scene import load_scene, open_stage
from test_profiles_independent import burley_rd_reference, dipole_total_reference

SIGMA_A = np.array(scenes.SKIN1_SIGMA_A_MM)  # per mm
SIGMA_S_PRIME = np.array(scenes.SKIN1_SIGMA_S_PRIME_MM)


def _dipole_total(sigma_a: np.ndarray, sigma_s_prime: np.ndarray, eta: float) -> np.ndarray:
    """(3,) the dipole's total diffuse reflectance per channel (JMLH 2001)."""
    return np.array([dipole_total_reference(s / (a + s), eta) for a, s in zip(sigma_a, sigma_s_prime)])


def _burley_rd(r: np.ndarray, albedo: np.ndarray, ell: np.ndarray) -> np.ndarray:
    """(len(r), 3) Christensen & Burley 2015 in closed form per channel: d = l / s(A) with
    s = 1.9 - A + 3.5 (A - 0.8)^2 (diffuse surface transmission)."""
    return np.column_stack([burley_rd_reference(r, a, l) for a, l in zip(albedo, ell)])


@pytest.mark.parametrize("mpu", [0.001, 0.01])
def test_physical_burley_takes_the_mean_free_path_one_over_sigma_t(tmp_path, mpu):
    eta = 1.3
    stage = scenes.make_plane_stage(tmp_path / "skin.usda", meters_per_unit=mpu, form="physical",
                                    material_kwargs={"sigma_a": tuple(SIGMA_A), "eta": eta, "profile": "burley",
                                                     "sigma_s_prime": tuple(SIGMA_S_PRIME)})
    material = load_scene(open_stage(stage), 1).meshes[0].material
    prof = material.make_profile()
    assert isinstance(prof, Burley)
    mm = 1000.0 * mpu  # mm per scene unit
    sigma_a, sigma_s = SIGMA_A * mm, SIGMA_S_PRIME * mm  # per scene unit
    ell = 1.0 / (sigma_a + sigma_s)
    albedo = _dipole_total(sigma_a, sigma_s, eta)
    assert np.allclose(prof.mfp, ell, rtol=1e-6)
    assert np.allclose(prof.total_reflectance(), albedo, rtol=1e-6)
    r = np.geomspace(1e-3, 10.0, 40) * float(ell.max())
    assert np.allclose(prof.rd(r), _burley_rd(r, albedo, ell), rtol=1e-6)
    # the length it was handed before, the dipole's 1/sigma_tr, is 2.8 / 1.4 / 1.0 x longer here: far off
    sigma_tr = np.sqrt(3.0 * sigma_a * (sigma_a + sigma_s))
    assert not np.allclose(prof.rd(r), _burley_rd(r, albedo, 1.0 / sigma_tr), rtol=0.1)


def test_physical_burley_agrees_with_the_same_medium_authored_as_albedo_and_mfp(tmp_path):
    # an artist form handing Burley the same A and l gives the same profile
    eta = 1.3
    physical = scenes.make_plane_stage(tmp_path / "p.usda", meters_per_unit=0.001, form="physical",
                                       material_kwargs={"sigma_a": tuple(SIGMA_A), "eta": eta, "profile": "burley",
                                                        "sigma_s_prime": tuple(SIGMA_S_PRIME)})
    prof = load_scene(open_stage(physical), 1).meshes[0].material.make_profile()
    albedo = _dipole_total(SIGMA_A, SIGMA_S_PRIME, eta)
    artist = scenes.make_plane_stage(tmp_path / "a.usda", meters_per_unit=0.001, form="standard_surface",
                                     material_kwargs={"color": tuple(albedo), "scale": 1.0, "eta": eta,
                                                      "radius": tuple(1.0 / (SIGMA_A + SIGMA_S_PRIME))})
    same = load_scene(open_stage(artist), 1).meshes[0].material.make_profile()
    r = np.geomspace(1e-3, 10.0, 20)
    assert np.allclose(prof.rd(r), same.rd(r), rtol=1e-5)
