"""PointCloud and its tree: order, aggregates, kNN, flat arrays, partial loads."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pointsss import Dipole, Integrator, PointCloud, brute_force_exitance
from pointsss.errors import InputError

SKIN1 = Dipole((0.032, 0.17, 0.48), (0.74, 0.88, 1.01), 1.3)
SKIN1_CM = Dipole((0.32, 1.7, 4.8), (7.4, 8.8, 10.1), 1.3)  # the same per cm, read as per mm: shorter range


def random_cloud(n: int, seed: int = 0, groups: int | None = None, **kw):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-10, 10, (n, 3))
    p[:, 2] *= 0.05
    nrm = np.tile([0, 0, 1.0], (n, 1))
    a = rng.uniform(0.01, 0.05, n)
    e = rng.uniform(0, 2, (n, 3))
    g = rng.integers(0, groups, n) if groups else None
    return (p, nrm, a, e, g), PointCloud(p, nrm, a, e, g, **kw)


def test_points_are_sorted_and_order_maps_back() -> None:
    (p, nrm, a, e, g), c = random_cloud(5000, groups=3)
    order = c.order
    assert order.dtype == np.int64 and sorted(order.tolist()) == list(range(5000))
    assert np.allclose(c.positions, p[order], atol=1e-5)
    assert np.array_equal(c.areas, a[order].astype(np.float32))
    assert np.array_equal(c.irradiance, e[order].astype(np.float32))
    assert np.array_equal(c.groups, g[order])
    assert np.all(np.diff(c.groups) >= 0)  # group-major


def test_node_aggregates_hold_their_points() -> None:
    (p, nrm, a, e, g), c = random_cloud(3000, chunk_size=1024, leaf_size=4)
    arr = c.to_arrays()
    K = 2 * (1024 // 4) - 1
    assert arr["node_area"].shape == (c.n_chunks * K,)
    # chunk roots: sums over their points
    pos = arr["position"]
    for chunk in range(c.n_chunks):
        sl = slice(chunk * 1024, min((chunk + 1) * 1024, 3000))
        root = chunk * K
        assert arr["node_area"][root] == pytest.approx(arr["area"][sl].sum(dtype=np.float64), rel=1e-6)
        ea = (arr["irradiance"][sl].astype(np.float64) * arr["area"][sl, None]).sum(axis=0)
        assert np.allclose(arr["node_irradiance"][root], ea / arr["area"][sl].sum(dtype=np.float64), rtol=1e-5)
        assert np.array_equal(arr["node_lo"][root], pos[sl].min(axis=0))
        assert np.array_equal(arr["node_hi"][root], pos[sl].max(axis=0))
        w = arr["area"][sl].astype(np.float64) * arr["irradiance"][sl].astype(np.float64).sum(axis=1)
        assert np.allclose(arr["node_centroid"][root], (pos[sl] * w[:, None]).sum(axis=0) / w.sum(), atol=1e-4)
    # the top tree's root holds everything; the last chunk is padded with empty nodes
    assert arr["top_area"][0] == pytest.approx(a.sum(), rel=1e-6)
    assert (arr["node_group"] == -2).sum() > 0
    assert np.all(arr["node_area"][arr["node_group"] == -2] == 0)


def test_knn_matches_a_kd_tree() -> None:
    (p, *_), c = random_cloud(4000, seed=1)
    q = np.random.default_rng(2).uniform(-10, 10, (200, 3))
    dist, idx = c.knn(q, 7)
    ref_d, ref_i = cKDTree(p).query(q, 7)
    assert np.allclose(dist, ref_d, atol=1e-5)
    assert np.allclose(c.positions[idx], p[ref_i], atol=1e-5)


def test_knn_with_fewer_points_than_k() -> None:
    (p, *_), c = random_cloud(5)
    dist, idx = c.knn(np.zeros((3, 3)), 8)
    assert np.all(idx[:, :5] >= 0) and np.all(idx[:, 5:] == -1)
    assert np.all(np.isinf(dist[:, 5:])) and np.all(np.isfinite(dist[:, :5]))


def test_flat_arrays_round_trip_without_rebuild() -> None:
    (p, nrm, a, e, g), c = random_cloud(20000, seed=3, groups=2)
    arr = {k: np.array(v) for k, v in c.to_arrays().items()}
    d = PointCloud.from_arrays(arr)
    for k, v in d.to_arrays().items():
        assert np.array_equal(v, arr[k]), k
    q = p[:300] + 0.01
    gq = g[:300]
    for disk in (True, False):
        assert np.array_equal(Integrator(c, SKIN1, disk=disk).exitance(q, nrm[:300], e[:300], gq),
                              Integrator(d, SKIN1, disk=disk).exitance(q, nrm[:300], e[:300], gq))
    with pytest.raises(InputError, match="order"):
        d.order


def test_partial_load_uses_only_the_listed_chunks() -> None:
    (p, nrm, a, e, _), c = random_cloud(40000, seed=4, chunk_size=2048)
    arr = c.to_arrays()
    bounds = c.chunk_bounds
    assert bounds.shape == (c.n_chunks, 2, 3)
    x = np.array([[-9.0, -9.0, 0.0]])
    # every chunk whose box comes within the profile's radius, plus a margin
    near = [i for i in range(c.n_chunks)
            if np.linalg.norm(np.clip(x[0], bounds[i, 0], bounds[i, 1]) - x[0]) < SKIN1_CM.max_radius + 1]
    assert 0 < len(near) < c.n_chunks
    ids = near[::-1]
    K = c.to_arrays()["node_area"].size // c.n_chunks
    part_arrays = dict(arr)
    S = c.chunk_size
    for name in ("position", "normal", "area", "irradiance", "group"):
        part_arrays[name] = np.concatenate([arr[name][i * S:(i + 1) * S] for i in ids])
    for name in [k for k in arr if k.startswith("node_")]:
        part_arrays[name] = np.concatenate([arr[name][i * K:(i + 1) * K] for i in ids])
    part = PointCloud.from_arrays(part_arrays, chunk_ids=ids)
    assert part.is_partial and part.n_points == sum(min(S, 40000 - i * S) for i in ids)
    assert part.n_points_total == 40000 and list(part.chunk_ids) == ids
    full = Integrator(c, SKIN1_CM).exitance_terms(x, [[0, 0, 1.0]], [[1, 1, 1.0]])
    got = Integrator(part, SKIN1_CM).exitance_terms(x, [[0, 0, 1.0]], [[1, 1, 1.0]])
    assert got["missing"][0] == 0
    assert np.allclose(got["exitance"], full["exitance"], rtol=1e-6)
    # a point in the middle needs absent chunks: they are counted, never NaN
    mid = Integrator(part, SKIN1_CM).exitance_terms([[5.0, 5.0, 0.0]], [[0, 0, 1.0]], [[1, 1, 1.0]])
    assert mid["missing"][0] > 0 and np.all(np.isfinite(mid["exitance"]))
    assert np.isfinite(brute_force_exitance(part, SKIN1_CM, x)).all()


def test_partial_load_rejects_bad_chunk_lists() -> None:
    _, c = random_cloud(10000, chunk_size=2048)
    arr = c.to_arrays()
    with pytest.raises(InputError, match="out of range"):
        PointCloud.from_arrays(arr, chunk_ids=[99])
    with pytest.raises(InputError, match="twice"):
        PointCloud.from_arrays(arr, chunk_ids=[1, 1])
    with pytest.raises(InputError, match="position"):
        PointCloud.from_arrays(arr, chunk_ids=[0])  # arrays of the whole cloud, not of chunk 0
    bad = dict(arr)
    bad["area"] = arr["area"].astype(np.float64)
    with pytest.raises(InputError, match="area"):
        PointCloud.from_arrays(bad)
    with pytest.raises(InputError, match="lack"):
        PointCloud.from_arrays({k: v for k, v in arr.items() if k != "top_lo"})


def test_far_from_origin_loses_no_precision() -> None:
    (p, nrm, a, e, _), c = random_cloud(8000, seed=5)
    shift = np.array([1e5, -1e5, 1e5])
    far = PointCloud(p + shift, nrm, a, e)
    assert np.allclose(far.origin - c.origin, shift, atol=1e-9)
    assert np.allclose(far.local_positions, c.local_positions, rtol=0, atol=2e-6)
    q = p[:200] + 0.003
    near_m = Integrator(c, SKIN1).exitance(q, nrm[:200], e[:200])
    far_m = Integrator(far, SKIN1).exitance(q + shift, nrm[:200], e[:200])
    assert np.allclose(far_m, near_m, rtol=1e-6)
    d0, i0 = c.knn(q, 5)
    d1, i1 = far.knn(q + shift, 5)
    assert np.array_equal(i0, i1) and np.allclose(d0, d1, rtol=0, atol=5e-6)


def test_chunk_size_is_rounded_to_leaf_times_power_of_two() -> None:
    _, c = random_cloud(3000, leaf_size=6, chunk_size=1000)
    assert c.chunk_size == 1536 and c.leaf_size == 6 and c.n_chunks == 2


def test_nbytes_per_point_is_under_64() -> None:
    _, c = random_cloud(200000, seed=6)
    assert c.nbytes / c.n_points <= 64


def test_both_orderings_agree_and_kd_nodes_are_compact() -> None:
    (p, nrm, a, e, g), kd = random_cloud(30000, seed=7, groups=2)
    morton = PointCloud(p, nrm, a, e, g, ordering="morton")
    q = p[:200] + 0.01
    d0, i0 = kd.knn(q, 6, groups=g[:200])
    d1, i1 = morton.knn(q, 6, groups=g[:200])
    assert np.allclose(d0, d1, atol=1e-6)
    ref = brute_force_exitance(kd, SKIN1, q, groups=g[:200])
    for c in (kd, morton):
        got = Integrator(c, SKIN1, disk=False).exitance(q, nrm[:200], e[:200], g[:200])
        assert np.sqrt(np.mean((got - ref) ** 2) / np.mean(ref**2)) < 0.01
    # kd nodes: the summed box diagonals of the leaves are smaller than Morton's
    def leaf_extent(c: PointCloud) -> float:
        arr = c.to_arrays()
        live = arr["node_group"] != -2
        return float(np.linalg.norm(arr["node_hi"][live] - arr["node_lo"][live], axis=1).sum())
    assert leaf_extent(kd) < leaf_extent(morton)
    assert np.all(np.diff(kd.groups) >= 0) and np.all(np.diff(morton.groups) >= 0)
    with pytest.raises(InputError, match="ordering"):
        PointCloud(p, nrm, a, e, ordering="hilbert")
