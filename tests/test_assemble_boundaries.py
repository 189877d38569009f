"""The assembler's coverage rule at its boundary: tiles that exactly abut make
a frame; tiles overlapping by a single row or column, or leaving a one-pixel
gap, do not."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pointsss.evaluate.assemble import AssembleError, assemble
from pointsss.evaluate.exr import CHANNELS, read_exr, write_exr

W, H = 32, 24


def _planes():
    rng = np.random.default_rng(7)
    return {name: rng.random((H, W)).astype(np.float32) for name in CHANNELS}


def _tile(tmp_path, planes, name, window):
    x0, y0, x1, y1 = window
    meta = {"version": "0.1.0", "manifest_id": "abc", "frame": "1", "stage": "shot.usda",
            "settings": json.dumps({"spp": 1}), "camera": "/World/Camera",
            "tile": json.dumps({"window": list(window)})}
    path = tmp_path / f"{name}.exr"
    write_exr(path, {k: v[y0:y1, x0:x1] for k, v in planes.items()}, window, (W, H), meta)
    return path


@pytest.mark.parametrize("split", ["columns", "rows"])
def test_tiles_that_exactly_abut_assemble_to_the_frame(tmp_path, split):
    planes = _planes()
    if split == "columns":
        windows = [(0, 0, 16, H), (16, 0, W, H)]
    else:
        windows = [(0, 0, W, 11), (0, 11, W, H)]
    paths = [_tile(tmp_path, planes, f"t{i}", w) for i, w in enumerate(windows)]
    assemble(paths, tmp_path / "frame.exr", time_metadata=False)
    frame = read_exr(tmp_path / "frame.exr")
    for name in CHANNELS:
        np.testing.assert_array_equal(frame.channels[name], planes[name])


@pytest.mark.parametrize("windows", [
    [(0, 0, 17, H), (16, 0, W, H)],          # one column shared
    [(0, 0, W, 12), (0, 11, W, H)],          # one row shared
    [(0, 0, 16, 12), (15, 11, W, H), (0, 12, 15, H), (16, 0, W, 11)],  # one corner pixel shared
], ids=["one-column", "one-row", "one-pixel"])
def test_tiles_overlapping_by_one_pixel_fail_naming_both(tmp_path, windows):
    planes = _planes()
    paths = [_tile(tmp_path, planes, f"t{i}", w) for i, w in enumerate(windows)]
    with pytest.raises(AssembleError, match=r"overlap"):
        assemble(paths, tmp_path / "frame.exr")
    assert not (tmp_path / "frame.exr").exists()


@pytest.mark.parametrize("windows", [
    [(0, 0, 15, H), (16, 0, W, H)],          # one column missing
    [(0, 0, W, 11), (0, 12, W, H)],          # one row missing
], ids=["one-column", "one-row"])
def test_tiles_with_a_one_pixel_gap_fail_naming_the_gap(tmp_path, windows):
    planes = _planes()
    paths = [_tile(tmp_path, planes, f"t{i}", w) for i, w in enumerate(windows)]
    with pytest.raises(AssembleError, match=r"uncovered"):
        assemble(paths, tmp_path / "frame.exr")
    assert not (tmp_path / "frame.exr").exists()
