"""The HTML report: one self-contained page, opened in headless Chromium."""

from __future__ import annotations

import html.parser
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from pointsss.cli.main import main as cli_main
from pointsss.stats.report import build_report
from pointsss.stats.report_format import frame_images

from test_report_formats import make_fake_render

CHROMIUM = shutil.which("chromium") or (("/usr/bin/chromium") if Path("/usr/bin/chromium").exists() else None)


class _Refs(html.parser.HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.refs: list[tuple[str, str, str]] = []
        self.imgs: list[dict[str, str | None]] = []
        self.cells: list[str] = []
        self._in_td = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        for name, value in attrs:
            if name in ("src", "href", "srcset", "data", "poster") and value is not None:
                self.refs.append((tag, name, value))
        if tag == "img":
            self.imgs.append(dict(attrs))
        self._in_td = tag in ("td", "th")

    def handle_data(self, data: str) -> None:
        if self._in_td:
            self.cells.append(data)


def _html(tmp_path: Path, **kwargs) -> tuple[Path, str]:
    make_fake_render(tmp_path, **kwargs)
    assert cli_main(["report", str(tmp_path), "--format", "html"]) == 0
    page = tmp_path / "report.html"
    return page, page.read_text()


def test_html_is_one_self_contained_file(tmp_path: Path) -> None:
    page, text = _html(tmp_path)
    parser = _Refs()
    parser.feed(text)
    # Nothing to fetch: every reference is an embedded data URI.
    assert parser.refs and all(v.startswith("data:image/png;base64,") for _, _, v in parser.refs), parser.refs
    assert "<link" not in text and "<script" not in text and "@import" not in text and "url(" not in text
    classes = [img.get("class") for img in parser.imgs]
    assert classes.count("thumbnail") == 3 and classes.count("heatmap") == 3 and classes.count("plot") == 1
    assert "Point sampling" in parser.cells and "Total (3 frames)" in parser.cells
    assert "0.130 M points" in parser.cells


def test_thumbnails_are_tone_mapped_from_the_exr(tmp_path: Path) -> None:
    import io

    from matplotlib.image import imread
    import base64

    make_fake_render(tmp_path)
    images = frame_images(build_report(tmp_path), tmp_path)
    thumb = imread(io.BytesIO(base64.b64decode(images[0]["thumbnail"])))
    assert thumb.shape[:2] == (48, 64)
    # The disc is lit (red > green > blue, as in the EXR), the corners are black.
    centre = thumb[24, 40, :3]
    assert centre[0] > centre[1] > centre[2] > 0
    assert np.all(thumb[0, 0, :3] == 0)


def test_missing_nodes_layer_falls_back_with_a_note(tmp_path: Path) -> None:
    _, text = _html(tmp_path, with_nodes=False)
    parser = _Refs()
    parser.feed(text)
    classes = [img.get("class") for img in parser.imgs]
    assert classes.count("thumbnail") == 3 and classes.count("heatmap") == 0
    assert text.count("no sss_nodes layer in the EXR") == 3


def _chromium(args: list[str], tmp_path: Path) -> subprocess.CompletedProcess[str]:
    profile = tmp_path / "chromium-profile"
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
           "--no-first-run", "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage",
           f"--user-data-dir={profile}", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (the README set-up installs it)")
def test_html_renders_in_headless_chromium(tmp_path: Path) -> None:
    from matplotlib.image import imread

    page, _ = _html(tmp_path / "render")
    shot = tmp_path / "shot.png"
    proc = _chromium([f"--screenshot={shot}", "--window-size=1280,1600", "--hide-scrollbars", page.as_uri()], tmp_path)
    assert shot.is_file(), proc.stderr[-2000:]
    img = imread(str(shot))[:, :, :3]
    assert img.shape[:2] == (1600, 1280)
    # Not blank: a white page has no variance; the table, thumbnails and plots do.
    assert float(img.std()) > 0.05
    # Colour from the thumbnails (orange-ish disc: red well above blue) and the inferno heat maps.
    assert np.count_nonzero(img[:, :, 0] - img[:, :, 2] > 0.3) > 2000
    # The text Chromium laid out, after parsing: the table and every image made it into the DOM.
    dom = _chromium(["--dump-dom", page.as_uri()], tmp_path)
    assert dom.returncode == 0, dom.stderr[-2000:]
    for expected in ("Per-shot table", "Point sampling", "Total (3 frames)", "0.130 M points", "Cost per frame"):
        assert expected in dom.stdout
    assert dom.stdout.count('class="thumbnail"') == 3 and dom.stdout.count('class="heatmap"') == 3
