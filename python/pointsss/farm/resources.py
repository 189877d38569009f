"""What one farm task needs: the memory estimate a job is submitted with.

The estimate is made at submit time from what is known then, for the first
frame of the job:

    T  triangles the shot reads (the cages, times 4 per subdivision level the
       density plan chooses)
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

    bake     = BASE + 400 T + 7.0 B N
    evaluate = BASE + 500 T + 2.5 B N + 512 P
    assemble = BASE + 180 W H                 (every layer of the tiles and the frame)
    task     = max(bake, evaluate, assemble)
    memory requirement = HEADROOM x task, rounded up to a multiple of 64 MiB

BASE is the interpreter with USD, numpy and the core loaded (about 175 MB
measured). The coefficients were measured as the peak RSS of bake and tile
tasks of planes from 200 to 80 000 triangles and 6 400 to 640 000 points; a
test checks the requirement against the peak RSS of a small render: at least
the peak and at most 3 times it. HEADROOM (1.5) covers what the small shots
did not show (allocator slack, larger stages).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

MIB = 1 << 20
BASE_BYTES = 180 * MIB
BAKE_BYTES_PER_TRIANGLE = 400
TILE_BYTES_PER_TRIANGLE = 500
BAKE_CLOUD_FACTOR = 7.0
TILE_CLOUD_FACTOR = 2.5
BYTES_PER_SHADING_POINT = 512
ASSEMBLE_BYTES_PER_PIXEL = 180
DEFAULT_BYTES_PER_POINT = 48.0
# one chunk-tree node in memory: box, centroid and irradiance (3 float32 each), area, group
NODE_BYTES = 56
HEADROOM = 1.5
ROUND_MIB = 64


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

    @property
    def task_bytes(self) -> dict[str, float]:
        return task_bytes(self.triangles, self.points, self.bytes_per_point, self.shading_points, self.pixels)

    def line(self) -> str:
        """The one line submit prints."""
        source = f"the cloud {self.from_cloud}" if self.from_cloud else "the density plan"
        return (f"memory per task: {self.memory_mib} MiB estimated ({self.triangles:,} triangles, "
                f"{self.points:,} points at {self.bytes_per_point:.0f} B from {source}, "
                f"{self.shading_points:,} shading points per tile; --memory-mib overrides)")


def task_bytes(triangles: int, points: int, bytes_per_point: float, shading_points: int,
               pixels: int) -> dict[str, float]:
    """Bytes each kind of task peaks at, by the formula of this module."""
    cloud = bytes_per_point * points
    return {"bake": BASE_BYTES + BAKE_BYTES_PER_TRIANGLE * triangles + BAKE_CLOUD_FACTOR * cloud,
            "evaluate": BASE_BYTES + TILE_BYTES_PER_TRIANGLE * triangles + TILE_CLOUD_FACTOR * cloud
            + BYTES_PER_SHADING_POINT * shading_points,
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


def _planned_points(cages: Any, camera: Any, settings: dict[str, Any]) -> tuple[int, int]:
    """(points, triangles) the bake's density plan makes of the cages."""
    from ..bake.density import plan_density

    plan = plan_density(cages, camera, spacing=settings.get("spacing"),
                        samples_per_mfp=settings.get("samples_per_mfp"))
    levels = dict(plan.levels or {})
    triangles = 0
    for m in cages.meshes:
        level = int(levels.get(str(m.info.get("source_prim", m.prim_path)), 0))
        triangles += len(m.triangles) * 4 ** level
    points = 0.0
    for m in cages.sss_meshes:
        spacing = plan.spacing(m.group)
        points += float(m.triangle_areas().sum()) / (spacing * spacing)
    return int(math.ceil(points)), triangles


def estimate_memory(stage: Any, frame: float, camera: Any, tiles: tuple[int, int], settings: dict[str, Any],
                    cloud: str | os.PathLike[str] | None = None) -> MemoryEstimate:
    """The memory one task of the job needs (module docstring), for ``frame`` of the open ``stage``
    seen by ``camera`` (a pointsss Camera) and cut into ``tiles``; ``cloud``: where that frame's
    cloud would be (a resubmission reads its manifest)."""
    from ..scene import load_scene

    cages = load_scene(stage, frame, subdiv_level=0)
    points, triangles = _planned_points(cages, camera, settings)
    bytes_per_point, source = DEFAULT_BYTES_PER_POINT, ""
    found = existing_cloud(Path(cloud)) if cloud is not None else None
    if found is not None:
        points, bytes_per_point = found
        source = str(cloud)
    width, height = camera.resolution
    cols, rows = tiles
    spp = int(settings.get("spp") or 1)
    shading = -(-width // cols) * -(-height // rows) * spp
    peak = max(task_bytes(triangles, points, bytes_per_point, shading, width * height).values())
    return MemoryEstimate(memory_mib=requirement_mib(peak), triangles=triangles, points=points,
                          bytes_per_point=bytes_per_point, shading_points=shading, pixels=width * height,
                          from_cloud=source)


__all__ = ["MemoryEstimate", "estimate_memory", "requirement_mib", "task_bytes"]
