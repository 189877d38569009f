"""Render a shot on this machine: bake, every tile and assembly per frame.

The embedded default: nothing needs to run beforehand. Bakes and tiles are
separate worker processes (concurrent.futures), so a frame's tiles run in
parallel over the cores while the next frame bakes. The workers die with the
render, however it ends (``pointsss.evaluate.workers``); an error, Ctrl-C or
SIGTERM cancels the queued tasks and kills the running ones at once, leaving
no half-written file under a final name.

Layout of ``out_dir``:

    <shot>.<frame:04d>.exr            the frames (``frame_pattern``, pointsss.naming; the shot is
                                       ``shot`` or the stage's file name)
    clouds/<frame>/                    the baked cloud of each frame
    tiles/<frame>/tile.<i>.exr         the tiles
    stats/<frame>/*.stats.json         bake, tile.<i>, assemble and frame Stats.1 records
    tasks/<name>.json                  what each task was made from (``pointsss.resume``)

With ``resume`` a bake, tile or assembly whose task record and outputs still
verify is skipped, as farm tasks do. Before a frame's tiles run, the tiles
and tile records an earlier render left there with another tiling are
removed (``pointsss.evaluate.stale``), so that the report counts only the
current tiling.

This module sits above the bake and the evaluation (``pointsss.shot``): it
calls both, and neither imports it.
"""

from __future__ import annotations

import contextlib
import inspect
import os
import shutil
import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any, Callable, NamedTuple

from ..atomic import TMP_PREFIX
from ..errors import InputError, NotFoundError, PointsssError
from ..limits import MAX_FRAMES, check, parse_frames
from ..naming import check_pattern, frame_path
from ..resources import allotted_cpus, thread_environment
from ..resume import (Layout, bake_up_to_date, cloud_manifest_id, fingerprint, record_done, sha256_file,
                      stage_fingerprint, up_to_date)
from ..stats.record import StatsRecorder, load_stats, write_stats
from ..evaluate.assemble import assemble
from ..evaluate.exr import COMPRESSIONS
from ..evaluate.stale import remove_other_tilings
from ..evaluate.tile import evaluate_tile
from ..evaluate.workers import DeferredSignals, WorkerPool

#: seconds without a finished task after which progress() hears ("running", done, total)
HEARTBEAT_S = 5.0
SIGNAL_POLL_S = 0.1  # how soon a deferred Ctrl-C or SIGTERM is raised while the workers run

__all__ = ["MAX_FRAMES", "bake_kwargs", "frame_path", "frame_record", "parse_frames", "render", "render_resources"]


def bake_kwargs(bake_fn: Callable[..., Any], settings: dict[str, Any]) -> dict[str, Any]:
    """The ``settings`` that ``bake_fn`` takes (all of them when it takes ``**kwargs``), None values dropped."""
    params = inspect.signature(bake_fn).parameters
    accepts_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    return {k: v for k, v in settings.items() if v is not None and (accepts_any or k in params)}


def _bake_job(stage_path: str, frame: int, cloud_dir: str, bake_settings: dict[str, Any],
              stats_path: str) -> dict[str, Any]:
    from ..bake.bake import bake

    result = bake(stage_path, frame, cloud_dir, **bake_kwargs(bake, bake_settings))
    stats = dict(result.stats)
    write_stats(stats_path, stats)
    return stats


def _tile_job(stage_path: str, frame: int, cloud_dir: str, index: int, tiles: tuple[int, int], out: str,
              stats_path: str, tile_settings: dict[str, Any]) -> dict[str, Any]:
    return evaluate_tile(stage_path, frame, cloud_dir, index, tiles, out, stats_out=stats_path, **tile_settings)


def _assemble_job(tile_paths: list[str], out: str, stats_path: str, time_metadata: bool) -> dict[str, Any]:
    return assemble(tile_paths, out, time_metadata=time_metadata, stats_out=stats_path)


def frame_record(stage_path: str, frame: int, records: list[dict[str, Any]], frame_exr: Path,
                 settings: dict[str, Any]) -> dict[str, Any]:
    """A Stats.1 record of kind "frame" summing a frame's bake, tiles and assembly:
    phases, disk and counts add up; memory takes each figure's maximum."""
    rec = StatsRecorder("frame", stage_path, float(frame), settings=settings)
    for r in records:
        for name, ph in r.get("phases", {}).items():
            rec.timer.add(name, float(ph["wall_s"]), float(ph["cpu_s"]))
        for key, v in r.get("disk", {}).items():
            if key == "chunks_total":
                rec.disk[key] = max(rec.disk.get(key, 0), int(v))
            else:
                rec.disk[key] = rec.disk.get(key, 0) + int(v)
        for key, v in r.get("counts", {}).items():
            rec.count(key, int(v))
        for key, v in r.get("memory", {}).items():
            rec.memory[key] = max(rec.memory.get(key, 0), int(v))
        rec.skipped.extend(s for s in r.get("skipped", []) if s not in rec.skipped)
    rec.outputs.append(str(frame_exr))
    out = rec.record()
    # the peak over the frame's tasks, not this process's own
    out["memory"]["peak_rss_bytes"] = max(int(r.get("memory", {}).get("peak_rss_bytes", 0)) for r in records)
    return out


