"""`pointsss render` as a process: its workers die with it, signals stop it at
once with their exit codes, --resume skips what verifies, and a re-render with
another tiling leaves only the new tiling's files.

Every render here is a real subprocess of the installed `pointsss` command.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Iterator

import numpy as np
import psutil
import pytest

from pointsss.atomic import TMP_PREFIX
from pointsss.evaluate.exr import read_exr, write_exr
from pointsss.stats.record import load_stats
from scenes import make_plane_stage

CAMERA = "/World/Camera"
# long enough (about 10 s on two cores) to be stopped while tiles run
LONG = ["--frames", "1-4", "--tiles", "4x4", "--jobs", "2", "--resolution", "192x144", "--spp", "4",
        "--spacing", "0.05", "--camera", CAMERA]
SHORT = ["--frames", "1-2", "--jobs", "2", "--resolution", "48x32", "--spacing", "0.1", "--camera", CAMERA,
         "--no-time-metadata"]
STOP_S = 2.0


def _pointsss() -> str:
    exe = Path(sys.executable).with_name("pointsss")
    return str(exe) if exe.exists() else (shutil.which("pointsss") or pytest.skip("no pointsss command installed"))


@pytest.fixture(scope="module")
def stage(tmp_path_factory) -> str:
    return make_plane_stage(tmp_path_factory.mktemp("stage") / "shot.usda")


def _run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([_pointsss(), *args], capture_output=True, text=True, timeout=timeout)


@contextlib.contextmanager
def _rendering(stage: str, out: Path, args: list[str] = LONG) -> Iterator[tuple[subprocess.Popen, list]]:
    """A render running in its own session; yields it and a list to put its
    children in, and kills whatever of them is left at the end."""
    kids: list[psutil.Process] = []
    proc = subprocess.Popen([_pointsss(), "render", stage, "--out", str(out), *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        yield proc, kids
    finally:
        if proc.poll() is None:
            proc.kill()
        if proc.stderr is not None and not proc.stderr.closed:
            proc.communicate()
        _kill_all(kids)


def _wait_for_tiles(proc: subprocess.Popen, out: Path, timeout: float = 180.0,
                    pattern: str = "tiles/*/tile.*.exr") -> None:
    deadline = time.monotonic() + timeout
    while not list(out.glob(pattern)):
        if proc.poll() is not None:
            pytest.fail(f"render ended before its first tile: exit {proc.returncode}")
        if time.monotonic() > deadline:
            pytest.fail("no tile written in time")
        time.sleep(0.02)


def _gone(p: psutil.Process) -> bool:
    try:
        return p.status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def _survivors(procs: list[psutil.Process], timeout: float) -> list[psutil.Process]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        alive = [p for p in procs if not _gone(p)]
        if not alive:
            return []
        time.sleep(0.02)
    return [p for p in procs if not _gone(p)]


def _kill_all(procs: list[psutil.Process]) -> None:
    for p in procs:
        if not _gone(p):
            p.kill()


def _finals(out: Path) -> dict[Path, int]:
    """Every file under its final name, with its modification time."""
    return {p: p.stat().st_mtime_ns for p in out.rglob("*")
            if p.is_file() and not any(part.startswith(TMP_PREFIX) for part in p.relative_to(out).parts)}


def _assert_whole(out: Path) -> None:
    """No half-written tile, frame or record under a final name."""
    for p in out.rglob("*.exr"):
        if not any(part.startswith(TMP_PREFIX) for part in p.relative_to(out).parts):
            read_exr(p)
    for p in out.glob("stats/*/*.stats.json"):
        load_stats(p)


def _children(proc: subprocess.Popen) -> list[psutil.Process]:
    kids = psutil.Process(proc.pid).children(recursive=True)
    lines = [" ".join(k.cmdline()) for k in kids]
    assert sum("multiprocessing.spawn" in c for c in lines) >= 1, lines
    return kids


# --------------------------------------------------------------------------- SIGKILL


def test_sigkilled_render_takes_its_workers_and_resource_tracker_with_it(stage, tmp_path):
    out = tmp_path / "out"
    with _rendering(stage, out) as (proc, kids):
        _wait_for_tiles(proc, out)
        kids += _children(proc)
        assert any("resource_tracker" in " ".join(k.cmdline()) for k in kids)
        proc.kill()
        proc.wait(10)
        alive = _survivors(kids, 3.0)
        assert not alive, [" ".join(p.cmdline()) for p in alive]
        before = _finals(out)
        time.sleep(2.0)
        assert _finals(out) == before, "a file was written after the render was killed"
        assert len(list(out.glob("tiles/*/tile.*.exr"))) < 4 * 16
        _assert_whole(out)


# --------------------------------------------------------------------------- SIGINT, SIGTERM


@pytest.mark.parametrize("how, code, line", [
    ("SIGINT to the process group (Ctrl-C)", 130, "pointsss render: interrupted by SIGINT"),
    ("SIGTERM to the render", 143, "pointsss render: terminated by SIGTERM"),
])
def test_signal_stops_render_within_two_seconds_with_its_exit_code(stage, tmp_path, how, code, line):
    out = tmp_path / "out"
    with _rendering(stage, out) as (proc, kids):
        _wait_for_tiles(proc, out)
        kids += _children(proc)
        t0 = time.monotonic()
        if how.startswith("SIGINT"):
            os.killpg(proc.pid, signal.SIGINT)
        else:
            proc.send_signal(signal.SIGTERM)
        rc = proc.wait(30)
        elapsed = time.monotonic() - t0
        err = proc.communicate()[1]
        assert rc == code, err
        assert elapsed < STOP_S, f"{how}: stopped after {elapsed:.2f} s"
        assert err.strip().splitlines() == [line + "; what finished is kept: re-run with --resume to skip it"]
        assert not _survivors(kids, 1.0)
        # queued tiles were cancelled, not finished, and nothing is written after
        before = _finals(out)
        assert len([p for p in before if p.name.startswith("tile.") and p.suffix == ".exr"]) < 4 * 16
        time.sleep(1.0)
        assert _finals(out) == before
        assert not [p for p in out.rglob(f"{TMP_PREFIX}*")], "temporaries left behind"
        _assert_whole(out)


# --------------------------------------------------------------------------- --resume


def _damage(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def test_resume_skips_verified_outputs_redoes_damaged_ones_and_gives_the_same_bytes(stage, tmp_path):
    out = tmp_path / "out"
    args = ["render", stage, "--out", str(out), "--tiles", "2x2", *SHORT]
    first = _run(*args)
    assert first.returncode == 0, first.stderr
    frames = {f: (out / f"shot.{f:04d}.exr").read_bytes() for f in (1, 2)}
    tiles = {p: p.read_bytes() for p in out.glob("tiles/*/tile.*.exr")}
    assert len(tiles) == 8 and len(list((out / "tasks").glob("*.json"))) == 2 * (1 + 4 + 1)

    # nothing changed: nothing is redone
    before = _finals(out)
    again = _run(*args, "--resume")
    assert again.returncode == 0, again.stderr
    assert {p: t for p, t in _finals(out).items() if p.parent.name != "tasks"} == \
        {p: t for p, t in before.items() if p.parent.name != "tasks"}

    # a damaged tile of frame 1, a damaged frame 2 and a damaged cloud chunk of frame 2
    damaged_tile = out / "tiles" / "0001" / "tile.1.exr"
    _damage(damaged_tile)
    _damage(out / "shot.0002.exr")
    chunk = max((p for p in (out / "clouds" / "0002" / "position").rglob("*") if p.is_file()),
                key=lambda p: p.stat().st_size)
    _damage(chunk)
    before = _finals(out)
    resumed = _run(*args, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    after = _finals(out)
    # frame 1: only the damaged tile is redone; its bake and other tiles are skipped
    assert after[damaged_tile] != before[damaged_tile]
    for i in (0, 2, 3):
        t = out / "tiles" / "0001" / f"tile.{i}.exr"
        assert after[t] == before[t], t
    assert after[out / "clouds" / "0001" / "manifest.json"] == before[out / "clouds" / "0001" / "manifest.json"]
    # frame 2: the cloud failed its checksum, so it is baked again; the new cloud has the
    # same manifest id (the bake is deterministic), so its tiles still verify; the frame is redone
    assert after[out / "clouds" / "0002" / "manifest.json"] != before[out / "clouds" / "0002" / "manifest.json"]
    for i in range(4):
        t = out / "tiles" / "0002" / f"tile.{i}.exr"
        assert after[t] == before[t], t
    assert after[out / "shot.0002.exr"] != before[out / "shot.0002.exr"]
    # the same bytes as the uninterrupted render
    assert {f: (out / f"shot.{f:04d}.exr").read_bytes() for f in (1, 2)} == frames
    assert {p: p.read_bytes() for p in out.glob("tiles/*/tile.*.exr")} == tiles
    _assert_whole(out)


def test_resume_after_sigint_finishes_the_job_with_the_uninterrupted_bytes(stage, tmp_path):
    ref = _run("render", stage, "--out", str(tmp_path / "ref"), "--tiles", "4x4", *SHORT)
    assert ref.returncode == 0, ref.stderr
    out = tmp_path / "out"
    with _rendering(stage, out, ["--tiles", "4x4", *SHORT]) as (proc, _):
        _wait_for_tiles(proc, out, pattern="tasks/evaluate.*.json")
        os.killpg(proc.pid, signal.SIGINT)
        rc = proc.wait(30)
    # the tiles the render recorded as finished (a tile written but not yet recorded is redone)
    recorded = [json.loads(r.read_text())["outputs"][0] for r in (out / "tasks").glob("evaluate.*.json")]
    kept = {Path(p): Path(p).stat().st_mtime_ns for p in recorded}
    resumed = _run("render", stage, "--out", str(out), "--tiles", "4x4", *SHORT, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    if rc == 130:  # (the render may have finished before the signal came)
        assert kept and all(p.stat().st_mtime_ns == t for p, t in kept.items()), "a finished tile was redone"
    for f in (1, 2):
        name = f"shot.{f:04d}.exr"
        assert (out / name).read_bytes() == (tmp_path / "ref" / name).read_bytes()


def test_resume_is_for_local_renders_only(stage, tmp_path):
    r = _run("render", stage, "--out", str(tmp_path / "o"), "--frames", "1", "--resume",
             "--bake-service", "127.0.0.1:1", "--workers", "127.0.0.1:2")
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "pointsss render: error: --resume works for renders on this machine: leave out --bake-service/--workers, "
        "or leave out --resume"]


# --------------------------------------------------------------------------- another tiling


def _foreign_exr(path: Path) -> None:
    """An EXR that another program wrote under a pointsss-like name."""
    write_exr(path, {"R": np.ones((2, 2), np.float32)}, (0, 0, 2, 2), (2, 2))


def test_rerender_with_another_tiling_leaves_only_its_files_and_the_report_counts_right(stage, tmp_path):
    out = tmp_path / "out"
    r = _run("render", stage, "--out", str(out), "--tiles", "3x2", *SHORT)
    assert r.returncode == 0, r.stderr
    tdir, sdir = out / "tiles" / "0001", out / "stats" / "0001"
    # files that are not ours, named like ours or beside ours
    (tdir / "tile.7.exr").write_bytes(b"not an exr")
    _foreign_exr(tdir / "tile.8.exr")
    (sdir / "notes.txt").write_text("lighting notes\n")
    (out / "tasks" / "evaluate.0001.9.json").write_text('{"mine": true}\n')

    r = _run("render", stage, "--out", str(out), "--tiles", "2x2", *SHORT)
    assert r.returncode == 0, r.stderr
    for f in ("0001", "0002"):
        tiles = sorted(p.name for p in (out / "tiles" / f).iterdir())
        want = [f"tile.{i}.exr" for i in range(4)] + (["tile.7.exr", "tile.8.exr"] if f == "0001" else [])
        assert tiles == sorted(want)
        stats = sorted(p.name for p in (out / "stats" / f).iterdir())
        assert stats == sorted(["assemble.stats.json", "bake.stats.json", "frame.stats.json",
                                *[f"tile.{i}.stats.json" for i in range(4)], *(["notes.txt"] if f == "0001" else [])])
        records = sorted(p.name for p in (out / "tasks").glob(f"evaluate.{f}.*.json"))
        assert records == sorted([f"evaluate.{f}.{i}.json" for i in range(4)]
                                 + (["evaluate.0001.9.json"] if f == "0001" else []))
    assert (tdir / "tile.7.exr").read_bytes() == b"not an exr"
    assert (sdir / "notes.txt").read_text() == "lighting notes\n"

    rep = _run("report", str(out), "--format", "json", "--no-save")
    assert rep.returncode == 0, rep.stderr
    report = json.loads(rep.stdout)
    for row in report["rows"]:
        f = int(row["frame"])
        tile_recs = [load_stats(out / "stats" / f"{f:04d}" / f"tile.{i}.stats.json") for i in range(4)]
        assemble = load_stats(out / "stats" / f"{f:04d}" / "assemble.stats.json")
        assert row["tiles"] == 4
        assert row["shading_points"] == sum(t["counts"]["shading_points"] for t in tile_recs) == 48 * 32
        wall = sum(ph["wall_s"] for rec in (*tile_recs, assemble) for ph in rec["phases"].values())
        assert row["rendering_s"] == pytest.approx(wall)
    assert report["totals"]["tiles"] == 8


def test_stale_tiling_removal_keeps_stats_files_that_are_not_stats_records(stage, tmp_path):
    from pointsss.evaluate.stale import remove_other_tilings
    from pointsss.resume import Layout

    out = tmp_path / "out"
    r = _run("render", stage, "--out", str(out), "--tiles", "1x2", "--frames", "1", *SHORT[2:])
    assert r.returncode == 0, r.stderr
    sdir = out / "stats" / "0001"
    (sdir / "tile.5.stats.json").write_text('{"kind": "tile", "tile": {"index": 5, "tiles": [3, 2]}}\n')
    bad_exr = out / "tiles" / "0001" / "tile.6.exr"
    _foreign_exr(bad_exr)
    removed = remove_other_tilings(Layout(out, stage, 1), (2, 2))
    assert sorted(p.name for p in removed) == ["evaluate.0001.0.json", "evaluate.0001.1.json", "tile.0.exr",
                                                "tile.0.stats.json", "tile.1.exr", "tile.1.stats.json"]
    assert (sdir / "tile.5.stats.json").is_file() and bad_exr.is_file()


# --------------------------------------------------------------------------- exit codes


def test_help_lists_every_exit_code():
    r = _run("--help")
    assert r.returncode == 0
    text = r.stdout[r.stdout.index("exit codes:"):]
    codes = [int(line.split()[0]) for line in text.splitlines()[1:] if line.strip()]
    assert codes == [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 70, 130, 143]
    for words in ("bad input", "stage", "not found", "damaged", "stale", "cannot be written", "token",
                  "internal error", "SIGINT", "SIGTERM"):
        assert words in text, words


def test_render_through_a_worker_that_refuses_the_token_exits_7(stage, tmp_path):
    """The bake service takes any call, the worker wants a token: the tile's
    UNAUTHENTICATED comes back as one line and exit 7, not as a retry."""
    from pointsss.services.local import spawn

    root = Path(stage).parent
    out = root / "auth-out"
    with spawn("bake", roots=[root]) as bake, spawn("evaluate", roots=[root], token="the-token") as worker:
        env = {**os.environ, "POINTSSS_TOKEN": "not-the-token"}
        r = subprocess.run([_pointsss(), "render", stage, "--out", str(out), "--frames", "1", "--tiles", "1x1",
                            "--resolution", "16x12", "--spacing", "0.2", "--camera", CAMERA,
                            "--bake-service", bake.address, "--workers", worker.address],
                           capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 7, r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith("pointsss render: error: ") and "wrong token" in line


def test_parent_watch_thread_ends_a_worker_whose_parent_died(tmp_path):
    """The fallback where PR_SET_PDEATHSIG does not exist: a thread that polls
    the parent's pid ends the process when the parent is gone."""
    ready = tmp_path / "ready"
    grandchild = ("import sys, threading, time\n"
                  "from pathlib import Path\n"
                  "from pointsss.evaluate.workers import _watch_parent\n"
                  "threading.Thread(target=_watch_parent, args=(int(sys.argv[1]),), daemon=True).start()\n"
                  "Path(sys.argv[2]).write_text('ready')\n"
                  "time.sleep(60)\n")
    child = ("import os, subprocess, sys, time\n"
             f"g = subprocess.Popen([sys.executable, '-c', {grandchild!r}, str(os.getpid()), {str(ready)!r}],\n"
             "                     stdout=subprocess.DEVNULL)\n"
             "print(g.pid, flush=True)\n"
             "time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, text=True)
    worker = psutil.Process(int(proc.stdout.readline()))
    try:
        deadline = time.monotonic() + 60
        while not ready.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert ready.exists() and not _gone(worker)
        proc.kill()
        proc.wait(10)
        assert not _survivors([worker], 3.0)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()
        _kill_all([worker])
