"""The rect light's estimator under a partial shadow against an analytic value:
Lambert's formula for the irradiance from a uniformly emitting polygon,
applied to the part of the light that the receiver sees past a straight
blocker edge. Not the estimator against itself at more samples."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pointsss.lighting import Light, LightRig, RayScene
from pointsss.scene.mesh import MeshInstance

BLOCKER_Z = 1.0
LIGHT_Z = 2.0
HALF = 1.0  # the rect light spans [-1, 1] x [-1, 1] at z = 2, facing down


def lambert_polygon_irradiance(p: np.ndarray, n: np.ndarray, vertices: np.ndarray, radiance: float) -> float:
    """E = L/2 sum_i angle(v_i, v_i+1) (n . unit(v_i x v_i+1)), with v_i the vertices seen from p,
    the polygon wound so that it faces p (Lambert 1760; e.g. Arvo 1995, eq. 2)."""
    v = vertices - p
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    total = 0.0
    for i in range(len(v)):
        a, b = v[i], v[(i + 1) % len(v)]
        cross = np.cross(a, b)
        total += math.acos(float(np.clip(a @ b, -1.0, 1.0))) * float(n @ (cross / np.linalg.norm(cross)))
    return 0.5 * radiance * abs(total)


def visible_part(px: float) -> np.ndarray:
    """The light's part seen from (px, y, 0) past the blocker z = 1, x < 0: a ray to the light
    point q crosses z = 1 at (p + q)/2, so q is seen when q_x >= -p_x."""
    x0 = max(-HALF, -px)
    return np.array([[x0, -HALF, LIGHT_Z], [HALF, -HALF, LIGHT_Z], [HALF, HALF, LIGHT_Z], [x0, HALF, LIGHT_Z]])


def _scene_and_rig():
    p = np.array([[-5, -5, BLOCKER_Z], [0, -5, BLOCKER_Z], [0, 5, BLOCKER_Z], [-5, 5, BLOCKER_Z]], float)
    tri = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    blocker = MeshInstance("/blocker", p, tri, np.tile(np.array([0, 0, 1.0], np.float32), (2, 3, 1)))
    m = np.eye(4)
    m[3, :3] = (0.0, 0.0, LIGHT_Z)
    rig = LightRig([Light("rect", [1.0] * 3, m, width=2 * HALF, height=2 * HALF)])
    return RayScene([blocker]), rig


def test_lambert_formula_agrees_with_the_unshadowed_closed_form():
    _, rig = _scene_and_rig()
    p, n = np.array([0.3, -0.2, 0.0]), np.array([0.0, 0.0, 1.0])
    full = np.array([[-HALF, -HALF, LIGHT_Z], [HALF, -HALF, LIGHT_Z], [HALF, HALF, LIGHT_Z], [-HALF, HALF, LIGHT_Z]])
    ref = lambert_polygon_irradiance(p, n, full, 1.0)
    got = rig.irradiance(p[None], n[None], 1.0, samples=4)[0, 0]
    assert got == pytest.approx(ref, rel=1e-5)


@pytest.mark.parametrize("samples", [16, 64])
def test_half_shadowed_rect_against_the_lambert_polygon(samples):
    scene, rig = _scene_and_rig()
    rng = np.random.default_rng(9)
    m = 400
    pts = np.column_stack([rng.uniform(-0.9, 0.9, m), rng.uniform(-0.5, 0.5, m), np.zeros(m)])
    up = np.array([0.0, 0.0, 1.0])
    got = rig.irradiance(pts, np.tile(up, (m, 1)), 1.0, scene, samples=samples)[:, 0]
    ref = np.array([lambert_polygon_irradiance(p, up, visible_part(p[0]), 1.0) for p in pts])
    assert ref.min() > 0.0 and ref.max() / ref.min() > 3.0  # the shadow really cuts the light
    # unbiased: the mean over the receivers within about twice its noise (measured: +0.45 % at 16
    # samples, -0.08 % at 64); each point within the sampling noise (measured: 4.3 % and 1.1 % RMS)
    assert got.mean() == pytest.approx(ref.mean(), rel=1e-2 if samples == 16 else 3e-3)
    rel_rms = float(np.sqrt(np.mean((got - ref) ** 2)) / ref.mean())
    assert rel_rms < (0.06 if samples == 16 else 0.016)
    assert rel_rms > 0.0  # the penumbra is sampled, not looked up
