"""The local term's shadow-edge correction (pointsss/evaluate/edge.py).

Against a 1D quadrature of eq. (1) across a straight shadow edge: the
corrected disk method must beat both the uncorrected one and the plain
method at the same density, and leave uniformly lit points untouched.
"""

from __future__ import annotations

import numpy as np
import pytest

from pointsss import Integrator, PointCloud
from pointsss.evaluate.edge import DEFAULT_EDGE_THRESHOLD, local_edge_correction
from test_core_integrator import BLUE, SKIN1, jittered_plane, shadow_edge_reference, ups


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
        terms = Integrator(cloud, SKIN1).exitance_terms(q, ups(xs.size), ex)
        flagged = terms["spread"] > DEFAULT_EDGE_THRESHOLD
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
