"""The package's plumbing: atomic writes, schemas, the CLI entry point."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from pointsss.atomic import TMP_PREFIX, Ours, atomic_directory, atomic_file
from pointsss.errors import InputError
from pointsss.schema import validate
from pointsss.stats import StatsRecorder, load_stats, write_stats


def test_atomic_file_leaves_nothing_on_failure(tmp_path: Path) -> None:
    target = tmp_path / "out.bin"
    with pytest.raises(RuntimeError):
        with atomic_file(target) as tmp:
            tmp.write_bytes(b"partial")
            raise RuntimeError("killed")
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []


def test_atomic_directory_replaces_only_when_complete(tmp_path: Path) -> None:
    target = tmp_path / "store"
    ours = Ours("a test store", lambda p: (p / "a").is_file(), "dir")
    with atomic_directory(target, ours=ours) as tmp:
        (tmp / "a").write_text("1")
    with pytest.raises(RuntimeError):
        with atomic_directory(target, ours=ours) as tmp:
            (tmp / "a").write_text("2")
            raise RuntimeError("killed")
    assert (target / "a").read_text() == "1"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(TMP_PREFIX)]


def test_stats_record_round_trip(tmp_path: Path) -> None:
    rec = StatsRecorder("bake", "shot.usda", 1001)
    with rec.phase("sampling"):
        pass
    rec.count("samples", 12)
    path = tmp_path / "bake.stats.json"
    written = rec.write(path)
    assert load_stats(path) == written
    assert written["counts"]["samples"] == 12
    assert written["memory"]["peak_rss_bytes"] > 0


def test_stats_schema_rejects_malformed(tmp_path: Path) -> None:
    rec = StatsRecorder("tile", "shot.usda", 1).record()
    rec["phases"]["knn"] = {"wall_s": -1.0, "cpu_s": 0.0}
    with pytest.raises(InputError, match=r"phases/knn/wall_s"):
        validate(rec, "Stats")
    with pytest.raises(InputError, match="Stats"):
        write_stats(tmp_path / "x.json", {"schema": "Stats.1"})
    assert not (tmp_path / "x.json").exists()


def test_cli_help_runs_as_installed_script() -> None:
    out = subprocess.run([sys.executable, "-m", "pointsss.cli", "--help"], capture_output=True, text=True, check=True)
    assert "usage: pointsss" in out.stdout
