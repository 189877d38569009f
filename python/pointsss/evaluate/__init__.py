"""Evaluation: camera rays, tile shading, EXR writing, assembly and the local render.

    evaluate_tile(stage_path, frame, cloud_path, tile_index, tiles, out, ...) -> Stats.1 dict
    assemble(tile_paths, out) -> Stats.1 dict
    render(stage_path, frames, out_dir, *, tiles=(2, 2), ...) -> list of frame paths
"""

from __future__ import annotations

from .assemble import AssembleError, assemble
from .exr import CHANNELS, ExrImage, read_exr, write_exr
from .render import frame_path, parse_frames, render
from .tile import check_cloud_matches, evaluate_tile, stats_path_for

__all__ = ["AssembleError", "CHANNELS", "ExrImage", "assemble", "check_cloud_matches", "evaluate_tile",
           "frame_path", "parse_frames", "read_exr", "render", "stats_path_for", "write_exr"]
