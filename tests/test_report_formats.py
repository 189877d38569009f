"""`pointsss report`: the per-shot table from Stats.1 records, in every format.

The records are written with StatsRecorder (the same writer every bake, tile
and assembly uses) into the render layout: DIR/stats/*.stats.json and the frame
EXRs DIR/<shot>.<frame:04d>.exr.
"""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pointsss.cli.main import main as cli_main
from pointsss.errors import CloudError, NotFoundError
from pointsss.stats import StatsRecorder
from pointsss.stats.formats import parse_number
from pointsss.stats.report import build_report, write_report
from pointsss.stats.report_format import COLUMNS, render_csv, render_md, render_table, table_cells

SHOT = "shot"
TILES = (2, 2)
W, H = 64, 48


def write_frame_exr(path: Path, frame: int, *, with_nodes: bool = True) -> None:
    """A frame EXR with a lit disc (RGBA) and, optionally, a sss_nodes.Y layer."""
    import OpenImageIO as oiio

    yy, xx = np.mgrid[0:H, 0:W]
    disc = ((xx - W / 2) ** 2 + (yy - H / 2) ** 2 < (0.35 * H) ** 2).astype(np.float32)
    shade = disc * (0.5 + 0.5 * xx / W) * (1.0 + 0.1 * (frame % 3))
    channels = [shade * 0.8, shade * 0.4, shade * 0.2, disc]
    names = ["R", "G", "B", "A"]
    if with_nodes:
        channels.append(disc * (20 + yy).astype(np.float32))
        names.append("sss_nodes.Y")
    pixels = np.ascontiguousarray(np.stack(channels, -1), dtype=np.float32)
    spec = oiio.ImageSpec(W, H, len(names), oiio.FLOAT)
    spec.channelnames = tuple(names)
    out = oiio.ImageOutput.create(str(path))
    assert out is not None and out.open(str(path), spec), oiio.geterror()
    assert out.write_image(pixels)
    out.close()


def make_fake_render(root: Path, frames=(1001, 1002, 1003), *, samples=(120_000, 130_000, 125_000),
                     with_nodes: bool = True, stage: str | None = None) -> dict[int, dict]:
    """Stats.1 records of a bake, 4 tiles, an assembly and the frame for each frame, plus the frame EXRs.

    Returns per frame the numbers the report must show (raw units)."""
    stage = stage or str(root / f"{SHOT}.usda")
    (root / "stats").mkdir(parents=True, exist_ok=True)
    expected = {}
    for i, frame in enumerate(frames):
        bake = StatsRecorder("bake", stage, frame, settings={"spacing": 0.1, "seed": i})
        bake.timer.add("sampling", 1.5 + i, 1.5 + i)
        bake.timer.add("lighting", 2.0, 3.9)
        bake.timer.add("store_write", 0.25, 0.25)
        bake.count("samples", samples[i])
        bake.memory["cloud_bytes"] = 40 * samples[i]
        bake.disk["bytes_on_disk"] = 14 * samples[i]
        bake.write(root / "stats" / f"{SHOT}.{frame:04d}.bake.stats.json")
        render_s = 0.0
        shading = nodes = 0
        for t in range(TILES[0] * TILES[1]):
            tile = StatsRecorder("tile", stage, frame, tile={"index": t, "tiles": list(TILES), "window": [0, 0, 32, 24]},
                                 settings={"disk": True, "disk_scale": 2.0})
            for name, s in (("camera_rays", 0.1), ("irradiance", 0.2), ("knn", 0.05), ("traversal", 0.4 + 0.1 * t)):
                tile.timer.add(name, s, 2 * s)
                render_s += s
            tile.count("shading_points", 768)
            tile.count("nodes_visited", 768 * (30 + t))
            shading += 768
            nodes += 768 * (30 + t)
            tile.write(root / "stats" / f"{SHOT}.{frame:04d}.tile{t}.stats.json")
        exr = root / f"{SHOT}.{frame:04d}.exr"
        write_frame_exr(exr, frame, with_nodes=with_nodes)
        asm = StatsRecorder("assemble", stage, frame)
        asm.timer.add("assemble", 0.125, 0.125)
        asm.outputs.append(str(exr))
        asm.write(root / "stats" / f"{SHOT}.{frame:04d}.assemble.stats.json")
        render_s += 0.125
        fr = StatsRecorder("frame", stage, frame)
        fr.timer.add("sampling", 1.5 + i, 1.5 + i)
        fr.outputs.append(str(exr))
        fr.write(root / "stats" / f"{SHOT}.{frame:04d}.frame.stats.json")
        sampling_s = 1.5 + i + 2.0 + 0.25
        expected[frame] = {"samples": samples[i], "memory_bytes": 40 * samples[i], "disk_bytes": 14 * samples[i],
                           "sampling_s": sampling_s, "rendering_s": render_s, "total_s": sampling_s + render_s,
                           "shading_points": shading, "nodes_per_point": nodes / shading}
    return expected


