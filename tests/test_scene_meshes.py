"""Meshes read from stages: transforms, time, orientation, normals, groups,
visibility, purpose, instancing, degenerate input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

import scenes
from pointsss.errors import InputError, StageError
from pointsss.scene import load_scene, open_stage


def _by_path(scene):
    return {m.prim_path: m for m in scene.meshes}


def _reasons(scene):
    out = {}
    for s in scene.skipped:
        out[s["prim"]] = out[s["prim"]] + "; " + s["reason"] if s["prim"] in out else s["reason"]
    return out


def _face_normals(m):
    p = m.points[m.triangles]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def test_plane(tmp_path):
    scene = load_scene(open_stage(scenes.make_plane_stage(tmp_path / "p.usda", size=6.0, resolution=3)), 1)
    (m,) = scene.meshes
    assert m.points.dtype == np.float64 and m.triangles.dtype == np.int32 and m.normals.dtype == np.float32
    assert m.triangles.shape == (18, 3) and m.normals.shape == (18, 3, 3)
    assert m.triangle_areas().sum() == pytest.approx(36.0)
    assert np.allclose(m.normals, [0, 0, 1])
    assert np.allclose(_face_normals(m), [0, 0, 1])  # CCW seen from the front
    assert m.is_sss and m.group == "/World/Plane"
    assert scene.sss_meshes == [m]
    assert scene.groups() == {"/World/Plane": ["/World/Plane"]}
    assert np.allclose(scene.bounds(), [[-3, -3, 0], [3, 3, 0]])


def test_sphere_normals_outward_and_smooth(tmp_path):
    p = scenes.make_sphere_stage(tmp_path / "s.usda", radius=2.0, center=(1, 2, 3), n_lat=16, n_lon=32)
    (m,) = load_scene(open_stage(p), 1).meshes
    c = np.array([1.0, 2.0, 3.0])
    radial = m.points[m.triangles] - c
    radial /= np.linalg.norm(radial, axis=2, keepdims=True)
    # smooth vertex normals of a fine UV sphere are close to radial
    assert np.min(np.einsum("tkc,tkc->tk", radial, m.normals)) > 0.99
    assert np.all(np.einsum("tc,tc->t", _face_normals(m), radial.mean(axis=1)) > 0)
    assert m.triangle_areas().sum() == pytest.approx(4 * math.pi * 4, rel=0.02)


def test_box_with_occluder(tmp_path):
    scene = load_scene(open_stage(scenes.make_occluded_plane_stage(tmp_path / "o.usda")), 1)
    ms = _by_path(scene)
    assert set(ms) == {"/World/Plane", "/World/Occluder"}
    occ = ms["/World/Occluder"]
    assert occ.material is None and ms["/World/Plane"].material is not None
    assert [m.prim_path for m in scene.sss_meshes] == ["/World/Plane"]
    assert occ.triangle_areas().sum() == pytest.approx(24.0)
    assert "occluder only" in _reasons(scene)["/World/Occluder"]
    # outward faces: each face normal points away from the box centre
    centre = np.array([0.0, 0.0, 3.0])
    fc = occ.points[occ.triangles].mean(axis=1) - centre
    assert np.all(np.einsum("tc,tc->t", _face_normals(occ), fc) > 0)


def test_unbound_mesh_is_occluder(tmp_path):
    stage = scenes.make_stage()
    scenes.add_box(stage, "/World/Wall")
    scene = load_scene(stage, 1)
    assert scene.meshes[0].material is None
    assert _reasons(scene)["/World/Wall"] == "no material bound: occluder only"


def test_two_groups(tmp_path):
    scene = load_scene(open_stage(scenes.make_two_group_stage(tmp_path / "g.usda")), 1)
    assert scene.groups() == {"/World/C": ["/World/C"], "skin": ["/World/A", "/World/B"]}


def test_group_attribute_and_inheritance(tmp_path):
    stage = scenes.make_stage()
    mat = scenes.add_sss_material(stage)
    UsdGeom.Xform.Define(stage, "/World/Char").GetPrim().CreateAttribute(
        "pointsss:group", Sdf.ValueTypeNames.String).Set("hero")
    scenes.add_plane(stage, "/World/Char/Head", material=mat)
    scenes.add_plane(stage, "/World/Char/Hand", material=mat, group="hands")
    stage.DefinePrim("/World/Prop", "Xform")
    scenes.add_plane(stage, "/World/Prop/Cup", material=mat)
    groups = load_scene(stage, 1).groups()
    assert groups == {"/World/Prop/Cup": ["/World/Prop/Cup"], "hands": ["/World/Char/Hand"],
                      "hero": ["/World/Char/Head"]}


def test_time_sampled_transform_held_outside_samples(tmp_path):
    stage = scenes.make_stage(tmp_path / "t.usda", start=1001, end=1010)
    mat = scenes.add_sss_material(stage)
    mesh = scenes.add_plane(stage, "/World/Plane", 1.0, material=mat)
    op = mesh.AddTranslateOp()
    op.Set(Gf.Vec3d(0, 0, 0), 1001)
    op.Set(Gf.Vec3d(10, 0, 0), 1011)
    stage.GetRootLayer().Save()
    st = open_stage(tmp_path / "t.usda")

    def centre(t):
        m = load_scene(st, t).meshes[0]
        return m.points.mean(axis=0)

    assert np.allclose(centre(1001), [0, 0, 0])
    assert np.allclose(centre(1006), [5, 0, 0])  # linear interpolation between samples
    assert np.allclose(centre(900), [0, 0, 0])   # held before the first sample
    assert np.allclose(centre(2000), [10, 0, 0])  # held after the last


def test_time_sampled_points(tmp_path):
    stage = scenes.make_stage()
    mesh = scenes.add_plane(stage, "/World/P", 2.0)
    pts = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
    mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy((pts * 2).astype(np.float32)), 10)
    mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy((pts * 4).astype(np.float32)), 20)
    area = {t: load_scene(stage, t).meshes[0].triangle_areas().sum() for t in (0, 15, 30)}
    assert area[0] == pytest.approx(16.0) and area[15] == pytest.approx(36.0) and area[30] == pytest.approx(64.0)


def test_left_handed_flips_winding_and_normals():
    stage = scenes.make_stage()
    scenes.add_plane(stage, "/World/R", 2.0)
    scenes.add_plane(stage, "/World/L", 2.0, orientation="leftHanded")
    ms = _by_path(load_scene(stage, 1))
    assert np.allclose(ms["/World/R"].normals, [0, 0, 1])
    assert np.allclose(ms["/World/L"].normals, [0, 0, -1])
    assert np.allclose(_face_normals(ms["/World/L"]), [0, 0, -1])


def test_mirror_transform_keeps_front_consistent():
    stage = scenes.make_stage()
    mesh = scenes.add_plane(stage, "/World/M", 2.0)
    mesh.AddScaleOp().Set(Gf.Vec3f(1, 1, -1))
    (m,) = load_scene(stage, 1).meshes
    assert np.allclose(m.normals, [0, 0, -1])
    assert np.allclose(_face_normals(m), [0, 0, -1])


def test_rotated_scaled_normals():
    stage = scenes.make_stage()
    mesh = scenes.add_plane(stage, "/World/P", 2.0)
    mesh.AddRotateXOp().Set(90.0)
    mesh.AddScaleOp().Set(Gf.Vec3f(3, 1, 1))
    (m,) = load_scene(stage, 1).meshes
    assert np.allclose(m.normals, [0, -1, 0], atol=1e-6)  # +Z rotated 90° about X
    assert m.triangle_areas().sum() == pytest.approx(12.0)


@pytest.mark.parametrize("primvar", [True, False])
def test_face_varying_normals_honoured(primvar):
    stage = scenes.make_stage()
    pts, counts, idx = scenes.plane_arrays(2.0, 2)  # 4 quads = 16 face-vertices
    tilt = np.array([[math.sin(0.1 * k), 0.0, math.cos(0.1 * k)] for k in range(16)])
    if primvar:
        mesh = scenes.add_mesh(stage, "/World/P", pts, counts, idx, normals=tilt,
                               normals_interpolation="faceVarying")
    else:
        mesh = scenes.add_mesh(stage, "/World/P", pts, counts, idx)
        mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(tilt.astype(np.float32)))
        mesh.SetNormalsInterpolation("faceVarying")
    (m,) = load_scene(stage, 1).meshes
    # fan of quad (c0,c1,c2,c3): triangles (c0,c1,c2), (c0,c2,c3)
    expect = []
    for f in range(4):
        c = 4 * f + np.array([0, 1, 2, 3])
        expect += [tilt[c[[0, 1, 2]]], tilt[c[[0, 2, 3]]]]
    assert np.allclose(m.normals, np.array(expect), atol=1e-6)
    assert m.info["normals"] == "authored (faceVarying)"


def test_indexed_uniform_and_vertex_normals():
    stage = scenes.make_stage()
    pts, counts, idx = scenes.plane_arrays(2.0, 2)
    mesh = scenes.add_mesh(stage, "/World/U", pts, counts, idx)
    pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("normals", Sdf.ValueTypeNames.Normal3fArray, "uniform")
    pv.Set(Vt.Vec3fArray([Gf.Vec3f(0, 0, 1), Gf.Vec3f(1, 0, 0)]))
    pv.SetIndices(Vt.IntArray([0, 1, 1, 0]))
    vn = np.tile([0.0, 0.6, 0.8], (9, 1))
    scenes.add_mesh(stage, "/World/V", pts + [5, 0, 0], counts, idx, normals=vn, normals_interpolation="vertex")
    ms = _by_path(load_scene(stage, 1))
    u = ms["/World/U"].normals
    assert np.allclose(u[0:2], [0, 0, 1]) and np.allclose(u[2:6], [1, 0, 0]) and np.allclose(u[6:8], [0, 0, 1])
    assert np.allclose(ms["/World/V"].normals, [0, 0.6, 0.8], atol=1e-6)


def test_wrong_count_normals_fall_back_to_smooth():
    stage = scenes.make_stage()
    pts, counts, idx = scenes.plane_arrays(2.0, 2)
    scenes.add_mesh(stage, "/World/P", pts, counts, idx, normals=[[1, 0, 0]] * 5,
                    normals_interpolation="faceVarying")
    (m,) = load_scene(stage, 1).meshes
    assert np.allclose(m.normals, [0, 0, 1])
    assert "smooth (faceVarying normals: 5 values for 16 face-vertices)" == m.info["normals"]


def test_polygons_triangulated_and_holes():
    stage = scenes.make_stage()
    hexagon = [[math.cos(a), math.sin(a), 0.0] for a in np.linspace(0, 2 * math.pi, 6, endpoint=False)]
    scenes.add_mesh(stage, "/World/Hex", hexagon, [6], range(6))
    pts, counts, idx = scenes.plane_arrays(3.0, 3)
    grid = scenes.add_mesh(stage, "/World/Grid", pts, counts, idx)
    grid.CreateHoleIndicesAttr(Vt.IntArray([4]))
    ms = _by_path(load_scene(stage, 1))
    assert len(ms["/World/Hex"].triangles) == 4
    assert ms["/World/Hex"].triangle_areas().sum() == pytest.approx(1.5 * math.sqrt(3))
    assert ms["/World/Grid"].triangle_areas().sum() == pytest.approx(8.0)


def test_degenerate_triangles_dropped_with_reason():
    stage = scenes.make_stage()
    pts = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0], [0, 0, 0]]
    # a good quad, a zero-area sliver (collinear), a triangle with a repeated index,
    # a triangle on two coincident points, and a 2-vertex face
    counts = [4, 3, 3, 3, 2]
    idx = [0, 1, 2, 3, 0, 1, 4, 1, 1, 2, 0, 5, 2, 0, 1]
    scenes.add_mesh(stage, "/World/D", pts, counts, idx)
    scenes.add_mesh(stage, "/World/AllBad", [[0, 0, 0], [1, 0, 0], [2, 0, 0]], [3], [0, 1, 2])
    scene = load_scene(stage, 1)
    ms = _by_path(scene)
    assert set(ms) == {"/World/D"}
    m = ms["/World/D"]
    assert len(m.triangles) == 2 and m.triangle_areas().sum() == pytest.approx(1.0)
    assert m.info["dropped_triangles"] == 3 and m.info["small_faces"] == 1
    reasons = _reasons(scene)
    assert "3 degenerate triangles dropped" in reasons["/World/D"]
    assert reasons["/World/AllBad"] == "no triangles left (1 degenerate dropped)"
    (bad,) = [s for s in scene.skipped if s["prim"] == "/World/AllBad"]
    assert bad["sss"] is False and bad["material_binding"] is None
    assert np.all(np.isfinite(m.normals))


def test_broken_topology_skipped_not_raised():
    stage = scenes.make_stage()
    scenes.add_mesh(stage, "/World/Over", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [3], [0, 1, 7])
    scenes.add_mesh(stage, "/World/Short", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [4], [0, 1, 2])
    nan = scenes.add_mesh(stage, "/World/NaN", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [3], [0, 1, 2])
    nan.GetPointsAttr().Set(Vt.Vec3fArray([Gf.Vec3f(0, 0, 0), Gf.Vec3f(float("nan"), 0, 0), Gf.Vec3f(0, 1, 0)]))
    UsdGeom.Mesh.Define(stage, "/World/Empty")
    scenes.add_mesh(stage, "/World/Lines", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [2, 1], [0, 1, 2])
    scene = load_scene(stage, 1)
    assert scene.meshes == []
    r = _reasons(scene)
    assert "outside the 3 points" in r["/World/Over"]
    assert "sum to 4 but there are 3" in r["/World/Short"]
    assert "not finite" in r["/World/NaN"]
    assert r["/World/Empty"] == "no points"
    assert r["/World/Lines"] == "no triangles (every face is a hole or has fewer than 3 vertices)"


def test_invisible_and_proxy_skipped_with_reasons():
    stage = scenes.make_stage()
    mat = scenes.add_sss_material(stage)
    scenes.add_plane(stage, "/World/Shown", material=mat)
    scenes.add_plane(stage, "/World/Hidden", material=mat, visibility="invisible")
    UsdGeom.Xform.Define(stage, "/World/HiddenGroup").CreateVisibilityAttr("invisible")
    scenes.add_plane(stage, "/World/HiddenGroup/Child", material=mat)
    scenes.add_plane(stage, "/World/Proxy", material=mat, purpose="proxy")
    scenes.add_plane(stage, "/World/Guide", material=mat, purpose="guide")
    scenes.add_plane(stage, "/World/Render", material=mat, purpose="render")
    UsdGeom.Sphere.Define(stage, "/World/Implicit")
    scene = load_scene(stage, 1)
    assert set(_by_path(scene)) == {"/World/Shown", "/World/Render"}
    r = _reasons(scene)
    assert r["/World/Hidden"] == "invisible" and r["/World/HiddenGroup/Child"] == "invisible"
    assert r["/World/Proxy"].startswith("purpose proxy") and r["/World/Guide"].startswith("purpose guide")
    assert "not a Mesh" in r["/World/Implicit"]
    # asked for, proxies are read
    with_proxy = load_scene(stage, 1, purposes=("default", "render", "proxy"))
    assert "/World/Proxy" in _by_path(with_proxy)
    assert _by_path(with_proxy)["/World/Proxy"].purpose == "proxy"


def test_time_varying_visibility():
    stage = scenes.make_stage()
    mesh = scenes.add_plane(stage, "/World/Blink")
    mesh.CreateVisibilityAttr().Set("invisible", 5)
    mesh.GetVisibilityAttr().Set("inherited", 1)
    assert len(load_scene(stage, 1).meshes) == 1
    assert len(load_scene(stage, 5).meshes) == 0


def test_native_instances_each_at_own_transform(tmp_path):
    stage = scenes.make_stage(tmp_path / "inst.usda")
    mat = scenes.add_sss_material(stage, "/World/Looks/SSS")
    proto = stage.DefinePrim("/World/Protos/Rock", "Xform")
    stage.GetPrimAtPath("/World/Protos").SetSpecifier(Sdf.SpecifierClass)
    scenes.add_plane(stage, "/World/Protos/Rock/Geo", 1.0, material=mat)
    offsets = [(0, 0, 0), (10, 0, 0), (0, 20, 5)]
    for i, off in enumerate(offsets):
        p = stage.DefinePrim(f"/World/Rock{i}", "Xform")
        p.GetInherits().AddInherit(proto.GetPath())
        p.SetInstanceable(True)
        UsdGeom.Xformable(p).AddTranslateOp().Set(Gf.Vec3d(*off))
    stage.GetRootLayer().Save()
    stage = open_stage(tmp_path / "inst.usda")
    assert stage.GetPrimAtPath("/World/Rock1").IsInstance()
    scene = load_scene(stage, 1)
    ms = _by_path(scene)
    assert set(ms) == {f"/World/Rock{i}/Geo" for i in range(3)}
    for i, off in enumerate(offsets):
        m = ms[f"/World/Rock{i}/Geo"]
        assert np.allclose(m.points.mean(axis=0), off)
        assert m.is_sss and m.group == f"/World/Rock{i}/Geo"  # instances don't share a group
    assert len(scene.groups()) == 3


def test_point_instancer_each_at_own_transform():
    stage = scenes.make_stage()
    mat = scenes.add_sss_material(stage)
    inst = UsdGeom.PointInstancer.Define(stage, "/World/Scatter")
    inst.AddTranslateOp().Set(Gf.Vec3d(0, 0, 1))
    proto_a = UsdGeom.Xform.Define(stage, "/World/Scatter/Protos/A")
    proto_a.AddScaleOp().Set(Gf.Vec3f(2, 2, 2))  # the prototype root's own transform applies
    scenes.add_plane(stage, "/World/Scatter/Protos/A/Geo", 1.0, material=mat)
    scenes.add_box(stage, "/World/Scatter/Protos/B", 1.0, (1.0, 0.0, 0.0), material=mat)
    inst.CreatePrototypesRel().SetTargets([proto_a.GetPath(), Sdf.Path("/World/Scatter/Protos/B")])
    positions = [(0, 0, 0), (5, 0, 0), (0, 5, 0), (5, 5, 0)]
    inst.CreateProtoIndicesAttr(Vt.IntArray([0, 1, 0, 1]))
    inst.CreatePositionsAttr(Vt.Vec3fArray([Gf.Vec3f(*p) for p in positions]))
    inst.CreateOrientationsAttr(Vt.QuathArray([Gf.Quath(1, 0, 0, 0)] * 3
                                              + [Gf.Quath(math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4))]))
    scene = load_scene(stage, 1)
    ms = _by_path(scene)
    assert set(ms) == {"/World/Scatter[0]/A/Geo", "/World/Scatter[1]/B", "/World/Scatter[2]/A/Geo",
                       "/World/Scatter[3]/B"}
    # box B sits at +1 x in its prototype; instance 3 is turned 90° about z (half-float quaternion)
    local = [(0, 0, 0), (1, 0, 0), (0, 0, 0), (0, 1, 0)]
    for i, p in enumerate(positions):
        name = f"/World/Scatter[{i}]/" + ("A/Geo" if i % 2 == 0 else "B")
        m = ms[name]
        assert np.allclose(m.points.mean(axis=0), np.add(p, (0, 0, 1)) + local[i], atol=1e-3)
        assert m.group == name and m.info["instance"] == i
    assert ms["/World/Scatter[0]/A/Geo"].triangle_areas().sum() == pytest.approx(4.0)  # scaled by 2
    assert len(scene.groups()) == 4


def test_point_instancer_invisible_ids():
    stage = scenes.make_stage()
    inst = UsdGeom.PointInstancer.Define(stage, "/World/Scatter")
    scenes.add_plane(stage, "/World/Scatter/Protos/P", 1.0)
    inst.CreatePrototypesRel().SetTargets([Sdf.Path("/World/Scatter/Protos/P")])
    inst.CreateProtoIndicesAttr(Vt.IntArray([0, 0, 0]))
    inst.CreatePositionsAttr(Vt.Vec3fArray([Gf.Vec3f(i, 0, 0) for i in range(3)]))
    inst.CreateInvisibleIdsAttr(Vt.Int64Array([1]))
    scene = load_scene(stage, 1)
    assert sorted(_by_path(scene)) == ["/World/Scatter[0]/P", "/World/Scatter[2]/P"]
    assert _reasons(scene)["/World/Scatter"] == "1 instances hidden (invisibleIds or mask)"


def test_group_on_instancer_shared_by_instances():
    stage = scenes.make_stage()
    mat = scenes.add_sss_material(stage)
    inst = UsdGeom.PointInstancer.Define(stage, "/World/Scatter")
    scenes.set_group(inst.GetPrim(), "pebbles")
    scenes.add_plane(stage, "/World/Scatter/Protos/P", 1.0, material=mat)
    inst.CreatePrototypesRel().SetTargets([Sdf.Path("/World/Scatter/Protos/P")])
    inst.CreateProtoIndicesAttr(Vt.IntArray([0, 0]))
    inst.CreatePositionsAttr(Vt.Vec3fArray([Gf.Vec3f(i * 3, 0, 0) for i in range(2)]))
    assert load_scene(stage, 1).groups() == {"pebbles": ["/World/Scatter[0]/P", "/World/Scatter[1]/P"]}


def test_bad_arguments():
    stage = scenes.make_stage()
    with pytest.raises(InputError, match="subdiv_level"):
        load_scene(stage, 1, subdiv_level=9)
    with pytest.raises(StageError, match="open stage"):
        load_scene(None, 1)
    assert load_scene(stage, Usd.TimeCode.Default()).meshes == []
    with pytest.raises(InputError, match="time code must be a number"):
        load_scene(stage, "frame one")
    with pytest.raises(InputError, match="finite"):
        load_scene(stage, float("nan"))


def test_point_instancer_time_sampled_positions_held():
    stage = scenes.make_stage()
    inst = UsdGeom.PointInstancer.Define(stage, "/World/Scatter")
    scenes.add_plane(stage, "/World/Scatter/Protos/P", 1.0)
    inst.CreatePrototypesRel().SetTargets([Sdf.Path("/World/Scatter/Protos/P")])
    inst.CreateProtoIndicesAttr(Vt.IntArray([0, 0]))
    pos = inst.CreatePositionsAttr()
    pos.Set(Vt.Vec3fArray([Gf.Vec3f(0, 0, 0), Gf.Vec3f(0, 3, 0)]), 1)
    pos.Set(Vt.Vec3fArray([Gf.Vec3f(2, 0, 0), Gf.Vec3f(2, 3, 0)]), 3)

    def centres(t):
        return {m.prim_path: m.points.mean(axis=0) for m in load_scene(stage, t).meshes}

    assert np.allclose(centres(2)["/World/Scatter[1]/P"], [1, 3, 0])
    assert np.allclose(centres(10)["/World/Scatter[0]/P"], [2, 0, 0])
    assert np.allclose(centres(-5)["/World/Scatter[0]/P"], [0, 0, 0])


def test_native_instance_material_bound_on_instance_root():
    stage = scenes.make_stage()
    sss = scenes.add_sss_material(stage, "/World/Looks/SSS")
    proto = stage.DefinePrim("/World/Proto", "Xform")
    scenes.add_plane(stage, "/World/Proto/Geo", 1.0)
    for i in range(2):
        p = stage.DefinePrim(f"/World/I{i}", "Xform")
        p.GetReferences().AddInternalReference(proto.GetPath())
        p.SetInstanceable(True)
        UsdGeom.Xformable(p).AddTranslateOp().Set(Gf.Vec3d(0, 0, 5 * i))
    scenes.bind_material(stage.GetPrimAtPath("/World/I1"), sss)
    ms = _by_path(load_scene(stage, 1))
    # /World/Proto itself is a plain (non-instanced) mesh as well
    assert set(ms) == {"/World/Proto/Geo", "/World/I0/Geo", "/World/I1/Geo"}
    assert ms["/World/I0/Geo"].material is None and ms["/World/I1/Geo"].material is not None
    assert np.allclose(ms["/World/I1/Geo"].points[:, 2], 5.0)


def test_concave_polygons_triangulated_without_folds():
    from pointsss.scene.subdiv import fan_triangles

    stage = scenes.make_stage()
    # an L-shaped hexagon (area 3) listed from a vertex whose fan folds over
    ell = np.array([[0, 0, 0], [2, 0, 0], [2, 1, 0], [1, 1, 0], [1, 2, 0], [0, 2, 0]], dtype=float)
    ell_order = [4, 5, 0, 1, 2, 3]
    # a dart (arrowhead) quad of area 1.5 with its reflex vertex second in the list
    dart = np.array([[0, 0, 0], [2, 1, 0], [0, 2, 0], [0.5, 1, 0]])
    dart_order = [2, 3, 0, 1]
    for pts, order in ((ell, ell_order), (dart, dart_order)):  # the plain fan would fold
        c, _ = fan_triangles([len(order)], order)
        t = np.asarray(order)[c]
        n = np.cross(pts[t[:, 1]] - pts[t[:, 0]], pts[t[:, 2]] - pts[t[:, 0]])
        assert np.any(n[:, 2] < 0)
    scenes.add_mesh(stage, "/World/L", ell, [6], ell_order)
    scenes.add_mesh(stage, "/World/Dart", dart, [4], dart_order)
    ms = _by_path(load_scene(stage, 1))
    for name, area, ntri in (("/World/L", 3.0, 4), ("/World/Dart", 1.5, 2)):
        m = ms[name]
        assert len(m.triangles) == ntri
        assert np.allclose(_face_normals(m), [0, 0, 1]), name
        assert m.triangle_areas().sum() == pytest.approx(area), name


def test_instancing_helper_stage(tmp_path):
    scene = load_scene(open_stage(scenes.make_instancing_stage(tmp_path / "i.usda")), 1)
    ms = _by_path(scene)
    for i, off in enumerate(scenes.NATIVE_INSTANCE_OFFSETS):
        assert np.allclose(ms[f"/World/Rock{i}/Geo"].points.mean(axis=0), off)
    for i, pos in enumerate(scenes.POINT_INSTANCE_POSITIONS):
        assert np.allclose(ms[f"/World/Scatter[{i}]/Pebble"].points.mean(axis=0), pos)
    assert len(ms) == 7 and len(scene.groups()) == 7


def test_point_instancer_prototypes_under_invisible_class_holder():
    """Prototypes kept out of normal traversal (a "class" holder made invisible)
    are still drawn through the instancer; a prototype's own visibility and
    purpose count."""
    stage = scenes.make_stage()
    holder = UsdGeom.Scope.Define(stage, "/World/Protos")
    holder.GetPrim().SetSpecifier(Sdf.SpecifierClass)
    holder.CreateVisibilityAttr("invisible")
    scenes.add_plane(stage, "/World/Protos/Leaf", 1.0)
    scenes.add_plane(stage, "/World/Protos/Hidden", 1.0, visibility="invisible")
    scenes.add_plane(stage, "/World/Protos/Guide", 1.0, purpose="guide")
    inst = UsdGeom.PointInstancer.Define(stage, "/World/Tree")
    inst.CreatePrototypesRel().SetTargets([Sdf.Path(f"/World/Protos/{n}") for n in ("Leaf", "Hidden", "Guide")])
    inst.CreateProtoIndicesAttr(Vt.IntArray([0, 1, 2, 0]))
    inst.CreatePositionsAttr(Vt.Vec3fArray([Gf.Vec3f(i, 0, 0) for i in range(4)]))
    scene = load_scene(stage, 1)
    assert sorted(_by_path(scene)) == ["/World/Tree[0]/Leaf", "/World/Tree[3]/Leaf"]
    r = _reasons(scene)
    assert r["/World/Protos/Hidden"] == "invisible prototype mesh"
    assert r["/World/Protos/Guide"] == "prototype purpose guide"


def test_nested_point_instancers():
    """A tree instancer whose prototype holds a leaf instancer: every leaf at
    outer × inner transform, named by both indices."""
    stage = scenes.make_stage()
    outer = UsdGeom.PointInstancer.Define(stage, "/World/Forest")
    tree = UsdGeom.Xform.Define(stage, "/World/Forest/Protos/Tree")
    inner = UsdGeom.PointInstancer.Define(stage, "/World/Forest/Protos/Tree/Leaves")
    inner.AddTranslateOp().Set(Gf.Vec3d(0, 0, 2))
    scenes.add_plane(stage, "/World/Forest/Protos/Tree/Leaves/Protos/Leaf", 0.5)
    inner.CreatePrototypesRel().SetTargets([Sdf.Path("/World/Forest/Protos/Tree/Leaves/Protos/Leaf")])
    inner.CreateProtoIndicesAttr(Vt.IntArray([0, 0]))
    inner.CreatePositionsAttr(Vt.Vec3fArray([Gf.Vec3f(0, 0, 0), Gf.Vec3f(1, 0, 0)]))
    outer.CreatePrototypesRel().SetTargets([tree.GetPath()])
    outer.CreateProtoIndicesAttr(Vt.IntArray([0, 0, 0]))
    outer.CreatePositionsAttr(Vt.Vec3fArray([Gf.Vec3f(10 * i, 0, 0) for i in range(3)]))
    ms = _by_path(load_scene(stage, 1))
    assert len(ms) == 6
    for i in range(3):
        for j in range(2):
            m = ms[f"/World/Forest[{i}]/Tree/Leaves[{j}]/Leaf"]
            assert np.allclose(m.points.mean(axis=0), [10 * i + j, 0, 2])
            assert m.info["instance"] == i and m.info["nested"]["instance"] == j
