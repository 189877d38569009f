"""The triangle mesh that the scene reader hands to lighting, sampling and rays."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class MeshInstance:
    """One mesh in world space at one time code, triangulated.

    prim_path: the mesh prim; for a native instance the instance proxy path,
        for a point-instancer instance "<instancer path>[<index>]/<proto path>".
    points: (V,3) float64 world positions, scene units.
    triangles: (T,3) int32 indices into points, counter-clockwise seen from the
        front side (the prim's ``orientation`` already applied).
    normals: (T,3,3) float32 unit world normals per triangle corner, front side.
    material: an SSS material description (pointsss.scene.materials.SSSMaterial)
        or None for geometry that only occludes.
    group: scatter group; SSS meshes with the same group scatter into each other.
    prototype: for a placement of a mesh shared by several (native instances of
        one prototype, PointInstancer instances), an id (an int within the scene)
        shared by every mesh with the same ``triangles`` over the same
        ``local_points``; None for a mesh of its own.
    local_points: (V,3) float64 the prototype's points in its own space (one
        array shared by its placements), or None.
    transform: (4,4) float64 local-to-world row-vector matrix (USD's
        convention: ``points = local_points @ transform[:3, :3] +
        transform[3, :3]``), or None.
    st: (T,3,2) float32 texture coordinates (primvars:st) per triangle corner, or None.
    """

    prim_path: str
    points: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray
    material: Any | None = None
    group: str = ""
    purpose: str = "default"
    info: dict[str, Any] = field(default_factory=dict)
    prototype: int | None = None
    local_points: np.ndarray | None = None
    transform: np.ndarray | None = None
    st: np.ndarray | None = None

    @property
    def is_sss(self) -> bool:
        return self.material is not None

    def triangle_areas(self) -> np.ndarray:
        p = self.points[self.triangles]
        return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
