"""``pointsss render SHOT.usd --frames A-B --out DIR``: bake, tiles and assembly on this machine
(or through running services with --bake-service / --workers)."""

from __future__ import annotations

import argparse
import time

from pointsss import limits
from pointsss.cli import options
from pointsss.cli.evaluate import add_shading_options, add_threads_option, progress_bar, shading_kwargs


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "render",
        help="render a shot's SSS on this machine: bake, every tile and assembly per frame",
        description="For each frame: bake the cloud, evaluate every tile in parallel worker processes and assemble "
                    "the frame as DIR/<shot>.<frame:04d>.exr (--frame-pattern, --shot). Clouds go to DIR/clouds/, tiles to DIR/tiles/ "
                    "and Stats.1 records to DIR/stats/. Needs nothing running beforehand; with --bake-service and "
                    "--workers the same work goes through running gRPC services instead. Ctrl-C or SIGTERM stops a "
                    "local render at once (exit 130 or 143); --resume then keeps what finished.",
    )
    p.add_argument("stage", metavar="SHOT.usd", help="the shot (a path or an asset path)")
    p.add_argument("--frames", type=limits.frames_arg(), required=True, metavar="A-B", help="frames: 1001-1010, 1, or 1,3,5-7 (A-BxN steps by N)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--tiles", type=limits.tiles_arg(), default="2x2", metavar="CxR", help="columns x rows of tiles per frame (default 2x2)")
    p.add_argument("--jobs", type=limits.arg("jobs"), default=None, metavar="N",
                   help="worker processes (default: the CPUs allotted to this process: its CPU affinity and cgroup quota)")
    p.add_argument("--resume", action="store_true",
                   help="skip the bakes, tiles and frames whose outputs are still there, unchanged, and made from "
                        "the same stage and settings (DIR/tasks/ records them); redo the rest")
    options.add_scene_options(p)
    options.add_bake_options(p)
    add_shading_options(p, camera=False)
    n = p.add_argument_group("naming")
    n.add_argument("--frame-pattern", default=None, metavar="PATTERN",
                   help="frame file name in DIR: $F4 or {frame:04d} for the padded frame (negative frames: "
                        "-001), {shot} for the shot (default {shot}.$F4.exr)")
    n.add_argument("--shot", default=None, help="the shot name frames are named after (default: the stage's file name)")
    add_threads_option(p, "per worker process", "the allotted CPUs / --jobs")
    s = p.add_argument_group("render through services")
    s.add_argument("--bake-service", default=None, metavar="HOST:PORT", help="a running pointsss bake service")
    s.add_argument("--workers", default=None, metavar="HOST:PORT,...", help="running pointsss evaluate services")
    options.add_service_options(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from pointsss.errors import InputError, PointsssError

    settings = shading_kwargs(args)
    bake_settings = options.given({"spacing": args.spacing, "samples_per_mfp": args.samples_per_mfp,
                                   "seed": args.seed})
    # the rest of the bake and scene options reach the bake as render()'s and the services' bake_options
    bake_options = options.given({**options.bake_values(args), **options.scene_values(args)})
    for key in bake_settings:
        bake_options.pop(key, None)
    t0 = time.perf_counter()
    if args.bake_service or args.workers:
        if not (args.bake_service and args.workers):
            raise InputError("--bake-service and --workers go together: give both, or neither to render locally")
        if args.resume:
            raise InputError("--resume works for renders on this machine: leave out --bake-service/--workers, "
                             "or leave out --resume")
        local_only = [flag for flag, given in (("--half", args.half), ("--compression", args.compression),
                                               ("--frame-pattern", args.frame_pattern), ("--shot", args.shot)) if given]
        if local_only:
            raise InputError(f"{', '.join(local_only)} work for renders on this machine and farm jobs: leave out "
                             "--bake-service/--workers, or leave them out")
        if args.threads:
            raise InputError("--threads sets the threads of a render on this machine: leave it out with "
                             "--bake-service/--workers (each service uses the CPUs it was allotted)")
        token = options.service_token(args)  # a missing or empty token file: one line, before any call
        try:
            from pointsss.services.client import render_via_services
        except ImportError as err:
            raise PointsssError(f"rendering through services is not available in this installation ({err}): "
                                "render locally without --bake-service/--workers") from None
        from pointsss.limits import parse_frames
        from pointsss.scene.camera import parse_tiles
        from pointsss.validate import check_output_dir, check_shot

        # the same checks as a local render, before the first bake is sent
        check_shot(args.stage, parse_frames(args.frames), camera=args.camera, resolution=args.resolution,
                   tiles=args.tiles, settings={**settings, **bake_settings, **bake_options}, need_sss=True,
                   variants=bake_options.get("variants"), purposes=bake_options.get("purposes"))
        check_output_dir(args.out, "--out")
        workers = [w.strip() for w in args.workers.split(",") if w.strip()]
        frames = render_via_services(args.stage, args.frames, args.out, bake_service=args.bake_service,
                                     workers=workers, tiles=parse_tiles(args.tiles), token=token,
                                     tls_ca=args.tls_ca, bake_options={**bake_settings, **bake_options},
                                     **settings)
    else:
        remote_only = [flag for flag, given in (("--token-file", args.token_file), ("--tls-ca", args.tls_ca))
                       if given is not None]
        if remote_only:
            raise InputError(f"{', '.join(remote_only)} go with --bake-service and --workers (a render through "
                             "services): give those, or leave them out to render on this machine")
        from pointsss.shot.render import render, render_resources
        from pointsss.log import ProgressLog, get, plural

        task = ProgressLog(get("render"))
        jobs, threads = render_resources(args.jobs, args.threads)
        task.info(f"rendering {args.stage} frames {args.frames}, {args.tiles[0]}x{args.tiles[1]} tiles, into {args.out}: "
                  f"{plural(jobs, 'worker process')} x {plural(threads, 'thread')}", phase="start")
        with progress_bar("render", task.render) as update:
            frames = render(args.stage, args.frames, args.out, tiles=args.tiles, jobs=jobs, threads=threads,
                            progress=update, resume=args.resume, frame_pattern=args.frame_pattern, shot=args.shot,
                            bake_options=bake_options or None, **bake_settings, **settings)
    wall = time.perf_counter() - t0
    for f in frames:
        print(f)
    done = f"rendered {len(frames)} frame{'s' if len(frames) != 1 else ''} in {wall:.1f} s -> {args.out}"
    if args.bake_service or args.workers:
        print(done)
    else:
        task.finish(done, result=True)
    return 0
