"""Packets of coherent shading points sharing the tree's far field (Integrator(packets=True)).

The far field of a packet is the second-order expansion of the nodes that every point of its box may
take; each shading point traverses the rest alone. Checked: against the same method with every node
opened (the tree's error), against the closed form of a uniformly lit plane, against the per-point
traversal (same disk, local term and radii), thread-count independence, groups, partial clouds, and the
fall-back where no packet forms."""

from __future__ import annotations

import numpy as np
import pytest

from pointsss import Dipole, Integrator, PointCloud
from pointsss.errors import InputError

SKIN1 = Dipole((0.032, 0.17, 0.48), (0.74, 0.88, 1.01), 1.3)  # JMLH 2001, per mm
RADIUS = 40.0  # mm


def rel_rms(value, ref) -> float:
    return float(np.sqrt(np.mean((value - ref) ** 2)) / np.sqrt(np.mean(ref**2)))


@pytest.fixture(scope="module")
def sphere():
    """A sphere of skin1 lit from +x, and 3 000 shading points on it in the cloud's (coherent) order."""
    rng = np.random.default_rng(11)
    n = 200_000
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    e = np.clip(v[:, :1], 0, None) * np.array([1.0, 0.8, 0.6])
    cloud = PointCloud(v * RADIUS, v, np.full(n, 4 * np.pi * RADIUS**2 / n), e)
    order = np.asarray(cloud.order)
    start = int(np.argmax(v[order, 0] > 0.3))  # a lit patch, crossing into the terminator's side
    idx = order[start:start + 3000]
    q = v[idx] * RADIUS + rng.normal(scale=1e-4, size=(idx.size, 3))
    return cloud, q, v[idx], e[idx]


@pytest.mark.parametrize("method", ["plain", "scale", "channel"])
def test_packets_keep_the_tree_error(sphere, method) -> None:
    cloud, q, n, e = sphere
    kw = {} if method == "plain" else {"alpha_rule": method}
    disk = method != "plain"
    ref = Integrator(cloud, SKIN1, disk=disk, max_solid_angle=0.0, **kw).exitance(q[::10], n[::10], e[::10])
    alone = Integrator(cloud, SKIN1, disk=disk, packets=False, **kw)
    shared = Integrator(cloud, SKIN1, disk=disk, packets=True, **kw)
    a, s = alone.exitance_terms(q, n, e), shared.exitance_terms(q, n, e)
    err_alone = rel_rms(a["exitance"][::10], ref)
    err_shared = rel_rms(s["exitance"][::10], ref)
    assert err_shared < 0.01 and err_shared <= 1.2 * err_alone + 5e-4, (err_alone, err_shared)
    # packets formed (the sums are not the per-point traversal's)
    assert not np.array_equal(a["exitance"], s["exitance"])
    # the two differ by about the tree's error, nowhere by much more
    lit = a["exitance"] > 0.05 * a["exitance"].max()
    rel = np.abs(s["exitance"][lit] / a["exitance"][lit] - 1)
    assert rel.max() < 0.02 and rel_rms(s["exitance"], a["exitance"]) < 0.005
    if method == "scale":
        # the disk, its radius and the local term are each point's own
        for key in ("alpha", "local", "scale", "spread", "residual"):
            assert np.array_equal(a[key], s[key]), key


def test_packets_on_a_uniform_plane_give_the_closed_form() -> None:
    rng = np.random.default_rng(3)
    mfp = 1.0 / SKIN1.sigma_tr[2]
    h = mfp
    half = SKIN1.radius().max() + 4 * h
    g = np.arange(-half, half + h, h)
    x, y = np.meshgrid(g, g)
    p = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    p[:, :2] += rng.uniform(-0.5, 0.5, (len(p), 2)) * h
    up = np.tile([0, 0, 1.0], (len(p), 1))
    cloud = PointCloud(p, up, np.full(len(p), h * h), np.ones((len(p), 3)))
    # a coherent grid of shading points, 4 per cloud spacing, in rows
    s = np.arange(-10 * h, 10 * h, h / 4)
    qx, qy = np.meshgrid(s, s)
    q = np.stack([qx.ravel(), qy.ravel(), np.zeros(qx.size)], axis=1)
    nq, eq = np.tile([0, 0, 1.0], (len(q), 1)), np.ones((len(q), 3))
    exact = SKIN1.total_reflectance()
    for disk in (False, True):
        s = Integrator(cloud, SKIN1, disk=disk, alpha_rule="scale", packets=True).exitance_terms(q, nq, eq)
        a = Integrator(cloud, SKIN1, disk=disk, alpha_rule="scale", packets=False).exitance_terms(q, nq, eq)
        assert not np.array_equal(a["exitance"], s["exitance"])
        err_s = np.sqrt(np.mean((s["exitance"] / exact - 1) ** 2, axis=0))
        err_a = np.sqrt(np.mean((a["exitance"] / exact - 1) ** 2, axis=0))
        # the plain sum's own noise at one sample per mean free path (blue) is large; packets add nothing to it
        assert np.all(err_s <= 1.05 * err_a + 1e-3), (disk, err_s, err_a)
        if disk:
            assert np.all(err_s < 0.01), err_s


def test_packets_do_not_depend_on_the_thread_count(sphere) -> None:
    cloud, q, n, e = sphere
    one = Integrator(cloud, SKIN1, alpha_rule="scale", threads=1, packets=True).exitance_terms(q, n, e)
    two = Integrator(cloud, SKIN1, alpha_rule="scale", threads=2, packets=True).exitance_terms(q, n, e)
    for key in ("exitance", "local", "global", "nodes"):
        assert np.array_equal(one[key], two[key]), key


