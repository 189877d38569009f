"""The limits of every number a user can give pointsss.

One table, ``LIMITS``, holds the allowed range of each number that reaches
pointsss from a user: the options of the ``pointsss`` command, the keyword
arguments of ``bake()``, ``evaluate_tile()``, ``render()`` and the farm
``JobSpec``, and the ``settings_json`` of the bake and evaluate services. The
CLI's argparse types, the library entry points and the services all check
against this table, so that a value out of range is refused with the same
one-line ``InputError`` (exit 2, gRPC INVALID_ARGUMENT) before anything is
allocated, whichever way it came in.

The bounds are sized so that memory stays bounded whatever is asked for:

- ``light_samples`` ≤ 4096: the bake lights 262 144 // light_samples points per
  call and the light model traces at most 2^17 rays per chunk, so memory does
  not grow with the value; time grows as light_samples × points.
- ``edge_samples`` ≤ 1024: the shadow-edge correction runs on batches of
  ``EDGE_SAMPLE_BATCH`` = 2^22 samples (points × edge_samples), about 1 GB.
- ``spp`` ≤ 1024, and pixels × spp of one tile ≤ ``MAX_TILE_SHADING_POINTS``
  = 2^27 shading points.
- ``k`` ≤ 1024 neighbours per shading point (the core allocates k per query).
- resolution ≤ 32 768 per side and ≤ 2^27 pixels: the assembled frame holds
  every layer of every pixel.
- tiles: each count ≥ 1, at most 65 536 tiles per frame, and never more columns
  (rows) than the image has pixels across (down): every tile has a pixel.
- frames: at most ``MAX_FRAMES`` = 100 000 per job, frame numbers within ±10^9.
- ``jobs`` ≤ 256 worker processes, ``cache_clouds`` ≤ 64 open clouds,
  ``max_request_mb`` < 2 GiB (gRPC's own limit on one message).
- spacing ≥ 1e-9 scene units (and the bake refuses a spacing that would make
  more than ``MAX_CLOUD_POINTS`` samples over the shot's SSS area).

``docs/farm.md`` lists the table for users; ``pointsss X --help`` shows each
option's default. A test walks every subcommand's parser and fails on a
numeric option without a limit here.
"""

from __future__ import annotations

import argparse
import math
import numbers
import re
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

from .errors import InputError

#: Points one cloud may hold (~4 GB at ~64 B/point); the bake refuses a density that would exceed it.
MAX_CLOUD_POINTS = 64_000_000
#: Frames one job or render may expand to; a typo like 1-1000000 fails here, not after a million bakes were queued.
MAX_FRAMES = 100_000
#: Tiles per frame.
MAX_TILES = 65_536
#: Pixels per image side, and per image.
MAX_RESOLUTION_SIDE = 32_768
MAX_PIXELS = 1 << 27
#: Shading points (pixels x spp) one tile may take.
MAX_TILE_SHADING_POINTS = 1 << 27
#: Shadow-edge samples (points x edge_samples) worked on at once: bounds the edge correction's arrays.
EDGE_SAMPLE_BATCH = 1 << 22
#: Values in one comma-separated sweep list (pointsss study).
MAX_LIST_VALUES = 64
#: Frame numbers (and time codes) pointsss accepts.
MAX_FRAME_NUMBER = 1_000_000_000
#: Seeds are 32-bit: 0 to SEED_SPAN - 1 (seeds derived from one wrap around).
SEED_SPAN = 1 << 32


