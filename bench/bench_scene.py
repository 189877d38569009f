"""Scene-reading benchmark: triangles read per second by load_scene, for a
polygonal mesh, a Catmull-Clark mesh at levels 1-3 and a point instancer, and the area accuracy
of the refinement against a dense reference.

    python bench/bench_scene.py [--repeats 5] [--resolution 250] [--instances 10000]

Prints the machine, the command and one line per case: mean ± standard
deviation over the repeats.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

import scenes  # noqa: E402
from pointsss.scene import load_scene  # noqa: E402
from pointsss.scene import subdiv as sd  # noqa: E402
from _machine import machine  # noqa: E402 - bench/ is the script's own folder




def timed(fn, repeats):
    ts = []
    out = None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
    return np.array(ts), out


def area(mesh: sd.Polygons) -> float:
    corners, _ = sd.fan_triangles(mesh.counts, mesh.indices)
    t = mesh.indices[corners]
    p = mesh.points
    return float(0.5 * np.linalg.norm(np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]]), axis=1).sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--resolution", type=int, default=250, help="grid quads per side")
    ap.add_argument("--instances", type=int, default=10000, help="point-instancer instances")
    a = ap.parse_args()
    print(f"machine: {machine()}; load average at start {os.getloadavg()[0]:.1f}")
    print(f"command: python bench/bench_scene.py --repeats {a.repeats} --resolution {a.resolution} "
          f"--instances {a.instances}")
    n = a.resolution
    for scheme, levels in (("none", [0]), ("catmullClark", [1, 2, 3])):
        stage = scenes.make_stage()
        scenes.add_plane(stage, "/World/M", 10.0, n, subdivision_scheme=scheme)
        for level in levels:
            ts, scene = timed(lambda: load_scene(stage, 1, subdiv_level=level), a.repeats)
            tri = sum(len(m.triangles) for m in scene.meshes)
            rate = tri / ts
            print(f"load_scene {scheme:12s} cage {n * n:7d} quads level {level}: {tri:9d} triangles, "
                  f"{ts.mean():.3f} ± {ts.std(ddof=1) if len(ts) > 1 else 0:.3f} s, "
                  f"{rate.mean() / 1e6:.2f} ± {rate.std(ddof=1) / 1e6 if len(ts) > 1 else 0:.2f} M triangles/s")
    # point instancing: many small instances of one prototype
    from pxr import Sdf, UsdGeom, Vt

    stage = scenes.make_stage()
    inst = UsdGeom.PointInstancer.Define(stage, "/World/Scatter")
    scenes.add_sphere(stage, "/World/Scatter/Protos/P", 0.1, n_lat=8, n_lon=16)
    inst.CreatePrototypesRel().SetTargets([Sdf.Path("/World/Scatter/Protos/P")])
    n_inst = a.instances
    inst.CreateProtoIndicesAttr(Vt.IntArray([0] * n_inst))
    rng = np.random.default_rng(0)
    inst.CreatePositionsAttr(Vt.Vec3fArray.FromNumpy((rng.random((n_inst, 3)) * 100).astype(np.float32)))
    ts, scene = timed(lambda: load_scene(stage, 1), a.repeats)
    tri = sum(len(m.triangles) for m in scene.meshes)
    rate = n_inst / ts
    print(f"load_scene point instancer {n_inst} instances of a {tri // n_inst}-triangle sphere: "
          f"{ts.mean():.3f} ± {ts.std(ddof=1) if len(ts) > 1 else 0:.3f} s, "
          f"{rate.mean() / 1e3:.1f} ± {rate.std(ddof=1) / 1e3 if len(ts) > 1 else 0:.1f} k instances/s")
    p, c, i = scenes.box_arrays(2.0)
    ref = area(sd.refine(sd.Polygons(p, c, i), sd.CATMULL_CLARK, 8))
    row_l = [area(sd.refine(sd.Polygons(p, c, i), sd.CATMULL_CLARK, L)) / ref - 1 for L in range(1, 7)]
    row_n = [area(sd.refine(sd.Polygons(p, c, i), sd.CATMULL_CLARK, L, limit=False)) / ref - 1 for L in range(1, 7)]
    print(f"load average at end {os.getloadavg()[0]:.1f}")
    print("Catmull-Clark cube area error vs level 8, levels 1..6:")
    print("  with limit projection: " + "  ".join(f"{100 * e:+.3f} %" for e in row_l))
    print("  without:               " + "  ".join(f"{100 * e:+.3f} %" for e in row_n))


if __name__ == "__main__":
    main()
