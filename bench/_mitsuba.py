"""The skin1 sphere (bench/_sphere.py) for Mitsuba 3, the peer the benchmarks measure pointsss against.

Mitsuba 3 is an optional benchmark dependency (``pip install -e ".[bench]"``); nothing in the package or
the tests needs it. ``scene_dict`` is plain Python (a dict for ``mitsuba.load_dict`` whose transforms are
4x4 row lists), so it can be checked without Mitsuba; ``load`` turns it into a Mitsuba scene.

The medium is the diffusion's: sigma_s = sigma_s' with an isotropic phase function (g = 0), so that the
volumetric path tracer (``volpathmis`` by default, ``volpath`` on request; unbounded depth) solves the transport the dipole approximates. The
boundary is ``null`` at eta = 1 (index-matched: light sampling reaches the light through it) and a smooth
``dielectric`` otherwise. Pixels use a box filter, as pointsss's do.

Variants: ``llvm_ad_rgb`` (vectorised over the CPU's SIMD lanes and threads) where Dr.Jit finds a
libLLVM it can use (``DRJIT_LIBLLVM_PATH``, else the newest one under the system's library folders; Mitsuba
3.9.1's kernels abort under LLVM 15 (no fminimum) and run under LLVM 19), else ``scalar_rgb``.

``render`` runs passes of a few samples per pixel with their own seeds and times them by this process's
CPU time (every Mitsuba thread, user and system), not wall time. ``reference`` renders a converged image
once and caches it (with its two independent halves, whose difference gives its own noise) under a
folder, keyed by the scene, the sample count, the variant and Mitsuba's version.
"""

from __future__ import annotations

import glob
import hashlib
import json
import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from _sphere import SphereScene

#: Mitsuba's volumetric path tracer with spectral MIS (Miller et al. 2019): the same transport as
#: ``volpath``, but a chromatic medium's free paths are weighted over all three channels instead of the one
#: that sampled them. skin1's red travels much further than its blue, and ``volpath``'s red then carries
#: fireflies: on this sphere ``volpathmis`` reaches the same red noise for 1/2.3 to 1/3.6 of the CPU.
INTEGRATORS = ("volpathmis", "volpath")
#: the variants tried in order when none is asked for
VARIANTS = ("llvm_ad_rgb", "scalar_rgb")
#: samples per pixel of one render call (bounds the LLVM variant's wavefront memory)
PASS_SPP = 16


# --------------------------------------------------------------------------- the scene, as plain data


def look_at(origin, target, up) -> list[list[float]]:
    """Mitsuba's look_at as a 4x4 row list: local +Z toward the target, +Y along ``up``, +X = up x dir."""
    o, t, u = (np.asarray(v, np.float64) for v in (origin, target, up))
    d = t - o
    d /= np.linalg.norm(d)
    left = np.cross(u / np.linalg.norm(u), d)
    left /= np.linalg.norm(left)
    new_up = np.cross(d, left)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = left, new_up, d, o
    return m.tolist()


def _scale(sx: float, sy: float, sz: float) -> np.ndarray:
    return np.diag([sx, sy, sz, 1.0])


def _rgb(v) -> dict[str, Any]:
    return {"type": "rgb", "value": [float(c) for c in v]}


def scene_dict(scene: SphereScene, *, spp: int = PASS_SPP, max_depth: int = -1,
               crop: tuple[int, int, int, int] | None = None, integrator: str = INTEGRATORS[0]) -> dict[str, Any]:
    """The scene as a ``mitsuba.load_dict`` dictionary, transforms as 4x4 row lists (see ``load``).
    ``crop`` = (x, y, width, height) renders only that window of the film."""
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator {integrator!r} is not one of {', '.join(INTEGRATORS)}")
    h = float(scene.half_width_mm)
    to_world = (np.asarray(look_at((0.0, 0.0, scene.camera_distance_mm), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)))
                @ _scale(h, h, 1.0)).tolist()
    film: dict[str, Any] = {"type": "hdrfilm", "width": scene.resolution, "height": scene.resolution,
                            "rfilter": {"type": "box"}, "pixel_format": "rgb", "component_format": "float32"}
    if crop is not None:
        x, y, w, hh = (int(v) for v in crop)
        film.update(crop_offset_x=x, crop_offset_y=y, crop_width=w, crop_height=hh)
    bsdf = {"type": "null"} if scene.eta == 1.0 else {"type": "dielectric", "int_ior": float(scene.eta),
                                                       "ext_ior": 1.0}
    # Mitsuba takes an RGB texture in [0, 1]: sigma_t = scale x rgb
    sigma_t_scale = max(scene.sigma_t_mm)
    sigma_t_rgb = [v / sigma_t_scale for v in scene.sigma_t_mm]
    if scene.light == "distant":
        light = {"type": "directional", "direction": [0.0, 0.0, -1.0], "irradiance": _rgb([scene.intensity] * 3)}
    else:
        light = {"type": "constant", "radiance": _rgb([scene.intensity] * 3)}
    return {
        "type": "scene",
        "integrator": {"type": integrator, "max_depth": int(max_depth)},
        "sensor": {"type": "orthographic", "near_clip": 1.0, "far_clip": 10.0 * scene.camera_distance_mm,
                   "to_world": to_world, "film": film,
                   "sampler": {"type": "independent", "sample_count": int(spp)}},
        "light": light,
        "sphere": {"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": float(scene.radius_mm), "bsdf": bsdf,
                   "interior": {"type": "homogeneous", "scale": sigma_t_scale, "sigma_t": _rgb(sigma_t_rgb),
                                "albedo": _rgb(scene.albedo), "phase": {"type": "isotropic"}}},
    }


