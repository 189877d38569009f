"""``pointsss submit SHOT.usd --frames A-B --tiles CxR --farm openjd|opencue --out JOBDIR``."""

from __future__ import annotations

import argparse
import os
import sys

from pointsss import limits


def register(subparsers: "argparse._SubParsersAction[argparse.ArgumentParser]") -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "submit", help="write a farm job for a shot (Open Job Description or OpenCue), and optionally submit it",
        description="Write the shot as a farm job: per frame a bake, an evaluate task per tile and an "
                    "assemble + report task. openjd: JOBDIR/template.yaml with JOBDIR/params.json "
                    "(openjd run JOBDIR/template.yaml -p file://JOBDIR/params.json runs it as submitted; the "
                    "folder is a Deadline Cloud job bundle). opencue: JOBDIR/job.xml, the OpenCue job spec.")
    p.add_argument("stage", metavar="SHOT.usd", help="the USD shot")
    p.add_argument("--frames", type=limits.frames_arg(), required=True, help="frames, e.g. 1001-1010, 1001,1005 or 1001-1010x2")
    p.add_argument("--tiles", type=limits.tiles_arg(), default="2x2", help="tile grid COLUMNSxROWS (default 2x2)")
    p.add_argument("--farm", choices=["openjd", "opencue"], required=True, help="farm description to write")
    p.add_argument("--out", required=True, metavar="JOBDIR", help="folder for the job files")
    p.add_argument("--output-dir", default=None,
                   help="where tasks write frames, clouds, tiles, stats and the report (default JOBDIR/output); "
                        "must be visible to the farm nodes at the same path")
    p.add_argument("--show", default=os.environ.get("SHOW", "pointsss"), help="show name (default $SHOW or pointsss)")
    p.add_argument("--shot", default=os.environ.get("SHOT") or None, help="shot name (default $SHOT or the stage name)")
    p.add_argument("--python", default=sys.executable,
                   help="Python interpreter with pointsss installed on the farm nodes (default: this one)")
    p.add_argument("--resume", action=argparse.BooleanOptionalAction, default=True,
                   help="tasks skip work whose output exists and whose inputs (stage, upstream cloud or tiles, "
                        "settings) are unchanged (default: on; --no-resume re-runs everything)")
    p.add_argument("--priority", type=limits.arg("priority"), default=50, help="OpenCue job priority (default 50)")
    p.add_argument("--submit", action="store_true",
                   help="also submit: openjd with the Deadline Cloud CLI (deadline bundle submit), opencue to the "
                        "configured Cuebot")
    g = p.add_argument_group("render settings (passed to the tasks)")
    g.add_argument("--spacing", type=limits.arg("spacing"), default=None, help="bake: target sample spacing, scene units")
    g.add_argument("--samples-per-mfp", type=limits.arg("samples_per_mfp"), default=None, help="bake: samples per mean free path")
    g.add_argument("--seed", type=limits.arg("seed"), default=None, help="bake: sampling seed")
    g.add_argument("--camera", default=None, help="camera prim path")
    g.add_argument("--resolution", type=limits.resolution_arg(), default=None, help="image size WIDTHxHEIGHT")
    g.add_argument("--spp", type=limits.arg("spp"), default=None, help="evaluate: samples per pixel")
    g.add_argument("--disk", dest="disk", action="store_true", default=None, help="evaluate: disk correction on")
    g.add_argument("--no-disk", dest="disk", action="store_false", help="evaluate: disk correction off")
    g.add_argument("--disk-scale", type=limits.arg("disk_scale"), default=None)
    g.add_argument("--k", type=limits.arg("k"), default=None)
    g.add_argument("--max-solid-angle", type=limits.arg("max_solid_angle"), default=None)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from pointsss.evaluate.render import parse_frames
    from pointsss.farm import JobSpec
    from pointsss.scene.camera import parse_tiles
    from pointsss.validate import check_output_dir

    job_dir = check_output_dir(args.out, "--out")
    settings = {"spacing": args.spacing, "samples_per_mfp": args.samples_per_mfp, "seed": args.seed,
                "camera": args.camera, "resolution": args.resolution, "spp": args.spp, "disk": args.disk,
                "disk_scale": args.disk_scale, "k": args.k, "max_solid_angle": args.max_solid_angle}
    spec = JobSpec(stage=args.stage, frames=parse_frames(args.frames), tiles=parse_tiles(args.tiles),
                   output_dir=Path(args.output_dir) if args.output_dir else job_dir / "output",
                   show=args.show, shot=args.shot or "", python=args.python, settings=settings,
                   resume=args.resume, priority=args.priority)
    # the stage, its SSS meshes, the camera, the image and the tiling: before any job file is written
    spec.check_shot()
    check_output_dir(spec.output_dir, "--output-dir")
    if args.farm == "openjd":
        from pointsss.farm import openjd

        paths = openjd.write_job(spec, job_dir)
        openjd.check(paths["template"])
        print(f"wrote {paths['template']} and {paths['params']} (job {spec.name}: {len(spec.frames)} frame(s), "
              f"{spec.n_tiles} tile(s) each)")
        print(f"run it here:  openjd run {paths['template']} -p file://{paths['params']}")
        if args.submit:
            print(openjd.submit(job_dir))
    else:
        from pointsss.farm import opencue

        paths = opencue.write_job(spec, job_dir)
        print(f"wrote {paths['xml']} (job {spec.name}: {len(spec.frames)} frame(s), {spec.n_tiles} tile layer(s))")
        if args.submit:
            for name in opencue.submit(spec):
                print(f"submitted {name}")
    return 0
