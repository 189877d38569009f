"""Hostile meshes never crash the scene reader: random topology, duplicate and
out-of-range indices, NaN-free but degenerate points, every scheme."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import scenes
from pointsss.scene import load_scene


@st.composite
def meshes(draw):
    n_points = draw(st.integers(1, 12))
    coords = st.floats(-10, 10, allow_nan=False, allow_infinity=False, width=32)
    points = draw(st.lists(st.tuples(coords, coords, coords), min_size=n_points, max_size=n_points))
    if draw(st.booleans()):  # flatten some points onto each other
        points = [points[0]] * (n_points // 2) + points[n_points // 2:]
    counts = draw(st.lists(st.integers(0, 6), min_size=1, max_size=8))
    total = sum(counts) + draw(st.sampled_from([0, 0, 0, 1, -1]))
    indices = draw(st.lists(st.integers(-1, n_points), min_size=max(total, 0), max_size=max(total, 0)))
    scheme = draw(st.sampled_from(["none", "catmullClark", "loop", "bilinear"]))
    orientation = draw(st.sampled_from(["rightHanded", "leftHanded"]))
    return points, counts, indices, scheme, orientation


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(meshes())
def test_random_meshes_never_crash(mesh):
    points, counts, indices, scheme, orientation = mesh
    stage = scenes.make_stage()
    scenes.add_mesh(stage, "/World/M", points, counts, indices, subdivision_scheme=scheme, orientation=orientation)
    scene = load_scene(stage, 1, subdiv_level=2)
    # read, or skipped with a reason
    assert scene.meshes or any(s["prim"] == "/World/M" and s["reason"] for s in scene.skipped)
    for m in scene.meshes:
        assert len(m.triangles) > 0
        assert np.all(np.isfinite(m.points)) and np.all(np.isfinite(m.normals))
        assert np.allclose(np.linalg.norm(m.normals, axis=2), 1.0, atol=1e-5)
        assert m.triangles.min() >= 0 and m.triangles.max() < len(m.points)
        assert np.all(m.triangle_areas() > 0)
