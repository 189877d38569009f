"""The skin1 sphere that the peer benchmarks render with pointsss and with Mitsuba 3.

One description (``SphereScene``) drives both tools: a sphere of radius 20 mm
at the origin, a homogeneous medium with the skin1 coefficients of Jensen et
al. 2001 (per mm), a boundary of relative index ``eta``, one light and an
orthographic camera on +Z looking down -Z, its square frame spanning
[-half_width, half_width]² mm. Two lights:

- ``distant``: a distant light travelling along -Z (along the view), of
  irradiance ``intensity`` on a surface facing it. The camera then sees the
  lit hemisphere only, and the angle between a visible point's normal and the
  light equals its viewing angle.
- ``dome``: a uniform environment of radiance ``intensity``. A path tracer
  can reach a delta light through a smooth refracting boundary only by
  chance (never), so a boundary with ``eta`` > 1 is lit this way.

The image is symmetric about the view axis, so the two tools' conventions for
which way the image's x runs do not matter.

This module also holds the parts of the benchmarks that are plain numerics
and need neither tool: the exact quadrature of pointsss's model (eq. (1) of
the design) on the exact sphere, the pixel masks, the per-channel relative
errors and the fit of an error-against-CPU curve.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

#: Jensen et al. 2001 skin1, per mm (the same as bench_core.SKIN1)
SKIN1_SIGMA_A_MM = (0.032, 0.17, 0.48)
SKIN1_SIGMA_S_PRIME_MM = (0.74, 0.88, 1.01)
LIGHTS = ("distant", "dome")
CHANNELS = ("R", "G", "B")
#: angles between the normal and the light (degrees) at which the benches quote radiance ratios
QUOTED_ANGLES_DEG = (0.0, 30.0, 60.0, 75.0)
#: the error the peer bench finds each tool's cost at (relative RMSE, worst channel)
TARGET_ERROR = 0.01
#: a fit may run this far past the measured CPU range before its figure is flagged as far extrapolated
EXTRAPOLATION_LIMIT = 4.0


@dataclass(frozen=True)
class SphereScene:
    """The shared scene, in millimetres. ``sigma_s_mm`` is the medium's scattering coefficient for a
    volumetric path tracer: sigma_s' with an isotropic phase function (g = 0), the diffusion's medium."""

    radius_mm: float = 20.0
    sigma_a_mm: tuple[float, float, float] = SKIN1_SIGMA_A_MM
    sigma_s_prime_mm: tuple[float, float, float] = SKIN1_SIGMA_S_PRIME_MM
    eta: float = 1.0
    light: str = "distant"
    intensity: float = 1.0
    resolution: int = 256
    half_width_mm: float = 21.0
    camera_distance_mm: float = 100.0

    def __post_init__(self) -> None:
        if self.light not in LIGHTS:
            raise ValueError(f"light {self.light!r} is not one of {', '.join(LIGHTS)}")
        if not self.eta >= 1.0:
            raise ValueError(f"eta {self.eta:g} must be at least 1 (a medium inside a sphere in air)")
        if not self.half_width_mm > self.radius_mm:
            raise ValueError(f"half width {self.half_width_mm:g} mm must exceed the radius {self.radius_mm:g} mm")
        if self.resolution < 8:
            raise ValueError(f"resolution {self.resolution} must be at least 8 pixels")

    @property
    def sigma_s_mm(self) -> tuple[float, float, float]:
        return tuple(float(v) for v in self.sigma_s_prime_mm)  # type: ignore[return-value]

    @property
    def sigma_t_mm(self) -> tuple[float, float, float]:
        return tuple(float(a + s) for a, s in zip(self.sigma_a_mm, self.sigma_s_mm))  # type: ignore[return-value]

    @property
    def albedo(self) -> tuple[float, float, float]:
        """Single-scattering albedo sigma_s / sigma_t per channel."""
        return tuple(s / t for s, t in zip(self.sigma_s_mm, self.sigma_t_mm))  # type: ignore[return-value]

    @property
    def pixel_mm(self) -> float:
        return 2.0 * self.half_width_mm / self.resolution

    def label(self) -> str:
        return (f"skin1 sphere r = {self.radius_mm:g} mm, eta {self.eta:g}, {self.light} light, "
                f"orthographic {self.resolution}x{self.resolution} over {2 * self.half_width_mm:g} mm")


# --------------------------------------------------------------------------- pixels


def pixel_centres(scene: SphereScene) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) in mm of every pixel centre, (H, W) each; row 0 is the top (+y), column 0 the left (-x)."""
    n, h = scene.resolution, scene.half_width_mm
    c = -h + (np.arange(n) + 0.5) * scene.pixel_mm
    x, y = np.meshgrid(c, -c, indexing="xy")
    return x, y


