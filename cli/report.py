"""``pointsss report DIR``: the per-shot table of memory, disk and time, from Stats.1 records."""

from __future__ import annotations

import argparse

from pointsss.stats.report import FORMATS, write_report


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "report",
        help="per-shot table of samples, memory, disk and time (table, json, csv, md or html)",
        description="Collect every Stats.1 record (*.stats.json) under DIR and print the per-shot table: one row per "
                    "frame plus totals (samples in M points, memory and disk in MB, point sampling, rendering and "
                    "total in s). html writes one self-contained page with thumbnails, heat maps and a cost plot. "
                    "DIR/report.json is updated so that the next report shows what changed.",
    )
    p.add_argument("dir", metavar="DIR_OR_JOBDIR", help="the --out directory of a render, or a submit's job directory")
    p.add_argument("--format", choices=FORMATS, default="table", help="output format (default: table)")
    p.add_argument("--output", metavar="FILE", help="write here instead of standard output (html: default DIR/report.html)")
    p.add_argument("--no-save", action="store_true", help="do not update DIR/report.json (the baseline of the next comparison)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    if args.output:
        from pointsss.validate import check_output_file

        check_output_file(args.output, "--output")
    write_report(args.dir, args.format, args.output, save=not args.no_save)
    return 0
