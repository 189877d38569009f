"""Log lines a render farm can read, on the standard ``logging`` package.

Every line carries an ISO 8601 UTC timestamp and a level::

    2026-12-15T10:50:14.123Z INFO  render: tile 1001 done, 3/10 (30%)

or, with ``--log-format json``, one JSON object a line with the keys time,
level, logger, phase, fraction (0..1 of the command's work, null when not
known), frame, tile and message. Progress comes from the pipeline's progress
callbacks (bake, evaluate_tile, render, the study): a line at each new phase
and at most one every ``PROGRESS_INTERVAL_S`` seconds within one. On a
terminal the commands draw a progress bar instead, unless a log format or
level was asked for.

Inside an Open Job Description session (the runtime sets
``OPENJD_SESSION_WORKING_DIR``; Deadline Cloud's worker agent runs tasks
through it) a task also prints the lines the specification defines on
stdout: ``openjd_progress: <percent>`` (0 to 100) and ``openjd_status:
<message>``, so that the farm shows each task's progress, and
``openjd_fail: <message>`` before an error exit.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import os
import sys
import time
from typing import Any, Callable, TextIO

ROOT = "pointsss"
LEVELS = ("debug", "info", "warning", "error")
FORMATS = ("text", "json")
PROGRESS_INTERVAL_S = 5.0
#: set by the OpenJD session runtime in every action's environment
OPENJD_ENV = "OPENJD_SESSION_WORKING_DIR"
#: the fields a record may carry beside its message (JSON keys)
FIELDS = ("phase", "fraction", "frame", "tile")


def utc_timestamp(t: float | None = None) -> str:
    """ISO 8601 in UTC, milliseconds: 2026-12-15T10:50:14.123Z."""
    when = _dt.datetime.fromtimestamp(time.time() if t is None else t, _dt.timezone.utc)
    return when.isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _short_name(name: str) -> str:
    return name[len(ROOT) + 1:] if name.startswith(ROOT + ".") else name


class TextFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        text = f"{utc_timestamp(record.created)} {record.levelname:<7} {_short_name(record.name)}: {record.getMessage()}"
        if record.exc_info:
            text += "\n" + self.formatException(record.exc_info)
        return text


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        line: dict[str, Any] = {"time": utc_timestamp(record.created), "level": record.levelname.lower(),
                                "logger": _short_name(record.name)}
        for key in FIELDS:
            line[key] = getattr(record, key, None)
        line["message"] = record.getMessage()
        if record.exc_info:
            line["traceback"] = self.formatException(record.exc_info)
        return json.dumps(line, default=str)


class _StreamHandler(logging.Handler):
    """Writes to sys.stderr or sys.stdout as they are at each line (so a redirected stream is followed)."""

    def __init__(self, stream: str) -> None:
        super().__init__()
        self.stream_name = stream

    @property
    def stream(self) -> TextIO:
        return getattr(sys, self.stream_name)

    def emit(self, record: logging.LogRecord) -> None:
        try:
            stream = self.stream
            stream.write(self.format(record) + "\n")
            stream.flush()
        except Exception:  # noqa: BLE001 - a log line never stops the work
            self.handleError(record)


class _State:
    configured = False
    explicit = False  # a format or a level was asked for: log lines even on a terminal
    stream = "stdout"
    openjd = False
    percent = -1.0  # the last openjd_progress sent: never twice, never backwards


_state = _State()


def level_of(level: str | None, verbose: int = 0, quiet: bool = False) -> int:
    """--log-level wins; else -v is debug and -q warnings only; else info."""
    if level:
        return getattr(logging, level.upper())
    if quiet:
        return logging.WARNING
    return logging.DEBUG if verbose else logging.INFO


def configure(*, level: int = logging.INFO, fmt: str = "text", stream: str = "stdout", explicit: bool = False,
              openjd: bool | None = None) -> logging.Logger:
    """Send the ``pointsss`` loggers' lines to ``stream`` ("stderr" or "stdout") in ``fmt``; idempotent."""
    if fmt not in FORMATS:
        raise ValueError(f"log format {fmt!r} is not one of {', '.join(FORMATS)}")
    root = logging.getLogger(ROOT)
    for h in list(root.handlers):
        if isinstance(h, _StreamHandler):
            root.removeHandler(h)
    handler = _StreamHandler(stream)
    handler.setFormatter(JsonFormatter() if fmt == "json" else TextFormatter())
    root.addHandler(handler)
    root.setLevel(level)
    root.propagate = False
    _state.configured, _state.stream = True, stream
    _state.explicit = explicit or fmt == "json"
    _state.openjd = in_openjd_session() if openjd is None else openjd
    _state.percent = -1.0
    return root