@dataclass(frozen=True)
class Limit:
    """The allowed range of one number: ``kind`` (int or float) in [lo, hi]
    (``lo_open``: lo itself excluded). ``what`` names it for messages, ``why``
    says what the bound protects."""

    name: str
    kind: type
    lo: float
    hi: float
    what: str
    why: str = ""
    lo_open: bool = False
    option: str | None = None

    @property
    def flag(self) -> str:
        """The CLI spelling: ``--light-samples``."""
        return self.option or "--" + self.name.replace("_", "-")

    def _bound(self, v: float) -> str:
        if self.kind is int:
            return f"{int(v):,}"
        return f"{v:g}"

    def allowed(self) -> str:
        """``an integer from 1 to 4,096`` / ``a number above 0 and at most 12.57``."""
        noun = "an integer" if self.kind is int else "a number"
        if self.lo_open:
            return f"{noun} above {self._bound(self.lo)} and at most {self._bound(self.hi)}"
        return f"{noun} from {self._bound(self.lo)} to {self._bound(self.hi)}"

    def _refuse(self, label: str, shown: str, problem: str) -> InputError:
        head = f"{label} {shown}" if label else shown
        return InputError(f"{head} {problem} ({self.what}: {self.allowed()})")

    def check(self, value: Any, label: str | None = None) -> Any:
        """``value`` (a number, or text as typed) as ``kind`` when in range; InputError naming
        ``label`` (default: the setting's name; "" for none), the value and the range otherwise."""
        label = self.name if label is None else label
        shown = str(value) if isinstance(value, str) else repr(value)
        number = _to_number(value, self.kind)
        if number is None:
            noun = "an integer" if self.kind is int else "a number"
            raise self._refuse(label, repr(value) if isinstance(value, str) else shown, f"is not {noun}")
        if isinstance(number, float) and not math.isfinite(number):
            raise self._refuse(label, shown, "is not finite")
        below = number <= self.lo if self.lo_open else number < self.lo
        if below or number > self.hi:
            raise self._refuse(label, shown, "is out of range")
        return number


def _to_number(value: Any, kind: type) -> int | float | None:
    """int or float from a number or its text; None when it is neither (or a bool)."""
    if isinstance(value, bool):
        return None
    if isinstance(value, str):
        text = value.strip().replace("_", "")
        if kind is int:
            try:
                return int(text)
            except ValueError:
                pass
        try:
            value = float(text)
        except ValueError:
            return None
    if kind is int:
        if isinstance(value, numbers.Integral):
            return int(value)
        if isinstance(value, numbers.Real):
            f = float(value)
            if not math.isfinite(f):
                return f  # refused as not finite by the caller
            return int(f) if f.is_integer() else None
        return None
    if isinstance(value, numbers.Real):
        return float(value)
    return None


def _table(*limits: Limit) -> dict[str, Limit]:
    return {lim.name: lim for lim in limits}


FOUR_PI = 4.0 * math.pi

