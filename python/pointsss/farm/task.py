"""One farm task: ``python -m pointsss.farm.task bake|evaluate|assemble ...``.

Each task writes into the render layout of ``pointsss render`` under
``--out-dir`` (clouds/<frame>/, tiles/<frame>/tile.<i>.exr,
stats/<frame>/*.stats.json, <shot>.<frame:04d>.exr by --shot and --frame-pattern), so that
``pointsss report`` reads a farm job like a local render.

Tasks are idempotent: every output is written atomically, and a re-run gives
the same bytes (EXR headers carry no wall time). With ``--resume`` a task
whose output exists and whose inputs are unchanged is skipped: each task
records the fingerprint of its inputs (stage content, upstream cloud
manifest or tile bytes, settings, pointsss version) in
``tasks/<name>.json``, written after its output.

``--frame`` takes one frame or a range (``1001-1005``, ``1001,1003``): a task
of an Open Job Description step with frames per task (a CHUNK[INT] task
parameter) runs each of its frames in turn, and stops at the first error.

Exit codes are the pointsss CLI's: 0 done (or skipped), 2 bad input, 3 bad
stage, 4 missing input, 5 damaged cloud, 6 unwritable output, 70 internal.

The task logs timestamped lines on stdout (``--log-format json``: JSON
lines): its start, its progress at each phase and at most every 5 s, and
its result; errors go to stderr as one line. Inside an Open Job Description
session it also prints ``openjd_progress`` and ``openjd_status`` lines, so
that the farm (Deadline Cloud) shows the task's progress. Its threads
(``threads`` in --settings, else the CPUs the farm allotted the task) are
set before numpy loads.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time

from typing import Any, Callable, Sequence

from .. import log
from ..errors import InputError, PointsssError
from ..limits import check_settings
from ..resume import (Layout, bake_up_to_date, cloud_manifest_id, fingerprint, record_done, sha256_file,
                      stage_fingerprint, up_to_date)
from .job import BAKE_SETTINGS, TILE_SETTINGS, check_scene_settings

EXIT_INTERNAL = 70
EXIT_TERMINATED = 143  # 128 + SIGTERM


class Terminated(BaseException):
    """SIGTERM: the farm cancels the task (OpenJD NOTIFY_THEN_TERMINATE sends it first). Raised in the
    main thread, so that the temporaries being written are removed before the task exits 143."""


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated()


def _progress(args: argparse.Namespace, weights: dict[str, float]) -> log.ProgressLog:
    return log.ProgressLog(log.get(f"task.{args.kind}"), frame=args.frame, tile=args.tile, weights=weights)


def run_bake(args: argparse.Namespace, settings: dict[str, Any]) -> str:
    lay = Layout(args.out_dir, args.stage, args.frame)
    kw = {k: v for k, v in settings.items() if k in BAKE_SETTINGS}
    fp = fingerprint(task="bake", stage=stage_fingerprint(args.stage), frame=args.frame, settings=kw)
    record = lay.bake_record()
    stats_path = lay.stats / "bake.stats.json"
    if args.resume and bake_up_to_date(record, fp, lay.cloud, stats_path):
        return f"skipped bake of frame {args.frame}: {lay.cloud} is up to date"
    # imported past the resume check: a skipped task loads neither numpy nor the core
    from ..bake import bake
    from ..shot.render import bake_kwargs
    from ..stats.record import write_stats

    lay.stats.mkdir(parents=True, exist_ok=True)
    result = bake(args.stage, args.frame, str(lay.cloud), progress=_progress(args, log.BAKE_PHASES).bake,
                  **bake_kwargs(bake, kw))
    write_stats(stats_path, dict(result.stats))
    record_done(record, fp, [lay.cloud, stats_path], {"manifest_id": str(result.manifest.get("id", ""))})
    return f"baked frame {args.frame} into {lay.cloud}"


def run_evaluate(args: argparse.Namespace, settings: dict[str, Any]) -> str:
    if args.tile is None:
        raise InputError("evaluate needs --tile")
    lay = Layout(args.out_dir, args.stage, args.frame)
    kw = {k: v for k, v in settings.items() if k in TILE_SETTINGS}
    kw["time_metadata"] = False  # same bytes on every run
    fp = fingerprint(task="evaluate", stage=stage_fingerprint(args.stage), frame=args.frame,
                     cloud=cloud_manifest_id(lay.cloud), tile=args.tile, tiles=args.tiles, settings=kw)
    out = lay.tile(args.tile)
    stats_path = lay.tile_stats(args.tile)
    record = lay.tile_record(args.tile)
    if args.resume and up_to_date(record, fp, [out, stats_path]):
        return f"skipped tile {args.tile} of frame {args.frame}: {out} is up to date"
    from ..evaluate import evaluate_tile

    lay.tiles.mkdir(parents=True, exist_ok=True)
    lay.stats.mkdir(parents=True, exist_ok=True)
    evaluate_tile(args.stage, args.frame, str(lay.cloud), args.tile, args.tiles, str(out),
                  stats_out=str(stats_path), progress=_progress(args, log.TILE_PHASES).counted, **kw)
    record_done(record, fp, [out, stats_path])
    return f"rendered tile {args.tile} of frame {args.frame} into {out}"


def run_assemble(args: argparse.Namespace, settings: dict[str, Any]) -> str:
    from ..evaluate import assemble
    from ..shot.render import frame_record
    from ..stats.record import load_stats, write_stats

    lay = Layout(args.out_dir, args.stage, args.frame, args.frame_pattern, args.shot)
    columns, rows = args.tiles
    tiles = [lay.tile(i) for i in range(columns * rows)]
    missing = [str(t) for t in tiles if not t.exists()]
    if missing:
        from ..errors import NotFoundError

        raise NotFoundError(f"frame {args.frame} is missing {len(missing)} tile(s), first {missing[0]}: "
                            "re-run its evaluate tasks")
    fp = fingerprint(task="assemble", tiles=[sha256_file(t) for t in tiles])
    record = lay.assemble_record()
    frame_stats = lay.stats / "frame.stats.json"
    if args.resume and up_to_date(record, fp, [lay.frame_exr, frame_stats]):
        message = f"skipped assembly of frame {args.frame}: {lay.frame_exr} is up to date"
    else:
        rec = assemble([str(t) for t in tiles], str(lay.frame_exr), time_metadata=False,
                       stats_out=str(lay.stats / "assemble.stats.json"))
        records = [load_stats(lay.stats / "bake.stats.json")]
        records += [load_stats(lay.stats / f"tile.{i}.stats.json") for i in range(len(tiles))]
        records.append(rec)
        job_settings = {"tiles": [columns, rows], **settings}
        write_stats(frame_stats, frame_record(args.stage, args.frame, records, lay.frame_exr, job_settings))
        record_done(record, fp, [lay.frame_exr, frame_stats])
        message = f"assembled frame {args.frame} into {lay.frame_exr}"
    if args.report:
        from ..stats.report import write_report

        write_report(str(lay.out), "md", str(lay.out / "report.md"), save=False)
        write_report(str(lay.out), "html", None, save=True)
        message += f"; report in {lay.out / 'report.html'}"
    return message


RUNNERS: dict[str, Callable[[argparse.Namespace, dict[str, Any]], str]] = {
    "bake": run_bake, "evaluate": run_evaluate, "assemble": run_assemble}


def _bool(text: str) -> bool:
    value = str(text).strip().lower()
    if value in ("1", "true", "yes", "on"):
        return True
    if value in ("0", "false", "no", "off", ""):
        return False
    raise argparse.ArgumentTypeError(f"{text!r} is not true or false")


def build_parser() -> argparse.ArgumentParser:
    from .. import limits

    p = argparse.ArgumentParser(prog="python -m pointsss.farm.task", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("kind", choices=sorted(RUNNERS))
    p.add_argument("--stage", required=True, help="USD stage (absolute path or asset path)")
    p.add_argument("--frame", type=limits.frames_arg(), required=True,
                   help="the frame, or frames (1001-1005, 1001,1003: a chunk of frames per task)")
    p.add_argument("--tiles", type=limits.tiles_arg(), required=True, help="COLUMNSxROWS")
    p.add_argument("--tile", type=limits.arg("tile"), default=None, help="tile index (evaluate)")
    p.add_argument("--out-dir", required=True, help="the job's output folder (render layout)")
    p.add_argument("--settings", default="{}", help="JSON object of bake and tile settings")
    p.add_argument("--resume", type=_bool, nargs="?", const=True, default=False,
                   help="skip when the output exists and its inputs are unchanged")
    p.add_argument("--shot", default=None, help="assemble: the shot the frame is named after (default: the stage's name)")
    p.add_argument("--frame-pattern", default=None,
                   help="assemble: the frame file name, e.g. {shot}.$F4.exr (the default; pointsss.naming)")
    p.add_argument("--report", type=_bool, nargs="?", const=True, default=True,
                   help="assemble: refresh report.md and report.html in --out-dir (default true)")
    log.add_options(p)
    return p


def _set_threads(settings: dict[str, Any]) -> int:
    """The task's threads: ``threads`` of --settings, else the CPUs the farm allotted it (before numpy loads)."""
    from ..resources import allotted_cpus, limit_threads

    asked = int(settings.get("threads") or 0)
    threads = asked or allotted_cpus()
    limit_threads(threads, explicit=bool(asked))
    return threads


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exit_:
        return int(exit_.code or 0)
    import signal

    from ..limits import parse_frames

    log.configure_from(args, stream="stdout")
    frames = parse_frames(args.frame)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_terminated)
    for frame in frames:
        args.frame = frame
        code = _run_one(args)
        if code != 0:
            return code
    return 0