# --------------------------------------------------------------------------- Mitsuba itself


def _find_libllvm() -> str | None:
    """A libLLVM for Dr.Jit's LLVM backend when DRJIT_LIBLLVM_PATH is unset: the newest the system has."""
    found = glob.glob("/usr/lib/x86_64-linux-gnu/libLLVM*.so*") + glob.glob("/usr/lib/llvm-*/lib/libLLVM*.so*")
    major = [int(m.group(1)) if (m := re.search(r"(\d+)", os.path.basename(f))) else 0 for f in found]
    return max(zip(major, found))[1] if found else None


def import_mitsuba(variant: str | None = None):
    """Mitsuba with ``variant`` set (None: the first of VARIANTS that loads). A clear error without Mitsuba."""
    try:
        import mitsuba as mi
    except ImportError:
        raise SystemExit("Mitsuba 3 is not installed: pip install -e \".[bench]\" (the optional benchmark "
                         "dependencies)") from None
    if "DRJIT_LIBLLVM_PATH" not in os.environ:
        lib = _find_libllvm()
        if lib:
            os.environ["DRJIT_LIBLLVM_PATH"] = lib
    tried = []
    for v in ([variant] if variant else VARIANTS):
        try:
            mi.set_variant(v)
            if v.startswith("llvm"):
                import drjit as dr

                dr.zeros(mi.Float, 1).numpy()  # the backend loads on first use
            return mi
        except Exception as err:  # noqa: BLE001 - the next variant is tried
            tried.append(f"{v}: {err}")
    raise SystemExit("no Mitsuba variant could be loaded: " + "; ".join(tried))


def _mitsuba_value(mi, value: Any) -> Any:
    if isinstance(value, dict):
        return {k: (mi.ScalarTransform4f(np.asarray(v, np.float64)) if k == "to_world" else _mitsuba_value(mi, v))
                for k, v in value.items()}
    return value


def load(mi, d: dict[str, Any]):
    return mi.load_dict(_mitsuba_value(mi, d))


@dataclass
class Render:
    """A Mitsuba image (H, W, 3) of ``spp`` samples per pixel, its CPU seconds, and the means of its
    even and odd passes (independent halves, for the image's own noise)."""

    image: np.ndarray
    half_a: np.ndarray
    half_b: np.ndarray
    spp: int
    cpu_s: float
    wall_s: float
    variant: str
    version: str
    integrator: str = INTEGRATORS[0]

    @property
    def own_noise(self) -> np.ndarray:
        """(H, W, 3) estimate of the image's own standard error per pixel: |half_a - half_b| / 2."""
        return 0.5 * np.abs(self.half_a - self.half_b)


def quadrant(scene: SphereScene) -> tuple[int, int, int, int]:
    """The top-left quarter of the film as a crop (x, y, width, height). The image is symmetric about the
    view axis and the pixel grid about the centre (an even resolution), so a quarter costs a quarter of
    the frame and its pixels' errors are distributed as the whole frame's."""
    if scene.resolution % 2:
        raise ValueError(f"a quadrant needs an even resolution, not {scene.resolution}")
    half = scene.resolution // 2
    return (0, 0, half, half)


def _embed(img: np.ndarray, scene: SphereScene, crop: tuple[int, int, int, int] | None) -> np.ndarray:
    """A crop's pixels placed in a full-frame image (zeros elsewhere)."""
    if crop is None:
        return img
    full = np.zeros((scene.resolution, scene.resolution, 3))
    x, y, w, h = crop
    full[y:y + h, x:x + w] = img
    return full


