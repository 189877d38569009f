"""Per-task statistics (Stats.1 records) and reports over them.

The records (``record``) are data at the bottom of the package: the bake and
the evaluation write them, and they import neither. ``formats`` and
``images`` are the building blocks of every table and page; the report
(``report``: Report.1 from the records; ``report_format``: how it is shown)
sits at the top with the CLI and the services. The study that renders a shot
at many settings is ``pointsss.shot.study``.

The names are imported on first use: a task that writes one record does not
load numpy or the plotting code.
"""

from __future__ import annotations

from .._lazy import lazy_names

_LAZY = {
    "PhaseTimer": "record", "StatsRecorder": "record", "load_stats": "record", "write_stats": "record",
}

__all__ = ["PhaseTimer", "StatsRecorder", "load_stats", "write_stats"]


__getattr__, __dir__ = lazy_names(__name__, _LAZY, __all__)
