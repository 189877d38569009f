"""Render a shot on this machine: bake, every tile and assembly per frame.

The embedded default: nothing needs to run beforehand. Bakes and tiles are
separate worker processes (concurrent.futures), so a frame's tiles run in
parallel over the cores while the next frame bakes.

Layout of ``out_dir``:

    <stage stem>.<frame:04d>.exr      the frames
    clouds/<frame>/                    the baked cloud of each frame
    tiles/<frame>/tile.<i>.exr         the tiles
    stats/<frame>/*.stats.json         bake, tile.<i>, assemble and frame Stats.1 records
"""

from __future__ import annotations

import inspect
import multiprocessing
import os
import sys
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any, Callable

from ..errors import NotFoundError, PointsssError
from ..limits import MAX_FRAMES, check, parse_frames
from ..stats.record import StatsRecorder, write_stats
from .assemble import assemble
from .tile import evaluate_tile

__all__ = ["MAX_FRAMES", "assemble", "evaluate_tile", "frame_path", "frame_record", "parse_frames", "render"]


def frame_path(out_dir: str | os.PathLike[str], stage_path: str | os.PathLike[str], frame: int) -> Path:
    """DIR/<stage stem>.<frame, 4 digits>.exr (VFX convention, e.g. shot.1001.exr)."""
    stem = Path(str(stage_path)).name.split(".")[0] or "shot"
    return Path(out_dir) / f"{stem}.{int(frame):04d}.exr"


def _bake_kwargs(bake_fn: Callable[..., Any], settings: dict[str, Any]) -> dict[str, Any]:
    params = inspect.signature(bake_fn).parameters
    accepts_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    return {k: v for k, v in settings.items() if v is not None and (accepts_any or k in params)}


def _bake_job(stage_path: str, frame: int, cloud_dir: str, bake_settings: dict[str, Any],
              stats_path: str) -> dict[str, Any]:
    from ..bake.bake import bake

    result = bake(stage_path, frame, cloud_dir, **_bake_kwargs(bake, bake_settings))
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


