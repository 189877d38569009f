"""A coloured light and an oblique camera, so that a swapped channel or a
view-independent Fresnel factor shows.

The plane is large against every channel's mean free path, lit by a distant
light of colour (1, 0.5, 0.25) at 30 degrees and seen by a perspective camera
from low above the plane, so that F_t(eta, cos w_o) varies by far more than
5 % across the frame. Checked against formulas written out here:

- the baked irradiance, per point and channel: E_c = I c_c cos(theta_i) F_t(eta, cos theta_i);
- every pixel's radiance over its exitance: R_c / M_c = F_t(eta, cos w_o) / pi;
- the centre's radiance, per channel: F_t(eta, cos w_o)/pi * Rd_total_c * E_c.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import pointsss
from pointsss.cloud.store import open_cloud
from pointsss.evaluate import read_exr
from pointsss.scene.camera import resolve_camera

from scenes import add_camera, add_distant_light, add_plane, add_sss_material, make_stage

LIGHT_COLOUR = (1.0, 0.5, 0.25)
INTENSITY = 2.0
TILT_DEG = 30.0
ETA = 1.4
CAMERA = "/World/Camera"
RES = (48, 32)


def ft_reference(eta: float, cos_i):
    """1 - unpolarised Fresnel reflectance of a smooth dielectric (Born & Wolf)."""
    cos_i = np.asarray(cos_i, np.float64)
    sin_t2 = (1.0 - cos_i**2) / eta**2
    cos_t = np.sqrt(np.maximum(0.0, 1.0 - sin_t2))
    rs = (cos_i - eta * cos_t) / (cos_i + eta * cos_t)
    rp = (eta * cos_i - cos_t) / (eta * cos_i + cos_t)
    return 1.0 - 0.5 * (rs**2 + rp**2)


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    base = tmp_path_factory.mktemp("coloured")
    path = base / "shot.usda"
    stage = make_stage(path, meters_per_unit=0.001)
    mat = add_sss_material(stage, "/World/Looks/Skin", "physical", eta=ETA)
    add_plane(stage, "/World/Plane", 400.0, 8, material=mat)
    t = math.radians(TILT_DEG)
    add_distant_light(stage, "/World/Sun", direction=(math.sin(t), 0.0, -math.cos(t)), intensity=INTENSITY,
                      color=LIGHT_COLOUR)
    # low above the plane, looking down at it at about 20 degrees
    look = np.array([0.0, 1.0, -0.7])
    add_camera(stage, CAMERA, position=(0.0, -30.0, 8.0), direction=tuple(look / np.linalg.norm(look)),
               focal_length=35.0)
    stage.GetRootLayer().Save()
    out = base / "render"
    (frame,) = pointsss.render(str(path), 1, out, tiles=(1, 1), spacing=0.5, camera=CAMERA, resolution=RES,
                               time_metadata=False, jobs=1)
    return {"stage": str(path), "out": out, "frame": frame}


def test_baked_irradiance_is_the_lights_colour_per_channel(shot):
    store = open_cloud(str(shot["out"] / "clouds" / "0001"))
    cloud = store.load()
    e = np.asarray(cloud.irradiance, np.float64)
    cos_i = math.cos(math.radians(TILT_DEG))
    want = INTENSITY * np.asarray(LIGHT_COLOUR) * cos_i * ft_reference(ETA, cos_i)
    assert e.shape[1] == 3 and len(e) > 1000
    # the store quantises irradiance: well under 0.1 %
    np.testing.assert_allclose(e, np.broadcast_to(want, e.shape), rtol=1e-3)


def test_radiance_over_exitance_is_the_view_dependent_fresnel_per_pixel(shot):
    img = read_exr(shot["frame"])
    from pxr import Usd

    stage = Usd.Stage.Open(shot["stage"])
    cam = resolve_camera(stage, 1.0, CAMERA, RES)
    ys, xs = np.mgrid[0:RES[1], 0:RES[0]]
    _, dirs = cam.rays_through(xs.ravel() + 0.5, ys.ravel() + 0.5)
    dirs = np.asarray(dirs, np.float64)
    cos_o = (-dirs[:, 2] / np.linalg.norm(dirs, axis=1)).reshape(RES[1], RES[0])  # normal is +Z
    hit = img.channels["A"] > 0.999
    assert hit.mean() > 0.5 and np.all(cos_o[hit] > 0)
    want = ft_reference(ETA, cos_o) / math.pi
    assert want[hit].max() / want[hit].min() > 1.05, "the view must make F_t vary across the frame"
    for c, name in enumerate("RGB"):
        m = img.channels[f"sss_local.{name}"].astype(np.float64) + img.channels[f"sss_global.{name}"]
        ratio = img.channels[name][hit] / m[hit]
        np.testing.assert_allclose(ratio, want[hit], rtol=2e-6)


def test_centre_radiance_matches_the_closed_form_per_channel(shot):
    img = read_exr(shot["frame"])
    store = open_cloud(str(shot["out"] / "clouds" / "0001"))
    profile = pointsss.profile_from_dict(store.manifest["groups"][0]["profile"])
    total = np.asarray(profile.total_reflectance())
    cos_i = math.cos(math.radians(TILT_DEG))
    e = INTENSITY * np.asarray(LIGHT_COLOUR) * cos_i * ft_reference(ETA, cos_i)
    from pxr import Usd

    cam = resolve_camera(Usd.Stage.Open(shot["stage"]), 1.0, CAMERA, RES)
    cx, cy = RES[0] // 2, RES[1] // 2
    _, d = cam.rays_through(np.array([cx + 0.5]), np.array([cy + 0.5]))
    d = np.asarray(d, np.float64)[0]
    cos_o = -d[2] / np.linalg.norm(d)
    want = ft_reference(ETA, cos_o) / math.pi * total * e
    got = np.array([img.channels[n][cy, cx] for n in "RGB"], np.float64)
    np.testing.assert_allclose(got, want, rtol=0.01)
    # the channels keep the light's order: a swap of R and G would fail here
    assert got[0] > got[1] > got[2]
