"""The bake's default surface sampler (weighted sample elimination): its spectrum, its spacing against
Poisson-disk references, uniform density over triangles of any size and shape, determinism, planned counts."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import Delaunay, cKDTree

from pointsss.bake.sampling import sample_surface
from pointsss.errors import InputError
from pointsss.scene.mesh import MeshInstance


def flat(points2d: np.ndarray, tris: np.ndarray, z: float = 0.0, path: str = "/flat", flip: bool = False
         ) -> MeshInstance:
    p = np.column_stack([points2d, np.full(len(points2d), z)])
    t = np.asarray(tris, np.int32).copy()
    e = np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]])
    wrong = (e[:, 2] > 0) if flip else (e[:, 2] < 0)
    t[wrong] = t[wrong][:, ::-1]
    n = np.tile(np.array([0, 0, -1.0 if flip else 1.0], np.float32), (len(t), 3, 1))
    return MeshInstance(path, p, t, n)


def two_triangle_square(path: str = "/square") -> MeshInstance:
    return flat(np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]]), np.array([[0, 1, 2], [0, 2, 3]]), path=path)


def jittered_square(n_points: int = 400, seed: int = 0) -> MeshInstance:
    """The unit square cut into triangles of very different sizes and shapes (Delaunay of random points)."""
    g = np.vstack([[[0, 0], [1, 0], [1, 1], [0, 1]], np.random.default_rng(seed).random((n_points, 2)) ** 3])
    return flat(g, Delaunay(g).simplices)


def spectrum(points2d: np.ndarray, k_max: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Periodogram |Σ exp(−2πi f·x)|² / N at the integer frequencies of the unit square (where the square's
    own window has no energy) up to k_max: its radial average per unit-wide ring and its largest value
    off DC. Returns (rings, average, peak)."""
    k = np.arange(-k_max, k_max + 1)
    ex = np.exp(-2j * np.pi * np.outer(points2d[:, 0], k))
    ey = np.exp(-2j * np.pi * np.outer(points2d[:, 1], k))
    power = np.abs(ex.T @ ey) ** 2 / len(points2d)
    kx, ky = np.meshgrid(k, k, indexing="ij")
    ring = np.rint(np.hypot(kx, ky)).astype(int)
    keep = (ring > 0) & (ring <= k_max)
    sums = np.bincount(ring[keep], power[keep], minlength=k_max + 1)
    counts = np.bincount(ring[keep], minlength=k_max + 1)
    rings = np.arange(1, k_max + 1)
    return rings, sums[1:] / counts[1:], float(power[keep].max())


def d_max(n: int, area: float = 1.0) -> float:
    """The largest spacing n points can keep on `area`: the hexagonal packing's (Yuksel 2015's r_max · 2)."""
    return math.sqrt(2.0 * area / (math.sqrt(3.0) * n))


def nn_distances(points: np.ndarray) -> np.ndarray:
    d, _ = cKDTree(points).query(points, k=2)
    return d[:, 1]


def dart_throwing(n: int, radius: float, seed: int) -> np.ndarray:
    """A Poisson-disk reference: uniform darts in the unit square, each kept when no kept one lies within
    `radius`, until n are kept."""
    rng = np.random.default_rng(seed)
    cell = radius / math.sqrt(2.0)
    size = int(math.ceil(1.0 / cell))
    grid = -np.ones((size + 4, size + 4), np.int64)
    kept: list[np.ndarray] = []
    while len(kept) < n:
        for x in rng.random((4096, 2)):
            i, j = int(x[0] / cell) + 2, int(x[1] / cell) + 2
            near = grid[i - 2:i + 3, j - 2:j + 3].ravel()
            near = near[near >= 0]
            if near.size and (np.hypot(*(np.asarray([kept[q] for q in near]) - x).T) < radius).any():
                continue
            grid[i, j] = len(kept)
            kept.append(x)
            if len(kept) == n:
                break
    return np.asarray(kept)


SPACING = 1.0 / 64.0  # 4096 samples on the unit square


@pytest.fixture(scope="module")
def square_samples():
    return {m: sample_surface(two_triangle_square(), SPACING, seed=5, method=m) for m in ("elimination", "stratified")}