LIMITS: dict[str, Limit] = _table(
    # frames and time
    Limit("frame", float, -MAX_FRAME_NUMBER, MAX_FRAME_NUMBER, "the frame (USD time code)"),
    Limit("frame_count", int, 1, MAX_FRAMES, "the number of frames of one job",
          "each frame queues a bake and its tiles"),
    Limit("frame_step", int, 1, MAX_FRAME_NUMBER, "the step of a frame range A-BxSTEP"),
    # bake
    Limit("spacing", float, 1e-9, 1e9, "the sample spacing, in scene units",
          "the bake also refuses more than 64 M samples over the SSS area"),
    Limit("samples_per_mfp", float, 1e-3, 1e3, "samples per mean free path"),
    Limit("seed", int, 0, SEED_SPAN - 1, "the sampling seed"),
    Limit("light_samples", int, 1, 4096, "light samples per area or dome light and point",
          "time grows as light_samples x points; lighting runs in fixed-size batches"),
    Limit("subdiv_level", int, 0, 6, "the subdivision refinement level",
          "faces grow 4x per level (the reader also caps refined faces at 16 M)"),
    Limit("chunk_size", int, 16, 1 << 20, "points per cloud chunk"),
    Limit("leaf_size", int, 1, 1024, "points per tree leaf"),
    Limit("max_points", int, 1, MAX_CLOUD_POINTS, "the points of the preview"),
    # shading
    Limit("spp", int, 1, 1024, "camera samples per pixel",
          "pixels x spp of one tile must also stay within 2^27 shading points"),
    Limit("k", int, 1, 1024, "the neighbours that set the disk radius", "the core keeps k neighbours per query"),
    Limit("disk_scale", float, 1e-3, 1e3, "the disk scale (radius / distance to the k-th neighbour)"),
    Limit("max_solid_angle", float, 0.0, FOUR_PI, "the tree error criterion, in steradians", lo_open=True),
    Limit("max_error", float, 0.0, 1.0, "the tree error criterion's target, relative to the exitance"),
    Limit("edge_samples", int, 0, 1024, "light-model samples per shadow-edge disk (0: off)",
          "the correction works on batches of 2^22 samples"),
    Limit("edge_threshold", float, 0.0, 1.0, "the shadow-edge threshold"),
    Limit("edge_light_samples", int, 1, 64, "light directions per shadow-edge point",
          "with edge_samples they set the shadow rays per corrected point"),
    Limit("threads", int, 0, 1024, "threads (0: the CPUs allotted to the task)"),
    # image and tiling
    Limit("width", int, 1, MAX_RESOLUTION_SIDE, "the image width, in pixels"),
    Limit("height", int, 1, MAX_RESOLUTION_SIDE, "the image height, in pixels"),
    Limit("pixels", int, 1, MAX_PIXELS, "pixels per image, width x height",
          "the assembled frame holds every layer of every pixel"),
    Limit("tile_columns", int, 1, MAX_TILES, "the tile columns"),
    Limit("tile_rows", int, 1, MAX_TILES, "the tile rows"),
    Limit("tile_count", int, 1, MAX_TILES, "the tiles per frame (columns x rows)", "one task and one EXR per tile"),
    Limit("tile", int, 0, MAX_TILES - 1, "the tile index"),
    # local render and farm
    Limit("jobs", int, 1, 256, "worker processes", "each worker is a process with its own scene and cloud"),
    Limit("priority", int, 0, 10_000, "the OpenCue job priority"),
    Limit("cpus", int, 1, 1024, "the CPU cores (vCPUs) a farm task asks for"),
    Limit("memory_mib", int, 64, 16 << 20, "the memory a farm task asks for, in MiB"),
    Limit("frames_per_task", int, 1, 10_000, "frames one Open Job Description task runs"),
    Limit("timeout", int, 1, 7 * 86_400, "seconds a farm task may run before it is cancelled", option="--timeout"),
    Limit("cancel_grace", int, 1, 600, "seconds a cancelled task gets between the notice and the kill",
          "Open Job Description's notifyPeriodInSeconds is at most 600", option="--cancel-grace"),
    Limit("retries", int, 0, 100, "times OpenCue retries a failed frame"),
    # services
    Limit("port", int, 0, 65_535, "the TCP port (0: any free port)"),
    Limit("server_threads", int, 1, 256, "concurrent calls served", option="--threads"),
    Limit("cache_clouds", int, 1, 64, "clouds kept open", "each open cloud holds its tree in memory"),
    Limit("grace", float, 0.0, 3600.0, "seconds running calls may go on after SIGTERM", option="--grace"),
    Limit("max_request_mb", float, 0.0, 2047.0, "the largest request, in MB", "gRPC messages stay under 2 GiB",
          lo_open=True),
    # study
    Limit("reference_density", float, 1.0, 1000.0, "the reference density, times the base density"),
    Limit("reference_max_solid_angle", float, 0.0, FOUR_PI, "the reference's tree error criterion, in steradians",
          lo_open=True),
    Limit("density", float, 0.0, 1.0, "a density, as a fraction of the reference's", lo_open=True),
    Limit("list_values", int, 1, MAX_LIST_VALUES, "the values of one sweep list"),
)

def check(name: str, value: Any, label: str | None = None) -> Any:
    """``value`` checked against the limit ``name`` (see LIMITS)."""
    return LIMITS[name].check(value, label)


def check_optional(name: str, value: Any, label: str | None = None) -> Any:
    """Like check(), passing None through (a setting left at its default)."""
    return None if value is None else check(name, value, label)


# --------------------------------------------------------------------------- pairs, ranges, lists

