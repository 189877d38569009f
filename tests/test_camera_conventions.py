"""USD camera conventions: known world points land on known pixels."""

from __future__ import annotations

import numpy as np
import pytest
from pxr import Gf, Sdf, UsdGeom, UsdRender

from pointsss.errors import InputError, NotFoundError, StageError
from pointsss.scene.camera import (conform_aperture, parse_resolution, parse_tiles, pixel_samples,
                                   resolve_camera, tile_window)
from scenes import add_camera, make_stage


def _stage_with_camera(**kw):
    stage = make_stage(None)
    add_camera(stage, "/World/Camera", **kw)
    return stage


def test_perspective_known_point_projects_to_known_pixel():
    # 50 mm lens, 36 x 24 back, 10 units away: the frame is 7.2 x 4.8 units.
    stage = _stage_with_camera(position=(0.0, 0.0, 10.0))
    cam = resolve_camera(stage, 0.0, "/World/Camera", "36x24")
    px, depth = cam.project(np.array([[0.0, 0.0, 0.0], [1.8, 1.2, 0.0], [-3.6, -2.4, 0.0]]))
    np.testing.assert_allclose(px, [[18.0, 12.0], [27.0, 6.0], [0.0, 24.0]], atol=1e-9)
    np.testing.assert_allclose(depth, [10.0, 10.0, 10.0])


def test_aperture_offsets_shift_the_image():
    # horizontalApertureOffset +3.6 tenths moves the window right by a tenth
    # of its width: the world origin moves 10 % of the image to the left.
    stage = _stage_with_camera(position=(0.0, 0.0, 10.0))
    UsdGeom.Camera(stage.GetPrimAtPath("/World/Camera")).CreateHorizontalApertureOffsetAttr(3.6)
    UsdGeom.Camera(stage.GetPrimAtPath("/World/Camera")).CreateVerticalApertureOffsetAttr(-2.4)
    cam = resolve_camera(stage, 0.0, "/World/Camera", (360, 240))
    px, _ = cam.project(np.array([[0.0, 0.0, 0.0]]))
    np.testing.assert_allclose(px, [[144.0, 96.0]], atol=1e-9)


def test_projection_matches_gf_frustum_for_a_rotated_offset_camera():
    stage = _stage_with_camera(position=(3.0, -2.0, 7.0), direction=(-0.3, 0.2, -1.0), focal_length=35.0,
                               horizontal_aperture=30.0, vertical_aperture=20.0)
    prim = stage.GetPrimAtPath("/World/Camera")
    UsdGeom.Camera(prim).CreateHorizontalApertureOffsetAttr(2.0)
    UsdGeom.Camera(prim).CreateVerticalApertureOffsetAttr(-1.5)
    cam = resolve_camera(stage, 0.0, "/World/Camera", (300, 200))
    frustum = UsdGeom.Camera(prim).GetCamera(0.0).frustum
    m = frustum.ComputeViewMatrix() * frustum.ComputeProjectionMatrix()
    rng = np.random.default_rng(3)
    pts = rng.uniform(-2, 2, (20, 3)) * [1, 1, 0.2]
    want = []
    for p in pts:
        ndc = m.Transform(Gf.Vec3d(*p))
        want.append([(ndc[0] + 1) * 0.5 * 300, (1 - ndc[1]) * 0.5 * 200])
    got, _ = cam.project(pts)
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_orthographic_window_is_aperture_in_tenths_of_a_unit():
    # 100 x 50 tenths = a 10 x 5 unit window, whatever the distance.
    stage = _stage_with_camera(position=(1.0, 0.0, 50.0), projection="orthographic",
                               horizontal_aperture=100.0, vertical_aperture=50.0)
    cam = resolve_camera(stage, 0.0, "/World/Camera", "200x100")
    px, depth = cam.project(np.array([[1.0, 0.0, 0.0], [3.5, 1.25, -5.0], [-4.0, -2.5, 3.0]]))
    np.testing.assert_allclose(px, [[100.0, 50.0], [150.0, 25.0], [0.0, 100.0]], atol=1e-9)
    np.testing.assert_allclose(depth, [50.0, 55.0, 47.0])
    o, d, _, _ = cam.generate_rays((100, 50, 101, 51), 1)
    np.testing.assert_allclose(d, [[0.0, 0.0, -1.0]], atol=1e-12)
    np.testing.assert_allclose(o[0, :2], [1.0 + 0.025, 0.0 - 0.025], atol=1e-12)  # pixel centre, pixels 0.05 wide