def test_power_spectrum_is_blue_without_lattice_peaks(square_samples):
    k_max = 96  # 1.5 × the sampling frequency 1 / spacing
    rings, avg, peak = spectrum(square_samples["elimination"].positions[:, :2], k_max)
    low = rings < 0.5 / SPACING
    # a Poisson (white) set has 1 at every frequency; blue noise keeps little energy at low frequencies
    assert avg[low].mean() < 0.3, avg[low].mean()
    assert avg[rings < 0.25 / SPACING].max() < 0.3
    # and no ring stands out as a lattice's would: a broad, low peak near the sampling frequency only
    assert avg.max() < 2.0, avg.max()
    assert 0.8 < avg[rings > 1.2 / SPACING].mean() < 1.5  # towards white at high frequencies
    # no single frequency stands out either: the periodogram's values scatter like exponential variates of
    # mean ≤ 1.5, whose largest of 37 000 lies near 15 (measured 11-15)
    assert peak < 30.0, peak
    # the per-triangle lattice of the stratified method fails the same check: its peaks are the stripes
    _, _, lattice_peak = spectrum(square_samples["stratified"].positions[:, :2], k_max)
    assert lattice_peak > 100.0, lattice_peak


def test_power_spectrum_stays_blue_over_many_small_triangles():
    s = sample_surface(jittered_square(), SPACING, seed=2, method="elimination")
    rings, avg, peak = spectrum(s.positions[:, :2], 96)
    assert avg[rings < 0.5 / SPACING].mean() < 0.35
    assert avg.max() < 2.0 and peak < 30.0


def test_nearest_neighbour_spacing_against_poisson_disk_references(square_samples):
    s = square_samples["elimination"]
    n = len(s)
    dm = d_max(n)
    mine = nn_distances(s.positions[:, :2]) / dm
    white = nn_distances(np.random.default_rng(1).random((n, 2))) / dm
    dart = nn_distances(dart_throwing(n, 0.65 * dm, seed=3)) / dm
    # Yuksel 2015 reports relative radii (min NN / d_max) of about 0.6-0.75 for elimination; a white set ~0
    assert mine.min() > 0.55, mine.min()
    assert white.min() < 0.05
    # mean NN: as far apart as the dart-throwing reference at the same density, far above white noise
    assert mine.mean() > 0.97 * dart.mean(), (mine.mean(), dart.mean())
    assert mine.mean() > 1.4 * white.mean()
    # few close pairs: under 1 % closer than 0.6 d_max (white noise: over a quarter)
    assert (mine < 0.6).mean() < 0.01
    assert (white < 0.6).mean() > 0.25


def closed_box(path: str = "/box") -> MeshInstance:
    """A unit cube whose faces are triangulated very differently: two triangles; a fan of slivers over three
    orders of magnitude of area; a Delaunay of clustered points; and plain quads split in two."""
    faces = []
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    two = (square, np.array([[0, 1, 2], [0, 2, 3]]))
    ang = np.concatenate([[0.0], np.cumsum(np.geomspace(1e-3, 1.0, 14))])
    ang = ang / ang[-1] * (np.pi / 2)
    # fan from corner (0, 0) to points on the far edges x = 1 or y = 1
    far = np.column_stack([np.ones_like(ang), np.tan(ang)])
    far[ang > np.pi / 4] = np.column_stack([1.0 / np.tan(ang[ang > np.pi / 4]), np.ones((ang > np.pi / 4).sum())])
    far = np.vstack([far[ang <= np.pi / 4], [[1.0, 1.0]], far[ang > np.pi / 4]])
    fan = (np.vstack([[0, 0], far]), np.array([[0, i + 1, i + 2] for i in range(len(far) - 1)]))
    g = np.vstack([square, np.random.default_rng(4).random((300, 2)) ** 3])
    clustered = (g, Delaunay(g).simplices)
    for k, (uv, tri) in enumerate([two, fan, clustered, two, fan, clustered]):
        axis, side = k % 3, float(k // 3)
        p = np.zeros((len(uv), 3))
        others = [a for a in range(3) if a != axis]
        p[:, others[0]], p[:, others[1]], p[:, axis] = uv[:, 0], uv[:, 1], side
        faces.append((p, np.asarray(tri)))
    pts, tris, off = [], [], 0
    for p, t in faces:
        pts.append(p)
        tris.append(t + off)
        off += len(p)
    p, t = np.vstack(pts), np.vstack(tris).astype(np.int32)
    # outward: the normal points away from the centre
    c = p[t].mean(axis=1) - 0.5
    e = np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]])
    inward = np.einsum("ij,ij->i", e, c) < 0
    t[inward] = t[inward][:, ::-1]
    e = np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]])
    n = (e / np.linalg.norm(e, axis=1, keepdims=True)).astype(np.float32)
    return MeshInstance(path, p, t, np.repeat(n[:, None, :], 3, axis=1))


