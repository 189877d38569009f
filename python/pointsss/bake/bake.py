"""The bake: a USD shot and a frame in, a lit point cloud store out.

    open stage -> load the scene at the frame's time code -> SSS meshes
    -> sample each (scatter group by group) -> cull what the camera cannot see
    (plus the group's profile radius) -> light (Fresnel-transmitted E, Embree
    shadows against all geometry) -> PointCloud -> cloud store
    -> sidecar layer CLOUD/pointsss.usda -> Stats.1 record CLOUD/bake.stats.json

Density, per scatter group (pointsss.bake.density, docs/defaults.md "Bake
density and refinement"): ``spacing`` (scene units) for every group, or
``samples_per_mfp`` K, giving the group's spacing = (the group's own shortest
mean free path over channels) / K. With neither, K = DEFAULT_SAMPLES_PER_MFP
= 1: one sample per mean free path, half the spacing (2 mfp) at which the
disk-corrected integrator is tested to stay under 2 % error
(docs/performance.md, "Bake"). With a camera, K-based spacings are capped at
CAMERA_CAP_PIXELS of the pixel footprint at the group's nearest distance.
Subdivision meshes are refined as far as their group's spacing (SSS) or
their facet error (occluders) needs, decided on the cages before anything
is refined.

Nothing is written next to the input stage, and nothing into its layers:
variant overrides live in the session layer of this process only.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import InputError, StageError
from ..limits import MAX_CLOUD_POINTS, check_settings
from .density import DEFAULT_SAMPLES_PER_MFP, DensityPlan, group_densities, plan_density

DEFAULT_LIGHT_SAMPLES = 16
# a bake refusing to start beats one that fills the machine: ~4 GB of cloud at ~64 B/point
MAX_SAMPLES = MAX_CLOUD_POINTS
STATS_NAME = "bake.stats.json"

Progress = Callable[[str, float, str], None]


@dataclass
class BakeResult:
    """What a bake produced: the store's path, its manifest and the Stats.1 record."""

    path: Path
    manifest: dict[str, Any]
    stats: dict[str, Any]
    warnings: list[str] = field(default_factory=list)


def _frame_text(frame: float) -> str:
    from ..scene.timecode import frame_label

    return frame_label(frame)


def _check_frame(stage: Any, frame: float) -> list[str]:
    """Warnings for a frame outside the stage's authored time range (values are held, as USD does)."""
    if not stage.HasAuthoredTimeCodeRange():
        return []
    start, end = float(stage.GetStartTimeCode()), float(stage.GetEndTimeCode())
    if start <= frame <= end:
        return []
    return [f"frame {_frame_text(frame)} lies outside the stage's time range {_frame_text(start)}-"
            f"{_frame_text(end)}: time-sampled values are held at the nearest sample, as USD does"]


def _degenerate_sss(stage: Any, scene: Any, time_code: float) -> None:
    """An SSS mesh with no usable triangle left is an error, not a silent skip."""
    from ..scene.materials import MaterialCache

    cache = None
    for s in scene.skipped:
        if not str(s.get("reason", "")).startswith("no triangles left") or s.get("bad_faces"):
            continue
        prim = stage.GetPrimAtPath(s["prim"]) if s["prim"].startswith("/") and "[" not in s["prim"] else None
        if prim is None or not prim:
            continue
        cache = cache or MaterialCache(time_code, float(scene.meters_per_unit))
        material, _ = cache.for_prim(prim)
        if material is not None:
            raise StageError(f"mesh {s['prim']} has a subsurface material but only degenerate triangles "
                             "(zero area or repeated vertices): fix the mesh or unbind its material")


def _bad_geometry(scene: Any, strict: bool) -> list[str]:
    """Warnings for the meshes that lost faces to bad geometry (non-finite
    points, indices outside the points, face counts < 3, negative, absurd or
    running past the indices); with ``strict`` the first is an error."""
    out = []
    for s in scene.skipped:
        if not (s.get("bad_faces") or s.get("unused_face_vertex_indices")):
            continue
        if strict:
            raise StageError(f"mesh {s['prim']} has bad geometry: {s['reason']}: fix the mesh, or bake without "
                             "--strict-geometry to drop those faces")
        out.append(f"{s['prim']}: {s['reason']}")
    return out


