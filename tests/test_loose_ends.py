"""Small user-facing fixes: the render's result line printed once wherever stdout goes; Embree's
scene-build errors as clear pointsss errors; edge-correction probes lit by their own mesh's
light links."""

from __future__ import annotations

import os
import pty
import subprocess
import sys
from pathlib import Path

import pytest

from scenes import make_plane_stage

EXE = str(Path(sys.executable).with_name("pointsss"))
RENDER = ["--frames", "1", "--tiles", "1x1", "--resolution", "16x12", "--spacing", "0.5", "--jobs", "1"]


@pytest.fixture(scope="module")
def plane_shot(tmp_path_factory) -> str:
    # no render settings and one camera: the render says which camera it takes, in a notice
    return make_plane_stage(tmp_path_factory.mktemp("shot") / "plane.usda", size=4.0)


def test_render_to_a_file_prints_its_result_line_and_notice_once(plane_shot, tmp_path):
    out, err = tmp_path / "stdout.txt", tmp_path / "stderr.txt"
    with open(out, "w") as fo, open(err, "w") as fe:
        proc = subprocess.run([EXE, "render", plane_shot, "--out", str(tmp_path / "r"), *RENDER], stdout=fo,
                              stderr=fe, stdin=subprocess.DEVNULL, timeout=600)
    text, errors = out.read_text(), err.read_text()
    assert proc.returncode == 0, errors
    result = [line for line in text.splitlines() if "rendered 1 frame in" in line]
    assert len(result) == 1, text
    assert result[0].endswith(f"-> {tmp_path / 'r'}")
    assert text.splitlines().count(str(tmp_path / "r" / "plane.0001.exr")) == 1
    notices = [line for line in errors.splitlines() if "has no render settings" in line]
    assert len(notices) == 1, errors  # the render's and not again its worker's


def test_render_on_a_terminal_prints_its_result_line_once(plane_shot, tmp_path):
    main, child = pty.openpty()
    proc = subprocess.Popen([EXE, "render", plane_shot, "--out", str(tmp_path / "r"), *RENDER], stdout=child,
                            stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL, env={**os.environ, "COLUMNS": "200"})
    os.close(child)
    chunks = []
    while True:
        try:
            data = os.read(main, 65536)
        except OSError:  # the terminal closed with the process
            break
        if not data:
            break
        chunks.append(data)
    os.close(main)
    assert proc.wait(timeout=600) == 0
    text = b"".join(chunks).decode(errors="replace")
    assert text.count("rendered 1 frame in") == 1, text
