"""Numerical-core benchmark and defaults study.

    python bench/bench_core.py defaults            # the study behind docs/defaults.md
    python bench/bench_core.py perf --sizes 1e5 1e6 1e7 [--threads 1 2]
    python bench/bench_core.py packets --extents 1 2 3 4      # the packets' cell size against its cost and error

Prints its figures, the machine and the command. Speed figures always come
with their error against the brute-force sum (on a subsample).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np
from scipy import integrate

from pointsss import Dipole, Integrator, PointCloud, brute_force_exitance
from pointsss.integrator import DEFAULT_DISK_SCALE, DEFAULT_K, DEFAULT_MAX_SOLID_ANGLE
from _machine import machine  # noqa: E402 - bench/ is the script's own folder

SKIN1 = Dipole((0.032, 0.17, 0.48), (0.74, 0.88, 1.01), 1.3)  # JMLH 2001, per mm
BLUE = 2




def header() -> None:
    print(f"# machine: {machine()}")
    print(f"# command: python {' '.join(sys.argv)}")


# -- analytic cases -----------------------------------------------------------

def jittered_plane(spacing: float, half: float, rng) -> np.ndarray:
    n = int(math.ceil(half / spacing))
    g = np.arange(-n, n + 1) * spacing
    x, y = np.meshgrid(g, g)
    p = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    p[:, :2] += rng.uniform(-0.5, 0.5, (len(p), 2)) * spacing
    return p


def shadow_reference(profile, c: int, xs: np.ndarray) -> np.ndarray:
    radius = profile.radius()[c]

    def line(u: float) -> float:
        return 2 * integrate.quad(lambda y: profile.rd([math.hypot(u, y)])[0, c], 0, 2 * radius,
                                  points=[0.05 * radius, 0.2 * radius], limit=200, epsrel=1e-9)[0]

    out = []
    for x in xs:
        tail = integrate.quad(line, abs(x), 2 * radius, points=[abs(x) + 0.05 * radius], limit=200, epsrel=1e-8)[0]
        out.append(tail if x >= 0 else profile.total_reflectance()[c] - tail)
    return np.asarray(out)


def lit_sphere(n: int, radius: float, rng):
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    area = np.full(n, 4 * math.pi * radius * radius / n)
    e = np.clip(v[:, :1], 0, None) * np.array([1.0, 0.8, 0.6])
    return v * radius, v, area, e


def rel_rms(value, ref) -> float:
    return float(np.sqrt(np.mean((value - ref) ** 2)) / np.sqrt(np.mean(ref**2)))


def study_defaults(args) -> None:
    header()
    rng = np.random.default_rng(1)
    mfp = 1.0 / SKIN1.sigma_tr[BLUE]
    exact = SKIN1.total_reflectance()[BLUE]
    scales = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0)
    print("\n## uniform plane, skin1 blue, jittered grid: relative RMSE against E * total (k = 10)")
    print("spacing/mfp | plain | " + " | ".join(f"disk x{s}" for s in scales))
    for sp in (0.25, 0.5, 1.0, 2.0, 4.0):
        h = sp * mfp
        p = jittered_plane(h, SKIN1.radius()[BLUE] + 3 * h, rng)
        cloud = PointCloud(p, np.tile([0, 0, 1.0], (len(p), 1)), np.full(len(p), h * h), np.ones((len(p), 3)))
        q = np.column_stack([rng.uniform(-3 * h, 3 * h, (500, 2)), np.zeros(500)])
        nq, eq = np.tile([0, 0, 1.0], (500, 1)), np.ones((500, 3))
        row = [Integrator(cloud, SKIN1, disk=False, max_solid_angle=0.0).exitance(q, nq, eq)[:, BLUE]]
        row += [Integrator(cloud, SKIN1, disk_scale=s, max_solid_angle=0.0).exitance(q, nq, eq)[:, BLUE] for s in scales]
        print(f"{sp} | " + " | ".join(f"{np.sqrt(np.mean((m / exact - 1) ** 2)):.4f}" for m in row))
    print("\n## k at spacing 2 mfp, disk_scale 2 / (k/10)^0.5 (same alpha on average)")
    h = 2 * mfp
    p = jittered_plane(h, SKIN1.radius()[BLUE] + 3 * h, rng)
    cloud = PointCloud(p, np.tile([0, 0, 1.0], (len(p), 1)), np.full(len(p), h * h), np.ones((len(p), 3)))
    q = np.column_stack([rng.uniform(-3 * h, 3 * h, (500, 2)), np.zeros(500)])
    for k in (4, 10, 20, 40):
        m = Integrator(cloud, SKIN1, k=k, disk_scale=2.0 / math.sqrt(k / 10), max_solid_angle=0.0).exitance(
            q, np.tile([0, 0, 1.0], (500, 1)), np.ones((500, 3)))[:, BLUE]
        print(f"k={k}: {np.sqrt(np.mean((m / exact - 1) ** 2)):.4f}")

    print("\n## shadow edge, skin1 blue: RMSE / lit level over x in [-3, 3] mfp")
    print("spacing/mfp | plain | " + " | ".join(f"disk x{s}" for s in scales))
    xs = np.linspace(-3 * mfp, 3 * mfp, 41)
    ref = shadow_reference(SKIN1, BLUE, xs)
    for sp in (0.5, 1.0, 2.0):
        h = sp * mfp
        errs = {}
        for trial in range(3):
            p = jittered_plane(h, SKIN1.radius()[BLUE] + 3 * h, rng)
            e = np.where(p[:, :1] < 0, 1.0, 0.0) * np.ones(3)
            cloud = PointCloud(p, np.tile([0, 0, 1.0], (len(p), 1)), np.full(len(p), h * h), e)
            q = np.column_stack([xs, rng.uniform(-h, h, xs.size), np.zeros(xs.size)])
            ex = np.where(xs < 0, 1.0, 0.0)[:, None] * np.ones(3)
            nq = np.tile([0, 0, 1.0], (xs.size, 1))
            runs = [("plain", Integrator(cloud, SKIN1, disk=False, max_solid_angle=0.0))]
            runs += [(s, Integrator(cloud, SKIN1, disk_scale=s, max_solid_angle=0.0)) for s in scales]
            for key, it in runs:
                m = it.exitance(q, nq, ex)[:, BLUE]
                errs.setdefault(key, []).append(np.mean((m - ref) ** 2))
        print(f"{sp} | " + " | ".join(f"{math.sqrt(np.mean(v)) / exact:.4f}" for v in errs.values()))

    print("\n## shadow edge with the evaluator's edge correction (pointsss.evaluate.edge, 64 samples),")
    print("## same cases: RMSE / lit level over x in [-3, 3] mfp")
    from pointsss.evaluate.edge import DEFAULT_EDGE_THRESHOLD, local_edge_correction

    def step(pts, _normals):
        return np.where(pts[:, :1] < 0, 1.0, 0.0) * np.ones(3)

    print("spacing/mfp | " + " | ".join(f"disk x{s}" for s in scales))
    for sp in (0.5, 1.0, 2.0, 3.5):
        h = sp * mfp
        errs = {}
        for trial in range(3):
            p = jittered_plane(h, SKIN1.radius()[BLUE] + 3 * h, rng)
            cloud = PointCloud(p, np.tile([0, 0, 1.0], (len(p), 1)), np.full(len(p), h * h), step(p, None))
            q = np.column_stack([xs, rng.uniform(-h, h, xs.size), np.zeros(xs.size)])
            ex, nq = step(q, None), np.tile([0, 0, 1.0], (xs.size, 1))
            for s_ in scales:
                t = Integrator(cloud, SKIN1, disk_scale=s_, max_solid_angle=0.0).exitance_terms(q, nq, ex)
                f = t["spread"] > DEFAULT_EDGE_THRESHOLD
                corr = np.zeros((xs.size, 3))
                corr[f] = local_edge_correction(SKIN1, t["alpha"][f], q[f], nq[f], ex[f], step, samples=64)
                m = t["global"][:, BLUE] + np.maximum(t["local"][:, BLUE] + corr[:, BLUE], 0.0)
                errs.setdefault(s_, []).append(np.mean((m - ref) ** 2))
        print(f"{sp} | " + " | ".join(f"{math.sqrt(np.mean(v)) / exact:.4f}" for v in errs.values()))

    print("\n## tree error against brute force, sphere r = 20 mm, 40k points, skin1: relative RMS, nodes/query")
    p, n, a, e = lit_sphere(40000, 20.0, rng)
    cloud = PointCloud(p, n, a, e)
    sel = rng.choice(len(p), 300, replace=False)
    q = p[sel]
    ref_plain = brute_force_exitance(cloud, SKIN1, q)
    ref_disk = Integrator(cloud, SKIN1, max_solid_angle=0.0).exitance(q, n[sel], e[sel])
    print("max_solid_angle | plain error | plain nodes | disk error | disk nodes")
    for eps in (0.01, 0.03, 0.1, 0.2, 0.3, 0.5, 1.0):
        tp = Integrator(cloud, SKIN1, disk=False, max_solid_angle=eps).exitance_terms(q, n[sel], e[sel])
        td = Integrator(cloud, SKIN1, max_solid_angle=eps).exitance_terms(q, n[sel], e[sel])
        print(f"{eps} | {rel_rms(tp['exitance'], ref_plain):.4f} | {tp['nodes'].mean():.0f} | "
              f"{rel_rms(td['exitance'], ref_disk):.4f} | {td['nodes'].mean():.0f}")


# -- performance ----------------------------------------------------------------

def perf(args) -> None:
    header()
    print(f"# load average at start: {os.getloadavg()[0]:.1f} (other work on the machine inflates wall times;"
          " the CPU-time rates are per busy core)")
    rng = np.random.default_rng(2)
    # profile construction, tables included
    reps = 50
    t0 = time.perf_counter()
    for _ in range(reps):
        Dipole((0.032, 0.17, 0.48), (0.74, 0.88, 1.01), 1.3)
    dipole_ms = (time.perf_counter() - t0) / reps * 1e3
    from pointsss import Burley
    t0 = time.perf_counter()
    for _ in range(reps):
        Burley((0.4, 0.5, 0.6), (1.0, 2.0, 3.0))
    burley_ms = (time.perf_counter() - t0) / reps * 1e3
    print(f"# profile with its tables built in: dipole {dipole_ms:.2f} ms, burley {burley_ms:.2f} ms")
    radius = 100.0  # mm: a head-sized sphere of skin1, lit from +x
    print(f"# sphere r = {radius:g} mm of skin1 (JMLH 2001, per mm), lit from one side (E = max(0, n.x));")
    print("# shading points: cloud points in tree order, jittered by 1 um (coherent, as a tile's pixels are);")
    print("# error: relative RMS over random points of the whole sphere against brute_force_exitance (plain)"
          f" or the same method with every node opened (disk); defaults k = {DEFAULT_K}, disk_scale = {DEFAULT_DISK_SCALE:g},"
          f" max_solid_angle = {DEFAULT_MAX_SOLID_ANGLE:g}, leaf_size = 16")
    print("\nN | threads | build wall s | build M pts/s (wall) | build M pts/s (CPU-time rate x threads) | bytes/pt")
    rows = []
    for size in args.sizes:
        n = int(float(size))
        p, nrm, area, e = lit_sphere(n, radius, rng)
        cloud = None
        for t in args.threads:
            del cloud
            cpu0, t0 = time.process_time(), time.perf_counter()
            cloud = PointCloud(p, nrm, area, e, threads=t)
            wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
            print(f"{n:.0e} | {t} | {wall:.3f} | {n / wall / 1e6:.2f} | {n / cpu / 1e6 * t:.2f} | "
                  f"{cloud.nbytes / n:.1f}")
        m = min(args.queries, n)
        start = rng.integers(0, n - m + 1)
        idx = cloud.order[start:start + m]
        q = p[idx] + rng.normal(scale=1e-3, size=(m, 3))
        qn, qe = nrm[idx], e[idx]
        # tree error over the whole sphere (a random subsample; brute force is O(N) per point)
        check = rng.choice(n, min(args.check, n, max(50, int(4e8 // n))), replace=False)
        cq = p[check] + rng.normal(scale=1e-3, size=(check.size, 3))
        refs = {"plain": brute_force_exitance(cloud, SKIN1, cq)}
        for rule in args.alpha_rules:
            refs[rule] = Integrator(cloud, SKIN1, max_solid_angle=0.0, alpha_rule=rule).exitance(
                cq, nrm[check], e[check])
        variants = [(m, False) for m in ["plain", *args.alpha_rules]]
        if args.packets:
            variants += [(m, True) for m in ["plain", *args.alpha_rules]]
        for t in args.threads:
            for method, packets in variants:
                disk = method != "plain"
                it = Integrator(cloud, SKIN1, disk=disk, threads=t, packets=packets,
                                **({"alpha_rule": method} if disk else {}))
                it.exitance(q[:1000], qn[:1000], qe[:1000])  # warm
                cpu0, t0 = time.process_time(), time.perf_counter()
                out = it.exitance_terms(q, qn, qe)
                wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
                err = rel_rms(it.exitance(cq, nrm[check], e[check]), refs[method])
                label = (f"disk, alpha_rule {method}" if disk else "plain") + (", packets" if packets else "")
                rows.append(f"{n:.0e} | {t} | {label} | {m:,} | {cpu:.2f} | {m / wall:,.0f} | {m / cpu * t:,.0f} | "
                            f"{err:.4f} | {out['nodes'].mean():.0f}")
        if args.random_order:
            sel = rng.choice(n, m, replace=False)
            it = Integrator(cloud, SKIN1, threads=1)
            cpu0 = time.process_time()
            it.exitance(p[sel], nrm[sel], e[sel])
            cpu = time.process_time() - cpu0
            rows.append(f"{n:.0e} | 1 | disk, random order | {m:,} | {cpu:.2f} | - | {m / cpu:,.0f} | - | -")
        del cloud, p, nrm, area, e
    print("\nN | threads | method | shading pts | CPU s | shading pts/s (wall) | shading pts/s per core x threads (CPU) | tree error"
          " | nodes/query")
    for r in rows:
        print(r)


def packets(args) -> None:
    """The packets' cell diagonal (its factor over the disk radius) against speed and tree error: one thread,
    coherent shading points of a lit patch of the bench sphere, lowest CPU of --repeats."""
    header()
    rng = np.random.default_rng(2)
    n = int(float(args.size))
    p, nrm, area, e = lit_sphere(n, 100.0, rng)
    cloud = PointCloud(p, nrm, area, e, threads=1)
    order = np.asarray(cloud.order)
    start = int(np.argmax(p[order, 0] > 70.0))  # a lit patch, in tree order
    idx = order[start:start + args.queries]
    q = p[idx] + rng.normal(scale=1e-3, size=(idx.size, 3))
    step = max(1, idx.size // args.check)
    cq, ci = q[::step], idx[::step]
    print(f"# {n:.0e} cloud points, {idx.size} coherent shading points, 1 thread; tree error: relative RMS over"
          f" {cq.shape[0]} of them against the same method with every node opened")
    print("rule | packets | extent | shading pts/s (CPU) | tree error | nodes/query")
    for rule in args.alpha_rules:
        ref = Integrator(cloud, SKIN1, alpha_rule=rule, threads=1, max_solid_angle=0.0).exitance(cq, nrm[ci], e[ci])
        for extent in [None, *args.extents]:
            it = Integrator(cloud, SKIN1, alpha_rule=rule, threads=1, packets=extent is not None)
            if extent is not None:
                it._settings.packet_extent = extent
            best = math.inf
            for _ in range(args.repeats):
                cpu0 = time.process_time()
                out = it.exitance_terms(q, nrm[idx], e[idx])
                best = min(best, time.process_time() - cpu0)
            err = rel_rms(it.exitance(cq, nrm[ci], e[ci]), ref)
            print(f"{rule} | {'on' if extent else 'off'} | {extent if extent else '-'} | {idx.size / best:,.0f} | "
                  f"{err:.4f} | {out['nodes'].mean():.0f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="what", required=True)
    sub.add_parser("defaults")
    pp = sub.add_parser("perf")
    pp.add_argument("--sizes", nargs="+", default=["1e5", "1e6", "1e7"])
    pp.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    pp.add_argument("--queries", type=int, default=200000)
    pp.add_argument("--check", type=int, default=200, help="queries checked against brute force")
    pp.add_argument("--random-order", action="store_true", help="also time shading points in random order")
    pp.add_argument("--packets", action="store_true",
                    help="also time each method with packets (Integrator(packets=True)), against the same references")
    pp.add_argument("--alpha-rules", nargs="+", default=["scale", "channel"], choices=["scale", "channel"],
                    help="the disk methods timed, by alpha_rule (each against its own every-node-opened sum)")
    kp = sub.add_parser("packets")
    kp.add_argument("--size", default="1e6")
    kp.add_argument("--queries", type=int, default=20000)
    kp.add_argument("--check", type=int, default=300, help="shading points checked against every node opened")
    kp.add_argument("--extents", nargs="+", type=float, default=[1.0, 2.0, 3.0, 4.0])
    kp.add_argument("--repeats", type=int, default=3)
    kp.add_argument("--alpha-rules", nargs="+", default=["scale"], choices=["scale", "channel"])
    args = ap.parse_args()
    {"defaults": study_defaults, "perf": perf, "packets": packets}[args.what](args)


if __name__ == "__main__":
    main()
