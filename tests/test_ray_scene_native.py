"""The native Embree 3 ray scene (pointsss._core.RayScene behind pointsss.lighting.RayScene):
first hits and shadow rays against a brute-force ray/triangle reference, instanced
prototypes against the same meshes flattened, huge coordinates, degenerate
triangles, empty scenes, thread counts, and the instancing the scene reader and
the cloud's scene cache carry."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import pointsss
from pointsss import _core
from pointsss.cloud.scene_cache import read_scene
from pointsss.cloud.store import open_cloud
from pointsss.errors import InputError
from pointsss.lighting import RayScene
from pointsss.scene import load_scene, open_stage
from pointsss.scene.mesh import MeshInstance
from scenes import make_instancing_stage


def _mesh(name: str, points, tris, **kw) -> MeshInstance:
    points = np.asarray(points, dtype=np.float64)
    tris = np.asarray(tris, dtype=np.int32).reshape(-1, 3)
    return MeshInstance(prim_path=name, points=points, triangles=tris,
                        normals=np.zeros((len(tris), 3, 3), np.float32), **kw)


def _random_mesh(rng, name: str, n_tris: int, centre, size: float) -> MeshInstance:
    pts = np.asarray(centre) + rng.uniform(-size, size, (n_tris * 3, 3))
    return _mesh(name, pts, np.arange(n_tris * 3).reshape(-1, 3))


def _reference(meshes, origins, dirs, tfar=np.inf):
    """Brute force in float64 (Moller-Trumbore over every triangle): the nearest hit per ray and how
    clear-cut it is (its smallest barycentric and the relative gap to the next hit)."""
    m = len(origins)
    out = {"t": np.full(m, np.inf), "mesh": np.full(m, -1), "prim": np.full(m, -1), "u": np.zeros(m),
           "v": np.zeros(m), "margin": np.full(m, np.inf), "gap": np.full(m, np.inf), "cos": np.ones(m),
           "shape": np.ones(m)}
    all_t = []
    for k, mesh in enumerate(meshes):
        p = mesh.points[mesh.triangles]
        if not len(p):
            continue
        p0, e1, e2 = p[:, 0], p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
        pv = np.cross(dirs[:, None, :], e2[None])
        det = np.einsum("tk,mtk->mt", e1, pv)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            s = origins[:, None, :] - p0[None]
            u = np.einsum("mtk,mtk->mt", s, pv) * inv
            q = np.cross(s, e1[None])
            v = np.einsum("mk,mtk->mt", dirs, q) * inv
            t = np.einsum("tk,mtk->mt", e2, q) * inv
        ok = (np.abs(det) > 1e-300) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (t < np.asarray(tfar)[..., None])
        t = np.where(ok, t, np.inf)
        all_t.append(t)
        j = np.argmin(t, axis=1)
        tj = t[np.arange(m), j]
        better = tj < out["t"]
        rows = np.flatnonzero(better)
        uj, vj = u[rows, j[rows]], v[rows, j[rows]]
        out["t"][rows], out["mesh"][rows], out["prim"][rows] = tj[rows], k, j[rows]
        out["u"][rows], out["v"][rows] = uj, vj
        out["margin"][rows] = np.minimum(np.minimum(uj, vj), 1 - uj - vj)
        n = np.cross(e1, e2)[j[rows]]
        longest = np.max([np.einsum("ik,ik->i", e, e) for e in (e1, e2, e2 - e1)], axis=0)[j[rows]]
        out["shape"][rows] = np.linalg.norm(n, axis=1) / longest  # 1 / aspect ratio, about
        out["cos"][rows] = np.abs(np.einsum("ik,ik->i", n, dirs[rows])) / (
            np.linalg.norm(n, axis=1) * np.linalg.norm(dirs[rows], axis=1))
    if all_t:
        t = np.sort(np.concatenate(all_t, axis=1), axis=1)
        if t.shape[1] > 1:
            with np.errstate(invalid="ignore"):
                out["gap"] = np.where(np.isfinite(t[:, 0]), (t[:, 1] - t[:, 0]) / np.maximum(t[:, 0], 1e-12), np.inf)
    return out


def _rays_at(rng, meshes, n: int, spread: float):
    """Rays from random points towards random points inside random triangles (and as many misses)."""
    pick = rng.integers(0, len(meshes), n)
    targets = []
    for k in pick:
        mesh = meshes[k]
        tri = mesh.points[mesh.triangles[rng.integers(0, len(mesh.triangles))]]
        b = rng.dirichlet((2.0, 2.0, 2.0))
        targets.append(b @ tri)
    targets = np.asarray(targets)
    origins = targets + rng.normal(size=(n, 3)) * spread
    dirs = targets - origins
    miss_o = rng.normal(size=(n, 3)) * spread
    miss_d = rng.normal(size=(n, 3))
    return np.concatenate([origins, miss_o]), np.concatenate([dirs, miss_d])


def _clear(ref) -> np.ndarray:
    """Rays whose answer is clear-cut: no hit, or a hit away from every edge and from the next hit, not
    grazing its triangle (where float32's error in t grows as 1 / cos)."""
    return (ref["mesh"] < 0) | ((ref["margin"] > 1e-4) & (ref["gap"] > 1e-4) & (ref["cos"] > 0.1))


def _assert_matches(got, ref, keep):
    assert np.array_equal(got["mesh"][keep], ref["mesh"][keep])
    assert np.array_equal(got["prim"][keep], ref["prim"][keep])
    hit = keep & (ref["mesh"] >= 0)
    assert hit.sum() > 0
    np.testing.assert_allclose(got["t"][hit], ref["t"][hit], rtol=2e-5, atol=1e-6)
    # barycentrics: float32's error grows with the aspect ratio; check them on triangles of fair shape
    fair = hit & (ref["shape"] > 0.1)
    assert fair.sum() > 0.5 * hit.sum()
    np.testing.assert_allclose(got["u"][fair], ref["u"][fair], atol=2e-4)
    np.testing.assert_allclose(got["v"][fair], ref["v"][fair], atol=2e-4)
    assert np.all(np.isinf(got["t"][keep & (ref["mesh"] < 0)]))


def test_first_hits_match_a_brute_force_reference_on_random_scenes():
    for seed in range(3):
        rng = np.random.default_rng(seed)
        meshes = [_random_mesh(rng, f"/m{k}", int(rng.integers(5, 40)), rng.uniform(-3, 3, 3), 1.5)
                  for k in range(5)]
        o, d = _rays_at(rng, meshes, 300, 4.0)
        got = RayScene(meshes).intersect(o, d)
        ref = _reference(meshes, o, d)
        keep = _clear(ref)
        assert keep.mean() > 0.9
        _assert_matches(got, ref, keep)
        # geometric normals: unit, along the world cross product of the hit triangle's edges
        hit = keep & (ref["mesh"] >= 0)
        for i in np.flatnonzero(hit)[:50]:
            tri = meshes[ref["mesh"][i]].points[meshes[ref["mesh"][i]].triangles[ref["prim"][i]]]
            n = np.cross(tri[1] - tri[0], tri[2] - tri[0])
            np.testing.assert_allclose(got["ng"][i], n / np.linalg.norm(n), atol=1e-5)


def test_shadow_rays_match_the_reference_within_tfar():
    rng = np.random.default_rng(7)
    meshes = [_random_mesh(rng, f"/m{k}", 30, rng.uniform(-2, 2, 3), 1.5) for k in range(4)]
    o, d = _rays_at(rng, meshes, 300, 4.0)
    tfar = rng.uniform(0.2, 1.5, len(o))
    ref = _reference(meshes, o, d, tfar)
    full = _reference(meshes, o, d)
    # clear-cut: no hit near an edge and the nearest hit not within a hair of tfar
    keep = _clear(full) & (np.abs(full["t"] - tfar) > 1e-4 * tfar)
    got = RayScene(meshes).occluded(o, d, tfar=tfar)
    assert np.array_equal(got[keep], (ref["mesh"] >= 0)[keep])
    assert got[keep].any() and (~got[keep]).any()


def _instanced_scene(rng, n_protos: int = 3, per_proto: int = 5, mirror_every: int = 3):
    """Meshes placing prototypes by random similarity transforms (some mirrored: their triangles
    wound the other way, as the scene reader makes them), plus two meshes of their own."""
    meshes = []
    pid = 0
    for k in range(n_protos):
        local = rng.uniform(-1, 1, (60, 3)) + [0.0, 0.0, 5.0 * k]
        tris = rng.integers(0, 60, (40, 3)).astype(np.int32)
        tris = tris[(tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])]
        flipped = np.ascontiguousarray(tris[:, [0, 2, 1]])
        for j in range(per_proto):
            q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
            q *= np.sign(np.linalg.det(q))  # a rotation
            mirror = j % mirror_every == 1
            a = q * rng.uniform(0.5, 2.0) * (np.diag([-1.0, 1.0, 1.0]) if mirror else np.eye(3))
            xf = np.eye(4)
            xf[:3, :3] = a
            xf[3, :3] = rng.uniform(-10, 10, 3)
            points = local @ a + xf[3, :3]
            meshes.append(_mesh(f"/p{k}_{j}", points, flipped if mirror else tris, prototype=pid + int(mirror),
                                local_points=local, transform=xf))
        pid += 2
    meshes.append(_random_mesh(rng, "/own0", 20, (0, 0, 0), 3.0))
    meshes.append(_random_mesh(rng, "/own1", 20, (4, 0, 0), 3.0))
    return meshes


