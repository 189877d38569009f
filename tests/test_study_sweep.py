"""`pointsss study`: the speed-against-error sweep on a tiny shadow-edge stage, through the real pipeline."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Sdf, UsdGeom, UsdRender

from pointsss.cli.main import main as cli_main
from pointsss.errors import InputError
from pointsss.schema import validate
from pointsss.stats.study import (error_summary, flicker, pareto_front, parse_float_list, relative_errors,
                                  sweep_settings, verdict)
from scenes import add_camera, add_distant_light, add_plane, add_sss_material, make_stage

RES = (40, 30)


def _tiny_stage(path: Path) -> str:
    """A 24-unit SSS plane (mm-scale skin1 in metres: mfp about 0.4 to 2 units), half shadowed by an occluder
    above an orthographic camera that sees 8 x 6 units around the edge."""
    stage = make_stage(path, meters_per_unit=0.001)  # millimetres: skin1's mean free paths are 0.7 to 3.7 units
    skin = add_sss_material(stage, "/World/Looks/Skin", "physical", eta=1.3)
    add_plane(stage, "/World/Plane", 30.0, 4, material=skin)
    blocker = add_sss_material(stage, "/World/Looks/Blocker", "plain")
    add_plane(stage, "/World/Occluder", (30.0, 30.0), 1, center=(-15.0, 0.0, 60.0), material=blocker)
    add_distant_light(stage, "/World/Sun", intensity=1.0)
    cam = add_camera(stage, "/World/Camera", position=(0.0, 0.0, 30.0), projection="orthographic",
                     horizontal_aperture=100.0, vertical_aperture=75.0)
    settings = UsdRender.Settings.Define(stage, "/Render/Settings")
    settings.CreateCameraRel().SetTargets([cam.GetPath()])
    settings.CreateResolutionAttr(Gf.Vec2i(*RES))
    stage.SetMetadata("renderSettingsPrimPath", "/Render/Settings")
    stage.GetRootLayer().Save()
    return str(path)


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, str]:
    import subprocess
    import sys

    root = tmp_path_factory.mktemp("study")
    stage = _tiny_stage(root / "edge.usda")
    out = root / "study"
    # Through the installed script, so that the verdict line is checked where a user reads it.
    exe = Path(sys.executable).with_name("pointsss")
    proc = subprocess.run([str(exe), "study", stage, "--frame", "1", "--frames", "1-2", "--out", str(out),
                           "--spacing", "1.0", "--reference-density", "12", "--densities", "1,1/4,1/12",
                           "--disk-scales", "2", "--reference-max-solid-angle", "0.01"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, json.loads((out / "study.json").read_text()), proc.stdout


def _by_label(record: dict) -> dict[str, dict]:
    return {r["label"]: r for r in record["settings"]}


def test_study_record_is_a_valid_study_1(study) -> None:
    out, record, _ = study
    validate(record, "Study", what="study.json")
    assert record["frames"] == [1.0, 2.0]
    assert record["reference"]["density_factor"] == 12
    assert record["reference"]["base_spacing"] == pytest.approx(1.0)
    assert record["reference"]["spacing"] == pytest.approx(1.0 / np.sqrt(12))
    assert [r["label"] for r in record["settings"]] == ["d=1 plain", "d=1 disk s=2", "d=1/4 plain", "d=1/4 disk s=2",
                                                        "d=1/12 plain", "d=1/12 disk s=2"]
    for r in record["settings"]:
        assert r["bytes_on_disk"] > 0 and r["bake_s"] > 0 and r["evaluate_s"] > 0
        assert r["error"]["pixels"] > 0.4 * RES[0] * RES[1]  # the lit half and the bleed across the edge
        assert all((out / p).is_file() for p in r["images"])
    assert any(r["pareto"] for r in record["settings"])


def test_denser_means_lower_error_and_less_flicker(study) -> None:
    _, record, _ = study
    s = _by_label(record)
    # Samples follow the density: 1/4 and 1/12 of the reference's cloud (to sampling rounding).
    assert s["d=1/4 plain"]["samples"] / s["d=1 plain"]["samples"] == pytest.approx(0.25, rel=0.1)
    assert s["d=1/12 plain"]["samples"] / s["d=1 plain"]["samples"] == pytest.approx(1 / 12, rel=0.15)
    for method in ("plain", "disk s=2"):
        rows = [s[f"d={d} {method}"] for d in ("1", "1/4", "1/12")]
        for key in ("rel_rmse", "p99"):
            values = [r["error"][key] for r in rows]
            if method == "plain":
                assert values[0] < values[1] < values[2], (method, key, values)
            else:
                # with the local term corrected at the edge from the light model, the sparse disk images stay
                # near the dense one's error (its floor here), and below the plain method's at their density
                plain = [s[f"d={d} plain"]["error"][key] for d in ("1/4", "1/12")]
                assert values[1] < plain[0] and values[2] < plain[1], (method, key, values, plain)
                # blue-noise clouds (the default sampler) put the sparse edge's samples at random offsets from
                # the shadow edge, where a lattice sits at a fixed one: measured rel_rmse 0.040 / 0.030 / 0.085
                # (seeds 5, 9: 0.042 / 0.034 / 0.069 and 0.038 / 0.046 / 0.058); the stratified sampler gave
                # 0.021 / 0.024 / 0.020
                assert max(values) < 2.5 * values[0], (method, key, values)
        assert rows[0]["flicker"] < rows[2]["flicker"], method
        assert rows[0]["bytes_on_disk"] > rows[1]["bytes_on_disk"] > rows[2]["bytes_on_disk"]
    # Re-sampled every frame, the sparse plain image flickers; the disk correction holds it still.
    assert s["d=1/12 disk s=2"]["flicker"] < 0.5 * s["d=1/12 plain"]["flicker"]


def test_verdict_line_is_printed_with_its_numbers(study) -> None:
    _, record, stdout = study
    v = record["verdict"]
    assert v["disk_setting"] == "d=1/12 disk s=2" and v["plain_setting"] == "d=1 plain"
    assert v["answer"] is (_by_label(record)["d=1/12 disk s=2"]["error"]["rel_rmse"]
                           <= _by_label(record)["d=1 plain"]["error"]["rel_rmse"])
    lines = [ln for ln in stdout.splitlines() if ln.startswith("VERDICT: ")]
    assert lines == [v["text"]]
    disk_rmse = 100 * _by_label(record)["d=1/12 disk s=2"]["error"]["rel_rmse"]
    assert f"relative RMSE {disk_rmse:.2f} %" in lines[0]
    assert ("YES, within" in lines[0]) is v["answer"]
    assert f"flicker {100 * _by_label(record)['d=1/12 disk s=2']['flicker']:.3g} %" in lines[0]
    assert "d=1/12 disk s=2" in stdout and "Rel. RMSE" in stdout  # the table came first


def test_study_html_is_self_contained_with_plot_and_pareto(study) -> None:
    out, record, _ = study
    page = (out / "study.html").read_text()
    assert record["verdict"]["text"].split(":")[0] in page
    assert 'class="plot"' in page and "Pareto" in page and page.count('class="errormap"') == 2
    assert "http://" not in page.replace('xmlns="http://www.w3.org/2000/svg"', "") and "<script" not in page


def test_report_html_includes_a_study_found_under_its_directory(study, tmp_path: Path) -> None:
    import shutil

    from test_report_formats import make_fake_render

    out, _, _ = study
    make_fake_render(tmp_path)
    shutil.copytree(out, tmp_path / "study")
    assert cli_main(["report", str(tmp_path), "--format", "html"]) == 0
    page = (tmp_path / "report.html").read_text()
    assert "Speed against error" in page and "VERDICT" in page


# ------------------------------------------------------------------ the measures themselves


def test_relative_error_measures_on_known_images() -> None:
    ref = np.ones((4, 5, 3))
    img = ref.copy()
    img[0, 0, 0] = 1.5  # one channel of one pixel 50 % off
    mask = np.ones((4, 5), bool)
    e = error_summary(img, ref, mask)
    assert e["max"] == pytest.approx(0.5)
    assert e["rel_rmse"] == pytest.approx(np.sqrt(0.25 / 60))
    assert e["pixels"] == 20
    # A near-black reference pixel is measured against the floor, not divided by ~0.
    ref[1, 1] = 1e-9
    assert relative_errors(ref + 0.001, ref, mask).max() < 0.2


def test_flicker_ignores_pixels_whose_reference_moves() -> None:
    ref0 = np.ones((2, 2, 3))
    ref1 = ref0.copy()
    ref1[0, 0] = 2.0  # the reference itself changes here: excluded
    a = ref0.copy()
    b = ref0 * 1.1
    b[0, 0] = 5.0
    mask = np.ones((2, 2), bool)
    assert flicker([a, b], [ref0, ref1], [mask, mask]) == pytest.approx(0.1)
    assert flicker([a], [ref0], [mask]) is None


def test_pareto_front_and_verdict_rules() -> None:
    assert pareto_front([(1, 5), (2, 3), (3, 4), (4, 1), (2, 3)]) == [True, True, False, True, True]
    rows = []
    for d, disk, rmse in ((1.0, False, 0.02), (1 / 12, False, 0.08), (1 / 12, True, 0.015), (1 / 8, True, 0.012)):
        rows.append({"label": f"{d:g} {disk}", "density": d, "disk": disk, "max_solid_angle": None,
                     "samples": int(1200 * d), "bake_s": 1.0, "evaluate_s": 1.0, "bytes_on_disk": 1000,
                     "error": {"rel_rmse": rmse, "p99": 2 * rmse, "max": 4 * rmse, "pixels": 10}})
    v = verdict(rows)
    assert v["answer"] is True and v["disk_setting"] == f"{1/12:g} True"  # 1/12 is nearer 1/10 than 1/8 (log scale)
    assert v["text"].startswith("VERDICT: at 1/12 the samples (100 points against 1,200)")
    assert "relative RMSE 1.50 %" in v["text"] and "2.00 %" in v["text"] and "YES, within" in v["text"]
    rows[2]["error"]["rel_rmse"] = 0.03
    assert verdict(rows)["answer"] is False and "NO, not within" in verdict(rows)["text"]
    assert verdict(rows[1:])["answer"] is None


def test_bad_sweep_arguments_are_clear_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert parse_float_list("1,0.5,1/12", "--densities") == pytest.approx([1, 0.5, 1 / 12])
    with pytest.raises(InputError, match=r"--densities '1,x': 'x' is not a number"):
        parse_float_list("1,x", "--densities")
    with pytest.raises(InputError, match="above 0"):
        parse_float_list("1,-2", "--disk-scales")
    with pytest.raises(InputError, match="density 2 is above 1"):
        sweep_settings([2.0], None, None)
    assert cli_main(["study", str(tmp_path / "missing.usda"), "--frame", "1", "--out", str(tmp_path / "o")]) == 4
    assert "stage" in capsys.readouterr().err
