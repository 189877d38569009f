"""``pointsss study SHOT.usd --frame F --out DIR``: speed against error of densities and integrator settings."""

from __future__ import annotations

import argparse
import sys

from pointsss import limits
from pointsss.cli import options

from pointsss.shot.study import (DEFAULT_REFERENCE_DENSITY, DEFAULT_REFERENCE_MAX_SOLID_ANGLE, STUDY_HTML, STUDY_JSON,
                                  parse_float_list, render_study_table, run_study)


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "study",
        help="speed against error: sweep cloud density, disk on/off, disk_scale and max_solid_angle against a dense reference",
        description="Render a reference from a cloud --reference-density times denser than the base density (plain "
                    "method, tight tree), then sweep density (fractions of the reference's), disk off and on, "
                    "disk_scale and max_solid_angle. For each setting: bake and evaluation time, bytes on disk, "
                    "relative RMSE / 99th percentile / max error over the SSS pixels, and flicker when --frames is "
                    "given. Writes DIR/study.json (Study.1) and DIR/study.html, prints the table and the verdict: at "
                    "about 1/10 the samples, is the disk-corrected image within the error of the plain method at "
                    "full density?",
    )
    p.add_argument("stage", metavar="SHOT.usd")
    p.add_argument("--frame", required=True, type=limits.arg("frame"), help="the frame whose error is measured")
    p.add_argument("--frames", type=limits.frames_arg(), metavar="A-B", help="also render these frames (cloud re-sampled per frame) to measure flicker")
    p.add_argument("--out", required=True, metavar="DIR", help="study directory (study.json, study.html, frames/)")
    p.add_argument("--reference-density", type=limits.arg("reference_density"), default=DEFAULT_REFERENCE_DENSITY,
                   help=f"reference cloud density, times the base density (default {DEFAULT_REFERENCE_DENSITY:g})")
    p.add_argument("--reference-max-solid-angle", type=limits.arg("reference_max_solid_angle"), default=DEFAULT_REFERENCE_MAX_SOLID_ANGLE,
                   help=f"tree error criterion of the reference, steradians (default {DEFAULT_REFERENCE_MAX_SOLID_ANGLE:g})")
    p.add_argument("--densities", type=limits.list_arg("density"), default="1,0.5,0.25,0.125,0.0833",
                   help="densities to sweep, as fractions of the reference's (default 1,0.5,0.25,0.125,0.0833; 1/12 works too)")
    p.add_argument("--disk-scales", type=limits.list_arg("disk_scale"), help="disk_scale values for the disk method (default: the integrator's)")
    p.add_argument("--max-solid-angles", type=limits.list_arg("max_solid_angle"), help="max_solid_angle values, steradians: the solid-angle tree criterion (default: the integrator's error criterion)")
    density = p.add_mutually_exclusive_group()
    density.add_argument("--spacing", type=limits.arg("spacing"), help="base sample spacing, scene units (default: the bake's)")
    density.add_argument("--samples-per-mfp", type=limits.arg("samples_per_mfp"), help="base density in samples per mean free path")
    p.add_argument("--seed", type=limits.arg("seed"), default=0, help="seed of the reference cloud; the sweep's clouds use others")
    options.add_spp_option(p)
    options.add_disk_rule_option(p)
    options.add_max_error_option(p)
    options.add_scene_options(p)
    b = p.add_argument_group("bake (every cloud of the study)")
    options.add_bake_flags(b)
    from pointsss.cli.evaluate import add_threads_option

    add_threads_option(p, "of each bake and evaluation", "the CPUs allotted to this process: its CPU affinity and "
                                                         "cgroup quota")
    p.add_argument("--keep-clouds", action="store_true", help="keep the study's cloud stores under DIR/clouds/")
    p.set_defaults(func=run)
    return p


def study_options(args: argparse.Namespace) -> dict[str, dict]:
    """bake_options and tile_options of run_study from the scene and bake options: the camera goes to both."""
    camera = options.given(options.camera_values(args))
    bake_options = options.given({**options.scene_values(args), **options.bake_flag_values(args), **camera})
    return {"bake_options": bake_options, "tile_options": camera}


def run(args: argparse.Namespace) -> int:
    from pointsss.cli.evaluate import apply_threads

    threads = apply_threads(args)
    from pointsss.limits import parse_frames
    from pointsss.log import ProgressLog, get, lines_wanted, plural
    from pointsss.validate import check_output_dir

    check_output_dir(args.out, "--out")
    frames = parse_frames(args.frames) if args.frames else None
    err = sys.stderr
    task = ProgressLog(get("study"), frame=args.frame)
    task.info(f"study of {args.stage} frame {args.frame:g} into {args.out}: {plural(threads, 'thread')}", phase="start")
    if lines_wanted():
        say = task.message
    elif bool(getattr(err, "isatty", lambda: False)()):
        say = lambda msg: print(f"study: {msg}", file=err)  # noqa: E731
    else:
        say = None
    record = run_study(
        args.stage, args.frame, args.out, frames=frames, reference_density=args.reference_density,
        densities=parse_float_list(args.densities, "--densities"),
        disk_scales=parse_float_list(args.disk_scales, "--disk-scales"),
        max_solid_angles=parse_float_list(args.max_solid_angles, "--max-solid-angles"),
        reference_max_solid_angle=args.reference_max_solid_angle, spacing=args.spacing,
        samples_per_mfp=args.samples_per_mfp, seed=args.seed, spp=args.spp or 1, threads=threads,
        keep_clouds=args.keep_clouds, progress=say, disk_rule=args.disk_rule, max_error=args.max_error,
        **study_options(args))
    text = render_study_table(record)
    if not sys.stdout.isatty():
        sys.stdout.write(text)
    print(record["verdict"]["text"])
    if record["verdict"].get("per_channel"):
        print(record["verdict"]["per_channel"]["text"])
    print(f"wrote {args.out}/{STUDY_JSON} and {args.out}/{STUDY_HTML}")
    task.finish(f"wrote {args.out}/{STUDY_JSON}: {record['verdict']['text']}")
    return 0
