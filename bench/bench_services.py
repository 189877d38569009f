#!/usr/bin/env python3
"""What the gRPC services cost over the in-process calls, on loopback.

    python bench/bench_services.py [--points 10000,100000] [--repeats 5]

Bakes a lit plane, then times, mean ± standard deviation over the repeats:
EvaluatePoints through a local `pointsss serve evaluate` against
Integrator.exitance in-process (same cloud, same points, same results), and
one EvaluateTile against evaluate_tile in-process. Prints the machine and
the command.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _machine import machine  # noqa: E402 - bench/ is the script's own folder

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))




def timed(fn, repeats: int) -> tuple[float, float]:
    fn()  # warm: cloud cache, imports, connections
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    return statistics.mean(runs), statistics.stdev(runs) if len(runs) > 1 else 0.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", default="10000,100000")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--spacing", type=float, default=0.02)
    args = parser.parse_args()

    from scenes import make_plane_stage

    from pointsss import Integrator, profile_from_dict
    from pointsss.bake import bake
    from pointsss.cloud.store import open_cloud
    from pointsss.evaluate import evaluate_tile
    from pointsss.services.client import EvaluateClient
    from pointsss.services.local import spawn

    print(f"machine: {machine()}")
    print(f"command: python bench/bench_services.py --points {args.points} --repeats {args.repeats} "
          f"--spacing {args.spacing}")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        stage = make_plane_stage(root / "shot.usda", size=4.0,
                                 material_kwargs=dict(color=(0.8, 0.5, 0.3), radius=(1.0, 0.5, 0.25), scale=0.2))
        result = bake(stage, 1, str(root / "cloud"), spacing=args.spacing)
        store = open_cloud(str(root / "cloud"))
        cloud = store.load()
        group = store.manifest["groups"][0]
        print(f"cloud: {cloud.n_points} points")
        integ = Integrator(cloud, profile_from_dict(group["profile"]))
        rng = np.random.default_rng(0)
        print("| call | points | in-process | through gRPC | overhead | gRPC points/s |")
        print("|---|---:|---:|---:|---:|---:|")
        with spawn("evaluate", roots=[root]) as worker, EvaluateClient(worker.address, token="") as client:
            for m in (int(x) for x in args.points.split(",")):
                pos = np.column_stack([rng.uniform(-1.8, 1.8, (m, 2)), np.zeros(m)])
                nrm = np.tile(np.float32([0, 0, 1]), (m, 1))
                irr = rng.uniform(0.5, 2.0, (m, 3)).astype(np.float32)
                grp = np.full(m, group["id"], np.int32)
                a, da = timed(lambda: integ.exitance(pos, nrm, irr, grp), args.repeats)
                b, db = timed(lambda: client.evaluate_points(root / "cloud", pos, nrm, irr, grp), args.repeats)
                print(f"| EvaluatePoints | {m} | {a * 1e3:.1f} ± {da * 1e3:.1f} ms | {b * 1e3:.1f} ± {db * 1e3:.1f} ms "
                      f"| {(b - a) * 1e3:.1f} ± {np.hypot(da, db) * 1e3:.1f} ms | {m / b / 1e3:.0f} k |")
            kw = dict(resolution=(64, 48), camera="/World/Camera", time_metadata=False)
            a, da = timed(lambda: evaluate_tile(stage, 1, str(root / "cloud"), 0, (1, 1), str(root / "a.exr"), **kw),
                          args.repeats)
            b, db = timed(lambda: client.evaluate_tile(stage, 1, root / "cloud", 0, (1, 1), root / "b.exr", **kw),
                          args.repeats)
            print(f"| EvaluateTile 64x48 | {64 * 48} px | {a * 1e3:.0f} ± {da * 1e3:.0f} ms | {b * 1e3:.0f} ± "
                  f"{db * 1e3:.0f} ms | {(b - a) * 1e3:.0f} ± {np.hypot(da, db) * 1e3:.0f} ms | |")
        del result
    return 0


if __name__ == "__main__":
    sys.exit(main())
