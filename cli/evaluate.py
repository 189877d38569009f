"""``pointsss evaluate SHOT.usd --frame F --cloud CLOUD --tile I --tiles CxR --out TILE.exr``."""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from typing import Any, Callable, Iterator

from pointsss import limits
from pointsss.cli import options


def add_shading_options(p: argparse.ArgumentParser, *, camera: bool = True) -> None:
    """The options evaluate and render share: the camera (unless the scene options carry it), the integrator
    (pointsss.cli.options), the cloud check, the EXR header's times and the EXR options."""
    if camera:
        options.add_camera_options(p.add_argument_group("camera"))
    options.add_shading_options(p)
    add_tile_options(p)
    add_exr_options(p)


def add_tile_options(p: argparse.ArgumentParser) -> None:
    """--allow-stale-cloud and --no-time-metadata (evaluate, render; farm tasks always leave times out)."""
    g = p.add_argument_group("tiles")
    g.add_argument("--allow-stale-cloud", action="store_true",
                   help="use a cloud baked from another version of the stage or another frame")
    g.add_argument("--no-time-metadata", action="store_true",
                   help="leave wall times out of EXR headers, so that a re-run gives the same bytes")


def add_exr_options(p: argparse.ArgumentParser) -> None:
    """--half and --compression (evaluate, render, assemble, submit)."""
    from pointsss.evaluate.exr import COMPRESSIONS, DEFAULT_COMPRESSION

    g = p.add_argument_group("EXR")
    g.add_argument("--half", action="store_true",
                   help="write the beauty (R, G, B, A) as 16-bit half float (AOV layers stay 32-bit float; half "
                        "float tops out at 65504)")
    g.add_argument("--compression", choices=COMPRESSIONS, default=None,
                   help=f"EXR compression (default {DEFAULT_COMPRESSION}; dwaa is lossy; assemble: the tiles')")


def shading_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """The tile's keywords (evaluate_tile, render): the options given, and the tile options."""
    return {**options.given({**options.shading_values(args), **options.camera_values(args)}),
            "allow_stale_cloud": args.allow_stale_cloud, "time_metadata": not args.no_time_metadata,
            **({"half": True} if args.half else {}),
            **({"compression": args.compression} if args.compression else {})}


def add_threads_option(p: argparse.ArgumentParser, what: str, default: str) -> None:
    """--threads: the integrator's, the ray queries' and numpy's (BLAS) threads; 0 or none: the default."""
    p.add_argument("--threads", type=limits.arg("threads"), default=None, metavar="N",
                   help=f"threads {what}: the integrator's, the ray queries' and numpy's BLAS (default: {default})")


def apply_threads(args: argparse.Namespace) -> int:
    """Set this process's thread counts from --threads (else the CPUs the task was allotted), before numpy
    loads; returns the count."""
    from pointsss.resources import allotted_cpus, limit_threads

    threads = int(args.threads or 0) or allotted_cpus()
    limit_threads(threads, explicit=bool(args.threads))
    return threads


@contextlib.contextmanager
def progress_bar(description: str, lines: Callable[[str, int, int], None] | None = None
                 ) -> Iterator[Callable[[str, int, int], None]]:
    """Progress as log lines (``lines``) when the log is not a terminal or a log format or level was asked
    for; else a rich progress bar on a terminal; else nothing."""
    from pointsss.log import lines_wanted

    if lines is not None and lines_wanted():
        yield lines
        return
    if not sys.stderr.isatty():
        yield lambda phase, done, total: None
        return
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[phase]}"),
                  TimeElapsedColumn(), transient=True) as bar:
        task = bar.add_task(description, total=1.0, phase="")

        def update(phase: str, done: int, total: int) -> None:
            bar.update(task, completed=(done / total) if total else 1.0, phase=phase.replace("_", " "))

        yield update


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "evaluate",
        help="render the SSS of one frame tile from a baked cloud into an EXR",
        description="Trace camera rays for one tile, compute E(x) at the SSS hits with the bake's lighting, "
                    "integrate the cloud (disk-corrected by default) and write a float EXR: RGBA radiance plus "
                    "sss_irradiance, sss_alpha, sss_local, sss_global and sss_nodes layers. Reads only the cloud "
                    "chunks the tile needs. Writes TILE.stats.json beside the tile.",
    )
    p.add_argument("stage", metavar="SHOT.usd", help="the shot (a path or an asset path)")
    p.add_argument("--frame", type=limits.arg("frame"), required=True, help="the frame (USD time code)")
    p.add_argument("--cloud", required=True, help="the cloud store baked for this frame")
    p.add_argument("--tile", type=limits.arg("tile"), required=True, metavar="I", help="tile index, row-major from the top-left")
    p.add_argument("--tiles", type=limits.tiles_arg(), default="1x1", metavar="CxR", help="columns x rows of the tiling (default 1x1)")
    p.add_argument("--out", required=True, metavar="TILE.exr", help="the tile EXR to write")
    add_shading_options(p)
    add_threads_option(p, "of this tile", "the CPUs allotted to this process: its CPU affinity and cgroup quota")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    threads = apply_threads(args)  # before numpy loads
    from pointsss.evaluate.tile import evaluate_tile
    from pointsss.log import TILE_PHASES, ProgressLog, get, plural
    from pointsss.validate import check_output_file

    check_output_file(args.out, "--out")
    t0 = time.perf_counter()
    task = ProgressLog(get("evaluate"), frame=args.frame, tile=args.tile, weights=TILE_PHASES)
    task.info(f"tile {args.tile} of {args.tiles[0]}x{args.tiles[1]} frame {args.frame:g} from {args.cloud}: {plural(threads, 'thread')}", phase="start")
    with progress_bar(f"tile {args.tile}", task.counted) as update:
        rec = evaluate_tile(args.stage, args.frame, args.cloud, args.tile, args.tiles, args.out,
                            progress=update, threads=threads, **shading_kwargs(args))
    wall = time.perf_counter() - t0
    n = rec["counts"].get("shading_points", 0)
    nodes = rec["counts"].get("nodes_visited", 0)
    mb = rec["disk"].get("bytes_read", 0) / 1e6
    task.finish(f"tile {args.tile} -> {args.out}: {wall:.2f} s, shading points {n}, "
                f"{(nodes / n) if n else 0.0:.1f} nodes/point, {mb:.2f} MB read "
                f"({rec['disk'].get('chunks_read', 0)} of {rec['disk'].get('chunks_total', 0)} chunks)", result=True)
    return 0
