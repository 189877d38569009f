"""Per-task statistics (Stats.1 records) and reports over them.

The names are imported on first use: a task that writes one record does not
load the report and study code (and their numpy and plotting imports).
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "PhaseTimer": "record", "StatsRecorder": "record", "load_stats": "record", "write_stats": "record",
    "build_report": "report", "write_report": "report", "run_study": "study",
}

__all__ = ["PhaseTimer", "StatsRecorder", "build_report", "load_stats", "run_study", "write_report", "write_stats"]


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