def inside_mask(scene: SphereScene) -> np.ndarray:
    """(H, W) bool: pixels whose whole square lies on the sphere's disk (no silhouette pixel)."""
    x, y = pixel_centres(scene)
    half = 0.5 * scene.pixel_mm
    far = np.hypot(np.abs(x) + half, np.abs(y) + half)
    return far < scene.radius_mm


def view_cosine(scene: SphereScene) -> np.ndarray:
    """(H, W) cosine between the normal under each pixel centre and the view (= the light) axis; 0 off the disk."""
    x, y = pixel_centres(scene)
    rho2 = (x * x + y * y) / scene.radius_mm**2
    return np.sqrt(np.clip(1.0 - rho2, 0.0, None))


def angle_band(scene: SphereScene, angle_deg: float, width_px: float = 1.0) -> np.ndarray:
    """(H, W) bool: inside pixels whose centre lies within ``width_px`` pixels of the ring where the
    normal makes ``angle_deg`` with the view axis (at 0 degrees: the disk of that radius round the centre)."""
    x, y = pixel_centres(scene)
    rho = np.hypot(x, y)
    ring = scene.radius_mm * math.sin(math.radians(angle_deg))
    band = np.abs(rho - ring) <= width_px * scene.pixel_mm
    return band & inside_mask(scene)


def band_ratio(image: np.ndarray, reference: np.ndarray, band: np.ndarray) -> np.ndarray:
    """(3,) mean of ``image`` over the band divided by the reference's mean there, per channel."""
    return image[band].mean(axis=0) / reference[band].mean(axis=0)


