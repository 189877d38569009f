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

    The scene reader hands out a similarity placement of a prototype as a PlacedMesh (below), whose
    ``points`` and ``normals`` are made from the prototype's when first asked for; code that reads
    every mesh (bounds, vertex counts, the ray scene) uses ``n_points``, ``world_points()``,
    ``points_at`` and ``normals_at`` so as not to make and keep them.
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
        p = np.asarray(self.world_points())[self.triangles]
        return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)

    @property
    def n_points(self) -> int:
        """The mesh's vertex count (without making world points where they are made on demand)."""
        return int(len(self.points))

    @property
    def has_normals(self) -> bool:
        return self.normals is not None

    def world_points(self) -> np.ndarray:
        """The world points (PlacedMesh makes them for the caller without keeping them)."""
        return self.points

    def points_at(self, vertices: np.ndarray) -> np.ndarray:
        """The world points of the vertices ``vertices`` (any shape of indices; PlacedMesh places only those)."""
        return np.asarray(self.points)[vertices]

    def normals_at(self, triangles: np.ndarray) -> np.ndarray:
        """The world corner normals (…,3,3) of the triangles ``triangles`` (PlacedMesh turns only those)."""
        return np.asarray(self.normals)[triangles]

    def world_normals(self) -> np.ndarray | None:
        """The world corner normals (PlacedMesh makes them for the caller without keeping them)."""
        return self.normals

    @property
    def is_placement(self) -> bool:
        """Whether this mesh places a shared prototype (its world arrays follow from the prototype's)."""
        return self.prototype is not None and self.local_points is not None and self.transform is not None


def place_points(local_points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """A prototype's local points (V,3) placed by a USD (row-vector) 4×4 matrix, float64."""
    m = np.asarray(transform, dtype=np.float64).reshape(4, 4)
    return np.asarray(local_points, dtype=np.float64) @ m[:3, :3] + m[3, :3]


def placed_bounds(local_points: np.ndarray, transform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World bounds (lo, hi) of place_points(local_points, transform), the same bits, without placing
    every point through BLAS: a cheap product (einsum, within a few ulps of BLAS's) finds the points
    that can be extreme, and only those are placed exactly."""
    local = np.asarray(local_points, dtype=np.float64)
    m = np.asarray(transform, dtype=np.float64).reshape(4, 4)
    approx = np.einsum("ij,jk->ik", local, m[:3, :3]) + m[3, :3]
    # both products are within 3 roundings of the exact sum: 16 ulps of its largest possible term
    scale = np.abs(local).max(axis=0, initial=0.0) @ np.abs(m[:3, :3]) + np.abs(m[3, :3])
    tol = 16.0 * np.finfo(np.float64).eps * scale
    lo_a, hi_a = approx.min(axis=0), approx.max(axis=0)
    near = ((approx <= lo_a + 2.0 * tol) | (approx >= hi_a - 2.0 * tol)).any(axis=1)
    exact = place_points(local[near], m)
    return exact.min(axis=0), exact.max(axis=0)


def placement_rotation(transform: np.ndarray) -> np.ndarray:
    """The orthogonal part of a similarity placement (its 3×3 over its scale, float32): what turns a
    prototype's unit normals into the placement's, keeping them unit."""
    a = np.asarray(transform, dtype=np.float64).reshape(4, 4)[:3, :3]
    det = float(np.linalg.det(a))
    return (a / (abs(det) ** (1.0 / 3.0))).astype(np.float32)


def place_normals(local_normals: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """A prototype's unit corner normals (T,3,3) float32, in the corner order of the placement's
    triangles, turned by a similarity placement: the placement's corner normals, float32."""
    n = np.asarray(local_normals)
    return (n.reshape(-1, 3) @ placement_rotation(transform)).reshape(n.shape)


class SharedArray:
    """One array shared by every placement of a prototype, made on first use by ``make()`` and kept."""

    __slots__ = ("_make", "_value")

    def __init__(self, make: Any) -> None:
        self._make, self._value = make, None

    def get(self) -> np.ndarray:
        if self._value is None:
            self._value = self._make()
            self._make = None
        return self._value


class PlacedMesh(MeshInstance):
    """A placement of a shared prototype by a similarity transform (rotation, uniform scale, mirror,
    translation): it holds the prototype's arrays (``local_points``, ``triangles`` and
    ``local_normals``, the unit corner normals in the placement's corner order, or None) and its
    ``transform``; its world ``points`` and ``normals`` are made from them when first asked for,
    and kept. A shot's placements nobody looks at closely (the occluders, which only rays see, and
    the ray scene takes as instances) never hold world copies: memory goes with the prototypes,
    not with the instances. The world arrays are the ones the scene reader made before (the same
    expressions), so that frames do not change."""

    def __init__(self, *, local_normals: np.ndarray | SharedArray | None, **kwargs: Any) -> None:
        kwargs.setdefault("points", None)
        kwargs.setdefault("normals", None)
        super().__init__(**kwargs)
        self.__dict__["_local_normals"] = local_normals

    @property  # type: ignore[override]
    def points(self) -> np.ndarray:
        return self._world("points", keep=True)

    @points.setter
    def points(self, value: Any) -> None:
        self.__dict__["_points"] = value

    @property
    def local_normals(self) -> np.ndarray | None:
        n = self.__dict__.get("_local_normals")
        return n.get() if isinstance(n, SharedArray) else n

    @property  # type: ignore[override]
    def normals(self) -> np.ndarray | None:
        return self._world("normals", keep=True)

    @normals.setter
    def normals(self, value: Any) -> None:
        self.__dict__["_normals"] = value

    @property
    def has_normals(self) -> bool:
        return self.__dict__.get("_normals") is not None or self.__dict__.get("_local_normals") is not None

    @property
    def n_points(self) -> int:
        return int(len(self.local_points))

    def _world(self, name: str, *, keep: bool) -> np.ndarray | None:
        """The world ``points`` or ``normals``: the ones kept, or else the prototype's placed by ``transform``
        (and kept when ``keep``); normals are None where the prototype has none."""
        kept = self.__dict__.get(f"_{name}")
        if kept is not None:
            return kept
        if name == "points":
            made = place_points(self.local_points, self.transform)
        elif self.__dict__.get("_local_normals") is not None:
            made = place_normals(self.local_normals, self.transform)
        else:
            return None
        if keep:
            self.__dict__[f"_{name}"] = made
        return made

    def world_points(self) -> np.ndarray:
        """The world points, made for the caller without keeping them (when they are not kept already)."""
        return self._world("points", keep=False)

    def world_normals(self) -> np.ndarray | None:
        """The world corner normals, made for the caller without keeping them (when not kept already)."""
        return self._world("normals", keep=False)

    def points_at(self, vertices: np.ndarray) -> np.ndarray:
        if self.__dict__.get("_points") is not None:
            return self.__dict__["_points"][vertices]
        v = np.asarray(vertices)
        return place_points(np.asarray(self.local_points)[v.reshape(-1)], self.transform).reshape(v.shape + (3,))

    def normals_at(self, triangles: np.ndarray) -> np.ndarray:
        if self.__dict__.get("_normals") is not None or self.local_normals is None:
            return np.asarray(self.normals)[triangles]
        return place_normals(np.asarray(self.local_normals)[triangles], self.transform)

    @property
    def world_arrays_made(self) -> bool:
        """Whether this placement holds world copies of its points (for tests and memory records)."""
        return self.__dict__.get("_points") is not None
