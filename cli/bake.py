"""``pointsss bake SHOT.usd --frame F --out CLOUD``: sample and light the SSS surfaces of one frame."""

from __future__ import annotations

import argparse
import sys

from pointsss import limits
from pointsss.cli import options


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "bake",
        help="bake the irradiance point cloud of one frame",
        description="Sample the surfaces of SHOT that carry a subsurface material, light the samples "
                    "(Fresnel-transmitted irradiance, Embree shadows against all geometry) and write the cloud "
                    "store CLOUD with its manifest, a USD sidecar layer CLOUD/pointsss.usda and the stats record "
                    "CLOUD/bake.stats.json. Nothing is written next to SHOT.",
    )
    p.add_argument("stage", metavar="SHOT.usd", help="stage path (relative to the working directory) or asset path")
    p.add_argument("--frame", required=True, type=limits.arg("frame"), help="frame (USD time code)")
    p.add_argument("--out", required=True, metavar="CLOUD", help="the cloud store directory to write")
    options.add_scene_options(p)
    options.add_bake_options(p)
    p.add_argument("--codec", choices=("quantized", "lossless"), default="quantized",
                   help="store codec (default quantized: irradiance within 0.05 %%)")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no progress lines and no table")
    from pointsss.cli.evaluate import add_threads_option

    add_threads_option(p, "of the bake (sampling, lighting, tree build)",
                       "the CPUs allotted to this process: its CPU affinity and cgroup quota")
    p.set_defaults(func=run)
    return p


def _fmt_bytes(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if abs(n) < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000.0
    return f"{n:.1f} GB"


def summary_rows(stats: dict) -> list[tuple[str, str]]:
    ph = stats["phases"]
    n = stats["counts"].get("samples", 0)
    mem = stats["memory"].get("cloud_bytes", 0)
    disk = stats["disk"].get("bytes_on_disk", 0)
    per = (lambda b: f" ({b / n:.1f} B/point)") if n else (lambda b: "")
    return [
        ("samples", f"{n:,}"),
        ("time to sample", f"{ph.get('sampling', {}).get('wall_s', 0.0):.2f} s"),
        ("time to light", f"{ph.get('lighting', {}).get('wall_s', 0.0):.2f} s"),
        ("bytes in memory", _fmt_bytes(mem) + per(mem)),
        ("bytes on disk", _fmt_bytes(disk) + per(disk)),
    ]


def run(args: argparse.Namespace) -> int:
    from pointsss.cli.evaluate import apply_threads

    threads = apply_threads(args)  # before numpy loads
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from pointsss.bake import bake
    from pointsss.log import BAKE_PHASES, ProgressLog, get, lines_wanted, plural

    err = Console(stderr=True)
    task = ProgressLog(get("bake"), frame=args.frame, weights=BAKE_PHASES, enabled=not args.quiet and lines_wanted())
    if not args.quiet:
        task.info(f"baking {args.stage} frame {args.frame:g} into {args.out}: {plural(threads, 'thread')}", phase="start")
    kwargs = options.given({**options.bake_values(args), **options.scene_values(args), **options.camera_values(args),
                            "codec": args.codec})
    if task.enabled:
        result = bake(args.stage, args.frame, args.out, progress=task.bake, **kwargs)
    elif err.is_terminal and not args.quiet:
        with Progress(TextColumn("{task.description:<12}"), BarColumn(), TextColumn("{task.fields[msg]}"),
                      TimeElapsedColumn(), console=err, transient=False) as bar:
            tasks: dict[str, int] = {}

            def progress(phase: str, fraction: float, message: str) -> None:
                if phase not in tasks:
                    tasks[phase] = bar.add_task(phase, total=1.0, msg="")
                bar.update(tasks[phase], completed=float(fraction), msg=message)

            result = bake(args.stage, args.frame, args.out, progress=progress, **kwargs)
    else:
        result = bake(args.stage, args.frame, args.out, **kwargs)
    for w in result.warnings:
        print(f"pointsss bake: warning: {w}", file=sys.stderr)
    if not args.quiet:
        task.finish(f"baked {result.stats['counts'].get('samples', 0)} samples into {args.out}")
    if not args.quiet:
        table = Table(title=f"bake {args.stage} frame {args.frame:g} -> {args.out}", show_header=False)
        table.add_column("")
        table.add_column("", justify="right")
        for k, v in summary_rows(result.stats):
            table.add_row(k, v)
        Console().print(table)
    return 0