def test_rays_pass_through_the_pixels_they_belong_to():
    stage = _stage_with_camera(position=(0.5, 0.2, 6.0), direction=(0.1, 0.0, -1.0))
    cam = resolve_camera(stage, 0.0, "/World/Camera", (48, 32))
    o, d, pix, w = cam.generate_rays((5, 3, 13, 9), spp=4)
    assert len(o) == 8 * 6 * 4 and np.allclose(w, 0.25)
    far = o + 3.0 * d
    xy, depth = cam.project(far)
    assert (depth > 0).all()
    col = 5 + pix % 8
    row = 3 + pix // 8
    assert np.all(np.floor(xy[:, 0]) == col) and np.all(np.floor(xy[:, 1]) == row)


def test_render_settings_camera_resolution_and_expand_aperture():
    stage = _stage_with_camera(position=(0.0, 0.0, 10.0))
    rs = UsdRender.Settings.Define(stage, "/Render/Settings")
    rs.CreateCameraRel().SetTargets([Sdf.Path("/World/Camera")])
    rs.CreateResolutionAttr(Gf.Vec2i(64, 32))
    stage.SetMetadata("renderSettingsPrimPath", "/Render/Settings")
    cam = resolve_camera(stage, 0.0)
    assert cam.resolution == (64, 32)
    # 36x24 back, 2:1 image: expandAperture widens it to 48x24.
    assert cam.aperture == pytest.approx((48.0, 24.0))
    px, _ = cam.project(np.array([[2.4, 1.2, 0.0]]))  # 10·24/50/2 = 2.4 half height
    np.testing.assert_allclose(px, [[32.0 + 2.4 / 4.8 * 32.0, 8.0]], atol=1e-9)
    # an explicit resolution overrides the settings
    assert resolve_camera(stage, 0.0, resolution="10x10").resolution == (10, 10)


def test_conform_policies():
    assert conform_aperture((36, 24), (100, 100), 1.0, "expandAperture")[0] == pytest.approx((36, 36))
    assert conform_aperture((36, 24), (100, 100), 1.0, "cropAperture")[0] == pytest.approx((24, 24))
    assert conform_aperture((36, 24), (200, 100), 1.0, "adjustApertureHeight")[0] == pytest.approx((36, 18))
    assert conform_aperture((36, 24), (200, 100), 1.0, "adjustApertureWidth")[0] == pytest.approx((48, 24))
    assert conform_aperture((36, 24), (100, 100), 1.0, "adjustPixelAspectRatio")[1] == pytest.approx(1.5)
    with pytest.raises(InputError, match="aspectRatioConformPolicy"):
        conform_aperture((36, 24), (10, 10), 1.0, "stretch")


def test_in_frustum_with_margin():
    stage = _stage_with_camera(position=(0.0, 0.0, 10.0))
    cam = resolve_camera(stage, 0.0, "/World/Camera", (36, 24))
    pts = np.array([[0, 0, 0], [3.5, 0, 0], [3.7, 0, 0], [0, 0, 20], [0, 0, 9.95]], float)
    assert cam.in_frustum(pts).tolist() == [True, True, False, False, False]
    assert cam.in_frustum(pts, margin=0.2).tolist() == [True, True, True, False, True]


