"""The local term's shadow-edge correction (pointsss/evaluate/edge.py).

Against a 1D quadrature of eq. (1) across a straight shadow edge: the
corrected disk method must beat both the uncorrected one and the plain
method at the same density, and leave uniformly lit points untouched.
"""

from __future__ import annotations

import numpy as np
import pytest

from pointsss import Integrator, PointCloud
from pointsss.integrator import DEFAULT_CANDIDATES
from pointsss.evaluate.tile import _without_curvature
from pointsss.evaluate.edge import (DEFAULT_EDGE_METHOD, DEFAULT_EDGE_SAMPLES, DEFAULT_EDGE_THRESHOLD, edge_flags,
                                     line_edge_correction, local_edge_correction)
from test_core_integrator import BLUE, SKIN1, jittered_plane, shadow_edge_reference, ups

# the evaluator corrects the local term at lighting edges, so it never lets a disk shrink below
# disk_scale (pointsss.evaluate.tile): these cases do as it does
EDGE_CANDIDATES = DEFAULT_CANDIDATES - 1


def _step(p: np.ndarray, n: np.ndarray) -> np.ndarray:
    return np.where(p[:, :1] < 0, 1.0, 0.0) * np.ones(3)


@pytest.mark.parametrize("spacing_mfp", [1.0, 3.5])
def test_edge_correction_beats_plain_and_uncorrected_disk(spacing_mfp: float) -> None:
    rng = np.random.default_rng(11)
    mfp = 1.0 / SKIN1.sigma_tr[BLUE]
    h = spacing_mfp * mfp
    half = SKIN1.radius()[BLUE] + 3 * h
    p = jittered_plane(h, half, rng)
    cloud = PointCloud(p, ups(len(p)), np.full(len(p), h * h), _step(p, None))
    xs = np.linspace(-3 * mfp, 3 * mfp, 61)
    errs: dict[str, list[float]] = {"plain": [], "disk": [], "corrected": []}
    ref = shadow_edge_reference(SKIN1, BLUE, xs)
    peak = SKIN1.total_reflectance()[BLUE]
    for trial in range(4):  # several rows across the edge, so no row's luck decides
        q = np.column_stack([xs, rng.uniform(-half / 2, half / 2, xs.size), np.zeros(xs.size)])
        ex = _step(q, None)
        plain = Integrator(cloud, SKIN1, disk=False).exitance(q, ups(xs.size), ex)[:, BLUE]
        terms = Integrator(cloud, SKIN1, candidates=EDGE_CANDIDATES).exitance_terms(q, ups(xs.size), ex)
        flagged = edge_flags(SKIN1, terms["alpha"], terms["residual_mean"], terms["exitance"], DEFAULT_EDGE_THRESHOLD)
        # as the evaluator does: where it corrects from the light, the local term is eq. (2)'s constant-E one
        _without_curvature(terms, {0: SKIN1}, ex, np.zeros(xs.size, np.int32), np.flatnonzero(flagged), "smoothstep")
        assert flagged[np.abs(xs) < 0.5 * mfp].all()  # the points at the edge are flagged
        corr = np.zeros((xs.size, 3))
        corr[flagged] = local_edge_correction(SKIN1, terms["alpha"][flagged], q[flagged], ups(int(flagged.sum())),
                                              ex[flagged], _step, samples=256)
        fixed = terms["global"][:, BLUE] + np.maximum(terms["local"][:, BLUE] + corr[:, BLUE], 0.0)
        for key, got in (("plain", plain), ("disk", terms["exitance"][:, BLUE]), ("corrected", fixed)):
            errs[key].append(float(np.sqrt(np.mean((got - ref) ** 2)) / peak))
    mean = {k: float(np.mean(v)) for k, v in errs.items()}
    assert mean["corrected"] < 0.5 * mean["disk"], mean
    assert mean["corrected"] < mean["plain"], mean