def test_density_is_uniform_over_triangles_of_any_size_and_shape():
    box = closed_box()
    spacing = 0.02  # 15 000 samples over the six faces
    s = sample_surface(box, spacing, seed=7, method="elimination")
    assert len(s) == round(6.0 / spacing**2)
    # counts in 5 × 5 patches of every face: each patch crosses triangles of every size on the fan and
    # Delaunay faces, and the cube's edges
    expected = len(s) / 150
    counts = []
    for axis in range(3):
        for side in (0.0, 1.0):
            on = np.abs(s.positions[:, axis] - side) < 1e-9
            uv = s.positions[on][:, [a for a in range(3) if a != axis]]
            h, _, _ = np.histogram2d(uv[:, 0], uv[:, 1], bins=5, range=[[0, 1], [0, 1]])
            counts.append(h.ravel())
    counts = np.concatenate(counts)
    assert counts.sum() == len(s)
    # a white (Poisson) set's patch counts vary by √100 = 10 %; blue noise by far less (measured 4 %)
    assert np.abs(counts / expected - 1.0).max() < 0.2, np.abs(counts / expected - 1.0).max()
    assert counts.std() / expected < 0.06
    # each face, however it is cut, holds its share (measured within 1.3 %)
    faces = counts.reshape(6, 25).sum(axis=1)
    assert np.abs(faces / (len(s) / 6) - 1.0).max() < 0.03, faces
    # the slivers (smallest angle under 2°, the fans' thin triangles): their share of the samples is their
    # share of the area
    area = box.triangle_areas()
    c = box.points[box.triangles]
    edges = [np.linalg.norm(c[:, (k + 1) % 3] - c[:, k], axis=1) for k in range(3)]
    sin_min = 2.0 * area / np.maximum.reduce([edges[0] * edges[1], edges[1] * edges[2], edges[2] * edges[0]])
    thin = np.flatnonzero((sin_min < math.sin(math.radians(2.0))) & (area > 0))
    expect_thin = area[thin].sum() / spacing**2
    assert expect_thin > 50
    got_thin = np.isin(s.triangle, thin).sum()
    assert abs(got_thin - expect_thin) < 3.0 * math.sqrt(expect_thin) + 2, (got_thin, expect_thin)
    # every sample carries the same area on one mesh, and they add up to it
    assert s.total_area == pytest.approx(6.0, rel=1e-6)


def test_pattern_runs_across_triangle_boundaries():
    """No closer pairs straddle a triangle edge than lie within one triangle."""
    m = jittered_square(400, seed=1)
    s = sample_surface(m, 0.01, seed=3, method="elimination")
    d, j = cKDTree(s.positions).query(s.positions, k=2)
    across = s.triangle[j[:, 1]] != s.triangle
    dm = d_max(len(s))
    assert across.mean() > 0.2  # many neighbours lie across an edge
    assert (d[across, 1] / dm).min() > 0.5 and (d[~across, 1] / dm).min() > 0.5
    assert abs(d[across, 1].mean() / d[~across, 1].mean() - 1.0) < 0.05


def test_deterministic_per_seed_and_thread_count():
    m = jittered_square(200, seed=5)
    one = sample_surface(m, 0.01, seed=4, threads=1, method="elimination")
    two = sample_surface(m, 0.01, seed=4, threads=2, method="elimination")
    again = sample_surface(m, 0.01, seed=4, method="elimination")
    for other in (two, again):
        np.testing.assert_array_equal(one.positions, other.positions)
        np.testing.assert_array_equal(one.triangle, other.triangle)
        np.testing.assert_array_equal(one.barycentric, other.barycentric)
    other_seed = sample_surface(m, 0.01, seed=5, method="elimination")
    assert len(other_seed) == len(one)
    assert np.abs(other_seed.positions[:, :2].mean(axis=0) - one.positions[:, :2].mean(axis=0)).max() < 0.01
    assert not np.isin(other_seed.positions[:, 0], one.positions[:, 0]).any()


def test_barycentrics_give_the_positions():
    m = jittered_square(50, seed=2)
    s = sample_surface(m, 0.02, seed=1, method="elimination")
    corners = m.points[m.triangles[s.triangle]]
    np.testing.assert_allclose(np.einsum("ik,ikj->ij", s.barycentric.astype(np.float64), corners), s.positions,
                               atol=1e-6)
    assert (s.barycentric >= 0).all() and np.allclose(s.barycentric.sum(axis=1), 1.0, atol=1e-6)