def relative_rmse(image: np.ndarray, reference: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(3,) per channel sqrt(mean(((image - reference) / reference)^2)) over the mask's pixels."""
    ref = reference[mask].astype(np.float64)
    img = image[mask].astype(np.float64)
    return np.sqrt(np.mean(((img - ref) / ref) ** 2, axis=0))


def noise_corrected_rmse(image: np.ndarray, reference: np.ndarray, half_a: np.ndarray, half_b: np.ndarray,
                         mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rmse, reference noise), both (3,) and relative per channel: the RMSE of ``image`` against the
    true mean when ``reference`` = (half_a + half_b) / 2 is itself a Monte-Carlo estimate. The halves
    are independent, so the reference's own variance is mean((half_a - half_b)^2) / 4, and it is taken
    out of the measured mean square (never below 0)."""
    ref = reference[mask].astype(np.float64)
    measured = np.mean(((image[mask] - ref) / ref) ** 2, axis=0)
    own = np.mean(((half_a[mask] - half_b[mask]) / ref) ** 2, axis=0) / 4.0
    return np.sqrt(np.clip(measured - own, 0.0, None)), np.sqrt(own)


# --------------------------------------------------------------------------- cost to an error


@dataclass
class CostAtError:
    """The CPU seconds at which a tool's error curve reaches ``target``."""

    cpu_s: float
    target: float
    how: str  # "interpolated", "extrapolated" or "extrapolated beyond 4x the measured range"
    exponent: float  # of the power-law fit error = c * cpu^exponent over all points
    points: list[tuple[float, float]] = field(default_factory=list)

    def text(self) -> str:
        return f"{self.cpu_s:.4g} CPU-s ({self.how}; fit error ~ CPU^{self.exponent:.2f})"


def cost_at_error(cpu_s: Sequence[float], error: Sequence[float], target: float = TARGET_ERROR,
                  sweep: Sequence[float] | None = None) -> CostAtError:
    """The CPU seconds where the error reaches ``target``, from measured (CPU, error) points.

    The points are taken in the order of ``sweep`` (the swept setting: a density, a sample count; default
    the CPU itself): a fixed start-up cost can make CPU a poor order where the setting's work is small.
    Where two neighbouring points bracket the target (in error), the curve between them is a straight line
    in log-log and the figure is ``interpolated``. Otherwise a power law error = c * CPU^b is fitted to
    every point (least squares in log-log) and solved for the target: ``extrapolated``, and
    ``extrapolated beyond 4x the measured range`` when the answer lies more than 4x outside the measured
    CPU range.
    """
    order = list(cpu_s) if sweep is None else list(sweep)
    pts = [(float(c), float(e)) for _, c, e in sorted(zip(order, cpu_s, error))]
    if len(pts) < 2:
        raise ValueError("need at least two (CPU, error) points")
    if any(not (c > 0 and e > 0 and math.isfinite(c) and math.isfinite(e)) for c, e in pts):
        raise ValueError(f"CPU seconds and errors must be finite and above 0: {pts}")
    lc = np.log([c for c, _ in pts])
    le = np.log([e for _, e in pts])
    slope, intercept = np.polyfit(lc, le, 1)
    lt = math.log(target)
    for (c0, e0), (c1, e1) in zip(pts, pts[1:]):
        if (e0 - target) * (e1 - target) <= 0 and e0 != e1:
            t = (lt - math.log(e0)) / (math.log(e1) - math.log(e0))
            cpu = math.exp(math.log(c0) + t * (math.log(c1) - math.log(c0)))
            return CostAtError(cpu, target, "interpolated", float(slope), pts)
    if not slope < 0:
        raise ValueError(f"the error does not fall with CPU (fitted exponent {slope:.3g}): no cost at {target:g}")
    cpu = math.exp((lt - intercept) / slope)
    lo, hi = min(c for c, _ in pts), max(c for c, _ in pts)
    far = cpu > EXTRAPOLATION_LIMIT * hi or cpu < lo / EXTRAPOLATION_LIMIT
    how = f"extrapolated beyond {EXTRAPOLATION_LIMIT:g}x the measured range" if far else "extrapolated"
    return CostAtError(cpu, target, how, float(slope), pts)


# --------------------------------------------------------------------------- pointsss's model, exactly


def fresnel_t(eta: float, cos: np.ndarray) -> np.ndarray:
    from pointsss.lighting.fresnel import fresnel_transmittance

    c = np.asarray(cos, np.float64)
    return np.asarray(fresnel_transmittance(np.full(c.shape, float(eta)), c), np.float64)


def dome_irradiance(scene: SphereScene, nodes: int = 2000) -> float:
    """E = L int_H F_t(eta, cos) cos d omega of a uniform environment of radiance L (no occlusion on a convex sphere)."""
    mu, w = np.polynomial.legendre.leggauss(nodes)
    mu = 0.5 * (mu + 1.0)
    return float(scene.intensity * 2.0 * math.pi * np.sum(0.5 * w * fresnel_t(scene.eta, mu) * mu))


def irradiance_of_cosine(scene: SphereScene, cos_light: np.ndarray) -> np.ndarray:
    """E at points whose normal makes cosine ``cos_light`` with the direction to the light (after Fresnel)."""
    c = np.asarray(cos_light, np.float64)
    if scene.light == "dome":
        return np.full(c.shape, dome_irradiance(scene))
    lit = np.clip(c, 0.0, None)
    if scene.eta == 1.0:  # F_t = 1
        return scene.intensity * lit
    return scene.intensity * fresnel_t(scene.eta, lit) * lit


def exact_exitance(profile: Any, scene: SphereScene, thetas: np.ndarray, *, psi_nodes: int = 192,
                   gamma_intervals: int = 48, gauss_nodes: int = 8) -> np.ndarray:
    """M(theta) of eq. (1) on the exact sphere, (len(thetas), 3): the integral of Rd(chord) E(x') over the
    sphere for a point at polar angle theta from the light axis.

    Around the point, x' is placed by its geodesic angle gamma and azimuth psi: dA = R^2 sin(gamma) dgamma dpsi,
    chord 2 R sin(gamma / 2). gamma runs to the profile's culling radius on Gauss-Legendre nodes in
    geometrically growing intervals (Rd is steepest near 0), psi on a uniform periodic grid."""
    radius = float(scene.radius_mm)
    reach = float(np.max(profile.radius()))
    g_max = math.pi if reach >= 2 * radius else 2.0 * math.asin(reach / (2.0 * radius))
    edges = np.concatenate([[0.0], np.geomspace(g_max * 1e-6, g_max, gamma_intervals)])
    x, w = np.polynomial.legendre.leggauss(gauss_nodes)
    a, b = edges[:-1, None], edges[1:, None]
    gamma = (0.5 * (b - a) * x + 0.5 * (b + a)).ravel()
    wg = (0.5 * (b - a) * w).ravel()
    chord = 2.0 * radius * np.sin(0.5 * gamma)
    rd = profile.rd(chord)  # (G, 3)
    psi = (np.arange(psi_nodes) + 0.5) * (2.0 * math.pi / psi_nodes)
    th = np.asarray(thetas, np.float64)[:, None, None]
    cos_src = (np.cos(th) * np.cos(gamma)[None, :, None]
               + np.sin(th) * np.sin(gamma)[None, :, None] * np.cos(psi)[None, None, :])
    weight = radius * radius * np.sin(gamma) * wg  # (G,)
    if getattr(profile, "kind", "") == "mc":  # each x' lit by its own incidence factor (pointsss.hfunction)
        from pointsss.hfunction import incidence_factor

        e = irradiance_of_cosine(scene, cos_src)
        if scene.light == "dome":  # every x' sees the whole uniform sky: the cosine-weighted mean factor
            x, w = np.polynomial.legendre.leggauss(256)
            mu0 = 0.5 * (x + 1.0)
            mean = [float((w * mu0 * incidence_factor(float(a), mu0)).sum()) for a in profile.albedo]
            ring3 = np.stack([e.mean(axis=2) * m for m in mean], axis=-1) * (2.0 * math.pi)
        else:
            ring3 = np.stack([(e * incidence_factor(float(a), np.clip(cos_src, 0.0, 1.0))).mean(axis=2)
                              for a in profile.albedo], axis=-1) * (2.0 * math.pi)  # (T, G, 3)
        return np.einsum("tgc,g,gc->tc", ring3, weight, rd)
    ring = irradiance_of_cosine(scene, cos_src).mean(axis=2) * (2.0 * math.pi)  # (T, G)
    return np.einsum("tg,g,gc->tc", ring, weight, rd)


def own_irradiance(profile: Any, scene: SphereScene, cos: np.ndarray, nodes: int = 256) -> np.ndarray:
    """(..., 3) the incidence-weighted irradiance of the mc profile (pointsss.hfunction) at points whose normal
    makes cosine ``cos`` with the light: E f_in(cos) under the distant light, E times the cosine-weighted
    mean of f_in under the uniform dome."""
    from pointsss.hfunction import incidence_factor

    e = irradiance_of_cosine(scene, cos)
    if scene.light != "dome":
        return np.stack([e * incidence_factor(float(a), np.clip(cos, 0.0, 1.0)) for a in profile.albedo], axis=-1)
    x, w = np.polynomial.legendre.leggauss(nodes)
    mu0 = 0.5 * (x + 1.0)
    return np.stack([e * float((w * mu0 * incidence_factor(float(a), mu0)).sum()) for a in profile.albedo],
                    axis=-1)


def own_reflection_factor(albedo: float, scene: SphereScene, cos: np.ndarray, nodes: int = 256) -> np.ndarray:
    """The mc profile's reflection factor kappa (pointsss.hfunction) averaged over a point's own light, weighted by
    its incidence-weighted irradiance, as the evaluation applies it, at points whose normal makes cosine ``cos``
    with the light and the eye (the camera looks along the light): kappa(cos, cos) under the distant light; under
    the uniform dome the cosine-weighted means of exact_incidence_factor over incidence_factor."""
    from pointsss.hfunction import exact_incidence_factor, incidence_factor, reflection_factor

    if scene.light != "dome":
        return np.where(cos > 0, reflection_factor(albedo, cos, cos), 1.0)
    x, w = np.polynomial.legendre.leggauss(nodes)
    mu0, w = 0.5 * (x + 1.0), 0.5 * w
    flat = np.asarray(cos, np.float64).reshape(-1, 1)
    num = (w * mu0 * exact_incidence_factor(albedo, mu0[None, :], flat)).sum(axis=1)
    return (num / (w * mu0 * incidence_factor(albedo, mu0)).sum()).reshape(np.shape(cos))


def exact_image(profile: Any, scene: SphereScene, *, table: int = 181) -> np.ndarray:
    """(H, W, 3) radiance L = F_t(eta, cos_o) / pi * M of pointsss's model at every pixel centre on the disk
    (0 elsewhere); the camera looks along the light, so the view angle is the light angle. The mc profile's
    model has its angular factors: E weighted by incidence, L by exit and by the reflection factor of the
    point's own light (pointsss.hfunction)."""
    thetas = np.linspace(0.0, 0.5 * math.pi, table)
    m = exact_exitance(profile, scene, thetas)
    cos = view_cosine(scene)
    theta = np.arccos(np.clip(cos, 0.0, 1.0))
    img = np.stack([np.interp(theta, thetas, m[:, c]) for c in range(3)], axis=-1)
    x, y = pixel_centres(scene)
    on = np.hypot(x, y) < scene.radius_mm
    radiance = img * (fresnel_t(scene.eta, cos) / math.pi)[..., None]
    if getattr(profile, "kind", "") == "mc":  # the half-space's exit distribution (pointsss.hfunction)
        from pointsss.hfunction import exit_factor

        c = np.clip(cos, 0.0, 1.0)
        # the reflection factor on the share of M that the point's own light accounts for, A(1) E / M
        own = np.asarray(profile.albedo, np.float64) * own_irradiance(profile, scene, c)
        with np.errstate(divide="ignore", invalid="ignore"):
            share = np.where(img > 0, np.clip(own / np.where(img > 0, img, 1.0), 0.0, 1.0), 1.0)
        kappa = np.stack([own_reflection_factor(float(a), scene, c) for a in profile.albedo], axis=-1)
        f_out = np.stack([exit_factor(float(a), c) for a in profile.albedo], axis=-1)
        radiance *= f_out * (1.0 + (kappa - 1.0) * share)
    radiance[~on] = 0.0
    return radiance


# --------------------------------------------------------------------------- the pointsss stage


def write_stage(scene: SphereScene, path: str | os.PathLike[str], profile_kind: str, *, n_lat: int = 96,
                n_lon: int = 192) -> Path:
    """A USD stage of the scene for pointsss (millimetres, metersPerUnit 0.001): a polygonal UV sphere of
    ``n_lat`` x ``n_lon`` faces with a physical-form material of the scene's coefficients, its eta and
    ``pointsss:profile`` = ``profile_kind``, the light, and an orthographic camera whose square aperture
    spans the frame (no UsdRender settings: the resolution is given to the bake and the evaluation)."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # scenes.py, the stage helpers
    from scenes import add_camera, add_distant_light, add_dome_light, add_sphere, add_sss_material, make_stage

    path = Path(path)
    stage = make_stage(path, meters_per_unit=0.001)
    mat = add_sss_material(stage, "/World/Looks/Skin", "physical", sigma_a=scene.sigma_a_mm,
                           sigma_s_prime=scene.sigma_s_prime_mm, eta=scene.eta, profile=profile_kind)
    add_sphere(stage, "/World/Sphere", scene.radius_mm, n_lat=n_lat, n_lon=n_lon, material=mat)
    if scene.light == "distant":
        add_distant_light(stage, "/World/Sun", direction=(0.0, 0.0, -1.0), intensity=scene.intensity)
    else:
        add_dome_light(stage, "/World/Dome", intensity=scene.intensity)
    aperture = 2.0 * scene.half_width_mm * 10.0  # tenths of a scene unit
    add_camera(stage, "/World/Camera", position=(0.0, 0.0, scene.camera_distance_mm), direction=(0.0, 0.0, -1.0),
               horizontal_aperture=aperture, vertical_aperture=aperture, projection="orthographic",
               clipping_range=(1.0, 10.0 * scene.camera_distance_mm))
    stage.GetRootLayer().Save()
    return path


# --------------------------------------------------------------------------- radial references


def radial_profile(image: np.ndarray, scene: SphereScene, mask: np.ndarray | None = None,
                   bin_px: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(radii mm, (B, 3) means): the image averaged over rings of ``bin_px`` pixels by pixel-centre radius,
    over ``mask`` (default: the inside pixels). The scene is symmetric about the view axis, so the ring
    mean is the converged value there with the noise of one pixel divided by the ring's pixel count."""
    mask = inside_mask(scene) if mask is None else mask
    x, y = pixel_centres(scene)
    rho = np.hypot(x, y)[mask]
    width = bin_px * scene.pixel_mm
    idx = np.floor(rho / width).astype(np.int64)
    count = np.bincount(idx)
    keep = count > 0
    radii = np.bincount(idx, weights=rho)[keep] / count[keep]
    means = np.stack([np.bincount(idx, weights=image[mask][:, c])[keep] / count[keep] for c in range(3)], -1)
    return radii, means


def radial_image(radii: np.ndarray, means: np.ndarray, scene: SphereScene) -> np.ndarray:
    """(H, W, 3) the radial profile at every pixel centre (linear between ring means; 0 off the disk)."""
    x, y = pixel_centres(scene)
    rho = np.hypot(x, y)
    img = np.stack([np.interp(rho, radii, means[:, c]) for c in range(3)], -1)
    img[rho >= scene.radius_mm] = 0.0
    return img


def radial_reference(image: np.ndarray, scene: SphereScene, bin_px: float = 1.0) -> np.ndarray:
    """The image's converged form by its symmetry: its ring means, back at every pixel centre."""
    return radial_image(*radial_profile(image, scene, bin_px=bin_px), scene)


# --------------------------------------------------------------------------- running pointsss


def pointsss_command() -> list[str]:
    import shutil
    import sys

    exe = shutil.which("pointsss", path=str(Path(sys.executable).parent)) or shutil.which("pointsss")
    return [exe] if exe else [sys.executable, "-m", "pointsss.cli"]


def run_process(args: list[str], cwd: Path) -> dict[str, float]:
    """One fresh pointsss process: its wall and CPU seconds (every thread, user + system)."""
    import resource
    import subprocess
    import time

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(pointsss_command() + args, cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode:
        raise SystemExit(f"pointsss {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    return {"wall_s": wall, "cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)}


#: the Stats.1 phases that are the integrator call itself
CORE_PHASES = ("knn", "traversal")


def bake_cloud(stage: Path, work: Path, tag: str, scene: SphereScene, bake_args: Sequence[str] = ()) -> dict[str, Any]:
    """``pointsss bake`` as a fresh process: the cloud's path and point count, the process's CPU and wall seconds."""
    import json

    cloud = work / f"cloud_{tag}"
    res = f"{scene.resolution}x{scene.resolution}"
    proc = run_process(["bake", str(stage), "--frame", "1", "--out", str(cloud), "--quiet", "--resolution", res,
                        *bake_args], work)
    rec = json.loads((cloud / "bake.stats.json").read_text())
    return {"cloud": cloud, "points": int(rec["counts"]["samples"]), **proc, "rec": rec}


def evaluate_cloud(stage: Path, cloud: Path, work: Path, tag: str, scene: SphereScene,
                   evaluate_args: Sequence[str] = ()) -> dict[str, Any]:
    """``pointsss evaluate`` (one frame-sized tile) as a fresh process: the image (H, W, 3) and alpha, the
    process's CPU and wall seconds and the core's CPU (k-NN + traversal, from the tile's Stats.1 record)."""
    import json

    from pointsss.stats.images import read_exr_channels

    tile = work / f"tile_{tag}.exr"
    res = f"{scene.resolution}x{scene.resolution}"
    proc = run_process(["evaluate", str(stage), "--frame", "1", "--cloud", str(cloud), "--tile", "0", "--tiles", "1x1",
                        "--out", str(tile), "--resolution", res, *evaluate_args], work)
    rec = json.loads(tile.with_name(tile.name[:-4] + ".stats.json").read_text())
    rgba, _ = read_exr_channels(tile, ("R", "G", "B", "A"))
    core = sum(float(rec["phases"].get(p, {}).get("cpu_s", 0.0)) for p in CORE_PHASES)
    return {"image": np.asarray(rgba[..., :3], np.float64), "alpha": np.asarray(rgba[..., 3], np.float64),
            **proc, "core_cpu_s": core, "rec": rec}


def bake_and_evaluate(stage: Path, work: Path, tag: str, scene: SphereScene, *, bake_args: Sequence[str] = (),
                      evaluate_args: Sequence[str] = ()) -> dict[str, Any]:
    """bake_cloud then evaluate_cloud: the image, both processes' CPU together (``cpu_s``), the core's CPU
    and the cloud's point count."""
    b = bake_cloud(stage, work, tag, scene, bake_args)
    t = evaluate_cloud(stage, b["cloud"], work, tag, scene, evaluate_args)
    return {"image": t["image"], "alpha": t["alpha"], "bake": b, "evaluate": t, "cpu_s": b["cpu_s"] + t["cpu_s"],
            "core_cpu_s": t["core_cpu_s"], "points": b["points"]}


def stage_profile(stage: Path) -> Any:
    """The profile pointsss builds from the stage's sphere material (whatever its kind)."""
    from pointsss.scene import load_scene, open_stage

    meshes = [m for m in load_scene(open_stage(str(stage)), 1.0).meshes if m.is_sss]
    return meshes[0].material.make_profile()


def header(name: str) -> None:
    import shlex
    import sys

    from _machine import machine

    cmd = " ".join(shlex.quote(a) for a in [Path(sys.executable).name, f"bench/{name}", *sys.argv[1:]])
    print(f"# {name}\n# machine: {machine()}; load average at start {os.getloadavg()[0]:.1f}\n# command: {cmd}")
