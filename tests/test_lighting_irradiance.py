"""Each light type's irradiance against its analytic or quadrature value; shadows; determinism."""

import math

import numpy as np
import pytest
from scipy import integrate

from pointsss.lighting import Light, LightRig, RayScene, fresnel_transmittance as Ft
from pointsss.lighting import fresnel_transmittance_hemispherical as Fhemi
from pointsss.scene.mesh import MeshInstance

UP = np.array([[0.0, 0.0, 1.0]])
ORIGIN = np.zeros((1, 3))


def rot_x(deg, translate=(0.0, 0.0, 0.0)):
    """USD row-vector matrix: rotate about X by deg, then translate."""
    a = math.radians(deg)
    m = np.eye(4)
    m[1, 1], m[1, 2], m[2, 1], m[2, 2] = math.cos(a), math.sin(a), -math.sin(a), math.cos(a)
    m[3, :3] = translate
    return m


def at(x, y, z, scale=1.0):
    m = np.eye(4) * scale
    m[3] = [x, y, z, 1.0]
    return m


def gauss_legendre_2d(f, a0, a1, b0, b1, n=300):
    """∫∫ f(a, b) da db by an n×n Gauss–Legendre product rule; f takes broadcast arrays."""
    x, w = np.polynomial.legendre.leggauss(n)
    a = 0.5 * (a1 - a0) * x + 0.5 * (a1 + a0)
    b = 0.5 * (b1 - b0) * x + 0.5 * (b1 + b0)
    wa, wb = 0.5 * (a1 - a0) * w, 0.5 * (b1 - b0) * w
    return float(np.sum(wa[:, None] * wb[None, :] * f(a[:, None], b[None, :])))


def quad_mesh(x0, x1, y0, y1, z, path="/occ", up=True):
    p = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], float)
    t = np.array([[0, 1, 2], [0, 2, 3]] if up else [[0, 2, 1], [0, 3, 2]], np.int32)
    n = np.tile(np.array([0, 0, 1.0 if up else -1.0], np.float32), (2, 3, 1))
    return MeshInstance(path, p, t, n)


# -- distant -----------------------------------------------------------------------------------


@pytest.mark.parametrize("tilt", [0.0, 25.0, 50.0, 75.0, 89.0])
@pytest.mark.parametrize("eta", [1.0, 1.33, 1.5])
def test_distant_on_plane_is_illuminance_cos_ft(tilt, eta):
    rgb = np.array([3.0, 2.0, 0.5])
    rig = LightRig([Light("distant", rgb, rot_x(tilt), angle_deg=0.0)])
    e = rig.irradiance(ORIGIN, UP, eta)
    c = math.cos(math.radians(tilt))
    np.testing.assert_allclose(e[0], rgb * c * Ft(eta, c), rtol=2e-6)
    assert e.dtype == np.float32


def test_distant_behind_surface_gives_zero():
    rig = LightRig([Light("distant", [1, 1, 1], rot_x(120.0))])
    np.testing.assert_array_equal(rig.irradiance(np.zeros((2, 3)), [[0, 0, 1.0], [0, 0, 0.0]], 1.4), 0.0)


@pytest.mark.parametrize("angle", [0.53, 10.0, 40.0])
def test_distant_cone_facing_light_keeps_illuminance(angle):
    # normal incidence, eta = 1: the cone's illuminance is the light's by definition
    rig = LightRig([Light("distant", [5.0, 5.0, 5.0], np.eye(4), angle_deg=angle)])
    np.testing.assert_allclose(rig.irradiance(ORIGIN, UP, 1.0, samples=16)[0], 5.0, rtol=1e-3)
    # with Fresnel: E = L 2π ∫ F_t(cos α) cos α sin α dα over the cone, L = E⊥ / (π sin² θmax)
    h = math.radians(angle) / 2
    ref, _ = integrate.quad(lambda a: Ft(1.5, math.cos(a)) * math.cos(a) * math.sin(a), 0, h)
    ref *= 2 * math.pi * 5.0 / (math.pi * math.sin(h) ** 2)
    np.testing.assert_allclose(rig.irradiance(ORIGIN, UP, 1.5, samples=64)[0], ref, rtol=1e-3)