def add_options(parser: Any) -> None:
    """-v/--verbose, -q/--quiet, --log-level and --log-format on ``parser``."""
    g = parser.add_argument_group("logging")
    g.add_argument("-v", "--verbose", dest="log_verbose", action="count", default=0, help="debug lines too: every progress step")
    g.add_argument("-q", "--quiet", dest="log_quiet", action="store_true", help="warnings and errors only: no progress lines")
    g.add_argument("--log-level", choices=LEVELS, default=None, type=str.lower,
                   help="the lowest level logged (default info; -v is debug, -q warning)")
    g.add_argument("--log-format", choices=FORMATS, default="text", type=str.lower,
                   help="text (timestamped lines, the default) or json (one JSON object a line: time, level, "
                        "logger, phase, fraction, frame, tile, message)")


def configure_from(args: Any, *, stream: str = "stdout") -> logging.Logger:
    """configure() from the options add_options() defined."""
    verbose, quiet = int(getattr(args, "log_verbose", 0) or 0), bool(getattr(args, "log_quiet", False))
    level = getattr(args, "log_level", None)
    fmt = getattr(args, "log_format", None) or "text"
    return configure(level=level_of(level, verbose, quiet), fmt=fmt, stream=stream,
                     explicit=bool(level or verbose or fmt != "text"))


def in_openjd_session() -> bool:
    return bool(os.environ.get(OPENJD_ENV))


def get(name: str) -> logging.Logger:
    """The logger ``pointsss.<name>``."""
    return logging.getLogger(f"{ROOT}.{name}")


def lines_wanted() -> bool:
    """Whether progress goes to the log: the log stream is not a terminal, or a format or level was asked for."""
    if _state.explicit:
        return True
    stream = getattr(sys, _state.stream, None)
    return not bool(getattr(stream, "isatty", lambda: False)())


def openjd_line(kind: str, value: str) -> None:
    """One Open Job Description stdout message (``openjd_progress``, ``openjd_status``, ``openjd_fail``),
    printed only inside an OpenJD session."""
    if not _state.openjd:
        return
    text = " ".join(str(value).split())  # one line
    sys.stdout.write(f"openjd_{kind}: {text}\n")
    sys.stdout.flush()


def openjd_progress(fraction: float) -> None:
    """``openjd_progress: <percent>`` for a task ``fraction`` done, when it is further than the last one sent."""
    percent = round(100.0 * min(1.0, max(0.0, float(fraction))), 1)
    if _state.openjd and percent > _state.percent:
        _state.percent = percent
        openjd_line("progress", f"{percent:g}")


def plural(n: int, word: str) -> str:
    """'1 thread', '2 threads'."""
    return f"{n} {word}{'' if n == 1 else 'es' if word.endswith('s') else 's'}"


def _frame_text(frame: Any) -> str:
    return f"{frame:g}" if isinstance(frame, float) else str(frame)


#: phase weights of one task's work, for its overall fraction (phases not listed keep the fraction where it is)
BAKE_PHASES = {"scene": 0.10, "sampling": 0.15, "lighting": 0.55, "store_write": 0.20}
TILE_PHASES = {"camera_rays": 0.15, "irradiance": 0.35, "traversal": 0.50}


