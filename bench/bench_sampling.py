"""Surface sampler benchmark: the disk-corrected error on a sphere at low density, per sampling method.

A sphere of radius 10 mm of skin1 (Jensen et al. 2001, per mm; blue channel, the shortest mean free
path) meshed as a fine UV sphere (--lat × 2·--lat facets), uniformly lit (E = 1), sampled at spacings of
--spacings mean free paths by each method, and evaluated with the default disk-corrected integrator at
--queries random points of the sphere. The reference is exact: for E = 1 on a sphere, M is the same at
every point, M = ∫₀^π Rd(2R sin(θ/2)) 2πR² sin θ dθ (1D adaptive quadrature). Reports the relative
RMS, 99th percentile and maximum error over the query points, as the median over --seeds seeds, and the
sampling rate (points per CPU-second of sample_surface).

    .venv/bin/python bench/bench_sampling.py [--spacings 1 2 4] [--seeds 3] [--queries 4000]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # scenes.py, the stage helpers

RADIUS = 10.0
BLUE = 2


def exact_uniform(profile, radius: float, channel: int) -> float:
    from scipy.integrate import quad

    def f(theta: float) -> float:
        chord = 2.0 * radius * math.sin(theta / 2.0)
        return float(profile.rd([chord])[0, channel]) * 2.0 * math.pi * radius**2 * math.sin(theta)

    reach = 2.0 * math.asin(min(1.0, float(profile.radius()[channel]) * 2 / (2 * radius)))
    a = quad(f, 0.0, reach, limit=500, epsrel=1e-10, points=[reach * 1e-3, reach * 1e-2, reach * 0.1])[0]
    b = quad(f, reach, math.pi, limit=200, epsrel=1e-10)[0] if reach < math.pi else 0.0
    return a + b


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--spacings", type=float, nargs="+", default=[1.0, 2.0, 4.0], help="in mean free paths")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--queries", type=int, default=4000)
    ap.add_argument("--lat", type=int, default=192)
    ap.add_argument("--methods", nargs="+", default=["stratified", "elimination"])
    args = ap.parse_args()

    from _machine import machine
    from scenes import sphere_mesh

    from pointsss import Dipole, Integrator, PointCloud
    from pointsss.bake.sampling import sample_surface

    skin1 = Dipole((0.032, 0.17, 0.48), (0.74, 0.88, 1.01), 1.3)
    mfp = 1.0 / float(skin1.sigma_tr[BLUE])
    exact = exact_uniform(skin1, RADIUS, BLUE)
    mesh = sphere_mesh(args.lat, 2 * args.lat, RADIUS)
    rng = np.random.default_rng(12)
    q = rng.normal(size=(args.queries, 3))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    print(f"# bench_sampling: sphere r = {RADIUS:g} mm of skin1 (blue mfp {mfp:.3f} mm), {len(mesh.triangles)} "
          f"facets, E = 1, disk-corrected integrator (defaults), {args.queries} query points, exact M = {exact:.6f}")
    print(f"# machine: {machine()}")
    print(f"# command: {' '.join([Path(sys.executable).name] + sys.argv)}")
    print("| spacing (mfp) | method | points | rel. RMS | p99 | max | mean bias | sampling Mpt/CPU-s |")
    print("|---|---|---|---|---|---|---|---|")
    for s_mfp in args.spacings:
        spacing = s_mfp * mfp
        for method in args.methods:
            rows = []
            for seed in range(args.seeds):
                c0 = time.process_time()
                smp = sample_surface(mesh, spacing, seed=seed, method=method)
                cpu = time.process_time() - c0
                n = len(smp)
                cloud = PointCloud(smp.positions, smp.normals, smp.areas, np.ones((n, 3)))
                m = Integrator(cloud, skin1).exitance(q * RADIUS, q, np.ones((len(q), 3)))[:, BLUE]
                e = m / exact - 1.0
                rows.append((n, math.sqrt(float(np.mean(e**2))), float(np.percentile(np.abs(e), 99)),
                             float(np.abs(e).max()), float(e.mean()), n / max(cpu, 1e-9) / 1e6))
            med = np.median(np.array(rows), axis=0)
            print(f"| {s_mfp:g} | {method} | {int(med[0]):,} | {med[1]:.4f} | {med[2]:.4f} | {med[3]:.4f} | "
                  f"{med[4]:+.4f} | {med[5]:.2f} |", flush=True)


if __name__ == "__main__":
    main()