def _pair(text: Any, what: str, example: str, label: str) -> tuple[Any, Any]:
    parts = list(text) if isinstance(text, (tuple, list)) else str(text).lower().replace("*", "x").split("x")
    if len(parts) != 2 or any(isinstance(p, bool) for p in parts) or \
            any(isinstance(p, str) and not p.strip() for p in parts):
        head = f"{label} {text!r}" if label else repr(text)
        raise InputError(f"{head} is not {what}, e.g. {example}")
    return parts[0], parts[1]


def _limited_pair(text: Any, label: str, form: str, example: str, limits: tuple[str, str],
                  parts: tuple[str, str]) -> tuple[str, int, int]:
    """(message prefix, first, second) of ``text`` parsed as ``form``, each by its entry of the table."""
    a, b = _pair(text, form, example, label)
    prefix = f"{label} {text!r}: " if label else f"{text!r}: "
    try:
        return prefix, LIMITS[limits[0]].check(a, parts[0]), LIMITS[limits[1]].check(b, parts[1])
    except InputError as err:
        raise InputError(prefix + str(err)) from None


def parse_resolution(text: Any, label: str = "resolution") -> tuple[int, int]:
    """``"1920x1080"`` (or a pair) -> (1920, 1080), within the width, height and pixels limits."""
    prefix, w, h = _limited_pair(text, label, "WIDTHxHEIGHT", "1920x1080", ("width", "height"), ("width", "height"))
    if w * h > MAX_PIXELS:
        raise InputError(f"{prefix}{w}x{h} is {w * h:,} pixels, more than an image may have ({MAX_PIXELS:,})")
    return w, h


def parse_tiles(text: Any, label: str = "tiles") -> tuple[int, int]:
    """``"4x2"`` (or a pair) -> (4 columns, 2 rows), within the tile limits."""
    prefix, c, r = _limited_pair(text, label, "COLUMNSxROWS", "4x2", ("tile_columns", "tile_rows"),
                                 ("columns", "rows"))
    if c * r > MAX_TILES:
        raise InputError(f"{prefix}{c}x{r} makes {c * r:,} tiles, more than a frame may have ({MAX_TILES:,})")
    return c, r


