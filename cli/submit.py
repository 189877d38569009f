"""``pointsss submit SHOT.usd --frames A-B --tiles CxR --farm openjd|opencue --out DIR [--job-dir JOBDIR]``."""

from __future__ import annotations

import argparse
import os
import sys

from pointsss import limits
from pointsss.cli import options


def register(subparsers: "argparse._SubParsersAction[argparse.ArgumentParser]") -> argparse.ArgumentParser:
    from pointsss.cli.evaluate import add_exr_options
    from pointsss.farm.job import CPU_ARCHS, OS_FAMILIES

    p = subparsers.add_parser(
        "submit", help="write a farm job for a shot (Open Job Description or OpenCue), and optionally submit it",
        description="Write the shot as a farm job: per frame a bake, an evaluate task per tile and an "
                    "assemble + report task, writing the render layout into --out DIR as pointsss render does. "
                    "openjd: JOBDIR/template.yaml with JOBDIR/params.json (openjd run JOBDIR/template.yaml -p "
                    "file://JOBDIR/params.json runs it as submitted; the folder is a Deadline Cloud job bundle). "
                    "opencue: JOBDIR/job.xml, the OpenCue job spec. JOBDIR is --job-dir, by default DIR. "
                    "Prints the memory estimate of one task, which the job asks for unless --memory-mib is given.")
    p.add_argument("stage", metavar="SHOT.usd", help="the USD shot")
    p.add_argument("--frames", type=limits.frames_arg(), required=True, help="frames, e.g. 1001-1010, 1001,1005 or 1001-1010x2")
    p.add_argument("--tiles", type=limits.tiles_arg(), default="2x2", help="tile grid COLUMNSxROWS (default 2x2)")
    p.add_argument("--farm", choices=["openjd", "opencue"], required=True, help="farm description to write")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="the job's output folder: frames, clouds, tiles, stats and the report, as pointsss render "
                        "--out (required); the farm nodes must see it at the same path")
    p.add_argument("--output-dir", dest="output_dir_alias", default=None, metavar="DIR",
                   help="the old name of --out (prints a warning)")
    p.add_argument("--job-dir", default=None, metavar="JOBDIR",
                   help="where the job files go (template.yaml, params.json, parameter_values.yaml or job.xml; "
                        "default: DIR); pointsss report JOBDIR reads the output folder the job names")
    p.add_argument("--show", default=os.environ.get("SHOW", "pointsss"), help="show name (default $SHOW or pointsss)")
    p.add_argument("--shot", default=os.environ.get("SHOT") or None,
                   help="shot name, which the job and the frames are named after (default $SHOT or the stage name)")
    p.add_argument("--frame-pattern", default=None, metavar="PATTERN",
                   help="frame file name in DIR: $F4 or {frame:04d} for the padded frame (negative frames: -001), "
                        "{shot} for the shot (default {shot}.$F4.exr)")
    p.add_argument("--python", default=sys.executable,
                   help="Python interpreter with pointsss installed on the farm nodes (default: this one)")
    p.add_argument("--resume", action=argparse.BooleanOptionalAction, default=True,
                   help="tasks skip work whose output exists and whose inputs (stage, upstream cloud or tiles, "
                        "settings) are unchanged (default: on; --no-resume re-runs everything)")
    p.add_argument("--priority", type=limits.arg("priority"), default=50, help="OpenCue job priority (default 50)")
    p.add_argument("--submit", action="store_true",
                   help="also submit: openjd with the Deadline Cloud CLI (deadline bundle submit), opencue to the "
                        "configured Cuebot")
    r = p.add_argument_group("resources (every task of the job)")
    r.add_argument("--cpus", type=limits.arg("cpus"), default=None,
                   help="CPU cores per task (openjd amount.worker.vcpu, opencue cores; default: none asked)")
    r.add_argument("--memory-mib", type=limits.arg("memory_mib"), default=None,
                   help="memory per task in MiB (openjd amount.worker.memory, opencue memory; default: the estimate "
                        "submit prints)")
    r.add_argument("--os-family", choices=OS_FAMILIES, default=None, help="openjd: attr.worker.os.family")
    r.add_argument("--cpu-arch", choices=CPU_ARCHS, default=None, help="openjd: attr.worker.cpu.arch")
    r.add_argument("--frames-per-task", type=limits.arg("frames_per_task"), default=1,
                   help="openjd: frames each task runs (a CHUNK[INT] task parameter, TASK_CHUNKING; default 1)")
    r.add_argument("--timeout", type=limits.arg("timeout"), default=86_400,
                   help="seconds a task may run (openjd timeout; opencue timeout, in minutes rounded up; default 86400)")
    r.add_argument("--cancel-grace", type=limits.arg("cancel_grace"), default=120,
                   help="openjd: seconds between the cancel notice (SIGTERM) and the kill (NOTIFY_THEN_TERMINATE; "
                        "default 120)")
    r.add_argument("--retries", type=limits.arg("retries"), default=2, help="opencue: retries of a failed frame (default 2)")
    r.add_argument("--tags", default=None, metavar="TAG,...", help="opencue: host tags of every layer, e.g. general,sss")
    r.add_argument("--service", default="shell", help="opencue: the service of every layer (default shell)")
    r.add_argument("--facility", default="local", help="opencue: the facility (default local)")
    r.add_argument("--user", default=None, help="opencue: the job's user (default $USER)")
    # render settings, passed to the tasks: the same options as pointsss bake, evaluate and render
    options.add_scene_options(p)
    options.add_bake_options(p)
    options.add_shading_options(p)
    add_exr_options(p)
    p.set_defaults(func=run)
    return p


