"""Per-task statistics (Stats.1 records) and reports over them."""

from .record import PhaseTimer, StatsRecorder, load_stats, write_stats
from .report import build_report, write_report
from .study import run_study

__all__ = ["PhaseTimer", "StatsRecorder", "build_report", "load_stats", "run_study", "write_report", "write_stats"]
