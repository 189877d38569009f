"""Per-task statistics (Stats.1 records) and reports over them.

The names are imported on first use: a task that writes one record does not
load the report and study code (and their numpy and plotting imports).
"""

from __future__ import annotations

from .._lazy import lazy_names

_LAZY = {
    "PhaseTimer": "record", "StatsRecorder": "record", "load_stats": "record", "write_stats": "record",
    "build_report": "report", "write_report": "report", "run_study": "study",
}

__all__ = ["PhaseTimer", "StatsRecorder", "build_report", "load_stats", "run_study", "write_report", "write_stats"]


__getattr__, __dir__ = lazy_names(__name__, _LAZY, __all__)