def test_counts_as_planned_per_group_and_spacing():
    """Meshes of one group are one surface (round(area / spacing²) in all); groups keep their own spacings."""
    a = flat(np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]]), [[0, 1, 2], [0, 2, 3]], path="/a")
    b = flat(np.array([[1, 0], [1.5, 0], [1.5, 1], [1, 1.0]]), [[0, 1, 2], [0, 2, 3]], path="/b")
    c = flat(np.array([[0, 2], [1, 2], [1, 3], [0, 3.0]]), [[0, 1, 2], [0, 2, 3]], path="/c")
    tiny = flat(np.array([[3, 3], [3.001, 3], [3, 3.001]]), [[0, 1, 2]], path="/tiny")
    s = sample_surface([a, b, c, tiny], [0.02, 0.02, 0.05, 0.02], seed=1, groups=["skin", "skin", "cloth", "skin"], method="elimination")
    per_mesh = np.bincount(s.mesh_index, minlength=4)
    skin_planned = round((1.0 + 0.5 + 0.5e-6) / 0.02**2)
    assert per_mesh[0] + per_mesh[1] + per_mesh[3] in (skin_planned, skin_planned + 1)
    assert per_mesh[3] == 1  # too small to win a sample of its own against its group: it keeps one
    assert per_mesh[2] == round(1.0 / 0.05**2)
    # a mesh's share follows its area (within the few samples along the shared edge)
    assert abs(per_mesh[0] / (per_mesh[0] + per_mesh[1]) - 2.0 / 3.0) < 0.01
    for i, m in enumerate([a, b, c, tiny]):
        assert s.areas[s.mesh_index == i].sum(dtype=np.float64) == pytest.approx(m.triangle_areas().sum(), rel=1e-6)
    # the pattern runs on across the shared edge x = 1 of /a and /b
    pts = s.positions[s.mesh_index < 2]
    d = nn_distances(pts)
    assert d.min() > 0.5 * d_max(len(pts), 1.5)


def test_two_sides_of_a_thin_sheet_keep_their_own_samples():
    """Opposite faces closer than the spacing do not thin each other out."""
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    top = flat(sq, [[0, 1, 2], [0, 2, 3]], z=0.005, path="/top")
    bottom = flat(sq, [[0, 1, 2], [0, 2, 3]], z=0.0, path="/bottom", flip=True)
    s = sample_surface([top, bottom], 0.02, seed=2, groups=["leaf", "leaf"], method="elimination")
    per_mesh = np.bincount(s.mesh_index, minlength=2)
    assert abs(per_mesh[0] - per_mesh[1]) <= 0.01 * per_mesh.sum()
    assert per_mesh.sum() == round(2.0 / 0.02**2)


def test_bad_method_and_groups_are_input_errors():
    with pytest.raises(InputError, match="sampling method"):
        sample_surface(two_triangle_square(), 0.1, method="lattice")
    with pytest.raises(InputError, match="groups"):
        sample_surface([two_triangle_square()], 0.1, groups=["a", "b"], method="elimination")


def test_samples_carry_their_voronoi_areas():
    """Each sample's area is its cell's: an integral over the surface is far closer than with equal shares."""
    from test_sampling_surface import uv_sphere

    sphere = uv_sphere(1.0, 48, 96)
    s = sample_surface(sphere, 0.05, seed=3, method="elimination")
    area = sphere.triangle_areas().sum()
    assert s.total_area == pytest.approx(area, rel=1e-6)
    spread = s.areas.std() / s.areas.mean()
    assert 0.02 < spread < 0.25  # a Poisson-disk set's cells differ by about 10 %
    # ∫ f dA for a smooth f with several lobes, against the same rule with equal shares
    f = np.cos(3.0 * s.positions[:, 0]) * np.cos(2.0 * s.positions[:, 1]) + s.positions[:, 2] ** 2
    fine = sample_surface(sphere, 0.01, seed=1, method="stratified")
    exact = float(np.sum(fine.areas * (np.cos(3.0 * fine.positions[:, 0]) * np.cos(2.0 * fine.positions[:, 1])
                                         + fine.positions[:, 2] ** 2)))
    with_cells = float(np.sum(s.areas * f))
    equal = float(np.sum(f) * area / len(s))
    assert abs(with_cells - exact) < 0.5 * abs(equal - exact), (with_cells, equal, exact)
    # an open border leaves its cells open: they take the mean share, the rest their own
    sq = sample_surface(two_triangle_square(), 0.02, seed=1, method="elimination")
    x = sq.positions[:, :2]
    border = np.minimum(np.minimum(x[:, 0], 1 - x[:, 0]), np.minimum(x[:, 1], 1 - x[:, 1])) < 0.02
    inner = sq.areas[~border]
    assert inner.std() / inner.mean() > 0.02 and sq.total_area == pytest.approx(1.0, rel=1e-6)
