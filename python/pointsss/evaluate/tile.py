"""Evaluate one frame tile: camera rays, E(x), the disk-corrected integrator, an EXR.

A tile reads the top of the cloud's tree and only the chunks whose bounds come
within the profile radius (plus the k-nearest-neighbour reach) of its shading
points, so its memory follows the tile, not the shot.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, NotFoundError, OutputError, StageError, StaleCloudError
from ..integrator import DEFAULT_ALPHA_RULE, MAX_K
from ..scene.timecode import exact_frame, frame_label
from ..limits import EDGE_SAMPLE_BATCH, LIMITS, MAX_TILE_SHADING_POINTS, check_disk_rule, check_settings
from ..stats.record import StatsRecorder, peak_rss_bytes, process_startup
from .edge import (DEFAULT_EDGE_LIGHT_SAMPLES, DEFAULT_EDGE_METHOD, DEFAULT_EDGE_SAMPLES, DEFAULT_EDGE_THRESHOLD,
                   DEFAULT_LINE_REFINE, EDGE_DISK_FACTOR, EDGE_METHODS, LINE_EDGE_REFINE, LINE_EDGE_SAMPLES,
                   LINE_GRID_T, STEP_T, cloud_offset_correction, edge_flags, line_edge_correction,
                   line_rows_correction, line_tables, local_edge_correction, step_edge_correction, step_kinds,
                   step_lights, step_tables, STEP_RAMP)
from .exr import CHANNELS, COMPRESSIONS, DEFAULT_COMPRESSION, write_exr
from .shading import (filter_to_pixels, hit_positions_on_triangles, point_radiance, profile_incidence,
                      shading_normals)

#: Shading points handed to the integrator at once: bounds the per-batch
#: arrays and gives the progress bar its steps.
#: camera rays traced per call (between progress reports)
RAY_BATCH = 1 << 18
BATCH = 1 << 16

#: How far past the k-th neighbour estimate the first chunk selection reaches;
#: a tile whose k-th neighbour lies further out is re-read with a wider margin.
KNN_REACH_FACTOR = 2.0
# Limits on what one tile may ask for, so that a mistyped or hostile argument is
# refused before anything is allocated: camera samples per pixel, neighbours
# per shading point, and shading points (pixels x spp) per tile (pointsss.limits).
MAX_SPP = int(LIMITS["spp"].hi)

Progress = Callable[[str, int, int], None]
#: where a tile's meshes come from: the cloud's scene when it holds the one baked (else the stage), or the stage
SCENE_FROM = ("auto", "stage")


class SceneCache:
    """The last few (scene, light rig, ray scene) a process built, keyed by
    the stage's content hash and time code, so that a long-lived worker (a
    render() pool process, an evaluate service) shading several tiles of one
    frame builds its meshes (from the cloud's scene, or by reading the stage)
    and its Embree scene once. A stage edited on disk hashes differently and
    is read again."""

    def __init__(self, capacity: int = 2) -> None:
        import collections
        import threading

        self.capacity = capacity
        self._lock = threading.Lock()
        self._entries: collections.OrderedDict = collections.OrderedDict()
        self.hits = 0
        self.misses = 0

    def get(self, key: tuple, build: Callable[[], tuple]) -> tuple:
        with self._lock:
            if key in self._entries:
                self._entries.move_to_end(key)
                self.hits += 1
                return self._entries[key]
        value = build()
        with self._lock:
            self.misses += 1
            self._entries[key] = value
            self._entries.move_to_end(key)
            while len(self._entries) > self.capacity:
                self._entries.popitem(last=False)
        return value

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()


SCENE_CACHE = SceneCache()


def stats_path_for(out: str | os.PathLike[str]) -> Path:
    """TILE.exr -> TILE.stats.json."""
    p = Path(out)
    name = p.name[:-4] if p.name.lower().endswith(".exr") else p.name
    return p.with_name(name + ".stats.json")


def check_cloud_matches(manifest: dict[str, Any], stage: Any, frame: float, *, allow_stale: bool = False,
                        cloud_path: str = "", digest: str | None = None,
                        identity: dict[str, Any] | None = None) -> list[str]:
    """Compare a cloud's manifest with the stage and frame being evaluated.

    ``identity``: the stage's pointsss.cloud.manifest.stage_identity, when the caller has it
    (``digest`` alone: its hash). Returns the mismatches (empty when current), naming the layers
    and texture files that changed; raises StaleCloudError on any unless ``allow_stale``.
    """
    from ..cloud.manifest import identity_changes, stage_identity, vanished_inputs

    problems = []
    recorded = manifest.get("stage", {})
    want = recorded.get("hash")
    if identity is None and digest is None:
        identity = stage_identity(stage)
    have = identity["hash"] if identity is not None else digest
    gone = vanished_inputs(recorded, identity) if identity is not None and want != have else []
    if gone and not allow_stale:
        first = gone[0]
        raise NotFoundError(f"{first['kind']} {first['path'] or first['file']} (of {first['prim']}), which cloud "
                            f"{cloud_path} was baked with, is missing now"
                            + (f" (and {len(gone) - 1} more)" if len(gone) > 1 else "")
                            + ": restore it, or fix the path and re-run the bake")
    if want != have:
        changed = identity_changes(recorded, identity) if identity is not None else []
        problems.append(f"it was baked from another version of the stage (stage hash {str(want)[:12]}…, "
                        f"the stage now hashes to {str(have)[:12]}…)"
                        + (": " + ", ".join(changed) if changed else ""))
    if not math.isclose(float(manifest.get("frame", math.nan)), float(frame), rel_tol=0.0, abs_tol=1e-9):
        problems.append(f"it was baked for frame {manifest.get('frame')}, not frame {frame}")
    if problems and not allow_stale:
        raise StaleCloudError(f"cloud {cloud_path} is stale: " + "; ".join(problems)
                              + ": re-run the bake, or pass --allow-stale-cloud to use it anyway")
    return problems


def _group_lookup(manifest: dict[str, Any]) -> tuple[dict[str, int], dict[str, int]]:
    by_name, by_prim = {}, {}
    for g in manifest.get("groups", []):
        by_name[str(g["name"])] = int(g["id"])
        for p in g.get("prims", []):
            by_prim[str(p)] = int(g["id"])
    return by_name, by_prim


def _group_profile(group: dict[str, Any], fallback_material: Any) -> Any:
    """The profile a group was baked with (its manifest record), else the mesh's material."""
    prof = group.get("profile") if group else None
    if prof:
        from ..profiles import profile_from_dict

        return profile_from_dict(prof)
    mat = group.get("material") if group else None
    if mat:
        from ..scene.materials import SSSMaterial

        return SSSMaterial.from_dict(mat).make_profile()
    return fallback_material.make_profile()


def _spacing_hint(manifest: dict[str, Any]) -> float:
    """Typical distance between cloud points (scene units), from the manifest."""
    s = manifest.get("settings", {})
    for key in ("spacing", "spacing_scene_units", "target_spacing"):
        v = s.get(key)
        if isinstance(v, (int, float)) and v > 0:
            return float(v)
    # Fall back to the mean area per point.
    area = sum(float(g.get("area", 0.0)) for g in manifest.get("groups", []))
    n = int(manifest.get("counts", {}).get("points", 0))
    return math.sqrt(area / n) if area > 0 and n > 0 else 0.0


def _group_spacing(group: dict[str, Any], fallback: float) -> float:
    """A group's own sample spacing (its manifest entry's density), else the cloud's."""
    v = (group.get("density") or {}).get("spacing")
    return float(v) if isinstance(v, (int, float)) and v > 0 else fallback


def _integrator_kwargs(disk: bool, k: int | None, disk_scale: float | None, max_solid_angle: float | None,
                       disk_rule: str | None = None, max_error: float | None = None) -> dict:
    """The Integrator's keywords; ``disk_rule`` becomes its ``alpha_rule`` (the integrator's default when None)."""
    kw: dict[str, Any] = {"disk": bool(disk)}
    if disk_rule is not None:
        kw["alpha_rule"] = check_disk_rule(disk_rule, "disk rule")
    if k is not None:
        if not 1 <= int(k) <= MAX_K:
            raise InputError(f"k {k} must be between 1 and {MAX_K}")
        kw["k"] = int(k)
    if disk_scale is not None:
        if not float(disk_scale) > 0:
            raise InputError(f"disk scale {disk_scale} must be positive")
        kw["disk_scale"] = float(disk_scale)
    if max_solid_angle is not None:
        if not float(max_solid_angle) > 0:
            raise InputError(f"max solid angle {max_solid_angle} must be positive")
        kw["max_solid_angle"] = float(max_solid_angle)
    if max_error is not None:  # the "error" tree criterion's target (checked by the limits table)
        kw["max_error"] = float(max_error)
    return kw


def _check_out(out: str | os.PathLike[str]) -> Path:
    p = Path(out)
    if p.is_dir():
        raise OutputError(f"cannot write tile {p}: it is a directory")
    parent = p.parent if str(p.parent) else Path(".")
    probe = parent
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise OutputError(f"cannot write {p}: {probe} is a file, not a directory")
    if not os.access(probe, os.W_OK):
        raise OutputError(f"cannot write {p}: {probe} is not writable")
    return p


def evaluate_tile(stage_path: str | os.PathLike[str], frame: float, cloud_path: str | os.PathLike[str],
                  tile_index: int, tiles: tuple[int, int] = (1, 1), out: str | os.PathLike[str] = "tile.exr", *,
                  spp: int = 1, disk: bool = True, k: int | None = None, disk_scale: float | None = None,
                  max_solid_angle: float | None = None, camera: str | None = None,
                  resolution: str | tuple[int, int] | None = None, allow_stale_cloud: bool = False,
                  light_samples: int | None = None, threads: int = 0, time_metadata: bool = True,
                  time_knn: bool = True, edge_samples: int = DEFAULT_EDGE_SAMPLES,
                  edge_threshold: float = DEFAULT_EDGE_THRESHOLD,
                  edge_light_samples: int = DEFAULT_EDGE_LIGHT_SAMPLES, edge_method: str = DEFAULT_EDGE_METHOD,
                  scene_from: str = "auto", stats_out: str | os.PathLike[str] | None = None,
                  progress: Progress | None = None, half: bool = False,
                  compression: str = DEFAULT_COMPRESSION, disk_rule: str | None = None,
                  max_error: float | None = None) -> dict[str, Any]:
    """Render the SSS radiance of tile ``tile_index`` of ``tiles`` = (columns,
    rows) into the EXR ``out``, with its Stats.1 record beside it
    (``TILE.stats.json``, or ``stats_out``). Returns the record.

    ``time_metadata=False`` leaves the wall time out of the EXR header, so
    that re-running the tile gives the same bytes. ``half`` writes the beauty
    as half float, ``compression`` is an EXR compression (pointsss.evaluate.exr).
    ``disk_rule`` is the integrator's disk radius rule (its ``alpha_rule``:
    "channel", a radius per channel, or "scale", one for every channel; None,
    the integrator's default); the record's ``settings.disk_rule`` names the
    rule used. ``max_error`` is the target of the tree's error criterion
    (Integrator ``max_error``, relative to the exitance; None, its 0.25).
    Given alone, ``max_solid_angle`` selects the solid-angle criterion; given
    with ``max_error``, it is the error criterion's solid-angle guard.

    The core runs the k-NN search and the traversal in one call and times
    each query's k-NN search inside it. With ``time_knn`` (the default) the
    call's wall and CPU time are split between the ``knn`` and ``traversal``
    phases in that proportion; with ``time_knn=False`` ``traversal`` includes
    the k-NN search and there is no ``knn`` phase.

    The meshes come from the cloud when it holds the scene the bake read for
    this stage hash, frame and scene settings (pointsss.cloud.scene_cache),
    else from reading the stage as the bake did; ``scene_from="stage"``
    always reads the stage. The record's ``settings.scene_from`` says which
    ("cloud" or "stage", with ``scene_from_reason`` for the stage); the
    pixels are the same either way.
    """
    from .. import __version__
    from ..cloud.store import open_cloud
    from ..scene import load_scene, open_stage
    from ..scene.camera import parse_tiles, tile_window
    from ..validate import check_shot

    t_start = time.perf_counter()
    frame = exact_frame(frame)
    out = _check_out(out)
    tiles = parse_tiles(tiles)
    # every number by the limits table, before the cloud or the stage is read
    numbers = check_settings({"frame": frame, "tile": tile_index, "spp": spp, "k": k, "disk_scale": disk_scale,
                              "max_solid_angle": max_solid_angle, "max_error": max_error, "light_samples": light_samples,
                              "threads": threads, "edge_samples": edge_samples, "edge_threshold": edge_threshold,
                              "edge_light_samples": edge_light_samples})
    spp, edge_samples, light_samples = numbers["spp"], numbers["edge_samples"], numbers["light_samples"]
    edge_light_samples = numbers["edge_light_samples"]
    ikw = _integrator_kwargs(disk, numbers["k"], numbers["disk_scale"], numbers["max_solid_angle"], disk_rule,
                             numbers["max_error"])
    if edge_method not in EDGE_METHODS:
        raise InputError(f"edge method {edge_method!r} is not one of {', '.join(EDGE_METHODS)}")
    if scene_from not in SCENE_FROM:
        raise InputError(f"scene_from {scene_from!r} is not one of {', '.join(SCENE_FROM)}")
    if compression not in COMPRESSIONS:
        raise InputError(f"compression {compression!r} is not one of {', '.join(COMPRESSIONS)}")
    report = progress or (lambda phase, done, total: None)

    cloud_path = Path(cloud_path)
    if not cloud_path.exists():
        raise NotFoundError(f"cloud {cloud_path} does not exist: bake frame {frame} first (pointsss bake)")
    settings = {"spp": spp, **{k_: v for k_, v in ikw.items() if k_ != "alpha_rule"},
                "disk_rule": ikw.get("alpha_rule", DEFAULT_ALPHA_RULE), "tiles": list(tiles), "tile": int(tile_index), "camera": camera,
                "knn_timed_apart": bool(time_knn),
                "resolution": list(resolution) if isinstance(resolution, (tuple, list)) else resolution,
                "allow_stale_cloud": bool(allow_stale_cloud), "light_samples": light_samples,
                "edge_samples": edge_samples if disk else 0, "edge_threshold": float(edge_threshold),
                "edge_light_samples": edge_light_samples, "edge_method": edge_method,
                **({"half": True} if half else {}),
                **({"compression": compression} if compression != DEFAULT_COMPRESSION else {})}
    rec = StatsRecorder("tile", str(stage_path), float(frame), settings=settings)
    from ..resources import thread_count

    rec.settings["threads"] = thread_count(int(numbers["threads"] or 0))  # the integrator's and the rays' threads
    startup = process_startup()
    if startup:
        rec.timer.add("startup", *startup)

    with rec.phase("store_read"):
        store = open_cloud(cloud_path)
    manifest = store.manifest
    from ..cloud.manifest import stage_identity

    with rec.phase("scene"):
        # read the stage as the bake did: its variant overrides and scene settings (subdivision, purposes)
        baked = manifest.get("settings") or {}
        variants = baked.get("variants") or None
        scene_kw = {k: (tuple(v) if k == "purposes" else v) for k, v in (baked.get("scene") or {}).items()}
        stage = open_stage(str(stage_path), variants=variants)
        identity = stage_identity(stage)
        digest = identity["hash"]
        stale = check_cloud_matches(manifest, stage, frame, allow_stale=allow_stale_cloud,
                                    cloud_path=str(cloud_path), identity=identity)
    time_code = float(manifest.get("time_code", frame)) if not stale else float(frame)

    # the camera, the image and the tiling, before the scene is read
    cam = check_shot(stage, [time_code], camera=camera, resolution=resolution, tiles=tiles,
                     tile_index=int(tile_index), settings={"spp": spp}).camera
    window = tile_window(int(tile_index), tiles, cam.resolution)
    x0, y0, x1, y1 = window
    tw, th = x1 - x0, y1 - y0
    n_pix = tw * th
    if n_pix * spp > MAX_TILE_SHADING_POINTS:
        raise InputError(f"tile {tile_index} of {tiles[0]}x{tiles[1]} is {tw}x{th} pixels at {spp} spp, "
                         f"{n_pix * spp} shading points, more than one tile may take ({MAX_TILE_SHADING_POINTS}): "
                         "use more tiles or fewer samples per pixel")
    rec.tile = {"index": int(tile_index), "tiles": list(tiles), "window": list(window)}
    rec.settings["camera"] = cam.path
    rec.settings["resolution"] = list(cam.resolution)

    from ..cloud.scene_cache import read_scene, scene_key, scene_mismatch
    from ..lighting import LightRig, RayScene

    # the meshes the bake read, from the cloud, when they were read for this stage, frame and settings
    key = scene_key(stage_hash=digest, frame=frame, time_code=time_code, settings=baked.get("scene") or {},
                    variants=variants)
    why_stage = "asked for (scene_from='stage')" if scene_from == "stage" else \
        scene_mismatch(manifest.get("scene"), key)
    source = "stage" if why_stage else "cloud"

    def build() -> tuple:
        with rec.phase("scene"):
            meshes = load_scene(stage, time_code, **scene_kw).meshes if why_stage else read_scene(store)
            rig = LightRig.from_stage(stage, time_code).link_meshes(meshes)
        # Embree's scene and its BVH (built now rather than by the first camera ray)
        with rec.phase("ray_scene"):
            ray_scene = RayScene(meshes)
            ray_scene.commit()
        return meshes, rig, ray_scene

    cache_key = (digest, time_code, repr(sorted(scene_kw.items())), repr(variants), source,
                 manifest["id"] if source == "cloud" else None)
    meshes, rig, ray_scene = SCENE_CACHE.get(cache_key, build)
    meshes = list(meshes)
    rec.settings["scene_from"] = source
    if why_stage:
        rec.settings["scene_from_reason"] = why_stage
    rec.count("scene_meshes", len(meshes))
    rec.count("scene_triangles", int(ray_scene.n_triangles))
    report("camera_rays", 0, 1)
    with rec.phase("camera_rays"):
        origins, dirs, pixel, weights = cam.generate_rays(window, spp)
        tfar = cam.ray_tfar(dirs)
        # in slices, with a progress report after each: a service checks there whether its caller is still there
        parts = []
        for b in range(0, len(dirs), RAY_BATCH):
            sl = slice(b, b + RAY_BATCH)
            parts.append(ray_scene.intersect(origins[sl], dirs[sl], tnear=0.0, tfar=tfar[sl]))
            report("camera_rays", min(b + RAY_BATCH, len(dirs)), len(dirs))
        hit = {key: np.concatenate([p_[key] for p_ in parts]) for key in parts[0]} if parts else \
            ray_scene.intersect(origins, dirs, tnear=0.0, tfar=tfar)
    report("camera_rays", 1, 1)
    n_rays = len(pixel)
    hit_mesh = hit["mesh"]
    is_hit = hit_mesh >= 0
    sss_mesh = np.array([m.is_sss for m in meshes] + [False], dtype=bool)  # index -1 -> False
    is_sss = is_hit & sss_mesh[hit_mesh]
    sidx = np.flatnonzero(is_sss)

    by_name, by_prim = _group_lookup(manifest)
    groups_meta = {int(g["id"]): g for g in manifest.get("groups", [])}
    mesh_group = np.full(len(meshes) + 1, -1, np.int64)
    unbaked = []
    for i, m in enumerate(meshes):
        if not m.is_sss:
            continue
        gid = by_name.get(m.group, by_prim.get(m.prim_path, -1))
        mesh_group[i] = gid
        if gid < 0:
            unbaked.append(m.prim_path)
    for path in unbaked:
        rec.skipped.append({"prim": path, "reason": "SSS mesh with no group in the cloud (not baked): shaded black"})

    # Shading points: hits on SSS meshes whose group the cloud holds.
    sgroup = mesh_group[hit_mesh[sidx]]
    keep = sgroup >= 0
    sidx, sgroup = sidx[keep], sgroup[keep]
    n_sp = len(sidx)
    rec.count("pixels", n_pix)
    rec.count("camera_rays", n_rays)
    rec.count("shading_points", n_sp)

    channels = np.zeros((n_rays, len(CHANNELS) - 1))  # everything but A, per sample
    total_missing = 0
    loaded_chunks = 0
    cloud_nbytes = 0
    if n_sp:
        mi, pr = hit_mesh[sidx], hit["prim"][sidx]
        uu, vv = hit["u"][sidx], hit["v"][sidx]
        with rec.phase("camera_rays"):
            pos = hit_positions_on_triangles(meshes, mi, pr, uu, vv)
            nrm = shading_normals(meshes, mi, pr, uu, vv, hit["ng"][sidx])
        eta_of_mesh = np.array([float(m.material.eta) if m.is_sss else 1.0 for m in meshes])
        eta = eta_of_mesh[mi]

        # Chunks within reach of this tile's shading points, per group.
        spacing = _spacing_hint(manifest)
        knn_k = ikw.get("k", 10)
        profiles: dict[int, Any] = {}
        margins: dict[int, float] = {}
        reaches: dict[int, float] = {}  # groups are baked at densities of their own: each its k-NN reach
        for g in np.unique(sgroup):
            first_mesh = meshes[int(mi[np.argmax(sgroup == g)])]
            profiles[int(g)] = _group_profile(groups_meta.get(int(g), {}), first_mesh.material)
            margins[int(g)] = float(profiles[int(g)].max_radius)
            s_g = _group_spacing(groups_meta.get(int(g), {}), spacing)
            reaches[int(g)] = KNN_REACH_FACTOR * s_g * math.sqrt(max(knn_k, 1) / math.pi) if s_g > 0 else 0.0
        reach = max(reaches.values(), default=0.0)
        # textured materials: each shading point's own albedo, mean free path and weight
        params = _textured_params(meshes, profiles, sgroup, mi, pr, uu, vv, pos, cam, margins, rec)
        # the mc groups' points: light weighted by its incidence, radiance by its exit (pointsss.hfunction)
        response = _incidence_albedo(profiles, sgroup, params)
        ls = light_samples if light_samples is not None else manifest.get("settings", {}).get("light_samples")
        irr_kw = {"samples": int(ls)} if ls else {}
        cos_out = np.abs(np.einsum("ij,ij->i", nrm, -dirs[sidx]))
        E = np.zeros((n_sp, 3))
        # the mc points' light weighted by the exact reflection towards the eye (LightRig.irradiance's exit_cosine)
        E_exact = None if response is None else np.zeros((n_sp, 3))
        with rec.phase("irradiance"):
            for e in np.unique(eta):
                sel = np.flatnonzero(eta == e)
                for b in range(0, len(sel), BATCH):
                    part = sel[b:b + BATCH]
                    if response is not None:
                        irr_kw["incidence_albedo"] = response[part]
                    E[part] = rig.irradiance(pos[part], nrm[part].astype(np.float32), float(e), ray_scene,
                                             receivers=mi[part], **irr_kw)
                    if E_exact is not None:
                        E_exact[part] = rig.irradiance(pos[part], nrm[part].astype(np.float32), float(e), ray_scene,
                                                       receivers=mi[part], exit_cosine=np.clip(cos_out[part], 0, 1),
                                                       **irr_kw)
                    report("irradiance", b + len(part), len(sel))

        result = None
        extra = 0.0
        for _attempt in range(4):
            with rec.phase("store_read"):
                ids = set()
                for g in profiles:
                    p = pos[sgroup == g]
                    ids.update(int(c) for c in store.select_chunks(p.min(axis=0), p.max(axis=0),
                                                                   max(margins[g], reaches[g] + extra)))
                ids = np.array(sorted(ids), dtype=np.int64)
                cloud = store.load(ids)
            loaded_chunks = len(ids)
            cloud_nbytes = max(cloud_nbytes, int(getattr(cloud, "nbytes", 0)))
            result = _integrate(cloud, profiles, ikw, pos, nrm, E, sgroup, threads, rec, report, time_knn,
                                edge_corrected=edge_samples > 0, params=params)
            # k-NN correctness: the k-th neighbour must lie inside the loaded reach.
            if not ikw["disk"] or loaded_chunks == store.n_chunks:
                break
            dk = result["scale"]
            need = max((float(dk[sgroup == g].max(initial=0.0)) - max(margins[g], reaches[g] + extra))
                       for g in profiles)
            if need <= 0:
                break
            extra = max(2.0 * (reach + extra), reach + extra + 2.0 * need)
            del cloud
        if ikw["disk"] and edge_samples > 0:
            rays0 = ray_scene.rays_traced
            with rec.phase("edge_correction"):
                def widen(sel: np.ndarray) -> None:
                    _widen_disks(result, cloud, profiles, ikw, pos, nrm, E, sgroup, sel, threads, params)

                corrected = _correct_edges(result, profiles, ikw, pos, nrm, E, eta, sgroup, edge_threshold,
                                           edge_samples, edge_light_samples, rig, ray_scene, meshes, mesh_group,
                                           edge_method, widen, params, point_mesh=mi, response=response)
            rec.count("edge_corrected_points", corrected)
            rec.count("edge_rays", ray_scene.rays_traced - rays0)
        total_missing = int(result["missing"])
        L = point_radiance(result["exitance"], eta, cos_out, response, E, E_exact)
        # the material's subsurface weight (standard_surface subsurface, OpenPBR subsurface_weight,
        # PxrSurface subsurfaceGain) scales the lobe; the exitance AOVs stay unweighted
        weight_of_mesh = np.array([float(getattr(m.material, "weight", 1.0)) if m.is_sss else 0.0 for m in meshes])
        weight = weight_of_mesh[mi]
        if params is not None:  # a textured weight, per point
            weight[params["index"]] = params["weight"]
        L = L * weight[:, None]
        _check_radiance(L, result, pos, rig)
        # per sample: RGB, E, alpha, local, global, nodes
        channels[sidx, 0:3] = L
        channels[sidx, 3:6] = E
        channels[sidx, 6] = result["alpha"].max(axis=1)  # the largest of the channels' disks
        channels[sidx, 7:10] = result["local"]
        channels[sidx, 10:13] = result["global"]
        channels[sidx, 13] = result["nodes"]
        rec.count("nodes_visited", int(np.sum(result["nodes"])))
        rec.count("missing_chunk_visits", total_missing)

    pix = filter_to_pixels(pixel, weights, channels, n_pix)
    cover = filter_to_pixels(pixel, weights, is_hit.astype(np.float64), n_pix)[:, 0]
    planes = {}
    order = ["R", "G", "B"] + list(CHANNELS[4:])
    for c, name in enumerate(order):
        planes[name] = pix[:, c].reshape(th, tw)
    planes["A"] = cover.reshape(th, tw)

    rec.disk.update(bytes_read=store.bytes_read, chunks_read=store.chunks_read, chunks_total=store.n_chunks)
    rec.memory["cloud_bytes"] = cloud_nbytes
    rec.counts.setdefault("nodes_visited", 0)
    elapsed = time.perf_counter() - t_start
    meta = {
        "version": __version__,
        "manifest_id": manifest["id"],
        "stage": str(stage_path),
        "frame": frame_label(frame),
        "time_code": frame_label(time_code),
        "camera": cam.path,
        "tile": json.dumps({"index": int(tile_index), "tiles": list(tiles), "window": list(window)}),
        "settings": json.dumps(_settings_for_meta(rec.settings), sort_keys=True),
        "stale_cloud": "; ".join(stale) if stale else "",
    }
    if time_metadata:
        meta["time_s"] = float(elapsed)
    with rec.phase("exr_write"):
        size = write_exr(out, planes, window, cam.resolution, meta, half=bool(half), compression=compression,
                         camera=cam)
    rec.disk["bytes_written"] = size
    rec.outputs.append(str(out))
    rec.memory["peak_rss_bytes"] = peak_rss_bytes()
    return rec.write(stats_out if stats_out is not None else stats_path_for(out))


def _surface_under(p: np.ndarray, n: np.ndarray, h: np.ndarray, group: int | np.ndarray, meshes: list,
                   mesh_group: np.ndarray, ray_scene: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The point of the shading point's own scatter group (``group``, one or one per point) under each
    tangent-disk point.

    A ray from h above the point, down the normal, over 2h; a hit on any
    other surface (or none) leaves the sample invalid.
    """
    origins = p + n * h[:, None]
    hit = ray_scene.intersect(origins, -n, tnear=0.0, tfar=2.0 * h)
    mi = hit["mesh"]
    valid = (mi >= 0) & (mesh_group[np.where(mi >= 0, mi, len(meshes))] == group)
    out_p, out_n = p.copy(), n.copy()
    if np.any(valid):
        v = np.flatnonzero(valid)
        out_p[v] = hit_positions_on_triangles(meshes, mi[v], hit["prim"][v], hit["u"][v], hit["v"][v])
        out_n[v] = shading_normals(meshes, mi[v], hit["prim"][v], hit["u"][v], hit["v"][v], hit["ng"][v])
    return out_p, out_n, valid


def _correct_edges(result: dict[str, np.ndarray], profiles: dict[int, Any], ikw: dict[str, Any], pos: np.ndarray,
                   nrm: np.ndarray, E: np.ndarray, eta: np.ndarray, sgroup: np.ndarray, threshold: float, samples: int,
                   light_samples: int, rig: Any, ray_scene: Any, meshes: list, mesh_group: np.ndarray,
                   method: str = DEFAULT_EDGE_METHOD, widen: Callable[[np.ndarray], None] | None = None,
                   params: dict[str, np.ndarray] | None = None, point_mesh: np.ndarray | None = None,
                   response: np.ndarray | None = None) -> int:
    """Add the shadow-edge correction of the local term (evaluate/edge.py) in place; returns points corrected.

    ``point_mesh`` (M,): each shading point's mesh index. A point's probes stand for the light at its
    own surface, so they take its mesh's light links (pointsss.lighting light linking); without it,
    each point is taken to lie on its group's first mesh.

    ``method`` "line" (edge.line_edge_correction: ``samples`` light-model
    points on the line along the cloud's gradient, the last
    DEFAULT_LINE_REFINE of them where the light jumps) or "disk"
    (edge.local_edge_correction: ``samples`` points on the disk). Each point
    is lit with ``light_samples`` directions per light; E(x) on the other
    side of E(y) − E(x) is the shading point's own (the local term's).
    Everything a point gets depends on that point alone, so any tiling gives
    the same pixels. A textured point's correction (computed with its group's
    constant profile) is scaled per channel by its own local term over the
    constant profile's, T_point(alpha) / T(alpha). ``method`` "step" (the default) is _correct_steps;
    without a hard light in the rig it falls back to "line". ``response`` (M,3): the incidence albedo
    of each shading point (_incidence_albedo), which its probes' light takes (NaN: none).
    """
    weight = ikw.get("weight", "smoothstep")
    flagged = np.zeros(len(pos), bool)
    for g, prof in profiles.items():
        sel = np.flatnonzero(sgroup == g)
        flagged[sel] = edge_flags(prof, result["alpha"][sel], result["residual_mean"][sel],
                                  result["exitance"][sel], threshold, weight)
    point_mesh = _point_meshes(point_mesh, sgroup, mesh_group)
    if method == "step" and not len(step_lights(rig)):
        method = "line"  # no light casts a hard step: the line model reads the soft lights' edges instead
    if method == "step":
        return _correct_steps(result, profiles, pos, nrm, E, eta, sgroup, flagged, samples, light_samples, weight,
                              rig, ray_scene, meshes, mesh_group, widen, params, point_mesh, response,
                              wide_scale=_edge_disk_scale(ikw) if widen is not None else None)
    return _correct_along(result, profiles, pos, nrm, E, eta, sgroup, flagged, samples, light_samples, weight, rig,
                          ray_scene, meshes, mesh_group, method, params, point_mesh)


def _point_meshes(point_mesh: np.ndarray | None, sgroup: np.ndarray, mesh_group: np.ndarray) -> np.ndarray:
    """Each shading point's mesh: ``point_mesh`` as given, else its group's first mesh."""
    if point_mesh is not None:
        return np.asarray(point_mesh, np.int64)
    return np.array([int(np.argmax(mesh_group[:-1] == g)) for g in sgroup], np.int64)


def _batches(sel: np.ndarray, batch: int, point_mesh: np.ndarray, linked: bool) -> list[tuple[np.ndarray, int]]:
    """(points, receiver mesh) batches of at most ``batch`` of ``sel``: with light links each batch holds
    the points of one mesh, whose links its probes take; without, any mesh stands for all."""
    groups = [sel[point_mesh[sel] == m] for m in np.unique(point_mesh[sel])] if linked else [sel]
    return [(part[b:b + batch], int(point_mesh[part[0]])) for part in groups if len(part)
            for b in range(0, len(part), batch)]


def _correct_along(result: dict[str, np.ndarray], profiles: dict[int, Any], pos: np.ndarray, nrm: np.ndarray,
                   E: np.ndarray, eta: np.ndarray, sgroup: np.ndarray, flagged: np.ndarray, samples: int,
                   light_samples: int, weight: str, rig: Any, ray_scene: Any, meshes: list, mesh_group: np.ndarray,
                   method: str, params: dict[str, np.ndarray] | None = None,
                   point_mesh: np.ndarray | None = None) -> int:
    """The line model or the disk estimate at the flagged points, in place; returns points corrected."""
    point_mesh = _point_meshes(point_mesh, sgroup, mesh_group)
    own = _own_local_terms(profiles, params, result["alpha"], len(pos), weight)
    _without_curvature(result, profiles, E, sgroup, np.flatnonzero(flagged), weight, own)
    count = 0
    # points per batch: a fixed number of light samples (points x samples x light samples), so memory does
    # not grow with the sample counts
    batch = max(1, min(BATCH, EDGE_SAMPLE_BATCH // max(1, samples * light_samples)))
    for g, prof in profiles.items():
        for e in np.unique(eta[flagged & (sgroup == g)]):
            sel = np.flatnonzero(flagged & (sgroup == g) & (eta == e))
            for part, receiver in _batches(sel, batch, point_mesh, rig.linked):

                resp_g = profile_incidence(prof)

                def irradiance_at(p: np.ndarray, n: np.ndarray, _e: float = float(e), _r: int = receiver,
                                  _a: np.ndarray | None = resp_g) -> np.ndarray:
                    return rig.irradiance(p, n.astype(np.float32), _e, ray_scene, samples=light_samples,
                                          receivers=np.full(len(p), _r),
                                          incidence_albedo=None if _a is None else np.tile(_a, (len(p), 1)))

                def surface_at(p: np.ndarray, n: np.ndarray, h: np.ndarray, _g: int = int(g)):
                    return _surface_under(p, n, h, _g, meshes, mesh_group, ray_scene)

                if method == "line":
                    refine = min(DEFAULT_LINE_REFINE, samples // 2)
                    corr = line_edge_correction(prof, result["alpha"][part], pos[part], nrm[part], E[part],
                                                irradiance_at, gradient=result["gradient"][part],
                                                probes=max(2, samples - refine), refine=refine, weight=weight,
                                                surface_at=surface_at)
                else:
                    corr = local_edge_correction(prof, result["alpha"][part], pos[part], nrm[part], E[part],
                                                 irradiance_at, samples=samples, weight=weight,
                                                 surface_at=surface_at, seed_quantum=rig.seed_quantum)
                _add_local(result, part, corr, own)
                count += len(part)
    return count


def _own_local_terms(profiles: dict[int, Any], params: dict[str, np.ndarray] | None, alpha: np.ndarray, n: int,
                     weight: str) -> np.ndarray | None:
    """(n,3) per shading point and channel T_point(alpha_c) / T(alpha_c) of its group's profile, alpha_c
    that channel's disk radius (1 where the point is not textured or T is 0), or None without textured
    points."""
    if params is None:
        return None
    from ..profile_table import table_of_profile

    out = np.ones((n, 3))
    idx = params["index"]
    for g, prof in profiles.items():
        sel = params["group"] == g
        if not sel.any():
            continue
        pts = idx[sel]
        a = alpha[pts].reshape(len(pts), -1)  # each channel's own disk radius (one column: one for all)
        own, base = np.empty((len(pts), 3)), np.empty((len(pts), 3))
        for c in range(3):
            ac = a[:, c if a.shape[1] == 3 else 0]
            own[:, c] = table_of_profile(prof).local_term(ac, params["albedo"][sel], params["mfp"][sel], weight)[:, c]
            base[:, c] = prof.local_term(ac, weight=weight)[:, c]
        with np.errstate(divide="ignore", invalid="ignore"):
            out[pts] = np.where(base > 0.0, own / base, 1.0)
    return out


def _correct_steps(result: dict[str, np.ndarray], profiles: dict[int, Any], pos: np.ndarray, nrm: np.ndarray,
                   E: np.ndarray, eta: np.ndarray, sgroup: np.ndarray, flagged: np.ndarray, samples: int,
                   light_samples: int, weight: str, rig: Any, ray_scene: Any, meshes: list, mesh_group: np.ndarray,
                   widen: Callable[[np.ndarray], None] | None = None,
                   params: dict[str, np.ndarray] | None = None, point_mesh: np.ndarray | None = None,
                   response: np.ndarray | None = None, wide_scale: float | None = None) -> int:
    """The step model (edge.step_edge_correction) at the flagged points, in place; returns points corrected.

    ``widen(points)``, when given, first integrates the points with a step
    again with the wider edge disk (_widen_disks): the more of the disk the
    step model takes exactly, the less the cloud's coarse sampling of the
    step in the global term matters. With ``wide_scale`` (the edge disk's
    radius over a point's scale) the chord over that disk, along the own
    disk's gradient, first says which flagged points show a ramp
    (_step_kinds_before_widening): those are not integrated again.

    Only the rig's hard lights can step (edge.step_lights); each bisection
    round lights the batch's points of every group and eta in one call, so
    the cost is that of its rays. ``samples`` light-model points per side of
    the chord with a step: its end and samples − 1 bisections. A point whose
    chord shows a ramp, not a step (a terminator's cosine falloff), keeps
    its own disk and gets the line model of the hard lights instead
    (_correct_ramps).
    """
    hard = step_lights(rig)  # at least one (_correct_edges)
    point_mesh = _point_meshes(point_mesh, sgroup, mesh_group)
    if hard.linked:  # each probe takes its shading point's mesh's light links
        hard.link_meshes(meshes)
    own = _own_local_terms(profiles, params, result["alpha"], len(pos), weight)
    if len(hard) < len(rig.lights):  # sampled lights: E(x) has their noise, which the cloud's disk averages out
        for g, prof in profiles.items():
            sel = np.flatnonzero((sgroup == g) & ~flagged)
            if sel.size:
                _without_curvature(result, profiles, E, sgroup, sel, weight, own)
                offset = cloud_offset_correction(prof, result["alpha"][sel], result["residual_mean"][sel], E[sel],
                                                 weight)
                _add_local(result, sel, offset, own)
    sel_all = np.flatnonzero(flagged)
    if sel_all.size == 0:
        return 0
    # the probes' own rays see every mesh: with a shadow link, the linked rig's shadow rays decide instead
    far = _scene_reach(meshes, ray_scene) if all(light.shadows and light.shadow_link is None
                                                 for light in hard.lights) else None

    def probes(part: np.ndarray) -> _HardProbes:
        return _HardProbes(part, hard, far, eta, sgroup, point_mesh, response, meshes, mesh_group, ray_scene)

    bisections = max(1, samples - 1)
    ramps = np.zeros(len(pos), bool)
    if widen is not None and wide_scale is not None:
        kinds = _step_kinds_before_widening(result, pos, nrm, sel_all, wide_scale, probes)
        ramps[sel_all[kinds == STEP_RAMP]] = True
        # a ramp keeps its own disk and takes the line model; the rest take the edge disk's own chord (its
        # gradient, which can cross a step that the own disk's chord missed)
        sel_all = sel_all[kinds != STEP_RAMP]
    count = 0
    if sel_all.size:
        count, more_ramps = _steps_on_edge_disks(result, profiles, pos, nrm, sgroup, sel_all, weight, bisections,
                                                 probes, widen, params)
        ramps |= more_ramps
    if ramps.any():
        own = _own_local_terms(profiles, params, result["alpha"], len(pos), weight)
        _without_curvature(result, profiles, E, sgroup, np.flatnonzero(ramps), weight, own)
        count += _correct_ramps(result, profiles, pos, nrm, eta, sgroup, np.flatnonzero(ramps), weight, hard,
                                ray_scene, meshes, mesh_group, own, point_mesh, response)
    return count


#: the integrator's terms that the edge disk (_widen_disks) replaces at a step
_EDGE_DISK_KEYS = ("exitance", "local", "global", "alpha", "scale", "residual_mean", "gradient")


def _step_kinds_before_widening(result: dict[str, np.ndarray], pos: np.ndarray, nrm: np.ndarray, sel: np.ndarray,
                                wide_scale: float, probes: Callable[[np.ndarray], "_HardProbes"]) -> np.ndarray:
    """edge.step_kinds (sel (K,) -> (K,) int8) of the chord over each point's edge disk, wide_scale
    times its scale (the radius _widen_disks will give it), along its own disk's gradient, before
    integrating any point again. At a terminator (most of the flagged points on a lit shot) the
    chord shows a ramp, where the step model does not hold: the point keeps its own disk and takes
    the line model, so it pays neither for the wider disk nor for the step model's weights."""
    kinds = np.zeros(len(sel), np.int8)
    for b in range(0, len(sel), BATCH):
        part = sel[b:b + BATCH]
        pr = probes(part)
        kinds[b:b + len(part)] = step_kinds(wide_scale * np.asarray(result["scale"][part], np.float64), pos[part],
                                            nrm[part], pr.light_at, gradient=result["gradient"][part],
                                            surface_at=pr.surface_at, probe_at=pr.probe_at)
    return kinds


def _steps_on_edge_disks(result: dict[str, np.ndarray], profiles: dict[int, Any], pos: np.ndarray, nrm: np.ndarray,
                         sgroup: np.ndarray, sel: np.ndarray, weight: str, bisections: int,
                         probes: Callable[[np.ndarray], "_HardProbes"], widen: Callable[[np.ndarray], None] | None,
                         params: dict[str, np.ndarray] | None) -> tuple[int, np.ndarray]:
    """The step model at the points sel, with the edge disk where ``widen`` gives one, in place; returns
    the points corrected and where (len(result's points),) bool the model met a ramp. A point with a
    ramp or no step in reach keeps its own disk."""
    n = len(result["alpha"])
    own_disk = {key: result[key][sel].copy() for key in _EDGE_DISK_KEYS}
    if widen is not None:
        widen(sel)
    own = _own_local_terms(profiles, params, result["alpha"], n, weight)
    ramps = np.zeros(n, bool)
    keep = np.zeros(n, bool)
    count = 0
    for b in range(0, sel.size, BATCH):
        part = sel[b:b + BATCH]
        tables = np.zeros((len(part), len(STEP_T), 3))
        for g, prof in profiles.items():
            in_g = np.flatnonzero(sgroup[part] == g)
            if in_g.size:
                tables[in_g] = step_tables(prof, result["alpha"][part[in_g]], weight)
        pr = probes(part)
        corr, ramp = step_edge_correction(tables, result["alpha"][part], pos[part], nrm[part], pr.light_at,
                                          gradient=result["gradient"][part], bisections=bisections,
                                          surface_at=pr.surface_at, probe_at=pr.probe_at, ramps=True)
        # a chord whose ends are lit like x found no step in reach: the wider disk bought nothing there,
        # and the point keeps its own disk like its unflagged neighbours (no seam along the band's edge)
        found = ramp | (corr != 0.0).any(axis=1)
        keep[part[~found]] = True
        steps = part[found & ~ramp]
        _add_local(result, steps, corr[found & ~ramp], own)
        ramps[part[ramp]] = True
        count += len(steps)
    back = np.flatnonzero((ramps | keep)[sel])
    if back.size:
        for key in _EDGE_DISK_KEYS:
            result[key][sel[back]] = own_disk[key][back]
    return count, ramps


class _HardProbes:
    """The hard lights' probes for a batch of shading points ``part``: each probe's ``rows`` index
    into it, and a probe takes its shading point's eta, scatter group, mesh (light links) and
    incidence albedo. ``probe_at`` is None where a shadow link makes the light's own shadow rays
    decide (``far`` None)."""

    def __init__(self, part: np.ndarray, hard: Any, far: tuple[np.ndarray, float] | None, eta: np.ndarray,
                 sgroup: np.ndarray, point_mesh: np.ndarray, response: np.ndarray | None, meshes: list,
                 mesh_group: np.ndarray, ray_scene: Any) -> None:
        self.part, self.hard, self.far, self.eta, self.sgroup = part, hard, far, eta, sgroup
        self.point_mesh, self.response, self.meshes, self.mesh_group = point_mesh, response, meshes, mesh_group
        self.ray_scene = ray_scene
        self.probe_at = self._probe_at if far is not None else None

    def _response(self, of: np.ndarray) -> np.ndarray | None:
        return None if self.response is None else self.response[of]

    def light_at(self, p: np.ndarray, n: np.ndarray, rows: np.ndarray) -> np.ndarray:
        of = self.part[rows]
        return self.hard.irradiance(p, n.astype(np.float32), self.eta[of], self.ray_scene, samples=1,
                                    receivers=self.point_mesh[of], incidence_albedo=self._response(of))

    def surface_at(self, p: np.ndarray, n: np.ndarray, h: np.ndarray, rows: np.ndarray):
        return _surface_under(p, n, h, self.sgroup[self.part[rows]], self.meshes, self.mesh_group, self.ray_scene)

    def _probe_at(self, p: np.ndarray, n: np.ndarray, h: np.ndarray, rows: np.ndarray):
        of = self.part[rows]
        return _lit_from_the_lights(p, n, h, self.sgroup[of], self.eta[of], self.hard, self.far, self.meshes,
                                    self.mesh_group, self.ray_scene, self.point_mesh[of], self._response(of))


def _correct_ramps(result: dict[str, np.ndarray], profiles: dict[int, Any], pos: np.ndarray, nrm: np.ndarray,
                   eta: np.ndarray, sgroup: np.ndarray, sel: np.ndarray, weight: str, hard: Any, ray_scene: Any,
                   meshes: list, mesh_group: np.ndarray, own: np.ndarray | None = None,
                   point_mesh: np.ndarray | None = None, response: np.ndarray | None = None) -> int:
    """The line model (LINE_EDGE_SAMPLES points) of the hard lights' light at the points sel, in place, where
    the step model met a ramp; the other lights are taken as the plane through E(x), as the step model does.
    One line over each point's widest disk serves all of its channels (edge.line_tables), and the points of
    every group and eta go through one call, so that each round of probes is one batch of rays."""
    refine = LINE_EDGE_REFINE
    point_mesh = _point_meshes(point_mesh, sgroup, mesh_group)
    count = 0
    for b in range(0, len(sel), BATCH):
        part = sel[b:b + BATCH]
        tables = np.zeros((len(part), len(LINE_GRID_T), 3))
        for g, prof in profiles.items():
            in_g = np.flatnonzero(sgroup[part] == g)
            if in_g.size:
                tables[in_g] = line_tables(prof, result["alpha"][part[in_g]], weight)
        pr = _HardProbes(part, hard, None, eta, sgroup, point_mesh, response, meshes, mesh_group, ray_scene)
        corr = line_rows_correction(tables, result["alpha"][part], pos[part], nrm[part],
                                    pr.light_at(pos[part], nrm[part], np.arange(len(part))), pr.light_at,
                                    gradient=result["gradient"][part], probes=LINE_EDGE_SAMPLES - refine,
                                    refine=refine, surface_at=pr.surface_at)
        _add_local(result, part, corr, own)
        count += len(part)
    return count


def _scene_reach(meshes: list, ray_scene: Any) -> tuple[np.ndarray, float]:
    """The scene's centre and a distance from it beyond all of its geometry (scene units)."""
    extent, origin = getattr(ray_scene, "extent", None), getattr(ray_scene, "origin", None)
    if extent is None or origin is None:
        lo = np.min([np.asarray(m.points).min(axis=0) for m in meshes], axis=0)
        hi = np.max([np.asarray(m.points).max(axis=0) for m in meshes], axis=0)
        extent, origin = float((hi - lo).max()), 0.5 * (lo + hi)
    return np.asarray(origin, np.float64), 2.0 * float(extent)


def _lit_from_the_lights(p: np.ndarray, n: np.ndarray, h: np.ndarray, group: np.ndarray, eta: np.ndarray,
                         hard: Any, far: tuple[np.ndarray, float], meshes: list, mesh_group: np.ndarray,
                         ray_scene: Any, receivers: np.ndarray | None = None,
                         response: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The hard lights' E at the surface under each tangent-disk point p, one ray per light.

    The ray comes from the light's side (beyond the scene for a sun, from a
    point light) through p: its first hit is what the light reaches there.
    A hit on the point's own scatter group within h of p along its normal
    is the surface under p, lit (its E from the light's unshadowed closed
    form at the hit's shading normal); any other hit shadows it. A ray that
    meets nothing found no surface (valid False: lit like x). ``receivers`` (each p's shading point's
    mesh): a light links only the points of the meshes it lights. ``response`` (each p's shading
    point's incidence albedo, LightRig.irradiance's incidence_albedo).
    """
    import dataclasses

    from ..lighting.lights import LightRig

    centre, beyond = far
    e = np.zeros((len(p), 3))
    valid = np.zeros(len(p), bool)
    for li, light in enumerate(hard.lights):
        receives = hard.receives(li)
        if light.kind == "distant":
            w = np.array([0.0, 0.0, 1.0]) @ light.matrix[:3, :3]
            w = w / np.linalg.norm(w)
            reach = beyond + np.linalg.norm(p - centre, axis=1)
            origins = p + reach[:, None] * w
            dirs = np.broadcast_to(-w, p.shape)
        else:  # a point light
            v = p - light.matrix[3, :3]
            reach = np.linalg.norm(v, axis=1)
            dirs = v / np.maximum(reach, 1e-300)[:, None]
            origins = np.broadcast_to(light.matrix[3, :3], p.shape)
        # past p by 2h, and by the float32 rounding of so long a ray
        hit = ray_scene.intersect(origins, dirs, tnear=0.0, tfar=reach * (1.0 + 1e-6) + 2.0 * h)
        mi = hit["mesh"]
        got = mi >= 0
        own = np.flatnonzero(got & (mesh_group[np.where(got, mi, len(meshes))] == group))
        valid |= got
        # where the ray met the surface, from the float64 triangle: within h of p along its normal, and
        # met no more than 2h before p along the ray (as tfar lets it run 2h past), it is p's. A hit
        # further before p is the group's own body between p and the light: a sphere's lit side, seen
        # from a point a little past its terminator, lies within h along that point's normal (the light
        # runs nearly along the surface there) yet shadows it. The surface truly under p lies within
        # delta / cos of p along the ray (delta its offset along the normal), so the bound only drops
        # light at cos < delta / 2h, next to nothing.
        zp = hit_positions_on_triangles(meshes, mi[own], hit["prim"][own], hit["u"][own], hit["v"][own])
        before = np.einsum("ij,ij->i", p[own] - zp, dirs[own])
        near = (np.abs(np.einsum("ij,ij->i", zp - p[own], n[own])) <= h[own]) & (before <= 2.0 * h[own])
        lit, zp = own[near], zp[near]
        if receives is not None and receivers is not None:
            mine = receives[receivers[lit]]
            lit, zp = lit[mine], zp[mine]
        if lit.size:
            zn = shading_normals(meshes, mi[lit], hit["prim"][lit], hit["u"][lit], hit["v"][lit], hit["ng"][lit])
            plain = light if receives is None and light.shadow_link is None else \
                dataclasses.replace(light, light_link=None, shadow_link=None)
            one = LightRig([plain], hard.meters_per_unit)
            e[lit] += one.irradiance(zp, zn.astype(np.float32), eta[lit], None, samples=1,
                                     incidence_albedo=None if response is None else response[lit])
    return e, valid


def _add_local(result: dict[str, np.ndarray], part: np.ndarray, corr: np.ndarray,
               own: np.ndarray | None = None) -> None:
    """Add corr (len(part), 3) to the local term of the points part and to their exitance, in place;
    the corrected local term is an energy: never below zero. ``own`` (_own_local_terms), when given,
    scales a textured point's correction (made with its group's constant profile) to its own profile."""
    if own is not None:
        corr = corr * own[part]
    local = np.maximum(result["local"][part] + corr, 0.0)
    result["exitance"][part] += local - result["local"][part]
    result["local"][part] = local


def _without_curvature(result: dict[str, np.ndarray], profiles: dict[int, Any], E: np.ndarray, sgroup: np.ndarray,
                       sel: np.ndarray, weight: str, own: np.ndarray | None = None) -> None:
    """The local term of the points sel back to eq. (2)'s constant-E term E(x) T(alpha_c), in place (and their
    exitance with it): the integrator's curvature correction (Integrator ``curvature``) is a cloud estimate of
    the same ΔL that an edge correction takes from the light, so a point corrected here must not have both.
    ``own`` (_own_local_terms): a textured point's T_point / T."""
    if not len(sel):
        return
    for g, prof in profiles.items():
        part = sel[sgroup[sel] == g]
        if not part.size:
            continue
        alpha = result["alpha"][part].reshape(len(part), -1)
        t = np.stack([np.asarray(prof.local_term(alpha[:, c if alpha.shape[1] == 3 else 0], weight=weight),
                                 np.float64)[:, c] for c in range(3)], axis=1)
        if own is not None:
            t = t * own[part]
        local = np.asarray(E[part], np.float64) * t
        result["exitance"][part] += local - result["local"][part]
        result["local"][part] = local


def _edge_disk_scale(ikw: dict[str, Any]) -> float:
    """The edge disk's radius over a point's scale (the distance to its k-th cloud point): disk_scale times
    edge.EDGE_DISK_FACTOR, the radius _widen_disks integrates with for every channel."""
    from ..integrator import DEFAULT_DISK_SCALE

    return float(ikw.get("disk_scale", DEFAULT_DISK_SCALE)) * EDGE_DISK_FACTOR


def _widen_disks(result: dict[str, np.ndarray], cloud: Any, profiles: dict[int, Any], ikw: dict[str, Any],
                 pos: np.ndarray, nrm: np.ndarray, E: np.ndarray, sgroup: np.ndarray, sel: np.ndarray,
                 threads: int, params: dict[str, np.ndarray] | None = None) -> None:
    """The integrator's terms at the points ``sel`` again, in place, with the edge disk: disk_scale times
    edge.EDGE_DISK_FACTOR, one radius for every channel (alpha_rule "scale": at a step the local term is
    the step model's, which the per-channel rule's error estimate does not know; with a radius per channel
    the study's shadow-edge plane at 1/12 read 11.2 % against 10.2 % for the plain method, with one 2.0-2.7 %);
    textured points with their own albedo and mfp, as _integrate. A point's terms depend on that point
    alone, as before."""
    from ..integrator import Integrator

    wide = {**ikw, "disk_scale": _edge_disk_scale(ikw)}
    albedo, mfp = _point_values(params, len(pos))
    for g, prof in profiles.items():
        part_g = sel[sgroup[sel] == g]
        if not part_g.size:
            continue
        integ = Integrator(cloud, prof, threads=threads, **{**wide, "alpha_rule": "scale"})
        per_point = params is not None and bool(np.any(params["group"] == g))
        for b in range(0, len(part_g), BATCH):
            part = part_g[b:b + BATCH]
            own = {"albedo": albedo[part], "mfp": mfp[part]} if per_point else {}
            terms = integ.exitance_terms(pos[part], nrm[part].astype(np.float32), E[part].astype(np.float32),
                                         np.full(len(part), g, np.int32), **own)
            for key in ("exitance", "local", "global", "alpha", "scale", "residual_mean", "gradient"):
                result[key][part] = terms[key]


def _check_radiance(L: np.ndarray, result: dict[str, np.ndarray], pos: np.ndarray, rig: Any) -> None:
    """Radiance (and the exitance behind it) that is not finite or leaves the float32 range
    of the EXR is an error naming the lights, never NaN or saturated pixels."""
    f32_max = float(np.finfo(np.float32).max)
    for name, arr in (("exitance", result["exitance"]), ("radiance", L)):
        bad = ~np.isfinite(arr) | (np.abs(arr) > f32_max)
        if bad.any():
            row = int(np.flatnonzero(bad.any(axis=1))[0])
            lights = ", ".join(light.prim_path or light.kind for light in rig.lights[:4]) or "none"
            what = "is not finite" if not np.isfinite(arr[bad]).all() else f"exceeds the float32 range ({f32_max:.3g})"
            raise StageError(f"the SSS {name} {what} at {int(bad.any(axis=1).sum())} shading points (e.g. at "
                             f"{pos[row].tolist()}) under light(s) {lights}: check their intensity and exposure, and "
                             "the subsurface radius of the material there")


def _incidence_albedo(profiles: dict[int, Any], sgroup: np.ndarray,
                      params: dict[str, np.ndarray] | None) -> np.ndarray | None:
    """(n,3) per shading point the albedo that weights its light by incidence and its radiance by exit
    (LightRig.irradiance's incidence_albedo): the mc groups' own (a textured point's from its texture),
    NaN for the other groups' points and for local channels; None without an mc group."""
    from ..profiles import MAX_ALBEDO

    mc = {g: a for g, prof in profiles.items() if (a := profile_incidence(prof)) is not None}
    if not mc:
        return None
    out = np.full((len(sgroup), 3), np.nan)
    for g, a in mc.items():
        out[sgroup == g] = a
    if params is not None:
        tex = np.isin(params["group"], list(mc))
        rows = params["index"][tex]
        out[rows] = np.where(np.isnan(out[rows]), np.nan, np.minimum(params["albedo"][tex], MAX_ALBEDO))
    return out


def _settings_for_meta(settings: dict[str, Any]) -> dict[str, Any]:
    # where the meshes came from and the thread count change no pixel: a tile's bytes depend on neither
    return {k: v for k, v in settings.items() if k not in ("tile", "scene_from", "scene_from_reason", "threads")}


def _point_values(params: dict[str, np.ndarray] | None, n: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The textured groups' (albedo, mfp) by shading point, (n,3) each (zeros elsewhere); (None, None)
    without textured points."""
    if params is None:
        return None, None
    albedo, mfp = np.zeros((n, 3)), np.zeros((n, 3))
    albedo[params["index"]], mfp[params["index"]] = params["albedo"], params["mfp"]
    return albedo, mfp


def _textured_params(meshes: list, profiles: dict[int, Any], sgroup: np.ndarray, mi: np.ndarray, pr: np.ndarray,
                     uu: np.ndarray, vv: np.ndarray, pos: np.ndarray, cam: Any, margins: dict[int, float],
                     rec: StatsRecorder) -> dict[str, np.ndarray] | None:
    """Per shading point of the groups with a textured material: albedo, mfp (scene units) and
    weight, textures filtered over each point's pixel footprint; None when no group is textured.
    Widens those groups' chunk margins to the longest mean free path the textures can give."""
    from ..scene.camera import pixel_footprint
    from ..profile_table import table_of_profile
    from ..scene.textures import material_values, textured

    groups = [g for g in profiles if any(textured(meshes[int(i)].material) for i in np.unique(mi[sgroup == g]))]
    if not groups:
        return None
    with rec.phase("textures"):
        index = np.flatnonzero(np.isin(sgroup, groups))
        distance = np.linalg.norm(pos[index] - np.asarray(cam.position, np.float64), axis=1)
        per_unit = pixel_footprint(cam, 1.0)  # perspective: linear in the distance
        width = np.full(len(index), pixel_footprint(cam, 0.0)) if cam.projection == "orthographic" \
            else distance * per_unit
        vals = material_values(meshes, mi[index], pr[index], uu[index], vv[index], width)
    rec.count("textured_shading_points", len(index))
    if vals["clamped"]:
        rec.count("textured_albedo_clamped", int(vals["clamped"]))
    for g in groups:
        sel = sgroup[index] == g
        reach = table_of_profile(profiles[g]).max_radius(vals["albedo"][sel], vals["mfp"][sel])
        margins[g] = max(margins[g], float(reach.max(initial=0.0)))
    return {"index": index, "group": sgroup[index], **vals}


def _integrate(cloud: Any, profiles: dict[int, Any], ikw: dict[str, Any], pos: np.ndarray, nrm: np.ndarray,
               E: np.ndarray, sgroup: np.ndarray, threads: int, rec: StatsRecorder,
               report: Progress, time_knn: bool = False, edge_corrected: bool = False,
               params: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """exitance_terms per group with that group's profile (per point, for textured groups, each
    point's own albedo and mfp from ``params``); one dict for all points. edge_corrected: the local
    term will be corrected at lighting edges (_correct_edges), so no channel's disk need shrink below
    disk_scale for them."""
    from ..integrator import DEFAULT_CANDIDATES, Integrator

    n = len(pos)
    res = {"exitance": np.zeros((n, 3)), "local": np.zeros((n, 3)), "global": np.zeros((n, 3)),
           "alpha": np.zeros((n, 3)), "scale": np.zeros(n), "nodes": np.zeros(n, np.int64), "spread": np.zeros(n), "residual_mean": np.zeros(n),
           "gradient": np.zeros((n, 3)),
           "missing": 0}
    done = 0
    albedo, mfp = _point_values(params, n)
    for g, prof in profiles.items():
        integ = Integrator(cloud, prof, threads=threads, candidates=DEFAULT_CANDIDATES - 1 if edge_corrected
                           else DEFAULT_CANDIDATES, **ikw)
        sel = np.flatnonzero(sgroup == g)
        per_point = params is not None and bool(np.any(params["group"] == g))
        for b in range(0, len(sel), BATCH):
            part = sel[b:b + BATCH]
            gpart = np.full(len(part), g, np.int32)
            wall0, cpu0 = time.perf_counter(), time.process_time()
            own = {"albedo": albedo[part], "mfp": mfp[part]} if per_point else {}
            terms = integ.exitance_terms(pos[part], nrm[part].astype(np.float32), E[part].astype(np.float32), gpart,
                                         timing=True, **own)
            wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
            # the core's own per-query timing says what share of the call was the k-NN search
            query_s = float(np.sum(terms["query_s"]))
            share = float(np.sum(terms["knn_s"])) / query_s if time_knn and ikw["disk"] and query_s > 0 else 0.0
            if time_knn and ikw["disk"]:
                rec.timer.add("knn", wall * share, cpu * share)
            rec.timer.add("traversal", wall * (1.0 - share), cpu * (1.0 - share))
            for key in ("exitance", "local", "global"):
                res[key][part] = terms[key]
            res["alpha"][part] = terms["alpha"]
            res["scale"][part] = terms["scale"]
            res["nodes"][part] = terms["nodes"]
            res["spread"][part] = terms["spread"]
            res["residual_mean"][part] = terms["residual_mean"]
            res["gradient"][part] = terms["gradient"]
            res["missing"] += int(np.sum(terms.get("missing", 0)))
            done += len(part)
            report("traversal", done, n)
    return res