def test_distant_cone_across_the_horizon_against_quadrature():
    # a 60° cone tilted 70° from the normal: part of it lies below the horizon
    angle, tilt, eta = 60.0, 70.0, 1.4
    rig = LightRig([Light("distant", [1.0, 1.0, 1.0], rot_x(tilt), angle_deg=angle)])
    e = rig.irradiance(ORIGIN, UP, eta, samples=256)[0, 0]
    h = math.radians(angle) / 2
    w = np.array([0.0, -math.sin(math.radians(tilt)), math.cos(math.radians(tilt))])  # towards the light
    t1 = np.array([1.0, 0.0, 0.0])
    t2 = np.cross(w, t1)

    def f(a, phi):  # vectorised over the quadrature grid
        d = (np.cos(a)[..., None] * w + np.sin(a)[..., None] * (np.cos(phi)[..., None] * t1
                                                                + np.sin(phi)[..., None] * t2))
        c = np.clip(d[..., 2], 0.0, None)
        return Ft(eta, c) * c * np.sin(a)

    ref = gauss_legendre_2d(f, 0, h, 0, 2 * math.pi)
    ref /= math.pi * math.sin(h) ** 2
    assert e == pytest.approx(ref, rel=5e-3)


# -- sphere ------------------------------------------------------------------------------------


@pytest.mark.parametrize("pos", [(0, 0, 3), (3, 0, 3), (0, -4, 2), (1, 1, 10)])
def test_sphere_light_closed_form_above_horizon(pos):
    r, L = 1.0, 2.0
    rig = LightRig([Light("sphere", [L, L, L], at(*pos), radius=r)])
    d = np.linalg.norm(pos)
    cos_t = pos[2] / d
    assert math.degrees(math.acos(cos_t) + math.asin(r / d)) < 90  # fully above the horizon
    ref = math.pi * L * (r / d) ** 2 * cos_t
    np.testing.assert_allclose(rig.irradiance(ORIGIN, UP, 1.0, samples=64)[0], ref, rtol=3e-3)


def test_sphere_light_with_fresnel_and_horizon_against_quadrature():
    pos, r, eta = np.array([2.0, 0.0, 0.8]), 1.2, 1.5  # straddles the horizon
    rig = LightRig([Light("sphere", [1, 1, 1], at(*pos), radius=r)])
    e = rig.irradiance(ORIGIN, UP, eta, samples=256)[0, 0]

    d = np.linalg.norm(pos)
    w = pos / d
    t1 = np.array([0.0, 1.0, 0.0])
    t2 = np.cross(w, t1)

    def f(a, phi):  # directions in the cone the sphere subtends, clipped at the horizon
        v = (np.cos(a)[..., None] * w + np.sin(a)[..., None] * (np.cos(phi)[..., None] * t1
                                                                + np.sin(phi)[..., None] * t2))
        c = np.clip(v[..., 2], 0.0, None)
        return Ft(eta, c) * c * np.sin(a)

    ref = gauss_legendre_2d(f, 0, math.asin(r / d), 0, 2 * math.pi)
    assert e == pytest.approx(ref, rel=1e-2)


def test_treat_as_point_and_far_field():
    L, r, d = 3.0, 0.5, 20.0
    point = LightRig([Light("sphere", [L] * 3, at(0, 0, d), radius=r, treat_as_point=True)])
    sphere = LightRig([Light("sphere", [L] * 3, at(0, 0, d), radius=r)])
    expect = L * math.pi * r * r / d**2 * Ft(1.3, 1.0)
    assert point.irradiance(ORIGIN, UP, 1.3)[0, 0] == pytest.approx(expect, rel=1e-6)
    assert sphere.irradiance(ORIGIN, UP, 1.3)[0, 0] == pytest.approx(expect, rel=1e-3)


