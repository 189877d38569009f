"""Bake benchmark: points sampled and lit per second, one distant light, end to end.

A UV sphere (radius 1, 192×96 quads) lit from one side by one distant light
(hard, angle 0: one shadow ray per point) and a box occluder, baked at
spacings that give about --points samples. Reports per phase (sampling,
lighting, tree build, store write) and end to end, points per second as the
median of --repeat bakes with the min-max spread, plus bytes on disk per
point, and the sampling and end-to-end rates per CPU-second (all threads; on a
shared machine these move less with the load than wall rates). Camera culling
is off (no camera), so every sample is lit. --method picks the surface sampler
(pointsss.bake.sampling.METHODS; default the bake's); --baseline times the
path before blue-noise sampling and the terminator offset: the stratified
sampler, with shadow rays from the facets.

    .venv/bin/python bench/bench_bake.py [--points 250000 1000000] [--repeat 3] [--method stratified] [--baseline]
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, nargs="+", default=[250_000, 1_000_000])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--method", default=None, help="surface sampler (default: the bake's)")
    ap.add_argument("--baseline", action="store_true",
                    help="the stratified sampler and shadow rays from the facets (the path before either change)")
    args = ap.parse_args()
    if args.baseline:
        import pointsss.lighting.terminator as terminator

        args.method = "stratified"
        terminator.mesh_shadow_origins = lambda meshes, mesh_index, triangle, points, barycentric: points

    from pxr import Usd

    import scenes
    from _machine import machine

    from pointsss.bake import bake

    tmp = Path(tempfile.mkdtemp(prefix="pointsss-bench-bake-"))
    try:
        path = tmp / "sphere.usda"
        scenes.make_sphere_stage(path, radius=1.0, n_lat=96, n_lon=192, camera=False)
        stage = Usd.Stage.Open(str(path))
        plain = scenes.add_sss_material(stage, "/World/Looks/Plain", "plain")
        scenes.add_box(stage, "/World/Occluder", 0.5, (2.0, 0.0, 0.0), material=plain)
        stage.GetRootLayer().Save()
        print(f"# bench_bake: sphere r=1 (36,864 quads) + box occluder, one distant light, no camera culling")
        print(f"# machine: {machine()}")
        print(f"# sampler: {args.method or 'default'}{' (baseline: rays from the facets)' if args.baseline else ''}")
        print(f"# command: {' '.join([Path(sys.executable).name] + sys.argv)}")
        print("| points | sampling Mpt/s | lighting Mpt/s | sampled+lit Mpt/s | tree build Mpt/s | store write Mpt/s "
              "| end to end Mpt/s | sampling Mpt/CPU-s | end to end Mpt/CPU-s | B/point disk | B/point memory |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for target in args.points:
            spacing = math.sqrt(4 * math.pi / target)
            runs = []
            for r in range(args.repeat):
                out = tmp / f"cloud-{target}-{r}"
                t0, c0 = time.perf_counter(), time.process_time()
                res = bake(str(path), 1, out, spacing=spacing, sampling_method=args.method)
                wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                ph = {k: v["wall_s"] for k, v in res.stats["phases"].items()}
                n = res.stats["counts"]["samples"]
                runs.append({"n": n, "sampling": n / ph["sampling"], "lighting": n / ph["lighting"],
                             "both": n / (ph["sampling"] + ph["lighting"]), "tree": n / ph["tree_build"],
                             "store": n / ph["store_write"], "e2e": n / wall,
                             "sampling_cpu": n / res.stats["phases"]["sampling"]["cpu_s"], "e2e_cpu": n / cpu,
                             "disk": res.stats["disk"]["bytes_on_disk"] / n,
                             "mem": res.stats["memory"]["cloud_bytes"] / n})
                shutil.rmtree(out, ignore_errors=True)

            def fmt(key: str) -> str:
                v = np.array([r[key] for r in runs]) / 1e6
                return f"{np.median(v):.2f} ({v.min():.2f}-{v.max():.2f})"

            print(f"| {runs[0]['n']:,} | {fmt('sampling')} | {fmt('lighting')} | {fmt('both')} | {fmt('tree')} | "
                  f"{fmt('store')} | {fmt('e2e')} | {fmt('sampling_cpu')} | {fmt('e2e_cpu')} | {runs[0]['disk']:.2f} | "
                  f"{runs[0]['mem']:.1f} |")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
