"""How densely the bake samples each scatter group, and how far it refines each mesh.

Model only what the shot needs (docs/defaults.md, "Bake density and refinement"):

- Each group's spacing comes from its own material: its shortest mean free
  path over channels (and over the materials the group holds) divided by the
  samples per mfp K (default 1), or the user's ``spacing`` for every group.
- With a camera, a group is never sampled finer than CAMERA_CAP_PIXELS of
  the pixel footprint at the group's nearest distance from the camera: the
  distance from the camera's position to the group's world bounds at the
  frame's time code. A user ``spacing`` is never capped.
- A subdivision SSS mesh is refined until its edges fall within
  EDGES_PER_SPACING of its group's spacing (at least SSS_MIN_LEVEL, at most
  SSS_MAX_LEVEL levels) and, with a camera, until its facet error is within
  FACET_PIXELS of the pixel footprint where it stands (its silhouette).
- A subdivision occluder (no SSS material) is refined to the lowest level
  whose estimated facet error (pointsss.scene.subdiv.facet_error) is within
  FACET_PIXELS of the pixel footprint where it stands and within
  the finest SSS spacing of the shot, where its shadows fall; never past
  OCCLUDER_MAX_LEVEL (the scene reader's default level).

The plan is made on the stage read at level 0 (the cages), so that nothing
is refined further than needed even for a moment; the bake then reads the
stage once more with the chosen levels (``load_scene(subdiv_levels=...)``)
and the evaluation reads it with the same map from the manifest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import InputError
from ..scene import subdiv as sd
from ..scene.camera import pixel_footprint  # noqa: F401 - also offered here, where the rule is

DEFAULT_SAMPLES_PER_MFP = 1.0
#: the cloud is never finer than this fraction of a pixel's footprint at the group's nearest distance
CAMERA_CAP_PIXELS = 0.5
#: a refined mesh's facet error target, in pixels of footprint where it stands
FACET_PIXELS = 0.5
#: occluders are never refined further than the reader's default level
OCCLUDER_MAX_LEVEL = 3
#: SSS meshes: refined edges within this many spacings, in [SSS_MIN_LEVEL, SSS_MAX_LEVEL]
EDGES_PER_SPACING = 2.0
SSS_MIN_LEVEL = 1
SSS_MAX_LEVEL = 4


def nearest_distance(point: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Distance from ``point`` to the box [lo, hi] (0 inside it)."""
    gap = np.maximum(np.maximum(lo - point, point - hi), 0.0)
    return float(np.linalg.norm(gap))


def mesh_bounds(mesh: Any) -> tuple[np.ndarray, np.ndarray]:
    """World bounds (lo, hi) of the points a mesh's triangles use (a placement's without making its
    world points)."""
    from ..scene.mesh import placed_bounds

    n = mesh.n_points if hasattr(mesh, "n_points") else len(mesh.points)
    used = np.zeros(n, bool)
    used[np.asarray(mesh.triangles).ravel()] = True  # a mask, not np.unique: no sort of every corner
    if hasattr(mesh, "world_arrays_made") and not mesh.world_arrays_made:
        return placed_bounds(np.asarray(mesh.local_points)[used], mesh.transform)
    p = np.asarray(mesh.points)[used]
    return p.min(axis=0), p.max(axis=0)


def _positive(value: float | None, what: str) -> float | None:
    if value is None:
        return None
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise InputError(f"{what} must be a positive number, got {value}")
    return v


@dataclass
class DensityPlan:
    """Per group: the spacing and where it came from; per subdivision mesh
    (prim path as the reader keys it): the level."""

    groups: dict[str, dict[str, Any]]
    levels: dict[str, int] = field(default_factory=dict)
    refinement: dict[str, Any] = field(default_factory=dict)

    def spacing(self, group: str) -> float:
        return float(self.groups[group]["spacing"])

    @property
    def finest(self) -> float:
        return min(self.spacing(g) for g in self.groups)


def _shortest_mfp(mesh: Any) -> float:
    """The mesh's smallest non-zero mean free path; a textured one's over the part of its
    textures the mesh's st bounds read."""
    from ..scene.textures import st_box, textured

    if textured(mesh.material) and hasattr(mesh.material, "shortest_mfp_over"):
        return float(mesh.material.shortest_mfp_over(st_box(mesh)))
    return float(mesh.material.shortest_mfp)


