"""Benchmark: a textured DomeLight against the constant dome, and the cost of a shadow link.

Scene: the sphere on a ground plane of bench_lighting.py, lit by one dome.
Figures, each the mean over --repeats runs:

- points lit per second by the constant dome and by a lat-long map (a sky
  with a small, bright sun, --map-width x width/2 texels) at each sample count;
- the error of the textured dome: relative RMS difference of E, over
  unshadowed points of the ground facing up, against a numerical integral of
  the same map (midpoint rule, 16x16 points per texel; the map is piecewise
  constant); and the same for the cosine-only estimator (the dome's previous
  sampling, here with the map looked up) to show what importance sampling buys;
- the map's load time (sampling tables) per million texels;
- with a shadow link that leaves the sphere out: the one-off build of the
  per-light ray scene over the linked meshes, and the per-point cost against
  the unlinked dome.

    python bench/bench_light_textures.py [--points 200000] [--repeats 3] [--map-width 1024]
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

from pointsss.bake.sampling import sample_surface
from pointsss.lighting import Light, LightRig, RayScene, fresnel_transmittance
from pointsss.lighting.envmap import LatLongMap
from bench_lighting import ground, uv_sphere  # noqa: E402 - bench/ is the script's own folder
from _machine import machine  # noqa: E402


def sky(width: int, seed: int = 1) -> np.ndarray:
    h = width // 2
    rng = np.random.default_rng(seed)
    t = (np.arange(h) + 0.5) / h
    rgb = np.repeat((0.3 + 0.7 * np.clip(1 - t, 0, 1))[:, None, None] * [0.5, 0.7, 1.0], width, axis=1)
    rgb = rgb * (1 + 0.2 * rng.random((h, width, 1)))
    rgb[h // 2:] *= 0.15  # ground
    r, c = h // 5, width // 3
    sun = max(1, width // 256)
    rgb[r:r + sun, c:c + sun] = 5e4 / sun**2  # a sun of about 0.35° at width 1024
    return rgb.astype(np.float32)


def brute_force(rgb: np.ndarray, normal: np.ndarray, eta: float, sub: int = 16) -> np.ndarray:
    h, w = rgb.shape[:2]
    out = np.zeros(3)
    for r0 in range(0, h, 8):  # in row bands: bounded memory for big maps
        rows = np.arange(r0 * sub, min(h, r0 + 8) * sub)
        t = (rows + 0.5) / (h * sub)
        s = (np.arange(w * sub) + 0.5) / (w * sub)
        lat, lon = np.meshgrid(math.pi / 2 - math.pi * t, math.pi - 2 * math.pi * s, indexing="ij")
        d = np.stack([np.sin(lon) * np.cos(lat), np.sin(lat), np.cos(lon) * np.cos(lat)], axis=-1)
        sin_edges = np.sin(math.pi / 2 - math.pi * np.arange(rows[0], rows[-1] + 2) / (h * sub))
        d_omega = ((2 * math.pi / (w * sub)) * (sin_edges[:-1] - sin_edges[1:]))[:, None]
        c = d @ normal
        wgt = np.clip(c, 0, None) * fresnel_transmittance(np.full(c.shape, eta), c) * d_omega
        out += np.einsum("ij,ijk->k", wgt, rgb[rows // sub][:, np.arange(w * sub) // sub].astype(np.float64))
    return out


def timed(fn, repeats: int) -> tuple[float, object]:
    best = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best.append(time.perf_counter() - t0)
    return float(np.mean(best)), out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--points", type=int, default=200_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--map-width", type=int, default=1024)
    ap.add_argument("--samples", default="16,64")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    print(f"command: python {' '.join(sys.argv)}")

    sphere, floor = uv_sphere(256, 512), ground()
    scene = RayScene([sphere, floor])
    scene.commit()
    spacing = math.sqrt(4 * math.pi / args.points)
    smp = sample_surface([sphere], [spacing], 1)
    pts, nrm = np.asarray(smp.positions), np.asarray(smp.normals)
    # Z-up scene, Y-up dome: turn the dome so that its pole is the scene's +Z
    turn = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
    m4 = np.eye(4)
    m4[:3, :3] = turn
    rgb = sky(args.map_width)
    t_load, env = timed(lambda: LatLongMap(rgb, turn), args.repeats)
    print(f"map {rgb.shape[1]}x{rgb.shape[0]}: tables built in {t_load * 1e3:.1f} ms "
          f"({t_load / (rgb.shape[0] * rgb.shape[1] / 1e6) * 1e3:.1f} ms per million texels)")
    mean_rgb = float(np.mean(rgb))
    const = LightRig([Light("dome", mean_rgb)])
    textured = LightRig([Light("dome", 1.0, matrix=m4, texture=env)])
    print(f"{len(pts)} points on the sphere (shadowed by itself and the ground)")
    print(f"{'spp':>5} {'constant pts/s':>15} {'textured pts/s':>15} {'cost ratio':>10}")
    for spp in (int(s) for s in args.samples.split(",")):
        t_c, _ = timed(lambda: const.irradiance(pts, nrm, 1.4, scene, samples=spp), args.repeats)
        t_t, _ = timed(lambda: textured.irradiance(pts, nrm, 1.4, scene, samples=spp), args.repeats)
        print(f"{spp:>5} {len(pts) / t_c:>15,.0f} {len(pts) / t_t:>15,.0f} {t_t / t_c:>10.2f}")

    # error against the numerical integral, on unshadowed ground points facing up
    n = 4000
    gp = np.column_stack([np.random.default_rng(3).uniform(20, 40, n), np.random.default_rng(4).uniform(20, 40, n),
                          np.zeros(n)])
    up = np.tile([0.0, 0.0, 1.0], (n, 1))
    ref = brute_force(rgb, up[0] @ turn.T, 1.4)
    print(f"reference E (midpoint rule, 16x16 per texel): {np.round(ref, 4).tolist()}")
    print(f"{'spp':>5} {'MIS map+cosine rel RMS':>23} {'cosine only rel RMS':>20}")
    for spp in (4, 16, 64, 256):
        e = textured.irradiance(gp, up, 1.4, scene, samples=spp).astype(np.float64)
        rel = math.sqrt(float(np.mean(((e - ref) / ref) ** 2)))
        e_cos = cosine_only(env, gp, up, 1.4, spp)
        rel_c = math.sqrt(float(np.mean(((e_cos - ref) / ref) ** 2)))
        print(f"{spp:>5} {rel:>23.4f} {rel_c:>20.4f}")

    # shadow link: the ground casts no shadow for this dome, so the subset scene holds the whole sphere
    linked = LightRig([Light("dome", 1.0, matrix=m4, texture=env, shadow_link=lambda p: p != "/ground")])
    linked.link_meshes([sphere, floor])
    recv = np.zeros(len(pts), np.int64)
    t0 = time.perf_counter()
    linked.irradiance(pts[:1], nrm[:1], 1.4, scene, samples=1, receivers=recv[:1])
    t_build = time.perf_counter() - t0
    t_l, _ = timed(lambda: linked.irradiance(pts, nrm, 1.4, scene, samples=16, receivers=recv), args.repeats)
    t_u, _ = timed(lambda: textured.irradiance(pts, nrm, 1.4, scene, samples=16), args.repeats)
    print(f"shadow link (sphere only, {sphere.triangles.shape[0]:,} triangles): subset ray scene built in "
          f"{t_build * 1e3:.1f} ms (once per distinct subset); "
          f"16 spp {len(pts) / t_l:,.0f} pts/s against {len(pts) / t_u:,.0f} unlinked ({t_l / t_u:.2f}x)")
    return 0


def cosine_only(env: LatLongMap, p: np.ndarray, n: np.ndarray, eta: float, spp: int) -> np.ndarray:
    """The cosine-weighted estimator alone (no map sampling), on the same seeds: the comparison."""
    from pointsss.lighting.lights import _basis
    from pointsss.lighting.qmc import rotated_points

    rig = LightRig([Light("dome", 1.0, texture=env)])
    u = rotated_points(spp, rig._shifts(0, rig.lights[0], p))
    t, s = _basis(n)
    r, phi = np.sqrt(u[..., 0]), 2 * np.pi * u[..., 1]
    cz = np.sqrt(1 - u[..., 0])
    d = (t[:, None] * (r * np.cos(phi))[..., None] + s[:, None] * (r * np.sin(phi))[..., None]
         + n[:, None] * cz[..., None])
    f = fresnel_transmittance(np.full(cz.shape, eta), cz)
    return math.pi * np.einsum("ij,ijk->ik", f, env.radiance(d)) / spp


if __name__ == "__main__":
    sys.exit(main())
