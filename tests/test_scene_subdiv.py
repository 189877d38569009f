"""Subdivision surfaces: Catmull-Clark and Loop refinement, through load_scene."""

from __future__ import annotations

import math

import numpy as np
import pytest

import scenes
from pxr import UsdGeom
from pointsss.scene import load_scene
from pointsss.scene import subdiv as sd


def _area(points, tris):
    p = points[tris]
    return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum()


def _poly_area(mesh):
    corners, _ = sd.fan_triangles(mesh.counts, mesh.indices)
    return _area(mesh.points, mesh.indices[corners])


def _cube_stage(scheme="catmullClark", **kw):
    stage = scenes.make_stage()
    scenes.add_box(stage, "/World/Cube", 2.0, subdivision_scheme=scheme, **kw)
    return stage


def test_catmull_clark_cube_area_within_2pct_of_limit():
    p, c, i = scenes.box_arrays(2.0)
    limit_area = _poly_area(sd.refine(sd.Polygons(p, c, i), sd.CATMULL_CLARK, 6))
    # the USD default scheme (unauthored) is catmullClark
    for stage in (_cube_stage(), _cube_stage(None)):
        m = load_scene(stage, 1, subdiv_level=3).meshes[0]
        assert m.info["subdiv_level"] == 3
        assert abs(m.triangle_areas().sum() / limit_area - 1.0) < 0.02
    # levels converge monotonically towards the limit
    errs = [abs(load_scene(_cube_stage(), 1, subdiv_level=L).meshes[0].triangle_areas().sum() / limit_area - 1)
            for L in (1, 2, 3, 4)]
    assert errs == sorted(errs, reverse=True) and errs[-1] < 0.005
    # the cage itself is far off: refinement matters
    assert load_scene(_cube_stage(), 1, subdiv_level=0).meshes[0].triangle_areas().sum() == pytest.approx(24.0)


def test_level_follows_spacing():
    cube = _cube_stage()
    fine = load_scene(cube, 1, spacing=0.05).meshes[0]
    coarse = load_scene(cube, 1, spacing=5.0).meshes[0]
    assert fine.info["subdiv_level"] == 4  # capped
    assert coarse.info["subdiv_level"] == 1
    assert load_scene(cube, 1).meshes[0].info["subdiv_level"] == 3
    assert sd.level_for_spacing(*scenes.box_arrays(2.0), spacing=0.25) == 2  # edge 2 / (2 × 0.25) = 4 = 2²
    # spacing is in world units: a cube scaled up 100× needs more levels for the same spacing
    big = _cube_stage()
    from pxr import Gf, UsdGeom
    UsdGeom.Xformable(big.GetPrimAtPath("/World/Cube")).AddScaleOp().Set(Gf.Vec3f(100, 100, 100))
    assert load_scene(big, 1, spacing=5.0).meshes[0].info["subdiv_level"] == 4


def test_catmull_clark_cube_is_round_and_normals_outward():
    m = load_scene(_cube_stage(), 1, subdiv_level=4).meshes[0]
    r = np.linalg.norm(m.points[np.unique(m.triangles)], axis=1)
    # the limit of a cube cage of half-size 1 is a rounded shape between radius ~0.8 and 1
    assert 0.75 < r.min() and r.max() < 1.0
    c = m.points[m.triangles]
    radial = c / np.linalg.norm(c, axis=2, keepdims=True)
    assert np.min(np.einsum("tkc,tkc->tk", m.normals, radial)) > 0.8
    assert np.allclose(np.linalg.norm(m.normals, axis=2), 1.0, atol=1e-6)
    assert m.info["normals"].startswith("smooth, from the refined surface")


def test_authored_normals_ignored_on_subdivision_surfaces():
    m = load_scene(_cube_stage(normals=[[1, 0, 0]] * 8), 1, subdiv_level=2).meshes[0]
    assert "ignored" in m.info["normals"]
    assert not np.allclose(m.normals, [1, 0, 0])


