"""Per-channel disk radius: relative RMSE per channel, and CPU, of the plain method
at full density against the disk-corrected method at 1/24 of it.

    python bench/bench_channels.py                      # the defaults, old (one radius) and new (per channel)
    python bench/bench_channels.py scan --scales 1 2 3 4 6 8   # error per channel against alpha / mfp
    python bench/bench_channels.py --no-curvature       # the per-channel rule without the local term's curvature correction

Cases (per medium of Jensen et al. 2001: skin1, skin2, marble, ketchup):

- sphere: radius 20 mm under a distant light along +x, E = max(0, n.x); the
  reference is the exact surface integral of eq. (1) over the sphere, a 1D
  quadrature in the chord r (on a sphere dA = r dr dphi about any of its
  points, and the phi integral of max(0, a + b cos phi) is closed);
- plane: a uniformly lit plane (E = 1), reference E * Int Rd 2 pi r dr.

Clouds are jittered lattices (Fibonacci on the sphere, a grid on the plane);
the full density is 60 000 points on the sphere (spacing 0.29 mm) and on the
plane a spacing of 0.42 x the medium's shortest mfp (the sphere's ratio for
skin1 blue); 1/24 of it has sqrt(24) x the spacing. The error of a channel is
RMS(M - M_ref) / RMS(M_ref) over the shading points (``--metric pixel``: sqrt(mean
e^2) with e = |M - M_ref| / max(M_ref, 1 % of the mean M_ref), the study's
ERROR_DEFINITION), shading points at random on the sphere where n.x > -0.3, and
in the middle of the plane.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from pointsss import Dipole, Integrator, PointCloud
from _machine import machine  # noqa: E402 - bench/ is the script's own folder

#: Jensen et al. 2001, per mm: sigma_s', sigma_a (R, G, B), eta 1.3
MEDIA = {
    "skin1": ((0.74, 0.88, 1.01), (0.032, 0.17, 0.48)),
    "skin2": ((1.09, 1.59, 1.79), (0.013, 0.070, 0.145)),
    "marble": ((2.19, 2.62, 3.00), (0.0021, 0.0041, 0.0071)),
    "ketchup": ((0.18, 0.07, 0.03), (0.061, 0.97, 1.45)),
}
RADIUS = 20.0
FULL_POINTS = 60000
FRACTION = 24
LIGHT = np.array([1.0, 0.0, 0.0])


def medium(name: str) -> Dipole:
    sigma_s_prime, sigma_a = MEDIA[name]
    return Dipole(sigma_a, sigma_s_prime, 1.3)


# -- sphere --------------------------------------------------------------------------------------

def fibonacci_sphere(n: int, radius: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n points of a spherical Fibonacci lattice, randomly rotated and jittered by up to half a spacing."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = math.pi * (1.0 + math.sqrt(5.0)) * i
    s = np.sqrt(1.0 - z * z)
    v = np.column_stack([s * np.cos(phi), s * np.sin(phi), z])
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    v = v @ q.T
    h = math.sqrt(4.0 * math.pi / n)  # spacing on the unit sphere
    t = np.cross(v, rng.normal(size=(n, 3)))
    t /= np.linalg.norm(t, axis=1)[:, None]
    v = v + t * (0.5 * h * np.sqrt(rng.uniform(size=n)))[:, None]
    v /= np.linalg.norm(v, axis=1)[:, None]
    return v * radius, v


def sphere_reference(profile: Dipole, radius: float, cos_theta: np.ndarray) -> np.ndarray:
    """M at points whose normal makes cos_theta with the light, (M,3), exact to ~1e-6.

    M(theta0) = Int_0^2R Rd(r) r G(r) dr, G = Int_0^2pi max(0, a + b cos phi) dphi with
    a = cos theta0 cos psi, b = sin theta0 sin psi, r = 2R sin(psi/2)."""
    grid_c = np.linspace(-1.0, 1.0, 801)
    th0 = np.arccos(grid_c)
    r_max = min(2.0 * radius, float(np.max(profile.radius())) * 1.5)
    # composite Gauss-Legendre on geometric panels (Rd r varies on the scale of zr near 0)
    edges = np.concatenate([[0.0], np.geomspace(1e-4 * r_max, r_max, 400)])
    x, w = np.polynomial.legendre.leggauss(8)
    lo, hi = edges[:-1, None], edges[1:, None]
    r = (0.5 * (hi - lo) * x[None, :] + 0.5 * (hi + lo)).ravel()
    wr = (0.5 * (hi - lo) * w[None, :]).ravel()
    rd = np.asarray(profile.rd(r))  # (n, 3)
    psi = 2.0 * np.arcsin(np.clip(r / (2.0 * radius), 0.0, 1.0))
    a = np.cos(th0)[:, None] * np.cos(psi)[None, :]
    b = np.sin(th0)[:, None] * np.sin(psi)[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(b > 0, -a / np.where(b > 0, b, 1.0), np.where(a > 0, -np.inf, np.inf))
    phi0 = np.arccos(np.clip(ratio, -1.0, 1.0))  # half-width of the lit arc
    g = 2.0 * (a * phi0 + b * np.sin(phi0))
    table = (g * (wr * r)[None, :]) @ rd  # (801, 3)
    return np.stack([np.interp(cos_theta, grid_c, table[:, c]) for c in range(3)], axis=1)


def sphere_case(profile: Dipole, n_points: int, rng: np.random.Generator, queries: int = 1500):
    p, nrm = fibonacci_sphere(n_points, RADIUS, rng)
    e = np.clip(nrm @ LIGHT, 0.0, None)[:, None] * np.ones(3)
    cloud = PointCloud(p, nrm, np.full(n_points, 4 * math.pi * RADIUS**2 / n_points), e)
    v = rng.normal(size=(4 * queries, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    v = v[v @ LIGHT > -0.3][:queries]
    ex = np.clip(v @ LIGHT, 0.0, None)[:, None] * np.ones(3)
    return cloud, v * RADIUS, v, ex, sphere_reference(profile, RADIUS, v @ LIGHT)


# -- plane ---------------------------------------------------------------------------------------

def plane_case(profile: Dipole, spacing: float, rng: np.random.Generator, queries: int = 1500):
    reach = float(np.max(profile.radius()))
    half = reach + 4 * spacing
    n = int(math.ceil(half / spacing))
    g = np.arange(-n, n + 1) * spacing
    x, y = np.meshgrid(g, g)
    p = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    p[:, :2] += rng.uniform(-0.5, 0.5, (len(p), 2)) * spacing
    up = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    cloud = PointCloud(p, up, np.full(len(p), spacing * spacing), np.ones((len(p), 3)))
    w = max(2 * spacing, 0.05 * reach)
    q = np.column_stack([rng.uniform(-w, w, (queries, 2)), np.zeros(queries)])
    ref = np.tile(np.asarray(profile.total_reflectance()), (queries, 1))
    return cloud, q, np.tile([0.0, 0.0, 1.0], (queries, 1)), np.ones((queries, 3)), ref


def plane_spacing(profile: Dipole) -> float:
    return 0.42 * float(np.min(profile.mfp))


# -- measures ------------------------------------------------------------------------------------

METRIC = ["rms"]


def channel_errors(m: np.ndarray, ref: np.ndarray) -> np.ndarray:
    if METRIC[0] == "rms":
        return np.sqrt(np.mean((m - ref) ** 2, axis=0) / np.mean(ref**2, axis=0))
    floor = 0.01 * np.maximum(ref.mean(axis=0), 1e-300)
    e = np.abs(m - ref) / np.maximum(ref, floor)
    return np.sqrt(np.mean(e * e, axis=0))


def run(case, repeat: int = 1, **kw) -> tuple[np.ndarray, float]:
    """Per-channel error and CPU microseconds per shading point (1 thread, best of ``repeat``)."""
    cloud, q, n, ex, ref = case
    it = Integrator(cloud, PROFILE[0], threads=1, **kw)
    best = math.inf
    for _ in range(repeat):
        c0 = time.process_time()
        m = it.exitance(q, n, ex)
        best = min(best, time.process_time() - c0)
    return channel_errors(m, ref), 1e6 * best / len(q)


PROFILE: list[Dipole] = []


def cases(name: str, seed: int):
    prof = medium(name)
    PROFILE[:] = [prof]
    rng = np.random.default_rng(seed)
    h = plane_spacing(prof)
    return prof, {
        "sphere": (sphere_case(prof, FULL_POINTS, rng), sphere_case(prof, FULL_POINTS // FRACTION, rng)),
        "plane": (plane_case(prof, h, rng), plane_case(prof, h * math.sqrt(FRACTION), rng)),
    }


def pct(v) -> str:
    return " / ".join(f"{100 * x:.2f}" for x in v)


def defaults(args) -> None:
    print(f"# machine: {machine()}")
    print(f"# command: python {' '.join(sys.argv)}")
    print("# relative RMS error per channel R / G / B (%) against the exact reference; in brackets CPU microseconds")
    print("# per shading point (1 thread, best of 3). 'one radius': alpha_rule='scale' (the old default);")
    print("# 'per channel': the default; 'evaluator': candidates=3, as pointsss.evaluate runs it with its edge")
    print("# correction on (the default; the correction itself is not run here)"
          + ("; both without the curvature correction (curvature=False)" if not args.curvature else ""))
    print("medium | case | plain full | disk 1/24, one radius | disk 1/24, per channel | disk 1/24, evaluator | "
          "per channel <= plain (R G B)")
    for name in args.media:
        prof, cs = cases(name, args.seed)
        for key, (full, sparse) in cs.items():
            ep, tp = run(full, 3, disk=False)
            eo, to = run(sparse, 3, alpha_rule="scale")
            en, tn = run(sparse, 3, curvature=args.curvature)
            ee, te = run(sparse, 3, candidates=3, curvature=args.curvature)
            ok = " ".join("Y" if a <= b else "N" for a, b in zip(en, ep))
            print(f"{name} | {key} | {pct(ep)} ({tp:.1f}) | {pct(eo)} ({to:.1f}) | {pct(en)} ({tn:.1f}) | "
                  f"{pct(ee)} ({te:.1f}) | {ok}")


def scan(args) -> None:
    print(f"# machine: {machine()}")
    print(f"# command: python {' '.join(sys.argv)}")
    print("# disk at 1/24 with one radius alpha = s x (k-th neighbour distance); relative RMSE per channel (%)")
    for name in args.media:
        prof, cs = cases(name, args.seed)
        print(f"\n## {name}: mfp {pct(prof.mfp / 100)} mm")
        for key, (full, sparse) in cs.items():
            ep, _ = run(full, disk=False)
            print(f"{key} plain full | {pct(ep)}")
            for s in args.scales:
                e, _ = run(sparse, disk_scale=s, alpha_rule="scale")
                print(f"{key} s={s:g} | {pct(e)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", nargs="?", default="defaults", choices=["defaults", "scan"])
    ap.add_argument("--media", nargs="+", default=list(MEDIA))
    ap.add_argument("--scales", nargs="+", type=float, default=[1, 2, 3, 4, 6, 8])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--metric", choices=["rms", "pixel"], default="rms")
    ap.add_argument("--no-curvature", dest="curvature", action="store_false",
                    help="the per-channel columns without the local term's curvature correction")
    args = ap.parse_args()
    METRIC[0] = args.metric
    {"defaults": defaults, "scan": scan}[args.what](args)


if __name__ == "__main__":
    main()