def _flattened(meshes):
    return [dataclasses.replace(m, prototype=None, local_points=None, transform=None) for m in meshes]


def test_instanced_prototypes_answer_as_the_same_meshes_flattened():
    rng = np.random.default_rng(3)
    meshes = _instanced_scene(rng)
    inst, flat = RayScene(meshes), RayScene(_flattened(meshes))
    # three prototypes, each placed plainly and mirrored: six Embree prototype scenes
    assert inst._embree.n_prototypes == 6 and flat._embree.n_prototypes == 0
    assert inst._embree.n_geometries == flat._embree.n_geometries == len(meshes)
    assert np.array_equal(inst.origin, flat.origin) and inst.min_offset == flat.min_offset
    o, d = _rays_at(rng, meshes, 2000, 6.0)
    a, b = inst.intersect(o, d), flat.intersect(o, d)
    ref = _reference(meshes, o, d)
    keep = _clear(ref)
    assert keep.mean() > 0.9
    _assert_matches(a, ref, keep)
    assert np.array_equal(a["mesh"][keep], b["mesh"][keep]) and np.array_equal(a["prim"][keep], b["prim"][keep])
    hit = keep & (a["mesh"] >= 0)
    np.testing.assert_allclose(a["t"][hit], b["t"][hit], rtol=2e-5, atol=1e-6)
    fair = hit & (ref["shape"] > 0.1)
    np.testing.assert_allclose(a["u"][fair], b["u"][fair], atol=2e-4)
    np.testing.assert_allclose(a["v"][fair], b["v"][fair], atol=2e-4)
    # mirrored placements face the same way (float32 vertices: fair triangles only)
    np.testing.assert_allclose(a["ng"][fair], b["ng"][fair], atol=2e-5)
    tfar = rng.uniform(0.5, 1.5, len(o))
    near_end = np.abs(ref["t"] - tfar) < 1e-4 * tfar
    assert np.array_equal(inst.occluded(o, d, tfar)[keep & ~near_end], flat.occluded(o, d, tfar)[keep & ~near_end])


