"""The tree's error criterion (criterion="error", max_error): a target error, not a fixed solid
angle. Its bias at 4 and 8 samples per mfp against the exhaustive sum, the error falling as the
target tightens, no more nodes than the old criterion on sparse clouds, and bad settings refused."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pointsss import Dipole, Integrator, PointCloud
from pointsss.errors import InputError
from pointsss.integrator import DEFAULT_MAX_ERROR

SKIN1 = Dipole((0.032, 0.17, 0.48), (0.74, 0.88, 1.01), 1.3)  # Jensen et al. 2001, per mm
MFP = float(np.min(SKIN1.mfp))  # 0.683 mm, blue
LIGHT = np.array([1.0, 0.0, 0.0])


def sphere(samples_per_mfp: float, radius: float = 8.0, queries: int = 60, seed: int = 3):
    """A jittered Fibonacci sphere lit by a distant light along +x, and shading points on its lit side."""
    rng = np.random.default_rng(seed)
    h = MFP / samples_per_mfp
    n = int(round(4 * math.pi * radius**2 / h**2))
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = math.pi * (1.0 + math.sqrt(5.0)) * i
    s = np.sqrt(1.0 - z * z)
    v = np.column_stack([s * np.cos(phi), s * np.sin(phi), z])
    v += rng.normal(scale=0.25 * h / radius, size=v.shape)
    v /= np.linalg.norm(v, axis=1)[:, None]
    e = np.clip(v @ LIGHT, 0.0, None)[:, None] * np.ones(3)
    cloud = PointCloud(v * radius, v, np.full(n, 4 * math.pi * radius**2 / n), e)
    u = rng.normal(size=(8 * queries, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    u = u[u @ LIGHT > 0.1][:queries]
    return cloud, u * radius, u, np.clip(u @ LIGHT, 0.0, None)[:, None] * np.ones(3)


def plane(samples_per_mfp: float, half: float = 12.0, queries: int = 60, seed: int = 4):
    """A jittered grid, uniformly lit, and shading points near its middle."""
    rng = np.random.default_rng(seed)
    h = MFP / samples_per_mfp
    g = np.arange(-int(half / h), int(half / h) + 1) * h
    x, y = np.meshgrid(g, g)
    p = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    p[:, :2] += rng.uniform(-0.5, 0.5, (len(p), 2)) * h
    up = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    cloud = PointCloud(p, up, np.full(len(p), h * h), np.ones((len(p), 3)))
    q = np.column_stack([rng.uniform(-2.0, 2.0, (queries, 2)), np.zeros(queries)])
    return cloud, q, np.tile([0.0, 0.0, 1.0], (queries, 1)), np.ones((queries, 3))


CASES = {"sphere": sphere, "plane": plane}


def exhaustive(case) -> np.ndarray:
    """The same disk-corrected sum with every node opened: the tree's exact counterpart."""
    cloud, q, n, e = case
    return Integrator(cloud, SKIN1, max_error=0.0).exitance(q, n, e)


def bias(m: np.ndarray, exact: np.ndarray) -> np.ndarray:
    """Per channel, the mean of M - M_exact relative to the mean M_exact."""
    return np.mean(m - exact, axis=0) / np.mean(exact, axis=0)


@pytest.mark.parametrize("kind", sorted(CASES))
@pytest.mark.parametrize("density", [4, 8])
def test_default_criterion_bias_below_0_2_percent(kind: str, density: int) -> None:
    # measured on these cases, worst channel: sphere 4 / 8 samples/mfp -0.04 / -0.09 %, plane -0.02 / -0.03 %;
    # the old default (0.3 sr) gives -0.09 / -0.34 % and -0.05 / -0.08 % here, and -0.35 / -0.64 % (red) on
    # bench/bench_tree_criterion.py's 20 mm sphere
    case = CASES[kind](density)
    exact = exhaustive(case)
    out = Integrator(case[0], SKIN1).exitance_terms(*case[1:])
    b = bias(out["exitance"], exact)
    assert np.all(np.abs(b) < 0.002), f"{kind} at {density} samples/mfp: bias {b}"