def test_rows_follow_the_published_columns(tmp_path: Path) -> None:
    expected = make_fake_render(tmp_path)
    report = build_report(tmp_path)
    assert [c.header for c in COLUMNS[:6]] == ["Samples", "Memory", "Disk", "Point sampling", "Rendering", "Total"]
    assert [r["frame"] for r in report["rows"]] == [1001, 1002, 1003]
    for row in report["rows"]:
        want = expected[int(row["frame"])]
        for key, value in want.items():
            assert row[key] == pytest.approx(value, rel=1e-12), key
        assert row["tiles"] == 4
        assert row["image"] == f"{SHOT}.{int(row['frame']):04d}.exr"
    tot = report["totals"]
    assert tot["samples"] == sum(e["samples"] for e in expected.values())
    assert tot["disk_bytes"] == sum(e["disk_bytes"] for e in expected.values())
    assert tot["memory_bytes"] == max(e["memory_bytes"] for e in expected.values())  # a peak, not a sum
    assert tot["total_s"] == pytest.approx(sum(e["total_s"] for e in expected.values()))


def test_json_table_csv_round_trip_same_numbers(tmp_path: Path) -> None:
    make_fake_render(tmp_path)
    out = io.StringIO()
    write_report(tmp_path, "json", stdout=out, save=False)
    report = json.loads(out.getvalue())
    assert report["schema"] == "Report.1"

    # JSON -> table: every number carries its unit and matches the JSON to its shown precision.
    header, body = table_cells(report)
    text = render_table(report, rich_terminal=False, file=io.StringIO())
    for cells in body:
        assert " ".join(cells[1:]).count(" ") >= len(COLUMNS)  # "value unit" per cell
    for c, col in enumerate(COLUMNS, start=1):
        assert all(cells[c].split(" ", 1)[1].startswith(col.unit) for cells in body)
    for line_cells in body:
        assert line_cells[1].split(" ")[0] in text

    # table -> CSV: same numbers, frame by frame, totals included.
    rows = list(csv.reader(io.StringIO(render_csv(report))))
    assert rows[0] == ["shot", "frame"] + [c.title for c in COLUMNS]
    assert len(rows) == len(body) + 1
    for cells, csv_row in zip(body, rows[1:]):
        for c, col in enumerate(COLUMNS):
            shown = parse_number(cells[1 + c])
            exact = float(csv_row[2 + c])
            assert shown == pytest.approx(exact, rel=5e-3, abs=1e-9), (col.key, cells[1 + c], csv_row[2 + c])
    # and CSV -> JSON: the CSV holds the JSON's numbers in the column's unit.
    for row, csv_row in zip(report["rows"], rows[1:-1]):
        assert float(csv_row[1]) == row["frame"]
        for c, col in enumerate(COLUMNS):
            assert float(csv_row[2 + c]) == pytest.approx(row[col.key] * col.scale, rel=1e-5)
    assert rows[-1][0] == "TOTAL"
    assert float(rows[-1][2]) == pytest.approx(report["totals"]["samples"] / 1e6, rel=1e-5)


