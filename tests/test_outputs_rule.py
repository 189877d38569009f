"""The output rule, for every writer: pointsss replaces only what it wrote there
itself, keeps the old output until the new one is complete, keeps a cloud off the
stage and off a service's roots, writes with the umask's modes, syncs before it
publishes, and removes the temporaries of runs that died (never a live one's).
"""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest

from pointsss import PointCloud, atomic
from pointsss.atomic import STALE_AGE_S, TMP_PREFIX, atomic_directory, remove_stale_temps, temp_name
from pointsss.cli.main import main as cli_main
from pointsss.cloud import store as st
from pointsss.cloud.manifest import new_manifest
from pointsss.errors import OutputError
from pointsss.outputs import CLOUD, check_cloud_path

from scenes import make_plane_stage

CAMERA = "/World/Camera"
W, H = 8, 6


# --------------------------------------------------------------------------- helpers

def snapshot(root: Path) -> dict[str, tuple[str, bytes | str | None]]:
    """Every entry under ``root`` (and ``root`` itself): kind and bytes (files) or target (links)."""
    out: dict[str, tuple[str, bytes | str | None]] = {}
    paths = [root, *sorted(root.rglob("*"))] if root.is_dir() and not root.is_symlink() else [root]
    for p in paths:
        rel = p.relative_to(root).as_posix() if p != root else "."
        if p.is_symlink():
            out[rel] = ("link", os.readlink(p))
        elif p.is_dir():
            out[rel] = ("dir", None)
        elif p.exists():
            out[rel] = ("file", p.read_bytes())
    return out


def temps(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(TMP_PREFIX))


def small_cloud(seed: int = 0) -> PointCloud:
    rng = np.random.default_rng(seed)
    n_side, spacing = 16, 0.05
    i, j = np.meshgrid(np.arange(n_side), np.arange(n_side), indexing="ij")
    xy = (np.stack([i.ravel(), j.ravel()], 1) + rng.uniform(-0.3, 0.3, (n_side * n_side, 2))) * spacing
    pos = np.concatenate([xy, np.zeros((len(xy), 1))], 1)
    n = len(pos)
    return PointCloud(pos, np.tile(np.float32([0, 0, 1]), (n, 1)), np.full(n, spacing**2, np.float32),
                      np.full((n, 3), 1.0 + seed, np.float32), chunk_size=64)


def exr_planes() -> dict[str, np.ndarray]:
    return {"R": np.full((H, W), 0.5, np.float32), "G": np.zeros((H, W), np.float32)}


def write_foreign_exr(path: Path) -> None:
    """A valid EXR another tool wrote: no pointsss attributes."""
    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage, "comments": "plate"}
    with OpenEXR.File(header, {"R": np.ones((H, W), np.float32)}) as f:
        f.write(str(path))


@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    """A shot folder with a plane stage and a cloud baked from it."""
    import pointsss

    base = tmp_path_factory.mktemp("outputs")
    shot = base / "shot"
    shot.mkdir()
    stage = make_plane_stage(shot / "stage.usda", size=2.0)
    pointsss.bake(stage, 1, base / "cloud", spacing=0.25, seed=1, camera=CAMERA)
    return {"base": base, "stage": Path(stage), "cloud": base / "cloud"}


def cli(*argv) -> int:
    return cli_main([str(a) for a in argv])


# --------------------------------------------------------------------------- the reported bake cases

