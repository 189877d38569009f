"""Per-point profiles (the 2D albedo x r/mfp table) and material inputs read
from textures (OpenImageIO's TextureSystem) through bake and evaluation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate

from pointsss import Burley, Dipole, Integrator, PointCloud, brute_force_exitance
from pointsss.profile_table import table_for
from pointsss.profiles import MAX_ALBEDO

UP = (0.0, 0.0, 1.0)
KINDS = {"burley": lambda a, l: Burley(a, l, eta=1.3), "dipole": lambda a, l: Dipole.from_albedo_mfp(a, l, 1.3)}
# albedos between the table's nodes, over the whole range
BETWEEN_NODES = [0.0025, 0.0137, 0.305, 0.555, 0.7975, 0.895, 0.9337, 0.97, 0.985, 0.9985]


def radii(mfp: float) -> np.ndarray:
    return np.geomspace(1e-3, 12.0, 500) * mfp


# ---------------------------------------------------------------------------
# the 2D table


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_table_is_the_1d_profile_at_its_nodes(kind: str) -> None:
    table = table_for(kind, 1.3)
    nodes = table.albedo_nodes
    mfp = 0.37
    for a in nodes[1::17]:  # node 0 stands for albedo 0 with the tiny-albedo shape
        ref = KINDS[kind](a, mfp)
        r = radii(mfp)
        # to rounding (the dipole's alpha' is inverted once for mfp 1 and once for this mfp)
        np.testing.assert_allclose(table.rd(r, a, mfp)[:, 0], ref.rd(r)[:, 0], rtol=1e-7)
        np.testing.assert_allclose(table.local_term(r, a, mfp)[:, 0], ref.local_term(r)[:, 0], rtol=1e-7)


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_table_between_nodes_against_the_closed_form(kind: str) -> None:
    """The closed-form profile of that albedo against the table's blend: the
    local term within 0.1 %, Rd within 0.1 % weighted by its energy (r^2 Rd per log r)."""
    mfp = 2.5
    r = radii(mfp)
    for a in BETWEEN_NODES:
        ref = KINDS[kind](a, mfp)
        rd, rd_ref = table_for(kind, 1.3).rd(r, a, mfp)[:, 0], ref.rd(r)[:, 0]
        energy_err = np.sum(np.abs(rd - rd_ref) * r * r) / np.sum(rd_ref * r * r)
        assert energy_err < 1e-3, (a, energy_err)
        t = table_for(kind, 1.3).local_term(r, a, mfp)[:, 0]
        t_ref = ref.local_term(r)[:, 0]
        assert np.max(np.abs(t - t_ref) / t_ref) < 1e-3, a


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_table_normalisation_per_albedo(kind: str) -> None:
    """Int Rd 2 pi r dr of the table equals the albedo (quadrature, at and between nodes)."""
    table = table_for(kind, 1.3)
    mfp = 0.8
    for a in [0.01, 0.2, 0.45, 0.6125, 0.8, 0.91, 0.99, 0.998]:
        assert table.total_reflectance([a] * 3)[0, 0] == pytest.approx(a, rel=1e-12)

        def f(r: float) -> float:
            return float(table.rd(np.array([r]), a, mfp)[0, 0]) * 2.0 * math.pi * r

        edges = [0.0, 1e-4 * mfp, 1e-2 * mfp, 0.1 * mfp, mfp, 5 * mfp, 20 * mfp, 80 * mfp]
        total = sum(integrate.quad(f, lo, hi, limit=200)[0] for lo, hi in zip(edges[:-1], edges[1:]))
        assert total == pytest.approx(a, rel=2e-3), (kind, a, total)
        # the local term's table tends to the total for a disk holding the whole profile
        assert table.local_term([1e6 * mfp], a, mfp, "none")[0, 0] == pytest.approx(a, rel=1e-3)


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_table_albedo_near_zero_and_one(kind: str) -> None:
    table = table_for(kind, 1.3)
    r = radii(1.0)
    # albedo 0 reflects nothing; a tiny albedo scales the limit shape: finite, its own total
    assert np.all(table.rd(r, 0.0, 1.0) == 0.0)
    assert np.all(table.local_term(r, 0.0, 1.0) == 0.0)
    for a in (1e-6, 1e-4, 3e-3):
        rd = table.rd(r, a, 1.0)
        assert np.all(np.isfinite(rd)) and np.all(rd >= 0.0)
        assert table.total_reflectance([a] * 3)[0, 0] == pytest.approx(a, rel=1e-9)
        ref = KINDS[kind](a, 1.0)
        t, t_ref = table.local_term(r, a, 1.0)[:, 0], ref.local_term(r)[:, 0]
        assert np.max(np.abs(t - t_ref) / t_ref) < 2e-3
    # near 1: the last node is MAX_ALBEDO; above it (an albedo of 1) is clamped there
    for a in (0.9989, MAX_ALBEDO, 1.0):
        rd = table.rd(r, a, 1.0)
        assert np.all(np.isfinite(rd)) and np.all(rd > 0.0)
        assert table.total_reflectance([a] * 3)[0, 0] == pytest.approx(min(a, MAX_ALBEDO), rel=1e-9)
    np.testing.assert_allclose(table.rd(r, 1.0, 1.0), table.rd(r, MAX_ALBEDO, 1.0), rtol=0.0)
    ref = KINDS[kind](MAX_ALBEDO, 1.0)
    np.testing.assert_allclose(table.rd(r, MAX_ALBEDO, 1.0)[:, 0], ref.rd(r)[:, 0], rtol=1e-7)


def test_table_scales_with_the_mean_free_path() -> None:
    """Rd(r; A, l) = g_A(r/l) / l^2, per channel with its own parameters."""
    table = table_for("burley", 1.3)
    r = radii(1.0)
    a = np.tile([0.3, 0.6, 0.75], (len(r), 1))  # node albedos
    one = table.rd(r, a, 1.0)
    three = table.rd(3.0 * r, a, 3.0)
    np.testing.assert_allclose(three * 9.0, one, rtol=1e-9)
    per_channel = table.rd(r, a, np.tile([1.0, 2.0, 0.5], (len(r), 1)))
    np.testing.assert_allclose(per_channel[:, 1], Burley(0.6, 2.0).rd(r)[:, 0], rtol=1e-9)
    np.testing.assert_allclose(per_channel[:, 2], Burley(0.75, 0.5).rd(r)[:, 0], rtol=1e-9)


# ---------------------------------------------------------------------------
# the integrator with per-point parameters


def plane_cloud(spacing: float, half: float, seed: int = 3, irradiance=1.0) -> PointCloud:
    rng = np.random.default_rng(seed)
    n = int(math.ceil(half / spacing))
    g = np.arange(-n, n + 1) * spacing
    x, y = np.meshgrid(g, g)
    p = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    p[:, :2] += rng.uniform(-0.5, 0.5, (len(p), 2)) * spacing
    e = np.broadcast_to(np.asarray(irradiance, np.float64), (len(p), 3))
    return PointCloud(p, np.tile(UP, (len(p), 1)), np.full(len(p), spacing * spacing), e)


def queries(m: int, half: float, seed: int = 5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-half, half, (m, 2)), np.zeros(m)]


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_constant_point_parameters_match_the_constant_profile(kind: str) -> None:
    """The same albedo and mfp at every point: the table path within 0.1 % of the 1D profile's;
    the brute-force sums agree to rounding (node albedos)."""
    albedo, mfp = (0.8, 0.5, 0.3), (0.5, 0.25, 0.1)
    prof = KINDS[kind](albedo, mfp)
    cloud = plane_cloud(0.05, 3.0)
    q = queries(300, 1.0)
    nrm, e = np.tile(UP, (len(q), 1)), np.ones((len(q), 3))
    integ = Integrator(cloud, prof)
    const = integ.exitance(q, nrm, e)
    per_point = integ.exitance_terms(q, nrm, e, albedo=np.tile(albedo, (len(q), 1)),
                                     mfp=np.tile(mfp, (len(q), 1)))["exitance"]
    assert np.max(np.abs(per_point - const) / const) < 1e-3
    bf = brute_force_exitance(cloud, prof, q[:20])
    bf_pp = brute_force_exitance(cloud, prof, q[:20], albedo=albedo, mfp=mfp)
    np.testing.assert_allclose(bf_pp, bf, rtol=1e-9)


def test_each_point_takes_its_own_albedo_and_mfp() -> None:
    """Points with different parameters on one uniformly lit plane: each gets M = A E (its own
    total) far from the edges; the exact sum takes each point's own profile."""
    cloud = plane_cloud(0.04, 4.0, irradiance=2.0)
    rng = np.random.default_rng(11)
    m = 200
    q = queries(m, 0.8)
    albedo = rng.uniform(0.05, 0.99, (m, 3))
    mfp = rng.uniform(0.05, 0.3, (m, 3))
    prof = Burley(0.5, 0.1)  # kind and eta only: the points' own parameters are used
    nrm, e = np.tile(UP, (m, 1)), np.full((m, 3), 2.0)
    got = Integrator(cloud, prof).exitance_terms(q, nrm, e, albedo=albedo, mfp=mfp)["exitance"]
    np.testing.assert_allclose(got, 2.0 * albedo, rtol=0.03)
    # the plain sum is splotchy at spacings near the mfp (what the disk corrects), right on average
    plain = Integrator(cloud, prof, disk=False).exitance_terms(q, nrm, e, albedo=albedo, mfp=mfp)["exitance"]
    assert np.mean(plain / (2.0 * albedo)) == pytest.approx(1.0, abs=0.03)
    # the exact sum with each point's own parameters is the exact sum of that point's own 1D profile
    pp = brute_force_exitance(cloud, prof, q[:6], albedo=albedo[:6], mfp=mfp[:6])
    for i in range(6):
        one = brute_force_exitance(cloud, Burley(albedo[i], mfp[i]), q[i:i + 1])[0]
        np.testing.assert_allclose(pp[i], one, rtol=1e-3)


