"""Hard cases and bad input for the core: every bad array raises InputError
naming the array and its first bad index; no output is ever silently NaN."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pointsss import Burley, Dipole, Integrator, PointCloud, brute_force_exitance
from pointsss.errors import InputError
from pointsss.integrator import DEFAULT_DISK_SCALE

SKIN1 = Dipole((0.032, 0.17, 0.48), (0.74, 0.88, 1.01), 1.3)
UP = (0.0, 0.0, 1.0)


def grid(spacing: float, n: int, rng, jitter: float = 0.5) -> np.ndarray:
    g = (np.arange(n) - (n - 1) / 2) * spacing
    x, y = np.meshgrid(g, g)
    p = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    p[:, :2] += rng.uniform(-jitter, jitter, (len(p), 2)) * spacing
    return p


def ups(m: int) -> np.ndarray:
    return np.tile(UP, (m, 1))


def cloud_of(p: np.ndarray, spacing: float, e: float = 1.0, **kw) -> PointCloud:
    return PointCloud(p, ups(len(p)), np.full(len(p), spacing * spacing), np.full((len(p), 3), e), **kw)


def test_mfp_far_below_the_spacing() -> None:
    # all the light comes out where it went in: the disk gives E * total exactly
    rng = np.random.default_rng(1)
    h = 1.0
    prof = Dipole.from_albedo_mfp([0.3, 0.6, 0.9], h / 1000)
    cloud = cloud_of(grid(h, 30, rng), h)
    q = np.column_stack([rng.uniform(-5, 5, (100, 2)), np.zeros(100)])
    disk = Integrator(cloud, prof).exitance(q, ups(100), np.ones((100, 3)))
    assert np.allclose(disk, prof.total_reflectance(), rtol=1e-4)
    plain = Integrator(cloud, prof, disk=False).exitance(q, ups(100), np.ones((100, 3)))
    assert np.all(np.isfinite(plain)) and np.all(plain >= 0)


def patch_integral(prof, q: np.ndarray, half: float) -> np.ndarray:
    """Int Rd dA over the square [-half, half]^2 seen from q, in polar
    coordinates about q: (1/2pi) Int T_none(R(theta)) dtheta."""
    theta = (np.arange(4096) + 0.5) * (2 * np.pi / 4096)
    out = []
    for x, y, _ in q:
        c, s = np.cos(theta), np.sin(theta)
        with np.errstate(divide="ignore"):
            tx = np.where(c > 0, (half - x) / c, np.where(c < 0, (-half - x) / c, np.inf))
            ty = np.where(s > 0, (half - y) / s, np.where(s < 0, (-half - y) / s, np.inf))
        out.append(prof.local_term(np.minimum(tx, ty), "none").mean(axis=0))
    return np.asarray(out)


def test_mfp_far_above_the_spacing() -> None:
    # the whole patch lies well inside one mean free path
    rng = np.random.default_rng(2)
    h = 1.0
    for prof in (Dipole.from_albedo_mfp([0.3, 0.6, 0.9], 1000 * h), Burley([0.3, 0.6, 0.9], 1000 * h)):
        cloud = cloud_of(grid(h, 40, rng), h)
        q = np.column_stack([rng.uniform(-10, 10, (50, 2)), np.zeros(50)])
        ref = patch_integral(prof, q, 20 * h)
        got = Integrator(cloud, prof).exitance(q, ups(50), np.ones((50, 3)))
        assert np.allclose(got, ref, rtol=0.02), type(prof).__name__
        if isinstance(prof, Dipole):  # Rd is flat here: even the plain sum holds
            plain = Integrator(cloud, prof, disk=False).exitance(q, ups(50), np.ones((50, 3)))
            assert np.allclose(plain, ref, rtol=0.02)


@pytest.mark.parametrize("albedo", [0.001, 0.999])
def test_extreme_albedo_on_a_uniform_plane(albedo: float) -> None:
    rng = np.random.default_rng(3)
    prof = Dipole.from_albedo_mfp([albedo] * 3, [0.5, 1.0, 2.0])
    assert np.allclose(prof.total_reflectance(), albedo, rtol=1e-9)
    h = 0.5
    n = int(2 * (prof.max_radius + 2) / h)
    cloud = cloud_of(grid(h, n, rng), h)
    q = np.column_stack([rng.uniform(-1, 1, (100, 2)), np.zeros(100)])
    got = Integrator(cloud, prof).exitance(q, ups(100), np.ones((100, 3)))
    plain = Integrator(cloud, prof, disk=False).exitance(q, ups(100), np.ones((100, 3)))
    # at albedo 0.999 the dipole's real source sits at 0.055 mfp: Rd ~ 1/r^3 far
    # inside the disk, and the few nearest samples dominate even w Rd
    err = np.sqrt(np.mean((got / albedo - 1) ** 2))
    assert err < (0.02 if albedo < 0.5 else 0.06)
    assert err < np.sqrt(np.mean((plain / albedo - 1) ** 2))


def test_coincident_and_zero_area_points() -> None:
    rng = np.random.default_rng(4)
    h = 0.5
    p = grid(h, 40, rng)
    base = cloud_of(p, h)
    # every point twice with half the area, plus zero-area points with a huge irradiance
    zero = p[::7] + 0.01
    pp = np.concatenate([p, p, zero])
    areas = np.concatenate([np.full(2 * len(p), h * h / 2), np.zeros(len(zero))])
    e = np.concatenate([np.ones((2 * len(p), 3)), np.full((len(zero), 3), 1e30)])
    dup = PointCloud(pp, ups(len(pp)), areas, e)
    q = np.column_stack([rng.uniform(-3, 3, (100, 2)), np.zeros(100)])
    ref = brute_force_exitance(base, SKIN1, q)
    # zero-area points add nothing; duplicates sum to about the same (only the
    # own-disk average of the nearest sample changes with its area)
    zero_only = PointCloud(np.concatenate([p, zero]), ups(len(p) + len(zero)),
                           np.concatenate([np.full(len(p), h * h), np.zeros(len(zero))]),
                           np.concatenate([np.ones((len(p), 3)), np.full((len(zero), 3), 1e30)]))
    assert np.allclose(brute_force_exitance(zero_only, SKIN1, q), ref, rtol=1e-6)  # float32 positions, new origin
    assert np.allclose(brute_force_exitance(dup, SKIN1, q), ref, rtol=0.06)
    plain = Integrator(dup, SKIN1, disk=False).exitance(q, ups(100), np.ones((100, 3)))
    assert np.allclose(plain, brute_force_exitance(dup, SKIN1, q), rtol=0.01)
    # the disk method against the continuous integral over the patch, with and without duplicates
    truth = patch_integral(SKIN1, q, 20 * h)
    for cloud in (base, dup):
        disk = Integrator(cloud, SKIN1).exitance(q, ups(100), np.ones((100, 3)))
        assert np.sqrt(np.mean((disk / truth - 1) ** 2)) < 0.03
    at_points = Integrator(dup, SKIN1).exitance(p[:50], ups(50), np.ones((50, 3)))
    assert np.all(np.isfinite(at_points)) and np.all(at_points > 0)
    # all points at one spot: finite, and the disk has radius 0
    same = PointCloud(np.zeros((20, 3)), ups(20), np.full(20, 0.01), np.ones((20, 3)))
    t = Integrator(same, SKIN1).exitance_terms(np.zeros((1, 3)), ups(1), np.ones((1, 3)))
    assert np.all(np.isfinite(t["exitance"])) and np.all(t["alpha"][0] == 0)
    b = Integrator(same, Burley(0.5, 1.0)).exitance(np.zeros((1, 3)), ups(1), np.ones((1, 3)))
    assert np.all(np.isfinite(b)) and np.all(b > 0)


def test_k_above_n_empty_cloud_and_one_point() -> None:
    rng = np.random.default_rng(5)
    few = cloud_of(grid(1.0, 2, rng), 1.0)  # 4 points
    t = Integrator(few, SKIN1, k=10).exitance_terms([[0.3, 0.2, 0.0]], ups(1), np.ones((1, 3)))
    dist, _ = few.knn([[0.3, 0.2, 0.0]], 4)
    assert t["scale"][0] == pytest.approx(dist[0, -1])
    one = Integrator(few, SKIN1, k=10, alpha_rule="scale").exitance_terms([[0.3, 0.2, 0.0]], ups(1), np.ones((1, 3)))
    assert np.all(one["alpha"][0] == pytest.approx(DEFAULT_DISK_SCALE * dist[0, -1]))
    assert np.all(np.isfinite(t["exitance"]))
    empty = PointCloud(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)))
    assert empty.n_points == 0 and empty.n_chunks == 0
    for disk in (True, False):
        out = Integrator(empty, SKIN1, disk=disk).exitance(np.ones((3, 3)), ups(3), np.ones((3, 3)))
        assert np.array_equal(out, np.zeros((3, 3)))
    assert np.array_equal(brute_force_exitance(empty, SKIN1, np.ones((2, 3))), np.zeros((2, 3)))
    assert Integrator(empty, SKIN1).exitance(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3))).shape == (0, 3)
    one = PointCloud([[1.0, 2.0, 3.0]], [UP], [0.04], [[1.0, 2.0, 3.0]])
    q = np.array([[1.0, 2.0, 3.0], [1.5, 2.0, 3.0]])
    ref = brute_force_exitance(one, SKIN1, q)
    assert np.allclose(ref[1], SKIN1.rd([0.5])[0] * [1, 2, 3] * 0.04)
    assert np.allclose(Integrator(one, SKIN1, disk=False).exitance(q, ups(2), np.ones((2, 3))), ref)
    assert np.all(np.isfinite(Integrator(one, SKIN1).exitance(q, ups(2), np.ones((2, 3)))))


def test_irradiance_above_half_float_range() -> None:
    rng = np.random.default_rng(6)
    h = 0.5
    p = grid(h, 80, rng)
    big = 1e6  # far above 65504, the largest half float
    cloud = cloud_of(p, h, e=big)
    assert np.all(cloud.irradiance == np.float32(big))
    assert np.all(cloud.to_arrays()["node_irradiance"][cloud.to_arrays()["node_group"] >= 0] == pytest.approx(big))
    q = np.column_stack([rng.uniform(-1, 1, (50, 2)), np.zeros(50)])
    got = Integrator(cloud, SKIN1).exitance(q, ups(50), np.full((50, 3), big, np.float32))
    assert np.all(np.isfinite(got))
    small = Integrator(cloud_of(p, h, e=1.0), SKIN1).exitance(q, ups(50), np.ones((50, 3)))
    assert np.allclose(got, big * small, rtol=1e-5)


# -- bad input ----------------------------------------------------------------

def good(n: int = 6):
    rng = np.random.default_rng(0)
    return [rng.normal(size=(n, 3)), ups(n), np.full(n, 0.1), np.ones((n, 3))]


def with_value(args, which: int, index, value):
    args = [np.array(a, dtype=np.float64) for a in args]
    args[which][index] = value
    return args


@pytest.mark.parametrize(
    "args, message",
    [
        (with_value(good(), 0, (3, 1), np.nan), r"positions\[3\]"),
        (with_value(good(), 0, (4, 0), np.inf), r"positions\[4\]"),
        (with_value(good(), 1, (2, 2), np.nan), r"normals\[2\]"),
        (with_value(good(), 2, 5, -1.0), r"areas\[5\] is negative"),
        (with_value(good(), 2, 1, np.inf), r"areas\[1\]"),
        (with_value(good(), 3, (2, 0), -0.5), r"irradiance\[2\] is negative"),
        (with_value(good(), 3, (0, 1), np.nan), r"irradiance\[0\]"),
        (with_value(good(), 3, (3, 1), 1e39), r"irradiance\[3\] overflows float32"),
        ([good()[0][:, :2]] + good()[1:], r"positions must have shape \(N, 3\)"),
        (good()[:2] + [np.full((6, 1), 0.1), good()[3]], r"areas must have shape \(6,\)"),
        (good()[:3] + [np.ones((5, 3))], r"irradiance must have shape \(6, 3\)"),
        ([good()[0].astype(complex)] + good()[1:], r"positions must be a real numeric array"),
        ([np.array([["a", "b", "c"]] * 6)] + good()[1:], r"positions must be a real numeric array"),
    ],
)
def test_bad_cloud_arrays_are_named(args, message: str) -> None:
    with pytest.raises(InputError, match=message):
        PointCloud(*args)
    assert issubclass(InputError, ValueError)


def test_bad_groups_and_settings() -> None:
    p, n, a, e = good()
    with pytest.raises(InputError, match=r"groups\[2\]"):
        PointCloud(p, n, a, e, groups=[0, 0, -1, 0, 0, 0])
    with pytest.raises(InputError, match="groups must hold integers"):
        PointCloud(p, n, a, e, groups=np.full(6, 0.5))
    cloud = PointCloud(p, n, a, e)
    for kw, word in (({"k": 0}, "k"), ({"disk_scale": -1}, "disk_scale"), ({"max_solid_angle": np.nan}, "max_solid_angle"),
                     ({"weight": "box"}, "weight"), ({"threads": -2}, "threads")):
        with pytest.raises(InputError, match=word):
            Integrator(cloud, SKIN1, **kw)
    it = Integrator(cloud, SKIN1)
    with pytest.raises(InputError, match=r"points\[1\]"):
        it.exitance([[0, 0, 0], [np.nan, 0, 0]], ups(2), np.ones((2, 3)))
    with pytest.raises(InputError, match=r"irradiance\[0\] is negative"):
        it.exitance([[0, 0, 0]], ups(1), [[-1, 0, 0]])
    with pytest.raises(InputError, match=r"normals must have shape \(2, 3\)"):
        it.exitance(np.zeros((2, 3)), ups(3), np.ones((2, 3)))
    with pytest.raises(InputError, match=r"groups\[0\]"):
        it.exitance([[0, 0, 0]], ups(1), np.ones((1, 3)), groups=[-3])
    with pytest.raises(InputError, match="k must be"):
        cloud.knn([[0, 0, 0]], 0)
    with pytest.raises(InputError, match="cloud must be"):
        Integrator("cloud", SKIN1)
    with pytest.raises(InputError, match="profile must be"):
        brute_force_exitance(cloud, "skin", [[0, 0, 0]])


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(0, 60),
    seed=st.integers(0, 2**31),
    scale=st.sampled_from([1e-4, 1.0, 1e4]),
    offset=st.sampled_from([0.0, 1e5]),
    disk=st.booleans(),
    burley=st.booleans(),
)
def test_output_is_always_finite_and_nonnegative(n, seed, scale, offset, disk, burley) -> None:
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3)) * scale + offset
    p[: n // 3] = p[0] if n else p[: n // 3]  # some coincident points
    a = rng.uniform(0, 1, n) * scale * scale
    a[::4] = 0.0
    e = rng.uniform(0, 1e5, (n, 3)).astype(np.float32)
    prof = Burley([0.2, 0.5, 0.8], [scale] * 3) if burley else Dipole.from_albedo_mfp([0.2, 0.5, 0.8], [scale] * 3)
    cloud = PointCloud(p, ups(n), a, e, leaf_size=2, chunk_size=16)
    q = np.concatenate([p[:10], rng.normal(size=(5, 3)) * scale + offset])
    out = Integrator(cloud, prof, disk=disk, k=int(rng.integers(1, 12))).exitance_terms(
        q, ups(len(q)), rng.uniform(0, 10, (len(q), 3)))
    for key in ("exitance", "local", "global", "alpha"):
        assert np.all(np.isfinite(out[key])) and np.all(out[key] >= 0), key
    bf = brute_force_exitance(cloud, prof, q)
    assert np.all(np.isfinite(bf)) and np.all(bf >= 0)
    assert math.isfinite(float(out["nodes"].sum()))