# -- rect and disk ------------------------------------------------------------------------------


def area_light_quadrature(kind, centre, ex, ey, n_l, L, p, n, eta):
    """∫ L F_t cos θx cos θl / r² dA over the emitter, by scipy dblquad in its own parameters."""

    def f(b, a):
        if kind == "rect":
            y, jac = centre + a * ex + b * ey, np.linalg.norm(np.cross(ex, ey))
        else:  # polar (a = radius fraction, b = angle)
            y = centre + a * (math.cos(b) * ex + math.sin(b) * ey)
            jac = a * np.linalg.norm(np.cross(ex, ey))
        v = y - p
        d2 = v @ v
        w = v / math.sqrt(d2)
        cx, cl = max(w @ n, 0.0), max(w @ n_l, 0.0)
        return L * Ft(eta, cx) * cx * cl / d2 * jac

    if kind == "rect":
        val, _ = integrate.dblquad(f, -1, 1, -1, 1, epsabs=1e-11, epsrel=1e-8)
    else:
        val, _ = integrate.dblquad(f, 0, 1, 0, 2 * math.pi, epsabs=1e-11, epsrel=1e-8)
    return val


@pytest.mark.parametrize("kind", ["rect", "disk"])
@pytest.mark.parametrize("case", [
    # (light matrix, receiver point, receiver normal, eta)
    (at(0, 0, 3), (0, 0, 0), (0, 0, 1), 1.0),
    (at(0, 0, 3), (0, 0, 0), (0, 0, 1), 1.5),
    (rot_x(-30, (0.5, 2.0, 2.0)), (0.0, 0.0, 0.0), (0.0, 0.6, 0.8), 1.33),
    (at(1.0, -0.5, 1.0, scale=1.0), (0.2, 0.1, 0.0), (0.3, 0.0, 0.954), 1.4),
])
def test_rect_and_disk_against_quadrature(kind, case):
    matrix, p, n, eta = case
    n = np.asarray(n, float) / np.linalg.norm(n)
    kw = {"width": 2.0, "height": 1.2} if kind == "rect" else {"radius": 0.8}
    light = Light(kind, [2.0, 2.0, 2.0], matrix, **kw)
    rig = LightRig([light])
    e = rig.irradiance(np.array([p], float), n[None], eta, samples=256)[0, 0]
    m3, centre = matrix[:3, :3], matrix[3, :3]
    if kind == "rect":
        ex, ey = np.array([1.0, 0, 0]) @ m3, np.array([0, 0.6, 0]) @ m3
    else:
        ex, ey = np.array([0.8, 0, 0]) @ m3, np.array([0, 0.8, 0]) @ m3
    n_l = np.cross(ex, ey) / np.linalg.norm(np.cross(ex, ey))
    ref = area_light_quadrature(kind, centre, ex, ey, n_l, 2.0, np.asarray(p, float), n, eta)
    assert ref > 0
    assert e == pytest.approx(ref, rel=1e-2)


def test_area_lights_are_one_sided():
    for kind in ("rect", "disk"):
        rig = LightRig([Light(kind, [1, 1, 1], at(0, 0, -3))])  # below the receiver, shining down
        assert rig.irradiance(ORIGIN, -UP, 1.0)[0, 0] == 0.0


@pytest.mark.parametrize("kind", ["rect", "disk", "sphere"])
def test_normalize_divides_by_world_area_in_square_metres(kind):
    kw = {"rect": {"width": 2.0, "height": 0.5}, "disk": {"radius": 0.4}, "sphere": {"radius": 0.3}}[kind]
    area = {"rect": 1.0, "disk": math.pi * 0.16, "sphere": 4 * math.pi * 0.09}[kind]
    plain = LightRig([Light(kind, [7.0] * 3, at(0, 0, 4), **kw)], meters_per_unit=0.01)
    norm = LightRig([Light(kind, [7.0] * 3, at(0, 0, 4), normalize=True, **kw)], meters_per_unit=0.01)
    ep, en = plain.irradiance(ORIGIN, UP, 1.4)[0, 0], norm.irradiance(ORIGIN, UP, 1.4)[0, 0]
    assert en == pytest.approx(ep / (area * 1e-4), rel=1e-5)
    # normalised, the light's size barely changes what a distant receiver gets
    big = {k: v * 2 for k, v in kw.items()}
    far = at(0, 0, 400)
    e_small = LightRig([Light(kind, [1.0] * 3, far, normalize=True, **kw)]).irradiance(ORIGIN, UP, 1.0)[0, 0]
    e_big = LightRig([Light(kind, [1.0] * 3, far, normalize=True, **big)]).irradiance(ORIGIN, UP, 1.0)[0, 0]
    assert e_big == pytest.approx(e_small, rel=1e-3)


