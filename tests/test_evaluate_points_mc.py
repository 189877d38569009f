"""EvaluatePoints' radiance of an mc material is evaluate_tile's: the exit factor and the reflection factor
kappa of each point's own light (pointsss.hfunction), through the one shading function both use
(pointsss.evaluate.shading.point_radiance). A plane lit and seen obliquely (kappa 1 to 1.2 there), sent
through a real evaluate server on loopback at the tile's own shading points with the light the tile gives
them, comes back as the tile's pixels; without the exact-reflection irradiance it does not."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pointsss.errors import InputError

RES = (12, 8)
CAM = "/World/Camera"
TOKEN = "points-mc-token"
VIEW_DEG = 70.0
LIGHT_DEG = 60.0
ETA = 1.0  # the mc profile is tabulated for eta 1


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    """The oblique mc plane baked, its tile evaluated in-process, and the tile's shading points with the
    light the tile gave them: a dict of the arrays EvaluatePoints takes and the tile's pixels."""
    from pointsss import bake
    from pointsss.cloud.store import open_cloud
    from pointsss.evaluate import evaluate_tile
    from pointsss.evaluate.exr import read_exr
    from pointsss.evaluate.shading import profile_incidence
    from pointsss.lighting import LightRig
    from pointsss.profiles import profile_from_dict
    from pointsss.scene import open_stage
    from pointsss.validate import check_shot
    from scenes import add_camera, add_distant_light, add_plane, add_sss_material, make_stage

    root = tmp_path_factory.mktemp("points-mc")
    path = root / "shot.usda"
    stage = make_stage(path)
    mat = add_sss_material(stage, "/World/Looks/SSS", "standard_surface", color=(0.8, 0.5, 0.3),
                           radius=(1.0, 0.5, 0.25), scale=0.04, eta=ETA, profile="mc")
    add_plane(stage, "/World/Plane", 12.0, 1, material=mat)
    t = math.radians(LIGHT_DEG)
    add_distant_light(stage, "/World/Sun", direction=(math.sin(t), 0.0, -math.cos(t)), intensity=2.0)
    v = math.radians(VIEW_DEG)
    add_camera(stage, CAM, position=(10.0 * math.sin(v), 0.0, 10.0 * math.cos(v)),
               direction=(-math.sin(v), 0.0, -math.cos(v)), projection="orthographic",
               horizontal_aperture=18.0, vertical_aperture=12.0)
    stage.GetRootLayer().Save()
    bake(str(path), 1, str(root / "cloud"), spacing=0.04, camera=CAM, resolution=RES)
    evaluate_tile(str(path), 1, root / "cloud", 0, (1, 1), root / "tile.exr", camera=CAM, resolution=RES,
                  edge_samples=0, time_metadata=False)
    img = read_exr(root / "tile.exr").channels
    pixels = np.stack([img[c] for c in "RGB"], -1).reshape(-1, 3)

    # the tile's shading points: its camera rays (one a pixel, in pixel order) on the plane z = 0
    opened = open_stage(str(path))
    origins, dirs, _, _ = check_shot(opened, [1.0], camera=CAM, resolution=RES).camera.generate_rays(None, 1)
    pos = origins + (-origins[:, 2] / dirs[:, 2])[:, None] * dirs
    m = len(pos)
    nrm = np.tile(np.float32([0.0, 0.0, 1.0]), (m, 1))
    to_eye = -dirs
    group = open_cloud(str(root / "cloud")).manifest["groups"][0]
    albedo = np.tile(profile_incidence(profile_from_dict(group["profile"])), (m, 1))
    rig = LightRig.from_stage(opened, 1.0)  # a lone plane: nothing shadows it
    cos = np.clip(np.einsum("ij,ij->i", nrm.astype(np.float64), to_eye), 0.0, 1.0)
    return {"root": root, "cloud": root / "cloud", "pixels": pixels, "pos": pos, "nrm": nrm,
            "dirs": to_eye.astype(np.float32), "groups": np.full(m, group["id"], np.int32),
            "albedo": albedo, "E": rig.irradiance(pos, nrm, ETA, incidence_albedo=albedo),
            "E_exact": rig.irradiance(pos, nrm, ETA, incidence_albedo=albedo, exit_cosine=cos)}


@pytest.fixture(scope="module")
def client(shot):
    from pointsss.services.client import EvaluateClient
    from pointsss.services.local import spawn

    with spawn("evaluate", roots=[shot["root"]], token=TOKEN) as server, \
            EvaluateClient(server.address, token=TOKEN) as evaluate:
        yield evaluate


def _radiance(client, shot, **kwargs) -> np.ndarray:
    return client.evaluate_points(shot["cloud"], shot["pos"], shot["nrm"], shot["E"], shot["groups"],
                                  quantity="radiance", directions=shot["dirs"], **kwargs)


def test_evaluate_points_gives_the_tiles_mc_radiance(shot, client):
    got = _radiance(client, shot, exact_irradiance=shot["E_exact"])
    assert shot["pixels"].min() > 0
    np.testing.assert_allclose(got, shot["pixels"], rtol=1e-6)  # the EXR holds float32


def test_without_the_exact_irradiance_the_reflection_factor_is_one(shot, client):
    from pointsss.evaluate.shading import reflection_weights

    plain, exact = _radiance(client, shot), _radiance(client, shot, exact_irradiance=shot["E_exact"])
    assert (shot["pixels"] / plain).max() > 1.05  # the factor this light and view give, which the tile takes
    exitance = client.evaluate_points(shot["cloud"], shot["pos"], shot["nrm"], shot["E"], shot["groups"])
    np.testing.assert_allclose(exact / plain, reflection_weights(shot["E"], shot["E_exact"], shot["albedo"],
                                                                 exitance), rtol=1e-6)


@pytest.mark.parametrize("case, match", [
    ("exitance", "exact_irradiance weights the radiance of an mc group: it needs quantity radiance"),
    ("shape", "exact_irradiance"),
    ("negative", r"exact_irradiance\[3\] = .* is not finite and non-negative"),
    ("nan", r"exact_irradiance\[0\] = .* is not finite and non-negative"),
])
def test_a_bad_exact_irradiance_is_refused(shot, client, case, match):
    exact = np.array(shot["E_exact"], np.float32)
    kwargs = {"quantity": "radiance", "directions": shot["dirs"]}
    if case == "exitance":
        kwargs = {}
    elif case == "shape":
        exact = exact[:-1]
    elif case == "negative":
        exact[3, 1] = -1.0
    else:
        exact[0, 0] = np.nan
    with pytest.raises(InputError, match=match):
        client.evaluate_points(shot["cloud"], shot["pos"], shot["nrm"], shot["E"], shot["groups"],
                               exact_irradiance=exact, **kwargs)