def output_folder(args: argparse.Namespace) -> str:
    """--out, or its old name --output-dir (with a warning); one of them, and one meaning."""
    from pointsss.errors import InputError

    if args.output_dir_alias is not None:
        if args.out is not None and os.path.abspath(args.out) != os.path.abspath(args.output_dir_alias):
            raise InputError("--out and --output-dir name two folders: --output-dir is the old name of --out (the "
                             "output folder); give --out DIR, and --job-dir JOBDIR for the job files")
        print("pointsss submit: warning: --output-dir is the old name of --out (the job's output folder); use --out, "
              "and --job-dir for the job files", file=sys.stderr)
        return args.output_dir_alias
    if args.out is None:
        raise InputError("submit needs --out DIR, the folder the job writes its frames, clouds, tiles and stats into")
    return args.out


#: Options only one farm description has: (option, dest, default).
OPENJD_ONLY = (("--os-family", "os_family", None), ("--cpu-arch", "cpu_arch", None),
               ("--frames-per-task", "frames_per_task", 1), ("--cancel-grace", "cancel_grace", 120))
OPENCUE_ONLY = (("--retries", "retries", 2), ("--tags", "tags", None), ("--service", "service", "shell"),
                ("--facility", "facility", "local"), ("--user", "user", None), ("--priority", "priority", 50))


def warn_unused(args: argparse.Namespace) -> None:
    """One warning line naming the options given that the chosen farm description has no place for."""
    other = OPENCUE_ONLY if args.farm == "openjd" else OPENJD_ONLY
    unused = [flag for flag, dest, default in other if getattr(args, dest) != default]
    if unused:
        verb = "does" if len(unused) == 1 else "do"
        print(f"pointsss submit: warning: {', '.join(unused)} {verb} not apply to --farm {args.farm}: ignored",
              file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from pointsss.limits import parse_frames
    from pointsss.farm import JobSpec
    from pointsss.scene.camera import parse_tiles
    from pointsss.validate import check_output_dir

    out = output_folder(args)
    warn_unused(args)
    check_output_dir(out, "--out")
    job_dir = check_output_dir(args.job_dir or out, "--job-dir")
    settings = options.given({**options.scene_values(args), **options.camera_values(args),
                              **options.bake_values(args), **options.shading_values(args),
                              "half": True if args.half else None, "compression": args.compression})
    extra = {"user": args.user} if args.user else {}
    spec = JobSpec(stage=args.stage, frames=parse_frames(args.frames), tiles=parse_tiles(args.tiles),
                   output_dir=Path(out), show=args.show, shot=args.shot or "", python=args.python,
                   settings=settings, resume=args.resume, priority=args.priority, frame_pattern=args.frame_pattern,
                   cpus=args.cpus, memory_mib=args.memory_mib, os_family=args.os_family, cpu_arch=args.cpu_arch,
                   frames_per_task=args.frames_per_task, timeout_s=args.timeout, cancel_grace_s=args.cancel_grace,
                   retries=args.retries, tags=[t.strip() for t in (args.tags or "").split(",") if t.strip()],
                   service=args.service, facility=args.facility, **extra)
    # the stage, its SSS meshes, the camera, the image and the tiling: before any job file is written
    shot = spec.check_shot()
    given = spec.memory_mib
    estimate = spec.estimate_memory(shot)
    print(estimate.line() if given is None else f"{estimate.line()}: asking for {given} MiB (--memory-mib)")
    if args.farm == "openjd":
        from pointsss.farm import openjd

        paths = openjd.write_job(spec, job_dir)
        openjd.check(paths["template"])
        print(f"wrote {paths['template']} and {paths['params']} (job {spec.name}: {len(spec.frames)} frame(s), "
              f"{spec.n_tiles} tile(s) each, output in {spec.output_dir})")
        print(f"run it here:  openjd run {paths['template']} -p file://{paths['params']}")
        if args.submit:
            print(openjd.submit(job_dir))
    else:
        from pointsss.farm import opencue

        paths = opencue.write_job(spec, job_dir)
        print(f"wrote {paths['xml']} (job {spec.name}: {len(spec.frames)} frame(s), {spec.n_tiles} tile layer(s), "
              f"output in {spec.output_dir})")
        if args.submit:
            for name in opencue.submit(spec):
                print(f"submitted {name}")
    return 0