def test_exposure_doubles_per_stop():
    base = LightRig([Light("rect", [1.0] * 3, at(0, 0, 2))]).irradiance(ORIGIN, UP, 1.4)[0, 0]
    four = LightRig([Light("rect", [4.0] * 3, at(0, 0, 2))]).irradiance(ORIGIN, UP, 1.4)[0, 0]
    assert four == pytest.approx(4 * base, rel=1e-6)


# -- dome ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("eta", [1.0, 1.33, 1.6])
def test_uniform_dome(eta):
    rig = LightRig([Light("dome", [0.5, 1.0, 2.0])])
    e = rig.irradiance(np.zeros((3, 3)), [[0, 0, 1.0], [1.0, 0, 0], [0.3, -0.5, 0.8]], eta)
    ref = math.pi * np.array([0.5, 1.0, 2.0]) * Fhemi(eta)
    np.testing.assert_allclose(e, np.tile(ref, (3, 1)), rtol=1e-6)


def test_dome_half_blocked_by_a_wall():
    # a vertical wall through the receiver blocks the half-hemisphere x > 0
    wall = MeshInstance("/wall", np.array([[1e-3, -100, -1], [1e-3, 100, -1], [1e-3, 100, 100], [1e-3, -100, 100.0]]),
                        np.array([[0, 1, 2], [0, 2, 3]], np.int32), np.zeros((2, 3, 3), np.float32))
    scene = RayScene([wall])
    rig = LightRig([Light("dome", [1.0] * 3)])
    rng = np.random.default_rng(1)
    pts = np.column_stack([np.zeros(200), rng.uniform(-5, 5, 200), np.zeros(200)])
    e = rig.irradiance(pts, np.tile(UP, (200, 1)), 1.3, scene, samples=64)[:, 0]
    assert e.mean() == pytest.approx(0.5 * math.pi * Fhemi(1.3), rel=1e-2)


# -- shadows, precision, determinism ---------------------------------------------------------


@pytest.mark.parametrize("off", [0.0, 1e5])
def test_occluder_casts_shadow_edge_where_geometry_says(off):
    o3 = np.array([off, -off, off])
    tilt = 30.0  # the direction towards the light is (0, -sin 30°, cos 30°)
    occ = quad_mesh(-10, 10, 0, 10, 1.0)  # covers y in [0, 10] at height 1
    occ.points = occ.points + o3
    ground = quad_mesh(-20, 20, -20, 20, 0.0, path="/ground")
    ground.points = ground.points + o3
    scene = RayScene([ground, occ])
    rig = LightRig([Light("distant", [1.0] * 3, rot_x(tilt))])
    ys = np.linspace(-2, 2, 401)
    pts = np.column_stack([np.zeros_like(ys), ys, np.zeros_like(ys)]) + o3
    e = rig.irradiance(pts, np.tile(UP, (ys.size, 1)), 1.0, scene)[:, 0]
    # a shadow ray from (0, y, 0) reaches height 1 at y − tan 30°: blocked where that is ≥ 0
    edge = math.tan(math.radians(tilt)) * 1.0
    full = math.cos(math.radians(tilt))
    assert np.all(e[ys > edge + 1e-3] == 0.0)
    np.testing.assert_allclose(e[ys < edge - 1e-3], full, rtol=1e-6)
    assert (ys > edge + 1e-3).sum() > 50 and (ys < edge - 1e-3).sum() > 50
    if off:
        # the same scene at the origin gives the same irradiance, point for point
        rig0 = LightRig([Light("distant", [1.0] * 3, rot_x(tilt))])
        g0, o0 = quad_mesh(-20, 20, -20, 20, 0.0, path="/ground"), quad_mesh(-10, 10, 0, 10, 1.0)
        e0 = rig0.irradiance(pts - o3, np.tile(UP, (ys.size, 1)), 1.0, RayScene([g0, o0]))[:, 0]
        np.testing.assert_array_equal(e, e0)


