"""The shadow terminator: a coarse, smooth-shaded sphere lit as the fine sphere it stands for.

The bake samples a coarse UV sphere (8 × 16 facets, per-corner normals along the radius) and lights its
points with shadow rays from the corners' tangent planes (pointsss.lighting.terminator, Hanika 2021).
The reference is the fine sphere (96 × 192 facets) lit at the same normals through its own Embree scene.
"""

from __future__ import annotations

import numpy as np
import pytest

from pointsss.bake.sampling import sample_surface
from pointsss.errors import InputError
from pointsss.lighting import Light, LightRig, RayScene
from pointsss.lighting.terminator import mesh_shadow_origins, tangent_plane_origins
from scenes import sphere_mesh

ETA = 1.4
SUN = np.array([1.0, 0.3, 0.2]) / np.linalg.norm([1.0, 0.3, 0.2])  # towards the light, off the mesh's axes
#: The band left out of the relative check: n·L ≤ 0.02, the last 1.1° before the terminator, where E falls
#: under 2 % of its peak towards 0, so that a relative error of any size there is a few thousandths of the
#: lit level. The unlit side (n·L ≤ 0) is checked apart: both give exactly 0 there.
BAND = 0.02


def light_towards(kind: str, direction: np.ndarray) -> Light:
    w = direction / np.linalg.norm(direction)
    a = np.array([0.0, 0.0, 1.0]) if abs(w[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(a, w)
    u /= np.linalg.norm(u)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = u, np.cross(w, u), w  # local +Z (towards the light) along w
    return Light(kind, 1.0, m, angle_deg=0.0)


@pytest.fixture(scope="module")
def spheres():
    coarse, fine = sphere_mesh(8, 16, path="/coarse"), sphere_mesh(96, 192, path="/fine")
    s = sample_surface(coarse, 0.02, seed=1)
    n = s.normals.astype(np.float64)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return {"coarse": coarse, "fine": fine, "samples": s, "unit_normals": n,
            "origins": mesh_shadow_origins([coarse], s.mesh_index, s.triangle, s.positions, s.barycentric),
            "coarse_rays": RayScene([coarse]), "fine_rays": RayScene([fine])}


def irradiance(spheres, kind: str, *, corrected: bool) -> tuple[np.ndarray, np.ndarray]:
    """E of the coarse sphere's samples (with or without the moved origins) and of the fine sphere at the
    same normals."""
    rig = LightRig([light_towards(kind, SUN)])
    s, n = spheres["samples"], spheres["unit_normals"]
    kw = {"shadow_origins": spheres["origins"]} if corrected else {}
    coarse = rig.irradiance(s.positions, s.normals, ETA, spheres["coarse_rays"], **kw)[:, 0].astype(np.float64)
    fine = rig.irradiance(n, n, ETA, spheres["fine_rays"])[:, 0].astype(np.float64)
    # the fine sphere is the closed form: nothing of it shadows a point of the unit sphere on its lit side
    unshadowed = rig.irradiance(n, n, ETA, None)[:, 0].astype(np.float64)
    np.testing.assert_allclose(fine, unshadowed, rtol=1e-6, atol=0)
    return coarse, fine


def test_coarse_sphere_matches_the_fine_one_under_a_sun(spheres):
    coarse, fine = irradiance(spheres, "distant", corrected=True)
    c = spheres["unit_normals"] @ SUN
    lit = c > BAND
    assert lit.sum() > 8000
    rel = np.abs(coarse[lit] / fine[lit] - 1.0)
    assert rel.max() < 0.02, rel.max()
    assert (coarse[c <= 0] == 0).all() and (fine[c <= 0] == 0).all()
    # in the band too, the gap is small against the lit level
    band = (c > 0) & (c <= BAND)
    assert np.abs(coarse[band] - fine[band]).max() < 0.02 * fine.max()


def test_without_the_offset_the_edges_show_a_dark_band(spheres):
    """The same check fails with shadow rays from the facets: the test sees the terminator."""
    coarse, fine = irradiance(spheres, "distant", corrected=False)
    c = spheres["unit_normals"] @ SUN
    lit = c > BAND
    dark = coarse[lit] < 0.98 * fine[lit]
    assert dark.mean() > 0.03  # the band along the facets' edges near the terminator
    assert (coarse[lit][dark] == 0).mean() > 0.5  # wholly in shadow: the next facet hides the sun
    assert c[lit][dark].max() < 0.4  # and only near the terminator


def residual_spread_per_facet(residual: np.ndarray, triangle: np.ndarray) -> np.ndarray:
    """Max − min of the residual within each facet holding at least four samples."""
    order = np.argsort(triangle, kind="stable")
    tri, res = triangle[order], residual[order]
    starts = np.flatnonzero(np.r_[True, tri[1:] != tri[:-1]])
    counts = np.diff(np.r_[starts, tri.size])
    hi = np.maximum.reduceat(res, starts)
    lo = np.minimum.reduceat(res, starts)
    return (hi - lo)[counts >= 4]


def test_no_facet_pattern_under_a_dome(spheres):
    """A uniform dome over a convex sphere lights every point alike: any variation is the facets'."""
    coarse, fine = irradiance(spheres, "dome", corrected=True)
    residual = coarse / fine - 1.0
    spread = residual_spread_per_facet(residual, spheres["samples"].triangle)
    assert spread.size > 100
    assert np.abs(residual).max() < 0.002, np.abs(residual).max()
    assert spread.max() < 0.002
    # the facets' shadows on themselves without the offset: near each facet's edges rays at low elevation
    # hit the neighbouring facets, a pattern that repeats facet by facet
    raw, _ = irradiance(spheres, "dome", corrected=False)
    raw_spread = residual_spread_per_facet(raw / fine - 1.0, spheres["samples"].triangle)
    assert np.median(raw_spread) > 0.01
    # and it follows the facet structure: darker where the smooth normal leans furthest from its facet's
    # (towards the facet's edges and corners; measured correlation −0.22)
    s = spheres["samples"]
    corners = spheres["coarse"].points[spheres["coarse"].triangles[s.triangle]]
    facet = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    facet /= np.linalg.norm(facet, axis=1, keepdims=True)
    lean = np.arccos(np.clip(np.einsum("ij,ij->i", facet, spheres["unit_normals"]), -1.0, 1.0))
    assert np.corrcoef(lean, raw / fine - 1.0)[0, 1] < -0.15


def test_tangent_plane_origins_lift_points_towards_the_smooth_surface(spheres):
    s, o = spheres["samples"], spheres["origins"]
    r_flat = np.linalg.norm(s.positions, axis=1)
    r_moved = np.linalg.norm(o, axis=1)
    assert (r_moved >= r_flat - 1e-12).all()  # only ever outwards on a convex mesh
    assert np.mean(1.0 - r_moved) < 0.5 * np.mean(1.0 - r_flat)  # most of the way to the sphere
    # corners stay where they are, and flat-shaded triangles are left alone
    tri = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    up = np.tile([0.0, 0, 1], (3, 1))
    p = np.array([[0.2, 0.3, 0.0], [0.0, 0.0, 0.0]])
    b = np.array([[0.5, 0.2, 0.3], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(tangent_plane_origins(p, np.stack([tri, tri]), np.stack([up, up]), b), p)
    tilted = np.array([[-1.0, -1.0, 2.0], [1.0, -0.2, 2.0], [-0.2, 1.0, 2.0]])
    tilted /= np.linalg.norm(tilted, axis=1, keepdims=True)
    moved = tangent_plane_origins(p, np.stack([tri, tri]), np.stack([tilted, tilted]), b)
    assert moved[0, 2] > 0 and np.allclose(moved[1], p[1])
    # concave (normals leaning inwards): the point lies above every corner's plane and stays
    np.testing.assert_allclose(tangent_plane_origins(p[:1], tri[None], (tilted * [-1, -1, 1])[None], b[:1]), p[:1])


def test_bad_shapes_are_input_errors():
    with pytest.raises(InputError, match="barycentrics"):
        tangent_plane_origins(np.zeros((2, 3)), np.zeros((2, 3, 3)), np.zeros((2, 3, 3)), np.zeros((2, 2)))
    rig = LightRig([light_towards("distant", SUN)])
    with pytest.raises(InputError, match="shadow_origins"):
        rig.irradiance(np.zeros((2, 3)), np.tile(SUN, (2, 1)), ETA, None, shadow_origins=np.zeros((3, 3)))
    with pytest.raises(InputError, match="shadow_origins"):
        rig.irradiance(np.zeros((1, 3)), SUN[None], ETA, None, shadow_origins=np.full((1, 3), np.nan))