def test_error_falls_as_the_target_tightens() -> None:
    case = sphere(8)
    exact = exhaustive(case)
    errors, nodes = [], []
    for target in (1.0, 0.5, DEFAULT_MAX_ERROR, 0.12, 0.06):
        out = Integrator(case[0], SKIN1, max_error=target).exitance_terms(*case[1:])
        errors.append(float(np.sqrt(np.mean((out["exitance"] - exact) ** 2) / np.mean(exact**2))))
        nodes.append(int(out["nodes"].sum()))
    assert all(a > b for a, b in zip(errors, errors[1:])), errors
    assert all(a < b for a, b in zip(nodes, nodes[1:])), nodes


@pytest.mark.parametrize("kind", sorted(CASES))
def test_sparse_clouds_visit_no_more_nodes_than_the_solid_angle(kind: str) -> None:
    # the error criterion is 0.3 sr and the error bound: it opens every node 0.3 sr opens, and on these
    # sparse cases no other (measured: 216 / 158 nodes per point, as 0.3 sr). On the larger cases of
    # bench/bench_tree_criterion.py it opens a few more: 384 against 350 (sphere), 327 against 326 (plane)
    case = CASES[kind](1)
    new = Integrator(case[0], SKIN1).exitance_terms(*case[1:])
    old = Integrator(case[0], SKIN1, criterion="solid_angle", max_solid_angle=0.3).exitance_terms(*case[1:])
    assert new["nodes"].sum() <= old["nodes"].sum()
    exact = exhaustive(case)
    assert np.all(np.abs(bias(new["exitance"], exact)) < 0.002)


def test_error_criterion_opens_what_the_solid_angle_opens() -> None:
    # the solid angle guards the geometry in both criteria: the error criterion's nodes are a superset
    case = sphere(4, radius=5.0, queries=30)
    for eps in (0.1, 0.3, 1.0):
        new = Integrator(case[0], SKIN1, criterion="error", max_solid_angle=eps).exitance_terms(*case[1:])
        old = Integrator(case[0], SKIN1, criterion="solid_angle", max_solid_angle=eps).exitance_terms(*case[1:])
        assert np.all(new["nodes"] >= old["nodes"])


def test_criterion_follows_the_settings_given() -> None:
    cloud, q, n, e = plane(1, half=4.0, queries=5)
    assert Integrator(cloud, SKIN1).criterion == "error"
    assert Integrator(cloud, SKIN1, max_solid_angle=0.1).criterion == "solid_angle"
    # the plain method finds no density scale for the target to follow: it keeps the solid angle
    assert Integrator(cloud, SKIN1, disk=False).criterion == "solid_angle"
    assert Integrator(cloud, SKIN1, disk=False, max_error=0.01).criterion == "error"
    s = Integrator(cloud, SKIN1, max_error=0.1).settings()
    assert s["criterion"] == "error" and s["max_error"] == 0.1
    # the old criterion, asked for by name, gives what max_solid_angle alone gives
    a = Integrator(cloud, SKIN1, criterion="solid_angle").exitance(q, n, e)
    b = Integrator(cloud, SKIN1, max_solid_angle=0.3).exitance(q, n, e)
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("kw, words", [
    ({"max_error": float("nan")}, "max_error nan"),
    ({"max_error": -0.1}, "max_error -0.1"),
    ({"max_error": 2.0}, "max_error 2.0"),
    ({"max_error": "tight"}, "max_error 'tight'"),
    ({"max_error": True}, "max_error True"),
    ({"criterion": "distance"}, "criterion must be one of"),
    ({"criterion": "solid_angle", "max_error": 0.1}, "max_error"),
    ({"max_solid_angle": -1.0}, "max_solid_angle"),
])
def test_bad_targets_are_refused(kw: dict, words: str) -> None:
    cloud = plane(1, half=2.0, queries=1)[0]
    with pytest.raises(InputError, match=words.replace("(", r"\(").replace(".", r"\.")):
        Integrator(cloud, SKIN1, **kw)