def render_resources(jobs: int | None = None, threads: int | None = None) -> tuple[int, int]:
    """(worker processes, threads per worker) of a local render: ``jobs`` (default: the CPUs allotted to
    this process, pointsss.resources.allotted_cpus()) and ``threads`` (default: those CPUs / jobs)."""
    cpus = allotted_cpus()
    jobs = check("jobs", jobs) if jobs is not None else cpus
    threads = check("threads", threads) if threads else 0
    return jobs, threads or max(1, cpus // jobs)


def render(stage_path: str | os.PathLike[str], frames: str | int | list[int], out_dir: str | os.PathLike[str], *,
           tiles: str | tuple[int, int] = (2, 2), spp: int = 1, disk: bool = True, k: int | None = None,
           disk_scale: float | None = None, max_solid_angle: float | None = None, camera: str | None = None,
           resolution: str | tuple[int, int] | None = None, spacing: float | None = None,
           samples_per_mfp: float | None = None, seed: int | None = None, allow_stale_cloud: bool = False,
           time_metadata: bool = True, edge_samples: int | None = None, jobs: int | None = None,
           threads: int | None = None, bake_options: dict[str, Any] | None = None,
           progress: Callable[[str, int, int], None] | None = None, resume: bool = False, half: bool = False,
           compression: str | None = None, frame_pattern: str | None = None,
           shot: str | None = None, disk_rule: str | None = None,
           max_error: float | None = None) -> list[Path]:
    """Bake, evaluate every tile and assemble each frame; returns the frame paths.

    ``half`` / ``compression``: the EXRs' beauty pixel type and compression
    (pointsss.evaluate.exr). ``disk_rule``: the integrator's disk radius rule
    ("channel" or "scale", pointsss.evaluate.evaluate_tile); ``max_error``: the target of the tree's error
    criterion (evaluate_tile). ``frame_pattern`` / ``shot``: the frame file names
    (pointsss.naming; default ``<shot>.$F4.exr``, the shot defaulting to the
    stage's file name).

    ``progress(what, done, total)`` hears each finished task ("bake 1001",
    "tile 1001", "assemble 1001", "skip tile 1001") and, every
    ``HEARTBEAT_S`` seconds in which none finished, ("running", done, total).

    ``jobs`` worker processes (default: the CPUs allotted to this process,
    pointsss.resources.allotted_cpus()) share them; each worker's integrator,
    ray queries and BLAS get ``threads`` threads (default: allotted CPUs //
    jobs), set in the workers' environment. The workers are spawned
    processes, which import the caller's main module: a script calling
    render() must do so under ``if __name__ == "__main__":``.
    """
    from ..validate import check_output_dir, check_shot

    stage_path = str(stage_path)
    frame_pattern = check_pattern(frame_pattern)
    if compression is not None and compression not in COMPRESSIONS:
        raise InputError(f"compression {compression!r} is not one of {', '.join(COMPRESSIONS)}")
    if "://" not in stage_path and not Path(stage_path).exists():
        raise NotFoundError(f"stage {stage_path} does not exist")
    frame_list = parse_frames(frames)
    jobs, threads = render_resources(jobs, threads)
    # everything a frame needs is checked before the first bake: numbers, stage, camera, tiling, output
    checked = check_shot(stage_path, frame_list, camera=camera, resolution=resolution, tiles=tiles, need_sss=True,
                      variants=(bake_options or {}).get("variants"), purposes=(bake_options or {}).get("purposes"),
                      settings={"spp": spp, "k": k, "disk_scale": disk_scale, "max_solid_angle": max_solid_angle,
                                "edge_samples": edge_samples, "spacing": spacing, "samples_per_mfp": samples_per_mfp,
                                "seed": seed, "disk_rule": disk_rule, "max_error": max_error,
                                **(bake_options or {})})
    check_output_dir(out_dir)
    tiles = checked.tiles
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = progress or (lambda what, done, total: None)

    bake_settings = {"spacing": spacing, "samples_per_mfp": samples_per_mfp, "seed": seed, "camera": camera,
                     "resolution": resolution, **(bake_options or {})}
    tile_settings = {"spp": spp, "disk": disk, "k": k, "disk_scale": disk_scale, "max_solid_angle": max_solid_angle,
                     "camera": camera, "resolution": resolution, "allow_stale_cloud": allow_stale_cloud,
                     "threads": threads, "time_metadata": time_metadata,
                     **({"edge_samples": int(edge_samples)} if edge_samples is not None else {}),
                     **({"disk_rule": disk_rule} if disk_rule is not None else {}),
                     **({"max_error": float(max_error)} if max_error is not None else {}),
                     **({"half": True} if half else {}), **({"compression": compression} if compression else {})}
    settings = {"tiles": list(tiles), "jobs": jobs, **{k_: v for k_, v in tile_settings.items() if k_ != "threads"},
                **{k_: v for k_, v in bake_settings.items() if v is not None}}

    # the workers are spawned inside: each reads its thread counts before it loads numpy
    with thread_environment(threads, explicit=True):
        return _LocalRender(stage_path, frame_list, out, tiles, jobs=jobs, bake_settings=bake_settings,
                            tile_settings=tile_settings, settings=settings, time_metadata=time_metadata,
                            resume=resume, report=report, frame_pattern=frame_pattern, shot=shot).run()


class _Task(NamedTuple):
    kind: str  # bake, tile or assemble
    frame: int
    index: int  # the tile's, else -1
    outputs: tuple[Path, ...]
    fingerprint: str = ""


def _remove_temporaries(final: Path) -> None:
    """The temporary siblings (pointsss.atomic) a killed writer of ``final`` left."""
    with contextlib.suppress(OSError):
        for tmp in final.parent.glob(f"{TMP_PREFIX}{final.name}.*"):
            shutil.rmtree(tmp, ignore_errors=True) if tmp.is_dir() else tmp.unlink(missing_ok=True)


class _LocalRender:
    """The loop of render(): each task goes to the worker pool once its inputs
    are done (or is skipped, with ``resume``, when its outputs verify), and
    writes its task record after its outputs. Any exception (an error, Ctrl-C,
    the SIGTERM handler's) stops the pool at once: queued tasks are cancelled,
    running ones killed, and their temporaries removed."""

    def __init__(self, stage: str, frames: list[int], out: Path, tiles: tuple[int, int], *, jobs: int,
                 bake_settings: dict[str, Any], tile_settings: dict[str, Any], settings: dict[str, Any],
                 time_metadata: bool, resume: bool, report: Callable[[str, int, int], None],
                 frame_pattern: str | None = None, shot: str | None = None) -> None:
        self.stage, self.frames, self.tiles, self.jobs = stage, frames, tiles, jobs
        self.n_tiles = tiles[0] * tiles[1]
        self.bake_settings, self.tile_settings, self.settings = bake_settings, tile_settings, settings
        self.time_metadata, self.resume, self.report = time_metadata, resume, report
        self.layouts = {f: Layout(out, stage, f, frame_pattern, shot) for f in frames}
        self.bake_recs: dict[int, dict[str, Any]] = {}
        self.tile_recs: dict[int, dict[int, dict[str, Any]]] = {f: {} for f in frames}
        self.manifest_ids: dict[int, str] = {}
        self.pending: dict[Future, _Task] = {}
        self.total, self.done = len(frames) * (self.n_tiles + 2), 0
        self.stage_fp = ""
        # what the outputs depend on (threads do not change a pixel)
        self.bake_fp_settings = {k: v for k, v in bake_settings.items() if v is not None}
        self.tile_fp_settings = {k: v for k, v in tile_settings.items() if v is not None and k != "threads"}

    def run(self) -> list[Path]:
        self.pool = WorkerPool(self.jobs)
        # Ctrl-C and SIGTERM are raised between waits, never inside concurrent.futures (DeferredSignals)
        signals = DeferredSignals()
        try:
            with signals:
                if self.resume:
                    self.stage_fp = stage_fingerprint(self.stage)
                for f in self.frames:
                    self._bake(f)
                    signals.check()
                if not self.stage_fp:  # while the first bakes run
                    self.stage_fp = stage_fingerprint(self.stage)
                quiet_since = time.monotonic()
                while self.pending:
                    signals.check()
                    finished, _ = wait(list(self.pending), timeout=SIGNAL_POLL_S, return_when=FIRST_COMPLETED)
                    if finished:
                        quiet_since = time.monotonic()
                    elif time.monotonic() - quiet_since >= HEARTBEAT_S:  # a long bake or tile: say that the render is alive
                        self.report("running", self.done, self.total)
                        quiet_since = time.monotonic()
                    for fut in finished:
                        self._finished(fut, self.pending.pop(fut))
                signals.check()
            self.pool.close()
        except BaseException:
            self.pool.stop()
            for task in self.pending.values():
                for final in task.outputs:
                    _remove_temporaries(final)
            raise
        return [self.layouts[f].frame_exr for f in self.frames]

    # ------------------------------------------------------------------ bookkeeping

    def _submit(self, task: _Task, fn: Callable[..., Any], *args: Any) -> None:
        for final in task.outputs:  # what a render killed while writing them left
            _remove_temporaries(final)
        self.pending[self.pool.submit(fn, *args)] = task

    def _step(self, what: str) -> None:
        self.done += 1
        self.report(what, self.done, self.total)

    def _finished(self, fut: Future, task: _Task) -> None:
        try:
            rec = fut.result()  # re-raises the worker's error, typed
        except BrokenProcessPool as err:
            raise PointsssError(
                f"a worker process died during the {task.kind} of frame {task.frame} ({err}); if pointsss.render() "
                "is called from a script, call it under `if __name__ == \"__main__\":` (worker "
                "processes are spawned and import the main module); otherwise the machine may be out "
                "of memory: try fewer --jobs") from None
        self._step(f"{task.kind} {task.frame}")
        lay = self.layouts[task.frame]
        if task.kind == "bake":
            for w in (rec.get("settings") or {}).get("warnings") or []:
                print(f"pointsss render: warning: frame {task.frame}: {w}", file=sys.stderr)
            record_done(lay.bake_record(), self._bake_fingerprint(task.frame), task.outputs,
                        {"manifest_id": cloud_manifest_id(lay.cloud)})
            self._baked(task.frame, rec)
        elif task.kind == "tile":
            record_done(lay.tile_record(task.index), task.fingerprint, task.outputs)
            self._tile_done(task.frame, task.index, rec)
        else:
            self._assembled(task, rec)

    # ------------------------------------------------------------------ the tasks of a frame

    def _bake_fingerprint(self, f: int) -> str:
        return fingerprint(task="bake", stage=self.stage_fp, frame=f, settings=self.bake_fp_settings)

    def _bake(self, f: int) -> None:
        lay = self.layouts[f]
        lay.stats.mkdir(parents=True, exist_ok=True)
        stats = lay.stats / "bake.stats.json"
        if self.resume and bake_up_to_date(lay.bake_record(), self._bake_fingerprint(f), lay.cloud, stats):
            self._step(f"skip bake {f}")
            self._baked(f, load_stats(stats))
            return
        self._submit(_Task("bake", f, -1, (lay.cloud, stats)),
                     _bake_job, self.stage, f, str(lay.cloud), self.bake_settings, str(stats))

    def _baked(self, f: int, rec: dict[str, Any]) -> None:
        lay = self.layouts[f]
        self.bake_recs[f] = rec
        self.manifest_ids[f] = cloud_manifest_id(lay.cloud)
        lay.tiles.mkdir(parents=True, exist_ok=True)
        remove_other_tilings(lay, self.tiles)
        for i in range(self.n_tiles):
            self._tile(f, i)

    def _tile(self, f: int, i: int) -> None:
        lay = self.layouts[f]
        fp = fingerprint(task="evaluate", stage=self.stage_fp, frame=f, cloud=self.manifest_ids[f], tile=i,
                         tiles=list(self.tiles), settings=self.tile_fp_settings)
        outputs = (lay.tile(i), lay.tile_stats(i))
        if self.resume and up_to_date(lay.tile_record(i), fp, outputs):
            self._step(f"skip tile {f}")
            self._tile_done(f, i, load_stats(outputs[1]))
            return
        self._submit(_Task("tile", f, i, outputs, fp), _tile_job, self.stage, f, str(lay.cloud), i, self.tiles,
                     str(outputs[0]), str(outputs[1]), self.tile_settings)

    def _tile_done(self, f: int, i: int, rec: dict[str, Any]) -> None:
        self.tile_recs[f][i] = rec
        if len(self.tile_recs[f]) == self.n_tiles:
            self._assemble(f)

    def _assemble(self, f: int) -> None:
        lay = self.layouts[f]
        tile_paths = [lay.tile(i) for i in range(self.n_tiles)]
        fp = fingerprint(task="assemble", tiles=[sha256_file(t) for t in tile_paths],
                         time_metadata=self.time_metadata)
        outputs = (lay.frame_exr, lay.stats / "assemble.stats.json")
        if self.resume and up_to_date(lay.assemble_record(), fp, (*outputs, lay.stats / "frame.stats.json")):
            self._step(f"skip assemble {f}")
            return
        self._submit(_Task("assemble", f, -1, outputs, fp), _assemble_job, [str(p) for p in tile_paths],
                     str(lay.frame_exr), str(outputs[1]), self.time_metadata)

    def _assembled(self, task: _Task, rec: dict[str, Any]) -> None:
        f, lay = task.frame, self.layouts[task.frame]
        records = [self.bake_recs[f], *(self.tile_recs[f][i] for i in range(self.n_tiles)), rec]
        frame_stats = lay.stats / "frame.stats.json"
        write_stats(frame_stats, frame_record(self.stage, f, records, lay.frame_exr, self.settings))
        record_done(lay.assemble_record(), task.fingerprint, (*task.outputs, frame_stats))
