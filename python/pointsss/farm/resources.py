"""What one farm task needs: the memory estimate a job is submitted with.

The estimate is made at submit time from what is known then, for the first
frame of the job:

    T  triangles the shot holds: the cages, times 4 per subdivision level the
       density plan chooses (or the job's subdiv_level), each refined prototype once however many times it
       is placed (native instances and PointInstancer instances of one
       prototype at one level share its arrays and its Embree scene; the
       prototype identity is the scene reader's, MeshInstance.prototype)
    K  placements beyond each prototype's first
    C  triangles of those placements that have subsurface: the bake samples and
       lights them and a tile shades them, which makes world copies of the
       prototype's points and corner normals (an occluder's placements make
       none: rays and shading read the triangles they hit)
    N  cloud points: the manifest's count when the output folder already has
       a cloud of that frame (a resubmission), else the SSS area of each group
       over its spacing squared (the bake's density plan)
    B  bytes per point of a cloud as read into memory: the existing cloud's (its
       manifest's arrays, decoded: 4 bytes per component of an encoded array, the
       dtype's size for a raw one, plus NODE_BYTES per chunk-tree node a load
       rebuilds, over N), else DEFAULT_BYTES_PER_POINT (48, what
       the default encodings give)
    P  shading points of the largest tile: its pixels x spp
    W x H  the image

    bake     = BASE + 600 T + 96 C + 16 KiB K + 7.0 B N
    evaluate = BASE + 500 T + 96 C + 16 KiB K + 2.5 B N + 512 P
    assemble = BASE + 180 W H                 (every layer of the tiles and the frame)
    task     = max(bake, evaluate, assemble)
    memory requirement = HEADROOM x task, rounded up to a multiple of 64 MiB

BASE is the interpreter with USD, numpy and the core loaded (about 175 MB
measured). The coefficients were measured as the peak RSS of bake and tile
tasks of planes from 200 to 80 000 triangles and 6 400 to 640 000 points; the
bake's per triangle was raised from 400 to 600 when a 320 000-triangle plane, a
359 000-triangle sphere and an SSS plane beside a 359 000-triangle occluder
measured 520 to 570 bytes per triangle over the base (the tile: 290 to 350,
under its 500). Tests check the requirement against the peak RSS of small
renders, instanced and not: at least the peak and at most 3 times it. HEADROOM (1.5) covers what the small shots
did not show (allocator slack, larger stages).

A shot without repeated prototypes has K = C = 0, and the formula is the
one the planes were fitted with. A world copy is 24 bytes per vertex (float64
points) and 36 per triangle (float32 corner normals), about 48 bytes per
triangle of a closed mesh: 96 leaves room for the areas and samples made from
it. The per-placement term covers a placement's mesh record, transform and
Embree instance. Instanced chess shots (bench/bench_shot.py) measure at or
below the estimate; docs/farm.md has the figures.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

MIB = 1 << 20
BASE_BYTES = 180 * MIB
BAKE_BYTES_PER_TRIANGLE = 600
TILE_BYTES_PER_TRIANGLE = 500
BAKE_CLOUD_FACTOR = 7.0
TILE_CLOUD_FACTOR = 2.5
BYTES_PER_SHADING_POINT = 512
ASSEMBLE_BYTES_PER_PIXEL = 180
# a placement of a prototype beyond its first: world points and corner normals it may make
COPY_BYTES_PER_TRIANGLE = 96
# a placement's own record, transform and ray-scene instance
PLACEMENT_BYTES = 16 << 10
DEFAULT_BYTES_PER_POINT = 48.0
# one chunk-tree node in memory: box, centroid and irradiance (3 float32 each), area, group
NODE_BYTES = 56
HEADROOM = 1.5
ROUND_MIB = 64


@dataclass
class Geometry:
    """The triangles a task holds (module docstring): ``held`` T, each refined prototype once;
    ``traced`` every placement's; ``placements`` K beyond each prototype's first; ``copies`` C, the
    triangles of those placements that have subsurface (and make world copies)."""

    held: int = 0
    traced: int = 0
    placements: int = 0
    copies: int = 0


@dataclass
class MemoryEstimate:
    """The estimate and the figures it was made from."""

    memory_mib: int
    triangles: int
    points: int
    bytes_per_point: float
    shading_points: int
    pixels: int
    from_cloud: str = ""
    geometry: Geometry | None = None

    @property
    def task_bytes(self) -> dict[str, float]:
        return task_bytes(self.triangles, self.points, self.bytes_per_point, self.shading_points, self.pixels,
                          geometry=self.geometry)

    def line(self) -> str:
        """The one line submit prints."""
        source = f"the cloud {self.from_cloud}" if self.from_cloud else "the density plan"
        g = self.geometry
        shared = ""
        if g is not None and g.placements:
            shared = f" held once of {g.traced:,} traced over {g.placements:,} more placements"
        return (f"memory per task: {self.memory_mib} MiB estimated ({self.triangles:,} triangles{shared}, "
                f"{self.points:,} points at {self.bytes_per_point:.0f} B from {source}, "
                f"{self.shading_points:,} shading points per tile; --memory-mib overrides)")


def task_bytes(triangles: int, points: int, bytes_per_point: float, shading_points: int,
               pixels: int, geometry: Geometry | None = None) -> dict[str, float]:
    """Bytes each kind of task peaks at, by the formula of this module: ``triangles`` held (T), and the
    placements beyond each prototype's first in ``geometry`` (none when it is None)."""
    cloud = bytes_per_point * points
    g = geometry or Geometry()
    placed = PLACEMENT_BYTES * g.placements
    return {"bake": BASE_BYTES + BAKE_BYTES_PER_TRIANGLE * triangles + COPY_BYTES_PER_TRIANGLE * g.copies
            + placed + BAKE_CLOUD_FACTOR * cloud,
            "evaluate": BASE_BYTES + TILE_BYTES_PER_TRIANGLE * triangles + COPY_BYTES_PER_TRIANGLE * g.copies
            + placed + TILE_CLOUD_FACTOR * cloud + BYTES_PER_SHADING_POINT * shading_points,
            "assemble": BASE_BYTES + ASSEMBLE_BYTES_PER_PIXEL * pixels}