def test_a_placement_whose_triangles_or_local_points_differ_from_its_prototypes_is_a_mesh_of_its_own():
    rng = np.random.default_rng(4)
    meshes = _instanced_scene(rng, n_protos=1, per_proto=4, mirror_every=99)  # the second one mirrored
    odd = meshes[3]
    meshes[3] = dataclasses.replace(odd, triangles=odd.triangles[:-1])  # one triangle dropped
    other = meshes[2]  # the same prototype id over other local points
    local = other.local_points + 0.1
    meshes[2] = dataclasses.replace(other, local_points=local,
                                    points=local @ other.transform[:3, :3] + other.transform[3, :3])
    rs = RayScene(meshes)
    assert rs._embree.n_prototypes == 0
    meshes.append(dataclasses.replace(meshes[0], prim_path="/again", triangles=meshes[0].triangles.copy()))
    rs = RayScene(meshes)
    assert rs._embree.n_prototypes == 1  # equal (not the same) arrays place one prototype
    o, d = _rays_at(rng, meshes, 500, 6.0)
    ref = _reference(meshes, o, d)
    _assert_matches(rs.intersect(o, d), ref, _clear(ref))


def test_huge_coordinates_trace_as_at_the_origin():
    rng = np.random.default_rng(5)
    near = _instanced_scene(rng)
    shift = np.array([1e7, -1e7, 1e7])
    far = []
    for m in near:
        kw = {}
        if m.transform is not None:
            xf = m.transform.copy()
            xf[3, :3] += shift
            kw = {"transform": xf}
        far.append(dataclasses.replace(m, points=m.points + shift, **kw))
    o, d = _rays_at(rng, near, 1000, 6.0)
    a, b = RayScene(near).intersect(o, d), RayScene(far).intersect(o + shift, d)
    ref = _reference(near, o, d)
    keep = _clear(ref)
    _assert_matches(b, ref, keep)
    assert np.array_equal(a["mesh"][keep], b["mesh"][keep])
    # shadow rays from surface points offset in the scene's frame see no self-hit
    rs = RayScene(far)
    hit = keep & (b["mesh"] >= 0)
    p = o[hit] + shift + d[hit] * b["t"][hit, None]
    n = np.where((np.einsum("ij,ij->i", b["ng"][hit], d[hit]) < 0)[:, None], b["ng"][hit], -b["ng"][hit])
    start = rs.offset_origins(p, n)
    back = rs.occluded(start, -d[hit], tfar=np.linalg.norm(d[hit], axis=1) * 1e-3)
    assert not back.any()


