#!/usr/bin/env python3
"""How far is a pointsss profile from the transport it models? Each profile against Mitsuba 3's
converged volumetric path tracing (``volpathmis``, volpath with spectral MIS; see bench/_mitsuba.py) of the
same skin1 sphere (bench/_sphere.py, bench/_mitsuba.py).

    .venv/bin/python bench/bench_profile_truth.py [--profiles dipole burley [KIND ...]] [--eta 1 1.3]
        [--light auto|distant|dome] [--resolution 256] [--mitsuba-spp 1024] [--samples-per-mfp 3]
        [--cache DIR] [--variant llvm_ad_rgb]

Needs the optional benchmark dependencies (``pip install -e ".[bench]"``: Mitsuba 3).

The scene: a sphere of radius 20 mm of skin1 (Jensen et al. 2001, per mm; for Mitsuba sigma_s = sigma_s'
with an isotropic phase function, the diffusion's medium), an orthographic camera looking along the
light. At eta = 1 (a ``null``, index-matched boundary) the light is a distant one (``--light dome``: a
uniform dome); at eta > 1 (a smooth ``dielectric``) it is a uniform dome, because a path tracer never
reaches a delta light through a smooth refracting boundary, and Mitsuba's image is taken less what the
boundary reflects of the dome (computed exactly, pointsss renders no specular). The profile is picked by
naming its kind: the bench authors ``pointsss:profile`` = KIND on the material, so any kind pointsss reads
can be measured.

pointsss renders through its real flow (``pointsss bake`` and ``pointsss evaluate`` processes) at a
cloud dense enough (``--samples-per-mfp``) that its own integration error, printed against the exact
quadrature of its model on the exact sphere, stays far below the model error. Mitsuba's reference is
rendered once and cached (``--cache``); the image is symmetric about the view axis, so its ring means
(1 pixel wide) are its converged values, with their own noise from two independent halves printed.

Printed, per setting and profile: the radiance ratio pointsss / Mitsuba at 0, 30, 60 and 75 degrees
between the normal and the light (ring means), and the RMS relative difference per channel over the
pixels wholly on the sphere (which reach nearer the limb, where the models fall furthest short, as the
resolution grows) and over those within 75 degrees. Every figure compares radiance with radiance: pointsss's includes its
Fresnel transmittance factors, which are 1 at eta = 1.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _mitsuba  # noqa: E402
from _sphere import (CHANNELS, QUOTED_ANGLES_DEG, SphereScene, angle_band, band_ratio, bake_and_evaluate,  # noqa: E402
                     exact_image, header, inside_mask, radial_profile, radial_image, relative_rmse, stage_profile,
                     view_cosine, write_stage)

#: the second RMS column: pixels whose normal is within this of the light (degrees)
RMS_ANGLE_DEG = 75.0
#: ring half-width (pixels) of each quoted angle; at 0 degrees a disk, wider so that it holds enough pixels
BAND_PX = {0.0: 4.0}
DEFAULT_BAND_PX = 1.5


def scene_for(eta: float, resolution: int, light: str = "auto") -> SphereScene:
    """The sphere at ``eta``: lit by ``light``, or by "auto": a distant light at eta 1, a dome above (a path
    tracer never reaches a delta light through a smooth refracting boundary)."""
    if light == "auto":
        light = "distant" if eta == 1.0 else "dome"
    if light == "distant" and eta != 1.0:
        raise SystemExit(f"a distant light needs eta 1 (index-matched): got eta {eta:g}; use --light dome")
    return SphereScene(eta=eta, light=light, resolution=resolution)


def mitsuba_reference(mi, scene: SphereScene, spp: int, cache: Path, integrator: str) -> dict:
    ref, cached = _mitsuba.reference(mi, scene, spp, cache, integrator=integrator)
    img = _mitsuba.subsurface_part(scene, ref.image)
    halves = [_mitsuba.subsurface_part(scene, h) for h in (ref.half_a, ref.half_b)]
    radii, means = radial_profile(img, scene)
    _, ma = radial_profile(halves[0], scene)
    _, mb = radial_profile(halves[1], scene)
    # the ring means' own noise, relative, area-weighted over the disk: |a - b| / 2 per ring
    w = radii / radii.sum()
    noise = np.sqrt(np.sum(w[:, None] * ((0.5 * (ma - mb)) / means) ** 2, axis=0))
    pixel_noise = np.sqrt(np.mean(((0.5 * (ref.half_a - ref.half_b))[inside_mask(scene)]
                                   / ref.image[inside_mask(scene)]) ** 2, axis=0))
    print(f"\nMitsuba {ref.version} {ref.variant} {ref.integrator} reference, {scene.label()}: {ref.spp} spp, "
          f"{ref.cpu_s:.1f} CPU-s ({ref.wall_s:.1f} s wall){' (cached)' if cached else ''}; own noise per pixel "
          f"{' / '.join(f'{100 * v:.2f}' for v in pixel_noise)} %, of its ring means "
          f"{' / '.join(f'{100 * v:.3f}' for v in noise)} % (R / G / B, two independent halves)")
    return {"image": radial_image(radii, means, scene), "raw": img}


def measure(kind: str, scene: SphereScene, truth: np.ndarray, work: Path, args) -> list[str]:
    stage = write_stage(scene, work / f"sphere_{kind}_eta{scene.eta:g}.usda", kind)
    run = bake_and_evaluate(stage, work, f"{kind}_{scene.eta:g}", scene,
                            bake_args=["--samples-per-mfp", str(args.samples_per_mfp)])
    img = run["image"]
    mask = inside_mask(scene)
    # the limb's pixels weigh more as the resolution grows: the RMS also up to a stated angle
    within = mask & (view_cosine(scene) >= math.cos(math.radians(RMS_ANGLE_DEG)))
    exact = exact_image(stage_profile(stage), scene)
    integ = relative_rmse(img, exact, mask)
    rows = []
    for source, image in (("pointsss", img), ("exact quadrature", exact)):
        ratios = [band_ratio(image, truth, angle_band(scene, a, BAND_PX.get(a, DEFAULT_BAND_PX)))
                  for a in QUOTED_ANGLES_DEG]
        rms = relative_rmse(image, truth, mask)
        rms_75 = relative_rmse(image, truth, within)
        cells = [" / ".join(f"{100 * (r[c] - 1):+.1f}" for c in range(3)) for r in ratios]
        rows.append(f"| {kind} | eta {scene.eta:g}, {scene.light} | {source} | " + " | ".join(cells)
                    + " | " + " / ".join(f"{100 * v:.1f}" for v in rms)
                    + " | " + " / ".join(f"{100 * v:.1f}" for v in rms_75) + " |")
    print(f"\n{kind}, eta {scene.eta:g}: pointsss cloud {run['points']} points ({args.samples_per_mfp:g} samples "
          f"per mfp), bake + evaluate {run['cpu_s']:.1f} CPU-s; its integration error against the exact quadrature "
          f"of its model: {' / '.join(f'{100 * v:.2f}' for v in integ)} % (R / G / B relative RMSE)")
    print("\n".join(rows))  # as it goes, so that a run cut short keeps its figures
    return rows


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profiles", nargs="+", default=["dipole", "burley"],
                    help="profile kinds as pointsss:profile names them (default: dipole burley)")
    ap.add_argument("--eta", nargs="+", type=float, default=[1.0, 1.3],
                    help="boundary indices (1: distant light; above 1: a uniform dome)")
    ap.add_argument("--light", choices=("auto", "distant", "dome"), default="auto",
                    help="the light: auto is a distant light at eta 1 and a uniform dome above")
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--mitsuba-spp", type=int, default=1024, help="samples per pixel of Mitsuba's reference")
    ap.add_argument("--samples-per-mfp", type=float, default=3.0, help="pointsss bake density (its default is 1)")
    ap.add_argument("--cache", default=None, help="folder for Mitsuba's references (default: the temp folder)")
    ap.add_argument("--variant", default=None, help="Mitsuba variant (default: llvm_ad_rgb, else scalar_rgb)")
    ap.add_argument("--integrator", choices=_mitsuba.INTEGRATORS, default=_mitsuba.INTEGRATORS[0],
                    help="Mitsuba integrator (default %(default)s: volpath with spectral MIS)")
    ap.add_argument("--out", default=None, help="work folder (default: a temporary one, removed at the end)")
    args = ap.parse_args(argv)
    from pointsss.scene.materials import PROFILE_KINDS

    unknown = [k for k in args.profiles if k not in PROFILE_KINDS]
    if unknown:
        raise SystemExit(f"profile kind(s) {', '.join(unknown)} unknown to pointsss: use {', '.join(PROFILE_KINDS)}")
    header("bench_profile_truth.py")
    mi = _mitsuba.import_mitsuba(args.variant)
    cache = Path(args.cache) if args.cache else Path(tempfile.gettempdir()) / "pointsss-bench-mitsuba"
    work = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_truth_"))
    work.mkdir(parents=True, exist_ok=True)
    angles = " | ".join(f"{a:g} deg" for a in QUOTED_ANGLES_DEG)
    table = [f"| profile | setting | image | {angles} | RMS over the sphere | RMS to {RMS_ANGLE_DEG:g} deg |",
             "|" + "---|" * (5 + len(QUOTED_ANGLES_DEG))]
    try:
        for eta in args.eta:
            scene = scene_for(eta, args.resolution, args.light)
            _mitsuba.warm_up(mi, scene, args.integrator)
            truth = mitsuba_reference(mi, scene, args.mitsuba_spp, cache, args.integrator)["image"]
            for kind in args.profiles:
                table += measure(kind, scene, truth, work, args)
    finally:
        if not args.out:
            import shutil

            shutil.rmtree(work, ignore_errors=True)
    print("\nradiance ratio - 1 against Mitsuba (R / G / B, %), ring means at each angle between normal and light "
          "(= the view angle); RMS relative difference per pixel wholly on the sphere, and over those of them within "
          f"{RMS_ANGLE_DEG:g} degrees (R / G / B, %)")
    print("\n".join(table))
    print(f"\nload average at end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