def test_sampled_lights_far_from_origin_match_origin():
    light0 = Light("sphere", [1.0] * 3, at(0.5, 0, 3), radius=1.0)
    light1 = Light("sphere", [1.0] * 3, at(1e5 + 0.5, 1e5, 3 + 1e5), radius=1.0)
    pts = np.random.default_rng(0).uniform(-1, 1, (50, 3)) * [1, 1, 0]
    n = np.tile(UP, (50, 1))
    occ0 = RayScene([quad_mesh(0.0, 5, -5, 5, 1.5)])
    occ1 = RayScene([quad_mesh(0.0 + 1e5, 5 + 1e5, -5 + 1e5, 5 + 1e5, 1.5 + 1e5)])
    e0 = LightRig([light0]).irradiance(pts, n, 1.3, occ0, samples=64)
    e1 = LightRig([light1]).irradiance(pts + 1e5, n, 1.3, occ1, samples=64)
    # different QMC rotations (seeded by world position), same integral
    np.testing.assert_allclose(e1.mean(), e0.mean(), rtol=2e-2)
    assert e0.min() < 0.5 * e0.max()  # the occluder does shadow part of the points


def test_deterministic_and_independent_of_batch():
    scene = RayScene([quad_mesh(-1, 1, -1, 1, 1.0)])
    rig = LightRig([Light("rect", [1.0] * 3, at(0.3, 0, 2.5)), Light("dome", [0.2] * 3),
                    Light("distant", [2.0] * 3, rot_x(20), angle_deg=5.0),
                    Light("sphere", [1.0] * 3, at(-2, 1, 2), radius=0.5)])
    rng = np.random.default_rng(7)
    pts = rng.uniform(-2, 2, (300, 3)) * [1, 1, 0]
    n = np.tile(UP, (300, 1))
    a = rig.irradiance(pts, n, 1.4, scene)
    b = rig.irradiance(pts, n, 1.4, scene)
    np.testing.assert_array_equal(a, b)
    sub = rig.irradiance(pts[[17, 5, 250]], n[:3], 1.4, scene)
    np.testing.assert_array_equal(sub, a[[17, 5, 250]])
    # a point's E does not depend on the points it is batched with
    mixed = rig.irradiance(np.vstack([rng.uniform(-9, 9, (40, 3)), pts[:1]]), np.tile(UP, (41, 1)), 1.4, scene)
    np.testing.assert_array_equal(mixed[-1], a[0])


def test_never_nan_on_awkward_points():
    rig = LightRig([Light("sphere", [1.0] * 3, at(0, 0, 0), radius=1.0), Light("rect", [1.0] * 3, at(0, 0, 0)),
                    Light("disk", [1.0] * 3, at(0, 0, 0)), Light("dome", [1.0] * 3),
                    Light("distant", [1.0] * 3, np.eye(4), angle_deg=359.0),
                    Light("sphere", [1.0] * 3, at(0, 0, 0), radius=0.0, treat_as_point=True)])
    pts = np.array([[0, 0, 0.0], [0, 0, 0.5], [0.2, 0, 0], [0, 0, 1.0], [3, 3, 3]])
    nrm = np.array([[0, 0, 1.0], [0, 0, 0], [1, 0, 0], [0, 0, -1], [1, 1, 1]])
    e = rig.irradiance(pts, nrm, np.array([1.0, 0.5, 1e-3, 3.0, 1.4]))
    assert np.isfinite(e).all() and (e >= 0).all()
    assert (e[1] == 0).all()  # a zero normal gets nothing


