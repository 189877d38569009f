"""examples/sphere.usda: the step model's probes past a sphere's terminator.

The step model lights a point of the tangent disk by a ray from the light's
side through it; the first hit is taken for the surface under the point when
it lies within h of it along the shading normal. On the dark side of a
sphere, a little past the terminator, the sphere's own lit side lies within
h along the normal too (the light runs nearly along the surface there), so
those points used to read as lit: the step model then added a half-disk of
light to points 15-19 degrees into the shadow, and the shipped example's
study read R 4.24 % at 1/12 of the density against 1.05 % for the plain
method. A hit more than 2h before the point along the ray is the body
between it and the light: it shadows the point.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SPHERE = ROOT / "examples" / "sphere.usda"
RADIUS = 4.0  # cm, the example's sphere, centred at the origin, lit from +x


@pytest.fixture(scope="module")
def sphere_probe():
    from pointsss.evaluate.edge import step_lights
    from pointsss.evaluate.tile import _lit_from_the_lights, _scene_reach
    from pointsss.lighting import LightRig, RayScene
    from pointsss.scene import load_scene, open_stage

    stage = open_stage(str(SPHERE))
    meshes = load_scene(stage, 1.0).meshes
    rig = LightRig.from_stage(stage, 1.0).link_meshes(meshes)
    ray_scene = RayScene(meshes)
    ray_scene.commit()
    hard = step_lights(rig)
    far = _scene_reach(meshes, ray_scene)
    mesh_group = np.zeros(len(meshes) + 1, np.int64)
    mesh_group[-1] = -1

    def probe(p: np.ndarray, n: np.ndarray, h: float):
        k = len(p)
        return _lit_from_the_lights(p, n, np.full(k, h), np.zeros(k, np.int64), np.full(k, 1.3), hard, far,
                                    meshes, mesh_group, ray_scene)

    return probe


def _tangent_points(angle_deg: float, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """A shading point on the equator angle_deg past the terminator (negative: on the lit side), and the
    tangent-disk points offset away from it up and down the meridian, each with the shading point's normal."""
    a = math.radians(angle_deg)
    n = np.array([-math.sin(a), -math.cos(a), 0.0])
    x = RADIUS * n
    up = np.array([0.0, 0.0, 1.0])
    p = np.stack([x + offset * up, x - offset * up])
    return p, np.broadcast_to(n, p.shape).copy()


@pytest.mark.parametrize("angle_deg", [15.0, 17.0])
def test_probe_past_the_terminator_is_shadowed_by_the_lit_side(sphere_probe, angle_deg):
    # h 0.7 cm: the chord of the study's 1/12 cloud; the lit side lies 2 R sin^2(angle) < h along the normal
    p, n = _tangent_points(angle_deg, 0.7)
    e, valid = sphere_probe(p, n, 0.7)
    assert valid.all()
    np.testing.assert_array_equal(e, 0.0)


@pytest.mark.parametrize("angle_deg", [-25.0, -40.0, -80.0])
def test_probe_on_the_lit_side_reads_the_surface_under_the_point(sphere_probe, angle_deg):
    p, n = _tangent_points(angle_deg, 0.7)
    e, valid = sphere_probe(p, n, 0.7)
    assert valid.all()
    # unshadowed closed form at the surface under the point: E grows with the cosine to the light (+x)
    assert (e > 0.0).all()
    cos_i = math.sin(math.radians(-angle_deg))
    assert e[0, 0] == pytest.approx(e[1, 0], rel=1e-3)
    assert e[0, 0] <= cos_i + 1e-6
