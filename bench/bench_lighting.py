"""Benchmark: surface samples per second, and points lit per second (shadow rays per second) per light type.

Scene: a UV sphere of radius 1 (about 200 k triangles) resting on a ground
plane, so that shadow rays meet real geometry. Samples cover the sphere at
the spacing that gives N points. Each figure is the mean ± standard
deviation over --repeats runs; the irradiance error is the relative RMS
difference of E against a 1024-sample reference over a subset of the points
(0 for the light types that need no sampling).

    python bench/bench_lighting.py [--points 1000000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import subprocess
import sys
import time

import numpy as np

from pointsss.bake.sampling import sample_surface
from pointsss.lighting import Light, LightRig, RayScene
from pointsss.scene.mesh import MeshInstance
from _machine import machine  # noqa: E402 - bench/ is the script's own folder


def uv_sphere(n_lat: int, n_lon: int) -> MeshInstance:
    th = np.linspace(0, np.pi, n_lat + 1)
    ph = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    T, P = np.meshgrid(th, ph, indexing="ij")
    pts = np.column_stack([(np.sin(T) * np.cos(P)).ravel(), (np.sin(T) * np.sin(P)).ravel(), np.cos(T).ravel()])
    i, j = np.meshgrid(np.arange(n_lat), np.arange(n_lon), indexing="ij")
    a = (i * n_lon + j).ravel()
    b = (i * n_lon + (j + 1) % n_lon).ravel()
    c, d = a + n_lon, b + n_lon
    tris = np.concatenate([np.column_stack([a, c, d]), np.column_stack([a, d, b])]).astype(np.int32)
    pts = pts + [0, 0, 1.0]
    normals = (pts[tris] - [0, 0, 1.0]).astype(np.float32)
    return MeshInstance("/sphere", pts, tris, normals)


def ground() -> MeshInstance:
    p = np.array([[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0.0]])
    return MeshInstance("/ground", p, np.array([[0, 1, 2], [0, 2, 3]], np.int32), np.zeros((2, 3, 3), np.float32))


CPU_TIMES: list[float] = []  # CPU seconds of the last timed() call, per repeat


def timed(fn, repeats: int):
    times, cpu = [], []
    out = None
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    CPU_TIMES[:] = cpu
    return np.array(times), out


def cpu_rate(n: float) -> str:
    mean, sd = rate(n, np.array(CPU_TIMES))
    return f"{mean / 1e6:.2f} ± {sd / 1e6:.2f}"


def rate(n: float, times: np.ndarray) -> tuple[float, float]:
    r = n / times
    return float(r.mean()), float(r.std(ddof=1) if r.size > 1 else 0.0)




def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--samples", type=int, default=16, help="directions per point for sampled lights")
    ap.add_argument("--error-points", type=int, default=2000)
    ap.add_argument("--sampled-points", type=int, default=200_000,
                    help="points lit by the sampled light types (rates are per point, so fewer suffice)")
    args = ap.parse_args()

    sphere = uv_sphere(256, 400)
    area = sphere.triangle_areas().sum()
    spacing = math.sqrt(area / args.points)
    print(f"machine: {machine()}")
    print(f"command: python bench/bench_lighting.py --points {args.points} --repeats {args.repeats} "
          f"--samples {args.samples} --sampled-points {args.sampled_points}")
    print(f"load average at start (1, 5, 15 min): {', '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print(f"threads: {len(os.sched_getaffinity(0))} (all available); rates: wall-clock, and per CPU-second in []")
    print(f"scene: sphere {sphere.triangles.shape[0]} triangles + ground plane; spacing {spacing:.3e}")

    sample_surface([sphere], spacing, seed=1)  # warm-up: page in the arrays once
    t_s, smp = timed(lambda: sample_surface([sphere], spacing, seed=1), args.repeats)
    n = len(smp)
    mean, sd = rate(n, t_s)
    print(f"sampling: {n} points, {mean / 1e6:.2f} ± {sd / 1e6:.2f} M points/s [{cpu_rate(n)} per CPU-s]")

    t_b, scene = timed(lambda: RayScene([sphere, ground()]), max(1, args.repeats // 2))
    print(f"ray scene build: {t_b.mean():.3f} ± {t_b.std():.3f} s")

    tilt = np.eye(4)
    a = math.radians(40.0)
    tilt[1, 1], tilt[1, 2], tilt[2, 1], tilt[2, 2] = math.cos(a), math.sin(a), -math.sin(a), math.cos(a)

    def at(x, y, z):
        m = np.eye(4)
        m[3, :3] = [x, y, z]
        return m

    cases = [
        ("distant angle 0", Light("distant", [1.0] * 3, tilt, angle_deg=0.0), 1),
        ("distant angle 0.53", Light("distant", [1.0] * 3, tilt, angle_deg=0.53), args.samples),
        ("distant angle 5", Light("distant", [1.0] * 3, tilt, angle_deg=5.0), args.samples),
        ("sphere r 0.5", Light("sphere", [1.0] * 3, at(2, 1, 3), radius=0.5), args.samples),
        ("rect 1x1", Light("rect", [1.0] * 3, at(0, 0, 4)), args.samples),
        ("disk r 0.5", Light("disk", [1.0] * 3, at(0, 0, 4)), args.samples),
        ("dome", Light("dome", [1.0] * 3), args.samples),
    ]
    pts, nrm = smp.positions, smp.normals
    rng = np.random.default_rng(0)
    sub = rng.choice(n, size=min(args.error_points, n), replace=False)
    print(f"{'light':<20} {'M points lit/s':>14} {'[per CPU-s]':>14} {'M shadow rays/s':>16} {'E rel. RMS err':>15}")
    figures = {}
    for name, light, spp in cases:
        rig = LightRig([light])
        one_ray = spp == 1 or (light.kind == "distant" and light.angle_deg < rig.narrow_cone_deg)
        k = n if one_ray else min(n, args.sampled_points)
        rig.irradiance(pts[:1000], nrm[:1000], 1.4, scene, samples=spp)  # warm-up
        before = scene.rays_traced
        t, _ = timed(lambda: rig.irradiance(pts[:k], nrm[:k], 1.4, scene, samples=spp), args.repeats)
        rays = (scene.rays_traced - before) / args.repeats  # rays traced per run (facing samples only)
        pm, ps = rate(k, t)
        rm, rs = rate(rays, t)
        per_cpu = cpu_rate(k)
        if spp > 1:
            ref_rig = LightRig([light])
            ref_rig.narrow_cone_deg = 0.0  # the reference samples every cone, however narrow
            ref = ref_rig.irradiance(pts[sub], nrm[sub], 1.4, scene, samples=1024)[:, 0].astype(np.float64)
            est = rig.irradiance(pts[sub], nrm[sub], 1.4, scene, samples=spp)[:, 0].astype(np.float64)
            err = math.sqrt(np.mean((est - ref) ** 2)) / max(float(np.mean(ref)), 1e-30)
        else:
            err = 0.0
        figures[name] = (pm, ps)
        print(f"{name:<20} {pm / 1e6:>7.2f} ± {ps / 1e6:<5.2f} [{per_cpu:>11}] {rm / 1e6:>8.2f} ± {rs / 1e6:<5.2f} "
              f"{err:>14.2e}")

    rig = LightRig([cases[0][1]])
    t_all, _ = timed(lambda: rig.irradiance(*(lambda s: (s.positions, s.normals))(sample_surface([sphere], spacing, 1)),
                                             1.4, scene), args.repeats)
    m_all, s_all = rate(n, t_all)
    print(f"sampled + lit (distant angle 0): {m_all / 1e6:.2f} ± {s_all / 1e6:.2f} M points/s "
          f"[{cpu_rate(n)} per CPU-s]")
    print(f"load average at end (1, 5, 15 min): {', '.join(f'{x:.1f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
