"""Tile EXRs and their assembly: windows, channels, metadata, and the errors."""

from __future__ import annotations

import json

import numpy as np
import OpenImageIO as oiio
import pytest

from pointsss.cli.main import main as cli_main
from pointsss.errors import NotFoundError, OutputError
from pointsss.evaluate.assemble import AssembleError, assemble
from pointsss.evaluate.exr import CHANNELS, read_exr, write_exr
from pointsss.scene.camera import tile_window

W, H = 32, 24


def _frame_planes(seed=0):
    rng = np.random.default_rng(seed)
    # values above half float's 65504 must survive
    return {name: (rng.random((H, W)) * 1e6).astype(np.float32) for name in CHANNELS}


def _meta(**over):
    meta = {"version": "0.1.0", "manifest_id": "abc", "frame": "1001", "stage": "shot.usda",
            "settings": json.dumps({"spp": 1}), "camera": "/World/Camera"}
    meta.update(over)
    return meta


def _write_tiles(tmp_path, planes, tiles=(2, 2), meta=None, skip=(), name="tile"):
    paths = []
    for i in range(tiles[0] * tiles[1]):
        if i in skip:
            continue
        x0, y0, x1, y1 = tile_window(i, tiles, (W, H))
        m = dict(meta or _meta())
        m["tile"] = json.dumps({"index": i, "tiles": list(tiles), "window": [x0, y0, x1, y1]})
        m["time_s"] = 0.5 + i
        p = tmp_path / f"{name}.{i}.exr"
        write_exr(p, {k: v[y0:y1, x0:x1] for k, v in planes.items()}, (x0, y0, x1, y1), (W, H), m)
        paths.append(p)
    return paths


def test_tile_exr_windows_channels_and_metadata_in_any_reader(tmp_path):
    planes = _frame_planes()
    (p,) = [q for q in _write_tiles(tmp_path, planes) if q.name == "tile.3.exr"]
    inp = oiio.ImageInput.open(str(p))
    spec = inp.spec()
    assert (spec.x, spec.y, spec.width, spec.height) == (16, 12, 16, 12)
    assert (spec.full_x, spec.full_y, spec.full_width, spec.full_height) == (0, 0, W, H)
    assert set(spec.channelnames) == set(CHANNELS)
    assert spec.format == oiio.FLOAT
    assert spec.get_string_attribute("pointsss:manifest_id") == "abc"
    assert spec.get_float_attribute("pointsss:time_s") == pytest.approx(3.5)
    pix = inp.read_image(oiio.FLOAT)
    inp.close()
    names = list(spec.channelnames)
    np.testing.assert_array_equal(pix[..., names.index("sss_irradiance.G")], planes["sss_irradiance.G"][12:, 16:])
    img = read_exr(p)
    assert img.data_window == (16, 12, 32, 24) and img.display == (W, H)
    assert img.channels["R"].max() > 65504  # float, not half


def test_assembled_tiles_equal_the_frame_bit_for_bit(tmp_path):
    planes = _frame_planes(1)
    paths = _write_tiles(tmp_path, planes, tiles=(3, 2))
    st = assemble(list(reversed(paths)), tmp_path / "frame.exr")
    img = read_exr(tmp_path / "frame.exr")
    assert img.data_window == (0, 0, W, H)
    for name in CHANNELS:
        np.testing.assert_array_equal(img.channels[name], planes[name])
    assert json.loads(img.metadata["pointsss:tile_times"]) == [0.5, 1.5, 2.5, 3.5, 4.5, 5.5]
    assert img.metadata["pointsss:manifest_id"] == "abc"
    assert st["kind"] == "assemble" and st["counts"]["tiles"] == 6 and st["counts"]["pixels"] == W * H
    assert (tmp_path / "frame.stats.json").is_file()