def render(stage_path: str | os.PathLike[str], frames: str | int | list[int], out_dir: str | os.PathLike[str], *,
           tiles: str | tuple[int, int] = (2, 2), spp: int = 1, disk: bool = True, k: int | None = None,
           disk_scale: float | None = None, max_solid_angle: float | None = None, camera: str | None = None,
           resolution: str | tuple[int, int] | None = None, spacing: float | None = None,
           samples_per_mfp: float | None = None, seed: int | None = None, allow_stale_cloud: bool = False,
           time_metadata: bool = True, edge_samples: int | None = None, jobs: int | None = None, bake_options: dict[str, Any] | None = None,
           progress: Callable[[str, int, int], None] | None = None) -> list[Path]:
    """Bake, evaluate every tile and assemble each frame; returns the frame paths.

    ``jobs`` worker processes (default: the CPU count) share the cores; each
    tile's integrator gets cpu_count // jobs threads. The workers are spawned
    processes, which import the caller's main module: a script calling
    render() must do so under ``if __name__ == "__main__":``.
    """
    from ..validate import check_output_dir, check_shot

    stage_path = str(stage_path)
    if "://" not in stage_path and not Path(stage_path).exists():
        raise NotFoundError(f"stage {stage_path} does not exist")
    frame_list = parse_frames(frames)
    cpus = os.cpu_count() or 1
    jobs = check("jobs", jobs) if jobs is not None else cpus
    # everything a frame needs is checked before the first bake: numbers, stage, camera, tiling, output
    shot = check_shot(stage_path, frame_list, camera=camera, resolution=resolution, tiles=tiles, need_sss=True,
                      variants=(bake_options or {}).get("variants"), purposes=(bake_options or {}).get("purposes"),
                      settings={"spp": spp, "k": k, "disk_scale": disk_scale, "max_solid_angle": max_solid_angle,
                                "edge_samples": edge_samples, "spacing": spacing, "samples_per_mfp": samples_per_mfp,
                                "seed": seed, **(bake_options or {})})
    check_output_dir(out_dir)
    tiles = shot.tiles
    n_tiles = tiles[0] * tiles[1]
    threads = max(1, cpus // jobs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = progress or (lambda what, done, total: None)

    bake_settings = {"spacing": spacing, "samples_per_mfp": samples_per_mfp, "seed": seed, "camera": camera,
                     "resolution": resolution, **(bake_options or {})}
    tile_settings = {"spp": spp, "disk": disk, "k": k, "disk_scale": disk_scale, "max_solid_angle": max_solid_angle,
                     "camera": camera, "resolution": resolution, "allow_stale_cloud": allow_stale_cloud,
                     "threads": threads, "time_metadata": time_metadata,
                     **({"edge_samples": int(edge_samples)} if edge_samples is not None else {})}
    settings = {"tiles": list(tiles), "jobs": jobs, **{k_: v for k_, v in tile_settings.items() if k_ != "threads"},
                **{k_: v for k_, v in bake_settings.items() if v is not None}}

    paths = {f: frame_path(out, stage_path, f) for f in frame_list}
    records: dict[int, list[dict[str, Any]]] = {f: [] for f in frame_list}
    tiles_left: dict[int, int] = {}
    total_tasks = len(frame_list) * (n_tiles + 2)
    done_tasks = 0

    def dirs(f: int) -> tuple[Path, Path, Path]:
        return out / "clouds" / f"{f:04d}", out / "tiles" / f"{f:04d}", out / "stats" / f"{f:04d}"

    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
        pending: dict[Future, tuple[str, int, int]] = {}
        for f in frame_list:
            cloud, tdir, sdir = dirs(f)
            sdir.mkdir(parents=True, exist_ok=True)
            fut = pool.submit(_bake_job, stage_path, f, str(cloud), bake_settings, str(sdir / "bake.stats.json"))
            pending[fut] = ("bake", f, -1)
        try:
            while pending:
                finished, _ = wait(list(pending), return_when=FIRST_COMPLETED)
                for fut in finished:
                    kind, f, index = pending.pop(fut)
                    try:
                        rec = fut.result()  # re-raises the worker's error, typed
                    except BrokenProcessPool as err:
                        raise PointsssError(
                            f"a worker process died during the {kind} of frame {f} ({err}); if pointsss.render() "
                            "is called from a script, call it under `if __name__ == \"__main__\":` (worker "
                            "processes are spawned and import the main module); otherwise the machine may be out "
                            "of memory: try fewer --jobs") from None
                    records[f].append(rec)
                    done_tasks += 1
                    report(f"{kind} {f}", done_tasks, total_tasks)
                    cloud, tdir, sdir = dirs(f)
                    if kind == "bake":
                        for w in (rec.get("settings") or {}).get("warnings") or []:
                            print(f"pointsss render: warning: frame {f}: {w}", file=sys.stderr)
                        tdir.mkdir(parents=True, exist_ok=True)
                        tiles_left[f] = n_tiles
                        for i in range(n_tiles):
                            t = pool.submit(_tile_job, stage_path, f, str(cloud), i, tiles, str(tdir / f"tile.{i}.exr"),
                                            str(sdir / f"tile.{i}.stats.json"), tile_settings)
                            pending[t] = ("tile", f, i)
                    elif kind == "tile":
                        tiles_left[f] -= 1
                        if tiles_left[f] == 0:
                            tile_paths = [str(tdir / f"tile.{i}.exr") for i in range(n_tiles)]
                            a = pool.submit(_assemble_job, tile_paths, str(paths[f]), str(sdir / "assemble.stats.json"),
                                            time_metadata)
                            pending[a] = ("assemble", f, -1)
                    else:
                        write_stats(sdir / "frame.stats.json",
                                    frame_record(stage_path, f, records[f], paths[f], settings))
        except BaseException:
            for fut in pending:
                fut.cancel()
            raise
    return [paths[f] for f in frame_list]