def group_densities(sss_meshes: list[Any], camera: Any, *, spacing: float | None,
                    samples_per_mfp: float | None, camera_cap: bool = True) -> dict[str, dict[str, Any]]:
    """Group name -> {"spacing", "from" ("user", "material" or "camera"),
    "mfp_min", "samples_per_mfp", "material_spacing", "camera"}: the numbers
    that gave the group's spacing (scene units)."""
    if spacing is not None and samples_per_mfp is not None:
        raise InputError("give --spacing or --samples-per-mfp, not both")
    user = _positive(spacing, "spacing (scene units)")
    k = _positive(DEFAULT_SAMPLES_PER_MFP if samples_per_mfp is None else samples_per_mfp,
                  "samples per mean free path")
    by_group: dict[str, list[Any]] = {}
    for m in sss_meshes:
        by_group.setdefault(m.group, []).append(m)
    out: dict[str, dict[str, Any]] = {}
    for name in sorted(by_group):
        meshes = by_group[name]
        mfp = min(_shortest_mfp(m) for m in meshes)  # a channel without transport needs no samples
        if not (math.isfinite(mfp) and mfp > 0):
            raise InputError(f"group {name}: mean free path must be positive and finite, got {mfp}")
        entry: dict[str, Any] = {"mfp_min": mfp, "camera": None}
        if user is not None:
            entry.update(spacing=user, samples_per_mfp=mfp / user, material_spacing=None)
            entry["from"] = "user"
            out[name] = entry
            continue
        s_mat = mfp / k
        entry.update(spacing=s_mat, samples_per_mfp=k, material_spacing=s_mat)
        entry["from"] = "material"
        if camera is not None and camera_cap:
            lo = np.min([mesh_bounds(m)[0] for m in meshes], axis=0)
            hi = np.max([mesh_bounds(m)[1] for m in meshes], axis=0)
            d = nearest_distance(camera.position, lo, hi)
            footprint = pixel_footprint(camera, d)
            s_cam = CAMERA_CAP_PIXELS * footprint
            entry["camera"] = {"path": camera.path, "resolution": list(camera.resolution), "distance": d,
                               "pixel_footprint": footprint, "pixels": CAMERA_CAP_PIXELS, "spacing": s_cam}
            if s_cam > s_mat:
                entry.update(spacing=s_cam, samples_per_mfp=mfp / s_cam)
                entry["from"] = "camera"
        out[name] = entry
    return out


def refinement_levels(cage_meshes: list[Any], groups: dict[str, dict[str, Any]], camera: Any,
                      ) -> tuple[dict[str, int], dict[str, Any]]:
    """Level per subdivision mesh of the cage scene (``load_scene(subdiv_level=0,
    cage_stats=True)``), keyed by the prim path the reader reads it from (a
    prototype read once for all its instances takes the finest level any
    instance needs), and a summary {"sss": {level: meshes}, "occluders": ...}."""
    finest = min(float(g["spacing"]) for g in groups.values()) if groups else math.inf
    levels: dict[str, int] = {}
    summary: dict[str, dict[str, int]] = {"sss": {}, "occluders": {}}
    for m in cage_meshes:
        cage = m.info.get("cage")
        if not cage:
            continue
        scale = float(cage.get("world_scale", 1.0))
        limit_distance = float(cage["limit_distance"]) * scale
        seen = math.inf
        if camera is not None:
            lo, hi = mesh_bounds(m)
            seen = FACET_PIXELS * pixel_footprint(camera, nearest_distance(camera.position, lo, hi))
        if m.material is not None and m.group in groups:
            edge = float(cage["edge_p90"]) * scale
            level = sd.level_for_edge(edge, float(groups[m.group]["spacing"]), edges_per_spacing=EDGES_PER_SPACING,
                                      min_level=SSS_MIN_LEVEL, max_level=SSS_MAX_LEVEL)
            if math.isfinite(seen):
                level = max(level, sd.level_for_facet_error(limit_distance, seen, max_level=SSS_MAX_LEVEL))
            kind = "sss"
        else:
            level = sd.level_for_facet_error(limit_distance, min(finest, seen), max_level=OCCLUDER_MAX_LEVEL)
            kind = "occluders"
        key = str(m.info.get("source_prim", m.prim_path))
        levels[key] = max(level, levels.get(key, 0))
        summary[kind][str(level)] = summary[kind].get(str(level), 0) + 1
    return levels, summary


def plan_density(cage_scene: Any, camera: Any, *, spacing: float | None, samples_per_mfp: float | None,
                 camera_cap: bool = True) -> DensityPlan:
    """The density plan of a shot, from its cages (see the module's rules)."""
    groups = group_densities(cage_scene.sss_meshes, camera, spacing=spacing, samples_per_mfp=samples_per_mfp,
                             camera_cap=camera_cap)
    levels, summary = refinement_levels(cage_scene.meshes, groups, camera)
    return DensityPlan(groups=groups, levels=levels, refinement=summary)
