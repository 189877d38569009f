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
from ..limits import check, check_optional, check_settings, parse_frames, parse_tiles
from ..naming import check_pattern, shot_name

# Settings a task passes on, by the task that takes them (pointsss.bake.bake, pointsss.evaluate.evaluate_tile);
# the evaluation reads the variants, purposes and subdivision of the bake from its cloud.
BAKE_SETTINGS = ("spacing", "samples_per_mfp", "seed", "camera", "resolution", "variants", "purposes",
                 "subdiv_level", "light_samples", "cull", "camera_cap", "strict_geometry", "sampling_method")
TILE_SETTINGS = ("spp", "disk", "k", "disk_scale", "max_solid_angle", "max_error", "camera", "resolution", "allow_stale_cloud",
                 "light_samples", "threads", "edge_samples", "half", "compression", "disk_rule")
#: OpenJD's standard host attributes the job may ask for, and their values.
OS_FAMILIES = ("linux", "windows", "macos")
CPU_ARCHS = ("x86_64", "arm64")
_NAME_SAFE = re.compile(r"[^A-Za-z0-9_.-]+")
_NAME_SAFE_FULL = re.compile(r"^[A-Za-z0-9_.-]{1,128}$")


PURPOSES = ("default", "render", "proxy", "guide")
#: the bake's surface samplers (pointsss.bake.sampling.METHODS)
SAMPLING_METHODS = ("stratified", "elimination")
_FLAG_SETTINGS = ("cull", "camera_cap", "strict_geometry", "disk", "allow_stale_cloud", "half")


def check_scene_settings(settings: dict[str, Any], where: str = "job setting") -> None:
    """The settings the limits table has no row for: variants (SET -> NAME), purposes and the flags."""
    variants = settings.get("variants")
    if variants is not None:
        if not isinstance(variants, dict) or not all(isinstance(k, str) and k and isinstance(v, str) and v
                                                     for k, v in variants.items()):
            raise InputError(f"{where} variants must map variant sets to names (SET=NAME), got {variants!r}")
    purposes = settings.get("purposes")
    if purposes is not None:
        if isinstance(purposes, str) or not isinstance(purposes, (list, tuple)) or not purposes:
            raise InputError(f"{where} purposes must be a list of {', '.join(PURPOSES)}, got {purposes!r}")
        bad = [p for p in purposes if p not in PURPOSES]
        if bad:
            raise InputError(f"{where} purposes: {bad[0]!r} is not one of {', '.join(PURPOSES)}")
    sampling = settings.get("sampling_method")
    if sampling is not None and sampling not in SAMPLING_METHODS:
        raise InputError(f"{where} sampling_method must be one of {', '.join(SAMPLING_METHODS)}, got {sampling!r}")
    for name in _FLAG_SETTINGS:
        value = settings.get(name)
        if value is not None and not isinstance(value, bool):
            raise InputError(f"{where} {name} must be true or false, got {value!r}")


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