def test_assemble_names_missing_tiles(tmp_path):
    paths = _write_tiles(tmp_path, _frame_planes(), tiles=(2, 2), skip=(2,))
    with pytest.raises(AssembleError, match=r"missing.*2x2.*: 2 \[0, 12, 16, 24\]"):
        assemble(paths, tmp_path / "frame.exr")
    assert not (tmp_path / "frame.exr").exists()
    with pytest.raises(NotFoundError, match="nope.exr"):
        assemble([*paths, tmp_path / "nope.exr"], tmp_path / "frame.exr")


def test_assemble_names_overlapping_tiles(tmp_path):
    planes = _frame_planes()
    paths = _write_tiles(tmp_path, planes, tiles=(2, 2))
    extra = tmp_path / "extra.exr"
    write_exr(extra, {k: v[5:10, 5:20] for k, v in planes.items()}, (5, 5, 20, 10), (W, H), _meta())
    with pytest.raises(AssembleError, match=r"tile\.0\.exr.*extra\.exr.*overlap|extra\.exr.*overlap"):
        assemble([*paths, extra], tmp_path / "frame.exr")


def test_assemble_names_mismatched_tiles(tmp_path):
    planes = _frame_planes()
    good = _write_tiles(tmp_path, planes, tiles=(2, 1))
    other = _write_tiles(tmp_path, planes, tiles=(2, 1), meta=_meta(manifest_id="zzz"), name="other")
    with pytest.raises(AssembleError, match=r"other\.1\.exr has manifest_id 'zzz'.*tile\.0\.exr has 'abc'"):
        assemble([good[0], other[1]], tmp_path / "frame.exr")
    frame2 = _write_tiles(tmp_path, planes, tiles=(2, 1), meta=_meta(frame="1002"), name="f2")
    with pytest.raises(AssembleError, match="frame"):
        assemble([good[0], frame2[1]], tmp_path / "frame.exr")
    # a different display window
    small = tmp_path / "small.exr"
    write_exr(small, {k: v[:, 16:] for k, v in planes.items()}, (16, 0, 32, 24), (40, 24), _meta())
    with pytest.raises(AssembleError, match="40x24 frame"):
        assemble([good[0], small], tmp_path / "frame.exr")
    # different channels
    fewer = tmp_path / "fewer.exr"
    write_exr(fewer, {k: planes[k][:, 16:] for k in ("R", "G", "B", "A")}, (16, 0, 32, 24), (W, H), _meta())
    with pytest.raises(AssembleError, match="channels"):
        assemble([good[0], fewer], tmp_path / "frame.exr")


def test_assemble_through_the_cli_exits_non_zero_with_one_line(tmp_path, capsys):
    paths = _write_tiles(tmp_path, _frame_planes(), tiles=(2, 2), skip=(1,))
    code = cli_main(["assemble", *map(str, paths), "--out", str(tmp_path / "f.exr")])
    err = capsys.readouterr().err
    assert code != 0 and "missing" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    full = _write_tiles(tmp_path, _frame_planes(), tiles=(2, 2), name="ok")
    assert cli_main(["assemble", *map(str, full), "--out", str(tmp_path / "f.exr")]) == 0
    assert (tmp_path / "f.exr").is_file()


def test_unwritable_output_is_a_clear_error(tmp_path):
    planes = _frame_planes()
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    with pytest.raises(OutputError, match="cannot write"):
        write_exr(blocker / "x.exr", {"R": planes["R"]}, (0, 0, W, H), (W, H))
    with pytest.raises(OutputError, match="directory"):
        write_exr(tmp_path, {"R": planes["R"]}, (0, 0, W, H), (W, H))


def test_same_pixels_and_metadata_give_the_same_bytes(tmp_path):
    planes = _frame_planes(4)
    a, b = tmp_path / "a.exr", tmp_path / "b.exr"
    write_exr(a, planes, (0, 0, W, H), (W, H), _meta())
    write_exr(b, planes, (0, 0, W, H), (W, H), _meta())
    assert a.read_bytes() == b.read_bytes()