def requirement_mib(peak_bytes: float) -> int:
    """HEADROOM x the peak, in MiB rounded up to a multiple of ROUND_MIB."""
    return int(math.ceil(HEADROOM * peak_bytes / MIB / ROUND_MIB)) * ROUND_MIB


def existing_cloud(cloud: Path) -> tuple[int, float] | None:
    """(points, decoded bytes per point) of the sealed cloud in ``cloud``, or None when there is none."""
    import numpy as np

    from ..cloud.manifest import MANIFEST_NAME, load_manifest_if_sealed
    from ..errors import PointsssError

    if not (cloud / MANIFEST_NAME).is_file():
        return None
    try:
        manifest = load_manifest_if_sealed(cloud)
        points = int(manifest["counts"]["points"])
        arrays = manifest["store"]["arrays"]
        size = sum(math.prod(int(n) for n in a["shape"]) *
                   (4 if a.get("encoding", "raw") != "raw" else np.dtype(a["dtype"]).itemsize)
                   for a in arrays.values())
        if "node_area" not in arrays:  # stores that rebuild the chunk trees at load
            size += int(manifest["counts"]["chunks"]) * int(manifest["counts"]["nodes_per_chunk"]) * NODE_BYTES
    except (PointsssError, OSError, ValueError, KeyError, TypeError):
        return None
    if points <= 0 or size <= 0:
        return None
    return points, size / points


def held_geometry(meshes: Any, levels: dict[str, int]) -> Geometry:
    """The triangles ``meshes`` (a scene's cages) hold once refined to ``levels`` (a mesh prim's path ->
    its subdivision level, 0 where absent): a placement of a prototype the scene reader has already
    seen at the same level adds its record and the world copies it may make, not its triangles."""
    g = Geometry()
    seen: set[tuple[int, int]] = set()
    for m in meshes:
        level = int(levels.get(str(m.info.get("source_prim", m.prim_path)), 0))
        n = len(m.triangles) * 4 ** level
        g.traced += n
        key = None if m.prototype is None else (int(m.prototype), level)
        if key is None or key not in seen:
            if key is not None:
                seen.add(key)
            g.held += n
            continue
        g.placements += 1
        if m.material is not None:
            g.copies += n
    return g


def _planned_points(cages: Any, camera: Any, settings: dict[str, Any]) -> tuple[int, Geometry]:
    """(points, geometry) the bake's density plan makes of the cages."""
    from ..bake.density import plan_density

    plan = plan_density(cages, camera, spacing=settings.get("spacing"),
                        samples_per_mfp=settings.get("samples_per_mfp"))
    levels = dict(plan.levels or {})
    if settings.get("subdiv_level") is not None:  # the bake's fixed level, for every subdivision mesh
        levels = dict.fromkeys(levels, int(settings["subdiv_level"]))
    geometry = held_geometry(cages.meshes, levels)
    points = 0.0
    for m in cages.sss_meshes:
        spacing = plan.spacing(m.group)
        points += float(m.triangle_areas().sum()) / (spacing * spacing)
    return int(math.ceil(points)), geometry


def estimate_memory(stage: Any, frame: float, camera: Any, tiles: tuple[int, int], settings: dict[str, Any],
                    cloud: str | os.PathLike[str] | None = None) -> MemoryEstimate:
    """The memory one task of the job needs (module docstring), for ``frame`` of the open ``stage``
    seen by ``camera`` (a pointsss Camera) and cut into ``tiles``; ``cloud``: where that frame's
    cloud would be (a resubmission reads its manifest)."""
    from ..scene import load_scene

    cages = load_scene(stage, frame, subdiv_level=0, cage_stats=True)  # the plan refines from the cage stats
    points, geometry = _planned_points(cages, camera, settings)
    bytes_per_point, source = DEFAULT_BYTES_PER_POINT, ""
    found = existing_cloud(Path(cloud)) if cloud is not None else None
    if found is not None:
        points, bytes_per_point = found
        source = str(cloud)
    width, height = camera.resolution
    cols, rows = tiles
    spp = int(settings.get("spp") or 1)
    shading = -(-width // cols) * -(-height // rows) * spp
    peak = max(task_bytes(geometry.held, points, bytes_per_point, shading, width * height, geometry).values())
    return MemoryEstimate(memory_mib=requirement_mib(peak), triangles=geometry.held, points=points,
                          bytes_per_point=bytes_per_point, shading_points=shading, pixels=width * height,
                          from_cloud=source, geometry=geometry)


__all__ = ["Geometry", "MemoryEstimate", "estimate_memory", "held_geometry", "requirement_mib", "task_bytes"]
