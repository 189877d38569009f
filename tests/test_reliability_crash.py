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


# --------------------------------------------------------------------------- farm tasks and --resume

FARM_RUNS = 12
TASKS = ["bake", "evaluate:0", "evaluate:1", "evaluate:2", "evaluate:3", "assemble"]


def _task_argv(stage, out_dir, task: str, resume: bool) -> list[str]:
    kind, _, tile = task.partition(":")
    settings = {"spacing": 0.2, "seed": 3, "camera": CAMERA, "resolution": list(RESOLUTION)}
    argv = [kind, "--stage", str(stage), "--frame", "1", "--tiles", "2x2", "--out-dir", str(out_dir),
            "--settings", json.dumps(settings), "--report", "false", "--resume", "true" if resume else "false"]
    return argv + (["--tile", tile] if tile else [])


def _task_outputs(out_dir: Path, task: str) -> list[Path]:
    kind, _, tile = task.partition(":")
    stats, tasks = out_dir / "stats" / "0001", out_dir / "tasks"
    if kind == "bake":
        return [out_dir / "clouds" / "0001", stats / "bake.stats.json", tasks / "bake.0001.json"]
    if kind == "evaluate":
        return [out_dir / "tiles" / "0001" / f"tile.{tile}.exr", stats / f"tile.{tile}.stats.json",
                tasks / f"evaluate.0001.{tile}.json"]
    return [out_dir / "shot.0001.exr", stats / "frame.stats.json", stats / "assemble.stats.json",
            tasks / "assemble.0001.json"]


@pytest.fixture(scope="module")
def farm_ref(zygote, ref, tmp_path_factory):
    base = tmp_path_factory.mktemp("farm_ref")
    stage = shutil.copy(ref["stage"], base / "shot.usda")
    job = base / "job"
    times = {}
    for task in TASKS:
        r = zygote.run("task", argv=_task_argv(stage, job, task, resume=False))
        assert r["rc"] == 0, (task, r)
        times[task] = r["elapsed"]
    return {"stage": stage, "job": job, "times": times, "frame": (job / "shot.0001.exr").read_bytes(),
            "tiles": [(job / "tiles" / "0001" / f"tile.{i}.exr").read_bytes() for i in range(4)]}


@pytest.mark.slow
def test_sigkilled_farm_task_is_redone_by_resume_never_skipped(zygote, farm_ref, tmp_path):
    """A farm task killed before it finished has no task record (it is written
    after the outputs), so the retried job with --resume redoes it and skips
    the rest; the frame comes out byte for byte as the uninterrupted job's."""
    rng = np.random.default_rng(SEED + 3)
    redone = skipped = killed = 0
    for run in range(FARM_RUNS):
        job = tmp_path / f"run{run}" / "job"
        shutil.copytree(farm_ref["job"], job)
        victim = TASKS[int(rng.integers(len(TASKS)))]
        for p in _task_outputs(job, victim):  # the victim has not run yet
            shutil.rmtree(p) if p.is_dir() else p.unlink()
        delay = float(rng.uniform(0.0, 1.1 * farm_ref["times"][victim]))
        r = zygote.run("task", kill_after=delay, argv=_task_argv(farm_ref["stage"], job, victim, resume=True))
        assert r["killed"] or r["rc"] == 0, r
        killed += r["killed"]
        untouched = {t: _task_outputs(job, t)[0].stat().st_mtime_ns for t in TASKS if t != victim}
        for task in TASKS:  # the farm retries the whole job with --resume
            r2 = zygote.run("task", argv=_task_argv(farm_ref["stage"], job, task, resume=True))
            assert r2["rc"] == 0, (victim, task, r2)
        # the tasks that had finished were skipped, not redone
        assert {t: _task_outputs(job, t)[0].stat().st_mtime_ns for t in untouched} == untouched, victim
        skipped += len(untouched)
        for i in range(4):
            assert (job / "tiles" / "0001" / f"tile.{i}.exr").read_bytes() == farm_ref["tiles"][i], (victim, i)
        assert (job / "shot.0001.exr").read_bytes() == farm_ref["frame"], victim
        record = _task_outputs(job, victim)[-1]
        assert json.loads(record.read_text())["fingerprint"]
        redone += 1
    print(f"\nfarm tasks: {FARM_RUNS} runs, {killed} victims killed, each job retried with --resume to the "
          f"reference bytes ({skipped} finished tasks skipped, {redone} victims redone)")
    assert killed >= 1 and redone == FARM_RUNS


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
    assert str(info.value).count("cannot write") <= 1, str(info.value)  # said once, not wrapped twice
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler"]


def test_full_disk_on_the_command_line_is_one_line_and_exit_6(ref, small_disk, capsys):
    from pointsss.cli.main import main

    code = main(["bake", str(ref["stage"]), "--frame", "1", "--out", str(small_disk / "cloud"), "--spacing", "0.2",
                 "--camera", CAMERA, "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 6
    assert len(err.splitlines()) == 1 and "no space left on device" in err.lower() and "Traceback" not in err
    assert sorted(p.name for p in small_disk.iterdir()) == []
