"""Surface sampling: area conservation, density, stratification statistics, determinism, normals."""

import math

import numpy as np
import pytest
from scipy import stats
from scipy.spatial import Delaunay, cKDTree

from pointsss.bake import sampling
from pointsss.bake.sampling import sample_surface, spacing_from_mfp
from pointsss.errors import InputError
from pointsss.scene.mesh import MeshInstance


def square(n=1, offset=(0.0, 0.0, 0.0), path="/square", jitter=0.0, seed=0):
    """A unit square in z=0 triangulated by Delaunay over an n×n grid (plus jittered interior points)."""
    g = np.stack(np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1)), -1).reshape(-1, 2)
    if jitter:
        g = np.vstack([g, np.random.default_rng(seed).random((int(jitter), 2))])
    tri = Delaunay(g).simplices.astype(np.int32)
    p = np.column_stack([g, np.zeros(len(g))]) + np.asarray(offset)
    # orient all triangles counter-clockwise seen from +z
    e = np.cross(p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]])
    tri[e[:, 2] < 0] = tri[e[:, 2] < 0][:, ::-1]
    nrm = np.tile(np.array([0, 0, 1], np.float32), (len(tri), 3, 1))
    return MeshInstance(path, p, tri, nrm)


def uv_sphere(radius=1.0, n_lat=24, n_lon=48, path="/sphere"):
    th = np.linspace(0, np.pi, n_lat + 1)
    ph = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    T, P = np.meshgrid(th, ph, indexing="ij")
    pts = np.column_stack([np.sin(T).ravel() * np.cos(P).ravel(), np.sin(T).ravel() * np.sin(P).ravel(),
                           np.cos(T).ravel()]) * radius
    tris = []
    for i in range(n_lat):
        for j in range(n_lon):
            a, b = i * n_lon + j, i * n_lon + (j + 1) % n_lon
            c, d = a + n_lon, b + n_lon
            tris += [[a, c, d], [a, d, b]]
    tris = np.array(tris, np.int32)
    normals = (pts[tris] / radius).astype(np.float32)
    return MeshInstance(path, pts, tris, normals)


@pytest.mark.parametrize("spacing", [0.3, 0.05, 0.011])
def test_areas_sum_to_mesh_area(spacing):
    meshes = [square(4, jitter=40), uv_sphere(2.0)]
    s = sample_surface(meshes, spacing, seed=3)
    for i, m in enumerate(meshes):
        area = m.triangle_areas().sum()
        assert s.areas[s.mesh_index == i].sum(dtype=np.float64) == pytest.approx(area, rel=1e-6)
        # count ≈ area / spacing²
        assert (s.mesh_index == i).sum() == max(1, round(area / spacing**2))


def test_degenerate_triangles_and_tiny_meshes():
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 2, 0], [2, 2, 0.0]])
    t = np.array([[0, 1, 2], [3, 4, 3], [0, 0, 1]], np.int32)  # one real triangle, two of zero area
    s = sample_surface((p, t), 0.05, 0)
    assert set(np.unique(s.triangle)) == {0}
    assert s.total_area == pytest.approx(0.5, rel=1e-6)
    tiny = sample_surface((p[:3] * 1e-3, t[:1]), 1.0, 0)  # far smaller than one spacing²
    assert len(tiny) == 1 and tiny.areas[0] == pytest.approx(0.5e-6, rel=1e-6)
    assert len(sample_surface((p, t[1:]), 0.1, 0)) == 0  # nothing but zero area


def test_cell_counts_are_stratified_chi_square():
    """A χ² test of uniformity over a 10×10 grid: stratified samples must fit far better than random."""
    for mesh in (square(1), square(6, jitter=300, seed=2)):
        s = sample_surface(mesh, 0.01, seed=11)
        counts, _, _ = np.histogram2d(s.positions[:, 0], s.positions[:, 1], bins=10, range=[[0, 1], [0, 1]])
        expect = len(s) / 100
        chi2 = ((counts - expect) ** 2 / expect).sum()
        # uniform: not rejected; stratified: well below the df = 99 a Poisson set would give
        assert stats.chi2.sf(chi2, 99) > 0.01
        assert chi2 < 40


def test_density_follows_area_not_triangle_size():
    # a fan: triangles spanning three orders of magnitude of area
    ang = np.concatenate([[0.0], np.cumsum(np.geomspace(1e-3, 1.0, 12))])
    ang = ang / ang[-1] * (np.pi / 2)
    p = np.vstack([[0, 0, 0], np.column_stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)])])
    t = np.array([[0, i + 1, i + 2] for i in range(len(ang) - 1)], np.int32)
    s = sample_surface((p, t), 0.01, seed=1, method="stratified")  # elimination: tests/test_blue_noise.py
    r = np.linalg.norm(s.positions[:, :2], axis=1)
    phi = np.arctan2(s.positions[:, 1], s.positions[:, 0])
    # counts in equal-area sectors of the (polygonal) quarter disc
    area = 0.5 * np.abs(np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]])[:, 2])
    for tri_idx in range(len(t)):
        n = (s.triangle == tri_idx).sum()
        assert abs(n - area[tri_idx] / float(s.areas[0])) < 1.0 + 1e-6  # systematic: within one of expected
    assert (r <= 1 + 1e-12).all() and (phi >= -1e-12).all()


