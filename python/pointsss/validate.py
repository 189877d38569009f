"""Check a shot job before any work is done.

    check_shot(stage, frames, camera=, resolution=, tiles=, settings=)   numbers, stage, camera, image, tiling
    check_output_dir(path, what) / check_output_file(path, what)         outputs that can be written

``render()``, ``bake()``, ``evaluate_tile()`` and the farm submit path call
``check_shot`` first, so that a mistyped camera, resolution, tiling, spp, frame
range or integrator setting fails in about a second, with one line naming it,
before a bake has run, a process pool has started or a farm job was written.
The numbers are checked by the table of ``pointsss.limits``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from .errors import InputError, OutputError, StageError
from .limits import check, check_settings, check_tiling, parse_resolution, parse_tiles

#: Purposes searched for SSS meshes when none are given (as the bake's default).
DEFAULT_PURPOSES = ("default", "render")


@dataclass
class ShotCheck:
    """What check_shot found: the open stage, the frames, the camera at the first frame
    (None when not needed and not given), the tiling and the checked settings."""

    stage: Any
    frames: list[float]
    camera: Any = None
    tiles: tuple[int, int] | None = None
    settings: dict[str, Any] = field(default_factory=dict)
    sss_prim: str | None = None

    @property
    def resolution(self) -> tuple[int, int] | None:
        return tuple(self.camera.resolution) if self.camera is not None else None  # type: ignore[return-value]


def _frame_text(frame: float) -> str:
    return str(int(frame)) if float(frame).is_integer() else f"{frame:g}"


def _camera(stage: Any, time: float, camera: str | None, resolution: tuple[int, int] | None,
            need_camera: bool) -> Any:
    """The render camera; with ``need_camera=False`` None when the stage names none, but a camera
    that is given must still exist and be a UsdGeom.Camera."""
    from .scene.camera import resolve_camera

    try:
        return resolve_camera(stage, time, camera, resolution)
    except InputError:
        if need_camera:
            raise
        if camera is not None:
            # a camera without a resolution (the bake culls with the aperture's aspect): the prim must still be right
            resolve_camera(stage, time, camera, (1, 1))
        return None


def find_sss_mesh(stage: Any, time: float, purposes: Sequence[str] = DEFAULT_PURPOSES) -> str | None:
    """The path of the first mesh with a subsurface material bound (of those purposes), or None.

    Reads material bindings only, no geometry: a quick look before a job, not the bake's
    full reading (which also drops invisible and degenerate meshes)."""
    from pxr import Usd, UsdGeom

    from .scene.materials import MaterialCache

    cache = MaterialCache(time, float(UsdGeom.GetStageMetersPerUnit(stage)))
    for prim in Usd.PrimRange.Stage(stage, Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)):
        if not prim.IsA(UsdGeom.Mesh):
            continue
        if str(UsdGeom.Imageable(prim).ComputePurpose()) not in purposes:
            continue
        material, _ = cache.for_prim(prim)
        if material is not None:
            return str(prim.GetPath())
    return None


def check_shot(stage: Any, frames: Sequence[float], *, camera: str | None = None, resolution: Any = None,
               tiles: Any = None, tile_index: int | None = None, settings: dict[str, Any] | None = None,
               variants: dict[str, str] | None = None, purposes: Sequence[str] | None = None,
               need_camera: bool = True, need_sss: bool = False) -> ShotCheck:
    """Check a job on ``stage`` (a path or an open Usd.Stage) before any work.

    Numbers in ``settings`` (spp, k, light_samples, ...), ``resolution`` and ``tiles``
    by the limits table; the frames; the camera at the first frame (it must exist and be a
    camera; with ``need_camera`` the camera and the resolution must be known, from the
    arguments or the stage's render settings); the tiling against the image (every tile a
    pixel, ``tile_index`` in range, no tile over the shading-point limit); with ``need_sss``
    a mesh with a subsurface material. Raises InputError, NotFoundError or StageError.
    """
    from .scene import open_stage

    checked = check_settings(settings or {})
    res = parse_resolution(resolution) if resolution is not None else None
    grid = parse_tiles(tiles) if tiles is not None else None
    frame_list = [float(check("frame", f)) for f in frames]
    if not frame_list:
        raise InputError("no frames given: use e.g. 1001-1010, 1 or 1,3,5-7")
    if tile_index is not None:
        check("tile", tile_index, "tile index")
    if isinstance(stage, (str, os.PathLike)):
        stage = open_stage(os.fspath(stage), variants=variants)
    first = frame_list[0]
    cam = _camera(stage, first, camera, res, need_camera)
    if cam is not None and grid is not None:
        check_tiling(grid, tuple(cam.resolution), spp=int(checked.get("spp") or 1), tile=tile_index,
                     camera=cam.path)
    sss = None
    if need_sss:
        wanted = tuple(purposes) if purposes else DEFAULT_PURPOSES
        sss = find_sss_mesh(stage, first, wanted)
        if sss is None:
            name = stage.GetRootLayer().identifier
            raise StageError(f"stage {name!r} has no mesh with a subsurface material bound at frame "
                             f"{_frame_text(first)} (purposes {', '.join(wanted)}): nothing to bake (bind a "
                             "material with subsurface > 0, or check purpose and variants)")
    return ShotCheck(stage=stage, frames=frame_list, camera=cam, tiles=grid, settings=checked, sss_prim=sss)


# --------------------------------------------------------------------------- outputs

def _nearest_existing(path: Path) -> Path:
    probe = path
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    return probe


def _writable(target: Path, probe: Path, what: str) -> None:
    if not probe.is_dir():
        raise OutputError(f"cannot write {what} {target}: {probe} is a file, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise OutputError(f"cannot write {what} {target}: {probe} is not writable (permission denied or a "
                          "read-only file system)")


def check_output_dir(path: str | os.PathLike[str], what: str = "output folder", *, inside: bool = True) -> Path:
    """A folder pointsss is about to write: OutputError when it is an existing file, or when
    the folder (``inside``: files go into it) or the nearest existing folder above it (where
    it will be created, or renamed into place) cannot be written."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{what} {p} is a file, not a folder: remove it or pass another path")
    start = p if (inside and p.is_dir()) else (p.parent if str(p.parent) else Path("."))
    _writable(p, _nearest_existing(start.absolute()), what)
    return p


def check_output_file(path: str | os.PathLike[str], what: str = "output") -> Path:
    """A file pointsss is about to write: OutputError when it is a folder, or its folder cannot be written."""
    p = Path(path)
    if p.is_dir():
        raise OutputError(f"{what} {p} is a folder, not a file: pass a file path")
    parent = p.parent if str(p.parent) else Path(".")
    _writable(p, _nearest_existing(parent.absolute()), what)
    return p


__all__ = ["ShotCheck", "check_output_dir", "check_output_file", "check_shot", "find_sss_mesh"]
