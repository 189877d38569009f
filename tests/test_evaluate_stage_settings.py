"""The evaluation reads the stage as the bake did: variant overrides, subdivision."""

from __future__ import annotations

import numpy as np
import OpenImageIO as oiio

import pointsss
from scenes import make_variant_shot


def _rgba(path) -> np.ndarray:
    buf = oiio.ImageBuf(str(path))
    return buf.get_pixels(oiio.FLOAT)[..., :4]


def test_variant_override_of_the_bake_is_used_by_the_evaluation(tmp_path):
    # authored: "small"; the bake overrides to "big"; a second shot authors "big" outright
    shot = make_variant_shot(tmp_path / "a", selection="small")
    reference = make_variant_shot(tmp_path / "b", selection="big")
    images = []
    for stage, variants in ((shot, {"size": "big"}), (reference, None)):
        cloud = tmp_path / f"cloud_{len(images)}"
        pointsss.bake(stage, 1, cloud, spacing=0.1, variants=variants)
        out = tmp_path / f"tile_{len(images)}.exr"
        pointsss.evaluate_tile(stage, 1, cloud, 0, (1, 1), out, camera="/World/Camera", resolution=(48, 32),
                               time_metadata=False)
        images.append(_rgba(out))
    overridden, authored_big = images
    covered = overridden[..., 3] > 0
    # the big plane (4 units) covers far more of the frame than the small one (1 unit) would
    assert covered.sum() > 4 * 16
    np.testing.assert_array_equal(overridden, authored_big)
    assert np.all(overridden[covered][:, :3] > 0)


def test_subsurface_weight_scales_the_radiance_not_the_exitance_layers(tmp_path):
    from scenes import make_plane_stage

    images = {}
    for w in (1.0, 0.5):
        stage = make_plane_stage(tmp_path / f"w{w}.usda", size=6.0, material_kwargs={"weight": w})
        cloud = tmp_path / f"cloud{w}"
        pointsss.bake(stage, 1, cloud, spacing=0.1)
        out = tmp_path / f"tile{w}.exr"
        pointsss.evaluate_tile(stage, 1, cloud, 0, (1, 1), out, camera="/World/Camera", resolution=(24, 16),
                               time_metadata=False)
        buf = oiio.ImageBuf(str(out))
        names = list(buf.spec().channelnames)
        px = buf.get_pixels(oiio.FLOAT)
        images[w] = (px[..., :3], px[..., names.index("sss_local.R")])
    full, half = images[1.0], images[0.5]
    assert full[0].max() > 0
    np.testing.assert_allclose(half[0], 0.5 * full[0], rtol=1e-6, atol=1e-12)
    np.testing.assert_array_equal(half[1], full[1])