def test_markdown_has_the_table_with_units(tmp_path: Path) -> None:
    make_fake_render(tmp_path)
    md = render_md(build_report(tmp_path))
    blocks = [b.splitlines() for b in md.split("\n\n")]
    lines = next(b for b in blocks if b and b[0].startswith("| Frame"))
    assert lines[0].startswith("| Frame | Samples | Memory | Disk | Point sampling | Rendering | Total")
    assert len(lines) == 2 + 3 + 1  # header, rule, 3 frames, totals
    assert "M points" in lines[2] and " MB" in lines[2] and " s |" in lines[2]
    assert lines[-1].startswith("| **Total (3 frames)**")
    # Where the time went: every phase the records hold, wall and CPU with units.
    phases = next(b for b in blocks if b and b[0].startswith("| Phase"))
    assert [ln.split("|")[1].strip() for ln in phases[2:]] == ["sampling", "lighting", "store write", "camera rays",
                                                              "irradiance", "knn", "traversal", "assemble"]
    assert "| sampling | 7.500 s | 7.500 s | 29.5 % |" in md  # 1.5 + 2.5 + 3.5 s over the three bakes


def test_cli_writes_each_text_format_to_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    expected = make_fake_render(tmp_path / "render")
    for fmt in ("table", "json", "csv", "md"):
        target = tmp_path / f"report.{fmt}"
        assert cli_main(["report", str(tmp_path / "render"), "--format", fmt, "--output", str(target)]) == 0
        assert target.stat().st_size > 0
    assert capsys.readouterr().out == ""  # --output: nothing on stdout
    data = json.loads((tmp_path / "report.json").read_text())
    assert [r["samples"] for r in data["rows"]] == [e["samples"] for e in expected.values()]
    table = (tmp_path / "report.table").read_text()
    assert "Total (3 frames)" in table and "Point sampling" in table
    # The plain (not a terminal) table to stdout.
    assert cli_main(["report", str(tmp_path / "render")]) == 0
    out = capsys.readouterr().out
    assert "0.120 M points" in out
    assert "1001" in out and "1003" in out