def test_bad_input_names_the_array():
    from pointsss.errors import InputError

    rig = LightRig([Light("dome", [1.0] * 3)])
    with pytest.raises(InputError, match="normals.*index 1"):
        rig.irradiance(np.zeros((2, 3)), [[0, 0, 1], [np.inf, 0, 0]], 1.4)
    with pytest.raises(InputError, match="eta"):
        rig.irradiance(np.zeros((2, 3)), np.tile(UP, (2, 1)), [1.4, -1.0])
    with pytest.raises(InputError, match="points"):
        rig.irradiance(np.zeros((2, 2)), np.tile(UP, (2, 1)), 1.4)
    with pytest.raises(InputError, match="unknown kind"):
        Light("cylinder", [1, 1, 1])


def test_same_irradiance_whatever_the_thread_count():
    scene = RayScene([quad_mesh(-1, 1, -1, 1, 1.0)], threads=2)
    rig = LightRig([Light("sphere", [1.0] * 3, at(0.5, 0, 3), radius=0.7), Light("distant", [1.0] * 3, rot_x(30))])
    rng = np.random.default_rng(5)
    pts = rng.uniform(-3, 3, (40000, 3)) * [1, 1, 0]
    n = np.tile(UP, (40000, 1))
    one = rig.irradiance(pts, n, 1.4, scene, samples=4, threads=1)
    two = rig.irradiance(pts, n, 1.4, scene, samples=4, threads=2)
    np.testing.assert_array_equal(one, two)
    assert (one[:, 0] == 0).any() and (one[:, 0] > 0).any()
    # RayScene's own batches split over threads give the same answers too
    d = np.tile([0.1, 0.2, 1.0], (40000, 1))
    single = RayScene([quad_mesh(-1, 1, -1, 1, 1.0)], threads=1)
    np.testing.assert_array_equal(scene.occluded(pts, d), single.occluded(pts, d))
    h2, h1 = scene.intersect(pts, d), single.intersect(pts, d)
    for key in ("t", "mesh", "prim", "u", "v", "ng"):
        np.testing.assert_array_equal(h2[key], h1[key])


def test_mirrored_area_light_still_shines_along_its_minus_z():
    mirror = at(0, 0, 3)
    mirror[0, 0] = -1.0  # scale x by −1: cross(width, height) flips, the emission side must not
    for kind in ("rect", "disk"):
        plain = LightRig([Light(kind, [1.0] * 3, at(0, 0, 3))]).irradiance(ORIGIN, UP, 1.0, samples=64)[0, 0]
        flipped = LightRig([Light(kind, [1.0] * 3, mirror)]).irradiance(ORIGIN, UP, 1.0, samples=64)[0, 0]
        assert plain > 0 and flipped == pytest.approx(plain, rel=1e-2)


def test_narrow_sun_one_ray_penumbra_and_exact_lit_value():
    # the 0.53° fallback sun: lit points get the axis value exactly, the penumbra is as wide as the cone says
    occ = quad_mesh(-10, 10, 0, 10, 1.0)
    scene = RayScene([occ])
    rig = LightRig([Light("distant", [1.0] * 3, np.eye(4), angle_deg=0.53)])
    ys = np.linspace(-0.05, 0.05, 2001)
    pts = np.column_stack([np.zeros_like(ys), ys, np.zeros_like(ys)])
    before = scene.rays_traced
    e = rig.irradiance(pts, np.tile(UP, (ys.size, 1)), 1.5, scene, samples=16)[:, 0]
    assert scene.rays_traced - before == ys.size  # one ray per point
    half_width = math.tan(math.radians(0.53 / 2)) * 1.0
    np.testing.assert_allclose(e[ys < -half_width - 1e-4], Ft(1.5, 1.0), rtol=1e-6)
    assert np.all(e[ys > half_width + 1e-4] == 0)
    pen = (ys > -half_width) & (ys < half_width)
    lit_fraction = (e[pen] > 0).mean()
    assert 0.3 < lit_fraction < 0.7  # dithered penumbra, half lit on average