def test_edge_correction_is_zero_under_uniform_light() -> None:
    rng = np.random.default_rng(12)
    q = np.column_stack([rng.uniform(-1, 1, (50, 2)), np.zeros(50)])
    alpha = np.full(50, 0.8)
    corr = local_edge_correction(SKIN1, alpha, q, ups(50), np.ones((50, 3)),
                                 lambda p, n: np.ones((len(p), 3)), samples=24)
    np.testing.assert_array_equal(corr, 0.0)


def test_edge_correction_on_the_edge_removes_half_the_local_term() -> None:
    # a shading point on a straight edge (dark for x > 0) sees half its disk dark:
    # the corrected local term is half the constant-E one (normalisation check)
    alpha = np.array([3.0 / SKIN1.sigma_tr[BLUE]])
    q = np.zeros((1, 3))
    corr = local_edge_correction(SKIN1, alpha, q, ups(1), np.ones((1, 3)), _step_at_zero_lit_left, samples=3 * 2048)
    half = 0.5 * SKIN1.local_term(alpha)[0]
    np.testing.assert_allclose(corr[0], -half, rtol=0.03)


def _step_at_zero_lit_left(p: np.ndarray, n: np.ndarray) -> np.ndarray:
    return np.where(p[:, :1] <= 0, 1.0, 0.0) * np.ones(3)


def test_edge_correction_adds_no_pattern_on_a_faceted_sphere(tmp_path) -> None:
    # Under smooth light on a coarse UV sphere the correction must stay small:
    # tangent-disk samples are moved onto the surface before they are lit, so
    # none starts under a facet and shadows itself (which drew the mesh's grid).
    import OpenImageIO as oiio

    import pointsss
    from scenes import make_sphere_stage

    stage = make_sphere_stage(tmp_path / "sphere.usda", radius=1.0, n_lat=12, n_lon=24,
                              light_direction=(-1.0, 0.0, -1.0))
    cloud = tmp_path / "cloud"
    pointsss.bake(stage, 1, cloud, spacing=0.03)
    layers = {}
    for samples in (0, 64):
        out = tmp_path / f"tile{samples}.exr"
        pointsss.evaluate_tile(stage, 1, cloud, 0, (1, 1), out, camera="/World/Camera", resolution=(64, 64),
                               edge_samples=samples, time_metadata=False)
        buf = oiio.ImageBuf(str(out))
        names = list(buf.spec().channelnames)
        px = buf.get_pixels(oiio.FLOAT)
        layers[samples] = (px[..., names.index("sss_local.R")], px[..., names.index("sss_irradiance.R")])
    local0, e = layers[0]
    local64, _ = layers[64]
    lit = e > 0.5 * e.max()  # the lit cap, away from the terminator
    assert lit.sum() > 50
    rel = np.abs(local64[lit] / local0[lit] - 1.0)
    assert np.percentile(rel, 99) < 0.03, np.percentile(rel, [50, 99, 100])


def _plane_terms(light, spacing_mfp: float = 1.0, n: int = 200, seed: int = 13):
    rng = np.random.default_rng(seed)
    mfp = 1.0 / SKIN1.sigma_tr[BLUE]
    h = spacing_mfp * mfp
    half = SKIN1.radius()[BLUE] + 3 * h
    p = jittered_plane(h, half, rng)
    cloud = PointCloud(p, ups(len(p)), np.full(len(p), h * h), light(p, None))
    q = np.column_stack([rng.uniform(-half / 3, half / 3, (n, 2)), np.zeros(n)])
    return q, Integrator(cloud, SKIN1, candidates=EDGE_CANDIDATES).exitance_terms(q, ups(n), light(q, None))


