"""Crash consistency: a bake, a tile evaluation and a frame assembly killed with
SIGKILL at seeded random points never leave a partial output under the final
name, and a re-run gives the same bytes as an uninterrupted run. A full disk
gives a clear "no space left" error and leaves nothing half-written.

Each task runs in a child forked from a zygote that has pointsss imported
(tests/reliability_zygote.py), so a task starts in milliseconds and the kill
delays spread over the task's own run time, not over interpreter start-up.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pointsss.atomic import TMP_PREFIX
from pointsss.cloud.store import open_cloud
from pointsss.errors import OutputError
from pointsss.evaluate.exr import read_exr
from pointsss.stats.record import load_stats

from scenes import make_plane_stage

RUNS = 20
SEED = 20261213
TILES = (2, 2)
RESOLUTION = (32, 32)
CAMERA = "/World/Camera"
# files of a cloud store that carry wall-clock times: compared without them
_TIMED = {"manifest.json", "bake.stats.json"}


class Zygote:
    def __init__(self, log: Path) -> None:
        self.log = open(log, "w")
        here = Path(__file__).resolve().parent
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(here), os.environ.get("PYTHONPATH", "")]))
        self.proc = subprocess.Popen([sys.executable, str(here / "reliability_zygote.py")], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=self.log, text=True, env=env)
        hello = json.loads(self._readline())
        assert hello["ready"]

    def _readline(self) -> str:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the zygote died: see {self.log.name}")
        return line

    def run(self, op: str, kill_after: float | None = None, **kwargs) -> dict:
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps({"op": op, "kwargs": kwargs, "kill_after": kill_after}) + "\n")
        self.proc.stdin.flush()
        return json.loads(self._readline())

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(timeout=30)
        assert self.proc.stdout is not None
        self.proc.stdout.close()
        self.log.close()


@pytest.fixture(scope="module")
def zygote(tmp_path_factory):
    z = Zygote(tmp_path_factory.mktemp("zygote") / "zygote.log")
    yield z
    z.close()


@pytest.fixture(scope="module")
def ref(zygote, tmp_path_factory):
    """Uninterrupted reference outputs and how long each task took."""
    base = tmp_path_factory.mktemp("crash_ref")
    stage = make_plane_stage(base / "plane.usda", size=2.0)
    out = {"stage": stage, "base": base}
    r = zygote.run("bake", **_bake_kwargs(stage, base / "cloud"))
    assert r["rc"] == 0, r
    out["bake_s"] = r["elapsed"]
    out["cloud"] = base / "cloud"
    tiles = [base / f"tile.{i}.exr" for i in range(TILES[0] * TILES[1])]
    times = []
    for i, t in enumerate(tiles):
        r = zygote.run("evaluate", **_eval_kwargs(stage, out["cloud"], i, t))
        assert r["rc"] == 0, r
        times.append(r["elapsed"])
    out["evaluate_s"] = times[0]
    out["tiles"] = tiles
    r = zygote.run("assemble", **_asm_kwargs(tiles, base / "frame.exr"))
    assert r["rc"] == 0, r
    out["assemble_s"] = r["elapsed"]
    out["frame"] = base / "frame.exr"
    return out


def _bake_kwargs(stage, out):
    return {"stage_path": str(stage), "frame": 1, "out": str(out), "spacing": 0.2, "seed": 3, "camera": CAMERA}


def _eval_kwargs(stage, cloud, index, out):
    return {"stage_path": str(stage), "frame": 1, "cloud_path": str(cloud), "tile_index": index,
            "tiles": list(TILES), "out": str(out), "camera": CAMERA, "resolution": list(RESOLUTION),
            "time_metadata": False}


def _asm_kwargs(tiles, out):
    return {"tile_paths": [str(t) for t in tiles], "out": str(out), "time_metadata": False}


def _cloud_content(path: Path) -> dict[str, bytes]:
    """Every file of a store, byte for byte, except those that carry wall-clock
    times; those are compared as JSON without their time fields."""
    files = {}
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        rel = f.relative_to(path).as_posix()
        if rel in _TIMED:
            rec = json.loads(f.read_bytes())
            for key in ("created", "timings", "phases", "memory", "versions", "outputs"):
                rec.pop(key, None)
            rec.get("settings", {}).pop("wall_s_total", None)
            files[rel] = json.dumps(rec, sort_keys=True).encode()
        else:
            files[rel] = f.read_bytes()
    return files


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(TMP_PREFIX)) if folder.exists() else []


def _delays(rng: np.random.Generator, run_s: float) -> np.ndarray:
    # half spread over the task's measured run time, half over its last quarter
    # (where the outputs are written), each plus a little to catch the very end
    return np.concatenate([rng.uniform(0.0, 1.1 * run_s, RUNS // 2),
                           rng.uniform(0.75 * run_s, 1.1 * run_s, RUNS - RUNS // 2)])


def _summary(name: str, rows: list[dict]) -> None:
    killed = sum(r["killed"] for r in rows)
    mid = sum(bool(r["tmp_left"]) for r in rows)
    gone = sum(r["pre"] and not r["final_after_kill"] for r in rows)
    print(f"\n{name}: {len(rows)} runs, {killed} killed, {mid} killed mid-write (temporary left), "
          f"{sum(r['final_after_kill'] for r in rows)} with a complete output under the final name after the kill, "
          f"{gone} of {sum(r['pre'] for r in rows)} replacing an earlier output left none there until the re-run")


@pytest.mark.slow
def test_sigkilled_bake_leaves_no_partial_store_and_reruns_to_the_same_bytes(zygote, ref, tmp_path):
    rng = np.random.default_rng(SEED)
    want = _cloud_content(ref["cloud"])
    rows = []
    for run, delay in enumerate(_delays(rng, ref["bake_s"])):
        folder = tmp_path / f"run{run}"
        folder.mkdir()
        cloud = folder / "cloud"
        if run % 2:  # half the runs re-bake over a complete store
            shutil.copytree(ref["cloud"], cloud)
        r = zygote.run("bake", kill_after=float(delay), **_bake_kwargs(ref["stage"], cloud))
        assert r["killed"] or r["rc"] == 0, r
        tmp_left = _leftovers(folder)
        final_after_kill = cloud.exists()
        if cloud.exists():
            # whatever is under the final name is a whole, verified store
            store = open_cloud(cloud)
            store.verify()
            assert store.load().n_points == store.manifest["counts"]["points"]
            assert _cloud_content(cloud) == want
        r2 = zygote.run("bake", **_bake_kwargs(ref["stage"], cloud))
        assert r2["rc"] == 0, r2
        open_cloud(cloud).verify()
        assert _cloud_content(cloud) == want
        rows.append({"killed": r["killed"], "tmp_left": tmp_left, "final_after_kill": final_after_kill,
                     "pre": bool(run % 2)})
    _summary("bake", rows)
    assert sum(r["killed"] for r in rows) >= 1


@pytest.mark.slow
def test_sigkilled_tile_leaves_no_partial_exr_and_reruns_to_the_same_bytes(zygote, ref, tmp_path):
    rng = np.random.default_rng(SEED + 1)
    want = ref["tiles"][1].read_bytes()
    rows = []
    for run, delay in enumerate(_delays(rng, ref["evaluate_s"])):
        folder = tmp_path / f"run{run}"
        folder.mkdir()
        tile = folder / "tile.1.exr"
        if run % 2:
            shutil.copy(ref["tiles"][1], tile)
        r = zygote.run("evaluate", kill_after=float(delay), **_eval_kwargs(ref["stage"], ref["cloud"], 1, tile))
        assert r["killed"] or r["rc"] == 0, r
        tmp_left = _leftovers(folder)
        final_after_kill = tile.exists()
        if tile.exists():
            assert read_exr(tile).data_window is not None
            assert tile.read_bytes() == want
        stats = folder / "tile.1.stats.json"
        if stats.exists():
            load_stats(stats)
        r2 = zygote.run("evaluate", **_eval_kwargs(ref["stage"], ref["cloud"], 1, tile))
        assert r2["rc"] == 0, r2
        assert tile.read_bytes() == want
        assert load_stats(stats)["kind"] == "tile"
        rows.append({"killed": r["killed"], "tmp_left": tmp_left, "final_after_kill": final_after_kill,
                     "pre": bool(run % 2)})
    _summary("evaluate", rows)
    assert sum(r["killed"] for r in rows) >= 1


@pytest.mark.slow
def test_sigkilled_assembly_leaves_no_partial_frame_and_reruns_to_the_same_bytes(zygote, ref, tmp_path):
    rng = np.random.default_rng(SEED + 2)
    want = ref["frame"].read_bytes()
    rows = []
    for run, delay in enumerate(_delays(rng, ref["assemble_s"])):
        folder = tmp_path / f"run{run}"
        folder.mkdir()
        frame = folder / "shot.0001.exr"
        if run % 2:
            shutil.copy(ref["frame"], frame)
        r = zygote.run("assemble", kill_after=float(delay), **_asm_kwargs(ref["tiles"], frame))
        assert r["killed"] or r["rc"] == 0, r
        tmp_left = _leftovers(folder)
        final_after_kill = frame.exists()
        if frame.exists():
            read_exr(frame)
            assert frame.read_bytes() == want
        r2 = zygote.run("assemble", **_asm_kwargs(ref["tiles"], frame))
        assert r2["rc"] == 0, r2
        assert frame.read_bytes() == want
        rows.append({"killed": r["killed"], "tmp_left": tmp_left, "final_after_kill": final_after_kill,
                     "pre": bool(run % 2)})
    _summary("assemble", rows)
    assert sum(r["killed"] for r in rows) >= 1


# --------------------------------------------------------------------------- full disk

@pytest.fixture
def small_disk(tmp_path):
    """A 64 KiB tmpfs (skipped where mounting is not permitted)."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    if shutil.which("mount") is None:
        pytest.skip("no mount command")
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)], capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({res.stderr.strip()})")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def _fill(folder: Path) -> None:
    fd = os.open(folder / "filler", os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        while True:
            os.write(fd, b"\0" * 4096)
    except OSError as err:
        assert err.errno == errno.ENOSPC
    finally:
        os.close(fd)


def test_full_disk_bake_is_a_clear_enospc_and_leaves_nothing(ref, small_disk):
    import pointsss

    with pytest.raises(OutputError) as info:
        pointsss.bake(ref["stage"], 1, small_disk / "cloud", spacing=0.2, seed=3, camera=CAMERA)
    assert "no space left on device" in str(info.value).lower()
    assert str(small_disk / "cloud") in str(info.value)
    assert sorted(p.name for p in small_disk.iterdir()) == []


@pytest.mark.parametrize("task", ["evaluate", "assemble"])
def test_full_disk_tile_and_frame_are_a_clear_enospc_and_leave_nothing(ref, small_disk, task):
    from pointsss.evaluate import assemble, evaluate_tile

    _fill(small_disk)
    out = small_disk / ("tile.0.exr" if task == "evaluate" else "shot.0001.exr")
    with pytest.raises(OutputError) as info:
        if task == "evaluate":
            kw = _eval_kwargs(ref["stage"], ref["cloud"], 0, out)
            kw["tiles"], kw["resolution"] = tuple(kw["tiles"]), tuple(kw["resolution"])
            evaluate_tile(**kw)
        else:
            assemble(**_asm_kwargs(ref["tiles"], out))
    assert "no space left on device" in str(info.value).lower()
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler"]
