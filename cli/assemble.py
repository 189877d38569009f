"""``pointsss assemble TILE.exr... --out FRAME.exr``: stitch tiles into the frame."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "assemble",
        help="stitch tile EXRs into the frame EXR",
        description="Stitch the tile EXRs of one frame into the frame EXR (same layers and metadata). Fails, naming "
                    "them, on missing, overlapping or mismatched tiles (another frame, cloud, display window or "
                    "channels). Writes FRAME.stats.json beside the frame.",
    )
    p.add_argument("tiles", nargs="+", metavar="TILE.exr", help="the tiles of one frame")
    p.add_argument("--out", required=True, metavar="FRAME.exr", help="the frame EXR to write")
    p.add_argument("--no-time-metadata", action="store_true",
                   help="leave the tile wall times out of the header (same inputs give the same bytes)")
    from pointsss.cli.evaluate import add_exr_options

    add_exr_options(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from pointsss.evaluate.assemble import assemble
    from pointsss.validate import check_output_file

    from pointsss.log import ProgressLog, get

    check_output_file(args.out, "--out")
    task = ProgressLog(get("assemble"))
    task.info(f"assembling {len(args.tiles)} tiles into {args.out}", phase="start")
    rec = assemble(args.tiles, args.out, time_metadata=not args.no_time_metadata, half=True if args.half else None,
                   compression=args.compression)
    done = f"assembled {rec['counts']['tiles']} tiles, {rec['counts']['pixels']} pixels -> {args.out}"
    task.finish(done, result=True)
    return 0