@pytest.mark.parametrize("kind", ["rect", "sphere", "disk"])
def test_closed_form_ratio_estimator_is_exact_unshadowed(kind):
    # rect: Lambert's polygon formula; sphere: π sin²θs cos θ — both scaled by the sampled Fresnel fraction
    matrix = rot_x(-20, (0.4, 1.0, 2.5))
    light = Light(kind, [1.0] * 3, matrix, width=1.5, height=0.7, radius=0.6)
    p, n = np.array([[0.1, -0.2, 0.0]]), np.array([[0.0, 0.3, 0.954]]) / np.linalg.norm([0.0, 0.3, 0.954])
    e4 = LightRig([light]).irradiance(p, n, 1.0, samples=4)[0, 0]
    if kind == "rect":
        m3, c = matrix[:3, :3], matrix[3, :3]
        ex, ey = np.array([0.75, 0, 0]) @ m3, np.array([0, 0.35, 0]) @ m3
        n_l = np.cross(ex, ey) / np.linalg.norm(np.cross(ex, ey))
        ref = area_light_quadrature("rect", c, ex, ey, n_l, 1.0, p[0], n[0], 1.0)
    elif kind == "disk":
        m3, c = matrix[:3, :3], matrix[3, :3]
        ex, ey = np.array([0.6, 0, 0]) @ m3, np.array([0, 0.6, 0]) @ m3
        n_l = np.cross(ex, ey) / np.linalg.norm(np.cross(ex, ey))
        ref = area_light_quadrature("disk", c, ex, ey, n_l, 1.0, p[0], n[0], 1.0)
    else:
        v = matrix[3, :3] - p[0]
        d = np.linalg.norm(v)
        ref = math.pi * (0.6 / d) ** 2 * (v / d) @ n[0]
    assert e4 == pytest.approx(ref, rel=1e-4 if kind == "disk" else 1e-5)  # the disk goes by its 16-gon
    # with Fresnel the ratio is sampled, but F_t varies little over the light
    e16 = LightRig([light]).irradiance(p, n, 1.5, samples=16)[0, 0]
    e_ref = LightRig([light]).irradiance(p, n, 1.5, samples=4096)[0, 0]
    assert e16 == pytest.approx(e_ref, rel=2e-3)


def test_ratio_estimator_unbiased_under_partial_shadow():
    scene = RayScene([quad_mesh(-5, 0.0, -5, 5, 1.0)])  # half-plane blocker between receivers and light
    rig = LightRig([Light("rect", [1.0] * 3, at(0, 0, 2), width=2.0, height=2.0)])
    rng = np.random.default_rng(9)
    pts = np.column_stack([rng.uniform(-0.5, 0.5, 400), rng.uniform(-0.5, 0.5, 400), np.zeros(400)])
    n = np.tile(UP, (400, 1))
    e16 = rig.irradiance(pts, n, 1.3, scene, samples=16)[:, 0]
    e_ref = rig.irradiance(pts, n, 1.3, scene, samples=2048)[:, 0]
    assert e16.mean() == pytest.approx(e_ref.mean(), rel=5e-3)
    assert np.sqrt(np.mean((e16 - e_ref) ** 2)) / e_ref.mean() < 0.05


def test_empty_batch_and_huge_coordinates():
    rig = LightRig([Light("sphere", [1.0] * 3, at(0, 0, 3), radius=1.0), Light("distant", [1.0] * 3, np.eye(4))])
    assert rig.irradiance(np.zeros((0, 3)), np.zeros((0, 3)), 1.4).shape == (0, 3)
    far = rig.irradiance(np.array([[1e300, 0, 0]]), UP, 1.4)
    assert np.isfinite(far).all() and far[0, 0] == pytest.approx(Ft(1.4, 1.0), rel=1e-6)