def test_tile_windows_cover_the_frame_once():
    w, h = 37, 23
    seen = np.zeros((h, w), int)
    for i in range(3 * 2):
        x0, y0, x1, y1 = tile_window(i, (3, 2), (w, h))
        seen[y0:y1, x0:x1] += 1
    assert (seen == 1).all()
    assert tile_window(0, (3, 2), (w, h)) == (0, 0, 12, 11)
    assert tile_window(5, (3, 2), (w, h)) == (24, 11, 37, 23)  # row-major from the top-left
    with pytest.raises(InputError, match="tile index 6 is out of range.*0 to 5"):
        tile_window(6, (3, 2), (w, h))
    with pytest.raises(InputError, match="out of range"):
        tile_window(-1, (3, 2), (w, h))


def test_pixel_samples_are_stratified_and_independent_of_the_tile():
    s = pixel_samples(np.arange(50), 4)
    cells = np.floor(s * 2).astype(int)
    for p in range(50):
        assert sorted(map(tuple, cells[p])) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    s3 = pixel_samples(np.arange(50), 3)  # N-rooks: one sample per third in x and in y
    assert all(sorted(np.floor(s3[p, :, a] * 3).astype(int)) == [0, 1, 2] for p in range(50) for a in (0, 1))
    stage = _stage_with_camera()
    cam = resolve_camera(stage, 0.0, "/World/Camera", (16, 16))
    o1, d1, p1, _ = cam.generate_rays((0, 0, 16, 16), 5)
    o2, d2, p2, _ = cam.generate_rays((4, 8, 12, 16), 5)
    full = d1.reshape(16, 16, 5, 3)[8:16, 4:12].reshape(-1, 3)
    np.testing.assert_array_equal(full, d2)


def test_camera_and_resolution_errors():
    stage = _stage_with_camera()
    UsdGeom.Camera.Define(stage, "/World/Witness")  # one camera alone would be used (no render settings)
    with pytest.raises(InputError, match="--camera"):
        resolve_camera(stage, 0.0, None, "10x10")
    with pytest.raises(InputError, match="--resolution"):
        resolve_camera(stage, 0.0, "/World/Camera", None)
    with pytest.raises(NotFoundError, match="/World/Nope"):
        resolve_camera(stage, 0.0, "/World/Nope", "10x10")
    with pytest.raises(StageError, match="not a UsdGeom.Camera"):
        resolve_camera(stage, 0.0, "/World", "10x10")
    with pytest.raises(InputError, match="WIDTHxHEIGHT"):
        parse_resolution("wide")
    with pytest.raises(InputError, match="COLUMNSxROWS"):
        parse_tiles("2by2")
    with pytest.raises(InputError, match="does not fit"):
        tile_window(0, (20, 1), (10, 10))


def test_orthographic_aperture_offsets_are_tenths_of_a_unit():
    # a 20-tenth (2 unit) horizontal offset on a 10-unit-wide window moves the
    # image's centre 2 units right: the world point under the old centre
    # lands 20 % of the width left of the new centre
    stage = _stage_with_camera(position=(0.0, 0.0, 50.0), projection="orthographic",
                               horizontal_aperture=100.0, vertical_aperture=50.0)
    cam_prim = UsdGeom.Camera(stage.GetPrimAtPath("/World/Camera"))
    cam_prim.CreateHorizontalApertureOffsetAttr(20.0)
    cam_prim.CreateVerticalApertureOffsetAttr(-5.0)
    cam = resolve_camera(stage, 0.0, "/World/Camera", "200x100")
    px, _ = cam.project(np.array([[0.0, 0.0, 0.0], [2.0, -0.5, 0.0]]))
    np.testing.assert_allclose(px, [[60.0, 40.0], [100.0, 50.0]], atol=1e-9)
    o, d, _, _ = cam.generate_rays((100, 50, 101, 51), 1)
    np.testing.assert_allclose(o[0, :2], [2.025, -0.525], atol=1e-12)
