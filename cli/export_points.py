"""``pointsss export-points CLOUD --out preview.usdc``: a UsdGeomPoints preview of a cloud."""

from __future__ import annotations

import argparse

from pointsss import limits


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "export-points",
        help="write a UsdGeomPoints preview of a cloud (for usdview)",
        description="Write the cloud store CLOUD as a UsdGeomPoints prim /PointsssPreview/Cloud, decimated per "
                    "voxel to at most --max-points, with the irradiance as primvars:displayColor (tone-mapped: "
                    "Reinhard of E over its mean luminance, linear; or --color raw: E itself), the raw irradiance "
                    "in primvars:pointsss:irradiance and widths 2*sqrt(area/pi).",
    )
    p.add_argument("cloud", metavar="CLOUD", help="cloud store directory")
    p.add_argument("--out", required=True, metavar="preview.usdc", help="USD file to write (.usd, .usda, .usdc)")
    p.add_argument("--max-points", type=limits.arg("max_points"), default=None, metavar="N", help="decimate to at most N points")
    p.add_argument("--color", choices=("tonemapped", "raw"), default="tonemapped",
                   help="displayColor: tone-mapped (default) or raw irradiance")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from pointsss.usd_out import export_points
    from pointsss.validate import check_output_file

    check_output_file(args.out, "--out")
    info = export_points(args.cloud, args.out, max_points=args.max_points, color=args.color)
    voxel = f", voxel {info['voxel']:.4g}" if info["voxel"] else ""
    print(f"wrote {info['points']:,} of {info['source_points']:,} points{voxel} ({info['color']} displayColor) "
          f"-> {info['path']}")
    return 0
