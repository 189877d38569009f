"""RayScene: Embree shadow and camera rays against all geometry, precision far from the origin."""

import numpy as np
import pytest

from pointsss.errors import InputError
from pointsss.lighting import RayScene, offset_origins
from pointsss.scene.mesh import MeshInstance


def quad(z, half=1.0, offset=(0.0, 0.0, 0.0), flip=False, path="/quad"):
    p = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]]) + np.asarray(offset)
    t = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    if flip:
        t = t[:, ::-1].copy()
    n = np.tile(np.array([0, 0, -1 if flip else 1], np.float32), (2, 3, 1))
    return MeshInstance(path, p, t, n)


@pytest.mark.parametrize("off", [0.0, 1e5])
def test_intersect_reports_mesh_prim_barycentrics_and_normal(off):
    o3 = np.array([off, -off, off])
    scene = RayScene([quad(0.0, offset=o3), quad(2.0, offset=o3, flip=True)])
    origins = np.array([[0.2, 0.3, 1.0], [0.2, 0.3, 1.0], [5.0, 5.0, 1.0], [-0.5, 0.1, 3.0]]) + o3
    dirs = np.array([[0, 0, -1.0], [0, 0, 1.0], [0, 0, -1.0], [0, 0, -2.0]])
    hit = scene.intersect(origins, dirs)
    assert hit["mesh"].tolist() == [0, 1, -1, 1]
    np.testing.assert_allclose(hit["t"][[0, 1, 3]], [1.0, 1.0, 0.5], rtol=1e-6)
    assert np.isinf(hit["t"][2]) and hit["prim"][2] == -1
    np.testing.assert_allclose(hit["ng"][0], [0, 0, 1])
    np.testing.assert_allclose(hit["ng"][1], [0, 0, -1])
    # the barycentrics reconstruct the hit point
    for i in (0, 1, 3):
        m = scene.meshes[hit["mesh"][i]]
        tri = m.points[m.triangles[hit["prim"][i]]]
        u, v = hit["u"][i], hit["v"][i]
        p = (1 - u - v) * tri[0] + u * tri[1] + v * tri[2]
        np.testing.assert_allclose(p, origins[i] + hit["t"][i] * dirs[i], atol=1e-3 if off else 1e-5)


def test_occluded_respects_tfar_and_tnear():
    scene = RayScene([quad(0.0), quad(2.0)])
    o = np.tile([0.1, 0.1, 1.0], (4, 1))
    d = np.array([[0, 0, 1.0]] * 4)
    np.testing.assert_array_equal(scene.occluded(o, d, [0.5, 0.999, 1.001, np.inf]), [False, False, True, True])
    # a ray that starts past the plane at z=2 sees nothing upwards
    assert not scene.occluded(o[:1], d[:1], np.inf, tnear=1.5)[0]
    hit = scene.intersect(o[:1], -d[:1], tnear=0.5)
    assert hit["t"][0] == pytest.approx(1.0)


def test_empty_scene_and_bad_input():
    scene = RayScene([])
    assert not scene.occluded(np.zeros((3, 3)), np.tile([0, 0, 1.0], (3, 1))).any()
    assert (scene.intersect(np.zeros((2, 3)), [0, 0, 1.0])["mesh"] == -1).all()
    full = RayScene([quad(0.0)])
    with pytest.raises(InputError, match="origins.*index 1"):
        full.occluded(np.array([[0, 0, 1.0], [np.nan, 0, 0]]), np.tile([0, 0, 1.0], (2, 1)))
    with pytest.raises(InputError, match="zero direction"):
        full.occluded(np.zeros((1, 3)), np.zeros((1, 3)))
    with pytest.raises(InputError, match="tfar"):
        full.occluded(np.zeros((2, 3)), np.tile([0, 0, 1.0], (2, 1)), [1.0, -1.0])


def test_offset_scales_with_coordinate_magnitude():
    n = np.array([[0, 0, 1.0], [0, 0, 1.0]])
    p = np.array([[0.5, 0, 0], [1e5, 0, 0]])
    shifted = offset_origins(p, n)
    eps = shifted[:, 2]
    assert eps[1] / max(eps[0], 1e-300) == pytest.approx(2e5)
    # the offset clears float32 rounding at 1e5 (ulp ≈ 0.0078)
    assert eps[1] > 10 * np.spacing(np.float32(1e5))


@pytest.mark.parametrize("off", [0.0, 1e5])
def test_offset_points_do_not_self_intersect(off):
    rng = np.random.default_rng(3)
    o3 = np.array([off, off, -off])
    scene = RayScene([quad(0.0, half=50.0, offset=o3)])
    pts = np.column_stack([rng.uniform(-40, 40, 2000), rng.uniform(-40, 40, 2000), np.zeros(2000)]) + o3
    dirs = rng.normal(size=(2000, 3))
    dirs[:, 2] = np.abs(dirs[:, 2]) + 1e-3  # leaving the surface on its front side
    origins = scene.offset_origins(pts, np.tile([0, 0, 1.0], (2000, 1)))
    assert not scene.occluded(origins, dirs).any()