def test_degenerate_triangles_are_never_hit_and_do_not_hide_what_is_behind():
    wall = _mesh("/wall", [[-5, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0]], [[0, 1, 2], [0, 2, 3]])
    # zero-area triangles in front of the wall: collinear, repeated vertices, a point
    junk = _mesh("/junk", [[-1, 0, 1], [0, 0, 1], [1, 0, 1], [0, 1, 1], [0, 1, 1]],
                 [[0, 1, 2], [3, 3, 4], [1, 1, 1], [0, 3, 4]])
    rs = RayScene([junk, wall])
    xs = np.linspace(-1.5, 1.5, 31)
    o = np.stack([xs, np.full_like(xs, 0.0), np.full_like(xs, 3.0)], axis=1)
    o = np.concatenate([o, o + [0, 1, 0], o + [0.01, 0.5, 0]])
    d = np.broadcast_to([0.0, 0.0, -1.0], o.shape)
    hit = rs.intersect(o, d)
    assert np.all(hit["mesh"] == 1)
    np.testing.assert_allclose(hit["t"], 3.0, rtol=1e-6)
    np.testing.assert_allclose(hit["ng"], np.broadcast_to([0.0, 0.0, 1.0], o.shape), atol=1e-7)
    assert not rs.occluded(o, d, tfar=2.5).any()
    assert rs.occluded(o, d, tfar=3.5).all()


def test_an_empty_scene_answers_misses():
    rays = np.zeros((4, 3)), np.broadcast_to([0.0, 0.0, 1.0], (4, 3))
    for meshes in ([], [_mesh("/nothing", np.zeros((3, 3)), np.zeros((0, 3)))]):
        rs = RayScene(meshes)
        assert rs.n_triangles == 0 and rs._embree is None
        assert not rs.occluded(*rays).any()
        hit = rs.intersect(*rays)
        assert np.all(hit["mesh"] == -1) and np.all(np.isinf(hit["t"])) and not hit["ng"].any()
        rs.commit()
    # an empty mesh beside a real one is skipped, and the real one keeps its index
    tri = _mesh("/tri", [[-1, -1, 1], [1, -1, 1], [0, 1, 1]], [[0, 1, 2]])
    rs = RayScene([_mesh("/nothing", np.zeros((3, 3)), np.zeros((0, 3))), tri])
    assert np.all(rs.intersect(*rays)["mesh"] == 1)


def test_thread_count_does_not_change_any_answer():
    rng = np.random.default_rng(6)
    meshes = _instanced_scene(rng, n_protos=4, per_proto=8)
    o, d = _rays_at(rng, meshes, 12000, 6.0)  # several blocks of rays per thread
    tfar = rng.uniform(0.5, 1.5, len(o))
    runs = []
    for threads in (1, 2, 3, 8):
        rs = RayScene(meshes, threads=threads)
        runs.append((rs.intersect(o, d), rs.occluded(o, d, tfar)))
    for hits, occ in runs[1:]:
        for key in ("t", "mesh", "prim", "u", "v", "ng"):
            assert hits[key].tobytes() == runs[0][0][key].tobytes(), key
        assert np.array_equal(occ, runs[0][1])