def test_a_gradient_of_the_light_flags_nothing() -> None:
    # a linear ramp integrates to zero over the disk: the old spread test flagged every point of it
    def ramp(p, n):
        return (2.0 + 0.02 * p[:, :1]) * np.ones(3)

    q, terms = _plane_terms(ramp)
    assert np.all(terms["spread"] > 0.02)
    np.testing.assert_allclose(terms["gradient"][:, 0], 3 * 0.02, rtol=1e-3)  # summed over channels
    flagged = edge_flags(SKIN1, terms["alpha"], terms["residual_mean"], terms["exitance"])
    assert not flagged.any()


def test_a_step_is_flagged_only_within_reach_of_its_disk() -> None:
    q, terms = _plane_terms(_step)
    flagged = edge_flags(SKIN1, terms["alpha"], terms["residual_mean"], terms["exitance"])
    widest = terms["alpha"].max(axis=1)  # the flags look at the largest of the channels' disks
    near = np.abs(q[:, 0]) < 0.5 * widest
    far = np.abs(q[:, 0]) > widest
    assert flagged[near].all() and not flagged[far].any()


def _tile_counts(stage, cloud, out, **kw) -> dict:
    import pointsss

    rec = pointsss.evaluate_tile(stage, 1, cloud, 0, (1, 1), out, camera="/World/Camera", resolution=(64, 64),
                                 time_metadata=False, **kw)
    return rec["counts"]


def test_a_smooth_sphere_costs_almost_no_correction(tmp_path) -> None:
    # cosine falloff over a sphere under one sun, no occluder: before the residual test every
    # shading point was corrected (46 529 of 46 688 in a 1080p tile); now only the terminator's band
    import pointsss
    from scenes import make_sphere_stage

    stage = make_sphere_stage(tmp_path / "sphere.usda", radius=1.0, n_lat=48, n_lon=96,
                              light_direction=(-1.0, 0.0, -1.0), material_kwargs={"scale": 0.05})
    pointsss.bake(stage, 1, tmp_path / "cloud", spacing=0.02)
    counts = _tile_counts(stage, tmp_path / "cloud", tmp_path / "a.exr")
    assert 0 < counts["edge_corrected_points"] < 0.15 * counts["shading_points"], counts
    # rays: per corrected point, each light-model point one ray onto the surface and one to the sun (the line
    # model: per distinct channel radius, at most 3); the step model lights x, the chord's two ends over the
    # widest channel's disk and at most DEFAULT_EDGE_SAMPLES - 1 bisections per end, and where it meets a
    # terminator's ramp, the line model per distinct channel radius
    points = 3 * 14 if DEFAULT_EDGE_METHOD == "line" else 3 + 2 * (DEFAULT_EDGE_SAMPLES - 1) + 3 * 14
    assert counts["edge_rays"] <= counts["edge_corrected_points"] * points * 2, counts


def test_edge_rays_follow_the_light_samples_per_disk_point(tmp_path) -> None:
    # one sun, a dome: a disk point costs a surface ray, a sun ray and light_samples dome rays
    import pointsss
    from pxr import Usd
    from scenes import add_dome_light, make_occluded_plane_stage

    stage = make_occluded_plane_stage(tmp_path / "plane.usda", size=10.0, material_kwargs={"scale": 0.05})
    s = Usd.Stage.Open(stage)
    add_dome_light(s, intensity=0.2)
    s.GetRootLayer().Save()
    pointsss.bake(stage, 1, tmp_path / "cloud", spacing=0.05)
    one = _tile_counts(stage, tmp_path / "cloud", tmp_path / "a.exr", edge_samples=24, edge_light_samples=1,
                       edge_method="line")
    four = _tile_counts(stage, tmp_path / "cloud", tmp_path / "b.exr", edge_samples=24, edge_light_samples=4,
                        edge_method="line")
    disk = _tile_counts(stage, tmp_path / "cloud", tmp_path / "c.exr", edge_samples=24, edge_light_samples=1,
                        edge_method="disk")
    n = one["edge_corrected_points"]
    assert n > 0 and four["edge_corrected_points"] == n
    # per distinct channel radius of a point (at most 3)
    assert one["edge_rays"] <= 3 * n * 24 * (1 + 1 + 1)
    assert four["edge_rays"] > one["edge_rays"] and four["edge_rays"] <= 3 * n * 24 * (1 + 1 + 4)
    # the line model refines only where the light jumps; the disk estimate lights all 24 points
    assert disk["edge_corrected_points"] == n and one["edge_rays"] < disk["edge_rays"] <= 3 * n * 24 * 3


