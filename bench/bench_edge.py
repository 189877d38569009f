"""Benchmark of the shadow-edge correction (pointsss.evaluate.edge) on a lit
scene like a production shot: its CPU time against the core traversal's, and
what it does to the image against a dense reference of the correction.

Scene (procedural): an SSS UV sphere of radius 1 (standard_surface, mean free
paths 0.05 / 0.025 / 0.0125) under a hard sun (angle 0) from above, with a
non-SSS bar between them casting a hard shadow across the lit cap, a dome and
two rect lights from the sides. Baked at ``--spacing`` (0.008: about 200 k
cloud points), evaluated as one tile of ``--resolution`` at 1 spp.

Runs, each a fresh evaluate_tile (its Stats.1 record gives the phase CPU and
the counts):

- ``off``: no correction (``edge_samples=0``), eq. (2) as published;
- each ``--settings`` entry ``method/samples/light_samples/threshold``
  (method ``line`` or ``disk``, see evaluate_tile's edge_method);
- ``reference``: every disk with a residual corrected (threshold 0) by the
  Monte Carlo estimate over the whole disk (method ``disk``, no assumption
  on the light's shape) with ``--ref-samples`` disk points of
  ``--ref-light-samples`` light directions.

The error of each run is the relative RMSE of its RGB against the reference
over SSS pixels (per pixel and channel, floor 1 % of the reference's mean), and
its share of the error the correction removes is printed as ``kept`` (1 = as
far off as no correction). Run:

    .venv/bin/python bench/bench_edge.py [--spacing 0.008] [--resolution 200x200]
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))

from _machine import machine  # noqa: E402 - bench/ is the script's own folder


def build_stage(path: Path, n_lat: int = 96, n_lon: int = 192) -> str:
    """The lit sphere described in the module docstring; returns the stage path."""
    from pxr import Usd
    from scenes import (add_box, add_camera, add_distant_light, add_dome_light, add_rect_light, add_sphere,
                        add_sss_material, make_stage)

    stage = make_stage(path)
    mat = add_sss_material(stage, "/World/Looks/SSS", "standard_surface", scale=0.05)
    add_sphere(stage, "/World/Sphere", 1.0, (0.0, 0.0, 0.0), n_lat=n_lat, n_lon=n_lon, material=mat)
    plain = add_sss_material(stage, "/World/Looks/Plain", "plain")
    add_box(stage, "/World/Bar", (0.25, 4.0, 0.25), (0.15, 0.0, 2.5), material=plain)
    add_distant_light(stage, "/World/Sun", direction=(-0.25, 0.0, -1.0), intensity=3.0, angle=0.0)
    add_dome_light(stage, "/World/Dome", intensity=0.25)
    add_rect_light(stage, "/World/KeyRect", position=(3.0, -1.0, 1.5), direction=(-3.0, 1.0, -1.5),
                   width=1.0, height=1.0, intensity=4.0)
    add_rect_light(stage, "/World/FillRect", position=(-2.5, 2.0, 2.0), direction=(2.5, -2.0, -2.0),
                   width=1.5, height=0.75, intensity=2.0)
    add_camera(stage, "/World/Camera", position=(0.0, 0.0, 10.0), focal_length=165.0,
               horizontal_aperture=36.0, vertical_aperture=36.0)
    stage.GetRootLayer().Save()
    Usd.Stage.Open(str(path))  # it reads back
    return str(path)


def read_rgb(path: Path) -> tuple[np.ndarray, np.ndarray]:
    from pointsss.evaluate.exr import read_exr

    img = read_exr(path)
    rgb = np.stack([img.channels[c] for c in "RGB"], -1).astype(np.float64)
    return rgb, img.channels["A"] > 0


def rel_rmse(got: np.ndarray, ref: np.ndarray, mask: np.ndarray) -> float:
    r, g = ref[mask], got[mask]
    floor = 0.01 * float(np.mean(r))
    return float(np.sqrt(np.mean(((g - r) / np.maximum(r, floor)) ** 2)))


def run(stage: str, cloud: Path, out: Path, resolution: tuple[int, int], **kw) -> dict:
    from pointsss.evaluate.tile import SCENE_CACHE, evaluate_tile

    SCENE_CACHE.clear()  # a fresh evaluate each time: its scene phase is not part of what is compared
    return evaluate_tile(stage, 1, cloud, 0, (1, 1), out, camera="/World/Camera", resolution=resolution,
                         time_metadata=False, **kw)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--spacing", type=float, default=0.008, help="bake spacing (0.008: ~200 k points)")
    ap.add_argument("--resolution", default="200x200")
    ap.add_argument("--settings", default="line/14/1/0.01,disk/64/1/0.01",
                    help="comma list of method/edge samples/light samples/threshold to time")
    ap.add_argument("--ref-samples", type=int, default=192)
    ap.add_argument("--ref-light-samples", type=int, default=16)
    ap.add_argument("--keep", help="work folder to keep (default: a temporary one)")
    args = ap.parse_args(argv)
    res = tuple(int(v) for v in args.resolution.lower().split("x"))

    import pointsss

    print(f"# machine: {machine()}; load average at start {os.getloadavg()[0]:.1f}")
    print("# command: python bench/bench_edge.py " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:])))
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_edge_"))
    work.mkdir(parents=True, exist_ok=True)
    stage = build_stage(work / "lit_sphere.usda")
    t0 = time.perf_counter()
    baked = pointsss.bake(stage, 1, work / "cloud", spacing=args.spacing)
    n_points = int(baked.manifest.get("counts", {}).get("points", 0))
    print(f"# bake: {time.perf_counter() - t0:.1f} s wall" + (f", {n_points} cloud points" if n_points else ""))

    ref = run(stage, work / "cloud", work / "ref.exr", res, edge_samples=args.ref_samples,
              edge_light_samples=args.ref_light_samples, edge_threshold=0.0, edge_method="disk")
    ref_rgb, mask = read_rgb(work / "ref.exr")
    rows = [("off", dict(edge_samples=0))]
    for s in args.settings.split(","):
        method, n, ls, th = s.split("/")
        rows.append((s, dict(edge_method=method, edge_samples=int(n), edge_light_samples=int(ls),
                             edge_threshold=float(th))))
    off_err = None
    print(f"# shading points: {ref['counts']['shading_points']}; reference: {args.ref_samples} disk points x "
          f"{args.ref_light_samples} light directions at every disk with a residual "
          f"({ref['counts'].get('edge_corrected_points', 0)} points)")
    print("setting | core CPU s (k-NN + traversal) | edge CPU s | edge / core | corrected points | edge rays | "
          "rel. RMSE vs reference | kept")
    for i, (name, kw) in enumerate(rows):
        out = work / f"run{i}.exr"
        rec = run(stage, work / "cloud", out, res, **kw)
        rgb, _ = read_rgb(out)
        err = rel_rmse(rgb, ref_rgb, mask)
        off_err = err if off_err is None else off_err
        trav = rec["phases"]["traversal"]["cpu_s"] + rec["phases"].get("knn", {}).get("cpu_s", 0.0)
        edge = rec["phases"].get("edge_correction", {}).get("cpu_s", 0.0)
        print(f"{name} | {trav:.2f} | {edge:.2f} | {edge / trav:.2f} | "
              f"{rec['counts'].get('edge_corrected_points', 0)} | {rec['counts'].get('edge_rays', 0)} | "
              f"{100 * err:.3f} % | {err / off_err if off_err else 0:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