def _incidence_albedo(groups: dict[str, dict[str, Any]], sss: list[Any], sample_group: np.ndarray,
                      mesh_index: np.ndarray, triangle: np.ndarray, barycentric: np.ndarray,
                      plan: Any) -> np.ndarray | None:
    """(n,3) per point of an mc group its albedo (a textured material's looked up at the point, over the
    group's spacing), NaN elsewhere and for local channels: LightRig.irradiance's incidence_albedo.
    None without an mc group."""
    from ..profiles import MAX_ALBEDO
    from ..scene.textures import material_values

    mc = {g["id"]: g["profile_obj"] for g in groups.values() if g["profile_obj"].kind == "mc"}
    if not mc:
        return None
    out = np.full((len(sample_group), 3), np.nan)
    sel = np.flatnonzero(np.isin(sample_group, list(mc)))
    if sel.size == 0:
        return out
    width = np.array([plan.spacing(m.group) for m in sss], np.float64)[mesh_index[sel]]
    b = np.asarray(barycentric[sel], np.float64)
    vals = material_values(sss, mesh_index[sel], triangle[sel], b[:, 1], b[:, 2], width)
    albedo = np.minimum(vals["albedo"], MAX_ALBEDO)
    for gid, prof in mc.items():
        in_g = sample_group[sel] == gid
        albedo[np.ix_(in_g, prof.local)] = np.nan
    out[sel] = albedo
    return out


def _cull_margin(profile: Any, materials: list[Any]) -> float:
    """The profile's radius, or for textured materials the largest radius their textures can give."""
    margin = float(profile.max_radius)
    if any(getattr(m, "textures", None) for m in materials):
        from ..profile_table import table_of_profile

        table = table_of_profile(profile)
        longest = max(m.longest_mfp for m in materials)
        albedos = np.repeat(table.albedo_nodes[:, None], 3, axis=1)
        margin = max(margin, float(table.max_radius(albedos, longest).max()))
    return margin


def _no_sss_left(scene: Any, stage_text: str, frame: float) -> None:
    """With no SSS mesh left, say so when meshes with a subsurface material were there but dropped whole."""
    lost = [s for s in scene.skipped if s.get("sss")]
    if not lost:
        return
    listed = "; ".join(f"{s['prim']} ({s['reason']})" for s in lost[:3])
    more = f" (and {len(lost) - 3} more)" if len(lost) > 3 else ""
    raise StageError(f"stage {stage_text!r} at frame {_frame_text(frame)}: every mesh with a subsurface material "
                     f"was dropped for bad geometry: {listed}{more}: fix or re-export those meshes")


def _camera(stage: Any, time_code: float, camera: str | None, resolution: Any) -> Any:
    """The culling camera: the one asked for, else the stage's render settings', else None."""
    from ..errors import InputError as _InputError
    from ..scene.camera import resolve_camera

    if camera is None:
        try:
            return resolve_camera(stage, time_code, None, resolution)
        except _InputError:
            return None
    # a camera given without a resolution still culls: the frustum needs only an aspect ratio,
    # so fall back to the aperture's own aspect when no resolution is known
    try:
        return resolve_camera(stage, time_code, camera, resolution)
    except _InputError:
        from pxr import Sdf, Usd, UsdGeom

        prim = stage.GetPrimAtPath(Sdf.Path(camera)) if Sdf.Path.IsValidPathString(camera) else None
        if prim and prim.IsA(UsdGeom.Camera):
            from pxr import Gf

            from ..scene.camera import check_lens

            gf = UsdGeom.Camera(prim).GetCamera(Usd.TimeCode(time_code))
            check_lens(str(prim.GetPath()), time_code, "orthographic" if gf.projection == Gf.Camera.Orthographic
                       else "perspective", gf)
            w = 1000
            h = max(1, int(round(w * gf.verticalAperture / max(gf.horizontalAperture, 1e-9))))
            return resolve_camera(stage, time_code, camera, (w, h))
        raise


