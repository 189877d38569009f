"""The shipped analytic examples render through the whole pipeline and match their closed forms."""

from __future__ import annotations

import io
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from script_module import load_script

from pointsss.shot.render import render
from pointsss.stats.images import read_exr_channels
from pointsss.stats.report import build_report
from pointsss.stats.report_format import render_table

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
NAMES = ("lit_plane", "shadow_edge", "sphere", "multi_group")


def _generator():
    return load_script(EXAMPLES / "make_examples.py", "make_examples")


def test_committed_examples_are_what_the_generator_writes(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, str(EXAMPLES / "make_examples.py"), "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    for name in NAMES:
        assert (tmp_path / f"{name}.usda").read_text() == (EXAMPLES / f"{name}.usda").read_text(), (
            f"examples/{name}.usda is stale: re-run examples/make_examples.py")


def test_each_example_has_render_settings_and_units() -> None:
    from pxr import Usd, UsdGeom, UsdRender

    for name in NAMES:
        stage = Usd.Stage.Open(str(EXAMPLES / f"{name}.usda"))
        assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.01)
        settings = UsdRender.Settings(stage.GetPrimAtPath(stage.GetMetadata("renderSettingsPrimPath")))
        assert tuple(settings.GetResolutionAttr().Get()) == (160, 120)
        cams = settings.GetCameraRel().GetForwardedTargets()
        assert len(cams) == 1 and stage.GetPrimAtPath(cams[0]).IsA(UsdGeom.Camera)


def test_closed_form_matches_an_independent_quadrature() -> None:
    """The generator's dipole total reflectance against numerical integration of Rd (JMLH 2001)."""
    from scipy.integrate import quad

    mx = _generator()
    sa, ss, eta = np.array(mx.SKIN1["sigma_a"]), np.array(mx.SKIN1["sigma_s_prime"]), mx.SKIN_ETA
    closed = mx.dipole_total_reflectance(sa, ss, eta)
    fdr = -1.440 / eta**2 + 0.710 / eta + 0.668 + 0.0636 * eta
    a = (1 + fdr) / (1 - fdr)
    for c in range(3):
        st = sa[c] + ss[c]
        alpha_p, s_tr = ss[c] / st, math.sqrt(3 * sa[c] * st)
        zr, zv = 1 / st, (1 / st) * (1 + 4 * a / 3)

        def rd(r: float) -> float:
            dr, dv = math.hypot(r, zr), math.hypot(r, zv)
            return alpha_p / (4 * math.pi) * (zr * (1 + s_tr * dr) * math.exp(-s_tr * dr) / dr**3
                                              + zv * (1 + s_tr * dv) * math.exp(-s_tr * dv) / dv**3)

        total, _ = quad(lambda r: rd(r) * 2 * math.pi * r, 0, math.inf, limit=400)
        assert total == pytest.approx(closed[c], rel=1e-6)


def _render(name: str, out: Path) -> tuple[Path, np.ndarray]:
    frames = render(str(EXAMPLES / f"{name}.usda"), "1", out, tiles=(2, 2))
    assert frames == [out / f"{name}.0001.exr"]
    rgba, _ = read_exr_channels(frames[0], ("R", "G", "B", "A"))
    return frames[0], rgba


@pytest.mark.parametrize("name", ["lit_plane", "shadow_edge"])
def test_plane_examples_match_their_closed_form(name: str, tmp_path: Path) -> None:
    _render(name, tmp_path)
    report = build_report(tmp_path)
    (check,) = report["checks"]
    assert check["max_relative_error"] < 0.005, check  # measured: 0.14 %
    text = render_table(report, rich_terminal=False, file=io.StringIO())
    assert "closed form check" in text and "measured" in text
    if name == "lit_plane":
        # The HTML report of a real render: a thumbnail and the sss_nodes heat map from the frame EXR.
        from pointsss.stats.report_format import frame_images

        (images,) = frame_images(report, tmp_path)
        assert images["thumbnail"] and images["heat_map"] and images["notes"] == []
        # The lit plane is uniform: every pixel, not only the window's mean, is the closed form.
        rgba, _ = read_exr_channels(tmp_path / f"{name}.0001.exr", ("R", "G", "B", "A"))
        rel = np.abs(rgba[..., :3] / np.asarray(check["closed_form"]) - 1.0)
        assert float(np.percentile(rel, 99)) < 0.01  # measured: 0.62 %


def test_shadow_edge_falls_across_the_edge(tmp_path: Path) -> None:
    _, rgba = _render("shadow_edge", tmp_path)
    red = rgba[40:80, :, 0].mean(axis=0)  # a band of rows, per column; the edge x = 0 is column 80
    lit = red[-10:].mean()
    assert red[:10].max() < 1e-3 * lit  # deep in the shadow: no light arrives from 6 cm away
    # Light bleeds into the shadow: just inside, the radiance is well above 0 and below the lit level.
    assert 0.05 * lit < red[78] < 0.6 * lit
    # Across the edge the radiance rises monotonically (allowing sampling noise).
    assert np.all(np.diff(red[60:100]) > -0.01 * lit)


def test_sphere_lit_from_one_side_bleeds_past_the_terminator(tmp_path: Path) -> None:
    _, rgba = _render("sphere", tmp_path)
    row = rgba[60, :, :3]
    covered = rgba[60, :, 3] > 0.99
    cols = np.nonzero(covered)[0]
    assert cols.size > 40  # the sphere fills a good part of the row
    centre = 80  # the terminator of a sun along -x, seen from -y, is the middle column
    lit = row[centre + 5: cols.max() - 5].mean(axis=0)
    unlit = row[cols.min() + 2: centre - 15].mean(axis=0)
    assert np.all(lit > 20 * np.maximum(unlit, 1e-12))
    # Subsurface light crosses the terminator: 4 columns (about 1 red mean free path) into the dark side the
    # red still glows at several % of the radiance 4 columns on the lit side; blue, with a 5x shorter mfp, barely.
    bleed = row[centre - 4] / row[centre + 4]
    assert bleed[0] > 0.02
    assert bleed[0] > 10 * bleed[2]
    # a smooth rise, no step at the terminator: no column darker than the one before it by more than 0.1 % of
    # the row's peak (measured: one column 15 into the dark side 5e-4 of the peak below its neighbour, where a
    # disk per channel and the step model meet the terminator band's edge)
    red = row[centre - 15: centre + 15, 0]
    assert np.all(np.diff(red) > -1e-3 * float(row[:, 0].max()))
    assert red[-1] > 100 * red[0]


def test_multi_group_bakes_each_group_apart(tmp_path: Path) -> None:
    from pointsss.cloud.store import open_cloud

    _, rgba = _render("multi_group", tmp_path)
    manifest = open_cloud(tmp_path / "clouds" / "0001").manifest
    names = sorted(g["name"] for g in manifest["groups"])
    assert names == ["/World/Ball", "/World/Floor", "skin"]
    assert float(rgba[..., :3].max()) > 0
    report = build_report(tmp_path)
    assert report["rows"][0]["samples"] == manifest["counts"]["points"]