def test_catmull_clark_flat_quad_with_boundary_stays_put():
    pts, counts, idx = scenes.plane_arrays(4.0, 2)
    mesh = sd.refine(sd.Polygons(pts, counts, idx), sd.CATMULL_CLARK, 3)
    assert np.allclose(mesh.points[:, 2], 0.0)
    assert mesh.points[:, 0].min() == pytest.approx(-2.0) and mesh.points[:, 0].max() == pytest.approx(2.0)
    assert _poly_area(mesh) == pytest.approx(16.0)  # edgeAndCorner: corners pinned, edges straight
    # edgeOnly rounds the corners off
    rounded = sd.refine(sd.Polygons(pts, counts, idx), sd.CATMULL_CLARK, 3, boundary="edgeOnly")
    assert _poly_area(rounded) < 15.0


def test_catmull_clark_ngons_and_triangles():
    # a triangular prism: two triangles and three quads, closed
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [0, 1, 1]], dtype=float)
    counts = [3, 3, 4, 4, 4]
    idx = [0, 2, 1, 3, 4, 5, 0, 1, 4, 3, 1, 2, 5, 4, 2, 0, 3, 5]
    m1 = sd.refine(sd.Polygons(p, counts, idx), sd.CATMULL_CLARK, 1, limit=False)
    assert len(m1.counts) == 3 + 3 + 4 * 3 and np.all(m1.counts == 4)
    # closed mesh stays closed: V - E + F = 2
    m2 = sd.refine(sd.Polygons(p, counts, idx), sd.CATMULL_CLARK, 2)
    q = m2.indices.reshape(-1, 4)
    e = np.unique(np.sort(np.stack([q, np.roll(q, -1, axis=1)], -1).reshape(-1, 2), axis=1), axis=0)
    assert len(np.unique(q)) - len(e) + len(q) == 2
    assert np.all(m2.points.min(axis=0) > -1e-9) and np.all(m2.points.max(axis=0) < 1 + 1e-9)  # convex hull


def test_holes_dropped_after_refinement():
    stage = scenes.make_stage()
    pts, counts, idx = scenes.plane_arrays(3.0, 3)
    mesh = scenes.add_mesh(stage, "/World/G", pts, counts, idx, subdivision_scheme="catmullClark")
    from pxr import Vt
    mesh.CreateHoleIndicesAttr(Vt.IntArray([4]))
    m = load_scene(stage, 1, subdiv_level=2).meshes[0]
    assert m.triangle_areas().sum() == pytest.approx(8.0, rel=1e-6)
    centre = m.points[m.triangles].mean(axis=1)
    assert not np.any((np.abs(centre[:, 0]) < 0.45) & (np.abs(centre[:, 1]) < 0.45))