def render(mi, scene: SphereScene, spp: int, *, seed: int = 0, pass_spp: int = PASS_SPP,
           crop: tuple[int, int, int, int] | None = None, integrator: str = INTEGRATORS[0],
           progress=None) -> Render:
    """Render ``spp`` samples per pixel in passes of ``pass_spp``, each with its own seed, timed by CPU.
    With ``crop`` only that window renders; the images returned are full-frame, zero outside it."""
    spp = int(spp)
    per = max(1, min(int(pass_spp), spp))
    passes = max(1, math.ceil(spp / per))
    if passes > 1 and passes % 2:
        passes += 1  # halves of equal size
    per = max(1, math.ceil(spp / passes))
    mscene = load(mi, scene_dict(scene, spp=per, crop=crop, integrator=integrator))
    sums = [None, None]
    cpu0, wall0 = time.process_time(), time.perf_counter()
    for k in range(passes):
        img = np.asarray(mi.render(mscene, spp=per, seed=seed * 100003 + k), dtype=np.float64)[..., :3]
        sums[k % 2] = img if sums[k % 2] is None else sums[k % 2] + img
        if progress:
            progress(k + 1, passes)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    if passes == 1:
        a = b = sums[0]
        na = nb = 1
    else:
        a, b = sums
        na = nb = passes // 2
    image = (a + b) / (na + nb) if passes > 1 else a
    return Render(_embed(image, scene, crop), _embed(a / na, scene, crop), _embed(b / nb, scene, crop), per * passes,
                  cpu, wall, mi.variant(), mi.__version__, integrator)


def warm_up(mi, scene: SphereScene, integrator: str = INTEGRATORS[0]) -> float:
    """One tiny render (kernel compilation of the LLVM variant, thread pool start): its CPU seconds."""
    small = SphereScene(**{**scene.__dict__, "resolution": 16})
    cpu0 = time.process_time()
    render(mi, small, 1, integrator=integrator)
    return time.process_time() - cpu0


def cache_key(scene: SphereScene, spp: int, variant: str, version: str, seed: int,
              crop: tuple[int, int, int, int] | None = None, integrator: str = INTEGRATORS[0]) -> str:
    blob = json.dumps({"scene": scene_dict(scene, spp=1, crop=crop, integrator=integrator), "spp": int(spp),
                       "variant": variant,
                       "version": version, "seed": int(seed)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def reference(mi, scene: SphereScene, spp: int, folder: str | os.PathLike[str], *, seed: int = 7,
              crop: tuple[int, int, int, int] | None = None, integrator: str = INTEGRATORS[0],
              progress=None) -> tuple[Render, bool]:
    """The converged image of ``spp`` samples per pixel, from ``folder`` when it was rendered before
    (returns (render, True)), else rendered now and saved there ((render, False))."""
    folder = Path(folder)
    key = cache_key(scene, spp, mi.variant(), mi.__version__, seed, crop, integrator)
    path = folder / f"mitsuba_reference_{key}.npz"
    if path.exists():
        z = np.load(path)
        return Render(z["image"], z["half_a"], z["half_b"], int(z["spp"]), float(z["cpu_s"]), float(z["wall_s"]),
                      str(z["variant"]), str(z["version"]), str(z["integrator"])), True
    r = render(mi, scene, spp, seed=seed, crop=crop, integrator=integrator, progress=progress)
    folder.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, image=r.image, half_a=r.half_a, half_b=r.half_b, spp=r.spp, cpu_s=r.cpu_s,
                        wall_s=r.wall_s, variant=r.variant, version=r.version, integrator=r.integrator)
    os.replace(tmp, path)
    return r, False


def reflection_image(scene: SphereScene, supersample: int = 8) -> np.ndarray:
    """(H, W, 3) what a smooth dielectric sphere reflects of the uniform environment, pixel-averaged with
    the box filter: F_r(eta, cos) L over the pixel's part on the disk plus L over its part off the disk
    (rays that miss the sphere see the environment). Mitsuba's image less this is its subsurface light."""
    from _sphere import fresnel_t, pixel_centres

    x, y = pixel_centres(scene)
    step = scene.pixel_mm
    offs = (np.arange(supersample) + 0.5) / supersample - 0.5
    acc = np.zeros(x.shape)
    for dx in offs:
        for dy in offs:
            px, py = x + dx * step, y + dy * step
            rho2 = (px * px + py * py) / scene.radius_mm**2
            on = rho2 < 1.0
            cos = np.sqrt(np.clip(1.0 - rho2, 0.0, None))
            fr = 1.0 - fresnel_t(scene.eta, cos) if scene.eta != 1.0 else np.zeros(x.shape)
            acc += np.where(on, fr, 1.0)
    refl = scene.intensity * acc / supersample**2
    return np.repeat(refl[..., None], 3, axis=-1)


def subsurface_part(scene: SphereScene, image: np.ndarray) -> np.ndarray:
    """Mitsuba's radiance less what the boundary reflects of a dome (nothing for a distant light, whose
    mirror image a camera ray never hits, nor through a null boundary)."""
    if scene.light != "dome":
        return image
    return image - reflection_image(scene)
