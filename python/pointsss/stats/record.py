"""Recording what a task cost: wall and CPU time per phase, memory, disk, counts.

A bake, a tile, an assembly and a whole frame each produce one Stats.1 record
(schemas/stats.schema.json), written as JSON next to their outputs.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import resource
import sys
import time
from pathlib import Path
from typing import Any, Iterator

from ..atomic import write_bytes_atomic
from ..errors import CloudError, InputError, NotFoundError
from ..outputs import STATS
from ..schema import validate


def peak_rss_bytes() -> int:
    """Peak resident set size of this process so far, in bytes.

    Linux's VmHWM is this process's own high-water mark; ``ru_maxrss`` is not
    (a child started by fork+exec inherits its parent's), so it is only the
    fallback where /proc is absent.
    """
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(kib) * (1 if sys.platform == "darwin" else 1024)


_startup_booked = False


def book_process_startup() -> None:
    """Called by a command-line entry point (the ``pointsss`` command, a farm task): the next
    record that asks for process_startup() gets this process's start-up time as a phase."""
    global _startup_booked
    _startup_booked = True


def process_startup() -> tuple[float, float] | None:
    """(wall, CPU) seconds from this process's start until now (interpreter start,
    imports, argument parsing: what a task costs before its work begins), once
    after book_process_startup(); None otherwise, so that a long-lived process
    (a service, a render pool worker) books no start-up into its tiles."""
    global _startup_booked
    if not _startup_booked:
        return None
    _startup_booked = False
    try:
        import psutil

        wall = max(0.0, time.time() - psutil.Process().create_time())
    except Exception:  # noqa: BLE001 - no process table: no start-up phase
        return None
    return wall, time.process_time()


def versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out: dict[str, str] = {}
    for dist in ("pointsss", "usd-core", "numpy", "zarr", "OpenImageIO"):
        with contextlib.suppress(PackageNotFoundError):
            out[dist] = version(dist)
    with contextlib.suppress(ImportError):  # the Embree library the core's ray scene was built with
        from pointsss import _core

        out["embree"] = _core.embree_version()
    out["python"] = sys.version.split()[0]
    return out


class PhaseTimer:
    """Accumulates wall and CPU seconds per named phase.

    CPU time is the process's (all threads), so a phase that runs native
    threads shows cpu_s > wall_s.
    """

    def __init__(self) -> None:
        self.phases: dict[str, dict[str, float]] = {}

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        wall0, cpu0 = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - wall0, time.process_time() - cpu0)

    def add(self, name: str, wall_s: float, cpu_s: float) -> None:
        entry = self.phases.setdefault(name, {"wall_s": 0.0, "cpu_s": 0.0})
        entry["wall_s"] += max(0.0, wall_s)
        entry["cpu_s"] += max(0.0, cpu_s)

    def wall(self, name: str) -> float:
        return self.phases.get(name, {}).get("wall_s", 0.0)


class StatsRecorder:
    """Builds one Stats.1 record for a task."""

    def __init__(self, kind: str, stage: str, frame: float, *, shot: str | None = None,
                 tile: dict[str, Any] | None = None, settings: dict[str, Any] | None = None) -> None:
        self.timer = PhaseTimer()
        self.kind = kind
        self.stage = str(stage)
        self.frame = frame
        self.shot = shot or Path(str(stage)).stem
        self.tile = tile
        self.settings: dict[str, Any] = dict(settings or {})
        self.memory: dict[str, int] = {}
        self.disk: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self.outputs: list[str] = []
        self.skipped: list[dict[str, str]] = []
        # what the task understood of the shot: {"lights": [...], "materials": [...]} (pointsss.scene.understood)
        self.understood: dict[str, Any] | None = None

    def phase(self, name: str):
        return self.timer.phase(name)

    def count(self, name: str, n: int) -> None:
        self.counts[name] = self.counts.get(name, 0) + int(n)

    def record(self) -> dict[str, Any]:
        memory = {k: int(v) for k, v in self.memory.items()}
        memory["peak_rss_bytes"] = max(memory.get("peak_rss_bytes", 0), peak_rss_bytes())
        rec: dict[str, Any] = {
            "schema": "Stats.1",
            "kind": self.kind,
            "shot": self.shot,
            "stage": self.stage,
            "frame": self.frame,
            "tile": self.tile,
            "phases": {k: dict(v) for k, v in self.timer.phases.items()},
            "memory": memory,
            "disk": {k: int(v) for k, v in self.disk.items()},
            "counts": {k: int(v) for k, v in self.counts.items()},
            "settings": _jsonable(self.settings),
            "versions": versions(),
            "outputs": list(self.outputs),
            "skipped": list(self.skipped),
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        }
        if self.understood is not None:
            rec["understood"] = _jsonable(self.understood)
        validate(rec, "Stats", what=f"{self.kind} stats")
        return rec

    def write(self, path: str | os.PathLike[str]) -> dict[str, Any]:
        rec = self.record()
        write_stats(path, rec)
        return rec


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def write_stats(path: str | os.PathLike[str], record: dict[str, Any]) -> None:
    validate(record, "Stats", what=f"stats record for {path}")
    write_bytes_atomic(path, (json.dumps(record, indent=2, sort_keys=True) + "\n").encode(), ours=STATS)


def load_stats(path: str | os.PathLike[str]) -> dict[str, Any]:
    p = Path(path)
    try:
        text = p.read_bytes()
    except FileNotFoundError as err:
        raise NotFoundError(f"stats file {p} does not exist") from err
    try:
        rec = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CloudError(f"stats file {p} is not valid JSON: {err}") from err
    except RecursionError:
        raise CloudError(f"stats file {p} is nested too deeply to be a stats record") from None
    try:
        validate(rec, "Stats", what=f"stats file {p}")
    except InputError as err:
        raise CloudError(str(err)) from err
    return rec