def test_rays_traced_counts_live_rays_and_bad_input_is_refused():
    tri = _mesh("/tri", [[-1, -1, 1], [1, -1, 1], [0, 1, 1]], [[0, 1, 2]])
    rs = RayScene([tri])
    o, d = np.zeros((3, 3)), np.broadcast_to([0.0, 0.0, 1.0], (3, 3))
    rs.occluded(o, d, tfar=[1.0, 0.0, 2.0])
    rs.intersect(o, d, tnear=[0.0, 0.5, 0.0], tfar=[1.0, 0.5, 2.0])
    assert rs.rays_traced == 4
    with pytest.raises(InputError, match="triangle index lies outside"):
        RayScene([_mesh("/bad", np.zeros((3, 3)), [[0, 1, 3]])])
    with pytest.raises(InputError, match="non-finite"):
        RayScene([_mesh("/nan", [[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]], [[0, 1, 2]])])
    with pytest.raises(InputError, match="zero direction"):
        rs.intersect(o, np.zeros((3, 3)))


def test_the_native_scene_refuses_buffers_it_cannot_read():
    scene = _core.RayScene(1)
    verts = np.zeros((3, 3), np.float32)  # no padding row past the last vertex
    with pytest.raises(ValueError, match="padding row"):
        scene.add_mesh(0, verts, 0, 3, np.array([[0, 1, 2]], np.uint32))
    with pytest.raises(ValueError, match="outside the 3 vertices"):
        scene.add_mesh(0, np.zeros((4, 3), np.float32), 0, 3, np.array([[0, 1, 3]], np.uint32))
    with pytest.raises(ValueError, match="prototype 0"):
        scene.add_instance(0, 0, np.zeros((3, 4)))
    assert _core.embree_version().startswith("3.")


def test_the_reader_and_the_cloud_carry_instancing_to_the_ray_scene(tmp_path):
    stage_path = make_instancing_stage(tmp_path / "inst.usda")
    meshes = load_scene(open_stage(stage_path), 1.0).meshes
    placed = [m for m in meshes if m.prototype is not None]
    assert len(placed) == 7  # 3 native instances and 4 point instances
    assert len({m.prototype for m in placed}) == 2
    for m in placed:
        world = m.local_points @ m.transform[:3, :3] + m.transform[3, :3]
        np.testing.assert_allclose(world, m.points, atol=1e-12)
    same = [m for m in placed if m.prototype == placed[0].prototype]
    assert all(m.local_points is same[0].local_points and m.triangles is same[0].triangles for m in same)
    rs = RayScene(meshes)
    assert rs._embree.n_prototypes == 2
    res = pointsss.bake(stage_path, 1, tmp_path / "cloud", spacing=0.1)
    store = open_cloud(res.path)
    assert store.manifest["scene"]["prototypes"] == 2
    back = read_scene(store)
    for a, b in zip(back, meshes, strict=True):
        assert (a.prototype is None) == (b.prototype is None)
        if a.prototype is not None:
            assert a.local_points.tobytes() == b.local_points.tobytes()
            assert a.transform.tobytes() == b.transform.tobytes()
    rb = RayScene(back)
    assert rb._embree.n_prototypes == 2
    rng = np.random.default_rng(8)
    o = rng.uniform(-3, 3, (500, 3)) + [0, 0, 4]
    d = rng.normal(size=(500, 3)) - [0, 0, 2]
    x, y = rs.intersect(o, d), rb.intersect(o, d)
    for key in ("t", "mesh", "prim", "u", "v", "ng"):
        assert x[key].tobytes() == y[key].tobytes(), key


def test_a_cloud_scene_of_the_version_before_instancing_sends_the_tile_to_the_stage():
    from pointsss.cloud.scene_cache import SCENE_VERSION, scene_key, scene_mismatch

    key = scene_key(stage_hash="a" * 64, frame=1.0, time_code=1.0, settings={}, variants=None)
    section = {**key, "version": 1, "arrays": [], "meshes": 0, "sss_meshes": 0, "vertices": 0, "triangles": 0}
    assert SCENE_VERSION == 3
    assert scene_mismatch(section, key) == "the cloud's scene is version 1, this pointsss reads 3"
    assert scene_mismatch({**section, "version": 3, "prototypes": 0}, key) is None