def _default_user() -> str:
    """$USER, else the login name of this process."""
    import getpass

    try:
        return os.environ.get("USER") or getpass.getuser()
    except (KeyError, OSError):
        return "pointsss"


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
    #: the frame file name (pointsss.naming), canonical
    frame_pattern: str | None = None
    #: resources and farm behaviour (docs/farm.md): None leaves a requirement out
    cpus: int | None = None
    memory_mib: int | None = None
    os_family: str | None = None
    cpu_arch: str | None = None
    frames_per_task: int = 1
    timeout_s: int = 86_400
    cancel_grace_s: int = 120
    retries: int = 2
    tags: list[str] = field(default_factory=list)
    service: str = "shell"
    facility: str = "local"
    user: str = field(default_factory=lambda: _default_user())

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
        self.shot = shot_name(stage_text, self.shot)
        self.frame_pattern = check_pattern(self.frame_pattern)
        self.cpus = check_optional("cpus", self.cpus)
        self.memory_mib = check_optional("memory_mib", self.memory_mib)
        self.frames_per_task = check("frames_per_task", self.frames_per_task)
        self.timeout_s = check("timeout", self.timeout_s)
        self.cancel_grace_s = check("cancel_grace", self.cancel_grace_s)
        self.retries = check("retries", self.retries)
        if self.os_family is not None and self.os_family not in OS_FAMILIES:
            raise InputError(f"OS family {self.os_family!r} is not one of {', '.join(OS_FAMILIES)}")
        if self.cpu_arch is not None and self.cpu_arch not in CPU_ARCHS:
            raise InputError(f"CPU architecture {self.cpu_arch!r} is not one of {', '.join(CPU_ARCHS)}")
        for what, value in (("user", self.user), ("service", self.service), ("facility", self.facility), *(("tag", t) for t in self.tags)):
            if not value or not _NAME_SAFE_FULL.match(str(value)):
                raise InputError(f"{what} {value!r} must be letters, digits, '_', '.' or '-' (as OpenCue names are)")
        unknown = sorted(set(self.settings) - set(BAKE_SETTINGS) - set(TILE_SETTINGS))
        if unknown:
            raise InputError(f"unknown job setting(s) {', '.join(unknown)}")
        check_scene_settings(self.settings)
        # numbers by the limits table; resolution and tiles are checked but passed on as given
        checked = {**check_settings(self.settings), **{k: v for k, v in self.settings.items()
                                                       if k in ("resolution", "tiles")}}
        self.settings = {k: (list(v) if isinstance(v, tuple) else v) for k, v in checked.items() if v is not None}

    def check_shot(self) -> Any:
        """Open the stage and check, before a job is written, what every task will need: a mesh with
        a subsurface material, the camera, the resolution and the tiling against the image (pointsss.validate)."""
        from ..validate import check_shot

        return check_shot(self.stage, [float(self.frames[0])], camera=self.settings.get("camera"),
                          resolution=self.settings.get("resolution"), tiles=self.tiles, settings=self.settings,
                          variants=self.settings.get("variants"), purposes=self.settings.get("purposes"),
                          need_sss=True)

    def estimate_memory(self, shot: Any) -> Any:
        """The memory estimate of one task (pointsss.farm.resources) from check_shot's result; it
        becomes the memory requirement unless ``memory_mib`` was given."""
        from ..resume import Layout
        from .resources import estimate_memory

        bake_keys = {k: v for k, v in self.settings.items() if k in ("spacing", "samples_per_mfp", "spp", "subdiv_level")}
        estimate = estimate_memory(shot.stage, float(self.frames[0]), shot.camera, self.tiles, bake_keys,
                                   cloud=Layout(self.output_dir, str(self.stage), self.frames[0]).cloud)
        if self.memory_mib is None:
            self.memory_mib = estimate.memory_mib
        return estimate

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
    def span(self) -> str:
        """first-last frame (no commas: farm job names)."""
        first, last = self.frames[0], self.frames[-1]
        return f"{first}" if first == last else f"{first}-{last}"

    @property
    def name(self) -> str:
        """show_shot_first-last_pointsss, as farm users look a job up."""
        return f"{safe_name(self.show)}_{safe_name(self.shot)}_{self.span}_pointsss"

    @property
    def settings_json(self) -> str:
        return json.dumps(self.settings, sort_keys=True, separators=(",", ":"))

    def task_argv(self, kind: str, frame: str, tile: str | None = None) -> list[str]:
        """The command a task runs (after the interpreter), with this job's
        values and ``frame`` / ``tile`` as given (values or farm placeholders)."""
        return task_argv(kind, stage=str(self.stage), frame=frame, tiles=self.tiles_expr,
                         out_dir=str(self.output_dir), settings=self.settings_json,
                         resume="true" if self.resume else "false", tile=tile, shot=self.shot,
                         frame_pattern=self.frame_pattern)


def task_argv(kind: str, *, stage: str, frame: str, tiles: str, out_dir: str, settings: str, resume: str,
              tile: str | None = None, shot: str | None = None, frame_pattern: str | None = None) -> list[str]:
    """``-m pointsss.farm.task KIND ...``: every value may be a farm placeholder. The assembly
    also gets the frame's name (``shot``, ``frame_pattern``)."""
    argv = ["-m", "pointsss.farm.task", kind, "--stage", stage, "--frame", frame, "--tiles", tiles,
            "--out-dir", out_dir, "--settings", settings, f"--resume={resume}"]
    if tile is not None:
        argv += ["--tile", tile]
    if kind == "assemble":
        if shot is not None:
            argv += ["--shot", shot]
        if frame_pattern is not None:
            argv += ["--frame-pattern", frame_pattern]
    return argv


def recorded_output_dir(job_dir: str | os.PathLike[str]) -> Path | None:
    """The output folder a job folder's files name: params.json's OutputDir (Open Job Description) or
    the --out-dir of job.xml's commands (OpenCue); None when ``job_dir`` holds neither."""
    import shlex
    import xml.etree.ElementTree as ET

    base = Path(job_dir)
    params = base / "params.json"
    if params.is_file():
        try:
            value = json.loads(params.read_text()).get("OutputDir")
        except (OSError, ValueError, AttributeError):
            value = None
        if isinstance(value, str) and value:
            return Path(value)
    spec = base / "job.xml"
    if spec.is_file():
        try:
            cmd = ET.parse(spec).getroot().findtext(".//layer/cmd") or ""
            argv = shlex.split(cmd)
        except (OSError, ET.ParseError, ValueError):
            return None
        if "--out-dir" in argv[:-1]:
            return Path(argv[argv.index("--out-dir") + 1])
    return None