def _cap_camera(stage: Any, time_code: float, camera: str | None, resolution: Any, camera_cap: bool,
                warnings: list[str]) -> Any:
    """Without culling the camera only caps the density: one that cannot be read means no cap, with a warning."""
    from ..errors import PointsssError

    if not camera_cap:
        return None
    try:
        return _camera(stage, time_code, camera, resolution)
    except PointsssError as e:
        warnings.append(f"camera not usable ({e}): the density is not capped by the camera")
        return None


def _spacing(plan: DensityPlan, spacing: float | None, samples_per_mfp: float | None) -> dict[str, Any]:
    """The bake's density settings: the finest group spacing (the cloud's
    ``spacing`` for readers that know one), K, the shot's shortest mfp."""
    mfp_min = min(float(g["mfp_min"]) for g in plan.groups.values())
    froms = sorted({g["from"] for g in plan.groups.values()})
    out = {"spacing": plan.finest, "density_from": "spacing" if spacing is not None else "samples_per_mfp",
           "mfp_min": mfp_min, "spacing_from": froms}
    if spacing is not None:
        out["samples_per_mfp"] = mfp_min / float(spacing)
    else:
        out["samples_per_mfp"] = DEFAULT_SAMPLES_PER_MFP if samples_per_mfp is None else float(samples_per_mfp)
    return out


def _check_budget(sss: list[Any], plan: DensityPlan) -> None:
    """Refuse a bake whose samples would not fit, naming the spacing that would."""
    area = {name: 0.0 for name in plan.groups}
    for m in sss:
        area[m.group] += float(m.triangle_areas().sum())
    expect = sum(a / plan.spacing(name) ** 2 for name, a in area.items())
    if expect > MAX_SAMPLES:
        total = sum(area.values())
        fit = math.sqrt(total / MAX_SAMPLES)
        raise InputError(f"spacing {plan.finest:.4g} scene units over {total:.4g} square units of SSS surface would "
                         f"make ~{expect:.3g} samples (limit {MAX_SAMPLES:.3g}): pass --spacing {fit:.3g} or more, "
                         "fewer --samples-per-mfp, or a camera (render settings or --camera) to cap the density")


def _load_planned(stage: Any, time_code: float, cam: Any, *, purposes: Any, subdiv_level: int | None,
                  spacing: float | None, samples_per_mfp: float | None, camera_cap: bool) -> tuple[Any, DensityPlan]:
    """The scene refined as the density plan says, and the plan (made on the cages)."""
    from ..scene import load_scene

    if subdiv_level is not None:
        scene = load_scene(stage, time_code, purposes=purposes, subdiv_level=subdiv_level, spacing=spacing)
        groups = group_densities(scene.sss_meshes, cam, spacing=spacing, samples_per_mfp=samples_per_mfp,
                                 camera_cap=camera_cap)
        return scene, DensityPlan(groups=groups)
    cages = load_scene(stage, time_code, purposes=purposes, subdiv_level=0, cage_stats=True)
    plan = plan_density(cages, cam, spacing=spacing, samples_per_mfp=samples_per_mfp, camera_cap=camera_cap)
    if not plan.levels:  # nothing to refine: the cages are the scene
        cages.settings = {**cages.settings, "subdiv_level": None, "spacing": spacing}
        return cages, plan
    del cages
    scene = load_scene(stage, time_code, purposes=purposes, spacing=spacing,
                       subdiv_levels={k: int(v) for k, v in sorted(plan.levels.items())})
    missing = {m.group for m in scene.sss_meshes} - set(plan.groups)
    if missing:  # a group only the refined surfaces have (degenerate cage): from its refined meshes
        plan.groups.update(group_densities([m for m in scene.sss_meshes if m.group in missing], cam,
                                           spacing=spacing, samples_per_mfp=samples_per_mfp, camera_cap=camera_cap))
    return scene, plan


