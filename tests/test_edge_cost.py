"""What the step model's correction costs on a lit shot: which flagged points show a ramp is found along
the chord over the edge disk before any point is integrated again (edge.step_kinds, bisections in t, no
weight tables), so that the terminators, most of a lit shot's flagged points, pay neither for the wider
disk nor for the step model's weights. Everything stays a function of the shading point alone."""

from __future__ import annotations

import numpy as np
import pytest

import pointsss
from pointsss.evaluate import tile as tile_module
from pointsss.evaluate.edge import STEP_NONE, STEP_RAMP, STEP_STEP, step_edge_correction, step_kinds, step_tables
from pointsss.evaluate.tile import evaluate_tile

SKIN1 = pointsss.Dipole((0.032, 0.17, 0.48), (0.74, 0.88, 1.01), 1.3)  # JMLH 2001, per mm
UP = np.float64([0.0, 0.0, 1.0])
COLOUR = np.array([1.0, 0.8, 0.6])


def _step(x: np.ndarray, nn: np.ndarray | None = None, rows: np.ndarray | None = None) -> np.ndarray:
    """A hard shadow edge at x = 0.2: lit below it."""
    return np.where(x[:, 0] < 0.2, 1.0, 0.0)[:, None] * COLOUR


def _ramp(x: np.ndarray, nn: np.ndarray | None = None, rows: np.ndarray | None = None) -> np.ndarray:
    """A terminator's clamped cosine along x: smooth, no step."""
    return np.maximum(0.0, 0.3 + 0.8 * x[:, 0])[:, None] * COLOUR


def _uniform(x: np.ndarray, nn: np.ndarray | None = None, rows: np.ndarray | None = None) -> np.ndarray:
    return np.ones((len(x), 3)) * COLOUR


def _mixed(x: np.ndarray, nn: np.ndarray | None = None, rows: np.ndarray | None = None) -> np.ndarray:
    """y < 0: the step; y >= 0: the ramp."""
    return np.where((x[:, 1] < 0)[:, None], _step(x), _ramp(x))


def _line(m: int, y: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    xs = np.linspace(-0.8, 1.2, m)
    p = np.column_stack([xs, np.full(m, y), np.zeros(m)])
    return p, np.tile(UP, (m, 1)), np.tile([1.0, 0.0, 0.0], (m, 1))


def test_a_step_a_ramp_and_no_edge_are_told_apart():
    m = 41
    p, n, g = _line(m)
    alpha = np.full(m, 0.5)
    kinds = step_kinds(alpha, p, n, _step, gradient=g)
    near = np.abs(p[:, 0] - 0.2) < 0.5 - 1e-9
    assert np.all(kinds[near] == STEP_STEP)  # the edge is in reach of the chord: a step
    assert np.all(kinds[np.abs(p[:, 0] - 0.2) > 0.5 + 1e-9] == STEP_NONE)  # out of reach: nothing to correct
    ramp = step_kinds(alpha, p, n, _ramp, gradient=g)
    # a lit point's chord lies on the falloff: a ramp; a chord dark from end to end has nothing to correct
    assert np.all(ramp[0.3 + 0.8 * p[:, 0] > 0] == STEP_RAMP)
    assert np.all(ramp[0.3 + 0.8 * (p[:, 0] + 0.5) <= 0] == STEP_NONE)
    assert np.all(step_kinds(alpha, p, n, _uniform, gradient=g) == STEP_NONE)  # smooth light: no correction


def test_a_ramp_or_no_step_is_what_the_step_model_finds():
    m = 30
    p = np.vstack([_line(m, -1e-3)[0], _line(m, 1e-3)[0]])
    n = np.tile(UP, (2 * m, 1))
    g = np.random.default_rng(3).normal(size=(2 * m, 3)) * [1.0, 0.0, 0.0]  # along x, either way
    alpha = np.tile([0.6, 0.3, 0.15], (2 * m, 1))  # a radius per channel: the chord spans the widest
    kinds = step_kinds(alpha, p, n, _mixed, gradient=g)
    corr, ramp = step_edge_correction(step_tables(SKIN1, alpha[:, 0]), alpha[:, 0], p, n, _mixed, gradient=g,
                                      ramps=True)
    # the same chord: no step in reach where the step model's ends find none, the same ramps and steps (its
    # bisection in weight and this one in t light other points, which a straight step and this clamped
    # falloff tell apart alike)
    assert np.array_equal(kinds == STEP_NONE, ~ramp & ~(corr != 0).any(axis=1))
    assert np.array_equal(kinds == STEP_RAMP, ramp)
    assert (kinds == STEP_STEP).any() and (kinds == STEP_RAMP).any() and (kinds == STEP_NONE).any()


def test_a_ramp_costs_its_ends_and_the_round_that_shows_it():
    m = 25
    p, n, g = _line(m)
    p[:, 0] = np.linspace(-0.3, 0.3, m)  # every chord on the falloff
    alpha = np.full(m, 0.5)
    lit = []

    def light(x, nn, rows):
        lit.append(len(x))
        return _ramp(x)

    kinds = step_kinds(alpha, p, n, light, gradient=g, rounds=3)
    assert np.all(kinds == STEP_RAMP)
    # x, both ends, one round per side: the middle of each side lies on the falloff (a step would take 3)
    assert lit == [m, 2 * m, 2 * m]


def test_a_points_kind_depends_on_that_point_alone():
    m = 60
    rng = np.random.default_rng(11)
    p = np.column_stack([rng.uniform(-0.8, 1.2, m), rng.uniform(-0.5, 0.5, m), np.zeros(m)])
    n = np.tile(UP, (m, 1))
    g = rng.normal(size=(m, 3))
    alpha = rng.uniform(0.1, 0.8, m)
    whole = step_kinds(alpha, p, n, _mixed, gradient=g)
    for part in np.array_split(rng.permutation(m), 5):
        got = step_kinds(alpha[part], p[part], n[part], _mixed, gradient=g[part])
        assert np.array_equal(got, whole[part])


def test_no_kind_without_a_disk():
    p, n, g = _line(4)
    alpha = np.zeros(4)
    assert np.all(step_kinds(alpha, p, n, _step, gradient=g) == STEP_NONE)
    assert step_kinds(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), _step).shape == (0,)