def test_zero_mfp_channel_is_local_diffuse_per_point() -> None:
    cloud = plane_cloud(0.05, 2.0, irradiance=3.0)
    q = queries(50, 0.5)
    albedo = np.tile([0.4, 0.6, 0.7], (50, 1))
    mfp = np.tile([0.2, 0.0, 0.1], (50, 1))
    e = np.full((50, 3), 3.0)
    res = Integrator(cloud, Burley(0.5, 0.1)).exitance_terms(q, np.tile(UP, (50, 1)), e, albedo=albedo, mfp=mfp)
    np.testing.assert_allclose(res["exitance"][:, 1], 3.0 * 0.6, rtol=1e-12)
    assert np.all(res["global"][:, 1] == 0.0)


def test_per_point_parameters_are_checked() -> None:
    from pointsss.errors import InputError

    cloud = plane_cloud(0.1, 1.0)
    integ = Integrator(cloud, Burley(0.5, 0.1))
    q = queries(4, 0.5)
    nrm, e = np.tile(UP, (4, 1)), np.ones((4, 3))
    with pytest.raises(InputError, match="both or neither"):
        integ.exitance_terms(q, nrm, e, albedo=np.full((4, 3), 0.5))
    with pytest.raises(InputError, match=r"mfp\[2\]"):
        integ.exitance_terms(q, nrm, e, albedo=np.full((4, 3), 0.5), mfp=[[1, 1, 1]] * 2 + [[1, -1, 1]] + [[1, 1, 1]])
    with pytest.raises(InputError, match=r"albedo\[0\]"):
        integ.exitance_terms(q, nrm, e, albedo=np.full((4, 3), np.nan), mfp=np.ones((4, 3)))