def test_a_point_gets_the_same_bits_whatever_else_is_in_the_call(sphere) -> None:
    """A cell's far field follows from the cell and the cloud: any subset, in any order, gives each point
    the bits it gets among all the others (so tiles assemble seamlessly)."""
    cloud, q, n, e = sphere
    for kw in ({"alpha_rule": "scale"}, {"alpha_rule": "channel"}, {"disk": False}):
        it = Integrator(cloud, SKIN1, packets=True, **kw)
        whole = it.exitance_terms(q, n, e)
        pick = np.random.default_rng(5).permutation(len(q))[:700]
        for rows in (pick, pick[::-1], np.arange(len(q))[::-1], pick[:1]):
            part = it.exitance_terms(q[rows], n[rows], e[rows])
            for key in ("exitance", "local", "global", "alpha", "nodes"):
                assert np.array_equal(part[key], whole[key][rows]), (kw, key)


def test_points_off_the_surface_still_get_their_sum(sphere) -> None:
    """Points away from the cloud lie outside their cell's cloud box: each traverses alone."""
    cloud, q, n, e = sphere
    off = q * 1.02  # 0.8 mm above the surface
    a = Integrator(cloud, SKIN1, alpha_rule="scale", packets=False).exitance(off, n, e)
    s = Integrator(cloud, SKIN1, alpha_rule="scale", packets=True).exitance(off, n, e)
    assert np.all(np.isfinite(s)) and rel_rms(s, a) < 0.005


def test_packets_keep_groups_apart() -> None:
    """Two overlapping spheres of different groups: a packet never takes the other group's nodes."""
    rng = np.random.default_rng(8)
    n = 60_000
    v = rng.normal(size=(2 * n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    p = v * 20.0
    p[n:, 0] += 3.0
    groups = np.repeat([0, 1], n).astype(np.int32)
    e = np.ones((2 * n, 3))
    area = np.full(2 * n, 4 * np.pi * 400 / n)
    both = PointCloud(p, v, area, e, groups=groups)
    alone = PointCloud(p[:n], v[:n], area[:n], e[:n])
    order = np.asarray(alone.order)[:2000]
    q, nq, eq = p[order] + 1e-4, v[order], np.ones((len(order), 3))
    for rule in ("scale", "channel"):
        got = Integrator(both, SKIN1, alpha_rule=rule, packets=True).exitance(q, nq, eq, np.zeros(len(q), np.int32))
        want = Integrator(alone, SKIN1, alpha_rule=rule, packets=False).exitance(q, nq, eq)
        assert rel_rms(got, want) < 0.005, rule
    # queries of both groups interleaved: each group's cells its own
    mixed = np.zeros(len(q), np.int32)
    mixed[1::2] = 1
    a = Integrator(both, SKIN1, alpha_rule="scale", packets=False).exitance(q, nq, eq, mixed)
    s = Integrator(both, SKIN1, alpha_rule="scale", packets=True).exitance(q, nq, eq, mixed)
    assert rel_rms(s, a) < 0.005
    one = Integrator(both, SKIN1, alpha_rule="scale", packets=True).exitance(q[1::2], nq[1::2], eq[1::2], mixed[1::2])
    assert np.array_equal(one, s[1::2])


def test_packets_on_a_partial_cloud_count_the_absent_chunks() -> None:
    rng = np.random.default_rng(4)
    n = 40_000
    p = np.column_stack([rng.uniform(-10, 10, (n, 2)), np.zeros(n)])
    up = np.tile([0, 0, 1.0], (n, 1))
    c = PointCloud(p, up, np.full(n, 400.0 / n), np.ones((n, 3)), chunk_size=2048)
    arr = c.to_arrays()
    ids = list(range(0, c.n_chunks, 2))
    K = arr["node_area"].size // c.n_chunks
    S = c.chunk_size
    part_arrays = dict(arr)
    for name in ("position", "normal", "area", "irradiance", "group"):
        part_arrays[name] = np.concatenate([arr[name][i * S:(i + 1) * S] for i in ids])
    for name in [k for k in arr if k.startswith("node_")]:
        part_arrays[name] = np.concatenate([arr[name][i * K:(i + 1) * K] for i in ids])
    part = PointCloud.from_arrays(part_arrays, chunk_ids=ids)
    s = np.linspace(-2, 2, 40)
    q = np.stack([np.repeat(s, 40), np.tile(s, 40), np.zeros(1600)], axis=1)
    nq, eq = np.tile([0, 0, 1.0], (1600, 1)), np.ones((1600, 3))
    alone = Integrator(part, SKIN1, alpha_rule="scale", packets=False).exitance_terms(q, nq, eq)
    shared = Integrator(part, SKIN1, alpha_rule="scale", packets=True).exitance_terms(q, nq, eq)
    assert np.all(alone["missing"] > 0)
    assert np.array_equal(alone["missing"] > 0, shared["missing"] > 0)
    assert np.all(np.isfinite(shared["exitance"]))
    assert rel_rms(shared["exitance"], alone["exitance"]) < 0.005


@pytest.mark.parametrize("bad", [1, 0, "yes", None])
def test_packets_must_be_true_or_false(sphere, bad) -> None:
    assert Integrator(sphere[0], SKIN1).settings()["packets"] is True  # the default
    cloud, *_ = sphere
    with pytest.raises(InputError, match="packets"):
        Integrator(cloud, SKIN1, packets=bad)