@pytest.fixture(scope="module")
def lit_sphere(tmp_path_factory):
    """A sphere under a sun from the side, nothing over it: its flagged points are the terminator's."""
    from scenes import make_sphere_stage

    d = tmp_path_factory.mktemp("lit_sphere")
    stage = make_sphere_stage(d / "sphere.usda", radius=1.0, n_lat=32, n_lon=64, light_direction=(-1.0, 0.0, 0.0),
                              material_kwargs={"scale": 0.05})
    pointsss.bake(stage, 1, d / "cloud", spacing=0.03)
    return stage, d / "cloud"


def _count_widened(monkeypatch) -> list[int]:
    """The sizes of the point sets that the tile integrates again on the edge disk (_widen_disks), as it runs."""
    widened: list[int] = []
    real = tile_module._widen_disks

    def counting(result, cloud, profiles, ikw, pos, nrm, E, sgroup, sel, *args):
        widened.append(len(sel))
        return real(result, cloud, profiles, ikw, pos, nrm, E, sgroup, sel, *args)

    monkeypatch.setattr(tile_module, "_widen_disks", counting)
    return widened


@pytest.mark.parametrize("rule", ["channel", "scale"])
def test_a_terminators_points_are_not_integrated_again(lit_sphere, tmp_path, monkeypatch, rule):
    stage, cloud = lit_sphere
    widened = _count_widened(monkeypatch)
    rec = evaluate_tile(stage, 1, cloud, 0, (1, 1), tmp_path / "one.exr", camera="/World/Camera",
                        resolution=(64, 64), time_metadata=False, disk_rule=rule)
    corrected = rec["counts"]["edge_corrected_points"]
    assert corrected > 0
    # the terminator's ramps take the line model on their own disk, not integrated again (before, every
    # flagged point was, so at least every corrected one); the others are those whose chord shows no ramp
    assert sum(widened) < corrected


@pytest.fixture(scope="module")
def shadowed_terminator(tmp_path_factory):
    """A sphere under a slanting sun with a bar over it: a terminator and a hard shadow in one view."""
    from pxr import Usd
    from scenes import add_box, add_sss_material, make_sphere_stage

    d = tmp_path_factory.mktemp("shadowed_terminator")
    path = d / "sphere.usda"
    make_sphere_stage(path, radius=1.0, n_lat=32, n_lon=64, light_direction=(-1.0, 0.0, -1.0),
                      material_kwargs={"scale": 0.05})
    stage = Usd.Stage.Open(str(path))
    plain = add_sss_material(stage, "/World/Looks/Plain", "plain")
    add_box(stage, "/World/Bar", (0.3, 4.0, 0.3), (0.4, 0.0, 2.0), material=plain)
    stage.GetRootLayer().Save()
    pointsss.bake(str(path), 1, d / "cloud", spacing=0.03)
    return str(path), d / "cloud"


@pytest.mark.parametrize("rule", ["channel", "scale"])
def test_ramps_and_steps_together_tile_bit_for_bit(shadowed_terminator, tmp_path, monkeypatch, rule):
    from pointsss.evaluate.assemble import assemble
    from pointsss.evaluate.exr import CHANNELS, read_exr

    stage, cloud = shadowed_terminator
    widened = _count_widened(monkeypatch)
    kw = dict(camera="/World/Camera", resolution=(48, 48), time_metadata=False, disk_rule=rule)
    one = evaluate_tile(stage, 1, cloud, 0, (1, 1), tmp_path / "one.exr", **kw)
    # both kinds are in view: some points take the edge disk (steps), more keep their own (the terminator)
    assert 0 < widened[0] < one["counts"]["edge_corrected_points"]
    paths = []
    for i in range(6):
        paths.append(tmp_path / f"t{i}.exr")
        evaluate_tile(stage, 1, cloud, i, (3, 2), paths[-1], **kw)
    assemble(paths, tmp_path / "frame.exr", time_metadata=False)
    a, b = read_exr(tmp_path / "one.exr"), read_exr(tmp_path / "frame.exr")
    for name in CHANNELS:
        assert a.channels[name].tobytes() == b.channels[name].tobytes(), name
