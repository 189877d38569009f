"""The mc profile, the dipole and Burley against our own random walk (pointsss.random_walk).

    python bench/bench_mc_profile.py [--photons 1000000] [--seed 4242]

A medium of single-scattering albedo alpha and mean free path 1 (isotropic, eta 1) is handed to each
profile the way a physical material hands it (pointsss.scene.materials): the dipole takes sigma_a and
sigma_s' = sigma_s, Burley the dipole's total reflectance and the mean free path 1/sigma_t, the mc profile
the medium itself (MonteCarlo.from_coefficients); "burley_tr" is Burley with the dipole's 1/sigma_tr
instead, the length the physical form handed it before. Against a fresh walk (a seed the table was not made with) it prints:

- total: each profile's total diffuse reflectance, which is the exitance of a large plane under uniform
  irradiance E over E, and its error against the walk's;
- shape: the energy-weighted error of Rd, Int |Rd - Rd_walk| 2 pi r dr / A_walk, and the RMS relative error
  of Rd over the bins holding 99 % of the walk's energy; and the first again with each profile scaled to
  the walk's total (its shape alone).

And, from Chandrasekhar's H-function (exact at eta 1), what no radial profile can hold: the total
reflectance's dependence on the incidence angle, A(mu0) / A(1), and the walk's exit-cosine density against
Lambert's 2 mu. (The first is the walk's too, with an oblique beam.)
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np
from scipy import integrate

from pointsss import Burley, Dipole, MonteCarlo
from pointsss import random_walk
from pointsss.scene import SSSMaterial
from _machine import machine  # noqa: E402 - bench/ is the script's own folder

ALPHAS = (0.3, 0.6, 0.8, 0.9, 0.95, 0.99, 0.999)


def profiles_for(alpha: float) -> dict[str, object]:
    sa, ss = 1.0 - alpha, alpha  # sigma_t = 1
    dip = Dipole(sa, ss, 1.0)
    physical = SSSMaterial(source="physical", profile_kind="burley", eta=1.0, sigma_a=sa, sigma_s_prime=ss)
    total = float(dip.total_reflectance()[0])
    return {"dipole": dip, "burley": physical.make_profile(), "burley_tr": Burley(total, float(dip.mfp[0]), eta=1.0),
            "mc": MonteCarlo.from_coefficients(sa, ss, 1.0)}


def shape_errors(prof, w, normalised: bool = False) -> tuple[float, float]:
    r_mid = np.sqrt(w.edges[:-1] * np.maximum(w.edges[1:], 1e-12))
    r_mid[0] = 0.5 * w.edges[1]
    # the profile's mean Rd over each annulus: its local term's difference over the area
    t = prof.local_term(w.edges, weight="none")[:, 0]
    mean = np.diff(t) / w.area
    if normalised:  # the shape alone: the profile scaled to the walk's total
        mean = mean * w.total / float(prof.total_reflectance()[0])
    energy = float(np.sum(np.abs(mean - w.rd) * w.area)) / w.total
    cum = np.cumsum(w.rd * w.area) / w.total
    keep = (cum <= 0.995) & (cum >= 0.005) & (w.single + w.multiple >= 1000)
    rms = float(np.sqrt(np.mean((mean[keep] / w.rd[keep] - 1.0) ** 2)))
    return energy, rms


def h_function(mu: float, albedo: float) -> float:
    def f(x):
        return math.log(1.0 - albedo * (math.atan(x) / x if x > 0 else 1.0)) / (1.0 + mu * mu * x * x)
    val = integrate.quad(f, 0, 1, limit=200)[0] + integrate.quad(f, 1, math.inf, limit=200)[0]
    return math.exp(-mu / math.pi * val)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photons", type=int, default=1_000_000)
    ap.add_argument("--seed", type=int, default=4242)
    args = ap.parse_args(argv)
    print("# command: python bench/bench_mc_profile.py " + " ".join(sys.argv[1:] if argv is None else argv))
    print(f"# machine: {machine()}")
    print("alpha  walk_total  | total: dipole  burley  burley_tr  mc (relative error) | energy-weighted shape "
          "error: dipole burley burley_tr mc | RMS Rd error: dipole burley burley_tr mc | energy-weighted error "
          "of the shape alone (scaled to the walk's total): dipole burley burley_tr mc")
    t0 = time.perf_counter()
    for alpha in ALPHAS:
        w = random_walk.simulate(alpha, args.photons, args.seed, angle_bins=10)
        profs = profiles_for(alpha)
        tot = {k: float(p.total_reflectance()[0]) for k, p in profs.items()}
        shp = {k: shape_errors(p, w) for k, p in profs.items()}
        alone = {k: shape_errors(p, w, normalised=True)[0] for k, p in profs.items()}
        print(f"{alpha:<6} {w.total:.4f}+-{w.total_stderr:.4f} | "
              + "  ".join(f"{tot[k]:.4f} ({tot[k] / w.total - 1:+.1%})" for k in profs) + " | "
              + "  ".join(f"{shp[k][0]:.1%}" for k in profs) + " | "
              + "  ".join(f"{shp[k][1]:.1%}" for k in profs) + " | "
              + "  ".join(f"{alone[k]:.1%}" for k in profs))
    print(f"# walks {time.perf_counter() - t0:.1f} s")
    print("# incidence: A(mu0) / A(1) = (1 - H(mu0) sqrt(1 - alpha)) / (1 - H(1) sqrt(1 - alpha)), exact at eta 1")
    for alpha in (0.8, 0.99):
        a1 = 1 - h_function(1.0, alpha) * math.sqrt(1 - alpha)
        w1 = random_walk.simulate(alpha, args.photons, args.seed)
        row = []
        for deg in (30, 60, 75):
            mu0 = math.cos(math.radians(deg))
            wo = random_walk.simulate(alpha, args.photons, args.seed, incidence_cosine=mu0)
            exact = (1 - h_function(mu0, alpha) * math.sqrt(1 - alpha)) / a1
            row.append(f"{deg} deg {exact:.3f} (walk {wo.total / w1.total:.3f})")
        print(f"alpha {alpha}: " + ", ".join(row))
    print("# exit cosine density (walk, normal incidence) over Lambert's 2 mu, bins of mu over [0, 1]")
    for alpha in (0.8, 0.99):
        w = random_walk.simulate(alpha, args.photons, args.seed, angle_bins=10)
        mu = (np.arange(10) + 0.5) / 10
        print(f"alpha {alpha}: " + " ".join(f"{v:.2f}" for v in w.exit_cosine_pdf / (2 * mu)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
