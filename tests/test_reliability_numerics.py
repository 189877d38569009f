"""Numerical robustness across the pipeline: profiles × extreme parameters on
the analytic plane (core), the whole bake → tile pipeline at 1e-3 to 1e5
scene units from the origin, and degenerate meshes. Output is finite and
non-negative everywhere, and the disk-corrected exitance of a uniformly lit
plane stays under the closed-form infinite-plane bound E · ∫Rd.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from pointsss import Burley, Dipole, Integrator, PointCloud, brute_force_exitance
from pointsss.errors import PointsssError

from scenes import add_camera, add_distant_light, add_mesh, add_plane, add_sss_material, make_stage

MFPS = (1e-4, 1e-2, 1e-1, 1.0, 1e3)
ALBEDOS = (0.001, 0.5, 0.999)
ETAS = (1.0, 1.5, 2.0)
SPACING = 0.05
CAMERA = "/World/Camera"
# Measured on this jittered plane (spacing 0.05, 300 interior queries) with the
# current core: the disk method's mean over the queries reaches 1.0003 × the
# bound and its pointwise max 1.017 × (Dipole, mfp 0.01, albedo 0.001, η 2;
# Burley: 1.0001 × and 1.007 ×), where the exact plain sum over the same
# samples (brute force) reaches 1.063 × (mean) and 3.0 × (pointwise) at mfp
# 1e-4: the plain sum's excess is the sampling of the area by discrete points.
# (Before the core's unbiased global term, the disk method reached 1.040 × and
# 1.196 × here.) The bound is asserted for the disk-corrected method (the
# default); the plain method is held to the exact plain sum instead.
MEAN_TOL = 1.01
POINT_TOL = 1.05
LOWER_MEAN_TOL = 1.03  # the plane's finite extent costs red up to 2 % (see the pipeline test)
LOWER_POINT_TOL = 1.08


def _plane_cloud(offset: float, rng: np.random.Generator):
    n = int(round(2.0 / SPACING))
    ij = np.stack(np.meshgrid(np.arange(n), np.arange(n)), -1).reshape(-1, 2)
    xy = (ij + 0.5 + rng.uniform(-0.3, 0.3, ij.shape)) * SPACING - 1.0
    pos = np.zeros((len(xy), 3))
    pos[:, :2] = xy
    pos += offset
    m = len(pos)
    cloud = PointCloud(pos, np.tile(np.float32([0, 0, 1]), (m, 1)), np.full(m, SPACING**2, np.float32),
                       np.ones((m, 3), np.float32))
    q = np.zeros((300, 3))
    q[:, :2] = rng.uniform(-0.3, 0.3, (300, 2))
    q += offset
    return cloud, q, np.tile(np.float32([0, 0, 1]), (300, 1)), np.ones((300, 3), np.float32)


@pytest.fixture(scope="module")
def plane():
    return _plane_cloud(0.0, np.random.default_rng(11))


@pytest.mark.parametrize("kind", ["dipole", "burley"])
def test_profile_sweep_finite_non_negative_and_under_the_plane_bound(plane, kind):
    cloud, q, qn, qe = plane
    cases = 0
    worst = {"mean": 0.0, "point": 0.0}
    for mfp, albedo, eta in itertools.product(MFPS, ALBEDOS, ETAS):
        prof = Dipole.from_albedo_mfp(albedo, mfp, eta) if kind == "dipole" else Burley(albedo, mfp, eta=eta)
        bound = np.asarray(prof.total_reflectance())  # E = 1: the infinite plane's exitance
        assert np.all(np.isfinite(bound)) and np.all(bound > 0) and np.all(bound < 1)
        for disk in (True, False):
            terms = Integrator(cloud, prof, disk=disk).exitance_terms(q, qn, qe)
            m = np.asarray(terms["exitance"])
            where = f"{kind} mfp={mfp} albedo={albedo} eta={eta} disk={disk}"
            assert np.all(np.isfinite(m)), where
            assert np.all(m >= 0), where
            for name in ("local", "global"):
                assert np.all(np.isfinite(terms[name])) and np.all(np.asarray(terms[name]) >= 0), (where, name)
            if disk:
                assert np.all(m.mean(axis=0) <= MEAN_TOL * bound), (where, m.mean(axis=0) / bound)
                assert np.all(m <= POINT_TOL * bound), (where, (m / bound).max())
                worst["mean"] = max(worst["mean"], float((m.mean(axis=0) / bound).max()))
                worst["point"] = max(worst["point"], float((m / bound).max()))
            else:
                # the plain sum over-counts a sample spacing much wider than the
                # mean free path (the case the disk correction is for): it is held
                # to the exact plain sum, so the tree adds no energy of its own
                exact = np.asarray(brute_force_exitance(cloud, prof, q)).mean(axis=0)
                assert np.all(m.mean(axis=0) <= 1.02 * exact + 1e-12), (where, m.mean(axis=0) / exact)
            cases += 1
    assert cases == len(MFPS) * len(ALBEDOS) * len(ETAS) * 2
    print(f"\n{kind}: {cases} cases, disk method worst mean/bound {worst['mean']:.4f}, "
          f"worst pointwise/bound {worst['point']:.4f}")


@pytest.mark.parametrize("offset", [1e-3, 1e3, 1e5])
def test_plane_far_from_the_origin_gives_the_same_exitance(offset):
    """The same jittered plane at the origin and `offset` away (x, y and z):
    the core works in a local frame, so the answers agree."""
    prof = Dipole.from_albedo_mfp((0.8, 0.5, 0.3), (0.1, 0.05, 0.02), 1.3)
    near = _plane_cloud(0.0, np.random.default_rng(3))
    far = _plane_cloud(offset, np.random.default_rng(3))
    m0 = Integrator(near[0], prof).exitance(*near[1:])
    m1 = Integrator(far[0], prof).exitance(*far[1:])
    assert np.all(np.isfinite(m1)) and np.all(m1 >= 0)
    rel = np.abs(m1 / m0 - 1)
    # positions at 1e5 carry float64 → the tree's float32 local frame: 1e-3 relative is ample
    assert rel.max() < 1e-3, rel.max()
    print(f"\ncore plane at offset {offset:g}: max relative change {rel.max():.2e}")


# --------------------------------------------------------------------------- whole pipeline

def _pipeline(tmp_path, offset: float, mesh=None, *, strict: bool = False):
    import pointsss
    from pointsss.evaluate import evaluate_tile
    from pointsss.evaluate.exr import read_exr

    stage_path = tmp_path / f"shot_{offset:g}.usda"
    stage = make_stage(stage_path)
    mat = add_sss_material(stage, "/World/Looks/SSS", "standard_surface", radius=(0.4, 0.2, 0.1))
    t = (offset, offset, offset)
    if mesh is None:
        add_plane(stage, "/World/Plane", 10.0, 1, material=mat, translate=t)
    else:
        add_mesh(stage, "/World/Broken", *mesh, material=mat, translate=t)
    add_distant_light(stage, "/World/Sun", direction=(0.0, 0.0, -1.0), intensity=2.0)
    add_camera(stage, CAMERA, position=(offset, offset, offset + 10.0), clipping_range=(0.1, 1000.0))
    stage.GetRootLayer().Save()
    cloud = tmp_path / f"cloud_{offset:g}"
    baked = pointsss.bake(str(stage_path), 1, cloud, spacing=0.05, seed=2, camera=CAMERA,
                          strict_geometry=strict)
    tile = tmp_path / f"tile_{offset:g}.exr"
    evaluate_tile(str(stage_path), 1, cloud, 0, (1, 1), tile, camera=CAMERA, resolution=(24, 16),
                  time_metadata=False)
    return baked, read_exr(tile)


def _rgb(img, prefix=""):
    return np.stack([img.channels[f"{prefix}{c}"] for c in "RGB"], -1)


@pytest.fixture(scope="module")
def near_render(tmp_path_factory):
    return _pipeline(tmp_path_factory.mktemp("near"), 1e-3)


@pytest.mark.parametrize("offset", [1.0, 1e3, 1e5])
def test_pipeline_far_from_the_origin_finite_bounded_and_unchanged(tmp_path, near_render, offset):
    from pointsss import profile_from_dict
    from pointsss.lighting import fresnel_transmittance

    baked0, img0 = near_render
    baked, img = _pipeline(tmp_path, offset)
    rgb, e = _rgb(img), _rgb(img, "sss_irradiance.")
    assert np.all(np.isfinite(rgb)) and np.all(rgb >= 0)
    assert np.all(e > 0)
    prof = profile_from_dict(baked.manifest["groups"][0]["profile"])
    # L ≤ F_t(η, ω_o)/π · ∫Rd · E(x): the camera looks nearly straight down
    bound = fresnel_transmittance(prof.eta, 1.0) / np.pi * np.asarray(prof.total_reflectance()) * e
    assert np.all(rgb <= POINT_TOL * bound), (rgb / bound).max()
    assert np.all(rgb.reshape(-1, 3).mean(0) <= MEAN_TOL * bound.reshape(-1, 3).mean(0))
    # and from below: the view (3.6 x 2.4 units) lies inside the 10-unit plane and F_t(eta, w_o) within
    # 10 degrees of the normal is F_t(eta, 1) to 0.1 %, so L is the bound up to the cloud's sampling and
    # what red's long profile (mfp 0.4) loses past the plane's edge 3.2 units away (measured: mean
    # 0.980 / 0.999 / 0.999 of the bound, lowest pixel 0.942 / 0.997 / 0.996 in R / G / B)
    assert np.all(rgb >= bound / LOWER_POINT_TOL), (rgb / bound).min()
    assert np.all(rgb.reshape(-1, 3).mean(0) >= bound.reshape(-1, 3).mean(0) / LOWER_MEAN_TOL)
    # the same shot moved away from the origin renders the same image
    assert baked.manifest["counts"]["points"] == baked0.manifest["counts"]["points"]
    rel = np.abs(rgb / _rgb(img0) - 1)
    assert rel.max() < 1e-2, rel.max()
    assert np.sqrt(np.mean(rel**2)) < 2e-3
    print(f"\npipeline at offset {offset:g}: max L/bound {(rgb / bound).max():.4f}, "
          f"max relative change against the origin {rel.max():.2e}")


def _broken_mesh():
    """A 2x2-unit quad grid with, added: a zero-area (collinear) triangle, a
    triangle with a repeated vertex, duplicate vertices (same position, new
    index), a non-manifold fin (a third face on an interior edge) and a face
    wound the other way (flipped normal)."""
    pts = [[-1, -1, 0], [0, -1, 0], [1, -1, 0], [-1, 0, 0], [0, 0, 0], [1, 0, 0], [-1, 1, 0], [0, 1, 0], [1, 1, 0]]
    counts, idx = [], []
    for a in (0, 1, 3):  # three quads
        counts.append(4)
        idx += [a, a + 1, a + 4, a + 3]
    pts += [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]  # duplicate vertices 9..12 of the fourth quad
    counts.append(4)
    idx += [9, 10, 11, 12]
    counts += [3, 3]
    idx += [0, 1, 2]  # collinear: zero area
    idx += [4, 4, 5]  # repeated vertex: zero area
    pts += [[0, 0, 0.5]]  # 13: fin on the interior edge 1-4 (non-manifold: a third face there)
    counts.append(3)
    idx += [1, 4, 13]
    pts += [[-1, -1, 0.01], [1, -1, 0.01], [-1, 1, 0.01]]  # 14..16: a face wound clockwise (normal -z)
    counts.append(3)
    idx += [14, 16, 15]
    return np.asarray(pts, float) * 3.0, counts, idx


def test_degenerate_mesh_bakes_with_warnings_and_renders_finite_non_negative(tmp_path):
    baked, img = _pipeline(tmp_path, 0.0, _broken_mesh())
    assert baked.manifest["counts"]["points"] > 0
    assert any("degenerate" in w for w in baked.warnings), baked.warnings
    for name, plane in img.channels.items():
        assert np.all(np.isfinite(plane)), name
        if not name.startswith("sss_nodes"):
            assert np.all(plane >= 0), name


def test_degenerate_mesh_with_strict_geometry_is_a_clear_error(tmp_path):
    with pytest.raises(PointsssError) as info:
        _pipeline(tmp_path, 0.0, _broken_mesh(), strict=True)
    assert "degenerate" in str(info.value) and "/World/Broken" in str(info.value)