def test_installed_script_prints_the_table(tmp_path: Path) -> None:
    make_fake_render(tmp_path)
    exe = Path(sys.executable).with_name("pointsss")
    proc = subprocess.run([str(exe), "report", str(tmp_path), "--format", "csv"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[0].startswith("shot,frame,Samples (M points),Memory (MB),Disk (MB)")
    assert len(proc.stdout.splitlines()) == 5


def test_what_changed_since_the_last_run(tmp_path: Path) -> None:
    make_fake_render(tmp_path, samples=(100_000, 100_000, 100_000))
    first = write_report(tmp_path, "json", stdout=io.StringIO())
    assert first["changes"] == [] and (tmp_path / "report.json").is_file()
    # A farm job adds a frame: nothing that was there changed, so nothing is reported as changed.
    make_fake_render(tmp_path, frames=(1004,), samples=(50_000,))
    assert write_report(tmp_path, "json", stdout=io.StringIO())["changes"] == []
    # The shot is re-rendered, frame 1001 at twice the density; frame 1003 is gone.
    for p in (tmp_path / "stats").glob("shot.1003.*"):
        p.unlink()
    make_fake_render(tmp_path, frames=(1001, 1002), samples=(200_000, 100_000))
    second = write_report(tmp_path, "json", stdout=io.StringIO())
    by_frame = {c["frame"]: c for c in second["changes"]}
    # (Frame 1002's new records may be byte-identical to the old ones, created within the same second: then
    # it did not change at all and is not listed.)
    assert {1001, 1003} <= set(by_frame) <= {1001, 1002, 1003}
    assert by_frame[1003]["status"] == "removed"
    assert by_frame[1001]["metrics"]["samples"] == {"previous": 100_000, "current": 200_000, "delta": 100_000, "relative": 1.0}
    assert by_frame[1001]["metrics"]["disk_bytes"]["delta"] == 14 * 100_000
    if 1002 in by_frame:
        assert by_frame[1002]["metrics"]["samples"]["delta"] == 0
    # Reporting again without a new render keeps the comparison with the run before.
    third = write_report(tmp_path, "json", stdout=io.StringIO())
    assert [c for c in third["changes"] if c["status"] != "removed"] == [c for c in second["changes"] if c["status"] != "removed"]
    text = render_table(third, rich_terminal=False, file=io.StringIO())
    assert "What changed since the last run" in text
    assert "+0.100 M points (+100.0 %)" in text
    # Re-rendering frame 1001 once more compares it with the second run, not the first.
    make_fake_render(tmp_path, frames=(1001,), samples=(300_000,))
    fourth = write_report(tmp_path, "json", stdout=io.StringIO())
    (ch,) = [c for c in fourth["changes"] if c["frame"] == 1001]
    assert ch["metrics"]["samples"]["previous"] == 200_000 and ch["metrics"]["samples"]["current"] == 300_000


def test_rich_table_on_a_terminal(tmp_path: Path) -> None:
    make_fake_render(tmp_path)

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    out = Tty()
    render_table(build_report(tmp_path), file=out)
    shown = out.getvalue()
    assert "┃" in shown or "│" in shown  # drawn by rich, with box characters
    assert "Point sampling" in shown and "Total (3 frames)" in shown


def test_no_stats_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(NotFoundError, match=r"no Stats.1 records .* under .*: run `pointsss render"):
        build_report(tmp_path)
    assert cli_main(["report", str(tmp_path / "missing")]) == NotFoundError.exit_code
    err = capsys.readouterr().err
    assert "does not exist" in err and "Traceback" not in err


def test_malformed_stats_names_the_file_and_the_schema_problem(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    make_fake_render(tmp_path)
    bad = tmp_path / "stats" / "shot.1001.bake.stats.json"
    rec = json.loads(bad.read_text())
    rec["counts"]["samples"] = -5
    bad.write_text(json.dumps(rec))
    with pytest.raises(CloudError, match=r"shot\.1001\.bake\.stats\.json is not a valid Stats record: at counts/samples: -5 is less than the minimum of 0"):
        build_report(tmp_path)
    rec["counts"]["samples"] = 5
    del rec["phases"]
    bad.write_text(json.dumps(rec))
    assert cli_main(["report", str(tmp_path)]) == CloudError.exit_code
    err = capsys.readouterr().err.strip()
    assert err.startswith("pointsss report: error: stats file") and "'phases' is a required property" in err
    assert len(err.splitlines()) == 1
    bad.write_text("{not json")
    with pytest.raises(CloudError, match="is not valid JSON"):
        build_report(tmp_path)


def test_two_shots_in_one_directory_get_a_shot_column(tmp_path: Path) -> None:
    make_fake_render(tmp_path, frames=(1001,), samples=(10_000,))
    make_fake_render(tmp_path / "other", frames=(1001, 1002), samples=(20_000, 30_000), stage=str(tmp_path / "hero.usda"))
    report = build_report(tmp_path)
    assert [(r["shot"], r["frame"]) for r in report["rows"]] == [("hero", 1001), ("hero", 1002), ("shot", 1001)]
    header, body = table_cells(report)
    assert header[:2] == ["Shot", "Frame"] and body[0][:2] == ["hero", "1001"]
    assert report["totals"]["samples"] == 60_000


def test_a_frame_record_alone_still_gives_a_row(tmp_path: Path) -> None:
    rec = StatsRecorder("frame", str(tmp_path / "shot.usda"), 7)
    for name, s in (("sampling", 1.0), ("lighting", 2.0), ("store_write", 0.5), ("camera_rays", 0.25), ("traversal", 4.0)):
        rec.timer.add(name, s, s)
    rec.count("samples", 2_000_000)
    rec.count("shading_points", 1000)
    rec.count("nodes_visited", 50_000)
    rec.memory["cloud_bytes"] = 64_000_000
    rec.disk["bytes_on_disk"] = 30_000_000
    rec.write(tmp_path / "stats" / "frame.stats.json")
    (row,) = build_report(tmp_path)["rows"]
    assert (row["samples"], row["memory_bytes"], row["disk_bytes"]) == (2_000_000, 64_000_000, 30_000_000)
    assert row["sampling_s"] == pytest.approx(3.5) and row["rendering_s"] == pytest.approx(4.25)
    assert row["nodes_per_point"] == pytest.approx(50.0)
    assert row["image"] is None
    _, body = table_cells(build_report(tmp_path))
    assert body[0][:4] == ["7", "2.000 M points", "64.00 MB", "30.00 MB"]
