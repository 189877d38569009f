"""Cloud store benchmark: bytes per point per codec, write/read MB/s, quantisation error.

A sphere of radius 1 lit from one side by a distant light (shadowed half,
smooth cosine falloff) is baked at the requested point count; its cloud is
then written with every codec/compressor option. For each: bytes per point
on disk (all, tree share), write and full-load throughput in million points
per second (a load includes rebuilding the chunk trees; median of --repeat
runs, with min-max spread), and the
error the codec introduces: irradiance max relative error, position max
error against the sample spacing, normal max angle, and the exitance of a
disk-corrected evaluation at 2000 cloud points against the lossless cloud
(max and median relative), and the bytes per point of the loaded cloud in
memory (tree included: PointCloud.nbytes). Normals are octahedral codes in
memory, so every codec stores the same ones.

    .venv/bin/python bench/bench_store.py [--points 1000000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import math
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _machine import machine  # noqa: E402 - bench/ is the script's own folder

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))




def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    import scenes

    from pointsss import Integrator, profile_from_dict
    from pointsss.bake import bake
    from pointsss.cloud.manifest import new_manifest
    from pointsss.cloud.store import open_cloud, write_cloud

    tmp = Path(tempfile.mkdtemp(prefix="pointsss-bench-store-"))
    try:
        stage = scenes.make_sphere_stage(tmp / "sphere.usda", radius=1.0, n_lat=96, n_lon=192, camera=False)
        spacing = math.sqrt(4 * math.pi / args.points)
        res = bake(stage, 1, tmp / "ref", spacing=spacing, codec="lossless")
        ref = open_cloud(tmp / "ref").load()
        arrays = ref.to_arrays()
        n = ref.n_points
        from pointsss.cloud.pointcloud import SOURCE_ARRAYS

        mem = sum(np.asarray(arrays[k]).nbytes for k in SOURCE_ARRAYS)
        profile = profile_from_dict(res.manifest["groups"][0]["profile"])
        idx = np.linspace(0, n - 1, 2000).astype(np.int64)
        q, nq, eq = ref.positions[idx], ref.normals[idx], ref.irradiance[idx]
        m_ref = Integrator(ref, profile).exitance(q, nq, eq)

        print(f"# bench_store: {n:,} points (sphere, one distant light), spacing {spacing:.4g}, "
              f"{mem / n:.1f} B/point of stored arrays in memory, {ref.nbytes / n:.1f} B/point loaded "
              f"(PointCloud.nbytes, tree included)")
        print(f"# machine: {machine()}")
        print(f"# command: {' '.join([Path(sys.executable).name] + sys.argv)}")
        print("| codec | compressor | B/point | tree B/point | write M pts/s | load M pts/s | E max rel err | "
              "pos max err / spacing | normal max err (deg) | M max rel err | M median rel err |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for codec in ("lossless", "quantized"):
            for comp in ("none", "lz4", "zstd"):
                wt, rt = [], []
                for r in range(args.repeat):
                    out = tmp / f"{codec}-{comp}-{r}"
                    t0 = time.perf_counter()
                    rec = write_cloud(out, arrays, new_manifest(frame=1), codec=codec, compressor=comp)
                    wt.append(time.perf_counter() - t0)
                    t0 = time.perf_counter()
                    back = open_cloud(out).load()
                    rt.append(time.perf_counter() - t0)
                disk = rec["store"]["bytes_on_disk"]
                tree = sum(a["bytes"] for k, a in rec["store"]["arrays"].items() if k.startswith(("node_", "top_")))
                e0, e1 = ref.irradiance, back.irradiance
                nz = e0 > 0
                e_err = float(np.abs(e1[nz] / e0[nz] - 1).max()) if nz.any() else 0.0
                p_err = float(np.abs(back.positions - ref.positions).max()) / spacing
                a64, b64 = back.normals.astype(np.float64), ref.normals.astype(np.float64)
                n_err = float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a64, b64), axis=1),
                                                    np.sum(a64 * b64, axis=1))).max())
                m = Integrator(back, profile).exitance(q, nq, back.irradiance[idx])
                m_rel = np.abs(m - m_ref) / np.maximum(np.abs(m_ref), 1e-12 * np.abs(m_ref).max())
                m_err, m_med = float(np.max(m_rel)), float(np.median(m_rel))
                w_mps = [n / t / 1e6 for t in wt]
                r_mps = [n / t / 1e6 for t in rt]
                print(f"| {codec} | {comp} | {disk / n:.2f} | {tree / n:.2f} | {np.median(w_mps):.2f} "
                      f"({min(w_mps):.2f}-{max(w_mps):.2f}) | {np.median(r_mps):.2f} ({min(r_mps):.2f}-{max(r_mps):.2f}) | "
                      f"{e_err:.2e} | {p_err:.2e} | {n_err:.3f} | {m_err:.2e} | {m_med:.2e} |")
                for r in range(args.repeat):
                    shutil.rmtree(tmp / f"{codec}-{comp}-{r}", ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
