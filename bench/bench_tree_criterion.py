"""The tree's error criterion: per-channel error, integrator CPU and nodes visited at 1, 4 and 8
samples per mean free path, for the solid-angle criterion and the error-bound one.

    python bench/bench_tree_criterion.py                          # skin1, the defaults against the old one
    python bench/bench_tree_criterion.py --media skin1 skin2 marble ketchup
    python bench/bench_tree_criterion.py scan --errors 0.12 0.25 0.5   # the target's sweep

Cases are bench_channels.py's: a sphere of radius 20 mm under a distant light (exact reference by
quadrature) and a uniformly lit plane (reference E x total reflectance), with the spacing
mfp_min / s for s samples per mfp (mfp_min: the medium's shortest mean free path). "tree" is the
error against the same method with every node opened (max_error=0): the criterion's own part.
Errors are relative RMS per channel R / G / B in %, CPU is seconds of the integrator on one thread
for all shading points (best of 2), nodes the mean visited per shading point.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from bench_channels import MEDIA, RADIUS, channel_errors, medium, plane_case, sphere_case
from _machine import machine  # noqa: E402 - bench/ is the script's own folder

from pointsss import Integrator


def case(kind: str, prof, s: float, rng, queries: int):
    h = float(np.min(prof.mfp)) / s
    if kind == "sphere":
        return sphere_case(prof, int(round(4 * math.pi * RADIUS**2 / h**2)), rng, queries)
    return plane_case(prof, h, rng, queries)


def measure(c, prof, **kw) -> tuple[np.ndarray, float, float, np.ndarray]:
    """exitance-relative errors per channel, CPU seconds, mean nodes, and M itself."""
    cloud, q, n, ex, ref = c
    it = Integrator(cloud, prof, threads=1, **kw)
    best = math.inf
    for _ in range(2):
        c0 = time.process_time()
        t = it.exitance_terms(q, n, ex)
        best = min(best, time.process_time() - c0)
    return channel_errors(t["exitance"], ref), best, float(np.mean(t["nodes"])), t["exitance"]


def pct(v) -> str:
    return " / ".join(f"{100 * x:.2f}" for x in v)


SETTINGS = {
    "solid angle 0.3 (old default)": {"criterion": "solid_angle", "max_solid_angle": 0.3},
    "solid angle 0.03": {"criterion": "solid_angle", "max_solid_angle": 0.03},
    "error (default)": {},
}


def header() -> None:
    print(f"# machine: {machine()}")
    print(f"# command: python {' '.join(sys.argv)}")


def cases(args):
    """Each (medium, case kind, samples per mfp, case, profile, exact M) of args' media and samples: the
    exact M is the same method with every node opened."""
    for name in args.media:
        prof = medium(name)
        for kind in ("sphere", "plane"):
            for s in args.samples:
                c = case(kind, prof, s, np.random.default_rng(args.seed), args.queries)
                exact = Integrator(c[0], prof, threads=1, max_error=0.0).exitance(c[1], c[2], c[3])
                yield name, kind, s, c, prof, exact
                sys.stdout.flush()


def compare(args) -> None:
    header()
    print("medium | case | samples/mfp | criterion | error vs exact % | tree error % | CPU s | nodes")
    for name, kind, s, c, prof, exact in cases(args):
        for label, kw in SETTINGS.items():
            e, cpu, nodes, m = measure(c, prof, **kw)
            tree = channel_errors(m, exact)
            print(f"{name} | {kind} | {s:g} | {label} | {pct(e)} | {pct(tree)} | {cpu:.2f} | {nodes:.0f}")


def scan(args) -> None:
    header()
    print("medium | case | samples/mfp | max_error | error vs exact % | tree error % | tree bias % | CPU s | nodes")
    for name, kind, s, c, prof, exact in cases(args):
        for tol in args.errors:
            e, cpu, nodes, m = measure(c, prof, max_error=tol)
            bias = np.mean(m - exact, axis=0) / np.mean(exact, axis=0)
            print(f"{name} | {kind} | {s:g} | {tol:g} | {pct(e)} | {pct(channel_errors(m, exact))} | "
                  f"{pct(bias)} | {cpu:.2f} | {nodes:.0f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", nargs="?", default="compare", choices=["compare", "scan"])
    ap.add_argument("--media", nargs="+", default=["skin1"], choices=list(MEDIA))
    ap.add_argument("--samples", nargs="+", type=float, default=[1, 4, 8], help="samples per mfp")
    ap.add_argument("--errors", nargs="+", type=float, default=[0.06, 0.12, 0.25, 0.5, 1.0])
    ap.add_argument("--queries", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    {"compare": compare, "scan": scan}[args.what](args)


if __name__ == "__main__":
    main()