class ProgressLog:
    """The progress of one command or task, from the pipeline's callbacks, as log lines (and OpenJD lines).

    A line at INFO at each new phase and at most every ``interval`` seconds
    within one; every other step at DEBUG. ``weights`` (phase -> share of the
    work, in order) turn a phase's own fraction into the task's; without
    them the fraction given is the task's already.
    """

    def __init__(self, logger: logging.Logger, *, frame: Any = None, tile: int | None = None,
                 weights: dict[str, float] | None = None, interval: float = PROGRESS_INTERVAL_S,
                 enabled: bool | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.logger, self.frame, self.tile = logger, frame, tile
        self.weights = weights
        self.interval, self.clock = interval, clock
        self.enabled = lines_wanted() if enabled is None else enabled
        self.phase: str | None = None
        self.last = -1e18
        self.fraction = 0.0
        self.known = False  # whether any step gave a fraction
        self.finished = False

    # ------------------------------------------------------------------ the callbacks' shapes

    def bake(self, phase: str, fraction: float, message: str) -> None:
        """bake(progress=...): (phase, fraction of the phase, message)."""
        self.update(phase, float(fraction), message)

    def counted(self, phase: str, done: int, total: int) -> None:
        """evaluate_tile(progress=...): (phase, done, total)."""
        self.update(phase, (done / total) if total else 1.0, f"{done}/{total}")

    def render(self, what: str, done: int, total: int) -> None:
        """render(progress=...): ("bake 1001" | "tile 1001" | "assemble 1001" | "skip tile 1001", done, total)."""
        words = what.split()
        frame = int(words[-1]) if words and words[-1].lstrip("-").isdigit() else None
        kind = " ".join(words[:-1]) if frame is not None else what
        self.update(kind, (done / total) if total else 1.0, f"{done}/{total} tasks", frame=frame)

    def message(self, text: str) -> None:
        """run_study(progress=...): a message per step (each a line: steps take seconds); its first word is
        the phase."""
        self.phase = None
        self.update(text.split()[0] if text.split() else "step", None, text)

    # ------------------------------------------------------------------ lines

    def _overall(self, phase: str, fraction: float | None) -> float | None:
        if fraction is None:
            return None
        fraction = min(1.0, max(0.0, fraction))
        if not self.weights:
            return fraction
        if phase not in self.weights:
            return self.fraction
        before = 0.0
        for name, w in self.weights.items():
            if name == phase:
                break
            before += w
        return before + self.weights[phase] * fraction

    def update(self, phase: str, fraction: float | None, message: str = "", *, frame: Any = None) -> None:
        overall = self._overall(phase, fraction)
        if overall is not None:
            self.fraction = max(self.fraction, overall)  # never backwards
            self.known = True
        now = self.clock()
        new_phase = phase != self.phase
        finished = self.fraction >= 1.0 and not self.finished  # the last step is always shown
        self.finished = self.finished or finished
        due = new_phase or finished or now - self.last >= self.interval
        level = logging.INFO if due else logging.DEBUG
        if self.enabled and self.logger.isEnabledFor(level):
            self._line(level, phase, message, frame if frame is not None else self.frame)
        if due:
            self.last, self.phase = now, phase
            if new_phase:
                openjd_line("status", f"{phase.replace('_', ' ')}: {message}" if message else phase.replace("_", " "))
            openjd_progress(self.fraction)

    def _line(self, level: int, phase: str, message: str, frame: Any) -> None:
        fraction = round(self.fraction, 4) if self.known else None
        percent = f" ({100.0 * self.fraction:.0f}%)" if fraction is not None else ""
        where = "".join([f" frame {_frame_text(frame)}" if frame is not None else "", f" tile {self.tile}" if self.tile is not None else ""])
        text = f"{phase.replace('_', ' ')}{where}: {message}{percent}" if message else f"{phase}{where}{percent}"
        self.logger.log(level, text, extra={"phase": phase, "fraction": fraction, "frame": frame, "tile": self.tile})

    def info(self, message: str, *, phase: str | None = None, fraction: float | None = None) -> None:
        """A line at INFO (a start, an end) with this task's fields, when progress goes to the log."""
        if self.enabled:
            self.logger.info(message, extra={"phase": phase, "fraction": fraction, "frame": self.frame,
                                             "tile": self.tile})

    def finish(self, message: str, *, result: bool = False) -> None:
        """The task is done: its last line at INFO, 100 % and the status for OpenJD. ``result``: the
        message is also the command's result line, printed on stdout once: as that log line when the
        log goes to stdout, else as itself (on a terminal, under the progress bar)."""
        self.fraction = 1.0
        if result and not self._logs_to_stdout():
            print(message, flush=True)
        self.info(message, phase="done", fraction=1.0)
        openjd_progress(1.0)
        openjd_line("status", message)

    def _logs_to_stdout(self) -> bool:
        """Whether an INFO line of this task goes to stdout."""
        return self.enabled and _state.stream == "stdout" and self.logger.isEnabledFor(logging.INFO)