def _icosahedron():
    t = (1 + math.sqrt(5)) / 2
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
                  [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], dtype=float)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
         [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11],
         [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    return v, np.array(f)


def test_loop_icosahedron_sane():
    v, f = _icosahedron()
    stage = scenes.make_stage()
    scenes.add_mesh(stage, "/World/Ico", v, [3] * 20, f.ravel(), subdivision_scheme="loop")
    ref = sd.refine(sd.Polygons(v, [3] * 20, f.ravel()), sd.LOOP, 6)
    ref_area = _poly_area(ref)
    prev = None
    for level in (1, 2, 3):
        m = load_scene(stage, 1, subdiv_level=level).meshes[0]
        assert len(m.triangles) == 20 * 4 ** level
        r = np.linalg.norm(m.points[np.unique(m.triangles)], axis=1)
        # a Loop surface lies inside its convex cage and is nearly round for the icosahedron
        assert r.max() <= 1.0 + 1e-9 and r.std() / r.mean() < 0.01
        err = abs(m.triangle_areas().sum() / ref_area - 1)
        assert prev is None or err < prev
        prev = err
        c = m.points[m.triangles].mean(axis=1)
        assert np.all(np.einsum("tc,tc->t", m.normals.mean(axis=1), c) > 0)  # outward
    assert prev < 0.01


def test_loop_tetrahedron_and_quads():
    v = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float)
    f = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]])  # outward
    mesh = sd.refine(sd.Polygons(v, [3] * 4, f.ravel()), sd.LOOP, 3)
    t = mesh.indices.reshape(-1, 3)
    assert len(t) == 4 * 64
    c = mesh.points.mean(axis=0)
    assert np.allclose(c, 0.0, atol=1e-12)  # symmetric
    fc = mesh.points[t].mean(axis=1)
    n = np.cross(mesh.points[t[:, 1]] - mesh.points[t[:, 0]], mesh.points[t[:, 2]] - mesh.points[t[:, 0]])
    assert np.all(np.einsum("tc,tc->t", n, fc) > 0)
    assert np.all(np.abs(mesh.points) < 1.0)
    # a Loop mesh given quads is fan-triangulated first
    pts, counts, idx = scenes.plane_arrays(2.0, 1)
    flat = sd.refine(sd.Polygons(pts, counts, idx), sd.LOOP, 2)
    assert np.all(flat.counts == 3) and len(flat.counts) == 2 * 16
    assert np.allclose(flat.points[:, 2], 0.0) and np.all(np.abs(flat.points[:, :2]) <= 1.0 + 1e-12)
    # the two corners in one triangle stay pinned (edgeAndCorner); the shared ones are smoothed
    assert {(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)} & {tuple(x) for x in flat.points[:, :2]} \
        == {(1.0, -1.0), (-1.0, 1.0)}


def test_bilinear_and_none_used_as_is():
    for scheme in ("none", "bilinear"):
        m = load_scene(_cube_stage(scheme), 1).meshes[0]
        assert len(m.triangles) == 12 and m.triangle_areas().sum() == pytest.approx(24.0)


def test_refine_rejects_bad_level():
    p, c, i = scenes.box_arrays()
    with pytest.raises(ValueError, match="subdivision level"):
        sd.refine(sd.Polygons(p, c, i), sd.CATMULL_CLARK, -1)


@pytest.mark.parametrize("scheme", [sd.CATMULL_CLARK, sd.LOOP])
def test_tracked_edges_match_recomputed(scheme):
    """The edge table carried from level to level equals one built from scratch."""
    pts, counts, idx = scenes.plane_arrays(2.0, 3)  # with a boundary
    mesh = sd.Polygons(pts, counts, idx)
    if scheme == sd.LOOP:
        tri, _ = sd.fan_triangles(mesh.counts, mesh.indices)
        mesh = sd.Polygons(pts, [3] * len(tri), mesh.indices[tri].ravel())
    step = sd.catmull_clark_step if scheme == sd.CATMULL_CLARK else sd.loop_step
    for _ in range(2):
        mesh = step(mesh)
        e_c, ends, faces = mesh.edges
        fresh = sd.Polygons(mesh.points, mesh.counts, mesh.indices)
        e2, ends2, faces2 = fresh.edge_table()
        key = np.sort(ends, axis=1)
        order = np.lexsort((key[:, 1], key[:, 0]))
        assert np.array_equal(key[order], ends2) and np.array_equal(faces[order], faces2)
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        assert np.array_equal(rank[e_c], e2)


def test_subdiv_cube_helper_stage(tmp_path):
    from pointsss.scene import open_stage

    stage = open_stage(scenes.make_subdiv_cube_stage(tmp_path / "c.usda"))
    m = load_scene(stage, 1, subdiv_level=3).meshes[0]
    assert m.is_sss and m.info["subdivision_scheme"] == "catmullClark"
    assert m.triangle_areas().sum() == pytest.approx(scenes.catmull_clark_limit_area(), rel=0.02)
    assert scenes.catmull_clark_limit_area(level=6) == pytest.approx(scenes.catmull_clark_limit_area(level=7),
                                                                      rel=2e-4)


