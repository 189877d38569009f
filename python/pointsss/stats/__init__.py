"""Per-task statistics (Stats.1 records) and reports over them."""

from .record import PhaseTimer, StatsRecorder, load_stats, write_stats

__all__ = ["PhaseTimer", "StatsRecorder", "load_stats", "write_stats"]