@pytest.mark.parametrize("spacing_mfp", [0.5, 1.0, 3.5])
def test_the_line_model_beats_the_disk_estimate_at_a_straight_edge(spacing_mfp: float) -> None:
    # 14 light-model points on the line against 64 on the disk, same flags, 1D quadrature reference
    rng = np.random.default_rng(21)
    mfp = 1.0 / SKIN1.sigma_tr[BLUE]
    h = spacing_mfp * mfp
    half = SKIN1.radius()[BLUE] + 3 * h
    xs = np.linspace(-3 * mfp, 3 * mfp, 61)
    ref = shadow_edge_reference(SKIN1, BLUE, xs)
    peak = SKIN1.total_reflectance()[BLUE]
    errs: dict[str, list[float]] = {"off": [], "disk": [], "line": []}
    for trial in range(3):
        p = jittered_plane(h, half, rng)
        cloud = PointCloud(p, ups(len(p)), np.full(len(p), h * h), _step(p, None))
        q = np.column_stack([xs, rng.uniform(-half / 2, half / 2, xs.size), np.zeros(xs.size)])
        ex = _step(q, None)
        terms = Integrator(cloud, SKIN1, candidates=EDGE_CANDIDATES).exitance_terms(q, ups(xs.size), ex)
        f = edge_flags(SKIN1, terms["alpha"], terms["residual_mean"], terms["exitance"])
        # as the evaluator does: where it corrects from the light, the local term is eq. (2)'s constant-E one
        _without_curvature(terms, {0: SKIN1}, ex, np.zeros(xs.size, np.int32), np.flatnonzero(f), "smoothstep")
        k = int(f.sum())
        corr = {"off": np.zeros((k, 3)),
                "disk": local_edge_correction(SKIN1, terms["alpha"][f], q[f], ups(k), ex[f], _step, samples=64),
                "line": line_edge_correction(SKIN1, terms["alpha"][f], q[f], ups(k), ex[f], _step,
                                             gradient=terms["gradient"][f])}
        for key, c in corr.items():
            local = terms["local"][:, BLUE].copy()
            local[f] = np.maximum(local[f] + c[:, BLUE], 0.0)
            errs[key].append(float(np.sqrt(np.mean((terms["global"][:, BLUE] + local - ref) ** 2)) / peak))
    mean = {k: float(np.mean(v)) for k, v in errs.items()}
    assert mean["line"] < 0.01 and mean["line"] < mean["disk"] < 0.2 * mean["off"], mean


def test_the_line_model_on_the_edge_removes_half_the_local_term() -> None:
    alpha = np.array([3.0 / SKIN1.sigma_tr[BLUE]])
    corr = line_edge_correction(SKIN1, alpha, np.zeros((1, 3)), ups(1), np.ones((1, 3)), _step_at_zero_lit_left,
                                gradient=np.array([[-1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(corr[0], -0.5 * SKIN1.local_term(alpha)[0], rtol=0.02)


def test_the_line_model_is_zero_under_uniform_light_and_needs_no_gradient() -> None:
    rng = np.random.default_rng(22)
    q = np.column_stack([rng.uniform(-1, 1, (20, 2)), np.zeros(20)])
    corr = line_edge_correction(SKIN1, np.full(20, 0.8), q, ups(20), np.ones((20, 3)),
                                lambda p, n: np.ones((len(p), 3)))
    np.testing.assert_array_equal(corr, 0.0)
