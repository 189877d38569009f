"""The step model of the shadow-edge correction (pointsss/evaluate/edge.py, edge_method "step").

Its closed form against a numerical quadrature of a half-plane step under the
disk, its result against eq. (1) across a straight edge, that it vanishes
where the light has no step, that a point's correction depends on that point
alone (any tiling gives the 1x1 frame bit for bit), and how many points the
flags send to it.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import integrate

import pointsss
from pointsss import Integrator, PointCloud
from pointsss.integrator import DEFAULT_CANDIDATES
from pointsss.evaluate.tile import _without_curvature
from pointsss.evaluate.edge import (DEFAULT_EDGE_METHOD, _wbar, cloud_offset_correction, edge_flags, half_plane_weight,
                                    step_edge_correction, step_lights, step_tables)
from pointsss.lighting.lights import Light, LightRig
from scenes import make_sphere_stage
from test_core_integrator import BLUE, SKIN1, jittered_plane, shadow_edge_reference, ups
from test_edge_tiling import occluded_sphere, shadow_edge  # noqa: F401 - the fixtures
from test_edge_tiling import _assert_same_pixels, _frame


def _lit_left(p: np.ndarray, n: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
    return np.where(p[:, :1] < 0, 1.0, 0.0) * np.ones(3)


def _quadrature_beyond(alpha: float, d: float, c: int) -> float:
    """∫ w̄(r/α) Rd_c(r) dA over the part of the disk beyond the line at signed distance d, by quadrature."""
    def ring(r: float) -> float:
        return float(_wbar(np.array([r / alpha]), "smoothstep")[0] * SKIN1.rd([r])[0, c]
                     * 2.0 * np.arccos(min(1.0, abs(d) / r)) * r)

    far, _ = integrate.quad(ring, abs(d), alpha, limit=400)
    return float(SKIN1.local_term([alpha])[0, c]) - far if d < 0 else far


@pytest.mark.parametrize("alpha_mfp", [0.7, 3.0, 12.0])
def test_the_half_plane_weight_matches_a_quadrature_of_the_step_under_the_disk(alpha_mfp: float) -> None:
    alpha = alpha_mfp / SKIN1.sigma_tr[BLUE]
    ds = np.array([-0.95, -0.4, -0.05, 0.0, 0.02, 0.1, 0.3, 0.6, 0.9]) * alpha
    got = half_plane_weight(SKIN1, np.full(ds.size, alpha), ds)
    total = SKIN1.local_term([alpha])[0]
    for i, d in enumerate(ds):
        want = np.array([_quadrature_beyond(alpha, float(d), c) for c in range(3)])
        np.testing.assert_allclose(got[i], want, rtol=0, atol=5e-4 * total.max())
    # the line through x halves the disk; beyond its rim nothing is left
    np.testing.assert_allclose(half_plane_weight(SKIN1, [alpha], [0.0])[0], 0.5 * total, rtol=1e-3)
    np.testing.assert_allclose(half_plane_weight(SKIN1, [alpha], [alpha])[0], 0.0, atol=1e-9)


def test_the_step_model_places_a_straight_edge_as_the_quadrature_does() -> None:
    mfp = 1.0 / SKIN1.sigma_tr[BLUE]
    alpha = np.full(7, 3.0 * mfp)
    xs = np.array([-2.5, -1.0, -0.3, 0.0, 0.3, 1.0, 2.5]) * mfp
    q = np.column_stack([xs, np.zeros(7), np.zeros(7)])
    corr = step_edge_correction(step_tables(SKIN1, alpha), alpha, q, ups(7), _lit_left,
                                gradient=np.tile([[-1.0, 0.0, 0.0]], (7, 1)))
    want = np.array([(-1.0 if x < 0 else 1.0) * _quadrature_beyond(alpha[0], abs(float(x)), BLUE) for x in xs])
    np.testing.assert_allclose(corr[:, BLUE], want, rtol=0, atol=3e-3 * SKIN1.local_term(alpha[:1])[0, BLUE])


@pytest.mark.parametrize("spacing_mfp", [1.0, 3.5])
def test_the_step_model_corrects_the_disk_method_across_a_straight_edge(spacing_mfp: float) -> None:
    # against the 1D quadrature of eq. (1): as good as the line model's 0.5-0.8 % of the lit level
    rng = np.random.default_rng(31)
    mfp = 1.0 / SKIN1.sigma_tr[BLUE]
    h = spacing_mfp * mfp
    half = SKIN1.radius()[BLUE] + 3 * h
    xs = np.linspace(-3 * mfp, 3 * mfp, 61)
    ref = shadow_edge_reference(SKIN1, BLUE, xs)
    peak = SKIN1.total_reflectance()[BLUE]
    off, fixed = [], []
    for _trial in range(3):
        p = jittered_plane(h, half, rng)
        cloud = PointCloud(p, ups(len(p)), np.full(len(p), h * h), _lit_left(p, None))
        q = np.column_stack([xs, rng.uniform(-half / 2, half / 2, xs.size), np.zeros(xs.size)])
        # as the evaluator does where it corrects edges: no channel's disk below disk_scale
        terms = Integrator(cloud, SKIN1, candidates=DEFAULT_CANDIDATES - 1).exitance_terms(q, ups(xs.size),
                                                                                       _lit_left(q, None))
        f = edge_flags(SKIN1, terms["alpha"], terms["residual_mean"], terms["exitance"])
        # as the evaluator does: where it corrects from the light, the local term is eq. (2)'s constant-E one
        _without_curvature(terms, {0: SKIN1}, _lit_left(q, None), np.zeros(xs.size, np.int32), np.flatnonzero(f),
                           "smoothstep")
        corr = step_edge_correction(step_tables(SKIN1, terms["alpha"][f]), terms["alpha"][f], q[f], ups(int(f.sum())),
                                    _lit_left, gradient=terms["gradient"][f])
        local = terms["local"][:, BLUE].copy()
        local[f] = np.maximum(local[f] + corr[:, BLUE], 0.0)
        off.append(np.sqrt(np.mean((terms["exitance"][:, BLUE] - ref) ** 2)) / peak)
        fixed.append(np.sqrt(np.mean((terms["global"][:, BLUE] + local - ref) ** 2)) / peak)
    assert np.mean(fixed) < 0.01 and np.mean(fixed) < 0.1 * np.mean(off), (np.mean(fixed), np.mean(off))


def test_the_step_model_vanishes_where_the_light_has_no_step() -> None:
    rng = np.random.default_rng(32)
    q = np.column_stack([rng.uniform(-1, 1, (40, 2)), np.zeros(40)])
    alpha = np.full(40, 0.8)
    tables = step_tables(SKIN1, alpha)
    for light in (lambda p, n, rows: np.ones((len(p), 3)),  # uniform
                  lambda p, n, rows: np.column_stack([1.0 + p[:, 0], 2.0 + p[:, 1], 3.0 - p[:, 0]])):  # a gradient
        corr = step_edge_correction(tables, alpha, q, ups(40), light, gradient=rng.normal(size=(40, 3)))
        # a gradient's two ends are bisected alike and cancel (to rounding)
        np.testing.assert_allclose(corr, 0.0, rtol=0, atol=1e-12 * tables[:, 0].max())


def test_a_points_step_correction_does_not_depend_on_its_batch() -> None:
    rng = np.random.default_rng(33)
    q = np.column_stack([rng.uniform(-1, 1, (30, 2)), np.zeros(30)])
    alpha = rng.uniform(0.3, 1.2, 30)
    grad = rng.normal(size=(30, 3))
    full = step_edge_correction(step_tables(SKIN1, alpha), alpha, q, ups(30), _lit_left, gradient=grad)
    assert np.count_nonzero(full.any(axis=1)) > 5
    for part in (np.arange(30)[::-1], np.array([4, 17, 9]), np.array([21])):
        got = step_edge_correction(step_tables(SKIN1, alpha[part]), alpha[part], q[part], ups(len(part)), _lit_left,
                                   gradient=grad[part])
        assert got.tobytes() == full[part].tobytes()


def test_only_lights_with_a_hard_shadow_can_step() -> None:
    rig = LightRig([Light("distant", 1.0, prim_path="/Sun"), Light("distant", 1.0, angle_deg=5.0, prim_path="/Wide"),
                    Light("sphere", 1.0, radius=0.0, prim_path="/Point"), Light("dome", 1.0, prim_path="/Dome"),
                    Light("rect", 1.0, prim_path="/Rect")])
    assert [light.prim_path for light in step_lights(rig).lights] == ["/Sun", "/Point"]
    assert step_lights(rig).seed_quantum == rig.seed_quantum


@pytest.mark.parametrize("scene", ["shadow_edge", "occluded_sphere"])
def test_any_tiling_gives_the_one_tile_frame_with_the_step_model(scene, request, tmp_path) -> None:
    stage, cloud = request.getfixturevalue(scene)
    full, corrected = _frame(stage, cloud, (1, 1), tmp_path, (48, 36), "step")
    assert corrected > 0
    for tiles in ((2, 2), (3, 2)):
        frame, n = _frame(stage, cloud, tiles, tmp_path, (48, 36), "step")
        assert n == corrected
        _assert_same_pixels(full, frame)


def test_the_step_model_is_the_default() -> None:
    assert DEFAULT_EDGE_METHOD == "step"


def test_a_smooth_lit_sphere_flags_only_its_terminator_band(tmp_path) -> None:
    # the cosine falloff of one sun over a sphere, no occluder: the flags keep to the terminator, where the
    # light has a kink (not the whole lit side, as the old spread test did: 46 529 of 46 688 points), and
    # the step model finds no step to pay for away from it
    from pointsss.evaluate.tile import evaluate_tile

    stage = make_sphere_stage(tmp_path / "sphere.usda", radius=1.0, n_lat=48, n_lon=96,
                              light_direction=(-1.0, 0.0, -1.0), material_kwargs={"scale": 0.05})
    pointsss.bake(stage, 1, tmp_path / "cloud", spacing=0.02)
    rec = evaluate_tile(stage, 1, tmp_path / "cloud", 0, (1, 1), tmp_path / "a.exr", camera="/World/Camera",
                        resolution=(64, 64), time_metadata=False)
    c = rec["counts"]
    # (measured: 27 of 256 points; 12 before the local term's curvature correction let the lit side near the
    # terminator take larger disks)
    assert 0 < c["edge_corrected_points"] < 0.15 * c["shading_points"], c
    # each corrected point: a ray to the sun from x, and from each end of its chord and each bisection
    # point (at most 9 per end) one ray onto the surface and one to the sun; a terminator's ramp then takes
    # the line model (LINE_EDGE_SAMPLES points, two rays each) once per distinct channel radius (at most 3)
    assert c["edge_rays"] <= (1 + 2 * 2 * (1 + 9) + 3 * 14 * 2) * c["edge_corrected_points"], c


def test_a_shadow_across_a_plane_flags_the_edge_band_only() -> None:
    # a straight shadow edge: every point within half a disk of the edge is flagged, none beyond reach of it
    mfp = 1.0 / SKIN1.sigma_tr[BLUE]
    rng = np.random.default_rng(34)
    h = 1.0 * mfp
    half = SKIN1.radius()[BLUE] + 3 * h
    p = jittered_plane(h, half, rng)
    cloud = PointCloud(p, ups(len(p)), np.full(len(p), h * h), _lit_left(p, None))
    xs = np.linspace(-half / 2, half / 2, 201)
    q = np.column_stack([xs, np.zeros(xs.size), np.zeros(xs.size)])
    terms = Integrator(cloud, SKIN1, candidates=DEFAULT_CANDIDATES - 1).exitance_terms(q, ups(xs.size),
                                                                                   _lit_left(q, None))
    f = edge_flags(SKIN1, terms["alpha"], terms["residual_mean"], terms["exitance"])
    widest = terms["alpha"].max(axis=1)  # the residual is the widest chosen disk's
    near = np.abs(xs) < 0.5 * widest
    far = np.abs(xs) > 1.5 * widest
    assert f[near].all() and not f[far].any()


def test_the_cloud_offset_moves_the_local_term_by_the_disks_mean_residual_in_the_colour_of_e() -> None:
    alpha = np.array([0.5, 0.8, 0.8, 0.3])
    residual = np.array([0.0, 0.3, -0.3, 0.1])
    e_x = np.array([[1.0, 1.0, 1.0], [1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    got = cloud_offset_correction(SKIN1, alpha, residual, e_x)
    t = SKIN1.local_term(alpha)
    np.testing.assert_array_equal(got[0], 0.0)  # no residual: nothing to move
    np.testing.assert_allclose(got[1], t[1] * 0.3 * np.array([1.0, 2.0, 3.0]) / 6.0, rtol=1e-12)
    np.testing.assert_allclose(got[2], -got[1], rtol=1e-12)
    np.testing.assert_array_equal(got[3], 0.0)  # an unlit point has no colour to move


def test_the_cloud_offset_is_left_out_where_every_light_is_hard(shadow_edge, tmp_path) -> None:
    # a sun alone gives E(x) without sampling noise: the residual at an unflagged point is a step's, and the
    # pixels far from the edge are those of no correction at all, bit for bit
    from pointsss.evaluate.exr import read_exr
    from pointsss.evaluate.tile import evaluate_tile

    stage, cloud = shadow_edge
    kw = dict(camera="/World/Camera", resolution=(48, 36), time_metadata=False)
    a = evaluate_tile(stage, 1, cloud, 0, (1, 1), tmp_path / "a.exr", **kw)
    evaluate_tile(stage, 1, cloud, 0, (1, 1), tmp_path / "b.exr", edge_samples=0, **kw)
    assert a["counts"]["edge_corrected_points"] > 0
    ra, rb = read_exr(tmp_path / "a.exr").channels["R"], read_exr(tmp_path / "b.exr").channels["R"]
    changed = np.flatnonzero((ra != rb).any(axis=0))  # columns: the edge runs down the middle of the view
    assert changed.size and changed.min() > 6 and changed.max() < 41, changed


def test_a_rig_without_a_hard_light_falls_back_to_the_line_model(tmp_path) -> None:
    # a 2-degree sun and a dome are sampled (penumbrae, not steps): the line model reads their edges instead
    from pxr import Usd, UsdLux
    from scenes import add_dome_light, make_occluded_plane_stage

    from pointsss.evaluate.exr import read_exr
    from pointsss.evaluate.tile import evaluate_tile

    stage = make_occluded_plane_stage(tmp_path / "plane.usda", size=10.0, material_kwargs={"scale": 0.05})
    s = Usd.Stage.Open(stage)
    UsdLux.DistantLight(s.GetPrimAtPath("/World/Sun")).CreateAngleAttr(2.0)
    add_dome_light(s, intensity=0.2)
    s.GetRootLayer().Save()
    pointsss.bake(stage, 1, tmp_path / "cloud", spacing=0.05)
    kw = dict(camera="/World/Camera", resolution=(64, 64), time_metadata=False, edge_samples=10)
    a = evaluate_tile(stage, 1, tmp_path / "cloud", 0, (1, 1), tmp_path / "a.exr", **kw)
    b = evaluate_tile(stage, 1, tmp_path / "cloud", 0, (1, 1), tmp_path / "b.exr", edge_method="line", **kw)
    assert a["counts"]["edge_corrected_points"] == b["counts"]["edge_corrected_points"] > 0
    assert a["counts"]["edge_rays"] == b["counts"]["edge_rays"]
    _assert_same_pixels(tmp_path / "a.exr", tmp_path / "b.exr")
    assert read_exr(tmp_path / "a.exr").channels["A"].any()


def test_the_step_model_far_from_the_origin_corrects_as_at_it(tmp_path) -> None:
    # the light-side rays are long (beyond the scene): the same shot moved 10^4 units away corrects the same
    # points to the same pixels, within the float32 rounding of the rays
    from pxr import Gf, Usd, UsdGeom

    from pointsss.evaluate.exr import read_exr
    from pointsss.evaluate.tile import evaluate_tile
    from test_edge_tiling import _occluded_sphere

    out = {}
    for name, offset in (("near", 0.0), ("far", 1e4)):
        stage = _occluded_sphere(tmp_path / f"{name}.usda")
        s = Usd.Stage.Open(stage)
        UsdGeom.Xformable(s.GetPrimAtPath("/World")).AddTranslateOp().Set(Gf.Vec3d(offset, -offset, 0.5 * offset))
        s.GetRootLayer().Save()
        pointsss.bake(stage, 1, tmp_path / f"{name}_cloud", spacing=0.02)
        rec = evaluate_tile(stage, 1, tmp_path / f"{name}_cloud", 0, (1, 1), tmp_path / f"{name}.exr",
                            camera="/World/Camera", resolution=(48, 36), time_metadata=False)
        out[name] = (rec["counts"], read_exr(tmp_path / f"{name}.exr").channels)
    (cn, near), (cf, far) = out["near"], out["far"]
    assert cn["edge_corrected_points"] > 0
    assert abs(cf["edge_corrected_points"] - cn["edge_corrected_points"]) <= 0.05 * cn["edge_corrected_points"]
    lit = near["A"] > 0
    for c in "RGB":
        a, b = near[c][lit].astype(np.float64), far[c][lit].astype(np.float64)
        assert np.mean(np.abs(a - b)) <= 0.01 * np.mean(a), c


def test_a_terminator_is_a_ramp_and_gets_the_line_model_of_the_hard_lights(tmp_path) -> None:
    # a lit sphere under one sun and no occluder: the flagged points straddle the terminator, whose cosine
    # falloff is no step; there the step model hands over to the line model, as if that were asked for
    from pointsss.evaluate.exr import read_exr
    from pointsss.evaluate.tile import evaluate_tile

    stage = make_sphere_stage(tmp_path / "sphere.usda", radius=1.0, n_lat=48, n_lon=96,
                              light_direction=(-1.0, 0.0, -1.0), material_kwargs={"scale": 0.05})
    pointsss.bake(stage, 1, tmp_path / "cloud", spacing=0.02)
    kw = dict(camera="/World/Camera", resolution=(64, 64), time_metadata=False)
    a = evaluate_tile(stage, 1, tmp_path / "cloud", 0, (1, 1), tmp_path / "a.exr", **kw)
    b = evaluate_tile(stage, 1, tmp_path / "cloud", 0, (1, 1), tmp_path / "b.exr", edge_method="line",
                      edge_samples=14, **kw)
    # the line model counts every flagged point; the step model only those whose chord reaches light
    # unlike theirs: a flagged point on the dark side whose chord ends in the sphere's own shadow keeps
    # its disk (measured: 16 of 27)
    assert 0 < a["counts"]["edge_corrected_points"] <= b["counts"]["edge_corrected_points"]
    for c in "RGB":
        got, want = read_exr(tmp_path / "a.exr").channels[c], read_exr(tmp_path / "b.exr").channels[c]
        # a point at the edge of the terminator band may see a step in its (per-channel) disk where the line
        # model of the same point sees a ramp (measured: 1 pixel of 4096, on the dark side, 2.3e-3 of the peak);
        # a flagged point whose chord finds no step keeps its disk and the core's curvature correction, which
        # the line model replaces with the light's own (measured: 25 pixels of 4096, at most 8.3e-4 of the peak)
        same = np.isclose(got, want, rtol=1e-5, atol=0)
        assert same.mean() > 0.99, (c, int((~same).sum()))
        np.testing.assert_allclose(got, want, rtol=0, atol=5e-3 * float(want.max()))