def _cube_edges():
    _p, _c, i = scenes.box_arrays(2.0)
    q = np.asarray(i).reshape(-1, 4)
    return np.unique(np.sort(np.stack([q, np.roll(q, -1, axis=1)], -1).reshape(-1, 2), axis=1), axis=0)


def test_creases_sharpen_the_cube_monotonically():
    from pxr import Vt

    edges = _cube_edges()
    areas = []
    for sharp in (0.0, 0.5, 1.0, 2.0, 10.0):
        stage = _cube_stage()
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Cube"))
        mesh.CreateCreaseIndicesAttr(Vt.IntArray([int(v) for v in edges.ravel()]))
        mesh.CreateCreaseLengthsAttr(Vt.IntArray([2] * len(edges)))
        mesh.CreateCreaseSharpnessesAttr(Vt.FloatArray([sharp] * len(edges)))
        m = load_scene(stage, 1, subdiv_level=3).meshes[0]
        areas.append(m.triangle_areas().sum())
        if sharp >= 10.0:  # infinitely sharp: the cage itself
            assert m.info["creases"] == 12
            assert np.abs(m.points).max() == pytest.approx(1.0)
    assert areas == sorted(areas) and areas[-1] == pytest.approx(24.0) and areas[0] < 20.0


def test_crease_chain_and_per_edge_sharpness_and_corners():
    pairs, sharp, corner = sd.crease_pairs_from_usd([0, 1, 2, 5, 6], [3, 2], [2.0, 10.0], [4], [10.0], 8)
    assert pairs.tolist() == [[0, 1], [1, 2], [5, 6]] and sharp.tolist() == [2.0, 2.0, 10.0]
    assert corner[4] >= sd.SHARPNESS_INFINITE and np.count_nonzero(corner) == 1  # infinitely sharp
    pairs, sharp, _ = sd.crease_pairs_from_usd([0, 1, 2], [3], [1.0, 3.0], None, None, 8)  # per edge
    assert sharp.tolist() == [1.0, 3.0]
    pairs, _, _ = sd.crease_pairs_from_usd([0, 1, 99], [3], [1.0], None, None, 8)  # out of range dropped
    assert pairs.tolist() == [[0, 1]]
    # infinitely sharp corners keep the cube's corners in place
    p, c, i = scenes.box_arrays(2.0)
    m = sd.refine(sd.Polygons(p, c, i, corner=np.full(8, 10.0)), sd.CATMULL_CLARK, 3)
    assert all(np.any(np.all(np.isclose(m.points, v), axis=1)) for v in p)


def test_loop_crease_keeps_tetrahedron_edges_straight():
    v = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float)
    f = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]])
    pairs = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
    m = sd.refine(sd.Polygons(v, [3] * 4, f.ravel(), crease_pairs=pairs, crease_sharpness=np.full(6, 10.0)),
                  sd.LOOP, 3)
    # all edges and corners sharp: the tetrahedron's faces stay flat, its area unchanged
    assert _poly_area(m) == pytest.approx(_area(v, f), rel=1e-9)


def test_refinement_face_budget(monkeypatch):
    assert sd.refined_faces([4] * 6, sd.CATMULL_CLARK, 3) == 24 * 16
    assert sd.refined_faces([3] * 20, sd.LOOP, 2) == 320
    assert sd.capped_level([4] * 6, sd.CATMULL_CLARK, 4, budget=400) == 3
    monkeypatch.setattr(sd, "MAX_REFINED_FACES", 24 * 4)  # a cube may then go to level 2 only
    scene = load_scene(_cube_stage(), 1, subdiv_level=4)
    m = scene.meshes[0]
    assert m.info["subdiv_level"] == 2 and len(m.triangles) == 2 * 96
    assert m.info["subdiv_level_capped"] == {"asked": 4, "used": 2, "max_faces": 96}
    assert any("refined to level 2" in s["reason"] for s in scene.skipped)