def bake(stage_path: str | os.PathLike[str], frame: float, out: str | os.PathLike[str], *,
         spacing: float | None = None, samples_per_mfp: float | None = None, seed: int = 0,
         camera: str | None = None, resolution: Any = None, variants: dict[str, str] | None = None,
         subdiv_level: int | None = None, purposes: Any = None, codec: str = "quantized",
         light_samples: int = DEFAULT_LIGHT_SAMPLES, chunk_size: int = 4096, leaf_size: int = 16,
         cull: bool = True, strict_geometry: bool = False, camera_cap: bool = True, keep_scene: bool = True,
         sampling_method: str | None = None, progress: Progress | None = None) -> BakeResult:
    """Bake frame ``frame`` of the stage ``stage_path`` into the cloud store ``out``.

    ``camera`` (a prim path) and ``resolution`` pick the culling camera; by
    default the stage's UsdRender settings, and no culling without one.
    ``variants`` overrides variant selections (set -> name). ``purposes``
    defaults to ("default", "render"). An SSS mesh left with no usable triangle is an
    error; one that only loses some degenerate triangles is baked with a warning, or is an
    error with ``strict_geometry``. Faces of any mesh dropped for bad geometry (non-finite
    points, indices outside the points, bad vertex counts) are a warning naming the mesh,
    the count and the reason, or an error with ``strict_geometry``; when every SSS mesh
    was dropped whole the error lists them. ``camera_cap=False`` samples every group at its
    material's density even where the camera cannot resolve it. With ``keep_scene`` (the
    default) the meshes read (SSS meshes and occluders, refined and triangulated) are written
    into the store (pointsss.cloud.scene_cache), so that the frame's tiles need not read the
    stage's geometry again. ``sampling_method``: the surface sampler (pointsss.bake.sampling.METHODS;
    default weighted sample elimination over each scatter group). Returns a BakeResult.
    """
    from .. import __version__
    from ..atomic import check_output
    from ..cloud import PointCloud
    from ..cloud.manifest import new_manifest, stage_identity
    from ..cloud.scene_cache import scene_key, write_scene
    from ..cloud.store import CODECS, write_cloud
    from ..lighting import LightRig, RayScene
    from ..outputs import CLOUD, check_cloud_path, stage_files
    from ..scene import DEFAULT_PURPOSES, open_stage
    from ..stats import StatsRecorder
    from ..stats.record import process_startup
    from ..usd_out.sidecar import write_sidecar
    from ..validate import check_output_dir, check_shot
    from ..lighting.terminator import mesh_shadow_origins
    from .sampling import DEFAULT_METHOD, sample_surface

    report: Progress = progress or (lambda phase, fraction, message: None)
    t0 = time.perf_counter()
    from ..scene.timecode import exact_frame

    frame = exact_frame(frame)
    if codec not in CODECS:
        raise InputError(f"unknown cloud codec {codec!r}: expected one of {', '.join(CODECS)}")
    # every number by the limits table, and the output, before the stage is read
    numbers = check_settings({"frame": frame, "spacing": spacing, "samples_per_mfp": samples_per_mfp, "seed": seed,
                              "light_samples": light_samples, "subdiv_level": subdiv_level,
                              "chunk_size": chunk_size, "leaf_size": leaf_size})
    frame, light_samples, seed = float(numbers["frame"]), numbers["light_samples"], numbers["seed"]
    spacing, samples_per_mfp, subdiv_level = numbers["spacing"], numbers["samples_per_mfp"], numbers["subdiv_level"]
    chunk_size, leaf_size = numbers["chunk_size"], numbers["leaf_size"]
    out = check_output_dir(out, "cloud", inside=False)
    stage_text = os.fspath(stage_path)
    # the output rule, before any work: the cloud may replace only an earlier cloud, never the shot
    check_cloud_path(out, stage_text)
    check_output(out, CLOUD)
    purposes = tuple(purposes) if purposes else DEFAULT_PURPOSES
    settings: dict[str, Any] = {"seed": seed, "codec": codec, "light_samples": light_samples,
                                "strict_geometry": bool(strict_geometry), "camera_cap": bool(camera_cap),
                                "variants": dict(variants or {}), "subdiv_level": subdiv_level,
                                "purposes": list(purposes), "chunk_size": int(chunk_size),
                                "leaf_size": int(leaf_size)}
    rec = StatsRecorder("bake", stage_text, frame, settings=settings)
    from ..resources import thread_count

    rec.settings["threads"] = thread_count()  # the samplers', the rays' and the tree build's (not in the manifest)
    startup = process_startup()
    if startup:
        rec.timer.add("startup", *startup)

    report("scene", 0.0, f"opening {stage_text}")
    with rec.phase("scene"):
        stage = open_stage(stage_text, variants=variants)
        # a culling camera or resolution that is wrong fails here, before the scene is read
        check_shot(stage, [frame], camera=camera, resolution=resolution, need_camera=False)
        check_cloud_path(out, stage_text, layers=stage_files(stage))
        identity = stage_identity(stage)  # before the scene is read: a map repainted during the bake makes it stale
        warnings = _check_frame(stage, frame)
        time_code = frame
        # the camera caps the density and the refinement, so it is known before the scene is read
        cam = _camera(stage, time_code, camera, resolution) if cull else _cap_camera(stage, time_code, camera,
                                                                                      resolution, camera_cap, warnings)
        scene, plan = _load_planned(stage, time_code, cam, purposes=purposes, subdiv_level=subdiv_level,
                                    spacing=spacing, samples_per_mfp=samples_per_mfp, camera_cap=camera_cap)
        # the evaluation re-reads the stage with exactly these, so both see the same refined surfaces
        settings["scene"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in scene.settings.items()}
        _degenerate_sss(stage, scene, time_code)
    report("scene", 1.0, f"{len(scene.meshes)} meshes")
    sss_paths = {m.prim_path for m in scene.sss_meshes}
    warnings += _bad_geometry(scene, strict_geometry)
    for s in scene.skipped:
        if s.get("dropped_triangles"):
            if strict_geometry and s["prim"] in sss_paths:
                raise StageError(f"mesh {s['prim']} has {s['dropped_triangles']} degenerate triangles (zero area "
                                 "or repeated vertices): fix the mesh, or bake without --strict-geometry to drop them")
            warnings.append(f"{s['prim']}: {s['reason']}")
    sss = scene.sss_meshes
    if not sss:
        _no_sss_left(scene, stage_text, frame)
        raise StageError(f"stage {stage_text!r} has no mesh with a subsurface material bound at frame "
                         f"{_frame_text(frame)}: nothing to bake (bind a material with subsurface > 0, or check "
                         "visibility, purpose and variants)")

    # scatter groups, in name order: id -> name, prims, material, profile
    names = sorted({m.group for m in sss})
    group_id = {name: i for i, name in enumerate(names)}
    groups: dict[str, dict[str, Any]] = {}
    for m in sss:
        g = groups.setdefault(m.group, {"id": group_id[m.group], "name": m.group, "prims": [], "material": m.material})
        g["prims"].append(m.prim_path)
        if m.material.to_dict() != g["material"].to_dict():
            g.setdefault("materials", sorted({g["material"].material_path}))
            g["materials"] = sorted(set(g["materials"]) | {m.material.material_path})
    for g in groups.values():
        g["profile_obj"] = g["material"].make_profile()
        warnings += g["material"].clamp_warnings()
    warnings += [f"{s['prim']}: {s['reason']}" for s in scene.skipped if s.get("binding")]

    settings.update(_spacing(plan, spacing, samples_per_mfp))
    settings["refinement"] = plan.refinement
    _check_budget(sss, plan)

    # sampling: deterministic for the seed; each group at its own spacing
    report("sampling", 0.0, f"{len(sss)} meshes, spacing {plan.finest:.4g} and up")
    with rec.phase("sampling"):
        smp = sample_surface(sss, [plan.spacing(m.group) for m in sss], seed, groups=[m.group for m in sss],
                             method=sampling_method or DEFAULT_METHOD)
    positions = np.asarray(smp.positions, np.float64)
    normals = np.asarray(smp.normals, np.float32)
    areas = np.asarray(smp.areas, np.float32)
    mesh_index = np.asarray(smp.mesh_index, np.int64)
    triangle, barycentric = np.asarray(smp.triangle, np.int64), np.asarray(smp.barycentric, np.float32)
    sampled = int(len(areas))
    mesh_group = np.array([group_id[m.group] for m in sss], np.int32)
    sample_group = mesh_group[mesh_index] if sampled else np.zeros(0, np.int32)
    rec.count("samples_drawn", sampled)
    settings["sampling"] = sampling_method or DEFAULT_METHOD
    report("sampling", 1.0, f"{sampled} samples")

    # camera culling, with each group's profile radius as the margin
    keep = np.ones(sampled, bool)
    if cull and cam is not None and sampled:
        with rec.phase("culling"):
            for g in groups.values():
                sel = sample_group == g["id"]
                if sel.any():
                    margin = _cull_margin(g["profile_obj"], [m.material for m in sss if m.group == g["name"]])
                    keep[sel] = cam.in_frustum(positions[sel], margin=margin)
        settings["camera"] = cam.path
        culled = np.bincount(mesh_index[~keep], minlength=len(sss))
        for i, n_cut in enumerate(culled):
            if n_cut:
                rec.skipped.append({"prim": sss[i].prim_path,
                                    "reason": f"{int(n_cut)} of {int(np.sum(mesh_index == i))} samples outside the "
                                              f"view of {cam.path} plus the profile radius"})
        rec.count("samples_culled", int((~keep).sum()))
    else:
        settings["camera"] = None
    positions, normals, areas = positions[keep], normals[keep], areas[keep]
    sample_group, mesh_index = sample_group[keep], mesh_index[keep]
    triangle, barycentric = triangle[keep], barycentric[keep]
    n = int(len(areas))
    for s in scene.skipped:
        rec.skipped.append({"prim": str(s["prim"]), "reason": str(s["reason"])})

    # lighting: every mesh occludes
    report("lighting", 0.0, f"{n} points")
    with rec.phase("lighting"):
        rig = LightRig.from_stage(stage, time_code, meters_per_unit=scene.meters_per_unit)
        from ..scene.understood import understood_materials

        rec.understood = {"lights": rig.understood,
                          "materials": understood_materials(stage, time_code, scene.meters_per_unit)}
        for w in getattr(rig, "warnings", []):
            warnings.append(f"{w.get('prim', '')}: {w.get('warning', '')}")
        if len(rig) == 0:
            warnings.append("the stage has no UsdLux light: every point gets zero irradiance")
        eta_of_group = np.array([groups[name]["material"].eta for name in names], np.float64)
        irradiance = np.zeros((n, 3), np.float32)
        if n and len(rig):
            ray_scene = RayScene(scene.meshes)
            # light and shadow links name meshes: each point's mesh, as an index into the ray scene's list
            rig.link_meshes(scene.meshes)
            scene_index = {id(m): i for i, m in enumerate(scene.meshes)}
            receivers = np.array([scene_index[id(m)] for m in sss], np.int64)[mesh_index]
            batch = max(1, 262144 // light_samples)
            # the mc groups' points: each light weighted by its incidence (pointsss.hfunction)
            response = _incidence_albedo(groups, sss, sample_group, mesh_index, triangle, barycentric, plan)
            for lo in range(0, n, batch):
                hi = min(n, lo + batch)
                # shadow rays from the smooth surface the normals describe, not the facet (no terminator band)
                origins = mesh_shadow_origins(sss, mesh_index[lo:hi], triangle[lo:hi], positions[lo:hi],
                                              barycentric[lo:hi])
                irradiance[lo:hi] = rig.irradiance(positions[lo:hi], normals[lo:hi], eta_of_group[sample_group[lo:hi]],
                                                   ray_scene, samples=light_samples, receivers=receivers[lo:hi],
                                                   shadow_origins=origins,
                                                   **({} if response is None else
                                                      {"incidence_albedo": response[lo:hi]}))
                report("lighting", hi / n, f"{hi}/{n} points")
    report("lighting", 1.0, f"{n} points lit")

    with rec.phase("tree_build"):
        # nothing downstream maps points back to the samples: no input order (4 bytes per point)
        cloud = PointCloud(positions, normals, areas, irradiance, sample_group, leaf_size=leaf_size,
                           chunk_size=chunk_size, keep_order=False)
    counts = np.bincount(cloud.groups, minlength=len(names)) if n else np.zeros(len(names), np.int64)
    group_area = np.bincount(cloud.groups, cloud.areas.astype(np.float64), minlength=len(names)) if n else counts * 0.0
    manifest_groups = []
    for name in names:
        g = groups[name]
        entry = {"id": g["id"], "name": name, "prims": sorted(g["prims"]), "count": int(counts[g["id"]]),
                 "area": float(group_area[g["id"]]), "material": g["material"].to_dict(),
                 "profile": g["profile_obj"].to_dict(), "density": plan.groups[name]}
        if "materials" in g:
            entry["materials"] = g["materials"]
        if g["material"].clamped:  # which input, as authored and as used
            entry["clamped"] = [dict(c) for c in g["material"].clamped]
        manifest_groups.append(entry)

    digest = identity["hash"]
    man = new_manifest(stage_path=stage_text, stage_hash=digest,
                       frame=frame, time_code=time_code, meters_per_unit=scene.meters_per_unit,
                       groups=manifest_groups, settings={**settings, "camera": settings.get("camera")},
                       timings={k: v["wall_s"] for k, v in rec.timer.phases.items()},
                       skipped=[{"prim": s["prim"], "reason": s["reason"]} for s in rec.skipped])
    man["stage"]["layers"] = identity["layers"]
    man["stage"]["inputs"] = identity["inputs"]
    man["units"]["up_axis"] = scene.up_axis if scene.up_axis in ("Y", "Z") else "Y"
    man["counts"] = {"samples_drawn": sampled, "samples_culled": sampled - n}
    man["software"] = {"pointsss": __version__, **{k: v for k, v in rec.record()["versions"].items()}}

    report("store_write", 0.0, str(out))
    rec.count("samples", n)
    rec.memory["cloud_bytes"] = int(cloud.nbytes)
    rec.outputs = [str(out), str(out / "pointsss.usda")]
    written: dict[str, Any] = {}
    w0, c0 = time.perf_counter(), time.process_time()
    key = scene_key(stage_hash=digest, frame=frame, time_code=time_code, settings=settings["scene"],
                    variants=settings["variants"])

    def keep(write_array: Any) -> dict[str, Any]:
        # the meshes the frame's tiles shade and trace, so that they need not read the stage again
        with rec.phase("scene_write"):
            return {"scene": write_scene(write_array, scene.meshes, key)}

    def finalize(tmp: Path, manifest: dict[str, Any]) -> None:
        # the sidecar and the stats go in before the store is renamed into place, so that a
        # bake killed at any point leaves all of CLOUD or none of it
        write_sidecar(tmp, manifest)
        scene_write = rec.timer.phases.get("scene_write", {"wall_s": 0.0, "cpu_s": 0.0})
        rec.timer.add("store_write", time.perf_counter() - w0 - scene_write["wall_s"],
                      time.process_time() - c0 - scene_write["cpu_s"])
        rec.disk["bytes_on_disk"] = int(manifest["store"]["bytes_on_disk"])
        rec.disk["chunks_total"] = int(manifest["counts"]["chunks"])
        if "scene" in manifest:
            rec.disk["scene_bytes"] = sum(int(manifest["store"]["arrays"][a]["bytes"])
                                          for a in manifest["scene"]["arrays"])
        rec.settings.update({"manifest_id": manifest["id"], "warnings": warnings,
                             "wall_s_total": time.perf_counter() - t0})
        written["stats"] = rec.write(tmp / STATS_NAME)

    # the store's scene keeps no texture coordinates: the tiles of a textured shot read the stage
    textured = any(getattr(m.material, "textures", None) for m in sss)
    manifest = write_cloud(out, cloud, man, codec=codec, extra=keep if keep_scene and not textured else None,
                           finalize=finalize)
    report("store_write", 1.0, f"{manifest['store']['bytes_on_disk']} bytes")
    stats = written["stats"]
    return BakeResult(path=out, manifest=manifest, stats=stats, warnings=warnings)