def check_tiling(tiles: tuple[int, int], resolution: tuple[int, int], *, spp: int = 1, tile: int | None = None,
                 camera: str = "") -> None:
    """Tiles against the image: every tile at least one pixel, the tile index in range, and no
    tile over MAX_TILE_SHADING_POINTS (pixels x spp)."""
    cols, rows = tiles
    width, height = resolution
    of = f" of {camera}" if camera else ""
    if cols > width or rows > height:
        raise InputError(f"tiles {cols}x{rows} do not fit the {width}x{height} image{of}: every tile needs at "
                         f"least one pixel, so at most {min(width, MAX_TILES)} columns and "
                         f"{min(height, MAX_TILES)} rows")
    if tile is not None and not 0 <= int(tile) < cols * rows:
        raise InputError(f"tile index {tile} is out of range: a {cols}x{rows} tiling has tiles 0 to {cols * rows - 1}")
    biggest = -(-width // cols) * -(-height // rows)
    if biggest * int(spp) > MAX_TILE_SHADING_POINTS:
        raise InputError(f"tiles {cols}x{rows} of the {width}x{height} image{of} at {spp} spp give up to "
                         f"{biggest * int(spp):,} shading points per tile, more than one tile may take "
                         f"({MAX_TILE_SHADING_POINTS:,}): use more tiles or fewer samples per pixel")


_RANGE = re.compile(r"^\s*(-?\d+)\s*(?:-\s*(-?\d+)\s*(?:[x:]\s*(\d+))?)?\s*$")


def _frame_number(value: Any, spec: Any = None) -> int:
    """A whole frame number within the frame limit (``spec``: the range it came from, for messages)."""
    prefix = "" if spec is None else f"frames {spec!r}: "
    try:
        f = LIMITS["frame"].check(value, "frame")
    except InputError as err:
        raise InputError(f"{prefix}{err}") from None
    if not float(f).is_integer():
        raise InputError(f"{prefix}frame {value!r} is not a whole frame number")
    return int(f)


def parse_frames(spec: str | int | list[int] | tuple[int, ...]) -> list[int]:
    """``"1001-1010"``, ``"1"``, ``"1,3,5-7"``, ``"1-9x2"`` (step) -> sorted unique frames,
    at most MAX_FRAMES of them, each within ±MAX_FRAME_NUMBER."""
    if isinstance(spec, bool):
        raise InputError(f"frames {spec!r} is not a frame range: use e.g. 1001-1010, 1 or 1,3,5-7")
    if isinstance(spec, numbers.Integral):
        return [_frame_number(spec, spec)]
    if isinstance(spec, (list, tuple)):
        if len(spec) > MAX_FRAMES:
            raise InputError(f"{len(spec)} frames given: one job takes at most {MAX_FRAMES:,}")
        return sorted({_frame_number(f, f) for f in spec})
    frames: set[int] = set()
    text = str(spec).strip()
    if not text:
        raise InputError("no frames given: use e.g. 1001-1010, 1 or 1,3,5-7")
    for part in text.split(","):
        m = _RANGE.match(part)
        if not m:
            raise InputError(f"frame range {part.strip()!r} (in {text!r}) is not A, A-B or A-BxSTEP")
        a = _frame_number(m.group(1), text)
        b = _frame_number(m.group(2), text) if m.group(2) is not None else a
        step = int(m.group(3)) if m.group(3) is not None else 1
        if b < a:
            raise InputError(f"frame range {part.strip()!r} ends before it starts")
        if step < 1:
            raise InputError(f"frame range {part.strip()!r} has step {step}: it must be at least 1")
        if (b - a) // step + 1 + len(frames) > MAX_FRAMES:
            raise InputError(f"frame range {text!r} expands to more than {MAX_FRAMES} frames")
        frames.update(range(a, b + 1, step))
    return sorted(frames)


def parse_number_list(text: str | Sequence[float] | None, name: str, label: str | None = None) -> list[float] | None:
    """``"1,0.5,1/4"`` -> [1.0, 0.5, 0.25], each value within the limit ``name``; None stays None."""
    if text is None:
        return None
    head = f"{name if label is None else label} {text!r}".strip()
    parts = [p.strip() for p in text.split(",")] if isinstance(text, str) else list(text)
    parts = [p for p in parts if not (isinstance(p, str) and not p)]
    if not parts:
        raise InputError(f"{head} lists no values")
    LIMITS["list_values"].check(len(parts), f"{head} lists {len(parts)} values, and")
    values = []
    for p in parts:
        v: Any = p
        if isinstance(p, str) and "/" in p:
            num, _, den = p.partition("/")
            try:
                v = float(num) / float(den)
            except (ValueError, ZeroDivisionError):
                raise InputError(f"{head}: {p!r} is not a number (use e.g. 1,0.5,0.25 or 1/12)") from None
        try:
            values.append(float(LIMITS[name].check(v, "")))
        except InputError as err:
            raise InputError(f"{head}: {err}") from None
    return values


# --------------------------------------------------------------------------- settings dicts

#: Settings (library keyword arguments, service settings_json keys) checked by check_settings.
SETTING_LIMITS = ("frame", "spacing", "samples_per_mfp", "seed", "light_samples", "subdiv_level", "chunk_size",
                  "leaf_size", "spp", "k", "disk_scale", "max_solid_angle", "max_error", "edge_samples", "edge_threshold", "edge_light_samples",
                  "threads", "jobs", "priority", "max_points", "tile")


#: the disk radius rules a tile's integrator takes (``disk_rule``, pointsss.integrator.ALPHA_RULES):
#: "channel", each channel's own radius from its mean free path; "scale", one radius for every channel
DISK_RULES = ("channel", "scale")


def check_disk_rule(value: Any, label: str = "disk_rule") -> str:
    """``value`` if it names a disk radius rule, else an InputError naming the choices."""
    if not isinstance(value, str) or value not in DISK_RULES:
        raise InputError(f"{label} {value!r} is not one of {', '.join(DISK_RULES)}")
    return value


def check_settings(settings: Mapping[str, Any], where: str = "") -> dict[str, Any]:
    """A copy of ``settings`` with every number checked (and converted) by the table;
    ``resolution`` and ``tiles`` parsed, ``disk_rule`` checked. None values are left as they are (defaults)."""
    out = dict(settings)
    prefix = f"{where} " if where else ""
    for key, value in settings.items():
        if value is None:
            continue
        if key in SETTING_LIMITS:
            out[key] = LIMITS[key].check(value, f"{prefix}{key}")
        elif key == "resolution":
            out[key] = parse_resolution(value, f"{prefix}resolution")
        elif key == "tiles":
            out[key] = parse_tiles(value, f"{prefix}tiles")
        elif key == "disk_rule":
            out[key] = check_disk_rule(value, f"{prefix}disk_rule")
    return out


# --------------------------------------------------------------------------- argparse types

class ArgType:
    """An argparse ``type=``: parses one option's text and checks it by the table. A bad
    value makes argparse print one line (``argument --spp: 0 is out of range: ...``) and exit 2."""

    def __init__(self, *names: str) -> None:
        self.limits = tuple(LIMITS[n] for n in names)
        self.__name__ = names[0]

    def parse(self, text: str) -> Any:
        return self.limits[0].check(text, "")

    def __call__(self, text: str) -> Any:
        try:
            return self.parse(text)
        except InputError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    def __repr__(self) -> str:
        return f"{type(self).__name__}({', '.join(lim.name for lim in self.limits)})"


class _Resolution(ArgType):
    """Checks WIDTHxHEIGHT, keeping the text (what the commands pass on)."""

    def __init__(self) -> None:
        super().__init__("width", "height", "pixels")
        self.__name__ = "resolution"

    def parse(self, text: str) -> str:
        parse_resolution(text, "")
        return text


class _Tiles(ArgType):
    def __init__(self) -> None:
        super().__init__("tile_columns", "tile_rows", "tile_count")
        self.__name__ = "tiles"

    def parse(self, text: str) -> tuple[int, int]:
        return parse_tiles(text, "")


class _Frames(ArgType):
    """Checks a frame range, keeping the text (what the commands pass on)."""

    def __init__(self) -> None:
        super().__init__("frame", "frame_count", "frame_step")
        self.__name__ = "frames"

    def parse(self, text: str) -> str:
        parse_frames(text)
        return text


class _WholeFrame(ArgType):
    def __init__(self) -> None:
        super().__init__("frame")

    def parse(self, text: str) -> int:
        return _frame_number(text)


class _NumberList(ArgType):
    """Checks a comma-separated list, keeping the text."""

    def __init__(self, name: str) -> None:
        super().__init__(name, "list_values")

    def parse(self, text: str) -> str:
        parse_number_list(text, self.limits[0].name, "")
        return text


def arg(name: str) -> ArgType:
    """The argparse type of the number ``name`` of the table."""
    return ArgType(name)


def resolution_arg() -> ArgType:
    return _Resolution()


def tiles_arg() -> ArgType:
    return _Tiles()


def frames_arg() -> ArgType:
    return _Frames()


def list_arg(name: str) -> ArgType:
    return _NumberList(name)


def whole_frame_arg() -> ArgType:
    """A whole frame number (the farm tasks' --frame)."""
    return _WholeFrame()


def table_rows(names: Iterable[str] | None = None) -> list[tuple[str, str, str]]:
    """(option, allowed, what) for docs and ``--help`` texts."""
    return [(LIMITS[n].flag, LIMITS[n].allowed(), LIMITS[n].what) for n in (names or LIMITS)]


__all__ = ["ArgType", "EDGE_SAMPLE_BATCH", "LIMITS", "Limit", "MAX_CLOUD_POINTS", "MAX_FRAMES", "MAX_PIXELS",
           "MAX_RESOLUTION_SIDE", "MAX_TILES", "MAX_TILE_SHADING_POINTS", "arg", "check", "check_optional",
           "check_settings", "check_tiling", "frames_arg", "list_arg", "parse_frames", "parse_number_list",
           "parse_resolution", "parse_tiles", "resolution_arg", "table_rows", "tiles_arg", "whole_frame_arg"]
