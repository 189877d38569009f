"""The shot job both farm writers describe: per frame, a bake, one evaluate
task per tile, and an assemble + report task."""

from __future__ import annotations

import json
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import InputError, NotFoundError
from ..limits import check, check_settings, parse_frames, parse_tiles

# Settings a task passes on, by the task that takes them.
BAKE_SETTINGS = ("spacing", "samples_per_mfp", "seed", "camera", "resolution")
TILE_SETTINGS = ("spp", "disk", "k", "disk_scale", "max_solid_angle", "camera", "resolution", "allow_stale_cloud",
                 "light_samples", "threads", "edge_samples")
_NAME_SAFE = re.compile(r"[^A-Za-z0-9_.-]+")


def compact_frames(frames: list[int]) -> str:
    """[1001, 1002, 1003, 1005] -> "1001-1003,1005" (OpenJD and OpenCue both read it)."""
    if not frames:
        raise InputError("no frames to submit")
    runs: list[tuple[int, int]] = []
    for f in sorted(set(frames)):
        if runs and f == runs[-1][1] + 1:
            runs[-1] = (runs[-1][0], f)
        else:
            runs.append((f, f))
    return ",".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs)


def safe_name(text: str) -> str:
    return _NAME_SAFE.sub("_", text).strip("_") or "pointsss"


@dataclass
class JobSpec:
    """One shot job. Paths are made absolute: the farm runs elsewhere."""

    stage: Path
    frames: list[int]
    tiles: tuple[int, int]
    output_dir: Path
    show: str = "pointsss"
    shot: str = ""
    python: str = field(default_factory=lambda: sys.executable)
    settings: dict[str, Any] = field(default_factory=dict)
    resume: bool = True
    priority: int = 50

    def __post_init__(self) -> None:
        stage_text = os.fspath(self.stage)
        if "://" not in stage_text:
            self.stage = Path(os.path.abspath(stage_text))
            if not self.stage.exists():
                raise NotFoundError(f"stage {stage_text} does not exist")
        self.output_dir = Path(os.path.abspath(os.fspath(self.output_dir)))
        if not self.frames:
            raise InputError("no frames to submit: pass --frames, e.g. 1001-1010")
        self.frames = parse_frames(list(self.frames))
        self.tiles = parse_tiles(self.tiles)
        self.priority = check("priority", self.priority)
        if not self.shot:
            self.shot = Path(stage_text).name.split(".")[0] or "shot"
        unknown = sorted(set(self.settings) - set(BAKE_SETTINGS) - set(TILE_SETTINGS))
        if unknown:
            raise InputError(f"unknown job setting(s) {', '.join(unknown)}")
        # numbers by the limits table; resolution and tiles are checked but passed on as given
        checked = {**check_settings(self.settings), **{k: v for k, v in self.settings.items()
                                                       if k in ("resolution", "tiles")}}
        self.settings = {k: (list(v) if isinstance(v, tuple) else v) for k, v in checked.items() if v is not None}

    def check_shot(self) -> None:
        """Open the stage and check, before a job is written, what every task will need: a mesh with
        a subsurface material, the camera, the resolution and the tiling against the image (pointsss.validate)."""
        from ..validate import check_shot

        check_shot(self.stage, [float(self.frames[0])], camera=self.settings.get("camera"),
                   resolution=self.settings.get("resolution"), tiles=self.tiles, settings=self.settings,
                   need_sss=True)

    @property
    def n_tiles(self) -> int:
        return self.tiles[0] * self.tiles[1]

    @property
    def frames_expr(self) -> str:
        return compact_frames(self.frames)

    @property
    def tiles_expr(self) -> str:
        return f"{self.tiles[0]}x{self.tiles[1]}"

    @property
    def tile_indices_expr(self) -> str:
        return "0" if self.n_tiles == 1 else f"0-{self.n_tiles - 1}"

    @property
    def name(self) -> str:
        """show_shot_frames, as farm users look a job up."""
        first, last = self.frames[0], self.frames[-1]
        span = f"{first}" if first == last else f"{first}-{last}"
        return f"{safe_name(self.show)}_{safe_name(self.shot)}_{span}_pointsss"

    @property
    def settings_json(self) -> str:
        return json.dumps(self.settings, sort_keys=True, separators=(",", ":"))

    def task_argv(self, kind: str, frame: str, tile: str | None = None) -> list[str]:
        """The command a task runs (after the interpreter), with this job's
        values and ``frame`` / ``tile`` as given (values or farm placeholders)."""
        return task_argv(kind, stage=str(self.stage), frame=frame, tiles=self.tiles_expr,
                         out_dir=str(self.output_dir), settings=self.settings_json,
                         resume="true" if self.resume else "false", tile=tile)


def task_argv(kind: str, *, stage: str, frame: str, tiles: str, out_dir: str, settings: str, resume: str,
              tile: str | None = None) -> list[str]:
    """``-m pointsss.farm.task KIND ...``: every value may be a farm placeholder."""
    argv = ["-m", "pointsss.farm.task", kind, "--stage", stage, "--frame", frame, "--tiles", tiles,
            "--out-dir", out_dir, "--settings", settings, f"--resume={resume}"]
    if tile is not None:
        argv += ["--tile", tile]
    return argv
