"""What a tile's evaluate process spends outside the integrator: the edge correction's terminators (the line
model once over the widest disk for every channel, every group in one call, no bisection past a ramp) and
the per-process schema check. The pixels stay a function of the shading point alone."""

from __future__ import annotations

import numpy as np
import pytest

from pointsss.evaluate.edge import (LINE_GRID_T, _RadialTable, _strip_below, _strip_table, line_edge_correction,
                                    line_rows_correction, line_tables, step_edge_correction, step_tables)
from pointsss.profiles import Burley


def test_every_schema_is_a_valid_json_schema():
    from pointsss.schema import check_schemas

    check_schemas()


SKIN1 = __import__("pointsss").Dipole((0.032, 0.17, 0.48), (0.74, 0.88, 1.01), 1.3)  # JMLH 2001, per mm
UP = np.float64([0.0, 0.0, 1.0])


def _ramp(xs: np.ndarray, ns: np.ndarray | None = None) -> np.ndarray:
    """A terminator's clamped cosine along x, coloured: smooth, no step."""
    return np.maximum(0.0, 0.3 + 0.8 * xs[:, 0])[:, None] * np.array([1.0, 0.8, 0.6])


def _points(m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    xs = np.linspace(-0.6, 0.6, m)
    p = np.column_stack([xs, np.zeros(m), np.zeros(m)])
    return p, np.tile(UP, (m, 1)), np.tile([1.0, 0.0, 0.0], (m, 1))


def test_line_tables_read_each_channel_on_its_own_disk():
    alpha = np.array([[2.0, 2.0, 2.0], [4.0, 2.0, 1.0]])
    tw = line_tables(SKIN1, alpha)
    table = _RadialTable(SKIN1)
    # one radius for every channel: the strip table itself
    assert np.array_equal(tw[0], _strip_table(table, SKIN1, np.array([2.0]), "smoothstep")[0])
    # a radius per channel: channel c's own table read at s / alpha_c, its whole weight beyond its disk
    for c in range(3):
        own = _strip_table(table, SKIN1, alpha[1:, c], "smoothstep")[:, :, c:c + 1]
        want = _strip_below(own, LINE_GRID_T[None, :] * 4.0 / alpha[1, c])[0, :, 0]
        np.testing.assert_allclose(tw[1, :, c], want, rtol=1e-12, atol=0.0)
        np.testing.assert_allclose(tw[1, -1, c], SKIN1.local_term(alpha[1:, c])[0, c], rtol=1e-9)
        assert tw[1, 0, c] == 0.0


def test_one_radius_rows_model_is_the_line_model():
    m = 40
    p, n, g = _points(m)
    alpha = np.full(m, 0.9)
    want = line_edge_correction(SKIN1, alpha, p, n, _ramp(p), _ramp, gradient=g, probes=8, refine=6)
    got = line_rows_correction(line_tables(SKIN1, alpha), alpha, p, n, _ramp(p), lambda x, nn, rows: _ramp(x),
                               gradient=g, probes=8, refine=6)
    assert np.array_equal(got, want)
    assert np.abs(want).max() > 0  # the clamp inside the disk: a real correction


def test_one_line_for_every_channel_reads_as_a_line_per_channel():
    # a radius per channel (the "channel" rule): one line over the widest disk against a line per channel radius
    m = 40
    p, n, g = _points(m)
    alpha = np.tile([1.6, 0.8, 0.4], (m, 1))
    per_channel = line_edge_correction(SKIN1, alpha, p, n, _ramp(p), _ramp, gradient=g, probes=8, refine=6)
    calls = []

    def light(x, nn, rows):
        calls.append(len(x))
        return _ramp(x)

    one = line_rows_correction(line_tables(SKIN1, alpha), alpha, p, n, _ramp(p), light, gradient=g, probes=8,
                               refine=6)
    assert len(calls) == 1 + 6 and calls[0] == 8 * m  # one batch of probes and one per refinement
    # against the line integral itself (400 probes per channel radius), in units of what the line model
    # corrects, each channel's local term T_c(alpha_c) E_c(x): within 1.5 % of it, as the line per channel
    exact = line_edge_correction(SKIN1, alpha, p, n, _ramp(p), _ramp, gradient=g, probes=400, refine=0)
    local = np.stack([SKIN1.local_term(alpha[:, c])[:, c] for c in range(3)], axis=1) * _ramp(p)
    big = local.max(axis=0)
    for got in (one, per_channel):
        err = np.abs(got - exact).max(axis=0) / big
        assert np.all(err <= 0.015), err
    assert np.abs(exact[:, 0]).max() > 0.02 * big[0]  # the correction itself is not lost in that margin


def test_the_rows_model_depends_on_the_point_alone():
    m = 30
    p, n, g = _points(m)
    alpha = np.tile([1.6, 0.8, 0.4], (m, 1))
    light = lambda x, nn, rows: _ramp(x)  # noqa: E731
    whole = line_rows_correction(line_tables(SKIN1, alpha), alpha, p, n, _ramp(p), light, gradient=g)
    order = np.random.default_rng(5).permutation(m)
    for part in np.array_split(order, 4):
        got = line_rows_correction(line_tables(SKIN1, alpha[part]), alpha[part], p[part], n[part], _ramp(p[part]),
                                   light, gradient=g[part])
        assert np.array_equal(got, whole[part])


def _step_light(x: np.ndarray, nn: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Points with y < 0: a hard shadow edge at x = 0.2 (a step); y >= 0: the terminator's ramp."""
    step = np.where(x[:, 0] < 0.2, 1.0, 0.0)[:, None] * np.array([1.0, 0.8, 0.6])
    return np.where((x[:, 1] < 0)[:, None], step, _ramp(x))


def test_a_ramp_is_bisected_no_further_and_the_steps_are_unchanged():
    m = 20
    xs = np.linspace(-0.4, 0.6, m)
    p = np.column_stack([np.tile(xs, 2), np.repeat([-1e-3, 1e-3], m), np.zeros(2 * m)])
    n = np.tile(UP, (2 * m, 1))
    g = np.tile([1.0, 0.0, 0.0], (2 * m, 1))
    alpha = np.full(2 * m, 0.5)
    tables = step_tables(SKIN1, alpha)
    lit = []

    def light(x, nn, rows):
        lit.append(len(x))
        return _step_light(x, nn, rows)

    corr, ramp = step_edge_correction(tables, alpha, p, n, light, gradient=g, bisections=9, ramps=True)
    assert not ramp[:m].any() and ramp[m:][np.abs(_ramp(p[m:]) - _ramp(p[m:] + [0.5, 0, 0])).sum(axis=1) > 0].any()
    # the steps' corrections, alone or beside ramps, and without the ramp test: the same numbers
    alone = step_edge_correction(tables[:m], alpha[:m], p[:m], n[:m], _step_light, gradient=g[:m], bisections=9)
    assert np.array_equal(corr[:m], alone)
    # the ramps stopped after the round that showed them: fewer lit points than 2 ends + 9 rounds per live side
    full = []
    step_edge_correction(tables, alpha, p, n, lambda x, nn, rows: (full.append(len(x)), _step_light(x, nn, rows))[1],
                         gradient=g, bisections=9)
    assert sum(lit) < sum(full)


@pytest.mark.parametrize("rule", ["channel", "scale"])
def test_a_terminator_tiles_bit_for_bit(tmp_path, rule):
    import pointsss
    from pointsss.evaluate.assemble import assemble
    from pointsss.evaluate.exr import CHANNELS, read_exr
    from pointsss.evaluate.tile import evaluate_tile
    from scenes import make_sphere_stage

    stage = make_sphere_stage(tmp_path / "sphere.usda", radius=1.0, n_lat=32, n_lon=64,
                              light_direction=(-1.0, 0.0, -1.0), material_kwargs={"scale": 0.05})
    pointsss.bake(stage, 1, tmp_path / "cloud", spacing=0.03)
    kw = dict(camera="/World/Camera", resolution=(36, 36), time_metadata=False, disk_rule=rule)
    one = evaluate_tile(stage, 1, tmp_path / "cloud", 0, (1, 1), tmp_path / "one.exr", **kw)
    assert one["counts"]["edge_corrected_points"] > 0
    paths = []
    for i in range(6):
        paths.append(tmp_path / f"t{i}.exr")
        evaluate_tile(stage, 1, tmp_path / "cloud", i, (3, 2), paths[-1], **kw)
    assemble(paths, tmp_path / "frame.exr", time_metadata=False)
    a, b = read_exr(tmp_path / "one.exr"), read_exr(tmp_path / "frame.exr")
    for name in CHANNELS:
        assert a.channels[name].tobytes() == b.channels[name].tobytes(), name