def test_nearest_neighbour_distances_are_blue_noise_like():
    s = sample_surface(square(8, jitter=500, seed=4), 0.01, seed=2)
    d, _ = cKDTree(s.positions[:, :2]).query(s.positions[:, :2], k=2)
    nn = d[:, 1] / 0.01
    # for a Poisson set of the same density, mean NN = 0.5 spacing and 18 % lie under 0.25 spacing
    assert nn.mean() > 0.62
    assert (nn < 0.25).mean() < 0.05


def test_deterministic_and_independent_of_other_meshes_and_chunking(monkeypatch):
    a = square(3, jitter=30, path="/a")
    b = uv_sphere(path="/b")
    s1 = sample_surface([a], 0.02, seed=9)
    s2 = sample_surface([b, a], 0.02, seed=9)
    mine = s2.mesh_index == 1
    np.testing.assert_array_equal(s1.positions, s2.positions[mine])
    np.testing.assert_array_equal(s1.normals, s2.normals[mine])
    np.testing.assert_array_equal(s1.triangle, s2.triangle[mine])
    s3 = sample_surface([a], 0.02, seed=9)
    np.testing.assert_array_equal(s1.positions, s3.positions)
    other = sample_surface([a], 0.02, seed=10)
    assert len(other) == len(s1) and not np.allclose(other.positions, s1.positions)
    monkeypatch.setattr(sampling, "_CHUNK", 97)  # passes of 97 samples give the same set
    s4 = sample_surface([a], 0.02, seed=9)
    np.testing.assert_array_equal(s1.positions, s4.positions)


def test_far_from_origin_keeps_the_pattern():
    s0 = sample_surface(square(2), 0.05, 1)
    s1 = sample_surface(square(2, offset=(1e5, -1e5, 1e5)), 0.05, 1)
    np.testing.assert_allclose(s1.positions - [1e5, -1e5, 1e5], s0.positions, atol=1e-9)


def test_normals_unit_and_interpolated():
    s = sample_surface(uv_sphere(1.0), 0.05, 0)
    ln = np.linalg.norm(s.normals, axis=1)
    np.testing.assert_allclose(ln, 1.0, atol=1e-6)
    radial = s.positions / np.linalg.norm(s.positions, axis=1, keepdims=True)
    cosines = np.einsum("ij,ij->i", s.normals, radial)
    assert cosines.min() > 0.9999  # smooth, from the corner normals
    assert s.normals.dtype == np.float32 and s.areas.dtype == np.float32
    assert s.positions.dtype == np.float64 and s.mesh_index.dtype == np.int32 and s.triangle.dtype == np.int32
    flat = sample_surface((uv_sphere(1.0).points, uv_sphere(1.0).triangles), 0.1, 0)  # geometric normals
    np.testing.assert_allclose(np.linalg.norm(flat.normals, axis=1), 1.0, atol=1e-6)
    assert np.einsum("ij,ij->i", flat.normals, flat.positions).min() > 0  # outward from CCW winding


def test_samples_lie_on_their_triangles():
    m = square(5, jitter=50)
    s = sample_surface(m, 0.02, 0)
    tri = m.points[m.triangles[s.triangle]]
    # barycentric coordinates all within [0, 1]
    v0, v1, v2 = tri[:, 0], tri[:, 1], tri[:, 2]
    den = np.cross(v1 - v0, v2 - v0)[:, 2]
    b1 = np.cross(s.positions - v0, v2 - v0)[:, 2] / den
    b2 = np.cross(v1 - v0, s.positions - v0)[:, 2] / den
    assert (b1 >= -1e-9).all() and (b2 >= -1e-9).all() and (b1 + b2 <= 1 + 1e-9).all()


def test_spacing_from_mfp_and_bad_input():
    assert spacing_from_mfp([0.3, 0.1, 0.2], 4) == pytest.approx(0.025)
    assert spacing_from_mfp(2.0, 0.5) == pytest.approx(4.0)
    with pytest.raises(InputError, match="mean free path"):
        spacing_from_mfp(0.0, 2)
    with pytest.raises(InputError, match="samples per mean free path"):
        spacing_from_mfp(1.0, -1)
    with pytest.raises(InputError, match="spacing"):
        sample_surface(square(1), 0.0, 0)
    with pytest.raises(InputError, match="spacing"):
        sample_surface(square(1), math.nan, 0)
    bad = square(1)
    bad.points = bad.points.copy()
    bad.points[2, 1] = np.nan
    with pytest.raises(InputError, match="points.*index 2"):
        sample_surface(bad, 0.1, 0)
    with pytest.raises(InputError, match="triangle"):
        sample_surface((np.zeros((3, 3)), np.array([[0, 1, 5]])), 0.1, 0)


def test_same_samples_whatever_the_thread_count(monkeypatch):
    monkeypatch.setattr(sampling, "_CHUNK", 500)
    m = uv_sphere(1.0)
    one = sample_surface(m, 0.01, 4, threads=1)
    two = sample_surface(m, 0.01, 4, threads=2)
    assert len(one) > 5 * 500
    for f in ("positions", "normals", "areas", "mesh_index", "triangle"):
        np.testing.assert_array_equal(getattr(one, f), getattr(two, f))
