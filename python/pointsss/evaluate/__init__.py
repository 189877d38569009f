"""Evaluation: camera rays, tile shading, EXR writing and assembly.

    evaluate_tile(stage_path, frame, cloud_path, tile_index, tiles, out, ...) -> Stats.1 dict
    assemble(tile_paths, out) -> Stats.1 dict

The render of a whole shot (bake, tiles, assembly over frames) is
``pointsss.shot.render``, above this package.
"""

from __future__ import annotations

from .assemble import AssembleError, assemble
from .exr import CHANNELS, ExrImage, read_exr, write_exr
from .tile import check_cloud_matches, evaluate_tile, stats_path_for

__all__ = ["AssembleError", "CHANNELS", "ExrImage", "assemble", "check_cloud_matches", "evaluate_tile", "read_exr",
           "stats_path_for", "write_exr"]