def test_bake_cli_out_onto_the_shot_folder_is_refused_and_nothing_is_touched(baked, tmp_path):
    """`pointsss bake shot/stage.usda --frame 1 --out shot` used to exit 0 and delete shot/."""
    shot = tmp_path / "shot"
    shot.mkdir()
    stage = make_plane_stage(shot / "stage.usda", size=2.0)
    (shot / "comp.nk").write_text("# comp script\n")
    before = snapshot(tmp_path)
    proc = subprocess.run([sys.executable, "-m", "pointsss.cli", "bake", "shot/stage.usda", "--frame", "1",
                           "--out", "shot", "--quiet", "--spacing", "0.25"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 6, proc.stderr
    assert "cloud path shot holds the stage file shot/stage.usda" in proc.stderr
    assert snapshot(tmp_path) == before
    # the stage itself as the cloud path, and the folder above the shot
    for out in (stage, tmp_path):
        assert cli("bake", stage, "--frame", 1, "--out", out, "--quiet", "--spacing", 0.25) == 6
        assert snapshot(tmp_path) == before


def test_bake_onto_a_foreign_folder_or_file_is_refused_with_nothing_moved(baked, tmp_path, capsys):
    comp = tmp_path / "comp"
    (comp / "plates").mkdir(parents=True)
    (comp / "shot.nk").write_text("Root {}\n")
    (comp / "plates" / "plate.1001.exr").write_bytes(b"\x76\x2f\x31\x01plate")
    notes = tmp_path / "notes.txt"
    notes.write_text("keep me\n")
    before = snapshot(tmp_path)
    for out in (comp, notes, comp / "plates"):
        assert cli("bake", baked["stage"], "--frame", 1, "--out", out, "--quiet", "--spacing", 0.25) == 6
        err = capsys.readouterr().err
        if out == notes:  # refused earlier, by the check that --out names a folder
            assert f"cloud {out} is a file, not a folder" in err
        else:
            assert f"refusing to replace {out}" in err and "nothing was moved or deleted" in err
        assert snapshot(tmp_path) == before


def test_bake_replaces_its_own_cloud_and_an_empty_folder(baked, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli("bake", baked["stage"], "--frame", 1, "--out", empty, "--quiet", "--spacing", 0.25) == 0
    first = json.loads((empty / "manifest.json").read_text())["id"]
    assert cli("bake", baked["stage"], "--frame", 1, "--out", empty, "--quiet", "--spacing", 0.25, "--seed", 7) == 0
    second = st.open_cloud(empty)
    assert second.manifest["id"] != first and second.check() == []
    assert temps(tmp_path) == []


def test_a_cloud_may_not_hold_a_layer_of_the_stage(tmp_path):
    """A sublayer of the shot inside the cloud folder: replacing the cloud would delete the shot's layer."""
    from pxr import Sdf

    import pointsss

    cloud = tmp_path / "looks"
    st.write_cloud(cloud, small_cloud(), new_manifest(frame=1), chunks_per_shard=64)  # an earlier cloud of ours
    make_plane_stage(cloud / "plane.usda", size=2.0)  # that a layer of the shot was then put into
    shot = Sdf.Layer.CreateNew(str(tmp_path / "shot.usda"))
    shot.subLayerPaths.append("./looks/plane.usda")
    shot.Save()
    before = snapshot(tmp_path)
    with pytest.raises(OutputError, match=r"holds the stage file .*looks/plane.usda"):
        pointsss.bake(tmp_path / "shot.usda", 1, cloud, spacing=0.25, camera=CAMERA)
    assert snapshot(tmp_path) == before


def test_check_cloud_path_refuses_roots_and_the_stage_through_links(tmp_path):
    shot = tmp_path / "shot"
    shot.mkdir()
    (shot / "stage.usda").write_text("#usda 1.0\n")
    (tmp_path / "link").symlink_to(shot, target_is_directory=True)
    with pytest.raises(OutputError, match="holds the stage file"):
        check_cloud_path(tmp_path / "link", shot / "stage.usda")
    with pytest.raises(OutputError, match="is the stage file"):
        check_cloud_path(tmp_path / "link" / "stage.usda", shot / "stage.usda")
    with pytest.raises(OutputError, match="is the root"):
        check_cloud_path(tmp_path / "srv", None, roots=[tmp_path / "srv"])
    with pytest.raises(OutputError, match="holds the root"):
        check_cloud_path(tmp_path, None, roots=[tmp_path / "srv" / "inner"])
    with pytest.raises(OutputError, match="filesystem root"):
        check_cloud_path("/", None)
    assert check_cloud_path(tmp_path / "srv" / "cloud", shot / "stage.usda", roots=[tmp_path / "srv"]) == \
        (tmp_path / "srv" / "cloud").resolve()
    assert check_cloud_path(tmp_path / "cloud", "omniverse://host/shot.usd") == (tmp_path / "cloud").resolve()


# --------------------------------------------------------------------------- the bake service

def test_bake_service_refuses_a_cloud_uri_that_is_or_holds_a_root(tmp_path):
    from pointsss.services.client import BakeClient
    from pointsss.services.local import spawn

    root = tmp_path / "root"
    inner = root / "a" / "b"
    inner.mkdir(parents=True)
    make_plane_stage(root / "shot.usda", size=2.0)
    (root / "other-cloud").mkdir()
    (root / "other-cloud" / "manifest.json").write_text('{"schema": "PointCloud.1"}\n')
    (inner / "plate.exr").write_bytes(b"plate")
    before = snapshot(root)
    with spawn("bake", roots=[root, inner]) as server, BakeClient(server.address, token="", retries=0) as client:
        for cloud, why in ((".", "is the root"), (str(root), "is the root"), ("a/b", "is the root"),
                           ("a", "holds the root"), ("a/../a/b/..", "holds the root")):
            with pytest.raises(OutputError, match=why):
                client.bake("shot.usda", 1, cloud, spacing=0.25, camera=CAMERA)
            assert snapshot(root) == before, cloud
        r = client.bake("shot.usda", 1, "cloud", spacing=0.25, camera=CAMERA)
        assert r.path == root.resolve() / "cloud"


# --------------------------------------------------------------------------- foreign files at every writer's path

def _w_cloud(path: Path, ctx) -> None:
    st.write_cloud(path, small_cloud(), new_manifest(frame=1), chunks_per_shard=64)


def _w_exr(path: Path, ctx) -> None:
    from pointsss.evaluate.exr import write_exr

    write_exr(path, exr_planes(), (0, 0, W, H), (W, H), {"frame": "1"})


def _w_stats(path: Path, ctx) -> None:
    from pointsss.stats.record import StatsRecorder

    StatsRecorder("tile", "shot.usda", 1.0).write(path)


def writer_context(base: Path, cloud: Path, monkeypatch) -> dict:
    """What the writers read: a render folder with one stats record, a stage for the jobs, a cloud."""
    from pointsss.stats.record import StatsRecorder

    root = base / "render"
    (root / "stats").mkdir(parents=True)
    rec = StatsRecorder("bake", "shot.usda", 1.0)
    rec.count("samples", 10)
    rec.write(root / "stats" / "bake.stats.json")
    (base / "sh010.usda").write_text("#usda 1.0\n")
    monkeypatch.setenv("HOME", str(base / "home"))  # pyoutline keeps its session under $HOME
    return {"report_root": root, "stage": base / "sh010.usda", "cloud": cloud, "job_out": base / "out"}


def _w_report(fmt: str):
    def write(path: Path, ctx) -> None:
        from pointsss.stats.report import write_report

        with open(os.devnull, "w") as devnull:
            write_report(ctx["report_root"], fmt, path, save=False, stdout=devnull)
    return write


def _w_report_json(path: Path, ctx) -> None:
    from pointsss.stats.report import build_report, save_report_json

    assert path.name == "report.json"
    save_report_json(build_report(ctx["report_root"]), path.parent)


def _job_spec(ctx):
    from pointsss.farm.job import JobSpec

    return JobSpec(stage=ctx["stage"], frames=[1, 2], tiles=(1, 1), output_dir=ctx["job_out"])


def _w_openjd(path: Path, ctx) -> None:
    from pointsss.farm import openjd

    openjd.write_job(_job_spec(ctx), path.parent)


def _w_opencue(path: Path, ctx) -> None:
    from pointsss.farm import opencue

    opencue.write_job(_job_spec(ctx), path.parent)


def _w_task_record(path: Path, ctx) -> None:
    from pointsss.resume import record_done

    record_done(path, "f" * 64, [path.parent / "x.exr"])


def _w_sidecar(path: Path, ctx) -> None:
    from pointsss.cloud.store import open_cloud
    from pointsss.usd_out.sidecar import write_sidecar

    write_sidecar(path.parent, open_cloud(ctx["cloud"]).manifest)


def _w_preview(path: Path, ctx) -> None:
    from pointsss.usd_out.preview import export_points

    export_points(ctx["cloud"], path)


# writer, the file name it writes, whether its output is a folder
WRITERS = {
    "cloud": (_w_cloud, "cloud", True),
    "tile_exr": (_w_exr, "tile.0.exr", False),
    "stats": (_w_stats, "tile.0.stats.json", False),
    "report_html": (_w_report("html"), "report.html", False),
    "report_md": (_w_report("md"), "report.md", False),
    "report_csv": (_w_report("csv"), "report.csv", False),
    "report_table": (_w_report("table"), "report.txt", False),
    "report_json_format": (_w_report("json"), "report-out.json", False),
    "report_json": (_w_report_json, "report.json", False),
    "openjd_template": (_w_openjd, "template.yaml", False),
    "openjd_params": (_w_openjd, "params.json", False),
    "openjd_bundle_params": (_w_openjd, "parameter_values.yaml", False),
    "opencue_xml": (_w_opencue, "job.xml", False),
    "task_record": (_w_task_record, "bake.json", False),
    "sidecar": (_w_sidecar, "pointsss.usda", False),
    "preview": (_w_preview, "preview.usda", False),
}


def _foreigners(path: Path, is_dir: bool):
    """Things a person may have at an output path: each makes what is there, and what it holds."""
    def text(p):
        p.write_text('{"schema": "Something.1", "from": "another tool"}\n')

    def exr(p):
        write_foreign_exr(p)

    def folder(p):
        p.mkdir()
        (p / "shot.nk").write_text("Root {}\n")

    def usd(p):
        p.write_text('#usda 1.0\ndef Xform "Set" {}\n')

    def link(p):
        target = p.parent / "elsewhere"
        target.mkdir(exist_ok=True)
        (target / "real").write_text("real\n")
        p.symlink_to(target / "real")

    out = {"text": text, "link": link, "folder": folder}
    if is_dir:
        out["manifestless_store"] = lambda p: (p.mkdir(), (p / "zarr.json").write_text('{"zarr_format": 3}\n'))
    else:
        out["exr"] = exr
        out["usd"] = usd
    return out


@pytest.mark.parametrize("writer", sorted(WRITERS))
def test_a_foreign_file_at_each_writers_path_is_left_byte_for_byte(writer, baked, tmp_path, monkeypatch):
    write, name, is_dir = WRITERS[writer]
    ctx = writer_context(tmp_path, baked["cloud"], monkeypatch)
    # first: a fresh write, then the same writer over its own output
    own = tmp_path / "own"
    own.mkdir()
    write(own / name, ctx)
    write(own / name, ctx)
    assert (own / name).exists() and temps(own) == []
    assert CLOUD.test(own / name) if is_dir else (own / name).is_file()
    for kind, make in _foreigners(tmp_path, is_dir).items():
        case = tmp_path / f"foreign-{kind}"
        case.mkdir()
        make(case / name)
        before = snapshot(case), snapshot(tmp_path / "elsewhere")
        with pytest.raises(OutputError, match="refusing to replace") as info:
            write(case / name, ctx)
        assert str(case / name) in str(info.value)
        assert (snapshot(case), snapshot(tmp_path / "elsewhere")) == before, kind
        assert temps(case) == [], kind


def test_an_exr_over_a_folder_or_a_plate_is_refused(tmp_path):
    plate = tmp_path / "plate.exr"
    write_foreign_exr(plate)
    before = plate.read_bytes()
    with pytest.raises(OutputError, match="not an EXR written by pointsss"):
        _w_exr(plate, {})
    assert plate.read_bytes() == before
    (tmp_path / "dir.exr").mkdir()
    with pytest.raises(OutputError, match="it is a directory"):
        _w_exr(tmp_path / "dir.exr", {})


# --------------------------------------------------------------------------- modes follow the umask

def _mode(p: Path) -> int:
    return stat.S_IMODE(p.lstat().st_mode)


@pytest.mark.parametrize("umask", [0o022, 0o002])
def test_every_writer_writes_with_the_umask_modes(umask, baked, tmp_path, monkeypatch):
    import pointsss

    old = os.umask(umask)
    try:
        ctx = writer_context(tmp_path, baked["cloud"], monkeypatch)
        out = tmp_path / "new" / "clouds"  # parents that do not exist yet
        pointsss.bake(baked["stage"], 1, out / "0001", spacing=0.25, seed=1, camera=CAMERA)
        for name, (write, fname, _) in WRITERS.items():
            if name != "cloud":
                d = tmp_path / name
                d.mkdir()
                write(d / fname, ctx)
                write(d / fname, ctx)  # a replace keeps the modes too
    finally:
        os.umask(old)
    files, dirs = 0o666 & ~umask, 0o777 & ~umask
    checked = 0
    for p in [tmp_path / "new", *tmp_path.rglob("*")]:
        if p.is_symlink() or "home" in p.relative_to(tmp_path).parts:
            continue
        want = dirs if p.is_dir() else files
        assert _mode(p) == want, f"{p}: {oct(_mode(p))}, expected {oct(want)}"
        checked += 1
    assert checked > 60


def test_cli_bake_under_umask_002_gives_group_writable_outputs(baked, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "pointsss.cli", "bake", str(baked["stage"]), "--frame", "1",
                           "--out", str(tmp_path / "cloud"), "--quiet", "--spacing", "0.25"],
                          capture_output=True, text=True, timeout=300, preexec_fn=lambda: os.umask(0o002))
    assert proc.returncode == 0, proc.stderr
    for p in [tmp_path / "cloud", *(tmp_path / "cloud").rglob("*")]:
        assert _mode(p) == (0o775 if p.is_dir() else 0o664), p


# --------------------------------------------------------------------------- faults at each step of a replace

FS_STEPS = ("mkdir", "open", "fsync", "rename", "replace", "chmod")


class Faults:
    """Stand-ins for the os and shutil modules of pointsss.atomic that fail the n-th filesystem step."""

    def __init__(self, fail_at: int | None = None, *, flush: bool = True) -> None:
        """``flush=False``: fsync is recorded but the disk is not flushed (a sweep of hundreds of replaces)."""
        import threading

        self.fail_at, self.calls, self.events, self._lock = fail_at, 0, [], threading.Lock()
        self.os = types.SimpleNamespace(**{k: getattr(os, k) for k in dir(os) if not k.startswith("__")})
        self.shutil = types.SimpleNamespace(rmtree=self._step("rmtree", __import__("shutil").rmtree))
        for name in FS_STEPS:
            real = getattr(os, name) if flush or name != "fsync" else (lambda fd: None)
            setattr(self.os, name, self._step(name, real))
        self.os.path = os.path

    def _step(self, name, real):
        def call(*args, **kwargs):
            where = os.readlink(f"/proc/self/fd/{args[0]}") if name == "fsync" else (args[:2] if args else ())
            with self._lock:  # a store's files are synced from several threads: events[n] is call n
                n, self.calls = self.calls, self.calls + 1
                self.events.append((name, where))
            if n == self.fail_at:
                raise OSError(5, f"injected fault at {name}")
            return real(*args, **kwargs)
        return call

    def install(self, monkeypatch) -> None:
        monkeypatch.setattr(atomic, "os", self.os)
        monkeypatch.setattr(atomic, "shutil", self.shutil)


def _replace_store(final: Path, template: Path, faults: Faults, monkeypatch) -> None:
    import shutil

    with monkeypatch.context() as m:
        faults.install(m)
        with atomic_directory(final, ours=CLOUD) as tmp:
            shutil.copytree(template, tmp, dirs_exist_ok=True)


def test_a_fault_at_any_step_of_a_store_replace_leaves_the_old_store_whole(tmp_path, monkeypatch):
    import shutil

    template, baked_before = tmp_path / "template", tmp_path / "before"
    st.write_cloud(template, small_cloud(seed=2), new_manifest(frame=1), chunks_per_shard=64)
    st.write_cloud(baked_before, small_cloud(seed=1), new_manifest(frame=1), chunks_per_shard=64)
    final = tmp_path / "work" / "cloud"
    shutil.copytree(baked_before, final)
    old, new = snapshot(final), snapshot(template)

    def restore() -> None:
        shutil.rmtree(final)
        shutil.copytree(baked_before, final)
        for name in temps(final.parent):  # an old store whose removal was the failed step
            shutil.rmtree(final.parent / name)

    # the steps of one replace, in order; syncing the store's files is one step per file and folder, of
    # which the first and last few are failed (each of them alike: an fsync of something inside the temporary)
    probe = Faults(flush=False)
    _replace_store(final, template, probe, monkeypatch)
    restore()
    tmp = next(Path(e[1][0]) for e in probe.events if e[0] == "mkdir")
    inside = [n for n, e in enumerate(probe.events)
              if e[0] in ("open", "fsync") and Path(e[1] if e[0] == "fsync" else e[1][0]).is_relative_to(tmp)
              and Path(e[1] if e[0] == "fsync" else e[1][0]) != tmp]
    assert len(inside) > 100  # every file and folder of the store is synced
    steps = [n for n in range(len(probe.events)) if n not in inside[4:-4]]
    assert {e[0] for e in probe.events} >= {"mkdir", "open", "fsync", "rename", "rmtree"}

    failed = []
    for i in steps:
        faults = Faults(fail_at=i, flush=False)
        try:
            _replace_store(final, template, faults, monkeypatch)
        except OutputError:
            failed.append(probe.events[i][0])
            assert snapshot(final) == old, f"old store damaged by a fault at step {i}: {probe.events[i]}"
            assert temps(final.parent) == [], i
            continue
        # a fault after the swap (the parent's fsync, removing the old store) is no failure
        assert snapshot(final) == new, f"step {i}: {probe.events[i]}"
        assert all("-old-" in name for name in temps(final.parent))
        restore()
    assert {"mkdir", "open", "fsync", "rename"} <= set(failed)
    _replace_store(final, template, Faults(), monkeypatch)
    assert snapshot(final) == new and st.open_cloud(final).check() == []


@pytest.mark.parametrize("step", ["rename", "rmtree", "fsync"])
def test_a_fault_during_a_real_store_write_keeps_the_earlier_store(step, tmp_path, monkeypatch):
    final = tmp_path / "cloud"
    st.write_cloud(final, small_cloud(seed=1), new_manifest(frame=1), chunks_per_shard=64)
    old = snapshot(final)
    old_id = st.open_cloud(final).manifest["id"]
    # where the first rename / fsync, or the last rmtree, of a replace falls
    st.write_cloud(tmp_path / "probe", small_cloud(seed=3), new_manifest(frame=1), chunks_per_shard=64)
    probe = Faults()
    with monkeypatch.context() as m:
        probe.install(m)
        st.write_cloud(tmp_path / "probe", small_cloud(seed=3), new_manifest(frame=1), chunks_per_shard=64)
    index = [n for n, (name, _where) in enumerate(probe.events) if name == step]
    fail_at = index[-1] if step == "rmtree" else index[0]
    faults = Faults(fail_at=fail_at)
    with monkeypatch.context() as m:
        faults.install(m)
        if step == "rmtree":  # the new store is in place; the old one's removal failing is no error
            st.write_cloud(final, small_cloud(seed=3), new_manifest(frame=1), chunks_per_shard=64)
            assert st.open_cloud(final).manifest["id"] != old_id
            return
        with pytest.raises(OutputError, match="injected fault"):
            st.write_cloud(final, small_cloud(seed=3), new_manifest(frame=1), chunks_per_shard=64)
    assert snapshot(final) == old and st.open_cloud(final).manifest["id"] == old_id
    assert st.open_cloud(final).check() == []


def test_when_the_swap_and_its_undo_both_fail_the_old_store_is_kept_and_named(tmp_path, monkeypatch):
    final = tmp_path / "cloud"
    st.write_cloud(final, small_cloud(seed=1), new_manifest(frame=1), chunks_per_shard=64)
    old = snapshot(final)

    def failing_after_aside(src, dst):
        if Path(src) == final:
            return os.rename(src, dst)
        raise OSError(5, "injected fault")

    faults = Faults()
    faults.os.rename = failing_after_aside
    with monkeypatch.context() as m:
        faults.install(m)
        with pytest.raises(OutputError, match="nor the old one back: it is kept as") as info:
            st.write_cloud(final, small_cloud(seed=3), new_manifest(frame=1), chunks_per_shard=64)
    kept = Path(str(info.value).split("it is kept as ", 1)[1].split(";", 1)[0])
    assert not final.exists() and snapshot(kept) == old
    # a later write never removes a renamed-aside store whose final name is missing
    remove_stale_temps(tmp_path)
    proc = subprocess.run([sys.executable, "-c", "import sys; from pointsss.atomic import remove_stale_temps;"
                           "remove_stale_temps(sys.argv[1])", str(tmp_path)], timeout=120)
    assert proc.returncode == 0 and snapshot(kept) == old


def test_a_fault_at_any_step_of_a_file_replace_leaves_the_old_file(tmp_path, monkeypatch):
    from pointsss.evaluate.exr import write_exr

    for path, write in ((tmp_path / "tile.stats.json", _w_stats), (tmp_path / "tile.exr", _w_exr)):
        write(path, {})
        old = path.read_bytes()
        for i in range(1000):
            faults = Faults(fail_at=i, flush=False)
            with monkeypatch.context() as m:
                faults.install(m)
                try:
                    if path.suffix == ".exr":
                        write_exr(path, {"R": np.full((H, W), 2.0, np.float32)}, (0, 0, W, H), (W, H), {"f": "2"})
                    else:
                        write(path, {})
                except OutputError:
                    assert path.read_bytes() == old, (i, faults.events[-1])
                    assert temps(tmp_path) == []
                    continue
            if faults.calls <= i:
                break
        assert i > 3


def test_files_and_folders_are_synced_before_the_rename_that_publishes_them(tmp_path, monkeypatch):
    final = tmp_path / "cloud"
    faults = Faults()
    with monkeypatch.context() as m:
        faults.install(m)
        st.write_cloud(final, small_cloud(), new_manifest(frame=1), chunks_per_shard=64)
        _w_stats(tmp_path / "x.stats.json", {})
    names = [e[0] for e in faults.events]
    publish = next(n for n, e in enumerate(faults.events) if e[0] == "rename" and Path(e[1][1]) == final)
    tmp = Path(faults.events[publish][1][0])
    synced = {Path(e[1]) for e in faults.events[:publish] if e[0] == "fsync"}
    inside = {tmp / p.relative_to(final) for p in final.rglob("*")}
    assert inside and inside <= synced and tmp in synced
    assert any(e[0] == "fsync" and Path(e[1]) == tmp_path for e in faults.events[publish:])
    rep = next(n for n, e in enumerate(faults.events) if e[0] == "replace")
    src = Path(faults.events[rep][1][0])
    assert ("fsync", str(src)) in [(e[0], e[1]) for e in faults.events[:rep]]
    assert "fsync" in names[rep + 1:]


# --------------------------------------------------------------------------- stale temporaries

_HOLD = """
import sys, time
from pointsss.atomic import atomic_directory, atomic_file
path = sys.argv[1]
cm = atomic_directory(path) if sys.argv[2] == "dir" else atomic_file(path)
with cm as tmp:
    (tmp / "part").write_bytes(b"half") if sys.argv[2] == "dir" else tmp.write_bytes(b"half")
    print("writing", flush=True)
    time.sleep(600)
"""


def test_a_killed_writers_temporaries_are_removed_by_a_later_write_and_a_live_ones_are_not(tmp_path):
    writers = []
    for kind, name in (("file", "a.stats.json"), ("dir", "cloud")):
        proc = subprocess.Popen([sys.executable, "-c", _HOLD, str(tmp_path / name), kind], stdout=subprocess.PIPE,
                                text=True)
        assert proc.stdout.readline().strip() == "writing"
        writers.append(proc)
    try:
        live = temps(tmp_path)
        assert len(live) == 2
        _w_stats(tmp_path / "b.stats.json", {})  # a concurrent write beside them
        assert temps(tmp_path) == live
    finally:
        for proc in writers:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            proc.stdout.close()
    assert temps(tmp_path) == live  # SIGKILL leaves them
    _w_stats(tmp_path / "b.stats.json", {})
    assert temps(tmp_path) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.stats.json"]


def test_stale_temporaries_by_host_pid_and_age(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    here = temp_name("x").rsplit(".", 1)[1].split("-p")[0]  # this host, as temporary names spell it
    old_time = time.time() - STALE_AGE_S - 3600

    def make(name, *, folder=False, aged=False):
        p = tmp_path / name
        if folder:
            p.mkdir()
            (p / "f").write_text("x")
        else:
            p.write_text("x")
        if aged:
            for q in (p, *p.rglob("*")):
                os.utime(q, (old_time, old_time))
        return p.name

    removed = {
        make(f"{TMP_PREFIX}a.exr.{here}-p{dead_pid}-0123abcd.exr"),
        make(f"{TMP_PREFIX}cloud.{here}-p{dead_pid}-0123abcd", folder=True),
        make(f"{TMP_PREFIX}b.json.otherhost-p{os.getpid()}-0123abcd", aged=True),
        make(f"{TMP_PREFIX}c.json.0123abcd", aged=True),  # an older pointsss's name
        make(f"{TMP_PREFIX}cloud.{here}-p{dead_pid}-old-0123abcd", folder=True),  # its final name exists:
    }
    (tmp_path / "cloud").mkdir()
    kept = {
        make(f"{TMP_PREFIX}d.exr.{here}-p{os.getppid()}-0123abcd.exr"),  # a live writer
        make(f"{TMP_PREFIX}e.exr.otherhost-p{dead_pid}-0123abcd.exr"),  # another host's, recent
        make(f"{TMP_PREFIX}f.json.0123abcd"),  # old-style, recent
        make(f"{TMP_PREFIX}g.json.otherhost-p1-0123abcd", folder=True, aged=True),
        make(f"{TMP_PREFIX}gone.{here}-p{dead_pid}-old-0123abcd", folder=True),  # final missing: kept
    }
    # the aged folder whose content changed recently stays
    os.utime(tmp_path / f"{TMP_PREFIX}g.json.otherhost-p1-0123abcd" / "f", None)
    assert {p.name for p in remove_stale_temps(tmp_path)} == removed
    assert set(temps(tmp_path)) == kept
