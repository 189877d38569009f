#!/usr/bin/env python3
"""pointsss against a peer renderer, Mitsuba 3, on one scene: CPU seconds to 1 % relative RMSE for each,
and their ratio (which holds from machine to machine better than either figure).

    .venv/bin/python bench/bench_peer.py [--resolution 256] [--densities 0.125 0.25 0.5 1]
        [--spp 256 1024 4096] [--reference-spp 16384] [--cache DIR] [--variant llvm_ad_rgb]

Needs the optional benchmark dependencies (``pip install -e ".[bench]"``: Mitsuba 3).

The scene (bench/_sphere.py): the skin1 sphere of radius 20 mm, eta = 1, a distant light along the
view, an orthographic camera, 256x256. Each tool is scored against its own converged image, so that the
figure is the cost of converging, not the model's error (bench/bench_profile_truth.py measures that):

- pointsss against the exact quadrature of its own model (eq. (1) on the exact sphere, at the pixel
  centres that pointsss's one sample per pixel shades). Its sweep: the bake density (samples per mean
  free path) at the evaluation's defaults, and at a tuned setting (``--tuned``, default disk_scale 4 and
  no edge correction). Its CPU is the whole ``pointsss bake`` and ``pointsss evaluate`` processes (start-up,
  USD, store, rays, integrator, EXR), with the integrator call alone (k-NN + traversal) printed beside.
- Mitsuba (``volpathmis``: volpath with spectral MIS, see bench/_mitsuba.py; unbounded depth, box filter) against its own high-sample image, made converged by
  the scene's symmetry: the ring means (1 pixel wide) of ``--reference-spp`` samples per pixel, whose own
  noise (from two independent halves) is taken out of the measured errors. Its sweep: samples per pixel.
  Mitsuba renders the top-left quarter of the frame and its CPU is multiplied by 4: by the symmetry the
  quarter's pixels are distributed as the frame's (``--check-full`` renders one full frame to show it).
  Its CPU is this process's CPU time during the render calls (every Mitsuba thread), after one warm-up
  render that compiles the LLVM kernels.

Error: the relative RMSE per channel, sqrt(mean(((L - L_ref) / L_ref)^2)), over the pixels wholly on the
sphere; a setting's error is its worst channel's. The CPU at 1 % comes from the error-against-CPU curve in
log-log (bench/_sphere.cost_at_error), its points in the order of the swept setting (a fixed start-up
makes CPU a poor order at pointsss's lowest densities): interpolated between bracketing points, else from a power-law fit
over every point, printed as ``extrapolated`` (and ``beyond 4x the measured range`` when it is).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _mitsuba  # noqa: E402
from _sphere import (TARGET_ERROR, SphereScene, bake_cloud, cost_at_error, evaluate_cloud, exact_image,  # noqa: E402
                     header, inside_mask, noise_corrected_rmse, radial_image, radial_profile, relative_rmse,
                     stage_profile, write_stage)


def fmt3(v) -> str:
    return " / ".join(f"{100 * x:.2f}" for x in v)


def pointsss_sweep(scene: SphereScene, work: Path, args) -> dict[str, list[dict]]:
    stage = write_stage(scene, work / "sphere.usda", "dipole")
    exact = exact_image(stage_profile(stage), scene)
    mask = inside_mask(scene)
    tuned = list(args.tuned.split()) if args.tuned else []
    settings = {"defaults": [], f"tuned ({' '.join(tuned)})": tuned}
    rows: dict[str, list[dict]] = {k: [] for k in settings}
    print("\n## pointsss: error against the exact quadrature of its model (dipole)")
    print("| setting | samples per mfp | cloud points | bake CPU-s | evaluate CPU-s | bake + evaluate CPU-s | "
          "integrator CPU-s | rel. RMSE R / G / B (%) |")
    print("|---|---|---|---|---|---|---|---|")
    for d in args.densities:
        b = bake_cloud(stage, work, f"d{d:g}", scene, ["--samples-per-mfp", str(d)])
        for name, extra in settings.items():
            t = evaluate_cloud(stage, b["cloud"], work, f"d{d:g}_{len(rows[name])}_{name[:5]}", scene, extra)
            err = relative_rmse(t["image"], exact, mask)
            row = {"density": d, "points": b["points"], "cpu_s": b["cpu_s"] + t["cpu_s"], "core_cpu_s": t["core_cpu_s"],
                   "error": err}
            rows[name].append(row)
            print(f"| {name} | {d:g} | {b['points']} | {b['cpu_s']:.2f} | {t['cpu_s']:.2f} | {row['cpu_s']:.2f} | "
                  f"{t['core_cpu_s']:.3f} | {fmt3(err)} |")
        shutil.rmtree(b["cloud"], ignore_errors=True)
    return rows


def mitsuba_sweep(mi, scene: SphereScene, args, cache: Path) -> list[dict]:
    crop = _mitsuba.quadrant(scene)
    quarter = np.zeros((scene.resolution, scene.resolution), bool)
    quarter[crop[1]:crop[1] + crop[3], crop[0]:crop[0] + crop[2]] = True
    mask = inside_mask(scene) & quarter
    warm = _mitsuba.warm_up(mi, scene, args.integrator)
    ref, cached = _mitsuba.reference(mi, scene, args.reference_spp, cache, crop=crop, seed=7,
                                     integrator=args.integrator)
    radii, means = radial_profile(ref.image, scene, mask)
    ref_img = radial_image(radii, means, scene)
    half_a = radial_image(*radial_profile(ref.half_a, scene, mask), scene)
    half_b = radial_image(*radial_profile(ref.half_b, scene, mask), scene)
    own = noise_corrected_rmse(ref_img, ref_img, half_a, half_b, mask)[1]
    print(f"\n## Mitsuba {ref.version} {ref.variant} {ref.integrator}: error against its own converged image")
    print(f"reference: {ref.spp} spp over the top-left quarter, {ref.cpu_s:.1f} CPU-s ({4 * ref.cpu_s:.0f} for the "
          f"frame){' (cached)' if cached else ''}; ring means' own noise per pixel {fmt3(own)} % (R / G / B, "
          f"two independent halves; taken out below); warm-up render {warm:.2f} CPU-s, not counted")
    print("| spp | CPU-s (quarter) | CPU-s (frame, x4) | rel. RMSE R / G / B (%) | measured, before the reference's "
          "noise is taken out (%) |")
    print("|---|---|---|---|---|")
    rows = []
    for k, spp in enumerate(args.spp):
        r = _mitsuba.render(mi, scene, spp, seed=1000 + k, crop=crop, pass_spp=args.pass_spp,
                            integrator=args.integrator)
        err, _ = noise_corrected_rmse(r.image, ref_img, half_a, half_b, mask)
        raw = relative_rmse(r.image, ref_img, mask)
        rows.append({"spp": r.spp, "cpu_s": 4 * r.cpu_s, "error": err})
        print(f"| {r.spp} | {r.cpu_s:.2f} | {4 * r.cpu_s:.2f} | {fmt3(err)} | {fmt3(raw)} |")
    if args.check_full:
        spp = args.spp[0]
        full = _mitsuba.render(mi, scene, spp, seed=999, pass_spp=args.pass_spp, integrator=args.integrator)
        fmask = inside_mask(scene)
        full_ref = radial_image(radii, means, scene)
        err = relative_rmse(full.image, full_ref, fmask)
        print(f"check: the full frame at {full.spp} spp took {full.cpu_s:.2f} CPU-s against {rows[0]['cpu_s']:.2f} "
              f"(quarter x 4); its rel. RMSE {fmt3(err)} % against {fmt3(rows[0]['error'])} % (measured, "
              "reference noise in)")
    return rows


def cost_line(name: str, rows: list[dict], sweep: str, key: str = "cpu_s") -> float | None:
    cpu = [r[key] for r in rows]
    err = [float(np.max(r["error"])) for r in rows]
    try:
        c = cost_at_error(cpu, err, TARGET_ERROR, sweep=[r[sweep] for r in rows])
    except ValueError as e:
        print(f"| {name} | - | {e} |")
        return None
    print(f"| {name} | {c.cpu_s:.4g} | {c.how}; error ~ CPU^{c.exponent:.2f} over {len(rows)} points |")
    return c.cpu_s


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--densities", nargs="+", type=float, default=[0.125, 0.25, 0.5, 1.0],
                    help="pointsss bake densities, samples per mean free path (its default is 1)")
    ap.add_argument("--tuned", default="--disk-scale 4 --edge-samples 0",
                    help="pointsss evaluate options of the tuned setting (default: %(default)s)")
    ap.add_argument("--spp", nargs="+", type=int, default=[256, 1024, 4096], help="Mitsuba samples per pixel")
    ap.add_argument("--reference-spp", type=int, default=16384, help="Mitsuba's reference, samples per pixel")
    ap.add_argument("--pass-spp", type=int, default=32, help="Mitsuba samples per pixel per render call")
    ap.add_argument("--check-full", action="store_true", help="also render one full frame (the first --spp)")
    ap.add_argument("--cache", default=None, help="folder for Mitsuba's reference (default: the temp folder)")
    ap.add_argument("--variant", default=None, help="Mitsuba variant (default: llvm_ad_rgb, else scalar_rgb)")
    ap.add_argument("--integrator", choices=_mitsuba.INTEGRATORS, default=_mitsuba.INTEGRATORS[0],
                    help="Mitsuba integrator (default %(default)s: volpath with spectral MIS)")
    ap.add_argument("--out", default=None, help="work folder (default: a temporary one, removed at the end)")
    args = ap.parse_args(argv)
    header("bench_peer.py")
    scene = SphereScene(resolution=args.resolution)
    print(f"# scene: {scene.label()}; target: {100 * TARGET_ERROR:g} % relative RMSE, worst channel")
    mi = _mitsuba.import_mitsuba(args.variant)
    cache = Path(args.cache) if args.cache else Path(tempfile.gettempdir()) / "pointsss-bench-mitsuba"
    work = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_peer_"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        ours = pointsss_sweep(scene, work, args)
        theirs = mitsuba_sweep(mi, scene, args, cache)
    finally:
        if not args.out:
            shutil.rmtree(work, ignore_errors=True)
    print(f"\n## CPU-s to {100 * TARGET_ERROR:g} % relative RMSE (worst channel)")
    print("| tool, setting | CPU-s | how |")
    print("|---|---|---|")
    peer = cost_line(f"Mitsuba {args.integrator} (spp sweep)", theirs, "spp")
    figures = {}
    for name, rows in ours.items():
        figures[name] = cost_line(f"pointsss {name}, bake + evaluate processes", rows, "density")
        cost_line(f"pointsss {name}, integrator call alone", rows, "density", "core_cpu_s")
    if peer:
        for name, cpu in figures.items():
            if cpu:
                print(f"ratio Mitsuba / pointsss {name} (whole processes): {peer / cpu:,.0f}x")
    print(f"\nload average at end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