def _run_one(args: argparse.Namespace) -> int:
    """One task of one frame: a first line, the work, a last line (or one error line) and the exit code."""
    logger = log.get(f"task.{args.kind}")
    t0 = time.perf_counter()
    label = f"pointsss task {args.kind} frame {args.frame}" + (f" tile {args.tile}" if args.tile is not None else "")
    fields = {"phase": "start", "fraction": 0.0, "frame": args.frame, "tile": args.tile}
    try:
        try:
            settings = json.loads(args.settings)
        except json.JSONDecodeError as err:
            raise InputError(f"--settings is not JSON: {err}") from err
        if not isinstance(settings, dict):
            raise InputError("--settings must be a JSON object")
        check_settings(settings, "--settings")
        check_scene_settings(settings, "--settings")
        if args.frame_pattern is not None or args.shot is not None:
            from ..naming import format_frame, shot_name

            format_frame(args.frame_pattern, int(args.frame), shot_name(args.stage, args.shot))
        threads = _set_threads(settings)
        logger.info(f"{label}: starting on {os.uname().nodename} with {log.plural(threads, 'thread')}",
                    extra=fields)
        log.openjd_line("status", f"{args.kind} starting")

        from ..process_memory import keep_freed_memory
        from ..stats.record import book_process_startup

        book_process_startup()
        keep_freed_memory()  # a task runs once: big arrays reuse freed heap instead of faulting in fresh pages
        message = RUNNERS[args.kind](args, settings)
    except PointsssError as err:
        print(f"{label}: error: {err}", file=sys.stderr, flush=True)
        log.openjd_line("fail", f"{label}: {err}")
        return err.exit_code
    except Terminated:
        print(f"{label}: terminated by SIGTERM (cancelled); nothing half-written is left, re-run to redo it",
              file=sys.stderr, flush=True)
        return EXIT_TERMINATED
    except Exception as err:  # noqa: BLE001 - one line for the wrangler, the traceback for the log
        import traceback

        traceback.print_exc()
        print(f"{label}: internal error: {type(err).__name__}: {err}", file=sys.stderr, flush=True)
        log.openjd_line("fail", f"{label}: internal error: {type(err).__name__}: {err}")
        return EXIT_INTERNAL
    logger.info(f"{label}: {message} ({time.perf_counter() - t0:.1f} s)", extra={**fields, "phase": "done", "fraction": 1.0})
    log.openjd_progress(1.0)
    log.openjd_line("status", message)
    return 0


if __name__ == "__main__":
    sys.exit(main())
